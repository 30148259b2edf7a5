//! Difference-of-Gaussians detectors of blur circles (paper §III, "DoG").
//!
//! # The score
//! A dot at depth Z images as its PSF, a blob of the blur-circle diameter s(Z) (Eq. 1).
//! Past the focus distance, nearer means smaller: "obstacles nearer than Z_F give blur
//! circles of at most s(Z_F) px". The DoG D = G_σs ⊛ I − G_σl ⊛ I keeps the detail
//! smaller than about σ_l, so the share of the light it keeps measures blob size:
//!
//! ```text
//! score = box(D⁺) / (box(I) + ε)
//! ```
//!
//! where `box` is the mean over a window of a few dot pitches (so that the score is
//! defined between dots too, and speckle is averaged away). It falls monotonically with
//! depth and does not depend on the albedo, the laser power or the exposure, since all
//! of them scale numerator and denominator alike. ε (the *dark level*) keeps regions with
//! no return, where only noise is left, from scoring high: a region returning less than
//! [`DogParams::dark_fraction`] of what the calibration wall returns leans to background.
//! It sits below the darkest surface the detector must still see (matte black, albedo
//! 0.04), and above the sensor's noise, which the box mean averages down further.
//!
//! # Scales and threshold
//! σ_l is the Gaussian whose full width at half maximum is s(Z_F): σ_l = s / (2√(2 ln 2));
//! σ_s = σ_l / [`DogParams::scale_ratio`] smooths away the mask's cells and the noise.
//! The threshold is the median score of a wall at Z_F, from the PSF bank's images of the
//! two planes around Z_F, interpolated in 1/Z (blur size is linear in 1/Z). Rendering
//! one isolated PSF instead would miss how neighbouring dots' DoG surrounds overlap,
//! which lowers the score of a real wall by a third.

use ndarray::ArrayViewMut2;

use super::filter::{
    GaussianKernel, Separable, box_mean_unchecked, check_fits, filter_unchecked, image_slice,
    output_slice,
};
use super::{BankView, Workspace, plane_bracket, resize};
use crate::error::{Error, Result};

/// 2√(2 ln 2): the full width at half maximum of a Gaussian, in σ.
const FWHM_PER_SIGMA: f64 = 2.354_820_045_030_949;

/// Smallest blur diameter a detector is tuned to, pixels: below it σ_s would drop under
/// half a pixel and the DoG would respond to the mask's cells and to single-pixel noise.
pub const MIN_BLUR_DIAMETER_PX: f64 = 2.0;

/// 1.4826 · MAD estimates the standard deviation of normally distributed values.
const MAD_TO_SIGMA: f64 = 1.4826;

/// Tunables of the DoG detectors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DogParams {
    /// σ_l / σ_s. 1.6 is the ratio at which a DoG best approximates the Laplacian of a
    /// Gaussian (Marr–Hildreth, as in SIFT).
    pub scale_ratio: f64,
    /// Side of the local-mean window, in dot pitches of the projector as the camera sees
    /// it: two pitches hold about four dots.
    pub window_dot_pitches: f64,
    /// The dark level ε as a fraction of the mean intensity of the calibration wall. A
    /// surface of albedo a keeps a / (a + ε) of its score: the default 0.02 keeps two thirds
    /// for matte black (0.04) at the calibration depth. At 0.25, such a surface scored as
    /// far and the DoG path flew into the black boxes of the Dark Objects scene
    /// (docs/flight.md). The paper camera's binned read noise (3.5e-5 in linear units) is
    /// under a third of ε at the default Z_F of 1.5 m (0.02 × 0.0057 = 1.15e-4).
    pub dark_fraction: f64,
}

impl Default for DogParams {
    fn default() -> Self {
        Self {
            scale_ratio: 1.6,
            window_dot_pitches: 2.0,
            dark_fraction: 0.02,
        }
    }
}

impl DogParams {
    fn validate(&self) -> Result<()> {
        let checks = [
            ("scale_ratio", self.scale_ratio, 1.0),
            ("window_dot_pitches", self.window_dot_pitches, 0.0),
            ("dark_fraction", self.dark_fraction, 0.0),
        ];
        for (name, value, above) in checks {
            if !(value.is_finite() && value > above) {
                return Err(Error::invalid(
                    name,
                    format!("must be finite and > {above}, got {value}"),
                ));
            }
        }
        Ok(())
    }
}

