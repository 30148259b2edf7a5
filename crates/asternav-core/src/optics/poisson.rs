//! An exact Poisson sampler whose set-up per mean is a few float operations, for drawing one
//! variate per pixel, each pixel with its own mean (see [`super::noise`]).
//!
//! `rand_distr::Poisson` prepares a distribution object per mean, which is cheap to sample
//! but dear to build; a sensor exposure builds one per pixel and uses it once. This module
//! draws from Poisson(λ) directly instead, with two exact methods:
//!
//! * λ < [`PTRS_MIN_LAMBDA`]: inversion by sequential search. One uniform `u` is compared
//!   with the running CDF, P(0) = e^(−λ), P(k) = P(k − 1)·λ/k, until the CDF passes it.
//!   Its cost is one `exp` plus about λ + 1 multiply-adds.
//! * λ ≥ [`PTRS_MIN_LAMBDA`]: Hörmann's transformed rejection with squeeze, "PTRS"
//!   (W. Hörmann, "The transformed rejection method for generating Poisson random
//!   variables", Insurance: Mathematics and Economics 12 (1993) 39–45). A pair of uniforms
//!   (U, V) is mapped through the inverse of a simple hat function, a "transformed"
//!   uniform k = ⌊(2a/(½−|U|) + b)·U + λ + 0.43⌋, whose constants a, b, α and v_r depend
//!   on √λ only. A cheap squeeze (½−|U| ≥ 0.07 and V ≤ v_r) accepts most pairs with no
//!   transcendental function; the rest are accepted when log(V·α/(a/(½−|U|)² + b)) is at
//!   most the log-PMF of k, and rejected otherwise. Hörmann gives the constants for
//!   λ ≥ 10, where the hat dominates the PMF, so the result is exact. On the synthetic
//!   images (λ mostly 10³–10⁵ electrons) the squeeze takes about 79 % of pairs, one in five
//!   goes to the full test, and a variate costs about 1.13 pairs.
//!
//! The log-PMF for the rejection test is written as k·ln(1 + δ/k) − δ + (k ln k − k − ln k!)
//! with δ = λ − k, the last term from Stirling's series (to the k⁻⁷ term, error < 1e-12)
//! for k ≥ 10 and from a table below, so it loses no precision by cancellation even when λ
//! is in the millions, as the electron counts of a binned pixel are.

use rand::Rng;

/// The mean at and above which [`Poisson::sample`] uses PTRS rather than inversion (the
/// smallest λ for which Hörmann's constants are valid).
const PTRS_MIN_LAMBDA: f64 = 10.0;

/// The last k that inversion returns. For λ < 10, P(X > 64) < 1e-28, far below the 2⁻⁵³
/// resolution of the uniform, so stopping here changes nothing but guards against the
/// running CDF stalling just below 1 in rounding.
const INVERSION_MAX_K: usize = 64;

/// 1/k for k = 0..=[`INVERSION_MAX_K`] (entry 0 unused).
const RECIPROCALS: [f64; INVERSION_MAX_K + 1] = {
    let mut table = [0.0; INVERSION_MAX_K + 1];
    let mut k = 1;
    while k <= INVERSION_MAX_K {
        table[k] = 1.0 / k as f64;
        k += 1;
    }
    table
};

/// k·ln k − k − ln k! for k = 0..10 (entry 0 unused), to double precision.
const SMALL_K_CORRECTION: [f64; 10] = [
    0.0,
    -1.0,
    -1.306_852_819_440_054_6,
    -1.495_922_603_223_725_8,
    -1.632_876_385_868_383_2,
    -1.740_302_180_611_544_2,
    -1.828_694_396_641_771,
    -1.903_790_317_678_221_2,
    -1.969_070_569_306_562_9,
    -2.026_806_284_055_495_2,
];

/// 1.5·2⁵². For |x| < 2⁵¹, (x + M) − M is x rounded to the nearest integer (ties to even),
/// in two additions rather than a libm call (x86-64's baseline has no rounding instruction)
/// or a saturating float-to-integer conversion.
pub(super) const ROUNDING_MAGIC: f64 = 6_755_399_441_055_744.0;

/// 2⁵¹: the magnitude up to which [`ROUNDING_MAGIC`] works.
pub(super) const ROUNDING_LIMIT: f64 = 2_251_799_813_685_248.0;

