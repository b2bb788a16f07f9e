//! EfficientNet-Lite0 fine-tuned end to end (`freespace train --arch efficientnet-lite0`): the
//! backbone of the `efficientnet_lite0` features model rebuilt in candle, its blocks from
//! [`EffnetConfig::train_from_block`] on trainable, followed by the frozen-head arch's all-MLP
//! head ([`crate::segformer::decoder`], `decode_head.*`) on `feat_s8`, `feat_s16`, `feat_s32`.
//! The weights come from that ONNX graph (the onnx crate, `freespace_onnx::efficientnet::finetune`,
//! maps its initializers to the names here).
//!
//! The network, as the graph has it (`freespace_onnx::efficientnet`):
//!
//! - input `[B, 3, H, W]` RGB bytes 0..255, normalised `(x − 127) · (1/128)` ([`normalise`]);
//! - `backbone.stem`: 3×3 stride 2, 3 → 32, ReLU6;
//! - 16 MBConv blocks `backbone.block{i}` ([`BLOCKS`]): 1×1 `expand` (ReLU6; absent in
//!   block 0), k×k depth-wise `dw` (ReLU6), linear 1×1 `project`, identity residual when the
//!   stride is 1 and the widths match. Block 4's output is `feat_s8` (40 ch), block 10's
//!   `feat_s16` (112), block 15's `feat_s32` (320).
//! - **Batch norm is folded** into every convolution's weight and bias (the graph has no
//!   BatchNormalization): the backbone's batch norm is effectively frozen at its ImageNet
//!   statistics, and fine-tuning moves the folded weights and biases.
//! - **Padding** is TensorFlow "SAME": stride 1 pads `k/2` on each side; stride 2 pads
//!   `k/2 − 1 + n mod 2` before and `k/2` after each side of length `n` ([`same_pad`]), as the
//!   graph computes at run time, so any size gives the graph's numbers.
//!
//! Training runs the frozen part once per cached view ([`EffnetTask::prepare`]): the stem
//! and blocks before `train_from_block` have no gradient, so their outputs (the input of the
//! first trainable block, and `feat_s8` when block 4 is frozen) are computed once and kept;
//! every batch runs only the trainable blocks forward and backward.

use candle_core::{Device, Tensor};

use crate::data::{self, Augment, Fit, Sample};
use crate::deeplab::{depthwise, depthwise_padded, relu6};
use crate::params::Params;
use crate::rng::Rng;
use crate::segformer::{decoder, decoder_param_shapes, init_params, Mode};
use crate::trainer::CachedViews;
use crate::TrainError;

/// One MBConv block: `(input channels, output channels, depth-wise kernel, stride, expansion)`.
pub type Block = (usize, usize, usize, usize, usize);

/// EfficientNet-Lite0's 16 blocks (the same table as `freespace_onnx::efficientnet::BLOCKS`).
pub const BLOCKS: [Block; 16] = [
    (32, 16, 3, 1, 1),
    (16, 24, 3, 2, 6),
    (24, 24, 3, 1, 6),
    (24, 40, 5, 2, 6),
    (40, 40, 5, 1, 6),
    (40, 80, 3, 2, 6),
    (80, 80, 3, 1, 6),
    (80, 80, 3, 1, 6),
    (80, 112, 5, 1, 6),
    (112, 112, 5, 1, 6),
    (112, 112, 5, 1, 6),
    (112, 192, 5, 2, 6),
    (192, 192, 5, 1, 6),
    (192, 192, 5, 1, 6),
    (192, 192, 5, 1, 6),
    (192, 320, 3, 1, 6),
];

/// Stem output channels.
pub const STEM_CHANNELS: usize = 32;

/// The blocks whose outputs are the feature maps (strides 8, 16, 32).
pub const TAPS: [usize; 3] = [4, 10, 15];

/// Input sides must be multiples of this (the coarsest stride), as the features model's
/// `multiple_of` input policy.
pub const MULTIPLE: usize = 32;

