//! [`SynthConfig`]: every knob of the generator, with its unit and range. The config is
//! what a dataset manifest records, so every randomisation is a field here and can be
//! switched off (a range of one value, a probability of 0, or a `false`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Where the reference image I_ref (the dim ambient scene behind the dots) comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ReferenceSource {
    /// No reference: I_ref = 0 (total darkness apart from the dots).
    None,
    /// Seeded procedural textures drawn per sample (value noise, random rectangles,
    /// gradients); needs no download.
    Procedural,
    /// Grayscale PNGs (8- or 16-bit) in a folder, read once in name order, resized to
    /// cover the working size and centre-cropped; each sample picks one and may flip it.
    /// The folder's content is part of what defines a sample.
    Folder {
        /// The folder of PNGs.
        path: PathBuf,
    },
}

/// Configuration of the synthetic-data generator (paper §II-A, Eq. 3 and 4, plus the
/// domain randomisations of issue 3).
///
/// Ranges are `[min, max]`, inclusive, drawn uniformly per sample unless a field says
/// otherwise; `[x, x]` fixes a value. Intensities are linear sensor units (0 = black
/// level, 1 = white level, see [`crate::optics::Sensor::linear_from_dn`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Output width, working pixels; `None` = the bank's width. At most the bank's width.
    pub width_px: Option<u32>,
    /// Output height, working pixels; `None` = the bank's height. At most the bank's.
    pub height_px: Option<u32>,
    /// Number of polygons per sample, `[min, max]`, integers, 0..=[`MAX_POLYGONS`].
    pub polygon_count: [u32; 2],
    /// Vertices per polygon, `[min, max]`, integers, 3..=[`MAX_VERTICES`].
    pub vertex_count: [u32; 2],
    /// Diameter of a polygon's circumscribed circle as a fraction of the image height,
    /// `[min, max]`, in (0, 4].
    pub polygon_size_frac: [f64; 2],
    /// Probability that a polygon is concave (star-shaped about its centre), 0..=1.
    /// Otherwise it is convex (vertices on a circle at sorted random angles).
    pub concave_prob: f64,
    /// Smallest vertex radius of a concave polygon, as a fraction of its circumradius,
    /// in (0, 1).
    pub concave_min_radius_frac: f64,
    /// Probability that the background M_0 is "far / no return" (no dots, depth
    /// [`super::FAR_DEPTH_M`], `valid` false), 0..=1. Otherwise it takes a bank plane drawn
    /// like a polygon's, which may be nearer than the polygons (the paper's gap case).
    pub background_far_prob: f64,
    /// Probability that a layer takes a continuous depth between two adjacent planes
    /// (image and depth interpolated linearly) instead of a bank plane, 0..=1.
    pub continuous_depth_prob: f64,
    /// Reflectivity α of a layer (multiplies its bank crop), `[min, max]`, in (0, 4].
    pub alpha: [f64; 2],
    /// Draw α log-uniformly (uniform in ln α) instead of uniformly, so that dark matte
    /// surfaces are as common per octave as bright ones.
    pub alpha_log_uniform: bool,
    /// Weight w_ref of the reference image, `[min, max]`, in [0, 1]. The default keeps
    /// the ambient scene at most about as bright as a white wall's dot peaks at the far
    /// end of the bank (≈ 0.016 at 2.5 m for the paper's camera); real ambient light in
    /// the dark (1 mlux to 0.1 lux) is far dimmer still.
    pub w_ref: [f64; 2],
    /// Standard deviation of the added Gaussian noise, linear units, `[min, max]`, in
    /// [0, 0.5].
    pub gaussian_sigma: [f64; 2],
    /// Apply the bank camera's shot and read noise and 12-bit quantisation
    /// ([`crate::optics::Sensor::expose`]) before the Gaussian noise.
    pub sensor_noise: bool,
    /// Laser-power factor on the dot terms α·I only, log-uniform, `[min, max]`, in
    /// (0, 100].
    pub laser_gain: [f64; 2],
    /// Exposure factor on the whole expected image (dots and reference), log-uniform,
    /// `[min, max]`, in (0, 100].
    pub exposure_gain: [f64; 2],
    /// Probability that a dot of a layer's crop is removed, 0..=1 (per dot, per layer).
    pub dot_dropout_prob: f64,
    /// Vignetting strength v, `[min, max]`, in [0, 1]: the image is multiplied by
    /// 1 − v·r², with r = 1 at the image corners.
    pub vignetting: [f64; 2],
    /// Expected fraction of hot pixels per sample, 0..=0.01; a hot pixel reads a value
    /// uniform in [0.25, 1] after the sensor noise.
    pub hot_pixel_rate: f64,
    /// Radius of the box filter that softens each layer's mask, pixels, `[min, max]`, in
    /// [0, 32]; drawn per sample and rounded to an integer; 0 = hard edges.
    pub soft_edge_px: [f64; 2],
    /// Shift each layer's bank crop by a random offset (wrapping around the bank image),
    /// so dot positions carry no depth information. Off: the crop is the bank image's
    /// top-left corner.
    pub random_crop: bool,
    /// Mirror each layer's crop horizontally and vertically at random. Only valid for a
    /// mirror-symmetric aperture (the Levin mask is), since mirroring also mirrors the
    /// PSF; checked when the bank records its aperture.
    pub random_flips: bool,
    /// The reference image source.
    pub reference: ReferenceSource,
}

/// Most polygons one sample may hold.
pub const MAX_POLYGONS: u32 = 64;
/// Most vertices one polygon may have.
pub const MAX_VERTICES: u32 = 256;

