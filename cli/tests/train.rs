//! `freespace train` end to end on generated data: the features model's input policy is checked
//! before any photo is read; a frozen head trains on soft (16-bit probability) targets with
//! letterboxed views and exports a letterboxing segmenter folder that `SegmenterModel` serves.

use std::path::Path;
use std::process::{Command, Output};

use freespace_core::scene::{render, SceneKind, SceneParams};
use freespace_labeller::models::manifest::{presets, Fit, SizePolicy};
use freespace_labeller::models::Manifest;
use freespace_onnx::fixtures;

fn freespace(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(args)
        .output()
        .expect("run freespace")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// A fixture CNN (`feat_s8`, `feat_s16`: block means of the image) as a features folder with
/// the given input size policy.
fn features_folder(dir: &Path, size: SizePolicy) {
    std::fs::create_dir_all(dir).expect("mkdir");
    fixtures::cnn("image", &["feat_s8", "feat_s16"], 8, 6)
        .save(&dir.join("model.onnx"))
        .expect("save");
    let mut m = presets::efficientnet_lite0();
    m.input.size = size;
    if let Some(f) = m.features.as_mut() {
        f.outputs = vec!["feat_s8".into(), "feat_s16".into()];
    }
    m.save(dir).expect("manifest");
}

/// Procedural 160×120 scenes: photos, and their free-space masks as 16-bit probabilities
/// (0.9 on free ground, 0.1 elsewhere, so every pixel has certainty 0.8) or 0/255 masks.
fn scenes(dir: &Path, n: u64) {
    for sub in ["images", "probs", "masks"] {
        std::fs::create_dir_all(dir.join(sub)).expect("mkdir");
    }
    for i in 0..n {
        let sc = render(&SceneParams {
            seed: i,
            width: 160,
            height: 120,
            kind: if i % 2 == 0 {
                SceneKind::Corridor
            } else {
                SceneKind::Room
            },
            ..SceneParams::default()
        });
        let (w, h) = (sc.rgb.width() as u32, sc.rgb.height() as u32);
        image::RgbImage::from_raw(w, h, sc.rgb.as_raw().to_vec())
            .expect("rgb")
            .save(dir.join(format!("images/s{i}.png")))
            .expect("save");
        let free = sc.free.as_slice();
        let p16: Vec<u16> = free.iter().map(|&f| if f { 58982 } else { 6554 }).collect();
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, p16)
            .expect("p16")
            .save(dir.join(format!("probs/s{i}.png")))
            .expect("save");
        let m8: Vec<u8> = free.iter().map(|&f| if f { 255 } else { 0 }).collect();
        image::GrayImage::from_raw(w, h, m8)
            .expect("m8")
            .save(dir.join(format!("masks/s{i}.png")))
            .expect("save");
    }
}

#[test]
fn a_features_model_that_cannot_serve_the_size_is_refused_before_any_photo_is_read() {
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    features_folder(
        &models.join("fixed513"),
        SizePolicy::Fixed {
            width: 513,
            height: 513,
        },
    );
    // The photo folders do not even exist: the policy check comes first.
    let o = freespace(&[
        "train",
        "--arch",
        "frozen-head",
        "--features",
        "fixed513",
        "--models",
        &s(&models),
        "--images",
        &s(&t.path().join("nope")),
        "--masks",
        &s(&t.path().join("nope")),
        "--out",
        &s(&t.path().join("out/model.onnx")),
        "--size",
        "224",
    ]);
    let e = text(&o);
    assert!(!o.status.success());
    assert!(
        e.contains("cannot serve --size 224")
            && e.contains("fixed at 513×513")
            && e.contains("use --size 513"),
        "{e}"
    );
    features_folder(
        &models.join("m32"),
        SizePolicy::MultipleOf {
            multiple: 32,
            long_side: 640,
        },
    );
    let o = freespace(&[
        "train",
        "--arch",
        "frozen-head",
        "--features",
        "m32",
        "--models",
        &s(&models),
        "--images",
        &s(&t.path().join("nope")),
        "--masks",
        &s(&t.path().join("nope")),
        "--out",
        &s(&t.path().join("out/model.onnx")),
        "--size",
        "100",
    ]);
    let e = text(&o);
    assert!(
        e.contains("multiples of 32") && e.contains("use --size 96 or 128"),
        "{e}"
    );
}

