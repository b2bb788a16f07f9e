//! The model layer: ONNX models with a [`manifest`] each, loaded into ONNX Runtime and run on
//! `RgbImage`s. Four roles:
//!
//! - [`DepthModel`]: RGB → [`DepthMap`] at the image size (depth-like: disparity is inverted;
//!   [`DepthScale::Relative`] unless the manifest says `metric_depth`);
//! - [`FeatureModel`]: RGB → one [`FeatureGrid`] per output (ViT tokens without CLS/register
//!   tokens, or CNN maps), channel-major, covering the image;
//! - [`SegmenterModel`]: RGB → [`Segmentation`] of the free-space class at the image size;
//! - [`SemanticPriorModel`]: RGB → [`Segmentation`] of the union of floor-like classes.
//!
//! Every loader checks the session's inputs and outputs against the manifest when it opens
//! the model and reports a [`ModelError`] that lists what the model really has.

pub mod check;
pub mod manifest;
pub mod preprocess;

use std::path::{Path, PathBuf};
use std::time::Instant;

use freespace_core::image::{DepthMap, DepthScale, ImageError, Mask, RgbImage};
use ort::session::Session;
use ort::value::{Tensor, ValueType};
use thiserror::Error;

use crate::runtime::{self, RuntimeError, SessionConfig};
pub use manifest::{
    Activation, ColorRange, DepthKind, FeatureKind, Fit, InputSpec, Layout, LogitGrid, Manifest,
    ManifestError, Role, SizePolicy, MANIFEST_FILE,
};
pub use preprocess::Plan;

/// Errors of the model layer.
#[derive(Debug, Error)]
pub enum ModelError {
    /// The manifest is missing, unreadable or invalid.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// The ONNX file named by the manifest does not exist.
    #[error("model file {path} (named by {manifest}) does not exist")]
    ModelFileMissing {
        /// The missing file.
        path: PathBuf,
        /// The manifest naming it.
        manifest: PathBuf,
    },
    /// ONNX Runtime could not be loaded or rejected the model.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// The manifest's role is not the one the loader needs.
    #[error("model '{model}' has role {found}, but a {expected} model is needed")]
    WrongRole {
        /// Model name.
        model: String,
        /// Role needed.
        expected: &'static str,
        /// Role in the manifest.
        found: &'static str,
    },
    /// The manifest names an input the graph does not have.
    #[error("model '{model}' has no input '{name}'; its inputs are: {}", .available.join("; "))]
    UnknownInput {
        /// Model name.
        model: String,
        /// The name in the manifest.
        name: String,
        /// The graph's inputs (`name dtype[shape]`).
        available: Vec<String>,
    },
    /// The manifest names an output the graph does not have.
    #[error("model '{model}' has no output '{name}'; its outputs are: {}", .available.join("; "))]
    UnknownOutput {
        /// Model name.
        model: String,
        /// The name in the manifest.
        name: String,
        /// The graph's outputs (`name dtype[shape]`).
        available: Vec<String>,
    },
    /// An input or output has an element type other than float32.
    #[error("model '{model}': {value} is {found}, but float32 is required")]
    WrongDtype {
        /// Model name.
        model: String,
        /// Which value (`input 'x'` / `output 'y'`).
        value: String,
        /// Its element type.
        found: String,
    },
    /// An input or output has the wrong rank or size.
    #[error("model '{model}': {value} has shape {found}, expected {expected}")]
    WrongShape {
        /// Model name.
        model: String,
        /// Which value.
        value: String,
        /// What the role needs.
        expected: String,
        /// What the model declares or produced.
        found: String,
    },
    /// Running the model failed.
    #[error("model '{model}' failed to run: {message}")]
    Run {
        /// Model name.
        model: String,
        /// What ONNX Runtime reported.
        message: String,
    },
    /// The input image is unusable (e.g. empty).
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// A feature grid, channel-major: `data[ch * h * w + y * w + x]`. Cell `(x, y)` covers image
/// pixels `[x·W/w, (x+1)·W/w) × [y·H/h, (y+1)·H/h)` for an image of `W × H`.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureGrid {
    /// Channels.
    pub c: usize,
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// `c · h · w` values.
    pub data: Vec<f32>,
}

impl FeatureGrid {
    /// The feature vector of cell `(x, y)`.
    pub fn at(&self, x: usize, y: usize) -> Vec<f32> {
        let plane = self.h * self.w;
        (0..self.c)
            .map(|ch| self.data[ch * plane + y * self.w + x])
            .collect()
    }
}

/// A per-pixel class result at the image size.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Probability of the selected class set (free space or floor-like), row-major.
    pub probability: Vec<f32>,
    /// Pixels whose arg-max class is in the set.
    pub argmax: Mask,
    /// Number of classes of the model.
    pub num_classes: usize,
}

/// Wall-clock time of the last prediction, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timing {
    /// Resize and normalisation.
    pub preprocess_ms: f64,
    /// ONNX Runtime.
    pub inference_ms: f64,
    /// Output conversion and resizing.
    pub postprocess_ms: f64,
}

