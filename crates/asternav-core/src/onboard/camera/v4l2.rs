//! The V4L2 camera (the `v4l2` feature): a real IR camera through memory-mapped streaming.
//! Mono formats (`GREY`, `Y10 `, `Y16 `) and raw 10/12-bit Bayer (binned 2×2 to mono; the
//! IMX477 on a Jetson, IR-cut removed) are decoded by [`crate::frame_format`].

use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::time::Duration;

use ndarray::Array2;
use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture as _;
use v4l::{Device, FourCC};

use super::{CameraError, Capture, FrameSource};
use crate::frame_format::{FrameLayout, PixelFormat, decode};
use crate::onboard::config::CameraConfig;

const STREAM_BUFFERS: u32 = 4;

/// A V4L2 capture device.
pub struct V4l2Camera {
    device_path: PathBuf,
    fourcc: [u8; 4],
    width_px: u32,
    height_px: u32,
    black_level_dn: u16,
    open: Option<(Device, Stream<'static>, FrameLayout)>,
}

impl V4l2Camera {
    /// A camera on `device` in the configured format; checked when opened.
    pub fn new(device: &Path, config: &CameraConfig) -> Result<Self, CameraError> {
        let mut fourcc = [b' '; 4];
        for (dst, src) in fourcc.iter_mut().zip(config.v4l2_fourcc.bytes()) {
            *dst = src;
        }
        PixelFormat::from_fourcc(fourcc).map_err(|e| CameraError::Open {
            source_name: format!("v4l2:{}", device.display()),
            reason: e.to_string(),
        })?;
        Ok(Self {
            device_path: device.to_path_buf(),
            fourcc,
            width_px: config.v4l2_width_px,
            height_px: config.v4l2_height_px,
            black_level_dn: config.v4l2_black_level_dn,
            open: None,
        })
    }

    fn open_error(&self, reason: impl Into<String>) -> CameraError {
        CameraError::Open {
            source_name: self.name(),
            reason: reason.into(),
        }
    }
}

impl FrameSource for V4l2Camera {
    fn name(&self) -> String {
        format!("v4l2:{}", self.device_path.display())
    }

    fn open(&mut self) -> Result<(), CameraError> {
        let device =
            Device::with_path(&self.device_path).map_err(|e| self.open_error(e.to_string()))?;
        let mut format = device
            .format()
            .map_err(|e| self.open_error(format!("reading the format: {e}")))?;
        format.width = self.width_px;
        format.height = self.height_px;
        format.fourcc = FourCC::new(&self.fourcc);
        let format = device
            .set_format(&format)
            .map_err(|e| self.open_error(format!("setting the format: {e}")))?;
        if format.fourcc.repr != self.fourcc
            || (format.width, format.height) != (self.width_px, self.height_px)
        {
            return Err(self.open_error(format!(
                "asked for {:?} {}x{}, the device offers {:?} {}x{}",
                String::from_utf8_lossy(&self.fourcc),
                self.width_px,
                self.height_px,
                String::from_utf8_lossy(&format.fourcc.repr),
                format.width,
                format.height
            )));
        }
        let layout = FrameLayout {
            format: PixelFormat::from_fourcc(self.fourcc)
                .map_err(|e| self.open_error(e.to_string()))?,
            width_px: format.width as usize,
            height_px: format.height as usize,
            bytes_per_line: format.stride as usize,
        };
        let stream = Stream::with_buffers(&device, Type::VideoCapture, STREAM_BUFFERS)
            .map_err(|e| self.open_error(format!("mapping the stream buffers: {e}")))?;
        self.open = Some((device, stream, layout));
        Ok(())
    }

    fn close(&mut self) {
        self.open = None;
    }

    fn capture(
        &mut self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Capture, CameraError> {
        let name = self.name();
        let black_level = self.black_level_dn;
        let (_, stream, layout) = self.open.as_mut().ok_or_else(|| CameraError::Lost {
            source_name: name.clone(),
            reason: "not open".to_owned(),
        })?;
        let (rows, columns) = image.dim();
        if layout.format.output_size(layout.width_px, layout.height_px) != (columns, rows) {
            return Err(CameraError::Open {
                source_name: name,
                reason: format!(
                    "{}x{} {:?} frames do not give the bank's {columns}x{rows}",
                    layout.width_px, layout.height_px, layout.format
                ),
            });
        }
        stream.set_timeout(timeout.max(Duration::from_millis(1)));
        let (buffer, meta) = match stream.next() {
            Ok(next) => next,
            Err(e) if e.kind() == ErrorKind::TimedOut => return Ok(Capture::Nothing),
            Err(e) => {
                return Err(CameraError::Lost {
                    source_name: name,
                    reason: e.to_string(),
                });
            }
        };
        let used = (meta.bytesused as usize).min(buffer.len());
        let pixels = image.as_slice_mut().ok_or_else(|| CameraError::Malformed {
            source_name: name.clone(),
            reason: "frame buffer is not contiguous".to_owned(),
        })?;
        decode(layout, black_level, &buffer[..used], pixels).map_err(|e| {
            CameraError::Malformed {
                source_name: name,
                reason: e.to_string(),
            }
        })?;
        Ok(Capture::Frame {
            capture_unix_ns: None,
        })
    }
}
