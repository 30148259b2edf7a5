//! The closed-loop simulator's renderer (issue 7, part 2) against the PSF bank, hand-computed
//! geometry and radiometry, and itself (determinism, cache state, thread count).

#![allow(clippy::expect_used)]

use asternav_core::bank::{BankSpec, PsfBank};
use asternav_core::image_io::write_gray16_png;
use asternav_core::optics::{Aperture, Camera, DotPatternSpec, Projector, Sensor};
use asternav_core::sim::{
    AMBIENT_PHOTON_FLUX_PER_LUX, Material, Obstacle, Pose, RenderError, RenderOptions,
    RenderedFrame, Renderer, Scene, Texture, Volume, preset,
};
use nalgebra::Vector3;
use ndarray::Array2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Planck constant × speed of light, J·m.
const HC_J_M: f64 = 6.626_070_15e-34 * 299_792_458.0;

/// Where the camera sits in every hand-built scene.
const CAMERA_M: [f64; 3] = [1.0, 0.0, 2.0];

fn matte(albedo: f64) -> Material {
    Material {
        albedo,
        texture: Texture::Matte,
    }
}

fn pose() -> Pose {
    Pose {
        position_m: CAMERA_M,
        yaw_rad: 0.0,
    }
}

/// An empty scene around the camera, 8 m deep.
fn empty_scene(ambient_lux: f64) -> Scene {
    Scene {
        name: "test".into(),
        volume: Volume {
            min_m: [0.0, -4.0, 0.0],
            max_m: [CAMERA_M[0] + 8.0, 4.0, 5.0],
        },
        start: pose(),
        goal_x_m: CAMERA_M[0] + 0.5,
        ambient_lux,
        obstacles: Vec::new(),
    }
}

/// A 20 cm thick wall, 7 m wide and 4.8 m high, whose front face passes through the point
/// `z_m` ahead of the camera on its axis, turned by `yaw_rad` about the vertical there.
/// It catches every dot of the 86° × 57° projector up to 2.5 m.
fn wall(z_m: f64, yaw_rad: f64, material: Material) -> Obstacle {
    let (sin, cos) = yaw_rad.sin_cos();
    Obstacle::Box {
        center_m: [CAMERA_M[0] + z_m + 0.1 * cos, CAMERA_M[1] + 0.1 * sin, 2.5],
        size_m: [0.2, 7.0, 4.8],
        yaw_rad,
        material,
    }
}

fn wall_scene(z_m: f64, albedo: f64, ambient_lux: f64) -> Scene {
    let mut scene = empty_scene(ambient_lux);
    scene.obstacles.push(wall(z_m, 0.0, matte(albedo)));
    scene
}

fn noiseless() -> RenderOptions {
    RenderOptions {
        noise: false,
        ..RenderOptions::default()
    }
}

fn render(renderer: &mut Renderer, scene: &Scene, pose: &Pose, seed: u64) -> RenderedFrame {
    let mut frame = renderer.new_frame();
    renderer
        .render(
            scene,
            pose,
            &mut ChaCha8Rng::seed_from_u64(seed),
            &mut frame,
        )
        .expect("renders");
    frame
}

/// Sum |a − b| / sum |b|, and sum a / sum b.
fn compare(a: &Array2<f32>, b: &ndarray::ArrayView2<'_, f32>) -> (f64, f64) {
    let (mut diff, mut total_a, mut total_b) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b.iter()) {
        diff += f64::from((x - y).abs());
        total_a += f64::from(x);
        total_b += f64::from(y);
    }
    (diff / total_b, total_a / total_b)
}

/// Relative L1 difference and total-energy ratio of the renderer's wall against the bank
/// at each of the spec's depths.
fn wall_against_bank(spec: &BankSpec, options: &RenderOptions) -> Vec<(f64, f64)> {
    let bank = PsfBank::simulate(spec).expect("bank");
    let mut renderer = Renderer::new(spec, options.clone()).expect("renderer");
    spec.depths_m
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            let scene = wall_scene(z, spec.wall_albedo, 0.0);
            let frame = render(&mut renderer, &scene, &pose(), 0);
            compare(&frame.image, &bank.image(i))
        })
        .collect()
}

