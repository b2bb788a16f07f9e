//! DeepLabV3-MobileNetV2 at output stride 8, the network of the TFLite ADE20K model
//! (`../shared/models/deeplabv3_mnv2_ade20k.onnx`, see MODELS.md), rebuilt in candle so it can be
//! fine-tuned on free-space masks. Its weights come from that graph (the ONNX side,
//! `freespace_onnx::deeplab`, dequantises them and maps them to the names here).
//!
//! The architecture, as the graph has it (batch norm folded into every convolution's bias by
//! TFLite; `relu6` = `Clip(0, 6)`):
//!
//! - `backbone.conv0`: 3×3 stride 2, 3 → 32, ReLU6;
//! - 17 inverted-residual blocks `backbone.block{i}` ([`BLOCKS`]): optional 1×1 `expand`
//!   (ReLU6), 3×3 depth-wise `dw` (stride 1 or 2, dilation 1, 2 or 4, padding = dilation,
//!   ReLU6), linear 1×1 `project`, residual when shapes match. Output stride 8: the last two
//!   stride-2 stages run at stride 1 with dilation 2 and 4 (tf2onnx wrote these as
//!   space-to-batch chains; their extra per-channel `Mul`/`Add` is folded into `dw`);
//! - `aspp.conv` (1×1 320 → 256, ReLU) and image pooling `aspp.pool` (global mean, 1×1
//!   320 → 256, ReLU, broadcast), concatenated [pool, conv], `aspp.project` 1×1 512 → 256, ReLU;
//! - decoder: the ASPP map resized 65 → 129 (bilinear, `align_corners`), concatenated with
//!   `decoder.low` (1×1 144 → 48, ReLU, on block 2's depth-wise output at stride 4); then
//!   `decoder.dw0` (3×3 depth-wise 304, ReLU), `decoder.pw0` (1×1 304 → 256, ReLU),
//!   `decoder.dw1` (3×3 depth-wise 256, ReLU), `decoder.pw1` (1×1 256 → 256, ReLU) = the
//!   graph's `features`;
//! - `classifier`: 1×1 256 → 151 ADE20K logits at stride 4.
//!
//! The free-space head keeps the 151-class classifier and groups its logits:
//! `free = logsumexp(z_c, c ∈ free classes)`, `not free = logsumexp(z_c, c ∉ free classes)`.
//! A 2-way softmax of these is exactly `Σ_{c ∈ free} softmax(z)_c`, the labeller's walkable-ground
//! prior, so training starts from the prior's probabilities (not an approximation of them, which
//! a 2-row linear classifier would be: a log-sum-exp of several linear maps is not linear).
//! The two logits are then resized to the input size (bilinear, `align_corners`, as the graph's
//! final `Resize`), so the loss and the export see `[B, 2, S, S]`.
//!
//! Input: `[B, 3, S, S]` RGB in `[-1, 1]` with `S = 8k + 1` (513, 321, …): the stride-2
//! convolutions have symmetric padding 1, so `(S − 1)` divisible by 8 keeps every
//! `align_corners` resize exact (`S → (S−1)/2+1 → … → (S−1)/8+1`).

use candle_core::{DType, Tensor};

use crate::params::Params;
use crate::TrainError;

/// One inverted-residual block: `(input channels, expanded channels (= input when there is
/// no expand conv), output channels, stride, dilation)`.
pub type Block = (usize, usize, usize, usize, usize);

/// MobileNetV2's 17 blocks as the DeepLab graph runs them (output stride 8).
pub const BLOCKS: [Block; 17] = [
    (32, 32, 16, 1, 1),
    (16, 96, 24, 2, 1),
    (24, 144, 24, 1, 1),
    (24, 144, 32, 2, 1),
    (32, 192, 32, 1, 1),
    (32, 192, 32, 1, 1),
    (32, 192, 64, 1, 1),
    (64, 384, 64, 1, 2),
    (64, 384, 64, 1, 2),
    (64, 384, 64, 1, 2),
    (64, 384, 96, 1, 2),
    (96, 576, 96, 1, 2),
    (96, 576, 96, 1, 2),
    (96, 576, 160, 1, 2),
    (160, 960, 160, 1, 4),
    (160, 960, 160, 1, 4),
    (160, 960, 320, 1, 4),
];

/// The block whose depth-wise output feeds the decoder's low-level branch (stride 4).
pub const LOW_LEVEL_BLOCK: usize = 2;

/// ADE20K classes of the graph's 151 (0 = other).
pub const NUM_CLASSES: usize = 151;

pub use crate::net::ConvSpec;
use crate::net::{conv_param_shapes, conv_weights, load_named};

