//! `freespace label` and `freespace eval`: argument parsing and the binary-edge glue (progress
//! bar, files, exit codes) over [`freespace_server::batch`] and [`freespace_server::eval`].

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use freespace_core::pipeline::{Mode, PipelineParams};
use freespace_server::batch::{collect_images, label_batch, BatchOptions};
use freespace_server::eval::{evaluate_only, write_file};
use freespace_server::label::LabellerConfig;
use freespace_server::models;
use indicatif::{ProgressBar, ProgressStyle};

/// Pipeline variant on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ModeArg {
    /// Ground plane + semantic prior + superpixels (works on real photos).
    Default,
    /// The depth-guided paper as published (largest-depth cluster).
    Paper,
    /// Tsutsui et al., RGB only (location prior, cluster 0).
    Tsutsui,
}

/// `freespace label`.
#[derive(Debug, Args)]
pub struct LabelArgs {
    /// Photos: files or folders (PNG, JPEG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Output folder for masks (`<stem>.png`, 0 = not free, 255 = free, input resolution).
    #[arg(long)]
    out: PathBuf,
    /// Sensor depth folder: 16-bit PNG in millimetres, `<stem>.png`, aligned with the photos.
    #[arg(long)]
    depth_dir: Option<PathBuf>,
    /// Depth model folder name in the models directory ("none" for RGB-only). Default:
    /// `pydnet_indoor_int8` with a semantic prior, the float `pydnet_indoor` without one
    /// (int8 depth costs the no-prior mode 0.07 mean IoU) or on a CPU without VNNI.
    #[arg(long)]
    depth_model: Option<String>,
    /// Semantic-prior model folder name ("none" to run without one). Default:
    /// `deeplabv3_ade20k_int8`, or the float `deeplabv3_ade20k` on a CPU without VNNI.
    #[arg(long)]
    semantic_prior: Option<String>,
    /// Features model folder name (default: none for the default mode with a semantic prior,
    /// efficientnet_lite0 without one (its per-photo appearance model), vit_s14 otherwise).
    #[arg(long)]
    features: Option<String>,
    /// Pipeline variant.
    #[arg(long, value_enum, default_value = "default")]
    mode: ModeArg,
    /// Clusters of the weighted k-means (paper: 5).
    #[arg(long)]
    k: Option<usize>,
    /// Pipeline parameters as JSON (a `PipelineParams` object; missing fields keep defaults).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Folder for overlay pictures.
    #[arg(long)]
    overlays: Option<PathBuf>,
    /// Models directory (default: $FREESPACE_MODELS, else <repo>/models).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Parallel workers, each with its own model sessions.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Relabel images whose mask already exists.
    #[arg(long)]
    force: bool,
    /// Longer side of the working resolution.
    #[arg(long, default_value_t = 512)]
    work_size: usize,
    /// Run the semantic prior once (no mirrored second run): faster, slightly less accurate.
    #[arg(long)]
    no_flip: bool,
    /// Run the depth model and the semantic prior one after the other, each with every core
    /// (default with --jobs 1 and --no-flip: at the same time, each with half of the cores;
    /// same masks).
    #[arg(long)]
    sequential_models: bool,
}

fn none_or(s: &str) -> Option<String> {
    (!s.eq_ignore_ascii_case("none")).then(|| s.to_string())
}

/// Features model of the default mode without a semantic prior (its per-photo appearance
/// model, `freespace_core::appearance`), used when present.
pub const APPEARANCE_FEATURES: &str = "efficientnet_lite0";

