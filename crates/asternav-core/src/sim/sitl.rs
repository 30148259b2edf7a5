//! Software in the loop (feature `onboard`): the unmodified `asternav-onboard` flies the
//! simulated vehicle over its real interfaces.
//!
//! The simulator plays the two peers the runtime has on a drone:
//! - the **camera**: each rendered frame goes out as an `ANFR` message on a Zenoh key that
//!   the runtime subscribes to (`--camera zenoh:KEY`), f32 so the runtime sees exactly the
//!   pixels the in-process mode sees;
//! - the **autopilot**: an ArduCopter armed in GUIDED on MAVLink over UDP loopback, which
//!   heartbeats and takes the runtime's `SET_POSITION_TARGET_LOCAL_NED` setpoints.
//!
//! The runtime runs in real time, so the flight loop does too: [`Pilot::command`] waits until
//! the tick is due on the wall clock. The runtime is started once and reused for every
//! flight; it is ready when its own `<prefix>/state` telemetry says the camera is up and
//! setpoints are going out.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{Connectable, MavConnection, MavHeader, UdpConfig, UdpMode};
use ndarray::Array2;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use super::flight::{FlightError, Pilot};
use super::render::RenderedFrame;
use crate::onboard::config::{CameraSource, OnboardConfig};
use crate::onboard::mavlink_link::{CopterMode, SETPOINT_FRAME};
use crate::onboard::telemetry::open_session;
use crate::planner::VelocityCommand;
use crate::wire::{FrameEncoding, FrameHeader, encode_frame};

/// ArduCopter's system and autopilot component ids.
const AUTOPILOT_SYSTEM: u8 = 1;
const AUTOPILOT_COMPONENT: u8 = 1;
const HEARTBEAT_PERIOD: Duration = Duration::from_millis(500);
const READY_POLL: Duration = Duration::from_millis(50);

/// Where the runtime is and how long it may take to come up.
#[derive(Debug, Clone)]
pub struct SitlOptions {
    /// The `asternav-onboard` binary.
    pub onboard_binary: PathBuf,
    /// Longest wait for the runtime to report ready, s.
    pub startup_timeout_s: f64,
    /// Where the runtime's log (stderr) goes.
    pub log_path: PathBuf,
}

