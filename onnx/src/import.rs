//! `freespace models import`: copies the evaluation models from a folder (e.g.
//! `../shared/models`) into the models directory with their manifests, applying graph edits
//! that keep the numbers and save time:
//!
//! - int8 weights stored as `DequantizeLinear` nodes are folded into float32 initializers;
//! - DeepLab's dilated convolutions, which tf2onnx wrote as space-to-batch chains (`Pad`,
//!   `Reshape`, `SpaceToDepth`, `Transpose`, `Conv`, `Transpose`, `DepthToSpace`, `Slice`,
//!   `Reshape`), become single `Conv` nodes with `dilations` ([`fold_space_to_batch_convs`];
//!   same numbers to 1e-5, about 3× faster: the layout shuffles cost more than the convolutions);
//! - DeepLab's final bilinear `Resize` (129² → 513² logits) is removed
//!   ([`strip_output_resize`]): the floor prior is computed on the 129² logit cells and only the
//!   one-channel probability is resampled to the image (151 × 513² logits were ~40 M values to
//!   compute, copy and soft-max per photo).
//!
//! The default labeller's two models, PyDNet++ and DeepLabV3, are then quantised to int8 into
//! `<folder>_int8` ([`super::quantize`], calibrated on [`CALIBRATION_SCENES`] procedural
//! scenes): about 2.2× faster, same mean IoU on hospital (docs/performance.md, "int8 models").
//!
//! A destination that is newer than its source and already has the edits is left alone, so a
//! second import is quick.

use std::path::{Path, PathBuf};

use thiserror::Error;

use super::quantize::{
    procedural_scenes, quantize_folder_with, QuantizeError, QuantizeFolderError, QuantizeOptions,
};
use super::rewrite::{fold_space_to_batch_convs, strip_output_resize};
use crate::{OnnxError, OnnxModel};
use freespace_labeller::models::manifest::{is_model_folder, presets, ManifestError};

/// Import errors.
#[derive(Debug, Error)]
pub enum ImportError {
    /// Reading, editing or writing an ONNX file failed.
    #[error("{path}: {source}")]
    Onnx {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        source: OnnxError,
    },
    /// A file or folder could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Writing a manifest failed.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// Quantising a model to int8 failed.
    #[error("quantising {folder} to int8: {source}")]
    Quantize {
        /// The model folder.
        folder: String,
        /// What went wrong.
        source: QuantizeFolderError,
    },
    /// Deriving a model folder from an installed one failed.
    #[error("deriving {folder}: {message}")]
    Derive {
        /// The folder being written.
        folder: String,
        /// What went wrong.
        message: String,
    },
    /// None of the expected files is in the source folder.
    #[error("none of the expected models ({}) are in {}", .expected.join(", "), .from.display())]
    NothingFound {
        /// The source folder.
        from: PathBuf,
        /// The file names looked for.
        expected: Vec<String>,
    },
}

/// The graph edits `models import` applies to the file of model folder `folder`; returns a
/// line per edit done (empty when the file already had them).
pub fn apply_edits(folder: &str, m: &mut OnnxModel) -> Result<Vec<String>, OnnxError> {
    let mut done = Vec::new();
    let folded = m.fold_dequantize_linear()?;
    if folded > 0 {
        done.push(format!(
            "folded {folded} DequantizeLinear nodes into float32 weights"
        ));
    }
    if folder == "deeplabv3_ade20k" {
        let n = fold_space_to_batch_convs(m)?;
        if n > 0 {
            done.push(format!(
                "{n} space-to-batch dilated convolutions (Pad, SpaceToDepth, Transpose, Conv, \
                 Transpose, DepthToSpace, Slice) replaced by Conv with dilations"
            ));
        }
        if let Some(s) = strip_output_resize(m, "logits", 151)? {
            done.push(format!(
                "logits now [1,151,129,129] ('{}'; removed {} final Resize nodes)",
                s.exposed, s.removed_nodes
            ));
        }
    }
    Ok(done)
}

/// Model folders that get an `<folder>_int8` twin (the default labeller's models).
pub const QUANTIZED: [&str; 2] = ["pydnet_indoor", "deeplabv3_ade20k"];

/// Model folders that also get an `<folder>_int7` twin, with 7-bit weights
/// ([`QuantizeOptions::AVX2`]): the depth model the labeller uses on x86 CPUs without VNNI,
/// where the 8-bit twin would saturate ONNX Runtime's u8×s8 kernels (the prior's 8-bit twin
/// runs there on exact u8×u8 kernels instead: its 7-bit twin cost 0.015 mean IoU on hospital,
/// docs/performance.md, "int8 without VNNI").
pub const QUANTIZED_AVX2: [&str; 1] = ["pydnet_indoor"];

