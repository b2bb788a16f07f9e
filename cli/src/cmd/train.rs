//! `freespace train`: argument parsing, the output checks, the photos, the progress bar and
//! optional predictions through the exported model. The flags name a [`Recipe`]
//! (`freespace_recipe`: input-policy checks, feature caching, training, export).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use freespace_labeller::eval::read_stem_list;
use freespace_recipe::{Arch as RecipeArch, Fit, Progress, Recipe, Run, Schedule, TargetKind};
use freespace_train::data;
use indicatif::{ProgressBar, ProgressStyle};

use super::ModelsDir;

/// Architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Arch {
    /// SegFormer-B0 (MiT-b0 + all-MLP decoder), from scratch or `--init` HF safetensors.
    #[value(name = "segformer-b0")]
    SegformerB0,
    /// SegFormer-style MLP head on a frozen ONNX `cnn_map` features model (`--features`,
    /// default efficientnet_lite0: feat_s8/s16/s32), features cached once per image view.
    FrozenHead,
    /// DeepLabV3-MobileNetV2 fine-tuned from its ADE20K weights (`--base`, the
    /// `models import`ed prior), 2-class head initialised to the walkable-ground prior;
    /// letterboxed, `--size` 8k + 1 (321, 513).
    #[value(name = "deeplabv3-ade")]
    DeeplabV3Ade,
    /// EfficientNet-Lite0 (`--features`, its ImageNet weights) fine-tuned from
    /// `--train-from-block` on, with the frozen-head MLP head on feat_s8/s16/s32; the frozen
    /// stem and blocks run once per cached view (`--views`); `--size` a multiple of 32.
    #[value(name = "efficientnet-lite0")]
    EfficientnetLite0,
}

/// `--fit`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FitArg {
    /// Keep the aspect ratio, pad the rest.
    Letterbox,
    /// Resize to the square.
    Stretch,
}

impl From<FitArg> for Fit {
    fn from(f: FitArg) -> Self {
        match f {
            FitArg::Letterbox => Fit::Letterbox,
            FitArg::Stretch => Fit::Stretch,
        }
    }
}

