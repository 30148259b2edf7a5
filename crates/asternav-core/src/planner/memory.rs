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
//!
//! The memory knows only what the frames showed. This module also owns the other half of
//! that knowledge, the [`SeenSpace`]: the poses of recent frames and how far each sampled
//! column showed free space, from which the planner tells space that a frame showed free
//! from space that no frame showed (beside the view, or behind a nearer obstacle).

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

    /// The sampled rows, top to bottom.
    pub fn rows(&self) -> impl Iterator<Item = usize> + '_ {
        self.rows.clone().into_iter().flatten().step_by(self.step)
    }

    /// The sampled columns, left to right.
    pub fn columns(&self) -> impl Iterator<Item = usize> + '_ {
        self.columns
            .clone()
            .into_iter()
            .flatten()
            .step_by(self.step)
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

/// The 210 mm drone's radius, m.
pub const BODY_RADIUS_M: f64 = 0.105;

/// How far beside the vehicle's body the seen space is searched, m: a reach of this much
/// already allows `max_lateral_mps` of 1 m/s over [`SIDE_STOP_TIME_S`].
pub const SEEN_SEARCH_M: f64 = 0.5;

/// The steps in which the seen space beside the body is searched, m.
const SEEN_STEP_M: f64 = 0.02;

/// The steps along the vehicle's length in which the body's flank is tested, m.
const FLANK_STEP_M: f64 = 0.05;

/// One recent frame's view of the space at the camera's height, for [`SeenSpace`].
#[derive(Debug, Clone, PartialEq)]
struct PastView {
    /// Where the camera was, (x, z) in the newest camera frame, m.
    origin_m: [f64; 2],
    /// Its optical axis then, a unit (x, z) in the newest camera frame.
    axis: [f64; 2],
    /// Time since the frame, s.
    age_s: f64,
    /// Per sampled column, left to right: how far along it the frame showed free space
    /// within the height band, m (0 where it showed nothing).
    free_m: Vec<f64>,
}

/// The space recent frames have shown free at the vehicle's height, and the space its body
/// has flown through: where a sidestep can go without entering space that no frame showed.
///
/// The view is ±11° wide, and an obstacle it never showed (beside the course, or hidden
/// behind a nearer one) is not in the [`ObstacleMemory`]; only the space the frames did show
/// free is known to be free. Each frame adds its camera's pose and, per sampled column, how
/// far the column showed free space within the height band. The views move and turn with
/// the vehicle like the remembered points, and are forgotten after the same time.
#[derive(Debug, Clone)]
pub struct SeenSpace {
    /// x/z of each sampled column's ray, increasing; evenly spaced.
    column_slopes: Vec<f64>,
    /// Oldest first.
    views: VecDeque<PastView>,
}

impl SeenSpace {
    /// Seen space for frames sampled on `columns` (the [`SampleGrid`]'s), whose rays have
    /// the slopes `slope(column)`.
    pub fn new(grid: &SampleGrid, slope: impl Fn(usize) -> f64) -> Self {
        Self {
            column_slopes: grid.columns().map(slope).collect(),
            views: VecDeque::new(),
        }
    }

    /// Forgets every view.
    pub fn clear(&mut self) {
        self.views.clear();
    }

    /// The vehicle moved by `displacement_m` and turned right by `turned_rad` over `dt_s`
    /// (as [`ObstacleMemory::advance`]); views older than `keep_s` are forgotten.
    pub fn advance(&mut self, displacement_m: [f64; 3], turned_rad: f64, dt_s: f64, keep_s: f64) {
        let turn = RightTurn::by(turned_rad);
        self.views.retain_mut(|view| {
            let [x, _, z] =
                turn.after_moving([view.origin_m[0], 0.0, view.origin_m[1]], displacement_m);
            let [axis_x, _, axis_z] = turn.apply([view.axis[0], 0.0, view.axis[1]]);
            view.origin_m = [x, z];
            view.axis = [axis_x, axis_z];
            view.age_s += dt_s;
            view.age_s <= keep_s
        });
    }

    /// Adds the newest frame's view: `free_m` per sampled column, as [`Self::new`]'s.
    /// At [`MAX_VIEWS`] the oldest goes.
    pub fn add(&mut self, free_m: Vec<f64>) {
        debug_assert_eq!(free_m.len(), self.column_slopes.len());
        if self.views.len() >= MAX_VIEWS {
            self.views.pop_front();
        }
        self.views.push_back(PastView {
            origin_m: [0.0, 0.0],
            axis: [0.0, 1.0],
            age_s: 0.0,
            free_m,
        });
    }

    /// Whether the point (x, z) at the camera's height (newest camera frame, m) is known
    /// free: the body flew through it, or a view showed it free.
    pub fn is_seen(&self, [x, z]: [f64; 2]) -> bool {
        self.views.iter().rev().any(|view| {
            let (dx, dz) = (x - view.origin_m[0], z - view.origin_m[1]);
            if dx.hypot(dz) <= BODY_RADIUS_M {
                return true;
            }
            let [axis_x, axis_z] = view.axis;
            let depth_m = dx * axis_x + dz * axis_z;
            let lateral_m = dx * axis_z - dz * axis_x;
            depth_m > 0.0 && self.free_along(&view.free_m, lateral_m / depth_m) >= depth_m
        })
    }

