//! The loop itself: capture → inference and planner → control tick and MAVLink, plus the
//! telemetry publisher, each on its own thread.
//!
//! Stages hand the newest value on through triple buffers (`triple_buffer`: the writer never
//! waits, the reader always gets the latest, nothing queues) and wake the next stage with
//! `Thread::unpark`. Every buffer is made once at start. Each value carries the stamp of the
//! frame it came from, so the control stage knows how old its plan is.
//!
//! The control stage is the only one that talks to the flight controller. It sends a fresh
//! plan the moment it arrives and otherwise ticks at `control.rate_hz`, re-sending the last
//! plan while it is fresh and zero velocity (hold) when perception fails: camera lost or
//! stalled, an invalid frame or depth map, an inference error, or a plan older than
//! `control.perception_timeout_s`. The autopilot link decides whether setpoints go out at
//! all (armed, GUIDED, heartbeat alive).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

use super::camera::replay::ReplayCamera;
use super::camera::synthetic::SyntheticCamera;
use super::camera::zenoh_source::ZenohCamera;
use super::camera::{
    CameraError, CameraHealth, CameraState, Frame, FrameSource, Stamp, run_capture,
};
use super::config::{CameraSource, OnboardConfig};
use super::inference::InferenceError;
use super::mavlink_link::{MavlinkError, MavlinkLink, obstacle_sectors};
use super::perception::{FIRST_FRAME_STEP_S, Perception, intrinsics_of, planner_step_s};
use super::stats::{LatencyWindow, Rates, StageLatencies, StatsReport};
use super::telemetry::{self, CommandReport, DepthSnapshot, StateSnapshot, TelemetryInputs};
use crate::bank::{BankSpec, PsfBank};
use crate::depth::DepthMap;
use crate::planner::{PlannerError, VelocityCommand};

/// OBSTACLE_DISTANCE's valid range, cm: nearer than the camera can focus a dot reads as
/// no data; farther than 10 m is past anything the bank's 0.5–2.5 m calibration resolves.
const OBSTACLE_MIN_CM: u16 = 10;
const OBSTACLE_MAX_CM: u16 = 1000;

