//! A simulated drive: a robot driving back and forth along a corridor of one building, as a
//! time-ordered stream of camera frames, odometry and 2-D laser scans, with the ground truth the
//! paper's loop needs (the exact free-space mask of every frame, and which frames the paper's
//! rules should pick as positives).
//!
//! [`Drive::new`] plans everything from [`DriveParams`] (a pure function of them: the same
//! parameters give the same bytes on one platform); frames are rendered on demand
//! ([`Drive::frame`]), so a long drive needs little memory.
//!
//! **The building** ([`Building::corridor`]): a straight corridor 2.6–3.2 m wide and 30–40 m
//! long (from the seed), floors of [`DriveParams::appearance`] (by default
//! [`Appearance::Unfamiliar`]: floors unlike those of the standard scenes), furniture on the
//! floor: 1–3 boxes or bins standing in a lane, which the robot swerves around, and up to 6
//! cupboards, boxes, bins and tables along the walls.
//!
//! **The motion**: the robot starts standing still for 1 s, then drives passes along the
//! corridor, keeping to a lane 0.4 m right of the centre line (smooth lane changes and swerves,
//! curvature continuous), at a cruise speed of [`DriveParams::cruise_mps`] ±10 % per pass,
//! accelerating and braking at 0.7 m/s²; each pass slows to 0.5–0.8 m/s over 2.5–5 m with
//! probability ½, stops for 1.5–4 s with probability 0.35, ends 1 m before the end wall and
//! turns on the
//! spot to the left (up to 1 rad/s, 1.5 rad/s²) into the next pass. Poses come from the path
//! (integrated at 1 ms), twists from its derivatives, so the odometry's twist integrates to its
//! poses.
//!
//! **Frames** (all in the ROS conventions `freespace-logs` writes): the odometry frame `odom`
//! has `x` along the corridor (world `z` of [`crate::scene`]), `y` to the left (world `−x`),
//! `z` up, its origin on the centre line at the corridor's start wall; `base_link` is the
//! robot's centre on the floor, `x` forward; the camera stands above it at
//! [`DriveParams::camera_height_m`], pitched down by [`DriveParams::pitch_down_deg`]; the laser
//! is at `base_link`'s position, [`DriveParams::laser_height_m`] above the floor, angle 0
//! forward, counter-clockwise positive, −135° to +135° in steps of 0.5° (541 beams), ranges
//! 0.05–25 m, exact (no noise): `+inf` where nothing is within 25 m.
//!
//! **Stamps**: every sample is on a 1 ms grid from [`DRIVE_EPOCH_NS`]: odometry at phase 0,
//! laser at phase 5 ms, camera at phase 15 ms, each at its rate's period rounded to whole ms.
//!
//! **Ground truth of the rules** ([`FrameTruth`]): the paper's conditions checked over the whole
//! window `[t − w/2, t + w/2]` in continuous time (speed at every 1 ms, the laser's frontal
//! sector at every 5 ms), not only at the samples a log holds. A rule applied to the samples
//! (`freespace positives`, `freespace_logs::scan`) agrees with it on every frame marked
//! [`FrameTruth::certain`]; the others are frames whose only violation is shorter than a sample
//! period or lies within a sample period (or the rule's tolerance) of the window's ends, where
//! the samples may miss it.
//!
//! ```
//! use freespace_core::drive::{Drive, DriveParams};
//! let d = Drive::new(&DriveParams { duration_s: 20.0, width: 32, height: 24, ..DriveParams::default() });
//! assert_eq!(d.frame_count(), 100);
//! let f = d.frame(50).unwrap();
//! assert_eq!(f.scene.free.width(), 32);
//! assert!(d.odometry().windows(2).all(|w| w[0].stamp_ns < w[1].stamp_ns));
//! ```

use crate::image::Intrinsics;
use crate::rng::Rng;
use crate::scene::{Appearance, Building, Furniture, Placement, Scene, SceneParams, View};

/// Longest drive, seconds; longer requests are clamped (the plan keeps about 5 bytes per
/// millisecond while it is made).
pub const MAX_DURATION_S: f64 = 1800.0;
/// Stamp of the drive's time 0: 2026-01-01T00:00:00Z, in nanoseconds since the Unix epoch.
pub const DRIVE_EPOCH_NS: i64 = 1_767_225_600_000_000_000;
/// Step of the laser-sector ground truth, ms.
pub const TRUTH_STEP_MS: i64 = 5;

/// Laser: first beam angle, degrees (counter-clockwise from forward).
pub const LASER_ANGLE_MIN_DEG: f32 = -135.0;
/// Laser: angle between beams, degrees.
pub const LASER_INCREMENT_DEG: f32 = 0.5;
/// Laser: number of beams.
pub const LASER_BEAMS: usize = 541;
/// Laser: smallest valid range, metres.
pub const LASER_RANGE_MIN_M: f32 = 0.05;
/// Laser: largest valid range, metres (farther: `+inf`, no return).
pub const LASER_RANGE_MAX_M: f32 = 25.0;

/// Lane offset from the centre line, metres (right of the direction of travel).
const LANE_M: f64 = 0.4;
/// Closest the robot's centre comes to furniture, metres.
const CLEARANCE_M: f64 = 0.35;
/// Acceleration and braking, m/s².
const ACCEL: f64 = 0.7;
/// Turning on the spot: top rate (rad/s) and angular acceleration (rad/s²).
const TURN_RATE: f64 = 1.0;
const TURN_ACCEL: f64 = 1.5;
/// Length of a lane change / a swerve's ramp, metres.
const LANE_CHANGE_M: f64 = 4.0;
const SWERVE_RAMP_M: f64 = 3.0;
/// The robot stops this far from an end wall, metres.
const END_GAP_M: f64 = 1.0;

/// The thresholds of the paper's rules (those of `freespace positives` by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rules {
    /// Every wheel faster than this over the window, m/s. Default 1.0.
    pub speed_mps: f64,
    /// Window centred on the frame, s. Default 2.5.
    pub window_s: f64,
    /// Nothing in the frontal sector closer than this over the window, m. Default 1.2.
    pub min_range_m: f64,
    /// Frontal sector, degrees, counter-clockwise from forward. Default (−30, 30).
    pub sector_deg: (f64, f64),
    /// The rule's time-alignment tolerance, s (only used to say which frames are certain).
    /// Default 0.1.
    pub tolerance_s: f64,
}

