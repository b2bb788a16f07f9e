//! The per-frame processing shared by the node ([`crate::node`]) and log annotation
//! ([`crate::annotate`]): one [`Engine`] per worker (the labeller with the policy's models, or a
//! segmenter), and the output messages built from its result with the input's header.

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context as _, Result};
use freespace_core::image::{DepthMap, Intrinsics, Mask, RgbImage};
use freespace_labeller::label::{Labelled, Labeller};
use freespace_labeller::models::{self, SegmenterModel};
use freespace_labeller::policy::{labeller_config, LabelRequest, ModelChoice};
use freespace_labeller::runtime::SessionConfig;

use crate::convert;
use crate::msg::{Header, Image};
use crate::params::{Method, Params};

/// The policy request the parameters make: the same fields, defaults and rules as
/// `freespace label` (so the node's masks equal the CLI's for the mode).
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
    Ok(LabelRequest {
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
    })
}

/// The models directory the parameters name: `models`, else `$FREESPACE_MODELS`, else
/// `<repo>/models`.
pub fn models_dir(p: &Params) -> PathBuf {
    p.models.clone().unwrap_or_else(models::default_models_dir)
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
                let dir = match &p.segmenter {
                    Some(d) if d.is_dir() => d.clone(),
                    Some(d) if models_dir.join(d).is_dir() => models_dir.join(d),
                    Some(d) => bail!("segmenter folder {} not found (nor in {})", d.display(), models_dir.display()),
                    None => freespace_labeller::policy::find_segmenter(&models_dir).ok_or_else(|| {
                        anyhow!(
                            "method model needs a segmenter-role model and {} has none; use method auto, or pass --segmenter DIR",
                            models_dir.display()
                        )
                    })?,
                };
                let s = SegmenterModel::open(&dir, &SessionConfig::with_threads(p.threads))
                    .with_context(|| format!("loading the segmenter {}", dir.display()))?;
                Ok(Engine::Model(Box::new(s)))
            }
        }
    }

    /// Labels one frame (`depth`: registered sensor depth; `camera`: CameraInfo intrinsics,
    /// else the labeller's default field of view — both used by method `auto`).
    pub fn run(&mut self, rgb: &RgbImage, depth: Option<&DepthMap>, camera: Option<&Intrinsics>) -> Result<Labelling> {
        match self {
            Engine::Auto(l) => {
                let mut out = l.label_with_camera(rgb, depth, camera)?;
                let mask = std::mem::replace(&mut out.mask, Mask::new(0, 0));
                Ok(Labelling { mask, probability: None, labelled: Some(out) })
            }
            Engine::Model(s) => {
                let seg = s.predict(rgb)?;
                Ok(Labelling { mask: seg.argmax, probability: Some(seg.probability), labelled: None })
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
