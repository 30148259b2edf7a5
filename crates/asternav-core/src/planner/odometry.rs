//! The planner's estimate of how the vehicle really moves, from its own depth frames.
//!
//! The autopilot tracks the planner's velocity commands, but not exactly: optical-flow
//! loiter's estimator has a slowly wandering bias that the autopilot cannot see, and gusts
//! leave a residual error before the controller rejects them. Both carry the vehicle
//! sideways at centimetres to decimetres per second, and with a view of ±11° that soon
//! puts it where the camera never looked (docs/flight.md, "The disturbances decide the
//! forests"). The camera sees the true motion, though: what it showed a moment ago moves
//! across the image by the true displacement, not the commanded one.
//!
//! This module owns that estimate. It models the autopilot's response to the commands (a
//! first-order lag of [`RESPONSE_TIME_S`]) and keeps the last [`BASELINE_S`] of frames'
//! near points. Each new depth frame, the oldest of them is moved by the modelled motion
//! since, and a search over a right and a forward offset finds the shift that lays its
//! points back onto the new frame's depths. That shift over the baseline's time is the
//! velocity error (true minus modelled). A Kalman filter per axis tracks it as a wandering
//! bias ([`ERROR_SD_MPS`], [`ERROR_TIME_S`]) measured with [`MEASUREMENT_SD_MPS`]. A search
//! whose cost barely changes with the shift (open space, or a flat wall for the lateral axis)
//! measures nothing on that axis, and the estimate then fades toward zero.
//!
//! The planner moves its obstacle memory by the modelled motion plus the error, and
//! subtracts the lateral error from its commands so the vehicle keeps to the track the view
//! swept. The frames are those of a level camera: on a drone whose camera tilts with the
//! airframe, the rotation between frames must be taken out first.

use std::collections::VecDeque;

use super::{Intrinsics, RightTurn};
use crate::depth::DepthMap;

/// Time constant of the autopilot's velocity response the commands are modelled with, s
/// (ArduPilot Copter's GUIDED velocity control, about 0.35 s).
pub const RESPONSE_TIME_S: f64 = 0.35;

/// How far back the frame lies that the newest frame is aligned with, s: long enough for
/// a drift of a few cm/s to move its points by pixels at 2 m.
pub const BASELINE_S: f64 = 0.25;

/// Prior standard deviation of the velocity error, m/s: the drift of optical-flow loiter and
/// the gusts' residue are centimetres to a decimetre per second.
pub const ERROR_SD_MPS: f64 = 0.1;

/// Correlation time of the velocity error, s: the flow sensor's bias wanders over seconds.
/// Unmeasured, the estimate fades toward zero with it.
pub const ERROR_TIME_S: f64 = 4.0;

/// Standard deviation of one frame's measurement, m/s: its share of the gusts, which
/// change faster than the bias, and the alignment's own error.
pub const MEASUREMENT_SD_MPS: f64 = 0.05;

/// Largest velocity error searched for, m/s.
pub const MAX_ERROR_MPS: f64 = 0.3;

/// A point whose depth misses by more than this is an outlier (occlusion, a miss), m.
pub const INLIER_M: f64 = 0.15;

/// How many points' worth of cost must rise when the shift moves a centimetre off its best
/// value, for that axis to count as measured.
pub const MIN_EVIDENCE_POINTS: f64 = 8.0;

/// A shift this far off the best one tests whether an axis is measured, m.
const EVIDENCE_SHIFT_M: f64 = 0.01;

/// Coarse and fine steps of the shift search, m.
const COARSE_STEP_M: f64 = 0.02;
const FINE_STEP_M: f64 = 0.002;

/// The coarse search reads every this many points: a 2 cm grid needs no more, and it keeps
/// the odometry within the loop's 2 ms overhead budget.
const COARSE_POINT_STRIDE: usize = 4;

/// Rows and columns of the grid of points a frame keeps, at most: dense across, since the
/// lateral shift is read off vertical edges, sparse down.
const GRID_ROWS: usize = 24;
const GRID_COLUMNS: usize = 192;