impl Default for Rules {
    fn default() -> Self {
        Rules {
            speed_mps: 1.0,
            window_s: 2.5,
            min_range_m: 1.2,
            sector_deg: (-30.0, 30.0),
            tolerance_s: 0.1,
        }
    }
}

/// What to simulate. Every value is accepted: out-of-range or non-finite values are clamped or
/// replaced by their default as documented per field ([`DriveParams::clamped`]), so
/// [`Drive::new`] never panics.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveParams {
    /// Seed of every random choice (building, furniture, look, passes, sensor noise). Default 0.
    pub seed: u64,
    /// Length of the drive, seconds. Default 120. Clamped to `[5, MAX_DURATION_S]`.
    pub duration_s: f64,
    /// Image width, pixels. Default 640. Clamped to `[8, 1920]`.
    pub width: usize,
    /// Image height, pixels. Default 480. Clamped to `[8, 1440]`.
    pub height: usize,
    /// Camera rate, Hz. Default 5 (frames 0.28 m apart at cruise). Clamped to `[0.5, 30]`.
    pub camera_hz: f64,
    /// Odometry rate, Hz. Default 50. Clamped to `[10, 200]`.
    pub odom_hz: f64,
    /// Laser rate, Hz. Default 20. Clamped to `[10, 50]` (the rule's default tolerance needs a
    /// scan at least every 0.2 s).
    pub laser_hz: f64,
    /// Cruise speed, m/s (each pass ±10 %). Default 1.4. Clamped to `[0.3, 2.0]`.
    pub cruise_mps: f64,
    /// Floors of the building. Default [`Appearance::Unfamiliar`].
    pub appearance: Appearance,
    /// Camera sensor noise (RGB noise, Kinect-like depth noise and dropouts). Default true.
    pub sensor_noise: bool,
    /// Camera height above the floor, metres. Default 0.6. Clamped as [`SceneParams`] does.
    pub camera_height_m: f32,
    /// Downward pitch of the camera, degrees. Default 10. Clamped as [`SceneParams`] does.
    pub pitch_down_deg: f32,
    /// Horizontal field of view, degrees. Default 60. Clamped as [`SceneParams`] does.
    pub hfov_deg: f32,
    /// Laser height above the floor, metres. Default 0.2 (below every box, bin and cupboard
    /// top; it sees a table's legs, not its top). Clamped to `[0.05, 0.5]`.
    pub laser_height_m: f32,
    /// The rules the ground truth is computed for. Default: the paper's ([`Rules::default`]).
    /// Non-finite or non-positive values → defaults; the sector is clamped to ±135°.
    pub rules: Rules,
}

impl Default for DriveParams {
    fn default() -> Self {
        DriveParams {
            seed: 0,
            duration_s: 120.0,
            width: 640,
            height: 480,
            camera_hz: 5.0,
            odom_hz: 50.0,
            laser_hz: 20.0,
            cruise_mps: 1.4,
            appearance: Appearance::Unfamiliar,
            sensor_noise: true,
            camera_height_m: 0.6,
            pitch_down_deg: 10.0,
            hfov_deg: 60.0,
            laser_height_m: 0.2,
            rules: Rules::default(),
        }
    }
}

fn fin(v: f64, default: f64, lo: f64, hi: f64) -> f64 {
    if v.is_finite() {
        v.clamp(lo, hi)
    } else {
        default
    }
}

impl DriveParams {
    /// The parameters as [`Drive::new`] uses them (see each field).
    pub fn clamped(&self) -> DriveParams {
        let d = DriveParams::default();
        let r = Rules::default();
        let pos = |v: f64, def: f64| if v.is_finite() && v > 0.0 { v } else { def };
        let (s0, s1) = self.rules.sector_deg;
        let sector = if s0.is_finite() && s1.is_finite() && s0 <= s1 {
            (s0.clamp(-135.0, 135.0), s1.clamp(-135.0, 135.0))
        } else {
            r.sector_deg
        };
        DriveParams {
            seed: self.seed,
            duration_s: fin(self.duration_s, d.duration_s, 5.0, MAX_DURATION_S),
            width: self.width.clamp(8, 1920),
            height: self.height.clamp(8, 1440),
            camera_hz: fin(self.camera_hz, d.camera_hz, 0.5, 30.0),
            odom_hz: fin(self.odom_hz, d.odom_hz, 10.0, 200.0),
            laser_hz: fin(self.laser_hz, d.laser_hz, 10.0, 50.0),
            cruise_mps: fin(self.cruise_mps, d.cruise_mps, 0.3, 2.0),
            appearance: self.appearance,
            sensor_noise: self.sensor_noise,
            camera_height_m: self.camera_height_m,
            pitch_down_deg: self.pitch_down_deg,
            hfov_deg: self.hfov_deg,
            laser_height_m: fin(self.laser_height_m as f64, 0.2, 0.05, 0.5) as f32,
            rules: Rules {
                speed_mps: if self.rules.speed_mps.is_finite() && self.rules.speed_mps >= 0.0 {
                    self.rules.speed_mps
                } else {
                    r.speed_mps
                },
                window_s: fin(pos(self.rules.window_s, r.window_s), r.window_s, 0.01, 60.0),
                min_range_m: if self.rules.min_range_m.is_finite() && self.rules.min_range_m >= 0.0
                {
                    self.rules.min_range_m
                } else {
                    r.min_range_m
                },
                sector_deg: sector,
                tolerance_s: fin(pos(self.rules.tolerance_s, r.tolerance_s), r.tolerance_s, 0.0, 10.0),
            },
        }
    }

    /// The scene parameters every frame is rendered with.
    pub fn scene_params(&self) -> SceneParams {
        let p = self.clamped();
        SceneParams {
            width: p.width,
            height: p.height,
            seed: p.seed,
            camera_height_m: p.camera_height_m,
            pitch_down_deg: p.pitch_down_deg,
            hfov_deg: p.hfov_deg,
            sensor_noise: p.sensor_noise,
            appearance: p.appearance,
            ..SceneParams::default()
        }
    }
}

/// One odometry sample (`nav_msgs/Odometry` of `base_link` in `odom`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odom {
    /// Stamp, ns.
    pub stamp_ns: i64,
    /// Position along the corridor, m.
    pub x: f64,
    /// Position to the left, m.
    pub y: f64,
    /// Heading, rad, counter-clockwise from `odom`'s `x` (continuous: not wrapped).
    pub yaw: f64,
    /// Forward speed, m/s (`twist.linear.x`; never negative).
    pub v: f64,
    /// Turn rate, rad/s, counter-clockwise (`twist.angular.z`).
    pub omega: f64,
}

