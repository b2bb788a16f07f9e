//! Streaming reader for ROS 1 bags, format version 2.0.
//!
//! A bag is `#ROSBAG V2.0\n` followed by records, each
//! `u32 header_len, header, u32 data_len, data`; the header is a list of
//! `u32 len, name=value` fields, one of which is `op`:
//! bag header `0x03`, chunk `0x05`, connection `0x07`, message data `0x02`,
//! index data `0x04`, chunk info `0x06`. Chunks hold connection and message
//! records, compressed `none`, `bz2` or `lz4` (LZ4 frame format).
//!
//! The reader holds one chunk (compressed and decompressed) at a time. It
//! first reads the connection records of the index section when the bag
//! header points to one (a writer need not repeat them inside chunks), then
//! walks the file from the start; connection records inside chunks are used
//! too, so an unfinished bag without index is read up to its break.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::error::{LogError, Result};
use crate::msgs::Encoding;
use crate::source::{ConnectionSchema, TopicInfo, Visitor};

/// File magic of a v2.0 bag.
pub const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

const OP_MSG_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// Largest record header accepted (connection headers carry the full
/// message definition text, a few tens of KiB at most in practice).
const MAX_HEADER: u64 = 64 << 20;
/// Largest decompressed chunk accepted.
const MAX_CHUNK: u64 = 2 << 30;

/// Parsed record header fields.
struct Fields<'a>(Vec<(&'a [u8], &'a [u8])>);

impl<'a> Fields<'a> {
    fn parse(buf: &'a [u8]) -> std::result::Result<Self, String> {
        let mut out = Vec::new();
        let mut p = 0usize;
        while p < buf.len() {
            let Some(lb) = buf.get(p..p + 4) else {
                return Err(format!("header field length cut at {p}"));
            };
            let len = u32::from_le_bytes([lb[0], lb[1], lb[2], lb[3]]) as usize;
            p += 4;
            let Some(field) = buf.get(p..p.saturating_add(len)) else {
                return Err(format!(
                    "header field of {len} bytes at {p} overruns the {}-byte header",
                    buf.len()
                ));
            };
            p += len;
            let Some(eq) = field.iter().position(|&b| b == b'=') else {
                return Err(format!("header field at {} has no '='", p - len));
            };
            out.push((&field[..eq], &field[eq + 1..]));
        }
        Ok(Fields(out))
    }

    fn get(&self, name: &str) -> Option<&'a [u8]> {
        self.0
            .iter()
            .find(|(n, _)| *n == name.as_bytes())
            .map(|(_, v)| *v)
    }

    fn u8(&self, name: &str) -> std::result::Result<u8, String> {
        match self.get(name) {
            Some([b]) => Ok(*b),
            Some(v) => Err(format!("field {name} has {} bytes, expected 1", v.len())),
            None => Err(format!("missing field {name}")),
        }
    }

    fn u32(&self, name: &str) -> std::result::Result<u32, String> {
        match self.get(name) {
            Some(v) if v.len() == 4 => Ok(u32::from_le_bytes([v[0], v[1], v[2], v[3]])),
            Some(v) => Err(format!("field {name} has {} bytes, expected 4", v.len())),
            None => Err(format!("missing field {name}")),
        }
    }

    fn u64(&self, name: &str) -> std::result::Result<u64, String> {
        match self.get(name) {
            Some(v) if v.len() == 8 => {
                let mut a = [0u8; 8];
                a.copy_from_slice(v);
                Ok(u64::from_le_bytes(a))
            }
            Some(v) => Err(format!("field {name} has {} bytes, expected 8", v.len())),
            None => Err(format!("missing field {name}")),
        }
    }

    /// ROS `time` (u32 secs, u32 nsecs) as ns.
    fn time(&self, name: &str) -> std::result::Result<u64, String> {
        match self.get(name) {
            Some(v) if v.len() == 8 => {
                let s = u32::from_le_bytes([v[0], v[1], v[2], v[3]]) as u64;
                let n = u32::from_le_bytes([v[4], v[5], v[6], v[7]]) as u64;
                Ok(s * 1_000_000_000 + n)
            }
            Some(v) => Err(format!("field {name} has {} bytes, expected 8", v.len())),
            None => Err(format!("missing field {name}")),
        }
    }

    fn string(&self, name: &str) -> std::result::Result<String, String> {
        self.get(name)
            .map(|v| String::from_utf8_lossy(v).into_owned())
            .ok_or_else(|| format!("missing field {name}"))
    }
}

