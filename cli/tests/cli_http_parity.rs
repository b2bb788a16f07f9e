//! `freespace label` (the binary, on a temporary folder) and `POST /segment` (the binary's
//! server, over TCP) give byte-identical masks, with the same models, for every mode — default,
//! paper, Tsutsui — and for the realtime profile (`--profile realtime` / `profile=realtime`),
//! with and without sensor depth (a 16-bit millimetre PNG from `freespace_core::scene`), and
//! reject the same inputs with the same message.
//!
//! Two models directories:
//! - an empty one (RGB-only / sensor depth only): always runs;
//! - the installed models (`$FREESPACE_MODELS`, else `<repo>/models`): each mode is
//!   skipped, with a message, when a model it uses is not installed, and everything is skipped
//!   without ONNX Runtime (`FREESPACE_REQUIRE_ORT=1` makes that a failure).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use base64::Engine as _;
use freespace_core::image::DepthMap;
use freespace_core::scene::{render, SceneParams};
use freespace_labeller::policy::RoleModels;
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use serde_json::Value;

/// `(CLI --mode, HTTP mode)`: each front end's documented name of the mode.
const MODES: [(&str, &str); 3] = [("default", "geometric"), ("paper", "paper"), ("tsutsui", "tsutsui")];

mod common;

/// `freespace serve` with one worker on `models`.
fn serve(models: &Path) -> common::Server {
    common::start_at(models, &["--workers", "1"], &[])
}

/// One raw HTTP/1.1 exchange: `(status, body)` (the server answers with `Content-Length`).
fn request(addr: SocketAddr, head: &str, body: &[u8]) -> (u16, Vec<u8>) {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(300))).expect("timeout");
    s.write_all(head.as_bytes()).expect("write head");
    s.write_all(body).expect("write body");
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let split = buf.windows(4).position(|w| w == b"\r\n\r\n").expect("an HTTP response");
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let status = head.split(' ').nth(1).and_then(|c| c.parse().ok()).expect("status line");
    assert!(!head.to_ascii_lowercase().contains("transfer-encoding: chunked"), "chunked answer: {head}");
    (status, buf[split + 4..].to_vec())
}

const BOUNDARY: &str = "parityBOUNDARY0xq3";

/// `POST /segment` with files `(name, bytes)` and text fields; returns status and JSON.
fn segment(addr: SocketAddr, files: &[(&str, &[u8])], fields: &[(&str, &str)]) -> (u16, Value) {
    let mut b = Vec::new();
    for (name, data) in files {
        b.extend_from_slice(
            format!("--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}.png\"\r\nContent-Type: image/png\r\n\r\n")
                .as_bytes(),
        );
        b.extend_from_slice(data);
        b.extend_from_slice(b"\r\n");
    }
    for (name, v) in fields {
        b.extend_from_slice(format!("--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{v}\r\n").as_bytes());
    }
    b.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    let head = format!(
        "POST /segment HTTP/1.1\r\nHost: t\r\nConnection: close\r\nContent-Type: multipart/form-data; boundary={BOUNDARY}\r\nAccept: application/json\r\nContent-Length: {}\r\n\r\n",
        b.len()
    );
    let (status, body) = request(addr, &head, &b);
    let j = serde_json::from_slice(&body).unwrap_or_else(|e| panic!("status {status}, not JSON ({e}): {}", String::from_utf8_lossy(&body)));
    (status, j)
}

fn png(w: usize, h: usize, data: &[u8], c: ExtendedColorType) -> Vec<u8> {
    let mut out = Vec::new();
    PngEncoder::new(&mut out).write_image(data, w as u32, h as u32, c).expect("png");
    out
}

