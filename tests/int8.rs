//! The int8 model against the f32 model on the built-in synthetic sequence (same synthetic
//! weights; int8 blob calibrated on the sequence of seed 1, evaluated on seed 0): the issue's
//! int8 fidelity targets, the integer grid of the int8 head's outputs, repeatability, the
//! rounding-rule field, golden CRC32s and the blob consistency checks.
//!
//! In today's int8 model the image backbone and neck, DepthNet (§17), the BEV pooling (§9),
//! MFA (dense, §18), temporal fusion's stack and reduce_conv and the head (trunk, neck,
//! CenterHead) are int8; the radar stream and RVT run f16 (`docs/int8-contract.md` §14). The
//! head's own int8 error is measured by running the head alone on the f32 run's
//! `temporal.bev` (MFA's alone: `tests/int8_mfa.rs`).

use crn_core::config::{ModelConfig, TINY};
use crn_core::pipeline::Stage;
use crn_core::stages::head::{layer_name, HEAD_OUTPUTS, HEAD_TASKS};
use crn_core::weights::blob::{self, Precision, Rounding};
use crn_core::weights::manifest::LayerId;
use crn_harness::checkpoint;
use crn_harness::fidelity::{compare_tensor, Precision as FP, Thresholds};
use crn_harness::int8::{convert_with_default_calibration, Int8Options};
use crn_harness::sequence::{
    fidelity_report, run_sequence, run_stage_alone, Comparison, FrameOutputs, SequenceRun,
};
use crn_harness::synthetic_weights::synthetic_state_dict;
use crn_tests::{accumulator_grid, blob_entry, patched_i32, patched_zero_point, renamed_entry};

fn f32_blob(cfg: &ModelConfig) -> Vec<u8> {
    checkpoint::convert(cfg, &synthetic_state_dict(cfg, 0)).expect("convert")
}

fn int8_blob(cfg: &ModelConfig, rounding: Rounding) -> Vec<u8> {
    let opts = Int8Options { rounding, ..Int8Options::default() };
    convert_with_default_calibration(cfg, &synthetic_state_dict(cfg, 0), None, 0, opts).expect("int8 convert")
}

fn run(cfg: &ModelConfig, blob: &[u8], frames: usize) -> Vec<FrameOutputs> {
    run_sequence(cfg, blob, &SequenceRun { frames, ..SequenceRun::default() }, |_| {}).expect("run")
}

