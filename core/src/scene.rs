//! Procedural indoor RGB-D scenes seen from robot height: the repository's own test fixtures.
//!
//! [`render`] casts one ray through every pixel centre against a floor, a ceiling, walls (a
//! corridor or a room) and a few boxes, cupboards and tables standing on the floor, and returns
//! RGB, metric depth (optionally with Kinect-like noise) and the *exact* free-space mask: `true`
//! where the first hit of the pixel's ray is the floor. Output is a pure function of
//! [`SceneParams`]: the same parameters give identical bytes (on one platform; `sin`/`exp` come
//! from the platform's libm, so another libm may differ in the last bit).
//!
//! Frames: the world has `x` lateral, `y` up (floor at `y = 0`) and `z` along the corridor /
//! into the room. The camera frame is the one of [`Intrinsics::back_project`] (x right, y down,
//! z forward); depth is the camera `z` of the hit point, not the ray length.
//!
//! ```
//! use freespace_core::scene::{render, SceneKind, SceneParams};
//! let s = render(&SceneParams { width: 64, height: 48, seed: 7, kind: SceneKind::Room,
//!     ..SceneParams::default() });
//! assert!(s.free.count() > 0);
//! let p = s.intrinsics.back_project(32.0, 47.0, s.depth_exact.get(32, 47));
//! assert!(!s.free.get(32, 47) || s.height_above_floor(p).abs() < 1e-3);
//! ```

use crate::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use crate::rng::Rng;
use std::ops::{Add, Mul, Sub};

/// Largest accepted image side; larger requests are clamped so buffers cannot overflow.
pub const MAX_SIDE: usize = 8192;
/// Kinect-like maximum range (metres): noisy depth beyond it is always a dropout (`0`).
pub const MAX_RANGE_M: f32 = 10.0;
/// Upper bound on [`SceneParams::max_obstacles`]; more would not fit on the floor anyway.
pub const MAX_OBSTACLES: usize = 16;

/// Which kind of indoor space to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SceneKind {
    /// A corridor: side walls 1.6–3 m apart and an end wall 6–15 m ahead, or an open, dark end
    /// 30–45 m away (about one scene in four).
    #[default]
    Corridor,
    /// A rectangular room with four walls, 4–8 m on each side.
    Room,
}

/// Which floors a scene draws (textures, colours, gloss).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Appearance {
    /// Tiles, wood planks, linoleum and carpet in greys, beiges and browns, matt to half-gloss:
    /// the floors of every fixture and test so far (and common in the photos models are
    /// trained on).
    #[default]
    Standard,
    /// Floors unlike [`Appearance::Standard`]'s: glossy epoxy in saturated colours with painted
    /// lane lines, terrazzo with contrasting chips, large diagonal high-contrast checkers and
    /// studded rubber in bright colours; gloss up to 1 (strong lamp highlights). Walls, doors,
    /// lamps and obstacles are drawn as for `Standard`. A building to adapt to (`core::drive`).
    Unfamiliar,
    /// Floors that look like walls (issue 22; the parking garage's grey concrete): the floor
    /// is drawn with the walls' own material (the same colour and the same two noise scales,
    /// matt to slightly glossy), the walls in concrete greys or the usual wall colours, with no
    /// skirting to mark the seam. Layout, doors, lamps and obstacles as for `Standard`.
    LikeWalls,
}

/// What to render. Every value is accepted: out-of-range or non-finite values are clamped or
/// replaced by their default as documented per field, so [`render`] never panics.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneParams {
    /// Image width in pixels. Default 640 (Kinect resolution). Clamped to `1..=MAX_SIDE`.
    pub width: usize,
    /// Image height in pixels. Default 480 (Kinect resolution). Clamped to `1..=MAX_SIDE`.
    pub height: usize,
    /// Seed of every random choice (layout, colours, lighting, noise). Default 0.
    pub seed: u64,
    /// Corridor or room. Default [`SceneKind::Corridor`], the paper's main setting.
    pub kind: SceneKind,
    /// Camera height above the floor, metres. Default 0.6 (a small service robot). Clamped to
    /// `[0.05, ceiling − 0.1]` (the ceiling is 2.5–3 m); non-finite → default.
    pub camera_height_m: f32,
    /// Downward pitch of the optical axis, degrees. Default 10 (the floor fills the lower half,
    /// as on a robot). Clamped to `[-45, 89]`; non-finite → default.
    pub pitch_down_deg: f32,
    /// Horizontal field of view, degrees. Default 60 (a typical RGB-D camera). Clamped to
    /// `[10, 160]`; non-finite → default.
    pub hfov_deg: f32,
    /// Most obstacles (boxes, cupboards, tables, bins) standing on the floor. Default 4 (a
    /// cluttered but passable corridor). Between `ceil(max/2)` and `max` are attempted; a few may
    /// be dropped when they do not fit. Clamped to [`MAX_OBSTACLES`].
    pub max_obstacles: usize,
    /// Add Kinect-like depth noise, dropouts and RGB sensor noise. Default true (real sensors
    /// are noisy; `false` gives `depth == depth_exact` and clean colours).
    pub sensor_noise: bool,
    /// Vary brightness and colour temperature per scene. Default true (photos differ in
    /// exposure and white balance); `false` gives a neutral, fixed exposure target.
    pub lighting_variation: bool,
    /// Which floors to draw. Default [`Appearance::Standard`] (the same bytes as before the
    /// option existed).
    pub appearance: Appearance,
    /// Add raised horizontal surfaces a robot cannot drive on, whose flat tops a floor
    /// detector can take for floor: a low table or bed (top 0.38–0.55 m) just beyond the floor
    /// strip in front of the camera, a bench (0.40–0.48 m) along a wall and a window sill or
    /// window seat (0.30–0.55 m, 0.22–0.38 m deep) along another, each a solid body standing
    /// on the floor, their tops often in floor colours. Default false (the same bytes as
    /// before the option existed); [`Scene::raised_tops`] gives their tops' pixels.
    pub raised_surfaces: bool,
}

impl Default for SceneParams {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            seed: 0,
            kind: SceneKind::Corridor,
            camera_height_m: 0.6,
            pitch_down_deg: 10.0,
            hfov_deg: 60.0,
            max_obstacles: 4,
            sensor_noise: true,
            lighting_variation: true,
            appearance: Appearance::Standard,
            raised_surfaces: false,
        }
    }
}

/// One rendered frame with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Colour image.
    pub rgb: RgbImage,
    /// Metric depth as a sensor would give it: noisy and quantised to 1 mm when
    /// `sensor_noise`, `0` where the reading dropped out; equal to `depth_exact` otherwise.
    pub depth: DepthMap,
    /// Exact metric depth (camera `z`) of the first hit through every pixel centre; always
    /// finite and positive.
    pub depth_exact: DepthMap,
    /// Ground-truth free space: `true` where the first hit of the pixel-centre ray is the floor.
    pub free: Mask,
    /// Ground-truth obstacles: `true` where the first hit is a box, cupboard, table or bin
    /// (not floor, wall or ceiling).
    pub obstacles: Mask,
    /// Pinhole intrinsics, `Intrinsics::from_hfov(width, height, hfov)` with the clamped fov.
    pub intrinsics: Intrinsics,
    /// Camera height above the floor actually used (after clamping), metres.
    pub camera_height_m: f32,
    /// Downward pitch actually used (after clamping), degrees.
    pub pitch_down_deg: f32,
    /// Kind of space rendered.
    pub kind: SceneKind,
}

impl Scene {
    /// Height above the floor (metres) of a camera-frame point, e.g. from
    /// `intrinsics.back_project`; yaw and lateral offset do not change heights.
    pub fn height_above_floor(&self, p: [f32; 3]) -> f32 {
        let (s, c) = self.pitch_down_deg.to_radians().sin_cos();
        self.camera_height_m - p[1] * c - p[2] * s
    }

    /// The floor plane in the camera frame as `(n, d)` with unit up-normal `n`: a point `p` is
    /// `n·p + d` metres above the floor (so `d` is the camera height).
    pub fn floor_plane_camera(&self) -> ([f32; 3], f32) {
        let (s, c) = self.pitch_down_deg.to_radians().sin_cos();
        ([0.0, -c, -s], self.camera_height_m)
    }

    /// Free pixels whose floor point lies `near_m..=far_m` ahead of the camera (horizontally)
    /// and at most `half_width_m` to its side: a patch in the middle of the floor, where a
    /// semantic prior fooled by a floor that looks like the walls ([`Appearance::LikeWalls`])
    /// can see a hole (issue 22).
    pub fn floor_patch(&self, near_m: f32, far_m: f32, half_width_m: f32) -> Mask {
        let (w, h) = (self.free.width(), self.free.height());
        let (s, c) = self.pitch_down_deg.to_radians().sin_cos();
        let mut m = Mask::new(w, h);
        for y in 0..h {
            for x in 0..w {
                if !self.free.get(x, y) {
                    continue;
                }
                let p = self.intrinsics.back_project(x as f32, y as f32, self.depth_exact.get(x, y));
                let ahead = -s * p[1] + c * p[2];
                if (near_m..=far_m).contains(&ahead) && p[0].abs() <= half_width_m {
                    m.set(x, y, true);
                }
            }
        }
        m
    }

    /// Pixels whose first hit is the flat top of something standing on the floor, at least
    /// `min_height_m` above it: a table, bench, sill or box top seen from above (the raised
    /// surfaces of [`SceneParams::raised_surfaces`], and any table or box below the camera).
    /// An obstacle pixel counts when its exact 3-D point lies at the height of the obstacle
    /// pixels above and below it (within 0.2 mm; on a vertical face one row apart differs by
    /// `depth / fy`), so the outermost row of a top, next to a side face, does not.
    pub fn raised_tops(&self, min_height_m: f32) -> Mask {
        let (w, h) = (self.free.width(), self.free.height());
        let k = &self.intrinsics;
        let height = |x: usize, y: usize| {
            let p = k.back_project(x as f32 + 0.5, y as f32 + 0.5, self.depth_exact.get(x, y));
            self.height_above_floor(p)
        };
        let mut m = Mask::new(w, h);
        for y in 0..h {
            for x in 0..w {
                if !self.obstacles.get(x, y) {
                    continue;
                }
                let hh = height(x, y);
                if hh < min_height_m {
                    continue;
                }
                let rows = [y.checked_sub(1), (y + 1 < h).then_some(y + 1)];
                let near: Vec<f32> =
                    rows.into_iter().flatten().filter(|&yy| self.obstacles.get(x, yy)).map(|yy| height(x, yy)).collect();
                if !near.is_empty() && near.iter().all(|v| (v - hh).abs() < 2e-4) {
                    m.set(x, y, true);
                }
            }
        }
        m
    }
}

// ---------------------------------------------------------------------------------------------
// Small vector maths.

/// A 3-vector (world or camera coordinates, metres).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct V3 {
    x: f32,
    y: f32,
    z: f32,
}

impl V3 {
    const fn new(x: f32, y: f32, z: f32) -> Self {
        Self { x, y, z }
    }
    fn dot(self, o: V3) -> f32 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    fn len(self) -> f32 {
        self.dot(self).sqrt()
    }
    /// Unit vector; the zero vector stays zero instead of becoming NaN.
    fn norm(self) -> V3 {
        let l = self.len();
        if l > 1e-20 {
            self * (1.0 / l)
        } else {
            V3::default()
        }
    }
}

