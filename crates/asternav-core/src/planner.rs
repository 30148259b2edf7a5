//! The navigation policy (paper §IV, after Ajna and PeAR): keep flying straight and add only
//! the lateral and vertical motion that dodges obstacles nearer than the foreground depth
//! Z_F. This module owns the potential-field planner that turns one frame's perception
//! output into a body-frame velocity command, and the pinhole intrinsics it back-projects
//! with.
//!
//! Two inputs, one output:
//! - **Depth** ([`DepthMap`], AsterNet): a pixel is foreground when its depth minus
//!   `caution_sigmas` standard deviations is nearer than Z_F. Each foreground pixel, back
//!   projected to a point p at that cautious depth z, pushes with −(p / z) / z²; the summed
//!   push, per pixel of the frame, is added to a unit pull straight ahead. A face, a row's
//!   span wider than `wide_face_width_m` nearer than `wide_face_depth_m` (gaps the drone
//!   cannot pass do not break it), is foreground from that depth on, since a wall needs a
//!   climb or a long sidestep begun while its edge is still in view.
//! - **Foreground mask** (the classical DoG path): when the central window holds
//!   foreground, steer toward the centroid of the largest free region (PeAR's rule). A
//!   free region of no more than `min_foreground_fraction` of the frame is a speck of the
//!   mask, not a way through; with no other, the vehicle stops and slides right by
//!   [`WEAK_DODGE_SHARE`] of `max_lateral_mps`.
//!
//! The push alone has a blind spot: a centred, symmetric obstacle pushes equally both ways
//! and cancels. So in depth mode, when the central window is blocked and the push is weaker
//! than [`WEAK_DODGE_SHARE`] of the limits, the planner steers by PeAR's rule too, over the
//! pixels seen free (beyond Z_F, or a face's depth). Whenever it steers by free space (either mode) and that steer is
//! weak as well, it sidesteps at least that share of `max_lateral_mps` toward the free
//! centroid's side, to the right on an exact tie, so no scene leaves it creeping straight
//! into an obstacle. With the centre blocked and no free pixel at all, or foreground in the
//! central window nearer than `brake_distance_m`, the forward speed is zero: it hovers and
//! dodges only.
//!
//! The view is narrow (±11° across with the default camera), so obstacles leave it long
//! before they are passed. The planner remembers what it saw nearer than `memory_range_m`
//! for `memory_s`, moved by its own commands ([`memory`]), and caps the lateral speed
//! toward a remembered obstacle beside the vehicle so that it stops `side_clearance_m`
//! short of it; from one already nearer it sidesteps away, and between two such obstacles
//! it stops and centres.
//!
//! The vehicle does not move exactly as commanded: the autopilot's drift and the gusts carry
//! it sideways, out of the narrow strip its view swept. In depth mode the planner measures
//! that error from its own frames ([`odometry`]), moves its memory by the estimated true
//! motion, and while flying forward subtracts the lateral error from its command, so the
//! vehicle holds the track it can see.
//!
//! The view covers a narrow wedge ahead, so the planner moves sideways only as fast as
//! that wedge has covered the way (`lateral_within_view`): a faster sidestep carries the
//! body into space no frame has shown.
//!
//! The nose holds the start heading unless `yaw_gain_per_s` turns it toward the commanded
//! motion. A turning planner dead-reckons its heading from its own turn commands, pulls
//! its cruise along the start heading, and turns its memory and odometry with the camera.
//!
//! Frames: camera x right, y down, z forward; the command is MAVLink body FRD (forward,
//! right, down), so camera x → right, camera y → down, camera z → forward. The dodge is
//! clamped (keeping its direction), low-pass filtered and rate limited, in that order, so
//! the output always respects the limits and is finite whatever the input holds.

use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use crate::depth::DepthMap;
use crate::optics::Camera;
use memory::{ObstacleMemory, SIDE_LOOKAHEAD_S, SIDE_SWEEP_AHEAD_M, SampleGrid};
use odometry::Odometry;

/// Why the planner refused a configuration or an input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlannerError {
    /// A configuration key, intrinsic or argument is outside its range.
    #[error("invalid planner parameter {name}: {reason}")]
    InvalidParameter {
        /// The key or argument, with its unit (e.g. `max_accel_mps2`).
        name: &'static str,
        /// Its allowed range and the value given.
        reason: String,
    },
    /// An input plane's size differs from the intrinsics'.
    #[error(
        "{what} is {}×{} px (rows × columns) but the planner's intrinsics are {}×{} px; \
         scale them with Intrinsics::scaled_to",
        got.0, got.1, expected.0, expected.1
    )]
    SizeMismatch {
        /// Which plane (`depth_m`, `sigma_m` or `foreground`).
        what: &'static str,
        /// (rows, columns) of the intrinsics.
        expected: (usize, usize),
        /// (rows, columns) given.
        got: (usize, usize),
    },
}

fn invalid(name: &'static str, reason: String) -> PlannerError {
    PlannerError::InvalidParameter { name, reason }
}

/// Pinhole intrinsics of the frames the planner sees, pixel centres at integers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Horizontal focal length, px.
    pub fx_px: f64,
    /// Vertical focal length, px.
    pub fy_px: f64,
    /// Principal point column, px.
    pub cx_px: f64,
    /// Principal point row, px.
    pub cy_px: f64,
    /// Columns.
    pub width_px: usize,
    /// Rows.
    pub height_px: usize,
}

impl Intrinsics {
    /// The camera's intrinsics at its working resolution.
    pub fn from_camera(camera: &Camera) -> Self {
        let focal_px = camera.focal_length_px();
        let (cx_px, cy_px) = camera.principal_point_px();
        Self {
            fx_px: focal_px,
            fy_px: focal_px,
            cx_px,
            cy_px,
            width_px: camera.sensor.working_width_px as usize,
            height_px: camera.sensor.working_height_px as usize,
        }
    }

    /// The same camera seen at `width_px × height_px` (a depth map resized from the frame):
    /// each axis scales by its size ratio, about the pixel edges, so the principal point of
    /// a centred camera stays centred.
    pub fn scaled_to(&self, width_px: usize, height_px: usize) -> Self {
        let scale_x = width_px as f64 / self.width_px as f64;
        let scale_y = height_px as f64 / self.height_px as f64;
        Self {
            fx_px: self.fx_px * scale_x,
            fy_px: self.fy_px * scale_y,
            cx_px: (self.cx_px + 0.5) * scale_x - 0.5,
            cy_px: (self.cy_px + 0.5) * scale_y - 0.5,
            width_px,
            height_px,
        }
    }

    /// The point in the camera frame (metres) seen at pixel (`column`, `row`) at `depth_m`
    /// along the optical axis.
    pub fn back_project(&self, column: f64, row: f64, depth_m: f64) -> [f64; 3] {
        [
            (column - self.cx_px) / self.fx_px * depth_m,
            (row - self.cy_px) / self.fy_px * depth_m,
            depth_m,
        ]
    }

    /// The image position (column, row), in pixels, of a point in the camera frame
    /// (metres) in front of the camera.
    pub fn project(&self, [x, y, z]: [f64; 3]) -> Option<[f64; 2]> {
        (z > 0.0).then(|| {
            [
                self.cx_px + self.fx_px * x / z,
                self.cy_px + self.fy_px * y / z,
            ]
        })
    }

