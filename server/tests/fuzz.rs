//! Property tests of the server's input paths, in-process (no socket), with fixed seeds and
//! bounded case counts so they run in CI's `cargo test`:
//!
//! - the request path: arbitrary and structured-then-mutated multipart bodies, boundaries,
//!   content types and paths through [`router`] (multipart reader, form parsing, the workers);
//! - the image decoders ([`decode::photo`], [`decode::label`], [`decode::depth`]) on arbitrary
//!   bytes and on mutated valid PNGs and JPEGs.
//!
//! Nothing may panic; every error is a 4xx (or a 503 `overloaded`) with the JSON error body.
//! DASP on arbitrary depth maps is `core/tests/dasp_hostile.rs`.

use std::sync::Arc;

use axum::body::Body;
use axum::http::Request;
use freespace_core::scene::{render, SceneParams};
use freespace_server::http::decode::{self, DecodeLimits};
use freespace_server::http::{router, state, AppState, ServeConfig};
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use serde_json::Value;
use tower::ServiceExt as _;

fn runner(cases: u32, seed: u8) -> TestRunner {
    TestRunner::new_with_rng(
        Config {
            cases,
            failure_persistence: None,
            ..Config::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

/// A 64×48 scene as PNG and JPEG, its label and its 16-bit depth.
struct Valid {
    png: Vec<u8>,
    jpg: Vec<u8>,
    label: Vec<u8>,
    depth: Vec<u8>,
}

fn valid() -> Valid {
    let sc = render(&SceneParams {
        width: 64,
        height: 48,
        seed: 3,
        ..Default::default()
    });
    let enc = |data: &[u8], c: ExtendedColorType| {
        let mut out = Vec::new();
        PngEncoder::new(&mut out).write_image(data, 64, 48, c).expect("png");
        out
    };
    let mut jpg = Vec::new();
    JpegEncoder::new_with_quality(&mut jpg, 85)
        .write_image(sc.rgb.as_raw(), 64, 48, ExtendedColorType::Rgb8)
        .expect("jpeg");
    let mm: Vec<u8> = sc
        .depth
        .as_slice()
        .iter()
        .flat_map(|&v| ((v * 1000.0).clamp(0.0, 65535.0) as u16).to_ne_bytes())
        .collect();
    Valid {
        png: enc(sc.rgb.as_raw(), ExtendedColorType::Rgb8),
        jpg,
        label: enc(&sc.free.to_u8(), ExtendedColorType::L8),
        depth: enc(&mm, ExtendedColorType::L16),
    }
}

/// A mutation of `base`: byte flips, a cut, an insertion, or a patched 4-byte field.
fn mutated(base: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = base.len();
    prop_oneof![
        proptest::collection::vec((0..n, any::<u8>()), 1..8).prop_map({
            let base = base.clone();
            move |flips| {
                let mut b = base.clone();
                for (i, v) in flips {
                    b[i] = v;
                }
                b
            }
        }),
        (0..n).prop_map({
            let base = base.clone();
            move |cut| base[..cut].to_vec()
        }),
        (0..n, proptest::collection::vec(any::<u8>(), 1..64)).prop_map({
            let base = base.clone();
            move |(at, ins)| {
                let mut b = base[..at].to_vec();
                b.extend_from_slice(&ins);
                b.extend_from_slice(&base[at..]);
                b
            }
        }),
        (0..n.saturating_sub(4), any::<u32>()).prop_map(move |(at, v)| {
            let mut b = base.clone();
            b[at..at + 4].copy_from_slice(&v.to_be_bytes());
            b
        }),
    ]
}

/// Arbitrary bytes, sometimes behind a PNG or JPEG signature.
fn junk() -> impl Strategy<Value = Vec<u8>> {
    (
        prop_oneof![
            Just(Vec::new()),
            Just(b"\x89PNG\r\n\x1a\n".to_vec()),
            Just(vec![0xFF, 0xD8, 0xFF])
        ],
        proptest::collection::vec(any::<u8>(), 0..512),
    )
        .prop_map(|(mut head, tail)| {
            head.extend_from_slice(&tail);
            head
        })
}

fn limits() -> DecodeLimits {
    DecodeLimits {
        max_pixels: 1_000_000,
        min_jpeg_bytes_per_mpx: 8000,
    }
}

fn assert_client_error(e: &freespace_server::http::error::ApiError) -> Result<(), TestCaseError> {
    prop_assert!(e.status.is_client_error(), "{} {}: {}", e.status, e.code, e.message);
    prop_assert!(!e.message.contains("ChunkType"), "{}", e.message);
    prop_assert!(e.message.len() < 600, "{} bytes", e.message.len());
    Ok(())
}

#[test]
fn decoders_never_panic_on_arbitrary_or_mutated_files() {
    let v = valid();
    let input = prop_oneof![
        junk(),
        mutated(v.png.clone()),
        mutated(v.jpg.clone()),
        mutated(v.label.clone()),
        mutated(v.depth.clone()),
    ];
    let mut r = runner(3000, 1);
    r.run(&input, |bytes| {
        match decode::photo(&bytes, limits()) {
            Ok(img) => prop_assert!((img.width() * img.height()) as u64 <= limits().max_pixels),
            Err(e) => assert_client_error(&e)?,
        }
        for res in [
            decode::label(&bytes, limits(), (64, 48), Some(255)).map(|_| ()),
            decode::depth(&bytes, limits(), (64, 48)).map(|_| ()),
        ] {
            if let Err(e) = res {
                assert_client_error(&e)?;
            }
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
}

fn server() -> (tokio::runtime::Runtime, Arc<AppState>, tempfile::TempDir) {
    let dir = tempfile::tempdir().expect("tmp");
    let mut cfg = ServeConfig::new(dir.path().to_path_buf(), dir.path().to_path_buf());
    cfg.workers = 1;
    cfg.queue = 64;
    cfg.max_pixels = 1_000_000;
    cfg.max_body_bytes = 1 << 20;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let st = {
        let _g = rt.enter();
        state(cfg).expect("state")
    };
    (rt, st, dir)
}

/// Sends `req` through the router; checks the answer's shape and returns its status.
fn check(rt: &tokio::runtime::Runtime, st: &Arc<AppState>, req: Request<Body>) -> Result<u16, TestCaseError> {
    let head = req.method() == axum::http::Method::HEAD;
    let resp = rt
        .block_on(router(st.clone()).oneshot(req))
        .unwrap_or_else(|e| match e {});
    let status = resp.status();
    if head {
        // No body to a HEAD request; the error's content type is still JSON.
        let ctype = resp.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("");
        prop_assert!(status.is_success() || status.is_redirection() || ctype == "application/json", "{} {}", status, ctype);
        prop_assert!(status.as_u16() < 500 || status == 503, "{}", status);
        return Ok(status.as_u16());
    }
    let body = rt
        .block_on(axum::body::to_bytes(resp.into_body(), 64 << 20))
        .map_err(|e| TestCaseError::fail(format!("body: {e}")))?;
    let j: Option<Value> = serde_json::from_slice(&body).ok();
    if status.is_success() {
        return Ok(status.as_u16());
    }
    let j = j.ok_or_else(|| TestCaseError::fail(format!("{status} without a JSON body: {:?}", String::from_utf8_lossy(&body))))?;
    prop_assert_eq!(j["status"].as_u64(), Some(status.as_u16() as u64), "{}", j);
    prop_assert!(j["error"].is_string() && j["message"].is_string(), "{}", j);
    let overloaded = status == 503 && j["error"] == "overloaded";
    prop_assert!(status.is_client_error() || overloaded, "{}", j);
    Ok(status.as_u16())
}

const NAMES: [&str; 11] = [
    "image",
    "label",
    "depth",
    "method",
    "k",
    "mode",
    "superpixels",
    "label_ignore",
    "include_depth",
    "",
    "colour",
];

/// A multipart body: parts with (mostly) known names and valid, mutated or junk content,
/// then possibly cut or corrupted as a whole.
fn form(v: &Valid) -> impl Strategy<Value = (String, Vec<u8>)> {
    let file = prop_oneof![
        Just(v.png.clone()),
        Just(v.jpg.clone()),
        mutated(v.png.clone()),
        mutated(v.jpg.clone()),
        Just(v.label.clone()),
        Just(v.depth.clone()),
        junk(),
    ];
    let text = prop_oneof![
        Just("auto".to_string()),
        Just("model".to_string()),
        Just("4".to_string()),
        Just("geometric".to_string()),
        Just("255".to_string()),
        Just("true".to_string()),
        "\\PC{0,40}",
        "[0-9]{1,30}",
    ];
    let part = (
        prop::sample::select(NAMES.to_vec()),
        prop_oneof![file.prop_map(|b| (true, b)), text.prop_map(|t| (false, t.into_bytes()))],
        any::<bool>(),
    );
    // A valid form: the photo and some of the optional fields.
    let image = prop_oneof![Just(v.png.clone()), Just(v.jpg.clone())];
    let extras = proptest::sample::subsequence(
        vec![
            ("label", true, v.label.clone()),
            ("depth", true, v.depth.clone()),
            ("k", false, b"3".to_vec()),
            ("mode", false, b"geometric".to_vec()),
            ("superpixels", false, b"40".to_vec()),
            ("include_depth", false, b"false".to_vec()),
        ],
        0..=6,
    );
    let valid_parts = (image, extras).prop_map(|(img, extras)| {
        let mut parts = vec![("image", (true, img), true)];
        parts.extend(extras.into_iter().map(|(n, f, d)| (n, (f, d), true)));
        parts
    });
    let parts = prop_oneof![valid_parts, proptest::collection::vec(part, 0..5)];
    let boundary = prop_oneof![Just("XyZzy123".to_string()), "[A-Za-z0-9'()+_,./:=?-]{1,70}"];
    (
        boundary,
        parts,
        prop_oneof![3 => Just(None), 1 => any::<prop::sample::Index>().prop_map(Some)],
        prop_oneof![3 => Just(Vec::new()), 1 => proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..3)],
    )
        .prop_map(|(boundary, parts, cut, flips)| {
            let mut b = Vec::new();
            for (name, (is_file, data), quoted) in parts {
                b.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
                let name = if quoted { format!("\"{name}\"") } else { name.to_string() };
                if is_file {
                    b.extend_from_slice(
                        format!("Content-Disposition: form-data; name={name}; filename=\"f\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes(),
                    );
                } else {
                    b.extend_from_slice(format!("Content-Disposition: form-data; name={name}\r\n\r\n").as_bytes());
                }
                b.extend_from_slice(&data);
                b.extend_from_slice(b"\r\n");
            }
            b.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
            if let Some(c) = cut {
                b.truncate(c.index(b.len() + 1));
            }
            for (i, v) in flips {
                if !b.is_empty() {
                    let at = i.index(b.len());
                    b[at] = v;
                }
            }
            (boundary, b)
        })
}

#[test]
fn the_request_path_never_panics_or_fails_on_hostile_bodies() {
    let (rt, st, _dir) = server();
    let v = valid();
    // Structured forms, then mutated.
    let mut r = runner(500, 2);
    let ok = std::cell::Cell::new(0);
    r.run(&form(&v), |(boundary, body)| {
        let req = Request::post("/segment")
            .header("content-type", format!("multipart/form-data; boundary={boundary}"))
            .header("content-length", body.len())
            .body(Body::from(body))
            .expect("request");
        if check(&rt, &st, req)? == 200 {
            ok.set(ok.get() + 1);
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
    // The structured cases reach the pipeline, not only the parser.
    assert!(ok.get() > 0, "no structured case was accepted");
    // Arbitrary content types and bodies.
    let ctype = prop_oneof![
        Just("multipart/form-data; boundary=XyZzy123".to_string()),
        Just("multipart/form-data".to_string()),
        "multipart/form-data; boundary=[ -~]{0,80}",
        "[ -~]{0,80}",
    ];
    let mut r = runner(500, 3);
    r.run(&(ctype, proptest::collection::vec(any::<u8>(), 0..2048)), |(ctype, body)| {
        let req = Request::post("/segment")
            .header("content-type", ctype)
            .body(Body::from(body))
            .expect("request");
        check(&rt, &st, req)?;
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
    // Arbitrary methods and paths (the routes, the static files, the limits).
    let method = prop::sample::select(vec!["GET", "HEAD", "POST", "PUT", "DELETE", "OPTIONS", "PATCH", "BREW"]);
    let path = prop_oneof![
        prop::sample::select(vec!["/segment", "/healthz", "/readyz", "/metrics", "/openapi.json", "/"]).prop_map(str::to_string),
        "/[a-zA-Z0-9%./_-]{0,300}",
        (1usize..600).prop_map(|n| format!("/{}", "a".repeat(n))),
    ];
    let mut r = runner(500, 4);
    r.run(&(method, path), |(method, path)| {
        let Ok(req) = Request::builder().method(method).uri(&path).body(Body::empty()) else {
            return Ok(()); // not a URI the HTTP parser would pass on
        };
        let status = check(&rt, &st, req)?;
        prop_assert!(status < 500 || status == 503, "{} {}: {}", method, path, status);
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn the_request_timeout_answers_503_when_the_server_is_too_slow() {
    let (rt, _st, dir) = server();
    let mut cfg = ServeConfig::new(dir.path().to_path_buf(), dir.path().to_path_buf());
    cfg.workers = 1;
    // The upload is in memory at once; decoding and the pipeline on 640×480 take far longer
    // than 1 ms.
    cfg.timeouts.request = Some(std::time::Duration::from_millis(1));
    let st = {
        let _g = rt.enter();
        state(cfg).expect("state")
    };
    let sc = render(&SceneParams {
        width: 640,
        height: 480,
        seed: 4,
        ..Default::default()
    });
    let mut png = Vec::new();
    PngEncoder::new(&mut png)
        .write_image(sc.rgb.as_raw(), 640, 480, ExtendedColorType::Rgb8)
        .expect("png");
    let boundary = "XyZzy123";
    let mut body = format!("--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"f\"\r\n\r\n").into_bytes();
    body.extend_from_slice(&png);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    let req = Request::post("/segment")
        .header("content-type", format!("multipart/form-data; boundary={boundary}"))
        .header("content-length", body.len())
        .body(Body::from(body))
        .expect("request");
    let resp = rt.block_on(router(st).oneshot(req)).unwrap_or_else(|e| match e {});
    assert_eq!(resp.status(), 503);
    assert_eq!(resp.headers().get("retry-after").and_then(|v| v.to_str().ok()), Some("1"));
    let body = rt.block_on(axum::body::to_bytes(resp.into_body(), 1 << 20)).expect("body");
    let j: Value = serde_json::from_slice(&body).expect("json");
    assert_eq!(j["error"], "request_timeout");
}
