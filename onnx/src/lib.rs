//! freespace's ONNX tooling: a small ONNX protobuf editor (this module: load/save, inspect
//! inputs/outputs/values, expose an intermediate tensor as an output, drop outputs, make input
//! dimensions symbolic, prune unused nodes), [`builder::GraphBuilder`] to generate models (test
//! [`fixtures`], exports), and the tools that write model folders for the labeller: graph
//! [`rewrite`]s and [`import`] of the evaluation models, int8 [`quantize`], the
//! [`efficientnet`] builder, the ViT rewrite ([`vit`]), the trained-model [`export`] and
//! `freespace models install` ([`install`]).

pub mod builder;
pub mod deeplab;
pub mod efficientnet;
pub mod export;
pub mod fixtures;
pub mod frozen_head;
pub mod import;
pub mod info;
pub mod install;
pub mod proto;
pub mod quantize;
pub mod rewrite;
pub mod vit;

use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

use prost::Message;
use thiserror::Error;

pub use proto::{data_type, GraphProto, ModelProto, NodeProto, TensorProto, ValueInfoProto};
use proto::{DimValue, Dimension, TensorShapeProto, TensorTypeProto, TypeProto, TypeValue};

/// Errors from reading, editing or writing an ONNX model.
#[derive(Debug, Error)]
pub enum OnnxError {
    /// The file could not be read or written.
    #[error("{op} {path}: {source}")]
    Io {
        /// `read` or `write`.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bytes are not an ONNX `ModelProto`.
    #[error("not a valid ONNX model: {0}")]
    Decode(String),
    /// The model has no graph.
    #[error("the ONNX model has no graph")]
    NoGraph,
    /// A named value is not produced anywhere in the graph.
    #[error("no value named '{name}' in the graph{}", suggest(.candidates))]
    UnknownValue {
        /// The name asked for.
        name: String,
        /// Close names, to help the user.
        candidates: Vec<String>,
    },
    /// A graph input does not exist.
    #[error("the graph has no input '{name}'; inputs: {}", .inputs.join(", "))]
    UnknownInput {
        /// The name asked for.
        name: String,
        /// The graph's inputs.
        inputs: Vec<String>,
    },
    /// An axis is out of range for the input's rank.
    #[error("input '{name}' has rank {rank}; axis {axis} is out of range")]
    BadAxis {
        /// The input.
        name: String,
        /// Its rank.
        rank: usize,
        /// The axis asked for.
        axis: usize,
    },
    /// The edit is inconsistent with the graph.
    #[error("{0}")]
    Invalid(String),
}

fn suggest(c: &[String]) -> String {
    if c.is_empty() {
        String::new()
    } else {
        format!("; similar names: {}", c.join(", "))
    }
}

/// One dimension of a tensor type.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Dim {
    /// A fixed size.
    Fixed(i64),
    /// A symbolic size shared by every dimension with the same name.
    Param(String),
    /// Unknown (neither value nor name).
    Unknown,
}

impl Dim {
    /// A symbolic dimension.
    pub fn param(name: &str) -> Self {
        Dim::Param(name.to_string())
    }
    /// The fixed value, if any.
    pub fn fixed(&self) -> Option<i64> {
        match self {
            Dim::Fixed(v) => Some(*v),
            _ => None,
        }
    }
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Dim::Fixed(v) => write!(f, "{v}"),
            Dim::Param(p) => write!(f, "{p}"),
            Dim::Unknown => write!(f, "?"),
        }
    }
}

/// Formats dims as `[1,3,H,W]`.
pub fn dims_to_string(dims: &[Dim]) -> String {
    let parts: Vec<String> = dims.iter().map(Dim::to_string).collect();
    format!("[{}]", parts.join(","))
}

/// A tensor-typed graph input or output.
#[derive(Debug, Clone, PartialEq)]
pub struct ValueSummary {
    /// Name of the value.
    pub name: String,
    /// Element type ([`data_type`] code); `UNDEFINED` for non-tensors.
    pub elem_type: i32,
    /// Dimensions, `None` when the shape is not recorded.
    pub dims: Option<Vec<Dim>>,
}