    /// Checks for positive focal lengths and a non-empty, finite image.
    ///
    /// # Errors
    /// [`PlannerError::InvalidParameter`] naming the field.
    pub fn validate(&self) -> Result<(), PlannerError> {
        for (name, value) in [("fx_px", self.fx_px), ("fy_px", self.fy_px)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(
                    name,
                    format!("must be finite and > 0, got {value}"),
                ));
            }
        }
        for (name, value) in [("cx_px", self.cx_px), ("cy_px", self.cy_px)] {
            if !value.is_finite() {
                return Err(invalid(name, format!("must be finite, got {value}")));
            }
        }
        for (name, value) in [("width_px", self.width_px), ("height_px", self.height_px)] {
            if value == 0 {
                return Err(invalid(name, "must be > 0".to_owned()));
            }
        }
        Ok(())
    }
}

/// The planner's gains and limits. Defaults suit the paper's 210 mm drone flying at
/// 0.5 m/s through obstacles at 0.5–2.5 m.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// Cruise speed straight ahead, m/s, (0, 10]. Lateral and vertical dodges scale with it
    /// so the dodge angle stays the same at any speed.
    pub forward_speed_mps: f64,
    /// Z_F: obstacles nearer than this along the optical axis are foreground and get
    /// dodged, m, (0, 20]. The paper uses 0.5–1 m by scene clutter and speed. The default
    /// camera's ±11° view is narrower, and a dodge that starts nearer than 1.5 m leaves too
    /// little room to clear the paper's 1.2 m boxes (docs/flight.md, "Z_F and caution").
    pub foreground_depth_m: f64,
    /// Depth mode: a face wider than `wide_face_width_m` is foreground from this depth on,
    /// m, [foreground_depth_m, 20]; equal to Z_F, faces are dodged as any obstacle. A trunk
    /// is passed by a short sidestep, but a wall needs a climb or a long sidestep, and a box
    /// top 0.21 m above the camera leaves the ±8.3° vertical view 1.44 m before the box
    /// (docs/flight.md, "Wide faces from further").
    pub wide_face_depth_m: f64,
    /// Depth mode: how wide a row's run of pixels nearer than `wide_face_depth_m` must be,
    /// at the run's nearest depth, to count as a face, m, (0, 20]. The default 0.5 m is
    /// under the 0.58 m that the default camera's ±11° view spans at 1.5 m, so a face that
    /// fills the view there counts, and over a 0.4 m trunk.
    pub wide_face_width_m: f64,
    /// Depth mode: a gap narrower than this, at the nearer of the depths on either side of
    /// it, does not break a face: the drone cannot pass it, m, [0, 20]. The default is the
    /// paper's 210 mm drone.
    pub wide_face_gap_m: f64,
    /// Depth mode: how many standard deviations a depth is moved nearer before the Z_F test,
    /// so unsure pixels count as nearer, [0, 10]. AsterNet is least sure of dark and thin
    /// obstacles, so the caution is what has it dodge them in time.
    pub caution_sigmas: f64,
    /// Depth mode: cautious depths nearer than this count as this near, so one close pixel
    /// cannot outweigh the scene, m, (0, foreground_depth_m].
    pub min_range_m: f64,
    /// Depth mode: push per unit pull, m². The push is the mean over the frame's pixels of
    /// −(x/z, y/z)/z² over the foreground, so a wall over the left half of the default
    /// camera's view at 1 m pushes with about 0.05 m⁻²: the default 20 then dodges at about
    /// 1 m/s per 1 m/s of cruise, [0, 10000].
    pub repulsive_gain_m2: f64,
    /// Foreground mode: dodge speed per unit of the free centroid's image offset
    /// ((u − c_x)/f_x, (v − c_y)/f_y), per m/s of cruise. The default camera's image edge
    /// is 0.19 off-centre, [0, 1000].
    pub free_space_gain: f64,
    /// Largest right/left speed, m/s, (0, 10].
    pub max_lateral_mps: f64,
    /// Largest up/down speed, m/s, (0, 10].
    pub max_vertical_mps: f64,
    /// Largest change of the command vector per second, m/s², (0, 100]: the rate limit.
    pub max_accel_mps2: f64,
    /// Time constant of the first-order low-pass on the command, s, [0, 10]; 0 turns it off.
    pub smoothing_time_s: f64,
    /// Foreground covering less than this share of the frame (or of the central window) is
    /// ignored as specks, [0, 1).
    pub min_foreground_fraction: f64,
    /// Side of the central window as a share of each image side, (0, 1].
    pub central_window_fraction: f64,
    /// Share of the cruise speed kept when foreground fills the central window, [0, 1]; the
    /// speed falls linearly with the window's foreground share. When the planner brakes (no
    /// free pixel in view, or foreground within `brake_distance_m`) the speed is zero instead.
    pub blocked_speed_fraction: f64,
    /// Depth mode: foreground in a blocked central window whose cautious depth is nearer
    /// than this stops the forward motion (hover and dodge only), m, (0, foreground_depth_m].
    /// The default 0.4 m is about two of the paper's 210 mm drones.
    pub brake_distance_m: f64,
    /// How long an obstacle that left the view is remembered, s, [0, 30]; 0 turns the
    /// memory off. Dead reckoning on the planner's own commands drifts with time, and the
    /// default 3 s covers passing an obstacle seen at 1.5 m at the 0.5 m/s cruise.
    pub memory_s: f64,
    /// Points seen nearer than this (depth; DoG foreground counts as at Z_F) are
    /// remembered, m, (0, 20]. It must lie below the depth network's far limit (2.5 m for
    /// the shipped model, which reads open space as that far), or open space is remembered
    /// as a wall.
    pub memory_range_m: f64,
    /// Lateral clearance kept from a remembered obstacle beside the vehicle, m, [0, 5]:
    /// the 210 mm drone's radius plus a margin for the dead reckoning. It is also the
    /// height band within which a remembered point counts as beside the vehicle.
    pub side_clearance_m: f64,
    /// Depth mode: estimate the vehicle's true motion from the frames, move the memory by it
    /// and cancel the lateral velocity error while flying forward ([`odometry`]). Off, the
    /// memory moves by the commands and nothing is cancelled.
    pub visual_odometry: bool,
    /// Depth mode: points nearer than this are aligned by the visual odometry, m, (0, 20].
    /// Like `memory_range_m` it must lie below the depth network's far limit, but open space
    /// read at that limit only weakens an alignment, so it may come closer to it.
    pub odometry_range_m: f64,
    /// Hold the sideways speed to what the view has covered: at most the forward speed
    /// times the half-view's slope, plus [`WEAK_DODGE_SHARE`] of `max_lateral_mps` so that
    /// a braked vehicle still edges aside. A faster sidestep moves the body into space
    /// beside the ±11° view that no frame has shown (docs/flight.md, "Sidesteps within the
    /// view").
    pub lateral_within_view: bool,
    /// Turn rate per radian between the nose and the commanded velocity's direction, 1/s,
    /// [0, 20]: the camera turns to look where the vehicle goes, and the cruise pulls back
    /// along the start heading. 0, the default, never turns: the nose keeps the start
    /// heading (docs/flight.md "Yaw" measures both).
    pub yaw_gain_per_s: f64,
    /// Largest turn rate, rad/s, (0, 10].
    pub max_yaw_rate_radps: f64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            forward_speed_mps: 0.5,
            foreground_depth_m: 1.5,
            wide_face_depth_m: 2.0,
            wide_face_width_m: 0.5,
            wide_face_gap_m: 0.21,
            caution_sigmas: 2.0,
            min_range_m: 0.1,
            repulsive_gain_m2: 20.0,
            free_space_gain: 10.0,
            max_lateral_mps: 1.0,
            max_vertical_mps: 0.5,
            max_accel_mps2: 2.0,
            smoothing_time_s: 0.15,
            min_foreground_fraction: 0.002,
            central_window_fraction: 0.4,
            blocked_speed_fraction: 0.25,
            brake_distance_m: 0.4,
            memory_s: 3.0,
            memory_range_m: 2.0,
            side_clearance_m: 0.3,
            visual_odometry: true,
            odometry_range_m: 2.4,
            lateral_within_view: true,
            yaw_gain_per_s: 0.0,
            max_yaw_rate_radps: 1.0,
        }
    }
}