/// Why the runtime could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The bank could not be loaded or simulated.
    #[error("optics: {0}")]
    Bank(#[from] crate::Error),
    /// The depth backend could not start.
    #[error(transparent)]
    Perception(#[from] InferenceError),
    /// The planner refused its configuration.
    #[error("planner: {0}")]
    Planner(#[from] PlannerError),
    /// The MAVLink link could not open.
    #[error("MAVLink: {0}")]
    Mavlink(#[from] MavlinkError),
    /// The camera source could not be built.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// A Zenoh camera needs a session and none could be opened.
    #[error("Zenoh: {0}")]
    Zenoh(String),
    /// A thread could not be spawned.
    #[error("cannot start the {stage} thread: {source}")]
    Thread {
        /// The stage.
        stage: &'static str,
        /// Why.
        source: std::io::Error,
    },
}

/// Why the control stage is holding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failsafe {
    /// The camera is not open (starting, or reopening after a failure).
    CameraLost,
    /// The camera is open but sends no frames.
    CameraStalled,
    /// The newest frame held non-finite pixels.
    InvalidFrame,
    /// The newest depth map held NaN/inf or too few valid pixels.
    InvalidDepth,
    /// The backend failed on the newest frame.
    InferenceFailed,
    /// The newest plan is older than `control.perception_timeout_s` (or there is none).
    PerceptionStalled,
}

impl Failsafe {
    /// The telemetry name.
    pub fn name(self) -> &'static str {
        match self {
            Self::CameraLost => "camera_lost",
            Self::CameraStalled => "camera_stalled",
            Self::InvalidFrame => "invalid_frame",
            Self::InvalidDepth => "invalid_depth",
            Self::InferenceFailed => "inference_failed",
            Self::PerceptionStalled => "perception_stalled",
        }
    }
}

/// What the inference stage hands the control stage for each frame.
#[derive(Debug, Clone, Copy)]
pub struct PlanMessage {
    /// The frame's stamp (sequence 0: nothing yet).
    pub stamp: Stamp,
    /// The planned velocity (hold when `failure` is set).
    pub command: VelocityCommand,
    /// Perception judged this frame unusable.
    pub failure: Option<Failsafe>,
    /// Capture to the backend starting on the frame, ms.
    pub frame_wait_ms: f32,
    /// Backend time, ms.
    pub inference_ms: f32,
    /// Planner time, ms.
    pub planner_ms: f32,
    /// OBSTACLE_DISTANCE sectors, cm, when enabled.
    pub obstacle_cm: [u16; 72],
    /// The sectors' width and the first sector's bearing, degrees.
    pub obstacle_geometry_deg: (f32, f32),
}

impl PlanMessage {
    fn none() -> Self {
        Self {
            stamp: Stamp::none(),
            command: VelocityCommand::HOLD,
            failure: None,
            frame_wait_ms: 0.0,
            inference_ms: 0.0,
            planner_ms: 0.0,
            obstacle_cm: [u16::MAX; 72],
            obstacle_geometry_deg: (0.0, 0.0),
        }
    }
}

/// Decides whether to hold: camera first, then the plan's own verdict, then its age.
pub fn judge(
    camera: CameraState,
    plan: &PlanMessage,
    now: Instant,
    perception_timeout: Duration,
) -> Option<Failsafe> {
    match camera {
        CameraState::Starting | CameraState::Reconnecting => return Some(Failsafe::CameraLost),
        CameraState::Stalled => return Some(Failsafe::CameraStalled),
        CameraState::Ok => {}
    }
    if plan.stamp.sequence == 0
        || now.saturating_duration_since(plan.stamp.captured_at) > perception_timeout
    {
        return Some(Failsafe::PerceptionStalled);
    }
    plan.failure
}

/// A depth map the planner must not follow: any NaN or infinity, or fewer than
/// `min_valid_fraction` of its pixels with a finite positive depth (an empty map).
pub fn depth_failure(depth: &DepthMap, min_valid_fraction: f32) -> Option<Failsafe> {
    (depth.has_non_finite() || depth.valid_fraction() < min_valid_fraction)
        .then_some(Failsafe::InvalidDepth)
}

/// Loads `[optics] bank`, or simulates the default coded bank.
pub fn load_bank(path: Option<&Path>) -> Result<PsfBank, crate::Error> {
    match path {
        Some(dir) => PsfBank::load(dir),
        None => PsfBank::simulate(&BankSpec::default()),
    }
}

fn spawn<T: Send + 'static>(
    stage: &'static str,
    body: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, StartError> {
    std::thread::Builder::new()
        .name(format!("asternav-{stage}"))
        .spawn(body)
        .map_err(|source| StartError::Thread { stage, source })
}

/// A running loop. Drop it only through [`Runtime::shutdown`].
pub struct Runtime {
    running: Arc<AtomicBool>,
    control: Option<JoinHandle<StatsReport>>,
    others: Vec<JoinHandle<()>>,
    last_tick_ns: Arc<AtomicU64>,
    started: Instant,
    link: Arc<MavlinkLink>,
    backend: &'static str,
}

impl Runtime {
    /// Builds every stage from `config` and starts the threads. Errors name the stage.
    pub fn start(config: &OnboardConfig) -> Result<Self, StartError> {
        let bank = Arc::new(load_bank(config.optics.bank.as_deref())?);
        let (_, height, width) = bank.images.dim();
        let intrinsics = intrinsics_of(&bank);
        let horizontal_fov_rad =
            2.0 * (intrinsics.width_px as f64 / (2.0 * intrinsics.fx_px)).atan();
        let perception = Perception::open(config, &bank)?;
        let backend_name = perception.backend().name();
        tracing::info!(backend = backend_name, width, height, "perception ready");

        let wants_zenoh =
            config.telemetry.enabled || matches!(config.camera.source, CameraSource::Zenoh(_));
        let session = if wants_zenoh {
            match telemetry::open_session(&config.telemetry) {
                Ok(session) => Some(session),
                Err(reason) if matches!(config.camera.source, CameraSource::Zenoh(_)) => {
                    return Err(StartError::Zenoh(reason));
                }
                Err(reason) => {
                    tracing::warn!("{reason}; running without telemetry");
                    None
                }
            }
        } else {
            None
        };
        let mut source: Box<dyn FrameSource> = match &config.camera.source {
            CameraSource::Synthetic => Box::new(SyntheticCamera::new(
                bank.clone(),
                config.camera.synthetic_seed,
                config.camera.rate_hz,
            )?),
            CameraSource::Replay(dir) => Box::new(ReplayCamera::new(
                dir,
                config.camera.rate_hz,
                config.camera.replay_loop,
            )),
            CameraSource::Zenoh(key) => match &session {
                Some(session) => Box::new(ZenohCamera::new(session.clone(), key, (height, width))),
                None => {
                    return Err(StartError::Zenoh(
                        "no session for the Zenoh camera".to_owned(),
                    ));
                }
            },
            CameraSource::V4l2(device) => v4l2_source(device, config)?,
        };
        source.open()?;
        let link = Arc::new(MavlinkLink::connect(&config.mavlink)?);

        let running = Arc::new(AtomicBool::new(true));
        let health = Arc::new(CameraHealth::default());
        let started = Instant::now();
        let last_tick_ns = Arc::new(AtomicU64::new(0));
        let inferred = Arc::new(AtomicU64::new(0));
        let engagements = Arc::new(AtomicU64::new(0));
        let initial_state = StateSnapshot {
            autopilot: link.status(),
            failsafe: Some(Failsafe::CameraLost.name()),
            camera: CameraState::Starting,
            sending_setpoints: false,
            uptime_s: 0.0,
        };
        let (telemetry_inputs, feeds) = telemetry::feeds(height, width, initial_state);
        let TelemetryInputs {
            depth: depth_feed,
            command,
            state,
            stats,
        } = telemetry_inputs;
        let frame = Frame {
            stamp: Stamp::none(),
            image: ndarray::Array2::zeros((height, width)),
        };
        let (mut frames_in, frames_out) = triple_buffer::triple_buffer(&frame);
        let (plans_in, plans_out) = triple_buffer::triple_buffer(&PlanMessage::none());

        let mut others = Vec::new();
        if let Some(session) = session.clone() {
            let (running, telemetry_config) = (running.clone(), config.telemetry.clone());
            others.push(spawn("telemetry", move || {
                telemetry::run_publisher(&session, &telemetry_config, feeds, &running);
            })?);
        }
        let control = {
            let stage = ControlStage {
                link: link.clone(),
                health: health.clone(),
                plans: plans_out,
                command,
                state,
                stats,
                running: running.clone(),
                last_tick_ns: last_tick_ns.clone(),
                inferred: inferred.clone(),
                engagements: engagements.clone(),
                started,
                rate_hz: config.control.rate_hz,
                perception_timeout: Duration::from_secs_f64(config.control.perception_timeout_s),
                stats_period: Duration::from_secs_f64(1.0 / config.telemetry.stats_rate_hz),
                send_obstacles: config.mavlink.send_obstacle_distance,
            };
            spawn("control", move || stage.run())?
        };
        let inference = {
            let stage = InferenceStage {
                perception,
                engagements,
                frames: frames_out,
                plans: plans_in,
                depth_feed,
                control: control.thread().clone(),
                running: running.clone(),
                inferred: inferred.clone(),
                depth_period: Duration::from_secs_f64(1.0 / config.telemetry.depth_rate_hz),
                obstacles: config
                    .mavlink
                    .send_obstacle_distance
                    .then_some(horizontal_fov_rad as f32),
            };
            spawn("inference", move || stage.run())?
        };
        let capture = {
            let (running, health, camera_config) =
                (running.clone(), health.clone(), config.camera.clone());
            let wake: Thread = inference.thread().clone();
            spawn("capture", move || {
                run_capture(
                    source,
                    &camera_config,
                    &health,
                    &mut frames_in,
                    &running,
                    &|| wake.unpark(),
                );
            })?
        };
        others.push(inference);
        others.push(capture);
        Ok(Self {
            running,
            control: Some(control),
            others,
            last_tick_ns,
            started,
            link,
            backend: backend_name,
        })
    }

    /// The control stage ticked within the last second (for the systemd watchdog).
    pub fn is_alive(&self) -> bool {
        let last = Duration::from_nanos(self.last_tick_ns.load(Ordering::Acquire));
        self.started.elapsed().saturating_sub(last) < Duration::from_secs(1)
    }

    /// `asternet` or `dog`.
    pub fn backend(&self) -> &'static str {
        self.backend
    }

    /// Stops every stage: the control stage sends zero velocity first, then all threads are
    /// joined and the MAVLink link closed. Returns the final stats.
    pub fn shutdown(mut self) -> StatsReport {
        self.running.store(false, Ordering::Release);
        let report = match self.control.take() {
            Some(control) => {
                control.thread().unpark();
                control.join().unwrap_or_else(|_| {
                    tracing::error!("the control thread panicked");
                    StatsReport::default()
                })
            }
            None => StatsReport::default(),
        };
        for handle in self.others.drain(..) {
            handle.thread().unpark();
            if handle.join().is_err() {
                tracing::error!("a runtime thread panicked");
            }
        }
        match Arc::try_unwrap(self.link) {
            Ok(link) => link.shutdown(),
            Err(_) => tracing::warn!("MAVLink link still shared at shutdown"),
        }
        report
    }
}

