//! No input makes the engine panic: arbitrary radar points (NaN, ±inf, huge, denormal) give
//! finite outputs with every point accounted for; arbitrary calibration gives a typed error or
//! valid tables.

use crn_core::config::TINY;
use crn_core::error::Error;
use crn_core::input::RadarPoint;
use crn_core::pipeline::{Engine, NoObserver, StageRange};
use crn_core::plan::plan;
use crn_harness::aligned::AlignedBuf;
use crn_tests::Setup;
use proptest::prelude::*;

fn any_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -60.0f32..60.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(-f32::MAX),
        1 => Just(1e-40f32),
        1 => any::<f32>(),
    ]
}

fn any_point() -> impl Strategy<Value = RadarPoint> {
    (proptest::array::uniform6(any_value()), prop_oneof![3 => (0u8..8).prop_map(f32::from), 1 => any_value()])
        .prop_map(|(v, s)| [v[0], v[1], v[2], v[3], v[4], v[5], s])
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_radar_points_never_panic_and_give_finite_output(points in proptest::collection::vec(any_point(), 0..300)) {
        let mut s = Setup::new(&TINY, 1);
        s.scene.radar_points = points;
        let (out, diag) = s.run(&s.inputs(), StageRange::ALL).expect("engine run");
        for (name, t) in &out.tensors {
            prop_assert!(t.iter().all(|v| v.is_finite()), "{} not finite", name);
        }
        // Every (point, camera) pair is accounted for exactly once.
        let frame_dropped = (diag.radar.nonfinite + diag.radar.sweep) as usize;
        let n = s.scene.radar_points.len();
        for cam in 0..TINY.cameras {
            let d = diag.radar_per_camera[cam];
            let per_camera = d.behind + d.beyond + d.outside_image + d.truncated + d.kept;
            prop_assert_eq!(per_camera as usize + frame_dropped, n, "camera {}: {:?}", cam, d);
        }
    }

    #[test]
    fn arbitrary_calibration_is_valid_or_a_typed_error(
        cam in 0usize..6, row in 0usize..3, col in 0usize..4, value in any_value(), which in 0u8..3
    ) {
        let s = Setup::new(&TINY, 2);
        let mut calib = s.scene.calib.clone();
        match which {
            0 => calib[cam].intrinsics[row][col % 3] = value,
            1 => calib[cam].cam_to_ego[row][col] = value,
            _ => calib[cam].ida[row][col] = value,
        }
        let mut arena = AlignedBuf::zeroed(plan(&TINY).arena_bytes);
        let mut e = Engine::new(&TINY, s.blob.as_bytes(), arena.as_bytes_mut()).unwrap();
        match e.set_calibration(&calib) {
            Ok(_) => {
                let inputs = s.inputs();
                let res = e.run(&inputs, StageRange::ALL, &mut NoObserver);
                prop_assert!(res.is_ok(), "{:?}", res);
            }
            Err(Error::CalibrationNonFinite { camera } | Error::CalibrationSingular { camera }) => {
                prop_assert_eq!(camera as usize, cam);
            }
            Err(other) => prop_assert!(false, "unexpected error {:?}", other),
        }
    }
}

#[test]
fn extreme_but_finite_features_keep_outputs_finite() {
    let mut s = Setup::new(&TINY, 1);
    // In front of the FRONT camera (ego +x), inside the TINY depth range.
    s.scene.radar_points = vec![
        [8.0, 0.0, 0.5, f32::MAX, 0.0, 0.0, 0.0],
        [8.0, 0.5, 0.5, -f32::MAX, 1e19, 1e19, 1.0],
        [9.0, -0.5, 0.5, 3e38, -1.8e19, 0.0, 2.0],
    ];
    let (out, diag) = s.run(&s.inputs(), StageRange::ALL).expect("engine run");
    println!("{:?}", diag.radar);
    for (name, t) in &out.tensors {
        assert!(t.iter().all(|v| v.is_finite()), "{name} not finite");
    }
}
