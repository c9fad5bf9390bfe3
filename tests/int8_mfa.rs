//! The int8 MFA (`docs/int8-contract.md` §18) against the f32 MFA on the same `pool.bev`: the
//! issue's cosine target at `mfa.out`, the integer grid of its output, repeatability, what
//! calibration records, blob consistency (`Error::QuantChain`), corrupted blobs, the int8 plan's
//! MFA buffers; the sparse int8 MFA (§18.1) against the f32 sparse MFA, an independent integer
//! evaluation and its blob errors.

use crn_core::config::{ModelConfig, TINY, TINY_SPARSE};
use crn_core::pipeline::{Engine, FrameInputs, Observer, Stage, StageRange, TensorData, TensorName};
use crn_core::plan::{plan, plan_for, BufferId, INT8_MFA_BUFFERS};
use crn_core::weights::blob::{self, DType, Precision, Rounding};
use crn_core::weights::manifest::{layer_ids, layer_spec, LayerId};
use crn_core::weights::model::int8_mfa_layer;
use crn_harness::aligned::AlignedBuf;
use crn_harness::checkpoint;
use crn_harness::fidelity::compare_tensor;
use crn_harness::int8::{
    convert_with_default_calibration, default_calibration_run, input_key, output_key, Int8Options,
};
use crn_harness::int8_mfa::Z_UNION;
use crn_harness::sequence::{calibrate_sequence, run_sequence, SequenceRun};
use crn_harness::synthetic_weights::synthetic_state_dict;

fn f32_blob(cfg: &ModelConfig) -> Vec<u8> {
    checkpoint::convert(cfg, &synthetic_state_dict(cfg, 0)).expect("convert")
}

fn int8_blob(cfg: &ModelConfig) -> Vec<u8> {
    let opts = Int8Options { rounding: Rounding::SingleTiesUp, ..Int8Options::default() };
    convert_with_default_calibration(cfg, &synthetic_state_dict(cfg, 0), None, 0, opts).expect("int8 convert")
}

/// `pool.bev` of each frame of the f32 run of seed 0 (the evaluation scenes).
fn bevs(cfg: &ModelConfig, f32_blob: &[u8], frames: usize) -> Vec<Vec<f32>> {
    let run = SequenceRun { seed: 0, frames, images: true, to: Stage::Mfa };
    let out = run_sequence(cfg, f32_blob, &run, |_| {}).expect("run");
    out.iter().map(|f| f.tensors["pool.bev"].clone()).collect()
}

struct MfaOut(Vec<Vec<f32>>);

impl Observer for MfaOut {
    fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: TensorData<'_>) {
        if name == TensorName::MfaOut {
            self.0.push(data.iter().collect());
        }
    }
}

/// MFA alone on each `pool.bev`: one `mfa.out` per frame.
fn mfa_alone(cfg: &ModelConfig, blob: &[u8], bevs: &[Vec<f32>]) -> crn_core::Result<Vec<Vec<f32>>> {
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let blob = AlignedBuf::new(blob);
    let mut e = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut())?;
    let range = StageRange::new(Stage::Mfa, Stage::Mfa)?;
    let mut out = MfaOut(Vec::new());
    for b in bevs {
        let inputs = FrameInputs { pool_bev: Some(b), ..FrameInputs::default() };
        e.run(&inputs, range, &mut out)?;
    }
    Ok(out.0)
}

fn name(cfg: &ModelConfig, id: LayerId) -> String {
    layer_spec(cfg, id).name.to_string()
}

/// The target (cosine ≥ 0.99 at `mfa.out`) for the int8 MFA alone on the f32 run's
/// `pool.bev`, frame by frame; the int8 MFA ran (not the f32 values) and its output is exactly
/// its int8 grid, the temporal stack's input parameters.
#[test]
fn int8_mfa_alone_meets_the_cosine_target_on_its_grid() {
    let cfg = &TINY;
    let (a, q) = (f32_blob(cfg), int8_blob(cfg));
    let b = bevs(cfg, &a, 3);
    let (reference, got) = (mfa_alone(cfg, &a, &b).unwrap(), mfa_alone(cfg, &q, &b).unwrap());
    let aligned = checkpoint::AlignedBlob::new(&q);
    let blob = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let last = LayerId::MfaNorm2 { l: (cfg.mfa_layers - 1) as u8 };
    let grid = blob.qparams(&format!("{}.output", name(cfg, last))).unwrap();
    let stack = blob.qparams(&format!("{}.input", name(cfg, LayerId::TemporalReduce))).unwrap();
    assert_eq!(grid, stack);
    let mut worst = 1.0f64;
    for (f, (r, g)) in reference.iter().zip(&got).enumerate() {
        let c = compare_tensor(r, g, Some(f64::from(grid.scale))).unwrap();
        println!(
            "frame {f}: mfa.out rel L2 {:.3e} cosine {:.6} max abs {:.3e}",
            c.rel_l2, c.cosine, c.max_abs
        );
        let h = c.lsb.as_ref().unwrap();
        println!("  LSB histogram {:?} max {}", h.bins, h.max_lsb);
        worst = worst.min(c.cosine);
        assert!(c.cosine >= 0.99, "frame {f}: {c:?}");
        assert!(c.rel_l2 > 1e-2 && c.rel_l2 < 8e-2, "frame {f}: {c:?}");
        // Every value is (q − z)·s for an int8 q: the integer path's output, written as its grid.
        for &v in g {
            let k = (v / grid.scale).round() as i32 + grid.zero_point;
            assert!((-128..=127).contains(&k), "{v}");
            assert_eq!(((k - grid.zero_point) as f32 * grid.scale).to_bits(), v.to_bits(), "{v}");
        }
        // The f32 values are not on it.
        let off =
            r.iter().filter(|&&v| ((v / grid.scale).round() * grid.scale).to_bits() != v.to_bits()).count();
        assert!(off * 2 > r.len(), "{off}");
    }
    println!("worst frame cosine {worst:.6}");
    // Repeatable byte for byte.
    assert_eq!(mfa_alone(cfg, &q, &b).unwrap(), got);
}

/// `crn calibrate` records every tensor the int8 MFA layers need (the f32 path's observer), and
/// the blob holds every int8 MFA entry of §18 with the stated types.
#[test]
fn calibration_and_blob_hold_every_mfa_tensor() {
    for cfg in [&TINY, &TINY_SPARSE] {
        calibration_and_blob_hold_every_mfa_tensor_of(cfg);
    }
}

