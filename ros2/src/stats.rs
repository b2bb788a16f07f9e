//! Counters of what the node received, processed, dropped and rejected (the periodic log
//! line, and the test hook [`crate::node::RunningNode::stats`]).

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use serde::Serialize;

/// Latencies kept for the percentiles (the most recent ones).
const LATENCY_WINDOW: usize = 1000;

/// Shared counters; every field only grows.
#[derive(Debug, Default)]
pub struct Stats {
    /// Image messages taken from the subscription (colour or compressed).
    pub received: AtomicU64,
    /// Depth messages taken.
    pub depth_received: AtomicU64,
    /// Frames a worker labelled.
    pub processed: AtomicU64,
    /// Masks published.
    pub published: AtomicU64,
    /// Frames replaced in the slot while every worker was busy (or left there at shutdown).
    pub dropped_busy: AtomicU64,
    /// Images replaced while waiting for a depth frame within the tolerance.
    pub dropped_unpaired: AtomicU64,
    warnings: Mutex<BTreeMap<&'static str, u64>>,
    latencies_ms: Mutex<VecDeque<f64>>,
}

/// A copy of the counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Snapshot {
    /// See [`Stats::received`].
    pub received: u64,
    /// See [`Stats::depth_received`].
    pub depth_received: u64,
    /// See [`Stats::processed`].
    pub processed: u64,
    /// See [`Stats::published`].
    pub published: u64,
    /// See [`Stats::dropped_busy`].
    pub dropped_busy: u64,
    /// See [`Stats::dropped_unpaired`].
    pub dropped_unpaired: u64,
    /// Rejected frames and failures by kind (`bad_encoding`, `bad_layout`, `bad_size`,
    /// `bad_compressed`, `depth_size_mismatch`, `label_failed`, `publish_failed`, …).
    pub warnings: BTreeMap<&'static str, u64>,
    /// Receipt-to-publish latency, median of the recent frames, ms.
    pub latency_p50_ms: Option<f64>,
    /// 90th percentile, ms.
    pub latency_p90_ms: Option<f64>,
    /// Frames the percentiles cover.
    pub latency_frames: usize,
}

impl Stats {
    /// Adds one warning of `kind`.
    pub fn warn(&self, kind: &'static str) -> u64 {
        let mut w = self.warnings.lock().unwrap_or_else(|p| p.into_inner());
        let n = w.entry(kind).or_default();
        *n += 1;
        *n
    }

    /// Records one receipt-to-publish latency.
    pub fn latency(&self, ms: f64) {
        let mut l = self.latencies_ms.lock().unwrap_or_else(|p| p.into_inner());
        if l.len() == LATENCY_WINDOW {
            l.pop_front();
        }
        l.push_back(ms);
    }

    /// Adds one to `counter`.
    pub fn inc(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// The counters now.
    pub fn snapshot(&self) -> Snapshot {
        let mut l: Vec<f64> = self.latencies_ms.lock().unwrap_or_else(|p| p.into_inner()).iter().copied().collect();
        l.sort_by(f64::total_cmp);
        let pct = |q: f64| (!l.is_empty()).then(|| l[((l.len() - 1) as f64 * q).round() as usize]);
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Snapshot {
            received: g(&self.received),
            depth_received: g(&self.depth_received),
            processed: g(&self.processed),
            published: g(&self.published),
            dropped_busy: g(&self.dropped_busy),
            dropped_unpaired: g(&self.dropped_unpaired),
            warnings: self.warnings.lock().unwrap_or_else(|p| p.into_inner()).clone(),
            latency_p50_ms: pct(0.5),
            latency_p90_ms: pct(0.9),
            latency_frames: l.len(),
        }
    }
}

impl Snapshot {
    /// The warnings of `kind`.
    pub fn warnings_of(&self, kind: &str) -> u64 {
        self.warnings.get(kind).copied().unwrap_or(0)
    }

    /// One log line.
    pub fn line(&self) -> String {
        let w: Vec<String> = self.warnings.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let lat = match (self.latency_p50_ms, self.latency_p90_ms) {
            (Some(a), Some(b)) => format!("latency p50 {a:.0} ms p90 {b:.0} ms over {} frames", self.latency_frames),
            _ => "no latency yet".into(),
        };
        format!(
            "received {} images ({} depth), processed {}, published {}, dropped {} (busy) + {} (no depth match), warnings [{}], {lat}",
            self.received,
            self.depth_received,
            self.processed,
            self.published,
            self.dropped_busy,
            self.dropped_unpaired,
            w.join(" ")
        )
    }
}
