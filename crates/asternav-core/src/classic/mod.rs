//! The classical depth path (paper §III, issue 5): depth cues for robots too small for a
//! network.
//!
//! This module owns the image filters it needs ([`gaussian_blur_into`],
//! [`box_mean_into`]), the Difference-of-Gaussians detectors of blur circles
//! ([`DogDetector`] for foreground/background at a threshold depth Z_F, [`MultiScaleDog`]
//! for the nearest bank plane), template matching against the PSF bank by phase
//! correlation ([`TemplateMatcher`], [`PhaseCorrelator`]), and [`Segmenter`], which runs
//! any of them and turns the result into a foreground mask and a
//! [`DepthEstimate`](crate::depth::DepthEstimate), the output the network path shares.
//!
//! # Conventions
//! - Frames are linear-intensity `f32` images, row-major, at the bank's working
//!   resolution; the bank (its images and, when recorded, its optics) calibrates every
//!   detector, so a frame of another size is an error.
//! - Borders are reflect-101 (OpenCV's default), and Gaussian kernels have radius ⌈3σ⌉.
//! - Work runs on the current rayon pool; callers choose its size (the Python bindings
//!   build one per call from `threads=`). A [`Workspace`] holds every buffer, so a
//!   caller that keeps one does not allocate per frame.
//! - Bad input (empty, non-finite, wrong size, a kernel longer than the image, a bad σ)
//!   is an [`Error::InvalidParameter`] naming the argument, never a panic.

// ndarray views are borrowed handles that ndarray's own API passes by value.
#![allow(clippy::needless_pass_by_value)]

mod dog;
mod filter;
mod phase;
mod template;

use ndarray::{Array2, ArrayView2, ArrayView3, Axis};

pub use dog::{Dog, DogDetector, DogParams, DogScales, MIN_BLUR_DIAMETER_PX, MultiScaleDog};
pub use filter::{FilterScratch, GaussianKernel, MAX_SIGMA_PX, box_mean_into, gaussian_blur_into};
pub use phase::{Peak, PhaseCorrelator, REGULARISATION};
pub use template::{MIN_TILE_PX, TemplateMatcher, TemplateParams, TileMatch};

use crate::bank::{BankSpec, PsfBank, validate_depths};
use crate::depth::DepthEstimate;
use crate::error::{Error, Result};
use crate::optics::{Camera, DotPatternSpec, Projector};

/// What the classical path needs of a PSF bank: its depths and images, and the camera
/// and projector that took them (the bank's recorded spec, or the defaults for a capture
/// that records none).
#[derive(Debug, Clone)]
pub struct BankView<'a> {
    depths_m: &'a [f64],
    images: ArrayView3<'a, f32>,
    pixels: &'a [f32],
    size: (usize, usize),
    camera: Camera,
    dot_pitch_px: f64,
}

impl<'a> BankView<'a> {
    /// Checks and wraps bank images `[plane, row, column]` (row-major, finite) at
    /// ascending `depths_m`, with the optics of `spec` (`None`: the default camera and
    /// projector, whose working resolution must then be the images' size).
    pub fn new(
        depths_m: &'a [f64],
        images: ArrayView3<'a, f32>,
        spec: Option<&BankSpec>,
    ) -> Result<Self> {
        validate_depths(depths_m).map_err(|reason| Error::invalid("depths_m", reason))?;
        let (planes, height, width) = images.dim();
        if planes != depths_m.len() {
            return Err(Error::invalid(
                "bank",
                format!("{planes} images for {} depths", depths_m.len()),
            ));
        }
        if height == 0 || width == 0 {
            return Err(Error::invalid("bank", "images are empty"));
        }
        let pixels = images
            .to_slice()
            .ok_or_else(|| Error::invalid("bank", "images must be contiguous and row-major"))?;
        if let Some(bad) = pixels.iter().find(|v| !v.is_finite()) {
            return Err(Error::invalid("bank", format!("non-finite value {bad}")));
        }
        let (camera, projector) = spec.map_or_else(
            || (Camera::default(), Projector::default()),
            |s| (s.camera, s.projector.clone()),
        );
        let sensor = &camera.sensor;
        if (
            sensor.working_height_px as usize,
            sensor.working_width_px as usize,
        ) != (height, width)
        {
            return Err(Error::invalid(
                "bank",
                format!(
                    "images are {width}x{height}, but the camera {} works at {}x{}",
                    if spec.is_some() {
                        "in the bank's spec"
                    } else {
                        "assumed for a bank without a spec (the default)"
                    },
                    sensor.working_width_px,
                    sensor.working_height_px
                ),
            ));
        }
        Ok(Self {
            depths_m,
            images,
            pixels,
            size: (height, width),
            dot_pitch_px: dot_pitch_px(&camera, &projector)?,
            camera,
        })
    }

    /// The view of a loaded or simulated bank.
    pub fn of(bank: &'a PsfBank) -> Result<Self> {
        Self::new(
            bank.depths_m(),
            bank.images.view(),
            bank.manifest.spec.as_ref(),
        )
    }

