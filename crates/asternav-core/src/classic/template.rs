//! Template matching against the PSF bank by phase correlation (paper §III, "TM").
//!
//! The frame is cut into square tiles. Each tile is phase-correlated ([`super::phase`])
//! with the same tile of every bank image, and the plane that matches best gives the
//! tile's depth. The bank tile at the same place is the right template because the bank
//! was taken with the emitter and camera the frame comes from: a wall at Z_i puts its
//! dots exactly where bank image i has them, with image i's blur. A wall at another depth
//! moves them (by the parallax f·b/Z, like stereo matching) and blurs them differently,
//! so both cues separate the planes. The search allows shifts up to
//! [`TemplateParams::max_shift_px`], enough for a little emitter drift but well below
//! the parallax between far-apart planes.
//!
//! **Sub-plane depth.** Blur diameter and parallax are both linear in inverse depth, so
//! the match score is a smooth function of u = 1/Z. The best plane and its two
//! neighbours fix a parabola in u whose vertex (kept between the neighbours) is the
//! tile's depth; the end planes keep their own depth.
//!
//! Template spectra are computed once per matcher. Per frame each tile costs one forward
//! FFT and one inverse FFT per *pair* of planes: the cross-power spectra of real images
//! are Hermitian, so two of them packed as R_a + i·R_b invert to r_a + i·r_b at once.

use ndarray::ArrayViewMut2;
use rayon::prelude::*;
use rustfft::num_complex::Complex32;

use super::dog::check_size;
use super::filter::{image_slice, output_slice};
use super::phase::{Part, PhaseCorrelator, Spectrum, accumulate_cross_power, peak_within};
use super::{BankView, Workspace};
use crate::error::{Error, Result};

/// Smallest tile side, pixels: below it a tile holds too few dots to tell planes apart.
pub const MIN_TILE_PX: usize = 8;

/// Tunables of the template matcher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TemplateParams {
    /// Side of the square tiles, pixels. The default 32 px holds about four dots of the
    /// default projector at 384×288 and divides the working resolutions.
    pub tile_px: usize,
    /// Largest shift searched each way, pixels (below `tile_px / 2`).
    pub max_shift_px: usize,
}

impl Default for TemplateParams {
    fn default() -> Self {
        Self {
            tile_px: 32,
            max_shift_px: 4,
        }
    }
}

/// The best match of one tile.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TileMatch {
    /// Top-left pixel `(row, column)` of the tile.
    pub origin_px: (usize, usize),
    /// Index of the best-matching plane.
    pub plane: usize,
    /// Depth after sub-plane interpolation, metres.
    pub depth_m: f32,
    /// Phase-correlation score of the best plane, −1..1.
    pub score: f32,
}

/// A template matcher prepared for one bank.
#[derive(Debug, Clone)]
pub struct TemplateMatcher {
    params: TemplateParams,
    size: (usize, usize),
    origins: Vec<(usize, usize)>,
    depths_m: Vec<f64>,
    /// Spectra of every tile of every plane, `[tile][plane]`.
    templates: Vec<Spectrum>,
    /// Plans and buffers that workspaces clone, one per thread.
    correlator: PhaseCorrelator,
}

impl TemplateMatcher {
    /// Tiles `bank`'s images and computes their spectra. Frames must have the bank's size.
    pub fn new(bank: &BankView<'_>, params: &TemplateParams) -> Result<Self> {
        let size = bank.size();
        let tile = params.tile_px;
        if tile < MIN_TILE_PX || tile > size.0.min(size.1) {
            return Err(Error::invalid(
                "tile_px",
                format!(
                    "must be {MIN_TILE_PX}..={} px for {}x{} frames, got {tile}",
                    size.0.min(size.1),
                    size.1,
                    size.0
                ),
            ));
        }
        if params.max_shift_px >= tile.div_ceil(2) {
            return Err(Error::invalid(
                "max_shift_px",
                format!(
                    "must be below half the tile ({tile} px), got {}",
                    params.max_shift_px
                ),
            ));
        }
        let starts = |n: usize| -> Vec<usize> {
            // Whole tiles from the top-left; a remainder gets one more tile flush with the
            // far edge, overlapping its neighbour.
            let mut starts: Vec<usize> = (0..n / tile).map(|i| i * tile).collect();
            if !n.is_multiple_of(tile) {
                starts.push(n - tile);
            }
            starts
        };
        let origins: Vec<(usize, usize)> = starts(size.0)
            .into_iter()
            .flat_map(|row| starts(size.1).into_iter().map(move |col| (row, col)))
            .collect();
        let planes = bank.depths_m().len();
        let mut templates = vec![Spectrum::zeros(tile * tile); origins.len() * planes];
        let plane_pixels: Vec<&[f32]> = (0..planes).map(|p| bank.image_pixels(p)).collect();
        let correlator = PhaseCorrelator::new(tile, tile)?;
        templates
            .par_chunks_mut(planes)
            .zip(&origins)
            .for_each_init(
                || correlator.clone(),
                |correlator, (spectra, &origin)| {
                    for (spectrum, pixels) in spectra.iter_mut().zip(&plane_pixels) {
                        correlator.fft.spectrum_of(pixels, size.1, origin, spectrum);
                    }
                },
            );
        Ok(Self {
            params: *params,
            size,
            origins,
            depths_m: bank.depths_m().to_vec(),
            templates,
            correlator,
        })
    }

