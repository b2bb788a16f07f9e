//! The node: one receiving thread (DDS readers, decoding, depth pairing, publishing) and
//! `workers` labelling threads, each with its own models, fed through a
//! [`LatestSlot`](crate::slot::LatestSlot) of one frame.
//!
//! Frames are decoded at receipt (a bad one is a counted warning there and never reaches a
//! worker); a frame arriving while every worker is busy replaces the waiting one (counted in
//! `dropped_busy`). Results go back to the receiving thread, which publishes them with the
//! input's header and wakes from its poll at once ([`mio1::Waker`]).

use std::collections::VecDeque;
use std::net::{IpAddr, SocketAddr};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context as _, Result};
use freespace_core::grid::{project_mask, CameraMount, GridParams, GroundFrame, GroundGrid, PlaneSource};
use freespace_core::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use freespace_labeller::label::Labelled;
use freespace_labeller::models;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token, Waker};
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile, Subscription};

use crate::convert::{self, InputError};
use crate::diag::{self, MetricsServer};
use crate::msg::{self, CameraInfo, CompressedImage, DiagnosticArray, Header, Image, LabelInfo, OccupancyGrid};
use crate::names::{Remap, Resolver};
use crate::params::{Params, NODE_NAME};
use crate::process::{output_images, Engine, Labelling, OutputImages};
use crate::slot::LatestSlot;
use crate::stats::{Snapshot, Stats};

/// Depth frames kept for pairing.
const DEPTH_HISTORY: usize = 16;
/// `LabelInfo.threshold`: a pixel is `free` when P(free) ≥ 0.5 (the labeller's and the
/// segmenter's arg-max decision).
pub const THRESHOLD: f32 = 0.5;

/// Everything the node needs to run.
#[derive(Debug, Clone)]
pub struct NodeConfig {
    /// Parameters (file and flags merged).
    pub params: Params,
    /// Remapping rules.
    pub remaps: Vec<Remap>,
    /// DDS domain (ROS_DOMAIN_ID).
    pub domain_id: u16,
    /// Local addresses DDS may use (empty: every interface).
    pub networks: Vec<IpAddr>,
}

/// The resolved topic names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    /// Colour input.
    pub image: String,
    /// Whether `image` carries `sensor_msgs/CompressedImage`.
    pub compressed: bool,
    /// Depth input.
    pub depth: Option<String>,
    /// CameraInfo input.
    pub camera_info: Option<String>,
    /// `~/mask`.
    pub mask: String,
    /// `~/probability`.
    pub probability: String,
    /// `~/label_info`.
    pub label_info: String,
    /// `~/overlay`.
    pub overlay: String,
    /// `~/grid`.
    pub grid: String,
    /// `/diagnostics`.
    pub diagnostics: String,
}

impl NodeConfig {
    /// The topic names after namespace and remapping.
    pub fn topics(&self) -> Topics {
        let r = self.resolver();
        let p = &self.params;
        let mut image = r.topic(&p.image_topic);
        let compressed = p.compressed || image.ends_with("/compressed");
        if compressed && !image.ends_with("/compressed") {
            // image_transport's naming: the base topic + `/compressed`.
            image.push_str("/compressed");
        }
        Topics {
            image,
            compressed,
            depth: p.depth_topic.as_deref().map(|d| r.topic(d)),
            camera_info: p.camera_info_topic.as_deref().map(|d| r.topic(d)),
            mask: r.topic("~/mask"),
            probability: r.topic("~/probability"),
            label_info: r.topic("~/label_info"),
            overlay: r.topic("~/overlay"),
            grid: r.topic("~/grid"),
            diagnostics: r.topic("/diagnostics"),
        }
    }

    fn resolver(&self) -> Resolver {
        Resolver::new(&self.params.namespace, NODE_NAME, &self.remaps)
    }

    /// The models directory.
    pub fn models_dir(&self) -> PathBuf {
        self.params.models.clone().unwrap_or_else(models::default_models_dir)
    }
}

