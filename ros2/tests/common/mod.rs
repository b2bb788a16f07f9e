//! What the Cyclone DDS peer tests share: the loopback configuration, the skip rule, and running
//! a peer script on a JSON plan.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

/// Cyclone DDS on 127.0.0.1 only, unicast discovery to the local participants.
pub const CYCLONE_LOOPBACK: &str = r#"<CycloneDDS><Domain id="any"><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30</MaxAutoParticipantIndex><Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>"#;

/// Whether the peer `script` can run (`--check` imports cyclonedds); `false` means skip, after
/// printing why; FREESPACE_REQUIRE_ROS2_INTEROP=1 makes that a failure.
pub fn cyclonedds_available(script: &str, name: &str) -> bool {
    let ok = Command::new("python3").arg(script).arg("--check").status().map(|s| s.success());
    let why = match ok {
        Ok(true) => return true,
        Ok(false) => "the Python package cyclonedds cannot be imported (pip install cyclonedds)".to_string(),
        Err(e) => format!("python3 cannot be run ({e})"),
    };
    if std::env::var("FREESPACE_REQUIRE_ROS2_INTEROP").is_ok_and(|v| v == "1") {
        panic!("{name}: FREESPACE_REQUIRE_ROS2_INTEROP=1 but {why}");
    }
    eprintln!("SKIP {name}: {why}");
    false
}

/// Runs `script --plan plan.json --out DIR/out` with Cyclone DDS on loopback, killed after
/// `limit`; returns the exit status (`Err`: it ran past the limit). The result is the script's
/// `out/result.json`.
pub fn run_peer(script: &str, dir: &Path, plan: &Value, limit: Duration) -> Result<std::process::ExitStatus, String> {
    let plan_path = dir.join("plan.json");
    std::fs::write(&plan_path, serde_json::to_vec_pretty(plan).unwrap()).unwrap();
    let xml = dir.join("cyclonedds.xml");
    std::fs::write(&xml, CYCLONE_LOOPBACK).unwrap();
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let mut child = Command::new("python3")
        .arg(script)
        .arg("--plan")
        .arg(&plan_path)
        .arg("--out")
        .arg(&out)
        .env("CYCLONEDDS_URI", format!("file://{}", xml.display()))
        .spawn()
        .expect("python3 runs");
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return Ok(s);
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("{script} ran past {} s", limit.as_secs()));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The peer's `out/result.json` in `dir`.
pub fn result(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("out").join("result.json")).unwrap()).unwrap()
}
