//! The automatic labeller: runs the depth, semantic-prior and feature models on a photo at a
//! working resolution, feeds their outputs to the pure pipeline of `freespace-core`, and
//! returns the free-space mask at the photo's resolution.

use std::path::{Path, PathBuf};
use std::time::Instant;

use freespace_core::align::FeatureGrid as CoreGrid;
use freespace_core::geometry::GroundFit;
use freespace_core::image::{DepthMap, Intrinsics, Mask, RgbImage};
use freespace_core::pipeline::{run, Mode, PipelineError, PipelineInput, PipelineParams};
use serde::Serialize;
use thiserror::Error;

use crate::models::{preprocess::resize_rgb, DepthModel, FeatureModel, ModelError, SemanticPriorModel};
use crate::runtime::SessionConfig;

/// Labelling errors.
#[derive(Debug, Error)]
pub enum LabelError {
    /// A model failed to load or run.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The pipeline rejected its inputs.
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// Sensor depth of another size than the photo.
    #[error("depth is {got_w}x{got_h} but the image is {want_w}x{want_h}; give depth aligned with the photo")]
    DepthSize {
        /// Image width.
        want_w: usize,
        /// Image height.
        want_h: usize,
        /// Depth width.
        got_w: usize,
        /// Depth height.
        got_h: usize,
    },
    /// A model folder named in the configuration does not exist.
    #[error("model folder {0} does not exist; run scripts/setup.sh or pass --models DIR")]
    MissingModel(PathBuf),
    /// A configuration names a model this labeller did not load (see [`Labeller::load_also`]).
    #[error("the {role} model '{name}' was not loaded by this labeller")]
    NotLoaded {
        /// `depth`, `semantic prior` or `features`.
        role: &'static str,
        /// The folder name.
        name: String,
    },
    /// The int8 twin of a model is missing but the float model is there.
    #[error(
        "int8 model folder {int8} does not exist (its float model {float} does): run `freespace models import` \
         (scripts/setup.sh does) or `freespace models quantize {name}`, or name the float model instead"
    )]
    MissingInt8 {
        /// The int8 folder.
        int8: PathBuf,
        /// The float folder next to it.
        float: PathBuf,
        /// The float folder's name.
        name: String,
    },
}

/// The default depth model folder: PyDNet++ in int8 (same hospital IoU as float, 2.2× faster).
pub const DEFAULT_DEPTH: &str = "pydnet_indoor_int8";
/// The default semantic-prior folder: DeepLabV3-MobileNetV2 ADE20K in int8.
pub const DEFAULT_SEMANTIC_PRIOR: &str = "deeplabv3_ade20k_int8";

/// The depth model used without a semantic prior: float PyDNet++. There geometry alone finds
/// the floor, and int8 depth cost 0.07 mean IoU on hospital (0.659 → 0.579); with the prior the
/// int8 model scores the same as float (0.839 vs 0.838).
pub const DEFAULT_DEPTH_WITHOUT_PRIOR: &str = "pydnet_indoor";

/// The float semantic prior, the default on CPUs where int8 does not pay (see [`int8_is_fast`]).
pub const FLOAT_SEMANTIC_PRIOR: &str = "deeplabv3_ade20k";

/// Whether int8 models are the default here: on x86-64 with VNNI (AVX-512 VNNI or AVX-VNNI),
/// where ONNX Runtime's u8×s8 kernels are fast and exact, and with AVX2 alone, where they can
/// saturate: there the depth model is the 7-bit AVX2 twin (`pydnet_indoor_int7`, exact on the
/// u8×s8 kernels) and 8-bit models run on exact u8×u8 kernels
/// ([`crate::runtime::int8_saturates`]; docs/performance.md, "int8 without VNNI").
/// `FREESPACE_INT8=0` or `1` overrides the detection.
pub fn int8_is_fast() -> bool {
    match std::env::var("FREESPACE_INT8").as_deref() {
        Ok("0") => return false,
        Ok("1") => return true,
        _ => {}
    }
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512vnni")
            || std::is_x86_feature_detected!("avxvnni")
            || std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        true
    }
}

/// Default `(depth, semantic prior)` folders, with or without int8 models, for a labeller with
/// or without a semantic prior (without one, depth is always the float model).
pub fn default_models(int8: bool, with_semantic_prior: bool) -> (&'static str, &'static str) {
    match (int8, with_semantic_prior) {
        (true, true) => (DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR),
        (true, false) => (DEFAULT_DEPTH_WITHOUT_PRIOR, DEFAULT_SEMANTIC_PRIOR),
        (false, _) => (DEFAULT_DEPTH_WITHOUT_PRIOR, FLOAT_SEMANTIC_PRIOR),
    }
}

