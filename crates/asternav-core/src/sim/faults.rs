//! Faults injected into software-in-the-loop flights (issue 8): what can go wrong around the
//! runtime, when it starts and how long it lasts.
//!
//! This module owns the fault vocabulary and its text form, `KIND[:PARAM]@START[+DURATION]`
//! (START and DURATION in seconds of flight time; without a duration a fault lasts until the
//! flight ends). The SITL pilot ([`super::sitl`]) applies them to the peers it plays:
//!
//! | kind | what the simulator does |
//! |---|---|
//! | `camera-freeze` | stops publishing frames |
//! | `camera-disconnect` | closes its Zenoh session (the runtime's camera peer), then reopens it |
//! | `nan-frames` | publishes frames with a block of NaN pixels |
//! | `constant-frames[:V]` | publishes frames of one value V in [0, 1] (default 0.5) |
//! | `mavlink-loss:P` | drops a fraction P of MAVLink datagrams both ways (seeded) |
//! | `autopilot-reboot` | stops heartbeating and ignores setpoints, then comes back |
//! | `zenoh-flood[:RATE]` | a second peer floods the camera key with garbage at RATE Hz (default 1000) |
//! | `zenoh-peer-gone` | a telemetry subscriber peer connects, then is killed (SIGKILL) |
//! | `sigterm` | sends SIGTERM to the runtime (no duration) |

use std::fmt;
use std::str::FromStr;

use serde::{Serialize, Serializer};

/// A fault specification that does not parse or is out of range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "fault {spec:?}: {reason} (expected KIND[:PARAM]@START[+DURATION], e.g. camera-freeze@2+1.5)"
)]
pub struct FaultError {
    /// The text as given.
    pub spec: String,
    /// What is wrong with it.
    pub reason: String,
}

/// What goes wrong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// The camera stops delivering frames.
    CameraFreeze,
    /// The camera's Zenoh peer goes away, then comes back.
    CameraDisconnect,
    /// Frames carry NaN pixels.
    NanFrames,
    /// Every pixel of every frame has this value, in [0, 1].
    ConstantFrames {
        /// The pixel value.
        value: f32,
    },
    /// This fraction of MAVLink datagrams is lost in each direction, in [0, 1].
    MavlinkLoss {
        /// The loss probability per datagram.
        fraction: f64,
    },
    /// The autopilot reboots: no heartbeat, setpoints ignored.
    AutopilotReboot,
    /// A second Zenoh peer floods the camera key with garbage at this rate, Hz.
    ZenohFlood {
        /// Messages per second.
        rate_hz: f64,
    },
    /// A telemetry subscriber peer connects, then vanishes without closing its session.
    ZenohPeerGone,
    /// SIGTERM to the runtime.
    Sigterm,
}

const DEFAULT_CONSTANT_VALUE: f32 = 0.5;
const DEFAULT_FLOOD_RATE_HZ: f64 = 1000.0;
const MAX_FLOOD_RATE_HZ: f64 = 20_000.0;

