//! Depth accuracy on the flight renderer's frames: a depth backend scored against the
//! renderer's true depth, on frames that the training generator's bank compositing never
//! made. That is this simulator's stand-in for the paper's real-world error (8.7 %, 0.174 m).
//! This module owns where in a scene the frames are taken ([`survey_poses`]), the wall
//! sweep's scenes ([`wall_scene`], [`sweep_depths`]), and how their pixels are scored
//! ([`DepthScore`]); `asternav-sim accuracy` and `asternav-sim wall-sweep` render and
//! estimate them.
//!
//! The wall sweep is the renderer's benchtop: one fronto-parallel matte wall filling the
//! view, at depths finer than the bank's planes. The training generator draws surfaces at
//! the bank's planes only (unless `continuous_depth_prob` is set), so it shows whether a
//! backend reads the depths between them or snaps to the nearest plane.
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

use super::material::{Material, Texture};
use super::scene::{Obstacle, Pose, Scene, Volume};
use crate::error::{Error, Result};

/// The depths and the planner test a score uses.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreLimits {
    /// The bank's depth planes, m, nearest first: surfaces from the first to the last are
    /// scored, each also at the plane nearest its true depth.
    pub planes_m: Vec<f64>,
    /// The planner's Z_F, m.
    pub foreground_depth_m: f64,
    /// The planner's caution, in standard deviations.
    pub caution_sigmas: f64,
}

impl ScoreLimits {
    /// The nearest and farthest planes, m (NaN without planes, so nothing is a surface).
    fn depth_range_m(&self) -> (f64, f64) {
        match (self.planes_m.first(), self.planes_m.last()) {
            (Some(&near), Some(&far)) => (near, far),
            _ => (f64::NAN, f64::NAN),
        }
    }

    /// The index of the plane nearest to `z`.
    fn nearest_plane(&self, z: f64) -> usize {
        let distance = |i: usize| (self.planes_m[i] - z).abs();
        (0..self.planes_m.len())
            .min_by(|&a, &b| distance(a).total_cmp(&distance(b)))
            .unwrap_or_default()
    }
}

/// Running sums over the surface pixels of one class (all, or one plane's).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct SurfaceSums {
    pixels: u64,
    abs_m: f64,
    rel: f64,
    signed_m: f64,
    sigma_m: f64,
}

impl SurfaceSums {
    fn add(&mut self, z: f64, estimate: f64, sigma: f64) {
        let error = estimate - z;
        self.pixels += 1;
        self.abs_m += error.abs();
        self.rel += error.abs() / z;
        self.signed_m += error;
        self.sigma_m += sigma;
    }

    fn merge(&mut self, other: &Self) {
        self.pixels += other.pixels;
        self.abs_m += other.abs_m;
        self.rel += other.rel;
        self.signed_m += other.signed_m;
        self.sigma_m += other.sigma_m;
    }
}

/// Running sums of the scores of many frames, under one set of [`ScoreLimits`].
#[derive(Debug, Clone, PartialEq)]
pub struct DepthScore {
    limits: ScoreLimits,
    frames: u64,
    surface: SurfaceSums,
    per_plane: Vec<SurfaceSums>,
    beyond_pixels: u64,
    beyond_read_near: u64,
}

/// What a [`DepthScore`] adds up to; NaN where its class had no pixel.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AccuracySummary {
    /// Frames scored.
    pub frames: u64,
    /// Pixels whose true depth lies inside the bank's depths.
    pub surface_pixels: u64,
    /// Their mean |Ẑ − Z|, m.
    pub l1_m: f64,
    /// Their mean |Ẑ − Z| / Z, per cent.
    pub l1_pct: f64,
    /// Their mean Ẑ − Z, m: positive where the backend reads too far.
    pub bias_m: f64,
    /// The same for the pixels nearest each bank plane, nearest first.
    pub per_plane: Vec<PlaneAccuracy>,
    /// Pixels with nothing inside the bank's range.
    pub beyond_pixels: u64,
    /// The share of those that the planner would dodge (Ẑ − c·σ < Z_F), 0–1.
    pub beyond_read_near_fraction: f64,
}

