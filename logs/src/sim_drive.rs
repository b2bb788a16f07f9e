//! A simulated drive ([`freespace_core::drive`]) written as a ROS 2 MCAP log (`freespace
//! sim-drive`): what `positives`, `annotate`, `predict` and `adapt` read from a robot, with the
//! ground truth a robot cannot give.
//!
//! In process: `let (drive, report) = write_sim_drive(&DriveParams { seed: 7, duration_s: 60.0,
//! ..Default::default() }, &SimDriveOptions::default(), path, &mut |_, _| {})?;` writes the log
//! and returns the [`Drive`], whose `frame(i)` re-renders frame `i` with its exact free-space
//! mask and whose `frame_info(i)` gives its stamp and the rules' ground truth (also in
//! `report.truth`). [`write_drive`] writes an already planned drive.
//!
//! Topics (CDR, `ros2msg` schemas, header stamps = log times = publish times, in time order):
//!
//! | topic | type | rate | frame_id |
//! |---|---|---|---|
//! | [`IMAGE_TOPIC`] | `sensor_msgs/msg/Image` `rgb8` | camera | `camera_color_optical_frame` |
//! | [`CAMERA_INFO_TOPIC`] | `sensor_msgs/msg/CameraInfo` (`plumb_bob`, no distortion) | camera | same |
//! | [`DEPTH_TOPIC`] (`--depth`) | `sensor_msgs/msg/Image` `16UC1` mm (0 = no reading) or `32FC1` m (NaN) | camera | same (registered) |
//! | [`DEPTH_INFO_TOPIC`] (`--depth`) | `sensor_msgs/msg/CameraInfo` | camera | same |
//! | [`MASK_TOPIC`] (unless `--no-masks`) | `sensor_msgs/msg/Image` `mono8`, 255 = exact free space | camera | same |
//! | [`ODOM_TOPIC`] | `nav_msgs/msg/Odometry` (`odom` → `base_link`) | odometry | `odom` |
//! | [`SCAN_TOPIC`] | `sensor_msgs/msg/LaserScan`, 541 beams, −135°…135° | laser | `laser` |
//!
//! An MCAP metadata record `freespace_sim_drive` holds the parameters and the ground-truth
//! counts. `freespace positives LOG --image-topic /camera/color/image_raw --wheel-topic /odom
//! --laser-topic /scan` (or `--auto`) applies the paper's rules to it.

use std::collections::BTreeMap;
use std::path::Path;

use freespace_core::drive::{
    Drive, DriveParams, Event, FrameTruth, TruthRule, LASER_BEAMS, LASER_RANGE_MAX_M,
    LASER_RANGE_MIN_M,
};
use freespace_core::image::Intrinsics;

use crate::error::Result;
use crate::mcap_out::{ChannelId, McapOut};

/// Camera topic.
pub const IMAGE_TOPIC: &str = "/camera/color/image_raw";
/// Camera intrinsics topic.
pub const CAMERA_INFO_TOPIC: &str = "/camera/color/camera_info";
/// Registered depth topic (with `depth`).
pub const DEPTH_TOPIC: &str = "/camera/aligned_depth_to_color/image_raw";
/// Intrinsics of the registered depth (with `depth`).
pub const DEPTH_INFO_TOPIC: &str = "/camera/aligned_depth_to_color/camera_info";
/// Exact free-space masks (with `masks`).
pub const MASK_TOPIC: &str = "/sim/free_mask";
/// Odometry topic.
pub const ODOM_TOPIC: &str = "/odom";
/// Laser topic.
pub const SCAN_TOPIC: &str = "/scan";
/// Optical frame of the camera (and the registered depth and masks).
pub const CAMERA_FRAME: &str = "camera_color_optical_frame";

/// How depth is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum DepthEncoding {
    /// `16UC1`, millimetres, 0 where the sensor has no reading (Kinect, RealSense).
    #[serde(rename = "16uc1")]
    #[cfg_attr(feature = "cli", value(name = "16uc1"))]
    Mm16,
    /// `32FC1`, metres, NaN where the sensor has no reading.
    #[serde(rename = "32fc1")]
    #[cfg_attr(feature = "cli", value(name = "32fc1"))]
    Float32,
}

/// What to write besides RGB, odometry and laser.
#[derive(Clone, Debug, PartialEq)]
pub struct SimDriveOptions {
    /// Registered depth (the sensor's: noisy with dropouts when the drive has sensor noise).
    /// Default none.
    pub depth: Option<DepthEncoding>,
    /// The exact free-space masks on [`MASK_TOPIC`]. Default true.
    pub masks: bool,
}

