//! Point-spread functions: how one projector dot at depth Z images on the sensor.
//!
//! Both models produce a [`FinePsf`], an intensity map on a grid finer than a working pixel,
//! which [`FinePsf::kernel`] integrates exactly over working pixels for any sub-pixel
//! position of the dot. The integration is separable: a fine cell of width c at position y,
//! optionally blurred by a Gaussian of σ, contributes to output pixel [a, b] the fraction
//! (1/c)∫∫ g_σ(x − y) dy dx, which has a closed form. With σ = 0 this is the exact overlap
//! of cell and pixel, i.e. area-correct antialiasing.
//!
//! - Geometric: the aperture scaled to the blur diameter of Eq. 1, rotated 180° for Z < Z_f
//!   (in the upright image convention), convolved with the Airy core at the focal plane.
//! - Wave: pupil = aperture × defocus phase, intensity = |Fourier transform|², averaged over
//!   the emitter's band and binned from the diffraction grid to working pixels.

use ndarray::{Array2, Axis, s};
use rustfft::{FftPlanner, num_complex::Complex64};
use serde::{Deserialize, Serialize};

use super::aperture::Aperture;
use super::camera::Camera;
use crate::error::{Error, Result, require_positive};

/// Fine-grid samples per working pixel that wave PSFs are binned to before any kernel is cut.
const WAVE_FINE_PER_PX: f64 = 8.0;
/// Standard deviation of a Gaussian fit to the Airy core, per λ·N (Zhang et al. 2007).
const AIRY_SIGMA_PER_LAMBDA_N: f64 = 0.42;

/// Which physics computes the PSF.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case", deny_unknown_fields)]
pub enum PsfModel {
    /// Scaled aperture plus an Airy-core diffraction spot.
    Geometric {
        /// Wavelength for the diffraction spot.
        wavelength_m: f64,
    },
    /// Scalar Fresnel optics over the emitter's spectrum.
    Wave {
        /// Centre of the emitter's band.
        wavelength_m: f64,
        /// Full width of the band (uniformly sampled).
        bandwidth_m: f64,
        /// How many wavelengths sample the band.
        wavelength_samples: u32,
    },
}

impl PsfModel {
    /// The geometric model at the D435 emitter's 850 nm.
    pub fn geometric() -> Self {
        Self::Geometric {
            wavelength_m: 850e-9,
        }
    }

    /// The wave model over the D435 emitter's 850 ± 10 nm, sampled at 5 wavelengths.
    pub fn wave() -> Self {
        Self::Wave {
            wavelength_m: 850e-9,
            bandwidth_m: 20e-9,
            wavelength_samples: 5,
        }
    }

    /// Parses `geometric` or `wave`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "geometric" => Ok(Self::geometric()),
            "wave" => Ok(Self::wave()),
            other => Err(Error::invalid(
                "psf model",
                format!("expected \"geometric\" or \"wave\", got {other:?}"),
            )),
        }
    }

    /// The model's short name.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Geometric { .. } => "geometric",
            Self::Wave { .. } => "wave",
        }
    }

    fn validate(&self) -> Result<()> {
        match *self {
            Self::Geometric { wavelength_m } => require_positive("wavelength_m", wavelength_m),
            Self::Wave {
                wavelength_m,
                bandwidth_m,
                wavelength_samples,
            } => {
                require_positive("wavelength_m", wavelength_m)?;
                if !(bandwidth_m >= 0.0 && bandwidth_m < wavelength_m) {
                    return Err(Error::invalid("bandwidth_m", "must be in [0, wavelength)"));
                }
                if wavelength_samples == 0 {
                    return Err(Error::invalid("wavelength_samples", "must be >= 1"));
                }
                Ok(())
            }
        }
    }
}

/// A PSF sampled on a fine grid centred on the dot, in units of working pixels.
#[derive(Debug, Clone)]
pub struct FinePsf {
    /// Intensity per fine cell (any scale; kernels are normalised).
    pub values: Array2<f64>,
    /// Width of one fine cell, working pixels.
    pub pitch_px: f64,
    /// Gaussian blur applied on top of the cells, working pixels.
    pub sigma_px: f64,
}