/// Runs `freespace label`; returns whether every image succeeded.
pub fn label(a: LabelArgs) -> Result<bool> {
    let mut params: PipelineParams = match &a.params {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
            .with_context(|| format!("{} is not a valid PipelineParams JSON object", p.display()))?,
        None => PipelineParams::default(),
    };
    match a.mode {
        ModeArg::Default => params.mode = Mode::Geometric,
        ModeArg::Paper => params = PipelineParams { mode: Mode::Paper, ..params },
        ModeArg::Tsutsui => params = PipelineParams { mode: Mode::Tsutsui, kmeans: freespace_core::cluster::KMeansParams { k: 4, ..params.kmeans }, ..params },
    }
    if let Some(k) = a.k {
        if k == 0 {
            bail!("--k must be at least 1");
        }
        params.kmeans.k = k;
    }
    let semantic_prior = match &a.semantic_prior {
        Some(s) => none_or(s),
        None => Some(freespace_server::label::default_semantic_prior().to_string()),
    };
    let models_dir = a.models.clone().unwrap_or_else(models::default_models_dir);
    if a.depth_model.is_none() && a.semantic_prior.is_none() && a.depth_dir.is_none() {
        if let Some(w) = freespace_server::policy::RoleModels::installed(&models_dir).warning(&models_dir) {
            eprintln!("warning: {w}");
        }
    }
    let features = match (&a.features, a.mode) {
        (Some(f), _) => none_or(f),
        // Without a semantic prior the default mode learns the floor's appearance per photo.
        (None, ModeArg::Default) if semantic_prior.is_none() && models_dir.join(APPEARANCE_FEATURES).is_dir() => {
            Some(APPEARANCE_FEATURES.to_string())
        }
        (None, ModeArg::Default) => None,
        (None, _) => Some("vit_s14".to_string()),
    };
    let config = LabellerConfig {
        depth: match (&a.depth_dir, &a.depth_model) {
            (Some(_), _) => None,
            (None, Some(m)) => none_or(m),
            (None, None) => Some(freespace_server::label::default_depth(semantic_prior.is_some()).to_string()),
        },
        semantic_prior,
        features,
        work_long_side: a.work_size,
        semantic_flip: !a.no_flip,
        concurrent_models: !a.sequential_models && a.jobs <= 1,
        params,
        ..Default::default()
    };
    let images = collect_images(&a.images).context("listing the input photos")?;
    if images.is_empty() {
        bail!("no PNG or JPEG photos found in {:?}", a.images);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create the output folder {}", a.out.display()))?;
    if let Some(o) = &a.overlays {
        std::fs::create_dir_all(o).with_context(|| format!("cannot create the overlay folder {}", o.display()))?;
    }
    let opts = BatchOptions { images, out: a.out.clone(), depth_dir: a.depth_dir.clone(), overlays: a.overlays.clone(), force: a.force, jobs: a.jobs };
    let bar = ProgressBar::new(opts.images.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let log = label_batch(&models_dir, config, &opts, &|done, _| bar.set_position(done as u64))
        .context("loading the models (run scripts/setup.sh, or pass --models DIR)")?;
    bar.finish_and_clear();
    for n in &log.notes {
        eprintln!("note: {n}");
    }
    let path = a.out.join("label-log.json");
    write_file(&path, serde_json::to_string_pretty(&log)?.as_bytes())?;
    let labelled: Vec<_> = log.images.iter().filter(|i| i.status == "labelled").collect();
    let mean_ms = labelled.iter().filter_map(|i| i.timings.map(|t| t.total_ms)).sum::<f64>() / labelled.len().max(1) as f64;
    for i in log.images.iter().filter(|i| i.status == "failed") {
        eprintln!("failed: {}: {}", i.image.display(), i.error.as_deref().unwrap_or("?"));
    }
    println!(
        "{} labelled ({mean_ms:.0} ms per image), {} skipped (mask existed), {} failed; log: {}",
        labelled.len(),
        log.images.iter().filter(|i| i.status == "skipped").count(),
        log.failed(),
        path.display()
    );
    Ok(log.failed() == 0)
}

/// `freespace eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Predicted masks (`<stem>.png`).
    #[arg(long)]
    pred: PathBuf,
    /// Ground-truth masks (`<stem>.png`, 0 = not free, non-zero = free).
    #[arg(long)]
    gt: PathBuf,
    /// Ignore masks (non-zero = excluded from the metrics), optional per image.
    #[arg(long)]
    ignore: Option<PathBuf>,
    /// Per-image CSV (default: <pred>/eval.csv).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// HTML report with overlays.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Photos for the report's overlays (`<stem>.png|jpg`).
    #[arg(long)]
    images: Option<PathBuf>,
    /// Only these stems (a file with one stem per line, e.g. a split's val.txt).
    #[arg(long)]
    list: Option<PathBuf>,
}

/// Runs `freespace eval`.
pub fn eval(a: EvalArgs) -> Result<()> {
    let only: Option<Vec<String>> = match &a.list {
        Some(list) => Some(
            std::fs::read_to_string(list)
                .with_context(|| format!("reading {}", list.display()))?
                .lines()
                .map(|l| l.trim().to_string())
                .filter(|l| !l.is_empty())
                .collect(),
        ),
        None => None,
    };
    let e = evaluate_only(&a.pred, &a.gt, a.ignore.as_deref(), only.as_deref())?;
    let csv = a.csv.clone().unwrap_or_else(|| a.pred.join("eval.csv"));
    write_file(&csv, e.csv().as_bytes())?;
    if let Some(r) = &a.report {
        write_file(r, e.html(&a.pred, &a.gt, a.images.as_deref(), 6).as_bytes())?;
        println!("report: {}", r.display());
    }
    println!("{}", e.summary_text());
    println!("per-image CSV: {}", csv.display());
    Ok(())
}
