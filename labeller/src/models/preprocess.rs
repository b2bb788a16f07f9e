//! Image → input tensor (size policy, fit, normalisation) and output maps → image size.

use freespace_core::image::RgbImage;

use super::manifest::{ColorRange, Fit, InputSpec, SizePolicy};

/// How one image is placed in the input tensor: the image, resized to
/// `content_w × content_h`, sits at the top-left of a `tensor_w × tensor_h` tensor (equal sizes
/// unless letterboxed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    /// Tensor width.
    pub tensor_w: usize,
    /// Tensor height.
    pub tensor_h: usize,
    /// Width of the image area inside the tensor.
    pub content_w: usize,
    /// Height of the image area inside the tensor.
    pub content_h: usize,
}

fn round_down_multiple(v: f64, m: u32) -> usize {
    let m = m.max(1) as usize;
    ((v.max(0.0) as usize) / m).max(1) * m
}

/// The placement of a `img_w × img_h` image; `long_side` overrides a `multiple_of` target.
pub fn plan(spec: &InputSpec, img_w: usize, img_h: usize, long_side: Option<u32>) -> Plan {
    let (iw, ih) = (img_w.max(1) as f64, img_h.max(1) as f64);
    let (tw, th) = match spec.size {
        SizePolicy::Fixed { width, height } => (width as usize, height as usize),
        SizePolicy::MultipleOf {
            multiple,
            long_side: target,
        } => {
            let target = long_side.unwrap_or(target).max(multiple) as f64;
            let s = target / iw.max(ih);
            (
                round_down_multiple(iw * s, multiple),
                round_down_multiple(ih * s, multiple),
            )
        }
    };
    match spec.fit {
        Fit::Stretch => Plan {
            tensor_w: tw,
            tensor_h: th,
            content_w: tw,
            content_h: th,
        },
        Fit::Letterbox => {
            let s = (tw as f64 / iw).min(th as f64 / ih);
            let cw = ((iw * s).round() as usize).clamp(1, tw);
            let ch = ((ih * s).round() as usize).clamp(1, th);
            Plan {
                tensor_w: tw,
                tensor_h: th,
                content_w: cw,
                content_h: ch,
            }
        }
    }
}

/// CHW RGB values in `[0,1]` (one plane per channel) → the model's input: its range and
/// mean/std, the same per-channel map the labeller applies to bytes (used by `freespace train`
/// to run a features model on its augmented views).
pub fn normalize_unit_chw(chw: &[f32], spec: &InputSpec) -> Vec<f32> {
    let (a, b) = affine(spec);
    let plane = (chw.len() / 3).max(1);
    chw.iter()
        .enumerate()
        .map(|(i, &v)| {
            let c = (i / plane).min(2);
            a[c] * (v * 255.0) + b[c]
        })
        .collect()
}

/// Per-channel affine map `v = a[c] · byte + b[c]` equivalent to range + mean/std.
fn affine(spec: &InputSpec) -> ([f32; 3], [f32; 3]) {
    let (scale, offset) = match spec.range {
        ColorRange::Unit => (1.0 / 255.0, 0.0),
        ColorRange::Byte => (1.0, 0.0),
        ColorRange::Symmetric => (1.0 / 127.5, -1.0),
    };
    let mean = spec.mean.unwrap_or([0.0; 3]);
    let std = spec.std.unwrap_or([1.0; 3]);
    let mut a = [0.0; 3];
    let mut b = [0.0; 3];
    for c in 0..3 {
        a[c] = scale / std[c];
        b[c] = (offset - mean[c]) / std[c];
    }
    (a, b)
}

/// Resizes an RGB image with a triangle filter (bilinear when enlarging; when shrinking its
/// support widens with the factor, so it averages like an area filter). The numbers are those
/// of `image::imageops::resize(.., FilterType::Triangle)` bit for bit (tested), computed about
/// 3× faster (512×384 → 768×576: 7 ms, not 22). Returns the input unchanged at equal size.
pub fn resize_rgb(image: &RgbImage, w: usize, h: usize) -> RgbImage {
    let (sw, sh) = (image.width(), image.height());
    if sw == w && sh == h {
        return image.clone();
    }
    if sw == 0 || sh == 0 || w == 0 || h == 0 {
        return RgbImage::new(w, h);
    }
    let (ys, xs) = (triangle_taps(sh, h), triangle_taps(sw, w));
    let src = image.as_raw();
    // Vertical pass first, into float rows, as the `image` crate does.
    let mut tmp = vec![0f32; sw * h * 3];
    for (row, (top, ws)) in tmp.chunks_exact_mut(sw * 3).zip(&ys) {
        for (k, &wt) in ws.iter().enumerate() {
            let line = &src[(top + k) * sw * 3..(top + k + 1) * sw * 3];
            for (t, &v) in row.iter_mut().zip(line) {
                *t += v as f32 * wt;
            }
        }
    }
    let mut out = vec![0u8; w * h * 3];
    for (orow, trow) in out.chunks_exact_mut(w * 3).zip(tmp.chunks_exact(sw * 3)) {
        for (o, (left, ws)) in orow.chunks_exact_mut(3).zip(&xs) {
            let mut t = [0f32; 3];
            for (k, &wt) in ws.iter().enumerate() {
                let p = &trow[(left + k) * 3..(left + k) * 3 + 3];
                for c in 0..3 {
                    t[c] += p[c] * wt;
                }
            }
            for c in 0..3 {
                o[c] = t[c].clamp(0.0, 255.0).round() as u8;
            }
        }
    }
    RgbImage::from_raw(w, h, out).unwrap_or_else(|_| RgbImage::new(w, h))
}

