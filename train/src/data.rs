//! Training pairs: `<stem>.{png,jpg,jpeg}` photos and `<stem>.png` targets, checked before any
//! work starts, and the training views: stretched or letterboxed to a square, with
//! augmentation (horizontal flip, scale-crop, colour jitter).
//!
//! Two kinds of target ([`TargetKind`]):
//! - **masks**: a single-channel (or grey RGB) PNG of the photo's size holding at most two
//!   values, one of them 0: **0 = not free, the non-zero value (255 from `freespace label`, or
//!   1) = free**. A mask with more than two distinct values, or two non-zero values, is
//!   rejected (it is a label map, an anti-aliased resize or a JPEG-damaged mask).
//! - **probabilities** (soft targets, `freespace label --probabilities`): a 16-bit greyscale
//!   PNG of the photo's size, value `v` = free-space probability `v / 65535`. Anything else
//!   (8-bit, colour, another size) is rejected.
//!
//! In memory a target pixel is a byte ([`FREE`] · p rounded, so 0 = surely not free and 254 =
//! surely free) or [`IGNORE`] (letterbox padding: no loss, not scored).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::rng::Rng;
use crate::TrainError;

/// Target byte of a surely free pixel; `v / FREE` is the free-space probability.
pub const FREE: u8 = 254;
/// Target byte of a pixel without a target (letterbox padding).
pub const IGNORE: u8 = 255;

/// The free-space probability of a target byte (`None` for [`IGNORE`]).
pub fn target_prob(v: u8) -> Option<f32> {
    (v != IGNORE).then(|| v as f32 / FREE as f32)
}

/// The loss weight of a target byte: its certainty `|2p − 1|` (1 for a hard mask pixel, 0 for
/// p = 0.5), or 0 when the certainty is below `min_certainty` or the pixel is [`IGNORE`]d.
/// Pixels the teacher was unsure about count less; `min_certainty` drops them altogether.
pub fn target_weight(v: u8, min_certainty: f32) -> f32 {
    match target_prob(v) {
        Some(p) => {
            let c = (2.0 * p - 1.0).abs();
            if c < min_certainty {
                0.0
            } else {
                c
            }
        }
        None => 0.0,
    }
}

/// Whether a target byte counts as free for IoU (p > 0.5).
pub fn target_is_free(v: u8) -> bool {
    v != IGNORE && v > FREE / 2
}

/// What the target PNGs hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TargetKind {
    /// Binary masks (0 = not free, one non-zero value = free).
    #[default]
    Masks,
    /// 16-bit probability PNGs (`v / 65535`).
    Probabilities,
}

/// How a photo is mapped onto the square training input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Fit {
    /// Resize to the square (the aspect ratio changes).
    Stretch,
    /// Keep the aspect ratio: the longer side fills the square, the rest (bottom or right) is
    /// mid-grey padding with [`IGNORE`] targets, as the model layer's `fit = "letterbox"` feeds
    /// the exported model.
    #[default]
    Letterbox,
}

/// One photo with its target.
#[derive(Debug, Clone)]
pub struct Sample {
    /// File stem shared by photo and target.
    pub stem: String,
    /// RGB bytes, row-major.
    pub rgb: Vec<u8>,
    /// Target bytes (module docs): 0 … [`FREE`] = free-space probability · 254.
    pub target: Vec<u8>,
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
}

