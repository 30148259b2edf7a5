//! TEMPORARY local placeholder (not committed) until the renderer branch lands.
#![allow(missing_docs, clippy::all)]
use super::scene::{Pose, Scene};
use crate::bank::BankSpec;
use ndarray::Array2;
#[derive(Debug, thiserror::Error)]
#[error("render: {0}")]
pub struct RenderError(String);
#[derive(Debug, Clone, Copy, Default)]
pub struct RenderOptions;
pub struct RenderedFrame {
    pub image: Array2<f32>,
    pub depth_m: Array2<f32>,
}
pub struct Renderer {
    h: usize,
    w: usize,
}
impl Renderer {
    pub fn new(spec: &BankSpec, _o: RenderOptions) -> Result<Self, RenderError> {
        Ok(Self {
            h: spec.camera.sensor.working_height_px as usize,
            w: spec.camera.sensor.working_width_px as usize,
        })
    }
    pub fn size_px(&self) -> (usize, usize) {
        (self.h, self.w)
    }
    pub fn new_frame(&self) -> RenderedFrame {
        RenderedFrame {
            image: Array2::zeros((self.h, self.w)),
            depth_m: Array2::zeros((self.h, self.w)),
        }
    }
    pub fn render(
        &mut self,
        _s: &Scene,
        _p: &Pose,
        _r: &mut impl rand::Rng,
        _o: &mut RenderedFrame,
    ) -> Result<(), RenderError> {
        Ok(())
    }
}
