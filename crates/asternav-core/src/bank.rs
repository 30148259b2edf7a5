//! The PSF bank: images of the dot pattern on a flat wall at depth planes Z_1..Z_n (the
//! paper's "calibration set", §II-A), simulated from [`crate::optics`] or photographed.
//!
//! On disk a bank is a folder of 16-bit grayscale PNGs plus `bank.json`, the manifest. The
//! manifest lists the depths and files and, for simulated banks, everything that made them
//! (camera, aperture, projector, PSF model). Its content hash covers the depths and the
//! decoded samples, so it does not depend on how the PNGs were compressed. A folder is
//! written beside its destination and renamed into place, so a reader never sees half of it.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File};
use std::io::{self, BufRead, BufReader, Cursor, Seek};
use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3, ArrayView2, Axis, s};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result, require_positive};
use crate::image_io::{decode_gray_png, write_gray16_png};
use crate::optics::{Aperture, Camera, Projector, PsfModel, fine_psf};

/// File name of the manifest inside a bank folder.
pub const MANIFEST_FILE: &str = "bank.json";
/// Manifest format this code reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// How 16-bit PNG samples map to linear intensity: (v − black) / (white − black).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PngEncoding {
    /// Sample value of zero signal.
    pub black_level: u16,
    /// Sample value of linear intensity 1.
    pub white_level: u16,
}

impl Default for PngEncoding {
    fn default() -> Self {
        Self {
            black_level: 0,
            white_level: u16::MAX,
        }
    }
}

impl PngEncoding {
    fn span(self) -> f32 {
        f32::from(self.white_level) - f32::from(self.black_level)
    }

    fn decode(self, sample: u16) -> f32 {
        (f32::from(sample) - f32::from(self.black_level)) / self.span()
    }

    fn encode(self, linear: f32) -> u16 {
        (linear * self.span() + f32::from(self.black_level))
            .round()
            .clamp(0.0, f32::from(u16::MAX)) as u16
    }
}

/// Where a bank's images came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BankSource {
    /// Rendered by [`PsfBank::simulate`].
    Simulated,
    /// Photographed by a user.
    #[default]
    Captured,
}

/// Everything needed to simulate a bank.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BankSpec {
    /// The camera.
    pub camera: Camera,
    /// The aperture on the lens.
    pub aperture: Aperture,
    /// The dot projector.
    pub projector: Projector,
    /// The PSF physics.
    pub psf_model: PsfModel,
    /// Wall depths, ascending.
    pub depths_m: Vec<f64>,
    /// Lambertian albedo of the wall.
    pub wall_albedo: f64,
}

impl Default for BankSpec {
    /// The paper's bank: the coded camera, 0.5–2.5 m every 0.25 m, a white wall.
    fn default() -> Self {
        Self {
            camera: Camera::default(),
            aperture: Aperture::levin(),
            projector: Projector::default(),
            psf_model: PsfModel::geometric(),
            depths_m: default_depths_m(),
            wall_albedo: 1.0,
        }
    }
}

/// 0.5 m to 2.5 m every 0.25 m.
pub fn default_depths_m() -> Vec<f64> {
    (0..9).map(|i| 0.5 + 0.25 * f64::from(i)).collect()
}

/// The manifest, `bank.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankManifest {
    /// Manifest format, currently 1.
    #[serde(default = "current_format")]
    pub format_version: u32,
    /// Simulated or captured.
    #[serde(default)]
    pub source: BankSource,
    /// Wall depth of each image, metres, strictly ascending.
    pub depths_m: Vec<f64>,
    /// One PNG per depth, in the same order, relative to the bank folder.
    pub files: Vec<String>,
    /// Image width, pixels (filled in from the images when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width_px: Option<u32>,
    /// Image height, pixels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height_px: Option<u32>,
    /// Sample-to-linear mapping.
    #[serde(default)]
    pub encoding: PngEncoding,
    /// How a simulated bank was made (absent for captures unless the user records it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spec: Option<BankSpec>,
    /// SHA-256 over the depths and decoded samples; checked on load when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content_sha256: Option<String>,
}

fn current_format() -> u32 {
    FORMAT_VERSION
}

/// A PSF bank in memory: one linear-intensity image per depth.
#[derive(Debug, Clone, PartialEq)]
pub struct PsfBank {
    /// The manifest; `content_sha256`, `width_px` and `height_px` are always filled in.
    pub manifest: BankManifest,
    /// Images, `[depth, row, column]`, linear intensity.
    pub images: Array3<f32>,
}