impl Sample {
    /// A sample from an in-memory frame and a teacher's decision: `rgb` row-major RGB bytes,
    /// `free` one flag per pixel, and optionally the teacher's per-pixel `confidence` in
    /// `[0, 1]` (0 = a guess, 1 = sure). A pixel's target probability is `0.5 ± confidence / 2`
    /// on the teacher's side, so its loss weight, the certainty `|2p − 1|`, is that confidence;
    /// without one every pixel is a hard target. Sizes that do not match are an error.
    pub fn from_teacher(
        stem: &str,
        rgb: Vec<u8>,
        width: usize,
        height: usize,
        free: &[bool],
        confidence: Option<&[f32]>,
    ) -> Result<Sample, TrainError> {
        let n = width * height;
        if n == 0 || rgb.len() != 3 * n || free.len() != n || confidence.is_some_and(|c| c.len() != n) {
            return Err(TrainError::Data(format!(
                "{stem}: a {width}×{height} frame needs {} RGB bytes and {n} mask (and confidence) values; got {}, {} and {}",
                3 * n,
                rgb.len(),
                free.len(),
                confidence.map_or(n, <[f32]>::len)
            )));
        }
        let target = free
            .iter()
            .enumerate()
            .map(|(i, &f)| {
                let c = confidence.map_or(1.0, |c| {
                    let v = c[i];
                    if v.is_finite() {
                        v.clamp(0.0, 1.0)
                    } else {
                        0.0
                    }
                });
                let p = if f { 0.5 + c / 2.0 } else { 0.5 - c / 2.0 };
                (p * FREE as f32).round() as u8
            })
            .collect();
        Ok(Sample {
            stem: stem.to_string(),
            rgb,
            target,
            width,
            height,
        })
    }
}

fn is_photo(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

fn list(
    dir: &Path,
    pred: &dyn Fn(&Path) -> bool,
    what: &str,
) -> Result<BTreeMap<String, PathBuf>, TrainError> {
    let rd = std::fs::read_dir(dir).map_err(|e| TrainError::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let mut out = BTreeMap::new();
    for e in rd {
        let p = e
            .map_err(|e| TrainError::Io {
                path: dir.to_path_buf(),
                source: e,
            })?
            .path();
        if !p.is_file() || !pred(&p) {
            continue;
        }
        let Some(stem) = p.file_stem().and_then(|s| s.to_str()).map(str::to_string) else {
            continue;
        };
        if let Some(prev) = out.insert(stem.clone(), p.clone()) {
            return Err(TrainError::Data(format!(
                "{what} folder {}: two files for stem {stem:?}: {} and {}",
                dir.display(),
                prev.display(),
                p.display()
            )));
        }
    }
    if out.is_empty() {
        return Err(TrainError::Data(format!(
            "{what} folder {} holds no {}",
            dir.display(),
            if what == "mask" {
                "PNG masks"
            } else {
                "PNG or JPEG photos"
            }
        )));
    }
    Ok(out)
}

/// Pairs photos with masks by stem, optionally restricted to `only` stems. Errors (before any
/// decoding) on an empty folder, a photo without a mask or a mask without a photo.
pub fn pair(
    images: &Path,
    masks: &Path,
    only: Option<&[String]>,
) -> Result<Vec<(String, PathBuf, PathBuf)>, TrainError> {
    let mut imgs = list(images, &is_photo, "image")?;
    let mut msks = list(
        masks,
        &|p: &Path| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| e.eq_ignore_ascii_case("png"))
        },
        "mask",
    )?;
    if let Some(only) = only {
        let keep: std::collections::BTreeSet<&str> = only.iter().map(String::as_str).collect();
        for s in &keep {
            if !imgs.contains_key(*s) {
                return Err(TrainError::Data(format!(
                    "listed stem {s:?} has no photo in {}",
                    images.display()
                )));
            }
        }
        imgs.retain(|k, _| keep.contains(k.as_str()));
        msks.retain(|k, _| keep.contains(k.as_str()));
    }
    let no_mask: Vec<&String> = imgs.keys().filter(|k| !msks.contains_key(*k)).collect();
    if !no_mask.is_empty() {
        return Err(TrainError::Data(format!(
            "{} photo(s) in {} have no mask <stem>.png in {}: {}",
            no_mask.len(),
            images.display(),
            masks.display(),
            preview(&no_mask)
        )));
    }
    let no_img: Vec<&String> = msks.keys().filter(|k| !imgs.contains_key(*k)).collect();
    if !no_img.is_empty() {
        return Err(TrainError::Data(format!(
            "{} mask(s) in {} have no photo in {}: {}",
            no_img.len(),
            masks.display(),
            images.display(),
            preview(&no_img)
        )));
    }
    Ok(imgs
        .into_iter()
        .filter_map(|(k, i)| msks.remove(&k).map(|m| (k, i, m)))
        .collect())
}

