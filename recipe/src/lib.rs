//! freespace-recipe: how a segmenter is trained on free-space masks, in one type.
//!
//! A [`Recipe`] names the features model, the input policy (size, output stride, fit), the
//! head, the training schedule and the seed. [`Recipe::default`] is **the deployed recipe**
//! (docs/results.md, "The deployed student"): an MLP head on the frozen decoder features of
//! DeepLabV3-MobileNetV2 ADE20K (`deeplabv3_ade20k_features`), the DeepLab graph rewritten to a
//! 257² letterboxed input at output stride 16, 2 cached views per frame, 6 epochs of batch 8
//! at learning rate 0.01, no early stopping (the epoch with the lowest training loss is kept),
//! seed 0. On hospital it beats its teacher (val 0.894 vs 0.875, all 65 0.847 vs 0.838).
//!
//! Every front end calls it: `freespace train` (its flags map one to one onto the fields),
//! `self-train`, `adapt`, and the ROS 2 node's learner. The seam is small:
//!
//! 1. [`Recipe::check`] checks the models and settings before any frame is read (a features
//!    model that cannot serve the size, a bad output stride, a missing base model);
//! 2. the frames: [`Sample`]s, read from files ([`freespace_train::data::pair`] /
//!    [`freespace_train::data::load`]) or built in memory from a frame and a teacher mask with
//!    its optional per-pixel confidence ([`Sample::from_teacher`]);
//! 3. [`Checked::train`] with a [`Run`] (where the model and the checkpoints go, resume,
//!    cancel) and a progress callback ([`Progress`]) returns a [`Trained`] model folder;
//! 4. [`install`] copies a trained folder into a models directory with a provenance file.
//!
//! A frozen-head folder carries its head ([`HEAD_FILE`]), so a later run can start from it
//! instead of the seed's initialisation ([`Recipe::warm_started_from`], [`Recipe::init`]): the
//! node's learner does so across its rounds.
//!
//! [`Recipe::train_in`] does 1 and 3 in a work folder: it resumes from the folder's last
//! finished epoch after a kill or a [`Run::cancel`], and gives the same model as an
//! uninterrupted run.
//!
//! ```no_run
//! use freespace_recipe::{Recipe, Sample};
//! # fn frames() -> Vec<(String, Vec<u8>, usize, usize, Vec<bool>)> { vec![] }
//! let samples: Vec<Sample> = frames()
//!     .into_iter()
//!     .map(|(stem, rgb, w, h, free)| Sample::from_teacher(&stem, rgb, w, h, &free, None))
//!     .collect::<Result<_, _>>()?;
//! let trained = Recipe::default().train_in(
//!     "models".as_ref(),
//!     "work/student".as_ref(),
//!     &samples,
//!     &freespace_recipe::InFolder::default(),
//!     &mut |p| eprintln!("{p:?}"),
//! )?;
//! println!("segmenter folder {}", trained.folder().display());
//! # Ok::<(), freespace_recipe::RecipeError>(())
//! ```

#![forbid(unsafe_code)]
#![deny(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use freespace_labeller::models::manifest::presets::ADE20K_WALKABLE;
use freespace_onnx::deeplab::{DeeplabBase, OutputStride};
use freespace_onnx::efficientnet::finetune::EffnetBase;
use freespace_onnx::export::{export_segformer, manifest_fit, segformer_manifest};
use freespace_onnx::frozen_head::{self, FrozenHeadConfig, FrozenHeadError};
use freespace_train::data::Augment;
pub use freespace_train::data::{Fit, Sample, TargetKind};
use freespace_train::params::Params;
use freespace_train::segformer::SegformerConfig;
use freespace_train::trainer::{self, Event, SegformerTask, TrainConfig};
pub use freespace_train::trainer::{EpochReport, Summary};
pub use freespace_train::TrainError;

mod install;
pub use install::{check_writable, civil_utc, install, utc_now, InstallError};

