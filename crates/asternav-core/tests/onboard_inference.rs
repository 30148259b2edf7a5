//! The onboard inference against the export's reference outputs (torch on held-out frames,
//! which ONNX Runtime in Python matched at export), and its refusals: a missing library,
//! model or provider, and a model made for another camera.
#![cfg(feature = "onboard")]
// Test helpers panic on setup failures by design.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use asternav_core::bank::{BankSpec, PsfBank};
use asternav_core::depth::DepthMap;
use asternav_core::onboard::config::{PerceptionConfig, Provider};
use asternav_core::onboard::inference::{CameraFacts, InferenceError, OnnxDepth, find_onnxruntime};
use asternav_core::optics::Aperture;
use ndarray::{Array4, s};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Reads a little-endian float32 C-order `.npy` (what `numpy.save` writes for the reference).
fn read_npy_f32(path: &Path) -> Array4<f32> {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{}", path.display());
    let header_len = usize::from(u16::from_le_bytes([bytes[8], bytes[9]]));
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    assert!(
        header.contains("'descr': '<f4'") && header.contains("'fortran_order': False"),
        "{header}"
    );
    let shape_text = header
        .split("'shape': (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap();
    let shape: Vec<usize> = shape_text
        .split(',')
        .filter(|t| !t.trim().is_empty())
        .map(|t| t.trim().parse().unwrap())
        .collect();
    let data: Vec<f32> = bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Array4::from_shape_vec((shape[0], shape[1], shape[2], shape[3]), data).unwrap()
}

fn shipped_model() -> PerceptionConfig {
    PerceptionConfig {
        model: repo().join("models/asternet-lite.onnx"),
        threads: 1,
        ..PerceptionConfig::default()
    }
}

fn default_bank() -> PsfBank {
    PsfBank::simulate(&BankSpec::default()).unwrap()
}

#[test]
fn rust_inference_matches_the_export_reference() {
    // The default bank simulated in Rust is the one the shipped model was trained on
    // (`require_bank_match` is on), so the default config runs the shipped model as-is.
    let bank = default_bank();
    let mut model = OnnxDepth::open(&shipped_model(), &CameraFacts::of(&bank)).unwrap();
    let reference = repo().join("models/asternet-lite.reference");
    let images = read_npy_f32(&reference.join("image.npy"));
    let depths = read_npy_f32(&reference.join("depth.npy"));
    let log_variances = read_npy_f32(&reference.join("log_variance.npy"));
    let (_, _, height, width) = images.dim();
    let mut out = DepthMap::zeros(height, width);
    for k in 0..images.dim().0 {
        model
            .estimate(&images.slice(s![k, 0, .., ..]), &mut out)
            .unwrap();
        let depth_error = out
            .depth_m
            .iter()
            .zip(depths.slice(s![k, 0, .., ..]).iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0_f32, f32::max);
        // sigma = exp(log_variance / 2): compare in the network's own log space.
        let log_variance_error = out
            .sigma_m
            .iter()
            .zip(log_variances.slice(s![k, 0, .., ..]).iter())
            .map(|(sigma, lv)| (2.0 * sigma.ln() - lv).abs())
            .fold(0.0_f32, f32::max);
        assert!(
            depth_error <= 1e-4,
            "frame {k}: depth differs by {depth_error} m"
        );
        assert!(
            log_variance_error <= 1e-3,
            "frame {k}: log variance differs by {log_variance_error}"
        );
    }
    let wrong = ndarray::Array2::<f32>::zeros((height, width + 1));
    let err = model.estimate(&wrong.view(), &mut out).unwrap_err();
    assert!(matches!(err, InferenceError::FrameSize { .. }), "{err}");
}

#[test]
fn a_model_for_another_camera_is_refused() {
    let mut open_bank = default_bank();
    let spec = open_bank.manifest.spec.as_mut().unwrap();
    spec.aperture = Aperture::from_spec("open", spec.camera.lens.f_number).unwrap();
    let facts = CameraFacts::of(&open_bank);
    let err = OnnxDepth::open(&shipped_model(), &facts)
        .unwrap_err()
        .to_string();
    assert!(err.contains("coded aperture, the camera has open"), "{err}");

    let mut other_bank = CameraFacts::of(&default_bank());
    other_bank.bank_sha256 = "0".repeat(64);
    let err = OnnxDepth::open(&shipped_model(), &other_bank)
        .unwrap_err()
        .to_string();
    assert!(err.contains("bank_sha256"), "{err}");
    let lenient = PerceptionConfig {
        require_bank_match: false,
        ..shipped_model()
    };
    OnnxDepth::open(&lenient, &other_bank).unwrap();

    let mut smaller = CameraFacts::of(&default_bank());
    smaller.width_px = 320;
    let err = OnnxDepth::open(&shipped_model(), &smaller)
        .unwrap_err()
        .to_string();
    assert!(err.contains("384x288") && err.contains("320x288"), "{err}");
}

#[test]
fn missing_files_and_providers_get_clear_errors() {
    let facts = CameraFacts::of(&default_bank());
    let missing_model = PerceptionConfig {
        model: repo().join("models/nope.onnx"),
        ..shipped_model()
    };
    let err = OnnxDepth::open(&missing_model, &facts)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("nope.onnx") && err.contains("no such file"),
        "{err}"
    );

    let err = find_onnxruntime(Some(Path::new("/nonexistent/libonnxruntime.so")))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("/nonexistent/libonnxruntime.so") && err.contains("does not exist"),
        "{err}"
    );

    let not_a_model = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(not_a_model.path(), b"not an onnx file").unwrap();
    let garbage = PerceptionConfig {
        model: not_a_model.path().to_path_buf(),
        ..shipped_model()
    };
    let err = OnnxDepth::open(&garbage, &facts).unwrap_err();
    assert!(matches!(err, InferenceError::Model { .. }), "{err}");

    // The PyPI wheel is CPU-only: asking for CUDA must fail, not fall back to the CPU.
    let cuda = PerceptionConfig {
        provider: Provider::Cuda,
        ..shipped_model()
    };
    let err = OnnxDepth::open(&cuda, &facts).unwrap_err();
    assert!(
        matches!(
            err,
            InferenceError::Provider {
                provider: "cuda",
                ..
            }
        ),
        "{err}"
    );
}
