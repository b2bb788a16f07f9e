//! What the `--learn` tests share: the installed models (or a skip), a models directory the
//! learner may install into, the simulated drive's laser scans, one-thread sessions.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use freespace_core::drive::{Drive, Event};
use freespace_core::image::{Mask, RgbImage};
use freespace_core::metrics::confusion;
use freespace_labeller::models::SegmenterModel;
use freespace_labeller::runtime::SessionConfig;
use freespace_logs::msgs::LaserScan;
use freespace_ros2::learn::Learner;

/// The fresh install's default segmenter, the live one at start.
pub const SEGMENTER: &str = "deeplabv3_ade20k_walkable_257x193";

/// The installed models directory when it holds `need` (and the segmenter and the recipe's
/// features model); else prints why the test skips.
pub fn real_models(need: &[&str]) -> Option<PathBuf> {
    let dir = freespace_labeller::models::default_models_dir();
    let all: Vec<&str> = [SEGMENTER, "deeplabv3_ade20k_features"].iter().chain(need).copied().collect();
    if all.iter().all(|m| dir.join(m).join("manifest.toml").is_file()) {
        Some(dir)
    } else {
        eprintln!("SKIP: the models {all:?} are not installed in {} (run scripts/setup.sh)", dir.display());
        None
    }
}

/// `<tmp>/models`, a models directory of links to the installed models, which the learner may
/// install into.
pub fn linked_models(real: &Path, tmp: &Path) -> PathBuf {
    let dir = tmp.join("models");
    std::fs::create_dir(&dir).unwrap();
    for e in std::fs::read_dir(real).unwrap() {
        let e = e.unwrap();
        if e.path().join("manifest.toml").is_file() {
            std::os::unix::fs::symlink(e.path(), dir.join(e.file_name())).unwrap();
        }
    }
    dir
}

/// One ONNX Runtime thread, no spinning.
pub fn session() -> SessionConfig {
    SessionConfig { spinning: false, ..SessionConfig::with_threads(1) }
}

/// Scan `i` of the drive as the node hands it to the learner.
pub fn scan_of(d: &Drive, i: usize) -> Option<LaserScan> {
    let s = d.scan(i)?;
    Some(LaserScan { stamp: s.stamp_ns, angle_min: Drive::laser_angle_min(), angle_increment: Drive::laser_angle_increment(), range_min: 0.05, range_max: 25.0, ranges: s.ranges })
}

/// This process's resident memory, MB (`/proc/self/status`).
pub fn rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0) / 1024.0
}

/// Gives one drive event to the learner as the node would: odometry and scans directly; a
/// frame's index is returned for the caller to render and hand over.
pub fn feed(learner: &Learner, drive: &Drive, ev: Event) -> Option<usize> {
    match ev {
        Event::Odom(i) => {
            let o = drive.odometry()[i];
            learner.odometry(o.stamp_ns, o.v, o.omega);
            None
        }
        Event::Scan(i) => {
            learner.laser(&scan_of(drive, i).expect("the drive's own scan index"));
            None
        }
        Event::Frame(i) => Some(i),
    }
}

/// Mean IoU of the segmenter folder `model` over `frames` (photo, exact free-space mask).
pub fn mean_iou(model: &Path, frames: &[(RgbImage, Mask)]) -> f64 {
    let mut s = SegmenterModel::open(model, &session()).unwrap();
    let mut sum = 0.0;
    for (rgb, gt) in frames {
        let seg = s.predict(rgb).unwrap();
        sum += confusion(&seg.argmax, gt, None).unwrap().iou();
    }
    sum / frames.len() as f64
}
