//! An organized point cloud of a labelled frame: one 3-D point (camera optical frame, metres) per
//! output pixel, pixel-aligned with the mask, what Nav2's semantic segmentation layer joins with
//! the mask to put each pixel's class on a costmap tile.
//!
//! A point comes from depth (sensor depth in metres, or relative depth times the metres per unit
//! that the ground plane gives) where the pixel has a valid reading, or — without depth — from
//! the pixel's ray meeting the floor plane (the same assumption the ground grid makes without
//! depth). With monocular depth and a known floor the free pixels take the floor's point and
//! the others the scaled depth's ([`PointSource::FloorWhere`]). No reading, a ray at or above the horizon, or a point beyond `max_range_m`: NaN.
//! Decimation samples the centre pixel of each `factor × factor` block, so the mask, the
//! confidence and the cloud of one frame pick the same pixels.

use crate::dasp::RELATIVE_REFERENCE_M;
use crate::geometry::Plane;
use crate::image::{DepthMap, Intrinsics};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Cloud settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CloudParams {
    /// Keep one pixel in `decimation × decimation` (default 1: the input's resolution, so the
    /// mask stays byte-equal to `freespace label`'s).
    pub decimation: usize,
    /// Points farther than this from the camera are NaN, metres (default 5: the semantic
    /// segmentation layer's `max_obstacle_distance` example, and about where monocular depth
    /// stops being useful indoors).
    pub max_range_m: f32,
}

impl Default for CloudParams {
    fn default() -> Self {
        Self { decimation: 1, max_range_m: 5.0 }
    }
}

/// A decimation that cannot be applied.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum CloudError {
    /// Zero.
    #[error("the decimation must be at least 1")]
    Zero,
    /// The factor does not divide the input size (the output would drop a partial block).
    #[error("a decimation of {factor} does not divide the {width}x{height} input (use a factor that divides both sides, e.g. 1, 2, 4, 5, 8 or 10 for 640x480)")]
    NotDividing {
        /// The factor.
        factor: usize,
        /// Input width.
        width: usize,
        /// Input height.
        height: usize,
    },
    /// Larger than a side.
    #[error("a decimation of {factor} leaves nothing of the {width}x{height} input")]
    TooLarge {
        /// The factor.
        factor: usize,
        /// Input width.
        width: usize,
        /// Input height.
        height: usize,
    },
}

/// Which input pixels an output of `factor` times fewer pixels per side takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Decimation {
    /// Pixels per block side.
    pub factor: usize,
    /// Input size.
    pub input: (usize, usize),
    /// Output size, `input / factor` (rounded down).
    pub output: (usize, usize),
}

impl Decimation {
    /// A factor that divides both sides of `width × height`.
    pub fn exact(width: usize, height: usize, factor: usize) -> Result<Self, CloudError> {
        let d = Self::cropping(width, height, factor)?;
        if width % factor != 0 || height % factor != 0 {
            return Err(CloudError::NotDividing { factor, width, height });
        }
        Ok(d)
    }

    /// Any factor up to the smaller side: a partial block at the right or bottom is left out.
    pub fn cropping(width: usize, height: usize, factor: usize) -> Result<Self, CloudError> {
        if factor == 0 {
            return Err(CloudError::Zero);
        }
        if factor > width || factor > height {
            return Err(CloudError::TooLarge { factor, width, height });
        }
        Ok(Self { factor, input: (width, height), output: (width / factor, height / factor) })
    }

    /// The input pixel output pixel `(i, j)` takes: its block's centre.
    #[inline]
    pub fn source(&self, i: usize, j: usize) -> (usize, usize) {
        let c = self.factor / 2;
        (i * self.factor + c, j * self.factor + c)
    }

