//! Phase correlation of two equally sized patches (rustfft), regularised for the weak,
//! blurred spectra of defocused dots.
//!
//! Classic phase correlation whitens the cross-power spectrum C = A·B̄ to C / |C| and
//! reads the shift off the peak of its inverse transform. Blurred dots leave little
//! energy at high frequencies, where whitening would hand the noise the same weight as
//! the signal, so each frequency is instead divided by |C| + λ, with λ a multiple
//! ([`REGULARISATION`]) of the mean |C|. Frequencies well above λ keep unit weight and
//! weak ones fade out. The peak is normalised by the sum of the weights, so the score is
//! the weighted mean of cos(phase error) over the frequencies: 1 for a perfect match at
//! that shift, about 0 for unrelated patches, whatever the two patches' brightness.
//! Both patches lose their mean first, so the DC term carries no weight.

use std::sync::Arc;

use ndarray::ArrayView2;
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

use super::filter::image_slice;
use crate::error::{Error, Result};

/// λ / mean |C|. Chosen on the simulated bank: 1 to 3 match noisy crops best, and a
/// small λ (classic whitening) loses a fifth of the far-plane tiles at σ = 0.005 noise.
pub const REGULARISATION: f32 = 1.0;

/// The best shift between two patches and how well they match there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    /// `(rows, columns)` by which the second patch must move to line up with the first:
    /// a(y, x) ≈ b(y − dy, x − dx), circularly.
    pub shift_px: (isize, isize),
    /// Weighted mean cos(phase error) at that shift, −1..1.
    pub score: f32,
}

/// A spectrum and its magnitude per frequency, in the transposed (frequency-column-major)
/// order the forward transform leaves it in. Products of spectra do not care about the
/// order, and skipping the transpose back saves a third of a small transform's time.
#[derive(Debug, Clone)]
pub(crate) struct Spectrum {
    pub(crate) values: Vec<Complex32>,
    pub(crate) magnitude: Vec<f32>,
}

impl Spectrum {
    pub(crate) fn zeros(len: usize) -> Self {
        Self {
            values: vec![ZERO; len],
            magnitude: vec![0.0; len],
        }
    }
}

/// Plans and buffers of a 2-D FFT of one size.
#[derive(Clone)]
pub(crate) struct Fft2 {
    height: usize,
    width: usize,
    rows_forward: Arc<dyn Fft<f32>>,
    rows_inverse: Arc<dyn Fft<f32>>,
    columns_forward: Arc<dyn Fft<f32>>,
    columns_inverse: Arc<dyn Fft<f32>>,
    work: Vec<Complex32>,
    scratch: Vec<Complex32>,
}

impl Fft2 {
    fn new(height: usize, width: usize) -> Self {
        let mut planner = FftPlanner::new();
        let rows_forward = planner.plan_fft_forward(width);
        let rows_inverse = planner.plan_fft_inverse(width);
        let columns_forward = planner.plan_fft_forward(height);
        let columns_inverse = planner.plan_fft_inverse(height);
        let scratch_len = [
            &rows_forward,
            &rows_inverse,
            &columns_forward,
            &columns_inverse,
        ]
        .iter()
        .map(|f| f.get_inplace_scratch_len())
        .max()
        .unwrap_or(0);
        Self {
            height,
            width,
            rows_forward,
            rows_inverse,
            columns_forward,
            columns_inverse,
            work: vec![ZERO; height * width],
            scratch: vec![ZERO; scratch_len],
        }
    }

