use super::manifest::{presets, DepthSpec, FeaturesSpec, SegmenterSpec, SemanticPriorSpec};
use super::*;
use crate::runtime::available_or_skip;
use freespace_onnx::{data_type, fixtures, Dim, OnnxModel};

fn cfg() -> SessionConfig {
    SessionConfig::with_threads(1)
}

fn input(name: &str, range: ColorRange, size: SizePolicy, fit: Fit) -> InputSpec {
    InputSpec {
        name: name.into(),
        layout: Layout::Nchw,
        range,
        mean: None,
        std: None,
        size,
        fit,
        pad: None,
    }
}

fn multiple(m: u32, long: u32) -> SizePolicy {
    SizePolicy::MultipleOf {
        multiple: m,
        long_side: long,
    }
}

fn depth_manifest(kind: DepthKind) -> Manifest {
    Manifest {
        role: Role::Depth,
        file: "model.onnx".into(),
        name: None,
        description: String::new(),
        source: String::new(),
        input: input("image", ColorRange::Unit, multiple(4, 16), Fit::Stretch),
        depth: Some(DepthSpec {
            output: "depth".into(),
            kind,
        }),
        features: None,
        segmenter: None,
        semantic_prior: None,
    }
}

fn features_manifest(
    kind: FeatureKind,
    outputs: &[&str],
    patch: Option<u32>,
    has_cls: bool,
    size: SizePolicy,
) -> Manifest {
    Manifest {
        role: Role::Features,
        depth: None,
        features: Some(FeaturesSpec {
            outputs: outputs.iter().map(|s| s.to_string()).collect(),
            kind,
            patch,
            has_cls,
            register_tokens: 0,
        }),
        input: input("pixel_values", ColorRange::Unit, size, Fit::Stretch),
        ..depth_manifest(DepthKind::Depth)
    }
}

/// Writes `dir/<name>/{model.onnx,manifest.toml}` and returns the folder.
fn write(dir: &Path, name: &str, model: &OnnxModel, manifest: &Manifest) -> PathBuf {
    let d = dir.join(name);
    model.save(&d.join("model.onnx")).expect("save model");
    manifest.save(&d).expect("save manifest");
    d
}

fn solid(w: usize, h: usize, rgb: [u8; 3]) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            img.put(x, y, rgb);
        }
    }
    img
}

#[test]
fn presets_roundtrip_through_toml() {
    let mut all: Vec<Manifest> = presets::shared().into_iter().map(|(_, _, m)| m).collect();
    all.push(presets::vit_s14(
        "input_image",
        "/backbone/layernorm/Add_1_output_0",
    ));
    all.push(presets::deeplab_features("../deeplabv3_ade20k/model.onnx"));
    for m in all {
        let text = m.to_toml();
        let back = Manifest::parse(&text, Path::new("preset.toml")).expect(&text);
        assert_eq!(back, m);
    }
    let prior = presets::deeplab_prior();
    assert_eq!(
        prior
            .semantic_prior
            .as_ref()
            .map(|p| p.floor_classes.clone()),
        Some(vec![4, 7, 12, 14, 29, 53, 55])
    );
}

