//! Runs that hand over from one path to another at a stage (`crn_harness::sequence::run_from`)
//! and the detection error budget built on them (`error_budget`, `crn report fidelity
//! --budget`).

use crn_core::config::{ModelConfig, TemporalConfig, TemporalMode, TINY};
use crn_core::pipeline::Stage;
use crn_core::weights::blob::{Precision, Rounding};
use crn_harness::checkpoint;
use crn_harness::int8::{convert_with_default_calibration, Int8Options};
use crn_harness::sequence::{
    error_budget, error_budget_text, handover_stages, match_sequence, run_from, run_sequence, SequenceRun,
};
use crn_harness::synthetic_weights::synthetic_state_dict;

fn blob(cfg: &ModelConfig, precision: Precision) -> Vec<u8> {
    let sd = synthetic_state_dict(cfg, 0);
    if precision == Precision::Int8 {
        let opts = Int8Options { rounding: Rounding::SingleTiesUp, ..Int8Options::default() };
        convert_with_default_calibration(cfg, &sd, None, 0, opts).expect("int8 convert")
    } else {
        checkpoint::convert_to(cfg, &sd, precision).expect("convert")
    }
}

fn streaming() -> ModelConfig {
    ModelConfig { temporal: TemporalConfig { mode: TemporalMode::Streaming, ..TINY.temporal }, ..TINY }
}

#[test]
fn handover_points_leave_out_the_stages_that_need_their_predecessor() {
    let names = |cfg: &ModelConfig, run: &SequenceRun| -> Vec<&str> {
        handover_stages(cfg, run).iter().map(|s| s.name()).collect()
    };
    let from_images = SequenceRun::default();
    let from_camera = SequenceRun { images: false, ..SequenceRun::default() };
    // Exact temporal fusion re-pools past frames from the feature ring the pooling fills, and
    // runs MFA on them: neither MFA nor temporal fusion can start a run.
    assert_eq!(names(&TINY, &from_images), ["camera", "radar", "rvt", "pool", "head", "decode"]);
    assert_eq!(names(&TINY, &from_camera), ["radar", "rvt", "pool", "head", "decode"]);
    // Streaming fusion warps cached MFA outputs: MFA can start a run, temporal fusion cannot.
    assert_eq!(
        names(&streaming(), &from_images),
        ["camera", "radar", "rvt", "pool", "mfa", "head", "decode"]
    );
    // Without temporal fusion in the run, MFA is a handover point in exact mode too.
    let to_mfa = SequenceRun { to: Stage::Mfa, ..SequenceRun::default() };
    assert_eq!(names(&TINY, &to_mfa), ["camera", "radar", "rvt", "pool", "mfa"]);

    let f = blob(&TINY, Precision::F32);
    let run = SequenceRun { frames: 1, ..SequenceRun::default() };
    let frames = run_sequence(&TINY, &f, &run, |_| {}).expect("f32");
    for bad in [Stage::Image, Stage::Mfa, Stage::Temporal] {
        let e = run_from(&TINY, &f, &run, &frames, bad).expect_err("not a handover point");
        assert!(e.contains(&format!("cannot hand over at {}", bad.name())) && e.contains("exact"), "{e}");
    }
    // The budget checks its stages before it runs anything, and needs detections.
    let e = error_budget(&TINY, &f, &f, &run, Some(&[Stage::Pool, Stage::Temporal]), |_| {})
        .expect_err("temporal");
    assert!(e.contains("cannot hand over at temporal"), "{e}");
    let e = error_budget(&TINY, &f, &f, &to_mfa, None, |_| {}).expect_err("no decode");
    assert!(e.contains("through decode"), "{e}");
}

/// A path handed over to itself at any stage reproduces its own run byte for byte: every
/// tensor the second half produces and the detections. This fails when a handover leaves out
/// a tensor the later stages read (they would see zeros or stale arena contents).
#[test]
fn a_path_handed_over_to_itself_reproduces_its_run() {
    let run = SequenceRun { frames: 2, ..SequenceRun::default() };
    for (cfg, precision) in [(TINY, Precision::F32), (TINY, Precision::F16), (streaming(), Precision::F32)] {
        let b = blob(&cfg, precision);
        let whole = run_sequence(&cfg, &b, &run, |_| {}).expect("run");
        for s in handover_stages(&cfg, &run) {
            let tail = run_from(&cfg, &b, &run, &whole, s).expect("tail");
            for (f, (w, t)) in whole.iter().zip(&tail).enumerate() {
                let what =
                    format!("{precision:?} {:?}, handover at {}, frame {f}", cfg.temporal.mode, s.name());
                assert!(!t.tensors.is_empty() || s == Stage::Decode, "{what}: no tensors");
                for (name, data) in &t.tensors {
                    let want =
                        w.tensors.get(name).unwrap_or_else(|| panic!("{what}: {name} not in the whole run"));
                    let same = data.len() == want.len()
                        && data.iter().zip(want).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{what}: {name} differs");
                }
                assert!(!w.detections.is_empty(), "{what}");
                assert_eq!(t.detections, w.detections, "{what}: detections");
            }
        }
    }
}

