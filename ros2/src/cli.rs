//! `freespace ros2`: the command-line arguments (flags over the `--params-file` over the
//! defaults) and the entry point.

use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use freespace_labeller::policy::Profile;

use crate::names::{parse_remap, Remap};
use crate::node::{self, NodeConfig};
use crate::params::{self, Method, Params};
use crate::stats::Stats;

/// `freespace ros2`: a ROS 2 node (no ROS installation needed) that labels free space in a
/// camera stream and publishes `~/mask`, `~/probability`, `~/label_info` (and `~/overlay`).
#[derive(Debug, Clone, Default, Args)]
pub struct Ros2Args {
    /// ROS 2 parameter file (`freespace: ros__parameters: {image_topic: …}`); flags override it.
    #[arg(long)]
    pub params_file: Option<PathBuf>,
    /// DDS domain.
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0)]
    pub domain_id: u16,
    /// Node namespace (outputs are /<namespace>/freespace/…).
    #[arg(long)]
    pub namespace: Option<String>,
    /// Remapping FROM:=TO (repeatable; `__ns:=/ns` sets the namespace), e.g.
    /// `--remap /camera/image_raw:=/cam/color/image_raw --remap ~/mask:=/freespace_mask`.
    #[arg(long, short = 'r', value_parser = parse_remap)]
    pub remap: Vec<Remap>,
    /// Colour image topic [default: /camera/image_raw]; a name ending in /compressed is read as
    /// sensor_msgs/CompressedImage.
    #[arg(long)]
    pub image_topic: Option<String>,
    /// Read <image_topic>/compressed (sensor_msgs/CompressedImage, JPEG or PNG).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub compressed: Option<bool>,
    /// Registered depth topic (sensor_msgs/Image 16UC1 mm or 32FC1 m), paired by stamp.
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// sensor_msgs/CameraInfo topic of the colour camera (intrinsics; otherwise the default
    /// field of view).
    #[arg(long)]
    pub camera_info_topic: Option<String>,
    /// Largest image/depth stamp difference for a pair, ms [default: 50].
    #[arg(long)]
    pub sync_tolerance_ms: Option<f64>,
    /// auto: the labeller with the policy's models (as `freespace label`); model: a segmenter.
    #[arg(long, value_enum)]
    pub method: Option<Method>,
    /// Segmenter folder for --method model [default: the first in the models directory].
    #[arg(long)]
    pub segmenter: Option<PathBuf>,
    /// Models directory [default: $FREESPACE_MODELS, else <repo>/models].
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Worker threads, each with its own models [default: 1].
    #[arg(long)]
    pub workers: Option<usize>,
    /// Subscribe reliably instead of the sensor-data profile (best effort, keep last 1).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub reliable: Option<bool>,
    /// Publish ~/overlay (rgb8, free space tinted green).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub overlay: Option<bool>,
    /// Pixel cap per frame [default: 40000000].
    #[arg(long)]
    pub max_pixels: Option<usize>,
    /// Seconds between statistics log lines, 0 = only at exit [default: 10].
    #[arg(long)]
    pub stats_period_s: Option<f64>,
    /// Publish ~/grid (nav_msgs/OccupancyGrid on the ground plane) [default: true].
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub grid: Option<bool>,
    /// Grid cell side, metres [default: 0.05].
    #[arg(long)]
    pub grid_resolution: Option<f32>,
    /// Grid extent ahead of the camera, metres [default: 5].
    #[arg(long)]
    pub grid_length: Option<f32>,
    /// Grid extent across, centred on the optical axis, metres [default: 4].
    #[arg(long)]
    pub grid_width: Option<f32>,
    /// Camera height above the floor, metres: with --camera-pitch / --camera-roll the mount
    /// when there is no TF (any of the three makes it known) [default: 0.6 assumed].
    #[arg(long)]
    pub camera_height: Option<f32>,
    /// Downward pitch of the optical axis, degrees [default: 0 assumed].
    #[arg(long)]
    pub camera_pitch: Option<f32>,
    /// Camera roll about the optical axis, degrees, positive with the image's right side down.
    #[arg(long)]
    pub camera_roll: Option<f32>,
    /// Read the camera's mount from /tf_static (true|false).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub tf: Option<bool>,
    /// The robot's base frame on the floor (for the mount and ~/grid_base).
    #[arg(long)]
    pub base_frame: Option<String>,
    /// The camera's TF frame (default: the image's frame_id).
    #[arg(long)]
    pub camera_frame: Option<String>,
    /// Largest angle between a fitted floor and a known mount's, degrees.
    #[arg(long)]
    pub plane_tolerance_deg: Option<f64>,
    /// Publish ~/points (true|false).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub points: Option<bool>,
    /// Keep one pixel in N x N for ~/mask, ~/confidence and ~/points.
    #[arg(long)]
    pub decimation: Option<usize>,
    /// Points beyond this range are NaN, metres.
    #[arg(long)]
    pub max_range: Option<f32>,
    /// /diagnostics WARNs when the published rate falls below this, Hz (0: off).
    #[arg(long)]
    pub min_rate_hz: Option<f64>,
    /// /diagnostics WARNs when the median latency exceeds this, ms (0: off).
    #[arg(long)]
    pub max_latency_ms: Option<f64>,
    /// Seconds between /diagnostics messages, 0 = none [default: 1].
    #[arg(long)]
    pub diagnostics_period_s: Option<f64>,
    /// Serve Prometheus /metrics on this TCP port (every interface) [default: off].
    #[arg(long)]
    pub metrics_port: Option<u16>,
    /// Speed/accuracy profile of --method auto: realtime (the semantic prior at 385x289, no
    /// flip, depth at long side 512) or default (as `freespace label`) [default: realtime].
    #[arg(long, value_parser = parse_profile)]
    pub profile: Option<Profile>,
    /// Pipeline mode: default (geometric), paper, tsutsui.
    #[arg(long)]
    pub mode: Option<String>,
    /// k-means clusters.
    #[arg(long)]
    pub k: Option<usize>,
    /// Superpixel count.
    #[arg(long)]
    pub superpixels: Option<usize>,
    /// Pipeline parameters as JSON (as `freespace label --params`).
    #[arg(long)]
    pub pipeline_params: Option<PathBuf>,
    /// Depth model folder ("none" for none).
    #[arg(long)]
    pub depth_model: Option<String>,
    /// Semantic-prior folder ("none" for none).
    #[arg(long)]
    pub semantic_prior: Option<String>,
    /// Features folder ("none" for none).
    #[arg(long)]
    pub features: Option<String>,
    /// Longer side of the working resolution [default: 512].
    #[arg(long)]
    pub work_size: Option<usize>,
    /// Run the semantic prior once (no mirrored second run).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub no_flip: Option<bool>,
    /// ONNX Runtime threads per session, 0 = from the cores [default: 0].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Learn online (needs --method model): positives by the paper's rules from the odometry
    /// and the laser, labelled by the labeller in the background, a student trained every
    /// --learn-every positives and swapped in when it is not worse on held-out positives.
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub learn: Option<bool>,
    /// nav_msgs/Odometry topic for --learn [default: /odom].
    #[arg(long)]
    pub odom_topic: Option<String>,
    /// sensor_msgs/JointState topic for --learn instead of odometry (needs --wheel-radius).
    #[arg(long)]
    pub joint_states_topic: Option<String>,
    /// Wheel radius, metres (--joint-states-topic).
    #[arg(long)]
    pub wheel_radius: Option<f64>,
    /// Track width, metres: odometry gives the two wheels of a differential drive.
    #[arg(long)]
    pub track_width: Option<f64>,
    /// sensor_msgs/LaserScan topic for --learn [default: /scan].
    #[arg(long)]
    pub scan_topic: Option<String>,
    /// Train after this many new labelled positives [default: 40].
    #[arg(long)]
    pub learn_every: Option<usize>,
    /// Most labelled positives kept [default: 400].
    #[arg(long)]
    pub learn_keep: Option<usize>,
    /// A student goes live at a held-out IoU of at least the live one's minus this [default: 0].
    #[arg(long)]
    pub learn_margin: Option<f64>,
    /// Local addresses DDS may use (repeatable; e.g. 127.0.0.1 for this host only)
    /// [default: every interface].
    #[arg(long)]
    pub network: Vec<IpAddr>,
}

