//! `freespace eval`: compares predicted masks with ground truth folder-to-folder, writes a
//! per-image CSV, a summary and an HTML report with overlays of the worst and best images.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use freespace_core::image::{Mask, RgbImage};
use freespace_core::metrics::{confusion, summarize, Confusion, Summary};
use serde::Serialize;
use thiserror::Error;

/// Evaluation errors: every one names the file and what to do.
#[derive(Debug, Error)]
pub enum EvalError {
    /// A folder could not be read.
    #[error("cannot read folder {path}: {source}")]
    Dir {
        /// The folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A stem list file could not be read.
    #[error("cannot read the stem list {path}: {source}")]
    List {
        /// The list file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A mask or image could not be decoded.
    #[error("cannot read {path}: {detail}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
    /// A prediction without ground truth, or the reverse.
    #[error("{count} file(s) have no counterpart: {examples} (predictions and ground truth must share file stems)")]
    Missing {
        /// How many.
        count: usize,
        /// A few of them.
        examples: String,
    },
    /// Sizes differ.
    #[error("{stem}: prediction is {pw}x{ph} but ground truth is {gw}x{gh}; predict at the image resolution")]
    Size {
        /// File stem.
        stem: String,
        /// Prediction width.
        pw: usize,
        /// Prediction height.
        ph: usize,
        /// Ground-truth width.
        gw: usize,
        /// Ground-truth height.
        gh: usize,
    },
    /// Nothing to evaluate.
    #[error("no PNG masks found in {0}")]
    Empty(PathBuf),
    /// Writing an output failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// One image's result.
#[derive(Debug, Clone, Serialize)]
pub struct ImageResult {
    /// File stem.
    pub stem: String,
    /// Confusion counts.
    pub confusion: Confusion,
    /// IoU of the free-space class.
    pub iou: f64,
    /// Precision.
    pub precision: f64,
    /// Recall.
    pub recall: f64,
}

/// The whole evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    /// Per image, sorted by stem.
    pub images: Vec<ImageResult>,
    /// Mean and pooled figures.
    pub summary: Summary,
}

/// PNG stems in a folder (sorted).
pub fn png_stems(dir: &Path) -> Result<Vec<String>, EvalError> {
    let rd = std::fs::read_dir(dir).map_err(|e| EvalError::Dir { path: dir.to_path_buf(), source: e })?;
    let mut v: Vec<String> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
        .filter_map(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    v.sort();
    Ok(v)
}

/// The stems a list file names, one per line (a split's `train.txt`/`val.txt`; blank lines and
/// surrounding spaces ignored): the `--list` of `eval`, `train` and `models quantize`.
pub fn read_stem_list(path: &Path) -> Result<Vec<String>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::List { path: path.to_path_buf(), source: e })?;
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty()).map(str::to_string).collect())
}

/// Reads a mask PNG: 0 = not free, anything else = free.
pub fn read_mask(path: &Path) -> Result<Mask, EvalError> {
    let img = image::open(path).map_err(|e| EvalError::Decode { path: path.to_path_buf(), detail: e.to_string() })?;
    let g = img.to_luma8();
    Mask::from_u8(g.width() as usize, g.height() as usize, g.as_raw())
        .map_err(|e| EvalError::Decode { path: path.to_path_buf(), detail: e.to_string() })
}

/// Evaluates every prediction in `pred` against `gt` (same stems, `.png`); `ignore` masks
/// (non-zero = excluded) are optional per image.
pub fn evaluate(pred: &Path, gt: &Path, ignore: Option<&Path>) -> Result<Evaluation, EvalError> {
    evaluate_only(pred, gt, ignore, None)
}

