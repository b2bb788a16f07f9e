//! freespace labeller library: ONNX Runtime loading ([`runtime`]), the model layer ([`models`]:
//! depth, features, segmenter and semantic-prior models described by manifests), the labeller
//! ([`label`]) and the one pipeline [`policy`] every front end uses, batch labelling
//! ([`batch`]), running a trained segmenter over photos and robot logs ([`predict`]), the
//! 16-bit free-space probability PNGs both write ([`probability`]), evaluation against ground
//! truth ([`eval`]) and hub downloads ([`hub`]).

pub mod batch;
pub mod eval;
pub mod hub;
pub mod label;
pub mod metrics;
pub mod models;
pub mod policy;
pub mod predict;
pub mod probability;
pub mod runtime;
