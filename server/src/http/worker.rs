//! Inference workers: dedicated threads, each owning a [`Labeller`] and (when installed) a
//! segmenter, fed by a bounded queue. A full queue is answered 503 at once.
//!
//! Each request's labeller configuration comes from [`Policy::resolve`], as for `freespace
//! label`, so both give the same mask. A worker loads the default mode's models at start-up
//! (`/readyz` waits for them); a model another mode needs (the paper and Tsutsui modes' token
//! features) is loaded into the worker on that mode's first request and kept (one session per
//! folder, shared between modes). A server that only serves the default mode so keeps its memory
//! (the ViT-S/14 alone is 88 MB per worker), and the first request of another mode pays its load.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use freespace_core::image::{DepthScale, Mask};
use freespace_core::metrics::confusion;
use freespace_core::pipeline::Mode;
use freespace_labeller::label::{ms, LabelError, Labeller, LabellerConfig};
use freespace_labeller::policy::{LabelRequest, Policy, Profile};
use freespace_labeller::models::SegmenterModel;
use freespace_labeller::runtime::SessionConfig;
use serde::Serialize;
use tokio::sync::oneshot;
use utoipa::ToSchema;

use super::decode::{self, DecodeLimits, DepthPng};
use super::error::ApiError;
use super::metrics::Metrics;

/// Smallest accepted image side, pixels.
pub const MIN_SIDE: usize = 16;

/// Which method labels the photo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The unsupervised pipeline (depth → DASP → cues → clustering), via the Labeller.
    Auto,
    /// The installed `segmenter`-role model.
    Model,
}

/// One `POST /segment` job: the raw uploads, decoded in the worker.
#[derive(Debug)]
pub struct SegmentJob {
    /// Request id (for logs).
    pub request_id: String,
    /// Photo bytes.
    pub image: Vec<u8>,
    /// Label bytes.
    pub label: Option<Vec<u8>>,
    /// Sensor depth bytes.
    pub depth: Option<Vec<u8>>,
    /// Method.
    pub method: Method,
    /// k-means clusters.
    pub k: Option<usize>,
    /// Pipeline mode.
    pub mode: Option<Mode>,
    /// DASP superpixel count.
    pub superpixels: Option<usize>,
    /// Speed/accuracy profile (method `auto`).
    pub profile: Profile,
    /// Label value not scored.
    pub label_ignore: Option<u16>,
    /// Encode depth for the JSON response.
    pub want_depth: bool,
}

/// Metrics against the label. With no scored pixel (the whole label is `label_ignore`) every
/// ratio is `null` and `notes` says why: `freespace_core::metrics` scores an empty comparison
/// as perfect (1.0), which would read as a result.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Scores {
    /// Intersection over union of the free-space class.
    pub iou: Option<f64>,
    /// Precision.
    pub precision: Option<f64>,
    /// Recall.
    pub recall: Option<f64>,
    /// F1.
    pub f1: Option<f64>,
    /// Scored pixels (not ignored).
    pub pixels: u64,
}

impl Scores {
    /// The scores of `c`; `None` ratios when it counts no pixel.
    pub fn of(c: &freespace_core::metrics::Confusion) -> Scores {
        let scored = c.total() > 0;
        let r = |v: f64| scored.then_some(v);
        Scores {
            iou: r(c.iou()),
            precision: r(c.precision()),
            recall: r(c.recall()),
            f1: r(c.f1()),
            pixels: c.total(),
        }
    }
}

/// Milliseconds per stage (0 when a stage did not run).
#[derive(Debug, Clone, Default, Serialize, ToSchema)]
pub struct Timings {
    /// Waiting for a worker.
    pub queue_ms: f64,
    /// Decoding photo, label and depth.
    pub decode_ms: f64,
    /// Resizing to the working resolution.
    pub resize_ms: f64,
    /// Depth model.
    pub depth_ms: f64,
    /// Semantic-prior model.
    pub semantic_ms: f64,
    /// Features model.
    pub features_ms: f64,
    /// Superpixels, cues, clustering, post-processing.
    pub pipeline_ms: f64,
    /// Segmenter model (`method=model`).
    pub segmenter_ms: f64,
    /// Mask upsampling.
    pub upsample_ms: f64,
    /// Metrics against the label.
    pub metrics_ms: f64,
    /// PNG + base64 encoding.
    pub encode_ms: f64,
    /// Worker time (decode to encode).
    pub worker_ms: f64,
    /// Whole request in the handler (upload read to response).
    pub total_ms: f64,
}