/// Parses a connection record (header gives `conn`, `topic`; data is a
/// second field list with `type`, `md5sum`, `message_definition`).
fn parse_connection(
    header: &Fields<'_>,
    data: &[u8],
) -> std::result::Result<(u32, TopicInfo, ConnectionSchema), String> {
    let id = header.u32("conn")?;
    let topic = header.string("topic")?;
    let inner = Fields::parse(data).map_err(|e| format!("connection data: {e}"))?;
    let msg_type = inner.string("type")?;
    let mut metadata = std::collections::BTreeMap::new();
    if inner.get("latching") == Some(b"1") {
        metadata.insert("latching".to_string(), "1".to_string());
    }
    let schema = ConnectionSchema {
        name: msg_type.clone(),
        encoding: "ros1msg".into(),
        data: inner.get("message_definition").unwrap_or_default().to_vec(),
        message_encoding: "ros1".into(),
        metadata,
    };
    Ok((
        id,
        TopicInfo {
            topic,
            msg_type,
            encoding: Encoding::Ros1,
            count: None,
        },
        schema,
    ))
}

struct BagFile {
    r: BufReader<File>,
    path: PathBuf,
    pos: u64,
    len: u64,
}

/// One record read from the file: header bytes and where its data lies.
struct RecordPos {
    start: u64,
    header: Vec<u8>,
    data_len: u64,
}