/// Tolerances, from what the PSF cache quantises: a dot's sub-pixel position moves by up
/// to 1/16 px and its blur diameter by up to 0.025 px. That moves energy between the
/// pixels on each kernel's edges, but never changes its total (kernels sum to 1), so the
/// energy agrees to the bank's 16-bit quantisation, and only the L1 difference (a few
/// per cent for the binary Levin mask, whose edges are sharp; less for the disc) shows
/// it. At Z = Z_f = 0.5 m the dots are sub-pixel and saturate, and a 1/16 px shift can
/// move a whole saturated pixel, so there the energy is checked only to 3 %.
#[test]
fn a_wall_reproduces_the_bank_within_the_cache_quantisation() {
    let coded = BankSpec::default();
    let open = BankSpec {
        aperture: Aperture::open(),
        ..BankSpec::default()
    };
    for (spec, l1_tolerance) in [(&coded, 0.08), (&open, 0.04)] {
        let results = wall_against_bank(spec, &noiseless());
        for (&z, &(l1, energy)) in spec.depths_m.iter().zip(&results) {
            let energy_tolerance = if z == 0.5 { 0.03 } else { 1e-4 };
            assert!(
                l1 < l1_tolerance && (energy - 1.0).abs() < energy_tolerance,
                "{} at {z} m: L1 {l1:.3e}, energy ratio {energy}",
                spec.aperture.name
            );
        }
    }
}

#[test]
fn the_wall_residual_is_the_cache_quantisation() {
    // 8 times finer offsets and 25 times finer depth bins shrink the difference about
    // eightfold: nothing but the quantisation separates the renderer from the bank.
    let spec = BankSpec {
        depths_m: vec![1.0, 2.0],
        ..BankSpec::default()
    };
    let coarse = wall_against_bank(&spec, &noiseless());
    let fine = wall_against_bank(
        &spec,
        &RenderOptions {
            psf_blur_step_px: 0.002,
            psf_subpixel_steps: 64,
            ..noiseless()
        },
    );
    for ((coarse, fine), z) in coarse.iter().zip(&fine).zip(&spec.depths_m) {
        assert!(
            fine.0 < coarse.0 / 5.0 && fine.0 < 0.01,
            "{z} m: L1 {} coarse, {} fine",
            coarse.0,
            fine.0
        );
    }
}

/// Variance of one exposure of a working pixel of expected linear value `linear`, in
/// linear units: shot and read noise of the binned sum, plus its quantisation.
fn exposure_variance(sensor: &Sensor, linear: f64) -> f64 {
    let bins = sensor.binning_area();
    let span_dn = sensor.white_level_dn() - sensor.readout.black_level_dn;
    let electrons_per_linear = span_dn / sensor.readout.gain_dn_per_e * bins;
    let electrons = linear * electrons_per_linear;
    let read = sensor.readout.read_noise_e.powi(2) * bins;
    (electrons + read) / electrons_per_linear.powi(2) + 1.0 / (12.0 * (span_dn * bins).powi(2))
}

#[test]
fn a_noisy_wall_matches_the_bank_within_the_noise() {
    for aperture in [Aperture::levin(), Aperture::open()] {
        let spec = BankSpec {
            aperture,
            depths_m: vec![1.0, 2.0],
            ..BankSpec::default()
        };
        let bank = PsfBank::simulate(&spec).expect("bank");
        let sensor = spec.camera.sensor;
        let mut renderer = Renderer::new(&spec, RenderOptions::default()).expect("renderer");
        for (i, &z) in spec.depths_m.iter().enumerate() {
            let frame = render(&mut renderer, &wall_scene(z, 1.0, 0.0), &pose(), 11);
            let expected = bank.image(i);
            let n = expected.len() as f64;
            let mean_difference = frame
                .image
                .iter()
                .zip(expected.iter())
                .map(|(&a, &b)| f64::from(a) - f64::from(b))
                .sum::<f64>()
                / n;
            let standard_error = expected
                .iter()
                .map(|&b| exposure_variance(&sensor, f64::from(b)))
                .sum::<f64>()
                .sqrt()
                / n;
            assert!(
                mean_difference.abs() < 4.0 * standard_error,
                "{} at {z} m: mean difference {mean_difference:.3e}, standard error {standard_error:.3e}",
                spec.aperture.name
            );
        }
    }
}