/// The simulated autopilot: heartbeats, and the newest setpoint the runtime sent.
struct Autopilot {
    latest: Arc<Mutex<Option<VelocityCommand>>>,
    received: Arc<AtomicU64>,
    running: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Autopilot {
    /// Binds a loopback UDP port and starts heartbeating to whoever talks to it.
    fn start() -> Result<(Self, u16), FlightError> {
        let io =
            |what: &str, e: std::io::Error| FlightError::Pilot(format!("autopilot {what}: {e}"));
        let socket = UdpSocket::bind("127.0.0.1:0").map_err(|e| io("bind", e))?;
        let port = socket.local_addr().map_err(|e| io("address", e))?.port();
        let connection = UdpConfig::from_socket(socket, UdpMode::Udpin)
            .map_err(|e| io("socket", e))?
            .read_timeout(Duration::from_millis(50))
            .connect::<MavMessage>()
            .map_err(|e| io("connect", e))?;
        let connection = Arc::new(connection);
        let latest = Arc::new(Mutex::new(None));
        let received = Arc::new(AtomicU64::new(0));
        let running = Arc::new(AtomicBool::new(true));
        let header = MavHeader {
            system_id: u32::from(AUTOPILOT_SYSTEM),
            component_id: AUTOPILOT_COMPONENT,
            sequence: 0,
        };
        let heartbeat = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: CopterMode::Guided.custom_mode(),
            mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: apm::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        let beat = {
            let (connection, running) = (connection.clone(), running.clone());
            std::thread::spawn(move || {
                while running.load(Ordering::Acquire) {
                    // Nothing is sent until the runtime's first datagram names the peer.
                    let _ = connection.send(&header, &heartbeat);
                    std::thread::sleep(HEARTBEAT_PERIOD);
                }
            })
        };
        let listen = {
            let (latest, received, running) = (latest.clone(), received.clone(), running.clone());
            std::thread::spawn(move || {
                while running.load(Ordering::Acquire) {
                    let Ok((_, MavMessage::SET_POSITION_TARGET_LOCAL_NED(setpoint))) =
                        connection.recv()
                    else {
                        continue;
                    };
                    if setpoint.coordinate_frame != SETPOINT_FRAME {
                        continue;
                    }
                    *latest.lock().unwrap_or_else(PoisonError::into_inner) =
                        Some(VelocityCommand {
                            forward_mps: setpoint.vx,
                            right_mps: setpoint.vy,
                            down_mps: setpoint.vz,
                        });
                    received.fetch_add(1, Ordering::Relaxed);
                }
            })
        };
        Ok((
            Self {
                latest,
                received,
                running,
                threads: vec![beat, listen],
            },
            port,
        ))
    }

    fn take_latest(&self) -> Option<VelocityCommand> {
        self.latest
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take()
    }

    fn stop(&mut self) {
        self.running.store(false, Ordering::Release);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

/// `asternav-onboard` in a child process, flying through Zenoh and MAVLink.
pub struct SitlPilot {
    child: Child,
    autopilot: Autopilot,
    /// Kept open for the publisher's sake.
    _session: Arc<zenoh::Session>,
    publisher: zenoh::pubsub::Publisher<'static>,
    config_path: PathBuf,
    log_path: PathBuf,
    encoded: Vec<u8>,
    sequence: u64,
    size: (usize, usize),
    /// The wall-clock instant of flight time 0 of the current flight.
    epoch: Option<(Instant, f64)>,
}

impl std::fmt::Debug for SitlPilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SitlPilot")
            .field("pid", &self.child.id())
            .field("sequence", &self.sequence)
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

impl SitlPilot {
    /// Starts the runtime on `config` (perception, planner and control as configured; camera,
    /// link and telemetry pointed at this simulator) for frames of `size` = (rows, columns),
    /// and waits until it is ready.
    pub fn start(
        config: &OnboardConfig,
        size: (usize, usize),
        options: &SitlOptions,
    ) -> Result<Self, FlightError> {
        let (autopilot, mavlink_port) = Autopilot::start()?;
        let zenoh_port = free_tcp_port()?;
        let locator = format!("tcp/127.0.0.1:{zenoh_port}");
        let session =
            open_session(std::slice::from_ref(&locator), &[]).map_err(FlightError::Pilot)?;
        let prefix = format!("asternav-sim/{}", std::process::id());
        let frame_key = format!("{prefix}/camera");
        let publisher = session
            .declare_publisher(frame_key.clone())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| FlightError::Pilot(format!("declaring {frame_key}: {e}")))?;
        let state = session
            .declare_subscriber(format!("{prefix}/state"))
            .with(zenoh::handlers::RingChannel::new(4))
            .wait()
            .map_err(|e| FlightError::Pilot(format!("subscribing to {prefix}/state: {e}")))?;

        let mut runtime = config.clone();
        runtime.camera.source = CameraSource::Zenoh(frame_key);
        runtime.mavlink.url = format!("udpout:127.0.0.1:{mavlink_port}");
        runtime.telemetry.enabled = true;
        runtime.telemetry.prefix = prefix;
        runtime.telemetry.listen = Vec::new();
        runtime.telemetry.connect = vec![locator];
        runtime.perception.model = absolute(&runtime.perception.model)?;
        if let Some(bank) = &runtime.optics.bank {
            runtime.optics.bank = Some(absolute(bank)?);
        }
        let text = toml::to_string(&runtime)
            .map_err(|e| FlightError::Pilot(format!("writing the runtime config: {e}")))?;
        let config_path = options.log_path.with_extension("toml");
        std::fs::write(&config_path, text)
            .map_err(|e| FlightError::Pilot(format!("{}: {e}", config_path.display())))?;
        let log = File::create(&options.log_path)
            .map_err(|e| FlightError::Pilot(format!("{}: {e}", options.log_path.display())))?;
        let child = Command::new(&options.onboard_binary)
            .arg("-c")
            .arg(&config_path)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .map_err(|e| {
                FlightError::Pilot(format!("{}: {e}", options.onboard_binary.display()))
            })?;
        let mut pilot = Self {
            child,
            autopilot,
            _session: session,
            publisher,
            config_path,
            log_path: options.log_path.clone(),
            encoded: Vec::new(),
            sequence: 0,
            size,
            epoch: None,
        };
        // Blank frames until the runtime's camera is up; the flight's warm-up ticks then give
        // its planner real frames of the start pose.
        let blank = RenderedFrame {
            image: Array2::zeros(size),
            depth_m: Array2::zeros(size),
        };
        let deadline = Instant::now() + Duration::from_secs_f64(options.startup_timeout_s);
        loop {
            pilot.check_alive()?;
            while let Ok(Some(sample)) = state.try_recv() {
                let payload = sample.payload().to_bytes();
                let ready =
                    serde_json::from_slice::<serde_json::Value>(&payload).is_ok_and(|state| {
                        state["camera"] == "ok" && state["sending_setpoints"] == true
                    });
                if ready {
                    let _ = state.undeclare().wait();
                    return Ok(pilot);
                }
            }
            if Instant::now() > deadline {
                return Err(pilot.failure(&format!(
                    "the runtime was not ready after {} s",
                    options.startup_timeout_s
                )));
            }
            pilot.publish(&blank)?;
            std::thread::sleep(READY_POLL);
        }
    }

    /// Setpoints received from the runtime so far.
    pub fn setpoints_received(&self) -> u64 {
        self.autopilot.received.load(Ordering::Relaxed)
    }

    /// Stops the runtime the way systemd does (SIGINT, then a bounded wait) and reports its
    /// exit; the runtime's log stays at the configured path.
    pub fn finish(mut self) -> Result<(), FlightError> {
        self.stop_runtime()
    }

    fn stop_runtime(&mut self) -> Result<(), FlightError> {
        self.autopilot.stop();
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = Command::new("kill")
                .arg("-INT")
                .arg(self.child.id().to_string())
                .status();
            let deadline = Instant::now() + Duration::from_secs(10);
            while self.child.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        let _ = std::fs::remove_file(&self.config_path);
        match self.child.try_wait() {
            Ok(Some(status)) if status.success() => Ok(()),
            Ok(Some(status)) => Err(self.failure(&format!("the runtime exited with {status}"))),
            _ => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                Err(self.failure("the runtime did not stop within 10 s of SIGINT"))
            }
        }
    }

    fn check_alive(&mut self) -> Result<(), FlightError> {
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
            self.log_path.display(),
            log_tail(&self.log_path, 2000)
        ))
    }

    fn publish(&mut self, frame: &RenderedFrame) -> Result<(), FlightError> {
        let (rows, cols) = frame.image.dim();
        if (rows, cols) != self.size {
            return Err(FlightError::Pilot(format!(
                "frame is {rows}x{cols}, the runtime expects {}x{}",
                self.size.0, self.size.1
            )));
        }
        self.sequence += 1;
        let capture_time_unix_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |since| since.as_nanos() as u64);
        let header = FrameHeader {
            width: cols as u16,
            height: rows as u16,
            encoding: FrameEncoding::F32,
            sequence: self.sequence,
            capture_time_unix_ns,
        };
        encode_frame(&header, &frame.image.view(), &mut self.encoded);
        self.publisher
            .put(self.encoded.as_slice())
            .wait()
            .map_err(|e| FlightError::Pilot(format!("publishing a frame: {e}")))
    }
}

impl Pilot for SitlPilot {
    /// The runtime's planner cannot be reset from outside; the warm-up ticks settle it.
    fn begin_flight(&mut self) {
        self.epoch = None;
        self.autopilot.take_latest();
    }

    fn command(&mut self, t_s: f64) -> Result<Option<VelocityCommand>, FlightError> {
        let now = Instant::now();
        let (epoch, epoch_t_s) = *self.epoch.get_or_insert((now, t_s));
        let due = epoch + Duration::from_secs_f64((t_s - epoch_t_s).max(0.0));
        if let Some(wait) = due.checked_duration_since(now) {
            std::thread::sleep(wait);
        }
        self.check_alive()?;
        Ok(self.autopilot.take_latest())
    }

    fn observe(&mut self, _t_s: f64, frame: &RenderedFrame) -> Result<(), FlightError> {
        self.publish(frame)
    }
}

impl Drop for SitlPilot {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.stop_runtime();
        }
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