/// Every convolution in network order (backbone, ASPP, decoder, classifier).
pub fn convs() -> Vec<ConvSpec> {
    let mut v = vec![ConvSpec::dilated("backbone.conv0".into(), 32, 3, 3, 2, 1, 1)];
    for (i, &(cin, e, cout, s, d)) in BLOCKS.iter().enumerate() {
        let b = format!("backbone.block{i}");
        if e != cin {
            v.push(ConvSpec::dilated(format!("{b}.expand"), e, cin, 1, 1, 1, 1));
        }
        v.push(ConvSpec::dilated(format!("{b}.dw"), e, 1, 3, s, d, e));
        v.push(ConvSpec::dilated(format!("{b}.project"), cout, e, 1, 1, 1, 1));
    }
    let low = BLOCKS[LOW_LEVEL_BLOCK].1;
    v.push(ConvSpec::dilated("aspp.conv".into(), 256, 320, 1, 1, 1, 1));
    v.push(ConvSpec::dilated("aspp.pool".into(), 256, 320, 1, 1, 1, 1));
    v.push(ConvSpec::dilated("aspp.project".into(), 256, 512, 1, 1, 1, 1));
    v.push(ConvSpec::dilated("decoder.low".into(), 48, low, 1, 1, 1, 1));
    v.push(ConvSpec::dilated("decoder.dw0".into(), 304, 1, 3, 1, 1, 304));
    v.push(ConvSpec::dilated("decoder.pw0".into(), 256, 304, 1, 1, 1, 1));
    v.push(ConvSpec::dilated("decoder.dw1".into(), 256, 1, 3, 1, 1, 256));
    v.push(ConvSpec::dilated("decoder.pw1".into(), 256, 256, 1, 1, 1, 1));
    v.push(ConvSpec::dilated(
        "classifier".into(),
        NUM_CLASSES,
        256,
        1,
        1,
        1,
        1,
    ));
    v
}

/// What is trained and how the two classes are formed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeeplabConfig {
    /// ADE20K classes (of 151) that are free space (the labeller's walkable-ground set:
    /// `freespace_labeller::models::manifest::presets::ADE20K_WALKABLE`).
    pub free_classes: Vec<usize>,
    /// Backbone blocks before this one (and `conv0` when it is above 0) are frozen: no
    /// gradient, no backward pass through them (they run on detached weights). ASPP, decoder
    /// and classifier always train. Default [`DEFAULT_TRAIN_FROM`].
    pub train_from_block: usize,
}

/// Default first trainable block: blocks 0–6 (strides 2–8, where the maps are largest and the
/// backward costs most) are frozen; blocks 7–16 (dilated), ASPP, decoder and classifier train.
pub const DEFAULT_TRAIN_FROM: usize = 7;

impl DeeplabConfig {
    /// The walkable-ground classes with the default freezing.
    pub fn new(free_classes: Vec<usize>) -> Self {
        Self {
            free_classes,
            train_from_block: DEFAULT_TRAIN_FROM,
        }
    }

