//! Measures the ground grid (`freespace_core::grid`) on real photos: labels each photo as the
//! ROS 2 node does (method auto, the policy's models; profile `realtime` by default), then prints
//! per photo the fitted plane (pitch, roll, height), the grid's in-view cells (known / free /
//! occupied / unknown) and the farthest free cell, for the node's frame (the fitted plane on
//! relative depth scaled to a 0.6 m camera) and for a fixed mount (0.6 m, pitched down 10° like
//! the procedural scenes), each with the labeller's mask and the ground-truth mask, with and
//! without depth; and where the free pixels' rays land (above the plane's horizon, beyond the
//! grid, inside it) and how many of those inside land on a free cell. See docs/grid.md.
//!
//! `cargo run --release -p freespace-labeller --example grid_report -- [DATA_DIR] [--list FILE]
//!  [--profile default|realtime] [--cache DIR] [--dump DIR]`
//!
//! DATA_DIR (default /work/shared/data/hospital) holds `images/` and `masks/`; `--list` keeps the
//! stems a file names (e.g. `train.txt`, relative to DATA_DIR, or an absolute path); `--cache`
//! keeps each photo's labelling (mask, depth, plane) so that a rerun measures only the grid;
//! `--dump` writes each photo's node grid (`<stem>.grid.png`: forward up, free white, occupied
//! black, unknown grey) and labeller mask there. Photos stay out of the repository.
use anyhow::{bail, Context, Result};
use freespace_core::geometry::{GroundFit, Plane};
use freespace_core::grid::{
    project_mask, CameraMount, GridParams, GroundFrame, GroundGrid, PlaneSource, FREE, OCCUPIED, UNKNOWN,
};
use freespace_core::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use freespace_labeller::label::Labeller;
use freespace_labeller::models;
use freespace_labeller::policy::{labeller_config, LabelRequest, Profile};
use std::path::{Path, PathBuf};

/// What the grid needs of one labelling.
struct Labelling {
    mask: Mask,
    depth: Option<DepthMap>,
    ground: Option<GroundFit>,
    /// Intrinsics at the mask's resolution.
    intrinsics: Intrinsics,
}

fn load_rgb(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("{}", path.display()))?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok(RgbImage::from_raw(w, h, img.into_raw())?)
}

fn load_mask(path: &Path, w: usize, h: usize) -> Result<Mask> {
    let img = image::open(path).with_context(|| format!("{}", path.display()))?.to_luma8();
    let img = image::imageops::resize(&img, w as u32, h as u32, image::imageops::FilterType::Nearest);
    Ok(Mask::from_u8(w, h, img.as_raw())?)
}

fn save_mask(m: &Mask, path: &Path) -> Result<()> {
    let px: Vec<u8> = m.as_slice().iter().map(|&b| if b { 255 } else { 0 }).collect();
    image::GrayImage::from_raw(m.width() as u32, m.height() as u32, px)
        .context("mask buffer")?
        .save(path)?;
    Ok(())
}

/// Cache: `<stem>.mask.png`, `<stem>.json` (plane, intrinsics, depth size and scale),
/// `<stem>.depth.f32` (little-endian).
fn cached(cache: &Path, stem: &str) -> Result<Option<Labelling>> {
    let meta = cache.join(format!("{stem}.json"));
    if !meta.exists() {
        return Ok(None);
    }
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta)?)?;
    let mpath = cache.join(format!("{stem}.mask.png"));
    let img = image::open(&mpath)?.to_luma8();
    let mask = Mask::from_u8(img.width() as usize, img.height() as usize, img.as_raw())?;
    let f = |k: &str| v[k].as_f64().map(|x| x as f32);
    let intrinsics = Intrinsics {
        fx_px: f("fx").context("fx")?,
        fy_px: f("fy").context("fy")?,
        cx_px: f("cx").context("cx")?,
        cy_px: f("cy").context("cy")?,
    };
    let ground = match v.get("plane").filter(|p| !p.is_null()) {
        Some(p) => {
            let n: Vec<f32> = p["normal"].as_array().context("normal")?.iter().filter_map(|x| x.as_f64()).map(|x| x as f32).collect();
            let d = p["d"].as_f64().context("d")? as f32;
            Some(GroundFit {
                plane: Plane { normal: [n[0], n[1], n[2]], d },
                camera_height_m: d,
                support: p["support"].as_f64().unwrap_or(0.0) as f32,
            })
        }
        None => None,
    };
    let depth = match v.get("depth_w").and_then(|x| x.as_u64()) {
        Some(w) => {
            let h = v["depth_h"].as_u64().context("depth_h")? as usize;
            let bytes = std::fs::read(cache.join(format!("{stem}.depth.f32")))?;
            let data: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            let scale = if v["depth_metric"].as_bool() == Some(true) { DepthScale::Metric } else { DepthScale::Relative };
            Some(DepthMap::from_raw(w as usize, h, data, scale)?)
        }
        None => None,
    };
    Ok(Some(Labelling { mask, depth, ground, intrinsics }))
}

