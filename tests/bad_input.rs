//! Bad input: dropped and counted, truncated deterministically, sensor failure runs with
//! finite output, bad calibration is an error — all checked against the f64 reference.

use crn_core::config::{ModelConfig, TINY};
use crn_core::error::{Error, InputName};
use crn_core::input::RadarPoint;
use crn_core::pipeline::{FrameInputs, StageRange, TensorName as T};
use crn_core::plan::plan;
use crn_harness::aligned::AlignedBuf;
use crn_harness::reference as r;
use crn_harness::scene;
use crn_tests::{assert_close, Setup};

fn all_finite(out: &crn_tests::Outputs) {
    for (name, t) in &out.tensors {
        assert!(t.iter().all(|v| v.is_finite()), "{name} has non-finite values");
    }
}

#[test]
fn bad_points_are_dropped_and_counted_like_the_reference() {
    let mut s = Setup::new(&TINY, 2);
    s.scene = scene::with_bad_points(&s.scene);
    let (out, diag) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    all_finite(&out);
    let d = diag.radar;
    println!("{d:?}");
    assert!(d.nonfinite > 0, "non-finite points must be counted");
    assert!(d.sweep > 0, "sweep index out of range must be counted");
    assert!(d.behind > 0 && d.beyond > 0 && d.outside_image > 0, "{d:?}");
    let rad = r::radar(&s.cfg, &s.state_dict, &s.scene.radar_points, &s.scene.calib).unwrap();
    assert_eq!((d.nonfinite, d.sweep), (rad.counts.nonfinite, rad.counts.sweep));
    assert_eq!(d.behind, rad.counts.behind.iter().sum::<u32>());
    assert_eq!(d.outside_image, rad.counts.outside_image.iter().sum::<u32>());
    assert_eq!(d.beyond, rad.counts.beyond.iter().sum::<u32>());
    assert_close("radar.context", out.get(T::RadarContext), &rad.context, 1e-5);
}

/// Many points in front of camera 1 (FRONT): more than the per-camera cap and, spread over
/// distinct pillars, more pillars than capacity.
fn crowded_points(cfg: &ModelConfig, n: usize) -> Vec<RadarPoint> {
    let mut pts = Vec::new();
    for i in 0..n {
        // A fan in front of the ego (FRONT camera looks along +x), 3..12 m, distinct pillars.
        let x = 3.0 + 9.0 * ((i * 7919) % n) as f32 / n as f32;
        let y = -0.45 * x + 0.9 * x * ((i * 104_729) % n) as f32 / n as f32;
        let sweep = (i % cfg.radar_sweeps) as f32;
        pts.push([x, y, 0.5, 5.0, 1.0, 0.5, sweep]);
    }
    pts
}

