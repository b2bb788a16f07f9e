//! Weighted k-means with a prior (Tsutsui et al., CVPR-W 2018), the priors it uses, and the
//! rules that pick the free-space cluster (Tsutsui: cluster 0; Sevastopoulos et al.: the
//! cluster with the largest depth).

use crate::align::Descriptors;
use crate::rng::Rng;
use crate::superpixels::{Members, Superpixels};
use serde::{Deserialize, Serialize};

/// Which cluster is free space.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// The cluster whose superpixels have the largest mean depth (the depth-guided paper).
    #[default]
    LargestDepth,
    /// Cluster 0, the one initialised from the prior (Tsutsui et al.).
    ClusterZero,
    /// The cluster whose superpixels have the largest mean disparity (inverse depth): the
    /// nearest one. The other reading of the depth-guided paper, whose depth network
    /// (Monodepth2) outputs disparity: its "largest depth" may mean the largest network
    /// output.
    LargestDisparity,
}

/// Weighted k-means parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct KMeansParams {
    /// Number of clusters (depth-guided paper: 5 best; Tsutsui: 4).
    pub k: usize,
    /// Iteration cap (Tsutsui's code: 1000).
    pub max_iterations: usize,
    /// Seed for spreading the low-prior superpixels over clusters 1..k−1.
    pub seed: u64,
    /// Scale each feature dimension to unit variance before clustering.
    pub standardize: bool,
}

impl Default for KMeansParams {
    fn default() -> Self {
        Self { k: 5, max_iterations: 1000, seed: 0, standardize: false }
    }
}

/// The outcome of weighted k-means.
#[derive(Debug, Clone, PartialEq)]
pub struct KMeansResult {
    /// Cluster per row, `0..k`.
    pub assignment: Vec<usize>,
    /// Row-major `k × dim` centres (in the standardised space when `standardize`).
    pub centres: Vec<f32>,
    /// Iterations run.
    pub iterations: usize,
    /// Whether assignments stopped changing before the cap.
    pub converged: bool,
}

fn median(v: &[f32]) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    let mid = s.len() / 2;
    let (_, m, _) = s.select_nth_unstable_by(mid, f32::total_cmp);
    *m
}

