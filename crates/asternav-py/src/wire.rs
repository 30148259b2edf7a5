//! Bindings of `asternav_core::wire`: the `ANDP` depth decoder behind `asternav telemetry`,
//! the same code the runtime's encoder is tested against and `fuzz/` fuzzes.

use asternav_core::wire::{self, DEPTH_FLAG_FAILSAFE};
use ndarray::Array2;
use numpy::{IntoPyArray, PyArray2};
use pyo3::create_exception;
use pyo3::prelude::*;

use crate::AsterNavError;

create_exception!(
    _core,
    WireError,
    AsterNavError,
    "A Zenoh payload does not follow its layout (docs/telemetry.md)."
);

/// `(depth_mm, sigma_mm, sequence, capture_time_unix_ns, downsample, failsafe)`.
type DecodedDepth<'py> = (
    Bound<'py, PyArray2<u16>>,
    Bound<'py, PyArray2<u16>>,
    u64,
    u64,
    u16,
    bool,
);

/// Decodes a `<prefix>/depth` (`ANDP`) payload: the depth and sigma maps in millimetres,
/// uint16 `[height, width]`, and the header's fields. `WireError` says what is wrong.
#[pyfunction]
fn decode_depth<'py>(py: Python<'py>, payload: &[u8]) -> PyResult<DecodedDepth<'py>> {
    let (header, depth_mm, sigma_mm) =
        wire::decode_depth(payload).map_err(|e| WireError::new_err(e.reason))?;
    let shape = (usize::from(header.height), usize::from(header.width));
    let to_array = |values: Vec<u16>| {
        Array2::from_shape_vec(shape, values)
            .map(|map| map.into_pyarray(py))
            .map_err(|e| AsterNavError::new_err(format!("depth map of the wrong size: {e}")))
    };
    let meta = header.meta;
    Ok((
        to_array(depth_mm)?,
        to_array(sigma_mm)?,
        meta.sequence,
        meta.capture_time_unix_ns,
        meta.downsample,
        meta.flags & DEPTH_FLAG_FAILSAFE != 0,
    ))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("WireError", m.py().get_type::<WireError>())?;
    m.add_function(wrap_pyfunction!(decode_depth, m)?)?;
    Ok(())
}
