//! Binary free-space mask post-processing: superpixel snapping, morphological opening and
//! closing, speck removal, anchoring to the robot's position and hole filling.
//!
//! Everything is iterative (explicit stacks, no recursion) so masks of millions of pixels are
//! safe, and every function accepts any size, including `0×0`, `1×1`, `1×N` and `N×1`.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::image::{check_same_size, ImageError, LabelMap, Mask};

/// Pixel adjacency used for connected components. Serialised as the number `4` or `8`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(try_from = "u8", into = "u8")]
pub enum Connectivity {
    /// Edge neighbours only.
    Four,
    /// Edge and corner neighbours.
    #[default]
    Eight,
}

impl Connectivity {
    /// The complementary adjacency (8 ↔ 4). Background regions are traced with the dual of the
    /// foreground's so that a closed foreground ring always encloses a separate hole.
    pub fn dual(self) -> Self {
        match self {
            Connectivity::Four => Connectivity::Eight,
            Connectivity::Eight => Connectivity::Four,
        }
    }
}

impl TryFrom<u8> for Connectivity {
    type Error = String;
    fn try_from(v: u8) -> Result<Self, Self::Error> {
        match v {
            4 => Ok(Connectivity::Four),
            8 => Ok(Connectivity::Eight),
            other => Err(format!("connectivity must be 4 or 8, got {other}")),
        }
    }
}

impl From<Connectivity> for u8 {
    fn from(c: Connectivity) -> u8 {
        match c {
            Connectivity::Four => 4,
            Connectivity::Eight => 8,
        }
    }
}

/// Which connected components of the free-space mask survive [`keep_anchored`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Anchor {
    /// Components touching the bottom image row, where the robot stands: floor the robot
    /// cannot reach without crossing an obstacle is not free space for it.
    #[default]
    Bottom,
    /// The component containing pixel `(x, y)`; none when the pixel is outside the image or
    /// not free.
    Seed {
        /// Column of the seed pixel.
        x: usize,
        /// Row of the seed pixel.
        y: usize,
    },
    /// Every component (no anchoring).
    All,
}

/// Shape of the structuring element used by [`open`], [`close`], [`dilate`] and [`erode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StructuringElement {
    /// Pixels with `dx² + dy² ≤ r²`: isotropic, like a round robot footprint.
    #[default]
    Disc,
    /// Pixels with `max(|dx|, |dy|) ≤ r`: the `(2r+1)²` square.
    Square,
}

/// Parameters of [`postprocess`]. Missing fields take their defaults when deserialised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PostprocessParams {
    /// Which components to keep. Default [`Anchor::Bottom`]: the robot stands at the bottom of
    /// the image, so only floor connected to it is usable.
    pub keep: Anchor,
    /// Adjacency of free-space pixels. Default 8, so floor joined through a diagonal (common on
    /// thin gaps between furniture legs) stays one region; holes use the dual (4).
    pub connectivity: Connectivity,
    /// Components with an area below this fraction of the image are removed. Default `0.001`
    /// (≈300 px at 640×480): smaller blobs are noise, not floor the robot can use. `≤ 0` keeps
    /// everything.
    pub min_area_frac: f64,
    /// Fill holes: non-free regions enclosed by free space and not touching the image border.
    /// Default `true`: small enclosed gaps are usually reflections or texture, not obstacles.
    pub fill_holes: bool,
    /// Only holes with an area strictly below this fraction of the image are filled; larger ones
    /// are real obstacles (a table, a box) and stay. Default `0.02` (≈6100 px at 640×480).
    /// `≥ 1` fills every hole, `≤ 0` none.
    pub max_hole_area_frac: f64,
    /// Radius of the morphological opening (removes free-space protrusions thinner than
    /// `2r+1`). Default `0` = off: opening can cut narrow but real passages.
    pub open_radius_px: u32,
    /// Radius of the morphological closing (bridges non-free gaps thinner than `2r+1`).
    /// Default `0` = off: closing can bridge thin real obstacles such as chair legs.
    pub close_radius_px: u32,
    /// Structuring element of the opening and closing. Default [`StructuringElement::Disc`]:
    /// isotropic, so results do not depend on image orientation.
    pub structuring: StructuringElement,
    /// Snap the mask to superpixels first (needs `labels` in [`postprocess`]; skipped when none
    /// are given). Default `false`: the clustering stage already labels whole superpixels.
    pub snap_to_superpixels: bool,
    /// A superpixel becomes free when at least this fraction of its pixels is free. Default
    /// `0.5` (majority, ties free).
    pub snap_threshold: f64,
}

impl Default for PostprocessParams {
    fn default() -> Self {
        Self {
            keep: Anchor::Bottom,
            connectivity: Connectivity::Eight,
            min_area_frac: 0.001,
            fill_holes: true,
            max_hole_area_frac: 0.02,
            open_radius_px: 0,
            close_radius_px: 0,
            structuring: StructuringElement::Disc,
            snap_to_superpixels: false,
            snap_threshold: 0.5,
        }
    }
}

