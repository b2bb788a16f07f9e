//! `freespace predict`: runs a trained segmenter (a model folder with `role = "segmenter"`)
//! over folders of photos and over the image topic of robot logs (ROS 1 bags, ROS 2 MCAP, read
//! through `freespace-logs`), writing the conventions of `freespace label`: 0/255 PNG masks
//! (the segmenter's arg-max), optional 16-bit probability PNGs ([`crate::probability`]) and
//! overlays. Resumable (finished outputs are skipped), parallel with one ONNX session per
//! worker; a bad photo or frame is reported and skipped, never fatal. Every input is checked
//! before any work: a segmenter folder without a valid manifest or a log without the named
//! image topic is a one-line error naming the file and the fix.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::Mutex;
use std::time::Instant;

use freespace_core::image::RgbImage;
use freespace_logs::msgs::{self, Encoding, MsgKind};
use freespace_logs::source::{self, TopicInfo, Visitor};
use freespace_logs::LogError;
use serde::Serialize;
use thiserror::Error;

use crate::eval::{overlay, png_bytes, read_rgb};
use crate::models::manifest::{manifest_path, Manifest, Role};
use crate::models::SegmenterModel;
use crate::probability::write_probability_png;
use crate::runtime::SessionConfig;

/// What `freespace predict` needs to fix before it starts; every message is one line naming
/// the file and the fix.
#[derive(Debug, Error)]
pub enum PredictError {
    /// No `--segmenter` and none installed.
    #[error(
        "no segmenter in {0}: no model folder there has a manifest with role = \"segmenter\"; train one \
         (`freespace train --images DIR --masks DIR --out DIR/model.onnx`) and pass --segmenter DIR, or pass --models DIR"
    )]
    NoSegmenter(PathBuf),
    /// `--segmenter` names neither a folder nor a folder of the models directory.
    #[error(
        "segmenter {path} does not exist (nor {named}); pass a model folder written by `freespace train`, or the name of one in --models"
    )]
    SegmenterMissing {
        /// As given.
        path: PathBuf,
        /// The same name in the models directory.
        named: PathBuf,
    },
    /// The segmenter folder's manifest is missing, malformed or of another role, or its ONNX
    /// file does not load.
    #[error(
        "segmenter {path}: {detail}; pass a model folder written by `freespace train` (model.onnx and a manifest.toml \
         with role = \"segmenter\" and a [segmenter] section, see labeller/src/models/manifest.rs)"
    )]
    BadSegmenter {
        /// The manifest (or folder).
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// An input that does not exist.
    #[error("{0} does not exist; pass photo files or folders (PNG, JPEG) or, with --image-topic, ROS 1 .bag / ROS 2 .mcap logs")]
    MissingInput(PathBuf),
    /// A folder holding no photo and no log.
    #[error("{0} holds no PNG or JPEG photo and no .bag or .mcap log; pass folders of photos or robot logs")]
    EmptyInput(PathBuf),
    /// A file that is neither a photo nor a log.
    #[error("{path} is neither a photo (PNG, JPEG) nor a robot log: {detail}")]
    NotAnInput {
        /// The file.
        path: PathBuf,
        /// Why (the log reader's message).
        detail: String,
    },
    /// A log was given without `--image-topic`.
    #[error("{path} is a robot log: name its camera with --image-topic TOPIC (image topics in it: {available})")]
    TopicNeeded {
        /// The log.
        path: PathBuf,
        /// `topic (type, N msgs)` of its image topics.
        available: String,
    },
    /// The log has no image topic of that name.
    #[error("{path}: no image topic {topic:?}{why}; image topics in the log: {available}; pass one of them with --image-topic")]
    NoImageTopic {
        /// The log.
        path: PathBuf,
        /// The topic asked for.
        topic: String,
        /// ` (it is X)` when a topic of that name has another type, else empty.
        why: String,
        /// `topic (type, N msgs)` of its image topics.
        available: String,
    },
    /// A log whose topics cannot be read.
    #[error(transparent)]
    Log(#[from] LogError),
    /// An output folder cannot be created.
    #[error("cannot create the output folder {path}: {detail}")]
    Output {
        /// The folder.
        path: PathBuf,
        /// The OS's message.
        detail: String,
    },
}

/// One line of a message that may span lines (TOML parser errors show the offending line).
fn one_line(s: impl std::fmt::Display) -> String {
    s.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

/// The segmenter folder to run: `arg` (a folder, else a folder name in `models_dir`), or
/// without one the policy's default ([`crate::policy::find_segmenter`]).
pub fn resolve_segmenter(arg: Option<&Path>, models_dir: &Path) -> Result<PathBuf, PredictError> {
    match arg {
        Some(p) if p.exists() => Ok(p.to_path_buf()),
        Some(p) => {
            let named = models_dir.join(p);
            if named.is_dir() {
                Ok(named)
            } else {
                Err(PredictError::SegmenterMissing {
                    path: p.to_path_buf(),
                    named,
                })
            }
        }
        None => crate::policy::find_segmenter(models_dir)
            .ok_or_else(|| PredictError::NoSegmenter(models_dir.to_path_buf())),
    }
}

/// Checks that `dir` holds a valid segmenter manifest (before any session is created).
pub fn check_segmenter(dir: &Path) -> Result<Manifest, PredictError> {
    let file = manifest_path(dir);
    let bad = |detail: String| PredictError::BadSegmenter {
        path: file.clone(),
        detail,
    };
    if !file.is_file() {
        return Err(bad("no manifest.toml there".into()));
    }
    let m = Manifest::load(&file).map_err(|e| bad(one_line(e)))?;
    if m.role != Role::Segmenter || m.segmenter.is_none() {
        return Err(bad(format!(
            "its role is \"{}\", not \"segmenter\"",
            m.role.as_str()
        )));
    }
    Ok(m)
}

/// One robot log to read, with the image topic found in it.
#[derive(Debug, Clone, Serialize)]
pub struct LogInput {
    /// The log file.
    pub path: PathBuf,
    /// The image topic and its type.
    pub topic: TopicInfo,
}

/// The inputs of a run, sorted and checked.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    /// Photos (PNG, JPEG).
    pub photos: Vec<PathBuf>,
    /// Robot logs and their image topic.
    pub logs: Vec<LogInput>,
}

fn is_photo(p: &Path) -> bool {
    let ext = p
        .extension()
        .map(|x| x.to_string_lossy().to_ascii_lowercase());
    matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
}

fn is_log(p: &Path) -> bool {
    matches!(p.extension().and_then(|x| x.to_str()), Some("bag" | "mcap"))
}

fn image_kind(t: &TopicInfo) -> Option<MsgKind> {
    MsgKind::from_type(&t.msg_type)
        .filter(|k| matches!(k, MsgKind::Image | MsgKind::CompressedImage))
}

/// `topic (type, N msgs)` of the image topics, `(none)` when there is none.
fn image_topics(topics: &[TopicInfo]) -> String {
    let images: Vec<TopicInfo> = topics
        .iter()
        .filter(|t| t.encoding != Encoding::Other && image_kind(t).is_some())
        .cloned()
        .collect();
    freespace_logs::describe_topics(&images)
}

/// Sorts the inputs into photos and logs (folders: the photos and the `.bag` / `.mcap` files
/// in them), and checks that every log has `image_topic` as a camera topic.
pub fn plan_inputs(inputs: &[PathBuf], image_topic: Option<&str>) -> Result<Inputs, PredictError> {
    let mut photos = Vec::new();
    let mut logs = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let rd = std::fs::read_dir(p).map_err(|e| PredictError::NotAnInput {
                path: p.clone(),
                detail: one_line(e),
            })?;
            let (mut ph, mut lg) = (Vec::new(), Vec::new());
            for e in rd.flatten() {
                let f = e.path();
                if f.is_file() && is_photo(&f) {
                    ph.push(f);
                } else if f.is_file() && is_log(&f) {
                    lg.push(f);
                }
            }
            if ph.is_empty() && lg.is_empty() {
                return Err(PredictError::EmptyInput(p.clone()));
            }
            ph.sort();
            lg.sort();
            photos.extend(ph);
            logs.extend(lg);
        } else if !p.exists() {
            return Err(PredictError::MissingInput(p.clone()));
        } else if is_photo(p) {
            photos.push(p.clone());
        } else {
            match source::detect_format(p) {
                Ok(_) => logs.push(p.clone()),
                Err(e) => {
                    return Err(PredictError::NotAnInput {
                        path: p.clone(),
                        detail: one_line(e),
                    })
                }
            }
        }
    }
    let mut checked = Vec::new();
    for path in logs {
        let listing = source::list_topics(&path)?;
        let available = image_topics(&listing.topics);
        let Some(topic) = image_topic else {
            return Err(PredictError::TopicNeeded { path, available });
        };
        let same: Vec<&TopicInfo> = listing.topics.iter().filter(|t| t.topic == topic).collect();
        match same
            .iter()
            .find(|t| t.encoding != Encoding::Other && image_kind(t).is_some())
        {
            Some(t) => checked.push(LogInput {
                path,
                topic: (*t).clone(),
            }),
            None => {
                let why = match same.first() {
                    Some(t) => format!(
                        " (that topic is {}, not sensor_msgs/Image or CompressedImage)",
                        t.msg_type
                    ),
                    None => String::new(),
                };
                return Err(PredictError::NoImageTopic {
                    path,
                    topic: topic.to_string(),
                    why,
                    available,
                });
            }
        }
    }
    Ok(Inputs {
        photos,
        logs: checked,
    })
}

