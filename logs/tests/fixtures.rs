//! End-to-end tests on logs written by the independent `rosbags` writer
//! (`logs/fixtures/gen_fixtures.py`), with labels computed by its reference
//! implementation. Skipped, with a message, when `python3 -c "import rosbags"`
//! fails: `pip install rosbags pillow`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use freespace_logs::{
    extract_positives, list_topics, scan, suggest_topics, Label, LogError, NullSink,
    PositivesConfig, Report,
};
use serde_json::Value;

fn fixtures() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        let tmp = Path::new(env!("CARGO_TARGET_TMPDIR"));
        // Fixtures of earlier runs (older than 10 min) are removed.
        if let Ok(rd) = std::fs::read_dir(tmp) {
            for e in rd.flatten() {
                let old = e
                    .metadata()
                    .and_then(|m| m.modified())
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .is_some_and(|d| d.as_secs() > 600);
                if old && e.file_name().to_string_lossy().starts_with("fixtures-") {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let out = tmp.join(format!("fixtures-{}", std::process::id()));
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/gen_fixtures.py");
        let res = Command::new("python3")
            .arg(&script)
            .arg("--out")
            .arg(&out)
            .output();
        match res {
            Ok(o) if o.status.success() => Some(out),
            Ok(o) => {
                eprintln!(
                    "SKIP: fixture generation failed (pip install rosbags pillow): {}",
                    String::from_utf8_lossy(&o.stderr)
                );
                None
            }
            Err(e) => {
                eprintln!("SKIP: python3 not available ({e}); pip install rosbags pillow");
                None
            }
        }
    })
    .as_deref()
}

macro_rules! need_fixtures {
    () => {
        match fixtures() {
            Some(d) => d,
            None => return,
        }
    };
}

fn expected(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap()
}

fn run(path: &Path, cfg: &PositivesConfig) -> Report {
    scan(&[path.to_path_buf()], cfg, &mut NullSink, &mut |_| {}).unwrap()
}

fn joint_cfg() -> PositivesConfig {
    PositivesConfig {
        image_topic: Some("/camera/color/image_raw".into()),
        wheel_topic: Some("/joint_states".into()),
        laser_topic: Some("/scan".into()),
        wheel_radius: Some(0.1),
        wheel_joints: vec!["left_wheel".into(), "right_wheel".into()],
        ..PositivesConfig::default()
    }
}

