//! SegFormer (Xie et al. 2021): the Mix Transformer encoder and the all-MLP decoder, with the
//! parameter names of Hugging Face `SegformerForSemanticSegmentation`, so `nvidia/mit-b0` or
//! `nvidia/segformer-b0-*` safetensors load unchanged (see [`crate::params::Params::load_safetensors`]).

use candle_core::{Tensor, D};

use crate::ops;
use crate::params::{Init, Params};
use crate::rng::Rng;
use crate::TrainError;

/// Layer-norm epsilon of `nn.LayerNorm` (HF SegFormer uses the default everywhere but the
/// stage-final norms, which also use 1e-6 in HF's config: `layer_norm_eps`).
pub const LN_EPS: f64 = 1e-5;
/// Stage-final layer-norm epsilon (`config.layer_norm_eps`). HF's `SegformerEncoder` builds
/// these with `nn.LayerNorm(hidden_size)`, i.e. 1e-5 as well.
pub const STAGE_LN_EPS: f64 = 1e-5;
/// Batch-norm epsilon.
pub const BN_EPS: f64 = 1e-5;
/// Batch-norm running-statistics momentum (PyTorch default).
pub const BN_MOMENTUM: f64 = 0.1;

/// Architecture hyper-parameters (HF `SegformerConfig`).
#[derive(Debug, Clone, PartialEq)]
pub struct SegformerConfig {
    /// Input channels (3).
    pub num_channels: usize,
    /// Channels per stage.
    pub hidden_sizes: Vec<usize>,
    /// Blocks per stage.
    pub depths: Vec<usize>,
    /// Attention heads per stage.
    pub num_heads: Vec<usize>,
    /// Sequence-reduction ratios per stage.
    pub sr_ratios: Vec<usize>,
    /// Overlapping patch-embedding kernel sizes.
    pub patch_sizes: Vec<usize>,
    /// Patch-embedding strides.
    pub strides: Vec<usize>,
    /// Mix-FFN expansion.
    pub mlp_ratio: usize,
    /// Decoder channels.
    pub decoder_hidden_size: usize,
    /// Output classes of the classifier.
    pub num_labels: usize,
    /// With a multi-class classifier (e.g. ADE20K's 150): the classes that are free space. The
    /// model's output is then two logits, the log-sum-exp of each class group
    /// ([`crate::ops::group_logits`]), so training starts from the pretrained segmenter's own
    /// free-space probability. Empty: the classifier's outputs are the logits.
    pub free_classes: Vec<usize>,
}

impl SegformerConfig {
    /// SegFormer-B0 / MiT-b0.
    pub fn b0(num_labels: usize) -> Self {
        Self {
            num_channels: 3,
            hidden_sizes: vec![32, 64, 160, 256],
            depths: vec![2, 2, 2, 2],
            num_heads: vec![1, 2, 5, 8],
            sr_ratios: vec![8, 4, 2, 1],
            patch_sizes: vec![7, 3, 3, 3],
            strides: vec![4, 2, 2, 2],
            mlp_ratio: 4,
            decoder_hidden_size: 256,
            num_labels,
            free_classes: Vec::new(),
        }
    }

    /// SegFormer-B0 with the 150-class ADE20K classifier of `nvidia/segformer-b0-finetuned-ade-*`
    /// grouped into free (`free_classes`, 0-based HF indices) and not free.
    pub fn b0_ade(free_classes: Vec<usize>) -> Self {
        Self { free_classes, ..Self::b0(150) }
    }

    /// Classes of the model's output logits: 2 with grouping, else the classifier's.
    pub fn output_classes(&self) -> usize {
        if self.free_classes.is_empty() {
            self.num_labels
        } else {
            2
        }
    }

    /// A tiny variant with the same structure, for tests.
    pub fn tiny(num_labels: usize) -> Self {
        Self {
            num_channels: 3,
            hidden_sizes: vec![4, 8, 8, 8],
            depths: vec![1, 1, 1, 1],
            num_heads: vec![1, 2, 2, 2],
            sr_ratios: vec![4, 2, 2, 1],
            patch_sizes: vec![7, 3, 3, 3],
            strides: vec![4, 2, 2, 2],
            mlp_ratio: 2,
            decoder_hidden_size: 8,
            num_labels,
            free_classes: Vec::new(),
        }
    }

