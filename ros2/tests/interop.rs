//! Interoperability with an independent DDS implementation: Eclipse Cyclone DDS (PyPI
//! `cyclonedds`, driven by tests/ros2_interop.py) publishes `sensor_msgs/Image` (and
//! `CameraInfo`) frames to the node and reads `~/mask`, the latched `~/label_info`, `~/grid`
//! and `/diagnostics` back, on loopback only, in a domain of its own. Skipped (with a `SKIP` line) when `cyclonedds` cannot be imported, unless
//! FREESPACE_REQUIRE_ROS2_INTEROP=1.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use freespace_core::image::RgbImage;
use freespace_core::scene::{render, SceneParams};
use freespace_ros2::node::{self, grid_for, label_request, NodeConfig};
use freespace_ros2::params::Params;
use freespace_labeller::label::Labeller;
use freespace_labeller::policy::labeller_config;
use serde_json::{json, Value};

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_interop.py");

mod common;

/// Whether the interop tests can run; `false` means skip (after printing why).
fn cyclonedds_available(name: &str) -> bool {
    common::cyclonedds_available(SCRIPT, name)
}

/// A domain of this test run, 100–199 (clear of domain 0 and of a parallel run with another
/// pid); `offset` 0 or 1 keeps this file's two tests apart.
fn domain(offset: u16) -> u16 {
    100 + (std::process::id() % 50) as u16 * 2 + offset
}

fn config(models: &Path, domain_id: u16, params: Params) -> NodeConfig {
    NodeConfig {
        params: Params { models: Some(models.to_path_buf()), stats_period_s: 0.0, ..params },
        remaps: Vec::new(),
        domain_id,
        networks: vec!["127.0.0.1".parse().unwrap()],
    }
}

/// Runs the script on `plan`; returns result.json.
fn run_script(dir: &Path, plan: &Value) -> Value {
    let status = common::run_peer(SCRIPT, dir, plan, Duration::from_secs(90)).unwrap_or_else(|e| panic!("the Cyclone DDS script: {e}"));
    assert!(status.success(), "the Cyclone DDS script failed: {status}");
    common::result(dir)
}

fn write_rgb(dir: &Path, name: &str, rgb: &RgbImage) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, rgb.as_raw()).unwrap();
    p
}

#[allow(clippy::too_many_arguments)]
fn raw_image(topic: &str, file: &Path, w: usize, h: usize, encoding: &str, step: usize, sec: i32, frame_id: &str) -> Value {
    json!({"topic": topic, "kind": "raw", "file": file, "width": w, "height": h, "encoding": encoding,
           "step": step, "sec": sec, "nanosec": 250_000_000, "frame_id": frame_id})
}

fn mask_of(result: &Value, sec: i32) -> Option<&Value> {
    result["masks"].as_array().unwrap().iter().find(|m| m["sec"] == sec && m["nanosec"] == 250_000_000)
}

fn grid_of(result: &Value, sec: i32) -> Option<&Value> {
    result["grids"].as_array().unwrap().iter().find(|m| m["sec"] == sec && m["nanosec"] == 250_000_000)
}

/// A received OccupancyGrid's header and info as configured: the input's stamp and frame, the
/// default 0.05 m cells over 5 m × 4 m (100 × 80), only −1/0/100, and some free cells.
fn check_grid(g: &Value, sec: i32, frame_id: &str) {
    assert_eq!(g["frame_id"], frame_id);
    assert_eq!(g["map_load_time"], json!([sec, 250_000_000]));
    assert!((g["resolution"].as_f64().unwrap() - 0.05).abs() < 1e-6, "{g}");
    assert_eq!((g["width"].as_u64(), g["height"].as_u64(), g["len"].as_u64()), (Some(100), Some(80), Some(8000)), "{g}");
    let counts = g["counts"].as_object().unwrap();
    assert!(counts.keys().all(|k| ["-1", "0", "100"].contains(&k.as_str())), "values other than -1, 0, 100: {g}");
    assert!(counts.get("0").and_then(|v| v.as_u64()).unwrap_or(0) > 0, "no free cell for a frame with floor in view: {g}");
    let q: Vec<f64> = g["orientation"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-4, "not a unit quaternion: {g}");
}