/// One draw from Poisson(`lambda`), as an integer-valued f64: [`Poisson::new`] then
/// [`Poisson::sample`].
#[cfg(test)]
fn sample(lambda: f64, rng: &mut impl Rng) -> f64 {
    Poisson::new(lambda).sample(rng)
}

/// Poisson(λ) with the constants of PTRS worked out. Building one is a square root, a
/// division and a few multiply-adds with no branch, so a caller drawing many variates of
/// different means can build a run of them first (the loop vectorises) and keep that
/// latency off the path of the sampler's accept/reject branches.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Poisson {
    /// The mean λ.
    lambda: f64,
    /// Hörmann's b = 0.931 + 2.53 √λ: the hat's scale, about 2.5 standard deviations.
    b: f64,
    /// Hörmann's a = −0.059 + 0.02483 b: the weight of the hat's 1/u² tails.
    a: f64,
    /// Hörmann's v_r = 0.9277 − 3.6224/(b − 2): the height of the squeeze rectangle.
    v_r: f64,
}

impl Poisson {
    /// The mean λ.
    #[inline]
    pub(super) fn mean(&self) -> f64 {
        self.lambda
    }

    /// The constants for mean `lambda` (any value: those of λ < 10, NaN or ∞ go unused).
    #[inline]
    pub(super) fn new(lambda: f64) -> Self {
        let b = 0.931 + 2.53 * lambda.sqrt();
        Self {
            lambda,
            b,
            a: -0.059 + 0.02483 * b,
            v_r: 0.9277 - 3.6224 / (b - 2.0),
        }
    }

    /// One draw, as an integer-valued f64. λ ≤ 0 (or NaN) gives 0 and +∞ gives +∞.
    /// Deterministic: the same `rng` state gives the same value.
    #[inline]
    pub(super) fn sample(&self, rng: &mut impl Rng) -> f64 {
        let lambda = self.lambda;
        if lambda >= PTRS_MIN_LAMBDA {
            if lambda.is_finite() {
                self.ptrs(rng)
            } else {
                lambda
            }
        } else if lambda > 0.0 {
            inversion(lambda, rng)
        } else {
            0.0
        }
    }

    /// Hörmann's PTRS, for λ ≥ [`PTRS_MIN_LAMBDA`] (finite). The squeeze is inlined into
    /// the caller's loop; the rest, about one pair in five, is [`Poisson::ptrs_test`].
    #[inline(always)]
    fn ptrs(&self, rng: &mut impl Rng) -> f64 {
        loop {
            let u = rng.random::<f64>() - 0.5;
            let v: f64 = rng.random();
            let us = 0.5 - u.abs();
            // The squeeze: accept without evaluating the PMF. It depends on (u, v) and v_r
            // only, so the branch resolves early. Inside it |u| ≤ 0.43, where y ≥ 0 for
            // every λ ≥ 10 (y ≥ λ + 0.43 − 0.43·(2a/0.07 + b) = λ − 0.735 b + 1.155 > 0).
            if us >= 0.07 && v <= self.v_r {
                return floor_non_negative(self.transform(u, us));
            }
            if let Some(k) = self.ptrs_test(u, v, us) {
                return k;
            }
        }
    }

    /// The hat's inverse: y = (2a/us + b)·u + λ + 0.43, with k = ⌊y⌋.
    #[inline(always)]
    fn transform(&self, u: f64, us: f64) -> f64 {
        (2.0 * self.a / us + self.b) * u + self.lambda + 0.43
    }

    /// PTRS outside the squeeze: the k that the pair (u, v) gives if it is accepted.
    #[inline(never)]
    fn ptrs_test(&self, u: f64, v: f64, us: f64) -> Option<f64> {
        if us < 0.013 && v > us {
            return None;
        }
        let y = self.transform(u, us);
        // k < 0 has probability 0; this also rejects us = 0, where y = −∞.
        if y < 0.0 {
            return None;
        }
        let k = floor_non_negative(y);
        // Accept if log(V·α/(a/us² + b)) ≤ ln P(k), with ln P(k) = body − ln(scale).
        let Self { lambda, b, a, .. } = *self;
        let alpha = 1.1239 + 1.1328 / (b - 3.4);
        let (body, scale) = ln_pmf_parts(k, lambda);
        let us2 = us * us;
        ((v * alpha * scale * us2 / (a + b * us2)).ln() <= body).then_some(k)
    }
}

