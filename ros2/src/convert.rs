//! Input messages → [`RgbImage`] / [`DepthMap`] (every field checked: a bad frame is an
//! [`InputError`], never a panic) and results → output messages.

use std::io::Cursor;

use freespace_core::cloud::PackedPoints;
use freespace_core::grid::GroundGrid;
use freespace_core::image::{DepthMap, DepthScale, Intrinsics, Mask, RgbImage};
use serde_bytes::ByteBuf;
use thiserror::Error;

use crate::msg::{CameraInfo, CompressedImage, Header, Image, MapMetaData, OccupancyGrid, Point, PointCloud2, PointField, Pose, Quaternion};

/// Smallest accepted image side, pixels (as the HTTP server).
pub const MIN_SIDE: usize = 16;

/// Why an input frame was rejected. [`InputError::kind`] names the warning counter.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum InputError {
    /// An encoding the node does not read.
    #[error("encoding '{0}' is not supported (images: rgb8, bgr8, rgba8, bgra8, mono8; depth: 16UC1/mono16 in mm, 32FC1 in m)")]
    Encoding(String),
    /// `step` or `data` disagree with the size and encoding.
    #[error("{0}")]
    Layout(String),
    /// Zero, below the minimum, or above the pixel cap.
    #[error("{0}")]
    Size(String),
    /// A CompressedImage that does not decode.
    #[error("compressed image ({format}) does not decode: {detail}")]
    Compressed {
        /// The message's `format`.
        format: String,
        /// The decoder's error.
        detail: String,
    },
    /// Depth whose size differs from the image's.
    #[error("depth is {dw}x{dh} but the image is {iw}x{ih}; publish depth registered to the colour camera")]
    DepthSize {
        /// Depth width.
        dw: usize,
        /// Depth height.
        dh: usize,
        /// Image width.
        iw: usize,
        /// Image height.
        ih: usize,
    },
}

impl InputError {
    /// The counter this error increments.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Encoding(_) => "bad_encoding",
            Self::Layout(_) => "bad_layout",
            Self::Size(_) => "bad_size",
            Self::Compressed { .. } => "bad_compressed",
            Self::DepthSize { .. } => "depth_size_mismatch",
        }
    }
}

/// Checks width and height against [`MIN_SIDE`] and `max_pixels`.
pub fn check_size(width: usize, height: usize, max_pixels: usize) -> Result<(), InputError> {
    if width < MIN_SIDE || height < MIN_SIDE {
        return Err(InputError::Size(format!("image is {width}x{height}; both sides must be at least {MIN_SIDE} pixels")));
    }
    match width.checked_mul(height) {
        Some(p) if p <= max_pixels => Ok(()),
        _ => Err(InputError::Size(format!("image is {width}x{height}, more than the {max_pixels}-pixel cap (--max-pixels)"))),
    }
}

/// Checks `step` and `data.len()` for `bytes_per_pixel`; returns the row length in bytes.
fn check_layout(msg: &Image, bytes_per_pixel: usize) -> Result<usize, InputError> {
    let (w, h, step) = (msg.width as usize, msg.height as usize, msg.step as usize);
    let row = w * bytes_per_pixel;
    if step < row {
        return Err(InputError::Layout(format!("step {step} is shorter than a row ({w} px × {bytes_per_pixel} B = {row} B, {})", msg.encoding)));
    }
    let want = step.checked_mul(h).ok_or_else(|| InputError::Layout("step × height overflows".into()))?;
    if msg.data.len() != want {
        return Err(InputError::Layout(format!("data has {} bytes, step × height = {step} × {h} = {want}", msg.data.len())));
    }
    Ok(row)
}

/// The rows of `msg` without padding.
fn rows(msg: &Image, row: usize) -> impl Iterator<Item = &[u8]> {
    let step = (msg.step as usize).max(1);
    msg.data.chunks_exact(step).map(move |r| &r[..row])
}

