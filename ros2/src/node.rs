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
use freespace_core::grid::{GridParams, GroundGrid};
use freespace_core::image::{DepthMap, Intrinsics, Mask, RgbImage};
use freespace_core::mount::{Mount, MountSource};
use freespace_labeller::label::Labelled;
use freespace_labeller::models;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token, Waker};
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile, Subscription};

use crate::convert::{self, InputError};
use crate::diag::{self, MetricsServer};
use crate::msg::{self, CameraInfo, CompressedImage, DiagnosticArray, Header, Image, LabelInfo, OccupancyGrid, PointCloud2, TFMessage};
use crate::names::{Remap, Resolver};
use crate::params::{Params, NODE_NAME};
use crate::process::{decision_name, frame_outputs, parameter_mount, source_name, Engine, FrameOutputs, GroundState, MountInfo};
use crate::slot::LatestSlot;
use crate::stats::{Snapshot, Stats};
use crate::tf::TfTree;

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
    /// `~/confidence`.
    pub confidence: String,
    /// `~/points`.
    pub points: String,
    /// `~/probability`.
    pub probability: String,
    /// `~/label_info`.
    pub label_info: String,
    /// `~/overlay`.
    pub overlay: String,
    /// `~/grid`.
    pub grid: String,
    /// `~/grid_base`.
    pub grid_base: String,
    /// `/tf_static` (input, with `tf`).
    pub tf_static: String,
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
            confidence: r.topic("~/confidence"),
            points: r.topic("~/points"),
            probability: r.topic("~/probability"),
            label_info: r.topic("~/label_info"),
            overlay: r.topic("~/overlay"),
            grid: r.topic("~/grid"),
            grid_base: r.topic("~/grid_base"),
            tf_static: r.topic("/tf_static"),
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
    }
    parameter_mount(p).context("camera_height / camera_pitch / camera_roll")?;
    if p.decimation == 0 {
        bail!("decimation must be at least 1 (1: the input's resolution)");
    }
    if !(p.max_range.is_finite() && p.max_range > 0.0) {
        bail!("max_range must be a positive number of metres, got {}", p.max_range);
    }
    if !(p.plane_tolerance_deg.is_finite() && p.plane_tolerance_deg >= 0.0) {
        bail!("plane_tolerance_deg must be a non-negative number of degrees, got {}", p.plane_tolerance_deg);
    }
    for (name, v) in [("min_rate_hz", p.min_rate_hz), ("max_latency_ms", p.max_latency_ms)] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} must be a non-negative number (0: off), got {v}");
        }
    }
    if p.base_frame.trim_start_matches('/').is_empty() {
        bail!("base_frame must name a frame (e.g. base_footprint)");
    }
    if p.learn {
        if p.method != crate::params::Method::Model {
            bail!("learn swaps the live segmenter for the students it trains: use method model (the labeller is the teacher, in the background)");
        }
        if p.joint_states_topic.is_some() && p.wheel_radius.is_none() {
            bail!("joint_states_topic needs wheel_radius (metres) to turn the wheels' rad/s into m/s");
        }
        if p.learn_every == 0 || p.learn_keep < 2 {
            bail!("learn_every must be at least 1 and learn_keep at least 2");
        }
        if !(p.learn_margin.is_finite() && p.learn_margin >= 0.0) {
            bail!("learn_margin must be a non-negative IoU difference, got {}", p.learn_margin);
        }
        for (name, v) in [("wheel_radius", p.wheel_radius), ("track_width", p.track_width)] {
            if v.is_some_and(|v| !(v.is_finite() && v > 0.0)) {
                bail!("{name} must be a positive number of metres");
            }
        }
    }
    Ok(())
}

