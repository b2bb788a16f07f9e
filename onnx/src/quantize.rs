//! Static int8 quantisation of a float ONNX model, in the QDQ form (`QuantizeLinear` /
//! `DequantizeLinear` pairs) that ONNX Runtime fuses into integer kernels (`QLinearConv`,
//! `QLinearAdd`, `QLinearConcat`, ...):
//!
//! - weights of `Conv` nodes: int8, symmetric, one scale per output channel; biases int32 with
//!   scale `input scale × weight scale`;
//! - activations around the quantised operators: uint8, asymmetric, one scale per tensor, the
//!   range being the min/max the float model produced on calibration images (always including 0);
//! - a `Relu` or `Clip` right after a `Conv` is dropped: the quantised range of its output
//!   (calibrated after the activation) clamps the same way.
//!
//! The float graph first goes through ONNX Runtime's basic optimisations (batch-norm and
//! `Mul`/`Add` folded into convolutions) so every folded convolution gets one set of scales.
//! On AVX-512 VNNI cores this makes PyDNet++ and DeepLabV3 about 2.2× faster (docs/performance.md, "int8 models").
//!
//! [`QuantizeOptions`] choose the weight range and convolutions kept float: the AVX2 twins
//! ([`QuantizeOptions::AVX2`], 7-bit weights) stay exact on the u8×s8 kernels of x86 CPUs
//! without VNNI, which saturate with 8-bit weights (docs/performance.md, "int8 without VNNI").

use std::collections::{HashMap, HashSet};
use std::path::Path;

use freespace_core::image::RgbImage;
use ort::session::Session;
use ort::value::Tensor;
use thiserror::Error;

use crate::builder::{attribute, Attr};
use crate::proto::{NodeProto, TensorProto, TensorTypeProto, TypeProto, TypeValue, ValueInfoProto};
use crate::{data_type, f32_tensor, summarize, tensor_f32s, OnnxError, OnnxModel};
use freespace_labeller::models::manifest::InputSpec;
use freespace_labeller::models::preprocess;
use freespace_labeller::runtime::{self, RuntimeError, SessionConfig};

/// Quantisation errors.
#[derive(Debug, Error)]
pub enum QuantizeError {
    /// Reading or editing the graph failed.
    #[error(transparent)]
    Onnx(#[from] OnnxError),
    /// ONNX Runtime could not load or optimise the model.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// Running a calibration image failed.
    #[error("calibration run {index} failed: {message}")]
    Run {
        /// Which image (0-based).
        index: usize,
        /// What ONNX Runtime reported.
        message: String,
    },
    /// No calibration image was given.
    #[error("no calibration images: give at least one photo (or use the procedural scenes)")]
    NoCalibration,
    /// Per-channel `DequantizeLinear` needs opset 13.
    #[error("the model's opset is {0}; int8 quantisation needs opset 13 or newer")]
    Opset(i64),
    /// The graph already has quantised activations.
    #[error("the model already has {0} QuantizeLinear/QLinear* nodes (already quantised?); quantise its float model instead")]
    AlreadyQuantized(usize),
    /// Nothing in the graph can be quantised.
    #[error("the model has no Conv with constant weights to quantise")]
    NothingToQuantize,
    /// The scratch file for the optimised graph could not be handled.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// What [`quantize`] did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct QuantizeStats {
    /// Convolutions with int8 weights.
    pub convs: usize,
    /// Other operators whose inputs and outputs are quantised (`Add`, `Concat`, pools, ...).
    pub other_ops: usize,
    /// Activation tensors with a `QuantizeLinear`/`DequantizeLinear` pair.
    pub activations: usize,
    /// `Relu`/`Clip` nodes absorbed into the quantised range.
    pub folded_activations: usize,
    /// Calibration images run.
    pub images: usize,
}

/// How [`quantize_with`] quantises: the weight range and the convolutions kept float.
///
/// ONNX Runtime's u8×s8 kernels for x86 CPUs without VNNI (AVX2, AVX-512 without VNNI) add two
/// u8·s8 products in a saturating 16-bit sum (`vpmaddubsw`) before widening to 32 bits: with
/// 8-bit weights a pair reaches 2·255·127 = 64 770 and saturates at 32 767. With weights of at
/// most 63 in magnitude (7 bits, ONNX Runtime's "reduce range") a pair stays within
/// 2·255·63 = 32 130, so those kernels are exact ([`QuantizeOptions::AVX2`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QuantizeOptions {
    /// Largest weight code in magnitude: 127 (8 bits) or 63 (7 bits); 1..=127.
    pub weight_max: u8,
    /// The first this many quantisable convolutions (graph order) stay float.
    pub float_first: usize,
    /// The last this many quantisable convolutions stay float.
    pub float_last: usize,
}

