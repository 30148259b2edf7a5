//! Grayscale PNG reading and writing, with errors that name the file.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Seek};
use std::path::Path;

use ndarray::Array2;

use crate::error::{Error, Result};

/// A decoded single-channel PNG.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Samples, rows × columns, at the file's own bit depth.
    pub pixels: Array2<u16>,
    /// Bits per sample in the file (8 or 16).
    pub bit_depth: u8,
    /// The largest representable sample (255 or 65535).
    pub max_value: u16,
}

fn image_error(path: &Path, reason: impl Into<String>) -> Error {
    Error::Image {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// The most pixels a PNG may declare: 2^25 (e.g. 8192 × 4096), far above any camera
/// frame or bank plane here. The header alone sets the size of the buffer the pixels are
/// decoded into, so without a cap a few bytes of header could ask for gigabytes.
pub const MAX_PNG_PIXELS: u64 = 1 << 25;

/// Reads an 8- or 16-bit grayscale PNG.
pub fn read_gray_png(path: &Path) -> Result<GrayImage> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    decode_gray_png(BufReader::new(file), path)
}

/// Decodes an 8- or 16-bit grayscale PNG from `source`; `path` names it in errors.
pub fn decode_gray_png(source: impl BufRead + Seek, path: &Path) -> Result<GrayImage> {
    let decoder = png::Decoder::new(source);
    let mut reader = decoder
        .read_info()
        .map_err(|e| image_error(path, format!("not a readable PNG ({e})")))?;
    let info = reader.info();
    let (width, height) = (info.width as usize, info.height as usize);
    if info.color_type != png::ColorType::Grayscale {
        return Err(image_error(
            path,
            format!(
                "expected a single-channel grayscale PNG, found {:?}",
                info.color_type
            ),
        ));
    }
    let bit_depth = match info.bit_depth {
        png::BitDepth::Eight => 8u8,
        png::BitDepth::Sixteen => 16u8,
        other => {
            return Err(image_error(
                path,
                format!("expected 8 or 16 bits per sample, found {other:?}"),
            ));
        }
    };
    let pixels = u64::from(info.width) * u64::from(info.height);
    if pixels > MAX_PNG_PIXELS {
        return Err(image_error(
            path,
            format!(
                "{}x{} px is more than the {MAX_PNG_PIXELS} pixels a frame may have",
                info.width, info.height
            ),
        ));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| image_error(path, "image too large to decode"))?;
    let mut buffer = vec![0u8; size];
    let frame = reader
        .next_frame(&mut buffer)
        .map_err(|e| image_error(path, format!("corrupt PNG data ({e})")))?;
    let bytes = &buffer[..frame.buffer_size()];
    let samples: Vec<u16> = if bit_depth == 16 {
        bytes
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect()
    } else {
        bytes.iter().map(|&b| u16::from(b)).collect()
    };
    let pixels = Array2::from_shape_vec((height, width), samples)
        .map_err(|e| image_error(path, format!("unexpected sample count ({e})")))?;
    Ok(GrayImage {
        pixels,
        bit_depth,
        max_value: if bit_depth == 16 { u16::MAX } else { 255 },
    })
}

/// Writes a 16-bit grayscale PNG.
pub fn write_gray16_png(path: &Path, pixels: &Array2<u16>) -> Result<()> {
    let (height, width) = pixels.dim();
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Sixteen);
    let write_error = |e: png::EncodingError| image_error(path, format!("cannot write PNG ({e})"));
    let mut writer = encoder.write_header().map_err(write_error)?;
    let bytes: Vec<u8> = pixels.iter().flat_map(|v| v.to_be_bytes()).collect();
    writer.write_image_data(&bytes).map_err(write_error)?;
    writer.finish().map_err(write_error)
}
