//! Aperture masks: what the lens pupil lets through.
//!
//! Every aperture is a transmission map over the pupil, stored as a grid of cells in image
//! orientation (row 0 at the top, as the far-side PSF appears on the sensor). The grid's
//! open extent spans the full effective aperture diameter D = f / N, times
//! [`Aperture::diameter_fraction`] for a stop smaller than the lens (the pinhole).

use std::path::Path;

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Levin et al. 2007, 13×13, 1 = open (FACTS.md; transcribed, not verified against the paper).
const LEVIN_13: [&str; 13] = [
    "0000000000000",
    "0001101011000",
    "0000001000000",
    "0110000000110",
    "0010011100100",
    "0100001000010",
    "0100111110010",
    "0100001000010",
    "0010011100100",
    "0110000000110",
    "0000001000000",
    "0001101011000",
    "0000000000000",
];

/// Zhou & Nayar 2009, 13×13, asymmetric (FACTS.md).
const ZHOU_NAYAR_13: [&str; 13] = [
    "0000000000000",
    "0001011111000",
    "0000000110000",
    "0101000111110",
    "0100111100010",
    "0110000001010",
    "0110111001000",
    "0110100011010",
    "0110100000010",
    "0110010100110",
    "0011100111100",
    "0000000111000",
    "0000000000000",
];

/// Cells across a rasterised disc, and sub-samples per cell side for its edge coverage.
const DISC_CELLS: usize = 63;
const DISC_SUBSAMPLES: usize = 8;

/// The f-number of the paper's pinhole comparison (§VI-B).
pub const PINHOLE_F_NUMBER: f64 = 8.0;

/// The geometric form of an aperture, kept so that wave optics can sample it exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Shape {
    /// A grid of cells with transmissions in 0..=1 (row 0 at the top).
    Grid(Vec<Vec<f32>>),
    /// A clear circular opening.
    Disc,
}

/// An aperture: a named shape plus the fraction of the lens pupil it spans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Aperture {
    /// What the user called it: `coded`, `zhou-nayar`, `open`, `pinhole`, or a file name.
    pub name: String,
    /// Its shape, cropped to the bounding box of its open cells.
    pub shape: Shape,
    /// Diameter of the opening relative to the lens's effective aperture (1 = full pupil).
    pub diameter_fraction: f64,
}

impl Aperture {
    /// Parses a user's choice: one of the built-in names or a path to a mask PNG.
    /// `lens_f_number` sizes the pinhole (f/8 on the same lens).
    pub fn from_spec(spec: &str, lens_f_number: f64) -> Result<Self> {
        match spec {
            "coded" | "levin" => Ok(Self::levin()),
            "zhou-nayar" => Ok(Self::zhou_nayar()),
            "open" => Ok(Self::open()),
            "pinhole" => Self::pinhole(lens_f_number),
            path => Self::from_png(Path::new(path)),
        }
    }

    /// The Levin 13×13 coded mask, the paper's (and the default) aperture.
    pub fn levin() -> Self {
        Self::from_rows("coded", &LEVIN_13)
    }

    /// The Zhou–Nayar 13×13 mask, an asymmetric alternative.
    pub fn zhou_nayar() -> Self {
        Self::from_rows("zhou-nayar", &ZHOU_NAYAR_13)
    }

    /// The fully open circular pupil (f/1.4 on the paper's lens).
    pub fn open() -> Self {
        Self {
            name: "open".into(),
            shape: Shape::Disc,
            diameter_fraction: 1.0,
        }
    }

    /// The same lens stopped down to f/8.
    pub fn pinhole(lens_f_number: f64) -> Result<Self> {
        if !(lens_f_number > 0.0 && lens_f_number <= PINHOLE_F_NUMBER) {
            return Err(Error::invalid(
                "f_number",
                format!(
                    "a pinhole at f/{PINHOLE_F_NUMBER} needs a faster lens, got f/{lens_f_number}"
                ),
            ));
        }
        Ok(Self {
            name: "pinhole".into(),
            shape: Shape::Disc,
            diameter_fraction: lens_f_number / PINHOLE_F_NUMBER,
        })
    }

    /// A mask from a grayscale PNG (8- or 16-bit; white = open), cropped to its open cells.
    pub fn from_png(path: &Path) -> Result<Self> {
        let image = crate::image_io::read_gray_png(path)?;
        let max = f32::from(image.max_value);
        let cells = image
            .pixels
            .rows()
            .into_iter()
            .map(|row| row.iter().map(|&v| f32::from(v) / max).collect())
            .collect::<Vec<Vec<f32>>>();
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        let grid = crop_to_open(&cells).ok_or_else(|| Error::Image {
            path: path.to_path_buf(),
            reason: "mask has no open (non-black) pixel".into(),
        })?;
        Ok(Self {
            name,
            shape: Shape::Grid(grid),
            diameter_fraction: 1.0,
        })
    }

    fn from_rows(name: &str, rows: &[&str]) -> Self {
        let cells: Vec<Vec<f32>> = rows
            .iter()
            .map(|row| row.bytes().map(|b| f32::from(b == b'1')).collect())
            .collect();
        let grid = crop_to_open(&cells).unwrap_or_default();
        Self {
            name: name.into(),
            shape: Shape::Grid(grid),
            diameter_fraction: 1.0,
        }
    }