/// The surface scores of the pixels whose true depth is nearest one bank plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlaneAccuracy {
    /// The plane, m.
    pub depth_m: f64,
    /// Pixels counted at it.
    pub pixels: u64,
    /// Their mean |Ẑ − Z|, m.
    pub l1_m: f64,
    /// Their mean |Ẑ − Z| / Z, per cent.
    pub l1_pct: f64,
    /// Their mean Ẑ − Z, m.
    pub bias_m: f64,
    /// Their mean predicted σ, m.
    pub mean_sigma_m: f64,
}

fn mean(total: f64, count: u64) -> f64 {
    if count == 0 {
        f64::NAN
    } else {
        total / count as f64
    }
}

impl DepthScore {
    /// An empty score under `limits`.
    pub fn new(limits: ScoreLimits) -> Self {
        let per_plane = vec![SurfaceSums::default(); limits.planes_m.len()];
        Self {
            limits,
            frames: 0,
            surface: SurfaceSums::default(),
            per_plane,
            beyond_pixels: 0,
            beyond_read_near: 0,
        }
    }

    /// Scores one frame: `truth` from the renderer (0 where nothing is hit), `estimate` and
    /// `sigma` from the backend, all of one shape (an error names the plane that differs).
    pub fn add(
        &mut self,
        truth: &ArrayView2<'_, f32>,
        estimate: &ArrayView2<'_, f32>,
        sigma: &ArrayView2<'_, f32>,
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
        let (near_m, far_m) = self.limits.depth_range_m();
        self.frames += 1;
        Zip::from(truth)
            .and(estimate)
            .and(sigma)
            .for_each(|&z, &estimate, &sigma| {
                let (z, estimate, sigma) = (f64::from(z), f64::from(estimate), f64::from(sigma));
                if z >= near_m && z <= far_m {
                    self.surface.add(z, estimate, sigma);
                    self.per_plane[self.limits.nearest_plane(z)].add(z, estimate, sigma);
                } else if z <= 0.0 || z > far_m {
                    self.beyond_pixels += 1;
                    // A NaN estimate fails this test and counts as near: unsure is nearer.
                    let far_enough = estimate - self.limits.caution_sigmas * sigma
                        >= self.limits.foreground_depth_m;
                    self.beyond_read_near += u64::from(!far_enough);
                }
            });
        Ok(())
    }

    /// Adds another score's sums to this one's; both must be under the same limits.
    pub fn merge(&mut self, other: &Self) -> Result<()> {
        if other.limits != self.limits {
            return Err(Error::invalid(
                "score",
                format!(
                    "limits {:?} differ from this score's {:?}",
                    other.limits, self.limits
                ),
            ));
        }
        self.frames += other.frames;
        self.surface.merge(&other.surface);
        for (mine, theirs) in self.per_plane.iter_mut().zip(&other.per_plane) {
            mine.merge(theirs);
        }
        self.beyond_pixels += other.beyond_pixels;
        self.beyond_read_near += other.beyond_read_near;
        Ok(())
    }