pub use crate::process::label_request;

/// Parameters the node checks before it loads anything (the pipeline's are checked by the
/// policy).
pub fn check_params(p: &Params) -> Result<()> {
    if p.workers == 0 {
        bail!("workers must be at least 1");
    }
    if p.grid {
        grid_params(p).size().context("grid parameters")?;
        if !(p.camera_height.is_finite() && p.camera_height > 0.0) {
            bail!("camera_height must be a positive number of metres, got {}", p.camera_height);
        }
        if !p.camera_pitch.is_finite() {
            bail!("camera_pitch must be a number of degrees, got {}", p.camera_pitch);
        }
    }
    Ok(())
}

/// The grid geometry of the parameters.
pub fn grid_params(p: &Params) -> GridParams {
    GridParams { resolution_m: p.grid_resolution, length_m: p.grid_length, width_m: p.grid_width, ..GridParams::default() }
}

/// The camera mount of the parameters (scale of monocular depth; floor when no plane).
pub fn mount(p: &Params) -> CameraMount {
    CameraMount { height_m: p.camera_height, pitch_down_deg: p.camera_pitch }
}

/// The `~/grid` of one labelled frame: `mask` projected onto the labeller's ground plane (from
/// `labelled`, method auto) or, without one, onto the floor of [`mount`]. Intrinsics: those the
/// labeller used, else `camera` (CameraInfo), else the labeller's default field of view. Depth
/// (the labeller's) tells occluded cells from obstacles when the plane was fitted on it.
pub fn grid_for(p: &Params, mask: &Mask, labelled: Option<&Labelled>, camera: Option<&Intrinsics>) -> Result<GroundGrid> {
    let (w, h) = (mask.width(), mask.height());
    let intrinsics = match (labelled, camera) {
        (Some(l), _) => l.intrinsics.scaled(l.work_size.0, l.work_size.1, w, h),
        (None, Some(k)) => *k,
        (None, None) => Intrinsics::default_for(w, h),
    };
    let depth = labelled.and_then(|l| l.depth.as_ref());
    let frame = GroundFrame::choose(labelled.and_then(|l| l.ground.as_ref()), depth.map(|d| d.scale()), &mount(p))
        .ok_or_else(|| anyhow!("no ground frame: camera_height {} is not a positive height", p.camera_height))?;
    // Depth of another scale than the plane's says nothing about occlusion.
    let depth = depth.filter(|d| frame.source != PlaneSource::Mount || d.scale() == DepthScale::Metric);
    Ok(project_mask(mask, &intrinsics, &frame, depth, &grid_params(p))?)
}

/// One frame for a worker.
struct Frame {
    header: Header,
    rgb: RgbImage,
    depth: Option<DepthMap>,
    /// Intrinsics from CameraInfo at this frame's size.
    camera: Option<Intrinsics>,
    received: Instant,
    /// When it was decoded and checked (put in the slot).
    decoded: Instant,
}

/// A worker's result.
struct Output {
    header: Header,
    mask: Mask,
    /// P(free) per pixel when the method gives one (the segmenter); else the mask as 0/1.
    probability: Option<Vec<f32>>,
    rgb: Option<RgbImage>,
    grid: Option<GroundGrid>,
    received: Instant,
    /// When the worker finished.
    done: Instant,
}

/// A node started by [`start`].
pub struct RunningNode {
    stats: Arc<Stats>,
    /// Where `/metrics` listens, with `metrics_port`.
    pub metrics_addr: Option<SocketAddr>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
    /// The topic names in use.
    pub topics: Topics,
}

impl RunningNode {
    /// The counters now.
    pub fn stats(&self) -> Snapshot {
        self.stats.snapshot()
    }

    /// Asks the node to stop (as SIGINT does) and waits for it.
    pub fn stop(mut self) -> Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        self.join_inner()
    }

    fn join_inner(&mut self) -> Result<()> {
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| anyhow!("the node thread panicked"))?,
            None => Ok(()),
        }
    }
}

