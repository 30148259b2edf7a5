//! Lens, sensor and their combination: the thin-lens geometry of paper Eq. 1.
//!
//! Lengths are metres, and "px" always means *working* pixels (the resolution the network
//! and the planner see) unless a name says `full_px`.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, require_positive};

/// A thin lens focused at a finite distance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Lens {
    /// Focal length f.
    pub focal_length_m: f64,
    /// Effective f-number N = f / D, where D is the diameter of the light-limiting aperture.
    pub f_number: f64,
    /// Distance Z_f of the plane in focus, measured from the lens.
    pub focus_distance_m: f64,
}

impl Default for Lens {
    /// The paper's lens (§VI-A): 16 mm at f/1.4, focused at 0.5 m.
    fn default() -> Self {
        Self {
            focal_length_m: 0.016,
            f_number: 1.4,
            focus_distance_m: 0.5,
        }
    }
}

impl Lens {
    /// A lens whose light is limited by an aperture of `diameter_m` instead of its f-number
    /// (e.g. the 6 mm mask of the paper's hardware, if it is smaller than the pupil).
    pub fn with_aperture_diameter(self, diameter_m: f64) -> Result<Self> {
        require_positive("aperture_diameter_m", diameter_m)?;
        Ok(Self {
            f_number: self.focal_length_m / diameter_m,
            ..self
        })
    }

    /// Diameter D = f / N of the effective aperture.
    pub fn aperture_diameter_m(&self) -> f64 {
        self.focal_length_m / self.f_number
    }

    /// Lens-to-sensor distance v that brings Z_f into focus: 1/v = 1/f − 1/Z_f.
    pub fn sensor_distance_m(&self) -> f64 {
        1.0 / (1.0 / self.focal_length_m - 1.0 / self.focus_distance_m)
    }

    /// Checks that the lens can form an image of its focus plane.
    pub fn validate(&self) -> Result<()> {
        require_positive("focal_length_m", self.focal_length_m)?;
        require_positive("f_number", self.f_number)?;
        require_positive("focus_distance_m", self.focus_distance_m)?;
        if self.focus_distance_m <= self.focal_length_m {
            return Err(Error::invalid(
                "focus_distance_m",
                format!(
                    "must exceed the focal length ({} m) to form a real image, got {} m",
                    self.focal_length_m, self.focus_distance_m
                ),
            ));
        }
        Ok(())
    }

    /// Blur-circle diameter on the sensor, paper Eq. 1:
    /// s = f² |Z − Z_f| / (N (Z_f − f) Z). `z_m` may be infinite.
    pub fn blur_diameter_m(&self, z_m: f64) -> f64 {
        let f = self.focal_length_m;
        let zf = self.focus_distance_m;
        let defocus = if z_m.is_infinite() {
            1.0
        } else {
            (z_m - zf).abs() / z_m
        };
        f * f * defocus / (self.f_number * (zf - f))
    }
}

/// Photon-transfer properties of a pixel and its readout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Readout {
    /// Conversion gain at the chosen analog gain, DN per electron.
    pub gain_dn_per_e: f64,
    /// Read noise per full-resolution pixel, electrons RMS.
    pub read_noise_e: f64,
    /// Full-well capacity per full-resolution pixel, electrons.
    pub full_well_e: f64,
    /// Black level (offset) added to every raw value, DN.
    pub black_level_dn: f64,
    /// Quantum efficiency at the emitter's wavelength (850 nm), 0..1. Uncertain for the
    /// IMX477 with its IR-cut filter removed; kept a parameter.
    pub quantum_efficiency: f64,
    /// Exposure time per frame, seconds.
    pub exposure_s: f64,
}

impl Default for Readout {
    /// IMX477 at base gain (FACTS.md: 0.47 DN/e⁻, ≈3 e⁻ read noise, ≈8180 e⁻ full well,
    /// black level 256 DN), a 10 ms exposure, and an assumed QE of 0.2 at 850 nm.
    fn default() -> Self {
        Self {
            gain_dn_per_e: 0.47,
            read_noise_e: 3.0,
            full_well_e: 8180.0,
            black_level_dn: 256.0,
            quantum_efficiency: 0.2,
            exposure_s: 0.010,
        }
    }
}

/// An image sensor read out at a reduced working resolution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Sensor {
    /// Pitch of a full-resolution pixel.
    pub pixel_pitch_m: f64,
    /// Active pixels across, at full resolution.
    pub full_width_px: u32,
    /// Active pixels down, at full resolution.
    pub full_height_px: u32,
    /// Pixels across after binning: the resolution of frames, banks and the network.
    pub working_width_px: u32,
    /// Pixels down after binning.
    pub working_height_px: u32,
    /// Bits per raw sample.
    pub bit_depth: u32,
    /// Noise and conversion properties.
    pub readout: Readout,
}

