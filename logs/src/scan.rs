//! The streaming positive-frame pipeline: topics → rules → sink.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::error::{LogError, Result};
use crate::msgs::{self, Encoding, MsgKind};
use crate::rules::{Decision, LaserSample, PositivesConfig, RuleEngine, WheelSample};
use crate::source::{self, Format, TopicInfo, Visitor};
use crate::topics::{resolve, Role};

/// Label of a camera frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Label {
    /// Traversable by the paper's rules.
    Positive,
    /// Anything else (see [`FrameRecord::decision`]`.failed`).
    Unlabelled,
}

/// One camera frame of a log and what the rules said about it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FrameRecord {
    /// Index of the log in the scanned list.
    pub file_index: usize,
    /// The log file.
    pub log: PathBuf,
    /// Index of the frame among the image topic's messages of that log.
    pub index: u64,
    /// Image header stamp, ns (the log time when the stamp is zero).
    pub stamp_ns: i64,
    /// Time the message was logged, ns.
    pub log_time_ns: u64,
    /// Positive or unlabelled.
    pub label: Label,
    /// Measured values and the failing rule.
    #[serde(flatten)]
    pub decision: Decision,
    /// Output image path relative to the output folder, for written positives.
    pub image: Option<String>,
    /// Why a positive frame's image could not be converted.
    pub image_error: Option<String>,
}

/// Topics used for one log.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct UsedTopics {
    /// Camera topic and type.
    pub image: Option<(String, String)>,
    /// Wheel topic and type.
    pub wheel: Option<(String, String)>,
    /// Laser topic and type.
    pub laser: Option<(String, String)>,
}

/// Per-log outcome.
#[derive(Debug, serde::Serialize)]
pub struct FileReport {
    /// The log.
    pub path: PathBuf,
    /// Its format.
    pub format: Option<Format>,
    /// Its size in bytes.
    pub bytes: u64,
    /// Topics used.
    pub topics: UsedTopics,
    /// Messages read on the three topics.
    pub messages: u64,
    /// Messages that failed to decode (skipped).
    pub decode_errors: u64,
    /// The first such failure.
    pub first_decode_error: Option<String>,
    /// Where reading broke; frames before it are in the report.
    #[serde(serialize_with = "ser_error")]
    pub error: Option<LogError>,
}

fn ser_error<S: serde::Serializer>(
    e: &Option<LogError>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    match e {
        Some(e) => s.serialize_str(&e.to_string()),
        None => s.serialize_none(),
    }
}

/// Totals over all logs.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Camera frames seen.
    pub frames: u64,
    /// Positive frames.
    pub positives: u64,
    /// Unlabelled frames.
    pub unlabelled: u64,
    /// Unlabelled frames per first failing rule.
    pub failed_by_rule: BTreeMap<String, u64>,
    /// Positive images written by the sink.
    pub images_written: u64,
    /// Positive frames whose image could not be converted.
    pub image_errors: u64,
    /// Messages that failed to decode.
    pub decode_errors: u64,
    /// Logs that broke before their end.
    pub broken_logs: u64,
    /// Bytes of log read.
    pub bytes: u64,
    /// Wall time, s.
    pub seconds: f64,
}

/// Everything [`scan`] found.
#[derive(Debug, serde::Serialize)]
pub struct Report {
    /// Configuration used.
    pub config: PositivesConfig,
    /// Per-log outcome.
    pub files: Vec<FileReport>,
    /// Totals.
    pub summary: Summary,
    /// Every camera frame, in log order.
    pub frames: Vec<FrameRecord>,
}

impl Report {
    /// The first log that broke, if any.
    pub fn first_error(&self) -> Option<&LogError> {
        self.files.iter().find_map(|f| f.error.as_ref())
    }
}

/// Progress of a [`scan`], reported after every chunk or few MiB.
#[derive(Clone, Debug)]
pub struct Progress<'a> {
    /// Index of the log being read.
    pub file_index: usize,
    /// Number of logs.
    pub file_count: usize,
    /// The log being read.
    pub path: &'a Path,
    /// Bytes of this log consumed.
    pub bytes_done: u64,
    /// Size of this log.
    pub bytes_total: u64,
    /// Frames decided so far (all logs).
    pub frames: u64,
    /// Positives so far (all logs).
    pub positives: u64,
}