impl Default for SimDriveOptions {
    fn default() -> Self {
        SimDriveOptions {
            depth: None,
            masks: true,
        }
    }
}

/// What [`write_drive`] wrote.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SimDriveReport {
    /// Camera frames.
    pub frames: usize,
    /// Odometry messages.
    pub odometry: usize,
    /// Laser scans.
    pub scans: usize,
    /// Messages in all.
    pub messages: u64,
    /// Size of the file, bytes.
    pub bytes: u64,
    /// Frames the paper's rules should pick (ground truth over the continuous window).
    pub truth_positives: usize,
    /// Frames a rule on the log's samples might label either way (see
    /// `freespace_core::drive::FrameTruth::certain`).
    pub uncertain: usize,
    /// Ground-truth failures per first broken condition (`coverage`, `speed`, `obstacle`).
    pub truth_failed: BTreeMap<String, usize>,
}

/// Little-endian CDR (XCDR1) with its encapsulation header; alignment relative to the payload.
struct Cdr(Vec<u8>);

impl Cdr {
    fn new(capacity: usize) -> Cdr {
        let mut b = Vec::with_capacity(capacity + 64);
        b.extend_from_slice(&[0, 1, 0, 0]);
        Cdr(b)
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }
    fn f32(&mut self, v: f32) {
        self.u32(v.to_bits());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
    }
    fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.0.extend_from_slice(b);
    }
    fn f64s(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }
    fn header(&mut self, stamp_ns: i64, frame: &str) {
        self.i32(stamp_ns.div_euclid(1_000_000_000) as i32);
        self.u32(stamp_ns.rem_euclid(1_000_000_000) as u32);
        self.string(frame);
    }
}

const SEP: &str =
    "================================================================================\n";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

fn image_schema() -> String {
    format!("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n{SEP}{HEADER}{SEP}{TIME}")
}

fn camera_info_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n\
         {SEP}{HEADER}{SEP}{TIME}{SEP}MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    )
}