/// Why a recipe could not run, in the user's terms (the settings are named as `freespace
/// train`'s flags, which map one to one onto [`Recipe`]'s fields).
#[derive(Debug, thiserror::Error)]
pub enum RecipeError {
    /// The settings do not fit together (the message says which and what to do).
    #[error("{0}")]
    Invalid(String),
    /// A base or features model is missing or unusable.
    #[error("{0}")]
    Model(String),
    /// The frozen-head pipeline (features model, caching, export) failed.
    #[error(transparent)]
    FrozenHead(#[from] FrozenHeadError),
    /// Training failed ([`TrainError::Cancelled`] when [`Run::cancel`] was set).
    #[error(transparent)]
    Train(#[from] TrainError),
    /// The trained model could not be exported.
    #[error("export: {0}")]
    Export(String),
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl RecipeError {
    /// Whether this is a cancellation ([`Run::cancel`]): the work folder can be resumed.
    pub fn is_cancelled(&self) -> bool {
        matches!(
            self,
            RecipeError::Train(TrainError::Cancelled)
                | RecipeError::FrozenHead(FrozenHeadError::Train(TrainError::Cancelled))
        )
    }
}

type Result<T> = std::result::Result<T, RecipeError>;

/// The trained network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Arch {
    /// SegFormer-B0 (MiT-b0 + all-MLP decoder), from scratch or [`Recipe::init`] weights.
    #[serde(rename = "segformer-b0")]
    SegformerB0,
    /// An MLP head on a frozen ONNX `cnn_map` features model ([`Recipe::features`]), the
    /// features cached once per view. The deployed recipe.
    #[serde(rename = "frozen-head")]
    FrozenHead,
    /// DeepLabV3-MobileNetV2 fine-tuned from its ADE20K weights ([`Recipe::base`]).
    #[serde(rename = "deeplabv3-ade")]
    DeeplabV3Ade,
    /// EfficientNet-Lite0 fine-tuned from [`Recipe::train_from_block`] on, with the MLP head.
    #[serde(rename = "efficientnet-lite0")]
    EfficientnetLite0,
}

impl Arch {
    /// The name `freespace train --arch` takes and checkpoints record.
    pub fn name(self) -> &'static str {
        match self {
            Arch::SegformerB0 => "segformer-b0",
            Arch::FrozenHead => "frozen-head",
            Arch::DeeplabV3Ade => "deeplabv3-ade",
            Arch::EfficientnetLite0 => "efficientnet-lite0",
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(remote = "Fit", rename_all = "lowercase")]
enum FitDef {
    Stretch,
    Letterbox,
}

/// The training schedule: SGD with momentum 0.9 and polynomial learning-rate decay
/// ([`freespace_train::trainer`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Schedule {
    /// Epochs (the deployed recipe: 6).
    pub epochs: usize,
    /// Batch size (8).
    pub batch: usize,
    /// Base learning rate (0.01).
    pub lr: f64,
    /// Weight decay (5e-4).
    pub weight_decay: f64,
    /// Early-stopping patience in epochs without a better validation IoU (0 = off, the
    /// deployed recipe: without validation frames the epoch with the lowest training loss is
    /// kept).
    pub patience: usize,
    /// Pixels whose target certainty `|2p − 1|` is below this get no loss (0).
    pub min_certainty: f32,
}

impl Default for Schedule {
    fn default() -> Self {
        Self {
            epochs: 6,
            batch: 8,
            lr: 0.01,
            weight_decay: 5e-4,
            patience: 0,
            min_certainty: 0.0,
        }
    }
}

/// One way to train a segmenter. [`Recipe::default`] is the deployed recipe (crate docs); a
/// JSON object with any subset of the fields (the rest at the default) reads with serde.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Recipe {
    /// The network.
    pub arch: Arch,
    /// frozen-head, efficientnet-lite0: the features model folder in the models directory.
    pub features: String,
    /// deeplabv3-ade: the ADE20K DeepLab folder whose weights start the fine-tuning.
    pub base: String,
    /// Square training size in pixels.
    pub size: usize,
    /// frozen-head with the DeepLab features: backbone output stride, 8 or 16.
    pub output_stride: usize,
    /// frozen-head: the exported model's fixed `(width, height)` input (`None`: the square).
    pub export_size: Option<(usize, usize)>,
    /// frozen-head, efficientnet-lite0: cached views per training frame (1 plain, 1 mirrored,
    /// the rest scale-crop + colour jitter + random flip).
    pub views: usize,
    /// frozen-head, efficientnet-lite0: decoder channels.
    pub head_dim: usize,
    /// Letterbox (keep the aspect ratio; the export letterboxes too) or stretch.
    #[serde(with = "FitDef")]
    pub fit: Fit,
    /// deeplabv3-ade, efficientnet-lite0: first trainable backbone block (`None`: the arch's
    /// default).
    pub train_from_block: Option<usize>,
    /// segformer-b0: Hugging Face safetensors to start from. frozen-head: **a warm start**, the
    /// head to start from instead of the seed's initialisation: a segmenter folder this recipe
    /// wrote (its [`HEAD_FILE`]) or such a head file; its head must be this recipe's (same
    /// features model, size, output stride, head width and fit: [`Recipe::head_matches`]),
    /// which [`Recipe::check`] verifies before any frame is read.
    pub init: Option<PathBuf>,
    /// segformer-b0 with an ADE20K `init`: keep the 150-class classifier, free space = the
    /// walkable classes' log-sum-exp.
    pub ade_head: bool,
    /// The schedule.
    pub schedule: Schedule,
    /// Seed of the initialisation, the views, the shuffling and the augmentation.
    pub seed: u64,
}

impl Default for Recipe {
    /// The deployed recipe (crate docs; docs/results.md "The deployed student").
    fn default() -> Self {
        Self {
            arch: Arch::FrozenHead,
            features: "deeplabv3_ade20k_features".into(),
            base: "deeplabv3_ade20k".into(),
            size: 257,
            output_stride: 16,
            export_size: None,
            views: 2,
            head_dim: 256,
            fit: Fit::Letterbox,
            train_from_block: None,
            init: None,
            ade_head: false,
            schedule: Schedule::default(),
            seed: 0,
        }
    }
}

/// The file a frozen-head segmenter folder carries its trained head in (the exported best
/// epoch's tensors, with the recipe settings that give them their meaning in the safetensors
/// metadata under `freespace_head`), so a later run can start from it ([`Recipe::init`]).
pub const HEAD_FILE: &str = "head.safetensors";

/// Where a training run writes and how it may stop.
#[derive(Debug, Clone, Default)]
pub struct Run {
    /// The models directory the features or base model is read from.
    pub models_dir: PathBuf,
    /// The exported `.onnx` file; its `manifest.toml` (role `segmenter`) goes beside it.
    pub out: PathBuf,
    /// Checkpoint folder (`last.safetensors` to resume, `best.safetensors` to export).
    pub checkpoints: PathBuf,
    /// Continue from `checkpoints/last.safetensors`.
    pub resume: bool,
    /// Stop after this many epochs in this call (the schedule still spans its epochs).
    pub stop_after: Option<usize>,
    /// ONNX Runtime threads for feature caching (0 = one per core). Training threads are
    /// candle's (`RAYON_NUM_THREADS`, read once per process).
    pub threads: usize,
    /// Skip training: export from `checkpoints/best.safetensors`.
    pub export_only: bool,
    /// Set it to stop before the next batch ([`RecipeError::is_cancelled`]).
    pub cancel: Option<Arc<AtomicBool>>,
}

/// What a run reports while it works.
#[derive(Debug)]
pub enum Progress<'a> {
    /// A line for the log (models opened, features cached, best epoch, …).
    Note(&'a str),
    /// A batch finished (0-based epoch and batch).
    Batch {
        /// Epoch.
        epoch: usize,
        /// Batch in the epoch.
        batch: usize,
        /// Batches per epoch.
        per_epoch: usize,
        /// Epochs of the schedule.
        epochs: usize,
        /// The batch's loss.
        loss: f64,
    },
    /// An epoch finished.
    Epoch(&'a EpochReport),
    /// The training loop ended (the export follows).
    Trained,
}

/// A trained, exported segmenter.
#[derive(Debug, Clone)]
pub struct Trained {
    /// The ONNX file.
    pub onnx: PathBuf,
    /// Its `manifest.toml`.
    pub manifest: PathBuf,
    /// The training loop's summary (`None` with [`Run::export_only`]).
    pub summary: Option<Summary>,
}

impl Trained {
    /// The segmenter folder (`freespace serve --segmenter`, [`install`]).
    pub fn folder(&self) -> &Path {
        self.manifest.parent().unwrap_or(Path::new("."))
    }
}

/// A recipe whose models and settings were checked ([`Recipe::check`]), ready for frames.
pub struct Checked<'r> {
    recipe: &'r Recipe,
    models_dir: PathBuf,
    deeplab: Option<DeeplabBase>,
    effnet: Option<EffnetBase>,
}

fn output_stride(px: usize) -> OutputStride {
    if px == 16 {
        OutputStride::Sixteen
    } else {
        OutputStride::Eight
    }
}

impl Recipe {
    /// The deployed recipe ([`Recipe::default`]).
    pub fn deployed() -> Self {
        Self::default()
    }