/// Default first trainable block: blocks 8–15 (the last three stages, strides 16 and 32:
/// 112, 192 and 320 channels) and the head train; the stem and blocks 0–7 (strides 2–16, where
/// the maps are largest) are frozen.
pub const DEFAULT_TRAIN_FROM: usize = 8;

pub use crate::net::ConvSpec;
use crate::net::{conv_param_shapes, conv_weights, load_named};

/// Every backbone convolution in network order.
pub fn convs() -> Vec<ConvSpec> {
    let mut v = vec![ConvSpec::plain("backbone.stem".into(), STEM_CHANNELS, 3, 3, 2, 1)];
    for (i, &(cin, cout, k, s, e)) in BLOCKS.iter().enumerate() {
        let b = format!("backbone.block{i}");
        let h = cin * e;
        if e != 1 {
            v.push(ConvSpec::plain(format!("{b}.expand"), h, cin, 1, 1, 1));
        }
        v.push(ConvSpec::plain(format!("{b}.dw"), h, 1, k, s, h));
        v.push(ConvSpec::plain(format!("{b}.project"), cout, h, 1, 1, 1));
    }
    v
}

/// TensorFlow "SAME" padding `(before, after)` of a side of length `n` for a `k`-kernel
/// convolution of stride `s` (1 or 2), as the ONNX graph pads: output `ceil(n / s)`.
pub fn same_pad(n: usize, k: usize, s: usize) -> (usize, usize) {
    if s == 1 {
        (k / 2, k / 2)
    } else {
        (k / 2 - 1 + n % 2, k / 2)
    }
}

/// What is trained.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EffnetConfig {
    /// Blocks before this one (and the stem when it is above 0) are frozen: no gradient, their
    /// outputs are computed once per cached view. 16 trains the head only. Default
    /// [`DEFAULT_TRAIN_FROM`].
    pub train_from_block: usize,
    /// Decoder channels (default 256, as the frozen-head arch).
    pub head_dim: usize,
}

impl Default for EffnetConfig {
    fn default() -> Self {
        Self {
            train_from_block: DEFAULT_TRAIN_FROM,
            head_dim: 256,
        }
    }
}

impl EffnetConfig {
    /// Whether parameters of `name` (a [`ConvSpec::name`] or `decode_head.*`) are trained.
    pub fn trains(&self, name: &str) -> bool {
        if name.starts_with("backbone.stem") {
            return self.train_from_block == 0;
        }
        match name.strip_prefix("backbone.block") {
            Some(rest) => rest
                .split('.')
                .next()
                .and_then(|i| i.parse::<usize>().ok())
                .is_some_and(|i| i >= self.train_from_block),
            None => true,
        }
    }

    /// Checks the freezing point and the head width.
    pub fn validate(&self) -> Result<(), TrainError> {
        if self.train_from_block > BLOCKS.len() {
            return Err(TrainError::Config(format!(
                "efficientnet-lite0: --train-from-block {} > {} blocks (16 = head only)",
                self.train_from_block,
                BLOCKS.len()
            )));
        }
        if self.head_dim == 0 {
            return Err(TrainError::Config("efficientnet-lite0: head dim 0".into()));
        }
        Ok(())
    }

    /// Random parameters: Kaiming fan-out backbone weights and zero biases (trainable as
    /// [`Self::trains`] says; [`Self::load`] overwrites them), and the head initialised as the
    /// frozen-head arch's from `seed`.
    pub fn init(&self, seed: u64) -> Result<Params, TrainError> {
        self.validate()?;
        let mut shapes = conv_param_shapes(&convs(), &|n| self.trains(n));
        let chans: Vec<usize> = TAPS.iter().map(|&i| BLOCKS[i].1).collect();
        shapes.extend(decoder_param_shapes(&chans, self.head_dim, 2));
        init_params(&shapes, seed)
    }

    /// Parameters with the backbone from named tensors (every `backbone.*` weight and bias,
    /// e.g. `freespace_onnx::efficientnet::finetune::read_weights`) and the head from `seed`.
    pub fn load(
        &self,
        tensors: &[(String, Vec<usize>, Vec<f32>)],
        seed: u64,
    ) -> Result<Params, TrainError> {
        let p = self.init(seed)?;
        load_named(&p, tensors, &|n| n.starts_with("backbone."))?;
        Ok(p)
    }
}