/// The default depth model folder on this CPU for a labeller with (`true`) or without a
/// semantic prior.
pub fn default_depth(with_semantic_prior: bool) -> &'static str {
    default_models(int8_is_fast(), with_semantic_prior).0
}

/// The default semantic-prior folder on this CPU.
pub fn default_semantic_prior() -> &'static str {
    default_models(int8_is_fast(), true).1
}

/// The float model an `_int8` folder name was quantised from, when that one exists.
fn float_twin(models_dir: &Path, name: &str) -> Option<String> {
    let base = name.strip_suffix("_int8")?;
    models_dir.join(base).is_dir().then(|| base.to_string())
}

/// Which models the labeller uses (folder names inside the models directory; `None` = off).
/// Front ends build it with [`crate::policy::labeller_config`] (per mode); `Default` is the
/// default mode's configuration with the int8 folder names.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabellerConfig {
    /// Depth model folder (default `pydnet_indoor_int8`, PyDNet++ quantised by `models import`;
    /// the float `pydnet_indoor` on CPUs without VNNI, see [`default_models`]).
    pub depth: Option<String>,
    /// Semantic-prior model folder (default `deeplabv3_ade20k_int8`; float likewise).
    pub semantic_prior: Option<String>,
    /// Features model folder (default none: the default mode with a prior does not need them;
    /// the policy gives the paper and Tsutsui modes `vit_s14` when present).
    pub features: Option<String>,
    /// Longer side of the working resolution, pixels (512: models' native scale, DASP fast).
    pub work_long_side: usize,
    /// Longer side of the depth model's input for a `multiple_of` manifest (`None`: the
    /// manifest's, 768 for PyDNet++); the policy's realtime profile sets 640.
    pub depth_long_side: Option<u32>,
    /// Horizontal field of view assumed for photos, degrees.
    pub hfov_deg: f32,
    /// Pipeline parameters.
    pub params: PipelineParams,
    /// ONNX Runtime threads per session (0 = one per core).
    pub threads: usize,
    /// Average the semantic prior with its run on the mirrored photo (test-time flip: +0.006
    /// mean IoU on hospital, at twice the segmenter's cost).
    pub semantic_flip: bool,
    /// Run the depth model and the semantic prior at the same time on two threads when there is
    /// no test-time flip (each session then gets half the intra-op threads when `threads` is 0);
    /// results are identical to the sequential order, only the wall-clock time differs.
    pub concurrent_models: bool,
}

impl Default for LabellerConfig {
    fn default() -> Self {
        Self {
            depth: Some(default_depth(true).into()),
            semantic_prior: Some(default_semantic_prior().into()),
            features: None,
            work_long_side: 512,
            depth_long_side: None,
            hfov_deg: Intrinsics::DEFAULT_HFOV_DEG,
            params: PipelineParams::default(),
            threads: 0,
            semantic_flip: true,
            concurrent_models: true,
        }
    }
}

/// Milliseconds per stage of one labelling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    /// Resizing to the working resolution.
    pub resize_ms: f64,
    /// Depth model.
    pub depth_ms: f64,
    /// Semantic prior model.
    pub semantic_ms: f64,
    /// Features model.
    pub features_ms: f64,
    /// Superpixels, priors, clustering, post-processing (the pure pipeline).
    pub pipeline_ms: f64,
    /// Upsampling the mask to the input size.
    pub upsample_ms: f64,
    /// Everything.
    pub total_ms: f64,
}

/// The result of labelling one photo.
#[derive(Debug, Clone)]
pub struct Labelled {
    /// Free-space mask at the input resolution.
    pub mask: Mask,
    /// Depth used, at the working resolution (relative for monocular depth).
    pub depth: Option<DepthMap>,
    /// Working resolution `(w, h)`.
    pub work_size: (usize, usize),
    /// Per-stage timings.
    pub timings: StageTimings,
    /// Models that ran.
    pub models: Vec<String>,
    /// Fallbacks the pipeline took.
    pub notes: Vec<String>,
    /// The ground plane the pipeline fitted (camera frame; units of `depth`: metres for sensor
    /// or metric depth, relative otherwise), if any: what the ROS 2 node's `~/grid` projects on.
    pub ground: Option<GroundFit>,
    /// Intrinsics the pipeline used, at the working resolution.
    pub intrinsics: Intrinsics,
    /// The pipeline's fused per-pixel score at the working resolution, where the mode has one
    /// ([`freespace_core::pipeline::PipelineOutput::score`]); see [`Labelled::probability`].
    pub score: Option<Vec<f32>>,
}

/// Where [`Labelled::probability`] comes from, per mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProbabilitySource {
    /// The default mode with a semantic prior: the fused per-pixel score (semantic prior, with
    /// its test-time flip, and the superpixels' geometric likelihood), which the mask
    /// thresholds at `cues.threshold` (0.5) with hysteresis and then post-processes (holes
    /// filled, specks removed), so the two differ at a few pixels.
    Fused,
    /// The other modes (no semantic prior, `paper`, `tsutsui`): whole superpixels are decided
    /// by the clustering and the veto / accept rules, there is no per-pixel score, and the
    /// probability is the mask itself (0 or 1).
    Mask,
}

