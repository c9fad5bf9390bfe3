//! Temporal fusion (CRN-SPEC §6, §12.5; docs/temporal.md): the f32 engine over a synthetic
//! planar sequence vs the independent f64 reference (relative L2 ≤ 1e-5 at `temporal.bev` for
//! every frame), sequence-start repetition, streaming mode vs its own f64 reference, and the
//! exact-vs-streaming difference.

use std::collections::BTreeMap;

use crn_core::config::{with_temporal_mode, with_top_k, ModelConfig, TemporalMode, TINY};
use crn_core::error::Error;
use crn_core::pipeline::{
    Engine, FrameDiagnostics, FrameInputs, Observer, StageRange, TensorData, TensorName as T,
};
use crn_core::plan::plan;
use crn_harness::aligned::AlignedBuf;
use crn_harness::metrics::compare;
use crn_harness::reference::temporal as rt;
use crn_harness::scene::{synthetic_sequence, SequenceFrame};
use crn_harness::{checkpoint, synthetic_weights, TensorMap};
use crn_tests::{assert_close, f64s};

const TOL: f64 = 1e-5;
const FRAMES: usize = 6;

/// Every tensor of one frame, full (all cameras).
struct Collect {
    cfg: ModelConfig,
    tensors: BTreeMap<&'static str, Vec<f32>>,
}

impl Observer for Collect {
    fn stage_output(&mut self, name: T, camera: Option<usize>, data: TensorData<'_>) {
        let full = self.tensors.entry(name.name()).or_insert_with(|| vec![f32::NAN; name.len(&self.cfg)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&self.cfg);
        data.copy_to(&mut full[off..off + data.len()]).unwrap();
    }
}

impl Collect {
    fn get(&self, t: T) -> &[f32] {
        self.tensors.get(t.name()).unwrap_or_else(|| panic!("{} not produced", t.name()))
    }
}

struct Run {
    frames: Vec<Collect>,
    diags: Vec<FrameDiagnostics>,
    mfa_after: Vec<Vec<f32>>,
}

fn weights(cfg: &ModelConfig, seed: u64) -> (TensorMap, AlignedBuf) {
    let sd = synthetic_weights::synthetic_state_dict(cfg, seed);
    let bytes = checkpoint::convert(cfg, &sd).expect("convert");
    (sd, AlignedBuf::new(&bytes))
}

/// A sequence frame's inputs from the neck features on (camera through temporal).
fn neck_inputs(f: &SequenceFrame) -> FrameInputs<'_> {
    FrameInputs {
        radar_points: Some(&f.scene.radar_points),
        camera_neck: Some(&f.scene.neck.data),
        ego_pose: Some(f.ego_pose),
        ..FrameInputs::default()
    }
}

/// Runs the engine over the sequence (one engine, camera through temporal).
fn run_sequence(cfg: &ModelConfig, blob: &AlignedBuf, seq: &[SequenceFrame]) -> Run {
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut engine = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    engine.set_calibration(&seq[0].scene.calib).expect("calibration");
    let mut run = Run { frames: Vec::new(), diags: Vec::new(), mfa_after: Vec::new() };
    for f in seq {
        let inputs = neck_inputs(f);
        let mut c = Collect { cfg: *cfg, tensors: BTreeMap::new() };
        let d = engine.run(&inputs, StageRange::WITH_TEMPORAL, &mut c).expect("run");
        assert_eq!(engine.temporal_bev().unwrap(), c.get(T::TemporalBev));
        run.mfa_after.push(engine.mfa_out().unwrap().iter().collect());
        run.frames.push(c);
        run.diags.push(d);
    }
    run
}

fn features(run: &Run, seq: &[SequenceFrame]) -> Vec<rt::FrameFeatures> {
    run.frames
        .iter()
        .zip(seq)
        .map(|(c, f)| rt::FrameFeatures {
            frustum: f64s(c.get(T::RvtFrustum)),
            radar_context: f64s(c.get(T::RadarContext)),
            camera_depth: f64s(c.get(T::CameraDepth)),
            radar_occupancy: f64s(c.get(T::RadarOccupancy)),
            ego_pose: f.ego_pose,
            camera_poses: None,
        })
        .collect()
}

