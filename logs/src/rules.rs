//! The paper's traversability rules and their configuration.
//!
//! A camera frame with header stamp `t` is **positive** when all hold:
//!
//! 1. **wheel coverage** — wheel samples exist across the whole window
//!    `[t - window/2, t + window/2]`: the first within `tolerance` of the
//!    window start, the last within `tolerance` of its end, and no gap between
//!    consecutive samples longer than `2 × tolerance`;
//! 2. **speed** — in every sample of the window, every wheel moves faster
//!    than `speed` m/s (`|v| > speed`);
//! 3. **direction** — no sample of the window is reversing (all wheels
//!    backwards); forwards and turning (wheels of opposite sign) are fine;
//! 4. **laser sync** — a laser scan is stamped within `tolerance` of `t`
//!    (the nearest one is used: approximate-time matching with the image as
//!    pivot, as `message_filters::ApproximateTime` with `max_interval`); with
//!    [`LaserWindow::Window`], scans cover the whole window as the wheels must
//!    (ends within `tolerance`, no gap over `2 × tolerance`, which puts a scan
//!    within `tolerance` of every instant, `t` included);
//! 5. **obstacle** — the frontal sector's minimum valid range is at least
//!    `min_range` (a sector with no valid return is clear): in every scan of
//!    the window ([`LaserWindow::Window`], the default), or in the scan matched
//!    to the frame ([`LaserWindow::Frame`]).
//!
//! The paper states its three conditions (speed, direction, nothing within
//! 1.2 m) over the 2.5 s window, so `window` is the default: an obstacle that
//! comes within 1.2 m during the next 1.25 s is, at the frame's time, about
//! 1.2 + 1.25 × 1 m ≈ 2.5 m ahead — in the picture, on the floor that a
//! positive frame claims is drivable. `frame` (the laser at the frame's time
//! only) is the looser reading, kept for comparison and for lasers that drop
//! scans.
//!
//! Otherwise the frame is unlabelled and the first failing rule, in the
//! order above, is recorded.
//!
//! Wheel speeds: `sensor_msgs/JointState` velocities (rad/s) × wheel radius,
//! per joint (all joints with a velocity, or those named in `wheel_joints`),
//! assumed positive forwards. `nav_msgs/Odometry` only has the body twist:
//! without `track_width` it counts as one virtual wheel moving at
//! `twist.linear.x`; with `track_width` = b it gives the two wheels of a
//! differential drive, `v ∓ ω·b/2`, so turning in place is seen as turning.

use std::collections::VecDeque;

use crate::error::LogError;

/// Configuration of [`crate::scan`]: topics and rule thresholds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PositivesConfig {
    /// Camera topic (`sensor_msgs/Image` or `CompressedImage`); `None` picks the suggested one.
    pub image_topic: Option<String>,
    /// Wheel topic (`sensor_msgs/JointState` or `nav_msgs/Odometry`); `None` picks the suggested one.
    pub wheel_topic: Option<String>,
    /// Laser topic (`sensor_msgs/LaserScan`); `None` picks the suggested one.
    pub laser_topic: Option<String>,
    /// Minimum wheel speed, m/s (paper: 1.0).
    pub speed: f64,
    /// Window length centred on the frame, s (paper: 2.5).
    pub window: f64,
    /// Minimum frontal laser range, m (paper: 1.2).
    pub min_range: f64,
    /// Frontal laser sector `[from, to]` in degrees, 0 = straight ahead, counter-clockwise positive.
    pub sector_deg: (f64, f64),
    /// Wheel radius, m: required for a `JointState` wheel topic.
    pub wheel_radius: Option<f64>,
    /// Joints that are wheels (empty: every joint with a velocity).
    pub wheel_joints: Vec<String>,
    /// Track width for `Odometry` wheel topics, m (see module docs).
    pub track_width: Option<f64>,
    /// Time-alignment tolerance, s.
    pub tolerance: f64,
    /// How far past a frame (in stamp time, s) the wheel and laser streams must
    /// have advanced before it is decided; covers messages logged out of
    /// stamp order. Larger means more frames buffered in memory.
    pub reorder_slack: f64,
    /// A frame is decided at the latest once the log time has moved this many
    /// seconds past it, even if a topic went silent.
    pub max_lag: f64,
    /// Where the obstacle rule looks: every scan of the window (default, the paper's
    /// statement) or the scan matched to the frame.
    pub laser_window: LaserWindow,
}

/// Which laser scans the obstacle rule checks (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum LaserWindow {
    /// Only the scan nearest the frame's stamp (within the tolerance).
    Frame,
    /// Every scan of the window `[t - window/2, t + window/2]`, which must cover it.
    #[default]
    Window,
}

