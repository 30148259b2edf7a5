//! Analytic ray tests and signed distances for the two solid shapes every obstacle reduces
//! to: a box in its own frame and a capped cylinder about an arbitrary axis.
//!
//! Ray tests assume the origin is outside the solid (callers check the signed distance
//! first) and a unit direction, so the returned parameter is a distance in metres.

use nalgebra::Vector3;

/// Hits closer than this are treated as the ray's own origin (self-intersection guard).
pub(crate) const EPS_M: f64 = 1e-9;

/// Entry of the ray `origin + t·direction` (t > 0) into the box `|p_i| ≤ half_i`, with the
/// outward normal of the face it enters through: the slab method.
pub(crate) fn ray_box(
    origin: &Vector3<f64>,
    direction: &Vector3<f64>,
    half_m: &Vector3<f64>,
) -> Option<(f64, Vector3<f64>)> {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    let mut normal = Vector3::zeros();
    for axis in 0..3 {
        let (o, d, h) = (origin[axis], direction[axis], half_m[axis]);
        if d.abs() < 1e-15 {
            // Parallel to this slab: inside it for every t, or never.
            if o.abs() > h {
                return None;
            }
            continue;
        }
        let (t1, t2) = ((-h - o) / d, (h - o) / d);
        let (t_in, t_out) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
        if t_in > t_near {
            t_near = t_in;
            normal = Vector3::zeros();
            normal[axis] = -d.signum();
        }
        t_far = t_far.min(t_out);
    }
    (t_near <= t_far && t_near > EPS_M).then_some((t_near, normal))
}

/// Signed distance from `p` to the box `|p_i| ≤ half_i` (negative inside).
pub(crate) fn box_distance(p: &Vector3<f64>, half_m: &Vector3<f64>) -> f64 {
    let q = p.abs() - half_m;
    let outside = q.map(|v| v.max(0.0)).norm();
    let inside = q.max().min(0.0);
    outside + inside
}

/// A solid cylinder from `base` along the unit `axis` for `length_m`, radius `radius_m`,
/// with flat caps.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Cylinder {
    pub base: Vector3<f64>,
    pub axis: Vector3<f64>,
    pub length_m: f64,
    pub radius_m: f64,
}

impl Cylinder {
    /// Splits `p − base` into its coordinate along the axis and its radial part.
    fn split(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let rel = p - self.base;
        let s = rel.dot(&self.axis);
        (s, rel - self.axis * s)
    }

    /// Signed distance from `p` (negative inside).
    pub(crate) fn distance(&self, p: &Vector3<f64>) -> f64 {
        let (s, radial) = self.split(p);
        let dr = radial.norm() - self.radius_m;
        let ds = (s - 0.5 * self.length_m).abs() - 0.5 * self.length_m;
        dr.max(0.0).hypot(ds.max(0.0)) + dr.max(ds).min(0.0)
    }