/// What a worker returns.
#[derive(Debug)]
pub struct SegmentOutput {
    /// Free-space mask at the input size.
    pub mask: Mask,
    /// The mask as PNG.
    pub mask_png: Vec<u8>,
    /// Scores when a label was sent.
    pub metrics: Option<Scores>,
    /// Stage timings.
    pub timings: Timings,
    /// Models that ran.
    pub models: Vec<String>,
    /// Fallbacks taken.
    pub notes: Vec<String>,
    /// Depth used, encoded, with its size and scale.
    pub depth: Option<(usize, usize, DepthScale, DepthPng)>,
}

type Reply = oneshot::Sender<Result<SegmentOutput, ApiError>>;

struct Job {
    job: SegmentJob,
    enqueued: Instant,
    reply: Reply,
}

/// Pool settings.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    /// Models directory.
    pub models_dir: PathBuf,
    /// Worker threads.
    pub workers: usize,
    /// ONNX Runtime intra-op threads per session.
    pub threads: usize,
    /// Jobs that may wait for a worker.
    pub queue: usize,
    /// Decode limits.
    pub limits: DecodeLimits,
    /// Segmenter folder (`None`: none installed).
    pub segmenter: Option<PathBuf>,
}

/// Start-up state shared with the HTTP layer.
#[derive(Debug, Default)]
pub struct PoolStatus {
    /// Workers whose models are loaded.
    pub ready: AtomicUsize,
    /// Models and notes from loading (worker 0's).
    pub loaded: Mutex<(Vec<String>, Vec<String>)>,
}

/// The worker pool.
#[derive(Debug)]
pub struct Pool {
    tx: Mutex<Option<SyncSender<Job>>>,
    /// Start-up state.
    pub status: Arc<PoolStatus>,
    /// Settings.
    pub config: PoolConfig,
    metrics: Arc<Metrics>,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
}


impl Pool {
    /// Starts `config.workers` threads; each loads its models, then serves jobs.
    pub fn start(config: PoolConfig, metrics: Arc<Metrics>) -> Pool {
        let (tx, rx) = sync_channel::<Job>(config.queue);
        let rx = Arc::new(Mutex::new(rx));
        let status = Arc::new(PoolStatus::default());
        let mut threads = Vec::new();
        for i in 0..config.workers.max(1) {
            let (rx, status, metrics, config) = (rx.clone(), status.clone(), metrics.clone(), config.clone());
            let spawned = std::thread::Builder::new()
                .name(format!("freespace-worker-{i}"))
                .spawn(move || worker_main(i, &config, &rx, &status, &metrics));
            match spawned {
                Ok(h) => threads.push(h),
                Err(e) => tracing::error!("cannot start worker {i}: {e}"),
            }
        }
        Pool {
            tx: Mutex::new(Some(tx)),
            status,
            config,
            metrics,
            threads: Mutex::new(threads),
        }
    }

    /// Queues a job; a full queue is a 503 with `Retry-After`.
    pub fn submit(&self, job: SegmentJob) -> Result<oneshot::Receiver<Result<SegmentOutput, ApiError>>, ApiError> {
        let (reply, rx) = oneshot::channel();
        let guard = self.tx.lock().unwrap_or_else(|p| p.into_inner());
        let tx = guard
            .as_ref()
            .ok_or_else(|| ApiError::overloaded("the server is shutting down", 1))?;
        self.metrics.queue_depth.fetch_add(1, Ordering::Relaxed);
        match tx.try_send(Job {
            job,
            enqueued: Instant::now(),
            reply,
        }) {
            Ok(()) => Ok(rx),
            Err(e) => {
                self.metrics.queue_depth.fetch_sub(1, Ordering::Relaxed);
                self.metrics.rejected.fetch_add(1, Ordering::Relaxed);
                Err(match e {
                    TrySendError::Full(_) => ApiError::overloaded(
                        format!(
                            "all {} workers are busy and {} requests are queued; retry shortly",
                            self.config.workers, self.config.queue
                        ),
                        1,
                    ),
                    TrySendError::Disconnected(_) => ApiError::overloaded("the workers have stopped", 1),
                })
            }
        }
    }

    /// Stops taking jobs and waits for the workers to finish the queued ones.
    pub fn shutdown(&self) {
        self.tx.lock().unwrap_or_else(|p| p.into_inner()).take();
        let threads = std::mem::take(&mut *self.threads.lock().unwrap_or_else(|p| p.into_inner()));
        for t in threads {
            let _ = t.join();
        }
    }
}

struct Worker {
    labeller: Labeller,
    policy: Policy,
    /// Model folders that failed to load on a request (not retried; the mode runs without them).
    failed: Vec<String>,
    /// ONNX Runtime threads per session.
    threads: usize,
    segmenter: Option<SegmenterModel>,
    limits: DecodeLimits,
}

