//! `--learn`: the paper's loop online, in the node. Frames, wheel odometry and laser scans
//! stream into [`freespace_logs::online::OnlinePositives`] (the paper's rules, as `freespace
//! positives` applies them to a log); its positives are labelled by the teacher (the labeller
//! with the policy's models, `method auto`) in a background thread; every
//! [`LearnConfig::every`] new labelled positives a student is trained with the deployed
//! [`Recipe`]; the student and the live segmenter are scored against the teacher's masks on a
//! held-out slice of this session's positives (whole [`LearnConfig::holdout_block_s`] blocks of
//! time, so neighbouring frames never sit on both sides); a student that is not worse by more
//! than [`LearnConfig::margin`] is installed in the models directory (with a provenance file) and
//! becomes the live segmenter through [`LiveSegmenter`], which the workers read between frames.
//!
//! **The live path keeps the cores.** The learner's thread lowers its own scheduling priority
//! to the lowest (`nice` 19) before it opens any model, and the threads ONNX Runtime and the
//! trainer start from it inherit that, so on a busy machine the kernel gives the live workers
//! the cores and the learner the idle time. On a machine with idle cores it uses them.
//!
//! Memory is bounded: [`OnlinePositives`]' limits, at most [`LearnConfig::queue`] positives
//! waiting for the teacher (the oldest dropped), and at most [`LearnConfig::keep`] labelled
//! frames kept at [`LearnConfig::store_long_side`] (oldest training frames dropped first).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context as _, Result};
use freespace_core::cloud::Decimation;
use freespace_core::image::{Mask, RgbImage};
use freespace_core::metrics::{confusion, Confusion};
use freespace_labeller::models::SegmenterModel;
use freespace_labeller::runtime::SessionConfig;
use freespace_logs::msgs::LaserScan;
use freespace_logs::online::{OnlineLimits, OnlinePositives};
use freespace_logs::PositivesConfig;
use freespace_recipe::{InFolder, Progress, Recipe, Sample, Schedule};

use crate::process::Engine;
use crate::stats::Stats;

/// What the learner does and how much it keeps.
#[derive(Debug, Clone)]
pub struct LearnConfig {
    /// The paper's rules (speed, window, obstacle range, sector, wheel radius / joints / track
    /// width); the topic fields are not used.
    pub rules: PositivesConfig,
    /// Frames kept per second and waiting for their decision.
    pub limits: OnlineLimits,
    /// Train a student after this many new labelled positives (default 40: 20 s of positive
    /// driving at the default 2 frames/s).
    pub every: usize,
    /// Most labelled positives kept, training and held-out together (default 400, about 90 MB
    /// at the default stored size).
    pub keep: usize,
    /// Most positives waiting for the teacher (default 32; the oldest are dropped and counted).
    pub queue: usize,
    /// Held-out blocks: time is cut into blocks of this many seconds (default 10) ...
    pub holdout_block_s: f64,
    /// ... and every this-many-th block is held out (default 5: a fifth of the positives).
    pub holdout_every: usize,
    /// Fewest held-out frames to judge a student by (default 4); below it training waits.
    pub min_holdout: usize,
    /// A student goes live when its held-out IoU against the teacher is at least the live
    /// segmenter's minus this (default 0.0: not worse).
    pub margin: f64,
    /// The training recipe (default: the deployed one with 20 epochs instead of 6: a round
    /// holds a few dozen frames of one building, and on the simulated drive 6 epochs left the
    /// student below the initial segmenter on the held-out positives, 0.457 vs 0.587 against
    /// the teacher, where 20 gave 0.695; `ros2/README.md`, "Learning online").
    pub recipe: Recipe,
    /// Warm start: when the live segmenter is a head of [`LearnConfig::recipe`]'s architecture
    /// (a student of an earlier round, or of an earlier session installed in the models
    /// directory), the next student starts from its head ([`Recipe::warm_started_from`])
    /// instead of the seed's initialisation, and trains [`LearnConfig::warm_epochs`]. Default
    /// true.
    pub warm_start: bool,
    /// Epochs of a warm-started round (default 6, the deployed recipe's).
    pub warm_epochs: usize,
    /// Frames and masks are kept with this long side, pixels (default 320; the recipe trains
    /// at 257²).
    pub store_long_side: usize,
    /// Installed models are named `<prefix>-<UTC yyyymmddThhmmss>-r<round>` (default `learned`).
    pub prefix: String,
}