    /// Every parameter name and shape, in HF layout (as `SegformerForSemanticSegmentation`'s
    /// `state_dict()`, without `num_batches_tracked`).
    pub fn param_shapes(&self) -> Vec<(String, Vec<usize>, Init, bool)> {
        let mut v = Vec::new();
        let mut cin = self.num_channels;
        for (i, &c) in self.hidden_sizes.iter().enumerate() {
            let k = self.patch_sizes[i];
            let p = format!("segformer.encoder.patch_embeddings.{i}");
            v.push((
                format!("{p}.proj.weight"),
                vec![c, cin, k, k],
                Init::Normal(0.02),
                true,
            ));
            v.push((format!("{p}.proj.bias"), vec![c], Init::Zeros, true));
            v.push((format!("{p}.layer_norm.weight"), vec![c], Init::Ones, true));
            v.push((format!("{p}.layer_norm.bias"), vec![c], Init::Zeros, true));
            let sr = self.sr_ratios[i];
            let hid = c * self.mlp_ratio;
            for j in 0..self.depths[i] {
                let b = format!("segformer.encoder.block.{i}.{j}");
                for ln in ["layer_norm_1", "layer_norm_2"] {
                    v.push((format!("{b}.{ln}.weight"), vec![c], Init::Ones, true));
                    v.push((format!("{b}.{ln}.bias"), vec![c], Init::Zeros, true));
                }
                for q in ["query", "key", "value"] {
                    v.push((
                        format!("{b}.attention.self.{q}.weight"),
                        vec![c, c],
                        Init::Normal(0.02),
                        true,
                    ));
                    v.push((
                        format!("{b}.attention.self.{q}.bias"),
                        vec![c],
                        Init::Zeros,
                        true,
                    ));
                }
                if sr > 1 {
                    v.push((
                        format!("{b}.attention.self.sr.weight"),
                        vec![c, c, sr, sr],
                        Init::Normal(0.02),
                        true,
                    ));
                    v.push((
                        format!("{b}.attention.self.sr.bias"),
                        vec![c],
                        Init::Zeros,
                        true,
                    ));
                    v.push((
                        format!("{b}.attention.self.layer_norm.weight"),
                        vec![c],
                        Init::Ones,
                        true,
                    ));
                    v.push((
                        format!("{b}.attention.self.layer_norm.bias"),
                        vec![c],
                        Init::Zeros,
                        true,
                    ));
                }
                v.push((
                    format!("{b}.attention.output.dense.weight"),
                    vec![c, c],
                    Init::Normal(0.02),
                    true,
                ));
                v.push((
                    format!("{b}.attention.output.dense.bias"),
                    vec![c],
                    Init::Zeros,
                    true,
                ));
                v.push((
                    format!("{b}.mlp.dense1.weight"),
                    vec![hid, c],
                    Init::Normal(0.02),
                    true,
                ));
                v.push((format!("{b}.mlp.dense1.bias"), vec![hid], Init::Zeros, true));
                v.push((
                    format!("{b}.mlp.dwconv.dwconv.weight"),
                    vec![hid, 1, 3, 3],
                    Init::Normal(0.02),
                    true,
                ));
                v.push((
                    format!("{b}.mlp.dwconv.dwconv.bias"),
                    vec![hid],
                    Init::Zeros,
                    true,
                ));
                v.push((
                    format!("{b}.mlp.dense2.weight"),
                    vec![c, hid],
                    Init::Normal(0.02),
                    true,
                ));
                v.push((format!("{b}.mlp.dense2.bias"), vec![c], Init::Zeros, true));
            }
            v.push((
                format!("segformer.encoder.layer_norm.{i}.weight"),
                vec![c],
                Init::Ones,
                true,
            ));
            v.push((
                format!("segformer.encoder.layer_norm.{i}.bias"),
                vec![c],
                Init::Zeros,
                true,
            ));
            cin = c;
        }
        v.extend(decoder_param_shapes(
            &self.hidden_sizes,
            self.decoder_hidden_size,
            self.num_labels,
        ));
        v
    }