#[test]
fn manifest_errors_name_the_field() {
    let good = depth_manifest(DepthKind::Depth).to_toml();
    let p = Path::new("m/manifest.toml");
    let e = Manifest::parse(&good.replace("role = \"depth\"", "role = \"height\""), p)
        .expect_err("bad role");
    let msg = e.to_string();
    assert!(
        msg.contains("m/manifest.toml") && msg.contains("height") && msg.contains("semantic_prior"),
        "{msg}"
    );
    let e = Manifest::parse(&good.replace("kind = \"depth\"", "kind = \"depht\""), p)
        .expect_err("bad kind");
    assert!(e.to_string().contains("depht"), "{e}");
    let e = Manifest::parse(&format!("{good}\n[extra]\nx = 1\n"), p).expect_err("unknown section");
    assert!(e.to_string().contains("extra"), "{e}");
    let e = Manifest::parse(
        &good.replace("range = \"unit\"", "range = \"unit\"\ncolour = 3"),
        p,
    )
    .expect_err("unknown field");
    assert!(e.to_string().contains("colour"), "{e}");
    let e = Manifest::parse("role = \"depth\"\nfile = \"m.onnx\"\n[input]\nname = \"x\"\nrange = \"unit\"\nsize = { policy = \"fixed\", width = 4, height = 4 }\n", p)
        .expect_err("no [depth]");
    assert!(
        matches!(&e, ManifestError::Invalid { field, .. } if field == "depth"),
        "{e}"
    );
    let mut m = features_manifest(
        FeatureKind::VitTokens,
        &["t"],
        None,
        true,
        multiple(14, 224),
    );
    let e = Manifest::parse(&m.to_toml(), p).expect_err("no patch");
    assert!(
        matches!(&e, ManifestError::Invalid { field, .. } if field == "features.patch"),
        "{e}"
    );
    m.features = None;
    m.depth = Some(DepthSpec {
        output: "d".into(),
        kind: DepthKind::Depth,
    });
    let e = Manifest::parse(&m.to_toml(), p).expect_err("wrong section");
    assert!(
        e.to_string().contains("[features]") || e.to_string().contains("depth"),
        "{e}"
    );
    let mut m = depth_manifest(DepthKind::Depth);
    m.input.std = Some([0.2, 0.0, 0.2]);
    assert!(
        matches!(Manifest::parse(&m.to_toml(), p), Err(ManifestError::Invalid { field, .. }) if field == "input.std")
    );
    let e = Manifest::load(Path::new("/nonexistent/model")).expect_err("missing");
    assert!(e.to_string().contains("/nonexistent/model"), "{e}");
}

#[test]
fn missing_model_file_is_reported_before_loading_ort() {
    let tmp = tempfile::tempdir().expect("tmp");
    let d = tmp.path().join("m");
    depth_manifest(DepthKind::Depth).save(&d).expect("manifest");
    let e = DepthModel::open(&d, &cfg()).expect_err("no file");
    assert!(matches!(e, ModelError::ModelFileMissing { .. }), "{e}");
    assert!(e.to_string().contains("model.onnx"), "{e}");
}

#[test]
fn depth_fixture_predicts_and_inverts_disparity() {
    if !available_or_skip("depth_fixture_predicts_and_inverts_disparity") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let model = fixtures::depth("image", "depth", 2.0, 1.0);
    let d = write(
        tmp.path(),
        "depth",
        &model,
        &depth_manifest(DepthKind::Depth),
    );
    let mut m = DepthModel::open(&d, &cfg()).expect("open");
    let img = solid(30, 20, [255, 255, 255]);
    let depth = m.predict(&img).expect("predict");
    assert_eq!(
        (depth.width(), depth.height(), depth.scale()),
        (30, 20, DepthScale::Relative)
    );
    assert!(depth.as_slice().iter().all(|&v| (v - 3.0).abs() < 1e-4));
    assert!(m.handle().timing().inference_ms >= 0.0);

    let disp = write(
        tmp.path(),
        "disp",
        &model,
        &depth_manifest(DepthKind::Disparity),
    );
    let mut m = DepthModel::open(&disp, &cfg()).expect("open");
    let depth = m.predict(&img).expect("predict");
    assert!(depth
        .as_slice()
        .iter()
        .all(|&v| (v - 1.0 / 3.0).abs() < 1e-5));

    let metric = write(
        tmp.path(),
        "metric",
        &model,
        &depth_manifest(DepthKind::MetricDepth),
    );
    let mut m = DepthModel::open(&metric, &cfg()).expect("open");
    assert_eq!(
        m.predict(&img).expect("predict").scale(),
        DepthScale::Metric
    );

    // A left-dark / right-bright image: depth follows brightness after resizing back.
    let mut img = solid(32, 16, [0, 0, 0]);
    for y in 0..16 {
        for x in 16..32 {
            img.put(x, y, [255, 255, 255]);
        }
    }
    let mut m = DepthModel::open(&d, &cfg()).expect("open");
    let depth = m.predict(&img).expect("predict");
    assert!((depth.get(0, 8) - 1.0).abs() < 1e-4 && (depth.get(31, 8) - 3.0).abs() < 1e-4);
    // The wrong role is refused.
    let e = FeatureModel::open(&d, &cfg()).expect_err("role");
    assert!(matches!(e, ModelError::WrongRole { .. }), "{e}");
}

