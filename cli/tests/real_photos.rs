//! The README's headline on real photos: `freespace label` + `freespace eval` on
//! `../shared/data/hospital` (65 photos, evaluation-only data that never enters the repository)
//! with the default models must reach the target — mean IoU ≥ 0.83 on all 65 and above
//! the ADE20K floor class alone (0.801) — and ≥ 0.85 on the `val` split; and without any
//! semantic model, `freespace label` (depth + its per-photo appearance model) must stay near
//! 0.70 and `freespace self-train` (self-trained on those masks) must reach the 0.70.
//! `--profile realtime` (the ROS 2 node's default) must reach 0.83 on all 65 and 0.84 on `val`.
//!
//! Skips with a message when `../shared/data/hospital` or the imported models
//! (`scripts/setup.sh` imports them from `../shared/models`) are absent.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(args)
        .output()
        .expect("run freespace");
    let t = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "freespace {args:?} failed:\n{t}");
    t
}

/// The mean IoU of `freespace eval`'s summary line ("N images: mean IoU 0.xxx, …").
fn mean_iou(out: &str) -> f64 {
    let line = out
        .lines()
        .find(|l| l.contains("mean IoU"))
        .unwrap_or_else(|| panic!("no summary line in:\n{out}"));
    line.split("mean IoU ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("cannot read the mean IoU of: {line}"))
}

/// The hospital folder when it and the named models are present; otherwise prints why `test`
/// is skipped.
fn hospital(test: &str, models: &[&str]) -> Option<PathBuf> {
    let data = repo().join("../shared/data/hospital");
    if !data.join("images").is_dir() {
        eprintln!(
            "SKIP {test}: {} not found (evaluation data lives beside the repository, in ../shared)",
            data.display()
        );
        return None;
    }
    let dir = freespace_labeller::models::default_models_dir();
    for m in models {
        if !freespace_labeller::models::manifest::is_model_folder(&dir.join(m)) {
            eprintln!(
                "SKIP {test}: {} has no {m} (scripts/setup.sh imports it from ../shared/models)",
                dir.display()
            );
            return None;
        }
    }
    freespace_labeller::runtime::available_or_skip(test).then_some(data)
}

/// `freespace label` on the hospital photos with `extra` flags, scored by `freespace eval`:
/// (mean IoU on all 65, on `val`).
fn label_and_score(data: &Path, extra: &[&str]) -> (f64, f64) {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("masks");
    let s = |p: &Path| p.display().to_string();
    let (images, masks, out_s) = (s(&data.join("images")), s(&data.join("masks")), s(&out));
    let mut args = vec!["label", &images, "--out", &out_s, "--jobs", "2"];
    args.extend_from_slice(extra);
    run(&args);
    let all = mean_iou(&run(&["eval", "--pred", &out_s, "--gt", &masks]));
    let val_list = s(&data.join("val.txt"));
    let val = mean_iou(&run(&["eval", "--pred", &out_s, "--gt", &masks, "--list", &val_list]));
    (all, val)
}

#[test]
fn hospital_default_mode_reaches_the_target() {
    let Some(data) = hospital(
        "hospital_default_mode_reaches_the_target",
        &["pydnet_indoor", "deeplabv3_ade20k"],
    ) else {
        return;
    };
    let (all, val) = label_and_score(&data, &[]);
    println!("hospital default mode: all 65 mean IoU {all:.3}, val {val:.3}");
    assert!(all >= 0.83, "all 65: mean IoU {all:.3} < 0.83");
    assert!(val >= 0.85, "val: mean IoU {val:.3} < 0.85");
}

/// The realtime profile (the ROS 2 node's default): its smaller prior, one prior run and depth
/// at long side 512 keep all 65 at the target and cost 0.027 on `val` (0.848 measured;
/// docs/results.md), asserted at ≥ 0.84.
#[test]
fn hospital_realtime_profile_reaches_the_target() {
    let Some(data) = hospital(
        "hospital_realtime_profile_reaches_the_target",
        &["pydnet_indoor", "deeplabv3_ade20k_385x289"],
    ) else {
        return;
    };
    let (all, val) = label_and_score(&data, &["--profile", "realtime"]);
    println!("hospital realtime profile: all 65 mean IoU {all:.3}, val {val:.3}");
    assert!(all >= 0.83, "all 65: mean IoU {all:.3} < 0.83");
    assert!(val >= 0.84, "val: mean IoU {val:.3} < 0.84");
}

#[test]
fn hospital_self_training_without_a_semantic_model_reaches_0_70() {
    let Some(data) = hospital(
        "hospital_self_training_without_a_semantic_model_reaches_0_70",
        &["pydnet_indoor", "efficientnet_lite0"],
    ) else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("masks");
    let s = |p: &Path| p.display().to_string();
    run(&["self-train", &s(&data.join("images")), "--out", &s(&out)]);
    let masks = s(&data.join("masks"));
    let all = mean_iou(&run(&["eval", "--pred", &s(&out), "--gt", &masks]));
    let first = mean_iou(&run(&[
        "eval",
        "--pred",
        &s(&out.join("self-train/pass1")),
        "--gt",
        &masks,
    ]));
    println!("hospital without a semantic model: first pass {first:.3}, self-trained {all:.3}");
    assert!(all >= 0.70, "self-trained: mean IoU {all:.3} < 0.70");
    // The first pass is `label --semantic-prior none` with its per-photo appearance model
    // (0.6996 measured; 0.659 without it).
    assert!(first >= 0.69, "first pass (appearance model): mean IoU {first:.3} < 0.69");
    assert!(all > first, "self-training did not improve on its first pass ({first:.3} -> {all:.3})");
}