/// Applies the enabled steps in this order: [`snap_to_labels`] (pixel noise → superpixel
/// units), [`open`], [`close`], [`remove_specks`], [`keep_anchored`], [`fill_holes`]. The
/// component steps come last so the output has their guarantees: every component is anchored
/// and large enough, and no small hole remains (filling only grows anchored components).
///
/// `labels`, when given, must have the mask's size, even if snapping is off.
pub fn postprocess(
    mask: &Mask,
    labels: Option<&LabelMap>,
    p: &PostprocessParams,
) -> Result<Mask, ImageError> {
    if let Some(l) = labels {
        check_same_size("labels", mask.width(), mask.height(), l.width(), l.height())?;
    }
    let mut m = match labels {
        Some(l) if p.snap_to_superpixels => snap_to_labels(mask, l, p.snap_threshold)?,
        _ => mask.clone(),
    };
    if p.open_radius_px > 0 {
        m = open(&m, p.open_radius_px, p.structuring);
    }
    if p.close_radius_px > 0 {
        m = close(&m, p.close_radius_px, p.structuring);
    }
    m = remove_specks(&m, p.min_area_frac, p.connectivity);
    m = keep_anchored(&m, p.keep, p.connectivity);
    if p.fill_holes {
        m = fill_holes(&m, p.max_hole_area_frac, p.connectivity);
    }
    Ok(m)
}

// ---------------------------------------------------------------------------------------------
// Connected components

/// Connected components of a mask's `true` pixels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Components {
    width: usize,
    height: usize,
    labels: Vec<u32>,
    sizes: Vec<usize>,
}

