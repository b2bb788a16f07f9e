//! A simulated camera for measuring the node: publishes one rendered 640×480 rgb8 frame
//! (`freespace_core::scene`) on /camera/image_raw at a fixed rate with the current time as
//! stamp, counts the masks on /freespace/mask, and prints a summary.
//!
//! `cargo run --release -p freespace-ros2 --example camera_sim -- DOMAIN RATE_HZ SECONDS`
//! (loopback only).

use std::time::{Duration, Instant};

use freespace_core::scene::{render, SceneParams};
use freespace_ros2::msg::{self, Header, Image, Time};
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::{Context, MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use serde_bytes::ByteBuf;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let arg = |i: usize, d: f64| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (domain, rate, seconds) = (arg(1, 88.0) as u16, arg(2, 30.0), arg(3, 60.0));
    let scene = render(&SceneParams::default());
    let (w, h) = (scene.rgb.width(), scene.rgb.height());
    let dp = DomainParticipantBuilder::new(domain).with_only_networks(["127.0.0.1".parse::<std::net::IpAddr>().unwrap()]).build().unwrap();
    let ctx = Context::from_domain_participant(dp).unwrap();
    let mut node = ctx.new_node(NodeName::new("/", "camera_sim").unwrap(), NodeOptions::new().enable_rosout(false)).unwrap();
    let (p, t) = msg::types::IMAGE;
    let qos = QosProfile::subscription_default();
    let img_t = node.create_topic(&Name::parse("/camera/image_raw").unwrap(), MessageTypeName::new(p, t), &qos).unwrap();
    let mask_t = node.create_topic(&Name::parse("/freespace/mask").unwrap(), MessageTypeName::new(p, t), &QosProfile::publisher_default()).unwrap();
    let publisher = node.create_publisher::<Image>(&img_t, None).unwrap();
    let masks = node.create_subscription::<Image>(&mask_t, None).unwrap();
    let period = Duration::from_secs_f64(1.0 / rate);
    let t0 = Instant::now();
    let (mut sent, mut got) = (0u64, 0u64);
    let (mut first, mut last) = (None, None);
    while t0.elapsed().as_secs_f64() < seconds {
        let next = t0 + period.mul_f64((sent + 1) as f64);
        let header = Header { stamp: Time::now(), frame_id: "camera".into() };
        let img = Image { header, height: h as u32, width: w as u32, encoding: "rgb8".into(), is_bigendian: 0, step: w as u32 * 3, data: ByteBuf::from(scene.rgb.as_raw().to_vec()) };
        if publisher.publish(img).is_ok() {
            sent += 1;
        }
        loop {
            while let Ok(Some(_)) = masks.take() {
                got += 1;
                last = Some(Instant::now());
                first = first.or(last);
            }
            if Instant::now() >= next {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    let mask_hz = match (first, last) {
        (Some(f), Some(l)) if got > 1 => (got - 1) as f64 / (l - f).as_secs_f64(),
        _ => 0.0,
    };
    println!("sent {sent} frames ({:.1} Hz), received {got} masks ({mask_hz:.2} Hz)", sent as f64 / t0.elapsed().as_secs_f64());
}
