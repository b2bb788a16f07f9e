//! `freespace adapt LOG... --out models/NAME`: the paper's loop in one command. The frames
//! where the robot drove safely are picked from its logs (`positives`' rules; every photo of a
//! photo folder), labelled by the teacher (the default labeller or `--profile`), a student is
//! trained on them with the deployed recipe ([`freespace_recipe::Recipe::default`]), scored
//! with the installed segmenter against the teacher's masks on a held-out slice (the last
//! frames in time), and installed only if it is not worse.
//!
//! Every stage writes into a work folder (`--work`, default `<out>.adapt`) and records when it
//! is done, so a rerun after a kill picks up where the run stopped and finishes with the same
//! model: positives and labels are kept per frame, training resumes from its last finished
//! epoch. `FREESPACE_ADAPT_STOP_AFTER=frames|label|epoch<N>|train|score` stops a run there
//! (exit status 75), as a kill would: the tests' way to interrupt it without timing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use freespace_labeller::eval::{evaluate_only, read_mask, read_rgb, read_stem_list};
use freespace_labeller::policy::{LabelRequest, ModelChoice, Profile};
use freespace_labeller::predict::{predict_batch, PredictOptions};
use freespace_logs::cli::RuleArgs;
use freespace_recipe::{InFolder, Recipe, Sample};
use serde_json::{json, Value};

use super::label::{self, LabelIo};
use super::train::TrainBar;
use super::ModelsDir;

/// Exit status of a run stopped by `FREESPACE_ADAPT_STOP_AFTER`.
pub const STOPPED: i32 = 75;

/// Exit status when the candidate lost on the held-out frames and was kept out.
pub const KEPT_OUT: i32 = 4;

/// `freespace adapt`.
#[derive(Debug, Args)]
pub struct AdaptArgs {
    /// Robot logs (ROS 1 .bag, ROS 2 .mcap, rosbag2 folders) or folders of photos (every photo
    /// is a frame; photos are in time order by name, numbers compared as numbers).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// The model folder to install: `models/NAME` (its parent is the models directory the
    /// robot's segmenter is chosen from; the newest trained segmenter there is the default).
    #[arg(long)]
    out: PathBuf,
    /// Work folder (frames, teacher masks, checkpoints, scores, report; default `<out>.adapt`).
    #[arg(long)]
    work: Option<PathBuf>,
    /// Photo folders: only these frames (a file with one stem per line, e.g. a split's
    /// train.txt).
    #[arg(long)]
    frames_list: Option<PathBuf>,
    /// Teacher profile: `default` or `realtime` (as `label --profile`).
    #[arg(long, default_value = "default", value_parser = parse_profile)]
    profile: Profile,
    /// Share of the frames held out (the last ones in time) to score the student and the
    /// installed segmenter against the teacher's masks.
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    /// Install the student when its mean IoU against the teacher on the held-out frames is at
    /// least the installed segmenter's minus this (a negative margin asks for a gain).
    #[arg(long, default_value_t = 0.005, allow_negative_numbers = true)]
    margin: f64,
    /// Install the student whatever the scores say.
    #[arg(long)]
    force: bool,
    /// Ground-truth masks (`<stem>.png`): also report mean IoU against them.
    #[arg(long)]
    gt: Option<PathBuf>,
    /// A recipe file (JSON, any subset of `freespace_recipe::Recipe`'s fields; the rest the
    /// deployed recipe's) for experiments; default the deployed recipe.
    #[arg(long)]
    recipe: Option<PathBuf>,
    /// Seed of the recipe (initialisation, views, shuffling).
    #[arg(long)]
    seed: Option<u64>,
    /// Parallel labelling and prediction workers.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Threads for training and feature caching (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
    #[command(flatten)]
    rules: RuleArgs,
    #[command(flatten)]
    models: ModelsDir,
}

fn parse_profile(s: &str) -> Result<Profile, String> {
    s.parse()
}