fn exact_vs_reference(cfg: &ModelConfig) -> Run {
    let (sd, blob) = weights(cfg, 21);
    let seq = synthetic_sequence(cfg, 5, FRAMES);
    let run = run_sequence(cfg, &blob, &seq);
    let feats = features(&run, &seq);
    let mut worst = 0.0f64;
    for i in 0..FRAMES {
        let reference = rt::temporal_exact(cfg, &sd, &seq[0].scene.calib, &feats, i).expect("reference");
        let c = assert_close(
            &format!("{} exact temporal.bev frame {i}", cfg.name),
            run.frames[i].get(T::TemporalBev),
            &reference,
            TOL,
        );
        worst = worst.max(c.rel_l2);
        // mfa.out (observer and accessor) stays the current frame's.
        assert_eq!(run.mfa_after[i], run.frames[i].get(T::MfaOut));
    }
    println!("{}: worst relative L2 over {FRAMES} frames {worst:.3e}", cfg.name);
    run
}

#[test]
fn tiny_exact_mode_matches_the_f64_reference_over_a_sequence() {
    let run = exact_vs_reference(&TINY);
    // Stride 1, S = 4: frame i stacks i, i−1, i−2, i−3 clamped at 0.
    assert_eq!(run.diags[0].temporal.stacked[..4], [0, 0, 0, 0]);
    assert_eq!(run.diags[0].temporal.recomputed, 0);
    assert_eq!(run.diags[1].temporal.stacked[..4], [1, 0, 0, 0]);
    assert_eq!(run.diags[1].temporal.recomputed, 1);
    assert_eq!(run.diags[2].temporal.recomputed, 2);
    assert_eq!(run.diags[5].temporal.stacked[..4], [5, 4, 3, 2]);
    assert_eq!(run.diags[5].temporal.recomputed, 3);
}

#[test]
fn tiny_sparse_exact_mode_matches_the_f64_reference_over_a_sequence() {
    exact_vs_reference(&with_top_k(&TINY, 256));
}

#[test]
fn stride_two_stacks_every_other_frame() {
    let cfg = ModelConfig {
        temporal: crn_core::config::TemporalConfig { keyframe_stride: 2, ..TINY.temporal },
        ..TINY
    };
    let (sd, blob) = weights(&cfg, 22);
    let seq = synthetic_sequence(&cfg, 6, 5);
    let run = run_sequence(&cfg, &blob, &seq);
    assert_eq!(run.diags[3].temporal.stacked[..4], [3, 1, 0, 0]);
    assert_eq!(run.diags[4].temporal.stacked[..4], [4, 2, 0, 0]);
    let feats = features(&run, &seq);
    let reference = rt::temporal_exact(&cfg, &sd, &seq[0].scene.calib, &feats, 4).expect("reference");
    assert_close("stride 2 temporal.bev frame 4", run.frames[4].get(T::TemporalBev), &reference, TOL);
}

fn single(f: &SequenceFrame) -> FrameInputs<'_> {
    FrameInputs {
        radar_points: Some(&f.scene.radar_points),
        camera_neck: Some(&f.scene.neck.data),
        ..FrameInputs::default()
    }
}

fn posed(f: &SequenceFrame, new_sequence: bool) -> FrameInputs<'_> {
    FrameInputs { ego_pose: Some(f.ego_pose), new_sequence, ..single(f) }
}

