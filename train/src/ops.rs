//! Differentiable building blocks composed from candle primitives that have a backward pass.
//!
//! candle 0.11 has no backward for `candle_nn::ops::softmax_last_dim`, the fused
//! `candle_nn::ops::layer_norm` or `upsample_bilinear2d`, and its grouped convolution runs one
//! convolution per group (slow for depth-wise 3×3 with 1024 channels). The versions here use
//! only `exp`, `sum`, `mean`, `sqrt`, `matmul`, `narrow`, broadcast arithmetic and `conv2d`, all
//! of which candle can differentiate; `tests` checks the gradients numerically.

use candle_core::{DType, Device, Result, Tensor, D};

/// Softmax over the last dimension (max-subtracted for stability; the max is detached, which
/// leaves the gradient unchanged because softmax is shift-invariant).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

/// Log-softmax over dimension 1 (the class axis of `[B, K, H, W]` logits).
pub fn log_softmax_dim1(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(1)?.detach();
    let xs = x.broadcast_sub(&m)?;
    let lse = xs.exp()?.sum_keepdim(1)?.log()?;
    xs.broadcast_sub(&lse)
}

/// Two-class logits `[B,2,h,w]` (0 = not free, 1 = free) from `K`-class logits: the
/// log-sum-exp over the `free` classes and over all others, so their 2-way soft-max equals the
/// summed `K`-way soft-max probability of each group (how a pretrained segmenter's classifier
/// starts as a free-space head with its own probabilities).
pub fn group_logits(x: &Tensor, free: &[usize]) -> Result<Tensor> {
    let k = x.dim(1)?;
    let f: Vec<u32> = free.iter().filter(|&&c| c < k).map(|&c| c as u32).collect();
    let o: Vec<u32> = (0..k as u32).filter(|c| !f.contains(c)).collect();
    if f.is_empty() || o.is_empty() {
        candle_core::bail!("group_logits: {} free of {k} classes leaves a group empty", f.len());
    }
    let lse = |idx: Vec<u32>| -> Result<Tensor> {
        let n = idx.len();
        let g = x.index_select(&Tensor::from_vec(idx, n, x.device())?, 1)?;
        let m = g.max_keepdim(1)?.detach();
        g.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()?.broadcast_add(&m)
    };
    Tensor::cat(&[&lse(o)?, &lse(f)?], 1)
}

/// Layer norm over the last dimension: `(x - mean) / sqrt(var + eps) * w + b` (biased variance,
/// as PyTorch's `nn.LayerNorm`). The affine part is a matmul with `diag(w)` plus a rank-one
/// bias matmul so that its backward is two GEMMs (candle's sum over leading dimensions, which a
/// broadcast backward needs, is slow).
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let inv = (var + eps)?.sqrt()?.recip()?;
    let xh = xc.broadcast_mul(&inv)?;
    let dims = xh.dims().to_vec();
    let c = *dims.last().unwrap_or(&1);
    let rows = xh.elem_count() / c.max(1);
    let diag = Tensor::eye(c, xh.dtype(), xh.device())?.broadcast_mul(&w.reshape((1, c))?)?;
    let y = add_row_bias(&xh.reshape((rows, c))?.matmul(&diag)?, b)?;
    y.reshape(dims)
}

/// `y + b` for `y` `[R, C]` and `b` `[C]`, as `y + 1_R b^T` (a GEMM in the backward).
pub fn add_row_bias(y: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (r, c) = y.dims2()?;
    let ones = Tensor::ones((r, 1), y.dtype(), y.device())?;
    y + ones.matmul(&b.reshape((1, c))?)?
}

/// `x @ w^T + b` over the last dimension; `w` is `[out, in]` (PyTorch `nn.Linear` layout).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let cin = *dims.last().unwrap_or(&0);
    let rows: usize = dims[..dims.len().saturating_sub(1)].iter().product();
    let y = x.reshape((rows, cin))?.matmul(&w.t()?)?;
    let y = match b {
        Some(b) => add_row_bias(&y, b)?,
        None => y,
    };
    let mut out = dims;
    if let Some(l) = out.last_mut() {
        *l = w.dim(0)?;
    }
    y.reshape(out)
}