/// Receives the positive frames' images as they are decided.
pub trait FrameSink {
    /// Whether to decode images at all (a dry run says no: frames are still
    /// labelled and listed).
    fn wants_images(&self) -> bool {
        true
    }
    /// Stores one positive frame; returns its path relative to the output
    /// folder, for the manifest.
    fn positive(
        &mut self,
        frame: &FrameRecord,
        image: &image::DynamicImage,
    ) -> Result<Option<String>>;
}

/// A sink that stores nothing (labels only).
#[derive(Debug, Default)]
pub struct NullSink;

impl FrameSink for NullSink {
    fn wants_images(&self) -> bool {
        false
    }
    fn positive(&mut self, _: &FrameRecord, _: &image::DynamicImage) -> Result<Option<String>> {
        Ok(None)
    }
}

/// Scans the logs at `paths` (ROS 1 `.bag`, `.mcap`, or rosbag2 folders),
/// labels every camera frame and hands the positive ones to `sink`.
///
/// Logs are read one after the other, streaming, each as its own recording
/// (time windows do not span files). A log that is corrupt or truncated does
/// not fail the scan: the frames read before the break are decided with the
/// data available and kept, and the error (naming the byte offset) is in
/// [`FileReport::error`]. Errors returned are configuration and topic
/// problems, unreadable files, and sink (output) failures.
pub fn scan(
    paths: &[PathBuf],
    config: &PositivesConfig,
    sink: &mut dyn FrameSink,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<Report> {
    config.validate()?;
    let started = Instant::now();
    let paths = source::expand_paths(paths)?;
    let mut frames = Vec::new();
    let mut files = Vec::new();
    let mut summary = Summary::default();
    for (fi, path) in paths.iter().enumerate() {
        let fr = scan_file(
            fi,
            paths.len(),
            path,
            config,
            sink,
            progress,
            &mut frames,
            &mut summary,
        )?;
        summary.bytes += fr.bytes;
        summary.decode_errors += fr.decode_errors;
        summary.broken_logs += fr.error.is_some() as u64;
        files.push(fr);
    }
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(Report {
        config: config.clone(),
        files,
        summary,
        frames,
    })
}

#[allow(clippy::too_many_arguments)]
fn scan_file(
    fi: usize,
    file_count: usize,
    path: &Path,
    config: &PositivesConfig,
    sink: &mut dyn FrameSink,
    progress: &mut dyn FnMut(&Progress<'_>),
    frames: &mut Vec<FrameRecord>,
    summary: &mut Summary,
) -> Result<FileReport> {
    let bytes = std::fs::metadata(path)
        .map_err(|source| LogError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    let listing = source::list_topics(path)?;
    let resolved = match resolve(path, &listing.topics, config) {
        Ok(r) => r,
        // A log broken before its topics could be read: report, go on.
        Err(e) if listing.error.is_some() && !matches!(e, LogError::Config(_)) => {
            return Ok(FileReport {
                path: path.to_path_buf(),
                format: Some(listing.format),
                bytes,
                topics: UsedTopics::default(),
                messages: 0,
                decode_errors: 0,
                first_decode_error: Some(e.to_string()),
                error: listing.error,
            });
        }
        Err(e) => return Err(e),
    };
    let mut fs = FileScan {
        fi,
        file_count,
        path,
        bytes,
        cfg: config,
        engine: RuleEngine::new(config),
        roles: HashMap::new(),
        wanted: resolved.clone(),
        pending: VecDeque::new(),
        next_index: 0,
        latest_log_time: 0,
        last_decided: None,
        sink,
        frames,
        summary,
        progress,
        messages: 0,
        decode_errors: 0,
        first_decode_error: None,
        sink_error: None,
        wants_images: false,
        since_prune: 0,
    };
    fs.wants_images = fs.sink.wants_images();
    let result = source::stream(path, &mut fs);
    if let Err(e @ LogError::Output { .. }) = result {
        return Err(e);
    }
    fs.flush_all();
    if let Some(e) = fs.sink_error.take() {
        return Err(e);
    }
    let (format, error) = match result {
        Ok(f) => (Some(f), None),
        Err(e) => (Some(listing.format), Some(e)),
    };
    let error = error.or(listing.error);
    Ok(FileReport {
        path: path.to_path_buf(),
        format,
        bytes,
        topics: UsedTopics {
            image: resolved.image.map(|t| (t.topic, t.msg_type)),
            wheel: resolved.wheel.map(|t| (t.topic, t.msg_type)),
            laser: resolved.laser.map(|t| (t.topic, t.msg_type)),
        },
        messages: fs.messages,
        decode_errors: fs.decode_errors,
        first_decode_error: fs.first_decode_error,
        error,
    })
}

struct Pending {
    index: u64,
    stamp: i64,
    log_time: u64,
    kind: MsgKind,
    enc: Encoding,
    data: Vec<u8>,
}

struct FileScan<'a> {
    fi: usize,
    file_count: usize,
    path: &'a Path,
    bytes: u64,
    cfg: &'a PositivesConfig,
    engine: RuleEngine,
    roles: HashMap<u32, (Role, MsgKind, Encoding, String)>,
    wanted: crate::topics::Resolved,
    pending: VecDeque<Pending>,
    next_index: u64,
    latest_log_time: u64,
    last_decided: Option<i64>,
    sink: &'a mut dyn FrameSink,
    frames: &'a mut Vec<FrameRecord>,
    summary: &'a mut Summary,
    progress: &'a mut dyn FnMut(&Progress<'_>),
    messages: u64,
    decode_errors: u64,
    first_decode_error: Option<String>,
    sink_error: Option<LogError>,
    wants_images: bool,
    since_prune: u32,
}

impl FileScan<'_> {
    fn decode_error(&mut self, topic: &str, kind: MsgKind, log_time: u64, detail: String) {
        self.decode_errors += 1;
        if self.first_decode_error.is_none() {
            self.first_decode_error = Some(
                LogError::Decode {
                    path: self.path.to_path_buf(),
                    topic: topic.to_string(),
                    msg_type: format!("{kind:?}"),
                    log_time_ns: log_time,
                    detail,
                }
                .to_string(),
            );
        }
    }

    fn stamp_or(stamp: i64, log_time: u64) -> i64 {
        if stamp == 0 {
            log_time as i64
        } else {
            stamp
        }
    }

    fn wheel_speeds(
        &self,
        kind: MsgKind,
        enc: Encoding,
        data: &[u8],
    ) -> msgs::DecodeResult<(i64, Vec<f64>)> {
        match kind {
            MsgKind::JointState => {
                let js = msgs::joint_state(data, enc)?;
                Ok((js.stamp, self.cfg.joint_speeds(&js.name, &js.velocity)?))
            }
            MsgKind::Odometry => {
                let o = msgs::odometry(data, enc)?;
                Ok((o.stamp, self.cfg.odometry_speeds(o.linear_x, o.angular_z)))
            }
            _ => Err("not a wheel message type".into()),
        }
    }

    /// Decides frames whose data is complete (or that waited too long).
    fn process_ready(&mut self, force: bool) {
        let lag = (self.cfg.max_lag * 1e9) as u64;
        while let Some(front) = self.pending.front() {
            let ready = force
                || self.engine.ready(front.stamp)
                || self.latest_log_time.saturating_sub(front.log_time) > lag;
            if !ready {
                break;
            }
            let Some(p) = self.pending.pop_front() else {
                break;
            };
            self.emit(p);
        }
        self.since_prune += 1;
        if self.since_prune >= 64 {
            self.since_prune = 0;
            let min_pending = self.pending.iter().map(|p| p.stamp).min();
            let bound = match (min_pending, self.last_decided) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            if let Some(b) = bound {
                let h = self.engine.horizon(b);
                self.engine.wheels.prune_before(h);
                self.engine.lasers.prune_before(h);
            }
            // Safety cap when no camera frame ever arrives.
            const CAP: usize = 1 << 20;
            if self.engine.wheels.len() > CAP || self.engine.lasers.len() > CAP {
                let t = self.engine.wheels.max_stamp().unwrap_or(0);
                self.engine
                    .wheels
                    .prune_before(self.engine.horizon(t) - 3_600_000_000_000);
                self.engine
                    .lasers
                    .prune_before(self.engine.horizon(t) - 3_600_000_000_000);
            }
        }
    }

    fn emit(&mut self, p: Pending) {
        let decision = self.engine.decide(p.stamp);
        self.last_decided = Some(self.last_decided.map_or(p.stamp, |d| d.max(p.stamp)));
        let positive = decision.positive;
        let mut rec = FrameRecord {
            file_index: self.fi,
            log: self.path.to_path_buf(),
            index: p.index,
            stamp_ns: p.stamp,
            log_time_ns: p.log_time,
            label: if positive {
                Label::Positive
            } else {
                Label::Unlabelled
            },
            decision,
            image: None,
            image_error: None,
        };
        self.summary.frames += 1;
        if positive {
            self.summary.positives += 1;
            if self.wants_images && self.sink_error.is_none() {
                let img = match p.kind {
                    MsgKind::Image => {
                        msgs::image(&p.data, p.enc).and_then(|i| msgs::to_dynamic_image(&i))
                    }
                    _ => msgs::compressed_image(&p.data, p.enc)
                        .and_then(|i| msgs::decode_compressed(&i)),
                };
                match img {
                    Ok(img) => match self.sink.positive(&rec, &img) {
                        Ok(path) => {
                            self.summary.images_written += path.is_some() as u64;
                            rec.image = path;
                        }
                        Err(e) => self.sink_error = Some(e),
                    },
                    Err(e) => {
                        self.summary.image_errors += 1;
                        rec.image_error = Some(e);
                    }
                }
            }
        } else {
            self.summary.unlabelled += 1;
            if let Some(r) = rec.decision.failed {
                *self
                    .summary
                    .failed_by_rule
                    .entry(r.as_str().to_string())
                    .or_default() += 1;
            }
        }
        self.frames.push(rec);
    }

    fn flush_all(&mut self) {
        self.process_ready(true);
    }
}