#[test]
fn vit_and_cnn_fixtures_give_grids() {
    if !available_or_skip("vit_and_cnn_fixtures_give_grids") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let vit = fixtures::vit("pixel_values", "tokens", 4, 6);
    let man = features_manifest(
        FeatureKind::VitTokens,
        &["tokens"],
        Some(4),
        true,
        multiple(4, 16),
    );
    let d = write(tmp.path(), "vit", &vit, &man);
    let mut m = FeatureModel::open(&d, &cfg()).expect("open");
    let img = solid(40, 30, [255, 0, 0]);
    let g = m.predict(&img).expect("predict");
    // 40x30 -> long side 16 -> 16x12 -> 4x3 patches
    assert_eq!((g[0].c, g[0].h, g[0].w), (6, 3, 4));
    // channel c = (c+1) * mean(image[c % 3]) with red = 1.0: channels 0 and 3 non-zero.
    let f = g[0].at(1, 1);
    assert!(
        (f[0] - 1.0).abs() < 1e-4 && f[1].abs() < 1e-4 && (f[3] - 4.0).abs() < 1e-4,
        "{f:?}"
    );
    m.handle().set_long_side(Some(32));
    let g = m.predict(&img).expect("predict");
    assert_eq!((g[0].h, g[0].w), (6, 8));

    // A patch size that disagrees with the model's tokens is a shape error.
    let bad = features_manifest(
        FeatureKind::VitTokens,
        &["tokens"],
        Some(2),
        true,
        multiple(4, 16),
    );
    let d = write(tmp.path(), "vit_bad", &vit, &bad);
    let e = FeatureModel::open(&d, &cfg())
        .expect("open")
        .predict(&img)
        .expect_err("shape");
    assert!(matches!(e, ModelError::WrongShape { .. }), "{e}");

    let cnn = fixtures::cnn("pixel_values", &["s4", "s8"], 4, 5);
    let man = features_manifest(
        FeatureKind::CnnMap,
        &["s4", "s8"],
        None,
        false,
        multiple(8, 32),
    );
    let d = write(tmp.path(), "cnn", &cnn, &man);
    let mut m = FeatureModel::open(&d, &cfg()).expect("open");
    let g = m.predict(&solid(64, 48, [0, 0, 255])).expect("predict");
    assert_eq!((g[0].c, g[0].h, g[0].w), (5, 6, 8));
    assert_eq!((g[1].c, g[1].h, g[1].w), (5, 3, 4));
    assert!((g[0].at(0, 0)[2] - 3.0).abs() < 1e-4);
}

fn seg_manifest(role: Role, output: &str, size: SizePolicy, fit: Fit) -> Manifest {
    let mut m = depth_manifest(DepthKind::Depth);
    m.role = role;
    m.depth = None;
    m.input = input("pixel_values", ColorRange::Unit, size, fit);
    match role {
        Role::Segmenter => m.segmenter = Some(SegmenterSpec::new(output, 1, 4)),
        _ => {
            m.semantic_prior = Some(SemanticPriorSpec {
                output: output.into(),
                floor_classes: vec![1, 2],
                activation: Activation::Softmax,
                num_classes: Some(3),
                grid: LogitGrid::HalfPixel,
            })
        }
    }
    m
}

