//! freespace as a ROS 2 node in pure Rust (ros2-client over RustDDS; no ROS installation):
//! subscribes a camera stream (`sensor_msgs/Image` or `CompressedImage`, optional registered
//! depth), labels each frame with the same policy and labeller as `freespace label`, and
//! publishes the free-space mask, a probability image, `vision_msgs/LabelInfo`, an overlay, the
//! ground occupancy grid and `/diagnostics` (and Prometheus `/metrics` on a port).
//! See README.md for topics, QoS and parameters.

#![deny(missing_docs)]

pub mod annotate;
pub mod cli;
pub mod convert;
pub mod diag;
pub mod learn;
pub mod msg;
pub mod names;
pub mod node;
pub mod params;
pub mod priority;
pub mod process;
pub mod slot;
pub mod stats;
pub mod tf;
