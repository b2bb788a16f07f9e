//! DASP quality and speed on the NYU RGB-D frames (`../shared/data/nyu`, evaluation only):
//! boundary recall (2 px) and undersegmentation error against regions derived from the NYU
//! annotation, for DASP's default (reduced) work and the reference's work, at several
//! superpixel counts, with interleaved minimum times.
//!
//! Run: `cargo run --release -p freespace-core --example dasp_eval -- [nyu=DIR] [counts=300,1000,7600]
//! [reps=5] [frames=0001,0002] [configs=default,matched,w3s2,w2s1] [tol=2] [grow=2]
//! [export=DIR] [reference=DIR]`
//!
//! Ground truth: the set holds, per frame, the NYU40 floor mask (`masks/`) and the unlabelled
//! mask (`ignore/`), not the 40-class map. They give three classes per pixel: floor, labelled
//! non-floor, unlabelled. NYU's annotators left thin unlabelled seams between the objects they
//! outlined, so the class changes trace object outlines wherever a seam was left, and the floor's
//! outline. Boundary recall is scored against those class changes (each seam has a boundary on
//! either side; up to 4 px wide, one superpixel boundary inside recalls both at 2 px).
//! Undersegmentation error is scored against regions: the 4-connected components of the classes
//! after `grow` rounds of growth into the unlabelled pixels (seams up to 2·`grow` px closed),
//! the unlabelled rest ignored (`regions_from_classes`). Few seams close into loops, so these
//! regions are few per frame (floor against the rest, mostly).
//!
//! `export=DIR` writes `DIR/<stem>.ppm` (RGB) and `DIR/<stem>.pgm` (16-bit millimetres) for the
//! reference C++ driver; `reference=DIR` scores its label maps `DIR/<stem>_<count>.i32`
//! (little-endian int32 per pixel, -1 = unassigned) beside the project's.
use freespace_core::dasp::{dasp, DaspParams};
use freespace_core::image::{DepthMap, Intrinsics, LabelMap, RgbImage};
use freespace_core::metrics::segmentation::{
    boundary_recall, regions_from_classes, undersegmentation_error, BoundaryRecall, Undersegmentation,
};
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// NYU Depth V2 Kinect intrinsics (`../shared/data/README.md`).
const NYU: Intrinsics = Intrinsics { fx_px: 518.86, fy_px: 519.47, cx_px: 325.58, cy_px: 253.74 };

struct Frame {
    stem: String,
    rgb: RgbImage,
    mm: Vec<u16>,
    depth: DepthMap,
    /// Classes: 0 labelled non-floor, 1 floor, 2 unlabelled (boundary recall).
    classes: LabelMap,
    /// Regions (undersegmentation error).
    gt: LabelMap,
}

fn load(dir: &Path, stem: &str, grow: usize) -> Result<Frame, String> {
    let open = |sub: &str| image::open(dir.join(sub).join(format!("{stem}.png"))).map_err(|e| format!("{sub}/{stem}.png: {e}"));
    let rgb = open("images")?.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let rgb = RgbImage::from_raw(w, h, rgb.into_raw()).map_err(|e| e.to_string())?;
    let mm: Vec<u16> = open("depth")?.to_luma16().into_raw();
    let depth = DepthMap::from_millimetres(w, h, &mm).map_err(|e| e.to_string())?;
    let floor = open("masks")?.to_luma8().into_raw();
    let ignore = open("ignore")?.to_luma8().into_raw();
    if floor.len() != w * h || ignore.len() != w * h {
        return Err(format!("{stem}: mask size differs from the image"));
    }
    // 0 labelled non-floor, 1 floor, 2 unlabelled.
    let classes: Vec<u32> = floor.iter().zip(&ignore).map(|(&f, &i)| if i > 127 { 2 } else { (f > 127) as u32 }).collect();
    let classes = LabelMap::from_raw(w, h, classes).map_err(|e| e.to_string())?;
    let gt = regions_from_classes(&classes, 2, grow);
    Ok(Frame { stem: stem.to_string(), rgb, mm, depth, classes, gt })
}