impl Default for LearnConfig {
    fn default() -> Self {
        Self {
            rules: PositivesConfig::default(),
            limits: OnlineLimits::default(),
            every: 40,
            keep: 400,
            queue: 32,
            holdout_block_s: 10.0,
            holdout_every: 5,
            min_holdout: 4,
            margin: 0.0,
            recipe: Recipe { schedule: Schedule { epochs: 20, ..Schedule::default() }, ..Recipe::default() },
            warm_start: true,
            warm_epochs: 6,
            store_long_side: 320,
            prefix: "learned".into(),
        }
    }
}

/// The learner's counters, for `/diagnostics` and `/metrics` (IoUs in thousandths, −1 unknown).
#[derive(Debug, Default)]
pub struct LearnStats {
    /// Camera frames offered.
    pub frames_offered: AtomicU64,
    /// Frames the rules called positive.
    pub positives: AtomicU64,
    /// Frames the rules called not positive.
    pub unlabelled: AtomicU64,
    /// Positives dropped because the teacher's queue was full.
    pub queue_dropped: AtomicU64,
    /// Positives the teacher labelled.
    pub labelled: AtomicU64,
    /// Teacher failures.
    pub teacher_failed: AtomicU64,
    /// Training rounds finished.
    pub rounds: AtomicU64,
    /// Training epochs finished (all rounds).
    pub epochs: AtomicU64,
    /// Students that went live.
    pub swaps: AtomicU64,
    /// Students kept out (worse than the live segmenter on the held-out slice).
    pub rejected: AtomicU64,
    /// Rounds that failed (training, export, install).
    pub failed: AtomicU64,
    /// Held-out mean IoU of the live segmenter against the teacher at the last round.
    pub live_iou_milli: AtomicI64,
    /// Held-out mean IoU of the last candidate against the teacher.
    pub candidate_iou_milli: AtomicI64,
    /// Held-out frames at the last round.
    pub holdout_frames: AtomicU64,
    /// Rounds that started from the live segmenter's head ([`LearnConfig::warm_start`]).
    pub warm_rounds: AtomicU64,
    /// Training time of the last round (caching the features, the epochs, the export), ms.
    pub last_train_ms: AtomicU64,
    /// 1 while a round is due or trains and is scored, else 0.
    pub training: AtomicU64,
}

impl LearnStats {
    fn new() -> Self {
        let s = Self::default();
        s.live_iou_milli.store(-1, Ordering::Relaxed);
        s.candidate_iou_milli.store(-1, Ordering::Relaxed);
        s
    }

    /// The counters as `(name, value)` pairs, in a fixed order (names as `/metrics` shows
    /// them after `freespace_learn_`).
    pub fn values(&self) -> Vec<(&'static str, f64)> {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed) as f64;
        let iou = |c: &AtomicI64| {
            let v = c.load(Ordering::Relaxed);
            if v < 0 {
                f64::NAN
            } else {
                v as f64 / 1000.0
            }
        };
        vec![
            ("frames_offered", g(&self.frames_offered)),
            ("positives", g(&self.positives)),
            ("unlabelled", g(&self.unlabelled)),
            ("queue_dropped", g(&self.queue_dropped)),
            ("labelled", g(&self.labelled)),
            ("teacher_failed", g(&self.teacher_failed)),
            ("rounds", g(&self.rounds)),
            ("epochs", g(&self.epochs)),
            ("swaps", g(&self.swaps)),
            ("rejected", g(&self.rejected)),
            ("failed", g(&self.failed)),
            ("holdout_frames", g(&self.holdout_frames)),
            ("warm_rounds", g(&self.warm_rounds)),
            ("last_train_s", g(&self.last_train_ms) / 1000.0),
            ("training", g(&self.training)),
            ("live_holdout_iou", iou(&self.live_iou_milli)),
            ("candidate_holdout_iou", iou(&self.candidate_iou_milli)),
        ]
    }
}