fn preview(v: &[&String]) -> String {
    let mut s: Vec<String> = v.iter().take(5).map(|s| s.to_string()).collect();
    if v.len() > 5 {
        s.push(format!("… ({} more)", v.len() - 5));
    }
    s.join(", ")
}

/// Decodes and validates every pair (size match, the target rule of `kind`).
pub fn load(
    pairs: &[(String, PathBuf, PathBuf)],
    kind: TargetKind,
) -> Result<Vec<Sample>, TrainError> {
    pairs
        .iter()
        .map(|(stem, ip, mp)| match kind {
            TargetKind::Masks => load_one(stem, ip, mp),
            TargetKind::Probabilities => load_soft(stem, ip, mp),
        })
        .collect()
}

/// Decodes a photo (as RGB) and its target PNG.
fn open_pair(ip: &Path, mp: &Path) -> Result<(image::RgbImage, image::DynamicImage), TrainError> {
    let open = |p: &Path| image::open(p).map_err(|e| TrainError::Image { path: p.to_path_buf(), message: e.to_string() });
    Ok((open(ip)?.to_rgb8(), open(mp)?))
}

fn load_soft(stem: &str, ip: &Path, mp: &Path) -> Result<Sample, TrainError> {
    let (img, m) = open_pair(ip, mp)?;
    let image::DynamicImage::ImageLuma16(m) = m else {
        return Err(TrainError::Data(format!(
            "{} is {:?}, not a 16-bit greyscale probability PNG (value / 65535); write them with `freespace label --probabilities DIR`, or train on 0/255 masks with --masks",
            mp.display(),
            m.color()
        )));
    };
    if (m.width(), m.height()) != (img.width(), img.height()) {
        return Err(TrainError::Data(format!(
            "probability PNG {} is {}x{} but its photo {} is {}x{}; write it from the same photo with `freespace label --probabilities`",
            mp.display(),
            m.width(),
            m.height(),
            ip.display(),
            img.width(),
            img.height()
        )));
    }
    let target = m
        .pixels()
        .map(|p| ((p[0] as f32 / 65535.0) * FREE as f32).round() as u8)
        .collect();
    Ok(Sample {
        stem: stem.to_string(),
        rgb: img.into_raw(),
        target,
        width: m.width() as usize,
        height: m.height() as usize,
    })
}

fn load_one(stem: &str, ip: &Path, mp: &Path) -> Result<Sample, TrainError> {
    let (img, m) = open_pair(ip, mp)?;
    if (m.width(), m.height()) != (img.width(), img.height()) {
        return Err(TrainError::Data(format!(
            "mask {} is {}x{} but its photo {} is {}x{}",
            mp.display(),
            m.width(),
            m.height(),
            ip.display(),
            img.width(),
            img.height()
        )));
    }
    let rgb = m.to_rgb8();
    if rgb.pixels().any(|p| p[0] != p[1] || p[1] != p[2]) {
        return Err(TrainError::Data(format!("mask {} is a colour image; expected a grey 0 / non-zero mask (0 = not free, non-zero = free)", mp.display())));
    }
    let raw: Vec<u8> = rgb.pixels().map(|p| p[0]).collect();
    let mut seen = [false; 256];
    for &v in &raw {
        seen[v as usize] = true;
    }
    let values: Vec<usize> = (0..256).filter(|&v| seen[v]).collect();
    let nonzero: Vec<usize> = values.iter().copied().filter(|&v| v != 0).collect();
    if nonzero.len() > 1 {
        return Err(TrainError::Data(format!(
            "mask {} is not binary: {} distinct values ({}); expected 0 = not free and one non-zero value (e.g. 255) = free",
            mp.display(),
            values.len(),
            values.iter().take(6).map(|v| v.to_string()).collect::<Vec<_>>().join(", ")
        )));
    }
    Ok(Sample {
        stem: stem.to_string(),
        rgb: img.into_raw(),
        target: raw.iter().map(|&v| if v != 0 { FREE } else { 0 }).collect(),
        width: m.width() as usize,
        height: m.height() as usize,
    })
}

