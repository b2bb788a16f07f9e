//! Writing ROS 2 MCAP files (the `mcap` crate's writer; zstd chunks, with the summary and
//! indexes Foxglove and `rosbags` use to seek), and copying a log's topics into one: CDR
//! channels verbatim with their schema, ROS 1 connections transcoded to CDR with a `ros2msg`
//! schema generated from their definition ([`crate::ros1cdr`]).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::error::{LogError, Result};
use crate::msgs::Encoding;
use crate::ros1cdr::Ros1Type;
use crate::source::{ConnectionSchema, TopicInfo};

/// An MCAP file being written (profile `ros2`).
pub struct McapOut {
    w: Option<mcap::Writer<BufWriter<File>>>,
    path: PathBuf,
    /// Channels by (topic, schema name, schema encoding, schema data, message encoding).
    channels: HashMap<(String, String, String, Vec<u8>, String), u16>,
    sequence: HashMap<u16, u32>,
    /// Messages written.
    pub messages: u64,
}

/// A channel of [`McapOut`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ChannelId(u16);

impl McapOut {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<McapOut> {
        let out = |e: std::io::Error| LogError::Output {
            path: path.to_path_buf(),
            source: e,
        };
        let f = File::create(path).map_err(out)?;
        let opts = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("freespace-logs ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1);
        let w = opts
            .create(BufWriter::with_capacity(1 << 20, f))
            .map_err(|e| mcap_err(path, e))?;
        Ok(McapOut {
            w: Some(w),
            path: path.to_path_buf(),
            channels: HashMap::new(),
            sequence: HashMap::new(),
            messages: 0,
        })
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        let path = self.path.clone();
        self.w.as_mut().ok_or_else(|| LogError::Output {
            path,
            source: std::io::Error::other("the MCAP writer was already finished"),
        })
    }

    /// The channel for `topic` with this schema (created on first use; the same arguments give
    /// the same channel).
    pub fn channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<ChannelId> {
        let key = (
            topic.to_string(),
            schema_name.to_string(),
            schema_encoding.to_string(),
            schema_data.to_vec(),
            message_encoding.to_string(),
        );
        if let Some(&c) = self.channels.get(&key) {
            return Ok(ChannelId(c));
        }
        let path = self.path.clone();
        let w = self.writer()?;
        let schema = if schema_name.is_empty() && schema_data.is_empty() {
            0
        } else {
            w.add_schema(schema_name, schema_encoding, schema_data)
                .map_err(|e| mcap_err(&path, e))?
        };
        let id = w
            .add_channel(schema, topic, message_encoding, metadata)
            .map_err(|e| mcap_err(&path, e))?;
        self.channels.insert(key, id);
        Ok(ChannelId(id))
    }

    /// Writes one message (`data` already in the channel's encoding).
    pub fn write(
        &mut self,
        channel: ChannelId,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<()> {
        let seq = self.sequence.entry(channel.0).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel.0,
            sequence: *seq,
            log_time,
            publish_time,
        };
        let path = self.path.clone();
        self.writer()?
            .write_to_known_channel(&header, data)
            .map_err(|e| mcap_err(&path, e))?;
        self.messages += 1;
        Ok(())
    }

    /// Writes a metadata record (`name` and its key/value pairs).
    pub fn metadata(&mut self, name: &str, entries: BTreeMap<String, String>) -> Result<()> {
        let path = self.path.clone();
        let m = mcap::records::Metadata {
            name: name.to_string(),
            metadata: entries,
        };
        self.writer()?
            .write_metadata(&m)
            .map_err(|e| mcap_err(&path, e))
    }

