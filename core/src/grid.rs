//! The free-space mask projected onto the ground plane: an occupancy grid in the camera's
//! ground frame (free, not free, unseen), for planners and costmaps that want a map, not an image.
//!
//! **Ground frame**: origin at the camera's foot (the point of the ground plane nearest the
//! camera centre), `z` up along the plane's normal, `x` forward (the optical axis projected onto
//! the plane), `y` to the left (right-handed, as ROS REP 103's base frames). The grid covers
//! `x ∈ [0, length)`, `y ∈ [−width/2, width/2)`; cell `(i, j)` (column `i` along `x`, row `j`
//! along `y`) is `cells[j * columns + i]`, the layout of `nav_msgs/OccupancyGrid`. Any frame
//! whose `z` is the plane's unit normal and whose origin lies on the plane works (a robot's base
//! frame, origin elsewhere on the floor, as well as the foot frame).
//!
//! **Cells** ([`project_mask`]; docs/grid.md has the reasons and the measurements). A cell is
//! what the pixels that see its floor say, as a depth camera's costmap layer would mark it:
//!
//! - **free** where a free pixel sees the floor in it: every free pixel marks the whole
//!   footprint of its ray on the plane (from its lower to its upper edge along its column, so a
//!   pixel far away, longer on the floor than a cell, marks every cell it covers), and every
//!   cell whose centre projects onto a free pixel (so a cell wider than a pixel far to the side
//!   is free as well);
//! - **occupied** at an obstacle's foot: where a free pixel borders, further up its column, a
//!   not-free pixel (the floor ends there and something stands on it; feet of neighbouring
//!   columns are joined, so that a wall seen at a grazing angle is one line). With depth, only
//!   when that pixel's surface is at the floor there (not nearer by more than
//!   [`GridParams::occlusion_margin`]: something nearer only hides the floor's end, as a table
//!   top does). With depth also where a not-free pixel's surface lies at the floor within the
//!   margin (the bottom of an obstacle whose foot is below the image, a not-free patch of floor),
//!   unless free floor was seen in that cell;
//! - **unknown** everywhere else: outside the view, and behind whatever the camera sees first
//!   (walls, obstacles, the floor beyond the free region's end). Nothing is inferred about what
//!   no pixel sees.
//!
//! Up to December 2026 each cell looked only at its centre's pixel and every not-free one was
//! occupied unless depth showed something nearer: far cells wider than a pixel missed free
//! pixels, and without depth everything behind a wall or an obstacle was occupied.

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
    /// A not-free pixel whose depth is shorter than where its ray meets the floor by more than
    /// this fraction only hides the floor (no obstacle's foot, no occupied cell from it);
    /// otherwise its surface is taken to stand on the floor. Default 0.15 (monocular depth is
    /// that noisy).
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
/// plane's, times [`GroundFrame::metres_per_depth_unit`]; any resolution, sampled nearest),
/// tells an obstacle standing on the floor from one that only hides it; without it a free
/// region's far edge is taken for an obstacle's foot. The cell rule is the module's: free where
/// a free pixel sees the floor, occupied at an obstacle's foot, unknown where no pixel sees the
/// floor. Never panics: a degenerate frame, intrinsics or mask gives an all-unknown grid.
pub fn project_mask(
    mask: &Mask,
    intrinsics: &Intrinsics,
    frame: &GroundFrame,
    depth: Option<&DepthMap>,
    p: &GridParams,
) -> Result<GroundGrid, GridError> {
    let (columns, rows) = p.size()?;
    let res = p.resolution_m;
    let corner = [0.0, -0.5 * rows as f32 * res];
    let mut grid = GroundGrid {
        columns,
        rows,
        resolution_m: res,
        cells: vec![UNKNOWN; columns * rows],
        corner,
        frame: *frame,
    };
    let depth = depth
        .filter(|d| d.width() > 0 && d.height() > 0)
        .map(|d| d.normalised(RELATIVE_REFERENCE_M));
    let Some(rays) = Rays::new(intrinsics, frame, &grid) else {
        return Ok(grid);
    };
    let (mw, mh) = (mask.width(), mask.height());
    if mw == 0 || mh == 0 || mask.as_slice().len() != mw * mh {
        return Ok(grid);
    }
    // The depth (metres) of the pixel at mask position (u, v), if valid: the nearest depth
    // sample of each mask column and row.
    let nearest = |n: usize, of: usize, to: usize| -> Vec<usize> {
        (0..n)
            .map(|i| (i * to / of).min(to.saturating_sub(1)))
            .collect()
    };
    let (du, dv) = match &depth {
        Some(d) => (nearest(mw, mw, d.width()), nearest(mh, mh, d.height())),
        None => (Vec::new(), Vec::new()),
    };
    let depth_at = |u: usize, v: usize| -> Option<f32> {
        let d = depth.as_ref()?;
        let z = d.get(du[u], dv[v]) * frame.metres_per_depth_unit;
        DepthMap::is_valid(z).then_some(z)
    };
    // A surface seen at depth z where the ray meets the floor at depth t stands on the floor
    // (or is the floor) unless it is nearer by more than the margin (then it only hides it).
    let at_floor = |z: f32, t: f32| z >= t * (1.0 - p.occlusion_margin);
    let mut free = vec![false; columns * rows];
    let mut occupied = vec![false; columns * rows];
    let mut surface = vec![false; columns * rows];

    // 1. Each cell centre's own pixel, so that a cell wider than a pixel's footprint (far to
    //    the side, or on a small mask) is free when that pixel is.
    for j in 0..rows {
        let y = corner[1] + (j as f32 + 0.5) * res;
        for i in 0..columns {
            let x = corner[0] + (i as f32 + 0.5) * res;
            if let Some((u, v)) = rays.pixel_of(frame.to_camera(x, y), mw, mh) {
                free[j * columns + i] |= mask.get(u, v);
            }
        }
    }

    // 2. Column by column: every free pixel's footprint (from its lower to its upper edge, along
    //    the column's centre) is free; a free pixel's edge shared with a not-free pixel beyond it
    //    is an obstacle's foot; a not-free pixel whose depth puts its surface at the floor marks
    //    the cell under that surface point, joined to its neighbours' points above and to the
    //    left (and to the foot below it), so that a not-free patch lying on the floor covers its
    //    cells as free floor does while a wall's points stay on the wall.
    // Feet found in this column and the previous one: (edge row, ground point).
    let (mut feet, mut prev_feet) = (Vec::<(usize, [f32; 2])>::new(), Vec::new());
    // Surface points of this column and the previous one, by row.
    let (mut surf, mut prev_surf) = (vec![None::<[f32; 2]>; mh], vec![None; mh]);
    // Neighbouring surface points further apart than this (a depth edge) are not joined.
    let join_limit = |t: f32, footprint: f32| 2.0 * res + 2.0 * footprint.max(t / rays.focal_px);
    for u in 0..mw {
        let xi = u as f32;
        std::mem::swap(&mut feet, &mut prev_feet);
        feet.clear();
        std::mem::swap(&mut surf, &mut prev_surf);
        surf.iter_mut().for_each(|s| *s = None);
        // The upper edge of row k (k = mh: the lower edge of the last row).
        let edge = |k: usize| rays.ground(xi, k as f32 - 0.5);
        let row = |v: usize| mask.as_slice()[v * mw + u];
        let mut v = 0;
        while v < mh {
            if row(v) {
                // A run of free pixels v0..=v1: one image column meets the plane along one
                // line, so the run's footprint is the segment from its lower to its upper edge.
                let v0 = v;
                while v + 1 < mh && row(v + 1) {
                    v += 1;
                }
                let v1 = v;
                let (top, bottom) = (edge(v0), edge(v1 + 1));
                let (y_top, y_bottom) = (v0 as f32 - 0.5, v1 as f32 + 0.5);
                match (top, bottom) {
                    (Some(a), Some(b)) => grid.mark_segment(&mut free, a.g, b.g),
                    (None, Some(b)) => {
                        let f = rays.farthest(xi, y_top, y_bottom);
                        grid.mark_segment(&mut free, b.g, f.g);
                    }
                    (Some(a), None) => {
                        let f = rays.farthest(xi, y_bottom, y_top);
                        grid.mark_segment(&mut free, a.g, f.g);
                    }
                    (None, None) => {}
                }
                // A not-free neighbour at either end of the run, on the far side of the shared
                // edge (`inner`: the edge of the end pixel on the run's side).
                for (nv, shared, inner, k) in [
                    (v0.wrapping_sub(1), top, v0 + 1, v0),
                    (v1 + 1, bottom, v1, v1 + 1),
                ] {
                    if nv >= mh {
                        continue;
                    }
                    let Some(e) = shared else { continue };
                    let inner = edge(inner);
                    if inner.is_none_or(|o| o.t > e.t) {
                        continue; // the neighbour is nearer: it is not beyond the floor
                    }
                    if !depth_at(u, nv).is_none_or(|z| at_floor(z, e.t)) {
                        continue; // something nearer hides the floor's end
                    }
                    grid.mark_point(&mut occupied, e.g);
                    // The same foot in the previous column (the boundary 8-connected in the
                    // image): join them, so that a wall seen at a grazing angle, whose feet lie
                    // further apart than a cell, stays one line.
                    for &(pk, pg) in &prev_feet {
                        if pk.abs_diff(k) <= 1 {
                            grid.mark_segment(&mut occupied, pg, e.g);
                        }
                    }
                    feet.push((k, e.g));
                    // The surface standing on this foot starts at it.
                    if let Some(sg) = surf[nv] {
                        let footprint = inner.map_or(0.0, |o| dist(o.g, e.g));
                        if dist(sg, e.g) <= join_limit(e.t, footprint) {
                            grid.mark_segment(&mut surface, e.g, sg);
                        }
                    }
                }
            } else if let Some(z) = depth_at(u, v) {
                if let Some(c) = rays.ground(xi, v as f32).filter(|c| at_floor(z, c.t)) {
                    let g = rays.on_ray(xi, v as f32, z.min(c.t));
                    grid.mark_point(&mut surface, g);
                    let footprint = edge(v)
                        .zip(edge(v + 1))
                        .map_or(0.0, |(a, b)| dist(a.g, b.g));
                    let above = v.checked_sub(1).and_then(|a| surf[a]);
                    for (n, fp) in [(above, footprint), (prev_surf[v], 0.0)] {
                        if let Some(n) = n.filter(|&n| dist(n, g) <= join_limit(c.t, fp)) {
                            grid.mark_segment(&mut surface, n, g);
                        }
                    }
                    surf[v] = Some(g);
                }
            }
            v += 1;
        }
    }

    // A foot outranks free floor (the cell holds the obstacle's edge); free floor outranks a
    // not-free surface that depth alone puts at the floor (monocular depth is that noisy).
    for (c, cell) in grid.cells.iter_mut().enumerate() {
        *cell = if occupied[c] {
            OCCUPIED
        } else if free[c] {
            FREE
        } else if surface[c] {
            OCCUPIED
        } else {
            UNKNOWN
        };
    }
    Ok(grid)
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Where a pixel ray meets the ground plane: ground coordinates and depth (camera `z`).
#[derive(Debug, Clone, Copy)]
struct Hit {
    g: [f32; 2],
    t: f32,
}

/// Pixel rays against the frame's plane.
struct Rays<'a> {
    k: Intrinsics,
    frame: &'a GroundFrame,
    /// The plane's unit up normal and the camera's height above it.
    n: [f32; 3],
    height: f32,
    /// Ray length beyond which no point is inside the grid.
    max_range: f32,
    /// The smaller focal length, pixels.
    focal_px: f32,
}