/// Dense (§18) or sparse (§18.1: the f32 sparse stage records the dense keys; value
/// projections without `.requant` / `.output`, a longer `norm_layers1.l.add`).
fn calibration_and_blob_hold_every_mfa_tensor_of(cfg: &ModelConfig) {
    let sparse = cfg.mfa_sparse();
    let a = f32_blob(cfg);
    let calib = calibrate_sequence(cfg, &a, &default_calibration_run(0), None).unwrap();
    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let blob = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let mut layers = 0;
    for id in layer_ids(cfg) {
        if !int8_mfa_layer(cfg, id) {
            continue;
        }
        layers += 1;
        let value = matches!(id, LayerId::MfaValueImg { .. } | LayerId::MfaValuePts { .. });
        let no_output = matches!(id, LayerId::MfaOffsets { .. }) || (sparse && value);
        let keys =
            if no_output { vec![input_key(cfg, id)] } else { vec![input_key(cfg, id), output_key(cfg, id)] };
        for key in keys {
            if key != Z_UNION {
                assert!(calib.tensors.iter().any(|t| t.name == key && t.count > 0), "{id:?}: {key}");
            }
        }
        if matches!(id, LayerId::MfaNormImg | LayerId::MfaNormPts) {
            // Z's two ranges (Z_UNION is their union): every cell, dense and sparse.
            let t = calib.tensors.iter().find(|t| t.name == name(cfg, id)).expect("Z range");
            let frames = default_calibration_run(0).frames;
            assert!(
                t.count as usize >= frames * cfg.context_channels * cfg.bev_cells(),
                "{id:?}: {}",
                t.count
            );
        }
        let n = name(cfg, id);
        let has = |suffix: &str| blob.find(&format!("{n}{suffix}")).map(|e| e.dtype);
        assert_eq!(has(".input"), Some(DType::I8), "{n}");
        match id {
            LayerId::MfaNormImg
            | LayerId::MfaNormPts
            | LayerId::MfaNorm1 { .. }
            | LayerId::MfaNorm2 { .. } => {
                assert_eq!(
                    (has(".table"), has(".output"), has(".weight")),
                    (Some(DType::I32), Some(DType::I8), None)
                );
                let add = matches!(id, LayerId::MfaNorm1 { .. } | LayerId::MfaNorm2 { .. });
                assert_eq!(has(".add").is_some(), add, "{n}");
                if matches!(id, LayerId::MfaNorm1 { .. }) {
                    let len = blob.find(&format!("{n}.add")).unwrap().data.len() / 4;
                    assert_eq!(len, if sparse { 5 + 2 * cfg.mfa_embed } else { 8 }, "{n}");
                }
                // LayerNorm inputs are a symmetric 16-bit grid.
                assert_eq!(blob.qparams(&format!("{n}.input")).unwrap().zero_point, 0);
            }
            _ => {
                let requant = if sparse && value { None } else { Some(DType::I32) };
                assert_eq!(
                    (has(".weight"), has(".bias"), has(".requant")),
                    (Some(DType::I8), Some(DType::I32), requant)
                );
                let offsets = matches!(id, LayerId::MfaOffsets { .. });
                assert_eq!(has(".output").is_none(), no_output, "{n}");
                let table = offsets || matches!(id, LayerId::MfaAttnWeights { .. });
                assert_eq!(has(".table").is_some(), table, "{n}");
            }
        }
    }
    assert_eq!(layers, 3 + 8 * cfg.mfa_layers);
    // The positional embeddings stay f16 (folded into the tables).
    let emb = name(cfg, LayerId::MfaRowEmbed);
    assert_eq!(blob.find(&format!("{emb}.weight")).map(|e| e.dtype), Some(DType::F16));
}

/// Layers that disagree on a zero point are `QuantChain`; a missing table or residual is a
/// missing weight; out-of-range numbers are quantization errors.
#[test]
fn int8_mfa_blob_consistency_is_checked() {
    let cfg = &TINY;
    let good = int8_blob(cfg);
    let b = vec![vec![0.3f32; cfg.bev_channels() * cfg.bev_cells()]];
    mfa_alone(cfg, &good, &b).expect("the converter's blob runs");
    let inputs = [
        LayerId::MfaOffsets { l: 1 },
        LayerId::MfaAttnWeights { l: 0 },
        LayerId::MfaInputProj,
        LayerId::MfaValuePts { l: 1 },
        LayerId::MfaFfn1 { l: 0 },
        LayerId::MfaFfn2 { l: 1 },
        LayerId::MfaNormImg,
        LayerId::MfaNorm1 { l: 1 },
    ];
    chain_and_table_checks(cfg, &good, &inputs, |bad| mfa_alone(cfg, bad, &b));
    let aligned = checkpoint::AlignedBlob::new(&good);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let zp = |n: &str| parsed.qparams(n).unwrap().zero_point;
    // The two halves of Z must share one grid.
    let out = format!("{}.output", name(cfg, LayerId::MfaNormPts));
    let bad = crn_tests::patched_zero_point(&good, &out, other(zp(&out)));
    assert_eq!(mfa_alone(cfg, &bad, &b).err(), Some(crn_core::Error::QuantChain));
    // mfa.out must be on the temporal stack's input grid.
    let last = format!("{}.output", name(cfg, LayerId::MfaNorm2 { l: (cfg.mfa_layers - 1) as u8 }));
    let bad = crn_tests::patched_zero_point(&good, &last, other(zp(&last)));
    assert_eq!(mfa_alone(cfg, &bad, &b).err(), Some(crn_core::Error::QuantChain));
    // An out-of-range zero point is rejected when the weights are read.
    let bad = crn_tests::patched_zero_point(&good, &last, 300);
    assert!(matches!(mfa_alone(cfg, &bad, &b), Err(crn_core::Error::Quant(_))));
}

/// A zero point other than `z` (both in range).
fn other(z: i32) -> i32 {
    if z == 0 {
        1
    } else {
        0
    }
}

/// The checks both MFA orders share: a changed `.input` zero point of each layer of `inputs`
/// breaks the chain (`QuantChain`), and renamed `.add` / `.table` entries of the first
/// layer's LN1 leave it without them (`WeightMissing`).
fn chain_and_table_checks<T: std::fmt::Debug>(
    cfg: &ModelConfig,
    good: &[u8],
    inputs: &[LayerId],
    run: impl Fn(&[u8]) -> crn_core::Result<T>,
) {
    let aligned = checkpoint::AlignedBlob::new(good);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let zp = |n: &str| parsed.qparams(n).unwrap().zero_point;
    for &id in inputs {
        let input = format!("{}.input", name(cfg, id));
        let bad = crn_tests::patched_zero_point(good, &input, other(zp(&input)));
        assert_eq!(run(&bad).err(), Some(crn_core::Error::QuantChain), "{input}");
    }
    for suffix in [".add", ".table"] {
        let n = format!("{}{suffix}", name(cfg, LayerId::MfaNorm1 { l: 0 }));
        let bad = crn_tests::renamed_entry(good, &n);
        assert_eq!(run(&bad).err(), Some(crn_core::Error::WeightMissing), "{n}");
    }
}

