//! The peers the software-in-the-loop simulator plays or brings around the runtime, each
//! on its own threads:
//! - [`Autopilot`]: an ArduCopter armed in GUIDED on MAVLink over UDP, which heartbeats,
//!   takes setpoints, leaves GUIDED and comes back between flights, and suffers the link's
//!   faults (loss, reboot);
//! - [`CameraPeer`]: the Zenoh session the runtime connects to, which publishes the camera's
//!   frames and collects the runtime's stats and plans ([`RuntimeReports`]);
//! - [`Flood`]: a second Zenoh peer that floods the camera key with garbage;
//! - [`Monitor`]: the sampler of the runtime's resident memory.

use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{Connectable, MavConnection, MavHeader, UdpConfig, UdpMode};
use ndarray::Array2;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use super::{RssSample, SetpointFate, StatsSample};
use crate::onboard::mavlink_link::{CopterMode, SETPOINT_FRAME};
use crate::onboard::telemetry::{CommandReport, open_peer_session};
use crate::planner::VelocityCommand;
use crate::sim::flight::FlightError;
use crate::wire::{FrameEncoding, FrameHeader, encode_frame};

/// ArduCopter's system and autopilot component ids.
const AUTOPILOT_SYSTEM: u8 = 1;
const AUTOPILOT_COMPONENT: u8 = 1;
const HEARTBEAT_PERIOD: Duration = Duration::from_millis(500);
/// Most flood messages sent in one burst when the flood thread falls behind its rate.
const FLOOD_BURST: u64 = 50;

pub(super) fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Faults of the MAVLink link, set by the pilot and read by the autopilot's threads.
#[derive(Debug, Default)]
pub(super) struct LinkFaults {
    /// The datagram loss probability, as f64 bits (0 = no loss).
    loss_bits: AtomicU64,
    pub(super) rebooting: AtomicBool,
}

impl LinkFaults {
    fn loss(&self) -> f64 {
        f64::from_bits(self.loss_bits.load(Ordering::Acquire))
    }

    pub(super) fn set_loss(&self, fraction: f64) {
        self.loss_bits.store(fraction.to_bits(), Ordering::Release);
    }

    /// Whether the next datagram is lost.
    fn loses(&self, rng: &mut ChaCha8Rng) -> bool {
        let loss = self.loss();
        loss > 0.0 && rng.random::<f64>() < loss
    }
}

/// What the autopilot has seen, shared between its threads and the pilot.
#[derive(Debug, Default)]
pub(super) struct AutopilotBook {
    /// The newest accepted setpoint not yet taken by a tick.
    pub(super) pending: Option<VelocityCommand>,
    pub(super) last_accepted: Option<Instant>,
    pub(super) arrivals: Vec<(Instant, [f32; 3], SetpointFate)>,
    pub(super) accepted_total: u64,
    pub(super) heartbeats: u64,
    pub(super) heartbeats_lost: u64,
}

