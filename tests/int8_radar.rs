//! The int8 radar stream (`docs/int8-contract.md` §19) against the f32 radar stream: both run
//! alone (Radar → Radar) on the radar points of the synthetic sequence (tiny, seed 0; the int8
//! blob is calibrated by default on seed 1), layer by layer through the observer; an
//! independent integer evaluation written from §19 (PFN, scatter, SECOND's first conv, the
//! occupancy table), the int8 plan's radar buffers, the zero-point chain and corrupted blobs.

use crn_core::config::{ModelConfig, TINY};
use crn_core::pipeline::{Engine, FrameInputs, Stage, StageRange};
use crn_core::plan::{plan, plan_for, BufferId, DType, INT8_RADAR_BUFFERS};
use crn_core::quant::QParams;
use crn_core::stages::head::layer_name;
use crn_core::stages::radar::int8::{CANVAS_NAME, PILLAR_COORDS_NAME};
use crn_core::stages::radar::PFN_INPUT_NAME;
use crn_core::weights::blob::{self, Precision};
use crn_core::weights::manifest::LayerId;
use crn_core::Error;
use crn_harness::checkpoint;
use crn_harness::fidelity::compare_tensor;
use crn_harness::scene::{synthetic_sequence, SequenceFrame};
use crn_tests::{
    blob_entry, blob_regions, corrupt_and_run, f32_blob, int8_blob, patched_i32, patched_zero_point,
    renamed_entry, LayerCollector,
};

/// The radar stream of `blob` alone (Radar → Radar) on each frame's points.
fn run_radar(cfg: &ModelConfig, blob: &[u8], frames: &[SequenceFrame]) -> crn_core::Result<LayerCollector> {
    let aligned = checkpoint::AlignedBlob::new(blob);
    let mut arena = crn_harness::aligned::AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut e = Engine::new(cfg, aligned.as_bytes(), arena.as_bytes_mut())?;
    e.set_calibration(&frames[0].scene.calib)?;
    let range = StageRange::new(Stage::Radar, Stage::Radar)?;
    let mut c = LayerCollector::default();
    for f in frames {
        let inputs = FrameInputs { radar_points: Some(&f.scene.radar_points), ..FrameInputs::default() };
        e.run(&inputs, range, &mut c)?;
    }
    Ok(c)
}

fn radar_layers(cfg: &ModelConfig) -> Vec<LayerId> {
    crn_core::weights::manifest::layer_ids(cfg)
        .into_iter()
        .filter(|&id| crn_core::weights::model::int8_radar_layer(id))
        .collect()
}

