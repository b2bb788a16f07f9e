//! The ONNX side of DeepLabV3 fine-tuning (`freespace train --arch deeplabv3-ade`): reads the
//! weights of `deeplabv3_mnv2_ade20k.onnx` into the named f32 tensors of
//! [`freespace_train::deeplab`], and exports trained weights by rewriting that same graph, so
//! ONNX Runtime runs exactly the trained architecture.
//!
//! Reading: `DequantizeLinear` weights are folded to float (`(q − zero_point) · scale`, per axis
//! when the scale is a vector — [`OnnxModel::fold_dequantize_linear`]), tf2onnx's space-to-batch
//! chains become dilated `Conv`s ([`fold_space_to_batch_convs`]), then each convolution of
//! [`deeplab::convs`] ([`freespace_train::deeplab::ConvSpec`]) is matched to the graph's `Conv` with the same signature (output/input
//! channels, kernel, stride, dilation, groups, symmetric padding `dilation·(k−1)/2`), in graph
//! order among equal signatures. A per-channel `Mul` + `Add` right after a convolution (the
//! batch norm tf2onnx left unfolded after the dilated depth-wise convs) is folded into its
//! weight and bias. The ONNX Runtime parity test checks the mapping end to end.
//!
//! Export: the same edits, the matched convolutions' initializers replaced by the trained
//! tensors (new names `trained/<param>`; the folded `Mul`/`Add` removed), the classifier's
//! 151 logits grouped by `Gather` + `ReduceLogSumExp` into `[not free, free]` at stride 4
//! (`[1, 2, (S−1)/4+1, (S−1)/4+1]`, manifest `grid = "align_corners"`: the labeller places and
//! resamples those cells as the graph's final `Resize` did, so the 151 × S² upsampling is not
//! computed), and the size-dependent constants (input dims, the image-pooling `AveragePool`
//! kernel, the `Resize` sizes) set for the export size. Works on the original file and on the
//! `models import`ed one (already float, dilated, final `Resize` stripped).

use std::collections::{HashMap, HashSet};
use std::path::Path;

use freespace_labeller::models::manifest::{
    Activation, ColorRange, Fit, InputSpec, Layout, LogitGrid, Role, SegmenterSpec,
    SemanticPriorSpec, SizePolicy,
};
use freespace_labeller::models::Manifest;
use freespace_train::deeplab::{self, DeeplabConfig};

use crate::builder::{attribute, Attr};
use crate::proto::NodeProto;
use crate::rewrite::fold_space_to_batch_convs;
use crate::{
    data_type, f32_tensor, i64_tensor, tensor_f32s, tensor_i64s, value_info, Dim, OnnxError,
    OnnxModel,
};

/// Named f32 tensors `(name, shape, values)`, as `freespace_train` takes them.
pub type Host = Vec<(String, Vec<usize>, Vec<f32>)>;

/// The graph after the reading edits, with where each network convolution sits in it.
#[derive(Debug, Clone)]
pub struct DeeplabGraph {
    /// The graph with float weights and dilated convolutions.
    pub model: OnnxModel,
    /// Network weights by [`deeplab`] name (`backbone.block7.dw.weight`, …).
    pub tensors: Host,
    /// For each [`ConvSpec::name`]: the index of its `Conv` node in `model`.
    pub nodes: Vec<(String, usize)>,
    /// `(Mul node, Add node)` output names folded into a convolution, by conv name.
    pub folded_affine: Vec<(String, String, String)>,
}

fn invalid(msg: String) -> OnnxError {
    OnnxError::Invalid(msg)
}

fn attr_ints(n: &NodeProto, name: &str) -> Option<Vec<i64>> {
    n.attribute
        .iter()
        .find(|a| a.name == name)
        .map(|a| a.ints.clone())
}

fn attr_int(n: &NodeProto, name: &str) -> Option<i64> {
    n.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}