/// Checks a training size: a positive multiple of [`MULTIPLE`].
pub fn check_size(size: usize) -> Result<(), TrainError> {
    if size == 0 || !size.is_multiple_of(MULTIPLE) {
        let lower = (size / MULTIPLE).max(1) * MULTIPLE;
        return Err(TrainError::Config(format!(
            "efficientnet-lite0 input size must be a positive multiple of {MULTIPLE} (e.g. {lower} or {}); got {size}",
            lower + MULTIPLE
        )));
    }
    Ok(())
}

/// The model's input from CHW `[0,1]` RGB, in place: bytes `v · 255`, then `(v − 127) · (1/128)`
/// (the ONNX Runtime path: the model layer's byte range, then the graph's normalisation).
pub fn normalise(chw: &mut [f32]) {
    for v in chw {
        *v = (*v * 255.0 - 127.0) * (1.0 / 128.0);
    }
}

/// Zero-pads `[B, C, H, W]` for a TF-SAME convolution of kernel `k`, stride 2.
fn pad_same_stride2(x: &Tensor, k: usize) -> candle_core::Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (hb, ha) = same_pad(h, k, 2);
    let (wb, wa) = same_pad(w, k, 2);
    x.pad_with_zeros(2, hb, ha)?.pad_with_zeros(3, wb, wa)
}

fn conv(x: &Tensor, c: &ConvSpec, p: &Params, trained: bool) -> Result<Tensor, TrainError> {
    let (w, b) = conv_weights(p, &c.name, trained)?;
    Ok(if c.k == 1 {
        crate::ops::conv1x1(x, &w, Some(&b))?
    } else if c.groups == 1 {
        // The stem: 3 input channels, candle's convolution on the explicitly padded input.
        let xp = pad_same_stride2(x, c.k)?;
        xp.conv2d(&w, 0, c.stride, 1, 1)?
            .broadcast_add(&b.reshape((1, c.cout, 1, 1))?)?
    } else if c.stride == 1 {
        depthwise(x, &w, &b, 1, 1)?
    } else {
        depthwise_padded(&pad_same_stride2(x, c.k)?, &w, &b, c.stride, 1, 0)?
    })
}

fn spec<'a>(specs: &'a [ConvSpec], n: &str) -> Result<&'a ConvSpec, TrainError> {
    specs
        .iter()
        .find(|c| c.name == n)
        .ok_or_else(|| TrainError::MissingParam(n.to_string()))
}

/// The stem on a normalised input ([`normalise`]).
pub fn stem(cfg: &EffnetConfig, p: &Params, x: &Tensor) -> Result<Tensor, TrainError> {
    let specs = convs();
    let t = cfg.trains("backbone.stem");
    Ok(relu6(&conv(x, spec(&specs, "backbone.stem")?, p, t)?)?)
}

/// Runs blocks `from..to` on `x` (the input of block `from`); returns the output of block
/// `to − 1` and the feature maps of the [`TAPS`] in that range, `(block, map)`.
pub fn blocks(
    cfg: &EffnetConfig,
    p: &Params,
    x: &Tensor,
    from: usize,
    to: usize,
) -> Result<(Tensor, Vec<(usize, Tensor)>), TrainError> {
    let specs = convs();
    let mut y = x.clone();
    let mut taps = Vec::new();
    for (i, &(cin, cout, _, s, e)) in BLOCKS.iter().enumerate().take(to).skip(from) {
        let b = format!("backbone.block{i}");
        let t = cfg.trains(&b);
        let inp = y.clone();
        let mut z = y;
        if e != 1 {
            z = relu6(&conv(&z, spec(&specs, &format!("{b}.expand"))?, p, t)?)?;
        }
        z = relu6(&conv(&z, spec(&specs, &format!("{b}.dw"))?, p, t)?)?;
        z = conv(&z, spec(&specs, &format!("{b}.project"))?, p, t)?;
        y = if s == 1 && cin == cout { (z + inp)? } else { z };
        if TAPS.contains(&i) {
            taps.push((i, y.clone()));
        }
    }
    Ok((y, taps))
}