/// The two scales of a DoG.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DogScales {
    /// σ of the smaller Gaussian, pixels.
    pub sigma_small_px: f64,
    /// σ of the larger Gaussian, pixels.
    pub sigma_large_px: f64,
}

impl DogScales {
    /// The scales that pass blobs up to `blur_diameter_px` across: σ_l = s / (2√(2 ln 2))
    /// and σ_s = σ_l / `scale_ratio`.
    pub fn for_blur_diameter(blur_diameter_px: f64, scale_ratio: f64) -> Result<Self> {
        if !(blur_diameter_px.is_finite() && blur_diameter_px >= MIN_BLUR_DIAMETER_PX) {
            return Err(Error::invalid(
                "blur_diameter_px",
                format!(
                    "must be finite and >= {MIN_BLUR_DIAMETER_PX} px to be detected, got \
                     {blur_diameter_px}"
                ),
            ));
        }
        let sigma_large_px = blur_diameter_px / FWHM_PER_SIGMA;
        Ok(Self {
            sigma_small_px: sigma_large_px / scale_ratio,
            sigma_large_px,
        })
    }
}

/// A Difference of Gaussians: G_σs ⊛ I − G_σl ⊛ I, reflect-101 borders.
#[derive(Debug, Clone, PartialEq)]
pub struct Dog {
    small: GaussianKernel,
    large: GaussianKernel,
}

impl Dog {
    /// The DoG of the two scales; σ_s must be below σ_l.
    pub fn new(scales: DogScales) -> Result<Self> {
        let small = GaussianKernel::named("sigma_small_px", scales.sigma_small_px)?;
        let large = GaussianKernel::named("sigma_large_px", scales.sigma_large_px)?;
        if scales.sigma_small_px >= scales.sigma_large_px {
            return Err(Error::invalid(
                "sigma_small_px",
                format!(
                    "must be below sigma_large_px ({}), got {}",
                    scales.sigma_large_px, scales.sigma_small_px
                ),
            ));
        }
        Ok(Self { small, large })
    }

    /// The scales.
    pub fn scales(&self) -> DogScales {
        DogScales {
            sigma_small_px: self.small.sigma_px(),
            sigma_large_px: self.large.sigma_px(),
        }
    }

    /// `out` = G_σs ⊛ `image` − G_σl ⊛ `image`. Errors as
    /// [`super::gaussian_blur_into`], for the larger kernel.
    pub fn apply_into(
        &self,
        image: ndarray::ArrayView2<'_, f32>,
        mut out: ArrayViewMut2<'_, f32>,
        ws: &mut Workspace,
    ) -> Result<()> {
        let src = image_slice("image", &image)?;
        let dim = image.dim();
        check_fits("sigma_large_px", self.large.radius(), dim)?;
        let dst = output_slice(&mut out, dim)?;
        filter_unchecked(self.separable(), src, dim, dst, &mut ws.filter);
        Ok(())
    }

    fn separable(&self) -> Separable<'_> {
        Separable::Dog {
            small: &self.small,
            large: &self.large,
        }
    }
}

/// A calibrated DoG detector of blur circles up to one size (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct DogDetector {
    dog: Dog,
    window_radius_px: usize,
    dark_level: f32,
    threshold: f32,
    spread: f32,
    size: (usize, usize),
}

impl DogDetector {
    /// The detector of blur circles of at most s(`z_m`) px, calibrated on `bank`'s images
    /// of the planes around `z_m` (which must lie within the bank's depths). Frames must
    /// have the bank's size.
    pub fn new(bank: &BankView<'_>, z_m: f64, params: &DogParams) -> Result<Self> {
        params.validate()?;
        let camera = bank.camera();
        if !(z_m.is_finite() && z_m > camera.lens.focus_distance_m) {
            return Err(Error::invalid(
                "z_threshold_m",
                format!(
                    "must be beyond the focus distance {} m, where blur grows with depth; \
                     got {z_m}",
                    camera.lens.focus_distance_m
                ),
            ));
        }
        let blur_px = camera.blur_diameter_px(z_m);
        if blur_px < MIN_BLUR_DIAMETER_PX {
            return Err(Error::invalid(
                "z_threshold_m",
                format!(
                    "blur circles at {z_m} m are {blur_px:.2} px, below the \
                     {MIN_BLUR_DIAMETER_PX} px a DoG can tell apart"
                ),
            ));
        }
        let bracket = plane_bracket(bank.depths_m(), z_m)?;
        Self::calibrated(bank, blur_px, &bracket, params)
    }

