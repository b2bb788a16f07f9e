//! Node parameters: defaults, a ROS-style YAML file (`freespace: ros__parameters: {...}`, or
//! `/**: ros__parameters:`), command-line flags over both.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use freespace_labeller::policy::Profile;
use serde::Deserialize;

/// The node's name: outputs are `~/mask` = `/<namespace>/freespace/mask`.
pub const NODE_NAME: &str = "freespace";

/// The mount assumed when neither TF nor the parameters give one: (height m, pitch down °,
/// roll °) = (0.6, 0, 0), a small service robot's level camera (the procedural scenes' height).
pub const ASSUMED_MOUNT: (f32, f32, f32) = (0.6, 0.0, 0.0);

/// How a frame is labelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The unsupervised labeller with the policy's models for the mode (as `freespace label`).
    Auto,
    /// A `segmenter`-role model folder.
    Model,
}

/// Every parameter, with its default. Field names are the YAML keys.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Colour image topic (default `/camera/image_raw`; a name ending in `/compressed` is read
    /// as `sensor_msgs/CompressedImage`).
    pub image_topic: String,
    /// Read `<image_topic>/compressed` (`sensor_msgs/CompressedImage`, JPEG or PNG).
    pub compressed: bool,
    /// Registered depth topic (16UC1 mm or 32FC1 m); none: the depth model, if any.
    pub depth_topic: Option<String>,
    /// `sensor_msgs/CameraInfo` topic of the colour camera (its `k` replaces the default field
    /// of view); none: the labeller's default field of view.
    pub camera_info_topic: Option<String>,
    /// Largest stamp difference for pairing a depth frame with an image, milliseconds (default 50).
    pub sync_tolerance_ms: f64,
    /// Node namespace (default `/`).
    pub namespace: String,
    /// `auto` (default) or `model`.
    pub method: Method,
    /// Segmenter folder for `method: model` (default: the first segmenter in the models directory).
    pub segmenter: Option<PathBuf>,
    /// Models directory (default: $FREESPACE_MODELS, else <repo>/models).
    pub models: Option<PathBuf>,
    /// Worker threads, each with its own models (default 1).
    pub workers: usize,
    /// Subscribe reliably instead of the sensor-data profile (best effort, keep last 1).
    pub reliable: bool,
    /// Publish `~/overlay` (rgb8).
    pub overlay: bool,
    /// Pixel cap per frame (default 40 000 000, as the HTTP server).
    pub max_pixels: usize,
    /// Seconds between statistics log lines (default 10; 0: only at exit).
    pub stats_period_s: f64,
    /// Publish `~/grid` (`nav_msgs/OccupancyGrid`; default true).
    pub grid: bool,
    /// Grid cell side, metres (default 0.05).
    pub grid_resolution: f32,
    /// Grid extent ahead of the camera, metres (default 5).
    pub grid_length: f32,
    /// Grid extent across, centred on the optical axis, metres (default 4).
    pub grid_width: f32,
    /// Camera height above the floor, metres (default: none, 0.6 assumed). With
    /// `camera_pitch` / `camera_roll` the camera's mount when there is no TF: it scales
    /// monocular depth, places the floor when no plane was fitted, and bounds the fitted plane.
    /// Setting any of the three makes the mount known.
    pub camera_height: Option<f32>,
    /// Downward pitch of the optical axis, degrees (default: none, 0 assumed).
    pub camera_pitch: Option<f32>,
    /// Roll about the optical axis, degrees, positive with the image's right side down
    /// (default: none, 0 assumed).
    pub camera_roll: Option<f32>,
    /// Read the camera's mount from `/tf_static` (default true): the pose of the camera frame
    /// in `base_frame`; the parameters above are used until (and unless) it is there.
    pub tf: bool,
    /// The robot's base frame, on the floor (REP 120 `base_footprint`; default), for the mount
    /// and `~/grid_base`.
    pub base_frame: String,
    /// The camera's frame in TF (default: none, the image's `header.frame_id`).
    pub camera_frame: Option<String>,
    /// Largest angle between a fitted floor plane and a known mount's, degrees (default 8);
    /// beyond it the fit is rejected for the grid and the cloud, and counted.
    pub plane_tolerance_deg: f64,
    /// Publish `~/points` (organized `sensor_msgs/PointCloud2`; default true).
    pub points: bool,
    /// Keep one pixel in `decimation × decimation` for `~/mask`, `~/confidence` and `~/points`
    /// (default 1: the input's resolution, `~/mask` byte-equal to `freespace label`).
    pub decimation: usize,
    /// Points farther than this from the camera are NaN, metres (default 5).
    pub max_range: f32,
    /// `/diagnostics` WARNs when the published rate falls below this while the camera delivers
    /// at least as much, Hz (default 1; 0: off).
    pub min_rate_hz: f64,
    /// `/diagnostics` WARNs when the median receipt-to-publish latency of the recent frames
    /// exceeds this, ms (default 1000; 0: off).
    pub max_latency_ms: f64,
    /// Seconds between `/diagnostics` messages (default 1; 0: none).
    pub diagnostics_period_s: f64,
    /// TCP port of the Prometheus `/metrics` listener (every interface); none (default): off.
    pub metrics_port: Option<u16>,
    /// Speed/accuracy profile of method `auto` (default `realtime`: the policy's
    /// [`Profile::Realtime`], the node's latency budget; `default`: as `freespace label`).
    pub profile: Profile,
    /// Pipeline mode: default (geometric), paper, tsutsui.
    pub mode: Option<String>,
    /// k-means clusters.
    pub k: Option<usize>,
    /// Superpixel count.
    pub superpixels: Option<usize>,
    /// JSON file of pipeline parameters (as `freespace label --params`).
    pub pipeline_params: Option<PathBuf>,
    /// Depth model folder ("none" for none; default the policy's).
    pub depth_model: Option<String>,
    /// Semantic-prior folder ("none" for none).
    pub semantic_prior: Option<String>,
    /// Features folder ("none" for none).
    pub features: Option<String>,
    /// Longer side of the working resolution (default 512).
    pub work_size: usize,
    /// Run the semantic prior once (no mirrored second run); false: as the profile says
    /// (`realtime` runs it once anyway).
    pub no_flip: bool,
    /// ONNX Runtime threads per session (0: from the cores).
    pub threads: usize,
    /// Learn online (`--learn`, default false; needs `method: model`): positives by the paper's
    /// rules from `odom_topic` (or `joint_states_topic`) and `scan_topic`, labelled by the
    /// labeller in the background, a student trained every `learn_every` positives, swapped
    /// in when it is not worse on held-out positives (see `learn`).
    pub learn: bool,
    /// `nav_msgs/Odometry` topic for `learn` (default `/odom`; `twist.linear.x` is the speed).
    pub odom_topic: String,
    /// `sensor_msgs/JointState` topic for `learn` instead of odometry (needs `wheel_radius`).
    pub joint_states_topic: Option<String>,
    /// Wheel radius, metres, for `joint_states_topic`.
    pub wheel_radius: Option<f64>,
    /// Track width, metres: odometry then gives the two wheels of a differential drive.
    pub track_width: Option<f64>,
    /// `sensor_msgs/LaserScan` topic for `learn` (default `/scan`).
    pub scan_topic: String,
    /// Train after this many new labelled positives (default 40).
    pub learn_every: usize,
    /// Most labelled positives kept (default 400).
    pub learn_keep: usize,
    /// A student goes live when its held-out IoU against the teacher is at least the live
    /// segmenter's minus this (default 0).
    pub learn_margin: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            image_topic: "/camera/image_raw".into(),
            compressed: false,
            depth_topic: None,
            camera_info_topic: None,
            sync_tolerance_ms: 50.0,
            namespace: "/".into(),
            method: Method::Auto,
            segmenter: None,
            models: None,
            workers: 1,
            reliable: false,
            overlay: false,
            max_pixels: 40_000_000,
            stats_period_s: 10.0,
            grid: true,
            grid_resolution: 0.05,
            grid_length: 5.0,
            grid_width: 4.0,
            camera_height: None,
            camera_pitch: None,
            camera_roll: None,
            tf: true,
            base_frame: "base_footprint".into(),
            camera_frame: None,
            plane_tolerance_deg: 8.0,
            points: true,
            decimation: 1,
            max_range: 5.0,
            min_rate_hz: 1.0,
            max_latency_ms: 1000.0,
            diagnostics_period_s: 1.0,
            metrics_port: None,
            profile: Profile::Realtime,
            mode: None,
            k: None,
            superpixels: None,
            pipeline_params: None,
            depth_model: None,
            semantic_prior: None,
            features: None,
            work_size: 512,
            no_flip: false,
            threads: 0,
            learn: false,
            odom_topic: "/odom".into(),
            joint_states_topic: None,
            wheel_radius: None,
            track_width: None,
            scan_topic: "/scan".into(),
            learn_every: 40,
            learn_keep: 400,
            learn_margin: 0.0,
        }
    }
}