impl Add for V3 {
    type Output = V3;
    fn add(self, o: V3) -> V3 {
        V3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl Sub for V3 {
    type Output = V3;
    fn sub(self, o: V3) -> V3 {
        V3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl Mul<f32> for V3 {
    type Output = V3;
    fn mul(self, s: f32) -> V3 {
        V3::new(self.x * s, self.y * s, self.z * s)
    }
}

type Rgb = [f32; 3];

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}
fn scale(a: Rgb, s: f32) -> Rgb {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

// ---------------------------------------------------------------------------------------------
// Stateless hash noise for textures (position-based, so it does not depend on draw order).

fn hash_u32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

/// Uniform `[0, 1)` from a lattice point and a seed.
fn hash2(ix: i32, iy: i32, seed: u32) -> f32 {
    let h = hash_u32(
        (ix as u32).wrapping_mul(0x8da6_b343)
            ^ (iy as u32).wrapping_mul(0xd816_3841)
            ^ hash_u32(seed),
    );
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// `floor` without a libm call (the baseline x86-64 target has no rounding instruction);
/// exact for `|x| < 2^31`, which covers every texture coordinate here.
#[inline]
fn ffloor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// A smooth stand-in for `exp(-x)`, `x ≥ 0`: `(1 + x/8)^-8`, no libm call (fast and identical
/// on every platform); used for soft shadows and the tone curve, where the exact shape is free.
#[inline]
fn exp_neg(x: f32) -> f32 {
    if x.is_nan() || x >= 64.0 {
        return 0.0;
    }
    let b = 1.0 + x.max(0.0) * 0.125;
    let b2 = b * b;
    let b4 = b2 * b2;
    1.0 / (b4 * b4)
}

/// Smooth value noise in `[0, 1)` with unit lattice spacing.
fn vnoise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (ffloor(x), ffloor(y));
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash2(ix, iy, seed);
    let b = hash2(ix.wrapping_add(1), iy, seed);
    let c = hash2(ix, iy.wrapping_add(1), seed);
    let d = hash2(ix.wrapping_add(1), iy.wrapping_add(1), seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// Weight of a texture detail of size `feature` (m) seen through a pixel of size `fp` (m):
/// fades details out before they alias.
fn detail(fp: f32, feature: f32) -> f32 {
    (1.0 - fp / feature).clamp(0.0, 1.0)
}

/// Approximate pixel coverage of a line of half-width `hw` at distance `d` from the pixel
/// centre, for a pixel of size `fp`; tends to the line's area share when the pixel spans a
/// whole `period`.
fn line_cov(d: f32, hw: f32, fp: f32, period: f32) -> f32 {
    let s = fp.max(1e-6);
    let sharp = ((hw - d) / s + 0.5).clamp(0.0, 1.0);
    let avg = (2.0 * hw / period).min(1.0);
    let k = (s / period).clamp(0.0, 1.0);
    sharp * (1.0 - k) + avg * k
}

/// A cheap approximately normal sample (Irwin–Hall of four 16-bit uniforms, unit variance).
fn fast_normal(rng: &mut Rng) -> f32 {
    irwin_hall16(rng.next_u64())
}

/// Unit-variance, roughly normal value from the four 16-bit lanes of `r`.
#[inline]
fn irwin_hall16(r: u64) -> f32 {
    let s = (r & 0xffff) + ((r >> 16) & 0xffff) + ((r >> 32) & 0xffff) + (r >> 48);
    (s as f32 * (1.0 / 65_536.0) - 2.0) * 1.732_050_8
}

/// Two cheap, roughly normal, unit-variance samples from one draw (Irwin–Hall of four 8-bit
/// uniforms each): plenty for 8-bit pixel noise.
fn fast_normal_pair(rng: &mut Rng) -> (f32, f32) {
    let r = rng.next_u64();
    let lane = |x: u64| {
        let s = (x & 0xff) + ((x >> 8) & 0xff) + ((x >> 16) & 0xff) + ((x >> 24) & 0xff);
        ((s as f32 + 2.0) * (1.0 / 256.0) - 2.0) * 1.732_050_8
    };
    (lane(r), lane(r >> 32))
}

/// Sanitises a float parameter: the default when not finite, otherwise clamped.
fn param(v: f32, default: f32, lo: f32, hi: f32) -> f32 {
    if v.is_finite() {
        v.clamp(lo, hi)
    } else {
        default
    }
}

// ---------------------------------------------------------------------------------------------
// Geometry.

/// A rectangle on the floor, rotated by a yaw: local x axis is `(cos, sin)` in world (x, z),
/// local z axis `(-sin, cos)`.
#[derive(Debug, Clone, Copy)]
struct Rect {
    cx: f32,
    cz: f32,
    hx: f32,
    hz: f32,
    cos: f32,
    sin: f32,
}

impl Rect {
    fn local(&self, x: f32, z: f32) -> (f32, f32) {
        let (dx, dz) = (x - self.cx, z - self.cz);
        (
            dx * self.cos + dz * self.sin,
            -dx * self.sin + dz * self.cos,
        )
    }
    fn corners(&self) -> [(f32, f32); 4] {
        let mut out = [(0.0, 0.0); 4];
        for (i, (sx, sz)) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .enumerate()
        {
            let (lx, lz) = (sx * self.hx, sz * self.hz);
            out[i] = (
                self.cx + lx * self.cos - lz * self.sin,
                self.cz + lx * self.sin + lz * self.cos,
            );
        }
        out
    }
    /// Signed distance (m) from a floor point to the rectangle, negative inside.
    fn sdist(&self, x: f32, z: f32) -> f32 {
        let (lx, lz) = self.local(x, z);
        let (qx, qz) = (lx.abs() - self.hx, lz.abs() - self.hz);
        let out = (qx.max(0.0).powi(2) + qz.max(0.0).powi(2)).sqrt();
        out + qx.max(qz).min(0.0)
    }
    /// Whether two rectangles overlap (separating-axis test), after growing `self` by `margin`.
    fn overlaps(&self, o: &Rect, margin: f32) -> bool {
        let a = Rect {
            hx: self.hx + margin,
            hz: self.hz + margin,
            ..*self
        };
        let axes = [
            (a.cos, a.sin),
            (-a.sin, a.cos),
            (o.cos, o.sin),
            (-o.sin, o.cos),
        ];
        let (ca, cb) = (a.corners(), o.corners());
        for (ax, az) in axes {
            let proj = |c: &[(f32, f32); 4]| {
                c.iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &(x, z)| {
                        let p = x * ax + z * az;
                        (lo.min(p), hi.max(p))
                    })
            };
            let (alo, ahi) = proj(&ca);
            let (blo, bhi) = proj(&cb);
            if ahi < blo || bhi < alo {
                return false;
            }
        }
        true
    }
}

/// A yaw-rotated box standing between heights `y0` and `y1`.
#[derive(Debug, Clone, Copy)]
struct Part {
    r: Rect,
    y0: f32,
    y1: f32,
}

/// Smallest ray parameter accepted for an obstacle hit.
const EPS_T: f32 = 1e-5;

impl Part {
    /// First entry of the ray `o + t d` with `EPS_T < t < t_max`: `(t, face)`, where `face` is
    /// `±1` (local x), `±2` (y) or `±3` (local z) and its sign is the outward normal's.
    fn intersect(&self, o: V3, d: V3, t_max: f32) -> Option<(f32, i8)> {
        let r = &self.r;
        let (lox, loz) = r.local(o.x, o.z);
        let ldx = d.x * r.cos + d.z * r.sin;
        let ldz = -d.x * r.sin + d.z * r.cos;
        let mut tn = f32::NEG_INFINITY;
        let mut tf = t_max;
        let mut face = 0i8;
        for (axis, oo, dd, lo, hi) in [
            (1i8, lox, ldx, -r.hx, r.hx),
            (2, o.y, d.y, self.y0, self.y1),
            (3, loz, ldz, -r.hz, r.hz),
        ] {
            if dd.abs() < 1e-12 {
                if oo < lo || oo > hi {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / dd;
            let (a, b) = ((lo - oo) * inv, (hi - oo) * inv);
            let (near, far, sign) = if a < b { (a, b, -1i8) } else { (b, a, 1i8) };
            if near > tn {
                tn = near;
                face = sign * axis;
            }
            tf = tf.min(far);
            if tn > tf {
                return None;
            }
        }
        (tn > EPS_T && tn < t_max).then_some((tn, face))
    }

    /// World normal of a face code from [`Part::intersect`].
    fn normal(&self, face: i8) -> V3 {
        let s = if face < 0 { -1.0 } else { 1.0 };
        match face.abs() {
            1 => V3::new(self.r.cos * s, 0.0, self.r.sin * s),
            2 => V3::new(0.0, s, 0.0),
            _ => V3::new(-self.r.sin * s, 0.0, self.r.cos * s),
        }
    }
}

/// What an obstacle is; decides its parts and texture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ObsKind {
    Cardboard,
    Cupboard,
    Table,
    Bin,
}

/// Material of one obstacle part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PartMat {
    Body,
    TableTop,
    Leg,
}

/// A piece of furniture: a bounding part for culling plus its solid parts.
#[derive(Debug, Clone)]
struct Obstacle {
    kind: ObsKind,
    bound: Part,
    parts: Vec<(Part, PartMat)>,
    color: Rgb,
    color2: Rgb,
}

/// The room or corridor shell: the inside of an axis-aligned box.
#[derive(Debug, Clone, Copy)]
struct Shell {
    x0: f32,
    x1: f32,
    z0: f32,
    z1: f32,
    ceil: f32,
    /// The far end (`z1`) of an open corridor: rendered as a dark, unlit opening.
    open_end: bool,
}

/// Which surface a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Surf {
    Floor,
    Ceiling,
    /// 0: x = x0, 1: x = x1, 2: z = z0, 3: z = z1.
    Wall(u8),
    /// Obstacle index, part index, face code.
    Obstacle(u16, u8, i8),
}

impl Shell {
    /// Exit of a ray from inside: `(t, surface)`; `t` is finite when `d` is not zero.
    fn exit(&self, o: V3, d: V3) -> (f32, Surf) {
        let mut t = f32::INFINITY;
        let mut s = Surf::Floor;
        if d.y < 0.0 {
            t = -o.y / d.y;
        } else if d.y > 0.0 {
            t = (self.ceil - o.y) / d.y;
            s = Surf::Ceiling;
        }
        if d.x > 0.0 {
            let tx = (self.x1 - o.x) / d.x;
            if tx < t {
                (t, s) = (tx, Surf::Wall(1));
            }
        } else if d.x < 0.0 {
            let tx = (self.x0 - o.x) / d.x;
            if tx < t {
                (t, s) = (tx, Surf::Wall(0));
            }
        }
        if d.z > 0.0 {
            let tz = (self.z1 - o.z) / d.z;
            if tz < t {
                (t, s) = (tz, Surf::Wall(3));
            }
        } else if d.z < 0.0 {
            let tz = (self.z0 - o.z) / d.z;
            if tz < t {
                (t, s) = (tz, Surf::Wall(2));
            }
        }
        (t, s)
    }

    fn contains(&self, x: f32, z: f32, margin: f32) -> bool {
        x > self.x0 + margin && x < self.x1 - margin && z > self.z0 + margin && z < self.z1 - margin
    }

    /// Inward normal of a wall.
    fn wall_normal(w: u8) -> V3 {
        match w {
            0 => V3::new(1.0, 0.0, 0.0),
            1 => V3::new(-1.0, 0.0, 0.0),
            2 => V3::new(0.0, 0.0, 1.0),
            _ => V3::new(0.0, 0.0, -1.0),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Appearance.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FloorKind {
    Tiles,
    Wood,
    Linoleum,
    Carpet,
    /// [`Appearance::Unfamiliar`]: glossy resin with painted lines at constant `v`.
    Epoxy,
    /// [`Appearance::Unfamiliar`]: chips of two contrasting colours in a base.
    Terrazzo,
    /// [`Appearance::Unfamiliar`]: a checkerboard at 45° to the walls.
    Checker,
    /// [`Appearance::Unfamiliar`]: rubber with a square grid of round studs.
    Studs,
    /// [`Appearance::LikeWalls`]: the walls' material (`Look::wall` with its noise).
    WallLike,
}

#[derive(Debug, Clone, Copy)]
struct FloorLook {
    kind: FloorKind,
    c0: Rgb,
    c1: Rgb,
    line_col: Rgb,
    /// Tile size / plank width / carpet tile size, metres.
    size: f32,
    /// Plank length (wood), metres.
    len: f32,
    /// Grout / seam width, metres.
    line_w: f32,
    checker: bool,
    along_x: bool,
    off: (f32, f32),
    gloss: f32,
}

#[derive(Debug, Clone, Copy)]
struct Door {
    wall: u8,
    s0: f32,
    s1: f32,
    top: f32,
    color: Rgb,
    frame: Rgb,
}

#[derive(Debug, Clone)]
struct Look {
    tex: u32,
    floor: FloorLook,
    wall: Rgb,
    skirting: Option<(f32, Rgb)>,
    doors: Vec<Door>,
    ceiling: Rgb,
    lamps: Vec<V3>,
    lamp_half: (f32, f32),
    lamp_i: f32,
    fill_dir: V3,
    fill_i: f32,
    ambient: f32,
    tint: Rgb,
    exposure_target: f32,
}

fn jitter(rng: &mut Rng, c: Rgb, amount: f32) -> Rgb {
    let g = 1.0 + rng.range_f32(-amount, amount);
    let mut out = [0.0; 3];
    for (o, v) in out.iter_mut().zip(c) {
        *o = (v * g * (1.0 + rng.range_f32(-amount, amount) * 0.5)).clamp(0.02, 0.97);
    }
    out
}

/// A jittered colour from a palette.
fn jpick(rng: &mut Rng, palette: &[Rgb], amount: f32) -> Rgb {
    let c = palette
        .get(rng.below(palette.len()))
        .copied()
        .unwrap_or([0.5; 3]);
    jitter(rng, c, amount)
}

const FLOOR_COLOURS: [Rgb; 9] = [
    [0.55, 0.55, 0.52],
    [0.72, 0.66, 0.55],
    [0.55, 0.38, 0.22],
    [0.32, 0.32, 0.34],
    [0.50, 0.58, 0.52],
    [0.45, 0.50, 0.58],
    [0.62, 0.40, 0.30],
    [0.84, 0.84, 0.81],
    [0.66, 0.58, 0.44],
];
const WALL_COLOURS: [Rgb; 7] = [
    [0.88, 0.87, 0.84],
    [0.90, 0.86, 0.76],
    [0.76, 0.77, 0.78],
    [0.74, 0.82, 0.74],
    [0.74, 0.80, 0.88],
    [0.80, 0.74, 0.64],
    [0.93, 0.93, 0.93],
];
/// Walls (and floors) of [`Appearance::LikeWalls`]: bare and painted concrete.
const CONCRETE_COLOURS: [Rgb; 4] = [[0.55, 0.55, 0.53], [0.62, 0.60, 0.56], [0.47, 0.48, 0.49], [0.70, 0.69, 0.66]];
const OBSTACLE_COLOURS: [Rgb; 8] = [
    [0.85, 0.85, 0.83],
    [0.45, 0.45, 0.47],
    [0.55, 0.38, 0.22],
    [0.20, 0.22, 0.25],
    [0.70, 0.62, 0.48],
    [0.35, 0.45, 0.60],
    [0.60, 0.25, 0.22],
    [0.30, 0.50, 0.35],
];
const PLASTIC_COLOURS: [Rgb; 5] = [
    [0.80, 0.15, 0.12],
    [0.15, 0.30, 0.75],
    [0.20, 0.60, 0.25],
    [0.90, 0.75, 0.10],
    [0.35, 0.35, 0.38],
];

impl Look {
    fn floor_albedo(&self, x: f32, z: f32, fp: f32) -> Rgb {
        let f = &self.floor;
        let seed = self.tex;
        let (x, z) = (x + f.off.0, z + f.off.1);
        let (u, v) = if f.along_x { (x, z) } else { (z, x) };
        let mut c = match f.kind {
            FloorKind::Tiles => {
                let (tu, tv) = (u / f.size, v / f.size);
                let (iu, iv) = (ffloor(tu), ffloor(tv));
                let (fu, fv) = (tu - iu, tv - iv);
                let h = hash2(iu as i32, iv as i32, seed ^ 0x11);
                let odd = ((iu as i64).wrapping_add(iv as i64)) & 1 == 1;
                let base = if f.checker && odd { f.c1 } else { f.c0 };
                let base = scale(base, 1.0 + 0.10 * (h - 0.5));
                let d = fu.min(1.0 - fu).min(fv).min(1.0 - fv) * f.size;
                let cov = line_cov(d, f.line_w * 0.5, fp, f.size * 0.5);
                mix(base, f.line_col, cov)
            }
            FloorKind::Wood => {
                let tv = v / f.size;
                let row = ffloor(tv);
                let fv = tv - row;
                let shift = hash2(row as i32, 7, seed ^ 0x22) * f.len;
                let tu = (u + shift) / f.len;
                let col = ffloor(tu);
                let fu = tu - col;
                let h = hash2(col as i32, row as i32, seed ^ 0x33);
                let base = mix(f.c0, f.c1, h);
                let grain = vnoise(u * 2.5, v * 90.0 + row * 13.0, seed ^ 0x44);
                let base = scale(base, 1.0 + 0.22 * (grain - 0.5) * detail(fp, 0.02));
                let d1 = fv.min(1.0 - fv) * f.size;
                let d2 = fu.min(1.0 - fu) * f.len;
                let cov = line_cov(d1, f.line_w * 0.5, fp, f.size).max(line_cov(
                    d2,
                    f.line_w * 0.5,
                    fp,
                    f.len,
                ));
                mix(base, f.line_col, cov)
            }
            FloorKind::Linoleum => {
                let mottle = vnoise(u * 1.3, v * 1.3, seed ^ 0x55);
                let base = scale(f.c0, 1.0 + 0.12 * (mottle - 0.5));
                let w = detail(fp, 0.012);
                let spk = smoothstep(0.68, 0.78, vnoise(u * 110.0, v * 110.0, seed ^ 0x66));
                let base = mix(base, f.c1, spk * w + 0.12 * (1.0 - w));
                let sheet = 2.0;
                let fs = u / sheet - ffloor(u / sheet);
                let d = fs.min(1.0 - fs) * sheet;
                mix(
                    base,
                    f.line_col,
                    0.6 * line_cov(d, f.line_w * 0.5, fp, sheet),
                )
            }
            FloorKind::Carpet => {
                let (tu, tv) = (u / f.size, v / f.size);
                let h = hash2(ffloor(tu) as i32, ffloor(tv) as i32, seed ^ 0x77);
                let fibre = vnoise(u * 160.0, v * 160.0, seed ^ 0x88);
                let blot = vnoise(u * 4.0, v * 4.0, seed ^ 0x99);
                scale(
                    f.c0,
                    1.0 + 0.08 * (h - 0.5)
                        + 0.30 * (fibre - 0.5) * detail(fp, 0.01)
                        + 0.1 * (blot - 0.5),
                )
            }
            FloorKind::Epoxy => {
                let mottle = vnoise(u * 0.7, v * 0.7, seed ^ 0x1a1);
                let base = scale(f.c0, 1.0 + 0.08 * (mottle - 0.5));
                let fs = v / f.len - ffloor(v / f.len);
                let d = fs.min(1.0 - fs) * f.len;
                mix(base, f.line_col, line_cov(d, f.line_w * 0.5, fp, f.len))
            }
            FloorKind::Terrazzo => {
                let w = detail(fp, 0.02);
                let big = vnoise(u * 5.0, v * 5.0, seed ^ 0x1b1);
                let a = smoothstep(0.70, 0.74, vnoise(u * 45.0, v * 45.0, seed ^ 0x1c1));
                let b = smoothstep(0.74, 0.78, vnoise(u * 70.0 + 3.1, v * 70.0, seed ^ 0x1d1));
                let base = scale(f.c0, 1.0 + 0.06 * (big - 0.5));
                let base = mix(base, f.c1, a * w + 0.16 * (1.0 - w));
                mix(base, f.line_col, b * w + 0.10 * (1.0 - w))
            }
            FloorKind::Checker => {
                let r = std::f32::consts::FRAC_1_SQRT_2 / f.size;
                let (p, q) = ((u + v) * r, (u - v) * r);
                let (ip, iq) = (ffloor(p), ffloor(q));
                let (fp_, fq) = (p - ip, q - iq);
                let odd = ((ip as i64).wrapping_add(iq as i64)) & 1 == 1;
                let base = if odd { f.c1 } else { f.c0 };
                // Pixels across an edge, and far pixels spanning many squares, get the mean.
                let d = fp_.min(1.0 - fp_).min(fq).min(1.0 - fq) * f.size;
                let t = (0.5 - d / fp.max(1e-6))
                    .clamp(0.0, 1.0)
                    .max((fp / f.size).clamp(0.0, 1.0));
                mix(base, mix(f.c0, f.c1, 0.5), t * 0.5)
            }
            FloorKind::Studs => {
                let (tu, tv) = (u / f.size, v / f.size);
                let (du, dv) = (tu - ffloor(tu) - 0.5, tv - ffloor(tv) - 0.5);
                let r = (du * du + dv * dv).sqrt() * f.size;
                let cov = line_cov(r, f.size * 0.3, fp, f.size * 0.9);
                mix(f.c0, f.c1, cov)
            }
            // The walls' formula (`wall_albedo`) on floor coordinates; no fine noise on top.
            FloorKind::WallLike => {
                let n1 = vnoise(u * 1.7, v * 1.7, seed);
                let n2 = vnoise(u * 55.0, v * 55.0, seed ^ 0xbb);
                return scale(self.wall, 1.0 + 0.05 * (n1 - 0.5) + 0.06 * (n2 - 0.5) * detail(fp, 0.02));
            }
        };
        let fine = vnoise(x * 37.0, z * 37.0, seed ^ 0xaa);
        c = scale(c, 1.0 + 0.07 * (fine - 0.5) * detail(fp, 0.03));
        c
    }

    fn wall_albedo(&self, wall: u8, s: f32, y: f32, fp: f32) -> Rgb {
        let seed = self.tex ^ (wall as u32 + 1).wrapping_mul(0x0123_4567);
        let n1 = vnoise(s * 1.7, y * 1.7, seed);
        let n2 = vnoise(s * 55.0, y * 55.0, seed ^ 0xbb);
        let mut c = scale(
            self.wall,
            1.0 + 0.05 * (n1 - 0.5) + 0.06 * (n2 - 0.5) * detail(fp, 0.02),
        );
        for d in self.doors.iter().filter(|d| d.wall == wall) {
            if s >= d.s0 && s <= d.s1 && y <= d.top {
                let edge = (s - d.s0).min(d.s1 - s).min(d.top - y);
                c = if edge < 0.06 {
                    d.frame
                } else {
                    let grain = vnoise(s * 8.0, y * 0.8, seed ^ 0xcc);
                    scale(d.color, 1.0 + 0.08 * (grain - 0.5))
                };
                let (hs, hy) = (d.s1 - 0.14, 1.0);
                if (s - hs).abs() < 0.06 && (y - hy).abs() < 0.02 {
                    c = [0.62, 0.62, 0.64];
                }
                return c;
            }
        }
        if let Some((h, col)) = self.skirting {
            if y < h {
                c = col;
            } else {
                let cov = line_cov(y - h, 0.004, fp, 0.5);
                c = mix(c, scale(col, 0.7), cov);
            }
        }
        c
    }

    /// Emissive lamp panel at a ceiling point, if any.
    fn on_lamp(&self, x: f32, z: f32) -> bool {
        self.lamps
            .iter()
            .any(|l| (x - l.x).abs() < self.lamp_half.0 && (z - l.z).abs() < self.lamp_half.1)
    }
}

fn obstacle_albedo(
    tex: u32,
    ob: &Obstacle,
    part: &Part,
    mat: PartMat,
    p: V3,
    face: i8,
    fp: f32,
) -> Rgb {
    let (lx, lz) = part.r.local(p.x, p.z);
    let y = p.y;
    let n = vnoise(lx * 30.0 + lz * 30.0, y * 30.0, tex ^ 0xdd);
    let base = |c: Rgb| scale(c, 1.0 + 0.06 * (n - 0.5) * detail(fp, 0.03));
    match mat {
        PartMat::Leg => base([0.18, 0.18, 0.2]),
        PartMat::TableTop => {
            let g = vnoise(lx * 3.0, lz * 60.0, tex ^ 0xee);
            let c = scale(ob.color, 1.0 + 0.2 * (g - 0.5) * detail(fp, 0.02));
            if face.abs() == 2 {
                c
            } else {
                scale(c, 0.8)
            }
        }
        PartMat::Body => match ob.kind {
            ObsKind::Cardboard => {
                let tape = match face.abs() {
                    2 => lz.abs() < 0.025,
                    3 => lx.abs() < 0.025 && y > part.y1 - 0.08,
                    _ => false,
                };
                if tape {
                    base(ob.color2)
                } else {
                    base(ob.color)
                }
            }
            ObsKind::Cupboard => {
                let mut c = base(ob.color);
                if face == 3 {
                    if y < 0.08 {
                        c = scale(c, 0.55);
                    }
                    let cov = line_cov(lx.abs(), 0.003, fp, part.r.hx);
                    c = mix(c, scale(ob.color, 0.35), cov);
                    let hy = part.y1.min(1.9) * 0.55 + 0.04;
                    if lx.abs() > 0.03 && lx.abs() < 0.05 && (y - hy).abs() < 0.08 {
                        c = ob.color2;
                    }
                }
                c
            }
            ObsKind::Bin | ObsKind::Table => {
                let rim = face.abs() != 2 && y > part.y1 - 0.03;
                if rim {
                    base(scale(ob.color, 0.7))
                } else {
                    base(ob.color)
                }
            }
        },
    }
}

// ---------------------------------------------------------------------------------------------
// Scene construction.

/// Camera pose in the world.
#[derive(Debug, Clone, Copy)]
struct Pose {
    o: V3,
    right: V3,
    down: V3,
    fwd: V3,
    /// Horizontal heading `(x, z)` and lateral `(x, z)` unit vectors.
    head: (f32, f32),
    lat: (f32, f32),
}

impl Pose {
    fn new(x: f32, z: f32, h: f32, pitch: f32, yaw: f32) -> Self {
        let (sp, cp) = pitch.sin_cos();
        let (sy, cy) = yaw.sin_cos();
        let rot = |v: V3| V3::new(v.x * cy + v.z * sy, v.y, -v.x * sy + v.z * cy);
        Self {
            o: V3::new(x, h, z),
            right: rot(V3::new(1.0, 0.0, 0.0)),
            down: rot(V3::new(0.0, -cp, -sp)),
            fwd: rot(V3::new(0.0, -sp, cp)),
            head: (sy, cy),
            lat: (cy, -sy),
        }
    }
    /// World floor point `f` metres ahead and `l` metres to the right of the camera foot.
    fn ground(&self, f: f32, l: f32) -> (f32, f32) {
        (
            self.o.x + f * self.head.0 + l * self.lat.0,
            self.o.z + f * self.head.1 + l * self.lat.1,
        )
    }
}

/// Everything [`render`] needs besides the image size.
struct World {
    shell: Shell,
    pose: Pose,
    obstacles: Vec<Obstacle>,
    look: Look,
}

struct Clamped {
    w: usize,
    h: usize,
    cam_h: f32,
    pitch: f32,
    hfov_deg: f32,
    max_obs: usize,
}

fn build_world(p: &SceneParams, c: &Clamped, k: &Intrinsics, rng: &mut Rng) -> World {
    let mut lay = rng.fork(1);
    let mut app = rng.fork(2);
    let ceil = lay.range_f32(2.5, 3.0);
    let cam_h = c.cam_h.min(ceil - 0.1);

    let (shell, cam_x_max, cam_z, yaw_max) = match p.kind {
        SceneKind::Corridor => {
            let w = lay.range_f32(1.6, 3.0);
            let open = lay.f32() < 0.25;
            let z1 = if open {
                lay.range_f32(30.0, 45.0)
            } else {
                lay.range_f32(6.0, 15.0)
            };
            let shell = Shell {
                x0: -w / 2.0,
                x1: w / 2.0,
                z0: -3.0,
                z1,
                ceil,
                open_end: open,
            };
            (shell, (w / 2.0 - 0.45).max(0.0), 0.0, 15f32.to_radians())
        }
        SceneKind::Room => {
            let (w, d) = (lay.range_f32(4.0, 8.0), lay.range_f32(4.0, 8.0));
            let zc = lay.range_f32(0.4, 0.3 * d);
            let shell = Shell {
                x0: -w / 2.0,
                x1: w / 2.0,
                z0: -zc,
                z1: d - zc,
                ceil,
                open_end: false,
            };
            (shell, (w / 2.0 - 0.6) * 0.7, 0.0, 40f32.to_radians())
        }
    };

    // Distance ahead at which the bottom image row meets the floor (infinite when it looks up).
    let below = c.pitch + (k.cy_px / k.fy_px).atan();
    let d_bottom = if below > 0.02 {
        cam_h / below.tan()
    } else {
        f32::INFINITY
    };
    let d_check = (d_bottom + 0.1).min(3.0);
    let mut pose = Pose::new(0.0, cam_z, cam_h, c.pitch, 0.0);
    for _ in 0..16 {
        let cand = Pose::new(
            lay.range_f32(-cam_x_max, cam_x_max),
            cam_z,
            cam_h,
            c.pitch,
            lay.range_f32(-yaw_max, yaw_max),
        );
        let ok = [(d_check, 0.15), (d_check, -0.15), (-0.2, 0.3), (-0.2, -0.3)]
            .iter()
            .all(|&(f, l)| {
                let (x, z) = cand.ground(f, l);
                shell.contains(x, z, 0.05)
            });
        if ok {
            pose = cand;
            break;
        }
    }

    // Keep-out zone on the floor in front of the camera so the lower image always shows floor.
    let clear_len = (d_bottom + 0.8).clamp(1.2, 3.0);
    let (zx, zz) = pose.ground((clear_len - 0.3) / 2.0, 0.0);
    let clear = Rect {
        cx: zx,
        cz: zz,
        hx: 0.45,
        hz: (clear_len + 0.3) / 2.0,
        cos: pose.lat.0,
        sin: pose.lat.1,
    };

    let mut obstacles = place_obstacles(&shell, &pose, &clear, c, p.kind, &mut lay, &mut app);
    if p.raised_surfaces {
        // From its own generator, after everything else: the other draws keep their values.
        place_raised(&shell, &pose, d_bottom.min(2.5), p.kind, &mut Rng::new(p.seed ^ 0x5a15_be4c), &mut obstacles);
    }
    let look = make_look(p, &shell, &mut app);
    World {
        shell,
        pose,
        obstacles,
        look,
    }
}

/// The raised surfaces of [`SceneParams::raised_surfaces`], added to `out` where they fit
/// (inside the walls, clear of `out` and of the floor strip up to `d_near` metres ahead, where
/// the bottom image rows meet the floor): a low table or bed ahead, a bench and a sill along
/// walls. Solid bodies (shaded as plastic bins: flat colour, darker rim).
fn place_raised(shell: &Shell, pose: &Pose, d_near: f32, kind: SceneKind, r: &mut Rng, out: &mut Vec<Obstacle>) {
    let near_len = d_near + 0.25;
    let (nx, nz) = pose.ground((near_len - 0.3) / 2.0, 0.0);
    let near = Rect { cx: nx, cz: nz, hx: 0.45, hz: (near_len + 0.3) / 2.0, cos: pose.lat.0, sin: pose.lat.1 };
    let walls = match kind {
        SceneKind::Corridor => 2,
        SceneKind::Room => 4,
    };
    // (width, depth, height, colour, against a wall)
    let table = (r.range_f32(0.9, 1.6), r.range_f32(0.5, 0.9), r.range_f32(0.38, 0.55), jpick(r, &FLOOR_COLOURS, 0.06), false);
    let bench = (r.range_f32(1.2, 2.2), r.range_f32(0.35, 0.45), r.range_f32(0.40, 0.48), jitter(r, [0.55, 0.40, 0.25], 0.1), true);
    let sill = (r.range_f32(1.0, 2.5), r.range_f32(0.22, 0.38), r.range_f32(0.30, 0.55), jitter(r, [0.85, 0.83, 0.78], 0.05), true);
    for (w, d, h, color, against_wall) in [table, bench, sill] {
        let mut placed = None;
        for _ in 0..40 {
            let rect = if against_wall {
                let (gx, gz) = pose.ground(r.range_f32(1.0, 5.0), 0.0);
                let (hx, hz) = (w / 2.0, d / 2.0);
                match r.below(walls) {
                    0 => Rect { cx: shell.x0 + hz + 0.01, cz: gz, hx, hz, cos: 0.0, sin: -1.0 },
                    1 => Rect { cx: shell.x1 - hz - 0.01, cz: gz, hx, hz, cos: 0.0, sin: 1.0 },
                    2 => Rect { cx: gx, cz: shell.z0 + hz + 0.01, hx, hz, cos: 1.0, sin: 0.0 },
                    _ => Rect { cx: gx, cz: shell.z1 - hz - 0.01, hx, hz, cos: -1.0, sin: 0.0 },
                }
            } else {
                let f = near_len + d / 2.0 + r.range_f32(0.0, 0.8);
                let (gx, gz) = pose.ground(f, r.range_f32(-0.4, 0.4));
                let yaw = r.range_f32(-0.25, 0.25);
                // The table's long side faces the camera.
                let (s, co) = (yaw.sin(), yaw.cos());
                let (cs, sn) = (co * pose.lat.0 - s * pose.lat.1, co * pose.lat.1 + s * pose.lat.0);
                Rect { cx: gx, cz: gz, hx: w / 2.0, hz: d / 2.0, cos: cs, sin: sn }
            };
            let inside = rect.corners().iter().all(|&(x, z)| shell.contains(x, z, 0.005));
            if inside && !rect.overlaps(&near, 0.0) && out.iter().all(|o| !rect.overlaps(&o.bound.r, 0.08)) {
                placed = Some(rect);
                break;
            }
        }
        let Some(rect) = placed else { continue };
        let bound = Part { r: rect, y0: 0.0, y1: h };
        out.push(Obstacle { kind: ObsKind::Bin, bound, parts: vec![(bound, PartMat::Body)], color, color2: scale(color, 0.7) });
    }
}

fn place_obstacles(
    shell: &Shell,
    pose: &Pose,
    clear: &Rect,
    c: &Clamped,
    kind: SceneKind,
    lay: &mut Rng,
    app: &mut Rng,
) -> Vec<Obstacle> {
    let mut out: Vec<Obstacle> = Vec::new();
    if c.max_obs == 0 {
        return out;
    }
    let lo = c.max_obs.div_ceil(2);
    let n = lo + lay.below(c.max_obs - lo + 1);
    let tan_half = (c.hfov_deg.to_radians() * 0.5).tan().min(6.0);
    for i in 0..n {
        let r = lay.f32();
        let ok = if r < 0.35 {
            ObsKind::Cardboard
        } else if r < 0.6 {
            ObsKind::Cupboard
        } else if r < 0.8 {
            ObsKind::Table
        } else {
            ObsKind::Bin
        };
        let (w, d, h) = match ok {
            ObsKind::Cardboard => (
                lay.range_f32(0.3, 0.8),
                lay.range_f32(0.3, 0.8),
                lay.range_f32(0.25, 0.9),
            ),
            ObsKind::Cupboard => (
                lay.range_f32(0.5, 1.4),
                lay.range_f32(0.35, 0.6),
                lay.range_f32(0.7, 2.0),
            ),
            ObsKind::Table => (
                lay.range_f32(0.7, 1.6),
                lay.range_f32(0.5, 0.9),
                lay.range_f32(0.68, 0.78),
            ),
            ObsKind::Bin => (
                lay.range_f32(0.3, 0.5),
                lay.range_f32(0.3, 0.5),
                lay.range_f32(0.35, 0.7),
            ),
        };
        let against_wall = ok == ObsKind::Cupboard && lay.f32() < 0.6;
        // The first obstacle is kept near, so most scenes show one in the lower image half.
        let f_max = if i == 0 { 3.2 } else { 5.5 };
        let mut placed = None;
        for _ in 0..40 {
            let rect = if against_wall {
                let wall = match kind {
                    SceneKind::Corridor => lay.below(2) as u8,
                    SceneKind::Room => lay.below(4) as u8,
                };
                let (gx, gz) = pose.ground(lay.range_f32(1.0, 6.0), 0.0);
                let (hx, hz) = (w / 2.0, d / 2.0);
                match wall {
                    0 => Rect {
                        cx: shell.x0 + hz + 0.01,
                        cz: gz,
                        hx,
                        hz,
                        cos: 0.0,
                        sin: -1.0,
                    },
                    1 => Rect {
                        cx: shell.x1 - hz - 0.01,
                        cz: gz,
                        hx,
                        hz,
                        cos: 0.0,
                        sin: 1.0,
                    },
                    2 => Rect {
                        cx: gx,
                        cz: shell.z0 + hz + 0.01,
                        hx,
                        hz,
                        cos: 1.0,
                        sin: 0.0,
                    },
                    _ => Rect {
                        cx: gx,
                        cz: shell.z1 - hz - 0.01,
                        hx,
                        hz,
                        cos: -1.0,
                        sin: 0.0,
                    },
                }
            } else {
                let f = lay.range_f32(0.8, f_max);
                let spread = f * tan_half * 0.8 + 0.2;
                let (gx, gz) = pose.ground(f, lay.range_f32(-spread, spread));
                let yaw = if lay.f32() < 0.5 {
                    0.0
                } else {
                    lay.range_f32(-std::f32::consts::FRAC_PI_4, std::f32::consts::FRAC_PI_4)
                };
                let (s, co) = yaw.sin_cos();
                Rect {
                    cx: gx,
                    cz: gz,
                    hx: w / 2.0,
                    hz: d / 2.0,
                    cos: co,
                    sin: s,
                }
            };
            let inside = rect
                .corners()
                .iter()
                .all(|&(x, z)| shell.contains(x, z, 0.005));
            if inside
                && !rect.overlaps(clear, 0.0)
                && out.iter().all(|o| !rect.overlaps(&o.bound.r, 0.08))
            {
                placed = Some(rect);
                break;
            }
        }
        let Some(rect) = placed else { continue };
        out.push(furnish(ok, rect, h, lay, app));
    }
    out
}

/// The obstacle of kind `ok` on footprint `rect`, `h` tall: its parts (a table's top and legs,
/// sizes from `lay`) and colours (from `app`).
fn furnish(ok: ObsKind, rect: Rect, h: f32, lay: &mut Rng, app: &mut Rng) -> Obstacle {
    let bound = Part {
        r: rect,
        y0: 0.0,
        y1: h,
    };
    let (color, color2) = match ok {
        ObsKind::Cardboard => (
            jitter(app, [0.62, 0.46, 0.30], 0.08),
            jitter(app, [0.78, 0.66, 0.46], 0.06),
        ),
        ObsKind::Cupboard => (jpick(app, &OBSTACLE_COLOURS, 0.06), [0.65, 0.65, 0.67]),
        ObsKind::Table => (jpick(app, &OBSTACLE_COLOURS, 0.06), [0.2, 0.2, 0.2]),
        ObsKind::Bin => (jpick(app, &PLASTIC_COLOURS, 0.06), [0.2, 0.2, 0.2]),
    };
    let parts = if ok == ObsKind::Table {
        let thick = lay.range_f32(0.025, 0.05);
        let leg = lay.range_f32(0.035, 0.06) / 2.0;
        let mut parts = vec![(
            Part {
                r: rect,
                y0: h - thick,
                y1: h,
            },
            PartMat::TableTop,
        )];
        let (ix, iz) = (rect.hx - 0.03 - leg, rect.hz - 0.03 - leg);
        for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let (lx, lz) = (sx * ix, sz * iz);
            let r = Rect {
                cx: rect.cx + lx * rect.cos - lz * rect.sin,
                cz: rect.cz + lx * rect.sin + lz * rect.cos,
                hx: leg,
                hz: leg,
                ..rect
            };
            parts.push((
                Part {
                    r,
                    y0: 0.0,
                    y1: h - thick,
                },
                PartMat::Leg,
            ));
        }
        parts
    } else {
        vec![(bound, PartMat::Body)]
    };
    Obstacle {
        kind: ok,
        bound,
        parts,
        color,
        color2,
    }
}

/// Saturated floor colours of [`Appearance::Unfamiliar`] (none of them in `FLOOR_COLOURS`).
const UNFAMILIAR_COLOURS: [Rgb; 8] = [
    [0.15, 0.52, 0.28],
    [0.12, 0.28, 0.68],
    [0.62, 0.14, 0.12],
    [0.82, 0.62, 0.10],
    [0.10, 0.45, 0.50],
    [0.45, 0.20, 0.55],
    [0.07, 0.07, 0.08],
    [0.88, 0.42, 0.12],
];
/// High-contrast pairs for [`FloorKind::Checker`].
const CHECKER_PAIRS: [(Rgb, Rgb); 4] = [
    ([0.06, 0.06, 0.07], [0.92, 0.92, 0.90]),
    ([0.62, 0.12, 0.10], [0.92, 0.88, 0.78]),
    ([0.10, 0.16, 0.42], [0.88, 0.76, 0.18]),
    ([0.10, 0.40, 0.22], [0.94, 0.94, 0.92]),
];

/// A floor of [`Appearance::Unfamiliar`].
fn unfamiliar_floor(app: &mut Rng) -> FloorLook {
    let kind = match app.below(4) {
        0 => FloorKind::Epoxy,
        1 => FloorKind::Terrazzo,
        2 => FloorKind::Checker,
        _ => FloorKind::Studs,
    };
    let mut c0 = jpick(app, &UNFAMILIAR_COLOURS, 0.06);
    let lines: [Rgb; 2] = [[0.95, 0.80, 0.10], [0.95, 0.95, 0.92]];
    let (c1, line_col) = match kind {
        FloorKind::Epoxy => (c0, jpick(app, &lines, 0.03)),
        FloorKind::Terrazzo => (
            jpick(app, &UNFAMILIAR_COLOURS, 0.05),
            jpick(app, &[[0.95, 0.95, 0.92], [0.07, 0.07, 0.08]], 0.03),
        ),
        FloorKind::Checker => {
            let (a, b) = CHECKER_PAIRS[app.below(CHECKER_PAIRS.len())];
            c0 = jitter(app, a, 0.04);
            (jitter(app, b, 0.04), b)
        }
        _ => (scale(c0, 1.3), c0),
    };
    FloorLook {
        kind,
        c0,
        c1,
        line_col,
        size: match kind {
            FloorKind::Checker => app.range_f32(0.35, 0.7),
            FloorKind::Studs => app.range_f32(0.04, 0.07),
            _ => app.range_f32(0.4, 0.6),
        },
        // Epoxy: spacing of the painted lines, metres.
        len: app.range_f32(1.0, 2.2),
        line_w: app.range_f32(0.05, 0.1),
        checker: false,
        along_x: false,
        off: (app.range_f32(0.0, 5.0), app.range_f32(0.0, 5.0)),
        gloss: match kind {
            FloorKind::Epoxy => app.range_f32(0.6, 1.0),
            FloorKind::Studs => app.range_f32(0.05, 0.2),
            _ => app.range_f32(0.3, 0.7),
        },
    }
}

fn make_look(p: &SceneParams, shell: &Shell, app: &mut Rng) -> Look {
    let tex = app.next_u64() as u32;
    let kind = match app.below(4) {
        0 => FloorKind::Tiles,
        1 => FloorKind::Wood,
        2 => FloorKind::Linoleum,
        _ => FloorKind::Carpet,
    };
    let c0 = jpick(app, &FLOOR_COLOURS, 0.08);
    let c1 = match kind {
        FloorKind::Tiles if app.f32() < 0.5 => jpick(app, &FLOOR_COLOURS, 0.05),
        _ => jitter(app, c0, 0.18),
    };
    let line_col = match kind {
        FloorKind::Wood => scale(c0, 0.45),
        _ => {
            let k = app.range_f32(0.6, 1.25);
            jitter(app, scale(c0, k), 0.05)
        }
    };
    let floor = FloorLook {
        kind,
        c0,
        c1,
        line_col,
        size: match kind {
            FloorKind::Tiles => app.range_f32(0.25, 0.6),
            FloorKind::Wood => app.range_f32(0.1, 0.2),
            _ => app.range_f32(0.4, 0.6),
        },
        len: app.range_f32(0.9, 2.0),
        line_w: match kind {
            FloorKind::Tiles => app.range_f32(0.004, 0.012),
            _ => app.range_f32(0.002, 0.004),
        },
        checker: app.f32() < 0.3,
        along_x: app.f32() < 0.5,
        off: (app.range_f32(0.0, 5.0), app.range_f32(0.0, 5.0)),
        gloss: match kind {
            FloorKind::Carpet => 0.0,
            _ => app.range_f32(0.0, 0.5),
        },
    };
    // Drawn after the standard floor, from a fork: `Standard` scenes keep their bytes.
    let floor = match p.appearance {
        Appearance::Standard => floor,
        Appearance::Unfamiliar => unfamiliar_floor(&mut app.fork(0x0f10_0a11)),
        Appearance::LikeWalls => floor,
    };
    // Realism: about one scene in three has walls the colour of the floor.
    let wall = if app.f32() < 0.35 {
        jitter(app, c0, 0.07)
    } else {
        jpick(app, &WALL_COLOURS, 0.04)
    };
    let skirting = (app.f32() < 0.6).then(|| {
        let col = match app.below(3) {
            0 => scale(wall, 0.6),
            1 => jitter(app, c0, 0.05),
            _ => jitter(app, [0.35, 0.28, 0.2], 0.1),
        };
        (app.range_f32(0.06, 0.12), col)
    });
    // Drawn after the standard look, from a fork: `Standard` scenes keep their bytes.
    let (floor, wall, skirting) = match p.appearance {
        Appearance::LikeWalls => {
            let mut f = app.fork(0x0a11_6e57);
            let wall = if f.f32() < 0.6 {
                jpick(&mut f, &CONCRETE_COLOURS, 0.04)
            } else {
                jpick(&mut f, &WALL_COLOURS, 0.04)
            };
            let floor = FloorLook { kind: FloorKind::WallLike, c0: wall, c1: wall, line_col: wall, gloss: f.range_f32(0.0, 0.25), ..floor };
            (floor, wall, None)
        }
        _ => (floor, wall, skirting),
    };
    let door_col = jpick(app, &OBSTACLE_COLOURS, 0.05);
    let frame = jitter(app, scale(door_col, 0.7), 0.05);
    let mut doors = Vec::new();
    let walls: &[u8] = match p.kind {
        SceneKind::Corridor => &[0, 1],
        SceneKind::Room => &[0, 1, 2, 3],
    };
    for &wl in walls {
        let (lo, hi) = if wl < 2 {
            (shell.z0, shell.z1)
        } else {
            (shell.x0, shell.x1)
        };
        let mut s = lo + app.range_f32(0.3, 3.0);
        let hi = hi.min(20.0);
        while s + 1.3 < hi {
            if p.kind == SceneKind::Room && app.f32() < 0.5 {
                break;
            }
            let dw = app.range_f32(0.8, 1.2);
            doors.push(Door {
                wall: wl,
                s0: s,
                s1: s + dw,
                top: app.range_f32(2.0, 2.15),
                color: door_col,
                frame,
            });
            s += dw + app.range_f32(2.0, 6.0);
            if p.kind == SceneKind::Room {
                break;
            }
        }
    }
    let ceiling = jitter(app, [0.9, 0.9, 0.88], 0.03);
    let mut lamps = Vec::new();
    let y = shell.ceil - 0.01;
    match p.kind {
        SceneKind::Corridor => {
            let step = app.range_f32(2.5, 4.0);
            let end = if shell.open_end {
                app.range_f32(12.0, 20.0)
            } else {
                shell.z1 - 0.5
            };
            let mut z = shell.z0 + app.range_f32(0.5, step);
            while z < end && lamps.len() < 16 {
                lamps.push(V3::new(0.0, y, z));
                z += step;
            }
        }
        SceneKind::Room => {
            let (nx, nz) = (1 + app.below(2), 1 + app.below(2));
            for ix in 0..nx {
                for iz in 0..nz {
                    let fx = (ix as f32 + 0.5) / nx as f32;
                    let fz = (iz as f32 + 0.5) / nz as f32;
                    lamps.push(V3::new(
                        shell.x0 + fx * (shell.x1 - shell.x0),
                        y,
                        shell.z0 + fz * (shell.z1 - shell.z0),
                    ));
                }
            }
        }
    }
    let lamp_half = if app.f32() < 0.5 {
        (0.3, 0.3)
    } else {
        (0.15, 0.6)
    };
    let fill_dir = V3::new(
        app.range_f32(-1.0, 1.0),
        app.range_f32(0.3, 0.9),
        app.range_f32(-1.0, 1.0),
    )
    .norm();
    let (lamp_i, fill_i, ambient, tint, exposure_target) = if p.lighting_variation {
        let t = app.range_f32(-1.0, 1.0);
        (
            app.range_f32(3.0, 6.0),
            app.range_f32(0.0, 0.35),
            app.range_f32(0.2, 0.45),
            [1.0 + 0.12 * t, 1.0 + 0.01 * t, 1.0 - 0.15 * t],
            app.range_f32(0.28, 0.6),
        )
    } else {
        (4.5, 0.2, 0.32, [1.0, 1.0, 1.0], 0.42)
    };
    Look {
        tex,
        floor,
        wall,
        skirting,
        doors,
        ceiling,
        lamps,
        lamp_half,
        lamp_i,
        fill_dir,
        fill_i,
        ambient,
        tint,
        exposure_target,
    }
}

// ---------------------------------------------------------------------------------------------
// Rendering.

/// First hit of a ray: depth `t` (camera z when `d` has unit forward component) and surface.
fn trace(world: &World, o: V3, d: V3) -> (f32, Surf) {
    let (mut t, mut surf) = world.shell.exit(o, d);
    for (oi, ob) in world.obstacles.iter().enumerate() {
        if ob.bound.intersect(o, d, t).is_none() {
            continue;
        }
        for (pi, (part, _)) in ob.parts.iter().enumerate() {
            if let Some((tp, face)) = part.intersect(o, d, t) {
                t = tp;
                surf = Surf::Obstacle(oi as u16, pi as u8, face);
            }
        }
    }
    (t, surf)
}

/// Squared range of a ceiling lamp (m²); its light fades smoothly to zero there.
const LAMP_RANGE2: f32 = 64.0;

/// Linear radiance of a hit, before exposure.
fn shade(world: &World, p: V3, d: V3, t: f32, surf: Surf, focal: f32) -> Rgb {
    let look = &world.look;
    let shell = &world.shell;
    let ray_len = t * d.len();
    let view = (d * -1.0).norm();
    let normal = match surf {
        Surf::Floor => V3::new(0.0, 1.0, 0.0),
        Surf::Ceiling => V3::new(0.0, -1.0, 0.0),
        Surf::Wall(w) => Shell::wall_normal(w),
        Surf::Obstacle(oi, pi, face) => world
            .obstacles
            .get(oi as usize)
            .and_then(|o| o.parts.get(pi as usize))
            .map_or(V3::new(0.0, 1.0, 0.0), |(part, _)| part.normal(face)),
    };
    let cos_inc = normal.dot(view).abs().max(0.05);
    let fp = ray_len / focal.max(1e-6) / cos_inc;

    let mut ao = 1.0;
    let mut gloss = 0.0;
    let albedo = match surf {
        Surf::Floor => {
            let dw = (p.x - shell.x0)
                .min(shell.x1 - p.x)
                .min(p.z - shell.z0)
                .min(shell.z1 - p.z);
            ao *= 1.0 - 0.35 * exp_neg(dw / 0.15);
            for ob in &world.obstacles {
                let sd = ob.bound.r.sdist(p.x, p.z);
                let (k, fall) = if ob.kind == ObsKind::Table {
                    (0.45, 0.25)
                } else {
                    (0.55, 0.12)
                };
                ao *= 1.0 - k * exp_neg(sd.max(0.0) / fall);
            }
            gloss = look.floor.gloss;
            look.floor_albedo(p.x, p.z, fp)
        }
        Surf::Ceiling => {
            if look.on_lamp(p.x, p.z) {
                return scale(look.tint, 3.0);
            }
            // Light bounced off the floor and walls: ceilings are not as dark as direct light says.
            ao = 2.2;
            look.ceiling
        }
        Surf::Wall(w) => {
            if w == 3 && shell.open_end {
                return [0.015, 0.015, 0.018];
            }
            ao *= 1.0 - 0.3 * exp_neg(p.y / 0.12);
            let s = if w < 2 { p.z } else { p.x };
            look.wall_albedo(w, s, p.y, fp)
        }
        Surf::Obstacle(oi, pi, face) => match world.obstacles.get(oi as usize) {
            Some(ob) => match ob.parts.get(pi as usize) {
                Some(&(part, mat)) => {
                    if face.abs() != 2 {
                        ao *= 1.0 - 0.3 * exp_neg(p.y / 0.06);
                    }
                    if ob.kind == ObsKind::Cupboard || mat == PartMat::TableTop {
                        gloss = 0.15;
                    }
                    obstacle_albedo(look.tex, ob, &part, mat, p, face, fp)
                }
                None => [0.5; 3],
            },
            None => [0.5; 3],
        },
    };

    let mut diffuse = 0.0;
    let mut spec = 0.0;
    for lamp in &look.lamps {
        let v = *lamp - p;
        let d2 = v.dot(v);
        // Windowed inverse-square falloff: smooth, and lamps beyond the range can be skipped.
        if d2 >= LAMP_RANGE2 {
            continue;
        }
        let window = (1.0 - d2 * (1.0 / LAMP_RANGE2)).powi(2);
        let l = v * (1.0 / d2.sqrt().max(1e-6));
        let ndl = normal.dot(l);
        if ndl <= 0.0 {
            continue;
        }
        let emit = 0.3 + 0.7 * l.y.max(0.0);
        let fall = look.lamp_i * emit * window / (d2 + 0.25);
        diffuse += ndl * fall;
        if gloss > 0.0 {
            let h = (l + view).norm();
            spec += gloss * fall * normal.dot(h).max(0.0).powi(48);
        }
    }
    let fill = look.fill_i * normal.dot(look.fill_dir).max(0.0);
    let light = look.ambient * ao + ao * (diffuse + fill);
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] = albedo[i] * light * look.tint[i] + spec * look.tint[i];
    }
    out
}

/// The parameters as [`render`] uses them.
fn clamped(params: &SceneParams) -> Clamped {
    let def = SceneParams::default();
    Clamped {
        w: params.width.clamp(1, MAX_SIDE),
        h: params.height.clamp(1, MAX_SIDE),
        cam_h: param(params.camera_height_m, def.camera_height_m, 0.05, 2.9),
        pitch: param(params.pitch_down_deg, def.pitch_down_deg, -45.0, 89.0).to_radians(),
        hfov_deg: param(params.hfov_deg, def.hfov_deg, 10.0, 160.0),
        max_obs: params.max_obstacles.min(MAX_OBSTACLES),
    }
}

/// What lies at a point of the floor plane, by the scene's geometry (not by its images).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroundKind {
    /// Open floor inside the walls (also under a table top, between its legs: the floor the
    /// free-space mask shows there).
    Floor,
    /// The footprint of something standing on the floor (a box, cupboard, bin, table leg).
    Obstacle,
    /// Outside the walls (or in them).
    Outside,
}

/// The truth at one floor point: what lies there and whether the camera sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GroundPoint {
    /// What lies there.
    pub kind: GroundKind,
    /// Whether the segment from the camera centre to the point is unobstructed (a line of
    /// sight, whatever the field of view).
    pub visible: bool,
}

/// The truth at floor points `[x, y]` of the camera's ground frame, for the scene that `params`
/// render (the same layout: it is rebuilt from the seed, without rendering): origin at the
/// camera's foot, `x` forward (the optical axis projected onto the floor), `y` to the left,
/// metres — the frame of `grid::GroundFrame::from_plane` on [`Scene::floor_plane_camera`].
/// Non-finite points are `Outside` and not visible.
pub fn ground_truth(params: &SceneParams, points: &[[f32; 2]]) -> Vec<GroundPoint> {
    let c = clamped(params);
    let k = Intrinsics::from_hfov(c.w, c.h, c.hfov_deg);
    let world = build_world(params, &c, &k, &mut Rng::new(params.seed));
    let pose = world.pose;
    points
        .iter()
        .map(|&[f, l]| {
            if !(f.is_finite() && l.is_finite()) {
                return GroundPoint {
                    kind: GroundKind::Outside,
                    visible: false,
                };
            }
            let (x, z) = pose.ground(f, -l);
            let on_floor = |p: &Part| p.y0 <= 0.0 && p.r.sdist(x, z) < 0.0;
            let kind = if !world.shell.contains(x, z, 0.0) {
                GroundKind::Outside
            } else if world
                .obstacles
                .iter()
                .any(|o| o.parts.iter().any(|(p, _)| on_floor(p)))
            {
                GroundKind::Obstacle
            } else {
                GroundKind::Floor
            };
            // The ray from the camera reaches the floor at t = 1 (the point itself).
            let d = V3::new(x, 0.0, z) - pose.o;
            let visible = d.len() > 1e-6 && trace(&world, pose.o, d).0 >= 1.0 - 1e-4;
            GroundPoint { kind, visible }
        })
        .collect()
}

/// Renders one scene. Never panics: see [`SceneParams`] for how inputs are clamped.
pub fn render(params: &SceneParams) -> Scene {
    let c = clamped(params);
    let k = Intrinsics::from_hfov(c.w, c.h, c.hfov_deg);
    let mut rng = Rng::new(params.seed);
    let world = build_world(params, &c, &k, &mut rng);
    let mut noise_rng = rng.fork(3);
    render_world(&world, world.pose, &c, k, params, &mut noise_rng)
}

/// Renders `world` from its camera pose: the body of [`render`], shared with
/// [`Building::render`].
fn render_world(
    world: &World,
    pose: Pose,
    c: &Clamped,
    k: Intrinsics,
    params: &SceneParams,
    noise_rng: &mut Rng,
) -> Scene {
    let (w, h) = (c.w, c.h);

    let n = w * h;
    let mut depth = vec![0f32; n];
    let mut free = vec![false; n];
    let mut obst = vec![false; n];
    let mut rad = vec![[0f32; 3]; n];
    let focal = k.focal_px();
    for v in 0..h {
        let ry = (v as f32 + 0.5 - k.cy_px) / k.fy_px;
        let row = pose.down * ry + pose.fwd;
        for u in 0..w {
            let rx = (u as f32 + 0.5 - k.cx_px) / k.fx_px;
            let d = row + pose.right * rx;
            let (t, surf) = trace(world, pose.o, d);
            let i = v * w + u;
            depth[i] = t;
            free[i] = surf == Surf::Floor;
            obst[i] = matches!(surf, Surf::Obstacle(..));
            rad[i] = shade(world, pose.o + d * t, d, t, surf, focal);
        }
    }

    let rgb = expose(&rad, w, h, &world.look, params.sensor_noise, noise_rng);
    let noisy = if params.sensor_noise {
        noisy_depth(&depth, w, h, world.look.tex, noise_rng)
    } else {
        depth.clone()
    };
    Scene {
        rgb,
        depth: depth_from(w, h, noisy),
        depth_exact: depth_from(w, h, depth),
        free: mask_from(w, h, free),
        obstacles: mask_from(w, h, obst),
        intrinsics: k,
        camera_height_m: pose.o.y,
        pitch_down_deg: c.pitch.to_degrees(),
        kind: params.kind,
    }
}

// ---------------------------------------------------------------------------------------------
// Buildings: one layout seen from many poses (`crate::drive`).

/// What a piece of furniture in a [`Building`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Furniture {
    /// A cardboard box, solid from the floor to its height.
    Box,
    /// A cupboard, solid from the floor to its height (doors on its local +z face).
    Cupboard,
    /// A table: a top at its height on four thin legs (the floor between the legs is free).
    Table,
    /// A plastic bin, solid from the floor to its height.
    Bin,
}

/// A piece of furniture standing on a [`Building`]'s floor, in the world frame of this module
/// (`x` lateral, `z` along the corridor, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// What it is.
    pub kind: Furniture,
    /// Footprint centre, world `x`.
    pub x: f32,
    /// Footprint centre, world `z`.
    pub z: f32,
    /// Footprint side along its local x axis; clamped to `[0.05, 4]`.
    pub width: f32,
    /// Footprint side along its local z axis; clamped to `[0.05, 4]`.
    pub depth: f32,
    /// Height; clamped to `[0.05, ceiling − 0.05]`.
    pub height: f32,
    /// Rotation about the vertical, radians: the local x axis is `(cos, sin)` in world `(x, z)`.
    pub yaw: f32,
}

