//! The two binary layouts the onboard runtime speaks on Zenoh (both documented in
//! `docs/telemetry.md`, little-endian, 32-byte header):
//!
//! - `ANDP`, the downsampled depth and uncertainty it publishes on `<prefix>/depth`;
//! - `ANFR`, the camera frames it accepts from a simulator or a remote camera
//!   (`--camera zenoh:KEY`).
//!
//! Encoders write into caller-owned buffers so that the loop allocates nothing per frame;
//! decoders check every length and field and say what is wrong. [`decode_depth`] is also
//! the decoder of `asternav telemetry` (through `asternav._core`), so the module needs no
//! cargo feature.

use ndarray::{ArrayView2, ArrayViewMut2};

/// Bytes before the pixels in both layouts.
pub const HEADER_LEN: usize = 32;
/// Magic of a depth telemetry message.
pub const DEPTH_MAGIC: [u8; 4] = *b"ANDP";
/// Magic of a camera frame message.
pub const FRAME_MAGIC: [u8; 4] = *b"ANFR";
/// The layout version both encoders write and both decoders accept.
pub const VERSION: u16 = 1;
/// Depth flag bit: the fail-safe was active when this frame was planned.
pub const DEPTH_FLAG_FAILSAFE: u16 = 1;

/// A message that does not follow its layout.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("malformed {layout} message: {reason}")]
pub struct WireError {
    /// `ANDP` or `ANFR`.
    pub layout: &'static str,
    /// What is wrong.
    pub reason: String,
}

/// What an `ANDP` message says about its frame besides the map's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DepthMeta {
    /// Inference pixels per published pixel, along each axis.
    pub downsample: u16,
    /// [`DEPTH_FLAG_FAILSAFE`] and future bits.
    pub flags: u16,
    /// The camera frame's sequence number.
    pub sequence: u64,
    /// When the frame was captured, ns since the Unix epoch.
    pub capture_time_unix_ns: u64,
}

/// The fields of an `ANDP` header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DepthHeader {
    /// Columns of the published map.
    pub width: u16,
    /// Rows.
    pub height: u16,
    /// Downsampling, flags and the frame's stamp.
    pub meta: DepthMeta,
}

/// Pixel encodings of an `ANFR` frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum FrameEncoding {
    /// f32 linear sensor values in [0, 1] (the generator's image).
    F32 = 0,
    /// u16 linear values, 65535 = white level.
    U16 = 1,
}

/// The fields of an `ANFR` header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    /// Columns.
    pub width: u16,
    /// Rows.
    pub height: u16,
    /// How the pixels are stored.
    pub encoding: FrameEncoding,
    /// The sender's frame counter.
    pub sequence: u64,
    /// When the frame was captured, ns since the Unix epoch.
    pub capture_time_unix_ns: u64,
}

fn write_header(out: &mut Vec<u8>, magic: [u8; 4], fields: [u16; 4], sequence: u64, time_ns: u64) {
    out.clear();
    out.extend_from_slice(&magic);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(HEADER_LEN as u16).to_le_bytes());
    for field in fields {
        out.extend_from_slice(&field.to_le_bytes());
    }
    out.extend_from_slice(&sequence.to_le_bytes());
    out.extend_from_slice(&time_ns.to_le_bytes());
}

fn u16_at(bytes: &[u8], offset: usize) -> u16 {
    u16::from_le_bytes([bytes[offset], bytes[offset + 1]])
}

fn u64_at(bytes: &[u8], offset: usize) -> u64 {
    let mut word = [0; 8];
    word.copy_from_slice(&bytes[offset..offset + 8]);
    u64::from_le_bytes(word)
}