/// The simulated autopilot: heartbeats, and the setpoints the runtime sent.
pub(super) struct Autopilot {
    pub(super) book: Arc<Mutex<AutopilotBook>>,
    pub(super) faults: Arc<LinkFaults>,
    /// The flight mode its heartbeats announce (ArduCopter's `custom_mode`).
    mode: Arc<AtomicU32>,
    connection: Arc<dyn MavConnection<MavMessage> + Sync + Send>,
    running: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

const AUTOPILOT_HEADER: MavHeader = MavHeader {
    system_id: AUTOPILOT_SYSTEM as u32,
    component_id: AUTOPILOT_COMPONENT,
    sequence: 0,
};

/// An armed quadrotor's HEARTBEAT in `custom_mode`.
fn heartbeat(custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

impl Autopilot {
    /// Binds a loopback UDP port and starts heartbeating to whoever talks to it; `seed`
    /// decides which datagrams an injected loss drops.
    pub(super) fn start(seed: u64) -> Result<(Self, u16), FlightError> {
        let io =
            |what: &str, e: std::io::Error| FlightError::Pilot(format!("autopilot {what}: {e}"));
        let socket = UdpSocket::bind("127.0.0.1:0").map_err(|e| io("bind", e))?;
        let port = socket.local_addr().map_err(|e| io("address", e))?.port();
        let connection = UdpConfig::from_socket(socket, UdpMode::Udpin)
            .map_err(|e| io("socket", e))?
            .read_timeout(Duration::from_millis(50))
            .connect::<MavMessage>()
            .map_err(|e| io("connect", e))?;
        let connection: Arc<dyn MavConnection<MavMessage> + Sync + Send> = Arc::new(connection);
        let book = Arc::new(Mutex::new(AutopilotBook::default()));
        let faults = Arc::new(LinkFaults::default());
        let running = Arc::new(AtomicBool::new(true));
        let mode = Arc::new(AtomicU32::new(CopterMode::Guided.custom_mode()));
        let beat = {
            let (connection, book, faults, mode, running) = (
                connection.clone(),
                book.clone(),
                faults.clone(),
                mode.clone(),
                running.clone(),
            );
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            std::thread::spawn(move || {
                while running.load(Ordering::Acquire) {
                    if !faults.rebooting.load(Ordering::Acquire) {
                        let lost = faults.loses(&mut rng);
                        if !lost {
                            // Nothing is sent until the runtime's first datagram names the peer.
                            let beat = heartbeat(mode.load(Ordering::Acquire));
                            let _ = connection.send(&AUTOPILOT_HEADER, &beat);
                        }
                        let mut book = lock(&book);
                        book.heartbeats += 1;
                        book.heartbeats_lost += u64::from(lost);
                    }
                    std::thread::sleep(HEARTBEAT_PERIOD);
                }
            })
        };
        let listen = {
            let (connection, book, faults, running) = (
                connection.clone(),
                book.clone(),
                faults.clone(),
                running.clone(),
            );
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(1));
            std::thread::spawn(move || {
                while running.load(Ordering::Acquire) {
                    let Ok((_, message)) = connection.recv() else {
                        continue;
                    };
                    // Every datagram runs the loss lottery, heartbeats included.
                    let lost = faults.loses(&mut rng);
                    let MavMessage::SET_POSITION_TARGET_LOCAL_NED(setpoint) = message else {
                        continue;
                    };
                    if setpoint.coordinate_frame != SETPOINT_FRAME {
                        continue;
                    }
                    let now = Instant::now();
                    let fate = if lost {
                        SetpointFate::Lost
                    } else if faults.rebooting.load(Ordering::Acquire) {
                        SetpointFate::Ignored
                    } else {
                        SetpointFate::Accepted
                    };
                    let mut book = lock(&book);
                    book.arrivals
                        .push((now, [setpoint.vx, setpoint.vy, setpoint.vz], fate));
                    if fate == SetpointFate::Accepted {
                        book.pending = Some(VelocityCommand {
                            forward_mps: setpoint.vx,
                            right_mps: setpoint.vy,
                            down_mps: setpoint.vz,
                            yaw_rate_radps: setpoint.yaw_rate,
                        });
                        book.last_accepted = Some(now);
                        book.accepted_total += 1;
                    }
                }
            })
        };
        Ok((
            Self {
                book,
                faults,
                mode,
                connection,
                running,
                threads: vec![beat, listen],
            },
            port,
        ))
    }

    /// Forgets everything of the previous flight but the session total.
    pub(super) fn begin_flight(&self) {
        let mut book = lock(&self.book);
        book.pending = None;
        book.last_accepted = None;
        book.arrivals.clear();
        book.heartbeats = 0;
        book.heartbeats_lost = 0;
    }

    /// Switches to `mode` and announces it at once, outside the heartbeat count of the
    /// flight (a mode change, not a heartbeat due).
    pub(super) fn set_mode(&self, mode: CopterMode) {
        self.mode.store(mode.custom_mode(), Ordering::Release);
        let _ = self
            .connection
            .send(&AUTOPILOT_HEADER, &heartbeat(mode.custom_mode()));
    }

    pub(super) fn stop(&mut self) {
        self.running.store(false, Ordering::Release);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

/// What a subscriber does with each payload.
type PayloadSink = Box<dyn Fn(&[u8]) + Send + Sync>;

/// What the camera peer collects from the runtime's telemetry; it outlives a reconnection.
#[derive(Debug, Clone, Default)]
pub(super) struct RuntimeReports {
    /// Every `<prefix>/stats` message.
    pub(super) stats: Arc<Mutex<Vec<StatsSample>>>,
    /// The newest `<prefix>/cmd` message: what the runtime decided last, and from which frame.
    pub(super) newest_plan: Arc<Mutex<Option<CommandReport>>>,
}

/// The simulator's Zenoh peer: it listens where the runtime connects, publishes the camera's
/// frames on `frame_key` and keeps the runtime's reports from `<prefix>/stats` and `/cmd`.
pub(super) struct CameraPeer {
    pub(super) session: Arc<zenoh::Session>,
    pub(super) publisher: zenoh::pubsub::Publisher<'static>,
    subscribers: [zenoh::pubsub::Subscriber<()>; 2],
}

impl CameraPeer {
    pub(super) fn open(
        locator: &str,
        frame_key: &str,
        prefix: &str,
        reports: &RuntimeReports,
        session_start: Instant,
    ) -> Result<Self, FlightError> {
        let session = open_peer_session(&[locator.to_owned()], &[]).map_err(FlightError::Pilot)?;
        let publisher = session
            .declare_publisher(frame_key.to_owned())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| FlightError::Pilot(format!("declaring {frame_key}: {e}")))?;
        let subscribe = |topic: &str, keep: PayloadSink| {
            let key = format!("{prefix}/{topic}");
            session
                .declare_subscriber(key.clone())
                .callback(move |sample| keep(&sample.payload().to_bytes()))
                .wait()
                .map_err(|e| FlightError::Pilot(format!("subscribing to {key}: {e}")))
        };
        let stats = reports.stats.clone();
        let newest_plan = reports.newest_plan.clone();
        let subscribers = [
            subscribe(
                "stats",
                Box::new(move |payload| {
                    if let Ok(value) = serde_json::from_slice(payload) {
                        lock(&stats).push(StatsSample {
                            session_s: session_start.elapsed().as_secs_f64(),
                            stats: value,
                        });
                    }
                }),
            )?,
            subscribe(
                "cmd",
                Box::new(move |payload| {
                    if let Ok(report) = serde_json::from_slice(payload) {
                        *lock(&newest_plan) = Some(report);
                    }
                }),
            )?,
        ];
        Ok(Self {
            session,
            publisher,
            subscribers,
        })
    }

    /// Closes the session: to the runtime, its camera peer is gone.
    pub(super) fn close(self) {
        let Self {
            session,
            publisher,
            subscribers,
        } = self;
        drop(publisher);
        drop(subscribers);
        if let Err(e) = session.close().wait() {
            tracing::warn!("closing the simulator's Zenoh session: {e}");
        }
    }
}

/// Samples the runtime's resident memory in the background.
pub(super) struct Monitor {
    pub(super) pid: Arc<AtomicU32>,
    pub(super) rss: Arc<Mutex<Vec<RssSample>>>,
    running: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Monitor {
    pub(super) fn start(period: Duration, session_start: Instant) -> Self {
        let pid = Arc::new(AtomicU32::new(0));
        let rss = Arc::new(Mutex::new(Vec::new()));
        let running = Arc::new(AtomicBool::new(true));
        let thread = {
            let (pid, rss, running) = (pid.clone(), rss.clone(), running.clone());
            std::thread::spawn(move || {
                let mut next = Instant::now();
                while running.load(Ordering::Acquire) {
                    if Instant::now() >= next {
                        next += period;
                        let process = pid.load(Ordering::Acquire);
                        if let Some((rss_kib, anon_kib)) = resident_kib(process) {
                            lock(&rss).push(RssSample {
                                session_s: session_start.elapsed().as_secs_f64(),
                                pid: process,
                                rss_kib,
                                anon_kib,
                            });
                        }
                    }
                    std::thread::sleep(Duration::from_millis(50).min(period));
                }
            })
        };
        Self {
            pid,
            rss,
            running,
            thread: Some(thread),
        }
    }

    pub(super) fn stop(&mut self) {
        self.running.store(false, Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// `VmRSS` and `RssAnon` of a live process, KiB.
fn resident_kib(pid: u32) -> Option<(u64, u64)> {
    if pid == 0 {
        return None;
    }
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = status.lines().find(|line| line.starts_with(name))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some((field("VmRSS:")?, field("RssAnon:")?))
}

/// A second Zenoh peer publishing garbage on the camera key.
pub(super) struct Flood {
    running: Arc<AtomicBool>,
    thread: JoinHandle<Result<u64, String>>,
}

impl Flood {
    /// Starts the flood's thread, which connects its own session (so the flight's ticks,
    /// and the camera's frames, never wait for it) and publishes until stopped.
    pub(super) fn start(
        endpoint: String,
        key: String,
        rate_hz: f64,
        seed: u64,
        size: (usize, usize),
    ) -> Self {
        let running = Arc::new(AtomicBool::new(true));
        let thread = {
            let running = running.clone();
            std::thread::spawn(move || {
                let session = open_peer_session(&[], &[endpoint])?;
                let publisher = session
                    .declare_publisher(key.clone())
                    .congestion_control(CongestionControl::Drop)
                    .wait()
                    .map_err(|e| format!("declaring {key}: {e}"))?;
                let (wrong_size, truncated) = malformed_frames(size);
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut noise = Vec::new();
                let started = Instant::now();
                let mut sent = 0_u64;
                while running.load(Ordering::Acquire) {
                    let due = (started.elapsed().as_secs_f64() * rate_hz) as u64;
                    for _ in 0..due.saturating_sub(sent).min(FLOOD_BURST) {
                        let payload = match sent % 3 {
                            0 => {
                                noise.resize(rng.random_range(1..=256), 0);
                                rng.fill_bytes(&mut noise);
                                noise.as_slice()
                            }
                            1 => wrong_size.as_slice(),
                            _ => truncated.as_slice(),
                        };
                        let _ = publisher.put(payload).wait();
                        sent += 1;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                drop(publisher);
                let _ = session.close().wait();
                Ok(sent)
            })
        };
        Self { running, thread }
    }

    /// Stops the flood; returns how many messages it published.
    pub(super) fn stop(self) -> Result<u64, FlightError> {
        self.running.store(false, Ordering::Release);
        match self.thread.join() {
            Ok(result) => result.map_err(|e| FlightError::Pilot(format!("zenoh-flood: {e}"))),
            Err(_) => Err(FlightError::Pilot(
                "the zenoh-flood thread panicked".to_owned(),
            )),
        }
    }
}

/// Two `ANFR` messages the runtime must skip: a well-formed frame of the wrong size, and a
/// header of the right size whose pixels are cut short.
fn malformed_frames(size: (usize, usize)) -> (Vec<u8>, Vec<u8>) {
    let header = FrameHeader {
        width: 4,
        height: 3,
        encoding: FrameEncoding::F32,
        sequence: 1,
        capture_time_unix_ns: 0,
    };
    let mut wrong_size = Vec::new();
    encode_frame(
        &header,
        &Array2::<f32>::zeros((3, 4)).view(),
        &mut wrong_size,
    );
    let mut truncated = wrong_size.clone();
    // Width and height sit at bytes 8 and 10 of the header (docs/telemetry.md).
    truncated[8..10].copy_from_slice(&(size.1 as u16).to_le_bytes());
    truncated[10..12].copy_from_slice(&(size.0 as u16).to_le_bytes());
    (wrong_size, truncated)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::decode_frame_into;

    #[test]
    fn the_flood_frames_are_refused_by_the_runtime_decoder() {
        let (wrong_size, truncated) = malformed_frames((288, 384));
        let mut image = Array2::zeros((288, 384));
        assert!(decode_frame_into(&wrong_size, &mut image.view_mut()).is_err());
        assert!(decode_frame_into(&truncated, &mut image.view_mut()).is_err());
        // Both carry the frame magic, so they reach the size checks rather than the first byte.
        assert_eq!(&wrong_size[..4], b"ANFR");
        assert_eq!(&truncated[..4], b"ANFR");
    }

    #[test]
    fn loss_draws_follow_the_seed_and_the_fraction() {
        let faults = LinkFaults::default();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        assert!(
            !(0..1000).any(|_| faults.loses(&mut rng)),
            "no loss by default"
        );
        faults.set_loss(0.3);
        let draws = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..10_000)
                .map(|_| faults.loses(&mut rng))
                .collect::<Vec<_>>()
        };
        let lost = draws(7).iter().filter(|&&l| l).count();
        // Binomial(10 000, 0.3): sd 46, so ±200 is over 4 sd.
        assert!((2800..3200).contains(&lost), "{lost}");
        assert_eq!(draws(7), draws(7));
        assert_ne!(draws(7), draws(8));
    }

    #[test]
    fn resident_memory_of_this_process_is_read() {
        let (kib, anon_kib) = resident_kib(std::process::id()).unwrap();
        assert!(kib > 100, "{kib} KiB");
        // Anonymous pages are a part of the resident set, and this test's heap is among them.
        assert!(0 < anon_kib && anon_kib <= kib, "{anon_kib} of {kib} KiB");
        assert_eq!(resident_kib(0), None);
    }
}