    /// The detector tuned to blur circles of `blur_px` (raised to the smallest detectable
    /// size), with threshold and spread interpolated over the `(plane, weight)` pairs.
    pub(crate) fn calibrated(
        bank: &BankView<'_>,
        blur_px: f64,
        bracket: &[(usize, f64)],
        params: &DogParams,
    ) -> Result<Self> {
        let scales =
            DogScales::for_blur_diameter(blur_px.max(MIN_BLUR_DIAMETER_PX), params.scale_ratio)?;
        let dog = Dog::new(scales)?;
        let size = bank.size();
        let window_px = params.window_dot_pitches * bank.dot_pitch_px();
        let window_radius_px = ((window_px - 1.0) / 2.0).round().max(1.0) as usize;
        check_fits("sigma_large_px", dog.large.radius(), size)?;
        check_fits("window_dot_pitches", window_radius_px, size)?;
        let mean_intensity: f64 = bracket
            .iter()
            .map(|&(plane, w)| {
                w * bank
                    .image_pixels(plane)
                    .iter()
                    .map(|&v| f64::from(v))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / (size.0 * size.1) as f64;
        if !(mean_intensity.is_finite() && mean_intensity > 0.0) {
            return Err(Error::invalid(
                "bank",
                "the calibration images around the threshold depth hold no light",
            ));
        }
        let mut detector = Self {
            dog,
            window_radius_px,
            dark_level: (params.dark_fraction * mean_intensity) as f32,
            threshold: 0.0,
            spread: 0.0,
            size,
        };
        let mut ws = Workspace::default();
        let mut score = vec![0.0; size.0 * size.1];
        let (mut threshold, mut spread) = (0.0, 0.0);
        for &(plane, w) in bracket {
            detector.score_unchecked(bank.image_pixels(plane), &mut score, &mut ws);
            let (median, sigma) = median_and_sigma(&mut score);
            threshold += w * median;
            spread += w * sigma;
        }
        detector.threshold = threshold as f32;
        // A perfectly uniform calibration score (synthetic banks) must not divide by zero.
        detector.spread = (spread as f32).max(1e-6 * detector.threshold);
        Ok(detector)
    }

    /// The DoG scales.
    pub fn scales(&self) -> DogScales {
        self.dog.scales()
    }

    /// The score a wall at the detector's depth gets (median over the calibration wall).
    pub fn threshold(&self) -> f32 {
        self.threshold
    }

    /// Radius of the local-mean window, pixels.
    pub fn window_radius_px(&self) -> usize {
        self.window_radius_px
    }

    /// Checks a frame and returns its pixels.
    pub(crate) fn frame<'a>(&self, image: &'a ndarray::ArrayView2<'_, f32>) -> Result<&'a [f32]> {
        check_size(image.dim(), self.size)?;
        image_slice("image", image)
    }

    /// The per-pixel score of a checked frame into `out`.
    pub(crate) fn score_unchecked(&self, src: &[f32], out: &mut [f32], ws: &mut Workspace) {
        self.light_unchecked(src, ws);
        self.score_in_light(src, out, ws);
    }

    /// box(I), the score's denominator before the dark level, into `ws.light`.
    pub(crate) fn light_unchecked(&self, src: &[f32], ws: &mut Workspace) {
        let light = resize(&mut ws.light, self.size);
        box_mean_unchecked(self.window_radius_px, src, self.size, light, &mut ws.filter);
    }

    /// The score, given box(I) of the same frame (and window) in `ws.light`.
    fn score_in_light(&self, src: &[f32], out: &mut [f32], ws: &mut Workspace) {
        let dim = self.size;
        let positive = resize(&mut ws.dog, dim);
        filter_unchecked(self.dog.separable(), src, dim, positive, &mut ws.filter);
        for d in positive.iter_mut() {
            *d = d.max(0.0);
        }
        box_mean_unchecked(self.window_radius_px, positive, dim, out, &mut ws.filter);
        let dark = self.dark_level;
        for (o, &l) in out.iter_mut().zip(ws.light.iter()) {
            *o /= l.max(0.0) + dark;
        }
    }

    /// How sure a score is of its side: 0 at the threshold, 1 at two calibration spreads
    /// (robust standard deviations of the wall's score) from it.
    pub(crate) fn confidence(&self, score: f32) -> f32 {
        ((score - self.threshold).abs() / (2.0 * self.spread)).min(1.0)
    }
}

/// Median and robust standard deviation (1.4826 · MAD) of `values`, which are reordered.
fn median_and_sigma(values: &mut [f32]) -> (f64, f64) {
    let mid = values.len() / 2;
    let median = *values.select_nth_unstable_by(mid, f32::total_cmp).1;
    for v in values.iter_mut() {
        *v = (*v - median).abs();
    }
    let mad = *values.select_nth_unstable_by(mid, f32::total_cmp).1;
    (f64::from(median), MAD_TO_SIGMA * f64::from(mad))
}

/// A frame must have the size the detectors were calibrated for.
pub(crate) fn check_size(dim: (usize, usize), expected: (usize, usize)) -> Result<()> {
    if dim == expected {
        Ok(())
    } else {
        Err(Error::invalid(
            "image",
            format!(
                "frame is {}x{}, but the bank (and its optics) are {}x{}",
                dim.1, dim.0, expected.1, expected.0
            ),
        ))
    }
}

/// One calibrated DoG detector per bank plane: each pixel takes the plane whose detector
/// scores it nearest to that plane's own calibration score.
///
/// Detector i is tuned to s(Z_i) and calibrated on plane i's image, so t_i is the score
/// of a wall exactly at Z_i. A pixel whose blobs are smaller than s(Z_i) scores above
/// t_i and one whose blobs are larger scores below, so the plane where |ln(score_i/t_i)|
/// is least is where the pixel's blob size sits. The in-focus plane (blur below
/// [`MIN_BLUR_DIAMETER_PX`]) gets the smallest detector.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiScaleDog {
    detectors: Vec<DogDetector>,
    depths_m: Vec<f32>,
}

impl MultiScaleDog {
    /// Detectors for every plane of `bank`.
    pub fn new(bank: &BankView<'_>, params: &DogParams) -> Result<Self> {
        params.validate()?;
        let camera = bank.camera();
        let detectors = bank
            .depths_m()
            .iter()
            .enumerate()
            .map(|(plane, &z)| {
                DogDetector::calibrated(bank, camera.blur_diameter_px(z), &[(plane, 1.0)], params)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            detectors,
            depths_m: bank.depths_m().iter().map(|&z| z as f32).collect(),
        })
    }

