//! The paper's traversability rules on live streams: frames, wheels and laser scans as they
//! arrive (the ROS 2 node's `--learn`), decided with the same [`crate::rules`] as
//! `freespace positives` decides a log.
//!
//! A frame stamped `t` can only be decided once the wheels (and, with the default
//! [`crate::LaserWindow::Window`], the laser) have reached `t + window/2` plus the tolerance and
//! the reorder slack: about 1.5 s with the paper's 2.5 s window. Frames wait in a bounded queue
//! meanwhile. Two limits keep memory flat on a long drive: at most one frame per
//! [`OnlineLimits::min_interval_s`] is kept (neighbouring frames of a 30 Hz camera are near
//! duplicates as training data), and at most [`OnlineLimits::max_pending`] wait (the oldest
//! are decided early, as a log's `max_lag` does, when a topic goes silent).
//!
//! ```
//! use freespace_logs::online::{OnlineLimits, OnlinePositives};
//! use freespace_logs::PositivesConfig;
//! let mut sel = OnlinePositives::new(&PositivesConfig::default(), OnlineLimits::default()).unwrap();
//! let s = 1_000_000_000i64;
//! for k in 0..200 {
//!     let t = k * s / 20; // 20 Hz wheels and laser, 1.5 m/s, nothing near
//!     sel.wheels(t, &[1.5, 1.5]);
//!     sel.laser_min(t, Some(4.0));
//!     if k % 10 == 0 { sel.frame(t, k); }
//! }
//! let decided = sel.decided(200 * s / 20);
//! assert!(decided.iter().any(|(_, _, d)| d.positive));
//! ```

use std::collections::VecDeque;

use crate::error::LogError;
use crate::rules::{Decision, LaserSample, PositivesConfig, RuleEngine, WheelSample};

/// Memory bounds of [`OnlinePositives`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnlineLimits {
    /// Keep at most one frame per this many seconds of stamp time (default 0.5: 2 frames/s,
    /// hundreds of positives in a few minutes of driving, 15× fewer than a 30 Hz camera sends).
    pub min_interval_s: f64,
    /// Most frames waiting for their decision (default 16: the ~1.5 s decision delay holds 3–4
    /// frames at 2 frames/s; the rest absorbs a stalled wheel or laser topic).
    pub max_pending: usize,
}

impl Default for OnlineLimits {
    fn default() -> Self {
        Self { min_interval_s: 0.5, max_pending: 16 }
    }
}

/// Live positives selection over frames of type `F` (an image, or a handle to one).
pub struct OnlinePositives<F> {
    cfg: PositivesConfig,
    engine: RuleEngine,
    pending: VecDeque<(i64, F)>,
    limits: OnlineLimits,
    last_kept: Option<i64>,
    last_decided: Option<i64>,
    counts: OnlineCounts,
}

/// What [`OnlinePositives`] has seen, for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OnlineCounts {
    /// Frames offered.
    pub offered: u64,
    /// Frames skipped by [`OnlineLimits::min_interval_s`].
    pub skipped: u64,
    /// Frames decided early because [`OnlineLimits::max_pending`] was reached.
    pub forced: u64,
    /// Frames decided positive.
    pub positives: u64,
    /// Frames decided not positive.
    pub unlabelled: u64,
    /// Wheel samples taken.
    pub wheel_samples: u64,
    /// Laser scans taken.
    pub laser_scans: u64,
}

impl<F> OnlinePositives<F> {
    /// A selector with `cfg`'s rules (its topic fields are not used here); an invalid
    /// configuration is refused as `freespace positives` refuses it.
    pub fn new(cfg: &PositivesConfig, limits: OnlineLimits) -> Result<Self, LogError> {
        cfg.validate()?;
        Ok(Self {
            cfg: cfg.clone(),
            engine: RuleEngine::new(cfg),
            pending: VecDeque::new(),
            limits: OnlineLimits { max_pending: limits.max_pending.max(1), ..limits },
            last_kept: None,
            last_decided: None,
            counts: OnlineCounts::default(),
        })
    }

    /// The counters so far.
    pub fn counts(&self) -> OnlineCounts {
        self.counts
    }

    /// Frames waiting for their decision.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Signed wheel speeds (m/s, positive forwards) stamped `stamp_ns`.
    pub fn wheels(&mut self, stamp_ns: i64, speeds_mps: &[f64]) {
        self.counts.wheel_samples += 1;
        self.engine.wheels.insert(stamp_ns, WheelSample::from_speeds(stamp_ns, speeds_mps));
    }

    /// A `nav_msgs/Odometry` twist, read as the configuration says (see [`crate::rules`]).
    pub fn odometry(&mut self, stamp_ns: i64, linear_x: f64, angular_z: f64) {
        let speeds = self.cfg.odometry_speeds(linear_x, angular_z);
        self.wheels(stamp_ns, &speeds);
    }