/// The last DiagnosticArray received: one status named after the node, with the counters.
fn last_status(result: &Value) -> &Value {
    let diags = result["diagnostics"].as_array().unwrap();
    let last = diags.last().unwrap_or_else(|| panic!("no /diagnostics received: {result}"));
    let st = &last["status"][0];
    assert!(st["name"].as_str().unwrap().starts_with("/freespace:"), "{st}");
    assert_eq!(st["hardware_id"], "freespace");
    for key in ["received", "processed", "published", "dropped_busy", "dropped_no_depth_match", "warnings", "latency.total.p50_ms", "latency.label.p95_ms"] {
        assert!(st["values"].get(key).is_some(), "no {key} in {st}");
    }
    st
}

fn counter(status: &Value, key: &str) -> u64 {
    status["values"][key].as_str().unwrap().parse().unwrap()
}

/// GET /metrics from the node's listener.
fn metrics(addr: std::net::SocketAddr) -> String {
    let mut c = std::net::TcpStream::connect(("127.0.0.1", addr.port())).unwrap();
    c.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
    let mut s = String::new();
    c.read_to_string(&mut s).unwrap();
    assert!(s.starts_with("HTTP/1.1 200 OK"), "{s}");
    s
}

fn check_label_info(result: &Value) {
    let infos = result["label_info"].as_array().unwrap();
    assert!(!infos.is_empty(), "no LabelInfo received (transient local)");
    let i = &infos[0];
    assert_eq!(i["class_map"], json!([[0, "not_free"], [1, "free"]]));
    assert_eq!(i["threshold"].as_f64(), Some(0.5));
}

/// The installed models when the default ones are there, else an empty folder (RGB-only
/// labeller): the byte-equality check holds either way.
fn models_dir(tmp: &Path) -> PathBuf {
    let installed = freespace_labeller::models::default_models_dir();
    if installed.is_dir() {
        eprintln!("models: {}", installed.display());
        installed
    } else {
        let empty = tmp.join("no-models");
        std::fs::create_dir_all(&empty).unwrap();
        eprintln!("models: none installed, RGB-only labeller");
        empty
    }
}

