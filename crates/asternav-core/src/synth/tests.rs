//! Tests of the generator against expectations computed independently of its code paths.

use std::sync::{Arc, OnceLock};

use ndarray::Array3;

use super::*;
use crate::bank::{BankManifest, BankSource, BankSpec, PngEncoding};
use crate::optics::Aperture;

/// A simulated three-plane bank at the default 384×288, built once per test binary.
fn simulated_bank() -> Arc<PsfBank> {
    static BANK: OnceLock<Arc<PsfBank>> = OnceLock::new();
    BANK.get_or_init(|| {
        let spec = BankSpec {
            depths_m: vec![0.75, 1.5, 2.5],
            ..Default::default()
        };
        Arc::new(PsfBank::simulate(&spec).expect("simulated bank"))
    })
    .clone()
}

/// A captured-style bank (no spec) from explicit images.
fn bank_from_images(depths_m: Vec<f64>, images: Array3<f32>, spec: Option<BankSpec>) -> PsfBank {
    let files = (0..depths_m.len()).map(|i| format!("{i}.png")).collect();
    let manifest = BankManifest {
        format_version: crate::bank::FORMAT_VERSION,
        source: BankSource::Captured,
        depths_m,
        files,
        width_px: None,
        height_px: None,
        encoding: PngEncoding::default(),
        spec,
        content_sha256: None,
    };
    PsfBank::from_parts(manifest, images).expect("bank from parts")
}

/// Every randomisation and noise source off; geometry, α, crops and flips still random.
fn clean_config() -> SynthConfig {
    let defaults = SynthConfig::default();
    SynthConfig {
        gaussian_sigma: [0.0, 0.0],
        w_ref: [0.02, 0.1],
        alpha: defaults.alpha,
        alpha_log_uniform: defaults.alpha_log_uniform,
        random_flips: defaults.random_flips,
        ..SynthConfig::paper()
    }
}

struct Sample {
    image: Vec<f32>,
    depth: Vec<f32>,
    valid: Vec<bool>,
    record: SampleRecord,
    reference: Vec<f32>,
}

fn sample(generator: &Generator, seed: u64, index: u64) -> Sample {
    let (h, w) = generator.size_px();
    let mut scratch = generator.new_scratch();
    let mut s = Sample {
        image: vec![0.0; h * w],
        depth: vec![0.0; h * w],
        valid: vec![false; h * w],
        record: SampleRecord::default(),
        reference: Vec::new(),
    };
    generator.generate_sample(
        seed,
        index,
        &mut scratch,
        &mut s.image,
        &mut s.depth,
        &mut s.valid,
        &mut s.record,
    );
    s.reference = scratch.reference().to_vec();
    s
}

/// Independent crop mapping: shift modulo the bank size, then mirror.
fn crop_value(bank: &PsfBank, plane: usize, layer: &LayerRecord, y: usize, x: usize) -> f32 {
    let (_, bh, bw) = bank.images.dim();
    let mut r = (y + layer.crop_offset_px[0]) % bh;
    let mut c = (x + layer.crop_offset_px[1]) % bw;
    if layer.flip_y {
        r = bh - 1 - r;
    }
    if layer.flip_x {
        c = bw - 1 - c;
    }
    bank.images[(plane, r, c)]
}

/// The polygon that owns pixel (x, y) by brute-force point-in-polygon over the record's
/// polygons, choosing the smallest depth (then the earliest drawn) among those covering it.
fn owner(record: &SampleRecord, x: usize, y: usize) -> Option<LayerRecord> {
    record
        .polygons
        .iter()
        .filter(|l| point_in_polygon(record.vertices_of(l), x as f64, y as f64))
        .min_by(|a, b| {
            a.depth_m
                .total_cmp(&b.depth_m)
                .then(a.draw_index.cmp(&b.draw_index))
        })
        .copied()
}

