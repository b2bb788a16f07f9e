//! The per-frame processing shared by the node ([`crate::node`]) and log annotation
//! ([`crate::annotate`]): one [`Engine`] per worker (the labeller with the policy's models, or a
//! segmenter), and the output messages built from its result with the input's header.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{anyhow, bail, Context as _, Result};
use freespace_core::cloud::{floor_scale, organized_points_packed, CloudError, Decimation, PackedPoints, PointSource};
use freespace_core::geometry::Plane;
use freespace_core::grid::{project_mask, GroundFrame, GroundGrid, PlaneSource};
use freespace_core::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use freespace_core::mount::{choose_ground, Mount, MountSource, PlaneDecision, PlaneSmoother, PlaneTolerance};
use freespace_labeller::label::{Labelled, Labeller, ProbabilitySource};
use freespace_labeller::models::{self, SegmenterModel};
use freespace_labeller::policy::{labeller_config, LabelRequest, ModelChoice};
use freespace_labeller::runtime::SessionConfig;

use crate::convert;
use crate::msg::{Header, Image, OccupancyGrid, PointCloud2};
use crate::params::{Method, Params};

/// The policy request the parameters make: the same fields, defaults and rules as
/// `freespace label` (so the node's masks equal the CLI's for the mode; `camera_height` is
/// `label --camera-height`).
pub fn label_request(p: &Params) -> Result<LabelRequest> {
    let mode = match &p.mode {
        Some(m) => Some(m.parse().map_err(|e| anyhow!("mode '{m}': {e}"))?),
        None => None,
    };
    let params = match &p.pipeline_params {
        Some(f) => Some(
            serde_json::from_str(&std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?)
                .with_context(|| format!("{} is not valid JSON", f.display()))?,
        ),
        None => None,
    };
    let mut req = LabelRequest {
        profile: p.profile,
        mode,
        k: p.k,
        superpixels: p.superpixels,
        params,
        sensor_depth: p.depth_topic.is_some(),
        depth: ModelChoice::from_arg(p.depth_model.as_deref()),
        semantic_prior: ModelChoice::from_arg(p.semantic_prior.as_deref()),
        features: ModelChoice::from_arg(p.features.as_deref()),
        work_long_side: Some(p.work_size),
        flip: p.no_flip.then_some(false),
        threads: p.threads,
        concurrent_models: p.workers <= 1,
    };
    // A known camera height tells the labeller the floor's level (with sensor depth), as
    // `freespace label --camera-height` does.
    if let Some(h) = p.camera_height {
        req.set_camera_height(h).map_err(|e| anyhow!("camera_height: {e}"))?;
    }
    Ok(req)
}

/// The models directory the parameters name: `models`, else `$FREESPACE_MODELS`, else
/// `<repo>/models`.
pub fn models_dir(p: &Params) -> PathBuf {
    p.models.clone().unwrap_or_else(models::default_models_dir)
}

/// The segmenter folder of `method: model`: `segmenter` (a folder, or one in the models
/// directory), else the first segmenter-role model there.
pub fn segmenter_dir(p: &Params) -> Result<PathBuf> {
    let models_dir = models_dir(p);
    Ok(match &p.segmenter {
        Some(d) if d.is_dir() => d.clone(),
        Some(d) if models_dir.join(d).is_dir() => models_dir.join(d),
        Some(d) => bail!("segmenter folder {} not found (nor in {})", d.display(), models_dir.display()),
        None => freespace_labeller::policy::find_segmenter(&models_dir).ok_or_else(|| {
            anyhow!("method model needs a segmenter-role model and {} has none; use method auto, or pass --segmenter DIR", models_dir.display())
        })?,
    })
}

/// The ONNX Runtime session of the live segmenter. No spin-waiting threads: a robot's cores are
/// shared with the rest of its stack, and under load two spinning threads ran the default
/// segmenter 2-3x slower than one (docs/results.md, "The fast default segmenter").
pub fn segmenter_session(p: &Params) -> SessionConfig {
    SessionConfig { spinning: false, ..SessionConfig::with_threads(p.threads) }
}