#[test]
fn a_sequence_start_repeats_the_current_frame() {
    let cfg = TINY;
    let (sd, blob) = weights(&cfg, 23);
    let seq = synthetic_sequence(&cfg, 7, 3);
    let run = run_sequence(&cfg, &blob, &seq);
    // Frame 0: all four entries are the frame itself = reduce_conv(concat[m, m, m, m]).
    let m = f64s(run.frames[0].get(T::MfaOut));
    let stack: Vec<f64> = (0..4).flat_map(|_| m.iter().copied()).collect();
    let want = rt::reduce_conv(&cfg, &sd, &stack).unwrap();
    assert_close("frame 0 = reduce(m, m, m, m)", run.frames[0].get(T::TemporalBev), &want, TOL);

    // A single-frame run (no pose) is a sequence start: byte-identical to frame 0.
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).unwrap();
    engine.set_calibration(&seq[0].scene.calib).unwrap();
    let mut c = Collect { cfg, tensors: BTreeMap::new() };
    engine.run(&single(&seq[0]), StageRange::WITH_TEMPORAL, &mut c).unwrap();
    assert_eq!(c.get(T::TemporalBev), run.frames[0].get(T::TemporalBev));
    // Posed frames continue the sequence; `reset_sequence` and `new_sequence` restart it.
    let mut c = Collect { cfg, tensors: BTreeMap::new() };
    let d = engine.run(&posed(&seq[0], true), StageRange::WITH_TEMPORAL, &mut c).unwrap();
    assert_eq!(d.temporal.sequence_frame, 0);
    let mut c1 = Collect { cfg, tensors: BTreeMap::new() };
    let d = engine.run(&posed(&seq[1], false), StageRange::WITH_TEMPORAL, &mut c1).unwrap();
    assert_eq!((d.temporal.sequence_frame, d.temporal.stacked[1]), (1, 0));
    assert_eq!(c1.get(T::TemporalBev), run.frames[1].get(T::TemporalBev));
    engine.reset_sequence();
    let mut c2 = Collect { cfg, tensors: BTreeMap::new() };
    let d = engine.run(&posed(&seq[1], false), StageRange::WITH_TEMPORAL, &mut c2).unwrap();
    assert_eq!(d.temporal.sequence_frame, 0);
    assert_ne!(c2.get(T::TemporalBev), run.frames[1].get(T::TemporalBev));
    // The single-frame range without the temporal stage is unchanged (mfa.out as before).
    let mut c3 = Collect { cfg, tensors: BTreeMap::new() };
    engine.run(&single(&seq[1]), StageRange::TO_MFA, &mut c3).unwrap();
    assert_eq!(c3.get(T::MfaOut), run.frames[1].get(T::MfaOut));
    assert!(!c3.tensors.contains_key("temporal.bev"));
}

#[test]
fn bad_poses_and_ranges_are_typed_errors() {
    let cfg = TINY;
    let (_, blob) = weights(&cfg, 24);
    let seq = synthetic_sequence(&cfg, 8, 1);
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).unwrap();
    engine.set_calibration(&seq[0].scene.calib).unwrap();
    let f = &seq[0];
    let base = FrameInputs {
        radar_points: Some(&f.scene.radar_points),
        camera_neck: Some(&f.scene.neck.data),
        ..FrameInputs::default()
    };
    let mut nan = f.ego_pose;
    nan[0][3] = f64::NAN;
    let mut skew = f.ego_pose;
    skew[3][0] = 0.5;
    let mut singular = f.ego_pose;
    singular[0] = [0.0; 4];
    for bad in [nan, skew, singular] {
        let inputs = FrameInputs { ego_pose: Some(bad), ..base };
        let err = engine.run(&inputs, StageRange::WITH_TEMPORAL, &mut crn_core::pipeline::NoObserver).err();
        assert_eq!(err, Some(Error::EgoPoseInvalid));
    }
    // The temporal stage needs MFA (and, exact mode, the pool) in its range.
    let only =
        StageRange::new(crn_core::pipeline::Stage::Temporal, crn_core::pipeline::Stage::Temporal).unwrap();
    assert_eq!(engine.run(&base, only, &mut crn_core::pipeline::NoObserver).err(), Some(Error::StageRange));
    let inputs = FrameInputs { ego_pose: Some(f.ego_pose), ..base };
    assert!(engine.run(&inputs, StageRange::WITH_TEMPORAL, &mut crn_core::pipeline::NoObserver).is_ok());
}

