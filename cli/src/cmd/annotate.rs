//! `freespace annotate`: the arguments and the binary-edge glue (progress bar, summary, exit
//! code) over [`freespace_ros2::annotate`], which runs the ROS 2 node's per-frame processing
//! over recorded logs and writes one ROS 2 MCAP with the inputs and the node's outputs.
//!
//! Logs are local files or object-store objects / prefixes. With `--out FILE.mcap` every log
//! goes into that one MCAP (one shard of one; remote logs are streamed into the scratch folder
//! first). With `--out DIR_OR_PREFIX` (anything not ending in `.mcap`) each log is a shard unit
//! ([`freespace_batch::units`]): this shard's logs are annotated one at a time into
//! `<log stem>.mcap` each, published create-only (an existing one is skipped), with the run log
//! `annotate-log[.<I>-of-<N>].json` that `freespace merge` combines.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use freespace_batch::units::{self, Done, Fetched, Unit, UnitError, UnitRun, WorkError};
use freespace_batch::Location;
use freespace_ros2::annotate::{annotate, AnnotateConfig, AnnotateError, AnnotateProgress, AnnotateReport};
use freespace_labeller::policy::Profile;
use freespace_ros2::params::{Method, Params};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use super::fleet::{Fleet, FleetArgs, Transient, Usage};
use super::ModelsDir;

