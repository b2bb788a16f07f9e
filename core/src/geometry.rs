//! Ground-plane geometry from superpixels: a RANSAC plane fit on the 3-D centroids of the
//! superpixels in the lower image, and each superpixel's height above it. This is what depth
//! gives beyond "far": the floor is the large plane below the camera that the robot stands on.

use crate::linalg::{cross3, dot3, normalize3, smallest_eigenvector};
use crate::rng::Rng;
use crate::superpixels::Superpixels;
use serde::{Deserialize, Serialize};

/// A plane `n·p + d = 0` in camera coordinates; `n` is a unit normal pointing to the camera's
/// side (so `d > 0` is the camera's height above the plane).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    /// Unit normal, camera frame (x right, y down, z forward).
    pub normal: [f32; 3],
    /// Offset; equals the camera's distance to the plane.
    pub d: f32,
}

impl Plane {
    /// Signed distance of `p` from the plane, positive on the camera's side.
    pub fn height(&self, p: [f32; 3]) -> f32 {
        dot3(self.normal, p) + self.d
    }
}

/// Ground-plane fit parameters. Defaults come from probes on indoor photos with monocular depth
/// (a 0.1 × camera-height band was what worked on PyDNet++ depth) and from robot geometry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GroundParams {
    /// Candidate superpixels have their centroid below this fraction of the image height.
    pub candidate_top: f32,
    /// RANSAC hypotheses.
    pub iterations: usize,
    /// Inlier band, as a fraction of the hypothesis' camera height (scale-free).
    pub inlier_band: f32,
    /// Inliers must have a normal within this angle of the plane's (degrees).
    pub max_normal_angle_deg: f32,
    /// The plane's normal must be within this angle of the camera's up axis (−y), degrees:
    /// the camera of a robot or a hand-held photo is roughly level.
    pub max_tilt_deg: f32,
    /// Seed of the hypothesis sampling.
    pub seed: u64,
    /// Which horizontal plane is the floor ([`fit_floor_planes`]).
    pub floor_rule: FloorRule,
    /// A horizontal level counts as a plane (a raised surface, or a floor candidate) when its
    /// inliers cover at least this fraction of the RANSAC plane's inlier pixels
    /// ([`fit_floor_planes`]).
    pub level_min_support: f32,
    /// [`FloorRule::Lowest`]: the floor's level needs at least this fraction of the best
    /// level's support.
    pub floor_min_support: f32,
    /// With a semantic prior, the floor level's inliers must average at least this floor
    /// likelihood ([`FloorRule::Lowest`]).
    pub level_min_floor_likelihood: f32,
    /// A level at least this many camera heights above the floor is a raised surface
    /// (table, bench, sill, bed) in [`FloorPlanes::raised`].
    pub raised_min_height: f32,
    /// Known camera height above the floor, metres (a robot's mount, `label --camera-height`).
    /// With metric depth the floor is the level whose camera height is within
    /// `camera_height_tolerance` of it; with relative depth it is not used.
    pub camera_height_m: Option<f32>,
    /// Relative tolerance on `camera_height_m` (0.25: ±25 %).
    pub camera_height_tolerance: f32,
}

/// How [`fit_floor_planes`] chooses the floor among the horizontal levels it finds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FloorRule {
    /// The RANSAC plane with the most support (the lower image's or the semantic prior's
    /// dominant horizontal surface).
    Largest,
    /// The lowest level below the camera with enough support (and, with a semantic prior,
    /// floor-like enough): a table or sill that fills the lower image is not taken for it.
    /// The default (hospital `train` 0.8267 → 0.8276 with the prior, docs/results.md).
    #[default]
    Lowest,
}

impl Default for GroundParams {
    fn default() -> Self {
        Self {
            candidate_top: 0.5,
            iterations: 300,
            inlier_band: 0.1,
            max_normal_angle_deg: 30.0,
            max_tilt_deg: 50.0,
            seed: 0,
            floor_rule: FloorRule::Lowest,
            level_min_support: 0.03,
            floor_min_support: 0.25,
            level_min_floor_likelihood: 0.3,
            raised_min_height: 0.15,
            camera_height_m: None,
            camera_height_tolerance: 0.25,
        }
    }
}