/// What labels a frame: method `auto` (the labeller) or `model` (a segmenter).
pub enum Engine {
    /// The unsupervised labeller with the policy's models.
    Auto(Box<Labeller>),
    /// A `segmenter`-role model.
    Model(Box<SegmenterModel>),
}

/// One frame's result.
pub struct Labelling {
    /// The free-space mask, input size.
    pub mask: Mask,
    /// P(free) per pixel when the method gives one (the segmenter); `None`: the mask is binary.
    pub probability: Option<Vec<f32>>,
    /// P(free) per pixel the decision was made on, for `~/confidence`: the segmenter's
    /// probability, or the labeller's fused score (default mode with a semantic prior); `None`
    /// when the mode decides whole superpixels (no per-pixel score).
    pub score: Option<Vec<f32>>,
    /// The labeller's full result (depth, ground plane, intrinsics; its `mask` moved out), for
    /// the node's grid; `None` with a segmenter.
    pub labelled: Option<Labelled>,
}

impl Engine {
    /// Loads the engine `p.method` names (`log` gets the policy's warnings and notes).
    pub fn load(p: &Params, log: &dyn Fn(String)) -> Result<Engine> {
        let models_dir = models_dir(p);
        match p.method {
            Method::Auto => {
                let resolved = labeller_config(&models_dir, &label_request(p)?)?;
                if let Some(w) = &resolved.warning {
                    log(format!("warning: {w}"));
                }
                for n in &resolved.notes {
                    log(format!("note: {n}"));
                }
                let l = Labeller::from_models_dir(&models_dir, resolved.config).with_context(|| {
                    format!("loading the models from {} (run scripts/setup.sh, or pass --models DIR)", models_dir.display())
                })?;
                Ok(Engine::Auto(Box::new(l)))
            }
            Method::Model => {
                let dir = segmenter_dir(p)?;
                let s = SegmenterModel::open(&dir, &segmenter_session(p))
                    .with_context(|| format!("loading the segmenter {}", dir.display()))?;
                Ok(Engine::Model(Box::new(s)))
            }
        }
    }

    /// One line naming what labels the frames, for the start-up log and `/diagnostics`: the
    /// segmenter (`name (WxH, float|int8)`), or the labeller's models and profile.
    pub fn describe(&self, p: &Params) -> String {
        match self {
            Engine::Model(s) => format!("method model: segmenter {}", s.describe()),
            Engine::Auto(l) => {
                let c = l.config();
                let name = |n: &Option<String>| n.clone().unwrap_or_else(|| "none".into());
                format!(
                    "method auto, profile {}: depth {}, semantic prior {}, features {}",
                    p.profile,
                    if p.depth_topic.is_some() { "sensor".to_string() } else { name(&c.depth) },
                    name(&c.semantic_prior),
                    name(&c.features)
                )
            }
        }
    }

    /// Labels one frame (`depth`: registered sensor depth; `camera`: CameraInfo intrinsics,
    /// else the labeller's default field of view — both used by method `auto`).
    pub fn run(&mut self, rgb: &RgbImage, depth: Option<&DepthMap>, camera: Option<&Intrinsics>) -> Result<Labelling> {
        match self {
            Engine::Auto(l) => {
                let mut out = l.label_with_camera(rgb, depth, camera)?;
                let score = match out.probability() {
                    (p, ProbabilitySource::Fused) => Some(p),
                    (_, ProbabilitySource::Mask) => None,
                };
                let mask = std::mem::replace(&mut out.mask, Mask::new(0, 0));
                Ok(Labelling { mask, probability: None, score, labelled: Some(out) })
            }
            Engine::Model(s) => {
                let seg = s.predict(rgb)?;
                Ok(Labelling { mask: seg.argmax, score: Some(seg.probability.clone()), probability: Some(seg.probability), labelled: None })
            }
        }
    }
}

/// The image outputs of one frame, each with the input's header.
pub struct OutputImages {
    /// `~/mask`: mono8 class ids.
    pub mask: Image,
    /// `~/probability`: mono8 round(255 · P(free)) (0/255 for a binary mask).
    pub probability: Image,
    /// `~/overlay`: rgb8, when the photo was given.
    pub overlay: Option<Image>,
}