impl PsfBank {
    /// Renders a bank: for each depth, every visible dot splatted with its PSF and scaled by
    /// its photo-electrons, converted to linear intensity (noise-free, with saturation).
    pub fn simulate(spec: &BankSpec) -> Result<Self> {
        spec.camera.validate()?;
        spec.aperture.validate()?;
        spec.projector.validate()?;
        require_positive("wall_albedo", spec.wall_albedo)?;
        validate_depths(&spec.depths_m).map_err(|reason| Error::invalid("depths_m", reason))?;
        let directions = spec.projector.directions()?;
        let sensor = &spec.camera.sensor;
        let (height, width) = (
            sensor.working_height_px as usize,
            sensor.working_width_px as usize,
        );
        let planes = spec
            .depths_m
            .par_iter()
            .map(|&z_m| render_wall(spec, &directions, z_m, height, width))
            .collect::<Result<Vec<_>>>()?;
        let mut images = Array3::<f32>::zeros((planes.len(), height, width));
        for (mut slot, plane) in images.axis_iter_mut(Axis(0)).zip(planes) {
            slot.assign(&plane);
        }
        let files = spec
            .depths_m
            .iter()
            .enumerate()
            .map(|(i, &z)| file_name(i, z))
            .collect();
        let manifest = BankManifest {
            format_version: FORMAT_VERSION,
            source: BankSource::Simulated,
            depths_m: spec.depths_m.clone(),
            files,
            width_px: None,
            height_px: None,
            encoding: PngEncoding::default(),
            spec: Some(spec.clone()),
            content_sha256: None,
        };
        Self::from_parts(manifest, images)
    }

    /// Builds a bank from a manifest and images (e.g. handed over from Python). The images
    /// are quantised to the manifest's PNG encoding so that what is in memory is exactly
    /// what a save and a load give back; size and hash are filled in.
    pub fn from_parts(mut manifest: BankManifest, images: Array3<f32>) -> Result<Self> {
        let (count, height, width) = images.dim();
        validate_depths(&manifest.depths_m).map_err(|reason| Error::invalid("depths_m", reason))?;
        if count != manifest.depths_m.len() || count != manifest.files.len() {
            return Err(Error::invalid(
                "images",
                format!(
                    "{count} images for {} depths and {} files",
                    manifest.depths_m.len(),
                    manifest.files.len()
                ),
            ));
        }
        if height == 0 || width == 0 {
            return Err(Error::invalid("images", "images must not be empty"));
        }
        if let Some(bad) = images.iter().find(|v| !v.is_finite()) {
            return Err(Error::invalid("images", format!("non-finite value {bad}")));
        }
        let encoding = manifest.encoding;
        validate_encoding(encoding).map_err(|reason| Error::invalid("encoding", reason))?;
        let images = images.mapv_into(|v| encoding.decode(encoding.encode(v)));
        manifest.width_px = Some(width as u32);
        manifest.height_px = Some(height as u32);
        let mut bank = Self { manifest, images };
        bank.manifest.content_sha256 = Some(bank.content_sha256());
        Ok(bank)
    }

    /// Depths, metres.
    pub fn depths_m(&self) -> &[f64] {
        &self.manifest.depths_m
    }