/// Random bytes in the int8 MFA tensors never panic: the run either completes or returns an
/// error.
#[test]
fn corrupted_int8_mfa_tensors_never_panic() {
    let cfg = &TINY;
    let good = int8_blob(cfg);
    let b = vec![synthetic_bev(cfg)];
    let regions: Vec<_> = crn_tests::blob_regions(&good)
        .into_iter()
        .filter(|r| r.name.starts_with("model.fuser.") && r.dtype != DType::F16 as u8)
        .collect();
    assert!(regions.len() > 60, "{}", regions.len());
    let (_, err) = crn_tests::corrupt_and_run(&good, &regions, 150, 0x2545_f491_4f6c_dd1d, |bad| {
        mfa_alone(cfg, bad, &b).is_ok()
    });
    assert!(err > 4, "corruption should often be caught ({err})");
}

fn synthetic_bev(cfg: &ModelConfig) -> Vec<f32> {
    (0..cfg.bev_channels() * cfg.bev_cells())
        .map(|i| ((i * 2_654_435_761) % 1000) as f32 / 250.0 - 2.0)
        .collect()
}

/// The int8 plan of a dense configuration holds Z, the value maps and `mfa.out` as int8 and
/// no f32 tile buffers; every arena stays within the f32 plan's.
#[test]
fn int8_plan_shrinks_the_mfa_buffers() {
    for cfg in [&TINY, &crn_core::config::CRN_R18] {
        let (f, q) = (plan(cfg), plan_for(cfg, Precision::Int8));
        for id in INT8_MFA_BUFFERS {
            assert_eq!(f.get(id).spec.bytes(), 4 * q.get(id).spec.bytes(), "{}", f.get(id).spec.name);
        }
        assert_eq!(q.get(BufferId::MfaTileHidden).spec.bytes(), 0);
        assert_eq!(q.get(BufferId::MfaOut).spec.bytes(), cfg.mfa_embed * cfg.bev_cells());
        assert!(q.arena_bytes < f.arena_bytes, "{}: {} vs {}", cfg.name, q.arena_bytes, f.arena_bytes);
        println!("{}: arena f32 {} int8 {}", cfg.name, f.arena_bytes, q.arena_bytes);
    }
    // Sparse (§18.1): the Z block cache and mfa.out are i8, the tile buffers and the block
    // scratch empty, the top-k list and slot map as in f32.
    for cfg in [&TINY_SPARSE, &crn_core::config::CRN_R18_ONE_CAMERA_SPARSE] {
        let (f, s) = (plan(cfg), plan_for(cfg, Precision::Int8));
        for id in [BufferId::MfaZ, BufferId::MfaOut] {
            assert_eq!(f.get(id).spec.bytes(), 4 * s.get(id).spec.bytes(), "{}", f.get(id).spec.name);
            assert!(s.get(id).spec.bytes() > 0);
        }
        for id in [BufferId::MfaZBlock, BufferId::MfaTileX, BufferId::MfaProjT, BufferId::MfaValueImg] {
            assert_eq!(s.get(id).spec.bytes(), 0, "{}", s.get(id).spec.name);
        }
        for id in [BufferId::MfaTopK, BufferId::MfaZSlot] {
            assert_eq!(s.get(id).spec, f.get(id).spec);
        }
        println!("{}: arena f32 {} int8 {}", cfg.name, f.arena_bytes, s.arena_bytes);
    }
}

/// `pool.bev` and `pool.confidence` of each frame of the f32 run of seed 0.
fn bevs_and_confidence(cfg: &ModelConfig, f32_blob: &[u8], frames: usize) -> Vec<(Vec<f32>, Vec<f32>)> {
    let run = SequenceRun { seed: 0, frames, images: true, to: Stage::Mfa };
    let out = run_sequence(cfg, f32_blob, &run, |_| {}).expect("run");
    out.iter().map(|f| (f.tensors["pool.bev"].clone(), f.tensors["pool.confidence"].clone())).collect()
}

/// Sparse MFA alone on each (`pool.bev`, `pool.confidence`): one `mfa.out` per frame.
fn sparse_alone(
    cfg: &ModelConfig,
    blob: &[u8],
    frames: &[(Vec<f32>, Vec<f32>)],
) -> crn_core::Result<Vec<Vec<f32>>> {
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let blob = AlignedBuf::new(blob);
    let mut e = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut())?;
    let range = StageRange::new(Stage::Mfa, Stage::Mfa)?;
    let mut out = MfaOut(Vec::new());
    for (b, c) in frames {
        let inputs = FrameInputs { pool_bev: Some(b), pool_confidence: Some(c), ..FrameInputs::default() };
        e.run(&inputs, range, &mut out)?;
    }
    Ok(out.0)
}

/// The selected cells of `conf` (the engine's rule, `stages::mfa::select_top_k`).
fn selected(cfg: &ModelConfig, conf: &[f32]) -> Vec<u32> {
    let mut top = vec![0u32; cfg.mfa_queries()];
    crn_core::stages::mfa::select_top_k(conf, &mut top).unwrap();
    top
}