impl Drop for RunningNode {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        let _ = self.join_inner();
    }
}

/// Starts the node on its own thread; returns once the models are loaded and the topics exist.
pub fn start(config: NodeConfig) -> Result<RunningNode> {
    let stats = Arc::new(Stats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let topics = config.topics();
    let (s, st) = (stats.clone(), stop.clone());
    let thread = std::thread::Builder::new()
        .name("freespace-ros2".into())
        .spawn(move || run(&config, &st, &s, Some(ready_tx)))?;
    let mut node = RunningNode { stats, stop, thread: Some(thread), topics, metrics_addr: None };
    match ready_rx.recv() {
        Ok(r) => {
            node.metrics_addr = r.metrics_addr;
            Ok(node)
        }
        Err(_) => {
            node.join_inner()?;
            bail!("the node stopped before it was ready")
        }
    }
}

/// Every warning is counted; the first three of a kind and then every 100th are logged.
fn worth_logging(n: u64) -> bool {
    n <= 3 || n.is_multiple_of(100)
}

fn log(line: String) {
    eprintln!("freespace ros2: {line}");
}

fn topic(node: &mut Node, name: &str, ty: (&str, &str), qos: &QosProfile) -> Result<ros2_client::dds::rustdds::Topic> {
    let n = Name::parse(name).map_err(|e| anyhow!("topic name '{name}': {e:?}"))?;
    node.create_topic(&n, MessageTypeName::new(ty.0, ty.1), qos).map_err(|e| anyhow!("topic {name}: {e:?}"))
}

/// The sensor-data profile (best effort, keep last 1) or, with `reliable`, reliable keep-last 1.
fn input_qos(reliable: bool) -> QosProfile {
    let q = QosProfile::subscription_default();
    if reliable { q.reliability_reliable(WhenFull::DEFAULT) } else { q }
}

/// Outputs: reliable, volatile, keep last 1; a full send window waits at most 20 ms.
fn output_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(20)))
        .history(History::KeepLast { depth: 1 })
}

/// `~/label_info`: reliable, transient local (latched), keep last 1.
fn latched_qos() -> QosProfile {
    output_qos().durability(Durability::TransientLocal)
}

struct Pubs {
    mask: Publisher<Image>,
    probability: Publisher<Image>,
    overlay: Option<Publisher<Image>>,
    grid: Option<Publisher<OccupancyGrid>>,
    _label_info: Publisher<LabelInfo>,
}

impl Pubs {
    fn publish(&self, out: Output, stats: &Stats) {
        let rgb = if self.overlay.is_some() { out.rgb.as_ref() } else { None };
        let OutputImages { mask, probability: prob, overlay } = output_images(&out.header, &out.mask, out.probability.as_deref(), rgb);
        if self.mask.publish(mask).is_err() {
            stats.warn("publish_failed");
        } else {
            Stats::inc(&stats.published);
            stats.stage("publish", out.done.elapsed().as_secs_f64() * 1e3);
            stats.latency(out.received.elapsed().as_secs_f64() * 1e3);
        }
        if let (Some(p), Some(g)) = (&self.grid, &out.grid) {
            if p.publish(convert::grid_msg(&out.header, g)).is_err() {
                stats.warn("publish_failed");
            } else {
                Stats::inc(&stats.grids_published);
            }
        }
        if self.probability.publish(prob).is_err() {
            stats.warn("publish_failed");
        }
        if let (Some(p), Some(m)) = (&self.overlay, overlay) {
            if p.publish(m).is_err() {
                stats.warn("publish_failed");
            }
        }
    }
}

/// Pairs images with depth frames by nearest stamp within a tolerance.
struct Pairing {
    tolerance_ns: i64,
    depths: VecDeque<(i64, DepthMap)>,
    pending: Option<Frame>,
}

