//! The synthetic training-data generator (paper §II-A, Eq. 3 and 4; issue 3).
//!
//! This module owns turning a [`PsfBank`] into training pairs (image, depth, valid mask):
//! random polygonal depth maps, compositing bank crops inside their masks, reference
//! images, noise and the domain randomisations, all deterministic per sample and parallel
//! per batch. The Python bindings, the CLI and dataset shards live elsewhere.
//!
//! # One sample
//! 1. **Layers.** A background layer M_0 and 0..N polygons, each with a depth (a bank
//!    plane, or with [`SynthConfig::continuous_depth_prob`] a depth between two adjacent
//!    planes), a reflectivity α, a crop offset and flips. The background may be "far / no
//!    return" ([`FAR_DEPTH_M`], no dots, `valid` false), or take any plane, including one
//!    nearer than the polygons (the paper's gap case: M_0 is the complement of the
//!    polygons whatever their depths). Polygons are composited nearest first; equal depths
//!    go by draw order.
//! 2. **Image (Eq. 3).** A layer's value is `α · laser_gain · crop(I_i)` (or the
//!    interpolation `(1 − t)·crop(I_i) + t·crop(I_i+1)`), with dots removed by dropout.
//!    Layers are composited front to back with their (optionally box-softened) masks a_k:
//!    `acc += T · a_k · L_k`, `T *= 1 − a_k`, the background last with a = 1. This is
//!    occlusion-aware layered compositing (FACTS.md): each layer's own mask is blurred and
//!    the transmittance T normalises, so the weights at a pixel sum to one. With hard edges
//!    it is exactly "the nearest polygon wins". Then the expected image is
//!    `(acc + w_ref · I_ref) · exposure_gain · (1 − v·r²)`.
//! 3. **Noise.** Shot and read noise and quantisation of the bank's camera
//!    ([`Sensor::expose`]; [`Camera::default`] for a bank without a spec), hot pixels, then
//!    Gaussian noise; finally values are clipped to what a frame can hold,
//!    `[Sensor::linear_from_dn(0), 1]`. That is the documented conversion of raw frames, so
//!    the image is what the onboard camera delivers.
//! 4. **Ground truth (Eq. 4).** Depth from the *hard* masks (nearest polygon wins), metres;
//!    [`FAR_DEPTH_M`] with `valid == false` where the background is far.
//!
//! # Emitter pose and dot pattern
//! A bank holds images of one pattern from one emitter pose, and re-rendering a bank per
//! sample is far too slow. What stands in for a new pose and pattern per sample: every
//! layer takes its own random crop offset (wrapping around the bank image, so the dot grid
//! under a polygon is shifted arbitrarily and dot position says nothing about depth),
//! random mirror flips (valid for mirror-symmetric apertures such as Levin's; checked when
//! the bank records its aperture), and per-dot dropout. Each is a switch in
//! [`SynthConfig`]. A wrapped crop has a seam where the bank image's edges meet.
//!
//! # Determinism
//! Sample `k` of seed `s` is a pure function of (s, k, config, bank, reference folder):
//! each stage (scene, reference, dropout, noise) has its own ChaCha8 generator keyed by
//! (s, stage) on stream k; the noise stage, which draws several numbers per pixel, runs a
//! Xoshiro256++ seeded from its ChaCha8 stream, because ChaCha8 would cost more than the
//! noise itself. Batches split samples over rayon threads, but no sample reads
//! another's state, so any batch boundary and thread count gives bit-identical samples.
//! Because the stages are separate, switching off noise or dropout leaves the scene as it
//! was.

mod config;
mod dots;
mod geometry;
mod reference;
#[cfg(test)]
mod tests;

use std::sync::Arc;

use ndarray::Array4;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::Serialize;

pub use config::{MAX_POLYGONS, MAX_VERTICES, ReferenceSource, SynthConfig};
pub use geometry::{PixelRect, point_in_polygon};

use crate::bank::PsfBank;
use crate::error::{Error, Result};
use crate::optics::{Camera, Sensor};
use dots::DotLabels;
use geometry::{bounding_rect, box_blur, random_polygon, rasterise};
use reference::References;

/// Ground-truth depth of "far / no return" pixels, metres (`valid` is false there).
pub const FAR_DEPTH_M: f32 = 0.0;

