//! The detectors on simulated banks: scenes whose depths are known because they are made
//! of bank images (a wall at a plane's depth is exactly that plane's image).

use std::sync::OnceLock;

use ndarray::{Array2, Array3, s};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::*;
use crate::bank::{BankSpec, PsfBank};

const DEPTHS_M: [f64; 5] = [0.75, 1.0, 1.25, 1.5, 2.5];

fn bank() -> &'static PsfBank {
    static BANK: OnceLock<PsfBank> = OnceLock::new();
    BANK.get_or_init(|| {
        let spec = BankSpec {
            depths_m: DEPTHS_M.to_vec(),
            ..BankSpec::default()
        };
        PsfBank::simulate(&spec).expect("default optics simulate")
    })
}

fn view() -> BankView<'static> {
    BankView::of(bank()).expect("simulated bank is valid")
}

/// Plane `near` in the left half, plane `far` in the right, scaled by `albedo`, plus
/// Gaussian noise of `sigma`.
fn two_walls(near: usize, far: usize, albedo: f32, sigma: f32, seed: u64) -> Array2<f32> {
    let images = &bank().images;
    let (_, h, w) = images.dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, sigma).expect("valid sigma");
    Array2::from_shape_fn((h, w), |(y, x)| {
        let plane = if x < w / 2 { near } else { far };
        albedo * images[(plane, y, x)] + noise.sample(&mut rng)
    })
}

/// Share of the pixels of columns `cols` for which `pred` holds.
fn share(mask: &Array2<bool>, cols: std::ops::Range<usize>) -> f64 {
    let part = mask.slice(s![.., cols]);
    part.iter().filter(|&&m| m).count() as f64 / part.len() as f64
}

fn segment(image: &Array2<f32>, z_m: f64, params: &SegmentParams) -> SegmentOutput {
    let segmenter = Segmenter::new(&view(), z_m, params).expect("segmenter");
    let mut out = segmenter.new_output();
    segmenter
        .segment_into(image.view(), &mut Workspace::default(), &mut out)
        .expect("segment");
    out
}

#[test]
fn dot_pitch_of_the_default_projector() {
    // 5000 dots over 86°×57°: √(1.5010 · 0.9948 / 5000) = 0.017 28 rad, times the focal
    // length v / pitch = 16.529 mm / 16.372 µm = 1009.6 px → 17.45 px.
    assert!(
        (view().dot_pitch_px() - 17.45).abs() < 0.1,
        "{}",
        view().dot_pitch_px()
    );
}

#[test]
fn plane_bracket_interpolates_in_inverse_depth() {
    assert_eq!(
        plane_bracket(&DEPTHS_M, 1.25).expect("inside"),
        vec![(2, 1.0)]
    );
    // 1/1.1 lies 0.3636 of the way from 1/1.0 to 1/1.25.
    let bracket = plane_bracket(&DEPTHS_M, 1.1).expect("inside");
    assert_eq!((bracket[0].0, bracket[1].0), (1, 2));
    assert!((bracket[1].1 - (1.0 - 1.0 / 1.1) / (1.0 - 0.8)).abs() < 1e-12);
    assert!((bracket[0].1 + bracket[1].1 - 1.0).abs() < 1e-12);
    assert!(plane_bracket(&DEPTHS_M, 0.6).is_err());
    assert!(plane_bracket(&DEPTHS_M, f64::NAN).is_err());
}

#[test]
fn dog_score_falls_with_depth_and_the_threshold_is_the_wall_at_z_f() {
    let detector = DogDetector::new(&view(), 1.0, &DogParams::default()).expect("detector");
    let mut ws = Workspace::default();
    let mut score = vec![0.0; 288 * 384];
    let mut medians = Vec::new();
    for (plane, &z) in DEPTHS_M.iter().enumerate() {
        detector.score_unchecked(view().image_pixels(plane), &mut score, &mut ws);
        let mut sorted = score.clone();
        sorted.sort_by(f32::total_cmp);
        medians.push(sorted[sorted.len() / 2]);
        let above = score.iter().filter(|&&s| s > detector.threshold()).count();
        let expected = match z {
            z if z < 1.0 => 1.0,
            z if z > 1.0 => 0.0,
            _ => 0.5,
        };
        let got = above as f64 / score.len() as f64;
        assert!((got - expected).abs() < 0.05, "plane {plane}: {got}");
    }
    assert!(medians.windows(2).all(|p| p[1] < p[0]), "{medians:?}");
}

