//! Decoding uploads (photo, label, sensor depth) with limits, and encoding PNG results.
//!
//! Before any decoder runs, the file's header is read here ([`declared`]) and checked:
//!
//! - width × height ≤ `--max-pixels`;
//! - the file can hold that many pixels. A PNG's pixel data is deflate-compressed, and deflate
//!   expands at most 1032× (a 258-byte match in 2 bits), so a PNG smaller than its raw pixel
//!   bytes / 1032 is truncated or lies about its size; this bound is exact, no valid file
//!   breaks it. A JPEG photo must have at least `--min-jpeg-bytes-per-mpx` bytes per megapixel
//!   it declares (default 8000), counted twice: in the whole file, then in its compressed pixel
//!   data alone, the entropy-coded bytes after each start-of-scan ([`jpeg_scans`]), so a forged
//!   header padded with hundreds of kilobytes of comments or EXIF still fails (the decoder
//!   would fill the missing pixels with grey: 6000×6000 from a 5-byte scan cost 208 MiB of
//!   peak RSS and 1 s without models). A Huffman-coded JPEG spends at least one bit per 8×8 block, about 2 KB per
//!   megapixel, only flat synthetic images come near that, and camera photos have sensor noise:
//!   the 65 hospital photos re-encoded at JPEG quality 5 (the `image` crate's encoder) keep at
//!   least 29 301 bytes of scan per megapixel (`cli/tests/http_hardening.rs`,
//!   `jpeg_floor_leaves_real_photos_alone`), the crate's JPEGs of flat images at quality 75 at
//!   least 11 720 (`server/tests/jpeg_scans.rs`).
//!   Labels are exempt (flat masks compress far better, and a label must have the photo's size,
//!   which passed the check).
//!
//! The PNG decoder also gets a budget for ancillary chunks ([`METADATA_BUDGET`]: ICC profile,
//! text, EXIF), so a small file whose compressed ICC profile inflates to hundreds of megabytes
//! costs at most that much; an ICC profile over the budget is dropped (it is not used: photos
//! are read as stored, without colour management). Decoder errors are reworded in the user's
//! terms ([`reason`]) instead of quoting the decoder's internals.

use std::io::Cursor;

use freespace_core::image::{DepthMap, DepthScale, Mask, RgbImage};
use image::codecs::png::PngEncoder;
use image::{DynamicImage, ExtendedColorType, ImageDecoder, ImageEncoder, ImageFormat, ImageReader, Limits};

use super::error::{echo, ApiError};

/// Size limits for decoded images.
#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    /// Maximum width × height of any uploaded image.
    pub max_pixels: u64,
    /// Smallest JPEG photo, bytes per megapixel it declares (0 = no check).
    pub min_jpeg_bytes_per_mpx: u64,
}

/// Bytes the PNG decoder may keep for ancillary chunks (ICC profile, text, EXIF), on top of
/// one row of pixels. Real ICC profiles are kilobytes (a few megabytes for the largest LUT
/// profiles).
pub const METADATA_BUDGET: u64 = 16 << 20;

/// Largest factor by which deflate expands data (RFC 1951: a 258-byte match in 2 bits).
pub const DEFLATE_MAX_RATIO: u64 = 1032;

/// The formats accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// PNG.
    Png,
    /// JPEG.
    Jpeg,
}

impl Format {
    fn name(self) -> &'static str {
        match self {
            Format::Png => "PNG",
            Format::Jpeg => "JPEG",
        }
    }
}

/// What a file's header declares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Declared {
    /// Format.
    pub format: Format,
    /// Width, pixels (before EXIF orientation).
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bits per pixel as stored (PNG: bit depth × channels; JPEG: 8 × components).
    pub bits_per_pixel: u32,
}

fn be16(b: &[u8], i: usize) -> Option<u16> {
    Some(u16::from_be_bytes([*b.get(i)?, *b.get(i + 1)?]))
}

fn be32(b: &[u8], i: usize) -> Option<u32> {
    Some(u32::from_be_bytes([*b.get(i)?, *b.get(i + 1)?, *b.get(i + 2)?, *b.get(i + 3)?]))
}

