//! The training loop: SGD with momentum and weight decay (PyTorch semantics), polynomial
//! learning-rate decay, pixel-wise cross-entropy on logits bilinearly upsampled to the label
//! size — against soft targets, each pixel weighted by its certainty
//! ([`crate::data::target_weight`]) — validation IoU per epoch, early stopping, checkpoints
//! and resume.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::data::{iou, target_prob, target_weight, Fit};
use crate::ops;
use crate::params::{read_safetensors, save_safetensors, Params};
use crate::rng::Rng;
use crate::segformer::Mode;
use crate::TrainError;

/// What a model must provide to be trained.
pub trait Task {
    /// Training items.
    fn train_len(&self) -> usize;
    /// Validation items.
    fn val_len(&self) -> usize;
    /// Logits `[B,K,h,w]` and target bytes `[B,S,S]` (row-major, [`crate::data`]'s encoding)
    /// of a training batch.
    fn train_batch(
        &self,
        p: &Params,
        idx: &[usize],
        rng: &mut Rng,
    ) -> Result<(Tensor, Vec<u8>, usize), TrainError>;
    /// Predicted 0/1 mask and reference target bytes of validation item `i` (same size).
    fn val_item(&self, p: &Params, i: usize) -> Result<(Vec<u8>, Vec<u8>), TrainError>;
}

/// Hyper-parameters.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// Epochs.
    pub epochs: usize,
    /// Batch size.
    pub batch: usize,
    /// Base learning rate.
    pub lr: f64,
    /// Weight decay (L2, added to the gradient).
    pub weight_decay: f64,
    /// Momentum.
    pub momentum: f64,
    /// Seed (shuffling, augmentation; initialisation is seeded by the caller).
    pub seed: u64,
    /// Stop after this many epochs without a better validation IoU (0 = never).
    pub patience: usize,
    /// Folder for `last.safetensors` (resume) and `best.safetensors`.
    pub checkpoint_dir: PathBuf,
    /// Architecture tag stored in checkpoints (resume refuses another).
    pub arch: String,
    /// Stop after this many epochs in this call (the schedule still spans `epochs`; resume
    /// continues it), for time-boxed runs.
    pub stop_after: Option<usize>,
    /// Pixels whose target certainty `|2p − 1|` is below this get no loss (0 = keep every
    /// pixel, weighted by its certainty; hard masks have certainty 1).
    pub min_certainty: f32,
    /// Set to `true` (from another thread, a signal handler or a progress callback) to stop
    /// before the next batch with [`TrainError::Cancelled`]; `last.safetensors` then holds the
    /// last finished epoch, which a resumed run continues from.
    pub cancel: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl TrainConfig {
    fn cancelled(&self) -> bool {
        self.cancel
            .as_ref()
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed))
    }
}

/// Per-epoch report.
#[derive(Debug, Clone)]
pub struct EpochReport {
    /// 0-based epoch.
    pub epoch: usize,
    /// Mean training loss.
    pub loss: f64,
    /// Mean validation IoU (`None` without a validation set).
    pub val_iou: Option<f64>,
    /// Training images per second.
    pub images_per_s: f64,
    /// Whether this epoch is the best so far.
    pub best: bool,
}

/// Progress events.
pub enum Event<'a> {
    /// A batch finished: `(epoch, batch index, batches per epoch, loss)`.
    Batch(usize, usize, usize, f64),
    /// An epoch finished.
    Epoch(&'a EpochReport),
}

/// Summary of a run.
#[derive(Debug, Clone)]
pub struct Summary {
    /// Reports of the epochs run in this call.
    pub epochs: Vec<EpochReport>,
    /// Best validation IoU and its epoch.
    pub best: Option<(f64, usize)>,
    /// Whether early stopping ended the run.
    pub stopped_early: bool,
}