/// The int8 radar stream alone against the f32 one on the same points: layer by layer
/// (printed), and `radar.context` / `radar.occupancy` within bounds set from the measured
/// values.
#[test]
fn int8_radar_alone_against_f32() {
    let cfg = &TINY;
    let frames = synthetic_sequence(cfg, 0, 3);
    let reference = run_radar(cfg, &f32_blob(cfg), &frames).expect("f32 radar");
    let q = run_radar(cfg, &int8_blob(cfg), &frames).expect("int8 radar");
    for id in radar_layers(cfg) {
        let name = layer_name(cfg, id);
        let Some((data, p)) = q.int8_all(&name) else { continue };
        let r = reference.f32_all(&name);
        if r.len() != data.len() {
            continue; // PFN1: the f32 path observes the per-pillar maxima
        }
        let c = compare_tensor(&r, &data, Some(f64::from(p.scale))).expect("compare");
        // The layer's own rounding: the f32 output rounded onto its int8 grid.
        let own: Vec<f32> = r.iter().map(|&v| p.dequantize(p.quantize(v)) as f32).collect();
        let own = compare_tensor(&r, &own, None).expect("compare").rel_l2;
        println!("{name:<52} rel L2 {:.3e} cosine {:.6} own rounding {own:.2e}", c.rel_l2, c.cosine);
    }
    // The boundary quantization alone: the PFN input on its one per-tensor grid, all eight
    // features and each (du, dd, dz, rcs_n, spd_n, du, dd, dz).
    let input = q.f32_all(PFN_INPUT_NAME);
    assert_eq!(input, reference.f32_all(PFN_INPUT_NAME), "both runs read the same PFN input");
    let q8 = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q8);
    let p = blob::Blob::parse(aligned.as_bytes(), cfg)
        .unwrap()
        .qparams(&format!("{}.input", layer_name(cfg, LayerId::Pfn { i: 0 })))
        .unwrap();
    let own: Vec<f32> = input.iter().map(|&v| p.dequantize(p.quantize(v)) as f32).collect();
    let c = compare_tensor(&input, &own, None).expect("compare");
    print!("PFN input on its grid (step {:.4}): rel L2 {:.3e}; per feature", p.scale, c.rel_l2);
    for k in 0..8 {
        let col = |v: &[f32]| v.iter().skip(k).step_by(8).copied().collect::<Vec<f32>>();
        match compare_tensor(&col(&input), &col(&own), None) {
            Some(c) if c.ref_norm > 0.0 => print!(" {:.2e}", c.rel_l2),
            _ => print!(" —"),
        }
    }
    println!();
    // Measured (tiny, seed 0, 3 frames): radar.context rel L2 4.993e-2, cosine 0.998757;
    // radar.occupancy rel L2 1.169e-2, cosine 0.999932. Bounds about 1.5× the errors (1 − cosine).
    let bounds = [("radar.context", 7.5e-2, 0.998), ("radar.occupancy", 1.8e-2, 0.99989)];
    for (name, bound_rel, bound_cos) in bounds {
        let c = compare_tensor(&reference.stages[name], &q.stages[name], None).expect("compare");
        println!("{name:<15} rel L2 {:.3e} cosine {:.6} max abs {:.3e}", c.rel_l2, c.cosine, c.max_abs);
        assert!(c.rel_l2 < bound_rel && c.cosine > bound_cos, "{name}: {c:?}");
        // Not the f32 values: the int8 stream ran.
        assert!(c.rel_l2 > 1e-4, "{name}: {c:?}");
    }
}

/// `round_half_up(acc · M · 2^−(31+shift))` of §3 (single rounding), written out in i128.
fn requant(acc: i64, m: i32, shift: i32) -> i64 {
    let t = 31 + shift;
    let p = i128::from(acc) * i128::from(m);
    let r = if t == 0 { p } else { (p + (1i128 << (t - 1))) >> t };
    r.clamp(i128::from(i32::MIN), i128::from(i32::MAX)) as i64
}

/// One int8 layer's numbers read from the blob.
struct Layer {
    w: Vec<i8>,
    b: Vec<i32>,
    rq: Vec<i32>,
    input: QParams,
    output: QParams,
}

fn layer(b: &blob::Blob<'_>, cfg: &ModelConfig, id: LayerId, shape: &[usize]) -> Layer {
    let n = layer_name(cfg, id);
    let out = shape[0];
    Layer {
        w: b.i8(&format!("{n}.weight"), shape).unwrap().to_vec(),
        b: b.i32(&format!("{n}.bias"), &[out]).unwrap().to_vec(),
        rq: b.i32(&format!("{n}.requant"), &[out, 2]).unwrap().to_vec(),
        input: b.qparams(&format!("{n}.input")).unwrap(),
        output: b.qparams(&format!("{n}.output")).unwrap(),
    }
}

impl Layer {
    /// Output channel `o` from its accumulator: requantized, `+ z_y`, clamped, ReLU at `z_y`.
    fn out(&self, o: usize, acc: i64) -> i8 {
        let z = i64::from(self.output.zero_point);
        (requant(acc, self.rq[2 * o], self.rq[2 * o + 1]) + z).clamp(z, 127) as i8
    }
    /// `relu(W·(x − z_x) + b)`, §19's PFN linear.
    fn linear(&self, x: &[i8]) -> Vec<i8> {
        let zx = i64::from(self.input.zero_point);
        (0..self.b.len())
            .map(|o| {
                let acc = i64::from(self.b[o])
                    + x.iter()
                        .enumerate()
                        .map(|(i, &v)| i64::from(self.w[o * x.len() + i]) * (i64::from(v) - zx))
                        .sum::<i64>();
                self.out(o, acc)
            })
            .collect()
    }
}