/// The live segmenter's folder, swapped atomically: workers compare [`LiveSegmenter::generation`]
/// with the one they run after every frame and open the new folder when it changed, so no frame
/// is labelled by two models and each worker swaps between two frames.
#[derive(Debug, Default)]
pub struct LiveSegmenter {
    generation: AtomicU64,
    folder: Mutex<Option<PathBuf>>,
}

impl LiveSegmenter {
    /// Starts at `folder` (generation 0).
    pub fn new(folder: Option<PathBuf>) -> Self {
        Self { generation: AtomicU64::new(0), folder: Mutex::new(folder) }
    }

    /// The generation: 0 at start, +1 at each swap.
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::Acquire)
    }

    /// The generation and its folder.
    pub fn current(&self) -> (u64, Option<PathBuf>) {
        let f = self.folder.lock().unwrap_or_else(|e| e.into_inner());
        (self.generation.load(Ordering::Acquire), f.clone())
    }

    fn set(&self, folder: PathBuf) {
        let mut f = self.folder.lock().unwrap_or_else(|e| e.into_inner());
        *f = Some(folder);
        self.generation.fetch_add(1, Ordering::AcqRel);
    }
}

/// What the node hands the learner, shared with its thread.
struct Inputs {
    sel: OnlinePositives<Arc<RgbImage>>,
    queue: VecDeque<(i64, Arc<RgbImage>)>,
    newest_ns: i64,
}

/// A labelled positive, kept small.
struct Kept {
    stamp_ns: i64,
    rgb: RgbImage,
    free: Vec<bool>,
    confidence: Option<Vec<f32>>,
}

/// The running learner: feed it with [`Learner::frame`], [`Learner::odometry`] /
/// [`Learner::joint_state`] and [`Learner::laser`]; it trains and swaps on its own thread.
pub struct Learner {
    inputs: Arc<(Mutex<Inputs>, Condvar)>,
    stats: Arc<LearnStats>,
    live: Arc<LiveSegmenter>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
    queue_cap: usize,
}

/// Makes the teacher, on the learner's thread (so its threads inherit the low priority).
pub type TeacherFactory = Box<dyn FnOnce() -> Result<Engine> + Send>;

/// Where the learner reads and writes.
#[derive(Debug, Clone)]
pub struct LearnPaths {
    /// The models directory: the recipe's features model is read from it, accepted students
    /// are installed into it.
    pub models_dir: PathBuf,
    /// Work folder of this session's rounds (one `round-N` folder each).
    pub work_dir: PathBuf,
}

impl Learner {
    /// Starts the learner thread. `initial`: the live segmenter's folder at start (its held-out
    /// IoU is what the first student must match); `log` gets progress lines.
    pub fn start(cfg: LearnConfig, paths: LearnPaths, initial: Option<PathBuf>, teacher: TeacherFactory, log: Arc<dyn Fn(String) + Send + Sync>) -> Result<Learner> {
        let sel = OnlinePositives::new(&cfg.rules, cfg.limits).map_err(|e| anyhow!("learn: {e}"))?;
        freespace_recipe::check_writable(&paths.models_dir).map_err(|e| anyhow!("learn: {e}"))?;
        cfg.recipe.check(&paths.models_dir).map_err(|e| anyhow!("learn: the training recipe cannot run here: {e}"))?;
        std::fs::create_dir_all(&paths.work_dir).with_context(|| format!("learn: creating {}", paths.work_dir.display()))?;
        let inputs = Arc::new((Mutex::new(Inputs { sel, queue: VecDeque::new(), newest_ns: i64::MIN }), Condvar::new()));
        let stats = Arc::new(LearnStats::new());
        let live = Arc::new(LiveSegmenter::new(initial));
        let stop = Arc::new(AtomicBool::new(false));
        let queue_cap = cfg.queue.max(1);
        let worker = Worker { cfg, paths, inputs: inputs.clone(), stats: stats.clone(), live: live.clone(), stop: stop.clone(), log, kept: Vec::new(), new_since_round: 0, round: 0 };
        let handle = std::thread::Builder::new().name("freespace-learner".into()).spawn(move || worker.run(teacher))?;
        Ok(Learner { inputs, stats, live, stop, handle: Some(handle), queue_cap })
    }