impl Labelled {
    /// The per-pixel free-space probability the labeller decided on, row-major at the input
    /// resolution (the score resized bilinearly, as the mask is), and where it comes from.
    pub fn probability(&self) -> (Vec<f32>, ProbabilitySource) {
        let (w0, h0) = (self.mask.width(), self.mask.height());
        let (w, h) = self.work_size;
        match &self.score {
            Some(s) if s.len() == w * h => {
                let p = crate::models::preprocess::resample(s, w, h, w as f64, h as f64, w0, h0);
                (p, ProbabilitySource::Fused)
            }
            _ => (self.mask.as_slice().iter().map(|&m| if m { 1.0 } else { 0.0 }).collect(), ProbabilitySource::Mask),
        }
    }
}

/// Loaded models plus the pipeline configuration. Sessions need `&mut` to run, so a server
/// keeps one `Labeller` per worker. A labeller may hold the models of several configurations
/// (one session per folder, [`Labeller::load_also`]) and run any of them ([`Labeller::label_as`]).
#[derive(Debug)]
pub struct Labeller {
    config: LabellerConfig,
    session: SessionConfig,
    depth: Vec<(String, DepthModel)>,
    semantic: Vec<(String, SemanticPriorModel)>,
    features: Vec<(String, FeatureModel)>,
}

/// The loaded model named `name` (`None` when no name is configured).
fn find<'a, M>(
    models: &'a mut [(String, M)],
    role: &'static str,
    name: &Option<String>,
) -> Result<Option<&'a mut M>, LabelError> {
    match name {
        None => Ok(None),
        Some(n) => models
            .iter_mut()
            .find(|(k, _)| k == n)
            .map(|(_, m)| Some(m))
            .ok_or_else(|| LabelError::NotLoaded { role, name: n.clone() }),
    }
}

fn open_dir(models_dir: &Path, name: &Option<String>) -> Result<Option<PathBuf>, LabelError> {
    match name {
        None => Ok(None),
        Some(n) => {
            let p = models_dir.join(n);
            if p.is_dir() {
                Ok(Some(p))
            } else if let Some(float) = float_twin(models_dir, n) {
                Err(LabelError::MissingInt8 { int8: p, float: models_dir.join(&float), name: float })
            } else {
                Err(LabelError::MissingModel(p))
            }
        }
    }
}

