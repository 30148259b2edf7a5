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
//!
//! Optionally the link is signed (MAVLink 2 message signing, with the key shared with the
//! autopilot in `signing_key_file`): every frame we send carries a signature, and a received
//! frame counts only if its signature matches the key and its timestamp is fresh. Unsigned
//! frames are refused unless `accept_unsigned` is set. Refused frames are counted in
//! [`AutopilotStatus`] and logged once per kind, so a peer with the wrong key, or none, is
//! reported and never heard as the autopilot.

use crate::planner::VelocityCommand;
use std::fmt;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega as apm;
use mavlink::error::{MessageReadError, MessageWriteError, ParserError};
use mavlink::{
    Connectable, ConnectionAddress, MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavConnection,
    MavHeader, MavlinkReader, Message, SigningConfig, SigningData, consts,
};
use ndarray::ArrayView2;

use super::secrets;

/// `MAV_COMP_ID_ONBOARD_COMPUTER`: the component id a companion computer uses.
pub const ONBOARD_COMPUTER_COMPONENT_ID: u8 = 191;

/// Number of sectors in an `OBSTACLE_DISTANCE` message (fixed by the message definition).
pub const OBSTACLE_SECTORS: usize = 72;

/// `OBSTACLE_DISTANCE` value for "unknown / not used" (MAVLink spec: `UINT16_MAX`).
pub const OBSTACLE_UNKNOWN_CM: u16 = u16::MAX;

