//! `deploy/slurm/label.sbatch` on a real one-node Slurm cluster: `deploy/slurm/test-cluster.sh`
//! starts munged, slurmctld and slurmd in a temporary folder (installing Debian's `slurm-wlm`
//! and `munge` with apt-get when missing), runs a 4-task array over rendered photos and checks
//! the masks against one `freespace label` run, merges the run logs, cancels a task mid-way and
//! resubmits its index; it stops every daemon it started on any exit. This test renders the
//! photos, runs the script, and checks its results again here. Where Slurm cannot be installed
//! or started it prints `SKIP slurm: why` and passes, unless `FREESPACE_REQUIRE_SLURM=1`.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use freespace_core::scene::{render, SceneParams};
use serde_json::Value;

/// `n` rendered `width`×`height` scenes as PNGs in `dir` (seeds from `seed`).
fn photos(dir: &Path, n: u64, width: usize, height: usize, seed: u64) {
    std::fs::create_dir_all(dir).unwrap();
    for i in 0..n {
        let s = render(&SceneParams { width, height, seed: seed + i, ..Default::default() });
        image::RgbImage::from_raw(width as u32, height as u32, s.rgb.as_raw().to_vec())
            .unwrap()
            .save(dir.join(format!("frame_{i:03}.png")))
            .unwrap();
    }
}

/// The masks (`*.png`) of a folder, name → bytes.
fn masks(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut m = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "png") {
            m.insert(p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap());
        }
    }
    m
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

#[test]
fn label_sbatch_on_a_real_slurm_cluster_equals_one_run_and_a_cancelled_task_resubmits() {
    let require = std::env::var("FREESPACE_REQUIRE_SLURM").is_ok_and(|v| v == "1");
    if Command::new("bash").arg("--version").output().is_err() {
        assert!(!require, "bash cannot be run (FREESPACE_REQUIRE_SLURM=1)");
        eprintln!("SKIP slurm: bash cannot be run");
        return;
    }
    let t = tempfile::tempdir().unwrap();
    let work = t.path();
    std::fs::create_dir_all(work.join("models")).unwrap();
    photos(&work.join("photos"), 8, 320, 240, 100);
    // Big enough that task 1 is still labelling when it is cancelled (about 16 photos a task).
    photos(&work.join("big"), 64, 640, 480, 500);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/slurm/test-cluster.sh");
    let o = Command::new("bash")
        .arg(&script)
        .arg(work)
        .env("FREESPACE_BIN", env!("CARGO_BIN_EXE_freespace"))
        .output()
        .expect("run deploy/slurm/test-cluster.sh");
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    if o.status.code() == Some(77) {
        assert!(!require, "FREESPACE_REQUIRE_SLURM=1 but: {out}");
        let line = out.lines().find(|l| l.starts_with("SKIP")).unwrap_or("SKIP slurm: test-cluster.sh skipped");
        eprintln!("{line}");
        return;
    }
    assert!(o.status.success(), "deploy/slurm/test-cluster.sh exited {:?}:\n{out}", o.status.code());
    assert!(out.lines().any(|l| l == "PASS slurm"), "{out}");
    eprintln!("{out}");

    // The script's results, checked again: 4 shards' masks are one run's bytes, the merge of the
    // 4 logs has the single run's counts and every photo once.
    let want = masks(&work.join("ref"));
    assert_eq!(want.len(), 8);
    assert_eq!(masks(&work.join("masks")), want);
    let (merged, single) = (json(&work.join("merge.json")), json(&work.join("merge-ref.json")));
    assert_eq!(merged["counts"], single["counts"]);
    assert_eq!(merged["counts"]["labelled"], 8, "{merged}");
    assert_eq!(merged["shards"]["present"].as_array().map(Vec::len), Some(4), "{merged}");
    assert_eq!((merged["complete"].clone(), merged["duplicates"].clone()), (Value::Bool(true), serde_json::json!([])));
    // One stdout and one stderr file per task.
    let names: Vec<String> = std::fs::read_dir(work.join("slurm")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    for i in 0..4 {
        let suffix = format!("_{i}.out");
        assert!(names.iter().any(|n| n.ends_with(&suffix)), "no %A_{i}.out in {names:?}");
    }
    // After the cancel and the resubmission: every photo's mask once, as one run writes it.
    let big = masks(&work.join("big-masks"));
    assert_eq!(big.len(), 64);
    assert_eq!(big, masks(&work.join("big-ref")));
    let m = json(&work.join("big-merge.json"));
    assert_eq!((m["complete"].clone(), m["items"].clone(), m["duplicates"].clone()), (Value::Bool(true), serde_json::json!(64), serde_json::json!([])), "{m}");
    assert_eq!(m["failures"], serde_json::json!([]), "{m}");
}