impl fmt::Display for ValueSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let shape = self
            .dims
            .as_deref()
            .map_or_else(|| "[?]".to_string(), dims_to_string);
        write!(
            f,
            "{} {}{}",
            self.name,
            data_type::name(self.elem_type),
            shape
        )
    }
}

/// Builds a tensor `TypeProto`.
pub fn tensor_type(elem_type: i32, dims: &[Dim]) -> TypeProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: match d {
                Dim::Fixed(v) => Some(DimValue::DimValue(*v)),
                Dim::Param(p) => Some(DimValue::DimParam(p.clone())),
                Dim::Unknown => None,
            },
            denotation: String::new(),
        })
        .collect();
    TypeProto {
        value: Some(TypeValue::TensorType(TensorTypeProto {
            elem_type,
            shape: Some(TensorShapeProto { dim }),
        })),
        denotation: String::new(),
    }
}

/// Builds a tensor `ValueInfoProto`.
pub fn value_info(name: &str, elem_type: i32, dims: &[Dim]) -> ValueInfoProto {
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(tensor_type(elem_type, dims)),
        doc_string: String::new(),
        metadata_props: Vec::new(),
    }
}

/// The element type and dims of a value info (`UNDEFINED`/`None` when not a tensor).
pub fn summarize(v: &ValueInfoProto) -> ValueSummary {
    let (elem_type, dims) = match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
        Some(TypeValue::TensorType(t)) => (
            t.elem_type,
            t.shape.as_ref().map(|s| {
                s.dim
                    .iter()
                    .map(|d| match &d.value {
                        Some(DimValue::DimValue(v)) => Dim::Fixed(*v),
                        Some(DimValue::DimParam(p)) => Dim::Param(p.clone()),
                        None => Dim::Unknown,
                    })
                    .collect()
            }),
        ),
        _ => (data_type::UNDEFINED, None),
    };
    ValueSummary {
        name: v.name.clone(),
        elem_type,
        dims,
    }
}

/// Counts of what [`OnnxModel::prune`] removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PruneStats {
    /// Nodes removed.
    pub nodes: usize,
    /// Initializers removed.
    pub initializers: usize,
    /// `value_info` entries removed.
    pub value_infos: usize,
    /// Graph inputs removed (ones no kept node reads).
    pub inputs: usize,
}

/// An ONNX model held in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct OnnxModel {
    /// The decoded protobuf; edit it directly for anything the helpers do not cover.
    pub proto: ModelProto,
}

