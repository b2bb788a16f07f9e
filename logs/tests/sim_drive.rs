//! The simulated drive as a log: `positives` on it picks the frames its ground truth says, the
//! bytes are a function of the seed, and the independent `rosbags` reader reads every message
//! (skipped, with a message, without `python3 -c "import rosbags"`).

use std::path::{Path, PathBuf};
use std::process::Command;

use freespace_core::drive::{Drive, DriveParams, TruthRule};
use freespace_logs::sim_drive::{
    write_sim_drive, DepthEncoding, SimDriveOptions, CAMERA_INFO_TOPIC, DEPTH_INFO_TOPIC,
    DEPTH_TOPIC, IMAGE_TOPIC, MASK_TOPIC, ODOM_TOPIC, SCAN_TOPIC,
};
use freespace_logs::{scan, Label, LaserWindow, NullSink, PositivesConfig, Rule};
use serde_json::Value;

fn params(seed: u64, secs: f64, w: usize, h: usize) -> DriveParams {
    DriveParams {
        seed,
        duration_s: secs,
        width: w,
        height: h,
        ..DriveParams::default()
    }
}

fn write(dir: &Path, name: &str, p: &DriveParams, opts: &SimDriveOptions) -> (Drive, PathBuf) {
    let path = dir.join(name);
    let (drive, report) = write_sim_drive(p, opts, &path, &mut |_, _| {}).unwrap();
    assert_eq!(report.frames, drive.frame_count());
    (drive, path)
}

fn config(auto: bool) -> PositivesConfig {
    if auto {
        return PositivesConfig::default();
    }
    PositivesConfig {
        image_topic: Some(IMAGE_TOPIC.into()),
        wheel_topic: Some(ODOM_TOPIC.into()),
        laser_topic: Some(SCAN_TOPIC.into()),
        ..PositivesConfig::default()
    }
}

/// `positives` (the paper's rules, `--laser-window window`) against the drive's ground truth:
/// every frame whose truth is certain gets exactly its label; the others (violations shorter
/// than a sample period or within one of the window's ends) are few.
#[test]
fn positives_pick_exactly_the_ground_truth_frames() {
    let dir = tempfile::tempdir().unwrap();
    for seed in 0..3u64 {
        let (drive, path) = write(dir.path(), &format!("d{seed}.mcap"), &params(seed, 180.0, 96, 72), &SimDriveOptions::default());
        let report = scan(std::slice::from_ref(&path), &config(seed == 2), &mut NullSink, &mut |_| {}).unwrap();
        assert!(report.first_error().is_none());
        let used = &report.files[0].topics;
        assert_eq!(used.image.as_ref().map(|t| t.0.as_str()), Some(IMAGE_TOPIC), "seed {seed}");
        assert_eq!(report.frames.len(), drive.frame_count());
        let (mut pos, mut uncertain, mut disagree, mut by_rule) = (0, 0, 0, [0usize; 3]);
        for (i, f) in report.frames.iter().enumerate() {
            let (stamp, _, truth) = drive.frame_info(i).unwrap();
            assert_eq!(f.stamp_ns, stamp);
            assert_eq!(f.log_time_ns, stamp as u64);
            let picked = f.label == Label::Positive;
            if !truth.certain {
                uncertain += 1;
                disagree += usize::from(picked != truth.positive);
                continue;
            }
            assert_eq!(
                picked, truth.positive,
                "seed {seed} frame {i}: rules {:?}, truth {truth:?}",
                f.decision
            );
            if picked {
                pos += 1;
            }
            // With the speed above the threshold all through the window, the rules see the
            // obstacle.
            match (truth.failed, f.decision.failed) {
                (Some(TruthRule::Obstacle), r) => {
                    assert_eq!(r, Some(Rule::Obstacle), "seed {seed} frame {i}");
                    by_rule[2] += 1;
                }
                // A speed dip shorter than the odometry's period may be missed, the obstacle not.
                (Some(TruthRule::Speed), _) => by_rule[1] += 1,
                (Some(TruthRule::Coverage), _) => by_rule[0] += 1,
                _ => {}
            }
        }
        let n = report.frames.len();
        eprintln!("seed {seed}: {n} frames, {pos} positive, {uncertain} uncertain ({disagree} labelled otherwise), failed (coverage, speed, obstacle) {by_rule:?}");
        assert!(pos > n / 6 && pos < n * 2 / 3, "seed {seed}: {pos} of {n}");
        assert!(by_rule[1] > n / 10 && by_rule[2] > n / 20, "seed {seed}: {by_rule:?}");
        assert!(uncertain <= n / 25, "seed {seed}: {uncertain} of {n} uncertain");
    }
}

/// The looser `--laser-window frame` reading keeps every frame the window reading keeps.
#[test]
fn frame_reading_keeps_a_superset() {
    let dir = tempfile::tempdir().unwrap();
    let (_, path) = write(dir.path(), "d.mcap", &params(4, 120.0, 64, 48), &SimDriveOptions::default());
    let w = scan(std::slice::from_ref(&path), &config(false), &mut NullSink, &mut |_| {}).unwrap();
    let cfg = PositivesConfig {
        laser_window: LaserWindow::Frame,
        ..config(false)
    };
    let f = scan(&[path], &cfg, &mut NullSink, &mut |_| {}).unwrap();
    let pos = |r: &freespace_logs::Report| r.frames.iter().map(|f| f.label == Label::Positive).collect::<Vec<_>>();
    let (pw, pf) = (pos(&w), pos(&f));
    assert!(pw.iter().zip(&pf).all(|(a, b)| !a || *b));
    assert!(pf.iter().filter(|p| **p).count() > pw.iter().filter(|p| **p).count());
}

