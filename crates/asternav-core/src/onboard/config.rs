//! The onboard runtime's configuration: one TOML file (documented key by key in
//! `config/onboard.toml`), the command-line overrides of the contract, and validation that
//! names the offending key.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};
// Zenoh's own rules (what `zenoh::key_expr::KeyExpr::try_from` applies), without Zenoh.
use zenoh_keyexpr::keyexpr;

use super::mavlink_link::MavlinkConfig;
use crate::planner::PlannerConfig;

/// A configuration that cannot be read, parsed or accepted.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML for this schema (unknown key, wrong type, ...).
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message, which names the key and line.
        message: String,
    },
    /// A value is out of its range.
    #[error("config key {key}: {reason}")]
    Invalid {
        /// Dotted path of the key, e.g. `control.rate_hz`.
        key: String,
        /// What is wrong and what is allowed.
        reason: String,
    },
}

impl ConfigError {
    pub(crate) fn invalid(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            key: key.into(),
            reason: reason.into(),
        }
    }
}

/// Where frames come from. Written in the config and on the command line as
/// `synthetic`, `replay:DIR`, `zenoh:KEYEXPR` or `v4l2:DEVICE`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum CameraSource {
    /// Frames drawn by the synthetic-data generator from the configured bank.
    Synthetic,
    /// A folder of 8- or 16-bit grayscale PNG frames, replayed in name order.
    Replay(PathBuf),
    /// Frames published on Zenoh (by a simulator or a remote camera), in the
    /// `ANFR` layout of [`super::camera::zenoh_frame`].
    Zenoh(String),
    /// A V4L2 capture device such as `/dev/video0` (the `v4l2` cargo feature).
    V4l2(PathBuf),
}

impl FromStr for CameraSource {
    type Err = ConfigError;

    fn from_str(text: &str) -> Result<Self, ConfigError> {
        let bad = |reason: &str| {
            ConfigError::invalid(
                "camera.source",
                format!(
                    "{text:?}: {reason} (expected synthetic, replay:DIR, zenoh:KEYEXPR or v4l2:DEVICE)"
                ),
            )
        };
        let (kind, rest) = text.split_once(':').unwrap_or((text, ""));
        let source = match kind {
            "synthetic" if rest.is_empty() => Self::Synthetic,
            "replay" => Self::Replay(PathBuf::from(rest)),
            "zenoh" => Self::Zenoh(rest.to_owned()),
            "v4l2" => Self::V4l2(PathBuf::from(rest)),
            _ => return Err(bad("unknown camera source")),
        };
        if !matches!(source, Self::Synthetic) && rest.is_empty() {
            return Err(bad("the source needs a target after the colon"));
        }
        Ok(source)
    }
}

impl TryFrom<String> for CameraSource {
    type Error = ConfigError;
    fn try_from(text: String) -> Result<Self, ConfigError> {
        text.parse()
    }
}

impl From<CameraSource> for String {
    fn from(source: CameraSource) -> Self {
        source.to_string()
    }
}

impl fmt::Display for CameraSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Synthetic => write!(f, "synthetic"),
            Self::Replay(dir) => write!(f, "replay:{}", dir.display()),
            Self::Zenoh(key) => write!(f, "zenoh:{key}"),
            Self::V4l2(device) => write!(f, "v4l2:{}", device.display()),
        }
    }
}

