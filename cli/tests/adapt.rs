//! `freespace adapt` end to end on generated photos and small hand-written MCAP logs: it
//! trains, scores against the installed segmenter, installs with a provenance file and writes
//! the report; a run stopped after a stage (`FREESPACE_ADAPT_STOP_AFTER`, as a kill would)
//! resumes and finishes with the same model, byte for byte; a candidate that loses is kept out;
//! bad inputs are one clear error each. The recipe runs on a fixture features model (a
//! `--recipe` file), so no downloaded model is needed; the tests skip without ONNX Runtime.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use freespace_core::scene::{render, SceneKind, SceneParams};
use freespace_labeller::models::manifest::{presets, SizePolicy};
use freespace_onnx::fixtures;

fn freespace(args: &[&str], env: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(args)
        .env_remove("FREESPACE_ADAPT_STOP_AFTER")
        .envs(env.iter().copied())
        .output()
        .expect("run freespace")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// A models directory with a fixture CNN features model `cnn` (no depth, prior or segmenter:
/// the teacher runs on the photos alone), and a recipe file training a small head on it.
fn setup(t: &Path) -> (PathBuf, PathBuf) {
    let models = t.join("models");
    let dir = models.join("cnn");
    std::fs::create_dir_all(&dir).expect("mkdir");
    fixtures::cnn("image", &["feat_s8", "feat_s16"], 8, 6)
        .save(&dir.join("model.onnx"))
        .expect("save");
    let mut m = presets::efficientnet_lite0();
    m.input.size = SizePolicy::MultipleOf { multiple: 32, long_side: 640 };
    if let Some(f) = m.features.as_mut() {
        f.outputs = vec!["feat_s8".into(), "feat_s16".into()];
    }
    m.save(&dir).expect("manifest");
    let recipe = t.join("recipe.json");
    std::fs::write(
        &recipe,
        r#"{"features": "cnn", "size": 64, "output_stride": 8, "head_dim": 16, "schedule": {"epochs": 3, "batch": 2}}"#,
    )
    .expect("recipe");
    (models, recipe)
}

/// Procedural 160×120 scenes as a folder of photos `f00.png` … (in time order by name).
fn photos(dir: &Path, n: u64) {
    std::fs::create_dir_all(dir).expect("mkdir");
    for i in 0..n {
        let sc = render(&SceneParams {
            seed: 40 + i,
            width: 160,
            height: 120,
            kind: if i % 2 == 0 { SceneKind::Corridor } else { SceneKind::Room },
            ..SceneParams::default()
        });
        image::RgbImage::from_raw(sc.rgb.width() as u32, sc.rgb.height() as u32, sc.rgb.as_raw().to_vec())
            .expect("rgb")
            .save(dir.join(format!("f{i:02}.png")))
            .expect("save");
    }
}

fn adapt(photos: &Path, models: &Path, recipe: &Path, out: &Path, work: &Path, extra: &[&str], env: &[(&str, &str)]) -> Output {
    let mut args = vec![
        "adapt".to_string(),
        s(photos),
        "--out".into(),
        s(out),
        "--work".into(),
        s(work),
        "--models".into(),
        s(models),
        "--recipe".into(),
        s(recipe),
        "--threads".into(),
        "1".into(),
        "--seed".into(),
        "3".into(),
    ];
    args.extend(extra.iter().map(|x| x.to_string()));
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    freespace(&argv, env)
}

#[test]
fn adapt_on_photos_installs_with_provenance_and_resumes_to_the_same_model() {
    if !freespace_labeller::runtime::available_or_skip("adapt_on_photos_installs_with_provenance_and_resumes_to_the_same_model") {
        return;
    }
    let t = tempfile::tempdir().expect("tmp");
    let (models, recipe) = setup(t.path());
    let pics = t.path().join("photos");
    photos(&pics, 10);

    // Straight through, into a models directory with no segmenter: the student is installed.
    let (inst_a, work_a) = (t.path().join("inst_a"), t.path().join("work_a"));
    let o = adapt(&pics, &models, &recipe, &inst_a.join("student"), &work_a, &["--gt", &s(&work_a.join("teacher"))], &[]);
    assert!(o.status.success(), "{}", text(&o));
    let e = text(&o);
    assert!(e.contains("no segmenter was installed") && e.contains("installed"), "{e}");
    let installed = inst_a.join("student");
    assert!(installed.join("manifest.toml").is_file() && installed.join("model.onnx").is_file(), "{e}");
    let prov: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(installed.join("provenance.json")).expect("provenance")).expect("json");
    assert_eq!(prov["frames"]["total"], 10);
    assert_eq!(prov["frames"]["held_out"], serde_json::json!(["f08", "f09"]), "the last frames in time are held out");
    assert_eq!(prov["frames"]["trained_on"].as_array().map(Vec::len), Some(8));
    assert_eq!(prov["recipe"]["features"], "cnn");
    assert!(prov["date"].as_str().is_some_and(|d| d.ends_with('Z')), "{prov}");
    assert!(prov["scores"]["student"]["teacher_iou"].as_f64().is_some(), "{prov}");
    // --gt with the teacher's own masks: the teacher scores 1 against itself.
    assert_eq!(prov["scores"]["ground_truth"]["teacher"]["all"].as_f64(), Some(1.0), "{prov}");
    let report = std::fs::read_to_string(work_a.join("report.html")).expect("report");
    assert!(report.contains("f09 teacher") && report.contains("f09 student") && report.contains("data:image/png;base64,"));

    // Stopped after the labels, then after the first epoch (as a kill would), then rerun:
    // the same model, byte for byte.
    let (inst_b, work_b) = (t.path().join("inst_b"), t.path().join("work_b"));
    for stop in ["frames", "label", "epoch1", "train"] {
        let o = adapt(&pics, &models, &recipe, &inst_b.join("student"), &work_b, &["--gt", &s(&work_a.join("teacher"))], &[("FREESPACE_ADAPT_STOP_AFTER", stop)]);
        assert_eq!(o.status.code(), Some(75), "{stop}: {}", text(&o));
        assert!(!inst_b.join("student").exists(), "{stop}: nothing is installed before the end");
    }
    assert!(work_b.join("student/checkpoints/last.safetensors").is_file());
    let o = adapt(&pics, &models, &recipe, &inst_b.join("student"), &work_b, &["--gt", &s(&work_a.join("teacher"))], &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("resuming"), "{}", text(&o));
    assert_eq!(
        std::fs::read(installed.join("model.onnx")).expect("a"),
        std::fs::read(inst_b.join("student/model.onnx")).expect("b"),
        "the interrupted run finishes with the same model"
    );

    // The same work folder with other settings is refused, not mixed.
    let o = adapt(&pics, &models, &recipe, &inst_b.join("student"), &work_b, &["--holdout", "0.3"], &[]);
    assert!(!o.status.success() && text(&o).contains("other inputs or settings"), "{}", text(&o));

    // A candidate that must gain 0.01 over an identical installed model loses: kept out,
    // reported, exit status 4; --force installs it.
    let work_c = t.path().join("work_c");
    let o = adapt(&pics, &models, &recipe, &inst_a.join("again"), &work_c, &["--margin", "-0.01"], &[]);
    assert_eq!(o.status.code(), Some(4), "{}", text(&o));
    let e = text(&o);
    assert!(e.contains("the student loses") && e.contains("kept out"), "{e}");
    assert!(!inst_a.join("again").exists());
    let report = std::fs::read_to_string(work_c.join("report.html")).expect("report");
    assert!(report.contains("Kept out") && report.contains("installed segmenter"), "report");
    let o = adapt(&pics, &models, &recipe, &inst_a.join("again"), &work_c, &["--margin", "-0.01", "--force"], &[]);
    assert!(o.status.success() && text(&o).contains("(--force)"), "{}", text(&o));
    assert!(inst_a.join("again/manifest.toml").is_file());
}

