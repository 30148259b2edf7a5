//! The onboard runtime (the `onboard` feature): the loop that flies.
//!
//! - [`config`] owns the TOML configuration and the command-line overrides.
//! - [`camera`] owns the frame sources and the capture stage.
//! - [`inference`] owns ONNX Runtime (AsterNet) and the DoG backend; [`perception`] runs
//!   one frame through a backend and the planner with its fail-safe verdict.
//! - [`pipeline`] owns the threads, the lock-free handoffs between them, the fixed-rate
//!   control tick and the perception fail-safe.
//! - [`mavlink_link`] owns the flight-controller link: heartbeats, autopilot state,
//!   velocity setpoints and OBSTACLE_DISTANCE.
//! - [`secrets`] owns the rules for secret files (signing key, TLS private key).
//! - [`telemetry`] owns the Zenoh session and the publisher thread; [`stats`] the latency
//!   windows and the stats report.
//!
//! The planner itself is [`crate::planner`] and the binary layouts on Zenoh are
//! [`crate::wire`], outside the feature, so that the simulator and the Python side run the
//! same code.
//!
//! The `onboard-parsers` feature builds only [`config`] and [`mavlink_link`], the modules
//! that parse untrusted input, without Zenoh, ONNX Runtime or the cameras: the fuzz targets
//! (`fuzz/`) need nothing else.

#[cfg(feature = "onboard")]
pub mod camera;
pub mod config;
#[cfg(feature = "onboard")]
pub mod inference;
pub mod mavlink_link;
#[cfg(feature = "onboard")]
pub mod perception;
#[cfg(feature = "onboard")]
pub mod pipeline;
pub mod secrets;
#[cfg(feature = "onboard")]
pub mod stats;
#[cfg(feature = "onboard")]
pub mod telemetry;