/// The int8 stream's PFN, scatter, SECOND's first conv and the occupancy table equal an
/// independent evaluation written from §19 (f64 input quantization, i64 accumulators, the
/// single-rounding requantization, reflect padding), byte for byte, on every camera of one
/// frame.
#[test]
fn int8_radar_matches_an_independent_evaluation() {
    let cfg = &TINY;
    let frames = synthetic_sequence(cfg, 0, 1);
    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    assert_eq!(b.rounding(), blob::Rounding::SingleTiesUp);
    let run = run_radar(cfg, &q, &frames).expect("int8 radar");
    let (slots, c0, c1) = (cfg.max_points_per_pillar, cfg.pfn_channels[0], cfg.pfn_channels[1]);
    let pfn1 = layer(&b, cfg, LayerId::Pfn { i: 0 }, &[c0, 8]);
    let pfn2 = layer(&b, cfg, LayerId::Pfn { i: 1 }, &[c1, 2 * c0]);
    let s00 = LayerId::Second { stage: 0, conv: 0 };
    let sc0 = cfg.second_channels[0];
    let conv = layer(&b, cfg, s00, &[sc0, c1, 3, 3]);
    let (rows, cols) = (cfg.radar_rows(), cfg.radar_cols());
    let (mut pillars_total, mut nonzero) = (0, 0);
    for cam in 0..cfg.cameras {
        let input = &run.f32[&(PFN_INPUT_NAME.to_string(), cam)];
        let coords = &run.f32[&(PILLAR_COORDS_NAME.to_string(), cam)];
        let features = &run.int8[&(layer_name(cfg, LayerId::Pfn { i: 1 }).to_string(), cam)].0;
        let pillars = coords.len() / 2;
        assert_eq!((input.len(), features.len()), (pillars * slots * 8, pillars * c1));
        pillars_total += pillars;
        // PFN: quantize (f64 division, ties up), PFN1, max, [x | max], PFN2, max.
        let quant = |x: f32| {
            let p = pfn1.input;
            ((f64::from(x) / f64::from(p.scale) + 0.5).floor() as i64 + i64::from(p.zero_point))
                .clamp(-128, 127) as i8
        };
        let mut mine = Vec::new();
        for p in 0..pillars {
            let xs: Vec<Vec<i8>> = (0..slots)
                .map(|s| {
                    let f: Vec<i8> = input[(p * slots + s) * 8..(p * slots + s + 1) * 8]
                        .iter()
                        .map(|&v| quant(v))
                        .collect();
                    pfn1.linear(&f)
                })
                .collect();
            let m: Vec<i8> = (0..c0).map(|c| xs.iter().map(|x| x[c]).max().unwrap()).collect();
            let ys: Vec<Vec<i8>> = xs.iter().map(|x| pfn2.linear(&[x.clone(), m.clone()].concat())).collect();
            mine.extend((0..c1).map(|c| ys.iter().map(|y| y[c]).max().unwrap()));
        }
        assert_eq!(&mine, features, "camera {cam}: PFN");
        nonzero += mine.iter().filter(|&&v| v as i32 != pfn2.output.zero_point).count();
        // Scatter: empty cells hold PFN2's zero point.
        let mut canvas = vec![pfn2.output.zero_point as i8; c1 * rows * cols];
        for (p, rc) in coords.chunks_exact(2).enumerate() {
            let cell = rc[0] as usize * cols + rc[1] as usize;
            for c in 0..c1 {
                canvas[c * rows * cols + cell] = mine[p * c1 + c];
            }
        }
        let engine_canvas = &run.int8[&(CANVAS_NAME.to_string(), cam)].0;
        assert_eq!(&canvas, engine_canvas, "camera {cam}: canvas");
        // SECOND's first conv: 3×3, stride 1, reflect padding 1, ReLU.
        assert_eq!(conv.input.zero_point, pfn2.output.zero_point);
        let reflect = |i: isize, n: usize| -> usize {
            let n = n as isize;
            (if i < 0 {
                -i
            } else if i >= n {
                2 * (n - 1) - i
            } else {
                i
            }) as usize
        };
        let zx = i64::from(conv.input.zero_point);
        let mut out = vec![0i8; sc0 * rows * cols];
        for o in 0..sc0 {
            for y in 0..rows {
                for x in 0..cols {
                    let mut acc = i64::from(conv.b[o]);
                    for ic in 0..c1 {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let iy = reflect(y as isize + ky as isize - 1, rows);
                                let ix = reflect(x as isize + kx as isize - 1, cols);
                                let v = i64::from(canvas[ic * rows * cols + iy * cols + ix]);
                                acc += i64::from(conv.w[((o * c1 + ic) * 3 + ky) * 3 + kx]) * (v - zx);
                            }
                        }
                    }
                    out[(o * rows + y) * cols + x] = conv.out(o, acc);
                }
            }
        }
        assert_eq!(
            &out,
            &run.int8[&(layer_name(cfg, s00).to_string(), cam)].0,
            "camera {cam}: SECOND conv 0"
        );
    }
    assert!(pillars_total > 10 && nonzero > 100, "{pillars_total} pillars, {nonzero} non-zero features");
    // The occupancy table: the f64 sigmoid of §19, and radar.occupancy = table[logit] / 2^15.
    let occ = layer_name(cfg, LayerId::RadarOccupancyOut);
    let lq = b.qparams(&format!("{occ}.output")).unwrap();
    let table = b.i32(&format!("{occ}.sigmoid"), &[256]).unwrap();
    for (j, &e) in table.iter().enumerate() {
        let x = f64::from(lq.scale) * (j as f64 - 128.0 - f64::from(lq.zero_point));
        let s = 1.0 / (1.0 + (-x).exp());
        assert_eq!(i64::from(e), ((s * 32768.0 + 0.5).floor() as i64).clamp(0, 32768), "entry {j}");
    }
    let occupancy = &run.stages["radar.occupancy"];
    let mut logits = Vec::new();
    for cam in 0..cfg.cameras {
        logits.extend_from_slice(&run.int8[&(occ.to_string(), cam)].0);
    }
    assert_eq!(logits.len(), occupancy.len());
    for (&l, &o) in logits.iter().zip(occupancy) {
        assert_eq!(o.to_bits(), (table[(l as i32 + 128) as usize] as f32 / 32768.0).to_bits());
    }
    // The logits span more than one table entry.
    let distinct: std::collections::BTreeSet<i8> = logits.iter().copied().collect();
    assert!(distinct.len() > 5, "{distinct:?}");
}