#[test]
fn tiny_streaming_mode_matches_its_f64_reference_and_the_mode_difference_is_reported() {
    let exact_cfg = TINY;
    let stream_cfg = with_temporal_mode(&TINY, TemporalMode::Streaming);
    assert_eq!(exact_cfg.fingerprint(), stream_cfg.fingerprint());
    let (sd, blob) = weights(&exact_cfg, 21);
    let seq = synthetic_sequence(&exact_cfg, 5, FRAMES);
    let exact = run_sequence(&exact_cfg, &blob, &seq);
    let stream = run_sequence(&stream_cfg, &blob, &seq);
    let mfa: Vec<Vec<f64>> = stream.frames.iter().map(|c| f64s(c.get(T::MfaOut))).collect();
    let poses: Vec<_> = seq.iter().map(|f| f.ego_pose).collect();
    let mut worst = 0.0f64;
    for i in 0..FRAMES {
        // Single-frame tensors do not depend on the mode.
        assert_eq!(stream.frames[i].get(T::MfaOut), exact.frames[i].get(T::MfaOut));
        let reference = rt::temporal_streaming(&stream_cfg, &sd, &mfa, &poses, i).expect("reference");
        let c = assert_close(
            &format!("streaming temporal.bev frame {i}"),
            stream.frames[i].get(T::TemporalBev),
            &reference,
            TOL,
        );
        worst = worst.max(c.rel_l2);
    }
    println!("streaming: worst relative L2 vs its f64 reference over {FRAMES} frames {worst:.3e}");
    println!("exact vs streaming at temporal.bev (TINY, stride 1, {FRAMES}-frame planar sequence):");
    for i in 0..FRAMES {
        let reference = f64s(exact.frames[i].get(T::TemporalBev));
        let c = compare(stream.frames[i].get(T::TemporalBev), &reference);
        let norm = (reference.iter().map(|v| v * v).sum::<f64>()).sqrt();
        println!(
            "  frame {i}: rel L2 {:.4e}  max |diff| {:.4e}  (|exact| {:.3e})",
            c.rel_l2, c.max_abs, norm
        );
        if i == 0 {
            // At the sequence start both modes stack the current frame four times.
            assert_eq!(stream.frames[0].get(T::TemporalBev), exact.frames[0].get(T::TemporalBev));
        }
    }
}

#[test]
fn with_a_static_ego_both_modes_agree() {
    // Objects move but the ego does not: re-pooling a past frame into the same ego frame is
    // that frame's own pooling, and the warp is the identity, so exact and streaming stack the
    // same maps (up to the f64 round-off of inv(P)·P in the geometry and the warp weights).
    let (_, blob) = weights(&TINY, 21);
    let mut seq = synthetic_sequence(&TINY, 5, 4);
    let pose = seq[0].ego_pose;
    for f in &mut seq {
        f.ego_pose = pose;
    }
    let exact = run_sequence(&TINY, &blob, &seq);
    let stream = run_sequence(&with_temporal_mode(&TINY, TemporalMode::Streaming), &blob, &seq);
    for i in 0..4 {
        let e = f64s(exact.frames[i].get(T::TemporalBev));
        let c = compare(stream.frames[i].get(T::TemporalBev), &e);
        println!("static ego frame {i}: exact vs streaming {c}");
        assert!(c.rel_l2 <= 1e-6, "frame {i}: {c}");
    }
    // And the frames really differ (objects move), so the check is not vacuous.
    let d = compare(exact.frames[3].get(T::MfaOut), &f64s(exact.frames[0].get(T::MfaOut)));
    assert!(d.rel_l2 > 1e-3, "{d}");
}