/// Takes every odometry, joint state and laser message waiting and gives them to the learner
/// (a message that cannot be read is a counted `bad_message`; joint states without the
/// configured wheels a counted `bad_joint_state`).
fn feed_learner(l: &crate::learn::Learner, odom: Option<&Subscription<msg::Odometry>>, joints: Option<&Subscription<msg::JointState>>, scan: Option<&Subscription<msg::LaserScan>>, stats: &Stats) {
    let bad = |what: &str, e: String| {
        let n = stats.warn("bad_message");
        if worth_logging(n) {
            log(format!("warning: a {what} message could not be read (bad_message #{n}): {e}"));
        }
    };
    if let Some(s) = odom {
        loop {
            match s.take() {
                Ok(Some((m, _))) => l.odometry(m.header.stamp.nanos(), m.twist.twist.linear.x, m.twist.twist.angular.z),
                Ok(None) => break,
                Err(e) => {
                    bad("odometry", format!("{e:?}"));
                    break;
                }
            }
        }
    }
    if let Some(s) = joints {
        loop {
            match s.take() {
                Ok(Some((m, _))) => {
                    if let Err(e) = l.joint_state(m.header.stamp.nanos(), &m.name, &m.velocity) {
                        let n = stats.warn("bad_joint_state");
                        if worth_logging(n) {
                            log(format!("warning: joint state {}.{:09}: {e} (bad_joint_state #{n})", m.header.stamp.sec, m.header.stamp.nanosec));
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    bad("joint state", format!("{e:?}"));
                    break;
                }
            }
        }
    }
    if let Some(s) = scan {
        loop {
            match s.take() {
                Ok(Some((m, _))) => l.laser(&freespace_logs::msgs::LaserScan {
                    stamp: m.header.stamp.nanos(),
                    angle_min: m.angle_min,
                    angle_increment: m.angle_increment,
                    range_min: m.range_min,
                    range_max: m.range_max,
                    ranges: m.ranges,
                }),
                Ok(None) => break,
                Err(e) => {
                    bad("laser scan", format!("{e:?}"));
                    break;
                }
            }
        }
    }
}

/// Starts the online learner of `learn`: the teacher is the labeller with the policy's
/// default profile (the best labels; it runs in the background), the student the deployed
/// recipe, the first to beat the live segmenter `segmenter_dir(p)`.
fn start_learner(p: &Params, stats: &Arc<Stats>) -> Result<crate::learn::Learner> {
    use crate::learn::{LearnConfig, LearnPaths, Learner};
    let models_dir = crate::process::models_dir(p);
    let initial = crate::process::segmenter_dir(p)?;
    let rules = freespace_logs::PositivesConfig { wheel_radius: p.wheel_radius, track_width: p.track_width, ..freespace_logs::PositivesConfig::default() };
    let cfg = LearnConfig { rules, every: p.learn_every, keep: p.learn_keep, margin: p.learn_margin, ..LearnConfig::default() };
    let teacher = Params {
        method: crate::params::Method::Auto,
        profile: freespace_labeller::policy::Profile::Default,
        depth_topic: None,
        threads: 1,
        workers: 1,
        ..p.clone()
    };
    let paths = LearnPaths { work_dir: crate::learn::session_work_dir(&models_dir), models_dir };
    log(format!(
        "learn: positives by the paper's rules (wheels > {} m/s over {} s, nothing within {} m), the labeller (profile default) as teacher, a student every {} positives; work in {}",
        cfg.rules.speed, cfg.rules.window, cfg.rules.min_range, cfg.every, paths.work_dir.display()
    ));
    let l = Learner::start(cfg, paths, Some(initial), Box::new(move || Engine::load(&teacher, &|l| log(format!("learn teacher: {l}")))), Arc::new(log))?;
    stats.set_learn(l.stats().clone());
    Ok(l)
}

/// The grid geometry of the parameters.
pub fn grid_params(p: &Params) -> GridParams {
    GridParams { resolution_m: p.grid_resolution, length_m: p.grid_length, width_m: p.grid_width, ..GridParams::default() }
}

/// The `~/grid` the node makes of a frame labelled first (its plane smoother has no history),
/// with the parameters' mount: the node's own grid for any frame when the mount is known.
pub fn grid_for(p: &Params, mask: &Mask, labelled: Option<&Labelled>, camera: Option<&Intrinsics>) -> Result<GroundGrid> {
    let mount = parameter_mount(p)?;
    let g = GroundState::default().ground(p, mask, labelled, camera, &mount)?;
    crate::process::camera_grid(p, mask, labelled, &g)
}

/// One frame for a worker.
struct Frame {
    header: Header,
    rgb: RgbImage,
    depth: Option<DepthMap>,
    /// Intrinsics from CameraInfo at this frame's size.
    camera: Option<Intrinsics>,
    /// The camera's mount when the frame arrived.
    mount: MountInfo,
    received: Instant,
    /// When it was decoded and checked (put in the slot).
    decoded: Instant,
}

/// A worker's result: every message to publish.
struct Output {
    outs: FrameOutputs,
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

/// `/tf_static` as tf2 subscribes it: reliable, transient local, keep last 100.
fn tf_static_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 100 })
}