/// `[camera]`: the frame source and how its health is judged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Where frames come from.
    pub source: CameraSource,
    /// Frame rate of the synthetic and replay sources, Hz (0.1–1000).
    pub rate_hz: f64,
    /// No frame for this long and the camera counts as stalled (perception fail-safe), s.
    pub stall_timeout_s: f64,
    /// A stalled camera is closed and reopened after this long without a frame, s.
    pub reopen_after_s: f64,
    /// First wait before reopening a failed camera, s; doubles on each failure.
    pub reopen_backoff_initial_s: f64,
    /// Longest wait between reopen attempts, s.
    pub reopen_backoff_max_s: f64,
    /// Replay: start again at the first frame after the last one (else the camera ends).
    pub replay_loop: bool,
    /// Synthetic: the generator seed.
    pub synthetic_seed: u64,
    /// V4L2: the device's pixel format as a FourCC, e.g. `"Y10 "`, `"GREY"`, `"RG10"`.
    pub v4l2_fourcc: String,
    /// V4L2: capture width in the device's pixels (Bayer formats are binned 2×2 to mono).
    pub v4l2_width_px: u32,
    /// V4L2: capture height in the device's pixels.
    pub v4l2_height_px: u32,
    /// V4L2: the sensor's black level in device digital numbers.
    pub v4l2_black_level_dn: u16,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            source: CameraSource::Synthetic,
            rate_hz: 20.0,
            stall_timeout_s: 0.3,
            reopen_after_s: 2.0,
            reopen_backoff_initial_s: 0.25,
            reopen_backoff_max_s: 5.0,
            replay_loop: true,
            synthetic_seed: 0,
            v4l2_fourcc: "Y10 ".to_owned(),
            v4l2_width_px: 768,
            v4l2_height_px: 576,
            v4l2_black_level_dn: 64,
        }
    }
}

/// `[optics]`: the calibration (PSF bank) that describes this camera, its lens and mask.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OpticsConfig {
    /// Bank folder (`asternav bank simulate|import`). Unset: the default coded bank, simulated
    /// at start-up exactly as `asternav bank simulate --aperture coded` makes it.
    pub bank: Option<PathBuf>,
}

/// Which depth path runs between the camera and the planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// AsterNet in ONNX Runtime: dense depth and uncertainty.
    Asternet,
    /// The classical two-scale DoG segmentation at the planner's foreground depth (for
    /// robots without a network accelerator); the planner aligns with free space.
    Dog,
}

/// ONNX Runtime execution providers the runtime can ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    /// ONNX Runtime's own CPU kernels.
    Cpu,
    /// NVIDIA CUDA (a GPU build of ONNX Runtime).
    Cuda,
    /// NVIDIA TensorRT (a GPU build with TensorRT, e.g. JetPack's).
    Tensorrt,
}

/// `[perception]`: the depth backend and, for AsterNet, the model and runtime.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    /// `asternet` or `dog`.
    pub backend: Backend,
    /// The exported AsterNet (`asternav export`), relative to the config file's folder
    /// unless absolute.
    pub model: PathBuf,
    /// `libonnxruntime.so*` to load. Unset: `ORT_DYLIB_PATH`, then the PyPI wheel in the
    /// active or project virtual environment, then the system library folders.
    pub onnxruntime_library: Option<PathBuf>,
    /// `cpu`, `cuda` or `tensorrt`; a provider the library lacks is an error, never a
    /// silent fall-back to the CPU.
    pub provider: Provider,
    /// GPU index for CUDA and TensorRT.
    pub device_id: i32,
    /// Intra-op threads for the CPU provider (0: ONNX Runtime's default, one per core).
    pub threads: usize,
    /// TensorRT: build FP16 engines.
    pub tensorrt_fp16: bool,
    /// TensorRT: folder that caches built engines across starts (unset: no cache).
    pub tensorrt_engine_cache: Option<PathBuf>,
    /// Refuse a model trained on a different bank than `[optics] bank` (by content hash).
    pub require_bank_match: bool,
    /// DoG: the dark level ε as a share of the calibration wall's mean return (0.001–1).
    /// Raise it for a camera noisier than the bank's sensor model, whose noise would
    /// otherwise read as near ([`crate::classic::DogParams::dark_fraction`]).
    pub dog_dark_fraction: f64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            backend: Backend::Asternet,
            model: PathBuf::from("models/asternet-lite.onnx"),
            onnxruntime_library: None,
            provider: Provider::Cpu,
            device_id: 0,
            threads: 0,
            tensorrt_fp16: true,
            tensorrt_engine_cache: None,
            require_bank_match: true,
            dog_dark_fraction: crate::classic::DogParams::default().dark_fraction,
        }
    }
}