#[test]
fn wall_depth_is_its_distance_at_every_pixel() {
    let spec = BankSpec::default();
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    for z in [0.5, 1.3, 2.5] {
        let frame = render(&mut renderer, &wall_scene(z, 1.0, 0.0), &pose(), 0);
        let worst = frame
            .depth_m
            .iter()
            .map(|&d| (f64::from(d) - z).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-6 * z, "wall at {z} m: depth off by {worst}");
    }
}

#[test]
fn the_camera_looks_along_the_heading() {
    // The same wall 1.5 m ahead, once along +x at zero yaw and once along +y at a quarter
    // turn (the camera moved to x = 4 so the turned wall fits the volume): the same frame.
    let spec = BankSpec::default();
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    let ahead = render(&mut renderer, &wall_scene(1.5, 1.0, 0.0), &pose(), 0);
    let turned_pose = Pose {
        position_m: [4.0, 0.0, CAMERA_M[2]],
        yaw_rad: std::f64::consts::FRAC_PI_2,
    };
    let mut turned_scene = empty_scene(0.0);
    turned_scene.start = turned_pose;
    turned_scene.goal_x_m = 4.5;
    turned_scene.obstacles.push(Obstacle::Box {
        center_m: [4.0, 1.6, 2.5],
        size_m: [0.2, 7.0, 4.8],
        yaw_rad: std::f64::consts::FRAC_PI_2,
        material: matte(1.0),
    });
    let turned = render(&mut renderer, &turned_scene, &turned_pose, 0);
    let (l1, energy) = compare(&turned.image, &ahead.image.view());
    assert!(
        l1 < 1e-6 && (energy - 1.0).abs() < 1e-6,
        "L1 {l1}, energy {energy}"
    );
    assert!(turned.depth_m.iter().all(|&d| (d - 1.5).abs() < 1e-5));
}

#[test]
fn a_pole_shows_its_hand_computed_depth_and_columns() {
    // A Ø 43 mm pole 1.5 m ahead and 0.2 m to the left: camera-frame centre (x, z) =
    // (−0.2, 1.5). It is vertical and the camera level, so a column's ray meets it where
    // its horizontal direction (t, 1), t = (col − c_x)/f, meets the circle:
    // s²(1 + t²) − 2s(tX + D) + X² + D² − r² = 0, depth s the smaller root.
    let mut scene = empty_scene(0.0);
    scene.obstacles.push(Obstacle::Pole {
        base_m: [CAMERA_M[0] + 1.5, 0.2],
        height_m: 4.0,
        diameter_m: 0.043,
        material: matte(0.04),
    });
    let spec = BankSpec::default();
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    let frame = render(&mut renderer, &scene, &pose(), 0);
    let camera = Camera::default();
    let focal_px = camera.focal_length_px();
    let (cx, _) = camera.principal_point_px();
    let (x, d, r) = (-0.2, 1.5, 0.0215);
    // Row 143 looks 0.5 px up: no floor, nothing behind the pole.
    let row = 143;
    let mut hit_columns = Vec::new();
    for col in 0..384 {
        let t = (col as f64 - cx) / focal_px;
        let b = t * x + d;
        let disc = b * b - (1.0 + t * t) * (x * x + d * d - r * r);
        let depth = f64::from(frame.depth_m[[row, col]]);
        if disc >= 0.0 {
            let s = (b - disc.sqrt()) / (1.0 + t * t);
            assert!((depth - s).abs() < 1e-5, "column {col}: {depth} vs {s}");
            hit_columns.push(col);
        } else {
            assert_eq!(depth, 0.0, "column {col}");
        }
    }
    // Angular half-width asin(r / |(X, D)|) = 0.014208 rad about atan(X/D) = −0.13255 rad:
    // t from −0.14782 to −0.11890, columns 191.5 + 1009.6 t = 42.26 to 71.46.
    assert_eq!(hit_columns, (43..=71).collect::<Vec<_>>());
    // The whole column 57 (t = −0.1328, the centre) sees the pole up to its top, 2 m
    // above the camera: at 1.479 m that is 1365 px up, beyond the image.
    assert!(
        frame
            .depth_m
            .column(57)
            .iter()
            .all(|&v| (v - 1.4792).abs() < 1e-3)
    );
}