    /// Plane depths, metres, ascending.
    pub fn depths_m(&self) -> &'a [f64] {
        self.depths_m
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Image size `(rows, columns)`.
    pub fn size(&self) -> (usize, usize) {
        self.size
    }

    /// Mean angular spacing of the projector's dots as the camera sees it, pixels.
    pub fn dot_pitch_px(&self) -> f64 {
        self.dot_pitch_px
    }

    /// The image of plane `plane`.
    pub fn image(&self, plane: usize) -> ArrayView2<'a, f32> {
        self.images.index_axis_move(Axis(0), plane)
    }

    pub(crate) fn image_pixels(&self, plane: usize) -> &'a [f32] {
        let area = self.size.0 * self.size.1;
        &self.pixels[plane * area..(plane + 1) * area]
    }
}

/// Mean spacing of the dots: √(field area / dot count) in angle, times the focal length.
fn dot_pitch_px(camera: &Camera, projector: &Projector) -> Result<f64> {
    let (DotPatternSpec::Random {
        field_x_deg,
        field_y_deg,
        ..
    }
    | DotPatternSpec::Image {
        field_x_deg,
        field_y_deg,
        ..
    }) = &projector.pattern;
    let count = projector.directions()?.len();
    if count == 0 {
        return Err(Error::invalid("projector", "the dot pattern has no dots"));
    }
    let area_sr = field_x_deg.to_radians() * field_y_deg.to_radians();
    Ok(camera.focal_length_px() * (area_sr / count as f64).sqrt())
}

/// The planes whose images calibrate depth `z_m`, with weights linear in 1/Z: one plane
/// when `z_m` is one of them, else the two around it.
pub(crate) fn plane_bracket(depths_m: &[f64], z_m: f64) -> Result<Vec<(usize, f64)>> {
    let (first, last) = (depths_m[0], depths_m[depths_m.len() - 1]);
    if !(z_m >= first && z_m <= last) {
        return Err(Error::invalid(
            "z_threshold_m",
            format!("{z_m} m lies outside the bank's depths {first}..{last} m"),
        ));
    }
    if let Some(plane) = depths_m.iter().position(|&z| z == z_m) {
        return Ok(vec![(plane, 1.0)]);
    }
    let far = depths_m.partition_point(|&z| z < z_m);
    let (z0, z1) = (depths_m[far - 1], depths_m[far]);
    let t = (1.0 / z0 - 1.0 / z_m) / (1.0 / z0 - 1.0 / z1);
    Ok(vec![(far - 1, 1.0 - t), (far, t)])
}

/// Every buffer the classical path uses, grown on first use and reused after. Keep one
/// per stream of frames.
#[derive(Debug, Clone, Default)]
pub struct Workspace {
    pub(crate) filter: FilterScratch,
    pub(crate) dog: Vec<f32>,
    pub(crate) light: Vec<f32>,
    pub(crate) score: Vec<f32>,
    pub(crate) best: Vec<f32>,
    pub(crate) correlators: Vec<PhaseCorrelator>,
    pub(crate) tiles: Vec<TileMatch>,
}

impl Workspace {
    /// The tiles of the last [`TemplateMatcher::match_tiles`], row-major.
    pub fn tiles(&self) -> &[TileMatch] {
        &self.tiles
    }
}

/// `buffer` as `rows × columns` values (contents unspecified).
pub(crate) fn resize(buffer: &mut Vec<f32>, (rows, columns): (usize, usize)) -> &mut [f32] {
    buffer.resize(rows * columns, 0.0);
    buffer
}

/// Which classical detector a [`Segmenter`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Two-scale DoG at the threshold depth (the paper's DoG).
    #[default]
    Dog,
    /// One DoG detector per bank plane; nearest plane per pixel.
    MultiScale,
    /// Template matching against the bank by phase correlation (the paper's TM).
    Template,
}

impl Method {
    /// Parses `"dog"`, `"multiscale"` or `"tm"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "dog" => Ok(Self::Dog),
            "multiscale" => Ok(Self::MultiScale),
            "tm" => Ok(Self::Template),
            other => Err(Error::invalid(
                "method",
                format!("unknown method {other:?} (expected dog, multiscale or tm)"),
            )),
        }
    }
}

/// Everything a [`Segmenter`] is configured with besides the bank and Z_F.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SegmentParams {
    /// The detector.
    pub method: Method,
    /// Tunables of the DoG detectors.
    pub dog: DogParams,
    /// Tunables of template matching.
    pub template: TemplateParams,
    /// `[foreground, background]` depths, metres, to paint the segmentation with (the
    /// paper's Fig. 8 conversion). `None`: the DoG paints Z_F and the bank's farthest
    /// depth; multi-scale DoG and TM keep their own per-pixel depth.
    pub known_depths_m: Option<[f64; 2]>,
}

/// A segmentation of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentOutput {
    /// Nearer than the threshold depth Z_F.
    pub foreground: Array2<bool>,
    /// Depth and confidence per pixel.
    pub estimate: DepthEstimate,
    /// The DoG score per pixel ([`Method::Dog`] only; see [`DogDetector`]).
    pub score: Option<Array2<f32>>,
}

