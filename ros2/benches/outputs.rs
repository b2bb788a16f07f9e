//! The node's per-frame output messages at 640×480, by stage: the work `~/mask`, `~/confidence`,
//! `~/points` and `~/probability` add to a labelled frame (`cargo bench -p freespace-ros2`).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use freespace_core::image::{DepthMap, Mask};
use freespace_core::scene::{render, SceneParams};
use freespace_ros2::msg::Header;
use freespace_ros2::params::Params;
use freespace_ros2::process::{frame_outputs, parameter_mount, GroundState, Labelling, MountInfo};

fn bench(c: &mut Criterion) {
    let scene = render(&SceneParams { seed: 3, ..SceneParams::default() });
    let (w, h) = (scene.rgb.width() as usize, scene.rgb.height() as usize);
    let mask: Mask = scene.free.clone();
    // A segmenter's softmax: confident inside, uncertain near the boundary.
    let p_free: Vec<f32> = mask.as_slice().iter().enumerate().map(|(i, &f)| if f { 0.9 - (i % 7) as f32 * 0.01 } else { 0.1 + (i % 5) as f32 * 0.01 }).collect();
    let header = Header::default();
    let params = Params { camera_height: Some(scene.camera_height_m), camera_pitch: Some(scene.pitch_down_deg), grid: false, ..Params::default() };
    let mount = MountInfo { mount: parameter_mount(&params).expect("mount"), base_frame: None };
    let labelling = Labelling { mask, probability: Some(p_free.clone()), score: Some(p_free), labelled: None };
    let depth: DepthMap = scene.depth_exact.clone();
    assert_eq!((depth.width(), depth.height()), (w, h));
    let mut g = c.benchmark_group("frame_outputs_640x480");
    for (name, sensor) in [("rgb_only", None), ("sensor_depth", Some(&depth))] {
        let mut state = GroundState::default();
        g.bench_function(name, |b| {
            b.iter(|| black_box(frame_outputs(&params, &header, &labelling, None, sensor, None, &mount, &mut state)))
        });
    }
    let no_points = Params { points: false, ..params.clone() };
    let mut state = GroundState::default();
    g.bench_function("without_points", |b| {
        b.iter(|| black_box(frame_outputs(&no_points, &header, &labelling, None, None, None, &mount, &mut state)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
