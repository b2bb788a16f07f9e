//! `freespace serve` arguments (flags, or `FREESPACE_*` environment variables).

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;

use super::{serve, ServeConfig, ServeError};

/// `freespace serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Listen address.
    #[arg(long, env = "FREESPACE_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Models directory (default: $FREESPACE_MODELS, else <repo>/models).
    #[arg(long, env = "FREESPACE_MODELS")]
    pub models: Option<PathBuf>,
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
    #[arg(long, env = "FREESPACE_MAX_PIXELS", default_value_t = 40_000_000)]
    pub max_pixels: u64,
    /// Largest request body, bytes.
    #[arg(long, env = "FREESPACE_MAX_BODY_BYTES", default_value_t = 32 * 1024 * 1024)]
    pub max_body_bytes: usize,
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
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    let config = ServeConfig {
        addr: a.addr,
        models_dir: a.models.unwrap_or_else(crate::models::default_models_dir),
        web_dir: a.web.unwrap_or_else(super::default_web_dir),
        threads: a.threads,
        workers: a.workers,
        queue: a.queue,
        max_pixels: a.max_pixels,
        max_body_bytes: a.max_body_bytes,
        segmenter: a.segmenter,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(a.http_threads.max(1))
        .thread_name("freespace-http")
        .enable_all()
        .build()?;
    rt.block_on(serve(config))
}
