//! Depth perception on board: AsterNet in ONNX Runtime (loaded at run time through `ort`'s
//! `load-dynamic`) and the classical DoG segmentation as the alternative backend.
//!
//! This module owns finding and loading `libonnxruntime`, choosing the execution provider
//! (never silently falling back to the CPU), refusing a model whose metadata does not match
//! the camera's calibration, and running either backend into preallocated outputs.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::mpsc;
use std::time::Duration;

use ndarray::{Array2, ArrayView2};
use ort::ep::{self, ExecutionProvider};
use ort::session::{IoBinding, Session};
use ort::value::Tensor;

use super::config::{Backend, PerceptionConfig, Provider};
use crate::bank::PsfBank;
use crate::classic::{
    BankView, DogParams, Method, SegmentOutput, SegmentParams, Segmenter, Workspace,
};
use crate::depth::DepthMap;

/// Why perception could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    /// No `libonnxruntime` was found or it could not be loaded.
    #[error("ONNX Runtime library: {0}")]
    Library(String),
    /// The model file is missing or ONNX Runtime rejected it.
    #[error("model {path}: {reason}")]
    Model {
        /// The model file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The model was made for another camera, mask or bank.
    #[error("model {path} does not match this camera: {reason}")]
    Mismatch {
        /// The model file.
        path: PathBuf,
        /// Which field differs, with both values.
        reason: String,
    },
    /// The requested execution provider is not available.
    #[error("execution provider {provider}: {reason}")]
    Provider {
        /// `cuda` or `tensorrt`.
        provider: &'static str,
        /// Why.
        reason: String,
    },
    /// A frame of the wrong size reached the backend.
    #[error("frame is {got:?} (rows, columns) but the backend takes {expected:?}")]
    FrameSize {
        /// The frame's size.
        got: (usize, usize),
        /// The backend's.
        expected: (usize, usize),
    },
    /// ONNX Runtime failed while running.
    #[error("inference failed: {0}")]
    Run(String),
    /// The classical backend failed.
    #[error("DoG backend: {0}")]
    Classic(#[from] crate::Error),
}

const LIBRARY_STEM: &str = "libonnxruntime.so";
// rc.12 of `ort` could hang on a stale library; the load runs on a helper thread with a limit.
const LIBRARY_LOAD_LIMIT: Duration = Duration::from_secs(20);

fn library_in(folder: &Path) -> Option<PathBuf> {
    let exact = folder.join(LIBRARY_STEM);
    if exact.is_file() {
        return Some(exact);
    }
    let mut versioned: Vec<PathBuf> = std::fs::read_dir(folder)
        .ok()?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(&format!("{LIBRARY_STEM}.")))
        })
        .collect();
    versioned.sort();
    versioned.pop()
}

fn wheel_library_in(venv: &Path) -> Option<PathBuf> {
    let lib = venv.join("lib");
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(&lib)
        .ok()?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("python3"))
        })
        .collect();
    pythons.sort();
    pythons
        .iter()
        .rev()
        .find_map(|python| library_in(&python.join("site-packages/onnxruntime/capi")))
}

/// Finds `libonnxruntime`: the configured file, else `ORT_DYLIB_PATH`, else the PyPI wheel
/// in `$VIRTUAL_ENV`, `./.venv` or `~/.cache/asternav/venv`, else the usual system folders
/// (where JetPack and NVIDIA's builds install it). The error lists every place it looked.
pub fn find_onnxruntime(configured: Option<&Path>) -> Result<PathBuf, InferenceError> {
    if let Some(path) = configured {
        return if path.is_file() {
            Ok(path.to_path_buf())
        } else {
            Err(InferenceError::Library(format!(
                "{} (perception.onnxruntime_library) does not exist",
                path.display()
            )))
        };
    }
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let path = PathBuf::from(path);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(InferenceError::Library(format!(
                "ORT_DYLIB_PATH={} does not exist",
                path.display()
            )))
        };
    }
    let mut venvs: Vec<PathBuf> = Vec::new();
    if let Some(venv) = std::env::var_os("VIRTUAL_ENV") {
        venvs.push(venv.into());
    }
    venvs.push(PathBuf::from(".venv"));
    if let Some(home) = std::env::var_os("HOME") {
        venvs.push(Path::new(&home).join(".cache/asternav/venv"));
    }
    let system = [
        "/usr/lib/aarch64-linux-gnu",
        "/usr/lib/x86_64-linux-gnu",
        "/usr/local/lib",
        "/usr/lib",
        "/opt/onnxruntime/lib",
    ];
    venvs
        .iter()
        .find_map(|venv| wheel_library_in(venv))
        .or_else(|| system.iter().find_map(|dir| library_in(Path::new(dir))))
        .map(|p| std::path::absolute(&p).unwrap_or(p))
        .ok_or_else(|| {
            let looked: Vec<String> = venvs
                .iter()
                .map(|v| {
                    format!(
                        "{}/lib/python3*/site-packages/onnxruntime/capi",
                        v.display()
                    )
                })
                .chain(system.iter().map(|s| (*s).to_owned()))
                .collect();
            InferenceError::Library(format!(
                "no {LIBRARY_STEM}* found (set perception.onnxruntime_library or ORT_DYLIB_PATH; \
                 `pip install onnxruntime` ships one); looked in {}",
                looked.join(", ")
            ))
        })
}