impl<'a> Rays<'a> {
    fn new(k: &Intrinsics, frame: &'a GroundFrame, grid: &GroundGrid) -> Option<Self> {
        let ok = |v: f32| v.is_finite();
        if !(ok(k.fx_px) && ok(k.fy_px) && ok(k.cx_px) && ok(k.cy_px))
            || k.fx_px.abs() < 1e-6
            || k.fy_px.abs() < 1e-6
        {
            return None;
        }
        let n = frame.z;
        let height = -dot3(n, frame.origin);
        if !(height.is_finite() && height > 0.0 && (dot3(n, n) - 1.0).abs() < 1e-3) {
            return None;
        }
        let (l, w) = (grid.columns as f32, grid.rows as f32);
        let r = grid.resolution_m;
        let max_range = [(0.0, 0.0), (l, 0.0), (0.0, w), (l, w)]
            .iter()
            .map(|&(a, b)| {
                let c = frame.to_camera(grid.corner[0] + a * r, grid.corner[1] + b * r);
                dot3(c, c).sqrt()
            })
            .fold(0.0f32, f32::max)
            + 2.0 * r;
        max_range.is_finite().then_some(Self {
            k: *k,
            frame,
            n,
            height,
            max_range,
            focal_px: k.fx_px.abs().min(k.fy_px.abs()),
        })
    }

