//! The ONNX side of `freespace train --arch efficientnet-lite0`: reads the folded weights of the
//! `efficientnet_lite0` features graph (batch norm folded into every `Conv`; the graph
//! [`super::build_from_state_dict`] writes, or the PyTorch export `models import` installs)
//! into the named tensors of [`freespace_train::efficientnet`], matching the graph's `Conv`
//! nodes in order ([`conv_nodes`]), and exports trained weights by pointing those same nodes at
//! the trained tensors and appending the frozen-head arch's MLP head
//! ([`crate::export::export_frozen_head_on`]), so ONNX Runtime runs exactly the trained network with the
//! graph's own run-time TF-SAME padding and normalisation.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use freespace_labeller::models::Manifest;
use freespace_train::efficientnet::{self as net, convs};

use crate::export::{export_frozen_head_on, frozen_head_manifest, manifest_fit, ExportError};
use crate::{f32_tensor, tensor_f32s, OnnxError, OnnxModel};

/// Named f32 tensors `(name, shape, values)`, as `freespace_train` takes them.
pub type Host = Vec<(String, Vec<usize>, Vec<f32>)>;

/// The feature outputs the head reads, finest first (the graph's [`super::FEATURE_TAPS`]).
pub const FEATURES: [&str; 3] = ["feat_s8", "feat_s16", "feat_s32"];

fn invalid(msg: String) -> OnnxError {
    OnnxError::Invalid(msg)
}

/// The `Conv` node of each [`convs`] entry, in network order: the graph's `Conv` nodes in
/// graph (execution) order, each checked against the architecture's weight shape and groups;
/// the one after them is the 1×1 head conv (320 → 1280), which the features do not use. Both
/// the graph [`super::build_from_state_dict`] writes (initializers `<conv>.folded`) and the
/// PyTorch export (`../shared/models/efficientnet_lite0_features.onnx`, which
/// `models import` installs) have this layout, batch norm folded.
pub fn conv_nodes(m: &OnnxModel, label: &str) -> Result<Vec<usize>, OnnxError> {
    let g = m.graph();
    let all: Vec<usize> = (0..g.node.len())
        .filter(|&i| g.node[i].op_type == "Conv")
        .collect();
    let specs = convs();
    if all.len() < specs.len() {
        return Err(invalid(format!(
            "{label}: {} Conv nodes, EfficientNet-Lite0 has {} (is this the efficientnet_lite0 features model?)",
            all.len(),
            specs.len() + 1
        )));
    }
    for (c, &i) in specs.iter().zip(&all) {
        let n = &g.node[i];
        let w = n.input.get(1).and_then(|w| m.initializer(w));
        let dims: Vec<usize> = w
            .map(|t| t.dims.iter().map(|&d| d.max(0) as usize).collect())
            .unwrap_or_default();
        let group = n
            .attribute
            .iter()
            .find(|a| a.name == "group")
            .map(|a| a.i)
            .unwrap_or(1) as usize;
        if dims != c.weight_shape() || group != c.groups {
            return Err(invalid(format!(
                "{label}: Conv {} ({}) has weight {dims:?} and {group} groups where EfficientNet-Lite0's {} needs {:?} and {} (is this the efficientnet_lite0 features model?)",
                n.name,
                n.input.get(1).map(String::as_str).unwrap_or(""),
                c.name,
                c.weight_shape(),
                c.groups
            )));
        }
    }
    Ok(all[..specs.len()].to_vec())
}

/// Every backbone weight and bias of `m` under the [`freespace_train::efficientnet`] names
/// (see [`conv_nodes`]). `label` names the graph in errors.
pub fn read_weights(m: &OnnxModel, label: &str) -> Result<Host, OnnxError> {
    let nodes = conv_nodes(m, label)?;
    let g = m.graph();
    let mut out = Vec::new();
    for (c, &i) in convs().iter().zip(&nodes) {
        let n = &g.node[i];
        let w = n
            .input
            .get(1)
            .and_then(|v| m.initializer(v))
            .and_then(tensor_f32s)
            .ok_or_else(|| invalid(format!("{label}: {}: the weight is not a float initializer", c.name)))?;
        let b = match n.input.get(2).filter(|v| !v.is_empty()) {
            Some(v) => m
                .initializer(v)
                .and_then(tensor_f32s)
                .filter(|b| b.len() == c.cout)
                .ok_or_else(|| invalid(format!("{label}: {}: bias {v} is not {} floats", c.name, c.cout)))?,
            None => vec![0.0; c.cout],
        };
        out.push((format!("{}.weight", c.name), c.weight_shape(), w));
        out.push((format!("{}.bias", c.name), vec![c.cout], b));
    }
    Ok(out)
}

/// The fine-tuning start point read from a features folder.
#[derive(Debug, Clone)]
pub struct EffnetBase {
    /// The folder.
    pub dir: PathBuf,
    /// Its ONNX file (the export rewrites it).
    pub onnx: PathBuf,
    /// Its manifest (the export's input section comes from it).
    pub manifest: Manifest,
    /// The backbone weights under the [`freespace_train::efficientnet`] names.
    pub tensors: Host,
}