#[test]
fn masks_over_cyclonedds_equal_freespace_label() {
    let name = "masks_over_cyclonedds_equal_freespace_label";
    if !cyclonedds_available(name) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let models = models_dir(tmp.path());
    let (w, h) = (640, 480);
    let scenes: Vec<_> = (0..3).map(|seed| render(&SceneParams { width: w, height: h, seed, ..Default::default() })).collect();
    // The scenes' camera mount, known: each frame's ground is then decided on its own (an unknown
    // mount smooths the fitted floor over frames, so the node's grid would depend on the order).
    let params = Params {
        metrics_port: Some(0),
        camera_height: Some(scenes[0].camera_height_m),
        camera_pitch: Some(scenes[0].pitch_down_deg),
        ..Params::default()
    };
    let frames: Vec<RgbImage> = scenes.into_iter().map(|s| s.rgb).collect();

    // What `freespace label --profile realtime` gives for these frames (the node's default
    // profile): the same policy request and labeller.
    let request = label_request(&params).unwrap();
    assert_eq!(request.profile, freespace_labeller::policy::Profile::Realtime);
    let resolved = labeller_config(&models, &request).unwrap();
    let mut labeller = Labeller::from_models_dir(&models, resolved.config).unwrap();
    let labelled: Vec<_> = frames.iter().map(|f| labeller.label(f, None).unwrap()).collect();
    let expected: Vec<Vec<u8>> = labelled.iter().map(|l| l.mask.as_slice().iter().map(|&b| b as u8).collect()).collect();
    // And the grid the node makes of each (same function, same labeller output).
    let expected_grids: Vec<Vec<u8>> = labelled
        .iter()
        .map(|l| grid_for(&params, &l.mask, Some(l), None).unwrap().cells.iter().map(|&c| c as u8).collect())
        .collect();
    drop(labeller);

    let running = node::start(config(&models, domain(0), params)).unwrap();
    assert_eq!(running.topics.mask, "/freespace/mask");
    let steps: Vec<Value> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let file = write_rgb(tmp.path(), &format!("frame{i}.rgb"), f);
            let sec = 1000 + i as i32;
            json!({"messages": [raw_image("/camera/image_raw", &file, w, h, "rgb8", w * 3, sec, &format!("camera_{i}"))],
                   "await": {"sec": sec, "nanosec": 250_000_000}})
        })
        .collect();
    let result = run_script(
        tmp.path(),
        &json!({"domain": domain(0), "timeout_s": 60, "mask_topic": "/freespace/mask",
                "label_info_topic": "/freespace/label_info", "grid_topic": "/freespace/grid",
                "diagnostics_topic": "/diagnostics", "linger_s": 2.5, "steps": steps}),
    );
    let stats = running.stats();
    let prometheus = metrics(running.metrics_addr.expect("metrics_port 0 gives an address"));
    running.stop().unwrap();
    eprintln!("node: {}", stats.line());
    for (i, want) in expected.iter().enumerate() {
        let sec = 1000 + i as i32;
        let m = mask_of(&result, sec).unwrap_or_else(|| panic!("no mask stamped {sec}.25 received: {result}"));
        assert_eq!(m["frame_id"], format!("camera_{i}"));
        assert_eq!((m["width"].as_u64(), m["height"].as_u64(), m["step"].as_u64()), (Some(w as u64), Some(h as u64), Some(w as u64)));
        assert_eq!(m["encoding"], "mono8");
        let got = std::fs::read(m["file"].as_str().unwrap()).unwrap();
        assert!(got == *want, "frame {i}: the mask over DDS differs from freespace label's ({} of {} pixels)", got.iter().zip(want).filter(|(a, b)| a != b).count(), want.len());
        let free = want.iter().filter(|&&v| v == 1).count();
        assert!(free > 0 && free < want.len(), "frame {i}: a degenerate mask ({free} free pixels) proves little");
        let g = grid_of(&result, sec).unwrap_or_else(|| panic!("no grid stamped {sec}.25 received: {result}"));
        check_grid(g, sec, &format!("camera_{i}"));
        let cells = std::fs::read(g["file"].as_str().unwrap()).unwrap();
        assert!(cells == expected_grids[i], "frame {i}: the grid over DDS differs from grid_for on the labeller's output");
    }
    check_label_info(&result);
    let st = last_status(&result);
    assert!(st["level"] == 0 || st["level"] == 1, "{st}");
    assert!(counter(st, "processed") >= 3 && counter(st, "published") >= 3 && counter(st, "received") >= 3, "{st}");
    assert_eq!(counter(st, "warnings"), 0, "{st}");
    // What labels the frames and where the camera stands, named in /diagnostics.
    assert!(st["values"]["engine"].as_str().unwrap_or("").starts_with("method auto, profile realtime"), "{st}");
    assert!(st["values"]["mount"].as_str().unwrap_or("").starts_with("parameters: 0.600 m, pitch 10.0 deg"), "{st}");
    for line in [
        format!("freespace_ros2_masks_published_total {}", stats.published),
        format!("freespace_ros2_grids_published_total {}", stats.grids_published),
        format!("freespace_ros2_images_received_total {}", stats.received),
        format!("freespace_ros2_frames_dropped_total{{reason=\"busy\"}} {}", stats.dropped_busy),
    ] {
        assert!(prometheus.lines().any(|l| l == line), "no '{line}' in /metrics:\n{prometheus}");
    }
    assert!(prometheus.contains("freespace_stage_duration_seconds_count{stage=\"label\"}"), "{prometheus}");
    assert!(stats.published >= 3 && stats.grids_published >= 3, "{stats:?}");
    assert_eq!(stats.warnings.values().sum::<u64>(), 0, "{stats:?}");
}

