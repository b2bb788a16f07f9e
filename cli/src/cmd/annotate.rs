//! `freespace annotate`: the arguments and the binary-edge glue (progress bar, summary, exit
//! code) over [`freespace_ros2::annotate`], which runs the ROS 2 node's per-frame processing
//! over recorded logs and writes one ROS 2 MCAP with the inputs and the node's outputs.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use freespace_ros2::annotate::{annotate, AnnotateConfig, AnnotateProgress};
use freespace_labeller::policy::Profile;
use freespace_ros2::params::{Method, Params};
use indicatif::{ProgressBar, ProgressStyle};

use super::ModelsDir;

/// `freespace annotate`.
#[derive(Debug, Args)]
pub struct AnnotateArgs {
    /// Logs: ROS 1 .bag (v2.0), ROS 2 .mcap, or rosbag2 folders with .mcap files.
    #[arg(required = true)]
    logs: Vec<PathBuf>,
    /// Output MCAP (ROS 2, CDR): the input topics plus /freespace/mask, /freespace/probability,
    /// /freespace/label_info, /freespace/grid (and /freespace/overlay with --overlay).
    #[arg(long)]
    out: PathBuf,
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
        Ok(AnnotateConfig { logs: self.logs.clone(), out: self.out.clone(), image_topic: self.image_topic.clone(), params })
    }
}

/// Runs `freespace annotate`; returns whether every log was read to its end and every frame
/// labelled. Exit codes (main.rs): 0, 1 when a log broke or a frame failed (the output is still
/// written), 2 for an error (printed on one line).
pub fn run(a: AnnotateArgs) -> Result<bool> {
    let cfg = a.config()?;
    let show = !a.quiet && std::io::stderr().is_terminal();
    let bar = if show { ProgressBar::new(0) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{prefix} {bar:40} {bytes}/{total_bytes}  {msg}  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut progress = |p: &AnnotateProgress<'_>| {
        bar.set_length(p.bytes_total);
        bar.set_position(p.bytes_done);
        bar.set_prefix(format!("[{}/{}] {}", p.file_index + 1, p.file_count, p.path.file_name().map(|s| s.to_string_lossy()).unwrap_or_default()));
        bar.set_message(format!("{} frames", p.annotated));
    };
    let report = annotate(&cfg, &mut progress)?;
    bar.finish_and_clear();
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
        cfg.out.display()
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
    Ok(report.first_error().is_none() && report.failed == 0)
}