/// `SET_POSITION_TARGET_LOCAL_NED` type mask that ignores position, acceleration and yaw:
/// ArduPilot Copter then flies the velocity and turns at the yaw rate.
pub const VELOCITY_AND_YAW_RATE_TYPE_MASK: u16 = 0x05C7;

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
/// A key file holds 32 raw bytes or 64 hex digits with some whitespace; anything longer is
/// not a key file, and is not read further.
const SIGNING_KEY_FILE_MAX_LEN: usize = 256;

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

    /// The signing key file is unusable. The reason never quotes the file's contents.
    #[error("MAVLink signing key (mavlink.signing_key_file) {path}: {reason}")]
    SigningKey {
        /// The key file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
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
    /// MAVLink 2 signing: the file holding the secret key shared with the autopilot, as
    /// 32 raw bytes or 64 hexadecimal digits, readable by its owner only. Unset (the
    /// default): the link is not signed.
    pub signing_key_file: Option<PathBuf>,
    /// The link id stamped into our signatures, 0-255 (default 0).
    pub signing_link_id: u8,
    /// With signing on, accept unsigned frames (MAVLink 1 included) as well (default false:
    /// only frames signed with the key count). Frames with a bad signature or a stale
    /// timestamp are always refused.
    pub accept_unsigned: bool,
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
            signing_key_file: None,
            signing_link_id: 0,
            accept_unsigned: false,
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

/// A MAVLink 2 signing secret: the 32 bytes ArduPilot keeps after `SETUP_SIGNING`. Its
/// `Debug` output hides the bytes.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// Reads a key file: exactly 32 raw bytes, or 64 hexadecimal digits (surrounding
    /// whitespace allowed). The file must be private to its owner ([`secrets::open_private`]).
    ///
    /// # Errors
    /// [`MavlinkError::SigningKey`] naming the file and the problem.
    pub fn load(path: &Path) -> Result<Self, MavlinkError> {
        secrets::read_private(path, SIGNING_KEY_FILE_MAX_LEN)
            .and_then(|bytes| Self::from_file_contents(&bytes))
            .map_err(|reason| MavlinkError::SigningKey {
                path: path.to_path_buf(),
                reason,
            })
    }

    /// Parses a key file's contents (see [`SigningKey::load`]).
    ///
    /// # Errors
    /// A reason that describes the contents' shape, never the contents.
    pub fn from_file_contents(bytes: &[u8]) -> Result<Self, String> {
        let hex = bytes.trim_ascii();
        let key = if bytes.len() == 32 {
            // A random key is all hex digits with odds of about 1e-34: this is half a hex key.
            if bytes.iter().all(u8::is_ascii_hexdigit) {
                return Err("32 hexadecimal digits are half a key: write all 64 digits, or                      the 32 raw bytes"
                    .to_owned());
            }
            <[u8; 32]>::try_from(bytes).map_err(|_| "not 32 bytes".to_owned())?
        } else if hex.len() == 64 {
            let digits: Option<Vec<u32>> =
                hex.iter().map(|&c| char::from(c).to_digit(16)).collect();
            let digits = digits.ok_or("64 characters, but not all are hexadecimal digits")?;
            let mut key = [0; 32];
            for (byte, pair) in key.iter_mut().zip(digits.chunks_exact(2)) {
                *byte = (pair[0] * 16 + pair[1]) as u8;
            }
            key
        } else {
            return Err(format!(
                "expected 32 raw bytes or 64 hexadecimal digits, found {} bytes",
                bytes.len()
            ));
        };
        // ArduPilot reads an all-zero key as "signing off".
        if key == [0; 32] {
            return Err("the key is all zeros, which ArduPilot takes as signing off".to_owned());
        }
        Ok(Self(key))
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
    /// With signing on: unsigned frames refused (0 while `accept_unsigned` or signing off).
    pub rejected_unsigned: u64,
    /// With signing on: frames refused for a signature that does not match the key, or
    /// for a timestamp that is not newer than the sender's last one (a replay).
    pub rejected_bad_signature: u64,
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
    rejected_unsigned: u64,
    rejected_bad_signature: u64,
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
    /// A frame that signing refused, counted.
    Refused {
        /// The frame and why.
        refused: Refused,
        /// The first refusal of its kind, which the receiver logs.
        first: bool,
    },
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
            rejected_unsigned: 0,
            rejected_bad_signature: 0,
        }
    }

    /// Takes one read of the transport, judged by signing ([`Received`]) and received at
    /// `now`: an autopilot HEARTBEAT updates the tracked state, other messages are ignored,
    /// malformed frames, refused frames and errors are counted.
    pub fn handle_read(
        &mut self,
        read: Result<Received, MessageReadError>,
        mode: ReadMode,
        now: Instant,
    ) -> ReadOutcome {
        match read {
            Ok(Received::Message(header, message)) => {
                if let apm::MavMessage::HEARTBEAT(heartbeat) = message {
                    self.observe_heartbeat(header, &heartbeat, now);
                }
                ReadOutcome::Message
            }
            Ok(Received::Refused(refused)) => {
                let counter = match refused.refusal {
                    Refusal::Unsigned => &mut self.rejected_unsigned,
                    Refusal::BadSignature => &mut self.rejected_bad_signature,
                };
                *counter += 1;
                ReadOutcome::Refused {
                    refused,
                    first: *counter == 1,
                }
            }
            Ok(Received::Malformed(error)) | Err(MessageReadError::Parse(error)) => {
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
            rejected_unsigned: self.rejected_unsigned,
            rejected_bad_signature: self.rejected_bad_signature,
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

/// The transport under a read, which decides what an end of stream means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadMode {
    /// UDP: an empty datagram reads as end of stream, and is only a malformed packet.
    Udp,
    /// Serial: end of stream means the port is gone.
    Serial,
}

/// Logs the first refusal of each kind, with what would fix it; the rest only count, so a
/// chatty wrong peer cannot flood the log.
fn log_first_refusal(refused: &Refused, key_file: &Path) {
    let message = apm::MavMessage::default_message_from_id(refused.message_id).map_or_else(
        || format!("message id {}", refused.message_id),
        |message| message.message_name().to_owned(),
    );
    let (system, component) = (refused.system_id, refused.component_id);
    match refused.refusal {
        Refusal::Unsigned => tracing::warn!(
            "MAVLink signing: ignoring an unsigned {message} from system {system} \
             component {component}, because mavlink.accept_unsigned is false; later \
             unsigned frames are counted, not logged"
        ),
        Refusal::BadSignature => tracing::warn!(
            "MAVLink signing: ignoring a {message} from system {system} component \
             {component} whose signature does not match the key in {} (or whose \
             timestamp is stale); later ones are counted, not logged",
            key_file.display()
        ),
    }
}

/// Why signing refused a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// No signature (MAVLink 1, or MAVLink 2 without the signed flag).
    Unsigned,
    /// A signature that the key does not reproduce, or a timestamp not newer than the
    /// sender's last one.
    BadSignature,
}

/// A frame that signing refused, and whose it was.
#[derive(Debug, Clone, Copy)]
pub struct Refused {
    /// Why.
    pub refusal: Refusal,
    /// The sender's system id.
    pub system_id: u32,
    /// The sender's component id.
    pub component_id: u8,
    /// The refused message's id.
    pub message_id: u32,
}

/// What the receiver makes of one frame that passed the CRC.
// Made and matched once per frame; boxing the message would allocate per frame instead.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Received {
    /// Accepted by signing (or no signing) and decoded.
    Message(MavHeader, apm::MavMessage),
    /// Accepted, but the payload does not decode (e.g. an out-of-range enum).
    Malformed(ParserError),
    /// Refused by signing; not decoded.
    Refused(Refused),
}