/// A point of a past frame.
#[derive(Debug, Clone, Copy)]
struct KeyPoint {
    /// Camera frame then, m.
    position_m: [f64; 3],
    /// Whether its neighbours across lie at its depth: off a silhouette's edge, where a
    /// forward shift reads as a change of depth rather than of what the pixel sees.
    interior: bool,
}

/// One past frame's near points and the modelled motion since: the points now lie at
/// `turned_rad` to the right of where they were, less `moved_m` (the frame's own axes), as
/// [`Keyframe::now`] places them.
#[derive(Debug, Clone)]
struct Keyframe {
    points: Vec<KeyPoint>,
    moved_m: [f64; 3],
    turned_rad: f64,
    age_s: f64,
}

impl Keyframe {
    /// Where `point` lies in the newest camera frame, for this keyframe's `turn` (by its
    /// `turned_rad`, given so that a pass over the points computes it once).
    fn now(&self, turn: RightTurn, point: &KeyPoint) -> KeyPoint {
        KeyPoint {
            position_m: turn.after_moving(point.position_m, self.moved_m),
            interior: point.interior,
        }
    }
}

/// The velocity-error estimate and what it is measured from.
#[derive(Debug, Clone)]
pub struct Odometry {
    /// The autopilot's modelled velocity, camera frame (x right, y down, z forward), m/s.
    modelled_mps: [f64; 3],
    /// True minus modelled velocity, (right, forward), m/s.
    error_mps: [f64; 2],
    /// The estimate's variance per axis, (m/s)².
    error_variance: [f64; 2],
    /// Oldest first; the newest is the frame planned last.
    keyframes: VecDeque<Keyframe>,
}

impl Default for Odometry {
    fn default() -> Self {
        Self {
            modelled_mps: [0.0; 3],
            error_mps: [0.0; 2],
            error_variance: [ERROR_SD_MPS * ERROR_SD_MPS; 2],
            keyframes: VecDeque::new(),
        }
    }
}

impl Odometry {
    /// Forgets everything: the next frames start from a vehicle at rest with no error.
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// The current estimate of true minus modelled velocity, (right, forward), m/s.
    pub fn error_mps(&self) -> [f64; 2] {
        self.error_mps
    }

    /// The vehicle held each command (camera frame, m/s) for its time (s), in turn, and then
    /// stood turned right by `turned_rad`: advances the modelled response through them and
    /// returns the estimated true displacement (camera frame before the turn, m), the
    /// modelled one plus the error. The modelled velocity and the error are held by the
    /// autopilot and the drift in the world, so they turn with the past frames' points.
    pub fn advance(&mut self, legs: &[([f64; 3], f64)], turned_rad: f64) -> [f64; 3] {
        let mut moved_m = [0.0; 3];
        let mut dt_s = 0.0;
        for &(command_mps, leg_s) in legs {
            let response = 1.0 - (-leg_s / RESPONSE_TIME_S).exp();
            for axis in 0..3 {
                let before = self.modelled_mps[axis];
                self.modelled_mps[axis] += response * (command_mps[axis] - before);
                moved_m[axis] += 0.5 * (before + self.modelled_mps[axis]) * leg_s;
            }
            dt_s += leg_s;
        }
        for keyframe in &mut self.keyframes {
            // This step in the keyframe's own axes, which the camera has turned away from.
            let step_m = RightTurn::by(-keyframe.turned_rad).apply(moved_m);
            for (total, step) in keyframe.moved_m.iter_mut().zip(step_m) {
                *total += step;
            }
            keyframe.turned_rad += turned_rad;
            keyframe.age_s += dt_s;
        }
        let [right_mps, forward_mps] = self.error_mps;
        let true_moved_m = [
            moved_m[0] + right_mps * dt_s,
            moved_m[1],
            moved_m[2] + forward_mps * dt_s,
        ];
        let turn = RightTurn::by(turned_rad);
        self.modelled_mps = turn.apply(self.modelled_mps);
        let [right_mps, _, forward_mps] = turn.apply([right_mps, 0.0, forward_mps]);
        self.error_mps = [right_mps, forward_mps];
        true_moved_m
    }

