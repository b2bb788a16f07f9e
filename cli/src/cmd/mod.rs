//! One module per `freespace` command: its arguments (clap) and the call into the library that
//! does the work.

pub mod adapt;
pub mod annotate;
pub mod eval;
pub mod fleet;
pub mod label;
pub mod merge;
pub mod models;
pub mod onnx;
pub mod positives;
pub mod predict;
pub mod self_train;
pub mod serve;
pub mod sim_drive;
pub mod train;

use std::path::PathBuf;

/// `--models DIR`, shared by every command that reads or writes model folders.
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct ModelsDir {
    /// Models directory (default: $FREESPACE_MODELS, else <repo>/models).
    #[arg(long = "models", value_name = "DIR", env = "FREESPACE_MODELS")]
    pub models: Option<PathBuf>,
}

impl ModelsDir {
    /// The directory: the flag, else `FREESPACE_MODELS`, else `<repo>/models`.
    pub fn dir(&self) -> PathBuf {
        self.models.clone().unwrap_or_else(freespace_labeller::models::default_models_dir)
    }
}
