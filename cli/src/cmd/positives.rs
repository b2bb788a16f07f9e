//! `freespace positives`: the robot-log frame picker of `freespace_logs` over local logs or
//! object-store prefixes, one log at a time as a shard unit ([`freespace_batch::units`]): each
//! log of this shard is read where it is (local) or streamed into the scratch folder (object
//! store), scanned by the paper's rules, and its outputs published create-only:
//! `positives/<NN>-<log stem>-<frame>.png` (`NN`: the log's position among all logs of every
//! shard, so names do not depend on the shard count), `logs/<NN>-<log stem>.csv` and `.json`
//! (the log's manifest; the `.json` marks the log done, so a rerun skips it), then the shard's
//! `manifest[.<I>-of-<N>].csv/json`, `summary[.<I>-of-<N>].json/txt` over its logs and the run
//! log `positives-log[.<I>-of-<N>].json` that `freespace merge` combines.
//! Exit codes as `label`'s: 0; 1 a log was broken (its frames before the break are kept);
//! 2 a usage error before any work; 3 storage failed mid-run.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use freespace_batch::units::{self, Done, Fetched, Unit, UnitError, UnitRun, WorkError};
use freespace_batch::Location;
use freespace_logs::cli::RuleArgs;
use freespace_logs::{
    describe_topics, list_topics, manifest_csv, scan, suggest_topics, DirSink, FrameRecord, FrameSink, NullSink, PositivesConfig, Progress,
    Report,
};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};

use super::fleet::{Fleet, FleetArgs, Transient, Usage};

/// `freespace positives`.
#[derive(Debug, Args)]
pub struct PositivesArgs {
    /// Logs: ROS 1 .bag (v2.0), .mcap, rosbag2 folders with .mcap files, or object-store
    /// prefixes / objects (s3://, gs://, az://, http(s):// objects; a prefix's direct .bag and
    /// .mcap children). A log is one shard unit.
    #[arg(required = true)]
    logs: Vec<String>,
    /// Output folder or object-store prefix (positives/*.png, logs/*.csv|json per log,
    /// manifest.csv/json, summary.json/txt, positives-log.json; `.<I>-of-<N>` names per shard).
    #[arg(long)]
    out: Option<String>,
    /// The topics and the rules.
    #[command(flatten)]
    rules: RuleArgs,
    /// Use the suggested topic for every role not given.
    #[arg(long)]
    auto: bool,
    /// Label only: write the manifests, no images.
    #[arg(long)]
    dry_run: bool,
    /// Redo logs whose outputs exist (default: skip them).
    #[arg(long)]
    force: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    #[command(flatten)]
    fleet: FleetArgs,
}

/// A [`DirSink`] whose image names carry the log's position among every shard's logs (a scan
/// of one log would number it 0).
struct Renumbered {
    inner: DirSink,
    index: usize,
    name: PathBuf,
}

impl FrameSink for Renumbered {
    fn positive(&mut self, frame: &FrameRecord, image: &image::DynamicImage) -> freespace_logs::error::Result<Option<String>> {
        let mut f = frame.clone();
        f.file_index = self.index;
        f.log = self.name.clone();
        self.inner.positive(&f, image)
    }
}

/// `<NN>-<log stem>`: the per-log manifests' stem (the images' prefix: the log's file stem
/// with characters other than `[A-Za-z0-9_-]` as `_`).
fn log_stem(u: &Unit) -> String {
    let stem = Path::new(&u.name).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let stem: String = stem.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect();
    format!("{:02}-{stem}", u.index)
}

