//! Criterion benchmarks of the labeller, per stage, on a generated 640×480 scene
//! (`freespace_core::scene::render`), with the models `scripts/setup.sh` imports (float
//! `pydnet_indoor`, `deeplabv3_ade20k` and their int8 twins, the defaults):
//!
//! - `resize`: photo → 512 px working image;
//! - `depth` / `depth_int8`: PyDNet++ on the working image (preprocessing, inference,
//!   resampling);
//! - `semantic` / `semantic_int8`: the DeepLab floor prior (letterbox, inference, soft-max on
//!   the logit grid, resampling);
//! - `pipeline`: the pure `freespace_core` pipeline on the models' outputs;
//! - `label_end_to_end`: `Labeller::label` on the 640×480 photo with the default configuration
//!   (int8 models, test-time flip); `label_end_to_end_no_flip`: one segmenter run, depth and
//!   prior concurrently; `label_end_to_end_fp32`: the default with the float models.
//!
//! Run: `cargo bench -p freespace-labeller --bench label` (`FREESPACE_MODELS=DIR` for another
//! models folder, `FREESPACE_BENCH_THREADS=N` for ONNX Runtime intra-op threads, default 0 =
//! one per core). Without ONNX Runtime or the models it prints `SKIP …` and measures nothing.

use std::path::Path;

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use freespace_core::image::Intrinsics;
use freespace_core::pipeline::{run, PipelineInput, PipelineParams};
use freespace_core::scene::{render, SceneParams};
use freespace_labeller::label::{Labeller, LabellerConfig, DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR};
use freespace_labeller::models::{self, preprocess::resize_rgb, DepthModel, SemanticPriorModel};
use freespace_labeller::runtime::{self, SessionConfig};

const FP32_DEPTH: &str = "pydnet_indoor";
const FP32_PRIOR: &str = "deeplabv3_ade20k";

fn threads() -> usize {
    std::env::var("FREESPACE_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn ready(dir: &Path) -> bool {
    if let Err(e) = runtime::init() {
        eprintln!("SKIP label benchmarks: {e}");
        return false;
    }
    for m in [FP32_DEPTH, FP32_PRIOR, DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR] {
        if !models::manifest::is_model_folder(&dir.join(m)) {
            eprintln!(
                "SKIP label benchmarks: {} has no {m} (run scripts/setup.sh)",
                dir.display()
            );
            return false;
        }
    }
    true
}

fn stages(c: &mut Criterion) {
    let dir = models::default_models_dir();
    if !ready(&dir) {
        return;
    }
    let scene = render(&SceneParams {
        width: 640,
        height: 480,
        seed: 7,
        ..Default::default()
    });
    let sc = SessionConfig::with_threads(threads());
    let (w, h) = (512, 384);
    let work = resize_rgb(&scene.rgb, w, h);
    let mut g = c.benchmark_group("label_640x480");
    g.sample_size(10);
    g.bench_function("resize", |b| {
        b.iter(|| resize_rgb(black_box(&scene.rgb), w, h))
    });
    for (suffix, d_name, s_name) in [("", FP32_DEPTH, FP32_PRIOR), ("_int8", DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR)] {
        let (Ok(mut depth), Ok(mut semantic)) = (
            DepthModel::open(&dir.join(d_name), &sc),
            SemanticPriorModel::open(&dir.join(s_name), &sc),
        ) else {
            eprintln!("SKIP label benchmarks: {d_name} or {s_name} in {} does not load", dir.display());
            return;
        };
        g.bench_function(format!("depth{suffix}"), |b| {
            b.iter(|| depth.predict(black_box(&work)).map(|d| d.width()))
        });
        g.bench_function(format!("semantic{suffix}"), |b| {
            b.iter(|| semantic.predict(black_box(&work)).map(|s| s.width))
        });
        if suffix.is_empty() {
            if let (Ok(d), Ok(s)) = (depth.predict(&work), semantic.predict(&work)) {
                let params = PipelineParams::default();
                let input = PipelineInput {
                    rgb: &work,
                    depth: Some(&d),
                    intrinsics: Intrinsics::from_hfov(w, h, Intrinsics::DEFAULT_HFOV_DEG),
                    features: &[],
                    semantic_prior: Some(&s.probability),
                };
                g.bench_function("pipeline", |b| {
                    b.iter(|| run(black_box(&input), &params).map(|o| o.mask.width()))
                });
            }
        }
    }
    // End to end as `freespace label --jobs 1` runs it: the default (int8, test-time flip),
    // `--no-flip` (depth and prior concurrently), and the default on the float models.
    let runs = [
        ("label_end_to_end", true, DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR),
        ("label_end_to_end_no_flip", false, DEFAULT_DEPTH, DEFAULT_SEMANTIC_PRIOR),
        ("label_end_to_end_fp32", true, FP32_DEPTH, FP32_PRIOR),
    ];
    for (name, flip, d_name, s_name) in runs {
        let config = LabellerConfig {
            threads: threads(),
            semantic_flip: flip,
            depth: Some(d_name.into()),
            semantic_prior: Some(s_name.into()),
            ..Default::default()
        };
        match Labeller::from_models_dir(&dir, config) {
            Ok(mut l) => {
                g.bench_function(name, |b| {
                    b.iter(|| l.label(black_box(&scene.rgb), None).map(|o| o.mask.width()))
                });
            }
            Err(e) => eprintln!("SKIP {name}: {e}"),
        }
    }
    g.finish();
}

criterion_group!(benches, stages);
criterion_main!(benches);