impl OnnxModel {
    /// Decodes a model from protobuf bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, OnnxError> {
        let proto = ModelProto::decode(bytes).map_err(|e| OnnxError::Decode(e.to_string()))?;
        if proto.graph.is_none() {
            return Err(OnnxError::NoGraph);
        }
        Ok(Self { proto })
    }

    /// Reads a model file.
    pub fn load(path: &Path) -> Result<Self, OnnxError> {
        let bytes = std::fs::read(path).map_err(|source| OnnxError::Io {
            op: "read",
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }

    /// Wraps a proto (which must have a graph).
    pub fn from_proto(proto: ModelProto) -> Result<Self, OnnxError> {
        if proto.graph.is_none() {
            return Err(OnnxError::NoGraph);
        }
        Ok(Self { proto })
    }

    /// Encodes the model.
    pub fn to_bytes(&self) -> Vec<u8> {
        self.proto.encode_to_vec()
    }

    /// Writes the model to `path` (through a temporary file, so a failed write leaves no
    /// half-written model), creating parent directories.
    pub fn save(&self, path: &Path) -> Result<(), OnnxError> {
        let io = |source| OnnxError::Io {
            op: "write",
            path: path.to_path_buf(),
            source,
        };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let tmp = path.with_extension("onnx.part");
        std::fs::write(&tmp, self.to_bytes()).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// The graph.
    pub fn graph(&self) -> &GraphProto {
        // `from_bytes`/`from_proto` guarantee a graph; an empty default is returned otherwise.
        static EMPTY: std::sync::OnceLock<GraphProto> = std::sync::OnceLock::new();
        self.proto
            .graph
            .as_ref()
            .unwrap_or_else(|| EMPTY.get_or_init(GraphProto::default))
    }

    /// The graph, mutably.
    pub fn graph_mut(&mut self) -> &mut GraphProto {
        self.proto.graph.get_or_insert_with(GraphProto::default)
    }

    fn initializer_names(&self) -> HashSet<&str> {
        self.graph()
            .initializer
            .iter()
            .map(|t| t.name.as_str())
            .collect()
    }

    /// Graph inputs that are real inputs (not initializers listed as inputs, as old exporters do).
    pub fn inputs(&self) -> Vec<ValueSummary> {
        let inits = self.initializer_names();
        self.graph()
            .input
            .iter()
            .filter(|v| !inits.contains(v.name.as_str()))
            .map(summarize)
            .collect()
    }

    /// Graph outputs.
    pub fn outputs(&self) -> Vec<ValueSummary> {
        self.graph().output.iter().map(summarize).collect()
    }

    /// The default-domain opset version (0 when not declared).
    pub fn opset(&self) -> i64 {
        self.proto
            .opset_import
            .iter()
            .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
            .map_or(0, |o| o.version)
    }

    /// Every value name: graph inputs, initializers and node outputs, in graph order.
    pub fn value_names(&self) -> Vec<String> {
        let g = self.graph();
        let mut seen = HashSet::new();
        let mut names = Vec::new();
        let all = g
            .input
            .iter()
            .map(|v| v.name.as_str())
            .chain(g.initializer.iter().map(|t| t.name.as_str()))
            .chain(
                g.node
                    .iter()
                    .flat_map(|n| n.output.iter().map(String::as_str)),
            );
        for n in all {
            if !n.is_empty() && seen.insert(n) {
                names.push(n.to_string());
            }
        }
        names
    }

    fn has_value(&self, name: &str) -> bool {
        let g = self.graph();
        g.input.iter().any(|v| v.name == name)
            || g.initializer.iter().any(|t| t.name == name)
            || g.node.iter().any(|n| n.output.iter().any(|o| o == name))
    }

    fn unknown_value(&self, name: &str) -> OnnxError {
        let needle = name.rsplit('/').next().unwrap_or(name).to_lowercase();
        let candidates: Vec<String> = self
            .value_names()
            .into_iter()
            .filter(|v| !needle.is_empty() && v.to_lowercase().contains(&needle))
            .take(8)
            .collect();
        OnnxError::UnknownValue {
            name: name.to_string(),
            candidates,
        }
    }

    /// The recorded type of a value (graph input/output or `value_info`).
    pub fn value_type(&self, name: &str) -> Option<ValueSummary> {
        let g = self.graph();
        g.input
            .iter()
            .chain(g.output.iter())
            .chain(g.value_info.iter())
            .find(|v| v.name == name)
            .map(summarize)
    }

    /// The node producing `name`.
    pub fn producer(&self, name: &str) -> Option<&NodeProto> {
        self.graph()
            .node
            .iter()
            .find(|n| n.output.iter().any(|o| o == name))
    }

    /// An initializer by name.
    pub fn initializer(&self, name: &str) -> Option<&TensorProto> {
        self.graph().initializer.iter().find(|t| t.name == name)
    }

    /// Makes `name` (an existing value) a graph output with the given type; replaces an output
    /// of that name if there is one.
    pub fn add_output(
        &mut self,
        name: &str,
        elem_type: i32,
        dims: &[Dim],
    ) -> Result<(), OnnxError> {
        if !self.has_value(name) {
            return Err(self.unknown_value(name));
        }
        let vi = value_info(name, elem_type, dims);
        let g = self.graph_mut();
        match g.output.iter_mut().find(|o| o.name == name) {
            Some(o) => *o = vi,
            None => g.output.push(vi),
        }
        Ok(())
    }

    /// Keeps only the listed graph outputs (in that order); errors if one is not an output.
    pub fn keep_outputs(&mut self, names: &[&str]) -> Result<(), OnnxError> {
        let g = self.graph_mut();
        let mut kept = Vec::with_capacity(names.len());
        for n in names {
            match g.output.iter().find(|o| o.name == *n) {
                Some(o) => kept.push(o.clone()),
                None => {
                    let outs: Vec<String> = g.output.iter().map(|o| o.name.clone()).collect();
                    return Err(OnnxError::Invalid(format!(
                        "'{n}' is not a graph output; outputs: {}",
                        outs.join(", ")
                    )));
                }
            }
        }
        g.output = kept;
        Ok(())
    }

    /// Replaces the dims of graph input `name`.
    pub fn set_input_dims(&mut self, name: &str, dims: &[Dim]) -> Result<(), OnnxError> {
        let g = self.graph_mut();
        let inputs: Vec<String> = g.input.iter().map(|v| v.name.clone()).collect();
        let Some(v) = g.input.iter_mut().find(|v| v.name == name) else {
            return Err(OnnxError::UnknownInput {
                name: name.to_string(),
                inputs,
            });
        };
        let elem = summarize(v).elem_type;
        v.r#type = Some(tensor_type(elem, dims));
        Ok(())
    }

    /// Makes the given axes of input `name` symbolic (`dim_param`), e.g. `[(2, "H"), (3, "W")]`.
    pub fn make_dims_symbolic(
        &mut self,
        name: &str,
        axes: &[(usize, &str)],
    ) -> Result<(), OnnxError> {
        let Some(s) = self.inputs().into_iter().find(|v| v.name == name) else {
            let inputs = self.inputs().into_iter().map(|v| v.name).collect();
            return Err(OnnxError::UnknownInput {
                name: name.to_string(),
                inputs,
            });
        };
        let mut dims = s.dims.unwrap_or_default();
        for &(axis, param) in axes {
            if axis >= dims.len() {
                return Err(OnnxError::BadAxis {
                    name: name.to_string(),
                    rank: dims.len(),
                    axis,
                });
            }
            dims[axis] = Dim::param(param);
        }
        self.set_input_dims(name, &dims)
    }

    /// Removes every `value_info` entry (stale intermediate shapes after a size change; ONNX
    /// Runtime re-infers them).
    pub fn clear_value_info(&mut self) -> usize {
        let g = self.graph_mut();
        let n = g.value_info.len();
        g.value_info.clear();
        n
    }

    /// Removes nodes that no graph output depends on, then unused initializers, `value_info`
    /// entries and graph inputs. Subgraph (If/Loop) inputs from the outer scope are honoured.
    pub fn prune(&mut self) -> PruneStats {
        let g = self.graph_mut();
        let mut producer: HashMap<&str, usize> = HashMap::new();
        for (i, n) in g.node.iter().enumerate() {
            for o in &n.output {
                producer.insert(o.as_str(), i);
            }
        }
        let mut needed_values: HashSet<String> = HashSet::new();
        let mut keep = vec![false; g.node.len()];
        let mut stack: Vec<String> = g.output.iter().map(|o| o.name.clone()).collect();
        while let Some(v) = stack.pop() {
            if !needed_values.insert(v.clone()) {
                continue;
            }
            if let Some(&i) = producer.get(v.as_str()) {
                if !keep[i] {
                    keep[i] = true;
                    let n = &g.node[i];
                    stack.extend(n.input.iter().filter(|s| !s.is_empty()).cloned());
                    for a in &n.attribute {
                        for sub in a.g.iter().chain(a.graphs.iter()) {
                            stack.extend(subgraph_outer_refs(sub));
                        }
                    }
                }
            }
        }
        let before_nodes = g.node.len();
        let mut idx = 0;
        g.node.retain(|_| {
            let k = keep[idx];
            idx += 1;
            k
        });
        let before_init = g.initializer.len();
        g.initializer.retain(|t| needed_values.contains(&t.name));
        let before_vi = g.value_info.len();
        g.value_info.retain(|v| needed_values.contains(&v.name));
        let before_in = g.input.len();
        g.input.retain(|v| needed_values.contains(&v.name));
        PruneStats {
            nodes: before_nodes - g.node.len(),
            initializers: before_init - g.initializer.len(),
            value_infos: before_vi - g.value_info.len(),
            inputs: before_in - g.input.len(),
        }
    }

    /// Replaces every `DequantizeLinear` whose inputs are all initializers (weights stored as
    /// int8/uint8 with per-tensor or per-axis scale and zero point) by the float32 initializer it
    /// computes, then prunes the integer tensors. Same numbers, and ONNX Runtime no longer
    /// dequantizes at every run. Returns how many nodes were folded.
    pub fn fold_dequantize_linear(&mut self) -> Result<usize, OnnxError> {
        let mut folded = Vec::new();
        let mut new_inits = Vec::new();
        {
            let g = self.graph();
            let init = |n: &str| g.initializer.iter().find(|t| t.name == n);
            for (i, n) in g.node.iter().enumerate() {
                if n.op_type != "DequantizeLinear"
                    || !(n.domain.is_empty() || n.domain == "ai.onnx")
                {
                    continue;
                }
                let (Some(x), Some(scale)) = (
                    n.input.first().and_then(|v| init(v)),
                    n.input.get(1).and_then(|v| init(v)),
                ) else {
                    continue;
                };
                let zp = n
                    .input
                    .get(2)
                    .filter(|v| !v.is_empty())
                    .and_then(|v| init(v));
                if n.input.get(2).is_some_and(|v| !v.is_empty()) && zp.is_none() {
                    continue;
                }
                let (Some(xv), Some(sv)) = (tensor_small_ints(x), tensor_f32s(scale)) else {
                    continue;
                };
                let zv = match zp {
                    Some(z) => match tensor_small_ints(z) {
                        Some(v) => v,
                        None => continue,
                    },
                    None => vec![0],
                };
                let axis_attr = n
                    .attribute
                    .iter()
                    .find(|a| a.name == "axis")
                    .map_or(1, |a| a.i);
                let rank = x.dims.len() as i64;
                let axis = if axis_attr < 0 {
                    axis_attr + rank
                } else {
                    axis_attr
                };
                let per_axis = sv.len() > 1;
                let (outer_stride, axis_len) = if per_axis {
                    if axis < 0 || axis >= rank {
                        return Err(OnnxError::Invalid(format!(
                            "{}: axis {axis_attr} out of range",
                            n.name
                        )));
                    }
                    let inner: i64 = x.dims[(axis as usize + 1)..].iter().product();
                    (inner.max(1) as usize, x.dims[axis as usize] as usize)
                } else {
                    (1, 1)
                };
                if per_axis && (sv.len() != axis_len || (zv.len() != 1 && zv.len() != axis_len)) {
                    return Err(OnnxError::Invalid(format!(
                        "{}: scale/zero-point length does not match axis {axis}",
                        n.name
                    )));
                }
                let data: Vec<f32> = xv
                    .iter()
                    .enumerate()
                    .map(|(j, &q)| {
                        let c = if per_axis {
                            (j / outer_stride) % axis_len
                        } else {
                            0
                        };
                        let z = if zv.len() == 1 { zv[0] } else { zv[c] };
                        (q - z) as f32 * sv[if sv.len() == 1 { 0 } else { c }]
                    })
                    .collect();
                let Some(out) = n.output.first() else {
                    continue;
                };
                new_inits.push(f32_tensor(out, &x.dims, &data));
                folded.push(i);
            }
        }
        let count = folded.len();
        let g = self.graph_mut();
        let drop: HashSet<usize> = folded.into_iter().collect();
        let mut idx = 0;
        g.node.retain(|_| {
            let keep = !drop.contains(&idx);
            idx += 1;
            keep
        });
        g.initializer.extend(new_inits);
        self.prune();
        Ok(count)
    }

    /// A count of nodes per op type, sorted by name.
    pub fn op_histogram(&self) -> Vec<(String, usize)> {
        let mut m: HashMap<&str, usize> = HashMap::new();
        for n in &self.graph().node {
            *m.entry(n.op_type.as_str()).or_default() += 1;
        }
        let mut v: Vec<(String, usize)> = m.into_iter().map(|(k, c)| (k.to_string(), c)).collect();
        v.sort();
        v
    }
}

/// Names a subgraph reads that it does not define itself (outer-scope references).
fn subgraph_outer_refs(g: &GraphProto) -> Vec<String> {
    let mut defined: HashSet<&str> = g.input.iter().map(|v| v.name.as_str()).collect();
    defined.extend(g.initializer.iter().map(|t| t.name.as_str()));
    for n in &g.node {
        defined.extend(n.output.iter().map(String::as_str));
    }
    let mut refs = Vec::new();
    for n in &g.node {
        for i in &n.input {
            if !i.is_empty() && !defined.contains(i.as_str()) {
                refs.push(i.clone());
            }
        }
        for a in &n.attribute {
            for sub in a.g.iter().chain(a.graphs.iter()) {
                refs.extend(
                    subgraph_outer_refs(sub)
                        .into_iter()
                        .filter(|r| !defined.contains(r.as_str())),
                );
            }
        }
    }
    for o in &g.output {
        if !defined.contains(o.name.as_str()) {
            refs.push(o.name.clone());
        }
    }
    refs
}

/// The element values of an integer tensor (`INT64` or `INT32`, raw or typed storage).
pub fn tensor_i64s(t: &TensorProto) -> Option<Vec<i64>> {
    match t.data_type {
        data_type::INT64 if !t.raw_data.is_empty() => Some(
            t.raw_data
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
        ),
        data_type::INT64 => Some(t.int64_data.clone()),
        data_type::INT32 if !t.raw_data.is_empty() => Some(
            t.raw_data
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                .collect(),
        ),
        data_type::INT32 => Some(t.int32_data.iter().map(|&v| v as i64).collect()),
        _ => None,
    }
}

/// The values of an `INT8`/`UINT8`/`INT32`/`INT64` tensor as `i64` (quantised weights).
pub fn tensor_small_ints(t: &TensorProto) -> Option<Vec<i64>> {
    match t.data_type {
        data_type::INT8 if !t.raw_data.is_empty() => {
            Some(t.raw_data.iter().map(|&b| b as i8 as i64).collect())
        }
        data_type::UINT8 if !t.raw_data.is_empty() => {
            Some(t.raw_data.iter().map(|&b| b as i64).collect())
        }
        data_type::INT8 | data_type::UINT8 => {
            Some(t.int32_data.iter().map(|&v| v as i64).collect())
        }
        _ => tensor_i64s(t),
    }
}

/// The element values of a `FLOAT` tensor.
pub fn tensor_f32s(t: &TensorProto) -> Option<Vec<f32>> {
    match t.data_type {
        data_type::FLOAT if !t.raw_data.is_empty() => Some(
            t.raw_data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        data_type::FLOAT => Some(t.float_data.clone()),
        _ => None,
    }
}

/// A `FLOAT` tensor stored as raw little-endian bytes.
pub fn f32_tensor(name: &str, dims: &[i64], data: &[f32]) -> TensorProto {
    TensorProto {
        name: name.to_string(),
        dims: dims.to_vec(),
        data_type: data_type::FLOAT,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// An `INT64` tensor stored as raw little-endian bytes.
pub fn i64_tensor(name: &str, dims: &[i64], data: &[i64]) -> TensorProto {
    TensorProto {
        name: name.to_string(),
        dims: dims.to_vec(),
        data_type: data_type::INT64,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod rewrite_tests;

#[cfg(test)]
mod quantize_tests;

#[cfg(test)]
mod deeplab_tests;
