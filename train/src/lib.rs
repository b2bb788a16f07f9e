//! freespace-train: SegFormer-B0 and a frozen-backbone MLP head trained on free-space masks,
//! in candle on the CPU. See `train/README.md`.
//!
//! - [`ops`]: differentiable softmax, layer norm, bilinear upsampling (fixed interpolation
//!   matrices), depth-wise conv, batch norm: composed from candle ops that have a backward.
//! - [`segformer`]: the MiT encoder and all-MLP decoder, Hugging Face parameter names.
//! - [`deeplab`]: DeepLabV3-MobileNetV2 (ADE20K weights read from ONNX by the onnx crate), its
//!   walkable-ground 2-class head.
//! - [`efficientnet`]: EfficientNet-Lite0 (weights read from the `efficientnet_lite0` features
//!   graph by the onnx crate) with the frozen-head arch's MLP head, fine-tuned from a block on.
//! - [`net`]: what the fine-tuned backbones share (convolution specs, initialisation, loading).
//! - [`data`]: image/mask pairing and validation, augmentation.
//! - [`trainer`]: the one training loop (SGD with momentum, cross-entropy, validation IoU,
//!   checkpoints, resume, cancel) over a [`trainer::Task`]: a [`trainer::PhotoNet`] rendered
//!   per batch or [`trainer::CachedViews`] computed once.

pub use candle_core;

pub mod data;
pub mod deeplab;
pub mod efficientnet;
pub mod head;
pub mod net;
pub mod ops;
pub mod params;
pub mod rng;
pub mod segformer;
pub mod trainer;

use std::path::PathBuf;

/// Errors of the training library.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// An image could not be decoded.
    #[error("{path}: cannot decode image: {message}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// The training data is unusable (see the message).
    #[error("{0}")]
    Data(String),
    /// A parameter is missing.
    #[error("missing parameter {0}")]
    MissingParam(String),
    /// A checkpoint is unreadable or does not match the model.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// Inconsistent settings.
    #[error("{0}")]
    Config(String),
    /// [`trainer::TrainConfig::cancel`] was set; the last finished epoch is checkpointed.
    #[error("training cancelled (the last finished epoch is in the checkpoint folder; resume continues from it)")]
    Cancelled,
}
