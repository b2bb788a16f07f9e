//! The HTTP server (`freespace serve`): a thin axum layer over the [`Labeller`] workers.
//!
//! - `POST /segment` (multipart): see [`segment`];
//! - `GET /healthz` (alive), `GET /readyz` (models loaded), `GET /metrics` (Prometheus),
//!   `GET /openapi.json` (utoipa), everything else: static files from `web/` (the demo).
//!
//! Inference runs on dedicated worker threads ([`worker::Pool`]) behind a bounded queue; a full
//! queue is answered `503` with `Retry-After`. Every request gets an id (`x-request-id`, taken
//! from the request when it is a sane one, see [`request_id`]) that tags its log lines.
//!
//! Against slow and hostile clients: connections are capped and time out when idle or slow to
//! send a head ([`conn`]); an upload must arrive within `--body-timeout` ([`segment`]), a whole
//! request finish within `--request-timeout` ([`request_timeout`]); every error is JSON
//! ([`error::json_errors`]), URIs and headers are bounded ([`request_limits`]).
//!
//! [`Labeller`]: freespace_labeller::label::Labeller

pub mod conn;
pub mod decode;
pub mod error;
pub mod metrics;
pub mod segment;
pub mod worker;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{ConnectInfo, DefaultBodyLimit, MatchedPath, Request, State};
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

use self::error::{echo, ApiError};
use self::metrics::Metrics;
use self::worker::{Pool, PoolConfig};

/// Defaults of the `freespace serve` limits (the flags' defaults; reasons in `server/README.md`).
pub mod defaults {
    /// `--header-timeout`, seconds.
    pub const HEADER_TIMEOUT_S: f64 = 10.0;
    /// `--body-timeout`, seconds.
    pub const BODY_TIMEOUT_S: f64 = 60.0;
    /// `--request-timeout`, seconds.
    pub const REQUEST_TIMEOUT_S: f64 = 120.0;
    /// `--keep-alive-timeout`, seconds.
    pub const KEEP_ALIVE_TIMEOUT_S: f64 = 30.0;
    /// `--shutdown-grace`, seconds.
    pub const SHUTDOWN_GRACE_S: f64 = 10.0;
    /// `--max-connections`.
    pub const MAX_CONNECTIONS: usize = 256;
    /// `--min-jpeg-bytes-per-mpx`.
    pub const MIN_JPEG_BYTES_PER_MPX: u64 = 8000;
    /// `--max-pixels`.
    pub const MAX_PIXELS: u64 = 40_000_000;
    /// `--max-body-bytes`.
    pub const MAX_BODY_BYTES: usize = 32 * 1024 * 1024;
}

/// Time limits of `freespace serve` (`None`: no limit). See [`conn`] for the connection ones.
#[derive(Debug, Clone)]
pub struct Timeouts {
    /// `--header-timeout`: a request head must be complete this long after the accept.
    pub header: Option<Duration>,
    /// `--body-timeout`: a `POST /segment` body must have arrived this long after its head.
    pub body: Option<Duration>,
    /// `--request-timeout`: a request must be answered this long after its head.
    pub request: Option<Duration>,
    /// `--keep-alive-timeout`: an idle kept-alive connection is closed after this long.
    pub keep_alive: Option<Duration>,
    /// `--shutdown-grace`: after SIGTERM, open connections may finish for this long.
    pub shutdown_grace: Duration,
}

/// `secs` as a limit: `0` = none.
pub fn limit_secs(secs: f64) -> Option<Duration> {
    (secs > 0.0).then(|| Duration::from_secs_f64(secs))
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            header: limit_secs(defaults::HEADER_TIMEOUT_S),
            body: limit_secs(defaults::BODY_TIMEOUT_S),
            request: limit_secs(defaults::REQUEST_TIMEOUT_S),
            keep_alive: limit_secs(defaults::KEEP_ALIVE_TIMEOUT_S),
            shutdown_grace: Duration::from_secs_f64(defaults::SHUTDOWN_GRACE_S),
        }
    }
}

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
    /// Smallest JPEG photo, bytes per megapixel it declares (0 = no check); see [`decode`].
    pub min_jpeg_bytes_per_mpx: u64,
    /// Time limits.
    pub timeouts: Timeouts,
    /// Connections served at once.
    pub max_connections: usize,
    /// `POST /segment` requests in progress at once, from upload to answer (0 = workers + queue).
    pub max_uploads: usize,
}

