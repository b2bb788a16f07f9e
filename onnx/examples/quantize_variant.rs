//! Writes one int8 variant of a float model folder, for measuring the quantiser's options
//! (docs/performance.md, "int8 without VNNI"):
//!
//!     cargo run --release -p freespace-onnx --example quantize_variant -- \
//!         SRC_DIR DST_DIR NAME WEIGHT_MAX FLOAT_FIRST FLOAT_LAST
//!
//! `WEIGHT_MAX` 127 (8-bit weights) or 63 (7-bit); `FLOAT_FIRST`/`FLOAT_LAST`: how many of the
//! first / last convolutions stay float. Calibrated on the 16 procedural scenes `models install`
//! uses.

use std::path::PathBuf;

use freespace_onnx::import::CALIBRATION_SCENES;
use freespace_onnx::quantize::{procedural_scenes, quantize_folder_with, QuantizeOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if let [cmd, src] = a.as_slice() {
        if cmd == "list" {
            return list(&PathBuf::from(src));
        }
    }
    let [src, dst, name, max, first, last] = a.as_slice() else {
        return Err("usage: SRC_DIR DST_DIR NAME WEIGHT_MAX FLOAT_FIRST FLOAT_LAST".into());
    };
    let opts = QuantizeOptions {
        weight_max: max.parse()?,
        float_first: first.parse()?,
        float_last: last.parse()?,
    };
    let scenes = procedural_scenes(CALIBRATION_SCENES);
    let t0 = std::time::Instant::now();
    let st = quantize_folder_with(
        &PathBuf::from(src),
        &PathBuf::from(dst),
        name,
        &scenes,
        "procedural indoor scenes",
        &opts,
    )?;
    println!(
        "{name}: {} Conv int8, {} other ops, {} activations, {:.1} s",
        st.convs,
        st.other_ops,
        st.activations,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `list SRC_DIR`: the convolutions of the basic-optimised graph, in order, with their weight
/// shapes (the indices `FLOAT_FIRST`/`FLOAT_LAST` count).
fn list(src: &std::path::Path) -> Result<(), Box<dyn std::error::Error>> {
    let man = freespace_labeller::models::manifest::Manifest::load(src)?;
    let bytes = std::fs::read(man.model_file(src))?;
    let scratch = std::env::temp_dir().join("quantize_variant_list.onnx");
    freespace_labeller::runtime::write_basic_optimized(&bytes, &scratch)?;
    let m = freespace_onnx::OnnxModel::load(&scratch)?;
    let _ = std::fs::remove_file(&scratch);
    let mut k = 0;
    for n in &m.graph().node {
        if n.op_type != "Conv" {
            continue;
        }
        let dims = n
            .input
            .get(1)
            .and_then(|w| m.initializer(w))
            .map(|t| t.dims.clone())
            .unwrap_or_default();
        let group = n
            .attribute
            .iter()
            .find(|a| a.name == "group")
            .map_or(1, |a| a.i);
        println!(
            "{k:3} {} {dims:?} group {group} -> {}",
            n.name,
            n.output.join(",")
        );
        k += 1;
    }
    Ok(())
}
