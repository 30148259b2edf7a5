//! The onboard runtime (the `onboard` feature): the loop that flies.
//!
//! - [`config`] owns the TOML configuration and the command-line overrides.
//! - [`camera`] owns the frame sources and the capture stage.
//! - [`inference`] owns ONNX Runtime (AsterNet) and the DoG backend.
//! - [`pipeline`] owns the threads, the lock-free handoffs between them, the fixed-rate
//!   control tick and the perception fail-safe.
//! - [`mavlink_link`] owns the flight-controller link: heartbeats, autopilot state,
//!   velocity setpoints and OBSTACLE_DISTANCE.
//! - [`secrets`] owns the rules for secret files (signing key, TLS private key).
//! - [`telemetry`] owns the Zenoh session and the publisher thread; [`wire`] the binary
//!   layouts on Zenoh; [`stats`] the latency windows and the stats report.
//!
//! The planner itself is [`crate::planner`], outside the feature, so that the simulator and
//! the Python side run the same code.

pub mod camera;
pub mod config;
pub mod inference;
pub mod mavlink_link;
pub mod pipeline;
pub mod secrets;
pub mod stats;
pub mod telemetry;
pub mod wire;
