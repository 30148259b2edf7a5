//! The simulator's camera: what the coded-aperture camera sees of a [`Scene`] in the dark,
//! and the true depth behind every pixel (issue 7).
//!
//! This module owns [`Renderer`], which turns a scene and the drone's [`Pose`] into a
//! [`RenderedFrame`]. It is built from the physics in [`crate::optics`] alone and shares
//! no code with the training generator's bank compositing ([`crate::synth`], paper Eq. 3),
//! so a policy flown on its frames meets the sim-to-real gap the paper's flights met.
//!
//! **Frames.** The camera sits at the drone's centre and looks horizontally along the
//! heading: camera x is right, y down, z forward; world x is forward at zero yaw, y left,
//! z up. The projector sits at `spec.projector.pose` in the camera frame.
//!
//! **Depth.** One ray per pixel, through the pixel centre with the intrinsics of
//! [`Camera::project`], meets the nearest obstacle or the floor plane z = 0. The depth is
//! the camera-frame z of that point; it is 0 where nothing lies within
//! [`RenderOptions::max_range_m`] along the ray.
//!
//! **Dots.** Each projector dot's ray meets the scene (obstacles and floor, within the
//! range). The dot is drawn only if the camera sees its landing point: a shadow ray from
//! the camera to it must meet nothing nearer, and the surface must face the camera. A
//! visible dot is splatted with the PSF at its own depth and sub-pixel position. Its
//! electrons follow [`Projector::dot_electrons`](crate::optics::Projector::dot_electrons):
//! the dot's fixed power comes back as albedo/π per steradian times cos θ_s (θ_s between
//! the surface normal and the direction to the camera), and the lens's open area A
//! subtends A cos θ_a / d² (θ_a off the optical axis, d the distance). On a
//! fronto-parallel wall cos θ_s = cos θ_a, which is the product `dot_electrons` writes as
//! cos²; here the real normal gives θ_s, so a wall reproduces [`PsfBank::simulate`]
//! and a tilted one dims by its cosine.
//!
//! **PSF cache.** A [`FinePsf`] and kernel per dot would be far too slow, so kernels are
//! cached lazily by depth bin and quantised sub-pixel offset. Depth bins are uniform in
//! the signed blur diameter b(Z) = b_∞ (1 − Z_f/Z) (working pixels, b_∞ the blur at
//! infinity of the full lens), [`RenderOptions::psf_blur_step_px`] wide: adjacent bins
//! differ in blur diameter by that step (0.05 px by default) and a dot's blur is off by at
//! most half of it. Bin 0 is the focus plane, and the sign keeps near-focus and
//! behind-focus depths apart, so [`crate::optics::psf`] flips the mask for the right ones.
//! Offsets are quantised to 1/[`RenderOptions::psf_subpixel_steps`] px (1/8 by default,
//! so at most 1/16 px off). A kernel is a pure function of its key, so a frame is the same
//! whether the cache is cold, warm, or was emptied on reaching its memory limit.
//!
//! **Ambient light.** [`Scene::ambient_lux`] falls on every surface. A Lambertian surface
//! of albedo ρ under illuminance E has radiance ρE/π, and a pixel of pitch p at angle θ_a
//! off the axis gathers ρE/π · A · p² cos⁴θ_a / v² of it (v the lens-to-sensor distance),
//! times exposure and quantum efficiency. Illuminance is converted from photopic lux to
//! photons with [`AMBIENT_PHOTON_FLUX_PER_LUX`]. Beyond the range, pixels still see the
//! floor (it is an analytic plane and costs nothing), but not obstacles, which are culled.
//!
//! **Sensor.** Electrons become linear intensity with saturation
//! ([`crate::optics::Sensor::expected_linear`] per full-resolution pixel, as the bank
//! does), then, with [`RenderOptions::noise`], one exposure of shot and read noise with
//! quantisation ([`crate::optics::Sensor::expose`]).
//!
//! **Speed.** Obstacles out of range or wholly behind both the camera and the projector
//! are culled per frame. Each remaining one is bounded by the projection of its box
//! bounds, so a pixel or dot ray is tested only against the obstacles whose bounds it
//! falls in. The depth pass runs rows in parallel; every pixel is computed by one thread
//! and dots are summed in pattern order, so frames do not depend on the thread count.
//!
//! [`PsfBank::simulate`]: crate::bank::PsfBank::simulate

use std::collections::hash_map::Entry;
use std::collections::{HashMap, HashSet};
use std::ops::RangeInclusive;

use nalgebra::{Matrix3, Rotation3, Vector3};
use ndarray::Array2;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::geometry::EPS_M;
use super::material::LatticeCell;
use super::scene::Solid;
use super::{DRONE_RADIUS_M, Pose, Scene, SceneError};
use crate::bank::BankSpec;
use crate::optics::{Aperture, Camera, FinePsf, Kernel, PsfModel, fine_psf};

/// In-band photon flux per lux of ambient light, photons m⁻² s⁻¹ lx⁻¹: the flux that,
/// times the sensor's 850 nm quantum efficiency ([`crate::optics::Readout`]), gives its
/// photo-electrons.
///
/// Derivation. Lux weighs light by the photopic curve V(λ), so the conversion depends on
/// the spectrum. Night light outdoors is moonlight and skyglow, i.e. sunlight reflected,
/// so take a 5800 K blackbody: normalised to 683 lm/W · ∫V(λ)E_λ dλ = 1 lx, its photon
/// flux ∫E_λ λ/(hc) dλ is 1.09 × 10¹⁶ m⁻² s⁻¹ over 400–700 nm (the textbook "about 10¹⁶
/// photons per lux" of daylight) and 1.82 × 10¹⁶ over 400–900 nm (numerical integration).
/// The paper's camera has no IR-cut filter (§VI-D: "the same camera we used without an IR
/// filter"), so it sees the visible band as well as
/// the near infrared. Behind its Bayer filters a pixel's quantum efficiency, averaged over
/// 400–700 nm, is close to its value at 850 nm (a channel passes about a third of the
/// visible at 0.6–0.8 and blocks the rest, while all channels are clear in the NIR), and
/// silicon's response fades past 900 nm. Weighting the flux by QE(λ)/QE(850 nm) ≈ 1 over
/// 400–900 nm and 0 beyond gives 1.8 × 10¹⁶. Under an incandescent lamp the same lux
/// carries several times more NIR, under LEDs less; [`RenderOptions`] lets a run change
/// it.
///
/// Scale: on the axis, with the paper's coded lens, a 10 ms exposure and QE 0.2, an
/// albedo-0.35 surface under 0.1 lx gives about 18 e⁻ per working pixel (0.16 e⁻ per
/// full-resolution pixel, against 31.7 e⁻ of binned read noise), a white one under
/// 1 mlx about 0.5 e⁻; a dot on a white wall at 1 m gives 3.8 × 10⁶ e⁻ over the 47 px
/// the mask opens there, about 8 × 10⁴ e⁻ per lit working pixel.
pub const AMBIENT_PHOTON_FLUX_PER_LUX: f64 = 1.8e16;