/// Procedural scenes the int8 twins are calibrated on (seeds `0..16`).
pub const CALIBRATION_SCENES: usize = 16;

/// The int8 twin's folder name of model folder `folder`.
pub fn int8_name(folder: &str) -> String {
    format!("{folder}_int8")
}

/// The 7-bit (AVX2) twin's folder name of model folder `folder`.
pub fn int7_name(folder: &str) -> String {
    format!("{folder}_int7")
}

/// Quantises `models_dir/folder` into its int8 twin (`avx2`: its 7-bit twin) unless the twin
/// is newer than the float model; returns the lines to print.
fn quantize_twin(models_dir: &Path, folder: &str, avx2: bool) -> Result<Vec<String>, ImportError> {
    let src = models_dir.join(folder);
    let (name, opts, what) = if avx2 {
        (
            int7_name(folder),
            QuantizeOptions::AVX2,
            "int8, 7-bit weights",
        )
    } else {
        (int8_name(folder), QuantizeOptions::VNNI, "int8")
    };
    let dst = models_dir.join(&name);
    let fresh =
        as_new_as(&dst.join("model.onnx"), &src.join("model.onnx")) && is_model_folder(&dst);
    if fresh {
        return Ok(vec![format!(
            "  {name}: {} ({what}, up to date)",
            dst.display()
        )]);
    }
    let scenes = procedural_scenes(CALIBRATION_SCENES);
    match quantize_folder_with(&src, &dst, &name, &scenes, "procedural indoor scenes", &opts) {
        Ok(st) => Ok(vec![format!(
            "  {name}: {} ({what}: {} Conv, {} other ops, {} activations; calibrated on {} procedural scenes)",
            dst.display(),
            st.convs,
            st.other_ops,
            st.activations,
            st.images
        )]),
        Err(QuantizeFolderError::Quantize(QuantizeError::NothingToQuantize)) => {
            Ok(vec![format!("  {name}: not written ({folder} has no convolution to quantise)")])
        }
        Err(source) => Err(ImportError::Quantize {
            folder: folder.to_string(),
            source,
        }),
    }
}

/// `true` when both files exist and `dst` was modified no earlier than `src`.
fn as_new_as(dst: &Path, src: &Path) -> bool {
    let mtime = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    matches!((mtime(dst), mtime(src)), (Some(d), Some(s)) if d >= s)
}

/// `true` when `dst` exists, is at least as new as `src` and already has every edit.
fn up_to_date(folder: &str, src: &Path, dst: &Path) -> bool {
    if !as_new_as(dst, src) {
        return false;
    }
    match OnnxModel::load(dst) {
        Ok(mut m) => apply_edits(folder, &mut m).is_ok_and(|d| d.is_empty()),
        Err(_) => false,
    }
}

/// Imports the models of [`presets::shared`] found in `from` into `models_dir`; returns one
/// line per model (and per skipped file) to print.
pub fn import_shared(from: &Path, models_dir: &Path) -> Result<Vec<String>, ImportError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ImportError::Io { path, source }
    };
    let onnx = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ImportError::Onnx { path, source }
    };
    let mut lines = Vec::new();
    let mut found = 0;
    let shared = presets::shared();
    for (file, folder, mut manifest) in shared.iter().cloned() {
        let src = from.join(file);
        if !src.is_file() {
            lines.push(format!("  {file}: not in {}, skipped", from.display()));
            continue;
        }
        found += 1;
        let dir = models_dir.join(folder);
        let dst = dir.join("model.onnx");
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        if !up_to_date(folder, &src, &dst) {
            let mut m = OnnxModel::load(&src).map_err(onnx(&src))?;
            let edits = apply_edits(folder, &mut m).map_err(onnx(&src))?;
            // Written rather than copied: `fs::copy` would carry a read-only mode over.
            let _ = std::fs::remove_file(&dst);
            if edits.is_empty() {
                let bytes = std::fs::read(&src).map_err(io(&src))?;
                std::fs::write(&dst, bytes).map_err(io(&dst))?;
            } else {
                m.save(&dst).map_err(onnx(&dst))?;
            }
            for e in edits {
                lines.push(format!("  {folder}: {e}"));
            }
        }
        manifest.file = "model.onnx".into();
        // Rewritten only when it changed: the folders derived from this one (the realtime prior,
        // the fast default segmenter, `<prior>_walkable`) are redone when it is newer than theirs.
        if freespace_labeller::models::Manifest::load(&dir).ok().as_ref() != Some(&manifest) {
            manifest.save(&dir)?;
        }
        lines.push(format!(
            "  {folder}: {} ({})",
            dst.display(),
            manifest.role.as_str()
        ));
        if QUANTIZED.contains(&folder) {
            lines.extend(quantize_twin(models_dir, folder, false)?);
        }
        if QUANTIZED_AVX2.contains(&folder) {
            lines.extend(quantize_twin(models_dir, folder, true)?);
        }
        if folder == "deeplabv3_ade20k" {
            let fdir = models_dir.join("deeplabv3_ade20k_features");
            presets::deeplab_features("../deeplabv3_ade20k/model.onnx").save(&fdir)?;
            lines.push(format!(
                "  deeplabv3_ade20k_features: {} (features, same file)",
                fdir.display()
            ));
        }
    }
    if found == 0 {
        return Err(ImportError::NothingFound {
            from: from.to_path_buf(),
            expected: shared.iter().map(|(f, _, _)| f.to_string()).collect(),
        });
    }
    Ok(lines)
}