/// A fitted ground plane and its support.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroundFit {
    /// The plane.
    pub plane: Plane,
    /// Camera height above the plane (metres, or normalised relative units).
    pub camera_height_m: f32,
    /// Fraction of the candidate pixels that are inliers.
    pub support: f32,
}

/// Fits the ground plane by RANSAC over superpixel centroids (each weighted by its pixel
/// count), then refines it by weighted least squares on the inliers. `None` when fewer than
/// three candidates have depth or no hypothesis passes the tilt constraint.
pub fn fit_ground_plane(sp: &Superpixels, image_height: usize, p: &GroundParams) -> Option<GroundFit> {
    fit_ground_plane_guided(sp, image_height, p, None)
}

/// Like [`fit_ground_plane`], but when `floor_likelihood` (per superpixel, e.g. a semantic
/// prior) marks at least three superpixels with ≥ 0.5, those are the candidates instead of the
/// lower image: the plane is then fitted on what looks like floor, and geometry can extend or
/// veto it elsewhere.
pub fn fit_ground_plane_guided(
    sp: &Superpixels,
    image_height: usize,
    p: &GroundParams,
    floor_likelihood: Option<&[f32]>,
) -> Option<GroundFit> {
    let top = p.candidate_top * image_height as f32;
    let has_depth = |i: usize| {
        let s = &sp.stats[i];
        s.valid_depth_count as f32 >= 0.5 * s.pixel_count as f32 && s.valid_depth_count >= 3
    };
    let mut cand: Vec<usize> = Vec::new();
    if let Some(fl) = floor_likelihood {
        cand = (0..sp.len()).filter(|&i| has_depth(i) && fl.get(i).is_some_and(|&v| v >= 0.5)).collect();
    }
    if cand.len() < 3 {
        cand = (0..sp.len()).filter(|&i| has_depth(i) && sp.stats[i].centroid_px[1] >= top).collect();
    }
    if cand.len() < 3 {
        return None;
    }
    let total: f32 = cand.iter().map(|&i| sp.stats[i].pixel_count as f32).sum();
    let cos_n = p.max_normal_angle_deg.to_radians().cos();
    let cos_tilt = p.max_tilt_deg.to_radians().cos();
    let up = [0.0f32, -1.0, 0.0];
    let score = |pl: &Plane| -> f32 {
        let band = p.inlier_band * pl.d;
        cand.iter()
            .filter(|&&i| {
                let s = &sp.stats[i];
                pl.height(s.centroid_m).abs() <= band && dot3(s.normal, pl.normal) >= cos_n
            })
            .map(|&i| sp.stats[i].pixel_count as f32)
            .sum()
    };
    let mut rng = Rng::new(p.seed ^ 0x6A0_07D);
    let mut best: Option<(Plane, f32)> = None;
    for _ in 0..p.iterations.max(1) {
        let a = cand[rng.below(cand.len())];
        let b = cand[rng.below(cand.len())];
        let c = cand[rng.below(cand.len())];
        if a == b || b == c || a == c {
            continue;
        }
        let (pa, pb, pc) = (sp.stats[a].centroid_m, sp.stats[b].centroid_m, sp.stats[c].centroid_m);
        let n = cross3(
            [pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]],
            [pc[0] - pa[0], pc[1] - pa[1], pc[2] - pa[2]],
        );
        let Some(pl) = oriented_plane(n, pa) else { continue };
        if dot3(pl.normal, up) < cos_tilt {
            continue;
        }
        let sc = score(&pl);
        if best.is_none_or(|(_, bs)| sc > bs) {
            best = Some((pl, sc));
        }
    }
    let (plane, _) = best?;
    let plane = refine(sp, &cand, plane, p);
    let sc = score(&plane);
    Some(GroundFit { plane, camera_height_m: plane.d, support: sc / total.max(1.0) })
}