/// One output tensor, copied out of ONNX Runtime.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputTensor {
    /// Output name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

/// One output tensor, borrowed from ONNX Runtime (see [`ModelHandle::run_with`]).
#[derive(Debug, Clone, PartialEq)]
pub struct OutputView<'a> {
    /// The model's name (for error messages).
    pub model: &'a str,
    /// Output name.
    pub name: &'a str,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: &'a [f32],
}

impl OutputView<'_> {
    /// A [`ModelError::WrongShape`] for this output.
    pub fn shape_error(&self, expected: &str) -> ModelError {
        ModelError::WrongShape {
            model: self.model.to_string(),
            value: format!("output '{}'", self.name),
            expected: expected.to_string(),
            found: ushape_str(&self.shape),
        }
    }
}

fn fmt_value(name: &str, dtype: &ValueType) -> String {
    format!("{name} {dtype}")
}

fn shape_str(s: &[i64]) -> String {
    let parts: Vec<String> = s
        .iter()
        .map(|&d| {
            if d < 0 {
                "?".to_string()
            } else {
                d.to_string()
            }
        })
        .collect();
    format!("[{}]", parts.join(","))
}

fn ushape_str(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    format!("[{}]", parts.join(","))
}

/// A loaded model: manifest, ONNX Runtime session, and the shared run logic.
#[derive(Debug)]
pub struct ModelHandle {
    name: String,
    manifest: Manifest,
    model_path: PathBuf,
    session: Session,
    long_side: Option<u32>,
    timing: Timing,
}

impl ModelHandle {
    /// Opens a model folder (or a manifest file path).
    pub fn open(path: &Path, config: &SessionConfig) -> Result<Self, ModelError> {
        let manifest_path = manifest::manifest_path(path);
        let manifest = Manifest::load(&manifest_path)?;
        let dir = manifest_path.parent().unwrap_or(Path::new("."));
        let fallback = dir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("model")
            .to_string();
        Self::from_manifest(manifest, dir, &manifest_path, &fallback, config)
    }

    /// Opens the model a parsed manifest describes; `base` is the folder `file` is relative to.
    pub fn from_manifest(
        manifest: Manifest,
        base: &Path,
        manifest_path: &Path,
        fallback_name: &str,
        config: &SessionConfig,
    ) -> Result<Self, ModelError> {
        let model_path = manifest.model_file(base);
        if !model_path.is_file() {
            return Err(ModelError::ModelFileMissing {
                path: model_path,
                manifest: manifest_path.to_path_buf(),
            });
        }
        let session = runtime::session_from_file(&model_path, config)?;
        Self::with_session(manifest, session, model_path, fallback_name)
    }

    /// Wraps an existing session (e.g. from in-memory bytes) after checking its I/O.
    pub fn with_session(
        manifest: Manifest,
        session: Session,
        model_path: PathBuf,
        fallback_name: &str,
    ) -> Result<Self, ModelError> {
        let name = manifest.display_name(fallback_name);
        let h = Self {
            name,
            manifest,
            model_path,
            session,
            long_side: None,
            timing: Timing::default(),
        };
        h.check_io()?;
        Ok(h)
    }