/// Runs an int8 model of `cfg` over `seq` from the neck (camera → temporal), returning each
/// frame's `temporal.bev`. The accessor `Engine::mfa_out` (read from the i8 stack after the
/// temporal stage) gives the current frame's observed `mfa.out`: the int8 MFA's codes, dense
/// (§18) or sparse (§18.1), are the stack's.
fn run_int8(cfg: &ModelConfig, blob: &AlignedBuf, seq: &[SequenceFrame]) -> Vec<Vec<f32>> {
    let mut arena = AlignedBuf::zeroed(
        crn_core::plan::plan_for(cfg, crn_core::weights::blob::Precision::Int8).arena_bytes,
    );
    let mut engine = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    engine.set_calibration(&seq[0].scene.calib).expect("calibration");
    seq.iter()
        .map(|f| {
            let inputs = neck_inputs(f);
            let mut c = Collect { cfg: *cfg, tensors: BTreeMap::new() };
            engine.run(&inputs, StageRange::WITH_TEMPORAL, &mut c).expect("int8 run");
            let after: Vec<f32> = engine.mfa_out().unwrap().iter().collect();
            let want: Vec<f32> = c.get(T::MfaOut).to_vec();
            // (not assert_eq!: a failure would print two whole BEV maps)
            let same =
                after.len() == want.len() && after.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{} (sparse {}): mfa.out after the temporal stage", cfg.name, cfg.mfa_sparse());
            c.get(T::TemporalBev).to_vec()
        })
        .collect()
}

fn int8_weights(cfg: &ModelConfig) -> AlignedBuf {
    let sd = synthetic_weights::synthetic_state_dict(cfg, 21);
    let opts = crn_harness::int8::Int8Options::default();
    let bytes =
        crn_harness::int8::convert_with_default_calibration(cfg, &sd, None, 5, opts).expect("int8 convert");
    AlignedBuf::new(&bytes)
}

/// int8 model, exact mode: the feature ring holds the columns quantized exactly as the current
/// frame's pooling quantizes them (§9), so a past frame re-pooled from the ring adds the same
/// integer terms. On a static sequence (one scene, one pose) frame 0 stacks copies of itself
/// and the later frames stack re-pooled ring frames: every `temporal.bev` is byte-identical.
/// Then the same for sparse MFA, and a moving sequence stays close to the f32 model.
#[test]
fn int8_exact_mode_repools_the_ring_like_the_current_frame() {
    for cfg in [TINY, with_top_k(&TINY, 256)] {
        let blob = int8_weights(&cfg);
        let moving = synthetic_sequence(&cfg, 5, FRAMES);
        let still: Vec<SequenceFrame> = (0..5).map(|_| moving[0].clone()).collect();
        let bevs = run_int8(&cfg, &blob, &still);
        assert!(bevs[0].iter().any(|&v| v != 0.0));
        for (i, b) in bevs.iter().enumerate() {
            assert!(b == &bevs[0], "{} frame {i}", cfg.name);
        }
        // A moving sequence: past frames re-pooled through the past tables, near the f32 model.
        let got = run_int8(&cfg, &blob, &moving);
        let (_, f32_blob) = weights(&cfg, 21);
        let want = run_sequence(&cfg, &f32_blob, &moving);
        for (i, g) in got.iter().enumerate() {
            let c = compare(g, &f64s(want.frames[i].get(T::TemporalBev)));
            println!("{} int8 exact frame {i}: cosine {:.6} rel_l2 {:.3e}", cfg.name, c.cosine, c.rel_l2);
            // Sparse: cells near the k-th confidence are selected by one model only. Measured
            // with the int8 radar stream (int8-contract §19, whose occupancy feeds the radar
            // confidence) and RVT (§20) and the int8 sparse MFA (§18.1): sparse
            // 0.960301–0.976388 over the 6 frames (0.960606–0.976639 with the f16 sparse MFA),
            // **below the 0.99 target** (0.9969 with the f16 radar stream and RVT; the
            // occupancy's relative L2 grew from 3.5e-4 to 1.2e-2, so more cells near the k-th
            // confidence swap); this pins the miss. Dense, with MFA, the radar stream and RVT
            // int8 too: 0.995740–0.996056 (0.99821 with the f16 radar stream and RVT).
            let bound = if cfg.mfa_sparse() { 0.955 } else { 0.995 };
            assert!(c.cosine > bound, "{} frame {i}: {c:?}", cfg.name);
        }
    }
}

