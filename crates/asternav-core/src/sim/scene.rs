//! A scene: the flight volume, the start pose and goal line, the ambient light and the
//! obstacles, with their JSON file format, validation and geometric queries.
//!
//! Every obstacle reduces to one of two solids (see `geometry`): a yawed box, or a capped
//! cylinder (a vertical pole or trunk from the floor, or a rope between two points). The
//! queries scan the obstacles linearly; the paper's scenes have tens to a few hundred.

use std::path::Path;

use nalgebra::{Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::geometry::{self, Cylinder, EPS_M};
use super::{DRONE_RADIUS_M, Material, Result, SceneError};

/// Diameter of the paper's black PVC poles.
pub const POLE_DIAMETER_M: f64 = 0.043;

/// Diameter of the paper's thin rope (1/4 inch).
pub const ROPE_DIAMETER_M: f64 = 0.006_35;

fn default_pole_diameter() -> f64 {
    POLE_DIAMETER_M
}

fn default_rope_diameter() -> f64 {
    ROPE_DIAMETER_M
}

/// The axis-aligned flight volume in the world frame (metres). Leaving it ends a flight;
/// indoors its faces are the netted hall's walls, floor and ceiling.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Volume {
    /// Lower corner (x, y, z).
    pub min_m: [f64; 3],
    /// Upper corner (x, y, z).
    pub max_m: [f64; 3],
}

impl Volume {
    /// Extent along each axis.
    pub fn size_m(&self) -> [f64; 3] {
        std::array::from_fn(|i| self.max_m[i] - self.min_m[i])
    }

    /// Whether a sphere of `radius_m` around `point` lies wholly inside.
    pub fn contains_sphere(&self, point: &Vector3<f64>, radius_m: f64) -> bool {
        (0..3).all(|i| point[i] - radius_m >= self.min_m[i] && point[i] + radius_m <= self.max_m[i])
    }

    /// Distance along the unit `direction` from `origin` (inside) to the boundary.
    pub fn exit_distance(&self, origin: &Vector3<f64>, direction: &Vector3<f64>) -> f64 {
        (0..3)
            .filter_map(|i| {
                let d = direction[i];
                if d > 0.0 {
                    Some((self.max_m[i] - origin[i]) / d)
                } else if d < 0.0 {
                    Some((self.min_m[i] - origin[i]) / d)
                } else {
                    None
                }
            })
            .fold(f64::INFINITY, f64::min)
            .max(0.0)
    }
}

/// Where the drone starts: position (world frame, metres) and heading about z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// Position of the drone's centre.
    pub position_m: [f64; 3],
    /// Heading, radians counter-clockwise from +x.
    #[serde(default)]
    pub yaw_rad: f64,
}

/// One obstacle. Forest trunks are poles with a larger diameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Obstacle {
    /// A box of edge lengths `size_m` (along its own x, y, z) centred at `center_m`,
    /// rotated by `yaw_rad` about the vertical.
    Box {
        /// Centre, world frame.
        center_m: [f64; 3],
        /// Edge lengths before the yaw.
        size_m: [f64; 3],
        /// Rotation about z, radians.
        #[serde(default)]
        yaw_rad: f64,
        /// Surface reflectance.
        material: Material,
    },
    /// A vertical cylinder standing on the floor (z = 0) at `base_m`: a pole or a trunk.
    Pole {
        /// Axis position (x, y).
        base_m: [f64; 2],
        /// Height above the floor.
        height_m: f64,
        /// Diameter (default: the paper's 43 mm PVC pole).
        #[serde(default = "default_pole_diameter")]
        diameter_m: f64,
        /// Surface reflectance.
        material: Material,
    },
    /// A thin cylinder between two points, usually strung horizontally across the course:
    /// a rope, or a bar such as a pole laid across it.
    Rope {
        /// One end, world frame.
        start_m: [f64; 3],
        /// The other end, world frame.
        end_m: [f64; 3],
        /// Diameter (default: the paper's 6.35 mm rope).
        #[serde(default = "default_rope_diameter")]
        diameter_m: f64,
        /// Surface reflectance.
        material: Material,
    },
}