    fn effnet_config(&self) -> freespace_train::efficientnet::EffnetConfig {
        freespace_train::efficientnet::EffnetConfig {
            train_from_block: self
                .train_from_block
                .unwrap_or(freespace_train::efficientnet::DEFAULT_TRAIN_FROM),
            head_dim: self.head_dim,
        }
    }

    /// What makes a frozen head's tensors mean the same thing in another run: the features
    /// model, the size, the output stride, the head width and the fit (JSON, in a
    /// [`HEAD_FILE`]'s metadata).
    fn head_key(&self) -> String {
        serde_json::json!({
            "arch": self.arch.name(),
            "features": self.features,
            "size": self.size,
            "output_stride": self.output_stride,
            "head_dim": self.head_dim,
            "fit": match self.fit { Fit::Stretch => "stretch", Fit::Letterbox => "letterbox" },
        })
        .to_string()
    }

    /// The head file of `init` (a segmenter folder or a head file).
    fn head_file(init: &Path) -> PathBuf {
        if init.is_dir() {
            init.join(HEAD_FILE)
        } else {
            init.to_path_buf()
        }
    }

    /// Whether `init` (a segmenter folder or a [`HEAD_FILE`]) holds a head of this recipe's
    /// architecture, so that [`Recipe::init`] can warm-start from it: `Ok(())`, or why not
    /// (no head file, a head of other settings).
    pub fn head_matches(&self, init: &Path) -> std::result::Result<(), String> {
        if self.arch != Arch::FrozenHead {
            return Err(format!("a warm start needs --arch frozen-head, not {}", self.arch.name()));
        }
        let file = Self::head_file(init);
        let (_, meta) = freespace_train::params::read_safetensors(&file).map_err(|e| match e {
            TrainError::Io { .. } => format!("{} has no trained head ({HEAD_FILE}): a segmenter this recipe did not write", init.display()),
            e => e.to_string(),
        })?;
        match meta.get("freespace_head") {
            Some(k) if *k == self.head_key() => Ok(()),
            Some(k) => Err(format!("{}: a head of other settings ({k}), this recipe's: {}", file.display(), self.head_key())),
            None => Err(format!("{}: no `freespace_head` settings in its metadata", file.display())),
        }
    }