impl Default for SynthConfig {
    /// The training default: the paper's generator with every domain randomisation on.
    fn default() -> Self {
        Self {
            width_px: None,
            height_px: None,
            polygon_count: [1, 6],
            vertex_count: [3, 12],
            polygon_size_frac: [0.15, 0.9],
            concave_prob: 0.5,
            concave_min_radius_frac: 0.35,
            background_far_prob: 0.3,
            continuous_depth_prob: 0.0,
            alpha: [0.05, 1.0],
            alpha_log_uniform: true,
            w_ref: [0.0, 0.02],
            gaussian_sigma: [0.0005, 0.005],
            sensor_noise: true,
            laser_gain: [0.5, 2.0],
            exposure_gain: [0.5, 2.0],
            dot_dropout_prob: 0.1,
            vignetting: [0.0, 0.4],
            hot_pixel_rate: 1e-4,
            soft_edge_px: [0.0, 2.0],
            random_crop: true,
            random_flips: true,
            reference: ReferenceSource::Procedural,
        }
    }
}

impl SynthConfig {
    /// The paper's generator without the randomisations beyond it: hard edges, no
    /// dropout, vignetting, hot pixels, flips or gains, α uniform in [0.3, 1], Gaussian
    /// noise only. Random crops stay on (the paper's "random crops").
    pub fn paper() -> Self {
        Self {
            alpha: [0.3, 1.0],
            alpha_log_uniform: false,
            sensor_noise: false,
            laser_gain: [1.0, 1.0],
            exposure_gain: [1.0, 1.0],
            dot_dropout_prob: 0.0,
            vignetting: [0.0, 0.0],
            hot_pixel_rate: 0.0,
            soft_edge_px: [0.0, 0.0],
            random_flips: false,
            ..Self::default()
        }
    }

    /// Parses a JSON config; absent fields take their defaults, unknown fields are errors.
    pub fn from_json(text: &str) -> Result<Self> {
        let config: Self = serde_json::from_str(text).map_err(|e| Error::InvalidConfig {
            what: "synth config",
            reason: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every field against its documented range; the error names the field.
    pub fn validate(&self) -> Result<()> {
        for (name, size) in [("width_px", self.width_px), ("height_px", self.height_px)] {
            if size == Some(0) {
                return Err(Error::invalid(
                    name,
                    "must be > 0 (or absent for the bank's)",
                ));
            }
        }
        int_range("polygon_count", self.polygon_count, 0, MAX_POLYGONS)?;
        int_range("vertex_count", self.vertex_count, 3, MAX_VERTICES)?;
        range("polygon_size_frac", self.polygon_size_frac, 0.0, 4.0, false)?;
        probability("concave_prob", self.concave_prob)?;
        let r = self.concave_min_radius_frac;
        if !(r > 0.0 && r < 1.0) {
            return Err(Error::invalid(
                "concave_min_radius_frac",
                format!("must be in (0, 1), got {r}"),
            ));
        }
        probability("background_far_prob", self.background_far_prob)?;
        probability("continuous_depth_prob", self.continuous_depth_prob)?;
        range("alpha", self.alpha, 0.0, 4.0, false)?;
        range("w_ref", self.w_ref, 0.0, 1.0, true)?;
        range("gaussian_sigma", self.gaussian_sigma, 0.0, 0.5, true)?;
        range("laser_gain", self.laser_gain, 0.0, 100.0, false)?;
        range("exposure_gain", self.exposure_gain, 0.0, 100.0, false)?;
        probability("dot_dropout_prob", self.dot_dropout_prob)?;
        range("vignetting", self.vignetting, 0.0, 1.0, true)?;
        let rate = self.hot_pixel_rate;
        if !(0.0..=0.01).contains(&rate) {
            return Err(Error::invalid(
                "hot_pixel_rate",
                format!("must be in [0, 0.01], got {rate}"),
            ));
        }
        range("soft_edge_px", self.soft_edge_px, 0.0, 32.0, true)?;
        if let ReferenceSource::Folder { path } = &self.reference
            && path.as_os_str().is_empty()
        {
            return Err(Error::invalid("reference", "folder path is empty"));
        }
        Ok(())
    }
}

fn probability(name: &'static str, p: f64) -> Result<()> {
    if (0.0..=1.0).contains(&p) {
        Ok(())
    } else {
        Err(Error::invalid(
            name,
            format!("is a probability, must be in [0, 1], got {p}"),
        ))
    }
}

/// `[lo, hi]` with `min ≤ lo ≤ hi ≤ max` (`min < lo` unless `min_inclusive`).
fn range(
    name: &'static str,
    [lo, hi]: [f64; 2],
    min: f64,
    max: f64,
    min_inclusive: bool,
) -> Result<()> {
    let low_ok = if min_inclusive { lo >= min } else { lo > min };
    if !(lo.is_finite() && hi.is_finite() && low_ok && lo <= hi && hi <= max) {
        let open = if min_inclusive { "[" } else { "(" };
        return Err(Error::invalid(
            name,
            format!(
                "must be [min, max] with min <= max inside {open}{min}, {max}], got [{lo}, {hi}]"
            ),
        ));
    }
    Ok(())
}

fn int_range(name: &'static str, [lo, hi]: [u32; 2], min: u32, max: u32) -> Result<()> {
    if !(min <= lo && lo <= hi && hi <= max) {
        return Err(Error::invalid(
            name,
            format!("must be [min, max] with min <= max inside [{min}, {max}], got [{lo}, {hi}]"),
        ));
    }
    Ok(())
}