#[test]
fn a_models_directory_that_cannot_be_written_is_refused_before_any_work() {
    let t = tempfile::tempdir().expect("tmp");
    let (models, recipe) = setup(t.path());
    let pics = t.path().join("photos");
    photos(&pics, 2);
    // A file where the models directory should be: no user, root included, can create in it.
    let file = t.path().join("not_a_dir");
    std::fs::write(&file, b"x").expect("file");
    let work = t.path().join("work");
    let o = adapt(&pics, &models, &recipe, &file.join("student"), &work, &[], &[]);
    let e = text(&o);
    assert!(!o.status.success() && e.contains("is not writable") && e.contains("not_a_dir"), "{e}");
    assert!(!work.exists(), "nothing was started");
}

// --- small ROS 2 MCAP logs, CDR written by hand ---

/// A little-endian CDR message body.
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(vec![0, 1, 0, 0])
    }
    fn align(&mut self, n: usize) {
        while (self.0.len() - 4) % n != 0 {
            self.0.push(0);
        }
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.0.extend(v.to_le_bytes());
        self
    }
    fn string(&mut self, v: &str) -> &mut Self {
        self.u32(v.len() as u32 + 1);
        self.0.extend(v.as_bytes());
        self.0.push(0);
        self
    }
    fn header(&mut self, t_ns: u64) -> &mut Self {
        self.u32((t_ns / 1_000_000_000) as u32).u32((t_ns % 1_000_000_000) as u32).string("base")
    }
}

