//! The two ROS 2 messages the daemon reads, decoded from CDR (what `rmw_zenoh` puts on zenoh):
//! `sensor_msgs/msg/Image` and `geometry_msgs/msg/PoseStamped`. No ROS installation needed.
//!
//! Hand-written: two fixed message layouts do not justify a serialisation framework, and every
//! length read here is checked against the buffer before use (a malformed message is an
//! error, never a panic or a huge allocation).
//!
//! CDR (XCDR1, as Fast-CDR writes it): a 4-byte encapsulation header (`00 01` little endian,
//! `00 00` big endian, then 2 option bytes), then the fields, each aligned to its own size
//! counted from the end of the header; strings are a `u32` length including the NUL, the bytes
//! and the NUL; sequences a `u32` count and the elements.

use crate::perception::frame::{self, FrameError, Rgb};

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum CdrError {
    #[error("{0}")]
    Malformed(String),
    #[error("encapsulation {0:#06x} is not plain CDR (0x0000 or 0x0001)")]
    Encapsulation(u16),
    #[error("image encoding {0:?} is not supported (rgb8, bgr8, mono8; compressed: jpeg, png)")]
    Encoding(String),
    #[error(transparent)]
    Frame(#[from] FrameErrorEq),
}

/// [`FrameError`] by its message, so that [`CdrError`] can be compared in tests.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("{message}")]
pub struct FrameErrorEq {
    pub reason: &'static str,
    pub message: String,
}

impl From<FrameError> for CdrError {
    fn from(e: FrameError) -> Self {
        CdrError::Frame(FrameErrorEq { reason: e.reason(), message: e.to_string() })
    }
}

impl CdrError {
    /// The metrics label of this refusal.
    pub fn reason(&self) -> &'static str {
        match self {
            CdrError::Malformed(_) | CdrError::Encapsulation(_) => "malformed_cdr",
            CdrError::Encoding(_) => "unsupported_encoding",
            CdrError::Frame(f) => f.reason,
        }
    }
}

