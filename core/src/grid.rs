//! The free-space mask projected onto the ground plane: an occupancy grid in the camera's
//! ground frame (free, not free, unseen), for planners and costmaps that want a map, not an image.
//!
//! **Ground frame**: origin at the camera's foot (the point of the ground plane nearest the
//! camera centre), `z` up along the plane's normal, `x` forward (the optical axis projected onto
//! the plane), `y` to the left (right-handed, as ROS REP 103's base frames). The grid covers
//! `x ∈ [0, length)`, `y ∈ [−width/2, width/2)`; cell `(i, j)` (column `i` along `x`, row `j`
//! along `y`) is `cells[j * columns + i]`, the layout of `nav_msgs/OccupancyGrid`.
//!
//! Each cell centre on the plane is projected into the image: outside the image or behind the
//! camera it is unseen; on a free pixel it is free; on a not-free pixel it is occupied, unless
//! depth says that pixel sees something nearer than the cell (then the cell is hidden behind
//! an obstacle: unseen).

use crate::dasp::RELATIVE_REFERENCE_M;
use crate::geometry::{GroundFit, Plane};
use crate::image::{DepthMap, DepthScale, Intrinsics, Mask};
use crate::linalg::{cross3, dot3, normalize3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A free cell (`nav_msgs/OccupancyGrid` value).
pub const FREE: i8 = 0;
/// A cell that is not free (an obstacle, a wall, a non-floor surface).
pub const OCCUPIED: i8 = 100;
/// A cell the camera does not see.
pub const UNKNOWN: i8 = -1;
/// Most cells along one side (keeps a mistyped resolution from allocating gigabytes).
pub const MAX_CELLS_PER_SIDE: usize = 4096;

/// Grid geometry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GridParams {
    /// Cell side, metres (default 0.05, Nav2's usual costmap resolution).
    pub resolution_m: f32,
    /// Extent ahead of the camera's foot along `x`, metres (default 5: about where monocular
    /// and RGB-D depth stop being useful indoors).
    pub length_m: f32,
    /// Extent across, centred on the optical axis, metres (default 4).
    pub width_m: f32,
    /// A not-free pixel whose depth is shorter than the cell's by more than this fraction hides
    /// the cell (unseen, not occupied); default 0.15 (monocular depth is that noisy).
    pub occlusion_margin: f32,
}

impl Default for GridParams {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            length_m: 5.0,
            width_m: 4.0,
            occlusion_margin: 0.15,
        }
    }
}

/// Invalid grid parameters.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GridError {
    /// A non-positive or non-finite value.
    #[error("grid {what} must be a positive number, got {value}")]
    NotPositive {
        /// Which parameter.
        what: &'static str,
        /// Its value.
        value: f32,
    },
    /// Too many cells.
    #[error("a {columns}×{rows} grid exceeds {MAX_CELLS_PER_SIDE} cells per side (raise the resolution or shrink the extent)")]
    TooLarge {
        /// Cells along x.
        columns: usize,
        /// Cells along y.
        rows: usize,
    },
}

impl GridParams {
    /// `(columns, rows)`: cells along `x` and along `y`.
    pub fn size(&self) -> Result<(usize, usize), GridError> {
        for (what, value) in [
            ("resolution", self.resolution_m),
            ("length", self.length_m),
            ("width", self.width_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(GridError::NotPositive { what, value });
            }
        }
        if !(self.occlusion_margin.is_finite() && self.occlusion_margin >= 0.0) {
            return Err(GridError::NotPositive {
                what: "occlusion margin",
                value: self.occlusion_margin,
            });
        }
        let n = |extent: f32| (extent / self.resolution_m).ceil().min(1e9) as usize;
        let (columns, rows) = (n(self.length_m).max(1), n(self.width_m).max(1));
        if columns > MAX_CELLS_PER_SIDE || rows > MAX_CELLS_PER_SIDE {
            return Err(GridError::TooLarge { columns, rows });
        }
        Ok((columns, rows))
    }
}