#[test]
fn self_train_refuses_features_the_head_cannot_use_before_labelling() {
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    features_folder(
        &models.join("fixed513"),
        SizePolicy::Fixed {
            width: 513,
            height: 513,
        },
    );
    scenes(&t.path().join("data"), 2);
    let out = t.path().join("out");
    for (features, expect) in [("fixed513", "cannot serve --size"), ("absent", "absent")] {
        let o = freespace(&[
            "self-train",
            &s(&t.path().join("data/images")),
            "--out",
            &s(&out),
            "--features",
            features,
            "--models",
            &s(&models),
        ]);
        let e = text(&o);
        assert!(!o.status.success(), "{e}");
        assert!(e.contains(expect) && !e.contains("self-train 1/3"), "{features}: {e}");
        assert!(!out.join("self-train").exists(), "{features}: the first pass started: {e}");
    }
}

#[test]
fn frozen_head_trains_on_soft_targets_with_letterbox_and_serves() {
    if !freespace_labeller::runtime::available_or_skip(
        "frozen_head_trains_on_soft_targets_with_letterbox_and_serves",
    ) {
        return;
    }
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    features_folder(
        &models.join("cnn"),
        SizePolicy::MultipleOf {
            multiple: 32,
            long_side: 640,
        },
    );
    scenes(t.path(), 6);
    let out = t.path().join("seg/model.onnx");
    let train = |masks: &str, soft: bool| {
        let mut args = vec![
            "train".to_string(),
            "--arch".into(),
            "frozen-head".into(),
            "--features".into(),
            "cnn".into(),
            "--models".into(),
            s(&models),
            "--images".into(),
            s(&t.path().join("images")),
            "--masks".into(),
            s(&t.path().join(masks)),
            "--out".into(),
            s(&out),
            "--size".into(),
            "64".into(),
            "--epochs".into(),
            "3".into(),
            "--batch".into(),
            "3".into(),
            "--views".into(),
            "2".into(),
            "--head-dim".into(),
            "16".into(),
            "--threads".into(),
            "1".into(),
            "--seed".into(),
            "5".into(),
        ];
        if soft {
            args.push("--soft".into());
        }
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        freespace(&refs)
    };
    // 8-bit masks are not probability PNGs.
    let o = train("masks", true);
    assert!(!o.status.success());
    let e = text(&o);
    assert!(
        e.contains("not a 16-bit greyscale probability PNG")
            && e.contains("freespace label --probabilities"),
        "{e}"
    );
    let o = train("probs", true);
    assert!(o.status.success(), "{}", text(&o));
    let m = Manifest::load(out.parent().expect("dir")).expect("manifest");
    assert_eq!(m.input.fit, Fit::Letterbox);
    assert_eq!(
        m.input.size,
        SizePolicy::Fixed {
            width: 64,
            height: 64
        }
    );
    // The folder serves: a 160×120 photo comes back as a 160×120 probability map.
    let sc = freespace_labeller::runtime::SessionConfig::with_threads(1);
    let mut seg = freespace_labeller::models::SegmenterModel::open(out.parent().expect("dir"), &sc)
        .expect("open");
    let photo = render(&SceneParams {
        seed: 99,
        width: 160,
        height: 120,
        ..SceneParams::default()
    })
    .rgb;
    let p = seg.predict(&photo).expect("predict");
    assert_eq!((p.width, p.height), (160, 120));
    assert!(p.probability.iter().all(|v| (0.0..=1.0).contains(v)));
    // Same seed, same losses: the run is deterministic.
    let log = |o: &Output| {
        String::from_utf8_lossy(&o.stderr)
            .lines()
            .filter(|l| l.starts_with("epoch"))
            .map(str::to_string)
            .collect::<Vec<_>>()
    };
    let a = log(&o);
    std::fs::remove_dir_all(out.parent().expect("dir")).expect("rm");
    let b = log(&train("probs", true));
    let strip = |v: &[String]| {
        v.iter()
            .map(|l| l.split(" (").next().unwrap_or_default().to_string())
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&a), strip(&b));
    assert_eq!(a.len(), 3, "{a:?}");
}

