//! ROS 1 → CDR transcoding ([`freespace_logs::ros1cdr`]) against the independent `rosbags`
//! library: a bag written by rosbags (`fixtures/annotate_logs.py write`: Image, CameraInfo
//! (fixed-size arrays, a nested RegionOfInterest), LaserScan, JointState, Odometry, tf2_msgs/TFMessage, rosgraph_msgs/Log with constants, std_msgs/Empty)
//! is transcoded message by message from each connection's own `message_definition`, and every
//! result must equal rosbags' `ros1_to_cdr` byte for byte. Skipped with a `SKIP` line when
//! rosbags cannot be imported.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use freespace_logs::ros1cdr::Ros1Type;
use freespace_logs::source::{self, ConnectionSchema, TopicInfo, Visitor};

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/annotate_logs.py");

fn python(args: &[&str]) -> bool {
    match Command::new("python3").arg(SCRIPT).args(args).output() {
        Ok(o) if o.status.success() => true,
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(
                err.contains("SKIP"),
                "annotate_logs.py {args:?} failed: {err}"
            );
            eprintln!("SKIP ros1cdr: {err}");
            false
        }
        Err(e) => {
            eprintln!("SKIP ros1cdr: python3 cannot be run ({e})");
            false
        }
    }
}

#[derive(Default)]
struct Transcode {
    types: HashMap<u32, (String, Result<Ros1Type, String>)>,
    out: Vec<(String, Result<Vec<u8>, String>)>,
}

impl Visitor for Transcode {
    fn connection(&mut self, _id: u32, _info: &TopicInfo) {}
    fn schema(&mut self, id: u32, info: &TopicInfo, schema: &ConnectionSchema) {
        let def = String::from_utf8_lossy(&schema.data).into_owned();
        self.types
            .entry(id)
            .or_insert_with(|| (info.topic.clone(), Ros1Type::parse(&info.msg_type, &def)));
    }
    fn message(&mut self, id: u32, _t: u64, data: &[u8]) -> freespace_logs::error::Result<()> {
        let (topic, ty) = &self.types[&id];
        let r = match ty {
            Ok(t) => t.to_cdr(data),
            Err(e) => Err(e.clone()),
        };
        self.out.push((topic.clone(), r));
        Ok(())
    }
}

fn read_reference(p: &Path) -> Vec<(String, Vec<u8>)> {
    let b = std::fs::read(p).unwrap();
    let mut out = Vec::new();
    let mut i = 0;
    let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap()) as usize;
    while i < b.len() {
        let n = u32_at(i);
        let topic = String::from_utf8(b[i + 4..i + 4 + n].to_vec()).unwrap();
        i += 4 + n;
        let m = u32_at(i);
        out.push((topic, b[i + 4..i + 4 + m].to_vec()));
        i += 4 + m;
    }
    out
}

#[test]
fn ros1_messages_transcode_to_the_cdr_rosbags_writes() {
    let tmp = tempfile::tempdir().unwrap();
    let frame = tmp.path().join("frame.rgb");
    std::fs::write(
        &frame,
        (0..32 * 24 * 3)
            .map(|i| (i % 251) as u8)
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    let frames: Vec<serde_json::Value> = (0..3)
        .map(|i| serde_json::json!({"file": frame, "width": 32, "height": 24, "sec": 1000 + i, "nanosec": 250_000_000, "frame_id": format!("cam{i}")}))
        .collect();
    let plan = tmp.path().join("plan.json");
    std::fs::write(
        &plan,
        serde_json::to_vec(&serde_json::json!({
            "frames": frames,
            "camera_info": {"f_px": 20.0, "width": 32, "height": 24}
        }))
        .unwrap(),
    )
    .unwrap();
    let dir = tmp.path().join("logs");
    if !python(&["write", plan.to_str().unwrap(), dir.to_str().unwrap()]) {
        return;
    }
    let bag = dir.join("drive.bag");
    let reference = tmp.path().join("cdr.bin");
    assert!(python(&[
        "cdr",
        bag.to_str().unwrap(),
        reference.to_str().unwrap()
    ]));
    let want = read_reference(&reference);
    let mut t = Transcode::default();
    source::stream(&bag, &mut t).unwrap();
    assert_eq!(t.out.len(), want.len(), "message count");
    let mut topics: HashMap<String, usize> = HashMap::new();
    for (i, ((topic, got), (wtopic, w))) in t.out.iter().zip(&want).enumerate() {
        assert_eq!(topic, wtopic, "message {i}");
        let got = got
            .as_ref()
            .unwrap_or_else(|e| panic!("message {i} on {topic}: {e}"));
        assert!(
            got == w,
            "message {i} on {topic}: {} bytes, rosbags {} bytes\n ours {:02x?}\n want {:02x?}",
            got.len(),
            w.len(),
            &got[..got.len().min(48)],
            &w[..w.len().min(48)]
        );
        *topics.entry(topic.clone()).or_default() += 1;
    }
    for topic in [
        "/camera/color/image_raw",
        "/camera/color/camera_info",
        "/scan",
        "/joint_states",
        "/odom",
        "/tf",
        "/rosout",
        "/heartbeat",
    ] {
        assert!(
            topics.get(topic).copied().unwrap_or(0) > 0,
            "no message on {topic}: {topics:?}"
        );
    }
}

#[test]
fn garbled_messages_are_errors_not_panics() {
    let def = "std_msgs/Header header\nstring[] names\nfloat64[3] xyz\nuint8[] data\n================================================================================\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";
    let t = Ros1Type::parse("test_msgs/Thing", def).unwrap();
    let mut good = Vec::new();
    good.extend(1u32.to_le_bytes());
    good.extend(5u32.to_le_bytes());
    good.extend(6u32.to_le_bytes());
    good.extend(2u32.to_le_bytes());
    good.extend(b"ab");
    good.extend(1u32.to_le_bytes());
    good.extend(1u32.to_le_bytes());
    good.extend(b"x");
    for v in [1.0f64, 2.0, 3.0] {
        good.extend(v.to_le_bytes());
    }
    good.extend(2u32.to_le_bytes());
    good.extend([7u8, 8]);
    let cdr = t.to_cdr(&good).unwrap();
    assert_eq!(&cdr[..4], &[0, 1, 0, 0]);
    for cut in 0..good.len() {
        assert!(t.to_cdr(&good[..cut]).is_err(), "cut at {cut}");
    }
    let mut huge = good.clone();
    huge[22..26].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(t.to_cdr(&huge).is_err());
    let mut extra = good.clone();
    extra.push(0);
    assert!(t.to_cdr(&extra).is_err());
    assert!(Ros1Type::parse("a/B", "Missing field\n").is_err());
    assert!(Ros1Type::parse("a/B", "uint8[x] bad\n").is_err());
    let recursive = "a/B next\n================================================================================\nMSG: a/B\na/B next\n";
    assert!(Ros1Type::parse("a/B", recursive).is_err());
}