/// The solid an obstacle occupies, in a form the ray and distance tests take.
pub(crate) enum Solid {
    Box {
        center: Vector3<f64>,
        half_m: Vector3<f64>,
        /// Rotates world offsets into the box's frame.
        box_from_world: Rotation3<f64>,
    },
    Cylinder(Cylinder),
}

impl Solid {
    /// Signed distance from `point` to the surface, metres (negative inside).
    pub(crate) fn distance(&self, point: &Vector3<f64>) -> f64 {
        match self {
            Self::Box {
                center,
                half_m,
                box_from_world,
            } => geometry::box_distance(&(box_from_world * (point - center)), half_m),
            Self::Cylinder(c) => c.distance(point),
        }
    }

    /// Distance and outward normal where a ray from an `origin` outside the solid, with a
    /// unit `direction`, first enters it.
    pub(crate) fn ray(
        &self,
        origin: &Vector3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)> {
        match self {
            Self::Box {
                center,
                half_m,
                box_from_world,
            } => {
                let (t, n) = geometry::ray_box(
                    &(box_from_world * (origin - center)),
                    &(box_from_world * direction),
                    half_m,
                )?;
                Some((t, box_from_world.inverse() * n))
            }
            Self::Cylinder(c) => c.ray(origin, direction),
        }
    }
}

impl Obstacle {
    /// The obstacle's surface material.
    pub fn material(&self) -> &Material {
        match self {
            Self::Box { material, .. }
            | Self::Pole { material, .. }
            | Self::Rope { material, .. } => material,
        }
    }

    /// The solid the obstacle occupies.
    pub(crate) fn solid(&self) -> Solid {
        match *self {
            Self::Box {
                center_m,
                size_m,
                yaw_rad,
                ..
            } => Solid::Box {
                center: Vector3::from(center_m),
                half_m: Vector3::from(size_m) / 2.0,
                box_from_world: Rotation3::from_axis_angle(&Vector3::z_axis(), -yaw_rad),
            },
            Self::Pole {
                base_m,
                height_m,
                diameter_m,
                ..
            } => Solid::Cylinder(Cylinder {
                base: Vector3::new(base_m[0], base_m[1], 0.0),
                axis: Vector3::z(),
                length_m: height_m,
                radius_m: diameter_m / 2.0,
            }),
            Self::Rope {
                start_m,
                end_m,
                diameter_m,
                ..
            } => {
                let span = Vector3::from(end_m) - Vector3::from(start_m);
                let length_m = span.norm();
                Solid::Cylinder(Cylinder {
                    base: Vector3::from(start_m),
                    axis: span / length_m,
                    length_m,
                    radius_m: diameter_m / 2.0,
                })
            }
        }
    }

    /// Signed distance from `point` to the surface, metres (negative inside).
    pub fn distance(&self, point: &Vector3<f64>) -> f64 {
        self.solid().distance(point)
    }

    /// Distance and outward normal where a ray with a unit `direction` first meets the
    /// surface. A ray that starts inside (or on) the obstacle meets it at distance 0,
    /// facing back along the ray.
    pub fn intersect(
        &self,
        origin: &Vector3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)> {
        let solid = self.solid();
        if solid.distance(origin) <= EPS_M {
            return Some((0.0, -direction));
        }
        solid.ray(origin, direction)
    }

    /// Axis-aligned bounds (lower, upper corner), exact for every shape.
    pub fn bounds_m(&self) -> ([f64; 3], [f64; 3]) {
        match self.solid() {
            Solid::Box {
                center,
                half_m,
                box_from_world,
            } => {
                // The world extent of a rotated box: |R|·half per axis.
                let world_from_box = box_from_world.inverse();
                let m = world_from_box.matrix().abs();
                let ext = m * half_m;
                ((center - ext).into(), (center + ext).into())
            }
            Solid::Cylinder(c) => {
                let far = c.base + c.axis * c.length_m;
                let ext = c.axis.map(|u| c.radius_m * (1.0 - u * u).max(0.0).sqrt());
                (
                    std::array::from_fn(|i| c.base[i].min(far[i]) - ext[i]),
                    std::array::from_fn(|i| c.base[i].max(far[i]) + ext[i]),
                )
            }
        }
    }