/// `[control]`: the fixed-rate setpoint tick and the perception fail-safe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Setpoint tick, Hz (10–100). A fresh plan is sent at once as well.
    pub rate_hz: f64,
    /// Hold (zero velocity) when the newest plan's frame is older than this, s.
    pub perception_timeout_s: f64,
    /// Hold when fewer than this fraction of depth pixels are finite and positive (0–1).
    pub min_valid_fraction: f32,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            rate_hz: 20.0,
            perception_timeout_s: 0.2,
            min_valid_fraction: 0.02,
        }
    }
}

/// `[telemetry]`: what is published on Zenoh, where and how often, and over what.
///
/// The runtime only publishes: it declares no subscriber or queryable of its own (the
/// Zenoh camera, when chosen, subscribes to its one key), and Zenoh's admin space is off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// Publish at all.
    pub enabled: bool,
    /// Key expressions are `<prefix>/depth`, `/cmd`, `/state` and `/stats`.
    pub prefix: String,
    /// Zenoh endpoints to connect to, e.g. `["tcp/192.168.1.10:7447"]`; `tls/HOST:PORT`
    /// with the `tls` build.
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on, so subscribers can connect directly.
    pub listen: Vec<String>,
    /// Depth frames per second (0.1–30); other frames are skipped, never queued.
    pub depth_rate_hz: f64,
    /// Depth is published at 1/N of the inference resolution in each axis (1–64).
    pub depth_downsample: u16,
    /// Stats messages per second (0.1–10).
    pub stats_rate_hz: f64,
    /// TLS (`tls/` endpoints): the PEM certificate of the CA that signed the peers'
    /// certificates; checks the routers we connect to, and with `tls_mutual` the peers
    /// that connect to us.
    pub tls_root_ca_certificate: Option<PathBuf>,
    /// TLS: our PEM certificate, shown when listening (and when connecting, with
    /// `tls_mutual`).
    pub tls_certificate: Option<PathBuf>,
    /// TLS: the PEM private key of `tls_certificate`; readable by its owner only, and
    /// never logged.
    pub tls_private_key: Option<PathBuf>,
    /// TLS: require a certificate from the CA of every peer (mutual TLS), and show ours
    /// when connecting.
    pub tls_mutual: bool,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            prefix: "asternav".to_owned(),
            connect: Vec::new(),
            listen: vec!["tcp/127.0.0.1:7447".to_owned()],
            depth_rate_hz: 5.0,
            depth_downsample: 4,
            stats_rate_hz: 1.0,
            tls_root_ca_certificate: None,
            tls_certificate: None,
            tls_private_key: None,
            tls_mutual: false,
        }
    }
}

/// The whole runtime configuration (`asternav-onboard -c FILE`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnboardConfig {
    /// The frame source.
    pub camera: CameraConfig,
    /// The camera's calibration.
    pub optics: OpticsConfig,
    /// Depth perception.
    pub perception: PerceptionConfig,
    /// The potential-field planner.
    pub planner: PlannerConfig,
    /// The setpoint tick and fail-safe.
    pub control: ControlConfig,
    /// The flight-controller link.
    pub mavlink: MavlinkConfig,
    /// Zenoh telemetry.
    pub telemetry: TelemetryConfig,
}

/// The contract's command-line overrides; `None` keeps the file's value.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--camera`.
    pub camera: Option<CameraSource>,
    /// `--model`.
    pub model: Option<PathBuf>,
    /// `--mavlink`.
    pub mavlink: Option<String>,
    /// `--zenoh-connect`.
    pub zenoh_connect: Option<String>,
    /// `--prefix`.
    pub prefix: Option<String>,
}

fn check_range(key: &str, value: f64, low: f64, high: f64, unit: &str) -> Result<(), ConfigError> {
    if value.is_finite() && (low..=high).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            format!("{value} is outside {low}–{high} {unit}"),
        ))
    }
}

