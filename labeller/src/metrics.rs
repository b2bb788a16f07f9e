//! Prometheus latency histograms shared by `freespace serve`'s `/metrics` and the ROS 2 node's
//! `--metrics-port`, so both front ends export the same buckets and text format.

use std::fmt::Write as _;

/// Histogram bucket bounds, seconds: 1 ms to 30 s, covering a model stage to a slow request.
pub const LATENCY_BUCKETS_S: [f64; 14] = [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];

/// A cumulative Prometheus histogram over [`LATENCY_BUCKETS_S`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Histogram {
    /// Observations at or below each bound.
    pub counts: [u64; LATENCY_BUCKETS_S.len()],
    /// Observations.
    pub count: u64,
    /// Sum of the observations, seconds.
    pub sum: f64,
}

impl Histogram {
    /// Adds one observation of `secs` seconds.
    pub fn observe(&mut self, secs: f64) {
        for (i, b) in LATENCY_BUCKETS_S.iter().enumerate() {
            if secs <= *b {
                self.counts[i] += 1;
            }
        }
        self.count += 1;
        self.sum += secs;
    }

    /// Appends the `_bucket`, `_sum` and `_count` series of metric `name` with the label
    /// `label="key"` (the `# HELP` / `# TYPE` lines are the caller's).
    pub fn write_series(&self, out: &mut String, name: &str, label: &str, key: &str) {
        for (b, c) in LATENCY_BUCKETS_S.iter().zip(self.counts.iter()) {
            let _ = writeln!(out, "{name}_bucket{{{label}=\"{key}\",le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{{label}=\"{key}\",le=\"+Inf\"}} {}", self.count);
        let _ = writeln!(out, "{name}_sum{{{label}=\"{key}\"}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{label}=\"{key}\"}} {}", self.count);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_cumulative_and_the_text_is_prometheus() {
        let mut h = Histogram::default();
        h.observe(0.004);
        h.observe(2.0);
        assert_eq!(h.counts[1], 0);
        assert_eq!(h.counts[2], 1, "0.004 s is at or below 5 ms");
        assert_eq!(*h.counts.last().unwrap(), 2);
        let mut s = String::new();
        h.write_series(&mut s, "x_seconds", "stage", "label");
        assert!(s.contains("x_seconds_bucket{stage=\"label\",le=\"0.005\"} 1\n"), "{s}");
        assert!(s.contains("x_seconds_bucket{stage=\"label\",le=\"+Inf\"} 2\n"));
        assert!(s.contains("x_seconds_sum{stage=\"label\"} 2.004\n"));
        assert!(s.contains("x_seconds_count{stage=\"label\"} 2\n"));
    }
}