/// The bytes under the link.
enum Transport {
    /// mavlink's UDP connection: `udpout` sends to a fixed address, `udpin` replies to the
    /// last sender. Its raw read gives up after the socket's read timeout.
    Udp(mavlink::Connection<apm::MavMessage>),
    /// A serial port read through mavlink's frame reader, whose single read waits at most
    /// the port timeout. (mavlink's serial connection retries a raw read's timeouts
    /// forever, so its receiver would never notice a stop.)
    Serial {
        reader: Mutex<MavlinkReader<Box<dyn serialport::SerialPort>>>,
        writer: Mutex<Box<dyn serialport::SerialPort>>,
    },
}

impl Transport {
    /// Opens a URL that [`check_url`] accepted.
    fn open(url: &str, read_timeout: Duration) -> io::Result<Self> {
        let invalid = |reason: &str| io::Error::new(io::ErrorKind::InvalidInput, reason);
        if let Some(rest) = url.strip_prefix("serial:") {
            let (device, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| invalid("expected serial:DEVICE:BAUD"))?;
            let baud = baud
                .parse()
                .map_err(|_| invalid("the baud rate is not a number"))?;
            // 8N1 without flow control, as ArduPilot's serial ports run.
            let port = serialport::new(device, baud)
                .data_bits(serialport::DataBits::Eight)
                .parity(serialport::Parity::None)
                .stop_bits(serialport::StopBits::One)
                .flow_control(serialport::FlowControl::None)
                .timeout(read_timeout)
                .open()?;
            let writer = port.try_clone()?;
            return Ok(Self::Serial {
                reader: Mutex::new(MavlinkReader::new(port)),
                writer: Mutex::new(writer),
            });
        }
        match ConnectionAddress::parse_address(url)? {
            ConnectionAddress::Udp(udp) => {
                let mut connection = udp
                    .read_timeout(read_timeout)
                    .connect::<apm::MavMessage>()?;
                // Autopilots on old firmware or links still speak MAVLink 1; we send MAVLink 2.
                connection.set_allow_recv_any_version(true);
                Ok(Self::Udp(connection))
            }
            // Unreachable after `check_url`, unless another crate enables more transports.
            _ => Err(invalid("only udpin, udpout and serial are supported")),
        }
    }

    /// The next frame that passes the CRC, MAVLink 1 or 2; a timeout is an I/O error.
    fn read_frame(&self) -> Result<MAVLinkMessageRaw, MessageReadError> {
        match self {
            Self::Udp(connection) => connection.recv_raw(),
            Self::Serial { reader, .. } => lock(reader).read_any_raw_message::<apm::MavMessage>(),
        }
    }

    fn mode(&self) -> ReadMode {
        match self {
            Self::Udp(_) => ReadMode::Udp,
            Self::Serial { .. } => ReadMode::Serial,
        }
    }

    fn write_frame(&self, frame: MAVLinkV2MessageRaw) -> Result<(), MessageWriteError> {
        match self {
            Self::Udp(connection) => connection.send_raw(&MAVLinkMessageRaw::V2(frame)).map(drop),
            Self::Serial { writer, .. } => lock(writer)
                .write_all(frame.raw_bytes())
                .map_err(MessageWriteError::Io),
        }
    }
}

