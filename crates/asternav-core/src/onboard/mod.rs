//! The onboard runtime: camera -> inference -> planner -> MAVLink loop, Zenoh telemetry;
//! behind the `onboard` feature.

pub mod mavlink_link;