fn config(name: &str, count: usize) -> Option<DaspParams> {
    let base = DaspParams { target_count: Some(count), ..Default::default() };
    Some(match name {
        "default" => base,
        "matched" => DaspParams { window_factor: 3.0, early_row_stride: 1, ..base },
        "w3s2" => DaspParams { window_factor: 3.0, ..base },
        "w2s1" => DaspParams { early_row_stride: 1, ..base },
        _ => return None,
    })
}

#[derive(Default, Clone)]
struct Score {
    br: BoundaryRecall,
    ue: Undersegmentation,
    n_sp: Vec<usize>,
    min_ms: BTreeMap<String, f64>,
}

fn score(s: &mut Score, labels: &LabelMap, f: &Frame, tol: usize) {
    s.br = s.br + boundary_recall(labels, &f.classes, tol).expect("same size");
    s.ue = s.ue + undersegmentation_error(labels, &f.gt).expect("same size");
    s.n_sp.push(labels.as_slice().iter().copied().collect::<HashSet<u32>>().len());
}

fn write_pnm(dir: &Path, f: &Frame) -> std::io::Result<()> {
    let (w, h) = (f.rgb.width(), f.rgb.height());
    let mut ppm = format!("P6\n{w} {h}\n255\n").into_bytes();
    ppm.extend_from_slice(f.rgb.as_raw());
    std::fs::write(dir.join(format!("{}.ppm", f.stem)), ppm)?;
    let mut pgm = format!("P5\n{w} {h}\n65535\n").into_bytes();
    pgm.extend(f.mm.iter().flat_map(|v| v.to_be_bytes()));
    std::fs::write(dir.join(format!("{}.pgm", f.stem)), pgm)
}