impl FaultKind {
    /// The kind's name in the text form.
    pub fn name(&self) -> &'static str {
        match self {
            Self::CameraFreeze => "camera-freeze",
            Self::CameraDisconnect => "camera-disconnect",
            Self::NanFrames => "nan-frames",
            Self::ConstantFrames { .. } => "constant-frames",
            Self::MavlinkLoss { .. } => "mavlink-loss",
            Self::AutopilotReboot => "autopilot-reboot",
            Self::ZenohFlood { .. } => "zenoh-flood",
            Self::ZenohPeerGone => "zenoh-peer-gone",
            Self::Sigterm => "sigterm",
        }
    }

    fn parse(name: &str, parameter: Option<&str>) -> Result<Self, String> {
        let number = |what: &str| -> Result<Option<f64>, String> {
            parameter
                .map(|text| {
                    text.parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| format!("{what} {text:?} is not a number"))
                })
                .transpose()
        };
        let kind = match name {
            "camera-freeze" => Self::CameraFreeze,
            "camera-disconnect" => Self::CameraDisconnect,
            "nan-frames" => Self::NanFrames,
            "autopilot-reboot" => Self::AutopilotReboot,
            "zenoh-peer-gone" => Self::ZenohPeerGone,
            "sigterm" => Self::Sigterm,
            "constant-frames" => {
                let value = number("the pixel value")?.unwrap_or(f64::from(DEFAULT_CONSTANT_VALUE));
                if !(0.0..=1.0).contains(&value) {
                    return Err(format!("the pixel value {value} is outside 0-1"));
                }
                return Ok(Self::ConstantFrames {
                    value: value as f32,
                });
            }
            "mavlink-loss" => {
                let fraction = number("the loss fraction")?
                    .ok_or("mavlink-loss needs the lost fraction, e.g. mavlink-loss:0.3")?;
                if !(0.0..=1.0).contains(&fraction) {
                    return Err(format!("the loss fraction {fraction} is outside 0-1"));
                }
                return Ok(Self::MavlinkLoss { fraction });
            }
            "zenoh-flood" => {
                let rate_hz = number("the rate")?.unwrap_or(DEFAULT_FLOOD_RATE_HZ);
                if !(rate_hz > 0.0 && rate_hz <= MAX_FLOOD_RATE_HZ) {
                    return Err(format!(
                        "the rate {rate_hz} Hz is outside 0-{MAX_FLOOD_RATE_HZ} Hz"
                    ));
                }
                return Ok(Self::ZenohFlood { rate_hz });
            }
            other => {
                return Err(format!(
                    "unknown kind {other:?}; the kinds are camera-freeze, camera-disconnect, \
                     nan-frames, constant-frames[:V], mavlink-loss:P, autopilot-reboot, \
                     zenoh-flood[:RATE], zenoh-peer-gone and sigterm"
                ));
            }
        };
        match parameter {
            Some(text) => Err(format!("{name} takes no parameter, got {text:?}")),
            None => Ok(kind),
        }
    }

    fn parameter(&self) -> Option<String> {
        match self {
            Self::ConstantFrames { value } => Some(value.to_string()),
            Self::MavlinkLoss { fraction } => Some(fraction.to_string()),
            Self::ZenohFlood { rate_hz } => Some(rate_hz.to_string()),
            _ => None,
        }
    }
}

/// One fault of a flight: its kind, and when in flight time it starts and ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// What goes wrong.
    pub kind: FaultKind,
    /// Flight time at which it starts, s (≥ 0).
    pub start_s: f64,
    /// How long it lasts, s; `None`: until the flight ends.
    pub duration_s: Option<f64>,
}

impl Fault {
    /// Flight time at which it ends, s (infinite when it lasts the whole flight).
    pub fn end_s(&self) -> f64 {
        self.duration_s.map_or(f64::INFINITY, |d| self.start_s + d)
    }

    /// Whether it is in force at flight time `t_s`.
    pub fn active_at(&self, t_s: f64) -> bool {
        (self.start_s..self.end_s()).contains(&t_s)
    }
}

impl FromStr for Fault {
    type Err = FaultError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let error = |reason: String| FaultError {
            spec: spec.to_owned(),
            reason,
        };
        let (head, when) = spec
            .split_once('@')
            .ok_or_else(|| error("the start time (@START) is missing".to_owned()))?;
        let (name, parameter) = match head.split_once(':') {
            Some((name, parameter)) => (name, Some(parameter)),
            None => (head, None),
        };
        let kind = FaultKind::parse(name, parameter).map_err(error)?;
        let (start, duration) = match when.split_once('+') {
            Some((start, duration)) => (start, Some(duration)),
            None => (when, None),
        };
        let seconds = |what: &str, text: &str| {
            text.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| error(format!("{what} {text:?} is not a time >= 0 s")))
        };
        let start_s = seconds("the start", start)?;
        let duration_s = duration.map(|d| seconds("the duration", d)).transpose()?;
        if duration_s == Some(0.0) {
            return Err(error("the duration must be > 0 s".to_owned()));
        }
        if kind == FaultKind::Sigterm && duration_s.is_some() {
            return Err(error(
                "sigterm is instantaneous and takes no duration".to_owned(),
            ));
        }
        Ok(Self {
            kind,
            start_s,
            duration_s,
        })
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.kind.name())?;
        if let Some(parameter) = self.kind.parameter() {
            write!(f, ":{parameter}")?;
        }
        write!(f, "@{}", self.start_s)?;
        if let Some(duration) = self.duration_s {
            write!(f, "+{duration}")?;
        }
        Ok(())
    }
}

