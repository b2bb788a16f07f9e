//! `freespace serve` end to end over real TCP: the binary is started on a free port with a
//! temporary models directory, and requests are raw HTTP/1.1 (no client library).
//!
//! - happy path: a generated scene with sensor depth and its label; the IoU in the response
//!   equals `freespace_core::metrics` on the returned mask; `Accept: image/png`;
//! - error corpus: ≥ 200 malformed uploads, every one a 4xx with a JSON error, server healthy after;
//! - overload: one worker, queue of one, concurrent clients → some 503 + Retry-After, no other
//!   failure; SIGTERM while a request runs finishes it;
//! - `method=model` with a generated fixture segmenter (needs ONNX Runtime; skips without).


mod common;

use std::io::Read as _;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine as _;
use common::*;
use freespace_core::image::{Mask, RgbImage};
use freespace_core::metrics::confusion;
use image::codecs::jpeg::JpegEncoder;
use image::{ExtendedColorType, ImageEncoder};
use serde_json::Value;

#[test]
fn happy_path_with_sensor_depth_and_label() {
    let s = start(empty_models(), &["--workers", "1"]);
    let sc = scene(320, 240, 3);
    let (img, lab, dep) = (rgb_png(&sc.rgb), mask_png(&sc.free), depth_png(&sc.depth));
    let r = post(
        s.addr,
        &[
            Part::File("image", &img),
            Part::File("label", &lab),
            Part::File("depth", &dep),
            Part::Text("method", "auto"),
        ],
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert!(r.header("x-request-id").is_some());
    let j = r.json();
    assert_eq!((j["width"].as_u64(), j["height"].as_u64()), (Some(320), Some(240)));
    assert_eq!(j["method"], "auto");
    assert!(
        j["models"]
            .as_array()
            .is_some_and(|m| m.iter().any(|v| v == "sensor depth")),
        "{}",
        j["models"]
    );
    let mask = decode_mask(j["mask_png"].as_str().expect("mask_png"));
    assert_eq!((mask.width(), mask.height()), (320, 240));
    let c = confusion(&mask, &sc.free, None).expect("confusion");
    let got = j["metrics"]["iou"].as_f64().expect("iou");
    assert!(
        (got - c.iou()).abs() < 1e-12,
        "response iou {got} vs recomputed {}",
        c.iou()
    );
    assert!((j["metrics"]["precision"].as_f64().unwrap_or(-1.0) - c.precision()).abs() < 1e-12);
    assert!((j["metrics"]["recall"].as_f64().unwrap_or(-1.0) - c.recall()).abs() < 1e-12);
    assert!(got > 0.8, "iou {got}");
    assert!((j["free_fraction"].as_f64().unwrap_or(-1.0) - mask.fraction()).abs() < 1e-12);
    for k in ["decode_ms", "pipeline_ms", "encode_ms", "total_ms", "queue_ms"] {
        assert!(
            j["timings_ms"][k].as_f64().is_some_and(|v| v >= 0.0),
            "{k}: {}",
            j["timings_ms"]
        );
    }
    let d = &j["depth"];
    assert_eq!((d["scale"].as_str(), d["unit"].as_str()), (Some("metric"), Some("mm")));
    let dpng = base64::engine::general_purpose::STANDARD
        .decode(d["png"].as_str().unwrap_or(""))
        .expect("depth b64");
    let dimg = image::load_from_memory(&dpng).expect("depth png");
    assert!(matches!(dimg, image::DynamicImage::ImageLuma16(_)));
    assert_eq!(
        (dimg.width() as u64, dimg.height() as u64),
        (d["width"].as_u64().unwrap_or(0), d["height"].as_u64().unwrap_or(0))
    );

    // Ignore value: label 128 pixels are not scored.
    let mut lab2 = sc.free.to_u8();
    for v in lab2.iter_mut().take(320 * 20) {
        *v = 128;
    }
    let lab2 = png(320, 240, &lab2, ExtendedColorType::L8);
    let r = post(
        s.addr,
        &[
            Part::File("image", &img),
            Part::File("label", &lab2),
            Part::File("depth", &dep),
            Part::Text("label_ignore", "128"),
        ],
    );
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["metrics"]["pixels"].as_u64(), Some(320 * 220));

    // Accept: image/png returns the same mask.
    let body = multipart(&[Part::File("image", &img), Part::File("depth", &dep)]);
    let r = post_with(
        s.addr,
        &format!("multipart/form-data; boundary={BOUNDARY}"),
        "image/png",
        &body,
    );
    assert_eq!(r.status, 200);
    assert_eq!(r.header("content-type"), Some("image/png"));
    let m2 = image::load_from_memory(&r.body).expect("png").to_luma8();
    assert_eq!(m2.as_raw(), &mask.to_u8());

    // JPEG photo, no depth (RGB-only fallback), and the other endpoints.
    let mut jpg = Vec::new();
    JpegEncoder::new_with_quality(&mut jpg, 90)
        .write_image(sc.rgb.as_raw(), 320, 240, ExtendedColorType::Rgb8)
        .expect("jpeg");
    let r = post(s.addr, &[Part::File("image", &jpg), Part::Text("k", "4")]);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert!(r.json()["depth"].is_null());
    assert_eq!(get(&s, "/healthz").0, 200);
    let (st, body) = get(&s, "/openapi.json");
    assert_eq!(st, 200);
    let api: Value = serde_json::from_slice(&body).expect("openapi json");
    assert!(api["paths"]["/segment"]["post"].is_object());
    let (st, body) = get(&s, "/metrics");
    assert_eq!(st, 200);
    let text = String::from_utf8_lossy(&body);
    assert!(
        text.contains("freespace_requests_total{route=\"/segment\",status=\"200\"}"),
        "{text}"
    );
    assert!(text.contains("freespace_stage_duration_seconds_bucket{stage=\"pipeline\""));
    assert!(text.contains("freespace_queue_depth 0"));
}

