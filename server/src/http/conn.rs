//! Connections of `freespace serve`: the accept loop (HTTP/1.1 over hyper), a cap on open
//! connections, inactivity timeouts per connection and a deadline for shutting down.
//!
//! `axum::serve` sets no timeout and no connection limit, hence this loop. hyper's own
//! `header_read_timeout` is not used: hyper starts that clock whenever a connection waits for a
//! request head, between keep-alive requests too, so one number would govern both a slow head
//! and an idle keep-alive connection. A watchdog per connection tells them apart:
//!
//! - `header`: no complete request head within `header_timeout` of the accept (idle sockets,
//!   partial heads), or of the first byte of a later head on a kept-alive connection;
//! - `keep_alive`: no byte of a new request within `keep_alive_timeout` of the last response;
//! - while a request is being handled, the request's own limits apply instead (`--body-timeout`
//!   in [`super::segment`], `--request-timeout` in [`super::router`]).
//!
//! A connection is closed with hyper's graceful shutdown (an idle one closes at once, a response
//! being written is finished first); one that has still not closed [`CLOSE_GRACE`] later is
//! dropped (`close`: a client that does not read its response). Beyond `max_connections` a new
//! connection gets a canned 503 JSON answer and is closed without being read. On shutdown the
//! listener closes, every connection is asked to finish, and those still open after
//! `shutdown_grace` are dropped (`shutdown`). Each of these closes is counted in
//! `freespace_connections_closed_total{reason}`.
//!
//! Only HTTP/1.1 (and 1.0) is served: `axum::serve` also took HTTP/2 with prior knowledge, which
//! neither browsers nor `curl` use on plain HTTP, and one request at a time per connection keeps
//! the watchdog's notion of "idle" exact.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::extract::ConnectInfo;
use axum::Router;
use hyper::body::Incoming;
use hyper::server::conn::http1;
use hyper_util::rt::TokioIo;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;
use tokio::time::Instant;
use tower::ServiceExt as _;

use super::error::ErrorBody;
use super::metrics::Metrics;

/// Connection settings (`freespace serve` flags; `None` = no limit).
#[derive(Debug, Clone)]
pub struct ConnLimits {
    /// `--header-timeout`: a request head must be complete this long after the accept (or after
    /// its first byte on a kept-alive connection).
    pub header_timeout: Option<Duration>,
    /// `--keep-alive-timeout`: an idle kept-alive connection is closed after this long.
    pub keep_alive_timeout: Option<Duration>,
    /// `--max-connections`: connections served at once.
    pub max_connections: usize,
    /// `--shutdown-grace`: how long open connections may finish after SIGTERM.
    pub shutdown_grace: Duration,
}

/// How long a connection being closed for inactivity may take to flush before it is dropped.
pub const CLOSE_GRACE: Duration = Duration::from_secs(1);

/// hyper's read buffer, and so the largest request head it parses (larger: hyper's own
/// bodyless 431). Above the limits [`super::router`] answers with JSON (16 KiB of headers,
/// 8 KiB of URI), so those answers come from us.
pub const MAX_HEAD_BYTES: usize = 64 * 1024;

/// Header fields hyper parses (more: hyper's own bodyless 431); above the 100 that
/// [`super::router`] answers with JSON.
pub const MAX_HEADERS: usize = 200;

/// What the watchdog samples: maintained by the socket wrapper and the service.
#[derive(Debug, Default)]
struct Activity {
    /// Requests between head parsed and response produced (0 or 1 with HTTP/1).
    in_flight: AtomicUsize,
    /// Requests started on this connection.
    requests: AtomicU64,
    /// Bytes read from the socket.
    bytes_read: AtomicU64,
}

/// The socket, counting the bytes read for the watchdog.
struct Counted {
    inner: TcpStream,
    act: Arc<Activity>,
}

impl AsyncRead for Counted {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let res = Pin::new(&mut self.inner).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = res {
            let n = buf.filled().len().saturating_sub(before) as u64;
            self.act.bytes_read.fetch_add(n, Ordering::Relaxed);
        }
        res
    }
}

impl AsyncWrite for Counted {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// Marks a request in flight (for the watchdog and `freespace_requests_in_flight`) for as long
/// as the service future lives.
struct Busy(Arc<Activity>, Arc<Metrics>);

impl Busy {
    fn start(act: Arc<Activity>, metrics: Arc<Metrics>) -> Busy {
        act.requests.fetch_add(1, Ordering::Relaxed);
        act.in_flight.fetch_add(1, Ordering::Relaxed);
        metrics.requests_in_flight.fetch_add(1, Ordering::Relaxed);
        Busy(act, metrics)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::Relaxed);
        self.1.requests_in_flight.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The inactivity clock of one connection, sampled on a timer (see the module docs).
#[derive(Debug)]
struct Watchdog {
    /// Accept time, or the last time a request was seen in flight.
    idle_since: Instant,
    /// `Activity::requests` at that time.
    seen_requests: u64,
    /// `Activity::bytes_read` at that time.
    read_mark: u64,
    /// When bytes of a next request head were first seen.
    head_since: Option<Instant>,
}

impl Watchdog {
    fn new(now: Instant) -> Watchdog {
        Watchdog {
            idle_since: now,
            seen_requests: 0,
            read_mark: 0,
            head_since: None,
        }
    }

