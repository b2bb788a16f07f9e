//! The label-free free-space pipeline: superpixels → per-superpixel descriptors and prior →
//! weighted k-means → free-space cluster → mask post-processing. Three modes:
//!
//! * [`Mode::Paper`] — Sevastopoulos et al. as published: DASP on depth, aligned features,
//!   weighted k-means (k = 5) with the depth prior, the cluster with the largest depth.
//! * [`Mode::Tsutsui`] — Tsutsui et al.'s RGB-only method: SLIC, aligned features + centroid,
//!   the location prior, cluster 0.
//! * [`Mode::Geometric`] (default) — what depth gives beyond "far": a RANSAC ground plane under
//!   the camera, each superpixel's height above it and its normal give a ground prior; k-means
//!   over appearance, features and geometry groups the floor; the cluster with the largest
//!   prior is kept where geometry agrees, connected to where the robot stands.
//!
//! Models (depth, features, a semantic prior) run outside this crate; their outputs come in as
//! plain arrays, so the whole pipeline is pure and runs in the browser too.

use crate::align::{align, AlignParams, Descriptors, FeatureGrid};
use crate::appearance::{self_trained_prior, AppearanceParams};
use crate::cluster::{depth_prior, disparity_prior, select_cluster, weighted_kmeans, KMeansParams, LocationPrior, Selection};
use crate::dasp::{dasp, DaspParams};
use crate::geometry::{fit_floor_planes, ground_cues, FloorPlanes, GroundFit, GroundParams};
use crate::image::{check_same_size, DepthMap, DepthScale, ImageError, Intrinsics, Mask, RgbImage};
use crate::postprocess::{postprocess, PostprocessParams};
use crate::slic::{rgb_to_lab, slic, SlicParams};
use crate::superpixels::{Members, Superpixels};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Pipeline errors.
#[derive(Debug, Error)]
pub enum PipelineError {
    /// An input has the wrong size.
    #[error(transparent)]
    Image(#[from] ImageError),
    /// A feature grid is malformed.
    #[error(transparent)]
    Align(#[from] crate::align::AlignError),
    /// A per-pixel prior has the wrong length.
    #[error("the semantic prior has {got} values but the image has {want} pixels")]
    PriorSize {
        /// Pixels in the image.
        want: usize,
        /// Values given.
        got: usize,
    },
}

/// Which variant of the method runs. Names (serde, [`std::str::FromStr`], [`std::fmt::Display`]):
/// `geometric` (alias `default`, the CLI's name for it), `paper`, `tsutsui`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Ground-plane guided (default): works on real photos.
    #[default]
    #[serde(alias = "default")]
    Geometric,
    /// The depth-guided paper as published.
    Paper,
    /// Tsutsui et al., RGB only.
    Tsutsui,
}

/// A mode name that is none of `geometric` (alias `default`), `paper`, `tsutsui`.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown mode '{0}': expected geometric (alias default), paper or tsutsui")]
pub struct UnknownMode(pub String);

impl std::str::FromStr for Mode {
    type Err = UnknownMode;
    /// Parses a mode name with the serde derive above (one parser for JSON, CLI and HTTP).
    fn from_str(s: &str) -> Result<Self, UnknownMode> {
        use serde::de::value::{Error, StrDeserializer};
        Mode::deserialize(StrDeserializer::<Error>::new(s)).map_err(|_| UnknownMode(s.to_string()))
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Mode::Geometric => "geometric",
            Mode::Paper => "paper",
            Mode::Tsutsui => "tsutsui",
        })
    }
}