#[cfg(feature = "v4l2")]
fn v4l2_source(device: &Path, config: &OnboardConfig) -> Result<Box<dyn FrameSource>, StartError> {
    Ok(Box::new(super::camera::v4l2::V4l2Camera::new(
        device,
        &config.camera,
    )?))
}

#[cfg(not(feature = "v4l2"))]
fn v4l2_source(device: &Path, _config: &OnboardConfig) -> Result<Box<dyn FrameSource>, StartError> {
    Err(StartError::Camera(CameraError::Open {
        source_name: format!("v4l2:{}", device.display()),
        reason: "this build has no V4L2 support (build with --features v4l2)".to_owned(),
    }))
}

struct InferenceStage {
    perception: Perception,
    /// The control stage's count of engagements: a new one resets the planner.
    engagements: Arc<AtomicU64>,
    frames: triple_buffer::Output<Frame>,
    plans: triple_buffer::Input<PlanMessage>,
    depth_feed: triple_buffer::Input<DepthSnapshot>,
    control: Thread,
    running: Arc<AtomicBool>,
    inferred: Arc<AtomicU64>,
    depth_period: Duration,
    obstacles: Option<f32>,
}

impl InferenceStage {
    fn run(mut self) {
        // The planner steps by the time between frames as they were taken (see
        // `Stamp::interval_since`), not as late as they arrived.
        let mut last_stamp: Option<Stamp> = None;
        let mut last_depth_feed: Option<Instant> = None;
        let mut engagements_seen = 0;
        while self.running.load(Ordering::Acquire) {
            if !self.frames.update() {
                std::thread::park_timeout(Duration::from_millis(50));
                continue;
            }
            let frame = self.frames.output_buffer();
            let stamp = frame.stamp;
            let started = Instant::now();
            let engagements = self.engagements.load(Ordering::Acquire);
            if engagements != engagements_seen {
                // While nothing flew its commands (disarmed, another mode, the link lost),
                // the planner's memory was moved by commands nobody flew: a new engagement
                // starts from what the camera sees now.
                self.perception.restart();
                last_stamp = None;
                engagements_seen = engagements;
                tracing::info!("autopilot engaged: the planner starts afresh");
            }
            let estimate = self.perception.estimate(&frame.image.view());
            let inferred_at = Instant::now();
            self.inferred.fetch_add(1, Ordering::Relaxed);
            let dt_s = last_stamp.map_or(FIRST_FRAME_STEP_S, |last| {
                planner_step_s(stamp.interval_since(&last))
            });
            last_stamp = Some(stamp);
            let (command, failure) = self.perception.plan(estimate, dt_s);
            let planned_at = Instant::now();
            let message = self.plans.input_buffer_mut();
            message.stamp = stamp;
            message.command = command;
            message.failure = failure;
            message.frame_wait_ms = started
                .saturating_duration_since(stamp.captured_at)
                .as_secs_f32()
                * 1e3;
            message.inference_ms = (inferred_at - started).as_secs_f32() * 1e3;
            message.planner_ms = (planned_at - inferred_at).as_secs_f32() * 1e3;
            if let Some(hfov_rad) = self.obstacles {
                let depth = self.perception.depth_m();
                // The middle third of the rows: the band the drone flies through, without
                // the floor and ceiling that would read as obstacles ahead.
                let rows = depth.nrows();
                let band = depth.slice(ndarray::s![rows / 3..rows - rows / 3, ..]);
                match obstacle_sectors(band, hfov_rad, &mut message.obstacle_cm) {
                    Ok(geometry) => message.obstacle_geometry_deg = geometry,
                    Err(e) => tracing::debug!("OBSTACLE_DISTANCE sectors: {e}"),
                }
            }
            self.plans.publish();
            self.control.unpark();
            if last_depth_feed.is_none_or(|at| at.elapsed() >= self.depth_period) {
                last_depth_feed = Some(Instant::now());
                let snapshot = self.depth_feed.input_buffer_mut();
                snapshot.stamp = stamp;
                snapshot.failsafe = failure.is_some();
                snapshot.depth.depth_m.assign(&self.perception.depth_m());
                snapshot.depth.sigma_m.assign(&self.perception.sigma_m());
                self.depth_feed.publish();
            }
        }
    }
}