/// 16-bit grayscale PNG in millimetres (0 = no reading), the documented sensor format.
fn depth_png(d: &DepthMap) -> Vec<u8> {
    let mm: Vec<u8> = d
        .as_slice()
        .iter()
        .map(|&v| if DepthMap::is_valid(v) { (v * 1000.0).round().clamp(0.0, 65535.0) as u16 } else { 0 })
        .flat_map(|v| v.to_ne_bytes())
        .collect();
    png(d.width(), d.height(), &mm, ExtendedColorType::L16)
}

/// Generated photos `<stem>.png` and their sensor depth `depth/<stem>.png`.
struct Fixture {
    dir: tempfile::TempDir,
    stems: Vec<String>,
}

impl Fixture {
    fn new() -> Self {
        let dir = tempfile::tempdir().expect("tmp");
        std::fs::create_dir_all(dir.path().join("images")).expect("mkdir");
        std::fs::create_dir_all(dir.path().join("depth")).expect("mkdir");
        let mut stems = Vec::new();
        for (seed, (w, h)) in [(3u64, (320usize, 240usize)), (8, (288, 216))] {
            let s = render(&SceneParams { width: w, height: h, seed, ..Default::default() });
            let stem = format!("scene{seed}");
            std::fs::write(fixture_path(&dir, "images", &stem), png(w, h, s.rgb.as_raw(), ExtendedColorType::Rgb8)).expect("write");
            std::fs::write(fixture_path(&dir, "depth", &stem), depth_png(&s.depth)).expect("write");
            stems.push(stem);
        }
        Self { dir, stems }
    }
    fn path(&self, sub: &str, stem: &str) -> PathBuf {
        fixture_path(&self.dir, sub, stem)
    }
}

fn fixture_path(dir: &tempfile::TempDir, sub: &str, stem: &str) -> PathBuf {
    dir.path().join(sub).join(format!("{stem}.png"))
}

