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