/// The camera pose assumed when no ground plane was fitted, and the scale of relative depth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CameraMount {
    /// Camera height above the floor, metres (default 0.6, a small service robot's camera, as
    /// the procedural scenes). Scales a plane fitted on relative (monocular) depth to metres.
    pub height_m: f32,
    /// Downward pitch of the optical axis, degrees (default 0: level); used only when no plane
    /// was fitted.
    pub pitch_down_deg: f32,
}

impl Default for CameraMount {
    fn default() -> Self {
        Self {
            height_m: 0.6,
            pitch_down_deg: 0.0,
        }
    }
}

/// Where a [`GroundFrame`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlaneSource {
    /// The labeller's RANSAC plane on metric depth (a depth sensor, a metric model).
    FittedMetric,
    /// The labeller's RANSAC plane on relative depth, scaled by [`CameraMount::height_m`].
    FittedRelative,
    /// No plane fitted (no depth, too little floor): [`CameraMount`] as given.
    Mount,
}

/// The camera's ground frame, in camera coordinates (x right, y down, z forward; metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GroundFrame {
    /// Origin: the camera's foot on the ground plane.
    pub origin: [f32; 3],
    /// Forward axis (unit).
    pub x: [f32; 3],
    /// Left axis (unit).
    pub y: [f32; 3],
    /// Up axis (unit): the plane's normal.
    pub z: [f32; 3],
    /// Camera height above the plane, metres.
    pub camera_height_m: f32,
    /// Metres per unit of the depth the plane was fitted on (1 for metric depth).
    pub metres_per_depth_unit: f32,
    /// Where the plane came from.
    pub source: PlaneSource,
}

impl GroundFrame {
    /// The frame of a plane (`n·p + d = 0`, normal towards the camera) whose units are
    /// `metres_per_unit` metres. `None` for a degenerate plane or scale.
    pub fn from_plane(plane: &Plane, metres_per_unit: f32, source: PlaneSource) -> Option<Self> {
        let n = normalize3(plane.normal, [0.0; 3]);
        let h = plane.d * metres_per_unit;
        if n == [0.0; 3]
            || !(h.is_finite() && h > 0.0)
            || !(metres_per_unit.is_finite() && metres_per_unit > 0.0)
        {
            return None;
        }
        // Forward: the optical axis on the plane; for a camera looking straight down, the
        // image's up direction.
        let along = |v: [f32; 3]| {
            let k = dot3(v, n);
            normalize3(
                [v[0] - k * n[0], v[1] - k * n[1], v[2] - k * n[2]],
                [0.0; 3],
            )
        };
        let mut x = along([0.0, 0.0, 1.0]);
        if x == [0.0; 3] || dot3(n, [0.0, 0.0, 1.0]).abs() > 0.999 {
            x = along([0.0, -1.0, 0.0]);
        }
        if x == [0.0; 3] {
            return None;
        }
        let y = cross3(n, x);
        Some(Self {
            origin: [-h * n[0], -h * n[1], -h * n[2]],
            x,
            y,
            z: n,
            camera_height_m: h,
            metres_per_depth_unit: metres_per_unit,
            source,
        })
    }

    /// The frame of a camera at `mount.height_m` pitched down by `mount.pitch_down_deg`.
    pub fn from_mount(mount: &CameraMount) -> Option<Self> {
        let (s, c) = mount.pitch_down_deg.to_radians().sin_cos();
        Self::from_plane(
            &Plane {
                normal: [0.0, -c, -s],
                d: mount.height_m,
            },
            1.0,
            PlaneSource::Mount,
        )
    }

