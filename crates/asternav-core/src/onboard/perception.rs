//! One frame through perception and the planner, with the frame's fail-safe verdict.
//!
//! [`Perception`] is what the runtime's inference stage runs on every frame and what the
//! simulator's in-process mode runs on every rendered frame, so that both fly the same code:
//! reject a frame with non-finite pixels, run the backend (AsterNet or DoG), reject a depth
//! map the planner must not follow, and plan. Any failure resets the planner and yields hold.

use ndarray::ArrayView2;

use super::config::OnboardConfig;
use super::inference::DepthBackend;
use super::pipeline::{Failsafe, StartError, depth_failure};
use crate::bank::PsfBank;
use crate::depth::DepthMap;
use crate::planner::{Intrinsics, Plan, Planner, PlannerInput, VelocityCommand};

/// The planner's time step for the first frame, s (a 20 Hz camera's period).
pub const FIRST_FRAME_STEP_S: f32 = 0.05;

/// The planner's time step between frames `elapsed_s` apart: a duplicate or a long gap
/// must not make the rate limit and low-pass blow up or freeze.
pub fn planner_step_s(elapsed_s: f32) -> f32 {
    elapsed_s.clamp(0.001, 0.5)
}

/// The depth backend and the planner, with the buffers they fill.
#[derive(Debug)]
pub struct Perception {
    backend: DepthBackend,
    planner: Planner,
    depth: DepthMap,
    min_valid_fraction: f32,
    errors_logged: u32,
}

impl Perception {
    /// Opens the configured backend and planner for frames the size of `bank`'s images.
    pub fn open(config: &OnboardConfig, bank: &PsfBank) -> Result<Self, StartError> {
        let (_, height, width) = bank.images.dim();
        let planner = Planner::new(config.planner.clone(), intrinsics_of(bank))?;
        let backend =
            DepthBackend::open(&config.perception, bank, config.planner.foreground_depth_m)?;
        Ok(Self {
            backend,
            planner,
            depth: DepthMap::zeros(height, width),
            min_valid_fraction: config.control.min_valid_fraction,
            errors_logged: 0,
        })
    }

    /// The backend.
    pub fn backend(&self) -> &DepthBackend {
        &self.backend
    }

    /// The newest depth map: AsterNet's depth and σ, or the DoG path's depth with σ = 0.
    pub fn depth_m(&self) -> ArrayView2<'_, f32> {
        match &self.backend {
            DepthBackend::Asternet(_) => self.depth.depth_m.view(),
            DepthBackend::Dog(dog) => dog.depth_m().view(),
        }
    }

    /// AsterNet's σ of the newest depth map (zeros for the DoG path).
    pub fn sigma_m(&self) -> ArrayView2<'_, f32> {
        self.depth.sigma_m.view()
    }

    /// Starts the planner afresh for a new engagement: its course is the heading now
    /// ([`Planner::restart`]).
    pub fn restart(&mut self) {
        self.planner.restart();
    }

    /// Runs the backend on `image`; `Err` is the frame's fail-safe.
    pub fn estimate(&mut self, image: &ArrayView2<'_, f32>) -> Result<(), Failsafe> {
        if image.iter().any(|v| !v.is_finite()) {
            return Err(Failsafe::InvalidFrame);
        }
        let result = match &mut self.backend {
            DepthBackend::Asternet(model) => model.estimate(image, &mut self.depth),
            DepthBackend::Dog(dog) => dog.segment(image),
        };
        if let Err(e) = result {
            // One failing frame is worth a line; a failing stream is not worth thousands.
            if self.errors_logged < 10 || self.errors_logged.is_power_of_two() {
                tracing::error!("{e}");
            }
            self.errors_logged = self.errors_logged.saturating_add(1);
            return Err(Failsafe::InferenceFailed);
        }
        match self.backend {
            DepthBackend::Asternet(_) => {
                match depth_failure(&self.depth, self.min_valid_fraction) {
                    Some(failure) => Err(failure),
                    None => Ok(()),
                }
            }
            DepthBackend::Dog(_) => Ok(()),
        }
    }

    /// Plans on the newest estimate, `dt_s` after the previous frame; after a failed
    /// estimate pass its verdict, which resets the planner and holds.
    pub fn plan(
        &mut self,
        estimate: Result<(), Failsafe>,
        dt_s: f32,
    ) -> (VelocityCommand, Option<Failsafe>) {
        if let Err(failure) = estimate {
            self.planner.reset();
            return (VelocityCommand::HOLD, Some(failure));
        }
        let input = match &self.backend {
            DepthBackend::Asternet(_) => PlannerInput::Depth(&self.depth),
            DepthBackend::Dog(dog) => PlannerInput::Foreground(dog.foreground().view()),
        };
        plan_or_hold(&mut self.planner, input, dt_s)
    }

    /// [`Self::estimate`] then [`Self::plan`].
    pub fn perceive(
        &mut self,
        image: &ArrayView2<'_, f32>,
        dt_s: f32,
    ) -> (VelocityCommand, Option<Failsafe>) {
        let estimate = self.estimate(image);
        self.plan(estimate, dt_s)
    }
}

/// Plans on `input`, `dt_s` after the previous frame; a planner error resets the planner and
/// holds, as any failed frame does.
pub fn plan_or_hold(
    planner: &mut Planner,
    input: PlannerInput<'_>,
    dt_s: f32,
) -> (VelocityCommand, Option<Failsafe>) {
    match planner.plan(input, dt_s) {
        Ok(Plan { command, .. }) => (command, None),
        Err(e) => {
            tracing::error!("planner: {e}");
            planner.reset();
            (VelocityCommand::HOLD, Some(Failsafe::InferenceFailed))
        }
    }
}

/// The planner's intrinsics: the bank's recorded camera, or the default camera for a
/// captured bank that records none.
pub fn intrinsics_of(bank: &PsfBank) -> Intrinsics {
    let camera = bank
        .manifest
        .spec
        .as_ref()
        .map(|spec| spec.camera)
        .unwrap_or_default();
    Intrinsics::from_camera(&camera)
}