#[test]
fn ground_truth_is_a_plane_or_far() {
    let bank = simulated_bank();
    let generator = Generator::new(bank.clone(), &SynthConfig::default()).expect("generator");
    let planes: Vec<f32> = bank.depths_m().iter().map(|&z| z as f32).collect();
    let mut buffers = generator.new_buffers(12);
    generator.generate_batch(3, 0, &mut buffers).expect("batch");
    let (mut far, mut near) = (0usize, 0usize);
    for (d, v) in buffers.depth.iter().zip(buffers.valid.iter()) {
        if *v {
            assert!(planes.contains(d), "depth {d} is not a plane");
            near += 1;
        } else {
            assert_eq!(*d, FAR_DEPTH_M);
            far += 1;
        }
    }
    assert!(near > 0 && far > 0, "expected both returns and far pixels");
    assert!(buffers.image.iter().all(|v| v.is_finite() && *v <= 1.0));
}

#[test]
fn noise_free_image_is_alpha_crop_plus_reference_and_nearest_wins() {
    let bank = simulated_bank();
    let config = SynthConfig {
        background_far_prob: 0.5,
        ..clean_config()
    };
    let generator = Generator::new(bank.clone(), &config).expect("generator");
    let (h, w) = generator.size_px();
    let mut checked_polygon_pixels = 0usize;
    for k in 0..4 {
        let s = sample(&generator, 11, k);
        let r = &s.record;
        assert!(r.polygons.windows(2).all(|p| p[0].depth_m <= p[1].depth_m));
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let (layer, is_polygon) = match owner(r, x, y) {
                    Some(l) => (l, true),
                    None => (r.background, false),
                };
                let dots = if layer.far {
                    0.0
                } else {
                    layer.alpha * crop_value(&bank, layer.plane, &layer, y, x)
                };
                let expected = (dots + r.w_ref * s.reference[p]).min(1.0);
                assert_eq!(s.image[p], expected, "sample {k} pixel ({x}, {y})");
                let expected_depth = if layer.far {
                    FAR_DEPTH_M
                } else {
                    layer.depth_m
                };
                assert_eq!(s.depth[p], expected_depth);
                assert_eq!(s.valid[p], !layer.far);
                checked_polygon_pixels += usize::from(is_polygon);
            }
        }
    }
    assert!(checked_polygon_pixels > 1000);
}

#[test]
fn hand_placed_nearer_polygon_occludes_farther_one() {
    // Constant planes make the winner readable from the image alone.
    let images = Array3::from_shape_fn((3, 64, 96), |(i, _, _)| [0.9f32, 0.5, 0.2][i]);
    let bank = bank_from_images(vec![1.0, 2.0, 3.0], images, None);
    let config = SynthConfig {
        reference: ReferenceSource::None,
        ..clean_config()
    };
    let generator = Generator::new(bank, &config).expect("generator");
    let square = |x0: f64, y0: f64, x1: f64, y1: f64| [[x0, y0], [x1, y0], [x1, y1], [x0, y1]];
    let far = LayerRecord {
        plane: 2,
        depth_m: 3.0,
        alpha: 1.0,
        draw_index: 0,
        vertex_start: 0,
        vertex_count: 4,
        ..Default::default()
    };
    let near = LayerRecord {
        plane: 0,
        depth_m: 1.0,
        alpha: 1.0,
        draw_index: 1,
        vertex_start: 4,
        vertex_count: 4,
        ..Default::default()
    };
    let mut vertices = square(10.5, 10.5, 50.5, 40.5).to_vec();
    vertices.extend(square(30.5, 20.5, 70.5, 55.5));
    let mut record = SampleRecord {
        laser_gain: 1.0,
        exposure_gain: 1.0,
        background: LayerRecord {
            far: true,
            ..Default::default()
        },
        // The farther polygon is listed (and drawn) first on purpose.
        polygons: vec![far, near],
        vertices_px: vertices,
        ..Default::default()
    };
    let (h, w) = generator.size_px();
    let (mut image, mut depth, mut valid) =
        (vec![0.0; h * w], vec![0.0; h * w], vec![false; h * w]);
    let mut scratch = generator.new_scratch();
    generator.render_record(
        &mut record,
        &mut scratch,
        &mut image,
        &mut depth,
        &mut valid,
    );
    let at = |x: usize, y: usize| (image[y * w + x], depth[y * w + x], valid[y * w + x]);
    // The bank quantised the plane values to 16 bits; read them back from it.
    let plane_value = |i: usize| generator.bank().images[(i, 0, 0)];
    let (near_value, far_value) = (plane_value(0), plane_value(2));
    assert!((near_value - 0.9).abs() < 1e-4 && (far_value - 0.2).abs() < 1e-4);
    assert_eq!(
        at(40, 30),
        (near_value, 1.0, true),
        "overlap: the nearer polygon wins"
    );
    assert_eq!(at(20, 15), (far_value, 3.0, true), "farther polygon alone");
    assert_eq!(at(60, 50), (near_value, 1.0, true), "nearer polygon alone");
    assert_eq!(at(5, 5), (0.0, FAR_DEPTH_M, false), "far background");
    // Pixel centres x = 11..=50 are inside the first square's columns, 10 and 51 are not.
    assert_eq!(at(11, 15).1, 3.0);
    assert_eq!(at(10, 15).1, FAR_DEPTH_M);
    assert_eq!(at(50, 15).1, 3.0);
    assert_eq!(at(51, 15).1, FAR_DEPTH_M);
}

