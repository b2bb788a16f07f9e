//! `freespace serve` against slow and hostile clients, over real TCP: the binary on a free port,
//! configured through its `FREESPACE_*` variables (small timeouts, so each test takes a second
//! or two), raw HTTP/1.1 on loopback.
//!
//! - timeouts: idle sockets and half-sent heads (`--header-timeout`), idle keep-alive
//!   (`--keep-alive-timeout`, longer than the header one), a trickled upload (`--body-timeout`,
//!   `--request-timeout`), the connection cap (`--max-connections`), SIGTERM with a stalled
//!   upload (`--shutdown-grace`);
//! - every error is JSON (404, 405, 414, 431), and what hyper answers itself (malformed heads);
//! - hostile images: an ICC-profile bomb, a JPEG declaring 6000×6000 in a few hundred bytes (and
//!   one padded with 300 KB of comments, refused from its scan's size), a PNG declaring more
//!   pixels than deflate can hold; messages in the user's terms;
//! - what is echoed (form values, field names, content types, request ids) is capped;
//! - a label that is entirely `label_ignore` gives null metrics and a note.

mod common;

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use freespace_core::image::RgbImage;
use image::codecs::jpeg::JpegEncoder;
use image::{ExtendedColorType, ImageEncoder};
use serde_json::Value;

/// Reads until the server closes the connection or `wait` passes; `true` when it closed
/// (EOF or reset) in time.
fn read_until_closed(s: &mut TcpStream, wait: Duration) -> (Vec<u8>, bool) {
    let deadline = Instant::now() + wait;
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return (got, false);
        }
        let _ = s.set_read_timeout(Some(left.max(Duration::from_millis(1))));
        match s.read(&mut buf) {
            Ok(0) => return (got, true),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => return (got, false),
            Err(_) => return (got, true),
        }
    }
}

/// Reads one response with a `content-length` body from a kept-alive connection.
fn read_response(s: &mut TcpStream) -> (u16, String) {
    s.set_read_timeout(Some(PATIENCE)).expect("timeout");
    let mut buf = Vec::new();
    let mut b = [0u8; 1];
    while !buf.ends_with(b"\r\n\r\n") {
        match s.read(&mut b) {
            Ok(1) => buf.push(b[0]),
            other => panic!("connection ended inside a response head ({other:?}): {:?}", String::from_utf8_lossy(&buf)),
        }
    }
    let head = String::from_utf8_lossy(&buf).to_string();
    let status = head.split(' ').nth(1).and_then(|c| c.parse().ok()).expect("status");
    let len: usize = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length").then(|| v.trim().parse().ok())?
        })
        .expect("content-length");
    let mut body = vec![0u8; len];
    s.read_exact(&mut body).expect("body");
    (status, String::from_utf8_lossy(&body).to_string())
}

fn connect(addr: SocketAddr) -> TcpStream {
    TcpStream::connect(addr).expect("connect")
}

/// How long a test waits for what the server reports before failing: generous, so a busy
/// machine (load average 10 on 2 cores) slows a test down instead of failing it.
const PATIENCE: Duration = Duration::from_secs(60);

/// Calls `done` every 20 ms until it returns `true`; panics naming `what` after [`PATIENCE`].
fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < PATIENCE, "timed out after {PATIENCE:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn metrics_text(s: &Server) -> String {
    String::from_utf8_lossy(&get(s, "/metrics").1).to_string()
}

/// The value of a metric line `name value` (`name` with its labels).
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok()))
}

fn small_png() -> Vec<u8> {
    rgb_png(&scene(64, 48, 5).rgb)
}

fn jpeg_of(img: &RgbImage, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(img.as_raw(), img.width() as u32, img.height() as u32, ExtendedColorType::Rgb8)
        .expect("jpeg");
    out
}

fn error_json(r: &Resp) -> Value {
    let j = r.json();
    assert!(j["error"].is_string() && j["message"].is_string(), "{j}");
    assert_eq!(j["status"].as_u64(), Some(r.status as u64), "{j}");
    j
}

const MP: &str = "multipart/form-data; boundary=freespaceTESTboundary7MA4YWxk";

// ---- 1. timeouts and connection limits ----------------------------------------------------

