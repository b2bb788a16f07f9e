//! `freespace annotate` end to end on logs written by the independent `rosbags` library
//! (logs/fixtures/annotate_logs.py): procedural scene frames from core's renderer on
//! /camera/color/image_raw among laser, wheel, odometry, tf, rosout and empty topics, as a ROS 1
//! bag and a ROS 2 MCAP. The annotated MCAP is read back with rosbags (every message decoded with
//! its ros2msg schema), its masks must equal `freespace label`'s on the same frames byte for
//! byte, each output must carry its image's header and log time, and every input topic must be
//! there message for message (ROS 2: the same bytes; ROS 1: rosbags' own ROS 1 → CDR
//! conversion). Each frame's `/freespace/grid` decodes as `nav_msgs/OccupancyGrid` with the
//! image's header, and `--camera-info-topic` is read: the camera's own `CameraInfo` (equal to
//! the default field of view) leaves every output unchanged, one with half the focal length
//! changes the grids. Skipped with a `SKIP` line when rosbags cannot be imported.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use freespace_core::scene::{render, SceneParams};
use serde_json::{json, Value};

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../logs/fixtures/annotate_logs.py");
const IMAGE: &str = "/camera/color/image_raw";
const CAMERA_INFO: &str = "/camera/color/camera_info";
const WIDE_CAMERA_INFO: &str = "/camera/wide/camera_info";
const INPUT_TOPICS: [&str; 10] =
    [IMAGE, CAMERA_INFO, WIDE_CAMERA_INFO, "/camera/depth/image_raw", "/scan", "/joint_states", "/odom", "/tf", "/rosout", "/heartbeat"];

