//! DASP on hostile depth maps (what an upload, a broken sensor or the browser demo can hand
//! it): any size from 1×1, depths that are NaN, ±inf, zero, negative, subnormal or huge, metric
//! or relative, any superpixel count (or the paper's metric radius, which at 10¹⁰ m asked for
//! billions of seeds and never returned). It must return a valid labelling within 10 s, never
//! panic. Fixed seed, bounded cases (`cargo test --release -p freespace-core --test dasp_hostile`).

use freespace_core::dasp::{dasp, DaspParams};
use std::time::Duration;

use freespace_core::image::{DepthMap, DepthScale, Intrinsics, RgbImage};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

fn depth_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => 0.3f32..10.0,
        1 => Just(0.0f32),
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => -10.0f32..0.0,
        1 => Just(f32::MIN_POSITIVE / 4.0),
        1 => Just(1e30f32),
        1 => Just(f32::MAX),
        1 => any::<f32>(),
    ]
}

/// (width, height, depths, relative scale, target count, RGB seed).
fn frame() -> impl Strategy<Value = (usize, usize, Vec<f32>, bool, Option<usize>, u8)> {
    (1usize..48, 1usize..48).prop_flat_map(|(w, h)| {
        (
            Just(w),
            Just(h),
            prop_oneof![
                // Per-pixel mix.
                3 => proptest::collection::vec(depth_value(), w * h),
                // One value everywhere (all NaN, all zero, all inf, ...).
                1 => depth_value().prop_map(move |v| vec![v; w * h]),
            ],
            any::<bool>(),
            prop_oneof![Just(None), Just(Some(0)), Just(Some(1)), (2usize..6000).prop_map(Some)],
            any::<u8>(),
        )
    })
}

#[test]
fn dasp_labels_every_hostile_depth_map_without_panicking() {
    let mut runner = TestRunner::new_with_rng(
        Config {
            cases: 300,
            failure_persistence: None,
            ..Config::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]),
    );
    runner
        .run(&frame(), |(w, h, depth, relative, target, seed)| {
            let rgb: Vec<u8> = (0..w * h * 3)
                .map(|i| (i as u32).wrapping_mul(2654435761).wrapping_add(seed as u32).to_le_bytes()[3])
                .collect();
            let rgb = RgbImage::from_raw(w, h, rgb).expect("rgb");
            let scale = if relative { DepthScale::Relative } else { DepthScale::Metric };
            let d = DepthMap::from_raw(w, h, depth, scale).expect("depth");
            let params = DaspParams {
                target_count: target,
                ..Default::default()
            };
            // On a thread, so a case that never returns fails instead of hanging the suite.
            let (tx, rx) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                let _ = tx.send(dasp(&rgb, &d, &Intrinsics::default_for(w, h), &params));
            });
            let sp = match rx.recv_timeout(Duration::from_secs(10)) {
                Ok(r) => r.expect("same size"),
                Err(_) => return Err(TestCaseError::fail(format!("DASP did not return within 10 s on {w}x{h}"))),
            };
            let n = sp.stats.len();
            prop_assert!(n >= 1);
            prop_assert_eq!(sp.labels.as_slice().len(), w * h);
            prop_assert!(sp.labels.as_slice().iter().all(|&l| (l as usize) < n));
            let total: u64 = sp.stats.iter().map(|s| s.pixel_count as u64).sum();
            prop_assert_eq!(total as usize, w * h);
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
}