#[test]
fn regeneration_is_bit_identical_across_batches_and_threads() {
    let generator = Generator::new(simulated_bank(), &SynthConfig::default()).expect("generator");
    let mut wide = generator.new_buffers(6);
    generator.generate_batch(99, 10, &mut wide).expect("batch");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let mut narrow = generator.new_buffers(3);
    pool.install(|| generator.generate_batch(99, 13, &mut narrow))
        .expect("batch");
    let (h, w) = generator.size_px();
    let bits = |a: &Array4<f32>, n: usize| -> Vec<u32> {
        a.index_axis(ndarray::Axis(0), n)
            .iter()
            .map(|v| v.to_bits())
            .collect()
    };
    for i in 0..3 {
        assert_eq!(
            bits(&wide.image, 3 + i),
            bits(&narrow.image, i),
            "sample {}",
            13 + i
        );
        assert_eq!(bits(&wide.depth, 3 + i), bits(&narrow.depth, i));
        assert_eq!(wide.records[3 + i], narrow.records[i]);
    }
    // Caller-owned slices give the same samples.
    let pixels = h * w;
    let (mut image, mut depth) = (vec![0.0f32; 2 * pixels], vec![0.0f32; 2 * pixels]);
    let mut valid = vec![false; 2 * pixels];
    let mut records = vec![SampleRecord::default(); 2];
    let mut scratch = Vec::new();
    generator
        .generate_into(
            99,
            14,
            &mut image,
            &mut depth,
            &mut valid,
            &mut records,
            &mut scratch,
        )
        .expect("into");
    let into_bits: Vec<u32> = image[..pixels].iter().map(|v| v.to_bits()).collect();
    assert_eq!(into_bits, bits(&wide.image, 4));
    assert_eq!(records[1], wide.records[5]);
    // An index list in any order gives the same samples in its slots.
    let mut records = vec![SampleRecord::default(); 2];
    generator
        .generate_indices_into(
            99,
            &[15, 12],
            &mut image,
            &mut depth,
            &mut valid,
            &mut records,
            &mut scratch,
        )
        .expect("indices");
    let first_bits: Vec<u32> = image[..pixels].iter().map(|v| v.to_bits()).collect();
    let second_bits: Vec<u32> = image[pixels..].iter().map(|v| v.to_bits()).collect();
    assert_eq!(first_bits, bits(&wide.image, 5));
    assert_eq!(second_bits, bits(&wide.image, 2));
    assert_eq!(records[1], wide.records[2]);
    assert!(
        generator
            .generate_indices_into(
                99,
                &[1],
                &mut image,
                &mut depth,
                &mut valid,
                &mut records,
                &mut scratch
            )
            .is_err()
    );
    let single = sample(&generator, 99, 14);
    let single_bits: Vec<u32> = single.image.iter().map(|v| v.to_bits()).collect();
    assert_eq!(single_bits, bits(&wide.image, 4));
    assert_eq!(single.image.len(), h * w);
    // Reusing the buffers gives the same again; another seed gives something else.
    generator.generate_batch(99, 10, &mut wide).expect("batch");
    assert_eq!(bits(&wide.image, 4), single_bits);
    let other = sample(&generator, 100, 14);
    assert_ne!(other.image, single.image);
}