impl ServeConfig {
    /// The `freespace serve` defaults (2 workers, queue 16, ...) with these directories.
    pub fn new(models_dir: PathBuf, web_dir: PathBuf) -> ServeConfig {
        ServeConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            models_dir,
            web_dir,
            threads: 0,
            workers: 2,
            queue: 16,
            max_pixels: defaults::MAX_PIXELS,
            max_body_bytes: defaults::MAX_BODY_BYTES,
            segmenter: None,
            min_jpeg_bytes_per_mpx: defaults::MIN_JPEG_BYTES_PER_MPX,
            timeouts: Timeouts::default(),
            max_connections: defaults::MAX_CONNECTIONS,
            max_uploads: 0,
        }
    }

    /// The connection settings.
    pub fn conn_limits(&self) -> conn::ConnLimits {
        conn::ConnLimits {
            header_timeout: self.timeouts.header,
            keep_alive_timeout: self.timeouts.keep_alive,
            max_connections: self.max_connections.max(1),
            shutdown_grace: self.timeouts.shutdown_grace,
        }
    }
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
    /// Permits for `POST /segment` requests in progress (`--max-uploads`).
    pub uploads: Arc<tokio::sync::Semaphore>,
    /// Roles of the default pipeline that no installed model fills (see [`Ready::degraded`]).
    pub missing_roles: Vec<freespace_labeller::policy::MissingRole>,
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
    if config.max_uploads == 0 {
        config.max_uploads = config.workers + config.queue;
    }
    let seg_dir = match &config.segmenter {
        None => freespace_labeller::policy::find_segmenter(&config.models_dir),
        Some(name) => {
            let path = config.models_dir.join(name);
            let ok = freespace_labeller::models::Manifest::load(&path)
                .map(|m| m.role == freespace_labeller::models::Role::Segmenter)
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
    let roles = freespace_labeller::policy::RoleModels::installed(&config.models_dir);
    let missing_roles = roles.missing();
    if let Some(w) = roles.warning(&config.models_dir) {
        eprintln!("warning: {w}");
    }
    let pool = Pool::start(
        PoolConfig {
            models_dir: config.models_dir.clone(),
            workers: config.workers,
            threads: config.threads,
            queue: config.queue,
            limits: decode::DecodeLimits {
                max_pixels: config.max_pixels,
                min_jpeg_bytes_per_mpx: config.min_jpeg_bytes_per_mpx,
            },
            segmenter: seg_dir,
        },
        metrics.clone(),
    );
    let uploads = Arc::new(tokio::sync::Semaphore::new(config.max_uploads));
    Ok(Arc::new(AppState {
        pool,
        metrics,
        config,
        segmenter,
        uploads,
        missing_roles,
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

/// The router. Around every route and the static files, outermost first: [`observe`] (request
/// id, log, metrics), [`request_limits`] (414/431), [`error::json_errors`] (JSON bodies for
/// axum's and tower-http's own errors), [`request_timeout`].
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
        .layer(middleware::from_fn_with_state(state.clone(), request_timeout))
        .layer(middleware::from_fn(error::json_errors))
        .layer(middleware::from_fn(request_limits))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state)
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Longest client-supplied `x-request-id` that is kept.
pub const MAX_REQUEST_ID: usize = 128;

/// This process's tag in the ids it makes ([`request_id`]): 8 hex digits hashed from the host
/// name, the process id and the start time, so replicas behind a load balancer (one host or
/// many) never hand out the same id and a log line's id names one request of one replica.
pub fn instance_tag() -> &'static str {
    static TAG: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TAG.get_or_init(|| {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        std::fs::read_to_string("/proc/sys/kernel/hostname")
            .unwrap_or_default()
            .hash(&mut h);
        std::process::id().hash(&mut h);
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or_default()
            .hash(&mut h);
        format!("{:08x}", h.finish() as u32)
    })
}

/// The client's `x-request-id` when it is 1..=[`MAX_REQUEST_ID`] characters of
/// `[A-Za-z0-9._:-]` (what ids from proxies and tracing systems look like, and nothing that can
/// break a log line or a header), else a new id, `r<instance>-<n>` (`r3f09a1c2-000001`: this
/// process's [`instance_tag`], then a counter).
pub fn request_id(req: &Request) -> String {
    req.headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|s| {
            !s.is_empty()
                && s.len() <= MAX_REQUEST_ID
                && s.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b':' | b'-'))
        })
        .map(str::to_string)
        .unwrap_or_else(|| format!("r{}-{:06}", instance_tag(), NEXT_ID.fetch_add(1, Ordering::Relaxed)))
}