#[test]
fn int8_fidelity_targets() {
    let cfg = &TINY;
    let seq = SequenceRun { frames: 3, ..SequenceRun::default() };
    let (a, q) = (f32_blob(cfg), int8_blob(cfg, Rounding::SingleTiesUp));
    let r = fidelity_report(cfg, &a, &q, FP::Int8, &seq, Comparison::EndToEnd, |_| {}).expect("report");
    println!("{}", r.to_text());
    assert!(
        r.scenes.contains(
            "int8 stages: image backbone and neck, DepthNet, radar stream, RVT, BEV pooling, MFA, temporal fusion, head"
        ),
        "{}",
        r.scenes
    );
    assert_eq!(r.rows.len(), 16);
    for row in &r.rows {
        let c = row.result.as_ref().unwrap_or_else(|e| panic!("{}: {e:?}", row.name));
        assert!(c.ref_norm > 0.0 && c.rel_l2.is_finite(), "{}", row.name);
        let int8_stage = row.name.starts_with("head.")
            || [
                "camera.neck",
                "camera.context",
                "camera.depth",
                "radar.context",
                "radar.occupancy",
                "rvt.frustum",
                "pool.bev",
                "mfa.out",
                "temporal.bev",
            ]
            .contains(&row.name.as_str());
        // The int8 stage outputs handed on as grid values (and only they) have an LSB histogram
        // (camera.neck in the smallest branch step, so the others' errors count more LSBs).
        let on_grid = ["camera.neck", "pool.bev", "mfa.out", "temporal.bev"].contains(&row.name.as_str());
        assert_eq!(c.lsb.is_some(), on_grid, "{}", row.name);
        if let Some(h) = &c.lsb {
            let near: u64 = h.bins[..4].iter().sum();
            assert!(near * 5 > 4 * h.bins.iter().sum::<u64>(), "{}: {h:?}", row.name);
            assert!(h.max_lsb < 64, "{}: {h:?}", row.name);
        }
        if int8_stage {
            // The int8 stages: far from f16's error (they ran), but at least the cosine
            // target for the named tensors (0.99) at every int8 stage output. Measured: cosine
            // ≥ 0.99220 (head.vel) at the head outputs, 0.99612 at temporal.bev, 0.99670 at
            // mfa.out, 0.99965 at rvt.frustum (rel L2 2.75e-2), 0.99876 at radar.context (rel
            // L2 4.99e-2), 0.99993 at radar.occupancy (1.17e-2). Since the synthetic head's
            // output convs have a trained head's magnitudes (`synthetic_weights`), the velocity
            // and yaw outputs are small next to the error carried in from temporal.bev (head.vel
            // 0.99420 → 0.99220, head.rot 0.99508 → 0.99317; the int8 arithmetic is unchanged).
            assert!(c.rel_l2 > 1e-2 && c.cosine > 0.99, "{}: {c:?}", row.name);
        } else if row.name == "camera.image" {
            // The f16 stage with no int8 stage before it.
            assert!(c.rel_l2 < 1e-2 && c.cosine > 0.9999, "{}: {c:?}", row.name);
        } else {
            // f16 stages downstream of the int8 backbone carry its error.
            assert!(c.rel_l2 < 5e-2 && c.cosine > 0.999, "{}: {c:?}", row.name);
        }
    }
    // The heatmap cosine target (≥ 0.99) is met; the detection target (≥ 95 % of the f32
    // detections with score > 0.3 matched within 0.5 m) is not: measured 88.2 % (1578 / 1789).
    // With the earlier synthetic head (plain fan-in output convs: offsets of tens of cells,
    // scores saturated at 1 on half the map) it was 64.6 % (1146 / 1773): the 9.4 % relative
    // error on head.reg moved most centres by more than 0.5 m. With a trained head's output
    // magnitudes (`synthetic_weights::HEAD_OUTPUT_TARGETS`) the misses are peaks that move to
    // a neighbouring cell or swap in NMS: of the 211, 76 have a same-class int8 detection
    // within 1 m (docs/int8-contract.md §14). The test pins the miss: it fails if another
    // target is missed, or if this one starts being met (then the docs and the closing note
    // must say so).
    let violations: Vec<String> = Thresholds::default()
        .check(&r)
        .into_iter()
        .map(|v| format!("{}:{}", v.tensor.unwrap_or_else(|| "detections".into()), v.metric))
        .collect();
    assert_eq!(violations, ["detections:detection_match"]);
    let d = r.detections.as_ref().expect("detections compared");
    println!("int8 detections matched {} / {} = {:.4}", d.matched, d.total, d.ratio);
    assert!(d.total > 1000 && d.ratio >= 0.87 && d.ratio < 0.95, "{d:?}");

    // The head's own int8 error: the int8 head alone on the f32 run's temporal.bev.
    let reference = run_sequence(cfg, &a, &seq, |_| {}).expect("f32");
    let alone = run_stage_alone(cfg, &q, &seq, &reference, Stage::Head).expect("head alone");
    for o in HEAD_OUTPUTS {
        let name = format!("head.{}", o.name());
        let (x, y): (Vec<f32>, Vec<f32>) = reference
            .iter()
            .zip(&alone)
            .flat_map(|(r, c)| {
                r.tensors[name.as_str()].iter().copied().zip(c.tensors[name.as_str()].iter().copied())
            })
            .unzip();
        let c = compare_tensor(&x, &y, None).expect("compare");
        println!("head alone {name:<13} cosine {:.6} rel_l2 {:.3e}", c.cosine, c.rel_l2);
        assert!(c.cosine >= 0.99, "{name}: {c:?}");
        // Not the f32 values: the int8 head ran.
        assert!(c.rel_l2 > 1e-4, "{name}: {c:?}");
    }
}

