//! Superpixel quality against a ground-truth segmentation: boundary recall (with a pixel
//! tolerance) and undersegmentation error (Neubert & Protzel, 2012), both as pooled counts so
//! that a set of frames can be scored as one; plus the ground-truth regions of a class map
//! with unlabelled pixels ([`regions_from_classes`]).
//!
//! Boundaries are one-sided, one pixel thick, the same rule as [`LabelMap::boundaries`]: a pixel
//! is on a boundary when its right or lower neighbour has another label. Ground-truth pixels
//! labelled [`IGNORED`] are not counted anywhere: they are not boundary pixels, they do not make
//! their neighbours boundary pixels, and they are left out of the undersegmentation sums.

use std::collections::HashMap;
use std::ops::Add;

use crate::image::{check_same_size, ImageError, LabelMap};

/// Ground-truth label of a pixel that is not scored (unlabelled).
pub const IGNORED: u32 = u32::MAX;

/// Boundary recall counts: ground-truth boundary pixels, and those with a superpixel boundary
/// pixel within the tolerance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BoundaryRecall {
    /// Ground-truth boundary pixels with a superpixel boundary pixel within the tolerance.
    pub hits: u64,
    /// Ground-truth boundary pixels.
    pub total: u64,
}

impl BoundaryRecall {
    /// `hits / total`; 1 when there is no ground-truth boundary (nothing to recall).
    pub fn recall(&self) -> f64 {
        if self.total == 0 {
            1.0
        } else {
            self.hits as f64 / self.total as f64
        }
    }
}

/// Pooled counts of two frames.
impl Add for BoundaryRecall {
    type Output = BoundaryRecall;
    fn add(self, o: BoundaryRecall) -> BoundaryRecall {
        BoundaryRecall { hits: self.hits + o.hits, total: self.total + o.total }
    }
}

/// Undersegmentation error counts: the leaked pixels `Σ_S Σ_G min(|S∩G|, |S∖G|)` over
/// superpixels S and ground-truth regions G that overlap, and the counted (not ignored) pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Undersegmentation {
    /// Leaked pixels, `Σ_S Σ_G min(|S∩G|, |S∖G|)`.
    pub leaked: u64,
    /// Counted ground-truth pixels (not [`IGNORED`]).
    pub counted: u64,
}

impl Undersegmentation {
    /// `leaked / counted` (Neubert & Protzel's corrected undersegmentation error, 0 is best);
    /// 0 when nothing is counted.
    pub fn error(&self) -> f64 {
        if self.counted == 0 {
            0.0
        } else {
            self.leaked as f64 / self.counted as f64
        }
    }
}

/// Pooled counts of two frames.
impl Add for Undersegmentation {
    type Output = Undersegmentation;
    fn add(self, o: Undersegmentation) -> Undersegmentation {
        Undersegmentation { leaked: self.leaked + o.leaked, counted: self.counted + o.counted }
    }
}

/// One-sided boundary pixels of `labels` (right or lower neighbour differs), where neither of
/// the two pixels compared carries `skip`.
fn boundary_pixels(w: usize, h: usize, labels: &[u32], skip: Option<u32>) -> Vec<bool> {
    let counted = |l: u32| skip != Some(l);
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let l = labels[i];
            if !counted(l) {
                continue;
            }
            let right = x + 1 < w && counted(labels[i + 1]) && labels[i + 1] != l;
            let down = y + 1 < h && counted(labels[i + w]) && labels[i + w] != l;
            out[i] = right || down;
        }
    }
    out
}