fn odometry_schema() -> String {
    format!(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n\
         {SEP}{HEADER}{SEP}{TIME}\
         {SEP}MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance\n\
         {SEP}MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n\
         {SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n\
         {SEP}MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n\
         {SEP}MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance\n\
         {SEP}MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n\
         {SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
    )
}

fn laser_scan_schema() -> String {
    format!(
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n{SEP}{HEADER}{SEP}{TIME}"
    )
}

fn image_msg(stamp: i64, w: usize, h: usize, encoding: &str, bpp: usize, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr::new(data.len());
    c.header(stamp, CAMERA_FRAME);
    c.u32(h as u32);
    c.u32(w as u32);
    c.string(encoding);
    c.u8(0);
    c.u32((w * bpp) as u32);
    c.bytes(data);
    c.0
}

fn camera_info_msg(stamp: i64, w: usize, h: usize, k: &Intrinsics) -> Vec<u8> {
    let mut c = Cdr::new(512);
    c.header(stamp, CAMERA_FRAME);
    c.u32(h as u32);
    c.u32(w as u32);
    c.string("plumb_bob");
    c.u32(5);
    c.f64s(&[0.0; 5]);
    // ROS puts pixel centres at integers, freespace-core at half-integers.
    let (fx, fy) = (k.fx_px as f64, k.fy_px as f64);
    let (cx, cy) = (k.cx_px as f64 - 0.5, k.cy_px as f64 - 0.5);
    c.f64s(&[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]);
    c.f64s(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    c.f64s(&[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]);
    c.u32(0);
    c.u32(0);
    for _ in 0..4 {
        c.u32(0);
    }
    c.u8(0);
    c.0
}

fn odometry_msg(o: &freespace_core::drive::Odom) -> Vec<u8> {
    let mut c = Cdr::new(720);
    c.header(o.stamp_ns, "odom");
    c.string("base_link");
    let (s, co) = (o.yaw / 2.0).sin_cos();
    c.f64s(&[o.x, o.y, 0.0, 0.0, 0.0, s, co]);
    // Pose and twist covariances: small, diagonal (x, y, yaw; the planar motion's).
    let mut cov = [0.0; 36];
    for (i, v) in [1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-3].into_iter().enumerate() {
        cov[i * 7] = v;
    }
    c.f64s(&cov);
    c.f64s(&[o.v, 0.0, 0.0, 0.0, 0.0, o.omega]);
    c.f64s(&cov);
    c.0
}

fn laser_scan_msg(stamp: i64, ranges: &[f32], period_s: f32) -> Vec<u8> {
    let mut c = Cdr::new(ranges.len() * 4 + 128);
    c.header(stamp, "laser");
    let a0 = Drive::laser_angle_min();
    let inc = Drive::laser_angle_increment();
    c.f32(a0);
    c.f32(a0 + inc * (LASER_BEAMS - 1) as f32);
    c.f32(inc);
    // Every beam of a scan is taken at its stamp.
    c.f32(0.0);
    c.f32(period_s);
    c.f32(LASER_RANGE_MIN_M);
    c.f32(LASER_RANGE_MAX_M);
    c.u32(ranges.len() as u32);
    for &r in ranges {
        c.f32(r);
    }
    c.u32(0);
    c.0
}

fn truth_name(r: TruthRule) -> &'static str {
    match r {
        TruthRule::Coverage => "coverage",
        TruthRule::Speed => "speed",
        TruthRule::Obstacle => "obstacle",
    }
}

/// Writes `drive` to `path` (created or truncated) as a ROS 2 MCAP (see the module docs).
/// `progress(frames written, frames)` is called after every camera frame.
pub fn write_drive(
    drive: &Drive,
    opts: &SimDriveOptions,
    path: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SimDriveReport> {
    let p = drive.params();
    let mut out = McapOut::create(path)?;
    let none = BTreeMap::new();
    let (img_s, info_s) = (image_schema(), camera_info_schema());
    let image = out.channel(IMAGE_TOPIC, "sensor_msgs/msg/Image", "ros2msg", img_s.as_bytes(), "cdr", &none)?;
    let info = out.channel(CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", "ros2msg", info_s.as_bytes(), "cdr", &none)?;
    let depth: Option<(ChannelId, ChannelId)> = match opts.depth {
        Some(_) => Some((
            out.channel(DEPTH_TOPIC, "sensor_msgs/msg/Image", "ros2msg", img_s.as_bytes(), "cdr", &none)?,
            out.channel(DEPTH_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", "ros2msg", info_s.as_bytes(), "cdr", &none)?,
        )),
        None => None,
    };
    let mask = if opts.masks {
        Some(out.channel(MASK_TOPIC, "sensor_msgs/msg/Image", "ros2msg", img_s.as_bytes(), "cdr", &none)?)
    } else {
        None
    };
    let odom = out.channel(ODOM_TOPIC, "nav_msgs/msg/Odometry", "ros2msg", odometry_schema().as_bytes(), "cdr", &none)?;
    let scan = out.channel(SCAN_TOPIC, "sensor_msgs/msg/LaserScan", "ros2msg", laser_scan_schema().as_bytes(), "cdr", &none)?;

    let k = drive.intrinsics();
    let (w, h) = (p.width, p.height);
    let period = (1.0 / p.laser_hz) as f32;
    let total = drive.frame_count();
    let mut written = 0usize;
    for ev in drive.events() {
        match ev {
            Event::Odom(i) => {
                if let Some(o) = drive.odometry().get(i) {
                    let t = o.stamp_ns as u64;
                    out.write(odom, t, t, &odometry_msg(o))?;
                }
            }
            Event::Scan(i) => {
                if let Some(s) = drive.scan(i) {
                    let t = s.stamp_ns as u64;
                    out.write(scan, t, t, &laser_scan_msg(s.stamp_ns, &s.ranges, period))?;
                }
            }
            Event::Frame(i) => {
                let Some(f) = drive.frame(i) else { continue };
                let (st, t) = (f.stamp_ns, f.stamp_ns as u64);
                let sc = &f.scene;
                out.write(image, t, t, &image_msg(st, w, h, "rgb8", 3, sc.rgb.as_raw()))?;
                let info_msg = camera_info_msg(st, w, h, &k);
                out.write(info, t, t, &info_msg)?;
                if let (Some(enc), Some((dc, dic))) = (opts.depth, depth) {
                    let d = sc.depth.as_slice();
                    let bytes: Vec<u8> = match enc {
                        DepthEncoding::Mm16 => d
                            .iter()
                            .flat_map(|&m| ((m * 1000.0).round().clamp(0.0, 65535.0) as u16).to_le_bytes())
                            .collect(),
                        DepthEncoding::Float32 => d
                            .iter()
                            .flat_map(|&m| if m > 0.0 { m } else { f32::NAN }.to_le_bytes())
                            .collect(),
                    };
                    let (name, bpp) = match enc {
                        DepthEncoding::Mm16 => ("16UC1", 2),
                        DepthEncoding::Float32 => ("32FC1", 4),
                    };
                    out.write(dc, t, t, &image_msg(st, w, h, name, bpp, &bytes))?;
                    out.write(dic, t, t, &info_msg)?;
                }
                if let Some(mc) = mask {
                    out.write(mc, t, t, &image_msg(st, w, h, "mono8", 1, &sc.free.to_u8()))?;
                }
                written += 1;
                progress(written, total);
            }
        }
    }
    let truth: Vec<FrameTruth> = (0..total)
        .filter_map(|i| drive.frame_info(i).map(|f| f.2))
        .collect();
    let mut truth_failed = BTreeMap::new();
    for f in &truth {
        if let Some(r) = f.failed {
            *truth_failed.entry(truth_name(r).to_string()).or_insert(0) += 1;
        }
    }
    let report_partial = SimDriveReport {
        frames: written,
        odometry: drive.odometry().len(),
        scans: drive.scan_count(),
        messages: out.messages,
        bytes: 0,
        truth_positives: truth.iter().filter(|f| f.positive).count(),
        uncertain: truth.iter().filter(|f| !f.certain).count(),
        truth_failed,
    };
    let [x0, x1, z0, z1] = drive.building().walls();
    let mut meta = BTreeMap::new();
    for (key, v) in [
        ("seed", p.seed.to_string()),
        ("duration_s", p.duration_s.to_string()),
        ("width", p.width.to_string()),
        ("height", p.height.to_string()),
        ("camera_hz", p.camera_hz.to_string()),
        ("odom_hz", p.odom_hz.to_string()),
        ("laser_hz", p.laser_hz.to_string()),
        ("cruise_mps", p.cruise_mps.to_string()),
        ("appearance", format!("{:?}", p.appearance)),
        ("sensor_noise", p.sensor_noise.to_string()),
        ("camera_height_m", drive.building().camera_height_m().to_string()),
        ("pitch_down_deg", p.pitch_down_deg.to_string()),
        ("laser_height_m", p.laser_height_m.to_string()),
        ("corridor_m", format!("{} x {}", x1 - x0, z1 - z0)),
        ("furniture", drive.furniture().len().to_string()),
        ("truth_positives", report_partial.truth_positives.to_string()),
        ("truth_uncertain", report_partial.uncertain.to_string()),
        ("library", concat!("freespace-logs ", env!("CARGO_PKG_VERSION")).to_string()),
    ] {
        meta.insert(key.to_string(), v);
    }
    out.metadata("freespace_sim_drive", meta)?;
    let messages = out.messages;
    out.finish()?;
    let bytes = std::fs::metadata(path)
        .map_err(|source| crate::LogError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    Ok(SimDriveReport {
        messages,
        bytes,
        ..report_partial
    })
}

/// Plans the drive of `params` and writes it to `path` (see [`write_drive`]); returns the drive
/// (frames re-render on demand, with their exact masks and ground truth) and what was written.
pub fn write_sim_drive(
    params: &DriveParams,
    opts: &SimDriveOptions,
    path: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Drive, SimDriveReport)> {
    let drive = Drive::new(params);
    let report = write_drive(&drive, opts, path, progress)?;
    Ok((drive, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{self, Encoding};

    #[test]
    fn messages_decode_with_the_crates_readers() {
        let d = Drive::new(&DriveParams {
            duration_s: 10.0,
            width: 20,
            height: 10,
            ..DriveParams::default()
        });
        let o = d.odometry()[100];
        let m = msgs::odometry(&odometry_msg(&o), Encoding::Cdr).unwrap();
        assert_eq!((m.stamp, m.linear_x, m.angular_z), (o.stamp_ns, o.v, o.omega));
        let s = d.scan(30).unwrap();
        let l = msgs::laser_scan(&laser_scan_msg(s.stamp_ns, &s.ranges, 0.05), Encoding::Cdr).unwrap();
        assert_eq!((l.stamp, l.ranges.len()), (s.stamp_ns, LASER_BEAMS));
        assert_eq!(l.angle_min, Drive::laser_angle_min());
        let f = d.frame(3).unwrap();
        let raw = image_msg(f.stamp_ns, 20, 10, "rgb8", 3, f.scene.rgb.as_raw());
        let img = msgs::image(&raw, Encoding::Cdr).unwrap();
        assert_eq!((img.width, img.height, img.step, img.data), (20, 10, 60, f.scene.rgb.as_raw()));
        let info = msgs::camera_info(&camera_info_msg(f.stamp_ns, 20, 10, &d.intrinsics()), Encoding::Cdr).unwrap();
        let k = d.intrinsics();
        assert_eq!(info.k[2], k.cx_px as f64 - 0.5);
        assert_eq!((info.width, info.height), (20, 10));
    }
}