static LOADED_LIBRARY: OnceLock<Result<PathBuf, String>> = OnceLock::new();

/// Loads ONNX Runtime from `path` once per process. The first result is final: a second
/// call with another path is refused rather than silently ignored.
pub fn load_onnxruntime(path: &Path) -> Result<(), InferenceError> {
    let loaded = LOADED_LIBRARY.get_or_init(|| {
        let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        let (tx, rx) = mpsc::channel();
        let target = absolute.clone();
        std::thread::spawn(move || {
            let result = ort::init_from(&target)
                .map(|env| {
                    env.with_name("asternav-onboard").commit();
                })
                .map_err(|e| e.to_string());
            // The receiver is gone only when the load took too long; nothing left to tell.
            let _ = tx.send(result);
        });
        match rx.recv_timeout(LIBRARY_LOAD_LIMIT) {
            Ok(Ok(())) => Ok(absolute),
            Ok(Err(reason)) => Err(reason),
            Err(_) => Err(format!(
                "loading {} did not finish within {} s",
                absolute.display(),
                LIBRARY_LOAD_LIMIT.as_secs()
            )),
        }
    });
    match loaded {
        Ok(first) if first == &std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf()) => {
            Ok(())
        }
        Ok(first) => Err(InferenceError::Library(format!(
            "{} is already loaded in this process; cannot also load {}",
            first.display(),
            path.display()
        ))),
        Err(reason) => Err(InferenceError::Library(reason.clone())),
    }
}

/// What the runtime knows about its camera, from the bank that calibrates it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFacts {
    /// Frame rows at the working resolution.
    pub height_px: usize,
    /// Frame columns.
    pub width_px: usize,
    /// Lens focus distance, m (unknown for a captured bank without a spec).
    pub focus_distance_m: Option<f64>,
    /// Aperture name (`coded`, `open`, `pinhole`, ...), when the bank records it.
    pub aperture: Option<String>,
    /// The bank's content hash.
    pub bank_sha256: String,
    /// The bank's depth planes, m, ascending.
    pub depths_m: Vec<f64>,
}

impl CameraFacts {
    /// The facts a bank records.
    pub fn of(bank: &PsfBank) -> Self {
        let (_, height_px, width_px) = bank.images.dim();
        let spec = bank.manifest.spec.as_ref();
        Self {
            height_px,
            width_px,
            focus_distance_m: spec.map(|s| s.camera.lens.focus_distance_m),
            aperture: spec.map(|s| s.aperture.name.clone()),
            bank_sha256: bank.content_sha256(),
            depths_m: bank.depths_m().to_vec(),
        }
    }
}

/// The metadata an exported AsterNet carries (see `asternav.export`).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelMetadata {
    /// Input rows.
    pub input_height: usize,
    /// Input columns.
    pub input_width: usize,
    /// Focus distance of the training camera, m.
    pub focus_distance_m: f64,
    /// Aperture of the training bank.
    pub aperture: String,
    /// Nearest trained depth, m.
    pub depth_min_m: f64,
    /// Farthest trained depth, m.
    pub depth_max_m: f64,
    /// Content hash of the training bank.
    pub bank_sha256: String,
}