/// Builds `~/mask`, `~/probability` and (with `rgb`) `~/overlay` for one result.
pub fn output_images(header: &Header, mask: &Mask, probability: Option<&[f32]>, rgb: Option<&RgbImage>) -> OutputImages {
    let (w, h) = (mask.width(), mask.height());
    let prob = match probability {
        Some(p) if p.len() == w * h => convert::probability_msg(header, w, h, p),
        _ => convert::mono8(header, w, h, mask.as_slice().iter().map(|&f| if f { 255 } else { 0 }).collect()),
    };
    OutputImages {
        mask: convert::mask_msg(header, mask),
        probability: prob,
        overlay: rgb.map(|rgb| convert::overlay_msg(header, rgb, mask)),
    }
}

/// Where the node's 3-D outputs stand: the camera's mount, and the frame id of the robot's base
/// when the mount came from TF (then `~/grid_base` is published in that frame).
#[derive(Debug, Clone, PartialEq)]
pub struct MountInfo {
    /// The mount in use for this frame.
    pub mount: Mount,
    /// `base_frame`, when `mount` came from `/tf_static`.
    pub base_frame: Option<String>,
}

/// The mount the parameters give: known when `camera_height`, `camera_pitch` or `camera_roll`
/// was set, else the assumed 0.6 m level camera (fitted planes are then smoothed, not checked).
pub fn parameter_mount(p: &Params) -> Result<Mount> {
    let known = p.camera_height.is_some() || p.camera_pitch.is_some() || p.camera_roll.is_some();
    let d = crate::params::ASSUMED_MOUNT;
    Mount::from_parameters(
        p.camera_height.unwrap_or(d.0) as f64,
        p.camera_pitch.unwrap_or(d.1) as f64,
        p.camera_roll.unwrap_or(d.2) as f64,
        if known { MountSource::Parameters } else { MountSource::Assumed },
    )
    .map_err(|e| anyhow!("{e}"))
}

/// One frame's ground: the plane used and what was decided about the fitted one.
#[derive(Debug, Clone, Copy)]
pub struct FrameGround {
    /// The ground frame (camera coordinates, metres; its `metres_per_depth_unit` scales the
    /// labeller's depth).
    pub frame: GroundFrame,
    /// What [`choose_ground`] did.
    pub decision: PlaneDecision,
    /// Metres per unit of the labeller's depth, when known (metric depth: 1; relative depth:
    /// from the accepted plane, else from the floor under the free pixels).
    pub metres_per_unit: Option<f32>,
    /// The mask's intrinsics (input size).
    pub intrinsics: Intrinsics,
}

/// Per-worker state of the 3-D outputs: the plane smoother of an unknown mount.
#[derive(Debug, Default)]
pub struct GroundState {
    smoother: PlaneSmoother,
}

/// The intrinsics of a mask: those the labeller used (scaled), else CameraInfo's, else the
/// default field of view.
pub fn mask_intrinsics(mask: &Mask, labelled: Option<&Labelled>, camera: Option<&Intrinsics>) -> Intrinsics {
    let (w, h) = (mask.width(), mask.height());
    match (labelled, camera) {
        (Some(l), _) => l.intrinsics.scaled(l.work_size.0, l.work_size.1, w, h),
        (None, Some(k)) => *k,
        (None, None) => Intrinsics::default_for(w, h),
    }
}

impl GroundState {
    /// The ground of one frame: the labeller's plane checked against a known mount or smoothed
    /// (unknown mount), else the mount's floor.
    pub fn ground(&mut self, p: &Params, mask: &Mask, labelled: Option<&Labelled>, camera: Option<&Intrinsics>, mount: &Mount) -> Result<FrameGround> {
        let intrinsics = mask_intrinsics(mask, labelled, camera);
        let depth = labelled.and_then(|l| l.depth.as_ref());
        let tolerance = PlaneTolerance { max_angle_deg: p.plane_tolerance_deg, ..PlaneTolerance::default() };
        let smoother = (!mount.is_known()).then_some(&mut self.smoother);
        let (frame, decision) = choose_ground(labelled.and_then(|l| l.ground.as_ref()), depth.map(|d| d.scale()), mount, &tolerance, smoother)
            .ok_or_else(|| anyhow!("no ground frame for a camera {:.2} m above the floor", mount.height_m()))?;
        let metres_per_unit = match depth.map(|d| d.scale()) {
            None => None,
            Some(DepthScale::Metric) => Some(1.0),
            Some(DepthScale::Relative) if frame.source == PlaneSource::FittedRelative => Some(frame.metres_per_depth_unit),
            Some(DepthScale::Relative) => depth.and_then(|d| floor_scale(mask, d, &intrinsics, &mount.floor_plane(), 4)),
        };
        Ok(FrameGround { frame, decision, metres_per_unit, intrinsics })
    }
}

