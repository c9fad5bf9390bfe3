//! The int8 MFA (`docs/int8-contract.md` §18) against the f32 MFA on the same `pool.bev`: the
//! issue's cosine target at `mfa.out`, the integer grid of its output, repeatability, what
//! calibration records, blob consistency (`Error::QuantChain`), corrupted blobs, the int8 plan's
//! MFA buffers, and sparse MFA staying f16 in an int8 model.

use crn_core::config::{ModelConfig, TINY, TINY_SPARSE};
use crn_core::pipeline::{Engine, FrameInputs, Observer, Stage, StageRange, TensorName};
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
    fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: &[f32]) {
        if name == TensorName::MfaOut {
            self.0.push(data.to_vec());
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
    let cfg = &TINY;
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
        let offsets = matches!(id, LayerId::MfaOffsets { .. });
        let keys =
            if offsets { vec![input_key(cfg, id)] } else { vec![input_key(cfg, id), output_key(cfg, id)] };
        for key in keys {
            if key != Z_UNION {
                assert!(calib.tensors.iter().any(|t| t.name == key && t.count > 0), "{id:?}: {key}");
            }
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
                // LayerNorm inputs are a symmetric 16-bit grid.
                assert_eq!(blob.qparams(&format!("{n}.input")).unwrap().zero_point, 0);
            }
            _ => {
                assert_eq!(
                    (has(".weight"), has(".bias"), has(".requant")),
                    (Some(DType::I8), Some(DType::I32), Some(DType::I32))
                );
                let offsets = matches!(id, LayerId::MfaOffsets { .. });
                assert_eq!(has(".output").is_none(), offsets, "{n}");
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

fn entry_base(bytes: &[u8], name: &str) -> usize {
    let count = u32::from_le_bytes(bytes[28..32].try_into().unwrap()) as usize;
    (0..count)
        .map(|i| 64 + 160 * i)
        .find(|&base| {
            let n = &bytes[base..base + 96];
            let len = n.iter().position(|&c| c == 0).unwrap_or(96);
            &n[..len] == name.as_bytes()
        })
        .unwrap_or_else(|| panic!("no entry {name}"))
}

fn patch_zero_point(bytes: &[u8], name: &str, zp: i32) -> Vec<u8> {
    let mut bad = bytes.to_vec();
    let at = entry_base(&bad, name) + blob::entry::ZERO_POINT;
    bad[at..at + 4].copy_from_slice(&zp.to_le_bytes());
    checkpoint::reseal(&mut bad);
    bad
}

/// Layers that disagree on a zero point are `QuantChain`; a missing table or residual is a
/// missing weight; out-of-range numbers are quantization errors.
#[test]
fn int8_mfa_blob_consistency_is_checked() {
    let cfg = &TINY;
    let good = int8_blob(cfg);
    let b = vec![vec![0.3f32; cfg.bev_channels() * cfg.bev_cells()]];
    mfa_alone(cfg, &good, &b).expect("the converter's blob runs");
    let aligned = checkpoint::AlignedBlob::new(&good);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    let zp = |n: &str| parsed.qparams(n).unwrap().zero_point;
    let other = |z: i32| if z == 0 { 1 } else { 0 };
    for id in [
        LayerId::MfaOffsets { l: 1 },
        LayerId::MfaAttnWeights { l: 0 },
        LayerId::MfaInputProj,
        LayerId::MfaValuePts { l: 1 },
        LayerId::MfaFfn1 { l: 0 },
        LayerId::MfaFfn2 { l: 1 },
        LayerId::MfaNormImg,
        LayerId::MfaNorm1 { l: 1 },
    ] {
        let input = format!("{}.input", name(cfg, id));
        let bad = patch_zero_point(&good, &input, other(zp(&input)));
        assert_eq!(mfa_alone(cfg, &bad, &b).err(), Some(crn_core::Error::QuantChain), "{input}");
    }
    // The two halves of Z must share one grid.
    let out = format!("{}.output", name(cfg, LayerId::MfaNormPts));
    let bad = patch_zero_point(&good, &out, other(zp(&out)));
    assert_eq!(mfa_alone(cfg, &bad, &b).err(), Some(crn_core::Error::QuantChain));
    // mfa.out must be on the temporal stack's input grid.
    let last = format!("{}.output", name(cfg, LayerId::MfaNorm2 { l: (cfg.mfa_layers - 1) as u8 }));
    let bad = patch_zero_point(&good, &last, other(zp(&last)));
    assert_eq!(mfa_alone(cfg, &bad, &b).err(), Some(crn_core::Error::QuantChain));
    // An out-of-range zero point is rejected when the weights are read.
    let bad = patch_zero_point(&good, &last, 300);
    assert!(matches!(mfa_alone(cfg, &bad, &b), Err(crn_core::Error::Quant(_))));
    // Renamed tables leave the layer without them.
    for suffix in [".add", ".table"] {
        let mut bad = good.clone();
        let n = format!("{}{suffix}", name(cfg, LayerId::MfaNorm1 { l: 0 }));
        let at = entry_base(&bad, &n) + n.len() - 1;
        bad[at] = b'X';
        checkpoint::reseal(&mut bad);
        assert_eq!(mfa_alone(cfg, &bad, &b).err(), Some(crn_core::Error::WeightMissing), "{n}");
    }
}

/// Random bytes in the int8 MFA tensors never panic: the run either completes or returns an
/// error.
#[test]
fn corrupted_int8_mfa_tensors_never_panic() {
    let cfg = &TINY;
    let good = int8_blob(cfg);
    let b = vec![synthetic_bev(cfg)];
    let count = u32::from_le_bytes(good[28..32].try_into().unwrap()) as usize;
    let mut regions = Vec::new();
    for i in 0..count {
        let base = 64 + 160 * i;
        let n = String::from_utf8_lossy(&good[base..base + 96]).trim_end_matches('\0').to_string();
        let dtype = good[base + 96];
        if n.starts_with("model.fuser.") && dtype != DType::F16 as u8 {
            let at = u32::from_le_bytes(good[base + 116..base + 120].try_into().unwrap()) as usize;
            let len = u32::from_le_bytes(good[base + 120..base + 124].try_into().unwrap()) as usize;
            regions.push((n, at, len));
        }
    }
    assert!(regions.len() > 60, "{}", regions.len());
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut ok, mut err) = (0, 0);
    for _ in 0..150 {
        let (_, at, len) = &regions[next() as usize % regions.len()];
        let mut bad = good.clone();
        let i = at + next() as usize % len.max(&1);
        bad[i] = match next() % 4 {
            0 => 0x80,
            1 => 0x7f,
            2 => 0xff,
            _ => next() as u8,
        };
        checkpoint::reseal(&mut bad);
        match mfa_alone(cfg, &bad, &b) {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    println!("{ok} corrupted blobs ran, {err} were rejected with an error");
    assert!(err > 4, "corruption should often be caught ({err})");
}

fn synthetic_bev(cfg: &ModelConfig) -> Vec<f32> {
    (0..cfg.bev_channels() * cfg.bev_cells())
        .map(|i| ((i * 2_654_435_761) % 1000) as f32 / 250.0 - 2.0)
        .collect()
}

/// The int8 plan of a dense configuration holds Z and the value maps as int8 and no f32 tile
/// buffers; every arena stays within the f32 plan's.
#[test]
fn int8_plan_shrinks_the_mfa_buffers() {
    for cfg in [&TINY, &crn_core::config::CRN_R18] {
        let (f, q) = (plan(cfg), plan_for(cfg, Precision::Int8));
        for id in INT8_MFA_BUFFERS {
            assert_eq!(f.get(id).spec.bytes(), 4 * q.get(id).spec.bytes(), "{}", f.get(id).spec.name);
        }
        assert_eq!(q.get(BufferId::MfaTileHidden).spec.bytes(), 0);
        assert_eq!(q.get(BufferId::MfaOut).spec.bytes(), f.get(BufferId::MfaOut).spec.bytes());
        assert!(q.arena_bytes < f.arena_bytes, "{}: {} vs {}", cfg.name, q.arena_bytes, f.arena_bytes);
        println!("{}: arena f32 {} int8 {}", cfg.name, f.arena_bytes, q.arena_bytes);
    }
    // Sparse keeps its f32 MFA buffers (sparse MFA runs f16 in an int8 model).
    let s = plan_for(&TINY_SPARSE, Precision::Int8);
    assert_eq!(s.get(BufferId::MfaZ).spec, plan(&TINY_SPARSE).get(BufferId::MfaZ).spec);
}

/// Sparse MFA stays f16 inside an int8 model (mixed precision, §18): its layers are f16 in the
/// blob and it runs, close to the f32 sparse MFA.
#[test]
fn sparse_mfa_stays_f16_in_an_int8_model() {
    let cfg = &TINY_SPARSE;
    let (a, q) = (f32_blob(cfg), int8_blob(cfg));
    let aligned = checkpoint::AlignedBlob::new(&q);
    let blob = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    assert_eq!(blob.precision(), Precision::Int8);
    let proj = name(cfg, LayerId::MfaInputProj);
    assert_eq!(blob.find(&format!("{proj}.weight")).map(|e| e.dtype), Some(DType::F16));
    let run = SequenceRun { seed: 0, frames: 2, images: true, to: Stage::Mfa };
    let (r, g) = (run_sequence(cfg, &a, &run, |_| {}).unwrap(), run_sequence(cfg, &q, &run, |_| {}).unwrap());
    for (x, y) in r.iter().zip(&g) {
        let c = compare_tensor(&x.tensors["mfa.out"], &y.tensors["mfa.out"], None).unwrap();
        println!("sparse mfa.out in the int8 model: rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
        // End to end from the images: the int8 backbone's error moves some of the top-k
        // selection (measured cosine 0.9958).
        assert!(c.cosine > 0.99, "{c:?}");
    }
    // A dense int8 blob is not a sparse one: loading it for the sparse configuration (same
    // fingerprint) is a typed error, not a panic.
    let dense = int8_blob(&TINY);
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let dense = AlignedBuf::new(&dense);
    assert!(Engine::new(cfg, dense.as_bytes(), arena.as_bytes_mut()).is_err());
}