/// Like [`evaluate`], restricted to the stems in `only` (e.g. a split's `val.txt`); extra
/// files in either folder are then ignored, missing listed ones are errors.
pub fn evaluate_only(pred: &Path, gt: &Path, ignore: Option<&Path>, only: Option<&[String]>) -> Result<Evaluation, EvalError> {
    let mut ps = png_stems(pred)?;
    let mut gs = png_stems(gt)?;
    if let Some(list) = only {
        let missing: Vec<String> = list
            .iter()
            .filter(|s| !ps.contains(s) || !gs.contains(s))
            .map(|s| format!("{s} (listed; prediction or ground truth missing)"))
            .collect();
        if !missing.is_empty() {
            return Err(EvalError::Missing { count: missing.len(), examples: missing.iter().take(5).cloned().collect::<Vec<_>>().join(", ") });
        }
        ps = list.to_vec();
        ps.sort();
        gs = ps.clone();
    }
    if ps.is_empty() {
        return Err(EvalError::Empty(pred.to_path_buf()));
    }
    let missing: Vec<String> = ps
        .iter()
        .filter(|s| !gs.contains(s))
        .map(|s| format!("{s} (no ground truth)"))
        .chain(gs.iter().filter(|s| !ps.contains(s)).map(|s| format!("{s} (no prediction)")))
        .collect();
    if !missing.is_empty() {
        return Err(EvalError::Missing { count: missing.len(), examples: missing.iter().take(5).cloned().collect::<Vec<_>>().join(", ") });
    }
    let mut images = Vec::new();
    for stem in &ps {
        let p = read_mask(&pred.join(format!("{stem}.png")))?;
        let g = read_mask(&gt.join(format!("{stem}.png")))?;
        if (p.width(), p.height()) != (g.width(), g.height()) {
            return Err(EvalError::Size { stem: stem.clone(), pw: p.width(), ph: p.height(), gw: g.width(), gh: g.height() });
        }
        let ig = match ignore {
            Some(d) if d.join(format!("{stem}.png")).exists() => Some(read_mask(&d.join(format!("{stem}.png")))?),
            _ => None,
        };
        let c = confusion(&p, &g, ig.as_ref()).map_err(|e| EvalError::Decode { path: gt.join(format!("{stem}.png")), detail: e.to_string() })?;
        images.push(ImageResult { stem: stem.clone(), iou: c.iou(), precision: c.precision(), recall: c.recall(), confusion: c });
    }
    let summary = summarize(&images.iter().map(|r| r.confusion).collect::<Vec<_>>());
    Ok(Evaluation { images, summary })
}

impl Evaluation {
    /// Per-image CSV with a header.
    pub fn csv(&self) -> String {
        let mut s = String::from("image,iou,precision,recall,tp,fp,fn,tn\n");
        for r in &self.images {
            let c = r.confusion;
            let _ = writeln!(s, "{},{:.4},{:.4},{:.4},{},{},{},{}", r.stem, r.iou, r.precision, r.recall, c.tp, c.fp, c.fn_, c.tn);
        }
        s
    }

    /// A one-paragraph summary.
    pub fn summary_text(&self) -> String {
        let m = &self.summary;
        format!(
            "{} images: mean IoU {:.3}, pooled IoU {:.3}, mean precision {:.3}, mean recall {:.3}",
            m.n, m.mean_iou, m.pooled_iou, m.mean_precision, m.mean_recall
        )
    }

