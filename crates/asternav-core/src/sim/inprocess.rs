//! The fast in-process pilot (feature `onboard`): the runtime's own [`Perception`] (AsterNet
//! in ONNX Runtime or the DoG path, then the planner, with the same fail-safe verdicts) runs
//! on each rendered frame in simulated time, without threads, sockets or waiting.
//!
//! With [`InProcessPilot::open_true_depth`] a bare planner plans on the renderer's true
//! depth instead, as an exact depth network would report it (σ = 0), so a flight's outcome
//! measures the planner and the vehicle apart from perception's errors; no backend is
//! opened, so no model or ONNX Runtime is needed.

use super::flight::{FlightError, Pilot};
use super::render::RenderedFrame;
use crate::bank::PsfBank;
use crate::depth::DepthMap;
use crate::onboard::config::OnboardConfig;
use crate::onboard::perception::{
    FIRST_FRAME_STEP_S, Perception, intrinsics_of, plan_or_hold, planner_step_s,
};
use crate::onboard::pipeline::StartError;
use crate::planner::{Planner, PlannerInput, VelocityCommand};

/// Perception and planner in this process.
#[derive(Debug)]
pub struct InProcessPilot {
    depth_source: DepthSource,
    pending: Option<VelocityCommand>,
    last_frame_s: Option<f64>,
}

/// Where the planner's depth comes from.
#[derive(Debug)]
enum DepthSource {
    /// The configured backend, through the runtime's own perception step.
    Backend(Perception),
    /// The renderer, read by a bare planner.
    Truth { planner: Planner, truth: TrueDepth },
}

/// The renderer's depth as a perfect network would report it.
#[derive(Debug)]
struct TrueDepth {
    /// The far end of the bank's depths: beyond it, and where nothing is hit, a network
    /// trained on the bank reads this far, m.
    far_m: f32,
    map: DepthMap,
}

impl TrueDepth {
    fn fill(&mut self, frame: &RenderedFrame) {
        let far_m = self.far_m;
        self.map
            .depth_m
            .zip_mut_with(&frame.depth_m, |estimate, &truth| {
                *estimate = if truth > 0.0 { truth.min(far_m) } else { far_m };
            });
    }
}

impl InProcessPilot {
    /// Opens the configured backend and planner for `bank`'s camera.
    pub fn open(config: &OnboardConfig, bank: &PsfBank) -> Result<Self, StartError> {
        let perception = Perception::open(config, bank)?;
        Ok(Self::with(DepthSource::Backend(perception)))
    }

    /// Opens the configured planner alone, to plan on the rendered frames' true depth (σ 0)
    /// clipped to the far end of `bank`'s depths.
    pub fn open_true_depth(config: &OnboardConfig, bank: &PsfBank) -> Result<Self, StartError> {
        let planner = Planner::new(config.planner.clone(), intrinsics_of(bank))?;
        let (_, height, width) = bank.images.dim();
        let far_m = bank.manifest.depths_m.last().copied().unwrap_or_default() as f32;
        let truth = TrueDepth {
            far_m,
            map: DepthMap::zeros(height, width),
        };
        Ok(Self::with(DepthSource::Truth { planner, truth }))
    }

    fn with(depth_source: DepthSource) -> Self {
        Self {
            depth_source,
            pending: None,
            last_frame_s: None,
        }
    }
}

impl Pilot for InProcessPilot {
    fn begin_flight(&mut self) {
        match &mut self.depth_source {
            DepthSource::Backend(perception) => perception.restart(),
            DepthSource::Truth { planner, .. } => planner.restart(),
        }
        self.pending = None;
        self.last_frame_s = None;
    }

    fn command(&mut self, _t_s: f64) -> Result<Option<VelocityCommand>, FlightError> {
        Ok(self.pending.take())
    }

    fn observe(&mut self, t_s: f64, frame: &RenderedFrame) -> Result<(), FlightError> {
        let dt_s = self.last_frame_s.map_or(FIRST_FRAME_STEP_S, |last| {
            planner_step_s((t_s - last) as f32)
        });
        self.last_frame_s = Some(t_s);
        let (command, _failure) = match &mut self.depth_source {
            DepthSource::Backend(perception) => perception.perceive(&frame.image.view(), dt_s),
            DepthSource::Truth { planner, truth } => {
                truth.fill(frame);
                plan_or_hold(planner, PlannerInput::Depth(&truth.map), dt_s)
            }
        };
        self.pending = Some(command);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use ndarray::{Array2, array};

    use super::*;

    #[test]
    fn true_depth_reads_misses_and_far_surfaces_at_the_far_end() {
        let mut truth = TrueDepth {
            far_m: 2.5,
            map: DepthMap::zeros(2, 2),
        };
        let frame = RenderedFrame {
            image: Array2::zeros((2, 2)),
            depth_m: array![[0.3, 1.75], [0.0, 4.0]],
            shown: Vec::new(),
        };
        truth.fill(&frame);
        assert_eq!(truth.map.depth_m, array![[0.3, 1.75], [2.5, 2.5]]);
        assert!(truth.map.sigma_m.iter().all(|&s| s == 0.0));
    }
}