    /// The image at depth index `index`.
    pub fn image(&self, index: usize) -> ArrayView2<'_, f32> {
        self.images.index_axis(Axis(0), index)
    }

    /// SHA-256 (hex) of the depths and the PNG samples the images encode to.
    pub fn content_sha256(&self) -> String {
        let encoding = self.manifest.encoding;
        let mut hasher = Sha256::new();
        hasher.update(b"asternav-psf-bank-v1");
        let (_, height, width) = self.images.dim();
        hasher.update((height as u64).to_le_bytes());
        hasher.update((width as u64).to_le_bytes());
        for (depth, image) in self
            .manifest
            .depths_m
            .iter()
            .zip(self.images.axis_iter(Axis(0)))
        {
            hasher.update(depth.to_le_bytes());
            for &v in image {
                hasher.update(encoding.encode(v).to_le_bytes());
            }
        }
        format!("{:x}", hasher.finalize())
    }

    /// Writes the bank to `dir`. An existing `dir` is an error unless `overwrite`, in which
    /// case it is replaced only once the new bank is completely written.
    pub fn save(&self, dir: &Path, overwrite: bool) -> Result<()> {
        if dir.exists() && !overwrite {
            return Err(Error::bank(
                dir,
                "already exists (pass overwrite to replace it)",
            ));
        }
        let staging = sibling(dir, "partial")?;
        let written = self.write_into(&staging);
        if let Err(err) = written {
            // The staging folder is ours alone; failing to tidy it must not hide the cause.
            let _ = fs::remove_dir_all(&staging);
            return Err(err);
        }
        replace_dir(&staging, dir)
    }

    fn write_into(&self, staging: &Path) -> Result<()> {
        fs::create_dir_all(staging).map_err(|e| Error::io(staging, e))?;
        let encoding = self.manifest.encoding;
        for (file, image) in self
            .manifest
            .files
            .iter()
            .zip(self.images.axis_iter(Axis(0)))
        {
            let samples = image.mapv(|v| encoding.encode(v));
            write_gray16_png(&staging.join(file), &samples)?;
        }
        write_manifest(&staging.join(MANIFEST_FILE), &self.manifest)
    }

    /// Reads and validates a bank folder: the manifest, every listed PNG (present, 16-bit
    /// grayscale, decodable, all one size), no unlisted PNG, and the hash when recorded.
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_from(&DiskFolder(dir))
    }

    /// Reads and validates a bank held in memory, exactly as [`PsfBank::load`] reads a
    /// folder of these files: `files` maps file names to contents, the manifest
    /// ([`MANIFEST_FILE`]) included. `dir` only names the bank in errors.
    pub fn from_files(dir: &Path, files: &BTreeMap<String, Vec<u8>>) -> Result<Self> {
        Self::load_from(&MemoryFolder { dir, files })
    }

    fn load_from(folder: &impl BankFolder) -> Result<Self> {
        let dir = folder.dir();
        let manifest_path = dir.join(MANIFEST_FILE);
        let text = folder.read_manifest().map_err(|e| {
            if e.kind() == io::ErrorKind::NotFound {
                Error::bank(
                    &manifest_path,
                    "missing manifest (a bank folder needs bank.json)",
                )
            } else {
                Error::io(&manifest_path, e)
            }
        })?;
        let manifest: BankManifest = serde_json::from_str(&text)
            .map_err(|e| Error::bank(&manifest_path, format!("malformed manifest: {e}")))?;
        if manifest.format_version != FORMAT_VERSION {
            return Err(Error::bank(
                &manifest_path,
                format!(
                    "format_version {} is not supported (expected {FORMAT_VERSION})",
                    manifest.format_version
                ),
            ));
        }
        validate_depths(&manifest.depths_m)
            .map_err(|reason| Error::bank(&manifest_path, reason))?;
        validate_encoding(manifest.encoding)
            .map_err(|reason| Error::bank(&manifest_path, reason))?;
        check_file_list(folder, &manifest)?;

        let mut size: Option<(usize, usize, PathBuf)> = manifest
            .height_px
            .zip(manifest.width_px)
            .map(|(h, w)| (h as usize, w as usize, manifest_path.clone()));
        let mut planes = Vec::with_capacity(manifest.files.len());
        for file in &manifest.files {
            let path = dir.join(file);
            let image = folder
                .open(file)
                .map_err(|e| {
                    if e.kind() == io::ErrorKind::NotFound {
                        Error::bank(&path, "listed in the manifest but missing")
                    } else {
                        Error::io(&path, e)
                    }
                })
                .and_then(|source| decode_gray_png(source, &path))
                .map_err(|e| match e {
                    Error::Image { reason, .. } => Error::bank(&path, reason),
                    other => other,
                })?;
            if image.bit_depth != 16 {
                return Err(Error::bank(
                    &path,
                    format!("expected 16-bit samples, found {}-bit", image.bit_depth),
                ));
            }
            let dim = image.pixels.dim();
            match &size {
                Some((h, w, origin)) if (*h, *w) != dim => {
                    return Err(Error::bank(
                        &path,
                        format!(
                            "size {}x{} differs from {}x{} of {}",
                            dim.1,
                            dim.0,
                            w,
                            h,
                            origin
                                .file_name()
                                .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
                        ),
                    ));
                }
                Some(_) => {}
                None => size = Some((dim.0, dim.1, path.clone())),
            }
            planes.push(image.pixels);
        }
        let (height, width, _) = size.ok_or_else(|| Error::bank(&manifest_path, "no images"))?;
        let encoding = manifest.encoding;
        let mut images = Array3::<f32>::zeros((planes.len(), height, width));
        for (mut slot, plane) in images.axis_iter_mut(Axis(0)).zip(&planes) {
            slot.zip_mut_with(plane, |out, &v| *out = encoding.decode(v));
        }
        let recorded = manifest.content_sha256.clone();
        let bank = Self::from_parts(manifest, images)?;
        if let Some(recorded) = recorded {
            let actual = bank.content_sha256();
            if recorded != actual {
                return Err(Error::bank(
                    &manifest_path,
                    format!("content_sha256 {recorded} does not match the images ({actual})"),
                ));
            }
        }
        Ok(bank)
    }

    /// Rewrites `dir`'s manifest with the size and hash filled in (for imported captures).
    pub fn write_manifest_in(&self, dir: &Path) -> Result<()> {
        let target = dir.join(MANIFEST_FILE);
        let staging = dir.join(format!(".{MANIFEST_FILE}.partial-{}", std::process::id()));
        write_manifest(&staging, &self.manifest)?;
        fs::rename(&staging, &target).map_err(|e| Error::io(&target, e))
    }
}