    /// The counters.
    pub fn stats(&self) -> &Arc<LearnStats> {
        &self.stats
    }

    /// The live segmenter cell the workers read.
    pub fn live(&self) -> &Arc<LiveSegmenter> {
        &self.live
    }

    fn with<R>(&self, f: impl FnOnce(&mut Inputs) -> R) -> R {
        let (m, cv) = &*self.inputs;
        let mut g = m.lock().unwrap_or_else(|e| e.into_inner());
        let r = f(&mut g);
        // Decide what the new data allows; positives go to the teacher's queue.
        let now = g.newest_ns;
        let decided = g.sel.decided(now);
        let mut woke = false;
        for (stamp, rgb, d) in decided {
            if d.positive {
                Stats::inc(&self.stats.positives);
                if g.queue.len() >= self.queue_cap {
                    g.queue.pop_front();
                    Stats::inc(&self.stats.queue_dropped);
                }
                g.queue.push_back((stamp, rgb));
                woke = true;
            } else {
                Stats::inc(&self.stats.unlabelled);
            }
        }
        drop(g);
        if woke {
            cv.notify_one();
        }
        r
    }

    fn saw(g: &mut Inputs, stamp_ns: i64) {
        g.newest_ns = g.newest_ns.max(stamp_ns);
    }

    /// A camera frame (the node's decoded input). Copied only when the selector keeps it
    /// (at most one per [`OnlineLimits::min_interval_s`]).
    pub fn frame(&self, stamp_ns: i64, rgb: &RgbImage) {
        Stats::inc(&self.stats.frames_offered);
        self.with(|g| {
            Self::saw(g, stamp_ns);
            if g.sel.would_keep(stamp_ns) {
                g.sel.frame(stamp_ns, Arc::new(rgb.clone()));
            }
        })
    }

    /// A `nav_msgs/Odometry` twist.
    pub fn odometry(&self, stamp_ns: i64, linear_x: f64, angular_z: f64) {
        self.with(|g| {
            Self::saw(g, stamp_ns);
            g.sel.odometry(stamp_ns, linear_x, angular_z)
        })
    }

    /// A `sensor_msgs/JointState`'s wheel velocities; the error says what is missing.
    pub fn joint_state(&self, stamp_ns: i64, names: &[String], velocities: &[f64]) -> std::result::Result<(), String> {
        self.with(|g| {
            Self::saw(g, stamp_ns);
            g.sel.joint_state(stamp_ns, names, velocities)
        })
    }

    /// A laser scan.
    pub fn laser(&self, scan: &LaserScan) {
        self.with(|g| {
            Self::saw(g, scan.stamp);
            g.sel.laser(scan)
        })
    }

    /// Frames waiting for a decision and positives waiting for the teacher.
    pub fn backlog(&self) -> (usize, usize) {
        let g = self.inputs.0.lock().unwrap_or_else(|e| e.into_inner());
        (g.sel.pending(), g.queue.len())
    }

    /// Stops the learner (a round in progress is cancelled before its next batch) and waits.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Release);
        self.inputs.1.notify_all();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        self.shutdown();
    }
}

