use ndarray::{Array2, s};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

/// 64 × 48 px, f = 100 px, centred: slopes (u − 31.5)/100 are easy to sum by hand.
fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx_px: 100.0,
        fy_px: 100.0,
        cx_px: 31.5,
        cy_px: 23.5,
        width_px: 64,
        height_px: 48,
    }
}

/// The defaults with sidesteps as fast as the view's dodge asks: most tests here check that
/// dodge against hand sums, and holding it to the view has its own tests.
fn unheld() -> PlannerConfig {
    PlannerConfig {
        lateral_within_view: false,
        ..PlannerConfig::default()
    }
}

fn planner() -> Planner {
    Planner::new(unheld(), intrinsics()).unwrap()
}

fn depth_map(depth_m: Array2<f32>, sigma_m: f32) -> DepthMap {
    let sigma_m = Array2::from_elem(depth_m.dim(), sigma_m);
    DepthMap { depth_m, sigma_m }
}

fn open_scene() -> Array2<f32> {
    Array2::from_elem((48, 64), 3.0)
}

fn plan_depth(map: &DepthMap) -> Plan {
    planner().plan(PlannerInput::Depth(map), 0.05).unwrap()
}

fn close(a: f32, b: f64, tol: f64) -> bool {
    (f64::from(a) - b).abs() <= tol
}

#[test]
fn back_projection_matches_a_hand_computed_point() {
    let intrinsics = Intrinsics {
        fx_px: 200.0,
        fy_px: 100.0,
        cx_px: 10.0,
        cy_px: 5.0,
        width_px: 40,
        height_px: 30,
    };
    // x = (30 − 10)/200 · 2 = 0.2, y = (25 − 5)/100 · 2 = 0.4.
    assert_eq!(intrinsics.back_project(30.0, 25.0, 2.0), [0.2, 0.4, 2.0]);
}

#[test]
fn camera_intrinsics_invert_the_camera_projection() {
    let camera = Camera::default();
    let intrinsics = Intrinsics::from_camera(&camera);
    assert_eq!((intrinsics.width_px, intrinsics.height_px), (384, 288));
    assert_eq!((intrinsics.cx_px, intrinsics.cy_px), (191.5, 143.5));
    let point = intrinsics.back_project(300.0, 20.0, 1.7);
    let (u, v) = camera.project(point).unwrap();
    assert!(
        (u - 300.0).abs() < 1e-9 && (v - 20.0).abs() < 1e-9,
        "{u} {v}"
    );

    let half = intrinsics.scaled_to(192, 144);
    assert_eq!(half.fx_px, intrinsics.fx_px / 2.0);
    // The centre of a 192 × 144 image, pixel centres at integers.
    assert_eq!((half.cx_px, half.cy_px), (95.5, 71.5));
}

#[test]
fn bad_intrinsics_are_named() {
    let mut bad = intrinsics();
    bad.fy_px = 0.0;
    let err = Planner::new(PlannerConfig::default(), bad).unwrap_err();
    assert!(err.to_string().contains("fy_px"), "{err}");
    let mut bad = intrinsics();
    bad.width_px = 0;
    let err = Planner::new(PlannerConfig::default(), bad).unwrap_err();
    assert!(err.to_string().contains("width_px"), "{err}");
}

fn left_half_at_1_2_m() -> DepthMap {
    let mut depth = open_scene();
    depth.slice_mut(s![.., ..32]).fill(1.2);
    depth_map(depth, 0.0)
}

#[test]
fn obstacle_on_the_left_half_is_dodged_right_by_the_hand_computed_amount() {
    // By default the planner never turns: the sidestep is the view's dodge alone.
    let plan = plan_depth(&left_half_at_1_2_m());
    assert_eq!(plan.target.yaw_rate_radps, 0.0);
    // Per row Σ_{u<32} (31.5 − u)/100 = 5.12; 48 rows at 1/1.2² over 3072 px, times the
    // gain 20 and the cruise 0.5 m/s: 0.5555… m/s.
    let right = 5.12 * 48.0 / 1.44 / 3072.0 * 20.0 * 0.5;
    assert!(close(plan.target.right_mps, right, 1e-6), "{plan:?}");
    assert!(plan.target.down_mps.abs() < 1e-6, "{plan:?}");
    // The central window is columns 19..45: half of it is foreground.
    assert!(close(plan.central_foreground_fraction, 0.5, 1e-6));
    assert!(close(
        plan.target.forward_mps,
        0.5 * (1.0 - 0.75 * 0.5),
        1e-6
    ));
    assert!(close(plan.foreground_fraction, 0.5, 1e-6));
    assert_eq!(plan.nearest_foreground_m, Some(1.2));
    assert!(plan.command.right_mps > 0.0);
}

#[test]
fn sidesteps_are_held_to_what_the_view_has_covered_and_a_turning_planner_turns_toward_them() {
    let map = left_half_at_1_2_m();
    let forward: f64 = 0.5 * (1.0 - 0.75 * 0.5);
    // The half-view's slope is 32/100: 0.3125 m/s forward covers 0.1 m/s of sidestep, and
    // a tenth of the 1 m/s lateral limit is allowed on top.
    let reach = forward * 0.32 + 0.1;
    let turning = |gain| PlannerConfig {
        yaw_gain_per_s: gain,
        ..PlannerConfig::default()
    };
    for (config, yaw_rate) in [
        (PlannerConfig::default(), 0.0),
        (turning(1.0), (reach / forward).atan()),
        (turning(2.0), 1.0),
    ] {
        let mut planner = Planner::new(config, intrinsics()).unwrap();
        let plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
        assert!(close(plan.target.right_mps, reach, 1e-6), "{plan:?}");
        assert!(close(plan.target.forward_mps, forward, 1e-6), "{plan:?}");
        // Gain × the angle off the nose, within the 1 rad/s limit.
        assert!(
            close(plan.target.yaw_rate_radps, yaw_rate, 1e-6),
            "{plan:?}"
        );
        assert_eq!(
            plan.command.yaw_rate_radps > 0.0,
            yaw_rate > 0.0,
            "{plan:?}"
        );
    }
    // Unheld, the view's whole dodge of 0.5555 m/s passes.
    let plan = plan_depth(&map);
    assert!(plan.target.right_mps > 0.55, "{plan:?}");
}

/// A planner turning at 2/s per radian whose nose is `heading_rad` right of its course.
fn turned_planner(heading_rad: f64) -> Planner {
    let config = PlannerConfig {
        yaw_gain_per_s: 2.0,
        ..PlannerConfig::default()
    };
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    planner.heading_rad = heading_rad;
    planner
}

