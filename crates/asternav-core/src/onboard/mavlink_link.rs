//! The MAVLink link between the companion computer and the flight controller (ArduPilot Copter).
//!
//! This module owns the connection (`udpout:`, `udpin:` or `serial:` URL), the two background
//! threads that keep it alive (a receiver that tracks the autopilot's HEARTBEAT, and our own
//! 1 Hz HEARTBEAT), the autopilot state they observe ([`AutopilotStatus`], kept by
//! [`LinkTracker`], the receive step as a pure function of each read), and the encoding of
//! what the onboard loop sends: body-frame velocity setpoints (`SET_POSITION_TARGET_LOCAL_NED`)
//! and obstacle sectors for ArduPilot's Simple Avoidance (`OBSTACLE_DISTANCE`, built from a
//! depth map by [`obstacle_sectors`]).
//!
//! Setpoints are gated: [`MavlinkLink::send_velocity`] and [`MavlinkLink::send_hold`] send only
//! while the autopilot is heard, armed and in GUIDED ([`AutopilotStatus::accepts_setpoints`]),
//! and report `Ok(false)` otherwise, so the control loop can call them every tick.

use crate::planner::VelocityCommand;
use std::io;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega as apm;
use mavlink::error::{MessageReadError, MessageWriteError};
use mavlink::{Connectable, ConnectionAddress, MavConnection, MavHeader, Message};
use ndarray::ArrayView2;

/// `MAV_COMP_ID_ONBOARD_COMPUTER`: the component id a companion computer uses.
pub const ONBOARD_COMPUTER_COMPONENT_ID: u8 = 191;

/// Number of sectors in an `OBSTACLE_DISTANCE` message (fixed by the message definition).
pub const OBSTACLE_SECTORS: usize = 72;

/// `OBSTACLE_DISTANCE` value for "unknown / not used" (MAVLink spec: `UINT16_MAX`).
pub const OBSTACLE_UNKNOWN_CM: u16 = u16::MAX;

/// `SET_POSITION_TARGET_LOCAL_NED` type mask that ignores position, acceleration, yaw and yaw
/// rate: ArduPilot Copter then flies the velocity alone.
pub const VELOCITY_ONLY_TYPE_MASK: u16 = 0x0DC7;

/// `MAV_FRAME_BODY_OFFSET_NED` (9): ArduCopter rotates the velocity by the vehicle's yaw, so
/// vx is forward and vy right whatever the heading. MAVLink deprecates it for `BODY_FRD`, but
/// Copter's SET_POSITION_TARGET_LOCAL_NED handler accepts only frames 1, 7, 8 and 9.
#[allow(deprecated)]
pub const SETPOINT_FRAME: apm::MavFrame = apm::MavFrame::MAV_FRAME_BODY_OFFSET_NED;

/// ArduPilot expects a GCS or companion heartbeat at 1 Hz (MAVLink microservice convention).
const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);
/// First pause after a receive I/O error; doubles per consecutive error up to the maximum.
const BACKOFF_INITIAL: Duration = Duration::from_millis(10);
const BACKOFF_MAX: Duration = Duration::from_secs(1);

/// Everything that can go wrong on the MAVLink link.
#[derive(Debug, thiserror::Error)]
pub enum MavlinkError {
    /// A [`MavlinkConfig`] key is outside its range.
    #[error("invalid MAVLink config key `{key}`: {reason}")]
    InvalidConfig {
        /// The offending key, as spelled in the config.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// An argument of a send or helper function is unusable (not finite, out of range).
    #[error("invalid {name}: {reason}")]
    InvalidArgument {
        /// The argument, with its unit.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// The connection named by the URL could not be opened.
    #[error("cannot open MAVLink connection `{url}`: {source}")]
    Connect {
        /// The URL from the config.
        url: String,
        /// The underlying error.
        source: io::Error,
    },

    /// A background thread could not be started.
    #[error("cannot start the MAVLink {thread} thread: {source}")]
    Spawn {
        /// Which thread.
        thread: &'static str,
        /// The underlying error.
        source: io::Error,
    },

    /// Writing a message to the socket or serial port failed.
    #[error("sending {message} failed: {source}")]
    Io {
        /// The MAVLink message name.
        message: &'static str,
        /// The underlying error.
        source: io::Error,
    },

    /// A message could not be encoded (a bug in the message contents, never an I/O problem).
    #[error("cannot encode {message}: {reason}")]
    Encode {
        /// The MAVLink message name.
        message: &'static str,
        /// The encoder's message.
        reason: String,
    },
}

/// Settings of the link. Every key has a default; JSON/TOML documents override some of them.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// Where the autopilot is: `udpout:HOST:PORT` (we send first; replies come back to the same
    /// socket), `udpin:ADDR:PORT` (we listen and reply to the last sender) or
    /// `serial:DEVICE:BAUD` (e.g. `serial:/dev/ttyTHS1:921600`).
    pub url: String,
    /// Our MAVLink system id, 1–255. A companion computer shares the vehicle's (default 1).
    pub system_id: u8,
    /// Our component id, 1–255 (default 191, `MAV_COMP_ID_ONBOARD_COMPUTER`).
    pub component_id: u8,
    /// The autopilot's system id, or 0 to take it from the first autopilot HEARTBEAT.
    pub target_system: u8,
    /// The autopilot's component id, or 0 to take it from the first autopilot HEARTBEAT.
    pub target_component: u8,
    /// Seconds without an autopilot HEARTBEAT after which the link counts as lost,
    /// 0.1–60 (default 3.0; ArduPilot heartbeats at 1 Hz).
    pub heartbeat_timeout_s: f32,
    /// Whether [`MavlinkLink::send_obstacle_distance`] sends at all (default false): enable it
    /// only when ArduPilot is set up for it (`PRX1_TYPE = 2`, MAVLink proximity).
    pub send_obstacle_distance: bool,
    /// Longest a single read blocks, in seconds, 0.001–1.0 (default 0.1). It bounds how long
    /// [`MavlinkLink::shutdown`] waits for the receiver thread.
    pub recv_timeout_s: f32,
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        Self {
            url: "udpout:127.0.0.1:14550".to_owned(),
            system_id: 1,
            component_id: ONBOARD_COMPUTER_COMPONENT_ID,
            target_system: 0,
            target_component: 0,
            heartbeat_timeout_s: 3.0,
            send_obstacle_distance: false,
            recv_timeout_s: 0.1,
        }
    }
}

