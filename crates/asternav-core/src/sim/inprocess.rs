//! The fast in-process pilot (feature `onboard`): the runtime's own [`Perception`] (AsterNet
//! in ONNX Runtime or the DoG path, then the planner, with the same fail-safe verdicts) runs
//! on each rendered frame in simulated time, without threads, sockets or waiting.

use super::flight::{FlightError, Pilot};
use super::render::RenderedFrame;
use crate::bank::PsfBank;
use crate::onboard::config::OnboardConfig;
use crate::onboard::perception::{FIRST_FRAME_STEP_S, Perception, planner_step_s};
use crate::onboard::pipeline::StartError;
use crate::planner::VelocityCommand;

/// Perception and planner in this process.
#[derive(Debug)]
pub struct InProcessPilot {
    perception: Perception,
    pending: Option<VelocityCommand>,
    last_frame_s: Option<f64>,
}

impl InProcessPilot {
    /// Opens the configured backend and planner for `bank`'s camera.
    pub fn open(config: &OnboardConfig, bank: &PsfBank) -> Result<Self, StartError> {
        Ok(Self {
            perception: Perception::open(config, bank)?,
            pending: None,
            last_frame_s: None,
        })
    }
}

impl Pilot for InProcessPilot {
    fn begin_flight(&mut self) {
        self.perception.reset();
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
        let (command, _failure) = self.perception.perceive(&frame.image.view(), dt_s);
        self.pending = Some(command);
        Ok(())
    }
}
