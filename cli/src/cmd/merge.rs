//! `freespace merge`: combines the per-shard run logs of `label`, `predict` and `eval`
//! (`label-log.<I>-of-<N>.json`, …) into one report with [`freespace_batch::runlog::merge`]:
//! counts, failures, per-stage timings and, for `eval`, the mean and pooled IoU of one run over
//! everything. Exit 0 when every shard is there and nothing failed, 1 otherwise, 2 on an error.

use anyhow::Result;
use clap::Args;
use freespace_batch::runlog;
use freespace_batch::{Location, Stores};
use serde_json::Value;

use super::fleet::{Transient, Usage};

/// `freespace merge`.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Run logs: files or object URLs, or folders / prefixes holding them (every
    /// `*-log.json` and `*-log.<I>-of-<N>.json` directly inside).
    #[arg(required = true)]
    logs: Vec<String>,
    /// Write the merged report (JSON) here: a file or an object URL.
    #[arg(long)]
    out: Option<String>,
    /// Print the merged report (JSON) on stdout instead of the summary.
    #[arg(long)]
    json: bool,
}

fn is_run_log(name: &str) -> bool {
    let Some(base) = name.strip_suffix(".json") else { return false };
    base.ends_with("-log")
        || base.rsplit_once('.').is_some_and(|(head, shard)| head.ends_with("-log") && shard.split_once("-of-").is_some_and(|(i, n)| i.parse::<u32>().is_ok() && n.parse::<u32>().is_ok()))
}

/// The logs a location names: itself (a file or object), or the run logs inside it.
fn read_logs(stores: &Stores, s: &str) -> Result<Vec<(String, Value)>> {
    let loc = stores.location(s).map_err(Usage::from)?;
    let names: Vec<String> = match &loc {
        Location::Local(p) if p.is_dir() => loc.list(&["json"]).map_err(Usage::from)?.into_iter().map(|e| e.name).filter(|n| is_run_log(n)).collect(),
        Location::Local(_) => vec![String::new()],
        Location::Remote(_) => {
            let inside: Vec<String> = loc.list(&["json"]).map_err(Usage::from)?.into_iter().map(|e| e.name).filter(|n| is_run_log(n)).collect();
            if inside.is_empty() { vec![String::new()] } else { inside }
        }
    };
    if names.is_empty() {
        return Err(Usage(format!("{s} holds no run log (*-log.json, *-log.<I>-of-<N>.json); pass the shards' output folder or the log files")).into());
    }
    let mut out = Vec::new();
    for n in names {
        let shown = if n.is_empty() { loc.display() } else { loc.join_display(&n) };
        let bytes = loc.read(&n).map_err(|e| Usage(e.to_string()))?;
        let v: Value = serde_json::from_slice(&bytes).map_err(|e| Usage(format!("{shown} is not JSON ({e}); pass the run logs the shards wrote")))?;
        out.push((shown, v));
    }
    Ok(out)
}

/// Runs `freespace merge`; returns whether the run is complete with no failure.
pub fn run(a: MergeArgs) -> Result<bool> {
    let stores = Stores::from_env().map_err(Usage::from)?;
    let mut logs = Vec::new();
    for s in &a.logs {
        logs.extend(read_logs(&stores, s)?);
    }
    let report = runlog::merge(&logs).map_err(|e| Usage(e.to_string()))?;
    if let Some(o) = &a.out {
        let (dir, name) = match o.rsplit_once('/') {
            Some((d, n)) if !n.is_empty() => (if d.is_empty() { "/".to_string() } else { d.to_string() }, n.to_string()),
            _ => (".".to_string(), o.clone()),
        };
        let loc = stores.location(&dir).map_err(Usage::from)?;
        loc.put(&name, serde_json::to_vec_pretty(&report)?, true).map_err(|e| Transient(e.to_string()))?;
    }
    let complete = report["complete"].as_bool().unwrap_or(false);
    let failed = report["failures"].as_array().map_or(0, Vec::len);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let counts: Vec<String> = report["counts"].as_object().into_iter().flatten().map(|(k, v)| format!("{v} {k}")).collect();
        println!(
            "{} logs of `{}`, {} shards of {}{}: {} items ({}), {} done, {} failed",
            logs.len(),
            report["command"].as_str().unwrap_or("?"),
            report["shards"]["present"].as_array().map_or(0, Vec::len),
            report["shards"]["count"],
            if complete { String::new() } else { format!(" (missing: {})", report["shards"]["missing"]) },
            report["items"],
            counts.join(", "),
            report["done"],
            failed
        );
        if let Some(t) = report["timings_ms"].as_object() {
            for (stage, s) in t {
                println!("  {stage}: n {} mean {:.1} p50 {:.1} p95 {:.1} ms", s["n"], s["mean"].as_f64().unwrap_or(0.0), s["p50"].as_f64().unwrap_or(0.0), s["p95"].as_f64().unwrap_or(0.0));
            }
        }
        if let Some(e) = report.get("eval") {
            println!(
                "  eval: {} images: mean IoU {:.3}, pooled IoU {:.3}, mean precision {:.3}, mean recall {:.3}",
                e["n"], e["mean_iou"].as_f64().unwrap_or(0.0), e["pooled_iou"].as_f64().unwrap_or(0.0), e["mean_precision"].as_f64().unwrap_or(0.0), e["mean_recall"].as_f64().unwrap_or(0.0)
            );
        }
        for f in report["failures"].as_array().into_iter().flatten().take(20) {
            eprintln!("failed: {}: {}", f["image"].as_str().unwrap_or("?"), f["error"].as_str().unwrap_or("?"));
        }
    }
    Ok(complete && failed == 0)
}

#[cfg(test)]
mod tests {
    #[test]
    fn run_log_names() {
        for ok in ["label-log.json", "label-log.0-of-4.json", "eval-log.12-of-16.json", "predict-log.json"] {
            assert!(super::is_run_log(ok), "{ok}");
        }
        for no in ["label-log.x-of-4.json", "eval.json", "scene.png", "label-log.json.part"] {
            assert!(!super::is_run_log(no), "{no}");
        }
    }
}
