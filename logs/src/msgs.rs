//! Hand-written decoders for the few message types the rules need, in both
//! ROS 1 serialisation (packed little-endian, strings without terminator)
//! and ROS 2 CDR (XCDR1: 4-byte encapsulation header, little or big endian,
//! primitives aligned to their size relative to the byte after that header,
//! strings with length including a NUL terminator).
//!
//! Only the fields the positive-frame rules use are kept; the rest are
//! skipped with bounds checks, so a short or garbled message is an error
//! string, never a panic or a huge allocation.

/// How a message's bytes are serialised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// ROS 1 (rosbag, or MCAP channels with `ros1` message encoding).
    Ros1,
    /// ROS 2 CDR (MCAP channels with `cdr` message encoding).
    Cdr,
    /// Anything else (JSON, protobuf, ...): listed, never decoded.
    Other,
}

/// Decoding failure detail (becomes [`crate::LogError::Decode`]).
pub type DecodeResult<T> = std::result::Result<T, String>;

/// Byte cursor over one serialised message.
pub struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Start of the CDR payload (alignment origin); 0 for ROS 1.
    origin: usize,
    cdr: bool,
    big_endian: bool,
}

impl<'a> Cursor<'a> {
    /// Starts decoding `data` in the given encoding (reads the CDR
    /// encapsulation header when `enc` is [`Encoding::Cdr`]).
    pub fn new(data: &'a [u8], enc: Encoding) -> DecodeResult<Self> {
        match enc {
            Encoding::Other => Err("message encoding is neither ros1 nor cdr".into()),
            Encoding::Ros1 => Ok(Cursor {
                buf: data,
                pos: 0,
                origin: 0,
                cdr: false,
                big_endian: false,
            }),
            Encoding::Cdr => {
                if data.len() < 4 {
                    return Err(format!(
                        "{} bytes, shorter than the 4-byte CDR encapsulation header",
                        data.len()
                    ));
                }
                let big_endian = match (data[0], data[1]) {
                    (0x00, 0x00) => true,
                    (0x00, 0x01) => false,
                    (a, b) => {
                        return Err(format!(
                            "CDR encapsulation {a:#04x}{b:02x} not supported \
                             (only plain CDR_BE 0x0000 / CDR_LE 0x0001)"
                        ))
                    }
                };
                Ok(Cursor {
                    buf: data,
                    pos: 4,
                    origin: 4,
                    cdr: true,
                    big_endian,
                })
            }
        }
    }

    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn align(&mut self, n: usize) -> DecodeResult<()> {
        if self.cdr {
            let rel = self.pos - self.origin;
            let pad = (n - rel % n) % n;
            if pad > self.remaining() {
                return Err(self.short(pad));
            }
            self.pos += pad;
        }
        Ok(())
    }

    fn short(&self, need: usize) -> String {
        format!(
            "message ends early: need {need} bytes at offset {}, {} left",
            self.pos,
            self.remaining()
        )
    }

