//! The int8 DepthNet (`docs/int8-contract.md` §17) against the f32 DepthNet: both run alone on
//! the f32 model's `camera.neck` of the synthetic sequence (tiny, seed 0; the int8 blob is
//! calibrated by default on seed 1), layer by layer through the observer; the integer grid of
//! its outputs (`camera.depth` = Q0.15 / 2^15, `camera.context` = accumulator · unit), the
//! softmax against an f64 softmax of the int8 logits, the zero-point chain and corrupted blobs.

use crn_core::config::{ModelConfig, TINY};
use crn_core::pipeline::{Engine, FrameInputs, Observer, Stage, StageRange, TensorData, TensorName};
use crn_core::quant::QParams;
use crn_core::stages::head::{add_name, layer_name};
use crn_core::weights::blob;
use crn_core::weights::manifest::LayerId;
use crn_harness::checkpoint;
use crn_harness::fidelity::compare_tensor;
use crn_harness::int8::{convert_with_default_calibration, Int8Options};
use crn_harness::sequence::{run_sequence, FrameOutputs, SequenceRun};
use crn_harness::synthetic_weights::synthetic_state_dict;
use std::collections::BTreeMap;

fn f32_blob(cfg: &ModelConfig) -> Vec<u8> {
    checkpoint::convert(cfg, &synthetic_state_dict(cfg, 0)).expect("convert")
}

fn int8_blob(cfg: &ModelConfig) -> Vec<u8> {
    convert_with_default_calibration(cfg, &synthetic_state_dict(cfg, 0), None, 0, Int8Options::default())
        .expect("int8 convert")
}

/// Stage outputs and layer outputs of DepthNet runs (int8 layers dequantized, with parameters).
#[derive(Default)]
struct Collected {
    stages: BTreeMap<&'static str, Vec<f32>>,
    f32: BTreeMap<String, Vec<f32>>,
    int8: BTreeMap<String, (Vec<f32>, Vec<i8>, QParams)>,
}

impl Observer for Collected {
    fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: TensorData<'_>) {
        self.stages.entry(name.name()).or_default().extend(data.iter());
    }
    fn wants_layers(&self) -> bool {
        true
    }
    fn layer_output(&mut self, name: &str, data: &[f32]) {
        self.f32.entry(name.to_string()).or_default().extend_from_slice(data);
    }
    fn layer_output_i8(&mut self, name: &str, data: &[i8], q: QParams) {
        let e = self.int8.entry(name.to_string()).or_insert_with(|| (Vec::new(), Vec::new(), q));
        e.0.extend(data.iter().map(|&v| q.dequantize(v) as f32));
        e.1.extend_from_slice(data);
    }
}

/// The f32 model's `camera.neck` of each of `frames` frames (all cameras).
fn f32_necks(cfg: &ModelConfig, frames: usize) -> Vec<Vec<f32>> {
    let run = SequenceRun { frames, to: Stage::Image, ..SequenceRun::default() };
    let out: Vec<FrameOutputs> = run_sequence(cfg, &f32_blob(cfg), &run, |_| {}).expect("f32 run");
    out.into_iter().map(|f| f.tensors["camera.neck"].clone()).collect()
}

/// DepthNet of `blob` alone (Camera → Camera) on each neck.
fn run_depthnet(cfg: &ModelConfig, blob: &[u8], necks: &[Vec<f32>]) -> crn_core::Result<Collected> {
    let aligned = checkpoint::AlignedBlob::new(blob);
    let mut arena = crn_harness::aligned::AlignedBuf::zeroed(crn_core::plan::plan(cfg).arena_bytes);
    let mut e = Engine::new(cfg, aligned.as_bytes(), arena.as_bytes_mut())?;
    let range = StageRange::new(Stage::Camera, Stage::Camera)?;
    let mut c = Collected::default();
    for neck in necks {
        let inputs = FrameInputs { camera_neck: Some(neck), ..FrameInputs::default() };
        e.run(&inputs, range, &mut c)?;
    }
    Ok(c)
}

/// The f64 softmax over the bins of each pixel of channel-major logits, per camera.
fn softmax_f64(cfg: &ModelConfig, logits: &[f32]) -> Vec<f64> {
    let (d, px) = (cfg.depth_bins, cfg.feat_pixels());
    let mut p = vec![0.0; logits.len()];
    for cam in logits.chunks_exact(d * px).enumerate() {
        let (n, l) = cam;
        for i in 0..px {
            let max = (0..d).map(|k| f64::from(l[k * px + i])).fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = (0..d).map(|k| (f64::from(l[k * px + i]) - max).exp()).sum();
            for k in 0..d {
                p[n * d * px + k * px + i] = (f64::from(l[k * px + i]) - max).exp() / z;
            }
        }
    }
    p
}