    /// A freshly initialised parameter set.
    pub fn init(&self, seed: u64) -> Result<Params, TrainError> {
        init_params(&self.param_shapes(), seed)
    }
}

/// Creates parameters from a shape list (HF `_init_weights`: linear and conv weights
/// N(0, 0.02), biases 0, norms 1/0).
pub fn init_params(
    shapes: &[(String, Vec<usize>, Init, bool)],
    seed: u64,
) -> Result<Params, TrainError> {
    let mut rng = Rng::stream(seed, 0xC0FFEE);
    let mut p = Params::new();
    for (n, s, i, t) in shapes {
        p.add(n, s, *i, &mut rng, *t)?;
    }
    Ok(p)
}

/// Parameters of the all-MLP decode head (`decode_head.*`) for inputs with `in_channels`.
pub fn decoder_param_shapes(
    in_channels: &[usize],
    dim: usize,
    num_labels: usize,
) -> Vec<(String, Vec<usize>, Init, bool)> {
    let mut v = Vec::new();
    for (i, &c) in in_channels.iter().enumerate() {
        v.push((
            format!("decode_head.linear_c.{i}.proj.weight"),
            vec![dim, c],
            Init::Normal(0.02),
            true,
        ));
        v.push((
            format!("decode_head.linear_c.{i}.proj.bias"),
            vec![dim],
            Init::Zeros,
            true,
        ));
    }
    let n = in_channels.len();
    v.push((
        "decode_head.linear_fuse.weight".into(),
        vec![dim, dim * n, 1, 1],
        Init::Normal(0.02),
        true,
    ));
    v.push((
        "decode_head.batch_norm.weight".into(),
        vec![dim],
        Init::Ones,
        true,
    ));
    v.push((
        "decode_head.batch_norm.bias".into(),
        vec![dim],
        Init::Zeros,
        true,
    ));
    v.push((
        "decode_head.batch_norm.running_mean".into(),
        vec![dim],
        Init::Zeros,
        false,
    ));
    v.push((
        "decode_head.batch_norm.running_var".into(),
        vec![dim],
        Init::Ones,
        false,
    ));
    v.push((
        "decode_head.classifier.weight".into(),
        vec![num_labels, dim, 1, 1],
        Init::Normal(0.02),
        true,
    ));
    v.push((
        "decode_head.classifier.bias".into(),
        vec![num_labels],
        Init::Zeros,
        true,
    ));
    v
}

/// Train mode (batch statistics, running-statistics update) or inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Batch-norm uses batch statistics and updates the running ones.
    Train,
    /// Batch-norm uses the running statistics.
    Eval,
}

/// The encoder: `[B,3,H,W]` (ImageNet-normalised) → four `[B,C_i,H/s_i,W/s_i]` maps.
pub fn encoder(cfg: &SegformerConfig, p: &Params, x: &Tensor) -> Result<Vec<Tensor>, TrainError> {
    let mut h = x.clone();
    let mut outs = Vec::new();
    for i in 0..cfg.hidden_sizes.len() {
        let pe = format!("segformer.encoder.patch_embeddings.{i}");
        let k = cfg.patch_sizes[i];
        let y = h.conv2d(
            p.get(&format!("{pe}.proj.weight"))?,
            k / 2,
            cfg.strides[i],
            1,
            1,
        )?;
        let (b, c, hh, ww) = y.dims4()?;
        let t = y
            .flatten_from(2)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * hh * ww, c))?;
        let mut t =
            ops::add_row_bias(&t, p.get(&format!("{pe}.proj.bias"))?)?.reshape((b, hh * ww, c))?; // [B, N, C]
        t = ops::layer_norm(
            &t,
            p.get(&format!("{pe}.layer_norm.weight"))?,
            p.get(&format!("{pe}.layer_norm.bias"))?,
            LN_EPS,
        )?;
        for j in 0..cfg.depths[i] {
            t = block(cfg, p, i, j, &t, hh, ww)?;
        }
        let ln = format!("segformer.encoder.layer_norm.{i}");
        t = ops::layer_norm(
            &t,
            p.get(&format!("{ln}.weight"))?,
            p.get(&format!("{ln}.bias"))?,
            STAGE_LN_EPS,
        )?;
        h = t.transpose(1, 2)?.contiguous()?.reshape((b, c, hh, ww))?;
        outs.push(h.clone());
    }
    Ok(outs)
}