fn store(cache: &Path, stem: &str, l: &Labelling) -> Result<()> {
    save_mask(&l.mask, &cache.join(format!("{stem}.mask.png")))?;
    let k = l.intrinsics;
    let mut v = serde_json::json!({ "fx": k.fx_px, "fy": k.fy_px, "cx": k.cx_px, "cy": k.cy_px, "plane": null });
    if let Some(g) = &l.ground {
        v["plane"] = serde_json::json!({ "normal": g.plane.normal, "d": g.plane.d, "support": g.support });
    }
    if let Some(d) = &l.depth {
        v["depth_w"] = d.width().into();
        v["depth_h"] = d.height().into();
        v["depth_metric"] = (d.scale() == DepthScale::Metric).into();
        let bytes: Vec<u8> = d.as_slice().iter().flat_map(|x| x.to_le_bytes()).collect();
        std::fs::write(cache.join(format!("{stem}.depth.f32")), bytes)?;
    }
    std::fs::write(cache.join(format!("{stem}.json")), v.to_string())?;
    Ok(())
}

/// Pitch (down) and roll of a plane's up normal, degrees (as `mount::Mount` measures them).
fn pitch_roll(n: [f32; 3]) -> (f32, f32) {
    ((-n[2]).clamp(-1.0, 1.0).asin().to_degrees(), (-n[0]).atan2(-n[1]).to_degrees())
}

/// In-view cells of a grid and their values.
#[derive(Default, Clone, Copy)]
struct Cells {
    in_view: usize,
    free: usize,
    occupied: usize,
    unknown: usize,
    /// Largest x (forward, metres) of a free cell's centre.
    farthest_free_m: f32,
}

impl Cells {
    fn known(&self) -> f64 {
        (self.free + self.occupied) as f64 / self.in_view.max(1) as f64
    }
    fn frac(&self, n: usize) -> f64 {
        n as f64 / self.in_view.max(1) as f64
    }
}

fn cells(g: &GroundGrid, k: &Intrinsics, w: usize, h: usize) -> Cells {
    let mut c = Cells::default();
    for j in 0..g.rows {
        let y = g.corner[1] + (j as f32 + 0.5) * g.resolution_m;
        for i in 0..g.columns {
            let x = g.corner[0] + (i as f32 + 0.5) * g.resolution_m;
            let pc = g.frame.to_camera(x, y);
            let Some((u, v)) = k.project(pc).filter(|_| pc[2] > 1e-3) else { continue };
            let (u, v) = (u.round(), v.round());
            if !(u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32) {
                continue;
            }
            c.in_view += 1;
            match g.cells[j * g.columns + i] {
                FREE => {
                    c.free += 1;
                    c.farthest_free_m = c.farthest_free_m.max(x);
                }
                OCCUPIED => c.occupied += 1,
                UNKNOWN => c.unknown += 1,
                _ => {}
            }
        }
    }
    c
}

