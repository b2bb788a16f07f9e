//! Pure algorithms of freespace: no file or network I/O, no threads; builds for `wasm32`.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod align;
pub mod appearance;
pub mod cloud;
pub mod cluster;
pub mod dasp;
pub mod drive;
pub mod geometry;
pub mod grid;
pub mod image;
pub mod linalg;
pub mod metrics;
pub mod mount;
pub mod pipeline;
pub mod postprocess;
pub mod rng;
pub mod scene;
pub mod slic;
pub mod superpixels;
