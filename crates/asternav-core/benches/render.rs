//! Renderer speed: one frame of each preset scene from its start pose (noise on, PSF cache
//! warm), and, as the baseline, the bank's render of one wall depth, both at the default
//! 384 × 288 coded camera. Run with `cargo bench -p asternav-core --bench render`.

#![allow(clippy::expect_used)]

use std::hint::black_box;

use asternav_core::bank::{BankSpec, PsfBank};
use asternav_core::sim::{
    Material, Obstacle, PRESET_NAMES, Pose, RenderOptions, Renderer, Scene, Texture, Volume, preset,
};
use criterion::{Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The bank's wall depth the baseline and the wall render share.
const WALL_Z_M: f64 = 1.5;

/// A white wall `WALL_Z_M` ahead of the camera, covering the projector's field: the
/// bank's scene.
fn wall_scene() -> (Scene, Pose) {
    let pose = Pose {
        position_m: [1.0, 0.0, 2.0],
        yaw_rad: 0.0,
    };
    let scene = Scene {
        name: "wall".into(),
        volume: Volume {
            min_m: [0.0, -4.0, 0.0],
            max_m: [4.0, 4.0, 5.0],
        },
        start: pose,
        goal_x_m: 1.5,
        ambient_lux: 0.0,
        obstacles: vec![Obstacle::Box {
            center_m: [1.0 + WALL_Z_M + 0.1, 0.0, 2.5],
            size_m: [0.2, 7.0, 4.8],
            yaw_rad: 0.0,
            material: Material {
                albedo: 1.0,
                texture: Texture::Matte,
            },
        }],
    };
    (scene, pose)
}

fn render(c: &mut Criterion) {
    let spec = BankSpec::default();
    let mut group = c.benchmark_group("render");
    let (wall, wall_pose) = wall_scene();
    let scenes = PRESET_NAMES
        .iter()
        .map(|&name| {
            let scene = preset(name, 0).expect("preset");
            let start = scene.start;
            (name.to_owned(), scene, start)
        })
        .chain(std::iter::once(("wall".to_owned(), wall, wall_pose)));
    for (name, scene, pose) in scenes {
        let mut renderer = Renderer::new(&spec, RenderOptions::default()).expect("renderer");
        let mut frame = renderer.new_frame();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        renderer
            .render(&scene, &pose, &mut rng, &mut frame)
            .expect("warms the cache");
        group.bench_function(name, |b| {
            b.iter(|| {
                renderer
                    .render(black_box(&scene), &pose, &mut rng, &mut frame)
                    .expect("renders");
            });
        });
    }
    // A first frame: a new renderer, every PSF and kernel computed.
    let cold_scene = preset("forest2", 0).expect("preset");
    group.sample_size(10);
    group.bench_function("forest2 first frame (new renderer, cold cache)", |b| {
        b.iter(|| {
            let mut renderer = Renderer::new(&spec, RenderOptions::default()).expect("renderer");
            let mut frame = renderer.new_frame();
            renderer
                .render(
                    &cold_scene,
                    &cold_scene.start,
                    &mut ChaCha8Rng::seed_from_u64(0),
                    &mut frame,
                )
                .expect("renders");
            frame
        });
    });
    let one_wall = BankSpec {
        depths_m: vec![WALL_Z_M],
        ..BankSpec::default()
    };
    group.bench_function("bank wall (PsfBank::simulate, one depth)", |b| {
        b.iter(|| PsfBank::simulate(black_box(&one_wall)).expect("bank"));
    });
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
