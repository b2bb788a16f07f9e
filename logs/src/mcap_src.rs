//! Streaming reader for MCAP files (rosbag2's default storage), on top of the
//! `mcap` crate's sans-io [`mcap::sans_io::LinearReader`]: the file is read
//! in pieces as the reader asks, chunks (zstd, lz4 or uncompressed) are
//! decompressed one at a time.

use std::fs::File;
use std::io::{Read, Seek};
use std::path::Path;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::{SummaryReadEvent, SummaryReader};

use crate::error::{LogError, Result};
use crate::msgs::Encoding;
use crate::source::{ConnectionSchema, TopicInfo, Visitor};

/// MCAP magic: `0x89 "MCAP0" \r\n`.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

fn encoding(name: &str) -> Encoding {
    match name {
        "cdr" => Encoding::Cdr,
        "ros1" => Encoding::Ros1,
        _ => Encoding::Other,
    }
}

fn io(path: &Path, source: std::io::Error) -> LogError {
    LogError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn map_err(path: &Path, offset: u64, e: mcap::McapError) -> LogError {
    match e {
        mcap::McapError::UnsupportedCompression(c) => LogError::UnsupportedCompression {
            path: path.to_path_buf(),
            offset,
            compression: c,
        },
        mcap::McapError::UnexpectedEof => LogError::Corrupt {
            path: path.to_path_buf(),
            offset,
            record: "record or chunk".into(),
            detail: "truncated: file ends in the middle of a record (the byte is where \
                     the file ended)"
                .into(),
        },
        other => LogError::Corrupt {
            path: path.to_path_buf(),
            offset,
            record: "record ending at or before this byte".into(),
            detail: other.to_string(),
        },
    }
}

/// Streams all channels and messages of the MCAP file at `path`.
pub(crate) fn stream(path: &Path, v: &mut dyn Visitor) -> Result<()> {
    let mut f = File::open(path).map_err(|e| io(path, e))?;
    let opts = LinearReaderOptions::default()
        // Message bytes are checked by the decoders; a truncated file
        // without its summary is still read up to the break.
        .with_validate_chunk_crcs(true)
        .with_record_length_limit(512 << 20);
    let mut reader = LinearReader::new_with_options(opts);
    let mut schemas: std::collections::HashMap<u16, (String, String, Vec<u8>)> = Default::default();
    let mut fed: u64 = 0;
    let mut last_progress: u64 = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| map_err(path, fed, e))? {
            LinearReadEvent::ReadRequest(need) => {
                // Read generously: small requests cost a syscall each.
                let want = need.max(1 << 20);
                let buf = reader.insert(want);
                let n = loop {
                    match f.read(buf) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(io(path, e)),
                    }
                };
                reader.notify_read(n);
                fed += n as u64;
                if fed - last_progress >= 4 << 20 {
                    last_progress = fed;
                    v.progress(fed);
                }
            }
            LinearReadEvent::Record { data, opcode } => {
                let rec = mcap::parse_record(opcode, data).map_err(|e| map_err(path, fed, e))?;
                match rec {
                    Record::Schema { header, data } => {
                        schemas
                            .insert(header.id, (header.name, header.encoding, data.into_owned()));
                    }
                    Record::Channel(ch) => {
                        let (name, schema_encoding, schema_data) =
                            schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                        let info = TopicInfo {
                            topic: ch.topic,
                            msg_type: name.clone(),
                            encoding: encoding(&ch.message_encoding),
                            count: None,
                        };
                        v.connection(ch.id as u32, &info);
                        v.schema(
                            ch.id as u32,
                            &info,
                            &ConnectionSchema {
                                name,
                                encoding: schema_encoding,
                                data: schema_data,
                                message_encoding: ch.message_encoding,
                                metadata: ch.metadata,
                            },
                        );
                    }
                    Record::Message { header, data } => {
                        v.message(header.channel_id as u32, header.log_time, &data)?;
                    }
                    _ => {}
                }
            }
        }
    }
    v.progress(fed);
    Ok(())
}

/// Reads channels and message counts from the summary section.
/// `Ok(None)` when there is no summary (unfinished recording).
pub(crate) fn read_summary(path: &Path) -> Result<Option<Vec<TopicInfo>>> {
    let mut f = File::open(path).map_err(|e| io(path, e))?;
    let mut reader = SummaryReader::new();
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| map_err(path, 0, e))? {
            SummaryReadEvent::ReadRequest(need) => {
                let n = f.read(reader.insert(need)).map_err(|e| io(path, e))?;
                reader.notify_read(n);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = f.seek(to).map_err(|e| io(path, e))?;
                reader.notify_seeked(pos);
            }
        }
    }
    let Some(summary) = reader.finish() else {
        return Ok(None);
    };
    if summary.channels.is_empty() {
        return Ok(None);
    }
    let counts = summary.stats.as_ref().map(|s| &s.channel_message_counts);
    let mut out: Vec<TopicInfo> = summary
        .channels
        .values()
        .map(|ch| TopicInfo {
            topic: ch.topic.clone(),
            msg_type: ch
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            encoding: encoding(&ch.message_encoding),
            count: counts.map(|c| c.get(&ch.id).copied().unwrap_or(0)),
        })
        .collect();
    out.sort_by(|a, b| a.topic.cmp(&b.topic));
    Ok(Some(out))
}