impl Default for Sensor {
    /// Sony IMX477 (4056×3040, 1.55 µm, 12-bit) binned to 384×288: the sensor's 4:3 aspect
    /// ratio with both sides multiples of 32, and a Levin mask cell of about 1.4 px at 2.5 m.
    fn default() -> Self {
        Self {
            pixel_pitch_m: 1.55e-6,
            full_width_px: 4056,
            full_height_px: 3040,
            working_width_px: 384,
            working_height_px: 288,
            bit_depth: 12,
            readout: Readout::default(),
        }
    }
}

impl Sensor {
    /// Pitch of a (square) working pixel: the full sensor width divided by the working width.
    pub fn working_pitch_m(&self) -> f64 {
        self.pixel_pitch_m * f64::from(self.full_width_px) / f64::from(self.working_width_px)
    }

    /// How many full-resolution pixels one working pixel gathers (need not be an integer).
    pub fn binning_area(&self) -> f64 {
        (self.working_pitch_m() / self.pixel_pitch_m).powi(2)
    }

    /// The raw value of a saturated pixel, DN.
    pub fn white_level_dn(&self) -> f64 {
        f64::from((1u32 << self.bit_depth) - 1)
    }

    /// Checks sizes, aspect ratio and readout values.
    pub fn validate(&self) -> Result<()> {
        require_positive("pixel_pitch_m", self.pixel_pitch_m)?;
        for (name, value) in [
            ("full_width_px", self.full_width_px),
            ("full_height_px", self.full_height_px),
            ("working_width_px", self.working_width_px),
            ("working_height_px", self.working_height_px),
        ] {
            if value == 0 {
                return Err(Error::invalid(name, "must be > 0"));
            }
        }
        if self.working_width_px > self.full_width_px
            || self.working_height_px > self.full_height_px
        {
            return Err(Error::invalid(
                "working_width_px",
                format!(
                    "working resolution {}x{} exceeds the full resolution {}x{}",
                    self.working_width_px,
                    self.working_height_px,
                    self.full_width_px,
                    self.full_height_px
                ),
            ));
        }
        if !self.working_width_px.is_multiple_of(32) || !self.working_height_px.is_multiple_of(32) {
            return Err(Error::invalid(
                "working_width_px",
                format!(
                    "working resolution {}x{} must have both sides multiples of 32 (the network downsamples 32x)",
                    self.working_width_px, self.working_height_px
                ),
            ));
        }
        let full_aspect = f64::from(self.full_width_px) / f64::from(self.full_height_px);
        let working_aspect = f64::from(self.working_width_px) / f64::from(self.working_height_px);
        if (working_aspect / full_aspect - 1.0).abs() > 0.01 {
            return Err(Error::invalid(
                "working_height_px",
                format!(
                    "working aspect ratio {working_aspect:.4} differs from the sensor's {full_aspect:.4} by more than 1 % (pixels must stay square)"
                ),
            ));
        }
        if !(1..=16).contains(&self.bit_depth) {
            return Err(Error::invalid(
                "bit_depth",
                format!("must be 1..=16, got {}", self.bit_depth),
            ));
        }
        let r = &self.readout;
        require_positive("gain_dn_per_e", r.gain_dn_per_e)?;
        require_positive("full_well_e", r.full_well_e)?;
        require_positive("exposure_s", r.exposure_s)?;
        if !(r.read_noise_e.is_finite() && r.read_noise_e >= 0.0) {
            return Err(Error::invalid("read_noise_e", "must be finite and >= 0"));
        }
        if !(r.quantum_efficiency > 0.0 && r.quantum_efficiency <= 1.0) {
            return Err(Error::invalid("quantum_efficiency", "must be in (0, 1]"));
        }
        if !(r.black_level_dn >= 0.0 && r.black_level_dn < self.white_level_dn()) {
            return Err(Error::invalid(
                "black_level_dn",
                format!("must be in [0, {})", self.white_level_dn()),
            ));
        }
        Ok(())
    }
}

/// A lens on a sensor: the camera whose frames AsterNet sees.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Camera {
    /// The lens.
    pub lens: Lens,
    /// The sensor.
    pub sensor: Sensor,
}

impl Camera {
    /// Checks lens and sensor.
    pub fn validate(&self) -> Result<()> {
        self.lens.validate()?;
        self.sensor.validate()
    }