impl QuantizeOptions {
    /// For CPUs with VNNI (exact u8×s8 dot products): 8-bit weights, every convolution int8.
    pub const VNNI: Self = Self {
        weight_max: 127,
        float_first: 0,
        float_last: 0,
    };
    /// For x86 CPUs without VNNI: 7-bit weights, so that the u8×s8 kernels' 16-bit pair sums
    /// cannot saturate (see the type's documentation).
    pub const AVX2: Self = Self {
        weight_max: 63,
        float_first: 0,
        float_last: 0,
    };
}

impl Default for QuantizeOptions {
    fn default() -> Self {
        Self::VNNI
    }
}

/// Operators besides `Conv` that ONNX Runtime runs in int8 when their inputs and outputs are
/// quantised.
const INT8_OPS: [&str; 5] = [
    "Add",
    "Concat",
    "AveragePool",
    "GlobalAveragePool",
    "LeakyRelu",
];

/// Ops whose outputs are not float whatever their inputs are.
fn fixed_output_type(n: &NodeProto) -> Option<i32> {
    match n.op_type.as_str() {
        "Shape" | "Size" | "NonZero" | "ArgMax" | "ArgMin" => Some(data_type::INT64),
        "Equal" | "Less" | "Greater" | "LessOrEqual" | "GreaterOrEqual" | "Not" | "And" | "Or"
        | "Xor" | "IsNaN" | "IsInf" => Some(data_type::BOOL),
        "Cast" => n
            .attribute
            .iter()
            .find(|a| a.name == "to")
            .map(|a| a.i as i32),
        "ConstantOfShape" => Some(
            n.attribute
                .iter()
                .find(|a| a.name == "value")
                .and_then(|a| a.t.as_ref())
                .map_or(data_type::FLOAT, |t| t.data_type),
        ),
        "Constant" => n
            .attribute
            .iter()
            .find(|a| a.name == "value")
            .and_then(|a| a.t.as_ref())
            .map(|t| t.data_type),
        "QuantizeLinear" => Some(data_type::UINT8),
        _ => None,
    }
}

/// Element type of every value, propagated from inputs and initializers (an op's output takes
/// its first input's type unless [`fixed_output_type`] says otherwise).
fn value_types(m: &OnnxModel) -> HashMap<String, i32> {
    let g = m.graph();
    let mut t: HashMap<String, i32> = HashMap::new();
    for v in &g.input {
        t.insert(v.name.clone(), summarize(v).elem_type);
    }
    for i in &g.initializer {
        t.insert(i.name.clone(), i.data_type);
    }
    for n in &g.node {
        let ty = fixed_output_type(n)
            .or_else(|| {
                n.input
                    .iter()
                    .find(|s| !s.is_empty())
                    .and_then(|s| t.get(s).copied())
            })
            .unwrap_or(data_type::UNDEFINED);
        for o in &n.output {
            t.insert(o.clone(), ty);
        }
    }
    t
}

/// The plan: which nodes get quantised and which tensors get a Q/DQ pair.
#[derive(Debug, Default)]
struct Plan {
    /// `(conv node, activation node)`: the activation is removed, the conv writes its output.
    folds: Vec<(usize, usize)>,
    /// Conv nodes whose weights become int8.
    convs: Vec<usize>,
    /// Other quantised nodes.
    others: usize,
    /// Tensors to quantise, in graph order (names as in the folded graph, which exist in the
    /// original graph too: a folded conv's output takes its activation's name).
    tensors: Vec<String>,
}

