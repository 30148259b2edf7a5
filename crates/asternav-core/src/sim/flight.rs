//! One closed-loop flight: render what the camera sees, let a pilot answer with a velocity
//! setpoint, fly the vehicle, and judge the outcome.
//!
//! A [`Pilot`] is whatever turns frames into setpoints: the runtime's perception and planner
//! in this process, or the unmodified `asternav-onboard` over Zenoh and MAVLink. Both see the
//! same frames and are driven on the same schedule, so a seed gives the same flight either
//! way. At each tick k (every 1/`rate_hz` seconds):
//! 1. the autopilot takes the newest setpoint the pilot has sent since tick k−1;
//! 2. the camera frame of the vehicle's current pose is rendered and handed to the pilot;
//! 3. the vehicle flies to tick k+1 in small sub-steps, checked for collision, leaving the
//!    volume and crossing the goal line after each.
//!
//! So a frame's setpoint acts one frame period after its capture: the loop's latency is
//! modelled as one frame (50 ms at 20 Hz), more than the runtime's measured frame-to-setpoint
//! time, never less.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::render::{RenderError, RenderedFrame, Renderer};
use super::scene::{Obstacle, Pose, Scene};
use super::vehicle::{Vehicle, VehicleParams};
use super::{DRONE_RADIUS_M, SceneError};
use crate::planner::VelocityCommand;

/// Everything that can stop a flight from being flown (as opposed to a failed flight).
#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    /// The scene is invalid.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// The renderer refused the scene or pose.
    #[error("renderer: {0}")]
    Render(#[from] RenderError),
    /// The flight's parameters are out of range.
    #[error("flight parameters: {0}")]
    Params(String),
    /// The pilot failed (its process died, its link broke).
    #[error("pilot: {0}")]
    Pilot(String),
}

/// How flights are flown.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlightParams {
    /// Camera frames, and setpoint opportunities, per second.
    pub rate_hz: f64,
    /// Largest vehicle integration step, s (collisions are checked after each).
    pub substep_s: f64,
    /// A flight that has not crossed the goal line after this long has failed, s.
    pub max_time_s: f64,
    /// Frames of the start pose shown to the pilot before the flight starts. The default,
    /// 1, is the frame whose plan the first tick flies, as each later tick flies the plan
    /// of the frame before it. The vehicle flies none of the setpoints planned on earlier
    /// ones, so a planner that dead-reckons its own commands would start the flight
    /// believing it had moved and turned, and its visual odometry would read the
    /// difference as drift.
    pub warmup_ticks: u32,
    /// Each flight starts up to this far left or right of the scene's start, drawn
    /// uniformly from the flight's seed, m.
    pub start_jitter_m: f64,
    /// The vehicle.
    pub vehicle: VehicleParams,
}

impl Default for FlightParams {
    fn default() -> Self {
        Self {
            rate_hz: 20.0,
            substep_s: 0.005,
            max_time_s: 90.0,
            warmup_ticks: 1,
            start_jitter_m: 0.2,
            vehicle: VehicleParams::default(),
        }
    }
}

impl FlightParams {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), FlightError> {
        let checks = [
            ("rate_hz", self.rate_hz, 1.0, 200.0),
            ("substep_s", self.substep_s, 1e-4, 0.05),
            ("max_time_s", self.max_time_s, 0.1, 3600.0),
            ("warmup_ticks", f64::from(self.warmup_ticks), 0.0, 1000.0),
            ("start_jitter_m", self.start_jitter_m, 0.0, 5.0),
        ];
        for (name, value, low, high) in checks {
            if !(value.is_finite() && (low..=high).contains(&value)) {
                return Err(FlightError::Params(format!(
                    "{name} = {value} is outside {low}–{high}"
                )));
            }
        }
        self.vehicle.validate().map_err(FlightError::Params)
    }
}

/// Turns camera frames into setpoints.
pub trait Pilot {
    /// A new flight begins (its first call to [`Pilot::command`] follows): forget the last.
    fn begin_flight(&mut self);

    /// The newest setpoint sent since the previous call, if any, collected at flight time
    /// `t_s` (a pilot in real time waits here until `t_s` is due).
    fn command(&mut self, t_s: f64) -> Result<Option<VelocityCommand>, FlightError>;

    /// The camera's frame at flight time `t_s`.
    fn observe(&mut self, t_s: f64, frame: &RenderedFrame) -> Result<(), FlightError>;
}