    /// The means so far.
    pub fn summary(&self) -> AccuracySummary {
        let surface = &self.surface;
        AccuracySummary {
            frames: self.frames,
            surface_pixels: surface.pixels,
            l1_m: mean(surface.abs_m, surface.pixels),
            l1_pct: 100.0 * mean(surface.rel, surface.pixels),
            bias_m: mean(surface.signed_m, surface.pixels),
            per_plane: self
                .limits
                .planes_m
                .iter()
                .zip(&self.per_plane)
                .map(|(&depth_m, sums)| PlaneAccuracy {
                    depth_m,
                    pixels: sums.pixels,
                    l1_m: mean(sums.abs_m, sums.pixels),
                    l1_pct: 100.0 * mean(sums.rel, sums.pixels),
                    bias_m: mean(sums.signed_m, sums.pixels),
                    mean_sigma_m: mean(sums.sigma_m, sums.pixels),
                })
                .collect(),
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

/// The wall sweep's camera: 1.5 m above the floor of a 6 × 6 m hall, facing +x.
const WALL_CAMERA: Pose = Pose {
    position_m: [0.5, 0.0, 1.5],
    yaw_rad: 0.0,
};

/// A hall with one matte wall of `albedo`, 5 m wide and 3 m high (wider and higher than the
/// view at the bank's far plane), whose face is `depth_m` ahead of the start pose, square to
/// its view.
pub fn wall_scene(depth_m: f64, albedo: f64) -> Scene {
    const THICKNESS_M: f64 = 0.2;
    let [x, y, z] = WALL_CAMERA.position_m;
    Scene {
        name: format!("wall at {depth_m:.4} m"),
        volume: Volume {
            min_m: [0.0, -3.0, 0.0],
            max_m: [x + depth_m + THICKNESS_M + 1.0, 3.0, 3.0],
        },
        start: WALL_CAMERA,
        goal_x_m: x + depth_m,
        ambient_lux: 0.001,
        obstacles: vec![Obstacle::Box {
            center_m: [x + depth_m + THICKNESS_M / 2.0, y, z],
            size_m: [THICKNESS_M, 5.0, 3.0],
            yaw_rad: 0.0,
            material: Material {
                albedo,
                texture: Texture::Matte,
            },
        }],
    }
}

/// Depths from `near_m` to `far_m` every `step_m`, both ends included (the last step may be
/// shorter); empty unless `0 < near_m <= far_m` and `step_m > 0`.
pub fn sweep_depths(near_m: f64, far_m: f64, step_m: f64) -> Vec<f64> {
    if !(near_m > 0.0 && near_m <= far_m && step_m > 0.0) {
        return Vec::new();
    }
    // A tolerance of a millionth of a step, so that 0.5 + 32 * 0.0625 counts as 2.5.
    let steps = ((far_m - near_m) / step_m + 1e-6).floor() as usize;
    let mut depths: Vec<f64> = (0..=steps).map(|i| near_m + i as f64 * step_m).collect();
    if far_m - depths[steps] > 1e-6 * step_m {
        depths.push(far_m);
    }
    depths
}

#[cfg(test)]
mod tests {
    use ndarray::array;

    use super::*;

    fn limits() -> ScoreLimits {
        ScoreLimits {
            planes_m: vec![0.5, 1.0, 1.5, 2.0, 2.5],
            foreground_depth_m: 1.25,
            caution_sigmas: 1.0,
        }
    }

    #[test]
    fn pixels_are_scored_by_their_class() {
        // Surfaces at 1 m (read 1.1) and 2 m (read 1.5); nothing hit, read 2.4 ± 0.1
        // (cautious 2.3: far) and 1.3 ± 0.1 (cautious 1.2: near); a wall beyond the bank at
        // 4 m read 1.0 (near); a surface at 0.3 m, nearer than the bank, not scored.
        // A surface at 1.2 m (read 1.0 ± 0.4) falls to the 1 m plane, nearer than 1.5 m.
        let truth = array![[1.0_f32, 2.0, 0.0, 1.2], [0.0, 4.0, 0.3, 0.0]];
        let estimate = array![[1.1_f32, 1.5, 2.4, 1.0], [1.3, 1.0, 0.9, 2.6]];
        let sigma = array![[0.2_f32, 0.2, 0.1, 0.4], [0.1, 0.0, 0.0, 0.0]];
        let mut score = DepthScore::new(limits());
        score
            .add(&truth.view(), &estimate.view(), &sigma.view())
            .unwrap();
        let summary = score.summary();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-5;
        assert_eq!(summary.frames, 1);
        assert_eq!(summary.surface_pixels, 3);
        assert!(close(summary.l1_m, (0.1 + 0.5 + 0.2) / 3.0), "{summary:?}");
        assert!(close(
            summary.l1_pct,
            100.0 * (0.1 + 0.25 + 0.2 / 1.2) / 3.0
        ));
        assert!(close(summary.bias_m, (0.1 - 0.5 - 0.2) / 3.0));
        assert_eq!(summary.beyond_pixels, 4);
        assert!((summary.beyond_read_near_fraction - 2.0 / 4.0).abs() < 1e-12);
        let planes: Vec<_> = summary.per_plane.iter().map(|p| p.pixels).collect();
        assert_eq!(planes, [0, 2, 0, 1, 0]);
        let (one, two) = (summary.per_plane[1], summary.per_plane[3]);
        assert!(one.depth_m == 1.0 && two.depth_m == 2.0);
        assert!(close(one.l1_m, 0.15) && close(one.bias_m, -0.05), "{one:?}");
        assert!(close(one.l1_pct, 100.0 * (0.1 + 0.2 / 1.2) / 2.0));
        assert!(close(one.mean_sigma_m, 0.3));
        assert!(close(two.l1_pct, 25.0) && close(two.bias_m, -0.5));
        assert!(summary.per_plane[0].l1_m.is_nan());
    }

    #[test]
    fn a_nan_estimate_counts_as_near_and_empty_classes_are_nan() {
        let truth = array![[0.0_f32]];
        let mut score = DepthScore::new(limits());
        score
            .add(
                &truth.view(),
                &array![[f32::NAN]].view(),
                &array![[0.0_f32]].view(),
            )
            .unwrap();
        let summary = score.summary();
        assert_eq!(summary.beyond_read_near_fraction, 1.0);
        assert!(summary.l1_m.is_nan() && summary.l1_pct.is_nan());
    }

    #[test]
    fn planes_of_another_shape_are_named() {
        let truth = array![[1.0_f32, 2.0]];
        let mut score = DepthScore::new(limits());
        let err = score
            .add(&truth.view(), &truth.view(), &array![[0.0_f32]].view())
            .unwrap_err();
        assert!(err.to_string().contains("sigma"), "{err}");
        assert_eq!(score, DepthScore::new(limits()));
    }

    #[test]
    fn the_wall_is_the_asked_depth_ahead_and_square_to_the_view() {
        let scene = wall_scene(1.125, 0.3);
        scene.validate().unwrap();
        let start = Vector3::from(scene.start.position_m);
        assert!((scene.distance_to_nearest(&start) - 1.125).abs() < 1e-9);
        // 2.4 m to either side at the far plane (beyond the ±11° view's 0.5 m), the same
        // 1.125 m: the face is perpendicular to the heading.
        let aside = start + Vector3::new(0.0, 2.4, 0.0);
        assert!((scene.distance_to_nearest(&aside) - 1.125).abs() < 1e-9);
        let Obstacle::Box { material, .. } = &scene.obstacles[0] else {
            panic!("the wall is a box");
        };
        assert_eq!(material.albedo, 0.3);
    }

    #[test]
    fn sweep_depths_include_both_ends() {
        let depths = sweep_depths(0.5, 2.5, 0.0625);
        assert_eq!(depths.len(), 33);
        assert_eq!((depths[0], depths[32]), (0.5, 2.5));
        let uneven = sweep_depths(1.0, 1.5, 0.2);
        assert_eq!(uneven.len(), 4);
        assert!(
            (uneven[2] - 1.4).abs() < 1e-12 && uneven[3] == 1.5,
            "{uneven:?}"
        );
        assert_eq!(sweep_depths(1.0, 1.0, 0.1), [1.0]);
        assert!(sweep_depths(1.0, 0.5, 0.1).is_empty() && sweep_depths(0.5, 1.0, 0.0).is_empty());
    }

    #[test]
    fn survey_poses_keep_clear_of_the_pole_and_the_sides() {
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
        let mut whole = DepthScore::new(limits());
        let (mut first, mut second) = (whole.clone(), whole.clone());
        let add = |score: &mut DepthScore, estimate: &ndarray::Array2<f32>| {
            score
                .add(&truth.view(), &estimate.view(), &sigma.view())
                .unwrap();
        };
        add(&mut whole, &a);
        add(&mut whole, &b);
        add(&mut first, &a);
        add(&mut second, &b);
        first.merge(&second).unwrap();
        assert_eq!(first, whole);
        assert_eq!(whole.summary().beyond_read_near_fraction, 0.5);
        let other = DepthScore::new(ScoreLimits {
            caution_sigmas: 2.0,
            ..limits()
        });
        let err = first.merge(&other).unwrap_err();
        assert!(err.to_string().contains("limits"), "{err}");
        assert_eq!(first, whole);
    }
}