/// Writes the realtime profile's semantic prior beside each installed prior it has a twin of
/// ([`freespace_labeller::policy::REALTIME_PRIOR_SOURCES`]): `<prior>_<W>x<H>`
/// ([`freespace_labeller::policy::realtime_prior_folder`]), the same DeepLab weights rewritten
/// to run at [`freespace_labeller::policy::REALTIME_PRIOR_SIZE`]
/// ([`crate::deeplab::export_prior`]). An existing twin is rewritten only when its source's
/// model file or manifest is newer. Returns a line per folder.
pub fn derive_realtime_priors(models_dir: &Path) -> Result<Vec<String>, ImportError> {
    use freespace_labeller::models::{manifest::manifest_path, Manifest, Role};
    use freespace_labeller::policy::{
        realtime_prior_folder, REALTIME_PRIOR_OUTPUT_STRIDE, REALTIME_PRIOR_SIZE,
        REALTIME_PRIOR_SOURCES,
    };
    let os = if REALTIME_PRIOR_OUTPUT_STRIDE == 16 {
        crate::deeplab::OutputStride::Sixteen
    } else {
        crate::deeplab::OutputStride::Eight
    };
    let mut lines = Vec::new();
    for src in REALTIME_PRIOR_SOURCES {
        let dir = models_dir.join(src);
        let Ok(prior) = Manifest::load(&dir) else {
            continue;
        };
        if prior.role != Role::SemanticPrior {
            continue;
        }
        let name = realtime_prior_folder(src);
        let out = models_dir.join(&name);
        let (file, src_file) = (out.join("model.onnx"), prior.model_file(&dir));
        // A twin written at another output stride (the policy's constant changed) is stale.
        let same_stride = Manifest::load(&out).is_ok_and(|m| {
            m.description.contains(&format!("output stride {}", os.pixels()))
        });
        if is_model_folder(&out)
            && same_stride
            && as_new_as(&file, &src_file)
            && as_new_as(&manifest_path(&out), &manifest_path(&dir))
        {
            lines.push(format!("  {name}: present"));
            // Its int8 twin, the realtime profile's prior where int8 pays (VNNI, and AVX2 on
            // exact u8×u8 kernels); redone when older than the twin it quantises.
            lines.extend(quantize_twin(models_dir, &name, false)?);
            continue;
        }
        let (w, h) = REALTIME_PRIOR_SIZE;
        let derive = |message: String| ImportError::Derive {
            folder: name.clone(),
            message,
        };
        let (m, manifest) = crate::deeplab::export_prior(&dir, w, h, os, "model.onnx")
            .map_err(|e| derive(e.to_string()))?;
        std::fs::create_dir_all(&out).map_err(|e| derive(e.to_string()))?;
        let _ = std::fs::remove_file(&file);
        m.save(&file).map_err(|source| ImportError::Onnx {
            path: file.clone(),
            source,
        })?;
        manifest.save(&out)?;
        lines.push(format!(
            "  {name}: semantic prior = {src} at {w}x{h}, output stride {} (the realtime profile's; same weights)",
            os.pixels()
        ));
        lines.extend(quantize_twin(models_dir, &name, false)?);
    }
    Ok(lines)
}

