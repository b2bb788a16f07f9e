//! Robot-log readers and traversable-frame selection (`freespace positives`).
//!
//! Reads ROS 1 bags (v2.0; chunks `none`/`bz2`/`lz4`) and ROS 2 MCAP files
//! (CDR or ROS 1 messages; chunks zstd/lz4/none) chunk by chunk, decodes
//! `sensor_msgs/JointState`, `nav_msgs/Odometry`, `sensor_msgs/LaserScan`,
//! `sensor_msgs/Image` and `sensor_msgs/CompressedImage`, and labels every
//! camera frame with the rules of "Depth-guided Free-space Segmentation for a
//! Mobile Robot" (see [`rules`]).
//!
//! ```no_run
//! use freespace_logs::{extract_positives, PositivesConfig};
//! let cfg = PositivesConfig {
//!     image_topic: Some("/camera/color/image_raw".into()),
//!     wheel_topic: Some("/joint_states".into()),
//!     laser_topic: Some("/scan".into()),
//!     wheel_radius: Some(0.1),
//!     ..PositivesConfig::default()
//! };
//! let report = extract_positives(&["drive.bag".into()], &cfg, "out".as_ref(), &mut |_| {})?;
//! println!("{} positives", report.summary.positives);
//! # Ok::<(), freespace_logs::LogError>(())
//! ```

pub mod bag;
#[cfg(feature = "cli")]
pub mod cli;
pub mod error;
pub mod mcap_out;
pub mod mcap_src;
pub mod msgs;
pub mod online;
pub mod output;
pub mod ros1cdr;
pub mod rules;
pub mod scan;
pub mod sim_drive;
pub mod source;
pub mod topics;

pub use error::LogError;
pub use output::{extract_positives, manifest_csv, summary_text, write_manifest, DirSink};
pub use rules::{parse_sector, Decision, Direction, LaserWindow, PositivesConfig, Rule};
pub use scan::{
    scan, FileReport, FrameRecord, FrameSink, Label, NullSink, Progress, Report, Summary,
    UsedTopics,
};
pub use source::{list_topics, ConnectionSchema, Format, TopicInfo, TopicListing};
pub use topics::{describe_topics, suggest_topics, Role, TopicSuggestion};