impl Serialize for Fault {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(spec: &str) -> Fault {
        spec.parse().unwrap()
    }

    fn refusal(spec: &str) -> String {
        spec.parse::<Fault>().unwrap_err().to_string()
    }

    #[test]
    fn every_kind_parses_with_its_times_and_parameter() {
        assert_eq!(
            parse("camera-freeze@2+1.5"),
            Fault {
                kind: FaultKind::CameraFreeze,
                start_s: 2.0,
                duration_s: Some(1.5)
            }
        );
        assert_eq!(
            parse("camera-disconnect@0+3").kind,
            FaultKind::CameraDisconnect
        );
        assert_eq!(parse("nan-frames@1").duration_s, None);
        assert_eq!(
            parse("constant-frames@1+1").kind,
            FaultKind::ConstantFrames { value: 0.5 }
        );
        assert_eq!(
            parse("constant-frames:1@1+1").kind,
            FaultKind::ConstantFrames { value: 1.0 }
        );
        assert_eq!(
            parse("mavlink-loss:0.3@0").kind,
            FaultKind::MavlinkLoss { fraction: 0.3 }
        );
        assert_eq!(
            parse("autopilot-reboot@4+2").kind,
            FaultKind::AutopilotReboot
        );
        assert_eq!(
            parse("zenoh-flood@1+2").kind,
            FaultKind::ZenohFlood { rate_hz: 1000.0 }
        );
        assert_eq!(
            parse("zenoh-flood:250@1+2").kind,
            FaultKind::ZenohFlood { rate_hz: 250.0 }
        );
        assert_eq!(parse("zenoh-peer-gone@1+2").kind, FaultKind::ZenohPeerGone);
        assert_eq!(parse("sigterm@3.25").start_s, 3.25);
    }

    #[test]
    fn the_text_form_round_trips() {
        for spec in [
            "camera-freeze@2+1.5",
            "constant-frames:0.25@1",
            "mavlink-loss:0.5@0+10",
            "zenoh-flood:250@1+2",
            "sigterm@3",
        ] {
            assert_eq!(parse(spec).to_string(), spec);
            assert_eq!(parse(&parse(spec).to_string()), parse(spec));
        }
    }

    #[test]
    fn a_fault_is_active_from_its_start_until_its_end() {
        let fault = parse("camera-freeze@2+1.5");
        assert!(!fault.active_at(1.99));
        assert!(fault.active_at(2.0));
        assert!(fault.active_at(3.49));
        assert!(!fault.active_at(3.5));
        let open_ended = parse("nan-frames@1");
        assert!(open_ended.active_at(1e6));
        assert_eq!(open_ended.end_s(), f64::INFINITY);
    }

    #[test]
    fn bad_specifications_are_refused_with_the_reason() {
        for (spec, reason) in [
            ("camera-freeze", "start time (@START) is missing"),
            ("camera-melt@1", "unknown kind \"camera-melt\""),
            ("camera-freeze:3@1", "takes no parameter"),
            ("mavlink-loss@1", "needs the lost fraction"),
            ("mavlink-loss:1.5@1", "outside 0-1"),
            ("mavlink-loss:lots@1", "\"lots\" is not a number"),
            ("constant-frames:2@1", "outside 0-1"),
            ("zenoh-flood:0@1", "outside 0-20000 Hz"),
            ("camera-freeze@-1", "the start \"-1\""),
            ("camera-freeze@1+0", "must be > 0 s"),
            ("camera-freeze@1+x", "the duration \"x\""),
            ("sigterm@1+2", "takes no duration"),
            ("nan-frames@nan", "is not a time"),
        ] {
            let message = refusal(spec);
            assert!(message.contains(reason), "{spec}: {message}");
            assert!(message.contains(spec), "{spec}: {message}");
        }
    }
}
