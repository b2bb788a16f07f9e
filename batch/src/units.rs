//! Whole-file work units (robot logs: ROS 1 bags, MCAP files) of `positives`, `annotate` and
//! `predict`: listed from local paths or object-store prefixes ([`list_units`]), picked by the
//! shard (a log is one unit; the key is its file name), brought to a local path one at a time
//! ([`fetch`]: a local file is read where it is, an object is streamed into the scratch folder,
//! never held in memory, and removed after its unit), processed by the command into a staging
//! folder, and published create-only into the output ([`run_units`]), with the shard's run log
//! `<command>-log[.<I>-of-<N>].json` written after every unit so that a killed shard rerun
//! redoes at most the unit it was on.
//!
//! **Cost of a remote log**: disk of the whole log in the scratch folder while its unit runs
//! (one log at a time, removed right after), plus its staged outputs; memory of one HTTP body
//! chunk of the download on top of the command's own (the readers stream the local file chunk by
//! chunk).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{json, Value};
use thiserror::Error;

use crate::runlog;
use crate::scratch::{self, Scratch, TempGuard};
use crate::shard::ShardSpec;
use crate::store::{Location, StoreError, Written};

/// One input file: a robot log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unit {
    /// Which input (of the command's list) it came from.
    pub input: usize,
    /// Its file name (the shard key).
    pub name: String,
    /// Its URL or path, as the run log names it.
    pub source: String,
    /// Its position among every unit of every shard (inputs in order, each listing sorted): the
    /// same in every shard, so names derived from it do not depend on the shard count.
    pub index: usize,
    /// Bytes (0 when unknown).
    pub size: u64,
}

/// Lists the units of `inputs`: a local file is itself; a local folder or an object-store
/// prefix gives its direct children whose extension is one of `exts` (a rosbag2 folder gives
/// its `.mcap` files), sorted by name. Inputs keep their order.
pub fn list_units(inputs: &[Location], exts: &[&str]) -> Result<Vec<Unit>, StoreError> {
    let mut out = Vec::new();
    for (k, loc) in inputs.iter().enumerate() {
        match loc {
            Location::Local(p) if p.is_file() => {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let size = std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
                out.push(Unit { input: k, name, source: p.display().to_string(), index: 0, size });
            }
            _ => {
                let entries = loc.list(exts)?;
                if entries.is_empty() {
                    return Err(StoreError::Other {
                        url: loc.display(),
                        detail: format!("holds no .{} file (a folder or prefix lists its direct children)", exts.join(" or .")),
                    });
                }
                for e in entries {
                    out.push(Unit { input: k, source: loc.join_display(&e.name), name: e.name, index: 0, size: e.size });
                }
            }
        }
    }
    for (i, u) in out.iter_mut().enumerate() {
        u.index = i;
    }
    Ok(out)
}

/// A unit's file at a local path; a downloaded copy is removed when this is dropped.
#[derive(Debug)]
pub struct Fetched {
    /// The local file (named as the unit, so readers see the same file stem).
    pub path: PathBuf,
    /// Seconds spent downloading (0 for a local file).
    pub download_s: f64,
    _guard: Option<TempGuard>,
}

/// Brings `unit` to a local path: a local input as it is, an object streamed into
/// `scratch/unit-<index>/<name>` (memory: one HTTP body chunk; disk: the object).
pub fn fetch(inputs: &[Location], unit: &Unit, scratch: &Scratch) -> Result<Fetched, StoreError> {
    match &inputs[unit.input] {
        Location::Local(p) if p.is_file() => Ok(Fetched { path: p.clone(), download_s: 0.0, _guard: None }),
        Location::Local(p) => Ok(Fetched { path: p.join(&unit.name), download_s: 0.0, _guard: None }),
        loc @ Location::Remote(_) => {
            let t = Instant::now();
            let dir = scratch
                .dir(&format!("unit-{}", unit.index))
                .map_err(|e| StoreError::Other { url: scratch.path().display().to_string(), detail: format!("scratch folder: {e}") })?;
            let guard = TempGuard::new(dir.clone());
            let path = dir.join(&unit.name);
            loc.download(&unit.name, &path)?;
            Ok(Fetched { path, download_s: t.elapsed().as_secs_f64(), _guard: Some(guard) })
        }
    }
}

/// Where a run stages its outputs before publishing them: a hidden
/// `.freespace-tmp-<I>-of-<N>-<pid>@<host>` folder in a local output folder (the same file
/// system, so publishing is a hard link), or a folder in the scratch folder for an object store.
/// Stale staging folders and `.part` files of this host's killed runs are removed first (see
/// [`scratch::sweep`]); the returned notes say what was found.
pub fn stage_dir(out: &Location, scratch: &Scratch, shard: ShardSpec, tag: &str) -> Result<(TempGuard, Vec<String>), StoreError> {
    let err = |p: &Path, e: std::io::Error| StoreError::Other { url: p.display().to_string(), detail: format!("cannot create a staging folder ({e})") };
    match out.local() {
        Some(p) => {
            std::fs::create_dir_all(p).map_err(|e| err(p, e))?;
            let notes = scratch::sweep(p, &[".freespace-tmp-", "."]).notes();
            let d = p.join(format!(".freespace-tmp-{}-{}", shard.suffix(), scratch::owner()));
            let guard = TempGuard::new(d.clone());
            if d.exists() {
                std::fs::remove_dir_all(&d).map_err(|e| err(&d, e))?;
            }
            std::fs::create_dir(&d).map_err(|e| err(&d, e))?;
            Ok((guard, notes))
        }
        None => {
            let d = scratch.dir(&format!("stage-{tag}")).map_err(|e| err(scratch.path(), e))?;
            Ok((TempGuard::new(d), Vec::new()))
        }
    }
}

