//! The structured-light projector: its dot pattern, its pose relative to the camera, and
//! the radiometry of a dot returned by a Lambertian surface.
//!
//! Frames: the camera frame has x right, y down, z forward (metres). The projector frame
//! is the camera frame moved by `camera_from_projector`.

use std::path::PathBuf;

use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::aperture::Aperture;
use super::camera::Camera;
use crate::error::{Error, Result, require_positive};

/// Planck constant × speed of light, J·m.
const HC_J_M: f64 = 6.626_070_15e-34 * 299_792_458.0;

/// Where the dots point, in the projector's own frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DotPatternSpec {
    /// A jittered grid in angle: about one dot per cell, each displaced at random within it.
    Random {
        /// Seed of the jitter.
        seed: u64,
        /// Approximate number of dots over the whole field.
        dot_count: u32,
        /// Full horizontal field, degrees.
        field_x_deg: f64,
        /// Full vertical field, degrees.
        field_y_deg: f64,
    },
    /// Bright local maxima of a grayscale PNG that spans the projector's field.
    Image {
        /// The PNG file.
        path: PathBuf,
        /// Full horizontal field the image spans, degrees.
        field_x_deg: f64,
        /// Full vertical field the image spans, degrees.
        field_y_deg: f64,
    },
}

impl Default for DotPatternSpec {
    /// D435-like: about 5000 dots over 86°×57° (FACTS.md).
    fn default() -> Self {
        Self::Random {
            seed: 0,
            dot_count: 5000,
            field_x_deg: 86.0,
            field_y_deg: 57.0,
        }
    }
}

/// The projector's pose: `translation_m` is its origin in the camera frame, and the
/// rotation (roll about x, pitch about y, yaw about z, radians) turns its frame into the
/// camera's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProjectorPose {
    /// Projector origin in the camera frame, metres.
    pub translation_m: [f64; 3],
    /// Roll, pitch, yaw, radians.
    pub rotation_rpy_rad: [f64; 3],
}

impl Default for ProjectorPose {
    /// Emitter 30 mm to the camera's right, axes parallel (the paper does not publish it).
    fn default() -> Self {
        Self {
            translation_m: [0.03, 0.0, 0.0],
            rotation_rpy_rad: [0.0; 3],
        }
    }
}

/// A dot projector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Projector {
    /// The dot pattern.
    pub pattern: DotPatternSpec,
    /// Pose relative to the camera.
    pub pose: ProjectorPose,
    /// Optical power over all dots, watts (D435: 0–360 mW, default 150 mW).
    pub power_w: f64,
    /// Emission wavelength, metres.
    pub wavelength_m: f64,
}

impl Default for Projector {
    fn default() -> Self {
        Self {
            pattern: DotPatternSpec::default(),
            pose: ProjectorPose::default(),
            power_w: 0.150,
            wavelength_m: 850e-9,
        }
    }
}

/// A dot as the camera sees it on a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageDot {
    /// Column, working pixels (pixel centres at integers).
    pub x_px: f64,
    /// Row, working pixels.
    pub y_px: f64,
    /// Where the dot lands, in the camera frame.
    pub point_in_camera: [f64; 3],
}

impl Projector {
    /// Unit directions of every dot in the projector frame.
    pub fn directions(&self) -> Result<Vec<Vector3<f64>>> {
        match &self.pattern {
            DotPatternSpec::Random {
                seed,
                dot_count,
                field_x_deg,
                field_y_deg,
            } => {
                validate_field(*field_x_deg, *field_y_deg)?;
                if *dot_count == 0 {
                    return Err(Error::invalid("dot_count", "must be >= 1"));
                }
                Ok(jittered_grid(*seed, *dot_count, *field_x_deg, *field_y_deg))
            }
            DotPatternSpec::Image {
                path,
                field_x_deg,
                field_y_deg,
            } => {
                validate_field(*field_x_deg, *field_y_deg)?;
                pattern_from_image(path, *field_x_deg, *field_y_deg)
            }
        }
    }

    /// Checks power, wavelength and pose.
    pub fn validate(&self) -> Result<()> {
        require_positive("power_w", self.power_w)?;
        require_positive("wavelength_m", self.wavelength_m)?;
        let pose = &self.pose;
        if pose
            .translation_m
            .iter()
            .chain(&pose.rotation_rpy_rad)
            .any(|v| !v.is_finite())
        {
            return Err(Error::invalid("projector pose", "must be finite"));
        }
        Ok(())
    }