/// MAVLink 2 signing on a signed link.
struct Signing {
    /// The key, our link id, our timestamp and each sender's last timestamp.
    data: SigningData,
    accept_unsigned: bool,
    /// Named in log lines; the key itself never is.
    key_file: PathBuf,
}

/// The transport plus what every frame needs: a sequence number and, maybe, a signature.
struct Wire {
    transport: Transport,
    signing: Option<Signing>,
    /// The next sequence number. Held while a frame is written, so numbers follow write order.
    sequence: Mutex<u8>,
}

impl Wire {
    fn send(&self, header: MavHeader, message: &apm::MavMessage) -> Result<(), MavlinkError> {
        let mut sequence = lock(&self.sequence);
        let header = MavHeader {
            sequence: *sequence,
            ..header
        };
        let mut frame = MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(signing) => {
                frame.serialize_message_for_signing(header, message);
                signing.data.sign_message(&mut frame);
            }
            None => frame.serialize_message(header, message),
        }
        *sequence = sequence.wrapping_add(1);
        let name = message.message_name();
        self.transport
            .write_frame(frame)
            .map_err(|error| match error {
                MessageWriteError::Io(source) => MavlinkError::Io {
                    message: name,
                    source,
                },
                other => MavlinkError::Encode {
                    message: name,
                    reason: other.to_string(),
                },
            })
    }

    fn receive(&self) -> Result<Received, MessageReadError> {
        let frame = self.transport.read_frame()?;
        Ok(judge_frame(&frame, self.signing.as_ref()))
    }
}

/// Applies signing (if any) to a frame that passed the CRC, then decodes it.
fn judge_frame(frame: &MAVLinkMessageRaw, signing: Option<&Signing>) -> Received {
    if let Some(signing) = signing {
        let signed_v2 = match frame {
            MAVLinkMessageRaw::V2(v2)
                if v2.incompatibility_flags() & consts::v2::IFLAG_SIGNED != 0 =>
            {
                Some(v2)
            }
            _ => None,
        };
        let (accepted, refusal) = match signed_v2 {
            // Checks the signature and that the timestamp moved on (replay protection).
            Some(v2) => (signing.data.verify_signature(v2), Refusal::BadSignature),
            None => (signing.accept_unsigned, Refusal::Unsigned),
        };
        if !accepted {
            return Received::Refused(Refused {
                refusal,
                system_id: frame.system_id(),
                component_id: frame.component_id(),
                message_id: frame.message_id(),
            });
        }
    }
    Received::decode(frame)
}

impl Received {
    /// Decodes a frame that passed the CRC, as a link without signing does.
    pub fn decode(frame: &MAVLinkMessageRaw) -> Self {
        let header = MavHeader {
            sequence: frame.sequence(),
            system_id: frame.system_id(),
            component_id: frame.component_id(),
        };
        match apm::MavMessage::parse(frame.version(), frame.message_id(), frame.payload()) {
            Ok(message) => Self::Message(header, message),
            Err(error) => Self::Malformed(error),
        }
    }
}

/// The open link: a transport plus the receiver and heartbeat threads.
///
/// Dropping it (or [`MavlinkLink::shutdown`]) stops and joins both threads.
pub struct MavlinkLink {
    wire: Arc<Wire>,
    shared: Arc<Shared>,
    header: MavHeader,
    heartbeat_timeout_s: f32,
    send_obstacle_distance: bool,
    opened: Instant,
    threads: Vec<JoinHandle<()>>,
}