impl MavlinkConfig {
    /// Checks every key, naming the first one that is out of range.
    ///
    /// # Errors
    /// [`MavlinkError::InvalidConfig`] with the key and the reason.
    pub fn validate(&self) -> Result<(), MavlinkError> {
        let invalid = |key, reason: String| Err(MavlinkError::InvalidConfig { key, reason });
        if let Err(reason) = check_url(&self.url) {
            return invalid("url", format!("{:?}: {reason}", self.url));
        }
        // 0 is the broadcast id: a sender must have a real one.
        if self.system_id == 0 {
            return invalid("system_id", "must be 1-255 (0 is broadcast)".to_owned());
        }
        if self.component_id == 0 {
            return invalid("component_id", "must be 1-255 (0 is broadcast)".to_owned());
        }
        if !(0.1..=60.0).contains(&self.heartbeat_timeout_s) {
            return invalid(
                "heartbeat_timeout_s",
                format!("{} is outside 0.1-60 s", self.heartbeat_timeout_s),
            );
        }
        if !(0.001..=1.0).contains(&self.recv_timeout_s) {
            return invalid(
                "recv_timeout_s",
                format!("{} is outside 0.001-1 s", self.recv_timeout_s),
            );
        }
        Ok(())
    }
}

/// Checks the URL's shape without touching the network or the device.
fn check_url(url: &str) -> Result<(), String> {
    const EXPECTED: &str = "expected udpout:HOST:PORT, udpin:ADDR:PORT or serial:DEVICE:BAUD";
    let (scheme, rest) = url.split_once(':').ok_or(EXPECTED)?;
    let (head, tail) = rest.rsplit_once(':').ok_or(EXPECTED)?;
    match scheme {
        "udpin" | "udpout" => {
            if head.is_empty() {
                return Err("the host is missing".to_owned());
            }
            match tail.parse::<u16>() {
                Ok(0) if scheme == "udpout" => Err("cannot send to port 0".to_owned()),
                Ok(_) => Ok(()),
                Err(_) => Err(format!("port {tail:?} is not 0-65535")),
            }
        }
        "serial" => {
            if head.is_empty() {
                return Err("the device is missing".to_owned());
            }
            match tail.parse::<u32>() {
                Ok(baud) if baud > 0 => Ok(()),
                _ => Err(format!("baud rate {tail:?} is not a positive integer")),
            }
        }
        other => Err(format!("unsupported scheme {other:?}; {EXPECTED}")),
    }
}

/// ArduCopter flight modes, decoded from HEARTBEAT `custom_mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CopterMode {
    /// `STABILIZE` (0).
    Stabilize,
    /// `ALT_HOLD` (2).
    AltHold,
    /// `GUIDED` (4): the only mode that flies our setpoints.
    Guided,
    /// `LOITER` (5).
    Loiter,
    /// `RTL` (6).
    Rtl,
    /// `LAND` (9).
    Land,
    /// `POSHOLD` (16).
    PosHold,
    /// `BRAKE` (17).
    Brake,
    /// Any other ArduCopter mode number.
    Other(u32),
}

impl CopterMode {
    /// Decodes ArduCopter's `custom_mode` number.
    pub fn from_custom_mode(custom_mode: u32) -> Self {
        match custom_mode {
            0 => Self::Stabilize,
            2 => Self::AltHold,
            4 => Self::Guided,
            5 => Self::Loiter,
            6 => Self::Rtl,
            9 => Self::Land,
            16 => Self::PosHold,
            17 => Self::Brake,
            other => Self::Other(other),
        }
    }