    /// Checks the shape's cell values and the diameter fraction.
    pub fn validate(&self) -> Result<()> {
        if !(self.diameter_fraction > 0.0 && self.diameter_fraction <= 1.0) {
            return Err(Error::invalid(
                "diameter_fraction",
                format!("must be in (0, 1], got {}", self.diameter_fraction),
            ));
        }
        if let Shape::Grid(rows) = &self.shape {
            let width = rows.first().map_or(0, Vec::len);
            if width == 0 || rows.iter().any(|r| r.len() != width) {
                return Err(Error::invalid(
                    "aperture",
                    "grid must be a non-empty rectangle",
                ));
            }
            if rows.iter().flatten().any(|&t| !(0.0..=1.0).contains(&t)) {
                return Err(Error::invalid("aperture", "transmissions must be in 0..=1"));
            }
            if rows.iter().flatten().all(|&t| t == 0.0) {
                return Err(Error::invalid("aperture", "mask has no open cell"));
            }
        }
        Ok(())
    }

    /// The transmission grid to integrate over: the mask cells, or a disc rasterised with
    /// area coverage at its edge. Rows × columns; the longer side spans the opening.
    pub fn transmission_grid(&self) -> Array2<f64> {
        match &self.shape {
            Shape::Grid(rows) => {
                let width = rows.first().map_or(0, Vec::len);
                Array2::from_shape_fn((rows.len(), width), |(r, c)| f64::from(rows[r][c]))
            }
            Shape::Disc => disc_coverage(DISC_CELLS, DISC_SUBSAMPLES),
        }
    }

    /// Transmission at a point of the pupil in units of the opening's diameter, centred
    /// (−0.5..0.5 on the longer side; y down). Used to sample the pupil for wave optics.
    pub fn transmission_at(&self, x: f64, y: f64) -> f64 {
        match &self.shape {
            Shape::Disc => f64::from(x * x + y * y <= 0.25),
            Shape::Grid(rows) => {
                let height = rows.len();
                let width = rows.first().map_or(0, Vec::len);
                let side = height.max(width) as f64;
                let col = (x * side + width as f64 / 2.0).floor();
                let row = (y * side + height as f64 / 2.0).floor();
                if col < 0.0 || row < 0.0 || col >= width as f64 || row >= height as f64 {
                    0.0
                } else {
                    f64::from(rows[row as usize][col as usize])
                }
            }
        }
    }

    /// Area that lets light through, relative to a clear disc of the lens's full aperture.
    /// This scales the photons a dot delivers (the pinhole's is (1.4/8)² ≈ 0.031).
    pub fn throughput(&self) -> f64 {
        let grid = self.transmission_grid();
        let side = grid.nrows().max(grid.ncols()) as f64;
        let open_area = grid.sum() / (side * side) * self.diameter_fraction.powi(2);
        open_area / (std::f64::consts::PI / 4.0)
    }
}

/// Crops a cell grid to the bounding box of its open cells; `None` when nothing is open.
fn crop_to_open(cells: &[Vec<f32>]) -> Option<Vec<Vec<f32>>> {
    let open_rows: Vec<usize> = (0..cells.len())
        .filter(|&r| cells[r].iter().any(|&t| t > 0.0))
        .collect();
    let width = cells.first().map_or(0, Vec::len);
    let open_cols: Vec<usize> = (0..width)
        .filter(|&c| cells.iter().any(|row| row.get(c).is_some_and(|&t| t > 0.0)))
        .collect();
    let (&r0, &r1) = (open_rows.first()?, open_rows.last()?);
    let (&c0, &c1) = (open_cols.first()?, open_cols.last()?);
    Some(
        cells[r0..=r1]
            .iter()
            .map(|row| row[c0..=c1].to_vec())
            .collect(),
    )
}

/// A disc inscribed in an `n`×`n` grid, each cell holding the fraction of it inside the disc.
fn disc_coverage(n: usize, subsamples: usize) -> Array2<f64> {
    let radius = n as f64 / 2.0;
    let step = 1.0 / subsamples as f64;
    Array2::from_shape_fn((n, n), |(r, c)| {
        let mut inside = 0usize;
        for i in 0..subsamples {
            for j in 0..subsamples {
                let y = r as f64 + (i as f64 + 0.5) * step - radius;
                let x = c as f64 + (j as f64 + 0.5) * step - radius;
                inside += usize::from(x * x + y * y <= radius * radius);
            }
        }
        inside as f64 / (subsamples * subsamples) as f64
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levin_mask_matches_facts() {
        let levin = Aperture::levin();
        let grid = levin.transmission_grid();
        // The closed outer ring is cropped: 11×11 cells, 43 open, symmetric in both axes.
        assert_eq!(grid.dim(), (11, 11));
        assert_eq!(grid.sum(), 43.0);
        let mut flipped = grid.clone();
        flipped.invert_axis(ndarray::Axis(0));
        assert_eq!(flipped, grid);
        flipped.invert_axis(ndarray::Axis(1));
        assert_eq!(flipped, grid);
    }

    #[test]
    fn zhou_nayar_is_asymmetric() {
        let grid = Aperture::zhou_nayar().transmission_grid();
        let mut rotated = grid.clone();
        rotated.invert_axis(ndarray::Axis(0));
        rotated.invert_axis(ndarray::Axis(1));
        assert_ne!(rotated, grid);
    }

    #[test]
    fn throughput_of_disc_and_pinhole() {
        let open = Aperture::open().throughput();
        assert!((open - 1.0).abs() < 0.01, "open throughput {open}");
        let pinhole = Aperture::pinhole(1.4).expect("valid").throughput();
        assert!((pinhole - (1.4f64 / 8.0).powi(2)).abs() < 0.001);
        // 43 open cells of an 11×11 square over a disc of the same diameter.
        let coded = Aperture::levin().throughput();
        assert!((coded - 43.0 / 121.0 / (std::f64::consts::PI / 4.0)).abs() < 1e-9);
    }

    #[test]
    fn unknown_spec_is_treated_as_missing_file() {
        let err = Aperture::from_spec("no-such-mask.png", 1.4).unwrap_err();
        assert!(err.to_string().contains("no-such-mask.png"), "{err}");
    }
}
