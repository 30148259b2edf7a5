//! Property tests of the planner (proptest): for any valid configuration and intrinsics and
//! any depth map or mask, NaN, infinite, zero and negative regions included, every command
//! is finite and within the configured limits; and foreground on one side of the image only
//! is never dodged toward.

use ndarray::{Array2, s};
use proptest::prelude::*;

use super::*;

/// Floats in `[low, high]`, the ends themselves included often.
fn closed(low: f64, high: f64) -> impl Strategy<Value = f64> {
    prop_oneof![1 => Just(low), 1 => Just(high), 6 => low..=high]
}

/// Floats in `(low, high]`.
fn open_closed(low: f64, high: f64) -> impl Strategy<Value = f64> {
    prop_oneof![1 => Just(high), 6 => (low..=high).prop_filter("open at the low end", move |v| *v > low)]
}

prop_compose! {
    /// Any configuration `PlannerConfig::validate` accepts.
    fn configs()(
        forward_speed_mps in open_closed(0.0, 10.0),
        foreground_depth_m in open_closed(0.0, 20.0),
        wide_face_share in closed(0.0, 1.0),
        wide_face_width_m in open_closed(0.0, 20.0),
        wide_face_gap_m in closed(0.0, 20.0),
        caution_sigmas in closed(0.0, 10.0),
        min_range_share in open_closed(0.0, 1.0),
        repulsive_gain_m2 in closed(0.0, 1e4),
        free_space_gain in closed(0.0, 1e3),
        max_lateral_mps in open_closed(0.0, 10.0),
        max_vertical_mps in open_closed(0.0, 10.0),
        max_accel_mps2 in open_closed(0.0, 100.0),
        smoothing_time_s in closed(0.0, 10.0),
        min_foreground_fraction in prop_oneof![Just(0.0), 0.0..0.2],
        central_window_fraction in open_closed(0.0, 1.0),
        blocked_speed_fraction in closed(0.0, 1.0),
        brake_share in open_closed(0.0, 1.0),
        memory_s in prop_oneof![Just(0.0), closed(0.0, 30.0)],
        memory_range_m in open_closed(0.0, 20.0),
        side_clearance_m in closed(0.0, 5.0),
        visual_odometry in any::<bool>(),
        odometry_range_m in open_closed(0.0, 20.0),
        lateral_within_view in any::<bool>(),
        yaw_gain_per_s in prop_oneof![Just(0.0), closed(0.0, 20.0)],
        max_yaw_rate_radps in open_closed(0.0, 10.0),
    ) -> PlannerConfig {
        PlannerConfig {
            forward_speed_mps,
            foreground_depth_m,
            wide_face_depth_m: foreground_depth_m + wide_face_share * (20.0 - foreground_depth_m),
            wide_face_width_m,
            wide_face_gap_m,
            caution_sigmas,
            min_range_m: (min_range_share * foreground_depth_m).max(f64::MIN_POSITIVE),
            repulsive_gain_m2,
            free_space_gain,
            max_lateral_mps,
            max_vertical_mps,
            max_accel_mps2,
            smoothing_time_s,
            min_foreground_fraction,
            central_window_fraction,
            blocked_speed_fraction,
            brake_distance_m: (brake_share * foreground_depth_m).max(f64::MIN_POSITIVE),
            memory_s,
            memory_range_m,
            side_clearance_m,
            visual_odometry,
            odometry_range_m,
            lateral_within_view,
            yaw_gain_per_s,
            max_yaw_rate_radps,
        }
    }
}

prop_compose! {
    /// Small frames (the free-space search is exact up to 96 columns), any focal lengths,
    /// principal points anywhere near the image, off-centre ones included.
    fn intrinsics()(
        width_px in 1_usize..40,
        height_px in 1_usize..30,
        fx_px in 1.0..500.0_f64,
        fy_px in 1.0..500.0_f64,
        cx_share in -0.5..1.5_f64,
        cy_share in -0.5..1.5_f64,
    ) -> Intrinsics {
        Intrinsics {
            fx_px,
            fy_px,
            cx_px: cx_share * width_px as f64,
            cy_px: cy_share * height_px as f64,
            width_px,
            height_px,
        }
    }
}

/// Depths and sigmas as perception delivers them, broken values included.
fn values() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => 0.01..25.0_f32,
        1 => Just(0.0_f32),
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => -5.0..0.0_f32,
        1 => Just(f32::MIN_POSITIVE),
        1 => Just(f32::MAX),
    ]
}

/// A rectangle `(row, column, rows, columns)` of a frame and the value that fills it.
type Region = (usize, usize, usize, usize, f32);

fn regions() -> impl Strategy<Value = Vec<Region>> {
    prop::collection::vec(
        (0_usize..40, 0_usize..40, 1_usize..40, 1_usize..40, values()),
        0..4,
    )
}