impl MavlinkLink {
    /// Opens the connection named by `config.url`, reads the signing key if one is
    /// configured, and starts the receiver and heartbeat threads. Our first HEARTBEAT goes
    /// out at once, which is what lets a `udpin` autopilot learn where to reply.
    ///
    /// # Errors
    /// [`MavlinkError::InvalidConfig`] for a bad config (a bad URL names `url`),
    /// [`MavlinkError::SigningKey`] for an unusable key file,
    /// [`MavlinkError::Connect`] when the socket or device cannot be opened,
    /// [`MavlinkError::Spawn`] when a thread cannot start.
    pub fn connect(config: &MavlinkConfig) -> Result<Self, MavlinkError> {
        config.validate()?;
        let signing = match &config.signing_key_file {
            Some(path) => {
                let SigningKey(key) = SigningKey::load(path)?;
                tracing::info!(
                    key_file = %path.display(),
                    link_id = config.signing_link_id,
                    unsigned = if config.accept_unsigned { "accepted" } else { "refused" },
                    "MAVLink 2 signing on"
                );
                Some(Signing {
                    data: SigningData::from_config(SigningConfig::new(
                        key,
                        config.signing_link_id,
                        true,
                        config.accept_unsigned,
                    )),
                    accept_unsigned: config.accept_unsigned,
                    key_file: path.clone(),
                })
            }
            None => None,
        };
        let transport =
            Transport::open(&config.url, Duration::from_secs_f32(config.recv_timeout_s)).map_err(
                |source| MavlinkError::Connect {
                    url: config.url.clone(),
                    source,
                },
            )?;
        let wire = Arc::new(Wire {
            transport,
            signing,
            sequence: Mutex::new(0),
        });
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
            wire,
            shared,
            header,
            heartbeat_timeout_s: config.heartbeat_timeout_s,
            send_obstacle_distance: config.send_obstacle_distance,
            opened: Instant::now(),
            threads: Vec::with_capacity(2),
        };
        // On failure `link` drops here, which stops and joins any thread already started.
        let (wire, shared) = (Arc::clone(&link.wire), Arc::clone(&link.shared));
        link.spawn("receiver", move || receive_loop(&wire, &shared))?;
        let (wire, shared) = (Arc::clone(&link.wire), Arc::clone(&link.shared));
        link.spawn("heartbeat", move || {
            heartbeat_loop(&wire, &shared, header);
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
    /// [`VELOCITY_AND_YAW_RATE_TYPE_MASK`]: vx = forward, vy = right, vz = down, and
    /// `yaw_rate` (rad/s, positive turns the nose right). ArduPilot stops the vehicle 3 s
    /// after the last setpoint, so call it every control tick.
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
            ("yaw_rate_radps", velocity.yaw_rate_radps),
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
            type_mask: apm::PositionTargetTypemask::from_bits_retain(
                VELOCITY_AND_YAW_RATE_TYPE_MASK,
            ),
            vx: velocity.forward_mps,
            vy: velocity.right_mps,
            vz: velocity.down_mps,
            yaw_rate: velocity.yaw_rate_radps,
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
        self.send_velocity(VelocityCommand::HOLD)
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
        self.wire.send(self.header, message)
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

/// Our HEARTBEAT: we are an onboard controller, not an autopilot, and we are running.
fn heartbeat_loop(wire: &Wire, shared: &Shared, header: MavHeader) {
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
        if let Err(error) = wire.send(header, &heartbeat) {
            lock(&shared.tracker).count_io_error();
            tracing::warn!("{error}");
        }
        if shared.stop.sleep(HEARTBEAT_PERIOD) {
            return;
        }
    }
}

/// Reads frames until stopped. Malformed frames are skipped and counted, frames that signing
/// refuses are counted (and the first of each kind logged); I/O errors are counted, logged
/// and followed by a growing pause, so a dead link never becomes a busy loop.
fn receive_loop(wire: &Wire, shared: &Shared) {
    let mut backoff = BACKOFF_INITIAL;
    while !shared.stop.is_stopped() {
        let received = wire.receive();
        let outcome =
            lock(&shared.tracker).handle_read(received, wire.transport.mode(), Instant::now());
        match outcome {
            ReadOutcome::Message => backoff = BACKOFF_INITIAL,
            ReadOutcome::Idle | ReadOutcome::Skipped => {}
            ReadOutcome::Refused { refused, first } => {
                backoff = BACKOFF_INITIAL;
                if let (true, Some(signing)) = (first, &wire.signing) {
                    log_first_refusal(&refused, &signing.key_file);
                }
            }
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
        Ok(Received::Message(header, message))
    }

    type ReadResult = Result<Received, MessageReadError>;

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

    // Signing, on frames as the transports deliver them.
    use mavlink::MAVLinkV1MessageRaw;

    const KEY: [u8; 32] = [0x5a; 32];
    const OTHER_KEY: [u8; 32] = [0xa5; 32];

    fn signing(accept_unsigned: bool) -> Signing {
        Signing {
            data: SigningData::from_config(SigningConfig::new(KEY, 0, true, accept_unsigned)),
            accept_unsigned,
            key_file: PathBuf::from("/etc/asternav/mavlink-signing.key"),
        }
    }

    /// A peer's signer with its own link id and timestamps.
    fn signer(key: [u8; 32]) -> SigningData {
        SigningData::from_config(SigningConfig::new(key, 3, true, false))
    }

    fn plain_heartbeat() -> apm::MavMessage {
        apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 4,
            ..apm::HEARTBEAT_DATA::DEFAULT
        })
    }

    const PEER: MavHeader = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 7,
    };

