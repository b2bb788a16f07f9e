//! Per-shard run logs and their merge. Every batch command writes one JSON log per shard
//! (`label-log.<I>-of-<N>.json`, `label-log.json` for an unsharded run) with at least
//! `command`, `shard` (`{index, count}`), `counts` (per status) and `images`: one entry per
//! item with its `image` (the input as a URL or path), `status` and `error`, plus the command's
//! own fields (`timings`, `confusion`, …). [`merge`] combines the logs of one run's shards into
//! one report: counts, failures, per-stage timings and, for `eval`, the mean and pooled IoU
//! computed exactly as one run over everything.

use std::collections::{BTreeMap, BTreeSet};

use freespace_core::metrics::{summarize, Confusion};
use serde_json::{json, Map, Value};
use thiserror::Error;

use crate::shard::ShardSpec;

/// Statuses that mean the item's outputs exist (done now, or done by an earlier try).
pub const DONE: &[&str] = &["labelled", "predicted", "scored", "picked", "annotated", "done", "skipped"];

/// Logs that cannot be merged; each names the file and the fix.
#[derive(Debug, Error, PartialEq)]
pub enum MergeError {
    /// Nothing to merge.
    #[error("no run logs given; pass the shards' label-log.<I>-of-<N>.json files (or the folder holding them)")]
    Empty,
    /// Not a run log.
    #[error("{0} is not a freespace run log (no \"images\" array); pass the label-log / predict-log / eval-log files the shards wrote")]
    NotALog(String),
    /// Logs of different commands.
    #[error("{a} is a `{ca}` log but {b} is a `{cb}` log; merge the logs of one command at a time")]
    Commands {
        /// First file.
        a: String,
        /// Its command.
        ca: String,
        /// Other file.
        b: String,
        /// Its command.
        cb: String,
    },
    /// Logs of different shard counts.
    #[error("{a} is shard {sa} but {b} is shard {sb}; merge the logs of one run (one shard count) at a time")]
    Counts {
        /// First file.
        a: String,
        /// Its shard.
        sa: String,
        /// Other file.
        b: String,
        /// Its shard.
        sb: String,
    },
}

fn shard_of_log(v: &Value) -> ShardSpec {
    let g = |k: &str| v["shard"][k].as_u64().and_then(|x| u32::try_from(x).ok());
    match (g("index"), g("count")) {
        (Some(index), Some(count)) if index < count => ShardSpec { index, count },
        _ => ShardSpec::ALL,
    }
}

/// Counts of each `status` among `images`.
pub fn counts(images: &[Value]) -> BTreeMap<String, usize> {
    let mut c = BTreeMap::new();
    for i in images {
        *c.entry(i["status"].as_str().unwrap_or("unknown").to_string()).or_insert(0) += 1;
    }
    c
}

/// Statistics of one timing: n, mean, median, 95th percentile, total (ms).
fn stats(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let q = |p: f64| v[((n as f64 - 1.0) * p).round() as usize];
    json!({ "n": n, "mean": v.iter().sum::<f64>() / n as f64, "p50": q(0.5), "p95": q(0.95), "total": v.iter().sum::<f64>() })
}

/// Per-stage timings over the items that ran: every number in an item's `timings` object and
/// every item field ending in `_ms`.
pub fn timings(images: &[Value]) -> Value {
    let mut per: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for i in images {
        if let Some(t) = i["timings"].as_object() {
            for (k, x) in t {
                if let Some(x) = x.as_f64() {
                    per.entry(k.clone()).or_default().push(x);
                }
            }
        }
        if let Some(o) = i.as_object() {
            for (k, x) in o {
                if let (true, Some(x)) = (k.ends_with("_ms"), x.as_f64()) {
                    per.entry(k.clone()).or_default().push(x);
                }
            }
        }
    }
    Value::Object(per.into_iter().map(|(k, v)| (k, stats(v))).collect())
}

/// The eval summary (mean and pooled scores) over every item with a `confusion`, in key order
/// as one `freespace eval` run sums them; `None` when no item has one.
pub fn eval_summary(images: &[Value]) -> Option<Value> {
    let mut c: Vec<(String, Confusion)> = images
        .iter()
        .filter_map(|i| Some((i["image"].as_str()?.to_string(), serde_json::from_value(i["confusion"].clone()).ok()?)))
        .collect();
    if c.is_empty() {
        return None;
    }
    c.sort_by(|a, b| a.0.cmp(&b.0));
    let s = summarize(&c.iter().map(|x| x.1).collect::<Vec<_>>());
    let mut v = serde_json::to_value(&s).ok()?;
    if let Some(o) = v.as_object_mut() {
        o.insert("pooled_iou".into(), json!(s.pooled.iou()));
    }
    Some(v)
}