fn freespace(args: &[&str], models: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(args)
        .arg("--models")
        .arg(models)
        .output()
        .expect("run freespace")
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn gray(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let img = image::load_from_memory(bytes).expect("mask png").to_luma8();
    (img.width(), img.height(), img.into_raw())
}

/// Runs every mode in `modes` with and without sensor depth through both front ends, with
/// `profile` when given; returns one line per disagreement (empty: all identical).
fn compare(models: &Path, modes: &[(&str, &str)], profile: Option<&str>) -> Vec<String> {
    let fx = Fixture::new();
    let server = serve(models);
    let mut bad = Vec::new();
    for &(cli_mode, http_mode) in modes {
        for sensor in [false, true] {
            let profile_tag = profile.map(|p| format!(", profile {p}")).unwrap_or_default();
            let tag = format!("mode {cli_mode}{profile_tag}{}", if sensor { " + sensor depth" } else { "" });
            let out = fx.dir.path().join(format!("out-{cli_mode}-{}-{sensor}", profile.unwrap_or("none")));
            let images = fx.dir.path().join("images");
            let depth_dir = fx.dir.path().join("depth");
            let mut args = vec!["label", images.to_str().unwrap_or(""), "--out", out.to_str().unwrap_or(""), "--mode", cli_mode];
            if sensor {
                args.extend(["--depth-dir", depth_dir.to_str().unwrap_or("")]);
            }
            let mut fields = vec![("mode", http_mode), ("include_depth", "false")];
            if let Some(p) = profile {
                args.extend(["--profile", p]);
                fields.push(("profile", p));
            }
            let o = freespace(&args, models);
            assert!(o.status.success(), "{tag}: freespace label failed:\n{}", text(&o));
            let log: Value = serde_json::from_slice(&std::fs::read(out.join("label-log.json")).expect("label-log.json")).expect("log json");
            for stem in &fx.stems {
                let photo = std::fs::read(fx.path("images", stem)).expect("photo");
                let depth = std::fs::read(fx.path("depth", stem)).expect("depth");
                let mut files: Vec<(&str, &[u8])> = vec![("image", &photo)];
                if sensor {
                    files.push(("depth", &depth));
                }
                let (status, j) = segment(server.addr, &files, &fields);
                assert_eq!(status, 200, "{tag} {stem}: {j}");
                let b64 = j["mask_png"].as_str().expect("mask_png");
                let http = gray(&base64::engine::general_purpose::STANDARD.decode(b64).expect("base64"));
                let cli = gray(&std::fs::read(out.join(format!("{stem}.png"))).expect("CLI mask"));
                assert_eq!((cli.0, cli.1), (http.0, http.1), "{tag} {stem}: mask sizes");
                let entry = log["images"].as_array().and_then(|a| a.iter().find(|i| i["image"].as_str().is_some_and(|p| p.ends_with(&format!("{stem}.png")))));
                let cli_models = entry.map(|e| e["models"].clone()).unwrap_or(Value::Null);
                if cli.2 != http.2 {
                    let inter = cli.2.iter().zip(&http.2).filter(|(a, b)| **a > 0 && **b > 0).count();
                    let union = cli.2.iter().zip(&http.2).filter(|(a, b)| **a > 0 || **b > 0).count();
                    bad.push(format!(
                        "{tag} {stem}: masks differ (IoU {:.4}); CLI models {cli_models}, HTTP models {}",
                        inter as f64 / union.max(1) as f64,
                        j["models"]
                    ));
                } else if cli_models != j["models"] {
                    bad.push(format!("{tag} {stem}: same mask but CLI models {cli_models}, HTTP models {}", j["models"]));
                } else {
                    eprintln!("{tag} {stem}: identical masks ({} free pixels), models {cli_models}", cli.2.iter().filter(|v| **v > 0).count());
                }
            }
        }
    }
    bad
}

#[test]
fn label_and_segment_agree_without_models() {
    let models = tempfile::tempdir().expect("tmp");
    let mut bad = compare(models.path(), &MODES, None);
    bad.extend(compare(models.path(), &MODES[..1], Some("realtime")));
    assert!(bad.is_empty(), "CLI and HTTP disagree:\n{}", bad.join("\n"));
}

/// The installed models directory, if one is set up: the binary's own default
/// (`$FREESPACE_MODELS`, else `<repo>/models`), as every other test reads it.
fn installed_models() -> Option<PathBuf> {
    let dir = freespace_labeller::models::default_models_dir();
    dir.is_dir().then_some(dir)
}

#[test]
fn label_and_segment_agree_with_the_installed_models() {
    let Some(models) = installed_models() else {
        eprintln!("SKIP label_and_segment_agree_with_the_installed_models: no models directory (set FREESPACE_MODELS or run scripts/setup.sh)");
        return;
    };
    if !freespace_labeller::runtime::available_or_skip("label_and_segment_agree_with_the_installed_models") {
        return;
    }
    let roles = RoleModels::installed(&models);
    let needs = |cli_mode: &str| -> Vec<(&str, bool)> {
        match cli_mode {
            "default" => vec![("depth", roles.depth.is_some()), ("semantic prior", roles.semantic_prior.is_some())],
            "paper" => vec![("depth", roles.depth.is_some()), ("token features", roles.token_features.is_some())],
            _ => vec![("token features", roles.token_features.is_some())],
        }
    };
    let modes: Vec<(&str, &str)> = MODES
        .into_iter()
        .filter(|(m, _)| {
            let missing: Vec<&str> = needs(m).into_iter().filter(|(_, ok)| !ok).map(|(r, _)| r).collect();
            if !missing.is_empty() {
                eprintln!("SKIP mode {m}: no {} installed in {}", missing.join(", "), models.display());
            }
            missing.is_empty()
        })
        .collect();
    if modes.is_empty() {
        return;
    }
    let mut bad = compare(&models, &modes, None);
    // The realtime profile of the default mode (its prior twin when installed).
    if modes.iter().any(|(m, _)| *m == "default") {
        bad.extend(compare(&models, &MODES[..1], Some("realtime")));
    }
    assert!(bad.is_empty(), "CLI and HTTP disagree:\n{}", bad.join("\n"));
}

#[test]
fn mode_names_and_bad_depth_are_one_rule_in_both_front_ends() {
    let models = tempfile::tempdir().expect("tmp");
    let fx = Fixture::new();
    let server = serve(models.path());
    let stem = &fx.stems[0];
    let photo = std::fs::read(fx.path("images", stem)).expect("photo");
    // `default` is the default mode's name on both front ends (HTTP also takes `geometric`).
    let (s1, a) = segment(server.addr, &[("image", &photo)], &[("mode", "default")]);
    let (s2, b) = segment(server.addr, &[("image", &photo)], &[("mode", "geometric")]);
    assert_eq!((s1, s2), (200, 200), "{a} {b}");
    assert_eq!(a["mask_png"], b["mask_png"]);
    let images = fx.dir.path().join("images");
    let out = fx.dir.path().join("out");
    let o = freespace(&["label", images.to_str().unwrap_or(""), "--out", out.to_str().unwrap_or(""), "--mode", "geometric"], models.path());
    assert!(o.status.success(), "{}", text(&o));
    let cli = gray(&std::fs::read(out.join(format!("{stem}.png"))).expect("mask"));
    let http = gray(&base64::engine::general_purpose::STANDARD.decode(a["mask_png"].as_str().unwrap_or("")).expect("b64"));
    assert_eq!(cli, http);

    // An unknown mode: the same message from both.
    let want = "unknown mode 'best': expected geometric (alias default), paper or tsutsui";
    let (s, j) = segment(server.addr, &[("image", &photo)], &[("mode", "best")]);
    assert_eq!(s, 422, "{j}");
    assert!(j["message"].as_str().is_some_and(|m| m.contains(want)), "{j}");
    let o = freespace(&["label", images.to_str().unwrap_or(""), "--out", out.to_str().unwrap_or(""), "--mode", "best"], models.path());
    assert!(!o.status.success() && text(&o).contains(want), "{}", text(&o));

    // An unknown profile: the same message from both.
    let want = "unknown profile 'fast' (expected default or realtime)";
    let (s, j) = segment(server.addr, &[("image", &photo)], &[("profile", "fast")]);
    assert_eq!((s, j["error"].as_str()), (422, Some("bad_field")), "{j}");
    assert!(j["message"].as_str().is_some_and(|m| m.contains(want)), "{j}");
    let o = freespace(&["label", images.to_str().unwrap_or(""), "--out", out.to_str().unwrap_or(""), "--profile", "fast"], models.path());
    assert!(!o.status.success() && text(&o).contains(want), "{}", text(&o));

    // 8-bit depth is rejected by both, with the same rule's message.
    let (w, h) = (320, 240);
    let d8 = png(w, h, &vec![60u8; w * h], ExtendedColorType::L8);
    let d8_dir = fx.dir.path().join("depth8");
    std::fs::create_dir_all(&d8_dir).expect("mkdir");
    std::fs::write(d8_dir.join(format!("{stem}.png")), &d8).expect("write");
    let want = "sensor depth must be a 16-bit grayscale PNG in millimetres (0 = no reading), got 8-bit grayscale";
    let (s, j) = segment(server.addr, &[("image", &photo), ("depth", &d8)], &[]);
    assert_eq!((s, j["error"].as_str()), (422, Some("bad_depth")), "{j}");
    assert!(j["message"].as_str().is_some_and(|m| m.contains(want)), "{j}");
    let out8 = fx.dir.path().join("out8");
    let one = fx.path("images", stem);
    let o = freespace(
        &["label", one.to_str().unwrap_or(""), "--out", out8.to_str().unwrap_or(""), "--depth-dir", d8_dir.to_str().unwrap_or("")],
        models.path(),
    );
    assert!(!o.status.success() && text(&o).contains(want), "{}", text(&o));
    assert!(!out8.join(format!("{stem}.png")).exists());
}