/// The progress bar of one log's scan (only on a terminal).
fn bar(quiet: bool) -> ProgressBar {
    let b = if !quiet && std::io::stderr().is_terminal() { ProgressBar::new(0) } else { ProgressBar::hidden() };
    b.set_style(ProgressStyle::with_template("{prefix} {bar:30} {bytes}/{total_bytes} {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    b
}

/// Scans one local log as unit `u` (its records name the log by its URL or path).
fn scan_one(u: &Unit, path: &Path, cfg: &PositivesConfig, sink: &mut dyn FrameSink, bar: &ProgressBar) -> freespace_logs::error::Result<Report> {
    bar.set_prefix(u.name.clone());
    let mut progress = |p: &Progress<'_>| {
        bar.set_length(p.bytes_total);
        bar.set_position(p.bytes_done);
        bar.set_message(format!("{} frames, {} positive", p.frames, p.positives));
    };
    let mut r = scan(&[path.to_path_buf()], cfg, sink, &mut progress)?;
    let source = PathBuf::from(&u.source);
    for f in &mut r.files {
        f.path = source.clone();
    }
    for f in &mut r.frames {
        f.file_index = u.index;
        f.log = source.clone();
    }
    Ok(r)
}

/// Sums the per-log summaries (JSON, as `summary.json` has them) of a shard's logs.
fn sum_summaries(parts: &[Value]) -> Value {
    let mut total = serde_json::Map::new();
    for p in parts {
        for (k, v) in p.as_object().into_iter().flatten() {
            match (v, total.get_mut(k)) {
                (Value::Object(m), Some(Value::Object(t))) => {
                    for (rk, rv) in m {
                        let n = t.get(rk).and_then(Value::as_u64).unwrap_or(0) + rv.as_u64().unwrap_or(0);
                        t.insert(rk.clone(), json!(n));
                    }
                }
                (Value::Number(n), Some(t)) => {
                    *t = match (n.as_u64(), t.as_u64()) {
                        (Some(a), Some(b)) => json!(a + b),
                        _ => json!(n.as_f64().unwrap_or(0.0) + t.as_f64().unwrap_or(0.0)),
                    }
                }
                (_, None) => {
                    total.insert(k.clone(), v.clone());
                }
                _ => {}
            }
        }
    }
    Value::Object(total)
}

/// `summary.txt` of a shard from its combined summary and per-log reports.
fn summary_text(summary: &Value, files: &[Value]) -> String {
    let g = |k: &str| summary[k].as_u64().unwrap_or(0);
    let mut t = format!("{} frames: {} positive, {} unlabelled; {} images written\n", g("frames"), g("positives"), g("unlabelled"), g("images_written"));
    if let Some(m) = summary["failed_by_rule"].as_object().filter(|m| !m.is_empty()) {
        let parts: Vec<String> = m.iter().map(|(k, v)| format!("{k} {v}")).collect();
        t += &format!("unlabelled by first failing rule: {}\n", parts.join(", "));
    }
    for f in files {
        let topic = |r: &str| f["topics"][r][0].as_str().unwrap_or("-").to_string();
        t += &format!(
            "{}: image {}, wheel {}, laser {}; {} messages, {} undecodable\n",
            f["path"].as_str().unwrap_or("?"),
            topic("image"),
            topic("wheel"),
            topic("laser"),
            f["messages"],
            f["decode_errors"]
        );
        if let Some(e) = f["error"].as_str() {
            t += &format!("  BROKEN: {e} (frames before the break are kept)\n");
        }
    }
    let (mb, s) = (g("bytes") as f64 / 1e6, summary["seconds"].as_f64().unwrap_or(0.0));
    t += &format!("read {mb:.1} MB in {s:.2} s ({:.1} MB/s)\n", if s > 0.0 { mb / s } else { 0.0 });
    t
}

/// Lists each log's topics and the suggested flags (no topic given).
fn list(fleet: &Fleet, inputs: &[Location], all: &[Unit]) -> Result<()> {
    for u in all.iter().filter(|u| fleet.shard.owns(&u.name)) {
        let f = units::fetch(inputs, u, &fleet.scratch).map_err(Usage::from)?;
        let l = list_topics(&f.path).map_err(|e| Usage(e.to_string().replace(&f.path.display().to_string(), &u.source)))?;
        println!("{} ({:?}):", u.source, l.format);
        for t in &l.topics {
            let n = t.count.map(|n| n.to_string()).unwrap_or("?".into());
            println!("  {:<45} {:<32} {:>8} msgs", t.topic, t.msg_type, n);
        }
        if let Some(e) = &l.error {
            println!("  (listing stopped early: {e})");
        }
        let s = suggest_topics(&l.topics);
        let first = |v: &[String], none: &str| v.first().cloned().unwrap_or(none.into());
        println!("suggested:");
        println!("  --image-topic {}", first(&s.image, "<none of Image/CompressedImage>"));
        println!("  --wheel-topic {}", first(&s.wheel, "<none of JointState/Odometry>"));
        println!("  --laser-topic {}", first(&s.laser, "<none of LaserScan>"));
        if s.image.is_empty() || s.wheel.is_empty() || s.laser.is_empty() {
            println!("  topics present: {}", describe_topics(&l.topics));
        }
    }
    Ok(())
}

/// Runs `freespace positives`; returns whether every log was read to its end.
pub fn run(a: PositivesArgs) -> Result<bool> {
    let fleet = Fleet::new(&a.fleet, "positives")?;
    let (inputs, all) = fleet.log_units(&a.logs)?;
    let no_topics = a.rules.image_topic.is_none() && a.rules.wheel_topic.is_none() && a.rules.laser_topic.is_none() && !a.auto;
    if no_topics || a.out.is_none() && !a.dry_run {
        list(&fleet, &inputs, &all)?;
        if !no_topics {
            return Err(Usage("--out DIR is required to extract (or --dry-run)".into()).into());
        }
        return Ok(true);
    }
    let cfg = a.rules.config().map_err(|e| Usage(e.to_string()))?;
    cfg.validate().map_err(|e| Usage(e.to_string()))?;
    let bar = bar(a.quiet);
    let Some(out_s) = &a.out else {
        // A dry run without an output: the summary only.
        let mut ok = true;
        for u in all.iter().filter(|u| fleet.shard.owns(&u.name)) {
            let f = units::fetch(&inputs, u, &fleet.scratch).map_err(|e| Transient(e.to_string()))?;
            let r = scan_one(u, &f.path, &cfg, &mut NullSink, &bar).map_err(|e| Usage(e.to_string()))?;
            bar.finish_and_clear();
            print!("{}", freespace_logs::summary_text(&r));
            ok &= r.first_error().is_none();
        }
        return Ok(ok);
    };
    let out = fleet.location(out_s)?;
    out.check_writable(&fleet.shard.suffix()).map_err(Usage::from)?;
    let run = UnitRun {
        command: "positives",
        shard: fleet.shard,
        inputs: &inputs,
        out: &out,
        scratch: &fleet.scratch,
        header: json!({ "config": cfg, "dry_run": a.dry_run }),
        force: a.force,
    };
    let marker = |u: &Unit| format!("logs/{}.json", log_stem(u));
    let mut work = |u: &Unit, f: &Fetched, stage: &Path| -> Result<Done, WorkError> {
        let mut sink: Box<dyn FrameSink> = if a.dry_run {
            Box::new(NullSink)
        } else {
            Box::new(Renumbered { inner: DirSink::new(stage).map_err(|e| WorkError::Usage(e.to_string()))?, index: u.index, name: PathBuf::from(&u.name) })
        };
        let r = scan_one(u, &f.path, &cfg, sink.as_mut(), &bar).map_err(|e| WorkError::Item(e.to_string().replace(&f.path.display().to_string(), &u.source)))?;
        bar.finish_and_clear();
        let mut files: Vec<(String, PathBuf)> = Vec::new();
        let img_dir = stage.join(freespace_logs::output::IMAGES_DIR);
        let mut imgs: Vec<PathBuf> = std::fs::read_dir(&img_dir).into_iter().flatten().flatten().map(|e| e.path()).collect();
        imgs.sort();
        for p in imgs {
            let n = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            files.push((format!("{}/{n}", freespace_logs::output::IMAGES_DIR), p));
        }
        let stem = log_stem(u);
        let (csv, js) = (stage.join(format!("{stem}.csv")), stage.join(format!("{stem}.json")));
        let bytes = serde_json::to_vec_pretty(&r).map_err(|e| WorkError::Item(e.to_string()))?;
        std::fs::write(&csv, manifest_csv(&r)).and_then(|_| std::fs::write(&js, bytes)).map_err(|e| WorkError::Usage(format!("{}: {e}", stage.display())))?;
        files.push((format!("logs/{stem}.csv"), csv));
        files.push((format!("logs/{stem}.json"), js));
        let s = &r.summary;
        Ok(Done {
            entry: json!({ "status": "picked", "frames": s.frames, "positives": s.positives, "images_written": s.images_written, "timings": { "scan_ms": s.seconds * 1e3 } }),
            files,
            error: r.first_error().map(|e| e.to_string().replace(&f.path.display().to_string(), &u.source)),
        })
    };
    let o = units::run_units(&run, &all, &marker, &mut work).map_err(|e| match e {
        UnitError::Usage(m) => anyhow::Error::from(Usage(m)),
        e @ UnitError::Transient(_) => Transient(e.to_string()).into(),
    })?;
    for n in &o.notes {
        eprintln!("note: {}: {n}", out.display());
    }
    // The shard's combined manifest and summary, from its logs' manifests (this run's and the
    // earlier runs' of the logs it skipped).
    // The header as `manifest_csv` writes it (a shard without logs gets the header alone).
    let mut csv = manifest_csv(&Report { config: cfg.clone(), files: Vec::new(), summary: Default::default(), frames: Vec::new() });
    let (mut files, mut frames, mut summaries) = (Vec::new(), Vec::new(), Vec::new());
    for u in all.iter().filter(|u| fleet.shard.owns(&u.name)) {
        let stem = log_stem(u);
        let (Ok(c), Ok(j)) = (out.read(&format!("logs/{stem}.csv")), out.read(&format!("logs/{stem}.json"))) else { continue };
        let c = String::from_utf8_lossy(&c).into_owned();
        csv += c.split_once('\n').map_or("", |(_, rows)| rows);
        let v: Value = serde_json::from_slice(&j).unwrap_or(Value::Null);
        files.extend(v["files"].as_array().cloned().unwrap_or_default());
        frames.extend(v["frames"].as_array().cloned().unwrap_or_default());
        summaries.push(v["summary"].clone());
    }
    let summary = sum_summaries(&summaries);
    let manifest = json!({ "config": cfg, "files": files, "summary": summary, "frames": frames });
    let summary_json = json!({ "config": cfg, "files": files, "summary": summary });
    let text = summary_text(&summary, &files);
    let sh = fleet.shard;
    for (name, bytes) in [
        (sh.file_name("manifest", "csv"), csv.into_bytes()),
        (sh.file_name("manifest", "json"), serde_json::to_vec_pretty(&manifest)?),
        (sh.file_name("summary", "json"), serde_json::to_vec_pretty(&summary_json)?),
        (sh.file_name("summary", "txt"), text.clone().into_bytes()),
    ] {
        out.put(&name, bytes, true).map_err(|e| Transient(format!("writing {}: {e}; rerun the shard to resume", out.join_display(&name))))?;
    }
    print!("{text}");
    let shard = if sh.count > 1 { format!("shard {sh}: ") } else { String::new() };
    println!("{shard}{} logs scanned, {} skipped (outputs existed), {} failed; log: {}", o.ran, o.skipped, o.failed, o.log);
    for e in o.entries.values().filter(|e| e["status"] == "failed") {
        eprintln!("error: {}: {}", e["image"].as_str().unwrap_or("?"), e["error"].as_str().unwrap_or("?"));
    }
    Ok(o.failed == 0)
}
