//! Tests of the int8 quantiser on a generated model (Conv, Relu, Clip, Add, LeakyRelu, Concat,
//! AveragePool) and of its errors.

use super::quantize::{
    activation_params, quantize, quantize_folder, quantize_weights, QuantizeError, QuantizeOptions,
};
use super::*;
use crate::builder::{Attr, GraphBuilder};
use crate::{data_type::FLOAT, tensor_f32s, tensor_small_ints, Dim, OnnxModel};
use freespace_labeller::models::*;
use freespace_labeller::runtime::SessionConfig;
use freespace_labeller::runtime::{available_or_skip, session_from_bytes};

/// A seeded value in `[-1, 1)` (xorshift), so weights and inputs are reproducible.
fn noise(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn nchw(c: i64) -> Vec<Dim> {
    vec![
        Dim::Fixed(1),
        Dim::Fixed(c),
        Dim::param("H"),
        Dim::param("W"),
    ]
}

/// `image [1,3,H,W]` → Conv 3×3 (8) → Relu → Conv 1×1 (8) → Clip(0, 6) → Add(Relu branch) →
/// LeakyRelu → Concat(Relu branch) → AveragePool 2×2 → Conv 1×1 (2) → `out`.
fn small_cnn(opset: i64) -> OnnxModel {
    let mut g = GraphBuilder::new("small_cnn", opset);
    g.input("image", FLOAT, &nchw(3));
    let w1 = g.init_f32("w1", &[8, 3, 3, 3], &noise(1, 8 * 27));
    let b1 = g.init_f32("b1", &[8], &noise(2, 8));
    let c1 = g.op(
        "Conv",
        &["image", &w1, &b1],
        vec![
            ("kernel_shape", Attr::Ints(vec![3, 3])),
            ("pads", Attr::Ints(vec![1, 1, 1, 1])),
        ],
    );
    let r1 = g.op("Relu", &[&c1], vec![]);
    let w2 = g.init_f32("w2", &[8, 8, 1, 1], &noise(3, 64));
    let c2 = g.op(
        "Conv",
        &[&r1, &w2],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
    );
    let lo = g.init_f32("lo", &[], &[0.0]);
    let hi = g.init_f32("hi", &[], &[6.0]);
    let k2 = g.op("Clip", &[&c2, &lo, &hi], vec![]);
    let a = g.op("Add", &[&k2, &r1], vec![]);
    let l = g.op("LeakyRelu", &[&a], vec![("alpha", Attr::Float(0.2))]);
    let cat = g.op("Concat", &[&l, &r1], vec![("axis", Attr::Int(1))]);
    let p = g.op(
        "AveragePool",
        &[&cat],
        vec![
            ("kernel_shape", Attr::Ints(vec![2, 2])),
            ("strides", Attr::Ints(vec![2, 2])),
        ],
    );
    let w3 = g.init_f32("w3", &[2, 16, 1, 1], &noise(4, 32));
    let b3 = g.init_f32("b3", &[2], &[0.1, -0.2]);
    g.node(
        "Conv",
        &[&p, &w3, &b3],
        &["out"],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
    );
    g.output("out", FLOAT, &nchw(2));
    g.build()
}

/// Calibration / test inputs: `n` seeded images in `[0, 1]`, 16×12.
fn images(n: usize, seed: u64) -> Vec<([usize; 4], Vec<f32>)> {
    (0..n)
        .map(|i| {
            (
                [1, 3, 12, 16],
                noise(seed + i as u64, 3 * 12 * 16)
                    .into_iter()
                    .map(|v| 0.5 + 0.5 * v)
                    .collect(),
            )
        })
        .collect()
}

fn run(model: &OnnxModel, data: &([usize; 4], Vec<f32>)) -> Vec<f32> {
    let mut s =
        session_from_bytes(&model.to_bytes(), &SessionConfig::with_threads(1)).expect("session");
    let t = ort::value::Tensor::from_array((data.0, data.1.clone().into_boxed_slice()))
        .expect("tensor");
    let outs = s.run(ort::inputs!["image" => t]).expect("run");
    outs["out"]
        .try_extract_tensor::<f32>()
        .expect("f32")
        .1
        .to_vec()
}

fn count(m: &OnnxModel, op: &str) -> usize {
    m.graph().node.iter().filter(|n| n.op_type == op).count()
}

#[test]
fn activation_ranges_include_zero_and_map_to_uint8() {
    let (s, z) = activation_params(-1.0, 3.0);
    assert!((s - 4.0 / 255.0).abs() < 1e-7);
    assert_eq!(z, 64);
    // All-positive range: widened down to 0, zero point 0.
    let (s, z) = activation_params(2.0, 5.1);
    assert!((s - 5.1 / 255.0).abs() < 1e-7 && z == 0);
    // All-negative: zero point 255.
    assert_eq!(activation_params(-2.0, -1.0).1, 255);
    // Degenerate and non-finite ranges give a usable scale.
    assert_eq!(activation_params(0.0, 0.0), (1.0, 0));
    assert_eq!(
        activation_params(f32::INFINITY, f32::NEG_INFINITY),
        (1.0, 0)
    );
}

#[test]
fn weights_are_symmetric_per_output_channel() {
    let w = [0.5, -1.0, 0.25, 0.0, 0.0, 0.0, 2.0, 1.0, -0.5];
    let (q, s) = quantize_weights(&w, 3);
    assert_eq!(s.len(), 3);
    assert!((s[0] - 1.0 / 127.0).abs() < 1e-9 && s[1] == 1.0 && (s[2] - 2.0 / 127.0).abs() < 1e-9);
    assert_eq!(&q[..3], &[64, -127, 32]);
    assert_eq!(&q[3..6], &[0, 0, 0]);
    assert_eq!(&q[6..], &[127, 64, -32]);
}

#[test]
fn quantised_model_matches_float_within_a_few_steps() {
    if !available_or_skip("quantised_model_matches_float_within_a_few_steps") {
        return;
    }
    let float = small_cnn(13);
    let mut q = float.clone();
    let cal = images(8, 100);
    let stats = quantize(&mut q, "image", &mut cal.clone().into_iter()).expect("quantize");
    assert_eq!(stats.convs, 3);
    assert_eq!(stats.other_ops, 4, "Add, LeakyRelu, Concat, AveragePool");
    assert_eq!(
        stats.folded_activations, 2,
        "the Relu and the Clip after the convolutions"
    );
    assert_eq!(stats.images, 8);
    assert_eq!((count(&q, "Relu"), count(&q, "Clip")), (0, 0));
    assert_eq!(count(&q, "QuantizeLinear"), stats.activations);
    // One DequantizeLinear per activation, per weight and per bias (b1, b3).
    assert_eq!(count(&q, "DequantizeLinear"), stats.activations + 3 + 2);
    // The input's range is the data's ([0, 1]), not whatever a run returns for an input.
    let scale = q
        .initializer("image__scale")
        .and_then(tensor_f32s)
        .expect("image scale");
    let (lo, hi) = cal
        .iter()
        .flat_map(|c| c.1.iter())
        .fold((1f32, 0f32), |(l, h), &v| (l.min(v), h.max(v)));
    assert!(
        (scale[0] - (hi - lo.min(0.0)) / 255.0).abs() < 1e-6,
        "{scale:?}"
    );
    assert_eq!(
        q.initializer("image__zp").and_then(tensor_small_ints),
        Some(vec![0])
    );
    // On images not used for calibration the outputs stay within a few quantisation steps,
    // on every CPU: with VNNI the u8×s8 kernels are exact; without it (AVX2) every freespace
    // session runs 8-bit weights on u8×u8 kernels (`runtime::int8_saturates`; without that
    // option the AVX2 u8×s8 kernel saturated its int16 pair sums here: max error 0.35 for a
    // range of 2.5).
    for test in images(3, 900) {
        let (a, b) = (run(&float, &test), run(&q, &test));
        assert_eq!(a.len(), b.len());
        let range = a.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = a
            .iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(range > 0.1, "degenerate fixture: range {range}");
        assert!(
            err < 0.05 * range,
            "max error {err} for output range {range}"
        );
    }
    // Deterministic: the same calibration gives the same bytes.
    let mut again = float.clone();
    quantize(&mut again, "image", &mut cal.into_iter()).expect("again");
    assert_eq!(q.to_bytes(), again.to_bytes());
}

#[test]
fn quantiser_errors_name_the_problem() {
    if !available_or_skip("quantiser_errors_name_the_problem") {
        return;
    }
    let mut old = small_cnn(12);
    let e = quantize(&mut old, "image", &mut images(1, 0).into_iter()).expect_err("opset 12");
    assert!(matches!(e, QuantizeError::Opset(12)), "{e}");
    assert!(e.to_string().contains("opset 13"), "{e}");
    let mut no_conv = crate::fixtures::depth("image", "out", 1.0, 0.0);
    let e = quantize(&mut no_conv, "image", &mut images(1, 0).into_iter()).expect_err("no conv");
    assert!(matches!(e, QuantizeError::NothingToQuantize), "{e}");
    let mut twice = small_cnn(13);
    quantize(&mut twice, "image", &mut images(2, 0).into_iter()).expect("once");
    let e = quantize(&mut twice, "image", &mut images(2, 0).into_iter()).expect_err("twice");
    assert!(
        matches!(e, QuantizeError::AlreadyQuantized(n) if n > 0),
        "{e}"
    );
    let mut m = small_cnn(13);
    let e = quantize(&mut m, "image", &mut std::iter::empty()).expect_err("no images");
    assert!(matches!(e, QuantizeError::NoCalibration), "{e}");
    let mut m = small_cnn(13);
    let e = quantize(
        &mut m,
        "image",
        &mut vec![([1, 4, 12, 16], vec![0.0; 4 * 12 * 16])].into_iter(),
    )
    .expect_err("bad shape");
    assert!(matches!(e, QuantizeError::Run { index: 0, .. }), "{e}");
}

#[test]
fn quantize_folder_writes_a_loadable_model_and_manifest() {
    if !available_or_skip("quantize_folder_writes_a_loadable_model_and_manifest") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let src = tmp.path().join("tiny");
    std::fs::create_dir_all(&src).expect("mkdir");
    small_cnn(13).save(&src.join("model.onnx")).expect("save");
    let mut man = manifest::presets::pydnet();
    man.depth = man.depth.map(|mut d| {
        d.output = "out".into();
        d
    });
    man.input.name = "image".into();
    man.save(&src).expect("manifest");
    let scenes = quantize::procedural_scenes(2);
    assert_eq!(scenes.len(), 2);
    let dst = tmp.path().join("tiny_int8");
    let st = quantize_folder(&src, &dst, "tiny_int8", &scenes, "procedural indoor scenes")
        .expect("quantize");
    assert_eq!(st.images, 2);
    let m = Manifest::load(&dst.join(MANIFEST_FILE)).expect("manifest");
    assert_eq!(m.name.as_deref(), Some("tiny_int8"));
    assert!(
        m.description.contains("int8") && m.description.contains("2 procedural indoor scenes"),
        "{}",
        m.description
    );
    let q = OnnxModel::load(&dst.join("model.onnx")).expect("load");
    assert!(count(&q, "QuantizeLinear") > 0);
    // The basic-optimisation scratch file is gone.
    assert!(!dst.join(".basic-optimized.onnx").exists());
    // A missing source manifest is a manifest error.
    let e =
        quantize_folder(&tmp.path().join("nope"), &dst, "x", &scenes, "x").expect_err("missing");
    assert!(e.to_string().contains("nope"), "{e}");
}

#[test]
fn avx2_weights_fit_seven_bits() {
    let w = [0.6, -1.0, 0.25, 2.0, 0.8, -0.5];
    let (q, s) = quantize::quantize_weights_max(&w, 2, 63);
    assert!((s[0] - 1.0 / 63.0).abs() < 1e-9 && (s[1] - 2.0 / 63.0).abs() < 1e-9);
    assert_eq!(q, [38, -63, 16, 63, 25, -16]);
    // No weight code of the AVX2 options leaves -63..=63, so two u8·s8 products stay within a
    // 16-bit sum: 2 · 255 · 63 = 32 130 ≤ 32 767.
    let (q, _) =
        quantize::quantize_weights_max(&noise(7, 4 * 999), 4, QuantizeOptions::AVX2.weight_max);
    assert!(q.iter().all(|v| (-63..=63).contains(v)));
    assert!(q.iter().any(|v| v.abs() == 63));
    assert!(2 * 255 * i32::from(QuantizeOptions::AVX2.weight_max) <= i32::from(i16::MAX));
}

/// `image [1,3,H,W]` (bright: uint8 codes near 255) → Conv 3×3 (16, positive weights) → Relu →
/// Conv 3×3 (8, positive weights) → `mid`, Relu → Conv 1×1 (2) → `out`: every product of the
/// two 3×3 convolutions is large and of one sign, so a u8×s8 kernel that adds two products in
/// a saturating 16-bit sum gets them wrong with 8-bit weights (2·255·127 > 32 767).
fn saturating_cnn() -> OnnxModel {
    let mut g = GraphBuilder::new("saturating_cnn", 13);
    g.input("image", FLOAT, &nchw(3));
    let pos = |seed, n| -> Vec<f32> { noise(seed, n).iter().map(|v| 0.75 + 0.25 * v).collect() };
    let w1 = g.init_f32("w1", &[16, 3, 3, 3], &pos(11, 16 * 27));
    let c1 = g.op(
        "Conv",
        &["image", &w1],
        vec![
            ("kernel_shape", Attr::Ints(vec![3, 3])),
            ("pads", Attr::Ints(vec![1, 1, 1, 1])),
        ],
    );
    let r1 = g.op("Relu", &[&c1], vec![]);
    let w2 = g.init_f32("w2", &[8, 16, 3, 3], &pos(12, 8 * 144));
    let b2 = g.init_f32("b2", &[8], &noise(13, 8));
    g.node(
        "Conv",
        &[&r1, &w2, &b2],
        &["mid"],
        vec![
            ("kernel_shape", Attr::Ints(vec![3, 3])),
            ("pads", Attr::Ints(vec![1, 1, 1, 1])),
        ],
    );
    let r2 = g.op("Relu", &["mid"], vec![]);
    let w3 = g.init_f32("w3", &[2, 8, 1, 1], &noise(14, 16));
    g.node(
        "Conv",
        &[&r2, &w3],
        &["out"],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
    );
    g.output("mid", FLOAT, &nchw(8));
    g.output("out", FLOAT, &nchw(2));
    g.build()
}

/// Bright seeded images (values in `[0.8, 1]`), 16×12.
fn bright(n: usize, seed: u64) -> Vec<([usize; 4], Vec<f32>)> {
    images(n, seed)
        .into_iter()
        .map(|(s, v)| (s, v.into_iter().map(|x| 0.8 + 0.2 * x).collect()))
        .collect()
}

/// Outputs `mid` and `out` of `model` on `data`, with a session that sets ONNX Runtime's
/// u8×u8 precision option (`precise`) or not, whatever the CPU.
fn run_layers(model: &OnnxModel, data: &([usize; 4], Vec<f32>), precise: bool) -> [Vec<f32>; 2] {
    let env = freespace_labeller::runtime::environment().expect("runtime");
    let b = ort::session::Session::builder(env)
        .expect("builder")
        .with_intra_threads(1)
        .expect("threads");
    let mut b = if precise {
        b.with_config_entry(freespace_labeller::runtime::PRECISE_INT8_KEY, "1")
            .expect("option")
    } else {
        b
    };
    let mut s = b.commit_from_memory(&model.to_bytes()).expect("session");
    let t = ort::value::Tensor::from_array((data.0, data.1.clone().into_boxed_slice()))
        .expect("tensor");
    let outs = s.run(ort::inputs!["image" => t]).expect("run");
    ["mid", "out"].map(|name| {
        outs[name]
            .try_extract_tensor::<f32>()
            .expect("f32")
            .1
            .to_vec()
    })
}

/// Largest absolute difference, and the largest magnitude of `a`.
fn max_err(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    (err, a.iter().fold(0f32, |m, v| m.max(v.abs())))
}

/// Per layer (the 3×3 convolution `mid`, then `out`), the AVX2 twin (7-bit weights) stays within
/// a few quantisation steps of the float model on every CPU and without any session option; the
/// 8-bit twin does too where the kernels are exact (VNNI, or x86 without VNNI with the u8×u8
/// option every freespace session sets there). Where the u8×s8 kernels saturate, the 8-bit
/// twin without that option is far off — what the AVX2 twin and the option are for.
#[test]
fn avx2_twin_matches_float_layer_by_layer_without_saturating() {
    if !available_or_skip("avx2_twin_matches_float_layer_by_layer_without_saturating") {
        return;
    }
    let float = saturating_cnn();
    let cal = bright(8, 300);
    let mut avx2 = float.clone();
    let st = quantize::quantize_with(
        &mut avx2,
        "image",
        &mut cal.clone().into_iter(),
        &QuantizeOptions::AVX2,
    )
    .expect("avx2");
    assert_eq!(st.convs, 3);
    let mut vnni = float.clone();
    quantize(&mut vnni, "image", &mut cal.into_iter()).expect("vnni");
    // The 7-bit twin's weight codes stay in -63..=63.
    for t in &avx2.graph().initializer {
        if t.name.ends_with("__w_q") {
            assert!(
                t.raw_data.iter().all(|&b| (-63..=63).contains(&(b as i8))),
                "{}",
                t.name
            );
        }
    }
    let saturating = freespace_labeller::runtime::int8_saturates();
    let mut worst_unprotected = 0f32;
    for test in bright(3, 900) {
        let f = run_layers(&float, &test, false);
        for (layer, a) in ["mid", "out"].iter().zip(&f) {
            assert!(
                a.iter().fold(0f32, |m, v| m.max(v.abs())) > 1.0,
                "degenerate {layer}"
            );
        }
        for (what, model, precise) in [
            ("7-bit", &avx2, false),
            ("7-bit, u8×u8 option", &avx2, true),
            ("8-bit, u8×u8 option", &vnni, true),
        ] {
            let q = run_layers(model, &test, precise);
            for ((layer, a), b) in ["mid", "out"].iter().zip(&f).zip(&q) {
                let (err, range) = max_err(a, b);
                assert!(
                    err < 0.03 * range,
                    "{what} {layer}: max error {err} for range {range}"
                );
            }
        }
        let q = run_layers(&vnni, &test, false);
        let (err, range) = max_err(&f[0], &q[0]);
        if !saturating {
            assert!(
                err < 0.03 * range,
                "8-bit mid on a VNNI CPU: max error {err} for range {range}"
            );
        }
        worst_unprotected = worst_unprotected.max(err / range);
    }
    eprintln!("8-bit twin without the u8×u8 option: worst relative error of mid {worst_unprotected:.3} (CPU {} saturate)", if saturating { "can" } else { "cannot" });
    if saturating {
        assert!(
            worst_unprotected > 0.1,
            "the fixture no longer shows the saturation ({worst_unprotected})"
        );
    }
}

#[test]
fn float_first_and_last_keep_those_convolutions_float() {
    if !available_or_skip("float_first_and_last_keep_those_convolutions_float") {
        return;
    }
    let mut q = small_cnn(13);
    let opts = QuantizeOptions {
        float_first: 1,
        float_last: 1,
        ..QuantizeOptions::AVX2
    };
    let st = quantize::quantize_with(&mut q, "image", &mut images(4, 100).into_iter(), &opts)
        .expect("quantize");
    assert_eq!(st.convs, 1, "only the middle convolution");
    assert_eq!(
        st.folded_activations, 1,
        "the Clip after it; the first conv's Relu stays"
    );
    assert_eq!(count(&q, "Relu"), 1);
    // The first and last convolutions still read their float weights.
    assert!(q.initializer("w1").is_some() && q.initializer("w3").is_some());
    assert!(q.initializer("w2").is_none());
    // The graph input feeds only the float first convolution: no Q/DQ pair on it.
    assert!(q.initializer("image__scale").is_none());
    let test = &images(1, 900)[0];
    let (a, b) = (run(&small_cnn(13), test), run(&q, test));
    let (err, range) = max_err(&a, &b);
    assert!(err < 0.05 * range, "max error {err} for range {range}");
}

#[test]
fn segmenter_twins_are_written_for_students_kept_fresh_and_loaded_where_int8_pays() {
    if !available_or_skip("segmenter_twins_are_written_for_students_kept_fresh_and_loaded_where_int8_pays") {
        return;
    }
    use freespace_labeller::policy::{find_segmenter_with, is_segmenter_twin};
    let tmp = tempfile::tempdir().expect("tmp");
    let models = tmp.path();
    // A student as `freespace train --arch frozen-head` labels it, and a segmenter of another
    // origin (a hub download): only the student gets a twin.
    let (student, other) = (models.join("student"), models.join("hub_seg"));
    for (dir, source) in [(&other, "hub"), (&student, "freespace train --arch frozen-head on x")] {
        crate::fixtures::write_segmenter_folder(dir).expect("fixture");
        let mut m = Manifest::load(dir).expect("manifest");
        m.source = source.into();
        m.save(dir).expect("save");
    }
    let age = |file: &std::path::Path, secs: u64| {
        std::fs::File::options()
            .write(true)
            .open(file)
            .expect("open")
            .set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(secs))
            .expect("mtime");
    };
    age(&other.join(MANIFEST_FILE), 600);
    let lines = crate::install::derive_segmenter_twins(models);
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(lines[0].contains("student_int8") && lines[0].contains("1 Conv"), "{lines:?}");
    let twin = models.join("student_int8");
    assert!(is_segmenter_twin(&twin) && !models.join("hub_seg_int8").exists());
    let m = Manifest::load(&twin).expect("twin manifest");
    assert_eq!(m.role, Role::Segmenter);
    assert!(m.segmenter.is_some() && m.description.contains("8-bit"), "{}", m.description);
    assert!(count(&OnnxModel::load(&twin.join("model.onnx")).expect("load"), "QuantizeLinear") > 0);
    // The policy loads the twin where int8 pays, the student elsewhere; the twin is not a
    // trained segmenter of its own although its manifest is the newest.
    assert_eq!(find_segmenter_with(models, true), Some(twin.clone()));
    assert_eq!(find_segmenter_with(models, false), Some(student.clone()));
    // Same masks as the float student on generated frames.
    let cfg = SessionConfig::with_threads(1);
    let (mut f, mut q) = (
        SegmenterModel::open(&student, &cfg).expect("float"),
        SegmenterModel::open(&twin, &cfg).expect("twin"),
    );
    assert!(q.is_int8() && !f.is_int8());
    for img in quantize::procedural_scenes(3) {
        let (a, b) = (f.predict(&img).expect("float"), q.predict(&img).expect("twin"));
        let same = a.argmax.as_slice().iter().zip(b.argmax.as_slice()).filter(|(x, y)| x == y).count();
        assert!(same as f64 >= 0.98 * a.argmax.as_slice().len() as f64, "{same} of {}", a.argmax.as_slice().len());
        let worst = a.probability.iter().zip(&b.probability).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(worst < 0.1, "probability differs by {worst}");
    }
    // A 7-bit twin by hand (`models quantize --weight-bits 7`) is neither a student to quantise
    // nor the default; a second run leaves the twin alone.
    let int7 = models.join("student_int7");
    quantize::quantize_folder_with(&student, &int7, "student_int7", &quantize::procedural_scenes(2), "procedural indoor scenes", &QuantizeOptions::AVX2)
        .expect("7-bit");
    assert!(is_segmenter_twin(&int7));
    let again = crate::install::derive_segmenter_twins(models);
    assert_eq!(again.len(), 1, "{again:?}");
    assert!(again[0].contains("up to date"), "{again:?}");
    assert!(!models.join("student_int7_int8").exists());
    assert_eq!(find_segmenter_with(models, true), Some(twin.clone()));
    assert_eq!(find_segmenter_with(models, false), Some(student.clone()));
    age(&twin.join("model.onnx"), 600);
    assert_eq!(find_segmenter_with(models, true), Some(student.clone()));
    let redo = crate::install::derive_segmenter_twins(models);
    assert!(!redo[0].contains("up to date") && redo[0].contains("calibrated"), "{redo:?}");
    assert_eq!(find_segmenter_with(models, true), Some(twin));
}
