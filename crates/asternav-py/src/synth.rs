//! Bindings of `asternav-core::synth`: a prepared generator whose batches land in NumPy.
//!
//! Work runs on a rayon pool built for the call (see `run_in_pool`), which keeps forked
//! DataLoader workers safe. The per-thread working memory is kept between
//! calls behind a mutex that is only ever *tried*: a concurrent caller, or a child forked
//! while the parent held it, gets fresh memory instead of waiting.

use std::sync::Mutex;

use asternav_core::bank::PsfBank;
use asternav_core::synth::{Generator, SampleRecord, Scratch, SynthConfig};
use asternav_core::{Error, Result};
use ndarray::Array4;
use numpy::{IntoPyArray, PyArray4, PyReadwriteArray4};
use pyo3::prelude::*;

use crate::{ConfigError, parse_manifest, run_in_pool, to_json, to_py};

/// Memory reused from call to call.
#[derive(Default)]
struct Workspace {
    scratch: Vec<Scratch>,
    records: Vec<SampleRecord>,
}

/// A synthetic-data generator prepared for one bank and config.
#[pyclass(name = "Generator", module = "asternav._core", frozen)]
pub struct PyGenerator {
    generator: Generator,
    workspace: Mutex<Workspace>,
}

type Batch<'py> = (
    Bound<'py, PyArray4<f32>>,
    Bound<'py, PyArray4<f32>>,
    Bound<'py, PyArray4<bool>>,
    Option<String>,
);

/// Which samples a call generates.
#[derive(Clone, Copy)]
enum Selection<'a> {
    /// `start .. start + count`.
    Range { start: u64, count: usize },
    /// These indices, in this order.
    Indices(&'a [u64]),
}

impl Selection<'_> {
    fn count(self) -> usize {
        match self {
            Self::Range { count, .. } => count,
            Self::Indices(indices) => indices.len(),
        }
    }
}

impl PyGenerator {
    /// Generates `selection` of `seed` into the given slices; returns the sample records
    /// as JSON when `with_records`.
    #[allow(clippy::too_many_arguments)]
    fn fill(
        &self,
        seed: u64,
        selection: Selection<'_>,
        image: &mut [f32],
        depth: &mut [f32],
        valid: &mut [bool],
        threads: Option<usize>,
        with_records: bool,
    ) -> Result<Option<String>> {
        let mut fresh = Workspace::default();
        let mut held = self.workspace.try_lock().ok();
        let workspace = held.as_deref_mut().unwrap_or(&mut fresh);
        workspace
            .records
            .resize_with(selection.count(), SampleRecord::default);
        let Workspace { scratch, records } = workspace;
        run_in_pool(threads, || match selection {
            Selection::Indices(indices) => self
                .generator
                .generate_indices_into(seed, indices, image, depth, valid, records, scratch),
            Selection::Range { start, .. } => self
                .generator
                .generate_into(seed, start, image, depth, valid, records, scratch),
        })?;
        with_records
            .then(|| {
                serde_json::to_string(&records)
                    .map_err(|e| Error::invalid("records", format!("cannot serialise: {e}")))
            })
            .transpose()
    }

    fn new_batch<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        selection: Selection<'_>,
        threads: Option<usize>,
        with_records: bool,
    ) -> PyResult<Batch<'py>> {
        let (height, width) = self.generator.size_px();
        let shape = (selection.count(), 1, height, width);
        let mut image = Array4::<f32>::zeros(shape);
        let mut depth = Array4::<f32>::zeros(shape);
        let mut valid = Array4::from_elem(shape, false);
        let records = py
            .detach(|| {
                let contiguous = "freshly allocated arrays are contiguous";
                self.fill(
                    seed,
                    selection,
                    image
                        .as_slice_mut()
                        .ok_or_else(|| Error::invalid("image", contiguous))?,
                    depth
                        .as_slice_mut()
                        .ok_or_else(|| Error::invalid("depth", contiguous))?,
                    valid
                        .as_slice_mut()
                        .ok_or_else(|| Error::invalid("valid", contiguous))?,
                    threads,
                    with_records,
                )
            })
            .map_err(to_py)?;
        Ok((
            image.into_pyarray(py),
            depth.into_pyarray(py),
            valid.into_pyarray(py),
            records,
        ))
    }
}