#[test]
fn segmenter_and_prior_fixtures() {
    if !available_or_skip("segmenter_and_prior_fixtures") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    // class 0 = -8 m, class 1 = 8 m - 4: class 1 wins where the mean brightness m > 0.25.
    let seg = fixtures::segmenter(
        "pixel_values",
        "logits",
        4,
        &[-8.0, 8.0],
        &[0.0, -4.0],
        false,
    );
    let d = write(
        tmp.path(),
        "seg",
        &seg,
        &seg_manifest(Role::Segmenter, "logits", multiple(4, 32), Fit::Stretch),
    );
    let mut m = SegmenterModel::open(&d, &cfg()).expect("open");
    // Named by its folder (no manifest name), sized from the image, float.
    assert_eq!(m.describe(), "seg (long side 32, multiple of 4, float)");
    assert_eq!((m.name(), m.input_size(), m.is_int8()), ("seg", None, false));
    let mut img = solid(32, 32, [0, 0, 0]);
    for y in 16..32 {
        for x in 0..32 {
            img.put(x, y, [255, 255, 255]);
        }
    }
    let s = m.predict(&img).expect("predict");
    assert_eq!((s.width, s.height, s.num_classes), (32, 32, 2));
    assert!(!s.argmax.get(5, 2) && s.argmax.get(5, 30));
    assert!(s.probability[2 * 32 + 5] < 0.05 && s.probability[30 * 32 + 5] > 0.99);
    // A fixed input with a manifest name; int8 when its own manifest carries the quantiser's
    // mark, or when it reads the file of a folder whose manifest does (a derived segmenter).
    let mut fixed = seg_manifest(
        Role::Segmenter,
        "logits",
        SizePolicy::Fixed { width: 32, height: 24 },
        Fit::Letterbox,
    );
    fixed.name = Some("seg_fixed".into());
    let d = write(tmp.path(), "seg_fixed", &seg, &fixed);
    let f = SegmenterModel::open(&d, &cfg()).expect("open fixed");
    assert_eq!(f.describe(), "seg_fixed (32x24, float)");
    assert_eq!(f.input_size(), Some((32, 24)));
    let mut q = fixed.clone();
    q.name = Some("seg_q".into());
    q.description = format!("a segmenter{} QDQ …]", manifest::INT8_MARK);
    let dq = write(tmp.path(), "seg_q", &seg, &q);
    assert_eq!(SegmenterModel::open(&dq, &cfg()).expect("open q").describe(), "seg_q (32x24, int8)");
    let mut derived = fixed.clone();
    derived.name = Some("seg_q_walkable".into());
    derived.file = "../seg_q/model.onnx".into();
    let dd = tmp.path().join("seg_q_walkable");
    derived.save(&dd).expect("save derived");
    let dm = SegmenterModel::open(&dd, &cfg()).expect("open derived");
    assert!(dm.is_int8(), "{}", dm.describe());

    // Prior with three classes, full-resolution logits (Resize inside), letterboxed fixed input.
    let prior = fixtures::segmenter(
        "pixel_values",
        "logits",
        4,
        &[-8.0, 4.0, 4.0],
        &[0.0, -2.0, -2.0],
        true,
    );
    let man = seg_manifest(
        Role::SemanticPrior,
        "logits",
        SizePolicy::Fixed {
            width: 32,
            height: 32,
        },
        Fit::Letterbox,
    );
    let d = write(tmp.path(), "prior", &prior, &man);
    let mut m = SemanticPriorModel::open(&d, &cfg()).expect("open");
    let mut img = solid(32, 16, [0, 0, 0]);
    for y in 8..16 {
        for x in 0..32 {
            img.put(x, y, [255, 255, 255]);
        }
    }
    let s = m.predict(&img).expect("predict");
    assert_eq!((s.width, s.height), (32, 16));
    assert!(!s.argmax.get(3, 2) && s.argmax.get(3, 14));
    let only = m.predict_classes(&img, &[2]).expect("one class");
    assert!(only.probability[14 * 32 + 3] < s.probability[14 * 32 + 3]);
    assert!(m.predict_classes(&img, &[3]).is_err());
}

