//! Health for operators: `/diagnostics` (`diagnostic_msgs/DiagnosticArray`, one status per
//! period built from the counters) and, with `metrics_port`, a plain HTTP listener that serves
//! the same counters as Prometheus text on `GET /metrics`.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};

use crate::msg::{DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time};
use crate::stats::{Snapshot, Stats};

/// `DiagnosticStatus.level` OK.
pub const OK: u8 = 0;
/// `DiagnosticStatus.level` WARN.
pub const WARN: u8 = 1;

/// What `/diagnostics` holds the node to, and names.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Health {
    /// WARN when the published rate falls below this while the camera delivers at least as much,
    /// Hz (0: off).
    pub min_rate_hz: f64,
    /// WARN when the median receipt-to-publish latency of the recent frames exceeds this, ms
    /// (0: off).
    pub max_latency_ms: f64,
    /// What labels the frames (the segmenter, or the labeller's models).
    pub engine: String,
}

/// The status of the node since `previous` (the last period's counters). WARN when frames were
/// rejected or failed in between, when the published rate fell below `health.min_rate_hz`
/// while the camera delivered at least that, or when the median latency exceeds
/// `health.max_latency_ms`; else OK. Frames replaced by a newer one while every worker was busy
/// are the designed behaviour (the node labels the freshest frame), reported but not a warning.
pub fn status(node: &str, now: &Snapshot, previous: &Snapshot, period_s: f64, health: &Health) -> DiagnosticStatus {
    let replaced = now.dropped_busy.saturating_sub(previous.dropped_busy);
    let unpaired = now.dropped_unpaired.saturating_sub(previous.dropped_unpaired);
    let warned = now.warnings_total().saturating_sub(previous.warnings_total());
    let processed = now.processed.saturating_sub(previous.processed);
    let period = period_s.max(1e-3);
    let received_hz = now.received.saturating_sub(previous.received) as f64 / period;
    let published_hz = now.published.saturating_sub(previous.published) as f64 / period;
    let mut problems = Vec::new();
    if warned > 0 {
        let kinds: Vec<String> = now
            .warnings
            .iter()
            .filter_map(|(k, v)| {
                let d = v.saturating_sub(previous.warnings_of(k));
                (d > 0).then(|| format!("{k} {d}"))
            })
            .collect();
        problems.push(format!("{warned} rejected or failed ({})", kinds.join(", ")));
    }
    if health.min_rate_hz > 0.0 && received_hz >= health.min_rate_hz && published_hz < health.min_rate_hz {
        problems.push(format!("published {published_hz:.2} Hz, below min_rate_hz {} (camera {received_hz:.1} Hz)", health.min_rate_hz));
    }
    if let Some(p50) = now.latency_p50_ms.filter(|&l| health.max_latency_ms > 0.0 && l > health.max_latency_ms) {
        problems.push(format!("median latency {p50:.0} ms, above max_latency_ms {}", health.max_latency_ms));
    }
    let tail = format!(
        "{processed} processed, {published_hz:.2} Hz published from {received_hz:.1} Hz received, {replaced} replaced by newer frames{} in the last {period_s:.1} s",
        if unpaired > 0 { format!(", {unpaired} without a depth match") } else { String::new() }
    );
    let (level, message) = if !problems.is_empty() {
        (WARN, format!("{}; {tail}", problems.join("; ")))
    } else if now.received == 0 {
        (OK, "waiting for images".to_string())
    } else {
        (OK, tail)
    };
    let mut values: Vec<KeyValue> = Vec::new();
    let mut kv = |k: &str, v: String| {
        values.push(KeyValue {
            key: k.to_string(),
            value: v,
        })
    };
    kv("engine", health.engine.clone());
    kv("mount", now.mount.clone().unwrap_or_else(|| "parameters".into()));
    kv("rate.received_hz", format!("{received_hz:.2}"));
    kv("rate.published_hz", format!("{published_hz:.2}"));
    kv("received", now.received.to_string());
    kv("depth_received", now.depth_received.to_string());
    kv("camera_info_received", now.camera_info_received.to_string());
    kv("processed", now.processed.to_string());
    kv("published", now.published.to_string());
    kv("grids_published", now.grids_published.to_string());
    kv("clouds_published", now.clouds_published.to_string());
    kv("dropped_busy", now.dropped_busy.to_string());
    kv("dropped_no_depth_match", now.dropped_unpaired.to_string());
    kv("warnings", now.warnings_total().to_string());
    for (k, v) in &now.warnings {
        kv(&format!("warnings.{k}"), v.to_string());
    }
    for (k, v) in &now.planes {
        kv(&format!("grid_plane.{k}"), v.to_string());
    }
    for (k, v) in &now.decisions {
        kv(&format!("plane.{k}"), v.to_string());
    }
    for (k, v) in &now.learn {
        kv(&format!("learn.{k}"), if v.is_finite() { format!("{v}") } else { "n/a".into() });
    }
    for (stage, l) in &now.stages {
        kv(
            &format!("latency.{stage}.p50_ms"),
            format!("{:.1}", l.p50_ms),
        );
        kv(
            &format!("latency.{stage}.p95_ms"),
            format!("{:.1}", l.p95_ms),
        );
    }
    DiagnosticStatus {
        level,
        name: format!("{node}: free-space labelling"),
        message,
        hardware_id: "freespace".into(),
        values,
    }
}