/// The three feature maps `[feat_s8, feat_s16, feat_s32]` of a normalised input `[B,3,H,W]`
/// (the features graph's outputs).
pub fn features(cfg: &EffnetConfig, p: &Params, x: &Tensor) -> Result<Vec<Tensor>, TrainError> {
    let s = stem(cfg, p, x)?;
    let (_, taps) = blocks(cfg, p, &s, 0, BLOCKS.len())?;
    Ok(taps.into_iter().map(|(_, t)| t).collect())
}

/// Two-class logits `[B, 2, H/8, W/8]` (class 1 = free) of a normalised input.
pub fn forward(cfg: &EffnetConfig, p: &Params, x: &Tensor, mode: Mode) -> Result<Tensor, TrainError> {
    decoder(p, &features(cfg, p, x)?, mode)
}

/// The frozen part's outputs for one view: the input of block `train_from_block` (the
/// normalised image when it is 0) and the feature maps of the frozen [`TAPS`].
#[derive(Debug, Clone)]
pub struct Prefix {
    /// Input of the first trainable block, `[1, C, h, w]`.
    pub x: Tensor,
    /// Feature maps of frozen taps, finest first.
    pub taps: Vec<Tensor>,
}

/// Computes the frozen part on a normalised `[1,3,H,W]` input.
pub fn prefix(cfg: &EffnetConfig, p: &Params, x: &Tensor) -> Result<Prefix, TrainError> {
    let from = cfg.train_from_block;
    if from == 0 {
        return Ok(Prefix {
            x: x.clone(),
            taps: Vec::new(),
        });
    }
    let s = stem(cfg, p, x)?.detach();
    let (y, taps) = blocks(cfg, p, &s, 0, from)?;
    Ok(Prefix {
        x: y.detach(),
        taps: taps.into_iter().map(|(_, t)| t.detach()).collect(),
    })
}

/// Logits of a batch of prefixes (concatenated along the batch): the trainable blocks, then
/// the head.
pub fn forward_from_prefix(
    cfg: &EffnetConfig,
    p: &Params,
    pre: &[&Prefix],
    mode: Mode,
) -> Result<Tensor, TrainError> {
    let xs: Vec<&Tensor> = pre.iter().map(|v| &v.x).collect();
    let x = Tensor::cat(&xs, 0)?;
    let from = cfg.train_from_block;
    let x = if from == 0 { stem(cfg, p, &x)? } else { x };
    let (_, live) = blocks(cfg, p, &x, from, BLOCKS.len())?;
    let frozen = pre.first().map(|v| v.taps.len()).unwrap_or(0);
    let mut feats = Vec::with_capacity(TAPS.len());
    for s in 0..frozen {
        let parts: Vec<&Tensor> = pre.iter().map(|v| &v.taps[s]).collect();
        feats.push(Tensor::cat(&parts, 0)?);
    }
    feats.extend(live.into_iter().map(|(_, t)| t));
    if feats.len() != TAPS.len() {
        return Err(TrainError::Config(format!(
            "efficientnet-lite0: {} feature maps, expected {}",
            feats.len(),
            TAPS.len()
        )));
    }
    decoder(p, &feats, mode)
}

/// One cached training or validation view: the frozen part's outputs and the target bytes
/// (`size`², [`crate::data`]'s encoding).
#[derive(Debug, Clone)]
pub struct CachedView {
    /// The frozen part's outputs.
    pub prefix: Prefix,
    /// Target bytes.
    pub target: Vec<u8>,
}

