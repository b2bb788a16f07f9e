//! The node against Nav2's semantic segmentation layer contract (kiwicampus
//! `semantic_segmentation_layer`), played by an independent peer (tests/nav2_layer_peer.py,
//! Eclipse Cyclone DDS from PyPI, no ROS): it joins late, waits for the latched `LabelInfo`,
//! joins `~/mask`, `~/confidence` and `~/points` on exact stamps, and checks sizes, encodings,
//! the cloud's field layout, NaN handling and that the free pixels' points lie on the scene's
//! floor. Inputs: RGB only, monocular depth (skipped without the depth model), sensor depth
//! 16UC1 and 32FC1; the mount from `/tf_static`, from parameters, and from parameters after a bad
//! transform. Skipped (with a `SKIP` line) when `cyclonedds` cannot be imported, unless
//! FREESPACE_REQUIRE_ROS2_INTEROP=1.

use std::path::{Path, PathBuf};
use std::time::Duration;

use freespace_core::cloud::Decimation;
use freespace_core::scene::{render, Scene, SceneParams};
use freespace_ros2::node::{self, NodeConfig};
use freespace_ros2::params::Params;
use freespace_ros2::stats::Snapshot;
use serde_json::{json, Value};

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/nav2_layer_peer.py");

mod common;

fn cyclonedds_available(name: &str) -> bool {
    common::cyclonedds_available(SCRIPT, name)
}

/// A domain of its own per test (`offset` 0..9), 200–229 (DDS maps ids above 232 to ports out
/// of range), clear of interop.rs's 100–199.
fn domain(offset: u16) -> u16 {
    200 + (std::process::id() % 3) as u16 * 10 + offset
}

