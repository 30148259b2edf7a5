//! The planner's short memory of obstacles that have left the view.
//!
//! The default camera sees ±11° across: an obstacle the vehicle is about to pass leaves the
//! image long before it is passed, and a dodge can then carry the vehicle sideways into it.
//! This module owns the points that keep it in mind. Each frame, the points the input showed
//! nearer than `memory_range_m` are remembered in the camera frame (x right, y down,
//! z forward), on a [`SampleGrid`] of the frame's pixels. Before the next frame they are
//! moved against the vehicle's commanded motion (dead reckoning over a few seconds: the
//! autopilot holds the heading, and its drift is centimetres per second). Points older
//! than `memory_s` are forgotten, and so are points between the new frame's outermost
//! samples, because that frame's samples replace them. A point in the thin margin beyond
//! the outermost samples is kept: an obstacle leaving the view slowly crosses that margin
//! on its way out, and no sample there would remember it again.
//!
//! The planner asks the memory one question: how far is the nearest remembered point
//! beside the vehicle, on the left and on the right. A point is beside it when its height
//! is within `side_clearance_m` of the camera's, and it lies between `side_clearance_m`
//! behind and [`SIDE_LOOKAHEAD_S`] of the current forward speed ahead, but at least
//! [`SIDE_SWEEP_AHEAD_M`] (braked, only what the drone's body sweeps comes beside it as it
//! moves sideways). The planner then caps the lateral speed
//! toward that side so the vehicle stops `side_clearance_m` short of it, and moves away
//! from a point already nearer than that, which the view-driven dodge stopped pushing
//! against when it left the view.

use std::collections::VecDeque;
use std::ops::RangeInclusive;

use super::RightTurn;

/// How far ahead, in seconds at the current forward speed, a remembered point still counts
/// as beside the vehicle: one that near is reached before a sidestep could be undone.
pub const SIDE_LOOKAHEAD_S: f64 = 1.0;

/// How far ahead a remembered point counts as beside the vehicle however slowly it flies,
/// m: a sidestep sweeps the 210 mm drone's 0.105 m radius, plus the 0.05 m that a 0.1 m/s
/// forward drift adds over [`SIDE_STOP_TIME_S`]. Braked 0.3–0.4 m before a face
/// (`brake_distance_m`), the face's remembered flanks lie beyond it, so they do not pin the
/// vehicle; a trunk beside it, its flank a few centimetres ahead, still holds it off.
pub const SIDE_SWEEP_AHEAD_M: f64 = 0.15;

/// The time over which a lateral speed toward a remembered obstacle must be able to stop
/// within the gap left, s: the autopilot's response lag (about 0.35 s in ArduPilot's
/// GUIDED mode) plus its deceleration.
pub const SIDE_STOP_TIME_S: f64 = 0.5;

/// The most points kept; beyond it the oldest go first. A frame adds at most
/// [`MAX_SAMPLES_PER_FRAME`], and points leave the view only at its edges, so this bound is
/// reached only when a wide view is full of near obstacles for seconds.
pub const MAX_POINTS: usize = 16_384;

/// Largest number of pixels of one frame sampled into the memory (a grid over the frame).
pub const MAX_SAMPLES_PER_FRAME: usize = 48 * 36;

/// The pixels of each frame the memory remembers: every `step`-th row and column from
/// `step / 2`, at most [`MAX_SAMPLES_PER_FRAME`] of them.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleGrid {
    step: usize,
    /// The first to the last sampled row and column; `None` when the frame is too small
    /// along that side for any sample.
    rows: Option<RangeInclusive<usize>>,
    columns: Option<RangeInclusive<usize>>,
}

impl SampleGrid {
    /// The grid for frames of `width_px` × `height_px`.
    pub fn new(width_px: usize, height_px: usize) -> Self {
        let pixels = (width_px * height_px) as f64;
        let step = ((pixels / MAX_SAMPLES_PER_FRAME as f64).sqrt().ceil() as usize).max(1);
        let first = step / 2;
        let sampled =
            |len: usize| (len > first).then(|| first..=first + (len - 1 - first) / step * step);
        Self {
            step,
            rows: sampled(height_px),
            columns: sampled(width_px),
        }
    }

    /// The sampled pixels, as (row, column).
    pub fn pixels(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let along = |range: &Option<RangeInclusive<usize>>| {
            range.clone().into_iter().flatten().step_by(self.step)
        };
        along(&self.rows).flat_map(move |row| along(&self.columns).map(move |column| (row, column)))
    }