/// How a flight ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Outcome {
    /// The vehicle crossed the goal line untouched.
    Success,
    /// The 210 mm robot touched an obstacle.
    Collision {
        /// Its index in the scene.
        obstacle: usize,
        /// `box`, `pole` or `rope`.
        obstacle_kind: String,
    },
    /// The vehicle left the flight volume (floor, ceiling, side nets or back).
    LeftVolume {
        /// Which face.
        face: String,
    },
    /// Time ran out before the goal.
    Timeout,
}

impl Outcome {
    /// Whether the flight succeeded.
    pub fn is_success(&self) -> bool {
        matches!(self, Self::Success)
    }

    /// A short failure class for tables: `collision: pole`, `left volume: floor`, `timeout`.
    pub fn reason(&self) -> String {
        match self {
            Self::Success => "success".to_owned(),
            Self::Collision { obstacle_kind, .. } => format!("collision: {obstacle_kind}"),
            Self::LeftVolume { face } => format!("left volume: {face}"),
            Self::Timeout => "timeout".to_owned(),
        }
    }
}

/// The vehicle at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackPoint {
    /// Flight time, s.
    pub t_s: f64,
    /// Position, world frame, m.
    pub position_m: [f64; 3],
    /// Velocity over the ground, world frame, m/s.
    pub velocity_mps: [f64; 3],
    /// Heading, rad counter-clockwise from +x (the world frame's yaw).
    pub yaw_rad: f64,
    /// The setpoint the autopilot was flying (FRD, m/s), if any had come.
    pub setpoint_frd_mps: Option<[f32; 3]>,
}

/// One flight's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightRecord {
    /// The flight's seed (sensor noise and vehicle disturbances derive from it).
    pub seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// Flight time at the end, s.
    pub duration_s: f64,
    /// Where it ended, world frame.
    pub end_m: [f64; 3],
    /// Distance flown along x, m.
    pub progress_m: f64,
    /// Frames rendered.
    pub frames: u64,
    /// Ticks at which no new setpoint had arrived.
    pub missed_setpoints: u64,
    /// Flight time during which the autopilot's fence changed the target velocity, s.
    #[serde(default)]
    pub fence_limited_s: f64,
    /// For a collision, how long before it a frame last showed the obstacle hit at a depth
    /// within the renderer's [`Renderer::planes_m`], the depths the perception reads, s: about a frame when it was in view, more when it had
    /// left the view (or come nearer than the perception reads), and `None` when no frame
    /// ever showed it there (or the flight did not end in a collision).
    #[serde(default)]
    pub hit_seen_before_s: Option<f64>,
    /// The track, one point per tick.
    pub track: Vec<TrackPoint>,
}