/// `freespace train`.
#[derive(Debug, Clone, PartialEq, Args)]
pub struct TrainArgs {
    /// Training photos (`<stem>.png|jpg`).
    #[arg(long)]
    pub(crate) images: PathBuf,
    /// Training masks (`<stem>.png`; 0 = not free, one non-zero value such as 255 = free), or
    /// with --soft the 16-bit probability PNGs of `freespace label --probabilities`.
    #[arg(long)]
    pub(crate) masks: PathBuf,
    /// The mask folders hold soft targets: 16-bit greyscale PNGs, free-space probability =
    /// value / 65535 (`freespace label --probabilities DIR`). Each pixel's loss is weighted by
    /// its certainty |2p − 1|.
    #[arg(long)]
    pub(crate) soft: bool,
    /// With soft targets: pixels whose certainty |2p − 1| is below this get no loss.
    #[arg(long, default_value_t = 0.0)]
    pub(crate) min_certainty: f32,
    /// How photos are mapped onto the square input: `letterbox` keeps the aspect ratio (padding
    /// is not trained on; the exported manifest letterboxes too), `stretch` resizes.
    #[arg(long, value_enum, default_value = "letterbox")]
    pub(crate) fit: FitArg,
    /// Validation photos (for per-epoch IoU and early stopping).
    #[arg(long, requires = "val_masks")]
    pub(crate) val_images: Option<PathBuf>,
    /// Validation masks.
    #[arg(long, requires = "val_images")]
    pub(crate) val_masks: Option<PathBuf>,
    /// Only these training stems (a file with one stem per line, e.g. train.txt).
    #[arg(long)]
    pub(crate) list: Option<PathBuf>,
    /// Only these validation stems.
    #[arg(long)]
    pub(crate) val_list: Option<PathBuf>,
    /// Architecture.
    #[arg(long, value_enum, default_value = "segformer-b0")]
    pub(crate) arch: Arch,
    /// Output ONNX file; `manifest.toml` (role = "segmenter") is written next to it, so its
    /// folder is a model folder `freespace serve` can use.
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Epochs.
    #[arg(long, default_value_t = 50)]
    pub(crate) epochs: usize,
    /// Batch size.
    #[arg(long, default_value_t = 16)]
    pub(crate) batch: usize,
    /// SGD learning rate (momentum 0.9, polynomial decay).
    #[arg(long, default_value_t = 0.01)]
    pub(crate) lr: f64,
    /// Weight decay.
    #[arg(long, default_value_t = 5e-4)]
    pub(crate) wd: f64,
    /// Square training/export size.
    #[arg(long, default_value_t = 224)]
    pub(crate) size: usize,
    /// Seed (initialisation, shuffling, augmentation).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Early-stopping patience in epochs without a better validation IoU (0 = off).
    #[arg(long, default_value_t = 10)]
    pub(crate) patience: usize,
    /// Resume from the checkpoint folder's last.safetensors.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Checkpoint folder (default: <out folder>/checkpoints).
    #[arg(long)]
    pub(crate) checkpoints: Option<PathBuf>,
    /// Hugging Face safetensors to start from (`nvidia/mit-b0` or `nvidia/segformer-b0-*`);
    /// tensors of another shape (the classifier) are skipped.
    #[arg(long)]
    pub(crate) init: Option<PathBuf>,
    /// segformer-b0 with an ADE20K `--init` (`nvidia/segformer-b0-finetuned-ade-*`): keep its
    /// 150-class classifier and train free space = the log-sum-exp of the walkable-ground
    /// classes (floor, road, sidewalk, earth, rug, path, runway) against the rest, so training
    /// starts from ADE20K's own free-space probability.
    #[arg(long, requires = "init")]
    pub(crate) ade_head: bool,
    /// Stop after this many epochs in this call (the schedule still spans --epochs; --resume
    /// continues).
    #[arg(long)]
    pub(crate) stop_after: Option<usize>,
    /// Worker threads for candle (default: one per core).
    #[arg(long)]
    pub(crate) threads: Option<usize>,
    /// After training, segment these photos with the exported model through ONNX Runtime.
    #[arg(long, requires = "predict_out")]
    pub(crate) predict: Option<PathBuf>,
    /// Output folder for the predicted masks (`<stem>.png`, 0/255).
    #[arg(long)]
    pub(crate) predict_out: Option<PathBuf>,
    /// Skip training: export (and predict) from the checkpoint folder's best.safetensors.
    #[arg(long)]
    pub(crate) export_only: bool,
    /// frozen-head, efficientnet-lite0: the features model folder (in --models).
    #[arg(long, default_value = "efficientnet_lite0")]
    pub(crate) features: String,
    #[command(flatten)]
    pub(crate) models: ModelsDir,
    /// deeplabv3-ade: the ADE20K DeepLab model folder (in --models) whose weights start the
    /// fine-tuning.
    #[arg(long, default_value = "deeplabv3_ade20k")]
    pub(crate) base: String,
    /// deeplabv3-ade, efficientnet-lite0: first trainable backbone block (earlier blocks and
    /// the stem are frozen, no backward through them). deeplabv3-ade: 0–17, default 7;
    /// efficientnet-lite0: 0–16 (16 = head only), default 8 (the last three stages).
    #[arg(long)]
    pub(crate) train_from_block: Option<usize>,
    /// frozen-head, efficientnet-lite0: cached views per training image (1 plain, 1 flipped,
    /// the rest scale-crop + colour jitter + random flip).
    #[arg(long, default_value_t = 4)]
    pub(crate) views: usize,
    /// frozen-head, efficientnet-lite0: decoder channels.
    #[arg(long, default_value_t = 256)]
    pub(crate) head_dim: usize,
    /// frozen-head: the exported model's fixed input `WIDTHxHEIGHT` (default: the --size
    /// square). The head is convolutional: trained on letterboxed squares, it runs on the
    /// camera's shape, e.g. `225x169` for 4:3 frames (a quarter fewer pixels than 225², the same
    /// detail). DeepLab features take sides 8k + 1, multiple_of models multiples of theirs.
    #[arg(long, value_parser = parse_export_size)]
    pub(crate) export_size: Option<(usize, usize)>,
    /// frozen-head with the DeepLab features: the backbone's output stride, 8 (as published)
    /// or 16 (block 6 strides, dilation rates halve: about 1.8× faster; sides 16k + 1).
    #[arg(long, default_value_t = 8, value_parser = clap::builder::ValueParser::new(parse_output_stride))]
    pub(crate) output_stride: usize,
}

/// Parses `--output-stride`: 8 or 16.
fn parse_output_stride(s: &str) -> std::result::Result<usize, String> {
    match s.trim() {
        "8" => Ok(8),
        "16" => Ok(16),
        _ => Err(format!("expected 8 or 16, got {s:?}")),
    }
}