/// How strongly each cue enters the default mode. Defaults were chosen on generated scenes
/// and the probes in `../shared/docs` (never on evaluation labels).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CueParams {
    /// σ of the height-above-ground likelihood, in camera heights (0.2; chosen on the hospital
    /// `train` split with monocular depth).
    pub height_sigma: f32,
    /// Normals must agree with the plane for full ground likelihood: weight = clamp((cos −
    /// lo)/(1 − lo)) with lo = `normal_cos_floor` (0 disables the normal cue).
    pub normal_cos_floor: f32,
    /// Superpixels whose ground prior is below this are never free (geometry veto).
    pub veto_below: f32,
    /// Superpixels whose ground prior is above this are free whatever their cluster.
    pub accept_above: f32,
    /// Weight of the semantic prior against the geometric one when both exist (0–1; 0.6 chosen
    /// on the hospital `train` split).
    pub semantic_weight: f32,
    /// Weight of the geometric descriptors (height, normal) in k-means relative to colour.
    pub geometry_feature_weight: f32,
    /// Below this fraction of floor pixels the semantic prior is taken to have failed (crowded
    /// or tilted views) and `semantic_weight_when_empty` applies.
    pub semantic_min_fraction: f32,
    /// Semantic weight when the semantic prior sees (almost) no floor.
    pub semantic_weight_when_empty: f32,
    /// Keep only free space connected to the bottom border even when a semantic prior is
    /// present. Off: with a segmenter, floor seen beyond an obstacle is trusted (measured on
    /// the hospital `train` split: +0.018 mean IoU); without one, bottom anchoring helps.
    pub anchor_bottom_with_semantic: bool,
    /// Share of the superpixel-averaged semantic probability in the per-pixel score (fills
    /// small dark patches of the segmenter's output inside a superpixel).
    pub semantic_superpixel_share: f32,
    /// Hysteresis: pixels scoring above 0.5 are free, and so are pixels scoring at least this
    /// that connect to them (0.5 = plain threshold).
    pub hysteresis_low: f32,
    /// Fit the ground plane on superpixels the semantic prior calls floor (else on the lower
    /// image).
    pub plane_from_semantic: bool,
    /// Per-pixel score above which a pixel is free space (with a semantic prior).
    pub threshold: f32,
    /// Weight of the k-means decision (superpixel in the free cluster or not) in the per-pixel
    /// score with a semantic prior: the clustering groups superpixels that look like the
    /// confident floor.
    pub cluster_vote: f32,
    /// Superpixels on a raised horizontal surface ([`crate::geometry::FloorPlanes::raised`]:
    /// a table, bench, sill or bed above the floor) get no ground likelihood. On (generated
    /// scenes seen from 1.2 m: raised tops called free 40 % → 0.9 %; hospital `train` without
    /// a prior 0.678 → 0.688, with it ±0.000; docs/results.md).
    pub raised_veto: bool,
    /// With a semantic prior, the per-pixel score of a superpixel on a raised surface is at
    /// most this (below `threshold`: not free whatever the prior says; 1 = no cap). Needs
    /// `raised_veto`. Off: 0.45 cost 0.011 on hospital `train` (monocular depth puts parts of
    /// the real floor on raised levels).
    pub raised_score_cap: f32,
    /// Floors that look like walls (issue 22, on): where the prior and the geometry disagree
    /// inside a floor region, the plane decides ([`plane_fill`]). Superpixels on the fitted
    /// floor plane, not on a raised surface, reached from confident floor through such
    /// superpixels, are free where the prior did not call them so, region by region: a region
    /// is kept when its outline is mostly free space or the image's bottom and sides (not an
    /// obstacle boundary) and it looks like the floor around it. Chosen on hospital `train`
    /// (512 px, float models): 0.8269 → 0.8309; full resolution 0.8286 → 0.8323 float, 0.8258
    /// → 0.8256 with the int7/int8 twins (docs/results.md).
    pub plane_fill: bool,
    /// The plane fill also without a semantic prior (where the per-photo appearance model
    /// stands for the prior). Off: hospital `train` without a prior 0.6865 → 0.6846 with it.
    pub plane_fill_without_prior: bool,
    /// Height band of the plane fill, in camera heights (0.1, the RANSAC inlier band; 0.05:
    /// 0.8296, 0.2–0.3: 0.8306–0.8309 on `train`).
    pub plane_fill_band: f32,
    /// The plane fill's superpixels need a normal with at least this cosine to the plane's
    /// (0.8; 0.75–0.85 the same on `train`, 0.9: 0.8275, 0.95: 0.8274, 0.6: 0.8294).
    pub plane_fill_min_cos: f32,
    /// Seeds of the plane fill: superpixels whose mean score (fused score with a prior, the
    /// clustering prior without one) is at least this.
    pub plane_fill_seed: f32,
    /// The plane fill takes no superpixel whose mean semantic prior is below this (0: the
    /// plane decides whatever the prior says).
    pub plane_fill_min_prior: f32,
    /// Obstacle pixels of the plane fill: off the plane and scoring below this. No pixel
    /// above the lowest obstacle pixel of its column is filled (0, off: 0.1 and 0.2 cost
    /// 0.001 on `train`; the outline test below stands for it).
    pub plane_fill_obstacle: f32,
    /// A connected region of the plane fill is kept when at least this share of its outline
    /// is free space or the image's bottom and sides (0: every region). 0.6 (0.5–0.7 within
    /// 0.001 on `train`; without the outline test, in a first version with normal 0.9 and
    /// obstacle 0.2, the fill cost 0.011: walls' feet, people's shoes).
    pub plane_fill_enclosed: f32,
    /// A region of the plane fill is kept when its mean CIELAB colour is within this distance
    /// (ΔE, CIE76) of the free pixels on its outline: floor the prior misses looks like the
    /// floor around it; a box the depth flattens into the floor does not (above 400, more
    /// than any two colours differ: no test). 7: hospital `train` 0.8306 → 0.8309 at 512 px
    /// (float models; 5–7 the same, 3: 0.8295).
    pub plane_fill_max_colour_distance: f32,
}

impl Default for CueParams {
    fn default() -> Self {
        Self {
            height_sigma: 0.2,
            normal_cos_floor: 0.5,
            veto_below: 0.1,
            accept_above: 0.9,
            semantic_weight: 0.6,
            geometry_feature_weight: 2.0,
            semantic_min_fraction: 0.02,
            semantic_weight_when_empty: 0.2,
            anchor_bottom_with_semantic: false,
            semantic_superpixel_share: 0.0,
            hysteresis_low: 0.5,
            plane_from_semantic: true,
            threshold: 0.5,
            cluster_vote: 0.0,
            raised_veto: true,
            raised_score_cap: 1.0,
            plane_fill: true,
            plane_fill_without_prior: false,
            plane_fill_band: 0.1,
            plane_fill_min_cos: 0.8,
            plane_fill_seed: 0.7,
            plane_fill_min_prior: 0.0,
            plane_fill_obstacle: 0.0,
            plane_fill_enclosed: 0.6,
            plane_fill_max_colour_distance: 7.0,
        }
    }
}