    /// Depth (the chosen plane's) and confidence (1 − d_best / d_second, with d the
    /// |log ratio| above) per pixel of a frame of the bank's size.
    pub fn estimate_into(
        &self,
        image: ndarray::ArrayView2<'_, f32>,
        depth_m: ArrayViewMut2<'_, f32>,
        confidence: ArrayViewMut2<'_, f32>,
        ws: &mut Workspace,
    ) -> Result<()> {
        let first = &self.detectors[0];
        let src = first.frame(&image)?;
        self.estimate_unchecked(src, depth_m, confidence, ws)
    }

    pub(crate) fn estimate_unchecked(
        &self,
        src: &[f32],
        mut depth_m: ArrayViewMut2<'_, f32>,
        mut confidence: ArrayViewMut2<'_, f32>,
        ws: &mut Workspace,
    ) -> Result<()> {
        let dim = self.detectors[0].size;
        let depth = output_slice(&mut depth_m, dim)?;
        let confidence = output_slice(&mut confidence, dim)?;
        let mut score = std::mem::take(&mut ws.score);
        score.resize(dim.0 * dim.1, 0.0);
        // Stream over the planes keeping the best and second-best distance per pixel, so
        // that memory does not grow with the number of planes.
        let mut best = std::mem::take(&mut ws.best);
        best.clear();
        best.resize(dim.0 * dim.1, f32::INFINITY);
        confidence.fill(f32::INFINITY);
        // Every detector has the same window (it depends on the dot pitch alone), so the
        // light under it is computed once for all planes.
        self.detectors[0].light_unchecked(src, ws);
        for (detector, &z) in self.detectors.iter().zip(&self.depths_m) {
            detector.score_in_light(src, &mut score, ws);
            let log_t = detector.threshold.ln();
            for (((&s, b), second), d_out) in score
                .iter()
                .zip(best.iter_mut())
                .zip(confidence.iter_mut())
                .zip(depth.iter_mut())
            {
                let d = (s.max(f32::MIN_POSITIVE).ln() - log_t).abs();
                if d < *b {
                    *second = *b;
                    *b = d;
                    *d_out = z;
                } else if d < *second {
                    *second = d;
                }
            }
        }
        for (c, &b) in confidence.iter_mut().zip(best.iter()) {
            // `c` holds the second-best distance until here.
            *c = if c.is_finite() && *c > 0.0 {
                1.0 - b / *c
            } else {
                0.0
            };
        }
        ws.score = score;
        ws.best = best;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use ndarray::Array2;

    use super::*;

    #[test]
    fn scales_put_the_half_maximum_at_the_blur_diameter() {
        let scales = DogScales::for_blur_diameter(11.774_1, 2.0).expect("valid");
        // σ_l = 11.7741 / 2.35482 = 5.0000 px; σ_s = 2.5 px.
        assert!((scales.sigma_large_px - 5.0).abs() < 1e-4);
        assert!((scales.sigma_small_px - 2.5).abs() < 1e-4);
        assert!(DogScales::for_blur_diameter(1.0, 1.6).is_err());
        assert!(DogScales::for_blur_diameter(f64::NAN, 1.6).is_err());
    }

    #[test]
    fn dog_needs_ordered_scales() {
        let swapped = DogScales {
            sigma_small_px: 3.0,
            sigma_large_px: 2.0,
        };
        let err = Dog::new(swapped).expect_err("σ_s > σ_l");
        assert!(err.to_string().contains("sigma_small_px"), "{err}");
        let bad = DogScales {
            sigma_small_px: -1.0,
            sigma_large_px: 2.0,
        };
        assert!(Dog::new(bad).is_err());
    }

    #[test]
    fn dog_of_a_point_is_the_difference_of_the_two_gaussians() {
        // A unit impulse in the middle: the response is g_s(y)g_s(x) − g_l(y)g_l(x),
        // with the taps as the kernels define them (no border reaches the centre).
        let scales = DogScales {
            sigma_small_px: 1.0,
            sigma_large_px: 2.0,
        };
        let dog = Dog::new(scales).expect("valid");
        let mut image = Array2::<f32>::zeros((31, 31));
        image[(15, 15)] = 1.0;
        let mut out = Array2::zeros((31, 31));
        dog.apply_into(image.view(), out.view_mut(), &mut Workspace::default())
            .expect("dog");
        let gauss = |sigma: f64, d: i32| {
            let r = (3.0 * sigma).ceil() as i32;
            if d.abs() > r {
                return 0.0;
            }
            let sum: f64 = (-r..=r)
                .map(|i| (-f64::from(i * i) / (2.0 * sigma * sigma)).exp())
                .sum();
            (-f64::from(d * d) / (2.0 * sigma * sigma)).exp() / sum
        };
        for ((y, x), &v) in out.indexed_iter() {
            let (dy, dx) = (y as i32 - 15, x as i32 - 15);
            let expected = gauss(1.0, dy) * gauss(1.0, dx) - gauss(2.0, dy) * gauss(2.0, dx);
            assert!((f64::from(v) - expected).abs() < 1e-6, "({y},{x})");
        }
    }

    #[test]
    fn median_and_sigma_of_known_values() {
        let mut values = vec![5.0, 1.0, 3.0, 2.0, 4.0];
        let (median, sigma) = median_and_sigma(&mut values);
        assert_eq!(median, 3.0);
        // |v − 3| = 2, 2, 0, 1, 1 → MAD 1.
        assert!((sigma - MAD_TO_SIGMA).abs() < 1e-12);
    }
}
