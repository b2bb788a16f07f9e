//! Graph rewrites that keep a model's numbers and make it faster to run or to read out (used by
//! `models import`, see [`super::import`]).

use std::collections::HashMap;

use crate::builder::{attribute, Attr};
use crate::proto::{AttributeProto, NodeProto};
use crate::{data_type, tensor_f32s, tensor_i64s, Dim, OnnxError, OnnxModel};

/// What [`strip_output_resize`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StrippedResize {
    /// The value that now feeds the output (renamed to the output's name).
    pub exposed: String,
    /// `Resize` nodes removed (the final one and identity ones before it).
    pub removed_nodes: usize,
}

fn is_resize(m: &OnnxModel, value: &str) -> bool {
    m.producer(value).is_some_and(|n| n.op_type == "Resize")
}

/// `true` when a `Resize` node's `scales` input is an initializer of ones (a no-op that
/// tf2onnx leaves before an explicit-size resize).
fn is_identity_resize(m: &OnnxModel, value: &str) -> bool {
    let Some(n) = m.producer(value).filter(|n| n.op_type == "Resize") else {
        return false;
    };
    let has_sizes = n.input.get(3).is_some_and(|s| !s.is_empty());
    let scales = n
        .input
        .get(2)
        .and_then(|s| m.initializer(s))
        .and_then(tensor_f32s);
    !has_sizes && scales.is_some_and(|s| !s.is_empty() && s.iter().all(|&v| v == 1.0))
}

/// Removes the `Resize` that produces graph output `output` (and identity `Resize` nodes right
/// before it) and makes the resize's input the output, under the same name, with dims
/// `[1, channels, h, w]` (`h`, `w` symbolic). Returns `None` when `output` is not produced by a
/// `Resize` (e.g. already stripped), so the edit is idempotent.
pub fn strip_output_resize(
    m: &mut OnnxModel,
    output: &str,
    channels: i64,
) -> Result<Option<StrippedResize>, OnnxError> {
    if !m.outputs().iter().any(|o| o.name == output) {
        let outs: Vec<String> = m.outputs().into_iter().map(|o| o.name).collect();
        return Err(OnnxError::Invalid(format!(
            "'{output}' is not a graph output; outputs: {}",
            outs.join(", ")
        )));
    }
    if !is_resize(m, output) {
        return Ok(None);
    }
    let mut value = output.to_string();
    let mut removed = 0;
    loop {
        let Some(src) = m
            .producer(&value)
            .and_then(|n| n.input.first())
            .filter(|s| !s.is_empty())
            .cloned()
        else {
            return Err(OnnxError::Invalid(format!(
                "the Resize producing '{value}' has no data input"
            )));
        };
        removed += 1;
        value = src;
        if !is_identity_resize(m, &value) {
            break;
        }
    }
    if m.graph().input.iter().any(|i| i.name == value) {
        return Err(OnnxError::Invalid(format!(
            "'{output}' is a resized graph input; nothing to strip"
        )));
    }
    if m.outputs().iter().any(|o| o.name == value) {
        return Err(OnnxError::Invalid(format!(
            "'{value}' (before the Resize producing '{output}') is already a graph output"
        )));
    }
    // Expose the value, drop the old output, prune the resize chain, then rename.
    let dims = [
        Dim::Fixed(1),
        Dim::Fixed(channels),
        Dim::param("logits_h"),
        Dim::param("logits_w"),
    ];
    m.add_output(&value, data_type::FLOAT, &dims)?;
    let order: Vec<String> = m.outputs().into_iter().map(|o| o.name).collect();
    let kept: Vec<String> = order.iter().filter(|n| *n != output).cloned().collect();
    let refs: Vec<&str> = kept.iter().map(String::as_str).collect();
    m.keep_outputs(&refs)?;
    m.prune();
    if used_by_a_node(m, output) {
        return Err(OnnxError::Invalid(format!(
            "'{output}' is still used inside the graph after removing its Resize"
        )));
    }
    let g = m.graph_mut();
    for n in g.node.iter_mut() {
        for s in n.input.iter_mut().chain(n.output.iter_mut()) {
            if *s == value {
                *s = output.to_string();
            }
        }
    }
    for v in g.value_info.iter_mut().chain(g.output.iter_mut()) {
        if v.name == value {
            v.name = output.to_string();
        }
    }
    // Keep the original output order.
    let g = m.graph_mut();
    g.output.sort_by_key(|o| {
        order
            .iter()
            .position(|n| *n == o.name)
            .unwrap_or(usize::MAX)
    });
    Ok(Some(StrippedResize {
        exposed: value,
        removed_nodes: removed,
    }))
}

