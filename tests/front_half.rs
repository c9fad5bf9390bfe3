//! f32 engine vs the independent f64 reference, stage by stage (relative L2 ≤ 1e-5).
//!
//! Each stage is compared with its inputs taken from the engine's own previous outputs, so a
//! stage's error is measured alone; the reference never calls crn-core kernels.

use crn_core::config::{CRN_R18, CRN_R18_ONE_CAMERA, TINY};
use crn_core::geometry::GeometryRule;
use crn_core::pipeline::{FrameInputs, Stage, StageRange, TensorName as T};
use crn_harness::metrics::compare;
use crn_harness::reference as r;
use crn_harness::rng::Rng;
use crn_tests::{assert_close, f64s, Setup};

const TOL: f64 = 1e-5;

fn check_all_stages(s: &Setup) {
    let cfg = &s.cfg;
    let (out, diag) = s.run(&s.inputs(), StageRange::FRONT_HALF).expect("engine run");

    let cam = r::camera(cfg, &s.state_dict, &f64s(&s.scene.neck.data)).expect("reference camera");
    assert_close("camera.context", out.get(T::CameraContext), &cam.context, TOL);
    assert_close("camera.depth", out.get(T::CameraDepth), &cam.depth, TOL);

    let rad = r::radar(cfg, &s.state_dict, &s.scene.radar_points, &s.scene.calib).expect("reference radar");
    assert_close("radar.context", out.get(T::RadarContext), &rad.context, TOL);
    assert_close("radar.occupancy", out.get(T::RadarOccupancy), &rad.occupancy, TOL);
    for n in 0..cfg.cameras {
        let d = &diag.radar_per_camera[n];
        let c = &rad.counts;
        let got = [
            d.behind,
            d.beyond,
            d.outside_image,
            d.truncated,
            d.voxel_range,
            d.pillar_full,
            d.pillar_overflow,
            d.dummy,
            d.kept,
            d.pillars,
        ];
        let want = [
            c.behind[n],
            c.beyond[n],
            c.outside_image[n],
            c.truncated[n],
            c.voxel_range[n],
            c.pillar_full[n],
            c.pillar_overflow[n],
            c.dummy[n],
            c.kept[n],
            c.pillars[n],
        ];
        assert_eq!(got, want, "camera {n}: radar counters (behind, beyond, outside, truncated, voxel, full, overflow, dummy, kept, pillars)");
    }
    assert_eq!((diag.radar.nonfinite, diag.radar.sweep), (rad.counts.nonfinite, rad.counts.sweep));

    let geom = r::geometry(cfg, &s.scene.calib).expect("reference geometry");
    let frustum = r::rvt(
        cfg,
        &s.state_dict,
        &geom,
        &f64s(out.get(T::CameraContext)),
        &f64s(out.get(T::CameraDepth)),
        &f64s(out.get(T::RadarOccupancy)),
    )
    .expect("reference rvt");
    assert_close("rvt.frustum", out.get(T::RvtFrustum), &frustum, TOL);

    let bev = r::pool(cfg, &geom, &f64s(out.get(T::RvtFrustum)), &f64s(out.get(T::RadarContext)));
    assert_close("pool.bev", out.get(T::PoolBev), &bev, TOL);

    // The whole chain in the reference (no engine tensors in between), reported and bounded.
    let chain_frustum =
        r::rvt(cfg, &s.state_dict, &geom, &cam.context, &cam.depth, &rad.occupancy).expect("rvt");
    let chain_bev = r::pool(cfg, &geom, &chain_frustum, &rad.context);
    assert_close("pool.bev (reference chain)", out.get(T::PoolBev), &chain_bev, TOL);
}

#[test]
fn tiny_every_stage_matches_the_f64_reference() {
    for seed in [0, 1] {
        check_all_stages(&Setup::new(&TINY, seed));
    }
}

#[test]
fn crn_r18_full_size_single_camera_matches_the_f64_reference() {
    // Full CRN-R18 shapes per camera (256-ch neck, 16×44, D = 70, 140×88 radar canvas,
    // 128×128 BEV); one camera (FRONT_LEFT) keeps the f64 reference within seconds.
    check_all_stages(&Setup::new(&CRN_R18_ONE_CAMERA, 3));
}

