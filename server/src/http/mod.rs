//! The HTTP server (`freespace serve`): a thin axum layer over the [`Labeller`] workers.
//!
//! - `POST /segment` (multipart): see [`segment`];
//! - `GET /healthz` (alive), `GET /readyz` (models loaded), `GET /metrics` (Prometheus),
//!   `GET /openapi.json` (utoipa), everything else: static files from `web/` (the demo).
//!
//! Inference runs on dedicated worker threads ([`worker::Pool`]) behind a bounded queue; a full
//! queue is answered `503` with `Retry-After`. Every request gets an id (`x-request-id`, taken
//! from the request when it has one) that tags its log lines.
//!
//! [`Labeller`]: crate::label::Labeller

pub mod cli;
pub mod decode;
pub mod error;
pub mod metrics;
pub mod segment;
pub mod worker;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Serialize;
use thiserror::Error;
use tower_http::services::ServeDir;
use tracing::Instrument;
use utoipa::{OpenApi, ToSchema};

use self::metrics::Metrics;
use self::worker::{Pool, PoolConfig};

/// Server settings (flags and `FREESPACE_*` environment variables of `freespace serve`).
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Listen address.
    pub addr: SocketAddr,
    /// Models directory.
    pub models_dir: PathBuf,
    /// Static files for `/` (the demo).
    pub web_dir: PathBuf,
    /// ONNX Runtime intra-op threads per session (0 = cores / workers).
    pub threads: usize,
    /// Worker threads (each with its own sessions).
    pub workers: usize,
    /// Requests that may wait for a worker before 503.
    pub queue: usize,
    /// Largest image, width × height.
    pub max_pixels: u64,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Segmenter folder in the models directory for `method=model` (`None`: the first
    /// `segmenter`-role folder, if any).
    pub segmenter: Option<String>,
}

/// Server start-up errors.
#[derive(Debug, Error)]
pub enum ServeError {
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// Address.
        addr: SocketAddr,
        /// OS error.
        source: std::io::Error,
    },
    /// `--segmenter NAME` is not a segmenter folder.
    #[error("--segmenter {name}: {path} is not a model folder with role = \"segmenter\"")]
    Segmenter {
        /// The name given.
        name: String,
        /// Where it was looked for.
        path: PathBuf,
    },
    /// The server failed while running.
    #[error("server error: {0}")]
    Io(#[from] std::io::Error),
}

/// Shared state of all handlers.
#[derive(Debug)]
pub struct AppState {
    /// Worker pool.
    pub pool: Pool,
    /// Metrics.
    pub metrics: Arc<Metrics>,
    /// Settings.
    pub config: ServeConfig,
    /// Name of the installed segmenter, if any.
    pub segmenter: Option<String>,
}

/// The request id, in the request's extensions.
#[derive(Debug, Clone)]
pub struct RequestId(pub String);

/// `<repo>/web` found like the models directory (walking up from the cwd and the executable),
/// else `./web`.
pub fn default_web_dir() -> PathBuf {
    let starts = [std::env::current_dir().ok(), std::env::current_exe().ok()];
    for start in starts.iter().flatten() {
        for anc in start.ancestors() {
            if anc.join("scripts/setup.sh").is_file() && anc.join("web").is_dir() {
                return anc.join("web");
            }
        }
    }
    PathBuf::from("web")
}

/// Builds the state: starts the workers (they load their models in the background).
pub fn state(mut config: ServeConfig) -> Result<Arc<AppState>, ServeError> {
    let metrics = Arc::new(Metrics::default());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    config.workers = config.workers.max(1);
    if config.threads == 0 {
        config.threads = (cores / config.workers).max(1);
    }
    let seg_dir = match &config.segmenter {
        None => worker::find_segmenter(&config.models_dir),
        Some(name) => {
            let path = config.models_dir.join(name);
            let ok = crate::models::Manifest::load(&path)
                .map(|m| m.role == crate::models::Role::Segmenter)
                .unwrap_or(false);
            if !ok {
                return Err(ServeError::Segmenter {
                    name: name.clone(),
                    path,
                });
            }
            Some(path)
        }
    };
    let segmenter = seg_dir
        .as_deref()
        .and_then(Path::file_name)
        .map(|n| n.to_string_lossy().into_owned());
    let pool = Pool::start(
        PoolConfig {
            models_dir: config.models_dir.clone(),
            workers: config.workers,
            threads: config.threads,
            queue: config.queue,
            limits: decode::DecodeLimits {
                max_pixels: config.max_pixels,
            },
            segmenter: seg_dir,
        },
        metrics.clone(),
    );
    Ok(Arc::new(AppState {
        pool,
        metrics,
        config,
        segmenter,
    }))
}