    /// How far a view showed free space along the ray of slope `slope`: the lesser of the
    /// two sampled columns either side of it; none beyond the outermost.
    fn free_along(&self, free_m: &[f64], slope: f64) -> f64 {
        let (Some(&first), Some(&last)) = (self.column_slopes.first(), self.column_slopes.last())
        else {
            return 0.0;
        };
        if !(first..=last).contains(&slope) {
            return 0.0;
        }
        if free_m.len() == 1 {
            return free_m[0];
        }
        let at = (slope - first) / (last - first) * (free_m.len() - 1) as f64;
        let (below, above) = (
            at.floor() as usize,
            (at.ceil() as usize).min(free_m.len() - 1),
        );
        free_m[below].min(free_m[above])
    }

    /// How far the vehicle can move toward one side (`to_right`, else left) with its body's
    /// flank, from [`BODY_RADIUS_M`] behind to `ahead_m` ahead, staying in known-free space,
    /// m, in [`SEEN_STEP_M`] steps up to [`SEEN_SEARCH_M`].
    pub fn reach_m(&self, to_right: bool, ahead_m: f64) -> f64 {
        let sign = if to_right { 1.0 } else { -1.0 };
        let flank_steps = ((ahead_m + BODY_RADIUS_M) / FLANK_STEP_M).ceil().max(1.0) as usize;
        let flank = |x: f64| {
            (0..=flank_steps).all(|step| {
                let z =
                    -BODY_RADIUS_M + (ahead_m + BODY_RADIUS_M) * step as f64 / flank_steps as f64;
                self.is_seen([x, z])
            })
        };
        let steps = (SEEN_SEARCH_M / SEEN_STEP_M).round() as usize;
        (1..=steps)
            .take_while(|&step| flank(sign * (BODY_RADIUS_M + step as f64 * SEEN_STEP_M)))
            .last()
            .map_or(0.0, |step| step as f64 * SEEN_STEP_M)
    }
}

/// The most views [`SeenSpace`] keeps: 6.4 s at 20 Hz, more than the default 3 s memory.
pub const MAX_VIEWS: usize = 128;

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

    /// Seen space for a three-column grid whose rays run at x/z = −0.19, 0 and 0.19: the
    /// ±11° view.
    fn three_column_space() -> SeenSpace {
        SeenSpace::new(&SampleGrid::new(3, 2), |column| {
            (column as f64 - 1.0) * 0.19
        })
    }

    #[test]
    fn a_view_shows_its_wedge_free_up_to_what_it_saw_and_the_body_its_own_disc() {
        let mut seen = three_column_space();
        // The left column saw a trunk 0.5 m away, the others nothing within 2 m.
        seen.add(vec![0.5, 2.0, 2.0]);
        assert!(
            seen.is_seen([0.1, 1.0]),
            "x/z 0.1, inside the wedge, 1 m of 2"
        );
        assert!(!seen.is_seen([0.3, 1.0]), "x/z 0.3, beside the wedge");
        assert!(!seen.is_seen([0.1, 2.5]), "beyond what the column showed");
        assert!(
            !seen.is_seen([-0.15, 1.0]),
            "x/z −0.15 lies between the columns of 0.5 m and 2 m: behind the trunk"
        );
        assert!(seen.is_seen([-0.05, 0.4]), "in front of the trunk");
        assert!(
            seen.is_seen([0.05, -0.05]),
            "0.071 m from the camera, inside the body"
        );
        assert!(
            !seen.is_seen([0.12, 0.0]),
            "beside the body, outside the view"
        );
    }

    #[test]
    fn the_reach_beside_the_body_is_what_an_earlier_view_covered() {
        let mut seen = three_column_space();
        seen.add(vec![2.0; 3]);
        // Nothing but the body's own disc is known beside it where it started.
        assert_eq!(seen.reach_m(true, 0.15), 0.0);
        // 1 m on, the flank's rearmost point, 0.105 m behind, lies 0.895 m ahead of the first
        // view, whose edge there is 0.19 × 0.895 = 0.170 m out: the flank at 0.105 + d m
        // stays inside for d = 0.06 and leaves it at 0.08.
        seen.advance([0.0, 0.0, 1.0], 0.0, 0.5, 3.0);
        seen.add(vec![2.0; 3]);
        assert!((seen.reach_m(true, 0.15) - 0.06).abs() < 1e-12);
        assert!((seen.reach_m(false, 0.15) - 0.06).abs() < 1e-12);
        // A trunk the first view saw 0.95 m away on the right leaves that side nothing: the
        // flank's front, 0.15 m ahead, lies 1.15 m from the first view, behind the trunk.
        let mut blocked = three_column_space();
        blocked.add(vec![2.0, 2.0, 0.95]);
        blocked.advance([0.0, 0.0, 1.0], 0.0, 0.5, 3.0);
        blocked.add(vec![2.0; 3]);
        assert_eq!(blocked.reach_m(true, 0.15), 0.0);
        assert!((blocked.reach_m(false, 0.15) - 0.06).abs() < 1e-12);
        // Views older than keep_s are forgotten with what they showed.
        seen.advance([0.0; 3], 0.0, 2.6, 3.0);
        assert_eq!(seen.views.len(), 1);
        assert_eq!(seen.reach_m(true, 0.15), 0.0);
    }

    #[test]
    fn a_turn_to_the_right_swings_an_earlier_view_to_the_left() {
        let mut seen = three_column_space();
        seen.add(vec![2.0; 3]);
        // A quarter turn right: what lay 1 m ahead and 0.1 m right (or left) now lies 1 m to
        // the left and 0.1 m ahead (or behind).
        seen.advance([0.0; 3], std::f64::consts::FRAC_PI_2, 0.05, 3.0);
        assert!(seen.is_seen([-1.0, 0.1]));
        assert!(seen.is_seen([-1.0, -0.1]));
        assert!(
            !seen.is_seen([0.1, 1.0]),
            "ahead now is beside the old view"
        );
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
