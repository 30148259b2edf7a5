//! `asternav._core`: the thin Python face of `asternav-core`.
//!
//! Each function converts its arguments (configs arrive as JSON text, arrays as NumPy),
//! releases the GIL for heavy work, calls the core, and converts back. Large arrays move
//! into NumPy without a copy. Core errors become `AsterNavError` subclasses.

// PyO3 extracts arguments as owned values, and `map_err` takes error converters by value.
#![allow(clippy::needless_pass_by_value)]

mod classic;
mod synth;
mod wire;

use std::path::PathBuf;

use asternav_core::Error;
use asternav_core::bank::{BankManifest, BankSpec, PsfBank};
use asternav_core::optics::{Aperture, Camera, Projector, PsfModel, psf_kernel};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray3};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

create_exception!(
    _core,
    AsterNavError,
    PyValueError,
    "Base class of every error raised by asternav._core."
);
create_exception!(
    _core,
    ConfigError,
    AsterNavError,
    "A parameter or configuration document is invalid."
);
create_exception!(
    _core,
    BankError,
    AsterNavError,
    "A PSF bank, an image file or its folder is unreadable or malformed."
);

pub(crate) fn to_py(err: Error) -> PyErr {
    match err {
        Error::InvalidParameter { .. } | Error::InvalidConfig { .. } => {
            ConfigError::new_err(err.to_string())
        }
        Error::Io { .. } | Error::Bank { .. } | Error::Image { .. } => {
            BankError::new_err(err.to_string())
        }
    }
}

pub(crate) fn parse_json<T: serde::de::DeserializeOwned + Default>(
    what: &'static str,
    json: Option<&str>,
) -> PyResult<T> {
    json.map_or_else(
        || Ok(T::default()),
        |text| {
            serde_json::from_str(text).map_err(|e| {
                to_py(Error::InvalidConfig {
                    what,
                    reason: e.to_string(),
                })
            })
        },
    )
}

pub(crate) fn parse_manifest(json: &str) -> PyResult<BankManifest> {
    serde_json::from_str(json).map_err(|e| {
        to_py(Error::InvalidConfig {
            what: "bank manifest",
            reason: e.to_string(),
        })
    })
}

/// Runs `work` on a rayon pool of `threads` threads (`None`: `RAYON_NUM_THREADS`, else every
/// core) built for this call. A pool per call costs a thread start, tens of microseconds,
/// and no worker thread outlives the call, so a process forked afterwards (a PyTorch
/// DataLoader worker) never inherits a pool whose threads are gone.
pub(crate) fn run_in_pool<T: Send>(
    threads: Option<usize>,
    work: impl FnOnce() -> asternav_core::Result<T> + Send,
) -> asternav_core::Result<T> {
    if threads == Some(0) {
        return Err(Error::invalid(
            "threads",
            "must be >= 1 (or None for RAYON_NUM_THREADS, else every core)",
        ));
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
        .map_err(|e| Error::invalid("threads", format!("cannot start the pool: {e}")))?;
    pool.install(work)
}

pub(crate) fn to_json(value: &impl serde::Serialize) -> PyResult<String> {
    serde_json::to_string(value)
        .map_err(|e| AsterNavError::new_err(format!("cannot serialise: {e}")))
}

/// JSON of the defaults: camera (lens and sensor), projector and bank depths.
#[pyfunction]
fn default_config_json() -> PyResult<String> {
    to_json(&serde_json::json!({
        "camera": Camera::default(),
        "projector": Projector::default(),
        "bank_depths_m": asternav_core::bank::default_depths_m(),
    }))
}

/// Blur-circle diameter (paper Eq. 1) in working pixels at depth `z_m`.
#[pyfunction]
#[pyo3(signature = (z_m, camera_json=None))]
fn blur_diameter_px(z_m: f64, camera_json: Option<&str>) -> PyResult<f64> {
    let camera: Camera = parse_json("camera config", camera_json)?;
    camera.validate().map_err(to_py)?;
    if z_m.is_nan() || z_m <= 0.0 {
        return Err(ConfigError::new_err(format!(
            "invalid z_m: must be > 0, got {z_m}"
        )));
    }
    Ok(camera.blur_diameter_px(z_m))
}

/// The centred PSF kernel at depth `z_m`, energy-normalised, float32.
#[pyfunction]
#[pyo3(signature = (z_m, aperture, model, camera_json=None))]
fn psf<'py>(
    py: Python<'py>,
    z_m: f64,
    aperture: &str,
    model: &str,
    camera_json: Option<&str>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let camera: Camera = parse_json("camera config", camera_json)?;
    let aperture = Aperture::from_spec(aperture, camera.lens.f_number).map_err(to_py)?;
    let model = PsfModel::from_name(model).map_err(to_py)?;
    let kernel = py
        .detach(|| psf_kernel(&camera, &aperture, &model, z_m))
        .map_err(to_py)?;
    Ok(kernel.values.into_pyarray(py))
}