#[test]
fn drawn_alpha_depths_and_counts_follow_the_config() {
    let bank = simulated_bank();
    let config = SynthConfig {
        polygon_count: [1, 4],
        alpha: [0.02, 1.0],
        alpha_log_uniform: true,
        ..SynthConfig::default()
    };
    let generator = Generator::new(bank.clone(), &config).expect("generator");
    let mut record = SampleRecord::default();
    let (bins, draws) = (10usize, 3000u64);
    let mut alpha_bins = vec![0usize; bins];
    let mut plane_counts = [0usize; 3];
    let mut count_hist = [0usize; 5];
    let mut far = 0usize;
    let (ln_lo, ln_hi) = (0.02f64.ln(), 1.0f64.ln());
    for k in 0..draws {
        let mut rng = stage_rng(5, k, STAGE_SCENE);
        generator.draw_scene(&mut rng, 5, k, &mut record);
        far += usize::from(record.background.far);
        count_hist[record.polygons.len()] += 1;
        for layer in &record.polygons {
            assert!((0.02f32..=1.0).contains(&layer.alpha));
            let a = f64::from(layer.alpha);
            let bin = (((a.ln() - ln_lo) / (ln_hi - ln_lo)) * bins as f64) as usize;
            alpha_bins[bin.min(bins - 1)] += 1;
            plane_counts[layer.plane] += 1;
            assert_eq!(layer.depth_m, bank.depths_m()[layer.plane] as f32);
        }
    }
    let chi_square = |observed: &[usize]| -> f64 {
        let total: usize = observed.iter().sum();
        let expected = total as f64 / observed.len() as f64;
        observed
            .iter()
            .map(|&o| (o as f64 - expected).powi(2) / expected)
            .sum()
    };
    // 99.9 % quantiles of χ² with 9, 2 and 3 degrees of freedom.
    assert!(
        chi_square(&alpha_bins) < 27.9,
        "ln α not uniform: {alpha_bins:?}"
    );
    assert!(
        chi_square(&plane_counts) < 13.8,
        "planes not uniform: {plane_counts:?}"
    );
    assert_eq!(count_hist[0], 0);
    assert!(chi_square(&count_hist[1..]) < 16.3, "counts {count_hist:?}");
    // Far background: p = 0.3, 4σ of a binomial over 3000 draws is about 0.033.
    let far_fraction = far as f64 / draws as f64;
    assert!(
        (far_fraction - 0.3).abs() < 0.034,
        "far fraction {far_fraction}"
    );

    // Uniform α: the mean of U(0.3, 1) is 0.65 (σ of the mean ≈ 0.0037 for 1000 layers).
    let paper = Generator::new(bank, &SynthConfig::paper()).expect("generator");
    let mut alphas = Vec::new();
    for k in 0..1000 {
        let mut rng = stage_rng(6, k, STAGE_SCENE);
        paper.draw_scene(&mut rng, 6, k, &mut record);
        assert!((0.3f32..=1.0).contains(&record.background.alpha));
        alphas.push(f64::from(record.background.alpha));
    }
    let mean = alphas.iter().sum::<f64>() / alphas.len() as f64;
    assert!((mean - 0.65).abs() < 0.02, "mean α {mean}");
}

