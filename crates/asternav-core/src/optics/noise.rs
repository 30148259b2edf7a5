//! Sensor noise and the raw-to-linear conversion of frames.
//!
//! A working pixel gathers B full-resolution pixels (B = [`Sensor::binning_area`]). Its
//! expected signal is `linear` = (DN − black) / (white − black) averaged over them. One
//! exposure draws shot noise (Poisson on the B·e electrons), read noise (Gaussian, σ_r √B),
//! clips at full well, adds the black level and quantises the *sum* of the B raw values,
//! as binning in software does, then converts back to linear.

use rand::Rng;
use rand_distr::{Distribution, Normal, Poisson};

use super::camera::Sensor;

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
    pub fn expose(&self, linear: &mut [f32], rng: &mut impl Rng) {
        let bins = self.binning_area();
        let readout = &self.readout;
        let read = Normal::new(0.0, readout.read_noise_e * bins.sqrt()).ok();
        let white = self.white_level_dn();
        for value in linear.iter_mut() {
            let electrons = self.electrons_from_linear(f64::from(*value)).max(0.0) * bins;
            let shot = if electrons > 0.0 {
                Poisson::new(electrons).map_or(electrons, |p| p.sample(rng))
            } else {
                0.0
            };
            let read_e = read.map_or(0.0, |n| n.sample(rng));
            let mean_e = ((shot + read_e) / bins).min(readout.full_well_e);
            let mean_dn = readout.black_level_dn + readout.gain_dn_per_e * mean_e;
            let summed_dn = (mean_dn * bins).round().clamp(0.0, white * bins);
            *value = self.linear_from_dn(summed_dn / bins) as f32;
        }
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
}