/// `~/label_info`: reliable, transient local (latched), keep last 1.
fn latched_qos() -> QosProfile {
    output_qos().durability(Durability::TransientLocal)
}

struct Pubs {
    mask: Publisher<Image>,
    confidence: Publisher<Image>,
    points: Option<Publisher<PointCloud2>>,
    probability: Publisher<Image>,
    overlay: Option<Publisher<Image>>,
    grid: Option<Publisher<OccupancyGrid>>,
    grid_base: Option<Publisher<OccupancyGrid>>,
    _label_info: Publisher<LabelInfo>,
}

impl Pubs {
    /// Publishes one frame's outputs: the layer's three inputs first (mask, confidence, cloud:
    /// an exact-time synchroniser waits for all three), then the grids, probability, overlay.
    fn publish(&self, out: Output, stats: &Stats) {
        let o = out.outs;
        let sent = |ok: bool| {
            if !ok {
                stats.warn("publish_failed");
            }
            ok
        };
        if sent(self.mask.publish(o.layer.mask).is_ok()) {
            Stats::inc(&stats.published);
        }
        sent(self.confidence.publish(o.layer.confidence).is_ok());
        if let (Some(p), Some(c)) = (&self.points, o.layer.points) {
            if sent(p.publish(c).is_ok()) {
                Stats::inc(&stats.clouds_published);
            }
        }
        stats.stage("publish", out.done.elapsed().as_secs_f64() * 1e3);
        stats.latency(out.received.elapsed().as_secs_f64() * 1e3);
        if let (Some(p), Some(g)) = (&self.grid, o.grid) {
            if sent(p.publish(g).is_ok()) {
                Stats::inc(&stats.grids_published);
            }
        }
        if let (Some(p), Some(g)) = (&self.grid_base, o.grid_base) {
            sent(p.publish(g).is_ok());
        }
        sent(self.probability.publish(o.probability).is_ok());
        if let (Some(p), Some(m)) = (&self.overlay, o.overlay) {
            sent(p.publish(m).is_ok());
        }
    }
}

/// Degrees to one decimal without a "-0.0" for a level camera.
fn tenth(deg: f64) -> f64 {
    (deg * 10.0).round() / 10.0 + 0.0
}

/// The camera's mount in use: the parameters', replaced by `/tf_static`'s once it links the
/// base frame with the camera's frame. A bad transform is a counted warning (`bad_transform`)
/// and the parameters stay.
struct MountState {
    params: Mount,
    use_tf: bool,
    base_frame: String,
    camera_frame: Option<String>,
    tree: TfTree,
    /// The last lookup: camera frame and its result.
    cached: Option<(String, MountInfo)>,
}

impl MountState {
    fn new(params: Mount, p: &Params) -> Self {
        Self {
            params,
            use_tf: p.tf,
            base_frame: p.base_frame.trim_start_matches('/').to_string(),
            camera_frame: p.camera_frame.clone(),
            tree: TfTree::default(),
            cached: None,
        }
    }

    fn params_info(&self) -> MountInfo {
        MountInfo { mount: self.params, base_frame: None }
    }

    fn add(&mut self, m: &TFMessage, stats: &Stats) {
        for t in &m.transforms {
            if let Err(e) = self.tree.insert(t) {
                let n = stats.warn("bad_transform");
                if worth_logging(n) {
                    log(format!("warning: /tf_static {} -> {}: {e}; left out, the mount parameters are used (bad_transform #{n})", t.header.frame_id, t.child_frame_id));
                }
            }
        }
        self.cached = None;
    }

