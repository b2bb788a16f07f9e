//! The JPEG floor (`--min-jpeg-bytes-per-mpx`) measured on the compressed pixel data, in-process
//! through [`decode::photo`] with the server's default limits:
//!
//! - a 6000×6000 frame header padded with 300 KB of comments and a 16-byte scan (the file's size
//!   passes the bytes-per-megapixel rule, the scan does not) is refused before decoding;
//! - JPEGs the `image` crate encodes from rendered scenes and flat images, quality 75–95, from
//!   16×16 to 1920×1080, colour and grey, all pass, with their scans' share of the floor printed.

use freespace_core::scene::{render, SceneParams};
use freespace_server::http::decode::{self, jpeg_scans, DecodeLimits};
use freespace_server::http::defaults;
use image::codecs::jpeg::JpegEncoder;
use image::{ExtendedColorType, ImageEncoder};

fn limits() -> DecodeLimits {
    DecodeLimits {
        max_pixels: defaults::MAX_PIXELS,
        min_jpeg_bytes_per_mpx: defaults::MIN_JPEG_BYTES_PER_MPX,
    }
}

fn jpeg(data: &[u8], w: u32, h: u32, color: ExtendedColorType, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(data, w, h, color)
        .expect("jpeg");
    out
}

/// A hostile JPEG: SOI, `pad` bytes of COM segments, a baseline frame header declaring
/// `w × h` (3 components), one Huffman table pair, and a scan of `scan` bytes, then EOI.
pub fn padded_jpeg(w: u16, h: u16, pad: usize, scan: usize) -> Vec<u8> {
    let mut b = vec![0xFF, 0xD8];
    let mut left = pad;
    while left > 0 {
        let n = left.min(65533);
        b.extend_from_slice(&[0xFF, 0xFE]);
        b.extend_from_slice(&((n + 2) as u16).to_be_bytes());
        b.extend(std::iter::repeat_n(b'x', n));
        left -= n;
    }
    // One quantisation table (all 1s).
    b.extend_from_slice(&[0xFF, 0xDB, 0, 67, 0]);
    b.extend(std::iter::repeat_n(1u8, 64));
    // SOF0: 8-bit, h, w, 3 components at 1×1 sampling, table 0.
    b.extend_from_slice(&[0xFF, 0xC0, 0, 17, 8]);
    b.extend_from_slice(&h.to_be_bytes());
    b.extend_from_slice(&w.to_be_bytes());
    b.extend_from_slice(&[3, 1, 0x11, 0, 2, 0x11, 0, 3, 0x11, 0]);
    // DHT: a DC and an AC table, one 1-bit code each (symbol 0).
    for class in [0x00u8, 0x10] {
        b.extend_from_slice(&[0xFF, 0xC4, 0, 20, class, 1]);
        b.extend_from_slice(&[0; 15]);
        b.push(0);
    }
    // SOS: 3 components, tables 0/0.
    b.extend_from_slice(&[0xFF, 0xDA, 0, 12, 3, 1, 0, 2, 0, 3, 0, 0, 63, 0]);
    b.extend(std::iter::repeat_n(0u8, scan));
    b.extend_from_slice(&[0xFF, 0xD9]);
    b
}

#[test]
fn a_forged_header_padded_with_comments_is_refused_from_its_scan_size() {
    let l = limits();
    let fake = padded_jpeg(6000, 6000, 300_000, 16);
    // The file passes the file-size rule (36 Mpx × 8000 bytes = 288 000 bytes)...
    assert!(fake.len() as u64 * 1_000_000 >= 36_000_000 * l.min_jpeg_bytes_per_mpx);
    let sc = jpeg_scans(&fake);
    assert_eq!((sc.scans, sc.data_bytes, sc.complete), (1, 16, true));
    // ...its scan does not.
    let e = decode::photo(&fake, l).expect_err("a 16-byte scan for 36 Mpx decoded");
    assert_eq!(e.code, "implausible_size");
    assert_eq!(e.status.as_u16(), 422);
    assert!(
        e.message.contains("6000x6000") && e.message.contains("16 of its") && e.message.contains("--min-jpeg-bytes-per-mpx"),
        "{}",
        e.message
    );
    // Without the floor the same file decodes (to grey): the rule, not the decoder, refused it.
    let small = padded_jpeg(64, 48, 300_000, 16);
    let img = decode::photo(&small, DecodeLimits { min_jpeg_bytes_per_mpx: 0, ..l }).expect("decodes without the floor");
    assert_eq!((img.width(), img.height()), (64, 48));
    // A scan with enough data is not refused by this rule.
    let enough = padded_jpeg(100, 100, 0, 200);
    assert!(decode::photo(&enough, l).is_ok());
}

#[test]
fn jpegs_encoded_from_rendered_and_flat_images_pass() {
    let l = limits();
    let mut worst = (f64::INFINITY, String::new());
    for (w, h) in [(16u32, 16u32), (64, 48), (320, 240), (640, 480), (1920, 1080)] {
        let sc = render(&SceneParams {
            width: w as usize,
            height: h as usize,
            seed: 11,
            ..Default::default()
        });
        let rgb = sc.rgb.as_raw().to_vec();
        let grey: Vec<u8> = rgb.chunks(3).map(|p| p[1]).collect();
        let flat = vec![128u8; (w * h * 3) as usize];
        let flat_grey = vec![200u8; (w * h) as usize];
        let images: [(&str, &[u8], ExtendedColorType); 4] = [
            ("scene", &rgb, ExtendedColorType::Rgb8),
            ("grey scene", &grey, ExtendedColorType::L8),
            ("flat", &flat, ExtendedColorType::Rgb8),
            ("flat grey", &flat_grey, ExtendedColorType::L8),
        ];
        for (name, data, color) in images {
            for q in [75u8, 85, 95] {
                let j = jpeg(data, w, h, color, q);
                let what = format!("{name} {w}x{h} q{q}");
                let img = decode::photo(&j, l).unwrap_or_else(|e| panic!("{what}: {}", e.message));
                assert_eq!((img.width() as u32, img.height() as u32), (w, h), "{what}");
                let per_mpx = jpeg_scans(&j).data_bytes as f64 / (w as f64 * h as f64 / 1e6);
                if per_mpx < worst.0 {
                    worst = (per_mpx, what);
                }
            }
        }
    }
    println!(
        "image-crate JPEGs, quality 75-95: at least {:.0} scan bytes per megapixel ({}); floor {}",
        worst.0,
        worst.1,
        l.min_jpeg_bytes_per_mpx
    );
}
