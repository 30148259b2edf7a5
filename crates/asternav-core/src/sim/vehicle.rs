//! The simulated quadrotor: ArduPilot-like GUIDED velocity tracking, and the imperfections
//! the paper blames for its failed flights.
//!
//! The autopilot tracks the companion's body-frame velocity setpoint through a first-order
//! response (time constant `response_time_s`) whose acceleration is limited separately in
//! the horizontal and the vertical, and whose change of acceleration is jerk-limited, as
//! Copter's position controller shapes GUIDED velocity commands. A setpoint older than
//! `setpoint_timeout_s` (3 s in ArduPilot, FACTS.md) stops the vehicle.
//!
//! Two disturbances act on top of the tracked velocity, each an Ornstein–Uhlenbeck process
//! drawn from the vehicle's own seed:
//! - **drift**: the slowly wandering horizontal velocity error of optical-flow loiter (the
//!   estimator's bias, so the vehicle drifts while believing it holds still);
//! - **gusts**: the residual velocity error wind gusts leave before the controller rejects
//!   them, faster and in all three axes (weaker vertically).
//!
//! Copter's GUIDED velocity control also holds position: it integrates the velocity target
//! into a position target and corrects the estimated position's error at `PSC_POSXY_P`
//! (`ModeGuided::velaccel_control_run`, unless `GUID_OPTIONS` sets "do not stabilize
//! position XY"). So the offset a gust leaves, which the estimator sees, is pulled back,
//! while the drift, which it does not see, stays.
//!
//! The setpoint's yaw rate turns the vehicle through a first-order response
//! (`yaw_response_time_s`, Copter's attitude input shaping `ATC_INPUT_TC`) whose angular
//! acceleration is limited (`ATC_ACCEL_Y_MAX`). A body-frame velocity is turned into the
//! world frame at the heading the setpoint arrives at, as Copter does with
//! `MAV_FRAME_BODY_OFFSET_NED`, so a turn does not swing a setpoint already given.
//!
//! Optionally the autopilot also keeps the vehicle inside a fence along the flight volume's
//! sides, back and front, as Copter's Simple Avoidance does in GUIDED (`AVOID_ENABLE` with a
//! polygon fence, `AVOID_BEHAVE` = slide, `AC_Avoid::adjust_velocity_polygon`): the target
//! velocity's component toward each edge is limited to the speed from which the position
//! controller still stops `fence_margin_m` short of it, and inside the margin the vehicle
//! backs away. The autopilot knows only its estimated position, which misses the drift, so
//! the fence holds the estimate, not the vehicle.

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::scene::{Pose, Volume};
use crate::planner::VelocityCommand;

/// How the simulated autopilot flies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleParams {
    /// Time constant of the velocity response, s.
    pub response_time_s: f64,
    /// Horizontal acceleration limit, m/s² (Copter's `WPNAV_ACCEL` default, 2.5).
    pub max_accel_mps2: f64,
    /// Vertical acceleration limit, m/s² (`PILOT_ACCEL_Z` default, 2.5).
    pub max_vertical_accel_mps2: f64,
    /// Jerk limit, m/s³ (`PSC_JERK_XY` default, 5).
    pub max_jerk_mps3: f64,
    /// Age after which a setpoint no longer counts and the vehicle stops, s.
    pub setpoint_timeout_s: f64,
    /// Standard deviation of the optical-flow drift velocity, m/s.
    pub drift_sd_mps: f64,
    /// Correlation time of the drift, s.
    pub drift_time_s: f64,
    /// Standard deviation of the horizontal gust velocity error, m/s (vertical: a third).
    pub gust_sd_mps: f64,
    /// Correlation time of the gusts, s.
    pub gust_time_s: f64,
    /// Whether the autopilot holds the position its velocity targets integrate to, pulling
    /// back the offset the gusts leave (Copter's default; `GUID_OPTIONS` bit 2 turns it off).
    pub hold_position: bool,
    /// Whether Simple Avoidance keeps the estimated position inside a fence on the flight
    /// volume's horizontal faces (indoors, the hall's nets).
    pub fence: bool,
    /// How far inside the fence the estimated position is held, m (`FENCE_MARGIN`).
    pub fence_margin_m: f64,
    /// Fastest retreat from inside the margin, m/s (`AVOID_BACKUP_SPD`; 0: none).
    pub fence_backup_mps: f64,
    /// Time constant of the yaw-rate response, s (`ATC_INPUT_TC` default, 0.15).
    pub yaw_response_time_s: f64,
    /// Yaw acceleration limit, rad/s² (`ATC_ACCEL_Y_MAX` default, 27 000 cdeg/s²).
    pub max_yaw_accel_radps2: f64,
}