/// Dilates a binary map by a `(2r+1) × (2r+1)` square (Chebyshev distance ≤ r), separably.
fn dilate(w: usize, h: usize, m: &[bool], r: usize) -> Vec<bool> {
    if r == 0 {
        return m.to_vec();
    }
    let mut rows = vec![false; w * h];
    for y in 0..h {
        // Last set column seen at or left of x, then a right-to-left pass for the other side.
        let row = &m[y * w..(y + 1) * w];
        let out = &mut rows[y * w..(y + 1) * w];
        let mut last: Option<usize> = None;
        for x in 0..w {
            if row[x] {
                last = Some(x);
            }
            out[x] = last.is_some_and(|l| x - l <= r);
        }
        let mut next: Option<usize> = None;
        for x in (0..w).rev() {
            if row[x] {
                next = Some(x);
            }
            out[x] |= next.is_some_and(|n| n - x <= r);
        }
    }
    let mut out = vec![false; w * h];
    for x in 0..w {
        let mut last: Option<usize> = None;
        for y in 0..h {
            if rows[y * w + x] {
                last = Some(y);
            }
            out[y * w + x] = last.is_some_and(|l| y - l <= r);
        }
        let mut next: Option<usize> = None;
        for y in (0..h).rev() {
            if rows[y * w + x] {
                next = Some(y);
            }
            out[y * w + x] |= next.is_some_and(|n| n - y <= r);
        }
    }
    out
}

/// Boundary recall of the superpixels `sp` against the ground-truth regions `gt`: the share of
/// ground-truth boundary pixels with a superpixel boundary pixel within `tolerance_px`
/// (Chebyshev distance; 2 is the usual choice at 640×480). Both maps must have the same size.
pub fn boundary_recall(sp: &LabelMap, gt: &LabelMap, tolerance_px: usize) -> Result<BoundaryRecall, ImageError> {
    let (w, h) = (sp.width(), sp.height());
    check_same_size("ground-truth regions", w, h, gt.width(), gt.height())?;
    let gt_b = boundary_pixels(w, h, gt.as_slice(), Some(IGNORED));
    let sp_b = dilate(w, h, &boundary_pixels(w, h, sp.as_slice(), None), tolerance_px);
    let (mut hits, mut total) = (0u64, 0u64);
    for (&g, &s) in gt_b.iter().zip(&sp_b) {
        total += g as u64;
        hits += (g && s) as u64;
    }
    Ok(BoundaryRecall { hits, total })
}

/// Undersegmentation error of the superpixels `sp` against the ground-truth regions `gt`
/// (Neubert & Protzel's form, which does not punish a superpixel for a few stray pixels the
/// way the original `Σ |S| over overlapping S` does): every superpixel S that overlaps a region
/// G leaks `min(|S∩G|, |S∖G|)` pixels. Pixels whose ground truth is [`IGNORED`] are left out
/// of every count. Both maps must have the same size.
pub fn undersegmentation_error(sp: &LabelMap, gt: &LabelMap) -> Result<Undersegmentation, ImageError> {
    check_same_size("ground-truth regions", sp.width(), sp.height(), gt.width(), gt.height())?;
    let mut overlap: HashMap<(u32, u32), u64> = HashMap::new();
    let mut size: HashMap<u32, u64> = HashMap::new();
    let mut counted = 0u64;
    for (&s, &g) in sp.as_slice().iter().zip(gt.as_slice()) {
        if g == IGNORED {
            continue;
        }
        counted += 1;
        *overlap.entry((s, g)).or_insert(0) += 1;
        *size.entry(s).or_insert(0) += 1;
    }
    let leaked = overlap
        .iter()
        .map(|(&(s, _), &n)| {
            let total = size.get(&s).copied().unwrap_or(n);
            n.min(total - n)
        })
        .sum();
    Ok(Undersegmentation { leaked, counted })
}

