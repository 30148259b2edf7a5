//! AsterNav core library: everything the drone and the training side share, in pure Rust.
//!
//! - [`optics`] owns the physical model of the camera: lens and sensor, apertures (coded
//!   masks, open disc, pinhole), point-spread functions (geometric and wave optics), the
//!   structured-light projector and the sensor's noise.
//! - [`bank`] owns the PSF bank (the paper's "calibration set"): simulating it from the
//!   optics, and saving, loading and validating it on disk.
//! - [`synth`] owns the synthetic training-data generator (paper Eq. 3 and 4, randomised).
//! - [`classic`] owns the classical depth path (paper §III): Gaussian and DoG filters,
//!   DoG segmentation at a threshold depth, and template matching against the PSF bank by
//!   phase correlation.
//! - [`depth`] owns [`depth::DepthEstimate`] and [`depth::DepthMap`], the per-pixel depth
//!   with its confidence or uncertainty that the perception paths produce.
//! - [`frame_format`] owns raw camera frame decoding (V4L2 mono and Bayer formats, packed
//!   and unpacked) into linear intensity.
//! - [`wire`] owns the binary layouts on Zenoh (`ANDP` depth telemetry, `ANFR` camera
//!   frames): the runtime encodes with it and `asternav telemetry` decodes with it.
//! - [`planner`] owns the potential-field planner (paper §IV) that turns depth or a
//!   foreground mask into a body-frame velocity command.
//! - [`sim`] owns the closed-loop simulator's world: scenes (volume, obstacles,
//!   materials) with ray and collision queries, their AvoidBench traversability, and the
//!   paper's seeded preset layouts.
//! - [`onboard`] (the `onboard` feature) owns the runtime that flies: camera → ONNX
//!   inference → planner → MAVLink, with Zenoh telemetry. The `onboard-parsers` feature
//!   builds only its config loader and MAVLink link, for the fuzz targets.
//!
//! Python reaches this crate only through the thin `asternav-py` bindings.

pub mod bank;
pub mod classic;
pub mod depth;
pub mod error;
pub mod frame_format;
pub mod image_io;
#[cfg(feature = "onboard-parsers")]
pub mod onboard;
pub mod optics;
pub mod planner;
pub mod sim;
pub mod synth;
pub mod wire;

pub use error::{Error, Result};