    /// The mode's name as ArduPilot's ground stations show it (`GUIDED`, `LOITER`, ...;
    /// `MODE_N` for others).
    pub fn name(self) -> String {
        match self {
            Self::Stabilize => "STABILIZE".to_owned(),
            Self::AltHold => "ALT_HOLD".to_owned(),
            Self::Guided => "GUIDED".to_owned(),
            Self::Loiter => "LOITER".to_owned(),
            Self::Rtl => "RTL".to_owned(),
            Self::Land => "LAND".to_owned(),
            Self::PosHold => "POSHOLD".to_owned(),
            Self::Brake => "BRAKE".to_owned(),
            Self::Other(number) => format!("MODE_{number}"),
        }
    }

    /// The ArduCopter `custom_mode` number.
    pub fn custom_mode(self) -> u32 {
        match self {
            Self::Stabilize => 0,
            Self::AltHold => 2,
            Self::Guided => 4,
            Self::Loiter => 5,
            Self::Rtl => 6,
            Self::Land => 9,
            Self::PosHold => 16,
            Self::Brake => 17,
            Self::Other(number) => number,
        }
    }
}

/// Whether the autopilot is being heard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LinkState {
    /// No autopilot HEARTBEAT since the link opened.
    NeverSeen,
    /// The last autopilot HEARTBEAT is at most `heartbeat_timeout_s` old.
    Alive,
    /// The last autopilot HEARTBEAT is older than `heartbeat_timeout_s`.
    Lost,
}

impl LinkState {
    /// The telemetry name: `never_seen`, `alive` or `lost`.
    pub fn name(self) -> &'static str {
        match self {
            Self::NeverSeen => "never_seen",
            Self::Alive => "alive",
            Self::Lost => "lost",
        }
    }
}

/// A snapshot of what the link knows about the autopilot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotStatus {
    /// Whether the autopilot is being heard.
    pub link: LinkState,
    /// `MAV_MODE_FLAG_SAFETY_ARMED` of the last HEARTBEAT (false before the first).
    pub armed: bool,
    /// Flight mode of the last HEARTBEAT (meaningless while `link` is `NeverSeen`).
    pub mode: CopterMode,
    /// Seconds since the last autopilot HEARTBEAT, `None` before the first.
    pub last_heartbeat_age_s: Option<f32>,
    /// The autopilot's system id (0 while unknown).
    pub system_id: u8,
    /// The autopilot's component id (0 while unknown).
    pub component_id: u8,
    /// Frames that passed the CRC but did not decode (e.g. an out-of-range enum), plus empty
    /// UDP datagrams; all were skipped. mavlink 0.21 drops bytes that fail the CRC or carry an
    /// unknown message id while it resynchronises, without reporting them, so those are not
    /// counted.
    pub parse_errors: u64,
    /// I/O errors of the background threads (receiving and our HEARTBEAT). Errors of the
    /// caller's own sends are returned to the caller instead.
    pub io_errors: u64,
}

impl AutopilotStatus {
    /// Whether a setpoint would be flown now: the autopilot is heard, armed and in GUIDED.
    pub fn accepts_setpoints(&self) -> bool {
        self.link == LinkState::Alive && self.armed && self.mode == CopterMode::Guided
    }
}

/// The receive side of the link as plain state: the autopilot it tracks (from the latest
/// accepted HEARTBEAT) and the error counters. The receiver thread hands it every read
/// through [`LinkTracker::handle_read`]; nothing here touches a socket or a clock, so the
/// fuzz target `mavlink_stream` drives exactly this code with bytes of its own.
#[derive(Debug, Clone)]
pub struct LinkTracker {
    last_heartbeat: Option<Instant>,
    armed: bool,
    custom_mode: u32,
    /// 0 = not known yet; filled from the first accepted HEARTBEAT, then only it is tracked.
    system_id: u8,
    component_id: u8,
    parse_errors: u64,
    io_errors: u64,
}

/// What the receiver does after [`LinkTracker::handle_read`].
#[derive(Debug)]
pub enum ReadOutcome {
    /// A frame decoded, whichever message it carried: the link works.
    Message,
    /// Nothing arrived within the read timeout.
    Idle,
    /// A malformed frame or an empty datagram, skipped and counted.
    Skipped,
    /// The read failed (counted): the receiver logs it and pauses before reading again.
    Failed(io::Error),
}

impl LinkTracker {
    /// Tracks the autopilot `target_system`/`target_component` (0: the first autopilot
    /// heard), with nothing heard yet.
    pub fn new(target_system: u8, target_component: u8) -> Self {
        Self {
            last_heartbeat: None,
            armed: false,
            custom_mode: 0,
            system_id: target_system,
            component_id: target_component,
            parse_errors: 0,
            io_errors: 0,
        }
    }