/// `Some((lo, hi))` when node `n` is a `Relu` or a `Clip` with constant bounds around 0.
fn clamp_of(m: &OnnxModel, n: &NodeProto) -> Option<(f32, f32)> {
    match n.op_type.as_str() {
        "Relu" => Some((0.0, f32::INFINITY)),
        "Clip" => {
            let bound = |i: usize, attr: &str, default: f32| -> Option<f32> {
                match n.input.get(i).filter(|s| !s.is_empty()) {
                    Some(name) => tensor_f32s(m.initializer(name)?)?.first().copied(),
                    None => Some(
                        n.attribute
                            .iter()
                            .find(|a| a.name == attr)
                            .map_or(default, |a| a.f),
                    ),
                }
            };
            let lo = bound(1, "min", f32::NEG_INFINITY)?;
            let hi = bound(2, "max", f32::INFINITY)?;
            (lo <= 0.0 && hi >= 0.0).then_some((lo, hi))
        }
        _ => None,
    }
}

fn plan(m: &OnnxModel, opts: &QuantizeOptions) -> Plan {
    let g = m.graph();
    let types = value_types(m);
    let inits: HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    let outputs: HashSet<&str> = g.output.iter().map(|o| o.name.as_str()).collect();
    let mut consumers: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, n) in g.node.iter().enumerate() {
        for s in &n.input {
            consumers.entry(s.as_str()).or_default().push(i);
        }
    }
    let is_float_act =
        |v: &str| !v.is_empty() && !inits.contains(v) && types.get(v) == Some(&data_type::FLOAT);
    let mut p = Plan::default();
    let mut folded_away: HashSet<usize> = HashSet::new();
    let mut out_name: HashMap<usize, String> = HashMap::new();
    for (i, n) in g.node.iter().enumerate() {
        if n.op_type != "Conv" || !n.domain.is_empty() {
            continue;
        }
        let (Some(x), Some(w), Some(y)) = (n.input.first(), n.input.get(1), n.output.first())
        else {
            continue;
        };
        let w_ok = m
            .initializer(w)
            .is_some_and(|t| t.data_type == data_type::FLOAT && t.dims.len() == 4);
        let b_ok = n.input.get(2).filter(|s| !s.is_empty()).is_none_or(|b| {
            m.initializer(b)
                .is_some_and(|t| t.data_type == data_type::FLOAT)
        });
        if !w_ok || !b_ok || !is_float_act(x) {
            continue;
        }
        p.convs.push(i);
        if let (Some([a]), false) = (
            consumers.get(y.as_str()).map(Vec::as_slice),
            outputs.contains(y.as_str()),
        ) {
            if clamp_of(m, &g.node[*a]).is_some() {
                if let Some(ao) = g.node[*a].output.first() {
                    p.folds.push((i, *a));
                    folded_away.insert(*a);
                    out_name.insert(i, ao.clone());
                }
            }
        }
    }
    // The convolutions kept float: their activations are not folded and, unless another
    // quantised operator reads or writes them, their tensors get no Q/DQ pair.
    let n_convs = p.convs.len();
    let float_convs: HashSet<usize> = p
        .convs
        .iter()
        .enumerate()
        .filter(|(k, _)| *k < opts.float_first || *k + opts.float_last >= n_convs)
        .map(|(_, &c)| c)
        .collect();
    p.convs.retain(|c| !float_convs.contains(c));
    p.folds.retain(|(c, a)| {
        let keep = !float_convs.contains(c);
        if !keep {
            folded_away.remove(a);
            out_name.remove(c);
        }
        keep
    });
    let mut wanted: HashSet<String> = HashSet::new();
    let conv_set: HashSet<usize> = p.convs.iter().copied().collect();
    for (i, n) in g.node.iter().enumerate() {
        if folded_away.contains(&i) {
            continue;
        }
        let acts: Vec<&String> = if conv_set.contains(&i) {
            n.input.iter().take(1).collect()
        } else if n.domain.is_empty() && INT8_OPS.contains(&n.op_type.as_str()) {
            let ins: Vec<&String> = n.input.iter().filter(|s| !s.is_empty()).collect();
            let arity_ok = match n.op_type.as_str() {
                "Add" => ins.len() == 2,
                "Concat" => !ins.is_empty(),
                _ => ins.len() == 1,
            };
            if !arity_ok
                || !ins.iter().all(|s| is_float_act(s))
                || !n.output.first().is_some_and(|o| is_float_act(o))
            {
                continue;
            }
            p.others += 1;
            ins
        } else {
            continue;
        };
        wanted.extend(acts.into_iter().cloned());
        let out = out_name.get(&i).or(n.output.first());
        if let Some(o) = out {
            wanted.insert(o.clone());
        }
    }
    // Graph order: inputs first, then node outputs as produced.
    let mut order: Vec<String> = g
        .input
        .iter()
        .map(|v| v.name.clone())
        .filter(|v| wanted.contains(v))
        .collect();
    for n in &g.node {
        order.extend(n.output.iter().filter(|o| wanted.contains(*o)).cloned());
    }
    p.tensors = order;
    p
}

