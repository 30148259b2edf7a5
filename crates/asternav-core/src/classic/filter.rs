//! Separable image filters on `f32`: the Gaussian blur, the Difference of Gaussians and
//! the box mean, all with OpenCV's default border (`BORDER_REFLECT_101`: `dcb|abcd|cba`,
//! the edge pixel is not repeated).
//!
//! The passes are fused: each output row is filtered vertically into a padded row buffer
//! and then horizontally out of it, so there is no intermediate image and each rayon
//! thread takes a band of rows. The Gaussian passes run in register blocks over
//! contiguous rows, compiled per instruction set through `pulp` (AVX-512 or AVX2 + FMA on x86-64,
//! NEON on aarch64), which keeps this crate free of `unsafe`. The per-thread row buffers
//! live in a [`FilterScratch`] that callers keep, so repeated calls do not allocate.

use ndarray::{ArrayView2, ArrayViewMut2};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Largest σ accepted, pixels: far beyond any blur circle, and it bounds the kernel's
/// allocation.
pub const MAX_SIGMA_PX: f64 = 4096.0;

/// A sampled, normalised 1-D Gaussian of radius ⌈3σ⌉ (the kernel has 2⌈3σ⌉ + 1 taps).
///
/// The taps are computed like OpenCV's `getGaussianKernel`: exp(−x²/2σ²) in `f64`,
/// normalised to sum 1, then rounded to `f32`. 3σ keeps 99.7 % of the mass; OpenCV's own
/// default for float images, ≈4σ, costs a third more for 0.3 % of it.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianKernel {
    sigma_px: f64,
    /// Tap weights from the centre outwards: `half[i]` weighs the pixels at ±i.
    half: Vec<f32>,
}

impl GaussianKernel {
    /// The kernel of standard deviation `sigma_px` (finite, > 0 and ≤ [`MAX_SIGMA_PX`]).
    pub fn new(sigma_px: f64) -> Result<Self> {
        Self::named("sigma_px", sigma_px)
    }

    /// [`GaussianKernel::new`], with errors naming the caller's parameter.
    pub(crate) fn named(name: &'static str, sigma_px: f64) -> Result<Self> {
        if !(sigma_px.is_finite() && sigma_px > 0.0 && sigma_px <= MAX_SIGMA_PX) {
            return Err(Error::invalid(
                name,
                format!("must be finite, > 0 and <= {MAX_SIGMA_PX} px, got {sigma_px}"),
            ));
        }
        let radius = (3.0 * sigma_px).ceil() as usize;
        let raw: Vec<f64> = (0..=radius)
            .map(|i| (-((i * i) as f64) / (2.0 * sigma_px * sigma_px)).exp())
            .collect();
        let sum = raw[0] + 2.0 * raw[1..].iter().sum::<f64>();
        Ok(Self {
            sigma_px,
            half: raw.iter().map(|w| (w / sum) as f32).collect(),
        })
    }

    /// σ, pixels.
    pub fn sigma_px(&self) -> f64 {
        self.sigma_px
    }

    /// Radius r = ⌈3σ⌉: the kernel spans 2r + 1 pixels.
    pub fn radius(&self) -> usize {
        self.half.len() - 1
    }

    /// The 2r + 1 taps, left to right.
    pub fn taps(&self) -> Vec<f32> {
        self.half
            .iter()
            .rev()
            .chain(&self.half[1..])
            .copied()
            .collect()
    }
}

/// Per-thread row buffers of the filters; keep one and pass it to every call.
#[derive(Debug, Clone, Default)]
pub struct FilterScratch {
    rows: Vec<BandScratch>,
    sums: Vec<(Vec<f64>, Vec<f64>)>,
}

