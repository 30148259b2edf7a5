//! Software in the loop (feature `onboard`): the unmodified `asternav-onboard` flies the
//! simulated vehicle over its real interfaces, optionally under injected faults.
//!
//! The simulator plays the two peers the runtime has on a drone:
//! - the **camera**: each rendered frame goes out as an `ANFR` message on a Zenoh key that
//!   the runtime subscribes to (`--camera zenoh:KEY`), f32 so the runtime sees exactly the
//!   pixels the in-process mode sees;
//! - the **autopilot**: an ArduCopter armed in GUIDED on MAVLink over UDP loopback, which
//!   heartbeats and takes the runtime's `SET_POSITION_TARGET_LOCAL_NED` setpoints.
//!
//! The runtime runs in real time, so the flight loop does too: [`Pilot::command`] waits until
//! the tick is due on the wall clock. How the flight's clock keeps pace with the runtime is
//! the [`Pacing`]: in real time a plan that comes late is a tick late, as on a drone; in
//! lockstep each tick also waits (up to [`LOCKSTEP_LIMIT`]) for the setpoint planned from the
//! previous tick's frame, and the clock stretches instead, so a loaded machine slows the
//! flight rather than changing it. The runtime is started once and reused for every
//! flight (restarted after an injected SIGTERM); it is ready when its own `<prefix>/state`
//! telemetry says the camera is up and setpoints are going out. Before each flight the
//! autopilot leaves GUIDED and comes back, and the runtime starts its planner afresh on that
//! engagement, as the in-process pilot does at each flight's start.
//!
//! Faults ([`super::faults`]) start and end on the flight's ticks, so their timing is good to
//! one tick; the flight log records when each one really started and ended. The log
//! ([`SitlFlightLog`]) also holds every setpoint datagram that reached the autopilot's socket
//! with its wall time and fate, and what the autopilot flew at each tick. Over the whole
//! session ([`SitlSessionLog`]) the pilot samples the runtime's resident memory and keeps
//! every `<prefix>/stats` message, for soak runs.

mod peers;

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom};
use std::net::TcpListener;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use ndarray::{Array2, ArrayView2, s};
use serde::Serialize;
use zenoh::Wait;

use self::peers::{Autopilot, CameraPeer, Flood, Monitor, RuntimeReports, lock};
use super::faults::{Fault, FaultKind};
use super::flight::{FlightError, Pilot};
use super::render::RenderedFrame;
use crate::onboard::camera::unix_now_ns;
use crate::onboard::config::{CameraSource, OnboardConfig};
use crate::onboard::mavlink_link::CopterMode;
use crate::planner::VelocityCommand;
use crate::wire::{FrameEncoding, FrameHeader, encode_frame};

const READY_POLL: Duration = Duration::from_millis(50);
/// Longest wait for the runtime to exit after SIGINT or SIGTERM.
const STOP_LIMIT: Duration = Duration::from_secs(10);
/// `nan-frames` spoils a block this many pixels square at the centre: a small blemish
/// that the runtime must catch as surely as a whole frame of NaN.
const NAN_BLOCK_PX: usize = 8;
/// Longest lockstep wait for the runtime's plan of a frame: past it, the tick goes on without
/// the plan, as a real autopilot would (the runtime's fail-safes hold after 0.2–0.3 s).
pub const LOCKSTEP_LIMIT: Duration = Duration::from_secs(1);
/// How often a lockstep wait looks for the plan.
const LOCKSTEP_POLL: Duration = Duration::from_millis(1);

/// In lockstep, the least age at which the runtime may call a frame or a plan stale, s: a
/// tick can take far longer on the wall clock than the 50 ms it stands for (its render plus
/// up to [`LOCKSTEP_LIMIT`] of waiting), and the runtime judges staleness on the wall clock.
const LOCKSTEP_STALE_S: f64 = 2.0;

/// How long the runtime may take to report each half of a re-engagement between flights.
const REENGAGE_LIMIT: Duration = Duration::from_secs(5);

/// How the flight's clock keeps pace with the runtime.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pacing {
    /// Ticks fall due on the wall clock whatever the runtime does: a late plan flies a tick
    /// late, and a late tick is caught up. The runtime's own timing is under test.
    #[default]
    RealTime,
    /// Each tick also waits for the plan of the frame before it, and time lost in a tick is
    /// not caught up: the flight is the in-process mode's, at whatever speed the runtime
    /// keeps.
    Lockstep,
}

/// Where the runtime is, how long it may take to come up, and what goes wrong.
#[derive(Debug, Clone)]
pub struct SitlOptions {
    /// The `asternav-onboard` binary.
    pub onboard_binary: PathBuf,
    /// Longest wait for the runtime to report ready, s.
    pub startup_timeout_s: f64,
    /// Where the runtime's log (stderr) goes; its config and final stats go beside it.
    pub log_path: PathBuf,
    /// Faults injected into every flight.
    pub faults: Vec<Fault>,
    /// Seeds the random parts of faults (which datagrams are lost, the flood's garbage).
    pub fault_seed: u64,
    /// The program that plays the telemetry subscriber of `zenoh-peer-gone`, run as
    /// `PROGRAM peer --connect ENDPOINT --key KEYEXPR --count-file FILE` (`asternav-sim`).
    pub peer_program: Option<PathBuf>,
    /// How often the runtime's resident memory is sampled, s.
    pub monitor_period_s: f64,
    /// How the flight's clock keeps pace with the runtime.
    pub pacing: Pacing,
}