impl Default for PositivesConfig {
    fn default() -> Self {
        PositivesConfig {
            image_topic: None,
            wheel_topic: None,
            laser_topic: None,
            speed: 1.0,
            window: 2.5,
            min_range: 1.2,
            sector_deg: (-30.0, 30.0),
            wheel_radius: None,
            wheel_joints: Vec::new(),
            track_width: None,
            tolerance: 0.1,
            reorder_slack: 0.5,
            max_lag: 5.0,
            laser_window: LaserWindow::Window,
        }
    }
}

impl PositivesConfig {
    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), LogError> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(LogError::Config(format!("{name} must be > 0, got {v}")))
            }
        };
        let nonneg = |name: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(LogError::Config(format!("{name} must be >= 0, got {v}")))
            }
        };
        nonneg("speed", self.speed)?;
        pos("window", self.window)?;
        nonneg("min-range", self.min_range)?;
        pos("tolerance", self.tolerance)?;
        nonneg("reorder-slack", self.reorder_slack)?;
        pos("max-lag", self.max_lag)?;
        if let Some(r) = self.wheel_radius {
            pos("wheel-radius", r)?;
        }
        if let Some(b) = self.track_width {
            pos("track-width", b)?;
        }
        let (a, b) = self.sector_deg;
        if !(a.is_finite() && b.is_finite() && a <= b && b - a <= 360.0) {
            return Err(LogError::Config(format!(
                "sector {a}:{b} must be FROM:TO degrees with FROM <= TO, at most 360 apart"
            )));
        }
        Ok(())
    }

    fn ns(s: f64) -> i64 {
        (s * 1e9).round() as i64
    }

    /// The wheel speeds (m/s) of a `nav_msgs/Odometry` twist: one virtual wheel at
    /// `linear_x`, or with `track_width` the two wheels of a differential drive.
    pub fn odometry_speeds(&self, linear_x: f64, angular_z: f64) -> Vec<f64> {
        match self.track_width {
            None => vec![linear_x],
            Some(b) => vec![linear_x - angular_z * b / 2.0, linear_x + angular_z * b / 2.0],
        }
    }

    /// The wheel speeds (m/s) of a `sensor_msgs/JointState`: velocities (rad/s) × the wheel
    /// radius, of every joint with a velocity or of `wheel_joints`; the error says what is missing.
    pub fn joint_speeds(&self, names: &[String], velocities: &[f64]) -> Result<Vec<f64>, String> {
        let r = self.wheel_radius.unwrap_or(1.0);
        let speeds: Vec<f64> = if self.wheel_joints.is_empty() {
            velocities.iter().map(|v| v * r).collect()
        } else {
            let mut out = Vec::with_capacity(self.wheel_joints.len());
            for j in &self.wheel_joints {
                let i = names.iter().position(|n| n == j).ok_or_else(|| format!("wheel joint {j:?} not in message (joints: {names:?})"))?;
                let v = velocities.get(i).ok_or_else(|| format!("joint {j:?} has no velocity ({} velocities)", velocities.len()))?;
                out.push(v * r);
            }
            out
        };
        if speeds.is_empty() {
            return Err("JointState carries no velocities".into());
        }
        Ok(speeds)
    }
}

/// Parses a sector `FROM:TO` in degrees, e.g. `-30:30`.
pub fn parse_sector(s: &str) -> Result<(f64, f64), LogError> {
    let bad = || {
        LogError::Config(format!(
            "sector {s:?} is not FROM:TO in degrees, e.g. -30:30"
        ))
    };
    let (a, b) = s.split_once(':').ok_or_else(bad)?;
    let a: f64 = a.trim().parse().map_err(|_| bad())?;
    let b: f64 = b.trim().parse().map_err(|_| bad())?;
    Ok((a, b))
}

/// Direction of motion of one wheel sample, or the worst over a window.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// All wheels forwards.
    Forward,
    /// Wheels of opposite sign (turning in place or pivoting).
    Turning,
    /// Some wheel standing still, none backwards (with others forwards or still).
    Stopped,
    /// All moving wheels backwards.
    Reverse,
}