/// `freespace annotate`.
#[derive(Debug, Args)]
pub struct AnnotateArgs {
    /// Logs: ROS 1 .bag (v2.0), ROS 2 .mcap, rosbag2 folders with .mcap files, or
    /// object-store objects / prefixes (s3://, gs://, az://, http(s):// objects; a prefix's
    /// direct .bag and .mcap children).
    #[arg(required = true)]
    logs: Vec<String>,
    /// Output MCAP (ROS 2, CDR): the input topics plus /freespace/mask, /freespace/probability,
    /// /freespace/label_info, /freespace/grid (and /freespace/overlay with --overlay). A name
    /// ending in .mcap is one file for every log; anything else is a folder or prefix with one
    /// `<log stem>.mcap` per log (a log is a shard unit) and the run log.
    #[arg(long)]
    out: String,
    /// Redo logs whose output exists (folder/prefix output; default: skip them).
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    fleet: FleetArgs,
    /// Camera topic (sensor_msgs/Image or CompressedImage); required when a log has several.
    #[arg(long)]
    image_topic: Option<String>,
    /// Registered depth topic (sensor_msgs/Image 16UC1 mm or 32FC1 m), paired by nearest stamp;
    /// replaces the depth model. Frames without a depth within --sync-tolerance-ms are skipped
    /// (counted), as the node does.
    #[arg(long)]
    depth_topic: Option<String>,
    /// sensor_msgs/CameraInfo topic of the camera: the newest message before each frame gives
    /// its intrinsics (labelling and grid), as the node does; otherwise the default field of
    /// view.
    #[arg(long)]
    camera_info_topic: Option<String>,
    /// Write /freespace/grid (nav_msgs/OccupancyGrid on the ground plane, as the node's ~/grid).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, value_name = "true|false")]
    grid: bool,
    /// Grid cell side, metres [default: 0.05].
    #[arg(long)]
    grid_resolution: Option<f32>,
    /// Grid extent ahead of the camera, metres [default: 5].
    #[arg(long)]
    grid_length: Option<f32>,
    /// Grid extent across, centred on the optical axis, metres [default: 4].
    #[arg(long)]
    grid_width: Option<f32>,
    /// Camera height above the floor, metres (the node's `camera_height`): with
    /// --camera-pitch / --camera-roll the camera's mount; it scales monocular depth, is the
    /// floor when no plane was fitted, and bounds the fitted plane. Any of the three makes the
    /// mount known [default: none, 0.6 m assumed, fitted planes smoothed over frames].
    #[arg(long)]
    camera_height: Option<f32>,
    /// Downward pitch of the optical axis, degrees [default: none, 0 assumed].
    #[arg(long)]
    camera_pitch: Option<f32>,
    /// Roll about the optical axis, degrees, positive with the image's right side down
    /// [default: none, 0 assumed].
    #[arg(long)]
    camera_roll: Option<f32>,
    /// Largest angle between a fitted floor plane and a known mount's, degrees [default: 8].
    #[arg(long)]
    plane_tolerance_deg: Option<f64>,
    /// Also write /freespace/points (organized sensor_msgs/PointCloud2, the node's ~/points;
    /// 12 bytes a pixel, so 3.7 MB a 640x480 frame without --decimation).
    #[arg(long)]
    points: bool,
    /// Keep one pixel in N x N for /freespace/mask, /freespace/confidence and /freespace/points
    /// (the node's `decimation`) [default: 1].
    #[arg(long)]
    decimation: Option<usize>,
    /// Points farther than this from the camera are NaN, metres [default: 5].
    #[arg(long)]
    max_range: Option<f32>,
    /// Largest image/depth stamp difference for a pair, ms.
    #[arg(long, default_value_t = 50.0)]
    sync_tolerance_ms: f64,
    /// Parallel workers, each with its own models. Every frame is labelled, in order.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// auto: the labeller with the policy's models (as `freespace label`); model: a segmenter
    /// [default: auto, the node's default].
    #[arg(long, value_enum)]
    method: Option<Method>,
    /// Segmenter folder for --method model [default: the first segmenter in the models dir].
    #[arg(long)]
    segmenter: Option<PathBuf>,
    /// Also write /freespace/overlay (rgb8, free space tinted green).
    #[arg(long)]
    overlay: bool,
    /// Namespace of the output topics (as the node's: /<namespace>/freespace/mask).
    #[arg(long, default_value = "/")]
    namespace: String,
    #[command(flatten)]
    models: ModelsDir,
    /// Pipeline mode: default (geometric), paper, tsutsui.
    #[arg(long)]
    mode: Option<String>,
    /// Clusters of the weighted k-means.
    #[arg(long)]
    k: Option<usize>,
    /// Superpixel count.
    #[arg(long)]
    superpixels: Option<usize>,
    /// Pipeline parameters as JSON (as `freespace label --params`).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Depth model folder ("none" for none).
    #[arg(long)]
    depth_model: Option<String>,
    /// Semantic-prior folder ("none" for none).
    #[arg(long)]
    semantic_prior: Option<String>,
    /// Features folder ("none" for none).
    #[arg(long)]
    features: Option<String>,
    /// Longer side of the working resolution.
    #[arg(long, default_value_t = 512)]
    work_size: usize,
    /// Run the semantic prior once (no mirrored second run).
    #[arg(long)]
    no_flip: bool,
    /// Speed/accuracy profile: `realtime` (the ROS 2 node's default, so the log reproduces the
    /// live node; as `freespace label --profile realtime`) or `default` (as `freespace label`)
    /// [default: realtime].
    #[arg(long, value_parser = parse_profile)]
    profile: Option<Profile>,
    /// Pixel cap per frame.
    #[arg(long, default_value_t = 40_000_000)]
    max_pixels: usize,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// `--profile`: the policy's names.
fn parse_profile(s: &str) -> Result<Profile, String> {
    s.parse()
}

impl AnnotateArgs {
    fn config(&self) -> Result<AnnotateConfig> {
        if self.jobs == 0 {
            anyhow::bail!("--jobs must be at least 1");
        }
        let d = Params::default();
        let params = Params {
            depth_topic: self.depth_topic.clone(),
            camera_info_topic: self.camera_info_topic.clone(),
            grid: self.grid,
            grid_resolution: self.grid_resolution.unwrap_or(d.grid_resolution),
            grid_length: self.grid_length.unwrap_or(d.grid_length),
            grid_width: self.grid_width.unwrap_or(d.grid_width),
            camera_height: self.camera_height,
            camera_pitch: self.camera_pitch,
            camera_roll: self.camera_roll,
            plane_tolerance_deg: self.plane_tolerance_deg.unwrap_or(d.plane_tolerance_deg),
            points: self.points,
            decimation: self.decimation.unwrap_or(d.decimation),
            max_range: self.max_range.unwrap_or(d.max_range),
            // The recorded log has no live TF tree: the mount comes from the flags.
            tf: false,
            sync_tolerance_ms: self.sync_tolerance_ms,
            namespace: self.namespace.clone(),
            method: self.method.unwrap_or(d.method),
            segmenter: self.segmenter.clone(),
            models: Some(self.models.dir()),
            workers: self.jobs,
            overlay: self.overlay,
            max_pixels: self.max_pixels,
            mode: self.mode.clone(),
            k: self.k,
            superpixels: self.superpixels,
            pipeline_params: self.params.clone(),
            depth_model: self.depth_model.clone(),
            semantic_prior: self.semantic_prior.clone(),
            features: self.features.clone(),
            work_size: self.work_size,
            no_flip: self.no_flip,
            profile: self.profile.unwrap_or(d.profile),
            ..Params::default()
        };
        Ok(AnnotateConfig { logs: Vec::new(), out: PathBuf::new(), image_topic: self.image_topic.clone(), params })
    }
}

/// An annotate error in terms of the log's URL or path instead of its scratch copy; whether it
/// is the log's own (a topic it lacks, a read failure) rather than every log's (parameters, models).
fn unit_error(e: &AnnotateError, local: &Path, source: &str) -> WorkError {
    let msg = format!("{e:#}").replace(&local.display().to_string(), source);
    match e {
        AnnotateError::Params(_) | AnnotateError::Engine(_) | AnnotateError::OutIsInput(_) => WorkError::Usage(msg),
        _ => WorkError::Item(msg),
    }
}

fn progress_bar(quiet: bool) -> ProgressBar {
    let show = !quiet && std::io::stderr().is_terminal();
    let bar = if show { ProgressBar::new(0) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{prefix} {bar:40} {bytes}/{total_bytes}  {msg}  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Runs `freespace annotate`; returns whether every log was read to its end and every frame
/// labelled. Exit codes (main.rs, as `label`'s): 0; 1 when a log broke or a frame failed (the
/// output is still written); 2 for an error before any work (printed on one line); 3 storage
/// failed mid-run.
pub fn run(a: AnnotateArgs) -> Result<bool> {
    let cfg = a.config().map_err(|e| Usage(format!("{e:#}")))?;
    let fleet = Fleet::new(&a.fleet, "annotate")?;
    let (inputs, all) = fleet.log_units(&a.logs)?;
    let out = fleet.location(&a.out)?;
    let bar = progress_bar(a.quiet);
    if a.out.to_ascii_lowercase().ends_with(".mcap") {
        return one_file(&a, cfg, &fleet, &inputs, &all, &bar);
    }
    out.check_writable(&fleet.shard.suffix()).map_err(Usage::from)?;
    let run = UnitRun {
        command: "annotate",
        shard: fleet.shard,
        inputs: &inputs,
        out: &out,
        scratch: &fleet.scratch,
        header: json!({ "image_topic": a.image_topic, "profile": cfg.params.profile.to_string(), "method": format!("{:?}", cfg.params.method).to_lowercase() }),
        force: a.force,
    };
    let mcap_name = |u: &Unit| format!("{}.mcap", super::fleet::stem(&u.name));
    let mut total = AnnotateReport::default();
    let mut work = |u: &Unit, f: &Fetched, stage: &Path| -> Result<Done, WorkError> {
        let name = mcap_name(u);
        let c = AnnotateConfig { logs: vec![f.path.clone()], out: stage.join(&name), ..cfg.clone() };
        let r = annotate(&c, &mut |p: &AnnotateProgress<'_>| {
            bar.set_length(p.bytes_total);
            bar.set_position(p.bytes_done);
            bar.set_prefix(u.name.clone());
            bar.set_message(format!("{} frames", p.annotated));
        })
        .map_err(|e| unit_error(&e, &f.path, &u.source))?;
        bar.finish_and_clear();
        let error = r.first_error().map(|e| e.replace(&f.path.display().to_string(), &u.source)).or_else(|| (r.failed > 0).then(|| format!("{} frames failed: {}", r.failed, r.first_problem.clone().unwrap_or_default())));
        let entry = json!({
            "status": "annotated", "frames": r.frames, "annotated": r.annotated, "failed_frames": r.failed, "unpaired": r.unpaired,
            "rejected": r.rejected, "grids": r.grids, "messages_written": r.written, "engine": r.engine,
            "timings": { "annotate_ms": r.seconds * 1e3, "per_frame_ms": r.seconds * 1e3 / (r.annotated.max(1) as f64) },
        });
        add(&mut total, &r);
        Ok(Done { entry, files: vec![(name.clone(), stage.join(&name))], error })
    };
    let o = units::run_units(&run, &all, &|u| mcap_name(u), &mut work).map_err(|e| match e {
        UnitError::Usage(m) => anyhow::Error::from(Usage(m)),
        e @ UnitError::Transient(_) => Transient(e.to_string()).into(),
    })?;
    for n in &o.notes {
        eprintln!("note: {}: {n}", out.display());
    }
    let sh = fleet.shard;
    let shard = if sh.count > 1 { format!("shard {sh}: ") } else { String::new() };
    println!(
        "{shard}{} logs annotated ({} frames of {}, {:.2} frames/s), {} skipped (output existed), {} failed; log: {}",
        o.ran,
        total.annotated,
        total.frames,
        total.annotated as f64 / total.seconds.max(1e-9),
        o.skipped,
        o.failed,
        o.log
    );
    for e in o.entries.values().filter(|e| e["status"] == "failed") {
        eprintln!("error: {}: {}", e["image"].as_str().unwrap_or("?"), e["error"].as_str().unwrap_or("?"));
    }
    Ok(o.failed == 0)
}

/// Adds one log's counts to the run's.
fn add(t: &mut AnnotateReport, r: &AnnotateReport) {
    t.frames += r.frames;
    t.annotated += r.annotated;
    t.failed += r.failed;
    t.seconds += r.seconds;
}

/// `--out FILE.mcap`: every log into one MCAP, as before (remote logs streamed into the scratch
/// folder first, a remote output uploaded at the end, replacing an earlier one).
fn one_file(a: &AnnotateArgs, cfg: AnnotateConfig, fleet: &Fleet, inputs: &[Location], all: &[Unit], bar: &ProgressBar) -> Result<bool> {
    if fleet.shard.count > 1 {
        return Err(Usage(format!(
            "--out {} is one file but this is shard {} of a sharded run; pass an output folder or prefix (one <log stem>.mcap per log)",
            a.out, fleet.shard
        ))
        .into());
    }
    let (dir, name) = match a.out.rsplit_once('/') {
        Some((d, n)) if !n.is_empty() => (if d.is_empty() { "/".to_string() } else { d.to_string() }, n.to_string()),
        _ => (".".to_string(), a.out.clone()),
    };
    let out_dir = fleet.location(&dir)?;
    out_dir.check_writable(&fleet.shard.suffix()).map_err(Usage::from)?;
    let fetched: Vec<Fetched> = all.iter().map(|u| units::fetch(inputs, u, &fleet.scratch)).collect::<Result<_, _>>().map_err(|e| Transient(e.to_string()))?;
    let local_out = match out_dir.local() {
        Some(d) => d.join(&name),
        None => fleet.dir("out")?.join(&name),
    };
    let c = AnnotateConfig { logs: fetched.iter().map(|f| f.path.clone()).collect(), out: local_out.clone(), ..cfg };
    let mut progress = |p: &AnnotateProgress<'_>| {
        bar.set_length(p.bytes_total);
        bar.set_position(p.bytes_done);
        bar.set_prefix(format!("[{}/{}] {}", p.file_index + 1, p.file_count, p.path.file_name().map(|s| s.to_string_lossy()).unwrap_or_default()));
        bar.set_message(format!("{} frames", p.annotated));
    };
    let mut report = annotate(&c, &mut progress).map_err(|e| {
        let mut m = format!("{e:#}");
        for (f, u) in fetched.iter().zip(all) {
            m = m.replace(&f.path.display().to_string(), &u.source);
        }
        Usage(m)
    })?;
    bar.finish_and_clear();
    for (f, u) in report.files.iter_mut().zip(all) {
        f.path = PathBuf::from(&u.source);
    }
    if out_dir.is_remote() {
        out_dir.put_file(&name, &local_out, true).map_err(|e| Transient(format!("writing {}: {e}; rerun to resume", a.out)))?;
    }
    summarize(a, &c, &report, &a.out);
    Ok(report.first_error().is_none() && report.failed == 0)
}

/// The one-file run's summary lines.
fn summarize(a: &AnnotateArgs, cfg: &AnnotateConfig, report: &AnnotateReport, out: &str) {
    let rejected: u64 = report.rejected.values().sum();
    let defaults = Params::default();
    println!(
        "labelled with {}{}",
        report.engine,
        if a.method.is_none() && a.profile.is_none() && a.segmenter.is_none() {
            format!(" (the ROS 2 node's defaults: method {:?}, profile {}; --profile default gives freespace label's masks)", defaults.method, defaults.profile).to_lowercase()
        } else {
            String::new()
        }
    );
    println!(
        "{} frames annotated of {} ({:.2} frames/s), {} rejected{}, {} without depth, {} failed; {} messages copied, {} written to {}",
        report.annotated,
        report.frames,
        report.annotated as f64 / report.seconds.max(1e-9),
        rejected,
        if report.rejected.is_empty() { String::new() } else { format!(" {:?}", report.rejected) },
        report.unpaired,
        report.failed,
        report.copied,
        report.written,
        out
    );
    if cfg.params.grid {
        println!("{} occupancy grids written, {} frames without a grid", report.grids, report.grid_failed);
    }
    if let Some(t) = &cfg.params.camera_info_topic {
        println!("{t}: {} camera info messages, {} frames labelled with the default field of view", report.camera_info, report.default_intrinsics);
    }
    for (topic, why) in &report.skipped_topics {
        eprintln!("note: {topic} not copied: {why}");
    }
    for (topic, n) in &report.dropped {
        eprintln!("warning: {n} messages of {topic} did not convert and were left out");
    }
    if let Some(p) = &report.first_problem {
        eprintln!("warning: {p}");
    }
    if let Some(e) = report.first_error() {
        eprintln!("error: {e}");
    }
}