/// The sigmoid table against the f64 sigmoid of the logit grid: within ½ Q0.15 LSB on every
/// entry of the blob's table.
#[test]
fn int8_radar_sigmoid_table_against_f64() {
    let cfg = &TINY;
    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let occ = layer_name(cfg, LayerId::RadarOccupancyOut);
    let lq = b.qparams(&format!("{occ}.output")).unwrap();
    let table = b.i32(&format!("{occ}.sigmoid"), &[256]).unwrap();
    let mut worst = 0.0f64;
    for (j, &e) in table.iter().enumerate() {
        let x = f64::from(lq.scale) * (j as f64 - 128.0 - f64::from(lq.zero_point));
        worst = worst.max((f64::from(e) - 32768.0 / (1.0 + (-x).exp())).abs());
    }
    println!("occupancy sigmoid table: worst {worst:.4} Q0.15 LSB (logit scale {})", lq.scale);
    assert!(worst <= 0.5, "{worst}");
}

/// The int8 plan holds the radar stream's activations in i8 (a quarter of the f32 bytes);
/// `radar.context` and `radar.occupancy` stay f32; the f32 and f16 plans keep every radar
/// buffer f32 (the f16 plan differs from the f32 one only in the temporal feature ring).
#[test]
fn int8_plan_puts_the_radar_buffers_in_i8() {
    for cfg in crn_core::config::ALL_CONFIGS {
        let (f, h, q) = (plan(cfg), plan_for(cfg, Precision::F16), plan_for(cfg, Precision::Int8));
        for id in INT8_RADAR_BUFFERS.iter().chain(&[BufferId::RadarContext, BufferId::RadarOccupancy]) {
            assert_eq!(f.get(*id).spec, h.get(*id).spec, "{}", cfg.name);
        }
        for id in INT8_RADAR_BUFFERS {
            let (a, b) = (f.get(id).spec, q.get(id).spec);
            assert_eq!((a.dtype, b.dtype, a.bytes()), (DType::F32, DType::I8, 4 * b.bytes()), "{}", a.name);
        }
        for id in [BufferId::RadarContext, BufferId::RadarOccupancy] {
            assert_eq!((f.get(id).spec.dtype, q.get(id).spec.dtype), (DType::F32, DType::F32));
        }
    }
}