struct Reader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Result<Reader<'a>, CdrError> {
        if bytes.len() < 4 {
            return Err(CdrError::Malformed("shorter than the encapsulation header".into()));
        }
        let kind = u16::from_be_bytes([bytes[0], bytes[1]]);
        let little = match kind {
            0x0001 => true,
            0x0000 => false,
            other => return Err(CdrError::Encapsulation(other)),
        };
        Ok(Reader { body: &bytes[4..], pos: 0, little })
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], CdrError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.body.len());
        let Some(end) = end else {
            return Err(CdrError::Malformed(format!("{what}: {n} bytes past the end at offset {}", self.pos)));
        };
        let s = &self.body[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn align(&mut self, n: usize) -> Result<(), CdrError> {
        let pad = (n - self.pos % n) % n;
        self.take(pad, "padding").map(|_| ())
    }

    fn u8(&mut self, what: &str) -> Result<u8, CdrError> {
        Ok(self.take(1, what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32, CdrError> {
        self.align(4)?;
        let b: [u8; 4] = self.take(4, what)?.try_into().map_err(|_| CdrError::Malformed(what.into()))?;
        Ok(if self.little { u32::from_le_bytes(b) } else { u32::from_be_bytes(b) })
    }

    fn f64(&mut self, what: &str) -> Result<f64, CdrError> {
        self.align(8)?;
        let b: [u8; 8] = self.take(8, what)?.try_into().map_err(|_| CdrError::Malformed(what.into()))?;
        Ok(if self.little { f64::from_le_bytes(b) } else { f64::from_be_bytes(b) })
    }

    fn string(&mut self, what: &str) -> Result<String, CdrError> {
        let n = self.u32(what)? as usize;
        let bytes = self.take(n, what)?;
        // The length counts the terminating NUL; an empty string is length 1 (some writers 0).
        let text = match bytes.split_last() {
            Some((0, rest)) => rest,
            Some(_) => return Err(CdrError::Malformed(format!("{what}: not NUL-terminated"))),
            None => bytes,
        };
        String::from_utf8(text.to_vec()).map_err(|_| CdrError::Malformed(format!("{what}: not UTF-8")))
    }

    fn bytes(&mut self, what: &str) -> Result<&'a [u8], CdrError> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }
}

/// `std_msgs/Header`: the stamp in nanoseconds and the frame id.
fn header(r: &mut Reader<'_>) -> Result<(i64, String), CdrError> {
    let sec = r.u32("header.stamp.sec")? as i32;
    let nanosec = r.u32("header.stamp.nanosec")?;
    let frame_id = r.string("header.frame_id")?;
    Ok((i64::from(sec) * 1_000_000_000 + i64::from(nanosec), frame_id))
}

/// A decoded `sensor_msgs/Image`, converted to RGB.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub encoding: String,
    pub rgb: Rgb,
}

/// Decode a `sensor_msgs/msg/Image` in CDR; `rgb8`, `bgr8` and `mono8` become RGB.
pub fn decode_image(bytes: &[u8]) -> Result<Image, CdrError> {
    let mut r = Reader::new(bytes)?;
    let (stamp_ns, frame_id) = header(&mut r)?;
    let height = r.u32("height")? as usize;
    let width = r.u32("width")? as usize;
    let encoding = r.string("encoding")?;
    let _is_bigendian = r.u8("is_bigendian")?;
    let step = r.u32("step")? as usize;
    let data = r.bytes("data")?;
    let channels = match encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "mono8" => 1,
        _ => return Err(CdrError::Encoding(encoding)),
    };
    frame::check_size(width, height)?;
    let row = width * channels;
    if step < row {
        return Err(CdrError::Malformed(format!("step {step} is less than width x channels = {row}")));
    }
    // The last row may stop at `row` bytes.
    let want = step * (height - 1) + row;
    if data.len() < want {
        return Err(FrameError::Short { width, height, encoding: "sensor_msgs/Image", got: data.len(), want }.into());
    }
    let mut rgb = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        let line = &data[y * step..y * step + row];
        match encoding.as_str() {
            "rgb8" => rgb.extend_from_slice(line),
            "bgr8" => line.chunks_exact(3).for_each(|p| rgb.extend([p[2], p[1], p[0]])),
            _ => line.iter().for_each(|&v| rgb.extend([v, v, v])),
        }
    }
    Ok(Image { stamp_ns, frame_id, encoding, rgb: Rgb::new(width, height, rgb)? })
}

/// A planar pose from a `geometry_msgs/msg/PoseStamped` in CDR: x, y and the yaw.
/// A `sensor_msgs/msg/CompressedImage`: its stamp, frame and format, and the still-encoded
/// bytes (the perception thread decodes them, timed as its decode stage).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CompressedImage {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub format: String,
    pub data: Vec<u8>,
}

/// Decode a `sensor_msgs/msg/CompressedImage` (header, format, data). Only jpeg and png are
/// taken: image_transport writes `jpeg` or `png`, or `<encoding>; jpeg compressed <encoding>`
/// (`compressed_image_transport`); depth (`compressedDepth`) and video codecs are refused as
/// unsupported.
pub fn decode_compressed_image(bytes: &[u8]) -> Result<CompressedImage, CdrError> {
    let mut r = Reader::new(bytes)?;
    let (stamp_ns, frame_id) = header(&mut r)?;
    let format = r.string("format")?;
    let data = r.bytes("data")?.to_vec();
    let lower = format.to_ascii_lowercase();
    let codec = lower.rsplit(';').next().unwrap_or("").trim();
    let supported = ["jpeg", "jpg", "png"].iter().any(|c| codec == *c || codec.starts_with(&format!("{c} compressed")));
    if !supported || lower.contains("compresseddepth") {
        return Err(CdrError::Encoding(format));
    }
    if data.is_empty() {
        return Err(CdrError::Malformed("empty compressed image".into()));
    }
    Ok(CompressedImage { stamp_ns, frame_id, format, data })
}