impl Components {
    /// Label of pixels outside every component (`false` pixels).
    pub const NONE: u32 = u32::MAX;

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row-major component index per pixel (`0..len()`, numbered in raster order of each
    /// component's first pixel), or [`Self::NONE`].
    pub fn labels(&self) -> &[u32] {
        &self.labels
    }
    /// Pixel count of each component, indexed by label.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }
    /// Number of components.
    pub fn len(&self) -> usize {
        self.sizes.len()
    }
    /// True when the mask has no `true` pixel.
    pub fn is_empty(&self) -> bool {
        self.sizes.is_empty()
    }
    /// The component at `(x, y)`; `None` for background or out-of-bounds pixels.
    pub fn label_at(&self, x: usize, y: usize) -> Option<u32> {
        if x >= self.width || y >= self.height {
            return None;
        }
        self.labels
            .get(y * self.width + x)
            .copied()
            .filter(|&l| l != Self::NONE)
    }
    /// A mask of the pixels whose component has `keep[label] == true` (missing entries: false).
    pub fn select(&self, keep: &[bool]) -> Mask {
        let data: Vec<bool> = self
            .labels
            .iter()
            .map(|&l| l != Self::NONE && keep.get(l as usize).copied().unwrap_or(false))
            .collect();
        mask_from(self.width, self.height, data)
    }
}

/// Labels the connected components of `mask`'s `true` pixels under `conn`.
pub fn connected_components(mask: &Mask, conn: Connectivity) -> Components {
    let (w, h) = (mask.width(), mask.height());
    let (labels, sizes) = label_value(mask.as_slice(), w, h, true, conn);
    Components {
        width: w,
        height: h,
        labels,
        sizes,
    }
}

/// Labels the components of pixels equal to `value` with an explicit-stack flood fill.
fn label_value(
    data: &[bool],
    w: usize,
    h: usize,
    value: bool,
    conn: Connectivity,
) -> (Vec<u32>, Vec<usize>) {
    const NONE: u32 = Components::NONE;
    let n = data.len().min(w.saturating_mul(h));
    let mut labels = vec![NONE; data.len()];
    let mut sizes: Vec<usize> = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    let diag = conn == Connectivity::Eight;
    for start in 0..n {
        if data[start] != value || labels[start] != NONE {
            continue;
        }
        // More than u32::MAX - 1 components would need a mask of many gigapixels; clamp
        // rather than panic.
        let id = u32::try_from(sizes.len()).unwrap_or(NONE - 1).min(NONE - 1);
        labels[start] = id;
        stack.push(start);
        let mut size = 0usize;
        while let Some(i) = stack.pop() {
            size += 1;
            let (x, y) = (i % w, i / w);
            let x0 = x.saturating_sub(1);
            let x1 = (x + 1).min(w - 1);
            let y0 = y.saturating_sub(1);
            let y1 = (y + 1).min(h - 1);
            for ny in y0..=y1 {
                for nx in x0..=x1 {
                    if !diag && nx != x && ny != y {
                        continue;
                    }
                    let j = ny * w + nx;
                    if data[j] == value && labels[j] == NONE {
                        labels[j] = id;
                        stack.push(j);
                    }
                }
            }
        }
        if (id as usize) < sizes.len() {
            sizes[id as usize] += size;
        } else {
            sizes.push(size);
        }
    }
    (labels, sizes)
}

fn mask_from(w: usize, h: usize, data: Vec<bool>) -> Mask {
    // `data` always has w * h entries here; fall back to an all-false mask rather than panic.
    Mask::from_raw(w, h, data).unwrap_or_else(|_| Mask::new(w, h))
}

// ---------------------------------------------------------------------------------------------
// Component filters

/// Keeps the components selected by `anchor` (see [`Anchor`]); the result is a subset of
/// `mask` and applying it twice changes nothing.
pub fn keep_anchored(mask: &Mask, anchor: Anchor, conn: Connectivity) -> Mask {
    let (w, h) = (mask.width(), mask.height());
    match anchor {
        Anchor::All => mask.clone(),
        Anchor::Bottom => {
            if w == 0 || h == 0 {
                return mask.clone();
            }
            let c = connected_components(mask, conn);
            let mut keep = vec![false; c.len()];
            for &l in &c.labels[(h - 1) * w..h * w] {
                if l != Components::NONE {
                    keep[l as usize] = true;
                }
            }
            c.select(&keep)
        }
        Anchor::Seed { x, y } => {
            if x >= w || y >= h || !mask.get(x, y) {
                return Mask::new(w, h);
            }
            let c = connected_components(mask, conn);
            let mut keep = vec![false; c.len()];
            if let Some(l) = c.label_at(x, y) {
                keep[l as usize] = true;
            }
            c.select(&keep)
        }
    }
}

/// Removes components whose area is below `min_area_frac` of the image area (specks).
/// `min_area_frac ≤ 0` (or NaN) keeps everything; the result is a subset of `mask`.
pub fn remove_specks(mask: &Mask, min_area_frac: f64, conn: Connectivity) -> Mask {
    let thr = min_area_frac * mask.as_slice().len() as f64;
    if thr.is_nan() || thr <= 0.0 {
        return mask.clone();
    }
    let c = connected_components(mask, conn);
    let keep: Vec<bool> = c.sizes.iter().map(|&s| s as f64 >= thr).collect();
    c.select(&keep)
}

/// Fills holes: non-free regions that do not touch the image border and whose area is strictly
/// below `max_hole_area_frac` of the image area (`≥ 1` fills all holes). Holes are traced with
/// `conn.dual()` (`conn` is the foreground's adjacency). The result is a superset of `mask`.
pub fn fill_holes(mask: &Mask, max_hole_area_frac: f64, conn: Connectivity) -> Mask {
    let (w, h) = (mask.width(), mask.height());
    let thr = max_hole_area_frac * mask.as_slice().len() as f64;
    if w == 0 || h == 0 || thr.is_nan() || thr <= 0.0 {
        return mask.clone();
    }
    let (labels, sizes) = label_value(mask.as_slice(), w, h, false, conn.dual());
    let mut fill: Vec<bool> = sizes.iter().map(|&s| (s as f64) < thr).collect();
    let mut unmark = |i: usize| {
        let l = labels[i];
        if l != Components::NONE {
            fill[l as usize] = false;
        }
    };
    for x in 0..w {
        unmark(x);
        unmark((h - 1) * w + x);
    }
    for y in 0..h {
        unmark(y * w);
        unmark(y * w + w - 1);
    }
    let data: Vec<bool> = mask
        .as_slice()
        .iter()
        .zip(&labels)
        .map(|(&v, &l)| v || (l != Components::NONE && fill[l as usize]))
        .collect();
    mask_from(w, h, data)
}

// ---------------------------------------------------------------------------------------------
// Morphology

/// Dilation: a pixel becomes free when the structuring element of radius `radius_px` centred on
/// it meets a free pixel. Outside the image counts as not free. Cost `O(W·H·min(H, 2r+1))`.
pub fn dilate(mask: &Mask, radius_px: u32, se: StructuringElement) -> Mask {
    if radius_px == 0 {
        return mask.clone();
    }
    let data = dilate_value(
        mask.as_slice(),
        mask.width(),
        mask.height(),
        radius_px,
        se,
        true,
    );
    mask_from(mask.width(), mask.height(), data)
}

/// Erosion: a pixel stays free when every in-image pixel of the structuring element centred on
/// it is free. Outside the image counts as free, so free space touching the border (the floor
/// at the bottom row) is not eaten away; this makes erosion the exact adjoint of [`dilate`].
pub fn erode(mask: &Mask, radius_px: u32, se: StructuringElement) -> Mask {
    if radius_px == 0 {
        return mask.clone();
    }
    let mut data = dilate_value(
        mask.as_slice(),
        mask.width(),
        mask.height(),
        radius_px,
        se,
        false,
    );
    data.iter_mut().for_each(|v| *v = !*v);
    mask_from(mask.width(), mask.height(), data)
}

/// Opening (erode then dilate): removes free regions and protrusions the structuring element
/// does not fit in. The result is a subset of `mask`; `radius_px = 0` is the identity.
pub fn open(mask: &Mask, radius_px: u32, se: StructuringElement) -> Mask {
    dilate(&erode(mask, radius_px, se), radius_px, se)
}

/// Closing (dilate then erode): bridges non-free gaps and holes narrower than the structuring
/// element. The result is a superset of `mask`; `radius_px = 0` is the identity.
pub fn close(mask: &Mask, radius_px: u32, se: StructuringElement) -> Mask {
    erode(&dilate(mask, radius_px, se), radius_px, se)
}

/// Dilates the set of pixels equal to `value`: per row, the horizontal distance to the nearest
/// set pixel is computed once; a pixel is reached when some row `dy` away holds a set pixel
/// within the element's half-width at `dy`.
fn dilate_value(
    data: &[bool],
    w: usize,
    h: usize,
    radius_px: u32,
    se: StructuringElement,
    value: bool,
) -> Vec<bool> {
    let n = w.saturating_mul(h);
    if n == 0 || data.len() != n {
        return vec![false; data.len()];
    }
    // A radius beyond w + h (≥ the diagonal) reaches every pixel from any pixel.
    let r = (radius_px as usize).min(w + h);
    let cap = u32::try_from(r).unwrap_or(u32::MAX).saturating_add(1);

    // Horizontal distance to the nearest set pixel in the same row, capped at r + 1.
    let mut dist = vec![cap; n];
    for (row, drow) in data.chunks_exact(w).zip(dist.chunks_exact_mut(w)) {
        let mut d = cap;
        for (&v, o) in row.iter().zip(drow.iter_mut()) {
            d = if v == value {
                0
            } else {
                d.saturating_add(1).min(cap)
            };
            *o = d;
        }
        d = cap;
        for (&v, o) in row.iter().zip(drow.iter_mut()).rev() {
            d = if v == value {
                0
            } else {
                d.saturating_add(1).min(cap)
            };
            *o = (*o).min(d);
        }
    }

    // Half-width of the element at each vertical offset that lies inside the image.
    let max_dy = r.min(h - 1);
    let half: Vec<u32> = (0..=max_dy)
        .map(|dy| match se {
            StructuringElement::Square => r as u64,
            StructuringElement::Disc => isqrt((r as u64).pow(2) - (dy as u64).pow(2)),
        })
        .map(|hw| u32::try_from(hw).unwrap_or(u32::MAX))
        .collect();

    let mut out = vec![false; n];
    for (y, orow) in out.chunks_exact_mut(w).enumerate() {
        let y0 = y.saturating_sub(r);
        let y1 = (y + r).min(h - 1);
        for yy in y0..=y1 {
            let lim = half[y.abs_diff(yy)];
            let drow = &dist[yy * w..(yy + 1) * w];
            for (o, &d) in orow.iter_mut().zip(drow) {
                *o |= d <= lim;
            }
        }
    }
    out
}

/// Integer square root, `floor(sqrt(v))`.
fn isqrt(v: u64) -> u64 {
    let mut s = (v as f64).sqrt() as u64;
    while s.checked_mul(s).is_none_or(|sq| sq > v) {
        s -= 1;
    }
    while (s + 1).checked_mul(s + 1).is_some_and(|sq| sq <= v) {
        s += 1;
    }
    s
}

// ---------------------------------------------------------------------------------------------
// Superpixel snapping

/// Majority snapping: every pixel of a superpixel becomes free when at least `threshold` of the
/// superpixel's pixels are free, and not free otherwise (`threshold = 0.5`: ties free; `≤ 0`:
/// everything free; `> 1` or NaN: nothing free). Errors when the sizes differ.
pub fn snap_to_labels(mask: &Mask, labels: &LabelMap, threshold: f64) -> Result<Mask, ImageError> {
    check_same_size(
        "labels",
        mask.width(),
        mask.height(),
        labels.width(),
        labels.height(),
    )?;
    let m = mask.as_slice();
    let l = labels.as_slice();
    let decide = |free: u64, total: u64| free as f64 >= threshold * total as f64;
    let max_label = l.iter().copied().max().map_or(0, |v| v as usize);
    let data: Vec<bool> = if max_label < l.len() {
        // Dense labels (the usual `0..n` case): count in flat arrays.
        let mut free = vec![0u64; max_label + 1];
        let mut total = vec![0u64; max_label + 1];
        for (&v, &lab) in m.iter().zip(l) {
            total[lab as usize] += 1;
            free[lab as usize] += v as u64;
        }
        let on: Vec<bool> = free
            .iter()
            .zip(&total)
            .map(|(&f, &t)| decide(f, t))
            .collect();
        l.iter().map(|&lab| on[lab as usize]).collect()
    } else {
        // Sparse, large label values: count in a map instead of allocating `max_label` slots.
        let mut counts: HashMap<u32, (u64, u64)> = HashMap::new();
        for (&v, &lab) in m.iter().zip(l) {
            let e = counts.entry(lab).or_insert((0, 0));
            e.0 += v as u64;
            e.1 += 1;
        }
        l.iter()
            .map(|lab| counts.get(lab).is_some_and(|&(f, t)| decide(f, t)))
            .collect()
    };
    Ok(mask_from(mask.width(), mask.height(), data))
}

/// Resizes a mask to `w × h` by bilinear interpolation of its 0/1 values (pixel centres map to
/// pixel centres) and a 0.5 threshold: boundaries stay smooth when a working-resolution mask is
/// brought back to a larger photo, where nearest-neighbour would give staircases of the working
/// pixel size. Same-size input is returned unchanged; an empty mask or target gives an empty mask.
pub fn resize_mask_bilinear(m: &Mask, w: usize, h: usize) -> Mask {
    let (sw, sh) = (m.width(), m.height());
    if (sw, sh) == (w, h) {
        return m.clone();
    }
    if sw == 0 || sh == 0 || w == 0 || h == 0 {
        return Mask::new(w, h);
    }
    // Per axis: the two source indices and the weight of the second.
    let taps = |dst: usize, src: usize| -> Vec<(usize, usize, f32)> {
        let scale = src as f32 / dst as f32;
        (0..dst)
            .map(|d| {
                let x = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (x.floor() as usize).min(src - 1);
                let i1 = (i0 + 1).min(src - 1);
                (i0, i1, x - i0 as f32)
            })
            .collect()
    };
    let (xs, ys) = (taps(w, sw), taps(h, sh));
    let src = m.as_slice();
    let v = |x: usize, y: usize| if src[y * sw + x] { 1.0f32 } else { 0.0 };
    let mut out = Vec::with_capacity(w * h);
    for &(y0, y1, fy) in &ys {
        for &(x0, x1, fx) in &xs {
            let top = v(x0, y0) * (1.0 - fx) + v(x1, y0) * fx;
            let bot = v(x0, y1) * (1.0 - fx) + v(x1, y1) * fx;
            out.push(top * (1.0 - fy) + bot * fy >= 0.5);
        }
    }
    Mask::from_raw(w, h, out).unwrap_or_else(|_| Mask::new(w, h))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Builds a mask from rows of `#` (free) and `.` (not free).
    fn m(rows: &[&str]) -> Mask {
        let h = rows.len();
        let w = rows.first().map_or(0, |r| r.len());
        let data = rows
            .iter()
            .flat_map(|r| r.chars().map(|c| c == '#'))
            .collect();
        Mask::from_raw(w, h, data).unwrap()
    }

    fn subset(a: &Mask, b: &Mask) -> bool {
        a.as_slice()
            .iter()
            .zip(b.as_slice())
            .all(|(&x, &y)| !x || y)
    }

    /// Brute-force dilation for checking the fast implementation.
    fn dilate_ref(mask: &Mask, r: u32, se: StructuringElement) -> Mask {
        let (w, h) = (mask.width() as i64, mask.height() as i64);
        let r = r as i64;
        let mut out = Mask::new(mask.width(), mask.height());
        for y in 0..h {
            for x in 0..w {
                let mut hit = false;
                for yy in (y - r).max(0)..=(y + r).min(h - 1) {
                    for xx in (x - r).max(0)..=(x + r).min(w - 1) {
                        let (dx, dy) = (xx - x, yy - y);
                        let inside = match se {
                            StructuringElement::Square => true,
                            StructuringElement::Disc => dx * dx + dy * dy <= r * r,
                        };
                        hit |= inside && mask.get(xx as usize, yy as usize);
                    }
                }
                out.set(x as usize, y as usize, hit);
            }
        }
        out
    }

    #[test]
    fn bottom_anchor_drops_floating_blob_keeps_bottom_one() {
        let mask = m(&[
            "##......", //
            "##......", "........", "....###.", "....###.", "....###.",
        ]);
        let out = keep_anchored(&mask, Anchor::Bottom, Connectivity::Eight);
        assert!(!out.get(0, 0) && !out.get(1, 1));
        assert!(out.get(4, 3) && out.get(6, 5));
        assert_eq!(out.count(), 9);
    }

    #[test]
    fn diagonal_link_depends_on_connectivity() {
        let mask = m(&["#..", ".#.", "..#"]);
        assert_eq!(
            keep_anchored(&mask, Anchor::Bottom, Connectivity::Eight).count(),
            3
        );
        assert_eq!(
            keep_anchored(&mask, Anchor::Bottom, Connectivity::Four).count(),
            1
        );
        assert_eq!(connected_components(&mask, Connectivity::Four).len(), 3);
        assert_eq!(
            connected_components(&mask, Connectivity::Eight).sizes(),
            &[3]
        );
    }

    #[test]
    fn seed_anchor_keeps_only_its_component() {
        let mask = m(&["##..#", "##..#", "....#"]);
        let out = keep_anchored(&mask, Anchor::Seed { x: 1, y: 0 }, Connectivity::Eight);
        assert_eq!(out, m(&["##...", "##...", "....."]));
        // Seed on background or outside the image: nothing survives.
        assert_eq!(
            keep_anchored(&mask, Anchor::Seed { x: 2, y: 0 }, Connectivity::Eight).count(),
            0
        );
        assert_eq!(
            keep_anchored(&mask, Anchor::Seed { x: 9, y: 0 }, Connectivity::Eight).count(),
            0
        );
        assert_eq!(keep_anchored(&mask, Anchor::All, Connectivity::Eight), mask);
    }

    #[test]
    fn components_report_labels_and_sizes() {
        let mask = m(&["#.#", "#..", "..#"]);
        let c = connected_components(&mask, Connectivity::Four);
        assert_eq!(c.sizes(), &[2, 1, 1]);
        assert_eq!(c.label_at(0, 1), Some(0));
        assert_eq!(c.label_at(2, 0), Some(1));
        assert_eq!(c.label_at(1, 1), None);
        assert_eq!(c.label_at(5, 5), None);
        assert_eq!(c.labels()[1], Components::NONE);
    }

    #[test]
    fn holes_filled_only_below_area_bound() {
        // 10x10 = 100 px: a 1-px hole and a 9-px hole; border-touching gap is never a hole.
        let mask = m(&[
            "##########",
            "#.########",
            "##########",
            "#...######",
            "#...######",
            "#...######",
            "##########",
            "..########",
            "##########",
            "##########",
        ]);
        let small = fill_holes(&mask, 0.05, Connectivity::Eight);
        assert!(small.get(1, 1), "1-px hole filled");
        assert!(!small.get(2, 4), "9-px hole is an obstacle");
        assert!(!small.get(0, 7), "border gap stays");
        let all = fill_holes(&mask, 1.0, Connectivity::Eight);
        assert!(all.get(1, 1) && all.get(2, 4) && !all.get(0, 7));
        // Strictly below: a 9-px hole is not filled at exactly 9 px.
        assert!(!fill_holes(&mask, 0.09, Connectivity::Eight).get(2, 4));
        assert!(fill_holes(&mask, 0.091, Connectivity::Eight).get(2, 4));
        assert_eq!(fill_holes(&mask, 0.0, Connectivity::Eight), mask);
    }

    #[test]
    fn hole_leaking_through_a_diagonal_is_still_a_hole_for_8_connected_floor() {
        // The centre pixel touches the outside only diagonally: with an 8-connected ring it is
        // enclosed (background is 4-connected).
        let mask = m(&[".#...", "#.#..", ".#...", "....."]);
        assert!(fill_holes(&mask, 1.0, Connectivity::Eight).get(1, 1));
        assert!(!fill_holes(&mask, 1.0, Connectivity::Four).get(1, 1));
    }

    #[test]
    fn specks_removed() {
        let mut mask = Mask::new(40, 25); // 1000 px; threshold 0.005 -> 5 px
        for y in 20..25 {
            for x in 0..40 {
                mask.set(x, y, true);
            }
        }
        mask.set(5, 5, true);
        for x in 10..14 {
            mask.set(x, 8, true); // 4 px
        }
        for x in 20..25 {
            mask.set(x, 8, true); // 5 px: kept
        }
        let out = remove_specks(&mask, 0.005, Connectivity::Eight);
        assert!(!out.get(5, 5) && !out.get(11, 8));
        assert!(out.get(22, 8) && out.get(0, 24));
        assert_eq!(remove_specks(&mask, 0.0, Connectivity::Eight), mask);
    }

    #[test]
    fn open_removes_thin_line_close_bridges_gap() {
        let mut mask = Mask::new(20, 12);
        for y in 6..12 {
            for x in 0..20 {
                mask.set(x, y, true);
            }
        }
        for x in 0..20 {
            mask.set(x, 2, true); // 1-px line
        }
        for se in [StructuringElement::Disc, StructuringElement::Square] {
            let o = open(&mask, 1, se);
            assert!((0..20).all(|x| !o.get(x, 2)), "{se:?}");
            assert!(o.get(10, 8) && o.get(0, 11) && o.get(19, 6), "{se:?}");
        }

        let mut gap = mask.clone();
        gap.set(10, 2, false); // 1-px gap in the 1-px line
        gap.set(10, 8, false); // 1-px hole in the floor
        for y in 6..12 {
            gap.set(15, y, false); // a 1-px wide gap column splitting the floor
        }
        for se in [StructuringElement::Disc, StructuringElement::Square] {
            let c = close(&gap, 1, se);
            assert!(c.get(10, 8), "{se:?}");
            assert!((7..12).all(|y| c.get(15, y)), "{se:?}");
            let floor = keep_anchored(&c, Anchor::Seed { x: 0, y: 11 }, Connectivity::Four);
            assert!(floor.get(19, 11), "{se:?}: the two halves are joined");
        }
        // The square also bridges the line's gap; the radius-1 disc (a plus) cannot, because
        // the gap's diagonal neighbours are not free.
        let c = close(&gap, 1, StructuringElement::Square);
        assert!(c.get(10, 2) && c.get(15, 6));
        assert!(!close(&gap, 1, StructuringElement::Disc).get(10, 2));
    }

    #[test]
    fn border_free_space_survives_opening() {
        let full = m(&["###", "###"]);
        assert_eq!(open(&full, 3, StructuringElement::Disc), full);
        assert_eq!(erode(&full, 5, StructuringElement::Square), full);
        let empty = Mask::new(3, 2);
        assert_eq!(close(&empty, 3, StructuringElement::Disc), empty);
    }

    #[test]
    fn snapping_takes_the_majority() {
        let labels = LabelMap::from_raw(4, 2, vec![0, 0, 1, 1, 0, 0, 2, 2]).unwrap();
        let mask = m(&["#.#.", "##.."]);
        // Label 0: 3/4 free -> free; label 1: 1/2 -> free (tie); label 2: 0/2 -> not.
        let out = snap_to_labels(&mask, &labels, 0.5).unwrap();
        assert_eq!(out, m(&["####", "##.."]));
        let strict = snap_to_labels(&mask, &labels, 0.6).unwrap();
        assert_eq!(strict, m(&["##..", "##.."]));
        // Sparse huge labels take the map path and agree.
        let sparse = LabelMap::from_raw(4, 2, vec![7, 7, u32::MAX, u32::MAX, 7, 7, 9, 9]).unwrap();
        assert_eq!(snap_to_labels(&mask, &sparse, 0.5).unwrap(), out);
    }

    #[test]
    fn label_size_mismatch_is_an_error() {
        let labels = LabelMap::from_raw(2, 2, vec![0; 4]).unwrap();
        let mask = Mask::new(3, 2);
        assert!(matches!(
            snap_to_labels(&mask, &labels, 0.5),
            Err(ImageError::SizeMismatch { .. })
        ));
        let p = PostprocessParams::default();
        assert!(matches!(
            postprocess(&mask, Some(&labels), &p),
            Err(ImageError::SizeMismatch { .. })
        ));
    }

    #[test]
    fn pipeline_cleans_a_noisy_floor() {
        let (w, h) = (64, 48);
        let mut mask = Mask::new(w, h);
        for y in 24..h {
            for x in 0..w {
                mask.set(x, y, true);
            }
        }
        mask.set(30, 35, false); // small hole
        mask.set(5, 5, true); // floating speck
        for y in 2..12 {
            for x in 40..60 {
                mask.set(x, y, true); // floating large blob
            }
        }
        for y in 30..40 {
            for x in 10..25 {
                mask.set(x, y, false); // real obstacle: 150 px > 2% of 3072
            }
        }
        let out = postprocess(&mask, None, &PostprocessParams::default()).unwrap();
        assert!(out.get(30, 35));
        assert!(!out.get(5, 5) && !out.get(50, 5));
        assert!(!out.get(15, 35));
        assert!(out.get(0, h - 1));
        // Snapping with labels: one label per row, rows 0..24 mostly not free.
        let labels =
            LabelMap::from_raw(w, h, (0..w * h).map(|i| (i / w) as u32).collect()).unwrap();
        let p = PostprocessParams {
            snap_to_superpixels: true,
            ..Default::default()
        };
        let snapped = postprocess(&mask, Some(&labels), &p).unwrap();
        assert!(!snapped.get(5, 5));
    }

    #[test]
    fn degenerate_sizes_do_not_panic() {
        let p = PostprocessParams {
            open_radius_px: 3,
            close_radius_px: 4,
            keep: Anchor::Seed { x: 0, y: 0 },
            ..Default::default()
        };
        for (w, h) in [(0, 0), (0, 3), (3, 0), (1, 1), (1, 7), (7, 1)] {
            for fill in [false, true] {
                let mask =
                    Mask::from_raw(w, h, vec![fill; w * h]).unwrap_or_else(|_| Mask::new(w, h));
                let out = postprocess(&mask, None, &p).unwrap();
                assert_eq!((out.width(), out.height()), (w, h));
                let _ = postprocess(&mask, None, &PostprocessParams::default()).unwrap();
                let _ = open(&mask, u32::MAX, StructuringElement::Disc);
                let _ = close(&mask, u32::MAX, StructuringElement::Square);
            }
        }
        let full = Mask::from_raw(1, 1, vec![true]).unwrap();
        assert_eq!(
            postprocess(&full, None, &PostprocessParams::default()).unwrap(),
            full
        );
    }

    #[test]
    fn isqrt_is_exact() {
        for v in 0..2000u64 {
            let s = isqrt(v);
            assert!(s * s <= v && (s + 1) * (s + 1) > v);
        }
        assert_eq!(isqrt(u64::MAX), u32::MAX as u64);
    }

    #[test]
    fn connectivity_converts_from_numbers() {
        assert_eq!(Connectivity::try_from(4u8), Ok(Connectivity::Four));
        assert!(Connectivity::try_from(6u8).is_err());
        assert_eq!(u8::from(Connectivity::Eight), 8);
        assert_eq!(Connectivity::Eight.dual(), Connectivity::Four);
    }

    fn any_mask() -> impl Strategy<Value = Mask> {
        (1usize..14, 1usize..14).prop_flat_map(|(w, h)| {
            proptest::collection::vec(any::<bool>(), w * h)
                .prop_map(move |d| Mask::from_raw(w, h, d).unwrap())
        })
    }

    fn any_conn() -> impl Strategy<Value = Connectivity> {
        prop_oneof![Just(Connectivity::Four), Just(Connectivity::Eight)]
    }

    fn any_se() -> impl Strategy<Value = StructuringElement> {
        prop_oneof![
            Just(StructuringElement::Disc),
            Just(StructuringElement::Square)
        ]
    }

    proptest! {
        #[test]
        fn filters_shrink(mask in any_mask(), conn in any_conn(), frac in 0.0f64..0.3,
                          sx in 0usize..14, sy in 0usize..14) {
            for a in [Anchor::Bottom, Anchor::All, Anchor::Seed { x: sx, y: sy }] {
                let k = keep_anchored(&mask, a, conn);
                prop_assert!(subset(&k, &mask));
                prop_assert_eq!(keep_anchored(&k, a, conn), k.clone(), "idempotent {:?}", a);
            }
            prop_assert!(subset(&remove_specks(&mask, frac, conn), &mask));
        }

        #[test]
        fn fill_and_close_grow(mask in any_mask(), conn in any_conn(), frac in 0.0f64..1.5,
                               r in 0u32..4, se in any_se()) {
            let f = fill_holes(&mask, frac, conn);
            prop_assert!(subset(&mask, &f));
            prop_assert_eq!(fill_holes(&f, frac, conn), f);
            prop_assert!(subset(&mask, &close(&mask, r, se)));
            let o = open(&mask, r, se);
            prop_assert!(subset(&o, &mask));
            prop_assert_eq!(open(&o, r, se), o, "opening is idempotent");
        }

        #[test]
        fn fast_dilation_matches_brute_force(mask in any_mask(), r in 0u32..6, se in any_se()) {
            prop_assert_eq!(dilate(&mask, r, se), dilate_ref(&mask, r, se));
            prop_assert_eq!(erode(&mask, r, se), dilate_ref(&mask.not(), r, se).not());
        }

        #[test]
        fn pipeline_never_panics(mask in any_mask(), conn in any_conn(), o in 0u32..3, c in 0u32..3,
                                 holes in any::<bool>(), snap in any::<bool>()) {
            let (w, h) = (mask.width(), mask.height());
            let labels = LabelMap::from_raw(w, h, (0..w * h).map(|i| (i % 5) as u32).collect()).unwrap();
            let p = PostprocessParams {
                connectivity: conn, open_radius_px: o, close_radius_px: c, fill_holes: holes,
                snap_to_superpixels: snap, min_area_frac: 0.05, ..Default::default()
            };
            let out = postprocess(&mask, Some(&labels), &p).unwrap();
            prop_assert_eq!((out.width(), out.height()), (w, h));
            // Every surviving component touches the bottom row.
            let comps = connected_components(&out, conn);
            for l in 0..comps.len() as u32 {
                prop_assert!(comps.labels()[(h - 1) * w..].contains(&l));
            }
        }
    }

    #[test]
    fn bilinear_mask_resize_keeps_regions_and_smooths_steps() {
        // A diagonal half-plane at 8×8 brought to 64×64.
        let mut m = Mask::new(8, 8);
        for y in 0..8 {
            for x in 0..8 {
                m.set(x, y, x + y >= 8);
            }
        }
        let big = resize_mask_bilinear(&m, 64, 64);
        assert_eq!((big.width(), big.height()), (64, 64));
        // Far corners keep their values.
        assert!(!big.get(0, 0) && big.get(63, 63));
        // The free area stays close to the source's share (28/64 of the pixels).
        let frac = big.as_slice().iter().filter(|&&v| v).count() as f64 / 4096.0;
        assert!((frac - 28.0 / 64.0).abs() < 0.02, "free share {frac}");
        // Nearest-neighbour would step in 8-pixel stairs; here consecutive rows' boundaries move
        // by at most 2 pixels.
        let edge = |y: usize| (0..64).find(|&x| big.get(x, y)).map(|x| x as i64);
        for y in 1..64 {
            if let (Some(a), Some(b)) = (edge(y - 1), edge(y)) {
                assert!((a - b).abs() <= 2, "row {y}: {a} -> {b}");
            }
        }
        // Same size: unchanged; empty target: empty.
        assert_eq!(resize_mask_bilinear(&m, 8, 8), m);
        assert_eq!(resize_mask_bilinear(&m, 0, 5).width(), 0);
        // Downscaling a constant mask stays constant.
        let mut full = Mask::new(10, 6);
        full.as_mut_slice().iter_mut().for_each(|v| *v = true);
        assert!(resize_mask_bilinear(&full, 3, 2).as_slice().iter().all(|&v| v));
    }
}