/// The grid of `mask` in `frame`, with the labeller's depth where its scale is known.
fn project(p: &Params, mask: &Mask, labelled: Option<&Labelled>, g: &FrameGround, mut frame: GroundFrame) -> Result<GroundGrid> {
    let depth = match (labelled.and_then(|l| l.depth.as_ref()), g.metres_per_unit) {
        (Some(d), Some(k)) => {
            frame.metres_per_depth_unit = k;
            Some(d)
        }
        _ => None,
    };
    Ok(project_mask(mask, &g.intrinsics, &frame, depth, &crate::node::grid_params(p))?)
}

/// `~/grid`: `mask` on the frame's ground plane, in the camera's ground frame.
pub fn camera_grid(p: &Params, mask: &Mask, labelled: Option<&Labelled>, g: &FrameGround) -> Result<GroundGrid> {
    project(p, mask, labelled, g, g.frame)
}

/// `~/grid_base`: `mask` on the mount's floor, in the robot's base frame (x forward, y left,
/// origin under the base).
pub fn base_grid(p: &Params, mask: &Mask, labelled: Option<&Labelled>, g: &FrameGround, mount: &Mount) -> Result<GroundGrid> {
    project(p, mask, labelled, g, mount.base_ground_frame())
}

/// The decimation of an input of `width × height`: exact when the factor divides both sides,
/// else (the error returned beside it, for a counted warning) cropping the partial blocks.
pub fn decimation(p: &Params, width: usize, height: usize) -> (Decimation, Option<CloudError>) {
    match Decimation::exact(width, height, p.decimation) {
        Ok(d) => (d, None),
        Err(e) => {
            let d = Decimation::cropping(width, height, p.decimation).unwrap_or(Decimation { factor: 1, input: (width, height), output: (width, height) });
            (d, Some(e))
        }
    }
}

/// `~/points`: the organized cloud (camera optical frame, metres) at `d`'s output size: sensor
/// depth where given; else the labeller's depth at its known scale, with the free pixels of
/// relative (monocular) depth on the frame's floor; else the floor of the frame's ground.
pub fn points(p: &Params, d: &Decimation, mask: &Mask, sensor_depth: Option<&DepthMap>, labelled: Option<&Labelled>, g: &FrameGround) -> PackedPoints {
    let floor = Plane { normal: g.frame.z, d: g.frame.camera_height_m };
    let source = match (sensor_depth, labelled.and_then(|l| l.depth.as_ref()), g.metres_per_unit) {
        (Some(s), _, _) => PointSource::Depth { depth: s, metres_per_unit: 1.0 },
        (None, Some(l), Some(k)) if l.scale() == DepthScale::Relative => PointSource::FloorWhere { depth: l, metres_per_unit: k, floor: &floor, on_floor: mask.as_slice() },
        (None, Some(l), Some(k)) => PointSource::Depth { depth: l, metres_per_unit: k },
        _ => PointSource::Floor(&floor),
    };
    organized_points_packed(d, &g.intrinsics, source, p.max_range)
}

/// `~/confidence` values: 255 · the confidence in each pixel's own class (P(free) on a free
/// pixel, 1 − P(free) on a not-free one); 255 everywhere when the method has no per-pixel score.
pub fn confidence(mask: &[bool], p_free: Option<&[f32]>) -> Vec<u8> {
    match p_free {
        Some(p) if p.len() == mask.len() => mask
            .iter()
            .zip(p)
            .map(|(&m, &q)| convert::unit_to_u8(if m { q } else { 1.0 - q }))
            .collect(),
        _ => vec![255; mask.len()],
    }
}