/// Longest request URI answered (longer: 414).
pub const MAX_URI_BYTES: usize = 8 * 1024;
/// Most header fields in a request (more: 431).
pub const MAX_HEADER_COUNT: usize = 100;
/// Most bytes of header fields in a request, names + values (more: 431).
pub const MAX_HEADER_BYTES: usize = 16 * 1024;

/// Longest path segment (a file name, bytes once percent-decoded) and path that can name a file.
/// Longer ones are 404 at once: the file system refuses them (`ENAMETOOLONG`), which the static
/// file service would answer with a 500.
pub const MAX_NAME_BYTES: usize = 255;
/// See [`MAX_NAME_BYTES`].
pub const MAX_PATH_BYTES: usize = 4096;

/// Bytes of `s` once percent-decoded.
fn decoded_len(s: &str) -> usize {
    let b = s.as_bytes();
    let escapes = (0..b.len())
        .filter(|&i| b[i] == b'%' && b.get(i + 1..i + 3).is_some_and(|h| h.iter().all(u8::is_ascii_hexdigit)))
        .count();
    b.len() - 2 * escapes
}

/// 414 for a URI over [`MAX_URI_BYTES`], 431 for more than [`MAX_HEADER_COUNT`] header fields or
/// [`MAX_HEADER_BYTES`] of them, 404 for a path no file can have ([`MAX_NAME_BYTES`]), as JSON
/// errors. hyper itself parses heads up to
/// [`conn::MAX_HEAD_BYTES`] and [`conn::MAX_HEADERS`] fields, so a request between these limits
/// and hyper's gets this JSON answer; one beyond hyper's gets hyper's bodyless 431 (hyper writes
/// parse-error responses itself, before any service runs).
pub async fn request_limits(req: Request, next: Next) -> Response {
    let uri_len = req.uri().to_string().len();
    if uri_len > MAX_URI_BYTES {
        return ApiError::new(
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
            format!("the request URI is {uri_len} bytes; the limit is {MAX_URI_BYTES}"),
        )
        .into_response();
    }
    let count = req.headers().len();
    let bytes: usize = req.headers().iter().map(|(k, v)| k.as_str().len() + v.len()).sum();
    if count > MAX_HEADER_COUNT || bytes > MAX_HEADER_BYTES {
        return ApiError::new(
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            "headers_too_large",
            format!(
                "the request has {count} header fields, {bytes} bytes; the limits are {MAX_HEADER_COUNT} fields and {MAX_HEADER_BYTES} bytes"
            ),
        )
        .into_response();
    }
    let path = req.uri().path();
    let longest = path.split('/').map(decoded_len).max().unwrap_or(0);
    if longest > MAX_NAME_BYTES || decoded_len(path) > MAX_PATH_BYTES {
        return ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!(
                "{} {}: no such endpoint or file (path segments are at most {MAX_NAME_BYTES} bytes, paths {MAX_PATH_BYTES})",
                req.method(),
                echo(path)
            ),
        )
        .into_response();
    }
    next.run(req).await
}