impl OnboardConfig {
    /// Reads `path`, resolves its relative paths against the file's folder and validates it.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut config = Self::parse(&text).map_err(|e| match e {
            ConfigError::Parse { message, .. } => ConfigError::Parse {
                path: path.to_path_buf(),
                message,
            },
            other => other,
        })?;
        config.resolve_relative_to(path.parent().unwrap_or(Path::new(".")));
        config.validate()?;
        Ok(config)
    }

    /// Parses TOML text (unknown keys are errors); relative paths stay as written.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: PathBuf::from("<text>"),
            message: e.to_string().trim_end().replace('\n', " "),
        })
    }

    fn resolve_relative_to(&mut self, folder: &Path) {
        let resolve = |path: &mut PathBuf| {
            if path.is_relative() {
                *path = folder.join(&*path);
            }
        };
        resolve(&mut self.perception.model);
        for path in [
            self.optics.bank.as_mut(),
            self.perception.onnxruntime_library.as_mut(),
            self.perception.tensorrt_engine_cache.as_mut(),
            self.mavlink.signing_key_file.as_mut(),
            self.telemetry.tls_root_ca_certificate.as_mut(),
            self.telemetry.tls_certificate.as_mut(),
            self.telemetry.tls_private_key.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            resolve(path);
        }
        if let CameraSource::Replay(dir) = &mut self.camera.source {
            resolve(dir);
        }
    }

    /// Applies command-line overrides (paths on the command line are relative to the
    /// working directory, as a shell user expects) and validates again.
    pub fn apply(&mut self, overrides: Overrides) -> Result<(), ConfigError> {
        if let Some(camera) = overrides.camera {
            self.camera.source = camera;
        }
        if let Some(model) = overrides.model {
            self.perception.model = model;
        }
        if let Some(url) = overrides.mavlink {
            self.mavlink.url = url;
        }
        if let Some(endpoint) = overrides.zenoh_connect {
            self.telemetry.connect = vec![endpoint];
        }
        if let Some(prefix) = overrides.prefix {
            self.telemetry.prefix = prefix;
        }
        self.validate()
    }

    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let camera = &self.camera;
        check_range("camera.rate_hz", camera.rate_hz, 0.1, 1000.0, "Hz")?;
        check_range(
            "camera.stall_timeout_s",
            camera.stall_timeout_s,
            0.01,
            60.0,
            "s",
        )?;
        check_range(
            "camera.reopen_after_s",
            camera.reopen_after_s,
            camera.stall_timeout_s,
            600.0,
            "s (and at least camera.stall_timeout_s)",
        )?;
        check_range(
            "camera.reopen_backoff_initial_s",
            camera.reopen_backoff_initial_s,
            0.01,
            60.0,
            "s",
        )?;
        check_range(
            "camera.reopen_backoff_max_s",
            camera.reopen_backoff_max_s,
            camera.reopen_backoff_initial_s,
            600.0,
            "s (and at least the initial backoff)",
        )?;
        if camera.v4l2_fourcc.len() != 4 || !camera.v4l2_fourcc.is_ascii() {
            return Err(ConfigError::invalid(
                "camera.v4l2_fourcc",
                format!("{:?} is not a four-character code", camera.v4l2_fourcc),
            ));
        }
        if let CameraSource::Zenoh(key) = &camera.source {
            <&keyexpr>::try_from(key.as_str()).map_err(|e| {
                ConfigError::invalid(
                    "camera.source",
                    format!("bad Zenoh key expression {key:?}: {e}"),
                )
            })?;
        }
        check_range(
            "perception.dog_dark_fraction",
            self.perception.dog_dark_fraction,
            0.001,
            1.0,
            "of the calibration wall's mean return",
        )?;
        let control = &self.control;
        check_range("control.rate_hz", control.rate_hz, 10.0, 100.0, "Hz")?;
        check_range(
            "control.perception_timeout_s",
            control.perception_timeout_s,
            0.01,
            10.0,
            "s",
        )?;
        check_range(
            "control.min_valid_fraction",
            f64::from(control.min_valid_fraction),
            0.0,
            1.0,
            "",
        )?;
        let telemetry = &self.telemetry;
        check_range(
            "telemetry.depth_rate_hz",
            telemetry.depth_rate_hz,
            0.1,
            30.0,
            "Hz",
        )?;
        check_range(
            "telemetry.stats_rate_hz",
            telemetry.stats_rate_hz,
            0.1,
            10.0,
            "Hz",
        )?;
        check_range(
            "telemetry.depth_downsample",
            f64::from(telemetry.depth_downsample),
            1.0,
            64.0,
            "",
        )?;
        let prefix = telemetry.prefix.as_str();
        if prefix.is_empty()
            || prefix.ends_with('/')
            || prefix.contains(['*', '$', '?', '#'])
            || <&keyexpr>::try_from(prefix).is_err()
        {
            return Err(ConfigError::invalid(
                "telemetry.prefix",
                format!("{prefix:?} is not a plain Zenoh key (no wildcards, no trailing slash)"),
            ));
        }
        telemetry.validate_transport()?;
        self.planner
            .validate()
            .map_err(|e| ConfigError::invalid("planner", e.to_string()))?;
        self.mavlink
            .validate()
            .map_err(|e| ConfigError::invalid("mavlink", e.to_string()))?;
        Ok(())
    }
}

