//! Free-space segmentation metrics: per-image confusion counts (free space is the positive
//! class), IoU / precision / recall / F1 / accuracy, and dataset summaries. Superpixel quality
//! against ground-truth regions (boundary recall, undersegmentation error) is in [`segmentation`].
//!
//! Empty-case convention, shared by every ratio: when a ratio's denominator is zero it is
//! `1.0` if the prediction agrees with the ground truth on every counted pixel
//! (`fp == 0 && fn_ == 0`) and `0.0` otherwise. So an image with no free space that is predicted
//! to have none scores 1 everywhere, and F1 always equals the harmonic mean of precision and
//! recall (with the harmonic mean of 0 and 0 taken as 0).

use std::iter::Sum;
use std::ops::{Add, AddAssign};

use serde::{Deserialize, Serialize};

use crate::image::{check_same_size, ImageError, Mask};

pub mod segmentation;

/// Pixel counts of a predicted free-space mask against ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct Confusion {
    /// Predicted free, truly free.
    pub tp: u64,
    /// Predicted free, truly not free.
    pub fp: u64,
    /// Predicted not free, truly free (`fn` in JSON).
    #[serde(rename = "fn")]
    pub fn_: u64,
    /// Predicted not free, truly not free.
    pub tn: u64,
}

/// `num / den`, or the empty-case value (see the module docs) when `den == 0`.
fn ratio(num: u64, den: u64, perfect: bool) -> f64 {
    if den == 0 {
        if perfect {
            1.0
        } else {
            0.0
        }
    } else {
        num as f64 / den as f64
    }
}

impl Confusion {
    /// Number of counted pixels.
    pub fn total(&self) -> u64 {
        self.tp
            .saturating_add(self.fp)
            .saturating_add(self.fn_)
            .saturating_add(self.tn)
    }

    fn perfect(&self) -> bool {
        self.fp == 0 && self.fn_ == 0
    }

    /// Intersection over union, `tp / (tp + fp + fn)`; `1.0` when both masks are empty.
    pub fn iou(&self) -> f64 {
        let union = self.tp.saturating_add(self.fp).saturating_add(self.fn_);
        ratio(self.tp, union, self.perfect())
    }

    /// `tp / (tp + fp)`; with nothing predicted free: `1.0` if nothing is free, else `0.0`.
    pub fn precision(&self) -> f64 {
        ratio(self.tp, self.tp.saturating_add(self.fp), self.perfect())
    }

    /// `tp / (tp + fn)`; with nothing truly free: `1.0` if nothing is predicted free, else `0.0`.
    pub fn recall(&self) -> f64 {
        ratio(self.tp, self.tp.saturating_add(self.fn_), self.perfect())
    }

    /// `2tp / (2tp + fp + fn)` (harmonic mean of precision and recall); `1.0` when both masks
    /// are empty.
    pub fn f1(&self) -> f64 {
        let tp2 = self.tp.saturating_mul(2);
        ratio(
            tp2,
            tp2.saturating_add(self.fp).saturating_add(self.fn_),
            self.perfect(),
        )
    }

    /// `(tp + tn) / total`; `1.0` when no pixel was counted.
    pub fn accuracy(&self) -> f64 {
        ratio(self.tp.saturating_add(self.tn), self.total(), true)
    }
}

impl Add for Confusion {
    type Output = Confusion;
    /// Pools counts (saturating, so it never panics).
    fn add(self, o: Confusion) -> Confusion {
        Confusion {
            tp: self.tp.saturating_add(o.tp),
            fp: self.fp.saturating_add(o.fp),
            fn_: self.fn_.saturating_add(o.fn_),
            tn: self.tn.saturating_add(o.tn),
        }
    }
}

impl AddAssign for Confusion {
    fn add_assign(&mut self, o: Confusion) {
        *self = *self + o;
    }
}