/// Opens a features folder (normally `<models>/efficientnet_lite0`) for a `size`² run: the
/// frozen-head checks (manifest, `cnn_map` features, input policy), the outputs
/// [`FEATURES`] in that order, every weight. Each failure is one line naming the folder or file;
/// call it before reading any photo.
pub fn open_base(dir: &Path, size: usize) -> Result<EffnetBase, String> {
    let manifest = crate::frozen_head::check(dir, size).map_err(|e| {
        format!("{e} (build it with `freespace models install`, or name another folder with --features)")
    })?;
    let outs = manifest.output_names();
    if outs != FEATURES {
        return Err(format!(
            "features model {}: outputs {outs:?}; --arch efficientnet-lite0 needs {FEATURES:?} (the efficientnet_lite0 features model)",
            dir.display()
        ));
    }
    let onnx = manifest.model_file(dir);
    let m = OnnxModel::load(&onnx).map_err(|e| format!("features model {}: {e}", onnx.display()))?;
    let tensors = read_weights(&m, &onnx.display().to_string()).map_err(|e| e.to_string())?;
    Ok(EffnetBase {
        dir: dir.to_path_buf(),
        onnx,
        manifest,
        tensors,
    })
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum EffnetExportError {
    /// The base graph could not be read or edited.
    #[error("efficientnet-lite0 export: {0}")]
    Onnx(#[from] OnnxError),
    /// A trained tensor is missing or misshapen.
    #[error("efficientnet-lite0 export: {0}")]
    Weights(String),
    /// Appending the head failed.
    #[error(transparent)]
    Head(#[from] ExportError),
}

/// `m` with every backbone convolution ([`conv_nodes`]) reading the tensor of its
/// [`freespace_train::efficientnet`] name in `host` (new initializers `trained/<name>`; the
/// old ones are pruned).
pub fn set_weights(m: &mut OnnxModel, host: &[(String, Vec<usize>, Vec<f32>)]) -> Result<(), EffnetExportError> {
    let nodes = conv_nodes(m, "base graph")?;
    let by: HashMap<&str, (&Vec<usize>, &Vec<f32>)> =
        host.iter().map(|(n, s, d)| (n.as_str(), (s, d))).collect();
    for (c, &i) in convs().iter().zip(&nodes) {
        for (slot, suffix, shape) in [(1, "weight", c.weight_shape()), (2, "bias", vec![c.cout])] {
            let key = format!("{}.{suffix}", c.name);
            let (s, d) = by
                .get(key.as_str())
                .ok_or_else(|| EffnetExportError::Weights(format!("missing {key}")))?;
            if **s != shape || d.len() != shape.iter().product::<usize>() {
                return Err(EffnetExportError::Weights(format!(
                    "{key} has shape {s:?}, expected {shape:?}"
                )));
            }
            let dims: Vec<i64> = shape.iter().map(|&v| v as i64).collect();
            let name = format!("trained/{key}");
            let g = m.graph_mut();
            g.initializer.push(f32_tensor(&name, &dims, d));
            let n = &mut g.node[i];
            if n.input.len() <= slot {
                n.input.resize(slot + 1, String::new());
            }
            n.input[slot] = name;
        }
    }
    Ok(())
}

/// The base graph with the trained backbone weights and the trained head (`host`: every
/// `backbone.*` and `decode_head.*` parameter) at a fixed `size`²; the only output is `logits`
/// `[1, 2, size/8, size/8]`.
pub fn export(
    base: &EffnetBase,
    host: &[(String, Vec<usize>, Vec<f32>)],
    size: usize,
) -> Result<OnnxModel, EffnetExportError> {
    net::check_size(size).map_err(|e| EffnetExportError::Weights(e.to_string()))?;
    let mut m = OnnxModel::load(&base.onnx)?;
    set_weights(&mut m, host)?;
    Ok(export_frozen_head_on(
        m,
        &base.onnx.display().to_string(),
        &base.manifest,
        host,
        (size, size),
    )?)
}

/// The exported folder's manifest: the features model's input (byte range, NCHW) at a fixed
/// `size`², `fit` as trained, `logits` at stride 8, class 1 = free.
pub fn manifest(
    base: &EffnetBase,
    file: &str,
    size: usize,
    fit: freespace_train::data::Fit,
    train_from_block: usize,
) -> Manifest {
    let features = base
        .dir
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("efficientnet_lite0");
    let mut m = frozen_head_manifest(&base.manifest, features, &base.onnx, file, size, 8);
    m.name = Some("freespace_efficientnet_lite0".into());
    m.description = format!(
        "EfficientNet-Lite0 ({features}) fine-tuned from block {train_from_block} + SegFormer-style MLP head (freespace train --arch efficientnet-lite0), {size}x{size}, 1 = free"
    );
    m.source = format!(
        "freespace train --arch efficientnet-lite0 from {}",
        base.onnx.display()
    );
    m.input.fit = manifest_fit(fit);
    m
}

/// Exports trained weights as a segmenter folder: `out` (the `.onnx` file) and its
/// `manifest.toml` beside it; returns the manifest's path.
pub fn export_folder(
    base: &EffnetBase,
    host: &[(String, Vec<usize>, Vec<f32>)],
    size: usize,
    fit: freespace_train::data::Fit,
    train_from_block: usize,
    out: &Path,
) -> Result<PathBuf, EffnetExportError> {
    let m = export(base, host, size)?;
    m.save(out)?;
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let file = out
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("model.onnx");
    manifest(base, file, size, fit, train_from_block)
        .save(dir)
        .map_err(|e| {
            EffnetExportError::Weights(format!("writing the manifest in {}: {e}", dir.display()))
        })
}

#[cfg(test)]
mod tests;