/// A `sensor_msgs/Image` (rgb8, bgr8, rgba8, bgra8, mono8/8UC1) as RGB.
pub fn image_to_rgb(msg: &Image, max_pixels: usize) -> Result<RgbImage, InputError> {
    let (w, h) = (msg.width as usize, msg.height as usize);
    check_size(w, h, max_pixels)?;
    let enc = msg.encoding.trim().to_ascii_lowercase();
    let bpp = match enc.as_str() {
        "rgb8" | "bgr8" | "8uc3" => 3,
        "rgba8" | "bgra8" | "8uc4" => 4,
        "mono8" | "8uc1" => 1,
        _ => return Err(InputError::Encoding(msg.encoding.clone())),
    };
    let row = check_layout(msg, bpp)?;
    let mut out = Vec::with_capacity(w * h * 3);
    for r in rows(msg, row) {
        match enc.as_str() {
            "rgb8" => out.extend_from_slice(r),
            // OpenCV's 8UC3 is BGR.
            "bgr8" | "8uc3" => r.chunks_exact(3).for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            "rgba8" => r.chunks_exact(4).for_each(|p| out.extend_from_slice(&p[..3])),
            "bgra8" | "8uc4" => r.chunks_exact(4).for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => r.iter().for_each(|&v| out.extend_from_slice(&[v, v, v])),
        }
    }
    RgbImage::from_raw(w, h, out).map_err(|e| InputError::Layout(e.to_string()))
}

/// A `sensor_msgs/CompressedImage` (JPEG or PNG, recognised by content) as RGB; the size is
/// checked before the pixels are decoded.
pub fn compressed_to_rgb(msg: &CompressedImage, max_pixels: usize) -> Result<RgbImage, InputError> {
    let bad = |detail: String| InputError::Compressed { format: msg.format.clone(), detail };
    let reader = image::ImageReader::new(Cursor::new(&msg.data[..])).with_guessed_format().map_err(|e| bad(e.to_string()))?;
    match reader.format() {
        None => return Err(bad("neither JPEG nor PNG data".into())),
        // JPEG decoders fill a truncated scan with grey instead of failing: require the
        // end-of-image marker (trailing zero padding allowed).
        Some(image::ImageFormat::Jpeg) => {
            let end = msg.data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
            if !msg.data[..end].ends_with(&[0xFF, 0xD9]) {
                return Err(bad("truncated JPEG (no end-of-image marker)".into()));
            }
        }
        Some(_) => {}
    }
    let (w, h) = reader.into_dimensions().map_err(|e| bad(e.to_string()))?;
    check_size(w as usize, h as usize, max_pixels)?;
    let mut reader = image::ImageReader::new(Cursor::new(&msg.data[..])).with_guessed_format().map_err(|e| bad(e.to_string()))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(w);
    limits.max_image_height = Some(h);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| bad(e.to_string()))?.into_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    RgbImage::from_raw(w, h, img.into_raw()).map_err(|e| bad(e.to_string()))
}

/// A depth `sensor_msgs/Image`: 16UC1 (or mono16) in millimetres, 32FC1 in metres; 0, NaN and
/// infinities are "no reading".
pub fn image_to_depth(msg: &Image, max_pixels: usize) -> Result<DepthMap, InputError> {
    let (w, h) = (msg.width as usize, msg.height as usize);
    check_size(w, h, max_pixels)?;
    let enc = msg.encoding.trim().to_ascii_lowercase();
    let big = msg.is_bigendian != 0;
    let mut out = Vec::with_capacity(w * h);
    match enc.as_str() {
        "16uc1" | "mono16" => {
            let row = check_layout(msg, 2)?;
            for r in rows(msg, row) {
                out.extend(r.chunks_exact(2).map(|b| {
                    let mm = if big { u16::from_be_bytes([b[0], b[1]]) } else { u16::from_le_bytes([b[0], b[1]]) };
                    mm as f32 * 1e-3
                }));
            }
        }
        "32fc1" => {
            let row = check_layout(msg, 4)?;
            for r in rows(msg, row) {
                out.extend(r.chunks_exact(4).map(|b| {
                    let b = [b[0], b[1], b[2], b[3]];
                    let m = if big { f32::from_be_bytes(b) } else { f32::from_le_bytes(b) };
                    if m.is_finite() && m > 0.0 { m } else { 0.0 }
                }));
            }
        }
        _ => return Err(InputError::Encoding(msg.encoding.clone())),
    }
    DepthMap::from_raw(w, h, out, DepthScale::Metric).map_err(|e| InputError::Layout(e.to_string()))
}