struct ControlStage {
    link: Arc<MavlinkLink>,
    health: Arc<CameraHealth>,
    plans: triple_buffer::Output<PlanMessage>,
    command: triple_buffer::Input<CommandReport>,
    state: triple_buffer::Input<StateSnapshot>,
    stats: triple_buffer::Input<StatsReport>,
    running: Arc<AtomicBool>,
    last_tick_ns: Arc<AtomicU64>,
    inferred: Arc<AtomicU64>,
    engagements: Arc<AtomicU64>,
    started: Instant,
    rate_hz: f64,
    perception_timeout: Duration,
    stats_period: Duration,
    send_obstacles: bool,
}

/// Running counters and windows of the control stage.
struct ControlBook {
    ticks: u64,
    missed: u64,
    frame_wait: LatencyWindow,
    inference: LatencyWindow,
    planner: LatencyWindow,
    frame_to_setpoint: LatencyWindow,
    overhead: LatencyWindow,
    period_start: Instant,
    period_counts: (u64, u64, u64),
    send_errors: u64,
}

impl ControlStage {
    fn run(mut self) -> StatsReport {
        let period = Duration::from_secs_f64(1.0 / self.rate_hz);
        let window = 1024;
        let mut book = ControlBook {
            ticks: 0,
            missed: 0,
            frame_wait: LatencyWindow::new(window),
            inference: LatencyWindow::new(window),
            planner: LatencyWindow::new(window),
            frame_to_setpoint: LatencyWindow::new(window),
            overhead: LatencyWindow::new(window),
            period_start: Instant::now(),
            period_counts: (0, 0, 0),
            send_errors: 0,
        };
        let mut next_tick = Instant::now() + period;
        let mut last_decision = Instant::now();
        let mut holding: Option<Failsafe> = Some(Failsafe::CameraLost);
        // Whether the last setpoint went out: its rise is an engagement.
        let mut sending = false;
        let mut last_stats = Instant::now();
        while self.running.load(Ordering::Acquire) {
            let now = Instant::now();
            if now < next_tick && !self.plans.updated() {
                std::thread::park_timeout(next_tick - now);
                continue;
            }
            let fresh = self.plans.update();
            let plan = *self.plans.output_buffer();
            let now = Instant::now();
            book.ticks += 1;
            // Every decision sends a setpoint; a gap of more than 1.5 periods is a missed tick.
            if now - last_decision > period.mul_f32(1.5) {
                book.missed += 1;
            }
            last_decision = now;
            // A fresh plan stands in for this tick; the next one is a period later.
            next_tick = now + period;
            if fresh {
                book.frame_wait.record(plan.frame_wait_ms);
                book.inference.record(plan.inference_ms);
                book.planner.record(plan.planner_ms);
            }
            let failsafe = judge(self.health.state(), &plan, now, self.perception_timeout);
            if failsafe != holding {
                match failsafe {
                    Some(reason) => tracing::warn!(reason = reason.name(), "fail-safe: holding"),
                    None => tracing::info!("perception healthy: following the planner"),
                }
                holding = failsafe;
            }
            let command = if failsafe.is_some() {
                VelocityCommand::HOLD
            } else {
                plan.command
            };
            let sent = self.send(command, failsafe.is_some(), &mut book);
            if sent && !sending {
                self.engagements.fetch_add(1, Ordering::AcqRel);
            }
            sending = sent;
            if fresh && failsafe.is_none() {
                let latency_ms = plan.stamp.captured_at.elapsed().as_secs_f32() * 1e3;
                book.frame_to_setpoint.record(latency_ms);
                book.overhead
                    .record((latency_ms - plan.frame_wait_ms - plan.inference_ms).max(0.0));
                if self.send_obstacles
                    && let Err(e) = self.link.send_obstacle_distance(
                        &plan.obstacle_cm,
                        plan.obstacle_geometry_deg.0,
                        plan.obstacle_geometry_deg.1,
                        OBSTACLE_MIN_CM,
                        OBSTACLE_MAX_CM,
                    )
                {
                    tracing::debug!("OBSTACLE_DISTANCE: {e}");
                }
            }
            self.report(&plan, command, failsafe, sent);
            if last_stats.elapsed() >= self.stats_period {
                last_stats = Instant::now();
                self.publish_stats(&mut book);
            }
            self.last_tick_ns
                .store(self.started.elapsed().as_nanos() as u64, Ordering::Release);
        }
        self.stop(&mut book)
    }