/// How close a bound may come to a viewpoint before its part nearer than this is dropped
/// from the projection that culls rays. Only a ray within a fraction of a millimetre of
/// the viewpoint could meet that part, and nothing but a collision puts a surface there.
const VIEW_NEAR_M: f64 = 1e-3;

/// Slack of the shadow ray: a surface meeting it less than this before the dot's landing
/// point occludes the dot (the landing surface itself is met at the point, up to rounding).
const SHADOW_SLACK_M: f64 = 1e-6;

/// Extra pixels, beyond half the blur and the in-focus kernel's radius, within which a
/// dot's centre must fall outside the image for its kernel to be looked up at all. The
/// exact overlap test follows; this only spares PSFs for dots far out of view.
const PREFILTER_SLACK_PX: f64 = 2.0;

/// Everything that can go wrong rendering a frame.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The scene fails validation.
    #[error(transparent)]
    Scene(#[from] SceneError),

    /// The pose cannot be rendered: not finite, outside the volume, below the floor, or
    /// with the camera inside an obstacle.
    #[error("invalid pose: {field}: {reason}")]
    Pose {
        /// The offending field, e.g. `position_m`.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// A render option is out of range.
    #[error("invalid render option {name}: {reason}")]
    Option {
        /// The option.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// The camera, aperture, projector or PSF model is invalid.
    #[error("renderer optics: {0}")]
    Optics(#[from] crate::Error),

    /// The frame passed in has another size than the renderer's sensor.
    #[error(
        "frame {which} is {rows}x{cols} (rows x columns), the sensor gives {expected_rows}x{expected_cols}"
    )]
    FrameSize {
        /// `image` or `depth_m`.
        which: &'static str,
        /// Rows of the frame's array.
        rows: usize,
        /// Columns of the frame's array.
        cols: usize,
        /// Rows the sensor gives.
        expected_rows: usize,
        /// Columns the sensor gives.
        expected_cols: usize,
    },
}

/// What the renderer assumes beyond the camera and projector of the [`BankSpec`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderOptions {
    /// Lambertian albedo of the floor plane z = 0 at 850 nm, 0–1.
    pub floor_albedo: f64,
    /// Farthest surface, metres along a pixel's or a dot's ray, that is rendered; the
    /// depth is 0 beyond it.
    pub max_range_m: f64,
    /// Draw shot and read noise and quantise; off gives the expected image.
    pub noise: bool,
    /// Photons m⁻² s⁻¹ per lux of ambient light (see [`AMBIENT_PHOTON_FLUX_PER_LUX`]).
    pub ambient_photon_flux_per_lux: f64,
    /// Dots landing nearer than this (camera-frame z, metres) are not drawn: their blur
    /// grows without bound as Z → f, and nothing but a collision comes that close.
    pub min_dot_depth_m: f64,
    /// Width of a PSF cache depth bin as a change of blur diameter, working pixels.
    pub psf_blur_step_px: f64,
    /// Sub-pixel positions per pixel, along each axis, in the PSF cache.
    pub psf_subpixel_steps: u32,
    /// Memory of cached PSFs and kernels, bytes, above which the cache is emptied.
    pub psf_cache_limit_bytes: usize,
}

impl Default for RenderOptions {
    /// A floor of albedo 0.2 (concrete, or leaf litter), surfaces up to 10 m (a dot on
    /// bark, albedo 0.3, gives about twice the binned read noise per pixel there), noise on, the
    /// photon flux of [`AMBIENT_PHOTON_FLUX_PER_LUX`], dots down to the drone's radius,
    /// 0.05 px blur bins and 1/8 px offsets, and 256 MiB of cache.
    fn default() -> Self {
        Self {
            floor_albedo: 0.2,
            max_range_m: 10.0,
            noise: true,
            ambient_photon_flux_per_lux: AMBIENT_PHOTON_FLUX_PER_LUX,
            min_dot_depth_m: DRONE_RADIUS_M,
            psf_blur_step_px: 0.05,
            psf_subpixel_steps: 8,
            psf_cache_limit_bytes: 256 << 20,
        }
    }
}