/// Checks what every filter input must be: non-empty, row-major and finite. Returns the
/// pixels as one slice.
pub(crate) fn image_slice<'a>(
    name: &'static str,
    image: &'a ArrayView2<'_, f32>,
) -> Result<&'a [f32]> {
    let (height, width) = image.dim();
    if height == 0 || width == 0 {
        return Err(Error::invalid(
            name,
            format!("image is empty ({width}x{height})"),
        ));
    }
    let pixels = image
        .as_slice()
        .ok_or_else(|| Error::invalid(name, "image must be contiguous and row-major"))?;
    if let Some(at) = pixels.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            name,
            format!(
                "non-finite value {} at row {}, column {}",
                pixels[at],
                at / width,
                at % width
            ),
        ));
    }
    Ok(pixels)
}

/// The output's pixels, after checking that it has the input's shape.
pub(crate) fn output_slice<'a>(
    out: &'a mut ArrayViewMut2<'_, f32>,
    dim: (usize, usize),
) -> Result<&'a mut [f32]> {
    if out.dim() != dim {
        return Err(Error::invalid(
            "out",
            format!("output is {:?}, the image {dim:?}", out.dim()),
        ));
    }
    out.as_slice_mut()
        .ok_or_else(|| Error::invalid("out", "output must be contiguous and row-major"))
}

/// Checks that a filter of `radius` fits the image: reflect-101 borders are defined for
/// r ≤ n − 1, and a kernel wider than the image (2r + 1 > n) filters mostly mirror images.
pub(crate) fn check_fits(
    name: &'static str,
    radius: usize,
    (height, width): (usize, usize),
) -> Result<()> {
    match radius.checked_mul(2).and_then(|d| d.checked_add(1)) {
        Some(span) if span <= height.min(width) => Ok(()),
        span => Err(Error::invalid(
            name,
            format!(
                "the kernel spans {} px, more than the {width}x{height} image",
                span.map_or_else(|| "too many".to_string(), |s| s.to_string())
            ),
        )),
    }
}

/// Reflect-101 index for `i` in `[-(n − 1), 2(n − 1)]`.
fn reflect(i: isize, n: usize) -> usize {
    let last = n as isize - 1;
    if i < 0 {
        (-i) as usize
    } else if i > last {
        (2 * last - i) as usize
    } else {
        i as usize
    }
}

/// Bands of whole rows, one per thread of the current rayon pool.
fn band_rows(height: usize) -> usize {
    height.div_ceil(rayon::current_num_threads().clamp(1, height))
}

/// Pixels per register block of the inner loops: 64 `f32` are eight AVX2 (four AVX-512,
/// sixteen NEON) registers, enough independent accumulators to hide the latency of fused
/// multiply-adds; a block accumulates every tap in registers and is stored once. Rows
/// that are not a multiple go on in blocks of [`SMALL_BLOCK`], then pixel by pixel.
const BLOCK: usize = 64;
const SMALL_BLOCK: usize = 8;

/// What a separable pass computes: one Gaussian, or the difference of two.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Separable<'a> {
    /// G_σ ⊛ I.
    Gaussian(&'a GaussianKernel),
    /// G_small ⊛ I − G_large ⊛ I, with σ_small < σ_large. The vertical pass reads each
    /// source row once for both kernels, and the horizontal pass subtracts as it goes,
    /// so a DoG costs less than two blurs and a subtraction.
    Dog {
        /// The narrower Gaussian.
        small: &'a GaussianKernel,
        /// The wider Gaussian.
        large: &'a GaussianKernel,
    },
}

impl Separable<'_> {
    /// The radius of the widest kernel.
    pub(crate) fn radius(&self) -> usize {
        match self {
            Self::Gaussian(kernel) => kernel.radius(),
            Self::Dog { large, .. } => large.radius(),
        }
    }
}

/// A separable filter of a checked image into a checked output of the same size.
pub(crate) fn filter_unchecked(
    filter: Separable<'_>,
    src: &[f32],
    (height, width): (usize, usize),
    out: &mut [f32],
    scratch: &mut FilterScratch,
) {
    let r = filter.radius();
    let rows = band_rows(height);
    let bands = height.div_ceil(rows);
    let arch = pulp::Arch::new();
    if scratch.rows.len() < bands {
        scratch.rows.resize_with(bands, Default::default);
    }
    out.par_chunks_mut(rows * width)
        .zip(scratch.rows.par_iter_mut())
        .enumerate()
        .for_each(|(band, (out, rows_scratch))| {
            rows_scratch.first.resize(width + 2 * r, 0.0);
            rows_scratch.second.resize(width + 2 * r, 0.0);
            rows_scratch.offsets.resize(2 * r + 1, 0);
            arch.dispatch(Band {
                filter,
                src,
                size: (height, width),
                first_row: band * rows,
                out,
                scratch: rows_scratch,
            });
        });
}