/// Options of a run.
#[derive(Debug, Clone)]
pub struct PredictOptions {
    /// Photos and logs: files or folders.
    pub inputs: Vec<PathBuf>,
    /// Camera topic of the logs (needed when a log is given).
    pub image_topic: Option<String>,
    /// Mask folder: `<stem>.png`, 0 = not free, 255 = free, the photo's size; log frames are
    /// `<log stem>-<stamp ns>.png` (header stamp, the log time when the stamp is zero).
    pub out: PathBuf,
    /// Optional folder of probability PNGs, same names ([`crate::probability`]).
    pub probabilities: Option<PathBuf>,
    /// Optional folder of overlays, same names.
    pub overlays: Option<PathBuf>,
    /// Redo outputs that exist.
    pub force: bool,
    /// Parallel workers, each with its own ONNX session.
    pub jobs: usize,
    /// ONNX Runtime threads per session (0: the cores shared among the workers).
    pub threads: usize,
}

/// What happened to one photo or frame.
#[derive(Debug, Clone, Serialize)]
pub struct ItemLog {
    /// The photo, or `log.bag@<stamp ns>` for a log frame.
    pub source: String,
    /// Output name (`<name>.png` in every output folder).
    pub name: String,
    /// `predicted`, `skipped` (outputs existed) or `failed`.
    pub status: &'static str,
    /// Why it failed.
    pub error: Option<String>,
    /// Segmenter time (pre-processing, inference, resampling), ms.
    pub predict_ms: Option<f64>,
    /// Free-space fraction of the mask.
    pub free_fraction: Option<f64>,
}

