//! Depth accuracy on the flight renderer's frames: a depth backend scored against the
//! renderer's true depth, on frames that the training generator's bank compositing never
//! made. That is this simulator's stand-in for the paper's real-world error (8.7 %, 0.174 m).
//! This module owns where in a scene the frames are taken ([`survey_poses`]) and how their
//! pixels are scored ([`DepthScore`]); `asternav-sim accuracy` renders and estimates them.
//!
//! Pixels fall in three classes by their true depth Z:
//! - inside the bank's depths: a surface the backend was trained for, scored by l1 in metres
//!   and by % l1 (|Ẑ − Z| / Z, the paper's);
//! - nothing in the bank's range (no surface, or one beyond its far plane): no depth to
//!   score, but the planner would dodge it wrongly if it read near. It is counted as *read
//!   near* when the cautious depth Ẑ − c·σ is nearer than Z_F, the planner's own test;
//! - nearer than the bank's first plane: outside what the backend claims, not scored.

use nalgebra::Vector3;
use ndarray::{ArrayView2, Zip};
use serde::Serialize;

use super::scene::{Pose, Scene};
use crate::error::{Error, Result};

/// The depths and the planner test a score uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreLimits {
    /// The bank's nearest and farthest planes, m: surfaces between them are scored.
    pub depth_range_m: (f64, f64),
    /// The planner's Z_F, m.
    pub foreground_depth_m: f64,
    /// The planner's caution, in standard deviations.
    pub caution_sigmas: f64,
}

/// Running sums of the scores of many frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DepthScore {
    frames: u64,
    surface_pixels: u64,
    sum_abs_m: f64,
    sum_rel: f64,
    beyond_pixels: u64,
    beyond_read_near: u64,
}

/// What a [`DepthScore`] adds up to; NaN where its class had no pixel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AccuracySummary {
    /// Frames scored.
    pub frames: u64,
    /// Pixels whose true depth lies inside the bank's depths.
    pub surface_pixels: u64,
    /// Their mean |Ẑ − Z|, m.
    pub l1_m: f64,
    /// Their mean |Ẑ − Z| / Z, per cent.
    pub l1_pct: f64,
    /// Pixels with nothing inside the bank's range.
    pub beyond_pixels: u64,
    /// The share of those that the planner would dodge (Ẑ − c·σ < Z_F), 0–1.
    pub beyond_read_near_fraction: f64,
}

impl DepthScore {
    /// Scores one frame: `truth` from the renderer (0 where nothing is hit), `estimate` and
    /// `sigma` from the backend, all of one shape (an error names the plane that differs).
    pub fn add(
        &mut self,
        truth: &ArrayView2<'_, f32>,
        estimate: &ArrayView2<'_, f32>,
        sigma: &ArrayView2<'_, f32>,
        limits: &ScoreLimits,
    ) -> Result<()> {
        for (name, plane) in [("estimate", estimate), ("sigma", sigma)] {
            if plane.dim() != truth.dim() {
                return Err(Error::invalid(
                    name,
                    format!(
                        "shape {:?} differs from the true depth's {:?}",
                        plane.dim(),
                        truth.dim()
                    ),
                ));
            }
        }
        let (near_m, far_m) = limits.depth_range_m;
        self.frames += 1;
        Zip::from(truth)
            .and(estimate)
            .and(sigma)
            .for_each(|&z, &estimate, &sigma| {
                let (z, estimate, sigma) = (f64::from(z), f64::from(estimate), f64::from(sigma));
                if z >= near_m && z <= far_m {
                    let error = (estimate - z).abs();
                    self.surface_pixels += 1;
                    self.sum_abs_m += error;
                    self.sum_rel += error / z;
                } else if z <= 0.0 || z > far_m {
                    self.beyond_pixels += 1;
                    // A NaN estimate fails this test and counts as near: unsure is nearer.
                    let far_enough =
                        estimate - limits.caution_sigmas * sigma >= limits.foreground_depth_m;
                    self.beyond_read_near += u64::from(!far_enough);
                }
            });
        Ok(())
    }

