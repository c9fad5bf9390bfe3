//! Running stages by name: any stage starts from named tensors and gives the same bytes as the
//! full run.

use crn_core::config::{with_top_k, TINY};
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
        matches!(err, Some(Error::MissingInput(InputName::Tensor(T::RadarContext | T::RvtFrustum)))),
        "{err:?}"
    );
    assert_eq!(StageRange::new(Stage::Pool, Stage::Camera).err(), Some(Error::StageRange));
}

#[test]
fn repeated_runs_are_byte_identical() {
    for cfg in [TINY, with_top_k(&TINY, 256)] {
        let s = Setup::new(&cfg, 10);
        let (a, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
        let (b, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
        assert!(a.tensors.contains_key("mfa.out"));
        assert_eq!(a.tensors.contains_key("pool.confidence"), cfg.mfa_sparse());
        for (name, x) in &a.tensors {
            let y = &b.tensors[name];
            assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "{name}");
        }
    }
}

#[test]
fn mfa_from_pool_bev_reproduces_the_full_run() {
    let mfa_only = StageRange::new(Stage::Mfa, Stage::Mfa).unwrap();
    // Dense: pool.bev alone.
    let s = Setup::new(&TINY, 9);
    let (full, diag) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    let from_bev = FrameInputs { pool_bev: Some(full.get(T::PoolBev)), ..FrameInputs::default() };
    let (out, d2) = s.run(&from_bev, mfa_only).unwrap();
    assert_eq!(bits(out.get(T::MfaOut)), bits(full.get(T::MfaOut)));
    assert_eq!(out.tensors.len(), 1);
    assert_eq!(d2.mfa, diag.mfa);
    // The synthetic weights send ≥ 5 % of the samples off the map (synthetic_weights docs).
    let m = diag.mfa;
    assert_eq!(m.samples, (1024 * 2 * 32) as u64);
    assert!(m.off_map * 20 >= m.samples, "{m:?}");
    println!("tiny dense: {} of {} samples off the map", m.off_map, m.samples);
    assert_eq!(
        s.run(&FrameInputs::default(), mfa_only).err(),
        Some(Error::MissingInput(InputName::Tensor(T::PoolBev)))
    );

    // Sparse: pool.bev and pool.confidence; from pool it also needs camera.depth and
    // radar.occupancy for the confidence.
    let sp = Setup::new(&with_top_k(&TINY, 256), 9);
    let (full_sp, _) = sp.run(&sp.inputs(), StageRange::ALL).unwrap();
    assert_eq!(full_sp.get(T::PoolBev), full.get(T::PoolBev));
    let from_bev = FrameInputs {
        pool_bev: Some(full_sp.get(T::PoolBev)),
        pool_confidence: Some(full_sp.get(T::PoolConfidence)),
        ..FrameInputs::default()
    };
    let (out, _) = sp.run(&from_bev, mfa_only).unwrap();
    assert_eq!(bits(out.get(T::MfaOut)), bits(full_sp.get(T::MfaOut)));
    let no_conf = FrameInputs { pool_bev: Some(full_sp.get(T::PoolBev)), ..FrameInputs::default() };
    assert_eq!(
        sp.run(&no_conf, mfa_only).err(),
        Some(Error::MissingInput(InputName::Tensor(T::PoolConfidence)))
    );
    let from_pool = FrameInputs {
        rvt_frustum: Some(full_sp.get(T::RvtFrustum)),
        radar_context: Some(full_sp.get(T::RadarContext)),
        camera_depth: Some(full_sp.get(T::CameraDepth)),
        radar_occupancy: Some(full_sp.get(T::RadarOccupancy)),
        ..FrameInputs::default()
    };
    let (out, _) = sp.run(&from_pool, StageRange::new(Stage::Pool, Stage::Mfa).unwrap()).unwrap();
    assert_eq!(bits(out.get(T::PoolConfidence)), bits(full_sp.get(T::PoolConfidence)));
    assert_eq!(bits(out.get(T::MfaOut)), bits(full_sp.get(T::MfaOut)));

    // Sparse equals dense at every selected cell, through the whole pipeline.
    let (dense, sparse) = (full.get(T::MfaOut), full_sp.get(T::MfaOut));
    let (cells, e) = (TINY.bev_cells(), TINY.mfa_embed);
    let mut selected = 0;
    let mut worst = 0.0f64;
    for q in 0..cells {
        let d: Vec<f64> = (0..e).map(|c| dense[c * cells + q] as f64).collect();
        let s: Vec<f64> = (0..e).map(|c| sparse[c * cells + q] as f64).collect();
        if s.iter().all(|&v| v == 0.0) {
            continue;
        }
        selected += 1;
        let num: f64 = d.iter().zip(&s).map(|(a, b)| (a - b) * (a - b)).sum();
        let den: f64 = d.iter().map(|a| a * a).sum();
        worst = worst.max((num / den).sqrt());
    }
    println!("tiny top-k 256: {selected} selected cells, worst relative L2 vs dense {worst:.2e}");
    assert_eq!(selected, 256);
    assert!(worst <= 1e-5, "{worst:e}");
}

fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn crc_observer_matches_the_crc_of_the_collected_tensors() {
    let s = Setup::new(&TINY, 12);
    let (full, _) = s.run(&s.inputs(), StageRange::ALL).unwrap();
    let mut arena = crn_harness::aligned::AlignedBuf::zeroed(crn_core::plan::plan(&TINY).arena_bytes);
    let mut e = crn_core::pipeline::Engine::new(&TINY, s.blob.as_bytes(), arena.as_bytes_mut()).unwrap();
    e.set_calibration(&s.scene.calib).unwrap();
    let mut crcs = crn_core::pipeline::CrcObserver::new();
    e.run(&s.inputs(), StageRange::ALL, &mut crcs).unwrap();
    let mut n = 0;
    for (t, crc) in crcs.all() {
        let bytes: Vec<u8> = full.get(t).iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(crc, crn_core::weights::blob::crc32(&bytes), "{}", t.name());
        n += 1;
    }
    // Dense TINY: six front-half tensors, mfa.out, temporal.bev and the six head tensors.
    assert_eq!(n, 14);
}

#[test]
fn stage_hooks_bracket_every_stage_of_every_camera() {
    #[derive(Default)]
    struct Hooks(Vec<(Stage, Option<usize>, bool)>);
    impl crn_core::pipeline::Observer for Hooks {
        fn stage_output(&mut self, _: T, _: Option<usize>, _: crn_core::pipeline::TensorData<'_>) {}
        fn stage_begin(&mut self, s: Stage, c: Option<usize>) {
            self.0.push((s, c, true));
        }
        fn stage_end(&mut self, s: Stage, c: Option<usize>) {
            assert_eq!(self.0.last(), Some(&(s, c, true)), "end without begin");
            self.0.push((s, c, false));
        }
    }
    let s = Setup::new(&TINY, 1);
    let mut arena = crn_harness::aligned::AlignedBuf::zeroed(crn_core::plan::plan(&TINY).arena_bytes);
    let mut e = crn_core::pipeline::Engine::new(&TINY, s.blob.as_bytes(), arena.as_bytes_mut()).unwrap();
    e.set_calibration(&s.scene.calib).unwrap();
    let mut h = Hooks::default();
    e.run(&s.inputs(), StageRange::ALL, &mut h).unwrap();
    // Per camera: camera, radar, rvt, pool; then the pool average, MFA, temporal, head, decode.
    assert_eq!(h.0.len(), 2 * (4 * TINY.cameras + 5));
    assert_eq!(h.0[h.0.len() - 9], (Stage::Pool, None, false));
    let tail: Vec<_> = h.0[h.0.len() - 8..].iter().map(|&(s, c, _)| (s, c)).collect();
    let after: Vec<_> = [Stage::Mfa, Stage::Temporal, Stage::Head, Stage::Decode]
        .iter()
        .flat_map(|&s| [(s, None), (s, None)])
        .collect();
    assert_eq!(tail, after);
}