/// What happened to one log.
#[derive(Debug, Clone, Serialize)]
pub struct LogReport {
    /// The log and its topic.
    #[serde(flatten)]
    pub input: LogInput,
    /// Image messages read.
    pub frames: u64,
    /// Where reading broke (a truncated or corrupt log); frames before are kept.
    pub error: Option<String>,
}

/// `predict-log.json`.
#[derive(Debug, Clone, Serialize)]
pub struct PredictLog {
    /// The segmenter folder.
    pub segmenter: PathBuf,
    /// Its name.
    pub model: String,
    /// Per photo and frame, photos first, then each log's frames in log order.
    pub images: Vec<ItemLog>,
    /// Per log.
    pub logs: Vec<LogReport>,
}

impl PredictLog {
    /// Photos or frames that failed, plus logs that broke.
    pub fn failed(&self) -> usize {
        self.images.iter().filter(|i| i.status == "failed").count()
            + self.logs.iter().filter(|l| l.error.is_some()).count()
    }
    /// Photos or frames with the given status.
    pub fn count(&self, status: &str) -> usize {
        self.images.iter().filter(|i| i.status == status).count()
    }
}

/// Where a job's pixels come from.
enum Pixels {
    /// A photo file, decoded by the worker (EXIF orientation applied, as `label` does).
    Photo(PathBuf),
    /// A log message, decoded by the worker.
    Message {
        kind: MsgKind,
        enc: Encoding,
        data: Vec<u8>,
    },
}