    /// A `sensor_msgs/JointState`'s wheel velocities (rad/s) with the configured radius and
    /// joints; an error names what is missing.
    pub fn joint_state(&mut self, stamp_ns: i64, names: &[String], velocities: &[f64]) -> Result<(), String> {
        let speeds = self.cfg.joint_speeds(names, velocities)?;
        self.wheels(stamp_ns, &speeds);
        Ok(())
    }

    /// A laser scan: its minimum valid range in the configured frontal sector is taken.
    pub fn laser(&mut self, scan: &crate::msgs::LaserScan) {
        let (lo, hi) = self.engine.sector_rad;
        self.laser_min(scan.stamp, scan.min_in_sector(lo, hi));
    }

    /// A laser scan already reduced to its frontal minimum (`None`: nothing seen).
    pub fn laser_min(&mut self, stamp_ns: i64, min_range_m: Option<f32>) {
        self.counts.laser_scans += 1;
        self.engine.lasers.insert(stamp_ns, LaserSample { stamp: stamp_ns, min_range: min_range_m });
    }

    /// Whether [`OnlinePositives::frame`] would keep a frame stamped `stamp_ns` (so a caller
    /// copies an image only when it will be kept).
    pub fn would_keep(&self, stamp_ns: i64) -> bool {
        let gap = (self.limits.min_interval_s.max(0.0) * 1e9) as i64;
        let too_soon = self.last_kept.is_some_and(|k| stamp_ns < k.saturating_add(gap) && stamp_ns >= k);
        let too_old = self.last_decided.is_some_and(|d| stamp_ns <= d);
        !(too_soon || too_old)
    }

    /// Offers a camera frame; `false` when it was skipped (too soon after the last kept one).
    /// A frame older than one already decided is skipped too: its window has been pruned.
    pub fn frame(&mut self, stamp_ns: i64, frame: F) -> bool {
        self.counts.offered += 1;
        if !self.would_keep(stamp_ns) {
            self.counts.skipped += 1;
            return false;
        }
        self.last_kept = Some(stamp_ns);
        let i = self.pending.partition_point(|(s, _)| *s <= stamp_ns);
        self.pending.insert(i, (stamp_ns, frame));
        true
    }

    /// The frames whose decision is final, oldest first, with their stamp and decision: those
    /// the streams have moved past, and the oldest beyond [`OnlineLimits::max_pending`], and —
    /// when `now_ns` (the node's clock, in stamp time) is more than the configuration's
    /// `max_lag` past a frame — that frame, decided on what has arrived.
    pub fn decided(&mut self, now_ns: i64) -> Vec<(i64, F, Decision)> {
        let lag = (self.cfg.max_lag * 1e9) as i64;
        let mut out = Vec::new();
        while let Some((stamp, _)) = self.pending.front() {
            let stamp = *stamp;
            let over = self.pending.len() > self.limits.max_pending;
            if !(over || self.engine.ready(stamp) || now_ns.saturating_sub(stamp) > lag) {
                break;
            }
            let Some((stamp, f)) = self.pending.pop_front() else { break };
            if over && !self.engine.ready(stamp) {
                self.counts.forced += 1;
            }
            let d = self.engine.decide(stamp);
            if d.positive {
                self.counts.positives += 1;
            } else {
                self.counts.unlabelled += 1;
            }
            self.last_decided = Some(self.last_decided.map_or(stamp, |l| l.max(stamp)));
            out.push((stamp, f, d));
        }
        // History older than the oldest frame still to decide (or the newest decided) is done.
        let bound = self.pending.front().map(|(s, _)| *s).or(self.last_decided);
        if let Some(b) = bound {
            let h = self.engine.horizon(b);
            self.engine.wheels.prune_before(h);
            self.engine.lasers.prune_before(h);
        }
        // Without frames the histories still stay bounded: keep 2 windows behind the newest sample.
        let newest = self.engine.wheels.max_stamp().into_iter().chain(self.engine.lasers.max_stamp()).max();
        if let (None, Some(n)) = (self.pending.front(), newest) {
            let h = self.engine.horizon(n) - (self.cfg.window * 1e9) as i64;
            self.engine.wheels.prune_before(h);
            self.engine.lasers.prune_before(h);
        }
        out
    }