    /// The spectrum of the mean-free patch at (`row`, `col`) of a row-major image
    /// `width_px` wide, into `out` (transposed order). rustfft transforms contiguous runs,
    /// so the rows are transformed, transposed, and transformed again.
    #[inline(always)]
    pub(crate) fn spectrum_of(
        &mut self,
        src: &[f32],
        width_px: usize,
        (row, col): (usize, usize),
        out: &mut Spectrum,
    ) {
        let (h, w) = (self.height, self.width);
        let line = |y: usize| {
            let start = (row + y) * width_px + col;
            &src[start..start + w]
        };
        let sum: f64 = (0..h)
            .map(|y| line(y).iter().map(|&v| f64::from(v)).sum::<f64>())
            .sum();
        let mean = (sum / (h * w) as f64) as f32;
        for (y, work_line) in self.work.chunks_exact_mut(w).enumerate() {
            for (o, &v) in work_line.iter_mut().zip(line(y)) {
                *o = Complex32::new(v - mean, 0.0);
            }
        }
        self.rows_forward
            .process_with_scratch(&mut self.work, &mut self.scratch);
        transpose(&self.work, &mut out.values, (h, w));
        self.columns_forward
            .process_with_scratch(&mut out.values, &mut self.scratch);
        for (m, v) in out.magnitude.iter_mut().zip(&out.values) {
            *m = v.norm();
        }
    }

    /// The inverse transform of a spectrum in transposed order (`spectrum` is
    /// overwritten), unnormalised, at the rows of shifts −`max_dy` ..= `max_dy` only: `out`
    /// holds those 2·max_dy + 1 rows in that order. A template match looks a few pixels
    /// around zero shift, so the row transforms of every other row would be wasted.
    #[inline(always)]
    pub(crate) fn inverse_near_origin(
        &mut self,
        spectrum: &mut [Complex32],
        max_dy: usize,
        out: &mut [Complex32],
    ) {
        let (h, w) = (self.height, self.width);
        self.columns_inverse
            .process_with_scratch(spectrum, &mut self.scratch);
        let rows = 2 * max_dy + 1;
        for (row, line) in out[..rows * w].chunks_exact_mut(w).enumerate() {
            let y = (row as isize - max_dy as isize).rem_euclid(h as isize) as usize;
            for (kx, o) in line.iter_mut().enumerate() {
                *o = spectrum[kx * h + y];
            }
        }
        self.rows_inverse
            .process_with_scratch(&mut out[..rows * w], &mut self.scratch);
    }
}

/// `out` (cols × rows) = `data` (rows × cols) transposed.
#[inline(always)]
fn transpose(data: &[Complex32], out: &mut [Complex32], (rows, cols): (usize, usize)) {
    for (y, line) in data.chunks_exact(cols).enumerate() {
        for (x, &v) in line.iter().enumerate() {
            out[x * rows + y] = v;
        }
    }
}

const ZERO: Complex32 = Complex32::new(0.0, 0.0);

/// Where [`accumulate_cross_power`] puts its spectrum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Part {
    /// Added as is.
    Real,
    /// Added times i, to pack a second real correlation into the same inverse transform.
    Imaginary,
}

/// Adds the regularised cross-power spectrum C / (|C| + λ) of `a` and `b` onto `out`, as
/// `part`. Returns the sum of the weights |C| / (|C| + λ), 0 when either is empty.
/// |C| = |A|·|B| comes from the magnitudes kept with each spectrum, so no square root is
/// taken per pair.
#[inline(always)]
pub(crate) fn accumulate_cross_power(
    a: &Spectrum,
    b: &Spectrum,
    part: Part,
    out: &mut [Complex32],
) -> f32 {
    let product: f32 = a
        .magnitude
        .iter()
        .zip(&b.magnitude)
        .map(|(x, y)| x * y)
        .sum();
    let lambda = REGULARISATION * product / a.magnitude.len() as f32;
    if !(lambda.is_finite() && lambda > 0.0) {
        return 0.0;
    }
    let mut weight = 0.0;
    let terms = out
        .iter_mut()
        .zip(a.values.iter().zip(&a.magnitude))
        .zip(b.values.iter().zip(&b.magnitude));
    for ((o, (x, mx)), (y, my)) in terms {
        let magnitude = mx * my;
        let inverse = 1.0 / (magnitude + lambda);
        weight += magnitude * inverse;
        let cross = x * y.conj() * inverse;
        *o += match part {
            Part::Real => cross,
            Part::Imaginary => Complex32::new(-cross.im, cross.re),
        };
    }
    weight
}