#[test]
fn dog_scales_follow_the_blur_at_z_f() {
    let detector = DogDetector::new(&view(), 1.5, &DogParams::default()).expect("detector");
    let blur = view().camera().blur_diameter_px(1.5);
    let scales = detector.scales();
    assert!((scales.sigma_large_px * 2.354_82 - blur).abs() < 1e-3);
    assert!((scales.sigma_large_px / scales.sigma_small_px - 1.6).abs() < 1e-12);
    // Two dot pitches of 17.45 px: a 35 px window.
    assert_eq!(detector.window_radius_px(), 17);
}

#[test]
fn dog_segments_a_near_wall_from_a_far_one_through_albedo_and_noise() {
    for (albedo, sigma, z_f) in [(1.0, 0.0, 1.0), (0.5, 0.002, 1.0), (0.7, 0.002, 1.25)] {
        let image = two_walls(0, 4, albedo, sigma, 7);
        let out = segment(&image, z_f, &SegmentParams::default());
        // Away from the seam by the window and the larger kernel.
        assert!(share(&out.foreground, 0..150) > 0.97, "albedo {albedo}");
        assert!(share(&out.foreground, 234..384) < 0.03, "albedo {albedo}");
        // Painted with Z_F and the bank's farthest depth.
        assert_eq!(out.estimate.depth_m[(100, 50)], z_f as f32);
        assert_eq!(out.estimate.depth_m[(100, 300)], 2.5);
        let confident = out.estimate.confidence.slice(s![.., 0..150]);
        assert!(confident.mean().expect("non-empty") > 0.8);
    }
}

#[test]
fn dog_sees_a_matte_black_wall_and_calls_no_return_background() {
    // Matte black (albedo 0.04) at 0.75 m on the left, no return at all on the right, in one
    // exposure of the paper camera's shot and read noise.
    let images = &bank().images;
    let (_, h, w) = images.dim();
    let mut pixels: Vec<f32> = (0..h * w)
        .map(|i| {
            let (y, x) = (i / w, i % w);
            if x < w / 2 {
                0.04 * images[(0, y, x)]
            } else {
                0.0
            }
        })
        .collect();
    view()
        .camera()
        .sensor
        .expose(&mut pixels, &mut ChaCha8Rng::seed_from_u64(3));
    let image = Array2::from_shape_vec((h, w), pixels).expect("frame shape");
    let out = segment(&image, 1.0, &SegmentParams::default());
    assert!(share(&out.foreground, 0..150) > 0.95, "the black wall");
    assert!(share(&out.foreground, 234..384) < 0.05, "no return");
}

#[test]
fn multiscale_finds_the_plane_of_each_wall() {
    let multi = MultiScaleDog::new(&view(), &DogParams::default()).expect("multiscale");
    let mut ws = Workspace::default();
    let mut depth = Array2::zeros((288, 384));
    let mut confidence = Array2::zeros((288, 384));
    for (plane, &z) in DEPTHS_M.iter().enumerate() {
        multi
            .estimate_into(
                view().image(plane),
                depth.view_mut(),
                confidence.view_mut(),
                &mut ws,
            )
            .expect("estimate");
        let exact = depth.iter().filter(|&&d| d == z as f32).count() as f64 / depth.len() as f64;
        // Planes 0.25 m apart beyond 1 m differ by 2 px of blur; the coarse DoG tells the
        // near ones apart and confuses the far ones only with their neighbours.
        let required = if z <= 1.0 { 0.85 } else { 0.4 };
        assert!(exact > required, "plane {z} m: {exact}");
        let neighbours = depth
            .iter()
            .filter(|&&d| {
                let p = DEPTHS_M.iter().position(|&c| c as f32 == d).unwrap_or(99);
                p.abs_diff(plane) <= 1
            })
            .count() as f64
            / depth.len() as f64;
        assert!(neighbours > 0.9, "plane {z} m: {neighbours}");
        assert!(confidence.iter().all(|c| (0.0..=1.0).contains(c)));
    }
}

