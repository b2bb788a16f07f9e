//! Tiny generated models with the I/O of each model role, for tests and examples. Their outputs
//! are simple closed-form functions of the input, documented on each function, so tests can
//! check the numbers ONNX Runtime produces.
//!
//! All use opset 13, float32, batch 1 and symbolic `H`/`W`. [`efficientnet_lite0`] is the
//! exception: the real EfficientNet-Lite0 features graph with seeded random weights.

use super::builder::{Attr, GraphBuilder};
use super::{data_type::FLOAT, Dim, OnnxModel};
use crate::efficientnet::{expected_keys, PthTensor, StateDict};
use freespace_core::rng::Rng;

fn nchw(c: i64) -> Vec<Dim> {
    vec![
        Dim::Fixed(1),
        Dim::Fixed(c),
        Dim::param("H"),
        Dim::param("W"),
    ]
}

/// Depth: `image [1,3,H,W] → depth [1,1,H,W]`, `depth = scale · mean_c(image) + bias`
/// (`ReduceMean`, `Mul`, `Add`).
pub fn depth(input: &str, output: &str, scale: f32, bias: f32) -> OnnxModel {
    let mut b = GraphBuilder::new("fixture_depth", 13);
    b.input(input, FLOAT, &nchw(3));
    let m = b.op(
        "ReduceMean",
        &[input],
        vec![("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
    );
    let s = b.constant_f32(&[], &[scale]);
    let bias_t = b.init_f32("bias", &[1], &[bias]);
    let scaled = b.op("Mul", &[&m, &s], vec![]);
    b.node("Add", &[&scaled, &bias_t], &[output], vec![]);
    b.output(output, FLOAT, &nchw(1));
    b.build()
}

/// Conv weights `[c_out, 3, k, k]` where output channel `c` averages input channel `c % 3`
/// over the kernel window and multiplies it by `c + 1`.
fn mean_weights(c_out: i64, k: i64) -> Vec<f32> {
    let kk = (k * k) as usize;
    let mut w = vec![0.0f32; c_out as usize * 3 * kk];
    for c in 0..c_out as usize {
        let ch = c % 3;
        let base = (c * 3 + ch) * kk;
        for v in &mut w[base..base + kk] {
            *v = (c as f32 + 1.0) / kk as f32;
        }
    }
    w
}

/// ViT tokens: `pixel_values [1,3,H,W] → tokens [1,1+h·w,C]` with `h = H/patch`,
/// `w = W/patch`. Token 0 (CLS) is `-1` everywhere; patch token `1 + y·w + x`, channel `c`, is
/// `(c+1) · mean(image[c % 3])` over that patch (`Conv`, `Reshape`, `Transpose`, `Concat`).
pub fn vit(input: &str, output: &str, patch: i64, channels: i64) -> OnnxModel {
    let mut b = GraphBuilder::new("fixture_vit", 13);
    b.input(input, FLOAT, &nchw(3));
    let w = b.init_f32(
        "patch_embed.weight",
        &[channels, 3, patch, patch],
        &mean_weights(channels, patch),
    );
    let conv = b.op(
        "Conv",
        &[input, &w],
        vec![
            ("kernel_shape", Attr::Ints(vec![patch, patch])),
            ("strides", Attr::Ints(vec![patch, patch])),
        ],
    );
    let shape = b.constant_i64(&[3], &[1, channels, -1]);
    let flat = b.op("Reshape", &[&conv, &shape], vec![]);
    let tokens = b.op(
        "Transpose",
        &[&flat],
        vec![("perm", Attr::Ints(vec![0, 2, 1]))],
    );
    let cls = b.init_f32(
        "cls_token",
        &[1, 1, channels],
        &vec![-1.0; channels as usize],
    );
    let cat = b.op("Concat", &[&cls, &tokens], vec![("axis", Attr::Int(1))]);
    b.node("Identity", &[&cat], &[output], vec![]);
    b.output(
        output,
        FLOAT,
        &[Dim::Fixed(1), Dim::param("N"), Dim::Fixed(channels)],
    );
    b.build()
}

/// CNN feature maps: `image [1,3,H,W] →` `outputs[0] [1,C,H/s,W/s]` (channel `c` =
/// `(c+1) · mean(image[c % 3])` over each `s×s` block) and, when `outputs` has two names, the
/// second at stride `2s` (2×2 average of the first).
pub fn cnn(input: &str, outputs: &[&str], stride: i64, channels: i64) -> OnnxModel {
    let mut b = GraphBuilder::new("fixture_cnn", 13);
    b.input(input, FLOAT, &nchw(3));
    let w = b.init_f32(
        "stem.weight",
        &[channels, 3, stride, stride],
        &mean_weights(channels, stride),
    );
    let first = outputs.first().copied().unwrap_or("features");
    b.node(
        "Conv",
        &[input, &w],
        &[first],
        vec![
            ("kernel_shape", Attr::Ints(vec![stride, stride])),
            ("strides", Attr::Ints(vec![stride, stride])),
        ],
    );
    let dims = |s: &str| {
        vec![
            Dim::Fixed(1),
            Dim::Fixed(channels),
            Dim::param(&format!("h{s}")),
            Dim::param(&format!("w{s}")),
        ]
    };
    b.output(first, FLOAT, &dims("1"));
    if let Some(second) = outputs.get(1) {
        b.node(
            "AveragePool",
            &[first],
            &[second],
            vec![
                ("kernel_shape", Attr::Ints(vec![2, 2])),
                ("strides", Attr::Ints(vec![2, 2])),
            ],
        );
        b.output(second, FLOAT, &dims("2"));
    }
    b.build()
}

/// Segmenter: `input [1,3,H,W] → output [1,K,H/stride,W/stride]` logits. With
/// `m = mean(image)` over each block (all channels), class `k` scores `gains[k] · m + biases[k]`
/// (`Conv` with bias). With `upsample`, a nearest `Resize` brings the logits back to `H×W`.
pub fn segmenter(
    input: &str,
    output: &str,
    stride: i64,
    gains: &[f32],
    biases: &[f32],
    upsample: bool,
) -> OnnxModel {
    let k = gains.len() as i64;
    let mut b = GraphBuilder::new("fixture_segmenter", 13);
    b.input(input, FLOAT, &nchw(3));
    let kk = (stride * stride * 3) as f32;
    let mut w = Vec::with_capacity((k * 3 * stride * stride) as usize);
    for g in gains {
        w.extend(std::iter::repeat_n(g / kk, (3 * stride * stride) as usize));
    }
    let w = b.init_f32("classifier.weight", &[k, 3, stride, stride], &w);
    let bias: Vec<f32> = (0..k as usize)
        .map(|i| biases.get(i).copied().unwrap_or(0.0))
        .collect();
    let bias = b.init_f32("classifier.bias", &[k], &bias);
    let conv_attrs = vec![
        ("kernel_shape", Attr::Ints(vec![stride, stride])),
        ("strides", Attr::Ints(vec![stride, stride])),
    ];
    if upsample {
        let conv = b.op("Conv", &[input, &w, &bias], conv_attrs);
        let scales = b.init_f32("scales", &[4], &[1.0, 1.0, stride as f32, stride as f32]);
        b.node(
            "Resize",
            &[&conv, "", &scales],
            &[output],
            vec![("mode", Attr::Str("nearest".into()))],
        );
        b.output(
            output,
            FLOAT,
            &[
                Dim::Fixed(1),
                Dim::Fixed(k),
                Dim::param("H"),
                Dim::param("W"),
            ],
        );
    } else {
        b.node("Conv", &[input, &w, &bias], &[output], conv_attrs);
        b.output(
            output,
            FLOAT,
            &[
                Dim::Fixed(1),
                Dim::Fixed(k),
                Dim::param("h"),
                Dim::param("w"),
            ],
        );
    }
    b.build()
}

/// A model with an arbitrary single input and output type, for error-path tests:
/// `input (in_type, in_dims) → Cast(FLOAT) → ReduceMean over axis 1 (keepdims = out_keepdims)
/// → Cast(out_type) → output (declared out_dims)`.
pub fn typed(
    input: &str,
    in_type: i32,
    in_dims: &[Dim],
    output: &str,
    out_type: i32,
    out_dims: &[Dim],
    keepdims: bool,
) -> OnnxModel {
    let mut b = GraphBuilder::new("fixture_typed", 13);
    b.input(input, in_type, in_dims);
    let f = b.op("Cast", &[input], vec![("to", Attr::Int(FLOAT as i64))]);
    let m = b.op(
        "ReduceMean",
        &[&f],
        vec![
            ("axes", Attr::Ints(vec![1])),
            ("keepdims", Attr::Int(keepdims as i64)),
        ],
    );
    b.node(
        "Cast",
        &[&m],
        &[output],
        vec![("to", Attr::Int(out_type as i64))],
    );
    b.output(output, out_type, out_dims);
    b.build()
}

/// Writes a segmenter model folder (`model.onnx` + `manifest.toml`) for tests of the
/// segmenter front ends: [`segmenter`] with stride 4, class 1 (free) winning where a 4×4 cell's
/// mean brightness is above 0.25 (logits −8m and 8m − 4), input `image` in unit range, sides
/// multiples of 4 with the long side at 64.
pub fn write_segmenter_folder(dir: &std::path::Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    segmenter("image", "logits", 4, &[-8.0, 8.0], &[0.0, -4.0], false)
        .save(&dir.join("model.onnx"))
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    std::fs::write(
        dir.join("manifest.toml"),
        "role = \"segmenter\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n\
         size = { policy = \"multiple_of\", multiple = 4, long_side = 64 }\n[segmenter]\noutput = \"logits\"\nfree_class = 1\n",
    )
}

/// A state dict with every Lite0 key and shape, seeded random values of a sensible scale
/// (He-like kernels, BatchNorm statistics near but not at the identity).
pub fn efficientnet_lite0_state_dict(seed: u64) -> StateDict {
    let mut rng = Rng::new(seed);
    let mut sd = StateDict::new();
    for e in expected_keys() {
        let n: usize = e.shape.iter().product();
        if e.int64 {
            sd.insert(e.name, PthTensor::i64(&[], vec![rng.below(1000) as i64]));
            continue;
        }
        let leaf = e.name.rsplit('.').next().unwrap_or("");
        let is_bn = e.name.contains("._bn") || e.name.starts_with("_bn");
        let data: Vec<f32> = if is_bn {
            let (lo, hi) = match leaf {
                "weight" => (0.5, 1.5),
                "bias" => (-0.3, 0.3),
                "running_mean" => (-0.2, 0.2),
                _ => (0.5, 2.0),
            };
            (0..n).map(|_| rng.range_f32(lo, hi)).collect()
        } else if e.name == "_fc.bias" {
            (0..n).map(|_| rng.range_f32(-0.1, 0.1)).collect()
        } else {
            let fan_in: usize = e.shape[1..].iter().product();
            let gain = if e.name.contains("_project_conv") {
                1.0
            } else {
                2.0
            };
            let std = (gain / fan_in as f32).sqrt();
            (0..n).map(|_| rng.normal() * std).collect()
        };
        sd.insert(e.name, PthTensor::f32(&e.shape, data));
    }
    sd
}

/// The EfficientNet-Lite0 features graph ([`crate::efficientnet::build_from_state_dict`]) of
/// [`efficientnet_lite0_state_dict`]: the real architecture and I/O with random weights, for
/// tests that must run without the PyPI model.
pub fn efficientnet_lite0(seed: u64) -> Result<OnnxModel, crate::efficientnet::WeightsError> {
    crate::efficientnet::build_from_state_dict(&efficientnet_lite0_state_dict(seed)).map(|(m, _)| m)
}

/// Writes an `efficientnet_lite0` features folder (`model.onnx` of [`efficientnet_lite0`] and
/// the preset manifest) in `dir`.
pub fn write_efficientnet_lite0_folder(dir: &std::path::Path, seed: u64) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    efficientnet_lite0(seed)
        .map_err(|e| std::io::Error::other(e.to_string()))?
        .save(&dir.join("model.onnx"))
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    let mut m = freespace_labeller::models::manifest::presets::efficientnet_lite0();
    m.file = "model.onnx".into();
    m.save(dir).map_err(|e| std::io::Error::other(e.to_string()))?;
    Ok(())
}