#[test]
fn continuous_depth_interpolates_image_and_depth() {
    let bank = simulated_bank();
    let config = SynthConfig {
        continuous_depth_prob: 1.0,
        background_far_prob: 0.0,
        random_flips: false,
        reference: ReferenceSource::None,
        ..clean_config()
    };
    let generator = Generator::new(bank.clone(), &config).expect("generator");
    let (h, w) = generator.size_px();
    let depths = bank.depths_m();
    let s = sample(&generator, 21, 0);
    for layer in s.record.polygons.iter().chain([&s.record.background]) {
        let (z0, z1) = (depths[layer.plane], depths[layer.plane + 1]);
        let z = z0 + f64::from(layer.blend_t) * (z1 - z0);
        assert!((f64::from(layer.depth_m) - z).abs() < 1e-5);
    }
    for y in (0..h).step_by(7) {
        for x in (0..w).step_by(5) {
            let p = y * w + x;
            let layer = owner(&s.record, x, y).unwrap_or(s.record.background);
            let t = layer.blend_t;
            let a = crop_value(&bank, layer.plane, &layer, y, x);
            let b = crop_value(&bank, layer.plane + 1, &layer, y, x);
            let expected = (layer.alpha * ((1.0 - t) * a + t * b)).min(1.0);
            assert_eq!(s.image[p], expected);
            assert_eq!(s.depth[p], layer.depth_m);
            assert!(s.depth[p] >= 0.75 && s.depth[p] <= 2.5);
        }
    }
}

#[test]
fn soft_edges_blend_layers_with_weights_summing_to_one() {
    let images = Array3::from_shape_fn((2, 64, 96), |(i, _, _)| [0.8f32, 0.2][i]);
    let bank = bank_from_images(vec![1.0, 2.0], images, None);
    let config = SynthConfig {
        soft_edge_px: [3.0, 3.0],
        alpha: [1.0, 1.0],
        background_far_prob: 0.0,
        reference: ReferenceSource::None,
        ..clean_config()
    };
    let generator = Generator::new(bank, &config).expect("generator");
    let mut saw_blend = false;
    for k in 0..20 {
        let s = sample(&generator, 1, k);
        assert_eq!(s.record.soft_edge_px, 3);
        for &v in &s.image {
            // A convex combination of the two plane values.
            assert!((0.2 - 1e-4..=0.8 + 1e-4).contains(&v), "value {v}");
            saw_blend |= v > 0.25 && v < 0.75;
        }
    }
    assert!(saw_blend, "soft edges should produce intermediate values");
}

#[test]
fn dot_dropout_removes_dots() {
    let bank = simulated_bank();
    let base = SynthConfig {
        reference: ReferenceSource::None,
        background_far_prob: 0.0,
        polygon_count: [0, 0],
        ..clean_config()
    };
    let energy = |bank: Arc<PsfBank>, p: f64| -> f64 {
        let config = SynthConfig {
            dot_dropout_prob: p,
            ..base.clone()
        };
        let generator = Generator::new(bank, &config).expect("generator");
        (0..4)
            .map(|k| {
                sample(&generator, 2, k)
                    .image
                    .iter()
                    .map(|&v| f64::from(v))
                    .sum::<f64>()
            })
            .sum()
    };
    let (full, half, none) = (
        energy(bank.clone(), 0.0),
        energy(bank.clone(), 0.5),
        energy(bank.clone(), 1.0),
    );
    assert!(
        none < 0.02 * full,
        "all dots dropped leaves {none} of {full}"
    );
    assert!(
        (half / full - 0.5).abs() < 0.15,
        "half dropped: {half} of {full}"
    );
    // The same images without a spec: dots are found as peaks instead.
    let captured = Arc::new(bank_from_images(
        bank.depths_m().to_vec(),
        bank.images.clone(),
        None,
    ));
    let (full, none) = (energy(captured.clone(), 0.0), energy(captured, 1.0));
    assert!(
        none < 0.1 * full,
        "detected dots dropped leaves {none} of {full}"
    );
}