/// One of the TLS files of `[telemetry]`, as [`TelemetryConfig::validate_transport`] checks it.
struct TlsFile<'a> {
    key: &'static str,
    path: Option<&'a Path>,
    /// The endpoints need it.
    needed: bool,
    why: &'static str,
    /// Must be private to its owner ([`super::secrets::open_private`]).
    secret: bool,
}

impl TelemetryConfig {
    /// Endpoints are `tcp/` or (in the `tls` build) `tls/`. TLS needs its files: a
    /// certificate and key to listen, a CA to connect, all three for mutual TLS. TLS files
    /// without any `tls/` endpoint are refused too, since the operator meant to encrypt.
    /// The files must be readable, and the private key private to its owner.
    fn validate_transport(&self) -> Result<(), ConfigError> {
        let mut uses_tls = [false; 2];
        for ((key, endpoints), uses_tls) in [
            ("telemetry.connect", &self.connect),
            ("telemetry.listen", &self.listen),
        ]
        .into_iter()
        .zip(&mut uses_tls)
        {
            for endpoint in endpoints {
                match endpoint.split_once('/') {
                    Some(("tcp", _)) => {}
                    Some(("tls", _)) if cfg!(feature = "tls") => *uses_tls = true,
                    Some(("tls", _)) => {
                        return Err(ConfigError::invalid(
                            key,
                            format!(
                                "{endpoint:?}: tls/ endpoints need asternav-onboard built \
                                 with the `tls` cargo feature"
                            ),
                        ));
                    }
                    _ => {
                        return Err(ConfigError::invalid(
                            key,
                            format!(
                                "{endpoint:?}: only tcp/HOST:PORT and tls/HOST:PORT \
                                 endpoints are supported"
                            ),
                        ));
                    }
                }
            }
        }
        let [connects_tls, listens_tls] = uses_tls;
        let files = [
            TlsFile {
                key: "telemetry.tls_root_ca_certificate",
                path: self.tls_root_ca_certificate.as_deref(),
                needed: connects_tls || self.tls_mutual,
                why: "to check the peers' certificates",
                secret: false,
            },
            TlsFile {
                key: "telemetry.tls_certificate",
                path: self.tls_certificate.as_deref(),
                needed: listens_tls || self.tls_mutual,
                why: "to listen on tls/ or for tls_mutual",
                secret: false,
            },
            TlsFile {
                key: "telemetry.tls_private_key",
                path: self.tls_private_key.as_deref(),
                needed: listens_tls || self.tls_mutual,
                why: "to listen on tls/ or for tls_mutual",
                secret: true,
            },
        ];
        let configured = files.iter().any(|file| file.path.is_some()) || self.tls_mutual;
        if configured && !connects_tls && !listens_tls {
            return Err(ConfigError::invalid(
                "telemetry.listen",
                "TLS is configured but no endpoint is tls/, so telemetry would go out \
                 unencrypted",
            ));
        }
        for file in files {
            let Some(path) = file.path else {
                if file.needed {
                    return Err(ConfigError::invalid(
                        file.key,
                        format!("is needed {}", file.why),
                    ));
                }
                continue;
            };
            let opened = if file.secret {
                super::secrets::open_private(path).map(drop)
            } else {
                std::fs::File::open(path)
                    .map(drop)
                    .map_err(|e| e.to_string())
            };
            opened.map_err(|reason| {
                ConfigError::invalid(file.key, format!("{}: {reason}", path.display()))
            })?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_sources_parse_and_print_back() {
        for text in [
            "synthetic",
            "replay:/data/run1",
            "zenoh:sim/camera",
            "v4l2:/dev/video0",
        ] {
            let source: CameraSource = text.parse().unwrap();
            assert_eq!(source.to_string(), text);
        }
        assert_eq!(
            "replay:frames".parse::<CameraSource>().unwrap(),
            CameraSource::Replay(PathBuf::from("frames"))
        );
        for bad in ["", "usb", "replay:", "synthetic:x", "v4l2"] {
            let err = bad.parse::<CameraSource>().unwrap_err().to_string();
            assert!(err.contains("camera.source"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_default_config_is_valid_and_an_empty_file_gives_it() {
        OnboardConfig::default().validate().unwrap();
        assert_eq!(OnboardConfig::parse("").unwrap(), OnboardConfig::default());
    }

    #[test]
    fn the_documented_config_file_states_the_defaults() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/onboard.toml");
        let config = OnboardConfig::load(&file).unwrap();
        let mut expected = OnboardConfig::default();
        expected.perception.model = file.parent().unwrap().join("../models/asternet-lite.onnx");
        assert_eq!(
            config, expected,
            "config/onboard.toml and the code's defaults disagree"
        );
        // And it documents every key that has a default (the optional ones are commented out).
        let written: toml::Table =
            toml::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let defaults = toml::Table::try_from(OnboardConfig::default()).unwrap();
        for (section, keys) in &defaults {
            for key in keys.as_table().unwrap().keys() {
                assert!(
                    written.get(section).and_then(|s| s.get(key)).is_some(),
                    "config/onboard.toml lacks [{section}] {key}"
                );
            }
        }
    }

    #[test]
    fn unknown_keys_and_wrong_types_are_named() {
        let err = OnboardConfig::parse("[control]\nrate_hx = 20\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rate_hx"), "{err}");
        let err = OnboardConfig::parse("[camera]\nrate_hz = \"fast\"\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rate_hz"), "{err}");
    }

    #[test]
    fn out_of_range_values_name_their_key() {
        let cases = [
            ("[control]\nrate_hz = 5.0", "control.rate_hz"),
            ("[camera]\nstall_timeout_s = -1.0", "camera.stall_timeout_s"),
            ("[telemetry]\nprefix = \"a/*\"", "telemetry.prefix"),
            (
                "[telemetry]\nconnect = [\"udp/1.2.3.4:7447\"]",
                "telemetry.connect",
            ),
            ("[camera]\nv4l2_fourcc = \"Y10\"", "camera.v4l2_fourcc"),
            (
                "[perception]\ndog_dark_fraction = 0.0",
                "perception.dog_dark_fraction",
            ),
        ];
        for (text, key) in cases {
            let err = OnboardConfig::parse(text)
                .unwrap()
                .validate()
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{text}: {err}");
        }
    }

    /// A CA, certificate and key in `dir` (contents do not matter to the checks), the key
    /// private to its owner unless `key_mode` says otherwise.
    fn tls_files(dir: &Path, key_mode: u32) -> [PathBuf; 3] {
        use std::os::unix::fs::PermissionsExt;
        let files = ["ca.pem", "drone.pem", "drone.key"].map(|name| dir.join(name));
        for file in &files {
            std::fs::write(file, "-----BEGIN PLACEHOLDER-----\n").unwrap();
        }
        std::fs::set_permissions(&files[2], std::fs::Permissions::from_mode(key_mode)).unwrap();
        files
    }

    fn tls_config(files: &[PathBuf; 3], listen: &str, connect: &[&str]) -> TelemetryConfig {
        TelemetryConfig {
            listen: vec![listen.to_owned()],
            connect: connect.iter().map(|e| (*e).to_owned()).collect(),
            tls_root_ca_certificate: Some(files[0].clone()),
            tls_certificate: Some(files[1].clone()),
            tls_private_key: Some(files[2].clone()),
            ..TelemetryConfig::default()
        }
    }

    #[cfg(feature = "tls")]
    #[test]
    fn tls_needs_its_files_a_private_key_and_a_tls_endpoint() {
        let dir = tempfile::tempdir().unwrap();
        let files = tls_files(dir.path(), 0o600);
        let full = tls_config(&files, "tls/0.0.0.0:7447", &["tls/router:7447"]);
        full.validate_transport().unwrap();
        TelemetryConfig {
            tls_mutual: true,
            ..full.clone()
        }
        .validate_transport()
        .unwrap();
        let cases = [
            (
                TelemetryConfig {
                    tls_certificate: None,
                    ..full.clone()
                },
                "telemetry.tls_certificate",
                "needed",
            ),
            (
                TelemetryConfig {
                    tls_root_ca_certificate: None,
                    ..full.clone()
                },
                "telemetry.tls_root_ca_certificate",
                "needed",
            ),
            (
                TelemetryConfig {
                    tls_private_key: Some(dir.path().join("missing.key")),
                    ..full.clone()
                },
                "telemetry.tls_private_key",
                "missing.key",
            ),
        ];
        for (config, key, reason) in cases {
            let err = config.validate_transport().unwrap_err().to_string();
            assert!(err.contains(key) && err.contains(reason), "{err}");
        }
        // Listening needs no CA unless mutual, and connecting needs no certificate.
        TelemetryConfig {
            tls_root_ca_certificate: None,
            ..tls_config(&files, "tls/0.0.0.0:7447", &[])
        }
        .validate_transport()
        .unwrap();
        let shared = dir.path().join("shared");
        std::fs::create_dir(&shared).unwrap();
        let open = tls_files(&shared, 0o640);
        let err = tls_config(&open, "tls/0.0.0.0:7447", &[])
            .validate_transport()
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("telemetry.tls_private_key") && err.contains("mode 640"),
            "{err}"
        );
    }

    #[test]
    fn tls_files_without_a_tls_endpoint_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let files = tls_files(dir.path(), 0o600);
        let err = tls_config(&files, "tcp/127.0.0.1:7447", &["tcp/router:7447"])
            .validate_transport()
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("telemetry.listen") && err.contains("unencrypted"),
            "{err}"
        );
    }

