//! Format detection and the streaming interface shared by the ROS 1 bag and
//! MCAP readers.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::error::{LogError, Result};
use crate::msgs::Encoding;

/// Container format of a log file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// ROS 1 bag, format version 2.0.
    Bag,
    /// MCAP (ROS 2 rosbag2 storage, or any MCAP with cdr/ros1 messages).
    Mcap,
}

/// One topic (ROS 1 connection / MCAP channel) of a log.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TopicInfo {
    /// Topic name, e.g. `/camera/color/image_raw`.
    pub topic: String,
    /// Message type as written in the log (`sensor_msgs/Image` or `sensor_msgs/msg/Image`).
    pub msg_type: String,
    /// Serialisation of its messages.
    pub encoding: Encoding,
    /// Number of messages, when the log's index/summary (or a full pass) tells.
    pub count: Option<u64>,
}

/// How a connection's messages are described, as the log stores it: what a copy into another
/// log needs (the MCAP schema and channel, or the ROS 1 connection's definition).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConnectionSchema {
    /// Schema name (`sensor_msgs/msg/Image`; ROS 1: the connection type `sensor_msgs/Image`).
    pub name: String,
    /// Schema encoding (`ros2msg`, `ros2idl`, `ros1msg`, ...; empty: no schema).
    pub encoding: String,
    /// Schema text (ROS 1: the connection's `message_definition`).
    pub data: Vec<u8>,
    /// Message encoding as written (`cdr`, `ros1`, ...).
    pub message_encoding: String,
    /// Channel metadata (rosbag2: `offered_qos_profiles`; ROS 1: `latching` when set).
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// Receives what a reader streams out of a log, in file order.
pub trait Visitor {
    /// A connection/channel became known. `id` is reader-specific and is the
    /// one later passed to [`Visitor::message`]. May be called again for an
    /// id already seen (same content).
    fn connection(&mut self, id: u32, info: &TopicInfo);
    /// The schema of connection `id`, right after each [`Visitor::connection`] call.
    fn schema(&mut self, _id: u32, _info: &TopicInfo, _schema: &ConnectionSchema) {}
    /// A message on connection `id`, logged at `log_time_ns`.
    fn message(&mut self, id: u32, log_time_ns: u64, data: &[u8]) -> Result<()>;
    /// `bytes` of the file have been consumed so far.
    fn progress(&mut self, _bytes: u64) {}
}

/// Detects the format of `path` from its magic bytes.
pub fn detect_format(path: &Path) -> Result<Format> {
    let mut f = File::open(path).map_err(|source| LogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut magic = [0u8; 13];
    let mut n = 0;
    while n < magic.len() {
        match f.read(&mut magic[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(source) => {
                return Err(LogError::Io {
                    path: path.to_path_buf(),
                    source,
                })
            }
        }
    }
    let magic = &magic[..n];
    if magic == crate::bag::MAGIC {
        Ok(Format::Bag)
    } else if magic.starts_with(crate::mcap_src::MAGIC) {
        Ok(Format::Mcap)
    } else {
        Err(LogError::UnknownFormat {
            path: path.to_path_buf(),
            magic: magic.escape_ascii().to_string(),
        })
    }
}

/// Expands rosbag2 folders (`metadata.yaml` + `*.mcap`) into their MCAP
/// files, sorted by name; files are passed through.
pub fn expand_paths(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let rd = std::fs::read_dir(p).map_err(|source| LogError::Io {
                path: p.clone(),
                source,
            })?;
            let mut files: Vec<PathBuf> = Vec::new();
            let mut db3 = false;
            for e in rd {
                let e = e.map_err(|source| LogError::Io {
                    path: p.clone(),
                    source,
                })?;
                let path = e.path();
                match path.extension().and_then(|s| s.to_str()) {
                    Some("mcap") | Some("bag") => files.push(path),
                    Some("db3") => db3 = true,
                    _ => {}
                }
            }
            if files.is_empty() {
                let why = if db3 {
                    "it holds sqlite3 (.db3) storage, which is not supported: \
                     convert with `ros2 bag convert` to mcap"
                } else {
                    "it holds no .mcap or .bag file"
                };
                return Err(LogError::UnknownFormat {
                    path: p.clone(),
                    magic: format!("(folder: {why})"),
                });
            }
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Streams every record of `path` into `visitor`.
///
/// On a corrupt or truncated file, everything before the break has been
/// delivered when the error is returned.
pub fn stream(path: &Path, visitor: &mut dyn Visitor) -> Result<Format> {
    let fmt = detect_format(path)?;
    match fmt {
        Format::Bag => crate::bag::stream(path, visitor)?,
        Format::Mcap => crate::mcap_src::stream(path, visitor)?,
    }
    Ok(fmt)
}

/// Lists the topics of a log: from the bag's index or the MCAP summary when
/// present (fast, a few seeks), else by streaming the whole file.
///
/// Topics are sorted by name. A broken file without index yields the topics
/// seen before the break, with the error in [`TopicListing::error`].
pub fn list_topics(path: &Path) -> Result<TopicListing> {
    let fmt = detect_format(path)?;
    let indexed = match fmt {
        Format::Bag => crate::bag::read_index(path).ok().flatten(),
        Format::Mcap => crate::mcap_src::read_summary(path).ok().flatten(),
    };
    let (mut topics, error) = match indexed {
        Some(t) => (t, None),
        None => {
            let mut c = Collect::default();
            let err = stream(path, &mut c).err();
            (c.into_topics(), err)
        }
    };
    topics.sort_by(|a, b| a.topic.cmp(&b.topic).then(a.msg_type.cmp(&b.msg_type)));
    Ok(TopicListing {
        format: fmt,
        topics,
        error,
    })
}

/// Result of [`list_topics`].
#[derive(Debug)]
pub struct TopicListing {
    /// Container format.
    pub format: Format,
    /// Topics, sorted by name.
    pub topics: Vec<TopicInfo>,
    /// Set when the file had no usable index and streaming it broke.
    pub error: Option<LogError>,
}

/// Visitor collecting topics and counting messages.
#[derive(Default)]
pub(crate) struct Collect {
    pub(crate) conns: std::collections::BTreeMap<u32, TopicInfo>,
}

impl Collect {
    pub(crate) fn into_topics(self) -> Vec<TopicInfo> {
        // Several connections may share one topic (ROS 1 publishers).
        let mut merged: Vec<TopicInfo> = Vec::new();
        for (_, t) in self.conns {
            if let Some(m) = merged
                .iter_mut()
                .find(|m| m.topic == t.topic && m.msg_type == t.msg_type)
            {
                m.count = Some(m.count.unwrap_or(0) + t.count.unwrap_or(0));
            } else {
                merged.push(t);
            }
        }
        merged
    }
}

impl Visitor for Collect {
    fn connection(&mut self, id: u32, info: &TopicInfo) {
        self.conns.entry(id).or_insert_with(|| TopicInfo {
            count: Some(0),
            ..info.clone()
        });
    }
    fn message(&mut self, id: u32, _t: u64, _d: &[u8]) -> Result<()> {
        if let Some(c) = self.conns.get_mut(&id) {
            c.count = Some(c.count.unwrap_or(0) + 1);
        }
        Ok(())
    }
}
