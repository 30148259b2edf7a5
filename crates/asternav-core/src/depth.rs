//! The depth estimate every perception path produces (the classical detectors now, AsterNet
//! next), so that the planner and the onboard loop run on either.

use ndarray::Array2;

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
}