impl RenderOptions {
    fn validate(&self, camera: &Camera) -> Result<(), RenderError> {
        let invalid = |name, reason: String| Err(RenderError::Option { name, reason });
        if !(0.0..=1.0).contains(&self.floor_albedo) {
            return invalid(
                "floor_albedo",
                format!("must be within [0, 1], got {}", self.floor_albedo),
            );
        }
        if !(self.max_range_m.is_finite() && self.max_range_m > 0.0) {
            return invalid(
                "max_range_m",
                format!("must be finite and > 0, got {}", self.max_range_m),
            );
        }
        if !(self.ambient_photon_flux_per_lux.is_finite()
            && self.ambient_photon_flux_per_lux >= 0.0)
        {
            return invalid(
                "ambient_photon_flux_per_lux",
                format!(
                    "must be finite and >= 0, got {}",
                    self.ambient_photon_flux_per_lux
                ),
            );
        }
        let nearest = 2.0 * camera.lens.focal_length_m;
        if !(self.min_dot_depth_m.is_finite() && self.min_dot_depth_m >= nearest) {
            return invalid(
                "min_dot_depth_m",
                format!(
                    "must be finite and at least twice the focal length ({nearest} m), got {}",
                    self.min_dot_depth_m
                ),
            );
        }
        if !(self.psf_blur_step_px.is_finite() && self.psf_blur_step_px > 0.0) {
            return invalid(
                "psf_blur_step_px",
                format!("must be finite and > 0, got {}", self.psf_blur_step_px),
            );
        }
        if !(1..=256).contains(&self.psf_subpixel_steps) {
            return invalid(
                "psf_subpixel_steps",
                format!("must be 1..=256, got {}", self.psf_subpixel_steps),
            );
        }
        Ok(())
    }
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedFrame {
    /// `[rows, cols]` linear intensity on the generator's and the bank's scale,
    /// (DN − black) / (white − black).
    pub image: Array2<f32>,
    /// True depth (camera-frame z, metres) of the surface each pixel sees; 0 where nothing
    /// lies within [`RenderOptions::max_range_m`].
    pub depth_m: Array2<f32>,
    /// The obstacles that some pixel sees within [`RenderOptions::max_range_m`], by index,
    /// ascending: what a flight needs to say whether the obstacle it hit was ever in view.
    pub shown: Vec<ShownObstacle>,
}

/// An obstacle a frame shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShownObstacle {
    /// Its index in the scene.
    pub obstacle: usize,
    /// The least true depth (camera-frame z) of the pixels that see it, m.
    pub nearest_m: f32,
    /// The greatest true depth of the pixels that see it, m.
    pub farthest_m: f32,
}

/// A projector dot's ray, fixed in the camera frame.
#[derive(Debug, Clone, Copy)]
struct DotRay {
    /// Unit direction in the camera frame.
    in_camera: Vector3<f64>,
    /// (x/z, y/z) of the direction in the projector's frame, for culling.
    tan_in_projector: (f64, f64),
}

/// Renders frames of scenes for one camera, aperture and projector.
#[derive(Debug)]
pub struct Renderer {
    camera: Camera,
    options: RenderOptions,
    height: usize,
    width: usize,
    /// Unit ray through each pixel centre, camera frame, row-major.
    pixel_rays: Vec<Vector3<f64>>,
    dots: Vec<DotRay>,
    projector_in_camera: Vector3<f64>,
    camera_from_projector: Matrix3<f64>,
    /// Electrons of a dot on a surface of albedo 1 at 1 m on the axis, facing the camera.
    dot_electrons_at_1m: f64,
    /// Ambient electrons per working pixel on the axis per lux and unit albedo.
    ambient_electrons_per_lux: f64,
    psf: PsfCache,
    /// Reach of the in-focus kernel beyond the dot, pixels, plus slack.
    kernel_slack_px: f64,
    /// The bank's nearest to farthest plane, m: the depths the bank's perception reads.
    planes_m: RangeInclusive<f64>,
    scratch: Scratch,
}

/// Per-frame buffers, kept between frames.
#[derive(Debug, Default)]
struct Scratch {
    electrons: Vec<f64>,
    ambient: Vec<f64>,
    depth: Vec<f32>,
    /// The obstacle each pixel sees within range, [`NO_OBSTACLE`] where none.
    surface: Vec<u32>,
    /// The least and greatest depth at which the frame shows each obstacle, m ((∞, −∞)
    /// where it does not).
    shown_depths_m: Vec<(f32, f32)>,
    image: Vec<f32>,
}

/// [`Scratch::surface`] of a pixel that sees the floor, or nothing.
const NO_OBSTACLE: u32 = u32::MAX;

impl Renderer {
    /// A renderer for the camera, aperture, projector (pattern and pose) and PSF model of
    /// `spec` (its wall albedo is not used, and its depths only give [`Self::planes_m`]).
    pub fn new(spec: &BankSpec, options: RenderOptions) -> Result<Self, RenderError> {
        let camera = spec.camera;
        camera.validate()?;
        spec.aperture.validate()?;
        spec.projector.validate()?;
        options.validate(&camera)?;
        let directions = spec.projector.directions()?;
        let [roll, pitch, yaw] = spec.projector.pose.rotation_rpy_rad;
        let camera_from_projector = *Rotation3::from_euler_angles(roll, pitch, yaw).matrix();
        let dots = directions
            .iter()
            .filter(|d| d.z > 0.0)
            .map(|d| DotRay {
                in_camera: (camera_from_projector * d).normalize(),
                tan_in_projector: (d.x / d.z, d.y / d.z),
            })
            .collect();

        let height = camera.sensor.working_height_px as usize;
        let width = camera.sensor.working_width_px as usize;
        let focal_px = camera.focal_length_px();
        let (cx, cy) = camera.principal_point_px();
        let pixel_rays = (0..height * width)
            .map(|i| {
                let (row, col) = ((i / width) as f64, (i % width) as f64);
                Vector3::new((col - cx) / focal_px, (row - cy) / focal_px, 1.0).normalize()
            })
            .collect();

        let dot_electrons_at_1m = spec.projector.dot_electrons(
            &camera,
            &spec.aperture,
            directions.len(),
            1.0,
            [0.0, 0.0, 1.0],
        );
        let readout = &camera.sensor.readout;
        let diameter_m = camera.lens.aperture_diameter_m();
        let open_area_m2 =
            spec.aperture.throughput() * std::f64::consts::PI / 4.0 * diameter_m * diameter_m;
        let pixel_solid_angle_sr =
            (camera.sensor.working_pitch_m() / camera.lens.sensor_distance_m()).powi(2);
        let ambient_electrons_per_lux = options.ambient_photon_flux_per_lux / std::f64::consts::PI
            * open_area_m2
            * pixel_solid_angle_sr
            * readout.exposure_s
            * readout.quantum_efficiency;

        let mut psf = PsfCache::new(&camera, spec, &options);
        // The in-focus PSF checks the model and bounds how far any kernel reaches beyond
        // its blur, which does not grow with defocus.
        let kernel_slack_px = psf.fine(0)?.kernel_radius() as f64 + PREFILTER_SLACK_PX;

        Ok(Self {
            camera,
            options,
            height,
            width,
            pixel_rays,
            dots,
            projector_in_camera: Vector3::from(spec.projector.pose.translation_m),
            camera_from_projector,
            dot_electrons_at_1m,
            ambient_electrons_per_lux,
            psf,
            kernel_slack_px,
            planes_m: match (spec.depths_m.first(), spec.depths_m.last()) {
                (Some(&near_m), Some(&far_m)) => near_m..=far_m,
                _ => f64::INFINITY..=f64::NEG_INFINITY,
            },
            scratch: Scratch::default(),
        })
    }

