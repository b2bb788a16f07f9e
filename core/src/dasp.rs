//! DASP — Depth-Adaptive Superpixels (Weikersdorfer, Gossow, Beetz, ICPR 2012), written from
//! the paper: superpixels of a constant *metric* radius, so their pixel size follows depth
//! (r_px = R·f/z), seeded by error diffusion of a depth- and tilt-dependent density, grown by
//! local iterative clustering over colour, 3-D position and normals.

use crate::image::{DepthMap, ImageError, Intrinsics, RgbImage};
use crate::linalg::{cross3, dot3, normalize3, sum_f64};
use crate::superpixels::{compute_stats, enforce_connectivity, Seed, Superpixels, UNLABELLED};
use serde::{Deserialize, Serialize};

/// DASP parameters. Defaults are the paper's and its reference implementation's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DaspParams {
    /// Superpixel radius R in metres (paper: 0.018–0.025; 0.025 here). With `target_count` set,
    /// R only fixes the relative density and the effective radius is rescaled.
    pub radius_m: f32,
    /// Rescale the density to give about this many superpixels (makes DASP independent of a
    /// global depth scale, needed for monocular depth). `None`: the paper's pure metric radius.
    pub target_count: Option<usize>,
    /// Local clustering iterations (paper: 5).
    pub iterations: usize,
    /// Half-width of a cluster's search window as a multiple of its seed radius (paper's
    /// reference implementation: 3, its `LAMBDA`; 2.0 here).
    pub window_factor: f32,
    /// Row stride of the assignment in the iterations before the last: 2 (the default) assigns
    /// every other row there, and the centres are updated from those rows; 1 assigns every row
    /// in every iteration, as the reference implementation does. The last iteration always
    /// assigns every row. With `window_factor` 3 and stride 1 DASP does the reference's work.
    pub early_row_stride: usize,
    /// Weight c of the 3-D distance against appearance (reference implementation: 0.4).
    pub spatial_weight: f32,
    /// Share nw of the normal term within appearance (reference implementation: 0.2).
    pub normal_weight: f32,
    /// Lower bound on |n·view| in the tilt correction of the density (paper: 0.174 = cos 80°).
    pub min_tilt_cos: f32,
    /// Pieces smaller than this fraction of their seed's disc area are merged into a neighbour.
    pub min_size_frac: f32,
}

impl Default for DaspParams {
    fn default() -> Self {
        Self {
            radius_m: 0.025,
            target_count: None,
            iterations: 5,
            window_factor: 2.0,
            early_row_stride: 2,
            spatial_weight: 0.4,
            normal_weight: 0.2,
            min_tilt_cos: 0.174,
            min_size_frac: 0.25,
        }
    }
}

/// Reference median (metres) that relative depth maps are scaled to before DASP: a typical
/// indoor distance, so `radius_m` keeps its meaning on monocular depth.
pub const RELATIVE_REFERENCE_M: f32 = 2.5;

/// Per-pixel geometry DASP needs, structure-of-arrays for vectorised inner loops. Holes
/// (invalid depth) are filled from the nearest valid pixel along the row (then the column) so
/// every pixel has a 3-D point: hole pixels are thereby clustered by colour and position on the
/// surrounding surface; `depth_m` keeps the holes as 0 for statistics.
#[derive(Debug, Clone)]
pub struct PointCloud {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Measured depth per pixel (normalised; 0 = invalid).
    pub depth_m: Vec<f32>,
    /// 3-D point coordinates per pixel (camera frame, metres), holes filled.
    pub x: Vec<f32>,
    /// See `x`.
    pub y: Vec<f32>,
    /// See `x`.
    pub z: Vec<f32>,
    /// Unit normal per pixel facing the camera.
    pub nx: Vec<f32>,
    /// See `nx`.
    pub ny: Vec<f32>,
    /// See `nx`.
    pub nz: Vec<f32>,
}

/// Fills invalid values (≤ 0) from the nearest valid value along each row, then along each
/// column for rows with no valid value; `fallback` when nothing is valid.
fn fill_holes(w: usize, h: usize, d: &[f32], fallback: f32) -> Vec<f32> {
    let mut out = d.to_vec();
    let mut row_ok = vec![false; h];
    let mut dist = vec![usize::MAX; w];
    for y in 0..h {
        let row = &mut out[y * w..(y + 1) * w];
        if row.iter().fold(true, |ok, &v| ok & (v > 0.0)) {
            // No hole in this row (the common case): nothing to fill.
            row_ok[y] = w > 0;
            continue;
        }
        let mut last = f32::NAN;
        dist.iter_mut().for_each(|d| *d = usize::MAX);
        for x in 0..w {
            if row[x] > 0.0 {
                last = row[x];
                dist[x] = 0;
            } else if last.is_finite() {
                row[x] = -last; // tentative (negative marks filled)
                dist[x] = if x > 0 { dist[x - 1].saturating_add(1) } else { usize::MAX };
            }
        }
        let (mut last, mut ld) = (f32::NAN, usize::MAX);
        for x in (0..w).rev() {
            if dist[x] == 0 {
                last = row[x];
                ld = 0;
            } else {
                ld = ld.saturating_add(1);
                if last.is_finite() && ld < dist[x] {
                    row[x] = last;
                    dist[x] = ld;
                }
            }
        }
        for v in row.iter_mut() {
            *v = v.abs();
        }
        row_ok[y] = dist.iter().any(|&v| v == 0);
    }
    if row_ok.iter().all(|&ok| ok) {
        return out;
    }
    for y in 0..h {
        if row_ok[y] {
            continue;
        }
        let near = (0..h).filter(|&yy| row_ok[yy]).min_by_key(|&yy| yy.abs_diff(y));
        for x in 0..w {
            out[y * w + x] = near.map_or(fallback, |yy| out[yy * w + x]);
        }
    }
    out
}