/// Weighted k-means with a prior `w ∈ [0, 1]` per row. Initial assignment: rows with weight
/// above the median go to cluster 0, the rest are spread at random over 1..k−1. Centre 0 is
/// the mean weighted by `w`; the other centres are weighted by `1 − w` ("repelling" weights),
/// so high-prior rows pull cluster 0 and low-prior rows pull the rest. Rows are then assigned
/// to the nearest centre until nothing changes.
pub fn weighted_kmeans(x: &Descriptors, weights: &[f32], p: &KMeansParams) -> KMeansResult {
    let n = x.len();
    let dim = x.dim;
    let k = p.k.max(1);
    let w: Vec<f32> =
        (0..n).map(|i| weights.get(i).copied().filter(|v| v.is_finite()).unwrap_or(0.0).clamp(0.0, 1.0)).collect();
    let mut data = x.data.clone();
    if p.standardize && n > 1 {
        for d in 0..dim {
            let mean = (0..n).map(|i| data[i * dim + d] as f64).sum::<f64>() / n as f64;
            let var = (0..n).map(|i| (data[i * dim + d] as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            let sd = var.sqrt().max(1e-12);
            for i in 0..n {
                data[i * dim + d] = ((data[i * dim + d] as f64 - mean) / sd) as f32;
            }
        }
    }
    let med = median(&w);
    let mut rng = Rng::new(p.seed ^ 0xC1u64);
    let mut assign: Vec<usize> =
        (0..n).map(|i| if w[i] > med || k == 1 { 0 } else { 1 + rng.below(k - 1) }).collect();
    if n > 0 && !assign.contains(&0) {
        // All weights equal the median: seed cluster 0 with the highest-weight row.
        let top = (0..n).max_by(|&a, &b| w[a].total_cmp(&w[b])).unwrap_or(0);
        assign[top] = 0;
    }
    let mut centres = vec![0f32; k * dim];
    const LANES: usize = 8;
    let mut blocks = vec![0f32; k.div_ceil(LANES) * LANES * dim];
    let mut sum = vec![0f64; k * dim];
    let mut iterations = 0;
    let mut converged = false;
    while iterations < p.max_iterations.max(1) {
        iterations += 1;
        // Update centres.
        sum.iter_mut().for_each(|v| *v = 0.0);
        let mut wsum = vec![0f64; k];
        let mut count = vec![0usize; k];
        for i in 0..n {
            let c = assign[i];
            let wi = if c == 0 { w[i] } else { 1.0 - w[i] } as f64;
            wsum[c] += wi;
            count[c] += 1;
            for (s, &v) in sum[c * dim..(c + 1) * dim].iter_mut().zip(&data[i * dim..(i + 1) * dim]) {
                *s += wi * v as f64;
            }
        }
        for c in 0..k {
            if count[c] == 0 {
                continue; // keep the previous centre
            }
            let ctr = &mut centres[c * dim..(c + 1) * dim];
            if wsum[c] > 1e-9 {
                for (o, &s) in ctr.iter_mut().zip(&sum[c * dim..(c + 1) * dim]) {
                    *o = (s / wsum[c]) as f32;
                }
            } else {
                // All weights ~0: the plain mean (summed only where needed).
                let mut plain = vec![0f64; dim];
                for i in (0..n).filter(|&i| assign[i] == c) {
                    for (s, &v) in plain.iter_mut().zip(&data[i * dim..(i + 1) * dim]) {
                        *s += v as f64;
                    }
                }
                for (o, &s) in ctr.iter_mut().zip(&plain) {
                    *o = (s / count[c] as f64) as f32;
                }
            }
        }
        // Assign. Centres are transposed to `dim × LANES` blocks so one pass over a row gives
        // its squared distance to every centre of a block: each lane still sums its terms in
        // dimension order (the same values as one centre at a time), but the lanes' additions
        // are independent and vectorise.
        for (b, block) in blocks.chunks_exact_mut((dim * LANES).max(1)).enumerate() {
            for d in 0..dim {
                for j in 0..LANES {
                    let c = b * LANES + j;
                    block[d * LANES + j] = if c < k { centres[c * dim + d] } else { 0.0 };
                }
            }
        }
        let mut changed = false;
        for i in 0..n {
            let row = &data[i * dim..(i + 1) * dim];
            let mut best = (assign[i], f32::INFINITY);
            for (b, block) in blocks.chunks_exact((dim * LANES).max(1)).enumerate() {
                let mut acc = [0f32; LANES];
                for (&a, ctr) in row.iter().zip(block.chunks_exact(LANES)) {
                    for j in 0..LANES {
                        acc[j] += (a - ctr[j]) * (a - ctr[j]);
                    }
                }
                for (j, &d) in acc.iter().enumerate() {
                    let c = b * LANES + j;
                    if c >= k || (count[c] == 0 && iterations == 1) {
                        continue;
                    }
                    if d < best.1 {
                        best = (c, d);
                    }
                }
            }
            if best.0 != assign[i] {
                assign[i] = best.0;
                changed = true;
            }
        }
        if !changed {
            converged = true;
            break;
        }
    }
    KMeansResult { assignment: assign, centres, iterations, converged }
}

/// Tsutsui's location prior: a Gaussian centred at `(center_y·H, center_x·W)` with
/// σ = `(sigma_y·H, sigma_x·W)`, averaged over each superpixel's pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LocationPrior {
    /// Vertical centre as a fraction of the height (Tsutsui: 0.75).
    pub center_y: f32,
    /// Horizontal centre as a fraction of the width (Tsutsui: 0.5).
    pub center_x: f32,
    /// Vertical σ as a fraction of the height (Tsutsui: 0.1).
    pub sigma_y: f32,
    /// Horizontal σ as a fraction of the width (Tsutsui: 0.1).
    pub sigma_x: f32,
}

impl Default for LocationPrior {
    fn default() -> Self {
        Self { center_y: 0.75, center_x: 0.5, sigma_y: 0.1, sigma_x: 0.1 }
    }
}

impl LocationPrior {
    /// The prior per superpixel, in `[0, 1]`.
    pub fn weights(&self, members: &Members, width: usize, height: usize) -> Vec<f32> {
        let (cy, cx) = (self.center_y * height as f32, self.center_x * width as f32);
        let (sy, sx) = ((self.sigma_y * height as f32).max(1e-3), (self.sigma_x * width as f32).max(1e-3));
        let gx: Vec<f32> = (0..width).map(|x| (-0.5 * ((x as f32 + 0.5 - cx) / sx).powi(2)).exp()).collect();
        let gy: Vec<f32> = (0..height).map(|y| (-0.5 * ((y as f32 + 0.5 - cy) / sy).powi(2)).exp()).collect();
        (0..members.len())
            .map(|s| {
                let px = members.of_label(s);
                let sum: f32 = px.iter().map(|&q| gy[q as usize / width] * gx[q as usize % width]).sum();
                sum / px.len().max(1) as f32
            })
            .collect()
    }
}

/// Depth prior: each superpixel's mean depth divided by the largest (deep areas hint at free
/// space, Sevastopoulos et al. Fig. 2); 0 for superpixels without depth. Scale-free.
pub fn depth_prior(sp: &Superpixels) -> Vec<f32> {
    let max = sp.stats.iter().map(|s| s.mean_depth_m).fold(0f32, f32::max);
    sp.stats.iter().map(|s| if max > 0.0 { s.mean_depth_m / max } else { 0.0 }).collect()
}

/// Disparity prior: each superpixel's inverse mean depth divided by the largest (near areas
/// weigh most: the depth prior of [`Selection::LargestDisparity`]'s reading); 0 without depth.
pub fn disparity_prior(sp: &Superpixels) -> Vec<f32> {
    let inv: Vec<f32> = sp.stats.iter().map(|s| if s.mean_depth_m > 0.0 { 1.0 / s.mean_depth_m } else { 0.0 }).collect();
    let max = inv.iter().copied().filter(|v| v.is_finite()).fold(0f32, f32::max);
    inv.iter().map(|&v| if max > 0.0 && v.is_finite() { v / max } else { 0.0 }).collect()
}

/// Picks the free-space cluster: `ClusterZero`, or the cluster with the largest
/// pixel-weighted mean depth (`LargestDepth`) or mean disparity (`LargestDisparity`) (`depth`
/// and `pixels` per row; rows without depth do not count). Returns the cluster index.
pub fn select_cluster(sel: Selection, assignment: &[usize], depth: &[f32], pixels: &[u32], k: usize) -> usize {
    match sel {
        Selection::ClusterZero => 0,
        Selection::LargestDepth | Selection::LargestDisparity => {
            let mut s = vec![0f64; k.max(1)];
            let mut n = vec![0f64; k.max(1)];
            for (i, &c) in assignment.iter().enumerate() {
                let (d, m) = (depth.get(i).copied().unwrap_or(0.0), pixels.get(i).copied().unwrap_or(1));
                if c < s.len() && d > 0.0 {
                    let v = if sel == Selection::LargestDisparity { 1.0 / d as f64 } else { d as f64 };
                    s[c] += v * m as f64;
                    n[c] += m as f64;
                }
            }
            (0..s.len())
                .filter(|&c| n[c] > 0.0)
                .max_by(|&a, &b| (s[a] / n[a]).total_cmp(&(s[b] / n[b])))
                .unwrap_or(0)
        }
    }
}

/// Concatenates per-image descriptors and weights for joint clustering; returns the pooled
/// inputs and the row offset of each image (`offsets[i]..offsets[i+1]`), to split results back.
pub fn pool(images: &[(&Descriptors, &[f32])]) -> (Descriptors, Vec<f32>, Vec<usize>) {
    let dim = images.first().map_or(0, |(d, _)| d.dim);
    let mut data = Vec::new();
    let mut w = Vec::new();
    let mut offsets = vec![0];
    for (d, wt) in images {
        if d.dim == dim {
            data.extend_from_slice(&d.data);
            w.extend((0..d.len()).map(|i| wt.get(i).copied().unwrap_or(0.0)));
        }
        offsets.push(w.len());
    }
    (Descriptors { dim, data }, w, offsets)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn blobs() -> (Descriptors, Vec<f32>) {
        // Three well-separated 2-D blobs; the high-prior rows are blob A.
        let mut data = Vec::new();
        let mut w = Vec::new();
        let mut r = crate::rng::Rng::new(5);
        for (cx, cy, wt) in [(0.0, 0.0, 0.9), (10.0, 0.0, 0.1), (0.0, 10.0, 0.2)] {
            for _ in 0..30 {
                data.extend_from_slice(&[cx + r.normal() * 0.3, cy + r.normal() * 0.3]);
                w.push(wt);
            }
        }
        (Descriptors { dim: 2, data }, w)
    }

    #[test]
    fn cluster_zero_captures_the_high_prior_blob() {
        let (x, w) = blobs();
        let r = weighted_kmeans(&x, &w, &KMeansParams { k: 3, ..Default::default() });
        assert!(r.converged);
        assert!(r.assignment[..30].iter().all(|&c| c == 0), "{:?}", &r.assignment[..30]);
        assert!(r.assignment[30..].iter().all(|&c| c != 0));
        // Blobs B and C end in different clusters.
        assert_ne!(r.assignment[30], r.assignment[60]);
    }

    #[test]
    fn largest_depth_selection() {
        let assign = [0, 1, 1, 2];
        let depth = [1.0, 5.0, 7.0, 3.0];
        assert_eq!(select_cluster(Selection::LargestDepth, &assign, &depth, &[1, 1, 1, 1], 3), 1);
        assert_eq!(select_cluster(Selection::ClusterZero, &assign, &depth, &[1, 1, 1, 1], 3), 0);
        // Mean disparity: cluster 0 (1/1) beats cluster 2 (1/3) and cluster 1 (mean of 1/5, 1/7).
        assert_eq!(select_cluster(Selection::LargestDisparity, &assign, &depth, &[1, 1, 1, 1], 3), 0);
        // A row without depth does not count for either reading.
        assert_eq!(select_cluster(Selection::LargestDisparity, &[0, 1], &[0.0, 2.0], &[1, 1], 2), 1);
    }

    #[test]
    fn pooling_splits_back() {
        let (x, w) = blobs();
        let (p, pw, off) = pool(&[(&x, &w), (&x, &w)]);
        assert_eq!(p.len(), 180);
        assert_eq!(pw.len(), 180);
        assert_eq!(off, vec![0, 90, 180]);
    }

    proptest! {
        #[test]
        fn kmeans_invariants(vals in proptest::collection::vec(-5.0f32..5.0, 2..120), k in 1usize..7, seed in 0u64..50) {
            let n = vals.len() / 2;
            prop_assume!(n > 0);
            let x = Descriptors { dim: 2, data: vals[..n * 2].to_vec() };
            let w: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32) / 10.0).collect();
            let r = weighted_kmeans(&x, &w, &KMeansParams { k, seed, ..Default::default() });
            prop_assert_eq!(r.assignment.len(), n);
            prop_assert!(r.assignment.iter().all(|&c| c < k));
            // Determinism.
            let r2 = weighted_kmeans(&x, &w, &KMeansParams { k, seed, ..Default::default() });
            prop_assert_eq!(r.assignment, r2.assignment);
        }
    }
}
