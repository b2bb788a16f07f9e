//! `--learn` over several rounds, with and without the warm start (`LearnConfig::warm_start`):
//! the same simulated drive (seed 11, 4 minutes at 5 Hz, 320×240, a student every 40
//! positives) streamed into the learner twice; per round, the training time, the held-out
//! agreement of the candidate and the live segmenter with the teacher, and the candidate's mean
//! IoU on the drive's exact masks. A measurement (about 20 minutes on 2 cores), so ignored in
//! the suite:
//!
//!     cargo test --release -p freespace-ros2 --test learn_warm -- --ignored --nocapture --test-threads 1
//!
//! Each run asserts what must hold whatever the timings: rounds ran and none failed, a warm run
//! warm-starts at least one round after the first swap (a cold one none), each installed model's
//! provenance says where it started from, and the last live segmenter beats the initial one on
//! the exact masks. Skips when the models are absent.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use freespace_core::drive::{Drive, DriveParams};
use freespace_core::image::{Mask, RgbImage};
use freespace_ros2::learn::{LearnConfig, LearnPaths, Learner};
use freespace_ros2::params::{Method, Params};
use freespace_ros2::process::Engine;

mod drive_common;
use drive_common::{feed, linked_models, mean_iou, real_models, SEGMENTER};

fn run(warm: bool) {
    let Some(real) = real_models(&["deeplabv3_ade20k"]) else { return };
    let tmp = tempfile::tempdir().unwrap();
    let models = linked_models(&real, tmp.path());
    let initial = models.join(SEGMENTER);
    let drive = Drive::new(&DriveParams { seed: 11, duration_s: 240.0, width: 320, height: 240, camera_hz: 5.0, ..DriveParams::default() });
    let cfg = LearnConfig { every: 40, queue: 4096, warm_start: warm, ..LearnConfig::default() };
    let teacher_params = Params { method: Method::Auto, profile: freespace_labeller::policy::Profile::Default, models: Some(models.clone()), threads: 1, ..Params::default() };
    let lines: Arc<Mutex<Vec<String>>> = Arc::default();
    let l2 = lines.clone();
    let work = tmp.path().join("work");
    let t0 = Instant::now();
    let learner = Learner::start(
        cfg,
        LearnPaths { models_dir: models.clone(), work_dir: work.clone() },
        Some(initial.clone()),
        Box::new(move || Engine::load(&teacher_params, &|l| eprintln!("teacher: {l}"))),
        Arc::new(move |l: String| {
            eprintln!("[{:.0} s] {l}", t0.elapsed().as_secs_f64());
            l2.lock().unwrap().push(l);
        }),
    )
    .unwrap();
    let mut eval: Vec<(RgbImage, Mask)> = Vec::new();
    for ev in drive.events() {
        if let Some(i) = feed(&learner, &drive, ev) {
            let f = drive.frame(i).unwrap();
            learner.frame(f.stamp_ns, &f.scene.rgb);
            if i % 10 == 4 {
                eval.push((f.scene.rgb.clone(), f.scene.free.clone()));
            }
        }
    }
    // Every positive labelled, and the round it may start finished.
    let stats = learner.stats().clone();
    let get = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
    let deadline = Instant::now() + Duration::from_secs(3600);
    let settled = |s: &freespace_ros2::learn::LearnStats| get(&s.labelled) + get(&s.teacher_failed) >= get(&s.positives) && s.training.load(Ordering::Acquire) == 0;
    while (learner.backlog().1 > 0 || !settled(&stats)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
    }
    let values = stats.values();
    let live = learner.live().current().1;
    learner.stop();
    eprintln!("learner ({}): {values:?}", if warm { "warm start" } else { "cold start" });
    let rounds = get(&stats.rounds);
    assert!(rounds >= 2, "{values:?}");
    assert_eq!(get(&stats.failed), 0, "{values:?}");
    let swaps = get(&stats.swaps);
    assert!(swaps >= 1, "{values:?}");
    if warm {
        assert!(get(&stats.warm_rounds) >= 1, "no round after the first swap warm-started: {values:?}");
    } else {
        assert_eq!(get(&stats.warm_rounds), 0, "{values:?}");
    }
    // Per round: its candidate on the exact masks.
    let initial_iou = mean_iou(&initial, &eval);
    let round_of = |p: &Path| p.file_name().and_then(|n| n.to_str()).and_then(|n| n.strip_prefix("round-")).and_then(|n| n.parse::<usize>().ok());
    let mut round_dirs: Vec<PathBuf> = std::fs::read_dir(&work).unwrap().map(|e| e.unwrap().path()).filter(|p| round_of(p).is_some()).collect();
    round_dirs.sort_by_key(|p| round_of(p));
    assert_eq!(round_dirs.len() as u64, rounds, "{}", work.display());
    eprintln!("{} mode: exact masks of {} drive frames, initial segmenter {initial_iou:.3}", if warm { "warm" } else { "cold" }, eval.len());
    for (d, line) in round_dirs.iter().zip(lines.lock().unwrap().iter().filter(|l| l.starts_with("learn: round"))) {
        let m = d.join("model");
        if m.join("manifest.toml").is_file() {
            eprintln!("  {}: candidate {:.3} on the exact masks | {line}", d.display(), mean_iou(&m, &eval));
        }
    }
    for e in std::fs::read_dir(&models).unwrap() {
        let p = e.unwrap().path().join("provenance.json");
        if let Ok(t) = std::fs::read_to_string(&p) {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            assert!(v.get("warm_start_from").is_some() && v.get("train_s").is_some(), "{v}");
            assert_eq!(v["warm_start_from"].is_string(), v["recipe"]["init"].is_string(), "{v}");
            assert!(!warm || v["round"].as_u64() == Some(1) || v["warm_start_from"].is_string(), "{v}");
        }
    }
    let learned = live.unwrap();
    let after = mean_iou(&learned, &eval);
    eprintln!("{} mode: the last live segmenter {} scores {after:.3} (initial {initial_iou:.3})", if warm { "warm" } else { "cold" }, learned.display());
    assert!(after > initial_iou + 0.05, "learned {after:.3} vs initial {initial_iou:.3}");
}

#[test]
#[ignore = "a measurement of about 10 minutes on 2 cores: run with --ignored"]
fn rounds_warm_started_from_the_live_head() {
    run(true);
}

#[test]
#[ignore = "a measurement of about 10 minutes on 2 cores: run with --ignored"]
fn rounds_trained_from_the_recipes_initialisation() {
    run(false);
}