/// Weighted mean pixel cross-entropy of two-class `logits` `[B,2,h,w]` against soft target
/// bytes `[B,S,S]`: `−Σ w (p log q₁ + (1 − p) log q₀) / Σ w`, with `p` the target's
/// free-space probability and `w` its [`target_weight`]. For 0/1 masks this is the plain mean
/// cross-entropy; a batch with no weight left has loss 0.
pub fn cross_entropy(
    logits: &Tensor,
    targets: &[u8],
    size: usize,
    min_certainty: f32,
) -> Result<Tensor, TrainError> {
    let (b, k, _, _) = logits.dims4()?;
    if k != 2 {
        return Err(TrainError::Config(format!(
            "soft-target cross-entropy needs 2 classes, the model has {k}"
        )));
    }
    let n = size * size;
    if targets.len() != b * n {
        return Err(TrainError::Config(format!(
            "{} target pixels for a batch of {b} × {size}²",
            targets.len()
        )));
    }
    let up = ops::upsample_bilinear(logits, size, size)?;
    let logp = ops::log_softmax_dim1(&up)?;
    let mut soft = vec![0f32; b * k * n];
    let mut total = 0f64;
    for bi in 0..b {
        for px in 0..n {
            let v = targets[bi * n + px];
            let w = target_weight(v, min_certainty);
            if w == 0.0 {
                continue;
            }
            let p = target_prob(v).unwrap_or(0.0);
            soft[(bi * k) * n + px] = w * (1.0 - p);
            soft[(bi * k + 1) * n + px] = w * p;
            total += w as f64;
        }
    }
    let oh = Tensor::from_vec(soft, (b, k, size, size), &Device::Cpu)?.to_dtype(logp.dtype())?;
    Ok(((logp * oh)?.sum_all()? * (-1.0 / total.max(1e-12)))?)
}

/// Arg-max class mask (0/1 for two classes) of logits `[1,K,h,w]` upsampled to `size`².
pub fn predict_mask(
    logits: &Tensor,
    size_h: usize,
    size_w: usize,
    free_class: usize,
) -> Result<Vec<u8>, TrainError> {
    let up = ops::upsample_bilinear(logits, size_h, size_w)?;
    let am = up.argmax(1)?.flatten_all()?.to_vec1::<u32>()?;
    Ok(am
        .into_iter()
        .map(|c| u8::from(c as usize == free_class))
        .collect())
}

fn momentum_name(n: &str) -> String {
    format!("optimizer.momentum.{n}")
}