/// What became of a setpoint datagram that reached the autopilot's socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SetpointFate {
    /// The autopilot took it.
    Accepted,
    /// Lost on the way (injected `mavlink-loss`).
    Lost,
    /// It arrived while the autopilot was rebooting.
    Ignored,
}

/// One setpoint datagram as the autopilot saw it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SetpointEvent {
    /// Wall time of its arrival on the flight's clock (flight time 0 = the flight's start), s.
    pub wall_s: f64,
    /// Body-frame velocity forward, right, down, m/s.
    pub frd_mps: [f32; 3],
    /// What became of it.
    pub fate: SetpointFate,
}

/// One tick of the flight as the autopilot flew it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TickEvent {
    /// Flight time, s (negative during the warm-up).
    pub t_s: f64,
    /// Wall time on the flight's clock when the tick was taken, s.
    pub wall_s: f64,
    /// The newest setpoint accepted since the previous tick, if any.
    pub setpoint_frd_mps: Option<[f32; 3]>,
    /// Wall time since the newest setpoint accepted in this flight, s (`None`: none yet).
    pub setpoint_age_s: Option<f64>,
    /// In lockstep, how long the tick waited for the runtime's plan of the last frame, s.
    pub plan_wait_s: f64,
}

/// When a fault was really in force.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FaultEvent {
    /// The fault as specified.
    pub fault: Fault,
    /// Wall time on the flight's clock at which it was applied, s (`None`: the flight ended
    /// before its start).
    pub started_wall_s: Option<f64>,
    /// Wall time at which it was lifted, s (`None`: never started; instantaneous faults end
    /// when they start).
    pub ended_wall_s: Option<f64>,
}

/// How the runtime ended after an injected SIGTERM.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RuntimeExit {
    /// Wall time on the flight's clock of the signal, s.
    pub signalled_wall_s: f64,
    /// Wall time at which its exit was seen, s (`None`: it had not exited within 10 s).
    pub exited_wall_s: Option<f64>,
    /// Its exit status, when it exited.
    pub exit_code: Option<i32>,
    /// The signal that killed it, when one did.
    pub killed_by_signal: Option<i32>,
    /// Its final stats (`--stats-out`), when it wrote them.
    pub final_stats: Option<serde_json::Value>,
}

/// Everything one flight's peers saw.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SitlFlightLog {
    /// Session time (since the pilot started) of the flight's time 0, s.
    pub epoch_session_s: f64,
    /// Each tick, warm-up included.
    pub ticks: Vec<TickEvent>,
    /// Every setpoint datagram that reached the autopilot's socket.
    pub setpoints: Vec<SetpointEvent>,
    /// The faults and when they were in force.
    pub faults: Vec<FaultEvent>,
    /// Frames published to the runtime.
    pub frames_published: u64,
    /// In lockstep, ticks that went on without their plan after [`LOCKSTEP_LIMIT`].
    pub plans_missed: u64,
    /// Autopilot heartbeats due in this flight (not rebooting).
    pub heartbeats: u64,
    /// Of those, lost to injected `mavlink-loss`.
    pub heartbeats_lost: u64,
    /// Garbage messages the `zenoh-flood` peer published.
    pub flood_messages: u64,
    /// Telemetry samples the `zenoh-peer-gone` peer received before it vanished.
    pub telemetry_peer_samples: Option<u64>,
    /// How the runtime ended, after an injected SIGTERM.
    pub runtime_exit: Option<RuntimeExit>,
}

/// The runtime's resident memory at one moment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RssSample {
    /// Session time, s.
    pub session_s: f64,
    /// The runtime process it was read from.
    pub pid: u32,
    /// `VmRSS` of `/proc/PID/status`, KiB.
    pub rss_kib: u64,
    /// `RssAnon` of `/proc/PID/status`, KiB: the heap and stacks, without the mapped
    /// library and model pages that the kernel may drop and read back under memory pressure.
    pub anon_kib: u64,
}

/// One `<prefix>/stats` message of the runtime.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatsSample {
    /// Session time of its arrival, s.
    pub session_s: f64,
    /// The message as published (docs/telemetry.md).
    pub stats: serde_json::Value,
}

/// The whole session: the runtime's memory and stats over time, its log and how it ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SitlSessionLog {
    /// Wall time from the pilot's start to the runtime's exit, s.
    pub session_s: f64,
    /// Runtime processes started (more than one after an injected SIGTERM).
    pub runtime_starts: u32,
    /// Session time at which each runtime reported ready, s.
    pub ready_session_s: Vec<f64>,
    /// Resident memory, every `monitor_period_s`.
    pub rss: Vec<RssSample>,
    /// Every stats message received.
    pub stats: Vec<StatsSample>,
    /// Setpoints the autopilot accepted over the session.
    pub setpoints_accepted: u64,
    /// The last runtime's exit status.
    pub exit_code: Option<i32>,
    /// The last runtime's final stats (`--stats-out`).
    pub final_stats: Option<serde_json::Value>,
    /// The runtime log's size, bytes, and lines.
    pub log_bytes: u64,
    /// Lines in the runtime log.
    pub log_lines: u64,
}

