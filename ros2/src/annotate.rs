//! `freespace annotate`: runs the node's per-frame processing ([`crate::process`]) over recorded
//! logs (ROS 1 bags, ROS 2 MCAP / rosbag2 folders, read by `freespace-logs`) and writes one ROS 2
//! MCAP with the original topics plus the node's outputs (`/freespace/mask`, `/probability`,
//! `/label_info`, `/grid`, optional `/overlay`), each output stamped with its input image's
//! header and logged at the image's log time, so Foxglove shows the masks over the drive.
//!
//! Every frame is labelled (no latest-frame dropping: this is offline), by `jobs` workers with
//! their own models; outputs are written in input order right after their image. Memory is
//! bounded: at most `2 × jobs` frames are waiting for a worker, and the copied messages between
//! the oldest frame in flight and the reader's position are held until its result is written.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use freespace_core::image::{DepthMap, Intrinsics, RgbImage};
use freespace_logs::mcap_out::{ChannelId, McapOut, TopicCopier};
use freespace_logs::msgs::{self, Encoding, MsgKind};
use freespace_logs::source::{self, ConnectionSchema, Format, TopicInfo, Visitor};
use freespace_logs::LogError;
use serde_bytes::ByteBuf;

use crate::convert::{self, InputError};
use crate::msg::{self, CompressedImage, Header, Image, Time};
use crate::node::{check_params, NodeConfig, THRESHOLD};
use crate::params::Params;
use crate::process::{frame_outputs, parameter_mount, Engine, GroundState, MountInfo};

/// What to annotate and how.
#[derive(Debug, Clone)]
pub struct AnnotateConfig {
    /// Logs: `.bag`, `.mcap`, rosbag2 folders.
    pub logs: Vec<PathBuf>,
    /// Output MCAP file.
    pub out: PathBuf,
    /// Camera topic; `None`: the log's only `Image`/`CompressedImage` topic (an error when
    /// there are several).
    pub image_topic: Option<String>,
    /// The node's parameters: method, models, pipeline, `depth_topic`, `camera_info_topic`,
    /// `sync_tolerance_ms`, `overlay`, `grid` and its geometry (`grid_*`, `camera_height`,
    /// `camera_pitch`), `max_pixels`, `namespace` (output names), `workers` (= `--jobs`).
    pub params: Params,
}

/// Why annotation could not run.
#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    /// Reading a log or writing the output failed.
    #[error(transparent)]
    Log(#[from] LogError),
    /// The named image topic is not in a log.
    #[error("{path}: image topic {topic:?} is not in the log; its image topics: {images}; all its topics: {all}. Fix: pass --image-topic with one of its image topics")]
    ImageTopicNotFound {
        /// The log.
        path: PathBuf,
        /// The topic asked for.
        topic: String,
        /// Its `Image` / `CompressedImage` topics.
        images: String,
        /// Every topic with its type.
        all: String,
    },
    /// The named image topic is not an image.
    #[error("{path}: topic {topic:?} is {found}, not sensor_msgs/Image or CompressedImage; image topics: {images}. Fix: pass --image-topic with one of them")]
    NotAnImage {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// Its type.
        found: String,
        /// Its image topics.
        images: String,
    },
    /// No topic given and several images topics in a log.
    #[error("{path}: several image topics ({images}). Fix: pass --image-topic with the camera's")]
    Ambiguous {
        /// The log.
        path: PathBuf,
        /// Its image topics.
        images: String,
    },
    /// A log without any image topic.
    #[error("{path}: no sensor_msgs/Image or CompressedImage topic; topics: {all}")]
    NoImageTopic {
        /// The log.
        path: PathBuf,
        /// Every topic.
        all: String,
    },
    /// The depth topic is not a `sensor_msgs/Image` topic of a log.
    #[error("{path}: depth topic {topic:?} is not a sensor_msgs/Image topic of the log; its image topics: {images}. Fix: pass --depth-topic with one of them, or leave it out")]
    DepthTopic {
        /// The log.
        path: PathBuf,
        /// The topic asked for.
        topic: String,
        /// Its image topics.
        images: String,
    },
    /// The camera-info topic is not a `sensor_msgs/CameraInfo` topic of a log.
    #[error("{path}: camera info topic {topic:?} is not a sensor_msgs/CameraInfo topic of the log; its CameraInfo topics: {found}. Fix: pass --camera-info-topic with one of them, or leave it out (the default field of view is then used)")]
    CameraInfoTopic {
        /// The log.
        path: PathBuf,
        /// The topic asked for.
        topic: String,
        /// Its `CameraInfo` topics.
        found: String,
    },
    /// A parameter is out of range (the node's checks).
    #[error("{0}")]
    Params(String),
    /// The output would overwrite an input.
    #[error("--out {0} is one of the input logs")]
    OutIsInput(PathBuf),
    /// The models could not be loaded (or a worker could not start).
    #[error("{0}")]
    Engine(String),
}

/// Per-log outcome.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FileOutcome {
    /// The log.
    pub path: PathBuf,
    /// Its format.
    pub format: Format,
    /// Bytes.
    pub bytes: u64,
    /// The image topic used.
    pub image_topic: String,
    /// Where reading broke (frames before it are annotated).
    pub error: Option<String>,
}