struct Job {
    index: usize,
    source: String,
    name: String,
    pixels: Pixels,
}

/// `[A-Za-z0-9_-]` only (log stems become file names).
fn sanitize(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn stem_of(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn decode(pixels: Pixels) -> Result<RgbImage, String> {
    let img = match pixels {
        Pixels::Photo(p) => return read_rgb(&p).map_err(|e| e.to_string()),
        Pixels::Message {
            kind: MsgKind::Image,
            enc,
            data,
        } => msgs::image(&data, enc).and_then(|i| msgs::to_dynamic_image(&i))?,
        Pixels::Message { enc, data, .. } => {
            msgs::compressed_image(&data, enc).and_then(|i| msgs::decode_compressed(&i))?
        }
    };
    let img = img.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    RgbImage::from_raw(w, h, img.into_raw()).map_err(|e| e.to_string())
}

impl PredictOptions {
    fn outputs_exist(&self, name: &str) -> bool {
        let file = format!("{name}.png");
        self.out.join(&file).exists()
            && self
                .probabilities
                .as_ref()
                .is_none_or(|d| d.join(&file).exists())
    }
}

fn run_one(m: &mut SegmenterModel, job: Job, o: &PredictOptions) -> ItemLog {
    let mut log = ItemLog {
        source: job.source,
        name: job.name,
        status: "failed",
        error: None,
        predict_ms: None,
        free_fraction: None,
    };
    let name = log.name.clone();
    let result = (|| -> Result<(f64, f64), String> {
        let rgb = decode(job.pixels)?;
        let t0 = Instant::now();
        let s = m.predict(&rgb).map_err(|e| e.to_string())?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let file = format!("{name}.png");
        if let Some(dir) = &o.probabilities {
            write_probability_png(&dir.join(&file), &s.probability, s.width, s.height)
                .map_err(|e| e.to_string())?;
        }
        if let Some(dir) = &o.overlays {
            let bytes =
                png_bytes(&overlay(&rgb, &s.argmax, None)).ok_or("overlay encoding failed")?;
            crate::eval::write_file(&dir.join(&file), &bytes).map_err(|e| e.to_string())?;
        }
        // The mask last and atomically: it is what a resumed run trusts.
        let img = image::GrayImage::from_raw(s.width as u32, s.height as u32, s.argmax.to_u8())
            .ok_or("mask buffer size")?;
        let (out, tmp) = (o.out.join(&file), o.out.join(format!(".{file}.part")));
        img.save_with_format(&tmp, image::ImageFormat::Png)
            .map_err(|e| format!("{}: {}", tmp.display(), one_line(e)))?;
        std::fs::rename(&tmp, &out).map_err(|e| format!("{}: {e}", out.display()))?;
        Ok((ms, s.argmax.fraction()))
    })();
    match result {
        Ok((ms, free)) => {
            log.status = "predicted";
            log.predict_ms = Some(ms);
            log.free_fraction = Some(free);
        }
        Err(e) => log.error = Some(e),
    }
    log
}

/// Receives each image message of a log: `(source, name, kind, encoding, bytes)`.
type EmitFrame<'a> = dyn FnMut(String, String, MsgKind, Encoding, &[u8]) + 'a;

/// Streams one log's image messages into `emit`.
struct Frames<'a> {
    log: &'a LogInput,
    stem: String,
    ids: HashMap<u32, (MsgKind, Encoding)>,
    names: HashSet<String>,
    frames: u64,
    emit: &'a mut EmitFrame<'a>,
}

impl Visitor for Frames<'_> {
    fn connection(&mut self, id: u32, info: &TopicInfo) {
        if info.topic == self.log.topic.topic && info.msg_type == self.log.topic.msg_type {
            if let Some(k) = image_kind(info) {
                self.ids.insert(id, (k, info.encoding));
            }
        }
    }
    fn message(
        &mut self,
        id: u32,
        log_time_ns: u64,
        data: &[u8],
    ) -> freespace_logs::error::Result<()> {
        let Some(&(kind, enc)) = self.ids.get(&id) else {
            return Ok(());
        };
        self.frames += 1;
        // The header stamp names the frame (the log time when it is zero or unreadable: the
        // decoder then reports the message itself).
        let stamp = match msgs::header_stamp(data, enc) {
            Ok(s) if s != 0 => s,
            _ => log_time_ns as i64,
        };
        let base = format!("{}-{stamp}", self.stem);
        let mut name = base.clone();
        let mut n = 1;
        while !self.names.insert(name.clone()) {
            n += 1;
            name = format!("{base}_{n}");
        }
        let source = format!("{}@{stamp}", self.log.path.display());
        (self.emit)(source, name, kind, enc, data);
        Ok(())
    }
}