/// A band's padded row buffers and the offsets of the rows its kernel spans.
#[derive(Debug, Clone, Default)]
pub(crate) struct BandScratch {
    first: Vec<f32>,
    second: Vec<f32>,
    offsets: Vec<usize>,
}

/// One band of rows, as a [`pulp::WithSimd`] operation: `Arch::dispatch` compiles it once
/// per instruction set (AVX-512, AVX2 + FMA, NEON, baseline) and runs the best the CPU
/// has. The loops stay plain Rust that the compiler vectorises; the dispatch only widens
/// the registers and turns `mul_add` into one instruction (on a CPU without FMA, the
/// baseline build calls the C library's `fmaf` instead, which is slow but exact).
struct Band<'a> {
    filter: Separable<'a>,
    src: &'a [f32],
    size: (usize, usize),
    first_row: usize,
    out: &'a mut [f32],
    scratch: &'a mut BandScratch,
}

impl pulp::WithSimd for Band<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let Self {
            filter,
            src,
            size: (height, width),
            first_row,
            out,
            scratch,
        } = self;
        let r = filter.radius();
        for (dy, out_row) in out.chunks_exact_mut(width).enumerate() {
            let y = (first_row + dy) as isize;
            // Where the rows y − r ..= y + r start, mirrored at the borders.
            for (i, offset) in scratch.offsets.iter_mut().enumerate() {
                *offset = reflect(y + i as isize - r as isize, height) * width;
            }
            let offsets = &scratch.offsets;
            // Vertical pass into the middle of the padded rows, then the mirrored ends,
            // then the horizontal pass out of them.
            match filter {
                Separable::Gaussian(kernel) => {
                    let k = &kernel.half;
                    let mid = &mut scratch.first[r..r + width];
                    for_each_block(
                        width,
                        &mut Vertical {
                            k,
                            src,
                            offsets,
                            out: mid,
                        },
                    );
                    mirror_ends(&mut scratch.first, r, width);
                    let pad = &scratch.first;
                    for_each_block(
                        width,
                        &mut Horizontal {
                            k,
                            pad,
                            out: out_row,
                        },
                    );
                }
                Separable::Dog { small, large } => {
                    let (ks, kl) = (&small.half, &large.half);
                    for_each_block(
                        width,
                        &mut VerticalPair {
                            small: ks,
                            large: kl,
                            src,
                            offsets,
                            out_small: &mut scratch.first[r..r + width],
                            out_large: &mut scratch.second[r..r + width],
                        },
                    );
                    mirror_ends(&mut scratch.first, r, width);
                    mirror_ends(&mut scratch.second, r, width);
                    for_each_block(
                        width,
                        &mut HorizontalDifference {
                            small: ks,
                            large: kl,
                            pad_small: &scratch.first,
                            pad_large: &scratch.second,
                            out: out_row,
                        },
                    );
                }
            }
        }
    }
}

/// Fills the r padding values at each end of a row with its reflect-101 mirror image.
#[inline(always)]
fn mirror_ends(pad: &mut [f32], r: usize, width: usize) {
    for j in 1..=r {
        pad[r - j] = pad[r + j];
        pad[r + width - 1 + j] = pad[r + width - 1 - j];
    }
}

/// One pass over N consecutive output pixels starting at column `x`.
trait BlockOp {
    fn block<const N: usize>(&mut self, x: usize);
}