/// Every head output value is `acc · s[c]` for an integer accumulator `acc` and its channel's
/// accumulator unit `s[c]` (the real-output boundary of §15), the f32 path's are not, and two
/// runs are byte-identical.
#[test]
fn int8_head_outputs_come_from_integer_accumulators_and_repeat() {
    let cfg = &TINY;
    let q = int8_blob(cfg, Rounding::SingleTiesUp);
    let aligned = checkpoint::AlignedBlob::new(&q);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    assert_eq!(b.precision(), Precision::Int8);
    let on_grid = |f: &FrameOutputs| -> (usize, usize) {
        let (mut on, mut off) = (0, 0);
        let plane = cfg.bev_cells();
        for o in HEAD_OUTPUTS {
            let data = &f.tensors[format!("head.{}", o.name()).as_str()];
            for t in 0..HEAD_TASKS {
                let id = LayerId::HeadTaskOut { task: t as u8, out: o as u8 };
                let ch = o.channels(cfg.head.task_classes[t]);
                let unit = b.f32(&format!("{}.scale", layer_name(cfg, id)), &[ch]).expect("scale");
                let first = cfg.head.output_offset(o, t);
                for (c, &s) in unit.iter().enumerate() {
                    let (a, b) = accumulator_grid(&data[(first + c) * plane..(first + c + 1) * plane], s);
                    (on, off) = (on + a, off + b);
                }
            }
        }
        (on, off)
    };
    let x = run(cfg, &q, 2);
    for f in &x {
        let (on, off) = on_grid(f);
        assert!(on > 10_000 && off == 0, "{on} on the grid, {off} off");
    }
    let (_, off) = on_grid(&run(cfg, &f32_blob(cfg), 1)[0]);
    assert!(off > 10_000, "the f32 head is not on the accumulator grid ({off})");
    // temporal.bev is the int8 reduce_conv's output on its grid, `(q − z)·s` exactly, so the
    // head quantizes it back without loss (§14).
    let reduce = b.qparams(&format!("{}.output", layer_name(cfg, LayerId::TemporalReduce))).expect("qparams");
    let stem = b.qparams(&format!("{}.input", layer_name(cfg, LayerId::HeadStem))).expect("qparams");
    assert_eq!(reduce, stem, "the head's input parameters are the reduce_conv's output parameters");
    // camera.neck: each branch's slice is its int8 output on the branch's grid (§14).
    let slice = cfg.feat_h() * cfg.feat_w() * cfg.image.neck_branch_channels;
    for f in &x {
        for (i, chunk) in f.tensors["camera.neck"].chunks_exact(slice).enumerate() {
            let id = LayerId::ImgNeck { branch: (i % 4) as u8 };
            let p = b.qparams(&format!("{}.output", layer_name(cfg, id))).expect("qparams");
            for &v in chunk {
                let q = p.quantize(v);
                assert_eq!(
                    ((q as i32 - p.zero_point) as f32 * p.scale).to_bits(),
                    v.to_bits(),
                    "branch {i}: {v}"
                );
            }
        }
    }
    for f in &x {
        for &v in &f.tensors["temporal.bev"] {
            let q = reduce.quantize(v);
            assert_eq!(((q as i32 - reduce.zero_point) as f32 * reduce.scale).to_bits(), v.to_bits(), "{v}");
        }
    }
    assert_eq!(x, run(cfg, &q, 2), "two int8 runs differ");
}