#[test]
fn idle_sockets_and_half_sent_heads_are_closed_after_the_header_timeout() {
    let s = start_env(
        empty_models(),
        &["--workers", "1"],
        &[("FREESPACE_HEADER_TIMEOUT", "0.5"), ("FREESPACE_KEEP_ALIVE_TIMEOUT", "30")],
    );
    // Connected, nothing sent.
    let mut idle = connect(s.addr);
    // Half a head.
    let mut half = connect(s.addr);
    half.write_all(b"GET /healthz HTTP/1.1\r\nHost: t\r\n").expect("write");
    // A head trickled at 10 bytes/s: it would take 30 s, so the server must close it before
    // the last byte (a write fails once the server has closed).
    let addr = s.addr;
    let trickle = std::thread::spawn(move || {
        let mut t = connect(addr);
        let head = format!("GET /healthz HTTP/1.1\r\nHost: t\r\nUser-Agent: slowloris/{}\r\n\r\n", "1".repeat(240));
        let _ = t.set_read_timeout(Some(Duration::from_millis(100)));
        let mut buf = [0u8; 256];
        for (sent, b) in head.bytes().enumerate() {
            if t.write_all(&[b]).is_err() {
                return Ok(sent);
            }
            // The pace: one byte per 100 ms, reading what the server may send meanwhile.
            match t.read(&mut buf) {
                Ok(0) => return Ok(sent + 1),
                Ok(n) => return Err(format!("answered: {:?}", String::from_utf8_lossy(&buf[..n]))),
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Err(_) => return Ok(sent + 1),
            }
        }
        Err(format!("all {} bytes of the head were accepted", head.len()))
    });
    for (name, c) in [("idle", &mut idle), ("half head", &mut half)] {
        let (got, closed) = read_until_closed(c, PATIENCE);
        assert!(closed, "{name}: still open after {PATIENCE:?} with --header-timeout 0.5");
        assert!(got.is_empty(), "{name}: {:?}", String::from_utf8_lossy(&got));
    }
    let sent = trickle.join().expect("trickle");
    assert!(sent.is_ok(), "trickled head not closed by --header-timeout 0.5: {sent:?}");
    // The server still answers, and counted the three.
    assert_eq!(get(&s, "/healthz").0, 200);
    let m = metrics_text(&s);
    let n = metric(&m, "freespace_connections_closed_total{reason=\"header\"}").unwrap_or(0.0);
    assert!(n >= 3.0, "{m}");
}

#[test]
fn idle_keep_alive_connections_are_closed_and_reusable_until_then() {
    // A keep-alive limit longer than the header one: the connection must outlive the header
    // timeout between requests.
    let s = start_env(
        empty_models(),
        &["--workers", "1"],
        &[("FREESPACE_HEADER_TIMEOUT", "0.3"), ("FREESPACE_KEEP_ALIVE_TIMEOUT", "5")],
    );
    let mut c = connect(s.addr);
    for i in 0..3 {
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n").expect("write");
        let (status, body) = read_response(&mut c);
        assert_eq!((status, body.as_str()), (200, "ok\n"), "request {i}");
        // Idle for over 3 header timeouts, well within the keep-alive one.
        std::thread::sleep(Duration::from_millis(1000));
    }
    let (got, closed) = read_until_closed(&mut c, PATIENCE);
    assert!(closed, "idle keep-alive connection still open after {PATIENCE:?} with --keep-alive-timeout 5");
    assert!(got.is_empty());
    let m = metrics_text(&s);
    assert!(
        metric(&m, "freespace_connections_closed_total{reason=\"keep_alive\"}").unwrap_or(0.0) >= 1.0,
        "{m}"
    );
}

/// Starts `POST /segment` declaring `len` body bytes and sends one byte every 50 ms; returns
/// the response once one arrives (within `wait`).
fn trickle_upload(addr: SocketAddr, len: usize, wait: Duration) -> Option<Resp> {
    let mut c = connect(addr);
    let head = format!(
        "POST /segment HTTP/1.1\r\nHost: t\r\nConnection: close\r\nContent-Type: {MP}\r\nContent-Length: {len}\r\n\r\n"
    );
    c.write_all(head.as_bytes()).expect("head");
    let body = multipart(&[Part::File("image", &vec![7u8; len])]);
    let t0 = Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let mut i = 0;
    c.set_read_timeout(Some(Duration::from_millis(50))).expect("timeout");
    while t0.elapsed() < wait {
        if got.is_empty() && i < body.len() {
            if c.write_all(&body[i..i + 1]).is_err() {
                // Closed: read what was answered.
            }
            i += 1;
        }
        match c.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(_) => break,
        }
    }
    let split = got.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&got[..split]).to_string();
    let status = head.split(' ').nth(1)?.parse().ok()?;
    Some(Resp {
        status,
        headers: Vec::new(),
        body: got[split + 4..].to_vec(),
    })
}