    fn take(&mut self, n: usize) -> DecodeResult<&'a [u8]> {
        if n > self.remaining() {
            return Err(self.short(n));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn arr<const N: usize>(&mut self) -> DecodeResult<[u8; N]> {
        self.align(N)?;
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    /// Reads a `uint8`.
    pub fn u8(&mut self) -> DecodeResult<u8> {
        Ok(self.take(1)?[0])
    }

    /// Reads a `uint32`.
    pub fn u32(&mut self) -> DecodeResult<u32> {
        let a = self.arr::<4>()?;
        Ok(if self.big_endian {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        })
    }

    /// Reads an `int32`.
    pub fn i32(&mut self) -> DecodeResult<i32> {
        Ok(self.u32()? as i32)
    }

    /// Reads a `float32`.
    pub fn f32(&mut self) -> DecodeResult<f32> {
        Ok(f32::from_bits(self.u32()?))
    }

    /// Reads a `float64`.
    pub fn f64(&mut self) -> DecodeResult<f64> {
        let a = self.arr::<8>()?;
        Ok(f64::from_bits(if self.big_endian {
            u64::from_be_bytes(a)
        } else {
            u64::from_le_bytes(a)
        }))
    }

    /// Reads a sequence length and checks that `len * elem_size` bytes can follow.
    fn seq_len(&mut self, elem_size: usize) -> DecodeResult<usize> {
        let n = self.u32()? as usize;
        let bytes = n
            .checked_mul(elem_size)
            .ok_or_else(|| format!("sequence length {n} overflows"))?;
        // Alignment padding of the first element is at most 7 bytes.
        if bytes > self.remaining() {
            return Err(format!(
                "sequence of {n} elements ({bytes} bytes) at offset {} exceeds the {} bytes left",
                self.pos,
                self.remaining()
            ));
        }
        Ok(n)
    }

    /// Reads a `string`.
    pub fn string(&mut self) -> DecodeResult<String> {
        let n = self.seq_len(1)?;
        let s = self.take(n)?;
        let s = if self.cdr {
            // CDR strings count and carry their NUL terminator.
            match s.split_last() {
                Some((0, rest)) => rest,
                _ => s,
            }
        } else {
            s
        };
        Ok(String::from_utf8_lossy(s).into_owned())
    }

    /// Reads a `uint8[]` as a borrowed slice.
    pub fn bytes(&mut self) -> DecodeResult<&'a [u8]> {
        let n = self.seq_len(1)?;
        self.take(n)
    }

    /// Reads a `float64[]`.
    pub fn f64_seq(&mut self) -> DecodeResult<Vec<f64>> {
        let n = self.seq_len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    /// Reads a `float32[]`.
    pub fn f32_seq(&mut self) -> DecodeResult<Vec<f32>> {
        let n = self.seq_len(4)?;
        (0..n).map(|_| self.f32()).collect()
    }

    /// Skips `n` `float64` values (fixed-size array).
    pub fn skip_f64(&mut self, n: usize) -> DecodeResult<()> {
        if n > 0 {
            self.align(8)?;
            self.take(n * 8)?;
        }
        Ok(())
    }

    /// Reads a `string[]`.
    pub fn string_seq(&mut self) -> DecodeResult<Vec<String>> {
        // Each string is at least its 4-byte length.
        let n = self.seq_len(4)?;
        (0..n).map(|_| self.string()).collect()
    }

    /// Reads a `std_msgs/Header` and returns its stamp in nanoseconds.
    ///
    /// ROS 1: `uint32 seq, time stamp (uint32 secs, uint32 nsecs), string frame_id`.
    /// ROS 2: `builtin_interfaces/Time stamp (int32 sec, uint32 nanosec), string frame_id`.
    pub fn header(&mut self) -> DecodeResult<i64> {
        let stamp = if self.cdr {
            let sec = self.i32()? as i64;
            let nsec = self.u32()? as i64;
            sec * 1_000_000_000 + nsec
        } else {
            let _seq = self.u32()?;
            let sec = self.u32()? as i64;
            let nsec = self.u32()? as i64;
            sec * 1_000_000_000 + nsec
        };
        let _frame_id = self.string()?;
        Ok(stamp)
    }
}

/// The message types this crate understands, by normalised name
/// (`pkg/Type`, the ROS 2 `pkg/msg/Type` form is normalised to it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum MsgKind {
    /// `sensor_msgs/JointState`
    JointState,
    /// `nav_msgs/Odometry`
    Odometry,
    /// `sensor_msgs/LaserScan`
    LaserScan,
    /// `sensor_msgs/Image`
    Image,
    /// `sensor_msgs/CompressedImage`
    CompressedImage,
    /// `sensor_msgs/CameraInfo`
    CameraInfo,
}

impl MsgKind {
    /// Recognises a ROS 1 (`sensor_msgs/Image`) or ROS 2
    /// (`sensor_msgs/msg/Image`) type name.
    pub fn from_type(name: &str) -> Option<MsgKind> {
        match normalize_type(name).as_str() {
            "sensor_msgs/JointState" => Some(MsgKind::JointState),
            "nav_msgs/Odometry" => Some(MsgKind::Odometry),
            "sensor_msgs/LaserScan" => Some(MsgKind::LaserScan),
            "sensor_msgs/Image" => Some(MsgKind::Image),
            "sensor_msgs/CompressedImage" => Some(MsgKind::CompressedImage),
            "sensor_msgs/CameraInfo" => Some(MsgKind::CameraInfo),
            _ => None,
        }
    }
}

/// `pkg/msg/Type` → `pkg/Type`; other names unchanged.
pub fn normalize_type(name: &str) -> String {
    let mut parts = name.split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(p), Some("msg"), Some(t), None) => format!("{p}/{t}"),
        _ => name.to_string(),
    }
}