/// A 10 s drive at 10 Hz: camera frames of generated scenes, and (when asked) odometry at
/// `speed` m/s and a laser scan with everything at `range` m.
fn mcap(path: &Path, odom: Option<f64>, laser: Option<f32>) {
    use freespace_logs::mcap_out::McapOut;
    let mut w = McapOut::create(path).expect("mcap");
    let meta = BTreeMap::new();
    let cam = w.channel("/camera/image_raw", "sensor_msgs/msg/Image", "ros2msg", b"", "cdr", &meta).expect("ch");
    let od = w.channel("/odom", "nav_msgs/msg/Odometry", "ros2msg", b"", "cdr", &meta).expect("ch");
    let sc = w.channel("/scan", "sensor_msgs/msg/LaserScan", "ros2msg", b"", "cdr", &meta).expect("ch");
    for k in 0..100u64 {
        let t = 1_000_000_000 + k * 100_000_000;
        if k % 10 == 0 {
            let scene = render(&SceneParams { seed: k, width: 64, height: 48, kind: SceneKind::Corridor, ..SceneParams::default() });
            let mut m = Cdr::new();
            m.header(t).u32(48).u32(64).string("rgb8");
            m.0.push(0);
            m.u32(64 * 3).u32((64 * 48 * 3) as u32);
            m.0.extend(scene.rgb.as_raw());
            w.write(cam, t, t, &m.0).expect("write");
        }
        if let Some(v) = odom {
            let mut m = Cdr::new();
            m.header(t).string("base_link");
            for _ in 0..7 + 36 {
                m.f64(0.0);
            }
            m.f64(v);
            for _ in 0..5 + 36 {
                m.f64(0.0);
            }
            w.write(od, t, t, &m.0).expect("write");
        }
        if let Some(r) = laser {
            let mut m = Cdr::new();
            m.header(t).f32(-1.5).f32(1.5).f32(0.1).f32(0.0).f32(0.1).f32(0.05).f32(20.0);
            m.u32(31);
            for _ in 0..31 {
                m.f32(r);
            }
            m.u32(0);
            w.write(sc, t, t, &m.0).expect("write");
        }
    }
    w.finish().expect("finish");
}

#[test]
fn logs_without_the_rules_topics_or_without_positives_say_why() {
    let t = tempfile::tempdir().expect("tmp");
    let (models, recipe) = setup(t.path());
    let inst = t.path().join("inst");
    // Only a camera: the error names the missing role and lists the topics the log has.
    let cam_only = t.path().join("camera_only.mcap");
    mcap(&cam_only, None, None);
    let o = adapt(&cam_only, &models, &recipe, &inst.join("a"), &t.path().join("wa"), &[], &[]);
    let e = text(&o);
    assert!(!o.status.success() && e.contains("wheel topic") && e.contains("/camera/image_raw"), "{e}");
    // Standing still with a wall ahead: no positive, and the counts say which rule failed.
    let still = t.path().join("still.mcap");
    mcap(&still, Some(0.0), Some(0.5));
    let o = adapt(&still, &models, &recipe, &inst.join("b"), &t.path().join("wb"), &[], &[]);
    let e = text(&o);
    assert!(!o.status.success() && e.contains("no positive frame") && e.contains("speed never reached"), "{e}");
    // Driving at 1.5 m/s into a clear corridor: every frame but the window's edges is positive,
    // and the frames are the log's.
    let drive = t.path().join("drive.mcap");
    mcap(&drive, Some(1.5), Some(10.0));
    let o = adapt(&drive, &models, &recipe, &inst.join("c"), &t.path().join("wc"), &[], &[("FREESPACE_ADAPT_STOP_AFTER", "frames")]);
    assert_eq!(o.status.code(), Some(75), "{}", text(&o));
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path().join("wc/frames.json")).expect("frames")).expect("json");
    let n = f["frames"].as_array().map_or(0, Vec::len);
    assert!((6..=10).contains(&n), "{n} positives of 10 frames: {f}");
}