#[test]
fn gains_and_vignetting_scale_the_expected_image() {
    let bank = simulated_bank();
    let base = SynthConfig {
        w_ref: [0.05, 0.05],
        ..clean_config()
    };
    let scaled_config = SynthConfig {
        laser_gain: [0.5, 0.5],
        exposure_gain: [0.8, 0.8],
        vignetting: [0.5, 0.5],
        ..base.clone()
    };
    let plain = Generator::new(bank.clone(), &base).expect("generator");
    let scaled = Generator::new(bank, &scaled_config).expect("generator");
    let (h, w) = plain.size_px();
    let (a, b) = (sample(&plain, 8, 1), sample(&scaled, 8, 1));
    assert_eq!(a.depth, b.depth);
    let (cx, cy) = ((w as f32 - 1.0) / 2.0, (h as f32 - 1.0) / 2.0);
    for y in (0..h).step_by(3) {
        for x in (0..w).step_by(3) {
            let p = y * w + x;
            let reference = 0.05 * a.reference[p];
            let dots = a.image[p] - reference;
            let r_sq = (((x as f32 - cx) / cx).powi(2) + ((y as f32 - cy) / cy).powi(2)) / 2.0;
            let expected = (0.5 * dots + reference) * 0.8 * (1.0 - 0.5 * r_sq);
            assert!(
                (b.image[p] - expected).abs() < 1e-5,
                "({x}, {y}): {} vs {expected}",
                b.image[p]
            );
        }
    }
    // Corners are darkened to half, the centre not at all.
    let corner = (0.5 * (a.image[0] - 0.05 * a.reference[0]) + 0.05 * a.reference[0]) * 0.8 * 0.5;
    assert!((b.image[0] - corner).abs() < 1e-5);
}

#[test]
fn noise_and_randomisations_change_only_the_image() {
    let bank = simulated_bank();
    let clean = Generator::new(bank.clone(), &clean_config()).expect("generator");
    let noisy_config = SynthConfig {
        gaussian_sigma: [0.01, 0.01],
        sensor_noise: true,
        hot_pixel_rate: 1e-3,
        vignetting: [0.3, 0.3],
        ..clean_config()
    };
    let noisy = Generator::new(bank, &noisy_config).expect("generator");
    let (a, b) = (sample(&clean, 4, 2), sample(&noisy, 4, 2));
    assert_eq!(a.depth, b.depth, "noise must not move the scene");
    assert_eq!(a.record.polygons, b.record.polygons);
    assert!(b.record.hot_pixels > 0);
    let diff: Vec<f32> = a.image.iter().zip(&b.image).map(|(x, y)| y - x).collect();
    let mean = diff.iter().sum::<f32>() / diff.len() as f32;
    let rms = (diff.iter().map(|d| (d - mean).powi(2)).sum::<f32>() / diff.len() as f32).sqrt();
    assert!(rms > 0.009, "noise rms {rms}");
    let floor = Sensor::default().linear_from_dn(0.0) as f32;
    assert!(b.image.iter().all(|&v| (floor..=1.0).contains(&v)));
}

