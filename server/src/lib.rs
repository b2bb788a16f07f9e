//! freespace HTTP server (`freespace serve`): [`http`] is the axum layer over the labeller's
//! workers; [`run`] starts it on its own tokio runtime with logging, for the binary.

pub mod http;

pub use http::{serve, ServeConfig, ServeError};

/// Runs the server until it shuts down, on a multi-threaded tokio runtime with `http_threads`
/// async threads (at least one), logging through `tracing` (`RUST_LOG`, default `info`) to
/// stderr.
pub fn run(config: ServeConfig, http_threads: usize) -> Result<(), ServeError> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(http_threads.max(1))
        .thread_name("freespace-http")
        .enable_all()
        .build()?;
    let grace = config.timeouts.shutdown_grace;
    let res = rt.block_on(serve(config));
    // Tasks left behind (none once `serve` returns) must not hold the exit.
    rt.shutdown_timeout(grace);
    res
}