/// Trains `p` on `task`; resumes from `checkpoint_dir/last.safetensors` when `resume`.
pub fn train(
    task: &dyn Task,
    p: &Params,
    cfg: &TrainConfig,
    resume: bool,
    on: &mut dyn FnMut(Event<'_>),
) -> Result<Summary, TrainError> {
    if task.train_len() == 0 || cfg.batch == 0 {
        return Err(TrainError::Config(
            "nothing to train: no training items or batch 0".into(),
        ));
    }
    std::fs::create_dir_all(&cfg.checkpoint_dir).map_err(|e| TrainError::Io {
        path: cfg.checkpoint_dir.clone(),
        source: e,
    })?;
    let last = cfg.checkpoint_dir.join("last.safetensors");
    let best_path = cfg.checkpoint_dir.join("best.safetensors");
    let mut mom: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut start = 0usize;
    let mut best: Option<(f64, usize)> = None;
    let mut bad = 0usize;
    if resume {
        let (tensors, meta) = read_safetensors(&last)?;
        if meta.get("arch").map(String::as_str) != Some(cfg.arch.as_str()) {
            return Err(TrainError::Checkpoint(format!(
                "{} was written for arch {:?}, not {:?}",
                last.display(),
                meta.get("arch"),
                cfg.arch
            )));
        }
        let by = by_name(&tensors);
        set_params(p, &by, &last)?;
        for (n, _) in p.iter() {
            if let Some((ms, md)) = by.get(momentum_name(n).as_str()) {
                mom.insert(
                    n.clone(),
                    Tensor::from_vec((*md).clone(), ms.as_slice(), &Device::Cpu)?,
                );
            }
        }
        let num = |k: &str| meta.get(k).and_then(|v| v.parse::<f64>().ok());
        start = num("epoch").map(|e| e as usize + 1).unwrap_or(0);
        if let (Some(b), Some(e)) = (num("best_iou"), num("best_epoch")) {
            best = Some((b, e as usize));
        }
        bad = num("bad_epochs").unwrap_or(0.0) as usize;
    }
    let per_epoch = task.train_len().div_ceil(cfg.batch);
    let total = (cfg.epochs * per_epoch).max(1);
    let mut reports = Vec::new();
    let mut stopped_early = false;
    for epoch in start..cfg.epochs {
        let t0 = std::time::Instant::now();
        let mut rng = Rng::stream(cfg.seed, epoch as u64 + 1);
        let mut order: Vec<usize> = (0..task.train_len()).collect();
        rng.shuffle(&mut order);
        let mut loss_sum = 0.0;
        for (bi, idx) in order.chunks(cfg.batch).enumerate() {
            if cfg.cancelled() {
                return Err(TrainError::Cancelled);
            }
            let it = epoch * per_epoch + bi;
            let lr = cfg.lr * (1.0 - it as f64 / total as f64).max(0.0).powf(0.9);
            let (logits, targets, size) = task.train_batch(p, idx, &mut rng)?;
            let loss = cross_entropy(&logits, &targets, size, cfg.min_certainty)?;
            let l = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            if !l.is_finite() {
                return Err(TrainError::Config(format!(
                    "loss became {l} at epoch {epoch} batch {bi}; lower --lr"
                )));
            }
            let grads = loss.backward()?;
            for (n, v) in p.trainable() {
                let Some(g) = grads.get(v.as_tensor()) else {
                    continue;
                };
                // Detached throughout: a gradient can carry its backward graph, and keeping it
                // in the momentum buffer would keep every step's graph alive.
                let g = (g.detach() + (v.as_tensor().detach() * cfg.weight_decay)?)?;
                let m = match mom.get(n) {
                    Some(m) => ((m * cfg.momentum)? + g)?,
                    None => g,
                }
                .detach();
                v.set(&(v.as_tensor().detach() - (&m * lr)?)?.detach())?;
                mom.insert(n.clone(), m);
            }
            loss_sum += l * idx.len() as f64;
            on(Event::Batch(epoch, bi, per_epoch, l));
        }
        let secs = t0.elapsed().as_secs_f64();
        let val_iou = if task.val_len() > 0 {
            let mut s = 0.0;
            for i in 0..task.val_len() {
                let (pr, gt) = task.val_item(p, i)?;
                s += iou(&pr, &gt);
            }
            Some(s / task.val_len() as f64)
        } else {
            None
        };
        let score = val_iou.unwrap_or(-loss_sum);
        let is_best = best.is_none_or(|(b, _)| score > b);
        if is_best {
            best = Some((score, epoch));
            bad = 0;
            save_safetensors(&best_path, &p.to_host()?, meta(cfg, epoch, best, 0))?;
        } else {
            bad += 1;
        }
        let mut all = p.to_host()?;
        for (n, m) in &mom {
            all.push((
                momentum_name(n),
                m.dims().to_vec(),
                m.flatten_all()?.to_vec1::<f32>()?,
            ));
        }
        save_safetensors(&last, &all, meta(cfg, epoch, best, bad))?;
        let r = EpochReport {
            epoch,
            loss: loss_sum / task.train_len() as f64,
            val_iou,
            images_per_s: task.train_len() as f64 / secs.max(1e-9),
            best: is_best,
        };
        on(Event::Epoch(&r));
        reports.push(r);
        if cfg.stop_after.is_some_and(|n| reports.len() >= n) {
            break;
        }
        if cfg.patience > 0 && bad >= cfg.patience {
            stopped_early = true;
            break;
        }
    }
    Ok(Summary {
        epochs: reports,
        best,
        stopped_early,
    })
}

fn meta(
    cfg: &TrainConfig,
    epoch: usize,
    best: Option<(f64, usize)>,
    bad: usize,
) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("arch".into(), cfg.arch.clone());
    m.insert("epoch".into(), epoch.to_string());
    m.insert("seed".into(), cfg.seed.to_string());
    m.insert("bad_epochs".into(), bad.to_string());
    if let Some((b, e)) = best {
        m.insert("best_iou".into(), b.to_string());
        m.insert("best_epoch".into(), e.to_string());
    }
    m
}

/// Loads the weights of a checkpoint (`best.safetensors` or `last.safetensors`) into `p`.
pub fn load_weights(p: &Params, path: &Path) -> Result<(), TrainError> {
    let (tensors, _) = read_safetensors(path)?;
    set_params(p, &by_name(&tensors), path)
}

/// A checkpoint's tensors by name: `(shape, values)`.
fn by_name(tensors: &[(String, Vec<usize>, Vec<f32>)]) -> BTreeMap<&str, (&Vec<usize>, &Vec<f32>)> {
    tensors
        .iter()
        .map(|(n, s, d)| (n.as_str(), (s, d)))
        .collect()
}