/// A 1×1 convolution on `[B, Cin, H, W]` with `w` `[Cout, Cin, 1, 1]`, as a batched matmul.
pub fn conv1x1(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (bsz, cin, h, wd) = x.dims4()?;
    let cout = w.dim(0)?;
    let w2 = w
        .reshape((1, cout, cin))?
        .broadcast_as((bsz, cout, cin))?
        .contiguous()?;
    let y = w2.matmul(&x.reshape((bsz, cin, h * wd))?)?;
    let y = match b {
        Some(b) => y.broadcast_add(&b.reshape((1, cout, 1))?)?,
        None => y,
    };
    y.reshape((bsz, cout, h, wd))
}

/// Depth-wise 3×3 convolution with padding 1 on `[B, C, H, W]`; `w` is `[C, 1, 3, 3]`, `b` `[C]`.
/// The nine shifted copies are stacked to `[C, 9, B·H·W]` and contracted with `w` `[C, 1, 9]` in
/// one batched matmul (differentiable, and far faster in candle than a per-group conv or
/// broadcast products, whose backward needs slow leading-dimension sums).
pub fn depthwise3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (bsz, c, h, wd) = x.dims4()?;
    let xt = x.transpose(0, 1)?.contiguous()?; // [C, B, H, W]
    let xp = xt.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let n = bsz * h * wd;
    let mut shifts = Vec::with_capacity(9);
    for ky in 0..3 {
        for kx in 0..3 {
            shifts.push(
                xp.narrow(2, ky, h)?
                    .narrow(3, kx, wd)?
                    .contiguous()?
                    .reshape((c, 1, n))?,
            );
        }
    }
    let s = Tensor::cat(&shifts, 1)?; // [C, 9, N]
    let y = w.reshape((c, 1, 9))?.matmul(&s)?.reshape((c, n))?; // [C, N]
    let ones = Tensor::ones((1, n), y.dtype(), y.device())?;
    let y = (y + b.reshape((c, 1))?.matmul(&ones)?)?;
    y.reshape((c, bsz, h, wd))?.transpose(0, 1)?.contiguous()
}

/// The `[out, in]` matrix of 1-D bilinear interpolation with PyTorch's `align_corners=False`
/// (half-pixel centres, source coordinates clamped at 0): `y = M x`.
pub fn interp_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut m = vec![0f32; n_in * n_out];
    let scale = n_in as f64 / n_out as f64;
    for o in 0..n_out {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let f = (src - i0 as f64) as f32;
        m[o * n_in + i0] += 1.0 - f;
        m[o * n_in + i1] += f;
    }
    m
}

/// [`interp_matrix`] as a tensor of `dtype`.
pub fn interp_tensor(n_in: usize, n_out: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    Tensor::from_vec(interp_matrix(n_in, n_out), (n_out, n_in), dev)?.to_dtype(dtype)
}

/// Bilinear resize of `[B, C, h, w]` to `[B, C, H, W]` (PyTorch `interpolate(mode="bilinear",
/// align_corners=False)`), as two matmuls with fixed interpolation matrices: differentiable in
/// candle and exported to ONNX as the same two `MatMul`s.
pub fn upsample_bilinear(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if h == out_h && w == out_w {
        return Ok(x.clone());
    }
    let rx = interp_tensor(w, out_w, x.dtype(), x.device())?;
    let ry = interp_tensor(h, out_h, x.dtype(), x.device())?;
    let y = x.reshape((b * c * h, w))?.matmul(&rx.t()?)?; // [BCh, W]
    let y = y
        .reshape((b * c, h, out_w))?
        .transpose(1, 2)?
        .contiguous()?; // [BC, W, h]
    let y = y.reshape((b * c * out_w, h))?.matmul(&ry.t()?)?; // [BCW, H]
    y.reshape((b * c, out_w, out_h))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, c, out_h, out_w))
}

/// Batch statistics for [`batch_norm_train`]: per-channel mean and biased variance of
/// `[B, C, H, W]`.
pub fn channel_stats(x: &Tensor) -> Result<(Tensor, Tensor)> {
    let c = x.dim(1)?;
    let mean = x.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?;
    let var = x
        .broadcast_sub(&mean)?
        .sqr()?
        .mean_keepdim(0)?
        .mean_keepdim(2)?
        .mean_keepdim(3)?;
    Ok((mean.reshape(c)?, var.reshape(c)?))
}