    /// Adds another score's sums to this one's.
    pub fn merge(&mut self, other: &Self) {
        self.frames += other.frames;
        self.surface_pixels += other.surface_pixels;
        self.sum_abs_m += other.sum_abs_m;
        self.sum_rel += other.sum_rel;
        self.beyond_pixels += other.beyond_pixels;
        self.beyond_read_near += other.beyond_read_near;
    }

    /// The means so far.
    pub fn summary(&self) -> AccuracySummary {
        let mean = |total: f64, count: u64| {
            if count == 0 {
                f64::NAN
            } else {
                total / count as f64
            }
        };
        AccuracySummary {
            frames: self.frames,
            surface_pixels: self.surface_pixels,
            l1_m: mean(self.sum_abs_m, self.surface_pixels),
            l1_pct: 100.0 * mean(self.sum_rel, self.surface_pixels),
            beyond_pixels: self.beyond_pixels,
            beyond_read_near_fraction: mean(self.beyond_read_near as f64, self.beyond_pixels),
        }
    }
}

/// Camera poses on a grid through the scene, all at the start's height and heading: every
/// `spacing_m` along x from the start to the goal line and across y inside the volume, less
/// those within `clearance_m` of an obstacle or the volume's sides (where the drone cannot
/// be). Rows run along x, nearest first.
pub fn survey_poses(scene: &Scene, spacing_m: f64, clearance_m: f64) -> Vec<Pose> {
    let mut poses = Vec::new();
    if !(spacing_m > 0.0 && clearance_m >= 0.0) {
        return poses;
    }
    let start = scene.start;
    let [_, y_min, _] = scene.volume.min_m;
    let [_, y_max, _] = scene.volume.max_m;
    let z = start.position_m[2];
    let steps = |from: f64, to: f64| {
        let count = ((to - from) / spacing_m).floor();
        (0..=count.max(-1.0) as i64).map(move |i| from + i as f64 * spacing_m)
    };
    let y_from = y_min + clearance_m;
    for x in steps(start.position_m[0], scene.goal_x_m) {
        for y in steps(y_from, y_max - clearance_m) {
            let point = Vector3::new(x, y, z);
            if scene.volume.contains_sphere(&point, clearance_m)
                && scene.distance_to_nearest(&point) > clearance_m
            {
                poses.push(Pose {
                    position_m: [x, y, z],
                    yaw_rad: start.yaw_rad,
                });
            }
        }
    }
    poses
}

#[cfg(test)]
mod tests {
    use ndarray::array;

    use super::*;

    const LIMITS: ScoreLimits = ScoreLimits {
        depth_range_m: (0.5, 2.5),
        foreground_depth_m: 1.25,
        caution_sigmas: 1.0,
    };