#[test]
fn labels_match_reference_exactly_for_every_format() {
    let dir = need_fixtures!();
    let exp = expected(dir);
    let mut checked = 0;
    for (name, fx) in exp.as_object().unwrap() {
        for case in fx["cases"].as_array().unwrap() {
            let cfg: PositivesConfig = serde_json::from_value(case["config"].clone()).unwrap();
            let report = run(&dir.join(name), &cfg);
            assert!(
                report.first_error().is_none(),
                "{name}: {:?}",
                report.first_error()
            );
            let labels = case["labels"].as_array().unwrap();
            assert_eq!(report.frames.len(), labels.len(), "{name}: frame count");
            for (f, l) in report.frames.iter().zip(labels) {
                assert_eq!(f.index, l["index"].as_u64().unwrap(), "{name}");
                assert_eq!(f.stamp_ns, l["stamp_ns"].as_i64().unwrap(), "{name}");
                let want = l["failed"].as_str();
                let got = f.decision.failed.map(|r| r.as_str());
                assert_eq!(
                    got, want,
                    "{name} frame {} at {} ns: {:?}",
                    f.index, f.stamp_ns, f.decision
                );
                assert_eq!(f.label == Label::Positive, want.is_none());
            }
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} cases");
}

#[test]
fn exact_drive_positives_follow_segments() {
    // Jitter-free script: positives are exactly the frames whose 2.5 s window
    // lies inside a fast forward/turning stretch, minus the obstacle.
    let dir = need_fixtures!();
    let r = run(&dir.join("drive_exact.bag"), &joint_cfg());
    let pos: Vec<f64> = r
        .frames
        .iter()
        .filter(|f| f.label == Label::Positive)
        .map(|f| (f.stamp_ns - 1_700_000_000_000_000_000) as f64 / 1e9)
        .collect();
    let inside = |a: f64, b: f64| pos.iter().filter(|&&t| t >= a && t <= b).count();
    // 1.25 ..= 8.65 (1.15 too with --laser-window frame: the first scan is at 0.015 s, so the
    // default window reading lacks laser coverage of 1.15 s's window).
    assert_eq!(inside(0.0, 10.0), 75);
    assert_eq!(inside(10.0, 14.0), 0); // stop
    assert_eq!(inside(14.0, 24.0), 75); // 15.25 ..= 22.65
    assert_eq!(inside(24.0, 28.0), 0); // reverse
    assert_eq!(inside(38.0, 44.0), 60); // turning in place counts
    assert_eq!(inside(32.9, 34.9), 0); // obstacle in the sector
    assert_eq!(inside(46.0, 50.0), 0); // slow stretch, then the log ends
                                       // 294 with --laser-window frame: the window reading also drops the 24 frames within 1.25 s
                                       // of the obstacle (laser_window_modes_differ_only_near_the_obstacle) and 1.15 s.
    assert_eq!(pos.len(), 269);
    assert_eq!(pos.first().copied(), Some(1.25));
}

#[test]
fn writes_pngs_for_every_image_encoding() {
    let dir = need_fixtures!();
    let exp = expected(dir);
    for name in [
        "drive_none.bag",
        "drive_bz2.bag",
        "drive_lz4.bag",
        "drive_odom_jpeg.bag",
        "drive_zstd.mcap",
        "drive_odom_png.mcap",
    ] {
        let cfg: PositivesConfig =
            serde_json::from_value(exp[name]["cases"][0]["config"].clone()).unwrap();
        let out = tempfile::tempdir().unwrap();
        let report = extract_positives(&[dir.join(name)], &cfg, out.path(), &mut |_| {}).unwrap();
        let n = std::fs::read_dir(out.path().join("positives"))
            .unwrap()
            .count() as u64;
        assert_eq!(n, report.summary.positives, "{name}");
        assert_eq!(report.summary.images_written, n);
        assert!(out.path().join("manifest.csv").exists());
        assert!(out.path().join("summary.json").exists());
        let csv = std::fs::read_to_string(out.path().join("manifest.csv")).unwrap();
        assert_eq!(csv.lines().count(), report.frames.len() + 1);
        let json: Value = serde_json::from_str(
            &std::fs::read_to_string(out.path().join("manifest.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(
            json["frames"].as_array().unwrap().len(),
            report.frames.len()
        );
        // Pixel check: R = 8x, G = 8y, B = frame index (mono8 carries R).
        let f = report.frames.iter().find(|f| f.image.is_some()).unwrap();
        let img = image::open(out.path().join(f.image.as_ref().unwrap())).unwrap();
        let kind = exp[name]["image"].as_str().unwrap();
        let (x, y) = (5u32, 7u32);
        let want = [(x * 8) as u8, (y * 8) as u8, (f.index % 256) as u8];
        match kind {
            "mono8" => assert_eq!(img.to_luma8().get_pixel(x, y).0[0], want[0], "{name}"),
            "jpeg" => {
                let p = img.to_rgb8().get_pixel(x, y).0;
                for c in 0..3 {
                    assert!(
                        (p[c] as i32 - want[c] as i32).abs() <= 16,
                        "{name}: {p:?} vs {want:?}"
                    );
                }
            }
            _ => assert_eq!(img.to_rgb8().get_pixel(x, y).0, want, "{name} ({kind})"),
        }
    }
}

#[test]
fn lists_and_suggests_topics() {
    let dir = need_fixtures!();
    for name in [
        "drive_none.bag",
        "drive_record_style.bag",
        "drive_zstd.mcap",
    ] {
        let l = list_topics(&dir.join(name)).unwrap();
        assert!(l.error.is_none());
        let img = l
            .topics
            .iter()
            .find(|t| t.topic == "/camera/color/image_raw")
            .unwrap();
        assert_eq!(img.count, Some(500), "{name}");
        assert!(l
            .topics
            .iter()
            .any(|t| t.topic == "/camera/depth/image_raw"));
        let s = suggest_topics(&l.topics);
        assert_eq!(s.image[0], "/camera/color/image_raw", "{name}");
        assert_eq!(s.wheel, vec!["/joint_states".to_string()]);
        assert_eq!(s.laser, vec!["/scan".to_string()]);
    }
    // Auto-picked topics give the same labels as the explicit ones.
    let auto = PositivesConfig {
        wheel_radius: Some(0.1),
        wheel_joints: vec!["left_wheel".into(), "right_wheel".into()],
        ..PositivesConfig::default()
    };
    let a = run(&dir.join("drive_none.bag"), &auto);
    let b = run(&dir.join("drive_none.bag"), &joint_cfg());
    assert_eq!(a.frames, b.frames);
}

#[test]
fn wrong_topics_are_clear_errors() {
    let dir = need_fixtures!();
    let path = [dir.join("drive_none.bag")];
    let cfg = PositivesConfig {
        image_topic: Some("/camera/colour/image_raw".into()),
        ..joint_cfg()
    };
    let e = scan(&path, &cfg, &mut NullSink, &mut |_| {}).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, LogError::TopicNotFound { .. }), "{msg}");
    assert!(
        msg.contains("did you mean \"/camera/color/image_raw\""),
        "{msg}"
    );
    assert!(msg.contains("/scan (sensor_msgs/LaserScan"), "{msg}");
    let cfg = PositivesConfig {
        wheel_topic: Some("/scan".into()),
        ..joint_cfg()
    };
    let e = scan(&path, &cfg, &mut NullSink, &mut |_| {}).unwrap_err();
    assert!(matches!(e, LogError::WrongTopicType { .. }), "{e}");
    let cfg = PositivesConfig {
        wheel_radius: None,
        ..joint_cfg()
    };
    let e = scan(&path, &cfg, &mut NullSink, &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("--wheel-radius"), "{e}");
}

fn copy_with(src: &Path, f: impl FnOnce(&mut Vec<u8>)) -> tempfile::NamedTempFile {
    let mut b = std::fs::read(src).unwrap();
    f(&mut b);
    let ext = src.extension().unwrap().to_str().unwrap();
    let t = tempfile::Builder::new()
        .suffix(&format!(".{ext}"))
        .tempfile()
        .unwrap();
    std::fs::write(t.path(), &b).unwrap();
    t
}

fn replace_all(b: &mut [u8], from: &[u8], to: &[u8]) -> usize {
    assert_eq!(from.len(), to.len());
    let mut n = 0;
    let mut i = 0;
    while i + from.len() <= b.len() {
        if &b[i..i + from.len()] == from {
            b[i..i + from.len()].copy_from_slice(to);
            n += 1;
            i += from.len();
        } else {
            i += 1;
        }
    }
    n
}

/// Truncated logs: the error names where it broke; frames well before the
/// break keep exactly the labels of the full log.
#[test]
fn truncated_logs_keep_frames_before_the_break() {
    let dir = need_fixtures!();
    for name in [
        "drive_record_style.bag",
        "drive_plain.mcap",
        "drive_zstd.mcap",
    ] {
        let full = run(&dir.join(name), &joint_cfg());
        let len = std::fs::metadata(dir.join(name)).unwrap().len() as usize;
        let cut = len * 6 / 10;
        let t = copy_with(&dir.join(name), |b| b.truncate(cut));
        let r = run(t.path(), &joint_cfg());
        let e = r.first_error().expect("truncation must be reported");
        let off = e.offset().expect("offset");
        assert!(off as usize <= cut && off > 0, "{name}: {e}");
        assert!(
            e.to_string().contains("truncated") || e.to_string().contains("corrupt"),
            "{e}"
        );
        assert!(
            r.frames.len() > 100 && r.frames.len() < full.frames.len(),
            "{name}: {}",
            r.frames.len()
        );
        let last = r.frames.iter().map(|f| f.stamp_ns).max().unwrap();
        let mut compared = 0;
        for (a, b) in r.frames.iter().zip(&full.frames) {
            assert_eq!(a.index, b.index);
            if a.stamp_ns < last - 3_000_000_000 {
                assert_eq!(a.decision, b.decision, "{name} frame {}", a.index);
                compared += 1;
            }
        }
        assert!(compared > 100);
    }
    // A bag cut inside its first chunk: nothing decodable, still an error
    // with an offset, not a panic.
    let t = copy_with(&dir.join("drive_none.bag"), |b| b.truncate(5000));
    let r = run(t.path(), &joint_cfg());
    let e = r.first_error().expect("error");
    assert_eq!(e.offset(), Some(4109), "{e}");
    assert!(r.frames.is_empty());
}

#[test]
fn unknown_compression_and_bad_chunks_are_errors() {
    let dir = need_fixtures!();
    // ROS 1: rename the compression of every chunk.
    let t = copy_with(&dir.join("drive_bz2.bag"), |b| {
        assert!(replace_all(b, b"compression=bz2", b"compression=xz2") > 3);
    });
    let r = run(t.path(), &joint_cfg());
    let e = r.first_error().unwrap();
    assert!(
        matches!(e, LogError::UnsupportedCompression { offset: 4109, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("\"xz2\""));
    // ROS 1: garble the middle of a bz2 chunk.
    let t = copy_with(&dir.join("drive_bz2.bag"), |b| {
        let m = b.len() / 2;
        for x in &mut b[m..m + 64] {
            *x ^= 0x5a;
        }
    });
    let r = run(t.path(), &joint_cfg());
    let e = r.first_error().expect("garbled chunk must be reported");
    assert!(matches!(e, LogError::Corrupt { .. }), "{e}");
    assert!(!r.frames.is_empty());
    // MCAP: unknown chunk compression.
    let t = copy_with(&dir.join("drive_zstd.mcap"), |b| {
        assert!(replace_all(b, b"\x04\x00\x00\x00zstd", b"\x04\x00\x00\x00zsxd") > 0);
    });
    let r = run(t.path(), &joint_cfg());
    let e = r.first_error().unwrap();
    assert!(matches!(e, LogError::UnsupportedCompression { .. }), "{e}");
    // MCAP: a flipped byte in chunk data fails its CRC.
    let t = copy_with(&dir.join("drive_plain.mcap"), |b| {
        let m = b.len() / 2;
        b[m] ^= 0xff;
    });
    let r = run(t.path(), &joint_cfg());
    assert!(r.first_error().is_some() || r.summary.decode_errors > 0);
}

#[test]
fn cli_lists_extracts_and_reports_errors() {
    let dir = need_fixtures!();
    let exe = env!("CARGO_BIN_EXE_freespace-positives");
    let bag = dir.join("drive_lz4.bag");
    let o = Command::new(exe).arg(&bag).output().unwrap();
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("--image-topic /camera/color/image_raw"), "{s}");
    assert!(s.contains("sensor_msgs/JointState"), "{s}");

    let out = tempfile::tempdir().unwrap();
    let o = Command::new(exe)
        .arg(&bag)
        .args([
            "--image-topic",
            "/camera/color/image_raw",
            "--wheel-topic",
            "/joint_states",
        ])
        .args([
            "--laser-topic",
            "/scan",
            "--wheel-radius",
            "0.1",
            "--sector",
            "-30:30",
        ])
        .args(["--wheel-joints", "left_wheel,right_wheel", "--out"])
        .arg(out.path())
        // The frame reading of the obstacle rule (the default `window` gives 271).
        .args(["--laser-window", "frame"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("500 frames: 296 positive"), "{s}");
    assert_eq!(
        std::fs::read_dir(out.path().join("positives"))
            .unwrap()
            .count(),
        296
    );

    let o = Command::new(exe)
        .arg(&bag)
        .args([
            "--image-topic",
            "/camera/image",
            "--auto",
            "--wheel-radius",
            "0.1",
            "--dry-run",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("image topic \"/camera/image\" not found"), "{e}");

    let t = copy_with(&dir.join("drive_zstd.mcap"), |b| b.truncate(b.len() / 2));
    let o = Command::new(exe)
        .arg(t.path())
        .args(["--auto", "--wheel-radius", "0.1", "--dry-run"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("corrupt log at byte"), "{e}");
}

mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn small_inputs() -> Option<Vec<(String, Vec<u8>)>> {
        let dir = fixtures()?;
        Some(
            ["drive_lz4.bag", "drive_record_style.bag", "drive_zstd.mcap"]
                .iter()
                .map(|n| (n.to_string(), std::fs::read(dir.join(n)).unwrap()))
                .collect(),
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        /// Mutated or cut logs give a report or an error, never a panic.
        #[test]
        fn mutated_logs_never_panic(which in 0usize..3, cut in 0.0f64..1.2,
                                    flips in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 0..6)) {
            let Some(inputs) = small_inputs() else { return Ok(()) };
            let (name, mut b) = inputs[which].clone();
            let n = b.len();
            for (pos, v) in flips {
                let i = ((pos * n as f64) as usize).min(n - 1);
                b[i] = v;
            }
            if cut < 1.0 {
                b.truncate((cut * n as f64) as usize);
            }
            let t = tempfile::Builder::new().suffix(&name).tempfile().unwrap();
            std::fs::write(t.path(), &b).unwrap();
            let cfg = PositivesConfig { wheel_radius: Some(0.1), ..PositivesConfig::default() };
            let _ = scan(&[t.path().to_path_buf()], &cfg, &mut NullSink, &mut |_| {});
            let _ = list_topics(t.path());
        }
    }
}

#[test]
fn laser_window_modes_differ_only_near_the_obstacle() {
    // `window` (default) checks every scan of the 2.5 s window, `frame` only the scan at the
    // frame: on the jitter-free drive the obstacle is in the sector over 32.5-35 s, so window
    // mode also rejects the frames within 1.25 s of it, and nothing else changes.
    let dir = need_fixtures!();
    let window = run(&dir.join("drive_exact.bag"), &joint_cfg());
    let frame = run(
        &dir.join("drive_exact.bag"),
        &PositivesConfig {
            laser_window: freespace_logs::LaserWindow::Frame,
            ..joint_cfg()
        },
    );
    assert_eq!(window.frames.len(), frame.frames.len());
    let mut differ = Vec::new();
    for (w, f) in window.frames.iter().zip(&frame.frames) {
        if w.decision.failed != f.decision.failed {
            let t = (w.stamp_ns - 1_700_000_000_000_000_000) as f64 / 1e9;
            assert_eq!(
                f.label,
                Label::Positive,
                "frame mode at {t}: {:?}",
                f.decision
            );
            if t < 1.2 {
                // The first scan is at 0.015 s: the window of 1.15 s is not covered.
                assert_eq!(w.decision.failed.map(|r| r.as_str()), Some("laser_sync"));
                continue;
            }
            assert_eq!(
                w.decision.failed.map(|r| r.as_str()),
                Some("obstacle"),
                "at {t}"
            );
            differ.push(t);
        }
    }
    // Where the frame reading sees the obstacle: the window reading adds up to 1.25 s (+ the
    // tolerance) on either side, nothing elsewhere.
    let obstacle: Vec<f64> = frame
        .frames
        .iter()
        .filter(|f| f.decision.failed.map(|r| r.as_str()) == Some("obstacle"))
        .map(|f| (f.stamp_ns - 1_700_000_000_000_000_000) as f64 / 1e9)
        .collect();
    let (a, b) = (obstacle[0], obstacle[obstacle.len() - 1]);
    assert!(
        differ.len() >= 20,
        "only {} frames differ: {differ:?}",
        differ.len()
    );
    assert!(
        differ
            .iter()
            .all(|&t| (a - 1.35..a).contains(&t) || (b..b + 1.35).contains(&t)),
        "{a}..{b}: {differ:?}"
    );
    assert!(differ.iter().any(|&t| t < a) && differ.iter().any(|&t| t > b));
}