    #[cfg(not(feature = "tls"))]
    #[test]
    fn tls_endpoints_name_the_missing_feature() {
        let config = TelemetryConfig {
            listen: vec!["tls/0.0.0.0:7447".to_owned()],
            ..TelemetryConfig::default()
        };
        let err = config.validate_transport().unwrap_err().to_string();
        assert!(err.contains("`tls` cargo feature"), "{err}");
    }

    #[test]
    fn relative_paths_resolve_against_the_file_and_overrides_against_the_shell() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("onboard.toml");
        std::fs::write(
            &file,
            "[perception]\nmodel = \"m.onnx\"\n[camera]\nsource = \"replay:frames\"\n\
             [mavlink]\nsigning_key_file = \"keys/mavlink.key\"\n",
        )
        .unwrap();
        let mut config = OnboardConfig::load(&file).unwrap();
        assert_eq!(config.perception.model, dir.path().join("m.onnx"));
        assert_eq!(
            config.mavlink.signing_key_file,
            Some(dir.path().join("keys/mavlink.key"))
        );
        assert_eq!(
            config.camera.source,
            CameraSource::Replay(dir.path().join("frames"))
        );
        config
            .apply(Overrides {
                model: Some(PathBuf::from("other.onnx")),
                prefix: Some("drone7".to_owned()),
                zenoh_connect: Some("tcp/10.0.0.2:7447".to_owned()),
                ..Overrides::default()
            })
            .unwrap();
        assert_eq!(config.perception.model, PathBuf::from("other.onnx"));
        assert_eq!(config.telemetry.prefix, "drone7");
        assert_eq!(config.telemetry.connect, ["tcp/10.0.0.2:7447"]);
        let err = OnboardConfig::load(&dir.path().join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.toml"), "{err}");
    }
}