/// The blob's rounding field selects the requantization rule: the double-rounding blob differs
/// from the single-rounding one in some head bytes, and both meet the fidelity target.
#[test]
fn int8_rounding_rule_is_honoured() {
    let cfg = &TINY;
    let single = run(cfg, &int8_blob(cfg, Rounding::SingleTiesUp), 1);
    let double_blob = int8_blob(cfg, Rounding::Double);
    assert_eq!(double_blob[blob::header::ROUNDING], Rounding::Double as u8);
    let double = run(cfg, &double_blob, 1);
    let reference = run(cfg, &f32_blob(cfg), 1);
    let mut differ = 0;
    for name in ["head.heatmap", "head.reg", "head.dim"] {
        let (s, d) = (&single[0].tensors[name], &double[0].tensors[name]);
        differ += s.iter().zip(d).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        let c = compare_tensor(&reference[0].tensors[name], d, None).expect("compare");
        assert!(c.cosine >= 0.99, "{name} double rounding: {c:?}");
    }
    assert!(differ > 0, "single and double rounding gave the same bytes");
    // The radar stream is int8 in both (§19): the rule reaches it too.
    let (s, d) = (&single[0].tensors["radar.context"], &double[0].tensors["radar.context"]);
    assert!(s.iter().zip(d).any(|(a, b)| a.to_bits() != b.to_bits()), "radar.context: same bytes");
    let c = compare_tensor(&reference[0].tensors["radar.context"], d, None).expect("compare");
    assert!(c.cosine >= 0.99, "radar.context double rounding: {c:?}");
}

/// A blob whose layers disagree on a tensor's zero point is an error, not wrong numbers; a
/// missing residual-add tensor is a missing weight.
#[test]
fn int8_blob_consistency_is_checked() {
    use crn_core::pipeline::{Engine, FrameInputs, NoObserver, StageRange};
    let cfg = &TINY;
    let good = int8_blob(cfg, Rounding::SingleTiesUp);
    let shared = layer_name(cfg, LayerId::HeadShared);
    let bev = vec![0.25f32; cfg.mfa_embed * cfg.bev_cells()];
    let run_head = |bytes: &[u8]| -> crn_core::Result<()> {
        let aligned = checkpoint::AlignedBlob::new(bytes);
        let mut arena = crn_harness::aligned::AlignedBuf::zeroed(crn_core::plan::plan(cfg).arena_bytes);
        let mut e = Engine::new(cfg, aligned.as_bytes(), arena.as_bytes_mut())?;
        let inputs = FrameInputs { temporal_bev: Some(&bev), ..FrameInputs::default() };
        let range = StageRange::new(Stage::Head, Stage::Head)?;
        e.run(&inputs, range, &mut NoObserver).map(|_| ())
    };
    run_head(&good).expect("the converter's blob runs");
    let input = format!("{shared}.input");
    let aligned = checkpoint::AlignedBlob::new(&good);
    let zp = blob::Blob::parse(aligned.as_bytes(), cfg).unwrap().qparams(&input).unwrap().zero_point;
    let bad = patched_zero_point(&good, &input, if zp == 0 { 1 } else { 0 });
    assert_eq!(run_head(&bad), Err(crn_core::Error::QuantChain));
    // An out-of-range zero point is rejected when the weights are read.
    assert!(matches!(run_head(&patched_zero_point(&good, &input, 300)), Err(crn_core::Error::Quant(_))));
    // Renaming a block's residual-add tensor leaves the layer without it.
    let add = format!("{}.add", layer_name(cfg, LayerId::HeadBlock { layer: 2, block: 1, conv: 1 }));
    assert_eq!(run_head(&renamed_entry(&good, &add)), Err(crn_core::Error::WeightMissing));
    // The pooling's parameters (§9): missing, or an invalid (M, shift) pair, or an invalid zero
    // point, is an error when the weights are read.
    use crn_core::weights::model::{POOL_OUTPUT, POOL_REQUANT};
    assert_eq!(run_head(&renamed_entry(&good, POOL_REQUANT)), Err(crn_core::Error::WeightMissing));
    let bad = patched_zero_point(&good, POOL_OUTPUT[1], -129);
    assert!(matches!(run_head(&bad), Err(crn_core::Error::Quant(_))));
    // M = 1 (below 2^30) for the image half.
    let bad = patched_i32(&good, blob_entry(&good, POOL_REQUANT).at, 1);
    assert!(matches!(run_head(&bad), Err(crn_core::Error::Quant(_))));
}