/// The int8 DepthNet alone against the f32 DepthNet on the same necks: layer by layer
/// (printed), and the stage outputs within the measured bounds.
#[test]
fn int8_depthnet_alone_against_f32() {
    let cfg = &TINY;
    let necks = f32_necks(cfg, 3);
    let reference = run_depthnet(cfg, &f32_blob(cfg), &necks).expect("f32 DepthNet");
    let q = run_depthnet(cfg, &int8_blob(cfg), &necks).expect("int8 DepthNet");
    let mut names: Vec<&String> = q.int8.keys().collect();
    names.sort_by_key(|n| {
        crn_core::weights::manifest::layer_ids(cfg)
            .iter()
            .position(|&id| n.starts_with(layer_name(cfg, id).as_str()))
    });
    for name in names {
        let (data, _, p) = &q.int8[name];
        let c = compare_tensor(&reference.f32[name], data, Some(f64::from(p.scale))).expect("compare");
        println!("{name:<52} rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
    }
    // The softmax alone: the f64 softmax of the int8 run's own (dequantized) logits.
    let logits = &q.int8[layer_name(cfg, LayerId::DepthOut).as_str()].0;
    let exact = softmax_f64(cfg, logits);
    let depth = &q.stages["camera.depth"];
    let worst =
        depth.iter().zip(&exact).map(|(&p, &e)| (f64::from(p) - e).abs() * 32768.0).fold(0.0, f64::max);
    println!("depth softmax vs f64 of the int8 logits: worst {worst:.3} LSB (Q0.15)");
    assert!(worst <= 0.5 + (cfg.depth_bins as f64 + 1.0) / 256.0 + 1.0 / 65536.0, "{worst}");
    // What the int8 logit grid alone costs: the f32 logits rounded onto it, then softmaxed.
    let p = q.int8[layer_name(cfg, LayerId::DepthOut).as_str()].2;
    let f32_logits = &reference.f32[layer_name(cfg, LayerId::DepthOut).as_str()];
    let rounded: Vec<f32> = f32_logits.iter().map(|&v| p.dequantize(p.quantize(v)) as f32).collect();
    let own: Vec<f32> = softmax_f64(cfg, &rounded).iter().map(|&v| v as f32).collect();
    let own = compare_tensor(&reference.stages["camera.depth"], &own, None).expect("compare");
    println!("camera.depth from the f32 logits on the int8 logit grid: rel L2 {:.3e}", own.rel_l2);
    assert!(own.rel_l2 > 1e-3, "{own:?}");
    for (name, bound_rel, bound_cos) in [("camera.depth", 4e-2, 0.9993), ("camera.context", 1e-2, 0.99995)] {
        let c = compare_tensor(&reference.stages[name], &q.stages[name], None).expect("compare");
        println!("{name:<15} rel L2 {:.3e} cosine {:.6} max abs {:.3e}", c.rel_l2, c.cosine, c.max_abs);
        assert!(c.rel_l2 < bound_rel && c.cosine > bound_cos, "{name}: {c:?}");
        // Not the f32 values: the int8 DepthNet ran.
        assert!(c.rel_l2 > 1e-4, "{name}: {c:?}");
    }
}

/// The int8 DepthNet's outputs are integers on their grids: every `camera.depth` value is a
/// Q0.15 integer / 2^15, each pixel's bins summing to 2^15 within D/2 + 1; every
/// `camera.context` value is `acc · s[oc]` for an integer accumulator and its channel's unit
/// (`<context out>.scale`); the f32 DepthNet's are not; two runs are byte-identical; the depth
/// logits are the int8 values the softmax read (the f64 softmax of the dequantized logits is
/// checked in `int8_depthnet_alone_against_f32`).
#[test]
fn int8_depthnet_outputs_are_on_their_integer_grids() {
    let cfg = &TINY;
    let necks = f32_necks(cfg, 2);
    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let name = layer_name(cfg, LayerId::DepthContextOut);
    let unit = b.f32(&format!("{name}.scale"), &[cfg.context_channels]).expect("context scale");
    let (d, px) = (cfg.depth_bins, cfg.feat_pixels());
    let grids = |c: &Collected| -> (usize, usize) {
        let (mut on, mut off) = (0, 0);
        for cam in c.stages["camera.depth"].chunks_exact(d * px) {
            for i in 0..px {
                let mut sum = 0i64;
                for k in 0..d {
                    let v = cam[k * px + i] * 32768.0;
                    if v == v.round() && (0.0..=32768.0).contains(&v) {
                        on += 1;
                        sum += v as i64;
                    } else {
                        off += 1;
                    }
                }
                if off == 0 {
                    assert!((sum - 32768).unsigned_abs() <= d as u64 / 2 + 1, "Σ = {sum}");
                }
            }
        }
        for cam in c.stages["camera.context"].chunks_exact(cfg.context_channels * px) {
            for (ch, &s) in cam.chunks_exact(px).zip(unit) {
                let (a, b) = crn_tests::accumulator_grid(ch, s);
                (on, off) = (on + a, off + b);
            }
        }
        (on, off)
    };
    let x = run_depthnet(cfg, &q, &necks).expect("int8");
    let (on, off) = grids(&x);
    assert!(on == 2 * cfg.cameras * (d + cfg.context_channels) * px && off == 0, "{on} on, {off} off");
    let (_, off) = grids(&run_depthnet(cfg, &f32_blob(cfg), &necks).expect("f32"));
    assert!(off > 1000, "the f32 DepthNet is not on the integer grids ({off})");
    let y = run_depthnet(cfg, &q, &necks).expect("int8 again");
    assert_eq!(x.stages, y.stages, "two int8 runs differ");
    let logits = &x.int8[layer_name(cfg, LayerId::DepthOut).as_str()];
    assert_eq!(logits.1.len(), 2 * cfg.cameras * d * px);
    // The logits use the range: neither one value nor saturated everywhere.
    let sat = logits.1.iter().filter(|&&v| v == 127 || v == -128).count();
    assert!(sat * 100 < logits.1.len(), "{sat} saturated logits");
}

/// A DepthNet whose layers disagree on a zero point is `Error::QuantChain`; an exp table the
/// converter could not have written is a typed quantization error; a missing table is a
/// missing weight.
#[test]
fn int8_depthnet_blob_consistency_is_checked() {
    let cfg = &TINY;
    let necks = f32_necks(cfg, 1);
    let good = int8_blob(cfg);
    run_depthnet(cfg, &good, &necks).expect("the converter's blob runs");
    let aligned = checkpoint::AlignedBlob::new(&good);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap();
    for id in [
        LayerId::DepthContextConv,
        LayerId::DepthBlock { block: 1, conv: 0 },
        LayerId::DepthBlock { block: 2, conv: 1 },
        LayerId::DepthOut,
    ] {
        let input = format!("{}.input", layer_name(cfg, id));
        let zp = parsed.qparams(&input).unwrap().zero_point;
        let bad = crn_tests::patched_zero_point(&good, &input, if zp == 0 { 1 } else { 0 });
        assert_eq!(run_depthnet(cfg, &bad, &necks).err(), Some(crn_core::Error::QuantChain), "{input}");
    }
    // A neck branch on another zero point than the reduce_conv's input (the branches are
    // quantized on their own grids, §17).
    let out = format!("{}.output", layer_name(cfg, LayerId::ImgNeck { branch: 2 }));
    let zp = parsed.qparams(&out).unwrap().zero_point;
    let bad = crn_tests::patched_zero_point(&good, &out, zp + 1);
    assert_eq!(run_depthnet(cfg, &bad, &necks).err(), Some(crn_core::Error::QuantChain), "{out}");
    // The fused residual sum's identity zero point (field 0 of `<conv2>.add`).
    let add = add_name(cfg, LayerId::DepthBlock { block: 0, conv: 1 }).to_string();
    let at = crn_tests::blob_entry(&good, &add).at;
    let zx = i32::from_le_bytes(good[at..at + 4].try_into().unwrap());
    let bad = crn_tests::patched_i32(&good, at, zx + 1);
    assert_eq!(run_depthnet(cfg, &bad, &necks).err(), Some(crn_core::Error::QuantChain));
    // The exp table: an increasing entry.
    let exp = format!("{}.exp", layer_name(cfg, LayerId::DepthOut));
    let bad = crn_tests::patched_i32(&good, crn_tests::blob_entry(&good, &exp).at + 4 * 200, 1 << 22);
    assert_eq!(
        run_depthnet(cfg, &bad, &necks).err(),
        Some(crn_core::Error::Quant(crn_core::quant::QuantError::TableParam))
    );
    // Renamed: missing.
    let bad = crn_tests::renamed_entry(&good, &exp);
    assert_eq!(run_depthnet(cfg, &bad, &necks).err(), Some(crn_core::Error::WeightMissing));
}

/// Corrupting any byte of DepthNet's int8 tensors other than weights (requant pairs, zero
/// points, residual multipliers and shifts, the context units, biases, the exp table; CRC
/// resealed) never panics: the engine runs or reports a typed error.
#[test]
fn corrupted_int8_depthnet_tensors_never_panic() {
    let cfg = &TINY;
    let necks = f32_necks(cfg, 1);
    let good = int8_blob(cfg);
    let regions: Vec<_> = crn_tests::blob_regions(&good)
        .into_iter()
        .filter(|r| r.name.starts_with("model.backbone_img.depth_net.") && !r.name.ends_with(".weight"))
        .collect();
    assert!(regions.len() >= 38, "{}", regions.len());
    assert!(regions.iter().any(|r| r.name.ends_with(".exp")));
    let (_, err) = crn_tests::corrupt_and_run(&good, &regions, 150, 0x2545_f491_4f6c_dd1d, |bad| {
        run_depthnet(cfg, bad, &necks).is_ok()
    });
    assert!(err > 4, "corruption should often be caught ({err})");
}

/// `tiny-r50`: its image neck is int8 (§21), so DepthNet quantizes each branch slice of the
/// supplied `camera.neck` with that branch's output parameters, all on the reduce_conv's input
/// zero point, the scale ratios folded into the reduce_conv (§17, as for ResNet-18); the
/// `camera.neck` range is no longer a calibration input of the reduce_conv.
const TINY_R50: ModelConfig = crn_core::config::TINY_R50;

/// DepthNet of a ResNet-50 configuration alone on the f32 necks: its input grids are the int8
/// neck branches' (the reduce_conv's input is their union, scale of the widest), the outputs
/// on their grids and close to the f32 DepthNet's. Before the ResNet-50 neck was int8 the
/// whole neck was quantized at the boundary with one grid (measured then: camera.depth rel L2
/// 3.1e-2, cosine 0.99951 end to end; `tests/int8_r50.rs` measures the int8 neck end to end).
#[test]
fn int8_depthnet_reads_the_resnet50_neck_on_its_branch_grids() {
    let cfg = &TINY_R50;
    let necks = f32_necks(cfg, 2);
    let q = int8_blob(cfg);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let input = b.qparams(&format!("{}.input", layer_name(cfg, LayerId::DepthReduce))).expect("input");
    let branches: Vec<QParams> = (0..4u8)
        .map(|branch| {
            let name = format!("{}.output", layer_name(cfg, LayerId::ImgNeck { branch }));
            b.qparams(&name).expect("the ResNet-50 neck branches are int8")
        })
        .collect();
    let widest = branches.iter().map(|p| p.scale).fold(0.0f32, f32::max);
    assert_eq!(input.scale, widest, "the reduce_conv's input scale is the widest branch's");
    assert!(branches.iter().all(|p| p.zero_point == input.zero_point));
    let x = run_depthnet(cfg, &q, &necks).expect("int8");
    let reference = run_depthnet(cfg, &f32_blob(cfg), &necks).expect("f32");
    for v in &x.stages["camera.depth"] {
        assert_eq!(v * 32768.0, (v * 32768.0).round());
    }
    // Measured: camera.depth rel L2 3.316e-2, cosine 0.999451; camera.context 9.302e-3,
    // 0.999957 (the f16 neck quantized at the boundary: 3.48e-2 / 0.999394, 8.40e-3). The
    // bounds are the `tiny` ones.
    for (name, bound_rel, bound_cos) in [("camera.depth", 4e-2, 0.9993), ("camera.context", 1e-2, 0.99995)] {
        let c = compare_tensor(&reference.stages[name], &x.stages[name], None).expect("compare");
        println!("tiny-r50 {name:<15} rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
        assert!(c.rel_l2 < bound_rel && c.cosine > bound_cos && c.rel_l2 > 1e-4, "{name}: {c:?}");
    }
}