    fn validate(&self, field: &str) -> Result<()> {
        let finite = |name: &str, values: &[f64]| -> Result<()> {
            match values.iter().position(|v| !v.is_finite()) {
                Some(i) => Err(SceneError::invalid(
                    format!("{field}.{name}[{i}]"),
                    format!("must be finite, got {}", values[i]),
                )),
                None => Ok(()),
            }
        };
        let positive = |name: &str, value: f64| -> Result<()> {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(SceneError::invalid(
                    format!("{field}.{name}"),
                    format!("must be finite and > 0, got {value}"),
                ))
            }
        };
        match self {
            Self::Box {
                center_m,
                size_m,
                yaw_rad,
                ..
            } => {
                finite("center_m", center_m)?;
                finite("yaw_rad", &[*yaw_rad])?;
                for (i, &s) in size_m.iter().enumerate() {
                    positive(&format!("size_m[{i}]"), s)?;
                }
            }
            Self::Pole {
                base_m,
                height_m,
                diameter_m,
                ..
            } => {
                finite("base_m", base_m)?;
                positive("height_m", *height_m)?;
                positive("diameter_m", *diameter_m)?;
            }
            Self::Rope {
                start_m,
                end_m,
                diameter_m,
                ..
            } => {
                finite("start_m", start_m)?;
                finite("end_m", end_m)?;
                positive("diameter_m", *diameter_m)?;
                if start_m == end_m {
                    return Err(SceneError::invalid(
                        format!("{field}.end_m"),
                        "must differ from start_m",
                    ));
                }
            }
        }
        self.material().validate(&format!("{field}.material"))
    }
}

/// Where a ray meets a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the ray, metres.
    pub distance_m: f64,
    /// Outward unit surface normal, world frame.
    pub normal: Vector3<f64>,
    /// Albedo at the hit point (850 nm), texture included.
    pub albedo: f64,
    /// Index of the obstacle in [`Scene::obstacles`].
    pub obstacle: usize,
}

/// A complete simulation scene, as stored in a scene file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Human-readable name (a preset's name, or anything).
    pub name: String,
    /// The flight volume.
    pub volume: Volume,
    /// The start pose.
    pub start: Pose,
    /// The goal line: a flight succeeds when the drone crosses x = `goal_x_m`.
    pub goal_x_m: f64,
    /// Ambient illuminance, lux (about 0.001 indoors with the lights off, 0.1 outdoors).
    pub ambient_lux: f64,
    /// The obstacles.
    pub obstacles: Vec<Obstacle>,
}

impl Scene {
    /// Parses and validates a scene document.
    pub fn from_json(text: &str) -> Result<Self> {
        let scene: Self = serde_json::from_str(text).map_err(|e| SceneError::Syntax {
            path: None,
            reason: e.to_string(),
        })?;
        scene.validate()?;
        Ok(scene)
    }

    /// The scene as pretty-printed JSON (deterministic: same scene, same text).
    pub fn to_json(&self) -> String {
        // A scene holds only strings, numbers and arrays, which always serialise.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Reads and validates a scene file; errors name the file and the field.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_json(&text).map_err(|e| e.in_file(path.to_owned()))
    }