/// Refines `plane` twice by weighted least squares on its inliers among `cand` (kept when the
/// refined plane would tilt past `max_tilt_deg` or has fewer than three inliers).
fn refine(sp: &Superpixels, cand: &[usize], mut plane: Plane, p: &GroundParams) -> Plane {
    let cos_n = p.max_normal_angle_deg.to_radians().cos();
    let cos_tilt = p.max_tilt_deg.to_radians().cos();
    let up = [0.0f32, -1.0, 0.0];
    for _ in 0..2 {
        let band = p.inlier_band * plane.d;
        let inl: Vec<usize> = cand
            .iter()
            .copied()
            .filter(|&i| plane.height(sp.stats[i].centroid_m).abs() <= band && dot3(sp.stats[i].normal, plane.normal) >= cos_n)
            .collect();
        if inl.len() < 3 {
            break;
        }
        let wsum: f64 = inl.iter().map(|&i| sp.stats[i].pixel_count as f64).sum();
        let mut m = [0f64; 3];
        for &i in &inl {
            let (c, wt) = (sp.stats[i].centroid_m, sp.stats[i].pixel_count as f64);
            for k in 0..3 {
                m[k] += wt * c[k] as f64 / wsum;
            }
        }
        let mut cov = [0f64; 6];
        for &i in &inl {
            let (c, wt) = (sp.stats[i].centroid_m, sp.stats[i].pixel_count as f64 / wsum);
            let d = [c[0] as f64 - m[0], c[1] as f64 - m[1], c[2] as f64 - m[2]];
            cov[0] += wt * d[0] * d[0];
            cov[1] += wt * d[0] * d[1];
            cov[2] += wt * d[0] * d[2];
            cov[3] += wt * d[1] * d[1];
            cov[4] += wt * d[1] * d[2];
            cov[5] += wt * d[2] * d[2];
        }
        let e = smallest_eigenvector(cov);
        let refined = oriented_plane([e[0] as f32, e[1] as f32, e[2] as f32], [m[0] as f32, m[1] as f32, m[2] as f32]);
        match refined {
            Some(r) if dot3(r.normal, up) >= cos_tilt => plane = r,
            _ => break,
        }
    }
    plane
}

/// The floor and the raised horizontal surfaces above it ([`fit_floor_planes`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FloorPlanes {
    /// The floor.
    pub floor: GroundFit,
    /// Horizontal levels at least [`GroundParams::raised_min_height`] above the floor with
    /// enough support: tables, benches, sills, beds. Parallel to the RANSAC plane.
    pub raised: Vec<Plane>,
}

/// One horizontal level of [`fit_floor_planes`]: camera height above it relative to the
/// RANSAC plane's, inlier pixels, mean floor likelihood of the inliers.
#[derive(Debug, Clone, Copy)]
struct Level {
    r: f32,
    support: f32,
    floor_likelihood: f32,
}

