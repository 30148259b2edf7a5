//! Zenoh telemetry: the session (TCP or TLS, no scouting) and a publisher thread
//! that sends `<prefix>/depth` (`ANDP`), `/cmd`, `/state` and `/stats` (JSON; every layout
//! is in `docs/telemetry.md`).
//!
//! The loop's stages write the newest value of each topic into a triple buffer and go on;
//! only the publisher thread touches Zenoh, with congestion control set to drop. So a slow
//! network, a missing router or a flood of subscribers never blocks or slows the control
//! loop. The runtime declares no subscriber for commands and no queryable (the admin space is
//! off too): it accepts nothing from the network except camera frames, and only on the one
//! key that `--camera zenoh:KEY` names. With the `tls` build, endpoints may be `tls/`, with
//! the certificate files of `[telemetry]`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

use super::camera::{CameraState, Stamp};
use super::config::TelemetryConfig;
use super::mavlink_link::AutopilotStatus;
use super::stats::StatsReport;
use crate::depth::DepthMap;
use crate::wire::{DEPTH_FLAG_FAILSAFE, DepthMeta, encode_depth};

const SESSION_OPEN_LIMIT: Duration = Duration::from_secs(10);

/// The Zenoh configuration of the runtime's session, as `(path, JSON value)` pairs: peer
/// mode on the configured endpoints, multicast and gossip scouting off, the admin space off
/// (it would be a queryable), and the TLS files when TLS is configured. The TLS entries are
/// file paths; Zenoh reads the files itself.
fn session_entries(config: &TelemetryConfig) -> Vec<(&'static str, String)> {
    let endpoints =
        |values: &[String]| serde_json::to_string(values).unwrap_or_else(|_| "[]".to_owned());
    let mut entries = vec![
        ("mode", "\"peer\"".to_owned()),
        ("listen/endpoints", endpoints(&config.listen)),
        ("connect/endpoints", endpoints(&config.connect)),
        ("scouting/multicast/enabled", "false".to_owned()),
        ("scouting/gossip/enabled", "false".to_owned()),
        ("adminspace/enabled", "false".to_owned()),
    ];
    let mut files = vec![
        (
            "transport/link/tls/root_ca_certificate",
            &config.tls_root_ca_certificate,
        ),
        (
            "transport/link/tls/listen_certificate",
            &config.tls_certificate,
        ),
        (
            "transport/link/tls/listen_private_key",
            &config.tls_private_key,
        ),
    ];
    if config.tls_mutual {
        entries.push(("transport/link/tls/enable_mtls", "true".to_owned()));
        files.push((
            "transport/link/tls/connect_certificate",
            &config.tls_certificate,
        ));
        files.push((
            "transport/link/tls/connect_private_key",
            &config.tls_private_key,
        ));
    }
    for (key, path) in files {
        if let Some(path) = path {
            let value = serde_json::to_string(&path.to_string_lossy()).unwrap_or_default();
            entries.push((key, value));
        }
    }
    entries
}

/// Opens a peer session configured by [`session_entries`]. A peer that is not there is
/// retried in the background; a listen port already taken is an error.
pub fn open_session(config: &TelemetryConfig) -> Result<Arc<zenoh::Session>, String> {
    let mut zenoh_config = zenoh::Config::default();
    for (key, value) in session_entries(config) {
        zenoh_config
            .insert_json5(key, &value)
            .map_err(|e| format!("Zenoh config {key} = {value}: {e}"))?;
    }
    let (listen, connect) = (&config.listen, &config.connect);
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        // The receiver is gone only after the time limit; the result no longer matters.
        let _ = tx.send(zenoh::open(zenoh_config).wait().map_err(|e| e.to_string()));
    });
    match rx.recv_timeout(SESSION_OPEN_LIMIT) {
        Ok(Ok(session)) => Ok(Arc::new(session)),
        Ok(Err(e)) => Err(format!(
            "cannot open the Zenoh session (listen {listen:?}, connect {connect:?}): {e}"
        )),
        Err(_) => Err(format!(
            "opening the Zenoh session took longer than {} s",
            SESSION_OPEN_LIMIT.as_secs()
        )),
    }
}

/// A plain peer session with only these endpoints and no TLS: the simulator's camera,
/// flood and subscriber peers.
pub fn open_peer_session(
    listen: &[String],
    connect: &[String],
) -> Result<Arc<zenoh::Session>, String> {
    open_session(&TelemetryConfig {
        listen: listen.to_vec(),
        connect: connect.to_vec(),
        ..TelemetryConfig::default()
    })
}

/// The newest depth map and its stamp, for `<prefix>/depth`.
#[derive(Debug, Clone)]
pub struct DepthSnapshot {
    /// The frame it came from.
    pub stamp: Stamp,
    /// Depth and sigma at the inference resolution.
    pub depth: DepthMap,
    /// The fail-safe judged this map unusable.
    pub failsafe: bool,
}