    fn send(&self, command: VelocityCommand, hold: bool, book: &mut ControlBook) -> bool {
        let result = if hold {
            self.link.send_hold()
        } else {
            self.link.send_velocity(command)
        };
        match result {
            Ok(sent) => sent,
            Err(e) => {
                // Paced by the tick, so a dead link costs one failed send per period, not a spin.
                if book.send_errors < 10 || book.send_errors.is_power_of_two() {
                    tracing::error!("sending the setpoint failed: {e}");
                }
                book.send_errors += 1;
                false
            }
        }
    }

    fn report(
        &mut self,
        plan: &PlanMessage,
        command: VelocityCommand,
        failsafe: Option<Failsafe>,
        sent: bool,
    ) {
        *self.command.input_buffer_mut() = CommandReport {
            sequence: plan.stamp.sequence,
            capture_time_unix_ns: plan.stamp.capture_unix_ns,
            forward_mps: command.forward_mps,
            right_mps: command.right_mps,
            down_mps: command.down_mps,
            yaw_rate_radps: command.yaw_rate_radps,
            hold: failsafe.is_some(),
            sent,
        };
        self.command.publish();
        let status = self.link.status();
        *self.state.input_buffer_mut() = StateSnapshot {
            autopilot: status,
            failsafe: failsafe.map(Failsafe::name),
            camera: self.health.state(),
            sending_setpoints: sent,
            uptime_s: self.started.elapsed().as_secs_f32(),
        };
        self.state.publish();
    }