struct Worker {
    cfg: LearnConfig,
    paths: LearnPaths,
    inputs: Arc<(Mutex<Inputs>, Condvar)>,
    stats: Arc<LearnStats>,
    live: Arc<LiveSegmenter>,
    stop: Arc<AtomicBool>,
    log: Arc<dyn Fn(String) + Send + Sync>,
    kept: Vec<Kept>,
    new_since_round: usize,
    round: usize,
}

/// The sessions the learner opens: one thread each (the learner is one background job).
fn learner_session() -> SessionConfig {
    SessionConfig { spinning: false, ..SessionConfig::with_threads(1) }
}

impl Worker {
    fn run(mut self, teacher: TeacherFactory) {
        if let Err(e) = crate::priority::lowest_for_this_thread() {
            (self.log)(format!("learn: could not lower the learner's priority ({e}); it competes with the live path"));
        }
        let mut teacher = match teacher() {
            Ok(t) => t,
            Err(e) => {
                (self.log)(format!("learn: the teacher could not load, learning is off: {e:#}"));
                Stats::inc(&self.stats.failed);
                return;
            }
        };
        while !self.stop.load(Ordering::Acquire) {
            let next = {
                let (m, cv) = &*self.inputs;
                let mut g = m.lock().unwrap_or_else(|e| e.into_inner());
                if g.queue.is_empty() {
                    g = cv.wait_timeout(g, Duration::from_millis(200)).map(|r| r.0).unwrap_or_else(|e| e.into_inner().0);
                }
                g.queue.pop_front()
            };
            let Some((stamp, rgb)) = next else { continue };
            let labelled = teacher.run(&rgb, None, None).map(|l| {
                let kept = self.shrink(stamp, &rgb, &l.mask, l.score.as_deref());
                self.keep(kept);
                self.new_since_round += 1;
            });
            // `training` goes up before the positive is counted: whoever sees every positive
            // counted and `training` at 0 knows no round is due.
            let due = self.new_since_round >= self.cfg.every.max(1);
            if due {
                self.stats.training.store(1, Ordering::Release);
            }
            match labelled {
                Ok(()) => Stats::inc(&self.stats.labelled),
                Err(e) => {
                    let n = self.stats.teacher_failed.fetch_add(1, Ordering::Relaxed) + 1;
                    if n.is_power_of_two() {
                        (self.log)(format!("learn: the teacher failed on a positive ({n} so far): {e:#}"));
                    }
                }
            }
            if due {
                self.try_round();
            }
            self.stats.training.store(0, Ordering::Release);
        }
    }

    /// The held-out slice: every `holdout_every`-th block of `holdout_block_s` seconds.
    fn held_out(&self, stamp_ns: i64) -> bool {
        let block = (self.cfg.holdout_block_s.max(0.1) * 1e9) as i64;
        let every = self.cfg.holdout_every.max(2) as i64;
        stamp_ns.div_euclid(block).rem_euclid(every) == every - 1
    }

    fn keep(&mut self, k: Kept) {
        self.kept.push(k);
        if self.kept.len() > self.cfg.keep.max(2) {
            // Oldest training frame first; held-out frames only when there is no training one.
            let i = self.kept.iter().position(|k| !self.held_out(k.stamp_ns)).unwrap_or(0);
            self.kept.remove(i);
        }
    }

    /// The frame and the teacher's mask (and per-pixel confidence) at the stored size.
    fn shrink(&self, stamp_ns: i64, rgb: &RgbImage, mask: &Mask, score: Option<&[f32]>) -> Kept {
        let long = rgb.width().max(rgb.height());
        let f = (long / self.cfg.store_long_side.max(16)).max(1);
        let d = Decimation::cropping(rgb.width(), rgb.height(), f).unwrap_or(Decimation { factor: 1, input: (rgb.width(), rgb.height()), output: (rgb.width(), rgb.height()) });
        let (ow, oh) = d.output;
        // Colours area-averaged (the labeller's resize); the mask and confidence at block centres.
        let small = freespace_labeller::models::preprocess::resize_rgb(rgb, ow, oh);
        let same = mask.width() == rgb.width() && mask.height() == rgb.height();
        let free = if same { d.sample(mask.as_slice()) } else { vec![false; ow * oh] };
        let confidence = score.filter(|s| same && s.len() == mask.as_slice().len()).map(|s| d.sample(s));
        Kept { stamp_ns, rgb: small, free, confidence }
    }

