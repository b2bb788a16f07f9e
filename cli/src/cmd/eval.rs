//! `freespace eval`: scores predicted masks against ground truth with
//! [`freespace_labeller::eval`] and writes the CSV, the run log (`eval-log.json`, per-image
//! confusion counts that `freespace merge` pools) and the HTML report. Masks may be in local
//! folders or object-store prefixes; `--shard I/N` scores the stems hashing to shard I.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use freespace_batch::runlog;
use freespace_batch::Location;
use freespace_labeller::eval::{evaluate_only, read_stem_list, write_file};
use serde_json::{json, Value};

use super::fleet::{self, Fleet, FleetArgs, Transient, Usage};

/// `freespace eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Predicted masks (`<stem>.png`): a folder or an object-store prefix.
    #[arg(long)]
    pred: String,
    /// Ground-truth masks (`<stem>.png`, 0 = not free, non-zero = free): a folder or prefix.
    #[arg(long)]
    gt: String,
    /// Ignore masks (non-zero = excluded from the metrics), optional per image.
    #[arg(long)]
    ignore: Option<String>,
    /// Per-image CSV (default: <pred>/eval.csv, `eval.<I>-of-<N>.csv` for a shard); the run log
    /// `eval-log.json` (`eval-log.<I>-of-<N>.json`) goes beside it.
    #[arg(long)]
    csv: Option<String>,
    /// HTML report with overlays (local --pred and --gt only).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Photos for the report's overlays (`<stem>.png|jpg`).
    #[arg(long)]
    images: Option<PathBuf>,
    /// Only these stems (a file or object with one stem per line, e.g. a split's val.txt).
    #[arg(long)]
    list: Option<String>,
    #[command(flatten)]
    fleet: FleetArgs,
}

/// `dir/name` split of a file location given as text.
fn split_file(s: &str) -> (String, String) {
    match s.rsplit_once('/') {
        Some((d, n)) if !n.is_empty() => (if d.is_empty() { "/".into() } else { d.into() }, n.into()),
        _ => (".".into(), s.into()),
    }
}

/// The masks `stems` of `loc` as a local folder: itself, or downloaded into `dir`.
fn local_masks(loc: &Location, stems: &[String], have: &std::collections::BTreeSet<String>, dir: PathBuf) -> Result<PathBuf> {
    if let Some(p) = loc.local() {
        return Ok(p.to_path_buf());
    }
    for s in stems {
        let n = format!("{s}.png");
        if have.contains(&n) {
            loc.download(&n, &dir.join(&n)).map_err(|e| Transient(e.to_string()))?;
        }
    }
    Ok(dir)
}

/// Runs `freespace eval`.
pub fn eval(a: EvalArgs) -> Result<()> {
    let t0 = Instant::now();
    let fleet = Fleet::new(&a.fleet, "eval")?;
    let pred = fleet.location(&a.pred)?;
    let gt = fleet.location(&a.gt)?;
    let ignore = a.ignore.as_deref().map(|s| fleet.location(s)).transpose()?;
    for l in [Some(&pred), Some(&gt), ignore.as_ref()].into_iter().flatten() {
        l.check_readable().map_err(Usage::from)?;
    }
    if a.report.is_some() && (pred.is_remote() || gt.is_remote()) {
        return Err(Usage("--report needs local --pred and --gt folders (its overlays point at the mask files)".into()).into());
    }
    let pngs = |l: &Location| -> Result<std::collections::BTreeSet<String>> { Ok(l.list(&["png"]).map_err(Usage::from)?.into_iter().map(|e| e.name).collect()) };
    let (pnames, gnames) = (pngs(&pred)?, pngs(&gt)?);
    let inames = ignore.as_ref().map(pngs).transpose()?.unwrap_or_default();
    let list: Option<Vec<String>> = match &a.list {
        Some(s) if s.contains("://") => {
            let (d, n) = split_file(s);
            let text = fleet.location(&d)?.read(&n).map_err(Usage::from)?;
            Some(String::from_utf8_lossy(&text).lines().map(str::trim).filter(|l| !l.is_empty()).map(str::to_string).collect())
        }
        Some(s) => Some(read_stem_list(Path::new(s))?),
        None => None,
    };
    let universe: Vec<String> = match &list {
        Some(l) => l.clone(),
        None => pnames.iter().chain(&gnames).map(|n| fleet::stem(n).to_string()).collect::<std::collections::BTreeSet<_>>().into_iter().collect(),
    };
    let sharded = fleet.shard.count > 1;
    let mine: Vec<String> = universe.into_iter().filter(|s| fleet.shard.owns(&format!("{s}.png"))).collect();
    let csv_s = a.csv.clone().unwrap_or_else(|| pred.join_display(&fleet.shard.file_name("eval", "csv")));
    let (csv_dir, csv_name) = split_file(&csv_s);
    let csv_loc = fleet.location(&csv_dir)?;
    csv_loc.check_writable(&fleet.shard.suffix()).map_err(Usage::from)?;
    let log_name = fleet.shard.file_name("eval-log", "json");
    let mut log = json!({
        "command": "eval",
        "shard": fleet.shard,
        "inputs": { "pred": pred.display(), "gt": gt.display(), "ignore": ignore.as_ref().map(Location::display), "list": a.list },
        "images": [],
    });
    let e = if sharded && mine.is_empty() {
        None
    } else {
        let p = local_masks(&pred, &mine, &pnames, fleet.dir("pred")?)?;
        let g = local_masks(&gt, &mine, &gnames, fleet.dir("gt")?)?;
        let i = ignore.as_ref().map(|l| local_masks(l, &mine, &inames, fleet.dir("ignore")?)).transpose()?;
        let only = (sharded || list.is_some()).then_some(mine.as_slice());
        Some(evaluate_only(&p, &g, i.as_deref(), only)?)
    };
    if let Some(e) = &e {
        log["images"] = Value::Array(
            e.images
                .iter()
                .map(|r| json!({ "image": r.stem, "status": "scored", "error": null, "confusion": r.confusion, "iou": r.iou, "precision": r.precision, "recall": r.recall }))
                .collect(),
        );
        log["summary"] = json!(e.summary);
        csv_loc.put(&csv_name, e.csv().into_bytes(), true).map_err(|e| Transient(e.to_string()))?;
        if let Some(r) = &a.report {
            let (pl, gl) = (pred.local().unwrap_or(Path::new(".")), gt.local().unwrap_or(Path::new(".")));
            write_file(r, e.html(pl, gl, a.images.as_deref(), 6).as_bytes())?;
            println!("report: {}", r.display());
        }
    }
    let images = log["images"].as_array().cloned().unwrap_or_default();
    log["counts"] = json!(runlog::counts(&images));
    log["wall_s"] = json!(t0.elapsed().as_secs_f64());
    log["finished"] = json!(true);
    fleet::write_log(&csv_loc, &log_name, &log)?;
    match &e {
        Some(e) if sharded => println!("shard {}: {}", fleet.shard, e.summary_text()),
        Some(e) => println!("{}", e.summary_text()),
        None => println!("shard {}: no stem of this shard", fleet.shard),
    }
    if e.is_some() {
        println!("per-image CSV: {}", csv_loc.join_display(&csv_name));
    }
    println!("run log: {}", csv_loc.join_display(&log_name));
    Ok(())
}