/// The `<prefix>/cmd` message: the last setpoint the control loop decided.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct CommandReport {
    /// The frame it was planned from (0: none).
    pub sequence: u64,
    /// That frame's capture time, ns since the Unix epoch.
    pub capture_time_unix_ns: u64,
    /// Body-frame velocity forward, m/s.
    pub forward_mps: f32,
    /// Body-frame velocity right, m/s.
    pub right_mps: f32,
    /// Body-frame velocity down, m/s.
    pub down_mps: f32,
    /// Turn rate about body down, rad/s (positive: the nose turns right).
    pub yaw_rate_radps: f32,
    /// It is the fail-safe's zero velocity.
    pub hold: bool,
    /// It went out on MAVLink (armed, GUIDED and the link alive).
    pub sent: bool,
}

/// What `<prefix>/state` reports, as the control loop last saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateSnapshot {
    /// The autopilot.
    pub autopilot: AutopilotStatus,
    /// The active fail-safe, by its telemetry name.
    pub failsafe: Option<&'static str>,
    /// The camera.
    pub camera: CameraState,
    /// Setpoints are going out.
    pub sending_setpoints: bool,
    /// Since start, s.
    pub uptime_s: f32,
}

#[derive(Serialize)]
struct StateMessage<'a> {
    mode: &'a str,
    armed: bool,
    autopilot_link: &'a str,
    failsafe: Option<&'a str>,
    camera: &'a str,
    sending_setpoints: bool,
    uptime_s: f32,
}

/// The writing ends, one per topic, held by the loop's stages.
pub struct TelemetryInputs {
    /// Written by the inference stage at `depth_rate_hz`.
    pub depth: triple_buffer::Input<DepthSnapshot>,
    /// Written by the control stage on every setpoint.
    pub command: triple_buffer::Input<CommandReport>,
    /// Written by the control stage on every tick.
    pub state: triple_buffer::Input<StateSnapshot>,
    /// Written by the control stage at `stats_rate_hz`.
    pub stats: triple_buffer::Input<StatsReport>,
}

/// The reading ends, held by the publisher thread.
pub struct TelemetryFeeds {
    depth: triple_buffer::Output<DepthSnapshot>,
    command: triple_buffer::Output<CommandReport>,
    state: triple_buffer::Output<StateSnapshot>,
    stats: triple_buffer::Output<StatsReport>,
}

/// Preallocated feeds for depth maps of `height × width`.
pub fn feeds(
    height: usize,
    width: usize,
    initial_state: StateSnapshot,
) -> (TelemetryInputs, TelemetryFeeds) {
    let snapshot = DepthSnapshot {
        stamp: Stamp::none(),
        depth: DepthMap::zeros(height, width),
        failsafe: false,
    };
    let (depth_in, depth_out) = triple_buffer::triple_buffer(&snapshot);
    let (command_in, command_out) = triple_buffer::triple_buffer(&CommandReport::default());
    let (state_in, state_out) = triple_buffer::triple_buffer(&initial_state);
    let (stats_in, stats_out) = triple_buffer::triple_buffer(&StatsReport::default());
    (
        TelemetryInputs {
            depth: depth_in,
            command: command_in,
            state: state_in,
            stats: stats_in,
        },
        TelemetryFeeds {
            depth: depth_out,
            command: command_out,
            state: state_out,
            stats: stats_out,
        },
    )
}

fn state_message(state: &StateSnapshot) -> Vec<u8> {
    let mode = state.autopilot.mode.name();
    let message = StateMessage {
        mode: &mode,
        armed: state.autopilot.armed,
        autopilot_link: state.autopilot.link.name(),
        failsafe: state.failsafe,
        camera: state.camera.name(),
        sending_setpoints: state.sending_setpoints,
        uptime_s: state.uptime_s,
    };
    serde_json::to_vec(&message).unwrap_or_default()
}