/// Hot pixels read a value uniform in `[HOT_PIXEL_MIN, 1]`.
const HOT_PIXEL_MIN: f32 = 0.25;

/// RNG stages; each has its own key so that switching one stage off leaves the others.
const STAGE_SCENE: u64 = 1;
const STAGE_REFERENCE: u64 = 2;
const STAGE_DROPOUT: u64 = 3;
const STAGE_NOISE: u64 = 4;

/// The generator for stage `stage` of sample `index` of `seed`: the key holds (seed, stage)
/// and the ChaCha stream is the sample index, so (seed, stage, index) ↦ stream is
/// injective.
fn stage_rng(seed: u64, index: u64, stage: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&stage.to_le_bytes());
    key[16..].copy_from_slice(b"asternav-synth-1");
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(index);
    rng
}

/// One layer of a sample: the background or a polygon.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct LayerRecord {
    /// "Far / no return": no dots, depth [`FAR_DEPTH_M`] (background only).
    pub far: bool,
    /// Bank plane index (the nearer of the two when interpolated).
    pub plane: usize,
    /// Interpolation weight t of plane `plane + 1`, 0..1; 0 = exactly plane `plane`.
    pub blend_t: f32,
    /// Depth, metres ([`FAR_DEPTH_M`] when far).
    pub depth_m: f32,
    /// Reflectivity α (the laser gain multiplies it on top).
    pub alpha: f32,
    /// Crop offset `[row, column]` into the bank image, pixels.
    pub crop_offset_px: [usize; 2],
    /// Mirror the crop left-right.
    pub flip_x: bool,
    /// Mirror the crop top-bottom.
    pub flip_y: bool,
    /// Position among the polygons as drawn (0 for the background).
    pub draw_index: usize,
    /// First vertex in [`SampleRecord::vertices_px`] (polygons only).
    pub vertex_start: usize,
    /// Number of vertices (0 for the background).
    pub vertex_count: usize,
}

impl LayerRecord {
    /// The bank pixel `(row, column)` that output pixel `(row, col)` of this layer shows:
    /// shifted by the crop offset modulo the bank size, then mirrored.
    pub fn bank_pixel(
        &self,
        row: usize,
        col: usize,
        bank_height: usize,
        bank_width: usize,
    ) -> (usize, usize) {
        let r = (row + self.crop_offset_px[0]) % bank_height;
        let c = (col + self.crop_offset_px[1]) % bank_width;
        (
            if self.flip_y { bank_height - 1 - r } else { r },
            if self.flip_x { bank_width - 1 - c } else { c },
        )
    }
}

/// Everything drawn for one sample, so that it can be inspected and checked.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct SampleRecord {
    /// The seed.
    pub seed: u64,
    /// The sample index.
    pub index: u64,
    /// Reference weight w_ref.
    pub w_ref: f32,
    /// Laser-power factor on the dot terms.
    pub laser_gain: f32,
    /// Exposure factor on the whole expected image.
    pub exposure_gain: f32,
    /// Gaussian noise σ, linear units.
    pub gaussian_sigma: f32,
    /// Vignetting strength v.
    pub vignetting: f32,
    /// Box radius of the soft edges, pixels (0 = hard).
    pub soft_edge_px: usize,
    /// Hot pixels set.
    pub hot_pixels: usize,
    /// The background layer M_0.
    pub background: LayerRecord,
    /// The polygons in compositing order, nearest first.
    pub polygons: Vec<LayerRecord>,
    /// All polygon vertices `[x, y]` (column, row), pixels; see
    /// [`SampleRecord::vertices_of`].
    pub vertices_px: Vec<[f64; 2]>,
}

impl SampleRecord {
    /// The vertices of `layer`.
    pub fn vertices_of(&self, layer: &LayerRecord) -> &[[f64; 2]] {
        &self.vertices_px[layer.vertex_start..layer.vertex_start + layer.vertex_count]
    }
}

/// Per-thread working memory, sized once for a generator so that generation does not
/// allocate.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    size: (usize, usize),
    mask: Vec<f32>,
    tmp: Vec<f32>,
    acc: Vec<f32>,
    trans: Vec<f32>,
    reference: Vec<f32>,
    lattice: Vec<f32>,
    crossings: Vec<f64>,
    col_map: Vec<u32>,
    keep: [Vec<f32>; 2],
}