    /// Takes one read of the connection (`recv` on UDP, `try_recv` on serial), received at
    /// `now`: an autopilot HEARTBEAT updates the tracked state, other messages are ignored,
    /// malformed frames and errors are counted.
    pub fn handle_read(
        &mut self,
        read: Result<(MavHeader, apm::MavMessage), MessageReadError>,
        mode: ReadMode,
        now: Instant,
    ) -> ReadOutcome {
        match read {
            Ok((header, message)) => {
                if let apm::MavMessage::HEARTBEAT(heartbeat) = message {
                    self.observe_heartbeat(header, &heartbeat, now);
                }
                ReadOutcome::Message
            }
            Err(MessageReadError::Parse(error)) => {
                self.parse_errors += 1;
                tracing::debug!("skipped a malformed MAVLink frame: {error}");
                ReadOutcome::Skipped
            }
            // The read timeout: nothing arrived; a chance to notice `stop`.
            Err(MessageReadError::Io(error))
                if matches!(
                    error.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                ReadOutcome::Idle
            }
            // An empty datagram reads as end of stream; on UDP it is just a malformed packet.
            Err(MessageReadError::Io(error))
                if mode == ReadMode::Udp && error.kind() == io::ErrorKind::UnexpectedEof =>
            {
                self.parse_errors += 1;
                ReadOutcome::Skipped
            }
            Err(MessageReadError::Io(error)) => {
                self.io_errors += 1;
                ReadOutcome::Failed(error)
            }
        }
    }

    /// Counts a failed send of our own HEARTBEAT.
    pub fn count_io_error(&mut self) {
        self.io_errors += 1;
    }

    /// What is known at `now`: the link is alive while the last HEARTBEAT is at most
    /// `heartbeat_timeout_s` old.
    pub fn status(&self, now: Instant, heartbeat_timeout_s: f32) -> AutopilotStatus {
        let age_s = self
            .last_heartbeat
            .map(|time| now.saturating_duration_since(time).as_secs_f32());
        let link = match age_s {
            None => LinkState::NeverSeen,
            Some(age_s) if age_s <= heartbeat_timeout_s => LinkState::Alive,
            Some(_) => LinkState::Lost,
        };
        AutopilotStatus {
            link,
            armed: self.armed,
            mode: CopterMode::from_custom_mode(self.custom_mode),
            last_heartbeat_age_s: age_s,
            system_id: self.system_id,
            component_id: self.component_id,
            parse_errors: self.parse_errors,
            io_errors: self.io_errors,
        }
    }

    /// Records an autopilot HEARTBEAT; other senders (GCS, companions, gimbals) are ignored.
    fn observe_heartbeat(
        &mut self,
        header: MavHeader,
        heartbeat: &apm::HEARTBEAT_DATA,
        now: Instant,
    ) {
        let from_autopilot = !matches!(
            heartbeat.mavtype,
            apm::MavType::MAV_TYPE_GCS | apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER
        ) && heartbeat.autopilot != apm::MavAutopilot::MAV_AUTOPILOT_INVALID;
        if !from_autopilot {
            return;
        }
        // MAVLink 2's 32-bit system ids cannot be ArduPilot's (1-255); such a sender is not ours.
        let Ok(system_id) = u8::try_from(header.system_id) else {
            return;
        };
        // 0 is the broadcast id, never a sender's: tracking it would address every setpoint
        // to all systems and components.
        if system_id == 0 || header.component_id == 0 {
            return;
        }
        let matches = |want: u8, got: u8| want == 0 || want == got;
        if !matches(self.system_id, system_id) || !matches(self.component_id, header.component_id) {
            return;
        }
        self.last_heartbeat = Some(now);
        self.armed = heartbeat
            .base_mode
            .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        self.custom_mode = heartbeat.custom_mode;
        self.system_id = system_id;
        self.component_id = header.component_id;
    }
}

/// A stop flag that sleeping threads wake up for.
#[derive(Default)]
struct StopSignal {
    stopped: Mutex<bool>,
    wake: Condvar,
}

impl StopSignal {
    fn stop(&self) {
        *lock(&self.stopped) = true;
        self.wake.notify_all();
    }

    fn is_stopped(&self) -> bool {
        *lock(&self.stopped)
    }

    /// Sleeps for `duration` or until stopped; returns whether stopped.
    fn sleep(&self, duration: Duration) -> bool {
        let guard = lock(&self.stopped);
        let (guard, _) = self
            .wake
            .wait_timeout_while(guard, duration, |stopped| !*stopped)
            .unwrap_or_else(PoisonError::into_inner);
        *guard
    }
}

/// State shared by the caller and the background threads.
struct Shared {
    tracker: Mutex<LinkTracker>,
    stop: StopSignal,
}

/// Every guarded value here is plain data that stays consistent even if a holder panicked.
fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

/// How the receiver thread waits for bytes, which decides what an end of stream means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadMode {
    /// UDP: `recv` returns a timeout error after the socket's read timeout.
    Udp,
    /// Serial: mavlink's `recv` retries timeouts forever, so poll with `try_recv`, whose single
    /// read blocks for at most the port timeout.
    Serial,
}

type Connection = mavlink::Connection<apm::MavMessage>;

/// The open link: a connection plus the receiver and heartbeat threads.
///
/// Dropping it (or [`MavlinkLink::shutdown`]) stops and joins both threads.
pub struct MavlinkLink {
    connection: Arc<Connection>,
    shared: Arc<Shared>,
    header: MavHeader,
    heartbeat_timeout_s: f32,
    send_obstacle_distance: bool,
    opened: Instant,
    threads: Vec<JoinHandle<()>>,
}

