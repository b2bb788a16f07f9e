//! freespace server library: ONNX Runtime loading ([`runtime`]), a small ONNX protobuf editor
//! ([`onnx`]), the model layer ([`models`]: depth, features, segmenter and semantic-prior
//! models described by manifests) and the HTTP server ([`http`], `freespace serve`).

pub mod batch;
pub mod eval;
pub mod export;
pub mod http;
pub mod hub;
pub mod install;
pub mod label;
pub mod models;
pub mod onnx;
pub mod policy;
pub mod runtime;