#[derive(OpenApi)]
#[openapi(
    info(title = "freespace", description = "Free-space segmentation of indoor photos."),
    paths(segment::segment, healthz, readyz, metrics_text),
    components(schemas(
        segment::SegmentResponse,
        segment::SegmentForm,
        segment::DepthOut,
        worker::Scores,
        worker::Timings,
        worker::Method,
        error::ErrorBody,
        Ready
    ))
)]
struct ApiDoc;

/// The OpenAPI document.
pub fn openapi() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// The router.
pub fn router(state: Arc<AppState>) -> Router {
    let web = ServeDir::new(&state.config.web_dir).append_index_html_on_directories(true);
    Router::new()
        .route(
            "/segment",
            post(segment::segment).layer(DefaultBodyLimit::max(state.config.max_body_bytes)),
        )
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text))
        .route("/openapi.json", get(|| async { Json(openapi()) }))
        .fallback_service(web)
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state)
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn request_id(req: &Request) -> String {
    req.headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|s| !s.is_empty() && s.len() <= 64 && s.bytes().all(|b| b.is_ascii_graphic()))
        .map(str::to_string)
        .unwrap_or_else(|| format!("r{:06}", NEXT_ID.fetch_add(1, Ordering::Relaxed)))
}

/// Request id, span, access log line and request metrics.
async fn observe(State(st): State<Arc<AppState>>, mut req: Request, next: Next) -> Response {
    let t0 = Instant::now();
    let id = request_id(&req);
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "static".into());
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    req.extensions_mut().insert(RequestId(id.clone()));
    let span = tracing::info_span!("request", id = %id, %method, %path);
    let mut resp = next.run(req).instrument(span.clone()).await;
    let secs = t0.elapsed().as_secs_f64();
    let status = resp.status().as_u16();
    st.metrics.request(&route, status, secs);
    span.in_scope(|| tracing::info!(status, ms = format!("{:.1}", secs * 1e3), "done"));
    if let Ok(v) = HeaderValue::from_str(&id) {
        resp.headers_mut().insert("x-request-id", v);
    }
    resp
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "The process is alive", body = String)))]
async fn healthz() -> &'static str {
    "ok\n"
}

/// Readiness body.
#[derive(Debug, Serialize, ToSchema)]
pub struct Ready {
    /// All workers have loaded their models.
    pub ready: bool,
    /// Workers ready / configured.
    pub workers_ready: usize,
    /// Workers configured.
    pub workers: usize,
    /// Models loaded (per worker).
    pub models: Vec<String>,
    /// Fallbacks taken while loading (missing models, ...).
    pub notes: Vec<String>,
    /// Segmenter for `method=model`, if installed.
    pub segmenter: Option<String>,
}

/// Readiness: 200 once every worker has loaded its models, else 503.
#[utoipa::path(get, path = "/readyz", responses((status = 200, body = Ready), (status = 503, body = Ready)))]
async fn readyz(State(st): State<Arc<AppState>>) -> Response {
    let n = st.pool.status.ready.load(Ordering::SeqCst);
    let (models, notes) = st.pool.status.loaded.lock().map(|g| g.clone()).unwrap_or_default();
    let ready = n >= st.config.workers;
    let body = Ready {
        ready,
        workers_ready: n,
        workers: st.config.workers,
        models,
        notes,
        segmenter: st.segmenter.clone(),
    };
    let code = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(body)).into_response()
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format", body = String)))]
async fn metrics_text(State(st): State<Arc<AppState>>) -> Response {
    let ready = st.pool.status.ready.load(Ordering::SeqCst);
    let text = st.metrics.render(st.config.workers, ready, st.config.queue);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}

async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {},
        _ = term => {},
    }
    tracing::info!("shutdown signal: finishing in-flight requests");
}

/// Runs the server until SIGTERM or Ctrl-C, then finishes in-flight requests and stops the
/// workers. Prints `freespace: listening on http://ADDR` on stdout once bound.
pub async fn serve(config: ServeConfig) -> Result<(), ServeError> {
    let addr = config.addr;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServeError::Bind { addr, source })?;
    let local = listener.local_addr()?;
    let st = state(config)?;
    tracing::info!(
        addr = %local, workers = st.config.workers, threads = st.config.threads, queue = st.config.queue,
        models = %st.config.models_dir.display(), web = %st.config.web_dir.display(), segmenter = ?st.segmenter,
        "listening"
    );
    println!("freespace: listening on http://{local}");
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    axum::serve(listener, router(st.clone()))
        .with_graceful_shutdown(shutdown_signal())
        .await?;
    let pool_state = st.clone();
    let _ = tokio::task::spawn_blocking(move || pool_state.pool.shutdown()).await;
    tracing::info!("stopped");
    Ok(())
}