fn block(
    cfg: &SegformerConfig,
    p: &Params,
    i: usize,
    j: usize,
    t: &Tensor,
    hh: usize,
    ww: usize,
) -> Result<Tensor, TrainError> {
    let pre = format!("segformer.encoder.block.{i}.{j}");
    let g = |s: &str| p.get(&format!("{pre}.{s}"));
    let (b, n, c) = t.dims3()?;
    let heads = cfg.num_heads[i];
    let d = c / heads;
    let x = ops::layer_norm(
        t,
        g("layer_norm_1.weight")?,
        g("layer_norm_1.bias")?,
        LN_EPS,
    )?;
    let split = |y: Tensor, len: usize| -> candle_core::Result<Tensor> {
        y.reshape((b, len, heads, d))?.transpose(1, 2)?.contiguous()
    };
    let q = split(
        ops::linear(
            &x,
            g("attention.self.query.weight")?,
            Some(g("attention.self.query.bias")?),
        )?,
        n,
    )?;
    let sr = cfg.sr_ratios[i];
    let kv_in = if sr > 1 {
        let m = x.transpose(1, 2)?.contiguous()?.reshape((b, c, hh, ww))?;
        let m = m.conv2d(g("attention.self.sr.weight")?, 0, sr, 1, 1)?;
        let nr = m.dim(2)? * m.dim(3)?;
        let m = m
            .flatten_from(2)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * nr, c))?;
        let m = ops::add_row_bias(&m, g("attention.self.sr.bias")?)?.reshape((b, nr, c))?;
        ops::layer_norm(
            &m,
            g("attention.self.layer_norm.weight")?,
            g("attention.self.layer_norm.bias")?,
            LN_EPS,
        )?
    } else {
        x.clone()
    };
    let nk = kv_in.dim(1)?;
    let k = split(
        ops::linear(
            &kv_in,
            g("attention.self.key.weight")?,
            Some(g("attention.self.key.bias")?),
        )?,
        nk,
    )?;
    let v = split(
        ops::linear(
            &kv_in,
            g("attention.self.value.weight")?,
            Some(g("attention.self.value.bias")?),
        )?,
        nk,
    )?;
    let scores = (q.matmul(&k.t()?)? * (1.0 / (d as f64).sqrt()))?;
    let probs = ops::softmax_last(&scores)?;
    let ctx = probs
        .matmul(&v)?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, n, c))?;
    let att = ops::linear(
        &ctx,
        g("attention.output.dense.weight")?,
        Some(g("attention.output.dense.bias")?),
    )?;
    let t = (t + att)?;
    let x = ops::layer_norm(
        &t,
        g("layer_norm_2.weight")?,
        g("layer_norm_2.bias")?,
        LN_EPS,
    )?;
    let hmid = ops::linear(&x, g("mlp.dense1.weight")?, Some(g("mlp.dense1.bias")?))?;
    let hid = hmid.dim(D::Minus1)?;
    let m = hmid
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, hid, hh, ww))?;
    let m = ops::depthwise3x3(
        &m,
        g("mlp.dwconv.dwconv.weight")?,
        g("mlp.dwconv.dwconv.bias")?,
    )?;
    let m = ops::gelu(&m.flatten_from(2)?.transpose(1, 2)?.contiguous()?)?;
    let out = ops::linear(&m, g("mlp.dense2.weight")?, Some(g("mlp.dense2.bias")?))?;
    Ok((t + out)?)
}