#[test]
fn a_trickled_upload_gets_408_after_the_body_timeout() {
    let s = start_env(
        empty_models(),
        &["--workers", "1"],
        &[("FREESPACE_BODY_TIMEOUT", "0.5"), ("FREESPACE_REQUEST_TIMEOUT", "30")],
    );
    let r = trickle_upload(s.addr, 5000, PATIENCE).expect("no answer in time with --body-timeout 0.5");
    assert_eq!(r.status, 408, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(error_json(&r)["error"], "body_timeout");
    assert_eq!(get(&s, "/healthz").0, 200);
}

#[test]
fn the_request_timeout_bounds_a_trickled_upload_too() {
    let s = start_env(
        empty_models(),
        &["--workers", "1"],
        &[("FREESPACE_BODY_TIMEOUT", "60"), ("FREESPACE_REQUEST_TIMEOUT", "0.5")],
    );
    let r = trickle_upload(s.addr, 5000, PATIENCE).expect("no answer in time with --request-timeout 0.5");
    assert_eq!(r.status, 408, "{}", String::from_utf8_lossy(&r.body));
    let j = error_json(&r);
    assert_eq!(j["error"], "request_timeout");
    assert!(j["message"].as_str().is_some_and(|m| m.contains("still arriving")), "{j}");
}

/// Opens `cap` connections the server has all accepted: `cap - 1` idle ones and a kept-alive
/// probe that saw `freespace_connections_open` equal `cap` on `/metrics`. Retries from scratch
/// while a slot is still held by an earlier, already-closed connection (the server then refuses
/// one of ours with a 503 and closes it).
fn hold_all_slots(s: &Server, cap: usize) -> (Vec<TcpStream>, TcpStream) {
    let t0 = Instant::now();
    loop {
        assert!(t0.elapsed() < PATIENCE, "timed out after {PATIENCE:?} holding {cap} connections");
        let held: Vec<TcpStream> = (1..cap).map(|_| connect(s.addr)).collect();
        let mut probe = connect(s.addr);
        let mut all_ours = false;
        let probe_t0 = Instant::now();
        while probe_t0.elapsed() < Duration::from_secs(5) {
            let Some(open) = probe_open_connections(&mut probe) else { break };
            if open == cap as f64 {
                // Ours only if none of the idle ones was refused (a refused one has a 503 to
                // read and is closed; an accepted idle one has nothing to read yet).
                all_ours = held.iter().all(|h| {
                    let _ = h.set_nonblocking(true);
                    let alive = matches!(h.peek(&mut [0u8; 1]), Err(e) if e.kind() == ErrorKind::WouldBlock);
                    let _ = h.set_nonblocking(false);
                    alive
                });
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if all_ours {
            return (held, probe);
        }
        drop(held);
        drop(probe);
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `freespace_connections_open` as the server reports it on this kept-alive connection, or
/// `None` when the server refused or closed it.
fn probe_open_connections(probe: &mut TcpStream) -> Option<f64> {
    probe.write_all(b"GET /metrics HTTP/1.1\r\nHost: t\r\n\r\n").ok()?;
    let _ = probe.set_read_timeout(Some(PATIENCE));
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        match probe.read(&mut b) {
            Ok(1) => head.push(b[0]),
            _ => return None,
        }
    }
    let head = String::from_utf8_lossy(&head).to_string();
    if !head.starts_with("HTTP/1.1 200") {
        return None;
    }
    let len: usize = head.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.eq_ignore_ascii_case("content-length").then(|| v.trim().parse().ok())?
    })?;
    let mut body = vec![0u8; len];
    probe.read_exact(&mut body).ok()?;
    metric(&String::from_utf8_lossy(&body), "freespace_connections_open")
}

#[test]
fn connections_beyond_the_cap_get_503_and_are_closed_at_once() {
    let s = start_env(
        empty_models(),
        &["--workers", "1"],
        &[
            ("FREESPACE_MAX_CONNECTIONS", "3"),
            ("FREESPACE_HEADER_TIMEOUT", "600"),
            ("FREESPACE_KEEP_ALIVE_TIMEOUT", "600"),
        ],
    );
    // Two idle connections and a kept-alive third that asks /metrics until the server reports
    // all three accepted: then the cap is reached. The start-up readiness poll's connection may
    // still hold a slot for a moment after it closed, and then one of ours is refused: start
    // again until the server holds exactly our three.
    let (held, _probe) = hold_all_slots(&s, 3);
    for i in 0..2 {
        let mut c = connect(s.addr);
        let (got, closed) = read_until_closed(&mut c, PATIENCE);
        assert!(closed, "extra connection {i} still open after {PATIENCE:?} with --max-connections 3");
        let text = String::from_utf8_lossy(&got).to_string();
        assert!(text.starts_with("HTTP/1.1 503 "), "{text}");
        let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
        let j: Value = serde_json::from_str(body).expect("json body");
        assert_eq!(j["error"], "too_many_connections");
    }
    drop(held);
    drop(_probe);
    // Once the held ones are gone, requests are served again.
    let t0 = Instant::now();
    loop {
        let mut c = connect(s.addr);
        c.write_all(b"GET /metrics HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n").expect("write");
        let (got, _) = read_until_closed(&mut c, PATIENCE);
        let text = String::from_utf8_lossy(&got).to_string();
        if text.starts_with("HTTP/1.1 200") {
            assert!(metric(&text, "freespace_connections_refused_total").unwrap_or(0.0) >= 2.0, "{text}");
            break;
        }
        assert!(t0.elapsed() < PATIENCE, "not served after the held connections closed: {text}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn sigterm_drops_a_stalled_upload_after_the_shutdown_grace() {
    let mut s = start_env(
        empty_models(),
        &["--workers", "1"],
        &[
            ("FREESPACE_SHUTDOWN_GRACE", "0.5"),
            ("FREESPACE_BODY_TIMEOUT", "600"),
            ("FREESPACE_REQUEST_TIMEOUT", "600"),
            ("FREESPACE_HEADER_TIMEOUT", "600"),
        ],
    );
    let mut c = connect(s.addr);
    c.write_all(
        format!("POST /segment HTTP/1.1\r\nHost: t\r\nContent-Type: {MP}\r\nContent-Length: 100000\r\n\r\n--freespaceTESTboundary7MA4YWxk\r\n").as_bytes(),
    )
    .expect("write");
    // The upload is in flight once its head is read (the /metrics request counts itself).
    wait_until("freespace_requests_in_flight 2 on /metrics (the stalled upload and this request)", || {
        metric(&metrics_text(&s), "freespace_requests_in_flight").is_some_and(|n| n >= 2.0)
    });
    let pid = s.child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().expect("kill").success());
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = s.child.try_wait().expect("wait") {
            break st;
        }
        assert!(
            t0.elapsed() < PATIENCE,
            "still running {PATIENCE:?} after SIGTERM with a stalled upload and --shutdown-grace 0.5"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
    let (_, closed) = read_until_closed(&mut c, PATIENCE);
    assert!(closed, "the stalled connection was not closed");
}

#[test]
fn serve_help_documents_every_limit_flag() {
    let o = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(["serve", "--help"])
        .output()
        .expect("run");
    let text = String::from_utf8_lossy(&o.stdout);
    for (flag, env) in [
        ("--header-timeout", "FREESPACE_HEADER_TIMEOUT"),
        ("--body-timeout", "FREESPACE_BODY_TIMEOUT"),
        ("--request-timeout", "FREESPACE_REQUEST_TIMEOUT"),
        ("--keep-alive-timeout", "FREESPACE_KEEP_ALIVE_TIMEOUT"),
        ("--max-connections", "FREESPACE_MAX_CONNECTIONS"),
        ("--max-uploads", "FREESPACE_MAX_UPLOADS"),
        ("--shutdown-grace", "FREESPACE_SHUTDOWN_GRACE"),
        ("--min-jpeg-bytes-per-mpx", "FREESPACE_MIN_JPEG_BYTES_PER_MPX"),
    ] {
        assert!(text.contains(flag) && text.contains(env), "{flag} / {env} missing from:\n{text}");
    }
    // A bad value is refused with the flag's name.
    let o = Command::new(env!("CARGO_BIN_EXE_freespace"))
        .args(["serve", "--header-timeout", "soon"])
        .output()
        .expect("run");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--header-timeout"));
}

// ---- 2. every error is JSON ---------------------------------------------------------------

#[test]
fn every_error_response_has_the_json_error_body() {
    let s = start(empty_models(), &["--workers", "1"]);
    let req = |head: &str| raw(s.addr, head, b"");
    let r = req("GET /no/such/thing HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n");
    assert_eq!(r.status, 404);
    let j = error_json(&r);
    assert_eq!(j["error"], "not_found");
    assert!(j["message"].as_str().is_some_and(|m| m.contains("GET /no/such/thing")), "{j}");

    let r = req("POST /healthz HTTP/1.1\r\nHost: t\r\nConnection: close\r\nContent-Length: 0\r\n\r\n");
    assert_eq!(r.status, 405);
    assert_eq!(error_json(&r)["error"], "method_not_allowed");
    assert!(r.header("allow").is_some_and(|a| a.contains("GET")), "{:?}", r.headers);
    let r = req("DELETE /segment HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n");
    assert_eq!(r.status, 405);
    error_json(&r);

    let long = "a".repeat(9000);
    let r = req(&format!("GET /healthz?q={long} HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n"));
    assert_eq!(r.status, 414);
    assert_eq!(error_json(&r)["error"], "uri_too_long");

    let big = "b".repeat(20_000);
    let r = req(&format!("GET /healthz HTTP/1.1\r\nHost: t\r\nX-Big: {big}\r\nConnection: close\r\n\r\n"));
    assert_eq!(r.status, 431);
    assert_eq!(error_json(&r)["error"], "headers_too_large");
    let many: String = (0..150).map(|i| format!("X-H{i}: v\r\n")).collect();
    let r = req(&format!("GET /healthz HTTP/1.1\r\nHost: t\r\n{many}Connection: close\r\n\r\n"));
    assert_eq!(r.status, 431);
    error_json(&r);

    // What hyper answers itself, before any of our code runs (no body possible; see
    // conn.rs): a head it cannot parse (400), one beyond its buffer (431) or with more than
    // 200 fields (431), a URI over 65534 bytes (414). It closes the connection; the server is
    // unaffected.
    for (head, want) in [
        ("THIS IS NOT HTTP\r\n\r\n".to_string(), 400),
        ("GET /healthz HTTP/1.1\r\nHost: t\r\nBad Header\r\n\r\n".to_string(), 400),
        (format!("GET /healthz HTTP/1.1\r\nHost: t\r\nX-Huge: {}\r\n\r\n", "c".repeat(200_000)), 431),
        (format!("GET /healthz HTTP/1.1\r\nHost: t\r\n{}\r\n", "X-A: b\r\n".repeat(250)), 431),
        (format!("GET /{} HTTP/1.1\r\nHost: t\r\n\r\n", "u".repeat(70_000)), 414),
    ] {
        let r = req(&head);
        assert_eq!(r.status, want, "{}", &head[..40.min(head.len())]);
        assert_eq!(r.header("connection"), Some("close"));
    }
    assert_eq!(get(&s, "/healthz").0, 200);
}

// ---- 3. memory ----------------------------------------------------------------------------

/// A zlib stream that inflates to `n` zero bytes: a literal 0, then fixed-Huffman matches of
/// 258 bytes at distance 1 (13 bits each), end of block, Adler-32.
fn zlib_zeros(n: usize) -> Vec<u8> {
    struct Bits {
        out: Vec<u8>,
        acc: u32,
        nbits: u32,
    }
    impl Bits {
        fn put(&mut self, v: u32, n: u32) {
            // LSB first.
            for i in 0..n {
                self.acc |= ((v >> i) & 1) << self.nbits;
                self.nbits += 1;
                if self.nbits == 8 {
                    self.out.push(self.acc as u8);
                    self.acc = 0;
                    self.nbits = 0;
                }
            }
        }
        fn huff(&mut self, code: u32, len: u32) {
            // Huffman codes go MSB first.
            for i in (0..len).rev() {
                self.put((code >> i) & 1, 1);
            }
        }
    }
    let mut b = Bits {
        out: vec![0x78, 0x01],
        acc: 0,
        nbits: 0,
    };
    b.put(1, 1); // BFINAL
    b.put(1, 2); // fixed Huffman
    b.huff(0x30, 8); // literal 0
    let matches = (n - 1) / 258;
    for _ in 0..matches {
        b.huff(0b1100_0101, 8); // length 258 (code 285)
        b.huff(0, 5); // distance 1
    }
    for _ in 0..(n - 1 - matches * 258) {
        b.huff(0x30, 8);
    }
    b.huff(0, 7); // end of block
    if b.nbits > 0 {
        b.out.push(b.acc as u8);
    }
    let adler = (((n % 65521) as u32) << 16) | 1;
    b.out.extend_from_slice(&adler.to_be_bytes());
    b.out
}

fn chunk(kind: &[u8], data: &[u8]) -> Vec<u8> {
    let mut c = (data.len() as u32).to_be_bytes().to_vec();
    c.extend_from_slice(kind);
    c.extend_from_slice(data);
    let mut crc_in = kind.to_vec();
    crc_in.extend_from_slice(data);
    c.extend_from_slice(&crc32(&crc_in).to_be_bytes());
    c
}

/// `png` with `extra` chunks inserted right after IHDR (`at_start`: before it).
fn png_with_chunks(png: &[u8], extra: &[u8], at_start: bool) -> Vec<u8> {
    let at = if at_start { 8 } else { 33 };
    let mut out = png[..at].to_vec();
    out.extend_from_slice(extra);
    out.extend_from_slice(&png[at..]);
    out
}

/// The photo `jpg` with its frame header (SOF0) claiming `w × h`.
fn jpeg_claiming(jpg: &[u8], w: u16, h: u16) -> Vec<u8> {
    let mut b = jpg.to_vec();
    let sof = b.windows(2).position(|x| x == [0xFF, 0xC0]).expect("SOF0");
    b[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    b[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    b
}

fn vm_hwm_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

#[test]
fn an_icc_profile_bomb_costs_at_most_the_metadata_budget() {
    let s = start(empty_models(), &["--workers", "1"]);
    let img = small_png();
    // ICC profile bomb: a 3.4 MB iCCP chunk that inflates to 511 MiB.
    let mut iccp = b"bomb\0\0".to_vec();
    iccp.extend_from_slice(&zlib_zeros(511 << 20));
    let bomb = png_with_chunks(&img, &chunk(b"iCCP", &iccp), false);
    let before = vm_hwm_kb(s.child.id());
    let r = post(s.addr, &[Part::File("image", &bomb)]);
    // The profile is dropped (photos are read without colour management); the image is fine.
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    if let (Some(a), Some(b)) = (before, vm_hwm_kb(s.child.id())) {
        assert!(b - a < 100_000, "peak RSS grew by {} MB on the ICC bomb", (b - a) / 1000);
        println!("ICC bomb: server VmHWM {a} kB -> {b} kB");
    }
}

#[test]
fn images_declaring_more_pixels_than_their_bytes_can_hold_are_refused() {
    let s = start(empty_models(), &["--workers", "1"]);
    let img = small_png();
    // A JPEG declaring 6000×6000 in a few hundred bytes.
    let jpg = jpeg_of(&scene(16, 16, 1).rgb, 80);
    let fake = jpeg_claiming(&jpg, 6000, 6000);
    assert!(fake.len() < 1000);
    let r = post(s.addr, &[Part::File("image", &fake)]);
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
    let j = error_json(&r);
    assert_eq!(j["error"], "implausible_size");
    let m = j["message"].as_str().unwrap_or("");
    assert!(m.contains("6000x6000") && m.contains("--min-jpeg-bytes-per-mpx"), "{m}");
    // A PNG declaring more pixels than deflate can expand its bytes to.
    let fake = png_with_dims(&img, 6000, 6000);
    let r = post(s.addr, &[Part::File("image", &fake)]);
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(error_json(&r)["error"], "implausible_size");
    // A real JPEG photo of the same scene is fine.
    let r = post(s.addr, &[Part::File("image", &jpeg_of(&scene(320, 240, 2).rgb, 75))]);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
}

/// `jpg` with `pad` bytes of comment (COM) segments inserted after its start-of-image marker.
fn jpeg_padded(jpg: &[u8], pad: usize) -> Vec<u8> {
    let mut b = jpg[..2].to_vec();
    let mut left = pad;
    while left > 0 {
        let n = left.min(65533);
        b.extend_from_slice(&[0xFF, 0xFE]);
        b.extend_from_slice(&((n + 2) as u16).to_be_bytes());
        b.extend(std::iter::repeat_n(b' ', n));
        left -= n;
    }
    b.extend_from_slice(&jpg[2..]);
    b
}

#[test]
fn a_forged_jpeg_padded_with_comments_is_refused_from_its_scan_size() {
    let s = start(empty_models(), &["--workers", "1"]);
    // A 16×16 photo's scan under a frame header claiming 6000×6000, padded with 300 KB of
    // comments: the file passes the 8000 bytes per megapixel rule (288 000 bytes), its scan
    // does not. Decoded, it was a grey 36 Mpx image (+208 MB of peak RSS, 6 s).
    let jpg = jpeg_of(&RgbImage::from_raw(16, 16, vec![90u8; 16 * 16 * 3]).expect("img"), 80);
    let fake = jpeg_padded(&jpeg_claiming(&jpg, 6000, 6000), 300_000);
    assert!(fake.len() > 288_000);
    let scan = freespace_server::http::decode::jpeg_scans(&fake).data_bytes;
    assert!(scan < 100, "scan of {scan} bytes");
    let before = vm_hwm_kb(s.child.id());
    let r = post(s.addr, &[Part::File("image", &fake)]);
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.body));
    let j = error_json(&r);
    assert_eq!(j["error"], "implausible_size");
    let m = j["message"].as_str().unwrap_or("");
    assert!(
        m.contains("6000x6000") && m.contains(&format!("only {scan} of its {} bytes are compressed image data", fake.len()))
            && m.contains("--min-jpeg-bytes-per-mpx"),
        "{m}"
    );
    if let (Some(a), Some(b)) = (before, vm_hwm_kb(s.child.id())) {
        assert!(b - a < 50_000, "peak RSS grew by {} MB on the forged JPEG", (b - a) / 1000);
        println!("forged 6000x6000 JPEG: server VmHWM {a} kB -> {b} kB");
    }
    // Real JPEGs keep passing, padded with comments or not: rendered scenes and flat images,
    // small and large, at quality 75-95.
    let flat = RgbImage::from_raw(64, 48, vec![128u8; 64 * 48 * 3]).expect("img");
    for (name, img) in [("scene 640x480", scene(640, 480, 4).rgb), ("scene 64x48", scene(64, 48, 4).rgb), ("flat 64x48", flat)] {
        for q in [75u8, 95] {
            for pad in [0, 70_000] {
                let r = post(s.addr, &[Part::File("image", &jpeg_padded(&jpeg_of(&img, q), pad))]);
                assert_eq!(r.status, 200, "{name} q{q} + {pad} comment bytes: {}", String::from_utf8_lossy(&r.body));
            }
        }
    }
}

#[test]
fn the_jpeg_floor_can_be_relaxed() {
    let s = start_env(empty_models(), &["--workers", "1"], &[("FREESPACE_MIN_JPEG_BYTES_PER_MPX", "0")]);
    // 2000×1500 declared in well under 8000 bytes per megapixel: accepted without the floor.
    let jpg = jpeg_of(&scene(16, 16, 1).rgb, 80);
    let fake = jpeg_claiming(&jpg, 2000, 1500);
    let r = post(s.addr, &[Part::File("image", &fake)]);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
}

/// The floor's margin on real photos: the 65 hospital photos, re-encoded as JPEG at quality 5
/// (far below any camera's), keep well above 8000 bytes per megapixel of compressed image data
/// (the scans alone, as the server counts them). Skips without the data.
#[test]
fn jpeg_floor_leaves_real_photos_alone() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/hospital/images");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        println!("SKIP jpeg_floor_leaves_real_photos_alone: {} is absent", dir.display());
        return;
    };
    let mut worst = (f64::INFINITY, String::new());
    let mut n = 0;
    for e in entries.flatten() {
        let Ok(img) = image::open(e.path()) else { continue };
        let rgb = img.to_rgb8();
        let (w, h) = rgb.dimensions();
        let mut out = Vec::new();
        JpegEncoder::new_with_quality(&mut out, 5)
            .write_image(rgb.as_raw(), w, h, ExtendedColorType::Rgb8)
            .expect("jpeg");
        let scan = freespace_server::http::decode::jpeg_scans(&out).data_bytes;
        let per_mpx = scan as f64 / (w as f64 * h as f64 / 1e6);
        n += 1;
        if per_mpx < worst.0 {
            worst = (per_mpx, e.file_name().to_string_lossy().to_string());
        }
    }
    println!("{n} hospital photos at JPEG quality 5: at least {:.0} scan bytes per megapixel ({})", worst.0, worst.1);
    assert!(n > 0);
    assert!(worst.0 > 2.0 * 8000.0, "{worst:?}");
}

// ---- 6. messages in the user's terms -------------------------------------------------------

/// The message of the error `parts` get (status `want`), checked for decoder internals.
fn user_message(s: &Server, parts: &[Part], want: u16) -> String {
    let r = post(s.addr, parts);
    assert_eq!(r.status, want, "{}", String::from_utf8_lossy(&r.body));
    let m = error_json(&r)["message"].as_str().unwrap_or("").to_string();
    for leak in ["ChunkType", "critical:", "Format error", "{", "fDAT"] {
        assert!(!m.contains(leak), "message leaks '{leak}': {m}");
    }
    m
}

#[test]
fn a_size_over_the_limit_is_reported_with_its_numbers() {
    let s = start(empty_models(), &["--workers", "1"]);
    let img = small_png();
    // 2147483647×1: the numbers and the flag.
    let m = user_message(&s, &[Part::File("image", &png_with_dims(&img, 2147483647, 1))], 413);
    assert!(m.contains("2147483647x1") && m.contains("--max-pixels"), "{m}");
    let m = user_message(&s, &[Part::File("image", &png_with_dims(&img, 70_000, 70_000))], 413);
    assert!(m.contains("70000x70000 = 4900000000 pixels"), "{m}");
}

#[test]
fn decoder_errors_are_reworded_without_decoder_internals() {
    let s = start(empty_models(), &["--workers", "1"]);
    let img = small_png();
    let message = |parts: &[Part], want: u16| -> String { user_message(&s, parts, want) };
    // An unknown critical chunk with a non-ASCII name.
    let m = message(
        &[Part::File("image", &png_with_chunks(&img, &chunk(&[b'A', 0xAB, 0xAB, 0xAB], b"x"), false))],
        422,
    );
    assert!(m.contains("chunk 'A\\xAB\\xAB\\xAB'"), "{m}");
    // An ancillary chunk before IHDR.
    let m = message(
        &[Part::File("image", &png_with_chunks(&img, &chunk(&[0xAB; 4], b"x"), true))],
        422,
    );
    assert!(m.contains("IHDR"), "{m}");
    // Pixel data cut short (but not below deflate's bound).
    let mut short = img.clone();
    let idat = short.windows(4).position(|w| w == b"IDAT").expect("IDAT") - 4;
    let len = u32::from_be_bytes(short[idat..idat + 4].try_into().expect("len")) as usize;
    let keep = len / 3;
    let mut cut = short[..idat].to_vec();
    cut.extend_from_slice(&chunk(b"IDAT", &short[idat + 8..idat + 8 + keep]));
    cut.extend_from_slice(&chunk(b"IEND", b""));
    short = cut;
    let m = message(&[Part::File("image", &short)], 422);
    assert!(m.contains("truncated") || m.contains("corrupt"), "{m}");
}

// ---- 4. echoes ----------------------------------------------------------------------------

#[test]
fn echoed_input_is_capped() {
    let s = start(empty_models(), &["--workers", "1"]);
    let img = small_png();
    let check = |r: &Resp, want: u16| -> String {
        assert_eq!(r.status, want, "{}", String::from_utf8_lossy(&r.body[..r.body.len().min(300)]));
        let m = error_json(r)["message"].as_str().unwrap_or("").to_string();
        assert!(m.len() < 300, "message of {} bytes: {}…", m.len(), &m[..200.min(m.len())]);
        m
    };
    let huge = "9".repeat(10 << 20);
    check(&post(s.addr, &[Part::File("image", &img), Part::Text("k", &huge)]), 422);
    let long = "9".repeat(1000);
    let m = check(&post(s.addr, &[Part::File("image", &img), Part::Text("k", &long)]), 422);
    assert!(m.contains("…(1000 bytes)"), "{m}");
    let m = check(&post(s.addr, &[Part::File("image", &img), Part::Text("mode", &"z".repeat(900))]), 422);
    assert!(m.contains("…(900 bytes)"), "{m}");
    let name = "x".repeat(5000);
    check(&post(s.addr, &[Part::File("image", &img), Part::Text(&name, "1")]), 400);
    let body = multipart(&[Part::File("image", &img)]);
    check(&post_with(s.addr, &format!("text/{}", "p".repeat(5000)), "application/json", &body), 415);
    let r = raw(
        s.addr,
        &format!("GET /{} HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n", "n".repeat(5000)),
        b"",
    );
    let m = check(&r, 404);
    assert!(m.contains("…(5001 bytes)"), "{m}");
}

#[test]
fn request_ids_are_sanitised() {
    let s = start(empty_models(), &["--workers", "1"]);

    let id_of = |id: &str| -> String {
        let r = raw(
            s.addr,
            &format!("GET /healthz HTTP/1.1\r\nHost: t\r\nX-Request-Id: {id}\r\nConnection: close\r\n\r\n"),
            b"",
        );
        assert_eq!(r.status, 200);
        r.header("x-request-id").unwrap_or("").to_string()
    };
    // A made-up id is r<8 hex digits of this process>-<counter>.
    let generated = |got: &str| -> Option<(String, u64)> {
        let (tag, n) = got.strip_prefix('r')?.split_once('-')?;
        (tag.len() == 8 && tag.bytes().all(|b| b.is_ascii_hexdigit())).then_some(())?;
        Some((tag.to_string(), n.parse().ok()?))
    };
    let mut seen = Vec::new();
    for bad in ["a".repeat(5000), "abc\"<script>".to_string(), "with space".to_string(), "a;b=c".to_string()] {
        let got = id_of(&bad);
        assert_ne!(got, bad);
        seen.push(generated(&got).unwrap_or_else(|| panic!("not a generated id: {got}")));
    }
    assert!(seen.windows(2).all(|w| w[0].0 == w[1].0 && w[0].1 < w[1].1), "{seen:?}");
    let good = format!("trace-{}:span_1.2", "0123456789abcdef".repeat(7));
    assert!(good.len() <= 128);
    assert_eq!(id_of(&good), good);
    // A second replica (another process on the same host, as behind a load balancer) makes
    // ids with another tag, so the two never collide in merged logs.
    let other = start(empty_models(), &["--workers", "1"]);
    let r = raw(other.addr, "GET /healthz HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n", b"");
    let theirs = generated(r.header("x-request-id").unwrap_or("")).expect("a generated id");
    assert_ne!(theirs.0, seen[0].0, "two server processes share the id tag {}", theirs.0);
}

// ---- 5. vacuous scores ---------------------------------------------------------------------

#[test]
fn a_label_that_is_all_ignored_gives_null_metrics_and_a_note() {
    let s = start(empty_models(), &["--workers", "1"]);
    let img = small_png();
    let ignored = png(64, 48, &[128u8; 64 * 48], ExtendedColorType::L8);
    let r = post(
        s.addr,
        &[
            Part::File("image", &img),
            Part::File("label", &ignored),
            Part::Text("label_ignore", "128"),
        ],
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let j = r.json();
    let m = &j["metrics"];
    assert_eq!(m["pixels"].as_u64(), Some(0), "{m}");
    for k in ["iou", "precision", "recall", "f1"] {
        assert!(m[k].is_null(), "{k} = {} over 0 pixels", m[k]);
    }
    let notes = j["notes"].as_array().cloned().unwrap_or_default();
    assert!(
        notes.iter().any(|n| n.as_str().is_some_and(|t| t.contains("label_ignore"))),
        "{notes:?}"
    );
    // Accept: image/png leaves out x-iou rather than sending a made-up one.
    let body = multipart(&[
        Part::File("image", &img),
        Part::File("label", &ignored),
        Part::Text("label_ignore", "128"),
    ]);
    let r = post_with(s.addr, MP, "image/png", &body);
    assert_eq!(r.status, 200);
    assert!(r.header("x-iou").is_none());
    // A label with scored pixels still has numbers.
    let half: Vec<u8> = (0..64 * 48).map(|i| if i < 64 * 24 { 128 } else { 255 }).collect();
    let r = post(
        s.addr,
        &[
            Part::File("image", &img),
            Part::File("label", &png(64, 48, &half, ExtendedColorType::L8)),
            Part::Text("label_ignore", "128"),
        ],
    );
    assert_eq!(r.status, 200);
    let j = r.json();
    assert_eq!(j["metrics"]["pixels"].as_u64(), Some(64 * 24));
    assert!(j["metrics"]["iou"].is_f64());
}