/// The int8 detection budget on `tiny` (3 frames): its structure, and the measured split of
/// the miss of the 95 % detection target (docs/int8-contract.md §14).
#[test]
fn int8_error_budget_locates_the_detection_miss() {
    let cfg = &TINY;
    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let (f, q) = (blob(cfg, Precision::F32), blob(cfg, Precision::Int8));
    let b = error_budget(cfg, &f, &q, &run, None, |_| {}).expect("budget");
    println!("{}", error_budget_text("int8", &b));
    let whole = match_sequence(
        &run_sequence(cfg, &f, &run, |_| {}).expect("f32"),
        &run_sequence(cfg, &q, &run, |_| {}).expect("int8"),
    );
    assert_eq!((b.end_to_end.matched, b.end_to_end.total), (whole.matched, whole.total));
    let stages: Vec<&str> = b.rows.iter().map(|r| r.stage).collect();
    assert_eq!(stages, ["camera", "radar", "rvt", "pool", "head", "decode"]);
    for r in &b.rows {
        for m in [r.candidate_then_f32, r.f32_then_candidate] {
            assert_eq!(m.total, whole.total, "{}", r.stage);
            assert!(m.matched <= m.total && (m.ratio - m.matched as f64 / m.total as f64).abs() < 1e-12);
        }
    }
    let row = |s: &str| b.rows.iter().find(|r| r.stage == s).expect("row");
    // The decoder is the f32 code in both blobs: the f32 decoder on the int8 head's outputs
    // gives the int8 run's detections exactly. The int8 decoder on the f32 head's outputs
    // differs only by the f16 rounding an int8 model applies to a supplied float tensor (its
    // float tensors are f16): measured 1788 of 1789.
    assert_eq!(row("decode").candidate_then_f32, b.end_to_end);
    assert!(row("decode").f32_then_candidate.ratio >= 0.998, "{:?}", row("decode"));
    // Measured (docs/int8-contract.md §14): int8 image backbone and DepthNet alone (then f32)
    // 97.3 %; the int8 front half through RVT alone 92.9 %; f32 front half, int8 from pooling
    // 90.4 %; the int8 head alone on the f32 temporal.bev 94.5 %; end to end 88.2 %. Neither
    // half alone reaches 95 %, and neither does the head alone: no precision change confined
    // to one part of the network meets the target. The pins fail when that changes (then the
    // docs and the closing note must say so).
    let r = |s: &str, first: bool| {
        let x = row(s);
        if first {
            x.candidate_then_f32.ratio
        } else {
            x.f32_then_candidate.ratio
        }
    };
    assert!(r("radar", true) >= 0.95, "{b:?}");
    assert!((0.88..0.95).contains(&r("pool", true)), "{b:?}");
    assert!((0.85..0.95).contains(&r("pool", false)), "{b:?}");
    assert!((0.90..0.95).contains(&r("head", false)), "{b:?}");
}