#[test]
fn a_frame_lists_the_obstacles_it_shows_at_their_nearest_depth() {
    // In front of a wall 2 m ahead: a Ø 43 mm pole 1.5 m ahead and 0.2 m to the left, whose
    // front-most point (X, D − r) faces the camera, so its nearest depth is 1.5 − 0.0215 m
    // (plus under 0.1 mm, as no column passes exactly through that point). Hidden behind the
    // wall, a pole 3 m ahead; beside the view (34° off the axis), a pole 1.5 m ahead and
    // 1 m to the right.
    let pole = |ahead_m: f64, left_m: f64| Obstacle::Pole {
        base_m: [CAMERA_M[0] + ahead_m, left_m],
        height_m: 4.0,
        diameter_m: 0.043,
        material: matte(0.3),
    };
    let mut scene = empty_scene(0.0);
    scene.obstacles = vec![
        pole(1.5, 0.2),
        wall(2.0, 0.0, matte(0.3)),
        pole(3.0, 0.0),
        pole(1.5, -1.0),
    ];
    let mut renderer = Renderer::new(&BankSpec::default(), noiseless()).expect("renderer");
    let frame = render(&mut renderer, &scene, &pose(), 0);
    let shown: Vec<usize> = frame.shown.iter().map(|s| s.obstacle).collect();
    assert_eq!(shown, [0, 1]);
    let (pole, wall) = (frame.shown[0], frame.shown[1]);
    assert!(
        (f64::from(pole.nearest_m) - 1.4785).abs() < 1e-4,
        "{pole:?}"
    );
    // Its farthest pixel is the one nearest a silhouette edge: column 71 (t = −0.11936, just
    // inside the tangent at t = −0.11890) meets the circle at s = 1.4971 m, by the formula
    // of `a_pole_shows_its_hand_computed_depth_and_columns`. Every row of a column sees the
    // vertical pole at the same depth.
    assert!(
        (f64::from(pole.farthest_m) - 1.4971).abs() < 1e-3,
        "{pole:?}"
    );
    assert!((f64::from(wall.nearest_m) - 2.0).abs() < 1e-5, "{wall:?}");
    assert!((f64::from(wall.farthest_m) - 2.0).abs() < 1e-5, "{wall:?}");
    // Beyond the range rendered, the wall is not shown.
    let near_only = RenderOptions {
        max_range_m: 1.9,
        ..noiseless()
    };
    let mut renderer = Renderer::new(&BankSpec::default(), near_only).expect("renderer");
    let frame = render(&mut renderer, &scene, &pose(), 0);
    let shown: Vec<usize> = frame.shown.iter().map(|s| s.obstacle).collect();
    assert_eq!(shown, [0]);
}

