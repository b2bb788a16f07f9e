//! Fleet scale end to end with the real binary: `label` through s3:// inputs and outputs on a
//! real S3-compatible server on loopback (moto's server, authentication on; skipped with a
//! message when python3 or moto[server] is missing) writes the same bytes as one local run,
//! two concurrent shards do each photo exactly once, a shard killed halfway and rerun finishes
//! without duplicates or truncated objects, and `freespace merge` combines the shards' logs;
//! sharded `eval` merges to the mean and pooled IoU of one run; and every bad input is a
//! one-line error with exit code 2 before any work.

#[path = "../../batch/tests/common/mod.rs"]
mod s3common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use freespace_batch::store::{Location, StoreConfig, Stores};
use freespace_core::scene::{render, SceneParams};
use s3common::S3;
use serde_json::Value;

/// Engine variables a developer's shell or CI might have; every run here starts without them.
const ENGINE_VARS: [&str; 8] = [
    "FREESPACE_SHARD",
    "FREESPACE_SHARD_COUNT",
    "SLURM_ARRAY_TASK_ID",
    "SLURM_ARRAY_TASK_MIN",
    "SLURM_ARRAY_TASK_MAX",
    "SLURM_ARRAY_TASK_STEP",
    "SLURM_ARRAY_TASK_COUNT",
    "JOB_COMPLETION_INDEX",
];

fn command(args: &[&str], env: &[(&str, String)]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_freespace"));
    c.args(args);
    for v in ENGINE_VARS {
        c.env_remove(v);
    }
    c.env("FREESPACE_STORE_RETRIES", "1").env("FREESPACE_STORE_RETRY_TIMEOUT", "5");
    c.envs(env.iter().map(|(k, v)| (*k, v.as_str())));
    c
}

fn freespace(args: &[&str], env: &[(&str, String)]) -> Output {
    command(args, env).output().expect("run freespace")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The one `error:` line of a failed run (warnings may come before it).
fn error_line(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(lines.len(), 1, "want one error line: {}", text(o));
    lines[0].to_string()
}

/// `n` rendered 320×240 scenes as PNGs in `dir`.
fn photos(dir: &Path, n: u64) -> Vec<String> {
    std::fs::create_dir_all(dir).unwrap();
    (0..n)
        .map(|i| {
            let s = render(&SceneParams { width: 320, height: 240, seed: 100 + i, ..Default::default() });
            let name = format!("frame_{i:03}.png");
            image::RgbImage::from_raw(320, 240, s.rgb.as_raw().to_vec()).unwrap().save(dir.join(&name)).unwrap();
            name
        })
        .collect()
}

/// An empty models folder: the RGB-only labeller (fast; byte equality holds for any models).
fn no_models(tmp: &Path) -> String {
    let d = tmp.join("no-models");
    std::fs::create_dir_all(&d).unwrap();
    d.to_str().unwrap().to_string()
}

fn stores(s3: &S3) -> Stores {
    Stores::with_vars(StoreConfig::default(), s3.env().into_iter().map(|(k, v)| (k.to_string(), v)).collect()).unwrap()
}

/// The masks (`*.png`) under a location, name → bytes.
fn masks(loc: &Location) -> BTreeMap<String, Vec<u8>> {
    loc.list(&["png"]).unwrap().into_iter().map(|e| (e.name.clone(), loc.read(&e.name).unwrap())).collect()
}

fn local_masks(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut m = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "png") {
            m.insert(p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap());
        }
    }
    m
}