/// Sparse MFA in an int8 model (§18.1): every MFA layer but the embeddings is int8 in the blob,
/// and the int8 sparse MFA alone on the f32 run's `pool.bev` / `pool.confidence` (so both select
/// the same queries) is close to the f32 sparse MFA, on its grid, zero at the cells not selected.
#[test]
fn sparse_int8_mfa_alone_is_close_to_the_f32_sparse_mfa() {
    let cfg = &TINY_SPARSE;
    let (a, q) = (f32_blob(cfg), int8_blob(cfg));
    let aligned = checkpoint::AlignedBlob::new(&q);
    let blob = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    assert_eq!(blob.precision(), Precision::Int8);
    let proj = name(cfg, LayerId::MfaInputProj);
    assert_eq!(blob.find(&format!("{proj}.weight")).map(|e| e.dtype), Some(DType::I8));
    // §18.1: the value projections have no requantization and no output grid.
    let v = name(cfg, LayerId::MfaValueImg { l: 0 });
    assert!(blob.find(&format!("{v}.requant")).is_none() && blob.find(&format!("{v}.output")).is_none());
    // The int8 model stores supplied inputs as f16 (as its f16 pool would): both runs get the
    // f16 values, so near-ties of pool.confidence select the same cells in both.
    let f16 = |v: &Vec<f32>| v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect::<Vec<f32>>();
    let frames: Vec<_> = bevs_and_confidence(cfg, &a, 3).iter().map(|(b, c)| (f16(b), f16(c))).collect();
    let (reference, got) = (sparse_alone(cfg, &a, &frames).unwrap(), sparse_alone(cfg, &q, &frames).unwrap());
    let last = LayerId::MfaNorm2 { l: (cfg.mfa_layers - 1) as u8 };
    let grid = blob.qparams(&format!("{}.output", name(cfg, last))).unwrap();
    let cells = cfg.bev_cells();
    let mut worst = (1.0f64, 0.0f64);
    for (f, ((r, g), (_, conf))) in reference.iter().zip(&got).zip(&frames).enumerate() {
        let c = compare_tensor(r, g, Some(f64::from(grid.scale))).unwrap();
        let h = c.lsb.as_ref().unwrap();
        println!(
            "frame {f}: sparse mfa.out rel L2 {:.3e} cosine {:.6} max abs {:.3e}, LSB {:?} max {}",
            c.rel_l2, c.cosine, c.max_abs, h.bins, h.max_lsb
        );
        worst = (worst.0.min(c.cosine), worst.1.max(c.rel_l2));
        // Measured (3 frames of seed 0): cosine 0.999420–0.999446, rel L2 3.33e-2–3.41e-2,
        // largest error 8 LSB (dense int8 MFA on `tiny`: 0.9984, 5.6 %, 27 LSB).
        assert!(c.cosine >= 0.999, "frame {f}: {c:?}");
        assert!(c.rel_l2 > 1e-2 && c.rel_l2 < 4.5e-2, "frame {f}: {c:?}");
        assert!(h.max_lsb <= 12, "frame {f}: {c:?}");
        let sel = selected(cfg, conf);
        let mut is_sel = vec![false; cells];
        for &s in &sel {
            is_sel[s as usize] = true;
        }
        for (k, (&gv, &rv)) in g.iter().zip(r).enumerate() {
            if !is_sel[k % cells] {
                assert_eq!((gv.to_bits(), rv.to_bits()), (0, 0), "cell {} not selected", k % cells);
            }
            let code = (gv / grid.scale).round() as i32 + grid.zero_point;
            assert!((-128..=127).contains(&code));
            assert_eq!(((code - grid.zero_point) as f32 * grid.scale).to_bits(), gv.to_bits(), "{gv}");
        }
    }
    println!("worst frame cosine {:.6}, rel L2 {:.3e}", worst.0, worst.1);
    assert_eq!(sparse_alone(cfg, &q, &frames).unwrap(), got);
    // A dense int8 blob is not a sparse one (same fingerprint): a typed error, not a panic.
    let dense = int8_blob(&TINY);
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let dense = AlignedBuf::new(&dense);
    assert!(matches!(
        Engine::new(cfg, dense.as_bytes(), arena.as_bytes_mut()).err(),
        Some(crn_core::Error::WeightShape | crn_core::Error::WeightMissing)
    ));
}

/// How close §18.1 is to §18: with top-k = every cell the sparse int8 MFA computes the dense
/// one's queries, on nearly the same grids (the f32 sparse stage then observes every cell, so
/// the two calibrations agree up to the f32 summation order of the two MFA orders: measured
/// 1 ulp in the output scale, same zero point), and differs mainly by the value maps' int8
/// rounding, which the sparse order never does.
#[test]
fn sparse_int8_mfa_with_every_cell_selected_is_near_the_dense_int8_mfa() {
    let dense = &TINY;
    let all = crn_core::config::with_top_k(&TINY, TINY.bev_cells());
    let (a, qd, qs) = (f32_blob(dense), int8_blob(dense), int8_blob(&all));
    let frames = bevs_and_confidence(&all, &f32_blob(&all), 2);
    let b: Vec<Vec<f32>> = frames.iter().map(|f| f.0.clone()).collect();
    let (d, s) = (mfa_alone(dense, &qd, &b).unwrap(), sparse_alone(&all, &qs, &frames).unwrap());
    let reference = mfa_alone(dense, &a, &b).unwrap();
    let aligned = checkpoint::AlignedBlob::new(&qd);
    let blob = blob::Blob::parse(aligned.as_bytes(), dense).unwrap();
    let last = LayerId::MfaNorm2 { l: (dense.mfa_layers - 1) as u8 };
    let grid = blob.qparams(&format!("{}.output", name(dense, last))).unwrap();
    let aligned_s = checkpoint::AlignedBlob::new(&qs);
    let blob_s = blob::Blob::parse(aligned_s.as_bytes(), &all).unwrap();
    let grid_s = blob_s.qparams(&format!("{}.output", name(&all, last))).unwrap();
    assert_eq!(grid_s.zero_point, grid.zero_point);
    assert!(((grid_s.scale - grid.scale) / grid.scale).abs() < 1e-6, "{grid_s:?} vs {grid:?}");
    for (f, ((dv, sv), r)) in d.iter().zip(&s).zip(&reference).enumerate() {
        let c = compare_tensor(dv, sv, Some(f64::from(grid.scale))).unwrap();
        let h = c.lsb.as_ref().unwrap();
        let (cd, cs) = (compare_tensor(r, dv, None).unwrap(), compare_tensor(r, sv, None).unwrap());
        println!(
            "frame {f}: sparse vs dense int8 rel L2 {:.3e} cosine {:.6} LSB {:?} max {}; vs f32: dense {:.3e}, sparse {:.3e}",
            c.rel_l2, c.cosine, h.bins, h.max_lsb, cd.rel_l2, cs.rel_l2
        );
        // Measured (2 frames of seed 0): sparse vs dense int8 cosine 0.999457 / 0.999476,
        // relative L2 3.29e-2 / 3.24e-2, at most 8 LSB; against the f32 dense MFA the sparse
        // int8 order is nearer (5.42e-2 / 5.34e-2) than the dense int8 one (5.60e-2 / 5.55e-2).
        assert!(c.cosine > 0.998 && c.rel_l2 > 0.0, "frame {f}: {c:?}");
        assert!(cs.rel_l2 < cd.rel_l2, "frame {f}: sparse {cs:?} dense {cd:?}");
    }
}