impl PointCloud {
    /// Back-projects a normalised depth map (invalid = 0) and estimates normals from the cross
    /// product of the 3-D tangents over a ±`half_window_px` neighbourhood (clamped at borders).
    pub fn new(depth: &DepthMap, intrinsics: &Intrinsics, half_window_px: usize) -> PointCloud {
        let (w, h) = (depth.width(), depth.height());
        // `DepthMap::is_valid` without short-circuit (vectorises).
        let depth_m: Vec<f32> =
            depth.as_slice().iter().map(|&v| select((v > 0.0) & (v < f32::INFINITY), v, 0.0)).collect();
        let z = fill_holes(w, h, &depth_m, RELATIVE_REFERENCE_M);
        let (mut x3, mut y3) = (vec![0f32; w * h], vec![0f32; w * h]);
        let (ifx, ify) = (1.0 / intrinsics.fx_px, 1.0 / intrinsics.fy_px);
        let rx: Vec<f32> = (0..w).map(|xx| (xx as f32 + 0.5 - intrinsics.cx_px) * ifx).collect();
        for (yy, ((xr, yr), zr)) in x3.chunks_exact_mut(w.max(1)).zip(y3.chunks_exact_mut(w.max(1))).zip(z.chunks_exact(w.max(1))).enumerate() {
            let ry = (yy as f32 + 0.5 - intrinsics.cy_px) * ify;
            for (((xv, yv), &zv), &rxv) in xr.iter_mut().zip(yr.iter_mut()).zip(zr).zip(&rx) {
                *xv = rxv * zv;
                *yv = ry * zv;
            }
        }
        let k = half_window_px.max(1);
        let (mut nx, mut ny, mut nz) = (vec![0f32; w * h], vec![-1f32; w * h], vec![-1f32; w * h]);
        // Interior columns have their horizontal neighbours at a fixed offset ±k, so they run as
        // one vectorised span per row; the clamped border columns go pixel by pixel. Both use
        // `normal_from_tangents`, so the split does not change any value.
        let (xi0, xi1) = (k.min(w), w.saturating_sub(k).max(k.min(w)));
        for yy in 0..h {
            let (ya, yb) = (yy.saturating_sub(k), (yy + k).min(h - 1));
            let (row, up, down) = (yy * w, ya * w, yb * w);
            for xx in (0..xi0).chain(xi1..w) {
                let (xa, xb) = (xx.saturating_sub(k), (xx + k).min(w - 1));
                let (l, r, u, d, i) = (row + xa, row + xb, up + xx, down + xx, row + xx);
                let tx = [x3[r] - x3[l], y3[r] - y3[l], z[r] - z[l]];
                let ty = [x3[d] - x3[u], y3[d] - y3[u], z[d] - z[u]];
                let n = normal_from_tangents(tx, ty, [x3[i], y3[i], z[i]]);
                (nx[i], ny[i], nz[i]) = (n[0], n[1], n[2]);
            }
            if xi0 < xi1 {
                let (a, b) = (row + xi0, row + xi1);
                let m = b - a;
                let (l, r) = (a - k, a + k);
                normals_span(
                    [&x3[l..l + m], &y3[l..l + m], &z[l..l + m]],
                    [&x3[r..r + m], &y3[r..r + m], &z[r..r + m]],
                    [&x3[up + xi0..up + xi1], &y3[up + xi0..up + xi1], &z[up + xi0..up + xi1]],
                    [&x3[down + xi0..down + xi1], &y3[down + xi0..down + xi1], &z[down + xi0..down + xi1]],
                    [&x3[a..b], &y3[a..b], &z[a..b]],
                    [&mut nx[a..b], &mut ny[a..b], &mut nz[a..b]],
                );
            }
        }
        PointCloud { width: w, height: h, depth_m, x: x3, y: y3, z, nx, ny, nz }
    }

    /// The 3-D point of pixel `i`.
    pub fn point(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }
    /// The normal of pixel `i`.
    pub fn normal(&self, i: usize) -> [f32; 3] {
        [self.nx[i], self.ny[i], self.nz[i]]
    }
}

/// Unit normal facing the camera from two tangents at point `p`: the normalised cross product
/// (`[0, 0, −1]` when degenerate), flipped when it points away from the camera. Written with
/// bit selects instead of branches so that the loops calling it vectorise.
#[inline]
fn normal_from_tangents(tx: [f32; 3], ty: [f32; 3], p: [f32; 3]) -> [f32; 3] {
    let c = cross3(tx, ty);
    let len = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
    // As `normalize3`: usable when longer than 1e-12 and finite (NaN fails both tests).
    let ok = len > 1e-12 && len < f32::INFINITY;
    let n = [select(ok, c[0] / len, 0.0), select(ok, c[1] / len, 0.0), select(ok, c[2] / len, -1.0)];
    let flip = dot3(n, p) > 0.0;
    [select(flip, -n[0], n[0]), select(flip, -n[1], n[1]), select(flip, -n[2], n[2])]
}