#[test]
fn template_matching_finds_the_plane_of_every_tile_in_noise() {
    let matcher = TemplateMatcher::new(&view(), &TemplateParams::default()).expect("matcher");
    let mut ws = Workspace::default();
    for (near, far, seed) in [(0, 4, 1), (1, 3, 2), (2, 3, 3)] {
        let image = two_walls(near, far, 0.5, 0.003, seed);
        matcher.match_tiles(image.view(), &mut ws).expect("match");
        assert_eq!(ws.tiles().len(), 9 * 12);
        let wrong: Vec<_> = ws
            .tiles()
            .iter()
            .filter(|t| t.plane != if t.origin_px.1 < 192 { near } else { far })
            .collect();
        assert!(wrong.len() <= 2, "{near}/{far}: {wrong:?}");
    }
}

#[test]
fn template_matching_interpolates_between_planes() {
    let spec = bank().manifest.spec.clone().expect("simulated");
    let between = PsfBank::simulate(&BankSpec {
        depths_m: vec![1.125],
        ..spec
    })
    .expect("one wall");
    let matcher = TemplateMatcher::new(&view(), &TemplateParams::default()).expect("matcher");
    let mut estimate = DepthEstimate::zeros(288, 384);
    matcher
        .estimate_into(
            between.image(0),
            estimate.depth_m.view_mut(),
            estimate.confidence.view_mut(),
            &mut Workspace::default(),
        )
        .expect("estimate");
    let mut depths: Vec<f32> = estimate.depth_m.iter().copied().collect();
    depths.sort_by(f32::total_cmp);
    let median = depths[depths.len() / 2];
    // Strictly between the planes, and nearer the truth than either plane is.
    assert!(median > 1.0 && median < 1.25, "{median}");
    assert!((median - 1.125).abs() < 0.0625, "{median}");
}

#[test]
fn template_tiles_cover_sizes_that_are_not_multiples() {
    // 288 = 9 · 32; with 40 px tiles the last row of tiles sits flush with the bottom.
    let params = TemplateParams {
        tile_px: 40,
        max_shift_px: 4,
    };
    let matcher = TemplateMatcher::new(&view(), &params).expect("matcher");
    let mut ws = Workspace::default();
    matcher
        .match_tiles(view().image(1), &mut ws)
        .expect("match");
    let rows: Vec<usize> = ws.tiles().iter().map(|t| t.origin_px.0).collect();
    assert_eq!(rows.iter().max(), Some(&248));
    assert_eq!(ws.tiles().len(), 8 * 10);
    assert!(ws.tiles().iter().all(|t| t.plane == 1 && t.score > 0.9));
}

#[test]
fn known_depths_paint_any_method() {
    let image = two_walls(0, 4, 1.0, 0.0, 1);
    for method in [Method::Dog, Method::MultiScale, Method::Template] {
        let params = SegmentParams {
            method,
            known_depths_m: Some([0.7, 2.2]),
            ..SegmentParams::default()
        };
        let out = segment(&image, 1.0, &params);
        assert!(share(&out.foreground, 0..150) > 0.95, "{method:?}");
        assert!(share(&out.foreground, 234..384) < 0.05, "{method:?}");
        for (&f, &z) in out.foreground.iter().zip(&out.estimate.depth_m) {
            assert_eq!(z, if f { 0.7 } else { 2.2 });
        }
        assert_eq!(out.score.is_some(), method == Method::Dog);
    }
}