    /// A new depth frame (`intrinsics` its camera), `dt_s` after the last: measures the
    /// error against the frame [`BASELINE_S`] back, then keeps this frame's points nearer
    /// than `near_m` for the frames to come. Pixels without a valid depth return nothing.
    pub fn observe(&mut self, map: &DepthMap, intrinsics: &Intrinsics, near_m: f64, dt_s: f64) {
        while self.keyframes.len() > 1 && self.keyframes[1].age_s >= BASELINE_S {
            self.keyframes.pop_front();
        }
        let depth_at = |[x, y, z]: [f64; 3]| -> Option<Option<f64>> {
            if z <= 0.0 {
                return None;
            }
            let column = (intrinsics.cx_px + intrinsics.fx_px * x / z).round();
            let row = (intrinsics.cy_px + intrinsics.fy_px * y / z).round();
            let inside = (0.0..intrinsics.width_px as f64).contains(&column)
                && (0.0..intrinsics.height_px as f64).contains(&row);
            inside.then(|| valid_depth(map.depth_m[[row as usize, column as usize]]))
        };
        let measured = self
            .keyframes
            .front()
            .filter(|keyframe| keyframe.age_s >= 0.5 * BASELINE_S)
            .map(|keyframe| (align(keyframe, intrinsics, &depth_at), keyframe.age_s));
        let fade = (-dt_s / ERROR_TIME_S).exp();
        let prior = ERROR_SD_MPS * ERROR_SD_MPS;
        let variance = &mut self.error_variance;
        for axis in 0..2 {
            let error = &mut self.error_mps[axis];
            *error *= fade;
            variance[axis] = variance[axis] * fade * fade + prior * (1.0 - fade * fade);
            if let Some(measured_mps) =
                measured.and_then(|(shift_m, age_s)| Some(shift_m[axis]? / age_s))
            {
                let gain = variance[axis] / (variance[axis] + MEASUREMENT_SD_MPS.powi(2));
                *error += gain * (measured_mps - *error);
                variance[axis] *= 1.0 - gain;
            }
        }
        self.keyframes.push_back(Keyframe {
            points: key_points(map, intrinsics, near_m),
            moved_m: [0.0; 3],
            turned_rad: 0.0,
            age_s: 0.0,
        });
    }
}

/// A depth worth aligning: finite and positive.
fn valid_depth(depth_m: f32) -> Option<f64> {
    let depth_m = f64::from(depth_m);
    (depth_m.is_finite() && depth_m > 0.0).then_some(depth_m)
}

/// The frame's points nearer than `near_m` on a grid of at most [`GRID_ROWS`] ×
/// [`GRID_COLUMNS`].
fn key_points(map: &DepthMap, intrinsics: &Intrinsics, near_m: f64) -> Vec<KeyPoint> {
    let (height, width) = map.depth_m.dim();
    let row_step = height.div_ceil(GRID_ROWS).max(1);
    let column_step = width.div_ceil(GRID_COLUMNS).max(1);
    let depth_at = |row: usize, column: usize| valid_depth(map.depth_m[[row, column]]);
    let mut points = Vec::new();
    for row in (row_step / 2..height).step_by(row_step) {
        for column in (column_step / 2..width).step_by(column_step) {
            let Some(depth_m) = depth_at(row, column).filter(|&z| z < near_m) else {
                continue;
            };
            let beside = [column.checked_sub(column_step), Some(column + column_step)];
            let interior = beside.into_iter().all(|neighbour| {
                neighbour
                    .filter(|&c| c < width)
                    .and_then(|c| depth_at(row, c))
                    .is_some_and(|z| (z - depth_m).abs() < INLIER_M)
            });
            points.push(KeyPoint {
                position_m: intrinsics.back_project(column as f64, row as f64, depth_m),
                interior,
            });
        }
    }
    points
}

