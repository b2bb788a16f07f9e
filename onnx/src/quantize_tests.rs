//! Tests of the int8 quantiser on a generated model (Conv, Relu, Clip, Add, LeakyRelu, Concat,
//! AveragePool) and of its errors.

use super::quantize::{
    activation_params, quantize, quantize_folder, quantize_weights, QuantizeError,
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
    // On images not used for calibration the outputs stay within a few quantisation steps —
    // where the policy runs int8 (VNNI): without VNNI ONNX Runtime's AVX2 u8×s8 kernel
    // saturates its int16 pair sums (measured here: max error 0.35 for a range of 2.5).
    let vnni = freespace_labeller::label::int8_is_fast();
    if !vnni {
        eprintln!("SKIP quantised_model_matches_float_within_a_few_steps (accuracy part): this CPU has no VNNI, where int8 models are not used (FREESPACE_INT8=1 forces them)");
    }
    for test in images(3, 900).into_iter().filter(|_| vnni) {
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
