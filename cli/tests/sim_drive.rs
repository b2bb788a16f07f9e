//! `freespace sim-drive` end to end: the log it writes, `freespace positives` on it, and its
//! `--truth` file agree; bad values are clamped, never a crash.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

fn freespace(args: &[&str]) -> std::process::Output {
    let o = Command::new(env!("CARGO_BIN_EXE_freespace")).args(args).output().unwrap();
    assert!(
        o.status.success(),
        "freespace {args:?}: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn positives_on_the_sim_drive_match_its_truth() {
    let dir = tempfile::tempdir().unwrap();
    let (log, truth, out) = (dir.path().join("logs/d.mcap"), dir.path().join("t.json"), dir.path().join("p"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let o = freespace(&["sim-drive", "--out", &s(&log), "--seed", "5", "--minutes", "1.5", "--width", "80",
        "--height", "60", "--depth", "--truth", &s(&truth), "-q"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("450 frames 80x60"), "{text}");
    freespace(&["positives", &s(&log), "--auto", "--dry-run", "--out", &s(&out), "-q"]);
    let (t, m) = (json(&truth), json(&out.join("manifest.json")));
    let (tf, mf) = (t["frames"].as_array().unwrap(), m["frames"].as_array().unwrap());
    assert_eq!(tf.len(), 450);
    assert_eq!(mf.len(), 450);
    let mut positives = 0;
    for (a, b) in tf.iter().zip(mf) {
        assert_eq!(a["stamp_ns"], b["stamp_ns"]);
        let picked = b["label"] == "positive";
        positives += usize::from(picked);
        if a["certain"] == true {
            assert_eq!(Some(picked), a["positive"].as_bool(), "frame {}: {b}", a["index"]);
        }
    }
    assert!(positives > 45, "{positives}");
    assert_eq!(t["report"]["frames"], 450);
    let used = &m["files"][0]["topics"];
    assert_eq!((&used["image"][0], &used["wheel"][0], &used["laser"][0]), (&Value::from("/camera/color/image_raw"), &Value::from("/odom"), &Value::from("/scan")));
}

#[test]
fn bad_values_are_clamped() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("d.mcap");
    let o = freespace(&["sim-drive", "--out", log.to_str().unwrap(), "--minutes=-3", "--camera-hz", "0",
        "--width", "0", "--height", "100000", "--cruise", "NaN", "-q"]);
    let text = String::from_utf8_lossy(&o.stdout);
    // 5 s at 0.5 Hz (frames at 15 ms, 2.015 s, 4.015 s), 8 x 1440.
    assert!(text.contains("0.1 min, 3 frames 8x1440 at 0.5 Hz"), "{text}");
    assert!(std::fs::metadata(&log).unwrap().len() > 0);
}