    /// Whether parameters of `name` (a [`ConvSpec::name`]) are trained.
    pub fn trains(&self, name: &str) -> bool {
        if name == "backbone.conv0" {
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

    /// Checks the class set and the freezing point.
    pub fn validate(&self) -> Result<(), TrainError> {
        if self.free_classes.is_empty() || self.free_classes.len() >= NUM_CLASSES {
            return Err(TrainError::Config(format!(
                "deeplab: {} free classes; need at least one and fewer than {NUM_CLASSES}",
                self.free_classes.len()
            )));
        }
        if let Some(c) = self.free_classes.iter().find(|&&c| c >= NUM_CLASSES) {
            return Err(TrainError::Config(format!(
                "deeplab: free class {c} is not below {NUM_CLASSES}"
            )));
        }
        if self.train_from_block > BLOCKS.len() {
            return Err(TrainError::Config(format!(
                "deeplab: train_from_block {} > {} blocks",
                self.train_from_block,
                BLOCKS.len()
            )));
        }
        Ok(())
    }

    /// Random parameters (Kaiming fan-out weights, zero biases) in the right shapes, trainable
    /// as [`Self::trains`] says; [`Self::load`] then overwrites them with real weights.
    pub fn init(&self, seed: u64) -> Result<Params, TrainError> {
        self.validate()?;
        crate::segformer::init_params(&conv_param_shapes(&convs(), &|n| self.trains(n)), seed)
    }

    /// Parameters from named tensors (e.g. `freespace_onnx::deeplab::read_weights`): every
    /// weight and bias must be there with its shape.
    pub fn load(&self, tensors: &[(String, Vec<usize>, Vec<f32>)]) -> Result<Params, TrainError> {
        let p = self.init(0)?;
        load_named(&p, tensors, &|_| true)?;
        Ok(p)
    }
}

/// Checks an input size: `S = 8k + 1`, at least 33.
pub fn check_size(size: usize) -> Result<(), TrainError> {
    if size < 33 || !(size - 1).is_multiple_of(8) {
        return Err(TrainError::Config(format!(
            "deeplab input size must be 8k + 1 and at least 33 (e.g. 321, 385, 513); got {size}"
        )));
    }
    Ok(())
}

/// The logit grid of an input of `size`: `(size − 1) / 4 + 1` (129 for 513).
pub fn logit_size(size: usize) -> usize {
    (size - 1) / 4 + 1
}

/// Every `s`-th element of dimension `dim` starting at 0, `n` of them (differentiable: a
/// narrow, zero pad, reshape and narrow).
fn subsample(x: &Tensor, dim: usize, s: usize, n: usize) -> candle_core::Result<Tensor> {
    if s == 1 {
        return x.narrow(dim, 0, n);
    }
    let len = s * (n - 1) + 1;
    let t = x.narrow(dim, 0, len)?.pad_with_zeros(dim, 0, s - 1)?;
    let mut shape = t.dims().to_vec();
    shape[dim] = n;
    shape.insert(dim + 1, s);
    t.reshape(shape)?.narrow(dim + 1, 0, 1)?.squeeze(dim + 1)
}

/// The `k·k` shifted (and strided) copies of `x` `[A, C, H, W]` padded by `d·(k−1)/2`, each
/// `[A, C, ho, wo]`, in kernel row-major order.
fn shifts(
    x: &Tensor,
    k: usize,
    s: usize,
    d: usize,
) -> candle_core::Result<(Vec<Tensor>, usize, usize)> {
    let (_, _, h, w) = x.dims4()?;
    let pad = d * (k - 1) / 2;
    let xp = x.pad_with_zeros(2, pad, pad)?.pad_with_zeros(3, pad, pad)?;
    let ho = (h + 2 * pad - d * (k - 1) - 1) / s + 1;
    let wo = (w + 2 * pad - d * (k - 1) - 1) / s + 1;
    let mut out = Vec::with_capacity(k * k);
    for ky in 0..k {
        for kx in 0..k {
            let t = xp
                .narrow(2, ky * d, s * (ho - 1) + 1)?
                .narrow(3, kx * d, s * (wo - 1) + 1)?;
            let t = subsample(&subsample(&t, 2, s, ho)?, 3, s, wo)?;
            out.push(t);
        }
    }
    Ok((out, ho, wo))
}

/// Depth-wise `k×k` convolution (stride `s`, dilation `d`, padding `d·(k−1)/2`) of `[B, C, H, W]`
/// with `w` `[C, 1, k, k]` and bias `b` `[C]`: a candle custom op with direct CPU loops for the
/// forward and the backward (candle's grouped `conv2d` runs one convolution per channel, and the
/// shifted-copies formulation of `ops::depthwise3x3` allocates `k²` copies in both passes: this
/// is about 10× faster at DeepLab's sizes and needs no extra memory). f32 and f64.
pub fn depthwise(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    s: usize,
    d: usize,
) -> candle_core::Result<Tensor> {
    let k = w.dim(3)?;
    depthwise_padded(x, w, b, s, d, d * (k - 1) / 2)
}

/// [`depthwise`] with an explicit symmetric zero padding `pad` (0 for an input already padded,
/// e.g. TensorFlow "SAME"'s asymmetric padding of stride-2 convolutions).
pub fn depthwise_padded(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    s: usize,
    d: usize,
    pad: usize,
) -> candle_core::Result<Tensor> {
    let k = w.dim(3)?;
    let (_, c, _, _) = x.dims4()?;
    if w.dims() != [c, 1, k, k] || b.dims() != [c] {
        candle_core::bail!(
            "depthwise: weight {:?} / bias {:?} for {c} channels",
            w.dims(),
            b.dims()
        );
    }
    let op = DwConv { s, d, pad, k };
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, op)
}

/// The depth-wise convolution op (see [`depthwise`]).
#[derive(Debug, Clone, Copy)]
struct DwConv {
    s: usize,
    d: usize,
    pad: usize,
    k: usize,
}

/// Geometry of one depth-wise call: input `[b, c, h, w]`, output `ho × wo`.
#[derive(Debug, Clone, Copy)]
struct DwGeom {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

impl DwConv {
    fn geom(&self, dims: &[usize]) -> candle_core::Result<DwGeom> {
        let [b, c, h, w] = dims else {
            candle_core::bail!("depthwise: input must be [B,C,H,W], got {dims:?}")
        };
        let span = self.d * (self.k - 1) + 1;
        if h + 2 * self.pad < span || w + 2 * self.pad < span {
            candle_core::bail!("depthwise: input {h}x{w} smaller than the kernel span {span}");
        }
        Ok(DwGeom {
            b: *b,
            c: *c,
            h: *h,
            w: *w,
            ho: (h + 2 * self.pad - span) / self.s + 1,
            wo: (w + 2 * self.pad - span) / self.s + 1,
        })
    }