    /// `values` (row-major, input size) sampled at the output pixels.
    pub fn sample<T: Copy>(&self, values: &[T]) -> Vec<T> {
        let (w, _) = self.input;
        let (ow, oh) = self.output;
        let mut out = Vec::with_capacity(ow * oh);
        for j in 0..oh {
            for i in 0..ow {
                let (u, v) = self.source(i, j);
                out.push(values[v * w + u]);
            }
        }
        out
    }
}

/// Where a frame's points come from.
#[derive(Debug, Clone, Copy)]
pub enum PointSource<'a> {
    /// A depth map (any resolution, sampled nearest) in units of `metres_per_unit` metres:
    /// 1 for sensor or metric depth; for relative depth the ground frame's
    /// [`crate::grid::GroundFrame::metres_per_depth_unit`] (relative depth is normalised here as
    /// the pipeline and the grid do, so its units are the fitted plane's).
    Depth {
        /// The depth.
        depth: &'a DepthMap,
        /// Metres per depth unit.
        metres_per_unit: f32,
    },
    /// No depth: each pixel's ray meets this floor (camera frame, metres; `n · p + d` is the
    /// height above it).
    Floor(&'a Plane),
    /// Monocular depth with a known floor: the pixels of `on_floor` (input size, row-major; the
    /// free-space mask) where their rays meet `floor`, the others from `depth` as
    /// [`PointSource::Depth`]. A free pixel is on the floor by definition, and the ray meets the
    /// plane more exactly than monocular depth's shape places it.
    FloorWhere {
        /// The depth for the other pixels.
        depth: &'a DepthMap,
        /// Metres per depth unit.
        metres_per_unit: f32,
        /// The floor (camera frame, metres).
        floor: &'a Plane,
        /// Which input pixels lie on the floor.
        on_floor: &'a [bool],
    },
}

/// The organized cloud of one frame: `output.0 × output.1` points, row-major, `[x, y, z]` in the
/// camera optical frame (metres), `[NaN; 3]` where there is no point. `intrinsics` are the
/// input image's.
pub fn organized_points(d: &Decimation, intrinsics: &Intrinsics, source: PointSource<'_>, max_range_m: f32) -> Vec<[f32; 3]> {
    let mut out = Vec::with_capacity(d.output.0 * d.output.1);
    each_point(d, intrinsics, source, max_range_m, |p| out.push(p));
    out
}

/// [`organized_points`] packed as `PointCloud2` data: x, y, z little-endian `f32` at byte offsets
/// 0, 4, 8 of each 12-byte point, row-major. Written straight into the message's buffer, so a
/// 640×480 frame costs one 3.7 MB allocation instead of two and a copy.
pub fn organized_points_packed(d: &Decimation, intrinsics: &Intrinsics, source: PointSource<'_>, max_range_m: f32) -> PackedPoints {
    let mut data = Vec::with_capacity(d.output.0 * d.output.1 * PackedPoints::POINT_STEP);
    let mut dense = true;
    each_point(d, intrinsics, source, max_range_m, |p| {
        // A point is all NaN or all finite, so x alone decides.
        dense &= p[0].is_finite();
        let mut b = [0u8; 12];
        b[0..4].copy_from_slice(&p[0].to_le_bytes());
        b[4..8].copy_from_slice(&p[1].to_le_bytes());
        b[8..12].copy_from_slice(&p[2].to_le_bytes());
        data.extend_from_slice(&b);
    });
    PackedPoints { data, dense }
}

/// An organized cloud in `PointCloud2`'s x, y, z float32 layout.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedPoints {
    /// [`PackedPoints::POINT_STEP`] bytes a point, row-major.
    pub data: Vec<u8>,
    /// Every point is finite (`PointCloud2::is_dense`).
    pub dense: bool,
}

impl PackedPoints {
    /// Bytes per point: three little-endian `f32`.
    pub const POINT_STEP: usize = 12;