fn used_by_a_node(m: &OnnxModel, name: &str) -> bool {
    m.graph()
        .node
        .iter()
        .any(|n| n.input.iter().chain(n.output.iter()).any(|s| s == name))
}

fn attr<'a>(n: &'a NodeProto, name: &str) -> Option<&'a AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn attr_ints(n: &NodeProto, name: &str) -> Option<Vec<i64>> {
    attr(n, name).map(|a| a.ints.clone())
}

fn attr_str(n: &NodeProto, name: &str) -> Option<String> {
    attr(n, name).map(|a| String::from_utf8_lossy(&a.s).into_owned())
}

/// One matched space-to-batch chain: node indices and the new convolution's parameters.
struct Chain {
    /// Pad, Reshape, SpaceToDepth, Transpose, Transpose, DepthToSpace, Slice, Reshape.
    remove: [usize; 8],
    conv: usize,
    input: String,
    output: String,
    block: i64,
    pads: [i64; 4],
}

/// Replaces every dilated convolution that tf2onnx exported from TensorFlow's space-to-batch
/// form — `X [1,C,H,W] → Pad (H/W only, zeros) → Reshape [C,1,Hp,Wp] → SpaceToDepth(b) →
/// Transpose [1,0,2,3] → Conv (stride 1, no padding, dilation 1) → Transpose [1,0,2,3] →
/// DepthToSpace(b, DCR) → Slice (starts 0 on H/W) → Reshape [1,C,H,W]` — by one `Conv` on `X`
/// with `dilations = [b, b]` and the same top/left padding. Each phase of the blocked tensor is
/// one dilation offset, so the result is identical. Returns how many chains were replaced; a
/// chain that does not match exactly (other consumers, other attributes) is left alone.
pub fn fold_space_to_batch_convs(m: &mut OnnxModel) -> Result<usize, OnnxError> {
    let chains = find_chains(m);
    if chains.is_empty() {
        return Ok(0);
    }
    let g = m.graph_mut();
    let mut drop = vec![false; g.node.len()];
    for c in &chains {
        let k = &mut g.node[c.conv];
        let keep: Vec<AttributeProto> = k
            .attribute
            .iter()
            .filter(|a| {
                !matches!(
                    a.name.as_str(),
                    "dilations" | "pads" | "strides" | "auto_pad"
                )
            })
            .cloned()
            .collect();
        k.attribute = keep;
        k.attribute
            .push(attribute("dilations", Attr::Ints(vec![c.block, c.block])));
        k.attribute
            .push(attribute("strides", Attr::Ints(vec![1, 1])));
        k.attribute
            .push(attribute("pads", Attr::Ints(c.pads.to_vec())));
        if let Some(first) = k.input.first_mut() {
            *first = c.input.clone();
        }
        k.output = vec![c.output.clone()];
        for &i in &c.remove {
            drop[i] = true;
        }
    }
    let mut idx = 0;
    g.node.retain(|_| {
        let d = drop[idx];
        idx += 1;
        !d
    });
    m.prune();
    Ok(chains.len())
}

