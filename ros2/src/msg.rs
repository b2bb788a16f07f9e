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

/// `tf2_msgs/TFMessage` (what `/tf` and `/tf_static` carry).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    /// Transforms.
    pub transforms: Vec<TransformStamped>,
}