fn freespace(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_freespace")).args(args).env("RUST_BACKTRACE", "0").output().expect("run freespace")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// Runs the helper script; `false` (after a SKIP line) when rosbags is missing.
fn python(args: &[&str]) -> bool {
    match Command::new("python3").arg(SCRIPT).args(args).output() {
        Ok(o) if o.status.success() => true,
        Ok(o) if o.status.code() == Some(3) => {
            eprintln!("SKIP annotate: {}", String::from_utf8_lossy(&o.stderr).trim());
            false
        }
        Ok(o) => panic!("annotate_logs.py {args:?} failed: {}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => {
            eprintln!("SKIP annotate: python3 cannot be run ({e})");
            false
        }
    }
}

/// The installed models when there are some, else an empty folder (the RGB-only labeller):
/// the byte-equality check holds either way.
fn models_dir(tmp: &Path) -> PathBuf {
    let installed = freespace_labeller::models::default_models_dir();
    if installed.read_dir().is_ok_and(|mut d| d.next().is_some()) {
        installed
    } else {
        let empty = tmp.join("no-models");
        std::fs::create_dir_all(&empty).unwrap();
        empty
    }
}

/// Renders the frames, writes them as raw files (for rosbags) and PNGs (for `label`), and the
/// two logs; `None` when rosbags is missing.
fn logs(tmp: &Path) -> Option<(PathBuf, PathBuf)> {
    let (w, h) = (320, 240);
    let png_dir = tmp.join("frames");
    std::fs::create_dir_all(&png_dir).unwrap();
    let mut frames = Vec::new();
    for i in 0..3u64 {
        let scene = render(&SceneParams { width: w, height: h, seed: 40 + i, ..Default::default() });
        let raw = tmp.join(format!("frame{i}.rgb"));
        std::fs::write(&raw, scene.rgb.as_raw()).unwrap();
        image::RgbImage::from_raw(w as u32, h as u32, scene.rgb.as_raw().to_vec()).unwrap().save(png_dir.join(format!("frame{i}.png"))).unwrap();
        frames.push(json!({"file": raw, "width": w, "height": h, "sec": 1_700_000_000 + i, "nanosec": 125_000_000 + i, "frame_id": format!("camera_{i}")}));
    }
    // The camera's CameraInfo: the labeller's default field of view at this size (so the
    // outputs must equal those without it), in ROS's pixel-centre convention.
    let f_px = freespace_core::image::Intrinsics::default_for(w, h).fx_px as f64;
    let camera_info = json!({"f_px": f_px, "width": w, "height": h});
    let plan = tmp.join("plan.json");
    std::fs::write(&plan, serde_json::to_vec(&json!({ "frames": frames, "camera_info": camera_info })).unwrap()).unwrap();
    let dir = tmp.join("logs");
    if !python(&["write", plan.to_str().unwrap(), dir.to_str().unwrap()]) {
        return None;
    }
    Some((dir.join("drive.bag"), dir.join("drive.mcap")))
}

/// `freespace label`'s masks of the frames as class ids (its PNGs are 0/255).
fn label_masks(tmp: &Path, models: &Path) -> Vec<Vec<u8>> {
    let out = tmp.join("label");
    // `annotate` takes the ROS 2 node's defaults: the realtime profile.
    let o = freespace(&["label", tmp.join("frames").to_str().unwrap(), "--out", out.to_str().unwrap(), "--models", models.to_str().unwrap(), "--profile", "realtime"]);
    assert!(o.status.success(), "freespace label: {}", text(&o));
    (0..3).map(|i| image::open(out.join(format!("frame{i}.png"))).unwrap().into_luma8().into_raw().iter().map(|&v| (v > 127) as u8).collect()).collect()
}

/// `require_free`: the masks must be neither empty nor full (with depth and a semantic prior
/// installed; the degraded RGB-only labeller of an install without them finds no free space on
/// these small rendered frames, and the byte-for-byte comparison is then the check).
/// Returns the read-back result (`grids` holds each grid's cells digest).
fn check(log: &Path, annotated: &Path, want: &[Vec<u8>], tmp: &Path, require_free: bool) -> Value {
    let rb = tmp.join(format!("readback-{}", annotated.file_stem().unwrap().to_string_lossy()));
    assert!(python(&["read", log.to_str().unwrap(), annotated.to_str().unwrap(), rb.to_str().unwrap()]));
    let r: Value = serde_json::from_slice(&std::fs::read(rb.join("result.json")).unwrap()).unwrap();
    let name = log.display();
    // The input topics, message for message.
    for t in INPUT_TOPICS {
        let c = &r["copied"][t];
        assert!(c["input"].as_u64().unwrap() > 0, "{name}: {t} {c}");
        assert_eq!(c["output"], c["input"], "{name}: {t} {c}");
        assert_eq!(c["identical"], c["input"], "{name}: {t} differs from the input: {c}");
    }
    for (t, ty) in [
        ("/freespace/mask", "sensor_msgs/msg/Image"),
        ("/freespace/probability", "sensor_msgs/msg/Image"),
        ("/freespace/label_info", "vision_msgs/msg/LabelInfo"),
        ("/freespace/grid", "nav_msgs/msg/OccupancyGrid"),
        ("/freespace/confidence", "sensor_msgs/msg/Image"),
    ] {
        assert_eq!(r["topics"][t]["type"], ty, "{name}: {}", r["topics"]);
    }
    assert_eq!(r["topics"]["/rosout"]["type"], if log.extension().unwrap() == "bag" { "rosgraph_msgs/msg/Log" } else { "rcl_interfaces/msg/Log" });
    // Masks: the image's header and log time, `label`'s pixels.
    let (masks, images, probs) = (r["masks"].as_array().unwrap(), r["images"].as_array().unwrap(), r["probabilities"].as_array().unwrap());
    assert_eq!((masks.len(), images.len(), probs.len()), (3, 3, 3), "{name}");
    for (i, ((m, img), p)) in masks.iter().zip(images).zip(probs).enumerate() {
        for k in ["sec", "nanosec", "frame_id", "log_time"] {
            assert_eq!(m[k], img[k], "{name} frame {i}: mask {k}");
            assert_eq!(p[k], img[k], "{name} frame {i}: probability {k}");
        }
        assert_eq!(m["frame_id"], format!("camera_{i}"));
        assert_eq!((m["encoding"].as_str(), m["width"].as_u64(), m["height"].as_u64(), m["step"].as_u64()), (Some("mono8"), Some(320), Some(240), Some(320)));
        let got = std::fs::read(m["file"].as_str().unwrap()).unwrap();
        let diff = got.iter().zip(&want[i]).filter(|(a, b)| a != b).count();
        assert!(got == want[i], "{name} frame {i}: the annotated mask differs from freespace label's ({diff} of {} pixels)", want[i].len());
        let free = got.iter().filter(|&&v| v == 1).count();
        if require_free {
            assert!(free > 0 && free < got.len(), "{name} frame {i}: a degenerate mask ({free} free) proves little");
        }
        let prob = std::fs::read(p["file"].as_str().unwrap()).unwrap();
        assert!(prob.iter().zip(&got).all(|(&p, &c)| p == c * 255), "{name} frame {i}: probability is not the binary mask × 255");
        // Confidence in each pixel's own class, same header and size as the mask.
        let c = &r["confidences"][i];
        for k in ["sec", "nanosec", "frame_id", "log_time", "width", "height", "encoding"] {
            assert_eq!(c[k], m[k], "{name} frame {i}: confidence {k}");
        }
        let conf = std::fs::read(c["file"].as_str().unwrap()).unwrap();
        assert_eq!(conf.len(), got.len(), "{name} frame {i}");
    }
    // With --points: one organized cloud per frame, the mask's size and header.
    for (i, (pt, img)) in r["points"].as_array().unwrap().iter().zip(images).enumerate() {
        for k in ["sec", "nanosec", "frame_id", "log_time"] {
            assert_eq!(pt[k], img[k], "{name} frame {i}: points {k}");
        }
        assert_eq!((pt["width"].as_u64(), pt["height"].as_u64(), pt["point_step"].as_u64(), pt["row_step"].as_u64()), (Some(320), Some(240), Some(12), Some(3840)), "{name}: {pt}");
        assert_eq!(pt["fields"], json!([["x", 0, 7, 1], ["y", 4, 7, 1], ["z", 8, 7, 1]]), "{name}: {pt}");
        let nan = pt["nan"].as_u64().unwrap();
        assert!(nan < pt["points"].as_u64().unwrap(), "{name} frame {i}: no point at all: {pt}");
        assert_eq!(pt["is_dense"], nan == 0, "{name}: {pt}");
    }
    let info = r["label_info"].as_array().unwrap();
    assert_eq!(info.len(), 1, "{name}");
    assert_eq!(info[0]["class_map"], json!([[0, "not_free"], [1, "free"]]));
    assert_eq!(info[0]["threshold"].as_f64(), Some(0.5));
    assert_eq!(info[0]["log_time"], images[0]["log_time"]);
    // Grids: one per frame, the image's header and log time, the node's default geometry
    // (0.05 m cells, 5 m ahead × 4 m across), only free / occupied / unknown cells.
    let grids = r["grids"].as_array().unwrap();
    assert_eq!(grids.len(), 3, "{name}");
    for (i, (g, img)) in grids.iter().zip(images).enumerate() {
        for k in ["sec", "nanosec", "frame_id", "log_time"] {
            assert_eq!(g[k], img[k], "{name} frame {i}: grid {k}");
        }
        assert!((g["resolution"].as_f64().unwrap() - 0.05).abs() < 1e-6, "{name}: {g}");
        let (gw, gh) = (g["width"].as_u64().unwrap(), g["height"].as_u64().unwrap());
        assert_eq!((gw, gh), (100, 80), "{name} frame {i}: a {gw}x{gh} grid is not 5 m x 4 m at 0.05 m");
        assert_eq!(g["cells"].as_u64(), Some(gw * gh), "{name} frame {i}");
        let (free, occ, unk) = (g["free"].as_u64().unwrap(), g["occupied"].as_u64().unwrap(), g["unknown"].as_u64().unwrap());
        assert_eq!(free + occ + unk, gw * gh, "{name} frame {i}: values other than 0, 100, -1");
        if require_free {
            // The grid marks what free pixels see (unknown behind obstacles), so a mask without
            // free space (the degraded RGB-only labeller) leaves it all unknown.
            assert!(unk < gw * gh, "{name} frame {i}: nothing of the floor seen");
            assert!(free > 0, "{name} frame {i}: free pixels but no free cell");
        }
    }
    r
}

/// The grids' cell digests of a read-back result.
fn grid_digests(r: &Value) -> Vec<String> {
    r["grids"].as_array().unwrap().iter().map(|g| g["digest"].as_str().unwrap().to_string()).collect()
}

#[test]
fn annotated_logs_read_back_with_rosbags_and_match_freespace_label() {
    let tmp = tempfile::tempdir().unwrap();
    let Some((bag, mcap)) = logs(tmp.path()) else { return };
    let models = models_dir(tmp.path());
    eprintln!("models: {}", models.display());
    let want = label_masks(tmp.path(), &models);
    let missing = freespace_labeller::policy::RoleModels::installed(&models).missing();
    if !missing.is_empty() {
        eprintln!("NOTE annotated_logs_read_back_with_rosbags_and_match_freespace_label: no depth or semantic prior in {}: masks compared byte for byte, not checked for free space", models.display());
    }
    let annotate = |log: &Path, jobs: &str, camera_info: Option<&str>| {
        let tag = format!("{}-{}", log.extension().unwrap().to_string_lossy(), camera_info.map_or("none", |c| c.split('/').nth(2).unwrap_or("x")));
        let out = tmp.path().join(format!("annotated-{tag}.mcap"));
        // The scenes' camera mount, known, so that each frame's ground is its own (an unknown
        // mount is smoothed over frames, which `--jobs 1` does and `--jobs 2` cannot).
        let (height, pitch) = (SceneParams::default().camera_height_m.to_string(), SceneParams::default().pitch_down_deg.to_string());
        let mut args = vec!["annotate", log.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", IMAGE, "--models", models.to_str().unwrap(), "--jobs", jobs, "--camera-height", &height, "--camera-pitch", &pitch];
        if camera_info.is_none() {
            args.push("--points");
        }
        if let Some(c) = camera_info {
            args.extend(["--camera-info-topic", c]);
        }
        let o = freespace(&args);
        let t = text(&o);
        assert!(o.status.success(), "freespace annotate {}: {t}", log.display());
        assert!(t.contains("3 frames annotated of 3") && t.contains("3 occupancy grids written, 0 frames without a grid"), "{t}");
        assert!(t.contains("labelled with method auto, profile realtime") && t.contains("the ros 2 node's defaults"), "{t}");
        if let Some(c) = camera_info {
            assert!(t.contains(&format!("{c}: 3 camera info messages, 0 frames labelled with the default field of view")), "{t}");
        }
        out
    };
    // The ROS 1 bag with the camera's CameraInfo (= the default field of view), the MCAP without.
    let with_info = check(&bag, &annotate(&bag, "2", Some(CAMERA_INFO)), &want, tmp.path(), missing.is_empty());
    let without = check(&mcap, &annotate(&mcap, "1", None), &want, tmp.path(), missing.is_empty());
    assert_eq!(grid_digests(&with_info), grid_digests(&without), "the camera's own CameraInfo changed the grids");
    assert_eq!((with_info["points"].as_array().unwrap().len(), without["points"].as_array().unwrap().len()), (0, 3), "/freespace/points only with --points");
    // Half the focal length: another floor footprint, so other grids (the intrinsics are used).
    let wide = annotate(&mcap, "1", Some(WIDE_CAMERA_INFO));
    let rb = tmp.path().join("readback-wide");
    assert!(python(&["read", mcap.to_str().unwrap(), wide.to_str().unwrap(), rb.to_str().unwrap()]));
    let r: Value = serde_json::from_slice(&std::fs::read(rb.join("result.json")).unwrap()).unwrap();
    let (a, b) = (grid_digests(&without), grid_digests(&r));
    assert_eq!(b.len(), 3);
    // (Without free space the grids are all unknown whatever the intrinsics.)
    if missing.is_empty() {
        assert!(a.iter().zip(&b).all(|(x, y)| x != y), "a CameraInfo with half the focal length left a grid unchanged");
    }
}

#[test]
fn a_missing_or_ambiguous_image_topic_is_a_one_line_error() {
    let tmp = tempfile::tempdir().unwrap();
    let Some((bag, mcap)) = logs(tmp.path()) else { return };
    let out = tmp.path().join("out.mcap");
    for log in [&bag, &mcap] {
        let o = freespace(&["annotate", log.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", "/camera/rgb/image_raw"]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "not one line: {err}");
        let l = lines[0];
        for want in [&log.display().to_string(), "/camera/rgb/image_raw", IMAGE, "/scan", "--image-topic"] {
            assert!(l.contains(want), "{want:?} missing from: {l}");
        }
        // Two image topics and no flag: which ones, and the fix.
        let o = freespace(&["annotate", log.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.contains(IMAGE) && err.contains("/camera/depth/image_raw") && err.contains("--image-topic"), "{err}");
        assert!(!out.exists(), "an output was written for a failed run");
        // A camera-info topic that is not a CameraInfo topic, a grid that cannot be made.
        let o = freespace(&["annotate", log.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", IMAGE, "--camera-info-topic", "/scan"]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.contains("\"/scan\"") && err.contains(CAMERA_INFO) && err.contains("--camera-info-topic"), "{err}");
        let o = freespace(&["annotate", log.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", IMAGE, "--grid-resolution", "0"]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.contains("grid"), "{err}");
        assert!(!out.exists(), "an output was written for a failed run");
    }
}

#[test]
fn unusable_depth_and_truncated_logs_are_reported_not_fatal() {
    let tmp = tempfile::tempdir().unwrap();
    let Some((bag, mcap)) = logs(tmp.path()) else { return };
    // The RGB-only labeller: fast, and enough for these paths.
    let models = tmp.path().join("no-models");
    std::fs::create_dir_all(&models).unwrap();
    let (m, out) = (models.to_str().unwrap(), tmp.path().join("out.mcap"));
    // The depth topic holds 2x2 frames: each is rejected (counted), so no image finds a depth.
    let o = freespace(&["annotate", bag.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", IMAGE, "--depth-topic", "/camera/depth/image_raw", "--models", m]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("0 frames annotated of 3") && t.contains("3 without depth") && t.contains("bad_size"), "{t}");
    // A bag written by rosbags keeps its connection records in the index at the end: cut, it
    // has no topics left, which the error says.
    let bytes = std::fs::read(&bag).unwrap();
    let cut = tmp.path().join("cut.bag");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 4]).unwrap();
    let o = freespace(&["annotate", cut.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", IMAGE, "--models", m]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("cut.bag") && t.contains("listing stopped early") && t.contains("truncated"), "{t}");
    // An MCAP cut at 3/4 (rosbags writes channels into the chunks): the frames before the break
    // are annotated, exit code 1.
    let bytes = std::fs::read(&mcap).unwrap();
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 4]).unwrap();
    let o = freespace(&["annotate", cut.to_str().unwrap(), "--out", out.to_str().unwrap(), "--image-topic", IMAGE, "--models", m]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("corrupt") && t.contains("cut.mcap"), "{t}");
    assert!(!t.contains("0 frames annotated"), "nothing annotated before the break: {t}");
    // The output is a finished MCAP (summary written) with the masks of those frames.
    let listing = freespace_logs::list_topics(&out).unwrap();
    assert!(listing.error.is_none(), "{:?}", listing.error);
    let masks = listing.topics.iter().find(|t| t.topic == "/freespace/mask").and_then(|t| t.count);
    assert!(masks.is_some_and(|n| n >= 1), "{:?}", listing.topics);
}
