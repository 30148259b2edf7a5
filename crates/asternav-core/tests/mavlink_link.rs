//! The MAVLink link against real peers on loopback: an autopilot played by the `mavlink` crate
//! itself, and a raw UDP socket that sends hand-made frames and garbage.
#![cfg(feature = "onboard")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use asternav_core::planner::VelocityCommand;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use asternav_core::onboard::mavlink_link::{
    CopterMode, LinkState, MavlinkConfig, MavlinkError, MavlinkLink, OBSTACLE_SECTORS,
    OBSTACLE_UNKNOWN_CM, obstacle_sectors,
};
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{
    Connectable, MavConnection, MavHeader, MessageData, SigningConfig, UdpConfig, UdpMode,
};
use ndarray::Array2;

const AUTOPILOT_SYSTEM: u8 = 1;
const AUTOPILOT_COMPONENT: u8 = 1;

/// ArduCopter's HEARTBEAT: a quadrotor running ArduPilot, in `custom_mode`, maybe armed.
fn copter_heartbeat(custom_mode: u32, armed: bool) -> MavMessage {
    let mut base_mode = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn autopilot_header() -> MavHeader {
    MavHeader {
        system_id: u32::from(AUTOPILOT_SYSTEM),
        component_id: AUTOPILOT_COMPONENT,
        sequence: 0,
    }
}

/// Polls `condition` every 10 ms until it holds; false after `timeout`.
fn wait_until(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if condition() {
            return true;
        }
        thread::sleep(Duration::from_millis(10));
    }
    condition()
}

/// What the fake autopilot heartbeats; `None` = silent.
type PeerState = Arc<Mutex<Option<(u32, bool)>>>;
type Received = Arc<Mutex<Vec<(Instant, MavHeader, MavMessage)>>>;

/// An autopilot built from the `mavlink` crate: `udpin` on a port bound before the link
/// starts, heartbeating at 10 Hz and recording everything it receives.
struct AutopilotPeer {
    state: PeerState,
    received: Received,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl AutopilotPeer {
    fn start() -> (Self, u16) {
        Self::start_signed(None)
    }

    /// An autopilot that signs with, and requires, `signing`'s key (when given).
    fn start_signed(signing: Option<SigningConfig>) -> (Self, u16) {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = socket.local_addr().unwrap().port();
        let mut connection = UdpConfig::from_socket(socket, UdpMode::Udpin)
            .unwrap()
            .read_timeout(Duration::from_millis(20))
            .connect::<MavMessage>()
            .unwrap();
        connection.setup_signing(signing);
        let connection = Arc::new(connection);
        let state: PeerState = Arc::new(Mutex::new(Some((4, true))));
        let received: Received = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let beat = {
            let (connection, state, stop) = (connection.clone(), state.clone(), stop.clone());
            thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let beating = *state.lock().unwrap();
                    if let Some((mode, armed)) = beating {
                        // Ok(0) until the link's first datagram tells udpin where to reply.
                        connection
                            .send(&autopilot_header(), &copter_heartbeat(mode, armed))
                            .unwrap();
                    }
                    thread::sleep(Duration::from_millis(100));
                }
            })
        };
        let record = {
            let (received, stop) = (received.clone(), stop.clone());
            thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    if let Ok((header, message)) = connection.recv() {
                        received
                            .lock()
                            .unwrap()
                            .push((Instant::now(), header, message));
                    }
                }
            })
        };
        let peer = Self {
            state,
            received,
            stop,
            threads: vec![beat, record],
        };
        (peer, port)
    }

    fn set(&self, heartbeat: Option<(u32, bool)>) {
        *self.state.lock().unwrap() = heartbeat;
    }

    fn setpoints_since(&self, since: Instant) -> Vec<apm::SET_POSITION_TARGET_LOCAL_NED_DATA> {
        let received = self.received.lock().unwrap();
        received
            .iter()
            .filter(|(time, ..)| *time >= since)
            .filter_map(|(_, _, message)| match message {
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(setpoint) => Some(setpoint.clone()),
                _ => None,
            })
            .collect()
    }

    fn heartbeat_count(&self) -> usize {
        let received = self.received.lock().unwrap();
        received
            .iter()
            .filter(|(_, _, message)| matches!(message, MavMessage::HEARTBEAT(_)))
            .count()
    }

    fn stop(self) -> Vec<(Instant, MavHeader, MavMessage)> {
        self.stop.store(true, Ordering::Relaxed);
        for thread in self.threads {
            thread.join().unwrap();
        }
        Arc::try_unwrap(self.received)
            .unwrap()
            .into_inner()
            .unwrap()
    }
}

