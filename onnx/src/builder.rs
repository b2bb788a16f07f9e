//! A builder for small ONNX graphs (fixtures for tests, simple exports).

use super::proto::{attribute_type, AttributeProto, ModelProto, NodeProto, OperatorSetIdProto};
use super::{f32_tensor, i64_tensor, value_info, Dim, GraphProto, OnnxModel, TensorProto};

/// An attribute value for [`GraphBuilder::node`].
#[derive(Debug, Clone, PartialEq)]
pub enum Attr {
    /// `INT`.
    Int(i64),
    /// `INTS`.
    Ints(Vec<i64>),
    /// `FLOAT`.
    Float(f32),
    /// `FLOATS`.
    Floats(Vec<f32>),
    /// `STRING`.
    Str(String),
    /// `TENSOR`.
    Tensor(TensorProto),
}

/// Builds an `AttributeProto`.
pub fn attribute(name: &str, value: Attr) -> AttributeProto {
    let mut a = AttributeProto {
        name: name.to_string(),
        ..Default::default()
    };
    match value {
        Attr::Int(i) => {
            a.r#type = attribute_type::INT;
            a.i = i;
        }
        Attr::Ints(v) => {
            a.r#type = attribute_type::INTS;
            a.ints = v;
        }
        Attr::Float(f) => {
            a.r#type = attribute_type::FLOAT;
            a.f = f;
        }
        Attr::Floats(v) => {
            a.r#type = attribute_type::FLOATS;
            a.floats = v;
        }
        Attr::Str(s) => {
            a.r#type = attribute_type::STRING;
            a.s = s.into_bytes();
        }
        Attr::Tensor(t) => {
            a.r#type = attribute_type::TENSOR;
            a.t = Some(t);
        }
    }
    a
}

/// Accumulates nodes, initializers and I/O, then produces an [`OnnxModel`].
#[derive(Debug, Clone)]
pub struct GraphBuilder {
    graph: GraphProto,
    opset: i64,
    counter: usize,
}

impl GraphBuilder {
    /// A new graph with default-domain opset `opset` (13 matches the shared models).
    pub fn new(name: &str, opset: i64) -> Self {
        Self {
            graph: GraphProto {
                name: name.to_string(),
                ..Default::default()
            },
            opset,
            counter: 0,
        }
    }

    /// Declares a graph input.
    pub fn input(&mut self, name: &str, elem_type: i32, dims: &[Dim]) -> &mut Self {
        self.graph.input.push(value_info(name, elem_type, dims));
        self
    }

    /// Declares a graph output.
    pub fn output(&mut self, name: &str, elem_type: i32, dims: &[Dim]) -> &mut Self {
        self.graph.output.push(value_info(name, elem_type, dims));
        self
    }

    /// Adds a float initializer and returns its name.
    pub fn init_f32(&mut self, name: &str, dims: &[i64], data: &[f32]) -> String {
        self.graph.initializer.push(f32_tensor(name, dims, data));
        name.to_string()
    }

    /// Adds an int64 initializer and returns its name.
    pub fn init_i64(&mut self, name: &str, dims: &[i64], data: &[i64]) -> String {
        self.graph.initializer.push(i64_tensor(name, dims, data));
        name.to_string()
    }

    /// A fresh value name with the given prefix.
    pub fn fresh(&mut self, prefix: &str) -> String {
        self.counter += 1;
        format!("{prefix}_{}", self.counter)
    }

    /// Adds a node; returns its first output name.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        outputs: &[&str],
        attrs: Vec<(&str, Attr)>,
    ) -> String {
        self.counter += 1;
        self.graph.node.push(NodeProto {
            name: format!("{op}_{}", self.counter),
            op_type: op.to_string(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute: attrs.into_iter().map(|(n, v)| attribute(n, v)).collect(),
            ..Default::default()
        });
        outputs.first().map(|s| s.to_string()).unwrap_or_default()
    }

    /// Adds a node with one freshly named output, returned.
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<(&str, Attr)>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node(op, inputs, &[&out], attrs)
    }

    /// A `Constant` node holding a float tensor; returns its output name.
    pub fn constant_f32(&mut self, dims: &[i64], data: &[f32]) -> String {
        let t = f32_tensor("", dims, data);
        self.op("Constant", &[], vec![("value", Attr::Tensor(t))])
    }

    /// A `Constant` node holding an int64 tensor; returns its output name.
    pub fn constant_i64(&mut self, dims: &[i64], data: &[i64]) -> String {
        let t = i64_tensor("", dims, data);
        self.op("Constant", &[], vec![("value", Attr::Tensor(t))])
    }

    /// The graph under construction, for anything the helpers do not cover.
    pub fn graph_mut(&mut self) -> &mut GraphProto {
        &mut self.graph
    }

    /// The default-domain opset the graph is built for.
    pub fn opset(&self) -> i64 {
        self.opset
    }

    /// Finishes the model (IR version 8).
    pub fn build(&self) -> OnnxModel {
        OnnxModel {
            proto: ModelProto {
                ir_version: 8,
                opset_import: vec![OperatorSetIdProto {
                    domain: String::new(),
                    version: self.opset,
                }],
                producer_name: "freespace".to_string(),
                producer_version: env!("CARGO_PKG_VERSION").to_string(),
                graph: Some(self.graph.clone()),
                ..Default::default()
            },
        }
    }
}