impl Pairing {
    /// The depth nearest to `stamp`, if within the tolerance.
    fn nearest(&self, stamp: i64) -> Option<&DepthMap> {
        self.depths
            .iter()
            .map(|(t, d)| ((t - stamp).abs(), d))
            .filter(|(dt, _)| *dt <= self.tolerance_ns)
            .min_by_key(|(dt, _)| *dt)
            .map(|(_, d)| d)
    }

    /// A frame with its depth, or `None` (kept pending, the older pending one is returned as
    /// dropped in `.1`).
    fn image(&mut self, mut f: Frame) -> (Option<Frame>, bool) {
        match self.nearest(f.header.stamp.nanos()) {
            Some(d) => {
                f.depth = Some(d.clone());
                (Some(f), false)
            }
            None => (None, self.pending.replace(f).is_some()),
        }
    }

    fn depth(&mut self, stamp: i64, d: DepthMap) -> Option<Frame> {
        if self.depths.len() == DEPTH_HISTORY {
            self.depths.pop_front();
        }
        self.depths.push_back((stamp, d));
        let p = self.pending.take()?;
        match self.nearest(p.header.stamp.nanos()) {
            Some(d) => Some(Frame { depth: Some(d.clone()), ..p }),
            None => {
                self.pending = Some(p);
                None
            }
        }
    }
}

/// What [`run`] tells its caller once the topics exist.
#[derive(Debug, Clone)]
pub struct Ready {
    /// Where `/metrics` listens (with `metrics_port`).
    pub metrics_addr: Option<SocketAddr>,
}

enum Input {
    Raw(Subscription<Image>),
    Compressed(Subscription<CompressedImage>),
}

const IMAGE: Token = Token(1);
const DEPTH: Token = Token(2);
const WAKE: Token = Token(3);
const CAMERA_INFO: Token = Token(4);