/// A graph output of type float with no shape (for exposing intermediate values).
fn float_output(name: &str) -> ValueInfoProto {
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(TypeValue::TensorType(TensorTypeProto {
                elem_type: data_type::FLOAT,
                shape: None,
            })),
            denotation: String::new(),
        }),
        ..Default::default()
    }
}

/// Observed `(min, max)` per tensor name.
type Ranges = HashMap<String, (f32, f32)>;

/// Min/max of each tensor over the calibration inputs (one `[1, 3, h, w]` tensor each).
fn calibrate(
    m: &OnnxModel,
    input: &str,
    tensors: &[String],
    inputs: &mut dyn Iterator<Item = ([usize; 4], Vec<f32>)>,
) -> Result<(Ranges, usize), QuantizeError> {
    let mut cal = m.clone();
    {
        let g = cal.graph_mut();
        let mut have: HashSet<String> = g.output.iter().map(|o| o.name.clone()).collect();
        // A graph input is measured on the data fed (ONNX Runtime does not echo inputs).
        have.insert(input.to_string());
        for t in tensors {
            if !have.contains(t) {
                g.output.push(float_output(t));
            }
        }
        g.value_info.clear();
    }
    let mut session: Session = runtime::session_from_bytes(
        &cal.to_bytes(),
        &SessionConfig {
            intra_threads: 0,
            optimize: false,
            spinning: true,
        },
    )?;
    let mut ranges: HashMap<String, (f32, f32)> = HashMap::new();
    let mut count = 0;
    let min_max = |values: &[f32]| {
        values
            .iter()
            .filter(|x| x.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &x| {
                (lo.min(x), hi.max(x))
            })
    };
    let widen = |ranges: &mut HashMap<String, (f32, f32)>, t: &str, (lo, hi): (f32, f32)| {
        let e = ranges
            .entry(t.to_string())
            .or_insert((f32::INFINITY, f32::NEG_INFINITY));
        *e = (e.0.min(lo), e.1.max(hi));
    };
    for (index, (shape, data)) in inputs.enumerate() {
        let err = |e: ort::Error| QuantizeError::Run {
            index,
            message: e.to_string(),
        };
        if tensors.iter().any(|t| t == input) {
            widen(&mut ranges, input, min_max(&data));
        }
        let tensor = Tensor::from_array((shape, data.into_boxed_slice())).map_err(err)?;
        let outs = session.run(ort::inputs![input => tensor]).map_err(err)?;
        for t in tensors.iter().filter(|t| *t != input) {
            let Some(v) = outs.get(t) else { continue };
            let Ok((_, values)) = v.try_extract_tensor::<f32>() else {
                continue;
            };
            widen(&mut ranges, t, min_max(values));
        }
        count += 1;
    }
    if count == 0 {
        return Err(QuantizeError::NoCalibration);
    }
    Ok((ranges, count))
}

/// uint8 scale and zero point for the range `[lo, hi]` (widened to include 0).
pub fn activation_params(lo: f32, hi: f32) -> (f32, u8) {
    let (lo, hi) = (lo.min(0.0), hi.max(0.0));
    let scale = if hi - lo > f32::MIN_POSITIVE * 255.0 && (hi - lo).is_finite() {
        (hi - lo) / 255.0
    } else {
        1.0
    };
    let zp = (-lo / scale).round().clamp(0.0, 255.0) as u8;
    (scale, zp)
}

/// Symmetric int8 weights per output channel (axis 0): `(values, scales)`.
pub fn quantize_weights(w: &[f32], out_channels: usize) -> (Vec<i8>, Vec<f32>) {
    quantize_weights_max(w, out_channels, 127)
}