fn read_reference(path: &Path, w: usize, h: usize) -> Option<LabelMap> {
    let bytes = std::fs::read(path).ok()?;
    if bytes.len() != w * h * 4 {
        eprintln!("{}: {} bytes, expected {}", path.display(), bytes.len(), w * h * 4);
        return None;
    }
    let labels = bytes.chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]])).map(|v| if v < 0 { u32::MAX - 1 } else { v as u32 });
    LabelMap::from_raw(w, h, labels.collect()).ok()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn main() {
    let mut opts: BTreeMap<String, String> = BTreeMap::new();
    for a in std::env::args().skip(1) {
        match a.split_once('=') {
            Some((k, v)) => {
                opts.insert(k.to_string(), v.to_string());
            }
            None => {
                eprintln!("argument {a:?} is not key=value (see the file's header)");
                std::process::exit(2);
            }
        }
    }
    let get = |k: &str, d: &str| opts.get(k).cloned().unwrap_or_else(|| d.to_string());
    let dir = PathBuf::from(get("nyu", "../shared/data/nyu"));
    if !dir.join("images").is_dir() {
        eprintln!("skipped: {} not found (the NYU frames are in ../shared/data/nyu, evaluation only)", dir.display());
        return;
    }
    let num = |k: &str, d: &str| -> usize {
        get(k, d).parse().unwrap_or_else(|_| {
            eprintln!("{k} must be a number");
            std::process::exit(2)
        })
    };
    let (reps, tol, grow) = (num("reps", "5"), num("tol", "2"), num("grow", "2"));
    let counts: Vec<usize> = get("counts", "300,1000,7600").split(',').filter_map(|v| v.parse().ok()).collect();
    let configs: Vec<String> = get("configs", "default,matched").split(',').map(str::to_string).collect();
    if let Some(bad) = configs.iter().find(|c| config(c, 1).is_none()) {
        eprintln!("unknown config {bad:?} (default, matched, w3s2, w2s1)");
        std::process::exit(2);
    }
    let mut stems: Vec<String> = match opts.get("frames") {
        Some(list) => list.split(',').map(str::to_string).collect(),
        None => std::fs::read_dir(dir.join("images"))
            .map(|rd| rd.filter_map(|e| e.ok()?.path().file_stem()?.to_str().map(str::to_string)).collect())
            .unwrap_or_default(),
    };
    stems.sort();
    let frames: Vec<Frame> = stems
        .iter()
        .map(|s| load(&dir, s, grow).unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(1)
        }))
        .collect();
    if let Some(out) = opts.get("export") {
        let out = Path::new(out);
        std::fs::create_dir_all(out).expect("export directory");
        for f in &frames {
            write_pnm(out, f).expect("write export");
        }
        println!("exported {} frames to {}", frames.len(), out.display());
        return;
    }
    let gt_px: usize = frames.iter().map(|f| f.gt.as_slice().iter().filter(|&&g| g != u32::MAX).count()).sum();
    let total_px: usize = frames.iter().map(|f| f.gt.as_slice().len()).sum();
    let regions: Vec<usize> = frames.iter().map(|f| f.gt.as_slice().iter().filter(|&&g| g != u32::MAX).copied().collect::<HashSet<u32>>().len()).collect();
    let boundary_px: Vec<u64> = frames.iter().map(|f| boundary_recall(&f.classes, &f.classes, 0).expect("same size").total).collect();
    println!(
        "{} frames ({}); ground-truth boundary pixels per frame {:?}; regions per frame {:?} ({:.1} % of pixels scored, seams closed up to {} px); tolerance {tol} px",
        frames.len(),
        stems.join(","),
        boundary_px,
        regions,
        100.0 * gt_px as f64 / total_px.max(1) as f64,
        2 * grow
    );
    // (config, count) -> score; times interleaved: every rep runs every frame, count and config.
    let mut scores: BTreeMap<(String, usize), Score> = BTreeMap::new();
    for rep in 0..reps.max(1) {
        for f in &frames {
            for &count in &counts {
                for c in &configs {
                    let p = config(c, count).expect("checked above");
                    let t = Instant::now();
                    let sp = dasp(&f.rgb, &f.depth, &NYU, &p).expect("same size");
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    let s = scores.entry((c.clone(), count)).or_default();
                    let m = s.min_ms.entry(f.stem.clone()).or_insert(f64::INFINITY);
                    *m = m.min(ms);
                    if rep == 0 {
                        score(s, &sp.labels, f, tol);
                    }
                }
            }
        }
    }
    if let Some(rdir) = opts.get("reference") {
        for &count in &counts {
            let mut s = Score::default();
            for f in &frames {
                let path = Path::new(rdir).join(format!("{}_{count}.i32", f.stem));
                match read_reference(&path, f.rgb.width(), f.rgb.height()) {
                    Some(l) => score(&mut s, &l, f, tol),
                    None => eprintln!("no reference labels at {}", path.display()),
                }
            }
            if !s.n_sp.is_empty() {
                scores.insert(("reference".to_string(), count), s);
            }
        }
    }
    println!("| config | target | superpixels (mean) | boundary recall | undersegmentation error | min ms, {} | median over frames of min ms |", stems.first().map_or("-", |s| s.as_str()));
    println!("|---|---|---|---|---|---|---|");
    for &count in &counts {
        for ((c, n), s) in scores.iter().filter(|((_, n), _)| *n == count) {
            let mean_sp = s.n_sp.iter().sum::<usize>() as f64 / s.n_sp.len().max(1) as f64;
            let first = stems.first().and_then(|st| s.min_ms.get(st)).map_or("-".to_string(), |v| format!("{v:.1}"));
            let mut all: Vec<f64> = s.min_ms.values().copied().collect();
            let med = if all.is_empty() { "-".to_string() } else { format!("{:.1}", median(&mut all)) };
            println!("| {c} | {n} | {mean_sp:.0} | {:.4} | {:.4} | {first} | {med} |", s.br.recall(), s.ue.error());
        }
    }
}