    /// Whether the image position (column, row), in pixels, lies between the outermost
    /// samples, where a frame's samples stand for everything it shows.
    pub fn spans(&self, [column, row]: [f64; 2]) -> bool {
        let within = |range: &Option<RangeInclusive<usize>>, at: f64| {
            range
                .as_ref()
                .is_some_and(|range| (*range.start() as f64..=*range.end() as f64).contains(&at))
        };
        within(&self.columns, column) && within(&self.rows, row)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Remembered {
    /// Camera frame, m.
    position_m: [f64; 3],
    /// Time since it was seen, s.
    age_s: f64,
}

/// Remembered obstacle points, in the camera frame of the newest frame.
#[derive(Debug, Clone, Default)]
pub struct ObstacleMemory {
    /// Oldest first.
    points: VecDeque<Remembered>,
}

/// The nearest remembered obstacle on each side of the vehicle, lateral distances in m
/// (`f64::INFINITY` when there is none).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SideGaps {
    /// Nearest |x| among the points to the left (x < 0).
    pub left_m: f64,
    /// Nearest x among the points to the right (x ≥ 0).
    pub right_m: f64,
}

impl ObstacleMemory {
    /// Forgets every point.
    pub fn clear(&mut self) {
        self.points.clear();
    }

    /// How many points are remembered.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether nothing is remembered.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The vehicle moved by `displacement_m` (camera frame) and then turned right by
    /// `turned_rad` over `dt_s`: every point moves and turns the other way and ages. Points
    /// older than `keep_s`, and points for which `replaced(position)` holds (the new frame's
    /// samples stand for them), are forgotten.
    pub fn advance(
        &mut self,
        displacement_m: [f64; 3],
        turned_rad: f64,
        dt_s: f64,
        keep_s: f64,
        replaced: impl Fn([f64; 3]) -> bool,
    ) {
        let turn = RightTurn::by(turned_rad);
        self.points.retain_mut(|point| {
            point.position_m = turn.after_moving(point.position_m, displacement_m);
            point.age_s += dt_s;
            point.age_s <= keep_s && !replaced(point.position_m)
        });
    }

    /// Remembers a point seen now (camera frame, m). At capacity the oldest point goes.
    pub fn remember(&mut self, position_m: [f64; 3]) {
        if self.points.len() >= MAX_POINTS {
            self.points.pop_front();
        }
        self.points.push_back(Remembered {
            position_m,
            age_s: 0.0,
        });
    }