/// Where the free pixels' rays meet the plane of `frame`: fractions (above the horizon or
/// behind, beyond `length_m` or outside the width, inside the grid), the fraction of in-view
/// cells that some free pixel's ray lands in although the cell is not free, and the fraction
/// of the free pixels inside the grid whose cell is free.
fn rays(mask: &Mask, k: &Intrinsics, frame: &GroundFrame, g: &GroundGrid) -> ([f64; 3], f64, f64) {
    let n = frame.z;
    let h = frame.camera_height_m;
    let (mut above, mut beyond, mut inside, mut total, mut on_free) = (0usize, 0usize, 0usize, 0usize, 0usize);
    let mut hit = vec![false; g.cells.len()];
    for v in 0..mask.height() {
        for u in 0..mask.width() {
            if !mask.get(u, v) {
                continue;
            }
            total += 1;
            let r = k.back_project(u as f32, v as f32, 1.0);
            let nd = n[0] * r[0] + n[1] * r[1] + n[2] * r[2];
            // n·(t r) + h = 0 → t = −h / (n·r); the floor is below: n·r < 0.
            if nd >= -1e-6 {
                above += 1;
                continue;
            }
            let t = -h / nd;
            let p = frame.from_camera([r[0] * t, r[1] * t, r[2] * t]);
            match g.index(p[0], p[1]) {
                Some((i, j)) => {
                    inside += 1;
                    on_free += usize::from(g.cells[j * g.columns + i] == FREE);
                    hit[j * g.columns + i] = true;
                }
                None => beyond += 1,
            }
        }
    }
    let t = total.max(1) as f64;
    let c = cells(g, k, mask.width(), mask.height());
    let extra = hit.iter().zip(&g.cells).filter(|(&h, &v)| h && v != FREE).count();
    (
        [above as f64 / t, beyond as f64 / t, inside as f64 / t],
        extra as f64 / c.in_view.max(1) as f64,
        on_free as f64 / inside.max(1) as f64,
    )
}