    /// Where each dot of `directions` hits a fronto-parallel plane at depth `z_m`, and
    /// where it appears in the camera (pinhole projection with the camera's intrinsics).
    pub fn dots_on_plane(
        &self,
        camera: &Camera,
        directions: &[Vector3<f64>],
        z_m: f64,
    ) -> Vec<ImageDot> {
        let [roll, pitch, yaw] = self.pose.rotation_rpy_rad;
        let camera_from_projector = Rotation3::from_euler_angles(roll, pitch, yaw);
        let origin = Vector3::from(self.pose.translation_m);
        directions
            .iter()
            .filter_map(|direction| {
                let ray = camera_from_projector * direction;
                if ray.z <= 0.0 {
                    return None;
                }
                let travel = (z_m - origin.z) / ray.z;
                if travel <= 0.0 {
                    return None;
                }
                let point = origin + ray * travel;
                let point_in_camera = [point.x, point.y, point.z];
                let (x_px, y_px) = camera.project(point_in_camera)?;
                Some(ImageDot {
                    x_px,
                    y_px,
                    point_in_camera,
                })
            })
            .collect()
    }

    /// Photo-electrons that one dot, landing on a Lambertian surface of `albedo` at
    /// `point_in_camera`, delivers to the sensor through `aperture` in one exposure.
    ///
    /// The dot's power is fixed whatever the distance to the projector; the surface returns
    /// albedo/π of it per steradian times cos θ, and the lens's open area A subtends
    /// A cos θ / d², so the signal falls as albedo/Z² (FACTS.md, radiometry).
    pub fn dot_electrons(
        &self,
        camera: &Camera,
        aperture: &Aperture,
        dot_count: usize,
        albedo: f64,
        point_in_camera: [f64; 3],
    ) -> f64 {
        let [x, y, z] = point_in_camera;
        let distance_sq = x * x + y * y + z * z;
        let cos_sq = z * z / distance_sq;
        let diameter = camera.lens.aperture_diameter_m();
        let open_area = aperture.throughput() * std::f64::consts::PI / 4.0 * diameter * diameter;
        let readout = &camera.sensor.readout;
        let photons =
            self.power_w / dot_count as f64 * readout.exposure_s * self.wavelength_m / HC_J_M;
        photons * albedo / std::f64::consts::PI * open_area * cos_sq / distance_sq
            * readout.quantum_efficiency
    }
}

fn validate_field(field_x_deg: f64, field_y_deg: f64) -> Result<()> {
    for (name, value) in [("field_x_deg", field_x_deg), ("field_y_deg", field_y_deg)] {
        if !(value > 0.0 && value < 180.0) {
            return Err(Error::invalid(
                name,
                format!("must be in (0, 180), got {value}"),
            ));
        }
    }
    Ok(())
}

fn direction_from_angles(angle_x_rad: f64, angle_y_rad: f64) -> Vector3<f64> {
    Vector3::new(angle_x_rad.tan(), angle_y_rad.tan(), 1.0).normalize()
}

fn jittered_grid(
    seed: u64,
    dot_count: u32,
    field_x_deg: f64,
    field_y_deg: f64,
) -> Vec<Vector3<f64>> {
    let cols = (f64::from(dot_count) * field_x_deg / field_y_deg)
        .sqrt()
        .round()
        .max(1.0) as u32;
    let rows = (f64::from(dot_count) / f64::from(cols)).round().max(1.0) as u32;
    let cell_x = field_x_deg.to_radians() / f64::from(cols);
    let cell_y = field_y_deg.to_radians() / f64::from(rows);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut directions = Vec::with_capacity((rows * cols) as usize);
    for row in 0..rows {
        for col in 0..cols {
            let jitter_x: f64 = rng.random_range(-0.4..0.4);
            let jitter_y: f64 = rng.random_range(-0.4..0.4);
            let angle_x =
                (f64::from(col) + 0.5 + jitter_x) * cell_x - field_x_deg.to_radians() / 2.0;
            let angle_y =
                (f64::from(row) + 0.5 + jitter_y) * cell_y - field_y_deg.to_radians() / 2.0;
            directions.push(direction_from_angles(angle_x, angle_y));
        }
    }
    directions
}