/// Decoded `sensor_msgs/JointState` (what the rules need).
#[derive(Clone, Debug, PartialEq)]
pub struct JointState {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Joint names.
    pub name: Vec<String>,
    /// Joint velocities, rad/s (may be empty or shorter than `name`).
    pub velocity: Vec<f64>,
}

/// Decodes a `sensor_msgs/JointState`.
pub fn joint_state(data: &[u8], enc: Encoding) -> DecodeResult<JointState> {
    let mut c = Cursor::new(data, enc)?;
    let stamp = c.header()?;
    let name = c.string_seq()?;
    let _position = c.f64_seq()?;
    let velocity = c.f64_seq()?;
    Ok(JointState {
        stamp,
        name,
        velocity,
    })
}

/// Decoded `nav_msgs/Odometry` (stamp and the planar twist).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Odometry {
    /// Header stamp, ns.
    pub stamp: i64,
    /// `twist.twist.linear.x`, m/s.
    pub linear_x: f64,
    /// `twist.twist.angular.z`, rad/s.
    pub angular_z: f64,
}

/// Decodes a `nav_msgs/Odometry`: header, child_frame_id,
/// PoseWithCovariance (7 + 36 float64), TwistWithCovariance (6 + 36 float64).
pub fn odometry(data: &[u8], enc: Encoding) -> DecodeResult<Odometry> {
    let mut c = Cursor::new(data, enc)?;
    let stamp = c.header()?;
    let _child = c.string()?;
    c.skip_f64(7 + 36)?;
    let linear_x = c.f64()?;
    let _ly = c.f64()?;
    let _lz = c.f64()?;
    let _ax = c.f64()?;
    let _ay = c.f64()?;
    let angular_z = c.f64()?;
    c.skip_f64(36)?;
    Ok(Odometry {
        stamp,
        linear_x,
        angular_z,
    })
}

/// Decoded `sensor_msgs/LaserScan` (without intensities).
#[derive(Clone, Debug, PartialEq)]
pub struct LaserScan {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Angle of the first range, rad.
    pub angle_min: f32,
    /// Angle step between ranges, rad.
    pub angle_increment: f32,
    /// Smallest valid range, m.
    pub range_min: f32,
    /// Largest valid range, m.
    pub range_max: f32,
    /// Ranges, m.
    pub ranges: Vec<f32>,
}

impl LaserScan {
    /// Minimum valid range among beams whose angle lies in `[lo, hi]` (rad).
    ///
    /// A range is valid when finite and within `[range_min, range_max]`
    /// (REP 117: NaN is an error, ±Inf "no return"/"too close to measure"
    /// outside the sensor's range — all ignored). `None` when the sector holds
    /// no valid range, i.e. the laser sees nothing there.
    pub fn min_in_sector(&self, lo: f64, hi: f64) -> Option<f32> {
        let mut best: Option<f32> = None;
        for (i, &r) in self.ranges.iter().enumerate() {
            let a = self.angle_min as f64 + i as f64 * self.angle_increment as f64;
            // Tolerate float rounding at the sector edges.
            if a < lo - 1e-9 || a > hi + 1e-9 {
                continue;
            }
            if !r.is_finite() || r < self.range_min || r > self.range_max {
                continue;
            }
            best = Some(best.map_or(r, |b| b.min(r)));
        }
        best
    }
}