/// Sets every parameter of `p` from a checkpoint's tensors; a missing tensor or another shape is
/// an error naming the parameter and the file.
fn set_params(
    p: &Params,
    by: &BTreeMap<&str, (&Vec<usize>, &Vec<f32>)>,
    path: &Path,
) -> Result<(), TrainError> {
    for (n, v) in p.iter() {
        let (s, d) = by
            .get(n.as_str())
            .ok_or_else(|| TrainError::Checkpoint(format!("{} lacks {n}", path.display())))?;
        if s.as_slice() != v.dims() {
            return Err(TrainError::Checkpoint(format!(
                "{n}: shape {s:?} in {}, {:?} in the model",
                path.display(),
                v.dims()
            )));
        }
        v.set(&Tensor::from_vec((*d).clone(), s.as_slice(), &Device::Cpu)?)?;
    }
    Ok(())
}

/// ImageNet mean/std normalisation of CHW [0,1] RGB (SegFormer's `pixel_values`).
pub fn imagenet_normalise(chw: &mut [f32], n: usize) {
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    for k in 0..3 {
        for v in &mut chw[k * n..(k + 1) * n] {
            *v = (*v - MEAN[k]) / STD[k];
        }
    }
}

/// A network trained on photos rendered into views at every batch (SegFormer, DeepLab): its
/// input convention and its forward pass. [`PhotoTask`] does the rest.
pub trait PhotoNet {
    /// Turns a view's CHW `[0, 1]` RGB into the network's input convention.
    fn normalise(&self, chw: &mut [f32]);
    /// Logits `[B, K, h, w]` of an input batch `[B, 3, S, S]`.
    fn forward(&self, p: &Params, x: &Tensor, mode: Mode) -> Result<Tensor, TrainError>;
}

/// The [`Task`] of a [`PhotoNet`]: every batch renders its photos' views afresh (augmented for
/// training, plain for validation).
pub struct PhotoTask<'a, N> {
    /// The network.
    pub net: N,
    /// Training samples.
    pub train: &'a [crate::data::Sample],
    /// Validation samples.
    pub val: &'a [crate::data::Sample],
    /// Square training size.
    pub size: usize,
    /// Augmentation for training.
    pub aug: crate::data::Augment,
    /// Stretch or letterbox (training and validation views, and the export's manifest).
    pub fit: Fit,
}

impl<N: PhotoNet> PhotoTask<'_, N> {
    /// Batch input `[B,3,S,S]` (in the network's convention) and target bytes.
    pub fn input(
        &self,
        items: &[&crate::data::Sample],
        aug: crate::data::Augment,
        rng: &mut Rng,
    ) -> Result<(Tensor, Vec<u8>), TrainError> {
        view_batch(items, self.size, aug, self.fit, rng, &|img| self.net.normalise(img))
    }
}

impl<N: PhotoNet> Task for PhotoTask<'_, N> {
    fn train_len(&self) -> usize {
        self.train.len()
    }
    fn val_len(&self) -> usize {
        self.val.len()
    }
    fn train_batch(
        &self,
        p: &Params,
        idx: &[usize],
        rng: &mut Rng,
    ) -> Result<(Tensor, Vec<u8>, usize), TrainError> {
        let items: Vec<&crate::data::Sample> =
            idx.iter().filter_map(|&i| self.train.get(i)).collect();
        let (x, m) = self.input(&items, self.aug, rng)?;
        Ok((self.net.forward(p, &x, Mode::Train)?, m, self.size))
    }
    fn val_item(&self, p: &Params, i: usize) -> Result<(Vec<u8>, Vec<u8>), TrainError> {
        let s = item(self.val, i, "validation")?;
        let (x, m) = self.input(&[s], crate::data::Augment::NONE, &mut Rng::new(0))?;
        let logits = self.net.forward(p, &x, Mode::Eval)?;
        Ok((predict_mask(&logits, self.size, self.size, 1)?, m))
    }
}

/// SegFormer on photos: the [`Task`] for `--arch segformer-b0`.
pub type SegformerTask<'a> = PhotoTask<'a, &'a crate::segformer::SegformerConfig>;

impl PhotoNet for &crate::segformer::SegformerConfig {
    fn normalise(&self, chw: &mut [f32]) {
        let n = chw.len() / 3;
        imagenet_normalise(chw, n)
    }
    fn forward(&self, p: &Params, x: &Tensor, mode: Mode) -> Result<Tensor, TrainError> {
        crate::segformer::forward(self, p, x, mode)
    }
}

/// Item `i` of `items`, or an error naming the set.
pub fn item<'v, V>(items: &'v [V], i: usize, set: &str) -> Result<&'v V, TrainError> {
    items
        .get(i)
        .ok_or_else(|| TrainError::Config(format!("no {set} item {i}")))
}