/// Combines the run logs `(name, log)` of one command's shards. Items are keyed by `image`; an
/// item in two logs (a rerun after a change of inputs) counts once, its entry that did the work
/// kept, and is listed under `duplicates`. `complete` says whether every shard `0..N` is there
/// and finished (`shards.unfinished`: shards whose logs all say `"finished": false`, i.e. killed
/// or still running).
pub fn merge(logs: &[(String, Value)]) -> Result<Value, MergeError> {
    let first = logs.first().ok_or(MergeError::Empty)?;
    for (name, v) in logs {
        if !v["images"].is_array() {
            return Err(MergeError::NotALog(name.clone()));
        }
        let (ca, cb) = (first.1["command"].as_str().unwrap_or("label"), v["command"].as_str().unwrap_or("label"));
        if ca != cb {
            return Err(MergeError::Commands { a: first.0.clone(), ca: ca.into(), b: name.clone(), cb: cb.into() });
        }
        let (sa, sb) = (shard_of_log(&first.1), shard_of_log(v));
        if sa.count != sb.count {
            return Err(MergeError::Counts { a: first.0.clone(), sa: sa.to_string(), b: name.clone(), sb: sb.to_string() });
        }
    }
    let count = shard_of_log(&first.1).count;
    let present: BTreeSet<u32> = logs.iter().map(|(_, v)| shard_of_log(v).index).collect();
    let missing: Vec<u32> = (0..count).filter(|i| !present.contains(i)).collect();
    // A shard whose every log says `"finished": false` was killed or is still running: its
    // items so far count, but the run is not complete (a log without the field is taken as
    // finished: older logs, and eval's, which are written once at the end).
    let finished: BTreeSet<u32> =
        logs.iter().filter(|(_, v)| v["finished"].as_bool() != Some(false)).map(|(_, v)| shard_of_log(v).index).collect();
    let unfinished: Vec<u32> = present.iter().copied().filter(|i| !finished.contains(i)).collect();
    let mut by_key: BTreeMap<String, Value> = BTreeMap::new();
    let mut duplicates = BTreeSet::new();
    for (_, v) in logs {
        for item in v["images"].as_array().into_iter().flatten() {
            let key = item["image"].as_str().or_else(|| item["source"].as_str()).unwrap_or("").to_string();
            match by_key.get(&key) {
                None => {
                    by_key.insert(key, item.clone());
                }
                Some(old) => {
                    duplicates.insert(key.clone());
                    if old["status"] == "skipped" && item["status"] != "skipped" {
                        by_key.insert(key, item.clone());
                    }
                }
            }
        }
    }
    let images: Vec<Value> = by_key.into_values().collect();
    let failures: Vec<Value> = images
        .iter()
        .filter(|i| i["status"] == "failed")
        .map(|i| json!({ "image": i["image"], "error": i["error"] }))
        .collect();
    let counts = counts(&images);
    let done = images.iter().filter(|i| i["status"].as_str().is_some_and(|s| DONE.contains(&s))).count();
    let mut out = Map::new();
    out.insert("command".into(), first.1["command"].clone());
    out.insert("shards".into(), json!({ "count": count, "present": present, "missing": missing, "unfinished": unfinished }));
    out.insert("complete".into(), json!(missing.is_empty() && unfinished.is_empty()));
    out.insert("items".into(), json!(images.len()));
    out.insert("done".into(), json!(done));
    out.insert("counts".into(), json!(counts));
    out.insert("failures".into(), json!(failures));
    out.insert("duplicates".into(), json!(duplicates));
    out.insert("timings_ms".into(), timings(&images));
    out.insert("wall_s_max".into(), json!(logs.iter().filter_map(|(_, v)| v["wall_s"].as_f64()).fold(0.0, f64::max)));
    if let Some(s) = eval_summary(&images) {
        out.insert("eval".into(), s);
    }
    out.insert("images".into(), Value::Array(images));
    Ok(Value::Object(out))
}