impl Direction {
    /// Classifies signed wheel speeds (m/s).
    pub fn of(speeds: &[f64]) -> Direction {
        const EPS: f64 = 1e-9;
        let fwd = speeds.iter().any(|&v| v > EPS);
        let back = speeds.iter().any(|&v| v < -EPS);
        let still = speeds.iter().any(|&v| v.abs() <= EPS) || speeds.is_empty();
        match (fwd, back) {
            (true, true) => Direction::Turning,
            (false, true) => Direction::Reverse,
            (true, false) if !still => Direction::Forward,
            _ => Direction::Stopped,
        }
    }

    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Forward => "forward",
            Direction::Turning => "turning",
            Direction::Stopped => "stopped",
            Direction::Reverse => "reverse",
        }
    }
}

/// The rule a frame failed first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// Wheel samples do not cover the window.
    WheelCoverage,
    /// Some wheel at or below the speed threshold.
    Speed,
    /// The robot reversed within the window.
    Reversing,
    /// No laser scan within the tolerance.
    LaserSync,
    /// Something closer than `min_range` in the frontal sector.
    Obstacle,
}

impl Rule {
    /// snake_case name used in the manifest.
    pub fn as_str(self) -> &'static str {
        match self {
            Rule::WheelCoverage => "wheel_coverage",
            Rule::Speed => "speed",
            Rule::Reversing => "reversing",
            Rule::LaserSync => "laser_sync",
            Rule::Obstacle => "obstacle",
        }
    }
}

/// One wheel measurement reduced to what the rules need.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WheelSample {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Slowest wheel's speed magnitude, m/s.
    pub min_speed: f64,
    /// Direction of this sample.
    pub direction: Direction,
}

impl WheelSample {
    /// Builds a sample from signed wheel speeds (m/s).
    pub fn from_speeds(stamp: i64, speeds: &[f64]) -> Self {
        let min_speed = speeds.iter().map(|v| v.abs()).fold(f64::INFINITY, f64::min);
        WheelSample {
            stamp,
            min_speed: if speeds.is_empty() { 0.0 } else { min_speed },
            direction: Direction::of(speeds),
        }
    }
}

/// One laser scan reduced to its frontal minimum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaserSample {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Minimum valid range in the sector, m; `None` = nothing seen.
    pub min_range: Option<f32>,
}

/// Outcome of the rules for one frame.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Decision {
    /// True when every rule holds.
    pub positive: bool,
    /// Slowest wheel speed over the window, m/s (`None`: no wheel sample in it).
    pub min_wheel_speed: Option<f64>,
    /// Frontal minimum, m, of the matched scan (`frame`) or of the window's scans (`window`)
    /// (`None`: no scan, or nothing seen).
    pub min_front_range: Option<f32>,
    /// Stamp of the matched laser scan, ns.
    pub laser_stamp: Option<i64>,
    /// Worst direction over the window (reverse > stopped > turning > forward).
    pub direction: Option<Direction>,
    /// First failing rule.
    pub failed: Option<Rule>,
}

/// Time-sorted series, tolerant of out-of-order inserts.
#[derive(Debug)]
pub(crate) struct Series<T> {
    items: VecDeque<(i64, T)>,
    max_stamp: Option<i64>,
}

impl<T> Default for Series<T> {
    fn default() -> Self {
        Series {
            items: VecDeque::new(),
            max_stamp: None,
        }
    }
}

impl<T: Copy> Series<T> {
    pub(crate) fn insert(&mut self, stamp: i64, v: T) {
        self.max_stamp = Some(self.max_stamp.map_or(stamp, |m| m.max(stamp)));
        match self.items.back() {
            Some((s, _)) if *s > stamp => {
                // Stable: after equal stamps.
                let i = self.items.partition_point(|(s, _)| *s <= stamp);
                self.items.insert(i, (stamp, v));
            }
            _ => self.items.push_back((stamp, v)),
        }
    }

    pub(crate) fn max_stamp(&self) -> Option<i64> {
        self.max_stamp
    }

    /// Drops items stamped before `t`.
    pub(crate) fn prune_before(&mut self, t: i64) {
        while matches!(self.items.front(), Some((s, _)) if *s < t) {
            self.items.pop_front();
        }
    }

    fn range(&self, lo: i64, hi: i64) -> impl Iterator<Item = &(i64, T)> {
        let start = self.items.partition_point(|(s, _)| *s < lo);
        self.items.range(start..).take_while(move |(s, _)| *s <= hi)
    }

    pub(crate) fn len(&self) -> usize {
        self.items.len()
    }

    /// Nearest item to `t` within `tol`; ties go to the earlier one.
    fn nearest(&self, t: i64, tol: i64) -> Option<(i64, T)> {
        let i = self.items.partition_point(|(s, _)| *s < t);
        let mut best: Option<(i64, T)> = None;
        let lo = i.saturating_sub(1);
        for j in lo..(i + 1).min(self.items.len()) {
            let (s, v) = self.items[j];
            let d = (s - t).abs();
            if d <= tol && best.is_none_or(|(bs, _)| d < (bs - t).abs()) {
                best = Some((s, v));
            }
        }
        // Several items may share the stamp just before `t`; the scan above
        // sees the last of them, which is fine for a nearest match.
        best
    }
}