impl Labeller {
    /// Loads the configured models from `models_dir`. A configured model that is missing is
    /// an error; use [`Labeller::from_models_dir_lenient`] to degrade instead.
    pub fn from_models_dir(models_dir: &Path, config: LabellerConfig) -> Result<Self, LabelError> {
        let concurrent = Self::runs_concurrently(&config);
        let threads = match (config.threads, concurrent) {
            (0, true) => std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1)),
            (t, _) => t,
        };
        // The models take turns on the same cores: no spin-waiting (see `SessionConfig::spinning`).
        let session = SessionConfig { spinning: false, ..SessionConfig::with_threads(threads) };
        let mut l = Self { config: config.clone(), session, depth: Vec::new(), semantic: Vec::new(), features: Vec::new() };
        l.load_also(models_dir, &config)?;
        Ok(l)
    }

    /// Loads the models of `other` that are not loaded yet (same session settings), so that
    /// [`Labeller::label_as`] can run `other` too.
    pub fn load_also(&mut self, models_dir: &Path, other: &LabellerConfig) -> Result<(), LabelError> {
        fn add<M>(
            list: &mut Vec<(String, M)>,
            models_dir: &Path,
            name: &Option<String>,
            open: impl Fn(&Path) -> Result<M, ModelError>,
        ) -> Result<(), LabelError> {
            match name {
                Some(n) if !list.iter().any(|(k, _)| k == n) => {
                    if let Some(p) = open_dir(models_dir, name)? {
                        list.push((n.clone(), open(&p)?));
                    }
                    Ok(())
                }
                _ => Ok(()),
            }
        }
        let sc = self.session.clone();
        add(&mut self.depth, models_dir, &other.depth, |p| DepthModel::open(p, &sc))?;
        add(&mut self.semantic, models_dir, &other.semantic_prior, |p| SemanticPriorModel::open(p, &sc))?;
        add(&mut self.features, models_dir, &other.features, |p| FeatureModel::open(p, &sc))?;
        Ok(())
    }

    /// `config` without the models this labeller has not loaded, and the `(role, folder)`
    /// pairs it dropped.
    pub fn loaded_part(&self, config: &LabellerConfig) -> (LabellerConfig, Vec<(&'static str, String)>) {
        fn keep<M>(list: &[(String, M)], role: &'static str, slot: &mut Option<String>, dropped: &mut Vec<(&'static str, String)>) {
            if let Some(n) = slot.as_ref().filter(|n| !list.iter().any(|(k, _)| k == *n)) {
                dropped.push((role, n.clone()));
                *slot = None;
            }
        }
        let mut c = config.clone();
        let mut dropped = Vec::new();
        keep(&self.depth, "depth", &mut c.depth, &mut dropped);
        keep(&self.semantic, "semantic prior", &mut c.semantic_prior, &mut dropped);
        keep(&self.features, "features", &mut c.features, &mut dropped);
        (c, dropped)
    }

    /// Folder names of every loaded model (depth, semantic prior, features).
    pub fn loaded(&self) -> Vec<String> {
        let d = self.depth.iter().map(|(k, _)| k);
        let s = self.semantic.iter().map(|(k, _)| k);
        d.chain(s).chain(self.features.iter().map(|(k, _)| k)).cloned().collect()
    }

    /// Like [`Labeller::from_models_dir`], but a missing model folder is dropped from the
    /// configuration (returned as a note) so the pipeline degrades, e.g. to RGB-only mode.
    pub fn from_models_dir_lenient(models_dir: &Path, config: LabellerConfig) -> Result<(Self, Vec<String>), LabelError> {
        // A default folder that is missing gives way to the role's next installed default
        // (e.g. the hub's Depth Anything V2 where PyDNet++ was never imported).
        let (config, notes) = crate::policy::Policy::scan(models_dir).available(config);
        Ok((Self::from_models_dir(models_dir, config)?, notes))
    }

    /// Whether depth and the semantic prior run side by side: configured, both present, and no
    /// test-time flip (with the flip the prior does twice the depth model's work, and side by
    /// side measured slower than in turn: interleaved A/B on a 640×480 frame, 2 cores).
    fn runs_concurrently(config: &LabellerConfig) -> bool {
        config.concurrent_models && !config.semantic_flip && config.depth.is_some() && config.semantic_prior.is_some()
    }

    /// The configuration.
    pub fn config(&self) -> &LabellerConfig {
        &self.config
    }

    /// Labels one photo. `sensor_depth` (metric, aligned with the photo) replaces the depth
    /// model when given.
    pub fn label(&mut self, rgb: &RgbImage, sensor_depth: Option<&DepthMap>) -> Result<Labelled, LabelError> {
        self.label_with(rgb, sensor_depth, None)
    }

    /// Labels one photo taken by a calibrated camera: `camera` (intrinsics at the photo's
    /// resolution, e.g. from a ROS `CameraInfo`) replaces the configured field of view.
    pub fn label_with_camera(
        &mut self,
        rgb: &RgbImage,
        sensor_depth: Option<&DepthMap>,
        camera: Option<&Intrinsics>,
    ) -> Result<Labelled, LabelError> {
        let Self { config, depth, semantic, features, .. } = self;
        Self::run_config(config, &config.params, camera, depth, semantic, features, rgb, sensor_depth)
    }

    /// Labels one photo with other pipeline parameters than the configured ones.
    pub fn label_with(
        &mut self,
        rgb: &RgbImage,
        sensor_depth: Option<&DepthMap>,
        params: Option<&PipelineParams>,
    ) -> Result<Labelled, LabelError> {
        let Self { config, depth, semantic, features, .. } = self;
        Self::run_config(config, params.unwrap_or(&config.params), None, depth, semantic, features, rgb, sensor_depth)
    }

    /// Labels one photo with `config` instead of the labeller's own: its models must be loaded
    /// ([`Labeller::load_also`]), else [`LabelError::NotLoaded`].
    pub fn label_as(
        &mut self,
        config: &LabellerConfig,
        rgb: &RgbImage,
        sensor_depth: Option<&DepthMap>,
    ) -> Result<Labelled, LabelError> {
        Self::run_config(config, &config.params, None, &mut self.depth, &mut self.semantic, &mut self.features, rgb, sensor_depth)
    }

    #[allow(clippy::too_many_arguments)]
    fn run_config(
        config: &LabellerConfig,
        params: &PipelineParams,
        camera: Option<&Intrinsics>,
        depth_models: &mut [(String, DepthModel)],
        semantic_models: &mut [(String, SemanticPriorModel)],
        feature_models: &mut [(String, FeatureModel)],
        rgb: &RgbImage,
        sensor_depth: Option<&DepthMap>,
    ) -> Result<Labelled, LabelError> {
        let t_all = Instant::now();
        let mut t = StageTimings::default();
        let (w0, h0) = (rgb.width(), rgb.height());
        if let Some(d) = sensor_depth {
            if d.width() != w0 || d.height() != h0 {
                return Err(LabelError::DepthSize { want_w: w0, want_h: h0, got_w: d.width(), got_h: d.height() });
            }
        }
        let s = (config.work_long_side.max(16) as f32 / w0.max(h0) as f32).min(1.0);
        let (w, h) = (((w0 as f32 * s).round() as usize).max(1), ((h0 as f32 * s).round() as usize).max(1));
        let t0 = Instant::now();
        let work = resize_rgb(rgb, w, h);
        t.resize_ms = ms(t0);
        let mut models = Vec::new();
        // Depth and the semantic prior are independent: run them concurrently when configured.
        let flip = config.semantic_flip;
        let want_sem = params.mode == Mode::Geometric;
        let depth_model = find(depth_models, "depth", &config.depth)?.filter(|_| sensor_depth.is_none());
        let sem_model = find(semantic_models, "semantic prior", &config.semantic_prior)?.filter(|_| want_sem);
        let feature_model = find(feature_models, "features", &config.features)?;
        let run_depth = |m: &mut DepthModel| -> Result<(DepthMap, f64, String), LabelError> {
            let t0 = Instant::now();
            // Set on every run: one loaded model may serve configurations of other profiles.
            m.handle().set_long_side(config.depth_long_side);
            let d = m.predict(&work)?;
            Ok((d, ms(t0), m.handle().name().to_string()))
        };
        let run_sem = |m: &mut SemanticPriorModel| -> Result<(Vec<f32>, f64, String), LabelError> {
            let t0 = Instant::now();
            let mut prob = m.predict(&work)?.probability;
            if flip {
                let flipped = m.predict(&mirror(&work))?.probability;
                for y in 0..h {
                    for x in 0..w {
                        prob[y * w + x] = 0.5 * (prob[y * w + x] + flipped[y * w + (w - 1 - x)]);
                    }
                }
            }
            Ok((prob, ms(t0), m.handle().name().to_string()))
        };
        let (depth_out, sem_out) = match (depth_model, sem_model) {
            (Some(dm), Some(sm)) if Self::runs_concurrently(config) => std::thread::scope(|s| {
                let job = s.spawn(|| run_depth(dm));
                let sem = run_sem(sm);
                let depth = job.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
                (Some(depth), Some(sem))
            }),
            (dm, sm) => (dm.map(run_depth), sm.map(run_sem)),
        };
        let depth = match (sensor_depth, depth_out) {
            (Some(d), _) => {
                models.push("sensor depth".to_string());
                Some(resize_depth_nearest(d, w, h))
            }
            (None, Some(r)) => {
                let (d, t_ms, name) = r?;
                t.depth_ms = t_ms;
                models.push(name);
                Some(d)
            }
            (None, None) => None,
        };
        let semantic = match sem_out {
            Some(r) => {
                let (prob, t_ms, name) = r?;
                t.semantic_ms = t_ms;
                models.push(name);
                Some(prob)
            }
            None => None,
        };
        let mut grids: Vec<CoreGrid> = Vec::new();
        if let Some(m) = feature_model {
            let t0 = Instant::now();
            for g in m.predict(&work)? {
                grids.push(CoreGrid::from_chw(g.c, g.h, g.w, &g.data).map_err(PipelineError::from)?);
            }
            t.features_ms = ms(t0);
            models.push(m.handle().name().to_string());
        }
        let grid_refs: Vec<&CoreGrid> = grids.iter().collect();
        let intrinsics = match camera {
            Some(k) => k.scaled(w0, h0, w, h),
            None => Intrinsics::from_hfov(w, h, config.hfov_deg),
        };
        let t0 = Instant::now();
        let input = PipelineInput {
            rgb: &work,
            depth: depth.as_ref(),
            intrinsics,
            features: &grid_refs,
            semantic_prior: semantic.as_deref(),
        };
        let out = run(&input, params)?;
        t.pipeline_ms = ms(t0);
        let t0 = Instant::now();
        let mask = freespace_core::postprocess::resize_mask_bilinear(&out.mask, w0, h0);
        t.upsample_ms = ms(t0);
        t.total_ms = ms(t_all);
        Ok(Labelled {
            mask,
            depth,
            work_size: (w, h),
            timings: t,
            models,
            notes: out.notes,
            ground: out.ground,
            intrinsics,
            score: out.score,
        })
    }
}