/// Seconds from `earlier` to `later`, negative when `later` comes first.
fn seconds_between(earlier: Instant, later: Instant) -> f64 {
    match later.checked_duration_since(earlier) {
        Some(after) => after.as_secs_f64(),
        None => -earlier.duration_since(later).as_secs_f64(),
    }
}

/// A fault of the current flight and when it was in force.
#[derive(Debug, Clone, Copy)]
struct FaultState {
    fault: Fault,
    started: Option<Instant>,
    ended: Option<Instant>,
}

impl FaultState {
    fn active(&self) -> bool {
        self.started.is_some() && self.ended.is_none()
    }
}

/// What the camera sends while faults are in force.
#[derive(Debug, Clone, Copy, PartialEq)]
enum CameraEffect {
    Normal,
    Silent,
    Nan,
    Constant(f32),
}

/// The current flight's faults and the peers they brought.
#[derive(Default)]
struct FlightState {
    faults: Vec<FaultState>,
    ticks: Vec<TickEvent>,
    frames_published: u64,
    flood: Option<Flood>,
    flood_messages: u64,
    peer: Option<(Child, PathBuf)>,
    telemetry_peer_samples: Option<u64>,
    runtime_exit: Option<RuntimeExit>,
    /// The wall-clock instant of flight time 0, and the flight time it was taken at.
    epoch: Option<(Instant, f64)>,
    /// The Unix time of flight time 0, ns: in lockstep, frames are stamped in flight time.
    epoch_unix_ns: u64,
    /// The wall time lockstep has added to the flight's ticks so far.
    lockstep_lag: Duration,
    /// In lockstep, the frame whose plan the next tick waits for.
    awaited: Option<AwaitedPlan>,
    plans_missed: u64,
}

/// A frame published in lockstep, and what the runtime must answer to it.
#[derive(Debug, Clone, Copy)]
struct AwaitedPlan {
    capture_time_unix_ns: u64,
    published_at: Instant,
}

/// `asternav-onboard` in a child process, flying through Zenoh and MAVLink.
pub struct SitlPilot {
    options: SitlOptions,
    child: Child,
    runtime_starts: u32,
    ready_session_s: Vec<f64>,
    stats_out: PathBuf,
    /// SIGTERM was injected; the runtime is exiting or gone.
    terminated: bool,
    autopilot: Autopilot,
    camera: Option<CameraPeer>,
    monitor: Monitor,
    reports: RuntimeReports,
    locator: String,
    prefix: String,
    frame_key: String,
    /// Where the runtime itself listens, when a fault needs a second peer to reach it.
    runtime_listener: Option<String>,
    config_path: PathBuf,
    encoded: Vec<u8>,
    scratch: Array2<f32>,
    sequence: u64,
    size: (usize, usize),
    session_start: Instant,
    flight: FlightState,
    /// A failure while restoring the setup between flights, reported by the next tick.
    deferred: Option<FlightError>,
}

impl std::fmt::Debug for SitlPilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SitlPilot")
            .field("pid", &self.child.id())
            .field("sequence", &self.sequence)
            .field("faults", &self.options.faults)
            .finish_non_exhaustive()
    }
}

fn free_tcp_port() -> Result<u16, FlightError> {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .map(|address| address.port())
        .map_err(|e| FlightError::Pilot(format!("no free loopback TCP port: {e}")))
}

fn absolute(path: &Path) -> Result<PathBuf, FlightError> {
    std::path::absolute(path).map_err(|e| FlightError::Pilot(format!("{}: {e}", path.display())))
}

/// Sends `signal` (a name such as `INT`) to a process, through kill(1) since the crate
/// forbids unsafe code.
fn send_signal(pid: u32, signal: &str) {
    let _ = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(pid.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
}

fn wait_exit(child: &mut Child, limit: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + limit;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return Some(status),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
            _ => return None,
        }
    }
}