fn render_wall(
    spec: &BankSpec,
    directions: &[nalgebra::Vector3<f64>],
    z_m: f64,
    height: usize,
    width: usize,
) -> Result<Array2<f32>> {
    let camera = &spec.camera;
    let psf = fine_psf(camera, &spec.aperture, &spec.psf_model, z_m)?;
    let mut electrons = Array2::<f64>::zeros((height, width));
    for dot in spec.projector.dots_on_plane(camera, directions, z_m) {
        let signal = spec.projector.dot_electrons(
            camera,
            &spec.aperture,
            directions.len(),
            spec.wall_albedo,
            dot.point_in_camera,
        );
        let (col, row) = (dot.x_px.round(), dot.y_px.round());
        let kernel = psf.kernel((dot.x_px - col, dot.y_px - row));
        let r = kernel.radius as i64;
        let (col, row) = (col as i64, row as i64);
        let (row0, col0) = ((row - r).max(0), (col - r).max(0));
        let (row1, col1) = (
            (row + r + 1).min(height as i64),
            (col + r + 1).min(width as i64),
        );
        if row0 >= row1 || col0 >= col1 {
            continue;
        }
        let source = kernel.values.slice(s![
            (row0 - row + r) as usize..(row1 - row + r) as usize,
            (col0 - col + r) as usize..(col1 - col + r) as usize
        ]);
        let mut target = electrons.slice_mut(s![
            row0 as usize..row1 as usize,
            col0 as usize..col1 as usize
        ]);
        target.zip_mut_with(&source, |e, &k| *e += signal * f64::from(k));
    }
    let sensor = &camera.sensor;
    let bins = sensor.binning_area();
    Ok(electrons.mapv(|e| sensor.expected_linear(e / bins) as f32))
}

fn file_name(index: usize, z_m: f64) -> String {
    format!("{index:02}_z{z_m:.3}m.png")
}

pub(crate) fn validate_depths(depths_m: &[f64]) -> std::result::Result<(), String> {
    if depths_m.is_empty() {
        return Err("depths_m is empty".into());
    }
    if let Some(bad) = depths_m.iter().find(|z| !(z.is_finite() && **z > 0.0)) {
        return Err(format!("depth {bad} m is not a finite positive distance"));
    }
    for pair in depths_m.windows(2) {
        if pair[1] == pair[0] {
            return Err(format!("duplicate depth {} m", pair[0]));
        }
        if pair[1] < pair[0] {
            return Err(format!(
                "depths must be ascending: {} m follows {} m",
                pair[1], pair[0]
            ));
        }
    }
    Ok(())
}

fn validate_encoding(encoding: PngEncoding) -> std::result::Result<(), String> {
    if encoding.black_level >= encoding.white_level {
        return Err(format!(
            "encoding black_level {} must be below white_level {}",
            encoding.black_level, encoding.white_level
        ));
    }
    Ok(())
}

/// The files of a bank folder, wherever they are, so that [`PsfBank::load`] and
/// [`PsfBank::from_files`] run the same checks.
trait BankFolder {
    /// The folder, for error messages.
    fn dir(&self) -> &Path;
    /// The manifest's text; `NotFound` when there is none.
    fn read_manifest(&self) -> io::Result<String>;
    /// The names of every file in the folder.
    fn file_names(&self) -> io::Result<Vec<String>>;
    /// One file's contents; `NotFound` when there is no such file.
    fn open(&self, name: &str) -> io::Result<impl BufRead + Seek>;
}

struct DiskFolder<'a>(&'a Path);