impl MavlinkLink {
    /// Opens the connection named by `config.url` and starts the receiver and heartbeat
    /// threads. Our first HEARTBEAT goes out at once, which is what lets a `udpin` autopilot
    /// learn where to reply.
    ///
    /// # Errors
    /// [`MavlinkError::InvalidConfig`] for a bad config (a bad URL names `url`),
    /// [`MavlinkError::Connect`] when the socket or device cannot be opened,
    /// [`MavlinkError::Spawn`] when a thread cannot start.
    pub fn connect(config: &MavlinkConfig) -> Result<Self, MavlinkError> {
        config.validate()?;
        let read_timeout = Duration::from_secs_f32(config.recv_timeout_s);
        let connect_error = |source| MavlinkError::Connect {
            url: config.url.clone(),
            source,
        };
        let address = ConnectionAddress::parse_address(&config.url).map_err(connect_error)?;
        let (connection, mode) = match address {
            ConnectionAddress::Udp(udp) => (
                udp.read_timeout(read_timeout).connect::<apm::MavMessage>(),
                ReadMode::Udp,
            ),
            ConnectionAddress::Serial(serial) => (
                serial.timeout(read_timeout).connect::<apm::MavMessage>(),
                ReadMode::Serial,
            ),
            // Unreachable after `validate`, unless another crate enables more transports.
            _ => {
                return Err(MavlinkError::InvalidConfig {
                    key: "url",
                    reason: format!(
                        "{:?}: only udpin, udpout and serial are supported",
                        config.url
                    ),
                });
            }
        };
        let mut connection = connection.map_err(connect_error)?;
        // Autopilots on old firmware or links still speak MAVLink 1; we send MAVLink 2.
        connection.set_allow_recv_any_version(true);
        let connection = Arc::new(connection);
        let shared = Arc::new(Shared {
            tracker: Mutex::new(LinkTracker::new(
                config.target_system,
                config.target_component,
            )),
            stop: StopSignal::default(),
        });
        let header = MavHeader {
            system_id: u32::from(config.system_id),
            component_id: config.component_id,
            sequence: 0,
        };
        let mut link = Self {
            connection,
            shared,
            header,
            heartbeat_timeout_s: config.heartbeat_timeout_s,
            send_obstacle_distance: config.send_obstacle_distance,
            opened: Instant::now(),
            threads: Vec::with_capacity(2),
        };
        // On failure `link` drops here, which stops and joins any thread already started.
        let (connection, shared) = (Arc::clone(&link.connection), Arc::clone(&link.shared));
        link.spawn("receiver", move || receive_loop(&connection, &shared, mode))?;
        let (connection, shared) = (Arc::clone(&link.connection), Arc::clone(&link.shared));
        link.spawn("heartbeat", move || {
            heartbeat_loop(&connection, &shared, header);
        })?;
        Ok(link)
    }

    fn spawn(
        &mut self,
        thread: &'static str,
        body: impl FnOnce() + Send + 'static,
    ) -> Result<(), MavlinkError> {
        let handle = std::thread::Builder::new()
            .name(format!("mavlink-{thread}"))
            .spawn(body)
            .map_err(|source| MavlinkError::Spawn { thread, source })?;
        self.threads.push(handle);
        Ok(())
    }

    /// What the link knows about the autopilot now. Cheap: one short, uncontended lock.
    pub fn status(&self) -> AutopilotStatus {
        lock(&self.shared.tracker).status(Instant::now(), self.heartbeat_timeout_s)
    }

