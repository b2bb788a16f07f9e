//! `freespace train --arch frozen-head`, the orchestration: a frozen ONNX `cnn_map` features
//! model run once per image view through ONNX Runtime (features cached), the all-MLP head
//! trained on the cache in candle ([`freespace_train::head`]), and the export of backbone +
//! head as one segmenter folder. The front end only parses arguments and reports progress.

use std::path::{Path, PathBuf};
use std::time::Instant;

use freespace_labeller::models::manifest::{FeatureKind, SizePolicy};
use freespace_labeller::models::preprocess::normalize_unit_chw;
use freespace_labeller::models::Manifest;
use freespace_labeller::runtime::{self, SessionConfig};
use freespace_train::candle_core::{Device, Tensor};
use freespace_train::data::{self, Augment, Fit, Sample};
use freespace_train::head::{self, CachedView, FrozenHeadTask};
use freespace_train::params::Params;
use freespace_train::rng::Rng;

use crate::deeplab::{self, OutputStride};
use crate::export::{export_frozen_head_on, frozen_head_manifest, manifest_fit, ExportError};
use crate::OnnxModel;

/// Why the frozen-head pipeline failed, in the user's terms.
#[derive(Debug, thiserror::Error)]
pub enum FrozenHeadError {
    /// The features folder has no readable manifest.
    #[error("features model {dir}: {message}")]
    Manifest {
        /// The folder.
        dir: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The folder's model is not a `cnn_map` features model.
    #[error("{dir} is not usable for --arch frozen-head: {message}")]
    NotCnnFeatures {
        /// The folder.
        dir: PathBuf,
        /// What it is instead.
        message: String,
    },
    /// The features model cannot be exported with the requested input.
    #[error("features model {dir} cannot be exported at --export-size {width}x{height}: {reason}; {fix}")]
    ExportSize {
        /// The features folder.
        dir: PathBuf,
        /// Requested width.
        width: usize,
        /// Requested height.
        height: usize,
        /// Why not.
        reason: String,
        /// What to do.
        fix: String,
    },
    /// The features model cannot take a `size`² input.
    #[error("features model {dir} cannot serve --size {size}: {reason}; {fix}")]
    InputPolicy {
        /// The folder.
        dir: PathBuf,
        /// The requested square size.
        size: usize,
        /// What its input policy allows.
        reason: String,
        /// What to do.
        fix: String,
    },
    /// ONNX Runtime could not start or run the model.
    #[error("features model {dir}: {message}")]
    Runtime {
        /// The folder.
        dir: PathBuf,
        /// ONNX Runtime's message.
        message: String,
    },
    /// The model's outputs are not feature maps.
    #[error("features model {dir}: output {output} has shape {shape:?}, expected [1,C,h,w]")]
    OutputShape {
        /// The folder.
        dir: PathBuf,
        /// Output name.
        output: String,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// There is nothing to train on.
    #[error("no training images")]
    NoTrainingData,
    /// Training (candle) failed.
    #[error(transparent)]
    Train(#[from] freespace_train::TrainError),
    /// The export failed.
    #[error(transparent)]
    Export(#[from] ExportError),
    /// The exported model or its manifest could not be written.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The error.
        message: String,
    },
}

type Result<T> = std::result::Result<T, FrozenHeadError>;

/// Settings of the frozen-head pipeline. Defaults are `freespace train`'s.
#[derive(Debug, Clone, PartialEq)]
pub struct FrozenHeadConfig {
    /// The features model folder (manifest role `features`, kind `cnn_map`).
    pub features_dir: PathBuf,
    /// Square training and export size in pixels (default 224, the paper's).
    pub size: usize,
    /// Cached views per training image: 1 plain, 1 flipped, the rest scale-crop + colour
    /// jitter + random flip (default 4: enough variety at a 4× caching cost).
    pub views: usize,
    /// Decoder channels (default 256, SegFormer-B0's).
    pub head_dim: usize,
    /// Seed of the head's initialisation and the views' augmentation.
    pub seed: u64,
    /// ONNX Runtime threads for feature caching (0 = one per core).
    pub threads: usize,
    /// Stretch or letterbox the views (default letterbox: the photo's aspect ratio is kept, as
    /// the exported manifest then feeds it).
    pub fit: Fit,
    /// The exported model's fixed `(width, height)` input (default `None`: the training
    /// square). The head is convolutional, so a head trained on letterboxed squares runs on a
    /// camera-shaped input, e.g. 225×169 for 4:3 frames, without computing the padding.
    pub export_size: Option<(usize, usize)>,
    /// The DeepLab features graph's output stride (default 8, as published; 16 is about 1.8×
    /// faster). Other backbones take only the default.
    pub output_stride: OutputStride,
}

impl FrozenHeadConfig {
    /// The defaults for a features folder.
    pub fn new(features_dir: PathBuf) -> Self {
        Self {
            features_dir,
            size: 224,
            views: 4,
            head_dim: 256,
            seed: 0,
            threads: 0,
            fit: Fit::Letterbox,
            export_size: None,
            output_stride: OutputStride::Eight,
        }
    }
}

/// A `cnn_map` features model opened for caching: session, manifest, ONNX file.
pub struct FeatureBackbone {
    session: ort::session::Session,
    manifest: Manifest,
    onnx: PathBuf,
    dir: PathBuf,
    /// The graph the session runs: the file's, or the DeepLab graph rewritten to the size.
    graph: OnnxModel,
    /// The model's own fixed side when it was rewritten for another size.
    resized_from: Option<u32>,
    /// The DeepLab output stride the graph runs at.
    output_stride: OutputStride,
}

impl std::fmt::Debug for FeatureBackbone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureBackbone")
            .field("dir", &self.dir)
            .field("onnx", &self.onnx)
            .finish()
    }
}

/// Checks, before any work, that a features model's input policy can serve a `size`² input:
/// a fixed-size model only at its own (square) size, a `multiple_of` model at multiples of its
/// multiple.
pub fn check_input_policy(dir: &Path, manifest: &Manifest, size: usize) -> Result<()> {
    let err = |reason: String, fix: String| FrozenHeadError::InputPolicy {
        dir: dir.to_path_buf(),
        size,
        reason,
        fix,
    };
    match manifest.input.size {
        SizePolicy::Fixed { width, height } if width == height && width as usize == size => Ok(()),
        SizePolicy::Fixed { width, height } if width == height => Err(err(
            format!("its input is fixed at {width}×{height} (manifest [input] size)"),
            format!("use --size {width}, or a features model with a multiple_of input policy"),
        )),
        SizePolicy::Fixed { width, height } => Err(err(
            format!("its input is fixed at {width}×{height}, not square"),
            "use a features model with a square or multiple_of input policy".into(),
        )),
        SizePolicy::MultipleOf { multiple, .. }
            if multiple == 0 || size % multiple as usize == 0 =>
        {
            Ok(())
        }
        SizePolicy::MultipleOf { multiple, .. } => {
            let m = multiple as usize;
            let lower = (size / m).max(1) * m;
            Err(err(
                format!("its input sides must be multiples of {m}"),
                format!("use --size {lower} or {}", lower + m),
            ))
        }
    }
}

/// Checks a features folder without running it: a readable manifest, `cnn_map` features,
/// an input policy that serves `size`². Returns the manifest. Call it before loading images.
pub fn check(dir: &Path, size: usize) -> Result<Manifest> {
    check_with(dir, size, OutputStride::Eight)
}

/// [`check`] at a DeepLab output stride: a stride other than 8 needs the DeepLab graph and
/// sides `16k + 1`.
pub fn check_with(dir: &Path, size: usize, os: OutputStride) -> Result<Manifest> {
    let manifest = Manifest::load(dir).map_err(|e| FrozenHeadError::Manifest {
        dir: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    let not_cnn = |message: String| FrozenHeadError::NotCnnFeatures {
        dir: dir.to_path_buf(),
        message,
    };
    let spec = manifest.features.as_ref().ok_or_else(|| {
        not_cnn(format!(
            "its role is {}, not features",
            manifest.role.as_str()
        ))
    })?;
    if spec.kind != FeatureKind::CnnMap {
        return Err(not_cnn(format!(
                "it has {:?} features; the head needs cnn_map feature maps [1,C,h,w] (e.g. efficientnet_lite0)",
                spec.kind
            )));
    }
    let policy = check_input_policy(dir, &manifest, size);
    if os != OutputStride::Eight {
        let is_deeplab = matches!(manifest.input.size, SizePolicy::Fixed { .. })
            && deeplab::read_graph(&manifest.model_file(dir)).is_ok();
        if !is_deeplab {
            return Err(FrozenHeadError::InputPolicy {
                dir: dir.to_path_buf(),
                size,
                reason: format!("output stride {} applies to the DeepLab features graph only", os.pixels()),
                fix: "drop --output-stride, or use --features deeplabv3_ade20k_features".into(),
            });
        }
        os.check_side(size).map_err(|e| FrozenHeadError::InputPolicy {
            dir: dir.to_path_buf(),
            size,
            reason: e.to_string(),
            fix: "use --size 225, 257, 289 or 321".into(),
        })?;
        return Ok(manifest);
    }
    match policy {
        Ok(()) => Ok(manifest),
        Err(e) => match manifest.input.size {
            SizePolicy::Fixed { width, height }
                if width == height && deeplab::read_graph(&manifest.model_file(dir)).is_ok() =>
            {
                // The ADE20K DeepLab graph: rewritten to the size at open.
                freespace_train::deeplab::check_size(size).map_err(|_| {
                    FrozenHeadError::InputPolicy {
                        dir: dir.to_path_buf(),
                        size,
                        reason: format!(
                            "it is the DeepLab graph (fixed at {width}×{height}), which is rewritten only to sizes 8k + 1"
                        ),
                        fix: "use --size 225, 257, 321 or 513".into(),
                    }
                })?;
                Ok(manifest)
            }
            _ => Err(e),
        },
    }
}

/// Checks, before any work, that the features model can be exported with a `(width, height)`
/// input: a `multiple_of` model at multiples of its multiple, the fixed-size DeepLab graph at
/// sides `8k + 1`, another fixed-size model only at its own size.
pub fn check_export_size(dir: &Path, manifest: &Manifest, (width, height): (usize, usize)) -> Result<()> {
    let err = |reason: String, fix: String| FrozenHeadError::ExportSize {
        dir: dir.to_path_buf(),
        width,
        height,
        reason,
        fix,
    };
    if width == 0 || height == 0 {
        return Err(err("a side is zero".into(), "use e.g. --export-size 225x169".into()));
    }
    match manifest.input.size {
        SizePolicy::Fixed { width: fw, height: fh } if (fw as usize, fh as usize) == (width, height) => Ok(()),
        SizePolicy::Fixed { width: fw, height: fh } => {
            if deeplab::read_graph(&manifest.model_file(dir)).is_err() {
                return Err(err(
                    format!("its input is fixed at {fw}×{fh}"),
                    format!("use --export-size {fw}x{fh}"),
                ));
            }
            if [width, height].iter().any(|&v| freespace_train::deeplab::check_size(v).is_err()) {
                return Err(err(
                    "it is the DeepLab graph, rewritten only to sides 8k + 1".into(),
                    "use e.g. --export-size 225x169 or 257x193 (4:3)".into(),
                ));
            }
            Ok(())
        }
        SizePolicy::MultipleOf { multiple, .. }
            if multiple == 0 || (width.is_multiple_of(multiple as usize) && height.is_multiple_of(multiple as usize)) =>
        {
            Ok(())
        }
        SizePolicy::MultipleOf { multiple, .. } => Err(err(
            format!("its input sides must be multiples of {multiple}"),
            format!("use e.g. --export-size {}x{}", 7 * multiple, 5 * multiple),
        )),
    }
}

impl FeatureBackbone {
    /// Opens a features folder after [`check`]ing it.
    /// A fixed-size DeepLab features model asked for another size is rewritten to it
    /// ([`deeplab::export_features`]).
    pub fn open(dir: &Path, size: usize, threads: usize) -> Result<Self> {
        Self::open_with(dir, size, threads, OutputStride::Eight)
    }

    /// [`FeatureBackbone::open`] with the DeepLab graph at output stride `os`.
    pub fn open_with(dir: &Path, size: usize, threads: usize, os: OutputStride) -> Result<Self> {
        let mut manifest = check_with(dir, size, os)?;
        let onnx = manifest.model_file(dir);
        let rt = |e: &dyn std::fmt::Display| FrozenHeadError::Runtime {
            dir: dir.to_path_buf(),
            message: e.to_string(),
        };
        runtime::init().map_err(|e| rt(&format!("{e} (run scripts/setup.sh)")))?;
        let (graph, resized_from) = match manifest.input.size {
            SizePolicy::Fixed { width, .. } if width as usize != size || os != OutputStride::Eight => {
                let g = deeplab::export_features(&onnx, (size, size), os).map_err(|e| rt(&e))?;
                manifest.input.size = SizePolicy::Fixed {
                    width: size as u32,
                    height: size as u32,
                };
                (g, Some(width))
            }
            _ => (OnnxModel::load(&onnx).map_err(|e| rt(&e))?, None),
        };
        let session =
            runtime::session_from_bytes(&graph.to_bytes(), &SessionConfig::with_threads(threads))
                .map_err(|e| rt(&e))?;
        Ok(Self {
            session,
            manifest,
            onnx,
            dir: dir.to_path_buf(),
            graph,
            resized_from,
            output_stride: os,
        })
    }

    /// The model's own fixed side when it was rewritten to the training size.
    pub fn resized_from(&self) -> Option<u32> {
        self.resized_from
    }

    /// The DeepLab output stride the features graph runs at.
    pub fn output_stride(&self) -> OutputStride {
        self.output_stride
    }

    /// The backbone graph for a `(width, height)` input: the session's graph at the training
    /// square, the DeepLab graph rewritten to another size, or the file of a `multiple_of`
    /// model (the export sets its input dims).
    fn graph_at(&self, size: usize, (width, height): (usize, usize)) -> Result<OnnxModel> {
        let rt = |e: &dyn std::fmt::Display| FrozenHeadError::Runtime {
            dir: self.dir.clone(),
            message: e.to_string(),
        };
        if (width, height) == (size, size) {
            return Ok(self.graph.clone());
        }
        let own = Manifest::load(&self.dir).map_err(|e| rt(&e))?;
        check_export_size(&self.dir, &own, (width, height))?;
        match own.input.size {
            SizePolicy::Fixed { .. } => {
                deeplab::export_features(&self.onnx, (width, height), self.output_stride)
                    .map_err(|e| rt(&e))
            }
            SizePolicy::MultipleOf { .. } => Ok(self.graph.clone()),
        }
    }

    /// The model's manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Feature maps (finest first) of a CHW `[0,1]` RGB view of `size`².
    pub fn features(&mut self, chw: &[f32], size: usize) -> Result<Vec<Tensor>> {
        let rt = |e: &dyn std::fmt::Display| FrozenHeadError::Runtime {
            dir: self.dir.clone(),
            message: e.to_string(),
        };
        let x = normalize_unit_chw(chw, &self.manifest.input);
        let t = ort::value::Tensor::from_array(([1usize, 3, size, size], x.into_boxed_slice()))
            .map_err(|e| rt(&e))?;
        let name = self.manifest.input.name.clone();
        let outs = self
            .session
            .run(ort::inputs![name.as_str() => t])
            .map_err(|e| rt(&e))?;
        let mut feats = Vec::new();
        for o in self.manifest.output_names() {
            let (shape, data) = outs[o.as_str()].try_extract_tensor::<f32>().map_err(|e| {
                FrozenHeadError::Runtime {
                    dir: self.dir.clone(),
                    message: format!("output {o}: {e}"),
                }
            })?;
            let dims: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
            if dims.len() != 4 {
                return Err(FrozenHeadError::OutputShape {
                    dir: self.dir.clone(),
                    output: o.clone(),
                    shape: dims,
                });
            }
            feats.push(
                Tensor::from_vec(data.to_vec(), dims, &Device::Cpu)
                    .map_err(freespace_train::TrainError::from)?,
            );
        }
        Ok(feats)
    }
}

/// A frozen-head training run ready to start: the cached task, the initial head, and what the
/// export needs.
pub struct PreparedHead {
    /// The task for [`freespace_train::trainer::train`].
    pub task: FrozenHeadTask,
    /// The head's initial parameters.
    pub params: Params,
    /// The features model (kept for the export).
    pub backbone: FeatureBackbone,
    /// Input pixels per cell of the finest feature map.
    pub stride: u32,
    /// Shapes of one view's feature maps (for the log).
    pub feature_shapes: Vec<Vec<usize>>,
    /// Views cached.
    pub views_cached: usize,
    /// Seconds spent caching.
    pub cache_s: f64,
    /// How the views were fitted (for the export's manifest).
    pub fit: Fit,
    /// The export's `(width, height)` ([`FrozenHeadConfig::export_size`]).
    pub export_size: Option<(usize, usize)>,
}

/// Opens the features model (checking it first), caches `cfg.views` views of every training
/// image and one plain view of every validation image, and initialises the head.
pub fn prepare(cfg: &FrozenHeadConfig, train: &[Sample], val: &[Sample]) -> Result<PreparedHead> {
    let mut bb =
        FeatureBackbone::open_with(&cfg.features_dir, cfg.size, cfg.threads, cfg.output_stride)?;
    if let Some(es) = cfg.export_size {
        let own = Manifest::load(&cfg.features_dir).map_err(|e| FrozenHeadError::Manifest {
            dir: cfg.features_dir.clone(),
            message: e.to_string(),
        })?;
        check_export_size(&cfg.features_dir, &own, es)?;
    }
    if train.is_empty() {
        return Err(FrozenHeadError::NoTrainingData);
    }
    let t = Instant::now();
    let mut rng = Rng::stream(cfg.seed, 0xFEA7);
    let views = cfg.views.max(1);
    let size = cfg.size;
    let mut train_v = Vec::with_capacity(train.len());
    for s in train {
        let mut vs = Vec::with_capacity(views);
        for v in 0..views {
            let aug = match v {
                0 => Augment::NONE,
                1 => Augment {
                    flip: false,
                    ..Augment::NONE
                },
                _ => Augment::TRAIN,
            };
            // View 1 is view 0 mirrored (letterbox content stays at the top left).
            let (img, target) = if v == 1 {
                data::view_flipped(s, size, cfg.fit)
            } else {
                data::view(s, size, aug, cfg.fit, &mut rng)
            };
            vs.push(CachedView {
                feats: bb.features(&img, size)?,
                target,
            });
        }
        train_v.push(vs);
    }
    let mut val_v = Vec::with_capacity(val.len());
    for s in val {
        let (img, target) = data::view(s, size, Augment::NONE, cfg.fit, &mut rng);
        val_v.push(CachedView {
            feats: bb.features(&img, size)?,
            target,
        });
    }
    let views_cached = train_v.len() * views + val_v.len();
    let cache_s = t.elapsed().as_secs_f64();
    let first = train_v
        .first()
        .and_then(|v| v.first())
        .ok_or(FrozenHeadError::NoTrainingData)?;
    let feature_shapes: Vec<Vec<usize>> = first.feats.iter().map(|f| f.dims().to_vec()).collect();
    let chans: Vec<usize> = feature_shapes.iter().map(|d| d[1]).collect();
    let finest = feature_shapes.first().map(|d| d[2]).unwrap_or(1).max(1);
    let stride = u32::try_from((size + finest / 2) / finest).unwrap_or(u32::MAX);
    let params = head::init_head(&chans, cfg.head_dim, cfg.seed)?;
    Ok(PreparedHead {
        task: FrozenHeadTask {
            train: train_v,
            val: val_v,
            size,
        },
        params,
        backbone: bb,
        stride,
        feature_shapes,
        views_cached,
        cache_s,
        fit: cfg.fit,
        export_size: cfg.export_size,
    })
}

/// Exports backbone + trained head as `out` (an `.onnx` file) with its segmenter manifest in
/// the same folder; returns the manifest's path. `features_name` names the backbone folder in
/// the manifest's description.
pub fn export(prepared: &PreparedHead, features_name: &str, out: &Path) -> Result<PathBuf> {
    let bb = &prepared.backbone;
    let size = prepared.task.size;
    let (width, height) = prepared.export_size.unwrap_or((size, size));
    let model = export_frozen_head_on(
        bb.graph_at(size, (width, height))?,
        &bb.onnx.display().to_string(),
        &bb.manifest,
        &prepared.params.to_host()?,
        (width, height),
    )?;
    model.save(out).map_err(|e| FrozenHeadError::Write {
        path: out.to_path_buf(),
        message: e.to_string(),
    })?;
    let file = out
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("model.onnx");
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut m = frozen_head_manifest(
        &bb.manifest,
        features_name,
        &bb.onnx,
        file,
        prepared.task.size,
        prepared.stride,
    );
    m.input.fit = manifest_fit(prepared.fit);
    m.input.size = SizePolicy::Fixed {
        width: width as u32,
        height: height as u32,
    };
    m.save(dir).map_err(|e| FrozenHeadError::Write {
        path: dir.join("manifest.toml"),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use freespace_labeller::models::manifest::presets;

    fn manifest(size: SizePolicy) -> Manifest {
        let mut m = presets::efficientnet_lite0();
        m.input.size = size;
        m
    }

    #[test]
    fn input_policy_is_checked_before_any_work() {
        let d = Path::new("models/deeplabv3_ade20k_features");
        let fixed = manifest(SizePolicy::Fixed {
            width: 513,
            height: 513,
        });
        assert!(check_input_policy(d, &fixed, 513).is_ok());
        let e = check_input_policy(d, &fixed, 224).unwrap_err().to_string();
        assert!(
            e.contains("fixed at 513×513") && e.contains("--size 513"),
            "{e}"
        );
        let m32 = manifest(SizePolicy::MultipleOf {
            multiple: 32,
            long_side: 640,
        });
        assert!(check_input_policy(d, &m32, 224).is_ok());
        let e = check_input_policy(d, &m32, 240).unwrap_err().to_string();
        assert!(
            e.contains("multiples of 32") && e.contains("--size 224 or 256"),
            "{e}"
        );
        let rect = manifest(SizePolicy::Fixed {
            width: 640,
            height: 480,
        });
        assert!(check_input_policy(d, &rect, 640)
            .unwrap_err()
            .to_string()
            .contains("not square"));
    }
}
