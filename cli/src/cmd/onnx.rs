//! `freespace onnx …`: ONNX file utilities (`freespace_onnx`, the editor).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;
use freespace_onnx::{self as onnx, OnnxModel};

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

fn onnx_info(file: &PathBuf, grep: Option<&str>) -> Result<()> {
    let m = OnnxModel::load(file).with_context(|| format!("loading {}", file.display()))?;
    println!(
        "{}: ir {} opset {} producer {} {}",
        file.display(),
        m.proto.ir_version,
        m.opset(),
        m.proto.producer_name,
        m.proto.producer_version
    );
    for i in m.inputs() {
        println!("  input  {i}");
    }
    for o in m.outputs() {
        println!("  output {o}");
    }
    let g = m.graph();
    println!(
        "  {} nodes, {} initializers, {} value_info",
        g.node.len(),
        g.initializer.len(),
        g.value_info.len()
    );
    let hist: Vec<String> = m
        .op_histogram()
        .into_iter()
        .map(|(k, v)| format!("{k}:{v}"))
        .collect();
    println!("  ops {}", hist.join(" "));
    if let Some(pat) = grep {
        for n in &g.node {
            if n.name.contains(pat)
                || n.op_type.contains(pat)
                || n.output.iter().any(|o| o.contains(pat))
            {
                let ins: Vec<String> = n
                    .input
                    .iter()
                    .map(|i| match m.initializer(i) {
                        Some(t) => {
                            let small = onnx::tensor_i64s(t)
                                .filter(|v| v.len() <= 8)
                                .map(|v| format!("={v:?}"))
                                .unwrap_or_default();
                            format!("{i}<init {:?}{small}>", t.dims)
                        }
                        None => i.clone(),
                    })
                    .collect();
                let attrs: Vec<String> = n
                    .attribute
                    .iter()
                    .map(|a| {
                        if !a.ints.is_empty() {
                            format!("{}={:?}", a.name, a.ints)
                        } else if let Some(t) = &a.t {
                            format!(
                                "{}=tensor{:?}{}",
                                a.name,
                                t.dims,
                                onnx::tensor_i64s(t)
                                    .filter(|v| v.len() <= 8)
                                    .map(|v| format!("={v:?}"))
                                    .unwrap_or_default()
                            )
                        } else if !a.s.is_empty() {
                            format!("{}={}", a.name, String::from_utf8_lossy(&a.s))
                        } else {
                            format!("{}={}/{}", a.name, a.i, a.f)
                        }
                    })
                    .collect();
                let vt: Vec<String> = n
                    .output
                    .iter()
                    .map(|o| m.value_type(o).map_or(o.clone(), |v| v.to_string()))
                    .collect();
                println!(
                    "    {} [{}] ({}) -> {} {}",
                    n.name,
                    n.op_type,
                    ins.join(", "),
                    vt.join(", "),
                    attrs.join(" ")
                );
            }
        }
    }
    Ok(())
}