/// A JPEG with an EXIF APP1 segment whose Orientation tag is `orientation`.
fn jpeg_with_orientation(jpg: &[u8], orientation: u16) -> Vec<u8> {
    let mut tiff = Vec::new();
    tiff.extend_from_slice(b"II*\0");
    tiff.extend_from_slice(&8u32.to_le_bytes());
    tiff.extend_from_slice(&1u16.to_le_bytes()); // one IFD entry
    tiff.extend_from_slice(&0x0112u16.to_le_bytes()); // Orientation
    tiff.extend_from_slice(&3u16.to_le_bytes()); // SHORT
    tiff.extend_from_slice(&1u32.to_le_bytes());
    tiff.extend_from_slice(&orientation.to_le_bytes());
    tiff.extend_from_slice(&[0, 0]);
    tiff.extend_from_slice(&0u32.to_le_bytes()); // no next IFD
    let mut app1 = b"Exif\0\0".to_vec();
    app1.extend_from_slice(&tiff);
    let mut out = jpg[..2].to_vec(); // SOI
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(&app1);
    out.extend_from_slice(&jpg[2..]);
    out
}

#[test]
fn exif_orientation_is_applied() {
    let s = start(empty_models(), &["--workers", "1"]);
    let sc = scene(96, 64, 2);
    let mut jpg = Vec::new();
    JpegEncoder::new_with_quality(&mut jpg, 90)
        .write_image(sc.rgb.as_raw(), 96, 64, ExtendedColorType::Rgb8)
        .expect("jpeg");
    for (o, want) in [(1u16, (96u64, 64u64)), (6, (64, 96)), (8, (64, 96)), (3, (96, 64))] {
        let r = post(s.addr, &[Part::File("image", &jpeg_with_orientation(&jpg, o))]);
        assert_eq!(r.status, 200, "orientation {o}: {}", String::from_utf8_lossy(&r.body));
        let j = r.json();
        assert_eq!(
            (j["width"].as_u64().unwrap_or(0), j["height"].as_u64().unwrap_or(0)),
            want,
            "orientation {o}"
        );
    }
    // A label must match the oriented size.
    let r = post(
        s.addr,
        &[
            Part::File("image", &jpeg_with_orientation(&jpg, 6)),
            Part::File("label", &mask_png(&sc.free)),
        ],
    );
    assert_eq!(r.status, 422);
    assert_eq!(r.json()["error"], "size_mismatch");

    // `freespace label` reads the same JPEG turned the same way, and labels it identically.
    let dir = tempfile::tempdir().expect("tmp");
    let (photos, out) = (dir.path().join("in"), dir.path().join("out"));
    std::fs::create_dir_all(&photos).expect("mkdir");
    let rotated = jpeg_with_orientation(&jpg, 6);
    std::fs::write(photos.join("turned.jpg"), &rotated).expect("write");
    let models = empty_models();
    let st = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(["label"])
        .arg(&photos)
        .arg("--out")
        .arg(&out)
        .arg("--models")
        .arg(models.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("label");
    assert!(st.success());
    let cli = image::open(out.join("turned.png")).expect("mask").to_luma8();
    assert_eq!((cli.width(), cli.height()), (64, 96));
    let r = post(s.addr, &[Part::File("image", &rotated)]);
    let http = decode_mask(r.json()["mask_png"].as_str().expect("mask_png"));
    for y in 0..96 {
        for x in 0..64 {
            assert_eq!(cli.get_pixel(x as u32, y as u32)[0] > 0, http.get(x, y), "pixel {x},{y}");
        }
    }
}


#[test]
fn error_corpus_is_all_4xx_json_and_server_stays_healthy() {
    let s = start(
        empty_models(),
        &[
            "--workers",
            "2",
            "--max-pixels",
            "4000000",
            "--max-body-bytes",
            "2000000",
        ],
    );
    let sc = scene(64, 48, 5);
    let img = rgb_png(&sc.rgb);
    let mut jpg = Vec::new();
    JpegEncoder::new_with_quality(&mut jpg, 85)
        .write_image(sc.rgb.as_raw(), 64, 48, ExtendedColorType::Rgb8)
        .expect("jpeg");
    let lab = mask_png(&sc.free);
    let dep = depth_png(&sc.depth);
    // (description, expected status or 0 for "any 4xx", body parts / raw request)
    let mut cases: Vec<(String, u16, Vec<u8>, String)> = Vec::new();
    let mp = format!("multipart/form-data; boundary={BOUNDARY}");
    let mut add = |name: String, want: u16, parts: &[Part]| cases.push((name, want, multipart(parts), mp.clone()));
    for i in 1..70 {
        let cut = img.len() * i / 70;
        add(
            format!("png truncated at {cut}"),
            0,
            &[Part::File("image", &img[..cut])],
        );
    }
    for i in 1..40 {
        let cut = jpg.len() * i / 40;
        add(
            format!("jpeg truncated at {cut}"),
            0,
            &[Part::File("image", &jpg[..cut])],
        );
    }
    for i in 0..20usize {
        let junk: Vec<u8> = (0..(10 + i * 37)).map(|j| ((j * 7919 + i * 31) % 251) as u8).collect();
        add(format!("junk {i}"), 415, &[Part::File("image", &junk)]);
    }
    let magics: [(&str, &[u8]); 6] = [
        ("gif", b"GIF89a\x10\x00\x10\x00\x00\x00\x00;"),
        (
            "bmp",
            b"BM\x3e\x00\x00\x00\x00\x00\x00\x00\x3e\x00\x00\x00(\x00\x00\x00",
        ),
        ("webp", b"RIFF\x1a\x00\x00\x00WEBPVP8 \x0e\x00\x00\x00"),
        ("tiff", b"II*\x00\x08\x00\x00\x00\x00\x00"),
        ("text", b"hello, this is not an image"),
        ("html", b"<!doctype html><html></html>"),
    ];
    for (n, m) in magics {
        add(format!("wrong magic {n}"), 415, &[Part::File("image", m)]);
    }
    for (w, h) in [
        (100_000u32, 100_000u32),
        (1 << 30, 1),
        (1, 1 << 30),
        (3000, 3000),
        (65535, 65535),
    ] {
        add(
            format!("declared {w}x{h}"),
            413,
            &[Part::File("image", &png_with_dims(&img, w, h))],
        );
    }
    for (w, h) in [(0u32, 48u32), (64, 0), (0, 0)] {
        add(
            format!("declared {w}x{h}"),
            422,
            &[Part::File("image", &png_with_dims(&img, w, h))],
        );
    }
    for (w, h) in [(8usize, 8usize), (15, 100), (100, 3)] {
        let t = vec![128u8; w * h * 3];
        add(
            format!("tiny {w}x{h}"),
            422,
            &[Part::File("image", &png(w, h, &t, ExtendedColorType::Rgb8))],
        );
    }
    for (w, h) in [(63usize, 48usize), (64, 47), (32, 24), (128, 96), (48, 64)] {
        let l = png(w, h, &vec![255u8; w * h], ExtendedColorType::L8);
        add(
            format!("label {w}x{h}"),
            422,
            &[Part::File("image", &img), Part::File("label", &l)],
        );
        let d = png(w, h, &vec![7u8; w * h * 2], ExtendedColorType::L16);
        add(
            format!("depth {w}x{h}"),
            422,
            &[Part::File("image", &img), Part::File("depth", &d)],
        );
    }
    let d8 = png(64, 48, &vec![100u8; 64 * 48], ExtendedColorType::L8);
    let drgba = png(64, 48, &vec![100u8; 64 * 48 * 4], ExtendedColorType::Rgba8);
    let drgb16 = png(64, 48, &vec![100u8; 64 * 48 * 6], ExtendedColorType::Rgb16);
    let dla = png(64, 48, &vec![100u8; 64 * 48 * 2], ExtendedColorType::La8);
    for (n, d) in [
        ("8-bit gray", &d8),
        ("rgba", &drgba),
        ("16-bit rgb", &drgb16),
        ("gray+alpha", &dla),
        ("jpeg", &jpg),
    ] {
        add(
            format!("depth as {n}"),
            422,
            &[Part::File("image", &img), Part::File("depth", d)],
        );
    }
    for i in 1..10 {
        let cut = lab.len() * i / 10;
        add(
            format!("label truncated {cut}"),
            0,
            &[Part::File("image", &img), Part::File("label", &lab[..cut])],
        );
        let cut = dep.len() * i / 10;
        add(
            format!("depth truncated {cut}"),
            0,
            &[Part::File("image", &img), Part::File("depth", &dep[..cut])],
        );
    }
    add("empty image".into(), 422, &[Part::File("image", b"")]);
    add(
        "empty label".into(),
        422,
        &[Part::File("image", &img), Part::File("label", b"")],
    );
    add(
        "empty depth".into(),
        422,
        &[Part::File("image", &img), Part::File("depth", b"")],
    );
    add("no image".into(), 400, &[Part::File("label", &lab)]);
    add("no parts".into(), 400, &[]);
    add(
        "unknown field".into(),
        400,
        &[Part::File("image", &img), Part::Text("colour", "red")],
    );
    add(
        "duplicate image".into(),
        400,
        &[Part::File("image", &img), Part::File("image", &img)],
    );
    for (f, v) in [
        ("method", "magic"),
        ("method", ""),
        ("k", "0"),
        ("k", "1000"),
        ("k", "-3"),
        ("k", "two"),
        ("superpixels", "1"),
        ("superpixels", "9999999999999999999999"),
        ("label_ignore", "70000"),
        ("mode", "best"),
        ("include_depth", "maybe"),
    ] {
        add(format!("{f}={v}"), 422, &[Part::File("image", &img), Part::Text(f, v)]);
    }
    add(
        "method=model without segmenter".into(),
        422,
        &[Part::File("image", &img), Part::Text("method", "model")],
    );
    // Raw-body cases: content types, broken multipart, oversized bodies.
    let valid = multipart(&[Part::File("image", &img)]);
    for ct in [
        "application/json",
        "image/png",
        "text/plain",
        "application/x-www-form-urlencoded",
        "",
    ] {
        cases.push((format!("content-type '{ct}'"), 415, valid.clone(), ct.to_string()));
    }
    cases.push((
        "multipart without boundary".into(),
        400,
        valid.clone(),
        "multipart/form-data".into(),
    ));
    cases.push((
        "wrong boundary".into(),
        400,
        valid.clone(),
        "multipart/form-data; boundary=nope".into(),
    ));
    cases.push(("empty body".into(), 400, Vec::new(), mp.clone()));
    cases.push((
        "garbage multipart".into(),
        400,
        b"this is not multipart at all".to_vec(),
        mp.clone(),
    ));
    for i in 1..8 {
        let cut = valid.len() * i / 8;
        cases.push((format!("multipart cut at {cut}"), 0, valid[..cut].to_vec(), mp.clone()));
    }
    let big = vec![0u8; 2_500_000];
    cases.push((
        "body over the limit".into(),
        413,
        multipart(&[Part::File("image", &big)]),
        mp.clone(),
    ));
    let huge = vec![9u8; 2100 * 2000 * 3];
    let huge_png = png(2100, 2000, &huge, ExtendedColorType::Rgb8);
    cases.push((
        "image over max-pixels".into(),
        413,
        multipart(&[Part::File("image", &huge_png)]),
        mp.clone(),
    ));

    assert!(cases.len() >= 200, "only {} cases", cases.len());
    let mut failures = Vec::new();
    for (name, want, body, ct) in &cases {
        let r = post_with(s.addr, ct, "application/json", body);
        let ok_status = if *want == 0 {
            (400..500).contains(&r.status)
        } else {
            r.status == *want
        };
        let json: Option<Value> = serde_json::from_slice(&r.body).ok();
        let ok_json = json.as_ref().is_some_and(|j| {
            j["error"].is_string() && j["message"].is_string() && j["status"].as_u64() == Some(r.status as u64)
        });
        if !ok_status || !ok_json {
            let text = String::from_utf8_lossy(&r.body);
            failures.push(format!(
                "{name}: got {} {}",
                r.status,
                text.chars().take(300).collect::<String>()
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} cases failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
    // Still healthy and still segmenting; valid 16-bit / alpha / gray photos are accepted.
    assert_eq!(get(&s, "/healthz").0, 200);
    let rgba = png(
        64,
        48,
        &sc.rgb
            .as_raw()
            .chunks(3)
            .flat_map(|p| [p[0], p[1], p[2], 200])
            .collect::<Vec<u8>>(),
        ExtendedColorType::Rgba8,
    );
    let gray = png(
        64,
        48,
        &sc.rgb.as_raw().chunks(3).map(|p| p[1]).collect::<Vec<u8>>(),
        ExtendedColorType::L8,
    );
    let rgb16 = png(
        64,
        48,
        &sc.rgb
            .as_raw()
            .iter()
            .flat_map(|&v| (v as u16 * 257).to_ne_bytes())
            .collect::<Vec<u8>>(),
        ExtendedColorType::Rgb16,
    );
    for (n, p) in [
        ("png", &img),
        ("jpeg", &jpg),
        ("rgba", &rgba),
        ("gray", &gray),
        ("rgb16", &rgb16),
    ] {
        let r = post(
            s.addr,
            &[
                Part::File("image", p),
                Part::File("label", &lab),
                Part::File("depth", &dep),
            ],
        );
        assert_eq!(r.status, 200, "{n}: {}", String::from_utf8_lossy(&r.body));
    }
    let (_, m) = get(&s, "/metrics");
    let text = String::from_utf8_lossy(&m);
    assert!(!text.contains("status=\"500\""), "{text}");
}

#[test]
fn overload_gives_503_with_retry_after_and_sigterm_finishes_in_flight() {
    let s = start(empty_models(), &["--workers", "1", "--queue", "1"]);
    let sc = scene(1280, 960, 7);
    let body = std::sync::Arc::new(multipart(&[
        Part::File("image", &rgb_png(&sc.rgb)),
        Part::File("depth", &depth_png(&sc.depth)),
    ]));
    let addr = s.addr;
    let handles: Vec<_> = (0..12)
        .map(|_| {
            let body = body.clone();
            std::thread::spawn(move || {
                let r = post_with(
                    addr,
                    &format!("multipart/form-data; boundary={BOUNDARY}"),
                    "application/json",
                    &body,
                );
                let retry = r.header("retry-after").map(str::to_string);
                let code = r.json()["error"].as_str().map(str::to_string);
                (r.status, retry, code)
            })
        })
        .collect();
    let results: Vec<_> = handles.into_iter().map(|h| h.join().expect("client thread")).collect();
    let ok = results.iter().filter(|r| r.0 == 200).count();
    let busy: Vec<_> = results.iter().filter(|r| r.0 == 503).collect();
    assert_eq!(ok + busy.len(), results.len(), "only 200 or 503 expected: {results:?}");
    assert!(ok >= 1 && !busy.is_empty(), "{results:?}");
    for b in &busy {
        assert_eq!(b.1.as_deref(), Some("1"));
        assert_eq!(b.2.as_deref(), Some("overloaded"));
    }
    let (_, m) = get(&s, "/metrics");
    let text = String::from_utf8_lossy(&m);
    assert!(
        text.contains(&format!("freespace_rejected_total {}", busy.len())),
        "{text}"
    );
    assert_eq!(get(&s, "/healthz").0, 200);

    // SIGTERM while a request runs: the request completes, then the process exits 0.
    let mut s = s;
    let in_flight = {
        let body = body.clone();
        std::thread::spawn(move || {
            post_with(
                addr,
                &format!("multipart/form-data; boundary={BOUNDARY}"),
                "application/json",
                &body,
            )
            .status
        })
    };
    // Wait until the server reports it in flight (the /metrics request counts itself too).
    let t0 = Instant::now();
    loop {
        let (_, m) = get(&s, "/metrics");
        let text = String::from_utf8_lossy(&m).to_string();
        let n: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix("freespace_requests_in_flight ").and_then(|v| v.trim().parse().ok()))
            .unwrap_or(0.0);
        if n >= 2.0 {
            break;
        }
        assert!(!in_flight.is_finished(), "the request finished before /metrics showed it in flight:\n{text}");
        assert!(t0.elapsed() < Duration::from_secs(120), "the request is not in flight after 120 s:\n{text}");
        std::thread::sleep(Duration::from_millis(10));
    }
    let pid = s.child.id().to_string();
    let killed = Command::new("kill").args(["-TERM", &pid]).status().expect("kill");
    assert!(killed.success());
    assert_eq!(in_flight.join().expect("in-flight client"), 200);
    let t0 = Instant::now();
    loop {
        if let Some(st) = s.child.try_wait().expect("wait") {
            assert!(st.success(), "exit status {st}");
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "server did not exit within 120 s of SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn write_fixture_segmenter(dir: &Path) {
    let seg_dir = dir.join("fixture_segmenter");
    std::fs::create_dir_all(&seg_dir).expect("mkdir");
    // Class 1 (free) wins where the block's mean brightness exceeds 0.25.
    let m = freespace_onnx::fixtures::segmenter("pixel_values", "logits", 4, &[-8.0, 8.0], &[0.0, -4.0], false);
    m.save(&seg_dir.join("model.onnx")).expect("save onnx");
    std::fs::write(
        seg_dir.join("manifest.toml"),
        r#"role = "segmenter"
file = "model.onnx"
name = "fixture_segmenter"
description = "generated test fixture"

[input]
name = "pixel_values"
layout = "nchw"
range = "unit"
size = { policy = "multiple_of", multiple = 4, long_side = 256 }
fit = "stretch"

[segmenter]
output = "logits"
free_class = 1
stride = 4
activation = "softmax"
"#,
    )
    .expect("manifest");
}

#[test]
fn method_model_uses_the_installed_segmenter() {
    if !freespace_labeller::runtime::available_or_skip("method_model_uses_the_installed_segmenter") {
        return;
    }
    let models = empty_models();
    write_fixture_segmenter(models.path());
    // A wrong --segmenter is a start-up error.
    let bad = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(["serve", "--addr", "127.0.0.1:0", "--segmenter", "nope", "--models"])
        .arg(models.path())
        .output()
        .expect("run");
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--segmenter nope"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let s = start(models, &["--workers", "1", "--segmenter", "fixture_segmenter"]);
    let (_, ready) = get(&s, "/readyz");
    let ready: Value = serde_json::from_slice(&ready).expect("readyz json");
    assert_eq!(ready["segmenter"], "fixture_segmenter", "{ready}");
    // Dark top half, bright bottom half: the fixture calls the bottom free.
    let mut img = RgbImage::new(64, 48);
    for y in 24..48 {
        for x in 0..64 {
            img.put(x, y, [255, 255, 255]);
        }
    }
    let mut gt = Mask::new(64, 48);
    for y in 24..48 {
        for x in 0..64 {
            gt.set(x, y, true);
        }
    }
    let r = post(
        s.addr,
        &[
            Part::File("image", &rgb_png(&img)),
            Part::File("label", &mask_png(&gt)),
            Part::Text("method", "model"),
        ],
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let j = r.json();
    assert_eq!(j["method"], "model");
    assert_eq!(j["models"][0], "fixture_segmenter");
    assert!(j["timings_ms"]["segmenter_ms"].as_f64().is_some_and(|v| v > 0.0));
    let mask = decode_mask(j["mask_png"].as_str().unwrap_or(""));
    let iou = confusion(&mask, &gt, None).expect("confusion").iou();
    assert!((j["metrics"]["iou"].as_f64().unwrap_or(-1.0) - iou).abs() < 1e-12);
    assert!(iou > 0.9, "iou {iou}");
}

/// Writes the browser end-to-end fixture (`tests/browser/e2e.mjs` runs this):
/// `FREESPACE_FIXTURE_DIR=DIR cargo test --release -p freespace-cli --test http -- --ignored write_browser_fixture`
/// → `DIR/room.png` (640×480 generated scene), `DIR/room_label.png`, `DIR/room_depth.png` (16-bit mm).
#[test]
#[ignore = "writes fixture files for tests/browser/e2e.mjs"]
fn write_browser_fixture() {
    let dir = std::env::var_os("FREESPACE_FIXTURE_DIR")
        .map(std::path::PathBuf::from)
        .expect("set FREESPACE_FIXTURE_DIR");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let sc = scene(640, 480, 11);
    std::fs::write(dir.join("room.png"), rgb_png(&sc.rgb)).expect("write");
    std::fs::write(dir.join("room_label.png"), mask_png(&sc.free)).expect("write");
    std::fs::write(dir.join("room_depth.png"), depth_png(&sc.depth)).expect("write");
    let mut jpg = Vec::new();
    JpegEncoder::new_with_quality(&mut jpg, 92)
        .write_image(sc.rgb.as_raw(), 640, 480, ExtendedColorType::Rgb8)
        .expect("jpeg");
    std::fs::write(dir.join("room.jpg"), jpg).expect("write");
}

/// Writes the generated fixture segmenter (for `method=model` measurements):
/// `FREESPACE_FIXTURE_DIR=DIR cargo test --release -p freespace-cli --test http -- --ignored write_fixture_segmenter_dir`
/// → `DIR/fixture_segmenter/{model.onnx,manifest.toml}`.
#[test]
#[ignore = "writes a fixture model folder"]
fn write_fixture_segmenter_dir() {
    let dir = std::env::var_os("FREESPACE_FIXTURE_DIR")
        .map(std::path::PathBuf::from)
        .expect("set FREESPACE_FIXTURE_DIR");
    write_fixture_segmenter(&dir);
}

/// Without depth and semantic-prior models `serve` warns on stderr at start (with the command
/// that fills them) and `/readyz` stays 200 but says `degraded` with the missing roles.
#[test]
fn readyz_reports_a_degraded_pipeline_and_serve_warns() {
    let models = empty_models();
    let out = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(["serve", "--addr", "127.0.0.1:0", "--workers", "1", "--models"])
        .arg(models.path())
        .env("RUST_LOG", "off")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start");
    let mut child = out;
    let mut err = child.stderr.take().expect("stderr");
    let mut text = Vec::new();
    let mut b = [0u8; 1];
    while err.read(&mut b).map(|n| n == 1).unwrap_or(false) && b[0] != b'\n' {
        text.push(b[0]);
    }
    let _ = child.kill();
    let _ = child.wait();
    let line = String::from_utf8_lossy(&text).to_string();
    assert!(line.starts_with("warning: degraded pipeline"), "{line}");
    assert!(line.contains("depth") && line.contains("semantic prior") && line.contains("freespace models install"), "{line}");

    let s = start(models, &["--workers", "1"]);
    let (code, body) = get(&s, "/readyz");
    let ready: Value = serde_json::from_slice(&body).expect("readyz json");
    assert_eq!(code, 200, "{ready}");
    assert_eq!(ready["degraded"], true, "{ready}");
    let roles: Vec<&str> = ready["missing_roles"].as_array().expect("array").iter().filter_map(|r| r["role"].as_str()).collect();
    assert_eq!(roles, ["depth", "semantic prior"], "{ready}");
}