pub fn decode_pose_stamped(bytes: &[u8]) -> Result<(f64, f64, f64), CdrError> {
    let mut r = Reader::new(bytes)?;
    header(&mut r)?;
    let (x, y, _z) = (r.f64("position.x")?, r.f64("position.y")?, r.f64("position.z")?);
    let (qx, qy, qz, qw) =
        (r.f64("orientation.x")?, r.f64("orientation.y")?, r.f64("orientation.z")?, r.f64("orientation.w")?);
    let yaw = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
    if ![x, y, yaw].iter().all(|v| v.is_finite()) {
        return Err(CdrError::Malformed("pose not finite".into()));
    }
    Ok((x, y, yaw))
}

/// The `rmw_zenoh` key of a ROS 2 topic: `<domain>/<topic without its leading slash>/<type>/*`
/// (the last chunk is the type hash, `RIHS01_...`, matched by the wildcard).
pub fn rmw_zenoh_key(domain: u32, topic: &str, dds_type: &str) -> String {
    format!("{domain}/{}/{dds_type}/*", topic.trim_matches('/'))
}

/// The DDS type names of the messages read here.
pub const IMAGE_TYPE: &str = "sensor_msgs::msg::dds_::Image_";
pub const COMPRESSED_IMAGE_TYPE: &str = "sensor_msgs::msg::dds_::CompressedImage_";
pub const POSE_STAMPED_TYPE: &str = "geometry_msgs::msg::dds_::PoseStamped_";

/// A CDR (XCDR1) writer aligned like Fast-CDR: what the tests feed the readers above, and what
/// the daemon's ROS 2 output (`crate::output::ros2`) publishes.
#[derive(Debug)]
pub struct Writer {
    pub buf: Vec<u8>,
    little: bool,
}