/// The size a PNG (IHDR, which must be the first chunk) or JPEG (the first SOF segment)
/// declares, read without decoding; `Err` says in words what is wrong with the header.
pub fn declared(format: Format, b: &[u8]) -> Result<Declared, String> {
    match format {
        Format::Png => {
            if be32(b, 8) != Some(13) || b.get(12..16) != Some(b"IHDR".as_slice()) || b.len() < 33 {
                return Err("it does not start with a complete IHDR header chunk".into());
            }
            let (w, h) = (be32(b, 16).unwrap_or(0), be32(b, 20).unwrap_or(0));
            let (depth, color) = (b[24] as u32, b[25]);
            let channels = match color {
                0 | 3 => 1,
                2 => 3,
                4 => 2,
                6 => 4,
                c => return Err(format!("its header declares colour type {c}, which PNG does not define")),
            };
            if !matches!(depth, 1 | 2 | 4 | 8 | 16) {
                return Err(format!("its header declares bit depth {depth}, which PNG does not define"));
            }
            Ok(Declared {
                format,
                width: w,
                height: h,
                bits_per_pixel: depth * channels,
            })
        }
        Format::Jpeg => {
            let mut i = 2;
            loop {
                let cut = || "its header is cut off before the frame header (SOF)".to_string();
                if *b.get(i).ok_or_else(cut)? != 0xFF {
                    return Err(format!("it has no segment marker at byte {i}"));
                }
                while b.get(i + 1) == Some(&0xFF) {
                    i += 1; // fill bytes
                }
                let m = *b.get(i + 1).ok_or_else(cut)?;
                match m {
                    0x01 | 0xD0..=0xD7 => {
                        i += 2;
                        continue;
                    }
                    0xD9 => return Err("it ends before any frame header (SOF)".into()),
                    0xDA => return Err("its image data starts before any frame header (SOF)".into()),
                    _ => {}
                }
                let len = be16(b, i + 2).ok_or_else(cut)? as usize;
                if len < 2 {
                    return Err(format!("it has a segment of invalid length {len} at byte {i}"));
                }
                if (0xC0..=0xCF).contains(&m) && !matches!(m, 0xC4 | 0xC8 | 0xCC) {
                    let h = be16(b, i + 5).ok_or_else(cut)?;
                    let w = be16(b, i + 7).ok_or_else(cut)?;
                    let components = *b.get(i + 9).ok_or_else(cut)? as u32;
                    return Ok(Declared {
                        format,
                        width: w as u32,
                        height: h as u32,
                        bits_per_pixel: 8 * components.max(1),
                    });
                }
                i += 2 + len;
            }
        }
    }
}