/// The floor as the lowest supporting plane. Fits the RANSAC plane of
/// [`fit_ground_plane_guided`], then votes for horizontal levels parallel to it (a
/// Hough-style vote on each superpixel's offset along the plane's normal, over the plane's
/// candidates and the lower image, superpixels whose normal agrees; levels taken greedily, each
/// with its inliers removed, while they keep [`GroundParams::level_min_support`]), and takes
/// the floor by [`GroundParams::floor_rule`] — or, with `metric` depth and a known
/// [`GroundParams::camera_height_m`], the best-supported level at that height. The floor is
/// refitted on its inliers; the levels above it are [`FloorPlanes::raised`].
pub fn fit_floor_planes(
    sp: &Superpixels,
    image_height: usize,
    p: &GroundParams,
    floor_likelihood: Option<&[f32]>,
    metric: bool,
) -> Option<FloorPlanes> {
    let base = fit_ground_plane_guided(sp, image_height, p, floor_likelihood)?;
    let n = base.plane.normal;
    let d0 = base.plane.d;
    let top = p.candidate_top * image_height as f32;
    let cos_n = p.max_normal_angle_deg.to_radians().cos();
    let has_depth = |i: usize| {
        let s = &sp.stats[i];
        s.valid_depth_count as f32 >= 0.5 * s.pixel_count as f32 && s.valid_depth_count >= 3
    };
    let fl = |i: usize| floor_likelihood.and_then(|f| f.get(i).copied()).unwrap_or(0.0);
    // (relative level, weight, superpixel)
    let mut items: Vec<(f32, f32, usize)> = (0..sp.len())
        .filter(|&i| has_depth(i) && dot3(sp.stats[i].normal, n) >= cos_n)
        .filter(|&i| sp.stats[i].centroid_px[1] >= top || (floor_likelihood.is_some() && fl(i) >= 0.5))
        .filter_map(|i| {
            let r = -dot3(n, sp.stats[i].centroid_m) / d0;
            (r > 0.0 && r.is_finite()).then_some((r, sp.stats[i].pixel_count as f32, i))
        })
        .collect();
    let band = p.inlier_band;
    let base_support: f32 = items.iter().filter(|t| (t.0 - 1.0).abs() <= band).map(|t| t.1).sum();
    let min_support = p.level_min_support * base_support;
    let mut levels: Vec<Level> = Vec::new();
    while !items.is_empty() && levels.len() < 6 {
        let support_at = |r: f32| items.iter().filter(|t| (t.0 - r).abs() <= band * r).map(|t| t.1).sum::<f32>();
        let Some((r, sup)) = items.iter().map(|t| (t.0, support_at(t.0))).max_by(|a, b| a.1.total_cmp(&b.1)) else {
            break;
        };
        if sup < min_support || sup <= 0.0 {
            break;
        }
        let inl: Vec<&(f32, f32, usize)> = items.iter().filter(|t| (t.0 - r).abs() <= band * r).collect();
        let r = inl.iter().map(|t| t.0 * t.1).sum::<f32>() / sup;
        let floor_lh = inl.iter().map(|t| fl(t.2) * t.1).sum::<f32>() / sup;
        levels.push(Level { r, support: sup, floor_likelihood: floor_lh });
        items.retain(|t| (t.0 - r).abs() > band * r);
    }
    let base_level = Level { r: 1.0, support: base_support, floor_likelihood: 1.0 };
    let known = p.camera_height_m.filter(|h| metric && h.is_finite() && *h > 0.0);
    let chosen = if let Some(h) = known {
        levels
            .iter()
            .filter(|l| (l.r * d0 - h).abs() <= p.camera_height_tolerance * h)
            .max_by(|a, b| a.support.total_cmp(&b.support))
            .copied()
    } else {
        None
    };
    let chosen = chosen.unwrap_or_else(|| match p.floor_rule {
        FloorRule::Largest => base_level,
        FloorRule::Lowest => levels
            .iter()
            .filter(|l| l.support >= p.floor_min_support * levels[0].support)
            .filter(|l| floor_likelihood.is_none() || l.floor_likelihood >= p.level_min_floor_likelihood)
            .max_by(|a, b| a.r.total_cmp(&b.r))
            .copied()
            .filter(|l| l.r > 1.0 + band)
            .unwrap_or(base_level),
    });
    let floor = if (chosen.r - 1.0).abs() <= band {
        base.clone()
    } else {
        let start = Plane { normal: n, d: chosen.r * d0 };
        let cand: Vec<usize> = (0..sp.len())
            .filter(|&i| has_depth(i) && (start.height(sp.stats[i].centroid_m)).abs() <= band * start.d)
            .collect();
        let plane = refine(sp, &cand, start, p);
        let support = base.support * chosen.support / base_support.max(1.0);
        GroundFit { plane, camera_height_m: plane.d, support }
    };
    let raised = levels
        .iter()
        .filter(|l| l.r * d0 <= floor.plane.d * (1.0 - p.raised_min_height))
        .map(|l| Plane { normal: n, d: l.r * d0 })
        .collect();
    Some(FloorPlanes { floor, raised })
}

/// The plane with normal `n` through `p`, oriented so the camera (origin) is on its positive
/// side; `None` for a degenerate normal or a plane through the camera.
fn oriented_plane(n: [f32; 3], p: [f32; 3]) -> Option<Plane> {
    let n = normalize3(n, [0.0; 3]);
    if n == [0.0; 3] {
        return None;
    }
    let mut pl = Plane { normal: n, d: -dot3(n, p) };
    if pl.d < 0.0 {
        pl = Plane { normal: [-n[0], -n[1], -n[2]], d: -pl.d };
    }
    (pl.d > 1e-6).then_some(pl)
}

