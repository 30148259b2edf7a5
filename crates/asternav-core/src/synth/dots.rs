//! Which dot each bank pixel belongs to, so that dot dropout can remove whole dots.
//!
//! A bank pixel belongs to the nearest dot centre within [`LABEL_RADIUS_PX`] (a Voronoi
//! partition); pixels farther from every centre belong to no dot and are never dropped.
//! Where neighbouring PSFs overlap (far planes), a dropped dot takes its Voronoi cell with
//! it, so a little of its neighbours' light goes too: an approximation.
//!
//! Centres come from the bank's recorded projector and camera when it has a spec (exact),
//! and otherwise from local maxima of the smoothed image (approximate: a coded PSF has
//! several lobes, so one dot may be split into a few "dots").

use crate::bank::PsfBank;

/// How far from a dot centre its pixels can be, working pixels.
pub(crate) const LABEL_RADIUS_PX: usize = 24;
/// Smoothing radius before peak detection in banks without a spec, pixels.
const DETECT_BLUR_PX: usize = 3;
/// Peaks closer than this to a higher peak are suppressed, pixels.
const DETECT_SUPPRESS_PX: usize = 5;
/// Peaks dimmer than this fraction of the brightest are ignored.
const DETECT_THRESHOLD: f32 = 0.05;

/// Per bank plane: the dot label of each pixel (row-major, bank size) and the number of
/// dots; label `dot_count` means "no dot".
#[derive(Debug, Clone)]
pub(crate) struct DotLabels {
    pub(crate) labels: Vec<Vec<u32>>,
    pub(crate) dot_counts: Vec<usize>,
}

impl DotLabels {
    pub(crate) fn build(bank: &PsfBank) -> Self {
        let (planes, height, width) = bank.images.dim();
        let exact = bank.manifest.spec.as_ref().and_then(|spec| {
            // A pattern file that cannot be read here falls back to detection.
            let directions = spec.projector.directions().ok()?;
            Some(
                spec.depths_m
                    .iter()
                    .map(|&z_m| {
                        spec.projector
                            .dots_on_plane(&spec.camera, &directions, z_m)
                            .iter()
                            .map(|dot| (dot.x_px, dot.y_px))
                            .collect::<Vec<_>>()
                    })
                    .collect::<Vec<_>>(),
            )
        });
        let mut labels = Vec::with_capacity(planes);
        let mut dot_counts = Vec::with_capacity(planes);
        for plane in 0..planes {
            let centres = match &exact {
                Some(per_plane) if per_plane.len() == planes => per_plane[plane].clone(),
                _ => detect_peaks(bank, plane),
            };
            let plane_labels = voronoi(&centres, height, width);
            labels.push(plane_labels);
            dot_counts.push(centres.len());
        }
        Self { labels, dot_counts }
    }
}

fn voronoi(centres: &[(f64, f64)], height: usize, width: usize) -> Vec<u32> {
    let none = centres.len() as u32;
    let mut labels = vec![none; height * width];
    let mut best = vec![f64::MAX; height * width];
    let reach = LABEL_RADIUS_PX as f64;
    for (index, &(cx, cy)) in centres.iter().enumerate() {
        let x0 = (cx - reach).ceil().max(0.0) as usize;
        let y0 = (cy - reach).ceil().max(0.0) as usize;
        let x1 = ((cx + reach).floor() + 1.0).clamp(0.0, width as f64) as usize;
        let y1 = ((cy + reach).floor() + 1.0).clamp(0.0, height as f64) as usize;
        for y in y0..y1 {
            for x in x0..x1 {
                let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                let p = y * width + x;
                if d2 <= reach * reach && d2 < best[p] {
                    best[p] = d2;
                    labels[p] = index as u32;
                }
            }
        }
    }
    labels
}

/// Local maxima of the box-smoothed plane, brightest first wins within the suppression
/// radius.
fn detect_peaks(bank: &PsfBank, plane: usize) -> Vec<(f64, f64)> {
    let image = bank.image(plane);
    let (height, width) = image.dim();
    let r = DETECT_BLUR_PX as isize;
    let mut smooth = vec![0.0f32; height * width];
    for y in 0..height {
        for x in 0..width {
            let mut sum = 0.0;
            for dy in -r..=r {
                for dx in -r..=r {
                    let yy = (y as isize + dy).clamp(0, height as isize - 1) as usize;
                    let xx = (x as isize + dx).clamp(0, width as isize - 1) as usize;
                    sum += image[(yy, xx)];
                }
            }
            smooth[y * width + x] = sum;
        }
    }
    let max = smooth.iter().copied().fold(0.0f32, f32::max);
    if max <= 0.0 {
        return Vec::new();
    }
    let s = DETECT_SUPPRESS_PX as isize;
    let mut peaks = Vec::new();
    for y in 0..height {
        for x in 0..width {
            let v = smooth[y * width + x];
            if v < DETECT_THRESHOLD * max {
                continue;
            }
            let p = (y * width + x) as isize;
            let mut is_peak = true;
            'window: for dy in -s..=s {
                for dx in -s..=s {
                    let (yy, xx) = (y as isize + dy, x as isize + dx);
                    if yy < 0 || xx < 0 || yy >= height as isize || xx >= width as isize {
                        continue;
                    }
                    let q = yy * width as isize + xx;
                    let w = smooth[q as usize];
                    // Ties go to the earlier pixel so that a plateau gives one peak.
                    if w > v || (w == v && q < p) {
                        is_peak = false;
                        break 'window;
                    }
                }
            }
            if is_peak {
                peaks.push((x as f64, y as f64));
            }
        }
    }
    peaks
}
