//! Development probe: caches model outputs (depth, semantic prior, features) for a folder of
//! photos at a working resolution, then scores pipeline settings against the ground truth.
//! Used to choose the default mode's rules; the shipped CLI is `freespace label` / `eval`.
//!
//! `cargo run --release -p freespace-labeller --example probe -- DATA_DIR CACHE_DIR [params.json]`
use anyhow::{Context, Result};
use freespace_core::align::FeatureGrid;
use freespace_core::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use freespace_core::metrics::{confusion, summarize};
use freespace_core::pipeline::{run, PipelineInput, PipelineParams};
use freespace_labeller::models::{self, preprocess::resize_rgb, DepthModel, FeatureModel, SemanticPriorModel};
use freespace_labeller::runtime::SessionConfig;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

const LONG_SIDE: usize = 512;

fn write_f32(path: &Path, dims: &[usize], v: &[f32]) -> Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(&(dims.len() as u32).to_le_bytes())?;
    for d in dims {
        f.write_all(&(*d as u32).to_le_bytes())?;
    }
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    f.write_all(&bytes)?;
    Ok(())
}

fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let mut b = Vec::new();
    std::fs::File::open(path)?.read_to_end(&mut b)?;
    let u = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
    let n = u(0);
    let dims: Vec<usize> = (0..n).map(|i| u(4 + 4 * i)).collect();
    let off = 4 + 4 * n;
    let v = b[off..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((dims, v))
}

fn load_rgb(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("{}", path.display()))?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok(RgbImage::from_raw(w, h, img.into_raw())?)
}

