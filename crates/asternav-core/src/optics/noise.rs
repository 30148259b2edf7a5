//! Sensor noise and the raw-to-linear conversion of frames.
//!
//! A working pixel gathers B full-resolution pixels (B = [`Sensor::binning_area`]). Its
//! expected signal is `linear` = (DN − black) / (white − black) averaged over them. One
//! exposure draws shot noise (Poisson on the B·e electrons), read noise (Gaussian, σ_r √B),
//! clips at full well, adds the black level and quantises the *sum* of the B raw values,
//! as binning in software does, then converts back to linear.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use super::camera::Sensor;
use super::poisson::{Poisson, ROUNDING_LIMIT, ROUNDING_MAGIC};

impl Sensor {
    /// Linear intensity of a raw value: (DN − black) / (white − black). This is the
    /// documented conversion from camera frames to the network's input.
    pub fn linear_from_dn(&self, dn: f64) -> f64 {
        let black = self.readout.black_level_dn;
        (dn - black) / (self.white_level_dn() - black)
    }

    /// Mean electrons per full-resolution pixel that give `linear`.
    pub fn electrons_from_linear(&self, linear: f64) -> f64 {
        let black = self.readout.black_level_dn;
        linear * (self.white_level_dn() - black) / self.readout.gain_dn_per_e
    }

    /// Linear value of `electrons` per full-resolution pixel, without noise or quantisation
    /// but with saturation.
    pub fn expected_linear(&self, electrons: f64) -> f64 {
        let clipped = electrons.min(self.readout.full_well_e);
        let dn = (self.readout.black_level_dn + self.readout.gain_dn_per_e * clipped)
            .min(self.white_level_dn());
        self.linear_from_dn(dn)
    }

    /// Replaces each expected linear value by one noisy, quantised exposure of it.
    ///
    /// Below [`GAUSSIAN_SHOT_ABOVE_E`] electrons per working pixel, shot noise is drawn
    /// exactly (see the private `optics::poisson` module: inversion below 10 electrons,
    /// Hörmann's PTRS above) and read noise from the ziggurat standard normal, scaled.
    /// Above it, shot and read noise are one normal draw of variance λ + σ_r²: there the
    /// skewness of their sum is at most 1/√λ · λ^1.5/(λ + σ_r²)^1.5 < 0.03, and most pixels
    /// of a synthetic frame are there, so this halves the cost of a frame. The same `rng`
    /// state gives the same frame.
    pub fn expose(&self, linear: &mut [f32], rng: &mut impl Rng) {
        let bins = self.binning_area();
        let readout = &self.readout;
        let black = readout.black_level_dn;
        let white = self.white_level_dn();
        let gain = readout.gain_dn_per_e;
        // Everything below is in binned units (sums over the B pixels): electrons of the
        // working pixel per unit linear, read noise σ_r √B, full well B·FW, and the raw sum.
        let electrons_per_linear = (white - black) / gain * bins;
        let read_sigma = readout.read_noise_e * bins.sqrt();
        let read_sigma = (read_sigma.is_finite() && read_sigma > 0.0).then_some(read_sigma);
        let read_variance = read_sigma.map_or(0.0, |sigma| sigma * sigma);
        let full_well = readout.full_well_e * bins;
        let black_sum = black * bins;
        let white_sum = white * bins;
        let linear_per_dn_sum = 1.0 / ((white - black) * bins);
        let mut shot_noise = [Poisson::default(); CHUNK];
        for chunk in linear.chunks_mut(CHUNK) {
            // The sampler's constants for a run of pixels first: this loop has no branch
            // and vectorises, and keeps the square root and division off the path of the
            // sampler's accept/reject branches (which halved the time of this loop).
            for (poisson, value) in shot_noise.iter_mut().zip(chunk.iter()) {
                // `max` also sends NaN to 0.
                *poisson = Poisson::new((f64::from(*value) * electrons_per_linear).max(0.0));
            }
            for (value, poisson) in chunk.iter_mut().zip(&shot_noise) {
                let mean = poisson.mean();
                // Infinite means take the sampler's path, which saturates them.
                let electrons = if mean > GAUSSIAN_SHOT_ABOVE_E && mean.is_finite() {
                    let n: f64 = StandardNormal.sample(rng);
                    mean + (mean + read_variance).sqrt() * n
                } else {
                    let shot = poisson.sample(rng);
                    shot + read_sigma.map_or(0.0, |sigma| {
                        let n: f64 = StandardNormal.sample(rng);
                        sigma * n
                    })
                };
                let summed_dn = round_half_away(black_sum + gain * electrons.min(full_well))
                    .clamp(0.0, white_sum);
                *value = ((summed_dn - black_sum) * linear_per_dn_sum) as f32;
            }
        }
    }
}

/// Mean electrons per working pixel above which shot plus read noise is drawn as one
/// normal variate (see [`Sensor::expose`]).
pub const GAUSSIAN_SHOT_ABOVE_E: f64 = 1000.0;

/// Pixels whose shot-noise constants [`Sensor::expose`] works out ahead of sampling.
const CHUNK: usize = 64;

