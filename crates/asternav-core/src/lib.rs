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
//! - [`depth`] owns [`depth::DepthEstimate`], the per-pixel depth and confidence that
//!   every perception path produces.
//! - `onboard` (feature `onboard`) owns the drone's runtime loop and its MAVLink link.
//!
//! Python reaches this crate only through the thin `asternav-py` bindings.

pub mod bank;
pub mod classic;
pub mod depth;
pub mod error;
pub mod image_io;
#[cfg(feature = "onboard")]
pub mod onboard;
pub mod optics;
pub mod synth;

pub use error::{Error, Result};