/// The Nav2 semantic segmentation layer's three inputs of one frame, at one resolution, each
/// with the input's header.
pub struct LayerInputs {
    /// `~/mask` (mono8 class ids), decimated.
    pub mask: Image,
    /// `~/confidence` (mono8), decimated.
    pub confidence: Image,
    /// `~/points` (organized `PointCloud2`), when asked for.
    pub points: Option<PointCloud2>,
}

/// Builds [`LayerInputs`]: `d` picks the same pixels for all three.
pub fn layer_inputs(header: &Header, d: &Decimation, mask: &Mask, score: Option<&[f32]>, points: Option<PackedPoints>) -> LayerInputs {
    let (ow, oh) = d.output;
    let sampled;
    let m: &[bool] = if d.factor == 1 {
        mask.as_slice()
    } else {
        sampled = d.sample(mask.as_slice());
        &sampled
    };
    let score = score.filter(|s| s.len() == mask.as_slice().len());
    let conf = match score {
        Some(s) if d.factor == 1 => confidence(m, Some(s)),
        Some(s) => confidence(m, Some(&d.sample(s))),
        None => confidence(m, None),
    };
    LayerInputs {
        mask: convert::mono8(header, ow, oh, m.iter().map(|&f| f as u8).collect()),
        confidence: convert::mono8(header, ow, oh, conf),
        points: points.map(|pts| convert::cloud_msg(header, ow, oh, pts)),
    }
}

/// Something about one frame worth counting (and logging, throttled): `kind` names the counter.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameNote {
    /// Counter name (`grid_failed`, `bad_decimation`, …).
    pub kind: &'static str,
    /// What happened, for the log.
    pub message: String,
}

/// Every output message of one labelled frame, each with the input's header, and what happened
/// on the way.
pub struct FrameOutputs {
    /// `~/mask`, `~/confidence`, `~/points`.
    pub layer: LayerInputs,
    /// `~/probability` (mono8 round(255 · P(free)); 0/255 for a binary mask), decimated as the mask.
    pub probability: Image,
    /// `~/overlay`, input size, with `overlay`.
    pub overlay: Option<Image>,
    /// `~/grid` (camera ground frame), with `grid`.
    pub grid: Option<OccupancyGrid>,
    /// `~/grid_base` (the base frame), with `grid` and a mount from TF.
    pub grid_base: Option<OccupancyGrid>,
    /// The ground used: where its plane came from and what was decided about the fitted one.
    pub plane: Option<(PlaneSource, PlaneDecision)>,
    /// Warnings to count.
    pub notes: Vec<FrameNote>,
    /// Stage timings, ms (`grid`, `points`).
    pub stages: Vec<(&'static str, f64)>,
}

/// The name of a plane decision, for counters.
pub fn decision_name(d: &PlaneDecision) -> &'static str {
    match d {
        PlaneDecision::Fitted => "fitted",
        PlaneDecision::Smoothed => "smoothed",
        PlaneDecision::Rejected { .. } => "rejected",
        PlaneDecision::Outlier => "outlier",
        PlaneDecision::NoFit => "no_fit",
    }
}

/// The name of a plane source, for counters.
pub fn source_name(s: PlaneSource) -> &'static str {
    match s {
        PlaneSource::FittedMetric => "fitted_metric",
        PlaneSource::FittedRelative => "fitted_relative",
        PlaneSource::Mount => "mount",
    }
}