/// For each of `dst` output pixels along one axis: the first source pixel and the normalised
/// triangle weights, computed with the `image` crate's `f32` arithmetic (same order, so the
/// same bits).
fn triangle_taps(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let ratio = src as f32 / dst as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio;
    (0..dst)
        .map(|o| {
            let input = (o as f32 + 0.5) * ratio;
            let left = ((input - support).floor() as i64).clamp(0, src as i64 - 1);
            let right = ((input + support).ceil() as i64).clamp(left + 1, src as i64);
            let centre = input - 0.5;
            let mut ws: Vec<f32> = (left..right)
                .map(|i| {
                    let x = ((i as f32 - centre) / sratio).abs();
                    if x < 1.0 {
                        1.0 - x
                    } else {
                        0.0
                    }
                })
                .collect();
            let sum: f32 = ws.iter().fold(0.0, |a, &b| a + b);
            for v in ws.iter_mut() {
                *v /= sum;
            }
            (left as usize, ws)
        })
        .collect()
}

/// The NCHW float tensor data for `image` under `spec` and `plan`.
pub fn to_tensor(image: &RgbImage, spec: &InputSpec, plan: &Plan) -> Vec<f32> {
    let (a, b) = affine(spec);
    let resized = resize_rgb(image, plan.content_w, plan.content_h);
    let (tw, th) = (plan.tensor_w, plan.tensor_h);
    let plane = tw * th;
    let pad = spec.pad.unwrap_or([127.5; 3]);
    let mut out = vec![0.0f32; 3 * plane];
    for c in 0..3 {
        out[c * plane..(c + 1) * plane].fill(a[c] * pad[c] + b[c]);
    }
    let raw = resized.as_raw();
    for y in 0..plan.content_h {
        for x in 0..plan.content_w {
            let i = (y * plan.content_w + x) * 3;
            for c in 0..3 {
                out[c * plane + y * tw + x] = a[c] * raw[i + c] as f32 + b[c];
            }
        }
    }
    out
}

/// Bilinear resampling (half-pixel centres) of the top-left `region_w × region_h` area (in
/// source pixels, fractional allowed) of a `sw × sh` plane onto `dw × dh`.
pub fn resample(
    src: &[f32],
    sw: usize,
    sh: usize,
    region_w: f64,
    region_h: f64,
    dw: usize,
    dh: usize,
) -> Vec<f32> {
    let sx = region_w / dw.max(1) as f64;
    let sy = region_h / dh.max(1) as f64;
    resample_affine(
        src,
        sw,
        sh,
        (sx, 0.5 * sx - 0.5),
        (sy, 0.5 * sy - 0.5),
        dw,
        dh,
    )
}

/// Bilinear resampling of a `sw × sh` plane onto `dw × dh` where destination pixel `(x, y)`
/// reads source coordinate `(ax.0·x + ax.1, ay.0·y + ay.1)` (pixel centres at integers),
/// clamped to the plane.
pub fn resample_affine(
    src: &[f32],
    sw: usize,
    sh: usize,
    ax: (f64, f64),
    ay: (f64, f64),
    dw: usize,
    dh: usize,
) -> Vec<f32> {
    let mut out = vec![0.0f32; dw * dh];
    if sw == 0 || sh == 0 || src.len() < sw * sh {
        return out;
    }
    let coord = |d: usize, (a, b): (f64, f64), n: usize| -> (usize, usize, f32) {
        let u = (d as f64 * a + b).clamp(0.0, (n - 1) as f64);
        let i0 = u.floor() as usize;
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, (u - i0 as f64) as f32)
    };
    let xs: Vec<(usize, usize, f32)> = (0..dw).map(|x| coord(x, ax, sw)).collect();
    for y in 0..dh {
        let (y0, y1, fy) = coord(y, ay, sh);
        let r0 = &src[y0 * sw..(y0 + 1) * sw];
        let r1 = &src[y1 * sw..(y1 + 1) * sw];
        let row = &mut out[y * dw..(y + 1) * dw];
        for (x, &(x0, x1, fx)) in xs.iter().enumerate() {
            let top = r0[x0] + (r0[x1] - r0[x0]) * fx;
            let bot = r1[x0] + (r1[x1] - r1[x0]) * fx;
            row[x] = top + (bot - top) * fy;
        }
    }
    out
}

