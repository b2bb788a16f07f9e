//! Counters of what the node received, processed, dropped and rejected, and per-stage latency
//! (the periodic log line, `/diagnostics`, the Prometheus `/metrics` text, and the test hook
//! [`crate::node::RunningNode::stats`]).

use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use freespace_labeller::metrics::Histogram;
use serde::Serialize;

/// Latencies kept for the percentiles (the most recent ones).
const LATENCY_WINDOW: usize = 1000;


/// Stage names, in pipeline order: `decode` (message to pixels, at receipt), `wait` (in the
/// slot until a worker takes it), `label` (the labeller or segmenter, whole), its parts
/// `resize`, `depth`, `semantic`, `features`, `pipeline`, `upsample` (method auto), `grid`
/// (projection onto the ground, both grids), `points` (the cloud, the confidence and the
/// decimated images), `publish` (result to messages sent), `total` (receipt to mask published).
pub const STAGES: [&str; 13] =
    ["decode", "wait", "label", "resize", "depth", "semantic", "features", "pipeline", "upsample", "grid", "points", "publish", "total"];

#[derive(Debug, Default)]
struct Stage {
    recent_ms: VecDeque<f64>,
    histogram: Histogram,
}

/// Shared counters; every field only grows.
#[derive(Debug, Default)]
pub struct Stats {
    /// Image messages taken from the subscription (colour or compressed).
    pub received: AtomicU64,
    /// Depth messages taken.
    pub depth_received: AtomicU64,
    /// CameraInfo messages taken.
    pub camera_info_received: AtomicU64,
    /// Frames a worker labelled.
    pub processed: AtomicU64,
    /// Masks published.
    pub published: AtomicU64,
    /// Occupancy grids published.
    pub grids_published: AtomicU64,
    /// Point clouds published.
    pub clouds_published: AtomicU64,
    /// Frames replaced in the slot while every worker was busy (or left there at shutdown).
    pub dropped_busy: AtomicU64,
    /// Images replaced while waiting for a depth frame within the tolerance.
    pub dropped_unpaired: AtomicU64,
    warnings: Mutex<BTreeMap<&'static str, u64>>,
    planes: Mutex<BTreeMap<&'static str, u64>>,
    decisions: Mutex<BTreeMap<&'static str, u64>>,
    mount: Mutex<Option<String>>,
    stages: Mutex<BTreeMap<&'static str, Stage>>,
    learn: std::sync::OnceLock<std::sync::Arc<crate::learn::LearnStats>>,
}

/// Percentiles of one stage over the recent frames, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageLatency {
    /// Median.
    pub p50_ms: f64,
    /// 95th percentile.
    pub p95_ms: f64,
    /// Frames covered (at most the last 1000).
    pub frames: usize,
}

/// A copy of the counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Snapshot {
    /// See [`Stats::received`].
    pub received: u64,
    /// See [`Stats::depth_received`].
    pub depth_received: u64,
    /// See [`Stats::camera_info_received`].
    pub camera_info_received: u64,
    /// See [`Stats::processed`].
    pub processed: u64,
    /// See [`Stats::published`].
    pub published: u64,
    /// See [`Stats::grids_published`].
    pub grids_published: u64,
    /// See [`Stats::clouds_published`].
    pub clouds_published: u64,
    /// See [`Stats::dropped_busy`].
    pub dropped_busy: u64,
    /// See [`Stats::dropped_unpaired`].
    pub dropped_unpaired: u64,
    /// Rejected frames and failures by kind (`bad_encoding`, `bad_layout`, `bad_size`,
    /// `bad_compressed`, `depth_size_mismatch`, `label_failed`, `publish_failed`, …).
    pub warnings: BTreeMap<&'static str, u64>,
    /// Grids by ground-plane source (`fitted_metric`, `fitted_relative`, `mount`).
    pub planes: BTreeMap<&'static str, u64>,
    /// Frames by what was decided about the fitted floor plane (`fitted`, `smoothed`,
    /// `rejected` by the known mount, `outlier` of the smoother, `no_fit`).
    pub decisions: BTreeMap<&'static str, u64>,
    /// The mount from TF, once there (`None`: the parameters').
    pub mount: Option<String>,
    /// Receipt-to-publish latency, median of the recent frames, ms.
    pub latency_p50_ms: Option<f64>,
    /// 90th percentile, ms.
    pub latency_p90_ms: Option<f64>,
    /// 95th percentile, ms.
    pub latency_p95_ms: Option<f64>,
    /// Frames the percentiles cover.
    pub latency_frames: usize,
    /// Per-stage latency (see [`STAGES`]); only stages that ran.
    pub stages: BTreeMap<&'static str, StageLatency>,
    /// The learner's counters (`--learn`), empty without it.
    pub learn: Vec<(&'static str, f64)>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    (!sorted.is_empty()).then(|| sorted[((sorted.len() - 1) as f64 * q).round() as usize])
}