    /// The ray through continuous pixel position `(x, y)` (pixel centres at integers), with
    /// unit forward component.
    fn ray(&self, x: f32, y: f32) -> [f32; 3] {
        [
            (x + 0.5 - self.k.cx_px) / self.k.fx_px,
            (y + 0.5 - self.k.cy_px) / self.k.fy_px,
            1.0,
        ]
    }

    /// Where the ray through `(x, y)` meets the plane ahead within the grid's range.
    fn ground(&self, x: f32, y: f32) -> Option<Hit> {
        let r = self.ray(x, y);
        let nr = dot3(self.n, r);
        // Only rays going down (NaN included in the refusal).
        if nr.is_nan() || nr >= -1e-9 {
            return None;
        }
        let t = self.height / -nr;
        if !(t.is_finite() && t * t * dot3(r, r) <= self.max_range * self.max_range) {
            return None;
        }
        let g = self.frame.from_camera([r[0] * t, r[1] * t, t]);
        Some(Hit { g: [g[0], g[1]], t })
    }

    /// Ground coordinates of the point at depth `z` on the ray through `(x, y)`.
    fn on_ray(&self, x: f32, y: f32, z: f32) -> [f32; 2] {
        let r = self.ray(x, y);
        let g = self.frame.from_camera([r[0] * z, r[1] * z, z]);
        [g[0], g[1]]
    }