/// The highest of `values` over the shifts within `max_shift` rows and columns of zero,
/// from the rows [`Fft2::inverse_near_origin`] leaves (`width` wide, shift −max_dy first).
#[inline(always)]
pub(crate) fn peak_within(
    width: usize,
    max_shift: (usize, usize),
    values: impl Fn(usize) -> f32,
) -> ((isize, isize), f32) {
    let mut best = ((0, 0), f32::NEG_INFINITY);
    let (my, mx) = (max_shift.0 as isize, max_shift.1 as isize);
    for dy in -my..=my {
        let row = (dy + my) as usize * width;
        for dx in -mx..=mx {
            let v = values(row + dx.rem_euclid(width as isize) as usize);
            if v > best.1 {
                best = ((dy, dx), v);
            }
        }
    }
    best
}

/// FFT plans and buffers for phase correlation at one patch size.
#[derive(Clone)]
pub struct PhaseCorrelator {
    pub(crate) fft: Fft2,
    pub(crate) spectrum: Spectrum,
    reference: Spectrum,
    pub(crate) surface: Vec<Complex32>,
    pub(crate) result: Vec<Complex32>,
    /// One score per template, for the template matcher.
    pub(crate) scores: Vec<f32>,
}

impl std::fmt::Debug for PhaseCorrelator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PhaseCorrelator")
            .field("size", &self.size())
            .finish_non_exhaustive()
    }
}

impl PhaseCorrelator {
    /// Plans for `height × width` patches (at least 2 × 2).
    pub fn new(height: usize, width: usize) -> Result<Self> {
        if height < 2 || width < 2 {
            return Err(Error::invalid(
                "patch",
                format!("phase correlation needs at least 2x2 pixels, got {width}x{height}"),
            ));
        }
        let area = height * width;
        Ok(Self {
            fft: Fft2::new(height, width),
            spectrum: Spectrum::zeros(area),
            reference: Spectrum::zeros(area),
            surface: vec![ZERO; area],
            result: vec![ZERO; area],
            scores: Vec::new(),
        })
    }

    /// Patch size `(rows, columns)`.
    pub fn size(&self) -> (usize, usize) {
        (self.fft.height, self.fft.width)
    }

    /// Phase correlation of two patches of this correlator's size. `max_shift_px` limits
    /// the search to shifts of at most that many pixels each way (`None`: every shift,
    /// each axis up to half the patch).
    pub fn correlate(
        &mut self,
        a: ArrayView2<'_, f32>,
        b: ArrayView2<'_, f32>,
        max_shift_px: Option<usize>,
    ) -> Result<Peak> {
        let size = self.size();
        let patch = |name: &'static str, view: &ArrayView2<'_, f32>| {
            if view.dim() == size {
                image_slice(name, view).map(<[f32]>::to_vec)
            } else {
                Err(Error::invalid(
                    name,
                    format!("patch is {:?}, the correlator's size {size:?}", view.dim()),
                ))
            }
        };
        let (a, b) = (patch("a", &a)?, patch("b", &b)?);
        let (h, w) = size;
        let half = ((h - 1) / 2, (w - 1) / 2);
        let max_shift = max_shift_px.map_or(half, |m| (m.min(half.0), m.min(half.1)));
        self.fft.spectrum_of(&a, w, (0, 0), &mut self.spectrum);
        self.fft.spectrum_of(&b, w, (0, 0), &mut self.reference);
        self.surface.fill(ZERO);
        let weight = accumulate_cross_power(
            &self.spectrum,
            &self.reference,
            Part::Real,
            &mut self.surface,
        );
        if !(weight.is_finite() && weight > 0.0) {
            return Ok(Peak {
                shift_px: (0, 0),
                score: 0.0,
            });
        }
        self.fft
            .inverse_near_origin(&mut self.surface, max_shift.0, &mut self.result);
        let result = &self.result;
        let (shift_px, peak) = peak_within(w, max_shift, |i| result[i].re);
        Ok(Peak {
            shift_px,
            score: peak / weight,
        })
    }
}

