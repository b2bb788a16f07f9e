//! Criterion benchmarks of the core stages on a generated 640×480 RGB-D frame.
//! Run: `cargo bench -p freespace-core --bench core`.
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use freespace_core::align::{align, AlignParams, FeatureGrid};
use freespace_core::cluster::{weighted_kmeans, KMeansParams};
use freespace_core::dasp::{dasp, DaspParams};
use freespace_core::rng::Rng;
use freespace_core::scene::{render, SceneParams};
use freespace_core::slic::{slic, SlicParams};

fn frame() -> freespace_core::scene::Scene {
    render(&SceneParams { width: 640, height: 480, seed: 7, ..Default::default() })
}

fn superpixels(c: &mut Criterion) {
    let s = frame();
    let mut g = c.benchmark_group("superpixels_640x480");
    g.sample_size(20);
    for target in [300usize, 1000, 7600] {
        let p = DaspParams { target_count: Some(target), ..Default::default() };
        g.bench_function(format!("dasp_{target}"), |b| {
            b.iter(|| dasp(black_box(&s.rgb), black_box(&s.depth), &s.intrinsics, &p).unwrap())
        });
        // The reference implementation's work: windows of ±3 seed radii, every row in every pass.
        let m = DaspParams { window_factor: 3.0, early_row_stride: 1, ..p };
        g.bench_function(format!("dasp_matched_{target}"), |b| {
            b.iter(|| dasp(black_box(&s.rgb), black_box(&s.depth), &s.intrinsics, &m).unwrap())
        });
        if target == 7600 {
            continue;
        }
        let q = SlicParams { target_count: target, ..Default::default() };
        g.bench_function(format!("slic_{target}"), |b| {
            b.iter(|| slic(black_box(&s.rgb), None, &s.intrinsics, &q).unwrap())
        });
    }
    g.finish();
}

fn align_and_cluster(c: &mut Criterion) {
    let s = frame();
    let sp = dasp(&s.rgb, &s.depth, &s.intrinsics, &DaspParams { target_count: Some(300), ..Default::default() })
        .unwrap();
    let members = sp.members();
    // A ViT-S/14-like grid: 384 channels, 16×16 patches (224 px input).
    let mut r = Rng::new(1);
    let grid = FeatureGrid::from_hwc(384, 16, 16, (0..384 * 256).map(|_| r.normal()).collect()).unwrap();
    let weights: Vec<f32> = sp.stats.iter().map(|st| st.centroid_px[1] / 480.0).collect();
    let mut g = c.benchmark_group("align_kmeans");
    g.sample_size(30);
    g.bench_function(format!("align_{}sp_384d", sp.len()), |b| {
        b.iter(|| align(black_box(&members), 640, 480, &[&grid], &AlignParams::default()).unwrap())
    });
    let desc = align(&members, 640, 480, &[&grid], &AlignParams::default()).unwrap();
    g.bench_function(format!("kmeans5_{}sp_386d", sp.len()), |b| {
        b.iter(|| weighted_kmeans(black_box(&desc), &weights, &KMeansParams::default()))
    });
    g.bench_function(format!("align_plus_kmeans_{}sp", sp.len()), |b| {
        b.iter(|| {
            let d = align(&members, 640, 480, &[&grid], &AlignParams::default()).unwrap();
            weighted_kmeans(&d, &weights, &KMeansParams::default())
        })
    });
    g.finish();
}

criterion_group!(benches, superpixels, align_and_cluster, cloud);
criterion_main!(benches);

/// The organized cloud of a 640×480 frame (`~/points` of the ROS 2 node): sensor depth, the
/// floor alone (RGB only), and monocular depth with the free pixels on the floor.
fn cloud(c: &mut Criterion) {
    use freespace_core::cloud::{organized_points, Decimation, PointSource};
    use freespace_core::geometry::Plane;
    let s = frame();
    let (n, d) = s.floor_plane_camera();
    let plane = Plane { normal: n, d };
    let relative = freespace_core::image::DepthMap::from_raw(640, 480, s.depth.as_slice().to_vec(), freespace_core::image::DepthScale::Relative).unwrap();
    let mut g = c.benchmark_group("cloud_640x480");
    for factor in [1usize, 4] {
        let dec = Decimation::exact(640, 480, factor).unwrap();
        g.bench_function(format!("sensor_depth_d{factor}"), |b| {
            b.iter(|| organized_points(&dec, &s.intrinsics, PointSource::Depth { depth: black_box(&s.depth), metres_per_unit: 1.0 }, 5.0))
        });
        g.bench_function(format!("floor_d{factor}"), |b| b.iter(|| organized_points(&dec, &s.intrinsics, PointSource::Floor(black_box(&plane)), 5.0)));
        g.bench_function(format!("monocular_d{factor}"), |b| {
            b.iter(|| {
                organized_points(&dec, &s.intrinsics, PointSource::FloorWhere { depth: black_box(&relative), metres_per_unit: 0.3, floor: &plane, on_floor: s.free.as_slice() }, 5.0)
            })
        });
    }
    g.finish();
}