/// All pipeline parameters; every part has its paper default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PipelineParams {
    /// Variant.
    pub mode: Mode,
    /// DASP (used when depth is given).
    pub dasp: DaspParams,
    /// SLIC (RGB-only fallback and Tsutsui mode).
    pub slic: SlicParams,
    /// Feature alignment.
    pub align: AlignParams,
    /// Weighted k-means.
    pub kmeans: KMeansParams,
    /// Location prior (Tsutsui mode, and the default mode without depth).
    pub location: LocationPrior,
    /// Ground-plane fit.
    pub ground: GroundParams,
    /// Cue fusion of the default mode.
    pub cues: CueParams,
    /// Per-image appearance model of the default mode without a semantic prior (needs features).
    pub appearance: AppearanceParams,
    /// Mask post-processing (default mode; the paper and Tsutsui modes use none).
    pub post: PostprocessParams,
    /// Which reading of the paper's free-space rule [`Mode::Paper`] runs.
    pub paper_rule: PaperRule,
}

/// The two readings of the depth-guided paper's rule "the free-space cluster is the one with
/// the largest depth" ([`Mode::Paper`]). Names (serde): `farthest`, `nearest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PaperRule {
    /// Literal (default): the depth prior (mean depth / largest) and the cluster with the
    /// largest mean depth, the farthest.
    #[default]
    Farthest,
    /// Monodepth2, the paper's depth network, outputs disparity: the prior is the disparity
    /// (inverse depth / largest) and the cluster with the largest mean disparity, the nearest.
    Nearest,
}

impl Default for PipelineParams {
    fn default() -> Self {
        Self {
            mode: Mode::Geometric,
            dasp: DaspParams { target_count: Some(600), ..Default::default() },
            slic: SlicParams::default(),
            align: AlignParams::default(),
            kmeans: KMeansParams::default(),
            location: LocationPrior::default(),
            ground: GroundParams::default(),
            cues: CueParams::default(),
            appearance: AppearanceParams::default(),
            post: PostprocessParams::default(),
            paper_rule: PaperRule::Farthest,
        }
    }
}

impl PipelineParams {
    /// The paper's configuration (k = 5, largest depth, no post-processing).
    pub fn paper() -> Self {
        Self { mode: Mode::Paper, ..Default::default() }
    }
    /// Tsutsui et al.'s configuration (SLIC, k = 4, cluster 0, no post-processing).
    pub fn tsutsui() -> Self {
        Self { mode: Mode::Tsutsui, kmeans: KMeansParams { k: 4, ..Default::default() }, ..Default::default() }
    }
}

/// Inputs of one image. Depth and features are optional; without depth the default mode
/// falls back to RGB only (SLIC + location prior) and says so in [`PipelineOutput::notes`].
#[derive(Debug, Clone, Copy)]
pub struct PipelineInput<'a> {
    /// The photo.
    pub rgb: &'a RgbImage,
    /// Depth (sensor or monocular; relative depth is handled scale-free).
    pub depth: Option<&'a DepthMap>,
    /// Camera intrinsics (use [`Intrinsics::default_for`] when unknown).
    pub intrinsics: Intrinsics,
    /// Feature grids of a pretrained network (may be empty).
    pub features: &'a [&'a FeatureGrid],
    /// Per-pixel probability of floor from a pretrained segmenter (row-major), if any.
    pub semantic_prior: Option<&'a [f32]>,
}

/// Everything the pipeline decided, for masks, overlays and debugging.
#[derive(Debug, Clone)]
pub struct PipelineOutput {
    /// The free-space mask.
    pub mask: Mask,
    /// The mask before post-processing (selected superpixels).
    pub raw_mask: Mask,
    /// The superpixels.
    pub superpixels: Superpixels,
    /// Prior weight per superpixel.
    pub prior: Vec<f32>,
    /// Cluster per superpixel.
    pub assignment: Vec<usize>,
    /// The cluster taken as free space.
    pub free_cluster: usize,
    /// Free-space decision per superpixel (before post-processing).
    pub free_superpixels: Vec<bool>,
    /// The ground plane, when one was fitted.
    pub ground: Option<GroundFit>,
    /// Human-readable notes: fallbacks taken and why.
    pub notes: Vec<String>,
    /// The per-pixel free-space score the mask was decided from (row-major, in [0, 1]), where
    /// the mode has one: the default mode with a semantic prior, whose score fuses the prior
    /// with the superpixels' geometric likelihood and is thresholded at `cues.threshold` with
    /// hysteresis before post-processing. `None` in the other modes, which decide whole
    /// superpixels (cluster membership, veto and accept rules).
    pub score: Option<Vec<f32>>,
}