    fn publish_stats(&mut self, book: &mut ControlBook) -> StatsReport {
        let captured = self.health.frames.load(Ordering::Relaxed);
        let inferred = self.inferred.load(Ordering::Relaxed);
        let elapsed = book.period_start.elapsed().as_secs_f32().max(1e-3);
        let (c0, i0, t0) = book.period_counts;
        let report = StatsReport {
            uptime_s: self.started.elapsed().as_secs_f32(),
            frames_captured: captured,
            frames_inferred: inferred,
            frames_dropped: captured.saturating_sub(inferred),
            control_ticks: book.ticks,
            missed_ticks: book.missed,
            engagements: self.engagements.load(Ordering::Relaxed),
            rates_hz: Rates {
                capture: (captured - c0) as f32 / elapsed,
                inference: (inferred - i0) as f32 / elapsed,
                control: (book.ticks - t0) as f32 / elapsed,
            },
            latency_ms: StageLatencies {
                frame_wait: book.frame_wait.percentiles(),
                inference: book.inference.percentiles(),
                planner: book.planner.percentiles(),
                frame_to_setpoint: book.frame_to_setpoint.percentiles(),
                loop_overhead: book.overhead.percentiles(),
            },
        };
        book.period_start = Instant::now();
        book.period_counts = (captured, inferred, book.ticks);
        *self.stats.input_buffer_mut() = report;
        self.stats.publish();
        report
    }