/// Runs the segmenter in `segmenter` over every input of `opts` (checked first with
/// [`check_segmenter`] and [`plan_inputs`]); `progress(done, total)` after each photo or frame
/// (`total` grows while logs whose index gives no count are read).
pub fn predict_batch(
    segmenter: &Path,
    opts: &PredictOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<PredictLog, PredictError> {
    check_segmenter(segmenter)?;
    let inputs = plan_inputs(&opts.inputs, opts.image_topic.as_deref())?;
    for dir in std::iter::once(&opts.out)
        .chain(&opts.probabilities)
        .chain(&opts.overlays)
    {
        std::fs::create_dir_all(dir).map_err(|e| PredictError::Output {
            path: dir.clone(),
            detail: one_line(e),
        })?;
    }
    let known = inputs.photos.len()
        + inputs
            .logs
            .iter()
            .map(|l| l.topic.count.unwrap_or(0) as usize)
            .sum::<usize>();
    let jobs = opts.jobs.clamp(1, known.max(1));
    let threads = match opts.threads {
        0 => (std::thread::available_parallelism().map_or(1, |n| n.get()) / jobs).max(1),
        t => t,
    };
    let cfg = SessionConfig::with_threads(threads);
    let mut models = Vec::with_capacity(jobs);
    for _ in 0..jobs {
        models.push(SegmenterModel::open(segmenter, &cfg).map_err(|e| {
            PredictError::BadSegmenter {
                path: segmenter.to_path_buf(),
                detail: one_line(e),
            }
        })?);
    }
    let model = models[0].handle().name().to_string();
    let total = AtomicUsize::new(known);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, ItemLog)>> = Mutex::new(Vec::new());
    let record = |index: usize, log: ItemLog| {
        if let Ok(mut r) = results.lock() {
            r.push((index, log));
        }
        progress(
            done.fetch_add(1, Ordering::SeqCst) + 1,
            total.load(Ordering::SeqCst),
        );
    };
    let (tx, rx) = sync_channel::<Job>(2 * jobs);
    let rx = Mutex::new(rx);
    let mut reports = Vec::new();
    std::thread::scope(|s| {
        for m in models.iter_mut() {
            let (rx, record) = (&rx, &record);
            s.spawn(move || loop {
                let job = match rx.lock() {
                    Ok(r) => r.recv(),
                    Err(_) => break,
                };
                let Ok(job) = job else { break };
                let index = job.index;
                record(index, run_one(m, job, opts));
            });
        }
        let mut index = 0usize;
        let mut submit = |source: String, name: String, pixels: Option<Pixels>| {
            let i = index;
            index += 1;
            if i >= total.load(Ordering::SeqCst) {
                total.store(i + 1, Ordering::SeqCst);
            }
            match pixels {
                Some(pixels) if opts.force || !opts.outputs_exist(&name) => {
                    // A send fails only when every worker is gone (they only stop on a closed channel).
                    let _ = tx.send(Job {
                        index: i,
                        source,
                        name,
                        pixels,
                    });
                }
                _ => record(
                    i,
                    ItemLog {
                        source,
                        name,
                        status: "skipped",
                        error: None,
                        predict_ms: None,
                        free_fraction: None,
                    },
                ),
            }
        };
        for p in &inputs.photos {
            submit(
                p.display().to_string(),
                stem_of(p),
                Some(Pixels::Photo(p.clone())),
            );
        }
        for log in &inputs.logs {
            let mut emit =
                |source: String, name: String, kind: MsgKind, enc: Encoding, data: &[u8]| {
                    // Skipped frames are not copied.
                    let pixels =
                        (opts.force || !opts.outputs_exist(&name)).then(|| Pixels::Message {
                            kind,
                            enc,
                            data: data.to_vec(),
                        });
                    submit(source, name, pixels);
                };
            let mut v = Frames {
                log,
                stem: sanitize(&stem_of(&log.path)),
                ids: HashMap::new(),
                names: HashSet::new(),
                frames: 0,
                emit: &mut emit,
            };
            let err = source::stream(&log.path, &mut v).err().map(one_line);
            reports.push(LogReport {
                input: log.clone(),
                frames: v.frames,
                error: err,
            });
        }
        drop(tx);
    });
    let mut images = results.into_inner().unwrap_or_default();
    images.sort_by_key(|(i, _)| *i);
    Ok(PredictLog {
        segmenter: segmenter.to_path_buf(),
        model,
        images: images.into_iter().map(|(_, l)| l).collect(),
        logs: reports,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use freespace_core::scene::{render, SceneParams};

    /// The fixture segmenter folder of [`freespace_onnx::fixtures::write_segmenter_folder`].
    fn write_segmenter(dir: &Path) {
        freespace_onnx::fixtures::write_segmenter_folder(dir).unwrap();
    }

    fn opts(inputs: Vec<PathBuf>, out: &Path) -> PredictOptions {
        PredictOptions {
            inputs,
            image_topic: None,
            out: out.join("masks"),
            probabilities: Some(out.join("probs")),
            overlays: None,
            force: false,
            jobs: 2,
            threads: 1,
        }
    }

    #[test]
    fn segmenter_folders_and_inputs_are_checked_before_any_work() {
        let tmp = tempfile::tempdir().unwrap();
        let models = tmp.path().join("models");
        std::fs::create_dir_all(&models).unwrap();
        let e = resolve_segmenter(None, &models).unwrap_err();
        assert!(
            matches!(e, PredictError::NoSegmenter(_)) && e.to_string().contains("freespace train"),
            "{e}"
        );
        let e = resolve_segmenter(Some(Path::new("nope")), &models).unwrap_err();
        assert!(
            e.to_string().contains("nope")
                && e.to_string()
                    .contains(&models.join("nope").display().to_string()),
            "{e}"
        );
        // A folder without a manifest, with a broken one, with another role.
        let seg = models.join("seg");
        std::fs::create_dir_all(&seg).unwrap();
        assert_eq!(
            resolve_segmenter(Some(Path::new("seg")), &models).unwrap(),
            seg
        );
        let manifest = seg.join("manifest.toml").display().to_string();
        for (text, what) in [
            (None, "no manifest.toml there"),
            (Some("role = \"segmenter\"\nfile = \n"), "manifest"),
            (Some("role = \"depth\"\nfile = \"m.onnx\"\n[input]\nname = \"x\"\nrange = \"unit\"\nsize = { policy = \"fixed\", width = 8, height = 8 }\n[depth]\noutput = \"d\"\nkind = \"depth\"\n"), "its role is \"depth\""),
        ] {
            if let Some(t) = text {
                std::fs::write(seg.join("manifest.toml"), t).unwrap();
            }
            let m = check_segmenter(&seg).unwrap_err().to_string();
            assert!(!m.contains('\n') && m.contains(&manifest) && m.contains(what) && m.contains("freespace train"), "{m}");
        }
        // Inputs: missing, empty folder, neither photo nor log.
        let empty = tmp.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        let txt = tmp.path().join("a.txt");
        std::fs::write(&txt, "x").unwrap();
        assert!(matches!(
            plan_inputs(&[tmp.path().join("gone")], None),
            Err(PredictError::MissingInput(_))
        ));
        assert!(matches!(
            plan_inputs(std::slice::from_ref(&empty), None),
            Err(PredictError::EmptyInput(_))
        ));
        let e = plan_inputs(std::slice::from_ref(&txt), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("a.txt") && e.contains("neither a photo") && !e.contains('\n'),
            "{e}"
        );
    }

    #[test]
    fn predicts_the_argmax_writes_probabilities_and_resumes() {
        if !crate::runtime::available_or_skip(
            "predicts_the_argmax_writes_probabilities_and_resumes",
        ) {
            return;
        }
        let tmp = tempfile::tempdir().unwrap();
        let (seg, photos) = (tmp.path().join("seg"), tmp.path().join("photos"));
        write_segmenter(&seg);
        std::fs::create_dir_all(&photos).unwrap();
        let mut model = SegmenterModel::open(&seg, &SessionConfig::with_threads(1)).unwrap();
        let mut expected = Vec::new();
        for seed in 0..3u64 {
            let s = render(&SceneParams {
                width: 80,
                height: 60,
                seed,
                ..Default::default()
            });
            image::RgbImage::from_raw(80, 60, s.rgb.as_raw().to_vec())
                .unwrap()
                .save(photos.join(format!("p{seed}.png")))
                .unwrap();
            expected.push(model.predict(&s.rgb).unwrap());
        }
        let o = opts(vec![photos.clone()], tmp.path());
        let log = predict_batch(&seg, &o, &|_, _| {}).unwrap();
        assert_eq!((log.count("predicted"), log.failed()), (3, 0), "{log:?}");
        for (seed, want) in expected.iter().enumerate() {
            let mask = image::open(o.out.join(format!("p{seed}.png")))
                .unwrap()
                .to_luma8()
                .into_raw();
            assert_eq!(mask, want.argmax.to_u8(), "p{seed}");
            let p = crate::probability::read_probability_png(
                &o.out.with_file_name("probs").join(format!("p{seed}.png")),
                80,
                60,
            )
            .unwrap();
            let worst = p
                .iter()
                .zip(&want.probability)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 1.0 / 65535.0, "p{seed}: {worst}");
        }
        let again = predict_batch(&seg, &o, &|_, _| {}).unwrap();
        assert_eq!((again.count("predicted"), again.count("skipped")), (0, 3));
        let forced = predict_batch(&seg, &PredictOptions { force: true, ..o }, &|_, _| {}).unwrap();
        assert_eq!(forced.count("predicted"), 3);
    }
}