    /// All-NaN points (no ground to put them on), `n` of them.
    pub fn nan(n: usize) -> Self {
        let nan = f32::NAN.to_le_bytes();
        Self { data: nan.iter().copied().cycle().take(n * Self::POINT_STEP).collect(), dense: n == 0 }
    }

    /// Point `i` as `[x, y, z]`, `None` past the end.
    pub fn get(&self, i: usize) -> Option<[f32; 3]> {
        let b = self.data.get(i * Self::POINT_STEP..(i + 1) * Self::POINT_STEP)?;
        let f = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        Some([f(0), f(4), f(8)])
    }
}

/// The points of [`organized_points`], in order, to `emit`.
fn each_point(d: &Decimation, intrinsics: &Intrinsics, source: PointSource<'_>, max_range_m: f32, mut emit: impl FnMut([f32; 3])) {
    let (w, h) = d.input;
    let (ow, oh) = d.output;
    let nan = [f32::NAN; 3];
    let max2 = if max_range_m.is_finite() && max_range_m > 0.0 { max_range_m * max_range_m } else { f32::INFINITY };
    let within = |p: [f32; 3]| {
        let r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
        if r2.is_finite() && r2 <= max2 { p } else { nan }
    };
    let (depth, metres_per_unit, floor, on_floor) = match source {
        PointSource::Depth { depth, metres_per_unit } => (Some(depth), metres_per_unit, None, None),
        PointSource::Floor(plane) => (None, 1.0, Some(plane), None),
        PointSource::FloorWhere { depth, metres_per_unit, floor, on_floor } => {
            (Some(depth), metres_per_unit, Some(floor), (on_floor.len() == w * h).then_some(on_floor))
        }
    };
    // Relative depth is read as `DepthMap::normalised` gives it (valid median at the reference),
    // folded into one factor instead of a copy of the map.
    let depth = depth.filter(|d| d.width() > 0 && d.height() > 0);
    let k = depth.map_or(1.0, normalisation) * metres_per_unit;
    // The depth pixel and the ray (z = 1) of each output column and row: the depth at its own
    // resolution, nearest; `back_project(u, v, z) = [rx(u) z, ry(v) z, z]`.
    let (dw, dh) = depth.map_or((1, 1), |d| (d.width(), d.height()));
    let us: Vec<usize> = (0..ow).map(|i| d.source(i, 0).0).collect();
    let cols: Vec<usize> = us.iter().map(|&u| (u * dw / w.max(1)).min(dw - 1)).collect();
    let rx: Vec<f32> = us.iter().map(|&u| intrinsics.back_project(u as f32, 0.0, 1.0)[0]).collect();
    let n = floor.map_or([0.0; 3], |f| f.normal);
    let floor_d = floor.map_or(0.0, |f| f.d);
    for j in 0..oh {
        let v = d.source(0, j).1;
        let dv = (v * dh / h.max(1)).min(dh - 1);
        let ry = intrinsics.back_project(0.0, v as f32, 1.0)[1];
        let row = depth.map(|d| &d.as_slice()[dv * dw..(dv + 1) * dw]);
        let free_row = on_floor.map(|m| &m[v * w..(v + 1) * w]);
        for i in 0..ow {
            let use_floor = match (floor, free_row) {
                (Some(_), Some(m)) => m[us[i]],
                (Some(_), None) => depth.is_none(),
                (None, _) => false,
            };
            let p = if use_floor {
                // The ray descends towards the floor only when it points against the up normal.
                let down = n[0] * rx[i] + n[1] * ry + n[2];
                let t = if down < -1e-6 { -floor_d / down } else { f32::NAN };
                (t.is_finite() && t > 0.0).then(|| within([rx[i] * t, ry * t, t]))
            } else {
                row.and_then(|r| {
                    let z = r[cols[i]] * k;
                    // Invalid readings (0, NaN, ∞) have no point, as `normalised` zeroes them.
                    DepthMap::is_valid(r[cols[i]]).then(|| within([rx[i] * z, ry * z, z])).filter(|_| DepthMap::is_valid(z))
                })
            };
            emit(p.unwrap_or(nan));
        }
    }
}

