//! The ROS 2 message types the node exchanges, as serde structs in field order (CDR encodes
//! fields in declaration order, so each struct mirrors its `.msg` file exactly), and their DDS
//! type names (`pkg::msg::dds_::Type_`, what ROS 2 middlewares match on).

use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

/// `builtin_interfaces/Time`: seconds and nanoseconds, kept as sent (echoed unchanged).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch, for comparing stamps.
    pub fn nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    /// The system clock now.
    pub fn now() -> Self {
        let d = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        Self { sec: d.as_secs().min(i32::MAX as u64) as i32, nanosec: d.subsec_nanos() }
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Coordinate frame.
    pub frame_id: String,
}

/// `sensor_msgs/Image`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    /// Stamp and frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `mono8`, `16UC1`, …).
    pub encoding: String,
    /// Whether multi-byte values are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `step * height` bytes.
    pub data: ByteBuf,
}

/// `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CompressedImage {
    /// Stamp and frame.
    pub header: Header,
    /// `jpeg`, `png`, or image_transport's `rgb8; jpeg compressed bgr8` form.
    pub format: String,
    /// The encoded file.
    pub data: ByteBuf,
}

/// `vision_msgs/VisionClass`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct VisionClass {
    /// Class id as it appears in the mask.
    pub class_id: u16,
    /// Its name.
    pub class_name: String,
}

/// `vision_msgs/LabelInfo`: what the mask's class ids mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelInfo {
    /// Stamp (start-up time) and frame (empty: the classes hold for every frame).
    pub header: Header,
    /// Class id → name.
    pub class_map: Vec<VisionClass>,
    /// Probability threshold above which a pixel gets the class.
    pub threshold: f32,
}

/// ROS package and type names (`ros2_client::MessageTypeName::new` arguments).
pub mod types {
    /// `sensor_msgs/Image`.
    pub const IMAGE: (&str, &str) = ("sensor_msgs", "Image");
    /// `sensor_msgs/CompressedImage`.
    pub const COMPRESSED_IMAGE: (&str, &str) = ("sensor_msgs", "CompressedImage");
    /// `vision_msgs/LabelInfo`.
    pub const LABEL_INFO: (&str, &str) = ("vision_msgs", "LabelInfo");
    /// `sensor_msgs/CameraInfo`.
    pub const CAMERA_INFO: (&str, &str) = ("sensor_msgs", "CameraInfo");
    /// `nav_msgs/OccupancyGrid`.
    pub const OCCUPANCY_GRID: (&str, &str) = ("nav_msgs", "OccupancyGrid");
    /// `diagnostic_msgs/DiagnosticArray`.
    pub const DIAGNOSTIC_ARRAY: (&str, &str) = ("diagnostic_msgs", "DiagnosticArray");
    /// `sensor_msgs/PointCloud2`.
    pub const POINT_CLOUD2: (&str, &str) = ("sensor_msgs", "PointCloud2");
    /// `tf2_msgs/TFMessage`.
    pub const TF_MESSAGE: (&str, &str) = ("tf2_msgs", "TFMessage");
    /// `nav_msgs/Odometry`.
    pub const ODOMETRY: (&str, &str) = ("nav_msgs", "Odometry");
    /// `sensor_msgs/JointState`.
    pub const JOINT_STATE: (&str, &str) = ("sensor_msgs", "JointState");
    /// `sensor_msgs/LaserScan`.
    pub const LASER_SCAN: (&str, &str) = ("sensor_msgs", "LaserScan");
}