#[test]
fn segformer_ade_head_starts_from_an_ade20k_classifier() {
    use freespace_train::params::save_safetensors;
    use freespace_train::segformer::SegformerConfig;
    let t = tempfile::tempdir().expect("tmp");
    scenes(t.path(), 3);
    // Generated stand-ins for the HF files: an ADE20K SegFormer (150 classes) and a 2-class one.
    let ade = t.path().join("ade.safetensors");
    let host = SegformerConfig::b0(150).init(1).and_then(|p| p.to_host()).expect("init");
    save_safetensors(&ade, &host, Default::default()).expect("save");
    let two = t.path().join("two.safetensors");
    let host = SegformerConfig::b0(2).init(1).and_then(|p| p.to_host()).expect("init");
    save_safetensors(&two, &host, Default::default()).expect("save");
    let out = t.path().join("seg/model.onnx");
    let run = |init: &Path| {
        freespace(&[
            "train", "--images", &s(&t.path().join("images")), "--masks", &s(&t.path().join("masks")),
            "--out", &s(&out), "--size", "64", "--epochs", "1", "--batch", "3", "--threads", "1",
            "--init", &s(init), "--ade-head",
        ])
    };
    let o = run(&two);
    assert!(!o.status.success());
    assert!(text(&o).contains("no 150-class ADE20K classifier"), "{}", text(&o));
    let o = freespace(&["train", "--images", "i", "--masks", "m", "--out", "o.onnx", "--ade-head"]);
    assert!(!o.status.success() && text(&o).contains("--init"), "{}", text(&o));
    if !freespace_labeller::runtime::available_or_skip("segformer_ade_head_starts_from_an_ade20k_classifier") {
        return;
    }
    let o = run(&ade);
    assert!(o.status.success(), "{}", text(&o));
    // The export keeps the 150-class classifier and outputs the two group logits.
    let m = freespace_onnx::OnnxModel::load(&out).expect("load");
    let outs = m.outputs();
    assert_eq!(outs.len(), 1);
    assert!(format!("{:?}", outs[0]).contains("logits"));
    assert!(m.value_names().iter().any(|n| n == "ade_logits"));
    let sc = freespace_labeller::runtime::SessionConfig::with_threads(1);
    let mut seg = freespace_labeller::models::SegmenterModel::open(out.parent().expect("dir"), &sc).expect("open");
    let photo = render(&SceneParams { seed: 7, width: 160, height: 120, ..SceneParams::default() }).rgb;
    assert_eq!(seg.predict(&photo).expect("predict").probability.len(), 160 * 120);
}

fn deeplab_args<'a>(
    models: &'a str,
    images: &'a str,
    masks: &'a str,
    out: &'a str,
    size: &'a str,
) -> Vec<&'a str> {
    vec![
        "train",
        "--arch",
        "deeplabv3-ade",
        "--models",
        models,
        "--images",
        images,
        "--masks",
        masks,
        "--out",
        out,
        "--size",
        size,
    ]
}

