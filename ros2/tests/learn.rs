//! `--learn` in process, on the simulated drive (`freespace_core::drive`): frames, odometry and
//! laser scans stream into the learner in stamp order while a live worker labels every frame
//! with the live segmenter and swaps it when the learner says so.
//!
//! Needs the installed models (the teacher's, the recipe's features model and the default
//! segmenter); skips with a message when they are absent.

use std::sync::Arc;
use std::time::{Duration, Instant};

use freespace_core::drive::{Drive, DriveParams};
use freespace_core::image::{Mask, RgbImage};
use freespace_labeller::models::SegmenterModel;
use freespace_ros2::learn::{LearnConfig, LearnPaths, Learner};
use freespace_ros2::params::{Method, Params};
use freespace_ros2::process::Engine;

mod drive_common;
use drive_common::{feed, linked_models, mean_iou, real_models, session, SEGMENTER};

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The drive's positives are labelled by the teacher, a student is trained, beats the live
/// segmenter on the held-out positives, is installed with its provenance and goes live; on the
/// drive's exact masks the learned segmenter beats the initial one.
#[test]
fn the_node_learns_the_building_it_drives_through() {
    let Some(real) = real_models(&["deeplabv3_ade20k"]) else { return };
    let tmp = tempfile::tempdir().unwrap();
    let models = linked_models(&real, tmp.path());
    let initial = models.join(SEGMENTER);

    let drive = Drive::new(&DriveParams { seed: 11, duration_s: 100.0, width: 320, height: 240, camera_hz: 5.0, ..DriveParams::default() });
    // The drive is fed faster than real time: a queue that holds every positive.
    let cfg = LearnConfig { every: 40, queue: 4096, ..LearnConfig::default() };
    let teacher_params = Params { method: Method::Auto, profile: freespace_labeller::policy::Profile::Default, models: Some(models.clone()), threads: 1, ..Params::default() };
    let log: Arc<dyn Fn(String) + Send + Sync> = Arc::new(|l| eprintln!("{l}"));
    let learner = Learner::start(
        cfg,
        LearnPaths { models_dir: models.clone(), work_dir: tmp.path().join("work") },
        Some(initial.clone()),
        Box::new(move || Engine::load(&teacher_params, &|l| eprintln!("teacher: {l}"))),
        log,
    )
    .unwrap();

    // The live path without learning first, on the same frames (the baseline of the latency
    // while learning below; reported, not asserted).
    let mut live = SegmenterModel::open(&initial, &session()).unwrap();
    let mut alone = Vec::new();
    for i in 0..drive.frame_count() {
        let f = drive.frame(i).unwrap();
        let t0 = Instant::now();
        let _ = live.predict(&f.scene.rgb).unwrap();
        alone.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    // The live path: every frame through the live segmenter, swapped between frames.
    let mut generation = 0;
    let mut latencies = Vec::new();
    let mut eval: Vec<(RgbImage, Mask)> = Vec::new();
    for ev in drive.events() {
        if let Some(i) = feed(&learner, &drive, ev) {
            let f = drive.frame(i).unwrap();
            learner.frame(f.stamp_ns, &f.scene.rgb);
            let t0 = Instant::now();
            let _ = live.predict(&f.scene.rgb).unwrap();
            latencies.push(t0.elapsed().as_secs_f64() * 1e3);
            if i % 5 == 2 {
                eval.push((f.scene.rgb.clone(), f.scene.free.clone()));
            }
            if learner.live().generation() != generation {
                let (g, folder) = learner.live().current();
                live = SegmenterModel::open(folder.as_ref().unwrap(), &session()).unwrap();
                generation = g;
            }
        }
    }
    // The drive is over: wait until the teacher has labelled every positive and a round ran.
    let stats = learner.stats().clone();
    let deadline = Instant::now() + Duration::from_secs(1500);
    let get = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
    while (learner.backlog().1 > 0 || get(&stats.rounds) == 0) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    let values = stats.values();
    eprintln!("learner: {values:?}");
    assert!(get(&stats.positives) >= 40, "{values:?}");
    assert!(get(&stats.rounds) >= 1, "no round within the deadline: {values:?}");
    assert_eq!(get(&stats.failed), 0, "{values:?}");
    assert!(get(&stats.swaps) >= 1, "the student did not go live: {values:?}");
    let (g, folder) = learner.live().current();
    assert!(g >= 1);
    let learned = folder.unwrap();
    assert!(learned.starts_with(&models) && learned.join("provenance.json").is_file(), "{}", learned.display());
    let prov: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(learned.join("provenance.json")).unwrap()).unwrap();
    assert!(prov["training_positives"].as_u64().unwrap() >= 20, "{prov}");
    learner.stop();

    let before = mean_iou(&initial, &eval);
    let after = mean_iou(&learned, &eval);
    let p50 = percentile(&mut latencies.clone(), 0.5);
    let p95 = percentile(&mut latencies, 0.95);
    let (a50, a95) = (percentile(&mut alone.clone(), 0.5), percentile(&mut alone, 0.95));
    eprintln!("exact masks of {} drive frames: initial {before:.3}, learned {after:.3}; live path p50 {p50:.1} ms, p95 {p95:.1} ms while learning (without learning: p50 {a50:.1} ms, p95 {a95:.1} ms)", eval.len());
    assert!(after > before + 0.05, "learned {after:.3} vs initial {before:.3}");
}