#[test]
fn bad_input_is_counted_and_the_next_frame_processed() {
    let name = "bad_input_is_counted_and_the_next_frame_processed";
    if !cyclonedds_available(name) {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // RGB-only with sensor depth: fast, and exercises the depth pairing.
    let models = tmp.path().join("no-models");
    std::fs::create_dir_all(&models).unwrap();
    let (w, h) = (160, 120);
    let scene = render(&SceneParams { width: w, height: h, seed: 7, ..Default::default() });
    let rgb = write_rgb(tmp.path(), "good.rgb", &scene.rgb);
    let mm: Vec<u8> = scene.depth.as_slice().iter().flat_map(|&m| ((m * 1000.0).round().clamp(0.0, 65535.0) as u16).to_le_bytes()).collect();
    let depth = tmp.path().join("good.depth");
    std::fs::write(&depth, &mm).unwrap();
    let small_depth = tmp.path().join("small.depth");
    std::fs::write(&small_depth, vec![0x10u8; 32 * 32 * 2]).unwrap();
    let short = tmp.path().join("short.rgb");
    std::fs::write(&short, vec![0u8; 100]).unwrap();

    let img = "/camera/image_raw";
    let dep = "/camera/depth/image_raw";
    let cinfo = "/camera/camera_info";
    let k = scene.intrinsics;
    // ROS puts pixel centres at integers: cx = this crate's cx − 0.5.
    let good_k = json!([k.fx_px, 0, k.cx_px - 0.5, 0, k.fy_px, k.cy_px - 0.5, 0, 0, 1]);
    let info = |sec: i32, kk: &Value| json!({"topic": cinfo, "kind": "camera_info", "width": w, "height": h, "k": kk, "sec": sec, "nanosec": 0, "frame_id": "cam"});
    let good = |sec: i32| {
        json!({"messages": [info(sec, &good_k), raw_image(dep, &depth, w, h, "16UC1", w * 2, sec, "depth"), raw_image(img, &rgb, w, h, "rgb8", w * 3, sec, "cam")],
               "await": {"sec": sec, "nanosec": 250_000_000}})
    };
    let bad = |m: Value| json!({"messages": [m.clone(), m.clone(), m], "gap_s": 0.05});
    let d = domain(1);
    let params = Params { depth_topic: Some(dep.into()), camera_info_topic: Some(cinfo.into()), ..Params::default() };
    let running = node::start(config(&models, d, params)).unwrap();
    let result = run_script(
        tmp.path(),
        &json!({"domain": d, "timeout_s": 60, "mask_topic": "/freespace/mask", "label_info_topic": "/freespace/label_info",
                "grid_topic": "/freespace/grid", "diagnostics_topic": "/diagnostics", "linger_s": 1.5,
                "steps": [
                    good(100),
                    bad(raw_image(img, &rgb, w, h / 2, "yuv9", w * 2, 101, "cam")),
                    bad(raw_image(img, &rgb, w, h, "rgb8", w * 3 - 1, 102, "cam")),
                    bad(raw_image(img, &short, w, h, "bgr8", w * 3, 103, "cam")),
                    bad(raw_image(img, &short, 0, 0, "rgb8", 0, 104, "cam")),
                    bad(raw_image(img, &short, 20000, 20000, "rgb8", 60000, 105, "cam")),
                    bad(raw_image(dep, &short, w, h, "16UC1", w * 2, 106, "depth")),
                    {"messages": [raw_image(dep, &small_depth, 32, 32, "16UC1", 64, 107, "depth"), raw_image(img, &rgb, w, h, "rgb8", w * 3, 107, "cam")], "gap_s": 0.1, "await": {"sec": 107, "nanosec": 250_000_000}},
                    bad(info(108, &json!([0, 0, 0, 0, 0, 0, 0, 0, 0]))),
                    bad(info(109, &json!([f64::MAX, 0, 1e30, 0, -5.0, 0, 0, 0, 1]))),
                    good(110),
                ]}),
    );
    let stats = running.stats();
    running.stop().unwrap();
    eprintln!("node (raw): {}", stats.line());
    assert!(mask_of(&result, 100).is_some(), "first good frame: {result}");
    assert!(mask_of(&result, 110).is_some(), "the good frame after the bad ones was not processed: {stats:?}");
    for kind in ["bad_encoding", "bad_layout", "bad_size", "depth_size_mismatch"] {
        assert!(stats.warnings_of(kind) >= 1, "no {kind} warning counted: {stats:?}");
    }
    assert!(stats.warnings_of("bad_layout") >= 2, "step and data-length mismatches: {stats:?}");
    assert!(stats.warnings_of("bad_camera_info") >= 2, "uncalibrated and absurd CameraInfo: {stats:?}");
    assert!(stats.camera_info_received >= 4, "{stats:?}");
    // Sensor depth: the grid lies on the plane the labeller fitted on it, in metres.
    for sec in [100, 110] {
        check_grid(grid_of(&result, sec).unwrap_or_else(|| panic!("no grid for good frame {sec}: {result}")), sec, "cam");
    }
    assert!(stats.planes.get("fitted_metric").copied().unwrap_or(0) >= 1, "{stats:?}");
    // Diagnostics said so: WARN in a period with rejected frames, the counts by kind.
    let diags = result["diagnostics"].as_array().unwrap();
    assert!(diags.iter().any(|d| d["status"][0]["level"] == 1), "no WARN status after bad frames: {diags:?}");
    let st = last_status(&result);
    assert_eq!(counter(st, "warnings"), stats.warnings_total(), "{st} vs {stats:?}");
    assert!(counter(st, "warnings.bad_encoding") >= 1 && counter(st, "warnings.bad_camera_info") >= 2, "{st}");
    assert!(stats.warnings_of("bad_size") >= 2, "zero-size and huge: {stats:?}");
    for sec in 101..=106 {
        assert!(mask_of(&result, sec).is_none(), "a mask was published for bad frame {sec}");
        assert!(grid_of(&result, sec).is_none(), "a grid was published for bad frame {sec}");
    }
    // A depth image of another size is counted, and its frame is labelled without it.
    assert!(mask_of(&result, 107).is_some(), "the frame whose depth has another size was not labelled: {stats:?}");
    check_label_info(&result);

    // CompressedImage: a truncated JPEG is a warning, the next JPEG a mask.
    let mut jpeg = Vec::new();
    image::RgbImage::from_raw(w as u32, h as u32, scene.rgb.as_raw().to_vec())
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
        .unwrap();
    let jpeg_file = tmp.path().join("good.jpg");
    std::fs::write(&jpeg_file, &jpeg).unwrap();
    let topic = "/camera/image_raw/compressed";
    let compressed = |sec: i32, truncate: Option<usize>| {
        let mut m = json!({"topic": topic, "kind": "compressed", "file": jpeg_file, "format": "jpeg", "sec": sec, "nanosec": 250_000_000, "frame_id": "cam"});
        if let Some(t) = truncate {
            m["truncate"] = json!(t);
        }
        m
    };
    let d = domain(1);
    let running = node::start(config(&models, d, Params { compressed: true, ..Params::default() })).unwrap();
    assert_eq!(running.topics.image, topic);
    let result = run_script(
        tmp.path(),
        &json!({"domain": d, "timeout_s": 60, "mask_topic": "/freespace/mask", "label_info_topic": "/freespace/label_info",
                "steps": [
                    {"messages": [compressed(200, None)], "await": {"sec": 200, "nanosec": 250_000_000}},
                    bad(compressed(201, Some(jpeg.len() / 3))),
                    bad(compressed(202, Some(0))),
                    {"messages": [compressed(210, None)], "await": {"sec": 210, "nanosec": 250_000_000}},
                ]}),
    );
    let stats = running.stats();
    running.stop().unwrap();
    eprintln!("node (compressed): {}", stats.line());
    assert!(mask_of(&result, 210).is_some(), "the JPEG after the truncated ones was not processed: {stats:?}");
    assert!(stats.warnings_of("bad_compressed") >= 2, "truncated and empty JPEGs: {stats:?}");
    assert!(mask_of(&result, 201).is_none() && mask_of(&result, 202).is_none());
}