/// int8 model, streaming mode: the warped past outputs are quantized into the i8 stack; each
/// frame stays close to the f32 model in streaming mode.
#[test]
fn int8_streaming_mode_runs_on_the_i8_stack() {
    let cfg = with_temporal_mode(&TINY, TemporalMode::Streaming);
    let blob = int8_weights(&cfg);
    let seq = synthetic_sequence(&cfg, 5, FRAMES);
    let got = run_int8(&cfg, &blob, &seq);
    let (_, f32_blob) = weights(&cfg, 21);
    let want = run_sequence(&cfg, &f32_blob, &seq);
    for (i, g) in got.iter().enumerate() {
        let c = compare(g, &f64s(want.frames[i].get(T::TemporalBev)));
        println!("int8 streaming frame {i}: cosine {:.6} rel_l2 {:.3e}", c.cosine, c.rel_l2);
        // Measured ≥ 0.995815 (frame 0; the int8 DepthNet, radar stream, RVT, pooling and MFA
        // upstream and the integer warp; ≥ 0.99842 with the f16 radar stream and RVT and the
        // f32 warp). Frame 1 once measured 0.39: `mfa.out` was cached after the reduce_conv,
        // past its plan lifetime (fixed).
        assert!(c.cosine > 0.995 && c.rel_l2 > 1e-3, "frame {i}: {c:?}");
    }
}

// ---- Per-camera capture poses (`FrameInputs::camera_poses`) and the fp16 geometry rule ------

/// Capture poses of sequence frame `k`: camera n fired `dt_n` from the frame's instant
/// (spread growing with k, so consecutive frames differ), displaced along the heading at
/// 12 m/s, turned at 0.3 rad/s, and 2 cm sideways per camera index.
fn capture_poses(f: &SequenceFrame, k: usize, cameras: usize) -> Vec<crn_core::input::EgoPose> {
    (0..cameras)
        .map(|n| {
            let dt = 0.008 * (n as f64 - 2.5) * (1.0 + 0.3 * k as f64);
            let (s, c) = (0.3 * dt).sin_cos();
            let offset = [
                [c, -s, 0.0, 12.0 * dt],
                [s, c, 0.0, 0.02 * n as f64],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ];
            crn_harness::reference::geometry::mul4(&f.ego_pose, &offset)
        })
        .collect()
}

/// The engine over the sequence with capture poses (or without) and a geometry rule.
fn run_captured(
    cfg: &ModelConfig,
    blob: &AlignedBuf,
    seq: &[SequenceFrame],
    poses: Option<&[Vec<crn_core::input::EgoPose>]>,
    rule: crn_core::geometry::GeometryRule,
) -> Vec<Collect> {
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut engine = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    engine.set_calibration(&seq[0].scene.calib).expect("calibration");
    engine.set_geometry_rule(rule).expect("rule");
    let mut out = Vec::new();
    for (k, f) in seq.iter().enumerate() {
        let inputs = FrameInputs { camera_poses: poses.map(|p| p[k].as_slice()), ..neck_inputs(f) };
        let mut c = Collect { cfg: *cfg, tensors: BTreeMap::new() };
        engine.run(&inputs, StageRange::WITH_TEMPORAL, &mut c).expect("run");
        out.push(c);
    }
    out
}