/// The photo mirrored left-right.
fn mirror(rgb: &RgbImage) -> RgbImage {
    let (w, h) = (rgb.width(), rgb.height());
    let mut out = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            out.put(x, y, rgb.get(w - 1 - x, y));
        }
    }
    out
}

/// Milliseconds since `t` (the timings reported per image and per request).
pub fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Source index of each destination index for a nearest-neighbour resize along one axis
/// (pixel centres map to pixel centres).
fn nearest_indices(dst: usize, src: usize) -> Vec<usize> {
    (0..dst).map(|d| (((d as f32 + 0.5) * src as f32 / dst as f32) as usize).min(src - 1)).collect()
}

/// Nearest-neighbour resize of a depth map (keeps holes as holes, never blends across edges).
pub fn resize_depth_nearest(d: &DepthMap, w: usize, h: usize) -> DepthMap {
    if d.width() == w && d.height() == h {
        return d.clone();
    }
    let (xs, ys) = (nearest_indices(w, d.width()), nearest_indices(h, d.height()));
    let data = ys.iter().flat_map(|&sy| xs.iter().map(move |&sx| (sx, sy))).map(|(sx, sy)| d.get(sx, sy)).collect();
    DepthMap::from_raw(w, h, data, d.scale()).unwrap_or_else(|_| DepthMap::filled(w, h, 0.0, d.scale()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use freespace_core::scene::{render, SceneParams};

    #[test]
    fn sensor_depth_without_models_labels_a_generated_scene() {
        let s = render(&SceneParams { width: 320, height: 240, seed: 3, ..Default::default() });
        let cfg = LabellerConfig { depth: None, semantic_prior: None, features: None, ..Default::default() };
        let dir = tempfile::tempdir().unwrap();
        let mut l = Labeller::from_models_dir(dir.path(), cfg).unwrap();
        let out = l.label(&s.rgb, Some(&s.depth)).unwrap();
        assert_eq!((out.mask.width(), out.mask.height()), (320, 240));
        let iou = freespace_core::metrics::confusion(&out.mask, &s.free, None).unwrap().iou();
        assert!(iou > 0.85, "iou {iou}");
        assert_eq!(out.models, vec!["sensor depth".to_string()]);
    }

    #[test]
    fn the_fitted_plane_and_the_camera_are_exposed() {
        // Work size 160 of a 320×240 photo: the plane and intrinsics are the working resolution's.
        let s = render(&SceneParams { width: 320, height: 240, seed: 3, ..Default::default() });
        let cfg = LabellerConfig { depth: None, semantic_prior: None, features: None, work_long_side: 160, ..Default::default() };
        let dir = tempfile::tempdir().unwrap();
        let mut l = Labeller::from_models_dir(dir.path(), cfg.clone()).unwrap();
        let default = l.label(&s.rgb, Some(&s.depth)).unwrap();
        assert_eq!(default.work_size, (160, 120));
        assert_eq!(default.intrinsics, Intrinsics::from_hfov(160, 120, cfg.hfov_deg));
        // The scene's own camera (60°, not the default 70°): the plane it fits is the true floor.
        let cam = l.label_with_camera(&s.rgb, Some(&s.depth), Some(&s.intrinsics)).unwrap();
        assert_eq!(cam.intrinsics, s.intrinsics.scaled(320, 240, 160, 120));
        let fit = cam.ground.expect("a plane on sensor depth");
        let (n, h) = s.floor_plane_camera();
        assert!(freespace_core::linalg::dot3(fit.plane.normal, n) > 0.99, "{fit:?}");
        assert!((fit.camera_height_m - h).abs() < 0.05 * h, "{fit:?}");
        // The default camera is what `label` uses.
        let same = l.label_with_camera(&s.rgb, Some(&s.depth), Some(&Intrinsics::from_hfov(320, 240, cfg.hfov_deg))).unwrap();
        assert_eq!(same.mask, default.mask);
        assert_eq!(same.ground, default.ground);
    }

    #[test]
    fn missing_models_are_errors_or_degrade() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            Labeller::from_models_dir(dir.path(), LabellerConfig::default()),
            Err(LabelError::MissingModel(_))
        ));
        let (mut l, notes) = Labeller::from_models_dir_lenient(dir.path(), LabellerConfig::default()).unwrap();
        assert_eq!(notes.iter().filter(|n| n.contains("not found")).count(), 2, "{notes:?}");
        let s = render(&SceneParams { width: 64, height: 48, seed: 1, ..Default::default() });
        let out = l.label(&s.rgb, None).unwrap();
        assert!(out.notes.iter().any(|n| n.contains("RGB-only")));
        let bad = DepthMap::filled(10, 10, 1.0, freespace_core::image::DepthScale::Metric);
        assert!(matches!(l.label(&s.rgb, Some(&bad)), Err(LabelError::DepthSize { .. })));
    }

    #[test]
    fn concurrent_and_sequential_models_give_the_same_labels() {
        if !crate::runtime::available_or_skip("concurrent_and_sequential_models_give_the_same_labels") {
            return;
        }
        use freespace_onnx::fixtures;
        let dir = tempfile::tempdir().unwrap();
        let size = "size = { policy = \"multiple_of\", multiple = 4, long_side = 64 }";
        let d = dir.path().join("depth_fx");
        std::fs::create_dir_all(&d).unwrap();
        fixtures::depth("image", "depth", 2.0, 0.5).save(&d.join("model.onnx")).unwrap();
        std::fs::write(
            d.join("manifest.toml"),
            format!("role = \"depth\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n{size}\n[depth]\noutput = \"depth\"\nkind = \"depth\"\n"),
        )
        .unwrap();
        let p = dir.path().join("prior_fx");
        std::fs::create_dir_all(&p).unwrap();
        fixtures::segmenter("image", "logits", 4, &[1.0, -1.0], &[0.0, 0.3], false).save(&p.join("model.onnx")).unwrap();
        std::fs::write(
            p.join("manifest.toml"),
            format!("role = \"semantic_prior\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n{size}\n[semantic_prior]\noutput = \"logits\"\nfloor_classes = [1]\nactivation = \"softmax\"\n"),
        )
        .unwrap();
        let s = render(&SceneParams { width: 160, height: 120, seed: 5, ..Default::default() });
        let mut outs = Vec::new();
        for concurrent in [true, false] {
            let cfg = LabellerConfig {
                depth: Some("depth_fx".into()),
                semantic_prior: Some("prior_fx".into()),
                concurrent_models: concurrent,
                semantic_flip: false,
                ..Default::default()
            };
            let mut l = Labeller::from_models_dir(dir.path(), cfg).unwrap();
            let out = l.label(&s.rgb, None).unwrap();
            assert!(out.timings.depth_ms > 0.0 && out.timings.semantic_ms > 0.0);
            outs.push(out);
        }
        assert_eq!(outs[0].models, vec!["depth_fx".to_string(), "prior_fx".to_string()]);
        assert_eq!(outs[0].models, outs[1].models);
        assert_eq!(outs[0].mask, outs[1].mask);
        assert_eq!(outs[0].depth.as_ref().map(|d| d.as_slice().to_vec()), outs[1].depth.as_ref().map(|d| d.as_slice().to_vec()));
    }

    const FX_SIZE: &str = "size = { policy = \"multiple_of\", multiple = 4, long_side = 64 }";

    fn write_depth_fixture(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        freespace_onnx::fixtures::depth("image", "depth", 2.0, 0.5).save(&dir.join("model.onnx")).unwrap();
        std::fs::write(
            dir.join("manifest.toml"),
            format!("role = \"depth\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n{FX_SIZE}\n[depth]\noutput = \"depth\"\nkind = \"depth\"\n"),
        )
        .unwrap();
    }

    fn write_prior_fixture(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        freespace_onnx::fixtures::segmenter("image", "logits", 4, &[1.0, -1.0], &[0.0, 0.3], false).save(&dir.join("model.onnx")).unwrap();
        std::fs::write(
            dir.join("manifest.toml"),
            format!("role = \"semantic_prior\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n{FX_SIZE}\n[semantic_prior]\noutput = \"logits\"\nfloor_classes = [1]\nactivation = \"softmax\"\n"),
        )
        .unwrap();
    }

    #[test]
    fn int8_defaults_fall_back_to_their_float_models() {
        if !crate::runtime::available_or_skip("int8_defaults_fall_back_to_their_float_models") {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        write_depth_fixture(&dir.path().join("pydnet_indoor"));
        write_prior_fixture(&dir.path().join("deeplabv3_ade20k"));
        // The int8 defaults, whatever this CPU would choose.
        let int8 = || LabellerConfig {
            depth: Some(DEFAULT_DEPTH.into()),
            semantic_prior: Some(DEFAULT_SEMANTIC_PRIOR.into()),
            ..Default::default()
        };
        // Strict: the missing int8 folder is named, with the command that writes it.
        let err = Labeller::from_models_dir(dir.path(), int8()).unwrap_err();
        assert!(matches!(&err, LabelError::MissingInt8 { name, .. } if name == "pydnet_indoor"), "{err}");
        assert!(err.to_string().contains("freespace models quantize pydnet_indoor"), "{err}");
        // Lenient: the float models stand in, with a note each.
        let (mut l, notes) = Labeller::from_models_dir_lenient(dir.path(), int8()).unwrap();
        assert_eq!(notes.iter().filter(|n| n.contains("using its float model")).count(), 2, "{notes:?}");
        assert_eq!(l.config().depth.as_deref(), Some("pydnet_indoor"));
        assert_eq!(l.config().semantic_prior.as_deref(), Some("deeplabv3_ade20k"));
        let s = render(&SceneParams { width: 64, height: 48, seed: 2, ..Default::default() });
        assert_eq!(l.label(&s.rgb, None).unwrap().models, vec!["pydnet_indoor".to_string(), "deeplabv3_ade20k".to_string()]);
        // Without a semantic prior the default depth is the float model even when int8 exists.
        write_depth_fixture(&dir.path().join(DEFAULT_DEPTH));
        let cfg = LabellerConfig { semantic_prior: None, ..int8() };
        let (l, notes) = Labeller::from_models_dir_lenient(dir.path(), cfg).unwrap();
        assert_eq!(l.config().depth.as_deref(), Some(DEFAULT_DEPTH_WITHOUT_PRIOR), "{notes:?}");
        assert!(notes.iter().any(|n| n.contains("no semantic prior")), "{notes:?}");
        assert_eq!(default_models(true, true), (DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR));
        assert_eq!(default_models(true, false).0, DEFAULT_DEPTH_WITHOUT_PRIOR);
        assert_eq!(default_models(false, true), (DEFAULT_DEPTH_WITHOUT_PRIOR, FLOAT_SEMANTIC_PRIOR));
    }

    #[test]
    fn one_labeller_runs_several_configurations() {
        if !crate::runtime::available_or_skip("one_labeller_runs_several_configurations") {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        write_depth_fixture(&dir.path().join("depth_fx"));
        write_prior_fixture(&dir.path().join("prior_fx"));
        write_depth_fixture(&dir.path().join("depth_fx2"));
        let geo = LabellerConfig { depth: Some("depth_fx".into()), semantic_prior: Some("prior_fx".into()), ..Default::default() };
        let paper = LabellerConfig {
            depth: Some("depth_fx2".into()),
            semantic_prior: None,
            params: PipelineParams::paper(),
            ..Default::default()
        };
        let s = render(&SceneParams { width: 96, height: 72, seed: 4, ..Default::default() });
        let mut l = Labeller::from_models_dir(dir.path(), geo.clone()).unwrap();
        // Not loaded yet: an error, and `loaded_part` says what would be left out.
        assert!(matches!(l.label_as(&paper, &s.rgb, None), Err(LabelError::NotLoaded { role: "depth", .. })));
        let (part, dropped) = l.loaded_part(&paper);
        assert_eq!((part.depth, dropped), (None, vec![("depth", "depth_fx2".to_string())]));
        l.load_also(dir.path(), &paper).unwrap();
        l.load_also(dir.path(), &geo).unwrap();
        assert_eq!(l.loaded(), ["depth_fx", "depth_fx2", "prior_fx"]);
        // Each configuration runs its own models and gives what its own labeller gives.
        let a = l.label_as(&paper, &s.rgb, None).unwrap();
        assert_eq!(a.models, ["depth_fx2"]);
        let own = Labeller::from_models_dir(dir.path(), paper.clone()).unwrap().label(&s.rgb, None).unwrap();
        assert_eq!(a.mask, own.mask);
        let b = l.label_as(&geo, &s.rgb, None).unwrap();
        assert_eq!(b.models, ["depth_fx", "prior_fx"]);
        assert_eq!(b.mask, l.label(&s.rgb, None).unwrap().mask);
    }

    #[test]
    fn probability_is_the_fused_score_with_a_prior_and_the_mask_without() {
        if !crate::runtime::available_or_skip("probability_is_the_fused_score_with_a_prior_and_the_mask_without") {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        write_prior_fixture(&dir.path().join("prior_fx"));
        let s = render(&SceneParams { width: 160, height: 120, seed: 6, ..Default::default() });
        let cfg = LabellerConfig { depth: None, semantic_prior: Some("prior_fx".into()), features: None, ..Default::default() };
        let out = Labeller::from_models_dir(dir.path(), cfg).unwrap().label(&s.rgb, Some(&s.depth)).unwrap();
        let (p, source) = out.probability();
        assert_eq!((source, p.len()), (ProbabilitySource::Fused, 160 * 120));
        assert!(p.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(p.iter().any(|&v| v > 0.05 && v < 0.95), "a fused score is not just 0 and 1");
        // The mask is the score thresholded at 0.5 (with hysteresis and post-processing).
        let agree = p.iter().zip(out.mask.as_slice()).filter(|(&v, &m)| (v > 0.5) == m).count();
        assert!(agree as f64 > 0.95 * p.len() as f64, "{agree} of {}", p.len());
        let cfg = LabellerConfig { depth: None, semantic_prior: None, features: None, ..Default::default() };
        let out = Labeller::from_models_dir(dir.path(), cfg).unwrap().label(&s.rgb, Some(&s.depth)).unwrap();
        let (p, source) = out.probability();
        assert_eq!(source, ProbabilitySource::Mask);
        assert!(p.iter().zip(out.mask.as_slice()).all(|(&v, &m)| v == if m { 1.0 } else { 0.0 }));
    }

    #[test]
    fn nearest_resizes_keep_values() {
        let d = DepthMap::from_raw(2, 1, vec![1.0, 2.0], freespace_core::image::DepthScale::Metric).unwrap();
        let r = resize_depth_nearest(&d, 4, 2);
        assert_eq!(r.as_slice(), &[1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0]);
    }
}
