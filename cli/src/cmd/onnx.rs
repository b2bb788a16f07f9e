//! `freespace onnx …`: ONNX file utilities (`freespace_onnx`, the editor).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Subcommand;
use freespace_onnx::{info, OnnxModel};

#[derive(Subcommand)]
pub enum OnnxCommand {
    /// Print a model's inputs, outputs, opset and op counts.
    Info {
        /// The ONNX file.
        file: PathBuf,
        /// Also list nodes whose name, op or outputs contain this text.
        #[arg(long)]
        grep: Option<String>,
    },
}

/// Runs `freespace onnx …`.
pub fn run(command: OnnxCommand) -> Result<()> {
    match command {
        OnnxCommand::Info { file, grep } => onnx_info(&file, grep.as_deref()),
    }
}

fn onnx_info(file: &Path, grep: Option<&str>) -> Result<()> {
    let m = OnnxModel::load(file).with_context(|| format!("loading {}", file.display()))?;
    for line in info::describe(&m, file, grep) {
        println!("{line}");
    }
    Ok(())
}
