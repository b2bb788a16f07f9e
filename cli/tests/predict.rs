//! `freespace predict` end to end on a generated segmenter and procedural scenes: masks are the
//! segmenter's arg-max, probabilities round-trip, resume skips, `eval` scores the output, bad
//! inputs are the documented one-line errors; robot logs written by the independent Python
//! `rosbags` writer (skipped with a message when it is not installed); and `label --probabilities`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use freespace_core::scene::{render, SceneParams};
use freespace_labeller::eval::read_rgb;
use freespace_labeller::models::SegmenterModel;
use freespace_labeller::probability::read_probability_png;
use freespace_labeller::runtime::{available_or_skip, SessionConfig};

fn freespace(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(args)
        .env_remove("FREESPACE_MODELS")
        .output()
        .expect("run freespace")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// The fixture segmenter folder of [`freespace_onnx::fixtures::write_segmenter_folder`].
fn write_segmenter(dir: &Path) {
    freespace_onnx::fixtures::write_segmenter_folder(dir).unwrap();
}

/// Procedural scenes as PNG photos (and one JPEG), with their exact free-space masks.
fn write_scenes(photos: &Path, gt: &Path) -> Vec<PathBuf> {
    std::fs::create_dir_all(photos).unwrap();
    std::fs::create_dir_all(gt).unwrap();
    let mut out = Vec::new();
    for seed in 0..3u64 {
        let sc = render(&SceneParams {
            width: 96,
            height: 72,
            seed,
            ..Default::default()
        });
        let img = image::RgbImage::from_raw(96, 72, sc.rgb.as_raw().to_vec()).unwrap();
        let p = photos.join(if seed == 2 {
            format!("scene{seed}.jpg")
        } else {
            format!("scene{seed}.png")
        });
        img.save(&p).unwrap();
        image::GrayImage::from_raw(96, 72, sc.free.to_u8())
            .unwrap()
            .save(gt.join(format!("scene{seed}.png")))
            .unwrap();
        out.push(p);
    }
    out
}

fn read_gray(p: &Path) -> Vec<u8> {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_luma8()
        .into_raw()
}

/// Masks and probabilities in `out` / `probs` for `photo` are exactly what the segmenter gives.
fn check_against_model(
    model: &mut SegmenterModel,
    photo: &Path,
    name: &str,
    out: &Path,
    probs: Option<&Path>,
) {
    let rgb = read_rgb(photo).unwrap();
    let seg = model.predict(&rgb).unwrap();
    assert_eq!(
        read_gray(&out.join(format!("{name}.png"))),
        seg.argmax.to_u8(),
        "{name}: mask ≠ arg-max"
    );
    if let Some(probs) = probs {
        let back = read_probability_png(
            &probs.join(format!("{name}.png")),
            rgb.width(),
            rgb.height(),
        )
        .unwrap();
        let worst = back
            .iter()
            .zip(&seg.probability)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= 1.0 / 65535.0, "{name}: probability off by {worst}");
    }
}