/// `if m { a } else { b }` on the bits (vectorises on baseline SSE2).
#[inline]
fn select(m: bool, a: f32, b: f32) -> f32 {
    let mask = 0u32.wrapping_sub(m as u32);
    f32::from_bits((a.to_bits() & mask) | (b.to_bits() & !mask))
}

/// Normals of a span of interior pixels: left, right, up and down neighbours' points (`x, y, z`
/// planes, all the span's length), the pixels' own points, and the output planes.
#[inline(never)]
fn normals_span(l: [&[f32]; 3], r: [&[f32]; 3], u: [&[f32]; 3], d: [&[f32]; 3], p: [&[f32]; 3], out: [&mut [f32]; 3]) {
    let [ox, oy, oz] = out;
    let n = ox.len().min(oy.len()).min(oz.len());
    let (ox, oy, oz) = (&mut ox[..n], &mut oy[..n], &mut oz[..n]);
    let (lx, ly, lz, rx, ry, rz) = (&l[0][..n], &l[1][..n], &l[2][..n], &r[0][..n], &r[1][..n], &r[2][..n]);
    let (ux, uy, uz, dx, dy, dz) = (&u[0][..n], &u[1][..n], &u[2][..n], &d[0][..n], &d[1][..n], &d[2][..n]);
    let (px, py, pz) = (&p[0][..n], &p[1][..n], &p[2][..n]);
    for j in 0..n {
        let tx = [rx[j] - lx[j], ry[j] - ly[j], rz[j] - lz[j]];
        let ty = [dx[j] - ux[j], dy[j] - uy[j], dz[j] - uz[j]];
        let v = normal_from_tangents(tx, ty, [px[j], py[j], pz[j]]);
        (ox[j], oy[j], oz[j]) = (v[0], v[1], v[2]);
    }
}

/// Seed density per pixel (expected superpixels per pixel): ρ = (z / (R f))² / π, divided by
/// max(min_tilt_cos, |n·view|) so slanted surfaces get more seeds. Invalid pixels get the mean
/// density of the valid ones (they are clustered by colour and position). With
/// `target_count`, ρ is rescaled to sum to it. Returns the density and the effective radius R.
pub fn density(cloud: &PointCloud, intrinsics: &Intrinsics, p: &DaspParams) -> (Vec<f32>, f32) {
    let f = intrinsics.focal_px();
    let r = p.radius_m.max(1e-6);
    let n_px = cloud.depth_m.len();
    let mut rho = vec![0f32; n_px];
    let k = 1.0 / (std::f32::consts::PI * r * r * f * f);
    let min_cos = p.min_tilt_cos;
    // Branch-free over all pixels (invalid ones get 0 here and the fill below), so it vectorises.
    let (dm, x, y, z) = (&cloud.depth_m[..], &cloud.x[..n_px], &cloud.y[..n_px], &cloud.z[..n_px]);
    let (nx, ny, nz) = (&cloud.nx[..n_px], &cloud.ny[..n_px], &cloud.nz[..n_px]);
    for i in 0..n_px {
        let (px, py, pz) = (x[i], y[i], z[i]);
        let inv_len = 1.0 / (px * px + py * py + pz * pz).sqrt();
        let cos = ((nx[i] * px + ny[i] * py + nz[i] * pz) * inv_len).abs();
        let d = dm[i];
        rho[i] = select(d > 0.0, k * d * d / cos.max(min_cos), 0.0);
    }
    let n_valid = cloud.depth_m.iter().filter(|&&z| z > 0.0).count();
    let sum_valid = sum_f64(&rho);
    let fill = if n_valid > 0 {
        (sum_valid / n_valid as f64) as f32
    } else {
        // No depth at all: a uniform density giving one superpixel per (R·f/2.5 m)² disc.
        let rp = r * f / RELATIVE_REFERENCE_M;
        1.0 / (std::f32::consts::PI * rp * rp)
    };
    for (v, &d) in rho.iter_mut().zip(&cloud.depth_m) {
        *v = select(d <= 0.0, fill, *v);
    }
    let mut r_eff = r;
    if let Some(n) = p.target_count {
        let total = sum_f64(&rho);
        if total > 0.0 && n > 0 {
            let s = (n as f64 / total) as f32;
            rho.iter_mut().for_each(|v| *v *= s);
            r_eff = r / s.sqrt();
        }
    }
    (rho, r_eff)
}