impl Sum for Confusion {
    fn sum<I: Iterator<Item = Confusion>>(iter: I) -> Confusion {
        iter.fold(Confusion::default(), Add::add)
    }
}

impl<'a> Sum<&'a Confusion> for Confusion {
    fn sum<I: Iterator<Item = &'a Confusion>>(iter: I) -> Confusion {
        iter.copied().sum()
    }
}

/// Counts `pred` against `gt`, skipping pixels where `ignore` is `true` (unlabelled or
/// uncertain ground truth). All masks must have the same size.
pub fn confusion(pred: &Mask, gt: &Mask, ignore: Option<&Mask>) -> Result<Confusion, ImageError> {
    let (w, h) = (pred.width(), pred.height());
    check_same_size("ground truth", w, h, gt.width(), gt.height())?;
    if let Some(ig) = ignore {
        check_same_size("ignore mask", w, h, ig.width(), ig.height())?;
    }
    // [tn, fn, fp, tp] indexed by (pred << 1) | gt.
    let mut counts = [0u64; 4];
    let pairs = pred.as_slice().iter().zip(gt.as_slice());
    match ignore {
        None => pairs.for_each(|(&p, &g)| counts[((p as usize) << 1) | g as usize] += 1),
        Some(ig) => pairs
            .zip(ig.as_slice())
            .filter(|(_, &i)| !i)
            .for_each(|((&p, &g), _)| {
                counts[((p as usize) << 1) | g as usize] += 1;
            }),
    }
    Ok(Confusion {
        tn: counts[0],
        fn_: counts[1],
        fp: counts[2],
        tp: counts[3],
    })
}

/// Scores over a set of images: the mean of per-image scores (every image weighs the same) and
/// the scores of the pooled counts (every pixel weighs the same; pooled IoU is the sum of
/// intersections over the sum of unions). With no images (`n == 0`) every score is `0.0`, so
/// an empty evaluation can never pass a quality threshold.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Summary {
    /// Number of images.
    pub n: usize,
    /// Mean per-image IoU.
    pub mean_iou: f64,
    /// Mean per-image precision.
    pub mean_precision: f64,
    /// Mean per-image recall.
    pub mean_recall: f64,
    /// Mean per-image F1.
    pub mean_f1: f64,
    /// Mean per-image accuracy.
    pub mean_accuracy: f64,
    /// Counts summed over all images.
    pub pooled: Confusion,
    /// IoU of the pooled counts.
    pub pooled_iou: f64,
    /// Precision of the pooled counts.
    pub pooled_precision: f64,
    /// Recall of the pooled counts.
    pub pooled_recall: f64,
    /// F1 of the pooled counts.
    pub pooled_f1: f64,
    /// Accuracy of the pooled counts.
    pub pooled_accuracy: f64,
}