#[derive(Debug, Clone)]
enum Engine {
    Dog(DogDetector),
    MultiScale(MultiScaleDog),
    // The matcher carries FFT plans and buffers; boxed, the enum stays small.
    Template(Box<TemplateMatcher>),
}

/// Foreground/background segmentation at a threshold depth by any classical method.
#[derive(Debug, Clone)]
pub struct Segmenter {
    engine: Engine,
    z_threshold_m: f32,
    known_depths_m: Option<[f32; 2]>,
    size: (usize, usize),
}

impl Segmenter {
    /// Prepares `params.method` on `bank` for threshold depth `z_threshold_m`.
    pub fn new(bank: &BankView<'_>, z_threshold_m: f64, params: &SegmentParams) -> Result<Self> {
        plane_bracket(bank.depths_m(), z_threshold_m)?;
        if let Some(depths) = params.known_depths_m
            && let Some(bad) = depths.iter().find(|z| !(z.is_finite() && **z > 0.0))
        {
            return Err(Error::invalid(
                "known_depths_m",
                format!("depth {bad} m is not a finite positive distance"),
            ));
        }
        let engine = match params.method {
            Method::Dog => Engine::Dog(DogDetector::new(bank, z_threshold_m, &params.dog)?),
            Method::MultiScale => Engine::MultiScale(MultiScaleDog::new(bank, &params.dog)?),
            Method::Template => {
                Engine::Template(Box::new(TemplateMatcher::new(bank, &params.template)?))
            }
        };
        let farthest = bank.depths_m()[bank.depths_m().len() - 1];
        let known_depths_m = match (params.method, params.known_depths_m) {
            (_, Some([near, far])) => Some([near as f32, far as f32]),
            (Method::Dog, None) => Some([z_threshold_m as f32, farthest as f32]),
            (_, None) => None,
        };
        Ok(Self {
            engine,
            z_threshold_m: z_threshold_m as f32,
            known_depths_m,
            size: bank.size(),
        })
    }

    /// Buffers for [`Segmenter::segment_into`].
    pub fn new_output(&self) -> SegmentOutput {
        let (h, w) = self.size;
        SegmentOutput {
            foreground: Array2::from_elem((h, w), false),
            estimate: DepthEstimate::zeros(h, w),
            score: matches!(self.engine, Engine::Dog(_)).then(|| Array2::zeros((h, w))),
        }
    }

    /// Segments a frame of the bank's size into `out` (from [`Segmenter::new_output`]).
    pub fn segment_into(
        &self,
        image: ArrayView2<'_, f32>,
        ws: &mut Workspace,
        out: &mut SegmentOutput,
    ) -> Result<()> {
        dog::check_size(image.dim(), self.size)?;
        let sizes = [
            Some(out.foreground.dim()),
            Some(out.estimate.depth_m.dim()),
            Some(out.estimate.confidence.dim()),
            out.score.as_ref().map(Array2::dim),
        ];
        let dog = matches!(self.engine, Engine::Dog(_));
        if sizes.iter().flatten().any(|&dim| dim != self.size) || out.score.is_some() != dog {
            return Err(Error::invalid(
                "out",
                "output buffers do not fit this segmenter (make them with new_output)",
            ));
        }
        let src = filter::image_slice("image", &image)?;
        let estimate = &mut out.estimate;
        match &self.engine {
            Engine::Dog(detector) => {
                let score = out.score.as_mut().ok_or_else(|| {
                    Error::invalid("out", "a DoG segmentation needs the score buffer")
                })?;
                let score_pixels = score
                    .as_slice_mut()
                    .ok_or_else(|| Error::invalid("out", "the score buffer must be row-major"))?;
                detector.score_unchecked(src, score_pixels, ws);
                let threshold = detector.threshold();
                ndarray::Zip::from(&mut out.foreground)
                    .and(&mut estimate.confidence)
                    .and(&*score)
                    .for_each(|f, c, &s| {
                        *f = s > threshold;
                        *c = detector.confidence(s);
                    });
            }
            Engine::MultiScale(multi) => {
                multi.estimate_unchecked(
                    src,
                    estimate.depth_m.view_mut(),
                    estimate.confidence.view_mut(),
                    ws,
                )?;
                self.threshold_depth(out);
            }
            Engine::Template(matcher) => {
                matcher.match_unchecked(src, ws);
                matcher.paint(
                    ws,
                    estimate.depth_m.view_mut(),
                    estimate.confidence.view_mut(),
                )?;
                self.threshold_depth(out);
            }
        }
        if let Some([near, far]) = self.known_depths_m {
            ndarray::Zip::from(&mut out.estimate.depth_m)
                .and(&out.foreground)
                .for_each(|z, &f| *z = if f { near } else { far });
        }
        Ok(())
    }

    fn threshold_depth(&self, out: &mut SegmentOutput) {
        out.estimate
            .mark_nearer_than(self.z_threshold_m, &mut out.foreground);
    }
}

#[cfg(test)]
mod tests;