#[test]
fn bad_configurations_and_frames_are_errors() {
    let bank = view();
    let params = SegmentParams::default();
    let message = |r: Result<Segmenter>| r.expect_err("must fail").to_string();
    assert!(message(Segmenter::new(&bank, 3.0, &params)).contains("outside the bank"));
    let bad_known = SegmentParams {
        known_depths_m: Some([0.5, -1.0]),
        ..params
    };
    assert!(message(Segmenter::new(&bank, 1.0, &bad_known)).contains("known_depths_m"));
    let bad_dog = SegmentParams {
        dog: DogParams {
            scale_ratio: 1.0,
            ..DogParams::default()
        },
        ..params
    };
    assert!(message(Segmenter::new(&bank, 1.0, &bad_dog)).contains("scale_ratio"));
    let bad_tile = SegmentParams {
        method: Method::Template,
        template: TemplateParams {
            tile_px: 16,
            max_shift_px: 8,
        },
        ..params
    };
    assert!(message(Segmenter::new(&bank, 1.0, &bad_tile)).contains("max_shift_px"));
    assert!(Method::from_name("sift").is_err());

    let segmenter = Segmenter::new(&bank, 1.0, &params).expect("segmenter");
    let mut out = segmenter.new_output();
    let mut ws = Workspace::default();
    let small = Array2::<f32>::zeros((240, 320));
    let err = segmenter
        .segment_into(small.view(), &mut ws, &mut out)
        .expect_err("wrong size");
    assert!(err.to_string().contains("320x240"), "{err}");
    let mut nan = two_walls(0, 4, 1.0, 0.0, 1);
    nan[(5, 6)] = f32::INFINITY;
    assert!(
        segmenter
            .segment_into(nan.view(), &mut ws, &mut out)
            .is_err()
    );
    let empty = Array2::<f32>::zeros((0, 0));
    assert!(
        segmenter
            .segment_into(empty.view(), &mut ws, &mut out)
            .is_err()
    );
    // Output buffers that do not fit are errors, not panics.
    let frame = two_walls(0, 4, 1.0, 0.0, 1);
    let mut wrong = segmenter.new_output();
    wrong.estimate.confidence = Array2::zeros((10, 10));
    let err = segmenter
        .segment_into(frame.view(), &mut ws, &mut wrong)
        .expect_err("mismatched buffers");
    assert!(err.to_string().contains("new_output"), "{err}");
    let mut missing_score = segmenter.new_output();
    missing_score.score = None;
    assert!(
        segmenter
            .segment_into(frame.view(), &mut ws, &mut missing_score)
            .is_err()
    );
    // A shift search as wide as the tile, and absurd sizes, are errors too.
    let wide_shift = TemplateParams {
        tile_px: 32,
        max_shift_px: 16,
    };
    assert!(TemplateMatcher::new(&bank, &wide_shift).is_err());
    let huge_shift = TemplateParams {
        tile_px: 32,
        max_shift_px: usize::MAX,
    };
    assert!(TemplateMatcher::new(&bank, &huge_shift).is_err());
}

#[test]
fn bank_views_check_their_images() {
    let images = Array3::<f32>::zeros((2, 288, 384));
    assert!(BankView::new(&[1.0], images.view(), None).is_err());
    assert!(BankView::new(&[1.0, 0.9], images.view(), None).is_err());
    let wrong_size = Array3::<f32>::zeros((2, 240, 320));
    let err = BankView::new(&[1.0, 1.5], wrong_size.view(), None).expect_err("size");
    assert!(err.to_string().contains("384x288"), "{err}");
    // A black bank cannot calibrate a DoG.
    let black = BankView::new(&[0.4, 1.5], images.view(), None).expect("valid shape");
    let err = DogDetector::new(&black, 1.2, &DogParams::default()).expect_err("black");
    assert!(err.to_string().contains("no light"), "{err}");
    // Nearer than the 0.5 m focus, blur shrinks with depth: no threshold there.
    let err = DogDetector::new(&black, 0.45, &DogParams::default()).expect_err("near");
    assert!(err.to_string().contains("focus distance"), "{err}");
    // Just past focus the blur is too small to detect.
    let err = DogDetector::new(&black, 0.51, &DogParams::default()).expect_err("in focus");
    assert!(err.to_string().contains("px a DoG"), "{err}");
}