    /// Sends `SET_POSITION_TARGET_LOCAL_NED` in `MAV_FRAME_BODY_OFFSET_NED` with type mask
    /// [`VELOCITY_ONLY_TYPE_MASK`]: vx = forward, vy = right, vz = down. ArduPilot stops the
    /// vehicle 3 s after the last setpoint, so call it every control tick.
    ///
    /// Returns `Ok(false)` without sending unless [`AutopilotStatus::accepts_setpoints`].
    ///
    /// # Errors
    /// [`MavlinkError::InvalidArgument`] for a non-finite component (nothing is sent),
    /// [`MavlinkError::Io`] when the write fails.
    pub fn send_velocity(&self, velocity: VelocityCommand) -> Result<bool, MavlinkError> {
        let components = [
            ("forward_mps", velocity.forward_mps),
            ("right_mps", velocity.right_mps),
            ("down_mps", velocity.down_mps),
        ];
        if let Some((name, value)) = components.iter().find(|(_, value)| !value.is_finite()) {
            return Err(MavlinkError::InvalidArgument {
                name,
                reason: format!("{value} is not finite"),
            });
        }
        let status = self.status();
        if !status.accepts_setpoints() {
            return Ok(false);
        }
        let setpoint = apm::SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: self.elapsed_ms(),
            target_system: status.system_id,
            target_component: status.component_id,
            coordinate_frame: SETPOINT_FRAME,
            type_mask: apm::PositionTargetTypemask::from_bits_retain(VELOCITY_ONLY_TYPE_MASK),
            vx: velocity.forward_mps,
            vy: velocity.right_mps,
            vz: velocity.down_mps,
            ..apm::SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
        };
        self.send(&apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(setpoint))?;
        Ok(true)
    }

    /// Sends a zero velocity (hover in place) under the same gate as
    /// [`MavlinkLink::send_velocity`]: only while heard, armed and in GUIDED. Outside GUIDED
    /// ArduPilot ignores setpoints and the pilot's mode already decides what the vehicle does,
    /// so a hold is not sent there; `Ok(false)` says so.
    ///
    /// # Errors
    /// [`MavlinkError::Io`] when the write fails.
    pub fn send_hold(&self) -> Result<bool, MavlinkError> {
        self.send_velocity(VelocityCommand {
            forward_mps: 0.0,
            right_mps: 0.0,
            down_mps: 0.0,
        })
    }

    /// Sends `OBSTACLE_DISTANCE` (body FRD frame, sensor type unknown) for ArduPilot's
    /// proximity library: `distances_cm[i]` covers the sector centred at
    /// `angle_offset_deg + i * increment_deg` (degrees, clockwise from forward). Up to
    /// [`OBSTACLE_SECTORS`] values; missing sectors are sent as [`OBSTACLE_UNKNOWN_CM`], and a
    /// distance beyond `max_cm` as `max_cm + 1` ("no obstacle", per the MAVLink spec).
    /// [`obstacle_sectors`] produces all of these from a depth map.
    ///
    /// Returns `Ok(false)` without sending when `send_obstacle_distance` is off in the config
    /// or the autopilot is not heard. Unlike setpoints, it is sent in every mode and disarmed:
    /// Simple Avoidance acts in LOITER and ALT_HOLD too.
    ///
    /// # Errors
    /// [`MavlinkError::InvalidArgument`] naming a bad argument, [`MavlinkError::Io`] when the
    /// write fails.
    pub fn send_obstacle_distance(
        &self,
        distances_cm: &[u16],
        increment_deg: f32,
        angle_offset_deg: f32,
        min_cm: u16,
        max_cm: u16,
    ) -> Result<bool, MavlinkError> {
        let invalid = |name, reason: String| Err(MavlinkError::InvalidArgument { name, reason });
        if distances_cm.is_empty() || distances_cm.len() > OBSTACLE_SECTORS {
            return invalid(
                "distances_cm",
                format!(
                    "{} sectors, expected 1-{OBSTACLE_SECTORS}",
                    distances_cm.len()
                ),
            );
        }
        // The sectors must not wrap past a full turn.
        let span_deg = increment_deg * distances_cm.len() as f32;
        if !(increment_deg > 0.0 && span_deg <= 360.0) {
            return invalid(
                "increment_deg",
                format!("{increment_deg} must be > 0 and span at most 360 deg over the sectors"),
            );
        }
        if !(-180.0..=180.0).contains(&angle_offset_deg) {
            return invalid(
                "angle_offset_deg",
                format!("{angle_offset_deg} is outside -180..180 deg"),
            );
        }
        // max_cm + 1 is the "no obstacle" value and must stay below the "unknown" value.
        if min_cm >= max_cm || max_cm >= OBSTACLE_UNKNOWN_CM - 1 {
            return invalid(
                "max_cm",
                format!("min_cm {min_cm} < max_cm {max_cm} < 65534 is required"),
            );
        }
        if !self.send_obstacle_distance || self.status().link != LinkState::Alive {
            return Ok(false);
        }
        let mut distances = [OBSTACLE_UNKNOWN_CM; OBSTACLE_SECTORS];
        for (out, &distance_cm) in distances.iter_mut().zip(distances_cm) {
            *out = match distance_cm {
                OBSTACLE_UNKNOWN_CM => OBSTACLE_UNKNOWN_CM,
                far if far > max_cm => max_cm + 1,
                near => near,
            };
        }
        let obstacles = apm::OBSTACLE_DISTANCE_DATA {
            time_usec: u64::try_from(self.opened.elapsed().as_micros()).unwrap_or(u64::MAX),
            distances,
            // Receivers use the float increment when it is non-zero; the integer one is for
            // old firmware, which cannot express sub-degree sectors.
            increment: increment_deg.round().clamp(1.0, 255.0) as u8,
            min_distance: min_cm,
            max_distance: max_cm,
            sensor_type: apm::MavDistanceSensor::MAV_DISTANCE_SENSOR_UNKNOWN,
            increment_f: increment_deg,
            angle_offset: angle_offset_deg,
            frame: apm::MavFrame::MAV_FRAME_BODY_FRD,
        };
        self.send(&apm::MavMessage::OBSTACLE_DISTANCE(obstacles))?;
        Ok(true)
    }

    /// Stops both threads and waits for them: at most about `recv_timeout_s` (the receiver's
    /// longest read), since the heartbeat thread wakes at once.
    pub fn shutdown(self) {
        drop(self);
    }

    /// Milliseconds since the link opened, for `time_boot_ms` (wraps like a boot clock).
    fn elapsed_ms(&self) -> u32 {
        let elapsed_ms = self.opened.elapsed().as_millis();
        (elapsed_ms % (u128::from(u32::MAX) + 1)) as u32
    }

    fn send(&self, message: &apm::MavMessage) -> Result<(), MavlinkError> {
        send_message(&self.connection, self.header, message)
    }
}