/// The (right, forward) shift beyond the modelled motion that best lays `keyframe`'s points
/// onto the new frame, each `None` when the cost hardly depends on it. `depth_at` gives the
/// new frame's depth where a point projects: `None` outside the image, `Some(None)` where
/// the pixel has no return.
fn align(
    keyframe: &Keyframe,
    intrinsics: &Intrinsics,
    depth_at: &impl Fn([f64; 3]) -> Option<Option<f64>>,
) -> [Option<f64>; 2] {
    // Only points that stay in the image whatever the shift searched count: a shift must
    // not win by pushing badly fitting points out of the view.
    let limit_m = MAX_ERROR_MPS * keyframe.age_s;
    let stays_in_view = |point: &KeyPoint| {
        let [x, y, z] = point.position_m;
        if z <= limit_m {
            return false;
        }
        // How far in pixels the searched shifts can move the point: sideways by the right
        // shift, and away from the centre by the forward one.
        let column = intrinsics.cx_px + intrinsics.fx_px * x / z;
        let row = intrinsics.cy_px + intrinsics.fy_px * y / z;
        let reach = |focal_px: f64, offset_m: f64, lateral: bool| {
            let expansion = focal_px * offset_m.abs() * limit_m / (z * (z - limit_m));
            expansion
                + if lateral {
                    focal_px * limit_m / (z - limit_m)
                } else {
                    0.0
                }
        };
        let (column_reach, row_reach) = (
            reach(intrinsics.fx_px, x, true),
            reach(intrinsics.fy_px, y, false),
        );
        let within =
            |at: f64, reach: f64, size: usize| at - reach >= -0.5 && at + reach < size as f64 - 0.5;
        within(column, column_reach, intrinsics.width_px)
            && within(row, row_reach, intrinsics.height_px)
    };
    let turn = RightTurn::by(keyframe.turned_rad);
    let points: Vec<KeyPoint> = keyframe
        .points
        .iter()
        .map(|point| keyframe.now(turn, point))
        .filter(stays_in_view)
        .collect();
    // Edges fix the lateral shift; depths off the edges fix the forward one. Both costs
    // come from one pass over the points: (lateral over all, forward over the interior).
    let costs_over = |points: &[KeyPoint], right_m: f64, forward_m: f64| -> [f64; 2] {
        let (mut lateral, mut forward) = (0.0, 0.0);
        for point in points {
            let [x, y, z] = point.position_m;
            let seen_at = [x - right_m, y, z - forward_m];
            let cost = depth_at(seen_at).flatten().map_or(1.0, |depth_m| {
                let miss = (depth_m - seen_at[2]) / INLIER_M;
                (miss * miss).min(1.0)
            });
            lateral += cost;
            if point.interior {
                forward += cost;
            }
        }
        [lateral, forward]
    };
    let costs = |right_m, forward_m| costs_over(&points, right_m, forward_m);
    let sparse: Vec<KeyPoint> = points
        .iter()
        .copied()
        .step_by(COARSE_POINT_STRIDE)
        .collect();
    let lateral_cost = |right_m, forward_m| costs(right_m, forward_m)[0];
    let forward_cost = |right_m, forward_m| costs(right_m, forward_m)[1];
    // A forward error moves off-centre points sideways in the image as the frame expands,
    // so the two shifts are searched together on a coarse grid (over a sample of the points),
    // then refined in turn over all of them.
    let steps = (limit_m / COARSE_STEP_M).floor() as i64;
    let shifts = || (-steps..=steps).map(|i| i as f64 * COARSE_STEP_M);
    let (mut right, mut forward, mut best) = (0.0, 0.0, f64::INFINITY);
    for right_m in shifts() {
        for forward_m in shifts() {
            let [lateral, forward_only] = costs_over(&sparse, right_m, forward_m);
            let cost = lateral + forward_only;
            if cost < best {
                (right, forward, best) = (right_m, forward_m, cost);
            }
        }
    }
    let refine = |cost: &dyn Fn(f64) -> f64, centre: f64| -> f64 {
        let steps = (COARSE_STEP_M / FINE_STEP_M).round() as i64;
        (-steps..=steps)
            .map(|i| centre + i as f64 * FINE_STEP_M)
            .map(|shift| (shift, cost(shift)))
            .fold((centre, f64::INFINITY), |best, candidate| {
                if candidate.1 < best.1 {
                    candidate
                } else {
                    best
                }
            })
            .0
    };
    let right = refine(&|r| lateral_cost(r, forward), right);
    let forward = refine(&|f| forward_cost(right, f), forward);
    let d = EVIDENCE_SHIFT_M;
    let evidence = |cost: &dyn Fn(f64, f64) -> f64, off: [[f64; 2]; 2]| {
        let best = cost(right, forward);
        let [[r0, f0], [r1, f1]] = off;
        cost(r0, f0).min(cost(r1, f1)) - best >= MIN_EVIDENCE_POINTS
    };
    [
        evidence(&lateral_cost, [[right - d, forward], [right + d, forward]]).then_some(right),
        evidence(&forward_cost, [[right, forward - d], [right, forward + d]]).then_some(forward),
    ]
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// The default camera's scale: 384 × 288 px, f = 988 px (±11° across), centred.
    const FOCAL_PX: f64 = 988.0;
    const CENTRE_PX: (f64, f64) = (191.5, 143.5);
    const SIZE_PX: (usize, usize) = (384, 288);

    /// The depth (along the axis) of a vertical pole of `radius_m` at (`x_m`, `z_m`) in the
    /// camera frame, seen through column `column`; `None` where the ray misses it.
    fn pole_depth_m(column: usize, [x_m, z_m]: [f64; 2], radius_m: f64) -> Option<f64> {
        // The ray (s·t, t) meets (X − x)² + (Z − z)² = r² where
        // (1 + s²) t² − 2 (s x + z) t + x² + z² − r² = 0; the nearer root is the face seen.
        let slope = (column as f64 - CENTRE_PX.0) / FOCAL_PX;
        let a = 1.0 + slope * slope;
        let b = slope * x_m + z_m;
        let c = x_m * x_m + z_m * z_m - radius_m * radius_m;
        let discriminant = b * b - a * c;
        (discriminant >= 0.0).then(|| (b - discriminant.sqrt()) / a)
    }

    /// The default camera's depth map of poles of radius 0.15 m at the camera-frame (x, z)
    /// centres given: no return beside them.
    pub(in crate::planner) fn frame(poles: &[[f64; 2]]) -> DepthMap {
        let mut map = DepthMap::zeros(SIZE_PX.1, SIZE_PX.0);
        for column in 0..SIZE_PX.0 {
            let nearest = poles
                .iter()
                .filter_map(|&pole| pole_depth_m(column, pole, 0.15))
                .min_by(f64::total_cmp);
            if let Some(depth_m) = nearest {
                map.depth_m.column_mut(column).fill(depth_m as f32);
            }
        }
        map
    }

    pub(in crate::planner) fn intrinsics() -> Intrinsics {
        Intrinsics {
            fx_px: FOCAL_PX,
            fy_px: FOCAL_PX,
            cx_px: CENTRE_PX.0,
            cy_px: CENTRE_PX.1,
            width_px: SIZE_PX.0,
            height_px: SIZE_PX.1,
        }
    }

    /// Flies 2.5 s toward `poles` (camera-frame (x, z) at the start) commanding 0.5 m/s ahead
    /// while the vehicle truly moves faster by `error_mps` (right, forward): the modelled
    /// response to the command plus that. Returns the error estimate.
    fn fly(poles: &[[f64; 2]], error_mps: [f64; 2]) -> Odometry {
        let mut odometry = Odometry::default();
        let dt_s = 0.05;
        let mut position_m = [0.0f64; 2];
        let command = [0.0, 0.0, 0.5];
        let mut modelled_mps = [0.0f64; 2];
        for _ in 0..50 {
            let moved_m = odometry.advance(&[(command, dt_s)], 0.0);
            assert!(moved_m.iter().all(|m| m.is_finite()));
            let response = 1.0 - (-dt_s / RESPONSE_TIME_S).exp();
            let before = modelled_mps;
            modelled_mps[1] += response * (command[2] - modelled_mps[1]);
            position_m[0] += error_mps[0] * dt_s;
            position_m[1] += 0.5 * (before[1] + modelled_mps[1]) * dt_s + error_mps[1] * dt_s;
            let seen: Vec<[f64; 2]> = poles
                .iter()
                .map(|&[x, z]| [x - position_m[0], z - position_m[1]])
                .collect();
            odometry.observe(&frame(&seen), &intrinsics(), 3.5, dt_s);
        }
        odometry
    }

    #[test]
    fn a_sideways_drift_is_measured_from_the_poles_it_moves_across_the_view() {
        let poles = [[0.1, 3.0], [-0.4, 3.3]];
        let odometry = fly(&poles, [0.1, 0.0]);
        let [right, forward] = odometry.error_mps();
        assert!((right - 0.1).abs() < 0.01, "{right}");
        assert!(forward.abs() < 0.01, "{forward}");
        let odometry = fly(&poles, [-0.06, 0.05]);
        let [right, forward] = odometry.error_mps();
        assert!((right + 0.06).abs() < 0.01, "{right}");
        assert!((forward - 0.05).abs() < 0.01, "{forward}");
    }

    #[test]
    fn a_wall_measures_the_forward_error_only_and_open_space_nothing() {
        // A frontoparallel wall 2 m ahead over the whole view: depths, but no edges.
        let wall = |distance_m: f64| {
            let mut map = DepthMap::zeros(SIZE_PX.1, SIZE_PX.0);
            map.depth_m.fill(distance_m as f32);
            map
        };
        let mut odometry = Odometry::default();
        let (dt_s, error_mps) = (0.05, [0.08, 0.05]);
        let mut modelled_mps = 0.0f64;
        let mut travelled_m = 0.0;
        for _ in 0..40 {
            odometry.advance(&[([0.0, 0.0, 0.5], dt_s)], 0.0);
            let before = modelled_mps;
            modelled_mps += (1.0 - (-dt_s / RESPONSE_TIME_S).exp()) * (0.5 - modelled_mps);
            travelled_m += 0.5 * (before + modelled_mps) * dt_s + error_mps[1] * dt_s;
            odometry.observe(&wall(2.0 - travelled_m), &intrinsics(), 3.0, dt_s);
        }
        let [right, forward] = odometry.error_mps();
        assert_eq!(
            right, 0.0,
            "a wall has no edge to read a sideways shift off"
        );
        assert!((forward - 0.05).abs() < 0.01, "{forward}");
        // Open space: no return anywhere. Unmeasured, the estimate fades with the error's
        // correlation time.
        for _ in 0..80 {
            odometry.advance(&[([0.0, 0.0, 0.5], dt_s)], 0.0);
            odometry.observe(
                &DepthMap::zeros(SIZE_PX.1, SIZE_PX.0),
                &intrinsics(),
                3.0,
                dt_s,
            );
        }
        let faded = odometry.error_mps()[1];
        let expected = forward * (-80.0 * dt_s / ERROR_TIME_S).exp();
        assert!((faded - expected).abs() < 1e-9, "{faded} {expected}");
        odometry.clear();
        assert_eq!(odometry.error_mps(), [0.0, 0.0]);
    }

    #[test]
    fn a_past_frame_moves_and_turns_with_the_camera_step_by_step() {
        let mut odometry = Odometry::default();
        let point = KeyPoint {
            position_m: [0.3, -0.1, 2.0],
            interior: true,
        };
        odometry.keyframes.push_back(Keyframe {
            points: vec![point],
            moved_m: [0.0; 3],
            turned_rad: 0.0,
            age_s: 0.0,
        });
        // Each step moves the point against the motion, then turns it against the turn.
        let mut expected = point.position_m;
        for (command_mps, turned_rad) in [([0.2, 0.0, 0.5], 0.3), ([-0.1, 0.05, 0.4], -0.5)] {
            let [x, y, z] = expected;
            let [dx, dy, dz] = odometry.advance(&[(command_mps, 0.05)], turned_rad);
            expected = RightTurn::by(turned_rad).apply([x - dx, y - dy, z - dz]);
        }
        let keyframe = &odometry.keyframes[0];
        let now = keyframe.now(RightTurn::by(keyframe.turned_rad), &point);
        for (got, want) in now.position_m.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{now:?} {expected:?}");
        }
    }

    /// Flies a planner `steps` frames toward `poles` (camera-frame (x, z) centres at the
    /// start). The vehicle flies each command a frame late, as the simulator's loop does,
    /// through the modelled response, and drifts right at `drift_mps`; it never turns, so
    /// neither may the planner. Returns the planner and each frame's command (right,
    /// forward) and lateral error estimate.
    fn fly_planner(
        config: &crate::planner::PlannerConfig,
        poles: &[[f64; 2]],
        drift_mps: f64,
        steps: usize,
    ) -> (crate::planner::Planner, Vec<[f64; 2]>, Vec<f64>) {
        use crate::planner::{Planner, PlannerConfig, PlannerInput};
        let config = PlannerConfig {
            yaw_gain_per_s: 0.0,
            ..config.clone()
        };
        let mut planner = Planner::new(config, intrinsics()).unwrap();
        let dt_s = 0.05;
        let (mut flown, mut landing) = ([0.0f64; 2], [0.0f64; 2]);
        let (mut velocity_mps, mut position_m) = ([0.0f64; 2], [0.0f64; 2]);
        let (mut commands, mut errors) = (Vec::new(), Vec::new());
        for _ in 0..steps {
            let response = 1.0 - (-dt_s / RESPONSE_TIME_S).exp();
            for axis in 0..2 {
                let before = velocity_mps[axis];
                velocity_mps[axis] += response * (flown[axis] - before);
                position_m[axis] += 0.5 * (before + velocity_mps[axis]) * dt_s;
            }
            position_m[0] += drift_mps * dt_s;
            let seen: Vec<[f64; 2]> = poles
                .iter()
                .map(|&[x, z]| [x - position_m[0], z - position_m[1]])
                .collect();
            let plan = planner
                .plan(PlannerInput::Depth(&frame(&seen)), dt_s as f32)
                .unwrap();
            let command = [
                plan.command.right_mps.into(),
                plan.command.forward_mps.into(),
            ];
            (flown, landing) = (landing, command);
            commands.push(command);
            errors.push(planner.velocity_error_mps()[0]);
        }
        (planner, commands, errors)
    }

    #[test]
    fn the_planner_cancels_a_measured_drift_while_flying_forward() {
        use crate::planner::PlannerConfig;
        let drift_mps = 0.08;
        for visual_odometry in [true, false] {
            // Z_F 0.5 m, faces too: the poles, 2.3 m ahead and nearer than 1.3 m only after
            // 2 s, are never dodged, so any sideways command is the course hold's.
            let config = PlannerConfig {
                foreground_depth_m: 0.5,
                wide_face_depth_m: 0.5,
                brake_distance_m: 0.3,
                smoothing_time_s: 0.0,
                max_accel_mps2: 100.0,
                visual_odometry,
                ..PlannerConfig::default()
            };
            let poles = [[0.25, 2.3], [-0.3, 2.6]];
            let (planner, commands, _) = fly_planner(&config, &poles, drift_mps, 40);
            let [right_mps, forward_mps] = commands[commands.len() - 1];
            if visual_odometry {
                assert!((right_mps + drift_mps).abs() < 0.015, "{right_mps}");
                assert!((planner.velocity_error_mps()[0] - drift_mps).abs() < 0.015);
            } else {
                assert_eq!(right_mps, 0.0);
            }
            assert_eq!(forward_mps, 0.5);
        }
    }

    #[test]
    fn a_dodge_flown_a_frame_late_reads_no_error() {
        // Poles 0.2 m right and 0.25 m left of the track, 2.2 and 2.4 m ahead: the planner
        // dodges between them at up to 0.2 m/s once they read nearer than Z_F. Without
        // drift the vehicle flies exactly the modelled response to each command, a frame
        // late, so every alignment finds no shift. A model that had each command act at
        // once reads the lag of each change of speed as an error (0.007 m/s here). The
        // 0.15 m between the poles would join them into one face, dodged from further and
        // with no way between; dodged as poles, they keep the dodge this test measures.
        let config = crate::planner::PlannerConfig {
            max_lateral_mps: 0.2,
            wide_face_depth_m: crate::planner::PlannerConfig::default().foreground_depth_m,
            lateral_within_view: false,
            ..crate::planner::PlannerConfig::default()
        };
        let poles = [[0.2, 2.2], [-0.25, 2.4]];
        let (_, commands, errors) = fly_planner(&config, &poles, 0.0, 40);
        let dodge_mps = commands.iter().map(|c| c[0].abs()).fold(0.0, f64::max);
        assert!(dodge_mps > 0.1, "{dodge_mps}");
        let worst_mps = errors.iter().map(|e| e.abs()).fold(0.0, f64::max);
        assert!(worst_mps < 0.002, "{worst_mps}");
    }
}
