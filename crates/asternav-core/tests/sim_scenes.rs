//! Scenes, traversability and presets of the closed-loop simulator (issue 7, part 1),
//! against hand-computed values.

#![allow(clippy::expect_used)]

use asternav_core::sim::{
    self, Material, Obstacle, PRESET_NAMES, Pose, Scene, SceneError, Texture, TraversabilityParams,
    Volume, preset, preset_at_traversability, traversability,
};
use nalgebra::Vector3;

const SQRT2: f64 = std::f64::consts::SQRT_2;

/// An empty 3 × 3 m room, 2 m high, the drone at its centre at 1 m.
fn room_3x3() -> Scene {
    Scene {
        name: "room".into(),
        volume: Volume {
            min_m: [0.0, 0.0, 0.0],
            max_m: [3.0, 3.0, 2.0],
        },
        start: Pose {
            position_m: [0.2, 1.5, 1.0],
            yaw_rad: 0.0,
        },
        goal_x_m: 2.8,
        ambient_lux: 0.001,
        obstacles: Vec::new(),
    }
}

fn t_of(scene: &Scene) -> f64 {
    traversability(scene, &TraversabilityParams::default())
        .expect("measurable")
        .value
}

/// Free ray lengths summed over the 9 grid points and 8 rays, divided by 72 · 0.21 m.
fn t_from_sum(sum_m: f64) -> f64 {
    sum_m / 72.0 / 0.21
}

#[test]
fn empty_room_matches_the_hand_sum() {
    // Corners and edge midpoints each see 6 m along the axes and 4√2 m along the
    // diagonals; the centre sees 6 + 6√2 m. Total 54 + 38√2 m.
    let t = t_of(&room_3x3());
    assert!(
        (t - t_from_sum(54.0 + 38.0 * SQRT2)).abs() < 1e-9,
        "T = {t}"
    );
    assert!((t - 7.1257).abs() < 1e-4);
}

#[test]
fn a_pole_in_the_middle_blocks_and_occupies() {
    let mut scene = room_3x3();
    scene.obstacles.push(Obstacle::Pole {
        base_m: [1.5, 1.5],
        height_m: 2.0,
        diameter_m: 0.043,
        material: Material::MATTE_BLACK,
    });
    scene.start.position_m = [0.2, 0.5, 1.0];
    let r = 0.0215;
    // The centre point is inside the pole (0). A corner's diagonal towards the centre
    // stops at √2 − r instead of 2.5√2; an edge's axis ray towards it at 1 − r instead
    // of 2.5. No other ray passes within r of the axis.
    let sum = 4.0 * (6.0 + 2.5 * SQRT2 - r) + 4.0 * (4.5 + 4.0 * SQRT2 - r);
    let m = traversability(&scene, &TraversabilityParams::default()).expect("measurable");
    assert_eq!((m.points, m.occupied_points), (9, 1));
    assert!((m.value - t_from_sum(sum)).abs() < 1e-9, "T = {}", m.value);
}

#[test]
fn a_wall_splitting_the_room() {
    let mut scene = room_3x3();
    // 10 cm thick, x from 0.95 to 1.05, across the whole room.
    scene.obstacles.push(Obstacle::Box {
        center_m: [1.0, 1.5, 1.0],
        size_m: [0.1, 3.0, 2.0],
        yaw_rad: 0.0,
        material: Material::MATTE_BLACK,
    });
    // Column x = 0.5: +x rays stop at 0.45 (diagonals 0.45√2): 3 · (3.95 + 1.9√2).
    // Column x = 1.5: −x rays at 0.45: (4.95 + 2.9√2) + (4.95 + 3.9√2) + (4.95 + 2.9√2).
    // Column x = 2.5: −x rays at 1.45: (4.95 + 2.95√2) + (4.95 + 3.9√2) + (4.95 + 2.95√2).
    let sum = 41.55 + 25.2 * SQRT2;
    assert!((t_of(&scene) - t_from_sum(sum)).abs() < 1e-9);
}

#[test]
fn a_point_inside_an_obstacle_counts_zero() {
    let mut scene = room_3x3();
    scene.volume.max_m = [1.0, 1.0, 2.0];
    scene.start.position_m = [0.15, 0.15, 1.0];
    scene.goal_x_m = 0.9;
    // One grid point at (0.5, 0.5): 4 · 0.5 + 4 · 0.5√2 metres of free rays.
    assert!((t_of(&scene) - (2.0 + 2.0 * SQRT2) / 8.0 / 0.21).abs() < 1e-9);
    scene.obstacles.push(Obstacle::Box {
        center_m: [0.5, 0.5, 1.0],
        size_m: [0.2, 0.2, 0.2],
        yaw_rad: 0.3,
        material: Material::MATTE_BLACK,
    });
    let m = traversability(&scene, &TraversabilityParams::default()).expect("measurable");
    assert_eq!((m.points, m.occupied_points, m.value), (1, 1, 0.0));
}