/// One `DiagnosticArray` stamped now.
pub fn array(status: DiagnosticStatus) -> DiagnosticArray {
    DiagnosticArray {
        header: Header {
            stamp: Time::now(),
            frame_id: String::new(),
        },
        status: vec![status],
    }
}

/// A `/metrics` listener on its own thread; stops with the node.
pub struct MetricsServer {
    /// The bound address (port 0 asks the system for one).
    pub addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MetricsServer {
    /// Listens on `0.0.0.0:port` (every interface, as a Prometheus scrape target).
    pub fn start(port: u16, stats: Arc<Stats>, workers: usize) -> Result<Self> {
        let listener =
            TcpListener::bind(("0.0.0.0", port)).with_context(|| format!("metrics port {port}"))?;
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let thread = std::thread::Builder::new()
            .name("freespace-ros2-metrics".into())
            .spawn(move || {
                while !st.load(Ordering::SeqCst) {
                    match listener.accept() {
                        Ok((conn, _)) => serve(conn, &stats, workers),
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                            std::thread::sleep(Duration::from_millis(50))
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(50)),
                    }
                }
            })?;
        Ok(Self {
            addr,
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Answers one request (HTTP/1.x, then closes): `GET /metrics` 200, another path 404, another
/// method 405. A client that sends nothing within 2 s is dropped.
fn serve(mut conn: TcpStream, stats: &Stats, workers: usize) {
    let _ = conn.set_nonblocking(false);
    let _ = conn.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = conn.set_write_timeout(Some(Duration::from_secs(2)));
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    // The request line and headers; the body (there is none for GET) is ignored.
    while !buf.windows(4).any(|w| w == b"\r\n\r\n") && buf.len() < 16 * 1024 {
        match conn.read(&mut chunk) {
            Ok(0) | Err(_) => break,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
        }
    }
    let head = String::from_utf8_lossy(&buf);
    let mut parts = head.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let path = path.split('?').next().unwrap_or("");
    let (status, ctype, body) = match (method, path) {
        ("GET", "/metrics") => (
            "200 OK",
            "text/plain; version=0.0.4",
            stats.prometheus(workers),
        ),
        ("GET", _) => (
            "404 Not Found",
            "text/plain",
            "not found: the node serves /metrics only\n".to_string(),
        ),
        _ => (
            "405 Method Not Allowed",
            "text/plain",
            "GET /metrics\n".to_string(),
        ),
    };
    let _ = write!(conn, "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}", body.len());
    let _ = conn.flush();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(addr: SocketAddr, req: &str) -> String {
        let mut c = TcpStream::connect(("127.0.0.1", addr.port())).unwrap();
        c.write_all(req.as_bytes()).unwrap();
        let mut s = String::new();
        c.read_to_string(&mut s).unwrap();
        s
    }

    #[test]
    fn metrics_over_http() {
        let stats = Arc::new(Stats::default());
        Stats::inc(&stats.received);
        Stats::inc(&stats.received);
        stats.stage("label", 120.0);
        let m = MetricsServer::start(0, stats.clone(), 1).unwrap();
        let r = get(m.addr, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");
        assert!(r.starts_with("HTTP/1.1 200 OK\r\n"), "{r}");
        assert!(
            r.contains("\nfreespace_ros2_images_received_total 2\n"),
            "{r}"
        );
        assert!(
            r.contains("freespace_stage_duration_seconds_bucket{stage=\"label\",le=\"0.25\"} 1"),
            "{r}"
        );
        assert!(get(m.addr, "GET / HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 404"));
        assert!(get(m.addr, "POST /metrics HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 405"));
        // A client that sends garbage or nothing does not stop the listener.
        drop(TcpStream::connect(("127.0.0.1", m.addr.port())).unwrap());
        assert!(get(m.addr, "\x00\x01\r\n\r\n").starts_with("HTTP/1.1 405"));
        assert!(get(m.addr, "GET /metrics HTTP/1.0\r\n\r\n").contains("freespace_workers 1"));
    }

    #[test]
    fn warn_on_rejected_frames_a_low_rate_or_a_high_latency_not_on_replaced_frames() {
        let h = Health { min_rate_hz: 1.0, max_latency_ms: 500.0, engine: "method model: segmenter x (257x257, float)".into() };
        let s = Stats::default();
        let first = s.snapshot();
        let st = status("/freespace", &first, &Snapshot::default(), 1.0, &h);
        assert_eq!((st.level, st.message.as_str()), (OK, "waiting for images"));
        let v = |st: &DiagnosticStatus, k: &str| st.values.iter().find(|kv| kv.key == k).map(|kv| kv.value.clone());
        assert_eq!(v(&st, "engine").as_deref(), Some("method model: segmenter x (257x257, float)"));
        assert_eq!(v(&st, "mount").as_deref(), Some("parameters"));
        // A 30 Hz camera, 5 frames labelled and published, 25 replaced by newer ones: by design.
        for _ in 0..30 {
            Stats::inc(&s.received);
        }
        for _ in 0..5 {
            Stats::inc(&s.processed);
            Stats::inc(&s.published);
        }
        for _ in 0..25 {
            Stats::inc(&s.dropped_busy);
        }
        s.stage("total", 80.0);
        let second = s.snapshot();
        let st = status("/freespace", &second, &first, 1.0, &h);
        assert_eq!(st.level, OK, "{}", st.message);
        assert!(st.message.contains("25 replaced by newer frames") && st.message.contains("5.00 Hz published"), "{}", st.message);
        assert_eq!(v(&st, "latency.total.p50_ms").as_deref(), Some("80.0"));
        assert_eq!(v(&st, "rate.published_hz").as_deref(), Some("5.00"));
        // The camera delivers 30 Hz but nothing is published: below min_rate_hz.
        for _ in 0..30 {
            Stats::inc(&s.received);
        }
        let third = s.snapshot();
        let st = status("/freespace", &third, &second, 1.0, &h);
        assert_eq!(st.level, WARN);
        assert!(st.message.contains("below min_rate_hz 1"), "{}", st.message);
        // A slow camera (0.5 Hz) is not the node's fault.
        Stats::inc(&s.received);
        Stats::inc(&s.published);
        let fourth = s.snapshot();
        assert_eq!(status("/freespace", &fourth, &third, 2.0, &h).level, OK);
        // A rejected frame.
        s.warn("bad_encoding");
        let st = status("/freespace", &s.snapshot(), &fourth, 1.0, &h);
        assert_eq!((st.level, v(&st, "warnings.bad_encoding").as_deref()), (WARN, Some("1")));
        assert!(st.message.contains("bad_encoding 1"), "{}", st.message);
        // The median latency above max_latency_ms.
        for _ in 0..5 {
            s.stage("total", 900.0);
        }
        let fifth = s.snapshot();
        let st = status("/freespace", &fifth, &fifth, 1.0, &h);
        assert_eq!(st.level, WARN);
        assert!(st.message.contains("above max_latency_ms 500"), "{}", st.message);
        assert_eq!(status("/freespace", &fifth, &fifth, 1.0, &Health { max_latency_ms: 0.0, ..h.clone() }).level, OK);
    }
}