/// Copter's horizontal position gain (`PSC_POSXY_P` default), 1/s: the slope of the stopping
/// speed close to a fence, and the rate at which the position loop pulls back a gust's
/// offset (`PSC_POSZ_P` has the same default, so it serves the vertical too).
const POSITION_GAIN_PER_S: f64 = 1.0;

/// The deceleration Simple Avoidance plans its stops with, at most (AC_AVOID_ACCEL_CMSS_MAX,
/// 1 m/s²).
const AVOID_MAX_ACCEL_MPS2: f64 = 1.0;

/// Share of that deceleration a retreat from inside the margin uses (AC_Avoid's 0.4).
const BACKUP_ACCEL_SHARE: f64 = 0.4;

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            response_time_s: 0.35,
            max_accel_mps2: 2.5,
            max_vertical_accel_mps2: 2.5,
            max_jerk_mps3: 5.0,
            setpoint_timeout_s: 3.0,
            drift_sd_mps: 0.05,
            drift_time_s: 4.0,
            gust_sd_mps: 0.08,
            gust_time_s: 0.8,
            hold_position: true,
            fence: false,
            fence_margin_m: 0.3,
            fence_backup_mps: 0.75,
            yaw_response_time_s: 0.15,
            max_yaw_accel_radps2: 270.0_f64.to_radians(),
        }
    }
}

impl VehicleParams {
    /// Checks that every value is finite and in range; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("response_time_s", self.response_time_s),
            ("max_accel_mps2", self.max_accel_mps2),
            ("max_vertical_accel_mps2", self.max_vertical_accel_mps2),
            ("max_jerk_mps3", self.max_jerk_mps3),
            ("setpoint_timeout_s", self.setpoint_timeout_s),
            ("drift_time_s", self.drift_time_s),
            ("gust_time_s", self.gust_time_s),
            ("yaw_response_time_s", self.yaw_response_time_s),
            ("max_yaw_accel_radps2", self.max_yaw_accel_radps2),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(format!(
                    "vehicle.{name} must be finite and > 0, got {value}"
                ));
            }
        }
        for (name, value) in [
            ("drift_sd_mps", self.drift_sd_mps),
            ("gust_sd_mps", self.gust_sd_mps),
            ("fence_margin_m", self.fence_margin_m),
            ("fence_backup_mps", self.fence_backup_mps),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(format!(
                    "vehicle.{name} must be finite and >= 0, got {value}"
                ));
            }
        }
        Ok(())
    }
}

/// The vehicle's state.
#[derive(Debug, Clone)]
pub struct Vehicle {
    params: VehicleParams,
    position: Vector3<f64>,
    yaw_rad: f64,
    /// Turn rate, rad/s counter-clockwise (the world frame's yaw rate).
    yaw_rate_radps: f64,
    /// What the autopilot believes and tracks.
    tracked: Vector3<f64>,
    accel: Vector3<f64>,
    drift: Vector3<f64>,
    gust: Vector3<f64>,
    /// How far the gusts have carried the vehicle off the path its velocity targets trace,
    /// as the estimator sees it; the position loop pulls it back.
    gust_offset: Vector3<f64>,
    /// The setpoint's velocity in the world frame, its world-frame yaw rate (rad/s
    /// counter-clockwise), and when it came.
    setpoint: Option<(Vector3<f64>, f64, f64)>,
    /// Where the autopilot believes it is: it sees the tracked motion and the gusts, not
    /// the drift.
    estimated_position: Vector3<f64>,
    /// The volume whose horizontal faces are the fence, if one is enabled.
    fence: Option<Volume>,
    /// Time during which the fence changed the target velocity, s.
    fence_limited_s: f64,
    time_s: f64,
    rng: ChaCha8Rng,
}