/// One frame: its stem (unique over the inputs), photo file and time key.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
struct Frame {
    stem: String,
    photo: PathBuf,
    /// Ordering key: (input index, stamp in ns for log frames or the name's natural order).
    order: (usize, i64),
}

/// The frames stage's result.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct Frames {
    frames: Vec<Frame>,
    fit: Vec<String>,
    held_out: Vec<String>,
    /// Per log, the positives summary.
    logs: Vec<Value>,
}

/// Where the stages write.
struct Work {
    dir: PathBuf,
}

impl Work {
    fn p(&self, rel: &str) -> PathBuf {
        self.dir.join(rel)
    }
    fn done(&self, stage: &str) -> bool {
        self.p(&format!("{stage}.done")).is_file()
    }
    fn mark(&self, stage: &str) -> Result<()> {
        let f = self.p(&format!("{stage}.done"));
        std::fs::write(&f, b"").with_context(|| format!("writing {}", f.display()))
    }
}

fn is_photo(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str()))
}

/// Natural order of names: digit runs compared as numbers (`floor2` before `floor10`).
fn natural_key(s: &str) -> Vec<(u8, u64, String)> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut digits = false;
    for c in s.chars() {
        if c.is_ascii_digit() != digits && !cur.is_empty() {
            out.push(part(&cur, digits));
            cur.clear();
        }
        digits = c.is_ascii_digit();
        cur.push(c);
    }
    if !cur.is_empty() {
        out.push(part(&cur, digits));
    }
    out
}

fn part(s: &str, digits: bool) -> (u8, u64, String) {
    if digits {
        (0, s.parse().unwrap_or(u64::MAX), s.to_string())
    } else {
        (1, 0, s.to_string())
    }
}

/// Splits frames in time order: the last `share` (at least one, at most all but one) held out.
fn split(frames: &[Frame], share: f64) -> (Vec<String>, Vec<String>) {
    let n = frames.len();
    let hold = ((n as f64 * share).round() as usize).clamp(1, n.saturating_sub(1).max(1));
    let (fit, held) = frames.split_at(n - hold);
    (
        fit.iter().map(|f| f.stem.clone()).collect(),
        held.iter().map(|f| f.stem.clone()).collect(),
    )
}

/// Why no frame of the logs was positive, from the rules' counts.
fn no_positives_reason(summary: &freespace_logs::Summary, cfg: &freespace_logs::PositivesConfig) -> String {
    if summary.frames == 0 {
        return "the logs hold no camera frame on the image topic".into();
    }
    let mut parts: Vec<String> = Vec::new();
    for (rule, n) in &summary.failed_by_rule {
        let why = match rule.as_str() {
            "speed" => format!("the speed never reached --speed {} m/s over the --window {} s", cfg.speed, cfg.window),
            "obstacle" => format!("an obstacle was always nearer than --min-range {} m in the sector", cfg.min_range),
            "wheel_coverage" => "the wheel topic does not cover the frame's window".into(),
            "reversing" => "the robot was reversing".into(),
            "laser_sync" => format!("no laser scan within --tolerance {} s", cfg.tolerance),
            other => other.to_string(),
        };
        parts.push(format!("{n} of {} frames: {why}", summary.frames));
    }
    parts.join("; ")
}