/// The int8 sparse MFA equals an independent integer evaluation of §18.1 (reference module
/// below: Z recomputed per cell without a cache, `S`, `β` and `P` in i128, the residual
/// rounding written out) byte for byte at a few selected queries, on the scene's `pool.bev`
/// with NaN, ±huge and empty cells.
#[test]
fn sparse_int8_mfa_equals_an_independent_integer_evaluation() {
    let cfg = &TINY_SPARSE;
    let (a, q) = (f32_blob(cfg), int8_blob(cfg));
    let mut frames = bevs_and_confidence(cfg, &a, 1);
    let cells = cfg.bev_cells();
    let sel = selected(cfg, &frames[0].1);
    let (b, _) = &mut frames[0];
    b[sel[0] as usize] = f32::NAN;
    b[cells + sel[1] as usize] = 1e9;
    b[3 * cells + sel[2] as usize] = -1e9;
    for ch in 0..cfg.bev_channels() {
        b[ch * cells + sel[3] as usize] = 0.0;
    }
    let got = sparse_alone(cfg, &q, &frames).unwrap();
    let aligned = checkpoint::AlignedBlob::new(&q);
    let blob = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let model =
        reference::Model { blob: &blob, cfg: *cfg, rule: crn_core::quant::RoundingRule::SingleRoundHalfUp };
    let stored: Vec<f32> = frames[0].0.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
    let n = sel.len();
    let queries: Vec<usize> = [0, 1, 2, 3, 4, n / 2, n - 2, n - 1].iter().map(|&k| sel[k] as usize).collect();
    let want = model.run_sparse(&stored, &queries);
    let last = blob
        .qparams(&format!("{}.output", name(cfg, LayerId::MfaNorm2 { l: cfg.mfa_layers as u8 - 1 })))
        .unwrap();
    let mut diff = 0;
    for (&qc, w) in queries.iter().zip(&want) {
        for (ch, &code) in w.iter().enumerate() {
            let g = got[0][ch * cells + qc];
            let wv = (code as i32 - last.zero_point) as f32 * last.scale;
            if g.to_bits() != wv.to_bits() {
                println!("cell {qc} ch {ch}: engine {g} reference {wv}");
                diff += 1;
            }
        }
    }
    assert_eq!(diff, 0, "{diff} values differ");
}

/// The lazy `mfa.z` cache changes cost, never values (§18.1 point 2): the int8 sparse MFA with
/// a cache of 4 or 5 blocks (flushing many times a frame) gives the bytes of the plan's cache
/// (every block of `tiny-sparse`, no flush), and a 1-block cache is a typed error or the same
/// bytes, never a panic.
#[test]
fn sparse_int8_z_cache_flushes_keep_the_bytes() {
    use crn_core::arena::Arena;
    use crn_core::stages::mfa::MfaDiag;
    use crn_core::stages::mfa_sparse_i8::run_with_z_slots;
    use crn_core::weights::ModelWeights;
    let cfg = &TINY_SPARSE;
    let (a, q) = (f32_blob(cfg), int8_blob(cfg));
    let frames = bevs_and_confidence(cfg, &a, 1);
    let (bev, conf) = &frames[0];
    let aligned = checkpoint::AlignedBlob::new(&q);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let w = ModelWeights::from_blob(cfg, &parsed).unwrap();
    let run = |slots: usize| -> crn_core::Result<(Vec<u8>, MfaDiag)> {
        let p = plan_for(cfg, Precision::Int8);
        let mut bytes = AlignedBuf::zeroed(p.arena_bytes);
        let mut arena = Arena::new(bytes.as_bytes_mut(), p)?;
        arena.f32(BufferId::PoolConfidence)?.copy_from_slice(conf);
        let mut diag = MfaDiag::default();
        run_with_z_slots(cfg, &w, &mut arena, Some(bev), &mut diag, slots)?;
        let [out] = arena.views([BufferId::MfaOut])?;
        Ok((out.to_vec(), diag))
    };
    let (full, d) = run(usize::MAX).unwrap();
    println!("plan cache: {d:?}");
    assert_eq!(d.z_flushes, 0);
    assert_eq!(d.queries as usize, cfg.mfa_queries());
    for slots in [4, 5] {
        let (got, ds) = run(slots).unwrap();
        println!("{slots} slots: {ds:?}");
        assert!(ds.z_flushes > 10 && ds.ln_cells > d.ln_cells, "{ds:?}");
        assert_eq!((ds.samples, ds.off_map), (d.samples, d.off_map));
        assert!(got == full, "{slots} slots: other bytes");
    }
    match run(1) {
        Ok((got, _)) => assert!(got == full),
        Err(e) => assert!(matches!(e, crn_core::Error::ShapeMismatch { .. }), "{e:?}"),
    }
}

/// Zero points, multipliers and shifts of the sparse blob are checked (`QuantChain`,
/// `RequantInvalid`), tables renamed or cut are `WeightMissing` / `WeightShape`, and random
/// bytes in the MFA tensors never panic.
#[test]
fn sparse_int8_mfa_blob_errors_are_typed() {
    let cfg = &TINY_SPARSE;
    let good = int8_blob(cfg);
    let frames = vec![(synthetic_bev(cfg), (0..cfg.bev_cells()).map(|i| (i % 7) as f32).collect::<Vec<_>>())];
    sparse_alone(cfg, &good, &frames).expect("the converter's blob runs");
    let inputs = [
        LayerId::MfaOffsets { l: 1 },
        LayerId::MfaAttnWeights { l: 0 },
        LayerId::MfaInputProj,
        LayerId::MfaValuePts { l: 1 },
        LayerId::MfaValueImg { l: 0 },
        LayerId::MfaFfn1 { l: 0 },
        LayerId::MfaNorm1 { l: 1 },
    ];
    chain_and_table_checks(cfg, &good, &inputs, |bad| sparse_alone(cfg, bad, &frames));
    let add = format!("{}.add", name(cfg, LayerId::MfaNorm1 { l: 0 }));
    let at = crn_tests::blob_entry(&good, &add).at;
    // (t, A_x, z_Z, z_x, z_y, A_img.., A_rad..): t > 62, A_x < 0, a negative row multiplier.
    for (k, v) in [(0usize, 63), (0, -1), (1, -5), (5 + 3, -1), (5 + cfg.mfa_embed + 1, i32::MIN)] {
        let bad = crn_tests::patched_i32(&good, at + 4 * k, v);
        assert_eq!(
            sparse_alone(cfg, &bad, &frames).err(),
            Some(crn_core::Error::Quant(crn_core::quant::QuantError::RequantInvalid)),
            "entry {k} = {v}"
        );
    }
    for k in [2usize, 3, 4] {
        let old = i32::from_le_bytes(good[at + 4 * k..at + 4 * k + 4].try_into().unwrap());
        let bad = crn_tests::patched_i32(&good, at + 4 * k, old + 1);
        assert_eq!(sparse_alone(cfg, &bad, &frames).err(), Some(crn_core::Error::QuantChain), "entry {k}");
    }
    let regions: Vec<_> = crn_tests::blob_regions(&good)
        .into_iter()
        .filter(|r| r.name.starts_with("model.fuser.") && r.dtype != DType::F16 as u8)
        .collect();
    assert!(regions.len() > 60, "{}", regions.len());
    let (_, err) = crn_tests::corrupt_and_run(&good, &regions, 150, 0x9e37_79b9_7f4a_7c15, |bad| {
        sparse_alone(cfg, bad, &frames).is_ok()
    });
    assert!(err > 4, "corruption should often be caught ({err})");
}