#[test]
fn predict_writes_the_segmenters_argmax_resumes_and_eval_scores_it() {
    if !available_or_skip("predict_writes_the_segmenters_argmax_resumes_and_eval_scores_it") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let (seg, photos, gt) = (
        tmp.path().join("seg"),
        tmp.path().join("photos"),
        tmp.path().join("gt"),
    );
    let (out, probs, ovl) = (
        tmp.path().join("out"),
        tmp.path().join("probs"),
        tmp.path().join("ovl"),
    );
    write_segmenter(&seg);
    let files = write_scenes(&photos, &gt);
    let args = |extra: &[&str]| {
        let mut v: Vec<String> = vec![
            "predict".into(),
            s(&photos),
            "--segmenter".into(),
            s(&seg),
            "--out".into(),
            s(&out),
        ];
        v.extend([
            "--probabilities".into(),
            s(&probs),
            "--overlays".into(),
            s(&ovl),
            "--jobs".into(),
            "2".into(),
        ]);
        v.extend(["--threads".into(), "1".into()]);
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let run = |extra: &[&str]| {
        let a = args(extra);
        freespace(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let o = run(&[]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("3 predicted") && stdout(&o).contains("0 failed"),
        "{}",
        stdout(&o)
    );
    let mut model = SegmenterModel::open(&seg, &SessionConfig::with_threads(1)).unwrap();
    for f in &files {
        let name = f.file_stem().unwrap().to_string_lossy().into_owned();
        check_against_model(&mut model, f, &name, &out, Some(&probs));
        let ov = image::open(ovl.join(format!("{name}.png"))).unwrap();
        assert_eq!((ov.width(), ov.height()), (96, 72));
    }
    let log: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("predict-log.json")).unwrap())
            .unwrap();
    assert_eq!(log["images"].as_array().unwrap().len(), 3);

    // Resume: nothing is redone; a missing probability redoes its photo; --force redoes all.
    let before = std::fs::metadata(out.join("scene0.png"))
        .unwrap()
        .modified()
        .unwrap();
    let o = run(&[]);
    assert!(
        o.status.success()
            && stdout(&o).contains("0 predicted")
            && stdout(&o).contains("3 skipped"),
        "{}",
        stdout(&o)
    );
    assert_eq!(
        std::fs::metadata(out.join("scene0.png"))
            .unwrap()
            .modified()
            .unwrap(),
        before
    );
    std::fs::remove_file(probs.join("scene1.png")).unwrap();
    let o = run(&[]);
    assert!(
        stdout(&o).contains("1 predicted") && stdout(&o).contains("2 skipped"),
        "{}",
        stdout(&o)
    );
    assert!(probs.join("scene1.png").exists());
    let o = run(&["--force"]);
    assert!(stdout(&o).contains("3 predicted"), "{}", stdout(&o));

    // `eval` scores the masks: per image the IoU of the mask against the exact scene mask.
    let o = freespace(&["eval", "--pred", &s(&out), "--gt", &s(&gt)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("3 images: mean IoU"), "{}", stdout(&o));
    let csv = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    for f in &files {
        let name = f.file_stem().unwrap().to_string_lossy().into_owned();
        let pred = freespace_labeller::eval::read_mask(&out.join(format!("{name}.png"))).unwrap();
        let truth = freespace_labeller::eval::read_mask(&gt.join(format!("{name}.png"))).unwrap();
        let iou = freespace_core::metrics::confusion(&pred, &truth, None)
            .unwrap()
            .iou();
        let row = csv
            .lines()
            .find(|l| l.starts_with(&format!("{name},")))
            .unwrap_or_else(|| panic!("{csv}"));
        let got: f64 = row.split(',').nth(1).unwrap().parse().unwrap();
        assert!(
            (got - iou).abs() < 1e-4,
            "{name}: csv {got}, expected {iou}"
        );
    }
}

/// The last line of stderr, checked to be the only one.
fn one_error_line(o: &Output) -> String {
    assert_eq!(o.status.code(), Some(2), "{}{}", stdout(o), stderr(o));
    let e = stderr(o);
    let lines: Vec<&str> = e.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "not one line: {e}");
    lines[0].to_string()
}

#[test]
fn predict_defaults_to_the_models_segmenter_and_bad_segmenters_are_one_line_errors() {
    if !available_or_skip(
        "predict_defaults_to_the_models_segmenter_and_bad_segmenters_are_one_line_errors",
    ) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let (models, photos, gt, out) = (
        tmp.path().join("models"),
        tmp.path().join("photos"),
        tmp.path().join("gt"),
        tmp.path().join("out"),
    );
    std::fs::create_dir_all(&models).unwrap();
    write_scenes(&photos, &gt);
    // No segmenter installed: the error names the models folder and the fixes.
    let o = freespace(&[
        "predict",
        &s(&photos),
        "--out",
        &s(&out),
        "--models",
        &s(&models),
    ]);
    let e = one_error_line(&o);
    assert!(
        e.contains(&s(&models))
            && e.contains("role = \"segmenter\"")
            && e.contains("freespace train")
            && e.contains("--segmenter"),
        "{e}"
    );
    // Installed: it is the default.
    write_segmenter(&models.join("my_segmenter"));
    let o = freespace(&[
        "predict",
        &s(&photos),
        "--out",
        &s(&out),
        "--models",
        &s(&models),
    ]);
    assert!(
        o.status.success() && stdout(&o).contains("3 predicted"),
        "{}{}",
        stdout(&o),
        stderr(&o)
    );
    let mut model = SegmenterModel::open(
        &models.join("my_segmenter"),
        &SessionConfig::with_threads(1),
    )
    .unwrap();
    check_against_model(&mut model, &photos.join("scene0.png"), "scene0", &out, None);
    // A name in --models works too.
    let o = freespace(&[
        "predict",
        &s(&photos),
        "--out",
        &s(&out),
        "--models",
        &s(&models),
        "--segmenter",
        "my_segmenter",
    ]);
    assert!(
        o.status.success() && stdout(&o).contains("3 skipped"),
        "{}{}",
        stdout(&o),
        stderr(&o)
    );

    // Broken segmenter folders: no manifest, a TOML error, another role, a missing folder.
    let bad = tmp.path().join("bad");
    write_segmenter(&bad);
    std::fs::remove_file(bad.join("manifest.toml")).unwrap();
    let manifest = s(&bad.join("manifest.toml"));
    let run_bad = || {
        freespace(&[
            "predict",
            &s(&photos),
            "--out",
            &s(&out),
            "--segmenter",
            &s(&bad),
        ])
    };
    let e = one_error_line(&run_bad());
    assert!(
        e.contains(&manifest) && e.contains("no manifest.toml") && e.contains("freespace train"),
        "{e}"
    );
    std::fs::write(bad.join("manifest.toml"), "role = \"segmenter\"\nfile = \n").unwrap();
    let e = one_error_line(&run_bad());
    assert!(
        e.contains(&manifest) && e.contains("freespace train"),
        "{e}"
    );
    std::fs::write(
        bad.join("manifest.toml"),
        "role = \"depth\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n\
         size = { policy = \"multiple_of\", multiple = 4, long_side = 64 }\n[depth]\noutput = \"logits\"\nkind = \"depth\"\n",
    )
    .unwrap();
    let e = one_error_line(&run_bad());
    assert!(
        e.contains(&manifest) && e.contains("its role is \"depth\""),
        "{e}"
    );
    let gone = tmp.path().join("gone");
    let e = one_error_line(&freespace(&[
        "predict",
        &s(&photos),
        "--out",
        &s(&out),
        "--segmenter",
        &s(&gone),
    ]));
    assert!(e.contains(&s(&gone)) && e.contains("does not exist"), "{e}");
    // An input that is neither a photo nor a log.
    let txt = tmp.path().join("notes.txt");
    std::fs::write(&txt, "hello").unwrap();
    let e = one_error_line(&freespace(&[
        "predict",
        &s(&txt),
        "--out",
        &s(&out),
        "--models",
        &s(&models),
    ]));
    assert!(e.contains(&s(&txt)) && e.contains("neither a photo"), "{e}");
}

/// Logs written by `cli/tests/fixtures/predict_logs.py` (Python `rosbags`), or `None` with a
/// SKIP message when it cannot run.
fn log_fixtures(dir: &Path) -> Option<()> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/predict_logs.py");
    match Command::new("python3")
        .arg(&script)
        .arg("--out")
        .arg(dir)
        .output()
    {
        Ok(o) if o.status.success() => Some(()),
        Ok(o) => {
            eprintln!(
                "SKIP: log fixtures not written (pip install rosbags numpy): {}",
                String::from_utf8_lossy(&o.stderr)
            );
            None
        }
        Err(e) => {
            eprintln!("SKIP: python3 not available ({e}); pip install rosbags numpy");
            None
        }
    }
}