/// Inversion by sequential search from k = 0, for 0 < λ < [`PTRS_MIN_LAMBDA`].
#[cold]
fn inversion(lambda: f64, rng: &mut impl Rng) -> f64 {
    let u: f64 = rng.random();
    let mut p = (-lambda).exp();
    let mut cdf = p;
    let mut k = 0;
    while u >= cdf && k < INVERSION_MAX_K {
        k += 1;
        p *= lambda * RECIPROCALS[k];
        cdf += p;
    }
    k as f64
}

/// ⌊y⌋ for y ≥ 0 without a libm call.
#[inline(always)]
fn floor_non_negative(y: f64) -> f64 {
    if y < ROUNDING_LIMIT {
        let nearest = (y + ROUNDING_MAGIC) - ROUNDING_MAGIC;
        nearest - f64::from(u8::from(nearest > y))
    } else {
        y.floor()
    }
}

/// ln P(X = k) for X ~ Poisson(λ), k a non-negative integer, split as (body, scale) with
/// ln P(k) = body − ln(scale), so that the rejection test needs one logarithm besides the
/// `ln_1p` here.
///
/// With δ = λ − k, −λ + k ln λ − ln k! = k·ln(1 + δ/k) − δ + (k ln k − k − ln k!). The last
/// term is tabulated for k < 10; above, Stirling's series gives it as −½ ln(2πk) − S(k),
/// S(k) = 1/(12k) − 1/(360k³) + 1/(1260k⁵) − 1/(1680k⁷) + … (truncation error < 1e-12), and
/// the ½ ln(2πk) goes into `scale` = √(2πk).
fn ln_pmf_parts(k: f64, lambda: f64) -> (f64, f64) {
    if k < 1.0 {
        return (-lambda, 1.0);
    }
    let delta = lambda - k;
    let r = 1.0 / k;
    let body = k * (delta * r).ln_1p() - delta;
    if k < 10.0 {
        (body + SMALL_K_CORRECTION[k as usize], 1.0)
    } else {
        let r2 = r * r;
        let stirling = r * (1.0 / 12.0 - r2 * (1.0 / 360.0 - r2 * (1.0 / 1260.0 - r2 / 1680.0)));
        (body - stirling, (std::f64::consts::TAU * k).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// ln k! for k = 0..=`max` by summing logarithms (with Neumaier's compensation):
    /// independent of the Stirling series under test.
    fn ln_factorials(max: u64) -> Vec<f64> {
        let mut table = Vec::with_capacity(max as usize + 1);
        let (mut sum, mut carry) = (0.0f64, 0.0f64);
        table.push(0.0);
        for i in 1..=max {
            let term = (i as f64).ln();
            let t = sum + term;
            carry += if sum.abs() >= term.abs() {
                (sum - t) + term
            } else {
                (term - t) + sum
            };
            sum = t;
            table.push(sum + carry);
        }
        table
    }

    /// ln P(X = k) from a table of [`ln_factorials`].
    fn exact_ln_pmf(k: u64, lambda: f64, ln_fact: &[f64]) -> f64 {
        -lambda + k as f64 * lambda.ln() - ln_fact[k as usize]
    }

    const LAMBDAS: [f64; 10] = [0.1, 1.0, 3.0, 9.9, 10.0, 10.5, 30.0, 1000.0, 1e5, 1e9];

    #[test]
    fn mean_and_variance_match_lambda_in_both_regimes() {
        let n = 200_000usize;
        for (i, &lambda) in LAMBDAS.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + i as u64);
            let draws: Vec<f64> = (0..n).map(|_| sample(lambda, &mut rng)).collect();
            assert!(draws.iter().all(|&x| x >= 0.0 && x.fract() == 0.0));
            let mean = draws.iter().sum::<f64>() / n as f64;
            let var = draws.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            // Standard errors: √(λ/n) for the mean, √((λ + 2λ²)/n) for the variance
            // (fourth central moment λ + 3λ²). Allow five of them.
            let se_mean = (lambda / n as f64).sqrt();
            let se_var = ((lambda + 2.0 * lambda * lambda) / n as f64).sqrt();
            assert!(
                (mean - lambda).abs() < 5.0 * se_mean,
                "λ = {lambda}: mean {mean}"
            );
            assert!(
                (var - lambda).abs() < 5.0 * se_var,
                "λ = {lambda}: variance {var}"
            );
        }
    }

    /// Upper 1e-4 quantile of χ²(df), by the Wilson–Hilferty approximation.
    fn chi_square_critical(df: f64) -> f64 {
        let z = 3.719;
        let h = 2.0 / (9.0 * df);
        df * (1.0 - h + z * h.sqrt()).powi(3)
    }

    #[test]
    fn histogram_matches_the_exact_pmf() {
        let n = 1_000_000u64;
        for (i, &lambda) in [0.1f64, 3.0, 9.9, 10.0, 13.7, 30.0, 1000.0]
            .iter()
            .enumerate()
        {
            let mut rng = ChaCha8Rng::seed_from_u64(200 + i as u64);
            let top = (lambda + 12.0 * lambda.sqrt() + 20.0) as u64;
            let mut counts = vec![0u64; top as usize + 1];
            for _ in 0..n {
                let k = sample(lambda, &mut rng) as u64;
                counts[k.min(top) as usize] += 1;
            }
            let ln_fact = ln_factorials(top);
            let probs: Vec<f64> = (0..=top)
                .map(|k| exact_ln_pmf(k, lambda, &ln_fact).exp())
                .collect();
            // Pool cells from each end until each holds an expected count of at least 5.
            let mut cells: Vec<(f64, f64)> = Vec::new();
            let (mut expected, mut observed) = (0.0, 0.0);
            let mut tail = 1.0;
            for k in 0..=top as usize {
                let p = if k == top as usize { tail } else { probs[k] };
                tail -= probs[k];
                expected += p * n as f64;
                observed += counts[k] as f64;
                if expected >= 5.0 && tail * n as f64 >= 5.0 || k == top as usize {
                    cells.push((observed, expected));
                    (expected, observed) = (0.0, 0.0);
                }
            }
            if let Some(&(o, e)) = cells.last()
                && e < 5.0
                && cells.len() > 1
            {
                cells.pop();
                if let Some(last) = cells.last_mut() {
                    last.0 += o;
                    last.1 += e;
                }
            }
            let chi2: f64 = cells.iter().map(|(o, e)| (o - e).powi(2) / e).sum();
            let df = (cells.len() - 1) as f64;
            assert!(df >= 1.0, "λ = {lambda}: too few cells");
            assert!(
                chi2 < chi_square_critical(df),
                "λ = {lambda}: χ² = {chi2:.1} on {df} degrees of freedom"
            );
        }
    }

    #[test]
    fn log_pmf_matches_the_log_sum() {
        for lambda in [0.5f64, 3.0, 10.0, 12.5, 100.0, 1e4, 1e6] {
            let centre = lambda as u64;
            let spread = (6.0 * lambda.sqrt()) as u64;
            let ln_fact = ln_factorials(centre + spread);
            for k in centre.saturating_sub(spread)..=centre + spread {
                let exact = exact_ln_pmf(k, lambda, &ln_fact);
                let (body, scale) = ln_pmf_parts(k as f64, lambda);
                let fast = body - scale.ln();
                // The reference subtracts terms of size λ + k ln λ, each rounded to ~1e-16
                // of itself; the series itself is good to 1e-12.
                let tolerance = 1e-11 + 1e-15 * (lambda + k as f64 * lambda.ln());
                assert!(
                    (fast - exact).abs() < tolerance,
                    "λ = {lambda}, k = {k}: {fast} vs {exact}"
                );
            }
        }
    }

    #[test]
    fn edge_cases_and_determinism() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(sample(0.0, &mut rng), 0.0);
        assert_eq!(sample(-3.0, &mut rng), 0.0);
        assert_eq!(sample(f64::NAN, &mut rng), 0.0);
        assert_eq!(sample(f64::INFINITY, &mut rng), f64::INFINITY);
        assert!(sample(1e15, &mut rng) > 0.0);
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            LAMBDAS.map(|lambda| sample(lambda, &mut rng))
        };
        assert_eq!(draw(5), draw(5));
        assert_ne!(draw(5), draw(6));
    }

    #[test]
    fn floor_without_libm() {
        for y in [
            0.0,
            0.3,
            0.5,
            1.0,
            1.5,
            1.999_999_999,
            2.5,
            12345.5,
            0.499_999_999_999_999_94,
            2_251_799_813_685_247.5,
            2_251_799_813_685_248.5,
            4.5e15,
            1e18,
            1e300,
        ] {
            assert_eq!(floor_non_negative(y), y.floor(), "{y}");
        }
    }
}