fn read_stats(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

impl SitlPilot {
    /// Starts the runtime on `config` (perception, planner and control as configured; camera,
    /// link and telemetry pointed at this simulator) for frames of `size` = (rows, columns),
    /// and waits until it is ready.
    pub fn start(
        config: &OnboardConfig,
        size: (usize, usize),
        options: &SitlOptions,
    ) -> Result<Self, FlightError> {
        let needs_runtime_listener = options.faults.iter().any(|fault| {
            matches!(
                fault.kind,
                FaultKind::ZenohFlood { .. } | FaultKind::ZenohPeerGone
            )
        });
        if options
            .faults
            .iter()
            .any(|f| f.kind == FaultKind::ZenohPeerGone)
            && options.peer_program.is_none()
        {
            return Err(FlightError::Params(
                "zenoh-peer-gone needs a peer program (asternav-sim)".to_owned(),
            ));
        }
        if !(options.monitor_period_s.is_finite() && options.monitor_period_s >= 0.05) {
            return Err(FlightError::Params(format!(
                "monitor_period_s = {} must be at least 0.05 s",
                options.monitor_period_s
            )));
        }
        let session_start = Instant::now();
        let (autopilot, mavlink_port) = Autopilot::start(options.fault_seed)?;
        let locator = format!("tcp/127.0.0.1:{}", free_tcp_port()?);
        let prefix = format!("asternav-sim/{}", std::process::id());
        let frame_key = format!("{prefix}/camera");
        let reports = RuntimeReports::default();
        let camera = CameraPeer::open(&locator, &frame_key, &prefix, &reports, session_start)?;
        let runtime_listener = if needs_runtime_listener {
            Some(format!("tcp/127.0.0.1:{}", free_tcp_port()?))
        } else {
            None
        };

        let mut runtime = config.clone();
        runtime.camera.source = CameraSource::Zenoh(frame_key.clone());
        runtime.mavlink.url = format!("udpout:127.0.0.1:{mavlink_port}");
        runtime.telemetry.enabled = true;
        runtime.telemetry.prefix.clone_from(&prefix);
        runtime.telemetry.listen = runtime_listener.iter().cloned().collect();
        runtime.telemetry.connect = vec![locator.clone()];
        if options.pacing == Pacing::Lockstep {
            // Otherwise a slow tick would make the runtime hold on a plan that is on time in
            // flight time, which the in-process pilot never does.
            let control = &mut runtime.control;
            control.perception_timeout_s = control.perception_timeout_s.max(LOCKSTEP_STALE_S);
            let camera = &mut runtime.camera;
            camera.stall_timeout_s = camera.stall_timeout_s.max(LOCKSTEP_STALE_S);
            camera.reopen_after_s = camera.reopen_after_s.max(camera.stall_timeout_s);
        }
        runtime.perception.model = absolute(&runtime.perception.model)?;
        if let Some(bank) = &runtime.optics.bank {
            runtime.optics.bank = Some(absolute(bank)?);
        }
        let text = toml::to_string(&runtime)
            .map_err(|e| FlightError::Pilot(format!("writing the runtime config: {e}")))?;
        let config_path = options.log_path.with_extension("toml");
        std::fs::write(&config_path, text)
            .map_err(|e| FlightError::Pilot(format!("{}: {e}", config_path.display())))?;
        let stats_out = options.log_path.with_extension("stats-1.json");
        let child = spawn_runtime(options, &config_path, &stats_out, false)?;
        let monitor = Monitor::start(
            Duration::from_secs_f64(options.monitor_period_s),
            session_start,
        );
        monitor.pid.store(child.id(), Ordering::Release);
        let mut pilot = Self {
            options: options.clone(),
            child,
            runtime_starts: 1,
            ready_session_s: Vec::new(),
            stats_out,
            terminated: false,
            autopilot,
            camera: Some(camera),
            monitor,
            reports,
            locator,
            prefix,
            frame_key,
            runtime_listener,
            config_path,
            encoded: Vec::new(),
            scratch: Array2::zeros(size),
            sequence: 0,
            size,
            session_start,
            flight: FlightState::default(),
            deferred: None,
        };
        pilot.wait_ready()?;
        Ok(pilot)
    }

    /// Publishes blank frames until the runtime's telemetry says its camera is up and its
    /// setpoints go out; each flight's frames then start at its first tick (after any
    /// warm-up ticks).
    fn wait_ready(&mut self) -> Result<(), FlightError> {
        let session = match &self.camera {
            Some(camera) => camera.session.clone(),
            None => return Err(FlightError::Pilot("no Zenoh session".to_owned())),
        };
        let state_key = format!("{}/state", self.prefix);
        let state = session
            .declare_subscriber(state_key.clone())
            .with(zenoh::handlers::RingChannel::new(4))
            .wait()
            .map_err(|e| FlightError::Pilot(format!("subscribing to {state_key}: {e}")))?;
        let timeout = self.options.startup_timeout_s;
        let deadline = Instant::now() + Duration::from_secs_f64(timeout);
        let blank = Array2::<f32>::zeros(self.size);
        loop {
            self.check_alive()?;
            while let Ok(Some(sample)) = state.try_recv() {
                let payload = sample.payload().to_bytes();
                let ready =
                    serde_json::from_slice::<serde_json::Value>(&payload).is_ok_and(|state| {
                        state["camera"] == "ok" && state["sending_setpoints"] == true
                    });
                if ready {
                    let _ = state.undeclare().wait();
                    self.ready_session_s
                        .push(self.session_start.elapsed().as_secs_f64());
                    return Ok(());
                }
            }
            if Instant::now() > deadline {
                return Err(self.failure(&format!("the runtime was not ready after {timeout} s")));
            }
            self.publish(&blank.view(), unix_now_ns())?;
            std::thread::sleep(READY_POLL);
        }
    }

    /// Starts a new runtime after an injected SIGTERM ended the last one.
    fn restart(&mut self) -> Result<(), FlightError> {
        self.runtime_starts += 1;
        self.stats_out = self
            .options
            .log_path
            .with_extension(format!("stats-{}.json", self.runtime_starts));
        self.child = spawn_runtime(&self.options, &self.config_path, &self.stats_out, true)?;
        self.monitor.pid.store(self.child.id(), Ordering::Release);
        self.terminated = false;
        self.wait_ready()
    }

    /// Takes the autopilot out of GUIDED (to LOITER) and back in before each flight, as a
    /// pilot would, waiting each time until the runtime's `<prefix>/cmd` shows it saw the
    /// change. The runtime starts its planner afresh on the new engagement, as the in-process
    /// pilot does at each flight's start.
    fn reengage(&mut self) -> Result<(), FlightError> {
        for (mode, sending) in [(CopterMode::Loiter, false), (CopterMode::Guided, true)] {
            *lock(&self.reports.newest_plan) = None;
            self.autopilot.set_mode(mode);
            let deadline = Instant::now() + REENGAGE_LIMIT;
            while lock(&self.reports.newest_plan).is_none_or(|plan| plan.sent != sending) {
                if Instant::now() >= deadline {
                    return Err(self.failure(&format!(
                        "the runtime did not report the autopilot's switch to {} within {} s",
                        mode.name(),
                        REENGAGE_LIMIT.as_secs()
                    )));
                }
                std::thread::sleep(LOCKSTEP_POLL);
            }
        }
        Ok(())
    }

    /// Setpoints the autopilot accepted so far, over the session.
    pub fn setpoints_received(&self) -> u64 {
        lock(&self.autopilot.book).accepted_total
    }

    /// Ends the flight's faults (the camera peer back, the link clean, extra peers gone) and
    /// returns what its peers saw. Call it after each flight.
    pub fn take_flight_log(&mut self) -> Result<SitlFlightLog, FlightError> {
        let restored = self.end_faults();
        self.settle_termination();
        let epoch = self.flight.epoch;
        let wall =
            |at: Instant| epoch.map_or(0.0, |(instant, t_s)| t_s + seconds_between(instant, at));
        let book = lock(&self.autopilot.book);
        let setpoints = book
            .arrivals
            .iter()
            .map(|&(at, frd_mps, fate)| SetpointEvent {
                wall_s: wall(at),
                frd_mps,
                fate,
            })
            .collect();
        let log = SitlFlightLog {
            epoch_session_s: epoch.map_or(0.0, |(instant, t_s)| {
                seconds_between(self.session_start, instant) - t_s
            }),
            ticks: std::mem::take(&mut self.flight.ticks),
            setpoints,
            faults: self
                .flight
                .faults
                .iter()
                .map(|state| FaultEvent {
                    fault: state.fault,
                    started_wall_s: state.started.map(wall),
                    ended_wall_s: state.ended.map(wall),
                })
                .collect(),
            frames_published: self.flight.frames_published,
            plans_missed: self.flight.plans_missed,
            heartbeats: book.heartbeats,
            heartbeats_lost: book.heartbeats_lost,
            flood_messages: self.flight.flood_messages,
            telemetry_peer_samples: self.flight.telemetry_peer_samples,
            runtime_exit: self.flight.runtime_exit.take(),
        };
        drop(book);
        restored.map(|()| log)
    }

    /// Stops the runtime the way systemd does (SIGINT, then a bounded wait) and returns the
    /// session's log; the runtime's log stays at the configured path.
    pub fn finish(mut self) -> Result<SitlSessionLog, FlightError> {
        let restored = self.end_faults();
        self.settle_termination();
        let status = self.stop_runtime();
        self.autopilot.stop();
        self.monitor.stop();
        if let Some(camera) = self.camera.take() {
            camera.close();
        }
        let _ = std::fs::remove_file(&self.config_path);
        let (log_bytes, log_lines) = std::fs::read(&self.options.log_path)
            .map(|text| (text.len() as u64, count_lines(&text)))
            .unwrap_or((0, 0));
        let log = SitlSessionLog {
            session_s: self.session_start.elapsed().as_secs_f64(),
            runtime_starts: self.runtime_starts,
            ready_session_s: std::mem::take(&mut self.ready_session_s),
            rss: std::mem::take(&mut *lock(&self.monitor.rss)),
            stats: std::mem::take(&mut *lock(&self.reports.stats)),
            setpoints_accepted: lock(&self.autopilot.book).accepted_total,
            exit_code: status.as_ref().ok().and_then(|s| s.code()),
            final_stats: read_stats(&self.stats_out),
            log_bytes,
            log_lines,
        };
        restored?;
        match status {
            Ok(status) if status.success() => Ok(log),
            Ok(status) => Err(self.failure(&format!("the runtime exited with {status}"))),
            Err(e) => Err(e),
        }
    }

    /// SIGINT and a bounded wait, unless the runtime has exited already.
    fn stop_runtime(&mut self) -> Result<ExitStatus, FlightError> {
        if let Ok(Some(status)) = self.child.try_wait() {
            return Ok(status);
        }
        send_signal(self.child.id(), "INT");
        match wait_exit(&mut self.child, STOP_LIMIT) {
            Some(status) => Ok(status),
            None => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                Err(self.failure("the runtime did not stop within 10 s of SIGINT"))
            }
        }
    }

    fn check_alive(&mut self) -> Result<(), FlightError> {
        if self.terminated {
            return Ok(());
        }
        match self.child.try_wait() {
            Ok(None) => Ok(()),
            Ok(Some(status)) => Err(self.failure(&format!("the runtime exited with {status}"))),
            Err(e) => Err(self.failure(&format!("cannot poll the runtime: {e}"))),
        }
    }

    /// An error with the last lines of the runtime's log.
    fn failure(&self, what: &str) -> FlightError {
        FlightError::Pilot(format!(
            "{what}; its log ({}) ends:\n{}",
            self.options.log_path.display(),
            log_tail(&self.options.log_path, 2000)
        ))
    }

    /// The flight's clock: flight time 0 is the flight's start, in wall seconds.
    fn wall_s(&self, at: Instant) -> f64 {
        self.flight
            .epoch
            .map_or(0.0, |(instant, t_s)| t_s + seconds_between(instant, at))
    }

    /// The capture time a frame taken at flight time `t_s` carries: the wall clock in real
    /// time; in lockstep the flight's own clock, so the runtime's planner steps by exactly
    /// the flight's ticks however long each one took. Stamps never run ahead of the wall
    /// clock, so they rise from flight to flight.
    fn capture_time_unix_ns(&self, t_s: f64) -> u64 {
        match (self.options.pacing, self.flight.epoch) {
            (Pacing::Lockstep, Some((_, epoch_t_s))) => {
                let since_epoch_ns = ((t_s - epoch_t_s).max(0.0) * 1e9).round() as u64;
                self.flight.epoch_unix_ns + since_epoch_ns
            }
            _ => unix_now_ns(),
        }
    }

    fn publish(
        &mut self,
        image: &ArrayView2<'_, f32>,
        capture_time_unix_ns: u64,
    ) -> Result<(), FlightError> {
        let (rows, cols) = image.dim();
        if (rows, cols) != self.size {
            return Err(FlightError::Pilot(format!(
                "frame is {rows}x{cols}, the runtime expects {}x{}",
                self.size.0, self.size.1
            )));
        }
        let Some(camera) = &self.camera else {
            return Ok(());
        };
        self.sequence += 1;
        let header = FrameHeader {
            width: cols as u16,
            height: rows as u16,
            encoding: FrameEncoding::F32,
            sequence: self.sequence,
            capture_time_unix_ns,
        };
        encode_frame(&header, image, &mut self.encoded);
        camera
            .publisher
            .put(self.encoded.as_slice())
            .wait()
            .map_err(|e| FlightError::Pilot(format!("publishing a frame: {e}")))?;
        if self.options.pacing == Pacing::Lockstep && self.flight.epoch.is_some() {
            self.flight.awaited = Some(AwaitedPlan {
                capture_time_unix_ns,
                published_at: Instant::now(),
            });
        }
        Ok(())
    }

    /// Waits until the runtime has answered `awaited`: its `<prefix>/cmd` report names the
    /// frame, and the setpoint it says it sent has reached the autopilot (whatever its fate
    /// there). Returns whether it answered within [`LOCKSTEP_LIMIT`].
    fn wait_for_plan(&self, awaited: AwaitedPlan) -> bool {
        let deadline = awaited.published_at + LOCKSTEP_LIMIT;
        loop {
            let plan = *lock(&self.reports.newest_plan);
            if let Some(plan) =
                plan.filter(|p| p.capture_time_unix_ns == awaited.capture_time_unix_ns)
            {
                let sent = [plan.forward_mps, plan.right_mps, plan.down_mps];
                let arrived = || {
                    lock(&self.autopilot.book)
                        .arrivals
                        .iter()
                        .rev()
                        .take_while(|(at, _, _)| *at >= awaited.published_at)
                        .any(|(_, frd, _)| *frd == sent)
                };
                if !plan.sent || arrived() {
                    return true;
                }
            }
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(LOCKSTEP_POLL);
        }
    }

    /// What the camera sends now: silence beats spoiled frames, NaN beats constant ones.
    fn camera_effect(&self) -> CameraEffect {
        let mut effect = CameraEffect::Normal;
        for state in self.flight.faults.iter().filter(|state| state.active()) {
            let this = match state.fault.kind {
                FaultKind::CameraFreeze | FaultKind::CameraDisconnect => CameraEffect::Silent,
                FaultKind::NanFrames => CameraEffect::Nan,
                FaultKind::ConstantFrames { value } => CameraEffect::Constant(value),
                _ => continue,
            };
            let rank = |e: CameraEffect| match e {
                CameraEffect::Normal => 0,
                CameraEffect::Constant(_) => 1,
                CameraEffect::Nan => 2,
                CameraEffect::Silent => 3,
            };
            if rank(this) > rank(effect) {
                effect = this;
            }
        }
        effect
    }

    /// Starts and ends the flight's faults due at flight time `t_s`.
    fn update_faults(&mut self, t_s: f64) -> Result<(), FlightError> {
        for index in 0..self.flight.faults.len() {
            let state = self.flight.faults[index];
            if state.started.is_none() && t_s >= state.fault.start_s {
                self.start_fault(index)?;
            }
            let state = self.flight.faults[index];
            if state.active() && t_s >= state.fault.end_s() {
                self.end_fault(index)?;
            }
        }
        Ok(())
    }

    fn start_fault(&mut self, index: usize) -> Result<(), FlightError> {
        let fault = self.flight.faults[index].fault;
        self.flight.faults[index].started = Some(Instant::now());
        match fault.kind {
            FaultKind::CameraFreeze | FaultKind::NanFrames | FaultKind::ConstantFrames { .. } => {}
            FaultKind::CameraDisconnect => {
                if let Some(camera) = self.camera.take() {
                    camera.close();
                }
            }
            FaultKind::MavlinkLoss { fraction } => self.autopilot.faults.set_loss(fraction),
            FaultKind::AutopilotReboot => {
                self.autopilot
                    .faults
                    .rebooting
                    .store(true, Ordering::Release);
            }
            FaultKind::ZenohFlood { rate_hz } => {
                let endpoint = self.runtime_endpoint()?;
                let seed = self.options.fault_seed.wrapping_add(2 + index as u64);
                self.flight.flood = Some(Flood::start(
                    endpoint,
                    self.frame_key.clone(),
                    rate_hz,
                    seed,
                    self.size,
                ));
            }
            FaultKind::ZenohPeerGone => self.start_telemetry_peer()?,
            FaultKind::Sigterm => {
                send_signal(self.child.id(), "TERM");
                self.terminated = true;
                let now = Instant::now();
                self.flight.runtime_exit = Some(RuntimeExit {
                    signalled_wall_s: self.wall_s(now),
                    exited_wall_s: None,
                    exit_code: None,
                    killed_by_signal: None,
                    final_stats: None,
                });
                self.flight.faults[index].ended = Some(now);
            }
        }
        Ok(())
    }

    fn end_fault(&mut self, index: usize) -> Result<(), FlightError> {
        let fault = self.flight.faults[index].fault;
        self.flight.faults[index].ended = Some(Instant::now());
        match fault.kind {
            FaultKind::CameraFreeze
            | FaultKind::NanFrames
            | FaultKind::ConstantFrames { .. }
            | FaultKind::Sigterm => {}
            FaultKind::CameraDisconnect => {
                if self.camera.is_none() {
                    self.camera = Some(CameraPeer::open(
                        &self.locator,
                        &self.frame_key,
                        &self.prefix,
                        &self.reports,
                        self.session_start,
                    )?);
                }
            }
            FaultKind::MavlinkLoss { .. } => self.autopilot.faults.set_loss(0.0),
            FaultKind::AutopilotReboot => {
                self.autopilot
                    .faults
                    .rebooting
                    .store(false, Ordering::Release);
            }
            FaultKind::ZenohFlood { .. } => {
                if let Some(flood) = self.flight.flood.take() {
                    self.flight.flood_messages += flood.stop()?;
                }
            }
            FaultKind::ZenohPeerGone => {
                if let Some((mut peer, count_file)) = self.flight.peer.take() {
                    // SIGKILL: the peer vanishes without closing its session.
                    let _ = peer.kill();
                    let _ = peer.wait();
                    self.flight.telemetry_peer_samples = std::fs::read_to_string(&count_file)
                        .ok()
                        .and_then(|text| text.trim().parse().ok());
                    let _ = std::fs::remove_file(count_file);
                }
            }
        }
        Ok(())
    }

    /// Lifts every fault still in force; the first failure is returned after all are tried.
    fn end_faults(&mut self) -> Result<(), FlightError> {
        let mut first = None;
        for index in 0..self.flight.faults.len() {
            if self.flight.faults[index].active()
                && let Err(e) = self.end_fault(index)
            {
                first.get_or_insert(e);
            }
        }
        first.map_or(Ok(()), Err)
    }

    fn runtime_endpoint(&self) -> Result<String, FlightError> {
        self.runtime_listener
            .clone()
            .ok_or_else(|| FlightError::Pilot("the runtime has no Zenoh listener".to_owned()))
    }

    fn start_telemetry_peer(&mut self) -> Result<(), FlightError> {
        let endpoint = self.runtime_endpoint()?;
        let program = self.options.peer_program.clone().ok_or_else(|| {
            FlightError::Params("zenoh-peer-gone needs a peer program".to_owned())
        })?;
        let count_file = self.options.log_path.with_extension("peer-count");
        let peer = Command::new(&program)
            .arg("peer")
            .arg("--connect")
            .arg(&endpoint)
            .arg("--key")
            .arg(format!("{}/**", self.prefix))
            .arg("--count-file")
            .arg(&count_file)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| FlightError::Pilot(format!("{}: {e}", program.display())))?;
        self.flight.peer = Some((peer, count_file));
        Ok(())
    }

    /// After an injected SIGTERM, records the runtime's exit once it is seen.
    fn poll_termination(&mut self, limit: Duration) {
        let Some(exit) = &self.flight.runtime_exit else {
            return;
        };
        if exit.exited_wall_s.is_some() {
            return;
        }
        let Some(status) = wait_exit(&mut self.child, limit) else {
            return;
        };
        let exited_wall_s = self.wall_s(Instant::now());
        let final_stats = read_stats(&self.stats_out);
        if let Some(exit) = &mut self.flight.runtime_exit {
            exit.exited_wall_s = Some(exited_wall_s);
            exit.exit_code = status.code();
            exit.killed_by_signal = status.signal();
            exit.final_stats = final_stats;
        }
    }

    /// At the end of a flight with SIGTERM: waits (bounded) for the exit, then kills a
    /// runtime that ignored the signal.
    fn settle_termination(&mut self) {
        if !self.terminated {
            return;
        }
        self.poll_termination(STOP_LIMIT);
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    /// Prepares the next flight: its faults pending, the autopilot's record empty.
    fn reset_flight(&mut self) {
        if let Err(e) = self.end_faults() {
            self.deferred.get_or_insert(e);
        }
        self.settle_termination();
        self.flight = FlightState {
            faults: self
                .options
                .faults
                .iter()
                .map(|&fault| FaultState {
                    fault,
                    started: None,
                    ended: None,
                })
                .collect(),
            ..FlightState::default()
        };
    }
}