    /// Between `miss` (no hit within range) and `hit` (a hit) on column `x`, the last hit
    /// before the horizon or the range limit (bisection; outside the grid by construction).
    fn farthest(&self, x: f32, mut miss: f32, mut hit: f32) -> Hit {
        let mut best = self.ground(x, hit);
        for _ in 0..20 {
            let mid = 0.5 * (miss + hit);
            match self.ground(x, mid) {
                Some(h) => {
                    best = Some(h);
                    hit = mid;
                }
                None => miss = mid,
            }
        }
        best.unwrap_or(Hit {
            g: [f32::NAN; 2],
            t: f32::NAN,
        })
    }

    /// The mask pixel a camera-frame point projects onto, if in view.
    fn pixel_of(&self, pc: [f32; 3], w: usize, h: usize) -> Option<(usize, usize)> {
        // Points at or behind the camera's image plane are unseen.
        if pc[2].is_nan() || pc[2] <= 1e-3 {
            return None;
        }
        let (u, v) = self.k.project(pc)?;
        let (u, v) = (u.round(), v.round());
        (u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32).then_some((u as usize, v as usize))
    }
}

impl GroundGrid {
    /// Continuous cell coordinates of ground point `g`.
    fn cell_coords(&self, g: [f32; 2]) -> [f32; 2] {
        [
            (g[0] - self.corner[0]) / self.resolution_m,
            (g[1] - self.corner[1]) / self.resolution_m,
        ]
    }

    fn mark_point(&self, layer: &mut [bool], g: [f32; 2]) {
        if let Some((i, j)) = self.index(g[0], g[1]) {
            layer[j * self.columns + i] = true;
        }
    }

    /// Marks every cell the segment `a`–`b` (ground coordinates) passes through, clipped to the
    /// grid. Non-finite ends mark nothing.
    fn mark_segment(&self, layer: &mut [bool], a: [f32; 2], b: [f32; 2]) {
        let (a, b) = (self.cell_coords(a), self.cell_coords(b));
        if !(a.iter().chain(&b).all(|v| v.is_finite())) {
            return;
        }
        // Liang–Barsky against [0, columns] × [0, rows].
        let d = [b[0] - a[0], b[1] - a[1]];
        let (mut t0, mut t1) = (0.0f32, 1.0f32);
        for (pk, qk) in [
            (-d[0], a[0]),
            (d[0], self.columns as f32 - a[0]),
            (-d[1], a[1]),
            (d[1], self.rows as f32 - a[1]),
        ] {
            if pk == 0.0 {
                if qk < 0.0 {
                    return;
                }
            } else {
                let r = qk / pk;
                if pk < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
            }
        }
        if t0 > t1 {
            return;
        }
        let p0 = [a[0] + t0 * d[0], a[1] + t0 * d[1]];
        let p1 = [a[0] + t1 * d[0], a[1] + t1 * d[1]];
        // Amanatides–Woo: every cell the segment passes through, in order.
        let (cols, rows) = (self.columns as i64, self.rows as i64);
        let cell = |v: f32, n: i64| (v.floor() as i64).clamp(0, n - 1);
        let (mut i, mut j) = (cell(p0[0], cols), cell(p0[1], rows));
        let end = (cell(p1[0], cols), cell(p1[1], rows));
        let axis = |p: f32, d: f32, c: i64| -> (i64, f32, f32) {
            if d > 0.0 {
                (1, ((c + 1) as f32 - p) / d, 1.0 / d)
            } else if d < 0.0 {
                (-1, (c as f32 - p) / d, -1.0 / d)
            } else {
                (0, f32::INFINITY, f32::INFINITY)
            }
        };
        let e = [p1[0] - p0[0], p1[1] - p0[1]];
        let (si, mut ti, di) = axis(p0[0], e[0], i);
        let (sj, mut tj, dj) = axis(p0[1], e[1], j);
        for _ in 0..(cols + rows + 2) {
            layer[j as usize * self.columns + i as usize] = true;
            // The next cell is entered at min(ti, tj); past the end (rounding) or out of the
            // grid, stop, the end cell itself marked.
            if (i, j) == end || ti.min(tj) > 1.0 + 1e-4 {
                break;
            }
            if ti < tj {
                i += si;
                ti += di;
            } else {
                j += sj;
                tj += dj;
            }
            if i < 0 || j < 0 || i >= cols || j >= rows {
                break;
            }
        }
        layer[end.1 as usize * self.columns + end.0 as usize] = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{ground_truth, render, GroundKind, Scene, SceneParams};

    /// A cell's truth from 4 × 4 points inside it (`scene::ground_truth`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Truth {
        /// All points open floor in sight.
        Seen,
        /// No point is floor (a wall, outside, an obstacle's footprint).
        Blocked,
        /// All points floor, none in sight.
        Hidden,
        /// Anything else (a wall's or an obstacle's edge, a shadow's edge).
        Mixed,
    }