/// Checks magic, version and header length; returns the four u16 fields at 8..16.
fn read_header(bytes: &[u8], magic: [u8; 4], layout: &'static str) -> Result<[u16; 4], WireError> {
    let bad = |reason: String| WireError { layout, reason };
    if bytes.len() < HEADER_LEN {
        return Err(bad(format!(
            "payload is {} bytes, shorter than the {HEADER_LEN}-byte header",
            bytes.len()
        )));
    }
    if bytes[..4] != magic {
        return Err(bad(format!(
            "bad magic b'{}', expected b'{}'",
            bytes[..4].escape_ascii(),
            magic.escape_ascii()
        )));
    }
    let version = u16_at(bytes, 4);
    if version != VERSION {
        return Err(bad(format!(
            "unsupported version {version} (this reader knows {VERSION})"
        )));
    }
    let header_len = u16_at(bytes, 6);
    if usize::from(header_len) != HEADER_LEN {
        return Err(bad(format!(
            "header_len is {header_len}, expected {HEADER_LEN}"
        )));
    }
    Ok([
        u16_at(bytes, 8),
        u16_at(bytes, 10),
        u16_at(bytes, 12),
        u16_at(bytes, 14),
    ])
}

fn to_millimetres(metres: f32) -> u16 {
    if metres.is_finite() && metres > 0.0 {
        (metres * 1000.0).round().clamp(1.0, 65535.0) as u16
    } else {
        0
    }
}

/// Encodes depth and sigma (m, full inference resolution) downsampled by `downsample` (the
/// top-left pixel of each block, so that no invalid pixel is averaged into a valid one) as
/// an `ANDP` message in `out`. Depth 0 means no return.
pub fn encode_depth(
    meta: &DepthMeta,
    depth_m: &ArrayView2<'_, f32>,
    sigma_m: &ArrayView2<'_, f32>,
    out: &mut Vec<u8>,
) {
    let step = usize::from(meta.downsample.max(1));
    let rows = depth_m.nrows().div_ceil(step);
    let columns = depth_m.ncols().div_ceil(step);
    let (width, height) = (columns.min(65535) as u16, rows.min(65535) as u16);
    write_header(
        out,
        DEPTH_MAGIC,
        [width, height, step as u16, meta.flags],
        meta.sequence,
        meta.capture_time_unix_ns,
    );
    for map in [depth_m, sigma_m] {
        for row in map.outer_iter().step_by(step).take(usize::from(height)) {
            for &value in row.iter().step_by(step).take(usize::from(width)) {
                out.extend_from_slice(&to_millimetres(value).to_le_bytes());
            }
        }
    }
}

/// Decodes an `ANDP` message into its header and `(depth_mm, sigma_mm)`, row-major. A map
/// with no pixels, a downsampling of 0 and flag bits this version does not define are
/// errors, as a length that differs from the header's size.
pub fn decode_depth(bytes: &[u8]) -> Result<(DepthHeader, Vec<u16>, Vec<u16>), WireError> {
    let bad = |reason: String| WireError {
        layout: "ANDP",
        reason,
    };
    let [width, height, downsample, flags] = read_header(bytes, DEPTH_MAGIC, "ANDP")?;
    if width == 0 || height == 0 {
        return Err(bad(format!("empty frame ({width}x{height})")));
    }
    if downsample == 0 {
        return Err(bad("downsample is 0, must be >= 1".to_owned()));
    }
    let unknown_flags = flags & !DEPTH_FLAG_FAILSAFE;
    if unknown_flags != 0 {
        return Err(bad(format!("unknown flag bits 0x{unknown_flags:04x} set")));
    }
    let pixels = usize::from(width) * usize::from(height);
    let expected = HEADER_LEN + 4 * pixels;
    if bytes.len() != expected {
        return Err(bad(format!(
            "payload is {} bytes; a {width}x{height} frame needs {expected}",
            bytes.len()
        )));
    }
    let values: Vec<u16> = bytes[HEADER_LEN..]
        .chunks_exact(2)
        .map(|pair| u16::from_le_bytes([pair[0], pair[1]]))
        .collect();
    let (depth, sigma) = values.split_at(pixels);
    let header = DepthHeader {
        width,
        height,
        meta: DepthMeta {
            downsample,
            flags,
            sequence: u64_at(bytes, 16),
            capture_time_unix_ns: u64_at(bytes, 24),
        },
    };
    Ok((header, depth.to_vec(), sigma.to_vec()))
}

