//! Bindings of `asternav_core::classic`: Gaussian blur, DoG, phase correlation and the
//! classical segmenter.
//!
//! Every call releases the GIL and runs on its own rayon pool (see `run_in_pool`).

use std::sync::{Mutex, PoisonError};

use asternav_core::Error;
use asternav_core::bank::BankSpec;
use asternav_core::classic::{
    BankView, Dog, DogParams, DogScales, FilterScratch, GaussianKernel, Method, PhaseCorrelator,
    SegmentOutput, SegmentParams, Segmenter, TemplateParams, Workspace, gaussian_blur_into,
};
use ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::prelude::*;

use crate::{parse_json, run_in_pool, to_py};

/// Runs `work` without the GIL on a fresh pool of `threads` threads.
fn in_pool<T: Send>(
    py: Python<'_>,
    threads: Option<usize>,
    work: impl FnOnce() -> Result<T, Error> + Send,
) -> PyResult<T> {
    py.detach(|| run_in_pool(threads, work)).map_err(to_py)
}

/// Gaussian blur, reflect-101 borders, radius ⌈3σ⌉. Returns float32.
#[pyfunction]
#[pyo3(signature = (image, sigma_px, *, threads=None))]
fn gaussian_blur<'py>(
    py: Python<'py>,
    image: PyReadonlyArray2<'py, f32>,
    sigma_px: f64,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let image = image.as_array();
    let out = in_pool(py, threads, || {
        let kernel = GaussianKernel::new(sigma_px)?;
        let mut out = Array2::zeros(image.dim());
        gaussian_blur_into(
            &kernel,
            image,
            out.view_mut(),
            &mut FilterScratch::default(),
        )?;
        Ok(out)
    })?;
    Ok(out.into_pyarray(py))
}

/// blur(σ_small) − blur(σ_large). Returns float32.
#[pyfunction]
#[pyo3(signature = (image, sigma_small_px, sigma_large_px, *, threads=None))]
fn dog<'py>(
    py: Python<'py>,
    image: PyReadonlyArray2<'py, f32>,
    sigma_small_px: f64,
    sigma_large_px: f64,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let image = image.as_array();
    let out = in_pool(py, threads, || {
        let dog = Dog::new(DogScales {
            sigma_small_px,
            sigma_large_px,
        })?;
        let mut out = Array2::zeros(image.dim());
        dog.apply_into(image, out.view_mut(), &mut Workspace::default())?;
        Ok(out)
    })?;
    Ok(out.into_pyarray(py))
}

/// The DoG scales `(σ_small, σ_large)` that detect blur circles of `blur_diameter_px`.
#[pyfunction]
fn dog_scales(blur_diameter_px: f64) -> PyResult<(f64, f64)> {
    let scales = DogScales::for_blur_diameter(blur_diameter_px, DogParams::default().scale_ratio)
        .map_err(to_py)?;
    Ok((scales.sigma_small_px, scales.sigma_large_px))
}

/// Phase correlation of two equally sized patches: `(dy, dx, score)`, where `a` is `b`
/// moved by `(dy, dx)` and `score` is the weighted mean cos(phase error), −1..1.
#[pyfunction]
#[pyo3(signature = (a, b, *, max_shift_px=None))]
fn phase_correlate(
    py: Python<'_>,
    a: PyReadonlyArray2<'_, f32>,
    b: PyReadonlyArray2<'_, f32>,
    max_shift_px: Option<usize>,
) -> PyResult<(isize, isize, f32)> {
    let (a, b) = (a.as_array(), b.as_array());
    let peak = py
        .detach(|| {
            let (h, w) = a.dim();
            PhaseCorrelator::new(h, w)?.correlate(a, b, max_shift_px)
        })
        .map_err(to_py)?;
    Ok((peak.shift_px.0, peak.shift_px.1, peak.score))
}

/// `(foreground, depth_m, confidence, score or None)` as NumPy arrays.
type SegmentArrays<'py> = (
    Bound<'py, PyArray2<bool>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<f32>>,
    Option<Bound<'py, PyArray2<f32>>>,
);

/// A classical segmenter calibrated on a bank, for a stream of frames of its size.
#[pyclass(module = "asternav._core", name = "Segmenter", frozen)]
struct PySegmenter {
    segmenter: Segmenter,
    workspace: Mutex<Workspace>,
}

#[pymethods]
impl PySegmenter {
    #[new]
    #[pyo3(signature = (
        *, z_threshold_m, depths_m, bank_images, spec_json=None, method="dog",
        known_depths_m=None, tile_px=None, max_shift_px=None, threads=None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        z_threshold_m: f64,
        depths_m: Vec<f64>,
        bank_images: PyReadonlyArray3<'_, f32>,
        spec_json: Option<&str>,
        method: &str,
        known_depths_m: Option<(f64, f64)>,
        tile_px: Option<usize>,
        max_shift_px: Option<usize>,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        let spec: Option<BankSpec> = spec_json
            .map(|text| parse_json("bank spec", Some(text)))
            .transpose()?;
        let defaults = TemplateParams::default();
        let params = SegmentParams {
            method: Method::from_name(method).map_err(to_py)?,
            template: TemplateParams {
                tile_px: tile_px.unwrap_or(defaults.tile_px),
                max_shift_px: max_shift_px.unwrap_or(defaults.max_shift_px),
            },
            known_depths_m: known_depths_m.map(|(near, far)| [near, far]),
            ..SegmentParams::default()
        };
        let images = bank_images.as_array();
        let segmenter = in_pool(py, threads, || {
            let bank = BankView::new(&depths_m, images, spec.as_ref())?;
            Segmenter::new(&bank, z_threshold_m, &params)
        })?;
        Ok(Self {
            segmenter,
            workspace: Mutex::new(Workspace::default()),
        })
    }

    /// Segments one frame of the bank's size.
    #[pyo3(signature = (image, *, threads=None))]
    fn segment<'py>(
        &self,
        py: Python<'py>,
        image: PyReadonlyArray2<'py, f32>,
        threads: Option<usize>,
    ) -> PyResult<SegmentArrays<'py>> {
        let image = image.as_array();
        let out: SegmentOutput = in_pool(py, threads, || {
            // The workspace is scratch only, so one a panicking call left behind is as
            // good as any.
            let mut ws = self
                .workspace
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            let mut out = self.segmenter.new_output();
            self.segmenter.segment_into(image, &mut ws, &mut out)?;
            Ok(out)
        })?;
        Ok((
            out.foreground.into_pyarray(py),
            out.estimate.depth_m.into_pyarray(py),
            out.estimate.confidence.into_pyarray(py),
            out.score.map(|s| s.into_pyarray(py)),
        ))
    }
}

/// Adds the classical path's functions and classes to `_core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(gaussian_blur, m)?)?;
    m.add_function(wrap_pyfunction!(dog, m)?)?;
    m.add_function(wrap_pyfunction!(dog_scales, m)?)?;
    m.add_function(wrap_pyfunction!(phase_correlate, m)?)?;
    m.add_class::<PySegmenter>()?;
    Ok(())
}