/// An independent integer evaluation of the int8 MFA written from `docs/int8-contract.md` §18
/// (own loops for the input quantization, LayerNorm, linear layers, softmax, corners and
/// residuals; only §3's `requantize` and §7's `rsqrt`, tested on their own, are crn-core's),
/// reading the blob's tensors. The engine's `mfa.out` equals it bit for bit.
mod reference {
    use crn_core::config::ModelConfig;
    use crn_core::quant::tables::rsqrt;
    use crn_core::quant::{requantize, QParams, Requant, RoundingRule};
    use crn_core::weights::blob::Blob;
    use crn_core::weights::manifest::{layer_spec, LayerId};

    pub struct Model<'b> {
        pub blob: &'b Blob<'b>,
        pub cfg: ModelConfig,
        pub rule: RoundingRule,
    }

    fn i32s(b: &[u8]) -> Vec<i32> {
        b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap())).collect()
    }

    impl Model<'_> {
        fn name(&self, id: LayerId, suffix: &str) -> String {
            format!("{}{suffix}", layer_spec(&self.cfg, id).name)
        }
        fn i32(&self, id: LayerId, suffix: &str) -> Vec<i32> {
            i32s(self.blob.find(&self.name(id, suffix)).unwrap().data)
        }
        fn q(&self, id: LayerId, suffix: &str) -> QParams {
            self.blob.qparams(&self.name(id, suffix)).unwrap()
        }

        /// §7 on a 16-bit input, then the affine.
        fn layer_norm(&self, id: LayerId, x: &[i64]) -> Vec<i8> {
            let t = self.i32(id, ".table");
            let c = x.len();
            let frac = t[0] as u32;
            let eps = (t[1] as u32 as u64) | ((t[2] as u32 as u64) << 32);
            let zy = self.q(id, ".output").zero_point as i64;
            let sum: i64 = x.iter().sum();
            let sq: i64 = x.iter().map(|v| v * v).sum();
            let v = (c as i64 * sq - sum * sum) as u64 + eps;
            let r = rsqrt(v);
            let (y, sh) = (r.mantissa as i64, r.shift);
            (0..c)
                .map(|i| {
                    let d = c as i64 * x[i] - sum;
                    let n = (d * y + (1i64 << (sh - 13))) >> (sh - 12);
                    let g = t[3 + i] as i64;
                    let b = ((t[3 + c + 2 * i + 1] as i64) << 32) | (t[3 + c + 2 * i] as u32 as i64);
                    let s = 12 + frac;
                    let out = (n * g + b + (1i64 << (s - 1))) >> s;
                    (out + zy).clamp(-128, 127) as i8
                })
                .collect()
        }

        /// Accumulators `bias + extra + Σ w·(x − z_x)` of a linear layer.
        fn acc(&self, id: LayerId, x: &[i8], extra: &[i32]) -> Vec<i32> {
            let w = self.blob.find(&self.name(id, ".weight")).unwrap().data;
            let bias = self.i32(id, ".bias");
            let zx = self.q(id, ".input").zero_point;
            let n = x.len();
            (0..bias.len())
                .map(|o| {
                    let mut a = bias[o] as i64 + extra.get(o).copied().unwrap_or(0) as i64;
                    for i in 0..n {
                        a += (w[o * n + i] as i8 as i64) * (x[i] as i64 - zx as i64);
                    }
                    i32::try_from(a).unwrap()
                })
                .collect()
        }

        fn rq(&self, id: LayerId) -> Vec<Requant> {
            self.i32(id, ".requant").chunks_exact(2).map(|p| Requant::new(p[0], p[1]).unwrap()).collect()
        }

        fn linear(&self, id: LayerId, x: &[i8], relu: bool, extra: &[i32]) -> Vec<i8> {
            let zy = self.q(id, ".output").zero_point;
            let rq = self.rq(id);
            self.acc(id, x, extra)
                .iter()
                .zip(&rq)
                .map(|(&a, &r)| {
                    let v = (requantize(a, r, self.rule) as i64 + zy as i64).clamp(-128, 127);
                    (if relu { v.max(zy as i64) } else { v }) as i8
                })
                .collect()
        }

        fn pos(&self, id: LayerId, i: usize, j: usize) -> Vec<i32> {
            let t = self.i32(id, ".table");
            let out = layer_spec(&self.cfg, id).out_ch;
            let (col, row) = (&t[j * out..(j + 1) * out], &t[(self.cfg.bev_x + i) * out..][..out]);
            col.iter().zip(row).map(|(a, b)| a + b).collect()
        }

        /// §6 on one row.
        fn softmax(exp: &[i32], q: &[i8]) -> Vec<u64> {
            let max = *q.iter().max().unwrap() as i32;
            let e: Vec<u64> = q.iter().map(|&v| exp[(max - v as i32) as usize] as u64).collect();
            let sum: u64 = e.iter().sum();
            let r = (1u64 << 53) / sum;
            e.iter().map(|&v| (v * r + (1 << 37)) >> 38).collect()
        }

        /// Z of cell `q`: §18 step 1 on its own (no cache).
        /// §8's Q.8 bilinear corners of the sample at (`wq`, `hq`) (Q.8 cells): each corner
        /// inside the `bx`×`by` grid with its Q0.16 weight; none if the sample is a whole cell
        /// or more outside.
        fn corners(wq: i64, hq: i64, bx: i64, by: i64) -> Vec<(usize, i64)> {
            if !(hq > -256 && wq > -256 && hq < 256 * by && wq < 256 * bx) {
                return Vec::new();
            }
            let (r0, c0, lh, lw) =
                (hq.div_euclid(256), wq.div_euclid(256), hq.rem_euclid(256), wq.rem_euclid(256));
            [
                (r0, c0, (256 - lh) * (256 - lw)),
                (r0, c0 + 1, (256 - lh) * lw),
                (r0 + 1, c0, lh * (256 - lw)),
                (r0 + 1, c0 + 1, lh * lw),
            ]
            .into_iter()
            .filter(|&(r, cc, _)| r >= 0 && cc >= 0 && r < by && cc < bx)
            .map(|(r, cc, wt)| ((r * bx + cc) as usize, wt))
            .collect()
        }

        /// Layer `l`'s requantized sampling offsets (Q.8 cells) and int8 attention logits of the
        /// query `x` at row `i`, column `j` (positional tables folded in).
        fn offsets_and_logits(&self, l: u8, x: &[i8], i: usize, j: usize) -> (Vec<i64>, Vec<i8>) {
            let (off_id, att_id) = (LayerId::MfaOffsets { l }, LayerId::MfaAttnWeights { l });
            let zl = self.q(att_id, ".output").zero_point as i64;
            let off = self
                .acc(off_id, x, &self.pos(off_id, i, j))
                .iter()
                .zip(&self.rq(off_id))
                .map(|(&a, &r)| requantize(a, r, self.rule) as i64)
                .collect();
            let logits = self
                .acc(att_id, x, &self.pos(att_id, i, j))
                .iter()
                .zip(&self.rq(att_id))
                .map(|(&a, &r)| (requantize(a, r, self.rule) as i64 + zl).clamp(-128, 127) as i8)
                .collect();
            (off, logits)
        }

        /// The rest of layer `l` after the attention residual `y` (LN1's 16-bit grid): LN1, the
        /// FFN, its residual add rounded once onto LN2's grid (`.add` = shift, multipliers, zero
        /// points), LN2.
        fn ffn_block(&self, l: u8, y: &[i64]) -> Vec<i8> {
            let add2 = self.i32(LayerId::MfaNorm2 { l }, ".add");
            let x1 = self.layer_norm(LayerId::MfaNorm1 { l }, y);
            let hid = self.linear(LayerId::MfaFfn1 { l }, &x1, true, &[]);
            let f = self.linear(LayerId::MfaFfn2 { l }, &hid, false, &[]);
            let y2: Vec<i64> = x1
                .iter()
                .zip(&f)
                .map(|(&a, &b)| {
                    let r = (a as i64 - add2[3] as i64) * add2[1] as i64
                        + (b as i64 - add2[4] as i64) * add2[2] as i64;
                    let r = if add2[0] == 0 { r } else { (r + (1i64 << (add2[0] - 1))) >> add2[0] };
                    r.clamp(-32767, 32767)
                })
                .collect();
            self.layer_norm(LayerId::MfaNorm2 { l }, &y2)
        }

        fn z_cell(&self, bev: &[f32], q: usize) -> Vec<i8> {
            let (c, cells) = (self.cfg.context_channels, self.cfg.bev_cells());
            let mut z = Vec::new();
            for (m, id) in [LayerId::MfaNormImg, LayerId::MfaNormPts].into_iter().enumerate() {
                let s = self.q(id, ".input").scale as f64;
                let v: Vec<i64> = (0..c)
                    .map(|ch| {
                        let f = bev[(m * c + ch) * cells + q] as f64;
                        if f.is_nan() {
                            0
                        } else {
                            (f / s + 0.5).floor().clamp(-32767.0, 32767.0) as i64
                        }
                    })
                    .collect();
                z.extend(self.layer_norm(id, &v));
            }
            z
        }

        /// §18.1 for the queries at `cells` (the final int8 codes of each), written from the
        /// contract: per head and modality `S[c] = Σ_k a_k·Σ_corners w·(Z − z_Z)`,
        /// `β = Σ_k a_k·mass_k`, `P[o] = b[o]·β + Σ_c W[o][c]·S[c]` (i128), then
        /// `⌊(P_img·A_img[o] + P_rad·A_rad[o] + dx·A_x·2^31 + 2^(t+30)) / 2^(t+31)⌋`.
        #[allow(clippy::needless_range_loop)] // the contract's index formulas, written out
        pub fn run_sparse(&self, bev: &[f32], cells: &[usize]) -> Vec<Vec<i8>> {
            let cfg = &self.cfg;
            let (c, e, heads, kp) = (cfg.context_channels, cfg.mfa_embed, cfg.mfa_heads, cfg.mfa_points);
            let (bx, by, hd, mk) =
                (cfg.bev_x as i64, cfg.bev_y as i64, cfg.mfa_head_dim(), 2 * cfg.mfa_points);
            let zz = self.q(LayerId::MfaNormImg, ".output").zero_point as i64;
            let mut out = Vec::new();
            for &q in cells {
                let mut x = self.linear(LayerId::MfaInputProj, &self.z_cell(bev, q), false, &[]);
                let (i, j) = ((q / cfg.bev_x) as i64, (q % cfg.bev_x) as i64);
                for l in 0..cfg.mfa_layers as u8 {
                    let ids = [LayerId::MfaValueImg { l }, LayerId::MfaValuePts { l }];
                    let (off_id, att_id) = (LayerId::MfaOffsets { l }, LayerId::MfaAttnWeights { l });
                    let exp =
                        self.i32(att_id, ".table")[(cfg.bev_x + cfg.bev_y) * cfg.mfa_logits()..].to_vec();
                    let add1 = self.i32(LayerId::MfaNorm1 { l }, ".add");
                    let zx = self.q(off_id, ".input").zero_point as i64;
                    let (off, logits) = self.offsets_and_logits(l, &x, i as usize, j as usize);
                    let mut y = vec![0i64; e];
                    for h in 0..heads {
                        let a = Self::softmax(&exp, &logits[h * mk..(h + 1) * mk]);
                        let mut p = [vec![0i128; hd], vec![0i128; hd]];
                        for m in 0..2 {
                            let (mut sum, mut beta) = (vec![0i128; c], 0i128);
                            for k in 0..kp {
                                let pt = m * kp + k;
                                let o = 2 * (h * mk + pt);
                                let (wq, hq) = (256 * j + off[o], 256 * i + off[o + 1]);
                                for (cell, wt) in Self::corners(wq, hq, bx, by) {
                                    let zc = self.z_cell(bev, cell);
                                    for ch in 0..c {
                                        let d = zc[m * c + ch] as i64 - zz;
                                        sum[ch] += (a[pt] as i64 * wt * d) as i128;
                                    }
                                    beta += (a[pt] as i64 * wt) as i128;
                                }
                            }
                            let w = self.blob.find(&self.name(ids[m], ".weight")).unwrap().data;
                            let bias = self.i32(ids[m], ".bias");
                            for oo in 0..hd {
                                let o = h * hd + oo;
                                let mut acc = bias[o] as i128 * beta;
                                for ch in 0..c {
                                    acc += (w[o * c + ch] as i8 as i128) * sum[ch];
                                }
                                p[m][oo] = acc;
                            }
                        }
                        let t = add1[0] as u32 + 31;
                        for oo in 0..hd {
                            let o = h * hd + oo;
                            let dx = x[o] as i128 - zx as i128;
                            let r = p[0][oo] * add1[5 + o] as i128
                                + p[1][oo] * add1[5 + e + o] as i128
                                + dx * add1[1] as i128 * (1i128 << 31);
                            y[o] = ((r + (1i128 << (t - 1))) >> t).clamp(-32767, 32767) as i64;
                        }
                    }
                    x = self.ffn_block(l, &y);
                }
                out.push(x);
            }
            out
        }

        /// mfa.out (feature-major f32 grid values) for `bev`.
        pub fn run(&self, bev: &[f32]) -> Vec<f32> {
            let cfg = &self.cfg;
            let (c, cells, e, heads, kp) =
                (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed, cfg.mfa_heads, cfg.mfa_points);
            let (bx, by, hd, mk) =
                (cfg.bev_x as i64, cfg.bev_y as i64, cfg.mfa_head_dim(), 2 * cfg.mfa_points);
            let mut z = vec![Vec::new(); cells];
            let mut x = vec![Vec::new(); cells];
            for q in 0..cells {
                z[q] = self.z_cell(bev, q);
                x[q] = self.linear(LayerId::MfaInputProj, &z[q], false, &[]);
            }
            for l in 0..cfg.mfa_layers as u8 {
                let ids = [LayerId::MfaValueImg { l }, LayerId::MfaValuePts { l }];
                let v: Vec<Vec<Vec<i8>>> = ids
                    .iter()
                    .enumerate()
                    .map(|(m, &id)| {
                        (0..cells).map(|q| self.linear(id, &z[q][m * c..(m + 1) * c], false, &[])).collect()
                    })
                    .collect();
                let zv = ids.map(|id| self.q(id, ".output").zero_point as i64);
                let (off_id, att_id) = (LayerId::MfaOffsets { l }, LayerId::MfaAttnWeights { l });
                let exp = self.i32(att_id, ".table")[(cfg.bev_x + cfg.bev_y) * cfg.mfa_logits()..].to_vec();
                let add1 = self.i32(LayerId::MfaNorm1 { l }, ".add");
                let zx = self.q(off_id, ".input").zero_point as i64;
                let mut next = x.clone();
                for q in 0..cells {
                    let (i, j) = ((q / cfg.bev_x) as i64, (q % cfg.bev_x) as i64);
                    let xq = &x[q];
                    let (off, logits) = self.offsets_and_logits(l, xq, i as usize, j as usize);
                    let mut y = vec![0i64; e];
                    for h in 0..heads {
                        let a = Self::softmax(&exp, &logits[h * mk..(h + 1) * mk]);
                        let mut s = [vec![0i128; hd], vec![0i128; hd]];
                        for m in 0..2 {
                            for k in 0..kp {
                                let p = m * kp + k;
                                let o = 2 * (h * mk + p);
                                let (wq, hq) = (256 * j + off[o], 256 * i + off[o + 1]);
                                for (cell, wt) in Self::corners(wq, hq, bx, by) {
                                    for ch in 0..hd {
                                        let val = v[m][cell][h * hd + ch] as i64 - zv[m];
                                        s[m][ch] += (a[p] as i64 * wt * val) as i128;
                                    }
                                }
                            }
                        }
                        let t = add1[0] as u32 + 31;
                        for ch in 0..hd {
                            let dx = xq[h * hd + ch] as i128 - zx as i128;
                            let r = s[0][ch] * add1[1] as i128
                                + s[1][ch] * add1[2] as i128
                                + dx * add1[3] as i128 * (1i128 << 31);
                            y[h * hd + ch] = ((r + (1i128 << (t - 1))) >> t).clamp(-32767, 32767) as i64;
                        }
                    }
                    next[q] = self.ffn_block(l, &y);
                }
                x = next;
            }
            let last = self.q(LayerId::MfaNorm2 { l: cfg.mfa_layers as u8 - 1 }, ".output");
            let mut out = vec![0f32; e * cells];
            for q in 0..cells {
                for ch in 0..e {
                    out[ch * cells + q] = (x[q][ch] as i32 - last.zero_point) as f32 * last.scale;
                }
            }
            out
        }
    }
}