/// Runs `op` over a row in big blocks, then small ones, then single pixels.
#[inline(always)]
fn for_each_block(width: usize, op: &mut impl BlockOp) {
    let big = width - width % BLOCK;
    let small = big + (width - big) / SMALL_BLOCK * SMALL_BLOCK;
    for x in (0..big).step_by(BLOCK) {
        op.block::<BLOCK>(x);
    }
    for x in (big..small).step_by(SMALL_BLOCK) {
        op.block::<SMALL_BLOCK>(x);
    }
    for x in small..width {
        op.block::<1>(x);
    }
}

/// acc += w · (p + q) over paired taps.
#[inline(always)]
fn pair_taps<const N: usize>(acc: &mut [f32; N], weight: f32, p: &[f32], q: &[f32]) {
    for ((a, &p), &q) in acc.iter_mut().zip(&p[..N]).zip(&q[..N]) {
        *a = weight.mul_add(p + q, *a);
    }
}

/// acc = w · c.
#[inline(always)]
fn centre_tap<const N: usize>(weight: f32, c: &[f32]) -> [f32; N] {
    let mut acc = [0.0; N];
    for (a, &c) in acc.iter_mut().zip(&c[..N]) {
        *a = weight * c;
    }
    acc
}

/// Vertical pass of one kernel; `offsets` holds rows y − r ..= y + r of a kernel at
/// least as wide.
struct Vertical<'a> {
    k: &'a [f32],
    src: &'a [f32],
    offsets: &'a [usize],
    out: &'a mut [f32],
}

impl BlockOp for Vertical<'_> {
    #[inline(always)]
    fn block<const N: usize>(&mut self, x: usize) {
        let centre = self.offsets.len() / 2;
        let row = |i: usize| &self.src[self.offsets[i] + x..];
        let mut acc = centre_tap::<N>(self.k[0], row(centre));
        for (i, &weight) in self.k.iter().enumerate().skip(1) {
            pair_taps(&mut acc, weight, row(centre - i), row(centre + i));
        }
        self.out[x..x + N].copy_from_slice(&acc);
    }
}

/// Vertical pass of both kernels of a DoG, sharing the loads and sums of the taps they
/// have in common.
struct VerticalPair<'a> {
    small: &'a [f32],
    large: &'a [f32],
    src: &'a [f32],
    offsets: &'a [usize],
    out_small: &'a mut [f32],
    out_large: &'a mut [f32],
}

impl BlockOp for VerticalPair<'_> {
    #[inline(always)]
    fn block<const N: usize>(&mut self, x: usize) {
        let centre = self.offsets.len() / 2;
        let row = |i: usize| &self.src[self.offsets[i] + x..];
        let mut acc_small = centre_tap::<N>(self.small[0], row(centre));
        let mut acc_large = centre_tap::<N>(self.large[0], row(centre));
        for (i, &weight) in self.large.iter().enumerate().skip(1) {
            let (p, q) = (&row(centre - i)[..N], &row(centre + i)[..N]);
            match self.small.get(i) {
                Some(&weight_small) => {
                    for (((s, l), &p), &q) in acc_small.iter_mut().zip(&mut acc_large).zip(p).zip(q)
                    {
                        let sum = p + q;
                        *s = weight_small.mul_add(sum, *s);
                        *l = weight.mul_add(sum, *l);
                    }
                }
                None => pair_taps(&mut acc_large, weight, p, q),
            }
        }
        self.out_small[x..x + N].copy_from_slice(&acc_small);
        self.out_large[x..x + N].copy_from_slice(&acc_large);
    }
}

/// Horizontal pass of one kernel out of a row padded by its radius.
struct Horizontal<'a> {
    k: &'a [f32],
    pad: &'a [f32],
    out: &'a mut [f32],
}

impl BlockOp for Horizontal<'_> {
    #[inline(always)]
    fn block<const N: usize>(&mut self, x: usize) {
        let r = (self.pad.len() - self.out.len()) / 2;
        let mut acc = centre_tap::<N>(self.k[0], &self.pad[r + x..]);
        for (i, &weight) in self.k.iter().enumerate().skip(1) {
            pair_taps(
                &mut acc,
                weight,
                &self.pad[r + x - i..],
                &self.pad[r + x + i..],
            );
        }
        self.out[x..x + N].copy_from_slice(&acc);
    }
}