    /// Writes the summary section and closes the file.
    pub fn finish(mut self) -> Result<()> {
        let path = self.path.clone();
        if let Some(mut w) = self.w.take() {
            w.finish().map_err(|e| mcap_err(&path, e))?;
            let mut inner = w.into_inner();
            std::io::Write::flush(&mut inner)
                .map_err(|source| LogError::Output { path, source })?;
        }
        Ok(())
    }
}

fn mcap_err(path: &Path, e: mcap::McapError) -> LogError {
    match e {
        mcap::McapError::Io(source) => LogError::Output {
            path: path.to_path_buf(),
            source,
        },
        other => LogError::Output {
            path: path.to_path_buf(),
            source: std::io::Error::other(other.to_string()),
        },
    }
}

/// How one input connection is copied.
enum Plan {
    /// Written as it is.
    Verbatim(ChannelId),
    /// ROS 1 → CDR.
    Transcode(ChannelId, Box<Ros1Type>),
    /// Not copied (the reason is in [`TopicCopier::skipped`]).
    Skip,
}

/// Copies a log's connections into a [`McapOut`]: CDR (and any other non-ROS 1 encoding)
/// verbatim with the input's schema, ROS 1 transcoded to CDR under a generated `ros2msg`
/// schema (`pkg/msg/Type`). A ROS 1 connection whose definition does not parse, or a message
/// that does not transcode, is skipped and counted — never a failure of the whole copy.
#[derive(Default)]
pub struct TopicCopier {
    plans: HashMap<u32, Plan>,
    /// Topics not copied, with why (one entry per topic).
    pub skipped: BTreeMap<String, String>,
    /// Messages that did not transcode (dropped), per topic.
    pub dropped: BTreeMap<String, u64>,
    /// The first transcoding failure.
    pub first_error: Option<String>,
    topics: HashMap<u32, String>,
}

impl TopicCopier {
    /// Forgets the connections of the previous file (ids are per file).
    pub fn next_file(&mut self) {
        self.plans.clear();
        self.topics.clear();
    }

    /// Sets up the copy of connection `id` (its schema as the reader gave it).
    pub fn connection(
        &mut self,
        out: &mut McapOut,
        id: u32,
        info: &TopicInfo,
        schema: &ConnectionSchema,
    ) -> Result<()> {
        if self.plans.contains_key(&id) {
            return Ok(());
        }
        self.topics.insert(id, info.topic.clone());
        let plan = match info.encoding {
            Encoding::Ros1 => {
                match Ros1Type::parse(&info.msg_type, &String::from_utf8_lossy(&schema.data)) {
                    Ok(t) => {
                        let text = t.ros2_schema();
                        let ch = out.channel(
                            &info.topic,
                            &t.ros2_name(),
                            "ros2msg",
                            text.as_bytes(),
                            "cdr",
                            &schema.metadata,
                        )?;
                        Plan::Transcode(ch, Box::new(t))
                    }
                    Err(e) => {
                        self.skipped
                            .entry(info.topic.clone())
                            .or_insert(format!("{} definition: {e}", info.msg_type));
                        Plan::Skip
                    }
                }
            }
            _ => {
                let ch = out.channel(
                    &info.topic,
                    &schema.name,
                    &schema.encoding,
                    &schema.data,
                    &schema.message_encoding,
                    &schema.metadata,
                )?;
                Plan::Verbatim(ch)
            }
        };
        self.plans.insert(id, plan);
        Ok(())
    }

    /// The copy of one message of connection `id`: `Some((channel, bytes))` to write, `None`
    /// when the connection is skipped or the message does not transcode (counted).
    pub fn convert(&mut self, id: u32, data: &[u8]) -> Option<(ChannelId, Vec<u8>)> {
        match self.plans.get(&id)? {
            Plan::Verbatim(c) => Some((*c, data.to_vec())),
            Plan::Transcode(c, t) => match t.to_cdr(data) {
                Ok(b) => Some((*c, b)),
                Err(e) => {
                    let topic = self.topics.get(&id).cloned().unwrap_or_default();
                    if self.first_error.is_none() {
                        self.first_error = Some(format!("{topic}: {e}"));
                    }
                    *self.dropped.entry(topic).or_default() += 1;
                    None
                }
            },
            Plan::Skip => None,
        }
    }
}