#[test]
fn a_turned_planner_in_open_space_turns_back_onto_its_course() {
    let map = depth_map(open_scene(), 0.05);
    let mut planner = turned_planner(0.3);
    let plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
    // The cruise pulls along the course, 0.3 rad left of the nose, and the nose follows at
    // 2/s per radian.
    assert!(
        close(plan.target.forward_mps, 0.5 * 0.3_f64.cos(), 1e-6),
        "{plan:?}"
    );
    assert!(
        close(plan.target.right_mps, -0.5 * 0.3_f64.sin(), 1e-6),
        "{plan:?}"
    );
    assert!(close(plan.target.yaw_rate_radps, -0.6, 1e-6), "{plan:?}");
    let mut plan = plan;
    for _ in 0..200 {
        plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
    }
    assert!(
        planner.heading_rad().abs() < 1e-3,
        "{}",
        planner.heading_rad()
    );
    assert!(plan.command.right_mps.abs() < 1e-3, "{plan:?}");
    assert!(close(plan.command.forward_mps, 0.5, 1e-3), "{plan:?}");
}

#[test]
fn a_hold_keeps_the_course_and_a_new_engagement_takes_the_nose_as_it() {
    let map = depth_map(open_scene(), 0.05);
    let mut planner = turned_planner(0.3);
    // A fail-safe hold turns nothing, so the course stays 0.3 rad left of the nose.
    planner.reset();
    let plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
    assert!(close(plan.target.yaw_rate_radps, -0.6, 1e-6), "{plan:?}");
    // A new engagement flies on from where the nose points.
    planner.restart();
    assert_eq!(planner.heading_rad(), 0.0);
    let plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
    assert_eq!(plan.target.yaw_rate_radps, 0.0, "{plan:?}");
    assert_eq!(plan.target.right_mps, 0.0, "{plan:?}");
}

#[test]
fn obstacle_on_top_is_dodged_down() {
    let mut depth = open_scene();
    depth.slice_mut(s![..24, ..]).fill(0.8);
    let plan = plan_depth(&depth_map(depth, 0.05));
    assert!(plan.target.down_mps > 0.1, "{plan:?}");
    assert!(plan.command.down_mps > 0.0, "{plan:?}");
    assert!(plan.target.right_mps.abs() < 1e-6, "{plan:?}");
}

/// Random rectangles at one depth; returns the map and the foreground's pixel centroid
/// offset from the principal point.
fn blob_scene(rng: &mut ChaCha8Rng) -> (DepthMap, [f64; 2]) {
    let background = if rng.random_bool(0.5) { 3.0 } else { 0.0 };
    let mut depth = Array2::from_elem((48, 64), background);
    let obstacle_m = rng.random_range(0.5..1.2);
    for _ in 0..rng.random_range(1..4) {
        let (row, column) = (rng.random_range(0..48), rng.random_range(0..64));
        let (rows, columns) = (rng.random_range(1..30), rng.random_range(1..30));
        depth
            .slice_mut(s![
                row..(row + rows).min(48),
                column..(column + columns).min(64)
            ])
            .fill(obstacle_m);
    }
    let (mut sum, mut count) = ([0.0; 2], 0.0);
    for ((row, column), &z) in depth.indexed_iter() {
        if z == obstacle_m {
            sum[0] += column as f64 - 31.5;
            sum[1] += row as f64 - 23.5;
            count += 1.0;
        }
    }
    let sigma_m = rng.random_range(0.0..0.04);
    (depth_map(depth, sigma_m), sum.map(|s| s / count))
}

#[test]
fn random_blobs_are_never_dodged_toward_their_centroid() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut dodged = 0;
    for _ in 0..200 {
        let (map, centroid) = blob_scene(&mut rng);
        let plan = plan_depth(&map);
        for command in [plan.target, plan.command] {
            let toward = f64::from(command.right_mps) * centroid[0]
                + f64::from(command.down_mps) * centroid[1];
            assert!(toward <= 1e-9, "{plan:?} centroid {centroid:?}");
        }
        dodged += usize::from(plan.target.right_mps.hypot(plan.target.down_mps) > 0.01);
    }
    assert!(dodged > 150, "only {dodged} of 200 scenes were dodged");
}

#[test]
fn limits_and_rate_limit_hold_under_any_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut planner = planner();
    let config = planner.config().clone();
    let specials = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        -1.0,
        1e-30,
        1e30,
    ];
    let mut previous = VelocityCommand::HOLD;
    let tol = 1e-5;
    for tick in 0..300 {
        let dt_s = rng.random_range(0.001..0.2);
        let mut draw = |scale: f32| {
            if rng.random_bool(0.2) {
                specials[rng.random_range(0..specials.len())]
            } else {
                rng.random_range(0.0..scale)
            }
        };
        let plan = if tick % 4 == 3 {
            let mask = Array2::from_shape_simple_fn((48, 64), || draw(1.0) > 0.5);
            planner.plan(PlannerInput::Foreground(mask.view()), dt_s)
        } else {
            let depth_m = Array2::from_shape_simple_fn((48, 64), || draw(3.0));
            let sigma_m = Array2::from_shape_simple_fn((48, 64), || draw(1.0));
            planner.plan(PlannerInput::Depth(&DepthMap { depth_m, sigma_m }), dt_s)
        }
        .unwrap();
        for command in [plan.command, plan.target] {
            assert!(command.is_finite(), "{plan:?}");
            assert!(f64::from(command.right_mps.abs()) <= config.max_lateral_mps + tol);
            assert!(f64::from(command.down_mps.abs()) <= config.max_vertical_mps + tol);
            assert!(command.forward_mps >= 0.0);
            assert!(f64::from(command.forward_mps) <= config.forward_speed_mps + tol);
        }
        let step = [
            plan.command.forward_mps - previous.forward_mps,
            plan.command.right_mps - previous.right_mps,
            plan.command.down_mps - previous.down_mps,
        ];
        let step_mps = f64::from(step.iter().map(|s| s * s).sum::<f32>().sqrt());
        assert!(
            step_mps <= config.max_accel_mps2 * f64::from(dt_s) + tol,
            "tick {tick}"
        );
        previous = plan.command;
    }
}

#[test]
fn mirror_symmetric_scenes_do_not_dodge_sideways() {
    let mut depth = open_scene();
    // Columns 22..42 are symmetric about c_x = 31.5.
    depth.slice_mut(s![10..20, 22..42]).fill(0.9);
    let plan = plan_depth(&depth_map(depth, 0.1));
    assert!(plan.target.right_mps.abs() < 1e-6, "{plan:?}");
    assert!(plan.target.down_mps > 0.0, "{plan:?}");
}