/// Checks a declared size against the limits and against what the file can hold (see the
/// module docs); `jpeg_floor` applies `--min-jpeg-bytes-per-mpx` (photos only).
fn check_declared(what: &str, d: &Declared, len: usize, limits: DecodeLimits, jpeg_floor: bool) -> Result<(), ApiError> {
    let (w, h) = (d.width, d.height);
    if w == 0 || h == 0 {
        return Err(ApiError::unprocessable(
            "zero_size",
            format!("{what} is {w}x{h}; it must have pixels"),
        ));
    }
    let px = w as u64 * h as u64;
    if px > limits.max_pixels {
        return Err(ApiError::too_large(
            "too_many_pixels",
            format!(
                "{what} is {w}x{h} = {px} pixels; the limit is {} (--max-pixels)",
                limits.max_pixels
            ),
        ));
    }
    let len = len as u64;
    match d.format {
        Format::Png => {
            let row = (w as u64 * d.bits_per_pixel as u64).div_ceil(8) + 1;
            let raw = row.saturating_mul(h as u64);
            if len.saturating_mul(DEFLATE_MAX_RATIO) < raw {
                return Err(ApiError::unprocessable(
                    "implausible_size",
                    format!(
                        "{what} declares {w}x{h} pixels ({raw} bytes of pixel data), but a {len}-byte PNG can hold at most {} (deflate expands at most {DEFLATE_MAX_RATIO}x): the file is truncated or its header is wrong",
                        len * DEFLATE_MAX_RATIO
                    ),
                ));
            }
        }
        Format::Jpeg => {
            let floor = limits.min_jpeg_bytes_per_mpx;
            if jpeg_floor && floor > 0 && (len as u128) * 1_000_000 < px as u128 * floor as u128 {
                let mpx = px as f64 / 1e6;
                return Err(ApiError::unprocessable(
                    "implausible_size",
                    format!(
                        "{what} declares {w}x{h} ({mpx:.1} Mpx) in {len} bytes, {:.0} bytes per megapixel; a JPEG photo takes at least {floor} (--min-jpeg-bytes-per-mpx): the file is truncated or its header is forged",
                        len as f64 / mpx
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Decodes `bytes` (JPEG or PNG) after checking the declared size against `limits`, so a
/// small file declaring huge dimensions never allocates. EXIF orientation is applied.
/// `jpeg_floor`: apply `--min-jpeg-bytes-per-mpx` (photos).
pub fn decode(what: &str, bytes: &[u8], limits: DecodeLimits, jpeg_floor: bool) -> Result<DynamicImage, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::unprocessable(
            "empty_file",
            format!("field '{what}' is an empty file"),
        ));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ApiError::unprocessable("bad_image", format!("{what}: cannot read: {e}")))?;
    let format = match reader.format() {
        Some(ImageFormat::Png) => Format::Png,
        Some(ImageFormat::Jpeg) => Format::Jpeg,
        Some(other) => {
            return Err(ApiError::unsupported(
                "unsupported_format",
                format!(
                    "{what} is {}; only JPEG and PNG are supported",
                    format!("{other:?}").to_uppercase()
                ),
            ))
        }
        None => {
            return Err(ApiError::unsupported(
                "unsupported_format",
                format!("{what} is not a JPEG or PNG file (unrecognised signature)"),
            ))
        }
    };
    let fname = format.name();
    let d = declared(format, bytes)
        .map_err(|why| ApiError::unprocessable("bad_image", format!("{what} is not a valid {fname}: {why}")))?;
    check_declared(what, &d, bytes.len(), limits, jpeg_floor)?;
    let scans = (format == Format::Jpeg).then(|| jpeg_scans(bytes));
    if let Some(sc) = &scans {
        if !sc.complete {
            // The JPEG decoder fills a cut-off scan with grey instead of failing.
            return Err(ApiError::unprocessable(
                "bad_image",
                format!("{what} is a truncated JPEG (no end-of-image marker after the last scan)"),
            ));
        }
        if jpeg_floor {
            check_jpeg_scans(what, &d, bytes.len(), sc, limits)?;
        }
    }
    let mut reader = reader;
    if format == Format::Png {
        // The PNG decoder keeps this budget for its ancillary chunks (and one row) for good.
        let mut l = Limits::default();
        l.max_alloc = Some(METADATA_BUDGET + d.width as u64 * 8);
        reader.limits(l);
    }
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| map_image_error(what, fname, &d, e))?;
    let (w, h) = decoder.dimensions();
    if (w, h) != (d.width, d.height) {
        let d = Declared { width: w, height: h, ..d };
        check_declared(what, &d, bytes.len(), limits, jpeg_floor)?;
        if let (Some(sc), true) = (&scans, jpeg_floor) {
            check_jpeg_scans(what, &d, bytes.len(), sc, limits)?;
        }
    }
    let mut l = Limits::default();
    l.max_image_width = Some(w);
    l.max_image_height = Some(h);
    // Largest buffer: 16-bit RGBA, plus decoder scratch.
    l.max_alloc = Some((w as u64 * h as u64).saturating_mul(8).saturating_add(64 << 20));
    decoder.set_limits(l).map_err(|e| map_image_error(what, fname, &d, e))?;
    let orientation = decoder.orientation().ok();
    let mut img = DynamicImage::from_decoder(decoder).map_err(|e| map_image_error(what, fname, &d, e))?;
    if let Some(o) = orientation {
        img.apply_orientation(o);
    }
    Ok(img)
}

/// What a JPEG's segment walk finds ([`jpeg_scans`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JpegScans {
    /// Scans (`SOS` segments) found.
    pub scans: u32,
    /// Entropy-coded data bytes after the scans' headers (restart markers not counted): the
    /// compressed pixels. Comments, EXIF, ICC profiles and tables are not in it.
    pub data_bytes: u64,
    /// Whether an end-of-image marker (`FF D9`) follows the last scan.
    pub complete: bool,
}

/// Walks a JPEG's segments from the start-of-image marker, skipping each marker segment by its
/// length (so thumbnails inside EXIF are not mistaken for scans) and measuring the
/// entropy-coded data after each `SOS` up to the next marker (inside that data `FF` is always
/// stuffed as `FF 00`, and `FF D0..D7` are restart markers). Bytes that are not a marker where
/// one should be are skipped without being counted, so padding can never add to `data_bytes`.
pub fn jpeg_scans(b: &[u8]) -> JpegScans {
    let mut r = JpegScans::default();
    let mut i = 2;
    while i + 1 < b.len() {
        if b[i] != 0xFF {
            i += 1; // not a marker: resynchronise on the next FF
            continue;
        }
        let m = b[i + 1];
        match m {
            0xFF => {
                i += 1; // fill byte
                continue;
            }
            0x00 | 0x01 | 0xD0..=0xD8 => {
                i += 2;
                continue;
            }
            0xD9 => {
                r.complete = r.scans > 0;
                return r;
            }
            _ => {}
        }
        let Some(len) = be16(b, i + 2).map(usize::from).filter(|&l| l >= 2) else {
            return r;
        };
        i += 2 + len;
        if m != 0xDA {
            continue;
        }
        r.scans += 1;
        r.complete = false;
        while i < b.len() {
            if b[i] != 0xFF {
                r.data_bytes += 1;
                i += 1;
                continue;
            }
            match b.get(i + 1) {
                Some(0x00) => {
                    r.data_bytes += 2;
                    i += 2;
                }
                Some(0xD0..=0xD7) => i += 2,
                _ => break,
            }
        }
    }
    r
}

/// Refuses a JPEG photo whose compressed pixel data is smaller than `--min-jpeg-bytes-per-mpx`
/// per megapixel it declares: the file-size rule of [`check_declared`] measured on the scans
/// alone, so a forged header padded with comments or EXIF cannot pass it.
fn check_jpeg_scans(what: &str, d: &Declared, len: usize, scans: &JpegScans, limits: DecodeLimits) -> Result<(), ApiError> {
    let floor = limits.min_jpeg_bytes_per_mpx;
    let px = d.width as u64 * d.height as u64;
    let data = scans.data_bytes;
    if floor == 0 || (data as u128) * 1_000_000 >= px as u128 * floor as u128 {
        return Ok(());
    }
    let mpx = px as f64 / 1e6;
    Err(ApiError::unprocessable(
        "implausible_size",
        format!(
            "{what} declares {}x{} ({mpx:.1} Mpx) but only {data} of its {len} bytes are compressed image data, {:.0} bytes per megapixel (the rest is headers, comments and metadata); a JPEG photo takes at least {floor} (--min-jpeg-bytes-per-mpx): the file is truncated or its header is forged",
            d.width,
            d.height,
            data as f64 / mpx
        ),
    ))
}

/// A chunk name as png's `Debug` writes it (`char::escape_debug` of each byte taken as
/// Latin-1): letters and digits kept, every other byte as `\xNN`.
fn chunk_name(escaped: &str) -> String {
    let mut out = String::new();
    let mut it = escaped.chars().peekable();
    while let Some(c) = it.next() {
        let byte = if c == '\\' {
            match it.next() {
                Some('u') => {
                    let hex: String = it.by_ref().skip(1).take_while(|&h| h != '}').collect();
                    u32::from_str_radix(&hex, 16).unwrap_or(0x3F)
                }
                Some('n') => 0x0A,
                Some('r') => 0x0D,
                Some('t') => 0x09,
                Some('0') => 0,
                Some(other) => other as u32,
                None => 0x5C,
            }
        } else {
            c as u32
        };
        match char::from_u32(byte) {
            Some(ch) if ch.is_ascii_alphanumeric() => out.push(ch),
            _ => out.push_str(&format!("\\x{:02X}", byte & 0xFF)),
        }
    }
    out
}

/// A decoder's error text in the user's terms: the decoder's prefix dropped, known phrases
/// reworded, debug renderings of chunk types (`ChunkType { type: ABCD, … }`) reduced to the
/// chunk's name (non-alphanumeric bytes as `\xNN`), quotes around debug strings dropped, and
/// the result capped with [`echo`].
pub fn reason(raw: &str) -> String {
    let mut s = raw.trim().to_string();
    for prefix in ["Format error decoding Png:", "Format error decoding Jpeg:", "Format error:"] {
        if let Some(rest) = s.strip_prefix(prefix) {
            s = rest.trim().to_string();
        }
    }
    // fdeflate's error variant follows as a debug name.
    if s.starts_with("Corrupt deflate stream") {
        return if s.contains("InsufficientInput") {
            "its compressed pixel data ends early (the file is truncated)".into()
        } else {
            "its compressed pixel data is corrupt".into()
        };
    }
    // `ChunkType { type: X, critical: .., safecopy: .. }` → `chunk 'X'`.
    const OPEN: &str = "ChunkType { type: ";
    while let Some(start) = s.find(OPEN) {
        let name_at = start + OPEN.len();
        let Some(name_end) = s[name_at..].find(", critical:").map(|e| name_at + e) else {
            break;
        };
        let end = s[name_end..].find(" }").map(|e| name_end + e + 2).unwrap_or(s.len());
        let name = chunk_name(&s[name_at..name_end]);
        s.replace_range(start..end, &format!("'{name}'"));
    }
    if s.contains("Not enough bytes") || s.contains("No more bytes") || s.contains("Exhausted data") {
        return "the file ends early (it is truncated)".into();
    }
    if s.starts_with("CRC error") {
        let name = s.split('\'').nth(1).unwrap_or("?").to_string();
        return format!("chunk '{name}' has a wrong checksum (the file is corrupt)");
    }
    const REWORDS: [(&str, &str); 7] = [
        ("IDAT or fDAT chunk does not have enough data for image", "the pixel data ends early (the file is truncated)"),
        ("Unrecognized critical chunk: ", "it has an unknown critical chunk "),
        ("Unknown filter method", "a row has unknown filter method"),
        ("unexpected end of file", "the file ends early (it is truncated)"),
        ("failed to fill whole buffer", "the file ends early (it is truncated)"),
        ("Memory limit exceeded", "it needs more decoder memory than allowed"),
        ("Unsupported marker", "it uses an unsupported JPEG marker"),
    ];
    for (from, to) in REWORDS {
        if let Some(p) = s.find(from) {
            s.replace_range(p..p + from.len(), to);
        }
    }
    let s = s.trim_end_matches('.').trim_matches('"').to_string();
    if s.chars().count() > 160 {
        echo(&s)
    } else {
        s
    }
}

fn map_image_error(what: &str, fname: &str, d: &Declared, e: image::ImageError) -> ApiError {
    use image::ImageError as E;
    let (w, h) = (d.width, d.height);
    match e {
        E::Limits(_) => ApiError::too_large(
            "too_many_pixels",
            format!(
                "{what} ({w}x{h} {fname}) needs more decoder memory than allowed: the limit is 8 bytes per pixel plus 64 MiB for the image, and {} MiB for its ancillary chunks (ICC profile, text, EXIF)",
                METADATA_BUDGET >> 20
            ),
        ),
        E::Unsupported(u) => ApiError::unsupported(
            "unsupported_format",
            format!("{what} uses a {fname} feature this server cannot decode: {}", reason(&u.to_string())),
        ),
        E::Decoding(x) => ApiError::unprocessable(
            "bad_image",
            format!("{what} is not a valid {fname}: {}", reason(&x.to_string())),
        ),
        E::IoError(io) => ApiError::unprocessable(
            "bad_image",
            format!("{what} is a truncated or corrupt {fname}: {}", reason(&io.to_string())),
        ),
        other => ApiError::unprocessable(
            "bad_image",
            format!("{what} could not be decoded as {fname}: {}", reason(&other.to_string())),
        ),
    }
}

/// The photo as RGB (alpha dropped, 16-bit reduced to 8-bit, grayscale expanded).
pub fn photo(bytes: &[u8], limits: DecodeLimits) -> Result<RgbImage, ApiError> {
    let img = decode("image", bytes, limits, true)?;
    let rgb = img.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    RgbImage::from_raw(w, h, rgb.into_raw()).map_err(|e| ApiError::unprocessable("bad_image", e.to_string()))
}

fn check_size(what: &str, w: usize, h: usize, want: (usize, usize)) -> Result<(), ApiError> {
    if (w, h) != want {
        return Err(ApiError::unprocessable(
            "size_mismatch",
            format!(
                "{what} is {w}x{h} but the image is {}x{}; it must have the image's size",
                want.0, want.1
            ),
        ));
    }
    Ok(())
}

/// A label: value 0 = not free, non-zero = free, `ignore` (if given) = not scored. The value
/// is the largest of R, G, B at the file's bit depth (grayscale: the gray value; alpha is not
/// used). Returns the label mask and the ignore mask.
pub fn label(
    bytes: &[u8],
    limits: DecodeLimits,
    size: (usize, usize),
    ignore: Option<u16>,
) -> Result<(Mask, Option<Mask>), ApiError> {
    let img = decode("label", bytes, limits, false)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    check_size("label", w, h, size)?;
    let values: Vec<u16> = match img.color().bytes_per_pixel() / img.color().channel_count().max(1) {
        1 => img
            .to_rgb8()
            .pixels()
            .map(|p| p.0.iter().copied().max().unwrap_or(0) as u16)
            .collect(),
        _ => img
            .to_rgb16()
            .pixels()
            .map(|p| p.0.iter().copied().max().unwrap_or(0))
            .collect(),
    };
    let free: Vec<bool> = values.iter().map(|&v| v != 0 && Some(v) != ignore).collect();
    let mask = Mask::from_raw(w, h, free).map_err(|e| ApiError::unprocessable("bad_label", e.to_string()))?;
    let ign = match ignore {
        Some(iv) => {
            let m: Vec<bool> = values.iter().map(|&v| v == iv).collect();
            Some(Mask::from_raw(w, h, m).map_err(|e| ApiError::unprocessable("bad_label", e.to_string()))?)
        }
        None => None,
    };
    Ok((mask, ign))
}

/// Sensor depth: a 16-bit grayscale PNG in millimetres (0 = no reading).
pub fn depth(bytes: &[u8], limits: DecodeLimits, size: (usize, usize)) -> Result<DepthMap, ApiError> {
    let img = decode("depth", bytes, limits, false)?;
    // The rule `freespace label --depth-dir` applies too.
    let d = freespace_labeller::policy::sensor_depth(img)
        .map_err(|e| ApiError::unprocessable("bad_depth", e.to_string()))?;
    check_size("depth", d.width(), d.height(), size)?;
    Ok(d)
}

fn png(w: usize, h: usize, data: &[u8], color: ExtendedColorType) -> Result<Vec<u8>, ApiError> {
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(data, w as u32, h as u32, color)
        .map_err(|e| ApiError::internal(format!("PNG encoding failed: {e}")))?;
    Ok(out)
}

/// The mask as an 8-bit grayscale PNG, 255 = free, 0 = not free.
pub fn mask_png(m: &Mask) -> Result<Vec<u8>, ApiError> {
    let data: Vec<u8> = m.as_slice().iter().map(|&b| if b { 255 } else { 0 }).collect();
    png(m.width(), m.height(), &data, ExtendedColorType::L8)
}

/// Depth as a 16-bit grayscale PNG plus how to read it back.
#[derive(Debug, Clone)]
pub struct DepthPng {
    /// PNG bytes.
    pub png: Vec<u8>,
    /// `mm` (metric: value = millimetres) or `normalised` (relative: 1..65535 spans
    /// `min..max` linearly).
    pub unit: &'static str,
    /// Smallest valid depth (metres, or relative units).
    pub min: f32,
    /// Largest valid depth.
    pub max: f32,
}

/// Encodes depth: metric in millimetres, relative normalised to 1..65535; 0 = no value.
pub fn depth_png(d: &DepthMap) -> Result<DepthPng, ApiError> {
    let valid = || d.as_slice().iter().copied().filter(|v| DepthMap::is_valid(*v));
    let (lo, hi) = valid().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 0.0) };
    let (unit, vals): (&'static str, Vec<u16>) = match d.scale() {
        DepthScale::Metric => (
            "mm",
            d.as_slice()
                .iter()
                .map(|&v| {
                    if DepthMap::is_valid(v) {
                        (v * 1000.0).round().clamp(1.0, 65535.0) as u16
                    } else {
                        0
                    }
                })
                .collect(),
        ),
        DepthScale::Relative => {
            let span = (hi - lo).max(f32::EPSILON);
            (
                "normalised",
                d.as_slice()
                    .iter()
                    .map(|&v| {
                        if DepthMap::is_valid(v) {
                            (1.0 + (v - lo) / span * 65534.0).round().clamp(1.0, 65535.0) as u16
                        } else {
                            0
                        }
                    })
                    .collect(),
            )
        }
    };
    // `write_image` takes native-endian 16-bit samples.
    let native: Vec<u8> = vals.iter().flat_map(|v| v.to_ne_bytes()).collect();
    Ok(DepthPng {
        png: png(d.width(), d.height(), &native, ExtendedColorType::L16)?,
        unit,
        min: lo,
        max: hi,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reasons_drop_decoder_internals() {
        let cases = [
            (
                "Format error decoding Png: Unrecognized critical chunk: ChunkType { type: ABCD, critical: true, private: false, reserved: false, safecopy: false }",
                "it has an unknown critical chunk 'ABCD'",
            ),
            (
                "Format error decoding Png: ChunkType { type: \u{ab}\u{ab}\u{ab}\u{ab}, critical: false, private: false, reserved: true, safecopy: true } chunk appeared before IHDR chunk",
                "'\\xAB\\xAB\\xAB\\xAB' chunk appeared before IHDR chunk",
            ),
            (
                "Format error decoding Png: Unrecognized critical chunk: ChunkType { type: IDA\\u{8c}, critical: true, private: false, reserved: false, safecopy: false }",
                "it has an unknown critical chunk 'IDA\\x8C'",
            ),
            (
                "Format error decoding Png: CRC error: expected 0x1 have 0x2 while decoding ChunkType { type: IDAT, critical: true, private: false, reserved: false, safecopy: false } chunk.",
                "chunk 'IDAT' has a wrong checksum (the file is corrupt)",
            ),
            ("Format error decoding Png: Corrupt deflate stream. InsufficientInput", "its compressed pixel data ends early (the file is truncated)"),
            ("\"Encountered Huffman table with excessive length in DHT\"", "Encountered Huffman table with excessive length in DHT"),
            ("I/O errors Not enough bytes, expected 2 but found 0", "the file ends early (it is truncated)"),
        ];
        for (raw, want) in cases {
            assert_eq!(reason(raw), want, "{raw}");
        }
        assert!(reason(&"x".repeat(1000)).ends_with("…(1000 bytes)"));
    }

    #[test]
    fn declared_sizes_are_read_from_the_headers() {
        let mut png = b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR".to_vec();
        png.extend_from_slice(&640u32.to_be_bytes());
        png.extend_from_slice(&480u32.to_be_bytes());
        png.extend_from_slice(&[16, 2, 0, 0, 0, 0, 0, 0, 0]);
        let d = declared(Format::Png, &png).expect("png");
        assert_eq!((d.width, d.height, d.bits_per_pixel), (640, 480, 48));
        assert!(declared(Format::Png, &png[..20]).is_err());
        png[25] = 5;
        assert!(declared(Format::Png, &png).unwrap_err().contains("colour type 5"));
        // SOI, an APP0 of 4 bytes, fill bytes, SOF2 (progressive) 3 components 1920×1080.
        let jpg = [
            0xFF, 0xD8, 0xFF, 0xE0, 0, 4, 1, 2, 0xFF, 0xFF, 0xC2, 0, 17, 8, 0x04, 0x38, 0x07, 0x80, 3,
        ];
        let d = declared(Format::Jpeg, &jpg).expect("jpeg");
        assert_eq!((d.width, d.height, d.bits_per_pixel), (1920, 1080, 24));
        assert!(declared(Format::Jpeg, &jpg[..12]).unwrap_err().contains("cut off"));
        assert!(declared(Format::Jpeg, &[0xFF, 0xD8, 0xFF, 0xDA, 0, 2]).unwrap_err().contains("before any frame header"));
    }

    #[test]
    fn scans_are_measured_without_headers_restarts_or_thumbnails() {
        // SOI; an APP1 holding a whole thumbnail (its SOS must not count); fill bytes; SOS with
        // 3 data bytes, a stuffed FF 00, a restart marker, 2 more bytes; a second scan of 1
        // byte; EOI.
        let mut b = vec![0xFF, 0xD8, 0xFF, 0xE1, 0, 12, 0xFF, 0xD8, 0xFF, 0xDA, 0, 2, 9, 9, 0xFF, 0xD9];
        b.extend_from_slice(&[0xFF, 0xFF, 0xDA, 0, 3, 1, 5, 6, 7, 0xFF, 0x00, 0xFF, 0xD3, 8, 9]);
        b.extend_from_slice(&[0xFF, 0xC4, 0, 2, 0xFF, 0xDA, 0, 2, 4, 0xFF, 0xD9]);
        assert_eq!(
            jpeg_scans(&b),
            JpegScans {
                scans: 2,
                data_bytes: 3 + 2 + 2 + 1,
                complete: true
            }
        );
        // Cut inside the scan: incomplete; no scan at all: nothing counted.
        assert!(!jpeg_scans(&b[..b.len() - 2]).complete);
        assert_eq!(jpeg_scans(&b[..16]), JpegScans::default());
        // Junk between segments is skipped, not counted.
        let junk = [0xFF, 0xD8, 1, 2, 3, 0xFF, 0xDA, 0, 2, 7, 0xFF, 0xD9];
        assert_eq!(jpeg_scans(&junk).data_bytes, 1);
    }

    #[test]
    fn the_size_checks_follow_their_rules() {
        let l = DecodeLimits {
            max_pixels: 40_000_000,
            min_jpeg_bytes_per_mpx: 8000,
        };
        let jpeg = |w, h| Declared {
            format: Format::Jpeg,
            width: w,
            height: h,
            bits_per_pixel: 24,
        };
        // 6000×6000 = 36 Mpx needs 288 000 bytes; labels are exempt.
        assert_eq!(check_declared("image", &jpeg(6000, 6000), 287_999, l, true).unwrap_err().code, "implausible_size");
        assert!(check_declared("image", &jpeg(6000, 6000), 288_000, l, true).is_ok());
        assert!(check_declared("label", &jpeg(6000, 6000), 1000, l, false).is_ok());
        assert!(check_declared("image", &jpeg(6000, 6000), 1000, DecodeLimits { min_jpeg_bytes_per_mpx: 0, ..l }, true).is_ok());
        // PNG: 8-bit gray 1000×1000 holds 1001 × 1000 raw bytes: at least 970 file bytes.
        let png = Declared {
            format: Format::Png,
            width: 1000,
            height: 1000,
            bits_per_pixel: 8,
        };
        assert!(check_declared("label", &png, 970, l, false).is_ok());
        assert_eq!(check_declared("label", &png, 969, l, false).unwrap_err().code, "implausible_size");
        assert_eq!(check_declared("image", &jpeg(8000, 6000), 10 << 20, l, true).unwrap_err().code, "too_many_pixels");
        assert_eq!(check_declared("image", &jpeg(0, 6000), 10, l, true).unwrap_err().code, "zero_size");
    }
}