/// Runs the pipeline on one image.
pub fn run(input: &PipelineInput<'_>, p: &PipelineParams) -> Result<PipelineOutput, PipelineError> {
    let (w, h) = (input.rgb.width(), input.rgb.height());
    if let Some(d) = input.depth {
        check_same_size("depth", w, h, d.width(), d.height())?;
    }
    if let Some(sp) = input.semantic_prior {
        if sp.len() != w * h {
            return Err(PipelineError::PriorSize { want: w * h, got: sp.len() });
        }
    }
    let mut notes = Vec::new();
    let use_dasp = input.depth.is_some() && p.mode != Mode::Tsutsui;
    let sp = if let (true, Some(d)) = (use_dasp, input.depth) {
        dasp(input.rgb, d, &input.intrinsics, &p.dasp)?
    } else {
        if input.depth.is_none() && p.mode != Mode::Tsutsui {
            notes.push("no depth: RGB-only mode (SLIC superpixels, location prior)".to_string());
        }
        slic(input.rgb, input.depth, &input.intrinsics, &p.slic)?
    };
    let members = sp.members();
    let semantic = input.semantic_prior.map(|s| per_superpixel_mean(&members, s));

    // Priors and the ground plane.
    let location = p.location.weights(&members, w, h);
    let mut ground = None;
    let mut geo_prior: Option<Vec<f32>> = None;
    let mut raised: Vec<bool> = Vec::new();
    let prior: Vec<f32> = match p.mode {
        Mode::Paper if p.paper_rule == PaperRule::Nearest => disparity_prior(&sp),
        Mode::Paper => depth_prior(&sp),
        Mode::Tsutsui => location.clone(),
        Mode::Geometric => {
            let guide = if p.cues.plane_from_semantic { semantic.as_deref() } else { None };
            let metric = input.depth.is_some_and(|d| d.scale() == DepthScale::Metric);
            let planes = match input.depth {
                Some(_) => fit_floor_planes(&sp, h, &p.ground, guide, metric),
                None => None,
            };
            if let (true, Some(pl)) = (p.cues.raised_veto, &planes) {
                raised = on_raised(&sp, pl, &p.ground);
            }
            ground = planes.map(|pl| pl.floor);
            if input.depth.is_some() && ground.is_none() {
                notes.push("no ground plane found in the lower image: location prior used".to_string());
            }
            let mut geo = match &ground {
                Some(fit) => ground_prior(&sp, fit, &p.cues),
                None => location.clone(),
            };
            for (g, _) in geo.iter_mut().zip(&raised).filter(|(_, r)| **r) {
                *g = 0.0;
            }
            geo_prior = Some(geo.clone());
            match &semantic {
                Some(s) => {
                    let a = p.cues.semantic_weight.clamp(0.0, 1.0);
                    geo.iter().zip(s).map(|(g, s)| (1.0 - a) * g + a * s).collect()
                }
                None => geo,
            }
        }
    };

    // Descriptors: aligned features (if any) + simple per-superpixel cues.
    let desc = descriptors(&sp, &members, w, h, input, &ground, p)?;
    // Without a semantic prior, appearance learnt from the confident geometry of this image
    // (finest feature grid + colour; the coarser grids overfit: 0.672 on `train` with the
    // first two grids, 0.665 with all three, 0.691 with the first).
    let pixels: Vec<u32> = sp.stats.iter().map(|s| s.pixel_count).collect();
    let mut prior = prior;
    if p.mode == Mode::Geometric && semantic.is_none() && ground.is_some() && !input.features.is_empty() && p.appearance.weight > 0.0 {
        let mut q = p.clone();
        q.cues.geometry_feature_weight = 0.0;
        let finest = PipelineInput { features: &input.features[..1], ..*input };
        let app = descriptors(&sp, &members, w, h, &finest, &ground, &q)?;
        match self_trained_prior(&app, &prior, &pixels, &p.appearance) {
            Some(pa) => {
                let a = p.appearance.weight.clamp(0.0, 1.0);
                for (v, q) in prior.iter_mut().zip(&pa) {
                    *v = (1.0 - a) * *v + a * q;
                }
            }
            None => notes.push("too few confident superpixels for the appearance model: geometry alone".to_string()),
        }
    }
    let km = weighted_kmeans(&desc, &prior, &p.kmeans);
    let k = p.kmeans.k.max(1);
    let free_cluster = match p.mode {
        Mode::Paper => {
            let depth: Vec<f32> = sp.stats.iter().map(|s| s.mean_depth_m).collect();
            let sel = match p.paper_rule {
                PaperRule::Farthest => Selection::LargestDepth,
                PaperRule::Nearest => Selection::LargestDisparity,
            };
            select_cluster(sel, &km.assignment, &depth, &pixels, k)
        }
        Mode::Tsutsui => select_cluster(Selection::ClusterZero, &km.assignment, &[], &pixels, k),
        Mode::Geometric => largest_mean(&km.assignment, &prior, &pixels, k),
    };
    let mut free: Vec<bool> = km.assignment.iter().map(|&c| c == free_cluster).collect();
    // Geometry (or a semantic prior) is trusted enough to veto and accept superpixels outright;
    // the location prior alone is not.
    if p.mode == Mode::Geometric && (ground.is_some() || semantic.is_some()) {
        for (f, &w) in free.iter_mut().zip(&prior) {
            if w < p.cues.veto_below {
                *f = false;
            } else if w > p.cues.accept_above {
                *f = true;
            }
        }
    }
    let mut raw_mask = sp.labels.select(&free);
    // Without a prior the plane fill starts from the free superpixels the clustering prior is
    // sure of; with one, below, from the fused score.
    if let (Mode::Geometric, None, true, Some(fit)) = (p.mode, &semantic, p.cues.plane_fill && p.cues.plane_fill_without_prior, &ground) {
        let seed: Vec<bool> = free.iter().zip(&prior).map(|(&f, &v)| f && v >= p.cues.plane_fill_seed).collect();
        let labels = sp.labels.as_slice();
        let px_score: Vec<f32> = labels.iter().map(|&l| prior.get(l as usize).copied().unwrap_or(0.0)).collect();
        plane_fill(&sp, fit, &raised, &seed, None, &px_score, &mut raw_mask, &p.cues);
    }
    let mut fused_score = None;
    // With a semantic prior the decision is made per pixel: the segmenter's boundaries are
    // sharper than superpixels; geometry enters through its per-superpixel likelihood.
    if let (Mode::Geometric, Some(sem)) = (p.mode, input.semantic_prior) {
        let floor_frac = sem.iter().filter(|&&v| v > 0.5).count() as f32 / sem.len().max(1) as f32;
        let a = if floor_frac < p.cues.semantic_min_fraction {
            notes.push(format!(
                "the semantic prior sees almost no floor ({:.1} %): geometry weighted up",
                100.0 * floor_frac
            ));
            p.cues.semantic_weight_when_empty
        } else {
            p.cues.semantic_weight
        }
        .clamp(0.0, 1.0);
        let geo = geo_prior.as_deref().unwrap_or(&location);
        let labels = sp.labels.as_slice();
        let sem_sp = semantic.as_deref().unwrap_or(&[]);
        let b = p.cues.semantic_superpixel_share.clamp(0.0, 1.0);
        let cap = p.cues.raised_score_cap;
        let score: Vec<f32> = (0..w * h)
            .map(|i| {
                let l = labels[i] as usize;
                let s = (1.0 - b) * sem[i] + b * sem_sp.get(l).copied().unwrap_or(sem[i]);
                let fused = a * s + (1.0 - a) * geo[l];
                let g = p.cues.cluster_vote.clamp(0.0, 1.0);
                let v = (1.0 - g) * fused + g * if free[l] { 1.0 } else { 0.0 };
                if raised.get(l).copied().unwrap_or(false) {
                    v.min(cap)
                } else {
                    v
                }
            })
            .collect();
        raw_mask = hysteresis(w, h, &score, p.cues.threshold, p.cues.hysteresis_low.min(p.cues.threshold));
        if let (true, Some(fit)) = (p.cues.plane_fill, &ground) {
            let seed: Vec<bool> = per_superpixel_mean(&members, &score).iter().map(|&v| v >= p.cues.plane_fill_seed).collect();
            plane_fill(&sp, fit, &raised, &seed, Some(sem_sp), &score, &mut raw_mask, &p.cues);
        }
        fused_score = Some(score);
    }
    let mask = match p.mode {
        Mode::Geometric => {
            let mut post = p.post.clone();
            if semantic.is_some() && !p.cues.anchor_bottom_with_semantic {
                post.keep = crate::postprocess::Anchor::All;
            }
            postprocess(&raw_mask, Some(&sp.labels), &post)?
        }
        _ => raw_mask.clone(),
    };
    Ok(PipelineOutput {
        mask,
        raw_mask,
        superpixels: sp,
        prior,
        assignment: km.assignment,
        free_cluster,
        free_superpixels: free,
        ground,
        notes,
        score: fused_score,
    })
}

