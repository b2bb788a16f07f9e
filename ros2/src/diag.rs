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

/// The status of the node since `previous` (the last period's counters): WARN when frames were
/// dropped or rejected in between, else OK; the values are the running totals and latencies.
pub fn status(node: &str, now: &Snapshot, previous: &Snapshot, period_s: f64) -> DiagnosticStatus {
    let dropped = (now.dropped_busy + now.dropped_unpaired)
        .saturating_sub(previous.dropped_busy + previous.dropped_unpaired);
    let warned = now
        .warnings_total()
        .saturating_sub(previous.warnings_total());
    let processed = now.processed.saturating_sub(previous.processed);
    let (level, message) = if dropped > 0 || warned > 0 {
        (WARN, format!("{dropped} frames dropped and {warned} rejected or failed in the last {period_s:.1} s ({processed} processed)"))
    } else if now.received == 0 {
        (OK, "waiting for images".to_string())
    } else {
        (
            OK,
            format!("{processed} frames processed in the last {period_s:.1} s"),
        )
    };
    let mut values: Vec<KeyValue> = Vec::new();
    let mut kv = |k: &str, v: String| {
        values.push(KeyValue {
            key: k.to_string(),
            value: v,
        })
    };
    kv("received", now.received.to_string());
    kv("depth_received", now.depth_received.to_string());
    kv("camera_info_received", now.camera_info_received.to_string());
    kv("processed", now.processed.to_string());
    kv("published", now.published.to_string());
    kv("grids_published", now.grids_published.to_string());
    kv("dropped_busy", now.dropped_busy.to_string());
    kv("dropped_no_depth_match", now.dropped_unpaired.to_string());
    kv("warnings", now.warnings_total().to_string());
    for (k, v) in &now.warnings {
        kv(&format!("warnings.{k}"), v.to_string());
    }
    for (k, v) in &now.planes {
        kv(&format!("grid_plane.{k}"), v.to_string());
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
    fn warn_when_frames_were_dropped_or_rejected_in_the_period() {
        let s = Stats::default();
        let first = s.snapshot();
        let st = status("/freespace", &first, &Snapshot::default(), 1.0);
        assert_eq!((st.level, st.message.as_str()), (OK, "waiting for images"));
        Stats::inc(&s.received);
        Stats::inc(&s.processed);
        s.stage("total", 80.0);
        let second = s.snapshot();
        let st = status("/freespace", &second, &first, 1.0);
        assert_eq!(st.level, OK);
        assert!(st.name.starts_with("/freespace"));
        let v = |st: &DiagnosticStatus, k: &str| {
            st.values
                .iter()
                .find(|kv| kv.key == k)
                .map(|kv| kv.value.clone())
        };
        assert_eq!(v(&st, "received").as_deref(), Some("1"));
        assert_eq!(v(&st, "latency.total.p50_ms").as_deref(), Some("80.0"));
        Stats::inc(&s.dropped_busy);
        let third = s.snapshot();
        assert_eq!(status("/freespace", &third, &second, 1.0).level, WARN);
        // Nothing new since: OK again.
        assert_eq!(status("/freespace", &s.snapshot(), &third, 1.0).level, OK);
        s.warn("bad_encoding");
        let st = status("/freespace", &s.snapshot(), &third, 1.0);
        assert_eq!(
            (st.level, v(&st, "warnings.bad_encoding").as_deref()),
            (WARN, Some("1"))
        );
    }
}
