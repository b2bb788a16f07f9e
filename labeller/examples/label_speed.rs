//! Per-stage time of `Labeller::label` on the procedural 640×480 frame the ROS 2 node's camera
//! simulator sends (`freespace_core::scene::render`, default scene), for one policy request:
//!
//!     cargo run --release -p freespace-labeller --example label_speed -- [key=value ...]
//!
//! Keys: `models` (dir; default $FREESPACE_MODELS, else <repo>/models), `profile` (`default`,
//! `realtime`), `n` (timed frames, 10;
//! one warm-up frame first), `threads` (ONNX Runtime threads per session, 1), `depth`, `prior`
//! (folder names, `none`), `flip` (0/1), `work` (working long side), `concurrent` (0/1).
//! Prints the median of each stage and of the whole call, ms, and the process's CPU time per
//! frame (user + system, all threads).

use std::time::Instant;

use freespace_core::scene::{render, SceneParams};
use freespace_labeller::label::Labeller;
use freespace_labeller::models;
use freespace_labeller::policy::{labeller_config, LabelRequest, ModelChoice};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// CPU seconds (user + system) this process used so far, from `/proc/self/stat` (Linux; `None`
/// elsewhere): with one thread per session it is the frame's work whatever the machine's load.
fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn main() -> anyhow::Result<()> {
    let mut models_dir = models::default_models_dir();
    let mut n = 10usize;
    let mut req = LabelRequest { threads: 1, ..LabelRequest::default() };
    for a in std::env::args().skip(1) {
        let (k, v) = a.split_once('=').ok_or_else(|| anyhow::anyhow!("expected key=value, got {a}"))?;
        match k {
            "models" => models_dir = v.into(),
            "profile" => req.profile = v.parse().map_err(anyhow::Error::msg)?,
            "n" => n = v.parse()?,
            "threads" => req.threads = v.parse()?,
            "depth" => req.depth = ModelChoice::from_arg(Some(v)),
            "prior" => req.semantic_prior = ModelChoice::from_arg(Some(v)),
            "flip" => req.flip = Some(v == "1"),
            "work" => req.work_long_side = Some(v.parse()?),
            "concurrent" => req.concurrent_models = v == "1",
            _ => anyhow::bail!("unknown key {k}"),
        }
    }
    let resolved = labeller_config(&models_dir, &req)?;
    let config = resolved.config.clone();
    let mut l = Labeller::from_models_dir(&models_dir, resolved.config)?;
    let scene = render(&SceneParams::default());
    l.label(&scene.rgb, None)?;
    let mut rows: Vec<[f64; 7]> = Vec::new();
    let mut wall = Vec::new();
    let cpu0 = cpu_seconds();
    for _ in 0..n {
        let t0 = Instant::now();
        let t = l.label(&scene.rgb, None)?.timings;
        wall.push(t0.elapsed().as_secs_f64() * 1e3);
        rows.push([t.resize_ms, t.depth_ms, t.semantic_ms, t.features_ms, t.pipeline_ms, t.upsample_ms, t.total_ms]);
    }
    let cpu = match (cpu0, cpu_seconds()) {
        (Some(a), Some(b)) => format!("{:.0}", (b - a) * 1e3 / n.max(1) as f64),
        _ => "?".into(),
    };
    let col = |i: usize| median(rows.iter().map(|r| r[i]).collect());
    println!(
        "profile {} depth {:?} (long side {:?}) prior {:?} flip {} work {} threads {} concurrent {}: {n} frames {}x{}, median ms: resize {:.1} depth {:.1} semantic {:.1} features {:.1} pipeline {:.1} upsample {:.1} total {:.1} (call {:.1}); CPU {cpu} ms a frame",
        req.profile, config.depth, config.depth_long_side, config.semantic_prior, config.semantic_flip, config.work_long_side, req.threads, config.concurrent_models,
        scene.rgb.width(), scene.rgb.height(),
        col(0), col(1), col(2), col(3), col(4), col(5), col(6), median(wall)
    );
    Ok(())
}