impl Vehicle {
    /// A vehicle hovering at `start`, its disturbances drawn from `seed`; its fence, if
    /// enabled, runs along `volume`'s horizontal faces.
    pub fn new(
        params: VehicleParams,
        start: &Pose,
        volume: &Volume,
        seed: u64,
    ) -> Result<Self, String> {
        params.validate()?;
        let position = Vector3::from(start.position_m);
        if !(position.iter().all(|v| v.is_finite()) && start.yaw_rad.is_finite()) {
            return Err(format!("start pose {start:?} is not finite"));
        }
        Ok(Self {
            params,
            position,
            yaw_rad: start.yaw_rad,
            yaw_rate_radps: 0.0,
            tracked: Vector3::zeros(),
            accel: Vector3::zeros(),
            drift: Vector3::zeros(),
            gust: Vector3::zeros(),
            gust_offset: Vector3::zeros(),
            setpoint: None,
            estimated_position: position,
            fence: params.fence.then_some(*volume),
            fence_limited_s: 0.0,
            time_s: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// The autopilot receives a body-frame (FRD) velocity setpoint now. A non-finite one is
    /// refused, as ArduPilot refuses it.
    pub fn set_velocity(&mut self, command: VelocityCommand) {
        if !command.is_finite() {
            return;
        }
        let (sin, cos) = self.yaw_rad.sin_cos();
        let forward = f64::from(command.forward_mps);
        let right = f64::from(command.right_mps);
        // Body right is world −left; body down is world −up.
        let world = Vector3::new(
            forward * cos + right * sin,
            forward * sin - right * cos,
            -f64::from(command.down_mps),
        );
        // FRD's yaw rate turns the nose right, clockwise seen from above.
        let yaw_rate_radps = -f64::from(command.yaw_rate_radps);
        self.setpoint = Some((world, yaw_rate_radps, self.time_s));
    }

    /// Advances the vehicle by `dt_s`.
    pub fn step(&mut self, dt_s: f64) {
        let params = self.params;
        let (commanded, commanded_yaw_rate) = match self.setpoint {
            Some((velocity, yaw_rate, at)) if self.time_s - at <= params.setpoint_timeout_s => {
                (velocity, yaw_rate)
            }
            _ => (Vector3::zeros(), 0.0),
        };
        self.turn(commanded_yaw_rate, dt_s);
        let target = self.avoid_fence(commanded, dt_s);
        if target != commanded {
            self.fence_limited_s += dt_s;
        }
        let mut wanted = (target - self.tracked) / params.response_time_s;
        limit_horizontal(&mut wanted, params.max_accel_mps2);
        wanted.z = wanted.z.clamp(
            -params.max_vertical_accel_mps2,
            params.max_vertical_accel_mps2,
        );
        let change = wanted - self.accel;
        let max_change = params.max_jerk_mps3 * dt_s;
        self.accel += if change.norm() > max_change {
            change * (max_change / change.norm())
        } else {
            change
        };
        // The jerk limit must not overshoot the target velocity within one step.
        let next = self.tracked + self.accel * dt_s;
        self.tracked = if (target - next).dot(&(target - self.tracked)) < 0.0 {
            self.accel = Vector3::zeros();
            target
        } else {
            next
        };
        ornstein_uhlenbeck(
            &mut self.drift,
            [params.drift_sd_mps, params.drift_sd_mps, 0.0],
            params.drift_time_s,
            dt_s,
            &mut self.rng,
        );
        ornstein_uhlenbeck(
            &mut self.gust,
            [
                params.gust_sd_mps,
                params.gust_sd_mps,
                params.gust_sd_mps / 3.0,
            ],
            params.gust_time_s,
            dt_s,
            &mut self.rng,
        );
        let seen = self.seen_velocity();
        self.gust_offset += (seen - self.tracked) * dt_s;
        self.position += self.velocity() * dt_s;
        self.estimated_position += seen * dt_s;
        self.time_s += dt_s;
    }

    /// Moves the turn rate toward `target_radps` (world frame) over `dt_s` and turns by it.
    fn turn(&mut self, target_radps: f64, dt_s: f64) {
        let params = &self.params;
        let response = 1.0 - (-dt_s / params.yaw_response_time_s).exp();
        let max_change = params.max_yaw_accel_radps2 * dt_s;
        let change =
            (response * (target_radps - self.yaw_rate_radps)).clamp(-max_change, max_change);
        let before = self.yaw_rate_radps;
        self.yaw_rate_radps += change;
        self.yaw_rad += 0.5 * (before + self.yaw_rate_radps) * dt_s;
    }

    /// `desired` as Simple Avoidance lets it through the fence, judged at the estimated
    /// position. The fence's edges are axis-aligned, so each edge limits one component.
    fn avoid_fence(&self, desired: Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        let Some(Volume {
            min_m: low,
            max_m: high,
        }) = self.fence
        else {
            return desired;
        };
        let at = [self.estimated_position.x, self.estimated_position.y];
        // A breached fence is the fence failsafe's business, not avoidance's.
        if !(0..2).all(|axis| low[axis] < at[axis] && at[axis] < high[axis]) {
            return desired;
        }
        let margin = self.params.fence_margin_m;
        let accel = self.params.max_accel_mps2.min(AVOID_MAX_ACCEL_MPS2);
        let mut safe = [desired.x, desired.y];
        let mut backup = [0.0; 2];
        for axis in 0..2 {
            // (distance to the edge, the sign of the direction toward it)
            for (distance, toward) in [(high[axis] - at[axis], 1.0), (at[axis] - low[axis], -1.0)] {
                if distance < margin {
                    backup[axis] -= toward
                        * stopping_speed(BACKUP_ACCEL_SHARE * accel, margin - distance, dt_s);
                }
                let allowed = stopping_speed(accel, (distance - margin).max(0.0), dt_s);
                if safe[axis] * toward > allowed {
                    safe[axis] = allowed * toward;
                }
            }
        }
        let backup_speed = backup[0].hypot(backup[1]);
        let limit = self.params.fence_backup_mps;
        if backup_speed > 0.0 && limit > 0.0 {
            let scale = (limit / backup_speed).min(1.0);
            for (value, back) in safe.iter_mut().zip(backup) {
                let back = back * scale;
                // A retreat only ever speeds the vehicle away; it never slows a faster one.
                if back > 0.0 {
                    *value = value.max(back);
                } else if back < 0.0 {
                    *value = value.min(back);
                }
            }
        }
        Vector3::new(safe[0], safe[1], desired.z)
    }

    /// Where the vehicle is and which way it points.
    pub fn pose(&self) -> Pose {
        Pose {
            position_m: self.position.into(),
            yaw_rad: self.yaw_rad,
        }
    }

    /// Position, world frame.
    pub fn position(&self) -> Vector3<f64> {
        self.position
    }

    /// True velocity over the ground, world frame: what the estimator sees plus the drift.
    pub fn velocity(&self) -> Vector3<f64> {
        self.seen_velocity() + self.drift
    }

    /// The velocity the estimator sees: the tracked one, the gust, and the position loop's
    /// pull back against the gusts' offset.
    fn seen_velocity(&self) -> Vector3<f64> {
        let gain = if self.params.hold_position {
            POSITION_GAIN_PER_S
        } else {
            0.0
        };
        self.tracked + self.gust - self.gust_offset * gain
    }

    /// Seconds since the start.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Where the autopilot believes it is, world frame.
    pub fn estimated_position(&self) -> Vector3<f64> {
        self.estimated_position
    }

    /// Time during which the fence changed the target velocity, s.
    pub fn fence_limited_s(&self) -> f64 {
        self.fence_limited_s
    }
}

/// The fastest approach from which the position controller still stops within `distance_m`
/// at `accel_mps2` (Copter's square-root controller, as `AC_Avoid::get_max_speed` uses it):
/// proportional close in, √(2·a·(d − a/2k²)) beyond a/k², and never more than the distance
/// in one step.
fn stopping_speed(accel_mps2: f64, distance_m: f64, dt_s: f64) -> f64 {
    let linear_m = accel_mps2 / (POSITION_GAIN_PER_S * POSITION_GAIN_PER_S);
    let speed = if distance_m > linear_m {
        (2.0 * accel_mps2 * (distance_m - linear_m / 2.0)).sqrt()
    } else {
        distance_m * POSITION_GAIN_PER_S
    };
    speed.min(distance_m / dt_s)
}

fn limit_horizontal(vector: &mut Vector3<f64>, limit: f64) {
    let horizontal = vector.x.hypot(vector.y);
    if horizontal > limit {
        vector.x *= limit / horizontal;
        vector.y *= limit / horizontal;
    }
}

/// One exact step of an Ornstein–Uhlenbeck process with stationary deviations `sd`.
fn ornstein_uhlenbeck(
    state: &mut Vector3<f64>,
    sd: [f64; 3],
    time_s: f64,
    dt_s: f64,
    rng: &mut ChaCha8Rng,
) {
    let decay = (-dt_s / time_s).exp();
    let spread = (1.0 - decay * decay).sqrt();
    for (value, sd) in state.iter_mut().zip(sd) {
        let n: f64 = StandardNormal.sample(rng);
        *value = *value * decay + sd * spread * n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn still() -> VehicleParams {
        VehicleParams {
            drift_sd_mps: 0.0,
            gust_sd_mps: 0.0,
            ..VehicleParams::default()
        }
    }

    fn start() -> Pose {
        Pose {
            position_m: [0.0, 0.0, 1.0],
            yaw_rad: 0.0,
        }
    }

    /// A hall 4.5 m wide (as indoors) and long enough never to reach its ends.
    fn hall() -> Volume {
        Volume {
            min_m: [-100.0, -2.25, 0.0],
            max_m: [100.0, 2.25, 3.65],
        }
    }

    fn forward(speed: f32) -> VelocityCommand {
        VelocityCommand {
            forward_mps: speed,
            ..VelocityCommand::HOLD
        }
    }

    #[test]
    fn body_frame_maps_to_world_through_the_heading() {
        let mut vehicle = Vehicle::new(
            still(),
            &Pose {
                yaw_rad: std::f64::consts::FRAC_PI_2,
                ..start()
            },
            &hall(),
            0,
        )
        .unwrap();
        // Facing +y (left of the course): forward is +y, right is +x, down is −z.
        let command = VelocityCommand {
            forward_mps: 1.0,
            right_mps: 0.5,
            down_mps: 0.25,
            yaw_rate_radps: 0.0,
        };
        for step in 0..2000 {
            if step % 100 == 0 {
                vehicle.set_velocity(command);
            }
            vehicle.step(0.005);
        }
        let v = vehicle.velocity();
        assert!((v - Vector3::new(0.5, 1.0, -0.25)).norm() < 1e-6, "{v}");
    }

    #[test]
    fn response_lags_like_a_first_order_system_once_off_the_acceleration_limit() {
        // 0.2 m/s keeps the first-order acceleration (0.57 m/s²) under every limit after the
        // jerk-limited onset (0.11 s), so the velocity then closes e-fold per time constant.
        let params = still();
        let mut vehicle = Vehicle::new(params, &start(), &hall(), 0).unwrap();
        vehicle.set_velocity(forward(0.2));
        let dt = 0.001;
        let steps = |s: f64| (s / dt).round() as usize;
        for _ in 0..steps(0.5) {
            vehicle.step(dt);
        }
        let gap_a = 0.2 - vehicle.velocity().x;
        for _ in 0..steps(params.response_time_s) {
            vehicle.step(dt);
        }
        let gap_b = 0.2 - vehicle.velocity().x;
        let ratio = gap_b / gap_a;
        assert!((ratio - (-1.0f64).exp()).abs() < 0.02, "ratio {ratio}");
    }

    #[test]
    fn a_large_step_is_acceleration_limited() {
        let mut vehicle = Vehicle::new(still(), &start(), &hall(), 0).unwrap();
        vehicle.set_velocity(forward(10.0));
        let mut previous = 0.0;
        let mut peak: f64 = 0.0;
        for _ in 0..1000 {
            vehicle.step(0.001);
            let v = vehicle.velocity().x;
            peak = peak.max((v - previous) / 0.001);
            previous = v;
        }
        assert!(peak <= 2.5 + 1e-9, "peak acceleration {peak}");
        // After the jerk ramp (0.5 s to reach 2.5 m/s²) it accelerates at the limit.
        assert!(peak > 2.49, "peak acceleration {peak}");
    }

    #[test]
    fn a_stale_setpoint_stops_the_vehicle() {
        let mut vehicle = Vehicle::new(still(), &start(), &hall(), 0).unwrap();
        vehicle.set_velocity(forward(1.0));
        for _ in 0..2900 {
            vehicle.step(0.001);
        }
        assert!((vehicle.velocity().x - 1.0).abs() < 1e-2);
        // The setpoint expires at 3 s; by 8.8 s the velocity has decayed by e^(−5.8/0.35).
        for _ in 0..5900 {
            vehicle.step(0.001);
        }
        assert!(vehicle.velocity().norm() < 1e-6, "{}", vehicle.velocity());
    }

    #[test]
    fn non_finite_setpoints_are_ignored() {
        let mut vehicle = Vehicle::new(still(), &start(), &hall(), 0).unwrap();
        vehicle.set_velocity(forward(1.0));
        vehicle.set_velocity(forward(f32::NAN));
        for _ in 0..2900 {
            vehicle.step(0.001);
        }
        assert!((vehicle.velocity().x - 1.0).abs() < 1e-2);
    }

    #[test]
    fn drift_has_its_configured_spread_and_only_the_seed_decides_it() {
        let params = VehicleParams {
            gust_sd_mps: 0.0,
            ..VehicleParams::default()
        };
        let run = |seed| {
            let mut vehicle = Vehicle::new(params, &start(), &hall(), seed).unwrap();
            vehicle.set_velocity(VelocityCommand::HOLD);
            let mut samples = Vec::new();
            for step in 0..200_000 {
                if step % 200 == 0 {
                    vehicle.set_velocity(VelocityCommand::HOLD);
                }
                vehicle.step(0.01);
                samples.push(vehicle.velocity().x);
            }
            (samples, vehicle.position())
        };
        let (samples, end) = run(7);
        assert_eq!(run(7).1, end);
        assert_ne!(run(8).1, end);
        let mean = samples.iter().sum::<f64>() / samples.len() as f64;
        let sd =
            (samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / samples.len() as f64).sqrt();
        // 2000 s is 500 correlation times: the sample deviation is within ~7 % of 0.05.
        assert!((sd - 0.05).abs() < 0.008, "drift sd {sd}");
        assert!(vehicle_z_is_untouched_by_drift(params));
    }

    #[test]
    fn the_position_loop_pulls_back_what_the_gusts_push_but_not_the_drift() {
        // Hovering for 200 s in gusts alone: the offset a gust leaves is an integral of
        // the gust passed through the loop's first-order pull, with variance
        // σ²τ / (k (1 + kτ)) = 0.08² · 0.8 / 1.8 for k = 1/s, an sd of 5.3 cm. Without the
        // pull it is a random walk, whose sd after t is σ √(2τt) = 1.4 m at 200 s.
        let hover_offsets = |hold_position: bool, drift_sd_mps: f64| {
            let params = VehicleParams {
                drift_sd_mps,
                hold_position,
                ..VehicleParams::default()
            };
            let mut vehicle = Vehicle::new(params, &start(), &hall(), 11).unwrap();
            let (mut squares, mut estimate_squares, mut largest) = (0.0, 0.0, 0.0f64);
            let steps = 20_000;
            for step in 0..steps {
                if step % 20 == 0 {
                    vehicle.set_velocity(VelocityCommand::HOLD);
                }
                vehicle.step(0.01);
                let offset = (vehicle.position() - Vector3::from(start().position_m)).xy();
                let seen = (vehicle.estimated_position() - Vector3::from(start().position_m)).xy();
                squares += offset.norm_squared();
                estimate_squares += seen.norm_squared();
                largest = largest.max(offset.norm());
            }
            let rms = |sum: f64| (sum / f64::from(steps) / 2.0).sqrt();
            (rms(squares), rms(estimate_squares), largest)
        };
        let (held, _, largest) = hover_offsets(true, 0.0);
        assert!((0.03..0.08).contains(&held), "rms per axis {held}");
        assert!(largest < 0.3, "largest offset {largest}");
        let (free, _, _) = hover_offsets(false, 0.0);
        assert!(free > 0.3, "rms per axis without the hold {free}");
        // The drift carries the vehicle away while its estimate stays held.
        let (drifting, seen, _) = hover_offsets(true, 0.05);
        assert!(drifting > 0.3 && seen < 0.08, "{drifting} {seen}");
    }

    fn vehicle_z_is_untouched_by_drift(params: VehicleParams) -> bool {
        let mut vehicle = Vehicle::new(params, &start(), &hall(), 3).unwrap();
        for _ in 0..1000 {
            vehicle.step(0.01);
        }
        vehicle.position().z == 1.0
    }

    #[test]
    fn stopping_speed_is_proportional_close_in_and_a_square_root_beyond() {
        // At 1 m/s² and gain 1/s the two laws meet at 1 m.
        assert!((stopping_speed(1.0, 0.5, 0.005) - 0.5).abs() < 1e-12);
        assert!((stopping_speed(1.0, 2.0, 0.005) - 3.0f64.sqrt()).abs() < 1e-12);
        // 0.4 m/s²: linear out to 0.4 m, then √(0.8·(1 − 0.2)) at 1 m.
        assert!((stopping_speed(0.4, 1.0, 0.005) - 0.8).abs() < 1e-12);
        // Never more than the distance left in one step (a step longer than 1/k).
        assert!((stopping_speed(1.0, 0.002, 2.0) - 0.001).abs() < 1e-12);
        assert_eq!(stopping_speed(1.0, 0.0, 0.005), 0.0);
    }

    #[test]
    fn a_yaw_rate_command_turns_the_nose_right_through_the_response_lag() {
        let turn = |rate_radps: f32, seconds: f64| {
            let mut vehicle = Vehicle::new(still(), &start(), &hall(), 0).unwrap();
            let command = VelocityCommand {
                yaw_rate_radps: rate_radps,
                ..VelocityCommand::HOLD
            };
            fly_for(&mut vehicle, command, seconds);
            vehicle.pose().yaw_rad
        };
        // 0.5 rad/s right (clockwise, so the world yaw falls), first order with τ = 0.15 s:
        // after 2 s the heading lags the command by τ, −0.5 · (2 − 0.15 · (1 − e^(−2/0.15))).
        let lag_s = 0.15 * (1.0 - (-2.0_f64 / 0.15).exp());
        let expected = -0.5 * (2.0 - lag_s);
        assert!(
            (turn(0.5, 2.0) - expected).abs() < 1e-3,
            "{}",
            turn(0.5, 2.0)
        );
        // 10 rad/s would need 67 rad/s² at first: the 270°/s² limit ramps the rate instead,
        // turning ½ · 4.712 · 0.1² rad in the first 0.1 s.
        let ramped = 0.5 * 270.0_f64.to_radians() * 0.01;
        assert!(
            (turn(-10.0, 0.1) - ramped).abs() < 1e-4,
            "{}",
            turn(-10.0, 0.1)
        );
    }

    /// Flies `command` for `seconds`, re-sent every 0.1 s, in 5 ms steps; returns the largest
    /// y reached.
    fn fly_for(vehicle: &mut Vehicle, command: VelocityCommand, seconds: f64) -> f64 {
        let mut highest = f64::NEG_INFINITY;
        for step in 0..(seconds / 0.005).round() as usize {
            if step % 20 == 0 {
                vehicle.set_velocity(command);
            }
            vehicle.step(0.005);
            highest = highest.max(vehicle.position().y);
        }
        highest
    }

    #[test]
    fn the_fence_stops_the_approach_at_its_margin_and_lets_the_vehicle_slide_along_it() {
        // Forward and left at 0.5 m/s each, toward the left net 2.25 m away.
        let diagonal = VelocityCommand {
            forward_mps: 0.5,
            right_mps: -0.5,
            down_mps: 0.0,
            yaw_rate_radps: 0.0,
        };
        let mut unfenced = Vehicle::new(still(), &start(), &hall(), 0).unwrap();
        assert!(fly_for(&mut unfenced, diagonal, 12.0) > 2.25);
        let params = VehicleParams {
            fence: true,
            ..still()
        };
        let mut fenced = Vehicle::new(params, &start(), &hall(), 0).unwrap();
        let highest = fly_for(&mut fenced, diagonal, 12.0);
        let held_at = 2.25 - params.fence_margin_m;
        assert!(highest <= held_at + 0.005, "reached y = {highest}");
        let y = fenced.position().y;
        assert!((y - held_at).abs() < 0.01, "held at y = {y}");
        // The component along the net is untouched: the vehicle slides on at 0.5 m/s.
        let v = fenced.velocity();
        assert!((v.x - 0.5).abs() < 1e-6 && v.y.abs() < 1e-3, "velocity {v}");
        assert!(fenced.fence_limited_s() > 5.0);
        assert_eq!(unfenced.fence_limited_s(), 0.0);
    }

    #[test]
    fn inside_the_margin_the_vehicle_backs_out_to_it() {
        let params = VehicleParams {
            fence: true,
            ..still()
        };
        let near_net = Pose {
            position_m: [0.0, 2.15, 1.0],
            yaw_rad: 0.0,
        };
        let mut vehicle = Vehicle::new(params, &near_net, &hall(), 0).unwrap();
        fly_for(&mut vehicle, VelocityCommand::HOLD, 15.0);
        let y = vehicle.position().y;
        assert!(
            (y - (2.25 - params.fence_margin_m)).abs() < 0.01,
            "backed out to y = {y}"
        );
        // Without a backup speed it stays where it was put.
        let stay = VehicleParams {
            fence_backup_mps: 0.0,
            ..params
        };
        let mut vehicle = Vehicle::new(stay, &near_net, &hall(), 0).unwrap();
        fly_for(&mut vehicle, VelocityCommand::HOLD, 5.0);
        assert!((vehicle.position().y - 2.15).abs() < 1e-9);
    }

    #[test]
    fn the_estimate_misses_the_drift_so_the_fence_holds_the_estimate() {
        let params = VehicleParams {
            gust_sd_mps: 0.0,
            fence: true,
            ..VehicleParams::default()
        };
        let mut vehicle = Vehicle::new(params, &start(), &hall(), 11).unwrap();
        fly_for(&mut vehicle, VelocityCommand::HOLD, 60.0);
        // Holding still, the autopilot believes it has not moved while the drift carries it.
        let estimate = vehicle.estimated_position();
        assert!(
            (estimate - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-9,
            "{estimate}"
        );
        let wandered = (vehicle.position() - estimate).norm();
        assert!(wandered > 0.05, "drifted {wandered} m");
        // Flying left, it is the estimate that stops at the margin.
        let left = VelocityCommand {
            right_mps: -0.5,
            ..VelocityCommand::HOLD
        };
        fly_for(&mut vehicle, left, 15.0);
        let offset = vehicle.position().y - vehicle.estimated_position().y;
        let estimate_y = vehicle.estimated_position().y;
        assert!(
            (estimate_y - (2.25 - params.fence_margin_m)).abs() < 0.01,
            "estimate held at {estimate_y}"
        );
        assert!(offset.abs() > 0.01, "true minus estimated y {offset}");
    }

    #[test]
    fn bad_parameters_are_named() {
        let params = VehicleParams {
            response_time_s: 0.0,
            ..VehicleParams::default()
        };
        let error = Vehicle::new(params, &start(), &hall(), 0).unwrap_err();
        assert!(error.contains("vehicle.response_time_s"), "{error}");
        let params = VehicleParams {
            gust_sd_mps: f64::NAN,
            ..VehicleParams::default()
        };
        assert!(params.validate().unwrap_err().contains("gust_sd_mps"));
        let params = VehicleParams {
            fence_margin_m: -0.1,
            ..VehicleParams::default()
        };
        assert!(params.validate().unwrap_err().contains("fence_margin_m"));
    }
}