/// The grid as an image, forward (x) up and left (y) to the left: free white, occupied black,
/// unknown grey.
fn save_grid(g: &GroundGrid, path: &Path) -> Result<()> {
    let (w, h) = (g.rows, g.columns);
    let mut px = vec![128u8; w * h];
    for j in 0..g.rows {
        for i in 0..g.columns {
            px[(h - 1 - i) * w + (w - 1 - j)] = match g.cells[j * g.columns + i] {
                FREE => 255,
                OCCUPIED => 0,
                _ => 128,
            };
        }
    }
    image::GrayImage::from_raw(w as u32, h as u32, px).context("grid buffer")?.save(path)?;
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 { v[m] } else { 0.5 * (v[m - 1] + v[m]) }
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let mut data = PathBuf::from("/work/shared/data/hospital");
    let (mut list, mut cache, mut profile, mut dump) = (None, None, Profile::Realtime, None::<PathBuf>);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--list" => list = Some(args.next().context("--list FILE")?),
            "--cache" => cache = Some(PathBuf::from(args.next().context("--cache DIR")?)),
            "--dump" => dump = Some(PathBuf::from(args.next().context("--dump DIR")?)),
            "--profile" => {
                profile = match args.next().as_deref() {
                    Some("default") => Profile::Default,
                    Some("realtime") => Profile::Realtime,
                    other => bail!("--profile default|realtime, got {other:?}"),
                }
            }
            _ => data = PathBuf::from(a),
        }
    }
    let images = data.join("images");
    if !images.is_dir() {
        eprintln!("SKIP grid_report: {} not found", images.display());
        return Ok(());
    }
    let mut stems: Vec<String> = std::fs::read_dir(&images)?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.path().file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    stems.sort_by_key(|s| (s.len(), s.clone()));
    if let Some(l) = &list {
        let keep: Vec<String> = std::fs::read_to_string(data.join(l))?.lines().map(|l| l.trim().to_string()).collect();
        stems.retain(|s| keep.contains(s));
    }
    if let Some(c) = &cache {
        std::fs::create_dir_all(c)?;
    }
    let models_dir = models::default_models_dir();
    let mut labeller: Option<Labeller> = None;
    let p = GridParams::default();
    let mount = CameraMount::default();
    let fixed = CameraMount { height_m: 0.6, pitch_down_deg: 10.0 };
    // Summary rows: name → per-photo (known, free, occupied, unknown, farthest).
    let mut rows: Vec<(String, Vec<Cells>)> = Vec::new();
    let mut add = |name: &str, c: Cells| match rows.iter_mut().find(|(n, _)| n == name) {
        Some((_, v)) => v.push(c),
        None => rows.push((name.to_string(), vec![c])),
    };
    let (mut pitches, mut rays_fit, mut rays_mount, mut extra_fit, mut extra_mount) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut seen_fit, mut seen_mount) = (vec![], vec![]);
    println!("photo     pitch  roll  h_rel  | grid: known free occ unknown of in-view, farthest free (m)");
    for stem in &stems {
        let path = ["png", "jpg", "jpeg"].iter().map(|e| images.join(format!("{stem}.{e}"))).find(|p| p.exists());
        let Some(path) = path else { continue };
        let l = match cache.as_ref().map(|c| cached(c, stem)).transpose()?.flatten() {
            Some(l) => l,
            None => {
                let rgb = load_rgb(&path)?;
                if labeller.is_none() {
                    let req = LabelRequest { profile, ..Default::default() };
                    let resolved = labeller_config(&models_dir, &req)?;
                    if let Some(w) = &resolved.warning {
                        eprintln!("warning: {w}");
                    }
                    labeller = Some(Labeller::from_models_dir(&models_dir, resolved.config).with_context(|| {
                        format!("loading the models from {} (run scripts/setup.sh)", models_dir.display())
                    })?);
                }
                let out = labeller.as_mut().context("labeller")?.label(&rgb, None)?;
                let (w, h) = (out.mask.width(), out.mask.height());
                let l = Labelling {
                    intrinsics: out.intrinsics.scaled(out.work_size.0, out.work_size.1, w, h),
                    mask: out.mask,
                    depth: out.depth,
                    ground: out.ground,
                };
                if let Some(c) = &cache {
                    store(c, stem, &l)?;
                }
                l
            }
        };
        let (w, h) = (l.mask.width(), l.mask.height());
        let truth = load_mask(&data.join("masks").join(format!("{stem}.png")), w, h)?;
        let k = l.intrinsics;
        // The node's frame and depth (ros2::node::grid_for).
        let scale = l.depth.as_ref().map(|d| d.scale());
        let node_frame = GroundFrame::choose(l.ground.as_ref(), scale, &mount).context("frame")?;
        let node_depth = l.depth.as_ref().filter(|d| node_frame.source != PlaneSource::Mount || d.scale() == DepthScale::Metric);
        let mount_frame = GroundFrame::from_mount(&fixed).context("mount frame")?;
        let (pitch, roll, hrel) = match &l.ground {
            Some(g) => {
                let (p, r) = pitch_roll(g.plane.normal);
                (p, r, g.plane.d)
            }
            None => (f32::NAN, f32::NAN, f32::NAN),
        };
        if l.ground.is_some() {
            pitches.push(pitch as f64);
        }
        let grid = |mask: &Mask, frame: &GroundFrame, depth: Option<&DepthMap>| -> Result<GroundGrid> {
            Ok(project_mask(mask, &k, frame, depth, &p)?)
        };
        let variants: [(&str, &Mask, &GroundFrame, Option<&DepthMap>); 6] = [
            ("node: fitted plane + depth, labeller mask", &l.mask, &node_frame, node_depth),
            ("fitted plane, no depth, labeller mask", &l.mask, &node_frame, None),
            ("fitted plane + depth, truth mask", &truth, &node_frame, node_depth),
            ("mount 0.6 m 10°, no depth, labeller mask", &l.mask, &mount_frame, None),
            ("mount 0.6 m 10°, no depth, truth mask", &truth, &mount_frame, None),
            ("mount 0.6 m 10° + depth, labeller mask", &l.mask, &mount_frame, node_depth),
        ];
        let mut line = format!("{stem:<9} {pitch:5.1} {roll:5.1} {hrel:6.3} |");
        for (i, (name, mask, frame, depth)) in variants.iter().enumerate() {
            // Relative depth through the mount frame has no metric scale: only with a metric map.
            if i == 5 && depth.is_some_and(|d| d.scale() != DepthScale::Metric) {
                // Scale relative depth so that its plane is the mount's height (as the fitted
                // frame does), the only scale a monocular map has.
                let Some(g) = &l.ground else { continue };
                let mut f = **frame;
                f.metres_per_depth_unit = fixed.height_m / g.plane.d;
                let c = cells(&grid(mask, &f, *depth)?, &k, w, h);
                add(name, c);
                continue;
            }
            let g = grid(mask, frame, *depth)?;
            let c = cells(&g, &k, w, h);
            if i == 0 {
                if let Some(d) = &dump {
                    std::fs::create_dir_all(d)?;
                    save_grid(&g, &d.join(format!("{stem}.grid.png")))?;
                    save_mask(mask, &d.join(format!("{stem}.mask.png")))?;
                }
                line += &format!(" {:4.2} {:4.2} {:4.2} {:4.2} {:4.2}m", c.known(), c.frac(c.free), c.frac(c.occupied), c.frac(c.unknown), c.farthest_free_m);
                let (r, e, f) = rays(mask, &k, frame, &g);
                rays_fit.push(r);
                extra_fit.push(e);
                seen_fit.push(f);
            }
            if i == 3 {
                line += &format!(" | mount: {:4.2} {:4.2} {:4.2} {:4.2} {:4.2}m", c.known(), c.frac(c.free), c.frac(c.occupied), c.frac(c.unknown), c.farthest_free_m);
                let (r, e, f) = rays(mask, &k, frame, &g);
                rays_mount.push(r);
                extra_mount.push(e);
                seen_mount.push(f);
            }
            add(name, c);
        }
        println!("{line}");
    }
    let n = pitches.len();
    println!("\n{} photos; fitted plane on {n}: pitch median {:.1}°, range {:.1}–{:.1}°", stems.len(), median(pitches.clone()),
        pitches.iter().cloned().fold(f64::INFINITY, f64::min), pitches.iter().cloned().fold(f64::NEG_INFINITY, f64::max));
    println!("\nmedian over photos of the in-view cells (known / free / occupied / unknown) and the farthest free cell:");
    for (name, v) in &rows {
        let m = |f: &dyn Fn(&Cells) -> f64| median(v.iter().map(f).collect());
        println!(
            "  {name:<44} known {:.3}  free {:.3}  occupied {:.3}  unknown {:.3}  farthest free {:.2} m (min {:.2}, max {:.2})",
            m(&|c| c.known()),
            m(&|c| c.frac(c.free)),
            m(&|c| c.frac(c.occupied)),
            m(&|c| c.frac(c.unknown)),
            m(&|c| c.farthest_free_m as f64),
            v.iter().map(|c| c.farthest_free_m).fold(f32::INFINITY, f32::min),
            v.iter().map(|c| c.farthest_free_m).fold(0.0, f32::max),
        );
    }
    for (name, r, e, f) in [
        ("fitted plane + depth", &rays_fit, &extra_fit, &seen_fit),
        ("mount 0.6 m 10°, no depth", &rays_mount, &extra_mount, &seen_mount),
    ] {
        let m = |i: usize| median(r.iter().map(|x| x[i]).collect());
        println!(
            "free pixels' rays on the {name} (labeller mask): above the horizon {:.3}, beyond the grid {:.3}, inside {:.3} (medians); \
             in-view cells a free ray lands in but not free: {:.3}; free pixels inside the grid on a free cell: median {:.3}, min {:.3}",
            m(0), m(1), m(2), median(e.clone()), median(f.clone()), f.iter().cloned().fold(f64::INFINITY, f64::min)
        );
    }
    Ok(())
}