impl Stats {
    /// Adds one warning of `kind`.
    pub fn warn(&self, kind: &'static str) -> u64 {
        let mut w = lock(&self.warnings);
        let n = w.entry(kind).or_default();
        *n += 1;
        *n
    }

    /// Counts one grid made on a plane from `source`.
    pub fn plane(&self, source: &'static str) {
        *lock(&self.planes).entry(source).or_default() += 1;
    }

    /// Counts one frame's plane decision.
    pub fn decision(&self, name: &'static str) {
        *lock(&self.decisions).entry(name).or_default() += 1;
    }

    /// Frames with plane decision `name` so far.
    pub fn decisions_of(&self, name: &str) -> u64 {
        lock(&self.decisions).get(name).copied().unwrap_or(0)
    }

    /// Records the mount TF gave.
    pub fn set_mount(&self, desc: String) {
        *lock(&self.mount) = Some(desc);
    }

    /// Records one receipt-to-publish latency (the `total` stage).
    pub fn latency(&self, ms: f64) {
        self.stage("total", ms);
    }

    /// Records one duration of `stage` (one of [`STAGES`]), ms.
    pub fn stage(&self, stage: &'static str, ms: f64) {
        if !ms.is_finite() || ms < 0.0 {
            return;
        }
        let mut s = lock(&self.stages);
        let st = s.entry(stage).or_default();
        if st.recent_ms.len() == LATENCY_WINDOW {
            st.recent_ms.pop_front();
        }
        st.recent_ms.push_back(ms);
        st.histogram.observe(ms / 1e3);
    }

