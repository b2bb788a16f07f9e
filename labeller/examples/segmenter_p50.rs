//! Per-frame time of segmenter folders as `method=model` runs them (`SegmenterModel::predict`:
//! letterbox or resize, `Session::run`, soft-max, resampling to the frame) on 640×480 procedural
//! frames, the folders interleaved round by round so that a change in the machine's load reaches
//! each of them alike:
//!
//!     cargo run --release -p freespace-labeller --example segmenter_p50 -- \
//!         ROUNDS THREADS SEGMENTER_DIR [SEGMENTER_DIR ...]
//!
//! Each round runs every folder once on the next of 8 scenes (after one warm-up run each) and
//! prints, per folder, the median (p50), p95 and minimum over the rounds in milliseconds, with
//! the folder's `SegmenterModel::describe` line. THREADS is ONNX Runtime's intra-op threads per
//! session (0: one per core); `2-nospin` turns the idle threads' spin-wait off
//! (`SessionConfig::spinning`). With THREADS = 1 the model runs on the calling thread, and the
//! median of that thread's time on a CPU per frame (Linux `/proc/thread-self/schedstat`) is
//! printed too: unlike the wall-clock time it barely changes when other jobs share the cores.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use freespace_core::scene::{render, SceneKind, SceneParams};
use freespace_labeller::models::SegmenterModel;
use freespace_labeller::runtime::{self, SessionConfig};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let [rounds, threads, dirs @ ..] = a.as_slice() else {
        bail!("usage: segmenter_p50 ROUNDS THREADS SEGMENTER_DIR [SEGMENTER_DIR ...]");
    };
    if dirs.is_empty() {
        bail!("usage: segmenter_p50 ROUNDS THREADS SEGMENTER_DIR [SEGMENTER_DIR ...]");
    }
    let rounds: usize = rounds.parse().context("ROUNDS")?;
    let (threads, spinning) = match threads.strip_suffix("-nospin") {
        Some(t) => (t, false),
        None => (threads.as_str(), true),
    };
    let threads: usize = threads.parse().context("THREADS")?;
    runtime::init()?;
    let sc = SessionConfig {
        spinning,
        ..SessionConfig::with_threads(threads)
    };
    let spin = if spinning { "" } else { ", no spinning" };
    let mut models = dirs
        .iter()
        .map(|d| SegmenterModel::open(&PathBuf::from(d), &sc).with_context(|| d.clone()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let frames: Vec<_> = (0..8u64)
        .map(|seed| {
            render(&SceneParams {
                seed,
                kind: if seed % 2 == 0 { SceneKind::Corridor } else { SceneKind::Room },
                width: 640,
                height: 480,
                ..Default::default()
            })
            .rgb
        })
        .collect();
    for m in &mut models {
        m.predict(&frames[0])?;
    }
    let mut ms = vec![Vec::with_capacity(rounds); models.len()];
    let mut cpu = vec![Vec::with_capacity(rounds); models.len()];
    for r in 0..rounds {
        let frame = &frames[r % frames.len()];
        for ((m, t), c) in models.iter_mut().zip(&mut ms).zip(&mut cpu) {
            let (start, on_cpu) = (Instant::now(), thread_cpu_ns());
            m.predict(frame)?;
            t.push(start.elapsed().as_secs_f64() * 1e3);
            if let (Some(a), Some(b)) = (on_cpu, thread_cpu_ns()) {
                c.push(b.saturating_sub(a) as f64 / 1e6);
            }
        }
    }
    for ((m, t), c) in models.iter().zip(&mut ms).zip(&mut cpu) {
        let cpu = (threads == 1 && c.len() == t.len())
            .then(|| format!("  thread on CPU p50 {:7.1} ms", quantile(c, 0.5)))
            .unwrap_or_default();
        println!(
            "{:52} p50 {:7.1} ms  p95 {:7.1} ms  min {:7.1} ms{cpu}  ({} frames 640x480, {threads} threads{spin})",
            m.describe(),
            quantile(t, 0.5),
            quantile(t, 0.95),
            quantile(t, 0.0),
            t.len()
        );
    }
    Ok(())
}

/// The `q` quantile (nearest rank) of `v`, sorted in place; `v` is not empty.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Nanoseconds the calling thread has spent on a CPU (first field of Linux's
/// `/proc/thread-self/schedstat`); `None` elsewhere.
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}