    fn try_round(&mut self) {
        let (train, hold): (Vec<&Kept>, Vec<&Kept>) = self.kept.iter().partition(|k| !self.held_out(k.stamp_ns));
        if hold.len() < self.cfg.min_holdout || train.len() < self.cfg.every.max(1) / 2 {
            // Wait for more positives in the held-out blocks (or for training frames).
            return;
        }
        self.new_since_round = 0;
        self.round += 1;
        let round = self.round;
        let t0 = Instant::now();
        match self.round_inner(round, &train, &hold) {
            Ok(line) => (self.log)(format!("learn: round {round} ({:.0} s): {line}", t0.elapsed().as_secs_f64())),
            Err(e) if self.stop.load(Ordering::Acquire) => (self.log)(format!("learn: round {round} stopped: {e:#}")),
            Err(e) => {
                Stats::inc(&self.stats.failed);
                (self.log)(format!("learn: round {round} failed: {e:#}"));
            }
        }
        Stats::inc(&self.stats.rounds);
    }

    fn round_inner(&self, round: usize, train: &[&Kept], hold: &[&Kept]) -> Result<String> {
        let samples: Vec<Sample> = train
            .iter()
            .map(|k| Sample::from_teacher(&format!("t{}", k.stamp_ns), k.rgb.as_raw().to_vec(), k.rgb.width(), k.rgb.height(), &k.free, k.confidence.as_deref()))
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| anyhow!("{e}"))?;
        let work = self.paths.work_dir.join(format!("round-{round}"));
        let cancel = Arc::new(AtomicBool::new(false));
        let opts = InFolder { threads: 1, stop_after: None, cancel: Some(cancel.clone()) };
        let stop = self.stop.clone();
        let stats = self.stats.clone();
        let mut on = |p: Progress<'_>| {
            if stop.load(Ordering::Acquire) {
                cancel.store(true, Ordering::Release);
            }
            if let Progress::Epoch(_) = p {
                Stats::inc(&stats.epochs);
            }
        };
        let (_, live_folder) = self.live.current();
        // A warm start from the live segmenter's head when it is one of this recipe's.
        let warm = live_folder.as_deref().filter(|_| self.cfg.warm_start).and_then(|f| self.cfg.recipe.warm_started_from(f));
        let recipe = match warm {
            Some(mut r) => {
                r.schedule.epochs = self.cfg.warm_epochs.max(1);
                Stats::inc(&self.stats.warm_rounds);
                r
            }
            None => self.cfg.recipe.clone(),
        };
        let t_train = Instant::now();
        let trained = recipe.train_in(&self.paths.models_dir, &work, &samples, &opts, &mut on).map_err(|e| anyhow!("training: {e}"))?;
        let train_s = t_train.elapsed().as_secs_f64();
        self.stats.last_train_ms.store((train_s * 1000.0) as u64, Ordering::Relaxed);
        let candidate = score(trained.folder(), hold)?;
        let live = match &live_folder {
            Some(f) => score(f, hold)?,
            None => f64::NEG_INFINITY,
        };
        self.stats.holdout_frames.store(hold.len() as u64, Ordering::Relaxed);
        self.stats.candidate_iou_milli.store((candidate * 1000.0).round() as i64, Ordering::Relaxed);
        if live.is_finite() {
            self.stats.live_iou_milli.store((live * 1000.0).round() as i64, Ordering::Relaxed);
        }
        let live_name = live_folder.as_ref().and_then(|f| f.file_name()).map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "none".into());
        let how = format!(
            "{} on {} positives, {} epochs in {train_s:.0} s",
            if recipe.init.is_some() { format!("warm-started from {live_name}") } else { "from the recipe's initialisation".into() },
            train.len(),
            recipe.schedule.epochs
        );
        if candidate + 1e-9 < live - self.cfg.margin {
            Stats::inc(&self.stats.rejected);
            return Ok(format!(
                "{how}: the student scores {candidate:.3} against the teacher on {} held-out positives, the live {live_name} {live:.3}: kept out ({})",
                hold.len(),
                work.display()
            ));
        }
        let name = format!("{}-{}-r{round}", self.cfg.prefix, utc_compact());
        let provenance = serde_json::json!({
            "made_by": "freespace ros2 --learn",
            "round": round,
            "date_utc": utc_compact(),
            "training_positives": train.len(),
            "holdout_positives": hold.len(),
            "first_stamp_ns": train.iter().chain(hold).map(|k| k.stamp_ns).min(),
            "last_stamp_ns": train.iter().chain(hold).map(|k| k.stamp_ns).max(),
            "teacher": "the labeller, method auto, the node's policy",
            "recipe": serde_json::to_value(&recipe).unwrap_or_default(),
            "warm_start_from": recipe.init.as_ref().map(|_| live_name.clone()),
            "train_s": train_s,
            "rules": serde_json::to_value(&self.cfg.rules).unwrap_or_default(),
            "holdout": { "block_s": self.cfg.holdout_block_s, "every": self.cfg.holdout_every },
            "scores": { "candidate_holdout_iou": candidate, "replaced": live_name, "replaced_holdout_iou": if live.is_finite() { Some(live) } else { None } },
        });
        let installed = freespace_recipe::install(trained.folder(), &self.paths.models_dir, &name, &provenance).map_err(|e| anyhow!("installing: {e}"))?;
        self.live.set(installed.clone());
        Stats::inc(&self.stats.swaps);
        Ok(format!(
            "{how}: the student scores {candidate:.3} against the teacher on {} held-out positives, the live {live_name} {}: installed {} and live",
            hold.len(),
            if live.is_finite() { format!("{live:.3}") } else { "n/a".into() },
            installed.display()
        ))
    }
}

