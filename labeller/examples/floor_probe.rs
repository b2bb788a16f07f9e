//! Development probe for the floor-plane rules (issue 22): reads the model outputs that
//! `examples/probe.rs` caches (depth, semantic prior with its flip, EfficientNet features at the
//! 512 px working resolution), runs the pipeline with a parameters file and prints the mean IoU
//! on `train`, `val` and all photos (ground truth resized to the working size; an `ignore/`
//! folder, as NYU's, is left out of the scores), one run for the three splits.
//!
//! `cargo run --release -p freespace-labeller --example floor_probe -- DATA_DIR CACHE_DIR [params.json]`
//!
//! Env: `FP_NO_SEMANTIC=1` (no prior; EfficientNet features for the appearance model),
//! `FP_NO_FLIP=1` (the prior without its flip), `FP_CSV=FILE` (per-photo IoU),
//! `FP_DUMP=DIR` (per photo: photo, ground truth and mask overlay, ground likelihood, prior),
//! `FP_TIME=other.json` (times `pipeline::run` with both parameter sets, interleaved).
//! Fill the cache first with `PROBE_TTA=1 PROBE_FEATURES=1 cargo run --release -p
//! freespace-labeller --example probe -- DATA_DIR CACHE_DIR`.
use anyhow::{Context, Result};
use freespace_core::align::FeatureGrid;
use freespace_core::geometry::ground_cues;
use freespace_core::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use freespace_core::metrics::confusion;
use freespace_core::pipeline::{run, PipelineInput, PipelineParams};
use freespace_labeller::models::preprocess::resize_rgb;
use std::io::Read;
use std::path::{Path, PathBuf};

const LONG_SIDE: usize = 512;

fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let mut b = Vec::new();
    std::fs::File::open(path).with_context(|| format!("{}", path.display()))?.read_to_end(&mut b)?;
    let u = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
    let n = u(0);
    let dims: Vec<usize> = (0..n).map(|i| u(4 + 4 * i)).collect();
    let off = 4 + 4 * n;
    let v = b[off..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((dims, v))
}

fn load_mask(path: &Path, w: usize, h: usize) -> Result<Mask> {
    let img = image::open(path)?.to_luma8();
    let img = image::imageops::resize(&img, w as u32, h as u32, image::imageops::FilterType::Nearest);
    Ok(Mask::from_u8(w, h, img.as_raw())?)
}