/// An interval end: whether the bound itself is allowed.
#[derive(Clone, Copy)]
enum End {
    Open(f64),
    Closed(f64),
}

fn check_range(name: &'static str, value: f64, low: End, high: End) -> Result<(), PlannerError> {
    let above = match low {
        End::Open(bound) => value > bound,
        End::Closed(bound) => value >= bound,
    };
    let below = match high {
        End::Open(bound) => value < bound,
        End::Closed(bound) => value <= bound,
    };
    if above && below {
        return Ok(());
    }
    let low = match low {
        End::Open(bound) => format!("({bound}"),
        End::Closed(bound) => format!("[{bound}"),
    };
    let high = match high {
        End::Open(bound) => format!("{bound})"),
        End::Closed(bound) => format!("{bound}]"),
    };
    Err(invalid(
        name,
        format!("must be in {low}, {high}, got {value}"),
    ))
}

impl PlannerConfig {
    /// Checks every key against its documented range.
    ///
    /// # Errors
    /// [`PlannerError::InvalidParameter`] naming the first bad key, its range and value.
    pub fn validate(&self) -> Result<(), PlannerError> {
        use End::{Closed, Open};
        let checks = [
            (
                "forward_speed_mps",
                self.forward_speed_mps,
                Open(0.0),
                Closed(10.0),
            ),
            (
                "foreground_depth_m",
                self.foreground_depth_m,
                Open(0.0),
                Closed(20.0),
            ),
            (
                "wide_face_depth_m",
                self.wide_face_depth_m,
                Closed(self.foreground_depth_m),
                Closed(20.0),
            ),
            (
                "wide_face_width_m",
                self.wide_face_width_m,
                Open(0.0),
                Closed(20.0),
            ),
            (
                "wide_face_gap_m",
                self.wide_face_gap_m,
                Closed(0.0),
                Closed(20.0),
            ),
            (
                "caution_sigmas",
                self.caution_sigmas,
                Closed(0.0),
                Closed(10.0),
            ),
            (
                "min_range_m",
                self.min_range_m,
                Open(0.0),
                Closed(self.foreground_depth_m),
            ),
            (
                "repulsive_gain_m2",
                self.repulsive_gain_m2,
                Closed(0.0),
                Closed(1e4),
            ),
            (
                "free_space_gain",
                self.free_space_gain,
                Closed(0.0),
                Closed(1e3),
            ),
            (
                "max_lateral_mps",
                self.max_lateral_mps,
                Open(0.0),
                Closed(10.0),
            ),
            (
                "max_vertical_mps",
                self.max_vertical_mps,
                Open(0.0),
                Closed(10.0),
            ),
            (
                "max_accel_mps2",
                self.max_accel_mps2,
                Open(0.0),
                Closed(100.0),
            ),
            (
                "smoothing_time_s",
                self.smoothing_time_s,
                Closed(0.0),
                Closed(10.0),
            ),
            (
                "min_foreground_fraction",
                self.min_foreground_fraction,
                Closed(0.0),
                Open(1.0),
            ),
            (
                "central_window_fraction",
                self.central_window_fraction,
                Open(0.0),
                Closed(1.0),
            ),
            (
                "blocked_speed_fraction",
                self.blocked_speed_fraction,
                Closed(0.0),
                Closed(1.0),
            ),
            (
                "brake_distance_m",
                self.brake_distance_m,
                Open(0.0),
                Closed(self.foreground_depth_m),
            ),
            ("memory_s", self.memory_s, Closed(0.0), Closed(30.0)),
            (
                "memory_range_m",
                self.memory_range_m,
                Open(0.0),
                Closed(20.0),
            ),
            (
                "side_clearance_m",
                self.side_clearance_m,
                Closed(0.0),
                Closed(5.0),
            ),
            (
                "odometry_range_m",
                self.odometry_range_m,
                Open(0.0),
                Closed(20.0),
            ),
            (
                "yaw_gain_per_s",
                self.yaw_gain_per_s,
                Closed(0.0),
                Closed(20.0),
            ),
            (
                "max_yaw_rate_radps",
                self.max_yaw_rate_radps,
                Open(0.0),
                Closed(10.0),
            ),
        ];
        // NaN fails every comparison, so it is reported like any other out-of-range value.
        for (name, value, low, high) in checks {
            check_range(name, value, low, high)?;
        }
        Ok(())
    }
}

/// One frame's perception output.
#[derive(Debug, Clone, Copy)]
pub enum PlannerInput<'a> {
    /// Metric depth with its uncertainty (AsterNet).
    Depth(&'a DepthMap),
    /// Foreground (`true`) / background mask at Z_F (the classical DoG path).
    Foreground(ArrayView2<'a, bool>),
}

/// A velocity in the MAVLink body frame FRD, m/s, and a yaw rate.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct VelocityCommand {
    /// Along the body's nose.
    pub forward_mps: f32,
    /// Toward the body's right.
    pub right_mps: f32,
    /// Toward the ground (body down).
    pub down_mps: f32,
    /// Turn rate about body down, rad/s: positive turns the nose to the right (clockwise
    /// seen from above), as MAVLink's `yaw_rate`.
    pub yaw_rate_radps: f32,
}

impl VelocityCommand {
    /// Hover in place.
    pub const HOLD: Self = Self {
        forward_mps: 0.0,
        right_mps: 0.0,
        down_mps: 0.0,
        yaw_rate_radps: 0.0,
    };

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        [
            self.forward_mps,
            self.right_mps,
            self.down_mps,
            self.yaw_rate_radps,
        ]
        .iter()
        .all(|v| v.is_finite())
    }

    fn from_frd([forward, right, down]: [f64; 3], yaw_rate_radps: f64) -> Self {
        Self {
            forward_mps: forward as f32,
            right_mps: right as f32,
            down_mps: down as f32,
            yaw_rate_radps: yaw_rate_radps as f32,
        }
    }
}

