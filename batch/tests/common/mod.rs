//! The loopback S3 server of the fleet tests (`s3_server.py`: moto's server with
//! authentication on), shared by `freespace-batch`'s and `freespace-cli`'s tests. A test that
//! cannot start it (no python3, no moto) skips with a message naming the install.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// A running server; dropped, it is stopped (its stdin closes, then it is killed and reaped).
pub struct S3 {
    child: Child,
    /// `http://127.0.0.1:PORT`.
    pub endpoint: String,
    /// The access key of its one user.
    pub key: String,
    /// Its secret.
    pub secret: String,
    /// The bucket it created.
    pub bucket: String,
}

impl Drop for S3 {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl S3 {
    /// Starts the server; `None` (after printing why, for the named test) when it cannot be.
    pub fn start(test: &str) -> Option<S3> {
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../batch/tests/s3_server.py");
        let mut child = match Command::new("python3").arg(script).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::null()).spawn() {
            Ok(c) => c,
            Err(e) => {
                eprintln!("SKIP {test}: python3 cannot be run ({e}); install Python 3 and pip install 'moto[server]' boto3");
                return None;
            }
        };
        let out = child.stdout.take().expect("stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = BufReader::new(out).read_line(&mut line);
            let _ = tx.send(line);
        });
        // Waits for the server's first line (moto imports in a few seconds on a loaded machine).
        let line = match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(l) => l,
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("{test}: the S3 server printed nothing in 120 s");
            }
        };
        let mut s = S3 { child, endpoint: String::new(), key: String::new(), secret: String::new(), bucket: String::new() };
        let v: serde_json::Value = match serde_json::from_str(&line) {
            Ok(v) => v,
            Err(_) => panic!("{test}: the S3 server failed to start (first line {line:?}); run python3 batch/tests/s3_server.py to see why"),
        };
        if let Some(why) = v["skip"].as_str() {
            eprintln!("SKIP {test}: {why}");
            return None;
        }
        let g = |k: &str| v[k].as_str().unwrap_or_default().to_string();
        s.endpoint = g("endpoint");
        s.key = g("key");
        s.secret = g("secret");
        s.bucket = g("bucket");
        Some(s)
    }

    /// The standard AWS variables that point a client at this server with its credentials.
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ACCESS_KEY_ID", self.key.clone()),
            ("AWS_SECRET_ACCESS_KEY", self.secret.clone()),
            ("AWS_ENDPOINT", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
    }

    /// `s3://<bucket>/<prefix>`.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{prefix}", self.bucket)
    }
}