/// Decodes a `sensor_msgs/LaserScan`.
pub fn laser_scan(data: &[u8], enc: Encoding) -> DecodeResult<LaserScan> {
    let mut c = Cursor::new(data, enc)?;
    let stamp = c.header()?;
    let angle_min = c.f32()?;
    let _angle_max = c.f32()?;
    let angle_increment = c.f32()?;
    let _time_increment = c.f32()?;
    let _scan_time = c.f32()?;
    let range_min = c.f32()?;
    let range_max = c.f32()?;
    let ranges = c.f32_seq()?;
    Ok(LaserScan {
        stamp,
        angle_min,
        angle_increment,
        range_min,
        range_max,
        ranges,
    })
}

/// Decoded `sensor_msgs/Image`, pixels borrowed from the message.
#[derive(Clone, Debug, PartialEq)]
pub struct RawImage<'a> {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `mono8`, ...).
    pub encoding: String,
    /// Whether multi-byte pixel values are big-endian (depth images).
    pub is_bigendian: u8,
    /// Bytes per row (may include padding).
    pub step: u32,
    /// Pixel data.
    pub data: &'a [u8],
}

/// Decodes a `sensor_msgs/Image`.
pub fn image(data: &[u8], enc: Encoding) -> DecodeResult<RawImage<'_>> {
    let mut c = Cursor::new(data, enc)?;
    let stamp = c.header()?;
    let height = c.u32()?;
    let width = c.u32()?;
    let encoding = c.string()?;
    let is_bigendian = c.u8()?;
    let step = c.u32()?;
    let data = c.bytes()?;
    Ok(RawImage {
        stamp,
        height,
        width,
        encoding,
        is_bigendian,
        step,
        data,
    })
}

/// Decoded `sensor_msgs/CameraInfo`: the calibrated size and the intrinsic matrix (the
/// distortion, rectification and projection fields are read and checked, not kept).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraInfo {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Calibrated image rows (0: uncalibrated).
    pub height: u32,
    /// Calibrated image columns (0: uncalibrated).
    pub width: u32,
    /// Intrinsics, row-major 3×3 `[fx 0 cx; 0 fy cy; 0 0 1]` (ROS 1 `K`, ROS 2 `k`).
    pub k: [f64; 9],
}

/// Decodes a `sensor_msgs/CameraInfo` (ROS 1 and ROS 2 share the layout: header, height,
/// width, distortion_model, D[], K[9], R[9], P[12], binning_x, binning_y, roi).
pub fn camera_info(data: &[u8], enc: Encoding) -> DecodeResult<CameraInfo> {
    let mut c = Cursor::new(data, enc)?;
    let stamp = c.header()?;
    let height = c.u32()?;
    let width = c.u32()?;
    let _distortion_model = c.string()?;
    let _d = c.f64_seq()?;
    let mut k = [0.0; 9];
    for v in &mut k {
        *v = c.f64()?;
    }
    c.skip_f64(9 + 12)?;
    let _binning = (c.u32()?, c.u32()?);
    let _roi = (c.u32()?, c.u32()?, c.u32()?, c.u32()?, c.u8()?);
    Ok(CameraInfo { stamp, height, width, k })
}

/// Decoded `sensor_msgs/CompressedImage`, payload borrowed.
#[derive(Clone, Debug, PartialEq)]
pub struct CompressedImage<'a> {
    /// Header stamp, ns.
    pub stamp: i64,
    /// Format string (`jpeg`, `png`, `rgb8; jpeg compressed bgr8`, ...).
    pub format: String,
    /// Encoded image bytes.
    pub data: &'a [u8],
}

/// Decodes a `sensor_msgs/CompressedImage`.
pub fn compressed_image(data: &[u8], enc: Encoding) -> DecodeResult<CompressedImage<'_>> {
    let mut c = Cursor::new(data, enc)?;
    let stamp = c.header()?;
    let format = c.string()?;
    let data = c.bytes()?;
    Ok(CompressedImage {
        stamp,
        format,
        data,
    })
}

/// A `std_msgs/Header` as written: the two stamp words and the frame id (ROS 1's `seq` is
/// dropped). ROS 1 writes the seconds as `uint32`, ROS 2 as `int32`: the bits are kept, as a
/// byte-level ROS 1 → ROS 2 conversion does.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HeaderFields {
    /// Seconds word.
    pub sec: u32,
    /// Nanoseconds.
    pub nanosec: u32,
    /// Coordinate frame.
    pub frame_id: String,
}