fn load_mask(path: &Path, w: usize, h: usize) -> Result<Mask> {
    let img = image::open(path)?.to_luma8();
    let img = image::imageops::resize(&img, w as u32, h as u32, image::imageops::FilterType::Nearest);
    Ok(Mask::from_u8(w, h, img.as_raw())?)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let data = PathBuf::from(args.get(1).context("DATA_DIR")?);
    let cache = PathBuf::from(args.get(2).context("CACHE_DIR")?);
    let params: PipelineParams = match args.get(3) {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
        None => PipelineParams::default(),
    };
    let feat_name = std::env::var("PROBE_FEATURES").ok().map(|v| if v == "1" { "efficientnet_lite0".to_string() } else { v });
    let use_features = feat_name.is_some();
    let use_semantic = std::env::var("PROBE_NO_SEMANTIC").is_err();
    let use_depth = std::env::var("PROBE_NO_DEPTH").is_err();
    std::fs::create_dir_all(&cache)?;
    let mdir = models::default_models_dir();
    let cfg = SessionConfig::default();
    let mut depth_m: Option<DepthModel> = None;
    let mut sem_m: Option<SemanticPriorModel> = None;
    let mut feat_m: Option<FeatureModel> = None;
    let mut stems: Vec<String> = std::fs::read_dir(data.join("images"))?
        .filter_map(|e| e.ok())
        .map(|e| e.path().file_stem().unwrap_or_default().to_string_lossy().into_owned())
        .collect();
    stems.sort();
    if let Ok(list) = std::env::var("PROBE_LIST") {
        let keep: Vec<String> = std::fs::read_to_string(data.join(list))?.lines().map(|l| l.trim().to_string()).filter(|l| !l.is_empty()).collect();
        stems.retain(|s| keep.contains(s));
    }
    let mut conf = Vec::new();
    let mut ade = Vec::new();
    for stem in &stems {
        let full = load_rgb(&data.join("images").join(format!("{stem}.png")))?;
        let s = LONG_SIDE as f32 / full.width().max(full.height()) as f32;
        let (w, h) = (((full.width() as f32 * s).round() as usize).max(1), ((full.height() as f32 * s).round() as usize).max(1));
        let rgb = resize_rgb(&full, w, h);
        let dpath = cache.join(format!("{stem}.depth"));
        if !dpath.exists() {
            let m = match &mut depth_m {
                Some(m) => m,
                None => depth_m.insert(DepthModel::open(&mdir.join("pydnet_indoor"), &cfg)?),
            };
            let d = m.predict(&rgb)?;
            write_f32(&dpath, &[h, w], d.as_slice())?;
        }
        let spath = cache.join(format!("{stem}.sem"));
        if !spath.exists() {
            let m = match &mut sem_m {
                Some(m) => m,
                None => sem_m.insert(SemanticPriorModel::open(&mdir.join("deeplabv3_ade20k"), &cfg)?),
            };
            let seg = m.predict_classes(&rgb, &[4])?;
            write_f32(&spath, &[h, w], &seg.probability)?;
            let seg2 = m.predict(&rgb)?;
            write_f32(&cache.join(format!("{stem}.semrug")), &[h, w], &seg2.probability)?;
        }
        let tpath = cache.join(format!("{stem}.semflip"));
        if std::env::var("PROBE_TTA").is_ok() && !tpath.exists() {
            let m = match &mut sem_m {
                Some(m) => m,
                None => sem_m.insert(SemanticPriorModel::open(&mdir.join("deeplabv3_ade20k"), &cfg)?),
            };
            let mut flipped = rgb.clone();
            for y in 0..h {
                for x in 0..w {
                    flipped.put(x, y, rgb.get(w - 1 - x, y));
                }
            }
            let seg = m.predict(&flipped)?;
            let unflip: Vec<f32> = (0..w * h).map(|i| seg.probability[(i / w) * w + (w - 1 - i % w)]).collect();
            write_f32(&tpath, &[h, w], &unflip)?;
        }
        let fpath = cache.join(format!("{stem}.feat{}", match feat_name.as_deref() { Some("efficientnet_lite0") | None => String::new(), Some(n) => format!(".{n}") }));
        if use_features && !fpath.exists() {
            let m = match &mut feat_m {
                Some(m) => m,
                None => feat_m.insert(FeatureModel::open(&mdir.join(feat_name.as_deref().unwrap_or("efficientnet_lite0")), &cfg)?),
            };
            let grids = m.predict(&rgb)?;
            let g = &grids[0];
            write_f32(&fpath, &[g.c, g.h, g.w], &g.data)?;
        }
        let (_, dv) = read_f32(&dpath)?;
        let depth = DepthMap::from_raw(w, h, dv, DepthScale::Relative)?;
        let (_, mut sem) = read_f32(&cache.join(format!("{stem}.semrug")))?;
        if std::env::var("PROBE_TTA").is_ok() {
            let (_, f) = read_f32(&tpath)?;
            for (a, b) in sem.iter_mut().zip(&f) {
                *a = 0.5 * (*a + b);
            }
        }
        let (_, floor_only) = read_f32(&spath)?;
        let grid = if use_features {
            let (d, v) = read_f32(&fpath)?;
            Some(FeatureGrid::from_chw(d[0], d[1], d[2], &v)?)
        } else {
            None
        };
        let grids: Vec<&FeatureGrid> = grid.iter().collect();
        let gt = load_mask(&data.join("masks").join(format!("{stem}.png")), w, h)?;
        let input = PipelineInput {
            rgb: &rgb,
            depth: use_depth.then_some(&depth),
            intrinsics: Intrinsics::default_for(w, h),
            features: &grids,
            semantic_prior: use_semantic.then_some(&sem[..]),
        };
        let out = run(&input, &params)?;
        let c = confusion(&out.mask, &gt, None)?;
        let ade_mask = Mask::from_raw(w, h, floor_only.iter().map(|&p| p > 0.5).collect())?;
        let ca = confusion(&ade_mask, &gt, None)?;
        if std::env::var("PROBE_VERBOSE").is_ok() {
            println!(
                "{stem:8} iou {:.3} ade {:.3} plane {:?} notes {:?}",
                c.iou(),
                ca.iou(),
                out.ground.as_ref().map(|g| (g.support, g.plane.normal)),
                out.notes
            );
        }
        conf.push(c);
        ade.push(ca);
    }
    let s = summarize(&conf);
    let a = summarize(&ade);
    println!("n {} mean IoU {:.3} pooled {:.3} | ADE floor>0.5 mean {:.3}", s.n, s.mean_iou, s.pooled_iou, a.mean_iou);
    Ok(())
}