    /// This recipe warm-started from the head of the segmenter folder `folder` when it is one
    /// of this recipe's architecture ([`Recipe::head_matches`]), else `None` (train from the
    /// seed's initialisation).
    pub fn warm_started_from(&self, folder: &Path) -> Option<Recipe> {
        self.head_matches(folder).ok().map(|()| Recipe {
            init: Some(Self::head_file(folder)),
            ..self.clone()
        })
    }

    /// Checks the settings and opens the models of `models_dir` they need, before any frame
    /// is read: a features model that cannot serve the size, a base model that is missing or
    /// not a DeepLab, settings of another arch.
    pub fn check(&self, models_dir: &Path) -> Result<Checked<'_>> {
        let invalid = |m: String| Err(RecipeError::Invalid(m));
        if self.size == 0 || (self.arch == Arch::SegformerB0 && !self.size.is_multiple_of(32)) {
            return invalid(format!(
                "--size must be a positive multiple of 32 (got {})",
                self.size
            ));
        }
        if self.ade_head && self.arch != Arch::SegformerB0 {
            return invalid("--ade-head applies to --arch segformer-b0 (the frozen head has no pretrained classifier)".into());
        }
        if ![8, 16].contains(&self.output_stride) {
            return invalid(format!(
                "--output-stride: expected 8 or 16, got {}",
                self.output_stride
            ));
        }
        let deeplab = if self.arch == Arch::DeeplabV3Ade {
            freespace_train::deeplab::check_size(self.size)
                .map_err(|e| RecipeError::Invalid(format!("--size: {e}")))?;
            if self.fit == Fit::Stretch {
                return invalid("--arch deeplabv3-ade trains letterboxed, as its prior's input policy; drop --fit stretch".into());
            }
            if self.init.is_some() {
                return invalid("--init is for segformer-b0; --arch deeplabv3-ade starts from --base".into());
            }
            Some(freespace_onnx::deeplab::open_base(&models_dir.join(&self.base)).map_err(RecipeError::Model)?)
        } else {
            None
        };
        if self.arch == Arch::FrozenHead {
            let dir = models_dir.join(&self.features);
            let manifest =
                frozen_head::check_with(&dir, self.size, output_stride(self.output_stride))?;
            if let Some(es) = self.export_size {
                frozen_head::check_export_size(&dir, &manifest, es)?;
            }
            if let Some(init) = &self.init {
                self.head_matches(init)
                    .map_err(|e| RecipeError::Invalid(format!("--init (warm start): {e}")))?;
            }
        } else if self.export_size.is_some() || self.output_stride != 8 {
            return invalid("--export-size and --output-stride apply to --arch frozen-head".into());
        }
        let effnet = if self.arch == Arch::EfficientnetLite0 {
            freespace_train::efficientnet::check_size(self.size)
                .map_err(|e| RecipeError::Invalid(format!("--size: {e}")))?;
            self.effnet_config().validate()?;
            if self.init.is_some() {
                return invalid("--init is for segformer-b0; --arch efficientnet-lite0 starts from --features".into());
            }
            Some(
                freespace_onnx::efficientnet::finetune::open_base(
                    &models_dir.join(&self.features),
                    self.size,
                )
                .map_err(RecipeError::Model)?,
            )
        } else {
            None
        };
        if self.schedule.batch == 0 || self.schedule.epochs == 0 {
            return invalid("--batch and --epochs must be at least 1".into());
        }
        Ok(Checked {
            recipe: self,
            models_dir: models_dir.to_path_buf(),
            deeplab,
            effnet,
        })
    }

