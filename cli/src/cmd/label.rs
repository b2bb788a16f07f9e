//! `freespace label`: argument parsing and the binary-edge glue (progress bar, files, exit code)
//! over [`freespace_labeller::batch`]. The labeller configuration comes from
//! [`freespace_labeller::policy`], as for `serve`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use freespace_core::pipeline::Mode;
use freespace_labeller::batch::{collect_images, label_batch, BatchOptions};
use freespace_labeller::eval::write_file;
use freespace_labeller::policy::{labeller_config, LabelRequest, ModelChoice, Profile};
use indicatif::{ProgressBar, ProgressStyle};

use super::ModelsDir;

/// `freespace label`.
#[derive(Debug, Args)]
pub struct LabelArgs {
    /// Photos: files or folders (PNG, JPEG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Output folder for masks (`<stem>.png`, 0 = not free, 255 = free, input resolution).
    #[arg(long)]
    out: PathBuf,
    /// Sensor depth folder: 16-bit grayscale PNG in millimetres (0 = no reading), `<stem>.png`,
    /// aligned with the photos; replaces the depth model. Other PNGs (8-bit) are that photo's error.
    #[arg(long)]
    depth_dir: Option<PathBuf>,
    /// Depth model folder name in the models directory ("none" for RGB-only). Default: the
    /// policy's (`pydnet_indoor_int8` with a semantic prior, the float `pydnet_indoor` without
    /// one or on a CPU without VNNI; none in the Tsutsui mode).
    #[arg(long)]
    depth_model: Option<String>,
    /// Semantic-prior model folder name ("none" to run without one). Default:
    /// `deeplabv3_ade20k_int8`, or the float `deeplabv3_ade20k` on a CPU without VNNI; only the
    /// default mode uses one.
    #[arg(long)]
    semantic_prior: Option<String>,
    /// Features model folder name ("none" for none). Default: none for the default mode with a
    /// semantic prior, efficientnet_lite0 without one (its per-photo appearance model), vit_s14
    /// (else efficientnet_lite0) for the paper and Tsutsui modes.
    #[arg(long)]
    features: Option<String>,
    /// Pipeline variant: default (alias geometric), paper or tsutsui. Default: the --params
    /// file's `mode`, else default.
    #[arg(long, value_parser = parse_mode)]
    mode: Option<Mode>,
    /// Clusters of the weighted k-means (default 5; Tsutsui 4).
    #[arg(long)]
    k: Option<usize>,
    /// Superpixel count (DASP and SLIC; default 600 DASP superpixels).
    #[arg(long)]
    superpixels: Option<usize>,
    /// Pipeline parameters as JSON (a partial `PipelineParams` object merged over the mode's
    /// parameters: missing fields keep the mode's values).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Folder for overlay pictures.
    #[arg(long)]
    overlays: Option<PathBuf>,
    /// Also write the free-space probability p the labeller decided each pixel on: 16-bit
    /// grayscale PNG, value = round(p · 65535), the photo's size, `<stem>.png`. The default mode
    /// with a semantic prior writes its fused per-pixel score (the mask is it thresholded at
    /// 0.5 with hysteresis, then post-processed); the other modes decide whole superpixels and
    /// write the mask itself (0 or 65535). A photo whose mask exists but not its probability is
    /// labelled again. `freespace train --masks DIR --soft` trains on them.
    #[arg(long, value_name = "DIR")]
    probabilities: Option<PathBuf>,
    #[command(flatten)]
    models: ModelsDir,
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
    /// Speed/accuracy profile: `default` (the measured default), or `realtime` (the ROS 2
    /// node's default: the semantic prior at 385x289 from `models install`, no flip, depth at
    /// long side 512; docs/results.md).
    #[arg(long, default_value = "default", value_parser = parse_profile)]
    profile: Profile,
    /// Run the depth model and the semantic prior one after the other, each with every core
    /// (default with --jobs 1 and --no-flip: at the same time, each with half of the cores;
    /// same masks).
    #[arg(long)]
    sequential_models: bool,
}

/// `--profile`: `Profile`'s own parser (the names the ROS 2 node's `profile` takes too).
fn parse_profile(s: &str) -> Result<Profile, String> {
    s.parse()
}

/// `--mode`: `Mode`'s own parser (the names `POST /segment` takes too).
fn parse_mode(s: &str) -> Result<Mode, freespace_core::pipeline::UnknownMode> {
    s.parse()
}