/// Summarises per-image confusion counts (see [`Summary`]).
pub fn summarize(per_image: &[Confusion]) -> Summary {
    let n = per_image.len();
    if n == 0 {
        return Summary::default();
    }
    let mean = |f: fn(&Confusion) -> f64| per_image.iter().map(f).sum::<f64>() / n as f64;
    let pooled: Confusion = per_image.iter().sum();
    Summary {
        n,
        mean_iou: mean(Confusion::iou),
        mean_precision: mean(Confusion::precision),
        mean_recall: mean(Confusion::recall),
        mean_f1: mean(Confusion::f1),
        mean_accuracy: mean(Confusion::accuracy),
        pooled,
        pooled_iou: pooled.iou(),
        pooled_precision: pooled.precision(),
        pooled_recall: pooled.recall(),
        pooled_f1: pooled.f1(),
        pooled_accuracy: pooled.accuracy(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mask(w: usize, h: usize, bits: &[u8]) -> Mask {
        Mask::from_u8(w, h, bits).unwrap()
    }

    fn c(tp: u64, fp: u64, fn_: u64, tn: u64) -> Confusion {
        Confusion { tp, fp, fn_, tn }
    }

    #[test]
    fn counts_each_cell() {
        let pred = mask(4, 1, &[1, 1, 0, 0]);
        let gt = mask(4, 1, &[1, 0, 1, 0]);
        assert_eq!(confusion(&pred, &gt, None).unwrap(), c(1, 1, 1, 1));
        let r = c(1, 1, 1, 1);
        assert_eq!(
            (r.iou(), r.precision(), r.recall(), r.f1(), r.accuracy()),
            (1.0 / 3.0, 0.5, 0.5, 0.5, 0.5)
        );
    }

    #[test]
    fn ignore_mask_excludes_pixels() {
        let pred = mask(4, 1, &[1, 1, 0, 0]);
        let gt = mask(4, 1, &[1, 0, 1, 0]);
        let ignore = mask(4, 1, &[0, 1, 1, 0]);
        let r = confusion(&pred, &gt, Some(&ignore)).unwrap();
        assert_eq!(r, c(1, 0, 0, 1));
        assert_eq!(r.iou(), 1.0);
        let all = mask(4, 1, &[1, 1, 1, 1]);
        assert_eq!(
            confusion(&pred, &gt, Some(&all)).unwrap(),
            Confusion::default()
        );
    }

    #[test]
    fn empty_case_conventions() {
        let none = Confusion::default();
        assert_eq!(
            (
                none.iou(),
                none.precision(),
                none.recall(),
                none.f1(),
                none.accuracy()
            ),
            (1.0, 1.0, 1.0, 1.0, 1.0)
        );
        // Both masks empty on a real image: perfect.
        let empty = c(0, 0, 0, 10);
        assert_eq!(
            (empty.iou(), empty.precision(), empty.recall(), empty.f1()),
            (1.0, 1.0, 1.0, 1.0)
        );
        // Nothing predicted, something free: precision 0 (not vacuous 1), recall 0.
        let missed = c(0, 0, 5, 5);
        assert_eq!(
            (
                missed.iou(),
                missed.precision(),
                missed.recall(),
                missed.f1()
            ),
            (0.0, 0.0, 0.0, 0.0)
        );
        // Something predicted, nothing free: recall 0.
        let hallucinated = c(0, 5, 0, 5);
        assert_eq!(
            (
                hallucinated.precision(),
                hallucinated.recall(),
                hallucinated.iou()
            ),
            (0.0, 0.0, 0.0)
        );
        assert_eq!(hallucinated.accuracy(), 0.5);
    }

    #[test]
    fn pooled_differs_from_mean() {
        // Image A: gt 1 px, pred 2 px -> IoU 1/2. Image B: gt 10 px, pred 9 of them -> 9/10.
        let a = confusion(&mask(4, 1, &[1, 1, 0, 0]), &mask(4, 1, &[1, 0, 0, 0]), None).unwrap();
        let mut gt_b = vec![1u8; 10];
        gt_b.extend([0, 0]);
        let mut pred_b = gt_b.clone();
        pred_b[0] = 0;
        let b = confusion(&mask(12, 1, &pred_b), &mask(12, 1, &gt_b), None).unwrap();
        assert_eq!((a, b), (c(1, 1, 0, 2), c(9, 0, 1, 2)));
        let s = summarize(&[a, b]);
        assert_eq!(s.n, 2);
        assert!((s.mean_iou - 0.7).abs() < 1e-12);
        assert_eq!(s.pooled, c(10, 1, 1, 4));
        assert!((s.pooled_iou - 10.0 / 12.0).abs() < 1e-12);
        assert!(
            (s.mean_precision - 0.75).abs() < 1e-12
                && (s.pooled_precision - 10.0 / 11.0).abs() < 1e-12
        );
        assert!(
            (s.mean_recall - 0.95).abs() < 1e-12 && (s.pooled_recall - 10.0 / 11.0).abs() < 1e-12
        );
        assert!((s.pooled_accuracy - 14.0 / 16.0).abs() < 1e-12);
        let mut acc = a;
        acc += b;
        assert_eq!(acc, a + b);
    }

    #[test]
    fn empty_summary_scores_zero() {
        let s = summarize(&[]);
        assert_eq!(s, Summary::default());
        assert_eq!(
            (s.n, s.mean_iou, s.pooled_iou, s.pooled),
            (0, 0.0, 0.0, Confusion::default())
        );
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let a = Mask::new(3, 2);
        let b = Mask::new(2, 3);
        assert!(matches!(
            confusion(&a, &b, None),
            Err(ImageError::SizeMismatch { .. })
        ));
        assert!(matches!(
            confusion(&a, &a, Some(&b)),
            Err(ImageError::SizeMismatch { .. })
        ));
    }

    #[test]
    fn adding_saturates_instead_of_panicking() {
        let big = c(u64::MAX, 0, 0, 0);
        assert_eq!((big + big).tp, u64::MAX);
        assert!(big.iou().is_finite());
    }

    fn two_masks() -> impl Strategy<Value = (Mask, Mask, Mask)> {
        (1usize..20, 1usize..20).prop_flat_map(|(w, h)| {
            let v = || proptest::collection::vec(any::<bool>(), w * h);
            (v(), v(), v()).prop_map(move |(a, b, i)| {
                (
                    Mask::from_raw(w, h, a).unwrap(),
                    Mask::from_raw(w, h, b).unwrap(),
                    Mask::from_raw(w, h, i).unwrap(),
                )
            })
        })
    }

    proptest! {
        #[test]
        fn identities((a, b, ig) in two_masks()) {
            let n = (a.width() * a.height()) as u64;
            prop_assert_eq!(confusion(&a, &a, None).unwrap().iou(), 1.0);
            prop_assert_eq!(confusion(&a, &a, None).unwrap().f1(), 1.0);
            let comp = confusion(&a, &a.not(), None).unwrap();
            prop_assert_eq!(comp.iou(), 0.0);
            prop_assert_eq!(comp.accuracy(), 0.0);

            let r = confusion(&a, &b, None).unwrap();
            prop_assert_eq!(r.total(), n);
            prop_assert_eq!(r.tp + r.fp, a.count() as u64);
            prop_assert_eq!(r.tp + r.fn_, b.count() as u64);
            // Swapping prediction and truth swaps precision and recall.
            let s = confusion(&b, &a, None).unwrap();
            prop_assert_eq!(s.precision(), r.recall());
            prop_assert_eq!(s.recall(), r.precision());
            prop_assert_eq!(r.iou(), s.iou());
            // F1 is the harmonic mean of precision and recall; IoU = F1 / (2 - F1).
            let (p, q) = (r.precision(), r.recall());
            let hm = if p + q == 0.0 { 0.0 } else { 2.0 * p * q / (p + q) };
            prop_assert!((r.f1() - hm).abs() < 1e-12);
            prop_assert!((r.iou() - r.f1() / (2.0 - r.f1())).abs() < 1e-12);
            prop_assert!(r.iou() <= r.f1() + 1e-15);
            for v in [r.iou(), r.precision(), r.recall(), r.f1(), r.accuracy()] {
                prop_assert!((0.0..=1.0).contains(&v));
            }

            // Ignoring equals counting only the kept pixels.
            let ri = confusion(&a, &b, Some(&ig)).unwrap();
            prop_assert_eq!(ri.total(), n - ig.count() as u64);
            let ro = confusion(&a, &b, Some(&ig.not())).unwrap();
            prop_assert_eq!(ri + ro, r);

            // Pooling two images equals counting their side-by-side concatenation.
            let sum = summarize(&[r, s]);
            prop_assert_eq!(sum.pooled, r + s);
            prop_assert_eq!(sum.pooled_iou, (r + s).iou());
        }
    }
}