impl BagFile {
    fn open(path: &Path) -> Result<Self> {
        let f = File::open(path).map_err(|source| LogError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let len = f
            .metadata()
            .map_err(|source| LogError::Io {
                path: path.to_path_buf(),
                source,
            })?
            .len();
        Ok(BagFile {
            r: BufReader::with_capacity(1 << 20, f),
            path: path.to_path_buf(),
            pos: 0,
            len,
        })
    }

    fn corrupt(&self, offset: u64, record: &str, detail: impl Into<String>) -> LogError {
        LogError::Corrupt {
            path: self.path.clone(),
            offset,
            record: record.to_string(),
            detail: detail.into(),
        }
    }

    fn io(&self, source: std::io::Error) -> LogError {
        LogError::Io {
            path: self.path.clone(),
            source,
        }
    }

    fn seek(&mut self, to: u64) -> Result<()> {
        self.r.seek(SeekFrom::Start(to)).map_err(|e| self.io(e))?;
        self.pos = to;
        Ok(())
    }

    fn skip(&mut self, n: u64) -> Result<()> {
        let to = self.pos + n;
        self.r.seek_relative(n as i64).map_err(|e| self.io(e))?;
        self.pos = to;
        Ok(())
    }

    fn read_exact(&mut self, buf: &mut [u8], record: &str, start: u64) -> Result<()> {
        if self.pos + buf.len() as u64 > self.len {
            return Err(self.corrupt(
                start,
                record,
                format!(
                    "truncated: needs {} bytes at {}, file ends at {}",
                    buf.len(),
                    self.pos,
                    self.len
                ),
            ));
        }
        self.r.read_exact(buf).map_err(|e| self.io(e))?;
        self.pos += buf.len() as u64;
        Ok(())
    }

    fn u32(&mut self, record: &str, start: u64) -> Result<u32> {
        let mut b = [0u8; 4];
        self.read_exact(&mut b, record, start)?;
        Ok(u32::from_le_bytes(b))
    }

    fn check_magic(&mut self) -> Result<()> {
        let mut m = [0u8; 13];
        self.read_exact(&mut m, "file magic", 0)?;
        if m != MAGIC {
            return Err(LogError::UnknownFormat {
                path: self.path.clone(),
                magic: m.escape_ascii().to_string(),
            });
        }
        Ok(())
    }

    /// Reads the next record's header; `None` at a clean end of file.
    fn next_record(&mut self) -> Result<Option<RecordPos>> {
        if self.pos >= self.len {
            return Ok(None);
        }
        let start = self.pos;
        let hl = self.u32("record header length", start)? as u64;
        if hl > MAX_HEADER || hl > self.len - self.pos {
            return Err(self.corrupt(
                start,
                "record header",
                format!(
                    "header length {hl} exceeds the {} bytes left in the file",
                    self.len - self.pos
                ),
            ));
        }
        let mut header = vec![0u8; hl as usize];
        self.read_exact(&mut header, "record header", start)?;
        let data_len = self.u32("record data length", start)? as u64;
        if data_len > self.len - self.pos {
            return Err(self.corrupt(
                start,
                "record data",
                format!(
                    "truncated: record data of {data_len} bytes, only {} left in the file",
                    self.len - self.pos
                ),
            ));
        }
        Ok(Some(RecordPos {
            start,
            header,
            data_len,
        }))
    }
}

/// Bag header fields we use.
struct BagHeader {
    index_pos: u64,
}

fn read_bag_header(f: &mut BagFile) -> Result<BagHeader> {
    f.check_magic()?;
    let Some(rec) = f.next_record()? else {
        return Err(f.corrupt(13, "bag header", "file ends after the magic"));
    };
    let fields = Fields::parse(&rec.header).map_err(|e| f.corrupt(rec.start, "bag header", e))?;
    let op = fields
        .u8("op")
        .map_err(|e| f.corrupt(rec.start, "bag header", e))?;
    if op != OP_BAG_HEADER {
        return Err(f.corrupt(
            rec.start,
            "bag header",
            format!("first record has op {op:#04x}, expected bag header 0x03"),
        ));
    }
    let index_pos = fields
        .u64("index_pos")
        .map_err(|e| f.corrupt(rec.start, "bag header", e))?;
    f.skip(rec.data_len)?;
    Ok(BagHeader { index_pos })
}

/// Reads connection and chunk-info records of the index section.
/// `Ok(None)` when the bag has no (valid) index, e.g. it was not closed.
pub(crate) fn read_index(path: &Path) -> Result<Option<Vec<TopicInfo>>> {
    let mut f = BagFile::open(path)?;
    let h = read_bag_header(&mut f)?;
    let Some(conns) = index_connections(&mut f, &h)? else {
        return Ok(None);
    };
    let conns = conns
        .into_iter()
        .map(|(id, (info, _))| (id, info))
        .collect();
    Ok(Some(crate::source::Collect { conns }.into_topics()))
}

/// Connections by id: topic (with its message count) and definition.
type Connections = std::collections::BTreeMap<u32, (TopicInfo, ConnectionSchema)>;

/// Reads the index section's connection records with chunk-info counts.
fn index_connections(f: &mut BagFile, h: &BagHeader) -> Result<Option<Connections>> {
    if h.index_pos < 13 || h.index_pos >= f.len {
        return Ok(None);
    }
    f.seek(h.index_pos)?;
    let mut conns = std::collections::BTreeMap::new();
    while let Some(rec) = f.next_record()? {
        let fields =
            Fields::parse(&rec.header).map_err(|e| f.corrupt(rec.start, "index record", e))?;
        let op = fields
            .u8("op")
            .map_err(|e| f.corrupt(rec.start, "index record", e))?;
        let mut data = vec![0u8; rec.data_len as usize];
        f.read_exact(&mut data, "index record data", rec.start)?;
        match op {
            OP_CONNECTION => {
                let (id, mut info, schema) = parse_connection(&fields, &data)
                    .map_err(|e| f.corrupt(rec.start, "connection record", e))?;
                info.count = Some(0);
                conns.insert(id, (info, schema));
            }
            OP_CHUNK_INFO => {
                // data: count × (u32 conn, u32 msg_count)
                for pair in data.chunks_exact(8) {
                    let id = u32::from_le_bytes([pair[0], pair[1], pair[2], pair[3]]);
                    let n = u32::from_le_bytes([pair[4], pair[5], pair[6], pair[7]]) as u64;
                    if let Some((c, _)) = conns.get_mut(&id) {
                        let c: &mut TopicInfo = c;
                        c.count = Some(c.count.unwrap_or(0) + n);
                    }
                }
            }
            _ => {}
        }
    }
    if conns.is_empty() {
        return Ok(None);
    }
    Ok(Some(conns))
}

/// Streams all connections and messages of the bag at `path`.
pub(crate) fn stream(path: &Path, v: &mut dyn Visitor) -> Result<()> {
    let mut f = BagFile::open(path)?;
    let h = read_bag_header(&mut f)?;
    let data_start = f.pos;
    // Connections from the index, if any; a broken index is not fatal
    // (connection records inside chunks are used instead).
    if let Ok(Some(conns)) = index_connections(&mut f, &h) {
        for (id, (info, schema)) in &conns {
            let info = TopicInfo {
                count: None,
                ..info.clone()
            };
            v.connection(*id, &info);
            v.schema(*id, &info, schema);
        }
    }
    f.seek(data_start)?;
    let data_end = if h.index_pos >= data_start && h.index_pos <= f.len {
        h.index_pos
    } else {
        f.len
    };
    let mut compressed: Vec<u8> = Vec::new();
    let mut chunk: Vec<u8> = Vec::new();
    while f.pos < data_end {
        let Some(rec) = f.next_record()? else { break };
        let fields =
            Fields::parse(&rec.header).map_err(|e| f.corrupt(rec.start, "record header", e))?;
        let op = fields
            .u8("op")
            .map_err(|e| f.corrupt(rec.start, "record header", e))?;
        match op {
            OP_CHUNK => {
                let compression = fields
                    .string("compression")
                    .map_err(|e| f.corrupt(rec.start, "chunk record", e))?;
                let size = fields
                    .u32("size")
                    .map_err(|e| f.corrupt(rec.start, "chunk record", e))?
                    as u64;
                if size > MAX_CHUNK {
                    return Err(f.corrupt(
                        rec.start,
                        "chunk record",
                        format!("chunk claims {size} bytes uncompressed"),
                    ));
                }
                compressed.resize(rec.data_len as usize, 0);
                f.read_exact(&mut compressed, "chunk data", rec.start)?;
                let body: &[u8] = match compression.as_str() {
                    "none" => &compressed,
                    "bz2" | "lz4" => {
                        decompress(&compression, &compressed, size, &mut chunk)
                            .map_err(|e| f.corrupt(rec.start, "chunk data", e))?;
                        &chunk
                    }
                    other => {
                        return Err(LogError::UnsupportedCompression {
                            path: f.path.clone(),
                            offset: rec.start,
                            compression: other.to_string(),
                        })
                    }
                };
                if body.len() as u64 != size {
                    return Err(f.corrupt(
                        rec.start,
                        "chunk data",
                        format!("chunk holds {} bytes, its header says {size}", body.len()),
                    ));
                }
                walk_chunk(&f, rec.start, body, v)?;
            }
            OP_CONNECTION => {
                let mut data = vec![0u8; rec.data_len as usize];
                f.read_exact(&mut data, "connection record", rec.start)?;
                let (id, info, schema) = parse_connection(&fields, &data)
                    .map_err(|e| f.corrupt(rec.start, "connection record", e))?;
                v.connection(id, &info);
                v.schema(id, &info, &schema);
            }
            OP_MSG_DATA => {
                let mut data = vec![0u8; rec.data_len as usize];
                f.read_exact(&mut data, "message data record", rec.start)?;
                let (id, t) = msg_header(&fields)
                    .map_err(|e| f.corrupt(rec.start, "message data record", e))?;
                v.message(id, t, &data)?;
            }
            OP_INDEX_DATA | OP_CHUNK_INFO | OP_BAG_HEADER => f.skip(rec.data_len)?,
            other => {
                return Err(f.corrupt(
                    rec.start,
                    "record header",
                    format!("unknown record op {other:#04x}"),
                ))
            }
        }
        v.progress(f.pos);
    }
    v.progress(f.len);
    Ok(())
}

fn msg_header(fields: &Fields<'_>) -> std::result::Result<(u32, u64), String> {
    Ok((fields.u32("conn")?, fields.time("time")?))
}

fn decompress(
    kind: &str,
    input: &[u8],
    size: u64,
    out: &mut Vec<u8>,
) -> std::result::Result<(), String> {
    out.clear();
    out.reserve(size as usize);
    // Read at most one byte more than announced, to detect oversize chunks
    // without unbounded growth.
    let limit = size + 1;
    let res = match kind {
        "bz2" => bzip2::read::BzDecoder::new(input)
            .take(limit)
            .read_to_end(out),
        "lz4" => lz4::Decoder::new(input).and_then(|d| d.take(limit).read_to_end(out)),
        _ => return Err(format!("unknown compression {kind}")),
    };
    res.map_err(|e| format!("{kind} decompression failed after {} bytes: {e}", out.len()))?;
    Ok(())
}

/// Delivers the connection and message records of one decompressed chunk.
fn walk_chunk(f: &BagFile, chunk_start: u64, body: &[u8], v: &mut dyn Visitor) -> Result<()> {
    let mut p = 0usize;
    let what = |p: usize| format!("record at byte {p} inside the chunk");
    while p < body.len() {
        let rec_start = p;
        let err = |detail: String| f.corrupt(chunk_start, &what(rec_start), detail);
        let hl = read_u32(body, p).ok_or_else(|| err("header length cut".into()))? as usize;
        p += 4;
        let header = body
            .get(p..p.saturating_add(hl))
            .ok_or_else(|| err(format!("header of {hl} bytes overruns the chunk")))?;
        p += hl;
        let dl = read_u32(body, p).ok_or_else(|| err("data length cut".into()))? as usize;
        p += 4;
        let data = body
            .get(p..p.saturating_add(dl))
            .ok_or_else(|| err(format!("data of {dl} bytes overruns the chunk")))?;
        p += dl;
        let fields = Fields::parse(header).map_err(err)?;
        match fields.u8("op").map_err(err)? {
            OP_MSG_DATA => {
                let (id, t) = msg_header(&fields).map_err(err)?;
                v.message(id, t, data)?;
            }
            OP_CONNECTION => {
                let (id, info, schema) = parse_connection(&fields, data).map_err(err)?;
                v.connection(id, &info);
                v.schema(id, &info, &schema);
            }
            other => {
                return Err(err(format!(
                    "record op {other:#04x} not allowed inside a chunk"
                )))
            }
        }
    }
    Ok(())
}

fn read_u32(b: &[u8], p: usize) -> Option<u32> {
    let s = b.get(p..p.checked_add(4)?)?;
    Some(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}