/// The policy request of one `POST /segment` (method `auto`): the mode and overrides it sends,
/// default models, sensor depth when it sends depth. Workers split the cores between them, so
/// within one the models run in turn.
fn label_request(job: &SegmentJob, threads: usize) -> LabelRequest {
    LabelRequest {
        profile: job.profile,
        mode: job.mode,
        k: job.k,
        superpixels: job.superpixels,
        sensor_depth: job.depth.is_some(),
        threads,
        concurrent_models: false,
        ..LabelRequest::default()
    }
}

/// Loads the default (geometric) mode's models into a labeller; returns it with the load notes.
fn load_labeller(policy: &Policy, threads: usize) -> (Labeller, Vec<String>) {
    let models_dir = policy.models_dir();
    let mut notes: Vec<String> = Vec::new();
    // The other modes' models load on their first request (module docs).
    let req = LabelRequest { mode: Some(Mode::Geometric), threads, concurrent_models: false, ..LabelRequest::default() };
    let primary = match policy.resolve(&req) {
        Ok(r) => {
            notes.extend(r.warning.into_iter().chain(r.notes));
            Some(r.config)
        }
        Err(e) => {
            notes.push(e.to_string());
            None
        }
    };
    let bare = LabellerConfig {
        depth: None,
        semantic_prior: None,
        features: None,
        threads,
        concurrent_models: false,
        ..LabellerConfig::default()
    };
    let primary = primary.unwrap_or_else(|| bare.clone());
    let labeller = match Labeller::from_models_dir(models_dir, primary) {
        Ok(l) => l,
        Err(e) => {
            notes.push(format!("models could not be loaded ({e}); running without them"));
            // A labeller without models opens no files, so this cannot fail.
            return (
                Labeller::from_models_dir(models_dir, bare).expect("a labeller without models needs no files"),
                notes,
            );
        }
    };
    (labeller, notes)
}

fn load(config: &PoolConfig) -> (Worker, Vec<String>, Vec<String>) {
    let policy = Policy::scan(&config.models_dir);
    let (labeller, mut notes) = load_labeller(&policy, config.threads);
    let mut loaded: Vec<String> = labeller.loaded();
    let segmenter = config.segmenter.as_ref().and_then(|dir| {
        match SegmenterModel::open(dir, &SessionConfig::with_threads(config.threads)) {
            Ok(mut s) => {
                loaded.push(s.handle().name().to_string());
                Some(s)
            }
            Err(e) => {
                notes.push(format!("segmenter {} failed to load: {e}", dir.display()));
                None
            }
        }
    });
    (
        Worker {
            labeller,
            policy,
            failed: Vec::new(),
            threads: config.threads,
            segmenter,
            limits: config.limits,
        },
        loaded,
        notes,
    )
}

fn worker_main(i: usize, config: &PoolConfig, rx: &Mutex<Receiver<Job>>, status: &PoolStatus, metrics: &Metrics) {
    let t0 = Instant::now();
    let (mut worker, loaded, notes) = load(config);
    tracing::info!(worker = i, ms = t0.elapsed().as_millis() as u64, models = ?loaded, notes = ?notes, "worker ready");
    if i == 0 {
        *status.loaded.lock().unwrap_or_else(|p| p.into_inner()) = (loaded, notes);
    }
    status.ready.fetch_add(1, Ordering::SeqCst);
    loop {
        let job = match rx.lock().unwrap_or_else(|p| p.into_inner()).recv() {
            Ok(j) => j,
            Err(_) => break,
        };
        metrics.queue_depth.fetch_sub(1, Ordering::Relaxed);
        if job.reply.is_closed() {
            tracing::info!(request_id = %job.job.request_id, "client gone before a worker was free; skipped");
            continue;
        }
        metrics.busy.fetch_add(1, Ordering::Relaxed);
        let queue_ms = job.enqueued.elapsed().as_secs_f64() * 1e3;
        let res = catch_unwind(AssertUnwindSafe(|| worker.process(&job.job)))
            .unwrap_or_else(|_| Err(ApiError::internal("the worker panicked on this request")))
            .map(|mut out| {
                out.timings.queue_ms = queue_ms;
                out
            });
        metrics.busy.fetch_sub(1, Ordering::Relaxed);
        let _ = job.reply.send(res);
    }
    tracing::info!(worker = i, "worker stopped");
}

fn label_error(e: LabelError) -> ApiError {
    match e {
        LabelError::DepthSize { .. } => ApiError::unprocessable("size_mismatch", e.to_string()),
        LabelError::Pipeline(p) => ApiError::unprocessable("pipeline", format!("the pipeline rejected the input: {p}")),
        other => ApiError::internal(other.to_string()),
    }
}

