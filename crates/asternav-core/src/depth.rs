//! The depth estimates the perception paths produce, so that the planner and the onboard
//! loop run on any of them: [`DepthEstimate`] (depth and confidence, the classical
//! detectors) and [`DepthMap`] (depth and its standard deviation, AsterNet).
//!
//! Convention: a depth of 0 or a non-finite depth means "no return" (invalid).

use ndarray::{Array2, ArrayView2};

use crate::{Error, Result};

/// Per-pixel metric depth with a confidence, at the frame's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthEstimate {
    /// Distance along the optical axis (camera z), metres.
    pub depth_m: Array2<f32>,
    /// How far to trust each depth, 0 (a guess) to 1 (sure); each producer documents how
    /// it arrives at it.
    pub confidence: Array2<f32>,
}

impl DepthEstimate {
    /// An estimate of `height × width` pixels, all at 0 m with confidence 0.
    pub fn zeros(height: usize, width: usize) -> Self {
        Self {
            depth_m: Array2::zeros((height, width)),
            confidence: Array2::zeros((height, width)),
        }
    }

    /// Marks in `mask` (of the estimate's size) the pixels nearer than `z_m`: the
    /// obstacles at a threshold depth Z_F.
    pub fn mark_nearer_than(&self, z_m: f32, mask: &mut Array2<bool>) {
        ndarray::Zip::from(mask)
            .and(&self.depth_m)
            .for_each(|m, &z| *m = z < z_m);
    }
}

/// Metric depth with its uncertainty, as AsterNet gives it (the onboard loop's perception
/// output).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Distance along the optical axis (camera z), metres; 0 or non-finite = no return.
    pub depth_m: Array2<f32>,
    /// One standard deviation of each depth, metres.
    pub sigma_m: Array2<f32>,
}

impl DepthMap {
    /// A map of `height × width` pixels, all invalid (depth 0) with sigma 0.
    pub fn zeros(height: usize, width: usize) -> Self {
        Self {
            depth_m: Array2::zeros((height, width)),
            sigma_m: Array2::zeros((height, width)),
        }
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.depth_m.nrows()
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.depth_m.ncols()
    }

    /// Fills the map in place from the network's two row-major output planes: depth in metres
    /// and ln(variance) in ln m², so sigma = exp(lv / 2). Allocates nothing, so the onboard
    /// loop can reuse one map per frame.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] naming the plane whose length is not `height × width`, or
    /// `sigma_m` when its shape differs from `depth_m`'s.
    pub fn set_from_network(&mut self, depth_m: &[f32], log_variance: &[f32]) -> Result<()> {
        let shape = self.depth_m.dim();
        if self.sigma_m.dim() != shape {
            return Err(Error::invalid(
                "sigma_m",
                format!(
                    "shape {:?} differs from depth_m's {shape:?}",
                    self.sigma_m.dim()
                ),
            ));
        }
        let depth = plane_view("depth_m", depth_m, shape)?;
        let log_variance = plane_view("log_variance", log_variance, shape)?;
        self.depth_m.assign(&depth);
        ndarray::Zip::from(&mut self.sigma_m)
            .and(&log_variance)
            .for_each(|sigma, &lv| *sigma = (0.5 * lv).exp());
        Ok(())
    }

    /// Fraction of pixels with a finite, positive depth: 0 for an "empty" map, which the
    /// onboard fail-safe treats as blind.
    pub fn valid_fraction(&self) -> f32 {
        let pixels = self.depth_m.len();
        if pixels == 0 {
            return 0.0;
        }
        let valid = self
            .depth_m
            .iter()
            .filter(|z| z.is_finite() && **z > 0.0)
            .count();
        valid as f32 / pixels as f32
    }

    /// Whether any depth or sigma is NaN or infinite (a broken network output, not "no
    /// return").
    pub fn has_non_finite(&self) -> bool {
        self.depth_m
            .iter()
            .chain(self.sigma_m.iter())
            .any(|v| !v.is_finite())
    }
}

fn plane_view<'a>(
    name: &'static str,
    plane: &'a [f32],
    (height, width): (usize, usize),
) -> Result<ArrayView2<'a, f32>> {
    let wrong_length = || {
        Error::invalid(
            name,
            format!(
                "has {} values, the map needs {height} × {width} = {}",
                plane.len(),
                height * width
            ),
        )
    };
    // from_shape accepts a longer slice, but extra values mean the caller's shape is wrong.
    if plane.len() != height * width {
        return Err(wrong_length());
    }
    ArrayView2::from_shape((height, width), plane).map_err(|_| wrong_length())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearer_than_is_strict() {
        let mut estimate = DepthEstimate::zeros(1, 3);
        estimate.depth_m = ndarray::array![[0.5, 1.0, 1.5]];
        let mut mask = Array2::from_elem((1, 3), true);
        estimate.mark_nearer_than(1.0, &mut mask);
        assert_eq!(mask, ndarray::array![[true, false, false]]);
    }

    #[test]
    fn network_planes_fill_depth_and_sigma() {
        let mut map = DepthMap::zeros(1, 3);
        // ln(0.04) = -3.2189: sigma 0.2 m; ln(1) = 0: sigma 1 m; ln(0.0001): sigma 0.01 m.
        map.set_from_network(&[0.5, 1.0, 2.0], &[0.04f32.ln(), 0.0, 1e-4f32.ln()])
            .unwrap();
        assert_eq!(map.depth_m, ndarray::array![[0.5, 1.0, 2.0]]);
        let expected = [0.2, 1.0, 0.01];
        for (sigma, want) in map.sigma_m.iter().zip(expected) {
            assert!((sigma - want).abs() < 1e-6, "{sigma} vs {want}");
        }
    }

    #[test]
    fn network_planes_of_the_wrong_length_name_the_plane() {
        let mut map = DepthMap::zeros(2, 2);
        let err = map.set_from_network(&[1.0; 4], &[0.0; 3]).unwrap_err();
        assert!(err.to_string().contains("log_variance"), "{err}");
        assert!(err.to_string().contains("has 3 values"), "{err}");
        let err = map.set_from_network(&[1.0; 5], &[0.0; 4]).unwrap_err();
        assert!(err.to_string().contains("depth_m"), "{err}");
        // Nothing was written on failure.
        assert_eq!(map, DepthMap::zeros(2, 2));
    }

    #[test]
    fn valid_fraction_counts_finite_positive_depths() {
        let mut map = DepthMap::zeros(1, 5);
        assert_eq!(map.valid_fraction(), 0.0);
        assert!(!map.has_non_finite());
        map.depth_m = ndarray::array![[1.0, 0.0, f32::NAN, f32::INFINITY, 2.0]];
        assert_eq!(map.valid_fraction(), 0.4);
        assert!(map.has_non_finite());
        map.depth_m.fill(1.0);
        map.sigma_m[[0, 2]] = f32::NAN;
        assert!(map.has_non_finite());
        assert_eq!(DepthMap::zeros(0, 0).valid_fraction(), 0.0);
    }
}
