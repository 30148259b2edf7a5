//! The replay camera: a folder of 8- or 16-bit grayscale PNG frames (a recorded flight, or
//! frames from the simulator), in file-name order at a fixed rate.

use std::path::{Path, PathBuf};
use std::time::Duration;

use ndarray::Array2;

use super::{CameraError, Capture, FrameSource, Pacer};
use crate::image_io::read_gray_png;

/// Replays `*.png` in name order; at the end it loops or reports the camera lost.
pub struct ReplayCamera {
    dir: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
    looping: bool,
    pacer: Pacer,
}

impl ReplayCamera {
    /// A replay of `dir` at `rate_hz`.
    pub fn new(dir: &Path, rate_hz: f64, looping: bool) -> Self {
        Self {
            dir: dir.to_path_buf(),
            files: Vec::new(),
            next: 0,
            looping,
            pacer: Pacer::new(rate_hz),
        }
    }
}

impl FrameSource for ReplayCamera {
    fn name(&self) -> String {
        format!("replay:{}", self.dir.display())
    }

    fn open(&mut self) -> Result<(), CameraError> {
        let open_error = |reason: String| CameraError::Open {
            source_name: format!("replay:{}", self.dir.display()),
            reason,
        };
        let entries = std::fs::read_dir(&self.dir).map_err(|e| open_error(e.to_string()))?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .collect();
        if files.is_empty() {
            return Err(open_error("the folder holds no .png frames".to_owned()));
        }
        files.sort();
        self.files = files;
        self.next = 0;
        self.pacer.restart();
        Ok(())
    }

    fn close(&mut self) {
        self.files.clear();
    }

    fn capture(
        &mut self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Capture, CameraError> {
        if self.next == self.files.len() {
            if !self.looping {
                return Err(CameraError::Lost {
                    source_name: self.name(),
                    reason: format!("replay ended after {} frames", self.files.len()),
                });
            }
            self.next = 0;
        }
        if !self.pacer.wait(timeout) {
            return Ok(Capture::Nothing);
        }
        let path = &self.files[self.next];
        self.next += 1;
        let malformed = |reason: String| CameraError::Malformed {
            source_name: format!("replay:{}", self.dir.display()),
            reason,
        };
        let png = read_gray_png(path).map_err(|e| malformed(e.to_string()))?;
        if png.pixels.dim() != image.dim() {
            return Err(malformed(format!(
                "{} is {}x{} but the camera is {}x{} (columns x rows)",
                path.display(),
                png.pixels.ncols(),
                png.pixels.nrows(),
                image.ncols(),
                image.nrows()
            )));
        }
        let scale = 1.0 / f32::from(png.max_value);
        ndarray::Zip::from(image)
            .and(&png.pixels)
            .for_each(|dst, &dn| *dst = f32::from(dn) * scale);
        Ok(Capture::Frame {
            capture_unix_ns: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_io::write_gray16_png;

    #[test]
    fn replays_in_name_order_skips_odd_sizes_and_ends_or_loops() {
        let dir = tempfile::tempdir().unwrap();
        for (name, value) in [("b.png", 1000_u16), ("a.png", 65535)] {
            write_gray16_png(&dir.path().join(name), &Array2::from_elem((2, 3), value)).unwrap();
        }
        write_gray16_png(&dir.path().join("c.png"), &Array2::from_elem((3, 3), 7)).unwrap();
        let mut camera = ReplayCamera::new(dir.path(), 1000.0, false);
        camera.open().unwrap();
        let mut image = Array2::zeros((2, 3));
        let long = Duration::from_secs(1);
        assert!(matches!(
            camera.capture(&mut image, long),
            Ok(Capture::Frame { .. })
        ));
        assert!(image.iter().all(|&v| v == 1.0), "a.png first");
        camera.capture(&mut image, long).unwrap();
        assert!(image.iter().all(|&v| (v - 1000.0 / 65535.0).abs() < 1e-7));
        let err = camera.capture(&mut image, long).unwrap_err();
        assert!(matches!(err, CameraError::Malformed { .. }), "{err}");
        assert!(err.to_string().contains("c.png is 3x3"), "{err}");
        let err = camera.capture(&mut image, long).unwrap_err();
        assert!(matches!(err, CameraError::Lost { .. }), "{err}");
        let mut looping = ReplayCamera::new(dir.path(), 1000.0, true);
        looping.open().unwrap();
        for _ in 0..3 {
            let _ = looping.capture(&mut image, long);
        }
        assert!(matches!(
            looping.capture(&mut image, long),
            Ok(Capture::Frame { .. })
        ));
        assert!(image.iter().all(|&v| v == 1.0), "back to a.png");
    }

    #[test]
    fn an_empty_or_missing_folder_does_not_open() {
        let dir = tempfile::tempdir().unwrap();
        let err = ReplayCamera::new(dir.path(), 10.0, true)
            .open()
            .unwrap_err()
            .to_string();
        assert!(err.contains("no .png frames"), "{err}");
        let err = ReplayCamera::new(&dir.path().join("nope"), 10.0, true)
            .open()
            .unwrap_err();
        assert!(matches!(err, CameraError::Open { .. }));
    }
}