impl LabelArgs {
    /// The policy request these arguments make.
    fn request(&self) -> Result<LabelRequest> {
        let params = match &self.params {
            Some(p) => Some(
                serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
                    .with_context(|| format!("{} is not valid JSON", p.display()))?,
            ),
            None => None,
        };
        Ok(LabelRequest {
            profile: self.profile,
            mode: self.mode,
            k: self.k,
            superpixels: self.superpixels,
            params,
            sensor_depth: self.depth_dir.is_some(),
            depth: ModelChoice::from_arg(self.depth_model.as_deref()),
            semantic_prior: ModelChoice::from_arg(self.semantic_prior.as_deref()),
            features: ModelChoice::from_arg(self.features.as_deref()),
            work_long_side: Some(self.work_size),
            flip: self.no_flip.then_some(false),
            threads: 0,
            concurrent_models: !self.sequential_models && self.jobs <= 1,
        })
    }
}

/// The files of one `label` run.
#[derive(Debug, Clone)]
pub struct LabelIo {
    /// Photos: files or folders.
    pub images: Vec<PathBuf>,
    /// Mask folder.
    pub out: PathBuf,
    /// Sensor depth folder.
    pub depth_dir: Option<PathBuf>,
    /// Overlay folder.
    pub overlays: Option<PathBuf>,
    /// Probability folder (16-bit PNGs, see [`freespace_labeller::probability`]).
    pub probabilities: Option<PathBuf>,
    /// Models directory.
    pub models_dir: PathBuf,
    /// Parallel workers.
    pub jobs: usize,
    /// Relabel existing masks.
    pub force: bool,
}

/// Runs `freespace label`; returns whether every image succeeded.
pub fn label(a: LabelArgs) -> Result<bool> {
    let req = a.request()?;
    let io = LabelIo {
        images: a.images,
        out: a.out,
        depth_dir: a.depth_dir,
        overlays: a.overlays,
        probabilities: a.probabilities,
        models_dir: a.models.dir(),
        jobs: a.jobs,
        force: a.force,
    };
    run_label(&io, &req)
}

/// Labels `io`'s photos as `req` asks (the policy resolves the models and parameters; whether
/// sensor depth is given follows `io.depth_dir`); returns whether every image succeeded.
pub fn run_label(io: &LabelIo, req: &LabelRequest) -> Result<bool> {
    let req = LabelRequest { sensor_depth: io.depth_dir.is_some(), ..req.clone() };
    let resolved = labeller_config(&io.models_dir, &req)?;
    if let Some(w) = &resolved.warning {
        eprintln!("warning: {w}");
    }
    let images = collect_images(&io.images).context("listing the input photos")?;
    if images.is_empty() {
        bail!("no PNG or JPEG photos found in {:?}", io.images);
    }
    std::fs::create_dir_all(&io.out).with_context(|| format!("cannot create the output folder {}", io.out.display()))?;
    if let Some(o) = &io.overlays {
        std::fs::create_dir_all(o).with_context(|| format!("cannot create the overlay folder {}", o.display()))?;
    }
    if let Some(o) = &io.probabilities {
        std::fs::create_dir_all(o).with_context(|| format!("cannot create the probability folder {}", o.display()))?;
    }
    let opts = BatchOptions {
        images,
        out: io.out.clone(),
        depth_dir: io.depth_dir.clone(),
        overlays: io.overlays.clone(),
        probabilities: io.probabilities.clone(),
        force: io.force,
        jobs: io.jobs,
    };
    let bar = ProgressBar::new(opts.images.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let log = label_batch(&io.models_dir, resolved, &opts, &|done, _| bar.set_position(done as u64))
        .context("loading the models (run scripts/setup.sh, or pass --models DIR)")?;
    bar.finish_and_clear();
    for n in &log.notes {
        eprintln!("note: {n}");
    }
    let path = io.out.join("label-log.json");
    write_file(&path, serde_json::to_string_pretty(&log)?.as_bytes())?;
    let labelled: Vec<_> = log.images.iter().filter(|i| i.status == "labelled").collect();
    let mean_ms = labelled.iter().filter_map(|i| i.timings.map(|t| t.total_ms)).sum::<f64>() / labelled.len().max(1) as f64;
    for i in log.images.iter().filter(|i| i.status == "failed") {
        eprintln!("failed: {}: {}", i.image.display(), i.error.as_deref().unwrap_or("?"));
    }
    println!(
        "{} labelled ({mean_ms:.0} ms per image), {} skipped (outputs existed), {} failed; log: {}",
        labelled.len(),
        log.images.iter().filter(|i| i.status == "skipped").count(),
        log.failed(),
        path.display()
    );
    Ok(log.failed() == 0)
}
