//! A Hugging Face hub look-alike on 127.0.0.1 for tests (here and in crates that install from
//! the hub: feature `test-server`). Serves fixed files with the hub's redirect, `X-Linked-Etag`
//! and `Range` behaviour; it can cut the first transfers short to exercise resuming.

use std::collections::HashMap;
use std::io::{BufRead, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use sha2::{Digest, Sha256};

/// How the CDN path of a file behaves.
#[derive(Clone)]
pub struct Served {
    /// The file's bytes.
    pub bytes: Vec<u8>,
    /// Sent as `X-Linked-Etag` on the hub's redirect.
    pub etag: Option<String>,
    /// The first this-many full (non-range) requests stop after half the body.
    pub truncate_first: usize,
}

/// A hub look-alike on 127.0.0.1: `/{repo}/resolve/{rev}/{path}` answers 302 to
/// `/cdn/{repo}/{path}` (with `X-Linked-Etag` when set), which serves the bytes with
/// `Content-Length` and `Range` support; anything else is 404.
pub struct Hub {
    /// `http://127.0.0.1:PORT`, for `--endpoint`.
    pub endpoint: String,
    /// Every request line seen (`PATH range=…`), in order.
    pub requests: Arc<Mutex<Vec<String>>>,
}

fn respond(
    mut s: TcpStream,
    files: &HashMap<String, Served>,
    cut: &AtomicUsize,
    log: &Mutex<Vec<String>>,
) {
    let mut reader = std::io::BufReader::new(match s.try_clone() {
        Ok(c) => c,
        Err(_) => return,
    });
    let mut line = String::new();
    if reader.read_line(&mut line).is_err() {
        return;
    }
    let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
    let mut range: Option<u64> = None;
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).is_err() || h.trim().is_empty() {
            break;
        }
        let lower = h.to_ascii_lowercase();
        if let Some(v) = lower.strip_prefix("range: bytes=") {
            range = v.trim().trim_end_matches('-').parse().ok();
        }
    }
    log.lock()
        .expect("log")
        .push(format!("{path} range={range:?}"));
    let send = |s: &mut TcpStream, head: String, body: &[u8]| {
        let _ = s.write_all(head.as_bytes());
        let _ = s.write_all(body);
        let _ = s.flush();
    };
    if let Some(rest) = path.strip_prefix("/cdn/") {
        let Some(f) = files.get(rest) else {
            send(
                &mut s,
                "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
                    .into(),
                b"",
            );
            return;
        };
        let n = f.bytes.len() as u64;
        match range {
            Some(start) if start >= n => send(
                &mut s,
                format!("HTTP/1.1 416 Range Not Satisfiable\r\nContent-Range: bytes */{n}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"),
                b"",
            ),
            Some(start) => {
                let body = &f.bytes[start as usize..];
                send(
                    &mut s,
                    format!(
                        "HTTP/1.1 206 Partial Content\r\nContent-Length: {}\r\nContent-Range: bytes {start}-{}/{n}\r\nConnection: close\r\n\r\n",
                        body.len(),
                        n - 1
                    ),
                    body,
                )
            }
            None => {
                let truncate = cut.fetch_add(1, Ordering::SeqCst) < f.truncate_first;
                let body = if truncate { &f.bytes[..f.bytes.len() / 2] } else { &f.bytes[..] };
                send(
                    &mut s,
                    format!("HTTP/1.1 200 OK\r\nContent-Length: {n}\r\nAccept-Ranges: bytes\r\nConnection: close\r\n\r\n"),
                    body,
                );
            }
        }
        return;
    }
    // /{owner}/{name}/resolve/{rev}/{path}
    let parts: Vec<&str> = path.trim_start_matches('/').splitn(5, '/').collect();
    if let [owner, name, "resolve", _rev, file] = parts.as_slice() {
        let key = format!("{owner}/{name}/{file}");
        if let Some(f) = files.get(&key) {
            let etag = f
                .etag
                .as_ref()
                .map(|e| format!("X-Linked-Etag: \"{e}\"\r\n"))
                .unwrap_or_default();
            send(
                &mut s,
                format!("HTTP/1.1 302 Found\r\nLocation: /cdn/{key}\r\n{etag}Content-Length: 0\r\nConnection: close\r\n\r\n"),
                b"",
            );
            return;
        }
    }
    send(
        &mut s,
        "HTTP/1.1 404 Not Found\r\nContent-Length: 9\r\nConnection: close\r\n\r\nnot found"
            .into(),
        b"",
    );
}

/// Starts the hub look-alike on a free port, serving `files` keyed `{owner}/{name}/{path}`.
pub fn serve(files: HashMap<String, Served>) -> Hub {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let endpoint = format!("http://{}", listener.local_addr().expect("addr"));
    let requests = Arc::new(Mutex::new(Vec::new()));
    let log = Arc::clone(&requests);
    std::thread::spawn(move || {
        let cut = AtomicUsize::new(0);
        for s in listener.incoming().flatten() {
            respond(s, &files, &cut, &log);
        }
    });
    Hub { endpoint, requests }
}

/// Lower-case hex SHA-256 of `bytes` (what the hub sends as `X-Linked-Etag`).
pub fn sha(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