/// The weight-rounding blob (`crn_harness::int8::weights_on_int8_grid`) checked against §14's
/// weight rule written out here in f64: every int8 conv / linear weight of a selected stage is
/// an integer multiple `q · max|w[oc]| / 127` with `|q| ≤ 127` within half a step of the f32
/// weight; every other tensor is the f32 blob's, byte for byte; selecting nothing gives the
/// f32 blob itself.
#[test]
fn weights_on_the_int8_grid_follow_the_weight_rule() {
    use crn_core::weights::blob::Blob;
    use crn_core::weights::manifest::{layer_ids, layer_spec, LayerKind};
    use crn_harness::aligned::AlignedBuf;
    use crn_harness::int8::{layer_stage, weights_on_int8_grid};
    let cfg = &TINY;
    let sd = synthetic_state_dict(cfg, 0);
    let f = blob(cfg, Precision::F32);
    assert_eq!(weights_on_int8_grid(cfg, &sd, |_| false).expect("none"), f);
    let g = weights_on_int8_grid(cfg, &sd, |s| s != Stage::Head).expect("all but the head");
    let (fb, gb) = (AlignedBuf::new(&f), AlignedBuf::new(&g));
    let (fb, gb) =
        (Blob::parse(fb.as_bytes(), cfg).expect("f32"), Blob::parse(gb.as_bytes(), cfg).expect("grid"));
    assert_eq!(fb.tensor_count(), gb.tensor_count());
    let floats = |b: &[u8]| -> Vec<f64> {
        b.chunks_exact(4).map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect()
    };
    let mut rounded = std::collections::BTreeMap::<&str, usize>::new();
    let mut names = Vec::new();
    for id in layer_ids(cfg) {
        let Some(stage) = layer_stage(cfg, id) else { continue };
        let spec = layer_spec(cfg, id);
        *rounded.entry(stage.name()).or_default() += 1;
        if stage == Stage::Head {
            continue;
        }
        let name = format!("{}.weight", spec.name);
        let (w, q) = (
            floats(fb.find(&name).expect("f32 weight").data),
            floats(gb.find(&name).expect("grid weight").data),
        );
        // Output channel of flat index i: axis 1 for a transposed conv (IOHW), else axis 0.
        let per = w.len() / (spec.in_ch * spec.out_ch);
        let oc = |i: usize| match spec.kind {
            LayerKind::ConvTranspose2d { .. } => (i / per) % spec.out_ch,
            _ => i / (per * spec.in_ch),
        };
        let mut max_abs = vec![0f64; spec.out_ch];
        for (i, v) in w.iter().enumerate() {
            max_abs[oc(i)] = max_abs[oc(i)].max(v.abs());
        }
        let mut moved = 0;
        for (i, (&a, &b)) in w.iter().zip(&q).enumerate() {
            let step = if max_abs[oc(i)] > 0.0 { max_abs[oc(i)] / 127.0 } else { 1.0 };
            let k = b / step;
            assert!(
                (k - k.round()).abs() < 1e-3 && k.round().abs() <= 127.0,
                "{name}[{i}]: {b} is not on the grid of step {step}"
            );
            assert!((a - b).abs() <= 0.5 * step * (1.0 + 1e-5), "{name}[{i}]: {a} → {b}, step {step}");
            moved += usize::from(a != b);
        }
        assert!(moved > w.len() / 2, "{name}: only {moved} of {} weights rounded", w.len());
        names.push(name);
    }
    // Every other tensor (biases, LayerNorms, embeddings, the head's weights) is unchanged.
    for i in 0..fb.tensor_count() {
        let (a, b) = (fb.entry(i).expect("entry"), gb.entry(i).expect("entry"));
        assert_eq!(a.name, b.name);
        if !names.iter().any(|n| n == a.name) {
            assert_eq!(a.data, b.data, "{} changed", a.name);
        }
    }
    // The int8 model's conv and linear layers, by the stage that runs them (tiny: 24 image,
    // 10 DepthNet, 15 radar, 4 RVT, 13 MFA, 1 temporal reduce_conv, 92 head convs).
    let expect = [
        ("camera", 10),
        ("head", 92),
        ("image", 24),
        ("mfa", 13),
        ("radar", 15),
        ("rvt", 4),
        ("temporal", 1),
    ];
    assert_eq!(rounded.into_iter().collect::<Vec<_>>(), expect);
}

/// What the int8 weights alone cost on `tiny` (3 frames): f32 activations with the int8 model's
/// weights on their grid. Measured (docs/int8-contract.md §14): 94.58 % of the f32 detections
/// with every int8 layer's weights rounded — below the 95 % target before any activation is
/// quantized — and 96.9 % (RVT's 4 layers) to 99.2 % (the image backbone) with one stage's.
#[test]
fn int8_weights_alone_miss_the_detection_target() {
    use crn_harness::int8::{weight_rounding_budget, weight_rounding_text};
    let cfg = &TINY;
    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let sd = synthetic_state_dict(cfg, 0);
    let rows = weight_rounding_budget(cfg, &sd, &run, |_| {}).expect("budget");
    println!("{}", weight_rounding_text(&rows));
    let names: Vec<&str> = rows.iter().map(|r| r.stages).collect();
    assert_eq!(names, ["all", "image", "camera", "radar", "rvt", "mfa", "temporal", "head"]);
    let all = rows[0].matched;
    assert_eq!(rows[0].layers, rows[1..].iter().map(|r| r.layers).sum::<usize>());
    for r in &rows {
        assert_eq!(r.matched.total, all.total, "{}", r.stages);
        assert!(r.matched.matched < r.matched.total, "{}: rounding changed no detection", r.stages);
    }
    // The pins fail when the finding changes (then the docs and the closing note must say so).
    assert!((0.93..0.95).contains(&all.ratio), "{rows:?}");
    assert!(rows[1..].iter().all(|r| r.matched.ratio > all.ratio && r.matched.ratio < 0.995), "{rows:?}");
    let e = weight_rounding_budget(cfg, &sd, &SequenceRun { to: Stage::Head, ..run }, |_| {})
        .expect_err("no decode");
    assert!(e.contains("decode"), "{e}");
}
