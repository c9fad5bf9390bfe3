//! The int8 RVT (`docs/int8-contract.md` §20) against the f32 RVT (tiny, seed 0; the int8 blob
//! calibrated by default on seed 1): `rvt.frustum` end to end and alone; `RvtIn` against an
//! independent integer evaluation written from §20 (plain i64 arithmetic here, the V and A
//! masks probed through the f32 RVT), one ViewAggregation conv against a conv written from §4;
//! the blob's RVT entries checked; the int8 plan's RVT buffers.

use crn_core::config::{ModelConfig, TINY};
use crn_core::pipeline::{Engine, FrameInputs, Stage, StageRange};
use crn_core::plan::{plan, plan_for, BufferId, DType, Step};
use crn_core::quant::{QParams, QuantError};
use crn_core::stages::head::layer_name;
use crn_core::stages::rvt::INPUT_HALF_NAMES;
use crn_core::weights::blob::{self, Precision, Rounding};
use crn_core::weights::manifest::LayerId;
use crn_harness::checkpoint;
use crn_harness::fidelity::compare_tensor;
use crn_harness::sequence::{run_sequence, FrameOutputs, SequenceRun};
use crn_tests::{f32_blob, int8_blob, LayerCollector};
use std::collections::BTreeMap;

/// The RVT inputs of every camera.
struct Inputs {
    context: Vec<f32>,
    depth: Vec<f32>,
    occupancy: Vec<f32>,
}

/// RVT of `blob` alone (Rvt → Rvt, every camera) on `x`, with the synthetic scene's rig.
fn run_rvt(cfg: &ModelConfig, blob: &[u8], x: &Inputs) -> crn_core::Result<LayerCollector> {
    let aligned = checkpoint::AlignedBlob::new(blob);
    let mut arena = crn_harness::aligned::AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut e = Engine::new(cfg, aligned.as_bytes(), arena.as_bytes_mut())?;
    e.set_calibration(&crn_harness::scene::synthetic_scene(cfg, 0).calib)?;
    let range = StageRange::new(Stage::Rvt, Stage::Rvt)?;
    let inputs = FrameInputs {
        camera_context: Some(&x.context),
        camera_depth: Some(&x.depth),
        radar_occupancy: Some(&x.occupancy),
        ..FrameInputs::default()
    };
    let mut c = LayerCollector::default();
    e.run(&inputs, range, &mut c)?;
    Ok(c)
}

fn sequence(cfg: &ModelConfig, blob: &[u8]) -> Vec<FrameOutputs> {
    let run = SequenceRun { frames: 3, to: Stage::Rvt, ..SequenceRun::default() };
    run_sequence(cfg, blob, &run, |_| {}).expect("run")
}