/// `--arch deeplabv3-ade` refuses a size that is not 8k + 1, a missing base folder and a base
/// that is not the ADE20K DeepLab, each in one line and before any photo is read.
#[test]
fn deeplab_bad_size_and_bad_base_are_refused_before_any_photo_is_read() {
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    let (m, nope, out) = (
        s(&models),
        s(&t.path().join("nope")),
        s(&t.path().join("out/model.onnx")),
    );
    let o = freespace(&deeplab_args(&m, &nope, &nope, &out, "224"));
    let e = text(&o);
    assert!(
        !o.status.success() && e.contains("8k + 1") && e.contains("got 224"),
        "{e}"
    );
    let o = freespace(&deeplab_args(&m, &nope, &nope, &out, "321"));
    let e = text(&o);
    assert!(
        !o.status.success() && e.contains("deeplab base model") && e.contains("deeplabv3_ade20k"),
        "{e}"
    );
    // A features folder with another network.
    features_folder(
        &models.join("deeplabv3_ade20k"),
        SizePolicy::Fixed {
            width: 513,
            height: 513,
        },
    );
    let o = freespace(&deeplab_args(&m, &nope, &nope, &out, "321"));
    let e = text(&o);
    assert!(
        !o.status.success() && e.contains("no Conv with 3 → 32 channels"),
        "{e}"
    );
}

/// With the shared DeepLab: a one-epoch fine-tune at 65² on procedural scenes, resumed to two
/// epochs, exports a letterboxing segmenter folder that `--predict` runs.
#[test]
fn deeplab_fine_tunes_resumes_exports_and_predicts() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/models/deeplabv3_mnv2_ade20k.onnx");
    if !src.is_file() {
        eprintln!(
            "SKIP deeplab_fine_tunes_resumes_exports_and_predicts: ../shared/models is absent"
        );
        return;
    }
    if !freespace_labeller::runtime::available_or_skip(
        "deeplab_fine_tunes_resumes_exports_and_predicts",
    ) {
        return;
    }
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    let mut man = presets::deeplab_prior();
    man.file = src.clone();
    man.save(&models.join("deeplabv3_ade20k"))
        .expect("manifest");
    scenes(t.path(), 3);
    let (m, images, masks) = (
        s(&models),
        s(&t.path().join("images")),
        s(&t.path().join("masks")),
    );
    let out = s(&t.path().join("out/model.onnx"));
    let pred = s(&t.path().join("pred"));
    let mut a = deeplab_args(&m, &images, &masks, &out, "65");
    a.extend([
        "--epochs",
        "2",
        "--stop-after",
        "1",
        "--batch",
        "2",
        "--lr",
        "0.001",
        "--threads",
        "1",
    ]);
    let o = freespace(&a);
    assert!(o.status.success(), "{}", text(&o));
    let mut b = deeplab_args(&m, &images, &masks, &out, "65");
    b.extend([
        "--epochs",
        "2",
        "--resume",
        "--batch",
        "2",
        "--lr",
        "0.001",
        "--threads",
        "1",
        "--predict",
        &images,
        "--predict-out",
        &pred,
    ]);
    let o = freespace(&b);
    let e = text(&o);
    assert!(
        o.status.success() && e.contains("epoch   2") && !e.contains("epoch   1:"),
        "{e}"
    );
    let man = Manifest::load(&t.path().join("out")).expect("manifest");
    assert_eq!(man.input.fit, Fit::Letterbox);
    assert_eq!(
        man.input.size,
        SizePolicy::Fixed {
            width: 65,
            height: 65
        }
    );
    for i in 0..3 {
        let p = image::open(t.path().join(format!("pred/s{i}.png")))
            .expect("prediction")
            .to_luma8();
        assert_eq!((p.width(), p.height()), (160, 120));
    }
}