/// A projector with one dot straight along its axis, with one D435 dot's power.
fn single_dot_spec(dir: &std::path::Path, aperture: Aperture) -> BankSpec {
    let path = dir.join("one-dot.png");
    write_gray16_png(&path, &Array2::from_elem((1, 1), 60_000)).expect("png");
    BankSpec {
        aperture,
        projector: Projector {
            pattern: DotPatternSpec::Image {
                path,
                field_x_deg: 10.0,
                field_y_deg: 10.0,
            },
            power_w: 0.150 / 5000.0,
            ..Projector::default()
        },
        ..BankSpec::default()
    }
}

/// Electrons over the whole frame (below saturation).
fn total_electrons(sensor: &Sensor, image: &Array2<f32>) -> f64 {
    image
        .iter()
        .map(|&v| sensor.electrons_from_linear(f64::from(v)) * sensor.binning_area())
        .sum()
}

/// Hand-computed electrons of the 30 µW dot landing on a surface of `albedo` at camera
/// point (0.03, 0, z), lit at `cos_surface` to the camera, through the Levin mask.
fn levin_dot_electrons(albedo: f64, z: f64, cos_surface: f64) -> f64 {
    let photons = 0.150 / 5000.0 * 0.010 * 850e-9 / HC_J_M;
    let open_area = 43.0 / 121.0 * (0.016_f64 / 1.4).powi(2);
    let distance_sq = 0.03 * 0.03 + z * z;
    let cos_axis = z / distance_sq.sqrt();
    photons * albedo / std::f64::consts::PI * open_area * 0.2 * cos_axis * cos_surface / distance_sq
}

#[test]
fn dot_signal_falls_as_albedo_over_z_squared() {
    let dir = tempfile::tempdir().expect("tmp");
    let spec = single_dot_spec(dir.path(), Aperture::levin());
    let sensor = spec.camera.sensor;
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    let mut totals = Vec::new();
    for (z, albedo) in [(1.0, 1.0), (2.0, 1.0), (1.0, 0.5), (2.0, 0.5)] {
        let frame = render(&mut renderer, &wall_scene(z, albedo, 0.0), &pose(), 0);
        let total = total_electrons(&sensor, &frame.image);
        let cos_surface = z / (0.03_f64 * 0.03 + z * z).sqrt();
        let expected = levin_dot_electrons(albedo, z, cos_surface);
        assert!(
            (total / expected - 1.0).abs() < 1e-4,
            "{z} m, albedo {albedo}: {total} e vs {expected} e"
        );
        totals.push(total);
    }
    // Twice as far is (1² + 0.03²)² / (2² + 0.03²)² · (2/1)² ≈ 1/4 as bright once the
    // cosines are in; half the albedo, half the signal.
    assert!((totals[0] / totals[1] - 4.0).abs() < 0.01);
    assert!((totals[2] / totals[0] - 0.5).abs() < 1e-6);
    assert!((totals[3] / totals[1] - 0.5).abs() < 1e-6);
}

#[test]
fn a_tilted_wall_dims_by_the_cosine() {
    // Turning the wall by φ about the vertical through the dot's landing point (0.03, 0, Z)
    // keeps the point, its depth and kernel; the normal becomes (sin φ, 0, −cos φ) in the
    // camera frame, so cos θ_s = (Z cos φ − 0.03 sin φ) / d instead of Z / d.
    let dir = tempfile::tempdir().expect("tmp");
    let spec = single_dot_spec(dir.path(), Aperture::levin());
    let sensor = spec.camera.sensor;
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    let z = 1.2;
    let point = [CAMERA_M[0] + z, CAMERA_M[1] - 0.03];
    let mut energy = |yaw_rad: f64| {
        let mut scene = empty_scene(0.0);
        let (sin, cos) = yaw_rad.sin_cos();
        scene.obstacles.push(Obstacle::Box {
            center_m: [point[0] + 0.1 * cos, point[1] + 0.1 * sin, 2.5],
            size_m: [0.2, 3.0, 4.8],
            yaw_rad,
            material: matte(1.0),
        });
        total_electrons(&sensor, &render(&mut renderer, &scene, &pose(), 0).image)
    };
    let flat = energy(0.0);
    for phi in [30_f64.to_radians(), -50_f64.to_radians()] {
        let ratio = energy(phi) / flat;
        let expected = (z * phi.cos() - 0.03 * phi.sin()) / z;
        assert!(
            (ratio - expected).abs() < 1e-5,
            "φ = {phi}: {ratio} vs {expected}"
        );
    }
}