/// `rvt.frustum` of the int8 model against the f32 model, end to end (images → RVT, 3 frames)
/// and RVT alone (both on the f32 run's context, depth and occupancy).
#[test]
fn int8_rvt_against_f32() {
    let cfg = &TINY;
    let (f, q) = (f32_blob(cfg), int8_blob(cfg));
    let reference = sequence(cfg, &f);
    let end_to_end = sequence(cfg, &q);
    let pooled = |frames: &[FrameOutputs], name: &str| -> Vec<f32> {
        frames.iter().flat_map(|fr| fr.tensors[name].iter().copied()).collect()
    };
    let r = pooled(&reference, "rvt.frustum");
    let c = compare_tensor(&r, &pooled(&end_to_end, "rvt.frustum"), None).expect("compare");
    println!("rvt.frustum end to end: rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
    // Measured 2.460e-2 / 0.999732.
    assert!(c.rel_l2 < 3.5e-2 && c.cosine > 0.9995, "{c:?}");
    assert!(c.rel_l2 > 1e-3, "not the int8 RVT? {c:?}");
    // What F's int8 grid alone costs: the f32 RVT on the f32 context rounded onto it.
    let aligned = checkpoint::AlignedBlob::new(&q);
    let fq = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap().qparams("rvt.context.input").unwrap();
    let mut own = Vec::new();
    for fr in &reference {
        let x = Inputs {
            context: fr.tensors["camera.context"]
                .iter()
                .map(|&v| fq.dequantize(fq.quantize(v)) as f32)
                .collect(),
            depth: fr.tensors["camera.depth"].clone(),
            occupancy: fr.tensors["radar.occupancy"].clone(),
        };
        own.extend(run_rvt(cfg, &f, &x).expect("f32 RVT").stages["rvt.frustum"].iter().copied());
    }
    let own = compare_tensor(&r, &own, None).expect("compare");
    println!("rvt.frustum of the f32 RVT on F's int8 grid: rel L2 {:.3e}", own.rel_l2);
    assert!(own.rel_l2 > 1e-3, "{own:?}");
    let mut alone = Vec::new();
    let (mut layers_f32, mut layers_i8) =
        (BTreeMap::<String, Vec<f32>>::new(), BTreeMap::<String, Vec<f32>>::new());
    for fr in &reference {
        let x = Inputs {
            context: fr.tensors["camera.context"].clone(),
            depth: fr.tensors["camera.depth"].clone(),
            occupancy: fr.tensors["radar.occupancy"].clone(),
        };
        let got = run_rvt(cfg, &q, &x).expect("int8 RVT");
        alone.extend(got.stages["rvt.frustum"].iter().copied());
        for ((name, _), (data, p)) in got.int8 {
            layers_i8.entry(name).or_default().extend(data.iter().map(|&v| p.dequantize(v) as f32));
        }
        for ((name, _), data) in run_rvt(cfg, &f, &x).expect("f32 RVT").f32 {
            layers_f32.entry(name).or_default().extend(data);
        }
    }
    // Layer by layer (error accumulated up to each tensor; printed for the contract's §20).
    assert_eq!(layers_i8.len(), 5);
    for (name, data) in &layers_i8 {
        let c = compare_tensor(&layers_f32[name], data, None).expect("compare");
        println!("  {name:<52} rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
    }
    let c = compare_tensor(&r, &alone, None).expect("compare");
    println!("rvt.frustum alone: rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
    // Measured 1.769e-2 / 0.999851 (P, O_R and F rounded to f16 on load, P off the Q0.15 grid).
    assert!(c.rel_l2 < 2.7e-2 && c.cosine > 0.9997 && c.rel_l2 > 1e-3, "{c:?}");
}

/// xorshift64.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// §3 SingleRoundHalfUp, written out: `p = acc·M`, `r = ⌊(p + 2^(t−1)) / 2^t⌋`, t = 31 + shift.
fn requantize_single(acc: i64, m: i64, shift: i64) -> i64 {
    let t = 31 + shift;
    let p = acc * m;
    let r = if t == 0 { p } else { (p + (1i64 << (t - 1))) >> t };
    r.clamp(i32::MIN as i64, i32::MAX as i64)
}

fn sat(r: i64, z: i64) -> i8 {
    (r + z).clamp(-128, 127) as i8
}

/// §20's boundary quantization of F (§1, f64): `clamp(⌊x/s + ½⌋ + z, −128, 127)`, NaN → z.
fn quantize_f(x: f32, q: QParams) -> i64 {
    let v = (f64::from(x) / f64::from(q.scale) + 0.5).floor();
    let v = if v.is_nan() { 0.0 } else { v.clamp(-1e12, 1e12) };
    (v as i64 + i64::from(q.zero_point)).clamp(-128, 127)
}

/// §20's Q0.15 rule: `clamp(⌊x·2^15 + ½⌋, 0, 2^15)`, NaN → 0.
fn q15_of(x: f32) -> i64 {
    let v = (f64::from(x) * 32768.0 + 0.5).floor();
    if v.is_nan() {
        0
    } else {
        v.clamp(0.0, 32768.0) as i64
    }
}

/// The engine's `RvtIn` (both halves, every camera) equals §20 evaluated here in i64 byte for
/// byte, on inputs with saturating, NaN and infinite context values, zero, one, off-grid and
/// out-of-range probabilities and occupancies, and one camera at the sums' extreme; and the
/// ViewAggregation reduce_conv's output equals §4 evaluated here on that input.
#[test]
fn int8_rvt_input_equals_an_independent_integer_evaluation() {
    let cfg = &TINY;
    let (cn, dn, hn, wn, cams) =
        (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w(), cfg.cameras);
    // The masks, probed through the f32 RVT: F = 2^h, P = O_R = 1 give I_dep[c][w][d] =
    // Σ_h V[d][h][w]·2^h and I_rad = Σ_h A[h][w]·2^h (exact small integers).
    let probe = Inputs {
        context: (0..cams * cn * hn * wn).map(|i| (1u32 << ((i / wn) % hn)) as f32).collect(),
        depth: vec![1.0; cams * dn * hn * wn],
        occupancy: vec![1.0; cams * dn * wn],
    };
    let p = run_rvt(cfg, &f32_blob(cfg), &probe).expect("f32 probe");
    let (pdep, prad) = (&p.f32_all(INPUT_HALF_NAMES[0]), &p.f32_all(INPUT_HALF_NAMES[1]));
    let half = cn * wn * dn;
    assert_eq!(pdep.len(), cams * half);
    let v = |cam: usize, d: usize, h: usize, x: usize| (pdep[cam * half + x * dn + d] as u32 >> h) & 1 == 1;
    let a = |cam: usize, h: usize, x: usize| (prad[cam * half + x * dn] as u32 >> h) & 1 == 1;
    let masked = (0..cams * dn * hn * wn)
        .filter(|&i| !v(i / (dn * hn * wn), i / (hn * wn) % dn, i / wn % hn, i % wn))
        .count();
    assert!(masked > 0 && masked < cams * dn * hn * wn, "{masked} masked frustum points");

    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    assert_eq!(b.rounding(), Rounding::SingleTiesUp);
    let fq = b.qparams("rvt.context.input").expect("F parameters");
    let rq = b.i32("rvt.requant", &[2, 2]).expect("pairs");
    let reduce = layer_name(cfg, LayerId::ViewAggReduce);
    let z_in = i64::from(b.qparams(&format!("{reduce}.input")).expect("input").zero_point);

    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let f_lim = 1.3 * f64::from(fq.scale) * 255.0;
    let mut context: Vec<f32> =
        (0..cams * cn * hn * wn).map(|_| ((rng.unit() - 0.5) * f_lim) as f32).collect();
    let prob = |rng: &mut Rng| -> f32 {
        match rng.next() % 10 {
            0 => 0.0,
            1 => 1.0,
            2 => rng.unit() as f32, // off the Q0.15 grid above 2^−5 only before the f16 rounding
            // Below 2^−5 f16 keeps bits under the Q0.15 step: ties (k + ½)·2^−15 and others.
            5 => ((rng.next() % 1024) as f32 + 0.5) / 32768.0,
            6 => (rng.unit() / 32.0) as f32,
            3 => -0.25, // clamped to 0
            4 => 3.0,   // clamped to 2^15
            _ => (rng.next() % 32769) as f32 / 32768.0,
        }
    };
    let mut depth: Vec<f32> = (0..cams * dn * hn * wn).map(|_| prob(&mut rng)).collect();
    let mut occupancy: Vec<f32> = (0..cams * dn * wn).map(|_| prob(&mut rng)).collect();
    context[3] = f32::NAN;
    context[5] = f32::INFINITY;
    context[7] = f32::NEG_INFINITY;
    context[11] = 1e30;
    depth[2] = f32::NAN;
    occupancy[1] = f32::NAN;
    // Camera 5 at the extremes: F at the ends of its grid, P = O_R = 1 everywhere.
    let last = cams - 1;
    for (i, v) in context[last * cn * hn * wn..].iter_mut().enumerate() {
        // Even channels at the top of F's grid, odd ones at the bottom (±∞ after the f16 load).
        *v = if (i / (hn * wn)) % 2 == 0 { 1e30 } else { -1e30 };
    }
    depth[last * dn * hn * wn..].fill(1.0);
    occupancy[last * dn * wn..].fill(1.0);
    // Stage inputs supplied by the caller are stored values of the blob's float precision (f16
    // in an int8 blob; the engine rounds them on load): round them here first, so the engine's
    // rounding changes nothing and both sides read the same values (many Q0.15 values are then
    // off the grid: §20's rounding rule is what they test).
    let f16 = |v: Vec<f32>| -> Vec<f32> { v.into_iter().map(|x| half::f16::from_f32(x).to_f32()).collect() };
    let x = Inputs { context: f16(context), depth: f16(depth), occupancy: f16(occupancy) };
    let got = run_rvt(cfg, &q, &x).expect("int8 RVT");
    let (gdep, qd) = &got.codes_all(INPUT_HALF_NAMES[0]).expect("int8 RVT input");
    let (grad, qr) = &got.codes_all(INPUT_HALF_NAMES[1]).expect("int8 RVT input");
    assert_eq!((i64::from(qd.zero_point), i64::from(qr.zero_point)), (z_in, z_in));

    let (mut saturated, mut negative, mut zero_terms) = (0, 0, 0);
    for cam in 0..cams {
        let f = |c: usize, h: usize, w: usize| {
            quantize_f(x.context[cam * cn * hn * wn + (c * hn + h) * wn + w], fq) - i64::from(fq.zero_point)
        };
        for c in 0..cn {
            for w in 0..wn {
                let fc: i64 = (0..hn).filter(|&h| a(cam, h, w)).map(|h| f(c, h, w)).sum();
                for d in 0..dn {
                    let mut acc = 0i64;
                    for h in 0..hn {
                        if v(cam, d, h, w) {
                            let pq = q15_of(x.depth[cam * dn * hn * wn + (d * hn + h) * wn + w]);
                            zero_terms += usize::from(pq == 0);
                            acc += pq * f(c, h, w);
                        }
                    }
                    assert!(acc.abs() < 1 << 31);
                    let want = sat(requantize_single(acc, rq[0].into(), rq[1].into()), z_in);
                    let i = cam * half + (c * wn + w) * dn + d;
                    assert_eq!(gdep[i], want, "I_dep cam {cam} c {c} w {w} d {d} (acc {acc})");
                    let o = q15_of(x.occupancy[cam * dn * wn + d * wn + w]);
                    let want = sat(requantize_single(o * fc, rq[2].into(), rq[3].into()), z_in);
                    assert_eq!(grad[i], want, "I_rad cam {cam} c {c} w {w} d {d}");
                    saturated += usize::from(gdep[i] == 127) + usize::from(grad[i] == 127);
                    negative += usize::from(gdep[i] == -128) + usize::from(grad[i] == -128);
                }
            }
        }
    }
    assert!(
        saturated > 0 && negative > 0 && zero_terms > 0,
        "{saturated} / {negative} saturated, {zero_terms} zero terms"
    );

    // One ViewAggregation conv (§4: 3×3, zero padding reads z_x, ReLU at the output zero point)
    // on the engine's int8 input, rows = w, columns = d.
    let spec_out = b.qparams(&format!("{reduce}.output")).expect("output").zero_point as i64;
    let weight = b.i8(&format!("{reduce}.weight"), &[2 * cn, 2 * cn, 3, 3]).expect("weight");
    let bias = b.i32(&format!("{reduce}.bias"), &[2 * cn]).expect("bias");
    let pairs = b.i32(&format!("{reduce}.requant"), &[2 * cn, 2]).expect("requant");
    let (conv_out, _) = &got.codes_all(reduce.as_str()).expect("int8 reduce_conv");
    assert_eq!(conv_out.len(), cams * 2 * half);
    for cam in 0..cams {
        let input = |ic: usize, y: isize, xx: isize| -> i64 {
            if y < 0 || xx < 0 || y >= wn as isize || xx >= dn as isize {
                return z_in;
            }
            let (y, xx) = (y as usize, xx as usize);
            let i = cam * half + (ic % cn * wn + y) * dn + xx;
            i64::from(if ic < cn { gdep[i] } else { grad[i] })
        };
        for oc in 0..2 * cn {
            for y in 0..wn {
                for xx in 0..dn {
                    let mut acc = i64::from(bias[oc]);
                    for ic in 0..2 * cn {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let wv = i64::from(weight[((oc * 2 * cn + ic) * 3 + ky) * 3 + kx]);
                                acc += wv
                                    * (input(
                                        ic,
                                        y as isize + ky as isize - 1,
                                        xx as isize + kx as isize - 1,
                                    ) - z_in);
                            }
                        }
                    }
                    let r = requantize_single(acc, pairs[2 * oc].into(), pairs[2 * oc + 1].into());
                    let want = sat(r, spec_out).max(sat(0, spec_out));
                    assert_eq!(
                        conv_out[cam * 2 * half + (oc * wn + y) * dn + xx],
                        want,
                        "conv cam {cam} oc {oc}"
                    );
                }
            }
        }
    }
}

/// A blob whose RVT entries are missing, on another zero point or hold a multiplier the
/// converter could not have written gives a typed error; corrupting any non-weight RVT byte
/// never panics.
#[test]
fn int8_rvt_blob_consistency_is_checked() {
    let cfg = &TINY;
    let good = int8_blob(cfg);
    let x = Inputs {
        context: vec![0.5; cfg.cameras * cfg.context_channels * cfg.feat_pixels()],
        depth: vec![0.25; cfg.cameras * cfg.depth_bins * cfg.feat_pixels()],
        occupancy: vec![0.5; cfg.cameras * cfg.depth_bins * cfg.feat_w()],
    };
    let run = |bytes: &[u8]| run_rvt(cfg, bytes, &x).map(|_| ());
    run(&good).expect("the converter's blob runs");
    for name in ["rvt.context.input", "rvt.requant"] {
        assert_eq!(
            run(&crn_tests::renamed_entry(&good, name)),
            Err(crn_core::Error::WeightMissing),
            "{name}"
        );
    }
    let aligned = checkpoint::AlignedBlob::new(&good);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    for id in [LayerId::ViewAggConv { i: 0 }, LayerId::ViewAggConv { i: 1 }, LayerId::ViewAggOut] {
        let input = format!("{}.input", layer_name(cfg, id));
        let zp = parsed.qparams(&input).unwrap().zero_point;
        let bad = crn_tests::patched_zero_point(&good, &input, if zp == 0 { 1 } else { 0 });
        assert_eq!(run(&bad), Err(crn_core::Error::QuantChain), "{input}");
    }
    let bad = crn_tests::patched_zero_point(&good, "rvt.context.input", 200);
    assert_eq!(run(&bad), Err(crn_core::Error::Quant(QuantError::ZeroPointInvalid)));
    let at = crn_tests::blob_entry(&good, "rvt.requant").at;
    for (off, v) in [(0, 5), (8, -7), (4, 40), (12, -32)] {
        let bad = crn_tests::patched_i32(&good, at + off, v);
        assert_eq!(run(&bad), Err(crn_core::Error::Quant(QuantError::RequantInvalid)), "+{off} = {v}");
    }
    let regions: Vec<_> = crn_tests::blob_regions(&good)
        .into_iter()
        .filter(|r| {
            (r.name.starts_with("rvt.") || r.name.starts_with("model.backbone_img.view_aggregation_net."))
                && !r.name.ends_with(".weight")
        })
        .collect();
    assert!(regions.len() >= 14, "{}", regions.len());
    let (_, err) =
        crn_tests::corrupt_and_run(&good, &regions, 100, 0x51a7_2c3e_99d0_0b17, |bad| run(bad).is_ok());
    assert!(err > 3, "corruption should often be caught ({err})");
}

/// The int8 plan holds RVT's ViewAggregation activations as int8 (`rvt.agg_tmp` from
/// `RvtBuild`, where it holds the quantized context) and keeps `rvt.frustum` f32; the f32 plan
/// is unchanged.
#[test]
fn int8_plan_puts_the_rvt_activations_in_i8() {
    for cfg in [&TINY, &crn_core::config::CRN_R18] {
        let (f, q) = (plan(cfg), plan_for(cfg, Precision::Int8));
        for id in [BufferId::RvtIn, BufferId::RvtTmp] {
            assert_eq!(q.get(id).spec.dtype, DType::I8);
            assert_eq!(f.get(id).spec.dtype, DType::F32);
            assert_eq!(f.get(id).spec.bytes(), 4 * q.get(id).spec.bytes());
            // F's C·H·W int8 values fit in rvt.agg_tmp.
            assert!(q.get(id).spec.bytes() >= cfg.context_channels * cfg.feat_pixels());
        }
        assert_eq!(q.get(BufferId::RvtTmp).spec.first, Step::RvtBuild);
        assert_eq!(f.get(BufferId::RvtTmp).spec.first, Step::ViewAgg);
        assert_eq!(q.get(BufferId::RvtFrustum).spec, f.get(BufferId::RvtFrustum).spec);
        let h = plan_for(cfg, Precision::F16);
        for id in [BufferId::RvtIn, BufferId::RvtTmp, BufferId::RvtFrustum] {
            assert_eq!(h.get(id).spec, f.get(id).spec, "f16 plan's RVT buffers are f32's");
        }
        assert!(q.arena_bytes < f.arena_bytes);
        println!("{}: arena f32 {} int8 {}", cfg.name, f.arena_bytes, q.arena_bytes);
    }
}

/// A ResNet-50 configuration's int8 blob (its image stream int8 too, §21) runs the int8 RVT:
/// its context comes from the int8 DepthNet as in every configuration, quantized at RVT's
/// input. Alone on the f32 run's inputs, so the int8 backbone does not change the numbers.
#[test]
fn int8_rvt_runs_in_a_resnet50_configuration() {
    let cfg = &ModelConfig {
        name: "tiny-r50",
        image: crn_core::stages::image::ImageConfig {
            backbone: crn_core::stages::image::Backbone::ResNet50,
            ..TINY.image
        },
        ..TINY
    };
    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let reduce = layer_name(cfg, LayerId::ViewAggReduce);
    assert!(b
        .i8(&format!("{reduce}.weight"), &[2 * cfg.context_channels, 2 * cfg.context_channels, 3, 3])
        .is_ok());
    assert!(b.i32("rvt.requant", &[2, 2]).is_ok());
    let fr = &sequence(cfg, &f32_blob(cfg))[0];
    let x = Inputs {
        context: fr.tensors["camera.context"].clone(),
        depth: fr.tensors["camera.depth"].clone(),
        occupancy: fr.tensors["radar.occupancy"].clone(),
    };
    let got = run_rvt(cfg, &q, &x).expect("int8 RVT");
    assert_eq!(got.int8_names().len(), 5, "the int8 path ran");
    let c = compare_tensor(&fr.tensors["rvt.frustum"], &got.stages["rvt.frustum"], None).expect("compare");
    println!("tiny-r50 rvt.frustum alone: rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
    // Measured 1.579e-2 / 0.999879.
    assert!(c.rel_l2 < 2.4e-2 && c.cosine > 0.99975 && c.rel_l2 > 1e-3, "{c:?}");
}
