//! Image types with units: RGB8 images, depth maps in metres, binary masks, label maps and
//! pinhole intrinsics. All are row-major, `index = y * width + x`.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Errors raised when building an image type from raw parts.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ImageError {
    /// The buffer length does not match `width * height * channels`.
    #[error("buffer holds {got} values but a {width}x{height} image with {channels} channel(s) needs {expected}")]
    BufferSize {
        /// Image width in pixels.
        width: usize,
        /// Image height in pixels.
        height: usize,
        /// Values per pixel.
        channels: usize,
        /// Expected buffer length.
        expected: usize,
        /// Actual buffer length.
        got: usize,
    },
    /// Zero width or height.
    #[error("image has zero size ({width}x{height}); it needs at least one pixel")]
    Empty {
        /// Image width in pixels.
        width: usize,
        /// Image height in pixels.
        height: usize,
    },
    /// Two images that must share a size do not.
    #[error("size mismatch: {what} is {got_w}x{got_h} but the image is {want_w}x{want_h}")]
    SizeMismatch {
        /// Which input disagreed.
        what: &'static str,
        /// Expected width.
        want_w: usize,
        /// Expected height.
        want_h: usize,
        /// Actual width.
        got_w: usize,
        /// Actual height.
        got_h: usize,
    },
}

fn check_len(width: usize, height: usize, channels: usize, got: usize) -> Result<(), ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Empty { width, height });
    }
    let expected = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .unwrap_or(usize::MAX);
    if expected != got {
        return Err(ImageError::BufferSize { width, height, channels, expected, got });
    }
    Ok(())
}

/// Returns an error unless `(w, h)` equals `(want_w, want_h)`.
pub fn check_same_size(
    what: &'static str,
    want_w: usize,
    want_h: usize,
    got_w: usize,
    got_h: usize,
) -> Result<(), ImageError> {
    if want_w != got_w || want_h != got_h {
        return Err(ImageError::SizeMismatch { what, want_w, want_h, got_w, got_h });
    }
    Ok(())
}

/// An 8-bit RGB image, interleaved `[r, g, b, r, g, b, ...]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl RgbImage {
    /// Wraps an interleaved RGB buffer of `width * height * 3` bytes.
    pub fn from_raw(width: usize, height: usize, data: Vec<u8>) -> Result<Self, ImageError> {
        check_len(width, height, 3, data.len())?;
        Ok(Self { width, height, data })
    }

    /// A black image. Panics only if `width * height * 3` overflows `usize`.
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0; width * height * 3] }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Interleaved RGB bytes.
    pub fn as_raw(&self) -> &[u8] {
        &self.data
    }
    /// Mutable interleaved RGB bytes.
    pub fn as_raw_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
    /// Consumes the image, returning its bytes.
    pub fn into_raw(self) -> Vec<u8> {
        self.data
    }
    /// The pixel at `(x, y)`; panics when out of bounds (caller-controlled index).
    pub fn get(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
    /// Sets the pixel at `(x, y)`.
    pub fn put(&mut self, x: usize, y: usize, rgb: [u8; 3]) {
        let i = (y * self.width + x) * 3;
        self.data[i..i + 3].copy_from_slice(&rgb);
    }
}

/// What the values of a depth map mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DepthScale {
    /// Metric depth in metres (an RGB-D sensor, a metric estimator).
    #[default]
    Metric,
    /// Depth up to an unknown global scale (a monocular estimator). Algorithms that take depth
    /// must give the same result when every value is multiplied by one positive constant.
    Relative,
}

/// A depth map in metres (`depth_m`), `f32` per pixel. `0`, negative, NaN and infinite values
/// mean "no measurement".
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    width: usize,
    height: usize,
    data: Vec<f32>,
    scale: DepthScale,
}

impl DepthMap {
    /// Wraps a row-major buffer of `width * height` depths.
    pub fn from_raw(
        width: usize,
        height: usize,
        data: Vec<f32>,
        scale: DepthScale,
    ) -> Result<Self, ImageError> {
        check_len(width, height, 1, data.len())?;
        Ok(Self { width, height, data, scale })
    }

    /// A map filled with one value.
    pub fn filled(width: usize, height: usize, depth_m: f32, scale: DepthScale) -> Self {
        Self { width, height, data: vec![depth_m; width * height], scale }
    }