/// `(cout, cin/group, k, stride, dilation, groups)` of a `Conv` node with float weights, when
/// its padding is the symmetric `dilation·(k−1)/2`.
fn signature(m: &OnnxModel, n: &NodeProto) -> Option<(usize, usize, usize, usize, usize, usize)> {
    let w = m.initializer(n.input.get(1)?)?;
    if w.dims.len() != 4 || w.dims[2] != w.dims[3] {
        return None;
    }
    let k = w.dims[2];
    let one = |v: Option<Vec<i64>>| -> Option<i64> {
        match v {
            None => Some(1),
            Some(v) if v.len() == 2 && v[0] == v[1] => Some(v[0]),
            _ => None,
        }
    };
    let s = one(attr_ints(n, "strides"))?;
    let d = one(attr_ints(n, "dilations"))?;
    let pad = d * (k - 1) / 2;
    let pads = attr_ints(n, "pads").unwrap_or_else(|| vec![0; 4]);
    if pads != vec![pad; 4] {
        return None;
    }
    let g = attr_int(n, "group").unwrap_or(1);
    Some((
        w.dims[0] as usize,
        w.dims[1] as usize,
        k as usize,
        s as usize,
        d as usize,
        g as usize,
    ))
}

/// The consumers of each value.
fn consumers(m: &OnnxModel) -> HashMap<String, Vec<usize>> {
    let mut c: HashMap<String, Vec<usize>> = HashMap::new();
    for (i, n) in m.graph().node.iter().enumerate() {
        for s in &n.input {
            c.entry(s.clone()).or_default().push(i);
        }
    }
    c
}

/// A per-channel `[1, C, 1, 1]` float initializer input of node `i` (the non-`from` input).
fn channel_const(m: &OnnxModel, n: &NodeProto, from: &str, c: usize) -> Option<Vec<f32>> {
    let other = n.input.iter().find(|s| s.as_str() != from)?;
    let t = m.initializer(other)?;
    let v = tensor_f32s(t)?;
    (v.len() == c && n.input.len() == 2).then_some(v)
}

/// Loads `path` (the ADE20K DeepLab graph), applies the reading edits and returns its weights
/// under the [`deeplab`] names.
pub fn read_graph(path: &Path) -> Result<DeeplabGraph, OnnxError> {
    let mut m = OnnxModel::load(path)?;
    m.fold_dequantize_linear()?;
    fold_space_to_batch_convs(&mut m)?;
    let specs = deeplab::convs();
    let g = m.graph();
    let mut used = HashSet::new();
    let mut nodes = Vec::new();
    for c in &specs {
        let want = (c.cout, c.cin, c.k, c.stride, c.dilation, c.groups);
        let found = g.node.iter().enumerate().find(|(i, n)| {
            n.op_type == "Conv" && !used.contains(i) && signature(&m, n) == Some(want)
        });
        let Some((i, _)) = found else {
            return Err(invalid(format!(
                "{}: no Conv with {} → {} channels, kernel {}, stride {}, dilation {}, groups {} \
                 (is this deeplabv3_mnv2_ade20k.onnx?)",
                path.display(),
                c.cin * c.groups,
                c.cout,
                c.k,
                c.stride,
                c.dilation,
                c.groups
            )));
        };
        used.insert(i);
        nodes.push((c.name.clone(), i));
    }
    let cons = consumers(&m);
    let mut tensors = Vec::new();
    let mut folded_affine = Vec::new();
    for (c, (name, i)) in specs.iter().zip(&nodes) {
        let n = &g.node[*i];
        let w = m
            .initializer(&n.input[1])
            .and_then(tensor_f32s)
            .ok_or_else(|| {
                invalid(format!(
                    "{name}: weight {} is not a float initializer",
                    n.input[1]
                ))
            })?;
        let mut b = match n.input.get(2).filter(|s| !s.is_empty()) {
            Some(bn) => m
                .initializer(bn)
                .and_then(tensor_f32s)
                .ok_or_else(|| invalid(format!("{name}: bias {bn} is not a float initializer")))?,
            None => vec![0.0; c.cout],
        };
        let mut w = w;
        // A per-channel Mul then Add as the only consumers: fold them in.
        let out = &n.output[0];
        let only = |v: &str| match cons.get(v).map(Vec::as_slice) {
            Some([j]) => Some(*j),
            _ => None,
        };
        if let Some(mi) = only(out).filter(|&j| g.node[j].op_type == "Mul") {
            let mn = &g.node[mi];
            if let (Some(s), Some(ai)) = (
                channel_const(&m, mn, out, c.cout),
                only(&mn.output[0]).filter(|&j| g.node[j].op_type == "Add"),
            ) {
                let an = &g.node[ai];
                if let Some(a) = channel_const(&m, an, &mn.output[0], c.cout) {
                    let per = w.len() / c.cout;
                    for (o, sv) in s.iter().enumerate() {
                        for v in &mut w[o * per..(o + 1) * per] {
                            *v *= sv;
                        }
                        b[o] = b[o] * sv + a[o];
                    }
                    folded_affine.push((name.clone(), mn.output[0].clone(), an.output[0].clone()));
                }
            }
        }
        tensors.push((format!("{name}.weight"), c.weight_shape(), w));
        tensors.push((format!("{name}.bias"), vec![c.cout], b));
    }
    Ok(DeeplabGraph {
        model: m,
        tensors,
        nodes,
        folded_affine,
    })
}