fn list(data: &Path, name: &str) -> Vec<String> {
    std::fs::read_to_string(data.join(name))
        .map(|s| s.lines().map(|l| l.trim().to_string()).filter(|l| !l.is_empty()).collect())
        .unwrap_or_default()
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let data = PathBuf::from(args.get(1).context("DATA_DIR")?);
    let cache = PathBuf::from(args.get(2).context("CACHE_DIR")?);
    let params: PipelineParams = match args.get(3) {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
        None => PipelineParams::default(),
    };
    let semantic_on = std::env::var("FP_NO_SEMANTIC").is_err();
    let flip = std::env::var("FP_NO_FLIP").is_err();
    let dump = std::env::var("FP_DUMP").ok().map(PathBuf::from);
    if let Some(d) = &dump {
        std::fs::create_dir_all(d)?;
    }
    let mut stems: Vec<String> = std::fs::read_dir(data.join("images"))?
        .filter_map(|e| e.ok())
        .map(|e| e.path().file_stem().unwrap_or_default().to_string_lossy().into_owned())
        .collect();
    stems.sort();
    let (train, val) = (list(&data, "train.txt"), list(&data, "val.txt"));
    let mut rows: Vec<(String, f64)> = Vec::new();
    let time_against: Option<PipelineParams> = match std::env::var("FP_TIME") {
        Ok(f) => Some(serde_json::from_str(&std::fs::read_to_string(f)?)?),
        Err(_) => None,
    };
    let mut times: (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    for stem in &stems {
        let img = image::open(data.join("images").join(format!("{stem}.png")))?.to_rgb8();
        let (w0, h0) = (img.width() as usize, img.height() as usize);
        let full = RgbImage::from_raw(w0, h0, img.into_raw())?;
        let s = LONG_SIDE as f32 / w0.max(h0) as f32;
        let (w, h) = (((w0 as f32 * s).round() as usize).max(1), ((h0 as f32 * s).round() as usize).max(1));
        let rgb = resize_rgb(&full, w, h);
        let (_, dv) = read_f32(&cache.join(format!("{stem}.depth")))?;
        let depth = DepthMap::from_raw(w, h, dv, DepthScale::Relative)?;
        let (_, mut sem) = read_f32(&cache.join(format!("{stem}.semrug")))?;
        if flip {
            let (_, f) = read_f32(&cache.join(format!("{stem}.semflip")))?;
            for (a, b) in sem.iter_mut().zip(&f) {
                *a = 0.5 * (*a + b);
            }
        }
        let grid = if semantic_on {
            None
        } else {
            let (d, v) = read_f32(&cache.join(format!("{stem}.feat")))?;
            Some(FeatureGrid::from_chw(d[0], d[1], d[2], &v)?)
        };
        let grids: Vec<&FeatureGrid> = grid.iter().collect();
        let gt = load_mask(&data.join("masks").join(format!("{stem}.png")), w, h)?;
        let ignore_path = data.join("ignore").join(format!("{stem}.png"));
        let ignore = if ignore_path.exists() { Some(load_mask(&ignore_path, w, h)?) } else { None };
        if ignore.is_some() && gt.count() == 0 {
            continue; // NYU frames without floor are not scored (docs/results.md)
        }
        let input = PipelineInput {
            rgb: &rgb,
            depth: Some(&depth),
            intrinsics: Intrinsics::default_for(w, h),
            features: &grids,
            semantic_prior: semantic_on.then_some(&sem[..]),
        };
        let out = run(&input, &params)?;
        if let Some(other) = &time_against {
            // Interleaved A/B of `run` alone: the parameters file against FP_TIME's.
            for _ in 0..3 {
                let t = std::time::Instant::now();
                run(&input, other)?;
                times.0.push(t.elapsed().as_secs_f64() * 1e3);
                let t = std::time::Instant::now();
                run(&input, &params)?;
                times.1.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        let c = confusion(&out.mask, &gt, ignore.as_ref())?;
        rows.push((stem.clone(), c.iou()));
        if let Some(d) = &dump {
            let geo: Vec<f32> = match &out.ground {
                Some(fit) => ground_cues(&out.superpixels, fit)
                    .into_iter()
                    .map(|(hh, cos)| if hh.is_finite() { (-0.5 * (hh / 0.2).powi(2)).exp() * ((cos - 0.5) / 0.5).clamp(0.0, 1.0) } else { 0.0 })
                    .collect(),
                None => vec![0.0; out.superpixels.len()],
            };
            let height: Vec<f32> = match &out.ground {
                Some(fit) => ground_cues(&out.superpixels, fit).into_iter().map(|(hh, _)| hh).collect(),
                None => vec![f32::NAN; out.superpixels.len()],
            };
            let mut canvas = image::RgbImage::new(4 * w as u32, h as u32);
            let labels = out.superpixels.labels.as_slice();
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let p = rgb.get(x, y);
                    canvas.put_pixel(x as u32, y as u32, image::Rgb(p));
                    let (g, m) = (gt.as_slice()[i], out.mask.as_slice()[i]);
                    let ov = match (g, m) {
                        (true, true) => [p[0] / 2, p[1] / 2 + 127, p[2] / 2],
                        (false, true) => [p[0] / 2 + 127, p[1] / 2 + 127, p[2] / 2],
                        (true, false) => [p[0] / 2 + 127, p[1] / 2, p[2] / 2],
                        _ => p,
                    };
                    canvas.put_pixel((w + x) as u32, y as u32, image::Rgb(ov));
                    let l = labels[i] as usize;
                    let gv = (geo[l] * 255.0) as u8;
                    let hv = height[l];
                    // Ground likelihood in green; height above the plane in red (0..1 camera heights).
                    let hr = if hv.is_finite() { (hv.clamp(0.0, 1.0) * 255.0) as u8 } else { 0 };
                    canvas.put_pixel((2 * w + x) as u32, y as u32, image::Rgb([hr, gv, 0]));
                    let sv = (sem[i].clamp(0.0, 1.0) * 255.0) as u8;
                    canvas.put_pixel((3 * w + x) as u32, y as u32, image::Rgb([sv, sv, sv]));
                }
            }
            canvas.save(d.join(format!("{stem}.png")))?;
        }
    }
    let mean = |f: &dyn Fn(&str) -> bool| {
        let v: Vec<f64> = rows.iter().filter(|(s, _)| f(s)).map(|(_, x)| *x).collect();
        (v.len(), v.iter().sum::<f64>() / v.len().max(1) as f64)
    };
    let (nt, t) = mean(&|s| train.iter().any(|x| x == s));
    let (nv, v) = mean(&|s| val.iter().any(|x| x == s));
    let (na, a) = mean(&|_| true);
    if let Ok(csv) = std::env::var("FP_CSV") {
        let body: String = rows.iter().map(|(s, x)| format!("{s},{x:.4}\n")).collect();
        std::fs::write(csv, body)?;
    }
    println!("train({nt}) {t:.4}  val({nv}) {v:.4}  all({na}) {a:.4}");
    if time_against.is_some() {
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        let (a, b) = (med(&mut times.0), med(&mut times.1));
        println!("pipeline::run median over {} runs each, interleaved: FP_TIME params {a:.2} ms, these params {b:.2} ms ({:+.1} %)", times.0.len(), 100.0 * (b / a - 1.0));
    }
    Ok(())
}
