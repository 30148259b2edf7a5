//! Surface reflectance at the projector's 850 nm: a mean albedo and an optional
//! procedural texture, evaluated at any point on a surface.
//!
//! The texture is 3-D value noise (a hashed lattice of cell size `scale_m`, smoothly
//! interpolated), so it needs no surface parametrisation and is identical wherever the
//! same material is seen from.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// How a surface's albedo varies across it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Texture {
    /// Uniform albedo (matte paint, black stickers, black PVC).
    Matte,
    /// Albedo modulated by `albedo · (1 + contrast · n)`, n ∈ [−1, 1] value noise.
    Textured {
        /// Relative modulation depth, 0–1.
        contrast: f64,
        /// Feature size of the pattern, metres.
        scale_m: f64,
    },
}

/// Reflectance of a Lambertian surface at 850 nm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    /// Mean diffuse albedo, 0–1 (matte black is about 0.03–0.05).
    pub albedo: f64,
    /// Variation across the surface.
    pub texture: Texture,
}

impl Material {
    /// Matte black (stickers, black PVC): albedo 0.04.
    pub const MATTE_BLACK: Self = Self {
        albedo: 0.04,
        texture: Texture::Matte,
    };

    /// Albedo at a surface point (world frame, metres), clamped to [0, 1].
    pub fn albedo_at(&self, point_m: &Vector3<f64>) -> f64 {
        self.albedo_with(point_m, &mut LatticeCell::default())
    }

    /// [`Self::albedo_at`], taking the texture's lattice values from `cell` when the point
    /// lies in the cell it holds, and leaving them there for the next point.
    pub(crate) fn albedo_with(&self, point_m: &Vector3<f64>, cell: &mut LatticeCell) -> f64 {
        match self.texture {
            Texture::Matte => self.albedo,
            Texture::Textured { contrast, scale_m } => {
                let n = cell.value_noise(&(point_m / scale_m));
                (self.albedo * (1.0 + contrast * n)).clamp(0.0, 1.0)
            }
        }
    }

    /// Checks the ranges; `field` prefixes the names in the error.
    pub(crate) fn validate(&self, field: &str) -> super::Result<()> {
        if !(0.0..=1.0).contains(&self.albedo) {
            return Err(super::SceneError::invalid(
                format!("{field}.albedo"),
                format!("must be within [0, 1], got {}", self.albedo),
            ));
        }
        if let Texture::Textured { contrast, scale_m } = self.texture {
            if !(0.0..=1.0).contains(&contrast) {
                return Err(super::SceneError::invalid(
                    format!("{field}.texture.contrast"),
                    format!("must be within [0, 1], got {contrast}"),
                ));
            }
            if !(scale_m.is_finite() && scale_m > 0.0) {
                return Err(super::SceneError::invalid(
                    format!("{field}.texture.scale_m"),
                    format!("must be finite and > 0, got {scale_m}"),
                ));
            }
        }
        Ok(())
    }
}

/// The lattice values at the corners of the last noise cell evaluated. Neighbouring pixels
/// of a textured surface mostly fall in one cell (a cell spans centimetres, a pixel's
/// footprint about a millimetre), so a renderer that keeps one per row of pixels hashes
/// each cell once instead of once per pixel. The values depend on the cell alone, so any
/// material may share it, and results are the same as without it.
#[derive(Debug, Clone, Default)]
pub(crate) struct LatticeCell {
    held: Option<([i64; 3], [f64; 8])>,
}

impl LatticeCell {
    /// Smoothly interpolated lattice noise in [−1, 1].
    fn value_noise(&mut self, p: &Vector3<f64>) -> f64 {
        let cell = p.map(f64::floor);
        let frac = p - cell;
        let smooth = frac.map(|f| f * f * (3.0 - 2.0 * f));
        // Lattice coordinates of any plausible scene fit easily in i64.
        #[allow(clippy::cast_possible_truncation)]
        let base = [cell[0] as i64, cell[1] as i64, cell[2] as i64];
        let values = match self.held {
            Some((held, values)) if held == base => values,
            _ => {
                let values = std::array::from_fn(|corner| {
                    lattice_value(std::array::from_fn(|axis| {
                        base[axis] + i64::from((corner >> axis) as u8 & 1)
                    }))
                });
                self.held = Some((base, values));
                values
            }
        };
        let mut acc = 0.0;
        for (corner, value) in values.iter().enumerate() {
            let mut weight = 1.0;
            for axis in 0..3 {
                weight *= if (corner >> axis) & 1 == 1 {
                    smooth[axis]
                } else {
                    1.0 - smooth[axis]
                };
            }
            acc += weight * value;
        }
        acc
    }
}

/// A fixed pseudo-random value in [−1, 1] per lattice point (SplitMix64 finaliser).
fn lattice_value(key: [i64; 3]) -> f64 {
    let mut h = 0x9E37_79B9_7F4A_7C15_u64;
    for k in key {
        h ^= k.cast_unsigned();
        h = h.wrapping_add(0x9E37_79B9_7F4A_7C15);
        h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h ^= h >> 31;
    }
    // The top 53 bits as a uniform fraction.
    #[allow(clippy::cast_precision_loss)]
    let unit = (h >> 11) as f64 / (1_u64 << 53) as f64;
    2.0 * unit - 1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matte_is_uniform_and_texture_stays_in_its_band() {
        let p = Vector3::new(0.3, -1.2, 0.7);
        assert_eq!(Material::MATTE_BLACK.albedo_at(&p), 0.04);
        let m = Material {
            albedo: 0.4,
            texture: Texture::Textured {
                contrast: 0.5,
                scale_m: 0.05,
            },
        };
        let samples: Vec<f64> = (0..2000)
            .map(|i| m.albedo_at(&Vector3::new(f64::from(i) * 0.0137, 0.21, 0.5)))
            .collect();
        assert!(samples.iter().all(|a| (0.2..=0.6).contains(a)));
        let mean = samples.iter().sum::<f64>() / 2000.0;
        assert!((mean - 0.4).abs() < 0.03, "mean albedo {mean}");
        let spread = samples.iter().fold(0.0_f64, |m, a| m.max((a - 0.4).abs()));
        assert!(spread > 0.1, "texture too flat: {spread}");
        // Deterministic: the same point gives the same albedo.
        assert_eq!(m.albedo_at(&p), m.albedo_at(&p));
    }

    #[test]
    fn a_held_cell_gives_the_same_albedo() {
        // A walk that stays in cells for a while, crosses them, and switches materials
        // (with other scales, so other cells) gives what fresh evaluation gives.
        let coarse = Material {
            albedo: 0.3,
            texture: Texture::Textured {
                contrast: 0.5,
                scale_m: 0.05,
            },
        };
        let fine = Material {
            albedo: 0.5,
            texture: Texture::Textured {
                contrast: 0.9,
                scale_m: 0.013,
            },
        };
        let mut cell = LatticeCell::default();
        for i in 0..3000 {
            let p = Vector3::new(
                1.0 + f64::from(i) * 0.001,
                -0.4 + f64::from(i % 7) * 0.002,
                f64::from(i / 500) * 0.03,
            );
            let material = if i % 400 < 300 { &coarse } else { &fine };
            assert_eq!(material.albedo_with(&p, &mut cell), material.albedo_at(&p));
        }
    }
}