    fn for_frame(&mut self, frame_id: &str, stats: &Stats) -> MountInfo {
        if !self.use_tf || self.tree.is_empty() {
            return self.params_info();
        }
        let cam = self.camera_frame.clone().unwrap_or_else(|| frame_id.to_string());
        if let Some((c, info)) = &self.cached {
            if *c == cam {
                return info.clone();
            }
        }
        let info = match self.tree.lookup(&self.base_frame, &cam) {
            None => self.params_info(),
            Some(t) => match Mount::from_transform(t) {
                Ok(m) => {
                    log(format!(
                        "camera mount from /tf_static ({} -> {cam}): {:.3} m above the floor, pitched down {:.1} degrees, roll {:.1} degrees, {:.2} m ahead of and {:.2} m left of the base origin",
                        self.base_frame,
                        m.height_m(),
                        tenth(m.pitch_down_deg()),
                        tenth(m.roll_deg()),
                        m.camera_in_base.translation_m[0],
                        m.camera_in_base.translation_m[1]
                    ));
                    stats.set_mount(format!("tf {} -> {cam}: {:.3} m, pitch {:.1} deg, roll {:.1} deg", self.base_frame, m.height_m(), tenth(m.pitch_down_deg()), tenth(m.roll_deg())));
                    MountInfo { mount: m, base_frame: Some(self.base_frame.clone()) }
                }
                Err(e) => {
                    let n = stats.warn("bad_transform");
                    if worth_logging(n) {
                        log(format!("warning: /tf_static gives {} -> {cam}, but {e}; the mount parameters are used (bad_transform #{n})", self.base_frame));
                    }
                    self.params_info()
                }
            },
        };
        self.cached = Some((cam, info.clone()));
        info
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
const TF: Token = Token(5);
const ODOM: Token = Token(6);
const JOINTS: Token = Token(7);
const SCAN: Token = Token(8);

/// Runs the node until `stop` is set: loads one engine per worker, creates the topics, then
/// receives, labels and publishes; on stop, finishes the frames in flight, publishes them and
/// leaves the graph (drops the node). `ready` is told once the topics exist.
pub fn run(config: &NodeConfig, stop: &AtomicBool, stats: &Arc<Stats>, ready: Option<mpsc::Sender<Ready>>) -> Result<()> {
    let p = &config.params;
    check_params(p)?;
    let topics = config.topics();
    let workers = p.workers.max(1);
    let learner = if p.learn { Some(start_learner(p, stats)?) } else { None };
    let live_cell = learner.as_ref().map(|l| l.live().clone());

    // Workers first: a configuration that cannot load fails before the node joins the graph.
    let slot: Arc<LatestSlot<Frame>> = Arc::new(LatestSlot::new());
    let mut poll = Poll::new().context("mio poll")?;
    let waker = Arc::new(Waker::new(poll.registry(), WAKE).context("mio waker")?);
    let (out_tx, out_rx) = mpsc::channel::<Output>();
    let (load_tx, load_rx) = mpsc::channel::<Result<String>>();
    let mut handles = Vec::new();
    for i in 0..workers {
        let (slot, out_tx, load_tx, waker, stats, cfg) = (slot.clone(), out_tx.clone(), load_tx.clone(), waker.clone(), stats.clone(), config.clone());
        let keep_rgb = p.overlay;
        let params = p.clone();
        let live_cell = live_cell.clone();
        handles.push(std::thread::Builder::new().name(format!("freespace-ros2-worker-{i}")).spawn(move || {
            let quiet = |_: String| {};
            let mut engine = match Engine::load(&cfg.params, if i == 0 { &log } else { &quiet }) {
                Ok(e) => {
                    let _ = load_tx.send(Ok(e.describe(&params)));
                    e
                }
                Err(e) => {
                    let _ = load_tx.send(Err(e));
                    return;
                }
            };
            let mut ground = GroundState::default();
            let mut generation = 0;
            while let Some(f) = slot.take() {
                // `learn`: a new live segmenter is opened between two frames.
                if let Some(cell) = live_cell.as_ref().filter(|c| c.generation() != generation) {
                    let (g, folder) = cell.current();
                    generation = g;
                    if let Some(folder) = folder {
                        match freespace_labeller::models::SegmenterModel::open(&folder, &crate::process::segmenter_session(&params)) {
                            Ok(s) => {
                                engine = Engine::Model(Box::new(s));
                                log(format!("worker {i}: the live segmenter is now {} (learn generation {g})", folder.display()));
                            }
                            Err(e) => {
                                let n = stats.warn("learn_swap_failed");
                                log(format!("warning: worker {i} could not open the learned segmenter {} ({n} so far): {e:#}; the previous one stays live", folder.display()));
                            }
                        }
                    }
                }
                stats.stage("wait", f.decoded.elapsed().as_secs_f64() * 1e3);
                let t0 = Instant::now();
                let res = catch_unwind(AssertUnwindSafe(|| engine.run(&f.rgb, f.depth.as_ref(), f.camera.as_ref())));
                match res {
                    Ok(Ok(l)) => {
                        Stats::inc(&stats.processed);
                        stats.stage("label", t0.elapsed().as_secs_f64() * 1e3);
                        if let Some(t) = l.labelled.as_ref().map(|l| l.timings) {
                            for (stage, ms) in [("resize", t.resize_ms), ("depth", t.depth_ms), ("semantic", t.semantic_ms), ("features", t.features_ms), ("pipeline", t.pipeline_ms), ("upsample", t.upsample_ms)] {
                                if ms > 0.0 {
                                    stats.stage(stage, ms);
                                }
                            }
                        }
                        let rgb = keep_rgb.then_some(&f.rgb);
                        let outs = match catch_unwind(AssertUnwindSafe(|| frame_outputs(&params, &f.header, &l, rgb, f.depth.as_ref(), f.camera.as_ref(), &f.mount, &mut ground))) {
                            Ok(o) => o,
                            Err(_) => {
                                let n = stats.warn("label_failed");
                                log(format!("warning: building the outputs of frame {}.{:09} panicked ({n} so far); skipped", f.header.stamp.sec, f.header.stamp.nanosec));
                                continue;
                            }
                        };
                        for (stage, ms) in &outs.stages {
                            stats.stage(stage, *ms);
                        }
                        if let Some((source, decision)) = &outs.plane {
                            stats.plane(source_name(*source));
                            stats.decision(decision_name(decision));
                        }
                        for note in &outs.notes {
                            let n = stats.warn(note.kind);
                            if worth_logging(n) {
                                log(format!("warning: frame {}.{:09}: {} ({} #{n})", f.header.stamp.sec, f.header.stamp.nanosec, note.message, note.kind));
                            }
                        }
                        if let Some((_, freespace_core::mount::PlaneDecision::Rejected { angle_deg, height_ratio })) = &outs.plane {
                            let n = stats.decisions_of("rejected");
                            if worth_logging(n) {
                                log(format!(
                                    "frame {}.{:09}: the fitted floor is {angle_deg:.1} degrees{} from the camera mount's (tolerance {} degrees): the mount's floor is used (rejected #{n})",
                                    f.header.stamp.sec,
                                    f.header.stamp.nanosec,
                                    height_ratio.map(|r| format!(", its camera height {:.0} % of the mount's,", r * 100.0)).unwrap_or_default(),
                                    params.plane_tolerance_deg
                                ));
                            }
                        }
                        if out_tx.send(Output { outs, received: f.received, done: Instant::now() }).is_err() {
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
    let mut engine_name = String::new();
    for _ in 0..workers {
        match load_rx.recv() {
            Ok(Ok(d)) => engine_name = d,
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
    log(format!("{workers} worker(s) loaded their models in {:.1} s: {engine_name}", t0.elapsed().as_secs_f64()));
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
    let mut tf_sub: Option<Subscription<TFMessage>> = if p.tf {
        let t = topic(&mut node, &topics.tf_static, msg::types::TF_MESSAGE, &tf_static_qos())?;
        Some(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {}: {e:?}", topics.tf_static))?)
    } else {
        None
    };
    // `learn`: the wheels and the laser for the paper's rules.
    let mut odom_sub: Option<Subscription<msg::Odometry>> = None;
    let mut joint_sub: Option<Subscription<msg::JointState>> = None;
    let mut scan_sub: Option<Subscription<msg::LaserScan>> = None;
    if p.learn {
        match &p.joint_states_topic {
            Some(j) => {
                let name = resolver.topic(j);
                let t = topic(&mut node, &name, msg::types::JOINT_STATE, &in_qos)?;
                joint_sub = Some(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {name}: {e:?}"))?);
            }
            None => {
                let name = resolver.topic(&p.odom_topic);
                let t = topic(&mut node, &name, msg::types::ODOMETRY, &in_qos)?;
                odom_sub = Some(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {name}: {e:?}"))?);
            }
        }
        let name = resolver.topic(&p.scan_topic);
        let t = topic(&mut node, &name, msg::types::LASER_SCAN, &in_qos)?;
        scan_sub = Some(node.create_subscription(&t, None).map_err(|e| anyhow!("subscribing {name}: {e:?}"))?);
    }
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
    let grid_pub = |node: &mut Node, name: &str| -> Result<Publisher<OccupancyGrid>> {
        let t = topic(node, name, msg::types::OCCUPANCY_GRID, &out_qos)?;
        node.create_publisher(&t, None).map_err(|e| anyhow!("publishing {name}: {e:?}"))
    };
    let pubs = Pubs {
        mask: mk(&mut node, &topics.mask)?,
        confidence: mk(&mut node, &topics.confidence)?,
        points: if p.points {
            let t = topic(&mut node, &topics.points, msg::types::POINT_CLOUD2, &out_qos)?;
            Some(node.create_publisher(&t, None).map_err(|e| anyhow!("publishing {}: {e:?}", topics.points))?)
        } else {
            None
        },
        probability: mk(&mut node, &topics.probability)?,
        overlay: if p.overlay { Some(mk(&mut node, &topics.overlay)?) } else { None },
        grid: if p.grid { Some(grid_pub(&mut node, &topics.grid)?) } else { None },
        grid_base: if p.grid && p.tf { Some(grid_pub(&mut node, &topics.grid_base)?) } else { None },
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
    if let Some(s) = tf_sub.as_mut() {
        poll.registry().register(s, TF, Interest::READABLE).context("registering the /tf_static reader")?;
    }
    if let Some(s) = odom_sub.as_mut() {
        poll.registry().register(s, ODOM, Interest::READABLE).context("registering the odometry reader")?;
    }
    if let Some(s) = joint_sub.as_mut() {
        poll.registry().register(s, JOINTS, Interest::READABLE).context("registering the joint state reader")?;
    }
    if let Some(s) = scan_sub.as_mut() {
        poll.registry().register(s, SCAN, Interest::READABLE).context("registering the laser reader")?;
    }
    let fq_name = format!("{}{}{NODE_NAME}", resolver.namespace, if resolver.namespace == "/" { "" } else { "/" });
    log(format!(
        "domain {}, node {fq_name}: {} ({}{}{}{}) -> {}, {}{}, {}, {}{}{}{}{}",
        config.domain_id,
        topics.image,
        if topics.compressed { "CompressedImage" } else { "Image" },
        topics.depth.as_deref().map(|d| format!(", depth {d}")).unwrap_or_default(),
        topics.camera_info.as_deref().map(|d| format!(", camera info {d}")).unwrap_or_default(),
        if p.tf { format!(", mount from {} ({} -> camera frame)", topics.tf_static, p.base_frame) } else { String::new() },
        topics.mask,
        topics.confidence,
        if p.points { format!(", {}", topics.points) } else { String::new() },
        topics.probability,
        topics.label_info,
        if p.overlay { format!(", {}", topics.overlay) } else { String::new() },
        if p.grid { format!(", {}", topics.grid) } else { String::new() },
        if p.grid && p.tf { format!(", {} (with a mount from TF)", topics.grid_base) } else { String::new() },
        if diagnostics.is_some() { format!(", {}", topics.diagnostics) } else { String::new() },
    ));
    let param_mount = parameter_mount(p)?;
    log(format!(
        "camera mount {}: {:.2} m above the floor, pitched down {:.1} degrees, roll {:.1} degrees{}; decimation {} ({}), max_range {} m",
        match param_mount.source {
            MountSource::Assumed => "assumed (no camera_height/camera_pitch/camera_roll given: fitted floors are smoothed over frames)",
            _ => "from the parameters",
        },
        param_mount.height_m(),
        tenth(param_mount.pitch_down_deg()),
        tenth(param_mount.roll_deg()),
        if p.tf { "; /tf_static replaces it once it has the camera frame" } else { "" },
        p.decimation,
        if p.decimation == 1 { "the input's resolution".to_string() } else { format!("1 pixel in {0}x{0}", p.decimation) },
        p.max_range
    ));
    stats.set_mount(format!(
        "{}: {:.3} m, pitch {:.1} deg, roll {:.1} deg",
        if param_mount.source == MountSource::Assumed { "assumed" } else { "parameters" },
        param_mount.height_m(),
        tenth(param_mount.pitch_down_deg()),
        tenth(param_mount.roll_deg())
    ));
    if topics.camera_info.is_none() {
        log(format!("no camera_info_topic: intrinsics from the default horizontal field of view ({} degrees)", Intrinsics::DEFAULT_HFOV_DEG));
    }
    if let Some(r) = ready {
        let _ = r.send(Ready { metrics_addr: metrics.as_ref().map(|m| m.addr) });
    }

    let mut pairing = Pairing { tolerance_ns: (p.sync_tolerance_ms * 1e6) as i64, depths: VecDeque::new(), pending: None };
    let mut events = Events::with_capacity(16);
    let health = diag::Health { min_rate_hz: p.min_rate_hz, max_latency_ms: p.max_latency_ms, engine: engine_name.clone() };
    let period = (p.stats_period_s > 0.0).then(|| Duration::from_secs_f64(p.stats_period_s));
    let mut last_stats = Instant::now();
    let diag_period = (p.diagnostics_period_s > 0.0).then(|| Duration::from_secs_f64(p.diagnostics_period_s));
    let mut last_diag = (Instant::now(), Snapshot::default());
    let mut camera_info: Option<CameraInfo> = None;
    let mut mounts = MountState::new(param_mount, p);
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
                                Ok(rgb) => frames.push(Frame { header: m.header, rgb, depth: None, camera: None, mount: mounts.params_info(), received, decoded: Instant::now() }),
                                Err(e) => warn(&e, "image", &m.header.stamp),
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            let n = stats.warn("bad_message");
                            if worth_logging(n) {
                                log(format!("warning: an image message could not be read (bad_message #{n}): {e:?}"));
                            }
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
                                Ok(rgb) => frames.push(Frame { header: m.header, rgb, depth: None, camera: None, mount: mounts.params_info(), received, decoded: Instant::now() }),
                                Err(e) => warn(&e, "compressed image", &m.header.stamp),
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            let n = stats.warn("bad_message");
                            if worth_logging(n) {
                                log(format!("warning: a compressed image message could not be read (bad_message #{n}): {e:?}"));
                            }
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
                            let n = stats.warn("bad_message");
                            if worth_logging(n) {
                                log(format!("warning: a camera info message could not be read (bad_message #{n}): {e:?}"));
                            }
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
            if let Some(s) = &tf_sub {
                loop {
                    match s.take() {
                        Ok(Some((m, _))) => mounts.add(&m, stats),
                        Ok(None) => break,
                        Err(e) => {
                            let n = stats.warn("bad_message");
                            if worth_logging(n) {
                                log(format!("warning: a /tf_static message could not be read (bad_message #{n}): {e:?}"));
                            }
                            break;
                        }
                    }
                }
            }
            for f in frames.iter_mut() {
                f.mount = mounts.for_frame(&f.header.frame_id, stats);
            }
            if let Some(l) = &learner {
                feed_learner(l, odom_sub.as_ref(), joint_sub.as_ref(), scan_sub.as_ref(), stats);
                for f in &frames {
                    l.frame(f.header.stamp.nanos(), &f.rgb);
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
                            let n = stats.warn("bad_message");
                            if worth_logging(n) {
                                log(format!("warning: a depth message could not be read (bad_message #{n}): {e:?}"));
                            }
                            break;
                        }
                    }
                }
            }
            for mut f in paired {
                if let Some(d) = &f.depth {
                    if (d.width(), d.height()) != (f.rgb.width(), f.rgb.height()) {
                        // Counted and logged (throttled); the frame is still labelled, without
                        // the depth that does not fit it.
                        let e = InputError::DepthSize { dw: d.width(), dh: d.height(), iw: f.rgb.width(), ih: f.rgb.height() };
                        let n = stats.warn(e.kind());
                        if worth_logging(n) {
                            log(format!("warning: image {}.{:09}: {e}; labelled without depth ({} #{n})", f.header.stamp.sec, f.header.stamp.nanosec, e.kind()));
                        }
                        f.depth = None;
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
                let st = diag::status(&fq_name, &now, &last_diag.1, last_diag.0.elapsed().as_secs_f64(), &health);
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
    drop(tf_sub);
    if let Some(l) = learner {
        log("stopping the learner (a round in progress is cancelled)".into());
        l.stop();
    }
    drop(metrics);
    drop(node);
    drop(context);
    Ok(())
}