    fn truths(params: &SceneParams, g: &GroundGrid) -> Vec<Truth> {
        const AT: [f32; 4] = [0.02, 0.35, 0.65, 0.98];
        let mut pts = Vec::new();
        for j in 0..g.rows {
            for i in 0..g.columns {
                for b in AT {
                    for a in AT {
                        pts.push([
                            g.corner[0] + (i as f32 + a) * g.resolution_m,
                            g.corner[1] + (j as f32 + b) * g.resolution_m,
                        ]);
                    }
                }
            }
        }
        ground_truth(params, &pts)
            .chunks(16)
            .map(|c| {
                let floor = c.iter().filter(|t| t.kind == GroundKind::Floor).count();
                let seen = c
                    .iter()
                    .filter(|t| t.kind == GroundKind::Floor && t.visible)
                    .count();
                match (floor, seen) {
                    (16, 16) => Truth::Seen,
                    (0, _) => Truth::Blocked,
                    (16, 0) => Truth::Hidden,
                    _ => Truth::Mixed,
                }
            })
            .collect()
    }

    fn in_view(s: &Scene, g: &GroundGrid, i: usize, j: usize) -> bool {
        let x = g.corner[0] + (i as f32 + 0.5) * g.resolution_m;
        let y = g.corner[1] + (j as f32 + 0.5) * g.resolution_m;
        let pc = g.frame.to_camera(x, y);
        pc[2] > 1e-3
            && s.intrinsics.project(pc).is_some_and(|(u, v)| {
                let (u, v) = (u.round(), v.round());
                u >= 0.0 && v >= 0.0 && u < s.free.width() as f32 && v < s.free.height() as f32
            })
    }

    /// Scores a grid against the scene's truth: `(in-view seen floor cells, of those known,
    /// scored known cells, of those wrong)`; free is right on seen floor, occupied where the
    /// cell is blocked.
    fn score(s: &Scene, params: &SceneParams, g: &GroundGrid) -> (usize, usize, usize, usize) {
        let t = truths(params, g);
        let (mut floor, mut known, mut scored, mut wrong) = (0, 0, 0, 0);
        for j in 0..g.rows {
            for i in 0..g.columns {
                let (c, got) = (t[j * g.columns + i], g.cells[j * g.columns + i]);
                if c == Truth::Seen && in_view(s, g, i, j) {
                    floor += 1;
                    known += usize::from(got != UNKNOWN);
                }
                if got != UNKNOWN && c != Truth::Mixed {
                    scored += 1;
                    let right = (got == FREE && c == Truth::Seen)
                        || (got == OCCUPIED && c == Truth::Blocked);
                    wrong += usize::from(!right);
                }
            }
        }
        (floor, known, scored, wrong)
    }

    fn true_frame(s: &Scene) -> GroundFrame {
        let (n, d) = s.floor_plane_camera();
        GroundFrame::from_plane(&Plane { normal: n, d }, 1.0, PlaneSource::FittedMetric).unwrap()
    }