/// `--export-size`: a head trained on letterboxed 64² squares is exported with a 96×64 input
/// (a multiple_of-32 backbone) and serves 160×120 photos; sizes the backbone cannot take, a
/// malformed value, `--output-stride 16` on a non-DeepLab backbone and either flag on another
/// architecture are refused before any photo is read.
#[test]
fn frozen_head_exports_at_another_input_shape_and_refuses_what_cannot_be_exported() {
    let name = "frozen_head_exports_at_another_input_shape_and_refuses_what_cannot_be_exported";
    if !freespace_labeller::runtime::available_or_skip(name) {
        return;
    }
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    features_folder(
        &models.join("cnn"),
        SizePolicy::MultipleOf {
            multiple: 32,
            long_side: 640,
        },
    );
    scenes(t.path(), 4);
    let out = t.path().join("seg/model.onnx");
    let run = |extra: &[&str], images: &Path| {
        let mut args = vec![
            "train", "--arch", "frozen-head", "--features", "cnn", "--models",
        ];
        let (m, i, k, o) = (s(&models), s(images), s(&t.path().join("masks")), s(&out));
        args.extend([m.as_str(), "--images", i.as_str(), "--masks", k.as_str(), "--out", o.as_str()]);
        args.extend(["--size", "64", "--epochs", "1", "--batch", "2", "--views", "1"]);
        args.extend(["--head-dim", "8", "--threads", "1"]);
        args.extend(extra);
        freespace(&args)
    };
    let nope = t.path().join("nope");
    for (extra, want) in [
        (&["--export-size", "100x64"][..], "multiples of 32"),
        (&["--export-size", "96x"][..], "WIDTHxHEIGHT"),
        (&["--output-stride", "16"][..], "DeepLab features graph only"),
        (&["--output-stride", "4"][..], "expected 8 or 16"),
    ] {
        let o = run(extra, &nope);
        assert!(!o.status.success(), "{extra:?}");
        let e = text(&o);
        assert!(e.contains(want), "{extra:?}: {e}");
    }
    let o = freespace(&[
        "train", "--images", &s(&nope), "--masks", &s(&nope), "--out", &s(&out),
        "--export-size", "96x64",
    ]);
    assert!(text(&o).contains("apply to --arch frozen-head"), "{}", text(&o));
    let o = run(&["--export-size", "96x64"], &t.path().join("images"));
    assert!(o.status.success(), "{}", text(&o));
    let dir = out.parent().expect("dir");
    let m = Manifest::load(dir).expect("manifest");
    assert_eq!(m.input.size, SizePolicy::Fixed { width: 96, height: 64 });
    let sc = freespace_labeller::runtime::SessionConfig::with_threads(1);
    let mut seg = freespace_labeller::models::SegmenterModel::open(dir, &sc).expect("open");
    let photo = render(&SceneParams {
        seed: 7,
        width: 160,
        height: 120,
        ..SceneParams::default()
    })
    .rgb;
    let p = seg.predict(&photo).expect("predict");
    assert_eq!((p.width, p.height), (160, 120));
}

fn effnet_args<'a>(
    models: &'a str,
    images: &'a str,
    masks: &'a str,
    out: &'a str,
    size: &'a str,
) -> Vec<&'a str> {
    vec![
        "train",
        "--arch",
        "efficientnet-lite0",
        "--models",
        models,
        "--images",
        images,
        "--masks",
        masks,
        "--out",
        out,
        "--size",
        size,
    ]
}