fn pattern_from_image(
    path: &std::path::Path,
    field_x_deg: f64,
    field_y_deg: f64,
) -> Result<Vec<Vector3<f64>>> {
    let image = crate::image_io::read_gray_png(path)?;
    let pixels = image.pixels.mapv(f64::from);
    let (height, width) = pixels.dim();
    let peak = pixels.iter().copied().fold(0.0, f64::max);
    let mut directions = Vec::new();
    for row in 0..height {
        for col in 0..width {
            let value = pixels[[row, col]];
            if value <= 0.5 * peak {
                continue;
            }
            // A dot is a local maximum; ties resolve to the first pixel in raster order.
            let is_peak = (-1i64..=1).all(|dr| {
                (-1i64..=1).all(|dc| {
                    let (r, c) = (row as i64 + dr, col as i64 + dc);
                    if (dr, dc) == (0, 0)
                        || r < 0
                        || c < 0
                        || r >= height as i64
                        || c >= width as i64
                    {
                        return true;
                    }
                    let neighbour = pixels[[r as usize, c as usize]];
                    neighbour < value || (neighbour == value && (dr, dc) > (0, 0))
                })
            });
            if is_peak {
                let angle_x = ((col as f64 + 0.5) / width as f64 - 0.5) * field_x_deg.to_radians();
                let angle_y = ((row as f64 + 0.5) / height as f64 - 0.5) * field_y_deg.to_radians();
                directions.push(direction_from_angles(angle_x, angle_y));
            }
        }
    }
    if directions.is_empty() {
        return Err(Error::Image {
            path: path.to_path_buf(),
            reason: "dot pattern image has no bright dot".into(),
        });
    }
    Ok(directions)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_pattern_is_d435_like_and_seeded() {
        let projector = Projector::default();
        let dots = projector.directions().expect("pattern");
        assert!((4800..=5200).contains(&dots.len()), "{} dots", dots.len());
        assert_eq!(dots, projector.directions().expect("pattern"));
        let other = Projector {
            pattern: DotPatternSpec::Random {
                seed: 1,
                dot_count: 5000,
                field_x_deg: 86.0,
                field_y_deg: 57.0,
            },
            ..Projector::default()
        };
        assert_ne!(dots, other.directions().expect("pattern"));
    }

    #[test]
    fn parallax_equals_focal_length_times_baseline_over_depth() {
        // Hand-computed intrinsics: v = 1/(1/0.016 − 1/0.5) = 0.016529 m, working pitch
        // 1.55 µm × 4056/384 = 16.372 µm, so f = 1009.6 px. Baseline 30 mm.
        let focal_px = (1.0 / (1.0 / 0.016 - 1.0 / 0.5)) / (1.55e-6 * 4056.0 / 384.0);
        let camera = Camera::default();
        let projector = Projector::default();
        let directions = projector.directions().expect("pattern");
        let far = projector.dots_on_plane(&camera, &directions, 1.0e6);
        for z in [0.5, 1.0, 2.5] {
            let near = projector.dots_on_plane(&camera, &directions, z);
            assert_eq!(near.len(), far.len());
            let expected = focal_px * 0.03 / z;
            for (n, f) in near.iter().zip(&far).take(200) {
                let shift = n.x_px - f.x_px;
                assert!(
                    (shift - expected).abs() < 0.5,
                    "z={z}: shift {shift}, expected {expected}"
                );
                assert!((n.y_px - f.y_px).abs() < 0.5);
            }
        }
    }

    #[test]
    fn pattern_image_peaks_become_dot_directions() {
        // Three dots in a 9x5 image spanning 90°x50°: pixel centres map linearly to angles.
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("pattern.png");
        let mut pixels = ndarray::Array2::<u16>::zeros((5, 9));
        pixels[[2, 4]] = 60000; // centre: straight ahead
        pixels[[0, 0]] = 50000; // top-left pixel centre: (−40°, −20°)
        pixels[[4, 8]] = 40000; // bottom-right: (40°, 20°)
        pixels[[4, 7]] = 35000; // a shoulder of the bottom-right dot, not a peak
        crate::image_io::write_gray16_png(&path, &pixels).expect("png");
        let projector = Projector {
            pattern: DotPatternSpec::Image {
                path,
                field_x_deg: 90.0,
                field_y_deg: 50.0,
            },
            ..Projector::default()
        };
        let dots = projector.directions().expect("pattern");
        let angles: Vec<(f64, f64)> = dots
            .iter()
            .map(|d| {
                (
                    (d.x / d.z).atan().to_degrees(),
                    (d.y / d.z).atan().to_degrees(),
                )
            })
            .collect();
        let expected = [(-40.0, -20.0), (0.0, 0.0), (40.0, 20.0)];
        assert_eq!(angles.len(), 3, "{angles:?}");
        for ((ax, ay), (ex, ey)) in angles.iter().zip(expected) {
            assert!(
                (ax - ex).abs() < 1e-9 && (ay - ey).abs() < 1e-9,
                "{angles:?}"
            );
        }
    }

    #[test]
    fn dot_signal_falls_as_albedo_over_z_squared() {
        let camera = Camera::default();
        let projector = Projector::default();
        let aperture = Aperture::levin();
        let at = |albedo: f64, z: f64| {
            projector.dot_electrons(&camera, &aperture, 5000, albedo, [0.0, 0.0, z])
        };
        assert!((at(1.0, 1.0) / at(1.0, 2.0) - 4.0).abs() < 1e-9);
        assert!((at(0.5, 1.0) / at(1.0, 1.0) - 0.5).abs() < 1e-12);
        // 30 µW per dot for 10 ms at 850 nm, albedo 1 at 1 m, 43/121 of the 11.43 mm square
        // open, QE 0.2: 1.2832e12 photons × 4.642e-5 m² / π × 0.2 = 3.79e6 e⁻.
        let expected = 0.150 / 5000.0 * 0.010 * 850e-9 / HC_J_M
            * (43.0 / 121.0 * (0.016f64 / 1.4).powi(2))
            / std::f64::consts::PI
            * 0.2;
        assert!((at(1.0, 1.0) / expected - 1.0).abs() < 1e-9);
    }
}