    /// The labeller's plane when it fitted one (scaled to metres by `mount.height_m` on
    /// relative depth), else `mount`'s level or pitched camera. `None` only for a degenerate
    /// mount (non-positive height).
    pub fn choose(
        fit: Option<&GroundFit>,
        depth_scale: Option<DepthScale>,
        mount: &CameraMount,
    ) -> Option<Self> {
        let fitted = fit.and_then(|f| match depth_scale {
            Some(DepthScale::Metric) => Self::from_plane(&f.plane, 1.0, PlaneSource::FittedMetric),
            Some(DepthScale::Relative) if f.plane.d > 0.0 => Self::from_plane(
                &f.plane,
                mount.height_m / f.plane.d,
                PlaneSource::FittedRelative,
            ),
            _ => None,
        });
        fitted.or_else(|| Self::from_mount(mount))
    }

    /// The camera-frame point (metres) of ground point `(x, y)`.
    pub fn to_camera(&self, x: f32, y: f32) -> [f32; 3] {
        let o = self.origin;
        [
            o[0] + x * self.x[0] + y * self.y[0],
            o[1] + x * self.x[1] + y * self.y[1],
            o[2] + x * self.x[2] + y * self.y[2],
        ]
    }

    /// Ground coordinates `(x, y, z)` of a camera-frame point (metres).
    pub fn from_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let d = [
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        ];
        [dot3(d, self.x), dot3(d, self.y), dot3(d, self.z)]
    }

    /// The frame's orientation in the camera frame as a unit quaternion `[x, y, z, w]` (the
    /// rotation whose columns are the ground axes).
    pub fn quaternion(&self) -> [f32; 4] {
        let (a, b, c) = (self.x, self.y, self.z);
        // Rotation matrix m[row][col] with columns a, b, c.
        let m = [[a[0], b[0], c[0]], [a[1], b[1], c[1]], [a[2], b[2], c[2]]];
        let tr = m[0][0] + m[1][1] + m[2][2];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [
                (m[2][1] - m[1][2]) / s,
                (m[0][2] - m[2][0]) / s,
                (m[1][0] - m[0][1]) / s,
                0.25 * s,
            ]
        } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
            let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
            [
                0.25 * s,
                (m[0][1] + m[1][0]) / s,
                (m[0][2] + m[2][0]) / s,
                (m[2][1] - m[1][2]) / s,
            ]
        } else if m[1][1] > m[2][2] {
            let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
            [
                (m[0][1] + m[1][0]) / s,
                0.25 * s,
                (m[1][2] + m[2][1]) / s,
                (m[0][2] - m[2][0]) / s,
            ]
        } else {
            let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
            [
                (m[0][2] + m[2][0]) / s,
                (m[1][2] + m[2][1]) / s,
                0.25 * s,
                (m[1][0] - m[0][1]) / s,
            ]
        };
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            .sqrt()
            .max(1e-12);
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    }
}

/// An occupancy grid on the ground plane.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroundGrid {
    /// Cells along `x` (forward): `nav_msgs/MapMetaData.width`.
    pub columns: usize,
    /// Cells along `y` (left): `MapMetaData.height`.
    pub rows: usize,
    /// Cell side, metres.
    pub resolution_m: f32,
    /// [`FREE`], [`OCCUPIED`] or [`UNKNOWN`], row-major from cell `(0, 0)`.
    pub cells: Vec<i8>,
    /// Ground coordinates of cell `(0, 0)`'s outer corner: `(0, −width/2)`.
    pub corner: [f32; 2],
    /// The ground frame the grid lies in.
    pub frame: GroundFrame,
}

impl GroundGrid {
    /// Cell `(0, 0)`'s corner in the camera frame, metres (`MapMetaData.origin.position` when
    /// the grid is published in the camera's frame).
    pub fn origin_in_camera(&self) -> [f32; 3] {
        self.frame.to_camera(self.corner[0], self.corner[1])
    }