    /// First entry (t > 0) of the ray into the cylinder's side or caps, with the outward
    /// normal there.
    pub(crate) fn ray(
        &self,
        origin: &Vector3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)> {
        let (s0, w) = self.split(origin);
        let ds = direction.dot(&self.axis);
        let v = direction - self.axis * ds;
        let r2 = self.radius_m * self.radius_m;
        let mut best: Option<(f64, Vector3<f64>)> = None;
        let mut consider = |t: f64, normal: Vector3<f64>| {
            if t > EPS_M && best.is_none_or(|(b, _)| t < b) {
                best = Some((t, normal));
            }
        };
        // Side: |w + t·v| = r, kept where the axial coordinate lies on the segment.
        let a = v.norm_squared();
        if a > 1e-24 {
            let b = w.dot(&v);
            let c = w.norm_squared() - r2;
            let disc = b * b - a * c;
            if disc >= 0.0 {
                let t = (-b - disc.sqrt()) / a;
                let s = s0 + t * ds;
                if (0.0..=self.length_m).contains(&s) {
                    consider(t, (w + v * t) / self.radius_m);
                }
            }
        }
        // Caps: the planes s = 0 and s = length, kept inside the radius.
        if ds.abs() > 1e-15 {
            for (s_cap, sign) in [(0.0, -1.0), (self.length_m, 1.0)] {
                let t = (s_cap - s0) / ds;
                if (w + v * t).norm_squared() <= r2 {
                    consider(t, self.axis * sign);
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z).normalize()
    }

    #[test]
    fn slab_enters_the_nearest_face() {
        let half = Vector3::new(1.0, 0.5, 0.25);
        let (t, n) = ray_box(&Vector3::new(-3.0, 0.1, 0.0), &unit(1.0, 0.0, 0.0), &half)
            .expect("hits the -x face");
        assert!((t - 2.0).abs() < 1e-12);
        assert_eq!(n, Vector3::new(-1.0, 0.0, 0.0));
        // Parallel to the y slab but outside it: a miss.
        assert!(ray_box(&Vector3::new(-3.0, 0.6, 0.0), &unit(1.0, 0.0, 0.0), &half).is_none());
        // Pointing away: a miss.
        assert!(ray_box(&Vector3::new(-3.0, 0.0, 0.0), &unit(-1.0, 0.0, 0.0), &half).is_none());
        // Diagonal through the edge region: enters the +z face from above at z = 0.25.
        let (t, n) = ray_box(&Vector3::new(0.0, 0.0, 1.25), &unit(0.0, 0.0, -1.0), &half)
            .expect("hits the top");
        assert!((t - 1.0).abs() < 1e-12);
        assert_eq!(n, Vector3::new(0.0, 0.0, 1.0));
    }

    #[test]
    fn box_distance_is_euclidean_outside_and_negative_inside() {
        let half = Vector3::new(1.0, 1.0, 1.0);
        assert!((box_distance(&Vector3::new(4.0, 5.0, 0.0), &half) - 5.0).abs() < 1e-12);
        assert!((box_distance(&Vector3::new(0.5, 0.0, 0.0), &half) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn cylinder_side_caps_and_parallel_rays() {
        let c = Cylinder {
            base: Vector3::zeros(),
            axis: Vector3::z(),
            length_m: 2.0,
            radius_m: 0.5,
        };
        let (t, n) = c
            .ray(&Vector3::new(-3.0, 0.0, 1.0), &unit(1.0, 0.0, 0.0))
            .expect("side");
        assert!((t - 2.5).abs() < 1e-12);
        assert!((n - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        // Straight down the axis: the top cap.
        let (t, n) = c
            .ray(&Vector3::new(0.2, 0.0, 5.0), &unit(0.0, 0.0, -1.0))
            .expect("cap");
        assert!((t - 3.0).abs() < 1e-12);
        assert_eq!(n, Vector3::z());
        // Passing over the top, and beside the side: misses.
        assert!(
            c.ray(&Vector3::new(-3.0, 0.0, 2.1), &unit(1.0, 0.0, 0.0))
                .is_none()
        );
        assert!(
            c.ray(&Vector3::new(-3.0, 0.6, 1.0), &unit(1.0, 0.0, 0.0))
                .is_none()
        );
        // A slanted ray from above that the side would catch only below s = 0 hits the
        // top cap: from (−1, 0, 3) towards (0, 0, 2) it crosses z = 2 at x = 0.
        let (t, n) = c
            .ray(&Vector3::new(-1.0, 0.0, 3.0), &unit(1.0, 0.0, -1.0))
            .expect("slanted cap");
        assert!((t - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(n, Vector3::z());
        assert!((c.distance(&Vector3::new(0.0, 0.0, 3.0)) - 1.0).abs() < 1e-12);
        assert!((c.distance(&Vector3::new(2.0, 0.0, 3.0)) - 3.25f64.sqrt()).abs() < 1e-12);
        assert!((c.distance(&Vector3::new(0.0, 0.0, 1.0)) + 0.5).abs() < 1e-12);
    }
}