    #[test]
    fn pixels_are_scored_by_their_class() {
        // Surfaces at 1 m (read 1.1) and 2 m (read 1.5); nothing hit, read 2.4 ± 0.1
        // (cautious 2.3: far) and 1.3 ± 0.1 (cautious 1.2: near); a wall beyond the bank at
        // 4 m read 1.0 (near); a surface at 0.3 m, nearer than the bank, not scored.
        let truth = array![[1.0_f32, 2.0, 0.0], [0.0, 4.0, 0.3]];
        let estimate = array![[1.1_f32, 1.5, 2.4], [1.3, 1.0, 0.9]];
        let sigma = array![[0.2_f32, 0.2, 0.1], [0.1, 0.0, 0.0]];
        let mut score = DepthScore::default();
        score
            .add(&truth.view(), &estimate.view(), &sigma.view(), &LIMITS)
            .unwrap();
        let summary = score.summary();
        assert_eq!(summary.frames, 1);
        assert_eq!(summary.surface_pixels, 2);
        assert!((summary.l1_m - 0.3).abs() < 1e-6, "{summary:?}");
        assert!((summary.l1_pct - 100.0 * (0.1 + 0.25) / 2.0).abs() < 1e-4);
        assert_eq!(summary.beyond_pixels, 3);
        assert!((summary.beyond_read_near_fraction - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn a_nan_estimate_counts_as_near_and_empty_classes_are_nan() {
        let truth = array![[0.0_f32]];
        let mut score = DepthScore::default();
        score
            .add(
                &truth.view(),
                &array![[f32::NAN]].view(),
                &array![[0.0_f32]].view(),
                &LIMITS,
            )
            .unwrap();
        let summary = score.summary();
        assert_eq!(summary.beyond_read_near_fraction, 1.0);
        assert!(summary.l1_m.is_nan() && summary.l1_pct.is_nan());
    }

    #[test]
    fn planes_of_another_shape_are_named() {
        let truth = array![[1.0_f32, 2.0]];
        let mut score = DepthScore::default();
        let err = score
            .add(
                &truth.view(),
                &truth.view(),
                &array![[0.0_f32]].view(),
                &LIMITS,
            )
            .unwrap_err();
        assert!(err.to_string().contains("sigma"), "{err}");
        assert_eq!(score, DepthScore::default());
    }

    #[test]
    fn survey_poses_keep_clear_of_the_pole_and_the_sides() {
        use crate::sim::material::{Material, Texture};
        use crate::sim::scene::{Obstacle, Volume};
        let scene = Scene {
            name: "one pole".to_owned(),
            volume: Volume {
                min_m: [0.0, -1.0, 0.0],
                max_m: [4.0, 1.0, 3.0],
            },
            start: Pose {
                position_m: [0.5, 0.0, 1.0],
                yaw_rad: 0.25,
            },
            goal_x_m: 2.5,
            ambient_lux: 0.0,
            obstacles: vec![Obstacle::Pole {
                base_m: [1.5, 0.0],
                height_m: 2.0,
                diameter_m: 0.2,
                material: Material {
                    albedo: 0.5,
                    texture: Texture::Matte,
                },
            }],
        };
        let poses = survey_poses(&scene, 0.5, 0.3);
        // x = 0.5 .. 2.5 (5 rows) by y = -0.7, -0.2, 0.3 (the sides 0.3 m away): 15 points.
        // At x = 1.5, y = -0.2 and 0.3 lie 0.1 and 0.2 m from the pole's surface; the
        // nearest others are 0.44 m from it.
        assert_eq!(poses.len(), 13);
        let at = |x: f64, y: f64| {
            poses
                .iter()
                .any(|p| (p.position_m[0] - x).abs() < 1e-9 && (p.position_m[1] - y).abs() < 1e-9)
        };
        assert!(at(1.5, -0.7) && at(1.0, -0.2) && at(2.5, 0.3));
        assert!(!at(1.5, -0.2) && !at(1.5, 0.3));
        assert!(
            poses
                .iter()
                .all(|p| p.position_m[2] == 1.0 && p.yaw_rad == 0.25)
        );
        assert!(survey_poses(&scene, 0.0, 0.3).is_empty());
    }

    #[test]
    fn merged_scores_equal_one_score_of_all_frames() {
        let truth = array![[1.0_f32, 0.0]];
        let (a, b) = (array![[1.2_f32, 1.0]], array![[0.9_f32, 2.0]]);
        let sigma = array![[0.0_f32, 0.0]];
        let mut whole = DepthScore::default();
        let (mut first, mut second) = (DepthScore::default(), DepthScore::default());
        let add = |score: &mut DepthScore, estimate: &ndarray::Array2<f32>| {
            score
                .add(&truth.view(), &estimate.view(), &sigma.view(), &LIMITS)
                .unwrap();
        };
        add(&mut whole, &a);
        add(&mut whole, &b);
        add(&mut first, &a);
        add(&mut second, &b);
        first.merge(&second);
        assert_eq!(first, whole);
        assert_eq!(whole.summary().beyond_read_near_fraction, 0.5);
    }
}