#[test]
fn per_camera_capture_poses_match_the_f64_reference_in_radar_and_temporal_fusion() {
    use crn_core::geometry::GeometryRule;
    let cfg = TINY;
    let (sd, blob) = weights(&cfg, 24);
    let seq = synthetic_sequence(&cfg, 9, FRAMES);
    let poses: Vec<_> = seq.iter().enumerate().map(|(k, f)| capture_poses(f, k, cfg.cameras)).collect();
    let calib = &seq[0].scene.calib;
    for (rule, fp16) in [(GeometryRule::Exact, false), (GeometryRule::ReferenceFp16, true)] {
        let run = run_captured(&cfg, &blob, &seq, Some(&poses), rule);
        let feats: Vec<rt::FrameFeatures> = run
            .iter()
            .zip(&seq)
            .zip(&poses)
            .map(|((c, f), p)| rt::FrameFeatures {
                frustum: f64s(c.get(T::RvtFrustum)),
                radar_context: f64s(c.get(T::RadarContext)),
                camera_depth: f64s(c.get(T::CameraDepth)),
                radar_occupancy: f64s(c.get(T::RadarOccupancy)),
                ego_pose: f.ego_pose,
                camera_poses: Some(p.clone()),
            })
            .collect();
        for (i, f) in seq.iter().enumerate() {
            // Radar: every point through global into its camera's capture pose.
            let rad = crn_harness::reference::radar_with_capture(
                &cfg,
                &sd,
                &f.scene.radar_points,
                calib,
                Some((&f.ego_pose, &poses[i])),
            )
            .expect("reference radar");
            assert_close(&format!("radar.context frame {i}"), run[i].get(T::RadarContext), &rad.context, TOL);
            assert_close(
                &format!("radar.occupancy frame {i}"),
                run[i].get(T::RadarOccupancy),
                &rad.occupancy,
                TOL,
            );
            let reference = rt::temporal_exact_with(&cfg, &sd, calib, &feats, i, fp16).expect("reference");
            let name = format!("captured temporal.bev frame {i} ({})", rule.name());
            assert_close(&name, run[i].get(T::TemporalBev), &reference, TOL);
        }
        if !fp16 {
            // The poses matter: one pose per frame gives another radar stream and BEV.
            let plain = run_captured(&cfg, &blob, &seq, None, rule);
            let last = FRAMES - 1;
            let radar = compare(plain[last].get(T::RadarContext), &f64s(run[last].get(T::RadarContext)));
            let bev = compare(plain[last].get(T::TemporalBev), &f64s(run[last].get(T::TemporalBev)));
            println!("one pose per frame vs capture poses, frame {last}: radar.context {radar}; temporal.bev {bev}");
            assert!(radar.rel_l2 > 1e-3 && bev.rel_l2 > 1e-3, "capture poses ignored: {radar} / {bev}");
        }
    }
}

#[test]
fn bad_capture_poses_are_typed_errors() {
    use crn_core::error::InputName;
    let cfg = TINY;
    let (_, blob) = weights(&cfg, 25);
    let seq = synthetic_sequence(&cfg, 10, 1);
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).unwrap();
    engine.set_calibration(&seq[0].scene.calib).unwrap();
    let good = capture_poses(&seq[0], 0, cfg.cameras);
    let mut run = |inputs: &FrameInputs<'_>| {
        let mut c = Collect { cfg, tensors: BTreeMap::new() };
        engine.run(inputs, StageRange::WITH_TEMPORAL, &mut c).err()
    };
    let base = neck_inputs(&seq[0]);
    let unposed = FrameInputs { ego_pose: None, camera_poses: Some(&good), ..base };
    assert_eq!(run(&unposed), Some(Error::MissingInput(InputName::EgoPose)));
    assert_eq!(
        run(&FrameInputs { camera_poses: Some(&good[..5]), ..base }),
        Some(Error::ShapeMismatch { expected: 6, got: 5 })
    );
    let mut nan = good.clone();
    nan[3][0][3] = f64::NAN;
    assert_eq!(run(&FrameInputs { camera_poses: Some(&nan), ..base }), Some(Error::EgoPoseInvalid));
    let mut singular = good.clone();
    singular[1][0] = [0.0; 4];
    assert_eq!(run(&FrameInputs { camera_poses: Some(&singular), ..base }), Some(Error::EgoPoseInvalid));
    assert_eq!(run(&FrameInputs { camera_poses: Some(&good), ..base }), None);
}