#[test]
fn io_errors_list_what_the_model_has() {
    if !available_or_skip("io_errors_list_what_the_model_has") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let model = fixtures::depth("image", "depth", 1.0, 0.0);

    let mut man = depth_manifest(DepthKind::Depth);
    man.input.name = "pixel_values".into();
    let d = write(tmp.path(), "bad_in", &model, &man);
    let e = DepthModel::open(&d, &cfg()).expect_err("input");
    assert!(matches!(e, ModelError::UnknownInput { .. }), "{e}");
    assert!(e.to_string().contains("image"), "{e}");

    let mut man = depth_manifest(DepthKind::Depth);
    man.depth = Some(DepthSpec {
        output: "predicted_depth".into(),
        kind: DepthKind::Depth,
    });
    let d = write(tmp.path(), "bad_out", &model, &man);
    let e = DepthModel::open(&d, &cfg()).expect_err("output");
    assert!(matches!(e, ModelError::UnknownOutput { .. }), "{e}");
    assert!(
        e.to_string().contains("depth Tensor<f32>(1, 1, H, W)"),
        "{e}"
    );

    let nchw = [
        Dim::Fixed(1),
        Dim::Fixed(3),
        Dim::param("H"),
        Dim::param("W"),
    ];
    let out4 = [
        Dim::Fixed(1),
        Dim::Fixed(1),
        Dim::param("H"),
        Dim::param("W"),
    ];
    let int_in = fixtures::typed(
        "image",
        data_type::INT64,
        &nchw,
        "depth",
        data_type::FLOAT,
        &out4,
        true,
    );
    let d = write(
        tmp.path(),
        "int_in",
        &int_in,
        &depth_manifest(DepthKind::Depth),
    );
    let e = DepthModel::open(&d, &cfg()).expect_err("dtype");
    assert!(
        matches!(e, ModelError::WrongDtype { .. }) && e.to_string().contains("input 'image'"),
        "{e}"
    );

    let dbl_out = fixtures::typed(
        "image",
        data_type::FLOAT,
        &nchw,
        "depth",
        data_type::DOUBLE,
        &out4,
        true,
    );
    let d = write(
        tmp.path(),
        "dbl_out",
        &dbl_out,
        &depth_manifest(DepthKind::Depth),
    );
    let e = DepthModel::open(&d, &cfg()).expect_err("dtype");
    assert!(
        matches!(e, ModelError::WrongDtype { .. }) && e.to_string().contains("output 'depth'"),
        "{e}"
    );

    // A rank-2 output ([H,W]): refused at open.
    let mut b = freespace_onnx::builder::GraphBuilder::new("rank2", 13);
    b.input("image", data_type::FLOAT, &nchw);
    use freespace_onnx::builder::Attr;
    b.node(
        "ReduceMean",
        &["image"],
        &["depth"],
        vec![("axes", Attr::Ints(vec![0, 1])), ("keepdims", Attr::Int(0))],
    );
    b.output(
        "depth",
        data_type::FLOAT,
        &[Dim::param("H"), Dim::param("W")],
    );
    let d = write(
        tmp.path(),
        "rank2",
        &b.build(),
        &depth_manifest(DepthKind::Depth),
    );
    let e = DepthModel::open(&d, &cfg()).expect_err("rank");
    assert!(matches!(e, ModelError::WrongShape { .. }), "{e}");
    // [1,H,W] depth (as Depth Anything exports it) is accepted.
    let flat = [Dim::Fixed(1), Dim::param("H"), Dim::param("W")];
    let rank3 = fixtures::typed(
        "image",
        data_type::FLOAT,
        &nchw,
        "depth",
        data_type::FLOAT,
        &flat,
        false,
    );
    let d = write(
        tmp.path(),
        "rank3",
        &rank3,
        &depth_manifest(DepthKind::Depth),
    );
    let dm = DepthModel::open(&d, &cfg())
        .expect("rank 3")
        .predict(&solid(8, 8, [255; 3]))
        .expect("predict");
    assert!((dm.get(3, 3) - 1.0).abs() < 1e-5);

    // Two-channel input and fixed H/W against a multiple_of policy.
    let two = [
        Dim::Fixed(1),
        Dim::Fixed(2),
        Dim::param("H"),
        Dim::param("W"),
    ];
    let m2 = fixtures::typed(
        "image",
        data_type::FLOAT,
        &two,
        "depth",
        data_type::FLOAT,
        &out4,
        true,
    );
    let d = write(tmp.path(), "two", &m2, &depth_manifest(DepthKind::Depth));
    assert!(matches!(
        DepthModel::open(&d, &cfg()),
        Err(ModelError::WrongShape { .. })
    ));
    let fixed = [Dim::Fixed(1), Dim::Fixed(3), Dim::Fixed(8), Dim::Fixed(8)];
    let m3 = fixtures::typed(
        "image",
        data_type::FLOAT,
        &fixed,
        "depth",
        data_type::FLOAT,
        &out4,
        true,
    );
    let d = write(tmp.path(), "fixed", &m3, &depth_manifest(DepthKind::Depth));
    let e = DepthModel::open(&d, &cfg()).expect_err("fixed");
    assert!(e.to_string().contains("policy"), "{e}");

    // A garbage ONNX file is a runtime error naming the file.
    let d = tmp.path().join("garbage");
    std::fs::create_dir_all(&d).expect("mkdir");
    std::fs::write(d.join("model.onnx"), b"not a model").expect("write");
    depth_manifest(DepthKind::Depth).save(&d).expect("manifest");
    let e = DepthModel::open(&d, &cfg()).expect_err("garbage");
    assert!(
        matches!(e, ModelError::Runtime(_)) && e.to_string().contains("garbage"),
        "{e}"
    );

    // An empty image.
    let d = write(tmp.path(), "ok", &model, &depth_manifest(DepthKind::Depth));
    let e = DepthModel::open(&d, &cfg())
        .expect("open")
        .predict(&RgbImage::new(0, 0))
        .expect_err("empty");
    assert!(matches!(e, ModelError::Image(_)), "{e}");
}