    /// Frame size, (rows, columns): the sensor's working resolution.
    pub fn size_px(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    /// A zeroed frame of the renderer's size.
    pub fn new_frame(&self) -> RenderedFrame {
        RenderedFrame {
            image: Array2::zeros((self.height, self.width)),
            depth_m: Array2::zeros((self.height, self.width)),
            shown: Vec::new(),
        }
    }

    /// The options the renderer was built with.
    pub fn options(&self) -> &RenderOptions {
        &self.options
    }

    /// The spec's nearest to farthest depth plane, m: the depths a perception calibrated
    /// on that bank reads (empty when the spec has no planes).
    pub fn planes_m(&self) -> &RangeInclusive<f64> {
        &self.planes_m
    }

    /// Renders `scene` seen from the drone at `pose` into `out`. `rng` draws the sensor
    /// noise (when [`RenderOptions::noise`]); the same state gives the same frame.
    pub fn render(
        &mut self,
        scene: &Scene,
        pose: &Pose,
        rng: &mut impl Rng,
        out: &mut RenderedFrame,
    ) -> Result<(), RenderError> {
        scene.validate()?;
        self.check_frame(out)?;
        let view = View::new(
            scene,
            pose,
            self.projector_in_camera,
            &self.camera_from_projector,
        )?;
        let candidates = view.candidates(scene, &self.camera, self.options.max_range_m);

        let pixels = self.height * self.width;
        let scratch = &mut self.scratch;
        scratch.depth.resize(pixels, 0.0);
        scratch.surface.resize(pixels, NO_OBSTACLE);
        scratch.ambient.resize(pixels, 0.0);
        let ambient_per_albedo = self.ambient_electrons_per_lux * scene.ambient_lux;
        depth_pass(
            &view,
            &candidates,
            scene,
            &self.pixel_rays,
            self.width,
            &self.options,
            ambient_per_albedo,
            &mut scratch.depth,
            &mut scratch.surface,
            &mut scratch.ambient,
        );
        let shown_depths_m = &mut scratch.shown_depths_m;
        shown_depths_m.clear();
        shown_depths_m.resize(scene.obstacles.len(), (f32::INFINITY, f32::NEG_INFINITY));
        for (&obstacle, &depth_m) in scratch.surface.iter().zip(&scratch.depth) {
            if obstacle != NO_OBSTACLE {
                let (nearest_m, farthest_m) = &mut shown_depths_m[obstacle as usize];
                *nearest_m = nearest_m.min(depth_m);
                *farthest_m = farthest_m.max(depth_m);
            }
        }
        out.shown.clear();
        out.shown.extend(
            shown_depths_m
                .iter()
                .enumerate()
                .filter(|(_, (nearest_m, _))| nearest_m.is_finite())
                .map(|(obstacle, &(nearest_m, farthest_m))| ShownObstacle {
                    obstacle,
                    nearest_m,
                    farthest_m,
                }),
        );

        scratch.electrons.clear();
        scratch.electrons.resize(pixels, 0.0);
        let splats = self.visible_dots(&view, &candidates, scene)?;
        self.psf.ensure(splats.iter().map(|s| s.key))?;
        for splat in &splats {
            if let Some(kernel) = self.psf.kernel(&splat.key) {
                add_kernel(
                    &mut self.scratch.electrons,
                    self.height,
                    self.width,
                    kernel,
                    splat,
                );
            }
        }

        let sensor = &self.camera.sensor;
        let bins = sensor.binning_area();
        let scratch = &mut self.scratch;
        scratch.image.clear();
        scratch.image.extend(
            scratch
                .electrons
                .iter()
                .zip(&scratch.ambient)
                .map(|(dots, ambient)| sensor.expected_linear((dots + ambient) / bins) as f32),
        );
        if self.options.noise {
            sensor.expose(&mut scratch.image, rng);
        }
        for (dst, &src) in out.image.iter_mut().zip(&scratch.image) {
            *dst = src;
        }
        for (dst, &src) in out.depth_m.iter_mut().zip(&scratch.depth) {
            *dst = src;
        }
        Ok(())
    }

    fn check_frame(&self, frame: &RenderedFrame) -> Result<(), RenderError> {
        for (which, dim) in [
            ("image", frame.image.dim()),
            ("depth_m", frame.depth_m.dim()),
        ] {
            if dim != (self.height, self.width) {
                return Err(RenderError::FrameSize {
                    which,
                    rows: dim.0,
                    cols: dim.1,
                    expected_rows: self.height,
                    expected_cols: self.width,
                });
            }
        }
        Ok(())
    }

    /// Every dot the camera sees, with its kernel key, pixel and electrons, in pattern
    /// order.
    fn visible_dots(
        &mut self,
        view: &View,
        candidates: &[Candidate],
        scene: &Scene,
    ) -> Result<Vec<Splat>, RenderError> {
        let origin = view.projector_in_world;
        if candidates
            .iter()
            .any(|c| c.solid.distance(&origin) <= EPS_M)
        {
            // The emitter is buried in an obstacle: no dot leaves it.
            return Ok(Vec::new());
        }
        let focal_px = self.camera.focal_length_px();
        let (cx, cy) = self.camera.principal_point_px();
        let (width, height) = (self.width as f64, self.height as f64);
        let half_blur_share = 0.5 * self.psf.aperture_fraction;
        let mut splats = Vec::new();
        for dot in &self.dots {
            let direction = view.world_from_camera * dot.in_camera;
            let Some(hit) = nearest_hit(
                &origin,
                &direction,
                candidates,
                |c, nearest_m| {
                    c.projector_gap_m < nearest_m
                        && c.projector_view
                            .is_some_and(|r| r.contains(dot.tan_in_projector))
                },
                self.options.max_range_m,
                true,
            ) else {
                continue;
            };
            let point = origin + direction * hit.distance_m;
            let in_camera = view.camera_from_world * (point - view.camera_in_world);
            if in_camera.z < self.options.min_dot_depth_m {
                continue;
            }
            let x_px = cx + focal_px * in_camera.x / in_camera.z;
            let y_px = cy + focal_px * in_camera.y / in_camera.z;
            let reach =
                half_blur_share * self.camera.blur_diameter_px(in_camera.z) + self.kernel_slack_px;
            if x_px < -reach
                || y_px < -reach
                || x_px > width - 1.0 + reach
                || y_px > height - 1.0 + reach
            {
                continue;
            }
            let distance_m = in_camera.norm();
            let to_camera = (view.camera_in_world - point) / distance_m;
            let cos_surface = hit.normal.dot(&to_camera);
            if cos_surface <= 0.0 {
                continue;
            }
            let bin = self.psf.bin(in_camera.z);
            let radius = self.psf.fine(bin)?.kernel_radius() as f64;
            let (col, row) = (x_px.round(), y_px.round());
            if col + radius < 0.0
                || row + radius < 0.0
                || col - radius > width - 1.0
                || row - radius > height - 1.0
            {
                continue;
            }
            let tan = (in_camera.x / in_camera.z, in_camera.y / in_camera.z);
            // Both ends lie above the floor, so only obstacles can come between them.
            let occluded = nearest_hit(
                &view.camera_in_world,
                &(-to_camera),
                candidates,
                |c, nearest_m| {
                    c.camera_gap_m < nearest_m && c.camera_view.is_some_and(|r| r.contains(tan))
                },
                distance_m - SHADOW_SLACK_M,
                false,
            )
            .is_some();
            if occluded {
                continue;
            }
            let albedo = match hit.surface {
                Surface::Floor => self.options.floor_albedo,
                Surface::Obstacle(k) => scene.obstacles[candidates[k].index]
                    .material()
                    .albedo_at(&point),
            };
            let cos_axis = in_camera.z / distance_m;
            let electrons = self.dot_electrons_at_1m * albedo * cos_axis * cos_surface
                / (distance_m * distance_m);
            let steps = f64::from(self.options.psf_subpixel_steps);
            splats.push(Splat {
                key: KernelKey {
                    bin,
                    offset_x: ((x_px - col) * steps).round() as i32,
                    offset_y: ((y_px - row) * steps).round() as i32,
                },
                row: row as i64,
                col: col as i64,
                electrons,
            });
        }
        Ok(splats)
    }
}

/// The camera and projector placed in the world for one frame.
struct View {
    camera_in_world: Vector3<f64>,
    world_from_camera: Matrix3<f64>,
    camera_from_world: Matrix3<f64>,
    projector_in_world: Vector3<f64>,
    projector_from_world: Matrix3<f64>,
}

impl View {
    fn new(
        scene: &Scene,
        pose: &Pose,
        projector_in_camera: Vector3<f64>,
        camera_from_projector: &Matrix3<f64>,
    ) -> Result<Self, RenderError> {
        let position = Vector3::from(pose.position_m);
        if !position.iter().all(|v| v.is_finite()) {
            return Err(RenderError::Pose {
                field: "position_m",
                reason: format!("must be finite, got {:?}", pose.position_m),
            });
        }
        if !pose.yaw_rad.is_finite() {
            return Err(RenderError::Pose {
                field: "yaw_rad",
                reason: format!("must be finite, got {}", pose.yaw_rad),
            });
        }
        let volume = &scene.volume;
        if !volume.contains_sphere(&position, 0.0) {
            return Err(RenderError::Pose {
                field: "position_m",
                reason: format!(
                    "{:?} lies outside the scene volume {:?}..{:?}",
                    pose.position_m, volume.min_m, volume.max_m
                ),
            });
        }
        if position.z <= 0.0 {
            return Err(RenderError::Pose {
                field: "position_m",
                reason: format!(
                    "the camera must be above the floor (z > 0), got z = {}",
                    position.z
                ),
            });
        }
        if let Some(i) = scene
            .obstacles
            .iter()
            .position(|o| o.distance(&position) <= EPS_M)
        {
            return Err(RenderError::Pose {
                field: "position_m",
                reason: format!("the camera is inside obstacles[{i}]"),
            });
        }
        let (sin, cos) = pose.yaw_rad.sin_cos();
        // Columns: camera x (right), y (down) and z (forward) in the world.
        let world_from_camera = Matrix3::new(sin, 0.0, cos, -cos, 0.0, sin, 0.0, -1.0, 0.0);
        let world_from_projector = world_from_camera * camera_from_projector;
        Ok(Self {
            camera_in_world: position,
            world_from_camera,
            camera_from_world: world_from_camera.transpose(),
            projector_in_world: position + world_from_camera * projector_in_camera,
            projector_from_world: world_from_projector.transpose(),
        })
    }

