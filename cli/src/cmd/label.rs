//! `freespace label`: argument parsing and the binary-edge glue (progress bar, files, exit code)
//! over [`freespace_labeller::batch`]. The labeller configuration comes from
//! [`freespace_labeller::policy`], as for `serve`. Inputs and outputs are local folders or
//! object-store URLs ([`freespace_batch::store`]); `--shard I/N` (or the engine's environment)
//! picks this process's photos; work goes in chunks: photos of a chunk are downloaded (the next
//! chunk's while this one is labelled), labelled into a scratch folder, and each output is
//! published create-only, so a killed shard rerun redoes at most one chunk and never duplicates
//! or truncates an output.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use freespace_batch::runlog;
use freespace_batch::{Location, ShardSpec, Written};
use freespace_core::pipeline::Mode;
use freespace_labeller::batch::{BatchOptions, Workers};
use freespace_labeller::policy::{labeller_config, LabelRequest, ModelChoice, Profile};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};

use super::fleet::{self, Fleet, FleetArgs, Transient, Usage};
use super::ModelsDir;

/// `freespace label`.
#[derive(Debug, Args)]
pub struct LabelArgs {
    /// Photos: files, folders or object-store prefixes (PNG, JPEG; s3://, gs://, az://,
    /// abfs[s]://, http(s):// files, file://; a prefix's direct children).
    #[arg(required = true)]
    images: Vec<String>,
    /// Output folder or object-store prefix for masks (`<stem>.png`, 0 = not free, 255 = free,
    /// input resolution) and the run log (`label-log.json`, `label-log.<I>-of-<N>.json` for a shard).
    #[arg(long)]
    out: String,
    /// Sensor depth folder or prefix: 16-bit grayscale PNG in millimetres (0 = no reading),
    /// `<stem>.png`, aligned with the photos; replaces the depth model. Other PNGs (8-bit) are
    /// that photo's error.
    #[arg(long)]
    depth_dir: Option<String>,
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
    /// Folder or prefix for overlay pictures.
    #[arg(long)]
    overlays: Option<String>,
    /// Also write the free-space probability p the labeller decided each pixel on: 16-bit
    /// grayscale PNG, value = round(p · 65535), the photo's size, `<stem>.png`. The default mode
    /// with a semantic prior writes its fused per-pixel score (the mask is it thresholded at
    /// 0.5 with hysteresis, then post-processed); the other modes decide whole superpixels and
    /// write the mask itself (0 or 65535). A photo whose mask exists but not its probability is
    /// labelled again. `freespace train --masks DIR --soft` trains on them.
    #[arg(long, value_name = "DIR")]
    probabilities: Option<String>,
    #[command(flatten)]
    models: ModelsDir,
    #[command(flatten)]
    fleet: FleetArgs,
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
    /// Camera height above the floor, metres (a robot's mount). With sensor depth
    /// (`--depth-dir`, metric) the floor is the horizontal level at that height, not a table
    /// or sill; monocular depth is relative and ignores it.
    #[arg(long, value_name = "METRES")]
    camera_height: Option<f32>,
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
        let mut req = LabelRequest {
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
        };
        if let Some(h) = self.camera_height {
            req.set_camera_height(h).map_err(|e| Usage(e.to_string()))?;
        }
        Ok(req)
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

/// One `label` run's locations (URLs or paths), as given.
struct LabelJob {
    images: Vec<String>,
    out: String,
    depth_dir: Option<String>,
    overlays: Option<String>,
    probabilities: Option<String>,
    models_dir: PathBuf,
    jobs: usize,
    force: bool,
}

fn path_string(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// Runs `freespace label`; returns whether every image succeeded. Errors before any work are
/// [`Usage`] (exit 2), storage failures mid-run [`Transient`] (exit 3).
pub fn label(a: LabelArgs) -> Result<bool> {
    let req = a.request().map_err(|e| Usage(format!("{e:#}")))?;
    let fleet = Fleet::new(&a.fleet, "label")?;
    let job = LabelJob {
        images: a.images,
        out: a.out,
        depth_dir: a.depth_dir,
        overlays: a.overlays,
        probabilities: a.probabilities,
        models_dir: a.models.dir(),
        jobs: a.jobs,
        force: a.force,
    };
    run_job(&job, &req, &fleet)
}

/// Labels `io`'s photos as `req` asks (the policy resolves the models and parameters; whether
/// sensor depth is given follows `io.depth_dir`); returns whether every image succeeded.
/// Local folders, one shard of one.
pub fn run_label(io: &LabelIo, req: &LabelRequest) -> Result<bool> {
    let fleet = Fleet::new(&FleetArgs { shard: Some(ShardSpec::ALL.to_string()), scratch: None, chunk: 32 }, "label")?;
    let job = LabelJob {
        images: io.images.iter().map(|p| path_string(p)).collect(),
        out: path_string(&io.out),
        depth_dir: io.depth_dir.as_deref().map(path_string),
        overlays: io.overlays.as_deref().map(path_string),
        probabilities: io.probabilities.as_deref().map(path_string),
        models_dir: io.models_dir.clone(),
        jobs: io.jobs,
        force: io.force,
    };
    run_job(&job, req, &fleet)
}

/// One listed photo: its input and file name.
#[derive(Debug, Clone)]
struct Item {
    input: usize,
    name: String,
    /// The photo as a URL or path (the run log's `image`).
    source: String,
}

/// The photos of every input, sorted by their URL or path: a local file as itself, a folder's
/// or prefix's PNG and JPEG files (direct children).
fn list_inputs(inputs: &[Location]) -> Result<Vec<Item>> {
    let mut items = Vec::new();
    for (k, loc) in inputs.iter().enumerate() {
        match loc {
            Location::Local(p) if !p.exists() => {
                return Err(Usage(format!("{} does not exist; pass photo files, folders or object-store prefixes", p.display())).into());
            }
            Location::Local(p) if !p.is_dir() => {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                items.push(Item { input: k, name, source: path_string(p) });
            }
            _ => {
                for e in loc.list(&["png", "jpg", "jpeg"]).map_err(Usage::from)? {
                    items.push(Item { input: k, source: loc.join_display(&e.name), name: e.name });
                }
            }
        }
    }
    items.sort_by(|a, b| a.source.cmp(&b.source));
    Ok(items)
}

/// Local paths of a chunk's photos: local inputs as they are, object-store ones downloaded into
/// `dir` (up to 8 at once, on the I/O runtime: the caller labels the previous chunk meanwhile).
/// Per photo: its local path, or the error and whether it is transient (network, storage).
type Fetched = Vec<Result<PathBuf, (String, bool)>>;

fn fetch_chunk(fleet: &Fleet, inputs: &[Location], chunk: &[Item], dir: &str) -> Result<tokio::task::JoinHandle<Fetched>> {
    // The folders are made here, not in the download task: a task finishing after the run
    // ended (its scratch folder removed) cannot bring them back.
    let mut dirs = BTreeMap::new();
    for it in chunk {
        if inputs[it.input].is_remote() && !dirs.contains_key(&it.input) {
            dirs.insert(it.input, fleet.dir(&format!("{dir}/{}", it.input))?);
        }
    }
    let plan: Vec<(Option<PathBuf>, Option<(freespace_batch::store::Remote, String, PathBuf)>)> = chunk
        .iter()
        .map(|it| match &inputs[it.input] {
            Location::Local(p) if p.is_dir() => (Some(p.join(&it.name)), None),
            Location::Local(p) => (Some(p.clone()), None),
            Location::Remote(r) => (None, Some((r.clone(), it.name.clone(), dirs.get(&it.input).cloned().unwrap_or_default()))),
        })
        .collect();
    Ok(fleet.stores.spawn(async move {
        let mut out = Vec::with_capacity(plan.len());
        let mut remote = Vec::new();
        for (i, (local, rem)) in plan.into_iter().enumerate() {
            match (local, rem) {
                (Some(p), _) => out.push(Ok(p)),
                (None, Some((r, name, d))) => {
                    out.push(Err((String::new(), false)));
                    remote.push((i, r, name, d));
                }
                (None, None) => out.push(Err(("no source".into(), false))),
            }
        }
        let fetches = remote.into_iter().map(|(i, r, name, d)| async move {
            (i, r.download_many(vec![name], d).await.pop().unwrap_or_else(|| Err(freespace_batch::StoreError::Config("nothing fetched".into()))).map_err(|e| (e.to_string(), e.is_transient())))
        });
        use futures::StreamExt as _;
        let done: Vec<(usize, Result<PathBuf, (String, bool)>)> = futures::stream::iter(fetches).buffer_unordered(8).collect().await;
        for (i, r) in done {
            out[i] = r;
        }
        out
    }))
}

/// One labelled photo's outputs to publish: (location, is the mask, staged file), in order.
struct Publish {
    source: String,
    /// Replace existing outputs (--force, or a mask whose companion output was missing).
    overwrite: bool,
    entry: Value,
    png: String,
    files: Vec<(Location, bool, PathBuf)>,
}

/// Publishes a chunk's outputs create-only (or replacing, per photo); per photo its log entry and the
/// storage error that stopped it, if any. A mask another try wrote first is kept (`skipped`).
fn publish(batch: Vec<Publish>) -> Vec<(String, Value, Option<String>)> {
    // Four photos at a time (object-store puts are round trips; local ones are hard links).
    let per = batch.len().div_ceil(4).max(1);
    let mut parts: Vec<Vec<Publish>> = Vec::new();
    let mut it = batch.into_iter().peekable();
    while it.peek().is_some() {
        parts.push(it.by_ref().take(per).collect());
    }
    std::thread::scope(|s| {
        let hs: Vec<_> = parts.into_iter().map(|p| s.spawn(move || publish_part(p))).collect();
        // A panic goes on to the caller (finish_publish: a Transient error, the shard reruns).
        hs.into_iter().flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    })
}

fn publish_part(batch: Vec<Publish>) -> Vec<(String, Value, Option<String>)> {
    let mut done = Vec::with_capacity(batch.len());
    for Publish { source, overwrite, mut entry, png, files } in batch {
        let mut failure = None;
        for (loc, is_mask, file) in files {
            if failure.is_some() {
                let _ = std::fs::remove_file(&file);
                continue;
            }
            let r = loc.put_file(&png, &file, overwrite);
            let _ = std::fs::remove_file(&file);
            match r {
                Ok(Written::Created) => {}
                Ok(Written::Existed) if is_mask => {
                    entry["status"] = json!("skipped");
                    entry["note"] = json!("another try wrote this mask first; kept it");
                }
                Ok(Written::Existed) => {}
                Err(err) => {
                    entry["status"] = json!("failed");
                    entry["error"] = json!(format!("writing {}: {err}", loc.join_display(&png)));
                    failure = Some(err.to_string());
                }
            }
        }
        done.push((source, entry, failure));
    }
    done
}

/// Waits for a chunk's publication and records its entries.
fn finish_publish(
    h: std::thread::JoinHandle<Vec<(String, Value, Option<String>)>>,
    entries: &mut BTreeMap<String, Value>,
    transient: &mut Vec<String>,
) -> Result<()> {
    let done = h.join().map_err(|_| Transient("the thread publishing the outputs panicked; rerun the shard to resume".into()))?;
    for (source, entry, failure) in done {
        transient.extend(failure);
        entries.insert(source, entry);
    }
    Ok(())
}

fn run_job(job: &LabelJob, req: &LabelRequest, fleet: &Fleet) -> Result<bool> {
    let t0 = Instant::now();
    let req = LabelRequest { sensor_depth: job.depth_dir.is_some(), ..req.clone() };
    let resolved = labeller_config(&job.models_dir, &req).map_err(|e| Usage(e.to_string()))?;
    if let Some(w) = &resolved.warning {
        eprintln!("warning: {w}");
    }
    let inputs: Vec<Location> = job.images.iter().map(|s| fleet.location(s)).collect::<Result<_>>()?;
    let out = fleet.location(&job.out)?;
    let overlays = job.overlays.as_deref().map(|s| fleet.location(s)).transpose()?;
    let probs = job.probabilities.as_deref().map(|s| fleet.location(s)).transpose()?;
    let depth = job.depth_dir.as_deref().map(|s| fleet.location(s)).transpose()?;
    let tag = fleet.shard.suffix();
    // Every check before any work: the outputs writable, the inputs listable.
    out.check_writable(&tag).map_err(Usage::from)?;
    for o in overlays.iter().chain(&probs) {
        o.check_writable(&tag).map_err(Usage::from)?;
    }
    if let Some(d) = &depth {
        d.check_readable().map_err(Usage::from)?;
    }
    let items = list_inputs(&inputs)?;
    if items.is_empty() {
        return Err(Usage(format!(
            "no PNG or JPEG photos found in {}; check the folder or prefix (a prefix lists its direct children only)",
            job.images.join(", ")
        ))
        .into());
    }
    let mine: Vec<Item> = items.into_iter().filter(|it| fleet.shard.owns(&it.name)).collect();
    let log_name = fleet.shard.file_name("label-log", "json");
    let existing = out.names().map_err(Usage::from)?;
    let prob_existing = probs.as_ref().map(|p| p.names()).transpose().map_err(Usage::from)?;
    let previous: BTreeMap<String, Value> = fleet
        .previous_log(&out, &log_name)
        .and_then(|v| v["images"].as_array().cloned())
        .into_iter()
        .flatten()
        .filter(|e| e["status"] == "labelled")
        .filter_map(|e| Some((e["image"].as_str()?.to_string(), e)))
        .collect();
    let mut entries: BTreeMap<String, Value> = BTreeMap::new();
    let mut todo = Vec::new();
    let mut redo: BTreeSet<String> = BTreeSet::new();
    for it in &mine {
        let png = format!("{}.png", fleet::stem(&it.name));
        let done = existing.contains(&png) && prob_existing.as_ref().is_none_or(|p| p.contains(&png));
        if done && !job.force {
            let e = previous.get(&it.source).cloned().unwrap_or_else(|| json!({ "image": it.source, "status": "skipped", "error": null }));
            entries.insert(it.source.clone(), e);
        } else {
            // The mask exists but a companion output (its probability) does not: the photo is
            // labelled again and its outputs replaced, as with --force.
            if existing.contains(&png) {
                redo.insert(it.source.clone());
            }
            todo.push(it.clone());
        }
    }
    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    // Staging folders beside local outputs (hard-link publishing) or in the scratch folder,
    // removed on every way out; stale ones of this host's killed runs are removed first.
    let stage = |l: &Location, tag: &str| -> Result<(freespace_batch::scratch::TempGuard, PathBuf)> {
        let (g, notes) = freespace_batch::units::stage_dir(l, &fleet.scratch, fleet.shard, tag).map_err(Usage::from)?;
        for n in notes {
            eprintln!("note: {}: {n}", l.display());
        }
        let p = g.path().to_path_buf();
        Ok((g, p))
    };
    let (_g_out, stage_out) = stage(&out, "out")?;
    let (g_ovl, stage_ovl) = overlays.as_ref().map(|o| stage(o, "overlays")).transpose()?.unzip();
    let (g_prob, stage_prob) = probs.as_ref().map(|o| stage(o, "probabilities")).transpose()?.unzip();
    let depth_local = match &depth {
        Some(Location::Local(p)) => Some(p.clone()),
        Some(Location::Remote(_)) => Some(fleet.dir("depth")?),
        None => None,
    };
    let mut header = json!({ "config": resolved.config, "models_dir": job.models_dir, "notes": resolved.notes });
    let mut transient = Vec::new();
    let mut notes_shown = false;
    // The first chunk is small (at most 4 photos) so that labelling starts after a few
    // downloads, not a whole chunk's; later chunks download while the previous one is labelled.
    let first = fleet.chunk.min(4).min(todo.len());
    let chunks: Vec<&[Item]> = std::iter::once(&todo[..first]).filter(|c| !c.is_empty()).chain(todo[first..].chunks(fleet.chunk)).collect();
    let mut next = chunks.first().map(|c| fetch_chunk(fleet, &inputs, c, "in-0")).transpose()?;
    // The models load while the first chunk downloads.
    let mut workers: Option<Workers> = None;
    if !todo.is_empty() {
        let w = Workers::load(&job.models_dir, resolved.clone(), job.jobs.clamp(1, todo.len()))
            .map_err(|e| Usage(format!("loading the models: {e} (run scripts/setup.sh, or pass --models DIR)")))?;
        workers = Some(w);
    }
    let mut done_before = 0usize;
    let mut publishing: Option<std::thread::JoinHandle<Vec<(String, Value, Option<String>)>>> = None;
    let write_log = |entries: &BTreeMap<String, Value>, header: &Value, finished: bool| -> Result<()> {
        let images: Vec<Value> = entries.values().cloned().collect();
        let mut log = header.clone();
        log["command"] = json!("label");
        log["shard"] = json!(fleet.shard);
        log["inputs"] = json!(job.images);
        log["output"] = json!(out.display());
        log["counts"] = json!(runlog::counts(&images));
        log["wall_s"] = json!(t0.elapsed().as_secs_f64());
        log["finished"] = json!(finished);
        log["images"] = Value::Array(images);
        fleet::write_log(&out, &log_name, &log)
    };
    for (ci, chunk) in chunks.iter().enumerate() {
        let Some(handle) = next.take() else { break };
        let fetched = fleet.stores.block_on(handle).map_err(|e| Transient(format!("downloading the photos: {e}; rerun the shard to resume")))?;
        next = chunks.get(ci + 1).map(|c| fetch_chunk(fleet, &inputs, c, &format!("in-{}", ci + 1))).transpose()?;
        // Sensor depth of the chunk (object store: fetched now; a missing one is that photo's error).
        if let (Some(Location::Remote(_)), Some(d)) = (&depth, &depth_local) {
            for it in chunk.iter() {
                let png = format!("{}.png", fleet::stem(&it.name));
                let _ = depth.as_ref().map(|l| l.download(&png, &d.join(&png)));
            }
        }
        let mut paths = Vec::new();
        let mut ran = Vec::new();
        for (it, f) in chunk.iter().zip(fetched) {
            match f {
                Ok(p) => {
                    paths.push(p);
                    ran.push(it.clone());
                }
                Err((e, is_transient)) => {
                    // A storage failure (not a bad photo) makes the run exit 3: a rerun resumes.
                    if is_transient {
                        transient.push(e.clone());
                    }
                    entries.insert(it.source.clone(), json!({ "image": it.source, "status": "failed", "error": format!("reading the photo: {e}") }));
                }
            }
        }
        let opts = BatchOptions {
            images: paths,
            out: stage_out.clone(),
            depth_dir: depth_local.clone(),
            overlays: stage_ovl.clone(),
            probabilities: stage_prob.clone(),
            force: true,
            jobs: job.jobs,
        };
        // The models were loaded once, before the first chunk; every chunk reuses them.
        let Some(w) = workers.as_mut() else { break };
        let log = w.label(&opts, &|done, _| bar.set_position((done_before + done) as u64));
        done_before += chunk.len();
        if !notes_shown {
            for n in &log.notes {
                eprintln!("note: {n}");
            }
            notes_shown = true;
        }
        header = json!({ "config": log.config, "models_dir": log.models_dir, "notes": log.notes });
        for p in &opts.images {
            if p.starts_with(fleet.scratch.path()) {
                let _ = std::fs::remove_file(p);
            }
        }
        let mut batch = Vec::new();
        for (it, img) in ran.iter().zip(&log.images) {
            let mut e = serde_json::to_value(img)?;
            e["image"] = json!(it.source);
            let png = format!("{}.png", fleet::stem(&it.name));
            // The probability and overlay before the mask: the mask is what a resumed run checks.
            let mut files = Vec::new();
            if img.status == "labelled" {
                if let (Some(p), Some(d)) = (&probs, &stage_prob) {
                    files.push((p.clone(), false, d.join(&png)));
                }
                if let (Some(o), Some(d)) = (&overlays, &stage_ovl) {
                    files.push((o.clone(), false, d.join(&png)));
                }
                files.push((out.clone(), true, stage_out.join(&png)));
            }
            let overwrite = job.force || redo.contains(&it.source);
            batch.push(Publish { source: it.source.clone(), overwrite, entry: e, png, files });
        }
        // This chunk's outputs are published while the next chunk is labelled; its entries go
        // into the log once they are (so the log never claims an output that is not there).
        if let Some(prev) = publishing.take() {
            finish_publish(prev, &mut entries, &mut transient)?;
            write_log(&entries, &header, false)?;
        }
        publishing = Some(std::thread::spawn(move || publish(batch)));
    }
    if let Some(prev) = publishing.take() {
        finish_publish(prev, &mut entries, &mut transient)?;
    }
    bar.finish_and_clear();
    drop((_g_out, g_ovl, g_prob));
    write_log(&entries, &header, true)?;
    let path = out.join_display(&log_name);
    let all: Vec<&Value> = entries.values().collect();
    let labelled: Vec<&&Value> = all.iter().filter(|e| e["status"] == "labelled").collect();
    // This run's work: the photos it labelled; entries of photos whose outputs existed (skipped
    // now, or labelled by an earlier run of this shard and kept in its log) count as skipped.
    let ran: BTreeSet<&str> = todo.iter().map(|it| it.source.as_str()).collect();
    let now: Vec<&&&Value> = labelled.iter().filter(|e| e["image"].as_str().is_some_and(|i| ran.contains(i))).collect();
    let ms: Vec<f64> = now.iter().filter_map(|e| e["timings"]["total_ms"].as_f64()).collect();
    let mean_ms = if ms.is_empty() { 0.0 } else { ms.iter().sum::<f64>() / ms.len() as f64 };
    for e in all.iter().filter(|e| e["status"] == "failed") {
        eprintln!("failed: {}: {}", e["image"].as_str().unwrap_or("?"), e["error"].as_str().unwrap_or("?"));
    }
    let failed = all.iter().filter(|e| e["status"] == "failed").count();
    let kept = all.iter().filter(|e| e["status"] == "skipped").count() + (labelled.len() - now.len());
    let shard = if fleet.shard.count > 1 { format!("shard {}: ", fleet.shard) } else { String::new() };
    println!("{shard}{} labelled ({mean_ms:.0} ms per image), {kept} skipped (outputs existed), {failed} failed; log: {path}", now.len());
    if !transient.is_empty() {
        let unique: BTreeSet<&String> = transient.iter().collect();
        return Err(Transient(format!(
            "{} outputs could not be written ({}); rerun the shard to resume",
            transient.len(),
            unique.into_iter().next().map(String::as_str).unwrap_or("")
        ))
        .into());
    }
    Ok(failed == 0)
}