/// A mono8 image with the input's header.
pub fn mono8(header: &Header, width: usize, height: usize, data: Vec<u8>) -> Image {
    Image {
        header: header.clone(),
        height: height as u32,
        width: width as u32,
        encoding: "mono8".into(),
        is_bigendian: 0,
        step: width as u32,
        data: ByteBuf::from(data),
    }
}

/// The class-id mask: 0 not free, 1 free.
pub fn mask_msg(header: &Header, mask: &Mask) -> Image {
    mono8(header, mask.width(), mask.height(), mask.as_slice().iter().map(|&f| f as u8).collect())
}

/// The probability image: round(255 · P(free)).
pub fn probability_msg(header: &Header, width: usize, height: usize, p_free: &[f32]) -> Image {
    mono8(header, width, height, p_free.iter().map(|&p| unit_to_u8(p)).collect())
}

/// `round(255 · clamp(x, 0, 1))` as a byte (NaN → 0), exactly as `f32::round` rounds (half away
/// from zero) but without a libm call per pixel.
#[inline]
pub fn unit_to_u8(x: f32) -> u8 {
    let y = x.clamp(0.0, 1.0) * 255.0;
    let t = y as u32; // truncates; NaN → 0
    // `y - t` is exact for 0 ≤ y < 256, so the half-way test is too.
    (t + (y - t as f32 >= 0.5) as u32) as u8
}

/// The photo with free space tinted green (rgb8).
pub fn overlay_msg(header: &Header, rgb: &RgbImage, mask: &Mask) -> Image {
    let mut data = rgb.as_raw().to_vec();
    for (px, &free) in data.chunks_exact_mut(3).zip(mask.as_slice()) {
        if free {
            px[0] /= 2;
            px[1] = ((px[1] as u16 + 220) / 2) as u8;
            px[2] /= 2;
        }
    }
    Image {
        header: header.clone(),
        height: rgb.height() as u32,
        width: rgb.width() as u32,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: rgb.width() as u32 * 3,
        data: ByteBuf::from(data),
    }
}

/// `~/grid`: the ground grid with the input's header; `info.origin` is cell (0, 0)'s corner
/// and the ground frame's orientation, both in the input's frame (`header.frame_id`).
pub fn grid_msg(header: &Header, grid: &GroundGrid) -> OccupancyGrid {
    let o = grid.origin_in_camera();
    let q = grid.frame.quaternion();
    grid_with_origin(header, grid, [o[0] as f64, o[1] as f64, o[2] as f64], [q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64])
}

/// `~/grid_base`: a grid lying in the frame `header.frame_id` names itself (the base frame):
/// `info.origin` is cell (0, 0)'s corner in that frame, axes aligned (identity orientation).
pub fn grid_msg_in(header: &Header, grid: &GroundGrid) -> OccupancyGrid {
    grid_with_origin(header, grid, [grid.corner[0] as f64, grid.corner[1] as f64, 0.0], [0.0, 0.0, 0.0, 1.0])
}

fn grid_with_origin(header: &Header, grid: &GroundGrid, o: [f64; 3], q: [f64; 4]) -> OccupancyGrid {
    OccupancyGrid {
        header: header.clone(),
        info: MapMetaData {
            map_load_time: header.stamp,
            resolution: grid.resolution_m,
            width: grid.columns as u32,
            height: grid.rows as u32,
            origin: Pose { position: Point { x: o[0], y: o[1], z: o[2] }, orientation: Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] } },
        },
        data: grid.cells.clone(),
    }
}

/// An organized `PointCloud2` of `width × height` points (row-major `[x, y, z]`, metres): float32
/// x, y, z at offsets 0, 4, 8 (little-endian), `point_step` 12, `is_dense` false when a point is
/// NaN.
pub fn cloud_msg(header: &Header, width: usize, height: usize, points: PackedPoints) -> PointCloud2 {
    let dense = points.dense;
    let data = points.data;
    let field = |name: &str, offset: u32| PointField { name: name.into(), offset, datatype: PointField::FLOAT32, count: 1 };
    PointCloud2 {
        header: header.clone(),
        height: height as u32,
        width: width as u32,
        fields: vec![field("x", 0), field("y", 4), field("z", 8)],
        is_bigendian: false,
        point_step: PackedPoints::POINT_STEP as u32,
        row_step: (PackedPoints::POINT_STEP * width) as u32,
        data: ByteBuf::from(data),
        is_dense: dense,
    }
}