    /// `(column, row)` of the cell holding ground point `(x, y)`, if inside.
    pub fn index(&self, x: f32, y: f32) -> Option<(usize, usize)> {
        let i = ((x - self.corner[0]) / self.resolution_m).floor();
        let j = ((y - self.corner[1]) / self.resolution_m).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.columns && (j as usize) < self.rows)
            .then_some((i as usize, j as usize))
    }

    /// The value of the cell holding ground point `(x, y)`, if inside.
    pub fn at(&self, x: f32, y: f32) -> Option<i8> {
        self.index(x, y)
            .map(|(i, j)| self.cells[j * self.columns + i])
    }

    /// Counts of `(free, occupied, unknown)` cells.
    pub fn counts(&self) -> (usize, usize, usize) {
        let c = |v: i8| self.cells.iter().filter(|&&x| x == v).count();
        (c(FREE), c(OCCUPIED), c(UNKNOWN))
    }
}

/// Projects `mask` (free = true) onto the ground plane of `frame`. `intrinsics` are the mask's
/// (at its resolution). `depth`, the map the plane was fitted on as it was given to the
/// pipeline (relative depth is normalised here as the pipeline does, so its units are the
/// plane's; any resolution, sampled nearest), tells occluded cells apart from obstacle
/// footprints; without it every not-free cell in view is occupied.
pub fn project_mask(
    mask: &Mask,
    intrinsics: &Intrinsics,
    frame: &GroundFrame,
    depth: Option<&DepthMap>,
    p: &GridParams,
) -> Result<GroundGrid, GridError> {
    let (columns, rows) = p.size()?;
    let (mw, mh) = (mask.width(), mask.height());
    let res = p.resolution_m;
    let corner = [0.0, -0.5 * rows as f32 * res];
    let mut cells = vec![UNKNOWN; columns * rows];
    let depth = depth
        .filter(|d| d.width() > 0 && d.height() > 0)
        .map(|d| d.normalised(RELATIVE_REFERENCE_M));
    for j in 0..rows {
        let y = corner[1] + (j as f32 + 0.5) * res;
        for i in 0..columns {
            let x = corner[0] + (i as f32 + 0.5) * res;
            let pc = frame.to_camera(x, y);
            // Cells at or behind the camera's image plane are unseen.
            if pc[2] <= 1e-3 {
                continue;
            }
            let Some((u, v)) = intrinsics.project(pc) else {
                continue;
            };
            let (u, v) = (u.round(), v.round());
            if !(u >= 0.0 && v >= 0.0 && u < mw as f32 && v < mh as f32) {
                continue;
            }
            let (u, v) = (u as usize, v as usize);
            let value = if mask.get(u, v) {
                FREE
            } else {
                match &depth {
                    Some(d) => {
                        let du = (u * d.width() / mw).min(d.width() - 1);
                        let dv = (v * d.height() / mh).min(d.height() - 1);
                        let z = d.get(du, dv) * frame.metres_per_depth_unit;
                        if DepthMap::is_valid(z) && z < pc[2] * (1.0 - p.occlusion_margin) {
                            UNKNOWN
                        } else {
                            OCCUPIED
                        }
                    }
                    None => OCCUPIED,
                }
            };
            cells[j * columns + i] = value;
        }
    }
    Ok(GroundGrid {
        columns,
        rows,
        resolution_m: res,
        cells,
        corner,
        frame: *frame,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{render, Scene, SceneParams};

    /// The camera-frame point of ground point `(x forward, y left)` by the scene's own geometry
    /// (its pitch and height), independent of [`GroundFrame`].
    fn scene_point(s: &Scene, x: f32, y: f32) -> [f32; 3] {
        let (sp, cp) = s.pitch_down_deg.to_radians().sin_cos();
        let h = s.camera_height_m;
        [-y, -x * sp + h * cp, x * cp + h * sp]
    }

    /// What the camera sees at ground point `(x, y)`: `Some(true)` visible floor, `Some(false)`
    /// an obstacle standing at or just in front of it (its footprint), `None` when the point is
    /// out of view, hidden behind something nearer, or the pixels around it disagree (an edge).
    fn truth(s: &Scene, x: f32, y: f32, margin: f32) -> Option<Option<bool>> {
        let p = scene_point(s, x, y);
        let (w, h) = (s.rgb.width() as i64, s.rgb.height() as i64);
        let Some((u, v)) = s.intrinsics.project(p) else {
            return Some(None);
        };
        let (u, v) = (u.round() as i64, v.round() as i64);
        if p[2] <= 0.0 || u < 0 || v < 0 || u >= w || v >= h {
            return Some(None);
        }
        let mut kinds = Vec::new();
        for dv in -2..=2 {
            for du in -2..=2 {
                let (a, b) = (u + du, v + dv);
                if a < 0 || b < 0 || a >= w || b >= h {
                    return None;
                }
                let (a, b) = (a as usize, b as usize);
                let z = s.depth_exact.get(a, b);
                kinds.push(if s.free.get(a, b) {
                    0 // visible floor
                } else if z >= p[2] * (1.0 - margin) {
                    1 // not free, at the cell's depth: the footprint
                } else if z < p[2] * (1.0 - margin) * 0.8 {
                    2 // clearly nearer: hidden
                } else {
                    3 // ambiguous depth
                });
            }
        }
        let k = kinds[0];
        if kinds.iter().any(|&c| c != k) || k == 3 {
            return None;
        }
        Some(match k {
            0 => Some(true),
            1 => Some(false),
            _ => None,
        })
    }

    fn true_frame(s: &Scene) -> GroundFrame {
        let (n, d) = s.floor_plane_camera();
        GroundFrame::from_plane(&Plane { normal: n, d }, 1.0, PlaneSource::FittedMetric).unwrap()
    }

    /// Checks every cell whose truth is unambiguous; returns (checked free, occupied, unseen).
    fn check_cells(
        s: &Scene,
        g: &GroundGrid,
        with_depth: bool,
        tolerance: f64,
    ) -> (usize, usize, usize) {
        let (mut n, mut wrong) = ([0usize; 3], 0usize);
        for j in 0..g.rows {
            for i in 0..g.columns {
                let x = g.corner[0] + (i as f32 + 0.5) * g.resolution_m;
                let y = g.corner[1] + (j as f32 + 0.5) * g.resolution_m;
                let Some(t) = truth(s, x, y, 0.15) else {
                    continue;
                };
                let want = match t {
                    Some(true) => FREE,
                    Some(false) => OCCUPIED,
                    None => {
                        // Out of view is unseen either way; hidden only with depth.
                        let p = scene_point(s, x, y);
                        let in_view = s.intrinsics.project(p).is_some_and(|(u, v)| {
                            let (u, v) = (u.round(), v.round());
                            u >= 0.0
                                && v >= 0.0
                                && u < s.rgb.width() as f32
                                && v < s.rgb.height() as f32
                        });
                        if in_view && !with_depth {
                            OCCUPIED
                        } else {
                            UNKNOWN
                        }
                    }
                };
                let got = g.cells[j * g.columns + i];
                n[match want {
                    FREE => 0,
                    OCCUPIED => 1,
                    _ => 2,
                }] += 1;
                if got != want {
                    wrong += 1;
                }
            }
        }
        let total = n.iter().sum::<usize>();
        assert!(
            (wrong as f64) <= tolerance * total as f64,
            "{wrong} of {total} unambiguous cells wrong (free/occupied/unseen checked: {n:?})"
        );
        (n[0], n[1], n[2])
    }

    #[test]
    fn cells_of_a_rendered_scene_are_free_occupied_or_unseen() {
        for seed in 0..4 {
            let s = render(&SceneParams {
                width: 320,
                height: 240,
                seed,
                ..Default::default()
            });
            let p = GridParams::default();
            let frame = true_frame(&s);
            let g = project_mask(&s.free, &s.intrinsics, &frame, Some(&s.depth_exact), &p).unwrap();
            assert_eq!((g.columns, g.rows), (100, 80));
            // The true plane and the true mask: every unambiguous cell exactly right.
            let (free, occupied, unseen) = check_cells(&s, &g, true, 0.0);
            assert!(
                free > 200 && occupied > 20 && unseen > 200,
                "seed {seed}: checked {free}/{occupied}/{unseen}"
            );
            // Right under the camera and far to the side are outside a 60° view.
            assert_eq!(g.at(0.05, 0.0), Some(UNKNOWN), "seed {seed}");
            assert_eq!(g.at(0.3, 1.9), Some(UNKNOWN), "seed {seed}");
            // Without depth, what hides behind an obstacle counts as the obstacle.
            let g = project_mask(&s.free, &s.intrinsics, &frame, None, &p).unwrap();
            check_cells(&s, &g, false, 0.0);
        }
    }

    #[test]
    fn the_pipelines_fitted_plane_gives_the_same_cells() {
        use crate::pipeline::{run, PipelineInput, PipelineParams};
        for seed in 0..3 {
            let s = render(&SceneParams {
                width: 320,
                height: 240,
                seed,
                ..Default::default()
            });
            let input = PipelineInput {
                rgb: &s.rgb,
                depth: Some(&s.depth),
                intrinsics: s.intrinsics,
                features: &[],
                semantic_prior: None,
            };
            let out = run(&input, &PipelineParams::default()).unwrap();
            let mount = CameraMount::default();
            let metric =
                GroundFrame::choose(out.ground.as_ref(), Some(DepthScale::Metric), &mount).unwrap();
            assert_eq!(metric.source, PlaneSource::FittedMetric, "seed {seed}");
            assert!((metric.camera_height_m - s.camera_height_m).abs() < 0.05 * s.camera_height_m);
            // The ground-truth mask through the fitted plane: cells as through the true plane,
            // but for a few at the edges of the view and of obstacles.
            let g = project_mask(
                &s.free,
                &s.intrinsics,
                &metric,
                Some(&s.depth),
                &GridParams::default(),
            )
            .unwrap();
            check_cells(&s, &g, true, 0.03);
            // Relative depth (×3, unknown scale) with the mount's height gives the metric frame.
            let mut rel = s.depth.clone();
            rel.as_mut_slice().iter_mut().for_each(|v| *v *= 3.0);
            let rel = DepthMap::from_raw(
                rel.width(),
                rel.height(),
                rel.as_slice().to_vec(),
                DepthScale::Relative,
            )
            .unwrap();
            let input = PipelineInput {
                depth: Some(&rel),
                ..input
            };
            let out = run(&input, &PipelineParams::default()).unwrap();
            let mount = CameraMount {
                height_m: s.camera_height_m,
                ..Default::default()
            };
            let relative =
                GroundFrame::choose(out.ground.as_ref(), Some(DepthScale::Relative), &mount)
                    .unwrap();
            assert_eq!(relative.source, PlaneSource::FittedRelative);
            assert!((relative.camera_height_m - s.camera_height_m).abs() < 1e-4);
            for k in 0..3 {
                assert!(
                    (relative.z[k] - metric.z[k]).abs() < 0.02,
                    "seed {seed}: {relative:?} vs {metric:?}"
                );
            }
            let g = project_mask(
                &s.free,
                &s.intrinsics,
                &relative,
                Some(&rel),
                &GridParams::default(),
            )
            .unwrap();
            check_cells(&s, &g, true, 0.03);
            // The labeller's actual mask: mostly free where the floor is.
            let g = project_mask(
                &out.mask,
                &s.intrinsics,
                &relative,
                Some(&rel),
                &GridParams::default(),
            )
            .unwrap();
            let (free, _, _) = g.counts();
            assert!(free > 300, "seed {seed}: {free} free cells");
        }
    }

    #[test]
    fn without_a_plane_the_mount_is_used() {
        let s = render(&SceneParams {
            width: 160,
            height: 120,
            seed: 2,
            ..Default::default()
        });
        let mount = CameraMount {
            height_m: s.camera_height_m,
            pitch_down_deg: s.pitch_down_deg,
        };
        let f = GroundFrame::choose(None, None, &mount).unwrap();
        assert_eq!(f.source, PlaneSource::Mount);
        let t = true_frame(&s);
        for k in 0..3 {
            assert!(
                (f.origin[k] - t.origin[k]).abs() < 1e-5
                    && (f.x[k] - t.x[k]).abs() < 1e-5
                    && (f.y[k] - t.y[k]).abs() < 1e-5
            );
        }
        // Level camera: x forward is the optical axis, y left is −x of the camera, z up is −y.
        let level = GroundFrame::from_mount(&CameraMount {
            height_m: 1.0,
            pitch_down_deg: 0.0,
        })
        .unwrap();
        assert_eq!(
            (level.x, level.y, level.z, level.origin),
            (
                [0.0, 0.0, 1.0],
                [-1.0, 0.0, 0.0],
                [0.0, -1.0, 0.0],
                [0.0, 1.0, 0.0]
            )
        );
        assert_eq!(level.to_camera(2.0, 0.5), [-0.5, 1.0, 2.0]);
        assert!(GroundFrame::from_mount(&CameraMount {
            height_m: 0.0,
            pitch_down_deg: 0.0
        })
        .is_none());
    }

    #[test]
    fn the_quaternion_rotates_ground_axes_onto_the_frame() {
        let s = render(&SceneParams {
            width: 64,
            height: 48,
            seed: 1,
            pitch_down_deg: 25.0,
            ..Default::default()
        });
        let f = true_frame(&s);
        let [qx, qy, qz, qw] = f.quaternion();
        let rot = |v: [f32; 3]| {
            // v' = v + 2w(q×v) + 2q×(q×v)
            let q = [qx, qy, qz];
            let t = cross3(q, v);
            let t = [2.0 * t[0], 2.0 * t[1], 2.0 * t[2]];
            let u = cross3(q, t);
            [
                v[0] + qw * t[0] + u[0],
                v[1] + qw * t[1] + u[1],
                v[2] + qw * t[2] + u[2],
            ]
        };
        for (e, axis) in [
            ([1.0, 0.0, 0.0], f.x),
            ([0.0, 1.0, 0.0], f.y),
            ([0.0, 0.0, 1.0], f.z),
        ] {
            let r = rot(e);
            for k in 0..3 {
                assert!((r[k] - axis[k]).abs() < 1e-5, "{r:?} vs {axis:?}");
            }
        }
        let g = project_mask(
            &s.free,
            &s.intrinsics,
            &f,
            None,
            &GridParams {
                length_m: 1.0,
                width_m: 1.0,
                ..Default::default()
            },
        )
        .unwrap();
        let o = g.origin_in_camera();
        let back = f.from_camera(o);
        assert!(
            (back[0] - 0.0).abs() < 1e-5 && (back[1] + 0.5).abs() < 1e-5 && back[2].abs() < 1e-5
        );
    }

    #[test]
    fn bad_parameters_are_errors() {
        let bad = |p: GridParams| p.size().is_err();
        assert!(bad(GridParams {
            resolution_m: 0.0,
            ..Default::default()
        }));
        assert!(bad(GridParams {
            resolution_m: f32::NAN,
            ..Default::default()
        }));
        assert!(bad(GridParams {
            length_m: -1.0,
            ..Default::default()
        }));
        assert!(bad(GridParams {
            width_m: f32::INFINITY,
            ..Default::default()
        }));
        assert!(bad(GridParams {
            resolution_m: 1e-6,
            ..Default::default()
        }));
        assert_eq!(GridParams::default().size(), Ok((100, 80)));
        assert_eq!(
            GridParams {
                resolution_m: 0.3,
                length_m: 1.0,
                width_m: 1.0,
                ..Default::default()
            }
            .size(),
            Ok((4, 4))
        );
    }
}