#[test]
fn discover_and_any_model() {
    if !available_or_skip("discover_and_any_model") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    write(
        tmp.path(),
        "b_depth",
        &fixtures::depth("image", "depth", 1.0, 0.0),
        &depth_manifest(DepthKind::Depth),
    );
    let vit = fixtures::vit("pixel_values", "tokens", 4, 3);
    write(
        tmp.path(),
        "a_vit",
        &vit,
        &features_manifest(
            FeatureKind::VitTokens,
            &["tokens"],
            Some(4),
            true,
            multiple(4, 16),
        ),
    );
    std::fs::create_dir_all(tmp.path().join("not_a_model")).expect("mkdir");
    let dirs = discover(tmp.path());
    assert_eq!(dirs.len(), 2);
    assert!(dirs[0].ends_with("a_vit"));
    for d in dirs {
        let mut m = AnyModel::open(&d, &cfg()).expect("open");
        let s = m.predict_summary(&solid(20, 10, [9, 9, 9])).expect("run");
        assert!(!s.is_empty());
    }
}

/// `../shared/models` beside the repository.
fn shared_models() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/models");
    p.join("pydnet_pp_indoor.onnx").is_file().then_some(p)
}

#[test]
fn shared_models_run_with_presets() {
    let Some(dir) = shared_models() else {
        eprintln!("SKIP shared_models_run_with_presets: ../shared/models is absent");
        return;
    };
    if !available_or_skip("shared_models_run_with_presets") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let img = {
        let mut img = RgbImage::new(640, 480);
        for y in 0..480 {
            for x in 0..640 {
                img.put(x, y, [(x / 3) as u8, (y / 2) as u8, 128]);
            }
        }
        img
    };
    for (file, folder, manifest) in presets::shared() {
        let mut man = manifest.clone();
        man.file = dir.join(file);
        man.save(&tmp.path().join(folder)).expect("manifest");
        let mut m = AnyModel::open(&tmp.path().join(folder), &SessionConfig::with_threads(2))
            .expect(folder);
        let s = m.predict_summary(&img).expect(folder);
        eprintln!("{folder}: {s} ({:?})", m.handle().timing());
    }
    let mut man = presets::deeplab_features("x");
    man.file = dir.join("deeplabv3_mnv2_ade20k.onnx");
    man.save(&tmp.path().join("dlf")).expect("manifest");
    let mut f = FeatureModel::open(&tmp.path().join("dlf"), &SessionConfig::with_threads(2))
        .expect("deeplab features");
    let g = f.predict(&img).expect("predict");
    // 640x480 letterboxed into 513x513: content 513x385 -> 129 x ceil(385*129/513) = 97 rows.
    assert_eq!((g[0].c, g[0].h, g[0].w), (256, 97, 129));
}

