//! Free-space probability PNGs, the soft labels `freespace label --probabilities DIR` and
//! `freespace predict --probabilities DIR` write and `train` reads back: one 16-bit grayscale
//! PNG per photo, `<stem>.png`, the photo's size, pixel value `round(p · 65535)` for the
//! free-space probability `p` in [0, 1] (0 = surely not free, 65535 = surely free).

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma};
use thiserror::Error;

/// Pixel value of probability 1 (`value = round(p · PROBABILITY_SCALE)`).
pub const PROBABILITY_SCALE: f32 = 65535.0;

/// The fix named by every read error: how such a PNG is (re)written.
const REWRITE: &str = "rewrite it with `freespace label --probabilities DIR --force` (or `freespace predict --probabilities DIR --force`) on the same photos";

/// Reading or writing a probability PNG; every message is one line naming the file and the fix.
#[derive(Debug, Error)]
pub enum ProbabilityError {
    /// The file is missing or is not a PNG that decodes.
    #[error("cannot read the probability PNG {path}: {detail}; {REWRITE}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The decoder's or the OS's message.
        detail: String,
    },
    /// A PNG of another colour type or bit depth than 16-bit grayscale.
    #[error("probability PNG {path} is {found}, expected 16-bit grayscale (value = round(p · 65535)); {REWRITE}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What it is (`8-bit grayscale`, `8-bit RGB`, ...).
        found: String,
    },
    /// A PNG of another size than its photo.
    #[error(
        "probability PNG {path} is {got_w}x{got_h} but its photo is {want_w}x{want_h}; {REWRITE}"
    )]
    Size {
        /// The file.
        path: PathBuf,
        /// Photo width.
        want_w: usize,
        /// Photo height.
        want_h: usize,
        /// PNG width.
        got_w: usize,
        /// PNG height.
        got_h: usize,
    },
    /// The probabilities do not fill a `width × height` image.
    #[error("{got} probabilities for a {width}x{height} image ({path})")]
    Length {
        /// The file that was to be written.
        path: PathBuf,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Values given.
        got: usize,
    },
    /// Writing failed.
    #[error("cannot write {path}: {detail}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS's or the encoder's message.
        detail: String,
    },
}