/// The [`Task`] for `--arch efficientnet-lite0`: each training image has `views` cached views
/// (view 0 plain, view 1 mirrored, the rest scale-crop + colour jitter + random flip, as the
/// frozen-head arch); each epoch draws one per image. The cache is computed from the frozen
/// weights at [`Self::prepare`], so a resumed run must start from the same base weights (the
/// CLI reads them from the same model folder).
pub struct EffnetTask<'a> {
    /// What trains.
    pub cfg: &'a EffnetConfig,
    /// Per training image, its views.
    pub train: Vec<Vec<CachedView>>,
    /// Per validation image, one plain view.
    pub val: Vec<CachedView>,
    /// Square input size.
    pub size: usize,
}

/// How [`EffnetTask::prepare`] builds views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ViewConfig {
    /// Square input size (a multiple of 32).
    pub size: usize,
    /// Views per training image (at least 1; default 4, as the frozen-head arch).
    pub views: usize,
    /// Letterbox (default) or stretch.
    pub fit: Fit,
    /// Seed of the augmented views.
    pub seed: u64,
}

impl<'a> EffnetTask<'a> {
    /// Renders the views of every sample and runs the frozen part on each once.
    pub fn prepare(
        cfg: &'a EffnetConfig,
        p: &Params,
        train: &[Sample],
        val: &[Sample],
        vc: ViewConfig,
    ) -> Result<Self, TrainError> {
        check_size(vc.size)?;
        cfg.validate()?;
        let size = vc.size;
        let mut rng = Rng::stream(vc.seed, 0xEFF0);
        let one = |img: Vec<f32>, target: Vec<u8>| -> Result<CachedView, TrainError> {
            let mut img = img;
            normalise(&mut img);
            let x = Tensor::from_vec(img, (1, 3, size, size), &Device::Cpu)?;
            Ok(CachedView {
                prefix: prefix(cfg, p, &x)?,
                target,
            })
        };
        let mut train_v = Vec::with_capacity(train.len());
        for s in train {
            let vs = data::training_views(s, size, vc.views, vc.fit, &mut rng);
            train_v.push(vs.into_iter().map(|(img, target)| one(img, target)).collect::<Result<Vec<_>, _>>()?);
        }
        let mut val_v = Vec::with_capacity(val.len());
        for s in val {
            let (img, target) = data::view(s, size, Augment::NONE, vc.fit, &mut rng);
            val_v.push(one(img, target)?);
        }
        Ok(Self {
            cfg,
            train: train_v,
            val: val_v,
            size,
        })
    }
}

