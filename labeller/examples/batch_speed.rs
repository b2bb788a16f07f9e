//! Frames per second of `freespace label`'s batch path (`batch::Workers`, the workers `label`
//! runs) over a set of photos, for several `jobs × intra-op threads` configurations, interleaved
//! round by round so that a change in the machine's load reaches each of them alike
//! (docs/performance.md, "Throughput: jobs and threads"):
//!
//!     cargo run --release -p freespace-labeller --example batch_speed -- \
//!         [rounds=2] [profile=default|realtime] [configs=1x1,1x2,2x1,2x2] [gen=N] [flip=0|1] PHOTOS...
//!
//! `configs`: `JOBSxTHREADS` (threads: ONNX Runtime intra-op threads per session; 0 = the
//! batch default, the cores divided among the workers). `gen=N` adds N procedural 640×480 scenes
//! (seeds 0..N, corridors and rooms) to the photos. PHOTOS are files or folders. Each run labels
//! every photo (masks to a scratch folder, as `label --force`); printed per run: wall seconds,
//! frames/s, median stage times, the 1-minute load average before and after.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use freespace_labeller::batch::{collect_images, BatchOptions, Workers};
use freespace_labeller::models;
use freespace_labeller::policy::{labeller_config, LabelRequest};

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> anyhow::Result<()> {
    let models_dir = models::default_models_dir();
    let (mut rounds, mut gen, mut flip) = (2usize, 0usize, None);
    let mut profile = freespace_labeller::policy::Profile::default();
    let mut configs: Vec<(usize, usize)> = vec![(1, 1), (1, 2), (2, 1), (2, 2)];
    let mut inputs: Vec<PathBuf> = Vec::new();
    for a in std::env::args().skip(1) {
        match a.split_once('=') {
            Some(("rounds", v)) => rounds = v.parse()?,
            Some(("gen", v)) => gen = v.parse()?,
            Some(("flip", v)) => flip = Some(v == "1"),
            Some(("profile", v)) => profile = v.parse().map_err(anyhow::Error::msg)?,
            Some(("configs", v)) => {
                configs = v
                    .split(',')
                    .map(|c| {
                        let (j, t) = c.split_once('x').context("config is JOBSxTHREADS")?;
                        Ok((j.parse()?, t.parse()?))
                    })
                    .collect::<anyhow::Result<_>>()?
            }
            _ => inputs.push(a.into()),
        }
    }
    let scratch = tempfile::tempdir()?;
    let mut images = collect_images(&inputs)?;
    for seed in 0..gen {
        use freespace_core::scene::{render, SceneKind, SceneParams};
        let kind = if seed % 2 == 0 { SceneKind::Corridor } else { SceneKind::Room };
        let s = render(&SceneParams { seed: seed as u64, kind, ..SceneParams::default() });
        let p = scratch.path().join(format!("gen{seed:03}.png"));
        image::RgbImage::from_raw(s.rgb.width() as u32, s.rgb.height() as u32, s.rgb.as_raw().to_vec())
            .context("scene buffer")?
            .save(&p)?;
        images.push(p);
    }
    if images.is_empty() {
        bail!("no photos: give files or folders, or gen=N");
    }
    let mut workers = Vec::new();
    for &(jobs, threads) in &configs {
        let req = LabelRequest { profile, threads, flip, concurrent_models: jobs <= 1, ..LabelRequest::default() };
        let resolved = labeller_config(&models_dir, &req)?;
        let w = Workers::load(&models_dir, resolved, jobs)?;
        workers.push((jobs, threads, w));
    }
    println!("{} photos, profile {profile}, {rounds} rounds, configs {configs:?}", images.len());
    let mut fps: Vec<Vec<f64>> = vec![Vec::new(); configs.len()];
    for round in 0..rounds {
        for (k, (jobs, threads, w)) in workers.iter_mut().enumerate() {
            let out = scratch.path().join(format!("out{k}"));
            let _ = std::fs::remove_dir_all(&out);
            std::fs::create_dir_all(&out)?;
            let opts = BatchOptions {
                images: images.clone(),
                out,
                depth_dir: None,
                overlays: None,
                probabilities: None,
                force: true,
                jobs: *jobs,
            };
            let before = load_average();
            let t0 = Instant::now();
            let log = w.label(&opts, &|_, _| {});
            let secs = t0.elapsed().as_secs_f64();
            if log.failed() > 0 {
                bail!("{} photos failed", log.failed());
            }
            let stage = |f: fn(&freespace_labeller::label::StageTimings) -> f64| {
                median(log.images.iter().filter_map(|i| i.timings.as_ref().map(f)).collect())
            };
            let f = images.len() as f64 / secs;
            fps[k].push(f);
            println!(
                "round {round} jobs {jobs} threads {threads}: {secs:.1} s, {f:.2} frames/s; median ms per photo: total {:.0} depth {:.0} prior {:.0} pipeline {:.0}; load {before} -> {}",
                stage(|t| t.total_ms),
                stage(|t| t.depth_ms),
                stage(|t| t.semantic_ms),
                stage(|t| t.pipeline_ms),
                load_average()
            );
        }
    }
    for (k, (jobs, threads, _)) in workers.iter().enumerate() {
        let v: Vec<String> = fps[k].iter().map(|f| format!("{f:.2}")).collect();
        println!("jobs {jobs} threads {threads}: frames/s {}", v.join(", "));
    }
    Ok(())
}