/// `x.round()` (half away from zero) without the libm call that x86-64's baseline
/// instruction set needs for it.
#[inline(always)]
fn round_half_away(x: f64) -> f64 {
    if x.abs() < ROUNDING_LIMIT {
        // Nearest with ties to even, then ties that went towards zero moved away from it
        // (x − nearest is exact here).
        let nearest = (x + ROUNDING_MAGIC) - ROUNDING_MAGIC;
        let fraction = x - nearest;
        nearest + f64::from(u8::from(fraction == 0.5 && x > 0.0))
            - f64::from(u8::from(fraction == -0.5 && x < 0.0))
    } else {
        x.round()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn noise_statistics_follow_photon_transfer() {
        let sensor = Sensor::default();
        let bins = sensor.binning_area();
        let electrons = 200.0;
        let linear = sensor.expected_linear(electrons) as f32;
        let mut samples = vec![linear; 20_000];
        sensor.expose(&mut samples, &mut ChaCha8Rng::seed_from_u64(7));
        let mean_e: f64 = samples
            .iter()
            .map(|&v| sensor.electrons_from_linear(f64::from(v)))
            .sum::<f64>()
            / samples.len() as f64;
        let var_e: f64 = samples
            .iter()
            .map(|&v| (sensor.electrons_from_linear(f64::from(v)) - mean_e).powi(2))
            .sum::<f64>()
            / samples.len() as f64;
        // Per full-resolution pixel mean: Var = (e + σ_r²)/B, plus quantisation 1/(12 g² B²).
        let expected_var = (electrons + 9.0) / bins;
        assert!((mean_e - electrons).abs() < 0.05, "mean {mean_e}");
        assert!(
            (var_e / expected_var - 1.0).abs() < 0.05,
            "var {var_e} vs {expected_var}"
        );
    }

    #[test]
    fn saturation_and_black_level() {
        let sensor = Sensor::default();
        assert_eq!(sensor.expected_linear(0.0), 0.0);
        assert_eq!(sensor.expected_linear(1e9), 1.0);
        assert!((sensor.linear_from_dn(256.0)).abs() < 1e-12);
        assert!((sensor.linear_from_dn(4095.0) - 1.0).abs() < 1e-12);
    }

    /// Mean and variance of the electrons per full-resolution pixel that `expose` gives
    /// for `electrons` of signal, over `n` pixels.
    fn exposure_moments(sensor: &Sensor, electrons: f64, n: usize, seed: u64) -> (f64, f64) {
        let linear = sensor.expected_linear(electrons) as f32;
        let mut samples = vec![linear; n];
        sensor.expose(&mut samples, &mut ChaCha8Rng::seed_from_u64(seed));
        let values: Vec<f64> = samples
            .iter()
            .map(|&v| sensor.electrons_from_linear(f64::from(v)))
            .collect();
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        (mean, var)
    }

    #[test]
    fn photon_transfer_holds_from_the_inversion_to_the_rejection_regime() {
        let sensor = Sensor::default();
        let bins = sensor.binning_area();
        let n = 40_000;
        let quantisation = 1.0 / (12.0 * (sensor.readout.gain_dn_per_e * bins).powi(2));
        // Binned means of about 1, 9, 11, 1100 and 5.6e5 electrons: both sampler regimes
        // and the boundary between them.
        for (i, per_pixel) in [0.01, 0.08, 0.1, 10.0, 5000.0].into_iter().enumerate() {
            let (mean, var) = exposure_moments(&sensor, per_pixel, n, 30 + i as u64);
            let expected_var = (per_pixel + 9.0) / bins + quantisation;
            let se_mean = (expected_var / n as f64).sqrt();
            assert!(
                (mean - per_pixel).abs() < 5.0 * se_mean,
                "{per_pixel} e: mean {mean}"
            );
            assert!(
                (var / expected_var - 1.0).abs() < 5.0 * (2.0 / n as f64).sqrt(),
                "{per_pixel} e: var {var} vs {expected_var}"
            );
        }
    }

    #[test]
    fn exposure_saturates_clips_and_repeats() {
        let sensor = Sensor::default();
        let mut frame = vec![2.0f32, 1.5, f32::INFINITY, 1e9];
        sensor.expose(&mut frame, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(frame, vec![1.0; 4]);

        let floor = sensor.linear_from_dn(0.0);
        let mut dark = vec![0.0f32, -1.0, f32::NAN, f32::NEG_INFINITY];
        sensor.expose(&mut dark, &mut ChaCha8Rng::seed_from_u64(3));
        for v in dark {
            // Read noise only: a few σ_r √B of 31.7 e⁻ about zero, never below the floor.
            assert!(f64::from(v) >= floor && v.abs() < 0.01, "{v}");
        }

        let ramp: Vec<f32> = (0..5000).map(|i| i as f32 / 4000.0).collect();
        let expose = |seed| {
            let mut frame = ramp.clone();
            sensor.expose(&mut frame, &mut ChaCha8Rng::seed_from_u64(seed));
            frame
        };
        assert_eq!(expose(9), expose(9));
        assert_ne!(expose(9), expose(10));
        assert!(expose(9).iter().all(|v| (-0.01..=1.0).contains(v)));
    }

    #[test]
    fn rounding_matches_std() {
        for x in [
            0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            3.5,
            -3.5,
            0.7,
            -0.7,
            1e6 + 0.5,
            -1e6 - 0.5,
            2_251_799_813_685_247.5,
            -2_251_799_813_685_247.5,
            2_251_799_813_685_248.5,
            0.499_999_999_999_999_94,
            -0.499_999_999_999_999_94,
            12_345.678,
            -12_345.678,
            4_503_599_627_370_495.5,
            4.6e15,
            1e300,
            -1e300,
        ] {
            assert_eq!(round_half_away(x), x.round(), "{x}");
        }
        assert!(round_half_away(f64::NAN).is_nan());
    }
}