/// Horizontal pass of a DoG: the small kernel over one padded row minus the large one
/// over the other, in one accumulator.
struct HorizontalDifference<'a> {
    small: &'a [f32],
    large: &'a [f32],
    pad_small: &'a [f32],
    pad_large: &'a [f32],
    out: &'a mut [f32],
}

impl BlockOp for HorizontalDifference<'_> {
    #[inline(always)]
    fn block<const N: usize>(&mut self, x: usize) {
        let r = (self.pad_small.len() - self.out.len()) / 2;
        let (s, l) = (self.pad_small, self.pad_large);
        let mut acc = centre_tap::<N>(self.small[0], &s[r + x..]);
        for (a, &c) in acc.iter_mut().zip(&l[r + x..r + x + N]) {
            *a = (-self.large[0]).mul_add(c, *a);
        }
        for (i, &weight) in self.small.iter().enumerate().skip(1) {
            pair_taps(&mut acc, weight, &s[r + x - i..], &s[r + x + i..]);
        }
        for (i, &weight) in self.large.iter().enumerate().skip(1) {
            pair_taps(&mut acc, -weight, &l[r + x - i..], &l[r + x + i..]);
        }
        self.out[x..x + N].copy_from_slice(&acc);
    }
}

/// Box mean over a (2r + 1)² window of a checked image (radius already checked to fit).
pub(crate) fn box_mean_unchecked(
    radius: usize,
    src: &[f32],
    (height, width): (usize, usize),
    out: &mut [f32],
    scratch: &mut FilterScratch,
) {
    let rows = band_rows(height);
    let bands = height.div_ceil(rows);
    if scratch.sums.len() < bands {
        scratch.sums.resize_with(bands, Default::default);
    }
    out.par_chunks_mut(rows * width)
        .zip(scratch.sums.par_iter_mut())
        .enumerate()
        .for_each(|(band, (out, (columns, pad)))| {
            columns.resize(width, 0.0);
            pad.resize(width + 2 * radius, 0.0);
            box_band(radius, src, (height, width), band * rows, out, columns, pad);
        });
}

fn box_band(
    r: usize,
    src: &[f32],
    (height, width): (usize, usize),
    first_row: usize,
    out: &mut [f32],
    columns: &mut [f64],
    pad: &mut [f64],
) {
    let row = |y: isize| {
        let y = reflect(y, height);
        &src[y * width..(y + 1) * width]
    };
    let inv_area = 1.0 / ((2 * r + 1) * (2 * r + 1)) as f64;
    // Running column sums in f64, started afresh for each band: sliding a window adds one
    // row and subtracts another, and f32 sums would drift over hundreds of rows.
    let y0 = first_row as isize;
    let out_len = out.len();
    columns.fill(0.0);
    for i in -(r as isize)..=r as isize {
        for (s, &v) in columns.iter_mut().zip(row(y0 + i)) {
            *s += f64::from(v);
        }
    }
    for (dy, out_row) in out.chunks_exact_mut(width).enumerate() {
        let y = y0 + dy as isize;
        pad[r..r + width].copy_from_slice(columns);
        for j in 1..=r {
            pad[r - j] = pad[r + j];
            pad[r + width - 1 + j] = pad[r + width - 1 - j];
        }
        let mut sum: f64 = pad[..2 * r + 1].iter().sum();
        for (x, o) in out_row.iter_mut().enumerate() {
            *o = (sum * inv_area) as f32;
            if x + 1 < width {
                sum += pad[x + 2 * r + 1] - pad[x];
            }
        }
        if (dy + 1) * width < out_len {
            let (enter, leave) = (row(y + r as isize + 1), row(y - r as isize));
            for ((s, &a), &b) in columns.iter_mut().zip(enter).zip(leave) {
                *s += f64::from(a) - f64::from(b);
            }
        }
    }
}