impl Writer {
    pub fn new(little: bool) -> Writer {
        Writer { buf: vec![0, u8::from(little), 0, 0], little }
    }
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend(if self.little { v.to_le_bytes() } else { v.to_be_bytes() });
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend(if self.little { v.to_le_bytes() } else { v.to_be_bytes() });
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend(b);
    }
    /// An `i32`.
    pub fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }
    /// The finished message.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// `sensor_msgs/Image` bytes, field by field, as a ROS 2 publisher writes them.
    pub(crate) fn image_msg(little: bool, w: u32, h: u32, encoding: &str, step: u32, data: &[u8]) -> Vec<u8> {
        let mut m = Writer::new(little);
        m.u32(1_765_000_000); // stamp.sec
        m.u32(500); // stamp.nanosec
        m.string("camera_optical"); // 14 + 1 bytes: the next u32 needs padding
        m.u32(h);
        m.u32(w);
        m.string(encoding);
        m.u8(0);
        m.u32(step);
        m.bytes(data);
        m.buf
    }

    fn compressed_msg(format: &str, data: &[u8]) -> Vec<u8> {
        let mut m = Writer::new(true);
        m.u32(1_765_000_000);
        m.u32(7);
        m.string("cam");
        m.string(format);
        m.bytes(data);
        m.buf
    }

    #[test]
    fn compressed_images_keep_their_bytes_and_odd_formats_are_refused() {
        for format in ["jpeg", "png", "rgb8; jpeg compressed bgr8", "bgr8; png compressed bgr8", "JPEG"] {
            let c = decode_compressed_image(&compressed_msg(format, b"\xff\xd8 bytes")).unwrap();
            assert_eq!(
                (c.stamp_ns, c.frame_id.as_str(), c.format.as_str()),
                (1_765_000_000_000_000_007, "cam", format)
            );
            assert_eq!(c.data, b"\xff\xd8 bytes");
        }
        for format in ["theora", "h264", "16UC1; compressedDepth png", "", "tiff"] {
            let e = decode_compressed_image(&compressed_msg(format, b"x")).unwrap_err();
            assert_eq!(e.reason(), "unsupported_encoding", "{format:?}: {e}");
        }
        assert_eq!(decode_compressed_image(&compressed_msg("jpeg", b"")).unwrap_err().reason(), "malformed_cdr");
        let mut cut = compressed_msg("jpeg", &[1; 64]);
        cut.truncate(cut.len() - 10);
        assert_eq!(decode_compressed_image(&cut).unwrap_err().reason(), "malformed_cdr");
    }

    #[test]
    fn rgb8_bgr8_and_mono8_images_decode_to_rgb() {
        for little in [true, false] {
            let rgb = image_msg(little, 2, 2, "rgb8", 6, &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
            let img = decode_image(&rgb).unwrap();
            assert_eq!(
                (img.stamp_ns, img.frame_id.as_str(), img.encoding.as_str()),
                (1_765_000_000_000_000_500, "camera_optical", "rgb8")
            );
            assert_eq!((img.rgb.width, img.rgb.height), (2, 2));
            assert_eq!(img.rgb.data, vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        }
        // Rows padded to 8 bytes (step > width x 3): padding skipped.
        let bgr = image_msg(true, 2, 2, "bgr8", 8, &[1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12]);
        assert_eq!(decode_image(&bgr).unwrap().rgb.data, vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        let mono = image_msg(true, 3, 1, "mono8", 3, &[10, 20, 30]);
        assert_eq!(decode_image(&mono).unwrap().rgb.data, vec![10, 10, 10, 20, 20, 20, 30, 30, 30]);
    }

    #[test]
    fn other_encodings_and_malformed_messages_are_refused_with_a_reason() {
        let yuv = image_msg(true, 2, 2, "yuv422", 4, &[0; 8]);
        assert_eq!(decode_image(&yuv).unwrap_err().reason(), "unsupported_encoding");
        let short = image_msg(true, 4, 4, "rgb8", 12, &[0; 40]);
        assert_eq!(decode_image(&short).unwrap_err().reason(), "short_data");
        let bad_step = image_msg(true, 4, 1, "rgb8", 3, &[0; 12]);
        assert_eq!(decode_image(&bad_step).unwrap_err().reason(), "malformed_cdr");
        let huge = image_msg(true, 100_000, 1, "rgb8", 300_000, &[]);
        assert_eq!(decode_image(&huge).unwrap_err().reason(), "bad_size");
        let good = image_msg(true, 2, 2, "rgb8", 6, &[0; 12]);
        for cut in [0, 3, 10, 30, good.len() - 1] {
            assert_eq!(decode_image(&good[..cut]).unwrap_err().reason(), "malformed_cdr", "cut at {cut}");
        }
        let mut xcdr2 = good.clone();
        xcdr2[1] = 0x07;
        assert_eq!(decode_image(&xcdr2).unwrap_err(), CdrError::Encapsulation(7));
        // A data length of 4 GB in a short message: an error, no allocation.
        let mut lie = image_msg(true, 2, 2, "rgb8", 6, &[]);
        let n = lie.len();
        lie[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(decode_image(&lie).unwrap_err().reason(), "malformed_cdr");
    }

    #[test]
    fn a_pose_stamped_gives_position_and_yaw() {
        let mut m = Writer::new(true);
        m.u32(1);
        m.u32(2);
        m.string("map");
        for v in [3.0, -4.0, 0.0] {
            m.f64(v);
        }
        // A quarter turn about z.
        let h = std::f64::consts::FRAC_PI_4;
        for v in [0.0, 0.0, h.sin(), h.cos()] {
            m.f64(v);
        }
        let (x, y, yaw) = decode_pose_stamped(&m.buf).unwrap();
        assert_eq!((x, y), (3.0, -4.0));
        assert!((yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(decode_pose_stamped(&m.buf[..20]).is_err());
    }

    #[test]
    fn keys_follow_rmw_zenoh() {
        assert_eq!(
            rmw_zenoh_key(0, "/camera/image_raw", IMAGE_TYPE),
            "0/camera/image_raw/sensor_msgs::msg::dds_::Image_/*"
        );
        assert_eq!(
            rmw_zenoh_key(7, "robot1/pose", POSE_STAMPED_TYPE),
            "7/robot1/pose/geometry_msgs::msg::dds_::PoseStamped_/*"
        );
    }
}