#[test]
fn a_dot_the_camera_cannot_see_is_not_drawn() {
    // The dot leaves the projector at P = (1, −0.03, 2) along +x and lands on the wall at
    // L = (3, −0.03, 2), camera-frame (0.03, 0, 2), pixel (191.5 + 1009.6 · 0.015, 143.5)
    // → column 207, row 144. The camera's line of sight C → L crosses x = 1.9..2.1 at
    // y = −0.0135..−0.0165, inside a box spanning y = −0.022..0.1 there, which the
    // projector's ray, 8 mm further right at y = −0.03, passes.
    let dir = tempfile::tempdir().expect("tmp");
    let spec = single_dot_spec(dir.path(), Aperture::levin());
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    let open_scene = wall_scene(2.0, 1.0, 0.0);
    let mut blocked_scene = open_scene.clone();
    blocked_scene.obstacles.push(Obstacle::Box {
        center_m: [CAMERA_M[0] + 1.0, 0.039, CAMERA_M[2]],
        size_m: [0.2, 0.122, 0.1],
        yaw_rad: 0.0,
        material: matte(1.0),
    });
    let camera = Vector3::from(CAMERA_M);
    let projector = camera + Vector3::new(0.0, -0.03, 0.0);
    let landing = Vector3::new(CAMERA_M[0] + 2.0, -0.03, CAMERA_M[2]);
    let ray = blocked_scene
        .intersect(&projector, &Vector3::x())
        .expect("the projector's ray lands");
    assert_eq!((ray.obstacle, ray.distance_m), (0, 2.0));
    let sight = blocked_scene
        .intersect(&camera, &(landing - camera))
        .expect("the line of sight is blocked");
    assert_eq!(sight.obstacle, 1);
    assert!(sight.distance_m < (landing - camera).norm());

    let seen = render(&mut renderer, &open_scene, &pose(), 0);
    let hidden = render(&mut renderer, &blocked_scene, &pose(), 0);
    assert!(seen.image[[144, 207]] > 1e-3, "{}", seen.image[[144, 207]]);
    assert_eq!(hidden.image[[144, 207]], 0.0);
    assert!(hidden.image.iter().all(|&v| v == 0.0));
    // The box itself is in the depth map, the wall behind it elsewhere.
    assert!((hidden.depth_m[[144, 192]] - 0.9).abs() < 1e-5);
    assert!((hidden.depth_m[[144, 300]] - 2.0).abs() < 1e-5);
}

/// Hand-computed ambient signal, linear units, of a pixel seeing albedo `albedo` under
/// `lux` through the Levin mask: ρ E Φ/π · A · (p/v)² · t · QE · cos⁴θ electrons per
/// working pixel, over B full-resolution pixels, at 0.47 DN/e⁻ over 4095 − 256 DN.
fn levin_ambient_linear(albedo: f64, lux: f64, row: usize, col: usize) -> f64 {
    let camera = Camera::default();
    let (cx, cy) = camera.principal_point_px();
    let f = camera.focal_length_px();
    let ray = Vector3::new((col as f64 - cx) / f, (row as f64 - cy) / f, 1.0).normalize();
    let open_area = 43.0 / 121.0 * (0.016_f64 / 1.4).powi(2);
    let pitch_m: f64 = 1.55e-6 * 4056.0 / 384.0;
    let sensor_distance_m = 1.0 / (1.0 / 0.016 - 1.0 / 0.5);
    let electrons = albedo * lux * AMBIENT_PHOTON_FLUX_PER_LUX / std::f64::consts::PI
        * open_area
        * (pitch_m / sensor_distance_m).powi(2)
        * 0.010
        * 0.2
        * ray.z.powi(4);
    let bins = (pitch_m / 1.55e-6).powi(2);
    electrons / bins * 0.47 / (4095.0 - 256.0)
}