/// A size edit of node `.0`: a new `kernel_shape`, and/or input slot `.2.0` set to the
/// initializer named `.2.1`.
type SizeEdit = (usize, Option<Vec<i64>>, Option<(usize, String)>);

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum DeeplabExportError {
    /// The base graph could not be read or edited.
    #[error("deeplab export: {0}")]
    Onnx(#[from] OnnxError),
    /// A trained tensor is missing or misshapen.
    #[error("deeplab export: {0}")]
    Weights(String),
    /// The size is not `8k + 1`.
    #[error("deeplab export: {0}")]
    Size(String),
}

/// The base graph `original` rewritten to run the trained weights `host` (every [`deeplab`]
/// parameter) at `size`², output `logits` `[1, 2, q, q]` (0 = not free, 1 = free; `q = (size −
/// 1) / 4 + 1` cells on the `align_corners` grid).
pub fn export(
    original: &Path,
    cfg: &DeeplabConfig,
    host: &[(String, Vec<usize>, Vec<f32>)],
    size: usize,
) -> Result<OnnxModel, DeeplabExportError> {
    export_sized(original, cfg, host, size, size)
}

/// [`export`] at `width × height` (each `8k + 1`): output `[1, 2, qh, qw]`. A landscape size
/// (e.g. 513 × 385 for 4:3 frames) keeps the scale of the 513² model with less padding.
pub fn export_sized(
    original: &Path,
    cfg: &DeeplabConfig,
    host: &[(String, Vec<usize>, Vec<f32>)],
    width: usize,
    height: usize,
) -> Result<OnnxModel, DeeplabExportError> {
    export_sized_at(original, cfg, host, (width, height), OutputStride::Eight)
}

/// [`export_sized`] with the backbone at output stride `os` (sides checked by
/// [`OutputStride::check_side`]).
pub fn export_sized_at(
    original: &Path,
    cfg: &DeeplabConfig,
    host: &[(String, Vec<usize>, Vec<f32>)],
    (width, height): (usize, usize),
    os: OutputStride,
) -> Result<OnnxModel, DeeplabExportError> {
    for size in [width, height] {
        deeplab::check_size(size).map_err(|e| DeeplabExportError::Size(e.to_string()))?;
        os.check_side(size)?;
    }
    cfg.validate()
        .map_err(|e| DeeplabExportError::Weights(e.to_string()))?;
    let dg = read_graph(original)?;
    let mut m = dg.model;
    let by: HashMap<&str, (&Vec<usize>, &Vec<f32>)> =
        host.iter().map(|(n, s, d)| (n.as_str(), (s, d))).collect();
    let specs = deeplab::convs();
    // 1. Trained weights under new names.
    for (c, (name, i)) in specs.iter().zip(&dg.nodes) {
        for (suffix, shape) in [("weight", c.weight_shape()), ("bias", vec![c.cout])] {
            let key = format!("{name}.{suffix}");
            let (s, d) = by
                .get(key.as_str())
                .ok_or_else(|| DeeplabExportError::Weights(format!("missing {key}")))?;
            if **s != shape {
                return Err(DeeplabExportError::Weights(format!(
                    "{key} has shape {s:?}, expected {shape:?}"
                )));
            }
            let dims: Vec<i64> = s.iter().map(|&v| v as i64).collect();
            let tname = format!("trained/{key}");
            let g = m.graph_mut();
            g.initializer.push(f32_tensor(&tname, &dims, d));
            let n = &mut g.node[*i];
            let slot = if suffix == "weight" { 1 } else { 2 };
            if n.input.len() <= slot {
                n.input.resize(slot + 1, String::new());
            }
            n.input[slot] = tname;
        }
    }
    // The strides and dilations, while the node indices still hold.
    set_output_stride(&mut m, &dg.nodes, os);
    // 2. The folded Mul/Add: their consumers read the convolution directly.
    let conv_out: HashMap<&str, String> = dg
        .nodes
        .iter()
        .map(|(n, i)| (n.as_str(), m.graph().node[*i].output[0].clone()))
        .collect();
    let mut drop_outs: HashSet<String> = HashSet::new();
    let mut renames: HashMap<String, String> = HashMap::new();
    for (name, mul, add) in &dg.folded_affine {
        renames.insert(add.clone(), conv_out[name.as_str()].clone());
        drop_outs.insert(mul.clone());
        drop_outs.insert(add.clone());
    }
    {
        let g = m.graph_mut();
        g.node
            .retain(|n| !n.output.iter().any(|o| drop_outs.contains(o)));
        for n in g.node.iter_mut() {
            for s in n.input.iter_mut() {
                if let Some(r) = renames.get(s) {
                    *s = r.clone();
                }
            }
        }
    }
    // 3. The head: grouped log-sum-exp of the classifier's logits at stride 4.
    let cls_old = conv_out["classifier"].clone();
    let cls = "head/ade_logits".to_string();
    let (qw, qh) = (deeplab::logit_size(width) as i64, deeplab::logit_size(height) as i64);
    let free: Vec<i64> = cfg.free_classes.iter().map(|&c| c as i64).collect();
    let other: Vec<i64> = (0..deeplab::NUM_CLASSES as i64)
        .filter(|c| !free.contains(c))
        .collect();
    {
        let g = m.graph_mut();
        // The classifier's output under a fresh name (it is `logits` in an imported graph).
        for n in g.node.iter_mut() {
            for v in n.input.iter_mut().chain(n.output.iter_mut()) {
                if *v == cls_old {
                    *v = cls.clone();
                }
            }
        }
        g.output.clear();
        g.initializer
            .push(i64_tensor("head/free_classes", &[free.len() as i64], &free));
        g.initializer.push(i64_tensor(
            "head/other_classes",
            &[other.len() as i64],
            &other,
        ));
        let node =
            |op: &str, name: &str, ins: &[&str], out: &str, attrs: Vec<(&str, Attr)>| NodeProto {
                op_type: op.into(),
                name: name.into(),
                input: ins.iter().map(|v| v.to_string()).collect(),
                output: vec![out.into()],
                attribute: attrs.into_iter().map(|(k, v)| attribute(k, v)).collect(),
                ..Default::default()
            };
        let lse = || vec![("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))];
        g.node.push(node(
            "Gather",
            "head/gather_free",
            &[&cls, "head/free_classes"],
            "head/free_logits",
            vec![("axis", Attr::Int(1))],
        ));
        g.node.push(node(
            "Gather",
            "head/gather_other",
            &[&cls, "head/other_classes"],
            "head/other_logits",
            vec![("axis", Attr::Int(1))],
        ));
        g.node.push(node(
            "ReduceLogSumExp",
            "head/lse_free",
            &["head/free_logits"],
            "head/free",
            lse(),
        ));
        g.node.push(node(
            "ReduceLogSumExp",
            "head/lse_other",
            &["head/other_logits"],
            "head/not_free",
            lse(),
        ));
        g.node.push(node(
            "Concat",
            "head/concat",
            &["head/not_free", "head/free"],
            "logits",
            vec![("axis", Attr::Int(1))],
        ));
        g.output.push(value_info(
            "logits",
            data_type::FLOAT,
            &[Dim::Fixed(1), Dim::Fixed(2), Dim::Fixed(qh), Dim::Fixed(qw)],
        ));
    }
    m.prune();
    // 4. Size-dependent constants.
    set_size(&mut m, width, height, os)?;
    Ok(m)
}

/// The DeepLab backbone's output stride.
///
/// The published graph runs at 8: blocks 7–16 dilated (rates 2 and 4) at 1/8 of the input.
/// At 16, block 6 strides again and the rates halve (1 and 2), so blocks 7–16, where most of
/// the work is, run on a quarter of the cells; the decoder still works at stride 4. DeepLabV3
/// models are commonly trained at 16 and evaluated at 8, so 16 keeps their features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OutputStride {
    /// As published (default).
    #[default]
    Eight,
    /// About 1.8× faster at the same input size (measured at 257²).
    Sixteen,
}

impl OutputStride {
    /// The stride in pixels.
    pub fn pixels(self) -> usize {
        match self {
            Self::Eight => 8,
            Self::Sixteen => 16,
        }
    }

    /// Checks an input side: `8k + 1` at stride 8, `16k + 1` at stride 16 (so every
    /// align-corners resize lands on the cells), at least 33.
    pub fn check_side(self, side: usize) -> Result<(), DeeplabExportError> {
        let p = self.pixels();
        if side < 33 || !(side - 1).is_multiple_of(p) {
            return Err(DeeplabExportError::Size(format!(
                "at output stride {p} a side must be {p}k + 1 and at least 33 (e.g. {}); got {side}",
                if p == 8 { "225, 257, 321, 513" } else { "225, 257, 289, 321" }
            )));
        }
        Ok(())
    }
}

/// Rewrites the backbone convolutions (`nodes`, as [`read_graph`] matched them) for `os`.
fn set_output_stride(m: &mut OnnxModel, nodes: &[(String, usize)], os: OutputStride) {
    if os == OutputStride::Eight {
        return;
    }
    let g = m.graph_mut();
    for (name, i) in nodes {
        let Some(block) = name
            .strip_prefix("backbone.block")
            .and_then(|r| r.strip_suffix(".dw"))
            .and_then(|b| b.parse::<usize>().ok())
        else {
            continue;
        };
        let (stride, dilation) = match block {
            6 => (2, 1),
            7..=13 => (1, 1),
            14..=16 => (1, 2),
            _ => continue,
        };
        let n = &mut g.node[*i];
        n.attribute
            .retain(|a| !matches!(a.name.as_str(), "strides" | "dilations" | "pads" | "auto_pad"));
        n.attribute.push(attribute("strides", Attr::Ints(vec![stride, stride])));
        n.attribute.push(attribute("dilations", Attr::Ints(vec![dilation, dilation])));
        n.attribute.push(attribute("pads", Attr::Ints(vec![dilation; 4])));
    }
}

/// Sets the size-dependent constants of a DeepLab graph for a `width`×`height` input at
/// output stride `os`: the input dims, the image-pooling `AveragePool` kernel and the
/// `Resize` sizes (sides checked by [`OutputStride::check_side`]).
fn set_size(
    m: &mut OnnxModel,
    width: usize,
    height: usize,
    os: OutputStride,
) -> Result<(), DeeplabExportError> {
    let (qh, qw) = (
        deeplab::logit_size(height) as i64,
        deeplab::logit_size(width) as i64,
    );
    let p = os.pixels();
    let (fh, fw) = (((height - 1) / p + 1) as i64, ((width - 1) / p + 1) as i64);
    m.set_input_dims(
        "image",
        &[
            Dim::Fixed(1),
            Dim::Fixed(3),
            Dim::Fixed(height as i64),
            Dim::Fixed(width as i64),
        ],
    )?;
    m.clear_value_info();
    let mut new_inits = Vec::new();
    let g = m.graph();
    let mut edits: Vec<SizeEdit> = Vec::new();
    for (i, n) in g.node.iter().enumerate() {
        match n.op_type.as_str() {
            "AveragePool" => {
                let k = attr_ints(n, "kernel_shape").unwrap_or_default();
                if k.len() == 2 && k[0] == k[1] && k[0] > 1 {
                    edits.push((i, Some(vec![fh, fw]), None));
                }
            }
            "Resize" => {
                let sizes = n
                    .input
                    .get(3)
                    .filter(|v| !v.is_empty())
                    .and_then(|v| m.initializer(v))
                    .and_then(tensor_i64s);
                let scales = n
                    .input
                    .get(2)
                    .filter(|v| !v.is_empty())
                    .and_then(|v| m.initializer(v))
                    .and_then(tensor_f32s);
                if let Some(sz) = sizes.filter(|v| v.len() == 4) {
                    // The decoder's 65 → 129 upsampling.
                    let name = format!("size{width}x{height}/{}", n.name);
                    new_inits.push(i64_tensor(&name, &[4], &[sz[0], sz[1], qh, qw]));
                    edits.push((i, None, Some((3, name))));
                } else if scales.is_some_and(|v| v.len() == 4 && (v[2] != 1.0 || v[3] != 1.0)) {
                    // Image pooling's 1 → feature-size broadcast (the identity resize of the
                    // low-level branch has scales of one and stays).
                    let name = format!("size{width}x{height}/{}", n.name);
                    new_inits.push(f32_tensor(&name, &[4], &[1.0, 1.0, fh as f32, fw as f32]));
                    edits.push((i, None, Some((2, name))));
                }
            }
            _ => {}
        }
    }
    let g = m.graph_mut();
    g.initializer.extend(new_inits);
    for (i, ks, inp) in edits {
        let n = &mut g.node[i];
        if let Some(ks) = ks {
            n.attribute.retain(|a| a.name != "kernel_shape");
            n.attribute.push(attribute("kernel_shape", Attr::Ints(ks)));
        }
        if let Some((slot, name)) = inp {
            n.input[slot] = name;
        }
    }
    m.prune();
    Ok(())
}

/// The `models import`ed ADE20K DeepLab prior `original` (final `Resize` stripped: `logits`
/// `[1,151,q,q]`, `features`) with its outputs unchanged, rewritten to run at output stride `os` on its `size`² input: the
/// same semantic prior at about half the cost (hospital labeller with it: 0.838 on all 65, as
/// with the published stride 8).
pub fn rewrite_output_stride(
    original: &Path,
    size: usize,
    os: OutputStride,
) -> Result<OnnxModel, DeeplabExportError> {
    os.check_side(size)?;
    let dg = read_graph(original)?;
    let mut m = dg.model;
    set_output_stride(&mut m, &dg.nodes, os);
    set_size(&mut m, size, size, os)?;
    Ok(m)
}

/// The ADE20K DeepLab graph `original` (weights unchanged) rewritten as a features model for
/// a `width`×`height` input (each side `8k + 1`): its one output `features` is the decoder's
/// feature map after ReLU, before the classifier (`[1, 256, (h − 1)/4 + 1, (w − 1)/4 + 1]`), as
/// `deeplabv3_ade20k_features` is at 513². A frozen-head student at a smaller size runs DeepLab
/// on fewer pixels (4× fewer at 257²), and a 4:3 input does not compute letterbox padding.
pub fn export_features(
    original: &Path,
    (width, height): (usize, usize),
    os: OutputStride,
) -> Result<OnnxModel, DeeplabExportError> {
    for side in [width, height] {
        os.check_side(side)?;
    }
    let dg = read_graph(original)?;
    let mut m = dg.model;
    let cls = dg
        .nodes
        .iter()
        .find(|(n, _)| n == "classifier")
        .map(|&(_, i)| i)
        .ok_or_else(|| DeeplabExportError::Weights("no classifier convolution".into()))?;
    let feat = m.graph().node[cls].input[0].clone();
    let cin = deeplab::convs()
        .iter()
        .find(|c| c.name == "classifier")
        .map(|c| c.cin * c.groups)
        .unwrap_or(256) as i64;
    {
        let g = m.graph_mut();
        g.output.clear();
        if feat != "features" {
            g.node.push(NodeProto {
                op_type: "Identity".into(),
                name: "features/identity".into(),
                input: vec![feat],
                output: vec!["features".into()],
                ..Default::default()
            });
        }
        g.output.push(value_info(
            "features",
            data_type::FLOAT,
            &[
                Dim::Fixed(1),
                Dim::Fixed(cin),
                Dim::Param("h".into()),
                Dim::Param("w".into()),
            ],
        ));
    }
    set_output_stride(&mut m, &dg.nodes, os);
    m.prune();
    set_size(&mut m, width, height, os)?;
    Ok(m)
}

/// The manifest of an exported fine-tuned DeepLab: letterbox at `size`², symmetric range, grey
/// padding (as the ADE20K prior), `logits` `[1,2,q,q]` at stride 4 on the `align_corners` grid,
/// free class 1.
pub fn manifest(file: &str, size: usize) -> Manifest {
    Manifest {
        role: Role::Segmenter,
        file: file.into(),
        name: Some("freespace_deeplabv3_ade".into()),
        description: format!(
            "DeepLabV3-MobileNetV2 ADE20K fine-tuned on free-space masks (freespace train --arch deeplabv3-ade), {size}x{size} letterbox"
        ),
        source: "fine-tuned from TF Hub lite-model/deeplabv3-mobilenetv2-ade20k/1 (Apache-2.0)".into(),
        input: InputSpec {
            name: "image".into(),
            layout: Layout::Nchw,
            range: ColorRange::Symmetric,
            mean: None,
            std: None,
            size: SizePolicy::Fixed { width: size as u32, height: size as u32 },
            fit: Fit::Letterbox,
            pad: Some([127.5, 127.5, 127.5]),
        },
        depth: None,
        features: None,
        segmenter: Some(SegmenterSpec {
            grid: LogitGrid::AlignCorners,
            activation: Activation::Softmax,
            ..SegmenterSpec::new("logits", 1, 4)
        }),
        semantic_prior: None,
    }
}

/// The ADE20K DeepLab semantic prior of folder `prior_dir` rewritten to run at `width ×
/// height` (each `8k + 1`) with its own weights, and the semantic-prior manifest of the result
/// (file `file`): the walkable-ground logits grouped by log-sum-exp into `[other, walkable]`
/// (`floor_classes = [1]`, 2 classes), whose soft-max is exactly the prior's sum of the
/// walkable classes' probabilities; the same input range, letterbox and `align_corners` grid.
/// `models install` writes the faster prior of the policy's realtime profile with it.
pub fn export_prior(
    prior_dir: &Path,
    width: usize,
    height: usize,
    os: OutputStride,
    file: &str,
) -> Result<(OnnxModel, Manifest), DeeplabExportError> {
    let base = open_base(prior_dir).map_err(|e| DeeplabExportError::Onnx(OnnxError::Invalid(e)))?;
    let prior = Manifest::load(prior_dir)
        .map_err(|e| DeeplabExportError::Weights(e.to_string()))?;
    let cfg = DeeplabConfig::new(base.free_classes.clone());
    let m = export_sized_at(&base.onnx, &cfg, &base.tensors, (width, height), os)?;
    let folder = prior_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("deeplabv3_ade20k");
    let manifest = Manifest {
        role: Role::SemanticPrior,
        file: file.into(),
        name: None,
        description: format!(
            "{folder} at {width}x{height} letterbox, backbone output stride {} (same weights; the walkable classes {:?} grouped by log-sum-exp into [other, walkable] logits [1,2,{},{}], stride 4, align_corners)",
            os.pixels(),
            base.free_classes,
            deeplab::logit_size(height),
            deeplab::logit_size(width)
        ),
        source: format!("derived from ../{folder} by `freespace models install`"),
        input: InputSpec {
            size: SizePolicy::Fixed {
                width: width as u32,
                height: height as u32,
            },
            fit: Fit::Letterbox,
            ..prior.input.clone()
        },
        depth: None,
        features: None,
        segmenter: None,
        semantic_prior: Some(SemanticPriorSpec {
            output: "logits".into(),
            floor_classes: vec![1],
            activation: Activation::Softmax,
            num_classes: Some(2),
            grid: LogitGrid::AlignCorners,
        }),
    };
    Ok((m, manifest))
}

/// The ADE20K DeepLab semantic prior of folder `prior_dir` as a free-space segmenter at `width ×
/// height` (each `8k + 1`, or `16k + 1` at output stride 16) with its own weights, no training:
/// the graph of [`export_prior`] (walkable classes grouped by log-sum-exp into `[other,
/// walkable]` logits at stride 4, so its soft-max is the prior's summed walkable probability) and
/// a segmenter manifest named `name` over file `file` (free class 1, `align_corners` grid, the
/// prior's input range and padding, letterboxed). `models install` writes the fast default
/// segmenter with it (`freespace_labeller::policy::fast_segmenter_folder`).
pub fn export_walkable_segmenter(
    prior_dir: &Path,
    (width, height): (usize, usize),
    os: OutputStride,
    name: &str,
    file: &str,
) -> Result<(OnnxModel, Manifest), DeeplabExportError> {
    let (m, prior) = export_prior(prior_dir, width, height, os, file)?;
    let folder = prior_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("deeplabv3_ade20k");
    // The classes `export_prior` grouped (as `open_base` reads them).
    let classes = Manifest::load(prior_dir)
        .ok()
        .and_then(|p| p.semantic_prior.map(|s| s.floor_classes))
        .unwrap_or_else(|| freespace_labeller::models::manifest::presets::ADE20K_WALKABLE.to_vec());
    let manifest = Manifest {
        role: Role::Segmenter,
        file: file.into(),
        name: Some(name.into()),
        description: format!(
            "{folder}'s walkable-ground classes {classes:?} as a free-space segmenter at {width}x{height} letterbox, backbone output stride {}, same weights (no training: replace it with `freespace train`); logits [1,2,{},{}] = [other, walkable], stride 4, align_corners",
            os.pixels(),
            deeplab::logit_size(height),
            deeplab::logit_size(width)
        ),
        source: prior.source.clone(),
        input: prior.input.clone(),
        depth: None,
        features: None,
        segmenter: Some(SegmenterSpec {
            grid: LogitGrid::AlignCorners,
            activation: Activation::Softmax,
            ..SegmenterSpec::new("logits", 1, 4)
        }),
        semantic_prior: None,
    };
    Ok((m, manifest))
}

/// The fine-tuning start point `freespace train --arch deeplabv3-ade` reads from a model folder
/// (the `deeplabv3_ade20k` semantic prior that `models import` writes, or any folder whose
/// manifest points at the ADE20K DeepLab graph).
#[derive(Debug, Clone)]
pub struct DeeplabBase {
    /// The ONNX file (the export rewrites it again).
    pub onnx: std::path::PathBuf,
    /// The walkable-ground classes: the manifest's `semantic_prior.floor_classes`, else
    /// `presets::ADE20K_WALKABLE`.
    pub free_classes: Vec<usize>,
    /// The network weights under the [`deeplab`] names.
    pub tensors: Host,
}

/// Opens a base model folder and reads its weights: every check (manifest, file, graph layout)
/// before any photo is read, each failure one line naming the folder or file.
pub fn open_base(dir: &Path) -> Result<DeeplabBase, String> {
    let manifest = Manifest::load(dir).map_err(|e| {
        format!(
            "deeplab base model {}: {e} (run `freespace models import --from ../shared/models`, or name the folder with --base)",
            dir.display()
        )
    })?;
    let onnx = manifest.model_file(dir);
    let free_classes = manifest
        .semantic_prior
        .as_ref()
        .map(|s| s.floor_classes.clone())
        .unwrap_or_else(|| freespace_labeller::models::manifest::presets::ADE20K_WALKABLE.to_vec());
    let g = read_graph(&onnx).map_err(|e| format!("deeplab base model {}: {e}", onnx.display()))?;
    Ok(DeeplabBase {
        onnx,
        free_classes,
        tensors: g.tensors,
    })
}

/// Exports trained weights as a segmenter folder: `out` (the `.onnx` file) and its
/// `manifest.toml` beside it; returns the manifest's path.
pub fn export_folder(
    base: &DeeplabBase,
    cfg: &DeeplabConfig,
    host: &[(String, Vec<usize>, Vec<f32>)],
    size: usize,
    out: &Path,
) -> Result<std::path::PathBuf, DeeplabExportError> {
    let m = export(&base.onnx, cfg, host, size)?;
    m.save(out)?;
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let file = out
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("model.onnx");
    manifest(file, size).save(dir).map_err(|e| {
        DeeplabExportError::Weights(format!("writing the manifest in {}: {e}", dir.display()))
    })
}