impl Scratch {
    /// The reference image I_ref of the last sample (before w_ref), row-major.
    pub fn reference(&self) -> &[f32] {
        &self.reference
    }
}

/// Caller-owned outputs of [`Generator::generate_batch`], reused from batch to batch.
#[derive(Debug, Clone)]
pub struct BatchBuffers {
    /// Images `[N, 1, H, W]`, linear sensor units.
    pub image: Array4<f32>,
    /// Ground-truth depth `[N, 1, H, W]`, metres; [`FAR_DEPTH_M`] where not valid.
    pub depth: Array4<f32>,
    /// True where the depth is a real return `[N, 1, H, W]`.
    pub valid: Array4<bool>,
    /// What was drawn for each sample.
    pub records: Vec<SampleRecord>,
    scratch: Vec<Scratch>,
}

impl BatchBuffers {
    /// Buffers for `count` samples of `height × width`.
    pub fn new(count: usize, height: usize, width: usize) -> Self {
        Self {
            image: Array4::zeros((count, 1, height, width)),
            depth: Array4::zeros((count, 1, height, width)),
            valid: Array4::from_elem((count, 1, height, width), false),
            records: vec![SampleRecord::default(); count],
            scratch: Vec::new(),
        }
    }

    /// Number of samples the buffers hold.
    pub fn count(&self) -> usize {
        self.image.dim().0
    }
}

/// Borrowed output slots of one batch (see [`Generator::generate_into`]).
struct SampleOutputs<'a> {
    image: &'a mut [f32],
    depth: &'a mut [f32],
    valid: &'a mut [bool],
    records: &'a mut [SampleRecord],
}

/// A generator prepared for one bank and config: references loaded, dot labels built.
#[derive(Debug, Clone)]
pub struct Generator {
    bank: Arc<PsfBank>,
    config: SynthConfig,
    /// Output size.
    height: usize,
    width: usize,
    bank_height: usize,
    bank_width: usize,
    /// The bank planes, contiguous `[plane][row][column]`.
    planes: Vec<f32>,
    depths_m: Vec<f32>,
    sensor: Sensor,
    references: References,
    dots: Option<DotLabels>,
    /// r² per output pixel for vignetting (1 at the corners).
    radius_sq: Vec<f32>,
    /// Lowest linear value a frame can hold (raw value 0).
    floor_linear: f32,
}

impl Generator {
    /// Validates `config` against `bank` and prepares everything that does not change
    /// from sample to sample.
    pub fn new(bank: impl Into<Arc<PsfBank>>, config: &SynthConfig) -> Result<Self> {
        let bank = bank.into();
        config.validate()?;
        let (plane_count, bank_height, bank_width) = bank.images.dim();
        let width = config.width_px.map_or(bank_width, |w| w as usize);
        let height = config.height_px.map_or(bank_height, |h| h as usize);
        if width > bank_width || height > bank_height {
            return Err(Error::invalid(
                "width_px",
                format!(
                    "output {width}x{height} is larger than the bank's {bank_width}x{bank_height}"
                ),
            ));
        }
        if config.continuous_depth_prob > 0.0 && plane_count < 2 {
            return Err(Error::invalid(
                "continuous_depth_prob",
                "interpolating between planes needs a bank with at least 2 planes",
            ));
        }
        let spec = bank.manifest.spec.as_ref();
        if config.random_flips
            && let Some(spec) = spec
        {
            let grid = spec.aperture.transmission_grid();
            let mirrored_x = grid.slice(ndarray::s![.., ..;-1]);
            let mirrored_y = grid.slice(ndarray::s![..;-1, ..]);
            if grid != mirrored_x || grid != mirrored_y {
                return Err(Error::invalid(
                    "random_flips",
                    format!(
                        "the bank's aperture {:?} is not mirror-symmetric, so a mirrored crop \
                         would show a mirrored PSF; switch random_flips off",
                        spec.aperture.name
                    ),
                ));
            }
        }
        let sensor = spec.map_or_else(|| Camera::default().sensor, |s| s.camera.sensor);
        let references = References::prepare(&config.reference, height, width)?;
        let dots = (config.dot_dropout_prob > 0.0).then(|| DotLabels::build(&bank));
        let (cx, cy) = ((width as f32 - 1.0) / 2.0, (height as f32 - 1.0) / 2.0);
        let radius_sq = (0..height * width)
            .map(|p| {
                let (y, x) = ((p / width) as f32, (p % width) as f32);
                let u = if cx > 0.0 { (x - cx) / cx } else { 0.0 };
                let v = if cy > 0.0 { (y - cy) / cy } else { 0.0 };
                (u * u + v * v) / 2.0
            })
            .collect();
        Ok(Self {
            planes: bank.images.iter().copied().collect(),
            depths_m: bank.depths_m().iter().map(|&z| z as f32).collect(),
            bank_height,
            bank_width,
            height,
            width,
            sensor,
            references,
            dots,
            radius_sq,
            floor_linear: sensor.linear_from_dn(0.0) as f32,
            config: config.clone(),
            bank,
        })
    }