impl CachedViews for EffnetTask<'_> {
    type View = CachedView;
    fn train_views(&self) -> &[Vec<CachedView>] {
        &self.train
    }
    fn val_views(&self) -> &[CachedView] {
        &self.val
    }
    fn label_size(&self) -> usize {
        self.size
    }
    fn target(view: &CachedView) -> &[u8] {
        &view.target
    }
    /// The trainable blocks and the head on the views' cached prefixes.
    fn forward(&self, p: &Params, views: &[&CachedView], mode: Mode) -> Result<Tensor, TrainError> {
        let pre: Vec<&Prefix> = views.iter().map(|v| &v.prefix).collect();
        forward_from_prefix(self.cfg, p, &pre, mode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trainer::{testing, train, TrainConfig};
    use candle_core::DType;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn same_padding_gives_ceil_and_matches_the_tf_definition() {
        for n in 5..40 {
            for k in [3, 5] {
                for s in [1, 2] {
                    let (b, a) = same_pad(n, k, s);
                    assert_eq!((n + b + a - k) / s + 1, n.div_ceil(s), "n{n} k{k} s{s}");
                    // TensorFlow: total = max((out − 1)·s + k − n, 0), the odd pixel after.
                    let total = ((n.div_ceil(s) - 1) * s + k).saturating_sub(n);
                    assert_eq!((b, a), (total / 2, total - total / 2), "n{n} k{k} s{s}");
                }
            }
        }
    }

    #[test]
    fn sizes_freezing_and_shapes() {
        assert!(check_size(224).is_ok() && check_size(320).is_ok());
        let e = check_size(300).unwrap_err().to_string();
        assert!(e.contains("multiple of 32") && e.contains("288 or 320"), "{e}");
        assert!(check_size(0).is_err());
        let cfg = EffnetConfig::default();
        assert!(!cfg.trains("backbone.stem.weight") && !cfg.trains("backbone.block7.dw.weight"));
        assert!(cfg.trains("backbone.block8.expand.bias") && cfg.trains("decode_head.classifier.weight"));
        let p = cfg.init(0).unwrap();
        let x = Tensor::zeros((1, 3, 64, 96), DType::F32, &Device::Cpu).unwrap();
        let f = features(&cfg, &p, &x).unwrap();
        let dims: Vec<Vec<usize>> = f.iter().map(|t| t.dims().to_vec()).collect();
        assert_eq!(dims, vec![vec![1, 40, 8, 12], vec![1, 112, 4, 6], vec![1, 320, 2, 3]]);
        // Odd sizes: ceil(n / stride) at every stage.
        let x = Tensor::zeros((1, 3, 33, 47), DType::F32, &Device::Cpu).unwrap();
        let f = features(&cfg, &p, &x).unwrap();
        assert_eq!(f[2].dims(), &[1, 320, 2, 2]);
        assert_eq!(f[0].dims(), &[1, 40, 5, 6]);
        assert!(EffnetConfig { train_from_block: 17, ..cfg }.validate().is_err());
    }

    #[test]
    fn the_prefix_path_equals_the_full_forward() {
        let mut rng = Rng::new(3);
        let x = Tensor::from_vec(
            (0..3 * 64 * 64).map(|_| rng.normal()).collect::<Vec<f32>>(),
            (1, 3, 64, 64),
            &Device::Cpu,
        )
        .unwrap();
        for from in [0, 3, 5, 8, 11, 16] {
            let cfg = EffnetConfig {
                train_from_block: from,
                head_dim: 16,
            };
            let p = cfg.init(1).unwrap();
            let full = forward(&cfg, &p, &x, Mode::Eval).unwrap();
            let pre = prefix(&cfg, &p, &x).unwrap();
            let got = forward_from_prefix(&cfg, &p, &[&pre], Mode::Eval).unwrap();
            assert!(max_diff(&full, &got) < 1e-5, "from {from}");
        }
    }

    #[test]
    fn tiny_finetune_learns_freezes_and_is_deterministic_and_resumable() {
        let cfg = EffnetConfig {
            train_from_block: 11,
            head_dim: 16,
        };
        let data = testing::toy(4);
        let vc = ViewConfig {
            size: 64,
            views: 3,
            fit: Fit::Letterbox,
            seed: 2,
        };
        let dir = tempfile::tempdir().unwrap();
        let tc = testing::schedule(&dir.path().join("a"), "efficientnet-lite0", 4, 2, 0.02, 5);
        let mut run = |tc: &TrainConfig, resume: bool, init_seed: u64| {
            let p = cfg.init(init_seed).unwrap();
            // The frozen part must be the same base in every run (as the CLI reads it).
            let base = cfg.init(3).unwrap();
            for (n, v) in p.iter().filter(|(n, _)| n.starts_with("backbone.")) {
                v.set(base.get(n).unwrap()).unwrap();
            }
            let task = EffnetTask::prepare(&cfg, &p, &data, &data[..2], vc).unwrap();
            let s = train(&task, &p, tc, resume, &mut |_| {}).unwrap();
            (p, s)
        };
        let (p, _) = testing::straight_equals_resumed(&tc, &mut run);
        let base = cfg.init(3).unwrap();
        let host = |q: &Params, n: &str| q.get(n).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(host(&p, "backbone.block10.dw.weight"), host(&base, "backbone.block10.dw.weight"), "a frozen block moved");
        assert_ne!(host(&p, "backbone.block12.dw.weight"), host(&base, "backbone.block12.dw.weight"), "a trainable block did not move");
        // Same seed: identical weights.
        let (again, _) = run(&TrainConfig { checkpoint_dir: dir.path().join("c"), ..tc }, false, 3);
        testing::assert_same(&p, &again);
    }
}