/// Stage 1: the frames (positives of the logs, photos of the folders) and the time split.
fn frames_stage(a: &AdaptArgs, work: &Work) -> Result<Frames> {
    let file = work.p("frames.json");
    if work.done("frames") {
        let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
        return Ok(serde_json::from_str(&text).with_context(|| format!("{} is damaged; remove the work folder", file.display()))?);
    }
    let only = a.frames_list.as_deref().map(read_stem_list).transpose()?;
    let mut frames: Vec<Frame> = Vec::new();
    let mut logs = Vec::new();
    let cfg = a.rules.config()?;
    for (i, input) in a.inputs.iter().enumerate() {
        let photos: Vec<PathBuf> = if input.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(input)
                .with_context(|| format!("reading {}", input.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_photo(p))
                .collect();
            v.sort();
            v
        } else {
            Vec::new()
        };
        let is_photo_dir = !photos.is_empty() && !input.read_dir().is_ok_and(|mut d| d.any(|e| e.is_ok_and(|e| e.path().extension().is_some_and(|x| x == "mcap"))));
        if is_photo_dir {
            let mut named: Vec<(Vec<(u8, u64, String)>, PathBuf, String)> = photos
                .into_iter()
                .filter_map(|p| {
                    let stem = p.file_stem()?.to_string_lossy().into_owned();
                    Some((natural_key(&stem), p, stem))
                })
                .filter(|(_, _, stem)| only.as_ref().is_none_or(|l| l.contains(stem)))
                .collect();
            named.sort();
            for (k, (_, photo, stem)) in named.into_iter().enumerate() {
                frames.push(Frame { stem, photo, order: (i, k as i64) });
            }
            continue;
        }
        if input.is_dir() && input.read_dir().is_ok_and(|mut d| d.next().is_none()) {
            bail!("{} is an empty folder: pass robot logs (.bag, .mcap) or folders of photos", input.display());
        }
        // A robot log: the positives by the paper's rules, written under work/positives/<i>.
        let out = work.p(&format!("positives/{i}"));
        eprintln!("adapt: reading {} (positives: speed ≥ {} m/s over {} s, nothing within {} m ahead)", input.display(), cfg.speed, cfg.window, cfg.min_range);
        let report = freespace_logs::extract_positives(std::slice::from_ref(input), &cfg, &out, &mut |_| {})
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Some(e) = report.first_error() {
            bail!("{e}");
        }
        logs.push(json!({ "log": input, "summary": report.summary, "topics": report.files.first().map(|f| &f.topics) }));
        let before = frames.len();
        for f in &report.frames {
            if f.label != freespace_logs::Label::Positive {
                continue;
            }
            let Some(rel) = &f.image else { continue };
            let photo = out.join(rel);
            let stem = photo.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            frames.push(Frame { stem: format!("{i:02}_{stem}"), photo, order: (i, f.stamp_ns) });
        }
        if frames.len() == before {
            bail!(
                "{}: no positive frame ({}); relax --speed / --min-range / --window, or check the topics ({})",
                input.display(),
                no_positives_reason(&report.summary, &cfg),
                report.files.first().map(|f| format!("{:?}", f.topics)).unwrap_or_default()
            );
        }
    }
    frames.sort_by(|x, y| x.order.cmp(&y.order).then_with(|| x.stem.cmp(&y.stem)));
    let mut seen = std::collections::BTreeSet::new();
    for f in &frames {
        if !seen.insert(f.stem.clone()) {
            bail!("two frames are named {:?} (photo folders with the same file names); pass one folder per name", f.stem);
        }
    }
    if let Some(l) = &only {
        let missing: Vec<&String> = l.iter().filter(|s| !seen.contains(*s)).collect();
        if !missing.is_empty() {
            bail!("--frames-list names {} frames that are not in the inputs, e.g. {:?}", missing.len(), missing.iter().take(3).collect::<Vec<_>>());
        }
    }
    if frames.len() < 2 {
        bail!("adapt needs at least 2 frames (one to train on, one to hold out), found {}", frames.len());
    }
    let (fit, held_out) = split(&frames, a.holdout);
    let f = Frames { frames, fit, held_out, logs };
    std::fs::write(&file, serde_json::to_string_pretty(&f)?).with_context(|| format!("writing {}", file.display()))?;
    work.mark("frames")?;
    Ok(f)
}

/// A folder of links to the frames' photos (`<stem>.<ext>`), for the labeller and the
/// segmenters (which name outputs by the photo's stem).
fn photo_folder(work: &Work, frames: &Frames) -> Result<PathBuf> {
    let dir = work.p("photos");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for f in &frames.frames {
        let ext = f.photo.extension().and_then(|e| e.to_str()).unwrap_or("png");
        let link = dir.join(format!("{}.{ext}", f.stem));
        if link.exists() {
            continue;
        }
        let target = std::fs::canonicalize(&f.photo).with_context(|| format!("reading {}", f.photo.display()))?;
        if std::os::unix::fs::symlink(&target, &link).is_err() {
            std::fs::copy(&target, &link).with_context(|| format!("copying {} to {}", target.display(), link.display()))?;
        }
    }
    Ok(dir)
}