/// A radar layer whose input zero point is not its producer's, or an FPN branch off the
/// others' zero point, is `Error::QuantChain`; a sigmoid table the converter could not have
/// written is a typed quantization error; a missing table is a missing weight; corrupted radar
/// entries never panic.
#[test]
fn int8_radar_blob_consistency_is_checked() {
    let cfg = &TINY;
    let frames = synthetic_sequence(cfg, 0, 1);
    let good = int8_blob(cfg);
    let run = |bytes: &[u8]| run_radar(cfg, bytes, &frames).map(|_| ());
    assert_eq!(run(&good), Ok(()));
    let name = |id| layer_name(cfg, id).to_string();
    for (entry, zp) in [
        (format!("{}.input", name(LayerId::Second { stage: 0, conv: 1 })), 3),
        (format!("{}.input", name(LayerId::Pfn { i: 1 })), 5),
        (format!("{}.input", name(LayerId::RadarFpn { branch: 2 })), 7),
        (format!("{}.input", name(LayerId::RadarOccupancyOut)), 9),
    ] {
        assert_eq!(run(&patched_zero_point(&good, &entry, zp)), Err(Error::QuantChain), "{entry}");
    }
    // One FPN branch on another zero point than the others (its consumers read one tensor).
    let branch = format!("{}.output", name(LayerId::RadarFpn { branch: 1 }));
    assert_eq!(run(&patched_zero_point(&good, &branch, -100)), Err(Error::QuantChain));
    let occ = name(LayerId::RadarOccupancyOut);
    let table = blob_entry(&good, &format!("{occ}.sigmoid"));
    assert_eq!(table.len, 1024);
    let table_param = Err(Error::Quant(crn_core::quant::QuantError::TableParam));
    // An entry above 2^15, a decrease, σ(0) ≠ ½.
    assert_eq!(run(&patched_i32(&good, table.at + 4 * 255, 32769)), table_param);
    assert_eq!(run(&patched_i32(&good, table.at + 4 * 200, 0)), table_param);
    let lq = {
        let aligned = checkpoint::AlignedBlob::new(&good);
        blob::Blob::parse(aligned.as_bytes(), cfg).unwrap().qparams(&format!("{occ}.output")).unwrap()
    };
    let at_zero = table.at + 4 * (lq.zero_point + 128) as usize;
    assert_eq!(run(&patched_i32(&good, at_zero, 16385)), table_param);
    assert_eq!(run(&renamed_entry(&good, &format!("{occ}.sigmoid"))), Err(Error::WeightMissing));
    // Corrupted radar entries: typed errors or a run, never a panic.
    let regions: Vec<_> =
        blob_regions(&good).into_iter().filter(|r| r.name.starts_with("model.backbone_pts.")).collect();
    assert!(regions.len() > 20, "{} radar entries", regions.len());
    let (_, rejected) = corrupt_and_run(&good, &regions, 200, 0x5ad4, |bad| run(bad).is_ok());
    assert!(rejected > 0);
}