/// Reads the node's section of a ROS 2 parameter file: `freespace:` (or `/freespace:`, the
/// namespaced `/ns/freespace:`, or the wildcard `/**:`) → `ros__parameters:`. Keys of the
/// wildcard section are overridden by the node's own.
pub fn from_yaml(text: &str, namespace: &str) -> Result<Params> {
    let doc: serde_yaml::Value = serde_yaml::from_str(text).context("not YAML")?;
    let map = doc.as_mapping().context("the file is not a mapping of node names")?;
    let ns = namespace.trim_matches('/');
    let own = [NODE_NAME.to_string(), format!("/{NODE_NAME}"), format!("/{ns}/{NODE_NAME}"), format!("{ns}/{NODE_NAME}")];
    let mut merged = serde_yaml::Mapping::new();
    let mut found = false;
    for names in [vec!["/**".to_string()], own.to_vec()] {
        for (k, v) in map {
            let Some(k) = k.as_str() else { continue };
            if !names.iter().any(|n| n == k) {
                continue;
            }
            let params = v
                .get("ros__parameters")
                .with_context(|| format!("section '{k}' has no 'ros__parameters' mapping"))?;
            let params = params.as_mapping().with_context(|| format!("'{k}: ros__parameters' is not a mapping"))?;
            for (pk, pv) in params {
                merged.insert(pk.clone(), pv.clone());
            }
            found = true;
        }
    }
    if !found {
        bail!("no '{NODE_NAME}:' (or '/**:') section with 'ros__parameters:'");
    }
    serde_yaml::from_value(serde_yaml::Value::Mapping(merged)).context("in ros__parameters")
}