impl Drop for MavlinkLink {
    fn drop(&mut self) {
        self.shared.stop.stop();
        for thread in self.threads.drain(..) {
            if thread.join().is_err() {
                tracing::error!("a MAVLink thread panicked");
            }
        }
    }
}

fn send_message(
    connection: &Connection,
    header: MavHeader,
    message: &apm::MavMessage,
) -> Result<(), MavlinkError> {
    let name = message.message_name();
    match connection.send(&header, message) {
        Ok(_) => Ok(()),
        Err(MessageWriteError::Io(source)) => Err(MavlinkError::Io {
            message: name,
            source,
        }),
        Err(other) => Err(MavlinkError::Encode {
            message: name,
            reason: other.to_string(),
        }),
    }
}

/// Our HEARTBEAT: we are an onboard controller, not an autopilot, and we are running.
fn heartbeat_loop(connection: &Connection, shared: &Shared, header: MavHeader) {
    let heartbeat = apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: apm::MavModeFlag::empty(),
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    loop {
        // No caller to return to: count and log, and try again next period.
        if let Err(error) = send_message(connection, header, &heartbeat) {
            lock(&shared.tracker).count_io_error();
            tracing::warn!("{error}");
        }
        if shared.stop.sleep(HEARTBEAT_PERIOD) {
            return;
        }
    }
}

/// Reads frames until stopped. Malformed frames are skipped and counted; I/O errors are
/// counted, logged and followed by a growing pause, so a dead link never becomes a busy loop.
fn receive_loop(connection: &Connection, shared: &Shared, mode: ReadMode) {
    let mut backoff = BACKOFF_INITIAL;
    while !shared.stop.is_stopped() {
        let received = match mode {
            ReadMode::Udp => connection.recv(),
            ReadMode::Serial => connection.try_recv(),
        };
        let outcome = lock(&shared.tracker).handle_read(received, mode, Instant::now());
        match outcome {
            ReadOutcome::Message => backoff = BACKOFF_INITIAL,
            ReadOutcome::Idle | ReadOutcome::Skipped => {}
            ReadOutcome::Failed(error) => {
                tracing::warn!("MAVLink receive failed: {error}; retrying in {backoff:?}");
                if shared.stop.sleep(backoff) {
                    return;
                }
                backoff = (backoff * 2).min(BACKOFF_MAX);
            }
        }
    }
}

