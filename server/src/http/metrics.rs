//! Prometheus text exposition, hand-rolled: request counts by route and status, latency
//! histograms per route and per pipeline stage, queue depth and busy workers, requests in
//! flight, open, refused and timed-out connections.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::Mutex;

use freespace_labeller::metrics::Histogram;

/// Server metrics.
#[derive(Debug, Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    latency: Mutex<BTreeMap<String, Histogram>>,
    stages: Mutex<BTreeMap<String, Histogram>>,
    /// Jobs waiting for a worker.
    pub queue_depth: AtomicI64,
    /// Workers running a job.
    pub busy: AtomicI64,
    /// Jobs refused because the queue was full.
    pub rejected: AtomicU64,
    /// Connections being served.
    pub connections_open: AtomicI64,
    /// Requests whose head has been read and whose response is not yet produced (a test or
    /// a load balancer can wait on it instead of sleeping).
    pub requests_in_flight: AtomicI64,
    /// Connections accepted and served.
    pub connections_accepted: AtomicU64,
    /// Connections closed at once because `--max-connections` were open.
    pub connections_refused: AtomicU64,
    /// Connections closed by a timeout, by kind (`header`, `keep_alive`, `close`, `shutdown`).
    connections_closed: Mutex<BTreeMap<&'static str, u64>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Metrics {
    /// Counts one finished request.
    pub fn request(&self, route: &str, status: u16, secs: f64) {
        *lock(&self.requests).entry((route.to_string(), status)).or_default() += 1;
        lock(&self.latency).entry(route.to_string()).or_default().observe(secs);
    }

    /// Counts one connection closed by the server for `reason` (see [`Metrics`]'s field docs).
    pub fn connection_closed(&self, reason: &'static str) {
        *lock(&self.connections_closed).entry(reason).or_default() += 1;
    }

    /// Records one stage duration (milliseconds).
    pub fn stage(&self, stage: &str, ms: f64) {
        lock(&self.stages)
            .entry(stage.to_string())
            .or_default()
            .observe(ms / 1e3);
    }

    /// The Prometheus text format.
    pub fn render(&self, workers: usize, ready: usize, queue_capacity: usize) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# HELP freespace_requests_total HTTP requests by route and status.");
        let _ = writeln!(s, "# TYPE freespace_requests_total counter");
        for ((route, status), n) in lock(&self.requests).iter() {
            let _ = writeln!(
                s,
                "freespace_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}"
            );
        }
        hist(
            &mut s,
            "freespace_request_duration_seconds",
            "HTTP request latency by route.",
            "route",
            &lock(&self.latency),
        );
        hist(
            &mut s,
            "freespace_stage_duration_seconds",
            "Time per stage of POST /segment.",
            "stage",
            &lock(&self.stages),
        );
        let gauges = [
            (
                "freespace_queue_depth",
                "Jobs waiting for a worker.",
                self.queue_depth.load(Ordering::Relaxed),
            ),
            (
                "freespace_queue_capacity",
                "Queue capacity (--queue).",
                queue_capacity as i64,
            ),
            (
                "freespace_workers_busy",
                "Workers running a job.",
                self.busy.load(Ordering::Relaxed),
            ),
            ("freespace_workers", "Worker threads (--workers).", workers as i64),
            (
                "freespace_workers_ready",
                "Workers whose models are loaded.",
                ready as i64,
            ),
            (
                "freespace_connections_open",
                "Connections being served.",
                self.connections_open.load(Ordering::Relaxed),
            ),
            (
                "freespace_requests_in_flight",
                "Requests read and not yet answered, this one included.",
                self.requests_in_flight.load(Ordering::Relaxed),
            ),
        ];
        for (name, help, v) in gauges {
            let _ = writeln!(s, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
        let _ = writeln!(
            s,
            "# HELP freespace_rejected_total Requests answered 503 because the queue was full.\n# TYPE freespace_rejected_total counter\nfreespace_rejected_total {}",
            self.rejected.load(Ordering::Relaxed)
        );
        let counters = [
            (
                "freespace_connections_accepted_total",
                "Connections accepted and served.",
                self.connections_accepted.load(Ordering::Relaxed),
            ),
            (
                "freespace_connections_refused_total",
                "Connections closed at once because --max-connections were open.",
                self.connections_refused.load(Ordering::Relaxed),
            ),
        ];
        for (name, help, v) in counters {
            let _ = writeln!(s, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        }
        let _ = writeln!(
            s,
            "# HELP freespace_connections_closed_total Connections the server closed: header (no complete request head within --header-timeout), keep_alive (idle past --keep-alive-timeout), close (did not finish closing), shutdown (still open when --shutdown-grace ran out).\n# TYPE freespace_connections_closed_total counter"
        );
        for (reason, n) in lock(&self.connections_closed).iter() {
            let _ = writeln!(s, "freespace_connections_closed_total{{reason=\"{reason}\"}} {n}");
        }
        s
    }
}

fn hist(s: &mut String, name: &str, help: &str, label: &str, h: &BTreeMap<String, Histogram>) {
    let _ = writeln!(s, "# HELP {name} {help}\n# TYPE {name} histogram");
    for (key, hh) in h {
        hh.write_series(s, name, label, key);
    }
}