/// Where a [`Building`]'s camera stands: its foot on the floor (world `x`, `z`) and its yaw
/// (the optical axis points along `(sin yaw, cos yaw)` in world `(x, z)`; 0 looks along `+z`).
/// Height and pitch are the building's [`SceneParams`]'.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct View {
    /// World `x` of the camera's foot, metres.
    pub x: f32,
    /// World `z` of the camera's foot, metres.
    pub z: f32,
    /// Heading, radians.
    pub yaw: f32,
}

/// One fixed layout rendered from any [`View`]: a straight corridor with the given furniture
/// and one look (floor, walls, doors, lamps) drawn from `params.seed` and
/// `params.appearance`; every frame is lit the same way (each is auto-exposed, as a camera
/// does). Frames are what [`render`] gives for a single scene: RGB, noisy and exact depth, the
/// exact free-space and obstacle masks.
pub struct Building {
    world: World,
    c: Clamped,
    k: Intrinsics,
    params: SceneParams,
    kept: Vec<bool>,
}

impl Building {
    /// The corridor `x ∈ [−width/2, width/2]`, `z ∈ [0, length]` (width clamped to `[1, 20]`,
    /// length to `[2, 200]`, non-finite → 2.4 and 30 m; ceiling 2.5–3 m from the seed; lamps
    /// every 2.5–4 m, at most 16; doors painted on the walls within the first 20 m), with the
    /// furniture of `furniture` that fits: a placement with a non-finite value, outside the
    /// walls or overlapping one kept before it is dropped ([`Building::kept`] says which).
    /// `params.kind` is ignored; its size, camera, noise, lighting and appearance are used.
    pub fn corridor(
        params: &SceneParams,
        width_m: f32,
        length_m: f32,
        furniture: &[Placement],
    ) -> Building {
        let params = SceneParams {
            kind: SceneKind::Corridor,
            ..params.clone()
        };
        let mut c = clamped(&params);
        let k = Intrinsics::from_hfov(c.w, c.h, c.hfov_deg);
        let mut rng = Rng::new(params.seed);
        let mut lay = rng.fork(1);
        let mut app = rng.fork(2);
        let ceil = lay.range_f32(2.5, 3.0);
        c.cam_h = c.cam_h.min(ceil - 0.1);
        let w = param(width_m, 2.4, 1.0, 20.0);
        let shell = Shell {
            x0: -w / 2.0,
            x1: w / 2.0,
            z0: 0.0,
            z1: param(length_m, 30.0, 2.0, 200.0),
            ceil,
            open_end: false,
        };
        let mut obstacles: Vec<Obstacle> = Vec::new();
        let mut kept = Vec::with_capacity(furniture.len());
        for f in furniture {
            let finite = [f.x, f.z, f.width, f.depth, f.height, f.yaw]
                .iter()
                .all(|v| v.is_finite());
            let (s, co) = if finite { f.yaw.sin_cos() } else { (0.0, 1.0) };
            let rect = Rect {
                cx: f.x,
                cz: f.z,
                hx: param(f.width, 0.5, 0.05, 4.0) / 2.0,
                hz: param(f.depth, 0.5, 0.05, 4.0) / 2.0,
                cos: co,
                sin: s,
            };
            let fits = finite
                && rect
                    .corners()
                    .iter()
                    .all(|&(x, z)| shell.contains(x, z, 0.005))
                && obstacles.iter().all(|o| !rect.overlaps(&o.bound.r, 0.02));
            kept.push(fits);
            if fits {
                let kind = match f.kind {
                    Furniture::Box => ObsKind::Cardboard,
                    Furniture::Cupboard => ObsKind::Cupboard,
                    Furniture::Table => ObsKind::Table,
                    Furniture::Bin => ObsKind::Bin,
                };
                let h = param(f.height, 0.5, 0.05, ceil - 0.05);
                obstacles.push(furnish(kind, rect, h, &mut lay, &mut app));
            }
        }
        let look = make_look(&params, &shell, &mut app);
        let world = World {
            shell,
            pose: Pose::new(0.0, 0.0, c.cam_h, c.pitch, 0.0),
            obstacles,
            look,
        };
        Building {
            world,
            c,
            k,
            params,
            kept,
        }
    }