#[test]
fn the_same_seed_writes_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let opts = SimDriveOptions {
        depth: Some(DepthEncoding::Float32),
        masks: true,
    };
    let p = params(9, 30.0, 64, 48);
    let (_, a) = write(dir.path(), "a.mcap", &p, &opts);
    let (_, b) = write(dir.path(), "b.mcap", &p, &opts);
    let (_, c) = write(dir.path(), "c.mcap", &DriveParams { seed: 10, ..p }, &opts);
    let read = |p: &Path| std::fs::read(p).unwrap();
    assert_eq!(read(&a), read(&b));
    assert_ne!(read(&a), read(&c));
}

#[test]
fn rosbags_reads_every_message_with_its_schema() {
    let dir = tempfile::tempdir().unwrap();
    let opts = SimDriveOptions {
        depth: Some(DepthEncoding::Mm16),
        masks: true,
    };
    let (drive, path) = write(dir.path(), "d.mcap", &params(3, 40.0, 64, 48), &opts);
    let out = dir.path().join("read.json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/sim_drive_read.py");
    match Command::new("python3").arg(&script).arg(&path).arg(&out).output() {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr);
            if err.contains("No module named 'rosbags'") {
                eprintln!("SKIP: rosbags is not installed (pip install rosbags)");
                return;
            }
            panic!("rosbags failed on the drive: {err}");
        }
        Err(e) => {
            eprintln!("SKIP: python3 not available ({e}); pip install rosbags");
            return;
        }
    }
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let topics = v["topics"].as_object().unwrap();
    let (nf, no, ns) = (drive.frame_count() as u64, drive.odometry().len() as u64, drive.scan_count() as u64);
    let want = [
        (IMAGE_TOPIC, "sensor_msgs/msg/Image", nf),
        (CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", nf),
        (DEPTH_TOPIC, "sensor_msgs/msg/Image", nf),
        (DEPTH_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", nf),
        (MASK_TOPIC, "sensor_msgs/msg/Image", nf),
        (ODOM_TOPIC, "nav_msgs/msg/Odometry", no),
        (SCAN_TOPIC, "sensor_msgs/msg/LaserScan", ns),
    ];
    assert_eq!(topics.len(), want.len(), "{:?}", topics.keys().collect::<Vec<_>>());
    for (topic, ty, n) in want {
        let t = &topics[topic];
        assert_eq!(t["type"], ty, "{topic}");
        assert_eq!(t["count"].as_u64(), Some(n), "{topic}");
        let stamps: Vec<i64> = t["stamps"].as_array().unwrap().iter().map(|s| s.as_i64().unwrap()).collect();
        let logs: Vec<i64> = t["log_times"].as_array().unwrap().iter().map(|s| s.as_i64().unwrap()).collect();
        assert_eq!(stamps, logs, "{topic}: header stamps are the log times");
        assert!(stamps.windows(2).all(|w| w[0] < w[1]), "{topic}: stamps increase");
    }
    let frame_stamps: Vec<i64> = (0..drive.frame_count()).map(|i| drive.frame_info(i).unwrap().0).collect();
    let got: Vec<i64> = topics[IMAGE_TOPIC]["stamps"].as_array().unwrap().iter().map(|s| s.as_i64().unwrap()).collect();
    assert_eq!(got, frame_stamps);
    let odo: Vec<i64> = topics[ODOM_TOPIC]["stamps"].as_array().unwrap().iter().map(|s| s.as_i64().unwrap()).collect();
    assert_eq!(odo, drive.odometry().iter().map(|o| o.stamp_ns).collect::<Vec<_>>());
    assert_eq!(topics[IMAGE_TOPIC]["image"], serde_json::json!([64, 48, "rgb8", 192, 64 * 48 * 3]));
    assert_eq!(topics[DEPTH_TOPIC]["image"], serde_json::json!([64, 48, "16UC1", 128, 64 * 48 * 2]));
    assert_eq!(topics[MASK_TOPIC]["image"], serde_json::json!([64, 48, "mono8", 64, 64 * 48]));
    assert_eq!(topics[IMAGE_TOPIC]["frame_ids"], serde_json::json!(["camera_color_optical_frame"]));
    assert_eq!(topics[ODOM_TOPIC]["frame_ids"], serde_json::json!(["odom"]));
    assert_eq!(topics[ODOM_TOPIC]["child_frame_ids"], serde_json::json!(["base_link"]));
    assert_eq!(topics[SCAN_TOPIC]["frame_ids"], serde_json::json!(["laser"]));
    let k = drive.intrinsics();
    let kk: Vec<f64> = topics[CAMERA_INFO_TOPIC]["k"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let want_k = [k.fx_px as f64, 0.0, k.cx_px as f64 - 0.5, 0.0, k.fy_px as f64, k.cy_px as f64 - 0.5, 0.0, 0.0, 1.0];
    assert!(kk.len() == 9 && kk.iter().zip(want_k).all(|(a, b)| (a - b).abs() < 1e-9), "{kk:?}");
    let s = topics[SCAN_TOPIC]["scan"].as_array().unwrap();
    assert_eq!(s[5].as_u64(), Some(541));
    assert!((s[0].as_f64().unwrap() + 135f64.to_radians()).abs() < 1e-6);
    assert!((s[1].as_f64().unwrap() - 135f64.to_radians()).abs() < 1e-5);
    let v_ros: Vec<f64> = topics[ODOM_TOPIC]["v"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(v_ros.len(), drive.odometry().len());
    assert!(v_ros.iter().zip(drive.odometry()).all(|(a, o)| (a - o.v).abs() < 1e-12));
}