/// A PSF integrated over working pixels: a (2r+1)² kernel whose centre pixel holds the
/// dot's nearest pixel centre. Sums to 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Kernel {
    /// Energy fraction per pixel.
    pub values: Array2<f32>,
    /// Half-size r: the dot's pixel is at (r, r).
    pub radius: usize,
}

impl FinePsf {
    /// Integrates the PSF over working pixels for a dot at `offset_px` = (x, y) from the
    /// centre pixel's centre, each in −0.5..=0.5. The kernel is energy-normalised.
    pub fn kernel(&self, offset_px: (f64, f64)) -> Kernel {
        let (rows, cols) = self.values.dim();
        let radius = self.kernel_radius();
        let size = 2 * radius + 1;
        let weights_y = interval_weights(
            size,
            radius,
            rows,
            self.pitch_px,
            offset_px.1 - rows as f64 * self.pitch_px / 2.0,
            self.sigma_px,
        );
        let weights_x = interval_weights(
            size,
            radius,
            cols,
            self.pitch_px,
            offset_px.0 - cols as f64 * self.pitch_px / 2.0,
            self.sigma_px,
        );
        let integrated = weights_y.dot(&self.values).dot(&weights_x.t());
        let total = integrated.sum();
        let values = integrated.mapv(|v| (v / total) as f32);
        Kernel { values, radius }
    }

    /// Half-size r of every kernel this PSF gives, whatever the offset: the fine grid's
    /// half extent plus four σ of blur plus the pixel a sub-pixel offset can move it by.
    pub fn kernel_radius(&self) -> usize {
        let (rows, cols) = self.values.dim();
        let half_extent = rows.max(cols) as f64 * self.pitch_px / 2.0;
        (half_extent + 4.0 * self.sigma_px + 1.0).ceil() as usize
    }
}

/// Row `k` of the result holds, for output pixel [k − radius − ½, k − radius + ½], the
/// fraction of each fine cell's energy (cells of width `pitch` starting at `first_edge`)
/// that lands in it after a Gaussian blur of `sigma`.
fn interval_weights(
    outputs: usize,
    radius: usize,
    cells: usize,
    pitch: f64,
    first_edge: f64,
    sigma: f64,
) -> Array2<f64> {
    Array2::from_shape_fn((outputs, cells), |(k, j)| {
        let a = k as f64 - radius as f64 - 0.5;
        let b = a + 1.0;
        let c = first_edge + j as f64 * pitch;
        let d = c + pitch;
        if pitch < 1e-9 {
            let y = (c + d) / 2.0;
            return (gaussian_cdf(b - y, sigma) - gaussian_cdf(a - y, sigma)).max(0.0);
        }
        let g2 = |t: f64| gaussian_second_antiderivative(t, sigma);
        // The closed form cancels large terms; round-off must not leave negative energy.
        ((g2(b - c) - g2(a - c) - g2(b - d) + g2(a - d)) / pitch).max(0.0)
    })
}

/// ∫_{−∞}^{t} g_σ: the Gaussian CDF, or the unit step when σ = 0.
fn gaussian_cdf(t: f64, sigma: f64) -> f64 {
    if sigma <= 0.0 {
        return f64::from(t >= 0.0);
    }
    0.5 * erfc(-t / (sigma * std::f64::consts::SQRT_2))
}

/// ∫_{−∞}^{t} Φ_σ: t Φ(t/σ) + σ φ(t/σ), or max(t, 0) when σ = 0.
fn gaussian_second_antiderivative(t: f64, sigma: f64) -> f64 {
    if sigma <= 0.0 {
        return t.max(0.0);
    }
    let u = t / sigma;
    let density = (-0.5 * u * u).exp() / (2.0 * std::f64::consts::PI).sqrt();
    t * gaussian_cdf(t, sigma) + sigma * density
}

/// Complementary error function (Numerical Recipes' Chebyshev fit, |error| < 1.2e-7).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let value = t * poly.exp();
    if x >= 0.0 { value } else { 2.0 - value }
}