    /// For each placement given to [`Building::corridor`], whether it was kept.
    pub fn kept(&self) -> &[bool] {
        &self.kept
    }

    /// Ceiling height, metres.
    pub fn ceiling_m(&self) -> f32 {
        self.world.shell.ceil
    }

    /// Camera height above the floor actually used (clamped below the ceiling), metres.
    pub fn camera_height_m(&self) -> f32 {
        self.c.cam_h
    }

    /// Intrinsics of every frame.
    pub fn intrinsics(&self) -> Intrinsics {
        self.k
    }

    /// The walls: `[x0, x1, z0, z1]`, metres.
    pub fn walls(&self) -> [f32; 4] {
        let s = &self.world.shell;
        [s.x0, s.x1, s.z0, s.z1]
    }

    /// The frame seen from `view`; `noise_seed` seeds its sensor noise (the same view and seed
    /// give the same bytes).
    pub fn render(&self, view: View, noise_seed: u64) -> Scene {
        let finite = |v: f32| if v.is_finite() { v } else { 0.0 };
        let pose = Pose::new(
            finite(view.x),
            finite(view.z),
            self.c.cam_h,
            self.c.pitch,
            finite(view.yaw),
        );
        let mut rng = Rng::new(noise_seed);
        render_world(&self.world, pose, &self.c, self.k, &self.params, &mut rng)
    }