/// The centred PSF at `z_m` for a bank spec (as recorded in a simulated bank's manifest).
#[pyfunction]
fn spec_psf<'py>(
    py: Python<'py>,
    spec_json: &str,
    z_m: f64,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let spec: BankSpec = parse_json("bank spec", Some(spec_json))?;
    let kernel = py
        .detach(|| psf_kernel(&spec.camera, &spec.aperture, &spec.psf_model, z_m))
        .map_err(to_py)?;
    Ok(kernel.values.into_pyarray(py))
}

/// Renders a PSF bank. Returns `(manifest_json, images)` with images `[n, H, W]` float32.
#[pyfunction]
#[pyo3(signature = (*, aperture, model, depths_m, camera_json=None, projector_json=None, wall_albedo=1.0))]
fn simulate_bank<'py>(
    py: Python<'py>,
    aperture: &str,
    model: &str,
    depths_m: Vec<f64>,
    camera_json: Option<&str>,
    projector_json: Option<&str>,
    wall_albedo: f64,
) -> PyResult<(String, Bound<'py, PyArray3<f32>>)> {
    let camera: Camera = parse_json("camera config", camera_json)?;
    let projector: Projector = parse_json("projector config", projector_json)?;
    let spec = BankSpec {
        aperture: Aperture::from_spec(aperture, camera.lens.f_number).map_err(to_py)?,
        psf_model: PsfModel::from_name(model).map_err(to_py)?,
        camera,
        projector,
        depths_m,
        wall_albedo,
    };
    let bank = py.detach(|| PsfBank::simulate(&spec)).map_err(to_py)?;
    into_python(py, bank)
}

/// Loads and validates a bank folder. Returns `(manifest_json, images)`.
#[pyfunction]
fn load_bank<'py>(py: Python<'py>, path: PathBuf) -> PyResult<(String, Bound<'py, PyArray3<f32>>)> {
    let bank = py.detach(|| PsfBank::load(&path)).map_err(to_py)?;
    into_python(py, bank)
}

/// Validates a user's bank folder and fills in its manifest's size and hash.
/// Returns the completed manifest JSON.
#[pyfunction]
fn import_bank(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    let bank = py
        .detach(|| {
            let bank = PsfBank::load(&path)?;
            bank.write_manifest_in(&path)?;
            Ok::<_, Error>(bank)
        })
        .map_err(to_py)?;
    to_json(&bank.manifest)
}

/// Writes a bank (manifest JSON plus images) to `path`. Returns the manifest written.
#[pyfunction]
#[pyo3(signature = (path, manifest_json, images, *, overwrite=false))]
fn save_bank(
    py: Python<'_>,
    path: PathBuf,
    manifest_json: &str,
    images: PyReadonlyArray3<'_, f32>,
    overwrite: bool,
) -> PyResult<String> {
    let manifest = parse_manifest(manifest_json)?;
    let images = images.as_array().to_owned();
    let bank = py
        .detach(|| {
            let bank = PsfBank::from_parts(manifest, images)?;
            bank.save(&path, overwrite)?;
            Ok::<_, Error>(bank)
        })
        .map_err(to_py)?;
    to_json(&bank.manifest)
}

fn into_python(py: Python<'_>, bank: PsfBank) -> PyResult<(String, Bound<'_, PyArray3<f32>>)> {
    let manifest = to_json(&bank.manifest)?;
    Ok((manifest, bank.images.into_pyarray(py)))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("AsterNavError", py.get_type::<AsterNavError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("BankError", py.get_type::<BankError>())?;
    m.add_function(wrap_pyfunction!(default_config_json, m)?)?;
    m.add_function(wrap_pyfunction!(blur_diameter_px, m)?)?;
    m.add_function(wrap_pyfunction!(psf, m)?)?;
    m.add_function(wrap_pyfunction!(spec_psf, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_bank, m)?)?;
    m.add_function(wrap_pyfunction!(load_bank, m)?)?;
    m.add_function(wrap_pyfunction!(import_bank, m)?)?;
    m.add_function(wrap_pyfunction!(save_bank, m)?)?;
    classic::register(m)?;
    synth::register(m)?;
    wire::register(m)?;
    Ok(())
}