fn merged(args: &[&str], env: &[(&str, String)]) -> Value {
    let mut a = vec!["merge", "--json"];
    a.extend_from_slice(args);
    let o = freespace(&a, env);
    assert!(o.status.success(), "merge: {}", text(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn label_through_s3_equals_a_local_run_shards_do_each_photo_once_and_a_killed_shard_resumes() {
    let name = "label_through_s3_equals_a_local_run_shards_do_each_photo_once_and_a_killed_shard_resumes";
    let Some(s3) = S3::start(name) else { return };
    let env = s3.env();
    let t = tempfile::tempdir().unwrap();
    let models = no_models(t.path());
    let names = photos(&t.path().join("photos"), 10);

    // One local run: the reference bytes.
    let local_out = t.path().join("local");
    let o = freespace(&["label", t.path().join("photos").to_str().unwrap(), "--out", local_out.to_str().unwrap(), "--models", &models], &[]);
    assert!(o.status.success(), "local label: {}", text(&o));
    let want = local_masks(&local_out);
    assert_eq!(want.len(), names.len());

    // The photos as objects.
    let st = stores(&s3);
    let input = st.location(&s3.url("photos")).unwrap();
    for n in &names {
        input.put(n, std::fs::read(t.path().join("photos").join(n)).unwrap(), false).unwrap();
    }

    // Two concurrent shards from s3:// to s3://.
    let out_url = s3.url("masks");
    let runs: Vec<_> = ["0/2", "1/2"]
        .iter()
        .map(|s| {
            command(&["label", &s3.url("photos"), "--out", &out_url, "--models", &models, "--shard", s, "--chunk", "3"], &env)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for r in runs {
        let o = r.wait_with_output().unwrap();
        assert!(o.status.success(), "s3 shard: {}", text(&o));
    }
    let out = st.location(&out_url).unwrap();
    assert_eq!(masks(&out), want, "the masks written through s3:// differ from the local run's");
    let logs: Vec<String> = out.list(&["json"]).unwrap().into_iter().map(|e| e.name).collect();
    assert_eq!(logs, ["label-log.0-of-2.json", "label-log.1-of-2.json"]);
    let m = merged(&[&out_url], &env);
    assert_eq!((m["complete"].clone(), m["items"].clone(), m["counts"].clone()), (Value::Bool(true), names.len().into(), serde_json::json!({ "labelled": names.len() })), "{m}");
    assert_eq!(m["duplicates"], serde_json::json!([]));
    // Each shard did its own photos only: the two logs' photos are disjoint and cover all.
    let per: Vec<usize> = logs
        .iter()
        .map(|l| serde_json::from_slice::<Value>(&out.read(l).unwrap()).unwrap()["images"].as_array().unwrap().len())
        .collect();
    assert_eq!(per.iter().sum::<usize>(), names.len(), "{per:?}");

    // eval with s3:// masks, ground truth and CSV scores as a local eval does.
    let gt = t.path().join("gt");
    std::fs::create_dir_all(&gt).unwrap();
    let gt_loc = st.location(&s3.url("gt")).unwrap();
    for i in 0..names.len() as u64 {
        let s = render(&SceneParams { width: 320, height: 240, seed: 100 + i, ..Default::default() });
        let f = gt.join(format!("frame_{i:03}.png"));
        image::GrayImage::from_raw(320, 240, s.free.to_u8()).unwrap().save(&f).unwrap();
        gt_loc.put(&format!("frame_{i:03}.png"), std::fs::read(&f).unwrap(), false).unwrap();
    }
    let o = freespace(&["eval", "--pred", local_out.to_str().unwrap(), "--gt", gt.to_str().unwrap()], &[]);
    assert!(o.status.success(), "local eval: {}", text(&o));
    let local_eval: Value = serde_json::from_slice(&std::fs::read(local_out.join("eval-log.json")).unwrap()).unwrap();
    let o = freespace(&["eval", "--pred", &out_url, "--gt", &s3.url("gt"), "--csv", &s3.url("eval/eval.csv")], &env);
    assert!(o.status.success(), "s3 eval: {}", text(&o));
    let eval_loc = st.location(&s3.url("eval")).unwrap();
    let s3_eval: Value = serde_json::from_slice(&eval_loc.read("eval-log.json").unwrap()).unwrap();
    assert_eq!(s3_eval["summary"], local_eval["summary"]);
    assert_eq!(eval_loc.read("eval.csv").unwrap(), std::fs::read(local_out.join("eval.csv")).unwrap());

    // A rerun of shard 0 does nothing new.
    let o = freespace(&["label", &s3.url("photos"), "--out", &out_url, "--models", &models, "--shard", "0/2"], &env);
    assert!(o.status.success() && text(&o).contains("0 labelled"), "{}", text(&o));
    assert_eq!(masks(&out), want);

    // A shard killed after its first published mask, then rerun: every mask once, whole, equal.
    let out2_url = s3.url("masks-killed");
    let out2 = st.location(&out2_url).unwrap();
    let mut child = command(&["label", &s3.url("photos"), "--out", &out2_url, "--models", &models, "--chunk", "1"], &env)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let killed_at = loop {
        let n = out2.list(&["png"]).map(|v| v.len()).unwrap_or(0);
        if n > 0 || t0.elapsed() > Duration::from_secs(300) {
            child.kill().unwrap();
            child.wait().unwrap();
            break out2.list(&["png"]).unwrap().len();
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(killed_at > 0, "no mask was published in 300 s");
    if killed_at == names.len() {
        eprintln!("NOTE {name}: the shard finished before it was killed; the resume ran on a complete output");
    }
    for (n, b) in masks(&out2) {
        assert_eq!(Some(&b), want.get(&n), "{n} after the kill is not the local run's bytes (truncated or wrong)");
    }
    let o = freespace(&["label", &s3.url("photos"), "--out", &out2_url, "--models", &models, "--chunk", "1"], &env);
    assert!(o.status.success(), "resume: {}", text(&o));
    assert_eq!(masks(&out2), want);
    let log: Value = serde_json::from_slice(&out2.read("label-log.json").unwrap()).unwrap();
    let counts = &log["counts"];
    let done = counts["labelled"].as_u64().unwrap_or(0) + counts["skipped"].as_u64().unwrap_or(0);
    assert_eq!((done, log["images"].as_array().unwrap().len()), (names.len() as u64, names.len()), "{log}");
    eprintln!("{name}: killed with {killed_at} of {} masks published; resumed: {counts}", names.len());

    // Object-store problems before any work: a prefix that lists nothing, a missing bucket,
    // refused credentials; each one line, exit 2.
    let o = freespace(&["label", &s3.url("nothing-here"), "--out", &s3.url("x"), "--models", &models], &env);
    let e = error_line(&o);
    assert!(o.status.code() == Some(2) && e.contains("no PNG or JPEG photos") && e.contains("nothing-here"), "{}", text(&o));
    let o = freespace(&["label", &s3.url("photos"), "--out", "s3://no-such-bucket/masks", "--models", &models], &env);
    let e = error_line(&o);
    assert!(o.status.code() == Some(2) && e.contains("s3://no-such-bucket/masks") && e.contains("bucket does not exist"), "{}", text(&o));
    let mut bad = env.clone();
    bad[1].1 = "not-the-secret".into();
    let o = freespace(&["label", &s3.url("photos"), "--out", &s3.url("masks3"), "--models", &models], &bad);
    let e = error_line(&o);
    assert!(o.status.code() == Some(2) && e.contains("refused the credentials") && e.contains("AWS_SECRET_ACCESS_KEY"), "{}", text(&o));
    assert!(out.list(&[]).unwrap().iter().all(|e| !e.name.starts_with(".freespace-probe")));

    // The store goes away mid-run: the shard stops within its retries with exit 3 (rerun it).
    let out3 = st.location(&s3.url("masks-lost")).unwrap();
    let mut child = command(&["label", &s3.url("photos"), "--out", &s3.url("masks-lost"), "--models", &models, "--chunk", "1"], &env)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while out3.list(&["png"]).map(|v| v.is_empty()).unwrap_or(true) && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(s3);
    let t1 = Instant::now();
    let o = loop {
        if child.try_wait().unwrap().is_some() {
            break child.wait_with_output().unwrap();
        }
        assert!(t1.elapsed() < Duration::from_secs(120), "label still running 120 s after the store went away");
        std::thread::sleep(Duration::from_millis(50));
    };
    if o.status.code() == Some(0) {
        eprintln!("NOTE {name}: the run finished before the store went away");
    } else {
        let e = error_line(&o);
        assert!(o.status.code() == Some(3) && e.contains("rerun"), "{}", text(&o));
        eprintln!("{name}: store gone: exit 3 after {:.1} s: {e}", t1.elapsed().as_secs_f64());
    }
}

#[test]
fn bad_inputs_are_one_line_errors_before_any_work() {
    let t = tempfile::tempdir().unwrap();
    let models = no_models(t.path());
    let dir = t.path().join("photos");
    photos(&dir, 2);
    let photos_s = dir.to_str().unwrap();
    let out = t.path().join("out");
    let out_s = out.to_str().unwrap();
    let none: Vec<(&str, String)> = Vec::new();
    let slurm_and_k8s = vec![
        ("SLURM_ARRAY_TASK_ID", "1".to_string()),
        ("SLURM_ARRAY_TASK_MIN", "0".to_string()),
        ("SLURM_ARRAY_TASK_COUNT", "4".to_string()),
        ("JOB_COMPLETION_INDEX", "2".to_string()),
        ("FREESPACE_SHARD_COUNT", "4".to_string()),
    ];
    let empty = t.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let cases: Vec<(Vec<&str>, &Vec<(&str, String)>, Vec<&str>)> = vec![
        (vec!["label", "ftp://host/photos", "--out", out_s], &none, vec!["ftp://host/photos", "unknown scheme", "s3://"]),
        (vec!["label", photos_s, "--out", out_s, "--shard", "4/4"], &none, vec!["4/4", "below the count"]),
        (vec!["label", photos_s, "--out", out_s, "--shard", "0/0"], &none, vec!["0/0", "at least 1"]),
        (vec!["label", photos_s, "--out", out_s], &slurm_and_k8s, vec!["1/4", "2/4", "--shard"]),
        (vec!["label", photos_s, "--out", "/proc/freespace-out"], &none, vec!["/proc/freespace-out", "not writable"]),
        (vec!["label", photos_s, "--out", "https://example.invalid/masks"], &none, vec!["https://example.invalid/masks", "read-only"]),
        (vec!["label", empty.to_str().unwrap(), "--out", out_s], &none, vec!["no PNG or JPEG photos", "empty"]),
        (vec!["label", "/no/such/photos", "--out", out_s], &none, vec!["/no/such/photos", "does not exist"]),
        (vec!["eval", "--pred", "gs:///masks", "--gt", photos_s], &none, vec!["gs:///masks", "no bucket"]),
        (vec!["positives", "/no/such/drive.mcap", "--auto", "--out", out_s], &none, vec!["/no/such/drive.mcap", "does not exist"]),
        (vec!["annotate", "/no/such/drive.mcap", "--out", out_s], &none, vec!["/no/such/drive.mcap", "does not exist"]),
        (vec!["eval", "--pred", photos_s, "--gt", photos_s, "--shard", "x"], &none, vec!["\"x\"", "I/N"]),
    ];
    for (mut args, env, says) in cases {
        if args[0] == "label" {
            args.extend(["--models", &models]);
        }
        let o = freespace(&args, env);
        let e = error_line(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        for s in says {
            assert!(e.contains(s), "{args:?}: {e:?} lacks {s:?}");
        }
        assert!(!out.join("label-log.json").exists() && !out.join("label-log.1-of-4.json").exists(), "{args:?} did work");
    }
    // Both engines naming the same shard is fine.
    let mut same = slurm_and_k8s.clone();
    same[3].1 = "1".into();
    let o = freespace(&["label", photos_s, "--out", out_s, "--models", &models], &same);
    assert!(o.status.success() && out.join("label-log.1-of-4.json").exists(), "{}", text(&o));
}

#[test]
fn sharded_eval_merges_to_the_mean_and_pooled_iou_of_one_run() {
    let t = tempfile::tempdir().unwrap();
    let (pred, gt) = (t.path().join("pred"), t.path().join("gt"));
    std::fs::create_dir_all(&pred).unwrap();
    std::fs::create_dir_all(&gt).unwrap();
    for i in 0..9u32 {
        let g = image::GrayImage::from_fn(16, 12, |x, _| image::Luma([if x < 8 { 255 } else { 0 }]));
        let p = image::GrayImage::from_fn(16, 12, |x, y| image::Luma([if x < 4 + i % 7 && y > i % 3 { 255 } else { 0 }]));
        g.save(gt.join(format!("s{i}.png"))).unwrap();
        p.save(pred.join(format!("s{i}.png"))).unwrap();
    }
    let none: Vec<(&str, String)> = Vec::new();
    let one = t.path().join("one");
    let o = freespace(&["eval", "--pred", pred.to_str().unwrap(), "--gt", gt.to_str().unwrap(), "--csv", one.join("eval.csv").to_str().unwrap()], &none);
    assert!(o.status.success(), "{}", text(&o));
    let logs = t.path().join("shards");
    for s in ["0/3", "1/3", "2/3"] {
        let o = freespace(&["eval", "--pred", pred.to_str().unwrap(), "--gt", gt.to_str().unwrap(), "--shard", s, "--csv", logs.join(format!("eval.{}.csv", s.replace('/', "-of-"))).to_str().unwrap()], &none);
        assert!(o.status.success(), "{}", text(&o));
    }
    let single = merged(&[one.to_str().unwrap()], &none);
    let parts = merged(&[logs.to_str().unwrap()], &none);
    assert_eq!(parts["shards"]["count"], 3);
    assert_eq!(parts["complete"], true);
    assert_eq!(parts["items"], 9);
    for k in ["mean_iou", "pooled_iou", "mean_precision", "mean_recall"] {
        assert_eq!(parts["eval"][k], single["eval"][k], "{k}");
    }
    // And both equal the one run's own summary.
    let log: Value = serde_json::from_slice(&std::fs::read(one.join("eval-log.json")).unwrap()).unwrap();
    assert_eq!(single["eval"]["mean_iou"], log["summary"]["mean_iou"], "{log}");
}

#[test]
fn sharded_predict_writes_the_masks_of_one_run_and_merges() {
    let t = tempfile::tempdir().unwrap();
    let seg = t.path().join("segmenter");
    freespace_onnx::fixtures::write_segmenter_folder(&seg).unwrap();
    let names = photos(&t.path().join("photos"), 7);
    let none: Vec<(&str, String)> = Vec::new();
    let (one, parts) = (t.path().join("one"), t.path().join("parts"));
    let photos_s = t.path().join("photos");
    let o = freespace(&["predict", photos_s.to_str().unwrap(), "--segmenter", seg.to_str().unwrap(), "--out", one.to_str().unwrap()], &none);
    assert!(o.status.success(), "{}", text(&o));
    for s in ["0/3", "1/3", "2/3"] {
        let o = freespace(&["predict", photos_s.to_str().unwrap(), "--segmenter", seg.to_str().unwrap(), "--out", parts.to_str().unwrap(), "--shard", s], &none);
        assert!(o.status.success(), "{s}: {}", text(&o));
    }
    assert_eq!(local_masks(&parts), local_masks(&one));
    assert_eq!(local_masks(&one).len(), names.len());
    let m = merged(&[parts.to_str().unwrap()], &none);
    assert_eq!((m["complete"].clone(), m["counts"].clone(), m["duplicates"].clone()), (Value::Bool(true), serde_json::json!({ "predicted": names.len() }), serde_json::json!([])), "{m}");
    let o = freespace(&["predict", photos_s.to_str().unwrap(), "--segmenter", seg.to_str().unwrap(), "--out", parts.to_str().unwrap(), "--shard", "3/3"], &none);
    assert!(o.status.code() == Some(2) && error_line(&o).contains("3/3"), "{}", text(&o));
}

/// Three short simulated drives (MCAP, 80×60, 90 frames each) in `dir`.
fn drives(dir: &Path) -> Vec<String> {
    std::fs::create_dir_all(dir).unwrap();
    (1..=3)
        .map(|seed| {
            let name = format!("drive{seed}.mcap");
            let o = freespace(&["sim-drive", "--out", dir.join(&name).to_str().unwrap(), "--seed", &seed.to_string(), "--minutes", "0.3", "--width", "80", "--height", "60", "-q"], &[]);
            assert!(o.status.success(), "sim-drive: {}", text(&o));
            name
        })
        .collect()
}

/// Every file under `dir` (relative name → bytes), run logs and temporaries aside.
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut m = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
            if p.is_dir() {
                stack.push(p);
            } else if !rel.contains("-log") {
                m.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    m
}

#[test]
fn positives_and_annotate_read_robot_logs_from_s3_in_shards_and_merge() {
    let name = "positives_and_annotate_read_robot_logs_from_s3_in_shards_and_merge";
    let t = tempfile::tempdir().unwrap();
    let models = no_models(t.path());
    let logs_dir = t.path().join("logs");
    let names = drives(&logs_dir);
    let logs_s = logs_dir.to_str().unwrap();
    let none: Vec<(&str, String)> = Vec::new();
    let topic = ["--image-topic", "/camera/color/image_raw"];

    // Local references: one run over the folder.
    let p_one = t.path().join("p-one");
    let o = freespace(&["positives", logs_s, "--auto", "--out", p_one.to_str().unwrap(), "-q"], &none);
    assert!(o.status.success(), "positives: {}", text(&o));
    let a_one = t.path().join("a-one");
    let mut args = vec!["annotate", logs_s, "--out", a_one.to_str().unwrap(), "--models", &models, "-q"];
    args.extend(topic);
    let o = freespace(&args, &none);
    assert!(o.status.success(), "annotate: {}", text(&o));
    let (p_ref, a_ref) = (tree(&p_one), tree(&a_one));
    let images = p_ref.keys().filter(|k| k.starts_with("positives/")).count();
    assert!(images > 10, "{p_ref:?}");
    assert_eq!(a_ref.keys().filter(|k| k.ends_with(".mcap")).count(), names.len());

    // Local shards: the same positive images, per-log manifests and annotated logs.
    let p_parts = t.path().join("p-parts");
    for s in ["0/2", "1/2"] {
        let o = freespace(&["positives", logs_s, "--auto", "--out", p_parts.to_str().unwrap(), "--shard", s, "-q"], &none);
        assert!(o.status.success(), "positives {s}: {}", text(&o));
    }
    let parts = tree(&p_parts);
    // (The per-log .json files hold the scan's wall time; their .csv twins are the rows.)
    for (k, v) in p_ref.iter().filter(|(k, _)| k.starts_with("positives/") || k.ends_with(".csv") && k.starts_with("logs/")) {
        assert!(parts.get(k) == Some(v), "{k} differs between one run and two shards");
    }
    assert_eq!(parts.keys().filter(|k| k.starts_with("logs/")).count(), 2 * names.len());
    let m = merged(&[p_parts.to_str().unwrap()], &none);
    assert_eq!((m["complete"].clone(), m["counts"].clone()), (Value::Bool(true), serde_json::json!({ "picked": 3 })), "{m}");

    let Some(s3) = S3::start(name) else { return };
    let env = s3.env();
    let st = stores(&s3);
    let input = st.location(&s3.url("logs")).unwrap();
    for n in &names {
        input.put(n, std::fs::read(logs_dir.join(n)).unwrap(), false).unwrap();
    }
    let scratch = t.path().join("scratch");
    let scratch_s = scratch.to_str().unwrap();
    // positives s3:// → s3://, two concurrent shards.
    let p_url = s3.url("positives-out");
    let runs: Vec<_> = ["0/2", "1/2"]
        .iter()
        .map(|s| command(&["positives", &s3.url("logs"), "--auto", "--out", &p_url, "--shard", s, "--scratch", scratch_s, "-q"], &env).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap())
        .collect();
    for r in runs {
        let o = r.wait_with_output().unwrap();
        assert!(o.status.success(), "s3 positives: {}", text(&o));
    }
    let p_out = st.location(&p_url).unwrap();
    let pos = p_out.child("positives");
    let got: BTreeMap<String, Vec<u8>> = pos.list(&["png"]).unwrap().into_iter().map(|e| (format!("positives/{}", e.name), pos.read(&e.name).unwrap())).collect();
    let want: BTreeMap<String, Vec<u8>> = p_ref.iter().filter(|(k, _)| k.starts_with("positives/")).map(|(k, v)| (k.clone(), v.clone())).collect();
    assert!(got == want, "positives through s3:// differ from the local run's: {:?} vs {:?}", got.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>());
    let m = merged(&[&p_url], &env);
    assert_eq!((m["complete"].clone(), m["counts"].clone(), m["duplicates"].clone()), (Value::Bool(true), serde_json::json!({ "picked": 3 }), serde_json::json!([])), "{m}");
    // The manifest rows name the logs by URL.
    let csv: String = ["manifest.0-of-2.csv", "manifest.1-of-2.csv"].iter().map(|n| String::from_utf8(p_out.read(n).unwrap()).unwrap()).collect();
    let rows: Vec<&str> = csv.lines().filter(|l| !l.starts_with("log,")).collect();
    assert!(rows.len() == 270 && rows.iter().all(|l| l.starts_with(&s3.url("logs"))), "{}", &csv[..csv.len().min(600)]);
    // A rerun does nothing new.
    let o = freespace(&["positives", &s3.url("logs"), "--auto", "--out", &p_url, "--shard", "0/2", "--scratch", scratch_s, "-q"], &env);
    assert!(o.status.success() && text(&o).contains("0 logs scanned"), "{}", text(&o));

    // annotate s3:// → s3://: the local run's bytes, one MCAP per log.
    let (a_url, logs_url) = (s3.url("annotated"), s3.url("logs"));
    for s in ["0/2", "1/2"] {
        let mut args = vec!["annotate", &logs_url, "--out", &a_url, "--models", &models, "--shard", s, "--scratch", scratch_s, "-q"];
        args.extend(topic);
        let o = freespace(&args, &env);
        assert!(o.status.success(), "s3 annotate {s}: {}", text(&o));
    }
    let a_out = st.location(&a_url).unwrap();
    let got: BTreeMap<String, Vec<u8>> = a_out.list(&["mcap"]).unwrap().into_iter().map(|e| (e.name.clone(), a_out.read(&e.name).unwrap())).collect();
    assert!(got == a_ref, "annotated logs through s3:// differ from the local run's");
    let m = merged(&[&a_url], &env);
    assert_eq!((m["complete"].clone(), m["counts"].clone()), (Value::Bool(true), serde_json::json!({ "annotated": 3 })), "{m}");
    // One output file for a sharded run is refused before any work.
    let mut args = vec!["annotate", &logs_url, "--out", "/tmp/x.mcap", "--models", &models, "--shard", "1/2"];
    args.extend(topic);
    let o = freespace(&args, &env);
    assert!(o.status.code() == Some(2) && error_line(&o).contains("output folder or prefix"), "{}", text(&o));
    assert_eq!(std::fs::read_dir(&scratch).unwrap().count(), 0, "a scratch folder was left in {}", scratch.display());
    eprintln!("{name}: {images} positives and {} annotated logs through s3:// equal the local runs", got.len());
}

/// A run with `--scratch DIR` leaves DIR empty however it ends: done, failed before any work,
/// stdout closed (exit 141 skips destructors), SIGTERM mid-run (143); a SIGKILLed run's scratch
/// and staging folders are removed by the next run on this host.
#[test]
fn no_scratch_or_staging_folder_is_left_on_any_exit_path() {
    let t = tempfile::tempdir().unwrap();
    let models = no_models(t.path());
    let photos_dir = t.path().join("photos");
    photos(&photos_dir, 24);
    let scratch = t.path().join("scratch");
    let (scratch_s, photos_s) = (scratch.to_str().unwrap().to_string(), photos_dir.to_str().unwrap().to_string());
    let none: Vec<(&str, String)> = Vec::new();
    let left = |what: &str| {
        let v: Vec<String> = std::fs::read_dir(&scratch).map(|r| r.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()).unwrap_or_default();
        assert!(v.is_empty(), "{what}: left in the scratch folder: {v:?}");
    };
    let out = t.path().join("out");
    let out_s = out.to_str().unwrap().to_string();
    let staged = |what: &str| {
        let v: Vec<String> = std::fs::read_dir(&out).map(|r| r.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with('.')).collect()).unwrap_or_default();
        assert!(v.is_empty(), "{what}: left in the output folder: {v:?}");
    };
    // Done.
    let o = freespace(&["label", &photos_s, "--out", &out_s, "--models", &models, "--scratch", &scratch_s, "--chunk", "4"], &none);
    assert!(o.status.success(), "{}", text(&o));
    left("a finished label");
    staged("a finished label");
    // A usage error before any work.
    let o = freespace(&["label", &photos_s, "--out", "https://example.invalid/x", "--models", &models, "--scratch", &scratch_s], &none);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    left("a usage error");
    // stdout closed: `eval … | head -0` (the panic hook exits 141 without unwinding).
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let o = command(&["eval", "--pred", &out_s, "--gt", &out_s, "--scratch", &scratch_s], &none).stdout(Stdio::from(writer)).stderr(Stdio::piped()).output().unwrap();
    assert_eq!(o.status.code(), Some(141), "{}", text(&o));
    left("eval with a closed stdout");
    // SIGTERM after the first published mask (Slurm's scancel, Kubernetes).
    let out2 = t.path().join("out2");
    let mut child = command(&["label", &photos_s, "--out", out2.to_str().unwrap(), "--models", &models, "--scratch", &scratch_s, "--chunk", "1"], &none)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while std::fs::read_dir(&out2).map(|r| r.flatten().filter(|e| e.file_name().to_string_lossy().ends_with(".png")).count()).unwrap_or(0) == 0 {
        assert!(t0.elapsed() < Duration::from_secs(300), "no mask in 300 s");
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    let o = child.wait_with_output().unwrap();
    match o.status.code() {
        Some(0) => eprintln!("NOTE no_scratch_or_staging_folder_is_left_on_any_exit_path: label finished before SIGTERM"),
        c => assert_eq!(c, Some(143), "{}", text(&o)),
    }
    left("label after SIGTERM");
    let v: Vec<String> = std::fs::read_dir(&out2).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with('.')).collect();
    assert!(v.is_empty(), "label after SIGTERM left {v:?}");
    // What a SIGKILLed run of this host leaves (its pid gone) is removed by the next run.
    let host = freespace_batch::scratch::host();
    let dead_scratch = scratch.join(format!("freespace-label-0-of-1-4999999@{host}"));
    let dead_stage = out.join(format!(".freespace-tmp-0-of-1-4999999@{host}"));
    let dead_part = out.join(format!(".frame_000.png.4999999@{host}.part"));
    std::fs::create_dir_all(dead_scratch.join("in-0/0")).unwrap();
    std::fs::create_dir_all(&dead_stage).unwrap();
    std::fs::write(dead_stage.join("frame_000.png"), b"half").unwrap();
    std::fs::write(&dead_part, b"half").unwrap();
    let o = freespace(&["label", &photos_s, "--out", &out_s, "--models", &models, "--scratch", &scratch_s], &none);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("removed") && text(&o).contains("killed runs"), "{}", text(&o));
    left("the run after a SIGKILL");
    staged("the run after a SIGKILL");
}