/// Computes the PSF of a dot at depth `z_m` (metres, finite, > focal length).
pub fn fine_psf(
    camera: &Camera,
    aperture: &Aperture,
    model: &PsfModel,
    z_m: f64,
) -> Result<FinePsf> {
    camera.validate()?;
    aperture.validate()?;
    model.validate()?;
    if !(z_m.is_finite() && z_m > camera.lens.focal_length_m) {
        return Err(Error::invalid(
            "z_m",
            format!(
                "depth must be finite and beyond the focal length ({} m), got {z_m}",
                camera.lens.focal_length_m
            ),
        ));
    }
    Ok(match *model {
        PsfModel::Geometric { wavelength_m } => geometric(camera, aperture, wavelength_m, z_m),
        PsfModel::Wave {
            wavelength_m,
            bandwidth_m,
            wavelength_samples,
        } => {
            let wavelengths: Vec<f64> = (0..wavelength_samples)
                .map(|i| {
                    if wavelength_samples == 1 {
                        wavelength_m
                    } else {
                        let t = f64::from(i) / f64::from(wavelength_samples - 1) - 0.5;
                        wavelength_m + t * bandwidth_m
                    }
                })
                .collect();
            wave(camera, aperture, &wavelengths, z_m)
        }
    })
}

/// The centred (offset 0) kernel of [`fine_psf`].
pub fn psf_kernel(
    camera: &Camera,
    aperture: &Aperture,
    model: &PsfModel,
    z_m: f64,
) -> Result<Kernel> {
    Ok(fine_psf(camera, aperture, model, z_m)?.kernel((0.0, 0.0)))
}

/// Working f-number of the stop: sensor distance over stop diameter.
fn working_f_number(camera: &Camera, aperture: &Aperture) -> f64 {
    camera.lens.sensor_distance_m()
        / (camera.lens.aperture_diameter_m() * aperture.diameter_fraction)
}

fn geometric(camera: &Camera, aperture: &Aperture, wavelength_m: f64, z_m: f64) -> FinePsf {
    let mut values = aperture.transmission_grid();
    if z_m < camera.lens.focus_distance_m {
        values.invert_axis(Axis(0));
        values.invert_axis(Axis(1));
    }
    let side = values.nrows().max(values.ncols()) as f64;
    let extent_px = camera.blur_diameter_px(z_m) * aperture.diameter_fraction;
    let pitch_m = camera.sensor.working_pitch_m();
    FinePsf {
        values,
        pitch_px: extent_px / side,
        sigma_px: AIRY_SIGMA_PER_LAMBDA_N * wavelength_m * working_f_number(camera, aperture)
            / pitch_m,
    }
}