/// A task whose views were computed once and cached (the frozen head's feature maps,
/// EfficientNet-Lite0's frozen prefix): each training item has several views, each epoch
/// draws one per item. The blanket [`Task`] does the batching.
pub trait CachedViews {
    /// One cached view.
    type View;
    /// Per training item, its views.
    fn train_views(&self) -> &[Vec<Self::View>];
    /// Per validation item, one plain view.
    fn val_views(&self) -> &[Self::View];
    /// The side of the views' square targets.
    fn label_size(&self) -> usize;
    /// A view's target bytes (`label_size`², [`crate::data`]'s encoding).
    fn target(view: &Self::View) -> &[u8];
    /// Logits `[B, K, h, w]` of a batch of views.
    fn forward(&self, p: &Params, views: &[&Self::View], mode: Mode) -> Result<Tensor, TrainError>;
}

impl<T: CachedViews> Task for T {
    fn train_len(&self) -> usize {
        self.train_views().len()
    }
    fn val_len(&self) -> usize {
        self.val_views().len()
    }
    fn train_batch(
        &self,
        p: &Params,
        idx: &[usize],
        rng: &mut Rng,
    ) -> Result<(Tensor, Vec<u8>, usize), TrainError> {
        let mut views = Vec::with_capacity(idx.len());
        for &i in idx {
            let v = item(self.train_views(), i, "training")?;
            views.push(item(v, rng.below(v.len()), "view")?);
        }
        let masks = views
            .iter()
            .flat_map(|v| T::target(v).iter().copied())
            .collect();
        Ok((self.forward(p, &views, Mode::Train)?, masks, self.label_size()))
    }
    fn val_item(&self, p: &Params, i: usize) -> Result<(Vec<u8>, Vec<u8>), TrainError> {
        let v = item(self.val_views(), i, "validation")?;
        let logits = self.forward(p, &[v], Mode::Eval)?;
        let size = self.label_size();
        Ok((predict_mask(&logits, size, size, 1)?, T::target(v).to_vec()))
    }
}

/// A batch of training views: input `[B,3,S,S]` (each view's CHW `[0,1]` RGB passed through
/// `normalise`, the model's input convention) and the views' target bytes, concatenated.
pub fn view_batch(
    items: &[&crate::data::Sample],
    size: usize,
    aug: crate::data::Augment,
    fit: Fit,
    rng: &mut Rng,
    normalise: &dyn Fn(&mut [f32]),
) -> Result<(Tensor, Vec<u8>), TrainError> {
    let n = size * size;
    let mut x = Vec::with_capacity(items.len() * 3 * n);
    let mut m = Vec::with_capacity(items.len() * n);
    for s in items {
        let (mut img, target) = crate::data::view(s, size, aug, fit, rng);
        normalise(&mut img);
        x.extend(img);
        m.extend(target);
    }
    Ok((Tensor::from_vec(x, (items.len(), 3, size, size), &Device::Cpu)?, m))
}

/// Shared by the architectures' tests: a schedule, and the check that a run resumed half-way
/// gives the weights of one run straight through.
#[cfg(test)]
pub(crate) mod testing {
    use super::*;

    /// A test schedule: `epochs` of `batch` at `lr`, momentum 0.9, weight decay 5e-4, no
    /// patience, checkpoints in `dir`.
    pub fn schedule(dir: &Path, arch: &str, epochs: usize, batch: usize, lr: f64, seed: u64) -> TrainConfig {
        TrainConfig {
            epochs,
            batch,
            lr,
            weight_decay: 5e-4,
            momentum: 0.9,
            seed,
            patience: 0,
            checkpoint_dir: dir.to_path_buf(),
            arch: arch.into(),
            stop_after: None,
            min_certainty: 0.0,
            cancel: None,
        }
    }

    /// `n` 40×30 photos whose bottom half (bright) is free, the top half a shade per photo.
    pub fn toy(n: usize) -> Vec<crate::data::Sample> {
        (0..n)
            .map(|k| {
                let (w, h) = (40, 30);
                let rgb = (0..w * h)
                    .flat_map(|i| {
                        let v = if i / w >= h / 2 {
                            220
                        } else {
                            30 + (k * 9 % 40) as u8
                        };
                        [v, v / 2 + 20, v]
                    })
                    .collect();
                let mask = (0..w * h)
                    .map(|i| if i / w >= h / 2 { crate::data::FREE } else { 0 })
                    .collect();
                crate::data::Sample {
                    stem: format!("s{k}"),
                    rgb,
                    target: mask,
                    width: w,
                    height: h,
                }
            })
            .collect()
    }