/// Batch norm of `[B, C, H, W]` with the given per-channel mean/variance `[C]`.
pub fn batch_norm(
    x: &Tensor,
    mean: &Tensor,
    var: &Tensor,
    w: &Tensor,
    b: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let c = x.dim(1)?;
    let r = |t: &Tensor| t.reshape((1, c, 1, 1));
    let inv = (var + eps)?.sqrt()?.recip()?;
    x.broadcast_sub(&r(mean)?)?
        .broadcast_mul(&r(&inv)?)?
        .broadcast_mul(&r(w)?)?
        .broadcast_add(&r(b)?)
}

/// Exact (erf) GELU, as `nn.GELU()` / HF `hidden_act = "gelu"`.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    x.gelu_erf()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Central-difference check of d(sum(f(x) * r))/dx against candle's backward, in f64.
    fn check_grad(shape: &[usize], f: &dyn Fn(&Tensor) -> Result<Tensor>) {
        let dev = Device::Cpu;
        let n: usize = shape.iter().product();
        let mut rng = crate::rng::Rng::new(7);
        let xs: Vec<f64> = (0..n).map(|_| rng.normal() as f64).collect();
        let x = candle_core::Var::from_tensor(&Tensor::from_vec(xs.clone(), shape, &dev).unwrap())
            .unwrap();
        let y = f(x.as_tensor()).unwrap();
        let m = y.elem_count();
        let rs: Vec<f64> = (0..m).map(|_| rng.normal() as f64).collect();
        let r = Tensor::from_vec(rs, y.shape(), &dev).unwrap();
        let obj = |t: &Tensor| -> f64 {
            (f(t).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let loss = (y * &r).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let ga: Vec<f64> = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let eps = 1e-5;
        for i in 0..n {
            let mut p = xs.clone();
            p[i] += eps;
            let mut q = xs.clone();
            q[i] -= eps;
            let fp = obj(&Tensor::from_vec(p, shape, &dev).unwrap());
            let fq = obj(&Tensor::from_vec(q, shape, &dev).unwrap());
            let num = (fp - fq) / (2.0 * eps);
            assert!(
                (num - ga[i]).abs() < 1e-5 * (1.0 + num.abs()),
                "element {i}: numeric {num} analytic {}",
                ga[i]
            );
        }
    }

    #[test]
    fn softmax_matches_reference_and_grad() {
        let x = Tensor::new(&[[1f32, 2., 3.], [0., 0., 10.]], &Device::Cpu).unwrap();
        let s = softmax_last(&x).unwrap().to_vec2::<f32>().unwrap();
        let e: Vec<f32> = [1f32, 2., 3.].iter().map(|v| v.exp()).collect();
        let z: f32 = e.iter().sum();
        for j in 0..3 {
            assert!((s[0][j] - e[j] / z).abs() < 1e-6);
        }
        check_grad(&[2, 3, 4], &|t| softmax_last(t));
        check_grad(&[2, 3, 2, 2], &|t| log_softmax_dim1(t));
    }

    #[test]
    fn group_logits_give_the_group_probability_and_a_gradient() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(vec![0.5f32, -1.0, 2.0, 0.1, 0.0, 3.0], (1, 3, 1, 2), &dev).unwrap();
        let g = group_logits(&x, &[0, 2]).unwrap();
        let p_k = log_softmax_dim1(&x).unwrap().exp().unwrap();
        let p_2 = log_softmax_dim1(&g).unwrap().exp().unwrap();
        let want = (p_k.narrow(1, 0, 1).unwrap() + p_k.narrow(1, 2, 1).unwrap()).unwrap();
        let got = p_2.narrow(1, 1, 1).unwrap();
        let d = (want - got).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-6, "{d}");
        assert!(group_logits(&x, &[0, 1, 2]).is_err());
        check_grad(&[2, 4, 2, 2], &|t| group_logits(t, &[1, 3]));
    }

    #[test]
    fn layer_norm_grad() {
        let dev = Device::Cpu;
        let w = Tensor::new(&[0.5f64, -1.0, 2.0, 1.5], &dev).unwrap();
        let b = Tensor::new(&[0.1f64, 0.2, -0.3, 0.0], &dev).unwrap();
        check_grad(&[3, 4], &|t| layer_norm(t, &w, &b, 1e-5));
        let y = layer_norm(
            &Tensor::new(&[[1f64, 2., 3., 4.]], &dev).unwrap(),
            &Tensor::ones(4, DType::F64, &dev).unwrap(),
            &Tensor::zeros(4, DType::F64, &dev).unwrap(),
            0.0,
        )
        .unwrap();
        let v = y.to_vec2::<f64>().unwrap();
        assert!((v[0][0] + 1.3416407864998738).abs() < 1e-9);
    }

    #[test]
    fn bilinear_matches_pytorch_and_grad() {
        // torch.nn.functional.interpolate(torch.tensor([[[[1.,2.],[3.,4.]]]]), size=(4,4),
        // mode="bilinear", align_corners=False)[0,0,0] == [1.0, 1.25, 1.75, 2.0]
        let x = Tensor::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu).unwrap();
        let y = upsample_bilinear(&x, 4, 4)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(&y[0..4], &[1.0, 1.25, 1.75, 2.0]);
        assert_eq!(&y[4..8], &[1.5, 1.75, 2.25, 2.5]);
        check_grad(&[1, 2, 2, 3], &|t| upsample_bilinear(t, 5, 7));
        // Rows of the interpolation matrix sum to one.
        let m = interp_matrix(7, 28);
        for r in m.chunks(7) {
            assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn depthwise_matches_grouped_conv_and_grad() {
        let dev = Device::Cpu;
        let mut rng = crate::rng::Rng::new(3);
        let c = 3;
        let w = Tensor::from_vec(
            (0..c * 9).map(|_| rng.normal() as f64).collect::<Vec<_>>(),
            (c, 1, 3, 3),
            &dev,
        )
        .unwrap();
        let b = Tensor::from_vec(vec![0.1f64, -0.2, 0.3], c, &dev).unwrap();
        let x = Tensor::from_vec(
            (0..2 * c * 20)
                .map(|_| rng.normal() as f64)
                .collect::<Vec<_>>(),
            (2, c, 4, 5),
            &dev,
        )
        .unwrap();
        let a = depthwise3x3(&x, &w, &b).unwrap();
        let r = x
            .conv2d(&w, 1, 1, 1, c)
            .unwrap()
            .broadcast_add(&b.reshape((1, c, 1, 1)).unwrap())
            .unwrap();
        let d = (a - r)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(d < 1e-12, "{d}");
        check_grad(&[1, 3, 3, 4], &|t| depthwise3x3(t, &w, &b));
    }

    #[test]
    fn batch_norm_and_conv1x1_grad() {
        let dev = Device::Cpu;
        let w = Tensor::new(&[1.5f64, 0.5], &dev).unwrap();
        let b = Tensor::new(&[0.1f64, -0.1], &dev).unwrap();
        check_grad(&[2, 2, 2, 2], &|t| {
            let (m, v) = channel_stats(t)?;
            batch_norm(t, &m, &v, &w, &b, 1e-5)
        });
        let k = Tensor::new(
            &[
                [[[0.3f64]], [[-0.7]]],
                [[[1.1]], [[0.2]]],
                [[[0.0]], [[0.5]]],
            ],
            &dev,
        )
        .unwrap();
        let kb = Tensor::new(&[0.1f64, 0.2, 0.3], &dev).unwrap();
        check_grad(&[2, 2, 2, 3], &|t| conv1x1(t, &k, Some(&kb)));
        let x = Tensor::new(&[[[[1f64, 2.]], [[3., 4.]]]], &dev).unwrap();
        let y = conv1x1(&x, &k, Some(&kb)).unwrap();
        let r = x
            .conv2d(&k, 0, 1, 1, 1)
            .unwrap()
            .broadcast_add(&kb.reshape((1, 3, 1, 1)).unwrap())
            .unwrap();
        assert!(
            (y - r)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                < 1e-12
        );
    }
}