/// What [`annotate`] did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct AnnotateReport {
    /// Per log.
    pub files: Vec<FileOutcome>,
    /// Image messages read.
    pub frames: u64,
    /// Frames labelled and written.
    pub annotated: u64,
    /// Frames rejected at decoding, per reason (`bad_encoding`, `bad_layout`, ...).
    pub rejected: BTreeMap<String, u64>,
    /// Frames without a depth frame within the tolerance (with a depth topic; not labelled).
    pub unpaired: u64,
    /// Frames whose labelling failed.
    pub failed: u64,
    /// Occupancy grids written (one per annotated frame with `grid` on).
    pub grids: u64,
    /// Annotated frames without a grid (the projection failed; the mask is still written).
    pub grid_failed: u64,
    /// Other counted problems of annotated frames (a decimation that does not divide the image).
    pub frame_notes: u64,
    /// What labelled the frames (the segmenter, or the labeller's models and profile).
    pub engine: String,
    /// `CameraInfo` messages read on the camera-info topic.
    pub camera_info: u64,
    /// Frames labelled with the default field of view although a camera-info topic was given:
    /// no usable `CameraInfo` had been read yet, or it was for another aspect ratio.
    pub default_intrinsics: u64,
    /// The first rejection or failure, for the log.
    pub first_problem: Option<String>,
    /// Messages copied from the inputs.
    pub copied: u64,
    /// Input topics not copied, with why.
    pub skipped_topics: BTreeMap<String, String>,
    /// Messages dropped because they did not convert, per topic.
    pub dropped: BTreeMap<String, u64>,
    /// Messages written in all.
    pub written: u64,
    /// Wall time, s.
    pub seconds: f64,
}

impl AnnotateReport {
    /// The first log that broke.
    pub fn first_error(&self) -> Option<&str> {
        self.files.iter().find_map(|f| f.error.as_deref())
    }
}

/// Progress, after every few MiB of a log.
#[derive(Debug, Clone)]
pub struct AnnotateProgress<'a> {
    /// Index of the log being read.
    pub file_index: usize,
    /// Number of logs.
    pub file_count: usize,
    /// The log.
    pub path: &'a Path,
    /// Bytes of it read.
    pub bytes_done: u64,
    /// Its size.
    pub bytes_total: u64,
    /// Frames written so far (all logs).
    pub annotated: u64,
}

fn describe(topics: &[TopicInfo]) -> String {
    if topics.is_empty() {
        return "none".into();
    }
    topics.iter().map(|t| format!("{} ({})", t.topic, t.msg_type)).collect::<Vec<_>>().join(", ")
}

fn is_image(t: &TopicInfo) -> bool {
    matches!(MsgKind::from_type(&t.msg_type), Some(MsgKind::Image | MsgKind::CompressedImage))
}

/// The image topic of a log (see [`AnnotateConfig::image_topic`]); the depth and camera-info
/// topics are checked.
fn resolve(path: &Path, topics: &[TopicInfo], want: Option<&str>, depth: Option<&str>, camera_info: Option<&str>, broken: Option<&LogError>) -> Result<String, AnnotateError> {
    let images: Vec<TopicInfo> = topics.iter().filter(|t| is_image(t)).cloned().collect();
    // A log without index that broke early may list fewer topics than it holds: say so.
    let describe = |t: &[TopicInfo]| match broken {
        Some(e) => format!("{} (listing stopped early: {e})", describe(t)),
        None => describe(t),
    };
    if let Some(d) = depth {
        if !topics.iter().any(|t| t.topic == d && MsgKind::from_type(&t.msg_type) == Some(MsgKind::Image)) {
            return Err(AnnotateError::DepthTopic { path: path.into(), topic: d.into(), images: describe(&images) });
        }
    }
    if let Some(c) = camera_info {
        let infos: Vec<TopicInfo> = topics.iter().filter(|t| MsgKind::from_type(&t.msg_type) == Some(MsgKind::CameraInfo)).cloned().collect();
        if !infos.iter().any(|t| t.topic == c) {
            return Err(AnnotateError::CameraInfoTopic { path: path.into(), topic: c.into(), found: describe(&infos) });
        }
    }
    match want {
        Some(w) => match topics.iter().find(|t| t.topic == w) {
            Some(t) if is_image(t) => Ok(w.to_string()),
            Some(t) => Err(AnnotateError::NotAnImage { path: path.into(), topic: w.into(), found: t.msg_type.clone(), images: describe(&images) }),
            None => Err(AnnotateError::ImageTopicNotFound { path: path.into(), topic: w.into(), images: describe(&images), all: describe(topics) }),
        },
        None => {
            let cands: Vec<&TopicInfo> = images.iter().filter(|t| Some(t.topic.as_str()) != depth).collect();
            match cands.as_slice() {
                [one] => Ok(one.topic.clone()),
                [] => Err(AnnotateError::NoImageTopic { path: path.into(), all: describe(topics) }),
                many => Err(AnnotateError::Ambiguous {
                    path: path.into(),
                    images: many.iter().map(|t| format!("{} ({})", t.topic, t.msg_type)).collect::<Vec<_>>().join(", "),
                }),
            }
        }
    }
}