    /// Blur-circle diameter (Eq. 1) in working pixels.
    pub fn blur_diameter_px(&self, z_m: f64) -> f64 {
        self.lens.blur_diameter_m(z_m) / self.sensor.working_pitch_m()
    }

    /// Focal length in working pixels as a calibrated pinhole model reports it: the
    /// lens-to-sensor distance v (not f) over the pixel pitch, since v sets the image scale.
    pub fn focal_length_px(&self) -> f64 {
        self.lens.sensor_distance_m() / self.sensor.working_pitch_m()
    }

    /// Principal point (x, y) in working pixels: the image centre, pixel centres at integers.
    pub fn principal_point_px(&self) -> (f64, f64) {
        (
            (f64::from(self.sensor.working_width_px) - 1.0) / 2.0,
            (f64::from(self.sensor.working_height_px) - 1.0) / 2.0,
        )
    }

    /// Projects a point in the camera frame (x right, y down, z forward, metres) to working
    /// pixel coordinates, or `None` behind the camera.
    pub fn project(&self, point_in_camera: [f64; 3]) -> Option<(f64, f64)> {
        let [x, y, z] = point_in_camera;
        if z <= 0.0 {
            return None;
        }
        let focal_px = self.focal_length_px();
        let (cx, cy) = self.principal_point_px();
        Some((cx + focal_px * x / z, cy + focal_px * y / z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn blur_circle_matches_hand_computed_values() {
        // Paper lens: s(1 m) = 0.016² · 0.5 / (1.4 · 0.484 · 1) = 1.8890e-4 m.
        let lens = Lens::default();
        assert!(close(lens.blur_diameter_m(1.0), 1.8890e-4, 1e-8));
        // At infinity: 0.016² / (1.4 · 0.484) = 3.7780e-4 m (244 px of 1.55 µm).
        assert!(close(lens.blur_diameter_m(f64::INFINITY), 3.7780e-4, 1e-8));
        assert!(close(lens.blur_diameter_m(0.5), 0.0, 1e-15));
        // 50 mm f/2 focused at 2 m, object at 1 m (nearer than focus):
        // 0.05² · 1 / (2 · 1.95 · 1) = 6.4103e-4 m.
        let portrait = Lens {
            focal_length_m: 0.05,
            f_number: 2.0,
            focus_distance_m: 2.0,
        };
        assert!(close(portrait.blur_diameter_m(1.0), 6.4103e-4, 1e-8));
        // 8 mm f/2.8 focused at 1 m, object at 3 m: 0.008² · 2 / (2.8 · 0.992 · 3) = 1.5361e-5 m.
        let wide = Lens {
            focal_length_m: 0.008,
            f_number: 2.8,
            focus_distance_m: 1.0,
        };
        assert!(close(wide.blur_diameter_m(3.0), 1.5361e-5, 1e-9));
    }

    #[test]
    fn full_resolution_blur_matches_facts_table() {
        // FACTS.md: 81, 122, 163, 183, 195 px at 0.75, 1, 1.5, 2, 2.5 m (1.55 µm pixels).
        let lens = Lens::default();
        for (z, px) in [
            (0.75, 81.0),
            (1.0, 122.0),
            (1.5, 163.0),
            (2.0, 183.0),
            (2.5, 195.0),
        ] {
            let full_px = lens.blur_diameter_m(z) / 1.55e-6;
            assert!(close(full_px, px, 0.6), "z={z}: {full_px}");
        }
    }

    #[test]
    fn working_resolution_keeps_aspect_and_multiples_of_32() {
        let sensor = Sensor::default();
        sensor.validate().expect("default sensor is valid");
        assert!(close(
            sensor.working_pitch_m(),
            1.55e-6 * 4056.0 / 384.0,
            1e-15
        ));
        let bad = Sensor {
            working_height_px: 320,
            ..sensor
        };
        assert!(bad.validate().is_err());
        let odd = Sensor {
            working_width_px: 380,
            ..sensor
        };
        assert!(odd.validate().is_err());
    }

    #[test]
    fn aperture_diameter_sets_f_number() {
        let lens = Lens::default()
            .with_aperture_diameter(0.006)
            .expect("valid diameter");
        assert!(close(lens.f_number, 0.016 / 0.006, 1e-12));
        assert!(Lens::default().with_aperture_diameter(-1.0).is_err());
        let bad = Lens {
            focus_distance_m: 0.01,
            ..Lens::default()
        };
        assert!(bad.validate().is_err());
    }
}