/// Lines in a log (its newline count, plus one for an unterminated last line).
fn count_lines(text: &[u8]) -> u64 {
    let newlines = text.iter().filter(|&&b| b == b'\n').count() as u64;
    newlines + u64::from(text.last().is_some_and(|&b| b != b'\n'))
}

fn spawn_runtime(
    options: &SitlOptions,
    config_path: &Path,
    stats_out: &Path,
    append_log: bool,
) -> Result<Child, FlightError> {
    let log = OpenOptions::new()
        .create(true)
        .write(true)
        .append(append_log)
        .truncate(!append_log)
        .open(&options.log_path)
        .map_err(|e| FlightError::Pilot(format!("{}: {e}", options.log_path.display())))?;
    let _ = std::fs::remove_file(stats_out);
    Command::new(&options.onboard_binary)
        .arg("-c")
        .arg(config_path)
        .arg("--stats-out")
        .arg(stats_out)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .map_err(|e| FlightError::Pilot(format!("{}: {e}", options.onboard_binary.display())))
}

impl Pilot for SitlPilot {
    /// The runtime itself is re-engaged at the flight's first tick ([`Self::reengage`]),
    /// where an error can be returned.
    fn begin_flight(&mut self) {
        self.reset_flight();
        self.autopilot.begin_flight();
    }