impl BankFolder for DiskFolder<'_> {
    fn dir(&self) -> &Path {
        self.0
    }

    fn read_manifest(&self) -> io::Result<String> {
        fs::read_to_string(self.0.join(MANIFEST_FILE))
    }

    fn file_names(&self) -> io::Result<Vec<String>> {
        fs::read_dir(self.0)?
            .map(|entry| entry.map(|e| e.file_name().to_string_lossy().into_owned()))
            .collect()
    }

    fn open(&self, name: &str) -> io::Result<impl BufRead + Seek> {
        File::open(self.0.join(name)).map(BufReader::new)
    }
}

struct MemoryFolder<'a> {
    dir: &'a Path,
    files: &'a BTreeMap<String, Vec<u8>>,
}

impl BankFolder for MemoryFolder<'_> {
    fn dir(&self) -> &Path {
        self.dir
    }

    fn read_manifest(&self) -> io::Result<String> {
        let bytes = self.file(MANIFEST_FILE)?;
        String::from_utf8(bytes.to_vec()).map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e))
    }

    fn file_names(&self) -> io::Result<Vec<String>> {
        Ok(self.files.keys().cloned().collect())
    }

    fn open(&self, name: &str) -> io::Result<impl BufRead + Seek> {
        self.file(name).map(Cursor::new)
    }
}

impl MemoryFolder<'_> {
    fn file(&self, name: &str) -> io::Result<&[u8]> {
        self.files
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| io::ErrorKind::NotFound.into())
    }
}

/// The manifest's files must be plain, distinct names, and the folder may hold no other PNG.
fn check_file_list(folder: &impl BankFolder, manifest: &BankManifest) -> Result<()> {
    let dir = folder.dir();
    let manifest_path = dir.join(MANIFEST_FILE);
    if manifest.files.len() != manifest.depths_m.len() {
        return Err(Error::bank(
            &manifest_path,
            format!(
                "{} files listed for {} depths",
                manifest.files.len(),
                manifest.depths_m.len()
            ),
        ));
    }
    let mut listed = BTreeSet::new();
    for file in &manifest.files {
        let plain = Path::new(file)
            .file_name()
            .is_some_and(|n| n == file.as_str());
        if !plain {
            return Err(Error::bank(
                &manifest_path,
                format!("file {file:?} must be a plain name inside the bank folder"),
            ));
        }
        if !listed.insert(file.as_str()) {
            return Err(Error::bank(
                &manifest_path,
                format!("file {file:?} is listed twice"),
            ));
        }
    }
    let mut extra: Vec<String> = folder
        .file_names()
        .map_err(|e| Error::io(dir, e))?
        .into_iter()
        .filter(|name| {
            let is_png = Path::new(name)
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("png"));
            is_png && !listed.contains(name.as_str())
        })
        .collect();
    extra.sort();
    if let Some(first) = extra.first() {
        return Err(Error::bank(
            dir.join(first),
            "PNG not listed in the manifest (extra file)",
        ));
    }
    Ok(())
}

fn write_manifest(path: &Path, manifest: &BankManifest) -> Result<()> {
    let text = serde_json::to_string_pretty(manifest)
        .map_err(|e| Error::bank(path, format!("cannot serialise manifest: {e}")))?;
    fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
}

/// A hidden sibling of `dir` for staging or retiring a folder.
fn sibling(dir: &Path, role: &str) -> Result<PathBuf> {
    let name = dir
        .file_name()
        .ok_or_else(|| Error::bank(dir, "destination must name a folder"))?
        .to_string_lossy()
        .into_owned();
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    Ok(parent.join(format!(".{name}.{role}-{}-{nanos}", std::process::id())))
}

/// Moves `staging` to `dir`, retiring an existing `dir` only after the move succeeds.
fn replace_dir(staging: &Path, dir: &Path) -> Result<()> {
    let retired = if dir.exists() {
        let retired = sibling(dir, "old")?;
        fs::rename(dir, &retired).map_err(|e| Error::io(dir, e))?;
        Some(retired)
    } else {
        None
    };
    if let Err(e) = fs::rename(staging, dir) {
        if let Some(retired) = &retired {
            // Put the previous bank back so that nothing is lost.
            let _ = fs::rename(retired, dir);
        }
        let _ = fs::remove_dir_all(staging);
        return Err(Error::io(dir, e));
    }
    if let Some(retired) = retired {
        fs::remove_dir_all(&retired).map_err(|e| Error::io(&retired, e))?;
    }
    Ok(())
}