    /// An HTML report: the summary, the per-image table, and overlays (image + prediction in
    /// green + misses in red) of the `n` worst and best images when `images` holds the photos.
    pub fn html(&self, pred: &Path, gt: &Path, images: Option<&Path>, n: usize) -> String {
        let mut sorted: Vec<&ImageResult> = self.images.iter().collect();
        sorted.sort_by(|a, b| a.iou.total_cmp(&b.iou));
        let mut h = String::new();
        let _ = write!(
            h,
            "<!doctype html><meta charset=utf-8><title>freespace eval</title><style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}\
             td,th{{padding:2px 8px;text-align:right}} figure{{display:inline-block;margin:6px;width:340px}} img{{width:100%}}</style>\
             <h1>freespace evaluation</h1><p>{}</p><p>Overlay: green = predicted free and correct, yellow = predicted free but not free, red = free space missed.</p>",
            html_escape(&self.summary_text())
        );
        if let Some(dir) = images {
            for (title, list) in [("Worst", sorted.iter().take(n).collect::<Vec<_>>()), ("Best", sorted.iter().rev().take(n).collect())] {
                let _ = write!(h, "<h2>{title} {}</h2>", list.len());
                for r in list {
                    if let Some(uri) = overlay_data_uri(dir, pred, gt, &r.stem) {
                        let _ = write!(h, "<figure><img src=\"{uri}\"><figcaption>{} IoU {:.3}</figcaption></figure>", html_escape(&r.stem), r.iou);
                    }
                }
            }
        }
        h.push_str("<h2>All images</h2><table><tr><th>image<th>IoU<th>precision<th>recall</tr>");
        for r in &sorted {
            let _ = write!(h, "<tr><td>{}<td>{:.3}<td>{:.3}<td>{:.3}</tr>", html_escape(&r.stem), r.iou, r.precision, r.recall);
        }
        h.push_str("</table>");
        h
    }
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Reads an RGB photo, turned as its EXIF orientation says (as `POST /segment` does, so both
/// front ends label the same pixels).
pub fn read_rgb(path: &Path) -> Result<RgbImage, EvalError> {
    use image::ImageDecoder as _;
    let err = |e: image::ImageError| EvalError::Decode { path: path.to_path_buf(), detail: e.to_string() };
    let mut decoder = image::ImageReader::open(path)
        .map_err(|e| err(e.into()))?
        .with_guessed_format()
        .map_err(|e| err(e.into()))?
        .into_decoder()
        .map_err(err)?;
    let orientation = decoder.orientation().ok();
    let mut img = image::DynamicImage::from_decoder(decoder).map_err(err)?;
    if let Some(o) = orientation {
        img.apply_orientation(o);
    }
    let img = img.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    RgbImage::from_raw(w, h, img.into_raw()).map_err(|e| EvalError::Decode { path: path.to_path_buf(), detail: e.to_string() })
}

/// Blends a mask over a photo: green where predicted and true, yellow where predicted only,
/// red where missed (`gt` optional).
pub fn overlay(rgb: &RgbImage, pred: &Mask, gt: Option<&Mask>) -> RgbImage {
    let mut out = rgb.clone();
    for y in 0..rgb.height() {
        for x in 0..rgb.width() {
            let p = pred.get(x, y);
            let g = gt.map_or(p, |g| g.get(x, y));
            let tint = match (p, g) {
                (true, true) => Some([0u8, 220, 0]),
                (true, false) => Some([255, 210, 0]),
                (false, true) => Some([230, 0, 0]),
                (false, false) => None,
            };
            if let Some(t) = tint {
                let c = rgb.get(x, y);
                out.put(x, y, [((c[0] as u16 + t[0] as u16) / 2) as u8, ((c[1] as u16 + t[1] as u16) / 2) as u8, ((c[2] as u16 + t[2] as u16) / 2) as u8]);
            }
        }
    }
    out
}

/// Encodes an RGB image as PNG bytes.
pub fn png_bytes(rgb: &RgbImage) -> Option<Vec<u8>> {
    let buf = image::RgbImage::from_raw(rgb.width() as u32, rgb.height() as u32, rgb.as_raw().to_vec())?;
    let mut out = std::io::Cursor::new(Vec::new());
    buf.write_to(&mut out, image::ImageFormat::Png).ok()?;
    Some(out.into_inner())
}

fn overlay_data_uri(images: &Path, pred: &Path, gt: &Path, stem: &str) -> Option<String> {
    let photo = ["png", "jpg", "jpeg"].iter().map(|e| images.join(format!("{stem}.{e}"))).find(|p| p.exists())?;
    let rgb = read_rgb(&photo).ok()?;
    let p = read_mask(&pred.join(format!("{stem}.png"))).ok()?;
    let g = read_mask(&gt.join(format!("{stem}.png"))).ok()?;
    if (p.width(), p.height()) != (rgb.width(), rgb.height()) {
        return None;
    }
    // Report thumbnails: at most 480 px wide.
    let ov = overlay(&rgb, &p, Some(&g));
    let s = (480.0 / ov.width() as f32).min(1.0);
    let small = crate::models::preprocess::resize_rgb(&ov, ((ov.width() as f32 * s) as usize).max(1), ((ov.height() as f32 * s) as usize).max(1));
    let bytes = png_bytes(&small)?;
    Some(format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(&bytes)))
}

/// Writes a file, mapping the error to [`EvalError::Write`].
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    std::fs::write(path, bytes).map_err(|e| EvalError::Write { path: path.to_path_buf(), source: e })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn save(dir: &Path, stem: &str, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
        let img = image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x, y)]));
        img.save(dir.join(format!("{stem}.png"))).unwrap();
    }

    #[test]
    fn evaluates_and_reports() {
        let (p, g) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        save(p.path(), "a", 10, 10, |_, y| if y >= 5 { 255 } else { 0 });
        save(g.path(), "a", 10, 10, |_, y| if y >= 5 { 255 } else { 0 });
        save(p.path(), "b", 10, 10, |_, y| if y >= 5 { 255 } else { 0 });
        save(g.path(), "b", 10, 10, |_, y| if y >= 8 { 1 } else { 0 });
        let e = evaluate(p.path(), g.path(), None).unwrap();
        assert_eq!(e.images.len(), 2);
        assert_eq!(e.images[0].iou, 1.0);
        assert!((e.images[1].iou - 0.4).abs() < 1e-9);
        assert!((e.summary.mean_iou - 0.7).abs() < 1e-9);
        assert!(e.csv().lines().count() == 3);
        assert!(e.html(p.path(), g.path(), None, 3).contains("mean IoU 0.700"));
    }

    #[test]
    fn mismatches_are_clear_errors() {
        let (p, g) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        assert!(matches!(evaluate(p.path(), g.path(), None), Err(EvalError::Empty(_))));
        save(p.path(), "a", 10, 10, |_, _| 0);
        assert!(matches!(evaluate(p.path(), g.path(), None), Err(EvalError::Missing { .. })));
        save(g.path(), "a", 12, 10, |_, _| 0);
        assert!(matches!(evaluate(p.path(), g.path(), None), Err(EvalError::Size { .. })));
        std::fs::write(g.path().join("a.png"), b"not a png").unwrap();
        assert!(matches!(evaluate(p.path(), g.path(), None), Err(EvalError::Decode { .. })));
    }
}