/// Superpixels on one of `planes.raised`: depth, a centroid within the inlier band of the
/// raised plane, a normal that agrees with it.
fn on_raised(sp: &Superpixels, planes: &FloorPlanes, g: &GroundParams) -> Vec<bool> {
    let cos_n = g.max_normal_angle_deg.to_radians().cos();
    sp.stats
        .iter()
        .map(|s| {
            s.valid_depth_count > 0
                && planes.raised.iter().any(|q| {
                    q.height(s.centroid_m).abs() <= g.inlier_band * q.d
                        && crate::linalg::dot3(s.normal, q.normal) >= cos_n
                })
        })
        .collect()
}

/// Floors that look like walls (issue 22, [`CueParams::plane_fill`]): adds to `free` the
/// pixels the plane calls floor where the prior does not. A superpixel is on the plane when it has depth, its
/// height is within `plane_fill_band` camera heights of the floor plane, its normal agrees
/// (`plane_fill_min_cos`), it is not on a raised surface and (with a prior, `semantic`) its
/// mean prior is at least `plane_fill_min_prior`. On-plane superpixels reached from a `seed`
/// superpixel through on-plane neighbours are filled, except for their pixels above the lowest
/// obstacle pixel of their column (a pixel of an off-plane superpixel whose `score` is below
/// `plane_fill_obstacle`; 0 by default: no column rule). The pixels not already `free` form
/// regions (4-connected); a region is kept when at least `plane_fill_enclosed` of its outline
/// is free or the image's bottom and sides, and its mean colour is within
/// `plane_fill_max_colour_distance` of the free pixels on that outline.
#[allow(clippy::too_many_arguments)]
fn plane_fill(
    sp: &Superpixels,
    fit: &GroundFit,
    raised: &[bool],
    seed: &[bool],
    semantic: Option<&[f32]>,
    score: &[f32],
    free: &mut Mask,
    c: &CueParams,
) {
    let (w, h) = (sp.labels.width(), sp.labels.height());
    let n = sp.len();
    let on: Vec<bool> = ground_cues(sp, fit)
        .into_iter()
        .enumerate()
        .map(|(l, (hh, cos))| {
            hh.is_finite()
                && hh.abs() <= c.plane_fill_band
                && cos >= c.plane_fill_min_cos
                && !raised.get(l).copied().unwrap_or(false)
                && semantic.is_none_or(|s| s.get(l).is_some_and(|&v| v >= c.plane_fill_min_prior))
        })
        .collect();
    if !on.iter().any(|&o| o) {
        return;
    }
    let adj = sp.adjacency();
    let mut reached = vec![false; n];
    let mut stack: Vec<usize> = (0..n).filter(|&l| seed.get(l).copied().unwrap_or(false)).collect();
    for &l in &stack {
        reached[l] = true;
    }
    while let Some(l) = stack.pop() {
        for &m in &adj[l] {
            let m = m as usize;
            if !reached[m] && on[m] {
                reached[m] = true;
                stack.push(m);
            }
        }
    }
    let labels = sp.labels.as_slice();
    // The lowest obstacle pixel of each column (rows counted from the top; 0 = none, so row y
    // is below the boundary when y + 1 > lowest).
    let mut lowest = vec![0usize; w];
    if c.plane_fill_obstacle > 0.0 {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if !on[labels[i] as usize] && score[i] < c.plane_fill_obstacle {
                    lowest[x] = y + 1;
                }
            }
        }
    }
    let free_px = free.as_slice();
    let mut m = Mask::new(w, h);
    let out = m.as_mut_slice();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let l = labels[i] as usize;
            out[i] = !free_px[i] && reached[l] && on[l] && y + 1 > lowest[x];
        }
    }
    if c.plane_fill_enclosed > 0.0 && out.iter().any(|&o| o) {
        keep_floor_like_regions(sp, &mut m, free, c);
    }
    for (f, &o) in free.as_mut_slice().iter_mut().zip(m.as_slice()) {
        *f |= o;
    }
}