/// Runs the node until `stop` is set: loads one engine per worker, creates the topics, then
/// receives, labels and publishes; on stop, finishes the frames in flight, publishes them and
/// leaves the graph (drops the node). `ready` is told once the topics exist.
pub fn run(config: &NodeConfig, stop: &AtomicBool, stats: &Arc<Stats>, ready: Option<mpsc::Sender<Ready>>) -> Result<()> {
    let p = &config.params;
    check_params(p)?;
    let topics = config.topics();
    let workers = p.workers.max(1);

    // Workers first: a configuration that cannot load fails before the node joins the graph.
    let slot: Arc<LatestSlot<Frame>> = Arc::new(LatestSlot::new());
    let mut poll = Poll::new().context("mio poll")?;
    let waker = Arc::new(Waker::new(poll.registry(), WAKE).context("mio waker")?);
    let (out_tx, out_rx) = mpsc::channel::<Output>();
    let (load_tx, load_rx) = mpsc::channel::<Result<()>>();
    let mut handles = Vec::new();
    for i in 0..workers {
        let (slot, out_tx, load_tx, waker, stats, cfg) = (slot.clone(), out_tx.clone(), load_tx.clone(), waker.clone(), stats.clone(), config.clone());
        let keep_rgb = p.overlay;
        let params = p.clone();
        handles.push(std::thread::Builder::new().name(format!("freespace-ros2-worker-{i}")).spawn(move || {
            let quiet = |_: String| {};
            let mut engine = match Engine::load(&cfg.params, if i == 0 { &log } else { &quiet }) {
                Ok(e) => {
                    let _ = load_tx.send(Ok(()));
                    e
                }
                Err(e) => {
                    let _ = load_tx.send(Err(e));
                    return;
                }
            };
            while let Some(f) = slot.take() {
                stats.stage("wait", f.decoded.elapsed().as_secs_f64() * 1e3);
                let t0 = Instant::now();
                let res = catch_unwind(AssertUnwindSafe(|| engine.run(&f.rgb, f.depth.as_ref(), f.camera.as_ref())));
                match res {
                    Ok(Ok(Labelling { mask, probability, labelled })) => {
                        Stats::inc(&stats.processed);
                        stats.stage("label", t0.elapsed().as_secs_f64() * 1e3);
                        if let Some(t) = labelled.as_ref().map(|l| l.timings) {
                            for (stage, ms) in [("resize", t.resize_ms), ("depth", t.depth_ms), ("semantic", t.semantic_ms), ("features", t.features_ms), ("pipeline", t.pipeline_ms), ("upsample", t.upsample_ms)] {
                                if ms > 0.0 {
                                    stats.stage(stage, ms);
                                }
                            }
                        }
                        let grid = if params.grid {
                            let t0 = Instant::now();
                            match catch_unwind(AssertUnwindSafe(|| grid_for(&params, &mask, labelled.as_ref(), f.camera.as_ref()))) {
                                Ok(Ok(g)) => {
                                    stats.stage("grid", t0.elapsed().as_secs_f64() * 1e3);
                                    stats.plane(match g.frame.source {
                                        PlaneSource::FittedMetric => "fitted_metric",
                                        PlaneSource::FittedRelative => "fitted_relative",
                                        PlaneSource::Mount => "mount",
                                    });
                                    Some(g)
                                }
                                Ok(Err(e)) => {
                                    let n = stats.warn("grid_failed");
                                    if worth_logging(n) {
                                        log(format!("warning: no grid for frame {}.{:09} ({n} so far): {e:#}", f.header.stamp.sec, f.header.stamp.nanosec));
                                    }
                                    None
                                }
                                Err(_) => {
                                    stats.warn("grid_failed");
                                    None
                                }
                            }
                        } else {
                            None
                        };
                        let out = Output {
                            header: f.header,
                            mask,
                            probability,
                            rgb: keep_rgb.then_some(f.rgb),
                            grid,
                            received: f.received,
                            done: Instant::now(),
                        };
                        if out_tx.send(out).is_err() {
                            break;
                        }
                        let _ = waker.wake();
                    }
                    Ok(Err(e)) => {
                        let n = stats.warn("label_failed");
                        log(format!("warning: labelling frame {}.{:09} failed ({n} so far): {e:#}", f.header.stamp.sec, f.header.stamp.nanosec));
                    }
                    Err(_) => {
                        let n = stats.warn("label_failed");
                        log(format!("warning: the pipeline panicked on frame {}.{:09} ({n} so far); skipped", f.header.stamp.sec, f.header.stamp.nanosec));
                    }
                }
            }
        })?);
    }
    drop(out_tx);
    drop(load_tx);
    let t0 = Instant::now();
    for _ in 0..workers {
        match load_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                slot.close();
                for h in handles {
                    let _ = h.join();
                }
                return Err(e);
            }
            Err(_) => bail!("a worker stopped while loading its models"),
        }
    }
    log(format!("{workers} worker(s) loaded their models in {:.1} s", t0.elapsed().as_secs_f64()));
    let metrics = match p.metrics_port {
        Some(port) => {
            let m = MetricsServer::start(port, stats.clone(), workers);
            if m.is_err() {
                slot.close();
            }
            let m = m?;
            log(format!("Prometheus metrics on http://{}/metrics", m.addr));
            Some(m)
        }
        None => None,
    };

    // The graph.
    let mut dpb = DomainParticipantBuilder::new(config.domain_id);
    if !config.networks.is_empty() {
        dpb = dpb.with_only_networks(config.networks.iter().copied());
    }
    let dp = dpb.build().map_err(|e| anyhow!("DDS participant on domain {}: {e:?}", config.domain_id))?;
    let context = Context::from_domain_participant(dp).map_err(|e| anyhow!("ROS 2 context: {e:?}"))?;
    let resolver = config.resolver();
    let node_name = NodeName::new(&resolver.namespace, NODE_NAME).map_err(|e| anyhow!("node name in namespace '{}': {e:?}", resolver.namespace))?;
    let mut node = context
        .new_node(node_name, NodeOptions::new().enable_rosout(false))
        .map_err(|e| anyhow!("creating the node: {e:?}"))?;
    let in_qos = input_qos(p.reliable);
    let mut input = if topics.compressed {
        let t = topic(&mut node, &topics.image, msg::types::COMPRESSED_IMAGE, &in_qos)?;
        Input::Compressed(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {}: {e:?}", topics.image))?)
    } else {
        let t = topic(&mut node, &topics.image, msg::types::IMAGE, &in_qos)?;
        Input::Raw(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {}: {e:?}", topics.image))?)
    };
    let mut depth_sub: Option<Subscription<Image>> = match &topics.depth {
        Some(d) => {
            let t = topic(&mut node, d, msg::types::IMAGE, &in_qos)?;
            Some(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {d}: {e:?}"))?)
        }
        None => None,
    };
    let mut info_sub: Option<Subscription<CameraInfo>> = match &topics.camera_info {
        Some(c) => {
            let t = topic(&mut node, c, msg::types::CAMERA_INFO, &in_qos)?;
            Some(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {c}: {e:?}"))?)
        }
        None => None,
    };
    let out_qos = output_qos();
    let mk = |node: &mut Node, name: &str| -> Result<Publisher<Image>> {
        let t = topic(node, name, msg::types::IMAGE, &out_qos)?;
        node.create_publisher(&t, None).map_err(|e| anyhow!("publishing {name}: {e:?}"))
    };
    let label_info_topic = topic(&mut node, &topics.label_info, msg::types::LABEL_INFO, &latched_qos())?;
    let label_info: Publisher<LabelInfo> = node
        .create_publisher(&label_info_topic, None)
        .map_err(|e| anyhow!("publishing {}: {e:?}", topics.label_info))?;
    label_info
        .publish(msg::label_info(THRESHOLD))
        .map_err(|e| anyhow!("publishing {}: {e:?}", topics.label_info))?;
    let pubs = Pubs {
        mask: mk(&mut node, &topics.mask)?,
        probability: mk(&mut node, &topics.probability)?,
        overlay: if p.overlay { Some(mk(&mut node, &topics.overlay)?) } else { None },
        grid: if p.grid {
            let t = topic(&mut node, &topics.grid, msg::types::OCCUPANCY_GRID, &out_qos)?;
            Some(node.create_publisher(&t, None).map_err(|e| anyhow!("publishing {}: {e:?}", topics.grid))?)
        } else {
            None
        },
        _label_info: label_info,
    };
    let diagnostics: Option<Publisher<DiagnosticArray>> = if p.diagnostics_period_s > 0.0 {
        let t = topic(&mut node, &topics.diagnostics, msg::types::DIAGNOSTIC_ARRAY, &out_qos)?;
        Some(node.create_publisher(&t, None).map_err(|e| anyhow!("publishing {}: {e:?}", topics.diagnostics))?)
    } else {
        None
    };
    match &mut input {
        Input::Raw(s) => poll.registry().register(s, IMAGE, Interest::READABLE),
        Input::Compressed(s) => poll.registry().register(s, IMAGE, Interest::READABLE),
    }
    .context("registering the image reader")?;
    if let Some(s) = depth_sub.as_mut() {
        poll.registry().register(s, DEPTH, Interest::READABLE).context("registering the depth reader")?;
    }
    if let Some(s) = info_sub.as_mut() {
        poll.registry().register(s, CAMERA_INFO, Interest::READABLE).context("registering the camera info reader")?;
    }
    let fq_name = format!("{}{}{NODE_NAME}", resolver.namespace, if resolver.namespace == "/" { "" } else { "/" });
    log(format!(
        "domain {}, node {fq_name}: {} ({}{}{}) -> {}, {}, {}{}{}{}",
        config.domain_id,
        topics.image,
        if topics.compressed { "CompressedImage" } else { "Image" },
        topics.depth.as_deref().map(|d| format!(", depth {d}")).unwrap_or_default(),
        topics.camera_info.as_deref().map(|d| format!(", camera info {d}")).unwrap_or_default(),
        topics.mask,
        topics.probability,
        topics.label_info,
        if p.overlay { format!(", {}", topics.overlay) } else { String::new() },
        if p.grid { format!(", {}", topics.grid) } else { String::new() },
        if diagnostics.is_some() { format!(", {}", topics.diagnostics) } else { String::new() },
    ));
    if topics.camera_info.is_none() {
        log(format!("no camera_info_topic: intrinsics from the default horizontal field of view ({} degrees)", Intrinsics::DEFAULT_HFOV_DEG));
    }
    if let Some(r) = ready {
        let _ = r.send(Ready { metrics_addr: metrics.as_ref().map(|m| m.addr) });
    }

    let mut pairing = Pairing { tolerance_ns: (p.sync_tolerance_ms * 1e6) as i64, depths: VecDeque::new(), pending: None };
    let mut events = Events::with_capacity(16);
    let period = (p.stats_period_s > 0.0).then(|| Duration::from_secs_f64(p.stats_period_s));
    let mut last_stats = Instant::now();
    let diag_period = (p.diagnostics_period_s > 0.0).then(|| Duration::from_secs_f64(p.diagnostics_period_s));
    let mut last_diag = (Instant::now(), Snapshot::default());
    let mut camera_info: Option<CameraInfo> = None;
    let mut closing = false;
    let warn = |e: &InputError, what: &str, stamp: &msg::Time| {
        let n = stats.warn(e.kind());
        // Every warning is counted; the first few of each kind and then every 100th are logged.
        if worth_logging(n) {
            log(format!("warning: {what} {}.{:09} rejected ({} #{n}): {e}", stamp.sec, stamp.nanosec, e.kind()));
        }
    };
    let submit = |f: Frame| {
        if slot.put(f).is_some() {
            Stats::inc(&stats.dropped_busy);
        }
    };
    loop {
        if let Err(e) = poll.poll(&mut events, Some(Duration::from_millis(100))) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                log(format!("warning: poll failed: {e}"));
            }
        }
        if !closing && stop.load(Ordering::SeqCst) {
            closing = true;
            if slot.close().is_some() {
                Stats::inc(&stats.dropped_busy);
            }
            log("stopping: finishing the frames in flight".into());
        }
        if !closing {
            // Edge-triggered readers: take everything each round.
            let mut frames: Vec<Frame> = Vec::new();
            match &input {
                Input::Raw(s) => loop {
                    match s.take() {
                        Ok(Some((m, _))) => {
                            let received = Instant::now();
                            Stats::inc(&stats.received);
                            let r = convert::image_to_rgb(&m, p.max_pixels);
                            stats.stage("decode", received.elapsed().as_secs_f64() * 1e3);
                            match r {
                                Ok(rgb) => frames.push(Frame { header: m.header, rgb, depth: None, camera: None, received, decoded: Instant::now() }),
                                Err(e) => warn(&e, "image", &m.header.stamp),
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            stats.warn("bad_message");
                            log(format!("warning: an image message could not be read: {e:?}"));
                            break;
                        }
                    }
                },
                Input::Compressed(s) => loop {
                    match s.take() {
                        Ok(Some((m, _))) => {
                            let received = Instant::now();
                            Stats::inc(&stats.received);
                            let r = convert::compressed_to_rgb(&m, p.max_pixels);
                            stats.stage("decode", received.elapsed().as_secs_f64() * 1e3);
                            match r {
                                Ok(rgb) => frames.push(Frame { header: m.header, rgb, depth: None, camera: None, received, decoded: Instant::now() }),
                                Err(e) => warn(&e, "compressed image", &m.header.stamp),
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            stats.warn("bad_message");
                            log(format!("warning: a compressed image message could not be read: {e:?}"));
                            break;
                        }
                    }
                },
            }
            if let Some(s) = &info_sub {
                loop {
                    match s.take() {
                        Ok(Some((m, _))) => {
                            Stats::inc(&stats.camera_info_received);
                            let (w, h) = (m.width, m.height);
                            if !convert::camera_info_is_usable(&m) {
                                let n = stats.warn("bad_camera_info");
                                if worth_logging(n) {
                                    log(format!("warning: camera info {}.{:09} has no usable intrinsics (k = {:?}, {w}x{h}); the default field of view is used (bad_camera_info #{n})", m.header.stamp.sec, m.header.stamp.nanosec, m.k));
                                }
                                camera_info = None;
                            } else {
                                camera_info = Some(m);
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            stats.warn("bad_message");
                            log(format!("warning: a camera info message could not be read: {e:?}"));
                            break;
                        }
                    }
                }
            }
            if let Some(info) = &camera_info {
                for f in frames.iter_mut() {
                    f.camera = convert::camera_info_intrinsics(info, f.rgb.width(), f.rgb.height());
                    if f.camera.is_none() {
                        let n = stats.warn("camera_info_size_mismatch");
                        if worth_logging(n) {
                            log(format!("warning: camera info is for {}x{}, the image is {}x{} (another aspect ratio): the default field of view is used (#{n})", info.width, info.height, f.rgb.width(), f.rgb.height()));
                        }
                    }
                }
            }
            let mut paired: Vec<Frame> = Vec::new();
            for f in frames {
                if depth_sub.is_none() {
                    paired.push(f);
                } else {
                    let (ready, dropped) = pairing.image(f);
                    if dropped {
                        Stats::inc(&stats.dropped_unpaired);
                    }
                    paired.extend(ready);
                }
            }
            if let Some(s) = &depth_sub {
                loop {
                    match s.take() {
                        Ok(Some((m, _))) => {
                            Stats::inc(&stats.depth_received);
                            match convert::image_to_depth(&m, p.max_pixels) {
                                Ok(d) => paired.extend(pairing.depth(m.header.stamp.nanos(), d)),
                                Err(e) => warn(&e, "depth", &m.header.stamp),
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            stats.warn("bad_message");
                            log(format!("warning: a depth message could not be read: {e:?}"));
                            break;
                        }
                    }
                }
            }
            for f in paired {
                if let Some(d) = &f.depth {
                    if (d.width(), d.height()) != (f.rgb.width(), f.rgb.height()) {
                        let e = InputError::DepthSize { dw: d.width(), dh: d.height(), iw: f.rgb.width(), ih: f.rgb.height() };
                        warn(&e, "image", &f.header.stamp);
                        continue;
                    }
                }
                submit(f);
            }
        }
        while let Ok(out) = out_rx.try_recv() {
            pubs.publish(out, stats);
        }
        if let Some(period) = period {
            if last_stats.elapsed() >= period {
                last_stats = Instant::now();
                log(stats.snapshot().line());
            }
        }
        if let (Some(period), Some(d)) = (diag_period, &diagnostics) {
            if last_diag.0.elapsed() >= period {
                let now = stats.snapshot();
                let st = diag::status(&fq_name, &now, &last_diag.1, last_diag.0.elapsed().as_secs_f64());
                if d.publish(diag::array(st)).is_err() {
                    stats.warn("publish_failed");
                }
                last_diag = (Instant::now(), now);
            }
        }
        if closing && handles.iter().all(|h| h.is_finished()) {
            for h in handles {
                let _ = h.join();
            }
            while let Ok(out) = out_rx.try_recv() {
                pubs.publish(out, stats);
            }
            break;
        }
    }
    log(format!("stopped: {}", stats.snapshot().line()));
    drop(pubs);
    drop(diagnostics);
    drop(input);
    drop(depth_sub);
    drop(info_sub);
    drop(metrics);
    drop(node);
    drop(context);
    Ok(())
}