#[test]
fn mirroring_a_scene_negates_the_lateral_command() {
    // At the default gain these scenes push hard (a sixth of the limits or more); at a gain
    // of 0.5 the push is under 0.05 of them, so the planner steers by the largest free
    // region, a dodge of at least WEAK_DODGE_SHARE of the limits. Random scenes have
    // no exact tie between free regions and no free centroid exactly on c_x, the only cases
    // where a scene and its mirror are both dodged right (see
    // centred_symmetric_obstacles_are_dodged_right).
    let weak_push = PlannerConfig {
        repulsive_gain_m2: 0.5,
        ..unheld()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..20 {
        let depth_m = Array2::from_shape_simple_fn((48, 64), || rng.random_range(0.3f32..3.0));
        let sigma_m = Array2::from_shape_simple_fn((48, 64), || rng.random_range(0.0f32..0.3));
        let scene = DepthMap {
            depth_m: depth_m.clone(),
            sigma_m: sigma_m.clone(),
        };
        let mirrored = DepthMap {
            depth_m: depth_m.slice(s![.., ..;-1]).to_owned(),
            sigma_m: sigma_m.slice(s![.., ..;-1]).to_owned(),
        };
        for (config, min_share) in [(unheld(), 0.0), (weak_push.clone(), 0.1)] {
            let plan = |map: &DepthMap| {
                let mut planner = Planner::new(config.clone(), intrinsics()).unwrap();
                planner.plan(PlannerInput::Depth(map), 0.05).unwrap()
            };
            let (a, b) = (plan(&scene), plan(&mirrored));
            for (a, b) in [(a.target, b.target), (a.command, b.command)] {
                assert!((a.right_mps + b.right_mps).abs() <= 1e-5, "{a:?} {b:?}");
                assert!((a.down_mps - b.down_mps).abs() <= 1e-5, "{a:?} {b:?}");
                assert!((a.forward_mps - b.forward_mps).abs() <= 1e-5, "{a:?} {b:?}");
            }
            assert!(
                a.target.right_mps.abs() > 1e-4,
                "scene too symmetric to test: {a:?}"
            );
            let share = f64::from(a.target.right_mps.abs() / 1.0)
                .max(f64::from(a.target.down_mps.abs() / 0.5));
            assert!(share >= min_share - 1e-6, "{share} {a:?}");
        }
    }
}

#[test]
fn open_and_empty_scenes_converge_to_cruise_straight_ahead() {
    for depth in [open_scene(), Array2::zeros((48, 64))] {
        let map = depth_map(depth, 0.05);
        let mut planner = planner();
        let mut plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
        // From hover, the first step is the rate limit: 2 m/s² · 0.05 s.
        assert!(close(plan.command.forward_mps, 0.1, 1e-6), "{plan:?}");
        for _ in 0..200 {
            plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
        }
        assert!(close(plan.command.forward_mps, 0.5, 1e-4), "{plan:?}");
        assert_eq!((plan.command.right_mps, plan.command.down_mps), (0.0, 0.0));
        assert_eq!(plan.foreground_fraction, 0.0);
        assert_eq!(plan.nearest_foreground_m, None);

        // After a reset the planner ramps up from hover again.
        planner.reset();
        let plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
        assert!(close(plan.command.forward_mps, 0.1, 1e-6), "{plan:?}");
    }
}

#[test]
fn uncertainty_makes_the_planner_more_cautious() {
    let depth = Array2::from_elem((48, 64), 2.5);
    // Z_F = 1.5 m (2.0 m for a face), two sigmas of caution: 2.5 − 2·0.1 is beyond both,
    // 2.5 − 2·0.75 is not.
    let sure = plan_depth(&depth_map(depth.clone(), 0.1));
    assert_eq!(sure.foreground_fraction, 0.0);
    let unsure = plan_depth(&depth_map(depth.clone(), 0.75));
    assert_eq!(unsure.foreground_fraction, 1.0);
    assert_eq!(unsure.nearest_foreground_m, Some(1.0));
    // Nothing is free any more, so the planner stops instead of creeping on.
    assert_eq!(unsure.target.forward_mps, 0.0, "{unsure:?}");

    let config = PlannerConfig {
        caution_sigmas: 0.0,
        ..unheld()
    };
    let mut trusting = Planner::new(config, intrinsics()).unwrap();
    let plan = trusting
        .plan(PlannerInput::Depth(&depth_map(depth, 0.75)), 0.05)
        .unwrap();
    assert_eq!(plan.foreground_fraction, 0.0);
}

/// Open space with columns `columns` of every row at `depth_m`, exact.
fn band_scene(columns: std::ops::Range<usize>, depth_m: f32) -> DepthMap {
    let mut depth = open_scene();
    depth.slice_mut(s![.., columns]).fill(depth_m);
    depth_map(depth, 0.0)
}

#[test]
fn a_face_wider_than_the_default_width_is_dodged_from_the_wide_face_depth() {
    // At 1.8 m, beyond Z_F = 1.5 m but nearer than 2.0 m, 28 columns of 1/100 rad each span
    // 28 · 0.01 · 1.8 = 0.504 m: a face, and foreground.
    let face = plan_depth(&band_scene(0..28, 1.8));
    assert!(
        close(face.foreground_fraction, 28.0 / 64.0, 1e-9),
        "{face:?}"
    );
    assert!(
        close(face.nearest_foreground_m.unwrap(), 1.8, 1e-6),
        "{face:?}"
    );
    // Per row Σ_{u<28} (31.5 − u)/100 = 5.04; 48 rows at 1/1.8² over 3072 px, times the
    // gain 20 and the cruise 0.5 m/s.
    let right = 5.04 * 48.0 / (1.8 * 1.8) / 3072.0 * 20.0 * 0.5;
    assert!(close(face.target.right_mps, right, 1e-6), "{face:?}");
    // 27 columns span 0.486 m, under 0.5 m: a trunk, passed from Z_F on.
    let trunk = plan_depth(&band_scene(0..27, 1.8));
    assert_eq!(trunk.foreground_fraction, 0.0, "{trunk:?}");
    assert_eq!(trunk.target.right_mps, 0.0, "{trunk:?}");
    // Nor does a face at 2.0 m count, or any face once the wide-face depth is Z_F's.
    assert_eq!(plan_depth(&band_scene(0..64, 2.0)).foreground_fraction, 0.0);
    let config = PlannerConfig {
        wide_face_depth_m: 1.5,
        ..unheld()
    };
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    let plan = planner
        .plan(PlannerInput::Depth(&band_scene(0..28, 1.8)), 0.05)
        .unwrap();
    assert_eq!(plan.foreground_fraction, 0.0, "{plan:?}");
}

#[test]
fn a_slit_narrower_than_the_drone_does_not_split_a_face() {
    // Two 25-column halves at 1.8 m span 0.45 m each, under the 0.5 m of a face; the 3
    // columns between them are 0.054 m wide there, under the drone's 0.21 m, so together they
    // make one face of 53 columns (0.954 m).
    let mut depth = open_scene();
    depth.slice_mut(s![.., 4..29]).fill(1.8);
    depth.slice_mut(s![.., 32..57]).fill(1.8);
    let map = depth_map(depth, 0.0);
    let plan = plan_depth(&map);
    assert!(
        close(plan.foreground_fraction, 50.0 / 64.0, 1e-9),
        "{plan:?}"
    );
    let config = PlannerConfig {
        wide_face_gap_m: 0.0,
        ..unheld()
    };
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    let plan = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap();
    assert_eq!(plan.foreground_fraction, 0.0, "{plan:?}");
}

#[test]
fn faces_join_across_gaps_narrower_than_the_gap_at_their_nearest_depth() {
    // f = 100 px: a column at 1 m is 0.01 m wide.
    let mut row = vec![Some(3.0); 64];
    row[2..10].fill(Some(1.0));
    // 20 columns, 0.2 m at 1.0 m: joined. An invalid pixel is a gap of one column.
    row[30..40].fill(Some(1.2));
    row[35] = None;
    // 22 columns, 0.22 m at the face's 1.0 m: not joined, though 0.33 m at 1.5 m would be.
    row[62..64].fill(Some(1.5));
    let mut faces = Vec::new();
    for_each_face(&row, 2.0, 0.21, 0.01, |columns, nearest_m| {
        faces.push((columns, nearest_m));
    });
    assert_eq!(faces, [(2..40, 1.0), (62..64, 1.5)]);
    // Nothing nearer than the face depth: no face; with no gap allowed, every run is one.
    for_each_face(&row, 0.5, 0.21, 0.01, |_, _| panic!("a face at 0.5 m"));
    let mut runs = Vec::new();
    for_each_face(&row, 2.0, 0.0, 0.01, |columns, _| runs.push(columns));
    assert_eq!(runs, [2..10, 30..35, 36..40, 62..64]);
}

#[test]
fn specks_are_ignored() {
    let mut depth = open_scene();
    // 4 px of 3072 is below the 0.2 % speck threshold.
    depth.slice_mut(s![20..22, 5..7]).fill(0.5);
    let plan = plan_depth(&depth_map(depth, 0.0));
    assert!(plan.foreground_fraction > 0.0);
    assert_eq!((plan.target.right_mps, plan.target.down_mps), (0.0, 0.0));
}

#[test]
fn config_errors_name_the_key_and_its_range() {
    let d = PlannerConfig::default;
    let cases = [
        (
            "forward_speed_mps",
            PlannerConfig {
                forward_speed_mps: f64::NAN,
                ..d()
            },
        ),
        (
            "foreground_depth_m",
            PlannerConfig {
                foreground_depth_m: 0.0,
                ..d()
            },
        ),
        (
            "wide_face_depth_m",
            PlannerConfig {
                wide_face_depth_m: 1.0,
                ..d()
            },
        ),
        (
            "wide_face_width_m",
            PlannerConfig {
                wide_face_width_m: 0.0,
                ..d()
            },
        ),
        (
            "wide_face_gap_m",
            PlannerConfig {
                wide_face_gap_m: -0.1,
                ..d()
            },
        ),
        (
            "caution_sigmas",
            PlannerConfig {
                caution_sigmas: -1.0,
                ..d()
            },
        ),
        (
            "min_range_m",
            PlannerConfig {
                min_range_m: 2.0,
                ..d()
            },
        ),
        (
            "repulsive_gain_m2",
            PlannerConfig {
                repulsive_gain_m2: f64::INFINITY,
                ..d()
            },
        ),
        (
            "free_space_gain",
            PlannerConfig {
                free_space_gain: -0.1,
                ..d()
            },
        ),
        (
            "max_lateral_mps",
            PlannerConfig {
                max_lateral_mps: 0.0,
                ..d()
            },
        ),
        (
            "max_vertical_mps",
            PlannerConfig {
                max_vertical_mps: 11.0,
                ..d()
            },
        ),
        (
            "max_accel_mps2",
            PlannerConfig {
                max_accel_mps2: 0.0,
                ..d()
            },
        ),
        (
            "smoothing_time_s",
            PlannerConfig {
                smoothing_time_s: -0.1,
                ..d()
            },
        ),
        (
            "min_foreground_fraction",
            PlannerConfig {
                min_foreground_fraction: 1.0,
                ..d()
            },
        ),
        (
            "central_window_fraction",
            PlannerConfig {
                central_window_fraction: 0.0,
                ..d()
            },
        ),
        (
            "blocked_speed_fraction",
            PlannerConfig {
                blocked_speed_fraction: 1.5,
                ..d()
            },
        ),
        (
            "brake_distance_m",
            PlannerConfig {
                brake_distance_m: 0.0,
                ..d()
            },
        ),
    ];
    for (key, config) in cases {
        let err = config.validate().unwrap_err();
        assert!(
            matches!(&err, PlannerError::InvalidParameter { name, .. } if *name == key),
            "{key}: {err}"
        );
        assert!(err.to_string().contains("must be in"), "{err}");
    }
    // The message gives the range and the value. The brake distance cannot lie beyond the
    // Z_F that defines foreground, nor can a face count only from nearer than all else does.
    for (config, message) in [
        (
            PlannerConfig {
                min_foreground_fraction: 1.0,
                ..d()
            },
            "[0, 1), got 1",
        ),
        (
            PlannerConfig {
                brake_distance_m: 1.6,
                ..d()
            },
            "(0, 1.5], got 1.6",
        ),
        (
            PlannerConfig {
                wide_face_depth_m: 1.4,
                ..d()
            },
            "[1.5, 20], got 1.4",
        ),
    ] {
        let err = config.validate().unwrap_err();
        assert!(err.to_string().contains(message), "{err}");
    }
    assert_eq!(PlannerConfig::default().validate(), Ok(()));
}

#[test]
fn config_files_fill_defaults_and_reject_unknown_keys() {
    let config: PlannerConfig = serde_json::from_str(r#"{"forward_speed_mps": 1.5}"#).unwrap();
    assert_eq!(config.forward_speed_mps, 1.5);
    assert_eq!(
        config.max_accel_mps2,
        PlannerConfig::default().max_accel_mps2
    );
    let err = serde_json::from_str::<PlannerConfig>(r#"{"max_speed": 1.0}"#).unwrap_err();
    assert!(err.to_string().contains("max_speed"), "{err}");
}

#[test]
fn inputs_of_the_wrong_size_and_bad_time_steps_are_errors() {
    let mut planner = planner();
    let err = planner
        .plan(PlannerInput::Depth(&DepthMap::zeros(10, 10)), 0.05)
        .unwrap_err();
    assert_eq!(
        err,
        PlannerError::SizeMismatch {
            what: "depth_m",
            expected: (48, 64),
            got: (10, 10),
        }
    );
    assert!(err.to_string().contains("scaled_to"), "{err}");
    let mut map = DepthMap::zeros(48, 64);
    map.sigma_m = Array2::zeros((48, 63));
    let err = planner.plan(PlannerInput::Depth(&map), 0.05).unwrap_err();
    assert!(
        matches!(
            err,
            PlannerError::SizeMismatch {
                what: "sigma_m",
                ..
            }
        ),
        "{err}"
    );
    let mask = Array2::from_elem((64, 48), false);
    let err = planner
        .plan(PlannerInput::Foreground(mask.view()), 0.05)
        .unwrap_err();
    assert!(
        matches!(
            err,
            PlannerError::SizeMismatch {
                what: "foreground",
                ..
            }
        ),
        "{err}"
    );
    for dt_s in [0.0, -0.05, f32::NAN, f32::INFINITY] {
        let err = planner
            .plan(PlannerInput::Depth(&DepthMap::zeros(48, 64)), dt_s)
            .unwrap_err();
        assert!(err.to_string().contains("dt_s"), "{err}");
    }
}

fn plan_mask(config: PlannerConfig, mask: &Array2<bool>) -> Plan {
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    planner
        .plan(PlannerInput::Foreground(mask.view()), 0.05)
        .unwrap()
}

#[test]
fn foreground_mode_steers_toward_free_space_on_the_right() {
    let mut mask = Array2::from_elem((48, 64), false);
    mask.slice_mut(s![.., ..40]).fill(true);
    let config = PlannerConfig {
        free_space_gain: 5.0,
        ..unheld()
    };
    let plan = plan_mask(config, &mask);
    // Free columns 40..64 have their centroid at 51.5: slope 0.2, times gain 5 and 0.5 m/s.
    assert!(close(plan.target.right_mps, 0.5, 1e-6), "{plan:?}");
    assert!(plan.target.down_mps.abs() < 1e-9, "{plan:?}");
    // 21 of the central window's 26 columns are blocked.
    let forward = 0.5 * (1.0 - 0.75 * 21.0 / 26.0);
    assert!(close(plan.target.forward_mps, forward, 1e-6), "{plan:?}");
    assert!(plan.command.right_mps > 0.0);
    assert_eq!(plan.nearest_foreground_m, None);
}

#[test]
fn a_zero_free_space_gain_sidesteps_toward_the_free_side() {
    // Foreground over the right 40 columns blocks the centre; the free centroid is on the
    // left (column 11.5). With no gain the steer is zero, so the weak-dodge sidestep alone
    // moves: 0.1 of max_lateral_mps to the left, never toward the obstacle.
    let mut mask = Array2::from_elem((48, 64), false);
    mask.slice_mut(s![.., 24..]).fill(true);
    let config = PlannerConfig {
        free_space_gain: 0.0,
        ..unheld()
    };
    let plan = plan_mask(config, &mask);
    assert!(close(plan.target.right_mps, -0.1, 1e-7), "{plan:?}");
}

#[test]
fn foreground_mode_picks_the_largest_free_region() {
    let mut mask = Array2::from_elem((48, 64), false);
    // A pole over columns 30..38 leaves 30 free columns on the left, 26 on the right.
    mask.slice_mut(s![.., 30..38]).fill(true);
    let plan = plan_mask(unheld(), &mask);
    // Left centroid at column 14.5: slope −0.17, times gain 10 and 0.5 m/s.
    assert!(close(plan.target.right_mps, -0.85, 1e-6), "{plan:?}");
}

#[test]
fn foreground_mode_flies_on_when_the_centre_is_clear_and_slides_when_all_is_blocked() {
    let mut mask = Array2::from_elem((48, 64), false);
    // Foreground outside the central window (columns 19..45) is no reason to dodge.
    mask.slice_mut(s![.., ..8]).fill(true);
    let plan = plan_mask(unheld(), &mask);
    assert_eq!(
        plan.target,
        VelocityCommand {
            forward_mps: 0.5,
            right_mps: 0.0,
            down_mps: 0.0,
            yaw_rate_radps: 0.0,
        }
    );
    // No free region anywhere: stop rather than creep on at blocked_speed_fraction, and
    // slide right at a tenth of the 1 m/s limit rather than hover for ever.
    let slide = VelocityCommand {
        forward_mps: 0.0,
        right_mps: 0.1,
        down_mps: 0.0,
        yaw_rate_radps: 0.0,
    };
    let mut blocked = Array2::from_elem((48, 64), true);
    let plan = plan_mask(unheld(), &blocked);
    assert_eq!(plan.target, slide, "{plan:?}");
    // A free speck (4 px of 3072, under the 0.2 % min_foreground_fraction) in the bottom
    // corner is no way through: no steer down toward it.
    blocked.slice_mut(s![46.., 62..]).fill(false);
    let plan = plan_mask(unheld(), &blocked);
    assert_eq!(plan.target, slide, "{plan:?}");
    // Twice that (8 px) is a region, and PeAR steers toward it: right and down.
    blocked.slice_mut(s![44.., 62..]).fill(false);
    let plan = plan_mask(unheld(), &blocked);
    assert!(
        plan.target.right_mps > 0.1 && plan.target.down_mps > 0.0,
        "{plan:?}"
    );
}

/// A pole over `columns` of every row at 1 m, the rest open at 3 m.
fn pole_scene(columns: std::ops::Range<usize>) -> DepthMap {
    let mut depth = open_scene();
    depth.slice_mut(s![.., columns]).fill(1.0);
    depth_map(depth, 0.0)
}

#[test]
fn a_centred_pole_is_dodged_toward_the_wider_free_side() {
    // Columns 30..38 leave 30 free columns on the left and 26 on the right. The push is
    // per row Σ (u − 31.5)/100 = 0.16 to the left, 48 rows over 3072 px, times the gain 20
    // and 0.5 m/s: 0.025 m/s, under a tenth of the 1 m/s limit, too weak to clear the pole.
    let plan = plan_depth(&pole_scene(30..38));
    // So it steers to the left region's centroid, column 14.5: slope −0.17, times the free-
    // space gain 10 and 0.5 m/s.
    assert!(close(plan.target.right_mps, -0.85, 1e-6), "{plan:?}");
    assert!(plan.target.down_mps.abs() < 1e-9, "{plan:?}");
    // 8 of the central window's 26 columns are blocked, at 1 m: beyond the brake distance.
    let forward = 0.5 * (1.0 - 0.75 * 8.0 / 26.0);
    assert!(close(plan.target.forward_mps, forward, 1e-6), "{plan:?}");
    assert!(plan.command.right_mps < 0.0, "{plan:?}");

    // Its mirror image, columns 26..34, goes the other way.
    let plan = plan_depth(&pole_scene(26..34));
    assert!(close(plan.target.right_mps, 0.85, 1e-6), "{plan:?}");

    // A pole off to the side pushes hard enough by itself: the push, not the free-space
    // steer. Columns 40..48: Σ (u − 31.5)/100 = 0.96 per row, times 48 / 3072 · 20 · 0.5.
    let plan = plan_depth(&pole_scene(40..48));
    assert!(close(plan.target.right_mps, -0.15, 1e-6), "{plan:?}");
}

#[test]
fn centred_symmetric_obstacles_are_dodged_right() {
    // Columns 28..36 leave 28 free columns on each side: an exact tie, which goes to the
    // right region, centroid column 49.5: slope 0.18, times 10 and 0.5 m/s.
    let pole = pole_scene(28..36);
    let plan = plan_depth(&pole);
    assert!(close(plan.target.right_mps, 0.9, 1e-6), "{plan:?}");
    // The foreground mode shares the rule and the tie-break.
    let mask = pole.depth_m.mapv(|z| z < 1.25);
    let plan = plan_mask(unheld(), &mask);
    assert!(close(plan.target.right_mps, 0.9, 1e-6), "{plan:?}");

    // A box centred in both axes (rows 14..34, columns 22..42) leaves one ring of free
    // space, centred too: no side to steer to, so it sidesteps right at a tenth of the
    // 1 m/s lateral limit.
    let mut depth = open_scene();
    depth.slice_mut(s![14..34, 22..42]).fill(1.0);
    let plan = plan_depth(&depth_map(depth, 0.0));
    assert!(close(plan.target.right_mps, 0.1, 1e-7), "{plan:?}");
    assert!(plan.target.down_mps.abs() < 1e-9, "{plan:?}");
    // The box covers 20 of the central window's 26 columns and all its rows 14..33.
    let forward = 0.5 * (1.0 - 0.75 * 20.0 / 26.0);
    assert!(close(plan.target.forward_mps, forward, 1e-6), "{plan:?}");
}

#[test]
fn a_wall_over_the_whole_view_stops_the_drone() {
    let plan = plan_depth(&depth_map(Array2::from_elem((48, 64), 0.8), 0.0));
    assert_eq!(plan.foreground_fraction, 1.0);
    assert_eq!(plan.nearest_foreground_m, Some(0.8));
    assert_eq!(plan.target.forward_mps, 0.0, "{plan:?}");
    // A uniform wall pushes evenly both ways, and there is no free region to steer to.
    assert!(plan.target.right_mps.abs() < 1e-9, "{plan:?}");
    assert!(plan.target.down_mps.abs() < 1e-9, "{plan:?}");
    // From hover the command stays at hover.
    assert_eq!(plan.command.forward_mps, 0.0, "{plan:?}");
}

#[test]
fn foreground_nearer_than_the_brake_distance_stops_forward_motion_but_not_the_dodge() {
    let left_half = |depth_m: f32, sigma_m: f32| {
        let mut depth = open_scene();
        depth.slice_mut(s![.., ..32]).fill(depth_m);
        depth_map(depth, sigma_m)
    };
    // At 0.3 m the push right is 5.12 · 48 / 0.09 / 3072 · 20 · 0.5 = 8.9 m/s, clamped to
    // the 1 m/s limit; 0.3 m is inside the 0.4 m brake distance.
    let plan = plan_depth(&left_half(0.3, 0.0));
    assert_eq!(plan.target.forward_mps, 0.0, "{plan:?}");
    assert!(close(plan.target.right_mps, 1.0, 1e-6), "{plan:?}");
    // From hover the first command moves right at the rate limit, 2 m/s² · 0.05 s.
    assert_eq!(plan.command.forward_mps, 0.0, "{plan:?}");
    assert!(close(plan.command.right_mps, 0.1, 1e-6), "{plan:?}");

    // At 0.5 m it flies on, slowed by the half-blocked window as before.
    let plan = plan_depth(&left_half(0.5, 0.0));
    assert!(close(plan.target.forward_mps, 0.3125, 1e-6), "{plan:?}");
    // 0.45 m with 0.1 m of sigma is 0.35 m cautiously: it brakes.
    let plan = plan_depth(&left_half(0.45, 0.1));
    assert_eq!(plan.target.forward_mps, 0.0, "{plan:?}");

    // Near foreground outside the central window (columns 19..45) does not brake.
    let mut depth = open_scene();
    depth.slice_mut(s![.., ..10]).fill(0.3);
    let plan = plan_depth(&depth_map(depth, 0.0));
    assert_eq!(plan.target.forward_mps, 0.5, "{plan:?}");
    assert!(plan.target.right_mps > 0.0, "{plan:?}");
}

#[test]
fn full_resolution_free_space_is_searched_on_a_grid_with_the_same_answer() {
    // The right-free scene above at 6x the size (384 x 288, f = 600 px): the search runs on
    // every 4th pixel, whose centroid (column 312 against the exact 311.5) moves the steer by
    // under half a percent.
    let intrinsics = intrinsics().scaled_to(384, 288);
    let mut mask = Array2::from_elem((288, 384), false);
    mask.slice_mut(s![.., ..240]).fill(true);
    let config = PlannerConfig {
        free_space_gain: 5.0,
        ..unheld()
    };
    let mut planner = Planner::new(config, intrinsics).unwrap();
    let plan = planner
        .plan(PlannerInput::Foreground(mask.view()), 0.05)
        .unwrap();
    let exact = 5.0 * 0.5 * (311.5 - intrinsics.cx_px) / intrinsics.fx_px;
    assert!(
        close(plan.target.right_mps, exact, 0.005 * exact),
        "{plan:?}"
    );
    assert!(plan.target.down_mps.abs() < 0.005, "{plan:?}");
}

/// Flies a planner past a remembered obstacle: a patch at the right edge at 1.6 m (beyond
/// Z_F, so never dodged), then open frames at 0.5 m/s until it is beside the vehicle, then
/// `last` (0.1 s frames; no smoothing or rate limit, so commands equal targets).
fn pass_an_obstacle_on_the_right(memory_s: f64, last: &Array2<f32>) -> Plan {
    let config = PlannerConfig {
        smoothing_time_s: 0.0,
        max_accel_mps2: 100.0,
        memory_s,
        visual_odometry: false,
        ..unheld()
    };
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    let mut patch = open_scene();
    patch.slice_mut(s![20..28, 62..]).fill(1.6);
    let step = |planner: &mut Planner, depth: &Array2<f32>| {
        let map = depth_map(depth.clone(), 0.0);
        planner.plan(PlannerInput::Depth(&map), 0.1).unwrap()
    };
    assert_eq!(step(&mut planner, &patch).command.forward_mps, 0.5);
    // The memory samples every 2nd column (64 × 48 px ≥ 1728 samples): column 63, so
    // x = 0.315 · 1.6 = 0.504 m. 22 frames at 0.05 m each bring z from 1.6 to 0.5 m, the
    // look-ahead of 1 s of cruise.
    for _ in 0..22 {
        let plan = step(&mut planner, &open_scene());
        assert_eq!(plan.command.forward_mps, 0.5, "{plan:?}");
    }
    if memory_s > 0.0 {
        assert_eq!(planner.remembered_points(), 4, "rows 21, 23, 25, 27");
    }
    step(&mut planner, last)
}

#[test]
fn a_remembered_obstacle_beside_the_vehicle_caps_the_dodge_toward_it() {
    let mut left_wall = open_scene();
    left_wall.slice_mut(s![.., ..32]).fill(1.2);
    // The hand-computed dodge of `obstacle_on_the_left_half_is_dodged_right_...`.
    let free = pass_an_obstacle_on_the_right(0.0, &left_wall);
    assert!(close(free.target.right_mps, 0.5555, 1e-4), "{free:?}");
    // Beside: 0.504 m right; it allows (0.504 − 0.3) / 0.5 s = 0.408 m/s toward it.
    let capped = pass_an_obstacle_on_the_right(3.0, &left_wall);
    assert!(close(capped.target.right_mps, 0.408, 1e-4), "{capped:?}");
    assert_eq!(capped.target.forward_mps, free.target.forward_mps);
    // A dodge away from it is left alone.
    let mut right_wall = open_scene();
    right_wall.slice_mut(s![.., 32..]).fill(1.2);
    let away = pass_an_obstacle_on_the_right(3.0, &right_wall);
    assert!(close(away.target.right_mps, -0.5555, 1e-4), "{away:?}");
}

#[test]
fn the_memory_forgets_after_memory_s_and_on_reset() {
    let mut left_wall = open_scene();
    left_wall.slice_mut(s![.., ..32]).fill(1.2);
    // 2.3 s after it was seen the patch is still remembered at memory_s = 2.5 …
    let kept = pass_an_obstacle_on_the_right(2.5, &left_wall);
    assert!(close(kept.target.right_mps, 0.408, 1e-4), "{kept:?}");
    // … and forgotten at 2.25 (2.2 s old at the 22nd open frame, 2.3 s at the last).
    let forgotten = pass_an_obstacle_on_the_right(2.25, &left_wall);
    assert!(
        close(forgotten.target.right_mps, 0.5555, 1e-4),
        "{forgotten:?}"
    );
    let mut planner = planner();
    let mut patch = open_scene();
    patch.slice_mut(s![20..28, 62..]).fill(1.6);
    planner
        .plan(PlannerInput::Depth(&depth_map(patch, 0.0)), 0.1)
        .unwrap();
    assert_eq!(planner.remembered_points(), 4);
    planner.reset();
    assert_eq!(planner.remembered_points(), 0);
}

#[test]
fn points_in_front_of_the_camera_project_through_the_pinhole() {
    let intrinsics = intrinsics();
    // 31.5 + 100 · 0.32 / 2 = 47.5 and 23.5 − 100 · 0.1 / 2 = 18.5.
    let [column, row] = intrinsics.project([0.32, -0.1, 2.0]).unwrap();
    assert!((column - 47.5).abs() < 1e-12 && (row - 18.5).abs() < 1e-12);
    assert_eq!(intrinsics.project([0.0, 0.0, -1.0]), None);
    assert_eq!(intrinsics.project([0.0, 0.0, 0.0]), None);
}

/// A planner with Z_F = 0.8 m (so patches at 0.9 m are remembered, never dodged) and a
/// 1 m/s cruise (a 1 m look-ahead) that has seen `patch`, then one open frame 0.1 s on:
/// the patch's points are 0.8 m ahead and out of view.
fn after_passing(patch: &Array2<f32>) -> Plan {
    let config = PlannerConfig {
        smoothing_time_s: 0.0,
        max_accel_mps2: 100.0,
        foreground_depth_m: 0.8,
        forward_speed_mps: 1.0,
        visual_odometry: false,
        ..unheld()
    };
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    let mut plan = |depth: &Array2<f32>| {
        let map = depth_map(depth.clone(), 0.0);
        planner.plan(PlannerInput::Depth(&map), 0.1).unwrap()
    };
    assert_eq!(plan(patch).target.right_mps, 0.0);
    plan(&open_scene())
}

#[test]
fn a_remembered_obstacle_inside_the_clearance_is_sidestepped_away_from() {
    let mut right_patch = open_scene();
    right_patch.slice_mut(s![20..28, 62..]).fill(0.9);
    // Column 63 at 0.9 m: x = 0.315 · 0.9 = 0.2835 m, inside the 0.3 m clearance, so the
    // vehicle moves left at (0.2835 − 0.3) / 0.5 s = 0.033 m/s with nothing in view.
    let plan = after_passing(&right_patch);
    assert!(close(plan.target.right_mps, -0.033, 1e-6), "{plan:?}");
    assert_eq!(plan.target.forward_mps, 1.0);
    // Inside the clearance on both sides (column 1: x = −0.305 · 0.9 = −0.2745 m) no
    // sidestep clears both: it stops, centring at ((0.3 − 0.2745) − (0.3 − 0.2835)) / 0.5 / 2.
    let mut both = right_patch;
    both.slice_mut(s![20..28, ..2]).fill(0.9);
    let plan = after_passing(&both);
    assert_eq!(plan.target.forward_mps, 0.0, "{plan:?}");
    assert!(close(plan.target.right_mps, 0.009, 1e-6), "{plan:?}");
}

#[test]
fn an_obstacle_leaving_the_view_slowly_is_remembered_until_it_is_passed() {
    use super::odometry::tests::{frame, intrinsics};
    // A pole of radius 0.15 m, 0.45 m right of the track and 1.8 m ahead, in the default
    // camera. Its inner face (0.3 m right) leaves the ±11° view 1.55 m ahead, beyond Z_F,
    // so it is never dodged. It then crosses the image at 988 · 0.3 · 0.025 / 1.55² ≈ 3 px
    // a frame: less than the 3.5 px margin beyond the memory's last sampled column (380 of
    // 384), which it must cross on its way out.
    let config = PlannerConfig {
        smoothing_time_s: 0.0,
        max_accel_mps2: 100.0,
        side_clearance_m: 0.4,
        visual_odometry: false,
        ..unheld()
    };
    let mut planner = Planner::new(config, intrinsics()).unwrap();
    let dt_s = 0.05;
    // The vehicle flies each command exactly but a frame late, as the simulator's loop
    // does, which is how the memory moves; 68 frames fly the first 66 commands.
    let (mut right_m, mut forward_m) = (0.0, 0.0);
    let (mut flown, mut landing) = ([0.0; 2], [0.0; 2]);
    for _ in 0..68 {
        right_m += flown[0] * dt_s;
        forward_m += flown[1] * dt_s;
        let map = frame(&[[0.45 - right_m, 1.8 - forward_m]]);
        let plan = planner
            .plan(PlannerInput::Depth(&map), dt_s as f32)
            .unwrap();
        let command = [plan.command.right_mps, plan.command.forward_mps].map(f64::from);
        (flown, landing) = (landing, command);
    }
    // From 1.3 m on (the face within the 0.5 m look-ahead, where nothing is in view) the
    // remembered face, 0.3 m right, moves the vehicle away from it at (gap − 0.4) / 0.5 s:
    // over the last 0.7 s that closes 1 − e^(−1.4) of the 0.1 m, 7.5 cm.
    assert!((1.64..1.66).contains(&forward_m), "{forward_m}");
    assert!((-0.085..-0.065).contains(&right_m), "{right_m}");
}

/// For the braked tests: commands land unsmoothed, sideways at most 0.01 m/s, and the
/// memory moves by them, so the side a braked vehicle chooses is the lateral target's sign.
fn braked_dodge_config() -> PlannerConfig {
    PlannerConfig {
        smoothing_time_s: 0.0,
        max_accel_mps2: 100.0,
        max_lateral_mps: 0.01,
        visual_odometry: false,
        ..unheld()
    }
}

#[test]
fn braked_before_a_wide_face_the_planner_sidesteps_past_its_remembered_flanks() {
    // A face 0.6 m ahead across the view but for the left 8 columns (open to 3 m) slows
    // the vehicle to the blocked cruise of 0.125 m/s and dodges it left, at a lateral limit
    // of 0.01 m/s; the memory keeps the face's points out to 0.19 m each side. 2.4 s later
    // the face is 0.3 m ahead, nearer than the 0.4 m brake distance. The remembered flanks
    // beyond the ±0.32 · 0.3 = 0.096 m view lie inside the 0.3 m clearance on both sides,
    // but 0.3 m ahead: braked, the vehicle cannot come beside them, so they must not pin
    // it between them. It stops and keeps dodging toward the opening.
    let mut planner = Planner::new(braked_dodge_config(), intrinsics()).unwrap();
    let face = |depth_m: f32| {
        let mut face = Array2::from_elem((48, 64), depth_m);
        face.slice_mut(s![.., ..8]).fill(3.0);
        depth_map(face, 0.0)
    };
    let approach = planner.plan(PlannerInput::Depth(&face(0.6)), 0.05).unwrap();
    assert!(
        close(approach.command.forward_mps, 0.125, 1e-6),
        "{approach:?}"
    );
    assert!(
        close(approach.command.right_mps, -0.01, 1e-6),
        "{approach:?}"
    );
    let braked = planner.plan(PlannerInput::Depth(&face(0.3)), 2.4).unwrap();
    assert_eq!(braked.target.forward_mps, 0.0, "{braked:?}");
    assert!(close(braked.target.right_mps, -0.01, 1e-6), "{braked:?}");
}

#[test]
fn braked_beside_a_remembered_trunk_the_planner_does_not_sidestep_into_it() {
    // A trunk's flank in the right 8 columns at 0.8 m (x = 0.196–0.26 m) is remembered while
    // the vehicle cruises past at 0.5 m/s. 1.5 s later (the first 50 ms of it still at the
    // hover that the cruise command replaced) the flank is 0.075 m ahead, beside the
    // vehicle, and a face 0.3 m ahead, open on the right, brakes it and pushes it right.
    // Braked, the flank is still inside the body's 0.15 m sweep ahead and inside the 0.3 m
    // clearance, so the next frame must move the vehicle away from it (left, at the
    // 0.01 m/s limit), not toward the opening and into the trunk.
    let mut planner = Planner::new(braked_dodge_config(), intrinsics()).unwrap();
    let mut flank = open_scene();
    flank.slice_mut(s![.., 56..]).fill(0.8);
    let cruise = planner
        .plan(PlannerInput::Depth(&depth_map(flank, 0.0)), 0.05)
        .unwrap();
    assert!(close(cruise.command.forward_mps, 0.5, 1e-6), "{cruise:?}");
    let mut face = Array2::from_elem((48, 64), 0.3);
    face.slice_mut(s![.., 56..]).fill(3.0);
    let face = depth_map(face, 0.0);
    let braking = planner.plan(PlannerInput::Depth(&face), 1.5).unwrap();
    assert_eq!(braking.target.forward_mps, 0.0, "{braking:?}");
    let braked = planner.plan(PlannerInput::Depth(&face), 0.05).unwrap();
    assert_eq!(braked.target.forward_mps, 0.0, "{braked:?}");
    assert!(close(braked.target.right_mps, -0.01, 1e-6), "{braked:?}");
}

#[test]
fn turning_right_moves_what_was_ahead_to_the_left() {
    let [x, y, z] = RightTurn::by(std::f64::consts::FRAC_PI_2).apply([0.0, 0.25, 1.0]);
    assert!((x + 1.0).abs() < 1e-12 && y == 0.25 && z.abs() < 1e-12);
    // 30°: x' = cos 30° − 2 sin 30°, z' = sin 30° + 2 cos 30°.
    let [x, _, z] = RightTurn::by(30.0_f64.to_radians()).apply([1.0, 0.0, 2.0]);
    assert!((x - (0.75_f64.sqrt() - 1.0)).abs() < 1e-12, "{x}");
    assert!((z - (0.5 + 3.0_f64.sqrt())).abs() < 1e-12, "{z}");
}