/// What a command's work on one unit produced.
#[derive(Debug, Default)]
pub struct Done {
    /// Fields of the unit's run-log entry (counts, timings as `timings: {stage_ms: …}`), merged
    /// over `{image, status, error}`.
    pub entry: Value,
    /// Outputs staged locally: (name below the output, staged file), published create-only in
    /// this order; put the one whose presence marks the unit done last.
    pub files: Vec<(String, PathBuf)>,
    /// The input was bad (a log broken halfway): the unit is `failed` (exit 1), its outputs
    /// are still published.
    pub error: Option<String>,
}

/// Why a unit run stopped before its end.
#[derive(Debug, Error)]
pub enum UnitError {
    /// A problem every unit would hit (arguments, models): exit 2.
    #[error("{0}")]
    Usage(String),
    /// Storage failed mid-run after its retries (a rerun resumes): exit 3.
    #[error("{0}; rerun the shard to resume")]
    Transient(String),
}

/// A command's outcome on one unit, from its work function.
pub type Work<'a> = dyn FnMut(&Unit, &Fetched, &Path) -> Result<Done, WorkError> + 'a;

/// A unit's failure: its own (bad input, the run goes on) or the whole run's.
#[derive(Debug)]
pub enum WorkError {
    /// This unit's input is bad: reported, counted, skipped (exit 1 at the end).
    Item(String),
    /// Every unit would fail the same way: stop now (exit 2).
    Usage(String),
}

/// One command's units over one output.
pub struct UnitRun<'a> {
    /// `positives`, `annotate`, … (the run log's `command` and name).
    pub command: &'a str,
    /// This process's shard.
    pub shard: ShardSpec,
    /// The inputs (units refer to them by index).
    pub inputs: &'a [Location],
    /// The output folder or prefix.
    pub out: &'a Location,
    /// Scratch for downloads and staged outputs.
    pub scratch: &'a Scratch,
    /// Extra fields of the run log (the command's configuration).
    pub header: Value,
    /// Redo units whose outputs exist (outputs are then replaced).
    pub force: bool,
}

/// What [`run_units`] did.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Every entry of the shard's run log (this run's and the kept ones), by source.
    pub entries: BTreeMap<String, Value>,
    /// Units worked on now.
    pub ran: usize,
    /// Units skipped (outputs existed).
    pub skipped: usize,
    /// Units failed (bad input).
    pub failed: usize,
    /// The run log's URL or path.
    pub log: String,
    /// Notes for the user (stale temporaries in the output removed, …).
    pub notes: Vec<String>,
}

impl UnitRun<'_> {
    /// The run log's name: `<command>-log.json`, `<command>-log.<I>-of-<N>.json` for a shard.
    pub fn log_name(&self) -> String {
        self.shard.file_name(&format!("{}-log", self.command), "json")
    }

    fn write_log(&self, entries: &BTreeMap<String, Value>, t0: Instant, finished: bool) -> Result<(), UnitError> {
        let images: Vec<Value> = entries.values().cloned().collect();
        let mut log = if self.header.is_object() { self.header.clone() } else { json!({}) };
        log["command"] = json!(self.command);
        log["shard"] = json!(self.shard);
        log["inputs"] = json!(self.inputs.iter().map(Location::display).collect::<Vec<_>>());
        log["output"] = json!(self.out.display());
        log["counts"] = json!(runlog::counts(&images));
        log["wall_s"] = json!(t0.elapsed().as_secs_f64());
        log["finished"] = json!(finished);
        log["images"] = Value::Array(images);
        let name = self.log_name();
        let bytes = serde_json::to_vec_pretty(&log).map_err(|e| UnitError::Transient(format!("run log: {e}")))?;
        self.out
            .put(&name, bytes, true)
            .map(|_| ())
            .map_err(|e| UnitError::Transient(format!("writing the run log {}: {e}", self.out.join_display(&name))))
    }
}