/// `--arch efficientnet-lite0` refuses a size that is not a multiple of 32, a block past the
/// last and a missing or foreign features folder, each in one line and before any photo is
/// read (the photo folders do not exist).
#[test]
fn efficientnet_bad_size_bad_block_and_bad_features_are_refused_before_any_photo_is_read() {
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    let (m, nope, out) = (
        s(&models),
        s(&t.path().join("nope")),
        s(&t.path().join("out/model.onnx")),
    );
    // Without a backtrace (a test run may set RUST_BACKTRACE), the error is the whole stderr.
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_freespace"))
            .args(args)
            .env_remove("RUST_BACKTRACE")
            .env_remove("RUST_LIB_BACKTRACE")
            .output()
            .expect("run freespace")
    };
    let one_line = |o: &Output| {
        let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
        assert!(!o.status.success(), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
        e
    };
    let e = one_line(&run(&effnet_args(&m, &nope, &nope, &out, "300")));
    assert!(e.contains("multiple of 32") && e.contains("got 300"), "{e}");
    let mut a = effnet_args(&m, &nope, &nope, &out, "224");
    a.extend(["--train-from-block", "17"]);
    let e = one_line(&run(&a));
    assert!(e.contains("--train-from-block 17"), "{e}");
    let e = one_line(&run(&effnet_args(&m, &nope, &nope, &out, "224")));
    assert!(e.contains("features model") && e.contains("efficientnet_lite0"), "{e}");
    // A cnn_map features folder with another network.
    features_folder(
        &models.join("efficientnet_lite0"),
        SizePolicy::MultipleOf {
            multiple: 32,
            long_side: 640,
        },
    );
    let e = one_line(&run(&effnet_args(&m, &nope, &nope, &out, "224")));
    assert!(e.contains("feat_s32"), "{e}");
}

/// On the generated EfficientNet-Lite0 graph (the real architecture, random weights): a
/// one-epoch fine-tune at 64² on procedural scenes, resumed to two epochs, exports a
/// letterboxing segmenter folder that `--predict` runs; the same seed gives the same model.
#[test]
fn efficientnet_fine_tunes_resumes_exports_and_predicts() {
    if !freespace_labeller::runtime::available_or_skip(
        "efficientnet_fine_tunes_resumes_exports_and_predicts",
    ) {
        return;
    }
    let t = tempfile::tempdir().expect("tmp");
    let models = t.path().join("models");
    fixtures::write_efficientnet_lite0_folder(&models.join("efficientnet_lite0"), 7)
        .expect("features folder");
    scenes(t.path(), 3);
    let (m, images, masks) = (
        s(&models),
        s(&t.path().join("images")),
        s(&t.path().join("masks")),
    );
    let out = s(&t.path().join("out/model.onnx"));
    let pred = s(&t.path().join("pred"));
    let common = [
        "--epochs",
        "2",
        "--batch",
        "2",
        "--views",
        "2",
        "--train-from-block",
        "11",
        "--head-dim",
        "32",
        "--lr",
        "0.01",
        "--threads",
        "1",
        "--seed",
        "4",
    ];
    let mut a = effnet_args(&m, &images, &masks, &out, "64");
    a.extend(common);
    a.extend(["--stop-after", "1"]);
    let o = freespace(&a);
    let e = text(&o);
    assert!(
        o.status.success() && e.contains("epoch   1:") && e.contains("blocks 11+"),
        "{e}"
    );
    let mut b = effnet_args(&m, &images, &masks, &out, "64");
    b.extend(common);
    b.extend(["--resume", "--predict", &images, "--predict-out", &pred]);
    let o = freespace(&b);
    let e = text(&o);
    assert!(
        o.status.success() && e.contains("epoch   2") && !e.contains("epoch   1:"),
        "{e}"
    );
    let man = Manifest::load(&t.path().join("out")).expect("manifest");
    assert_eq!(man.input.fit, Fit::Letterbox);
    assert_eq!(
        man.input.size,
        SizePolicy::Fixed {
            width: 64,
            height: 64
        }
    );
    for i in 0..3 {
        let p = image::open(t.path().join(format!("pred/s{i}.png")))
            .expect("prediction")
            .to_luma8();
        assert_eq!((p.width(), p.height()), (160, 120));
    }
    // Two epochs in one go with the same seed: the same weights, so the same exported model.
    let out2 = s(&t.path().join("out2/model.onnx"));
    let mut c = effnet_args(&m, &images, &masks, &out2, "64");
    c.extend(common);
    let o = freespace(&c);
    assert!(o.status.success(), "{}", text(&o));
    let read = |p: &str| std::fs::read(p).expect("model");
    assert!(read(&out) == read(&out2), "same seed, different models");
}
