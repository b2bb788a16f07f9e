//! Helpers shared by the tests that run `freespace serve` as a process: start it on a free
//! port, raw HTTP/1.1 requests (no client library), multipart bodies, generated images.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine as _;
use freespace_core::image::{DepthMap, Mask, RgbImage};
use freespace_core::scene::{render, Scene, SceneParams};
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use serde_json::Value;

pub struct Server {
    pub child: Child,
    pub addr: SocketAddr,
    /// The models directory it owns, if the caller handed one over.
    pub _models: Option<tempfile::TempDir>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn start(models: tempfile::TempDir, extra: &[&str]) -> Server {
    start_env(models, extra, &[])
}

/// [`start`] with extra environment variables (`FREESPACE_*` settings).
pub fn start_env(models: tempfile::TempDir, extra: &[&str], env: &[(&str, &str)]) -> Server {
    let mut s = start_at(models.path(), extra, env);
    s._models = Some(models);
    s
}

/// Starts `freespace serve` on a free port with the models directory `models` (also served as
/// the web root) and waits until `/readyz` answers 200.
pub fn start_at(models: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(["serve", "--addr", "127.0.0.1:0", "--models"])
        .arg(models)
        .args(["--web"])
        .arg(models)
        .args(extra)
        .env("RUST_LOG", "warn")
        .envs(env.iter().copied())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start freespace serve");
    let mut out = child.stdout.take().expect("stdout");
    let mut line = Vec::new();
    let mut b = [0u8; 1];
    while out.read(&mut b).map(|n| n == 1).unwrap_or(false) && b[0] != b'\n' {
        line.push(b[0]);
    }
    let line = String::from_utf8_lossy(&line).to_string();
    let addr = line.rsplit("http://").next().and_then(|a| a.trim().parse().ok());
    let addr: SocketAddr = match addr {
        Some(a) => a,
        None => {
            let _ = child.kill();
            panic!("no listening line from the server: '{line}'");
        }
    };
    let s = Server {
        child,
        addr,
        _models: None,
    };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(120) {
        if get(&s, "/readyz").0 == 200 {
            return s;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("server never became ready");
}

pub struct Resp {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Resp {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "status {} body is not JSON ({e}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }
}

pub fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(p) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..p]).trim(), 16).unwrap_or(0);
        if n == 0 || b.len() < p + 2 + n {
            return out;
        }
        out.extend_from_slice(&b[p + 2..p + 2 + n]);
        b = &b[(p + 4 + n).min(b.len())..];
    }
}

pub fn raw(addr: SocketAddr, head: &str, body: &[u8]) -> Resp {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(120))).expect("timeout");
    // A server may answer (413) and close before the whole body is sent: ignore write errors.
    let _ = s.write_all(head.as_bytes());
    let _ = s.write_all(body);
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let split = buf.windows(4).position(|w| w == b"\r\n\r\n").unwrap_or_else(|| {
        panic!(
            "no HTTP response (got {} bytes: {:?})",
            buf.len(),
            String::from_utf8_lossy(&buf)
        )
    });
    let head_text = String::from_utf8_lossy(&buf[..split]).to_string();
    let mut lines = head_text.split("\r\n");
    let status: u16 = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .and_then(|c| c.parse().ok())
        .expect("status line");
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| {
            l.split_once(':')
                .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        })
        .collect();
    let mut body = buf[split + 4..].to_vec();
    if headers
        .iter()
        .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"))
    {
        body = dechunk(&body);
    }
    Resp { status, headers, body }
}

pub fn get(s: &Server, path: &str) -> (u16, Vec<u8>) {
    let r = raw(
        s.addr,
        &format!("GET {path} HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n"),
        &[],
    );
    (r.status, r.body)
}

pub const BOUNDARY: &str = "freespaceTESTboundary7MA4YWxk";

pub enum Part<'a> {
    File(&'a str, &'a [u8]),
    Text(&'a str, &'a str),
}

pub fn multipart(parts: &[Part]) -> Vec<u8> {
    let mut b = Vec::new();
    for p in parts {
        b.extend_from_slice(format!("--{BOUNDARY}\r\n").as_bytes());
        match p {
            Part::File(name, data) => {
                b.extend_from_slice(
                    format!("Content-Disposition: form-data; name=\"{name}\"; filename=\"{name}.bin\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes(),
                );
                b.extend_from_slice(data);
            }
            Part::Text(name, v) => {
                b.extend_from_slice(format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n{v}").as_bytes());
            }
        }
        b.extend_from_slice(b"\r\n");
    }
    b.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    b
}

pub fn post_with(addr: SocketAddr, ctype: &str, accept: &str, body: &[u8]) -> Resp {
    let head = format!(
        "POST /segment HTTP/1.1\r\nHost: t\r\nConnection: close\r\nContent-Type: {ctype}\r\nAccept: {accept}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    raw(addr, &head, body)
}

pub fn post(addr: SocketAddr, parts: &[Part]) -> Resp {
    post_with(
        addr,
        &format!("multipart/form-data; boundary={BOUNDARY}"),
        "application/json",
        &multipart(parts),
    )
}

pub fn png(w: usize, h: usize, data: &[u8], c: ExtendedColorType) -> Vec<u8> {
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(data, w as u32, h as u32, c)
        .expect("png");
    out
}

pub fn rgb_png(img: &RgbImage) -> Vec<u8> {
    png(img.width(), img.height(), img.as_raw(), ExtendedColorType::Rgb8)
}

pub fn mask_png(m: &Mask) -> Vec<u8> {
    png(m.width(), m.height(), &m.to_u8(), ExtendedColorType::L8)
}

pub fn depth_png(d: &DepthMap) -> Vec<u8> {
    let mm: Vec<u8> = d
        .as_slice()
        .iter()
        .map(|&v| {
            if DepthMap::is_valid(v) {
                (v * 1000.0).round().clamp(0.0, 65535.0) as u16
            } else {
                0
            }
        })
        .flat_map(|v| v.to_ne_bytes())
        .collect();
    png(d.width(), d.height(), &mm, ExtendedColorType::L16)
}

pub fn scene(w: usize, h: usize, seed: u64) -> Scene {
    render(&SceneParams {
        width: w,
        height: h,
        seed,
        ..Default::default()
    })
}

pub fn decode_mask(b64: &str) -> Mask {
    let bytes = base64::engine::general_purpose::STANDARD.decode(b64).expect("base64");
    let img = image::load_from_memory(&bytes).expect("mask png").to_luma8();
    Mask::from_u8(img.width() as usize, img.height() as usize, img.as_raw()).expect("mask")
}

pub fn empty_models() -> tempfile::TempDir {
    tempfile::tempdir().expect("tmp")
}

pub fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

/// A PNG whose IHDR declares `w × h` (valid CRC), followed by the original data.
pub fn png_with_dims(valid: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut b = valid.to_vec();
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}