impl ModelMetadata {
    fn read(session: &Session, path: &Path) -> Result<Self, InferenceError> {
        let bad = |reason: String| InferenceError::Model {
            path: path.to_path_buf(),
            reason,
        };
        let meta = session
            .metadata()
            .map_err(|e| bad(format!("cannot read its metadata: {e}")))?;
        let text = |key: &str| {
            meta.custom(key).ok_or_else(|| {
                bad(format!(
                    "metadata lacks {key:?} (not an `asternav export` model?)"
                ))
            })
        };
        fn number<T: std::str::FromStr>(key: &str, value: &str) -> Result<T, String> {
            value
                .trim()
                .parse()
                .map_err(|_| format!("metadata {key:?} = {value:?} is not a number"))
        }
        let parse_usize = |key: &str| text(key).and_then(|v| number::<usize>(key, &v).map_err(bad));
        let parse_f64 = |key: &str| text(key).and_then(|v| number::<f64>(key, &v).map_err(bad));
        Ok(Self {
            input_height: parse_usize("input_height")?,
            input_width: parse_usize("input_width")?,
            focus_distance_m: parse_f64("focus_distance_m")?,
            aperture: text("aperture")?,
            depth_min_m: parse_f64("depth_min_m")?,
            depth_max_m: parse_f64("depth_max_m")?,
            bank_sha256: text("bank_sha256")?,
        })
    }

    /// Refuses a model made for another camera: input size, focus distance, aperture and
    /// depth range always; the bank's hash when `require_bank_match`.
    pub fn check(&self, camera: &CameraFacts, require_bank_match: bool) -> Result<(), String> {
        if (self.input_height, self.input_width) != (camera.height_px, camera.width_px) {
            return Err(format!(
                "the model takes {}x{} frames but the camera's bank is {}x{} (columns x rows)",
                self.input_width, self.input_height, camera.width_px, camera.height_px
            ));
        }
        if let Some(focus) = camera.focus_distance_m
            && (focus - self.focus_distance_m).abs() > 1e-6
        {
            return Err(format!(
                "the model was trained focused at {} m, the camera is focused at {focus} m",
                self.focus_distance_m
            ));
        }
        if let Some(aperture) = &camera.aperture
            && aperture != &self.aperture
        {
            return Err(format!(
                "the model was trained for the {} aperture, the camera has {aperture}",
                self.aperture
            ));
        }
        let (near, far) = (camera.depths_m.first(), camera.depths_m.last());
        if let (Some(&near), Some(&far)) = (near, far)
            && ((near - self.depth_min_m).abs() > 1e-6 || (far - self.depth_max_m).abs() > 1e-6)
        {
            return Err(format!(
                "the model covers {}–{} m, the bank {near}–{far} m",
                self.depth_min_m, self.depth_max_m
            ));
        }
        if require_bank_match && self.bank_sha256 != camera.bank_sha256 {
            return Err(format!(
                "bank_sha256 {} differs from the configured bank's {} \
                 (set perception.require_bank_match = false to accept it)",
                self.bank_sha256, camera.bank_sha256
            ));
        }
        Ok(())
    }
}

fn execution_provider(
    config: &PerceptionConfig,
) -> Result<ep::ExecutionProviderDispatch, InferenceError> {
    let (name, provider, dispatch) = match config.provider {
        Provider::Cpu => {
            let cpu = ep::CPU::default();
            return Ok(cpu.build().error_on_failure());
        }
        Provider::Cuda => {
            let cuda = ep::CUDA::default().with_device_id(config.device_id);
            let available = cuda.is_available();
            ("cuda", available, cuda.build())
        }
        Provider::Tensorrt => {
            let mut trt = ep::TensorRT::default()
                .with_device_id(config.device_id)
                .with_fp16(config.tensorrt_fp16);
            if let Some(cache) = &config.tensorrt_engine_cache {
                trt = trt
                    .with_engine_cache(true)
                    .with_engine_cache_path(cache.display());
            }
            let available = trt.is_available();
            ("tensorrt", available, trt.build())
        }
    };
    match provider {
        Ok(true) => Ok(dispatch.error_on_failure()),
        Ok(false) => Err(InferenceError::Provider {
            provider: name,
            reason: "this ONNX Runtime library was built without it (load a GPU build, e.g. \
                     NVIDIA's for JetPack, with perception.onnxruntime_library)"
                .to_owned(),
        }),
        Err(e) => Err(InferenceError::Provider {
            provider: name,
            reason: e.to_string(),
        }),
    }
}