/// The mask's classes: 0 not free, 1 free.
pub fn label_info(threshold: f32) -> LabelInfo {
    LabelInfo {
        header: Header { stamp: Time::now(), frame_id: String::new() },
        class_map: vec![
            VisionClass { class_id: 0, class_name: "not_free".into() },
            VisionClass { class_id: 1, class_name: "free".into() },
        ],
        threshold,
    }
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Whether to rectify.
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo` (the node reads `width`, `height` and the intrinsics `k`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Stamp and frame.
    pub header: Header,
    /// Calibrated image rows.
    pub height: u32,
    /// Calibrated image columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, …
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsics, row-major 3×3: `[fx 0 cx; 0 fy cy; 0 0 1]`.
    pub k: [f64; 9],
    /// Rectification rotation.
    pub r: [f64; 9],
    /// Projection, row-major 3×4.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

/// `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// x, metres.
    pub x: f64,
    /// y, metres.
    pub y: f64,
    /// z, metres.
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position.
    pub position: Point,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `nav_msgs/MapMetaData`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapMetaData {
    /// When the map was made (the input image's stamp).
    pub map_load_time: Time,
    /// Metres per cell.
    pub resolution: f32,
    /// Cells along the grid's x.
    pub width: u32,
    /// Cells along the grid's y.
    pub height: u32,
    /// Pose of cell (0, 0)'s corner in `header.frame_id`.
    pub origin: Pose,
}

/// `nav_msgs/OccupancyGrid`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OccupancyGrid {
    /// Stamp and frame (the input image's).
    pub header: Header,
    /// Geometry.
    pub info: MapMetaData,
    /// Row-major cells: 0 free, 100 occupied, −1 unknown.
    pub data: Vec<i8>,
}

/// `diagnostic_msgs/KeyValue`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyValue {
    /// Name.
    pub key: String,
    /// Value as text.
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// 0 OK, 1 WARN, 2 ERROR, 3 STALE.
    pub level: u8,
    /// `<node>: <task>`.
    pub name: String,
    /// One line summary.
    pub message: String,
    /// What it runs on.
    pub hardware_id: String,
    /// Counters.
    pub values: Vec<KeyValue>,
}

/// `diagnostic_msgs/DiagnosticArray`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    /// Stamp (now) and empty frame.
    pub header: Header,
    /// One status per task.
    pub status: Vec<DiagnosticStatus>,
}

/// `sensor_msgs/PointField`: one field of a [`PointCloud2`] point.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PointField {
    /// Field name (`x`, `y`, `z`).
    pub name: String,
    /// Byte offset within a point.
    pub offset: u32,
    /// [`PointField::FLOAT32`], …
    pub datatype: u8,
    /// Elements in the field.
    pub count: u32,
}

impl PointField {
    /// `sensor_msgs/PointField.FLOAT32`.
    pub const FLOAT32: u8 = 7;
}