/// Seeds of the independent random streams of one flight.
fn stream_seed(seed: u64, stream: u64) -> u64 {
    // SplitMix64's finaliser, so that neighbouring seeds give unrelated streams.
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(stream.wrapping_mul(0xBF58_476D_1CE4_E5B9));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Flies `scene` once with `pilot`; `seed` decides the sensor noise and the vehicle's drift
/// and gusts.
pub fn fly(
    scene: &Scene,
    renderer: &mut Renderer,
    pilot: &mut dyn Pilot,
    params: &FlightParams,
    seed: u64,
) -> Result<FlightRecord, FlightError> {
    scene.validate()?;
    params.validate()?;
    let start = jittered_start(scene, params.start_jitter_m, stream_seed(seed, 3));
    let mut vehicle = Vehicle::new(params.vehicle, &start, &scene.volume, stream_seed(seed, 1))
        .map_err(FlightError::Params)?;
    let mut sensor_rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 2));
    let mut frame = renderer.new_frame();
    let period_s = 1.0 / params.rate_hz;
    let substeps = (period_s / params.substep_s).ceil().max(1.0) as usize;
    let substep_s = period_s / substeps as f64;
    let start_x = start.position_m[0];
    let mut record = FlightRecord {
        seed,
        outcome: Outcome::Timeout,
        duration_s: 0.0,
        end_m: start.position_m,
        progress_m: 0.0,
        frames: 0,
        missed_setpoints: 0,
        fence_limited_s: 0.0,
        hit_seen_before_s: None,
        track: Vec::new(),
    };
    let mut last_seen_s = vec![None; scene.obstacles.len()];
    let readable_m = renderer.planes_m().clone();
    let mut note_shown = |t_s: f64, frame: &RenderedFrame| {
        for shown in &frame.shown {
            let (nearest_m, farthest_m) = (f64::from(shown.nearest_m), f64::from(shown.farthest_m));
            if nearest_m <= *readable_m.end() && farthest_m >= *readable_m.start() {
                last_seen_s[shown.obstacle] = Some(t_s);
            }
        }
    };
    pilot.begin_flight();
    for tick in -i64::from(params.warmup_ticks)..0 {
        let t_s = tick as f64 * period_s;
        pilot.command(t_s)?;
        renderer.render(scene, &vehicle.pose(), &mut sensor_rng, &mut frame)?;
        note_shown(t_s, &frame);
        pilot.observe(t_s, &frame)?;
    }
    let mut setpoint = None;
    let mut tick: u64 = 0;
    let outcome = 'flight: loop {
        let t_s = tick as f64 * period_s;
        if t_s >= params.max_time_s {
            break Outcome::Timeout;
        }
        match pilot.command(t_s)? {
            Some(command) => {
                vehicle.set_velocity(command);
                setpoint = Some([command.forward_mps, command.right_mps, command.down_mps]);
            }
            None => record.missed_setpoints += 1,
        }
        record.track.push(TrackPoint {
            t_s,
            position_m: vehicle.position().into(),
            velocity_mps: vehicle.velocity().into(),
            yaw_rad: vehicle.pose().yaw_rad,
            setpoint_frd_mps: setpoint,
        });
        renderer.render(scene, &vehicle.pose(), &mut sensor_rng, &mut frame)?;
        note_shown(t_s, &frame);
        record.frames += 1;
        pilot.observe(t_s, &frame)?;
        for _ in 0..substeps {
            vehicle.step(substep_s);
            if let Some(outcome) = judge(scene, &vehicle.position()) {
                break 'flight outcome;
            }
        }
        tick += 1;
    };
    if let Outcome::Collision { obstacle, .. } = &outcome {
        record.hit_seen_before_s = last_seen_s[*obstacle].map(|t_s| vehicle.time_s() - t_s);
    }
    record.outcome = outcome;
    record.duration_s = vehicle.time_s();
    record.fence_limited_s = vehicle.fence_limited_s();
    record.end_m = vehicle.position().into();
    record.progress_m = vehicle.position().x - start_x;
    Ok(record)
}

/// The scene's start moved sideways by up to `jitter_m`, where that leaves the robot clear of
/// obstacles and inside the volume (else the scene's own start).
fn jittered_start(scene: &Scene, jitter_m: f64, seed: u64) -> Pose {
    let mut start = scene.start;
    if jitter_m > 0.0 {
        let offset = ChaCha8Rng::seed_from_u64(seed).random_range(-jitter_m..=jitter_m);
        start.position_m[1] += offset;
        let position = Vector3::from(start.position_m);
        if scene.collides(&position, DRONE_RADIUS_M)
            || !scene.volume.contains_sphere(&position, DRONE_RADIUS_M)
        {
            return scene.start;
        }
    }
    start
}

/// The outcome at `position`, if the flight is over there.
fn judge(scene: &Scene, position: &Vector3<f64>) -> Option<Outcome> {
    if let Some(index) = scene.colliding_obstacle(position, DRONE_RADIUS_M) {
        let obstacle_kind = match scene.obstacles[index] {
            Obstacle::Box { .. } => "box",
            Obstacle::Pole { .. } => "pole",
            Obstacle::Rope { .. } => "rope",
        };
        return Some(Outcome::Collision {
            obstacle: index,
            obstacle_kind: obstacle_kind.to_owned(),
        });
    }
    if position.x >= scene.goal_x_m {
        return Some(Outcome::Success);
    }
    if !scene.volume.contains_sphere(position, DRONE_RADIUS_M) {
        return Some(Outcome::LeftVolume {
            face: exit_face(scene, position).to_owned(),
        });
    }
    None
}