    fn v2_frame(signer: Option<&SigningData>) -> MAVLinkMessageRaw {
        let mut frame = MAVLinkV2MessageRaw::new();
        match signer {
            Some(signer) => {
                frame.serialize_message_for_signing(PEER, &plain_heartbeat());
                signer.sign_message(&mut frame);
            }
            None => frame.serialize_message(PEER, &plain_heartbeat()),
        }
        MAVLinkMessageRaw::V2(frame)
    }

    fn v1_frame() -> MAVLinkMessageRaw {
        let mut frame = MAVLinkV1MessageRaw::new();
        frame.serialize_message(PEER, &plain_heartbeat());
        MAVLinkMessageRaw::V1(frame)
    }

    fn verdict(received: Received) -> Result<(MavHeader, apm::MavMessage), Refusal> {
        match received {
            Received::Message(header, message) => Ok((header, message)),
            Received::Refused(refused) => {
                assert_eq!((refused.system_id, refused.component_id), (1, 1));
                assert_eq!(refused.message_id, 0, "HEARTBEAT");
                Err(refused.refusal)
            }
            Received::Malformed(error) => panic!("malformed: {error}"),
        }
    }

    #[test]
    fn a_signed_link_hears_only_frames_signed_with_its_key_and_each_only_once() {
        let signing = signing(false);
        let peer = signer(KEY);
        let first = v2_frame(Some(&peer));
        let (header, message) = verdict(judge_frame(&first, Some(&signing))).unwrap();
        assert_eq!(header, PEER);
        assert_eq!(message, plain_heartbeat());
        // The same bytes again are a replay: the timestamp did not move on.
        assert_eq!(
            verdict(judge_frame(&first, Some(&signing))).unwrap_err(),
            Refusal::BadSignature
        );
        assert!(verdict(judge_frame(&v2_frame(Some(&peer)), Some(&signing))).is_ok());
        let wrong = v2_frame(Some(&signer(OTHER_KEY)));
        assert_eq!(
            verdict(judge_frame(&wrong, Some(&signing))).unwrap_err(),
            Refusal::BadSignature
        );
        for unsigned in [v2_frame(None), v1_frame()] {
            assert_eq!(
                verdict(judge_frame(&unsigned, Some(&signing))).unwrap_err(),
                Refusal::Unsigned
            );
        }
    }

    #[test]
    fn accept_unsigned_lets_unsigned_frames_in_but_never_bad_signatures() {
        let signing = signing(true);
        for unsigned in [v2_frame(None), v1_frame()] {
            assert!(verdict(judge_frame(&unsigned, Some(&signing))).is_ok());
        }
        let wrong = v2_frame(Some(&signer(OTHER_KEY)));
        assert_eq!(
            verdict(judge_frame(&wrong, Some(&signing))).unwrap_err(),
            Refusal::BadSignature
        );
    }