    /// Samples held (wheels + laser), for tests of the memory bound.
    pub fn history_len(&self) -> usize {
        self.engine.wheels.len() + self.engine.lasers.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rules::Rule;

    const S: i64 = 1_000_000_000;

    /// 20 Hz wheels and laser from `from` to `to` s at `speed` with `range` ahead.
    fn stream(sel: &mut OnlinePositives<u32>, from: f64, to: f64, speed: f64, range: f32, frames: &mut u32) -> Vec<(i64, u32, Decision)> {
        let mut out = Vec::new();
        let mut t = from;
        while t <= to + 1e-9 {
            let st = (t * 1e9).round() as i64;
            sel.wheels(st, &[speed, speed]);
            sel.laser_min(st, Some(range));
            *frames += 1;
            sel.frame(st, *frames);
            out.extend(sel.decided(st));
            t += 0.05;
        }
        out
    }

    #[test]
    fn a_fast_clear_stretch_is_positive_and_slow_or_blocked_ones_are_not() {
        let mut sel = OnlinePositives::new(&PositivesConfig::default(), OnlineLimits::default()).unwrap();
        let mut n = 0;
        let mut d = stream(&mut sel, 0.0, 10.0, 1.5, 4.0, &mut n);
        d.extend(stream(&mut sel, 10.05, 20.0, 0.5, 4.0, &mut n));
        d.extend(stream(&mut sel, 20.05, 30.0, 1.5, 0.8, &mut n));
        d.extend(stream(&mut sel, 30.05, 40.0, 1.5, 4.0, &mut n));
        let at = |lo: f64, hi: f64| d.iter().filter(move |(s, _, _)| *s as f64 / 1e9 >= lo && (*s as f64 / 1e9) <= hi);
        assert!(at(2.0, 8.5).all(|(_, _, x)| x.positive), "fast, clear");
        assert!(at(11.5, 18.5).all(|(_, _, x)| x.failed == Some(Rule::Speed)));
        assert!(at(21.5, 28.5).all(|(_, _, x)| x.failed == Some(Rule::Obstacle)));
        assert!(at(32.0, 38.0).all(|(_, _, x)| x.positive));
        // 2 frames a second were kept out of 20.
        let c = sel.counts();
        assert!(c.offered > 790 && c.skipped > 700, "{c:?}");
        assert_eq!(c.forced, 0);
        assert!(sel.pending() <= 4, "{}", sel.pending());
    }

    /// The same frames decided offline (all streams first) and online agree.
    #[test]
    fn online_decisions_equal_the_offline_ones() {
        let cfg = PositivesConfig::default();
        let mut online = OnlinePositives::new(&cfg, OnlineLimits { min_interval_s: 0.0, max_pending: 1 << 20 }).unwrap();
        let mut offline = RuleEngine::new(&cfg);
        let mut got = Vec::new();
        let mut stamps = Vec::new();
        for k in 0..400i64 {
            let st = k * S / 20;
            let v = if (100..160).contains(&k) { 0.3 } else { 1.4 };
            let r = if (250..270).contains(&k) { 0.5 } else { 3.0 };
            online.wheels(st, &[v]);
            online.laser_min(st, Some(r));
            offline.wheels.insert(st, WheelSample::from_speeds(st, &[v]));
            offline.lasers.insert(st, LaserSample { stamp: st, min_range: Some(r) });
            if k % 3 == 0 {
                online.frame(st, k as u32);
                stamps.push(st);
            }
            got.extend(online.decided(st));
        }
        got.extend(online.decided(i64::MAX));
        assert_eq!(got.len(), stamps.len());
        for (s, _, d) in &got {
            assert_eq!(*d, offline.decide(*s), "frame at {s}");
        }
        assert!(got.iter().any(|x| x.2.positive) && got.iter().any(|x| !x.2.positive));
    }

    /// A silent laser: frames are still decided (after `max_lag`, or when the queue is full)
    /// and memory stays bounded over a long drive.
    #[test]
    fn a_silent_topic_does_not_grow_memory() {
        let mut sel = OnlinePositives::new(&PositivesConfig::default(), OnlineLimits { min_interval_s: 0.0, max_pending: 8 }).unwrap();
        let mut decided = 0;
        for k in 0..100_000i64 {
            let st = k * S / 50;
            sel.wheels(st, &[1.5]);
            sel.frame(st, k);
            decided += sel.decided(st).len();
            assert!(sel.pending() <= 8);
        }
        assert!(decided > 99_000);
        assert!(sel.history_len() < 1_000, "{}", sel.history_len());
        assert!(sel.counts().forced > 0);
        assert_eq!(sel.counts().positives, 0, "no laser: nothing is positive");
    }

    #[test]
    fn odometry_and_joint_states_as_positives_reads_them() {
        let cfg = PositivesConfig { wheel_radius: Some(0.1), wheel_joints: vec!["l".into(), "r".into()], ..PositivesConfig::default() };
        let mut sel = OnlinePositives::<u8>::new(&cfg, OnlineLimits::default()).unwrap();
        assert!(sel.joint_state(0, &["l".into()], &[1.0]).unwrap_err().contains("\"r\""));
        sel.joint_state(0, &["l".into(), "r".into()], &[12.0, 15.0]).unwrap();
        sel.odometry(1, 1.2, 0.0);
        assert_eq!(sel.counts().wheel_samples, 2);
        let bad = PositivesConfig { window: -1.0, ..PositivesConfig::default() };
        assert!(OnlinePositives::<u8>::new(&bad, OnlineLimits::default()).is_err());
    }
}