/// The plane fill's region test: keeps the candidate regions of `m` whose outline is mostly
/// `free` space or the image's bottom and sides and whose colour is the free rim's.
fn keep_floor_like_regions(sp: &Superpixels, m: &mut Mask, free: &Mask, c: &CueParams) {
    let (w, h) = (sp.labels.width(), sp.labels.height());
    let labels = sp.labels.as_slice();
    let free_px = free.as_slice();
    let comps = crate::postprocess::connected_components(m, crate::postprocess::Connectivity::Four);
    let out = m.as_mut_slice();
    // Keep the candidate regions whose outline is mostly free space or the image's bottom and
    // sides (a hole in the floor), not those that border obstacles (a wall's foot, a person).
    let cl = comps.labels();
    let (mut good, mut bad) = (vec![0u32; comps.len()], vec![0u32; comps.len()]);
    // Mean CIELAB colour of each region and of the free pixels on its outline (superpixel
    // means): a hole in the floor looks like the floor around it, a box on it does not.
    let lab: Vec<[f32; 3]> = sp
        .stats
        .iter()
        .map(|st| rgb_to_lab([st.mean_rgb[0] as u8, st.mean_rgb[1] as u8, st.mean_rgb[2] as u8]))
        .collect();
    let (mut inner, mut rim) = (vec![[0f64; 4]; comps.len()], vec![[0f64; 4]; comps.len()]);
    let add = |acc: &mut [f64; 4], c: [f32; 3]| {
        for k in 0..3 {
            acc[k] += c[k] as f64;
        }
        acc[3] += 1.0;
    };
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !out[i] {
                continue;
            }
            let c0 = cl[i] as usize;
            add(&mut inner[c0], lab[labels[i] as usize]);
            for (dx, dy) in [(-1isize, 0isize), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as isize + dx, y as isize + dy);
                let edge = nx < 0 || nx >= w as isize || ny >= h as isize;
                if ny < 0 {
                    bad[c0] += 1;
                } else if edge {
                    good[c0] += 1;
                } else {
                    let j = ny as usize * w + nx as usize;
                    if out[j] {
                        continue;
                    }
                    if free_px[j] {
                        good[c0] += 1;
                        add(&mut rim[c0], lab[labels[j] as usize]);
                    } else {
                        bad[c0] += 1;
                    }
                }
            }
        }
    }
    let keep: Vec<bool> = (0..comps.len())
        .map(|k| {
            let (g, b) = (good[k], bad[k]);
            let (a, r) = (&inner[k], &rim[k]);
            let de = (0..3).map(|q| (a[q] / a[3].max(1.0) - r[q] / r[3].max(1.0)).powi(2)).sum::<f64>().sqrt();
            g > 0 && g as f32 >= c.plane_fill_enclosed * (g + b) as f32 && de <= c.plane_fill_max_colour_distance as f64
        })
        .collect();
    for (o, &l) in out.iter_mut().zip(cl) {
        if *o {
            *o = keep.get(l as usize).copied().unwrap_or(false);
        }
    }
}

/// Ground likelihood per superpixel: a Gaussian in height above the plane (in camera
/// heights) times the agreement of its normal with the plane's.
fn ground_prior(sp: &Superpixels, fit: &GroundFit, c: &CueParams) -> Vec<f32> {
    ground_cues(sp, fit)
        .into_iter()
        .map(|(hh, cos)| {
            if !hh.is_finite() {
                return 0.0;
            }
            let g = (-0.5 * (hh / c.height_sigma.max(1e-3)).powi(2)).exp();
            let nfac = if c.normal_cos_floor <= 0.0 {
                1.0
            } else {
                ((cos - c.normal_cos_floor) / (1.0 - c.normal_cos_floor)).clamp(0.0, 1.0)
            };
            g * nfac
        })
        .collect()
}

/// Pixels above `high`, grown 8-connectedly into neighbours at or above `low` (hysteresis, as
/// in Canny's edge linking): a fuzzy floor probability next to confident floor is kept, an
/// isolated fuzzy patch is not.
fn hysteresis(w: usize, h: usize, score: &[f32], high: f32, low: f32) -> Mask {
    let mut m = Mask::new(w, h);
    let out = m.as_mut_slice();
    let mut stack: Vec<usize> = (0..w * h).filter(|&i| score[i] > high).collect();
    for &i in &stack {
        out[i] = true;
    }
    while let Some(i) = stack.pop() {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        for dy in -1..=1isize {
            for dx in -1..=1isize {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if !out[j] && score[j] >= low {
                    out[j] = true;
                    stack.push(j);
                }
            }
        }
    }
    m
}