/// The merged report without what differs between two runs of the same work (timings, wall
/// time, shard bookkeeping): two runs over the same inputs, sharded or not, give equal values.
pub fn comparable(report: &Value) -> Value {
    let mut r = report.clone();
    if let Some(o) = r.as_object_mut() {
        for k in ["timings_ms", "wall_s_max", "shards"] {
            o.remove(k);
        }
        if let Some(Value::Array(items)) = o.get_mut("images") {
            for i in items {
                if let Some(io) = i.as_object_mut() {
                    io.retain(|k, _| k != "timings" && !k.ends_with("_ms"));
                }
            }
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log(index: u32, count: u32, items: Vec<Value>) -> (String, Value) {
        (format!("label-log.{index}-of-{count}.json"), json!({ "command": "label", "shard": { "index": index, "count": count }, "images": items, "wall_s": 1.5 }))
    }

    fn item(k: &str, status: &str, ms: f64) -> Value {
        json!({ "image": k, "status": status, "error": if status == "failed" { json!("bad PNG") } else { Value::Null }, "timings": { "total_ms": ms } })
    }

    #[test]
    fn shards_merge_to_the_single_runs_report() {
        let all = vec![item("a", "labelled", 10.0), item("b", "failed", 1.0), item("c", "labelled", 30.0), item("d", "labelled", 20.0)];
        let single = merge(&[log(0, 1, all.clone())]).unwrap();
        let parts = merge(&[log(1, 2, vec![all[1].clone(), all[3].clone()]), log(0, 2, vec![all[0].clone(), all[2].clone()])]).unwrap();
        assert_eq!(comparable(&single), comparable(&parts));
        assert_eq!(parts["counts"], json!({ "failed": 1, "labelled": 3 }));
        assert_eq!(parts["failures"], json!([{ "image": "b", "error": "bad PNG" }]));
        assert_eq!(parts["timings_ms"]["total_ms"]["p50"], json!(20.0));
        assert_eq!(parts["complete"], json!(true));
        let half = merge(&[log(1, 2, vec![all[1].clone()])]).unwrap();
        assert_eq!((half["complete"].clone(), half["shards"]["missing"].clone()), (json!(false), json!([0])));
    }

    #[test]
    fn a_killed_shard_leaves_the_merge_incomplete_until_its_rerun_finishes() {
        let with = |mut l: (String, Value), finished: bool| {
            l.1["finished"] = json!(finished);
            l
        };
        let killed = with(log(1, 2, vec![item("b", "labelled", 1.0)]), false);
        let done0 = with(log(0, 2, vec![item("a", "labelled", 1.0)]), true);
        let m = merge(&[done0.clone(), killed.clone()]).unwrap();
        assert_eq!((m["complete"].clone(), m["shards"]["unfinished"].clone(), m["shards"]["missing"].clone()), (json!(false), json!([1]), json!([])));
        assert_eq!(m["counts"], json!({ "labelled": 2 }), "the killed shard's items so far still count");
        let rerun = with(log(1, 2, vec![item("b", "skipped", 0.0), item("c", "labelled", 2.0)]), true);
        let m = merge(&[done0, killed, rerun]).unwrap();
        assert_eq!((m["complete"].clone(), m["shards"]["unfinished"].clone()), (json!(true), json!([])));
        // A log without the field (eval's, older ones) is finished.
        assert_eq!(merge(&[log(0, 1, vec![item("a", "labelled", 1.0)])]).unwrap()["complete"], json!(true));
    }

    #[test]
    fn a_rerun_item_counts_once_with_the_entry_that_did_the_work() {
        let m = merge(&[log(0, 2, vec![item("a", "skipped", 0.0)]), log(1, 2, vec![item("a", "labelled", 5.0)])]).unwrap();
        assert_eq!(m["counts"], json!({ "labelled": 1 }));
        assert_eq!(m["duplicates"], json!(["a"]));
    }

    #[test]
    fn eval_pooled_and_mean_iou_equal_one_run() {
        let c = |tp: u64, fp: u64, fn_: u64| json!({ "tp": tp, "fp": fp, "fn": fn_, "tn": 100 });
        let items: Vec<Value> = [("x", c(10, 0, 0)), ("y", c(5, 5, 0)), ("z", c(1, 1, 8))]
            .into_iter()
            .map(|(k, conf)| json!({ "image": k, "status": "scored", "confusion": conf }))
            .collect();
        let one = eval_summary(&items).unwrap();
        let m = merge(&[
            ("e.0".into(), json!({ "command": "eval", "shard": { "index": 0, "count": 2 }, "images": [items[2].clone()] })),
            ("e.1".into(), json!({ "command": "eval", "shard": { "index": 1, "count": 2 }, "images": [items[0].clone(), items[1].clone()] })),
        ])
        .unwrap();
        assert_eq!(m["eval"], one);
        // pooled: 16 / (16 + 6 + 8); mean: (1 + 0.5 + 0.1) / 3
        assert!((one["pooled_iou"].as_f64().unwrap() - 16.0 / 30.0).abs() < 1e-12);
        assert!((one["mean_iou"].as_f64().unwrap() - 1.6 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn mixed_logs_are_refused_by_name() {
        let a = log(0, 2, vec![]);
        let b = log(0, 3, vec![]);
        assert!(matches!(merge(&[a.clone(), b]), Err(MergeError::Counts { .. })));
        let e = ("e".to_string(), json!({ "command": "eval", "shard": { "index": 1, "count": 2 }, "images": [] }));
        assert!(merge(&[a, e]).unwrap_err().to_string().contains("`eval` log"));
        assert_eq!(merge(&[("x".into(), json!({}))]), Err(MergeError::NotALog("x".into())));
        assert_eq!(merge(&[]), Err(MergeError::Empty));
    }
}