/// Augmentation settings.
#[derive(Debug, Clone, Copy)]
pub struct Augment {
    /// Horizontal flip with probability 0.5.
    pub flip: bool,
    /// Crop a random window covering this fraction range of each side, then resize.
    pub scale: (f32, f32),
    /// Brightness/contrast/saturation jitter amplitude (0 = off).
    pub jitter: f32,
}

impl Augment {
    /// No augmentation (validation).
    pub const NONE: Augment = Augment {
        flip: false,
        scale: (1.0, 1.0),
        jitter: 0.0,
    };
    /// The training default.
    pub const TRAIN: Augment = Augment {
        flip: true,
        scale: (0.6, 1.0),
        jitter: 0.2,
    };
}

/// A `size`×`size` training view of a sample: RGB in [0,1] as CHW f32 and the target bytes,
/// resized bilinearly (photo) and by nearest neighbour (target). With [`Fit::Letterbox`] the
/// (augmented) crop keeps its aspect ratio at the top left and the rest is grey 0.5 with
/// [`IGNORE`] targets.
pub fn view(s: &Sample, size: usize, aug: Augment, fit: Fit, rng: &mut Rng) -> (Vec<f32>, Vec<u8>) {
    render(s, size, aug, fit, rng, None)
}

/// The unaugmented view, mirrored left to right.
pub fn view_flipped(s: &Sample, size: usize, fit: Fit) -> (Vec<f32>, Vec<u8>) {
    render(s, size, Augment::NONE, fit, &mut Rng::new(0), Some(true))
}

/// The `views` cached training views of a sample (at least one), in the order every cached
/// arch uses: view 0 plain, view 1 mirrored, the rest scale-crop + colour jitter + random flip
/// (drawn from `rng`).
pub fn training_views(
    s: &Sample,
    size: usize,
    views: usize,
    fit: Fit,
    rng: &mut Rng,
) -> Vec<(Vec<f32>, Vec<u8>)> {
    (0..views.max(1))
        .map(|v| match v {
            0 => view(s, size, Augment::NONE, fit, rng),
            1 => view_flipped(s, size, fit),
            _ => view(s, size, Augment::TRAIN, fit, rng),
        })
        .collect()
}

fn render(
    s: &Sample,
    size: usize,
    aug: Augment,
    fit: Fit,
    rng: &mut Rng,
    force_flip: Option<bool>,
) -> (Vec<f32>, Vec<u8>) {
    let f = if aug.scale.0 < aug.scale.1 {
        rng.range(aug.scale.0, aug.scale.1)
    } else {
        aug.scale.1
    };
    let cw = (s.width as f32 * f).max(1.0);
    let ch = (s.height as f32 * f).max(1.0);
    let x0 = rng.uniform() * (s.width as f32 - cw);
    let y0 = rng.uniform() * (s.height as f32 - ch);
    let flip = aug.flip && rng.uniform() < 0.5;
    let flip = force_flip.unwrap_or(flip);
    let (b, c, sat) = if aug.jitter > 0.0 {
        (
            rng.range(1.0 - aug.jitter, 1.0 + aug.jitter),
            rng.range(1.0 - aug.jitter, 1.0 + aug.jitter),
            rng.range(1.0 - aug.jitter, 1.0 + aug.jitter),
        )
    } else {
        (1.0, 1.0, 1.0)
    };
    // The content area: the whole square, or the crop scaled so its longer side fills it.
    let (out_w, out_h) = match fit {
        Fit::Stretch => (size, size),
        Fit::Letterbox => {
            let k = size as f32 / cw.max(ch);
            (
                ((cw * k).round() as usize).clamp(1, size),
                ((ch * k).round() as usize).clamp(1, size),
            )
        }
    };
    let n = size * size;
    let mut img = vec![0.5f32; 3 * n];
    let mut target = vec![IGNORE; n];
    let px = |x: usize, y: usize, k: usize| s.rgb[(y * s.width + x) * 3 + k] as f32 / 255.0;
    for oy in 0..out_h {
        for ox in 0..out_w {
            // Flip mirrors the content, which stays at the top left.
            let oxx = if flip { out_w - 1 - ox } else { ox };
            let sx = (x0 + (oxx as f32 + 0.5) * cw / out_w as f32 - 0.5)
                .clamp(0.0, (s.width - 1) as f32);
            let sy = (y0 + (oy as f32 + 0.5) * ch / out_h as f32 - 0.5)
                .clamp(0.0, (s.height - 1) as f32);
            let (ix, iy) = (sx.floor() as usize, sy.floor() as usize);
            let (jx, jy) = ((ix + 1).min(s.width - 1), (iy + 1).min(s.height - 1));
            let (fx, fy) = (sx - ix as f32, sy - iy as f32);
            let mut v = [0f32; 3];
            for (k, vk) in v.iter_mut().enumerate() {
                let top = px(ix, iy, k) * (1.0 - fx) + px(jx, iy, k) * fx;
                let bot = px(ix, jy, k) * (1.0 - fx) + px(jx, jy, k) * fx;
                *vk = top * (1.0 - fy) + bot * fy;
            }
            if aug.jitter > 0.0 {
                let grey = 0.299 * v[0] + 0.587 * v[1] + 0.114 * v[2];
                for vk in v.iter_mut() {
                    *vk = ((grey + (*vk - grey) * sat) * b - 0.5) * c + 0.5;
                    *vk = vk.clamp(0.0, 1.0);
                }
            }
            for k in 0..3 {
                img[k * n + oy * size + ox] = v[k];
            }
            let (nx, ny) = (
                (sx.round() as usize).min(s.width - 1),
                (sy.round() as usize).min(s.height - 1),
            );
            target[oy * size + ox] = s.target[ny * s.width + nx];
        }
    }
    (img, target)
}