    /// The obstacles a ray of this frame can meet: within range of the camera or the
    /// projector and not wholly behind both, with their bounds' projections, nearest to
    /// the camera first.
    fn candidates(&self, scene: &Scene, camera: &Camera, max_range_m: f64) -> Vec<Candidate> {
        let height = f64::from(camera.sensor.working_height_px);
        let width = f64::from(camera.sensor.working_width_px);
        let focal_px = camera.focal_length_px();
        let (cx, cy) = camera.principal_point_px();
        let reach_m = max_range_m + (self.projector_in_world - self.camera_in_world).norm();
        let mut candidates = Vec::new();
        for (index, obstacle) in scene.obstacles.iter().enumerate() {
            let (lo, hi) = obstacle.bounds_m();
            let gap_to = |point: &Vector3<f64>| {
                Vector3::from_fn(|i, _| (lo[i] - point[i]).max(point[i] - hi[i]).max(0.0)).norm()
            };
            let camera_gap_m = gap_to(&self.camera_in_world);
            if camera_gap_m > reach_m {
                continue;
            }
            let camera_view =
                TanRect::of_bounds(&lo, &hi, &self.camera_from_world, &self.camera_in_world);
            let projector_view = TanRect::of_bounds(
                &lo,
                &hi,
                &self.projector_from_world,
                &self.projector_in_world,
            );
            if camera_view.is_none() && projector_view.is_none() {
                continue;
            }
            let pixels = camera_view.and_then(|r| {
                let col0 = (cx + focal_px * r.x0).floor().max(0.0);
                let col1 = (cx + focal_px * r.x1).ceil().min(width - 1.0);
                let row0 = (cy + focal_px * r.y0).floor().max(0.0);
                let row1 = (cy + focal_px * r.y1).ceil().min(height - 1.0);
                (col0 <= col1 && row0 <= row1).then_some(PixelRect {
                    rows: row0 as usize..=row1 as usize,
                    cols: col0 as usize..=col1 as usize,
                })
            });
            candidates.push(Candidate {
                index,
                solid: obstacle.solid(),
                camera_gap_m,
                projector_gap_m: gap_to(&self.projector_in_world),
                camera_view,
                projector_view,
                pixels,
            });
        }
        // Nearest first, so that a ray's nearest hit so far rules out most of the rest.
        candidates.sort_by(|a, b| a.camera_gap_m.total_cmp(&b.camera_gap_m));
        candidates
    }
}

/// An obstacle that rays of this frame may meet.
struct Candidate {
    /// Its index in [`Scene::obstacles`].
    index: usize,
    solid: Solid,
    /// Distance from the camera to its bounds: no ray from there meets it nearer.
    camera_gap_m: f64,
    /// Distance from the projector to its bounds.
    projector_gap_m: f64,
    /// Bounds of its projection from the camera, in (x/z, y/z).
    camera_view: Option<TanRect>,
    /// Bounds of its projection from the projector.
    projector_view: Option<TanRect>,
    /// The pixels whose rays may meet it.
    pixels: Option<PixelRect>,
}

struct PixelRect {
    rows: RangeInclusive<usize>,
    cols: RangeInclusive<usize>,
}

/// Bounds of a projection in a viewer's frame, in (x/z, y/z).
#[derive(Debug, Clone, Copy)]
struct TanRect {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl TanRect {
    fn contains(&self, (x, y): (f64, f64)) -> bool {
        (self.x0..=self.x1).contains(&x) && (self.y0..=self.y1).contains(&y)
    }