/// A frame for a worker.
struct Job {
    seq: u64,
    header: Header,
    rgb: RgbImage,
    depth: Option<DepthMap>,
    /// Intrinsics from the camera-info topic at this frame's size.
    camera: Option<Intrinsics>,
}

/// The encoded outputs of a labelled frame (mask, probability, grid, overlay) and, when the
/// grid could not be made, why.
struct Encoded {
    outs: Vec<(Out, Vec<u8>)>,
    grid_error: Option<String>,
    /// Other counted problems of the frame (a decimation that does not divide the image).
    notes: Vec<String>,
}

/// A worker's answer: the encoded outputs or why labelling failed.
type Done = (u64, Result<Encoded, String>);

/// What became of a frame.
enum Outcome {
    /// Labelled: its encoded outputs.
    Written(Encoded),
    /// Not labelled (no depth match, depth of another size): nothing to write, counted elsewhere.
    Nothing,
    /// Labelling failed.
    Failed(String),
}

#[derive(Clone, Copy, Debug)]
enum Out {
    Mask,
    Confidence,
    Points,
    Probability,
    Grid,
    Overlay,
}

/// An entry of the write queue, in input order.
enum Slot {
    /// A message to write as it is.
    Ready(ChannelId, u64, Vec<u8>),
    /// The outputs of frame `seq`, logged at the image's log time.
    Frame(u64, u64),
}