#[test]
fn ambient_light_is_linear_in_lux_and_albedo() {
    let dir = tempfile::tempdir().expect("tmp");
    let spec = single_dot_spec(dir.path(), Aperture::levin());
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    // Pixels far from the dot (column 207 at 2 m, about 9 px across).
    let far = [(10, 10), (280, 370), (150, 40)];
    let dark = render(&mut renderer, &wall_scene(2.0, 1.0, 0.0), &pose(), 0);
    for &(row, col) in &far {
        assert_eq!(dark.image[[row, col]], 0.0);
    }
    for (albedo, lux) in [(1.0, 0.1), (0.5, 0.1), (1.0, 0.05), (0.35, 0.001)] {
        let lit = render(&mut renderer, &wall_scene(2.0, albedo, lux), &pose(), 0);
        for &(row, col) in &far {
            let value = f64::from(lit.image[[row, col]]);
            let expected = levin_ambient_linear(albedo, lux, row, col);
            assert!(
                (value / expected - 1.0).abs() < 1e-5,
                "albedo {albedo}, {lux} lx at ({row}, {col}): {value} vs {expected}"
            );
        }
    }
}

#[test]
fn ambient_light_is_below_the_dots_and_outdoors_noticeable() {
    // The full D435 pattern on bark (albedo 0.35) at 1.5 m.
    let spec = BankSpec::default();
    let sensor = spec.camera.sensor;
    let mut quiet = Renderer::new(&spec, noiseless()).expect("renderer");
    let dots = render(&mut quiet, &wall_scene(1.5, 0.35, 0.0), &pose(), 0).image;
    let dot_peak = dots.iter().copied().fold(0.0_f32, f32::max);
    let mean =
        |image: &Array2<f32>| image.iter().map(|&v| f64::from(v)).sum::<f64>() / image.len() as f64;
    for (lux, peak_ratio) in [(0.001, 1e5), (0.1, 1e3)] {
        let lit = render(&mut quiet, &wall_scene(1.5, 0.35, lux), &pose(), 0).image;
        let ambient = mean(&lit) - mean(&dots);
        assert!(ambient > 0.0);
        assert!(
            f64::from(dot_peak) / ambient > peak_ratio,
            "{lux} lx: ambient {ambient:.3e} against a dot peak of {dot_peak}"
        );
    }
    // With noise, 0.1 lx lifts the frame's mean by many standard errors of it.
    let mut noisy = Renderer::new(&spec, RenderOptions::default()).expect("renderer");
    let frame = render(&mut noisy, &wall_scene(1.5, 0.35, 0.1), &pose(), 5).image;
    let standard_error = dots
        .iter()
        .map(|&v| exposure_variance(&sensor, f64::from(v)))
        .sum::<f64>()
        .sqrt()
        / dots.len() as f64;
    let lift = mean(&frame) - mean(&dots);
    assert!(
        lift > 10.0 * standard_error,
        "lift {lift:.3e}, standard error {standard_error:.3e}"
    );
}