    /// The timeout that has run out at `now`, if any: `header` or `keep_alive`.
    fn expired(&mut self, act: &Activity, limits: &ConnLimits, now: Instant) -> Option<&'static str> {
        let requests = act.requests.load(Ordering::Relaxed);
        let read = act.bytes_read.load(Ordering::Relaxed);
        if act.in_flight.load(Ordering::Relaxed) > 0 || requests != self.seen_requests {
            // A request is being handled, or one came and went since the last look.
            self.idle_since = now;
            self.seen_requests = requests;
            self.read_mark = read;
            self.head_since = None;
            return None;
        }
        if self.head_since.is_none() && read > self.read_mark {
            self.head_since = Some(now);
        }
        let (since, limit, reason) = match (requests, self.head_since) {
            // The first head is timed from the accept, so an idle socket counts too.
            (0, _) => (self.idle_since, limits.header_timeout, "header"),
            (_, Some(t)) => (t, limits.header_timeout, "header"),
            (_, None) => (self.idle_since, limits.keep_alive_timeout, "keep_alive"),
        };
        match limit {
            Some(l) if now.saturating_duration_since(since) >= l => Some(reason),
            _ => None,
        }
    }
}

/// How often the watchdog looks: an eighth of the shortest timeout, within 10..=250 ms.
fn tick_interval(limits: &ConnLimits) -> Option<Duration> {
    let shortest = [limits.header_timeout, limits.keep_alive_timeout].into_iter().flatten().min()?;
    Some((shortest / 8).clamp(Duration::from_millis(10), Duration::from_millis(250)))
}

/// Decrements `freespace_connections_open` when a connection task ends or is aborted.
struct OpenGuard(Arc<Metrics>);

impl Drop for OpenGuard {
    fn drop(&mut self) {
        self.0.connections_open.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The answer to a connection beyond the cap: 503 with the usual JSON error body.
fn refusal(max_connections: usize) -> Vec<u8> {
    let body = serde_json::to_string(&ErrorBody {
        error: "too_many_connections".into(),
        message: format!("the server already has {max_connections} open connections (--max-connections); retry shortly"),
        status: 503,
    })
    .unwrap_or_default();
    format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Serves one connection until it ends, times out or is stopped.
async fn serve_conn(
    stream: TcpStream,
    peer: SocketAddr,
    router: Router,
    limits: Arc<ConnLimits>,
    metrics: Arc<Metrics>,
    mut stop: watch::Receiver<bool>,
) {
    let act = Arc::new(Activity::default());
    let io = TokioIo::new(Counted {
        inner: stream,
        act: act.clone(),
    });
    let svc_act = act.clone();
    let svc_metrics = metrics.clone();
    let svc = hyper::service::service_fn(move |req: hyper::Request<Incoming>| {
        let busy = Busy::start(svc_act.clone(), svc_metrics.clone());
        let mut req = req.map(Body::new);
        req.extensions_mut().insert(ConnectInfo(peer));
        let router = router.clone();
        async move {
            let resp = router.oneshot(req).await;
            drop(busy);
            resp
        }
    });
    let mut builder = http1::Builder::new();
    builder
        .max_buf_size(MAX_HEAD_BYTES)
        .max_headers(MAX_HEADERS)
        .header_read_timeout(None);
    let conn = builder.serve_connection(io, svc);
    tokio::pin!(conn);
    let tick = tick_interval(&limits);
    let mut ticker = tokio::time::interval(tick.unwrap_or(Duration::from_secs(3600)));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut dog = Watchdog::new(Instant::now());
    let mut closing: Option<Instant> = None;
    let mut stopping = false;
    loop {
        tokio::select! {
            res = conn.as_mut() => {
                if let Err(e) = res {
                    tracing::debug!(%peer, "connection ended: {e}");
                }
                break;
            }
            _ = ticker.tick(), if tick.is_some() || closing.is_some() => {
                let now = Instant::now();
                if let Some(deadline) = closing {
                    if now >= deadline {
                        tracing::debug!(%peer, "dropping a connection that did not finish closing");
                        metrics.connection_closed("close");
                        break;
                    }
                    continue;
                }
                if let Some(reason) = dog.expired(&act, &limits, now) {
                    tracing::debug!(%peer, reason, "closing an inactive connection");
                    metrics.connection_closed(reason);
                    conn.as_mut().graceful_shutdown();
                    closing = Some(now + CLOSE_GRACE);
                }
            }
            _ = stop.changed(), if !stopping => {
                stopping = true;
                conn.as_mut().graceful_shutdown();
            }
        }
    }
}

fn is_connection_error(e: &std::io::Error) -> bool {
    use std::io::ErrorKind as K;
    matches!(
        e.kind(),
        K::ConnectionRefused | K::ConnectionAborted | K::ConnectionReset
    )
}

/// Accepts connections on `listener` and serves `router` on them until `shutdown` resolves,
/// then gives open connections `limits.shutdown_grace` to finish and drops the rest.
pub async fn run(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    metrics: Arc<Metrics>,
    shutdown: impl Future<Output = ()>,
) {
    let limits = Arc::new(limits);
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let refused = refusal(limits.max_connections);
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut conns = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            Some(_) = conns.join_next(), if !conns.is_empty() => {}
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => match slots.clone().try_acquire_owned() {
                    Ok(permit) => {
                        metrics.connections_accepted.fetch_add(1, Ordering::Relaxed);
                        metrics.connections_open.fetch_add(1, Ordering::Relaxed);
                        let open = OpenGuard(metrics.clone());
                        let task = serve_conn(stream, peer, router.clone(), limits.clone(), metrics.clone(), stop_rx.clone());
                        conns.spawn(async move {
                            task.await;
                            drop(open);
                            drop(permit);
                        });
                    }
                    Err(_) => {
                        metrics.connections_refused.fetch_add(1, Ordering::Relaxed);
                        tracing::debug!(%peer, "refused: --max-connections reached");
                        // Nothing has been read, so the close is a FIN after the answer.
                        let _ = stream.try_write(&refused);
                    }
                },
                Err(e) => {
                    if !is_connection_error(&e) {
                        // E.g. out of file descriptors: back off instead of spinning.
                        tracing::error!("accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                }
            }
        }
    }
    drop(listener);
    let _ = stop_tx.send(true);
    if !conns.is_empty() {
        tracing::info!(
            open = conns.len(),
            grace_s = limits.shutdown_grace.as_secs_f64(),
            "waiting for open connections"
        );
    }
    let drained = tokio::time::timeout(limits.shutdown_grace, async {
        while conns.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tracing::warn!(
            dropped = conns.len(),
            "dropping connections still open after --shutdown-grace"
        );
        for _ in 0..conns.len() {
            metrics.connection_closed("shutdown");
        }
        conns.shutdown().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(header: u64, keep: u64) -> ConnLimits {
        ConnLimits {
            header_timeout: Some(Duration::from_secs(header)),
            keep_alive_timeout: Some(Duration::from_secs(keep)),
            max_connections: 4,
            shutdown_grace: Duration::from_secs(1),
        }
    }

    #[test]
    fn watchdog_times_heads_from_the_accept_and_keep_alive_from_the_last_response() {
        let t0 = Instant::now();
        let s = |n: u64| t0 + Duration::from_secs(n);
        let l = limits(10, 30);
        let act = Activity::default();
        let mut d = Watchdog::new(t0);
        // Idle fresh socket: the header clock runs from the accept.
        assert_eq!(d.expired(&act, &l, s(9)), None);
        act.bytes_read.store(20, Ordering::Relaxed);
        assert_eq!(d.expired(&act, &l, s(10)), Some("header"));
        // A request in flight stops every clock.
        act.requests.store(1, Ordering::Relaxed);
        act.in_flight.store(1, Ordering::Relaxed);
        assert_eq!(d.expired(&act, &l, s(100)), None);
        act.in_flight.store(0, Ordering::Relaxed);
        // Idle after the response: keep-alive clock, longer than the header one.
        assert_eq!(d.expired(&act, &l, s(120)), None);
        assert_eq!(d.expired(&act, &l, s(129)), None);
        assert_eq!(d.expired(&act, &l, s(130)), Some("keep_alive"));
        // Bytes of a next head: the header clock starts at the first byte seen.
        let act = Activity::default();
        let mut d = Watchdog::new(t0);
        act.requests.store(1, Ordering::Relaxed);
        assert_eq!(d.expired(&act, &l, s(1)), None); // sees request 1 come and go
        act.bytes_read.store(40, Ordering::Relaxed);
        assert_eq!(d.expired(&act, &l, s(25)), None); // head starts at 25 s
        assert_eq!(d.expired(&act, &l, s(34)), None);
        assert_eq!(d.expired(&act, &l, s(35)), Some("header"));
    }

    #[test]
    fn no_timeouts_means_no_watchdog() {
        let l = ConnLimits {
            header_timeout: None,
            keep_alive_timeout: None,
            max_connections: 1,
            shutdown_grace: Duration::ZERO,
        };
        assert_eq!(tick_interval(&l), None);
        let act = Activity::default();
        let t0 = Instant::now();
        let mut d = Watchdog::new(t0);
        assert_eq!(d.expired(&act, &l, t0 + Duration::from_secs(1_000_000)), None);
        assert_eq!(
            tick_interval(&limits(10, 30)),
            Some(Duration::from_millis(250))
        );
    }

    #[test]
    fn refusal_is_a_complete_json_response() {
        let r = String::from_utf8(refusal(7)).expect("utf8");
        let (head, body) = r.split_once("\r\n\r\n").expect("head");
        assert!(head.starts_with("HTTP/1.1 503 "));
        assert!(head.contains(&format!("content-length: {}", body.len())));
        let j: serde_json::Value = serde_json::from_str(body).expect("json");
        assert_eq!(j["error"], "too_many_connections");
        assert_eq!(j["status"], 503);
        assert!(j["message"].as_str().is_some_and(|m| m.contains('7')));
    }
}