fn link_config(url: String) -> MavlinkConfig {
    MavlinkConfig {
        url,
        heartbeat_timeout_s: 1.0,
        send_obstacle_distance: true,
        ..MavlinkConfig::default()
    }
}

#[test]
fn flies_setpoints_only_while_armed_in_guided_and_notices_a_lost_autopilot() {
    let (peer, port) = AutopilotPeer::start();
    // The contract URL form: udpout must also receive the autopilot's replies.
    let link = MavlinkLink::connect(&link_config(format!("udpout:127.0.0.1:{port}"))).unwrap();

    assert!(wait_until(Duration::from_secs(3), || link
        .status()
        .accepts_setpoints()));
    let status = link.status();
    assert_eq!(status.link, LinkState::Alive);
    assert!(status.armed);
    assert_eq!(status.mode, CopterMode::Guided);
    assert_eq!(
        (status.system_id, status.component_id),
        (AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT)
    );
    assert!(status.last_heartbeat_age_s.unwrap() < 0.5);

    let velocity = VelocityCommand {
        forward_mps: 1.5,
        right_mps: -0.25,
        down_mps: 0.5,
        yaw_rate_radps: -0.75,
    };
    let sent_at = Instant::now();
    assert!(link.send_velocity(velocity).unwrap());
    assert!(wait_until(Duration::from_secs(1), || !peer
        .setpoints_since(sent_at)
        .is_empty()));
    let setpoint = peer.setpoints_since(sent_at)[0].clone();
    assert_eq!(
        setpoint.coordinate_frame as u8, 9,
        "MAV_FRAME_BODY_OFFSET_NED"
    );
    // Bits 0-2 (position), 6-8 (acceleration) and 10 (yaw) ignore; velocity and bit 11's
    // yaw rate are flown: 0b0101_1100_0111.
    assert_eq!(setpoint.type_mask.bits(), 1479);
    assert_eq!((setpoint.vx, setpoint.vy, setpoint.vz), (1.5, -0.25, 0.5));
    assert_eq!(setpoint.yaw_rate, -0.75);
    assert_eq!((setpoint.x, setpoint.y, setpoint.z), (0.0, 0.0, 0.0));
    assert_eq!(
        (setpoint.target_system, setpoint.target_component),
        (AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT)
    );

    // A non-finite component is refused by name, before the gate.
    let bad = VelocityCommand {
        right_mps: f32::NAN,
        ..velocity
    };
    match link.send_velocity(bad) {
        Err(MavlinkError::InvalidArgument { name, .. }) => assert_eq!(name, "right_mps"),
        other => panic!("expected InvalidArgument, got {other:?}"),
    }

    // OBSTACLE_DISTANCE: beyond max -> max + 1 ("no obstacle"), unknown stays, rest padded.
    assert!(
        link.send_obstacle_distance(&[150, OBSTACLE_UNKNOWN_CM, 5000], 0.3, -10.5, 20, 1000)
            .unwrap()
    );

    // LOITER, then GUIDED but disarmed: nothing is sent and the calls say so.
    for (mode, armed, expected) in [
        (5, true, CopterMode::Loiter),
        (4, false, CopterMode::Guided),
    ] {
        peer.set(Some((mode, armed)));
        assert!(wait_until(Duration::from_secs(1), || {
            let status = link.status();
            status.mode == expected && status.armed == armed
        }));
        let refused_at = Instant::now();
        assert!(!link.send_velocity(velocity).unwrap());
        assert!(!link.send_hold().unwrap());
        thread::sleep(Duration::from_millis(300));
        assert!(peer.setpoints_since(refused_at).is_empty());
    }

    // Back in GUIDED and armed, a hold is a zero velocity.
    peer.set(Some((4, true)));
    assert!(wait_until(Duration::from_secs(1), || link
        .status()
        .accepts_setpoints()));
    let hold_at = Instant::now();
    assert!(link.send_hold().unwrap());
    assert!(wait_until(Duration::from_secs(1), || !peer
        .setpoints_since(hold_at)
        .is_empty()));
    let hold = peer.setpoints_since(hold_at)[0].clone();
    assert_eq!((hold.vx, hold.vy, hold.vz), (0.0, 0.0, 0.0));

    // Silence: Lost once the last heartbeat is older than heartbeat_timeout_s (1 s).
    peer.set(None);
    let silent_at = Instant::now();
    assert!(wait_until(Duration::from_secs(3), || link.status().link
        == LinkState::Lost));
    let lost_after_s = silent_at.elapsed().as_secs_f32();
    assert!(
        (0.85..2.0).contains(&lost_after_s),
        "lost after {lost_after_s} s"
    );
    assert!(link.status().last_heartbeat_age_s.unwrap() > 1.0);
    assert!(!link.send_velocity(velocity).unwrap());
    assert!(
        !link
            .send_obstacle_distance(&[150], 0.3, 0.0, 20, 1000)
            .unwrap()
    );
    assert_eq!(link.status().io_errors, 0);

    // Three of our heartbeats give two periods to check.
    assert!(wait_until(Duration::from_secs(4), || peer
        .heartbeat_count()
        >= 3));
    let shutdown_at = Instant::now();
    link.shutdown();
    assert!(shutdown_at.elapsed() < Duration::from_secs(1));
    let received = peer.stop();

    let obstacles: Vec<_> = received
        .iter()
        .filter_map(|(_, _, message)| match message {
            MavMessage::OBSTACLE_DISTANCE(obstacles) => Some(obstacles.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(obstacles.len(), 1);
    let obstacles = &obstacles[0];
    assert_eq!(&obstacles.distances[..3], &[150, OBSTACLE_UNKNOWN_CM, 1001]);
    assert!(
        obstacles.distances[3..]
            .iter()
            .all(|&d| d == OBSTACLE_UNKNOWN_CM)
    );
    assert_eq!((obstacles.min_distance, obstacles.max_distance), (20, 1000));
    assert_eq!(
        (obstacles.increment_f, obstacles.angle_offset),
        (0.3, -10.5)
    );
    assert_eq!(obstacles.frame, apm::MavFrame::MAV_FRAME_BODY_FRD);

    // Our HEARTBEAT: an onboard controller, component 191, about once a second.
    let heartbeats: Vec<_> = received
        .iter()
        .filter_map(|(time, header, message)| match message {
            MavMessage::HEARTBEAT(heartbeat) => Some((*time, *header, heartbeat.clone())),
            _ => None,
        })
        .collect();
    assert!(heartbeats.len() >= 3, "{} heartbeats", heartbeats.len());
    for (_, header, heartbeat) in &heartbeats {
        assert_eq!((header.system_id, header.component_id), (1, 191));
        assert_eq!(heartbeat.mavtype, apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(
            heartbeat.autopilot,
            apm::MavAutopilot::MAV_AUTOPILOT_INVALID
        );
        assert_eq!(heartbeat.system_status, apm::MavState::MAV_STATE_ACTIVE);
    }
    for pair in heartbeats.windows(2) {
        let period_s = (pair[1].0 - pair[0].0).as_secs_f32();
        assert!(
            (0.7..1.3).contains(&period_s),
            "heartbeat period {period_s} s"
        );
    }
}

/// A MAVLink 2 HEARTBEAT frame from the autopilot with raw field values, CRC made by hand.
fn raw_heartbeat(mavtype: u8, autopilot: u8, base_mode: u8, custom_mode: u32) -> Vec<u8> {
    let mut frame = vec![
        0xFD,
        9,
        0,
        0,
        0,
        AUTOPILOT_SYSTEM,
        AUTOPILOT_COMPONENT,
        0,
        0,
        0,
    ];
    frame.extend_from_slice(&custom_mode.to_le_bytes());
    frame.extend_from_slice(&[mavtype, autopilot, base_mode, 4, 3]);
    let crc = mavlink::calculate_crc(&frame[1..], apm::HEARTBEAT_DATA::EXTRA_CRC);
    frame.extend_from_slice(&crc.to_le_bytes());
    frame
}

#[test]
fn skips_garbage_and_foreign_heartbeats_and_keeps_working() {
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let link = MavlinkLink::connect(&link_config(format!("udpin:127.0.0.1:{port}"))).unwrap();
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
    peer.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    peer.connect(("127.0.0.1", port)).unwrap();
    let (armed, guided) = (128, 4);

    // A well-formed frame the crate decodes, proving the hand-made frames are right.
    let good = raw_heartbeat(2, 3, armed, guided);
    let mut reference = mavlink::MavlinkReader::new(good.as_slice());
    assert!(reference.read_any_message::<MavMessage>().is_ok());

    // A GCS (type 6, autopilot INVALID 8) is not the autopilot.
    peer.send(&raw_heartbeat(6, 8, 0, 0)).unwrap();
    // Random bytes, a frame cut short, a frame whose CRC is right but whose MAV_TYPE (250)
    // does not exist, and an empty datagram.
    peer.send(&[0x55, 0x00, 0xFD, 0xFF, 0x13, 0x37, 0xFE, 0x09])
        .unwrap();
    peer.send(&good[..12]).unwrap();
    peer.send(&raw_heartbeat(250, 3, armed, guided)).unwrap();
    peer.send(&[]).unwrap();
    thread::sleep(Duration::from_millis(300));
    let status = link.status();
    assert_eq!(status.link, LinkState::NeverSeen);
    // The bad enum and the empty datagram; the CRC failures are dropped silently by mavlink.
    assert_eq!(status.parse_errors, 2);
    assert_eq!(status.io_errors, 0);

    peer.send(&good).unwrap();
    assert!(wait_until(Duration::from_secs(1), || link
        .status()
        .accepts_setpoints()));

    // The link still talks: udpin replies to the last sender, our peer.
    assert!(link.send_hold().unwrap());
    let mut buffer = [0_u8; 512];
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut got_setpoint = false;
    while Instant::now() < deadline && !got_setpoint {
        let Ok(length) = peer.recv(&mut buffer) else {
            continue;
        };
        let mut reader = mavlink::MavlinkReader::new(&buffer[..length]);
        while let Ok((_, message)) = reader.read_any_message::<MavMessage>() {
            got_setpoint |= matches!(message, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_));
        }
    }
    assert!(got_setpoint);
    link.shutdown();
}

#[test]
fn bad_urls_and_config_keys_are_named() {
    let bad_urls = [
        "tcpout:127.0.0.1:5760",
        "udpout:127.0.0.1",
        "udpout::14550",
        "udpout:127.0.0.1:0",
        "udpin:0.0.0.0:99999",
        "serial:/dev/ttyTHS1:fast",
        "serial::921600",
        "",
    ];
    for url in bad_urls {
        let config = MavlinkConfig {
            url: url.to_owned(),
            ..MavlinkConfig::default()
        };
        match MavlinkLink::connect(&config) {
            Err(error @ MavlinkError::InvalidConfig { key: "url", .. }) => {
                assert!(error.to_string().contains(&format!("{url:?}")), "{error}");
            }
            Err(other) => panic!("{url}: expected InvalidConfig(url), got {other}"),
            Ok(_) => panic!("{url}: accepted"),
        }
    }

    let defaults = MavlinkConfig::default();
    defaults.validate().unwrap();
    let bad_keys = [
        (
            "system_id",
            MavlinkConfig {
                system_id: 0,
                ..defaults.clone()
            },
        ),
        (
            "component_id",
            MavlinkConfig {
                component_id: 0,
                ..defaults.clone()
            },
        ),
        (
            "heartbeat_timeout_s",
            MavlinkConfig {
                heartbeat_timeout_s: f32::NAN,
                ..defaults.clone()
            },
        ),
        (
            "heartbeat_timeout_s",
            MavlinkConfig {
                heartbeat_timeout_s: 0.0,
                ..defaults.clone()
            },
        ),
        (
            "recv_timeout_s",
            MavlinkConfig {
                recv_timeout_s: 5.0,
                ..defaults.clone()
            },
        ),
    ];
    for (key, config) in bad_keys {
        match config.validate() {
            Err(MavlinkError::InvalidConfig { key: named, .. }) => assert_eq!(named, key),
            other => panic!("{key}: expected InvalidConfig, got {other:?}"),
        }
    }

    // A well-formed URL to a device that does not exist fails to open, naming the URL.
    let missing = MavlinkConfig {
        url: "serial:/dev/asternav-no-such-tty:57600".to_owned(),
        ..defaults.clone()
    };
    match MavlinkLink::connect(&missing) {
        Err(error @ MavlinkError::Connect { .. }) => {
            assert!(
                error.to_string().contains("/dev/asternav-no-such-tty"),
                "{error}"
            );
        }
        Err(other) => panic!("expected Connect, got {other}"),
        Ok(_) => panic!("opened a missing device"),
    }

    // Documents override keys; unknown keys are refused.
    let parsed: MavlinkConfig =
        serde_json::from_str(r#"{"url": "udpin:0.0.0.0:14550", "target_system": 3}"#).unwrap();
    assert_eq!(parsed.target_system, 3);
    assert_eq!(parsed.component_id, 191);
    assert!(serde_json::from_str::<MavlinkConfig>(r#"{"heartbeat_timeout": 2}"#).is_err());
}

#[test]
fn obstacle_arguments_are_checked_by_name() {
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let link = MavlinkLink::connect(&link_config(format!("udpin:127.0.0.1:{port}"))).unwrap();
    let refused = |name: &str, result: Result<bool, MavlinkError>| match result {
        Err(MavlinkError::InvalidArgument { name: named, .. }) => assert_eq!(named, name),
        other => panic!("{name}: expected InvalidArgument, got {other:?}"),
    };
    let all = [100; OBSTACLE_SECTORS];
    refused(
        "distances_cm",
        link.send_obstacle_distance(&[], 1.0, 0.0, 20, 1000),
    );
    refused(
        "distances_cm",
        link.send_obstacle_distance(&[100; 73], 1.0, 0.0, 20, 1000),
    );
    // 72 sectors of 6 deg would wrap past a full turn.
    refused(
        "increment_deg",
        link.send_obstacle_distance(&all, 6.0, 0.0, 20, 1000),
    );
    refused(
        "increment_deg",
        link.send_obstacle_distance(&all, f32::NAN, 0.0, 20, 1000),
    );
    refused(
        "angle_offset_deg",
        link.send_obstacle_distance(&[100], 1.0, f32::NAN, 20, 1000),
    );
    refused(
        "max_cm",
        link.send_obstacle_distance(&[100], 1.0, 0.0, 1000, 20),
    );
    refused(
        "max_cm",
        link.send_obstacle_distance(&[100], 1.0, 0.0, 20, 65534),
    );
    // Valid, but no autopilot has been heard: nothing to send to.
    assert!(
        !link
            .send_obstacle_distance(&[100], 1.0, 0.0, 20, 1000)
            .unwrap()
    );
    link.shutdown();
}

#[test]
fn a_wall_on_the_left_third_fills_the_left_sectors() {
    // 60 deg field of view, 216 columns: a wall 1.5 m away over columns 0..72, 4 m elsewhere.
    let (rows, columns, hfov_deg) = (6, 216, 60.0_f32);
    let mut depth_m = Array2::from_elem((rows, columns), 4.0_f32);
    depth_m.slice_mut(ndarray::s![.., ..72]).fill(1.5);
    // Invalid pixels never count, even where they would be nearest.
    depth_m[[0, 100]] = 0.0;
    depth_m[[1, 100]] = f32::NAN;
    let mut sectors = [0_u16; OBSTACLE_SECTORS];
    let (increment_deg, offset_deg) =
        obstacle_sectors(depth_m.view(), hfov_deg.to_radians(), &mut sectors).unwrap();
    assert!((increment_deg - 60.0 / 72.0).abs() < 1e-5);
    assert!((offset_deg - (-30.0 + 30.0 / 72.0)).abs() < 1e-4);

    // Column 72's left edge is at atan(-(36/108) tan 30 deg) = -10.893 deg, inside sector 22
    // (-11.667..-10.833): sectors 0..=22 see the wall, 23.. the far plane. A plane at depth Z
    // is Z / cos(azimuth) away horizontally; within a 0.83 deg sector that changes by < 2 cm.
    for (sector, &distance_cm) in sectors.iter().enumerate() {
        let centre_deg = offset_deg + sector as f32 * increment_deg;
        let z_m = if sector <= 22 { 1.5 } else { 4.0 };
        let expected_cm = z_m / centre_deg.to_radians().cos() * 100.0;
        let tolerance_cm = if sector == 22 {
            3.0
        } else {
            0.02 * z_m * 100.0
        };
        assert!(
            (f32::from(distance_cm) - expected_cm).abs() <= tolerance_cm,
            "sector {sector}: {distance_cm} cm, expected {expected_cm:.1}"
        );
    }
    assert_eq!(sectors[36], 400);
    assert_eq!(sectors[0], 172); // 1.5 m / cos(29.2 deg), column 3's azimuth, nearest in sector 0

    // Nothing usable: every sector is "unknown".
    let blank = Array2::from_elem((4, 216), f32::NAN);
    obstacle_sectors(blank.view(), hfov_deg.to_radians(), &mut sectors).unwrap();
    assert!(sectors.iter().all(|&d| d == OBSTACLE_UNKNOWN_CM));
}

#[test]
fn obstacle_sectors_refuses_bad_input_by_name() {
    let mut sectors = [0_u16; OBSTACLE_SECTORS];
    let depth_m = Array2::from_elem((2, 8), 1.0_f32);
    for hfov_rad in [0.0, -1.0, std::f32::consts::PI, f32::NAN] {
        match obstacle_sectors(depth_m.view(), hfov_rad, &mut sectors) {
            Err(MavlinkError::InvalidArgument { name, .. }) => assert_eq!(name, "hfov_rad"),
            other => panic!("hfov {hfov_rad}: expected InvalidArgument, got {other:?}"),
        }
    }
    let empty = Array2::<f32>::zeros((0, 8));
    match obstacle_sectors(empty.view(), 1.0, &mut sectors) {
        Err(MavlinkError::InvalidArgument { name, .. }) => assert_eq!(name, "depth_m"),
        other => panic!("expected InvalidArgument, got {other:?}"),
    }
}

const SIGNING_KEY: [u8; 32] = *b"an example 32-byte signing key!!";

/// A key file for `key`, private to its owner as the link requires.
fn key_file(dir: &std::path::Path, key: &[u8]) -> std::path::PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let path = dir.join("mavlink-signing.key");
    std::fs::write(&path, key).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    path
}

fn signed_link_config(url: String, key_file: std::path::PathBuf) -> MavlinkConfig {
    MavlinkConfig {
        signing_key_file: Some(key_file),
        ..link_config(url)
    }
}

#[test]
fn a_signed_link_flies_with_a_signed_autopilot_and_ignores_others() {
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), &SIGNING_KEY);

    // Same key: heard, and our setpoints pass the autopilot's check (it refuses unsigned).
    let (peer, port) =
        AutopilotPeer::start_signed(Some(SigningConfig::new(SIGNING_KEY, 1, true, false)));
    let link = MavlinkLink::connect(&signed_link_config(
        format!("udpout:127.0.0.1:{port}"),
        key.clone(),
    ))
    .unwrap();
    assert!(wait_until(Duration::from_secs(3), || link
        .status()
        .accepts_setpoints()));
    let sent_at = Instant::now();
    assert!(link.send_hold().unwrap());
    assert!(wait_until(Duration::from_secs(1), || !peer
        .setpoints_since(sent_at)
        .is_empty()));
    let status = link.status();
    assert_eq!(
        (status.rejected_unsigned, status.rejected_bad_signature),
        (0, 0)
    );
    link.shutdown();
    peer.stop();

    // Another key, or none: never heard; the refusals are counted by kind.
    for signing in [None, Some(SigningConfig::new([0x42; 32], 1, true, false))] {
        let wrong_key = signing.is_some();
        let (peer, port) = AutopilotPeer::start_signed(signing);
        let link = MavlinkLink::connect(&signed_link_config(
            format!("udpout:127.0.0.1:{port}"),
            key.clone(),
        ))
        .unwrap();
        let refused = |status: &asternav_core::onboard::mavlink_link::AutopilotStatus| {
            if wrong_key {
                (status.rejected_bad_signature, status.rejected_unsigned)
            } else {
                (status.rejected_unsigned, status.rejected_bad_signature)
            }
        };
        assert!(wait_until(Duration::from_secs(3), || refused(
            &link.status()
        )
        .0 >= 5));
        let status = link.status();
        assert_eq!(status.link, LinkState::NeverSeen, "wrong key: {wrong_key}");
        assert_eq!(refused(&status).1, 0);
        assert!(!link.send_hold().unwrap());
        link.shutdown();
        let received = peer.stop();
        if !wrong_key {
            // The unsigned autopilot reads our (signed) heartbeats: only we refuse.
            assert!(
                received
                    .iter()
                    .any(|(_, _, message)| matches!(message, MavMessage::HEARTBEAT(_)))
            );
        }
    }

    // accept_unsigned lets an unsigned autopilot fly the link.
    let (peer, port) = AutopilotPeer::start();
    let link = MavlinkLink::connect(&MavlinkConfig {
        accept_unsigned: true,
        ..signed_link_config(format!("udpout:127.0.0.1:{port}"), key)
    })
    .unwrap();
    assert!(wait_until(Duration::from_secs(3), || link
        .status()
        .accepts_setpoints()));
    link.shutdown();
    peer.stop();
}

#[test]
fn unusable_signing_key_files_are_named() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let readable = dir.path().join("readable.key");
    std::fs::write(&readable, SIGNING_KEY).unwrap();
    std::fs::set_permissions(&readable, std::fs::Permissions::from_mode(0o644)).unwrap();
    let short = dir.path().join("short.key");
    std::fs::write(&short, b"0123").unwrap();
    std::fs::set_permissions(&short, std::fs::Permissions::from_mode(0o600)).unwrap();
    let cases = [
        (dir.path().join("missing.key"), "cannot open"),
        (readable, "mode 644"),
        (short, "found 4 bytes"),
    ];
    for (path, reason) in cases {
        let config = signed_link_config("udpout:127.0.0.1:14550".to_owned(), path.clone());
        match MavlinkLink::connect(&config) {
            Err(error @ MavlinkError::SigningKey { .. }) => {
                let text = error.to_string();
                assert!(text.contains("mavlink.signing_key_file"), "{text}");
                assert!(text.contains(&path.display().to_string()), "{text}");
                assert!(text.contains(reason), "{text}");
            }
            Err(other) => panic!("{}: expected SigningKey, got {other}", path.display()),
            Ok(_) => panic!("{}: accepted", path.display()),
        }
    }
}

#[test]
fn a_signed_serial_link_flies_and_stops_promptly_when_the_port_is_silent() {
    use mavlink::SigningData;
    use std::io::ErrorKind;
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), &SIGNING_KEY);
    // A pseudo-terminal: the link opens the slave by name, the autopilot talks on the master.
    let (master, slave) = serialport::TTYPort::pair().unwrap();
    let device = serialport::SerialPort::name(&slave).unwrap();
    let link =
        MavlinkLink::connect(&signed_link_config(format!("serial:{device}:921600"), key)).unwrap();

    let signing = Arc::new(SigningData::from_config(SigningConfig::new(
        SIGNING_KEY,
        1,
        true,
        false,
    )));
    let stop = Arc::new(AtomicBool::new(false));
    let mut writer = master.try_clone_native().unwrap();
    let beat = {
        let (signing, stop) = (signing.clone(), stop.clone());
        thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                mavlink::write_v2_msg_signed(
                    &mut writer,
                    autopilot_header(),
                    &copter_heartbeat(4, true),
                    Some(&signing),
                )
                .unwrap();
                thread::sleep(Duration::from_millis(100));
            }
        })
    };
    assert!(wait_until(Duration::from_secs(3), || link
        .status()
        .accepts_setpoints()));
    assert!(link.send_hold().unwrap());
    // Our frames must pass the autopilot's signature check to be read at all.
    let mut reader = mavlink::MavlinkReader::new(master);
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut setpoint = None;
    while setpoint.is_none() && Instant::now() < deadline {
        match reader.read_any_message_signed::<MavMessage>(Some(&signing)) {
            Ok((_, MavMessage::SET_POSITION_TARGET_LOCAL_NED(data))) => setpoint = Some(data),
            Ok(_) => {}
            Err(mavlink::error::MessageReadError::Io(e)) if e.kind() == ErrorKind::TimedOut => {}
            Err(other) => panic!("autopilot read: {other}"),
        }
    }
    let setpoint = setpoint.expect("no signed setpoint on the serial port");
    assert_eq!((setpoint.vx, setpoint.vy, setpoint.vz), (0.0, 0.0, 0.0));
    let status = link.status();
    assert_eq!(
        (status.rejected_unsigned, status.rejected_bad_signature),
        (0, 0)
    );

    // A silent port: the receiver's reads give up after recv_timeout_s (0.1 s), so stopping
    // cannot hang on a read that waits for bytes.
    stop.store(true, Ordering::Relaxed);
    beat.join().unwrap();
    thread::sleep(Duration::from_millis(300));
    let stopping = Instant::now();
    link.shutdown();
    assert!(
        stopping.elapsed() < Duration::from_secs(2),
        "shutdown took {:?}",
        stopping.elapsed()
    );
    drop(slave);
}
