//! The physical model of the AsterNav camera: lens and sensor ([`camera`]), aperture
//! masks ([`aperture`]), point-spread functions ([`psf`]), the dot projector
//! ([`projector`]) and sensor noise ([`noise`]).

pub mod aperture;
pub mod camera;
pub mod noise;
mod poisson;
pub mod projector;
pub mod psf;

pub use aperture::Aperture;
pub use camera::{Camera, Lens, Readout, Sensor};
pub use projector::{DotPatternSpec, ImageDot, Projector, ProjectorPose};
pub use psf::{FinePsf, Kernel, PsfModel, fine_psf, psf_kernel};