/// Poisson-disk-like seeds by Floyd–Steinberg error diffusion of the density (threshold 0.5,
/// weights 7/16, 3/16, 5/16, 1/16, serpentine scan). Densities of superpixels are far below one
/// per pixel, where pixel-level diffusion needs hundreds of rows to build up error, so the
/// diffusion runs on `b × b` blocks holding about 0.35 expected seeds each (the reference
/// implementation also diffuses on a coarser level); a block that rounds to several seeds gets
/// them at the centres of its densest sub-blocks. At least one seed is returned, and at most one
/// per pixel: the density is capped at 1 (NaN counts as 0), since a superpixel cannot be smaller
/// than a pixel and very far or degenerate depth (a metric radius at 10¹⁰ m) would otherwise ask
/// for billions of seeds.
pub fn seeds_error_diffusion(width: usize, height: usize, rho: &[f32], depth_m: &[f32]) -> Vec<Seed> {
    let n_px = width * height;
    let clamped: Vec<f32> = rho[..n_px].iter().map(|&v| if v > 0.0 { v.min(1.0) } else { 0.0 }).collect();
    let total = sum_f64(&clamped);
    let mean = (total / n_px.max(1) as f64).max(1e-12);
    let b = ((0.35 / mean).sqrt().round() as usize).clamp(1, width.max(height).max(1));
    let (gw, gh) = (width.div_ceil(b), height.div_ceil(b));
    let mut mass = vec![0f32; gw * gh];
    // Block sums, each block's pixels added in raster order (no per-pixel division).
    for (y, row) in clamped.chunks_exact(width.max(1)).enumerate() {
        let cells = &mut mass[(y / b) * gw..(y / b + 1) * gw];
        for (m, chunk) in cells.iter_mut().zip(row.chunks(b)) {
            *m = chunk.iter().fold(*m, |a, &v| a + v);
        }
    }
    let seed_at = |x: usize, y: usize| {
        let i = y * width + x;
        let d = rho[i].max(1e-12);
        Seed {
            x: x as u32,
            y: y as u32,
            radius_px: (1.0 / (std::f32::consts::PI * d)).sqrt().min(width.max(height) as f32),
            depth_m: depth_m.get(i).copied().unwrap_or(0.0),
        }
    };
    let mut seeds = Vec::new();
    let mut err_cur = vec![0f32; gw + 2];
    let mut err_next = vec![0f32; gw + 2];
    for gy in 0..gh {
        let ltr = gy % 2 == 0;
        for k in 0..gw {
            let gx = if ltr { k } else { gw - 1 - k };
            let v = mass[gy * gw + gx] + err_cur[gx + 1];
            let (x0, y0) = (gx * b, gy * b);
            let (x1, y1) = ((x0 + b).min(width), (y0 + b).min(height));
            let count = if v >= 0.5 { ((v + 0.5).floor() as usize).min((x1 - x0) * (y1 - y0)) } else { 0 };
            if count > 0 {
                place_in_block(x0, y0, x1, y1, count, width, rho, |x, y| seeds.push(seed_at(x, y)));
            }
            let e = v - count as f32;
            let (fwd, back) = if ltr { (gx + 2, gx) } else { (gx, gx + 2) };
            err_cur[fwd] += e * 7.0 / 16.0;
            err_next[back] += e * 3.0 / 16.0;
            err_next[gx + 1] += e * 5.0 / 16.0;
            err_next[fwd] += e * 1.0 / 16.0;
        }
        std::mem::swap(&mut err_cur, &mut err_next);
        err_next.iter_mut().for_each(|v| *v = 0.0);
    }
    if seeds.is_empty() && n_px > 0 {
        let i = (0..n_px).max_by(|&a, &b| rho[a].total_cmp(&rho[b])).unwrap_or(0);
        seeds.push(seed_at(i % width, i / width));
    }
    seeds
}

/// Places `count` seeds in the block `[x0, x1) × [y0, y1)`: one at the density-weighted
/// centroid, or several at the centres of the densest cells of a `s × s` split.
#[allow(clippy::too_many_arguments)]
fn place_in_block(
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    count: usize,
    width: usize,
    rho: &[f32],
    mut push: impl FnMut(usize, usize),
) {
    let s = (count as f32).sqrt().ceil() as usize;
    let (bw, bh) = (x1 - x0, y1 - y0);
    let mut cells: Vec<(f32, usize, usize, usize, usize)> = Vec::with_capacity(s * s);
    for j in 0..s {
        for i in 0..s {
            let (cx0, cx1) = (x0 + bw * i / s, x0 + bw * (i + 1) / s);
            let (cy0, cy1) = (y0 + bh * j / s, y0 + bh * (j + 1) / s);
            if cx1 <= cx0 || cy1 <= cy0 {
                continue;
            }
            let m: f32 = (cy0..cy1).flat_map(|y| (cx0..cx1).map(move |x| (x, y))).map(|(x, y)| rho[y * width + x]).sum();
            cells.push((m, cx0, cy0, cx1, cy1));
        }
    }
    cells.sort_by(|a, b| b.0.total_cmp(&a.0));
    for &(m, cx0, cy0, cx1, cy1) in cells.iter().take(count) {
        // Density-weighted centroid of the cell (its centre when the mass is zero).
        let (mut sx, mut sy) = (0f64, 0f64);
        for y in cy0..cy1 {
            for x in cx0..cx1 {
                let r = rho[y * width + x] as f64;
                sx += r * x as f64;
                sy += r * y as f64;
            }
        }
        let (x, y) = if m > 0.0 {
            ((sx / m as f64).round() as usize, (sy / m as f64).round() as usize)
        } else {
            ((cx0 + cx1) / 2, (cy0 + cy1) / 2)
        };
        push(x.clamp(cx0, cx1 - 1), y.clamp(cy0, cy1 - 1));
    }
}

