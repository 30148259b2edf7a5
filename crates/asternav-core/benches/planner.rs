//! Planner speed per frame at the default 384 × 288 camera against the baseline with the
//! obstacle memory and the visual odometry off: the memory on (the default 3 s), then the
//! odometry too (the default), on the same sequence: a pole on the left at 1 m and clutter
//! at 1.5–2 m over the right third, flown at cruise, so the memory holds the points leaving
//! the view and the odometry has edges to align; last, the same turning toward its dodges
//! (`yaw_gain_per_s` 0.7), so the memory and the odometry turn too; and the default without
//! its sidesteps held to the view (`lateral_within_view` off), the hold's cost, and without
//! wide faces (`wide_face_depth_m` at Z_F), the cost of the pass that finds them. Run with
//! `cargo bench -p asternav-core --bench planner`.

#![allow(clippy::expect_used)]

use std::hint::black_box;

use asternav_core::depth::DepthMap;
use asternav_core::optics::Camera;
use asternav_core::planner::{Intrinsics, Planner, PlannerConfig, PlannerInput};
use criterion::{Criterion, criterion_group, criterion_main};
use ndarray::{Array2, s};

/// Frames of the sequence the planner cycles through.
const FRAMES: usize = 20;

fn frames(intrinsics: &Intrinsics) -> Vec<DepthMap> {
    let (height, width) = (intrinsics.height_px, intrinsics.width_px);
    (0..FRAMES)
        .map(|i| {
            let mut depth_m = Array2::from_elem((height, width), 2.5_f32);
            let shift = i * width / (3 * FRAMES);
            depth_m
                .slice_mut(s![.., width / 2 - shift..width / 2 - shift + 24])
                .fill(1.0);
            for (column, mut band) in depth_m
                .slice_mut(s![height / 3..2 * height / 3, 2 * width / 3..])
                .columns_mut()
                .into_iter()
                .enumerate()
            {
                band.fill(1.5 + 0.5 * ((column + shift) % 16) as f32 / 16.0);
            }
            let sigma_m = Array2::from_elem((height, width), 0.05_f32);
            DepthMap { depth_m, sigma_m }
        })
        .collect()
}

fn planner_per_frame(c: &mut Criterion) {
    let intrinsics = Intrinsics::from_camera(&Camera::default());
    let frames = frames(&intrinsics);
    let mut group = c.benchmark_group("planner_384x288");
    let defaults = PlannerConfig::default();
    let (z_f_m, wide_m) = (defaults.foreground_depth_m, defaults.wide_face_depth_m);
    for (name, memory_s, visual_odometry, lateral_within_view, yaw_gain_per_s, wide_face_depth_m) in [
        ("memory_off_baseline", 0.0, false, true, 0.0, wide_m),
        ("memory_3s", 3.0, false, true, 0.0, wide_m),
        ("memory_3s_odometry", 3.0, true, true, 0.0, wide_m),
        ("memory_3s_odometry_turning", 3.0, true, true, 0.7, wide_m),
        ("memory_3s_odometry_unheld", 3.0, true, false, 0.0, wide_m),
        ("memory_3s_odometry_faces_off", 3.0, true, true, 0.0, z_f_m),
    ] {
        let config = PlannerConfig {
            memory_s,
            visual_odometry,
            lateral_within_view,
            yaw_gain_per_s,
            wide_face_depth_m,
            ..defaults.clone()
        };
        let mut planner = Planner::new(config, intrinsics).expect("default planner");
        let mut next = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                let plan = planner
                    .plan(PlannerInput::Depth(&frames[next % FRAMES]), 0.05)
                    .expect("plan");
                next += 1;
                black_box(plan)
            });
        });
    }
    group.finish();
}

criterion_group!(benches, planner_per_frame);
criterion_main!(benches);
