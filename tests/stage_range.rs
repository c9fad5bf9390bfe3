//! Running stages by name: any stage starts from named tensors and gives the same bytes as the
//! full run.

use crn_core::config::TINY;
use crn_core::error::{Error, InputName};
use crn_core::pipeline::{FrameInputs, Stage, StageRange, TensorName as T};
use crn_tests::Setup;

#[test]
fn starting_from_any_stage_reproduces_the_full_run() {
    let s = Setup::new(&TINY, 9);
    let (full, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();

    // From rvt: camera and radar outputs come from the inputs.
    let from_rvt = FrameInputs {
        camera_context: Some(full.get(T::CameraContext)),
        camera_depth: Some(full.get(T::CameraDepth)),
        radar_occupancy: Some(full.get(T::RadarOccupancy)),
        radar_context: Some(full.get(T::RadarContext)),
        ..FrameInputs::default()
    };
    let (out, _) = s.run(&from_rvt, StageRange::new(Stage::Rvt, Stage::Pool).unwrap()).unwrap();
    assert_eq!(out.get(T::RvtFrustum), full.get(T::RvtFrustum));
    assert_eq!(out.get(T::PoolBev), full.get(T::PoolBev));
    assert!(!out.tensors.contains_key("camera.depth"));

    // From pool.
    let from_pool = FrameInputs {
        rvt_frustum: Some(full.get(T::RvtFrustum)),
        radar_context: Some(full.get(T::RadarContext)),
        ..FrameInputs::default()
    };
    let (out, _) = s.run(&from_pool, StageRange::new(Stage::Pool, Stage::Pool).unwrap()).unwrap();
    assert_eq!(out.get(T::PoolBev), full.get(T::PoolBev));

    // Only the camera stage.
    let (out, _) = s.run(&s.inputs(), StageRange::new(Stage::Camera, Stage::Camera).unwrap()).unwrap();
    assert_eq!(out.get(T::CameraDepth), full.get(T::CameraDepth));
    assert_eq!(out.tensors.len(), 2);

    // Radar through rvt with camera outputs given.
    let mixed = FrameInputs {
        radar_points: Some(&s.scene.radar_points),
        camera_context: Some(full.get(T::CameraContext)),
        camera_depth: Some(full.get(T::CameraDepth)),
        ..FrameInputs::default()
    };
    let (out, _) = s.run(&mixed, StageRange::new(Stage::Radar, Stage::Pool).unwrap()).unwrap();
    assert_eq!(out.get(T::PoolBev), full.get(T::PoolBev));
}

#[test]
fn a_skipped_stage_needs_its_outputs_as_inputs() {
    let s = Setup::new(&TINY, 9);
    let missing = FrameInputs::default();
    let err = s.run(&missing, StageRange::new(Stage::Pool, Stage::Pool).unwrap()).err();
    assert!(
        matches!(err, Some(Error::MissingInput(InputName::RadarContext | InputName::RvtFrustum))),
        "{err:?}"
    );
    assert_eq!(StageRange::new(Stage::Pool, Stage::Camera).err(), Some(Error::StageRange));
}

#[test]
fn repeated_runs_are_byte_identical() {
    let s = Setup::new(&TINY, 10);
    let (a, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    let (b, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    for (name, x) in &a.tensors {
        let y = &b.tensors[name];
        assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "{name}");
    }
}