    /// [`Recipe::check`] then [`Checked::train`] in a work folder: the model goes to
    /// `work/model/model.onnx` (+ `manifest.toml`), checkpoints to `work/checkpoints`, the
    /// recipe to `work/recipe.json`. A folder holding a run of this recipe is resumed from its
    /// last finished epoch (the same model as an uninterrupted run); one of another recipe is
    /// refused. `samples` are all training frames (no validation: the deployed recipe keeps
    /// the epoch with the lowest training loss).
    pub fn train_in(
        &self,
        models_dir: &Path,
        work: &Path,
        samples: &[Sample],
        opts: &InFolder,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<Trained> {
        let checked = self.check(models_dir)?;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| RecipeError::Io { path, source }
        };
        std::fs::create_dir_all(work).map_err(io(work))?;
        let rfile = work.join("recipe.json");
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| RecipeError::Invalid(format!("recipe: {e}")))?;
        let ckpt = work.join("checkpoints");
        let resume = ckpt.join("last.safetensors").is_file();
        match std::fs::read_to_string(&rfile) {
            Ok(old) if resume && old != text => {
                return Err(RecipeError::Invalid(format!(
                    "{} holds a run of another recipe ({}); remove the folder or use another",
                    work.display(),
                    rfile.display()
                )))
            }
            _ => std::fs::write(&rfile, &text).map_err(io(&rfile))?,
        }
        let run = Run {
            models_dir: models_dir.to_path_buf(),
            out: work.join("model").join("model.onnx"),
            checkpoints: ckpt,
            resume,
            stop_after: opts.stop_after,
            threads: opts.threads,
            export_only: false,
            cancel: opts.cancel.clone(),
        };
        checked.train(samples, &[], &run, on)
    }
}