#[test]
fn frames_repeat_for_a_seed_whatever_the_cache_and_threads() {
    let scene = preset("forest2", 3).expect("preset");
    let spec = BankSpec::default();
    let mut warm = Renderer::new(&spec, RenderOptions::default()).expect("renderer");
    let first = render(&mut warm, &scene, &scene.start, 42);
    assert_eq!(render(&mut warm, &scene, &scene.start, 42), first);
    assert_ne!(
        render(&mut warm, &scene, &scene.start, 43).image,
        first.image
    );
    // A renderer that has seen other views, and one whose cache is emptied every frame.
    let mut elsewhere = scene.start;
    elsewhere.position_m[1] += 0.3;
    elsewhere.yaw_rad = 0.2;
    render(&mut warm, &scene, &elsewhere, 1);
    assert_eq!(render(&mut warm, &scene, &scene.start, 42), first);
    let mut starved = Renderer::new(
        &spec,
        RenderOptions {
            psf_cache_limit_bytes: 1,
            ..RenderOptions::default()
        },
    )
    .expect("renderer");
    render(&mut starved, &scene, &elsewhere, 1);
    assert_eq!(render(&mut starved, &scene, &scene.start, 42), first);
    let single_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let mut cold = Renderer::new(&spec, RenderOptions::default()).expect("renderer");
    let serial = single_thread.install(|| render(&mut cold, &scene, &scene.start, 42));
    assert_eq!(serial, first);
    // The forest is in view: dots on bark (albedo 0.3, from 1 m) and depths.
    assert!(first.image.iter().any(|&v| v > 0.01));
    assert!(first.depth_m.iter().filter(|&&d| d > 0.0).count() > first.depth_m.len() / 4);
}

#[test]
fn bad_input_is_an_error_naming_it() {
    let spec = BankSpec::default();
    let mut renderer = Renderer::new(&spec, noiseless()).expect("renderer");
    let mut frame = renderer.new_frame();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let scene = wall_scene(1.0, 1.0, 0.0);
    let message = |result: Result<(), RenderError>| result.expect_err("rejected").to_string();

    let mut dark_negative = scene.clone();
    dark_negative.ambient_lux = -1.0;
    let text = message(renderer.render(&dark_negative, &pose(), &mut rng, &mut frame));
    assert!(text.contains("ambient_lux"), "{text}");

    let outside = Pose {
        position_m: [-1.0, 0.0, 2.0],
        yaw_rad: 0.0,
    };
    let text = message(renderer.render(&scene, &outside, &mut rng, &mut frame));
    assert!(
        text.contains("position_m") && text.contains("outside"),
        "{text}"
    );

    let not_finite = Pose {
        position_m: [1.0, 0.0, 2.0],
        yaw_rad: f64::NAN,
    };
    let text = message(renderer.render(&scene, &not_finite, &mut rng, &mut frame));
    assert!(text.contains("yaw_rad"), "{text}");

    let inside_wall = Pose {
        position_m: [CAMERA_M[0] + 1.1, 0.0, 2.0],
        yaw_rad: 0.0,
    };
    let text = message(renderer.render(&scene, &inside_wall, &mut rng, &mut frame));
    assert!(text.contains("obstacles[0]"), "{text}");

    let mut small = RenderedFrame {
        image: Array2::zeros((10, 10)),
        depth_m: Array2::zeros((10, 10)),
        shown: Vec::new(),
    };
    let text = message(renderer.render(&scene, &pose(), &mut rng, &mut small));
    assert!(text.contains("10x10") && text.contains("288x384"), "{text}");

    for (options, name) in [
        (
            RenderOptions {
                floor_albedo: 1.5,
                ..RenderOptions::default()
            },
            "floor_albedo",
        ),
        (
            RenderOptions {
                max_range_m: f64::INFINITY,
                ..RenderOptions::default()
            },
            "max_range_m",
        ),
        (
            RenderOptions {
                psf_subpixel_steps: 0,
                ..RenderOptions::default()
            },
            "psf_subpixel_steps",
        ),
        (
            RenderOptions {
                min_dot_depth_m: 0.01,
                ..RenderOptions::default()
            },
            "min_dot_depth_m",
        ),
    ] {
        let text = Renderer::new(&spec, options)
            .expect_err("rejected")
            .to_string();
        assert!(text.contains(name), "{text}");
    }
    let bad_optics = BankSpec {
        projector: Projector {
            power_w: 0.0,
            ..Projector::default()
        },
        ..BankSpec::default()
    };
    let text = Renderer::new(&bad_optics, RenderOptions::default())
        .expect_err("rejected")
        .to_string();
    assert!(text.contains("power_w"), "{text}");
}
