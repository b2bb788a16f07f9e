//! `freespace serve` arguments (flags, or `FREESPACE_*` environment variables).

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;
use freespace_server::http::{default_web_dir, defaults, limit_secs, Timeouts};
use freespace_server::{ServeConfig, ServeError};

use super::ModelsDir;

/// A count ≥ 1.
fn at_least_one(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(v) if v >= 1 => Ok(v),
        _ => Err(format!("'{s}' is not a whole number ≥ 1")),
    }
}

/// A number of seconds (decimals allowed, `0` = no limit where a flag says so).
fn secs(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=1e7).contains(&v) => Ok(v),
        _ => Err(format!("'{s}' is not a number of seconds (0..=10000000, decimals allowed)")),
    }
}

/// `freespace serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Listen address.
    #[arg(long, env = "FREESPACE_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    #[command(flatten)]
    pub models: ModelsDir,
    /// Static files served at / (default: <repo>/web).
    #[arg(long, env = "FREESPACE_WEB")]
    pub web: Option<PathBuf>,
    /// ONNX Runtime intra-op threads per session (0 = cores / workers).
    #[arg(long, env = "FREESPACE_THREADS", default_value_t = 0)]
    pub threads: usize,
    /// Inference worker threads, each with its own model sessions.
    #[arg(long, env = "FREESPACE_WORKERS", default_value_t = 2)]
    pub workers: usize,
    /// Requests that may wait for a worker; beyond that the answer is 503 + Retry-After.
    #[arg(long, env = "FREESPACE_QUEUE", default_value_t = 16)]
    pub queue: usize,
    /// Largest accepted image (width × height, pixels).
    #[arg(long, env = "FREESPACE_MAX_PIXELS", default_value_t = defaults::MAX_PIXELS)]
    pub max_pixels: u64,
    /// Largest request body, bytes.
    #[arg(long, env = "FREESPACE_MAX_BODY_BYTES", default_value_t = defaults::MAX_BODY_BYTES)]
    pub max_body_bytes: usize,
    /// Smallest JPEG photo, in bytes per megapixel it declares; smaller files are truncated or
    /// forged (camera photos take far more: see server/README.md). 0 = no check.
    #[arg(long, env = "FREESPACE_MIN_JPEG_BYTES_PER_MPX", default_value_t = defaults::MIN_JPEG_BYTES_PER_MPX)]
    pub min_jpeg_bytes_per_mpx: u64,
    /// Seconds a client has to send a complete request head after connecting (idle and
    /// half-sent heads are closed; on a kept-alive connection, from the head's first byte).
    /// 0 = no limit.
    #[arg(long, env = "FREESPACE_HEADER_TIMEOUT", default_value_t = defaults::HEADER_TIMEOUT_S, value_parser = secs)]
    pub header_timeout: f64,
    /// Seconds a POST /segment body may take to arrive after its head (then 408). 0 = no limit.
    #[arg(long, env = "FREESPACE_BODY_TIMEOUT", default_value_t = defaults::BODY_TIMEOUT_S, value_parser = secs)]
    pub body_timeout: f64,
    /// Seconds from a request's head to its answer: upload, queue and inference (then 408 while
    /// the body is still arriving, else 503). 0 = no limit.
    #[arg(long, env = "FREESPACE_REQUEST_TIMEOUT", default_value_t = defaults::REQUEST_TIMEOUT_S, value_parser = secs)]
    pub request_timeout: f64,
    /// Seconds an idle kept-alive connection stays open after its last response. 0 = no limit.
    #[arg(long, env = "FREESPACE_KEEP_ALIVE_TIMEOUT", default_value_t = defaults::KEEP_ALIVE_TIMEOUT_S, value_parser = secs)]
    pub keep_alive_timeout: f64,
    /// Connections served at once; more are answered 503 and closed at once.
    #[arg(long, env = "FREESPACE_MAX_CONNECTIONS", default_value_t = defaults::MAX_CONNECTIONS, value_parser = at_least_one)]
    pub max_connections: usize,
    /// POST /segment requests in progress at once, from upload to answer (each holds its body,
    /// up to --max-body-bytes, in memory); more get 503. 0 = workers + queue.
    #[arg(long, env = "FREESPACE_MAX_UPLOADS", default_value_t = 0)]
    pub max_uploads: usize,
    /// Seconds in-flight requests get to finish after SIGTERM or Ctrl-C; connections still open
    /// then are dropped and the process exits.
    #[arg(long, env = "FREESPACE_SHUTDOWN_GRACE", default_value_t = defaults::SHUTDOWN_GRACE_S, value_parser = secs)]
    pub shutdown_grace: f64,
    /// Segmenter folder (in the models directory) for method=model; default: the first folder
    /// whose manifest has role = "segmenter".
    #[arg(long, env = "FREESPACE_SEGMENTER")]
    pub segmenter: Option<String>,
    /// Async (HTTP) runtime threads.
    #[arg(long, env = "FREESPACE_HTTP_THREADS", default_value_t = 2)]
    pub http_threads: usize,
}

/// Runs `freespace serve`: logs (tracing; `RUST_LOG`, default `info`) to stderr.
pub fn run(a: ServeArgs) -> Result<(), ServeError> {
    let config = ServeConfig {
        addr: a.addr,
        models_dir: a.models.dir(),
        web_dir: a.web.unwrap_or_else(default_web_dir),
        threads: a.threads,
        workers: a.workers,
        queue: a.queue,
        max_pixels: a.max_pixels,
        max_body_bytes: a.max_body_bytes,
        segmenter: a.segmenter,
        min_jpeg_bytes_per_mpx: a.min_jpeg_bytes_per_mpx,
        timeouts: Timeouts {
            header: limit_secs(a.header_timeout),
            body: limit_secs(a.body_timeout),
            request: limit_secs(a.request_timeout),
            keep_alive: limit_secs(a.keep_alive_timeout),
            shutdown_grace: std::time::Duration::from_secs_f64(a.shutdown_grace),
        },
        max_connections: a.max_connections,
        max_uploads: a.max_uploads,
    };
    freespace_server::run(config, a.http_threads)
}