/// `base` (row-major, repeated over the frame) with each region filled with its value.
fn plane(height: usize, width: usize, base: &[f32], regions: &[Region]) -> Array2<f32> {
    let mut plane = Array2::from_shape_fn((height, width), |(row, column)| {
        base[(row * width + column) % base.len()]
    });
    for &(row, column, rows, columns, value) in regions {
        let (row, column) = (row.min(height), column.min(width));
        plane
            .slice_mut(s![
                row..(row + rows).min(height),
                column..(column + columns).min(width)
            ])
            .fill(value);
    }
    plane
}

/// Within `limit` up to the f32 rounding of the command.
fn within(value: f32, limit: f64) -> bool {
    f64::from(value).abs() <= limit * (1.0 + 1e-6)
}

/// Every promise about one command: finite, inside the speed limits.
fn check_limits(config: &PlannerConfig, command: VelocityCommand) -> Result<(), TestCaseError> {
    prop_assert!(command.is_finite(), "{command:?}");
    prop_assert!(
        within(command.right_mps, config.max_lateral_mps),
        "{command:?}"
    );
    prop_assert!(
        within(command.down_mps, config.max_vertical_mps),
        "{command:?}"
    );
    prop_assert!(
        within(command.yaw_rate_radps, config.max_yaw_rate_radps),
        "{command:?}"
    );
    prop_assert!(command.forward_mps >= 0.0, "{command:?}");
    prop_assert!(
        within(command.forward_mps, config.forward_speed_mps),
        "{command:?}"
    );
    Ok(())
}

/// The limits, the rate limit between successive commands, and sane telemetry.
fn check_plan(
    config: &PlannerConfig,
    plan: &Plan,
    previous: VelocityCommand,
    dt_s: f32,
) -> Result<(), TestCaseError> {
    check_limits(config, plan.command)?;
    check_limits(config, plan.target)?;
    let step = [
        plan.command.forward_mps - previous.forward_mps,
        plan.command.right_mps - previous.right_mps,
        plan.command.down_mps - previous.down_mps,
    ];
    let step_mps = step
        .iter()
        .map(|d| f64::from(*d).powi(2))
        .sum::<f64>()
        .sqrt();
    let max_step_mps = config.max_accel_mps2 * f64::from(dt_s);
    prop_assert!(
        step_mps <= max_step_mps * (1.0 + 1e-5) + 1e-6,
        "a step of {step_mps} m/s exceeds {max_step_mps}"
    );
    for fraction in [plan.foreground_fraction, plan.central_foreground_fraction] {
        prop_assert!((0.0..=1.0).contains(&fraction), "{plan:?}");
    }
    if let Some(nearest_m) = plan.nearest_foreground_m {
        prop_assert!(nearest_m.is_finite() && nearest_m > 0.0, "{plan:?}");
    }
    Ok(())
}

/// Which part of the image holds all the foreground.
#[derive(Debug, Clone, Copy)]
enum Side {
    Left,
    Right,
    Top,
    Bottom,
}

impl Side {
    /// Whether pixel (`row`, `column`) of a `height × width` frame is on this side of the
    /// centre (both sides even, so no pixel is on the centre line).
    fn contains(self, row: usize, column: usize, height: usize, width: usize) -> bool {
        match self {
            Self::Left => column < width / 2,
            Self::Right => column >= width / 2,
            Self::Top => row < height / 2,
            Self::Bottom => row >= height / 2,
        }
    }

    /// Whether `command` moves toward this side.
    fn is_toward(self, command: VelocityCommand) -> bool {
        match self {
            Self::Left => command.right_mps < 0.0,
            Self::Right => command.right_mps > 0.0,
            Self::Top => command.down_mps < 0.0,
            Self::Bottom => command.down_mps > 0.0,
        }
    }
}

/// A planner for the one-sided properties: a centred camera of `width × height` px and focal
/// length `focal_px`, with the obstacle memory, the visual odometry and the turning off: a
/// remembered obstacle inside the side clearance rightly sends the vehicle away from it, the
/// course hold rightly steers against a measured motion error, and a turned vehicle is
/// rightly pulled back toward its course, whatever the view holds (their own tests cover
/// all three). Returns the config it runs.
fn one_sided_planner(
    config: &PlannerConfig,
    width: usize,
    height: usize,
    focal_px: f64,
) -> (PlannerConfig, Planner) {
    let intrinsics = Intrinsics {
        fx_px: focal_px,
        fy_px: focal_px,
        cx_px: (width as f64 - 1.0) / 2.0,
        cy_px: (height as f64 - 1.0) / 2.0,
        width_px: width,
        height_px: height,
    };
    let config = PlannerConfig {
        memory_s: 0.0,
        visual_odometry: false,
        yaw_gain_per_s: 0.0,
        ..config.clone()
    };
    let planner = Planner::new(config.clone(), intrinsics).unwrap();
    (config, planner)
}