/// A pose of `base_link` in `odom`: position (m) and heading (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    /// Along the corridor, m.
    pub x: f64,
    /// To the left, m.
    pub y: f64,
    /// Heading, rad (continuous).
    pub yaw: f64,
}

/// One laser scan (`sensor_msgs/LaserScan`, angles and limits as the `LASER_*` constants).
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// Stamp, ns.
    pub stamp_ns: i64,
    /// Pose of the laser (= `base_link`) when it was taken.
    pub pose: Pose2,
    /// Ranges, m, [`LASER_BEAMS`] of them from [`Drive::laser_angle_min`] counter-clockwise:
    /// `+inf` beyond [`LASER_RANGE_MAX_M`].
    pub ranges: Vec<f32>,
}

/// Which of the paper's conditions a frame's window breaks first (the rules' order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TruthRule {
    /// The window reaches past the drive's start or end.
    Coverage,
    /// The speed is at or below the threshold somewhere in the window.
    Speed,
    /// Something is closer than the minimum range in the frontal sector somewhere in the window.
    Obstacle,
}

/// The ground truth of the rules for one frame (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTruth {
    /// The paper's conditions hold over the whole window.
    pub positive: bool,
    /// The first condition broken (`None` when positive).
    pub failed: Option<TruthRule>,
    /// Whether a rule applied to the log's samples must agree: positive, or broken for longer
    /// than a sample period inside the window (or beyond the tolerance past the drive's ends).
    pub certain: bool,
    /// Slowest speed in the window (within the drive), m/s.
    pub min_speed_mps: f64,
    /// Nearest valid range in the frontal sector over the window, m (`None`: nothing seen).
    pub min_front_range_m: Option<f32>,
}

/// One camera frame of the drive.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Index among the drive's frames.
    pub index: usize,
    /// Stamp, ns.
    pub stamp_ns: i64,
    /// Pose of `base_link` (the camera is above it).
    pub pose: Pose2,
    /// The rendered frame: RGB, noisy and exact metric depth, exact free-space mask.
    pub scene: Scene,
    /// What the paper's rules should say about it.
    pub truth: FrameTruth,
}

/// The drive's messages in time order ([`Drive::events`]); ties: odometry, laser, camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// `Drive::odometry()[i]`.
    Odom(usize),
    /// `Drive::scan(i)`.
    Scan(usize),
    /// `Drive::frame(i)`.
    Frame(usize),
}

/// A planned drive (see the module docs).
pub struct Drive {
    params: DriveParams,
    building: Building,
    furniture: Vec<Placement>,
    odom: Vec<Odom>,
    scan_poses: Vec<(i64, Pose2)>,
    frames: Vec<(i64, Pose2, FrameTruth)>,
    /// Scene-frame pose of every frame: (x, z, yaw).
    views: Vec<View>,
}

// ---------------------------------------------------------------------------------------------
// Paths: the lateral position as a function of the corridor coordinate.

/// Quintic smoothstep and its first two derivatives on `[0, 1]` (flat outside).
fn smooth5(s: f64) -> (f64, f64, f64) {
    if s <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if s >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        let s2 = s * s;
        let s3 = s2 * s;
        (
            s3 * (10.0 - 15.0 * s + 6.0 * s2),
            30.0 * s2 * (1.0 - s) * (1.0 - s),
            60.0 * s * (1.0 - s) * (1.0 - 2.0 * s),
        )
    }
}

/// A swerve: lateral offset `delta` held over `[u0 + ramp, u0 + ramp + plateau]` of the pass's
/// progress, with smooth ramps of `ramp` metres on each side.
#[derive(Debug, Clone, Copy)]
struct Swerve {
    u0: f64,
    plateau: f64,
    delta: f64,
}

/// The lateral path of one direction of travel.
#[derive(Debug, Clone)]
struct LanePath {
    /// +1 along +z, −1 along −z.
    dir: f64,
    /// Corridor coordinate where the pass starts (its lane change begins there).
    z_start: f64,
    from: f64,
    to: f64,
    swerves: Vec<Swerve>,
}

impl LanePath {
    /// Progress along the pass, m.
    fn progress(&self, z: f64) -> f64 {
        (z - self.z_start) * self.dir
    }

    /// World `x`, `dx/dz`, `d²x/dz²` at corridor coordinate `z`.
    fn lateral(&self, z: f64) -> (f64, f64, f64) {
        let u = self.progress(z);
        let (s, s1, s2) = smooth5(u / LANE_CHANGE_M);
        let span = self.to - self.from;
        let mut x = self.from + span * s;
        // d/dz = dir · d/du.
        let mut xp = span * s1 / LANE_CHANGE_M * self.dir;
        let mut xpp = span * s2 / (LANE_CHANGE_M * LANE_CHANGE_M);
        for w in &self.swerves {
            let r = SWERVE_RAMP_M;
            let (a, a1, a2) = smooth5((u - w.u0) / r);
            let (b, b1, b2) = smooth5((u - w.u0 - r - w.plateau) / r);
            x += w.delta * (a - b);
            xp += w.delta * (a1 - b1) / r * self.dir;
            xpp += w.delta * (a2 - b2) / (r * r);
        }
        (x, xp, xpp)
    }

    /// Scene yaw of travel at `z` (before unwrapping).
    fn heading(&self, xp: f64) -> f64 {
        if self.dir > 0.0 {
            xp.atan()
        } else {
            std::f64::consts::PI + xp.atan()
        }
    }
}

/// Signed distance from a floor point to a placement's footprint (negative inside).
fn footprint_distance(p: &Placement, x: f64, z: f64) -> f64 {
    let (s, c) = (p.yaw as f64).sin_cos();
    let (dx, dz) = (x - p.x as f64, z - p.z as f64);
    let (lx, lz) = (dx * c + dz * s, -dx * s + dz * c);
    let (qx, qz) = (lx.abs() - p.width as f64 / 2.0, lz.abs() - p.depth as f64 / 2.0);
    let out = (qx.max(0.0).powi(2) + qz.max(0.0).powi(2)).sqrt();
    out + qx.max(qz).min(0.0)
}

/// Closest approach of a path to a placement between two corridor coordinates.
fn path_clearance(path: &LanePath, p: &Placement, z0: f64, z1: f64) -> f64 {
    let (lo, hi) = (z0.min(z1), z0.max(z1));
    let n = ((hi - lo) / 0.02).ceil().max(1.0) as usize;
    (0..=n)
        .map(|i| {
            let z = lo + (hi - lo) * i as f64 / n as f64;
            footprint_distance(p, path.lateral(z).0, z)
        })
        .fold(f64::INFINITY, f64::min)
}

