//! `telemetry_decoder`: Zenoh payloads through `wire::decode_depth`, the decoder behind
//! `asternav telemetry` (`asternav._core.decode_depth`), and `wire::decode_frame_into`, the
//! runtime's Zenoh camera.
//!
//! Beyond never panicking: whatever decodes re-encodes to the same bytes (the encoder writes
//! its own downsampling factor and a zero reserved field), so the decoders read exactly the
//! layouts that the encoders write, and they accept nothing else.

use asternav_core::wire::{
    DEPTH_FLAG_FAILSAFE, DepthMeta, FrameHeader, decode_depth, decode_frame_into, encode_depth,
    encode_frame,
};
use ndarray::Array2;

/// The largest frame the harness allocates; larger ones are decoded into a 1×1 image, which
/// must fail.
const MAX_FRAME_PIXELS: usize = 1 << 20;

/// Decodes `data` as a depth message and as a camera frame; panics when a promise breaks.
pub fn run(data: &[u8]) {
    depth(data);
    frame(data);
}

fn depth(bytes: &[u8]) {
    let (header, depth_mm, sigma_mm) = match decode_depth(bytes) {
        Ok(decoded) => decoded,
        Err(error) => {
            assert_eq!(error.layout, "ANDP");
            return;
        }
    };
    let (width, height) = (usize::from(header.width), usize::from(header.height));
    assert!(width > 0 && height > 0, "an empty depth map decoded");
    assert!(header.meta.downsample > 0, "a downsampling of 0 decoded");
    assert_eq!(
        header.meta.flags & !DEPTH_FLAG_FAILSAFE,
        0,
        "unknown flags decoded"
    );
    assert_eq!(
        (depth_mm.len(), sigma_mm.len()),
        (width * height, width * height)
    );
    // Python reads millimetres / 1000 as float32; those metres must encode back exactly.
    let metres = |mm: &[u16]| {
        Array2::from_shape_vec(
            (height, width),
            mm.iter().map(|&v| f32::from(v) / 1000.0).collect(),
        )
        .unwrap_or_else(|e| panic!("{e}"))
    };
    let meta = DepthMeta {
        downsample: 1,
        ..header.meta
    };
    let mut encoded = Vec::new();
    encode_depth(
        &meta,
        &metres(&depth_mm).view(),
        &metres(&sigma_mm).view(),
        &mut encoded,
    );
    let mut expected = bytes.to_vec();
    expected[12..14].copy_from_slice(&1_u16.to_le_bytes());
    assert!(encoded == expected, "depth does not re-encode to its bytes");
}

fn frame(bytes: &[u8]) {
    let field = |offset: usize| {
        bytes
            .get(offset..offset + 2)
            .map_or(0, |b| usize::from(u16::from_le_bytes([b[0], b[1]])))
    };
    let (width, height) = (field(8), field(10));
    let shape = if width * height <= MAX_FRAME_PIXELS {
        (height, width)
    } else {
        (1, 1)
    };
    let mut image = Array2::<f32>::zeros(shape);
    let header: FrameHeader = match decode_frame_into(bytes, &mut image.view_mut()) {
        Ok(header) => header,
        Err(error) => {
            assert_eq!(error.layout, "ANFR");
            return;
        }
    };
    assert_eq!(
        (usize::from(header.height), usize::from(header.width)),
        image.dim()
    );
    let mut encoded = Vec::new();
    encode_frame(&header, &image.view(), &mut encoded);
    let mut expected = bytes.to_vec();
    expected[14..16].fill(0);
    assert!(encoded == expected, "frame does not re-encode to its bytes");
}