    #[test]
    fn cells_of_a_rendered_scene_are_free_occupied_or_unseen() {
        for seed in 0..4 {
            let params = SceneParams {
                width: 320,
                height: 240,
                seed,
                ..Default::default()
            };
            let s = render(&params);
            let p = GridParams::default();
            let frame = true_frame(&s);
            for depth in [Some(&s.depth_exact), None] {
                let g = project_mask(&s.free, &s.intrinsics, &frame, depth, &p).unwrap();
                assert_eq!((g.columns, g.rows), (100, 80));
                // The true plane and the true mask: the seen floor is known, known cells right.
                let (floor, known, scored, wrong) = score(&s, &params, &g);
                assert!(floor > 500, "seed {seed}: {floor} floor cells in view");
                assert!(
                    known as f64 >= 0.99 * floor as f64,
                    "seed {seed}: {known} of {floor} known"
                );
                assert!(
                    wrong as f64 <= 0.01 * scored as f64,
                    "seed {seed}: {wrong} of {scored} wrong"
                );
                let (free, occupied, unknown) = g.counts();
                assert!(
                    free > 500 && occupied > 20 && unknown > 500,
                    "seed {seed}: {free}/{occupied}/{unknown}"
                );
                // Right under the camera and far to the side are outside a 60° view.
                assert_eq!(g.at(0.05, 0.0), Some(UNKNOWN), "seed {seed}");
                assert_eq!(g.at(0.3, 1.9), Some(UNKNOWN), "seed {seed}");
            }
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
            let scene_params = SceneParams {
                width: 320,
                height: 240,
                seed,
                ..Default::default()
            };
            let (floor, known, scored, wrong) = score(&s, &scene_params, &g);
            assert!(
                known as f64 >= 0.97 * floor as f64,
                "seed {seed}: {known} of {floor}"
            );
            assert!(
                wrong as f64 <= 0.03 * scored as f64,
                "seed {seed}: {wrong} of {scored}"
            );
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
            let (floor, known, scored, wrong) = score(&s, &scene_params, &g);
            assert!(
                known as f64 >= 0.97 * floor as f64,
                "seed {seed}: {known} of {floor}"
            );
            assert!(
                wrong as f64 <= 0.03 * scored as f64,
                "seed {seed}: {wrong} of {scored}"
            );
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

    /// A level camera 1 m above the floor, `64 s × 48 s` pixels, 90° horizontal field of view:
    /// the upper edge of row `k` (at `k − 0.5`) meets the floor `32 s / (k − 24 s)` metres ahead.
    fn level(s: usize) -> (GroundFrame, Intrinsics) {
        let frame = GroundFrame::from_mount(&CameraMount {
            height_m: 1.0,
            pitch_down_deg: 0.0,
        })
        .unwrap();
        (frame, Intrinsics::from_hfov(64 * s, 48 * s, 90.0))
    }

    /// Free below row `first_free` of a `64 s × 48 s` image.
    fn lower_rows_free(s: usize, first_free: usize) -> Mask {
        let mut m = Mask::new(64 * s, 48 * s);
        for v in first_free..48 * s {
            for u in 0..64 * s {
                m.set(u, v, true);
            }
        }
        m
    }

    /// The cells of the row at `y = 0` along `x`.
    fn centre_row(g: &GroundGrid) -> Vec<i8> {
        let j = g.index(0.0, 0.0).unwrap().1;
        (0..g.columns).map(|i| g.cells[j * g.columns + i]).collect()
    }

    #[test]
    fn a_free_region_ends_at_an_obstacle_foot_and_unseen_cells_stay_unknown() {
        // 640 × 480: a pixel is narrower than a cell everywhere in the grid.
        let (s, (w, h)) = (10, (640, 480));
        let (frame, k) = level(s);
        // 0.15 m cells: the floor's far end (row 320's upper edge, 4 m) is inside cell 26
        // ([3.90, 4.05)).
        let p = GridParams {
            resolution_m: 0.15,
            length_m: 6.0,
            width_m: 4.0,
            ..Default::default()
        };
        let mask = lower_rows_free(s, 320);
        let floor_depth = |v: usize| 320.0 / (v as f32 + 0.5 - 240.0);
        let expect = |foot: i8| -> Vec<i8> {
            (0..40)
                .map(|i| match i {
                    // The bottom row's lower edge meets the floor 320/240 = 1.33 m ahead.
                    0..=7 => UNKNOWN,
                    8..=25 => FREE,
                    26 => foot,
                    _ => UNKNOWN,
                })
                .collect()
        };
        // No depth: the free region's far edge is an obstacle's foot; behind it, unknown
        // (the old rule made every cell behind it occupied).
        let g = project_mask(&mask, &k, &frame, None, &p).unwrap();
        assert_eq!(centre_row(&g), expect(OCCUPIED));
        // Depth of a wall 4 m ahead above the floor: the same (the wall stands there; the old
        // rule made the cells up to 4.7 m occupied, and unknown beyond).
        let mut wall = DepthMap::filled(w, h, 4.0, DepthScale::Metric);
        for v in 320..h {
            wall.as_mut_slice()[v * w..(v + 1) * w].fill(floor_depth(v));
        }
        let g = project_mask(&mask, &k, &frame, Some(&wall), &p).unwrap();
        assert_eq!(centre_row(&g), expect(OCCUPIED));
        // Something 2 m ahead hides the floor's end (a table top): no foot, nothing behind it.
        let mut near = wall.clone();
        near.as_mut_slice()[..320 * w].fill(2.0);
        let g = project_mask(&mask, &k, &frame, Some(&near), &p).unwrap();
        assert_eq!(centre_row(&g), expect(FREE));
        // A not-free patch lying on the floor beyond (depth of the floor itself) is occupied.
        let mut flat = wall.clone();
        for v in 245..320 {
            flat.as_mut_slice()[v * w..(v + 1) * w].fill(floor_depth(v));
        }
        let g = project_mask(&mask, &k, &frame, Some(&flat), &p).unwrap();
        let row = centre_row(&g);
        assert_eq!(&row[..27], &expect(OCCUPIED)[..27]);
        assert!(row[27..].iter().all(|&c| c == OCCUPIED), "{row:?}");
    }

    #[test]
    fn every_free_pixel_far_away_marks_its_cell_free() {
        let (frame, k) = level(1);
        // 0.25 m cells out to 12 m: beyond about 8 m a cell is wider than a pixel's footprint
        // (x / 32 m across), so a cell centre's own pixel is often another one.
        let p = GridParams {
            resolution_m: 0.25,
            length_m: 12.0,
            width_m: 8.0,
            ..Default::default()
        };
        // Isolated free pixels, each with not-free neighbours.
        let mut mask = Mask::new(64, 48);
        let mut pixels = Vec::new();
        for v in (26..40).step_by(2) {
            for u in (1..63).step_by(3) {
                mask.set(u, v, true);
                pixels.push((u, v));
            }
        }
        // Depth of something near everywhere else: no feet, only the free pixels speak.
        let near = DepthMap::filled(64, 48, 0.5, DepthScale::Metric);
        let g = project_mask(&mask, &k, &frame, Some(&near), &p).unwrap();
        let (mut inside, mut old_rule_misses) = (0, 0);
        for &(u, v) in &pixels {
            let r = k.back_project(u as f32, v as f32, 1.0);
            let t = 1.0 / r[1];
            let q = frame.from_camera([r[0] * t, r[1] * t, t]);
            let Some((i, j)) = g.index(q[0], q[1]) else {
                continue;
            };
            inside += 1;
            assert_eq!(
                g.cells[j * g.columns + i],
                FREE,
                "pixel ({u}, {v}) at {q:?}"
            );
            // What the cell centre's pixel is (the old rule's only sample).
            let x = g.corner[0] + (i as f32 + 0.5) * p.resolution_m;
            let y = g.corner[1] + (j as f32 + 0.5) * p.resolution_m;
            let (cu, cv) = k.project(frame.to_camera(x, y)).unwrap();
            if !mask.get(cu.round() as usize, cv.round() as usize) {
                old_rule_misses += 1;
            }
        }
        assert!(inside > 100, "{inside} pixels inside the grid");
        assert!(
            old_rule_misses > inside / 4,
            "{old_rule_misses} of {inside}: the test would not tell the rules apart"
        );
        // Nothing else is free: every free cell holds a free pixel's footprint.
        let (free, occupied, _) = g.counts();
        assert_eq!(occupied, 0);
        assert!(free <= 4 * inside, "{free} free cells for {inside} pixels");
    }

    #[test]
    fn a_shifted_frame_shifts_the_cells() {
        // A frame whose origin is 0.5 m ahead of the camera's foot (as a robot base frame may
        // be): its grid is the foot frame's, 10 cells on.
        let s = render(&SceneParams {
            width: 320,
            height: 240,
            seed: 3,
            ..Default::default()
        });
        let a = true_frame(&s);
        let b = GroundFrame {
            origin: a.to_camera(0.5, 0.0),
            ..a
        };
        let p = GridParams::default();
        let ga = project_mask(&s.free, &s.intrinsics, &a, Some(&s.depth_exact), &p).unwrap();
        let gb = project_mask(&s.free, &s.intrinsics, &b, Some(&s.depth_exact), &p).unwrap();
        let (mut same, mut n) = (0, 0);
        for j in 0..ga.rows {
            for i in 0..ga.columns - 10 {
                n += 1;
                same +=
                    usize::from(gb.cells[j * gb.columns + i] == ga.cells[j * ga.columns + i + 10]);
            }
        }
        assert!(same as f64 >= 0.995 * n as f64, "{same} of {n} cells agree");
        assert!(gb.counts().0 > 500);
    }

    #[test]
    fn bad_input_gives_an_unknown_grid_not_a_panic() {
        let (frame, k) = level(1);
        let p = GridParams {
            resolution_m: 0.1,
            ..Default::default()
        };
        let mask = lower_rows_free(1, 30);
        let all_unknown = |g: GroundGrid| g.cells.iter().all(|&c| c == UNKNOWN);
        // An empty mask.
        assert!(all_unknown(
            project_mask(&Mask::new(0, 0), &k, &frame, None, &p).unwrap()
        ));
        // Degenerate intrinsics.
        for bad in [
            Intrinsics { fx_px: 0.0, ..k },
            Intrinsics {
                fy_px: f32::NAN,
                ..k
            },
            Intrinsics {
                cx_px: f32::INFINITY,
                ..k
            },
        ] {
            assert!(all_unknown(
                project_mask(&mask, &bad, &frame, None, &p).unwrap()
            ));
        }
        // Degenerate frames: the camera on or below the plane, non-finite axes.
        for bad in [
            GroundFrame {
                origin: [0.0; 3],
                ..frame
            },
            GroundFrame {
                origin: [0.0, -1.0, 0.0],
                ..frame
            },
            GroundFrame {
                z: [f32::NAN; 3],
                ..frame
            },
            GroundFrame {
                x: [f32::NAN; 3],
                ..frame
            },
        ] {
            let g = project_mask(&mask, &k, &bad, None, &p).unwrap();
            assert!(g
                .cells
                .iter()
                .all(|&c| [FREE, OCCUPIED, UNKNOWN].contains(&c)));
        }
        // Depth of another size, with holes and garbage; a relative map.
        let mut d = DepthMap::filled(7, 5, 3.0, DepthScale::Relative);
        d.as_mut_slice()[0] = f32::NAN;
        d.as_mut_slice()[1] = -1.0;
        d.as_mut_slice()[2] = f32::INFINITY;
        let g = project_mask(&mask, &k, &frame, Some(&d), &p).unwrap();
        assert!(g.counts().0 > 0);
        let empty = DepthMap::filled(0, 0, 1.0, DepthScale::Metric);
        assert!(project_mask(&mask, &k, &frame, Some(&empty), &p).is_ok());
        // A frame with a non-finite depth scale.
        let g = project_mask(
            &mask,
            &k,
            &GroundFrame {
                metres_per_depth_unit: f32::NAN,
                ..frame
            },
            Some(&d),
            &p,
        )
        .unwrap();
        assert!(g.counts().0 > 0);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        #[test]
        fn any_geometry_gives_valid_cells(
            w in 0usize..40, h in 0usize..30, seed in proptest::prelude::any::<u64>(),
            f in -100f32..400.0, cx in -50f32..90.0, cy in -50f32..90.0,
            height in -1f32..3.0, pitch in -120f32..120.0,
            res in 0.02f32..1.0, length in 0.1f32..20.0, width in 0.1f32..20.0,
            with_depth in proptest::prelude::any::<bool>(), z in -1f32..20.0,
        ) {
            let mut rng = crate::rng::Rng::new(seed);
            let data: Vec<bool> = (0..w * h).map(|_| rng.f32() < 0.5).collect();
            let mask = Mask::from_raw(w, h, data).unwrap_or_else(|_| Mask::new(w, h));
            let k = Intrinsics { fx_px: f, fy_px: f, cx_px: cx, cy_px: cy };
            let p = GridParams { resolution_m: res, length_m: length, width_m: width, ..Default::default() };
            let depth = DepthMap::filled(w.max(1) / 2 + 1, h / 3 + 1, z, DepthScale::Metric);
            if let Some(frame) = GroundFrame::from_mount(&CameraMount { height_m: height, pitch_down_deg: pitch }) {
                if let Ok(g) = project_mask(&mask, &k, &frame, with_depth.then_some(&depth), &p) {
                    proptest::prop_assert_eq!(g.cells.len(), g.columns * g.rows);
                    proptest::prop_assert!(g.cells.iter().all(|&c| [FREE, OCCUPIED, UNKNOWN].contains(&c)));
                }
            }
        }
    }
}