/// Mean IoU of the masks in `pred` against `reference` over `stems`.
fn score(pred: &Path, reference: &Path, stems: &[String]) -> Result<(f64, BTreeMap<String, f64>)> {
    let e = evaluate_only(pred, reference, None, Some(stems))?;
    Ok((e.summary.mean_iou, e.images.iter().map(|r| (r.stem.clone(), r.iou)).collect()))
}

fn segment(model: &Path, photos: &Path, out: &Path, jobs: usize, threads: usize) -> Result<()> {
    let opts = PredictOptions {
        inputs: vec![photos.to_path_buf()],
        image_topic: None,
        out: out.to_path_buf(),
        probabilities: None,
        overlays: None,
        force: false,
        jobs: jobs.max(1),
        threads,
    };
    let log = predict_batch(model, &opts, &|_, _| {}).with_context(|| format!("segmenting with {}", model.display()))?;
    if log.failed() > 0 {
        bail!("{} frames could not be segmented with {} (see {}/predict-log.json)", log.failed(), model.display(), out.display());
    }
    Ok(())
}

/// UTC date and time of now, `YYYY-MM-DDTHH:MM:SSZ`.
fn utc_now() -> String {
    let [y, m, d, hh, mm, ss] = freespace_recipe::utc_now();
    format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}Z")
}

fn stop_after(stage: &str) {
    if std::env::var("FREESPACE_ADAPT_STOP_AFTER").is_ok_and(|v| v == stage) {
        eprintln!("adapt: stopped after {stage} (FREESPACE_ADAPT_STOP_AFTER); rerun the same command to continue");
        std::process::exit(STOPPED);
    }
}