#[cfg(test)]
mod tests {
    use ndarray::Array2;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn dots(h: usize, w: usize, seed: u64) -> Array2<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut image = Array2::zeros((h, w));
        for _ in 0..(h * w / 40) {
            let (y, x) = (rng.random_range(0..h), rng.random_range(0..w));
            image[(y, x)] += rng.random_range(0.5..1.0f32);
        }
        image
    }

    fn rolled(image: &Array2<f32>, dy: isize, dx: isize) -> Array2<f32> {
        let (h, w) = image.dim();
        Array2::from_shape_fn((h, w), |(y, x)| {
            let sy = (y as isize - dy).rem_euclid(h as isize) as usize;
            let sx = (x as isize - dx).rem_euclid(w as isize) as usize;
            image[(sy, sx)]
        })
    }

    #[test]
    fn recovers_circular_shifts() {
        let b = dots(32, 48, 1);
        let mut correlator = PhaseCorrelator::new(32, 48).expect("plans");
        for (dy, dx) in [(0, 0), (3, -5), (-7, 11), (15, -23), (-12, 2)] {
            let a = rolled(&b, dy, dx);
            let peak = correlator
                .correlate(a.view(), b.view(), None)
                .expect("correlate");
            assert_eq!(peak.shift_px, (dy, dx));
            assert!(peak.score > 0.99, "{peak:?}");
        }
    }

    #[test]
    fn recovers_shifts_between_overlapping_crops_at_any_brightness() {
        let scene = dots(96, 96, 2);
        let mut correlator = PhaseCorrelator::new(40, 40).expect("plans");
        let b = scene.slice(ndarray::s![28..68, 28..68]).to_owned();
        for (dy, dx) in [(4, -3), (-6, 6), (9, 1)] {
            // Window a starts (dy, dx) earlier, so its content sits (dy, dx) further in.
            let (y0, x0) = ((28 - dy) as usize, (28 - dx) as usize);
            let a = scene
                .slice(ndarray::s![y0..y0 + 40, x0..x0 + 40])
                .mapv(|v| 0.3 * v);
            let peak = correlator
                .correlate(a.view(), b.view(), Some(12))
                .expect("correlate");
            assert_eq!(peak.shift_px, (dy, dx));
            assert!(peak.score > 0.3, "{peak:?}");
        }
    }

    #[test]
    fn unrelated_patches_score_low_and_flat_patches_zero() {
        let mut correlator = PhaseCorrelator::new(32, 32).expect("plans");
        let peak = correlator
            .correlate(dots(32, 32, 3).view(), dots(32, 32, 4).view(), Some(2))
            .expect("correlate");
        assert!(peak.score < 0.3, "{peak:?}");
        let flat = Array2::from_elem((32, 32), 0.5f32);
        let peak = correlator
            .correlate(flat.view(), dots(32, 32, 3).view(), None)
            .expect("correlate");
        assert_eq!(peak.score, 0.0);
    }

    #[test]
    fn bad_patches_are_errors() {
        let mut correlator = PhaseCorrelator::new(16, 16).expect("plans");
        let good = dots(16, 16, 5);
        assert!(
            correlator
                .correlate(dots(16, 17, 5).view(), good.view(), None)
                .is_err()
        );
        let mut nan = good.clone();
        nan[(2, 2)] = f32::NAN;
        assert!(correlator.correlate(good.view(), nan.view(), None).is_err());
        assert!(PhaseCorrelator::new(1, 16).is_err());
    }
}