#[test]
fn capacity_overflow_is_truncated_deterministically_and_counted() {
    let mut s = Setup::new(&TINY, 4);
    s.scene.radar_points = crowded_points(&s.cfg, 3000);
    let (out, diag) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    all_finite(&out);
    let front = diag.radar_per_camera[1];
    println!("FRONT: {front:?}");
    assert!(front.truncated > 0, "per-camera point cap must truncate");
    assert_eq!(front.kept as usize, s.cfg.radar_points_per_camera);
    let rad = r::radar(&s.cfg, &s.state_dict, &s.scene.radar_points, &s.scene.calib).unwrap();
    for n in 0..s.cfg.cameras {
        let d = diag.radar_per_camera[n];
        assert_eq!(
            (d.truncated, d.kept, d.pillars, d.pillar_full, d.pillar_overflow),
            (
                rad.counts.truncated[n],
                rad.counts.kept[n],
                rad.counts.pillars[n],
                rad.counts.pillar_full[n],
                rad.counts.pillar_overflow[n]
            ),
            "camera {n}"
        );
    }
    assert_close("radar.context", out.get(T::RadarContext), &rad.context, 1e-5);
    // Deterministic: the same input twice gives the same bytes.
    let (again, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    assert_eq!(out.tensors, again.tensors);

    // Pillar overflow: a config with few pillars.
    let small = ModelConfig { max_pillars: 16, ..TINY };
    let mut s = Setup::new(&small, 4);
    s.scene.radar_points = crowded_points(&s.cfg, 3000);
    let (_, diag) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    let front = diag.radar_per_camera[1];
    assert_eq!(front.pillars, 16);
    assert!(front.pillar_overflow > 0, "{front:?}");
    let rad = r::radar(&s.cfg, &s.state_dict, &s.scene.radar_points, &s.scene.calib).unwrap();
    assert_eq!(front.pillar_overflow, rad.counts.pillar_overflow[1]);
}

#[test]
fn sensor_failures_run_and_give_finite_output() {
    // A camera with no radar points: the dummy point, as the reference inserts it.
    let mut s = Setup::new(&TINY, 6);
    s.scene = scene::camera_without_radar(&s.scene, 4);
    let (out, diag) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    all_finite(&out);
    assert_eq!(diag.radar_per_camera[4].dummy, 1);
    assert_eq!(diag.radar_per_camera[4].kept, 0);
    let rad = r::radar(&s.cfg, &s.state_dict, &s.scene.radar_points, &s.scene.calib).unwrap();
    assert_close("radar.context (camera 4 empty)", out.get(T::RadarContext), &rad.context, 1e-5);

    // No radar at all.
    let mut s = Setup::new(&TINY, 6);
    s.scene = scene::without_radar(&s.scene);
    let (out, diag) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    all_finite(&out);
    assert_eq!(diag.radar.dummy as usize, s.cfg.cameras);

    // A camera whose features are all zero.
    let mut s = Setup::new(&TINY, 6);
    s.scene = scene::zero_camera_features(&s.scene, 2);
    let (out, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    all_finite(&out);
    let cam = r::camera(&s.cfg, &s.state_dict, &crn_tests::f64s(&s.scene.neck.data)).unwrap();
    assert_close("camera.depth (camera 2 zero)", out.get(T::CameraDepth), &cam.depth, 1e-5);
}

#[test]
fn bad_calibration_is_an_error_when_tables_are_built() {
    let s = Setup::new(&TINY, 0);
    let p = plan(&s.cfg);
    let mut arena = AlignedBuf::zeroed(p.arena_bytes);
    let mut e = crn_core::pipeline::Engine::new(&s.cfg, s.blob.as_bytes(), arena.as_bytes_mut()).unwrap();
    let mut calib = s.scene.calib.clone();
    calib[3].intrinsics[0][0] = f32::NAN;
    assert_eq!(e.set_calibration(&calib), Err(Error::CalibrationNonFinite { camera: 3 }));
    let mut calib = s.scene.calib.clone();
    calib[5].cam_to_ego[2] = [0.0; 4];
    assert_eq!(e.set_calibration(&calib), Err(Error::CalibrationSingular { camera: 5 }));
    let mut calib = s.scene.calib.clone();
    calib[0].intrinsics = [[0.0; 3]; 3];
    assert_eq!(e.set_calibration(&calib), Err(Error::CalibrationSingular { camera: 0 }));
    assert!(matches!(e.set_calibration(&calib[..2]), Err(Error::ShapeMismatch { .. })));
    // Without valid tables nothing that needs them runs.
    let inputs = s.inputs();
    assert_eq!(
        e.run(&inputs, StageRange::ALL, &mut crn_core::pipeline::NoObserver).err(),
        Some(Error::LutMissing)
    );
}

#[test]
fn missing_and_misshaped_inputs_are_errors() {
    let s = Setup::new(&TINY, 0);
    let no_neck = FrameInputs { radar_points: Some(&s.scene.radar_points), ..FrameInputs::default() };
    assert_eq!(s.run(&no_neck, StageRange::ALL).err(), Some(Error::MissingInput(InputName::CameraNeck)));
    let short = &s.scene.neck.data[..10];
    let bad = FrameInputs { camera_neck: Some(short), ..s.inputs() };
    assert!(matches!(s.run(&bad, StageRange::ALL).err(), Some(Error::ShapeMismatch { .. })));
    let no_radar = FrameInputs { radar_points: None, ..s.inputs() };
    assert_eq!(s.run(&no_radar, StageRange::ALL).err(), Some(Error::MissingInput(InputName::RadarPoints)));
}