/// One pass's speed events, in progress metres.
#[derive(Debug, Clone)]
struct PassPlan {
    cruise: f64,
    /// (from, to, speed)
    slow: Vec<(f64, f64, f64)>,
    /// (at, wait ms)
    stop: Option<(f64, i64)>,
}

fn pass_plan(rng: &mut Rng, len: f64, cruise: f64) -> PassPlan {
    let cruise = cruise * rng.range_f32(0.9, 1.1) as f64;
    let mut slow = Vec::new();
    for _ in 0..usize::from(rng.f32() < 0.5) {
        let a = rng.range_f32(5.0, (len - 8.0).max(5.5) as f32) as f64;
        let l = rng.range_f32(2.5, 5.0) as f64;
        slow.push((a, a + l, rng.range_f32(0.5, 0.8) as f64));
    }
    let stop = (rng.f32() < 0.35).then(|| {
        (
            rng.range_f32(5.0, (len - 5.0).max(5.5) as f32) as f64,
            (rng.range_f32(1.5, 4.0) * 1000.0) as i64,
        )
    });
    PassPlan { cruise, slow, stop }
}

/// The building's layout: corridor size, the two lane paths and the furniture.
struct Layout {
    width: f64,
    length: f64,
    paths: [LanePath; 2],
    furniture: Vec<Placement>,
}

fn layout(rng: &mut Rng) -> Layout {
    let width = rng.range_f32(2.6, 3.2) as f64;
    let length = rng.range_f32(30.0, 40.0) as f64;
    let (z_lo, z_hi) = (END_GAP_M, length - END_GAP_M);
    let len = z_hi - z_lo;
    let mut paths = [
        LanePath {
            dir: 1.0,
            z_start: z_lo,
            from: -LANE_M,
            to: LANE_M,
            swerves: Vec::new(),
        },
        LanePath {
            dir: -1.0,
            z_start: z_hi,
            from: LANE_M,
            to: -LANE_M,
            swerves: Vec::new(),
        },
    ];
    // Blockers: a box or bin on a lane; that direction swerves around it.
    let mut blockers: Vec<(usize, Placement)> = Vec::new();
    let wanted = 1 + rng.below(3);
    for _ in 0..40 {
        if blockers.len() >= wanted {
            break;
        }
        let d = rng.below(2);
        let path = &paths[d];
        let u = rng.range_f32(8.5, (len - 5.0).max(9.0) as f32) as f64;
        let z = path.z_start + u * path.dir;
        if blockers.iter().any(|(_, b)| (b.z as f64 - z).abs() < 9.5) {
            continue;
        }
        let (hw, hd) = (rng.range_f32(0.18, 0.3), rng.range_f32(0.18, 0.3));
        let kind = if rng.f32() < 0.6 {
            Furniture::Box
        } else {
            Furniture::Bin
        };
        let p = Placement {
            kind,
            x: path.to as f32,
            z: z as f32,
            width: 2.0 * hw,
            depth: 2.0 * hd,
            height: rng.range_f32(0.35, 0.9),
            yaw: 0.0,
        };
        blockers.push((d, p));
    }
    for (d, p) in &blockers {
        let path = &mut paths[*d];
        let u = path.progress(p.z as f64);
        let hd = p.depth as f64 / 2.0;
        // Towards the centre line: the other lane.
        let delta = -path.to.signum() * (p.width as f64 / 2.0 + CLEARANCE_M + 0.1);
        path.swerves.push(Swerve {
            u0: u - hd - 0.4 - SWERVE_RAMP_M,
            plateau: 2.0 * (hd + 0.4),
            delta,
        });
    }
    let mut furniture: Vec<Placement> = blockers.into_iter().map(|(_, p)| p).collect();
    // Along the walls.
    let side = 2 + rng.below(5);
    for _ in 0..side * 4 {
        if furniture.len() >= side + 3 {
            break;
        }
        let r = rng.f32();
        let (kind, w, d, h) = if r < 0.4 {
            (
                Furniture::Cupboard,
                rng.range_f32(0.6, 1.4),
                rng.range_f32(0.35, 0.5),
                rng.range_f32(0.8, 2.0),
            )
        } else if r < 0.65 {
            (
                Furniture::Box,
                rng.range_f32(0.3, 0.6),
                rng.range_f32(0.3, 0.5),
                rng.range_f32(0.3, 0.8),
            )
        } else if r < 0.85 {
            (
                Furniture::Table,
                rng.range_f32(0.7, 1.4),
                rng.range_f32(0.5, 0.7),
                rng.range_f32(0.68, 0.76),
            )
        } else {
            (
                Furniture::Bin,
                rng.range_f32(0.3, 0.45),
                rng.range_f32(0.3, 0.45),
                rng.range_f32(0.35, 0.7),
            )
        };
        let right = rng.f32() < 0.5;
        let gap = if rng.f32() < 0.6 { 0.01 } else { rng.range_f32(0.05, 0.3) };
        let x = (width as f32 / 2.0 - d / 2.0 - gap) * if right { 1.0 } else { -1.0 };
        let p = Placement {
            kind,
            x,
            z: rng.range_f32(2.0, length as f32 - 2.0),
            width: w,
            depth: d,
            height: h,
            // Local z (doors, the table's long side along the wall) faces the corridor.
            yaw: if right {
                std::f32::consts::FRAC_PI_2
            } else {
                -std::f32::consts::FRAC_PI_2
            },
        };
        let overlaps = furniture.iter().any(|q| {
            (q.z - p.z).abs() < (q.width.max(q.depth) + p.width.max(p.depth)) / 2.0 + 0.1
                && (q.x - p.x).abs() < (q.width.max(q.depth) + p.width.max(p.depth)) / 2.0 + 0.1
        });
        let clear = paths
            .iter()
            .all(|path| path_clearance(path, &p, z_lo, z_hi) >= CLEARANCE_M);
        if !overlaps && clear {
            furniture.push(p);
        }
    }
    // Every piece (blockers included) clear of both paths; a blocker too close to the other
    // direction's path is dropped with its swerve.
    let mut i = 0;
    while i < furniture.len() {
        let p = furniture[i];
        if paths
            .iter()
            .all(|path| path_clearance(path, &p, z_lo, z_hi) >= CLEARANCE_M)
        {
            i += 1;
            continue;
        }
        furniture.remove(i);
        for path in &mut paths {
            let u = path.progress(p.z as f64);
            path.swerves
                .retain(|w| (w.u0 + SWERVE_RAMP_M + w.plateau / 2.0 - u).abs() > 1e-6);
        }
        i = 0;
    }
    Layout {
        width,
        length,
        paths,
        furniture,
    }
}