    /// Asserts two parameter sets are equal, tensor by tensor.
    pub fn assert_same(a: &Params, b: &Params) {
        for ((n, _, x), (_, _, y)) in a.to_host().unwrap().iter().zip(&b.to_host().unwrap()) {
            assert_eq!(x, y, "{n}");
        }
    }

    /// `run(schedule, resume, init seed)` trains a fresh model: straight through (init seed 3),
    /// then two epochs and a resume from another initialisation (seed 99) in a sibling folder.
    /// The loss must fall and the resumed weights equal the straight run's; returns the latter.
    pub fn straight_equals_resumed(
        tc: &TrainConfig,
        run: &mut dyn FnMut(&TrainConfig, bool, u64) -> (Params, Summary),
    ) -> (Params, Summary) {
        let (p, s) = run(tc, false, 3);
        assert_eq!(s.epochs.len(), tc.epochs);
        assert!(s.epochs[tc.epochs - 1].loss < s.epochs[0].loss, "{:?}", s.epochs);
        let half = TrainConfig {
            stop_after: Some(2),
            checkpoint_dir: tc.checkpoint_dir.with_extension("resumed"),
            ..tc.clone()
        };
        run(&half, false, 3);
        let (q, r) = run(&TrainConfig { stop_after: None, ..half }, true, 99);
        assert_eq!(r.epochs.len(), tc.epochs - 2);
        assert_same(&p, &q);
        (p, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Augment;
    use crate::segformer::SegformerConfig;

    #[test]
    fn tiny_segformer_learns_and_resume_is_deterministic() {
        let cfg = SegformerConfig::tiny(2);
        let data = testing::toy(4);
        let task = SegformerTask {
            net: &cfg,
            train: &data,
            val: &data[..2],
            size: 32,
            aug: Augment::TRAIN,
            fit: Fit::Letterbox,
        };
        let dir = tempfile::tempdir().unwrap();
        let tc = testing::schedule(&dir.path().join("a"), "segformer-tiny", 4, 2, 0.05, 3);
        testing::straight_equals_resumed(&tc, &mut |tc, resume, seed| {
            let p = cfg.init(seed).unwrap();
            let s = train(&task, &p, tc, resume, &mut |_| {}).unwrap();
            (p, s)
        });
    }

    #[test]
    fn soft_cross_entropy_weights_by_certainty_and_ignores_padding() {
        use crate::data::{FREE, IGNORE};
        // Uniform logits: log q = ln 0.5 for both classes.
        let logits = Tensor::zeros((1, 2, 2, 2), DType::F32, &Device::Cpu).unwrap();
        let ce = |t: &[u8], m: f32| {
            cross_entropy(&logits, t, 2, m)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let ln2 = std::f32::consts::LN_2;
        assert!((ce(&[FREE, 0, FREE, 0], 0.0) - ln2).abs() < 1e-5);
        // Padding adds nothing; an all-ignored batch has loss 0.
        assert!((ce(&[FREE, IGNORE, IGNORE, IGNORE], 0.0) - ln2).abs() < 1e-5);
        assert_eq!(ce(&[IGNORE; 4], 0.0), 0.0);
        // Confident logits (pixels 0, 2 free; 1, 3 not): a wrong hard target costs more; an
        // uncertain target (p = 0.5) has no weight; min_certainty drops p = 0.75 pixels.
        let l = Tensor::from_vec(
            vec![-2f32, 2.0, -2.0, 2.0, 2.0, -2.0, 2.0, -2.0],
            (1, 2, 2, 2),
            &Device::Cpu,
        )
        .unwrap();
        let ce2 = |t: &[u8], m: f32| {
            cross_entropy(&l, t, 2, m)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let right = ce2(&[FREE, 0, FREE, 0], 0.0);
        let wrong = ce2(&[0, FREE, 0, FREE], 0.0);
        assert!(wrong > right * 10.0, "{right} {wrong}");
        assert!(
            (ce2(&[FREE, 127, 127, 127], 0.0) - right).abs() < 1e-5,
            "p = 0.5 must not count"
        );
        assert_eq!(ce2(&[190; 4], 0.6), 0.0);
        assert!(cross_entropy(&l, &[0], 2, 0.0).is_err());
    }
}