/// Runs `work` on this shard's `units` (the caller lists every unit; this picks the shard's):
/// a unit whose `marker(unit)` output exists is skipped (its previous log entry kept) unless
/// `force`; every other is fetched, worked on into a fresh staging folder and its files
/// published create-only; the run log is written after each unit and at the end
/// (`"finished": true`). Every check a command makes before any work (outputs writable, inputs
/// listable) is its own, before this.
pub fn run_units(run: &UnitRun<'_>, units: &[Unit], marker: &dyn Fn(&Unit) -> String, work: &mut Work<'_>) -> Result<Outcome, UnitError> {
    let t0 = Instant::now();
    let mine: Vec<&Unit> = units.iter().filter(|u| run.shard.owns(&u.name)).collect();
    // The output's names, recursively enough for markers one folder down ("logs/x.json").
    let mut existing: BTreeSet<String> = run.out.names().map_err(|e| UnitError::Usage(e.to_string()))?;
    let subdirs: BTreeSet<String> = mine.iter().filter_map(|u| marker(u).rsplit_once('/').map(|(d, _)| d.to_string())).collect();
    for d in subdirs {
        let sub = match run.out {
            Location::Local(p) => Location::Local(p.join(&d)),
            Location::Remote(_) => run.out.child(&d),
        };
        if let Ok(names) = sub.names() {
            existing.extend(names.into_iter().map(|n| format!("{d}/{n}")));
        }
    }
    let previous: BTreeMap<String, Value> = run
        .out
        .read(&run.log_name())
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        .and_then(|v| v["images"].as_array().cloned())
        .into_iter()
        .flatten()
        .filter(|e| e["status"].as_str().is_some_and(|s| runlog::DONE.contains(&s) && s != "skipped"))
        .filter_map(|e| Some((e["image"].as_str()?.to_string(), e)))
        .collect();
    let (stage, notes) = stage_dir(run.out, run.scratch, run.shard, run.command).map_err(|e| UnitError::Usage(e.to_string()))?;
    let mut entries = BTreeMap::new();
    let (mut ran, mut skipped, mut failed) = (0, 0, 0);
    for u in mine {
        if !run.force && existing.contains(&marker(u)) {
            let e = previous.get(&u.source).cloned().unwrap_or_else(|| json!({ "image": u.source, "status": "skipped", "error": null }));
            entries.insert(u.source.clone(), e);
            skipped += 1;
            continue;
        }
        let mut entry = json!({ "image": u.source, "status": "failed", "error": null, "bytes": u.size });
        let fetched = match fetch(run.inputs, u, run.scratch) {
            Ok(f) => f,
            Err(e) if e.is_transient() => return Err(UnitError::Transient(e.to_string())),
            Err(e) => {
                entry["error"] = json!(format!("reading {}: {e}", u.source));
                entries.insert(u.source.clone(), entry);
                failed += 1;
                run.write_log(&entries, t0, false)?;
                continue;
            }
        };
        let unit_stage = stage.path().join(format!("unit-{}", u.index));
        if unit_stage.exists() {
            let _ = std::fs::remove_dir_all(&unit_stage);
        }
        std::fs::create_dir(&unit_stage).map_err(|e| UnitError::Transient(format!("{}: {e}", unit_stage.display())))?;
        let t = Instant::now();
        let r = work(u, &fetched, &unit_stage);
        let work_ms = t.elapsed().as_secs_f64() * 1e3;
        let download_ms = fetched.download_s * 1e3;
        drop(fetched);
        match r {
            Err(WorkError::Usage(e)) => return Err(UnitError::Usage(e)),
            Err(WorkError::Item(e)) => {
                entry["error"] = json!(e);
                failed += 1;
            }
            Ok(done) => {
                if let Some(o) = done.entry.as_object() {
                    for (k, v) in o {
                        entry[k] = v.clone();
                    }
                }
                let mut timings = entry["timings"].as_object().cloned().unwrap_or_default();
                timings.insert("download_ms".into(), json!(download_ms));
                timings.insert("work_ms".into(), json!(work_ms));
                entry["timings"] = Value::Object(timings);
                let mut kept = 0;
                for (name, file) in &done.files {
                    match run.out.put_file(name, file, run.force) {
                        Ok(Written::Created) => {}
                        Ok(Written::Existed) => kept += 1,
                        Err(e) => {
                            let _ = std::fs::remove_dir_all(&unit_stage);
                            return Err(UnitError::Transient(format!("writing {}: {e}", run.out.join_display(name))));
                        }
                    }
                    let _ = std::fs::remove_file(file);
                }
                if kept > 0 {
                    entry["note"] = json!(format!("{kept} outputs existed (another try wrote them first); kept them"));
                }
                entry["outputs"] = json!(done.files.len());
                match done.error {
                    Some(e) => {
                        entry["error"] = json!(e);
                        failed += 1;
                    }
                    None => {
                        // The work names its status (`picked`, `annotated`); `done` otherwise.
                        if done.entry["status"].as_str().is_none() {
                            entry["status"] = json!("done");
                        }
                        ran += 1;
                    }
                }
            }
        }
        let _ = std::fs::remove_dir_all(&unit_stage);
        entries.insert(u.source.clone(), entry);
        run.write_log(&entries, t0, false)?;
    }
    drop(stage);
    run.write_log(&entries, t0, true)?;
    Ok(Outcome { entries, ran, skipped, failed, log: run.out.join_display(&run.log_name()), notes })
}