fn load_png(path: &Path) -> Option<RgbImage> {
    let img = image::open(path).ok()?.to_rgb8();
    RgbImage::from_raw(img.width() as usize, img.height() as usize, img.into_raw()).ok()
}

/// ADE20K floor class alone on the first hospital photos: MODELS.md reports 0.791 mean IoU over
/// all 65 with the original TFLite; this checks the preprocessing (letterbox, [-1,1]) and the
/// crop back to the image on a handful.
#[test]
fn shared_deeplab_floor_on_hospital_photos() {
    let (Some(models), data) = (
        shared_models(),
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/hospital"),
    ) else {
        eprintln!("SKIP shared_deeplab_floor_on_hospital_photos: ../shared/models is absent");
        return;
    };
    if !data.join("images").is_dir() {
        eprintln!(
            "SKIP shared_deeplab_floor_on_hospital_photos: ../shared/data/hospital is absent"
        );
        return;
    }
    if !available_or_skip("shared_deeplab_floor_on_hospital_photos") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let mut man = presets::deeplab_prior();
    man.file = models.join("deeplabv3_mnv2_ade20k.onnx");
    man.save(tmp.path()).expect("manifest");
    let mut m =
        SemanticPriorModel::open(tmp.path(), &SessionConfig::with_threads(2)).expect("open");
    let mut stems: Vec<PathBuf> = std::fs::read_dir(data.join("images"))
        .expect("dir")
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    stems.sort();
    let mut ious = Vec::new();
    for p in stems.iter().take(5) {
        let Some(img) = load_png(p) else { continue };
        let Some(gt) = p
            .file_name()
            .and_then(|n| load_png(&data.join("masks").join(n)))
        else {
            continue;
        };
        let s = m.predict_classes(&img, &[4]).expect("predict");
        let (mut inter, mut uni) = (0usize, 0usize);
        for (i, px) in gt.as_raw().chunks_exact(3).enumerate() {
            let g = px[0] > 127;
            let q = s.argmax.as_slice()[i];
            inter += (g && q) as usize;
            uni += (g || q) as usize;
        }
        let iou = if uni == 0 {
            1.0
        } else {
            inter as f64 / uni as f64
        };
        eprintln!(
            "{}: {}x{} floor IoU {iou:.3} ({:?})",
            p.display(),
            img.width(),
            img.height(),
            m.handle().timing()
        );
        ious.push(iou);
    }
    let mean = ious.iter().sum::<f64>() / ious.len().max(1) as f64;
    eprintln!(
        "mean floor IoU over {} hospital photos: {mean:.3}",
        ious.len()
    );
    assert!(ious.len() >= 4 && mean > 0.6, "mean IoU {mean:.3}");
}

#[test]
fn soft_max_exponential_matches_std_exp() {
    let mut worst = 0f64;
    for i in 0..=870_000 {
        let x = -(i as f32) * 1e-4;
        let (fast, exact) = (exp_nonpositive(x) as f64, (x as f64).exp());
        worst = worst.max((fast - exact).abs() / exact);
    }
    assert!(worst < 5e-7, "worst relative error {worst:e}");
    eprintln!("exp_nonpositive: worst relative error {worst:e}");
    // Far below the range it gives a tiny positive finite value.
    for x in [-1000.0, f32::NEG_INFINITY] {
        let v = exp_nonpositive(x);
        assert!(v.is_finite() && (0.0..1e-37).contains(&v), "{x} -> {v}");
    }
}