    /// Bounds of the projection of the part of the box `lo..hi` (world frame) in front of
    /// the viewer (z ≥ [`VIEW_NEAR_M`] in its frame): the box's corners there and the
    /// points where its edges cross that plane. `None` when the box is wholly behind.
    fn of_bounds(
        lo: &[f64; 3],
        hi: &[f64; 3],
        viewer_from_world: &Matrix3<f64>,
        viewer_in_world: &Vector3<f64>,
    ) -> Option<Self> {
        let corners: [Vector3<f64>; 8] = std::array::from_fn(|i| {
            let corner = Vector3::from_fn(|axis, _| {
                if (i >> axis) & 1 == 1 {
                    hi[axis]
                } else {
                    lo[axis]
                }
            });
            viewer_from_world * (corner - viewer_in_world)
        });
        let mut rect: Option<Self> = None;
        let mut include = |p: &Vector3<f64>| {
            let (x, y) = (p.x / p.z, p.y / p.z);
            let r = rect.get_or_insert(Self {
                x0: x,
                x1: x,
                y0: y,
                y1: y,
            });
            r.x0 = r.x0.min(x);
            r.x1 = r.x1.max(x);
            r.y0 = r.y0.min(y);
            r.y1 = r.y1.max(y);
        };
        for (i, a) in corners.iter().enumerate() {
            if a.z >= VIEW_NEAR_M {
                include(a);
            }
            for axis in 0..3 {
                let j = i | (1 << axis);
                if j == i {
                    continue;
                }
                let b = &corners[j];
                if (a.z < VIEW_NEAR_M) != (b.z < VIEW_NEAR_M) {
                    let t = (VIEW_NEAR_M - a.z) / (b.z - a.z);
                    include(&(a + (b - a) * t));
                }
            }
        }
        rect
    }
}

/// What a ray met.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Surface {
    Floor,
    /// An index into the frame's candidates.
    Obstacle(usize),
}

#[derive(Debug, Clone, Copy)]
struct RayHit {
    distance_m: f64,
    normal: Vector3<f64>,
    surface: Surface,
}

/// The nearest surface a ray from `origin` (outside every obstacle) along the unit
/// `direction` meets within `max_distance_m`, among the floor (with `floor`) and the
/// candidates that `may_meet` admits given the nearest hit so far.
fn nearest_hit(
    origin: &Vector3<f64>,
    direction: &Vector3<f64>,
    candidates: &[Candidate],
    may_meet: impl Fn(&Candidate, f64) -> bool,
    max_distance_m: f64,
    floor: bool,
) -> Option<RayHit> {
    let mut best: Option<RayHit> = None;
    let mut limit = max_distance_m;
    if floor && direction.z < 0.0 && origin.z > 0.0 {
        let t = -origin.z / direction.z;
        if t <= limit {
            limit = t;
            best = Some(RayHit {
                distance_m: t,
                normal: Vector3::z(),
                surface: Surface::Floor,
            });
        }
    }
    for (k, candidate) in candidates.iter().enumerate() {
        if !may_meet(candidate, limit) {
            continue;
        }
        if let Some((t, normal)) = candidate.solid.ray(origin, direction)
            && t < limit
        {
            limit = t;
            best = Some(RayHit {
                distance_m: t,
                normal,
                surface: Surface::Obstacle(k),
            });
        }
    }
    best
}

/// Fills each pixel's depth and ambient electrons, rows in parallel.
#[allow(clippy::too_many_arguments)]
fn depth_pass(
    view: &View,
    candidates: &[Candidate],
    scene: &Scene,
    pixel_rays: &[Vector3<f64>],
    width: usize,
    options: &RenderOptions,
    ambient_per_albedo: f64,
    depth: &mut [f32],
    surface: &mut [u32],
    ambient: &mut [f64],
) {
    let origin = view.camera_in_world;
    depth
        .par_chunks_mut(width)
        .zip(surface.par_chunks_mut(width))
        .zip(ambient.par_chunks_mut(width))
        .zip(pixel_rays.par_chunks(width))
        .enumerate()
        .for_each_init(
            || (Vec::with_capacity(width), Vec::with_capacity(width)),
            |(directions, nearest), (row, (((depth_row, surface_row), ambient_row), rays))| {
                directions.clear();
                directions.extend(rays.iter().map(|r| view.world_from_camera * r));
                // The nearest surface of each pixel so far: the floor, then obstacles.
                nearest.clear();
                nearest.extend(directions.iter().map(|d: &Vector3<f64>| {
                    let floor_m = if d.z < 0.0 {
                        -origin.z / d.z
                    } else {
                        f64::INFINITY
                    };
                    (floor_m, None::<usize>)
                }));
                for (k, candidate) in candidates.iter().enumerate() {
                    let Some(pixels) = &candidate.pixels else {
                        continue;
                    };
                    if !pixels.rows.contains(&row) {
                        continue;
                    }
                    for col in pixels.cols.clone() {
                        if candidate.camera_gap_m >= nearest[col].0 {
                            continue;
                        }
                        if let Some((t, _)) = candidate.solid.ray(&origin, &directions[col])
                            && t < nearest[col].0
                        {
                            nearest[col] = (t, Some(k));
                        }
                    }
                }
                let mut lattice = LatticeCell::default();
                for col in 0..width {
                    let (distance_m, surface) = nearest[col];
                    let albedo = match surface {
                        _ if ambient_per_albedo == 0.0 => 0.0,
                        None if distance_m.is_finite() => options.floor_albedo,
                        None => 0.0,
                        Some(k) => scene.obstacles[candidates[k].index]
                            .material()
                            .albedo_with(&(origin + directions[col] * distance_m), &mut lattice),
                    };
                    let cos_axis = rays[col].z;
                    let in_range = distance_m <= options.max_range_m;
                    depth_row[col] = if in_range {
                        (distance_m * cos_axis) as f32
                    } else {
                        0.0
                    };
                    surface_row[col] = match surface {
                        Some(k) if in_range => candidates[k].index as u32,
                        _ => NO_OBSTACLE,
                    };
                    ambient_row[col] = ambient_per_albedo * albedo * cos_axis.powi(4);
                }
            },
        );
}

/// A visible dot: which kernel, where, and how many electrons.
#[derive(Debug, Clone, Copy)]
struct Splat {
    key: KernelKey,
    row: i64,
    col: i64,
    electrons: f64,
}

/// Adds `splat`'s electrons, spread by `kernel` centred on its pixel, clipped to the image.
fn add_kernel(electrons: &mut [f64], height: usize, width: usize, kernel: &Kernel, splat: &Splat) {
    let r = kernel.radius as i64;
    let row0 = (splat.row - r).max(0);
    let row1 = (splat.row + r + 1).min(height as i64);
    let col0 = (splat.col - r).max(0);
    let col1 = (splat.col + r + 1).min(width as i64);
    if row0 >= row1 || col0 >= col1 {
        return;
    }
    for row in row0..row1 {
        let kernel_row = kernel.values.row((row - splat.row + r) as usize);
        let target = &mut electrons[row as usize * width..][col0 as usize..col1 as usize];
        let source = (col0 - splat.col + r) as usize..(col1 - splat.col + r) as usize;
        for (e, k) in target.iter_mut().zip(kernel_row.slice(ndarray::s![source])) {
            *e += splat.electrons * f64::from(*k);
        }
    }
}

/// A cached kernel: depth bin and sub-pixel offset in steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct KernelKey {
    bin: i32,
    offset_x: i32,
    offset_y: i32,
}