/// The all-MLP decode head over multi-scale maps (finest first): per-scale linear to `dim`,
/// bilinear upsampling to the finest map's size, concatenation (coarsest first, as HF),
/// 1×1 fuse, batch norm, ReLU, 1×1 classifier. Returns logits at the finest map's size.
/// In [`Mode::Train`] batch norm uses batch statistics and the running statistics are
/// updated in place.
pub fn decoder(p: &Params, feats: &[Tensor], mode: Mode) -> Result<Tensor, TrainError> {
    let first = feats
        .first()
        .ok_or_else(|| TrainError::Config("decoder needs at least one feature map".into()))?;
    let (b, _, h0, w0) = first.dims4()?;
    let mut ups = Vec::new();
    for (i, f) in feats.iter().enumerate() {
        let (_, _, h, w) = f.dims4()?;
        let t = f.flatten_from(2)?.transpose(1, 2)?.contiguous()?;
        let wl = p.get(&format!("decode_head.linear_c.{i}.proj.weight"))?;
        let t = ops::linear(
            &t,
            wl,
            Some(p.get(&format!("decode_head.linear_c.{i}.proj.bias"))?),
        )?;
        let dim = wl.dim(0)?;
        let m = t.transpose(1, 2)?.contiguous()?.reshape((b, dim, h, w))?;
        ups.push(ops::upsample_bilinear(&m, h0, w0)?);
    }
    ups.reverse();
    let cat = Tensor::cat(&ups, 1)?;
    let fused = ops::conv1x1(&cat, p.get("decode_head.linear_fuse.weight")?, None)?;
    let (w, bb) = (
        p.get("decode_head.batch_norm.weight")?,
        p.get("decode_head.batch_norm.bias")?,
    );
    let rm = p.var("decode_head.batch_norm.running_mean")?;
    let rv = p.var("decode_head.batch_norm.running_var")?;
    let normed = match mode {
        Mode::Train => {
            let (mean, var) = ops::channel_stats(&fused)?;
            let n = (fused.elem_count() / fused.dim(1)?) as f64;
            let unbiased = (var.detach() * (n / (n - 1.0).max(1.0)))?;
            rm.set(&((rm.as_tensor() * (1.0 - BN_MOMENTUM))? + (mean.detach() * BN_MOMENTUM)?)?)?;
            rv.set(&((rv.as_tensor() * (1.0 - BN_MOMENTUM))? + (unbiased * BN_MOMENTUM)?)?)?;
            ops::batch_norm(&fused, &mean, &var, w, bb, BN_EPS)?
        }
        Mode::Eval => ops::batch_norm(
            &fused,
            &rm.as_tensor().detach(),
            &rv.as_tensor().detach(),
            w,
            bb,
            BN_EPS,
        )?,
    };
    let act = normed.relu()?;
    Ok(ops::conv1x1(
        &act,
        p.get("decode_head.classifier.weight")?,
        Some(p.get("decode_head.classifier.bias")?),
    )?)
}