#[pymethods]
impl PyGenerator {
    /// Prepares a generator for the bank `(manifest_json, images)` and a synth config
    /// (JSON; `None` = the training default).
    #[new]
    #[pyo3(signature = (manifest_json, images, config_json=None))]
    fn new(
        py: Python<'_>,
        manifest_json: &str,
        images: numpy::PyReadonlyArray3<'_, f32>,
        config_json: Option<&str>,
    ) -> PyResult<Self> {
        let manifest = parse_manifest(manifest_json)?;
        let config = config_json
            .map_or_else(|| Ok(SynthConfig::default()), SynthConfig::from_json)
            .map_err(to_py)?;
        let images = images.as_array().to_owned();
        let generator = py
            .detach(|| Generator::new(PsfBank::from_parts(manifest, images)?, &config))
            .map_err(to_py)?;
        Ok(Self {
            generator,
            workspace: Mutex::new(Workspace::default()),
        })
    }

    /// The full config in effect, JSON (defaults filled in).
    #[getter]
    fn config_json(&self) -> PyResult<String> {
        to_json(self.generator.config())
    }

    /// Output `(height, width)`, pixels.
    #[getter]
    fn size(&self) -> (usize, usize) {
        self.generator.size_px()
    }

    /// SHA-256 of the reference folder's images as prepared; `None` for built-in sources.
    #[getter]
    fn reference_sha256(&self) -> Option<String> {
        self.generator.reference_sha256()
    }

    /// Samples `start .. start + count` of `seed` as new arrays `(image, depth, valid,
    /// records_json)`, `[count, 1, H, W]`; `records_json` only when `records` is true.
    #[pyo3(signature = (*, seed, start, count, threads=None, records=false))]
    fn generate<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        start: u64,
        count: usize,
        threads: Option<usize>,
        records: bool,
    ) -> PyResult<Batch<'py>> {
        self.new_batch(
            py,
            seed,
            Selection::Range { start, count },
            threads,
            records,
        )
    }

    /// The samples `indices` of `seed`, in that order, as [`PyGenerator::generate`] does.
    #[pyo3(signature = (*, seed, indices, threads=None, records=false))]
    fn generate_indices<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        indices: Vec<u64>,
        threads: Option<usize>,
        records: bool,
    ) -> PyResult<Batch<'py>> {
        self.new_batch(py, seed, Selection::Indices(&indices), threads, records)
    }

    /// Samples `start .. start + N` of `seed` into caller-owned C-contiguous arrays
    /// `[N, 1, H, W]` (float32, float32, bool): no allocation in steady state. Returns the
    /// sample records as JSON when `records` is true.
    #[pyo3(signature = (image, depth, valid, *, seed, start, threads=None, records=false))]
    #[allow(clippy::too_many_arguments)]
    fn generate_into(
        &self,
        py: Python<'_>,
        mut image: PyReadwriteArray4<'_, f32>,
        mut depth: PyReadwriteArray4<'_, f32>,
        mut valid: PyReadwriteArray4<'_, bool>,
        seed: u64,
        start: u64,
        threads: Option<usize>,
        records: bool,
    ) -> PyResult<Option<String>> {
        let (height, width) = self.generator.size_px();
        let count = image.as_array().dim().0;
        for (name, dim) in [
            ("image", image.as_array().dim()),
            ("depth", depth.as_array().dim()),
            ("valid", valid.as_array().dim()),
        ] {
            if dim != (count, 1, height, width) {
                return Err(ConfigError::new_err(format!(
                    "invalid {name}: shape {dim:?}, expected ({count}, 1, {height}, {width})"
                )));
            }
        }
        let contiguous =
            |name| ConfigError::new_err(format!("invalid {name}: array must be C-contiguous"));
        let image = image.as_slice_mut().map_err(|_| contiguous("image"))?;
        let depth = depth.as_slice_mut().map_err(|_| contiguous("depth"))?;
        let valid = valid.as_slice_mut().map_err(|_| contiguous("valid"))?;
        let selection = Selection::Range { start, count };
        py.detach(|| self.fill(seed, selection, image, depth, valid, threads, records))
            .map_err(to_py)
    }
}

/// JSON of a synth config preset: `"default"` (training) or `"paper"`.
#[pyfunction]
fn synth_config_json(preset: &str) -> PyResult<String> {
    let config = match preset {
        "default" => SynthConfig::default(),
        "paper" => SynthConfig::paper(),
        other => {
            return Err(ConfigError::new_err(format!(
                "invalid preset: {other:?}, expected \"default\" or \"paper\""
            )));
        }
    };
    to_json(&config)
}

/// Adds the generator bindings to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyGenerator>()?;
    m.add_function(wrap_pyfunction!(synth_config_json, m)?)?;
    m.add("FAR_DEPTH_M", asternav_core::synth::FAR_DEPTH_M)?;
    Ok(())
}