/// Wheel and laser history plus the configuration, deciding frames.
pub(crate) struct RuleEngine {
    pub(crate) wheels: Series<WheelSample>,
    pub(crate) lasers: Series<LaserSample>,
    half: i64,
    tol: i64,
    slack: i64,
    speed: f64,
    min_range: f64,
    pub(crate) sector_rad: (f64, f64),
    laser_window: LaserWindow,
}

impl RuleEngine {
    pub(crate) fn new(cfg: &PositivesConfig) -> Self {
        RuleEngine {
            wheels: Series::default(),
            lasers: Series::default(),
            half: PositivesConfig::ns(cfg.window / 2.0),
            tol: PositivesConfig::ns(cfg.tolerance),
            slack: PositivesConfig::ns(cfg.reorder_slack),
            speed: cfg.speed,
            min_range: cfg.min_range,
            sector_rad: (cfg.sector_deg.0.to_radians(), cfg.sector_deg.1.to_radians()),
            laser_window: cfg.laser_window,
        }
    }

    /// True once the streams have moved far enough past `t` for the
    /// decision to be final (given per-topic reordering below the slack).
    pub(crate) fn ready(&self, t: i64) -> bool {
        let w = self
            .wheels
            .max_stamp()
            .is_some_and(|m| m > t + self.half + self.tol + self.slack);
        let reach = match self.laser_window {
            LaserWindow::Frame => 0,
            LaserWindow::Window => self.half,
        };
        let l = self
            .lasers
            .max_stamp()
            .is_some_and(|m| m > t + reach + self.tol + self.slack);
        w && l
    }

    /// History older than this is no longer needed for frames stamped `t` or later.
    pub(crate) fn horizon(&self, t: i64) -> i64 {
        t - self.half - 2 * self.tol - self.slack
    }