    /// Converts 16-bit millimetre sensor depth (`0` = no reading) to metres.
    pub fn from_millimetres(width: usize, height: usize, mm: &[u16]) -> Result<Self, ImageError> {
        check_len(width, height, 1, mm.len())?;
        let data = mm.iter().map(|&v| v as f32 * 1e-3).collect();
        Ok(Self { width, height, data, scale: DepthScale::Metric })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Whether the values are metric or relative.
    pub fn scale(&self) -> DepthScale {
        self.scale
    }
    /// Depth values (metres, or relative units), row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
    /// Mutable depth values.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data
    }
    /// The value at `(x, y)`.
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }
    /// True when `v` is a usable depth (finite and positive).
    #[inline]
    pub fn is_valid(v: f32) -> bool {
        v.is_finite() && v > 0.0
    }
    /// Number of valid pixels.
    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|&&v| Self::is_valid(v)).count()
    }

    /// Median of the valid depths, `None` when there are none.
    pub fn median_valid(&self) -> Option<f32> {
        let mut v: Vec<f32> = self.data.iter().copied().filter(|&d| Self::is_valid(d)).collect();
        if v.is_empty() {
            return None;
        }
        let mid = v.len() / 2;
        let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
        Some(*m)
    }

    /// A metric-looking copy: relative maps are rescaled so their valid median equals
    /// `reference_m`; metric maps are returned unchanged. This is what makes every depth-taking
    /// algorithm scale-free on monocular depth. Invalid values become `0`.
    pub fn normalised(&self, reference_m: f32) -> DepthMap {
        let mut out = self.clone();
        for v in out.data.iter_mut() {
            if !Self::is_valid(*v) {
                *v = 0.0;
            }
        }
        if self.scale == DepthScale::Relative {
            if let Some(m) = self.median_valid() {
                let s = reference_m / m;
                for v in out.data.iter_mut() {
                    *v *= s;
                }
            }
        }
        out
    }
}

/// A binary mask (`true` = free space), row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    width: usize,
    height: usize,
    data: Vec<bool>,
}

impl Mask {
    /// An all-`false` mask.
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![false; width * height] }
    }
    /// Wraps a row-major buffer.
    pub fn from_raw(width: usize, height: usize, data: Vec<bool>) -> Result<Self, ImageError> {
        check_len(width, height, 1, data.len())?;
        Ok(Self { width, height, data })
    }
    /// From 8-bit values: `0` = not free, anything else = free.
    pub fn from_u8(width: usize, height: usize, data: &[u8]) -> Result<Self, ImageError> {
        check_len(width, height, 1, data.len())?;
        Ok(Self { width, height, data: data.iter().map(|&v| v != 0).collect() })
    }
    /// 8-bit values, `0` / `255`.
    pub fn to_u8(&self) -> Vec<u8> {
        self.data.iter().map(|&b| if b { 255 } else { 0 }).collect()
    }
    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row-major values.
    pub fn as_slice(&self) -> &[bool] {
        &self.data
    }
    /// Mutable row-major values.
    pub fn as_mut_slice(&mut self) -> &mut [bool] {
        &mut self.data
    }
    /// The value at `(x, y)`.
    pub fn get(&self, x: usize, y: usize) -> bool {
        self.data[y * self.width + x]
    }
    /// Sets the value at `(x, y)`.
    pub fn set(&mut self, x: usize, y: usize, v: bool) {
        self.data[y * self.width + x] = v;
    }
    /// Number of `true` pixels.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }
    /// Fraction of `true` pixels.
    pub fn fraction(&self) -> f64 {
        self.count() as f64 / self.data.len().max(1) as f64
    }
    /// The complement.
    pub fn not(&self) -> Mask {
        Mask { width: self.width, height: self.height, data: self.data.iter().map(|b| !b).collect() }
    }
}

/// A superpixel label per pixel (`0..n`), row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelMap {
    width: usize,
    height: usize,
    data: Vec<u32>,
}

impl LabelMap {
    /// Wraps a row-major buffer of labels.
    pub fn from_raw(width: usize, height: usize, data: Vec<u32>) -> Result<Self, ImageError> {
        check_len(width, height, 1, data.len())?;
        Ok(Self { width, height, data })
    }
    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row-major labels.
    pub fn as_slice(&self) -> &[u32] {
        &self.data
    }
    /// The label at `(x, y)`.
    pub fn get(&self, x: usize, y: usize) -> u32 {
        self.data[y * self.width + x]
    }
    /// One more than the largest label (0 for an empty map).
    pub fn num_labels(&self) -> usize {
        self.data.iter().max().map_or(0, |&m| m as usize + 1)
    }
    /// True where a pixel's right or lower neighbour has another label (for drawing boundaries).
    pub fn boundaries(&self) -> Mask {
        let (w, h) = (self.width, self.height);
        let mut m = Mask::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let l = self.data[y * w + x];
                let edge = (x + 1 < w && self.data[y * w + x + 1] != l)
                    || (y + 1 < h && self.data[(y + 1) * w + x] != l);
                m.set(x, y, edge);
            }
        }
        m
    }
    /// A mask that is true on pixels whose label is selected.
    pub fn select(&self, selected: &[bool]) -> Mask {
        let data = self
            .data
            .iter()
            .map(|&l| selected.get(l as usize).copied().unwrap_or(false))
            .collect();
        Mask { width: self.width, height: self.height, data }
    }
}

/// Pinhole camera intrinsics in pixels. Pixel `(u, v)` has its centre at `(u + 0.5, v + 0.5)`
/// in the continuous image plane; `cx, cy` are continuous coordinates of the principal point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx_px: f32,
    /// Focal length along y, pixels.
    pub fy_px: f32,
    /// Principal point x, pixels.
    pub cx_px: f32,
    /// Principal point y, pixels.
    pub cy_px: f32,
}