#[test]
fn reference_folder_is_loaded_resized_and_used() {
    let dir = tempfile::tempdir().expect("tempdir");
    // 32×48 source (twice the 16×24 output): a horizontal ramp.
    let ramp = ndarray::Array2::from_shape_fn((32, 48), |(_, x)| (x * 1000) as u16);
    crate::image_io::write_gray16_png(&dir.path().join("a.png"), &ramp).expect("png");
    let images = Array3::from_elem((1, 32, 64), 0.0f32);
    let bank = bank_from_images(vec![1.0], images, None);
    let config = SynthConfig {
        width_px: Some(24),
        height_px: Some(16),
        polygon_count: [0, 0],
        background_far_prob: 1.0,
        w_ref: [1.0, 1.0],
        reference: ReferenceSource::Folder {
            path: dir.path().to_path_buf(),
        },
        ..clean_config()
    };
    let generator = Generator::new(bank, &config).expect("generator");
    let s = sample(&generator, 0, 0);
    // Downscaling by 2 averages source columns 2x and 2x+1 of each output column.
    let row: Vec<f32> = s.image[..24].to_vec();
    let forward: Vec<f32> = (0..24)
        .map(|x| ((2 * x) as f32 + 0.5) * 1000.0 / 65535.0)
        .collect();
    let backward: Vec<f32> = forward.iter().rev().copied().collect();
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
    assert!(
        close(&row, &forward) || close(&row, &backward),
        "row {row:?}"
    );

    let hash = generator.reference_sha256().expect("folder hash");
    assert_eq!(hash.len(), 64);
    assert_eq!(
        Generator::new(simulated_bank(), &SynthConfig::default())
            .expect("generator")
            .reference_sha256(),
        None
    );

    let empty = tempfile::tempdir().expect("tempdir");
    let bad = SynthConfig {
        reference: ReferenceSource::Folder {
            path: empty.path().to_path_buf(),
        },
        ..config
    };
    let images = Array3::from_elem((1, 32, 64), 0.0f32);
    let err =
        Generator::new(bank_from_images(vec![1.0], images, None), &bad).expect_err("empty folder");
    assert!(matches!(
        err,
        Error::InvalidParameter {
            name: "reference",
            ..
        }
    ));
}

#[test]
fn rasteriser_agrees_with_point_in_polygon() {
    let (h, w) = (40usize, 50usize);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut vertices = Vec::new();
    let mut mask = vec![0.0f32; h * w];
    let mut crossings = Vec::new();
    for i in 0..50 {
        vertices.clear();
        let n = rng.random_range(3..12);
        random_polygon(
            &mut rng,
            (25.0, 20.0),
            18.0,
            n,
            i % 2 == 0,
            0.3,
            &mut vertices,
        );
        let rect = bounding_rect(&vertices, h, w);
        mask.fill(0.0);
        rasterise(&vertices, rect, w, &mut mask, &mut crossings);
        for y in 0..h {
            for x in 0..w {
                let inside = point_in_polygon(&vertices, x as f64, y as f64);
                assert_eq!(mask[y * w + x] == 1.0, inside, "polygon {i} at ({x}, {y})");
            }
        }
    }
    // A concave "L" checked by hand: its notch (x 3..=5, y 1..=2) is outside.
    let l_shape = [
        [0.5, 0.5],
        [2.5, 0.5],
        [2.5, 2.5],
        [5.5, 2.5],
        [5.5, 4.5],
        [0.5, 4.5],
    ];
    assert!(point_in_polygon(&l_shape, 1.0, 1.0));
    assert!(!point_in_polygon(&l_shape, 4.0, 1.0));
    assert!(point_in_polygon(&l_shape, 4.0, 3.0));
}