/// Publishes the feeds on `session` until `running` turns false. Put errors are logged
/// once per topic and otherwise ignored: telemetry is best-effort by design.
pub fn run_publisher(
    session: &zenoh::Session,
    config: &TelemetryConfig,
    mut feeds: TelemetryFeeds,
    running: &AtomicBool,
) {
    let declare = |topic: &str, priority: Priority| {
        let key = format!("{}/{topic}", config.prefix);
        session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Drop)
            .priority(priority)
            .wait()
            .map_err(|e| tracing::error!(key = %key, "cannot declare the telemetry publisher: {e}"))
            .ok()
    };
    let (Some(depth), Some(command), Some(state), Some(stats)) = (
        declare("depth", Priority::DataLow),
        declare("cmd", Priority::Data),
        declare("state", Priority::Data),
        declare("stats", Priority::DataLow),
    ) else {
        return;
    };
    let mut warned = [false; 4];
    let mut put = |index: usize, publisher: &zenoh::pubsub::Publisher<'_>, bytes: Vec<u8>| {
        if let Err(e) = publisher.put(bytes).wait()
            && !std::mem::replace(&mut warned[index], true)
        {
            tracing::warn!(key = %publisher.key_expr(), "telemetry put failed (further failures are not logged): {e}");
        }
    };
    let state_period = Duration::from_millis(500);
    let mut last_state: Option<(Instant, Vec<u8>)> = None;
    let mut depth_bytes = Vec::new();
    let downsample = config.depth_downsample;
    while running.load(Ordering::Acquire) {
        if feeds.depth.update() {
            let snapshot = feeds.depth.output_buffer();
            let meta = DepthMeta {
                downsample,
                flags: if snapshot.failsafe {
                    DEPTH_FLAG_FAILSAFE
                } else {
                    0
                },
                sequence: snapshot.stamp.sequence,
                capture_time_unix_ns: snapshot.stamp.capture_unix_ns,
            };
            encode_depth(
                &meta,
                &snapshot.depth.depth_m.view(),
                &snapshot.depth.sigma_m.view(),
                &mut depth_bytes,
            );
            put(0, &depth, depth_bytes.clone());
        }
        if feeds.command.update() {
            put(
                1,
                &command,
                serde_json::to_vec(feeds.command.output_buffer()).unwrap_or_default(),
            );
        }
        let fresh_state = feeds.state.update();
        let period_over = last_state
            .as_ref()
            .is_none_or(|(at, _)| at.elapsed() >= state_period);
        if fresh_state || period_over {
            let current = feeds.state.output_buffer();
            // Published on any change of what the message says, else every `state_period`.
            let content = state_message(&StateSnapshot {
                uptime_s: 0.0,
                ..*current
            });
            if period_over
                || last_state
                    .as_ref()
                    .is_some_and(|(_, last)| last != &content)
            {
                put(2, &state, state_message(current));
                last_state = Some((Instant::now(), content));
            }
        }
        if feeds.stats.update() {
            put(
                3,
                &stats,
                serde_json::to_vec(feeds.stats.output_buffer()).unwrap_or_default(),
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::path::PathBuf;

    fn entries(config: &TelemetryConfig) -> BTreeMap<&'static str, String> {
        session_entries(config).into_iter().collect()
    }

    #[test]
    fn the_session_is_peer_only_without_scouting_or_admin_space() {
        let plain = entries(&TelemetryConfig::default());
        assert_eq!(plain["listen/endpoints"], r#"["tcp/127.0.0.1:7447"]"#);
        assert_eq!(plain["connect/endpoints"], "[]");
        for key in [
            "scouting/multicast/enabled",
            "scouting/gossip/enabled",
            "adminspace/enabled",
        ] {
            assert_eq!(plain[key], "false", "{key}");
        }
        assert!(plain.keys().all(|key| !key.starts_with("transport/")));
    }

    #[test]
    fn tls_passes_paths_and_mutual_tls_shows_our_certificate_when_connecting() {
        let config = TelemetryConfig {
            listen: vec!["tls/0.0.0.0:7447".to_owned()],
            tls_root_ca_certificate: Some(PathBuf::from("/etc/asternav/ca.pem")),
            tls_certificate: Some(PathBuf::from("/etc/asternav/drone.pem")),
            tls_private_key: Some(PathBuf::from("/run/credentials/x/drone.key")),
            ..TelemetryConfig::default()
        };
        let tls = "transport/link/tls/";
        let one_way = entries(&config);
        assert_eq!(
            one_way[format!("{tls}root_ca_certificate").as_str()],
            r#""/etc/asternav/ca.pem""#
        );
        assert_eq!(
            one_way[format!("{tls}listen_certificate").as_str()],
            r#""/etc/asternav/drone.pem""#
        );
        assert_eq!(
            one_way[format!("{tls}listen_private_key").as_str()],
            r#""/run/credentials/x/drone.key""#
        );
        for key in ["enable_mtls", "connect_certificate", "connect_private_key"] {
            assert!(
                !one_way.contains_key(format!("{tls}{key}").as_str()),
                "{key}"
            );
        }
        let mutual = entries(&TelemetryConfig {
            tls_mutual: true,
            ..config
        });
        assert_eq!(mutual[format!("{tls}enable_mtls").as_str()], "true");
        assert_eq!(
            mutual[format!("{tls}connect_private_key").as_str()],
            r#""/run/credentials/x/drone.key""#
        );
        // Every value is valid in Zenoh's own schema.
        let mut zenoh_config = zenoh::Config::default();
        for (key, value) in &mutual {
            zenoh_config.insert_json5(key, value).unwrap();
        }
    }
}