/// Builds [`FrameOutputs`] of one frame (the node's worker and `freespace annotate` both call
/// this). `rgb` for the overlay; `sensor_depth` the registered depth at the image's size;
/// `camera` CameraInfo's intrinsics; `state` the worker's plane smoother.
#[allow(clippy::too_many_arguments)]
pub fn frame_outputs(
    p: &Params,
    header: &Header,
    l: &Labelling,
    rgb: Option<&RgbImage>,
    sensor_depth: Option<&DepthMap>,
    camera: Option<&Intrinsics>,
    mount: &MountInfo,
    state: &mut GroundState,
) -> FrameOutputs {
    let mask = &l.mask;
    let labelled = l.labelled.as_ref();
    let mut notes = Vec::new();
    let mut stages = Vec::new();
    let (dec, dec_err) = decimation(p, mask.width(), mask.height());
    if let Some(e) = dec_err {
        notes.push(FrameNote { kind: "bad_decimation", message: format!("{e}; the partial blocks at the right and bottom are left out") });
    }
    let need_ground = p.grid || p.points;
    let ground = if need_ground {
        match catch_unwind(AssertUnwindSafe(|| state.ground(p, mask, labelled, camera, &mount.mount))) {
            Ok(Ok(g)) => Some(g),
            Ok(Err(e)) => {
                notes.push(FrameNote { kind: "grid_failed", message: format!("{e:#}") });
                None
            }
            Err(_) => {
                notes.push(FrameNote { kind: "grid_failed", message: "the ground plane panicked".into() });
                None
            }
        }
    } else {
        None
    };
    let (mut grid, mut grid_base) = (None, None);
    if let (true, Some(g)) = (p.grid, &ground) {
        let t0 = Instant::now();
        match catch_unwind(AssertUnwindSafe(|| camera_grid(p, mask, labelled, g))) {
            Ok(Ok(c)) => grid = Some(convert::grid_msg(header, &c)),
            Ok(Err(e)) => notes.push(FrameNote { kind: "grid_failed", message: format!("{e:#}") }),
            Err(_) => notes.push(FrameNote { kind: "grid_failed", message: "the grid projection panicked".into() }),
        }
        if let Some(base) = &mount.base_frame {
            match catch_unwind(AssertUnwindSafe(|| base_grid(p, mask, labelled, g, &mount.mount))) {
                Ok(Ok(b)) => grid_base = Some(convert::grid_msg_in(&Header { stamp: header.stamp, frame_id: base.clone() }, &b)),
                Ok(Err(e)) => notes.push(FrameNote { kind: "grid_failed", message: format!("base frame: {e:#}") }),
                Err(_) => notes.push(FrameNote { kind: "grid_failed", message: "the base-frame grid panicked".into() }),
            }
        }
        stages.push(("grid", t0.elapsed().as_secs_f64() * 1e3));
    }
    let t0 = Instant::now();
    let pts = match (p.points, &ground) {
        (true, Some(g)) => Some(points(p, &dec, mask, sensor_depth, labelled, g)),
        (true, None) => Some(PackedPoints::nan(dec.output.0 * dec.output.1)),
        _ => None,
    };
    let layer = layer_inputs(header, &dec, mask, l.score.as_deref(), pts);
    let prob = l.probability.as_deref().filter(|q| q.len() == mask.as_slice().len());
    let sampled;
    let prob = match prob {
        Some(q) if dec.factor > 1 => {
            sampled = dec.sample(q);
            Some(sampled.as_slice())
        }
        q => q,
    };
    let (ow, oh) = dec.output;
    let probability = match prob {
        Some(q) => convert::probability_msg(header, ow, oh, q),
        None => convert::mono8(header, ow, oh, layer.mask.data.iter().map(|&f| if f == 1 { 255 } else { 0 }).collect()),
    };
    stages.push(("points", t0.elapsed().as_secs_f64() * 1e3));
    FrameOutputs {
        layer,
        probability,
        overlay: rgb.map(|rgb| convert::overlay_msg(header, rgb, mask)),
        grid,
        grid_base,
        plane: ground.map(|g| (g.frame.source, g.decision)),
        notes,
        stages,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `camera_height` reaches the labeller as `label --camera-height` does; a bad one is an error.
    #[test]
    fn the_camera_height_is_the_labellers_floor_level() {
        let none = label_request(&Params::default()).unwrap();
        assert!(none.params.is_none());
        let r = label_request(&Params { camera_height: Some(0.45), ..Params::default() }).unwrap();
        let h = r.params.as_ref().and_then(|v| v["ground"]["camera_height_m"].as_f64()).unwrap();
        assert!((h - 0.45).abs() < 1e-6, "{h}");
        assert!(label_request(&Params { camera_height: Some(-1.0), ..Params::default() }).is_err());
    }
}