/// [`quantize_weights`] with codes in `-max..=max` (`max` 1..=127; 63 for 7-bit weights).
pub fn quantize_weights_max(w: &[f32], out_channels: usize, max: u8) -> (Vec<i8>, Vec<f32>) {
    let max = f32::from(max.clamp(1, 127));
    let per = w.len().checked_div(out_channels).unwrap_or(0);
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(out_channels);
    for c in 0..out_channels {
        let ch = &w[c * per..(c + 1) * per];
        let m = ch.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = if m > 0.0 && m.is_finite() {
            m / max
        } else {
            1.0
        };
        scales.push(s);
        q.extend(ch.iter().map(|v| (v / s).round().clamp(-max, max) as i8));
    }
    (q, scales)
}

fn int_tensor(name: &str, dims: &[i64], data_type: i32, raw: Vec<u8>) -> TensorProto {
    TensorProto {
        name: name.to_string(),
        dims: dims.to_vec(),
        data_type,
        raw_data: raw,
        ..Default::default()
    }
}

fn qdq_node(op: &str, inputs: [&str; 3], output: &str, axis: Option<i64>) -> NodeProto {
    NodeProto {
        op_type: op.to_string(),
        name: format!("qdq/{op}/{output}"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        attribute: axis
            .map(|a| vec![attribute("axis", Attr::Int(a))])
            .unwrap_or_default(),
        ..Default::default()
    }
}

/// Quantises `m` (already basic-optimised, see [`quantize_file`]) with activation ranges from
/// running it on `inputs` (tensors laid out for graph input `input`), for VNNI CPUs
/// ([`QuantizeOptions::VNNI`]).
pub fn quantize(
    m: &mut OnnxModel,
    input: &str,
    inputs: &mut dyn Iterator<Item = ([usize; 4], Vec<f32>)>,
) -> Result<QuantizeStats, QuantizeError> {
    quantize_with(m, input, inputs, &QuantizeOptions::VNNI)
}

/// [`quantize`] with the weight range and float layers of `opts`.
pub fn quantize_with(
    m: &mut OnnxModel,
    input: &str,
    inputs: &mut dyn Iterator<Item = ([usize; 4], Vec<f32>)>,
    opts: &QuantizeOptions,
) -> Result<QuantizeStats, QuantizeError> {
    if m.opset() < 13 {
        return Err(QuantizeError::Opset(m.opset()));
    }
    // Weights stored as int8 + DequantizeLinear become float first; quantised activations
    // mean the model is int8 already.
    m.fold_dequantize_linear()?;
    let quantized = m
        .graph()
        .node
        .iter()
        .filter(|n| n.op_type == "QuantizeLinear" || n.op_type.starts_with("QLinear"))
        .count();
    if quantized > 0 {
        return Err(QuantizeError::AlreadyQuantized(quantized));
    }
    let p = plan(m, opts);
    if p.convs.is_empty() {
        return Err(QuantizeError::NothingToQuantize);
    }
    let (ranges, images) = calibrate(m, input, &p.tensors, inputs)?;
    let params: HashMap<&str, (f32, u8)> = p
        .tensors
        .iter()
        .filter_map(|t| {
            ranges
                .get(t)
                .map(|&(lo, hi)| (t.as_str(), activation_params(lo, hi)))
        })
        .collect();
    let mut new_inits: Vec<TensorProto> = Vec::new();
    let mut head: Vec<NodeProto> = Vec::new();
    let mut convs_done = 0;
    let g = m.graph_mut();
    // 1. Fold activations into their convolutions.
    let mut drop: HashSet<usize> = HashSet::new();
    for &(c, a) in &p.folds {
        // Only where the clamping range exists: otherwise the activation stays.
        if let Some(o) = g.node[a]
            .output
            .first()
            .filter(|o| params.contains_key(o.as_str()))
            .cloned()
        {
            g.node[c].output = vec![o];
            drop.insert(a);
        }
    }
    // 2. int8 weights, int32 biases.
    for &c in &p.convs {
        let n = &g.node[c];
        let (Some(x), Some(wname), Some(y)) = (n.input.first(), n.input.get(1), n.output.first())
        else {
            continue;
        };
        let Some(&(sx, _)) = params.get(x.as_str()) else {
            continue;
        };
        let Some(wt) = g.initializer.iter().find(|t| &t.name == wname) else {
            continue;
        };
        let Some(w) = tensor_f32s(wt) else { continue };
        let dims = wt.dims.clone();
        let oc = dims.first().copied().unwrap_or(0).max(0) as usize;
        if oc == 0 || w.len() % oc != 0 {
            continue;
        }
        let (q, sw) = quantize_weights_max(&w, oc, opts.weight_max);
        let base = format!("{y}__w");
        new_inits.push(int_tensor(
            &format!("{base}_q"),
            &dims,
            data_type::INT8,
            q.iter().map(|&v| v as u8).collect(),
        ));
        new_inits.push(f32_tensor(&format!("{base}_scale"), &[oc as i64], &sw));
        new_inits.push(int_tensor(
            &format!("{base}_zp"),
            &[oc as i64],
            data_type::INT8,
            vec![0; oc],
        ));
        head.push(qdq_node(
            "DequantizeLinear",
            [
                &format!("{base}_q"),
                &format!("{base}_scale"),
                &format!("{base}_zp"),
            ],
            &base,
            Some(0),
        ));
        let mut inputs_new = n.input.clone();
        inputs_new[1] = base.clone();
        if let Some(bname) = n.input.get(2).filter(|s| !s.is_empty()) {
            let bias = g
                .initializer
                .iter()
                .find(|t| &t.name == bname)
                .and_then(tensor_f32s);
            if let Some(b) = bias.filter(|b| b.len() == oc) {
                let sb: Vec<f32> = sw.iter().map(|s| s * sx).collect();
                let qb: Vec<u8> = b
                    .iter()
                    .zip(&sb)
                    .flat_map(|(v, s)| {
                        ((v / s).round().clamp(i32::MIN as f32, i32::MAX as f32) as i32)
                            .to_le_bytes()
                    })
                    .collect();
                let bb = format!("{y}__b");
                new_inits.push(int_tensor(
                    &format!("{bb}_q"),
                    &[oc as i64],
                    data_type::INT32,
                    qb,
                ));
                new_inits.push(f32_tensor(&format!("{bb}_scale"), &[oc as i64], &sb));
                new_inits.push(int_tensor(
                    &format!("{bb}_zp"),
                    &[oc as i64],
                    data_type::INT32,
                    vec![0; 4 * oc],
                ));
                head.push(qdq_node(
                    "DequantizeLinear",
                    [
                        &format!("{bb}_q"),
                        &format!("{bb}_scale"),
                        &format!("{bb}_zp"),
                    ],
                    &bb,
                    Some(0),
                ));
                inputs_new[2] = bb;
            }
        }
        g.node[c].input = inputs_new;
        convs_done += 1;
    }
    // 3. Q/DQ pairs: a producer writes `t__f`, `QuantizeLinear` → `t__q`, `DequantizeLinear` → `t`,
    // so consumers and graph outputs keep their names; a graph input `t` is read as `t__dq`.
    let graph_inputs: HashSet<String> = g.input.iter().map(|v| v.name.clone()).collect();
    let mut after: HashMap<String, [NodeProto; 2]> = HashMap::new();
    let mut input_rename: HashMap<String, String> = HashMap::new();
    let mut activations = 0;
    for t in &p.tensors {
        let Some(&(scale, zp)) = params.get(t.as_str()) else {
            continue;
        };
        let (s, z, q) = (format!("{t}__scale"), format!("{t}__zp"), format!("{t}__q"));
        new_inits.push(f32_tensor(&s, &[], &[scale]));
        new_inits.push(int_tensor(&z, &[], data_type::UINT8, vec![zp]));
        activations += 1;
        if graph_inputs.contains(t) {
            let dq = format!("{t}__dq");
            head.push(qdq_node("QuantizeLinear", [t, &s, &z], &q, None));
            head.push(qdq_node("DequantizeLinear", [&q, &s, &z], &dq, None));
            input_rename.insert(t.clone(), dq);
        } else {
            let f = format!("{t}__f");
            after.insert(
                t.clone(),
                [
                    qdq_node("QuantizeLinear", [&f, &s, &z], &q, None),
                    qdq_node("DequantizeLinear", [&q, &s, &z], t, None),
                ],
            );
        }
    }
    let old = std::mem::take(&mut g.node);
    let mut nodes = head;
    for (i, mut n) in old.into_iter().enumerate() {
        if drop.contains(&i) {
            continue;
        }
        for s in n.input.iter_mut() {
            if let Some(r) = input_rename.get(s) {
                *s = r.clone();
            }
        }
        let mut tail = Vec::new();
        for o in n.output.iter_mut() {
            if let Some(pair) = after.remove(o) {
                *o = format!("{o}__f");
                tail.extend(pair);
            }
        }
        nodes.push(n);
        nodes.extend(tail);
    }
    g.node = nodes;
    g.initializer.extend(new_inits);
    g.value_info.clear();
    m.prune();
    Ok(QuantizeStats {
        convs: convs_done,
        other_ops: p.others,
        activations,
        folded_activations: drop.len(),
        images,
    })
}

/// Basic-optimises `src` with ONNX Runtime (scratch file `scratch`, removed afterwards), then
/// quantises it with ranges from `images` preprocessed as `spec` says (the input size the
/// labeller uses), with `opts`.
pub fn quantize_file(
    src: &Path,
    scratch: &Path,
    spec: &InputSpec,
    images: &[RgbImage],
    opts: &QuantizeOptions,
) -> Result<(OnnxModel, QuantizeStats), QuantizeError> {
    if images.is_empty() {
        return Err(QuantizeError::NoCalibration);
    }
    let bytes = std::fs::read(src).map_err(|source| QuantizeError::Io {
        path: src.to_path_buf(),
        source,
    })?;
    runtime::write_basic_optimized(&bytes, scratch)?;
    let loaded = OnnxModel::load(scratch);
    let _ = std::fs::remove_file(scratch);
    let mut m = loaded?;
    let mut it = images.iter().map(|im| {
        let plan = preprocess::plan(spec, im.width(), im.height(), None);
        (
            [1usize, 3, plan.tensor_h, plan.tensor_w],
            preprocess::to_tensor(im, spec, &plan),
        )
    });
    let stats = quantize_with(&mut m, &spec.name, &mut it, opts)?;
    Ok((m, stats))
}

/// `n` procedurally rendered indoor frames (corridors and rooms, 640×480, seeds `0..n`): a
/// calibration set that needs no photos (see [`freespace_core::scene`]).
pub fn procedural_scenes(n: usize) -> Vec<RgbImage> {
    use freespace_core::scene::{render, SceneKind, SceneParams};
    (0..n)
        .map(|i| {
            let params = SceneParams {
                seed: i as u64,
                kind: if i % 2 == 0 {
                    SceneKind::Corridor
                } else {
                    SceneKind::Room
                },
                ..SceneParams::default()
            };
            render(&params).rgb
        })
        .collect()
}

/// Where calibration images come from (`freespace models quantize --calibration`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Calibration {
    /// Photo files or folders; empty = procedural scenes.
    pub inputs: Vec<std::path::PathBuf>,
    /// Only photos with these file stems (e.g. a `train.txt` split), when given.
    pub stems: Option<Vec<String>>,
    /// At most this many images: the first ones sorted by path (the CLI's default is 16).
    pub max_images: usize,
}