// ---------------------------------------------------------------------------------------------
// The drive.

/// Scene-frame pose → `odom` pose.
fn to_odom(x: f64, z: f64, yaw: f64) -> Pose2 {
    Pose2 { x: z, y: -x, yaw: -yaw }
}

/// Beam angles (rad), as a reader computes them from the message's `f32` fields.
fn beam_angle(i: usize) -> f64 {
    let a0 = LASER_ANGLE_MIN_DEG.to_radians();
    let inc = LASER_INCREMENT_DEG.to_radians();
    a0 as f64 + i as f64 * inc as f64
}

/// The laser's ranges from scene pose `(x, z, yaw)` for beams `beams`.
fn cast(building: &Building, h: f32, x: f64, z: f64, yaw: f64, beams: &[usize]) -> Vec<f32> {
    let phi = -yaw;
    beams
        .iter()
        .map(|&i| {
            let a = phi + beam_angle(i);
            let dir = [-(a.sin()) as f32, 0.0, a.cos() as f32];
            let r = building.distance([x as f32, h, z as f32], dir);
            if r > LASER_RANGE_MAX_M {
                f32::INFINITY
            } else if r < LASER_RANGE_MIN_M {
                f32::NEG_INFINITY
            } else {
                r
            }
        })
        .collect()
}

/// Phase of the simulation.
enum Phase {
    Wait { until: i64, next: Box<Phase> },
    Drive { pass: usize, plan: PassPlan },
    Turn { remaining: f64, omega: f64, next_pass: usize },
}

