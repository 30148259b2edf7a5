//! Reference images I_ref: seeded procedural textures, or a user's folder of PNGs.
//!
//! Every reference is in [0, 1]; the generator scales it by w_ref.

use std::fs;
use std::path::Path;

use rand::Rng;

use super::config::ReferenceSource;
use crate::error::{Error, Result};
use crate::image_io::read_gray_png;

/// Smallest lattice cell of the value noise, pixels; sizes the lattice scratch.
const MIN_CELL_PX: f64 = 4.0;

/// The references a generator draws from, prepared once.
#[derive(Debug, Clone)]
pub(crate) enum References {
    None,
    Procedural,
    /// Images already at the working size, row-major.
    Images(Vec<Vec<f32>>),
}

impl References {
    /// Prepares `source` for `height × width` outputs (reads and resizes a folder).
    pub(crate) fn prepare(source: &ReferenceSource, height: usize, width: usize) -> Result<Self> {
        match source {
            ReferenceSource::None => Ok(Self::None),
            ReferenceSource::Procedural => Ok(Self::Procedural),
            ReferenceSource::Folder { path } => load_folder(path, height, width).map(Self::Images),
        }
    }

    /// SHA-256 (hex) of the prepared folder images (size and samples), for a dataset
    /// manifest: a sample also depends on them. `None` for built-in sources.
    pub(crate) fn content_sha256(&self) -> Option<String> {
        use sha2::{Digest, Sha256};
        let Self::Images(images) = self else {
            return None;
        };
        let mut hasher = Sha256::new();
        hasher.update(b"asternav-synth-references-v1");
        hasher.update((images.len() as u64).to_le_bytes());
        for image in images {
            hasher.update((image.len() as u64).to_le_bytes());
            for v in image {
                hasher.update(v.to_bits().to_le_bytes());
            }
        }
        Some(format!("{:x}", hasher.finalize()))
    }

    /// Lattice scratch length the procedural textures need.
    pub(crate) fn lattice_len(height: usize, width: usize) -> usize {
        let cells = |size: usize| (size as f64 / MIN_CELL_PX).ceil() as usize + 2;
        // The lattice, then each lattice row interpolated to the full width.
        cells(height) * (cells(width) + width)
    }

    /// Writes one reference image into `out` (`height × width`, row-major).
    pub(crate) fn render(
        &self,
        rng: &mut impl Rng,
        lattice: &mut Vec<f32>,
        out: &mut [f32],
        height: usize,
        width: usize,
    ) {
        match self {
            Self::None => out.fill(0.0),
            Self::Procedural => match rng.random_range(0..3u32) {
                0 => value_noise(rng, lattice, out, height, width),
                1 => rectangles(rng, out, height, width),
                _ => {
                    // A gradient under faint value noise: large smooth shading.
                    value_noise(rng, lattice, out, height, width);
                    gradient(rng, out, height, width);
                }
            },
            Self::Images(images) => {
                let index = rng.random_range(0..images.len());
                let image = &images[index];
                let (flip_x, flip_y) = (rng.random_bool(0.5), rng.random_bool(0.5));
                for y in 0..height {
                    let source_y = if flip_y { height - 1 - y } else { y };
                    let source = &image[source_y * width..(source_y + 1) * width];
                    let target = &mut out[y * width..(y + 1) * width];
                    if flip_x {
                        for (t, s) in target.iter_mut().zip(source.iter().rev()) {
                            *t = *s;
                        }
                    } else {
                        target.copy_from_slice(source);
                    }
                }
            }
        }
    }
}

/// Multi-octave value noise in [0, 1]: random values on a lattice, smoothly interpolated.
fn value_noise(
    rng: &mut impl Rng,
    lattice: &mut Vec<f32>,
    out: &mut [f32],
    height: usize,
    width: usize,
) {
    out.fill(0.0);
    let octaves = rng.random_range(1..=4u32);
    let mut cell_px: f64 = rng.random_range(16.0..96.0);
    let mut amplitude = 1.0f32;
    let mut total = 0.0f32;
    for _ in 0..octaves {
        let cell = cell_px.max(MIN_CELL_PX);
        let cols = (width as f64 / cell).ceil() as usize + 2;
        let rows = (height as f64 / cell).ceil() as usize + 2;
        lattice.clear();
        lattice.extend((0..rows * cols).map(|_| rng.random::<f32>()));
        let inv = (1.0 / cell) as f32;
        // Interpolate every lattice row along x once, then each output row is one lerp
        // between two of those rows.
        for gy in 0..rows {
            for x in 0..width {
                let fx = x as f32 * inv;
                let (gx, tx) = (fx as usize, smooth(fx.fract()));
                let node = &lattice[gy * cols + gx..];
                let value = node[0] + (node[1] - node[0]) * tx;
                lattice.push(value);
            }
        }
        let across = &lattice[rows * cols..];
        for y in 0..height {
            let fy = y as f32 * inv;
            let (gy, ty) = (fy as usize, smooth(fy.fract()));
            let upper = &across[gy * width..(gy + 1) * width];
            let lower = &across[(gy + 1) * width..(gy + 2) * width];
            let row = &mut out[y * width..(y + 1) * width];
            for ((value, &upper), &lower) in row.iter_mut().zip(upper).zip(lower) {
                *value += amplitude * (upper + (lower - upper) * ty);
            }
        }
        total += amplitude;
        amplitude *= 0.5;
        cell_px *= 0.5;
    }
    let scale = 1.0 / total;
    out.iter_mut().for_each(|v| *v *= scale);
}

fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// A flat base with random axis-aligned rectangles painted over it.
fn rectangles(rng: &mut impl Rng, out: &mut [f32], height: usize, width: usize) {
    out.fill(rng.random_range(0.0..0.5));
    for _ in 0..rng.random_range(2..=24u32) {
        let (xa, xb) = (rng.random_range(0..width), rng.random_range(0..width));
        let (ya, yb) = (rng.random_range(0..height), rng.random_range(0..height));
        let value: f32 = rng.random();
        for y in ya.min(yb)..=ya.max(yb) {
            out[y * width + xa.min(xb)..=y * width + xa.max(xb)].fill(value);
        }
    }
}

/// Multiplies `out` by a linear ramp from `low` to 1 in a random direction.
fn gradient(rng: &mut impl Rng, out: &mut [f32], height: usize, width: usize) {
    let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let low: f32 = rng.random_range(0.0..0.8);
    let (sin, cos) = angle.sin_cos();
    let half_diagonal = 0.5 * ((width * width + height * height) as f32).sqrt();
    let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
    for y in 0..height {
        for x in 0..width {
            let along = ((x as f32 - cx) * cos + (y as f32 - cy) * sin) / half_diagonal;
            let ramp = low + (1.0 - low) * (0.5 + 0.5 * along).clamp(0.0, 1.0);
            out[y * width + x] *= ramp;
        }
    }
}

/// Reads every `.png` in `dir` (name order), scales each to cover `height × width` and
/// crops its centre.
fn load_folder(dir: &Path, height: usize, width: usize) -> Result<Vec<Vec<f32>>> {
    let entries = fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut paths = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let is_png = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("png"));
        if is_png && path.is_file() {
            paths.push(path);
        }
    }
    paths.sort();
    if paths.is_empty() {
        return Err(Error::invalid(
            "reference",
            format!("folder {} holds no PNG", dir.display()),
        ));
    }
    paths
        .iter()
        .map(|path| {
            let image = read_gray_png(path)?;
            let scale = 1.0 / f32::from(image.max_value);
            let pixels = image.pixels.mapv(|v| f32::from(v) * scale);
            Ok(resize_cover(&pixels, height, width))
        })
        .collect()
}

/// Bilinear resize that scales `source` to cover `height × width`, centred, then crops.
pub(crate) fn resize_cover(source: &ndarray::Array2<f32>, height: usize, width: usize) -> Vec<f32> {
    let (source_h, source_w) = source.dim();
    let scale = (width as f64 / source_w as f64).max(height as f64 / source_h as f64);
    // Output pixel centre (x + 0.5) maps to source (x + 0.5 − shift) / scale.
    let shift_x = (width as f64 - source_w as f64 * scale) / 2.0;
    let shift_y = (height as f64 - source_h as f64 * scale) / 2.0;
    let sample = |pos: f64, size: usize| -> (usize, usize, f32) {
        let p = pos.clamp(0.0, (size - 1) as f64);
        let i = (p.floor() as usize).min(size.saturating_sub(2));
        let j = (i + 1).min(size - 1);
        (i, j, (p - i as f64) as f32)
    };
    let mut out = Vec::with_capacity(height * width);
    for y in 0..height {
        let (y0, y1, ty) = sample((y as f64 + 0.5 - shift_y) / scale - 0.5, source_h);
        for x in 0..width {
            let (x0, x1, tx) = sample((x as f64 + 0.5 - shift_x) / scale - 0.5, source_w);
            let top = source[(y0, x0)] + (source[(y0, x1)] - source[(y0, x0)]) * tx;
            let bottom = source[(y1, x0)] + (source[(y1, x1)] - source[(y1, x0)]) * tx;
            out.push(top + (bottom - top) * ty);
        }
    }
    out
}
