//! `freespace adapt` on the simulated drive (`freespace sim-drive`, seed 1, 2 minutes at 2 Hz,
//! 320×240): the positives by the paper's rules, the teacher, the deployed recipe, installed;
//! scored on the drive's exact free-space masks (`/sim/free_mask`, extracted for the same
//! positives).
//!
//! The drive is one where adaptation matters: the unfamiliar floors are drawn by the seed (one
//! of four kinds in saturated colours), and the initial segmenter (the ADE20K walkable classes)
//! already knows some of them: seed 0's green studded rubber, the drive this test used before,
//! scored 0.985 and left nothing to learn (student 0.982). Seed 1's red terrazzo with contrasting
//! chips is one it gets wrong (docs/results.md, "Adapt": the survey over seeds 0–30).
//! Measured 2026-12-22: student 0.979, initial segmenter 0.847, teacher 0.894 on the 57
//! positives. The assertions hold that measurement with a margin: the student beats the
//! initial segmenter by at least 0.08 and its teacher by at least 0.03. Needs the installed
//! models (scripts/setup.sh); skips with a message without them or without ONNX Runtime.

use std::path::Path;
use std::process::Command;

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(args)
        .env_remove("FREESPACE_ADAPT_STOP_AFTER")
        .output()
        .expect("run freespace");
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "freespace {}: {text}", args.join(" "));
    text
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn adapt_on_the_simulated_drive_beats_the_initial_segmenter_and_its_teacher_on_the_exact_masks() {
    let name = "adapt_on_the_simulated_drive_beats_the_initial_segmenter_and_its_teacher_on_the_exact_masks";
    if !freespace_labeller::runtime::available_or_skip(name) {
        return;
    }
    let models = freespace_labeller::models::default_models_dir();
    let need = ["deeplabv3_ade20k_features", "deeplabv3_ade20k_walkable_257x193", "deeplabv3_ade20k", "pydnet_indoor"];
    if let Some(m) = need.iter().find(|m| !models.join(m).join("manifest.toml").is_file()) {
        println!("SKIP {name}: {} lacks {m} (run scripts/setup.sh)", models.display());
        return;
    }
    let t = tempfile::tempdir().expect("tmp");
    let log = t.path().join("drive.mcap");
    run(&["sim-drive", "--out", &s(&log), "--seed", "1", "--minutes", "2", "--camera-hz", "2", "--width", "320", "--height", "240"]);
    // The exact masks of the same positives: the rules depend on odometry and laser only.
    let gtpos = t.path().join("gtpos");
    run(&["positives", &s(&log), "--image-topic", "/sim/free_mask", "--wheel-topic", "/odom", "--laser-topic", "/scan", "--out", &s(&gtpos), "-q"]);
    let gt = t.path().join("gt");
    std::fs::create_dir_all(&gt).expect("mkdir");
    for e in std::fs::read_dir(gtpos.join("positives")).expect("positives") {
        let p = e.expect("entry").path();
        let n = p.file_name().expect("name").to_string_lossy().into_owned();
        std::fs::copy(&p, gt.join(format!("00_{n}"))).expect("copy");
    }
    // The installed segmenter is the initial one every install has.
    let inst = t.path().join("models");
    std::fs::create_dir_all(&inst).expect("mkdir");
    std::os::unix::fs::symlink(models.join("deeplabv3_ade20k_walkable_257x193"), inst.join("deeplabv3_ade20k_walkable_257x193")).expect("link");
    let out = run(&[
        "adapt", &s(&log), "--image-topic", "/camera/color/image_raw", "--wheel-topic", "/odom", "--laser-topic", "/scan",
        "--out", &s(&inst.join("sim_student")), "--gt", &s(&gt), "--models", &s(&models), "--threads", "1",
    ]);
    let prov: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(inst.join("sim_student/provenance.json")).unwrap_or_else(|e| panic!("not installed ({e}): {out}")),
    )
    .expect("json");
    let g = &prov["scores"]["ground_truth"];
    let iou = |k: &str| g[k]["all"].as_f64().unwrap_or(f64::NAN);
    let (student, initial, teacher) = (iou("student"), iou("installed"), iou("teacher"));
    println!(
        "simulated drive, {} positives, mean IoU on the exact masks: student {student:.3}, initial segmenter {initial:.3}, teacher {teacher:.3}",
        g["frames"]
    );
    assert!(g["frames"].as_u64().is_some_and(|n| n >= 30), "{g}");
    assert!(student >= teacher + 0.03, "student {student:.3} vs teacher {teacher:.3}");
    assert!(student >= initial + 0.08, "student {student:.3} vs initial segmenter {initial:.3}");
}