/// What the planner decided for one frame, with what it saw (for telemetry).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Plan {
    /// The command to send: clamped, smoothed and rate limited.
    pub command: VelocityCommand,
    /// This frame's clamped command before smoothing and rate limiting.
    pub target: VelocityCommand,
    /// Share of the frame's pixels that are foreground (specks included).
    pub foreground_fraction: f32,
    /// Share of the central window's pixels that are foreground.
    pub central_foreground_fraction: f32,
    /// Depth mode: the nearest cautious foreground depth, m; `None` without foreground or in
    /// foreground mode.
    pub nearest_foreground_m: Option<f32>,
}

/// Widest grid the free-space search runs on, columns: wider frames are searched on every
/// n-th pixel (see `Planner::largest_free_centroid`).
pub const FREE_SPACE_MAX_COLUMNS: usize = 96;

/// A dodge weaker than this share of its limits (the larger of |right| / `max_lateral_mps`
/// and |down| / `max_vertical_mps`) is too weak to clear a blocked centre. At the default
/// limits that is 0.1 m/s sideways: over 1 m of approach at the blocked 0.125 m/s, 0.8 m
/// of sidestep, enough to clear a pole and the drone's 0.1 m radius, after which the
/// obstacle is off-centre and the push takes over. Stronger dodges are left to the push,
/// which weighs depth.
pub const WEAK_DODGE_SHARE: f64 = 0.1;

/// How long after a frame's capture its command reaches the vehicle, s: one frame at the
/// runtime's 20 Hz. Until then the vehicle flies the command before it, so the dead
/// reckoning moves it by that one first. The simulator's loop has exactly this latency
/// (`sim::flight`); the runtime's measured capture-to-setpoint time is less.
pub const COMMAND_LATENCY_S: f64 = 0.05;

/// Time constant of the autopilot's response to a turn-rate command that the planner models
/// its heading with, s: ArduPilot Copter's attitude input shaping (`ATC_INPUT_TC`, 0.15 s by
/// default).
pub const YAW_RESPONSE_TIME_S: f64 = 0.15;

/// A turn of the camera to the right about its vertical axis, kept as its sine and cosine
/// so that turning many points costs no trigonometry per point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RightTurn {
    sin: f64,
    cos: f64,
}

impl RightTurn {
    /// A turn by `angle_rad` (negative: to the left).
    pub fn by(angle_rad: f64) -> Self {
        let (sin, cos) = angle_rad.sin_cos();
        Self { sin, cos }
    }

    /// Where a point (camera frame, m) lies once the camera has turned: what was ahead
    /// moves to the left. No turn leaves every coordinate exactly as it was.
    pub fn apply(self, [x, y, z]: [f64; 3]) -> [f64; 3] {
        [x * self.cos - z * self.sin, y, x * self.sin + z * self.cos]
    }

    /// Where a point (camera frame, m) lies once the camera has moved by `moved_m` (in the
    /// same axes) and then turned.
    pub fn after_moving(
        self,
        [x, y, z]: [f64; 3],
        [moved_x, moved_y, moved_z]: [f64; 3],
    ) -> [f64; 3] {
        self.apply([x - moved_x, y - moved_y, z - moved_z])
    }
}

/// What one frame's input says, before the limits.
struct Scene {
    foreground_pixels: usize,
    central_pixels: usize,
    /// (right, down) dodge per m/s of cruise, before the speck filter and clamps.
    dodge: [f64; 2],
    nearest_m: Option<f64>,
    /// Forward speed zero: the centre is blocked with no free space, or blocked too near.
    brake: bool,
    /// Largest lateral speeds (left, right) that the remembered obstacles allow, m/s.
    lateral_limits_mps: (f64, f64),
}

/// The cautious depth of a valid pixel (depth finite and > 0, sigma finite and ≥ 0), m;
/// `None` for an invalid one, which is neither foreground nor free.
fn cautious_depth_m(depth_m: f32, sigma_m: f32, caution_sigmas: f64) -> Option<f64> {
    let (depth_m, sigma_m) = (f64::from(depth_m), f64::from(sigma_m));
    let valid = depth_m.is_finite() && depth_m > 0.0 && sigma_m.is_finite() && sigma_m >= 0.0;
    valid.then_some(depth_m - caution_sigmas * sigma_m)
}

/// Calls `visit` with each face along one row of cautious depths: a span of pixels nearer
/// than `near_m` from its first to its last, where no gap between them is as wide as
/// `gap_m` at the nearest depth of the runs of near pixels on either side of it, and the
/// span's nearest depth, m. `pixel_slope`: 1/f_x.
fn for_each_face(
    cautious_m: &[Option<f64>],
    near_m: f64,
    gap_m: f64,
    pixel_slope: f64,
    mut visit: impl FnMut(std::ops::Range<usize>, f64),
) {
    // The face so far (its columns and nearest depth) and the run of near pixels still open
    // (its first column and nearest depth); one column past the row closes the last run.
    let mut face: Option<(std::ops::Range<usize>, f64)> = None;
    let mut run: Option<(usize, f64)> = None;
    for column in 0..=cautious_m.len() {
        let near = cautious_m
            .get(column)
            .copied()
            .flatten()
            .filter(|&z_m| z_m < near_m);
        run = match (near, run) {
            (Some(z_m), Some((start, run_m))) => Some((start, run_m.min(z_m))),
            (Some(z_m), None) => Some((column, z_m)),
            (None, Some((start, run_m))) => {
                face = Some(match face.take() {
                    Some((columns, face_m))
                        if ((start - columns.end) as f64 * pixel_slope * face_m.min(run_m))
                            < gap_m =>
                    {
                        (columns.start..column, face_m.min(run_m))
                    }
                    done => {
                        if let Some((columns, face_m)) = done {
                            visit(columns, face_m);
                        }
                        (start..column, run_m)
                    }
                });
                None
            }
            (None, None) => None,
        };
    }
    if let Some((columns, face_m)) = face {
        visit(columns, face_m);
    }
}

/// The potential-field planner. It keeps its scratch buffers and its last command, so a
/// planner allocates nothing per frame after its first free-space search.
#[derive(Debug, Clone)]
pub struct Planner {
    config: PlannerConfig,
    intrinsics: Intrinsics,
    /// (u − c_x)/f_x per column: x/z of the ray through the pixel centre.
    column_slope: Vec<f64>,
    /// (v − c_y)/f_y per row.
    row_slope: Vec<f64>,
    central_rows: std::ops::Range<usize>,
    central_columns: std::ops::Range<usize>,
    /// Free-space search: free-region label per pixel (0 = not yet visited).
    labels: Vec<u32>,
    /// Free-space search: flood-fill stack; each pixel enters it at most once.
    stack: Vec<usize>,
    /// Depth mode: each pixel's cautious depth, row-major.
    cautious_m: Vec<Option<f64>>,
    /// Depth mode: the depth nearer than which each pixel is foreground, row-major.
    foreground_from_m: Vec<f64>,
    /// The last command, FRD m/s.
    previous_frd: [f64; 3],
    /// The command before `previous_frd`, FRD m/s, which the vehicle still flies for
    /// [`COMMAND_LATENCY_S`] after each frame.
    earlier_frd: [f64; 3],
    /// The last turn-rate command and the one before it, rad/s (as the velocities above).
    previous_yaw_radps: f64,
    earlier_yaw_radps: f64,
    /// The vehicle's modelled turn rate ([`YAW_RESPONSE_TIME_S`]), rad/s.
    modelled_yaw_radps: f64,
    /// How far the nose has turned right of the start heading, the course, rad.
    heading_rad: f64,
    /// The horizontal half-view as a slope: x/z at the image's nearer side edge.
    view_slope: f64,
    /// Obstacles seen in recent frames, in the newest frame's camera frame.
    memory: ObstacleMemory,
    /// The pixels of each frame the memory remembers.
    memory_grid: SampleGrid,
    /// The estimated error of the vehicle's motion against the commands.
    odometry: Odometry,
}

