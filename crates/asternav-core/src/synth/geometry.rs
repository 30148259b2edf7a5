//! Polygon shapes, their even-odd rasterisation, and the box filter that softens masks.
//!
//! Pixel centres are at integer coordinates (x = column, y = row), as in
//! [`crate::optics::Camera::project`]; a pixel belongs to a polygon when its centre does.

use std::f64::consts::TAU;

use rand::Rng;

/// Rows `y0..y1` and columns `x0..x1` of an image, half-open.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PixelRect {
    /// First row.
    pub y0: usize,
    /// One past the last row.
    pub y1: usize,
    /// First column.
    pub x0: usize,
    /// One past the last column.
    pub x1: usize,
}

impl PixelRect {
    /// True when the rectangle holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.y0 >= self.y1 || self.x0 >= self.x1
    }

    /// The rectangle grown by `margin` pixels on every side, clipped to `height × width`.
    pub fn grown(&self, margin: usize, height: usize, width: usize) -> Self {
        Self {
            y0: self.y0.saturating_sub(margin),
            y1: (self.y1 + margin).min(height),
            x0: self.x0.saturating_sub(margin),
            x1: (self.x1 + margin).min(width),
        }
    }
}

/// Appends the vertices `(x, y)` of a random polygon to `out`.
///
/// Vertices lie at increasing angles about the centre, so the polygon is simple. Convex:
/// all on one circle (points on a circle in angular order bound a convex polygon), then
/// squashed and rotated (affine maps keep convexity). Concave: each at its own radius in
/// `[min_radius_frac, 1] × radius`, which makes a star-shaped polygon.
#[allow(clippy::too_many_arguments)]
pub(crate) fn random_polygon(
    rng: &mut impl Rng,
    centre: (f64, f64),
    radius_px: f64,
    vertex_count: u32,
    concave: bool,
    min_radius_frac: f64,
    out: &mut Vec<[f64; 2]>,
) {
    let n = f64::from(vertex_count);
    let start_rad: f64 = rng.random_range(0.0..TAU);
    // Jittered angles avoid the slivers that fully random angles often give.
    let rotation_rad: f64 = rng.random_range(0.0..TAU);
    let aspect: f64 = rng.random_range(0.5..=1.0);
    let (sin_r, cos_r) = rotation_rad.sin_cos();
    for i in 0..vertex_count {
        let jitter: f64 = rng.random_range(-0.4..0.4);
        let angle = start_rad + TAU * (f64::from(i) + jitter) / n;
        let r = if concave {
            radius_px * rng.random_range(min_radius_frac..=1.0)
        } else {
            radius_px
        };
        let (u, v) = (r * angle.cos(), r * angle.sin() * aspect);
        out.push([
            centre.0 + u * cos_r - v * sin_r,
            centre.1 + u * sin_r + v * cos_r,
        ]);
    }
}

/// The pixels whose centres may lie inside `vertices`, clipped to the image; empty when
/// the polygon misses the image.
pub(crate) fn bounding_rect(vertices: &[[f64; 2]], height: usize, width: usize) -> PixelRect {
    let (mut min_x, mut max_x, mut min_y, mut max_y) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &[x, y] in vertices {
        min_x = min_x.min(x);
        max_x = max_x.max(x);
        min_y = min_y.min(y);
        max_y = max_y.max(y);
    }
    let clip = |lo: f64, hi: f64, size: usize| -> (usize, usize) {
        let first = lo.ceil().max(0.0);
        let last = (hi.floor() + 1.0).min(size as f64);
        if last <= first {
            (0, 0)
        } else {
            (first as usize, last as usize)
        }
    };
    let (x0, x1) = clip(min_x, max_x, width);
    let (y0, y1) = clip(min_y, max_y, height);
    PixelRect { y0, y1, x0, x1 }
}