    fn command(&mut self, t_s: f64) -> Result<Option<VelocityCommand>, FlightError> {
        if let Some(e) = self.deferred.take() {
            return Err(e);
        }
        if self.flight.epoch.is_none() {
            if self.terminated {
                self.restart()?;
                self.autopilot.begin_flight();
            }
            self.reengage()?;
        }
        let now = Instant::now();
        if self.flight.epoch.is_none() {
            self.flight.epoch = Some((now, t_s));
            self.flight.epoch_unix_ns = unix_now_ns();
        }
        let (epoch, epoch_t_s) = self.flight.epoch.unwrap_or((now, t_s));
        let due =
            epoch + Duration::from_secs_f64((t_s - epoch_t_s).max(0.0)) + self.flight.lockstep_lag;
        if let Some(wait) = due.checked_duration_since(now) {
            std::thread::sleep(wait);
        }
        let mut plan_wait_s = 0.0;
        if self.options.pacing == Pacing::Lockstep {
            if let Some(awaited) = self.flight.awaited.take() {
                let waiting = Instant::now();
                if !self.wait_for_plan(awaited) {
                    self.flight.plans_missed += 1;
                }
                plan_wait_s = waiting.elapsed().as_secs_f64();
            }
            self.flight.lockstep_lag += Instant::now().saturating_duration_since(due);
        }
        self.update_faults(t_s)?;
        self.poll_termination(Duration::ZERO);
        self.check_alive()?;
        let taken = Instant::now();
        let (command, last_accepted) = {
            let mut book = lock(&self.autopilot.book);
            (book.pending.take(), book.last_accepted)
        };
        self.flight.ticks.push(TickEvent {
            t_s,
            wall_s: self.wall_s(taken),
            setpoint_frd_mps: command.map(|c| [c.forward_mps, c.right_mps, c.down_mps]),
            setpoint_age_s: last_accepted.map(|at| seconds_between(at, taken)),
            plan_wait_s,
        });
        Ok(command)
    }

