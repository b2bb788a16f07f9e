//! `freespace predict`: argument parsing and the binary-edge glue (progress bar, log file, exit
//! code) over [`freespace_labeller::predict`].

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use freespace_labeller::eval::write_file;
use freespace_batch::ShardSpec;
use freespace_labeller::predict::{plan_inputs, predict_batch, resolve_segmenter, PredictOptions};
use indicatif::{ProgressBar, ProgressStyle};

use super::ModelsDir;

/// `freespace predict`.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Photos (PNG, JPEG files or folders) and, with --image-topic, robot logs (ROS 1 .bag,
    /// ROS 2 .mcap files, or folders holding them).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Segmenter model folder (manifest role = "segmenter", as `freespace train` writes), or the
    /// name of one in --models. Default: the one `serve` picks in --models: the newest trained
    /// segmenter, else the walkable-ground segmenter `models install` derives from the semantic
    /// prior; with none, an error naming the fix.
    #[arg(long)]
    segmenter: Option<PathBuf>,
    /// Output folder for masks: `<stem>.png`, 0 = not free, 255 = free (the segmenter's arg-max),
    /// the photo's size; a log frame is `<log stem>-<stamp ns>.png` (header stamp, else log time).
    #[arg(long)]
    out: PathBuf,
    /// Camera topic of the logs (sensor_msgs/Image or CompressedImage): one mask per message.
    #[arg(long, value_name = "TOPIC")]
    image_topic: Option<String>,
    /// Also write the segmenter's free-space probability p per pixel: 16-bit grayscale PNG,
    /// value = round(p · 65535), the photo's size, same names as the masks.
    #[arg(long, value_name = "DIR")]
    probabilities: Option<PathBuf>,
    /// Folder for overlay pictures (free space tinted green), same names.
    #[arg(long, value_name = "DIR")]
    overlays: Option<PathBuf>,
    #[command(flatten)]
    models: ModelsDir,
    /// Parallel workers, each with its own ONNX session.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// ONNX Runtime threads per worker (0: the cores divided among the workers).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Redo photos and frames whose outputs already exist (default: skip them).
    #[arg(long)]
    force: bool,
    /// Do shard I of N (0-based, e.g. 2/4): the photos and logs whose file name hashes to I
    /// (a log is one unit, freespace_batch::shard::shard_of); the run log is then
    /// `predict-log.<I>-of-<N>.json`. Default: $FREESPACE_SHARD, else the Slurm array task or
    /// Kubernetes Indexed Job (as for `label`), else everything. Local paths only.
    #[arg(long, value_name = "I/N", env = "FREESPACE_SHARD")]
    shard: Option<String>,
}

/// This shard's inputs: every photo and log file of `inputs` (folders expanded as
/// [`plan_inputs`] does) whose file name hashes to the shard; all of them for one shard of one.
fn shard_inputs(inputs: Vec<PathBuf>, topic: Option<&str>, shard: ShardSpec) -> Result<Vec<PathBuf>, String> {
    if shard.count == 1 {
        return Ok(inputs);
    }
    let plan = plan_inputs(&inputs, topic).map_err(|e| e.to_string())?;
    let name = |p: &PathBuf| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(plan.photos.into_iter().chain(plan.logs.into_iter().map(|l| l.path)).filter(|p| shard.owns(&name(p))).collect())
}

/// Runs `freespace predict`; returns whether every photo and log succeeded. A problem with the
/// inputs (segmenter, logs, topics) is one line on stderr and exit code 2.
pub fn run(a: PredictArgs) -> Result<bool> {
    let models_dir = a.models.dir();
    let shard = a
        .shard
        .as_deref()
        .map(str::parse::<ShardSpec>)
        .transpose()
        .and_then(|f| freespace_batch::shard::resolve_env(f));
    let shard = match shard {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let inputs = match shard_inputs(a.images, a.image_topic.as_deref(), shard) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let opts = PredictOptions {
        inputs,
        image_topic: a.image_topic,
        out: a.out,
        probabilities: a.probabilities,
        overlays: a.overlays,
        force: a.force,
        jobs: a.jobs,
        threads: a.threads,
    };
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let result = resolve_segmenter(a.segmenter.as_deref(), &models_dir).and_then(|seg| {
        predict_batch(&seg, &opts, &|done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })
    });
    bar.finish_and_clear();
    let log = match result {
        Ok(log) => log,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let path = opts.out.join(shard.file_name("predict-log", "json"));
    let mut v = serde_json::to_value(&log)?;
    v["command"] = serde_json::json!("predict");
    v["shard"] = serde_json::json!(shard);
    write_file(&path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    for i in log.images.iter().filter(|i| i.status == "failed") {
        eprintln!(
            "failed: {}: {}",
            i.source,
            i.error.as_deref().unwrap_or("?")
        );
    }
    for l in log.logs.iter().filter(|l| l.error.is_some()) {
        eprintln!("log broke: {}", l.error.as_deref().unwrap_or("?"));
    }
    let done: Vec<f64> = log.images.iter().filter_map(|i| i.predict_ms).collect();
    println!(
        "{} predicted with {} ({:.1} ms per image in the segmenter), {} skipped (outputs existed), {} failed; log: {}",
        done.len(),
        log.model,
        done.iter().sum::<f64>() / done.len().max(1) as f64,
        log.count("skipped"),
        log.failed(),
        path.display()
    );
    Ok(log.failed() == 0)
}