    /// The nearest points beside the vehicle: within `band_m` of the camera's height and
    /// between `band_m` behind and `ahead_m` ahead of it.
    pub fn side_gaps(&self, band_m: f64, ahead_m: f64) -> SideGaps {
        let mut gaps = SideGaps {
            left_m: f64::INFINITY,
            right_m: f64::INFINITY,
        };
        for &Remembered {
            position_m: [x, y, z],
            ..
        } in &self.points
        {
            if y.abs() > band_m || z < -band_m || z > ahead_m {
                continue;
            }
            let side = if x < 0.0 {
                &mut gaps.left_m
            } else {
                &mut gaps.right_m
            };
            *side = side.min(x.abs());
        }
        gaps
    }
}

impl SideGaps {
    /// The largest lateral speed toward each side, (left, right) in m/s, that stops
    /// `clearance_m` short of the nearest point within [`SIDE_STOP_TIME_S`]. A point nearer
    /// than `clearance_m` gives a negative limit: the speed at which to move away from it
    /// to restore the clearance in that time.
    pub fn speed_limits_mps(&self, clearance_m: f64) -> (f64, f64) {
        let limit = |gap_m: f64| (gap_m - clearance_m) / SIDE_STOP_TIME_S;
        (limit(self.left_m), limit(self.right_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn never(_: [f64; 3]) -> bool {
        false
    }

    #[test]
    fn points_move_against_the_vehicle_and_age_out() {
        let mut memory = ObstacleMemory::default();
        memory.remember([0.4, 0.0, 1.0]);
        // 0.5 m/s forward and 0.1 m/s right for 1 s, in eight steps (binary-exact times).
        for _ in 0..8 {
            memory.advance([0.0125, 0.0, 0.0625], 0.0, 0.125, 3.0, never);
        }
        let gaps = memory.side_gaps(0.3, 1.0);
        assert!((gaps.right_m - 0.3).abs() < 1e-9, "{gaps:?}");
        assert_eq!(gaps.left_m, f64::INFINITY);
        // The point is now 0.5 m ahead, beyond a 0.4 m look-ahead.
        assert_eq!(memory.side_gaps(0.3, 0.4).right_m, f64::INFINITY);
        for _ in 0..16 {
            memory.advance([0.0; 3], 0.0, 0.125, 3.0, never);
        }
        assert_eq!(memory.len(), 1, "3.0 s old is still kept");
        memory.advance([0.0; 3], 0.0, 0.125, 3.0, never);
        assert!(memory.is_empty(), "older than keep_s is forgotten");
    }

    #[test]
    fn a_turn_to_the_right_swings_remembered_points_to_the_left() {
        let mut memory = ObstacleMemory::default();
        memory.remember([0.5, 0.0, 1.5]);
        // 0.5 m forward, then a quarter turn right: the point 1 m ahead and 0.5 m right now
        // lies 1 m to the left and 0.5 m ahead.
        memory.advance(
            [0.0, 0.0, 0.5],
            std::f64::consts::FRAC_PI_2,
            0.125,
            3.0,
            never,
        );
        let [x, y, z] = memory.points[0].position_m;
        assert!((x + 1.0).abs() < 1e-12 && y == 0.0 && (z - 0.5).abs() < 1e-12);
        let gaps = memory.side_gaps(0.3, 1.0);
        assert!((gaps.left_m - 1.0).abs() < 1e-9, "{gaps:?}");
        assert_eq!(gaps.right_m, f64::INFINITY);
    }

    #[test]
    fn the_grid_samples_every_step_and_spans_its_outermost_samples() {
        // 384 × 288 px: ⌈√(110 592 / 1728)⌉ = 8, samples at 4, 12, …, 380 and 4, …, 284.
        let grid = SampleGrid::new(384, 288);
        let pixels: Vec<_> = grid.pixels().collect();
        assert_eq!(pixels.len(), 48 * 36);
        assert_eq!(pixels[0], (4, 4));
        assert_eq!(pixels[1], (4, 12));
        assert_eq!(*pixels.last().unwrap(), (284, 380));
        assert!(grid.spans([4.0, 4.0]) && grid.spans([380.0, 284.0]));
        // The margins beyond the outermost samples, still inside the image.
        assert!(!grid.spans([380.5, 100.0]) && !grid.spans([3.5, 100.0]));
        assert!(!grid.spans([100.0, 284.5]));
        // Small frames sample every pixel, so nothing in the image lies in a margin.
        let grid = SampleGrid::new(3, 2);
        assert_eq!(grid.pixels().count(), 6);
        assert!(grid.spans([0.0, 0.0]) && grid.spans([2.0, 1.0]));
        assert!(!grid.spans([2.2, 1.0]));
    }

    #[test]
    fn points_the_new_frame_sees_are_forgotten() {
        let mut memory = ObstacleMemory::default();
        memory.remember([0.1, 0.0, 1.0]);
        memory.remember([0.5, 0.0, 1.0]);
        // A view of ±11°: x/z within ±0.19.
        memory.advance([0.0; 3], 0.0, 0.05, 3.0, |[x, _, z]| {
            z > 0.0 && (x / z).abs() < 0.19
        });
        assert_eq!(memory.len(), 1);
        assert_eq!(memory.side_gaps(0.3, 2.0).right_m, 0.5);
    }

    #[test]
    fn only_points_at_the_vehicles_height_and_beside_it_count() {
        let mut memory = ObstacleMemory::default();
        for point in [
            [-0.6, 0.0, 0.2],
            [-0.5, 0.5, 0.0],  // below the band
            [-0.4, -0.5, 0.0], // above it
            [-0.2, 0.0, -0.5], // passed
            [-0.1, 0.0, 1.5],  // too far ahead
            [0.7, 0.2, -0.2],
        ] {
            memory.remember(point);
        }
        let gaps = memory.side_gaps(0.3, 1.0);
        assert_eq!((gaps.left_m, gaps.right_m), (0.6, 0.7));
        // (0.6 - 0.3) / 0.5 and (0.7 - 0.3) / 0.5; a gap under the clearance asks for a move
        // away: (0.6 - 0.65) / 0.5 toward the left is 0.1 m/s to the right.
        let (left, right) = gaps.speed_limits_mps(0.3);
        assert!((left - 0.6).abs() < 1e-12 && (right - 0.8).abs() < 1e-12);
        assert!((gaps.speed_limits_mps(0.65).0 + 0.1).abs() < 1e-12);
    }

    #[test]
    fn at_capacity_the_oldest_point_goes() {
        let mut memory = ObstacleMemory::default();
        memory.remember([-0.2, 0.0, 0.0]);
        for _ in 1..MAX_POINTS {
            memory.remember([5.0, 0.0, 0.0]);
        }
        assert_eq!(memory.side_gaps(0.3, 1.0).left_m, 0.2);
        memory.remember([5.0, 0.0, 0.0]);
        assert_eq!(memory.len(), MAX_POINTS);
        assert_eq!(memory.side_gaps(0.3, 1.0).left_m, f64::INFINITY);
    }
}