    /// Output columns `ox` whose input column `ox·s + kx·d − pad` is inside `0..w`.
    fn cols(&self, g: &DwGeom, kx: usize) -> (usize, usize) {
        let off = (kx * self.d) as isize - self.pad as isize;
        let s = self.s as isize;
        let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s };
        // ox·s + off ≤ w − 1
        let hi = ((g.w as isize - 1 - off).div_euclid(s) + 1).clamp(0, g.wo as isize);
        (lo.min(g.wo as isize) as usize, hi.max(lo) as usize)
    }

    /// The input row of output row `oy` and kernel row `ky`, if inside the image.
    fn row(&self, g: &DwGeom, oy: usize, ky: usize) -> Option<usize> {
        let iy = (oy * self.s + ky * self.d) as isize - self.pad as isize;
        (iy >= 0 && (iy as usize) < g.h).then_some(iy as usize)
    }

    // Index arithmetic over strided rows is the point here.
    #[allow(clippy::needless_range_loop)]
    fn fwd<T: candle_core::WithDType>(&self, g: &DwGeom, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
        let (k, s, d, pad) = (self.k, self.s, self.d, self.pad);
        let mut out = vec![T::zero(); g.b * g.c * g.ho * g.wo];
        for bi in 0..g.b {
            for ci in 0..g.c {
                let xo = &x[(bi * g.c + ci) * g.h * g.w..][..g.h * g.w];
                let oo = &mut out[(bi * g.c + ci) * g.ho * g.wo..][..g.ho * g.wo];
                oo.iter_mut().for_each(|v| *v = b[ci]);
                for ky in 0..k {
                    for kx in 0..k {
                        let wv = w[(ci * k + ky) * k + kx];
                        let (lo, hi) = self.cols(g, kx);
                        for oy in 0..g.ho {
                            let Some(iy) = self.row(g, oy, ky) else {
                                continue;
                            };
                            let orow = &mut oo[oy * g.wo..(oy + 1) * g.wo];
                            let xrow = &xo[iy * g.w..(iy + 1) * g.w];
                            for ox in lo..hi {
                                orow[ox] += wv * xrow[ox * s + kx * d - pad];
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[allow(clippy::needless_range_loop)]
    fn bwd_host<T: candle_core::WithDType>(
        &self,
        g: &DwGeom,
        x: &[T],
        w: &[T],
        gr: &[T],
    ) -> (Vec<T>, Vec<T>, Vec<T>) {
        let (k, s, d, pad) = (self.k, self.s, self.d, self.pad);
        let mut gx = vec![T::zero(); x.len()];
        let mut gw = vec![T::zero(); w.len()];
        let mut gb = vec![T::zero(); g.c];
        for bi in 0..g.b {
            for ci in 0..g.c {
                let xo = &x[(bi * g.c + ci) * g.h * g.w..][..g.h * g.w];
                let gxo = &mut gx[(bi * g.c + ci) * g.h * g.w..][..g.h * g.w];
                let go = &gr[(bi * g.c + ci) * g.ho * g.wo..][..g.ho * g.wo];
                let mut sb = T::zero();
                for &v in go {
                    sb += v;
                }
                gb[ci] += sb;
                for ky in 0..k {
                    for kx in 0..k {
                        let wi = (ci * k + ky) * k + kx;
                        let wv = w[wi];
                        let (lo, hi) = self.cols(g, kx);
                        let mut sw = T::zero();
                        for oy in 0..g.ho {
                            let Some(iy) = self.row(g, oy, ky) else {
                                continue;
                            };
                            let grow = &go[oy * g.wo..(oy + 1) * g.wo];
                            let xrow = &xo[iy * g.w..(iy + 1) * g.w];
                            let gxrow = &mut gxo[iy * g.w..(iy + 1) * g.w];
                            for ox in lo..hi {
                                let ix = ox * s + kx * d - pad;
                                sw += grow[ox] * xrow[ix];
                                gxrow[ix] += grow[ox] * wv;
                            }
                        }
                        gw[wi] += sw;
                    }
                }
            }
        }
        (gx, gw, gb)
    }
}

fn contiguous_slice<'a, T>(v: &'a [T], l: &candle_core::Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("depthwise: non-contiguous input"),
    }
}

impl candle_core::CustomOp3 for DwConv {
    fn name(&self) -> &'static str {
        "freespace-depthwise"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage as S;
        let g = self.geom(l1.dims())?;
        let shape = candle_core::Shape::from((g.b, g.c, g.ho, g.wo));
        let out = match (s1, s2, s3) {
            (S::F32(x), S::F32(w), S::F32(b)) => S::F32(self.fwd(
                &g,
                contiguous_slice(x, l1)?,
                contiguous_slice(w, l2)?,
                contiguous_slice(b, l3)?,
            )),
            (S::F64(x), S::F64(w), S::F64(b)) => S::F64(self.fwd(
                &g,
                contiguous_slice(x, l1)?,
                contiguous_slice(w, l2)?,
                contiguous_slice(b, l3)?,
            )),
            _ => candle_core::bail!("depthwise: f32 or f64 inputs of one dtype"),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.geom(x.dims())?;
        let dev = x.device();
        macro_rules! run {
            ($t:ty) => {{
                let xv = x.flatten_all()?.to_vec1::<$t>()?;
                let wv = w.flatten_all()?.to_vec1::<$t>()?;
                let gv = grad.flatten_all()?.to_vec1::<$t>()?;
                let (gx, gw, gb) = self.bwd_host(&g, &xv, &wv, &gv);
                (
                    Tensor::from_vec(gx, x.shape(), dev)?,
                    Tensor::from_vec(gw, w.shape(), dev)?,
                    Tensor::from_vec(gb, b.shape(), dev)?,
                )
            }};
        }
        let (gx, gw, gb) = match x.dtype() {
            DType::F32 => run!(f32),
            DType::F64 => run!(f64),
            t => candle_core::bail!("depthwise: unsupported dtype {t:?}"),
        };
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// Full `k×k` convolution (groups 1) as im2col: shifted copies `[B, Cin·k², N]` times `w`
/// `[Cout, Cin·k²]` (columns in the weight's `(cin, ky, kx)` order).
pub fn conv_full(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    s: usize,
    d: usize,
) -> candle_core::Result<Tensor> {
    let (bsz, cin, _, _) = x.dims4()?;
    let (cout, _, k, _) = w.dims4()?;
    let (sh, ho, wo) = shifts(x, k, s, d)?;
    let n = ho * wo;
    let parts: Vec<Tensor> = sh
        .iter()
        .map(|t| t.contiguous()?.reshape((bsz, cin, 1, n)))
        .collect::<candle_core::Result<_>>()?;
    let cols = Tensor::cat(&parts, 2)?.reshape((bsz, cin * k * k, n))?;
    let wm = w
        .reshape((1, cout, cin * k * k))?
        .broadcast_as((bsz, cout, cin * k * k))?
        .contiguous()?;
    let y = wm.matmul(&cols)?.broadcast_add(&b.reshape((1, cout, 1))?)?;
    y.reshape((bsz, cout, ho, wo))
}

fn conv(x: &Tensor, c: &ConvSpec, p: &Params, trained: bool) -> Result<Tensor, TrainError> {
    let (w, b) = conv_weights(p, &c.name, trained)?;
    Ok(if c.k == 1 {
        crate::ops::conv1x1(x, &w, Some(&b))?
    } else if c.groups == 1 {
        conv_full(x, &w, &b, c.stride, c.dilation)?
    } else {
        depthwise(x, &w, &b, c.stride, c.dilation)?
    })
}

/// `min(max(x, 0), 6)` (the graph's `Clip(0, 6)`), a custom op whose backward is one masked
/// pass (candle's `clamp` differentiates through `maximum` and `minimum`, several passes).
pub(crate) fn relu6(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(Relu6)
}

struct Relu6;

impl candle_core::CustomOp1 for Relu6 {
    fn name(&self) -> &'static str {
        "freespace-relu6"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage as S;
        let out = match s {
            S::F32(v) => S::F32(
                contiguous_slice(v, l)?
                    .iter()
                    .map(|&x| x.clamp(0.0, 6.0))
                    .collect(),
            ),
            S::F64(v) => S::F64(
                contiguous_slice(v, l)?
                    .iter()
                    .map(|&x| x.clamp(0.0, 6.0))
                    .collect(),
            ),
            _ => candle_core::bail!("relu6: f32 or f64"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        // The gradient passes where 0 < x < 6 (0 at the kinks, as candle's relu).
        let xs = x.contiguous()?;
        let mask = xs.gt(0.0)?.mul(&xs.lt(6.0)?)?.to_dtype(grad.dtype())?;
        Ok(Some(grad.mul(&mask)?))
    }
}

/// The `[out, in]` matrix of 1-D bilinear interpolation with `align_corners` (source
/// `o·(n_in−1)/(n_out−1)`, ONNX `Resize` `coordinate_transformation_mode = align_corners`).
pub fn align_corners_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut m = vec![0f32; n_in * n_out];
    for o in 0..n_out {
        let src = if n_out > 1 {
            o as f64 * (n_in - 1) as f64 / (n_out - 1) as f64
        } else {
            0.0
        };
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let f = (src - i0 as f64) as f32;
        m[o * n_in + i0] += 1.0 - f;
        m[o * n_in + i1] += f;
    }
    m
}

/// Bilinear `align_corners` resize of `[B, C, h, w]` to `[B, C, oh, ow]` as two matmuls.
pub fn resize_align_corners(x: &Tensor, oh: usize, ow: usize) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if h == oh && w == ow {
        return Ok(x.clone());
    }
    let dev = x.device();
    let rx = Tensor::from_vec(align_corners_matrix(w, ow), (ow, w), dev)?.to_dtype(x.dtype())?;
    let ry = Tensor::from_vec(align_corners_matrix(h, oh), (oh, h), dev)?.to_dtype(x.dtype())?;
    let y = x.reshape((b * c * h, w))?.matmul(&rx.t()?)?;
    let y = y.reshape((b * c, h, ow))?.transpose(1, 2)?.contiguous()?;
    let y = y.reshape((b * c * ow, h))?.matmul(&ry.t()?)?;
    y.reshape((b * c, ow, oh))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, c, oh, ow))
}

/// What [`forward_parts`] returns.
pub struct Outputs {
    /// The graph's `features` `[B, 256, h, w]` (stride 4).
    pub features: Tensor,
    /// The 151 ADE20K logits at stride 4, `[B, 151, h, w]`.
    pub ade_logits: Tensor,
}

/// Backbone, ASPP, decoder and 151-class classifier on `x` `[B, 3, H, W]` (values in `[-1, 1]`;
/// each side `8k + 1`, training uses squares).
pub fn forward_parts(cfg: &DeeplabConfig, p: &Params, x: &Tensor) -> Result<Outputs, TrainError> {
    let (_, _, h, w) = x.dims4()?;
    check_size(h)?;
    check_size(w)?;
    let specs = convs();
    let spec = |n: &str| {
        specs
            .iter()
            .find(|c| c.name == n)
            .ok_or_else(|| TrainError::MissingParam(n.to_string()))
    };
    let t0 = cfg.trains("backbone.conv0");
    let mut y = relu6(&conv(x, spec("backbone.conv0")?, p, t0)?)?;
    let mut low = None;
    for (i, &(cin, e, cout, s, _)) in BLOCKS.iter().enumerate() {
        let b = format!("backbone.block{i}");
        let t = cfg.trains(&b);
        let inp = y.clone();
        let mut z = y;
        if e != cin {
            z = relu6(&conv(&z, spec(&format!("{b}.expand"))?, p, t)?)?;
        }
        z = relu6(&conv(&z, spec(&format!("{b}.dw"))?, p, t)?)?;
        if i == LOW_LEVEL_BLOCK {
            low = Some(z.clone());
        }
        z = conv(&z, spec(&format!("{b}.project"))?, p, t)?;
        y = if s == 1 && cin == cout { (z + inp)? } else { z };
    }
    let low = low.ok_or_else(|| TrainError::Config("no low-level block".into()))?;
    let (_, _, fh, fw) = y.dims4()?;
    let a = conv(&y, spec("aspp.conv")?, p, true)?.relu()?;
    let pooled = y.mean_keepdim(2)?.mean_keepdim(3)?;
    let pool = conv(&pooled, spec("aspp.pool")?, p, true)?.relu()?;
    let pool = pool.broadcast_as(a.shape())?.contiguous()?;
    let a = conv(
        &Tensor::cat(&[&pool, &a], 1)?,
        spec("aspp.project")?,
        p,
        true,
    )?
    .relu()?;
    let (_, _, lh, lw) = low.dims4()?;
    debug_assert!(fh <= lh && fw <= lw);
    let a = resize_align_corners(&a, lh, lw)?;
    let l = conv(&low, spec("decoder.low")?, p, true)?.relu()?;
    let z = Tensor::cat(&[&a, &l], 1)?;
    let z = conv(&z, spec("decoder.dw0")?, p, true)?.relu()?;
    let z = conv(&z, spec("decoder.pw0")?, p, true)?.relu()?;
    let z = conv(&z, spec("decoder.dw1")?, p, true)?.relu()?;
    let features = conv(&z, spec("decoder.pw1")?, p, true)?.relu()?;
    let ade_logits = conv(&features, spec("classifier")?, p, true)?;
    Ok(Outputs {
        features,
        ade_logits,
    })
}

/// The free-space logits `[B, 2, h, w]` (class 0 = not free, 1 = free) from 151-class logits:
/// a log-sum-exp over each class group, so their 2-way softmax is the summed ADE20K
/// probability of the group.
pub fn group_logits(cfg: &DeeplabConfig, ade: &Tensor) -> Result<Tensor, TrainError> {
    Ok(crate::ops::group_logits(ade, &cfg.free_classes)?)
}

/// Free-space logits `[B, 2, S, S]` at the input size (the grouped logits resized with
/// `align_corners`, as the graph's final `Resize`).
pub fn forward(cfg: &DeeplabConfig, p: &Params, x: &Tensor) -> Result<Tensor, TrainError> {
    let (_, _, h, w) = x.dims4()?;
    let o = forward_parts(cfg, p, x)?;
    let g = group_logits(cfg, &o.ade_logits)?;
    Ok(resize_align_corners(&g, h, w)?)
}

/// Free-space probability `[B, h, w]` of 2-class logits (softmax, class 1).
pub fn free_probability(logits2: &Tensor) -> Result<Tensor, TrainError> {
    let d = (logits2.narrow(1, 1, 1)? - logits2.narrow(1, 0, 1)?)?;
    let p = (d.neg()?.exp()? + 1.0)?.recip()?;
    Ok(p.squeeze(1)?.to_dtype(DType::F32)?)
}

/// Symmetric range (`[0,1]` → `[-1,1]`, i.e. `byte / 127.5 − 1`) in place.
pub fn symmetric(chw: &mut [f32]) {
    for v in chw {
        *v = *v * 2.0 - 1.0;
    }
}

/// DeepLab on photos: the [`Task`](crate::trainer::Task) for `--arch deeplabv3-ade`. Views are
/// letterboxed ([`Fit::Letterbox`](crate::data::Fit): the photo at the top left, long side =
/// `size`, grey padding whose pixels the loss and the validation IoU skip), as the exported
/// manifest feeds the model; the size is `8k + 1`.
pub type DeeplabTask<'a> = crate::trainer::PhotoTask<'a, &'a DeeplabConfig>;

impl crate::trainer::PhotoNet for &DeeplabConfig {
    /// `[-1, 1]` ([`symmetric`]).
    fn normalise(&self, chw: &mut [f32]) {
        symmetric(chw)
    }
    fn forward(&self, p: &Params, x: &Tensor, _mode: crate::segformer::Mode) -> Result<Tensor, TrainError> {
        forward(self, p, x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use candle_core::Device;
    use crate::data::Augment;
    use crate::trainer::{testing, train, TrainConfig};

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = Rng::new(seed);
        let n: usize = shape.iter().product();
        Tensor::from_vec(
            (0..n).map(|_| rng.normal() as f64).collect::<Vec<_>>(),
            shape,
            &Device::Cpu,
        )
        .unwrap()
    }

    #[test]
    fn strided_dilated_convs_match_candle_conv2d() {
        let x = randn(&[2, 3, 9, 9], 1);
        for (s, d) in [(1, 1), (2, 1), (1, 2), (1, 4), (2, 2)] {
            let w = randn(&[3, 1, 3, 3], 2);
            let b = randn(&[3], 3);
            let want = x
                .conv2d(&w, d, s, d, 3)
                .unwrap()
                .broadcast_add(&b.reshape((1, 3, 1, 1)).unwrap())
                .unwrap();
            let got = depthwise(&x, &w, &b, s, d).unwrap();
            assert_eq!(got.dims(), want.dims(), "s{s} d{d}");
            assert!(max_diff(&got, &want) < 1e-12, "dw s{s} d{d}");
            let wf = randn(&[4, 3, 3, 3], 4);
            let bf = randn(&[4], 5);
            let want = x
                .conv2d(&wf, d, s, d, 1)
                .unwrap()
                .broadcast_add(&bf.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let got = conv_full(&x, &wf, &bf, s, d).unwrap();
            assert!(max_diff(&got, &want) < 1e-12, "full s{s} d{d}");
        }
    }

    /// Central-difference check of every input's gradient of `sum(f(inputs) * r)` (f64).
    fn check_grads(inputs: &[Tensor], f: &dyn Fn(&[Tensor]) -> Tensor) {
        let vars: Vec<candle_core::Var> = inputs
            .iter()
            .map(|t| candle_core::Var::from_tensor(t).unwrap())
            .collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&ts);
        let r = randn(y.dims(), 99);
        let obj = |xs: &[Tensor]| {
            (f(xs) * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in vars.iter().enumerate() {
            let ga: Vec<f64> = g
                .get(v.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f64> = inputs[i].flatten_all().unwrap().to_vec1().unwrap();
            for j in 0..base.len() {
                let at = |e: f64| {
                    let mut p = base.clone();
                    p[j] += e;
                    let mut xs = inputs.to_vec();
                    xs[i] = Tensor::from_vec(p, inputs[i].dims(), &Device::Cpu).unwrap();
                    obj(&xs)
                };
                let num = (at(1e-5) - at(-1e-5)) / 2e-5;
                assert!(
                    (num - ga[j]).abs() < 1e-6 * (1.0 + num.abs()),
                    "input {i} element {j}: {num} vs {}",
                    ga[j]
                );
            }
        }
    }

    #[test]
    fn strided_dilated_conv_gradients_are_numeric() {
        for (s, d) in [(2, 1), (1, 2)] {
            check_grads(
                &[
                    randn(&[2, 2, 5, 6], 9),
                    randn(&[2, 1, 3, 3], 7),
                    randn(&[2], 8),
                ],
                &|t| depthwise(&t[0], &t[1], &t[2], s, d).unwrap(),
            );
            check_grads(
                &[
                    randn(&[1, 2, 5, 5], 3),
                    randn(&[3, 2, 3, 3], 4),
                    randn(&[3], 5),
                ],
                &|t| conv_full(&t[0], &t[1], &t[2], s, d).unwrap(),
            );
        }
    }

    #[test]
    fn align_corners_matches_onnx_rule() {
        // 2 → 3 with align_corners: the middle sample is the mean of the ends.
        assert_eq!(
            align_corners_matrix(2, 3),
            vec![1.0, 0.0, 0.5, 0.5, 0.0, 1.0]
        );
        // 1 → n broadcasts.
        assert!(align_corners_matrix(1, 4).iter().all(|&v| v == 1.0));
        let m = align_corners_matrix(65, 129);
        for r in m.chunks(65) {
            assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn grouped_logits_give_the_summed_class_probability() {
        let cfg = DeeplabConfig::new(vec![4, 7, 29]);
        let z = randn(&[1, NUM_CLASSES, 2, 3], 4)
            .to_dtype(DType::F32)
            .unwrap();
        let g = group_logits(&cfg, &z).unwrap();
        let p = free_probability(&g)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let sm = crate::ops::softmax_last(&z.permute((0, 2, 3, 1)).unwrap()).unwrap();
        let sm = sm.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (px, &pf) in p.iter().enumerate() {
            let s: f32 = cfg
                .free_classes
                .iter()
                .map(|&c| sm[px * NUM_CLASSES + c])
                .sum();
            assert!((s - pf).abs() < 1e-6, "{s} vs {pf}");
        }
    }

    #[test]
    fn sizes_and_freezing() {
        assert!(check_size(513).is_ok() && check_size(321).is_ok() && check_size(33).is_ok());
        assert!(check_size(512).is_err() && check_size(25).is_err());
        assert_eq!(logit_size(513), 129);
        let cfg = DeeplabConfig::new(vec![4]);
        assert!(!cfg.trains("backbone.conv0") && !cfg.trains("backbone.block6.dw"));
        assert!(
            cfg.trains("backbone.block7.expand")
                && cfg.trains("classifier")
                && cfg.trains("aspp.pool")
        );
        let p = cfg.init(0).unwrap();
        // The graph's 2,3xx,xxx float weights: every conv weight and bias.
        assert_eq!(p.iter().count(), 2 * convs().len());
        assert!(p.count_trainable() < p.iter().map(|(_, v)| v.elem_count()).sum::<usize>());
    }

    #[test]
    fn tiny_deeplab_finetune_learns_and_resumes_deterministically() {
        let mut cfg = DeeplabConfig::new(vec![1, 5]);
        cfg.train_from_block = 14;
        let data = testing::toy(4);
        let task = DeeplabTask {
            net: &cfg,
            train: &data,
            val: &data[..2],
            size: 33,
            aug: Augment::TRAIN,
            fit: crate::data::Fit::Letterbox,
        };
        let dir = tempfile::tempdir().unwrap();
        let tc = testing::schedule(&dir.path().join("a"), "deeplabv3-ade", 4, 2, 0.02, 5);
        // Generated weights (Kaiming), a 33² input.
        let mut run = |tc: &TrainConfig, resume: bool, seed: u64| {
            let p = cfg.init(seed).unwrap();
            let s = train(&task, &p, tc, resume, &mut |_| {}).unwrap();
            (p, s)
        };
        let (p, s) = testing::straight_equals_resumed(&tc, &mut run);
        let host = |q: &Params| q.get("backbone.block2.dw.weight").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(host(&p), host(&cfg.init(3).unwrap()), "a frozen block moved");
        // Same seed, same losses.
        let (_, s2) = run(&TrainConfig { checkpoint_dir: dir.path().join("c"), ..tc }, false, 3);
        for (a, b) in s.epochs.iter().zip(&s2.epochs) {
            assert_eq!(a.loss, b.loss);
        }
    }
}