    /// Zero velocity first (three times, a tick apart, so that one lost datagram does not
    /// leave the vehicle on its last setpoint), then the final stats.
    fn stop(&mut self, book: &mut ControlBook) -> StatsReport {
        for _ in 0..3 {
            self.send(VelocityCommand::HOLD, true, book);
            std::thread::sleep(Duration::from_millis(20));
        }
        tracing::info!("sent zero velocity; stopping");
        self.publish_stats(book)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan_at(captured_at: Instant, failure: Option<Failsafe>) -> PlanMessage {
        PlanMessage {
            stamp: Stamp {
                sequence: 5,
                captured_at,
                capture_unix_ns: 1,
                camera_stamped: false,
            },
            failure,
            ..PlanMessage::none()
        }
    }

    #[test]
    fn judge_holds_for_each_failure_in_priority_order() {
        let now = Instant::now();
        let timeout = Duration::from_millis(200);
        let fresh = plan_at(now - Duration::from_millis(50), None);
        assert_eq!(judge(CameraState::Ok, &fresh, now, timeout), None);
        assert_eq!(
            judge(CameraState::Reconnecting, &fresh, now, timeout),
            Some(Failsafe::CameraLost)
        );
        assert_eq!(
            judge(CameraState::Starting, &fresh, now, timeout),
            Some(Failsafe::CameraLost)
        );
        assert_eq!(
            judge(CameraState::Stalled, &fresh, now, timeout),
            Some(Failsafe::CameraStalled)
        );
        let stale = plan_at(now - Duration::from_millis(201), None);
        assert_eq!(
            judge(CameraState::Ok, &stale, now, timeout),
            Some(Failsafe::PerceptionStalled)
        );
        let nan = plan_at(now, Some(Failsafe::InvalidDepth));
        assert_eq!(
            judge(CameraState::Ok, &nan, now, timeout),
            Some(Failsafe::InvalidDepth)
        );
        assert_eq!(
            judge(CameraState::Ok, &PlanMessage::none(), now, timeout),
            Some(Failsafe::PerceptionStalled),
            "no plan yet is a stall"
        );
    }

    #[test]
    fn nan_or_empty_depth_is_invalid() {
        let mut depth = DepthMap::zeros(4, 5);
        depth.depth_m.fill(1.5);
        assert_eq!(depth_failure(&depth, 0.5), None);
        depth.depth_m[[2, 3]] = f32::NAN;
        assert_eq!(depth_failure(&depth, 0.5), Some(Failsafe::InvalidDepth));
        depth.depth_m.fill(1.5);
        depth.sigma_m[[0, 0]] = f32::INFINITY;
        assert_eq!(
            depth_failure(&depth, 0.5),
            Some(Failsafe::InvalidDepth),
            "sigma counts too"
        );
        depth.sigma_m.fill(0.1);
        depth.depth_m.slice_mut(ndarray::s![..3, ..]).fill(0.0);
        assert_eq!(
            depth_failure(&depth, 0.5),
            Some(Failsafe::InvalidDepth),
            "5 of 20 valid < 50 %"
        );
        assert_eq!(depth_failure(&depth, 0.25), None);
    }
}