    /// The best plane of every tile of a frame of the bank's size, in row-major tile
    /// order, into `ws` (see [`Workspace::tiles`]).
    pub fn match_tiles(
        &self,
        image: ndarray::ArrayView2<'_, f32>,
        ws: &mut Workspace,
    ) -> Result<()> {
        check_size(image.dim(), self.size)?;
        let src = image_slice("image", &image)?;
        self.match_unchecked(src, ws);
        Ok(())
    }

    pub(crate) fn match_unchecked(&self, src: &[f32], ws: &mut Workspace) {
        let tile = self.params.tile_px;
        let planes = self.depths_m.len();
        let threads = rayon::current_num_threads().clamp(1, self.origins.len());
        if ws.correlators.len() < threads || ws.correlators.iter().any(|c| c.size() != (tile, tile))
        {
            // Plans are made once per workspace and tile size.
            ws.correlators = vec![self.correlator.clone(); threads];
        }
        ws.tiles.resize(self.origins.len(), TileMatch::default());
        let per_thread = self.origins.len().div_ceil(threads);
        let arch = pulp::Arch::new();
        ws.tiles
            .par_chunks_mut(per_thread)
            .zip(self.origins.par_chunks(per_thread))
            .zip(self.templates.par_chunks(per_thread * planes))
            .zip(ws.correlators.par_iter_mut())
            .for_each(|(((tiles, origins), templates), correlator)| {
                arch.dispatch(TileRun {
                    matcher: self,
                    src,
                    tiles,
                    origins,
                    templates,
                    correlator,
                });
            });
    }

    #[inline(always)]
    fn match_tile(
        &self,
        src: &[f32],
        width: usize,
        origin: (usize, usize),
        spectra: &[Spectrum],
        correlator: &mut PhaseCorrelator,
    ) -> TileMatch {
        let tile = self.params.tile_px;
        let max_shift = (self.params.max_shift_px, self.params.max_shift_px);
        let PhaseCorrelator {
            fft,
            spectrum,
            surface,
            result,
            scores,
            ..
        } = correlator;
        fft.spectrum_of(src, width, origin, spectrum);
        scores.clear();
        let normalised = |peak: f32, weight: f32| if weight > 0.0 { peak / weight } else { 0.0 };
        for pair in spectra.chunks(2) {
            surface.fill(Complex32::new(0.0, 0.0));
            let mut weights = [0.0; 2];
            for ((weight, part), template) in weights
                .iter_mut()
                .zip([Part::Real, Part::Imaginary])
                .zip(pair)
            {
                *weight = accumulate_cross_power(spectrum, template, part, surface);
            }
            fft.inverse_near_origin(surface, max_shift.0, result);
            let (_, peak) = peak_within(tile, max_shift, |i| result[i].re);
            scores.push(normalised(peak, weights[0]));
            if pair.len() == 2 {
                let (_, peak) = peak_within(tile, max_shift, |i| result[i].im);
                scores.push(normalised(peak, weights[1]));
            }
        }
        let (plane, &score) = scores
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap_or((0, &0.0));
        TileMatch {
            origin_px: origin,
            plane,
            depth_m: sub_plane_depth_m(&self.depths_m, scores, plane) as f32,
            score,
        }
    }