/// Gaussian blur with reflect-101 borders: `out` = `image` ⊛ G_σ, for images and outputs
/// of the same size, row-major. Errors on an empty, non-finite or non-contiguous image, a
/// size mismatch, or a kernel (2⌈3σ⌉ + 1 taps) longer than the image's shorter side.
pub fn gaussian_blur_into(
    kernel: &GaussianKernel,
    image: ArrayView2<'_, f32>,
    mut out: ArrayViewMut2<'_, f32>,
    scratch: &mut FilterScratch,
) -> Result<()> {
    let src = image_slice("image", &image)?;
    check_fits("sigma_px", kernel.radius(), image.dim())?;
    let dst = output_slice(&mut out, image.dim())?;
    filter_unchecked(Separable::Gaussian(kernel), src, image.dim(), dst, scratch);
    Ok(())
}

/// Mean over the (2r + 1)² window around each pixel, reflect-101 borders (OpenCV's
/// `blur` with `ksize = (2r + 1, 2r + 1)`). Errors as [`gaussian_blur_into`].
pub fn box_mean_into(
    radius_px: usize,
    image: ArrayView2<'_, f32>,
    mut out: ArrayViewMut2<'_, f32>,
    scratch: &mut FilterScratch,
) -> Result<()> {
    let src = image_slice("image", &image)?;
    check_fits("radius_px", radius_px, image.dim())?;
    let dst = output_slice(&mut out, image.dim())?;
    box_mean_unchecked(radius_px, src, image.dim(), dst, scratch);
    Ok(())
}

#[cfg(test)]
mod tests {
    use ndarray::Array2;

    use super::*;

    /// Direct 2-D convolution with explicit reflect-101 indexing, in f64: the definition,
    /// written independently of the fused passes.
    fn reference(image: &Array2<f32>, taps: &[f64]) -> Array2<f64> {
        let (h, w) = image.dim();
        let r = (taps.len() / 2) as isize;
        let mirror = |i: isize, n: isize| {
            if i < 0 {
                -i
            } else if i >= n {
                2 * (n - 1) - i
            } else {
                i
            }
        };
        Array2::from_shape_fn((h, w), |(y, x)| {
            let mut acc = 0.0;
            for dy in -r..=r {
                for dx in -r..=r {
                    let yy = mirror(y as isize + dy, h as isize) as usize;
                    let xx = mirror(x as isize + dx, w as isize) as usize;
                    acc += taps[(dy + r) as usize]
                        * taps[(dx + r) as usize]
                        * f64::from(image[(yy, xx)]);
                }
            }
            acc
        })
    }

    fn test_image(h: usize, w: usize) -> Array2<f32> {
        // Deterministic, non-separable, with a bright spot on the border.
        let mut image = Array2::from_shape_fn((h, w), |(y, x)| {
            ((y * 7 + x * 13) % 17) as f32 / 17.0 + ((x * y) % 5) as f32 * 0.1
        });
        image[(0, w - 1)] = 5.0;
        image
    }

    #[test]
    fn kernel_taps_are_the_normalised_gaussian() {
        let kernel = GaussianKernel::new(1.5).expect("valid sigma");
        assert_eq!(kernel.radius(), 5);
        let taps = kernel.taps();
        assert_eq!(taps.len(), 11);
        let raw: Vec<f64> = (-5..=5_i32)
            .map(|x| (-f64::from(x * x) / (2.0 * 1.5 * 1.5)).exp())
            .collect();
        let sum: f64 = raw.iter().sum();
        for (t, g) in taps.iter().zip(&raw) {
            assert!((f64::from(*t) - g / sum).abs() < 1e-7);
        }
        // ⌈3σ⌉ exactly at an integer.
        assert_eq!(GaussianKernel::new(2.0).expect("valid").radius(), 6);
        assert_eq!(GaussianKernel::new(0.1).expect("valid").radius(), 1);
    }

