//! The synthetic camera: frames drawn by the training-data generator from the runtime's
//! bank at a fixed rate, so that the whole loop runs with no hardware.

use std::sync::Arc;
use std::time::Duration;

use ndarray::Array2;

use super::{CameraError, Capture, FrameSource, Pacer};
use crate::bank::PsfBank;
use crate::synth::{Generator, SampleRecord, Scratch, SynthConfig};

/// Generator frames at `rate_hz`: sample 0, 1, 2, ... of one seed.
pub struct SyntheticCamera {
    generator: Generator,
    scratch: Scratch,
    depth: Vec<f32>,
    valid: Vec<bool>,
    record: SampleRecord,
    seed: u64,
    index: u64,
    pacer: Pacer,
}

impl SyntheticCamera {
    /// A camera on `bank` with the generator's default randomisation.
    pub fn new(bank: Arc<PsfBank>, seed: u64, rate_hz: f64) -> Result<Self, CameraError> {
        let (_, height, width) = bank.images.dim();
        let config = SynthConfig {
            width_px: Some(width as u32),
            height_px: Some(height as u32),
            ..SynthConfig::default()
        };
        let generator = Generator::new(bank, &config).map_err(|e| CameraError::Open {
            source_name: "synthetic".to_owned(),
            reason: e.to_string(),
        })?;
        let scratch = generator.new_scratch();
        Ok(Self {
            generator,
            scratch,
            depth: vec![0.0; height * width],
            valid: vec![false; height * width],
            record: SampleRecord::default(),
            seed,
            index: 0,
            pacer: Pacer::new(rate_hz),
        })
    }
}

impl FrameSource for SyntheticCamera {
    fn name(&self) -> String {
        "synthetic".to_owned()
    }

    fn open(&mut self) -> Result<(), CameraError> {
        self.pacer.restart();
        Ok(())
    }

    fn close(&mut self) {}

    fn capture(
        &mut self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Capture, CameraError> {
        if !self.pacer.wait(timeout) {
            return Ok(Capture::Nothing);
        }
        let (height, width) = self.generator.size_px();
        let pixels = image
            .as_slice_mut()
            .filter(|p| p.len() == height * width)
            .ok_or_else(|| CameraError::Malformed {
                source_name: self.name(),
                reason: format!("frame buffer is not a contiguous {width}x{height} image"),
            })?;
        self.generator.generate_sample(
            self.seed,
            self.index,
            &mut self.scratch,
            pixels,
            &mut self.depth,
            &mut self.valid,
            &mut self.record,
        );
        self.index += 1;
        Ok(Capture::Frame {
            capture_unix_ns: None,
        })
    }
}