/// Runs `freespace adapt`.
pub fn run(a: AdaptArgs) -> Result<()> {
    if !(a.holdout > 0.0 && a.holdout < 1.0) {
        bail!("--holdout must be between 0 and 1 (exclusive), got {}", a.holdout);
    }
    let name = a
        .out
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_string)
        .with_context(|| format!("--out {} must name a model folder, e.g. models/my_building", a.out.display()))?;
    let install_dir = a.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).to_path_buf();
    // The models directory must take the model before hours of work.
    freespace_recipe::check_writable(&install_dir)?;
    let models_dir = a.models.dir();
    let mut recipe = match &a.recipe {
        Some(f) => {
            let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
            serde_json::from_str::<Recipe>(&text).with_context(|| format!("{} is not a recipe", f.display()))?
        }
        None => Recipe::default(),
    };
    if let Some(s) = a.seed {
        recipe.seed = s;
    }
    // The recipe's models before any frame is read.
    recipe.check(&models_dir)?;
    let work = Work {
        dir: a.work.clone().unwrap_or_else(|| install_dir.join(format!("{name}.adapt"))),
    };
    std::fs::create_dir_all(&work.dir).with_context(|| format!("creating the work folder {}", work.dir.display()))?;
    // A work folder belongs to one set of inputs and settings.
    let params = json!({
        "inputs": a.inputs, "frames_list": a.frames_list, "profile": format!("{:?}", a.profile),
        "holdout": a.holdout, "recipe": recipe, "rules": format!("{:?}", a.rules),
    });
    let pfile = work.p("adapt.json");
    match std::fs::read_to_string(&pfile) {
        Ok(old) if serde_json::from_str::<Value>(&old).ok().as_ref() != Some(&params) => bail!(
            "the work folder {} holds a run with other inputs or settings ({}); remove it or pass another --work",
            work.dir.display(),
            pfile.display()
        ),
        Ok(_) => eprintln!("adapt: resuming in {}", work.dir.display()),
        Err(_) => std::fs::write(&pfile, serde_json::to_string_pretty(&params)?).with_context(|| format!("writing {}", pfile.display()))?,
    }
    if let Some(t) = a.threads {
        // candle's CPU pool reads RAYON_NUM_THREADS when first used (nothing has run yet).
        std::env::set_var("RAYON_NUM_THREADS", t.max(1).to_string());
    }
    let threads = a.threads.unwrap_or(0);

    // 1. Frames.
    eprintln!("adapt 1/5: frames");
    let frames = frames_stage(&a, &work)?;
    eprintln!(
        "adapt 1/5: {} frames; training on the first {}, holding out the last {} in time",
        frames.frames.len(),
        frames.fit.len(),
        frames.held_out.len()
    );
    stop_after("frames");

    // 2. Teacher masks (per frame: existing masks are kept on a rerun).
    let photos = photo_folder(&work, &frames)?;
    let teacher = work.p("teacher");
    if !work.done("label") {
        eprintln!("adapt 2/5: labelling {} frames with the teacher ({:?} profile)", frames.frames.len(), a.profile);
        let io = LabelIo {
            images: vec![photos.clone()],
            out: teacher.clone(),
            depth_dir: None,
            overlays: None,
            probabilities: None,
            models_dir: models_dir.clone(),
            jobs: a.jobs.max(1),
            force: false,
        };
        let req = LabelRequest {
            profile: a.profile,
            semantic_prior: ModelChoice::Default,
            ..LabelRequest::default()
        };
        if !label::run_label(&io, &req)? {
            bail!("some frames could not be labelled (see {}/label-log.json); rerun to retry them", teacher.display());
        }
        work.mark("label")?;
    } else {
        eprintln!("adapt 2/5: teacher masks done");
    }
    stop_after("label");

    // 3. The student, by the recipe, on the fit frames (resumes from its last epoch).
    let student = work.p("student");
    let trained = if !work.done("train") {
        eprintln!("adapt 3/5: training the student ({} {}², {} epochs) on {} frames", recipe.features, recipe.size, recipe.schedule.epochs, frames.fit.len());
        let mut samples = Vec::with_capacity(frames.fit.len());
        for stem in &frames.fit {
            samples.push(teacher_sample(&photos, &teacher, stem)?);
        }
        let cancel = Arc::new(AtomicBool::new(false));
        let stop_epoch: Option<usize> = std::env::var("FREESPACE_ADAPT_STOP_AFTER")
            .ok()
            .and_then(|v| v.strip_prefix("epoch").and_then(|n| n.parse().ok()));
        let opts = InFolder { threads, stop_after: None, cancel: Some(cancel.clone()) };
        let mut bar = TrainBar::default();
        let r = recipe.train_in(&models_dir, &student, &samples, &opts, &mut |p| {
            if let freespace_recipe::Progress::Epoch(e) = &p {
                if stop_epoch == Some(e.epoch + 1) {
                    cancel.store(true, Ordering::Relaxed);
                }
            }
            bar.show(p)
        });
        bar.finish();
        match r {
            Err(e) if e.is_cancelled() => {
                eprintln!("adapt: stopped after epoch {} (FREESPACE_ADAPT_STOP_AFTER); rerun the same command to continue", stop_epoch.unwrap_or(0));
                std::process::exit(STOPPED);
            }
            r => r?,
        };
        work.mark("train")?;
        student.join("model")
    } else {
        eprintln!("adapt 3/5: student trained");
        student.join("model")
    };
    stop_after("train");

    // 4. Scores on the held-out frames against the teacher (and the ground truth).
    let incumbent = freespace_labeller::policy::find_segmenter(&install_dir).filter(|d| d.is_dir());
    eprintln!(
        "adapt 4/5: scoring the student and {} on {} held-out frames",
        incumbent.as_ref().map_or("no installed segmenter".to_string(), |d| format!("the installed segmenter {}", d.display())),
        frames.held_out.len()
    );
    let scores_file = work.p("scores.json");
    let scores: Value = if work.done("score") {
        serde_json::from_str(&std::fs::read_to_string(&scores_file)?)?
    } else {
        let sdir = work.p("score/student");
        let _ = std::fs::remove_dir_all(work.p("score"));
        segment(&trained, &photos, &sdir, a.jobs, threads)?;
        let (s_iou, s_per) = score(&sdir, &teacher, &frames.held_out)?;
        let mut v = json!({ "held_out": frames.held_out.len(), "student": { "model": trained, "teacher_iou": s_iou, "per_frame": s_per } });
        if let Some(inc) = &incumbent {
            let idir = work.p("score/installed");
            segment(inc, &photos, &idir, a.jobs, threads)?;
            let (i_iou, i_per) = score(&idir, &teacher, &frames.held_out)?;
            v["installed"] = json!({ "model": inc, "teacher_iou": i_iou, "per_frame": i_per });
        }
        if let Some(gt) = &a.gt {
            let have: Vec<String> = freespace_labeller::eval::png_stems(gt)?;
            let all: Vec<String> = frames.frames.iter().map(|f| f.stem.clone()).filter(|s| have.contains(s)).collect();
            let held: Vec<String> = frames.held_out.iter().filter(|s| have.contains(s)).cloned().collect();
            if all.is_empty() {
                bail!("--gt {}: no ground-truth mask is named like a frame (e.g. {}.png)", gt.display(), frames.frames[0].stem);
            }
            let mut g = json!({ "frames": all.len(), "held_out_frames": held.len() });
            for (k, dir) in [("teacher", teacher.clone()), ("student", sdir.clone()), ("installed", work.p("score/installed"))] {
                if k == "installed" && incumbent.is_none() {
                    continue;
                }
                g[k] = json!({ "all": score(&dir, gt, &all)?.0, "held_out": if held.is_empty() { Value::Null } else { json!(score(&dir, gt, &held)?.0) } });
            }
            v["ground_truth"] = g;
        }
        std::fs::write(&scores_file, serde_json::to_string_pretty(&v)?)?;
        work.mark("score")?;
        v
    };
    stop_after("score");

    // 5. The decision, the install and the report.
    let s_iou = scores["student"]["teacher_iou"].as_f64().unwrap_or(0.0);
    let i_iou = scores["installed"]["teacher_iou"].as_f64();
    let wins = i_iou.is_none_or(|i| s_iou >= i - a.margin);
    let verdict = match i_iou {
        None => format!("no segmenter was installed in {}: the student (held-out IoU against the teacher {s_iou:.3}) is installed", install_dir.display()),
        Some(i) if wins => format!("the student wins: held-out IoU against the teacher {s_iou:.3} vs the installed segmenter's {i:.3} ({:+.3}; the rule: not worse than {:.3} below)", s_iou - i, a.margin),
        Some(i) => format!("the student loses: held-out IoU against the teacher {s_iou:.3} vs the installed segmenter's {i:.3} ({:+.3}, more than {:.3} below)", s_iou - i, a.margin),
    };
    let install = wins || a.force;
    let teacher_log: Value = std::fs::read_to_string(teacher.join("label-log.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null);
    let provenance = json!({
        "command": "freespace adapt",
        "version": env!("CARGO_PKG_VERSION"),
        "date": utc_now(),
        "inputs": a.inputs,
        "logs": frames.logs,
        "frames": { "total": frames.frames.len(), "trained_on": frames.fit, "held_out": frames.held_out },
        "teacher": { "profile": format!("{:?}", a.profile).to_lowercase(), "config": teacher_log.get("config"), "notes": teacher_log.get("notes") },
        "recipe": recipe,
        "scores": scores,
        "decision": { "installed": install, "forced": install && !wins, "margin": a.margin, "verdict": verdict },
    });
    let report = work.p("report.html");
    freespace_labeller::eval::write_file(&report, html(&provenance, &photos, &teacher, &work, incumbent.is_some()).as_bytes())?;
    println!("adapt: {verdict}");
    if let Some(g) = scores.get("ground_truth") {
        println!(
            "adapt: mean IoU against --gt on {} frames: student {:.3}, teacher {:.3}{}",
            g["frames"],
            g["student"]["all"].as_f64().unwrap_or(f64::NAN),
            g["teacher"]["all"].as_f64().unwrap_or(f64::NAN),
            g["installed"]["all"].as_f64().map(|v| format!(", installed segmenter {v:.3}")).unwrap_or_default()
        );
    }
    println!("adapt: report {}", report.display());
    if !install {
        println!("adapt: kept out of {}; the candidate stays in {} (--force installs it)", install_dir.display(), trained.display());
        std::process::exit(KEPT_OUT);
    }
    let dest = freespace_recipe::install(&trained, &install_dir, &name, &provenance)?;
    println!("adapt: installed {}{}", dest.display(), if wins { "" } else { " (--force)" });
    Ok(())
}

/// The fit frame `stem` with its teacher mask, as a training sample.
fn teacher_sample(photos: &Path, teacher: &Path, stem: &str) -> Result<Sample> {
    let photo = ["png", "jpg", "jpeg", "PNG", "JPG", "JPEG"]
        .iter()
        .map(|e| photos.join(format!("{stem}.{e}")))
        .find(|p| p.exists())
        .with_context(|| format!("the photo of frame {stem} is gone from {}", photos.display()))?;
    let rgb = read_rgb(&photo)?;
    let mask = read_mask(&teacher.join(format!("{stem}.png")))?;
    let (w, h) = (rgb.width(), rgb.height());
    if (mask.width(), mask.height()) != (w, h) {
        bail!("teacher mask of {stem} is {}×{}, its photo {w}×{h}", mask.width(), mask.height());
    }
    let free: Vec<bool> = (0..h).flat_map(|y| (0..w).map(move |x| (x, y))).map(|(x, y)| mask.get(x, y)).collect();
    Ok(Sample::from_teacher(stem, rgb.as_raw().to_vec(), w, h, &free, None)?)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// A thumbnail of `photo` with `mask` over it (green), as a data URI.
fn thumb(photo: &Path, mask: &Path) -> Option<String> {
    use base64::Engine as _;
    let rgb = read_rgb(photo).ok()?;
    let m = read_mask(mask).ok()?;
    if (m.width(), m.height()) != (rgb.width(), rgb.height()) {
        return None;
    }
    let ov = freespace_labeller::eval::overlay(&rgb, &m, None);
    let s = (320.0 / ov.width() as f32).min(1.0);
    let small = freespace_labeller::models::preprocess::resize_rgb(&ov, ((ov.width() as f32 * s) as usize).max(1), ((ov.height() as f32 * s) as usize).max(1));
    let bytes = freespace_labeller::eval::png_bytes(&small)?;
    Some(format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(bytes)))
}

/// The report: the decision, the scores, and per held-out frame the teacher's, the student's
/// and the installed segmenter's masks side by side.
fn html(p: &Value, photos: &Path, teacher: &Path, work: &Work, with_installed: bool) -> String {
    use std::fmt::Write as _;
    let mut h = String::from(
        "<!doctype html><meta charset=utf-8><title>freespace adapt</title><style>body{font-family:sans-serif;max-width:1200px;margin:auto}\
         td,th{padding:2px 8px;text-align:right} figure{display:inline-block;margin:4px;width:320px} img{width:100%} .row{white-space:nowrap}</style>\
         <h1>freespace adapt</h1>",
    );
    let d = &p["decision"];
    let _ = write!(h, "<p><b>{}</b></p><p>{}</p>", esc(d["verdict"].as_str().unwrap_or("")), if d["installed"].as_bool() == Some(true) { "Installed." } else { "Kept out (not installed)." });
    let s = &p["scores"];
    let f = |v: &Value| v.as_f64().map_or("—".to_string(), |x| format!("{x:.3}"));
    let _ = write!(h, "<h2>Scores</h2><table><tr><th>model<th>held-out IoU vs teacher ({} frames)", s["held_out"]);
    let gt = s.get("ground_truth");
    if let Some(g) = gt {
        let _ = write!(h, "<th>IoU vs ground truth, all {} frames<th>held-out {}", g["frames"], g["held_out_frames"]);
    }
    h.push_str("</tr>");
    for (k, label) in [("student", "student (candidate)"), ("installed", "installed segmenter"), ("teacher", "teacher")] {
        if k != "teacher" && s.get(k).is_none() {
            continue;
        }
        if k == "teacher" && gt.is_none() {
            continue;
        }
        let _ = write!(h, "<tr><td>{label}<td>{}", if k == "teacher" { "1 (reference)".to_string() } else { f(&s[k]["teacher_iou"]) });
        if let Some(g) = gt {
            let _ = write!(h, "<td>{}<td>{}", f(&g[k]["all"]), f(&g[k]["held_out"]));
        }
        h.push_str("</tr>");
    }
    h.push_str("</table>");
    let _ = write!(
        h,
        "<p>{} frames: {} trained on, {} held out (the last in time). Teacher: {} profile. Recipe: <code>{}</code>. Date {}.</p>",
        p["frames"]["total"],
        p["frames"]["trained_on"].as_array().map_or(0, Vec::len),
        p["frames"]["held_out"].as_array().map_or(0, Vec::len),
        esc(p["teacher"]["profile"].as_str().unwrap_or("")),
        esc(&p["recipe"].to_string()),
        esc(p["date"].as_str().unwrap_or(""))
    );
    h.push_str("<h2>Held-out frames: teacher | student | installed segmenter</h2>");
    let held: Vec<&str> = p["frames"]["held_out"].as_array().map(|v| v.iter().filter_map(Value::as_str).collect()).unwrap_or_default();
    for stem in held.iter().take(24) {
        let Some(photo) = ["png", "jpg", "jpeg"].iter().map(|e| photos.join(format!("{stem}.{e}"))).find(|q| q.exists()) else { continue };
        let _ = write!(h, "<div class=row>");
        let mut cols = vec![("teacher", teacher.to_path_buf()), ("student", work.p("score/student"))];
        if with_installed {
            cols.push(("installed", work.p("score/installed")));
        }
        for (k, dir) in cols {
            let iou = if k == "teacher" { String::new() } else { format!(" (IoU vs teacher {})", f(&s[k]["per_frame"][*stem])) };
            if let Some(uri) = thumb(&photo, &dir.join(format!("{stem}.png"))) {
                let _ = write!(h, "<figure><img src=\"{uri}\"><figcaption>{} {k}{iou}</figcaption></figure>", esc(stem));
            }
        }
        h.push_str("</div>");
    }
    let _ = write!(h, "<h2>Frames trained on</h2><p>{}</p>", esc(&p["frames"]["trained_on"].as_array().map(|v| v.iter().filter_map(Value::as_str).collect::<Vec<_>>().join(", ")).unwrap_or_default()));
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_and_time_split() {
        let mut v = vec!["floor10", "floor2", "floor1", "a"];
        v.sort_by_key(|s| natural_key(s));
        assert_eq!(v, ["a", "floor1", "floor2", "floor10"]);
        let frames: Vec<Frame> = (0..10).map(|i| Frame { stem: format!("f{i}"), photo: PathBuf::new(), order: (0, i) }).collect();
        let (fit, held) = split(&frames, 0.2);
        assert_eq!((fit.len(), held), (8, vec!["f8".to_string(), "f9".to_string()]));
        let (fit, held) = split(&frames[..2], 0.2);
        assert_eq!((fit.len(), held.len()), (1, 1));
    }

    #[test]
    fn utc_date_is_well_formed() {
        let d = utc_now();
        assert_eq!(d.len(), 20, "{d}");
        assert!(d.starts_with("20") && d.ends_with('Z'), "{d}");
    }
}