/// Runs DASP on an RGB-D frame. Relative depth is first scaled to a median of
/// [`RELATIVE_REFERENCE_M`]; invalid depth (0, NaN, inf) is clustered by colour and position.
pub fn dasp(
    rgb: &RgbImage,
    depth: &DepthMap,
    intrinsics: &Intrinsics,
    params: &DaspParams,
) -> Result<Superpixels, ImageError> {
    crate::image::check_same_size("depth", rgb.width(), rgb.height(), depth.width(), depth.height())?;
    let (w, h) = (rgb.width(), rgb.height());
    let depth = depth.normalised(RELATIVE_REFERENCE_M);
    // Normal window: about 0.2 × the typical seed radius, clamped to 2..8 px.
    let f = intrinsics.focal_px();
    let z_med = depth.median_valid().unwrap_or(RELATIVE_REFERENCE_M);
    let r_med = match params.target_count {
        Some(n) if n > 0 => ((w * h) as f32 / (std::f32::consts::PI * n as f32)).sqrt(),
        _ => params.radius_m * f / z_med,
    };
    let half = (0.2 * r_med).round().clamp(2.0, 8.0) as usize;
    let cloud = PointCloud::new(&depth, intrinsics, half);
    let (rho, r_eff) = density(&cloud, intrinsics, params);
    let seeds = seeds_error_diffusion(w, h, &rho, &cloud.depth_m);
    let raw = cluster(rgb, &cloud, &seeds, r_eff, params);
    let min_area = seeds
        .iter()
        .map(|s| std::f32::consts::PI * s.radius_px * s.radius_px)
        .fold(f32::INFINITY, f32::min);
    let min_size = ((min_area * params.min_size_frac) as usize).max(1);
    let labels = enforce_connectivity(w, h, &raw, min_size);
    let labels = crate::image::LabelMap::from_raw(w, h, labels)?;
    let stats = compute_stats(&labels, rgb, Some(&depth), intrinsics, &rho);
    Ok(Superpixels { labels, stats, seeds })
}

#[derive(Clone, Copy, Default)]
struct Centre {
    x: f32,
    y: f32,
    rgb: [f32; 3],
    p: [f32; 3],
    n: [f32; 3],
    radius_px: f32,
}

/// Local iterative clustering; returns a raw label per pixel (`UNLABELLED` where no window
/// reached). Distance (reference implementation's later variant):
/// `c·|Δxyz|²/R² + (1−c)·[(1−nw)·|Δrgb|² + nw·(1 − n·n′)]`, RGB in [0, 1].
fn cluster(rgb: &RgbImage, cloud: &PointCloud, seeds: &[Seed], r_eff: f32, p: &DaspParams) -> Vec<u32> {
    let (w, h) = (cloud.width, cloud.height);
    let n_px = w * h;
    let raw = rgb.as_raw();
    let chan = |c: usize| -> Vec<f32> { (0..n_px).map(|i| raw[i * 3 + c] as f32 * (1.0 / 255.0)).collect() };
    let (cr, cg, cb) = (chan(0), chan(1), chan(2));
    let mut centres: Vec<Centre> = seeds
        .iter()
        .map(|s| {
            let i = s.y as usize * w + s.x as usize;
            Centre {
                x: s.x as f32,
                y: s.y as f32,
                rgb: [cr[i], cg[i], cb[i]],
                p: cloud.point(i),
                n: cloud.normal(i),
                radius_px: s.radius_px.max(1.0),
            }
        })
        .collect();
    let c = p.spatial_weight.clamp(0.0, 1.0);
    let nw = p.normal_weight.clamp(0.0, 1.0);
    let ws = c / (r_eff * r_eff).max(1e-12);
    let wc = (1.0 - c) * (1.0 - nw);
    let wn = (1.0 - c) * nw;
    let mut label = vec![UNLABELLED; n_px];
    // Assignment runs row by row: a row's best distances live in one L1-sized buffer, and the
    // row's features stay cached while every window crossing it is applied, in centre order
    // (the same per-pixel comparisons, ties to the lower centre, as looping over centres).
    let mut dist = vec![f32::INFINITY; w];
    let iterations = p.iterations.max(1);
    let mut acc = vec![[0f32; 12]; centres.len()];
    let mut windows: Vec<Window> = Vec::with_capacity(centres.len());
    let mut row_start = vec![0u32; h + 1];
    let mut row_windows: Vec<u32> = Vec::new();
    let feat: [&[f32]; 9] = [&cloud.x, &cloud.y, &cloud.z, &cr, &cg, &cb, &cloud.nx, &cloud.ny, &cloud.nz];
    for it in 0..iterations {
        // Iterations before the last assign every `early_row_stride`-th row only (2 by default:
        // the centre updates are statistically the same from half the pixels, and clustering
        // costs 40 % less). The last iteration assigns every pixel.
        let stride = if it + 1 < iterations { p.early_row_stride.max(1) } else { 1 };
        windows.clear();
        for (k, ct) in centres.iter().enumerate() {
            let rad = (p.window_factor * ct.radius_px).max(2.0);
            let x0 = ((ct.x - rad).floor().max(0.0)) as usize;
            let x1 = (((ct.x + rad).ceil().max(0.0)) as usize).min(w - 1);
            let y0 = ((ct.y - rad).floor().max(0.0)) as usize;
            let y1 = (((ct.y + rad).ceil().max(0.0)) as usize).min(h - 1);
            if x0 > x1 || y0 > y1 {
                continue;
            }
            // d = ws·|p−c_p|² + wc·|q−c_q|² + wn·(1 − n·c_n). The pixel-only terms
            // ws·|p|² + wc·|q|² + wn are the same for every cluster, so for the arg-min it is
            // enough to compare B − u·v: one 9-term dot product per pixel and cluster.
            let v = [
                2.0 * ws * ct.p[0],
                2.0 * ws * ct.p[1],
                2.0 * ws * ct.p[2],
                2.0 * wc * ct.rgb[0],
                2.0 * wc * ct.rgb[1],
                2.0 * wc * ct.rgb[2],
                wn * ct.n[0],
                wn * ct.n[1],
                wn * ct.n[2],
            ];
            let b = ws * dot3(ct.p, ct.p) + wc * dot3(ct.rgb, ct.rgb);
            windows.push(Window { k: k as u32, x0, x1, y0, y1, v, b });
        }
        // Windows per assigned row (compressed rows, centre order within a row).
        row_start.iter_mut().for_each(|v| *v = 0);
        for win in &windows {
            for y in (win.y0..=win.y1).filter(|y| y % stride == 0) {
                row_start[y + 1] += 1;
            }
        }
        for y in 0..h {
            row_start[y + 1] += row_start[y];
        }
        row_windows.clear();
        row_windows.resize(row_start[h] as usize, 0);
        let mut fill: Vec<u32> = row_start[..h].to_vec();
        for (j, win) in windows.iter().enumerate() {
            for y in (win.y0..=win.y1).filter(|y| y % stride == 0) {
                row_windows[fill[y] as usize] = j as u32;
                fill[y] += 1;
            }
        }
        for y in (0..h).step_by(stride) {
            let list = &row_windows[row_start[y] as usize..row_start[y + 1] as usize];
            if list.is_empty() {
                continue;
            }
            dist.iter_mut().for_each(|d| *d = f32::INFINITY);
            let (frow, lrow) = (y * w, &mut label[y * w..(y + 1) * w]);
            for &j in list {
                let win = &windows[j as usize];
                let (a, b) = (win.x0, win.x1 + 1);
                let f = feat.map(|v| &v[frow + a..frow + b]);
                argmin_span(&win.v, win.b, win.k, f, &mut dist[a..b], &mut lrow[a..b]);
            }
        }
        if it + 1 == iterations {
            break;
        }
        // Update: mean image position, colour, 3-D point and normal (renormalised). Each run of
        // one label accumulates into a local copy (same order of additions as pixel by pixel).
        acc.iter_mut().for_each(|a| *a = [0.0; 12]);
        for y in (0..h).step_by(stride) {
            let row = &label[y * w..(y + 1) * w];
            let mut x0 = 0;
            while x0 < w {
                let l = row[x0];
                let mut x1 = x0 + 1;
                while x1 < w && row[x1] == l {
                    x1 += 1;
                }
                if l != UNLABELLED {
                    let mut a = acc[l as usize];
                    for x in x0..x1 {
                        let i = y * w + x;
                        a[0] += 1.0;
                        a[1] += x as f32;
                        a[2] += y as f32;
                        a[3] += cr[i];
                        a[4] += cg[i];
                        a[5] += cb[i];
                        a[6] += cloud.x[i];
                        a[7] += cloud.y[i];
                        a[8] += cloud.z[i];
                        a[9] += cloud.nx[i];
                        a[10] += cloud.ny[i];
                        a[11] += cloud.nz[i];
                    }
                    acc[l as usize] = a;
                }
                x0 = x1;
            }
        }
        for (ct, a) in centres.iter_mut().zip(&acc) {
            if a[0] == 0.0 {
                continue;
            }
            let inv = 1.0 / a[0];
            ct.x = a[1] * inv;
            ct.y = a[2] * inv;
            ct.rgb = [a[3] * inv, a[4] * inv, a[5] * inv];
            ct.p = [a[6] * inv, a[7] * inv, a[8] * inv];
            ct.n = normalize3([a[9], a[10], a[11]], [0.0, 0.0, -1.0]);
        }
    }
    label
}