    /// Applies the rules to a frame stamped `t`.
    pub(crate) fn decide(&self, t: i64) -> Decision {
        let (lo, hi) = (t - self.half, t + self.half);
        let mut min_speed: Option<f64> = None;
        let mut dir: Option<Direction> = None;
        let mut first: Option<i64> = None;
        let mut last: Option<i64> = None;
        let mut max_gap = 0i64;
        for (s, w) in self.wheels.range(lo, hi) {
            if let Some(l) = last {
                max_gap = max_gap.max(s - l);
            }
            first.get_or_insert(*s);
            last = Some(*s);
            min_speed = Some(min_speed.map_or(w.min_speed, |m| m.min(w.min_speed)));
            dir = Some(dir.map_or(w.direction, |d| d.max(w.direction)));
        }
        let laser = self.lasers.nearest(t, self.tol);
        // (synced, frontal minimum): the matched scan's, or over the window's scans.
        let (laser_ok, min_front) = match self.laser_window {
            LaserWindow::Frame => (laser.is_some(), laser.and_then(|(_, l)| l.min_range)),
            LaserWindow::Window => {
                let (mut first, mut last, mut gap) = (None, None, 0i64);
                let mut min: Option<f32> = None;
                for (s, l) in self.lasers.range(lo, hi) {
                    if let Some(p) = last {
                        gap = gap.max(s - p);
                    }
                    first.get_or_insert(*s);
                    last = Some(*s);
                    if let Some(r) = l.min_range {
                        min = Some(min.map_or(r, |m| m.min(r)));
                    }
                }
                let covered = match (first, last) {
                    (Some(f), Some(l)) => {
                        f - lo <= self.tol && hi - l <= self.tol && gap <= 2 * self.tol
                    }
                    _ => false,
                };
                (covered, min)
            }
        };
        let mut d = Decision {
            positive: false,
            min_wheel_speed: min_speed,
            min_front_range: min_front,
            laser_stamp: laser.map(|(s, _)| s),
            direction: dir,
            failed: None,
        };
        let covered = match (first, last) {
            (Some(f), Some(l)) => {
                f - lo <= self.tol && hi - l <= self.tol && max_gap <= 2 * self.tol
            }
            _ => false,
        };
        d.failed = if !covered {
            Some(Rule::WheelCoverage)
        } else if !min_speed.is_some_and(|m| m > self.speed) {
            Some(Rule::Speed)
        } else if dir == Some(Direction::Reverse) || dir == Some(Direction::Stopped) {
            Some(Rule::Reversing)
        } else if !laser_ok {
            Some(Rule::LaserSync)
        } else if min_front.is_some_and(|r| (r as f64) < self.min_range) {
            Some(Rule::Obstacle)
        } else {
            None
        };
        d.positive = d.failed.is_none();
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: i64 = 1_000_000_000;

    fn engine() -> RuleEngine {
        RuleEngine::new(&PositivesConfig::default())
    }

    fn drive(e: &mut RuleEngine, from: f64, to: f64, speeds: &[f64]) {
        let mut t = from;
        while t <= to + 1e-9 {
            let st = (t * 1e9).round() as i64;
            e.wheels.insert(st, WheelSample::from_speeds(st, speeds));
            e.lasers.insert(
                st,
                LaserSample {
                    stamp: st,
                    min_range: Some(5.0),
                },
            );
            t += 0.05;
        }
    }

    #[test]
    fn straight_run_positive_inside_only() {
        let mut e = engine();
        drive(&mut e, 0.0, 10.0, &[1.5, 1.5]);
        assert!(e.decide(5 * S).positive);
        assert_eq!(e.decide(S / 2).failed, Some(Rule::WheelCoverage));
        assert!(e.decide(S * 5 / 4).positive);
    }

    #[test]
    fn reverse_and_turn() {
        let mut e = engine();
        drive(&mut e, 0.0, 10.0, &[-1.5, -1.5]);
        assert_eq!(e.decide(5 * S).failed, Some(Rule::Reversing));
        let mut e = engine();
        drive(&mut e, 0.0, 10.0, &[-1.5, 1.5]);
        assert!(e.decide(5 * S).positive);
        assert_eq!(e.decide(5 * S).direction, Some(Direction::Turning));
    }

    #[test]
    fn slow_wheel_fails_speed() {
        let mut e = engine();
        drive(&mut e, 0.0, 10.0, &[1.5, 1.0]);
        assert_eq!(e.decide(5 * S).failed, Some(Rule::Speed));
    }

    #[test]
    fn laser_nearest_within_tolerance() {
        // The frame reading: one scan near t decides.
        let mut e = RuleEngine::new(&PositivesConfig {
            laser_window: LaserWindow::Frame,
            ..PositivesConfig::default()
        });
        drive(&mut e, 0.0, 10.0, &[1.5, 1.5]);
        e.lasers = Series::default();
        e.lasers.insert(
            5 * S + S / 20,
            LaserSample {
                stamp: 0,
                min_range: Some(1.0),
            },
        );
        assert_eq!(e.decide(5 * S).failed, Some(Rule::Obstacle));
        assert_eq!(e.decide(6 * S).failed, Some(Rule::LaserSync));
    }

    #[test]
    fn window_mode_sees_obstacles_and_gaps_around_the_frame() {
        let frame = PositivesConfig {
            laser_window: LaserWindow::Frame,
            ..PositivesConfig::default()
        };
        let mut e = engine();
        let mut f = RuleEngine::new(&frame);
        for eng in [&mut e, &mut f] {
            drive(eng, 0.0, 10.0, &[1.5, 1.5]);
            // Something at 0.9 m one second after t = 5 s.
            eng.lasers.insert(
                6 * S,
                LaserSample {
                    stamp: 6 * S,
                    min_range: Some(0.9),
                },
            );
        }
        assert_eq!(e.decide(5 * S).failed, Some(Rule::Obstacle));
        assert!(f.decide(5 * S).positive);
        assert_eq!(e.decide(5 * S).min_front_range, Some(0.9));
        // A 0.5 s hole in the scans before t: window fails laser_sync, frame does not care.
        let mut e = engine();
        let mut f = RuleEngine::new(&frame);
        for eng in [&mut e, &mut f] {
            drive(eng, 0.0, 10.0, &[1.5, 1.5]);
            let kept: Vec<(i64, LaserSample)> = eng
                .lasers
                .items
                .iter()
                .copied()
                .filter(|(s, _)| *s < 4 * S || *s > 4 * S + S / 2)
                .collect();
            eng.lasers = Series::default();
            for (s, l) in kept {
                eng.lasers.insert(s, l);
            }
        }
        assert_eq!(e.decide(5 * S).failed, Some(Rule::LaserSync));
        assert!(f.decide(5 * S).positive);
    }

    #[test]
    fn sector_parsing() {
        assert_eq!(parse_sector("-30:30").unwrap(), (-30.0, 30.0));
        assert!(parse_sector("30").is_err());
    }
}