/// The volume face nearest to (or beyond) `position`.
fn exit_face(scene: &Scene, position: &Vector3<f64>) -> &'static str {
    let volume = &scene.volume;
    let margins = [
        (position.z - volume.min_m[2], "floor"),
        (volume.max_m[2] - position.z, "ceiling"),
        (position.y - volume.min_m[1], "right side"),
        (volume.max_m[1] - position.y, "left side"),
        (position.x - volume.min_m[0], "back"),
        (volume.max_m[0] - position.x, "front"),
    ];
    margins
        .iter()
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map_or("volume", |(_, face)| face)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bank::BankSpec;
    use crate::sim::material::{Material, Texture};
    use crate::sim::render::RenderOptions;
    use crate::sim::scene::Volume;

    /// Sends one fixed setpoint on every tick and counts the frames it saw.
    struct Scripted {
        command: VelocityCommand,
        frames: u64,
        flights: u64,
    }

    impl Pilot for Scripted {
        fn begin_flight(&mut self) {
            self.flights += 1;
        }
        fn command(&mut self, _t_s: f64) -> Result<Option<VelocityCommand>, FlightError> {
            Ok(Some(self.command))
        }
        fn observe(&mut self, _t_s: f64, _frame: &RenderedFrame) -> Result<(), FlightError> {
            self.frames += 1;
            Ok(())
        }
    }

    fn scripted(forward: f32, right: f32, down: f32) -> Scripted {
        Scripted {
            command: VelocityCommand {
                forward_mps: forward,
                right_mps: right,
                down_mps: down,
                yaw_rate_radps: 0.0,
            },
            frames: 0,
            flights: 0,
        }
    }

    /// A hall 10 m long with a wall box whose rear face is at x = 3 m, 1 m wide, centred on
    /// the course, and the goal at x = 9 m.
    fn wall_scene() -> Scene {
        Scene {
            name: "wall".to_owned(),
            volume: Volume {
                min_m: [0.0, -2.0, 0.0],
                max_m: [10.0, 2.0, 3.0],
            },
            start: Pose {
                position_m: [0.5, 0.0, 1.0],
                yaw_rad: 0.0,
            },
            goal_x_m: 9.0,
            ambient_lux: 0.0,
            obstacles: vec![Obstacle::Box {
                center_m: [3.25, 0.0, 1.0],
                size_m: [0.5, 1.0, 2.0],
                yaw_rad: 0.0,
                material: Material {
                    albedo: 0.5,
                    texture: Texture::Matte,
                },
            }],
        }
    }

    /// No disturbances and no start offset: the track is exactly the GUIDED response.
    fn calm() -> FlightParams {
        FlightParams {
            vehicle: VehicleParams {
                drift_sd_mps: 0.0,
                gust_sd_mps: 0.0,
                ..VehicleParams::default()
            },
            start_jitter_m: 0.0,
            max_time_s: 20.0,
            ..FlightParams::default()
        }
    }

    fn renderer() -> Renderer {
        Renderer::new(&BankSpec::default(), RenderOptions::default()).unwrap()
    }

    #[test]
    fn flying_straight_into_the_wall_collides_where_the_sphere_touches_it() {
        let mut pilot = scripted(1.0, 0.0, 0.0);
        let params = FlightParams {
            warmup_ticks: 20,
            ..calm()
        };
        let record = fly(&wall_scene(), &mut renderer(), &mut pilot, &params, 0).unwrap();
        assert_eq!(
            record.outcome,
            Outcome::Collision {
                obstacle: 0,
                obstacle_kind: "box".to_owned()
            }
        );
        // The 105 mm sphere touches the face at x = 3 when its centre passes 2.895 m; the
        // check runs every 5 mm of flight at 1 m/s.
        let x = record.end_m[0];
        assert!((2.895..2.895 + 0.0051).contains(&x), "ended at x = {x}");
        // 20 warm-up frames, then one per tick until the collision.
        assert_eq!(pilot.frames, 20 + record.frames);
        assert_eq!(record.track.len() as u64, record.frames);
        // The wall fills the view to the end, but the perception reads it only down to
        // 0.5 m: the last frame that showed it there came at a tick when the drone was at
        // x = 2.45–2.5 (a 50 ms tick at 1 m/s), and it flew on at 1 m/s to touch at 2.895.
        let seen_before_s = record.hit_seen_before_s.expect("the wall was in view");
        assert!((0.39..0.45).contains(&seen_before_s), "{seen_before_s}");
    }

    #[test]
    fn a_sidestep_into_a_pole_beside_the_start_hits_what_no_frame_showed() {
        // A Ø 0.1 m pole 0.5 m to the right of the start, 90° off the ±11° view. Flying right
        // at 0.5 m/s, the sphere touches it at y = −0.345.
        let mut scene = wall_scene();
        scene.obstacles.push(Obstacle::Pole {
            base_m: [0.5, -0.5],
            height_m: 3.0,
            diameter_m: 0.1,
            material: Material {
                albedo: 0.5,
                texture: Texture::Matte,
            },
        });
        let mut pilot = scripted(0.0, 0.5, 0.0);
        let record = fly(&scene, &mut renderer(), &mut pilot, &calm(), 0).unwrap();
        assert_eq!(
            record.outcome,
            Outcome::Collision {
                obstacle: 1,
                obstacle_kind: "pole".to_owned()
            }
        );
        assert!(
            (record.end_m[1] + 0.345).abs() < 0.005,
            "{:?}",
            record.end_m
        );
        assert_eq!(record.hit_seen_before_s, None);
    }

    #[test]
    fn sidestepping_the_wall_reaches_the_goal() {
        // 0.6 m/s right: 1.5 m aside within the 2.5 s the wall's face takes at 1 m/s, so the
        // sphere passes beside its right edge (y = −0.5) and stays inside the hall (y > −2).
        let mut pilot = scripted(1.0, 0.6, 0.0);
        let params = FlightParams {
            max_time_s: 12.0,
            ..calm()
        };
        let mut scene = wall_scene();
        scene.volume.min_m[1] = -8.0;
        let record = fly(&scene, &mut renderer(), &mut pilot, &params, 0).unwrap();
        assert_eq!(record.outcome, Outcome::Success, "{record:?}");
        assert!(record.end_m[0] >= 9.0);
    }

    #[test]
    fn the_fence_turns_a_sidestep_through_the_net_into_a_slide_along_it() {
        // The same sidestep in the 4 m hall reaches its right net (y = −2) before the goal.
        let params = FlightParams {
            max_time_s: 12.0,
            ..calm()
        };
        let mut pilot = scripted(1.0, 0.6, 0.0);
        let record = fly(&wall_scene(), &mut renderer(), &mut pilot, &params, 0).unwrap();
        assert_eq!(
            record.outcome,
            Outcome::LeftVolume {
                face: "right side".to_owned()
            }
        );
        assert_eq!(record.fence_limited_s, 0.0);
        let fenced = FlightParams {
            vehicle: VehicleParams {
                fence: true,
                ..params.vehicle
            },
            ..params
        };
        let record = fly(&wall_scene(), &mut renderer(), &mut pilot, &fenced, 0).unwrap();
        assert_eq!(record.outcome, Outcome::Success, "{:?}", record.outcome);
        let closest = record
            .track
            .iter()
            .map(|point| point.position_m[1])
            .fold(f64::INFINITY, f64::min);
        let held_at = -2.0 + fenced.vehicle.fence_margin_m;
        assert!((closest - held_at).abs() < 0.01, "came to y = {closest}");
        assert!(record.fence_limited_s > 1.0);
    }

    #[test]
    fn hovering_times_out_and_descending_hits_the_floor() {
        let params = FlightParams {
            max_time_s: 2.0,
            ..calm()
        };
        let record = fly(
            &wall_scene(),
            &mut renderer(),
            &mut scripted(0.0, 0.0, 0.0),
            &params,
            0,
        )
        .unwrap();
        assert_eq!(record.outcome, Outcome::Timeout);
        assert!(record.progress_m.abs() < 1e-9);
        let record = fly(
            &wall_scene(),
            &mut renderer(),
            &mut scripted(0.0, 0.0, 1.0),
            &calm(),
            0,
        )
        .unwrap();
        assert_eq!(
            record.outcome,
            Outcome::LeftVolume {
                face: "floor".to_owned()
            }
        );
        assert!((record.end_m[2] - DRONE_RADIUS_M).abs() < 0.006);
    }

    #[test]
    fn a_seed_decides_the_flight() {
        let params = FlightParams {
            max_time_s: 3.0,
            ..FlightParams::default()
        };
        let run = |seed| {
            fly(
                &wall_scene(),
                &mut renderer(),
                &mut scripted(0.5, 0.0, 0.0),
                &params,
                seed,
            )
            .unwrap()
        };
        assert_eq!(run(4), run(4));
        assert_ne!(run(4).end_m, run(5).end_m);
    }

    #[test]
    fn bad_parameters_and_scenes_are_refused_by_name() {
        let params = FlightParams {
            rate_hz: 0.0,
            ..FlightParams::default()
        };
        let error = fly(
            &wall_scene(),
            &mut renderer(),
            &mut scripted(0.0, 0.0, 0.0),
            &params,
            0,
        )
        .unwrap_err();
        assert!(error.to_string().contains("rate_hz"), "{error}");
        let mut scene = wall_scene();
        scene.goal_x_m = f64::NAN;
        let error = fly(
            &scene,
            &mut renderer(),
            &mut scripted(0.0, 0.0, 0.0),
            &calm(),
            0,
        )
        .unwrap_err();
        assert!(error.to_string().contains("goal"), "{error}");
    }
}