/// Turns a depth map into [`OBSTACLE_SECTORS`] equal-angle sectors across the camera's
/// horizontal field of view, for [`MavlinkLink::send_obstacle_distance`].
///
/// `depth_m` is Z along the optical axis (rows × columns, upright, pinhole camera centred on the
/// image); pass only the rows that matter (e.g. a band around the horizon), because every pixel
/// counts. Each sector gets the nearest horizontal range Z / cos(azimuth) of its columns, in cm
/// (at most 65534). Pixels that are not finite or not positive are ignored, and a sector with
/// no usable pixel is [`OBSTACLE_UNKNOWN_CM`].
///
/// Returns `(increment_deg, angle_offset_deg)`: the sector width and the centre of sector 0,
/// in degrees clockwise from the optical axis (add the camera's mounting yaw if it is not
/// facing forward).
///
/// # Errors
/// [`MavlinkError::InvalidArgument`] for an empty map or `hfov_rad` outside (0, π).
// ndarray views are borrowed handles that ndarray's own API passes by value.
#[allow(clippy::needless_pass_by_value)]
pub fn obstacle_sectors(
    depth_m: ArrayView2<'_, f32>,
    hfov_rad: f32,
    out_cm: &mut [u16; OBSTACLE_SECTORS],
) -> Result<(f32, f32), MavlinkError> {
    let (rows, columns) = depth_m.dim();
    if rows == 0 || columns == 0 {
        return Err(MavlinkError::InvalidArgument {
            name: "depth_m",
            reason: format!("the depth map is empty ({rows}x{columns})"),
        });
    }
    if !(hfov_rad > 0.0 && hfov_rad < std::f32::consts::PI) {
        return Err(MavlinkError::InvalidArgument {
            name: "hfov_rad",
            reason: format!("{hfov_rad} is outside (0, pi)"),
        });
    }
    let (half_width_px, sectors) = (columns as f32 / 2.0, OBSTACLE_SECTORS as f32);
    let increment_rad = hfov_rad / sectors;
    let tan_half_fov = (hfov_rad / 2.0).tan();
    out_cm.fill(OBSTACLE_UNKNOWN_CM);
    for (column, depths) in depth_m.columns().into_iter().enumerate() {
        let nearest_z_m = depths
            .iter()
            .copied()
            .filter(|z_m| z_m.is_finite() && *z_m > 0.0)
            .fold(f32::INFINITY, f32::min);
        if nearest_z_m == f32::INFINITY {
            continue;
        }
        // Pixel centres at integer + 0.5 from the left edge; x / z of the column's ray.
        let tan_azimuth = (column as f32 + 0.5 - half_width_px) / half_width_px * tan_half_fov;
        let azimuth_rad = tan_azimuth.atan();
        let sector =
            (((azimuth_rad + hfov_rad / 2.0) / increment_rad) as usize).min(OBSTACLE_SECTORS - 1);
        let range_cm = nearest_z_m * (1.0 + tan_azimuth * tan_azimuth).sqrt() * 100.0;
        // Saturating cast; the cap keeps clear of the "unknown" value.
        let range_cm = (range_cm.round() as u16).min(OBSTACLE_UNKNOWN_CM - 1);
        out_cm[sector] = out_cm[sector].min(range_cm);
    }
    let increment_deg = increment_rad.to_degrees();
    Ok((
        increment_deg,
        -hfov_rad.to_degrees() / 2.0 + increment_deg / 2.0,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn heartbeat(mavtype: apm::MavType, custom_mode: u32, armed: bool) -> apm::MavMessage {
        let mut base_mode = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base_mode |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode,
            mavtype,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode,
            system_status: apm::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn from(system_id: u32, component_id: u8, message: apm::MavMessage) -> ReadResult {
        let header = MavHeader {
            system_id,
            component_id,
            sequence: 0,
        };
        Ok((header, message))
    }

    type ReadResult = Result<(MavHeader, apm::MavMessage), MessageReadError>;

    const QUAD: apm::MavType = apm::MavType::MAV_TYPE_QUADROTOR;

    #[test]
    fn an_autopilot_heartbeat_is_tracked_until_it_is_too_old() {
        let mut tracker = LinkTracker::new(0, 0);
        let start = Instant::now();
        assert_eq!(tracker.status(start, 3.0).link, LinkState::NeverSeen);
        let outcome =
            tracker.handle_read(from(1, 1, heartbeat(QUAD, 4, true)), ReadMode::Udp, start);
        assert!(matches!(outcome, ReadOutcome::Message));
        let status = tracker.status(start + Duration::from_secs(2), 3.0);
        assert_eq!(status.link, LinkState::Alive);
        assert!(status.accepts_setpoints(), "{status:?}");
        assert_eq!((status.system_id, status.component_id), (1, 1));
        assert_eq!(status.last_heartbeat_age_s, Some(2.0));
        let status = tracker.status(start + Duration::from_millis(3001), 3.0);
        assert_eq!(status.link, LinkState::Lost);
        assert!(!status.accepts_setpoints());
    }

    #[test]
    fn heartbeats_from_ground_stations_other_systems_and_broadcast_ids_are_ignored() {
        let now = Instant::now();
        let mut tracker = LinkTracker::new(0, 0);
        let gcs = heartbeat(apm::MavType::MAV_TYPE_GCS, 0, false);
        for read in [
            from(255, 190, gcs),
            // The fuzz target's first find: id 0 is the broadcast id, never a sender's.
            from(0, 1, heartbeat(QUAD, 4, true)),
            from(1, 0, heartbeat(QUAD, 4, true)),
            from(300, 1, heartbeat(QUAD, 4, true)),
        ] {
            tracker.handle_read(read, ReadMode::Udp, now);
            assert_eq!(tracker.status(now, 3.0).link, LinkState::NeverSeen);
        }
        tracker.handle_read(from(7, 1, heartbeat(QUAD, 5, false)), ReadMode::Udp, now);
        // Once one autopilot is tracked, another's heartbeat changes nothing.
        tracker.handle_read(from(8, 1, heartbeat(QUAD, 4, true)), ReadMode::Udp, now);
        let status = tracker.status(now, 3.0);
        assert_eq!(
            (status.system_id, status.mode, status.armed),
            (7, CopterMode::Loiter, false)
        );
    }

    #[test]
    fn malformed_frames_empty_datagrams_and_failures_are_counted_apart() {
        let now = Instant::now();
        let mut tracker = LinkTracker::new(1, 1);
        let eof = || Err(MessageReadError::Io(io::ErrorKind::UnexpectedEof.into()));
        let parse = Err(MessageReadError::Parse(
            mavlink::error::ParserError::UnknownMessage { id: 9999 },
        ));
        assert!(matches!(
            tracker.handle_read(parse, ReadMode::Serial, now),
            ReadOutcome::Skipped
        ));
        assert!(matches!(
            tracker.handle_read(eof(), ReadMode::Udp, now),
            ReadOutcome::Skipped
        ));
        assert!(matches!(
            tracker.handle_read(eof(), ReadMode::Serial, now),
            ReadOutcome::Failed(_)
        ));
        let timeout = Err(MessageReadError::Io(io::ErrorKind::TimedOut.into()));
        assert!(matches!(
            tracker.handle_read(timeout, ReadMode::Udp, now),
            ReadOutcome::Idle
        ));
        tracker.count_io_error();
        let status = tracker.status(now, 3.0);
        assert_eq!((status.parse_errors, status.io_errors), (2, 2));
        assert_eq!(status.link, LinkState::NeverSeen);
    }
}