fn find_chains(m: &OnnxModel) -> Vec<Chain> {
    let g = m.graph();
    let mut producer: HashMap<&str, usize> = HashMap::new();
    let mut consumers: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, n) in g.node.iter().enumerate() {
        for o in &n.output {
            producer.insert(o.as_str(), i);
        }
        for s in &n.input {
            consumers.entry(s.as_str()).or_default().push(i);
        }
    }
    let outputs: Vec<&str> = g.output.iter().map(|o| o.name.as_str()).collect();
    // The single node consuming `v` (and `v` is no graph output).
    let only = |v: &str| -> Option<usize> {
        match consumers.get(v).map(Vec::as_slice) {
            Some([i]) if !outputs.contains(&v) => Some(*i),
            _ => None,
        }
    };
    let out0 = |i: usize| g.node[i].output.first().map(String::as_str).unwrap_or("");
    let in_at = |i: usize, k: usize| g.node[i].input.get(k).map(String::as_str).unwrap_or("");
    let ints_init = |name: &str| m.initializer(name).and_then(tensor_i64s);
    let is = |i: usize, op: &str| g.node[i].op_type == op && g.node[i].domain.is_empty();
    let perm_swap =
        |i: usize| is(i, "Transpose") && attr_ints(&g.node[i], "perm") == Some(vec![1, 0, 2, 3]);
    let mut chains = Vec::new();
    for (s, node) in g.node.iter().enumerate() {
        if !is(s, "SpaceToDepth") {
            continue;
        }
        let found = (|| -> Option<Chain> {
            let b = attr(node, "blocksize")?.i;
            let r = *producer.get(in_at(s, 0))?;
            let shape = ints_init(in_at(r, 1))?;
            if !is(r, "Reshape") || shape.len() != 4 || shape[1] != 1 || only(out0(r))? != s {
                return None;
            }
            let p = *producer.get(in_at(r, 0))?;
            if !is(p, "Pad") || only(out0(p))? != r {
                return None;
            }
            let mode = attr_str(&g.node[p], "mode").unwrap_or_else(|| "constant".into());
            let pads = ints_init(in_at(p, 1))?;
            let zero_value = match g.node[p].input.get(2).filter(|v| !v.is_empty()) {
                None => true,
                Some(v) => m
                    .initializer(v)
                    .and_then(tensor_f32s)
                    .is_some_and(|x| x.iter().all(|&x| x == 0.0)),
            };
            if mode != "constant" || !zero_value || pads.len() != 8 || g.node[p].input.len() > 3 {
                return None;
            }
            if pads[0] != 0 || pads[1] != 0 || pads[4] != 0 || pads[5] != 0 {
                return None;
            }
            let (top, left, bottom, right) = (pads[2], pads[3], pads[6], pads[7]);
            let (hp, wp) = (shape[2], shape[3]);
            let (h, w) = (hp - top - bottom, wp - left - right);
            let t1 = only(out0(s))?;
            let k = only(out0(t1))?;
            if !perm_swap(t1) || !is(k, "Conv") {
                return None;
            }
            let kn = &g.node[k];
            let ones = |v: Option<Vec<i64>>| v.is_none_or(|v| v.iter().all(|&x| x == 1));
            let zeros = |v: Option<Vec<i64>>| v.is_none_or(|v| v.iter().all(|&x| x == 0));
            let auto = attr_str(kn, "auto_pad").unwrap_or_else(|| "NOTSET".into());
            let ks = attr_ints(kn, "kernel_shape")?;
            if ks.len() != 2
                || !ones(attr_ints(kn, "strides"))
                || !ones(attr_ints(kn, "dilations"))
                || !zeros(attr_ints(kn, "pads"))
                || auto != "NOTSET"
                || in_at(k, 0) != out0(t1)
            {
                return None;
            }
            let t2 = only(out0(k))?;
            let d = only(out0(t2))?;
            if !perm_swap(t2) || !is(d, "DepthToSpace") {
                return None;
            }
            let dmode = attr_str(&g.node[d], "mode").unwrap_or_else(|| "DCR".into());
            if attr(&g.node[d], "blocksize")?.i != b || dmode != "DCR" {
                return None;
            }
            let l = only(out0(d))?;
            let r2 = only(out0(l))?;
            if !is(l, "Slice") || !is(r2, "Reshape") {
                return None;
            }
            let starts = ints_init(in_at(l, 1))?;
            let ends = ints_init(in_at(l, 2))?;
            let axes = ints_init(in_at(l, 3))?;
            let steps_ok = g.node[l]
                .input
                .get(4)
                .filter(|v| !v.is_empty())
                .is_none_or(|v| ints_init(v).is_some_and(|s| s.iter().all(|&x| x == 1)));
            if starts != [0, 0] || axes != [2, 3] || ends.len() != 2 || !steps_ok {
                return None;
            }
            // The blocked conv's output, re-assembled, then sliced to [0, end).
            let full = |len: i64, kk: i64| len - b * (kk - 1);
            let cut = |len: i64, e: i64| if e < 0 { len + e } else { e.min(len) };
            if b <= 0 || hp % b != 0 || wp % b != 0 {
                return None;
            }
            if cut(full(hp, ks[0]), ends[0]) != h || cut(full(wp, ks[1]), ends[1]) != w {
                return None;
            }
            let final_shape = ints_init(in_at(r2, 1))?;
            if final_shape.len() != 4 || final_shape[2] != h || final_shape[3] != w {
                return None;
            }
            let (pb, pr) = (b * (ks[0] - 1) - top, b * (ks[1] - 1) - left);
            if pb < 0 || pr < 0 || top < 0 || left < 0 {
                return None;
            }
            Some(Chain {
                remove: [p, r, s, t1, t2, d, l, r2],
                conv: k,
                input: in_at(p, 0).to_string(),
                output: out0(r2).to_string(),
                block: b,
                pads: [top, left, pb, pr],
            })
        })();
        if let Some(c) = found {
            chains.push(c);
        }
    }
    chains
}
