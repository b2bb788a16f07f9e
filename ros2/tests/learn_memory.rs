//! `--learn`'s memory on a long simulated drive, alone in its test binary so the RSS it reads is
//! the learner's. Skips when the models are absent.

use std::sync::Arc;

use freespace_core::drive::{Drive, DriveParams};
use freespace_labeller::models::SegmenterModel;
use freespace_ros2::learn::{LearnConfig, LearnPaths, Learner};
use freespace_ros2::process::Engine;

mod drive_common;
use drive_common::{feed, linked_models, real_models, rss_mb, session, SEGMENTER};

/// A long drive with a teacher that never catches up (the queue and the kept frames bounded,
/// no training): the learner's memory stays flat.
#[test]
fn memory_stays_bounded_over_a_long_drive() {
    let Some(real) = real_models(&[]) else { return };
    let tmp = tempfile::tempdir().unwrap();
    let models = linked_models(&real, tmp.path());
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
        if let Some(i) = feed(&learner, &drive, ev) {
            let f = drive.frame(i).unwrap();
            learner.frame(f.stamp_ns, &f.scene.rgb);
            if i == n / 3 || i + 1 == n {
                rss.push(rss_mb());
            }
            let (pending, queued) = learner.backlog();
            assert!(pending <= 16 && queued <= 8, "{pending} pending, {queued} queued");
        }
    }
    let values = learner.stats().values();
    learner.stop();
    eprintln!("RSS at a third of the drive {:.1} MB, at the end {:.1} MB; {values:?}", rss[0], rss[1]);
    assert!(values.iter().any(|(k, v)| *k == "positives" && *v > 200.0), "{values:?}");
    assert!(rss[1] - rss[0] < 40.0, "RSS grew from {:.1} to {:.1} MB", rss[0], rss[1]);
}