/// AsterNet in ONNX Runtime, with its input and outputs bound to buffers made once.
pub struct OnnxDepth {
    session: Session,
    binding: IoBinding,
    input: Tensor<f32>,
    metadata: ModelMetadata,
    path: PathBuf,
}

impl std::fmt::Debug for OnnxDepth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxDepth")
            .field("path", &self.path)
            .field("metadata", &self.metadata)
            .finish_non_exhaustive()
    }
}

impl OnnxDepth {
    /// Loads ONNX Runtime (see [`find_onnxruntime`]), opens the model on the configured
    /// provider and checks it against `camera`.
    pub fn open(config: &PerceptionConfig, camera: &CameraFacts) -> Result<Self, InferenceError> {
        let path = config.model.clone();
        let model_error = |reason: String| InferenceError::Model {
            path: path.clone(),
            reason,
        };
        if !path.is_file() {
            return Err(model_error("no such file".to_owned()));
        }
        let library = find_onnxruntime(config.onnxruntime_library.as_deref())?;
        load_onnxruntime(&library)?;
        let provider = execution_provider(config)?;
        let run_error = |e: ort::Error| model_error(e.to_string());
        let mut builder = Session::builder().map_err(run_error)?;
        if config.threads > 0 {
            builder = builder
                .with_intra_threads(config.threads)
                .map_err(|e| model_error(e.to_string()))?;
        }
        let session = builder
            .with_execution_providers([provider])
            .map_err(|e| match config.provider {
                Provider::Cpu => model_error(e.to_string()),
                Provider::Cuda => InferenceError::Provider {
                    provider: "cuda",
                    reason: e.to_string(),
                },
                Provider::Tensorrt => InferenceError::Provider {
                    provider: "tensorrt",
                    reason: e.to_string(),
                },
            })?
            .commit_from_file(&path)
            .map_err(run_error)?;
        let inputs: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let outputs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        if inputs != ["image"] || !outputs.contains(&"depth") || !outputs.contains(&"log_variance")
        {
            return Err(model_error(format!(
                "takes {inputs:?} and gives {outputs:?}; an AsterNet takes [\"image\"] and gives \
                 \"depth\" and \"log_variance\""
            )));
        }
        let metadata = ModelMetadata::read(&session, &path)?;
        metadata
            .check(camera, config.require_bank_match)
            .map_err(|reason| InferenceError::Mismatch {
                path: path.clone(),
                reason,
            })?;
        let shape = [1_usize, 1, metadata.input_height, metadata.input_width];
        let allocator = session.allocator();
        let input = Tensor::<f32>::new(allocator, shape).map_err(run_error)?;
        let depth = Tensor::<f32>::new(allocator, shape).map_err(run_error)?;
        let log_variance = Tensor::<f32>::new(allocator, shape).map_err(run_error)?;
        let mut binding = session.create_binding().map_err(run_error)?;
        binding.bind_input("image", &input).map_err(run_error)?;
        binding.bind_output("depth", depth).map_err(run_error)?;
        binding
            .bind_output("log_variance", log_variance)
            .map_err(run_error)?;
        Ok(Self {
            session,
            binding,
            input,
            metadata,
            path,
        })
    }

    /// The model's metadata.
    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    /// Infers depth and uncertainty for one frame into `out` (of the model's size).
    pub fn estimate(
        &mut self,
        image: &ArrayView2<'_, f32>,
        out: &mut DepthMap,
    ) -> Result<(), InferenceError> {
        let expected = (self.metadata.input_height, self.metadata.input_width);
        if image.dim() != expected {
            return Err(InferenceError::FrameSize {
                got: image.dim(),
                expected,
            });
        }
        let run = |e: ort::Error| InferenceError::Run(e.to_string());
        let (_, input) = self.input.try_extract_tensor_mut::<f32>().map_err(run)?;
        for (dst, src) in input.iter_mut().zip(image.iter()) {
            *dst = *src;
        }
        let outputs = self.session.run_binding(&self.binding).map_err(run)?;
        let (_, depth) = outputs["depth"].try_extract_tensor::<f32>().map_err(run)?;
        let (_, log_variance) = outputs["log_variance"]
            .try_extract_tensor::<f32>()
            .map_err(run)?;
        out.set_from_network(depth, log_variance)
            .map_err(|e| InferenceError::Run(e.to_string()))
    }
}