    /// Model name (manifest `name`, else the folder name).
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }
    /// The ONNX file.
    pub fn model_path(&self) -> &Path {
        &self.model_path
    }
    /// Timing of the last prediction.
    pub fn timing(&self) -> Timing {
        self.timing
    }
    /// Overrides the `multiple_of` long side (e.g. 336 for a ViT); `None` restores the manifest's.
    pub fn set_long_side(&mut self, long_side: Option<u32>) {
        self.long_side = long_side;
    }
    /// The graph's inputs as `name dtype[shape]`.
    pub fn input_descriptions(&self) -> Vec<String> {
        self.session
            .inputs()
            .iter()
            .map(|o| fmt_value(o.name(), o.dtype()))
            .collect()
    }
    /// The graph's outputs as `name dtype[shape]`.
    pub fn output_descriptions(&self) -> Vec<String> {
        self.session
            .outputs()
            .iter()
            .map(|o| fmt_value(o.name(), o.dtype()))
            .collect()
    }
    /// The tensor placement for an image of this size.
    pub fn plan(&self, width: usize, height: usize) -> Plan {
        preprocess::plan(&self.manifest.input, width, height, self.long_side)
    }

    fn require_role(&self, role: Role) -> Result<(), ModelError> {
        if self.manifest.role != role {
            return Err(ModelError::WrongRole {
                model: self.name.clone(),
                expected: role.as_str(),
                found: self.manifest.role.as_str(),
            });
        }
        Ok(())
    }

    fn check_io(&self) -> Result<(), ModelError> {
        let spec = &self.manifest.input;
        let Some(input) = self.session.inputs().iter().find(|i| i.name() == spec.name) else {
            return Err(ModelError::UnknownInput {
                model: self.name.clone(),
                name: spec.name.clone(),
                available: self.input_descriptions(),
            });
        };
        let value = format!("input '{}'", spec.name);
        let (ty, shape) = match input.dtype() {
            ValueType::Tensor { ty, shape, .. } => (*ty, shape.to_vec()),
            other => {
                return Err(ModelError::WrongDtype {
                    model: self.name.clone(),
                    value,
                    found: other.to_string(),
                })
            }
        };
        if ty != ort::value::TensorElementType::Float32 {
            return Err(ModelError::WrongDtype {
                model: self.name.clone(),
                value,
                found: ty.to_string(),
            });
        }
        let wrong = |expected: String| ModelError::WrongShape {
            model: self.name.clone(),
            value: value.clone(),
            expected,
            found: shape_str(&shape),
        };
        if !shape.is_empty() {
            if shape.len() != 4 || (shape[1] >= 0 && shape[1] != 3) || (shape[0] > 1) {
                return Err(wrong("[1,3,H,W] (NCHW RGB)".into()));
            }
            let (mh, mw) = (shape[2], shape[3]);
            match spec.size {
                SizePolicy::Fixed { width, height } => {
                    if (mh >= 0 && mh != height as i64) || (mw >= 0 && mw != width as i64) {
                        return Err(wrong(format!(
                            "[1,3,{height},{width}] as the manifest's fixed size says"
                        )));
                    }
                }
                SizePolicy::MultipleOf { .. } => {
                    if mh >= 0 || mw >= 0 {
                        return Err(wrong("dynamic H and W for size policy multiple_of (use policy = \"fixed\" for a fixed-size model)".into()));
                    }
                }
            }
        }
        let (ranks, what): (&[usize], &str) = match self.manifest.role {
            Role::Depth => (&[3, 4], "[1,1,H,W] or [1,H,W]"),
            Role::Features => match self.manifest.features.as_ref().map(|f| f.kind) {
                Some(FeatureKind::VitTokens) => (&[3], "[1,tokens,C]"),
                _ => (&[4], "[1,C,h,w]"),
            },
            Role::Segmenter | Role::SemanticPrior => (&[4], "[1,K,h,w]"),
        };
        for name in self.manifest.output_names() {
            let Some(out) = self.session.outputs().iter().find(|o| o.name() == name) else {
                return Err(ModelError::UnknownOutput {
                    model: self.name.clone(),
                    name,
                    available: self.output_descriptions(),
                });
            };
            let value = format!("output '{name}'");
            match out.dtype() {
                ValueType::Tensor { ty, shape, .. } => {
                    if *ty != ort::value::TensorElementType::Float32 {
                        return Err(ModelError::WrongDtype {
                            model: self.name.clone(),
                            value,
                            found: ty.to_string(),
                        });
                    }
                    if !shape.is_empty() && !ranks.contains(&shape.len()) {
                        return Err(ModelError::WrongShape {
                            model: self.name.clone(),
                            value,
                            expected: what.into(),
                            found: shape_str(shape),
                        });
                    }
                }
                other => {
                    return Err(ModelError::WrongDtype {
                        model: self.name.clone(),
                        value,
                        found: other.to_string(),
                    })
                }
            }
        }
        Ok(())
    }

    /// Runs the model on `image`; returns the placement and the manifest's outputs (copied).
    pub fn run(&mut self, image: &RgbImage) -> Result<(Plan, Vec<OutputTensor>), ModelError> {
        self.run_with(image, |plan, outs| {
            let owned = outs
                .iter()
                .map(|o| OutputTensor {
                    name: o.name.to_string(),
                    shape: o.shape.clone(),
                    data: o.data.to_vec(),
                })
                .collect();
            Ok((*plan, owned))
        })
    }

    /// Runs the model on `image` and hands the placement and the manifest's outputs, borrowed
    /// from ONNX Runtime (no copy), to `f`. Time spent in `f` counts as post-processing.
    pub fn run_with<R>(
        &mut self,
        image: &RgbImage,
        f: impl FnOnce(&Plan, &[OutputView<'_>]) -> Result<R, ModelError>,
    ) -> Result<R, ModelError> {
        if image.width() == 0 || image.height() == 0 {
            return Err(ImageError::Empty {
                width: image.width(),
                height: image.height(),
            }
            .into());
        }
        let t0 = Instant::now();
        let plan = self.plan(image.width(), image.height());
        let data = preprocess::to_tensor(image, &self.manifest.input, &plan);
        let model = self.name.clone();
        let run_err = |e: ort::Error| ModelError::Run {
            model: model.clone(),
            message: e.to_string(),
        };
        let tensor = Tensor::from_array((
            [1usize, 3, plan.tensor_h, plan.tensor_w],
            data.into_boxed_slice(),
        ))
        .map_err(run_err)?;
        let t1 = Instant::now();
        let names = self.manifest.output_names();
        let input_name = self.manifest.input.name.as_str();
        let outputs = self
            .session
            .run(ort::inputs![input_name => tensor])
            .map_err(run_err)?;
        let t2 = Instant::now();
        let mut views = Vec::with_capacity(names.len());
        for name in &names {
            let Some(v) = outputs.get(name) else {
                return Err(ModelError::UnknownOutput {
                    model: model.clone(),
                    name: name.clone(),
                    available: Vec::new(),
                });
            };
            let (shape, values) =
                v.try_extract_tensor::<f32>()
                    .map_err(|_| ModelError::WrongDtype {
                        model: model.clone(),
                        value: format!("output '{name}'"),
                        found: v.dtype().to_string(),
                    })?;
            views.push(OutputView {
                model: &model,
                name,
                shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                data: values,
            });
        }
        let result = f(&plan, &views);
        drop(views);
        drop(outputs);
        self.timing = Timing {
            preprocess_ms: (t1 - t0).as_secs_f64() * 1e3,
            inference_ms: (t2 - t1).as_secs_f64() * 1e3,
            postprocess_ms: t2.elapsed().as_secs_f64() * 1e3,
        };
        result
    }

    fn shape_error(&self, out: &OutputTensor, expected: &str) -> ModelError {
        ModelError::WrongShape {
            model: self.name.clone(),
            value: format!("output '{}'", out.name),
            expected: expected.to_string(),
            found: ushape_str(&out.shape),
        }
    }

    fn add_postprocess(&mut self, since: Instant) {
        self.timing.postprocess_ms += since.elapsed().as_secs_f64() * 1e3;
    }
}

fn take_first(mut outs: Vec<OutputTensor>) -> OutputTensor {
    if outs.is_empty() {
        OutputTensor {
            name: String::new(),
            shape: Vec::new(),
            data: Vec::new(),
        }
    } else {
        outs.swap_remove(0)
    }
}

/// A depth / disparity model.
#[derive(Debug)]
pub struct DepthModel {
    handle: ModelHandle,
    kind: DepthKind,
}

impl DepthModel {
    /// Opens a model folder whose manifest has `role = "depth"`.
    pub fn open(path: &Path, config: &SessionConfig) -> Result<Self, ModelError> {
        Self::from_handle(ModelHandle::open(path, config)?)
    }
    /// Wraps an opened handle.
    pub fn from_handle(handle: ModelHandle) -> Result<Self, ModelError> {
        handle.require_role(Role::Depth)?;
        let kind = handle
            .manifest
            .depth
            .as_ref()
            .map_or(DepthKind::Depth, |d| d.kind);
        Ok(Self { handle, kind })
    }
    /// The shared handle (name, manifest, timing, long-side override).
    pub fn handle(&mut self) -> &mut ModelHandle {
        &mut self.handle
    }
    /// Depth at the image size: metric for `metric_depth`, otherwise relative (disparity is
    /// inverted; non-positive disparity becomes 0 = invalid).
    pub fn predict(&mut self, image: &RgbImage) -> Result<DepthMap, ModelError> {
        let (plan, outs) = self.handle.run(image)?;
        let t = Instant::now();
        let out = take_first(outs);
        let (oh, ow) = match out.shape.as_slice() {
            [1, 1, h, w] | [1, h, w] => (*h, *w),
            _ => return Err(self.handle.shape_error(&out, "[1,1,H,W] or [1,H,W]")),
        };
        if oh == 0 || ow == 0 {
            return Err(self.handle.shape_error(&out, "non-empty H and W"));
        }
        let mut plane =
            preprocess::plane_to_image(&out.data, ow, oh, &plan, image.width(), image.height());
        let scale = match self.kind {
            DepthKind::Depth => DepthScale::Relative,
            DepthKind::MetricDepth => DepthScale::Metric,
            DepthKind::Disparity => {
                for v in plane.iter_mut() {
                    *v = if v.is_finite() && *v > 0.0 {
                        1.0 / *v
                    } else {
                        0.0
                    };
                }
                DepthScale::Relative
            }
        };
        let map = DepthMap::from_raw(image.width(), image.height(), plane, scale)?;
        self.handle.add_postprocess(t);
        Ok(map)
    }
}

/// A feature extractor (ViT tokens or CNN maps).
#[derive(Debug)]
pub struct FeatureModel {
    handle: ModelHandle,
    spec: manifest::FeaturesSpec,
}

impl FeatureModel {
    /// Opens a model folder whose manifest has `role = "features"`.
    pub fn open(path: &Path, config: &SessionConfig) -> Result<Self, ModelError> {
        Self::from_handle(ModelHandle::open(path, config)?)
    }
    /// Wraps an opened handle.
    pub fn from_handle(handle: ModelHandle) -> Result<Self, ModelError> {
        handle.require_role(Role::Features)?;
        let spec = handle
            .manifest
            .features
            .clone()
            .ok_or_else(|| ModelError::WrongRole {
                model: handle.name.clone(),
                expected: "features",
                found: handle.manifest.role.as_str(),
            })?;
        Ok(Self { handle, spec })
    }
    /// The shared handle.
    pub fn handle(&mut self) -> &mut ModelHandle {
        &mut self.handle
    }
    /// One grid per manifest output, cropped to the image area.
    pub fn predict(&mut self, image: &RgbImage) -> Result<Vec<FeatureGrid>, ModelError> {
        let (plan, outs) = self.handle.run(image)?;
        let t = Instant::now();
        let mut grids = Vec::with_capacity(outs.len());
        for out in &outs {
            let grid = match self.spec.kind {
                FeatureKind::VitTokens => self.tokens_to_grid(out, &plan)?,
                FeatureKind::CnnMap => self.map_to_grid(out, &plan)?,
            };
            grids.push(grid);
        }
        self.handle.add_postprocess(t);
        Ok(grids)
    }

    fn tokens_to_grid(&self, out: &OutputTensor, plan: &Plan) -> Result<FeatureGrid, ModelError> {
        let patch = self.spec.patch.unwrap_or(1).max(1) as usize;
        let prefix = usize::from(self.spec.has_cls) + self.spec.register_tokens as usize;
        let (gh, gw) = (plan.tensor_h / patch, plan.tensor_w / patch);
        let expected = format!(
            "[1,{},C] ({prefix} prefix + {gh}x{gw} patches of {patch} px)",
            prefix + gh * gw
        );
        let (n, c) = match out.shape.as_slice() {
            [1, n, c] => (*n, *c),
            _ => return Err(self.handle.shape_error(out, &expected)),
        };
        if n != prefix + gh * gw || c == 0 {
            return Err(self.handle.shape_error(out, &expected));
        }
        let (ch, cw) = (
            plan.content_h.div_ceil(patch).min(gh),
            plan.content_w.div_ceil(patch).min(gw),
        );
        let plane = ch * cw;
        let mut data = vec![0.0f32; c * plane];
        for y in 0..ch {
            for x in 0..cw {
                let tok = &out.data[(prefix + y * gw + x) * c..(prefix + y * gw + x + 1) * c];
                for (k, &v) in tok.iter().enumerate() {
                    data[k * plane + y * cw + x] = v;
                }
            }
        }
        Ok(FeatureGrid {
            c,
            h: ch,
            w: cw,
            data,
        })
    }

    fn map_to_grid(&self, out: &OutputTensor, plan: &Plan) -> Result<FeatureGrid, ModelError> {
        let (c, h, w) = match out.shape.as_slice() {
            [1, c, h, w] if *c > 0 && *h > 0 && *w > 0 => (*c, *h, *w),
            _ => return Err(self.handle.shape_error(out, "[1,C,h,w]")),
        };
        let ch = (plan.content_h * h)
            .div_ceil(plan.tensor_h.max(1))
            .clamp(1, h);
        let cw = (plan.content_w * w)
            .div_ceil(plan.tensor_w.max(1))
            .clamp(1, w);
        if (ch, cw) == (h, w) {
            return Ok(FeatureGrid {
                c,
                h,
                w,
                data: out.data.clone(),
            });
        }
        let mut data = Vec::with_capacity(c * ch * cw);
        for k in 0..c {
            for y in 0..ch {
                let row = k * h * w + y * w;
                data.extend_from_slice(&out.data[row..row + cw]);
            }
        }
        Ok(FeatureGrid {
            c,
            h: ch,
            w: cw,
            data,
        })
    }
}

/// `e^x` for `x ≤ 0` (soft-max terms after subtracting the maximum), branch-free so the
/// soft-max loops vectorise: `2^n · p(r)` with `x = n ln 2 + r`, `|r| ≤ ln 2 / 2`, and `p` the
/// degree-6 Taylor polynomial (relative error ≤ 5e-7, tested). Below −87 (where `e^x` is under
/// 2⁻¹²⁵) it returns about 1e-38 instead of a subnormal or 0: nothing a sum of probabilities
/// can tell apart.
#[inline]
fn exp_nonpositive(x: f32) -> f32 {
    let x = x.clamp(-87.0, 0.0);
    // Round to nearest by adding and removing 1.5·2²³ (no `round` call, which would not
    // vectorise on baseline x86-64).
    const SHIFT: f32 = 12_582_912.0;
    let n = (x * std::f32::consts::LOG2_E + SHIFT) - SHIFT;
    // ln 2 split in two (Cody–Waite) so `r` keeps its low bits for large `n`.
    let r = (x - n * 0.693_359_4) + n * 2.121_944_4e-4;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(((n as i32 + 127) as u32) << 23) * p
}

/// Probability of a class set and the arg-max margin (best in-set logit minus best other
/// logit; the best in-set logit when every class is in the set) per logit cell, for `[K, h, w]`
/// logits, restricted to the top-left `cw × ch` cells. Class-major passes keep memory access
/// sequential (151 × 513² logits for DeepLab).
fn class_set_planes(
    logits: &[f32],
    k: usize,
    (w, h): (usize, usize),
    (cw, ch): (usize, usize),
    set: &[bool],
    act: Activation,
) -> (Vec<f32>, Vec<f32>) {
    let n = cw * ch;
    let plane = w * h;
    let rows = |j: usize| (0..ch).map(move |y| j * plane + y * w);
    let mut max_in = vec![f32::NEG_INFINITY; n];
    let mut max_out = vec![f32::NEG_INFINITY; n];
    for j in 0..k {
        let dst = if set[j] { &mut max_in } else { &mut max_out };
        for (y, r) in rows(j).enumerate() {
            for (d, &v) in dst[y * cw..(y + 1) * cw].iter_mut().zip(&logits[r..r + cw]) {
                *d = d.max(v);
            }
        }
    }
    let has_out = set.iter().any(|&s| !s);
    let max_all: Vec<f32> = max_in
        .iter()
        .zip(&max_out)
        .map(|(a, b)| a.max(*b))
        .collect();
    let mut num = vec![0.0f32; n];
    let mut den = vec![0.0f32; n];
    for j in 0..k {
        for (y, r) in rows(j).enumerate() {
            let src = &logits[r..r + cw];
            let o = y * cw;
            match act {
                Activation::Softmax => {
                    let m = &max_all[o..o + cw];
                    let d = &mut den[o..o + cw];
                    if set[j] {
                        let nu = &mut num[o..o + cw];
                        for x in 0..cw {
                            let e = exp_nonpositive(src[x] - m[x]);
                            d[x] += e;
                            nu[x] += e;
                        }
                    } else {
                        for x in 0..cw {
                            d[x] += exp_nonpositive(src[x] - m[x]);
                        }
                    }
                }
                Activation::Sigmoid if set[j] => {
                    for x in 0..cw {
                        num[o + x] += 1.0 / (1.0 + (-src[x]).exp());
                    }
                }
                Activation::Sigmoid => {}
            }
        }
    }
    let prob = match act {
        Activation::Softmax => num
            .iter()
            .zip(&den)
            .map(|(&a, &b)| if b > 0.0 { a / b } else { 0.0 })
            .collect(),
        Activation::Sigmoid => num.iter().map(|&a| a.min(1.0)).collect(),
    };
    let margin = if has_out {
        max_in.iter().zip(&max_out).map(|(&a, &b)| a - b).collect()
    } else {
        max_in
    };
    (prob, margin)
}

/// The affine map `v = a·x + b` from image pixel `x` (of `image_len`) to logit-cell coordinate
/// `v` (of `cells`) along one axis, and the number of cells covering the image area (the rest
/// lies over letterbox padding), for a tensor of `tensor_len` whose first `content_len` pixels
/// hold the image.
fn grid_axis(
    grid: LogitGrid,
    image_len: usize,
    content_len: usize,
    tensor_len: usize,
    cells: usize,
) -> ((f64, f64), usize) {
    let (n, c, t, k) = (
        image_len.max(1) as f64,
        content_len.max(1) as f64,
        tensor_len.max(1) as f64,
        cells.max(1) as f64,
    );
    // Image pixel x → tensor coordinate u = (x + 0.5)·c/n − 0.5 (half-pixel resize).
    let (su, bu) = (c / n, 0.5 * c / n - 0.5);
    match grid {
        LogitGrid::AlignCorners if cells > 1 && tensor_len > 1 => {
            let r = (k - 1.0) / (t - 1.0);
            let last = (c - 1.0) * r;
            let used = ((last - 1e-6).ceil().max(0.0) as usize + 1).clamp(1, cells);
            ((su * r, bu * r), used)
        }
        _ => {
            // v = (u + 0.5)·k/t − 0.5.
            let r = k / t;
            let used = ((c * r - 1e-6).ceil().max(1.0) as usize).clamp(1, cells);
            ((su * r, (bu + 0.5) * r - 0.5), used)
        }
    }
}

fn segment(
    handle: &mut ModelHandle,
    image: &RgbImage,
    classes: &[usize],
    act: Activation,
    grid: LogitGrid,
) -> Result<Segmentation, ModelError> {
    let (iw, ih) = (image.width(), image.height());
    let model = handle.name().to_string();
    handle.run_with(image, |plan, outs| {
        let Some(out) = outs.first() else {
            return Err(ModelError::Run {
                model,
                message: "the model returned no output".into(),
            });
        };
        let (k, h, w) = match out.shape.as_slice() {
            [1, k, h, w] if *k > 0 && *h > 0 && *w > 0 => (*k, *h, *w),
            _ => return Err(out.shape_error("[1,K,h,w]")),
        };
        if out.data.len() < k * h * w {
            return Err(out.shape_error("as many values as the shape says"));
        }
        if let Some(&bad) = classes.iter().find(|&&c| c >= k) {
            return Err(out.shape_error(&format!(
                "at least {} classes (class {bad} is used)",
                bad + 1
            )));
        }
        let mut set = vec![false; k];
        for &c in classes {
            set[c] = true;
        }
        // Only the cells covering the image area (letterbox padding is skipped).
        let (ax, cw) = grid_axis(grid, iw, plan.content_w, plan.tensor_w, w);
        let (ay, ch) = grid_axis(grid, ih, plan.content_h, plan.tensor_h, h);
        let (prob, margin) = class_set_planes(out.data, k, (w, h), (cw, ch), &set, act);
        let probability = preprocess::resample_affine(&prob, cw, ch, ax, ay, iw, ih);
        let margin = preprocess::resample_affine(&margin, cw, ch, ax, ay, iw, ih);
        let argmax = Mask::from_raw(iw, ih, margin.iter().map(|&m| m > 0.0).collect())?;
        Ok(Segmentation {
            width: iw,
            height: ih,
            probability,
            argmax,
            num_classes: k,
        })
    })
}

/// A segmenter with a free-space class.
#[derive(Debug)]
pub struct SegmenterModel {
    handle: ModelHandle,
    spec: manifest::SegmenterSpec,
    int8: bool,
}

impl SegmenterModel {
    /// Opens a model folder whose manifest has `role = "segmenter"`.
    pub fn open(path: &Path, config: &SessionConfig) -> Result<Self, ModelError> {
        Self::from_handle(ModelHandle::open(path, config)?)
    }
    /// Wraps an opened handle.
    pub fn from_handle(handle: ModelHandle) -> Result<Self, ModelError> {
        handle.require_role(Role::Segmenter)?;
        let spec = handle
            .manifest
            .segmenter
            .clone()
            .ok_or_else(|| ModelError::WrongRole {
                model: handle.name.clone(),
                expected: "segmenter",
                found: handle.manifest.role.as_str(),
            })?;
        // A derived segmenter reads another folder's file (`../deeplabv3_ade20k_int8/…`):
        // that folder's manifest says whether the file is the quantiser's.
        let int8 = handle.manifest.is_int8()
            || handle
                .model_path
                .parent()
                .and_then(|d| Manifest::load(d).ok())
                .is_some_and(|m| m.is_int8());
        Ok(Self { handle, spec, int8 })
    }
    /// The shared handle.
    pub fn handle(&mut self) -> &mut ModelHandle {
        &mut self.handle
    }
    /// The model's name: the manifest's `name`, else its folder's.
    pub fn name(&self) -> &str {
        self.handle.name()
    }
    /// The input tensor's `(width, height)` when the manifest fixes it (`None`: sized from the
    /// image, `multiple_of`).
    pub fn input_size(&self) -> Option<(u32, u32)> {
        match self.handle.manifest.input.size {
            SizePolicy::Fixed { width, height } => Some((width, height)),
            SizePolicy::MultipleOf { .. } => None,
        }
    }
    /// Whether the model file is an int8 one written by the project's quantiser
    /// ([`manifest::INT8_MARK`] in its own or its file's folder's manifest).
    pub fn is_int8(&self) -> bool {
        self.int8
    }
    /// One line naming the segmenter for logs and diagnostics: `name (WxH, float|int8)`, e.g.
    /// `deeplabv3_ade20k_walkable_257x193 (257x193, float)`; a `multiple_of` input reads
    /// `long side L, multiple of M`.
    pub fn describe(&self) -> String {
        let size = match self.handle.manifest.input.size {
            SizePolicy::Fixed { width, height } => format!("{width}x{height}"),
            SizePolicy::MultipleOf {
                multiple,
                long_side,
            } => format!(
                "long side {}, multiple of {multiple}",
                self.handle.long_side.unwrap_or(long_side)
            ),
        };
        let precision = if self.int8 { "int8" } else { "float" };
        format!("{} ({size}, {precision})", self.name())
    }
    /// Free-space probability and arg-max mask at the image size.
    pub fn predict(&mut self, image: &RgbImage) -> Result<Segmentation, ModelError> {
        let classes = self.spec.free_set();
        segment(
            &mut self.handle,
            image,
            &classes,
            self.spec.activation,
            self.spec.grid,
        )
    }
}

/// A pretrained semantic segmenter used as a floor prior.
#[derive(Debug)]
pub struct SemanticPriorModel {
    handle: ModelHandle,
    spec: manifest::SemanticPriorSpec,
}

impl SemanticPriorModel {
    /// Opens a model folder whose manifest has `role = "semantic_prior"`.
    pub fn open(path: &Path, config: &SessionConfig) -> Result<Self, ModelError> {
        Self::from_handle(ModelHandle::open(path, config)?)
    }
    /// Wraps an opened handle.
    pub fn from_handle(handle: ModelHandle) -> Result<Self, ModelError> {
        handle.require_role(Role::SemanticPrior)?;
        let spec = handle
            .manifest
            .semantic_prior
            .clone()
            .ok_or_else(|| ModelError::WrongRole {
                model: handle.name.clone(),
                expected: "semantic_prior",
                found: handle.manifest.role.as_str(),
            })?;
        Ok(Self { handle, spec })
    }
    /// The shared handle.
    pub fn handle(&mut self) -> &mut ModelHandle {
        &mut self.handle
    }
    /// The manifest's floor-like classes.
    pub fn floor_classes(&self) -> &[usize] {
        &self.spec.floor_classes
    }
    /// Probability of the floor-like classes (summed) and their arg-max mask, at image size.
    pub fn predict(&mut self, image: &RgbImage) -> Result<Segmentation, ModelError> {
        let classes = self.spec.floor_classes.clone();
        self.predict_classes(image, &classes)
    }
    /// The same for another class set (e.g. `[4]`, ADE20K floor alone).
    pub fn predict_classes(
        &mut self,
        image: &RgbImage,
        classes: &[usize],
    ) -> Result<Segmentation, ModelError> {
        if let Some(k) = self.spec.num_classes {
            if let Some(&bad) = classes.iter().find(|&&c| c >= k) {
                return Err(ModelError::WrongShape {
                    model: self.handle.name.clone(),
                    value: "class list".into(),
                    expected: format!("classes below {k}"),
                    found: bad.to_string(),
                });
            }
        }
        segment(
            &mut self.handle,
            image,
            classes,
            self.spec.activation,
            self.spec.grid,
        )
    }
}

/// Any model, by its manifest's role.
#[derive(Debug)]
pub enum AnyModel {
    /// `role = "depth"`.
    Depth(DepthModel),
    /// `role = "features"`.
    Features(FeatureModel),
    /// `role = "segmenter"`.
    Segmenter(SegmenterModel),
    /// `role = "semantic_prior"`.
    SemanticPrior(SemanticPriorModel),
}

impl AnyModel {
    /// Opens a model folder, whatever its role.
    pub fn open(path: &Path, config: &SessionConfig) -> Result<Self, ModelError> {
        let h = ModelHandle::open(path, config)?;
        Ok(match h.manifest.role {
            Role::Depth => AnyModel::Depth(DepthModel::from_handle(h)?),
            Role::Features => AnyModel::Features(FeatureModel::from_handle(h)?),
            Role::Segmenter => AnyModel::Segmenter(SegmenterModel::from_handle(h)?),
            Role::SemanticPrior => AnyModel::SemanticPrior(SemanticPriorModel::from_handle(h)?),
        })
    }
    /// The shared handle.
    pub fn handle(&mut self) -> &mut ModelHandle {
        match self {
            AnyModel::Depth(m) => m.handle(),
            AnyModel::Features(m) => m.handle(),
            AnyModel::Segmenter(m) => m.handle(),
            AnyModel::SemanticPrior(m) => m.handle(),
        }
    }
    /// Runs once and describes the result in one line.
    pub fn predict_summary(&mut self, image: &RgbImage) -> Result<String, ModelError> {
        Ok(match self {
            AnyModel::Depth(m) => {
                let d = m.predict(image)?;
                let v: Vec<f32> = d
                    .as_slice()
                    .iter()
                    .copied()
                    .filter(|v| DepthMap::is_valid(*v))
                    .collect();
                let (lo, hi) = v
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
                        (a.min(x), b.max(x))
                    });
                format!(
                    "depth {}x{} {:?}, valid {} px, range {lo:.3}..{hi:.3}",
                    d.width(),
                    d.height(),
                    d.scale(),
                    v.len()
                )
            }
            AnyModel::Features(m) => {
                let g = m.predict(image)?;
                let parts: Vec<String> = g
                    .iter()
                    .map(|g| format!("{}x{}x{}", g.c, g.h, g.w))
                    .collect();
                format!("feature grids (c x h x w): {}", parts.join(", "))
            }
            AnyModel::Segmenter(m) => {
                let s = m.predict(image)?;
                format!(
                    "{} classes, free (argmax) {:.1}% of pixels",
                    s.num_classes,
                    100.0 * s.argmax.fraction()
                )
            }
            AnyModel::SemanticPrior(m) => {
                let s = m.predict(image)?;
                let mean = s.probability.iter().sum::<f32>() / s.probability.len().max(1) as f32;
                format!(
                    "{} classes, floor-like (argmax) {:.1}% of pixels, mean prior {mean:.3}",
                    s.num_classes,
                    100.0 * s.argmax.fraction()
                )
            }
        })
    }
}