    /// The config.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The bank.
    pub fn bank(&self) -> &PsfBank {
        &self.bank
    }

    /// SHA-256 (hex) of the reference images read from a folder, as prepared (resized to
    /// the output size); `None` for the built-in sources. Record it beside the config,
    /// since a sample depends on the folder's content too.
    pub fn reference_sha256(&self) -> Option<String> {
        self.references.content_sha256()
    }

    /// Output `(height, width)`, pixels.
    pub fn size_px(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    /// Working memory for [`Generator::generate_sample`].
    pub fn new_scratch(&self) -> Scratch {
        let pixels = self.height * self.width;
        let max_dots = self
            .dots
            .as_ref()
            .and_then(|d| d.dot_counts.iter().copied().max())
            .unwrap_or(0);
        Scratch {
            size: (self.height, self.width),
            mask: vec![0.0; pixels],
            tmp: vec![0.0; pixels],
            acc: vec![0.0; pixels],
            trans: vec![0.0; pixels],
            reference: vec![0.0; pixels],
            lattice: Vec::with_capacity(References::lattice_len(self.height, self.width)),
            crossings: Vec::with_capacity(MAX_VERTICES as usize),
            col_map: vec![0; self.width],
            keep: [
                Vec::with_capacity(max_dots + 1),
                Vec::with_capacity(max_dots + 1),
            ],
        }
    }

    /// Buffers for a batch of `count` samples of this generator's size.
    pub fn new_buffers(&self, count: usize) -> BatchBuffers {
        BatchBuffers::new(count, self.height, self.width)
    }

    /// Generates samples `start .. start + count` of `seed` into `out` (count =
    /// `out.count()`), in parallel on the current rayon pool. Sample `start + i` is the
    /// same whatever the batch and the thread count.
    pub fn generate_batch(&self, seed: u64, start: u64, out: &mut BatchBuffers) -> Result<()> {
        let count = out.count();
        let shape = (count, 1, self.height, self.width);
        for (name, dim) in [
            ("image", out.image.dim()),
            ("depth", out.depth.dim()),
            ("valid", out.valid.dim()),
        ] {
            if dim != shape {
                return Err(Error::invalid(
                    name,
                    format!("batch buffer has shape {dim:?}, expected {shape:?}"),
                ));
            }
        }
        if out.records.len() != count {
            out.records.resize_with(count, SampleRecord::default);
        }
        let contiguous = "batch buffers must be in standard (C) layout";
        let image = out
            .image
            .as_slice_mut()
            .ok_or_else(|| Error::invalid("image", contiguous))?;
        let depth = out
            .depth
            .as_slice_mut()
            .ok_or_else(|| Error::invalid("depth", contiguous))?;
        let valid = out
            .valid
            .as_slice_mut()
            .ok_or_else(|| Error::invalid("valid", contiguous))?;
        self.generate_into(
            seed,
            start,
            image,
            depth,
            valid,
            &mut out.records,
            &mut out.scratch,
        )
    }

    /// [`Generator::generate_batch`] into caller-owned memory (e.g. NumPy arrays):
    /// `records.len()` samples, each `height × width` of `image`, `depth` and `valid`
    /// (row-major, `[N, 1, H, W]` order). `scratch` is per-thread working memory, grown
    /// here only when it holds fewer than the pool's threads.
    #[allow(clippy::too_many_arguments)]
    pub fn generate_into(
        &self,
        seed: u64,
        start: u64,
        image: &mut [f32],
        depth: &mut [f32],
        valid: &mut [bool],
        records: &mut [SampleRecord],
        scratch: &mut Vec<Scratch>,
    ) -> Result<()> {
        start.checked_add(records.len() as u64).ok_or_else(|| {
            Error::invalid(
                "start",
                format!("start {start} + count {} overflows", records.len()),
            )
        })?;
        let mut outputs = SampleOutputs {
            image,
            depth,
            valid,
            records,
        };
        self.generate_selected(seed, |i| start + i as u64, &mut outputs, scratch)
    }

    /// As [`Generator::generate_into`], for the samples `indices` (in that order, any
    /// order and repeats allowed); `records.len()` must equal `indices.len()`. Batched
    /// random access, e.g. for a shuffling data loader.
    #[allow(clippy::too_many_arguments)]
    pub fn generate_indices_into(
        &self,
        seed: u64,
        indices: &[u64],
        image: &mut [f32],
        depth: &mut [f32],
        valid: &mut [bool],
        records: &mut [SampleRecord],
        scratch: &mut Vec<Scratch>,
    ) -> Result<()> {
        if indices.len() != records.len() {
            return Err(Error::invalid(
                "indices",
                format!(
                    "{} indices for {} sample records",
                    indices.len(),
                    records.len()
                ),
            ));
        }
        let mut outputs = SampleOutputs {
            image,
            depth,
            valid,
            records,
        };
        self.generate_selected(seed, |i| indices[i], &mut outputs, scratch)
    }

    /// Generates sample `index_of(i)` into slot `i` of `out`, for every slot, in parallel.
    fn generate_selected(
        &self,
        seed: u64,
        index_of: impl Fn(usize) -> u64 + Sync,
        out: &mut SampleOutputs<'_>,
        scratch: &mut Vec<Scratch>,
    ) -> Result<()> {
        let count = out.records.len();
        let pixels = self.height * self.width;
        for (name, len) in [
            ("image", out.image.len()),
            ("depth", out.depth.len()),
            ("valid", out.valid.len()),
        ] {
            if len != count * pixels {
                return Err(Error::invalid(
                    name,
                    format!(
                        "buffer holds {len} values, expected {count} x {} x {}",
                        self.height, self.width
                    ),
                ));
            }
        }
        if count == 0 {
            return Ok(());
        }
        let threads = rayon::current_num_threads().clamp(1, count);
        let size = (self.height, self.width);
        if scratch.len() < threads || scratch.iter().any(|s| s.size != size) {
            *scratch = (0..threads).map(|_| self.new_scratch()).collect();
        }
        // Contiguous chunks, one per thread, each with its own scratch: no locking and no
        // allocation, and samples cost about the same, so the split stays balanced.
        let per_chunk = count.div_ceil(threads);
        out.image
            .par_chunks_mut(per_chunk * pixels)
            .zip(out.depth.par_chunks_mut(per_chunk * pixels))
            .zip(out.valid.par_chunks_mut(per_chunk * pixels))
            .zip(out.records.par_chunks_mut(per_chunk))
            .zip(scratch.par_iter_mut())
            .enumerate()
            .for_each(|(chunk, ((((image, depth), valid), records), scratch))| {
                for (i, record) in records.iter_mut().enumerate() {
                    let span = i * pixels..(i + 1) * pixels;
                    self.generate_sample(
                        seed,
                        index_of(chunk * per_chunk + i),
                        scratch,
                        &mut image[span.clone()],
                        &mut depth[span.clone()],
                        &mut valid[span],
                        record,
                    );
                }
            });
        Ok(())
    }

    /// Generates sample `index` of `seed` into `image`, `depth` and `valid` (each
    /// `height × width`, row-major) and describes it in `record`.
    ///
    /// # Panics
    /// When a slice is not `height × width` long or `scratch` is not from this generator's
    /// [`Generator::new_scratch`].
    #[allow(clippy::too_many_arguments)]
    pub fn generate_sample(
        &self,
        seed: u64,
        index: u64,
        scratch: &mut Scratch,
        image: &mut [f32],
        depth: &mut [f32],
        valid: &mut [bool],
        record: &mut SampleRecord,
    ) {
        // `render_record` checks the slice and scratch sizes.
        let mut scene = stage_rng(seed, index, STAGE_SCENE);
        self.draw_scene(&mut scene, seed, index, record);
        self.render_record(record, scratch, image, depth, valid);
    }

    /// Renders the scene `record` describes (e.g. one drawn by
    /// [`Generator::generate_sample`], or placed by hand) with the reference, dropout and
    /// noise of sample `record.index` of `record.seed`. Polygons are sorted nearest first.
    ///
    /// # Panics
    /// As [`Generator::generate_sample`]; also when a layer names a plane the bank lacks.
    pub fn render_record(
        &self,
        record: &mut SampleRecord,
        scratch: &mut Scratch,
        image: &mut [f32],
        depth: &mut [f32],
        valid: &mut [bool],
    ) {
        let pixels = self.height * self.width;
        assert!(
            image.len() == pixels && depth.len() == pixels && valid.len() == pixels,
            "sample slices must hold {pixels} pixels"
        );
        assert_eq!(
            scratch.size,
            (self.height, self.width),
            "scratch of another size"
        );
        let (seed, index) = (record.seed, record.index);
        sort_front_to_back(&mut record.polygons);
        self.render_reference_into(seed, index, scratch);

        let mut dropout = stage_rng(seed, index, STAGE_DROPOUT);
        scratch.acc.fill(0.0);
        scratch.trans.fill(1.0);
        // Negative depth marks pixels no polygon has claimed yet.
        depth.fill(-1.0);
        valid.fill(false);
        let (height, width) = (self.height, self.width);
        let soft = record.soft_edge_px;
        for layer in &record.polygons {
            let vertices = record.vertices_of(layer);
            let rect = bounding_rect(vertices, height, width);
            if rect.is_empty() {
                continue;
            }
            let grown = rect.grown(soft, height, width);
            for y in grown.y0..grown.y1 {
                scratch.mask[y * width + grown.x0..y * width + grown.x1].fill(0.0);
            }
            rasterise(
                vertices,
                rect,
                width,
                &mut scratch.mask,
                &mut scratch.crossings,
            );
            // Ground truth from the hard mask: the first (nearest) layer to claim a pixel.
            for y in rect.y0..rect.y1 {
                for p in y * width + rect.x0..y * width + rect.x1 {
                    if scratch.mask[p] == 1.0 && depth[p] < 0.0 {
                        depth[p] = layer.depth_m;
                        valid[p] = true;
                    }
                }
            }
            box_blur(
                &mut scratch.mask,
                &mut scratch.tmp,
                grown,
                height,
                width,
                soft,
            );
            self.composite(layer, record.laser_gain, grown, true, scratch, &mut dropout);
        }
        let background = record.background;
        if !background.far {
            let all = PixelRect {
                y0: 0,
                y1: height,
                x0: 0,
                x1: width,
            };
            self.composite(
                &background,
                record.laser_gain,
                all,
                false,
                scratch,
                &mut dropout,
            );
        }
        for (d, v) in depth.iter_mut().zip(valid.iter_mut()) {
            if *d < 0.0 {
                *d = background.depth_m;
                *v = !background.far;
            }
        }

        let (w_ref, exposure, vignetting) = (record.w_ref, record.exposure_gain, record.vignetting);
        for (p, value) in image.iter_mut().enumerate() {
            let shade = 1.0 - vignetting * self.radius_sq[p];
            *value = (scratch.acc[p] + w_ref * scratch.reference[p]) * exposure * shade;
        }

        let mut noise = Xoshiro256PlusPlus::from_rng(&mut stage_rng(seed, index, STAGE_NOISE));
        if self.config.sensor_noise {
            self.sensor.expose(image, &mut noise);
        }
        record.hot_pixels = 0;
        if self.config.hot_pixel_rate > 0.0 {
            let mean = self.config.hot_pixel_rate * pixels as f64;
            let count = Poisson::new(mean).map_or(0.0, |p| p.sample(&mut noise)) as usize;
            for _ in 0..count {
                let p = noise.random_range(0..pixels);
                image[p] = noise.random_range(HOT_PIXEL_MIN..=1.0);
            }
            record.hot_pixels = count;
        }
        let sigma = record.gaussian_sigma;
        let floor = self.floor_linear;
        if sigma > 0.0 {
            for value in image.iter_mut() {
                let n: f32 = StandardNormal.sample(&mut noise);
                *value = (*value + sigma * n).clamp(floor, 1.0);
            }
        } else {
            for value in image.iter_mut() {
                *value = value.clamp(floor, 1.0);
            }
        }
    }

    /// Writes the reference image I_ref (before w_ref) that sample `index` of `seed` uses
    /// into `scratch` (see [`Scratch::reference`]).
    pub fn render_reference_into(&self, seed: u64, index: u64, scratch: &mut Scratch) {
        if self.config.w_ref[1] <= 0.0 {
            scratch.reference.fill(0.0);
            return;
        }
        let mut rng = stage_rng(seed, index, STAGE_REFERENCE);
        self.references.render(
            &mut rng,
            &mut scratch.lattice,
            &mut scratch.reference,
            self.height,
            self.width,
        );
    }

    /// Draws everything about a sample except its noise, reference and dropout.
    fn draw_scene(&self, rng: &mut ChaCha8Rng, seed: u64, index: u64, record: &mut SampleRecord) {
        let config = &self.config;
        record.seed = seed;
        record.index = index;
        record.w_ref = uniform(rng, config.w_ref) as f32;
        record.laser_gain = log_uniform(rng, config.laser_gain) as f32;
        record.exposure_gain = log_uniform(rng, config.exposure_gain) as f32;
        record.gaussian_sigma = uniform(rng, config.gaussian_sigma) as f32;
        record.vignetting = uniform(rng, config.vignetting) as f32;
        record.soft_edge_px = uniform(rng, config.soft_edge_px).round() as usize;
        let far = rng.random_bool(config.background_far_prob);
        record.background = self.draw_layer(rng, far);
        record.polygons.clear();
        record.vertices_px.clear();
        let [lo, hi] = config.polygon_count;
        let count = rng.random_range(lo..=hi) as usize;
        let (height, width) = (self.height as f64, self.width as f64);
        for draw_index in 0..count {
            let [vlo, vhi] = config.vertex_count;
            let vertex_count = rng.random_range(vlo..=vhi);
            let radius_px = uniform(rng, config.polygon_size_frac) * height / 2.0;
            let centre = (rng.random_range(0.0..width), rng.random_range(0.0..height));
            let concave = rng.random_bool(config.concave_prob);
            let vertex_start = record.vertices_px.len();
            random_polygon(
                rng,
                centre,
                radius_px,
                vertex_count,
                concave,
                config.concave_min_radius_frac,
                &mut record.vertices_px,
            );
            let mut layer = self.draw_layer(rng, false);
            layer.draw_index = draw_index;
            layer.vertex_start = vertex_start;
            layer.vertex_count = vertex_count as usize;
            record.polygons.push(layer);
        }
        sort_front_to_back(&mut record.polygons);
    }

    fn draw_layer(&self, rng: &mut ChaCha8Rng, far: bool) -> LayerRecord {
        let config = &self.config;
        let depths = &self.depths_m;
        let n = depths.len();
        let continuous = rng.random_bool(config.continuous_depth_prob);
        let (plane, blend_t, depth_m) = if continuous {
            let (near, distant) = (f64::from(depths[0]), f64::from(depths[n - 1]));
            let z = rng.random_range(near..=distant);
            let plane = depths
                .partition_point(|&d| f64::from(d) <= z)
                .saturating_sub(1)
                .min(n - 2);
            let (z0, z1) = (f64::from(depths[plane]), f64::from(depths[plane + 1]));
            (
                plane,
                ((z - z0) / (z1 - z0)).clamp(0.0, 1.0) as f32,
                z as f32,
            )
        } else {
            let plane = rng.random_range(0..n);
            (plane, 0.0, depths[plane])
        };
        let alpha = if config.alpha_log_uniform {
            log_uniform(rng, config.alpha)
        } else {
            uniform(rng, config.alpha)
        } as f32;
        let crop_offset_px = if config.random_crop {
            [
                rng.random_range(0..self.bank_height),
                rng.random_range(0..self.bank_width),
            ]
        } else {
            [0, 0]
        };
        let (flip_x, flip_y) = if config.random_flips {
            (rng.random_bool(0.5), rng.random_bool(0.5))
        } else {
            (false, false)
        };
        LayerRecord {
            far,
            plane,
            blend_t,
            depth_m: if far { FAR_DEPTH_M } else { depth_m },
            alpha,
            crop_offset_px,
            flip_x,
            flip_y,
            ..LayerRecord::default()
        }
    }

    /// Composites `layer` over `rect`: `acc += T·a·L`, `T *= 1 − a`, with a from the mask
    /// (or 1 when `use_mask` is false, for the background).
    fn composite(
        &self,
        layer: &LayerRecord,
        laser_gain: f32,
        rect: PixelRect,
        use_mask: bool,
        scratch: &mut Scratch,
        dropout: &mut ChaCha8Rng,
    ) {
        let (bank_h, bank_w) = (self.bank_height, self.bank_width);
        let plane_len = bank_h * bank_w;
        let interpolate = layer.blend_t > 0.0;
        let second = if interpolate {
            layer.plane + 1
        } else {
            layer.plane
        };
        let image_a = &self.planes[layer.plane * plane_len..(layer.plane + 1) * plane_len];
        let image_b = &self.planes[second * plane_len..(second + 1) * plane_len];
        let labels = self.dots.as_ref().map(|dots| {
            // One keep/drop draw per dot of each plane this layer shows; the extra last
            // entry is "no dot", always kept.
            for (slot, plane) in [layer.plane, second].into_iter().enumerate() {
                let keep = &mut scratch.keep[slot];
                keep.clear();
                for _ in 0..dots.dot_counts[plane] {
                    let dropped = dropout.random_bool(self.config.dot_dropout_prob);
                    keep.push(if dropped { 0.0 } else { 1.0 });
                }
                keep.push(1.0);
            }
            (&dots.labels[layer.plane], &dots.labels[second])
        });
        for x in rect.x0..rect.x1 {
            let c = (x + layer.crop_offset_px[1]) % bank_w;
            scratch.col_map[x] = if layer.flip_x { bank_w - 1 - c } else { c } as u32;
        }
        let gain = layer.alpha * laser_gain;
        let t = layer.blend_t;
        let width = self.width;
        for y in rect.y0..rect.y1 {
            let r = (y + layer.crop_offset_px[0]) % bank_h;
            let by = if layer.flip_y { bank_h - 1 - r } else { r };
            let row_a = &image_a[by * bank_w..(by + 1) * bank_w];
            let row_b = &image_b[by * bank_w..(by + 1) * bank_w];
            for x in rect.x0..rect.x1 {
                let p = y * width + x;
                let a = if use_mask { scratch.mask[p] } else { 1.0 };
                // Nothing of this layer shows where it is masked out or fully occluded.
                if a == 0.0 || scratch.trans[p] == 0.0 {
                    continue;
                }
                let bx = scratch.col_map[x] as usize;
                let (mut va, mut vb) = (row_a[bx], row_b[bx]);
                if let Some((labels_a, labels_b)) = labels {
                    va *= scratch.keep[0][labels_a[by * bank_w + bx] as usize];
                    vb *= scratch.keep[1][labels_b[by * bank_w + bx] as usize];
                }
                let v = if interpolate {
                    (1.0 - t) * va + t * vb
                } else {
                    va
                };
                scratch.acc[p] += scratch.trans[p] * a * (gain * v);
                scratch.trans[p] *= 1.0 - a;
            }
        }
    }
}

/// Nearest first; equal depths by draw order (the key is total, so unstable is fine and
/// does not allocate).
fn sort_front_to_back(layers: &mut [LayerRecord]) {
    layers.sort_unstable_by(|a, b| {
        a.depth_m
            .total_cmp(&b.depth_m)
            .then(a.draw_index.cmp(&b.draw_index))
    });
}

/// Uniform in `[lo, hi]`; exactly `lo` when the range is one value.
fn uniform(rng: &mut impl Rng, [lo, hi]: [f64; 2]) -> f64 {
    if lo < hi {
        rng.random_range(lo..=hi)
    } else {
        lo
    }
}

/// Log-uniform in `[lo, hi]` (both > 0); exactly `lo` when the range is one value.
fn log_uniform(rng: &mut impl Rng, [lo, hi]: [f64; 2]) -> f64 {
    if lo < hi {
        rng.random_range(lo.ln()..=hi.ln()).exp().clamp(lo, hi)
    } else {
        lo
    }
}