/// Reads the `std_msgs/Header` that starts a message.
pub fn header_fields(data: &[u8], enc: Encoding) -> DecodeResult<HeaderFields> {
    let mut c = Cursor::new(data, enc)?;
    if !c.cdr {
        let _seq = c.u32()?;
    }
    let sec = c.u32()?;
    let nanosec = c.u32()?;
    let frame_id = c.string()?;
    Ok(HeaderFields {
        sec,
        nanosec,
        frame_id,
    })
}

/// Reads only the header stamp of any message whose first field is a
/// `std_msgs/Header` (all five supported types).
pub fn header_stamp(data: &[u8], enc: Encoding) -> DecodeResult<i64> {
    Cursor::new(data, enc)?.header()
}

/// Converts a decoded image message to an 8-bit RGB or grey image.
///
/// Supports `rgb8`, `bgr8`, `mono8` (also `8UC1`, `8UC3` read as bgr8 as
/// OpenCV does, `rgba8`/`bgra8` dropping alpha) and honours row padding
/// (`step`).
pub fn to_dynamic_image(img: &RawImage<'_>) -> DecodeResult<image::DynamicImage> {
    let (w, h) = (img.width as usize, img.height as usize);
    let (channels, order): (usize, &[usize]) = match img.encoding.as_str() {
        "rgb8" => (3, &[0, 1, 2]),
        "bgr8" | "8UC3" => (3, &[2, 1, 0]),
        "rgba8" => (4, &[0, 1, 2]),
        "bgra8" => (4, &[2, 1, 0]),
        "mono8" | "8UC1" => (1, &[0]),
        other => {
            return Err(format!(
                "image encoding {other:?} not supported (rgb8, bgr8, mono8, rgba8, bgra8)"
            ))
        }
    };
    let row = w
        .checked_mul(channels)
        .ok_or_else(|| "image width overflows".to_string())?;
    let step = img.step as usize;
    if step < row {
        return Err(format!(
            "step {step} shorter than a {w}-pixel {} row",
            img.encoding
        ));
    }
    let need = if h == 0 { 0 } else { step * (h - 1) + row };
    if img.data.len() < need {
        return Err(format!(
            "{}x{} {} image needs {need} bytes, message has {}",
            w,
            h,
            img.encoding,
            img.data.len()
        ));
    }
    if channels == 1 {
        let mut out = Vec::with_capacity(w * h);
        for y in 0..h {
            out.extend_from_slice(&img.data[y * step..y * step + w]);
        }
        image::GrayImage::from_raw(img.width, img.height, out)
            .map(image::DynamicImage::ImageLuma8)
            .ok_or_else(|| "image buffer size mismatch".into())
    } else {
        let mut out = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            let r = &img.data[y * step..y * step + row];
            for px in r.chunks_exact(channels) {
                out.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
            }
        }
        image::RgbImage::from_raw(img.width, img.height, out)
            .map(image::DynamicImage::ImageRgb8)
            .ok_or_else(|| "image buffer size mismatch".into())
    }
}