impl Visitor for FileScan<'_> {
    fn connection(&mut self, id: u32, info: &TopicInfo) {
        if let Some((role, kind)) = self.wanted.role_of(info) {
            self.roles
                .insert(id, (role, kind, info.encoding, info.topic.clone()));
        }
    }

    fn message(&mut self, id: u32, log_time: u64, data: &[u8]) -> Result<()> {
        if let Some(e) = self.sink_error.take() {
            return Err(e);
        }
        let Some((role, kind, enc, topic)) = self.roles.get(&id).cloned() else {
            return Ok(());
        };
        self.messages += 1;
        self.latest_log_time = self.latest_log_time.max(log_time);
        match role {
            Role::Wheel => match self.wheel_speeds(kind, enc, data) {
                Ok((stamp, speeds)) => {
                    let stamp = Self::stamp_or(stamp, log_time);
                    self.engine
                        .wheels
                        .insert(stamp, WheelSample::from_speeds(stamp, &speeds));
                }
                Err(e) => self.decode_error(&topic, kind, log_time, e),
            },
            Role::Laser => match msgs::laser_scan(data, enc) {
                Ok(scan) => {
                    let stamp = Self::stamp_or(scan.stamp, log_time);
                    let (lo, hi) = self.engine.sector_rad;
                    let min_range = scan.min_in_sector(lo, hi);
                    self.engine
                        .lasers
                        .insert(stamp, LaserSample { stamp, min_range });
                }
                Err(e) => self.decode_error(&topic, kind, log_time, e),
            },
            Role::Image => match msgs::header_stamp(data, enc) {
                Ok(stamp) => {
                    let index = self.next_index;
                    self.next_index += 1;
                    self.pending.push_back(Pending {
                        index,
                        stamp: Self::stamp_or(stamp, log_time),
                        log_time,
                        kind,
                        enc,
                        data: if self.wants_images {
                            data.to_vec()
                        } else {
                            Vec::new()
                        },
                    });
                }
                Err(e) => self.decode_error(&topic, kind, log_time, e),
            },
        }
        self.process_ready(false);
        match self.sink_error.take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn progress(&mut self, bytes: u64) {
        (self.progress)(&Progress {
            file_index: self.fi,
            file_count: self.file_count,
            path: self.path,
            bytes_done: bytes.min(self.bytes),
            bytes_total: self.bytes,
            frames: self.summary.frames,
            positives: self.summary.positives,
        });
    }
}