impl Worker {
    fn process(&mut self, job: &SegmentJob) -> Result<SegmentOutput, ApiError> {
        let t_all = Instant::now();
        let mut t = Timings::default();
        let t0 = Instant::now();
        let rgb = decode::photo(&job.image, self.limits)?;
        let size = (rgb.width(), rgb.height());
        if size.0 < MIN_SIDE || size.1 < MIN_SIDE {
            return Err(ApiError::unprocessable(
                "too_small",
                format!(
                    "image is {}x{}; both sides must be at least {MIN_SIDE} pixels",
                    size.0, size.1
                ),
            ));
        }
        let label = job
            .label
            .as_deref()
            .map(|b| decode::label(b, self.limits, size, job.label_ignore))
            .transpose()?;
        let sensor = job
            .depth
            .as_deref()
            .map(|b| decode::depth(b, self.limits, size))
            .transpose()?;
        t.decode_ms = ms(t0);
        let (mask, depth, models, mut notes) = match job.method {
            Method::Auto => {
                let resolved = self
                    .policy
                    .resolve(&label_request(job, self.threads))
                    .map_err(|e| ApiError::unprocessable("bad_field", e.to_string()))?;
                // A model of this mode not loaded yet is loaded now and kept; one that fails is
                // left out (noted) and not retried, as a degraded run.
                let mut wanted = resolved.config.clone();
                for slot in [&mut wanted.depth, &mut wanted.semantic_prior, &mut wanted.features] {
                    if slot.as_ref().is_some_and(|n| self.failed.contains(n)) {
                        *slot = None;
                    }
                }
                if let Err(e) = self.labeller.load_also(self.policy.models_dir(), &wanted) {
                    tracing::warn!(mode = %wanted.params.mode, "a model could not be loaded: {e}");
                    let (_, missing) = self.labeller.loaded_part(&wanted);
                    self.failed.extend(missing.into_iter().map(|(_, n)| n));
                }
                let (lc, dropped) = self.labeller.loaded_part(&resolved.config);
                let out = self
                    .labeller
                    .label_as(&lc, &rgb, sensor.as_ref())
                    .map_err(label_error)?;
                let st = out.timings;
                (
                    t.resize_ms,
                    t.depth_ms,
                    t.semantic_ms,
                    t.features_ms,
                    t.pipeline_ms,
                    t.upsample_ms,
                ) = (
                    st.resize_ms,
                    st.depth_ms,
                    st.semantic_ms,
                    st.features_ms,
                    st.pipeline_ms,
                    st.upsample_ms,
                );
                let mut notes: Vec<String> = dropped
                    .into_iter()
                    .map(|(role, name)| format!("{role} model '{name}' failed to load at start-up: ran without it"))
                    .collect();
                notes.extend(out.notes);
                (out.mask, out.depth, out.models, notes)
            }
            Method::Model => {
                let seg = self.segmenter.as_mut().ok_or_else(no_segmenter)?;
                let t0 = Instant::now();
                let s = seg.predict(&rgb).map_err(|e| ApiError::internal(e.to_string()))?;
                t.segmenter_ms = ms(t0);
                let mut models = vec![seg.handle().name().to_string()];
                if sensor.is_some() {
                    models.push("sensor depth (returned only)".into());
                }
                (s.argmax, sensor, models, Vec::new())
            }
        };
        let t0 = Instant::now();
        let metrics = match &label {
            Some((gt, ignore)) => {
                let c = confusion(&mask, gt, ignore.as_ref())
                    .map_err(|e| ApiError::unprocessable("size_mismatch", e.to_string()))?;
                if c.total() == 0 {
                    notes.push(format!(
                        "metrics are null: every label pixel has the label_ignore value {}, so no pixel was scored",
                        job.label_ignore.map(|v| v.to_string()).unwrap_or_default()
                    ));
                }
                Some(Scores::of(&c))
            }
            None => None,
        };
        t.metrics_ms = ms(t0);
        let t0 = Instant::now();
        let mask_png = decode::mask_png(&mask)?;
        let depth = match (job.want_depth, depth) {
            (true, Some(d)) => Some((d.width(), d.height(), d.scale(), decode::depth_png(&d)?)),
            _ => None,
        };
        t.encode_ms = ms(t0);
        t.worker_ms = ms(t_all);
        tracing::debug!(request_id = %job.request_id, ms = t.worker_ms, "segmented");
        Ok(SegmentOutput {
            mask,
            mask_png,
            metrics,
            timings: t,
            models,
            notes,
            depth,
        })
    }
}

/// The error for `method=model` without a segmenter.
pub fn no_segmenter() -> ApiError {
    ApiError::unprocessable(
        "no_segmenter",
        "method=model needs a segmenter-role model in the models directory, and none is installed; use method=auto",
    )
}