/// Free-space IoU of a 0/1 prediction against target bytes ([`target_is_free`]), over the
/// pixels that are not [`IGNORE`]d; 1 when both are empty.
pub fn iou(pred: &[u8], gt: &[u8]) -> f64 {
    let (mut i, mut u) = (0usize, 0usize);
    for (&p, &g) in pred.iter().zip(gt) {
        if g == IGNORE {
            continue;
        }
        let (p, g) = (p != 0, target_is_free(g));
        i += usize::from(p && g);
        u += usize::from(p || g);
    }
    if u == 0 {
        1.0
    } else {
        i as f64 / u as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(p: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x, y)]))
            .save(p)
            .unwrap();
    }

    #[test]
    fn pairing_and_validation_errors() {
        let d = tempfile::tempdir().unwrap();
        let (i, m) = (d.path().join("i"), d.path().join("m"));
        std::fs::create_dir_all(&i).unwrap();
        std::fs::create_dir_all(&m).unwrap();
        let e = pair(&i, &m, None).unwrap_err().to_string();
        assert!(e.contains("holds no"), "{e}");
        image::RgbImage::new(8, 6).save(i.join("a.png")).unwrap();
        image::RgbImage::new(8, 6).save(i.join("b.jpg")).unwrap();
        write_png(&m.join("a.png"), 8, 6, |x, _| if x < 4 { 0 } else { 255 });
        let e = pair(&i, &m, None).unwrap_err().to_string();
        assert!(e.contains("have no mask") && e.contains('b'), "{e}");
        write_png(&m.join("b.png"), 8, 5, |_, _| 0);
        write_png(&m.join("c.png"), 8, 6, |_, _| 0);
        let e = pair(&i, &m, None).unwrap_err().to_string();
        assert!(e.contains("have no photo") && e.contains('c'), "{e}");
        std::fs::remove_file(m.join("c.png")).unwrap();
        let pairs = pair(&i, &m, None).unwrap();
        let e = load(&pairs, TargetKind::Masks).unwrap_err().to_string();
        assert!(e.contains("is 8x5 but its photo"), "{e}");
        write_png(&m.join("b.png"), 8, 6, |x, _| (x * 30) as u8);
        let e = load(&pairs, TargetKind::Masks).unwrap_err().to_string();
        assert!(e.contains("not binary"), "{e}");
        write_png(&m.join("b.png"), 8, 6, |x, _| u8::from(x > 2));
        let s = load(&pairs, TargetKind::Masks).unwrap();
        assert_eq!(s[0].target.iter().filter(|&&v| v == FREE).count(), 24);
        assert_eq!(s[1].target.iter().filter(|&&v| v == FREE).count(), 30);
        // Probability targets must be the documented 16-bit PNGs of the photo's size.
        let e = load(&pairs, TargetKind::Probabilities)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("not a 16-bit greyscale probability PNG") && e.contains("--probabilities"),
            "{e}"
        );
        let p16 = |p: &Path, w: u32, h: u32| {
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w, h, |x, _| {
                image::Luma([(x * 65535 / 7) as u16])
            })
            .save(p)
            .unwrap()
        };
        p16(&m.join("a.png"), 8, 6);
        p16(&m.join("b.png"), 8, 5);
        let e = load(&pairs, TargetKind::Probabilities)
            .unwrap_err()
            .to_string();
        assert!(e.contains("is 8x5 but its photo"), "{e}");
        p16(&m.join("b.png"), 8, 6);
        let s = load(&pairs, TargetKind::Probabilities).unwrap();
        let row: Vec<u8> = s[0].target[..8].to_vec();
        assert_eq!(row, [0, 36, 73, 109, 145, 181, 218, 254]);
    }

    #[test]
    fn view_is_deterministic_and_keeps_mask_aligned() {
        let s = Sample {
            stem: "x".into(),
            rgb: (0..40 * 30)
                .flat_map(|i| {
                    let v = if i % 40 < 20 { 0 } else { 255 };
                    [v, v, v]
                })
                .collect(),
            target: (0..40 * 30)
                .map(|i| if i % 40 >= 20 { FREE } else { 0 })
                .collect(),
            width: 40,
            height: 30,
        };
        let (a, am) = view(&s, 16, Augment::TRAIN, Fit::Stretch, &mut Rng::new(4));
        let (b, bm) = view(&s, 16, Augment::TRAIN, Fit::Stretch, &mut Rng::new(4));
        assert_eq!(a, b);
        assert_eq!(am, bm);
        // Bright pixels are the free ones whatever the flip/crop (no jitter here).
        let aug = Augment {
            jitter: 0.0,
            ..Augment::TRAIN
        };
        for fit in [Fit::Stretch, Fit::Letterbox] {
            for seed in 0..6 {
                let (img, m) = view(&s, 16, aug, fit, &mut Rng::new(seed));
                for (k, &mv) in m.iter().enumerate() {
                    if img[k] > 0.9 {
                        assert_eq!(mv, FREE)
                    }
                    if img[k] < 0.1 {
                        assert_eq!(mv, 0)
                    }
                }
            }
        }
        // Letterbox: a 40×30 photo fills 16×12 at the top; the bottom 4 rows are padding.
        let (img, m) = view(&s, 16, Augment::NONE, Fit::Letterbox, &mut Rng::new(0));
        assert!(m[..16 * 12].iter().all(|&v| v != IGNORE));
        assert!(m[16 * 12..].iter().all(|&v| v == IGNORE));
        assert!(img[16 * 12..16 * 16].iter().all(|&v| v == 0.5));
        let (fimg, fm) = view_flipped(&s, 16, Fit::Letterbox);
        for y in 0..12 {
            for x in 0..16 {
                assert_eq!(fm[y * 16 + x], m[y * 16 + 15 - x]);
                assert_eq!(fimg[y * 16 + x], img[y * 16 + 15 - x]);
            }
        }
        assert_eq!(iou(&[1, 1, 0], &[FREE, 0, 0]), 0.5);
        assert_eq!(iou(&[1, 1, 0], &[FREE, IGNORE, 0]), 1.0);
        assert_eq!(target_weight(FREE, 0.0), 1.0);
        assert_eq!(target_weight(127, 0.0), 0.0);
        assert_eq!(target_weight(IGNORE, 0.0), 0.0);
        assert!((target_weight(190, 0.0) - 0.496).abs() < 0.01);
        assert_eq!(target_weight(190, 0.6), 0.0);
    }
}