/// Writes the polygon's hard mask (1 inside, 0 outside, by the even-odd rule) into
/// `mask` (row-major, `width` wide) over `rect`; pixels outside `rect` are not touched.
///
/// Per row, the crossings of the scanline with the edges are sorted; a pixel centre is
/// inside when an odd number of crossings lie to its right, i.e. between crossings
/// 2j and 2j+1. The edge predicate is the one of [`point_in_polygon`], so both agree.
pub(crate) fn rasterise(
    vertices: &[[f64; 2]],
    rect: PixelRect,
    width: usize,
    mask: &mut [f32],
    crossings: &mut Vec<f64>,
) {
    for y in rect.y0..rect.y1 {
        let row = &mut mask[y * width..(y + 1) * width];
        row[rect.x0..rect.x1].fill(0.0);
        let yf = y as f64;
        crossings.clear();
        let mut previous = vertices[vertices.len() - 1];
        for &vertex in vertices {
            let ([ax, ay], [bx, by]) = (previous, vertex);
            if (ay > yf) != (by > yf) {
                crossings.push(ax + (yf - ay) * (bx - ax) / (by - ay));
            }
            previous = vertex;
        }
        crossings.sort_unstable_by(f64::total_cmp);
        for pair in crossings.chunks_exact(2) {
            // With n (even) crossings, #{c > x} is odd iff #{c ≤ x} is odd, i.e.
            // c_2j ≤ x < c_2j+1: the centres ceil(c_2j)..ceil(c_2j+1).
            let first = pair[0].ceil().max(rect.x0 as f64);
            let last = pair[1].ceil().min(rect.x1 as f64);
            if last > first {
                row[first as usize..last as usize].fill(1.0);
            }
        }
    }
}

/// Even-odd point-in-polygon test (ray toward +x); the rasteriser uses the same edge
/// predicate, so the two agree pixel for pixel.
pub fn point_in_polygon(vertices: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let Some(&last) = vertices.last() else {
        return false;
    };
    let mut previous = last;
    for &vertex in vertices {
        let ([ax, ay], [bx, by]) = (previous, vertex);
        if (ay > y) != (by > y) && ax + (y - ay) * (bx - ax) / (by - ay) > x {
            inside = !inside;
        }
        previous = vertex;
    }
    inside
}

/// Box-filters `mask` over `rect` in place (radius `radius_px`, width 2r+1), using `tmp`
/// (same size as `mask`). Pixels of the image outside `rect` count as 0 and pixels
/// beyond the image border repeat the border, so a mask that touches the border stays 1
/// there. The caller grows `rect` by the radius so that the whole blurred mask fits.
pub(crate) fn box_blur(
    mask: &mut [f32],
    tmp: &mut [f32],
    rect: PixelRect,
    height: usize,
    width: usize,
    radius_px: usize,
) {
    if radius_px == 0 || rect.is_empty() {
        return;
    }
    let r = radius_px as isize;
    // Sums of 0/1 values stay exact integers in f32, so a mask far from any edge stays
    // exactly 0 or 1; the normalisation comes once, at the end.
    let area = ((2 * radius_px + 1) * (2 * radius_px + 1)) as f32;
    // Horizontal pass: mask -> tmp.
    for y in rect.y0..rect.y1 {
        let row = &mask[y * width..(y + 1) * width];
        let get = |x: isize| -> f32 {
            let clamped = x.clamp(0, width as isize - 1) as usize;
            if clamped >= rect.x0 && clamped < rect.x1 {
                row[clamped]
            } else {
                0.0
            }
        };
        let start = rect.x0 as isize;
        let mut sum: f32 = (start - r..=start + r).map(get).sum();
        let out = &mut tmp[y * width + rect.x0..y * width + rect.x1];
        for (x, slot) in (rect.x0..rect.x1).zip(out.iter_mut()) {
            *slot = sum;
            let xi = x as isize;
            sum += get(xi + r + 1) - get(xi - r);
        }
    }
    // Vertical pass: tmp -> mask, one running sum per column.
    let get_row = |y: isize| -> Option<usize> {
        let clamped = y.clamp(0, height as isize - 1) as usize;
        (clamped >= rect.y0 && clamped < rect.y1).then_some(clamped)
    };
    let start = rect.y0 as isize;
    for x in rect.x0..rect.x1 {
        let value = |y: isize| get_row(y).map_or(0.0, |row| tmp[row * width + x]);
        let mut sum: f32 = (start - r..=start + r).map(value).sum();
        for y in rect.y0..rect.y1 {
            mask[y * width + x] = sum / area;
            let yi = y as isize;
            sum += value(yi + r + 1) - value(yi - r);
        }
    }
}