#[test]
fn predict_reads_the_image_topic_of_ros1_bags_and_ros2_mcap() {
    if !available_or_skip("predict_reads_the_image_topic_of_ros1_bags_and_ros2_mcap") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let fx = tmp.path().join("logs");
    if log_fixtures(&fx).is_none() {
        return;
    }
    let seg = tmp.path().join("seg");
    write_segmenter(&seg);
    let (bag, mcap) = (fx.join("drive.bag"), fx.join("drive_mcap"));
    let mut frames: Vec<(String, PathBuf)> = std::fs::read_dir(fx.join("frames"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| (p.file_stem().unwrap().to_string_lossy().into_owned(), p))
        .collect();
    frames.sort();
    assert_eq!(frames.len(), 4);
    let mut model = SegmenterModel::open(&seg, &SessionConfig::with_threads(1)).unwrap();
    for (topic, input, stem) in [
        ("/camera/image_raw", &bag, "drive"),
        ("/camera/compressed", &bag, "drive"),
        ("/camera/image_raw", &mcap, "drive_mcap"),
    ] {
        let out = tmp
            .path()
            .join(format!("out-{stem}-{}", topic.replace('/', "_")));
        let probs = out.with_extension("probs");
        let args = [
            "predict",
            &s(input),
            "--image-topic",
            topic,
            "--segmenter",
            &s(&seg),
            "--out",
            &s(&out),
            "--probabilities",
            &s(&probs),
            "--threads",
            "1",
        ];
        let o = freespace(&args);
        assert!(
            o.status.success() && stdout(&o).contains("4 predicted"),
            "{topic} {}: {}{}",
            input.display(),
            stdout(&o),
            stderr(&o)
        );
        // One mask per message, named `<log stem>-<stamp ns>`, equal to the segmenter on the frame's pixels.
        for (stamp, png) in &frames {
            check_against_model(
                &mut model,
                png,
                &format!("{stem}-{stamp}"),
                &out,
                Some(&probs),
            );
        }
        let o = freespace(&args);
        assert!(
            stdout(&o).contains("0 predicted") && stdout(&o).contains("4 skipped"),
            "{}",
            stdout(&o)
        );
    }
    // A log without the named topic, a topic that is not an image, a log without --image-topic.
    let listed = "/camera/compressed (sensor_msgs/CompressedImage, 4 msgs), /camera/image_raw (sensor_msgs/Image, 4 msgs)";
    let out = s(&tmp.path().join("out-err"));
    for (topic, why) in [
        (Some("/camera/rgb"), "no image topic \"/camera/rgb\""),
        (Some("/chatter"), "that topic is std_msgs/"),
        (None, "is a robot log"),
    ] {
        for log in [&bag, &mcap] {
            let mut args = vec![
                "predict".to_string(),
                s(log),
                "--segmenter".into(),
                s(&seg),
                "--out".into(),
                out.clone(),
            ];
            if let Some(t) = topic {
                args.extend(["--image-topic".into(), t.into()]);
            }
            let e = one_error_line(&freespace(
                &args.iter().map(String::as_str).collect::<Vec<_>>(),
            ));
            let listed = if log == &mcap {
                listed.replace("sensor_msgs/", "sensor_msgs/msg/")
            } else {
                listed.to_string()
            };
            assert!(
                e.contains(why) && e.contains(&listed) && e.contains("--image-topic"),
                "{e}"
            );
            assert!(e.contains(&s(log)), "{e}");
        }
    }
}

#[test]
fn label_writes_probabilities_and_resumes_on_them() {
    let tmp = tempfile::tempdir().unwrap();
    let (photos, gt, depth) = (
        tmp.path().join("photos"),
        tmp.path().join("gt"),
        tmp.path().join("depth"),
    );
    let (out, probs, models) = (
        tmp.path().join("out"),
        tmp.path().join("probs"),
        tmp.path().join("models"),
    );
    std::fs::create_dir_all(&depth).unwrap();
    std::fs::create_dir_all(&models).unwrap();
    let files = write_scenes(&photos, &gt);
    for seed in 0..3u64 {
        let sc = render(&SceneParams {
            width: 96,
            height: 72,
            seed,
            ..Default::default()
        });
        let mm: Vec<u16> = sc
            .depth
            .as_slice()
            .iter()
            .map(|&z| (z * 1000.0) as u16)
            .collect();
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(96, 72, mm)
            .unwrap()
            .save(depth.join(format!("scene{seed}.png")))
            .unwrap();
    }
    // No semantic prior installed: the mode decides whole superpixels, so the probability is
    // the mask itself (0 or 1), as documented.
    let args = [
        "label",
        &s(&photos),
        "--out",
        &s(&out),
        "--probabilities",
        &s(&probs),
        "--depth-dir",
        &s(&depth),
        "--models",
        &s(&models),
    ];
    let o = freespace(&args);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("3 labelled"), "{}", stdout(&o));
    for f in &files {
        let name = f.file_stem().unwrap().to_string_lossy().into_owned();
        let mask = read_gray(&out.join(format!("{name}.png")));
        let p = read_probability_png(&probs.join(format!("{name}.png")), 96, 72).unwrap();
        assert!(
            mask.iter()
                .zip(&p)
                .all(|(&m, &q)| (m == 255 && q == 1.0) || (m == 0 && q == 0.0)),
            "{name}"
        );
    }
    let o = freespace(&args);
    assert!(
        stdout(&o).contains("0 labelled") && stdout(&o).contains("3 skipped"),
        "{}",
        stdout(&o)
    );
    std::fs::remove_file(probs.join("scene2.png")).unwrap();
    let o = freespace(&args);
    assert!(
        stdout(&o).contains("1 labelled") && stdout(&o).contains("2 skipped"),
        "{}",
        stdout(&o)
    );
    assert!(probs.join("scene2.png").exists());
}