/// The classical path: two-scale DoG segmentation at the planner's foreground depth.
#[derive(Debug)]
pub struct DogSegmentation {
    segmenter: Segmenter,
    workspace: Workspace,
    output: SegmentOutput,
}

impl DogSegmentation {
    /// Prepares the DoG detector on `bank` for threshold depth `z_threshold_m`, with the
    /// dark level at `dark_fraction` of the calibration wall's mean return.
    pub fn new(
        bank: &PsfBank,
        z_threshold_m: f64,
        dark_fraction: f64,
    ) -> Result<Self, InferenceError> {
        let view = BankView::of(bank)?;
        let defaults = SegmentParams::default();
        let params = SegmentParams {
            method: Method::Dog,
            dog: DogParams {
                dark_fraction,
                ..defaults.dog
            },
            ..defaults
        };
        let segmenter = Segmenter::new(&view, z_threshold_m, &params)?;
        let output = segmenter.new_output();
        Ok(Self {
            segmenter,
            workspace: Workspace::default(),
            output,
        })
    }

    /// Segments one frame; the foreground mask is then [`DogSegmentation::foreground`].
    pub fn segment(&mut self, image: &ArrayView2<'_, f32>) -> Result<(), InferenceError> {
        let expected = self.output.foreground.dim();
        if image.dim() != expected {
            return Err(InferenceError::FrameSize {
                got: image.dim(),
                expected,
            });
        }
        self.segmenter
            .segment_into(image.view(), &mut self.workspace, &mut self.output)?;
        Ok(())
    }

    /// Pixels nearer than the threshold depth in the last segmented frame.
    pub fn foreground(&self) -> &Array2<bool> {
        &self.output.foreground
    }

    /// The painted depth of the last frame (Z_F on the foreground, the bank's far plane
    /// elsewhere), for telemetry.
    pub fn depth_m(&self) -> &Array2<f32> {
        &self.output.estimate.depth_m
    }
}

/// Either backend, as the inference stage runs it.
#[derive(Debug)]
pub enum DepthBackend {
    /// AsterNet.
    Asternet(Box<OnnxDepth>),
    /// Classical DoG.
    Dog(Box<DogSegmentation>),
}

impl DepthBackend {
    /// Opens the configured backend for `bank`; the DoG thresholds at `z_threshold_m`.
    pub fn open(
        config: &PerceptionConfig,
        bank: &PsfBank,
        z_threshold_m: f64,
    ) -> Result<Self, InferenceError> {
        Ok(match config.backend {
            Backend::Asternet => {
                Self::Asternet(Box::new(OnnxDepth::open(config, &CameraFacts::of(bank))?))
            }
            Backend::Dog => Self::Dog(Box::new(DogSegmentation::new(
                bank,
                z_threshold_m,
                config.dog_dark_fraction,
            )?)),
        })
    }

    /// `asternet` or `dog`, for logs and telemetry.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Asternet(_) => "asternet",
            Self::Dog(_) => "dog",
        }
    }
}

#[cfg(test)]
mod tests {
    use ndarray::Axis;

    use super::*;
    use crate::bank::BankSpec;

    #[test]
    fn the_configured_dog_dark_level_decides_a_matte_black_wall() {
        let spec = BankSpec {
            depths_m: vec![0.75, 1.0, 1.25, 1.5, 2.5],
            ..BankSpec::default()
        };
        let bank = PsfBank::simulate(&spec).expect("default optics simulate");
        // Matte black (albedo 0.04) at 0.75 m over the whole frame.
        let frame = bank.images.index_axis(Axis(0), 0).mapv(|v| 0.04 * v);
        let foreground_share = |dog_dark_fraction| {
            let config = PerceptionConfig {
                backend: Backend::Dog,
                dog_dark_fraction,
                ..PerceptionConfig::default()
            };
            let Ok(DepthBackend::Dog(mut dog)) = DepthBackend::open(&config, &bank, 1.25) else {
                panic!("the DoG backend opens without a model");
            };
            dog.segment(&frame.view()).expect("segment");
            let mask = dog.foreground();
            mask.iter().filter(|&&near| near).count() as f64 / mask.len() as f64
        };
        // The default keeps two thirds of its score; a dark level of half the wall's return
        // keeps under a tenth, and the wall reads as far.
        assert!(foreground_share(0.02) > 0.95);
        assert!(foreground_share(0.5) < 0.05);
    }
}