    #[test]
    fn blur_matches_direct_convolution_with_reflect_101() {
        for (h, w, sigma) in [(23, 31, 1.2), (13, 40, 2.0), (40, 13, 1.9), (7, 7, 1.0)] {
            let image = test_image(h, w);
            let kernel = GaussianKernel::new(sigma).expect("valid sigma");
            let taps: Vec<f64> = kernel.taps().iter().map(|&t| f64::from(t)).collect();
            let expected = reference(&image, &taps);
            let mut out = Array2::zeros((h, w));
            let mut scratch = FilterScratch::default();
            gaussian_blur_into(&kernel, image.view(), out.view_mut(), &mut scratch).expect("blur");
            for (a, b) in out.iter().zip(&expected) {
                assert!(
                    (f64::from(*a) - b).abs() < 1e-5,
                    "{h}x{w} σ={sigma}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn blur_is_the_same_on_any_thread_count() {
        let image = test_image(97, 61);
        let kernel = GaussianKernel::new(2.5).expect("valid sigma");
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            let mut out = Array2::zeros(image.dim());
            pool.install(|| {
                gaussian_blur_into(
                    &kernel,
                    image.view(),
                    out.view_mut(),
                    &mut FilterScratch::default(),
                )
            })
            .expect("blur");
            out
        };
        let one = run(1);
        assert_eq!(one, run(3));
        assert_eq!(one, run(8));
    }

    #[test]
    fn box_mean_matches_direct_sum() {
        for (h, w, r) in [(19, 26, 3), (9, 30, 4), (30, 9, 1)] {
            let image = test_image(h, w);
            let taps = vec![1.0 / (2 * r + 1) as f64; 2 * r + 1];
            let expected = reference(&image, &taps);
            let mut out = Array2::zeros((h, w));
            box_mean_into(
                r,
                image.view(),
                out.view_mut(),
                &mut FilterScratch::default(),
            )
            .expect("box");
            for (a, b) in out.iter().zip(&expected) {
                assert!(
                    (f64::from(*a) - b).abs() < 1e-5,
                    "{h}x{w} r={r}: {a} vs {b}"
                );
            }
        }
        let image = test_image(9, 9);
        let mut out = Array2::zeros((9, 9));
        let mut scratch = FilterScratch::default();
        let err = box_mean_into(usize::MAX, image.view(), out.view_mut(), &mut scratch)
            .expect_err("overflowing radius");
        assert!(err.to_string().contains("too many"), "{err}");
        assert!(box_mean_into(5, image.view(), out.view_mut(), &mut scratch).is_err());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let kernel = GaussianKernel::new(1.0).expect("valid sigma");
        let mut scratch = FilterScratch::default();
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e6] {
            assert!(GaussianKernel::new(bad).is_err(), "sigma {bad}");
        }
        let empty = Array2::<f32>::zeros((0, 5));
        let err = gaussian_blur_into(
            &kernel,
            empty.view(),
            Array2::zeros((0, 5)).view_mut(),
            &mut scratch,
        )
        .expect_err("empty");
        assert!(err.to_string().contains("empty"), "{err}");

        let mut nan = test_image(10, 10);
        nan[(3, 4)] = f32::NAN;
        let err = gaussian_blur_into(
            &kernel,
            nan.view(),
            Array2::zeros((10, 10)).view_mut(),
            &mut scratch,
        )
        .expect_err("nan");
        assert!(err.to_string().contains("row 3, column 4"), "{err}");

        let small = test_image(6, 20);
        let err = gaussian_blur_into(
            &kernel,
            small.view(),
            Array2::zeros((6, 20)).view_mut(),
            &mut scratch,
        )
        .expect_err("kernel of 7 taps on 6 rows");
        assert!(err.to_string().contains("spans 7 px"), "{err}");

        let image = test_image(10, 10);
        assert!(
            gaussian_blur_into(
                &kernel,
                image.view(),
                Array2::zeros((10, 11)).view_mut(),
                &mut scratch
            )
            .is_err()
        );
        let strided = image.slice(ndarray::s![.., ..;2]);
        assert!(
            gaussian_blur_into(
                &kernel,
                strided,
                Array2::zeros((10, 5)).view_mut(),
                &mut scratch
            )
            .expect_err("strided")
            .to_string()
            .contains("contiguous")
        );
    }
}
