//! `frame_decoders`: raw V4L2 buffers through `frame_format::decode` in every pixel format,
//! and PNG files through `image_io::decode_gray_png`, the decoder of the replay camera and
//! the bank loader.
//!
//! The first byte picks the decoder. A raw frame's layout comes from the next bytes (format,
//! size, stride slack, black level; the rest is the buffer), sized small to reach the
//! decoding loops or huge to reach the overflow checks. Beyond never panicking: a decoded
//! frame fills exactly the output and stays in [0, 1]; a decoded PNG has the size and
//! range its header states.

use std::io::Cursor;
use std::path::Path;

use asternav_core::Error;
use asternav_core::frame_format::{FrameLayout, PixelFormat, decode};
use asternav_core::image_io::decode_gray_png;

use crate::input::{Input, with_png_crcs};

/// Every FourCC `PixelFormat` decodes, so most inputs pick a real format.
const FOURCCS: [&[u8; 4]; 21] = [
    b"GREY", b"Y10 ", b"Y12 ", b"Y16 ", b"Y10P", b"RG10", b"BG10", b"BA10", b"GB10", b"RG12",
    b"BG12", b"BA12", b"GB12", b"pRAA", b"pBAA", b"pgAA", b"pGAA", b"pRCC", b"pBCC", b"pgCC",
    b"pGCC",
];

/// Decodes `data` as a raw frame or a PNG; panics when a promise breaks.
pub fn run(data: &[u8]) {
    let mut input = Input::new(data);
    if input.u8() & 1 == 0 {
        raw_frame(&mut input);
    } else {
        png(&with_png_crcs(input.rest()));
    }
}

fn raw_frame(input: &mut Input<'_>) {
    let selector = input.u8();
    let fourcc = match FOURCCS.get(usize::from(selector)) {
        Some(code) => **code,
        None if selector < 0xF0 => *FOURCCS[usize::from(selector) % FOURCCS.len()],
        None => input.u32().to_le_bytes(),
    };
    let format = match PixelFormat::from_fourcc(fourcc) {
        Ok(format) => format,
        Err(error) => {
            assert!(error.to_string().starts_with("unsupported pixel format"));
            return;
        }
    };
    assert_eq!(format.fourcc(), fourcc, "FourCC does not round-trip");
    let shape = input.u8();
    let (width_px, height_px) = if shape & 0x80 == 0 {
        (usize::from(input.u8() % 48), usize::from(input.u8() % 48))
    } else {
        (input.u32() as usize, input.u32() as usize)
    };
    // Stride from 8 below to 247 above the minimum line: padding, and strides too small.
    let slack = usize::from(input.u8());
    let bytes_per_line = format
        .min_bytes_per_line(width_px)
        .map_or(usize::MAX, |line| {
            line.saturating_add(slack).saturating_sub(8)
        });
    let white_level_dn = format.white_level_dn();
    let black_level_dn = if shape & 0x40 == 0 {
        input.u16() % white_level_dn
    } else {
        input.u16()
    };
    let raw = input.rest();
    let layout = FrameLayout {
        format,
        width_px,
        height_px,
        bytes_per_line,
    };
    let (out_width, out_height) = format.output_size(width_px, height_px);
    let expected = out_width.saturating_mul(out_height);
    // Never more values than the buffer has bytes: a larger frame cannot decode anyway.
    let mut length = expected.min(raw.len() + 1);
    if shape & 0x20 != 0 {
        length = length.saturating_sub(1);
    }
    let mut out = vec![f32::NAN; length];
    match decode(&layout, black_level_dn, raw, &mut out) {
        Ok(()) => {
            assert_eq!(
                out.len(),
                expected,
                "decoded into an output of the wrong size"
            );
            if let Some(bad) = out.iter().find(|v| !(0.0..=1.0).contains(*v)) {
                panic!("{layout:?} black {black_level_dn}: decoded value {bad} is outside [0, 1]");
            }
        }
        Err(error) => assert!(!error.to_string().is_empty()),
    }
}

fn png(bytes: &[u8]) {
    match decode_gray_png(Cursor::new(bytes), Path::new("fuzz.png")) {
        Ok(image) => {
            let (height, width) = image.pixels.dim();
            assert!(height > 0 && width > 0, "an empty PNG decoded");
            let max_value = match image.bit_depth {
                8 => 255,
                16 => u16::MAX,
                other => panic!("decoded a {other}-bit PNG"),
            };
            assert_eq!(image.max_value, max_value);
            assert!(image.pixels.iter().all(|&v| v <= max_value));
        }
        // From memory, nothing but the PNG itself can be wrong.
        Err(error) => assert!(matches!(error, Error::Image { .. }), "{error}"),
    }
}