    /// Per-pixel depth and confidence (the best tile score, clamped to 0..1) from the
    /// last [`TemplateMatcher::match_tiles`] in `ws`: each pixel takes its tile's values.
    pub(crate) fn paint(
        &self,
        ws: &Workspace,
        mut depth_m: ArrayViewMut2<'_, f32>,
        mut confidence: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let tile = self.params.tile_px;
        let depth = output_slice(&mut depth_m, self.size)?;
        let confidence = output_slice(&mut confidence, self.size)?;
        let width = self.size.1;
        for m in &ws.tiles {
            let (row, col) = m.origin_px;
            for y in row..row + tile {
                let span = y * width + col..y * width + col + tile;
                depth[span.clone()].fill(m.depth_m);
                confidence[span].fill(m.score.clamp(0.0, 1.0));
            }
        }
        Ok(())
    }

    /// Matches a frame of the bank's size and writes per-pixel depth and confidence.
    pub fn estimate_into(
        &self,
        image: ndarray::ArrayView2<'_, f32>,
        depth_m: ArrayViewMut2<'_, f32>,
        confidence: ArrayViewMut2<'_, f32>,
        ws: &mut Workspace,
    ) -> Result<()> {
        self.match_tiles(image, ws)?;
        self.paint(ws, depth_m, confidence)
    }
}

/// A run of tiles on one thread, as a [`pulp::WithSimd`] operation, so that the
/// cross-power spectra, transposes and peak searches are compiled for the CPU's widest
/// vectors (the FFTs themselves dispatch inside rustfft).
struct TileRun<'a> {
    matcher: &'a TemplateMatcher,
    src: &'a [f32],
    tiles: &'a mut [TileMatch],
    origins: &'a [(usize, usize)],
    templates: &'a [Spectrum],
    correlator: &'a mut PhaseCorrelator,
}

impl pulp::WithSimd for TileRun<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let planes = self.matcher.depths_m.len();
        let width = self.matcher.size.1;
        for ((out, &origin), spectra) in self
            .tiles
            .iter_mut()
            .zip(self.origins)
            .zip(self.templates.chunks_exact(planes))
        {
            *out = self
                .matcher
                .match_tile(self.src, width, origin, spectra, self.correlator);
        }
    }
}

/// The depth at the vertex of the parabola through the best plane's score and its
/// neighbours', in inverse depth, kept between the neighbours.
fn sub_plane_depth_m(depths_m: &[f64], scores: &[f32], best: usize) -> f64 {
    if best == 0 || best + 1 >= depths_m.len() {
        return depths_m[best];
    }
    let u = [
        1.0 / depths_m[best - 1],
        1.0 / depths_m[best],
        1.0 / depths_m[best + 1],
    ];
    let c = [
        f64::from(scores[best - 1]),
        f64::from(scores[best]),
        f64::from(scores[best + 1]),
    ];
    let numerator = (u[1] - u[0]).powi(2) * (c[1] - c[2]) - (u[1] - u[2]).powi(2) * (c[1] - c[0]);
    let denominator = (u[1] - u[0]) * (c[1] - c[2]) - (u[1] - u[2]) * (c[1] - c[0]);
    if denominator.abs() < f64::EPSILON {
        return depths_m[best];
    }
    let vertex = u[1] - 0.5 * numerator / denominator;
    // u falls with depth: u[0] is the largest.
    1.0 / vertex.clamp(u[2], u[0])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sub_plane_vertex_of_a_known_parabola() {
        // Scores c(u) = 1 − (u − 1/1.1)² sampled at 1/1.0, 1/1.25, 1/1.5: the vertex is at
        // exactly 1.1 m.
        let depths = [0.75, 1.0, 1.25, 1.5];
        let score = |z: f64| (1.0 - (1.0 / z - 1.0 / 1.1).powi(2)) as f32;
        let scores: Vec<f32> = depths.iter().map(|&z| score(z)).collect();
        let z = sub_plane_depth_m(&depths, &scores, 1);
        assert!((z - 1.1).abs() < 1e-4, "{z}");
        // The end planes keep their depth; a flat triple keeps the plane.
        assert_eq!(sub_plane_depth_m(&depths, &scores, 0), 0.75);
        assert_eq!(sub_plane_depth_m(&depths, &[0.5; 4], 2), 1.25);
    }
}
