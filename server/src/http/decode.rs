//! Decoding uploads (photo, label, sensor depth) with limits, and encoding PNG results.

use std::io::Cursor;

use freespace_core::image::{DepthMap, DepthScale, Mask, RgbImage};
use image::codecs::png::PngEncoder;
use image::{DynamicImage, ExtendedColorType, ImageDecoder, ImageEncoder, ImageFormat, ImageReader, Limits};

use super::error::ApiError;

/// Size limits for decoded images.
#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    /// Maximum width × height of any uploaded image.
    pub max_pixels: u64,
}

fn format_name(f: ImageFormat) -> String {
    format!("{f:?}").to_uppercase()
}

/// Decodes `bytes` (JPEG or PNG) after checking the declared size against `limits`, so a
/// small file declaring huge dimensions never allocates. EXIF orientation is applied.
pub fn decode(what: &str, bytes: &[u8], limits: DecodeLimits) -> Result<DynamicImage, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::unprocessable(
            "empty_file",
            format!("field '{what}' is an empty file"),
        ));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ApiError::unprocessable("bad_image", format!("{what}: cannot read: {e}")))?;
    match reader.format() {
        Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
        Some(other) => {
            return Err(ApiError::unsupported(
                "unsupported_format",
                format!("{what} is {}; only JPEG and PNG are supported", format_name(other)),
            ))
        }
        None => {
            return Err(ApiError::unsupported(
                "unsupported_format",
                format!("{what} is not a JPEG or PNG file (unrecognised signature)"),
            ))
        }
    }
    if reader.format() == Some(ImageFormat::Jpeg) && !jpeg_complete(bytes) {
        // The JPEG decoder fills a cut-off scan with grey instead of failing.
        return Err(ApiError::unprocessable(
            "bad_image",
            format!("{what} is a truncated JPEG (no end-of-image marker after the last scan)"),
        ));
    }
    let mut decoder = reader.into_decoder().map_err(|e| map_image_error(what, e))?;
    let (w, h) = decoder.dimensions();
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
    let mut l = Limits::default();
    l.max_image_width = Some(w);
    l.max_image_height = Some(h);
    // Largest buffer: 16-bit RGBA, plus decoder scratch.
    l.max_alloc = Some(px.saturating_mul(8).saturating_add(64 << 20));
    decoder.set_limits(l).map_err(|e| map_image_error(what, e))?;
    let orientation = decoder.orientation().ok();
    let mut img = DynamicImage::from_decoder(decoder).map_err(|e| map_image_error(what, e))?;
    if let Some(o) = orientation {
        img.apply_orientation(o);
    }
    Ok(img)
}

/// Whether an end-of-image marker (`FF D9`) follows the last start-of-scan (`FF DA`): inside
/// entropy-coded data `FF` is always stuffed (`FF 00`), so a cut scan has none.
fn jpeg_complete(b: &[u8]) -> bool {
    let last_sos = b.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    match last_sos {
        Some(p) => b[p..].windows(2).any(|w| w == [0xFF, 0xD9]),
        None => false,
    }
}

fn map_image_error(what: &str, e: image::ImageError) -> ApiError {
    use image::ImageError as E;
    match e {
        E::Limits(l) => ApiError::too_large("too_many_pixels", format!("{what}: {l}")),
        E::Unsupported(u) => ApiError::unsupported("unsupported_format", format!("{what}: {u}")),
        E::Decoding(d) => ApiError::unprocessable("bad_image", format!("{what} could not be decoded: {d}")),
        E::IoError(io) => ApiError::unprocessable("bad_image", format!("{what} is truncated or corrupt: {io}")),
        other => ApiError::unprocessable("bad_image", format!("{what}: {other}")),
    }
}

/// The photo as RGB (alpha dropped, 16-bit reduced to 8-bit, grayscale expanded).
pub fn photo(bytes: &[u8], limits: DecodeLimits) -> Result<RgbImage, ApiError> {
    let img = decode("image", bytes, limits)?;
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
    let img = decode("label", bytes, limits)?;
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
    let img = decode("depth", bytes, limits)?;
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