/// Set by a handler once it has read the whole request body; tells [`request_timeout`] whose
/// time ran out.
#[derive(Debug, Clone, Default)]
pub struct BodyRead(pub Arc<AtomicBool>);

/// `--request-timeout`: a request not answered in time gets 408 `request_timeout` while its
/// body is still arriving (the client's time), else 503 `request_timeout` with `Retry-After`
/// (the server's: queue and inference). Dropping the handler drops its job: a queued job is
/// skipped, a running one finishes unobserved.
pub async fn request_timeout(State(st): State<Arc<AppState>>, mut req: Request, next: Next) -> Response {
    let Some(limit) = st.config.timeouts.request else {
        return next.run(req).await;
    };
    let has_body = req.headers().contains_key(header::TRANSFER_ENCODING)
        || req
            .headers()
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.trim() != "0");
    let read = BodyRead(Arc::new(AtomicBool::new(!has_body)));
    req.extensions_mut().insert(read.clone());
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(resp) => resp,
        Err(_) if !read.0.load(Ordering::SeqCst) => ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "request_timeout",
            format!(
                "the request was not complete after {} s (--request-timeout): its body was still arriving",
                limit.as_secs_f64()
            ),
        )
        .into_response(),
        Err(_) => ApiError {
            retry_after: Some(1),
            ..ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "request_timeout",
                format!(
                    "the server did not finish this request within {} s (--request-timeout); retry later or with a smaller image",
                    limit.as_secs_f64()
                ),
            )
        }
        .into_response(),
    }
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
    let (method, path) = (req.method().clone(), echo(req.uri().path()));
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.to_string())
        .unwrap_or_default();
    req.extensions_mut().insert(RequestId(id.clone()));
    let span = tracing::info_span!("request", id = %id, %method, %path, %peer);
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
    /// `true` when depth or the semantic prior has no model, so `method=auto` runs a weaker
    /// pipeline. Readiness stays 200: the server works, only less well (`missing_roles` says
    /// what is missing and `freespace models install` fills it).
    pub degraded: bool,
    /// The missing roles and what the labeller does without each.
    pub missing_roles: Vec<freespace_labeller::policy::MissingRole>,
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
        degraded: !st.missing_roles.is_empty(),
        missing_roles: st.missing_roles.clone(),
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

/// Runs the server until SIGTERM or Ctrl-C, then gives in-flight requests `--shutdown-grace` to
/// finish, drops the connections still open and stops the workers. Prints
/// `freespace: listening on http://ADDR` on stdout once bound.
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
        instance = instance_tag(), "listening"
    );
    println!("freespace: listening on http://{local}");
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    conn::run(
        listener,
        router(st.clone()),
        st.config.conn_limits(),
        st.metrics.clone(),
        shutdown_signal(),
    )
    .await;
    let pool_state = st.clone();
    let _ = tokio::task::spawn_blocking(move || pool_state.pool.shutdown()).await;
    tracing::info!("stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_id(id: Option<&str>) -> Request {
        let mut b = axum::http::Request::builder().uri("/healthz");
        if let Some(id) = id {
            b = b.header("x-request-id", id);
        }
        b.body(axum::body::Body::empty()).expect("request")
    }

    #[test]
    fn made_up_request_ids_carry_the_instance_tag_and_a_counter() {
        let tag = instance_tag();
        assert_eq!(tag.len(), 8);
        assert!(tag.bytes().all(|b| b.is_ascii_hexdigit()), "{tag}");
        let a = request_id(&with_id(None));
        let b = request_id(&with_id(Some("bad id")));
        let n = |id: &str| -> u64 {
            let rest = id.strip_prefix(&format!("r{tag}-")).unwrap_or_else(|| panic!("{id} lacks r{tag}-"));
            rest.parse().unwrap_or_else(|_| panic!("{id}: no counter"))
        };
        assert!(n(&b) > n(&a), "{a} then {b}");
        assert_eq!(request_id(&with_id(Some("lb-7f:1.2"))), "lb-7f:1.2");
    }
}