    fn observe(&mut self, t_s: f64, frame: &RenderedFrame) -> Result<(), FlightError> {
        let capture_time_unix_ns = self.capture_time_unix_ns(t_s);
        match self.camera_effect() {
            CameraEffect::Silent => return Ok(()),
            CameraEffect::Normal => self.publish(&frame.image.view(), capture_time_unix_ns)?,
            effect => {
                let mut image = std::mem::take(&mut self.scratch);
                image.assign(&frame.image);
                if let CameraEffect::Constant(value) = effect {
                    image.fill(value);
                } else {
                    let (rows, cols) = image.dim();
                    let (top, left) = (
                        rows.saturating_sub(NAN_BLOCK_PX) / 2,
                        cols.saturating_sub(NAN_BLOCK_PX) / 2,
                    );
                    image
                        .slice_mut(s![
                            top..(top + NAN_BLOCK_PX).min(rows),
                            left..(left + NAN_BLOCK_PX).min(cols)
                        ])
                        .fill(f32::NAN);
                }
                let published = self.publish(&image.view(), capture_time_unix_ns);
                self.scratch = image;
                published?;
            }
        }
        if self.camera.is_some() {
            self.flight.frames_published += 1;
        }
        Ok(())
    }
}

impl Drop for SitlPilot {
    fn drop(&mut self) {
        let _ = self.end_faults();
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.stop_runtime();
        }
        self.autopilot.stop();
        self.monitor.stop();
        if let Some(camera) = self.camera.take() {
            camera.close();
        }
        let _ = std::fs::remove_file(&self.config_path);
    }
}

fn log_tail(path: &Path, bytes: u64) -> String {
    let mut text = String::new();
    if let Ok(mut file) = File::open(path) {
        let length = file.metadata().map_or(0, |m| m.len());
        let _ = file.seek(SeekFrom::Start(length.saturating_sub(bytes)));
        let _ = file.read_to_string(&mut text);
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_lines_count_an_unterminated_last_line() {
        assert_eq!(count_lines(b""), 0);
        assert_eq!(count_lines(b"a\nb\n"), 2);
        assert_eq!(count_lines(b"a\nb"), 2);
    }
}