/// Parses `WIDTHxHEIGHT` (e.g. `225x169`).
fn parse_export_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WIDTHxHEIGHT such as 225x169, got {s:?}"))?;
    let side = |v: &str| {
        v.trim()
            .parse::<usize>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| format!("expected WIDTHxHEIGHT with positive integers such as 225x169, got {s:?}"))
    };
    Ok((side(w)?, side(h)?))
}

impl TrainArgs {
    /// The arguments of `freespace train --images IMAGES --masks MASKS --out OUT`: every other
    /// field at its command-line default (a test checks them against clap's).
    pub fn new(images: PathBuf, masks: PathBuf, out: PathBuf) -> Self {
        Self {
            images,
            masks,
            soft: false,
            min_certainty: 0.0,
            fit: FitArg::Letterbox,
            val_images: None,
            val_masks: None,
            list: None,
            val_list: None,
            arch: Arch::SegformerB0,
            out,
            epochs: 50,
            batch: 16,
            lr: 0.01,
            wd: 5e-4,
            size: 224,
            seed: 0,
            patience: 10,
            resume: false,
            checkpoints: None,
            init: None,
            ade_head: false,
            stop_after: None,
            threads: None,
            predict: None,
            predict_out: None,
            export_only: false,
            features: "efficientnet_lite0".into(),
            base: "deeplabv3_ade20k".into(),
            train_from_block: None,
            models: ModelsDir::default(),
            views: 4,
            head_dim: 256,
            export_size: None,
            output_stride: 8,
        }
    }
}

impl TrainArgs {
    /// The recipe these flags name (every training setting; the deployed recipe is
    /// [`Recipe::default`], which `train`'s own defaults are not).
    pub fn recipe(&self) -> Recipe {
        Recipe {
            arch: match self.arch {
                Arch::SegformerB0 => RecipeArch::SegformerB0,
                Arch::FrozenHead => RecipeArch::FrozenHead,
                Arch::DeeplabV3Ade => RecipeArch::DeeplabV3Ade,
                Arch::EfficientnetLite0 => RecipeArch::EfficientnetLite0,
            },
            features: self.features.clone(),
            base: self.base.clone(),
            size: self.size,
            output_stride: self.output_stride,
            export_size: self.export_size,
            views: self.views,
            head_dim: self.head_dim,
            fit: self.fit.into(),
            train_from_block: self.train_from_block,
            init: self.init.clone(),
            ade_head: self.ade_head,
            schedule: Schedule {
                epochs: self.epochs,
                batch: self.batch,
                lr: self.lr,
                weight_decay: self.wd,
                patience: self.patience,
                min_certainty: self.min_certainty,
            },
            seed: self.seed,
        }
    }
}