/// [`from_yaml`] on a file.
pub fn from_file(path: &Path, namespace: &str) -> Result<Params> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    from_yaml(&text, namespace).with_context(|| format!("parameter file {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaml_layout() {
        let p = from_yaml(
            "/**:\n  ros__parameters:\n    workers: 3\n    overlay: true\nfreespace:\n  ros__parameters:\n    image_topic: /cam/rgb\n    workers: 2\n    method: auto\n    depth_topic: /cam/depth\n",
            "/",
        )
        .unwrap();
        assert_eq!(p.image_topic, "/cam/rgb");
        assert_eq!(p.workers, 2);
        assert!(p.overlay);
        assert_eq!(p.depth_topic.as_deref(), Some("/cam/depth"));
        assert_eq!(p.max_pixels, 40_000_000);
        assert!(p.grid && p.metrics_port.is_none());
        let p = from_yaml("freespace:\n  ros__parameters:\n    grid_resolution: 0.1\n    grid_length: 3.0\n    camera_height: 0.3\n    metrics_port: 9100\n    grid: false\n", "/").unwrap();
        assert_eq!((p.grid_resolution, p.grid_length, p.grid_width, p.camera_height), (0.1, 3.0, 4.0, Some(0.3)));
        assert_eq!((p.metrics_port, p.grid), (Some(9100), false));
        let e = from_yaml("freespace:\n  ros__parameters:\n    image_topik: x\n", "/").unwrap_err();
        assert!(format!("{e:#}").contains("image_topik"), "{e:#}");
        assert!(from_yaml("other:\n  ros__parameters: {}\n", "/").is_err());
        let p = from_yaml("/robot/freespace:\n  ros__parameters:\n    k: 4\n", "/robot").unwrap();
        assert_eq!((p.k, p.profile), (Some(4), Profile::Realtime));
        let p = from_yaml("freespace:\n  ros__parameters:\n    profile: default\n", "/").unwrap();
        assert_eq!(p.profile, Profile::Default);
        let e = from_yaml("freespace:\n  ros__parameters:\n    profile: fast\n", "/").unwrap_err();
        assert!(format!("{e:#}").contains("fast") && format!("{e:#}").contains("realtime"), "{e:#}");
    }
}