/// Decodes a `CompressedImage` payload (JPEG or PNG, detected from the
/// bytes, the `format` string is only used for the error message).
pub fn decode_compressed(img: &CompressedImage<'_>) -> DecodeResult<image::DynamicImage> {
    let fmt = image::guess_format(img.data).map_err(|e| {
        format!(
            "compressed image (format {:?}) is neither JPEG nor PNG: {e}",
            img.format
        )
    })?;
    if !matches!(fmt, image::ImageFormat::Jpeg | image::ImageFormat::Png) {
        return Err(format!(
            "compressed image format {fmt:?} not supported (JPEG, PNG)"
        ));
    }
    image::load_from_memory_with_format(img.data, fmt)
        .map_err(|e| format!("cannot decode {:?} compressed image: {e}", img.format))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cdr_le() -> Vec<u8> {
        vec![0, 1, 0, 0]
    }

    #[test]
    fn cdr_alignment_is_relative_to_payload() {
        // header: sec=1, nsec=2, frame_id "ab\0"; then float64 velocity seq.
        let mut b = cdr_le();
        b.extend(1i32.to_le_bytes());
        b.extend(2u32.to_le_bytes());
        b.extend(3u32.to_le_bytes());
        b.extend(b"ab\0");
        // name: empty seq at payload offset 15 -> pad 1
        b.push(0);
        b.extend(0u32.to_le_bytes()); // names
        b.extend(0u32.to_le_bytes()); // positions (offset 20..24)
        b.extend(1u32.to_le_bytes()); // velocity len at 24..28
        b.extend([0u8; 4]); // pad to 32
        b.extend(2.5f64.to_le_bytes());
        b.extend(0u32.to_le_bytes()); // effort
        let js = joint_state(&b, Encoding::Cdr).unwrap();
        assert_eq!(js.stamp, 1_000_000_002);
        assert_eq!(js.velocity, vec![2.5]);
    }

    #[test]
    fn camera_info_reads_k_after_the_distortion() {
        // CDR: header (sec 1, nanosec 2, frame "c\0"), 240, 320, "plumb_bob", D = [0.1; 5],
        // K, R, P, binning 0 0, roi 0 0 0 0 false.
        let mut b = cdr_le();
        b.extend(1i32.to_le_bytes());
        b.extend(2u32.to_le_bytes());
        b.extend(2u32.to_le_bytes());
        b.extend(b"c\0");
        b.extend([0, 0]); // pad to 4 (payload offset 14 -> 16)
        b.extend(240u32.to_le_bytes());
        b.extend(320u32.to_le_bytes());
        b.extend(10u32.to_le_bytes());
        b.extend(b"plumb_bob\0");
        b.extend([0, 0]); // offset 38 -> 40
        b.extend(5u32.to_le_bytes());
        b.extend([0; 4]); // offset 44 -> 48: float64 alignment
        for _ in 0..5 {
            b.extend(0.1f64.to_le_bytes());
        }
        let k: [f64; 9] = [250.0, 0.0, 159.5, 0.0, 251.0, 119.5, 0.0, 0.0, 1.0];
        for v in k.iter().chain(&[0.0f64; 21]) {
            b.extend(v.to_le_bytes());
        }
        for _ in 0..6 {
            b.extend(0u32.to_le_bytes());
        }
        b.push(0);
        let info = camera_info(&b, Encoding::Cdr).unwrap();
        assert_eq!((info.stamp, info.height, info.width, info.k), (1_000_000_002, 240, 320, k));
        assert!(camera_info(&b[..b.len() - 2], Encoding::Cdr).is_err(), "truncated roi");
        assert_eq!(MsgKind::from_type("sensor_msgs/msg/CameraInfo"), Some(MsgKind::CameraInfo));
    }

    #[test]
    fn short_messages_error() {
        assert!(joint_state(&[0, 1, 0], Encoding::Cdr).is_err());
        assert!(laser_scan(&[1, 2, 3], Encoding::Ros1).is_err());
        let mut b = vec![0u8; 12];
        b.extend(u32::MAX.to_le_bytes());
        assert!(image(&b, Encoding::Ros1).is_err());
    }

    #[test]
    fn normalises_ros2_names() {
        assert_eq!(
            MsgKind::from_type("sensor_msgs/msg/Image"),
            Some(MsgKind::Image)
        );
        assert_eq!(
            MsgKind::from_type("nav_msgs/Odometry"),
            Some(MsgKind::Odometry)
        );
        assert_eq!(MsgKind::from_type("std_msgs/String"), None);
    }

    #[test]
    fn sector_minimum_ignores_invalid() {
        let s = LaserScan {
            stamp: 0,
            angle_min: -1.0,
            angle_increment: 0.5,
            range_min: 0.1,
            range_max: 10.0,
            ranges: vec![0.2, f32::NAN, 0.05, f32::INFINITY, 3.0],
        };
        // angles -1, -0.5, 0, 0.5, 1
        assert_eq!(s.min_in_sector(-0.6, 0.6), None);
        assert_eq!(s.min_in_sector(-0.6, 1.0), Some(3.0));
        assert_eq!(s.min_in_sector(-1.0, 1.0), Some(0.2));
    }
}