fn wave(camera: &Camera, aperture: &Aperture, wavelengths_m: &[f64], z_m: f64) -> FinePsf {
    let lens = &camera.lens;
    let pitch_m = camera.sensor.working_pitch_m();
    let stop_m = lens.aperture_diameter_m() * aperture.diameter_fraction;
    let sensor_m = lens.sensor_distance_m();
    let image_m = 1.0 / (1.0 / lens.focal_length_m - 1.0 / z_m);
    let defocus_per_m = 1.0 / sensor_m - 1.0 / image_m;
    let longest_m = wavelengths_m.iter().copied().fold(0.0, f64::max);
    let shortest_m = wavelengths_m.iter().copied().fold(f64::INFINITY, f64::min);
    let spread_m = stop_m * (defocus_per_m * sensor_m).abs()
        + 8.0 * longest_m * working_f_number(camera, aperture);

    // Samples across the pupil so that the diffraction window (λv·M/D) holds the whole
    // blur with margin at the shortest wavelength, and at least four per mask cell.
    let needed = (1.25 * spread_m * stop_m / (shortest_m * sensor_m))
        .ceil()
        .max(64.0);
    let grid = (2.0 * needed) as usize;
    let grid = grid.next_power_of_two();
    let pupil_samples = grid / 2;
    let pupil_pitch_m = stop_m / pupil_samples as f64;

    let fine_pitch_px = 1.0 / WAVE_FINE_PER_PX;
    let fine_half = (spread_m / pitch_m / 2.0 / fine_pitch_px).ceil() as usize + 1;
    let fine_size = 2 * fine_half + 1;
    let mut fine = Array2::<f64>::zeros((fine_size, fine_size));
    let mut planner = FftPlanner::<f64>::new();
    let fft = planner.plan_fft_forward(grid);
    for &wavelength_m in wavelengths_m {
        let mut field = Array2::<Complex64>::zeros((grid, grid));
        for ((row, col), value) in field.indexed_iter_mut() {
            let y = (row as f64 - grid as f64 / 2.0) * pupil_pitch_m;
            let x = (col as f64 - grid as f64 / 2.0) * pupil_pitch_m;
            let transmission = aperture.transmission_at(x / stop_m, y / stop_m);
            if transmission > 0.0 {
                let phase = std::f64::consts::PI * (x * x + y * y) * defocus_per_m / wavelength_m;
                // (−1)^(row+col) centres the transform's zero frequency.
                let sign = if (row + col) % 2 == 0 { 1.0 } else { -1.0 };
                *value = Complex64::from_polar(sign * transmission, phase);
            }
        }
        fft2(&mut field, fft.as_ref());
        // The sensor is read out rotated 180° (upright image), so sample k sits at −x_k.
        let intensity = Array2::from_shape_fn((grid, grid), |(r, c)| {
            field[[(grid - r) % grid, (grid - c) % grid]].norm_sqr()
        });
        // Diffraction samples and the fine grid, both measured in fine cells.
        let sample_fine =
            wavelength_m * sensor_m / (grid as f64 * pupil_pitch_m) / pitch_m / fine_pitch_px;
        let first_edge = -(grid as f64 / 2.0 + 0.5) * sample_fine;
        let weights = interval_weights(fine_size, fine_half, grid, sample_fine, first_edge, 0.0);
        let binned = weights.dot(&intensity).dot(&weights.t());
        let total = binned.sum();
        fine.scaled_add(1.0 / total / wavelengths_m.len() as f64, &binned);
    }
    FinePsf {
        values: fine,
        pitch_px: fine_pitch_px,
        sigma_px: 0.0,
    }
}

/// In-place 2-D FFT of a square array: rows, then columns.
fn fft2(field: &mut Array2<Complex64>, fft: &dyn rustfft::Fft<f64>) {
    for mut row in field.rows_mut() {
        if let Some(slice) = row.as_slice_mut() {
            fft.process(slice);
        }
    }
    let mut transposed = field.t().as_standard_layout().into_owned();
    for mut row in transposed.rows_mut() {
        if let Some(slice) = row.as_slice_mut() {
            fft.process(slice);
        }
    }
    field.assign(&transposed.t());
}

/// Support diameter of a kernel, pixels: the distance between the centres of its outermost
/// pixels (along rows or columns, whichever is wider) whose value exceeds `threshold` × the
/// peak. For a centred opening of diameter s this lies in [s − 1, s + 1).
pub fn support_diameter_px(kernel: &Kernel, threshold: f32) -> f64 {
    let peak = kernel.values.iter().copied().fold(0.0f32, f32::max);
    let lit = |axis: Axis| -> Vec<usize> {
        kernel
            .values
            .axis_iter(axis)
            .enumerate()
            .filter(|(_, line)| line.iter().any(|&v| v > threshold * peak))
            .map(|(i, _)| i)
            .collect()
    };
    let extent = |indices: Vec<usize>| match (indices.first(), indices.last()) {
        (Some(first), Some(last)) => (last - first) as f64,
        _ => 0.0,
    };
    extent(lit(Axis(0))).max(extent(lit(Axis(1))))
}