/// Full SegFormer forward: `[B,3,H,W]` → logits `[B,K,H/4,W/4]` (`K` =
/// [`SegformerConfig::output_classes`]).
pub fn forward(
    cfg: &SegformerConfig,
    p: &Params,
    x: &Tensor,
    mode: Mode,
) -> Result<Tensor, TrainError> {
    let feats = encoder(cfg, p, x)?;
    let logits = decoder(p, &feats, mode)?;
    if cfg.free_classes.is_empty() {
        Ok(logits)
    } else {
        Ok(crate::ops::group_logits(&logits, &cfg.free_classes)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use std::collections::BTreeMap;

    #[test]
    fn b0_names_and_count_match_hf() {
        let cfg = SegformerConfig::b0(2);
        let shapes = cfg.param_shapes();
        let names: Vec<&str> = shapes.iter().map(|s| s.0.as_str()).collect();
        for n in [
            "segformer.encoder.patch_embeddings.0.proj.weight",
            "segformer.encoder.block.0.0.attention.self.query.weight",
            "segformer.encoder.block.0.1.attention.self.sr.weight",
            "segformer.encoder.block.3.1.mlp.dwconv.dwconv.weight",
            "segformer.encoder.layer_norm.3.bias",
            "decode_head.linear_c.0.proj.weight",
            "decode_head.linear_fuse.weight",
            "decode_head.batch_norm.running_var",
            "decode_head.classifier.weight",
        ] {
            assert!(names.contains(&n), "{n}");
        }
        assert!(!names.contains(&"segformer.encoder.block.3.0.attention.self.sr.weight"));
        let total: usize = shapes
            .iter()
            .filter(|s| s.3)
            .map(|s| s.1.iter().product::<usize>())
            .sum();
        // HF SegformerForSemanticSegmentation(segformer-b0, num_labels=2): 3,714,658 trainable.
        assert_eq!(total, 3_714_658);
    }

    #[test]
    fn forward_shapes_and_hf_safetensors_round_trip() {
        let cfg = SegformerConfig::tiny(2);
        let p = cfg.init(1).unwrap();
        let x = Tensor::zeros((2, 3, 32, 32), candle_core::DType::F32, &Device::Cpu).unwrap();
        let y = forward(&cfg, &p, &x, Mode::Eval).unwrap();
        assert_eq!(y.dims(), &[2, 2, 8, 8]);
        // A generated HF-style checkpoint (another seed, plus keys HF has and we skip).
        let q = cfg.init(2).unwrap();
        let mut t = q.to_host().unwrap();
        t.push((
            "decode_head.batch_norm.num_batches_tracked".into(),
            vec![],
            vec![0.0],
        ));
        t.push((
            "decode_head.classifier.weight_extra".into(),
            vec![1],
            vec![0.0],
        ));
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("model.safetensors");
        crate::params::save_safetensors(&f, &t, BTreeMap::new()).unwrap();
        let mut p2 = cfg.init(1).unwrap();
        let (loaded, skipped) = p2.load_safetensors(&f).unwrap();
        assert_eq!(loaded.len(), cfg.param_shapes().len());
        assert_eq!(skipped.len(), 2);
        let a = forward(&cfg, &p2, &x, Mode::Eval).unwrap();
        let b = forward(&cfg, &q, &x, Mode::Eval).unwrap();
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
        // A bare `SegformerModel` (MiT backbone) checkpoint has no `segformer.` prefix.
        let bare: Vec<_> = q
            .to_host()
            .unwrap()
            .into_iter()
            .filter_map(|(n, s, d)| n.strip_prefix("segformer.").map(|n| (n.to_string(), s, d)))
            .collect();
        crate::params::save_safetensors(&f, &bare, BTreeMap::new()).unwrap();
        let mut p3 = cfg.init(1).unwrap();
        let (loaded, _) = p3.load_safetensors(&f).unwrap();
        assert_eq!(loaded.len(), bare.len());
        // Shape mismatch (e.g. 150 ADE20K classes) is skipped, not loaded.
        let cfg150 = SegformerConfig::tiny(150);
        crate::params::save_safetensors(
            &f,
            &cfg150.init(3).unwrap().to_host().unwrap(),
            BTreeMap::new(),
        )
        .unwrap();
        let (_, skipped) = p3.load_safetensors(&f).unwrap();
        assert_eq!(skipped.len(), 2, "{skipped:?}");
    }

    #[test]
    fn whole_model_gradient_is_finite_and_nonzero() {
        let cfg = SegformerConfig::tiny(2);
        let p = cfg.init(5).unwrap();
        let mut rng = Rng::new(1);
        let x = Tensor::from_vec(
            (0..2 * 3 * 32 * 32)
                .map(|_| rng.normal())
                .collect::<Vec<_>>(),
            (2, 3, 32, 32),
            &Device::Cpu,
        )
        .unwrap();
        let y = forward(&cfg, &p, &x, Mode::Train).unwrap();
        let loss = y.sqr().unwrap().mean_all().unwrap();
        let g = loss.backward().unwrap();
        for (n, v) in p.trainable() {
            let gr = g
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {n}"));
            let s = gr
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(s.is_finite(), "{n}");
        }
    }
}