/// One cluster's search window in one iteration: centre index, pixel bounds (inclusive) and
/// the arg-min form of its distance, `b − v·(x, y, z, r, g, b, nx, ny, nz)`.
struct Window {
    k: u32,
    x0: usize,
    x1: usize,
    y0: usize,
    y1: usize,
    v: [f32; 9],
    b: f32,
}

/// Applies one window to a span of a row: where `b − v·f` beats `dist`, stores it and labels
/// the pixel `k`. A separate function so the mutable spans are known not to alias the features
/// and the loop vectorises.
#[inline(never)]
fn argmin_span(v: &[f32; 9], b: f32, k: u32, f: [&[f32]; 9], dist: &mut [f32], label: &mut [u32]) {
    let n = dist.len().min(label.len());
    let v = *v;
    let (dd, ll) = (&mut dist[..n], &mut label[..n]);
    let (f0, f1, f2, f3, f4) = (&f[0][..n], &f[1][..n], &f[2][..n], &f[3][..n], &f[4][..n]);
    let (f5, f6, f7, f8) = (&f[5][..n], &f[6][..n], &f[7][..n], &f[8][..n]);
    for j in 0..n {
        let dot = v[0] * f0[j]
            + v[1] * f1[j]
            + v[2] * f2[j]
            + v[3] * f3[j]
            + v[4] * f4[j]
            + v[5] * f5[j]
            + v[6] * f6[j]
            + v[7] * f7[j]
            + v[8] * f8[j];
        let d = b - dot;
        // Branch-free select (the cost model vectorises this form, not an `if`).
        let m = 0u32.wrapping_sub((d < dd[j]) as u32);
        dd[j] = f32::from_bits((d.to_bits() & m) | (dd[j].to_bits() & !m));
        ll[j] = (k & m) | (ll[j] & !m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::DepthScale;
    use crate::rng::Rng;
    use proptest::prelude::*;

    fn textured(w: usize, h: usize, seed: u64) -> RgbImage {
        let mut r = Rng::new(seed);
        let data = (0..w * h * 3).map(|_| 100 + r.below(40) as u8).collect();
        RgbImage::from_raw(w, h, data).unwrap()
    }

    /// Every pixel labelled, labels compact, each label one 4-connected region.
    fn assert_valid(sp: &Superpixels) {
        let (w, h) = (sp.labels.width(), sp.labels.height());
        let n = sp.len();
        assert!(n >= 1);
        assert!(sp.labels.as_slice().iter().all(|&l| (l as usize) < n));
        let total: u32 = sp.stats.iter().map(|s| s.pixel_count).sum();
        assert_eq!(total as usize, w * h);
        assert!(sp.stats.iter().all(|s| s.pixel_count > 0));
        let again = enforce_connectivity(w, h, sp.labels.as_slice(), 0);
        assert_eq!(again.iter().max().map_or(0, |&m| m as usize + 1), n, "a label is split");
    }

    #[test]
    fn farther_surfaces_get_smaller_superpixels() {
        // Left half a wall at 1 m, right half at 3 m: pixel radius should scale ~1/z.
        let (w, h) = (160, 120);
        let depth: Vec<f32> = (0..w * h).map(|i| if i % w < w / 2 { 1.0 } else { 3.0 }).collect();
        let d = DepthMap::from_raw(w, h, depth, DepthScale::Metric).unwrap();
        let k = Intrinsics::kinect_like(w, h);
        let p = DaspParams { radius_m: 0.05, ..Default::default() };
        let sp = dasp(&textured(w, h, 1), &d, &k, &p).unwrap();
        assert_valid(&sp);
        let mean = |near: bool| {
            let v: Vec<f32> = sp
                .stats
                .iter()
                .filter(|s| (s.centroid_px[0] < (w / 2) as f32 - 8.0) == near && (s.centroid_px[0] - w as f32 / 2.0).abs() > 8.0)
                .map(|s| s.pixel_count as f32)
                .collect();
            v.iter().sum::<f32>() / v.len().max(1) as f32
        };
        let ratio = mean(true) / mean(false);
        assert!(ratio > 4.0 && ratio < 20.0, "near/far area ratio {ratio} (expected about 9)");
    }

    #[test]
    fn count_is_near_the_target() {
        let (w, h) = (200, 150);
        let depth: Vec<f32> = (0..w * h).map(|i| 1.0 + (i / w) as f32 * 0.02).collect();
        let d = DepthMap::from_raw(w, h, depth, DepthScale::Metric).unwrap();
        for target in [50, 200, 600] {
            let p = DaspParams { target_count: Some(target), ..Default::default() };
            let sp = dasp(&textured(w, h, 2), &d, &Intrinsics::kinect_like(w, h), &p).unwrap();
            assert_valid(&sp);
            let n = sp.len() as f32;
            assert!((n / target as f32 - 1.0).abs() < 0.25, "{n} superpixels for target {target}");
            assert!((sp.seeds.len() as f32 / target as f32 - 1.0).abs() < 0.1);
        }
    }

    #[test]
    fn relative_depth_is_scale_free() {
        let (w, h) = (120, 90);
        let depth: Vec<f32> = (0..w * h).map(|i| 0.8 + ((i % w) as f32 * 0.01) + ((i / w) as f32 * 0.03)).collect();
        let rgb = textured(w, h, 3);
        let k = Intrinsics::default_for(w, h);
        let p = DaspParams { target_count: Some(100), ..Default::default() };
        let base = DepthMap::from_raw(w, h, depth.clone(), DepthScale::Relative).unwrap();
        let a = dasp(&rgb, &base, &k, &p).unwrap();
        for c in [0.25f32, 8.0, 1024.0] {
            let scaled =
                DepthMap::from_raw(w, h, depth.iter().map(|v| v * c).collect(), DepthScale::Relative).unwrap();
            let b = dasp(&rgb, &scaled, &k, &p).unwrap();
            assert_eq!(a.labels, b.labels, "scale {c} changed the superpixels");
        }
    }

    #[test]
    fn constant_depth_behaves_like_slic() {
        // Uniform density: seeds on a near-regular lattice, sizes about equal, like SLIC.
        let (w, h) = (160, 120);
        let d = DepthMap::filled(w, h, 2.0, DepthScale::Metric);
        let p = DaspParams { target_count: Some(120), ..Default::default() };
        let img = RgbImage::from_raw(w, h, (0..w * h * 3).map(|i| (60 + (i / 3) % w / 2 + (i / 3 / w) / 3) as u8).collect()).unwrap();
        let sp = dasp(&img, &d, &Intrinsics::kinect_like(w, h), &p).unwrap();
        let s = crate::slic::slic(&img, None, &Intrinsics::kinect_like(w, h), &crate::slic::SlicParams { target_count: 120, ..Default::default() }).unwrap();
        let cv = |v: &Superpixels| {
            let a: Vec<f32> = v.stats.iter().map(|s| s.pixel_count as f32).collect();
            let m = a.iter().sum::<f32>() / a.len() as f32;
            (a.iter().map(|x| (x - m).powi(2)).sum::<f32>() / a.len() as f32).sqrt() / m
        };
        assert!(cv(&sp) < 0.5, "DASP size spread {}", cv(&sp));
        assert!((sp.len() as f32 / s.len() as f32 - 1.0).abs() < 0.3, "dasp {} vs slic {}", sp.len(), s.len());
    }

    #[test]
    fn invalid_depth_never_panics() {
        let (w, h) = (64, 48);
        let rgb = textured(w, h, 5);
        let k = Intrinsics::default_for(w, h);
        let mut r = Rng::new(9);
        let cases: Vec<Vec<f32>> = vec![
            vec![0.0; w * h],
            vec![f32::NAN; w * h],
            vec![f32::INFINITY; w * h],
            vec![3.0; w * h],
            (0..w * h).map(|_| if r.f32() < 0.5 { f32::NAN } else { 1.0 + r.f32() }).collect(),
            (0..w * h).map(|i| if i / w < h / 2 { 0.0 } else { -1.0 }).collect(),
        ];
        for depth in cases {
            for scale in [DepthScale::Metric, DepthScale::Relative] {
                let d = DepthMap::from_raw(w, h, depth.clone(), scale).unwrap();
                for target in [None, Some(40)] {
                    let sp = dasp(&rgb, &d, &k, &DaspParams { target_count: target, ..Default::default() }).unwrap();
                    assert_valid(&sp);
                }
            }
        }
    }

    #[test]
    fn the_references_work_gives_valid_superpixels_near_the_default() {
        // Window 3 radii, every row in every iteration (the reference's work), and a zero
        // stride (taken as 1): full coverage, connected labels, about the same count.
        let (w, h) = (160, 120);
        let depth: Vec<f32> = (0..w * h).map(|i| if i % w < w / 2 { 1.0 } else { 2.5 }).collect();
        let d = DepthMap::from_raw(w, h, depth, DepthScale::Metric).unwrap();
        let (rgb, k) = (textured(w, h, 11), Intrinsics::kinect_like(w, h));
        let base = DaspParams { target_count: Some(150), ..Default::default() };
        let a = dasp(&rgb, &d, &k, &base).unwrap();
        for (wf, stride) in [(3.0, 1), (2.0, 0), (3.0, 2)] {
            let b = dasp(&rgb, &d, &k, &DaspParams { window_factor: wf, early_row_stride: stride, ..base }).unwrap();
            assert_valid(&b);
            assert_eq!(b.seeds.len(), a.seeds.len(), "the work does not change the seeds");
            assert!((b.len() as f32 / a.len() as f32 - 1.0).abs() < 0.2, "{} against {}", b.len(), a.len());
        }
        let one = DaspParams { early_row_stride: 1, ..base };
        let zero = DaspParams { early_row_stride: 0, ..base };
        assert_eq!(dasp(&rgb, &d, &k, &one).unwrap().labels, dasp(&rgb, &d, &k, &zero).unwrap().labels);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let d = DepthMap::filled(4, 4, 1.0, DepthScale::Metric);
        assert!(dasp(&textured(5, 4, 0), &d, &Intrinsics::default_for(5, 4), &DaspParams::default()).is_err());
    }

    #[test]
    fn deepest_query_orders_by_depth() {
        let (w, h) = (80, 60);
        let depth: Vec<f32> = (0..w * h).map(|i| 1.0 + (i % w) as f32 * 0.05).collect();
        let d = DepthMap::from_raw(w, h, depth, DepthScale::Metric).unwrap();
        let sp = dasp(&textured(w, h, 6), &d, &Intrinsics::default_for(w, h), &DaspParams { target_count: Some(40), ..Default::default() }).unwrap();
        let deep = sp.deepest(5);
        assert_eq!(deep.len(), 5);
        assert!(deep.windows(2).all(|p| sp.stats[p[0]].mean_depth_m >= sp.stats[p[1]].mean_depth_m));
        assert!(sp.stats[deep[0]].centroid_px[0] > w as f32 * 0.7);
        let seeds = sp.deepest_seeds(3);
        assert!(seeds.windows(2).all(|p| p[0].depth_m >= p[1].depth_m));
    }

    #[test]
    fn plane_normals_are_recovered() {
        // A floor-like plane y = 0.5 m below the camera (camera frame y down): normal (0, -1, 0).
        let (w, h) = (80, 60);
        let k = Intrinsics::default_for(w, h);
        let mut depth = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let ray_y = (y as f32 + 0.5 - k.cy_px) / k.fy_px;
                depth[y * w + x] = if ray_y > 0.05 { 0.5 / ray_y } else { 10.0 };
            }
        }
        let d = DepthMap::from_raw(w, h, depth, DepthScale::Metric).unwrap();
        let sp = dasp(&textured(w, h, 7), &d, &k, &DaspParams { target_count: Some(30), ..Default::default() }).unwrap();
        let low: Vec<_> = sp.stats.iter().filter(|s| s.centroid_px[1] > h as f32 * 0.8).collect();
        assert!(!low.is_empty());
        for s in low {
            assert!(s.normal[1] < -0.98, "normal {:?}", s.normal);
            assert!((s.centroid_m[1] - 0.5).abs() < 0.02);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(40))]
        #[test]
        fn any_size_is_fully_labelled_and_connected(w in 1usize..40, h in 1usize..40, seed in 0u64..1000, target in 1usize..60) {
            let mut r = Rng::new(seed);
            let depth: Vec<f32> = (0..w * h).map(|_| if r.f32() < 0.1 { 0.0 } else { 0.5 + 4.0 * r.f32() }).collect();
            let d = DepthMap::from_raw(w, h, depth, DepthScale::Metric).unwrap();
            let sp = dasp(&textured(w, h, seed), &d, &Intrinsics::default_for(w, h), &DaspParams { target_count: Some(target), ..Default::default() }).unwrap();
            assert_valid(&sp);
        }
    }
}