    /// Validates the scene and writes it as JSON.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.validate().map_err(|e| e.in_file(path.to_owned()))?;
        std::fs::write(path, self.to_json() + "\n").map_err(|source| SceneError::Io {
            path: path.to_owned(),
            source,
        })
    }

    /// Checks the geometry and physics: a non-empty volume, every obstacle well formed and
    /// inside it, the drone's start inside it and clear of obstacles, the goal line ahead
    /// of the start, non-negative light. The error names the first offending field.
    pub fn validate(&self) -> Result<()> {
        let v = &self.volume;
        for i in 0..3 {
            if !(v.min_m[i].is_finite() && v.max_m[i].is_finite() && v.max_m[i] > v.min_m[i]) {
                return Err(SceneError::invalid(
                    format!("volume.max_m[{i}]"),
                    format!(
                        "must be finite and greater than min_m[{i}] = {}, got {}",
                        v.min_m[i], v.max_m[i]
                    ),
                ));
            }
        }
        if !(self.ambient_lux.is_finite() && self.ambient_lux >= 0.0) {
            return Err(SceneError::invalid(
                "ambient_lux",
                format!("must be finite and >= 0, got {}", self.ambient_lux),
            ));
        }
        for (i, obstacle) in self.obstacles.iter().enumerate() {
            let field = format!("obstacles[{i}]");
            obstacle.validate(&field)?;
            let (lo, hi) = obstacle.bounds_m();
            // A tolerance so that a rope tied to a wall or a trunk up to the top fits.
            let tol = 1e-9;
            if (0..3).any(|a| lo[a] < v.min_m[a] - tol || hi[a] > v.max_m[a] + tol) {
                return Err(SceneError::invalid(
                    field,
                    format!(
                        "extends outside the volume: bounds {lo:?}..{hi:?}, volume {:?}..{:?}",
                        v.min_m, v.max_m
                    ),
                ));
            }
        }
        let start = Vector3::from(self.start.position_m);
        if !(start.iter().all(|c| c.is_finite()) && self.start.yaw_rad.is_finite()) {
            return Err(SceneError::invalid(
                "start",
                "position and yaw must be finite",
            ));
        }
        if !v.contains_sphere(&start, DRONE_RADIUS_M) {
            return Err(SceneError::invalid(
                "start.position_m",
                format!(
                    "the drone (radius {DRONE_RADIUS_M} m) does not fit inside the volume there"
                ),
            ));
        }
        if let Some(i) = self.colliding_obstacle(&start, DRONE_RADIUS_M) {
            return Err(SceneError::invalid(
                "start.position_m",
                format!("the drone starts in collision with obstacles[{i}]"),
            ));
        }
        if !(self.goal_x_m.is_finite()
            && self.goal_x_m > self.start.position_m[0]
            && self.goal_x_m <= v.max_m[0])
        {
            return Err(SceneError::invalid(
                "goal_x_m",
                format!(
                    "must lie ahead of the start (x = {}) and inside the volume (x <= {}), got {}",
                    self.start.position_m[0], v.max_m[0], self.goal_x_m
                ),
            ));
        }
        Ok(())
    }

    /// The nearest obstacle surface along a ray from `origin`; `direction` need not be
    /// unit length (a zero or non-finite direction hits nothing). The volume's faces are
    /// not surfaces: see [`Volume::exit_distance`].
    pub fn intersect(&self, origin: &Vector3<f64>, direction: &Vector3<f64>) -> Option<Hit> {
        let norm = direction.norm();
        if !(norm.is_finite() && norm > 0.0) {
            return None;
        }
        let unit = direction / norm;
        let (obstacle, distance_m, normal) = self
            .obstacles
            .iter()
            .enumerate()
            .filter_map(|(i, o)| o.intersect(origin, &unit).map(|(t, n)| (i, t, n)))
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        let albedo = self.obstacles[obstacle]
            .material()
            .albedo_at(&(origin + unit * distance_m));
        Some(Hit {
            distance_m,
            normal,
            albedo,
            obstacle,
        })
    }

    /// Signed distance from `point` to the nearest obstacle surface, metres (negative
    /// inside one; infinite without obstacles).
    pub fn distance_to_nearest(&self, point: &Vector3<f64>) -> f64 {
        self.obstacles
            .iter()
            .map(|o| o.distance(point))
            .fold(f64::INFINITY, f64::min)
    }

    /// Whether a sphere of `radius_m` around `point` touches an obstacle (the robot is a
    /// sphere of [`DRONE_RADIUS_M`]). Leaving the volume is checked separately, with
    /// [`Volume::contains_sphere`].
    pub fn collides(&self, point: &Vector3<f64>, radius_m: f64) -> bool {
        self.colliding_obstacle(point, radius_m).is_some()
    }

    /// The first obstacle a sphere of `radius_m` around `point` touches.
    pub fn colliding_obstacle(&self, point: &Vector3<f64>, radius_m: f64) -> Option<usize> {
        self.obstacles
            .iter()
            .position(|o| o.distance(point) < radius_m)
    }
}