/// Lazily computed PSFs per depth bin and kernels per [`KernelKey`].
#[derive(Debug)]
struct PsfCache {
    camera: Camera,
    aperture: Aperture,
    model: PsfModel,
    /// Blur diameter at infinity of the full lens, working pixels.
    blur_at_infinity_px: f64,
    /// The aperture's diameter relative to the lens's (its blur's share).
    aperture_fraction: f64,
    blur_step_px: f64,
    subpixel_steps: f64,
    /// Bins allowed: the nearest dot depth to the largest below infinity.
    bins: RangeInclusive<i32>,
    limit_bytes: usize,
    bytes: usize,
    fine: HashMap<i32, FinePsf>,
    kernels: HashMap<KernelKey, Kernel>,
}

impl PsfCache {
    fn new(camera: &Camera, spec: &BankSpec, options: &RenderOptions) -> Self {
        let blur_at_infinity_px = camera.blur_diameter_px(f64::INFINITY);
        let step = options.psf_blur_step_px;
        let focus = camera.lens.focus_distance_m;
        let nearest_blur = blur_at_infinity_px * (1.0 - focus / options.min_dot_depth_m);
        // The largest bin whose blur stays below the blur at infinity, so its depth is finite.
        let farthest = (blur_at_infinity_px / step).ceil() as i32 - 1;
        let nearest = ((nearest_blur / step).round() as i32).min(0);
        Self {
            camera: *camera,
            aperture: spec.aperture.clone(),
            model: spec.psf_model,
            blur_at_infinity_px,
            aperture_fraction: spec.aperture.diameter_fraction,
            blur_step_px: step,
            subpixel_steps: f64::from(options.psf_subpixel_steps),
            bins: nearest..=farthest.max(0),
            limit_bytes: options.psf_cache_limit_bytes,
            bytes: 0,
            fine: HashMap::new(),
            kernels: HashMap::new(),
        }
    }

    /// The bin of a dot at camera-frame depth `z_m`.
    fn bin(&self, z_m: f64) -> i32 {
        let blur = self.blur_at_infinity_px * (1.0 - self.camera.lens.focus_distance_m / z_m);
        ((blur / self.blur_step_px).round() as i32).clamp(*self.bins.start(), *self.bins.end())
    }

    /// The depth every dot of `bin` is rendered at.
    fn depth_m(&self, bin: i32) -> f64 {
        let blur = f64::from(bin) * self.blur_step_px;
        self.camera.lens.focus_distance_m / (1.0 - blur / self.blur_at_infinity_px)
    }