/// Mean IoU of the segmenter in `folder` against the teacher's masks of `frames`.
fn score(folder: &Path, frames: &[&Kept]) -> Result<f64> {
    let mut s = SegmenterModel::open(folder, &learner_session()).with_context(|| format!("opening {}", folder.display()))?;
    let mut sum = 0.0;
    for k in frames {
        let seg = s.predict(&k.rgb).with_context(|| format!("scoring {}", folder.display()))?;
        let gt = Mask::from_raw(k.rgb.width(), k.rgb.height(), k.free.clone()).map_err(|e| anyhow!("{e}"))?;
        let c: Confusion = confusion(&seg.argmax, &gt, None).map_err(|e| anyhow!("{e}"))?;
        sum += c.iou();
    }
    Ok(sum / frames.len().max(1) as f64)
}

/// This session's work folder: `<models_dir>/.learn/<UTC yyyymmddThhmmss>` (hidden, so no model
/// listing sees a half-trained round).
pub fn session_work_dir(models_dir: &Path) -> PathBuf {
    models_dir.join(".learn").join(utc_compact())
}

/// Now as `yyyymmddThhmmss` (UTC), for model names.
fn utc_compact() -> String {
    let [y, m, d, hh, mm, ss] = freespace_recipe::utc_now();
    format!("{y:04}{m:02}{d:02}T{hh:02}{mm:02}{ss:02}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_live_cell_swaps_with_a_new_generation() {
        let l = LiveSegmenter::new(Some("a".into()));
        assert_eq!(l.current(), (0, Some(PathBuf::from("a"))));
        l.set("b".into());
        assert_eq!(l.current(), (1, Some(PathBuf::from("b"))));
    }

    #[test]
    fn model_names_carry_a_utc_date() {
        let s = utc_compact();
        assert_eq!(s.len(), 15, "{s}");
        assert!(s.starts_with("20") && s.as_bytes()[8] == b'T', "{s}");
    }
}
