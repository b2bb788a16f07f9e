//! Criterion benchmarks of exported segmenters through ONNX Runtime: SegFormer-B0 as
//! `freespace train` exports it (`freespace_onnx::export::export_segformer`, 2 classes,
//! weights from a seeded initialisation — latency does not depend on their values) at 224² and
//! 512², batch 1 and batch 8. Input preparation is outside the timed loop; each iteration is
//! one `Session::run`.
//!
//! Group `segmenter_end_to_end`: an installed segmenter folder as `freespace serve` and
//! `freespace predict` run it (`SegmenterModel::predict`: resize/letterbox, `Session::run`,
//! soft-max, resampling to the image) on a 640×480 procedural frame — the per-frame cost of the
//! deployed model. The folders are `FREESPACE_BENCH_SEGMENTERS` (comma-separated folder names in
//! the models directory), default the policy's segmenter (`policy::find_segmenter`).
//!
//! Run: `cargo bench -p freespace-onnx --bench segmenter` (`FREESPACE_BENCH_THREADS=N` for
//! ONNX Runtime intra-op threads, default 0 = one per core). Without ONNX Runtime it prints
//! `SKIP …` and measures nothing.

use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion, Throughput};
use freespace_onnx::export::export_segformer;
use freespace_labeller::runtime::{self, SessionConfig};
use freespace_train::segformer::SegformerConfig;

fn threads() -> usize {
    std::env::var("FREESPACE_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn segformer(c: &mut Criterion) {
    if let Err(e) = runtime::init() {
        eprintln!("SKIP segmenter benchmarks: {e}");
        return;
    }
    let cfg = SegformerConfig::b0(2);
    let host = cfg
        .init(0)
        .and_then(|p| p.to_host())
        .expect("SegFormer-B0 initialisation");
    let mut g = c.benchmark_group("segformer_b0_ort");
    g.sample_size(20);
    for size in [224usize, 512] {
        let model = export_segformer(&cfg, &host, size).expect("export");
        let mut sess = runtime::session_from_bytes(
            &model.to_bytes(),
            &SessionConfig::with_threads(threads()),
        )
        .expect("session");
        for batch in [1usize, 8] {
            let n = batch * 3 * size * size;
            let x: Vec<f32> = (0..n).map(|i| ((i % 251) as f32 / 125.0) - 1.0).collect();
            g.throughput(Throughput::Elements(batch as u64));
            g.bench_function(BenchmarkId::new(format!("{size}px"), format!("batch{batch}")), |b| {
                b.iter_batched(
                    || {
                        ort::value::Tensor::from_array((
                            [batch, 3, size, size],
                            x.clone().into_boxed_slice(),
                        ))
                        .expect("tensor")
                    },
                    |t| {
                        let out = sess.run(ort::inputs!["pixel_values" => t]).expect("run");
                        criterion::black_box(out.len())
                    },
                    BatchSize::PerIteration,
                )
            });
        }
    }
    g.finish();
}

fn end_to_end(c: &mut Criterion) {
    if let Err(e) = runtime::init() {
        eprintln!("SKIP segmenter_end_to_end: {e}");
        return;
    }
    let models = freespace_labeller::models::default_models_dir();
    let names: Vec<String> = match std::env::var("FREESPACE_BENCH_SEGMENTERS") {
        Ok(v) => v.split(',').map(str::trim).filter(|s| !s.is_empty()).map(str::to_string).collect(),
        Err(_) => freespace_labeller::policy::find_segmenter(&models)
            .and_then(|d| d.file_name().and_then(|n| n.to_str()).map(str::to_string))
            .into_iter()
            .collect(),
    };
    if names.is_empty() {
        eprintln!("SKIP segmenter_end_to_end: no segmenter in {} (scripts/setup.sh derives one)", models.display());
        return;
    }
    let frame = freespace_core::scene::render(&freespace_core::scene::SceneParams::default()).rgb;
    let mut g = c.benchmark_group("segmenter_end_to_end");
    g.sample_size(20);
    for name in names {
        let mut m = match freespace_labeller::models::SegmenterModel::open(&models.join(&name), &SessionConfig::with_threads(threads())) {
            Ok(m) => m,
            Err(e) => {
                eprintln!("SKIP segmenter_end_to_end/{name}: {e}");
                continue;
            }
        };
        g.bench_function(BenchmarkId::new(name, "640x480"), |b| {
            b.iter(|| criterion::black_box(m.predict(&frame).expect("predict").probability.len()))
        });
    }
    g.finish();
}

criterion_group!(benches, segformer, end_to_end);
criterion_main!(benches);