fn check_writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the output folder {}", dir.display()))?;
    let probe = dir.join(".freespace-write-test");
    std::fs::write(&probe, b"")
        .with_context(|| format!("the output folder {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Runs `freespace train`: the recipe's checks (before any photo is read), the output checks,
/// the photos, then [`freespace_recipe::Checked::train`] with a progress bar.
pub fn run(a: TrainArgs) -> Result<()> {
    let recipe = a.recipe();
    let checked = recipe.check(&a.models.dir())?;
    if a.out.extension().and_then(|e| e.to_str()) != Some("onnx") {
        bail!("--out must name an .onnx file (got {})", a.out.display());
    }
    let out_dir = a
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf();
    check_writable(&out_dir)?;
    let ckpt = a
        .checkpoints
        .clone()
        .unwrap_or_else(|| out_dir.join("checkpoints"));
    check_writable(&ckpt)?;
    if let Some(p) = &a.predict_out {
        check_writable(p)?;
    }
    if let Some(t) = a.threads {
        // candle's CPU pool reads RAYON_NUM_THREADS when first used (nothing has run yet).
        std::env::set_var("RAYON_NUM_THREADS", t.max(1).to_string());
    }
    let pairs = data::pair(
        &a.images,
        &a.masks,
        a.list
            .as_deref()
            .map(read_stem_list)
            .transpose()?
            .as_deref(),
    )
    .context("training data")?;
    let val_pairs = match (&a.val_images, &a.val_masks) {
        (Some(i), Some(m)) => data::pair(
            i,
            m,
            a.val_list
                .as_deref()
                .map(read_stem_list)
                .transpose()?
                .as_deref(),
        )
        .context("validation data")?,
        _ => Vec::new(),
    };
    let kind = if a.soft {
        TargetKind::Probabilities
    } else {
        TargetKind::Masks
    };
    let train = data::load(&pairs, kind).context("training data")?;
    let val = data::load(&val_pairs, kind).context("validation data")?;
    eprintln!(
        "{} training pairs, {} validation pairs",
        train.len(),
        val.len()
    );
    let run = Run {
        models_dir: a.models.dir(),
        out: a.out.clone(),
        checkpoints: ckpt,
        resume: a.resume,
        stop_after: a.stop_after,
        threads: a.threads.unwrap_or(0),
        export_only: a.export_only,
        cancel: None,
    };
    let mut bar = TrainBar::default();
    let trained = checked.train(&train, &val, &run, &mut |p| bar.show(p))?;
    bar.finish();
    println!("wrote {} and {}", a.out.display(), trained.manifest.display());
    if let (Some(images), Some(out)) = (&a.predict, &a.predict_out) {
        predict_dir(&out_dir, images, out, a.threads.unwrap_or(0))?;
    }
    Ok(())
}

/// The progress of a recipe run on the terminal: a bar over the batches (loss and the last
/// validation IoU), one line per epoch and per note.
#[derive(Default)]
pub struct TrainBar {
    bar: Option<ProgressBar>,
    last_val: String,
}

impl TrainBar {
    /// Shows one progress event.
    pub fn show(&mut self, p: Progress<'_>) {
        match p {
            Progress::Note(line) => self.line(line),
            Progress::Batch {
                epoch,
                batch,
                per_epoch,
                epochs,
                loss,
            } => {
                let bar = self.bar.get_or_insert_with(|| {
                    let b = ProgressBar::new((epochs * per_epoch) as u64);
                    b.set_style(
                        ProgressStyle::with_template(
                            "{bar:30} {pos}/{len} batches {elapsed}<{eta} {msg}",
                        )
                        .unwrap_or_else(|_| ProgressStyle::default_bar()),
                    );
                    b
                });
                bar.set_position((epoch * per_epoch + batch + 1) as u64);
                bar.set_message(format!("epoch {} loss {loss:.4}{}", epoch + 1, self.last_val));
            }
            Progress::Epoch(r) => {
                self.last_val = r
                    .val_iou
                    .map(|v| format!(" val IoU {v:.4}"))
                    .unwrap_or_default();
                let line = format!(
                    "epoch {:>3}: loss {:.4}{} ({:.2} img/s){}",
                    r.epoch + 1,
                    r.loss,
                    self.last_val,
                    r.images_per_s,
                    if r.best { " *" } else { "" }
                );
                self.line(&line);
            }
            Progress::Trained => self.finish(),
        }
    }

    fn line(&self, line: &str) {
        match &self.bar {
            Some(b) if !b.is_hidden() => b.println(line),
            _ => eprintln!("{line}"),
        }
    }

    /// Clears the bar.
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}

/// Segments every photo in `images` with the model folder `model_dir` through
/// `freespace_labeller::predict` (exactly as `freespace predict` and `serve` run it) and writes
/// 0/255 masks (the segmenter's arg-max).
pub fn predict_dir(model_dir: &Path, images: &Path, out: &Path, threads: usize) -> Result<()> {
    use freespace_labeller::predict::{predict_batch, PredictOptions};
    let opts = PredictOptions {
        inputs: vec![images.to_path_buf()],
        image_topic: None,
        out: out.to_path_buf(),
        probabilities: None,
        overlays: None,
        force: true,
        jobs: 1,
        threads,
    };
    let t = std::time::Instant::now();
    let log = predict_batch(model_dir, &opts, &|_, _| {}).context("predicting with the exported model")?;
    let n = log.images.len();
    println!(
        "{n} masks in {} ({:.1} ms per image incl. decoding), {} failed",
        out.display(),
        t.elapsed().as_secs_f64() * 1e3 / n.max(1) as f64,
        log.failed()
    );
    if log.failed() > 0 {
        bail!("{} of {n} photos could not be segmented (see {}/predict-log.json)", log.failed(), out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Args, FromArgMatches};

    #[test]
    fn new_has_the_command_line_defaults() {
        let cmd = TrainArgs::augment_args(clap::Command::new("train").no_binary_name(true));
        let m = cmd
            .try_get_matches_from(["--images", "i", "--masks", "m", "--out", "o.onnx"])
            .unwrap();
        let mut parsed = TrainArgs::from_arg_matches(&m).unwrap();
        // `--models` also reads FREESPACE_MODELS, which a test run may set.
        parsed.models = ModelsDir::default();
        assert_eq!(
            parsed,
            TrainArgs::new("i".into(), "m".into(), "o.onnx".into())
        );
    }
}