fn sides() -> impl Strategy<Value = Side> {
    prop_oneof![
        Just(Side::Left),
        Just(Side::Right),
        Just(Side::Top),
        Just(Side::Bottom)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn depth_commands_stay_finite_and_within_the_limits(
        config in configs(),
        intrinsics in intrinsics(),
        frames in prop::collection::vec(
            (
                prop::collection::vec(values(), 1..16),
                regions(),
                prop::collection::vec(values(), 1..16),
                regions(),
                prop_oneof![Just(1e-3_f32), 1e-3..1.0_f32, Just(30.0_f32)],
            ),
            1..5,
        ),
    ) {
        let mut planner = Planner::new(config.clone(), intrinsics).unwrap();
        let (height, width) = (intrinsics.height_px, intrinsics.width_px);
        let mut previous = VelocityCommand::HOLD;
        for (depth, depth_regions, sigma, sigma_regions, dt_s) in frames {
            let map = DepthMap {
                depth_m: plane(height, width, &depth, &depth_regions),
                sigma_m: plane(height, width, &sigma, &sigma_regions),
            };
            let plan = planner.plan(PlannerInput::Depth(&map), dt_s).unwrap();
            check_plan(&config, &plan, previous, dt_s)?;
            previous = plan.command;
        }
    }

    #[test]
    fn mask_commands_stay_finite_and_within_the_limits(
        config in configs(),
        intrinsics in intrinsics(),
        frames in prop::collection::vec(
            (prop::collection::vec(any::<bool>(), 1..16), regions(), 1e-3..1.0_f32),
            1..5,
        ),
    ) {
        let mut planner = Planner::new(config.clone(), intrinsics).unwrap();
        let (height, width) = (intrinsics.height_px, intrinsics.width_px);
        let mut previous = VelocityCommand::HOLD;
        for (mask, mask_regions, dt_s) in frames {
            let base: Vec<f32> = mask.iter().map(|&m| f32::from(u8::from(m))).collect();
            let mask = plane(height, width, &base, &mask_regions).mapv(|v| v > 0.5);
            let plan = planner.plan(PlannerInput::Foreground(mask.view()), dt_s).unwrap();
            check_plan(&config, &plan, previous, dt_s)?;
            previous = plan.command;
        }
    }

    /// Foreground confined to one half of a centred camera's view, anything but foreground
    /// (free or invalid pixels) beside it, and free space over the other half: neither the
    /// push nor the free-space steer may move toward that half, in any frame of a sequence
    /// (obstacle memory off: see `one_sided_planner`).
    #[test]
    fn foreground_on_one_side_only_is_never_dodged_toward(
        config in configs(),
        side in sides(),
        half_width in 2_usize..32,
        half_height in 2_usize..24,
        focal_px in 5.0..300.0_f64,
        frames in prop::collection::vec(
            (
                prop::collection::vec(values(), 1..16),
                regions(),
                prop::collection::vec(0.0..0.5_f32, 1..16),
                0.0..10.0_f32,
                1e-3..1.0_f32,
            ),
            1..4,
        ),
    ) {
        let (width, height) = (2 * half_width, 2 * half_height);
        let (config, mut planner) = one_sided_planner(&config, width, height, focal_px);
        for (depth, depth_regions, sigma, beyond_m, dt_s) in frames {
            let sigma_m = plane(height, width, &sigma, &[]);
            let mut depth_m = plane(height, width, &depth, &depth_regions);
            for ((row, column), depth_m) in depth_m.indexed_iter_mut() {
                // The free half: beyond Z_F, and any face's depth, even after the caution
                // margin.
                let free_m = config.wide_face_depth_m
                    + config.caution_sigmas * f64::from(sigma_m[[row, column]])
                    + f64::from(beyond_m);
                if !side.contains(row, column, height, width) {
                    *depth_m = free_m as f32 * 1.001;
                }
            }
            let map = DepthMap { depth_m, sigma_m };
            let plan = planner.plan(PlannerInput::Depth(&map), dt_s).unwrap();
            prop_assert!(!side.is_toward(plan.target), "{side:?}: target {:?}", plan.target);
            prop_assert!(!side.is_toward(plan.command), "{side:?}: command {:?}", plan.command);
        }
    }

    /// The same in foreground mode: a mask set on one half only.
    #[test]
    fn masked_foreground_on_one_side_only_is_never_dodged_toward(
        config in configs(),
        side in sides(),
        half_width in 2_usize..32,
        half_height in 2_usize..24,
        focal_px in 5.0..300.0_f64,
        frames in prop::collection::vec(
            (prop::collection::vec(any::<bool>(), 1..16), regions(), 1e-3..1.0_f32),
            1..4,
        ),
    ) {
        let (width, height) = (2 * half_width, 2 * half_height);
        let (_, mut planner) = one_sided_planner(&config, width, height, focal_px);
        for (mask, mask_regions, dt_s) in frames {
            let base: Vec<f32> = mask.iter().map(|&m| f32::from(u8::from(m))).collect();
            let mut mask = plane(height, width, &base, &mask_regions).mapv(|v| v > 0.5);
            for ((row, column), foreground) in mask.indexed_iter_mut() {
                *foreground &= side.contains(row, column, height, width);
            }
            let plan = planner.plan(PlannerInput::Foreground(mask.view()), dt_s).unwrap();
            prop_assert!(!side.is_toward(plan.target), "{side:?}: target {:?}", plan.target);
            prop_assert!(!side.is_toward(plan.command), "{side:?}: command {:?}", plan.command);
        }
    }
}
