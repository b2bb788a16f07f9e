//! Writes the DeepLab prior's walkable-ground classes as a segmenter folder at another input
//! size and output stride (what `models install` derives as the fast default segmenter, at
//! `policy::FAST_SEGMENTER_SIZE`), to measure the alternatives with `freespace predict` and
//! `freespace eval`:
//!
//!     cargo run --release -p freespace-labeller --example export_walkable -- \
//!         models/deeplabv3_ade20k 321 321 16 /tmp/walkable_321_s16
//!
//! Arguments: the prior's model folder, width, height (each `8k + 1`, `16k + 1` at stride 16),
//! output stride (8 or 16), the folder to write (`model.onnx` + `manifest.toml`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use freespace_onnx::deeplab::{export_walkable_segmenter, OutputStride};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let [prior, w, h, os, out] = a.as_slice() else {
        bail!("usage: export_walkable PRIOR_DIR WIDTH HEIGHT STRIDE(8|16) OUT_DIR");
    };
    let (w, h): (usize, usize) = (w.parse().context("width")?, h.parse().context("height")?);
    let os = match os.as_str() {
        "8" => OutputStride::Eight,
        "16" => OutputStride::Sixteen,
        other => bail!("output stride must be 8 or 16, got {other}"),
    };
    let out = PathBuf::from(out);
    let name = out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("walkable")
        .to_string();
    let (m, manifest) =
        export_walkable_segmenter(&PathBuf::from(prior), (w, h), os, &name, "model.onnx")?;
    std::fs::create_dir_all(&out)?;
    m.save(&out.join("model.onnx"))?;
    manifest.save(&out)?;
    println!("{}: {}", out.display(), manifest.description);
    Ok(())
}