/// Encodes a frame of linear values as an `ANFR` message in `out`.
pub fn encode_frame(header: &FrameHeader, image: &ArrayView2<'_, f32>, out: &mut Vec<u8>) {
    write_header(
        out,
        FRAME_MAGIC,
        [header.width, header.height, header.encoding as u16, 0],
        header.sequence,
        header.capture_time_unix_ns,
    );
    for &value in image.iter() {
        match header.encoding {
            FrameEncoding::F32 => out.extend_from_slice(&value.to_le_bytes()),
            FrameEncoding::U16 => {
                let dn = (value.clamp(0.0, 1.0) * 65535.0).round() as u16;
                out.extend_from_slice(&dn.to_le_bytes());
            }
        }
    }
}

/// Decodes an `ANFR` message into `image`, which must have the frame's size. Non-finite
/// f32 pixels are kept as they are: the perception fail-safe judges them, not the decoder.
pub fn decode_frame_into(
    bytes: &[u8],
    image: &mut ArrayViewMut2<'_, f32>,
) -> Result<FrameHeader, WireError> {
    let bad = |reason: String| WireError {
        layout: "ANFR",
        reason,
    };
    let [width, height, encoding, _] = read_header(bytes, FRAME_MAGIC, "ANFR")?;
    let encoding = match encoding {
        0 => FrameEncoding::F32,
        1 => FrameEncoding::U16,
        other => {
            return Err(bad(format!(
                "pixel encoding {other} is unknown (0 = f32, 1 = u16)"
            )));
        }
    };
    if (usize::from(height), usize::from(width)) != image.dim() {
        return Err(bad(format!(
            "frame is {width}x{height} but the camera is {}x{} (columns x rows)",
            image.ncols(),
            image.nrows()
        )));
    }
    let bytes_per_pixel = match encoding {
        FrameEncoding::F32 => 4,
        FrameEncoding::U16 => 2,
    };
    let expected = HEADER_LEN + bytes_per_pixel * usize::from(width) * usize::from(height);
    if bytes.len() != expected {
        return Err(bad(format!(
            "payload is {} bytes; a {width}x{height} frame needs {expected}",
            bytes.len()
        )));
    }
    let pixels = bytes[HEADER_LEN..].chunks_exact(bytes_per_pixel);
    for (dst, src) in image.iter_mut().zip(pixels) {
        *dst = match encoding {
            FrameEncoding::F32 => f32::from_le_bytes([src[0], src[1], src[2], src[3]]),
            FrameEncoding::U16 => f32::from(u16::from_le_bytes([src[0], src[1]])) / 65535.0,
        };
    }
    Ok(FrameHeader {
        width,
        height,
        encoding,
        sequence: u64_at(bytes, 16),
        capture_time_unix_ns: u64_at(bytes, 24),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, array};

    #[test]
    fn depth_layout_matches_hand_packed_bytes() {
        let depth = array![[1.0_f32, 9.0, 0.5], [9.0, 9.0, 9.0], [f32::NAN, 9.0, 2.0]];
        let sigma = array![[0.01_f32, 9.0, 0.1], [9.0, 9.0, 9.0], [0.2, 9.0, 100.0]];
        let meta = DepthMeta {
            downsample: 2,
            flags: DEPTH_FLAG_FAILSAFE,
            sequence: 7,
            capture_time_unix_ns: 1_700_000_000_123_456_789,
        };
        let mut bytes = Vec::new();
        encode_depth(&meta, &depth.view(), &sigma.view(), &mut bytes);
        let mut expected = b"ANDP".to_vec();
        for v in [1_u16, 32, 2, 2, 2, 1] {
            expected.extend_from_slice(&v.to_le_bytes());
        }
        expected.extend_from_slice(&7_u64.to_le_bytes());
        expected.extend_from_slice(&1_700_000_000_123_456_789_u64.to_le_bytes());
        for mm in [1000_u16, 500, 0, 2000, 10, 100, 200, 65535] {
            expected.extend_from_slice(&mm.to_le_bytes());
        }
        assert_eq!(bytes, expected);
        let (decoded, depth_mm, sigma_mm) = decode_depth(&bytes).unwrap();
        assert_eq!((decoded.width, decoded.height), (2, 2));
        assert_eq!(decoded.meta, meta);
        assert_eq!(depth_mm, [1000, 500, 0, 2000]);
        assert_eq!(sigma_mm, [10, 100, 200, 65535]);
    }

    #[test]
    fn frames_round_trip_in_both_encodings() {
        let image = array![[0.0_f32, 0.25], [0.5, 1.0], [0.125, 0.75]];
        for encoding in [FrameEncoding::F32, FrameEncoding::U16] {
            let header = FrameHeader {
                width: 2,
                height: 3,
                encoding,
                sequence: 3,
                capture_time_unix_ns: 42,
            };
            let mut bytes = Vec::new();
            encode_frame(&header, &image.view(), &mut bytes);
            let mut back = Array2::zeros((3, 2));
            let decoded = decode_frame_into(&bytes, &mut back.view_mut()).unwrap();
            assert_eq!(decoded, header);
            for (a, b) in back.iter().zip(image.iter()) {
                assert!((a - b).abs() < 1e-4, "{encoding:?}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn malformed_messages_say_what_is_wrong() {
        let image = Array2::<f32>::zeros((2, 2));
        let header = FrameHeader {
            width: 2,
            height: 2,
            encoding: FrameEncoding::F32,
            sequence: 0,
            capture_time_unix_ns: 0,
        };
        let mut good = Vec::new();
        encode_frame(&header, &image.view(), &mut good);
        let mut out = Array2::zeros((2, 2));
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..10].to_vec(), "shorter"),
            ([b"XXXX", &good[4..]].concat(), "magic"),
            (
                [&good[..4], &9_u16.to_le_bytes(), &good[6..]].concat(),
                "version",
            ),
            (
                [&good[..12], &5_u16.to_le_bytes(), &good[14..]].concat(),
                "encoding",
            ),
            (good[..good.len() - 1].to_vec(), "bytes"),
        ];
        for (bytes, needle) in cases {
            let err = decode_frame_into(&bytes, &mut out.view_mut())
                .unwrap_err()
                .to_string();
            assert!(err.contains(needle), "{needle}: {err}");
        }
        let err = decode_frame_into(&good, &mut Array2::zeros((3, 2)).view_mut())
            .unwrap_err()
            .to_string();
        assert!(err.contains("camera is 2x3"), "{err}");
        assert!(
            decode_depth(&good)
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
    }

    /// An `ANDP` header with the given size, downsampling and flags, and `body_len` bytes.
    fn depth_message(
        width: u16,
        height: u16,
        downsample: u16,
        flags: u16,
        body_len: usize,
    ) -> Vec<u8> {
        let mut bytes = b"ANDP".to_vec();
        for field in [1, 32, width, height, downsample, flags] {
            bytes.extend_from_slice(&field.to_le_bytes());
        }
        bytes.extend_from_slice(&[0; 16]);
        bytes.resize(HEADER_LEN + body_len, 0);
        bytes
    }

    #[test]
    fn depth_messages_without_pixels_downsampling_or_known_flags_are_refused() {
        let cases = [
            (depth_message(0, 2, 1, 0, 0), "empty frame (0x2)"),
            (depth_message(3, 0, 1, 0, 0), "empty frame (3x0)"),
            (depth_message(1, 1, 0, 0, 4), "downsample is 0"),
            (depth_message(1, 1, 1, 0b110, 4), "unknown flag bits 0x0006"),
            (
                depth_message(3, 2, 1, 0, 23),
                "payload is 55 bytes; a 3x2 frame needs 56",
            ),
        ];
        for (bytes, needle) in cases {
            let err = decode_depth(&bytes).unwrap_err();
            assert_eq!(err.layout, "ANDP");
            assert!(err.reason.contains(needle), "{needle}: {err}");
        }
        let (header, depth_mm, sigma_mm) =
            decode_depth(&depth_message(1, 1, 1, DEPTH_FLAG_FAILSAFE, 4)).unwrap();
        assert_eq!((header.width, header.height, header.meta.flags), (1, 1, 1));
        assert_eq!((depth_mm, sigma_mm), (vec![0], vec![0]));
    }
}