/// The centred `fraction` of `0..len`, at least one element.
fn central_range(len: usize, fraction: f64) -> std::ops::Range<usize> {
    let inner = ((len as f64 * fraction).round() as usize).clamp(1, len);
    let start = (len - inner) / 2;
    start..start + inner
}

impl Planner {
    /// A planner for frames of the intrinsics' size, starting from [`VelocityCommand::HOLD`].
    ///
    /// # Errors
    /// [`PlannerError::InvalidParameter`] for a bad config key or intrinsic.
    pub fn new(config: PlannerConfig, intrinsics: Intrinsics) -> Result<Self, PlannerError> {
        config.validate()?;
        intrinsics.validate()?;
        let slopes = |len: usize, centre: f64, focal: f64| -> Vec<f64> {
            (0..len).map(|i| (i as f64 - centre) / focal).collect()
        };
        Ok(Self {
            column_slope: slopes(intrinsics.width_px, intrinsics.cx_px, intrinsics.fx_px),
            row_slope: slopes(intrinsics.height_px, intrinsics.cy_px, intrinsics.fy_px),
            central_rows: central_range(intrinsics.height_px, config.central_window_fraction),
            central_columns: central_range(intrinsics.width_px, config.central_window_fraction),
            labels: Vec::new(),
            stack: Vec::new(),
            cautious_m: Vec::new(),
            foreground_from_m: Vec::new(),
            previous_frd: [0.0; 3],
            earlier_frd: [0.0; 3],
            previous_yaw_radps: 0.0,
            earlier_yaw_radps: 0.0,
            modelled_yaw_radps: 0.0,
            heading_rad: 0.0,
            // A principal point outside the image leaves one side no view at all.
            view_slope: ((intrinsics.cx_px + 0.5)
                .min(intrinsics.width_px as f64 - 0.5 - intrinsics.cx_px)
                / intrinsics.fx_px)
                .max(0.0),
            memory: ObstacleMemory::default(),
            memory_grid: SampleGrid::new(intrinsics.width_px, intrinsics.height_px),
            odometry: Odometry::default(),
            config,
            intrinsics,
        })
    }

    /// Starts afresh, as [`Self::new`] left it: [`Self::reset`], and the heading counts from
    /// where the nose points now, the course of a new engagement or flight.
    pub fn restart(&mut self) {
        self.reset();
        self.heading_rad = 0.0;
    }

    /// The configuration in use.
    pub fn config(&self) -> &PlannerConfig {
        &self.config
    }

    /// The intrinsics in use.
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// Forgets the smoothing and rate-limit state, so the next command ramps up from hover,
    /// and the remembered obstacles, whose dead reckoning a fail-safe hold interrupts. The
    /// heading is kept: a hold commands no turn.
    pub fn reset(&mut self) {
        self.previous_frd = [0.0; 3];
        self.earlier_frd = [0.0; 3];
        self.previous_yaw_radps = 0.0;
        self.earlier_yaw_radps = 0.0;
        self.modelled_yaw_radps = 0.0;
        self.memory.clear();
        self.odometry.clear();
    }

    /// How far the nose has turned right of the start heading, by the planner's model of its
    /// own turn commands, rad.
    pub fn heading_rad(&self) -> f64 {
        self.heading_rad
    }

    /// The estimated velocity error, true minus modelled (right, forward), m/s: zero unless
    /// `visual_odometry` is on and depth frames have measured it.
    pub fn velocity_error_mps(&self) -> [f64; 2] {
        self.odometry.error_mps()
    }

    /// How many obstacle points the planner remembers.
    pub fn remembered_points(&self) -> usize {
        self.memory.len()
    }