impl Ros2Args {
    /// The parameters: defaults, then the file, then the flags given.
    pub fn params(&self) -> Result<Params> {
        let ns = self.namespace.clone().unwrap_or_else(|| "/".into());
        let mut p = match &self.params_file {
            Some(f) => params::from_file(f, &ns)?,
            None => Params::default(),
        };
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = &self.$f { p.$f = v.clone(); } )* };
        }
        macro_rules! set_opt {
            ($($f:ident),*) => { $( if let Some(v) = &self.$f { p.$f = Some(v.clone()); } )* };
        }
        set!(namespace, image_topic, compressed, sync_tolerance_ms, method, workers, reliable, overlay, max_pixels, stats_period_s, work_size, no_flip, threads);
        set!(grid, grid_resolution, grid_length, grid_width, diagnostics_period_s, profile, tf, base_frame, plane_tolerance_deg, points, decimation, max_range, min_rate_hz, max_latency_ms);
        set!(learn, odom_topic, scan_topic, learn_every, learn_keep, learn_margin);
        set_opt!(joint_states_topic, wheel_radius, track_width);
        set_opt!(camera_height, camera_pitch, camera_roll, camera_frame, depth_topic, camera_info_topic, metrics_port, segmenter, models, mode, k, superpixels, pipeline_params, depth_model, semantic_prior, features);
        if p.workers == 0 {
            anyhow::bail!("workers must be at least 1");
        }
        crate::node::check_params(&p)?;
        Ok(p)
    }

    /// The node configuration.
    pub fn config(&self) -> Result<NodeConfig> {
        Ok(NodeConfig { params: self.params()?, remaps: self.remap.clone(), domain_id: self.domain_id, networks: self.network.clone() })
    }
}

/// `--profile`: the policy's names (`default`, `realtime`).
fn parse_profile(s: &str) -> Result<Profile, String> {
    s.parse()
}

/// Runs the node until SIGINT or SIGTERM; then finishes the frames in flight, publishes them
/// and leaves the graph.
pub fn run(args: Ros2Args) -> Result<()> {
    let config = args.config()?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing the signal handler")?;
    }
    let stats = Arc::new(Stats::default());
    node::run(&config, &stop, &stats, None)
}