impl Drive {
    /// Plans the drive (building, furniture, motion, odometry, scan poses, ground truth).
    /// Never panics: see [`DriveParams`] for how inputs are clamped.
    pub fn new(params: &DriveParams) -> Drive {
        let p = params.clamped();
        let mut rng = Rng::new(p.seed ^ 0x0d71_5e00_d71e_5eed);
        let lay = layout(&mut rng.fork(1));
        let mut pass_rng = rng.fork(2);
        let sp = p.scene_params();
        let building = Building::corridor(&sp, lay.width as f32, lay.length as f32, &lay.furniture);
        let furniture: Vec<Placement> = lay
            .furniture
            .iter()
            .zip(building.kept())
            .filter(|(_, &k)| k)
            .map(|(f, _)| *f)
            .collect();
        let period = |hz: f64| ((1000.0 / hz).round() as i64).max(1);
        let (po, pl, pc) = (period(p.odom_hz), period(p.laser_hz), period(p.camera_hz));
        let (phase_l, phase_c) = (5 % pl, 15 % pc);
        let total = (p.duration_s * 1000.0).round() as i64;
        let r = p.rules;
        let (s_lo, s_hi) = (r.sector_deg.0.to_radians(), r.sector_deg.1.to_radians());
        let sector: Vec<usize> = (0..LASER_BEAMS)
            .filter(|&i| {
                let a = beam_angle(i);
                a >= s_lo - 1e-9 && a <= s_hi + 1e-9
            })
            .collect();
        let lh = p.laser_height_m;

        let mut odom = Vec::new();
        let mut scan_poses = Vec::new();
        let mut frame_poses: Vec<(i64, f64, f64, f64)> = Vec::new();
        let mut speed = Vec::with_capacity(total as usize + 1);
        let mut front = Vec::with_capacity((total / TRUTH_STEP_MS) as usize + 1);

        let len = (lay.length - 2.0 * END_GAP_M).max(1.0);
        let (mut z, mut v, mut omega_scene) = (END_GAP_M, 0.0f64, 0.0f64);
        let mut x = lay.paths[0].lateral(z).0;
        let mut yaw = 0.0f64;
        let mut phase = Phase::Wait {
            until: 1000,
            next: Box::new(Phase::Drive {
                pass: 0,
                plan: pass_plan(&mut pass_rng, len, p.cruise_mps),
            }),
        };
        let dt = 0.001;
        for t in 0..=total {
            // Record the state at t.
            if t % po == 0 {
                let q = to_odom(x, z, yaw);
                odom.push(Odom {
                    stamp_ns: DRIVE_EPOCH_NS + t * 1_000_000,
                    x: q.x,
                    y: q.y,
                    yaw: q.yaw,
                    v,
                    omega: -omega_scene,
                });
            }
            if t % pl == phase_l {
                scan_poses.push((DRIVE_EPOCH_NS + t * 1_000_000, to_odom(x, z, yaw)));
            }
            if t % pc == phase_c {
                frame_poses.push((t, x, z, yaw));
            }
            speed.push(v as f32);
            if t % TRUTH_STEP_MS == 0 {
                let m = cast(&building, lh, x, z, yaw, &sector)
                    .into_iter()
                    .filter(|r| r.is_finite() && *r >= LASER_RANGE_MIN_M)
                    .fold(f32::INFINITY, f32::min);
                front.push(m);
            }
            // Advance by 1 ms.
            phase = match phase {
                Phase::Wait { until, next } => {
                    v = 0.0;
                    omega_scene = 0.0;
                    if t + 1 >= until {
                        *next
                    } else {
                        Phase::Wait { until, next }
                    }
                }
                Phase::Turn {
                    remaining,
                    omega,
                    next_pass,
                } => {
                    v = 0.0;
                    let allow = TURN_RATE.min((2.0 * TURN_ACCEL * remaining).sqrt());
                    let w = if omega < allow {
                        (omega + TURN_ACCEL * dt).min(allow)
                    } else {
                        allow
                    };
                    let step = (w * dt).min(remaining);
                    yaw -= step;
                    omega_scene = -w;
                    let remaining = remaining - step;
                    if remaining <= 1e-9 {
                        omega_scene = 0.0;
                        let plan = pass_plan(&mut pass_rng, len, p.cruise_mps);
                        Phase::Wait {
                            until: t + 500,
                            next: Box::new(Phase::Drive {
                                pass: next_pass,
                                plan,
                            }),
                        }
                    } else {
                        Phase::Turn {
                            remaining,
                            omega: w,
                            next_pass,
                        }
                    }
                }
                Phase::Drive { pass, mut plan } => {
                    let path = &lay.paths[pass % 2];
                    let u = path.progress(z);
                    let stop_at = plan.stop.map_or(len, |(s, _)| s);
                    let mut cmd = plan.cruise;
                    for &(a, b, vs) in &plan.slow {
                        if u >= a && u <= b {
                            cmd = cmd.min(vs);
                        } else if u < a {
                            cmd = cmd.min((vs * vs + 2.0 * ACCEL * (a - u)).sqrt());
                        }
                    }
                    cmd = cmd.min((2.0 * ACCEL * (stop_at - u).max(0.0)).sqrt());
                    v = if v < cmd {
                        (v + ACCEL * dt).min(cmd)
                    } else {
                        // Braking along the planned curve needs ACCEL; allow a little more.
                        (v - 1.5 * ACCEL * dt).max(cmd)
                    };
                    let (_, xp, _) = path.lateral(z);
                    let dz = path.dir * v * dt / (1.0 + xp * xp).sqrt();
                    z += dz;
                    let (nx, nxp, nxpp) = path.lateral(z);
                    x = nx;
                    let h = path.heading(nxp);
                    let tau = std::f64::consts::TAU;
                    yaw += (h - yaw + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI;
                    omega_scene = nxpp / (1.0 + nxp * nxp) * dz / dt;
                    let u = path.progress(z);
                    if stop_at - u < 0.003 && v < 0.06 {
                        v = 0.0;
                        omega_scene = 0.0;
                        match plan.stop.take() {
                            Some((_, wait)) => Phase::Wait {
                                until: t + wait,
                                next: Box::new(Phase::Drive { pass, plan }),
                            },
                            None => Phase::Turn {
                                remaining: std::f64::consts::PI,
                                omega: 0.0,
                                next_pass: pass + 1,
                            },
                        }
                    } else {
                        Phase::Drive { pass, plan }
                    }
                }
            };
        }

        // Ground truth per frame.
        let half = (r.window_s * 500.0).round() as i64;
        let tol = (r.tolerance_s * 1000.0).round() as i64;
        let mut frames = Vec::with_capacity(frame_poses.len());
        let mut views = Vec::with_capacity(frame_poses.len());
        for &(t, fx, fz, fyaw) in &frame_poses {
            let (lo, hi) = (t - half, t + half);
            let (a, b) = (lo.max(0), hi.min(total));
            // Speed: minimum, and the longest run at or below the threshold.
            let (mut min_v, mut run, mut best_run) = (f64::INFINITY, 0i64, 0i64);
            for &s in &speed[a as usize..=b as usize] {
                let s = s as f64;
                min_v = min_v.min(s);
                if s <= r.speed_mps {
                    run += 1;
                    best_run = best_run.max(run);
                } else {
                    run = 0;
                }
            }
            // Laser sector on the truth grid.
            let (g0, g1) = (
                (a + TRUTH_STEP_MS - 1) / TRUTH_STEP_MS,
                b / TRUTH_STEP_MS,
            );
            let (mut min_r, mut lrun, mut best_lrun) = (f32::INFINITY, 0i64, 0i64);
            for &m in front.get(g0 as usize..=g1 as usize).unwrap_or(&[]) {
                min_r = min_r.min(m);
                if (m as f64) < r.min_range_m {
                    lrun += 1;
                    best_lrun = best_lrun.max(lrun);
                } else {
                    lrun = 0;
                }
            }
            let coverage = lo < 0 || hi > total;
            let slow = min_v <= r.speed_mps;
            let near = (min_r as f64) < r.min_range_m;
            let failed = if coverage {
                Some(TruthRule::Coverage)
            } else if slow {
                Some(TruthRule::Speed)
            } else if near {
                Some(TruthRule::Obstacle)
            } else {
                None
            };
            let certain = failed.is_none()
                || lo < -tol - 1
                || hi > total + tol + po.max(pl)
                || best_run >= po
                || best_lrun * TRUTH_STEP_MS >= pl + TRUTH_STEP_MS;
            frames.push((
                DRIVE_EPOCH_NS + t * 1_000_000,
                to_odom(fx, fz, fyaw),
                FrameTruth {
                    positive: failed.is_none(),
                    failed,
                    certain,
                    min_speed_mps: if min_v.is_finite() { min_v } else { 0.0 },
                    min_front_range_m: min_r.is_finite().then_some(min_r),
                },
            ));
            views.push(View {
                x: fx as f32,
                z: fz as f32,
                yaw: fyaw as f32,
            });
        }
        Drive {
            params: p,
            building,
            furniture,
            odom,
            scan_poses,
            frames,
            views,
        }
    }

    /// The parameters used (clamped).
    pub fn params(&self) -> &DriveParams {
        &self.params
    }

    /// The building driven through.
    pub fn building(&self) -> &Building {
        &self.building
    }

    /// The furniture in the building (scene world frame).
    pub fn furniture(&self) -> &[Placement] {
        &self.furniture
    }

    /// Camera intrinsics of every frame (this crate's convention: pixel centres at
    /// half-integers; ROS's `K` has `cx − 0.5`, `cy − 0.5`).
    pub fn intrinsics(&self) -> Intrinsics {
        self.building.intrinsics()
    }

    /// Odometry samples, in time order.
    pub fn odometry(&self) -> &[Odom] {
        &self.odom
    }

    /// Number of laser scans.
    pub fn scan_count(&self) -> usize {
        self.scan_poses.len()
    }

    /// Laser scan `i` (`None` past the end).
    pub fn scan(&self, i: usize) -> Option<Scan> {
        let &(stamp_ns, pose) = self.scan_poses.get(i)?;
        let beams: Vec<usize> = (0..LASER_BEAMS).collect();
        // Scene pose from the odom pose.
        let ranges = cast(
            &self.building,
            self.params.laser_height_m,
            -pose.y,
            pose.x,
            -pose.yaw,
            &beams,
        );
        Some(Scan {
            stamp_ns,
            pose,
            ranges,
        })
    }

    /// Angle of the first beam, rad (the `f32` a `LaserScan` carries).
    pub fn laser_angle_min() -> f32 {
        LASER_ANGLE_MIN_DEG.to_radians()
    }

    /// Angle between beams, rad (the `f32` a `LaserScan` carries).
    pub fn laser_angle_increment() -> f32 {
        LASER_INCREMENT_DEG.to_radians()
    }

    /// Number of camera frames.
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    /// Stamp, pose and ground truth of frame `i` without rendering it.
    pub fn frame_info(&self, i: usize) -> Option<(i64, Pose2, FrameTruth)> {
        self.frames.get(i).copied()
    }

    /// Renders frame `i`, `None` past the end.
    pub fn frame(&self, i: usize) -> Option<Frame> {
        let &(stamp_ns, pose, truth) = self.frames.get(i)?;
        let view = *self.views.get(i)?;
        let noise_seed = Rng::new(self.params.seed ^ 0x5ce0_e5ee_d000_0000)
            .fork(i as u64)
            .next_u64();
        Some(Frame {
            index: i,
            stamp_ns,
            pose,
            scene: self.building.render(view, noise_seed),
            truth,
        })
    }

    /// Every message of the drive in time order (ties: odometry, laser, camera).
    pub fn events(&self) -> impl Iterator<Item = Event> + '_ {
        let (mut o, mut s, mut f) = (0usize, 0usize, 0usize);
        std::iter::from_fn(move || {
            let to = self.odom.get(o).map(|m| m.stamp_ns);
            let ts = self.scan_poses.get(s).map(|m| m.0);
            let tf = self.frames.get(f).map(|m| m.0);
            let min = [to, ts, tf].into_iter().flatten().min()?;
            if to == Some(min) {
                o += 1;
                Some(Event::Odom(o - 1))
            } else if ts == Some(min) {
                s += 1;
                Some(Event::Scan(s - 1))
            } else {
                f += 1;
                Some(Event::Frame(f - 1))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(seed: u64, secs: f64) -> DriveParams {
        DriveParams {
            seed,
            duration_s: secs,
            width: 48,
            height: 36,
            ..DriveParams::default()
        }
    }

    #[test]
    fn deterministic_and_seeds_differ() {
        let (a, b) = (Drive::new(&small(3, 30.0)), Drive::new(&small(3, 30.0)));
        assert_eq!(a.odometry(), b.odometry());
        assert_eq!(a.frame(40), b.frame(40));
        assert_eq!(a.scan(77), b.scan(77));
        let c = Drive::new(&small(4, 30.0));
        assert_ne!(a.odometry(), c.odometry());
    }

    #[test]
    fn rates_and_stamps() {
        let d = Drive::new(&small(1, 60.0));
        assert_eq!(d.odometry().len(), 3001);
        assert_eq!(d.scan_count(), 1200);
        assert_eq!(d.frame_count(), 300);
        assert_eq!(d.frame_info(0).map(|f| f.0), Some(DRIVE_EPOCH_NS + 15_000_000));
        let ev: Vec<Event> = d.events().collect();
        assert_eq!(ev.len(), 3001 + 1200 + 300);
        let stamp = |e: &Event| match *e {
            Event::Odom(i) => d.odometry()[i].stamp_ns,
            Event::Scan(i) => d.scan_poses[i].0,
            Event::Frame(i) => d.frames[i].0,
        };
        assert!(ev.windows(2).all(|w| stamp(&w[0]) <= stamp(&w[1])));
    }

    #[test]
    fn odometry_integrates_to_the_poses() {
        for seed in 0..4 {
            let d = Drive::new(&small(seed, 180.0));
            let o = d.odometry();
            let (mut x, mut y, mut yaw) = (o[0].x, o[0].y, o[0].yaw);
            let mut worst_step = 0.0f64;
            for w in o.windows(2) {
                let dt = (w[1].stamp_ns - w[0].stamp_ns) as f64 * 1e-9;
                // Midpoint rule on the sampled twist.
                let v = 0.5 * (w[0].v + w[1].v);
                let om = 0.5 * (w[0].omega + w[1].omega);
                let h = yaw + 0.5 * om * dt;
                x += v * h.cos() * dt;
                y += v * h.sin() * dt;
                yaw += om * dt;
                let step_err = {
                    let h0 = w[0].yaw + 0.5 * om * dt;
                    let ex = w[0].x + v * h0.cos() * dt - w[1].x;
                    let ey = w[0].y + v * h0.sin() * dt - w[1].y;
                    (ex * ex + ey * ey).sqrt()
                };
                worst_step = worst_step.max(step_err);
            }
            let last = o[o.len() - 1];
            let drift = ((x - last.x).powi(2) + (y - last.y).powi(2)).sqrt();
            assert!(worst_step < 2e-3, "seed {seed}: one 20 ms step off by {worst_step} m");
            assert!(drift < 0.15, "seed {seed}: {drift} m after 3 minutes");
            assert!((yaw - last.yaw).abs() < 0.02, "seed {seed}: heading {yaw} vs {}", last.yaw);
            // Moving, turning, standing and never backwards.
            assert!(o.iter().all(|s| s.v >= 0.0 && s.v < 2.3));
            assert!(o.iter().any(|s| s.omega.abs() > 0.5));
            assert!(o.iter().filter(|s| s.v > 1.0).count() > o.len() / 4);
        }
    }

    #[test]
    fn the_robot_stays_inside_and_clear_of_furniture() {
        for seed in 0..6 {
            let d = Drive::new(&small(seed, 240.0));
            let [x0, x1, z0, z1] = d.building().walls();
            assert!(!d.furniture().is_empty());
            for o in d.odometry() {
                let (x, z) = (-o.y, o.x);
                assert!(x > x0 as f64 + 0.3 && x < x1 as f64 - 0.3, "seed {seed}: x {x}");
                assert!(z > z0 as f64 + 0.9 && z < z1 as f64 - 0.9, "seed {seed}: z {z}");
                for f in d.furniture() {
                    let c = footprint_distance(f, x, z);
                    assert!(c > CLEARANCE_M - 0.02, "seed {seed}: {c} m from {f:?}");
                }
            }
        }
    }

    #[test]
    fn some_frames_are_positive_and_others_fail_each_rule() {
        for seed in 0..6 {
            let d = Drive::new(&small(seed, 240.0));
            let t: Vec<FrameTruth> = (0..d.frame_count()).filter_map(|i| d.frame_info(i)).map(|f| f.2).collect();
            let n = |r: Option<TruthRule>| t.iter().filter(|f| f.failed == r).count();
            let (pos, speed, obst) = (n(None), n(Some(TruthRule::Speed)), n(Some(TruthRule::Obstacle)));
            assert!(pos > t.len() / 6, "seed {seed}: {pos} of {} positive", t.len());
            assert!(speed > t.len() / 10, "seed {seed}: {speed} slow");
            assert!(obst > t.len() / 20, "seed {seed}: {obst} near an obstacle");
            let uncertain = t.iter().filter(|f| !f.certain).count();
            assert!(uncertain < t.len() / 10, "seed {seed}: {uncertain} uncertain");
        }
    }

    #[test]
    fn frames_show_the_floor_ahead() {
        let d = Drive::new(&small(2, 60.0));
        for i in (0..d.frame_count()).step_by(25) {
            let f = d.frame(i).unwrap();
            assert!(f.scene.free.count() > 0, "frame {i}");
            assert_eq!(f.scene.rgb.width(), 48);
        }
    }

    #[test]
    fn laser_sees_the_side_walls() {
        // Beams at ±90° measure the distance to the side walls (nothing stands between at
        // frames where both are farther than any furniture's depth from the walls).
        let d = Drive::new(&small(5, 60.0));
        let [x0, x1, _, _] = d.building().walls();
        let left = ((90.0 - LASER_ANGLE_MIN_DEG) / LASER_INCREMENT_DEG) as usize;
        let right = ((-90.0 - LASER_ANGLE_MIN_DEG) / LASER_INCREMENT_DEG) as usize;
        let mut checked = 0;
        for i in 0..d.scan_count() {
            let s = d.scan(i).unwrap();
            let (x, yaw) = (-s.pose.y, s.pose.yaw);
            if yaw.sin().abs() > 1e-6 {
                continue;
            }
            // Heading along +odom x: left is world −x.
            let fwd = yaw.cos() > 0.0;
            let (l, r) = if fwd { (x - x0 as f64, x1 as f64 - x) } else { (x1 as f64 - x, x - x0 as f64) };
            let (ml, mr) = (s.ranges[left] as f64, s.ranges[right] as f64);
            assert!(ml <= l + 1e-3 && mr <= r + 1e-3, "scan {i}: {ml} {mr} vs walls {l} {r}");
            if (ml - l).abs() < 1e-3 && (mr - r).abs() < 1e-3 {
                checked += 1;
            }
        }
        assert!(checked > 100, "{checked}");
    }

    /// Entry distance of a 2-D ray into a placement's footprint (slabs in its local frame).
    fn ray_rect(p: &Placement, ox: f64, oz: f64, dx: f64, dz: f64) -> Option<f64> {
        let (s, c) = (p.yaw as f64).sin_cos();
        let (rx, rz) = (ox - p.x as f64, oz - p.z as f64);
        let (lox, loz) = (rx * c + rz * s, -rx * s + rz * c);
        let (ldx, ldz) = (dx * c + dz * s, -dx * s + dz * c);
        let (mut tn, mut tf) = (f64::NEG_INFINITY, f64::INFINITY);
        for (o, d, h) in [(lox, ldx, p.width as f64 / 2.0), (loz, ldz, p.depth as f64 / 2.0)] {
            if d.abs() < 1e-12 {
                if o.abs() > h {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-h - o) / d, (h - o) / d);
            tn = tn.max(a.min(b));
            tf = tf.min(a.max(b));
        }
        (tn <= tf && tn > 0.0).then_some(tn)
    }

    #[test]
    fn laser_ranges_agree_with_an_independent_2d_model() {
        // Walls and footprints in 2-D (everything but tables stands higher than the laser);
        // beams that cross a table's footprint first (its legs) are left out.
        let mut checked = 0;
        for seed in [0u64, 7] {
            let d = Drive::new(&small(seed, 120.0));
            let [x0, x1, z0, z1] = d.building().walls().map(|v| v as f64);
            for i in (0..d.scan_count()).step_by(7) {
                let s = d.scan(i).unwrap();
                let (ox, oz) = (-s.pose.y, s.pose.x);
                for j in (0..LASER_BEAMS).step_by(3) {
                    let a = s.pose.yaw + beam_angle(j);
                    let (dx, dz) = (-a.sin(), a.cos());
                    let mut want = f64::INFINITY;
                    for (o, dd, lo, hi) in [(ox, dx, x0, x1), (oz, dz, z0, z1)] {
                        if dd > 1e-12 {
                            want = want.min((hi - o) / dd);
                        } else if dd < -1e-12 {
                            want = want.min((lo - o) / dd);
                        }
                    }
                    let mut table = f64::INFINITY;
                    for f in d.furniture() {
                        if let Some(t) = ray_rect(f, ox, oz, dx, dz) {
                            if f.kind == Furniture::Table {
                                table = table.min(t);
                            } else {
                                want = want.min(t);
                            }
                        }
                    }
                    if table < want + 0.01 {
                        continue;
                    }
                    let r = s.ranges[j];
                    if want > LASER_RANGE_MAX_M as f64 {
                        assert_eq!(r, f32::INFINITY, "seed {seed} scan {i} beam {j}");
                    } else {
                        assert!((r as f64 - want).abs() < 2e-3, "seed {seed} scan {i} beam {j}: {r} vs {want}");
                    }
                    checked += 1;
                }
            }
        }
        assert!(checked > 20_000, "{checked}");
    }

    #[test]
    fn bad_parameters_are_clamped() {
        let p = DriveParams {
            duration_s: f64::NAN,
            width: 0,
            height: usize::MAX,
            camera_hz: -3.0,
            odom_hz: f64::INFINITY,
            laser_hz: 1e9,
            cruise_mps: 100.0,
            camera_height_m: f32::NAN,
            pitch_down_deg: 400.0,
            hfov_deg: -1.0,
            laser_height_m: 7.0,
            rules: Rules {
                speed_mps: f64::NAN,
                window_s: -1.0,
                min_range_m: f64::NEG_INFINITY,
                sector_deg: (40.0, -40.0),
                tolerance_s: 0.0,
            },
            ..DriveParams::default()
        };
        let c = p.clamped();
        assert_eq!(c.duration_s, 120.0);
        assert_eq!((c.width, c.height), (8, 1440));
        assert_eq!((c.camera_hz, c.odom_hz, c.laser_hz, c.cruise_mps), (0.5, 50.0, 50.0, 2.0));
        assert_eq!(c.laser_height_m, 0.5);
        assert_eq!(c.rules, Rules::default());
        let d = Drive::new(&DriveParams {
            duration_s: 1.0,
            width: 1,
            height: 1,
            ..p
        });
        assert_eq!(d.params().duration_s, 5.0);
        let f = d.frame(d.frame_count() - 1).unwrap();
        assert_eq!(f.scene.rgb.width(), 8);
        assert!(d.frame(d.frame_count()).is_none());
        assert!(d.scan(d.scan_count()).is_none());
    }
}