/// Writes the fast default segmenter beside each installed prior it has a source of
/// ([`freespace_labeller::policy::FAST_SEGMENTER_SOURCES`]): `<prior>_walkable_<size>`
/// ([`freespace_labeller::policy::fast_segmenter_folder`]), the prior's walkable-ground
/// classes as a segmenter at [`freespace_labeller::policy::FAST_SEGMENTER_SIZE`] and output
/// stride [`freespace_labeller::policy::FAST_SEGMENTER_OUTPUT_STRIDE`], same weights, no
/// training ([`crate::deeplab::export_walkable_segmenter`]; float only, like the realtime
/// prior). An existing folder is rewritten only when its source's model file or manifest is
/// newer, or it was written at another size or stride. Returns a line per folder.
pub fn derive_fast_segmenters(models_dir: &Path) -> Result<Vec<String>, ImportError> {
    use freespace_labeller::models::{manifest::manifest_path, Manifest, Role};
    use freespace_labeller::policy::{
        fast_segmenter_folder, FAST_SEGMENTER_OUTPUT_STRIDE, FAST_SEGMENTER_SIZE,
        FAST_SEGMENTER_SOURCES,
    };
    let os = if FAST_SEGMENTER_OUTPUT_STRIDE == 16 {
        crate::deeplab::OutputStride::Sixteen
    } else {
        crate::deeplab::OutputStride::Eight
    };
    let (w, h) = FAST_SEGMENTER_SIZE;
    let mut lines = Vec::new();
    for src in FAST_SEGMENTER_SOURCES {
        let dir = models_dir.join(src);
        let Ok(prior) = Manifest::load(&dir) else {
            continue;
        };
        if prior.role != Role::SemanticPrior {
            continue;
        }
        let name = fast_segmenter_folder(src);
        let out = models_dir.join(&name);
        let (file, src_file) = (out.join("model.onnx"), prior.model_file(&dir));
        let same_config = Manifest::load(&out).is_ok_and(|m| {
            m.role == Role::Segmenter
                && m.description.contains(&format!(
                    "at {w}x{h} letterbox, backbone output stride {}",
                    os.pixels()
                ))
        });
        if is_model_folder(&out)
            && same_config
            && as_new_as(&file, &src_file)
            && as_new_as(&manifest_path(&out), &manifest_path(&dir))
        {
            lines.push(format!("  {name}: present"));
            continue;
        }
        let derive = |message: String| ImportError::Derive {
            folder: name.clone(),
            message,
        };
        let (m, manifest) =
            crate::deeplab::export_walkable_segmenter(&dir, (w, h), os, &name, "model.onnx")
                .map_err(|e| derive(e.to_string()))?;
        std::fs::create_dir_all(&out).map_err(|e| derive(e.to_string()))?;
        let _ = std::fs::remove_file(manifest_path(&out));
        let _ = std::fs::remove_file(&file);
        m.save(&file).map_err(|source| ImportError::Onnx {
            path: file.clone(),
            source,
        })?;
        // The manifest last: a folder without one is not a model, so an interrupted run is redone.
        manifest.save(&out)?;
        lines.push(format!(
            "  {name}: segmenter = {src}'s walkable-ground classes at {w}x{h}, output stride {} (the default segmenter until one is trained; same weights)",
            os.pixels()
        ));
    }
    Ok(lines)
}

/// Writes `<prior>_walkable`, a segmenter manifest over each installed semantic prior's
/// walkable-ground classes ([`presets::walkable_segmenter`]: same ONNX file, no copy, no
/// training), so `method=model` and `freespace predict` work on every install with a prior.
/// An existing folder is rewritten only when its prior's manifest is newer. Returns a line per
/// folder.
pub fn derive_walkable_segmenters(models_dir: &Path) -> Result<Vec<String>, ManifestError> {
    use freespace_labeller::models::{discover, manifest::manifest_path, Manifest, Role};
    let mut lines = Vec::new();
    for dir in discover(models_dir) {
        let Some(folder) = dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        let Ok(prior) = Manifest::load(&dir) else {
            continue;
        };
        // The realtime profile's smaller twin of a prior is not a segmenter of its own.
        let twin = freespace_labeller::policy::REALTIME_PRIOR_SOURCES.iter().any(|p| {
            let t = freespace_labeller::policy::realtime_prior_folder(p);
            folder == t || folder == int8_name(&t)
        });
        if prior.role != Role::SemanticPrior || twin {
            continue;
        }
        let Some(seg) = presets::walkable_segmenter(&prior, &folder) else {
            continue;
        };
        let name = seg.name.clone().unwrap_or_default();
        let out = models_dir.join(&name);
        let mtime = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
        if is_model_folder(&out) && mtime(&manifest_path(&out)) >= mtime(&manifest_path(&dir)) {
            lines.push(format!("  {name}: present"));
            continue;
        }
        seg.save(&out)?;
        lines.push(format!(
            "  {name}: segmenter = {folder}'s walkable-ground classes (same model file)"
        ));
    }
    Ok(lines)
}