/// Per-superpixel ground cues relative to a plane: height above it in camera heights, and the
/// cosine between the superpixel's normal and the plane's.
pub fn ground_cues(sp: &Superpixels, fit: &GroundFit) -> Vec<(f32, f32)> {
    sp.stats
        .iter()
        .map(|s| {
            if s.valid_depth_count == 0 {
                (f32::NAN, 0.0)
            } else {
                (fit.plane.height(s.centroid_m) / fit.camera_height_m, dot3(s.normal, fit.plane.normal))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dasp::{dasp, DaspParams};
    use crate::scene::{render, SceneParams};

    #[test]
    fn recovers_the_floor_of_generated_scenes() {
        for seed in 0..6 {
            let s = render(&SceneParams { width: 320, height: 240, seed, ..Default::default() });
            let sp = dasp(&s.rgb, &s.depth, &s.intrinsics, &DaspParams { target_count: Some(400), ..Default::default() })
                .unwrap();
            let fit = fit_ground_plane(&sp, 240, &GroundParams::default()).expect("a plane");
            let (n_true, _) = s.floor_plane_camera();
            assert!(dot3(fit.plane.normal, n_true) > 0.99, "seed {seed}: {:?} vs {:?}", fit.plane.normal, n_true);
            assert!((fit.camera_height_m - s.camera_height_m).abs() < 0.05 * s.camera_height_m, "seed {seed}: h {}", fit.camera_height_m);
        }
    }

    /// A prior that calls only the raised tops floor makes RANSAC fit a table; the lowest
    /// supporting level is still the floor, and the tops are raised levels above it.
    #[test]
    fn the_floor_is_the_lowest_level_not_the_table_the_prior_likes() {
        let mut checked = 0;
        for seed in 0..20 {
            let s = render(&SceneParams { width: 320, height: 240, seed, camera_height_m: 1.2, raised_surfaces: true, ..Default::default() });
            let sp = dasp(&s.rgb, &s.depth, &s.intrinsics, &DaspParams { target_count: Some(400), ..Default::default() }).unwrap();
            let tops = s.raised_tops(0.2);
            let members = sp.members();
            let share = |m: &crate::image::Mask, l: usize| {
                let px = members.of_label(l);
                px.iter().filter(|&&q| m.as_slice()[q as usize]).count() as f32 / px.len().max(1) as f32
            };
            let fl: Vec<f32> = (0..sp.len())
                .map(|l| if share(&tops, l) > 0.8 { 1.0 } else if share(&s.free, l) > 0.5 { 0.45 } else { 0.0 })
                .collect();
            if fl.iter().filter(|&&v| v == 1.0).count() < 5 {
                continue; // too little of a table top in view for RANSAC to pick it
            }
            let h = s.camera_height_m;
            let largest = GroundParams { floor_rule: FloorRule::Largest, ..Default::default() };
            let wrong = fit_floor_planes(&sp, 240, &largest, Some(&fl), false).expect("a plane");
            if wrong.floor.camera_height_m > 0.8 * h {
                continue; // RANSAC on the candidates found the floor anyway
            }
            checked += 1;
            let fit = fit_floor_planes(&sp, 240, &GroundParams::default(), Some(&fl), false).expect("a plane");
            assert!((fit.floor.camera_height_m - h).abs() < 0.05 * h, "seed {seed}: floor at {} m, camera {h} m", fit.floor.camera_height_m);
            assert!(!fit.raised.is_empty(), "seed {seed}: no raised level");
            assert!(fit.raised.iter().all(|q| q.d <= 0.85 * fit.floor.plane.d));
            // A known camera height with metric depth picks the same level whatever the rule.
            let known = GroundParams { camera_height_m: Some(h), ..largest };
            let k = fit_floor_planes(&sp, 240, &known, Some(&fl), true).expect("a plane");
            assert!((k.floor.camera_height_m - h).abs() < 0.05 * h, "seed {seed}: known height gave {}", k.floor.camera_height_m);
            // Relative depth: the known height is not used.
            let rel = fit_floor_planes(&sp, 240, &known, Some(&fl), false).expect("a plane");
            assert_eq!(rel.floor, wrong.floor);
        }
        assert!(checked >= 3, "only {checked} scenes where RANSAC took a raised top for the floor");
    }

    #[test]
    fn too_few_candidates_give_none() {
        let s = render(&SceneParams { width: 4, height: 4, seed: 1, ..Default::default() });
        let sp = dasp(&s.rgb, &s.depth, &s.intrinsics, &DaspParams { target_count: Some(1), ..Default::default() }).unwrap();
        assert!(fit_ground_plane(&sp, 4, &GroundParams::default()).is_none());
    }
}