/// Mean of a per-pixel map over each superpixel.
fn per_superpixel_mean(members: &Members, values: &[f32]) -> Vec<f32> {
    (0..members.len())
        .map(|s| {
            let px = members.of_label(s);
            let sum: f32 = px.iter().map(|&q| values[q as usize].clamp(0.0, 1.0)).sum();
            sum / px.len().max(1) as f32
        })
        .collect()
}

/// The cluster with the largest pixel-weighted mean of `v`.
fn largest_mean(assign: &[usize], v: &[f32], pixels: &[u32], k: usize) -> usize {
    let mut s = vec![0f64; k];
    let mut n = vec![0f64; k];
    for (i, &c) in assign.iter().enumerate() {
        if c < k {
            s[c] += v[i] as f64 * pixels[i] as f64;
            n[c] += pixels[i] as f64;
        }
    }
    (0..k).filter(|&c| n[c] > 0.0).max_by(|&a, &b| (s[a] / n[a]).total_cmp(&(s[b] / n[b]))).unwrap_or(0)
}

/// Builds the k-means descriptors of each mode.
fn descriptors(
    sp: &Superpixels,
    members: &Members,
    w: usize,
    h: usize,
    input: &PipelineInput<'_>,
    ground: &Option<GroundFit>,
    p: &PipelineParams,
) -> Result<Descriptors, PipelineError> {
    let n = sp.len();
    // Aligned network features, standardised to unit mean norm so they weigh like one cue.
    let mut parts: Vec<(Descriptors, f32)> = Vec::new();
    if !input.features.is_empty() {
        let mut ap = p.align;
        ap.append_centroid = false;
        let f = align(members, w, h, input.features, &ap)?;
        parts.push((f, 1.0));
    }
    // Mean CIELAB colour (L, a, b) / 100.
    let colour: Vec<f32> = sp
        .stats
        .iter()
        .flat_map(|s| {
            let lab = rgb_to_lab([s.mean_rgb[0] as u8, s.mean_rgb[1] as u8, s.mean_rgb[2] as u8]);
            [lab[0] / 100.0, lab[1] / 100.0, lab[2] / 100.0]
        })
        .collect();
    let colour_weight = if input.features.is_empty() || p.mode == Mode::Geometric { 1.0 } else { 0.0 };
    if colour_weight > 0.0 {
        parts.push((Descriptors { dim: 3, data: colour }, colour_weight));
    }
    match p.mode {
        Mode::Geometric => {
            if let Some(fit) = ground {
                let g: Vec<f32> = ground_cues(sp, fit)
                    .into_iter()
                    .flat_map(|(hh, cos)| [if hh.is_finite() { hh.clamp(-2.0, 4.0) } else { 4.0 }, cos])
                    .collect();
                parts.push((Descriptors { dim: 2, data: g }, p.cues.geometry_feature_weight));
            }
        }
        Mode::Paper => {
            if input.features.is_empty() {
                // No network features: depth and normal stand in for them.
                let dp = match p.paper_rule {
                    PaperRule::Farthest => depth_prior(sp),
                    PaperRule::Nearest => disparity_prior(sp),
                };
                let g: Vec<f32> =
                    sp.stats.iter().zip(&dp).flat_map(|(s, &d)| [d, s.normal[0], s.normal[1], s.normal[2]]).collect();
                parts.push((Descriptors { dim: 4, data: g }, 1.0));
            }
        }
        Mode::Tsutsui => {}
    }
    if p.align.append_centroid && p.mode != Mode::Geometric {
        let c: Vec<f32> = sp
            .stats
            .iter()
            .flat_map(|s| [(s.centroid_px[1] + 0.5) / h as f32, (s.centroid_px[0] + 0.5) / w as f32])
            .collect();
        parts.push((Descriptors { dim: 2, data: c }, p.align.centroid_weight));
    }
    // Concatenate, each part scaled to unit mean row norm times its weight.
    let dim: usize = parts.iter().map(|(d, _)| d.dim).sum();
    let mut data = vec![0f32; n * dim];
    let mut off = 0;
    for (d, wt) in &parts {
        let mean_norm = (0..n).map(|i| d.row(i).iter().map(|v| v * v).sum::<f32>().sqrt()).sum::<f32>() / n.max(1) as f32;
        let s = if mean_norm > 1e-12 { wt / mean_norm } else { 0.0 };
        for i in 0..n {
            for (j, v) in d.row(i).iter().enumerate() {
                data[i * dim + off + j] = v * s;
            }
        }
        off += d.dim;
    }
    Ok(Descriptors { dim, data })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::confusion;
    use crate::scene::{render, SceneKind, SceneParams};

    #[test]
    fn mode_names_round_trip_and_default_is_an_alias() {
        for m in [Mode::Geometric, Mode::Paper, Mode::Tsutsui] {
            assert_eq!(m.to_string().parse::<Mode>(), Ok(m));
        }
        assert_eq!("default".parse::<Mode>(), Ok(Mode::Geometric));
        let e = "Paper".parse::<Mode>().unwrap_err();
        assert_eq!(e.to_string(), "unknown mode 'Paper': expected geometric (alias default), paper or tsutsui");
        // A params file may name the mode either way; it always serialises as `geometric`.
        let p: PipelineParams = serde_json_like_mode("default");
        assert_eq!(p.mode, Mode::Geometric);
    }

    /// `PipelineParams` deserialised from `{"mode": NAME}` (core has no JSON dependency: the
    /// serde value deserializer stands in).
    fn serde_json_like_mode(name: &str) -> PipelineParams {
        use serde::de::value::{Error, MapDeserializer};
        PipelineParams::deserialize(MapDeserializer::<_, Error>::new([("mode", name)].into_iter())).unwrap()
    }

    fn iou_on(seed: u64, kind: SceneKind, p: &PipelineParams, with_depth: bool) -> f64 {
        let s = render(&SceneParams { width: 320, height: 240, seed, kind, ..Default::default() });
        let input = PipelineInput {
            rgb: &s.rgb,
            depth: with_depth.then_some(&s.depth),
            intrinsics: s.intrinsics,
            features: &[],
            semantic_prior: None,
        };
        let out = run(&input, p).unwrap();
        confusion(&out.mask, &s.free, None).unwrap().iou()
    }

    #[test]
    fn default_mode_finds_the_floor_of_generated_scenes() {
        let p = PipelineParams::default();
        let mut ious = Vec::new();
        for seed in 0..8 {
            for kind in [SceneKind::Corridor, SceneKind::Room] {
                ious.push(iou_on(seed, kind, &p, true));
            }
        }
        let mean = ious.iter().sum::<f64>() / ious.len() as f64;
        assert!(mean >= 0.9, "mean IoU {mean:.3}: {ious:?}");
    }

    /// Without a semantic prior, features switch on the per-photo appearance model; on
    /// generated scenes (exact geometry) it must keep the floor.
    #[test]
    fn appearance_model_runs_without_a_semantic_prior() {
        let mut ious = Vec::new();
        for seed in [3u64, 4] {
            let s = render(&SceneParams { width: 320, height: 240, seed, ..Default::default() });
            // A stride-8 "feature" grid: mean RGB of each 8×8 block.
            let (gw, gh) = (40, 30);
            let mut chw = vec![0f32; 3 * gw * gh];
            for y in 0..240 {
                for x in 0..320 {
                    for c in 0..3 {
                        chw[c * gw * gh + (y / 8) * gw + x / 8] += s.rgb.get(x, y)[c] as f32 / (64.0 * 255.0);
                    }
                }
            }
            let grid = FeatureGrid::from_chw(3, gh, gw, &chw).unwrap();
            let grids = [&grid];
            let input = PipelineInput { rgb: &s.rgb, depth: Some(&s.depth), intrinsics: s.intrinsics, features: &grids, semantic_prior: None };
            let on = run(&input, &PipelineParams::default()).unwrap();
            let off_params = PipelineParams { appearance: AppearanceParams { weight: 0.0, ..Default::default() }, ..Default::default() };
            let off = run(&input, &off_params).unwrap();
            assert_ne!(on.prior, off.prior, "the appearance model changed nothing");
            ious.push(confusion(&on.mask, &s.free, None).unwrap().iou());
        }
        assert!(ious.iter().all(|&v| v > 0.85), "{ious:?}");
    }

    #[test]
    fn every_mode_runs_with_and_without_depth() {
        for p in [PipelineParams::default(), PipelineParams::paper(), PipelineParams::tsutsui()] {
            for d in [true, false] {
                let v = iou_on(3, SceneKind::Corridor, &p, d);
                assert!((0.0..=1.0).contains(&v));
            }
        }
    }

    #[test]
    fn relative_depth_scale_does_not_change_the_mask() {
        let s = render(&SceneParams { width: 240, height: 180, seed: 5, ..Default::default() });
        let rel = DepthMap::from_raw(240, 180, s.depth.as_slice().to_vec(), crate::image::DepthScale::Relative).unwrap();
        let run_with = |d: &DepthMap| {
            let input = PipelineInput { rgb: &s.rgb, depth: Some(d), intrinsics: s.intrinsics, features: &[], semantic_prior: None };
            run(&input, &PipelineParams::default()).unwrap().mask
        };
        let base = run_with(&rel);
        for c in [0.125f32, 4.0, 64.0] {
            let scaled = DepthMap::from_raw(240, 180, rel.as_slice().iter().map(|v| v * c).collect(), crate::image::DepthScale::Relative).unwrap();
            assert_eq!(run_with(&scaled), base, "scale {c}");
        }
        // A non-power-of-two scale can flip rounding somewhere; the mask stays almost the same.
        let scaled = DepthMap::from_raw(240, 180, rel.as_slice().iter().map(|v| v * 3.7).collect(), crate::image::DepthScale::Relative).unwrap();
        let agree = run_with(&scaled).as_slice().iter().zip(base.as_slice()).filter(|(a, b)| a == b).count();
        assert!(agree as f64 / (240.0 * 180.0) > 0.99);
    }

    #[test]
    fn mismatched_inputs_are_errors() {
        let s = render(&SceneParams { width: 40, height: 30, seed: 1, ..Default::default() });
        let d = DepthMap::filled(41, 30, 1.0, crate::image::DepthScale::Metric);
        let bad = PipelineInput { rgb: &s.rgb, depth: Some(&d), intrinsics: s.intrinsics, features: &[], semantic_prior: None };
        assert!(run(&bad, &PipelineParams::default()).is_err());
        let prior = vec![0.5; 10];
        let bad = PipelineInput { rgb: &s.rgb, depth: None, intrinsics: s.intrinsics, features: &[], semantic_prior: Some(&prior) };
        assert!(matches!(run(&bad, &PipelineParams::default()), Err(PipelineError::PriorSize { .. })));
    }
}