/// Maps a model output plane of `ow × oh` (covering the whole tensor of `plan`) back to the
/// image size `iw × ih`, cropping letterbox padding.
pub fn plane_to_image(
    src: &[f32],
    ow: usize,
    oh: usize,
    plan: &Plan,
    iw: usize,
    ih: usize,
) -> Vec<f32> {
    let rw = plan.content_w as f64 * ow as f64 / plan.tensor_w.max(1) as f64;
    let rh = plan.content_h as f64 * oh as f64 / plan.tensor_h.max(1) as f64;
    resample(src, ow, oh, rw, rh, iw, ih)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::FilterType;
    use crate::models::manifest::Layout;

    fn spec(size: SizePolicy, fit: Fit, range: ColorRange) -> InputSpec {
        InputSpec {
            name: "x".into(),
            layout: Layout::Nchw,
            range,
            mean: None,
            std: None,
            size,
            fit,
            pad: None,
        }
    }

    #[test]
    fn resize_matches_the_image_crate_bit_for_bit() {
        let (sw, sh) = (37usize, 23usize);
        let raw: Vec<u8> = (0..sw * sh * 3).map(|i| ((i * 73 + 11) % 256) as u8).collect();
        let img = RgbImage::from_raw(sw, sh, raw.clone()).unwrap();
        let reference = image::RgbImage::from_raw(sw as u32, sh as u32, raw).unwrap();
        for (w, h) in [(80, 51), (37, 40), (60, 23), (768, 576), (12, 9), (5, 30), (36, 22), (1, 1)] {
            let fast = resize_rgb(&img, w, h);
            let slow = image::imageops::resize(&reference, w as u32, h as u32, FilterType::Triangle);
            assert_eq!((fast.width(), fast.height()), (w, h));
            assert!(fast.as_raw() == slow.as_raw().as_slice(), "{w}x{h} differs");
        }
    }

    #[test]
    fn plans() {
        let s = spec(
            SizePolicy::MultipleOf {
                multiple: 64,
                long_side: 640,
            },
            Fit::Stretch,
            ColorRange::Unit,
        );
        assert_eq!(
            plan(&s, 640, 480, None),
            Plan {
                tensor_w: 640,
                tensor_h: 448,
                content_w: 640,
                content_h: 448
            }
        );
        let v = spec(
            SizePolicy::MultipleOf {
                multiple: 14,
                long_side: 224,
            },
            Fit::Stretch,
            ColorRange::Unit,
        );
        assert_eq!(plan(&v, 640, 480, None).tensor_h, 168);
        assert_eq!(plan(&v, 640, 480, Some(336)).tensor_w, 336);
        assert_eq!(plan(&v, 10, 1000, None).tensor_w, 14);
        let d = spec(
            SizePolicy::Fixed {
                width: 513,
                height: 513,
            },
            Fit::Letterbox,
            ColorRange::Symmetric,
        );
        assert_eq!(
            plan(&d, 640, 480, None),
            Plan {
                tensor_w: 513,
                tensor_h: 513,
                content_w: 513,
                content_h: 385
            }
        );
    }

    #[test]
    fn normalisation_and_padding() {
        let mut s = spec(
            SizePolicy::Fixed {
                width: 4,
                height: 4,
            },
            Fit::Letterbox,
            ColorRange::Symmetric,
        );
        let img = RgbImage::from_raw(4, 2, vec![255; 24]).expect("img");
        let p = plan(&s, 4, 2, None);
        assert_eq!((p.content_w, p.content_h), (4, 2));
        let t = to_tensor(&img, &s, &p);
        assert_eq!(t[0], 1.0);
        assert_eq!(t[15], 0.0); // grey pad 127.5 -> 0
        s.range = ColorRange::Unit;
        s.mean = Some([0.5; 3]);
        s.std = Some([0.25; 3]);
        let t = to_tensor(&img, &s, &p);
        assert!((t[0] - 2.0).abs() < 1e-6);
    }

    #[test]
    fn unit_chw_normalisation_matches_the_byte_tensor() {
        let mut s = spec(SizePolicy::Fixed { width: 2, height: 1 }, Fit::Stretch, ColorRange::Symmetric);
        s.mean = Some([0.1, 0.2, 0.3]);
        s.std = Some([0.5, 0.25, 2.0]);
        let img = RgbImage::from_raw(2, 1, vec![0, 51, 102, 153, 204, 255]).expect("img");
        let t = to_tensor(&img, &s, &plan(&s, 2, 1, None));
        // The same pixels as CHW [0,1] planes.
        let chw: Vec<f32> = [0usize, 1, 2]
            .iter()
            .flat_map(|&c| (0..2).map(move |x| [0.0, 51.0, 102.0, 153.0, 204.0, 255.0][x * 3 + c] / 255.0))
            .collect();
        let n = normalize_unit_chw(&chw, &s);
        assert_eq!(n.len(), t.len());
        for (a, b) in n.iter().zip(&t) {
            assert!((a - b).abs() < 1e-5, "{n:?} vs {t:?}");
        }
    }

    #[test]
    fn resample_identity_and_crop() {
        let src: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resample(&src, 4, 3, 4.0, 3.0, 4, 3), src);
        // Left half of each row, at the same resolution.
        let half = resample(&src, 4, 3, 2.0, 3.0, 2, 3);
        assert_eq!(half, vec![0.0, 1.0, 4.0, 5.0, 8.0, 9.0]);
    }
}
