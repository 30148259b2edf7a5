//! The AvoidBench traversability of a scene (FACTS.md; tudelft/AvoidBench), the difficulty
//! measure of the paper's Table I. Higher is easier.
//!
//! T = (1/N) Σ_q (1/8) Σ_k ℓ_k(q) / d_drone, over the N points q of a horizontal grid of
//! 1 m spacing at the flight height, where ℓ_k(q) is the free length of the ray from q
//! in the k-th of 8 horizontal directions (every 45° from +x) and d_drone = √(w² + l²)
//! is the drone's diagonal (0.21 m). Choices the definition leaves open, made here:
//! - **One plane, at the flight height** (the start pose's z), since AvoidBench's maps
//!   and the paper's obstacles are vertical extrusions; a 3-D grid would count empty air
//!   above the boxes.
//! - **Occupied points count 0 and stay in N**: a point inside (or on) an obstacle adds
//!   nothing to the sum but still counts in the mean, so clutter lowers T twice.
//! - **Rays stop at obstacles and at the volume boundary**. AvoidBench measures inside
//!   its finite map; where its code is silent, the boundary (the hall's nets) stops rays.
//! - **The grid is centred** in the volume: ⌊L/s⌋ points along each horizontal axis,
//!   with equal margins, so a 3 m side has points at 0.5, 1.5 and 2.5 m.

use nalgebra::Vector3;

use super::{DRONE_DIAGONAL_M, Result, Scene, SceneError};

/// How traversability is measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraversabilityParams {
    /// Grid spacing, metres (AvoidBench: 1 m).
    pub grid_spacing_m: f64,
    /// d_drone = √(w² + l²), metres (the paper's robot: 0.21 m).
    pub drone_size_m: f64,
    /// Height of the measuring plane; `None` takes the start pose's z.
    pub height_m: Option<f64>,
}

impl Default for TraversabilityParams {
    fn default() -> Self {
        Self {
            grid_spacing_m: 1.0,
            drone_size_m: DRONE_DIAGONAL_M,
            height_m: None,
        }
    }
}

/// A traversability measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Traversability {
    /// T, dimensionless.
    pub value: f64,
    /// Grid points measured (N).
    pub points: usize,
    /// Of those, points inside an obstacle (counted as 0).
    pub occupied_points: usize,
}

/// Measures the traversability of `scene` (see the module docs for the definition).
pub fn traversability(scene: &Scene, params: &TraversabilityParams) -> Result<Traversability> {
    for (name, value) in [
        ("grid_spacing_m", params.grid_spacing_m),
        ("drone_size_m", params.drone_size_m),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(SceneError::Parameter {
                name,
                reason: format!("must be finite and > 0, got {value}"),
            });
        }
    }
    let v = &scene.volume;
    let height_m = params.height_m.unwrap_or(scene.start.position_m[2]);
    if !(height_m > v.min_m[2] && height_m < v.max_m[2]) {
        return Err(SceneError::Parameter {
            name: "height_m",
            reason: format!(
                "must lie inside the volume ({} to {} m), got {height_m}",
                v.min_m[2], v.max_m[2]
            ),
        });
    }
    let xs = grid_axis(v.min_m[0], v.max_m[0], params.grid_spacing_m)?;
    let ys = grid_axis(v.min_m[1], v.max_m[1], params.grid_spacing_m)?;
    let directions: Vec<Vector3<f64>> = (0..8)
        .map(|k| {
            let angle = f64::from(k) * std::f64::consts::FRAC_PI_4;
            Vector3::new(angle.cos(), angle.sin(), 0.0)
        })
        .collect();

    let mut sum_m = 0.0;
    let mut occupied_points = 0;
    for &x in &xs {
        for &y in &ys {
            let q = Vector3::new(x, y, height_m);
            if scene.distance_to_nearest(&q) <= 0.0 {
                occupied_points += 1;
                continue;
            }
            sum_m += directions
                .iter()
                .map(|d| {
                    let boundary = v.exit_distance(&q, d);
                    scene
                        .intersect(&q, d)
                        .map_or(boundary, |hit| hit.distance_m.min(boundary))
                })
                .sum::<f64>();
        }
    }
    let points = xs.len() * ys.len();
    #[allow(clippy::cast_precision_loss)] // grid sizes are far below 2^52
    let value = sum_m / (8.0 * points as f64) / params.drone_size_m;
    Ok(Traversability {
        value,
        points,
        occupied_points,
    })
}

/// Centred grid coordinates along one axis.
fn grid_axis(min_m: f64, max_m: f64, spacing_m: f64) -> Result<Vec<f64>> {
    let length_m = max_m - min_m;
    // A hair of slack so that a 3 m side at 1 m spacing gives 3 points despite rounding.
    let count = (length_m / spacing_m + 1e-9).floor();
    if count < 1.0 {
        return Err(SceneError::Parameter {
            name: "grid_spacing_m",
            reason: format!(
                "{spacing_m} m does not fit in the volume's {length_m} m horizontal side"
            ),
        });
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // 1 <= count, finite
    let count = count as usize;
    #[allow(clippy::cast_precision_loss)]
    let margin_m = (length_m - (count - 1) as f64 * spacing_m) / 2.0;
    #[allow(clippy::cast_precision_loss)]
    Ok((0..count)
        .map(|i| min_m + margin_m + i as f64 * spacing_m)
        .collect())
}