/// CDR bytes (little-endian encapsulation header first) of a message, as ROS 2 sends it.
pub fn to_cdr<T: serde::Serialize>(m: &T) -> Result<Vec<u8>, String> {
    let body = cdr_encoding::to_vec::<T, byteorder::LittleEndian>(m).map_err(|e| e.to_string())?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&[0, 1, 0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// The `ros2msg` schemas of the output types (the text rosbag2 stores; Foxglove and rosbags
/// parse it).
pub mod schemas {
    const SEP: &str = "================================================================================\n";
    const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
    const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

    /// `sensor_msgs/msg/Image`.
    pub fn image() -> String {
        format!("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n{SEP}{HEADER}{SEP}{TIME}")
    }

    /// `nav_msgs/msg/OccupancyGrid`.
    pub fn occupancy_grid() -> String {
        format!(
            "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n{SEP}{HEADER}{SEP}{TIME}{SEP}\
             MSG: nav_msgs/MapMetaData\nbuiltin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\ngeometry_msgs/Pose origin\n{SEP}\
             MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n{SEP}\
             MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n{SEP}\
             MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
        )
    }

    /// `sensor_msgs/msg/PointCloud2`.
    pub fn point_cloud2() -> String {
        format!(
            "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n{SEP}{HEADER}{SEP}{TIME}{SEP}\
             MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n"
        )
    }

    /// `vision_msgs/msg/LabelInfo`.
    pub fn label_info() -> String {
        format!(
            "std_msgs/Header header\nvision_msgs/VisionClass[] class_map\nfloat32 threshold\n{SEP}{HEADER}{SEP}{TIME}{SEP}MSG: vision_msgs/VisionClass\nuint16 class_id\nstring class_name\n"
        )
    }
}

struct Channels {
    mask: ChannelId,
    confidence: ChannelId,
    points: Option<ChannelId>,
    probability: ChannelId,
    label_info: ChannelId,
    grid: Option<ChannelId>,
    overlay: Option<ChannelId>,
}

/// Annotates the logs of `cfg` into `cfg.out`.
///
/// A corrupt or truncated log does not fail the run: the frames read before the break are
/// annotated and written, and the break is in [`FileOutcome::error`]. Errors are topic and
/// configuration problems, unreadable inputs, model loading and output failures.
pub fn annotate(cfg: &AnnotateConfig, progress: &mut dyn FnMut(&AnnotateProgress<'_>)) -> Result<AnnotateReport, AnnotateError> {
    let started = Instant::now();
    let paths = source::expand_paths(&cfg.logs)?;
    let p = &cfg.params;
    check_params(p).map_err(|e| AnnotateError::Params(format!("{e:#}")))?;
    // Topics first: a wrong flag fails before the models load.
    let mut plans = Vec::new();
    for path in &paths {
        if path.canonicalize().ok().is_some_and(|c| cfg.out.canonicalize().ok() == Some(c)) {
            return Err(AnnotateError::OutIsInput(cfg.out.clone()));
        }
        let listing = source::list_topics(path)?;
        let image = resolve(path, &listing.topics, cfg.image_topic.as_deref(), p.depth_topic.as_deref(), p.camera_info_topic.as_deref(), listing.error.as_ref())?;
        plans.push((path.clone(), image));
    }
    let names = NodeConfig { params: p.clone(), remaps: Vec::new(), domain_id: 0, networks: Vec::new() }.topics();

    // Workers, each with its own engine; loading errors come back before any work.
    let jobs = p.workers.max(1);
    let (job_tx, job_rx) = mpsc::sync_channel::<Job>(2 * jobs);
    let job_rx = std::sync::Arc::new(std::sync::Mutex::new(job_rx));
    let (done_tx, done_rx) = mpsc::channel::<Done>();
    let (load_tx, load_rx) = mpsc::channel::<Result<String, String>>();
    let mount = parameter_mount(p).map_err(|e| AnnotateError::Params(format!("{e:#}")))?;
    let mut handles = Vec::new();
    for i in 0..jobs {
        let (job_rx, done_tx, load_tx, params) = (job_rx.clone(), done_tx.clone(), load_tx.clone(), p.clone());
        let overlay = p.overlay;
        let h = std::thread::Builder::new()
            .name(format!("freespace-annotate-{i}"))
            .spawn(move || {
                let log = |l: String| eprintln!("freespace annotate: {l}");
                let quiet = |_: String| {};
                let mut engine = match Engine::load(&params, if i == 0 { &log } else { &quiet }) {
                    Ok(e) => {
                        let _ = load_tx.send(Ok(e.describe(&params)));
                        e
                    }
                    Err(e) => {
                        let _ = load_tx.send(Err(format!("{e:#}")));
                        return;
                    }
                };
                drop(load_tx);
                let mut ground = GroundState::default();
                loop {
                    let job = match job_rx.lock() {
                        Ok(rx) => rx.recv(),
                        Err(_) => return,
                    };
                    let Ok(job) = job else { return };
                    // Labelling and encoding both inside: a panic costs one frame, not the worker.
                    let res = catch_unwind(AssertUnwindSafe(|| -> Result<Encoded, String> {
                        let l = engine.run(&job.rgb, job.depth.as_ref(), job.camera.as_ref()).map_err(|e| format!("{e:#}"))?;
                        let mount = MountInfo { mount, base_frame: None };
                        // One worker smooths the fitted planes of an unknown mount over the frames
                        // in order, as the node's single worker does; with several, each frame
                        // stands alone so that the output does not depend on scheduling.
                        let mut fresh = GroundState::default();
                        let state = if jobs == 1 { &mut ground } else { &mut fresh };
                        let o = frame_outputs(&params, &job.header, &l, overlay.then_some(&job.rgb), job.depth.as_ref(), job.camera.as_ref(), &mount, state);
                        let mut outs = vec![(Out::Mask, to_cdr(&o.layer.mask)?), (Out::Confidence, to_cdr(&o.layer.confidence)?)];
                        if let Some(c) = &o.layer.points {
                            outs.push((Out::Points, to_cdr(c)?));
                        }
                        outs.push((Out::Probability, to_cdr(&o.probability)?));
                        if let Some(g) = &o.grid {
                            outs.push((Out::Grid, to_cdr(g)?));
                        }
                        let grid_error = o.notes.iter().find(|n| n.kind == "grid_failed").map(|n| n.message.clone());
                        let notes = o.notes.iter().filter(|n| n.kind != "grid_failed").map(|n| n.message.clone()).collect();
                        if let Some(ov) = &o.overlay {
                            outs.push((Out::Overlay, to_cdr(ov)?));
                        }
                        Ok(Encoded { outs, grid_error, notes })
                    }));
                    let out = res.unwrap_or_else(|_| Err("the pipeline panicked".into()));
                    if done_tx.send((job.seq, out)).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| AnnotateError::Engine(format!("cannot start a worker thread: {e}")))?;
        handles.push(h);
    }
    drop(done_tx);
    drop(load_tx);
    let mut engine_name = String::new();
    for _ in 0..jobs {
        match load_rx.recv() {
            Ok(Ok(d)) => engine_name = d,
            Ok(Err(e)) => {
                drop(job_tx);
                for h in handles {
                    let _ = h.join();
                }
                return Err(AnnotateError::Engine(e));
            }
            Err(_) => return Err(AnnotateError::Engine("a worker stopped while loading its models".into())),
        }
    }

    let mut out = McapOut::create(&cfg.out)?;
    let empty = BTreeMap::new();
    let image_schema = schemas::image();
    let mut channels = Channels {
        mask: out.channel(&names.mask, "sensor_msgs/msg/Image", "ros2msg", image_schema.as_bytes(), "cdr", &empty)?,
        confidence: out.channel(&names.confidence, "sensor_msgs/msg/Image", "ros2msg", image_schema.as_bytes(), "cdr", &empty)?,
        points: None,
        probability: out.channel(&names.probability, "sensor_msgs/msg/Image", "ros2msg", image_schema.as_bytes(), "cdr", &empty)?,
        label_info: out.channel(&names.label_info, "vision_msgs/msg/LabelInfo", "ros2msg", schemas::label_info().as_bytes(), "cdr", &empty)?,
        grid: None,
        overlay: None,
    };
    if p.grid {
        channels.grid = Some(out.channel(&names.grid, "nav_msgs/msg/OccupancyGrid", "ros2msg", schemas::occupancy_grid().as_bytes(), "cdr", &empty)?);
    }
    if p.points {
        channels.points = Some(out.channel(&names.points, "sensor_msgs/msg/PointCloud2", "ros2msg", schemas::point_cloud2().as_bytes(), "cdr", &empty)?);
    }
    if p.overlay {
        channels.overlay = Some(out.channel(&names.overlay, "sensor_msgs/msg/Image", "ros2msg", image_schema.as_bytes(), "cdr", &empty)?);
    }
    let mut st = Annotator {
        out,
        channels,
        copier: TopicCopier::default(),
        conns: HashMap::new(),
        queue: VecDeque::new(),
        results: HashMap::new(),
        job_tx: Some(job_tx),
        done_rx,
        next_seq: 0,
        in_flight: 0,
        label_info_written: false,
        report: AnnotateReport { engine: engine_name, ..AnnotateReport::default() },
        params: p.clone(),
        image_topic: String::new(),
        depth_topic: p.depth_topic.clone(),
        camera_info_topic: p.camera_info_topic.clone(),
        camera_info: None,
        depths: VecDeque::new(),
        waiting: VecDeque::new(),
        failure: None,
        file_index: 0,
        file_count: plans.len(),
        path: PathBuf::new(),
        bytes: 0,
        progress,
    };
    for (fi, (path, image)) in plans.iter().enumerate() {
        let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        st.start_file(fi, path, image, bytes);
        let res = source::stream(path, &mut st);
        if let Some(e) = st.failure.take() {
            return Err(e);
        }
        st.end_file()?;
        let (format, error) = match res {
            Ok(f) => (f, None),
            Err(e @ LogError::Output { .. }) => return Err(e.into()),
            Err(e) => (source::detect_format(path).unwrap_or(Format::Mcap), Some(e.to_string())),
        };
        st.report.files.push(FileOutcome { path: path.clone(), format, bytes, image_topic: image.clone(), error });
    }
    st.job_tx = None;
    for h in handles {
        let _ = h.join();
    }
    st.report.written = st.out.messages;
    st.report.skipped_topics = st.copier.skipped.clone();
    st.report.dropped = st.copier.dropped.clone();
    let Annotator { out, mut report, .. } = st;
    out.finish()?;
    report.seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Most image frames waiting for a depth frame (older ones are decided without waiting more).
const MAX_WAITING: usize = 64;
/// Depth frames kept for pairing.
const DEPTH_HISTORY: usize = 16;

struct Annotator<'a> {
    out: McapOut,
    channels: Channels,
    copier: TopicCopier,
    /// Per connection of the current file: topic, type kind, encoding.
    conns: HashMap<u32, (String, Option<MsgKind>, Encoding)>,
    queue: VecDeque<Slot>,
    results: HashMap<u64, Outcome>,
    job_tx: Option<mpsc::SyncSender<Job>>,
    done_rx: mpsc::Receiver<Done>,
    next_seq: u64,
    in_flight: u64,
    label_info_written: bool,
    report: AnnotateReport,
    params: Params,
    image_topic: String,
    depth_topic: Option<String>,
    camera_info_topic: Option<String>,
    /// The newest usable `CameraInfo` of the current log.
    camera_info: Option<msg::CameraInfo>,
    /// Recent depth frames: stamp (ns), depth.
    depths: VecDeque<(i64, DepthMap)>,
    /// Frames waiting for depth: seq, stamp, header, rgb, intrinsics.
    waiting: VecDeque<(u64, i64, Header, RgbImage, Option<Intrinsics>)>,
    /// An output error met inside the visitor.
    failure: Option<AnnotateError>,
    file_index: usize,
    file_count: usize,
    path: PathBuf,
    bytes: u64,
    progress: &'a mut dyn FnMut(&AnnotateProgress<'_>),
}

impl Annotator<'_> {
    fn start_file(&mut self, fi: usize, path: &Path, image: &str, bytes: u64) {
        self.file_index = fi;
        self.path = path.to_path_buf();
        self.bytes = bytes;
        self.image_topic = image.to_string();
        self.conns.clear();
        self.copier.next_file();
        self.depths.clear();
        self.camera_info = None;
    }

    fn problem(&mut self, what: String) {
        if self.report.first_problem.is_none() {
            self.report.first_problem = Some(what);
        }
    }

    fn reject(&mut self, e: &InputError, stamp: &Time) {
        *self.report.rejected.entry(e.kind().to_string()).or_default() += 1;
        self.problem(format!("{}: frame {}.{:09} rejected: {e}", self.path.display(), stamp.sec, stamp.nanosec));
    }

    /// Frames still waiting for depth are decided (paired or counted), then every result is
    /// awaited and written.
    fn end_file(&mut self) -> Result<(), AnnotateError> {
        while !self.waiting.is_empty() {
            self.decide_oldest_waiting()?;
        }
        while self.in_flight > 0 {
            match self.done_rx.recv() {
                Ok((seq, r)) => {
                    self.in_flight -= 1;
                    self.results.insert(seq, r.map_or_else(Outcome::Failed, Outcome::Written));
                }
                Err(_) => return Err(AnnotateError::Engine("the labelling workers stopped".into())),
            }
        }
        self.drain()?;
        Ok(())
    }

    fn collect(&mut self) {
        while let Ok((seq, r)) = self.done_rx.try_recv() {
            self.in_flight -= 1;
            self.results.insert(seq, r.map_or_else(Outcome::Failed, Outcome::Written));
        }
    }

    /// Writes the queue's front while it is ready.
    fn drain(&mut self) -> Result<(), AnnotateError> {
        self.collect();
        while let Some(front) = self.queue.front() {
            match front {
                Slot::Ready(..) => {
                    if let Some(Slot::Ready(c, t, data)) = self.queue.pop_front() {
                        self.out.write(c, t, t, &data)?;
                    }
                }
                Slot::Frame(seq, t) => {
                    let (seq, t) = (*seq, *t);
                    let Some(r) = self.results.remove(&seq) else { break };
                    self.queue.pop_front();
                    match r {
                        Outcome::Nothing => {}
                        Outcome::Written(enc) => {
                            for (kind, data) in enc.outs {
                                let c = match kind {
                                    Out::Mask => self.channels.mask,
                                    Out::Confidence => self.channels.confidence,
                                    Out::Points => match self.channels.points {
                                        Some(c) => c,
                                        None => continue,
                                    },
                                    Out::Probability => self.channels.probability,
                                    Out::Grid => match self.channels.grid {
                                        Some(c) => c,
                                        None => continue,
                                    },
                                    Out::Overlay => match self.channels.overlay {
                                        Some(c) => c,
                                        None => continue,
                                    },
                                };
                                self.out.write(c, t, t, &data)?;
                                self.report.grids += matches!(kind, Out::Grid) as u64;
                            }
                            self.report.annotated += 1;
                            for n in enc.notes {
                                self.report.frame_notes += 1;
                                self.problem(format!("a frame of {}: {n}", self.path.display()));
                            }
                            if let Some(e) = enc.grid_error {
                                self.report.grid_failed += 1;
                                self.problem(format!("no grid for a frame of {}: {e}", self.path.display()));
                            }
                        }
                        Outcome::Failed(e) => {
                            self.report.failed += 1;
                            self.problem(format!("labelling a frame of {} failed: {e}", self.path.display()));
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Hands a frame to the workers (blocks while `2 × jobs` are waiting).
    fn submit(&mut self, seq: u64, header: Header, rgb: RgbImage, depth: Option<DepthMap>, camera: Option<Intrinsics>) -> Result<(), AnnotateError> {
        let Some(tx) = &self.job_tx else {
            return Err(AnnotateError::Engine("the labelling workers stopped".into()));
        };
        let default_fov = self.camera_info_topic.is_some() && camera.is_none();
        tx.send(Job { seq, header, rgb, depth, camera }).map_err(|_| AnnotateError::Engine("the labelling workers stopped".into()))?;
        self.in_flight += 1;
        self.report.default_intrinsics += default_fov as u64;
        Ok(())
    }

    /// Marks frame `seq` as producing no output.
    fn skip(&mut self, seq: u64) {
        self.results.insert(seq, Outcome::Nothing);
    }

    fn nearest_depth(&self, stamp: i64) -> Option<&DepthMap> {
        let tol = (self.params.sync_tolerance_ms * 1e6) as i64;
        self.depths.iter().map(|(t, d)| ((t - stamp).abs(), d)).filter(|(dt, _)| *dt <= tol).min_by_key(|(dt, _)| *dt).map(|(_, d)| d)
    }

    fn decide_oldest_waiting(&mut self) -> Result<(), AnnotateError> {
        let Some((seq, stamp, header, rgb, camera)) = self.waiting.pop_front() else { return Ok(()) };
        match self.nearest_depth(stamp).cloned() {
            Some(d) if (d.width(), d.height()) == (rgb.width(), rgb.height()) => self.submit(seq, header, rgb, Some(d), camera),
            Some(d) => {
                // As the node: counted, and the frame labelled without the depth that does not fit.
                let e = InputError::DepthSize { dw: d.width(), dh: d.height(), iw: rgb.width(), ih: rgb.height() };
                *self.report.rejected.entry(e.kind().to_string()).or_default() += 1;
                self.problem(format!("{}: frame {}.{:09}: {e}; labelled without depth", self.path.display(), header.stamp.sec, header.stamp.nanosec));
                self.submit(seq, header, rgb, None, camera)
            }
            None => {
                self.report.unpaired += 1;
                self.skip(seq);
                Ok(())
            }
        }
    }

    /// Decides waiting frames whose depth can no longer get closer.
    fn pair_ready(&mut self) -> Result<(), AnnotateError> {
        let tol = (self.params.sync_tolerance_ms * 1e6) as i64;
        let newest = self.depths.back().map(|(t, _)| *t);
        while let Some((_, stamp, ..)) = self.waiting.front() {
            let ready = newest.is_some_and(|n| n >= stamp + tol) || self.waiting.len() > MAX_WAITING;
            if !ready {
                break;
            }
            self.decide_oldest_waiting()?;
        }
        Ok(())
    }

    fn frame(&mut self, kind: MsgKind, enc: Encoding, log_time: u64, data: &[u8]) -> Result<(), AnnotateError> {
        self.report.frames += 1;
        let header = match msgs::header_fields(data, enc) {
            Ok(h) => Header { stamp: Time { sec: h.sec as i32, nanosec: h.nanosec }, frame_id: h.frame_id },
            Err(e) => {
                *self.report.rejected.entry("bad_message".into()).or_default() += 1;
                self.problem(format!("{}: image message at log time {log_time} ns does not decode: {e}", self.path.display()));
                return Ok(());
            }
        };
        let rgb = match kind {
            MsgKind::Image => match msgs::image(data, enc) {
                Ok(r) => {
                    let m = Image {
                        header: header.clone(),
                        height: r.height,
                        width: r.width,
                        encoding: r.encoding,
                        is_bigendian: r.is_bigendian,
                        step: r.step,
                        data: ByteBuf::from(r.data.to_vec()),
                    };
                    convert::image_to_rgb(&m, self.params.max_pixels)
                }
                Err(e) => Err(InputError::Layout(e)),
            },
            _ => match msgs::compressed_image(data, enc) {
                Ok(c) => {
                    let m = CompressedImage { header: header.clone(), format: c.format, data: ByteBuf::from(c.data.to_vec()) };
                    convert::compressed_to_rgb(&m, self.params.max_pixels)
                }
                Err(e) => Err(InputError::Layout(e)),
            },
        };
        let rgb = match rgb {
            Ok(r) => r,
            Err(e) => {
                self.reject(&e, &header.stamp);
                return Ok(());
            }
        };
        if !self.label_info_written {
            self.label_info_written = true;
            let info = msg::LabelInfo { header: Header { stamp: header.stamp, frame_id: String::new() }, ..msg::label_info(THRESHOLD) };
            let bytes = to_cdr(&info).map_err(|e| AnnotateError::Engine(format!("encoding LabelInfo: {e}")))?;
            self.queue.push_back(Slot::Ready(self.channels.label_info, log_time, bytes));
        }
        let seq = self.next_seq;
        self.next_seq += 1;
        self.queue.push_back(Slot::Frame(seq, log_time));
        // The newest camera info read before the frame, at the frame's size (as the node).
        let camera = self.camera_info.as_ref().and_then(|i| convert::camera_info_intrinsics(i, rgb.width(), rgb.height()));
        if self.depth_topic.is_some() {
            let stamp = header.stamp.nanos();
            self.waiting.push_back((seq, stamp, header, rgb, camera));
            self.pair_ready()
        } else {
            self.submit(seq, header, rgb, None, camera)
        }
    }

    /// A message on the camera-info topic: kept when its intrinsics are usable, else counted
    /// (and the default field of view is used until a usable one comes).
    fn camera_info(&mut self, enc: Encoding, data: &[u8]) {
        self.report.camera_info += 1;
        let (h, m) = match msgs::header_fields(data, enc).and_then(|h| msgs::camera_info(data, enc).map(|m| (h, m))) {
            Ok(x) => x,
            Err(e) => {
                *self.report.rejected.entry("bad_camera_info".into()).or_default() += 1;
                self.problem(format!("{}: a camera info message does not decode: {e}", self.path.display()));
                return;
            }
        };
        let info = msg::CameraInfo {
            header: Header { stamp: Time { sec: h.sec as i32, nanosec: h.nanosec }, frame_id: h.frame_id },
            height: m.height,
            width: m.width,
            k: m.k,
            ..Default::default()
        };
        let (w, hgt) = (info.width, info.height);
        if !convert::camera_info_is_usable(&info) {
            *self.report.rejected.entry("bad_camera_info".into()).or_default() += 1;
            self.problem(format!(
                "{}: camera info {}.{:09} has no usable intrinsics (k = {:?}, {w}x{hgt}); the default field of view is used",
                self.path.display(),
                info.header.stamp.sec,
                info.header.stamp.nanosec,
                info.k
            ));
            self.camera_info = None;
        } else {
            self.camera_info = Some(info);
        }
    }

    fn depth(&mut self, enc: Encoding, data: &[u8]) {
        let parsed = msgs::header_fields(data, enc).and_then(|h| msgs::image(data, enc).map(|r| (h, r)));
        let (h, r) = match parsed {
            Ok(x) => x,
            Err(e) => {
                *self.report.rejected.entry("bad_depth".into()).or_default() += 1;
                self.problem(format!("{}: a depth message does not decode: {e}", self.path.display()));
                return;
            }
        };
        let header = Header { stamp: Time { sec: h.sec as i32, nanosec: h.nanosec }, frame_id: h.frame_id };
        let m = Image {
            header: header.clone(),
            height: r.height,
            width: r.width,
            encoding: r.encoding,
            is_bigendian: r.is_bigendian,
            step: r.step,
            data: ByteBuf::from(r.data.to_vec()),
        };
        match convert::image_to_depth(&m, self.params.max_pixels) {
            Ok(d) => {
                if self.depths.len() == DEPTH_HISTORY {
                    self.depths.pop_front();
                }
                self.depths.push_back((header.stamp.nanos(), d));
            }
            Err(e) => self.reject(&e, &header.stamp),
        }
    }

    fn on_message(&mut self, id: u32, log_time: u64, data: &[u8]) -> Result<(), AnnotateError> {
        if let Some((c, bytes)) = self.copier.convert(id, data) {
            self.queue.push_back(Slot::Ready(c, log_time, bytes));
            self.report.copied += 1;
        }
        if let Some((topic, kind, enc)) = self.conns.get(&id).cloned() {
            if topic == self.image_topic {
                if let Some(k @ (MsgKind::Image | MsgKind::CompressedImage)) = kind {
                    self.frame(k, enc, log_time, data)?;
                }
            } else if self.depth_topic.as_deref() == Some(topic.as_str()) && kind == Some(MsgKind::Image) {
                self.depth(enc, data);
                self.pair_ready()?;
            } else if self.camera_info_topic.as_deref() == Some(topic.as_str()) && kind == Some(MsgKind::CameraInfo) {
                self.camera_info(enc, data);
            }
        }
        self.drain()
    }
}

impl Visitor for Annotator<'_> {
    fn connection(&mut self, id: u32, info: &TopicInfo) {
        self.conns.insert(id, (info.topic.clone(), MsgKind::from_type(&info.msg_type), info.encoding));
    }

    fn schema(&mut self, id: u32, info: &TopicInfo, schema: &ConnectionSchema) {
        if let Err(e) = self.copier.connection(&mut self.out, id, info, schema) {
            self.failure.get_or_insert(e.into());
        }
    }

    fn message(&mut self, id: u32, log_time: u64, data: &[u8]) -> freespace_logs::error::Result<()> {
        if self.failure.is_some() {
            // Stops the stream; the failure is reported by `annotate`.
            return Err(LogError::Config("annotation stopped".into()));
        }
        match self.on_message(id, log_time, data) {
            Ok(()) => Ok(()),
            Err(AnnotateError::Log(e)) => Err(e),
            Err(e) => {
                self.failure = Some(e);
                // Stops the stream; the failure is reported by `annotate`.
                Err(LogError::Config("annotation stopped".into()))
            }
        }
    }

    fn progress(&mut self, bytes: u64) {
        (self.progress)(&AnnotateProgress {
            file_index: self.file_index,
            file_count: self.file_count,
            path: &self.path,
            bytes_done: bytes.min(self.bytes),
            bytes_total: self.bytes,
            annotated: self.report.annotated,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(topic: &str, ty: &str) -> TopicInfo {
        TopicInfo { topic: topic.into(), msg_type: ty.into(), encoding: Encoding::Cdr, count: Some(1) }
    }

    #[test]
    fn image_topic_resolution() {
        let p = Path::new("drive.mcap");
        let one = [t("/cam/image_raw", "sensor_msgs/msg/Image"), t("/scan", "sensor_msgs/msg/LaserScan")];
        assert_eq!(resolve(p, &one, None, None, None, None).unwrap(), "/cam/image_raw");
        let two = [t("/cam/image_raw", "sensor_msgs/msg/Image"), t("/depth", "sensor_msgs/msg/Image"), t("/scan", "sensor_msgs/msg/LaserScan")];
        let e = resolve(p, &two, None, None, None, None).unwrap_err().to_string();
        assert!(e.contains("/cam/image_raw") && e.contains("/depth") && e.contains("--image-topic"), "{e}");
        // The depth topic is not a candidate.
        assert_eq!(resolve(p, &two, None, Some("/depth"), None, None).unwrap(), "/cam/image_raw");
        let e = resolve(p, &two, Some("/nope"), None, None, None).unwrap_err().to_string();
        assert!(e.starts_with("drive.mcap: image topic \"/nope\"") && e.contains("/scan") && !e.contains('\n'), "{e}");
        let e = resolve(p, &two, Some("/scan"), None, None, None).unwrap_err().to_string();
        assert!(e.contains("LaserScan"), "{e}");
        let e = resolve(p, &two, None, Some("/scan"), None, None).unwrap_err().to_string();
        assert!(e.contains("depth topic"), "{e}");
        assert!(matches!(resolve(p, &one[1..], None, None, None, None), Err(AnnotateError::NoImageTopic { .. })));
        let info = [t("/cam/image_raw", "sensor_msgs/msg/Image"), t("/cam/camera_info", "sensor_msgs/msg/CameraInfo")];
        assert_eq!(resolve(p, &info, None, None, Some("/cam/camera_info"), None).unwrap(), "/cam/image_raw");
        let e = resolve(p, &info, None, None, Some("/cam/image_raw"), None).unwrap_err().to_string();
        assert!(e.contains("camera info topic \"/cam/image_raw\"") && e.contains("/cam/camera_info (sensor_msgs/msg/CameraInfo)") && e.contains("--camera-info-topic"), "{e}");
    }

    #[test]
    fn output_schemas_name_their_dependencies() {
        let s = schemas::label_info();
        for dep in ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: vision_msgs/VisionClass"] {
            assert!(s.contains(dep), "{s}");
        }
        let g = schemas::occupancy_grid();
        for dep in ["MSG: nav_msgs/MapMetaData", "MSG: geometry_msgs/Pose", "MSG: geometry_msgs/Point", "MSG: geometry_msgs/Quaternion"] {
            assert!(g.contains(dep), "{g}");
        }
        // CDR of a Time-stamped header: encapsulation, sec, nanosec, string length with NUL.
        let h = Header { stamp: Time { sec: 3, nanosec: 4 }, frame_id: "ab".into() };
        let b = to_cdr(&h).unwrap();
        assert_eq!(&b[..15], &[0, 1, 0, 0, 3, 0, 0, 0, 4, 0, 0, 0, 3, 0, 0]);
        assert_eq!(&b[15..19], &[0, b'a', b'b', 0]);
    }
}
