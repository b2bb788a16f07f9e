//! Per-image appearance model for the default mode without a semantic prior: a logistic
//! regression on superpixel descriptors (aligned CNN features + colour), trained on the
//! superpixels the ground plane is sure about and applied to all of them. Walls that monocular
//! depth blends into the floor plane look unlike the confident floor and like the confident
//! wall, so appearance overrules geometry there. Label-free: the training labels come from the
//! image's own geometry.

use serde::{Deserialize, Serialize};

use crate::align::Descriptors;

/// Parameters of [`self_trained_prior`]; the defaults were chosen on the hospital `train` split
/// (no-semantic mode, EfficientNet-Lite0 stride-8 features).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AppearanceParams {
    /// Share of the classifier's probability in the ground prior (1 = the classifier replaces
    /// the geometric prior: 0.691 on `train` against 0.672 at 0.85 and 0.652 at 0.3; 0 = off).
    pub weight: f32,
    /// Superpixels with a geometric prior above this are floor examples (0.8; 0.6 gave 0.672).
    pub positive_above: f32,
    /// Superpixels with a geometric prior below this are non-floor examples (0.05).
    pub negative_below: f32,
    /// L2 penalty on the weights (0.01; 0.001 scored the same, 1.0 lost 0.04).
    pub l2: f32,
    /// Gradient-descent steps (300).
    pub iterations: usize,
    /// Step size (0.5) on standardised descriptors.
    pub learning_rate: f32,
}

impl Default for AppearanceParams {
    fn default() -> Self {
        Self { weight: 1.0, positive_above: 0.8, negative_below: 0.05, l2: 0.01, iterations: 300, learning_rate: 0.5 }
    }
}

/// The probability of floor per superpixel from a logistic regression on `desc` (one row per
/// superpixel), trained on the superpixels whose `prior` is above `positive_above` (floor) or
/// below `negative_below` (not floor), weighted by pixel count with both classes given equal
/// total weight. `None` when a class has no example or the inputs disagree in length.
/// Deterministic (full-batch gradient descent from zero).
pub fn self_trained_prior(desc: &Descriptors, prior: &[f32], pixels: &[u32], p: &AppearanceParams) -> Option<Vec<f32>> {
    let (n, dim) = (prior.len(), desc.dim);
    if n == 0 || dim == 0 || desc.len() != n || pixels.len() != n {
        return None;
    }
    // Standardise each dimension (zero mean, unit variance) for a well-conditioned descent.
    let mut mean = vec![0f64; dim];
    let mut var = vec![0f64; dim];
    for i in 0..n {
        for (m, &v) in mean.iter_mut().zip(desc.row(i)) {
            *m += v as f64 / n as f64;
        }
    }
    for i in 0..n {
        for ((s, m), &v) in var.iter_mut().zip(&mean).zip(desc.row(i)) {
            *s += (v as f64 - m).powi(2) / n as f64;
        }
    }
    let x: Vec<f32> = (0..n)
        .flat_map(|i| {
            let (mean, var) = (&mean, &var);
            desc.row(i).iter().enumerate().map(move |(j, &v)| ((v as f64 - mean[j]) / var[j].sqrt().max(1e-6)) as f32)
        })
        .collect();
    let mut examples: Vec<(usize, f32, f32)> = Vec::new();
    let (mut pos, mut neg) = (0f32, 0f32);
    for (i, (&w, &px)) in prior.iter().zip(pixels).enumerate() {
        if w > p.positive_above {
            examples.push((i, 1.0, px as f32));
            pos += px as f32;
        } else if w < p.negative_below {
            examples.push((i, 0.0, px as f32));
            neg += px as f32;
        }
    }
    if pos <= 0.0 || neg <= 0.0 {
        return None;
    }
    for e in examples.iter_mut() {
        e.2 /= 2.0 * if e.1 > 0.5 { pos } else { neg };
    }
    let row = |i: usize| &x[i * dim..(i + 1) * dim];
    let logit = |w: &[f32], b: f32, r: &[f32]| b + r.iter().zip(w).map(|(a, c)| a * c).sum::<f32>();
    let mut w = vec![0f32; dim];
    let mut b = 0f32;
    let mut grad = vec![0f32; dim];
    for _ in 0..p.iterations {
        grad.iter_mut().for_each(|g| *g = 0.0);
        let mut grad_b = 0f32;
        for &(i, y, weight) in &examples {
            let r = row(i);
            let e = (sigmoid(logit(&w, b, r)) - y) * weight;
            grad_b += e;
            for (g, &v) in grad.iter_mut().zip(r) {
                *g += e * v;
            }
        }
        for (wj, g) in w.iter_mut().zip(&grad) {
            *wj -= p.learning_rate * (g + p.l2 * *wj);
        }
        b -= p.learning_rate * grad_b;
    }
    Some((0..n).map(|i| sigmoid(logit(&w, b, row(i)))).collect())
}

fn sigmoid(z: f32) -> f32 {
    1.0 / (1.0 + (-z).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two appearance groups; geometry is sure about a few members of each and wrong about
    /// none: the classifier extends the confident labels to the unsure rows.
    #[test]
    fn confident_rows_label_the_unsure_ones() {
        let rows: Vec<[f32; 2]> = (0..40).map(|i| if i % 2 == 0 { [1.0 + 0.01 * i as f32, 0.0] } else { [0.0, 1.0 - 0.01 * i as f32] }).collect();
        let desc = Descriptors { dim: 2, data: rows.iter().flatten().copied().collect() };
        // Even rows look like floor; only rows 0..8 are confident, the rest sit at 0.5.
        let prior: Vec<f32> = (0..40).map(|i| if i < 8 { if i % 2 == 0 { 0.95 } else { 0.0 } } else { 0.5 }).collect();
        let px = vec![100u32; 40];
        let p = self_trained_prior(&desc, &prior, &px, &AppearanceParams::default()).expect("both classes");
        for (i, &v) in p.iter().enumerate() {
            assert!(if i % 2 == 0 { v > 0.8 } else { v < 0.2 }, "row {i}: {v}");
        }
        // Deterministic.
        assert_eq!(Some(p), self_trained_prior(&desc, &prior, &px, &AppearanceParams::default()));
    }

    #[test]
    fn needs_both_classes_and_matching_lengths() {
        let desc = Descriptors { dim: 1, data: vec![0.0, 1.0, 2.0] };
        let p = AppearanceParams::default();
        assert_eq!(self_trained_prior(&desc, &[0.9, 0.9, 0.9], &[1, 1, 1], &p), None);
        assert_eq!(self_trained_prior(&desc, &[0.9, 0.0], &[1, 1], &p), None);
        assert_eq!(self_trained_prior(&Descriptors { dim: 0, data: vec![] }, &[], &[], &p), None);
        assert!(self_trained_prior(&desc, &[0.9, 0.5, 0.0], &[1, 1, 1], &p).is_some());
    }
}