/// The intrinsics of `info` for an image of `width`×`height` (scaled when the calibration was
/// made at another resolution of the same aspect ratio). `None` for an uncalibrated or unusable
/// `k` (zero or non-finite focal lengths, a principal point outside the image) or a size that
/// does not scale.
pub fn camera_info_intrinsics(info: &CameraInfo, width: usize, height: usize) -> Option<Intrinsics> {
    let k = &info.k;
    let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
    let (cw, ch) = match (info.width as usize, info.height as usize) {
        (0, _) | (_, 0) => (width, height),
        s => s,
    };
    if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
        return None;
    }
    if cx < 0.0 || cy < 0.0 || cx > cw as f64 || cy > ch as f64 {
        return None;
    }
    let (sx, sy) = (width as f64 / cw as f64, height as f64 / ch as f64);
    if (sx / sy - 1.0).abs() > 0.01 {
        return None;
    }
    // ROS (OpenCV) puts pixel centres at integers, this crate's intrinsics at half-integers.
    Some(Intrinsics { fx_px: (fx * sx) as f32, fy_px: (fy * sy) as f32, cx_px: ((cx + 0.5) * sx) as f32, cy_px: ((cy + 0.5) * sy) as f32 })
}

/// Whether `info` has usable intrinsics at its own calibrated size (the check the node and
/// `annotate` apply to each `CameraInfo` before keeping it).
pub fn camera_info_is_usable(info: &CameraInfo) -> bool {
    camera_info_intrinsics(info, (info.width as usize).max(1), (info.height as usize).max(1)).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast rounding equals `f32::round` on every 101st float of [0, 1], the exact halves,
    /// and out-of-range and non-finite values.
    #[test]
    fn unit_to_u8_rounds_as_f32_round() {
        let slow = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
        let (lo, hi) = (0f32.to_bits(), 1f32.to_bits());
        for b in (lo..=hi).step_by(101).chain([hi]) {
            let x = f32::from_bits(b);
            assert_eq!(unit_to_u8(x), slow(x), "{x:e}");
        }
        for k in 0..255 {
            let half = (k as f32 + 0.5) / 255.0;
            for x in [half, f32::from_bits(half.to_bits() - 1), f32::from_bits(half.to_bits() + 1)] {
                assert_eq!(unit_to_u8(x), slow(x), "{x:e}");
            }
        }
        for x in [-1.0, 2.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0] {
            assert_eq!(unit_to_u8(x), slow(x), "{x}");
        }
    }

    fn img(w: u32, h: u32, enc: &str, step: u32, data: Vec<u8>) -> Image {
        Image { header: Header::default(), height: h, width: w, encoding: enc.into(), is_bigendian: 0, step, data: ByteBuf::from(data) }
    }

    #[test]
    fn encodings_and_padding() {
        // bgr8 with 2 bytes of row padding.
        let mut data = Vec::new();
        for y in 0..16u8 {
            for x in 0..16u8 {
                data.extend_from_slice(&[x, y, 7]);
            }
            data.extend_from_slice(&[0, 0]);
        }
        let rgb = image_to_rgb(&img(16, 16, "bgr8", 50, data), 1000).unwrap();
        assert_eq!(rgb.get(3, 5), [7, 5, 3]);
        let mono = image_to_rgb(&img(16, 16, "mono8", 16, (0..=255).collect()), 1000).unwrap();
        assert_eq!(mono.get(1, 1), [17, 17, 17]);
    }

    #[test]
    fn bad_frames_are_errors() {
        let k = |r: Result<RgbImage, InputError>| r.unwrap_err().kind();
        assert_eq!(k(image_to_rgb(&img(16, 16, "yuv422", 32, vec![0; 512]), 1000)), "bad_encoding");
        assert_eq!(k(image_to_rgb(&img(16, 16, "rgb8", 47, vec![0; 47 * 16]), 1000)), "bad_layout");
        assert_eq!(k(image_to_rgb(&img(16, 16, "rgb8", 48, vec![0; 100]), 1000)), "bad_layout");
        assert_eq!(k(image_to_rgb(&img(0, 0, "rgb8", 0, vec![]), 1000)), "bad_size");
        assert_eq!(k(image_to_rgb(&img(20000, 20000, "rgb8", 60000, vec![0; 10]), 40_000_000)), "bad_size");
        assert_eq!(k(image_to_rgb(&img(u32::MAX, u32::MAX, "rgb8", u32::MAX, vec![]), usize::MAX)), "bad_layout");
        let c = CompressedImage { header: Header::default(), format: "jpeg".into(), data: ByteBuf::from(vec![0xff, 0xd8, 0xff, 0xe0, 0, 16]) };
        assert_eq!(k(compressed_to_rgb(&c, 1000)), "bad_compressed");
        let mut jpeg = Vec::new();
        image::RgbImage::from_pixel(32, 32, image::Rgb([9, 99, 199])).write_to(&mut Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
        let c = CompressedImage { data: ByteBuf::from(jpeg.clone()), ..c };
        assert_eq!(compressed_to_rgb(&c, 10_000).unwrap().width(), 32);
        let c = CompressedImage { data: ByteBuf::from(jpeg[..jpeg.len() - 40].to_vec()), ..c };
        assert_eq!(k(compressed_to_rgb(&c, 10_000)), "bad_compressed");
    }

    #[test]
    fn depth_units() {
        let mm: Vec<u8> = (0..256u16).flat_map(|i| (i * 10).to_le_bytes()).collect();
        let d = image_to_depth(&img(16, 16, "16UC1", 32, mm), 1000).unwrap();
        assert!((d.get(1, 0) - 0.010).abs() < 1e-6);
        let m: Vec<u8> = (0..256).flat_map(|i| if i == 0 { f32::NAN } else { 1.5f32 }.to_le_bytes()).collect();
        let d = image_to_depth(&img(16, 16, "32FC1", 64, m), 1000).unwrap();
        assert_eq!((d.get(0, 0), d.get(2, 0)), (0.0, 1.5));
    }

    #[test]
    fn compressed_png_decodes() {
        let mut png = Vec::new();
        image::RgbImage::from_pixel(20, 18, image::Rgb([1, 2, 3])).write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let c = CompressedImage { header: Header::default(), format: "png".into(), data: ByteBuf::from(png.clone()) };
        let rgb = compressed_to_rgb(&c, 1000).unwrap();
        assert_eq!((rgb.width(), rgb.height(), rgb.get(4, 4)), (20, 18, [1, 2, 3]));
        let c = CompressedImage { data: ByteBuf::from(png[..png.len() / 2].to_vec()), ..c };
        assert_eq!(compressed_to_rgb(&c, 1000).unwrap_err().kind(), "bad_compressed");
        let c = CompressedImage { data: ByteBuf::from(png), ..c };
        assert_eq!(compressed_to_rgb(&c, 100).unwrap_err().kind(), "bad_size");
    }

    #[test]
    fn camera_info_intrinsics_are_checked_and_scaled() {
        let mut info = CameraInfo { width: 640, height: 480, ..Default::default() };
        info.k = [500.0, 0.0, 319.5, 0.0, 500.0, 239.5, 0.0, 0.0, 1.0];
        let k = camera_info_intrinsics(&info, 640, 480).unwrap();
        assert_eq!((k.fx_px, k.cx_px, k.cy_px), (500.0, 320.0, 240.0));
        let half = camera_info_intrinsics(&info, 320, 240).unwrap();
        assert_eq!((half.fx_px, half.fy_px, half.cx_px, half.cy_px), (250.0, 250.0, 160.0, 120.0));
        assert!(camera_info_intrinsics(&info, 640, 240).is_none(), "another aspect ratio");
        info.k[0] = 0.0;
        assert!(camera_info_intrinsics(&info, 640, 480).is_none(), "uncalibrated");
        info.k[0] = f64::NAN;
        assert!(camera_info_intrinsics(&info, 640, 480).is_none());
        info.k[0] = 500.0;
        info.k[2] = 1e9;
        assert!(camera_info_intrinsics(&info, 640, 480).is_none(), "principal point outside");
    }
}