/// Pearson correlation of two kernels after centring both on a common size.
pub fn kernel_correlation(a: &Kernel, b: &Kernel) -> f64 {
    let radius = a.radius.min(b.radius);
    let crop = |k: &Kernel| {
        let lo = k.radius - radius;
        let hi = k.radius + radius + 1;
        k.values.slice(s![lo..hi, lo..hi]).mapv(f64::from)
    };
    let (x, y) = (crop(a), crop(b));
    let (mx, my) = (x.mean().unwrap_or(0.0), y.mean().unwrap_or(0.0));
    let dx = x - mx;
    let dy = y - my;
    let cov = (&dx * &dy).sum();
    cov / ((&dx * &dx).sum() * (&dy * &dy).sum()).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::camera::Lens;

    fn camera() -> Camera {
        Camera::default()
    }

    #[test]
    fn kernels_are_energy_normalised() {
        for aperture in [
            Aperture::levin(),
            Aperture::open(),
            Aperture::pinhole(1.4).expect("ok"),
        ] {
            for z in [0.5, 0.75, 1.0, 1.75, 2.5] {
                let kernel =
                    psf_kernel(&camera(), &aperture, &PsfModel::geometric(), z).expect("psf");
                let sum: f64 = kernel.values.iter().map(|&v| f64::from(v)).sum();
                assert!(
                    (sum - 1.0).abs() < 1e-5,
                    "{} z={z}: sum {sum}",
                    aperture.name
                );
                assert!(kernel.values.iter().all(|&v| v >= 0.0));
            }
        }
    }

    #[test]
    fn support_matches_blur_diameter_within_one_pixel() {
        let cam = camera();
        for aperture in [Aperture::levin(), Aperture::open()] {
            for z in [0.75, 1.0, 1.25, 1.5, 2.0, 2.5] {
                let kernel = psf_kernel(&cam, &aperture, &PsfModel::geometric(), z).expect("psf");
                let support = support_diameter_px(&kernel, 1e-4);
                let blur = cam.blur_diameter_px(z);
                assert!(
                    (support - blur).abs() <= 1.0,
                    "{} z={z}: support {support} px, blur {blur:.2} px",
                    aperture.name
                );
            }
        }
    }

    #[test]
    fn focal_plane_is_a_diffraction_spot() {
        let kernel =
            psf_kernel(&camera(), &Aperture::levin(), &PsfModel::geometric(), 0.5).expect("psf");
        let center = kernel.values[[kernel.radius, kernel.radius]];
        assert!(center > 0.99, "centre pixel holds {center}");
    }

    #[test]
    fn near_side_is_rotated_180_degrees() {
        // Zhou–Nayar is asymmetric; pick depths with equal blur diameter either side of focus.
        let cam = camera();
        let aperture = Aperture::zhou_nayar();
        let far = 1.0;
        // s ∝ |Z − Z_f|/Z: the near depth with the same blur solves (Z_f − Z)/Z = 0.5 → Z = 1/3.
        let near = 1.0 / 3.0;
        assert!((cam.blur_diameter_px(far) - cam.blur_diameter_px(near)).abs() < 1e-9);
        let model = PsfModel::geometric();
        let k_far = psf_kernel(&cam, &aperture, &model, far).expect("psf");
        let k_near = psf_kernel(&cam, &aperture, &model, near).expect("psf");
        let mut rotated = k_far.values.clone();
        rotated.invert_axis(Axis(0));
        rotated.invert_axis(Axis(1));
        let diff = (&rotated - &k_near.values).mapv(f32::abs).sum();
        let unrotated = (&k_far.values - &k_near.values).mapv(f32::abs).sum();
        assert!(diff < 1e-4, "rotated far differs from near by {diff}");
        assert!(
            unrotated > 0.1,
            "far and near should differ unrotated, {unrotated}"
        );
    }

    #[test]
    fn apertures_differ_as_expected() {
        let cam = camera();
        let model = PsfModel::geometric();
        let z = 2.0;
        let open = psf_kernel(&cam, &Aperture::open(), &model, z).expect("psf");
        let coded = psf_kernel(&cam, &Aperture::levin(), &model, z).expect("psf");
        let pinhole =
            psf_kernel(&cam, &Aperture::pinhole(1.4).expect("ok"), &model, z).expect("psf");
        // The pinhole's blur is 1.4/8 of the open one's.
        let blur = cam.blur_diameter_px(z);
        assert!((support_diameter_px(&pinhole, 1e-4) - blur * 1.4 / 8.0).abs() <= 1.0);
        // The open disc is flat inside; the coded PSF has holes where the mask is closed.
        let centre = |k: &Kernel| k.values[[k.radius, k.radius]];
        let open_peak = open.values.iter().copied().fold(0.0, f32::max);
        assert!((centre(&open) / open_peak - 1.0).abs() < 1e-3);
        let coded_peak = coded.values.iter().copied().fold(0.0, f32::max);
        let coded_zero_fraction = coded
            .values
            .iter()
            .filter(|&&v| v < 0.05 * coded_peak)
            .count() as f64
            / coded.values.len() as f64;
        let open_zero_fraction = open
            .values
            .iter()
            .filter(|&&v| v < 0.05 * open_peak)
            .count() as f64
            / open.values.len() as f64;
        assert!(
            coded_zero_fraction > open_zero_fraction + 0.1,
            "{coded_zero_fraction} vs {open_zero_fraction}"
        );
        assert!(kernel_correlation(&open, &coded) < 0.8);
    }

    #[test]
    fn sub_pixel_offset_moves_the_centroid() {
        let fine =
            fine_psf(&camera(), &Aperture::open(), &PsfModel::geometric(), 1.5).expect("psf");
        for (dx, dy) in [(0.0, 0.0), (0.3, -0.2), (-0.5, 0.5)] {
            let kernel = fine.kernel((dx, dy));
            let r = kernel.radius as f64;
            let (mut cx, mut cy) = (0.0, 0.0);
            for ((row, col), &v) in kernel.values.indexed_iter() {
                cx += f64::from(v) * (col as f64 - r);
                cy += f64::from(v) * (row as f64 - r);
            }
            assert!(
                (cx - dx).abs() < 1e-3 && (cy - dy).abs() < 1e-3,
                "({cx}, {cy}) vs ({dx}, {dy})"
            );
        }
    }

    #[test]
    fn wave_psf_tends_to_geometric_as_pupil_grows() {
        // Same geometric blur (6 px) at every stop, so only diffraction, which shrinks as
        // the pupil grows, separates the models: Z solves (Z − Z_f)/Z = s N (Z_f − f) / f².
        let aperture = Aperture::zhou_nayar();
        let mut correlations = Vec::new();
        for f_number in [5.0, 2.8, 1.4] {
            let lens = Lens {
                f_number,
                ..Lens::default()
            };
            let cam = Camera {
                lens,
                ..Camera::default()
            };
            let blur_m = 6.0 * cam.sensor.working_pitch_m();
            let q = blur_m * f_number * (lens.focus_distance_m - lens.focal_length_m)
                / lens.focal_length_m.powi(2);
            let z = lens.focus_distance_m / (1.0 - q);
            assert!((cam.blur_diameter_px(z) - 6.0).abs() < 1e-9);
            let wave = psf_kernel(&cam, &aperture, &PsfModel::wave(), z).expect("wave");
            let geometric = psf_kernel(&cam, &aperture, &PsfModel::geometric(), z).expect("geo");
            let sum: f64 = wave.values.iter().map(|&v| f64::from(v)).sum();
            assert!((sum - 1.0).abs() < 1e-5);
            correlations.push(kernel_correlation(&wave, &geometric));
        }
        assert!(
            correlations.windows(2).all(|w| w[1] > w[0]),
            "correlation should grow with the pupil: {correlations:?}"
        );
        assert!(correlations[2] > 0.9, "{correlations:?}");
    }

    #[test]
    fn erfc_matches_known_values() {
        assert!((erfc(0.0) - 1.0).abs() < 1e-7);
        assert!((erfc(1.0) - 0.157_299_207).abs() < 1e-6);
        assert!((erfc(-1.0) - 1.842_700_793).abs() < 1e-6);
    }

    #[test]
    fn bad_depth_is_rejected() {
        let err = psf_kernel(
            &camera(),
            &Aperture::levin(),
            &PsfModel::geometric(),
            f64::NAN,
        )
        .unwrap_err();
        assert!(err.to_string().contains("z_m"));
    }
}