impl Intrinsics {
    /// Horizontal field of view assumed when a camera is unknown (degrees). 60–70° covers most
    /// phone and robot cameras; 70° is what the hospital probe used.
    pub const DEFAULT_HFOV_DEG: f32 = 70.0;

    /// Square pixels, principal point at the image centre, the given horizontal field of view.
    pub fn from_hfov(width: usize, height: usize, hfov_deg: f32) -> Self {
        let f = (width as f32 / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
        Self { fx_px: f, fy_px: f, cx_px: width as f32 / 2.0, cy_px: height as f32 / 2.0 }
    }

    /// The default for an unknown camera: [`Self::DEFAULT_HFOV_DEG`].
    pub fn default_for(width: usize, height: usize) -> Self {
        Self::from_hfov(width, height, Self::DEFAULT_HFOV_DEG)
    }

    /// Kinect-class intrinsics scaled to the given size (f = 525 px at 640×480).
    pub fn kinect_like(width: usize, height: usize) -> Self {
        let s = width as f32 / 640.0;
        Self { fx_px: 525.0 * s, fy_px: 525.0 * s, cx_px: width as f32 / 2.0, cy_px: height as f32 / 2.0 }
    }

    /// The same camera at another resolution (`from` → `to`, each `(width, height)`): focal
    /// lengths and principal point scale with the image (pixel edges map to pixel edges).
    pub fn scaled(&self, from_w: usize, from_h: usize, to_w: usize, to_h: usize) -> Self {
        let sx = to_w as f32 / from_w.max(1) as f32;
        let sy = to_h as f32 / from_h.max(1) as f32;
        Self { fx_px: self.fx_px * sx, fy_px: self.fy_px * sy, cx_px: self.cx_px * sx, cy_px: self.cy_px * sy }
    }

    /// Mean focal length, pixels.
    pub fn focal_px(&self) -> f32 {
        0.5 * (self.fx_px + self.fy_px)
    }

    /// Back-projects pixel `(x, y)` (integer indices; centre convention above) at depth `z` to
    /// camera coordinates (x right, y down, z forward), metres.
    #[inline]
    pub fn back_project(&self, x: f32, y: f32, z: f32) -> [f32; 3] {
        [(x + 0.5 - self.cx_px) * z / self.fx_px, (y + 0.5 - self.cy_px) * z / self.fy_px, z]
    }

    /// Projects a camera-space point to continuous pixel indices `(x, y)` (inverse of
    /// [`Self::back_project`]); `None` behind the camera.
    #[inline]
    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32)> {
        if p[2] <= 0.0 {
            return None;
        }
        Some((p[0] * self.fx_px / p[2] + self.cx_px - 0.5, p[1] * self.fy_px / p[2] + self.cy_px - 0.5))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffer_errors_are_reported() {
        assert!(matches!(RgbImage::from_raw(2, 2, vec![0; 11]), Err(ImageError::BufferSize { .. })));
        assert!(matches!(DepthMap::from_raw(0, 2, vec![], DepthScale::Metric), Err(ImageError::Empty { .. })));
        assert!(Mask::from_u8(3, 1, &[0, 1, 255]).unwrap().count() == 2);
    }

    #[test]
    fn projection_round_trips() {
        let k = Intrinsics::default_for(640, 480);
        let p = k.back_project(100.0, 300.0, 2.5);
        let (x, y) = k.project(p).unwrap();
        assert!((x - 100.0).abs() < 1e-3 && (y - 300.0).abs() < 1e-3);
    }

    #[test]
    fn scaled_intrinsics_keep_the_rays() {
        let k = Intrinsics { fx_px: 500.0, fy_px: 510.0, cx_px: 330.0, cy_px: 250.0 };
        let s = k.scaled(640, 480, 320, 240);
        // The same ray lands on the same relative position of the image.
        let (x, y) = k.project([0.3, -0.2, 2.0]).unwrap();
        let (xs, ys) = s.project([0.3, -0.2, 2.0]).unwrap();
        assert!(((x + 0.5) / 2.0 - (xs + 0.5)).abs() < 1e-4 && ((y + 0.5) / 2.0 - (ys + 0.5)).abs() < 1e-4);
        assert_eq!(Intrinsics::from_hfov(640, 480, 70.0).scaled(640, 480, 320, 240), Intrinsics::from_hfov(320, 240, 70.0));
    }

    #[test]
    fn relative_depth_normalisation_is_scale_free() {
        let d = DepthMap::from_raw(3, 1, vec![1.0, 2.0, f32::NAN], DepthScale::Relative).unwrap();
        let mut d8 = d.clone();
        d8.as_mut_slice().iter_mut().for_each(|v| *v *= 8.0);
        assert_eq!(d.normalised(2.0).as_slice(), d8.normalised(2.0).as_slice());
        assert_eq!(d.normalised(2.0).as_slice()[2], 0.0);
    }
}