fn empty_models(tmp: &Path) -> PathBuf {
    let d = tmp.join("no-models");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the node with `params` and the peer with `plan`; returns the peer's result and the
/// node's counters.
fn run(tmp: &Path, models: &Path, domain_id: u16, params: Params, plan: Value) -> (Value, Snapshot) {
    let running = node::start(NodeConfig {
        params: Params { models: Some(models.to_path_buf()), stats_period_s: 0.0, ..params },
        remaps: Vec::new(),
        domain_id,
        networks: vec!["127.0.0.1".parse().unwrap()],
    })
    .unwrap();
    let plan = json!({"domain": domain_id, "timeout_s": 60, "join_after_s": 0.5, "linger_s": 0.3, "dump_dir": tmp.join("out"),
                      "topics": {"image": "/camera/image_raw", "depth": "/camera/depth/image_raw",
                                 "camera_info": "/camera/camera_info", "mask": "/freespace/mask",
                                 "confidence": "/freespace/confidence", "points": "/freespace/points",
                                 "label_info": "/freespace/label_info"}})
    .as_object()
    .unwrap()
    .clone()
    .into_iter()
    .chain(plan.as_object().unwrap().clone())
    .collect::<serde_json::Map<_, _>>();
    let status = common::run_peer(SCRIPT, tmp, &Value::Object(plan), Duration::from_secs(120));
    let stats = running.stats();
    running.stop().unwrap();
    eprintln!("node: {}", stats.line());
    let status = status.unwrap_or_else(|e| panic!("the layer peer: {e}"));
    assert!(status.success(), "the layer peer failed: {status}");
    (common::result(tmp), stats)
}

fn scene(w: usize, h: usize, seed: u64) -> Scene {
    render(&SceneParams { width: w, height: h, seed, sensor_noise: false, ..Default::default() })
}

/// A frame of the plan: the scene's RGB, its CameraInfo, and its depth in `depth` encoding.
fn frame(tmp: &Path, s: &Scene, sec: i32, depth: Option<&str>) -> Value {
    let (w, h) = (s.rgb.width(), s.rgb.height());
    let rgb = tmp.join(format!("f{sec}.rgb"));
    std::fs::write(&rgb, s.rgb.as_raw()).unwrap();
    let k = s.intrinsics;
    // ROS puts pixel centres at integers: cx = this crate's cx − 0.5.
    let mut f = json!({"file": rgb, "width": w, "height": h, "encoding": "rgb8", "step": w * 3, "sec": sec,
                       "nanosec": 250_000_000, "frame_id": "camera_optical_frame",
                       "camera_info": {"width": w, "height": h, "k": [k.fx_px, 0, k.cx_px - 0.5, 0, k.fy_px, k.cy_px - 0.5, 0, 0, 1]}});
    if let Some(enc) = depth {
        let (bytes, step): (Vec<u8>, usize) = match enc {
            "16UC1" => (s.depth.as_slice().iter().flat_map(|&m| ((m * 1000.0).round().clamp(0.0, 65535.0) as u16).to_le_bytes()).collect(), w * 2),
            "32FC1" => (s.depth.as_slice().iter().flat_map(|&m| m.to_le_bytes()).collect(), w * 4),
            other => panic!("encoding {other}"),
        };
        let file = tmp.join(format!("f{sec}.{enc}"));
        std::fs::write(&file, bytes).unwrap();
        f["depth"] = json!({"file": file, "width": w, "height": h, "encoding": enc, "step": step});
    }
    f
}

/// Adds the scene's exact floor mask and depth, sampled as the node decimates by `factor`, to a
/// plan frame (the peer's `truth`).
fn with_truth(tmp: &Path, mut f: Value, s: &Scene, factor: usize) -> Value {
    let (w, h) = (s.rgb.width(), s.rgb.height());
    let d = Decimation::cropping(w, h, factor).unwrap();
    let floor: Vec<u8> = d.sample(s.free.as_slice()).into_iter().map(u8::from).collect();
    let depth: Vec<u8> = d.sample(s.depth_exact.as_slice()).into_iter().flat_map(f32::to_le_bytes).collect();
    let sec = f["sec"].as_i64().unwrap();
    let (fp, dp) = (tmp.join(format!("truth{sec}_{factor}.floor")), tmp.join(format!("truth{sec}_{factor}.depth")));
    std::fs::write(&fp, floor).unwrap();
    std::fs::write(&dp, depth).unwrap();
    f["truth"] = json!({"floor": fp, "depth": dp});
    f
}

/// The scene's floor in the camera's optical frame for the peer: n·p + d = 0 on the floor.
fn floor(s: &Scene) -> Value {
    let (n, d) = s.floor_plane_camera();
    json!({"normal": n, "d": d})
}

/// Hamilton product a ⊗ b of (x, y, z, w) quaternions.
fn qmul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The camera's optical frame in `base_footprint` (REP 103/105: x forward, y left, z up): `x_m`
/// ahead of the base, `height_m` up, pitched down by `pitch_down_deg`. The optical frame (z
/// forward, x right, y down) of a level camera is (−0.5, 0.5, −0.5, 0.5) in the base; pitching
/// down is a positive rotation about the base's y axis.
fn camera_tf(x_m: f64, height_m: f64, pitch_down_deg: f64) -> Value {
    let a = pitch_down_deg.to_radians() / 2.0;
    let q = qmul([0.0, a.sin(), 0.0, a.cos()], [-0.5, 0.5, -0.5, 0.5]);
    json!({"parent": "base_footprint", "child": "camera_optical_frame", "translation": [x_m, 0.0, height_m], "rotation": q})
}

/// The peer's findings for every joined triple: no contract error, one size for all three, the
/// LabelInfo class map; returns the joined triples.
fn check_contract(result: &Value, frames: usize, size: (usize, usize)) -> Vec<Value> {
    let info = &result["label_info"];
    assert!(!info.is_null(), "no LabelInfo reached the late-joining peer: {result}");
    assert_eq!(info["class_map"], json!([[0, "not_free"], [1, "free"]]));
    let joined = result["joined"].as_array().unwrap().clone();
    assert!(joined.len() >= frames, "{} of {frames} frames joined (mask + confidence + points on one stamp): {result}", joined.len());
    for j in &joined {
        assert_eq!(j["errors"], json!([]), "the layer would refuse this frame: {j}");
        let s = json!([size.0, size.1]);
        assert_eq!(j["size"], json!({"mask": s, "confidence": s, "points": s}), "{j}");
        assert_eq!(j["frame_ids"], json!(["camera_optical_frame", "camera_optical_frame", "camera_optical_frame"]));
        assert_eq!((j["point_step"].as_u64(), j["row_step"].as_u64()), (Some(12), Some(12 * size.0 as u64)), "{j}");
        let free = j["free_pixels"].as_u64().unwrap();
        assert!(free > 0 && free < (size.0 * size.1) as u64, "a degenerate mask proves little: {j}");
        if j["points_nan"].as_u64().unwrap() > 0 {
            assert_eq!(j["is_dense"], false, "{j}");
        }
    }
    joined
}

fn on_floor(j: &Value) -> f64 {
    j["free_on_floor_fraction"].as_f64().unwrap_or_else(|| panic!("no free point: {j}"))
}

/// RGB only (no model installed): the cloud is the mount's floor under every pixel below the
/// horizon. The mount comes from `/tf_static` when the peer publishes it, even when the
/// parameters say otherwise; without TF from the parameters; a bad transform is counted and the
/// parameters are used.
#[test]
fn rgb_only_cloud_lies_on_the_floor_of_the_tf_or_parameter_mount() {
    let name = "rgb_only_cloud_lies_on_the_floor_of_the_tf_or_parameter_mount";
    if !cyclonedds_available(name) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let models = empty_models(tmp.path());
    let s = scene(320, 240, 3);
    let frames = vec![frame(tmp.path(), &s, 10, None), frame(tmp.path(), &s, 11, None)];
    let base = Params { camera_info_topic: Some("/camera/camera_info".into()), ..Params::default() };
    let truth_params = Params {
        camera_height: Some(s.camera_height_m),
        camera_pitch: Some(s.pitch_down_deg),
        ..base.clone()
    };

    // 1. TF gives the true mount; the parameters (1.5 m, level) are wrong and must lose.
    let wrong = Params { camera_height: Some(1.5), camera_pitch: Some(0.0), ..base.clone() };
    let tf = camera_tf(0.2, s.camera_height_m as f64, s.pitch_down_deg as f64);
    let (r, stats) = run(tmp.path(), &models, domain(0), wrong.clone(),
        json!({"frames": frames, "floor": floor(&s), "floor_tolerance_m": 0.02, "max_range_m": 5.0, "tf_static": [tf]}));
    for j in check_contract(&r, 2, (320, 240)) {
        assert!(on_floor(&j) > 0.99, "TF mount: the free points are not on the scene's floor: {j}");
        assert!(j["points_beyond_range"] == 0 && j["points_nan"].as_u64().unwrap() > 0, "{j}");
    }
    let mount = stats.mount.clone().unwrap_or_default();
    assert!(mount.starts_with("tf base_footprint -> camera_optical_frame"), "{stats:?}");
    assert!(stats.clouds_published >= 2, "{stats:?}");
    assert_eq!(stats.warnings_of("bad_transform"), 0, "{stats:?}");

    // 2. No TF: the parameters' (true) mount.
    let (r, stats) = run(tmp.path(), &models, domain(1), truth_params.clone(),
        json!({"frames": frames, "floor": floor(&s), "floor_tolerance_m": 0.02, "max_range_m": 5.0}));
    for j in check_contract(&r, 2, (320, 240)) {
        assert!(on_floor(&j) > 0.99, "parameter mount: {j}");
    }
    assert!(stats.mount.clone().unwrap_or_default().starts_with("parameters"), "{stats:?}");

    // 3. The wrong parameters and no TF: the points miss the floor (the check can fail).
    let (r, _) = run(tmp.path(), &models, domain(2), wrong,
        json!({"frames": frames, "floor": floor(&s), "floor_tolerance_m": 0.02, "max_range_m": 5.0}));
    for j in check_contract(&r, 2, (320, 240)) {
        assert!(on_floor(&j) < 0.2, "a 1.5 m level mount put the points on a 0.6 m pitched camera's floor: {j}");
    }

    // 4. A transform with a NaN and one with a non-unit quaternion: counted, the parameters used.
    let mut nan = camera_tf(0.2, 0.6, 10.0);
    nan["translation"] = json!([0.2, "nan", 0.6]);
    let mut skew = camera_tf(0.2, 0.6, 10.0);
    skew["rotation"] = json!([0.0, 0.0, 0.0, 3.0]);
    skew["child"] = json!("camera_optical_frame");
    let (r, stats) = run(tmp.path(), &models, domain(3), truth_params,
        json!({"frames": frames, "floor": floor(&s), "floor_tolerance_m": 0.02, "max_range_m": 5.0, "tf_static": [nan, skew]}));
    for j in check_contract(&r, 2, (320, 240)) {
        assert!(on_floor(&j) > 0.99, "after a bad transform: {j}");
    }
    assert!(stats.warnings_of("bad_transform") >= 2, "{stats:?}");
    assert!(stats.mount.clone().unwrap_or_default().starts_with("parameters"), "{stats:?}");
}

/// Sensor depth, 16UC1 (mm) and 32FC1 (m): the cloud is the sensor's points, metric; the free
/// pixels' points lie on the scene's floor; `max_range` cuts the far ones.
#[test]
fn sensor_depth_cloud_is_metric_and_the_free_points_are_floor() {
    let name = "sensor_depth_cloud_is_metric_and_the_free_points_are_floor";
    if !cyclonedds_available(name) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let models = empty_models(tmp.path());
    for (i, enc) in ["16UC1", "32FC1"].into_iter().enumerate() {
        let s = scene(320, 240, 5 + i as u64);
        let frames = vec![with_truth(tmp.path(), frame(tmp.path(), &s, 20, Some(enc)), &s, 1), with_truth(tmp.path(), frame(tmp.path(), &s, 21, Some(enc)), &s, 1)];
        let params = Params {
            depth_topic: Some("/camera/depth/image_raw".into()),
            camera_info_topic: Some("/camera/camera_info".into()),
            camera_height: Some(s.camera_height_m),
            camera_pitch: Some(s.pitch_down_deg),
            max_range: 3.0,
            ..Params::default()
        };
        let (r, stats) = run(tmp.path(), &models, domain(4 + i as u16), params,
            json!({"frames": frames, "floor": floor(&s), "floor_tolerance_m": 0.03, "max_range_m": 3.0}));
        for j in check_contract(&r, 2, (320, 240)) {
            eprintln!("{enc}: {} free points, {:.3} on the floor, residual p50 {} m, {} NaN; true floor {:.4} on the floor, not-free depth error p50 {}", j["free_points"], on_floor(&j), j["free_residual_p50_m"], j["points_nan"], j["truth_floor_on_floor_fraction"], j["not_free_depth_rel_error_p50"]);
            // The sensor's points: the true floor is on the floor, the rest at the sensor's depth.
            assert!(j["truth_floor_on_floor_fraction"].as_f64().unwrap() > 0.999, "{enc}: {j}");
            assert!(j["not_free_depth_rel_error_p50"].as_f64().unwrap() < 0.01, "{enc}: {j}");
            // The labeller's free pixels (RGB-only geometry on sensor depth) are mostly floor.
            assert!(on_floor(&j) > 0.85, "{enc}: {j}");
            assert!(j["points_nan"].as_u64().unwrap() > 0, "{enc}: nothing beyond 3 m in a corridor scene? {j}");
        }
        assert!(stats.planes.get("fitted_metric").copied().unwrap_or(0) >= 1, "{stats:?}");
        // The plane fitted on exact depth agrees with the known mount: never rejected.
        assert!(stats.decisions.get("fitted").copied().unwrap_or(0) >= 2 && !stats.decisions.contains_key("rejected"), "{stats:?}");
        assert_eq!(stats.warnings_total(), 0, "{stats:?}");
    }
}

/// Monocular depth (the installed depth model; skipped without it): the relative depth scaled
/// so that the camera stands at its known height; the free points lie on the floor within 10 %
/// of the camera height on most free pixels. A decimation that does not divide the input is a
/// counted warning and all three outputs still share one (cropped) size.
#[test]
fn monocular_cloud_is_scaled_by_the_mount_and_decimation_keeps_one_size() {
    let name = "monocular_cloud_is_scaled_by_the_mount_and_decimation_keeps_one_size";
    if !cyclonedds_available(name) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let s = scene(640, 480, 9);
    let frames = vec![with_truth(tmp.path(), frame(tmp.path(), &s, 30, None), &s, 4), with_truth(tmp.path(), frame(tmp.path(), &s, 31, None), &s, 4)];
    let base = Params {
        camera_info_topic: Some("/camera/camera_info".into()),
        camera_height: Some(s.camera_height_m),
        camera_pitch: Some(s.pitch_down_deg),
        ..Params::default()
    };

    // Decimation 7 does not divide 320 × 240: cropped to 45 × 34, counted (RGB only: fast).
    let models = empty_models(tmp.path());
    let small = scene(320, 240, 9);
    let small_frames = vec![frame(tmp.path(), &small, 40, None)];
    let (r, stats) = run(tmp.path(), &models, domain(6), Params { decimation: 7, ..base.clone() },
        json!({"frames": small_frames, "floor": floor(&small), "floor_tolerance_m": 0.02, "max_range_m": 5.0}));
    check_contract(&r, 1, (45, 34));
    assert!(stats.warnings_of("bad_decimation") >= 1, "{stats:?}");

    let installed = freespace_labeller::models::default_models_dir();
    let roles = freespace_labeller::policy::RoleModels::installed(&installed);
    if roles.depth.is_none() {
        eprintln!("SKIP {name} (monocular part): no depth model installed in {} (scripts/setup.sh installs one)", installed.display());
        return;
    }
    let (r, stats) = run(tmp.path(), &installed, domain(7), Params { decimation: 4, ..base },
        json!({"frames": frames, "floor": floor(&s), "floor_tolerance_m": 0.1 * s.camera_height_m, "max_range_m": 5.0}));
    for j in check_contract(&r, 2, (160, 120)) {
        eprintln!("monocular: {} free points, {:.3} within {:.3} m of the floor, residual p50 {} m; true floor {:.3} on the floor, not-free depth error p50 {}", j["free_points"], on_floor(&j), 0.1 * s.camera_height_m, j["free_residual_p50_m"], j["truth_floor_on_floor_fraction"], j["not_free_depth_rel_error_p50"]);
        // The free pixels on the mount's floor (true here), the rest at the scaled depth.
        assert!(on_floor(&j) > 0.99, "monocular: {j}");
        assert!(j["not_free_depth_rel_error_p50"].as_f64().unwrap() < 0.5, "monocular depth scaled to the wrong size: {j}");
    }
    eprintln!("plane decisions: {:?}", stats.decisions);
}