/// Ground-truth regions from a class map: the 4-connected components of each class, numbered
/// `0..n` in raster order of their first pixel. Pixels of class `unlabelled` are first given to
/// the region of a labelled 4-neighbour, `grow_px` rounds of one-pixel growth (ties to the
/// smaller class value), so that thin unlabelled seams between annotated objects become one
/// boundary between the two regions; those still unlabelled after that are [`IGNORED`].
pub fn regions_from_classes(classes: &LabelMap, unlabelled: u32, grow_px: usize) -> LabelMap {
    let (w, h) = (classes.width(), classes.height());
    let mut cls = classes.as_slice().to_vec();
    for _ in 0..grow_px {
        let prev = cls.clone();
        let mut changed = false;
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if prev[i] != unlabelled {
                    continue;
                }
                let nbrs = [
                    (x > 0).then(|| prev[i - 1]),
                    (x + 1 < w).then(|| prev[i + 1]),
                    (y > 0).then(|| prev[i - w]),
                    (y + 1 < h).then(|| prev[i + w]),
                ];
                if let Some(c) = nbrs.iter().flatten().copied().filter(|&c| c != unlabelled).min() {
                    cls[i] = c;
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    let mut out = vec![IGNORED; w * h];
    let mut next = 0u32;
    let mut stack = Vec::new();
    for start in 0..w * h {
        if cls[start] == unlabelled || out[start] != IGNORED {
            continue;
        }
        let c = cls[start];
        out[start] = next;
        stack.push(start);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let nbrs = [
                (x > 0).then(|| i - 1),
                (x + 1 < w).then(|| i + 1),
                (y > 0).then(|| i - w),
                (y + 1 < h).then(|| i + w),
            ];
            for j in nbrs.into_iter().flatten() {
                if cls[j] == c && out[j] == IGNORED {
                    out[j] = next;
                    stack.push(j);
                }
            }
        }
        next += 1;
    }
    // Same size as `classes`, which is a valid map: this cannot fail.
    LabelMap::from_raw(w, h, out).unwrap_or_else(|_| classes.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn map(w: usize, h: usize, f: impl Fn(usize, usize) -> u32) -> LabelMap {
        LabelMap::from_raw(w, h, (0..w * h).map(|i| f(i % w, i / w)).collect()).unwrap()
    }

    #[test]
    fn identical_segmentations_recall_everything_and_leak_nothing() {
        let gt = map(20, 10, |x, y| (x / 7 + 3 * (y / 4)) as u32);
        let br = boundary_recall(&gt, &gt, 0).unwrap();
        assert!(br.total > 0);
        assert_eq!(br.hits, br.total);
        assert_eq!(undersegmentation_error(&gt, &gt).unwrap(), Undersegmentation { leaked: 0, counted: 200 });
    }

    #[test]
    fn a_shifted_boundary_is_recalled_only_within_the_tolerance() {
        // Ground truth: a vertical boundary between columns 9 and 10 (boundary pixels at x = 9,
        // 10 rows). Superpixels: the same boundary moved 3 columns right (boundary at x = 12).
        let gt = map(30, 10, |x, _| (x >= 10) as u32);
        let sp = map(30, 10, |x, _| (x >= 13) as u32);
        for (tol, want) in [(0, 0), (1, 0), (2, 0), (3, 10), (5, 10)] {
            let br = boundary_recall(&sp, &gt, tol).unwrap();
            assert_eq!((br.hits, br.total), (want, 10), "tolerance {tol}");
        }
    }

    #[test]
    fn undersegmentation_counts_the_smaller_side_of_each_straddling_superpixel() {
        // Ground truth: columns 0..10 and 10..30 of 10 rows. Superpixel 0: columns 0..13 (30
        // pixels across the boundary, 100 inside region 0); superpixel 1: the rest, inside
        // region 1. Superpixel 0 leaks min(100, 30) against region 0 and min(30, 100) against
        // region 1 (the published form counts a two-region superpixel's smaller part twice).
        let gt = map(30, 10, |x, _| (x >= 10) as u32);
        let sp = map(30, 10, |x, _| (x >= 13) as u32);
        assert_eq!(undersegmentation_error(&sp, &gt).unwrap(), Undersegmentation { leaked: 60, counted: 300 });
        // One superpixel over everything: min(100, 200) + min(200, 100) = 200.
        let one = map(30, 10, |_, _| 0);
        assert_eq!(undersegmentation_error(&one, &gt).unwrap().leaked, 200);
        assert_eq!(boundary_recall(&one, &gt, 2).unwrap().hits, 0);
    }

    #[test]
    fn ignored_pixels_are_not_counted() {
        // Column 10 unlabelled between two regions: no ground-truth boundary touches it, and the
        // straddling superpixel's pixels there do not count.
        let gt = map(21, 4, |x, _| match x {
            10 => IGNORED,
            x if x < 10 => 0,
            _ => 1,
        });
        let sp = map(21, 4, |_, _| 7);
        assert_eq!(boundary_recall(&sp, &gt, 2).unwrap().total, 0);
        assert_eq!(boundary_recall(&sp, &gt, 2).unwrap().recall(), 1.0);
        // 40 counted pixels in each region: min(40, 40) twice.
        assert_eq!(undersegmentation_error(&sp, &gt).unwrap(), Undersegmentation { leaked: 80, counted: 80 });
    }

    #[test]
    fn regions_close_thin_unlabelled_seams_and_split_disconnected_classes() {
        // Class 1 left, class 2 right, a 2-pixel unlabelled seam (columns 4, 5) between them,
        // and a 4-pixel unlabelled block in the far corner; class 1 again at columns 8..10.
        let u = 9;
        let classes = map(10, 6, |x, y| match (x, y) {
            (4 | 5, _) => u,
            (0 | 1, 0 | 1) => u,
            (8.., _) => 1,
            (x, _) if x < 4 => 1,
            _ => 2,
        });
        let r = regions_from_classes(&classes, u, 1);
        // Seam closed in one step: column 4 joins the left region, column 5 the right one.
        assert_eq!(r.get(4, 3), r.get(3, 3));
        assert_eq!(r.get(5, 3), r.get(6, 3));
        assert_ne!(r.get(3, 3), r.get(6, 3));
        // The corner block's inner pixel (0, 0) is two steps from any label: still ignored.
        assert_eq!(r.get(0, 0), IGNORED);
        assert_ne!(r.get(1, 0), IGNORED);
        // Class 1 at columns 8..10 is its own region, not the left one.
        assert_ne!(r.get(9, 3), r.get(2, 3));
        let ids: std::collections::BTreeSet<u32> = r.as_slice().iter().copied().filter(|&v| v != IGNORED).collect();
        assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec![0, 1, 2]);
        // No growth: the seam stays ignored.
        assert_eq!(regions_from_classes(&classes, u, 0).get(4, 3), IGNORED);
    }

    #[test]
    fn sizes_must_match() {
        let a = map(4, 4, |_, _| 0);
        let b = map(5, 4, |_, _| 0);
        assert!(boundary_recall(&a, &b, 2).is_err());
        assert!(undersegmentation_error(&a, &b).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn metric_bounds_and_monotonicity(w in 1usize..24, h in 1usize..24, seed in 0u64..1000, tol in 0usize..4) {
            let mut r = crate::rng::Rng::new(seed);
            let gt: Vec<u32> = (0..w * h).map(|_| if r.below(8) == 0 { IGNORED } else { r.below(3) as u32 }).collect();
            let sp: Vec<u32> = (0..w * h).map(|_| r.below(5) as u32).collect();
            let (gt, sp) = (LabelMap::from_raw(w, h, gt).unwrap(), LabelMap::from_raw(w, h, sp).unwrap());
            let br = boundary_recall(&sp, &gt, tol).unwrap();
            let wider = boundary_recall(&sp, &gt, tol + 1).unwrap();
            prop_assert!(br.hits <= br.total);
            prop_assert_eq!(br.total, wider.total);
            prop_assert!(wider.hits >= br.hits);
            let ue = undersegmentation_error(&sp, &gt).unwrap();
            // Each superpixel leaks at most its counted size (min(a, n−a) summed over its regions).
            prop_assert!(ue.leaked <= ue.counted);
            prop_assert_eq!(ue.counted, gt.as_slice().iter().filter(|&&g| g != IGNORED).count() as u64);
            // One superpixel per pixel: every boundary recalled exactly, nothing leaked.
            let fine = LabelMap::from_raw(w, h, (0..(w * h) as u32).collect()).unwrap();
            let bf = boundary_recall(&fine, &gt, 0).unwrap();
            prop_assert_eq!(bf.hits, bf.total);
            prop_assert_eq!(undersegmentation_error(&fine, &gt).unwrap().leaked, 0);
        }
    }
}