    /// Distance (metres) from the world point `origin` along the direction `dir` (normalised
    /// here) to the first wall, floor, ceiling or furniture surface, as the camera's rays see
    /// them: what a laser at `origin` measures. Infinite when `dir` is zero or not finite; a
    /// ray starting inside a piece of furniture passes through it.
    pub fn distance(&self, origin: [f32; 3], dir: [f32; 3]) -> f32 {
        let d = V3::new(dir[0], dir[1], dir[2]);
        if !(d.x.is_finite() && d.y.is_finite() && d.z.is_finite()) || d.len() < 1e-12 {
            return f32::INFINITY;
        }
        trace(&self.world, V3::new(origin[0], origin[1], origin[2]), d.norm()).0
    }
}

/// A metric depth map from a buffer of `w * h` values, without a fallible constructor.
fn depth_from(w: usize, h: usize, data: Vec<f32>) -> DepthMap {
    let mut m = DepthMap::filled(w, h, 0.0, DepthScale::Metric);
    for (d, s) in m.as_mut_slice().iter_mut().zip(data) {
        *d = s;
    }
    m
}
fn mask_from(w: usize, h: usize, data: Vec<bool>) -> Mask {
    let mut m = Mask::new(w, h);
    for (d, s) in m.as_mut_slice().iter_mut().zip(data) {
        *d = s;
    }
    m
}