/// One line of an error message (decoder messages may span lines).
fn one_line(s: impl std::fmt::Display) -> String {
    s.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

/// The 16-bit value of probability `p` (clamped to [0, 1]; NaN gives 0).
pub fn encode_value(p: f32) -> u16 {
    if p.is_nan() {
        return 0;
    }
    (p.clamp(0.0, 1.0) * PROBABILITY_SCALE).round() as u16
}

/// The probability of a 16-bit value.
pub fn decode_value(v: u16) -> f32 {
    v as f32 / PROBABILITY_SCALE
}

/// Encodes a row-major `width × height` probability map as 16-bit grayscale PNG bytes.
pub fn probability_png(p: &[f32], width: usize, height: usize) -> Option<Vec<u8>> {
    if p.len() != width * height {
        return None;
    }
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(
        width as u32,
        height as u32,
        p.iter().map(|&v| encode_value(v)).collect(),
    )?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .ok()?;
    Some(bytes)
}

/// Writes `p` (row-major, `width × height`) to `path` as a probability PNG, atomically (a
/// `.part` file renamed into place), so an interrupted run never leaves a half file that a
/// resumed run would trust.
pub fn write_probability_png(
    path: &Path,
    p: &[f32],
    width: usize,
    height: usize,
) -> Result<(), ProbabilityError> {
    let bytes = probability_png(p, width, height).ok_or_else(|| ProbabilityError::Length {
        path: path.to_path_buf(),
        width,
        height,
        got: p.len(),
    })?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.part"));
    let err = |e: std::io::Error| ProbabilityError::Write {
        path: path.to_path_buf(),
        detail: one_line(e),
    };
    std::fs::write(&tmp, &bytes).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// Reads a probability PNG back as row-major probabilities in [0, 1], checking that it is
/// 16-bit grayscale and `width × height` (its photo's size).
pub fn read_probability_png(
    path: &Path,
    width: usize,
    height: usize,
) -> Result<Vec<f32>, ProbabilityError> {
    let read = |detail: String| ProbabilityError::Read {
        path: path.to_path_buf(),
        detail,
    };
    let reader = image::ImageReader::open(path).map_err(|e| read(one_line(e)))?;
    let reader = reader
        .with_guessed_format()
        .map_err(|e| read(one_line(e)))?;
    if reader.format() != Some(image::ImageFormat::Png) {
        return Err(read("not a PNG file".into()));
    }
    let img = reader.decode().map_err(|e| read(one_line(e)))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let image::DynamicImage::ImageLuma16(buf) = img else {
        return Err(ProbabilityError::Format {
            path: path.to_path_buf(),
            found: describe(img.color()),
        });
    };
    if (w, h) != (width, height) {
        return Err(ProbabilityError::Size {
            path: path.to_path_buf(),
            want_w: width,
            want_h: height,
            got_w: w,
            got_h: h,
        });
    }
    Ok(buf.into_raw().into_iter().map(decode_value).collect())
}

/// Reads the probability PNG of `photo` from `dir` (`<dir>/<photo stem>.png`), checked
/// against the photo's own size (read from its header, not decoded).
pub fn read_probability_for(dir: &Path, photo: &Path) -> Result<Vec<f32>, ProbabilityError> {
    let stem = photo
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let path = dir.join(format!("{stem}.png"));
    let (w, h) = image::image_dimensions(photo).map_err(|e| ProbabilityError::Read {
        path: photo.to_path_buf(),
        detail: format!("the photo's size cannot be read ({})", one_line(e)),
    })?;
    read_probability_png(&path, w as usize, h as usize)
}

/// `8-bit grayscale`, `16-bit RGB`, ... for error messages.
fn describe(c: image::ColorType) -> String {
    use image::ColorType::*;
    let (bits, kind) = match c {
        L8 => (8, "grayscale"),
        La8 => (8, "grayscale with alpha"),
        Rgb8 => (8, "RGB"),
        Rgba8 => (8, "RGBA"),
        L16 => (16, "grayscale"),
        La16 => (16, "grayscale with alpha"),
        Rgb16 => (16, "RGB"),
        Rgba16 => (16, "RGBA"),
        Rgb32F => (32, "float RGB"),
        Rgba32F => (32, "float RGBA"),
        _ => return format!("{c:?}"),
    };
    format!("{bits}-bit {kind}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probabilities_round_trip_within_one_step() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (37, 11);
        let p: Vec<f32> = (0..w * h)
            .map(|i| ((i * 7919) % 1000) as f32 / 999.0)
            .collect();
        let path = dir.path().join("a.png");
        write_probability_png(&path, &p, w, h).unwrap();
        assert!(!dir.path().join(".a.png.part").exists());
        let back = read_probability_png(&path, w, h).unwrap();
        assert_eq!(back.len(), p.len());
        let worst = p
            .iter()
            .zip(&back)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= 0.5 / PROBABILITY_SCALE + 1e-7, "worst {worst}");
        // The documented scale: 0 → 0, 1 → 65535, 0.5 → 32768 (round half away from zero).
        assert_eq!(
            [
                encode_value(0.0),
                encode_value(1.0),
                encode_value(0.5),
                encode_value(2.0),
                encode_value(f32::NAN)
            ],
            [0, 65535, 32768, 65535, 0]
        );
        let img = image::open(&path).unwrap();
        assert!(matches!(img, image::DynamicImage::ImageLuma16(_)));
        // By the photo: its size comes from the photo's header.
        let photo = dir.path().join("photos");
        std::fs::create_dir_all(&photo).unwrap();
        image::RgbImage::new(w as u32, h as u32)
            .save(photo.join("a.jpg"))
            .unwrap();
        assert_eq!(
            read_probability_for(dir.path(), &photo.join("a.jpg")).unwrap(),
            back
        );
    }

    #[test]
    fn wrong_size_depth_or_file_is_a_one_line_error_naming_the_file_and_the_fix() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        write_probability_png(&path, &[0.5; 12], 4, 3).unwrap();
        let e = read_probability_png(&path, 8, 6).unwrap_err();
        assert!(
            matches!(
                e,
                ProbabilityError::Size {
                    got_w: 4,
                    got_h: 3,
                    want_w: 8,
                    want_h: 6,
                    ..
                }
            ),
            "{e}"
        );
        let eight = dir.path().join("eight.png");
        image::GrayImage::new(4, 3).save(&eight).unwrap();
        let rgb = dir.path().join("rgb.png");
        image::RgbImage::new(4, 3).save(&rgb).unwrap();
        let jpg = dir.path().join("photo.jpg");
        image::RgbImage::new(4, 3).save(&jpg).unwrap();
        let broken = dir.path().join("broken.png");
        std::fs::write(&broken, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let cases = [
            (e, &path, "4x3 but its photo is 8x6"),
            (
                read_probability_png(&eight, 4, 3).unwrap_err(),
                &eight,
                "is 8-bit grayscale, expected 16-bit grayscale",
            ),
            (
                read_probability_png(&rgb, 4, 3).unwrap_err(),
                &rgb,
                "is 8-bit RGB",
            ),
            (
                read_probability_png(&jpg, 4, 3).unwrap_err(),
                &jpg,
                "not a PNG",
            ),
            (
                read_probability_png(&broken, 4, 3).unwrap_err(),
                &broken,
                "cannot read",
            ),
            (
                read_probability_png(&dir.path().join("none.png"), 4, 3).unwrap_err(),
                &dir.path().join("none.png"),
                "cannot read",
            ),
        ];
        for (e, file, what) in cases {
            let m = e.to_string();
            assert!(!m.contains('\n'), "{m}");
            assert!(
                m.contains(&file.display().to_string()) && m.contains(what),
                "{m}"
            );
            assert!(
                m.contains("freespace label --probabilities DIR --force"),
                "{m}"
            );
        }
        assert!(matches!(
            write_probability_png(&path, &[0.0; 3], 2, 2),
            Err(ProbabilityError::Length { got: 3, .. })
        ));
    }
}