/// Calibration images failed to load.
#[derive(Debug, Error)]
pub enum CalibrationError {
    /// A folder could not be listed.
    #[error("calibration photos {path}: {source}")]
    List {
        /// The file or folder.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A photo could not be read.
    #[error(transparent)]
    Read(#[from] freespace_labeller::eval::EvalError),
    /// Nothing was left to calibrate on.
    #[error("no calibration images found in {0} (give photos with --calibration, check --list, or leave --calibration out for procedural scenes)")]
    Empty(String),
}

impl Calibration {
    /// The images and a description for the manifest ("procedural indoor scenes", "photos
    /// from DIR").
    pub fn load(&self) -> Result<(Vec<RgbImage>, String), CalibrationError> {
        let n = self.max_images;
        if self.inputs.is_empty() {
            return Ok((procedural_scenes(n), "procedural indoor scenes".to_string()));
        }
        let from = self
            .inputs
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        let mut files =
            freespace_labeller::batch::collect_images(&self.inputs).map_err(|source| {
                CalibrationError::List {
                    path: self.inputs.first().cloned().unwrap_or_default(),
                    source,
                }
            })?;
        if let Some(stems) = &self.stems {
            files.retain(|f| {
                f.file_stem()
                    .and_then(|s| s.to_str())
                    .is_some_and(|s| stems.iter().any(|t| t == s))
            });
        }
        files.sort();
        files.truncate(n);
        if files.is_empty() {
            return Err(CalibrationError::Empty(from));
        }
        let images = files
            .iter()
            .map(|f| freespace_labeller::eval::read_rgb(f))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((images, format!("photos from {from}")))
    }
}

/// Quantises the model in folder `src_dir` into `dst_dir` (`model.onnx` + a manifest naming
/// it `name`, its description saying how it was calibrated: `calibration` describes `images`).
/// Returns the statistics. For VNNI CPUs ([`QuantizeOptions::VNNI`]).
pub fn quantize_folder(
    src_dir: &Path,
    dst_dir: &Path,
    name: &str,
    images: &[RgbImage],
    calibration: &str,
) -> Result<QuantizeStats, QuantizeFolderError> {
    quantize_folder_with(
        src_dir,
        dst_dir,
        name,
        images,
        calibration,
        &QuantizeOptions::VNNI,
    )
}

/// [`quantize_folder`] with `opts` (the manifest's description names the weight bits and
/// the float convolutions).
pub fn quantize_folder_with(
    src_dir: &Path,
    dst_dir: &Path,
    name: &str,
    images: &[RgbImage],
    calibration: &str,
    opts: &QuantizeOptions,
) -> Result<QuantizeStats, QuantizeFolderError> {
    use freespace_labeller::models::manifest::Manifest;
    let mut manifest = Manifest::load(src_dir)?;
    let src = manifest.model_file(src_dir);
    std::fs::create_dir_all(dst_dir).map_err(|source| QuantizeError::Io {
        path: dst_dir.to_path_buf(),
        source,
    })?;
    let scratch = dst_dir.join(".basic-optimized.onnx");
    let dst = dst_dir.join("model.onnx");
    let (m, stats) = quantize_file(&src, &scratch, &manifest.input, images, opts)?;
    let _ = std::fs::remove_file(&dst);
    m.save(&dst).map_err(QuantizeError::from)?;
    manifest.file = "model.onnx".into();
    manifest.name = Some(name.to_string());
    let base = manifest
        .description
        .split(freespace_labeller::models::manifest::INT8_MARK)
        .next()
        .unwrap_or_default()
        .to_string();
    let bits = if opts.weight_max <= 63 { 7 } else { 8 };
    let float = if opts.float_first + opts.float_last > 0 {
        format!(
            ", first {} and last {} Conv float",
            opts.float_first, opts.float_last
        )
    } else {
        String::new()
    };
    manifest.description = format!(
        "{base} [int8: QDQ, per-channel {bits}-bit weights of {} Conv{float}, uint8 activations (min/max over {} {calibration}); `freespace models quantize`]",
        stats.convs, stats.images
    );
    manifest.save(dst_dir)?;
    Ok(stats)
}

/// What [`write_twin`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TwinOutcome {
    /// The twin was already up to date ([`freespace_labeller::policy::twin_is_fresh`]).
    UpToDate,
    /// The twin was written.
    Written(QuantizeStats),
    /// The model has no convolution to quantise: no twin.
    NothingToQuantize,
}

/// Writes the quantised twin of model folder `src_dir` into `dst_dir` (named `name`, with
/// `opts`, calibrated on `scenes` procedural scenes) unless it is up to date, i.e. a model folder
/// of the same role whose model file is no older than `src_dir`'s.
pub fn write_twin(
    src_dir: &Path,
    dst_dir: &Path,
    name: &str,
    opts: &QuantizeOptions,
    scenes: usize,
) -> Result<TwinOutcome, QuantizeFolderError> {
    if freespace_labeller::policy::twin_is_fresh(src_dir, dst_dir) {
        return Ok(TwinOutcome::UpToDate);
    }
    let images = procedural_scenes(scenes);
    match quantize_folder_with(
        src_dir,
        dst_dir,
        name,
        &images,
        "procedural indoor scenes",
        opts,
    ) {
        Ok(st) => Ok(TwinOutcome::Written(st)),
        Err(QuantizeFolderError::Quantize(QuantizeError::NothingToQuantize)) => {
            Ok(TwinOutcome::NothingToQuantize)
        }
        Err(e) => Err(e),
    }
}

/// Errors of [`quantize_folder`].
#[derive(Debug, Error)]
pub enum QuantizeFolderError {
    /// Quantising failed.
    #[error(transparent)]
    Quantize(#[from] QuantizeError),
    /// The manifest could not be read or written.
    #[error(transparent)]
    Manifest(#[from] freespace_labeller::models::manifest::ManifestError),
}