/// Random `rvt.frustum` and `radar.context` of `cfg` (uniform in [−1, 2)).
fn random_pool_inputs(cfg: &crn_core::config::ModelConfig, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Rng::new(seed);
    let frustum = (0..T::RvtFrustum.len(cfg)).map(|_| rng.uniform(-1.0, 2.0) as f32).collect();
    let radar_ctx = (0..T::RadarContext.len(cfg)).map(|_| rng.uniform(-1.0, 2.0) as f32).collect();
    (frustum, radar_ctx)
}

/// Inputs of a pooling-only run.
fn pool_inputs<'a>(frustum: &'a [f32], radar_ctx: &'a [f32]) -> FrameInputs<'a> {
    FrameInputs { rvt_frustum: Some(frustum), radar_context: Some(radar_ctx), ..FrameInputs::default() }
}

#[test]
fn crn_r18_six_camera_pooling_matches_the_reference_geometry() {
    // All six nuScenes cameras: lookup tables and pooling from random frustum features.
    let s = Setup::new(&CRN_R18, 5);
    let cfg = &s.cfg;
    let (frustum, radar_ctx) = random_pool_inputs(cfg, 11);
    let inputs = pool_inputs(&frustum, &radar_ctx);
    let (out, _) = s.run(&inputs, StageRange::new(Stage::Pool, Stage::Pool).unwrap()).expect("pool");
    let geom = r::geometry(cfg, &s.scene.calib).expect("geometry");
    let bev = r::pool(cfg, &geom, &f64s(&frustum), &f64s(&radar_ctx));
    let c = assert_close("pool.bev (6 cameras)", out.get(T::PoolBev), &bev, TOL);
    // Same cells: an f32 rounding difference is tiny, a different cell is an O(1) error.
    assert!(c.max_abs < 1e-5, "a column landed in a different cell: {c}");
    let hit = geom.count.iter().filter(|&&n| n > 0).count();
    println!("reference: {hit} of {} BEV cells receive frustum columns", geom.count.len());
    assert!(hit > 1000);
}

/// Frustum columns (n, d, w) whose cell differs between two tables.
fn columns_moved(a: &r::Geometry, b: &r::Geometry) -> usize {
    a.cell.iter().zip(&b.cell).filter(|(x, y)| x != y).count()
}

fn fp16_rule_pooling_matches_the_harness_rule(cfg: &crn_core::config::ModelConfig, seed: u64) -> usize {
    let s = Setup::new(cfg, seed);
    let (frustum, radar_ctx) = random_pool_inputs(cfg, seed + 100);
    let inputs = pool_inputs(&frustum, &radar_ctx);
    let range = StageRange::new(Stage::Pool, Stage::Pool).unwrap();
    let (out, _) = s.run_with_rule(&inputs, range, GeometryRule::ReferenceFp16).expect("pool");
    let exact = r::geometry(cfg, &s.scene.calib).expect("geometry");
    let fp16 = r::fp16_reference_rule(cfg, &exact);
    let bev = r::pool(cfg, &fp16, &f64s(&frustum), &f64s(&radar_ctx));
    let c = assert_close(&format!("{} pool.bev (fp16 rule)", cfg.name), out.get(T::PoolBev), &bev, TOL);
    assert!(c.max_abs < 1e-5, "a column landed in another cell than the harness fp16 rule puts it: {c}");
    // The rule matters: against the exact tables the same features pool differently.
    let moved = columns_moved(&exact, &fp16);
    let bev_exact = r::pool(cfg, &exact, &f64s(&frustum), &f64s(&radar_ctx));
    let d = compare(out.get(T::PoolBev), &bev_exact);
    println!(
        "{}: {moved} of {} columns in another cell; pool.bev vs the exact rule: {d}",
        cfg.name,
        exact.cell.len()
    );
    if moved > 0 {
        assert!(d.max_abs > 1e-3, "the fp16 rule moved {moved} columns but pool.bev equals the exact rule's");
    }
    // The default rule is unchanged by the option's existence.
    let (out_exact, _) = s.run(&inputs, range).expect("pool");
    assert!(compare(out_exact.get(T::PoolBev), &bev_exact).max_abs < 1e-5);
    moved
}

#[test]
fn reference_fp16_geometry_matches_the_harness_fp16_rule() {
    // All six nuScenes cameras at CRN-R18 shapes (CRN-SPEC §13: ~110 of 18,480 columns move).
    let moved = fp16_rule_pooling_matches_the_harness_rule(&CRN_R18, 5);
    assert!(moved > 20 && moved < 1000, "{moved} columns moved on the nuScenes rig");
    fp16_rule_pooling_matches_the_harness_rule(&TINY, 6);
}