    #[test]
    fn malformed_frames_empty_datagrams_and_failures_are_counted_apart() {
        let now = Instant::now();
        let mut tracker = LinkTracker::new(1, 1);
        let eof = || Err(MessageReadError::Io(io::ErrorKind::UnexpectedEof.into()));
        let parse = Err(MessageReadError::Parse(ParserError::UnknownMessage {
            id: 9999,
        }));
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

    #[test]
    fn refused_frames_are_counted_by_kind_and_never_heard_as_the_autopilot() {
        let now = Instant::now();
        let mut tracker = LinkTracker::new(0, 0);
        let signing = signing(false);
        let wrong = v2_frame(Some(&signer(OTHER_KEY)));
        let reads = [
            (&wrong, Refusal::BadSignature, true),
            (&wrong, Refusal::BadSignature, false),
            (&v1_frame(), Refusal::Unsigned, true),
        ];
        for (frame, refusal, first_of_kind) in reads {
            let received = judge_frame(frame, Some(&signing));
            match tracker.handle_read(Ok(received), ReadMode::Udp, now) {
                ReadOutcome::Refused { refused, first } => {
                    assert_eq!((refused.refusal, first), (refusal, first_of_kind));
                }
                other => panic!("{other:?}"),
            }
        }
        let status = tracker.status(now, 3.0);
        assert_eq!(status.link, LinkState::NeverSeen);
        assert_eq!(
            (status.rejected_bad_signature, status.rejected_unsigned),
            (2, 1)
        );
        assert_eq!((status.parse_errors, status.io_errors), (0, 0));
    }

    #[test]
    fn an_unsigned_link_hears_everything() {
        for frame in [
            v2_frame(None),
            v1_frame(),
            v2_frame(Some(&signer(OTHER_KEY))),
        ] {
            assert_eq!(
                verdict(judge_frame(&frame, None)).unwrap().1,
                plain_heartbeat()
            );
        }
    }

    #[test]
    fn our_frames_carry_a_signature_that_the_key_checks() {
        let ours = signing(false);
        let mut frame = MAVLinkV2MessageRaw::new();
        frame.serialize_message_for_signing(PEER, &plain_heartbeat());
        ours.data.sign_message(&mut frame);
        assert_eq!(frame.signature_link_id(), 0);
        let peer = |key| SigningData::from_config(SigningConfig::new(key, 9, true, false));
        assert!(peer(KEY).verify_signature(&frame));
        assert!(!peer(OTHER_KEY).verify_signature(&frame));
    }

    #[test]
    fn key_files_hold_32_raw_bytes_or_64_hex_digits() {
        let raw: Vec<u8> = (0..32).map(|i| i * 7 + 200).map(|b: u32| b as u8).collect();
        assert_eq!(
            SigningKey::from_file_contents(&raw).unwrap().0.to_vec(),
            raw
        );
        let hex: String = raw.iter().map(|b| format!("{b:02X}")).collect();
        for text in [hex.clone(), hex.to_lowercase(), format!("  {hex}\n")] {
            assert_eq!(
                SigningKey::from_file_contents(text.as_bytes())
                    .unwrap()
                    .0
                    .to_vec(),
                raw
            );
        }
        // MAVProxy's `signing setup PASSPHRASE` key is SHA-256 of the passphrase; `sha256sum`
        // prints it as 64 hex digits, which is the file format.
        let expected: [u8; 32] =
            <sha2::Sha256 as sha2::Digest>::digest(b"secret passphrase").into();
        // (`printf %s "secret passphrase" | sha256sum`)
        let sha256sum = "b6a2b12beb4179538bfb42423cce2e98ccdebcc684145ba977f2f80630eb278e  -\n";
        let printed = sha256sum.split_whitespace().next().unwrap();
        let from_text = SigningKey::from_file_contents(printed.as_bytes()).unwrap();
        assert_eq!(from_text.0, expected);
    }

    #[test]
    fn bad_key_files_are_refused_without_quoting_them() {
        let half: String = "c0ffee".repeat(6)[..32].to_owned();
        let cases: [(&[u8], &str); 6] = [
            (b"", "found 0 bytes"),
            (&[1; 31], "found 31 bytes"),
            (&[1; 33], "found 33 bytes"),
            (half.as_bytes(), "half a key"),
            (&[b'g'; 64], "not all are hexadecimal"),
            (&[0; 32], "all zeros"),
        ];
        for (contents, expected) in cases {
            let err = SigningKey::from_file_contents(contents).unwrap_err();
            assert!(err.contains(expected), "{contents:?}: {err}");
            assert!(!err.contains("c0ffee") && !err.contains("ggg"), "{err}");
        }
        let zeros_in_hex = "0".repeat(64);
        let err = SigningKey::from_file_contents(zeros_in_hex.as_bytes()).unwrap_err();
        assert!(err.contains("all zeros"), "{err}");
        assert_eq!(format!("{:?}", SigningKey(KEY)), "SigningKey(..)");
    }
}