/// The factor `DepthMap::normalised` applies (relative depth: its valid median to
/// [`RELATIVE_REFERENCE_M`]; metric: 1), without the copy of the map.
fn normalisation(depth: &DepthMap) -> f32 {
    match depth.scale() {
        crate::image::DepthScale::Relative => depth.median_valid().map_or(1.0, |m| RELATIVE_REFERENCE_M / m),
        crate::image::DepthScale::Metric => 1.0,
    }
}

/// Metres per unit of relative depth from the floor itself: the median, over the free pixels
/// (every `step`-th in each direction), of the distance at which the pixel's ray meets `floor`
/// (camera frame, metres) over the pixel's normalised depth. What scales monocular depth when no
/// fitted plane does (a plane rejected by the mount, or none fitted). `None` with fewer than 16
/// usable pixels.
pub fn floor_scale(mask: &crate::image::Mask, depth: &DepthMap, intrinsics: &Intrinsics, floor: &Plane, step: usize) -> Option<f32> {
    let k = normalisation(depth);
    let (w, h) = (mask.width(), mask.height());
    let (dw, dh) = (depth.width(), depth.height());
    if w == 0 || h == 0 || dw == 0 || dh == 0 {
        return None;
    }
    let step = step.max(1);
    let n = floor.normal;
    let mut ratios = Vec::new();
    for v in (step / 2..h).step_by(step) {
        for u in (step / 2..w).step_by(step) {
            if !mask.get(u, v) {
                continue;
            }
            let raw = depth.get((u * dw / w).min(dw - 1), (v * dh / h).min(dh - 1));
            let z = raw * k;
            if !DepthMap::is_valid(raw) || !DepthMap::is_valid(z) {
                continue;
            }
            let r = intrinsics.back_project(u as f32, v as f32, 1.0);
            let down = n[0] * r[0] + n[1] * r[1] + n[2] * r[2];
            if down < -1e-6 {
                // Ray parameter t = floor depth (camera z) of the pixel.
                ratios.push(-floor.d / down / z);
            }
        }
    }
    if ratios.len() < 16 {
        return None;
    }
    let mid = ratios.len() / 2;
    let (_, m, _) = ratios.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(*m).filter(|m| m.is_finite() && *m > 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::DepthScale;
    use crate::scene::{render, SceneParams};

    #[test]
    fn decimation_picks_block_centres_and_checks_the_factor() {
        let d = Decimation::exact(640, 480, 4).unwrap();
        assert_eq!(d.output, (160, 120));
        assert_eq!(d.source(0, 0), (2, 2));
        assert_eq!(d.source(159, 119), (638, 478));
        assert!(matches!(Decimation::exact(640, 480, 7), Err(CloudError::NotDividing { .. })));
        assert_eq!(Decimation::cropping(640, 480, 7).unwrap().output, (91, 68));
        assert!(matches!(Decimation::exact(640, 480, 0), Err(CloudError::Zero)));
        assert!(matches!(Decimation::cropping(8, 8, 9), Err(CloudError::TooLarge { .. })));
        let one = Decimation::exact(3, 2, 1).unwrap();
        assert_eq!(one.sample(&[1, 2, 3, 4, 5, 6]), vec![1, 2, 3, 4, 5, 6]);
        let two = Decimation::exact(4, 2, 2).unwrap();
        assert_eq!(two.sample(&[1, 2, 3, 4, 5, 6, 7, 8]), vec![6, 8]);
    }

    /// On exact scene depth every free pixel's point lies on the scene's floor; NaN where the
    /// range is exceeded.
    #[test]
    fn depth_points_of_free_pixels_lie_on_the_floor() {
        let s = render(&SceneParams { width: 160, height: 120, seed: 3, sensor_noise: false, ..SceneParams::default() });
        let d = Decimation::exact(160, 120, 2).unwrap();
        let pts = organized_points(&d, &s.intrinsics, PointSource::Depth { depth: &s.depth_exact, metres_per_unit: 1.0 }, 5.0);
        let free = d.sample(s.free.as_slice());
        let (mut on, mut nan) = (0, 0);
        for (p, f) in pts.iter().zip(&free) {
            if p[0].is_nan() {
                nan += 1;
                continue;
            }
            assert!((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= 5.0 + 1e-4);
            if *f {
                assert!(s.height_above_floor(*p).abs() < 1e-3, "{p:?}");
                on += 1;
            }
        }
        assert!(on > 500 && nan > 0, "{on} on the floor, {nan} NaN");
    }

    /// The packed cloud holds the same points, little-endian, and knows when all are finite.
    #[test]
    fn packed_points_equal_the_points() {
        let s = render(&SceneParams { width: 80, height: 60, seed: 5, sensor_noise: true, ..SceneParams::default() });
        let d = Decimation::exact(80, 60, 2).unwrap();
        let src = PointSource::Depth { depth: &s.depth, metres_per_unit: 1.0 };
        let pts = organized_points(&d, &s.intrinsics, src, 5.0);
        let packed = organized_points_packed(&d, &s.intrinsics, src, 5.0);
        assert_eq!(packed.data.len(), pts.len() * PackedPoints::POINT_STEP);
        assert!(pts.iter().any(|p| p[0].is_nan()) && !packed.dense);
        for (i, p) in pts.iter().enumerate() {
            let q = packed.get(i).unwrap();
            assert!((0..3).all(|c| p[c].to_bits() == q[c].to_bits()), "{i}: {p:?} vs {q:?}");
        }
        assert_eq!(packed.get(pts.len()), None);
        let near = organized_points_packed(&d, &s.intrinsics, PointSource::Depth { depth: &s.depth_exact, metres_per_unit: 1.0 }, 1e6);
        assert!(near.dense);
        let nan = PackedPoints::nan(3);
        assert!(nan.data.len() == 36 && !nan.dense && nan.get(2).unwrap().iter().all(|v| v.is_nan()));
    }

    #[test]
    fn the_floor_gives_the_scale_of_relative_depth() {
        let s = render(&SceneParams { width: 160, height: 120, seed: 4, sensor_noise: false, ..SceneParams::default() });
        let rel_data: Vec<f32> = s.depth_exact.as_slice().iter().map(|z| z * 0.37).collect();
        let rel = DepthMap::from_raw(160, 120, rel_data, DepthScale::Relative).unwrap();
        let normalised = rel.normalised(RELATIVE_REFERENCE_M);
        let want = s.depth_exact.get(80, 110) / normalised.get(80, 110);
        let (n, d) = s.floor_plane_camera();
        let got = floor_scale(&s.free, &rel, &s.intrinsics, &Plane { normal: n, d }, 2).unwrap();
        assert!((got / want - 1.0).abs() < 1e-3, "{got} vs {want}");
        let none = crate::image::Mask::new(160, 120);
        assert_eq!(floor_scale(&none, &rel, &s.intrinsics, &Plane { normal: n, d }, 2), None);
    }

    /// Relative depth (exact depth over an unknown factor) times the right metres per unit gives
    /// the metric points.
    #[test]
    fn relative_depth_scaled_gives_metric_points() {
        let s = render(&SceneParams { width: 64, height: 48, seed: 1, sensor_noise: false, ..SceneParams::default() });
        let metric = organized_points(&Decimation::exact(64, 48, 1).unwrap(), &s.intrinsics, PointSource::Depth { depth: &s.depth_exact, metres_per_unit: 1.0 }, 100.0);
        let rel_data: Vec<f32> = s.depth_exact.as_slice().iter().map(|z| z * 3.7).collect();
        let rel = DepthMap::from_raw(64, 48, rel_data, DepthScale::Relative).unwrap();
        let normalised = rel.normalised(RELATIVE_REFERENCE_M);
        // The unit that maps the normalised depth back to metres.
        let k = s.depth_exact.get(10, 40) / normalised.get(10, 40);
        let scaled = organized_points(&Decimation::exact(64, 48, 1).unwrap(), &s.intrinsics, PointSource::Depth { depth: &rel, metres_per_unit: k }, 100.0);
        for (a, b) in metric.iter().zip(&scaled) {
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() < 1e-3 * a[2].max(1.0), "{a:?} vs {b:?}");
            }
        }
    }

    /// Without depth, the rays of floor pixels meet the floor where the scene's depth puts them;
    /// rays at or above the horizon have no point.
    #[test]
    fn floor_rays_meet_the_floor() {
        let s = render(&SceneParams { width: 80, height: 60, seed: 2, sensor_noise: false, pitch_down_deg: 5.0, ..SceneParams::default() });
        let (n, dd) = s.floor_plane_camera();
        let plane = Plane { normal: n, d: dd };
        let d = Decimation::exact(80, 60, 1).unwrap();
        let pts = organized_points(&d, &s.intrinsics, PointSource::Floor(&plane), 100.0);
        for v in 0..60 {
            for u in 0..80 {
                let p = pts[v * 80 + u];
                if s.free.get(u, v) {
                    assert!((p[2] - s.depth_exact.get(u, v)).abs() < 1e-3 * p[2].max(1.0), "({u},{v}) {p:?} vs {}", s.depth_exact.get(u, v));
                }
            }
        }
        // The top row looks above the horizon at a 5° pitch with a 60° fov (vfov about 46°).
        assert!(pts[..80].iter().all(|p| p[0].is_nan()));
    }

    /// Monocular depth with a floor: the free pixels on the floor's rays, the others from depth;
    /// a mask of the wrong size falls back to depth everywhere.
    #[test]
    fn floor_where_free_depth_elsewhere() {
        let s = render(&SceneParams { width: 80, height: 60, seed: 4, sensor_noise: false, ..SceneParams::default() });
        let (n, dd) = s.floor_plane_camera();
        let plane = Plane { normal: n, d: dd };
        let d = Decimation::exact(80, 60, 2).unwrap();
        let free = s.free.as_slice();
        let on_floor = organized_points(&d, &s.intrinsics, PointSource::Floor(&plane), 100.0);
        let by_depth = organized_points(&d, &s.intrinsics, PointSource::Depth { depth: &s.depth_exact, metres_per_unit: 1.0 }, 100.0);
        let mixed = organized_points(&d, &s.intrinsics, PointSource::FloorWhere { depth: &s.depth_exact, metres_per_unit: 1.0, floor: &plane, on_floor: free }, 100.0);
        let (mut floor_px, mut other_px) = (0, 0);
        for j in 0..30 {
            for i in 0..40 {
                let (u, v) = d.source(i, j);
                let k = j * 40 + i;
                let want = if free[v * 80 + u] { floor_px += 1; on_floor[k] } else { other_px += 1; by_depth[k] };
                let got = mixed[k];
                assert!((0..3).all(|c| got[c] == want[c] || (got[c].is_nan() && want[c].is_nan())), "({u},{v}) {got:?} vs {want:?}");
            }
        }
        assert!(floor_px > 100 && other_px > 100, "{floor_px} / {other_px}");
        let wrong = organized_points(&d, &s.intrinsics, PointSource::FloorWhere { depth: &s.depth_exact, metres_per_unit: 1.0, floor: &plane, on_floor: &free[1..] }, 100.0);
        assert!(wrong.iter().zip(&by_depth).all(|(a, b)| (0..3).all(|c| a[c] == b[c] || (a[c].is_nan() && b[c].is_nan()))));
    }
}