/// Auto-exposure, tone curve, vignetting and sensor noise: radiance → 8-bit RGB.
fn expose(rad: &[Rgb], w: usize, h: usize, look: &Look, noise: bool, rng: &mut Rng) -> RgbImage {
    let mean = rad
        .iter()
        .map(|c| (0.3 * c[0] + 0.59 * c[1] + 0.11 * c[2]).min(2.0))
        .sum::<f32>()
        / rad.len().max(1) as f32;
    let gain = look.exposure_target / mean.max(1e-4);
    let mut img = RgbImage::new(w, h);
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let r2max = cx * cx + cy * cy;
    // Tone curve `1 - e^(-1.8x)` scaled so that radiance 1 maps to 80 % white.
    let tone_norm = 255.0 * 0.8 / (1.0 - exp_neg(1.8));
    for (i, (px, c)) in img.as_raw_mut().chunks_exact_mut(3).zip(rad).enumerate() {
        let vig = if noise {
            let (x, y) = ((i % w) as f32 + 0.5 - cx, (i / w) as f32 + 0.5 - cy);
            1.0 - 0.22 * (x * x + y * y) / r2max
        } else {
            1.0
        };
        let (n0, n1) = if noise {
            fast_normal_pair(rng)
        } else {
            (0.0, 0.0)
        };
        let (n2, n3) = if noise {
            fast_normal_pair(rng)
        } else {
            (0.0, 0.0)
        };
        let lum_noise = n0 * 1.5;
        for (ch, chan_noise) in [n1, n2, n3].into_iter().enumerate() {
            let lin = c[ch] * gain * vig;
            let mut v = (1.0 - exp_neg(1.8 * lin)) * tone_norm;
            if noise {
                v += lum_noise + chan_noise * (1.2 + 0.012 * v);
            }
            px[ch] = (v + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
    img
}

/// Kinect-like depth: σ(z) = 0.0012 + 0.0019 (z − 0.4)² Gaussian noise, 1 mm quantisation and
/// clustered dropouts (`0`) at depth edges, far away and in random small blobs.
fn noisy_depth(exact: &[f32], w: usize, h: usize, tex: u32, rng: &mut Rng) -> Vec<f32> {
    let n = w * h;
    // Depth edges: a relative jump of over 4 % to a 4-neighbour.
    let mut edge = vec![false; n];
    for y in 0..h {
        for x in 0..w {
            let z = exact[y * w + x];
            let jump = |xx: usize, yy: usize| (exact[yy * w + xx] - z).abs() > 0.04 * z;
            edge[y * w + x] = (x + 1 < w && jump(x + 1, y)) || (y + 1 < h && jump(x, y + 1));
        }
    }
    // Dilate by a radius that scales with resolution (1 px at 320 wide, 2 px at 640).
    let r = (w / 320).max(1);
    let mut near_edge = vec![false; n];
    for y in 0..h {
        for x in 0..w {
            if !edge[y * w + x] {
                continue;
            }
            for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                    near_edge[yy * w + xx] = true;
                }
            }
        }
    }
    let cells = 48.0 / w.max(1) as f32;
    let mut out = vec![0f32; n];
    for (i, (o, &z)) in out.iter_mut().zip(exact).enumerate() {
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        let blob = vnoise(x * cells, y * cells, tex ^ 0x5151);
        // Small blocky holes (dark or shiny spots), about 3 px at 640 wide.
        let speck = hash2(
            (x * cells * 4.0) as i32,
            (y * cells * 4.0) as i32,
            tex ^ 0x5252,
        );
        let u = rng.f32();
        let far_p = ((z - 6.0) * 0.12 + 0.15).clamp(0.0, 0.9);
        let dropped = z > MAX_RANGE_M
            || (near_edge[i] && blob * 0.6 + u * 0.4 > 0.45)
            || (z > 6.0 && (blob * 0.5 + u * 0.5) < far_p)
            || speck > 0.985;
        if dropped {
            continue;
        }
        let sigma = 0.0012 + 0.0019 * (z - 0.4) * (z - 0.4);
        let zn = ffloor((z + sigma * fast_normal(rng)) * 1000.0 + 0.5) / 1000.0;
        *o = if zn > 0.0 { zn } else { 0.0 };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn small(seed: u64, kind: SceneKind) -> SceneParams {
        SceneParams {
            width: 160,
            height: 120,
            seed,
            kind,
            ..SceneParams::default()
        }
    }

    #[test]
    fn deterministic() {
        for kind in [SceneKind::Corridor, SceneKind::Room] {
            let p = small(42, kind);
            let (a, b) = (render(&p), render(&p));
            assert_eq!(a.rgb.as_raw(), b.rgb.as_raw());
            let bits = |d: &DepthMap| d.as_slice().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.depth), bits(&b.depth));
            assert_eq!(bits(&a.depth_exact), bits(&b.depth_exact));
            assert_eq!(a.free, b.free);
        }
    }

    #[test]
    fn ground_truth_agrees_with_the_rendered_rays() {
        for kind in [SceneKind::Corridor, SceneKind::Room] {
            for seed in 0..3 {
                let p = SceneParams {
                    sensor_noise: false,
                    ..small(seed, kind)
                };
                let s = render(&p);
                let (sp, cp) = s.pitch_down_deg.to_radians().sin_cos();
                let k = s.intrinsics;
                // Each pixel's ray on the floor plane (where it meets it ahead), in the
                // camera's ground frame: x = z cos − y sin, y = −x (camera coordinates).
                let (mut points, mut free, mut seen_floor) = (Vec::new(), Vec::new(), 0);
                for v in 0..s.free.height() {
                    for u in 0..s.free.width() {
                        let r = k.back_project(u as f32, v as f32, 1.0);
                        let down = r[1] * cp + r[2] * sp;
                        if down <= 1e-3 {
                            continue;
                        }
                        let t = s.camera_height_m / down;
                        let q = [r[0] * t, r[1] * t, r[2] * t];
                        points.push([q[2] * cp - q[1] * sp, -q[0]]);
                        free.push(s.free.get(u, v));
                    }
                }
                let truth = ground_truth(&p, &points);
                for ((t, &f), q) in truth.iter().zip(&free).zip(&points) {
                    // A free pixel sees visible floor; any other pixel's floor point is hidden.
                    if f {
                        assert_eq!(
                            *t,
                            GroundPoint {
                                kind: GroundKind::Floor,
                                visible: true
                            },
                            "{kind:?} seed {seed} at {q:?}"
                        );
                        seen_floor += 1;
                    } else {
                        assert!(!t.visible, "{kind:?} seed {seed} at {q:?}: {t:?}");
                    }
                }
                assert!(seen_floor > 1000, "{kind:?} seed {seed}: {seen_floor}");
                assert!(truth.iter().any(|t| t.kind == GroundKind::Outside));
            }
        }
        let t = ground_truth(&small(0, SceneKind::Corridor), &[[f32::NAN, 0.0], [0.0, 0.0]]);
        assert_eq!(t[0].kind, GroundKind::Outside);
        assert!(!t[0].visible);
        assert_eq!(t[1].kind, GroundKind::Floor, "the camera's foot is on the floor");
    }

    #[test]
    fn seeds_differ() {
        let a = render(&small(1, SceneKind::Corridor));
        let b = render(&small(2, SceneKind::Corridor));
        assert_ne!(a.rgb.as_raw(), b.rgb.as_raw());
        assert_ne!(a.depth_exact.as_slice(), b.depth_exact.as_slice());
    }

    #[test]
    fn tiny_and_odd_sizes() {
        for (w, h) in [(1, 1), (3, 200), (200, 3), (0, 0), (2, 1)] {
            for kind in [SceneKind::Corridor, SceneKind::Room] {
                let s = render(&SceneParams {
                    width: w,
                    height: h,
                    seed: 5,
                    kind,
                    ..SceneParams::default()
                });
                let (ew, eh) = (w.max(1), h.max(1));
                assert_eq!((s.rgb.width(), s.rgb.height()), (ew, eh));
                assert_eq!(s.rgb.as_raw().len(), ew * eh * 3);
                assert_eq!(s.depth.as_slice().len(), ew * eh);
                assert_eq!((s.free.width(), s.free.height()), (ew, eh));
                assert!(s
                    .depth_exact
                    .as_slice()
                    .iter()
                    .all(|&z| DepthMap::is_valid(z)));
            }
        }
    }

    #[test]
    fn free_touches_bottom_row_for_default_params() {
        for kind in [SceneKind::Corridor, SceneKind::Room] {
            for seed in 0..20 {
                let s = render(&SceneParams {
                    seed,
                    kind,
                    ..SceneParams::default()
                });
                let (w, h) = (s.free.width(), s.free.height());
                assert!(s
                    .depth_exact
                    .as_slice()
                    .iter()
                    .all(|&z| DepthMap::is_valid(z)));
                assert!(s.free.count() > 0, "seed {seed}: no free space");
                assert!(
                    (0..w).any(|x| s.free.get(x, h - 1)),
                    "seed {seed} {kind:?}: bottom row has no floor"
                );
            }
        }
    }

    /// Checks the geometric ground truth of one scene.
    fn check_geometry(s: &Scene) {
        let k = s.intrinsics;
        let (w, h) = (s.free.width(), s.free.height());
        let mut near_floor_nonfree = 0usize;
        for y in 0..h {
            for x in 0..w {
                let z = s.depth_exact.get(x, y);
                assert!(DepthMap::is_valid(z));
                let p = k.back_project(x as f32, y as f32, z);
                let hgt = s.height_above_floor(p);
                let tol = 1e-3;
                if s.free.get(x, y) {
                    assert!(hgt.abs() < tol, "free pixel ({x},{y}) at height {hgt}");
                    assert!(!s.obstacles.get(x, y));
                } else {
                    assert!(hgt > -tol, "pixel ({x},{y}) below the floor: {hgt}");
                    if hgt.abs() < 1e-3 {
                        near_floor_nonfree += 1;
                    }
                }
            }
        }
        // Walls and boxes touch the floor, so a few pixel centres hit them within a millimetre:
        // at most about one per column along the floor's boundary.
        assert!(
            near_floor_nonfree <= (w * h / 200).max(w),
            "{near_floor_nonfree} non-free pixels on the floor"
        );
    }

    #[test]
    fn free_pixels_are_on_the_floor() {
        for seed in 0..8 {
            for kind in [SceneKind::Corridor, SceneKind::Room] {
                let s = render(&SceneParams {
                    width: 320,
                    height: 240,
                    seed,
                    kind,
                    ..SceneParams::default()
                });
                check_geometry(&s);
            }
        }
    }

    #[test]
    fn noise_off_gives_exact_depth() {
        let p = SceneParams {
            sensor_noise: false,
            ..small(9, SceneKind::Room)
        };
        let s = render(&p);
        assert_eq!(s.depth, s.depth_exact);
    }

    #[test]
    fn noise_is_kinect_like() {
        for seed in 0..4 {
            let s = render(&SceneParams {
                width: 320,
                height: 240,
                seed,
                ..SceneParams::default()
            });
            let (d, e) = (s.depth.as_slice(), s.depth_exact.as_slice());
            let dropped = d.iter().filter(|&&v| v == 0.0).count();
            let frac = dropped as f32 / d.len() as f32;
            assert!(frac > 0.005 && frac < 0.35, "dropout fraction {frac}");
            let near_dropped = d
                .iter()
                .zip(e)
                .filter(|&(&v, &z)| z < 6.0 && v == 0.0)
                .count();
            let near = e.iter().filter(|&&z| z < 6.0).count();
            assert!(
                (near_dropped as f32) < 0.12 * near as f32,
                "too many near dropouts"
            );
            for (&v, &z) in d.iter().zip(e) {
                if v == 0.0 {
                    continue;
                }
                assert!(z <= MAX_RANGE_M);
                let mm = v * 1000.0;
                assert!(
                    (mm - mm.round()).abs() < 1e-6 * mm + 1e-3,
                    "not on a 1 mm grid: {v}"
                );
                let sigma = 0.0012 + 0.0019 * (z - 0.4) * (z - 0.4);
                assert!((v - z).abs() <= 3.5 * sigma + 0.0006, "z {z} noisy {v}");
            }
            assert_ne!(d, e);
        }
    }

    #[test]
    fn obstacles_in_most_seeds() {
        let mut with = 0;
        for seed in 0..20 {
            let s = render(&SceneParams {
                width: 160,
                height: 120,
                seed,
                ..SceneParams::default()
            });
            let lower =
                (60..120).any(|y| (0..160).any(|x| s.obstacles.get(x, y) && !s.free.get(x, y)));
            if lower {
                with += 1;
            }
        }
        assert!(
            with >= 16,
            "only {with}/20 seeds show an obstacle in the lower half"
        );
        let none = render(&SceneParams {
            max_obstacles: 0,
            ..small(3, SceneKind::Room)
        });
        assert_eq!(none.obstacles.count(), 0);
    }

    #[test]
    fn lighting_variation_changes_exposure() {
        let p = small(11, SceneKind::Corridor);
        let a = render(&SceneParams {
            lighting_variation: false,
            sensor_noise: false,
            ..p.clone()
        });
        let b = render(&SceneParams {
            lighting_variation: true,
            sensor_noise: false,
            ..p
        });
        assert_eq!(
            a.depth_exact, b.depth_exact,
            "lighting must not move geometry"
        );
        assert_ne!(a.rgb.as_raw(), b.rgb.as_raw());
    }

    #[test]
    fn appearance_changes_the_floor_not_the_geometry() {
        for seed in 0..6 {
            let p = SceneParams {
                sensor_noise: false,
                ..small(seed, SceneKind::Corridor)
            };
            let a = render(&p);
            let b = render(&SceneParams {
                appearance: Appearance::Unfamiliar,
                ..p
            });
            assert_eq!(a.depth_exact, b.depth_exact);
            assert_eq!(a.free, b.free);
            let floor_rgb = |s: &Scene| {
                let px = s.rgb.as_raw().chunks_exact(3).zip(s.free.as_slice());
                px.filter(|(_, &f)| f).map(|(c, _)| c.to_vec()).collect::<Vec<_>>()
            };
            assert_ne!(floor_rgb(&a), floor_rgb(&b), "seed {seed}");
            check_geometry(&b);
        }
    }

    /// `LikeWalls` keeps the layout and draws the floor in the walls' colour: the floor's mean
    /// chromaticity is within 0.02 of the walls' (points below 2 m that are neither floor nor
    /// obstacle: walls and doors, no ceiling), which `Standard` floors rarely are.
    #[test]
    fn like_walls_floors_take_the_walls_colour() {
        let chroma = |s: &Scene, floor: bool| {
            let (w, h) = (s.rgb.width(), s.rgb.height());
            let mut acc = [0f64; 3];
            for y in 0..h {
                for x in 0..w {
                    if s.free.get(x, y) != floor || s.obstacles.get(x, y) {
                        continue;
                    }
                    let p = s.intrinsics.back_project(x as f32, y as f32, s.depth_exact.get(x, y));
                    if s.height_above_floor(p) > 2.0 {
                        continue;
                    }
                    let c = s.rgb.get(x, y);
                    let sum = (c[0] as f64 + c[1] as f64 + c[2] as f64).max(1.0);
                    acc[0] += c[0] as f64 / sum;
                    acc[1] += c[1] as f64 / sum;
                    acc[2] += 1.0;
                }
            }
            [acc[0] / acc[2].max(1.0), acc[1] / acc[2].max(1.0)]
        };
        let dist = |s: &Scene| {
            let (f, wl) = (chroma(s, true), chroma(s, false));
            (f[0] - wl[0]).abs().max((f[1] - wl[1]).abs())
        };
        let (mut alike, mut standard_far) = (0, 0);
        for seed in 0..8 {
            let p = SceneParams { sensor_noise: false, ..small(seed, SceneKind::Room) };
            let a = render(&p);
            let b = render(&SceneParams { appearance: Appearance::LikeWalls, ..p });
            assert_eq!(a.depth_exact, b.depth_exact);
            assert_eq!(a.free, b.free);
            check_geometry(&b);
            alike += usize::from(dist(&b) < 0.02);
            standard_far += usize::from(dist(&a) >= 0.02);
            println!("seed {seed}: floor-wall chromaticity {:.4} standard, {:.4} like walls", dist(&a), dist(&b));
        }
        assert!(alike >= 7, "{alike} of 8 LikeWalls scenes have floors the walls' colour");
        assert!(standard_far >= 4, "only {standard_far} of 8 standard scenes differ");
    }

    #[test]
    fn building_frames_are_exact_and_distances_hit_the_layout() {
        let p = SceneParams {
            width: 160,
            height: 120,
            seed: 4,
            appearance: Appearance::Unfamiliar,
            ..SceneParams::default()
        };
        let bx = Placement {
            kind: Furniture::Box,
            x: 0.3,
            z: 4.0,
            width: 0.6,
            depth: 0.5,
            height: 0.8,
            yaw: 0.0,
        };
        let outside = Placement { x: 5.0, ..bx };
        let overlapping = Placement { x: 0.4, ..bx };
        let nan = Placement { yaw: f32::NAN, z: 9.0, ..bx };
        let b = Building::corridor(&p, 2.6, 20.0, &[bx, outside, overlapping, nan]);
        assert_eq!(b.kept(), &[true, false, false, false]);
        assert_eq!(b.walls(), [-1.3, 1.3, 0.0, 20.0]);
        for (i, z) in [1.0f32, 6.0, 12.0].into_iter().enumerate() {
            let s = b.render(View { x: -0.2, z, yaw: 0.1 * i as f32 }, 1);
            check_geometry(&s);
            assert!(s.free.count() > 0);
            assert_eq!(b.render(View { x: -0.2, z, yaw: 0.1 * i as f32 }, 1), s);
        }
        let near = b.render(View { x: 0.3, z: 2.0, yaw: 0.0 }, 1);
        assert!(near.obstacles.count() > 0, "the box is in view");
        let close = |a: f32, e: f32| (a - e).abs() < 1e-4;
        assert!(close(b.distance([0.3, 0.2, 1.0], [0.0, 0.0, 1.0]), 2.75));
        assert!(close(b.distance([0.3, 1.0, 1.0], [0.0, 0.0, 2.0]), 19.0), "over the box");
        assert!(close(b.distance([0.0, 0.2, 1.0], [1.0, 0.0, 0.0]), 1.3));
        assert!(close(b.distance([0.0, 0.2, 1.0], [0.0, -1.0, 0.0]), 0.2));
        assert_eq!(b.distance([0.0, 0.2, 1.0], [0.0, 0.0, 0.0]), f32::INFINITY);
        assert_eq!(b.distance([0.0, 0.2, 1.0], [f32::NAN, 0.0, 1.0]), f32::INFINITY);
    }

    #[test]
    fn intrinsics_match_fov() {
        let s = render(&SceneParams {
            hfov_deg: 75.0,
            ..small(0, SceneKind::Corridor)
        });
        // Compared with a tolerance: the compiler may constant-fold `tan` in the test.
        let close = |a: Intrinsics, b: Intrinsics| {
            (a.fx_px - b.fx_px).abs() < 1e-3 && a.cx_px == b.cx_px && a.cy_px == b.cy_px
        };
        assert!(close(s.intrinsics, Intrinsics::from_hfov(160, 120, 75.0)));
        let odd = render(&SceneParams {
            hfov_deg: f32::NAN,
            pitch_down_deg: 500.0,
            ..small(0, SceneKind::Room)
        });
        assert!(close(odd.intrinsics, Intrinsics::from_hfov(160, 120, 60.0)));
        assert!((odd.pitch_down_deg - 89.0).abs() < 1e-3);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn any_params_render_valid_scenes(
            seed in any::<u64>(),
            room in any::<bool>(),
            w in 1usize..48,
            h in 1usize..48,
            cam_h in -1.0f32..4.0,
            pitch in -90.0f32..120.0,
            hfov in 0.0f32..200.0,
            max_obs in 0usize..40,
            noise in any::<bool>(),
        ) {
            let kind = if room { SceneKind::Room } else { SceneKind::Corridor };
            let p = SceneParams { width: w, height: h, seed, kind, camera_height_m: cam_h,
                pitch_down_deg: pitch, hfov_deg: hfov, max_obstacles: max_obs, sensor_noise: noise,
                lighting_variation: true, ..SceneParams::default() };
            let s = render(&p);
            prop_assert_eq!(s.rgb.as_raw().len(), w * h * 3);
            prop_assert!(s.depth_exact.as_slice().iter().all(|&z| DepthMap::is_valid(z)));
            prop_assert!(s.depth.as_slice().iter().all(|&z| z == 0.0 || DepthMap::is_valid(z)));
            check_geometry(&s);
        }
    }

    /// Writes a sample frame to `/tmp/scene_sample.ppm` (plus depth and mask) and prints the
    /// render time at 640×480. Run with `cargo test -p freespace-core scene -- --ignored`.
    #[test]
    #[ignore]
    fn write_sample() {
        let seeds: Vec<u64> = std::env::var("SCENE_SEEDS")
            .ok()
            .map(|s| s.split(',').filter_map(|v| v.parse().ok()).collect())
            .unwrap_or_else(|| vec![1]);
        for (j, &seed) in seeds.iter().enumerate() {
            for (ki, kind) in [SceneKind::Corridor, SceneKind::Room]
                .into_iter()
                .enumerate()
            {
                let p = SceneParams {
                    seed,
                    kind,
                    ..SceneParams::default()
                };
                let t0 = std::time::Instant::now();
                let s = render(&p);
                eprintln!("render {kind:?} seed {seed}: {:?}", t0.elapsed());
                let (w, h) = (s.rgb.width(), s.rgb.height());
                let mut ppm = format!("P6\n{w} {h}\n255\n").into_bytes();
                ppm.extend_from_slice(s.rgb.as_raw());
                let name = if j == 0 && ki == 0 {
                    "/tmp/scene_sample.ppm".to_string()
                } else {
                    format!("/tmp/scene_{seed}_{ki}.ppm")
                };
                std::fs::write(&name, &ppm).ok();
                let mut aux = format!("P6\n{w} {h}\n255\n").into_bytes();
                for (i, &z) in s.depth.as_slice().iter().enumerate() {
                    let g = if z > 0.0 {
                        (255.0 * (1.0 - z / 10.0)).clamp(0.0, 255.0) as u8
                    } else {
                        0
                    };
                    let f = s.free.as_slice()[i];
                    let o = s.obstacles.as_slice()[i];
                    aux.extend_from_slice(&[if o { 255 } else { g }, if f { 255 } else { g }, g]);
                }
                std::fs::write(format!("{name}.aux.ppm"), &aux).ok();
            }
        }
    }
}