#[test]
fn traversability_rejects_bad_parameters() {
    let scene = room_3x3();
    let bad = TraversabilityParams {
        grid_spacing_m: 0.0,
        ..TraversabilityParams::default()
    };
    let err = traversability(&scene, &bad).expect_err("zero spacing");
    assert!(err.to_string().contains("grid_spacing_m"), "{err}");
    let above = TraversabilityParams {
        height_m: Some(5.0),
        ..TraversabilityParams::default()
    };
    let err = traversability(&scene, &above).expect_err("above the ceiling");
    assert!(err.to_string().contains("height_m"), "{err}");
}

#[test]
fn rays_hit_each_primitive_where_expected() {
    let mut scene = room_3x3();
    scene.volume.max_m = [10.0, 10.0, 4.0];
    let textured = Material {
        albedo: 0.5,
        texture: Texture::Textured {
            contrast: 0.2,
            scale_m: 0.1,
        },
    };
    scene.obstacles = vec![
        // A 1 m cube at (5, 5) turned 45°: its corner points at the −x side, √2/2 from
        // the centre.
        Obstacle::Box {
            center_m: [5.0, 5.0, 1.0],
            size_m: [1.0, 1.0, 1.0],
            yaw_rad: std::f64::consts::FRAC_PI_4,
            material: textured,
        },
        Obstacle::Pole {
            base_m: [2.0, 8.0],
            height_m: 1.56,
            diameter_m: 0.043,
            material: Material::MATTE_BLACK,
        },
        Obstacle::Rope {
            start_m: [8.0, 0.0, 1.0],
            end_m: [8.0, 10.0, 1.0],
            diameter_m: 0.00635,
            material: Material::MATTE_BLACK,
        },
    ];
    let o = Vector3::new(1.0, 5.0, 1.0);
    let hit = scene
        .intersect(&o, &Vector3::new(2.0, 0.0, 0.0))
        .expect("box");
    assert_eq!(hit.obstacle, 0);
    assert!((hit.distance_m - (4.0 - SQRT2 / 2.0)).abs() < 1e-9);
    // At a corner the slab method reports one of the two faces: normal at ±45° from −x.
    assert!((hit.normal.x + SQRT2 / 2.0).abs() < 1e-9);
    assert!((0.4..=0.6).contains(&hit.albedo));

    // The pole, side on, and its top cap from above.
    let hit = scene
        .intersect(&Vector3::new(0.0, 8.0, 1.0), &Vector3::x())
        .expect("pole side");
    assert!((hit.distance_m - (2.0 - 0.0215)).abs() < 1e-9);
    assert!((hit.normal - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9);
    let hit = scene
        .intersect(&Vector3::new(2.0, 8.0, 3.0), &-Vector3::z())
        .expect("pole top");
    assert!((hit.distance_m - (3.0 - 1.56)).abs() < 1e-9);
    assert_eq!((hit.normal, hit.albedo), (Vector3::z(), 0.04));
    assert!(
        scene
            .intersect(&Vector3::new(0.0, 8.0, 1.6), &Vector3::x())
            .is_none(),
        "passes over the pole"
    );

    // The rope: a ray along x at its height hits 3.175 mm short of its axis; 5 mm higher
    // it passes. A ray along the rope's axis meets its end cap.
    let hit = scene
        .intersect(&Vector3::new(7.0, 2.0, 1.0), &Vector3::x())
        .expect("rope");
    assert!((hit.distance_m - (1.0 - 0.003_175)).abs() < 1e-9);
    assert!(
        scene
            .intersect(&Vector3::new(7.0, 2.0, 1.005), &Vector3::x())
            .is_none()
    );
    let hit = scene
        .intersect(&Vector3::new(8.0, -0.5, 1.0), &Vector3::y())
        .expect("rope end");
    assert!((hit.distance_m - 0.5).abs() < 1e-9);
    assert_eq!(hit.normal, -Vector3::y());

    // Starting inside the box: distance 0.
    let inside = scene
        .intersect(&Vector3::new(5.0, 5.0, 1.0), &Vector3::x())
        .expect("inside");
    assert_eq!(inside.distance_m, 0.0);
    assert!(scene.intersect(&o, &Vector3::zeros()).is_none());
}

#[test]
fn distances_and_collisions_for_the_drone() {
    let mut scene = room_3x3();
    scene.obstacles.push(Obstacle::Pole {
        base_m: [1.5, 1.5],
        height_m: 1.56,
        diameter_m: 0.043,
        material: Material::MATTE_BLACK,
    });
    let beside = Vector3::new(1.5 + 0.0215 + 0.2, 1.5, 1.0);
    assert!((scene.distance_to_nearest(&beside) - 0.2).abs() < 1e-12);
    assert!(!scene.collides(&beside, sim::DRONE_RADIUS_M));
    let grazing = Vector3::new(1.5 + 0.0215 + 0.1, 1.5, 1.0);
    assert!(scene.collides(&grazing, sim::DRONE_RADIUS_M));
    // Above the pole's top the clearance is vertical.
    let above = Vector3::new(1.5, 1.5, 1.56 + 0.12);
    assert!((scene.distance_to_nearest(&above) - 0.12).abs() < 1e-12);
    assert!(!scene.collides(&above, sim::DRONE_RADIUS_M));
    assert!(room_3x3().distance_to_nearest(&beside).is_infinite());
}

fn assert_invalid(json: &str, needle: &str) {
    let err = Scene::from_json(json).expect_err(needle);
    let message = err.to_string();
    assert!(message.contains(needle), "{needle:?} not in {message:?}");
}

#[test]
fn bad_documents_name_the_field() {
    let good = room_3x3().to_json();
    assert_eq!(Scene::from_json(&good).expect("valid"), room_3x3());
    assert_invalid(
        &good.replace("\"ambient_lux\"", "\"ambient_luxx\""),
        "ambient_luxx",
    );
    assert_invalid(&good.replace("\"goal_x_m\": 2.8,", ""), "goal_x_m");
    assert_invalid(
        &good.replace("\"ambient_lux\": 0.001", "\"ambient_lux\": -1.0"),
        "ambient_lux",
    );
    assert_invalid(
        &good.replace("\"goal_x_m\": 2.8", "\"goal_x_m\": 0.1"),
        "goal_x_m",
    );

    let mut scene = room_3x3();
    scene.obstacles.push(Obstacle::Box {
        center_m: [2.0, 1.5, 0.5],
        size_m: [0.5, 0.5, 1.0],
        yaw_rad: 0.0,
        material: Material::MATTE_BLACK,
    });
    let good = scene.to_json();
    assert!(Scene::from_json(&good).is_ok());
    assert_invalid(
        &good.replace(
            "0.5,\n        0.5,\n        1.0",
            "0.5,\n        -0.5,\n        1.0",
        ),
        "obstacles[0].size_m[1]",
    );
    assert_invalid(
        &good.replace(
            "\"yaw_rad\": 0.0,\n      \"material\"",
            "\"yaw_rad\": 0.0,\n      \"colour\": 1,\n      \"material\"",
        ),
        "colour",
    );
    assert_invalid(
        &good.replace("\"albedo\": 0.04", "\"albedo\": 1.5"),
        "obstacles[0].material.albedo",
    );
    assert_invalid(
        &good.replace("\"kind\": \"box\"", "\"kind\": \"cone\""),
        "cone",
    );
    // Outside the volume: centre moved to x = 2.9, so the box reaches x = 3.15 > 3.
    assert_invalid(
        &good.replace(
            "2.0,\n        1.5,\n        0.5",
            "2.9,\n        1.5,\n        0.5",
        ),
        "obstacles[0]: extends outside the volume",
    );
    // The start inside the box.
    assert_invalid(
        &good.replace("0.2,\n      1.5,\n      1.0", "2.0,\n      1.5,\n      0.5"),
        "start.position_m",
    );
}

#[test]
fn files_round_trip_and_load_errors_name_the_file() {
    let dir = tempfile::tempdir().expect("temp dir");
    let scene = preset("dark-objects", 7).expect("preset");
    let path = dir.path().join("dark.json");
    scene.save(&path).expect("save");
    assert_eq!(Scene::load(&path).expect("load"), scene);

    let missing = dir.path().join("missing.json");
    let err = Scene::load(&missing).expect_err("no file");
    assert!(matches!(err, SceneError::Io { .. }));
    assert!(err.to_string().contains("missing.json"));

    let broken = dir.path().join("broken.json");
    std::fs::write(
        &broken,
        scene
            .to_json()
            .replace("\"diameter_m\": 0.00635", "\"diameter_m\": 0.0"),
    )
    .expect("write");
    let message = Scene::load(&broken).expect_err("zero rope").to_string();
    assert!(
        message.contains("broken.json") && message.contains("obstacles[0].diameter_m"),
        "{message}"
    );
}

#[test]
fn presets_hit_the_papers_traversability() {
    let targets = [18.30, 8.20, 4.80, 3.50];
    for (name, target) in PRESET_NAMES.iter().zip(targets) {
        for seed in [0, 1, 2] {
            let started = std::time::Instant::now();
            let scene = preset(name, seed).expect("preset");
            let t = t_of(&scene);
            eprintln!(
                "{name} seed {seed}: T = {t:.3} with {} obstacles in {:.2?}",
                scene.obstacles.len(),
                started.elapsed()
            );
            assert!(
                (t - target).abs() <= 0.03 * target,
                "{name} seed {seed}: T = {t}"
            );
            scene.validate().expect("valid");
            assert!(!scene.collides(&Vector3::from(scene.start.position_m), sim::DRONE_RADIUS_M));
        }
    }
}

#[test]
fn with_avoidbench_default_drone_the_empty_hall_measures_below_the_papers_boxes() {
    // 11 × 4 points, across at 0.75–3.75 m. Each sees 11 m along the hall and 4.5 m across
    // on its axis rays; the diagonals add 346√2 m over all 44 points. So the mean free ray
    // is (44 · 15.5 + 346√2) / 352 = 3.3276 m.
    let hall = Scene {
        obstacles: Vec::new(),
        ..preset("boxes", 0).expect("preset")
    };
    let mean_ray_m = (44.0 * 15.5 + 346.0 * SQRT2) / 352.0;
    let robot_t = t_of(&hall);
    assert!((robot_t - mean_ray_m / 0.21).abs() < 1e-9, "T = {robot_t}");
    let avoidbench_drone = TraversabilityParams {
        drone_size_m: 0.5 * SQRT2,
        ..TraversabilityParams::default()
    };
    let avoidbench_t = traversability(&hall, &avoidbench_drone)
        .expect("measurable")
        .value;
    assert!((avoidbench_t - 4.706).abs() < 1e-3, "T = {avoidbench_t}");
    // Obstacles only shorten rays and zero the points they cover, so with that drone no
    // layout of boxes in the hall could measure the paper's 4.80.
    assert!(avoidbench_t < 4.80);
}

#[test]
fn a_preset_tuned_to_another_traversability_hits_it_by_thinning_the_same_layout() {
    let paper = preset("forest2", 0).expect("preset");
    for target in [12.0, 16.0] {
        let scene = preset_at_traversability("forest2", 0, target).expect("tuned");
        let t = t_of(&scene);
        assert!((t - target).abs() <= 0.03 * target, "T {target}: {t}");
        assert_eq!(scene.name, format!("forest2@T{target}"));
        assert!(scene.obstacles.len() < paper.obstacles.len());
        // Seed 0's first stream serves all three targets: the sparser forests are the
        // paper's with its last trunks left out.
        assert_eq!(
            scene.obstacles,
            paper.obstacles[..scene.obstacles.len()],
            "T {target}"
        );
    }
    let empty_t = t_of(&Scene {
        obstacles: Vec::new(),
        ..paper.clone()
    });
    let message = preset_at_traversability("forest2", 0, 40.0)
        .expect_err("above the empty course")
        .to_string();
    assert!(
        message.contains(&format!("{empty_t:.2}")) && message.contains("40"),
        "{message}"
    );
    for bad in [0.0, -3.0, f64::NAN] {
        let message = preset_at_traversability("forest1", 0, bad)
            .expect_err("bad target")
            .to_string();
        assert!(message.contains("traversability"), "{message}");
    }
}

#[test]
fn presets_are_deterministic_per_seed() {
    for name in PRESET_NAMES {
        let a = preset(name, 11).expect("preset").to_json();
        assert_eq!(a, preset(name, 11).expect("preset").to_json(), "{name}");
        assert_ne!(a, preset(name, 12).expect("preset").to_json(), "{name}");
    }
    let err = preset("forest3", 0).expect_err("unknown");
    assert!(err.to_string().contains("forest3") && err.to_string().contains("dark-objects"));
}
