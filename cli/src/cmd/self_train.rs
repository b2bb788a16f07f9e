//! `freespace self-train`: label a folder of photos, train the frozen-backbone head on those
//! automatic masks, and relabel every photo with the trained head — the paper's
//! "pseudo-masks → segmenter" step applied to the photos themselves (transductive
//! self-training). No ground truth is read anywhere: the epoch is chosen by agreement with the
//! automatic masks of a held-out share of the photos.
//!
//! It composes the `label` step (a typed [`LabelRequest`] through the same policy as `label`
//! and `serve`) and the `train` step (typed [`TrainArgs`], `train`'s defaults and checks);
//! work products go to `<out>/self-train/`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
#[cfg(test)]
use clap::FromArgMatches;

use freespace_labeller::policy::{LabelRequest, ModelChoice};

use super::label::{self, LabelIo};
use super::train::{self, Arch, TrainArgs};
use super::ModelsDir;

/// `freespace self-train`.
#[derive(Debug, Args)]
pub struct SelfTrainArgs {
    /// Folder of photos (PNG, JPEG).
    images: PathBuf,
    /// Output folder for the final masks (`<stem>.png`, 0/255, input resolution); the first
    /// pass, the held-out lists and the trained model go to `<out>/self-train/`.
    #[arg(long)]
    out: PathBuf,
    /// Semantic-prior model for the first pass ("none": depth + features only).
    #[arg(long, default_value = "none")]
    semantic_prior: String,
    /// Depth model for the first pass ("none" for RGB-only; default the policy's choice
    /// without a semantic prior, the float PyDNet++).
    #[arg(long)]
    depth_model: Option<String>,
    /// Features model the head is trained on (a `cnn_map` model folder).
    #[arg(long, default_value = "efficientnet_lite0")]
    features: String,
    /// Share of the photos held out to choose the epoch (by IoU against their first-pass masks).
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    /// Epochs (early stopping with patience 10 on the held-out share).
    #[arg(long, default_value_t = 50)]
    epochs: usize,
    /// Seed of the held-out draw and of the training.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Threads for the training (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
    #[command(flatten)]
    models: ModelsDir,
}

#[cfg(test)]
fn parse<T: Args + FromArgMatches>(name: &'static str, argv: &[String]) -> Result<T> {
    let cmd = T::augment_args(clap::Command::new(name).no_binary_name(true));
    let m = cmd
        .try_get_matches_from(argv)
        .with_context(|| format!("building the {name} step"))?;
    Ok(T::from_arg_matches(&m)?)
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// A deterministic, seeded order of the stems (FNV-1a of seed and stem).
fn shuffled(mut stems: Vec<String>, seed: u64) -> Vec<String> {
    let key = |st: &str| {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
        for b in st.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        h
    };
    stems.sort_by_key(|st| (key(st), st.clone()));
    stems
}

/// Runs `freespace self-train`.
pub fn run(a: SelfTrainArgs) -> Result<()> {
    if !a.images.is_dir() {
        bail!("{} is not a folder of photos", a.images.display());
    }
    if !(a.holdout > 0.0 && a.holdout < 1.0) {
        bail!("--holdout must be between 0 and 1 (exclusive), got {}", a.holdout);
    }
    let work = a.out.join("self-train");
    let pass1 = work.join("pass1");

    // The training settings, checked before any photo is labelled (a features model the head
    // cannot use is an error now, not after the first pass).
    let (fit_list, hold_list) = (work.join("fit.txt"), work.join("holdout.txt"));
    let model = work.join("model").join("model.onnx");
    let train_args = TrainArgs {
        list: Some(fit_list.clone()),
        val_images: Some(a.images.clone()),
        val_masks: Some(pass1.clone()),
        val_list: Some(hold_list.clone()),
        arch: Arch::FrozenHead,
        features: a.features.clone(),
        epochs: a.epochs,
        seed: a.seed,
        predict: Some(a.images.clone()),
        predict_out: Some(a.out.clone()),
        threads: a.threads,
        models: a.models.clone(),
        ..TrainArgs::new(a.images.clone(), pass1.clone(), model.clone())
    };
    train_args.recipe().check(&a.models.dir())?;
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;

    // 1. Automatic masks (resumable: existing masks are kept), the default mode.
    eprintln!("self-train 1/3: labelling {} → {}", a.images.display(), pass1.display());
    let io = LabelIo {
        images: vec![a.images.clone()],
        out: pass1.clone(),
        depth_dir: None,
        overlays: None,
        probabilities: None,
        models_dir: a.models.dir(),
        jobs: 1,
        force: false,
    };
    let req = LabelRequest {
        semantic_prior: ModelChoice::from_arg(Some(&a.semantic_prior)),
        depth: ModelChoice::from_arg(a.depth_model.as_deref()),
        ..LabelRequest::default()
    };
    let all_ok = label::run_label(&io, &req)?;
    if !all_ok {
        eprintln!("self-train: some photos could not be labelled; they are left out");
    }

    // 2. Held-out split over the photos that have a first-pass mask.
    let stems = freespace_labeller::eval::png_stems(&pass1)?;
    if stems.len() < 2 {
        bail!(
            "self-train needs at least 2 labelled photos, found {} in {}",
            stems.len(),
            pass1.display()
        );
    }
    let order = shuffled(stems, a.seed);
    let n_hold = ((order.len() as f64 * a.holdout).round() as usize).clamp(1, order.len() - 1);
    let (hold, fit) = order.split_at(n_hold);
    std::fs::write(&fit_list, fit.join("\n") + "\n")?;
    std::fs::write(&hold_list, hold.join("\n") + "\n")?;
    eprintln!(
        "self-train 2/3: training the frozen-head on {} photos' automatic masks, choosing the epoch on {} held-out ones",
        fit.len(),
        hold.len()
    );

    // 3. Train, export, and segment every photo with the exported model.
    train::run(train_args)?;
    eprintln!(
        "self-train 3/3: masks in {}; model folder {} (servable with `freespace serve --segmenter`)",
        a.out.display(),
        model.parent().map(s).unwrap_or_default()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_seeded_and_deterministic() {
        let stems: Vec<String> = (0..20).map(|i| format!("p{i}")).collect();
        let a = shuffled(stems.clone(), 1);
        assert_eq!(a, shuffled(stems.clone(), 1));
        assert_ne!(a, shuffled(stems.clone(), 2));
        let mut sorted = a.clone();
        sorted.sort();
        let mut orig = stems;
        orig.sort();
        assert_eq!(sorted, orig);
    }

    #[test]
    fn bad_arguments_are_clear_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let argv = |extra: &[&str]| -> Vec<String> {
            let mut v = vec![s(tmp.path()), "--out".into(), s(&tmp.path().join("o"))];
            v.extend(extra.iter().map(|x| x.to_string()));
            v
        };
        let a: SelfTrainArgs = parse("self-train", &argv(&["--holdout", "1.5"])).unwrap();
        assert!(run(a).unwrap_err().to_string().contains("--holdout"));
        let a: SelfTrainArgs = parse("self-train", &argv(&[])).unwrap();
        let a = SelfTrainArgs { images: tmp.path().join("missing"), ..a };
        assert!(run(a).unwrap_err().to_string().contains("not a folder"));
    }
}