/// Options of [`Recipe::train_in`].
#[derive(Debug, Clone, Default)]
pub struct InFolder {
    /// ONNX Runtime threads for feature caching (0 = one per core).
    pub threads: usize,
    /// Stop after this many epochs in this call.
    pub stop_after: Option<usize>,
    /// Set it to stop before the next batch; a later call resumes.
    pub cancel: Option<Arc<AtomicBool>>,
}

impl Checked<'_> {
    /// Trains on `train` (choosing the epoch on `val` when it is not empty, else by the
    /// lowest training loss), exports the best epoch as `run.out` with its segmenter manifest,
    /// and reports progress to `on`.
    pub fn train(
        &self,
        train: &[Sample],
        val: &[Sample],
        run: &Run,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<Trained> {
        if let Some(dir) = run.out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| RecipeError::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let r = self.recipe;
        let (manifest, summary) = match r.arch {
            Arch::FrozenHead => self.frozen_head(train, val, run, on)?,
            Arch::DeeplabV3Ade => self.deeplab(train, val, run, on)?,
            Arch::EfficientnetLite0 => self.effnet(train, val, run, on)?,
            Arch::SegformerB0 => self.segformer(train, val, run, on)?,
        };
        Ok(Trained {
            onnx: run.out.clone(),
            manifest,
            summary,
        })
    }

    fn train_config(&self, run: &Run) -> TrainConfig {
        let s = &self.recipe.schedule;
        TrainConfig {
            epochs: s.epochs,
            batch: s.batch,
            lr: s.lr,
            weight_decay: s.weight_decay,
            momentum: 0.9,
            seed: self.recipe.seed,
            patience: s.patience,
            checkpoint_dir: run.checkpoints.clone(),
            arch: self.recipe.arch.name().into(),
            stop_after: run.stop_after,
            min_certainty: s.min_certainty,
            cancel: run.cancel.clone(),
        }
    }

    /// The training loop (unless `export_only`), then the best checkpoint loaded into `p`.
    fn fit(
        &self,
        task: &dyn trainer::Task,
        p: &Params,
        run: &Run,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<Option<Summary>> {
        let summary = if run.export_only {
            None
        } else {
            let tc = self.train_config(run);
            let s = trainer::train(task, p, &tc, run.resume, &mut |e| match e {
                Event::Batch(epoch, batch, per_epoch, loss) => on(Progress::Batch {
                    epoch,
                    batch,
                    per_epoch,
                    epochs: tc.epochs,
                    loss,
                }),
                Event::Epoch(r) => on(Progress::Epoch(r)),
            })?;
            on(Progress::Trained);
            if s.stopped_early {
                on(Progress::Note(&format!("early stop (patience {})", tc.patience)));
            }
            match s.best {
                // Without a validation set the trainer ranks epochs by (negated) training loss.
                Some((_, e)) if task.val_len() == 0 => on(Progress::Note(&format!(
                    "best epoch {} (lowest training loss; no validation set)",
                    e + 1
                ))),
                Some((b, e)) => on(Progress::Note(&format!(
                    "best epoch {} (val IoU {b:.4})",
                    e + 1
                ))),
                None => {}
            }
            Some(s)
        };
        let best = run.checkpoints.join("best.safetensors");
        trainer::load_weights(p, &best).map_err(|e| {
            RecipeError::Train(TrainError::Checkpoint(format!(
                "loading the best checkpoint: {e}"
            )))
        })?;
        Ok(summary)
    }

    fn frozen_head(
        &self,
        train: &[Sample],
        val: &[Sample],
        run: &Run,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<(PathBuf, Option<Summary>)> {
        let r = self.recipe;
        let cfg = FrozenHeadConfig {
            features_dir: self.models_dir.join(&r.features),
            size: r.size,
            views: r.views,
            head_dim: r.head_dim,
            seed: r.seed,
            threads: run.threads,
            fit: r.fit,
            export_size: r.export_size,
            output_stride: output_stride(r.output_stride),
        };
        let prepared = frozen_head::prepare(&cfg, train, val)?;
        on(Progress::Note(&format!(
            "cached {} feature views in {:.1} s ({:.1} ms each)",
            prepared.views_cached,
            prepared.cache_s,
            prepared.cache_s * 1e3 / prepared.views_cached.max(1) as f64
        )));
        let shapes: Vec<String> = prepared
            .feature_shapes
            .iter()
            .map(|d| format!("{d:?}"))
            .collect();
        on(Progress::Note(&format!(
            "features {}: {}",
            r.features,
            shapes.join(" ")
        )));
        if let Some(side) = prepared.backbone.resized_from() {
            on(Progress::Note(&format!(
                "features {}: the DeepLab graph (fixed at {side}²) rewritten to {}² at output stride {}",
                r.features,
                r.size,
                prepared.backbone.output_stride().pixels()
            )));
        }
        on(Progress::Note(&format!(
            "frozen head: {} trainable parameters",
            prepared.params.count_trainable()
        )));
        if let Some(init) = &r.init {
            // Checked in `check`: a head of these settings (a resumed run loads its own last
            // epoch over it).
            let file = Recipe::head_file(init);
            trainer::load_weights(&prepared.params, &file)?;
            on(Progress::Note(&format!("warm start from {}", file.display())));
        }
        let summary = self.fit(&prepared.task, &prepared.params, run, on)?;
        let manifest = frozen_head::export(&prepared, &r.features, &run.out)?;
        let head = manifest.parent().unwrap_or(Path::new(".")).join(HEAD_FILE);
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("freespace_head".to_string(), r.head_key());
        freespace_train::params::save_safetensors(&head, &prepared.params.to_host()?, meta)?;
        Ok((manifest, summary))
    }

    fn deeplab(
        &self,
        train: &[Sample],
        val: &[Sample],
        run: &Run,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<(PathBuf, Option<Summary>)> {
        use freespace_train::deeplab::{DeeplabConfig, DeeplabTask};
        let r = self.recipe;
        let base = self
            .deeplab
            .as_ref()
            .ok_or_else(|| RecipeError::Invalid("deeplab base model not checked".into()))?;
        let cfg = DeeplabConfig {
            free_classes: base.free_classes.clone(),
            train_from_block: r
                .train_from_block
                .unwrap_or(freespace_train::deeplab::DEFAULT_TRAIN_FROM),
        };
        let p = cfg.load(&base.tensors)?;
        on(Progress::Note(&format!(
            "DeepLabV3-ADE from {}: {} of {} parameters trainable (blocks {}+, ASPP, decoder, classifier); free = ADE20K classes {:?}",
            base.onnx.display(),
            p.count_trainable(),
            p.iter().map(|(_, v)| v.elem_count()).sum::<usize>(),
            cfg.train_from_block,
            cfg.free_classes
        )));
        let task = DeeplabTask {
            net: &cfg,
            train,
            val,
            size: r.size,
            aug: Augment::TRAIN,
            fit: Fit::Letterbox,
        };
        let summary = self.fit(&task, &p, run, on)?;
        let manifest =
            freespace_onnx::deeplab::export_folder(base, &cfg, &p.to_host()?, r.size, &run.out)
                .map_err(|e| RecipeError::Export(e.to_string()))?;
        Ok((manifest, summary))
    }

    fn effnet(
        &self,
        train: &[Sample],
        val: &[Sample],
        run: &Run,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<(PathBuf, Option<Summary>)> {
        use freespace_train::efficientnet::{EffnetTask, ViewConfig};
        let r = self.recipe;
        let base = self
            .effnet
            .as_ref()
            .ok_or_else(|| RecipeError::Invalid("efficientnet base model not checked".into()))?;
        let cfg = r.effnet_config();
        let p = cfg.load(&base.tensors, r.seed)?;
        on(Progress::Note(&format!(
            "EfficientNet-Lite0 from {}: {} of {} parameters trainable (blocks {}+ and the head; batch norm folded, frozen)",
            base.onnx.display(),
            p.count_trainable(),
            p.iter().map(|(_, v)| v.elem_count()).sum::<usize>(),
            cfg.train_from_block,
        )));
        let summary = if run.export_only {
            self.fit(&NoTask, &p, run, on)?
        } else {
            let t = std::time::Instant::now();
            let vc = ViewConfig {
                size: r.size,
                views: r.views,
                fit: r.fit,
                seed: r.seed,
            };
            let task = EffnetTask::prepare(&cfg, &p, train, val, vc)?;
            let n = task.train.iter().map(Vec::len).sum::<usize>() + task.val.len();
            let frozen = match cfg.train_from_block {
                0 => "nothing frozen".to_string(),
                1 => "frozen: the stem and block 0".to_string(),
                b => format!("frozen: the stem and blocks 0–{}", b - 1),
            };
            on(Progress::Note(&format!(
                "cached {n} views ({frozen}) in {:.1} s",
                t.elapsed().as_secs_f64()
            )));
            self.fit(&task, &p, run, on)?
        };
        let manifest = freespace_onnx::efficientnet::finetune::export_folder(
            base,
            &p.to_host()?,
            r.size,
            r.fit,
            cfg.train_from_block,
            &run.out,
        )
        .map_err(|e| RecipeError::Export(e.to_string()))?;
        Ok((manifest, summary))
    }

    fn segformer(
        &self,
        train: &[Sample],
        val: &[Sample],
        run: &Run,
        on: &mut dyn FnMut(Progress<'_>),
    ) -> Result<(PathBuf, Option<Summary>)> {
        let r = self.recipe;
        let cfg = if r.ade_head {
            SegformerConfig::b0_ade(ADE20K_WALKABLE.iter().map(|c| c - 1).collect())
        } else {
            SegformerConfig::b0(2)
        };
        let p = cfg.init(r.seed)?;
        if let Some(init) = &r.init {
            let (loaded, skipped) = p.clone().load_safetensors(init).map_err(|e| {
                RecipeError::Model(format!("loading {}: {e}", init.display()))
            })?;
            on(Progress::Note(&format!(
                "{}: {} tensors loaded, {} skipped",
                init.display(),
                loaded.len(),
                skipped.len()
            )));
            if r.ade_head && !loaded.iter().any(|n| n == "decode_head.classifier.weight") {
                return Err(RecipeError::Model(format!(
                    "--ade-head: {} has no 150-class ADE20K classifier (decode_head.classifier.weight [150, 256]); use the safetensors of nvidia/segformer-b0-finetuned-ade-512-512, or drop --ade-head",
                    init.display()
                )));
            }
        }
        on(Progress::Note(&format!(
            "SegFormer-B0: {} trainable parameters",
            p.count_trainable()
        )));
        let task = SegformerTask {
            net: &cfg,
            train,
            val,
            size: r.size,
            aug: Augment::TRAIN,
            fit: r.fit,
        };
        let summary = self.fit(&task, &p, run, on)?;
        let model = export_segformer(&cfg, &p.to_host()?, r.size)
            .map_err(|e| RecipeError::Export(e.to_string()))?;
        model.save(&run.out).map_err(|e| RecipeError::Export(format!("writing {}: {e}", run.out.display())))?;
        let file = run
            .out
            .file_name()
            .and_then(|f| f.to_str())
            .unwrap_or("model.onnx");
        let mut manifest = segformer_manifest(file, r.size);
        manifest.input.fit = manifest_fit(r.fit);
        let dir = run
            .out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let manifest = manifest
            .save(dir)
            .map_err(|e| RecipeError::Export(format!("writing {}: {e}", dir.display())))?;
        Ok((manifest, summary))
    }
}

/// The task of an export-only run: never trained on.
struct NoTask;

impl trainer::Task for NoTask {
    fn train_len(&self) -> usize {
        0
    }
    fn val_len(&self) -> usize {
        0
    }
    fn train_batch(
        &self,
        _: &Params,
        _: &[usize],
        _: &mut freespace_train::rng::Rng,
    ) -> std::result::Result<(freespace_train::candle_core::Tensor, Vec<u8>, usize), TrainError> {
        Err(TrainError::Config("export only: nothing to train".into()))
    }
    fn val_item(&self, _: &Params, _: usize) -> std::result::Result<(Vec<u8>, Vec<u8>), TrainError> {
        Err(TrainError::Config("export only: nothing to validate".into()))
    }
}

#[cfg(test)]
mod tests;
