//! `freespace predict`: argument parsing and the binary-edge glue (progress bar, log file, exit
//! code) over [`freespace_labeller::predict`].

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use freespace_labeller::eval::write_file;
use freespace_labeller::predict::{predict_batch, resolve_segmenter, PredictOptions};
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
}

/// Runs `freespace predict`; returns whether every photo and log succeeded. A problem with the
/// inputs (segmenter, logs, topics) is one line on stderr and exit code 2.
pub fn run(a: PredictArgs) -> Result<bool> {
    let models_dir = a.models.dir();
    let opts = PredictOptions {
        inputs: a.images,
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
    let path = opts.out.join("predict-log.json");
    write_file(&path, serde_json::to_string_pretty(&log)?.as_bytes())?;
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