/// Model folders (those holding a `manifest.toml`) directly under `models_dir`, sorted.
pub fn discover(models_dir: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models_dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| manifest::is_model_folder(p))
                .collect()
        })
        .unwrap_or_default();
    dirs.sort();
    dirs
}

/// The models directory: `FREESPACE_MODELS`, else `<repo>/models` found by walking up from the
/// current directory and the executable (a folder with `Cargo.toml` and `scripts/setup.sh`),
/// else `./models`.
pub fn default_models_dir() -> PathBuf {
    if let Some(v) = std::env::var_os("FREESPACE_MODELS").filter(|v| !v.is_empty()) {
        return PathBuf::from(v);
    }
    repo_root().map_or_else(|| PathBuf::from("models"), |r| r.join("models"))
}

/// The repository checkout this runs from: the first ancestor of the current directory, then
/// of the executable, holding `Cargo.toml` and `scripts/setup.sh`.
pub fn repo_root() -> Option<PathBuf> {
    let starts = [std::env::current_dir().ok(), std::env::current_exe().ok()];
    starts
        .iter()
        .flatten()
        .flat_map(|s| s.ancestors())
        .find(|a| a.join("scripts/setup.sh").is_file() && a.join("Cargo.toml").is_file())
        .map(Path::to_path_buf)
}

#[cfg(test)]
mod tests;