/// `sensor_msgs/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    /// Stamp and frame (the input image's).
    pub header: Header,
    /// Rows (the image's, for an organized cloud).
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Point layout.
    pub fields: Vec<PointField>,
    /// Byte order of the data.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// `row_step * height` bytes.
    pub data: ByteBuf,
    /// Whether every point is valid (false when some are NaN).
    pub is_dense: bool,
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    /// Translation, metres.
    pub translation: Vector3,
    /// Rotation.
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`: `child_frame_id`'s pose in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// Child frame.
    pub child_frame_id: String,
    /// The child frame in the parent frame.
    pub transform: Transform,
}

/// A row-major 6×6 covariance (`float64[36]`): 36 values with no length prefix in CDR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance6(pub [f64; 36]);

impl Default for Covariance6 {
    fn default() -> Self {
        Self([0.0; 36])
    }
}

impl Serialize for Covariance6 {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance6 {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Covariance6;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut a: A) -> Result<Covariance6, A::Error> {
                let mut out = [0.0; 36];
                for (i, o) in out.iter_mut().enumerate() {
                    *o = a.next_element()?.ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance6(out))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    /// The pose.
    pub pose: Pose,
    /// Its covariance.
    pub covariance: Covariance6,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    /// Linear velocity, m/s.
    pub linear: Vector3,
    /// Angular velocity, rad/s.
    pub angular: Vector3,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    /// The twist.
    pub twist: Twist,
    /// Its covariance.
    pub covariance: Covariance6,
}

/// `nav_msgs/Odometry` (`--learn`: the wheels' speed for the paper's rules).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    /// Stamp and the pose's frame.
    pub header: Header,
    /// The twist's frame.
    pub child_frame_id: String,
    /// Pose in `header.frame_id`.
    pub pose: PoseWithCovariance,
    /// Twist in `child_frame_id`.
    pub twist: TwistWithCovariance,
}

/// `sensor_msgs/JointState` (`--learn` with wheel joints).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    /// Stamp.
    pub header: Header,
    /// Joint names.
    pub name: Vec<String>,
    /// Positions, rad or m.
    pub position: Vec<f64>,
    /// Velocities, rad/s or m/s.
    pub velocity: Vec<f64>,
    /// Efforts.
    pub effort: Vec<f64>,
}

/// `sensor_msgs/LaserScan` (`--learn`: the paper's obstacle rule).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    /// Stamp and the laser's frame.
    pub header: Header,
    /// Angle of the first range, rad.
    pub angle_min: f32,
    /// Angle of the last range, rad.
    pub angle_max: f32,
    /// Angle step, rad.
    pub angle_increment: f32,
    /// Time between measurements, s.
    pub time_increment: f32,
    /// Time between scans, s.
    pub scan_time: f32,
    /// Smallest valid range, m.
    pub range_min: f32,
    /// Largest valid range, m.
    pub range_max: f32,
    /// Ranges, m.
    pub ranges: Vec<f32>,
    /// Intensities.
    pub intensities: Vec<f32>,
}

/// `tf2_msgs/TFMessage` (what `/tf` and `/tf_static` carry).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    /// Transforms.
    pub transforms: Vec<TransformStamped>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use freespace_logs::msgs::{self as logmsgs, Encoding};

    /// CDR with the little-endian encapsulation header, as a DDS peer sends it.
    fn cdr<T: Serialize>(m: &T) -> Vec<u8> {
        let mut v = vec![0, 1, 0, 0];
        v.extend(cdr_encoding::to_vec::<T, byteorder::LittleEndian>(m).unwrap());
        v
    }

    fn header() -> Header {
        Header { stamp: Time { sec: 12, nanosec: 345 }, frame_id: "odom".into() }
    }

    /// The `--learn` inputs encode as the logs crate's decoder (checked against files `rosbags`
    /// wrote) reads them, and decode back: the field order and the 36-value covariances.
    #[test]
    fn learn_inputs_match_the_log_decoders_layout() {
        let mut cov = Covariance6::default();
        cov.0[35] = 9.5;
        let o = Odometry {
            header: header(),
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance { pose: Pose { position: Point { x: 1.0, y: 2.0, z: 0.0 }, orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 } }, covariance: cov },
            twist: TwistWithCovariance { twist: Twist { linear: Vector3 { x: 1.25, y: 0.0, z: 0.0 }, angular: Vector3 { x: 0.0, y: 0.0, z: -0.5 } }, covariance: cov },
        };
        let b = cdr(&o);
        let d = logmsgs::odometry(&b, Encoding::Cdr).unwrap();
        assert_eq!((d.stamp, d.linear_x, d.angular_z), (12_000_000_345, 1.25, -0.5));
        let back: Odometry = cdr_encoding::from_bytes::<Odometry, byteorder::LittleEndian>(&b[4..]).unwrap().0;
        assert_eq!(back, o);

        let s = LaserScan { header: header(), angle_min: -1.0, angle_max: 1.0, angle_increment: 0.5, range_min: 0.1, range_max: 20.0, ranges: vec![3.0, 0.5, 4.0, f32::INFINITY, 2.0], ..LaserScan::default() };
        let d = logmsgs::laser_scan(&cdr(&s), Encoding::Cdr).unwrap();
        assert_eq!((d.angle_min, d.angle_increment, d.range_min, d.range_max), (-1.0, 0.5, 0.1, 20.0));
        assert_eq!(d.ranges.len(), 5);
        assert_eq!(d.min_in_sector(-0.6, 0.6), Some(0.5));

        let j = JointState { header: header(), name: vec!["l".into(), "r".into()], position: vec![0.0; 2], velocity: vec![10.0, 11.0], effort: vec![] };
        let d = logmsgs::joint_state(&cdr(&j), Encoding::Cdr).unwrap();
        assert_eq!((d.name, d.velocity), (j.name.clone(), j.velocity.clone()));
    }
}