    /// The PSF of `bin`, computed on first use.
    fn fine(&mut self, bin: i32) -> Result<&FinePsf, RenderError> {
        let depth_m = self.depth_m(bin);
        Ok(match self.fine.entry(bin) {
            Entry::Occupied(entry) => entry.into_mut(),
            Entry::Vacant(entry) => {
                let psf = fine_psf(&self.camera, &self.aperture, &self.model, depth_m)?;
                self.bytes += psf.values.len() * size_of::<f64>();
                entry.insert(psf)
            }
        })
    }

    /// Makes sure every kernel of a frame's `keys` is cached, computing the missing ones
    /// (and their bins' PSFs) in parallel. If they would take the cache over its limit,
    /// everything the frame does not use is dropped first.
    fn ensure(&mut self, keys: impl Iterator<Item = KernelKey>) -> Result<(), RenderError> {
        let frame_keys: HashSet<KernelKey> = keys.collect();
        let missing: Vec<KernelKey> = frame_keys
            .iter()
            .filter(|k| !self.kernels.contains_key(k))
            .copied()
            .collect();
        if missing.is_empty() {
            return Ok(());
        }
        let mut bins: Vec<i32> = missing
            .iter()
            .map(|k| k.bin)
            .filter(|b| !self.fine.contains_key(b))
            .collect();
        bins.sort_unstable();
        bins.dedup();
        let new_fine = bins
            .par_iter()
            .map(|&bin| {
                fine_psf(&self.camera, &self.aperture, &self.model, self.depth_m(bin))
                    .map(|psf| (bin, psf))
            })
            .collect::<Result<Vec<_>, _>>()?;
        for (bin, psf) in new_fine {
            self.bytes += psf.values.len() * size_of::<f64>();
            self.fine.insert(bin, psf);
        }
        let steps = self.subpixel_steps;
        let fine = &self.fine;
        let new_kernels: Vec<(KernelKey, Kernel)> = missing
            .par_iter()
            .filter_map(|key| {
                fine.get(&key.bin).map(|psf| {
                    let offset = (
                        f64::from(key.offset_x) / steps,
                        f64::from(key.offset_y) / steps,
                    );
                    (*key, psf.kernel(offset))
                })
            })
            .collect();
        let new_bytes: usize = new_kernels
            .iter()
            .map(|(_, k)| k.values.len() * size_of::<f32>())
            .sum();
        if self.bytes + new_bytes > self.limit_bytes {
            self.kernels.retain(|key, _| frame_keys.contains(key));
            let frame_bins: HashSet<i32> = frame_keys.iter().map(|k| k.bin).collect();
            self.fine.retain(|bin, _| frame_bins.contains(bin));
            self.bytes = self
                .fine
                .values()
                .map(|psf| psf.values.len() * size_of::<f64>())
                .chain(
                    self.kernels
                        .values()
                        .map(|k| k.values.len() * size_of::<f32>()),
                )
                .sum();
        }
        self.bytes += new_bytes;
        self.kernels.extend(new_kernels);
        Ok(())
    }

    fn kernel(&self, key: &KernelKey) -> Option<&Kernel> {
        self.kernels.get(key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adjacent_depth_bins_differ_by_the_blur_step() {
        // The bins' depths, put back through Eq. 1, step by exactly the blur step, and a
        // depth lands in the bin whose blur is nearest its own.
        let spec = BankSpec::default();
        let options = RenderOptions::default();
        let cache = PsfCache::new(&spec.camera, &spec, &options);
        let blur = |z: f64| spec.camera.blur_diameter_px(z);
        assert_eq!(cache.depth_m(0), spec.camera.lens.focus_distance_m);
        for bin in [-1500, -40, -1, 1, 2, 100, 400] {
            let (near, far) = (cache.depth_m(bin), cache.depth_m(bin + 1));
            let step = if bin < 0 {
                blur(near) - blur(far)
            } else {
                blur(far) - blur(near)
            };
            assert!((step - 0.05).abs() < 1e-9, "bin {bin}: step {step}");
        }
        for z in [0.11, 0.37, 0.5, 0.52, 1.0, 2.2, 9.9] {
            let bin = cache.bin(z);
            let off = (blur(cache.depth_m(bin)) - blur(z)).abs();
            assert!(
                off <= 0.025 + 1e-9,
                "{z} m in bin {bin}: blur off by {off} px"
            );
            assert_eq!(bin < 0, z < 0.5, "{z} m: side of focus");
        }
        // Nothing ever maps to an infinite or nearer-than-allowed depth.
        assert!(cache.depth_m(cache.bin(1e9)).is_finite());
        assert!(cache.depth_m(cache.bin(0.01)) > spec.camera.lens.focal_length_m);
    }

    #[test]
    fn a_box_projects_inside_its_bounds() {
        // Points of a box that straddles the viewer's plane project inside the bounds
        // from the viewer, and a box wholly behind has none.
        let viewer_from_world = Matrix3::identity();
        let viewer = Vector3::zeros();
        let (lo, hi) = ([-0.5, -0.2, -0.3], [0.7, 0.4, 1.5]);
        let rect = TanRect::of_bounds(&lo, &hi, &viewer_from_world, &viewer).expect("in front");
        let mut inside = 0;
        for i in 0..=20 {
            for j in 0..=20 {
                for k in 0..=20 {
                    let t = |n: i32, a: usize| lo[a] + (hi[a] - lo[a]) * f64::from(n) / 20.0;
                    let p = Vector3::new(t(i, 0), t(j, 1), t(k, 2));
                    if p.z >= VIEW_NEAR_M {
                        inside += 1;
                        assert!(
                            rect.contains((p.x / p.z, p.y / p.z)),
                            "{p:?} outside {rect:?}"
                        );
                    }
                }
            }
        }
        assert!(inside > 1000);
        // Its nearest points at z = 1 mm, 0.7 m to the right, bound it at 700.
        assert!((rect.x1 - 700.0).abs() < 1e-9 && (rect.x0 + 500.0).abs() < 1e-9);
        assert!(
            TanRect::of_bounds(
                &[0.0, 0.0, -2.0],
                &[1.0, 1.0, -0.1],
                &viewer_from_world,
                &viewer
            )
            .is_none()
        );
    }
}