/// CRC32 of every stage output of frame 1 of the 2-frame sequence (tiny, seed 0, raw images →
/// decode) of the int8 model (calibrated by default: 4 keyframes of seed 1), and of the
/// detections. `camera.image` (no int8 stage before it) equals `tests/precision.rs`'s
/// GOLDEN_F16 (the int8 blob's f16 part is the f16 blob's). A change of any output byte shows
/// here.
#[test]
fn golden_crcs_int8() {
    let cfg = &TINY;
    let out = run(cfg, &int8_blob(cfg, Rounding::SingleTiesUp), 2);
    let f = &out[1];
    let mut got: Vec<(&str, u32)> =
        crn_core::pipeline::TENSORS.iter().filter_map(|t| f.crc(t.name()).map(|c| (t.name(), c))).collect();
    got.push(("detections", f.detections_crc()));
    for (n, c) in &got {
        println!("int8 {n:<16} {c:08x}");
    }
    assert_eq!(got, GOLDEN_INT8);
}

const GOLDEN_INT8: &[(&str, u32)] = &[
    ("camera.image", 0xde0e7a93),
    ("camera.neck", 0x00598e15),
    ("camera.context", 0x1849d943),
    ("camera.depth", 0x98a86638),
    ("radar.context", 0x168ae209),
    ("radar.occupancy", 0xc01098a9),
    ("rvt.frustum", 0x1d50491b),
    ("pool.bev", 0xb189a836),
    ("mfa.out", 0x2244050f),
    ("temporal.bev", 0x63216b47),
    ("head.heatmap", 0x6948173c),
    ("head.reg", 0xf1cb087a),
    ("head.height", 0x21009fb2),
    ("head.dim", 0x4d5efde8),
    ("head.rot", 0xf5e82e08),
    ("head.vel", 0x9e3d096e),
    ("detections", 0x0909e7d9),
];

/// The per-layer report: a row for every int8 output of the head (conv2 outputs are fused into
/// the residual sums, so not among them), errors growing along the trunk, the stem within its
/// input's and own rounding, little saturation with the default calibration.
#[test]
fn int8_layer_report() {
    use crn_harness::int8::{layer_report, layer_report_text};
    let cfg = &TINY;
    let run = SequenceRun { frames: 2, ..SequenceRun::default() };
    let rows =
        layer_report(cfg, &f32_blob(cfg), &int8_blob(cfg, Rounding::SingleTiesUp), &run).expect("layers");
    println!("{}", layer_report_text(&rows));
    let row = |id: LayerId| {
        let n = layer_name(cfg, id).to_string();
        rows.iter().find(|r| r.name == n).unwrap_or_else(|| panic!("{n} missing"))
    };
    let add = |layer: u8, block: u8| {
        let n =
            crn_core::stages::head::add_name(cfg, LayerId::HeadBlock { layer, block, conv: 1 }).to_string();
        rows.iter().find(|r| r.name == n).unwrap_or_else(|| panic!("{n} missing"))
    };
    let head_layers = crn_core::weights::manifest::layer_ids(cfg)
        .into_iter()
        .filter(|&id| {
            crn_core::weights::model::int8_layer(cfg, id) && layer_name(cfg, id).starts_with("model.head.")
        })
        .count();
    // Every head layer but the 6 conv2s, plus the 6 residual sums.
    assert_eq!(rows.len(), head_layers);
    assert!(rows.iter().all(|r| !r.name.ends_with("conv2")));
    let stem = row(LayerId::HeadStem);
    let own = stem.own_rounding.expect("int8 output");
    // The stem carries the input's rounding and its own (both ≈ 0.5 %), nothing else.
    assert!(stem.comparison.rel_l2 < 3.0 * own && own > 1e-3 && own < 1e-2, "{stem:?}");
    let h = stem.comparison.lsb.as_ref().expect("LSB histogram");
    assert!(h.bins[0] + h.bins[1] > 95 * h.bins.iter().sum::<u64>() / 100, "{h:?}");
    // The error accumulates along the trunk.
    assert!(add(3, 1).comparison.rel_l2 > 2.0 * add(1, 0).comparison.rel_l2);
    for r in &rows {
        assert!(r.saturated.unwrap_or(0.0) < 1e-2, "{}: {:?}", r.name, r.saturated);
        assert!(r.comparison.cosine > 0.998, "{}: {:?}", r.name, r.comparison);
        // Real outputs have no int8 grid.
        let real = r.name.contains("task_heads") && !r.name.ends_with(".0.conv");
        assert_eq!(r.own_rounding.is_none(), real, "{}", r.name);
    }
}