#[test]
fn int8_mfa_equals_an_independent_integer_evaluation_bit_for_bit() {
    let cfg = &TINY;
    let (a, q) = (f32_blob(cfg), int8_blob(cfg));
    let mut b = bevs(cfg, &a, 1);
    // A few NaNs, huge values and an empty cell on top of the scene's pool.bev.
    let cells = cfg.bev_cells();
    b[0][5] = f32::NAN;
    b[0][cells + 17] = 1e9;
    b[0][3 * cells + 40] = -1e9;
    for ch in 0..cfg.bev_channels() {
        b[0][ch * cells + 99] = 0.0;
    }
    let got = mfa_alone(cfg, &q, &b).unwrap();
    let aligned = checkpoint::AlignedBlob::new(&q);
    let blob = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let model =
        reference::Model { blob: &blob, cfg: *cfg, rule: crn_core::quant::RoundingRule::SingleRoundHalfUp };
    // The engine stores a supplied pool.bev as the f16 pool would (f16 values).
    let stored: Vec<f32> = b[0].iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
    let want = model.run(&stored);
    assert_eq!(got[0].len(), want.len());
    let diff = got[0].iter().zip(&want).filter(|(g, w)| g.to_bits() != w.to_bits()).count();
    for (k, (g, w)) in
        got[0].iter().zip(&want).enumerate().filter(|(_, (g, w))| g.to_bits() != w.to_bits()).take(12)
    {
        println!("ch {} cell {}: engine {g} reference {w}", k / cells, k % cells);
    }
    assert_eq!(diff, 0, "{diff} of {} values differ", want.len());
}
