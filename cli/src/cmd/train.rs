//! `freespace train`: argument parsing, input checks, the progress bar, ONNX export of the
//! trained model in the segmenter layout (with its manifest) and optional predictions through
//! the exported model. The training itself is `freespace_train` (train/).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use freespace_labeller::eval::read_stem_list;
use freespace_onnx::export::{export_segformer, manifest_fit, segformer_manifest};
use freespace_labeller::models::manifest::presets::ADE20K_WALKABLE;
use freespace_onnx::frozen_head::{self, FrozenHeadConfig};
use freespace_onnx::OnnxModel;
use freespace_train::data::{self, Augment, Fit, TargetKind};
use freespace_train::segformer::SegformerConfig;
use freespace_train::trainer::{self, Event, SegformerTask, TrainConfig};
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

/// `--output-stride` (8 or 16, as parsed).
fn output_stride(px: usize) -> freespace_onnx::deeplab::OutputStride {
    if px == 16 {
        freespace_onnx::deeplab::OutputStride::Sixteen
    } else {
        freespace_onnx::deeplab::OutputStride::Eight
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

fn check_writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the output folder {}", dir.display()))?;
    let probe = dir.join(".freespace-write-test");
    std::fs::write(&probe, b"")
        .with_context(|| format!("the output folder {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Runs `freespace train`.
pub fn run(a: TrainArgs) -> Result<()> {
    if a.size == 0 || (a.arch == Arch::SegformerB0 && a.size % 32 != 0) {
        bail!("--size must be a positive multiple of 32 (got {})", a.size);
    }
    if a.ade_head && a.arch != Arch::SegformerB0 {
        bail!("--ade-head applies to --arch segformer-b0 (the frozen head has no pretrained classifier)");
    }
    let deeplab_base = if a.arch == Arch::DeeplabV3Ade {
        freespace_train::deeplab::check_size(a.size).map_err(|e| anyhow::anyhow!("--size: {e}"))?;
        if a.fit == FitArg::Stretch {
            bail!("--arch deeplabv3-ade trains letterboxed, as its prior's input policy; drop --fit stretch");
        }
        if a.init.is_some() {
            bail!("--init is for segformer-b0; --arch deeplabv3-ade starts from --base");
        }
        // The base model is read (and its graph checked) before any photo is.
        Some(
            freespace_onnx::deeplab::open_base(&a.models.dir().join(&a.base))
                .map_err(anyhow::Error::msg)?,
        )
    } else {
        None
    };
    if a.arch == Arch::FrozenHead {
        // The features model must serve --size before any photo is read.
        let dir = a.models.dir().join(&a.features);
        let manifest = frozen_head::check_with(&dir, a.size, output_stride(a.output_stride))?;
        if let Some(es) = a.export_size {
            frozen_head::check_export_size(&dir, &manifest, es)?;
        }
    } else if a.export_size.is_some() || a.output_stride != 8 {
        bail!("--export-size and --output-stride apply to --arch frozen-head");
    }
    let effnet_base = if a.arch == Arch::EfficientnetLite0 {
        freespace_train::efficientnet::check_size(a.size)
            .map_err(|e| anyhow::anyhow!("--size: {e}"))?;
        effnet_config(&a).validate()?;
        if a.init.is_some() {
            bail!("--init is for segformer-b0; --arch efficientnet-lite0 starts from --features");
        }
        // The features model is read (and its graph checked) before any photo is.
        Some(
            freespace_onnx::efficientnet::finetune::open_base(
                &a.models.dir().join(&a.features),
                a.size,
            )
            .map_err(anyhow::Error::msg)?,
        )
    } else {
        None
    };
    if a.batch == 0 || a.epochs == 0 {
        bail!("--batch and --epochs must be at least 1");
    }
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
    if a.arch == Arch::FrozenHead {
        return run_frozen_head(&a, &train, &val, &out_dir, &ckpt);
    }
    if let Some(base) = &deeplab_base {
        return run_deeplab(&a, base, &train, &val, &out_dir, &ckpt);
    }
    if let Some(base) = &effnet_base {
        return run_effnet(&a, base, &train, &val, &out_dir, &ckpt);
    }

    let cfg = if a.ade_head {
        SegformerConfig::b0_ade(ADE20K_WALKABLE.iter().map(|c| c - 1).collect())
    } else {
        SegformerConfig::b0(2)
    };
    let p = cfg.init(a.seed)?;
    if let Some(init) = &a.init {
        let (loaded, skipped) = p
            .clone()
            .load_safetensors(init)
            .with_context(|| format!("loading {}", init.display()))?;
        eprintln!(
            "{}: {} tensors loaded, {} skipped",
            init.display(),
            loaded.len(),
            skipped.len()
        );
        if a.ade_head && !loaded.iter().any(|n| n == "decode_head.classifier.weight") {
            bail!(
                "--ade-head: {} has no 150-class ADE20K classifier (decode_head.classifier.weight [150, 256]); use the safetensors of nvidia/segformer-b0-finetuned-ade-512-512, or drop --ade-head",
                init.display()
            );
        }
    }
    eprintln!("SegFormer-B0: {} trainable parameters", p.count_trainable());
    if !a.export_only {
        let task = SegformerTask {
            cfg: &cfg,
            train: &train,
            val: &val,
            size: a.size,
            aug: Augment::TRAIN,
            fit: a.fit.into(),
        };
        run_training(
            &task,
            &p,
            &train_config(&a, &ckpt, "segformer-b0"),
            a.resume,
        )?;
    }
    trainer::load_weights(&p, &ckpt.join("best.safetensors"))
        .context("loading the best checkpoint")?;
    let model = export_segformer(&cfg, &p.to_host()?, a.size)?;
    let file = save_onnx(&model, &a.out)?;
    let file = file.as_str();
    let mut manifest = segformer_manifest(file, a.size);
    manifest.input.fit = manifest_fit(a.fit.into());
    let manifest = manifest.save(&out_dir)?;
    println!("wrote {} and {}", a.out.display(), manifest.display());
    if let (Some(images), Some(out)) = (&a.predict, &a.predict_out) {
        predict_dir(&out_dir, images, out, a.threads.unwrap_or(0))?;
    }
    Ok(())
}

/// Writes an exported model and returns its file name (for the manifest's `file`).
fn save_onnx(model: &OnnxModel, out: &Path) -> Result<String> {
    model
        .save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(out
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("model.onnx")
        .to_string())
}

fn train_config(a: &TrainArgs, ckpt: &Path, arch: &str) -> TrainConfig {
    TrainConfig {
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        weight_decay: a.wd,
        momentum: 0.9,
        seed: a.seed,
        patience: a.patience,
        checkpoint_dir: ckpt.to_path_buf(),
        arch: arch.into(),
        stop_after: a.stop_after,
        min_certainty: a.min_certainty,
    }
}

/// Trains with a progress bar (loss and last val IoU) and one line per epoch.
fn run_training(
    task: &dyn trainer::Task,
    p: &freespace_train::params::Params,
    tc: &TrainConfig,
    resume: bool,
) -> Result<()> {
    let bar = ProgressBar::new((tc.epochs * task.train_len().div_ceil(tc.batch)) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} batches {elapsed}<{eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut last_val = String::new();
    let s = trainer::train(task, p, tc, resume, &mut |e| match e {
        Event::Batch(ep, bi, per, l) => {
            bar.set_position((ep * per + bi + 1) as u64);
            bar.set_message(format!("epoch {} loss {l:.4}{last_val}", ep + 1));
        }
        Event::Epoch(r) => {
            last_val = r
                .val_iou
                .map(|v| format!(" val IoU {v:.4}"))
                .unwrap_or_default();
            let line = format!(
                "epoch {:>3}: loss {:.4}{} ({:.2} img/s){}",
                r.epoch + 1,
                r.loss,
                last_val,
                r.images_per_s,
                if r.best { " *" } else { "" }
            );
            if bar.is_hidden() {
                eprintln!("{line}");
            } else {
                bar.println(line);
            }
        }
    })?;
    bar.finish_and_clear();
    if s.stopped_early {
        eprintln!("early stop (patience {})", tc.patience);
    }
    match s.best {
        // Without a validation set the trainer ranks epochs by (negated) training loss.
        Some((_, e)) if task.val_len() == 0 => eprintln!(
            "best epoch {} (lowest training loss; no validation set)",
            e + 1
        ),
        Some((b, e)) => eprintln!("best epoch {} (val IoU {b:.4})", e + 1),
        None => {}
    }
    Ok(())
}

fn run_frozen_head(
    a: &TrainArgs,
    train: &[data::Sample],
    val: &[data::Sample],
    out_dir: &Path,
    ckpt: &Path,
) -> Result<()> {
    let cfg = FrozenHeadConfig {
        features_dir: a.models.dir().join(&a.features),
        size: a.size,
        views: a.views,
        head_dim: a.head_dim,
        seed: a.seed,
        threads: a.threads.unwrap_or(0),
        fit: a.fit.into(),
        export_size: a.export_size,
        output_stride: output_stride(a.output_stride),
    };
    let prepared = frozen_head::prepare(&cfg, train, val)?;
    eprintln!(
        "cached {} feature views in {:.1} s ({:.1} ms each)",
        prepared.views_cached,
        prepared.cache_s,
        prepared.cache_s * 1e3 / prepared.views_cached.max(1) as f64
    );
    let shapes: Vec<String> = prepared
        .feature_shapes
        .iter()
        .map(|d| format!("{d:?}"))
        .collect();
    eprintln!("features {}: {}", a.features, shapes.join(" "));
    if let Some(side) = prepared.backbone.resized_from() {
        eprintln!(
            "features {}: the DeepLab graph (fixed at {side}²) rewritten to {}² at output stride {}",
            a.features,
            a.size,
            prepared.backbone.output_stride().pixels()
        );
    }
    eprintln!(
        "frozen head: {} trainable parameters",
        prepared.params.count_trainable()
    );
    if !a.export_only {
        run_training(
            &prepared.task,
            &prepared.params,
            &train_config(a, ckpt, "frozen-head"),
            a.resume,
        )?;
    }
    trainer::load_weights(&prepared.params, &ckpt.join("best.safetensors"))
        .context("loading the best checkpoint")?;
    let manifest = frozen_head::export(&prepared, &a.features, &a.out)?;
    println!("wrote {} and {}", a.out.display(), manifest.display());
    if let (Some(images), Some(out)) = (&a.predict, &a.predict_out) {
        predict_dir(out_dir, images, out, a.threads.unwrap_or(0))?;
    }
    Ok(())
}

/// `--arch deeplabv3-ade`: fine-tunes the ADE20K DeepLab from `base` and exports it by
/// rewriting the base graph (`freespace_onnx::deeplab`).
fn run_deeplab(
    a: &TrainArgs,
    base: &freespace_onnx::deeplab::DeeplabBase,
    train: &[data::Sample],
    val: &[data::Sample],
    out_dir: &Path,
    ckpt: &Path,
) -> Result<()> {
    use freespace_train::deeplab::{DeeplabConfig, DeeplabTask};
    let cfg = DeeplabConfig {
        free_classes: base.free_classes.clone(),
        train_from_block: a
            .train_from_block
            .unwrap_or(freespace_train::deeplab::DEFAULT_TRAIN_FROM),
    };
    let p = cfg.load(&base.tensors)?;
    eprintln!(
        "DeepLabV3-ADE from {}: {} of {} parameters trainable (blocks {}+, ASPP, decoder, classifier); free = ADE20K classes {:?}",
        base.onnx.display(),
        p.count_trainable(),
        p.iter().map(|(_, v)| v.elem_count()).sum::<usize>(),
        cfg.train_from_block,
        cfg.free_classes
    );
    if !a.export_only {
        let task = DeeplabTask {
            cfg: &cfg,
            train,
            val,
            size: a.size,
            aug: Augment::TRAIN,
        };
        run_training(&task, &p, &train_config(a, ckpt, "deeplabv3-ade"), a.resume)?;
    }
    trainer::load_weights(&p, &ckpt.join("best.safetensors"))
        .context("loading the best checkpoint")?;
    let manifest =
        freespace_onnx::deeplab::export_folder(base, &cfg, &p.to_host()?, a.size, &a.out)?;
    println!("wrote {} and {}", a.out.display(), manifest.display());
    if let (Some(images), Some(out)) = (&a.predict, &a.predict_out) {
        predict_dir(out_dir, images, out, a.threads.unwrap_or(0))?;
    }
    Ok(())
}

/// The `--arch efficientnet-lite0` settings of the arguments.
fn effnet_config(a: &TrainArgs) -> freespace_train::efficientnet::EffnetConfig {
    freespace_train::efficientnet::EffnetConfig {
        train_from_block: a
            .train_from_block
            .unwrap_or(freespace_train::efficientnet::DEFAULT_TRAIN_FROM),
        head_dim: a.head_dim,
    }
}

/// `--arch efficientnet-lite0`: fine-tunes EfficientNet-Lite0 from the features folder's
/// weights with the MLP head, and exports it by rewriting that graph
/// (`freespace_onnx::efficientnet::finetune`).
fn run_effnet(
    a: &TrainArgs,
    base: &freespace_onnx::efficientnet::finetune::EffnetBase,
    train: &[data::Sample],
    val: &[data::Sample],
    out_dir: &Path,
    ckpt: &Path,
) -> Result<()> {
    use freespace_train::efficientnet::{EffnetTask, ViewConfig};
    let cfg = effnet_config(a);
    let p = cfg.load(&base.tensors, a.seed)?;
    eprintln!(
        "EfficientNet-Lite0 from {}: {} of {} parameters trainable (blocks {}+ and the head; batch norm folded, frozen)",
        base.onnx.display(),
        p.count_trainable(),
        p.iter().map(|(_, v)| v.elem_count()).sum::<usize>(),
        cfg.train_from_block,
    );
    if !a.export_only {
        let t = std::time::Instant::now();
        let vc = ViewConfig {
            size: a.size,
            views: a.views,
            fit: a.fit.into(),
            seed: a.seed,
        };
        let task = EffnetTask::prepare(&cfg, &p, train, val, vc)?;
        let n = task.train.iter().map(Vec::len).sum::<usize>() + task.val.len();
        let frozen = match cfg.train_from_block {
            0 => "nothing frozen".to_string(),
            1 => "frozen: the stem and block 0".to_string(),
            b => format!("frozen: the stem and blocks 0–{}", b - 1),
        };
        eprintln!(
            "cached {n} views ({frozen}) in {:.1} s",
            t.elapsed().as_secs_f64()
        );
        run_training(
            &task,
            &p,
            &train_config(a, ckpt, "efficientnet-lite0"),
            a.resume,
        )?;
    }
    trainer::load_weights(&p, &ckpt.join("best.safetensors"))
        .context("loading the best checkpoint")?;
    let manifest = freespace_onnx::efficientnet::finetune::export_folder(
        base,
        &p.to_host()?,
        a.size,
        a.fit.into(),
        cfg.train_from_block,
        &a.out,
    )?;
    println!("wrote {} and {}", a.out.display(), manifest.display());
    if let (Some(images), Some(out)) = (&a.predict, &a.predict_out) {
        predict_dir(out_dir, images, out, a.threads.unwrap_or(0))?;
    }
    Ok(())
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