/// Corrupting any byte of an int8 layer's tensors (requant pairs, zero points, residual
/// multipliers and shifts, accumulator scales, weights, biases; the CRC resealed) never panics
/// the engine: it runs, or it reports a typed error.
#[test]
fn corrupted_int8_tensors_never_panic() {
    use crn_core::pipeline::{Engine, FrameInputs, NoObserver, StageRange};
    let cfg = &TINY;
    let good = int8_blob(cfg, Rounding::SingleTiesUp);
    let bev = vec![0.5f32; cfg.mfa_embed * cfg.bev_cells()];
    // Data regions of the head's int8 tensors, from the table.
    let regions: Vec<_> = crn_tests::blob_regions(&good)
        .into_iter()
        .filter(|r| r.name.starts_with("model.head.") && !r.name.ends_with(".weight"))
        .collect();
    assert!(regions.len() > 100, "{}", regions.len());
    let (_, err) = crn_tests::corrupt_and_run(&good, &regions, 120, 0x9e37_79b9_7f4a_7c15, |bad| {
        let aligned = checkpoint::AlignedBlob::new(bad);
        let mut arena = crn_harness::aligned::AlignedBuf::zeroed(crn_core::plan::plan(cfg).arena_bytes);
        Engine::new(cfg, aligned.as_bytes(), arena.as_bytes_mut())
            .and_then(|mut e| {
                let inputs = FrameInputs { temporal_bev: Some(&bev), ..FrameInputs::default() };
                e.run(&inputs, StageRange::new(Stage::Head, Stage::Decode)?, &mut NoObserver).map(|_| ())
            })
            .is_ok()
    });
    assert!(err > 4, "corruption should often be caught ({err})");
}

/// The memory target: the int8 activation arena of CRN_R18 is at most 30 % of the f32
/// arena (`crn plan --config crn-r18 --precision int8`; 46.47 MiB of 155.41 MiB = 29.9 % when
/// `mfa.out` became an int8 buffer).
#[test]
fn crn_r18_int8_arena_within_thirty_percent_of_f32() {
    use crn_core::plan::{plan, plan_for};
    let cfg = &crn_core::config::CRN_R18;
    let (f, q) = (plan(cfg), plan_for(cfg, Precision::Int8));
    assert!(
        10 * q.arena_bytes <= 3 * f.arena_bytes,
        "int8 arena {} B is {:.2} % of f32 {} B",
        q.arena_bytes,
        100.0 * q.arena_bytes as f64 / f.arena_bytes as f64,
        f.arena_bytes
    );
}
