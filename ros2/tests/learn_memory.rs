//! `--learn`'s memory on a long simulated drive, alone in its test binary so the RSS it reads is
//! the learner's. Skips when the models are absent.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use freespace_core::drive::{Drive, DriveParams, Event};
use freespace_labeller::models::SegmenterModel;
use freespace_labeller::runtime::SessionConfig;
use freespace_logs::msgs::LaserScan;
use freespace_ros2::learn::{LearnConfig, LearnPaths, Learner};
use freespace_ros2::process::Engine;

const SEGMENTER: &str = "deeplabv3_ade20k_walkable_257x193";

fn real_models() -> Option<PathBuf> {
    let dir = freespace_labeller::models::default_models_dir();
    if dir.join(SEGMENTER).join("manifest.toml").is_file() && dir.join("deeplabv3_ade20k_features").join("manifest.toml").is_file() {
        Some(dir)
    } else {
        eprintln!("SKIP: {SEGMENTER} and deeplabv3_ade20k_features are not installed in {} (run scripts/setup.sh)", dir.display());
        None
    }
}

fn linked_models(real: &Path, dir: &Path) {
    for e in std::fs::read_dir(real).unwrap() {
        let e = e.unwrap();
        if e.path().join("manifest.toml").is_file() {
            std::os::unix::fs::symlink(e.path(), dir.join(e.file_name())).unwrap();
        }
    }
}

fn rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0) / 1024.0
}

fn session() -> SessionConfig {
    SessionConfig { spinning: false, ..SessionConfig::with_threads(1) }
}

fn scan_of(d: &Drive, i: usize) -> Option<LaserScan> {
    let s = d.scan(i)?;
    Some(LaserScan { stamp: s.stamp_ns, angle_min: Drive::laser_angle_min(), angle_increment: Drive::laser_angle_increment(), range_min: 0.05, range_max: 25.0, ranges: s.ranges })
}

/// A long drive with a teacher that never catches up (the queue and the kept frames bounded,
/// no training): the learner's memory stays flat.
#[test]
fn memory_stays_bounded_over_a_long_drive() {
    let Some(real) = real_models() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let models = tmp.path().join("models");
    std::fs::create_dir(&models).unwrap();
    linked_models(&real, &models);
    let initial = models.join(SEGMENTER);
    let drive = Drive::new(&DriveParams { seed: 3, duration_s: 900.0, width: 160, height: 120, camera_hz: 10.0, ..DriveParams::default() });
    let cfg = LearnConfig { every: usize::MAX, keep: 50, queue: 8, ..LearnConfig::default() };
    // The default segmenter as a (fast) teacher: this test is about memory, not quality.
    let seg = initial.clone();
    let learner = Learner::start(
        cfg,
        LearnPaths { models_dir: models.clone(), work_dir: tmp.path().join("work") },
        Some(initial.clone()),
        Box::new(move || Ok(Engine::Model(Box::new(SegmenterModel::open(&seg, &session())?)))),
        Arc::new(|l| eprintln!("{l}")),
    )
    .unwrap();
    let n = drive.frame_count();
    let mut rss = Vec::new();
    for ev in drive.events() {
        match ev {
            Event::Odom(i) => {
                let o = drive.odometry()[i];
                learner.odometry(o.stamp_ns, o.v, o.omega);
            }
            Event::Scan(i) => learner.laser(&scan_of(&drive, i).unwrap()),
            Event::Frame(i) => {
                let f = drive.frame(i).unwrap();
                learner.frame(f.stamp_ns, &f.scene.rgb);
                if i == n / 3 || i + 1 == n {
                    rss.push(rss_mb());
                }
                let (pending, queued) = learner.backlog();
                assert!(pending <= 16 && queued <= 8, "{pending} pending, {queued} queued");
            }
        }
    }
    let values = learner.stats().values();
    learner.stop();
    eprintln!("RSS at a third of the drive {:.1} MB, at the end {:.1} MB; {values:?}", rss[0], rss[1]);
    assert!(values.iter().any(|(k, v)| *k == "positives" && *v > 200.0), "{values:?}");
    assert!(rss[1] - rss[0] < 40.0, "RSS grew from {:.1} to {:.1} MB", rss[0], rss[1]);
}