    /// Plans one frame, `dt_s` after the previous one. Invalid pixels (depth 0 or negative,
    /// non-finite depth or sigma, negative sigma) are ignored: telling an empty or broken map
    /// from a clear view is the caller's fail-safe (see [`DepthMap::valid_fraction`]).
    ///
    /// # Errors
    /// [`PlannerError::SizeMismatch`] when the input's size differs from the intrinsics',
    /// [`PlannerError::InvalidParameter`] for a `dt_s` that is not finite and > 0.
    pub fn plan(&mut self, input: PlannerInput<'_>, dt_s: f32) -> Result<Plan, PlannerError> {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(invalid(
                "dt_s",
                format!("must be finite and > 0, got {dt_s}"),
            ));
        }
        match input {
            PlannerInput::Depth(map) => {
                self.check_size("depth_m", map.depth_m.dim())?;
                self.check_size("sigma_m", map.sigma_m.dim())?;
            }
            PlannerInput::Foreground(mask) => self.check_size("foreground", mask.dim())?,
        }
        let turned_rad = self.turn(f64::from(dt_s));
        let moved_m = self.dead_reckon(input, turned_rad, f64::from(dt_s));
        let lateral_limits_mps = self.recall(input, moved_m, turned_rad, f64::from(dt_s));
        let mut scene = match input {
            PlannerInput::Depth(map) => self.depth_scene(map),
            PlannerInput::Foreground(mask) => self.foreground_scene(&mask),
        };
        scene.lateral_limits_mps = lateral_limits_mps;
        let target = self.target(&scene);
        let yaw_target = self.yaw_rate_toward(target);
        let command = self.smooth_and_limit(target, f64::from(dt_s));
        let yaw_command = self.smooth_yaw_rate(yaw_target, f64::from(dt_s));
        let pixels = self.intrinsics.width_px * self.intrinsics.height_px;
        Ok(Plan {
            command: VelocityCommand::from_frd(command, yaw_command),
            target: VelocityCommand::from_frd(target, yaw_target),
            foreground_fraction: (scene.foreground_pixels as f64 / pixels as f64) as f32,
            central_foreground_fraction: self.central_fraction(scene.central_pixels) as f32,
            nearest_foreground_m: scene.nearest_m.map(|z| z as f32),
        })
    }

    fn check_size(&self, what: &'static str, got: (usize, usize)) -> Result<(), PlannerError> {
        let expected = (self.intrinsics.height_px, self.intrinsics.width_px);
        if got == expected {
            Ok(())
        } else {
            Err(PlannerError::SizeMismatch {
                what,
                expected,
                got,
            })
        }
    }

    fn central_fraction(&self, central_pixels: usize) -> f64 {
        central_pixels as f64 / (self.central_rows.len() * self.central_columns.len()) as f64
    }

    fn is_central(&self, row: usize, column: usize) -> bool {
        self.central_rows.contains(&row) && self.central_columns.contains(&column)
    }

    /// Whether the way ahead is blocked: the central window holds foreground beyond specks.
    fn is_blocked(&self, central_pixels: usize) -> bool {
        central_pixels > 0
            && self.central_fraction(central_pixels) >= self.config.min_foreground_fraction
    }

    /// The larger of |right| / `max_lateral_mps` and |down| / `max_vertical_mps` for a dodge
    /// given per m/s of cruise: above 1 the dodge exceeds a limit.
    fn limit_share(&self, dodge: [f64; 2]) -> f64 {
        let config = &self.config;
        let [right, down] = dodge.map(|d| (d * config.forward_speed_mps).abs());
        (right / config.max_lateral_mps).max(down / config.max_vertical_mps)
    }

    /// How far the vehicle turned right since the last frame, rad: the modelled response to
    /// the turn command before the last one for [`COMMAND_LATENCY_S`] and the last one after.
    fn turn(&mut self, dt_s: f64) -> f64 {
        let landed_s = COMMAND_LATENCY_S.min(dt_s);
        let mut turned_rad = 0.0;
        for (command_radps, leg_s) in [
            (self.earlier_yaw_radps, landed_s),
            (self.previous_yaw_radps, dt_s - landed_s),
        ] {
            let before = self.modelled_yaw_radps;
            let response = 1.0 - (-leg_s / YAW_RESPONSE_TIME_S).exp();
            self.modelled_yaw_radps += response * (command_radps - before);
            turned_rad += 0.5 * (before + self.modelled_yaw_radps) * leg_s;
        }
        self.heading_rad += turned_rad;
        turned_rad
    }

    /// How far the vehicle moved since the last frame (camera frame, m), flying the command
    /// before the last one for [`COMMAND_LATENCY_S`] and the last one after: with
    /// `visual_odometry`, the modelled response to them plus the error the frames measure,
    /// which this depth frame then updates; without, the commands themselves. The camera
    /// turned right by `turned_rad` over the same time.
    fn dead_reckon(&mut self, input: PlannerInput<'_>, turned_rad: f64, dt_s: f64) -> [f64; 3] {
        let landed_s = COMMAND_LATENCY_S.min(dt_s);
        let legs = [
            (self.earlier_frd, landed_s),
            (self.previous_frd, dt_s - landed_s),
        ]
        .map(|([forward, right, down], leg_s)| ([right, down, forward], leg_s));
        if !self.config.visual_odometry {
            return legs.iter().fold([0.0; 3], |moved_m, (command_mps, leg_s)| {
                std::array::from_fn(|axis| moved_m[axis] + command_mps[axis] * leg_s)
            });
        }
        let moved_m = self.odometry.advance(&legs, turned_rad);
        if let PlannerInput::Depth(map) = input {
            let near_m = self.config.odometry_range_m;
            self.odometry.observe(map, &self.intrinsics, near_m, dt_s);
        }
        moved_m
    }

    /// Moves the remembered obstacles by `moved` (camera frame, m) and turns them by
    /// `turned_rad` over `dt_s`, forgets the expired ones and those this frame's samples
    /// replace, takes the lateral speed limits from the rest, then remembers this frame's
    /// near points. Returns the limits (left, right), m/s.
    fn recall(
        &mut self,
        input: PlannerInput<'_>,
        moved: [f64; 3],
        turned_rad: f64,
        dt_s: f64,
    ) -> (f64, f64) {
        let config = &self.config;
        if config.memory_s == 0.0 {
            return (f64::INFINITY, f64::INFINITY);
        }
        let (intrinsics, grid) = (&self.intrinsics, &self.memory_grid);
        self.memory
            .advance(moved, turned_rad, dt_s, config.memory_s, |point| {
                intrinsics
                    .project(point)
                    .is_some_and(|pixel| grid.spans(pixel))
            });
        // Braked, a face ahead stays ahead: only what the vehicle is flying toward, or what
        // its body sweeps, can come beside it while it moves sideways.
        let ahead_m = (self.previous_frd[0].max(0.0) * SIDE_LOOKAHEAD_S).max(SIDE_SWEEP_AHEAD_M);
        let limits = self
            .memory
            .side_gaps(config.side_clearance_m, ahead_m)
            .speed_limits_mps(config.side_clearance_m);
        for (row, column) in grid.pixels() {
            let depth_m = match input {
                PlannerInput::Depth(map) => {
                    let depth_m = f64::from(map.depth_m[[row, column]]);
                    (depth_m.is_finite() && depth_m > 0.0).then_some(depth_m)
                }
                PlannerInput::Foreground(mask) => {
                    mask[[row, column]].then_some(config.foreground_depth_m)
                }
            };
            if let Some(depth_m) = depth_m.filter(|&z| z < config.memory_range_m) {
                let point = intrinsics.back_project(column as f64, row as f64, depth_m);
                self.memory.remember(point);
            }
        }
        limits
    }

    /// Fills `cautious_m` and `foreground_from_m` for `map`: Z_F, or the wide-face depth
    /// along each row's runs of pixels nearer than it that span `wide_face_width_m`.
    fn classify_depths(&mut self, map: &DepthMap) {
        let config = &self.config;
        self.cautious_m.clear();
        self.cautious_m.extend(
            map.depth_m
                .iter()
                .zip(&map.sigma_m)
                .map(|(&depth_m, &sigma_m)| {
                    cautious_depth_m(depth_m, sigma_m, config.caution_sigmas)
                }),
        );
        self.foreground_from_m.clear();
        self.foreground_from_m
            .resize(self.cautious_m.len(), config.foreground_depth_m);
        let wide_m = config.wide_face_depth_m;
        if wide_m <= config.foreground_depth_m {
            return;
        }
        let (width, pixel_slope) = (map.depth_m.ncols(), 1.0 / self.intrinsics.fx_px);
        let rows = self.cautious_m.chunks(width);
        for (cautious, from) in rows.zip(self.foreground_from_m.chunks_mut(width)) {
            for_each_face(
                cautious,
                wide_m,
                config.wide_face_gap_m,
                pixel_slope,
                |columns, nearest_m| {
                    if columns.len() as f64 * pixel_slope * nearest_m >= config.wide_face_width_m {
                        from[columns].fill(wide_m);
                    }
                },
            );
        }
    }

    fn depth_scene(&mut self, map: &DepthMap) -> Scene {
        self.classify_depths(map);
        let config = &self.config;
        let mut scene = Scene {
            foreground_pixels: 0,
            central_pixels: 0,
            dodge: [0.0; 2],
            nearest_m: None,
            brake: false,
            lateral_limits_mps: (f64::INFINITY, f64::INFINITY),
        };
        let mut free_pixels = 0usize;
        let mut nearest_central_m = f64::INFINITY;
        let mut push = [0.0f64; 2];
        let width = map.depth_m.ncols();
        let pixels = self
            .cautious_m
            .iter()
            .zip(&self.foreground_from_m)
            .enumerate();
        for (index, (&cautious_m, &foreground_from_m)) in pixels {
            let Some(cautious_m) = cautious_m else {
                continue;
            };
            if cautious_m >= foreground_from_m {
                free_pixels += 1;
                continue;
            }
            let (row, column) = (index / width, index % width);
            scene.foreground_pixels += 1;
            if self.is_central(row, column) {
                scene.central_pixels += 1;
                nearest_central_m = nearest_central_m.min(cautious_m);
            }
            let z_m = cautious_m.max(config.min_range_m);
            scene.nearest_m = Some(scene.nearest_m.map_or(z_m, |n: f64| n.min(z_m)));
            // The push of point p = z·(x/z, y/z, 1) is −(p/z)/z²: depth rather than range
            // makes a frontoparallel wall push evenly (range differs by < 3 % in the
            // 22° field) and keeps the lateral push linear in the image offset, so an
            // obstacle at one depth is always dodged away from its centroid.
            let weight = 1.0 / (z_m * z_m);
            push[0] -= self.column_slope[column] * weight;
            push[1] -= self.row_slope[row] * weight;
        }
        let pixels = map.depth_m.len() as f64;
        scene.dodge = push.map(|p| config.repulsive_gain_m2 * p / pixels);
        if !self.is_blocked(scene.central_pixels) {
            return scene;
        }
        // The brake test uses the cautious depth before the min_range_m floor, which exists
        // to bound the push, not to hide how near the obstacle is.
        scene.brake = free_pixels == 0 || nearest_central_m < config.brake_distance_m;
        if free_pixels > 0 && self.limit_share(scene.dodge) < WEAK_DODGE_SHARE {
            let (cautious_m, foreground_from_m) = (
                std::mem::take(&mut self.cautious_m),
                std::mem::take(&mut self.foreground_from_m),
            );
            let free = |row: usize, column: usize| {
                let index = row * width + column;
                cautious_m[index].is_some_and(|z_m| z_m >= foreground_from_m[index])
            };
            if let Some(dodge) = self.free_space_dodge(free, 0.0) {
                scene.dodge = dodge;
            }
            (self.cautious_m, self.foreground_from_m) = (cautious_m, foreground_from_m);
        }
        scene
    }

    fn foreground_scene(&mut self, mask: &ArrayView2<'_, bool>) -> Scene {
        let mut foreground_pixels = 0;
        let mut central_pixels = 0;
        for ((row, column), &foreground) in mask.indexed_iter() {
            if foreground {
                foreground_pixels += 1;
                central_pixels += usize::from(self.is_central(row, column));
            }
        }
        let mut scene = Scene {
            foreground_pixels,
            central_pixels,
            dodge: [0.0; 2],
            nearest_m: None,
            brake: false,
            lateral_limits_mps: (f64::INFINITY, f64::INFINITY),
        };
        // PeAR steers only when the way ahead is blocked. The DoG mask of a face that fills
        // the view can still leave a speck of free pixels (12, at the bottom edge, in a
        // measured frame 0.7 m before a box); steering toward it sent flights into the
        // floor. Only a free region beyond a speck is a way through; with none, the
        // vehicle stops and slides right, as on a tie, rather than hover for ever.
        if self.is_blocked(central_pixels) {
            let speck_share = self.config.min_foreground_fraction;
            match self.free_space_dodge(|row, column| !mask[[row, column]], speck_share) {
                Some(dodge) => scene.dodge = dodge,
                None => {
                    scene.brake = true;
                    scene.dodge[0] = self.weak_sidestep(true);
                }
            }
        }
        scene
    }

    /// PeAR's steer, per m/s of cruise: toward the centroid of the largest free region, its
    /// image offset ((u − c_x)/f_x, (v − c_y)/f_y) times `free_space_gain`. A steer weaker
    /// than [`WEAK_DODGE_SHARE`] gets that share of `max_lateral_mps` sideways, on the
    /// centroid's side (right when it is exactly centred), keeping its vertical part.
    /// `None` when no free region covers more than `speck_share` of the frame.
    fn free_space_dodge(
        &mut self,
        is_free: impl Fn(usize, usize) -> bool,
        speck_share: f64,
    ) -> Option<[f64; 2]> {
        let (row, column) = self.largest_free_centroid(is_free, speck_share)?;
        let intrinsics = &self.intrinsics;
        let offset = [
            (column - intrinsics.cx_px) / intrinsics.fx_px,
            (row - intrinsics.cy_px) / intrinsics.fy_px,
        ];
        let mut dodge = offset.map(|o| self.config.free_space_gain * o);
        if self.limit_share(dodge) < WEAK_DODGE_SHARE {
            // The side comes from the centroid itself: with a zero gain the dodge is ±0 and
            // says nothing (a −0.0 once sent a sidestep toward the obstacle).
            dodge[0] = self.weak_sidestep(offset[0] >= 0.0);
        }
        Some(dodge)
    }

    /// The sidestep of a weak steer, per m/s of cruise: [`WEAK_DODGE_SHARE`] of
    /// `max_lateral_mps`, to the right or the left.
    fn weak_sidestep(&self, to_right: bool) -> f64 {
        let config = &self.config;
        let sidestep = WEAK_DODGE_SHARE * config.max_lateral_mps / config.forward_speed_mps;
        if to_right { sidestep } else { -sidestep }
    }

    /// The (row, column) centroid of the largest 4-connected region of pixels where
    /// `is_free(row, column)`, or `None` when no region covers more than `speck_share` of
    /// the frame (with 0, when no pixel is free). Of regions of equal size the
    /// one whose centroid lies farthest right wins (then the first in raster order), so a
    /// mirror-symmetric scene is dodged to the right, the same way every frame.
    ///
    /// Frames wider than [`FREE_SPACE_MAX_COLUMNS`] are searched on a grid of every
    /// `step`-th pixel (the centre pixel of each `step × step` cell), which keeps the search
    /// well under a millisecond at 384×288 and leaves smaller frames exact.
    fn largest_free_centroid(
        &mut self,
        is_free: impl Fn(usize, usize) -> bool,
        speck_share: f64,
    ) -> Option<(f64, f64)> {
        let (full_height, full_width) = (self.intrinsics.height_px, self.intrinsics.width_px);
        let step = full_width.div_ceil(FREE_SPACE_MAX_COLUMNS).max(1);
        let (height, width) = (full_height.div_ceil(step), full_width.div_ceil(step));
        let to_pixel = |cell: usize, full: usize| (cell * step + step / 2).min(full - 1);
        let is_free = |row: usize, column: usize| {
            is_free(to_pixel(row, full_height), to_pixel(column, full_width))
        };
        self.labels.clear();
        self.labels.resize(height * width, 0);
        self.stack.clear();
        self.stack.reserve(height * width);
        let mut best: Option<(usize, f64, f64)> = None;
        let mut label = 0u32;
        for start in 0..height * width {
            if self.labels[start] != 0 || !is_free(start / width, start % width) {
                continue;
            }
            label += 1;
            self.labels[start] = label;
            self.stack.push(start);
            let (mut count, mut row_sum, mut column_sum) = (0usize, 0.0f64, 0.0f64);
            while let Some(pixel) = self.stack.pop() {
                let (row, column) = (pixel / width, pixel % width);
                count += 1;
                row_sum += to_pixel(row, full_height) as f64;
                column_sum += to_pixel(column, full_width) as f64;
                let neighbours = [
                    (row > 0).then(|| pixel - width),
                    (row + 1 < height).then(|| pixel + width),
                    (column > 0).then(|| pixel - 1),
                    (column + 1 < width).then(|| pixel + 1),
                ];
                for next in neighbours.into_iter().flatten() {
                    if self.labels[next] == 0 && is_free(next / width, next % width) {
                        self.labels[next] = label;
                        self.stack.push(next);
                    }
                }
            }
            // Sums of integer columns are exact, so equal sizes compare centroids exactly.
            let better = best.is_none_or(|(best_count, _, best_column_sum)| {
                count > best_count || (count == best_count && column_sum > best_column_sum)
            });
            if better {
                best = Some((count, row_sum, column_sum));
            }
        }
        let speck_cells = speck_share * (height * width) as f64;
        best.filter(|&(count, _, _)| count as f64 > speck_cells)
            .map(|(count, row_sum, column_sum)| (row_sum / count as f64, column_sum / count as f64))
    }

    /// The frame's command (FRD) within the limits: cruise slowed by the blocked centre (zero
    /// when braking), plus the dodge scaled down as a whole (keeping its direction) to fit
    /// the lateral and vertical limits, held to what the view has covered
    /// ([`Self::within_view`]), then to what the remembered obstacles beside
    /// the vehicle allow (see [`Self::beside_remembered`]), less the estimated lateral
    /// velocity error while flying forward.
    fn target(&self, scene: &Scene) -> [f64; 3] {
        let [forward_mps, right_mps, down_mps] = self.view_target(scene);
        let right_mps = self.within_view(forward_mps, right_mps);
        let (forward_mps, right_mps) =
            self.beside_remembered(forward_mps, right_mps, scene.lateral_limits_mps);
        // Braked, the vehicle sweeps no new space ahead, and the drift is what slides it off
        // the centre of a face that fills the view (docs/flight.md), so only a vehicle
        // flying forward holds its track.
        let right_mps = if forward_mps > 0.0 {
            let max_lateral_mps = self.config.max_lateral_mps;
            (right_mps - self.odometry.error_mps()[0]).clamp(-max_lateral_mps, max_lateral_mps)
        } else {
            right_mps
        };
        [forward_mps, right_mps, down_mps]
    }

    /// The remembered obstacles' say over a command: with `limits` (left, right) from
    /// [`memory::SideGaps::speed_limits_mps`], the lateral speed must lie in
    /// [−left, right], which a remembered obstacle inside the clearance turns into a
    /// minimum speed away from it. When obstacles inside the clearance on both sides leave
    /// no such speed, the vehicle stops and centres between them.
    fn beside_remembered(
        &self,
        forward_mps: f64,
        right_mps: f64,
        (left_limit, right_limit): (f64, f64),
    ) -> (f64, f64) {
        let max_lateral_mps = self.config.max_lateral_mps;
        let (lowest, highest) = (-left_limit, right_limit);
        if lowest <= highest {
            let right_mps = right_mps
                .clamp(lowest, highest)
                .clamp(-max_lateral_mps, max_lateral_mps);
            (forward_mps, right_mps)
        } else {
            let centring_mps = (0.5 * (lowest + highest)).clamp(-max_lateral_mps, max_lateral_mps);
            (0.0, centring_mps)
        }
    }

    /// `right_mps` held to what the view has covered at `forward_mps`, with
    /// `lateral_within_view`.
    fn within_view(&self, forward_mps: f64, right_mps: f64) -> f64 {
        let config = &self.config;
        if !config.lateral_within_view {
            return right_mps;
        }
        let reach_mps =
            forward_mps.max(0.0) * self.view_slope + WEAK_DODGE_SHARE * config.max_lateral_mps;
        right_mps.clamp(-reach_mps, reach_mps)
    }

    /// The turn rate that brings the nose onto the direction of `target` (FRD m/s), rad/s:
    /// `yaw_gain_per_s` per radian between them, within `max_yaw_rate_radps`, fading out
    /// below [`WEAK_DODGE_SHARE`] of `max_lateral_mps`, where a hover's direction means
    /// nothing.
    fn yaw_rate_toward(&self, [forward_mps, right_mps, _]: [f64; 3]) -> f64 {
        let config = &self.config;
        let fade =
            (forward_mps.hypot(right_mps) / (WEAK_DODGE_SHARE * config.max_lateral_mps)).min(1.0);
        let off_nose_rad = right_mps.atan2(forward_mps.max(0.0));
        (config.yaw_gain_per_s * off_nose_rad * fade)
            .clamp(-config.max_yaw_rate_radps, config.max_yaw_rate_radps)
    }

    /// [`Self::target`] from this frame's view alone. The cruise pulls along the course, the
    /// start heading, which lies `heading_rad` to the left of the nose.
    fn view_target(&self, scene: &Scene) -> [f64; 3] {
        let config = &self.config;
        let pixels = (self.intrinsics.width_px * self.intrinsics.height_px) as f64;
        let central = if self.is_blocked(scene.central_pixels) {
            self.central_fraction(scene.central_pixels)
        } else {
            0.0
        };
        let cruise_mps = if scene.brake {
            0.0
        } else {
            config.forward_speed_mps * (1.0 - (1.0 - config.blocked_speed_fraction) * central)
        };
        let (sin, cos) = self.heading_rad.sin_cos();
        let (forward_mps, pull_right_mps) = ((cruise_mps * cos).max(0.0), -cruise_mps * sin);
        let speck = config.min_foreground_fraction;
        if (scene.foreground_pixels as f64 / pixels) < speck || scene.foreground_pixels == 0 {
            return [forward_mps, pull_right_mps, 0.0];
        }
        let share = self.limit_share(scene.dodge);
        let scale = if share > 1.0 { share.recip() } else { 1.0 };
        let [right, down] = scene.dodge.map(|d| d * config.forward_speed_mps * scale);
        [forward_mps, pull_right_mps + right, down]
    }

    /// First-order low-pass toward `target`, then at most `max_accel_mps2 · dt_s` of change
    /// (as a vector). Both move along the segment from the last command toward the target,
    /// so the result stays inside the limits the target respects.
    fn smooth_and_limit(&mut self, target: [f64; 3], dt_s: f64) -> [f64; 3] {
        let alpha = self.low_pass_share(dt_s);
        let config = &self.config;
        let previous = self.previous_frd;
        let step: [f64; 3] = std::array::from_fn(|i| alpha * (target[i] - previous[i]));
        let norm = step.iter().map(|s| s * s).sum::<f64>().sqrt();
        let max_step = config.max_accel_mps2 * dt_s;
        let shrink = if norm > max_step {
            max_step / norm
        } else {
            1.0
        };
        let command = std::array::from_fn(|i| previous[i] + step[i] * shrink);
        self.earlier_frd = self.previous_frd;
        self.previous_frd = command;
        command
    }

    /// How far the low-pass moves toward its target over `dt_s`, [0, 1].
    fn low_pass_share(&self, dt_s: f64) -> f64 {
        let smoothing_s = self.config.smoothing_time_s;
        if smoothing_s > 0.0 {
            1.0 - (-dt_s / smoothing_s).exp()
        } else {
            1.0
        }
    }

    /// The same low-pass as [`Self::smooth_and_limit`] toward the turn rate `target_radps`;
    /// the autopilot limits its angular acceleration itself.
    fn smooth_yaw_rate(&mut self, target_radps: f64, dt_s: f64) -> f64 {
        let alpha = self.low_pass_share(dt_s);
        let command = self.previous_yaw_radps + alpha * (target_radps - self.previous_yaw_radps);
        self.earlier_yaw_radps = self.previous_yaw_radps;
        self.previous_yaw_radps = command;
        command
    }
}

pub mod memory;
pub mod odometry;
#[cfg(test)]
mod properties;
#[cfg(test)]
mod tests;