    /// Adds one to `counter`.
    pub fn inc(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Reports the learner's counters with the node's (`--learn`).
    pub fn set_learn(&self, learn: std::sync::Arc<crate::learn::LearnStats>) {
        let _ = self.learn.set(learn);
    }

    /// The counters now.
    pub fn snapshot(&self) -> Snapshot {
        let mut stages = BTreeMap::new();
        let mut total: Vec<f64> = Vec::new();
        for (name, st) in lock(&self.stages).iter() {
            let mut l: Vec<f64> = st.recent_ms.iter().copied().collect();
            l.sort_by(f64::total_cmp);
            if let (Some(p50_ms), Some(p95_ms)) = (percentile(&l, 0.5), percentile(&l, 0.95)) {
                stages.insert(*name, StageLatency { p50_ms, p95_ms, frames: l.len() });
            }
            if *name == "total" {
                total = l;
            }
        }
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Snapshot {
            received: g(&self.received),
            depth_received: g(&self.depth_received),
            camera_info_received: g(&self.camera_info_received),
            processed: g(&self.processed),
            published: g(&self.published),
            grids_published: g(&self.grids_published),
            clouds_published: g(&self.clouds_published),
            dropped_busy: g(&self.dropped_busy),
            dropped_unpaired: g(&self.dropped_unpaired),
            warnings: lock(&self.warnings).clone(),
            planes: lock(&self.planes).clone(),
            decisions: lock(&self.decisions).clone(),
            mount: lock(&self.mount).clone(),
            latency_p50_ms: percentile(&total, 0.5),
            latency_p90_ms: percentile(&total, 0.9),
            latency_p95_ms: percentile(&total, 0.95),
            latency_frames: total.len(),
            stages,
            learn: self.learn.get().map(|l| l.values()).unwrap_or_default(),
        }
    }

    /// The Prometheus text format (names as `freespace serve`'s `/metrics` where they mean the
    /// same: `freespace_stage_duration_seconds{stage=…}`, `freespace_workers`).
    pub fn prometheus(&self, workers: usize) -> String {
        let snap = self.snapshot();
        let mut s = String::new();
        let counters: [(&str, &str, u64); 9] = [
            ("freespace_ros2_images_received_total", "Image messages received (colour or compressed).", snap.received),
            ("freespace_ros2_depth_received_total", "Depth messages received.", snap.depth_received),
            ("freespace_ros2_camera_info_received_total", "CameraInfo messages received.", snap.camera_info_received),
            ("freespace_ros2_frames_processed_total", "Frames labelled.", snap.processed),
            ("freespace_ros2_masks_published_total", "Masks published on ~/mask.", snap.published),
            ("freespace_ros2_grids_published_total", "Occupancy grids published on ~/grid.", snap.grids_published),
            ("freespace_ros2_clouds_published_total", "Point clouds published on ~/points.", snap.clouds_published),
            ("freespace_ros2_warnings_all_total", "Rejected frames and failures, every kind.", snap.warnings.values().sum()),
            ("freespace_ros2_frames_dropped_all_total", "Frames dropped, every reason.", snap.dropped_busy + snap.dropped_unpaired),
        ];
        for (name, help, v) in counters {
            let _ = writeln!(s, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        }
        let _ = writeln!(s, "# HELP freespace_ros2_frames_dropped_total Frames dropped, by reason (busy: replaced in the slot; no_depth_match: no depth within the tolerance).");
        let _ = writeln!(s, "# TYPE freespace_ros2_frames_dropped_total counter");
        let _ = writeln!(s, "freespace_ros2_frames_dropped_total{{reason=\"busy\"}} {}", snap.dropped_busy);
        let _ = writeln!(s, "freespace_ros2_frames_dropped_total{{reason=\"no_depth_match\"}} {}", snap.dropped_unpaired);
        let _ = writeln!(s, "# HELP freespace_ros2_warnings_total Rejected frames and failures, by kind.");
        let _ = writeln!(s, "# TYPE freespace_ros2_warnings_total counter");
        for (k, v) in &snap.warnings {
            let _ = writeln!(s, "freespace_ros2_warnings_total{{kind=\"{k}\"}} {v}");
        }
        let _ = writeln!(s, "# HELP freespace_ros2_grid_planes_total Grids by ground-plane source.");
        let _ = writeln!(s, "# TYPE freespace_ros2_grid_planes_total counter");
        for (k, v) in &snap.planes {
            let _ = writeln!(s, "freespace_ros2_grid_planes_total{{source=\"{k}\"}} {v}");
        }
        let _ = writeln!(s, "# HELP freespace_ros2_plane_decisions_total Frames by what was decided about the fitted floor plane.");
        let _ = writeln!(s, "# TYPE freespace_ros2_plane_decisions_total counter");
        for (k, v) in &snap.decisions {
            let _ = writeln!(s, "freespace_ros2_plane_decisions_total{{decision=\"{k}\"}} {v}");
        }
        for (k, v) in &snap.learn {
            let name = format!("freespace_ros2_learn_{k}");
            let _ = writeln!(s, "# HELP {name} The online learner (--learn): {}.\n# TYPE {name} gauge\n{name} {}", k.replace('_', " "), if v.is_finite() { v.to_string() } else { "NaN".into() });
        }
        let _ = writeln!(s, "# HELP freespace_workers Worker threads (workers).\n# TYPE freespace_workers gauge\nfreespace_workers {workers}");
        let _ = writeln!(s, "# HELP freespace_stage_duration_seconds Time per stage of a frame (total: receipt to mask published).");
        let _ = writeln!(s, "# TYPE freespace_stage_duration_seconds histogram");
        for (name, st) in lock(&self.stages).iter() {
            st.histogram.write_series(&mut s, "freespace_stage_duration_seconds", "stage", name);
        }
        s
    }
}

impl Snapshot {
    /// The warnings of `kind`.
    pub fn warnings_of(&self, kind: &str) -> u64 {
        self.warnings.get(kind).copied().unwrap_or(0)
    }

    /// Every warning.
    pub fn warnings_total(&self) -> u64 {
        self.warnings.values().sum()
    }

    /// One log line.
    pub fn line(&self) -> String {
        let w: Vec<String> = self.warnings.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let lat = match (self.latency_p50_ms, self.latency_p90_ms, self.latency_p95_ms) {
            (Some(a), Some(b), Some(c)) => {
                format!("latency p50 {a:.0} ms p90 {b:.0} ms p95 {c:.0} ms over {} frames", self.latency_frames)
            }
            _ => "no latency yet".into(),
        };
        format!(
            "received {} images ({} depth), processed {}, published {} ({} grids), dropped {} (busy) + {} (no depth match), warnings [{}], {lat}",
            self.received,
            self.depth_received,
            self.processed,
            self.published,
            self.grids_published,
            self.dropped_busy,
            self.dropped_unpaired,
            w.join(" ")
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_percentiles_and_prometheus_text() {
        let s = Stats::default();
        for ms in 1..=100 {
            s.stage("label", ms as f64);
        }
        s.latency(40.0);
        s.stage("grid", f64::NAN);
        Stats::inc(&s.received);
        Stats::inc(&s.dropped_busy);
        s.warn("bad_encoding");
        s.plane("mount");
        let snap = s.snapshot();
        let l = snap.stages["label"];
        assert_eq!((l.p50_ms, l.p95_ms, l.frames), (51.0, 95.0, 100));
        assert!(!snap.stages.contains_key("grid"));
        assert_eq!(snap.latency_p50_ms, Some(40.0));
        let text = s.prometheus(2);
        for line in [
            "freespace_ros2_images_received_total 1",
            "freespace_ros2_frames_dropped_total{reason=\"busy\"} 1",
            "freespace_ros2_warnings_total{kind=\"bad_encoding\"} 1",
            "freespace_ros2_grid_planes_total{source=\"mount\"} 1",
            "freespace_workers 2",
            "freespace_stage_duration_seconds_bucket{stage=\"label\",le=\"0.05\"} 50",
            "freespace_stage_duration_seconds_bucket{stage=\"label\",le=\"+Inf\"} 100",
            "freespace_stage_duration_seconds_count{stage=\"total\"} 1",
        ] {
            assert!(text.lines().any(|l| l == line), "missing {line} in\n{text}");
        }
    }
}