#[test]
fn bad_configs_name_their_field() {
    let cases: Vec<(&str, SynthConfig)> = vec![
        (
            "polygon_count",
            SynthConfig {
                polygon_count: [3, 2],
                ..Default::default()
            },
        ),
        (
            "vertex_count",
            SynthConfig {
                vertex_count: [2, 5],
                ..Default::default()
            },
        ),
        (
            "polygon_size_frac",
            SynthConfig {
                polygon_size_frac: [0.0, 0.5],
                ..Default::default()
            },
        ),
        (
            "concave_prob",
            SynthConfig {
                concave_prob: 1.5,
                ..Default::default()
            },
        ),
        (
            "background_far_prob",
            SynthConfig {
                background_far_prob: -0.1,
                ..Default::default()
            },
        ),
        (
            "alpha",
            SynthConfig {
                alpha: [0.0, 1.0],
                ..Default::default()
            },
        ),
        (
            "w_ref",
            SynthConfig {
                w_ref: [0.2, 0.1],
                ..Default::default()
            },
        ),
        (
            "gaussian_sigma",
            SynthConfig {
                gaussian_sigma: [f64::NAN, 0.1],
                ..Default::default()
            },
        ),
        (
            "laser_gain",
            SynthConfig {
                laser_gain: [0.0, 1.0],
                ..Default::default()
            },
        ),
        (
            "exposure_gain",
            SynthConfig {
                exposure_gain: [1.0, 1e3],
                ..Default::default()
            },
        ),
        (
            "dot_dropout_prob",
            SynthConfig {
                dot_dropout_prob: 2.0,
                ..Default::default()
            },
        ),
        (
            "vignetting",
            SynthConfig {
                vignetting: [0.0, 1.5],
                ..Default::default()
            },
        ),
        (
            "hot_pixel_rate",
            SynthConfig {
                hot_pixel_rate: 0.5,
                ..Default::default()
            },
        ),
        (
            "soft_edge_px",
            SynthConfig {
                soft_edge_px: [-1.0, 1.0],
                ..Default::default()
            },
        ),
        (
            "width_px",
            SynthConfig {
                width_px: Some(0),
                ..Default::default()
            },
        ),
    ];
    for (field, config) in cases {
        match config.validate() {
            Err(Error::InvalidParameter { name, .. }) => assert_eq!(name, field),
            other => panic!("{field}: expected an error, got {other:?}"),
        }
    }
    assert!(SynthConfig::default().validate().is_ok());
    assert!(SynthConfig::paper().validate().is_ok());
    let json = serde_json::to_string(&SynthConfig::default()).expect("json");
    assert_eq!(
        SynthConfig::from_json(&json).expect("parse"),
        SynthConfig::default()
    );
    assert!(matches!(
        SynthConfig::from_json(r#"{"alpha_range": [0.1, 1.0]}"#),
        Err(Error::InvalidConfig { .. })
    ));
    assert!(matches!(
        SynthConfig::from_json(r#"{"alpha": [0.5, 0.1]}"#),
        Err(Error::InvalidParameter { name: "alpha", .. })
    ));
}

#[test]
fn bad_banks_for_a_config_get_errors() {
    let images = || Array3::from_elem((1, 32, 64), 0.1f32);
    let small = bank_from_images(vec![1.0], images(), None);
    let too_big = SynthConfig {
        width_px: Some(128),
        ..Default::default()
    };
    assert!(matches!(
        Generator::new(small.clone(), &too_big),
        Err(Error::InvalidParameter {
            name: "width_px",
            ..
        })
    ));
    let continuous = SynthConfig {
        continuous_depth_prob: 0.5,
        ..Default::default()
    };
    assert!(matches!(
        Generator::new(small, &continuous),
        Err(Error::InvalidParameter {
            name: "continuous_depth_prob",
            ..
        })
    ));
    let asymmetric = BankSpec {
        aperture: Aperture::zhou_nayar(),
        ..Default::default()
    };
    let bank = bank_from_images(vec![1.0], images(), Some(asymmetric));
    assert!(matches!(
        Generator::new(bank.clone(), &SynthConfig::default()),
        Err(Error::InvalidParameter {
            name: "random_flips",
            ..
        })
    ));
    let no_flips = SynthConfig {
        random_flips: false,
        dot_dropout_prob: 0.0,
        ..Default::default()
    };
    assert!(Generator::new(bank, &no_flips).is_ok());
    let mut buffers = BatchBuffers::new(2, 8, 8);
    let generator = Generator::new(
        bank_from_images(vec![1.0], images(), None),
        &SynthConfig::default(),
    )
    .expect("generator");
    assert!(generator.generate_batch(0, 0, &mut buffers).is_err());
    let (mut image, mut depth, mut valid) = (vec![0.0; 10], vec![0.0; 10], vec![false; 10]);
    let mut records = vec![SampleRecord::default(); 2];
    assert!(matches!(
        generator.generate_into(
            0,
            0,
            &mut image,
            &mut depth,
            &mut valid,
            &mut records,
            &mut Vec::new()
        ),
        Err(Error::InvalidParameter { name: "image", .. })
    ));
    assert!(
        generator
            .generate_batch(0, u64::MAX, &mut generator.new_buffers(2))
            .is_err()
    );
}
