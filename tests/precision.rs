//! The f16 path against the f32 path on the built-in synthetic sequence (same weights, f16 blob
//! converted from the same folded f32 tensors): the fidelity report and its targets, the f16
//! contract's grid, repeatability, and golden CRC32s per stage and precision.

use std::collections::BTreeSet;

use crn_core::config::{ModelConfig, TINY};
use crn_core::weights::blob::Precision;
use crn_harness::fidelity::{Precision as FP, Thresholds};
use crn_harness::sequence::{fidelity_report, run_sequence, Comparison, FrameOutputs, SequenceRun};
use crn_harness::{checkpoint, synthetic_weights};

fn blob(cfg: &ModelConfig, precision: Precision) -> Vec<u8> {
    let sd = synthetic_weights::synthetic_state_dict(cfg, 0);
    checkpoint::convert_to(cfg, &sd, precision).expect("convert")
}

fn outputs(cfg: &ModelConfig, precision: Precision, run: &SequenceRun) -> Vec<FrameOutputs> {
    run_sequence(cfg, &blob(cfg, precision), run, |_| {}).expect("run")
}

/// Tensors where the f16 path misses the relative-L2 target of 1e-3 (measured with
/// `crn report fidelity --config tiny --frames 3 --stage-alone`): one f16 rounding per stored
/// value accumulates through the deep conv chains (DepthNet, MFA's 2 layers, the reduce conv,
/// the head's 20 convs). End to end also the stages downstream of them. The test fails when a
/// tensor outside these lists misses the target, or when one of them starts meeting it (then
/// the list, `docs/f16-contract.md` and the closing note must say so).
const ABOVE_TARGET_END_TO_END: &[&str] = &[
    "camera.depth",
    "rvt.frustum",
    "pool.bev",
    "mfa.out",
    "temporal.bev",
    "head.heatmap",
    "head.reg",
    "head.height",
    "head.dim",
    "head.rot",
    "head.vel",
];
///
/// Alone, `head.reg`, `head.height` and `head.dim` meet the target since the synthetic head's
/// output convs were rescaled to a trained head's magnitudes (`synthetic_weights`): their
/// channel means (offsets near 0.5, log sizes up to 1.5) now dominate their norms, and relative
/// L2 is relative to the norm (measured 7.0e-4, 9.3e-4, 4.9e-4; before 1.1e-3 … 3.5e-3 with
/// zero-mean outputs). The f16 arithmetic did not change.
const ABOVE_TARGET_ALONE: &[&str] =
    &["camera.depth", "mfa.out", "temporal.bev", "head.heatmap", "head.rot", "head.vel"];

#[test]
fn f16_fidelity_report_and_targets() {
    let cfg = &TINY;
    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let (a, b) = (blob(cfg, Precision::F32), blob(cfg, Precision::F16));
    let t = Thresholds::default();
    for (mode, known) in
        [(Comparison::EndToEnd, ABOVE_TARGET_END_TO_END), (Comparison::StageAlone, ABOVE_TARGET_ALONE)]
    {
        let r = fidelity_report(cfg, &a, &b, FP::F16, &run, mode, |_| {}).expect("report");
        println!("{}", r.to_text());
        // Every stage tensor of image → decode was compared, none missing.
        assert_eq!(r.rows.len(), 16, "{mode:?}");
        for row in &r.rows {
            let c = row.result.as_ref().unwrap_or_else(|e| panic!("{}: {e:?}", row.name));
            assert!(c.ref_norm > 0.0 && c.rel_l2.is_finite(), "{}", row.name);
            // A sanity bound far from the target: f16 is not broken anywhere.
            assert!(c.rel_l2 < 1e-2 && c.cosine > 0.9999, "{mode:?} {}: {c:?}", row.name);
        }
        let above: BTreeSet<String> =
            t.check(&r).into_iter().map(|v| v.tensor.unwrap_or_else(|| "detections".into())).collect();
        let known: BTreeSet<String> = known.iter().map(|s| s.to_string()).collect();
        assert_eq!(above, known, "{mode:?}: tensors above the f16 target changed");
        if mode == Comparison::EndToEnd {
            // The int8 detection rule, applied to f16 (informative for f16: the issue sets it
            // for int8): f32 detections with score > 0.3 matched by class within 0.5 m.
            let d = r.detections.as_ref().expect("detections compared");
            println!("f16 detections matched {} / {} = {:.4}", d.matched, d.total, d.ratio);
            assert!(d.total > 100 && d.ratio >= 0.95, "{d:?}");
        }
    }
}

/// Tensors above the 1e-3 target when only the weights are f16 (every activation f32:
/// `checkpoint::f32_blob_with_f16_weights`, `crn report fidelity --precision f16
/// --weight-rounding`), end to end on `tiny`. The f16 weights alone miss the target at these
/// stages, whatever the activations are stored in: the "≤ 1e-3 at every stage" cannot
/// be met with f16 weights on this model (docs/f16-contract.md).
const ABOVE_TARGET_WEIGHTS_ALONE: &[&str] =
    &["mfa.out", "temporal.bev", "head.heatmap", "head.reg", "head.height", "head.rot", "head.vel"];

/// The f16-weights blob holds exactly the f16 blob's weights, widened: every tensor of the f16
/// blob (read back through the blob parser) equals the same tensor of the f32-with-f16-weights
/// blob, value for value. Then the measured finding: which stages the f16 weights alone put
/// above 1e-3, and that each stays below the full f16 path's error there.
#[test]
fn f16_weights_alone_miss_the_target_at_the_deep_stages() {
    use crn_core::weights::blob::{Blob, DType};
    use crn_harness::aligned::AlignedBuf;
    let cfg = &TINY;
    let sd = synthetic_weights::synthetic_state_dict(cfg, 0);
    let w16 = checkpoint::f32_blob_with_f16_weights(cfg, &sd).expect("f16 weights");
    let h = blob(cfg, Precision::F16);
    let (wb, hb) = (AlignedBuf::new(&w16), AlignedBuf::new(&h));
    let (wb, hb) =
        (Blob::parse(wb.as_bytes(), cfg).expect("f32"), Blob::parse(hb.as_bytes(), cfg).expect("f16"));
    assert_eq!(wb.precision(), Precision::F32);
    assert_eq!(wb.tensor_count(), hb.tensor_count());
    let mut compared = 0;
    for i in 0..hb.tensor_count() {
        let e = hb.entry(i).expect("entry");
        assert_eq!(e.dtype, DType::F16, "{}", e.name);
        let wide = wb.f32(e.name, e.dims()).expect("same tensor");
        for (k, (c, &v)) in e.data.chunks_exact(2).zip(wide).enumerate() {
            let half = half::f16::from_le_bytes([c[0], c[1]]).to_f32();
            assert!(half.to_bits() == v.to_bits(), "{}[{k}]: f16 blob {half}, f16-weights blob {v}", e.name);
        }
        compared += 1;
    }
    assert!(compared > 100, "{compared} tensors");

    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let f = blob(cfg, Precision::F32);
    let alone = fidelity_report(cfg, &f, &w16, FP::F16, &run, Comparison::EndToEnd, |_| {}).expect("weights");
    let full = fidelity_report(cfg, &f, &h, FP::F16, &run, Comparison::EndToEnd, |_| {}).expect("f16");
    println!("{}", alone.to_text());
    let above: BTreeSet<String> =
        Thresholds::default().check(&alone).into_iter().filter_map(|v| v.tensor).collect();
    let known: BTreeSet<String> = ABOVE_TARGET_WEIGHTS_ALONE.iter().map(|s| s.to_string()).collect();
    assert_eq!(above, known, "tensors the f16 weights alone put above 1e-3 changed");
    for (a, b) in alone.rows.iter().zip(&full.rows) {
        assert_eq!(a.name, b.name);
        let (a, b) = (a.result.as_ref().expect("compared"), b.result.as_ref().expect("compared"));
        // camera.image is computed before any weight: exactly 0 with f16 weights.
        assert!(a.rel_l2 <= b.rel_l2, "weights alone above the whole f16 path: {a:?} vs {b:?}");
    }
}

#[test]
fn f16_stage_outputs_are_on_the_f16_grid_and_repeatable() {
    let cfg = &TINY;
    let run = SequenceRun { frames: 2, ..SequenceRun::default() };
    let a = outputs(cfg, Precision::F16, &run);
    for f in &a {
        assert_eq!(f.tensors.len(), 16);
        for (name, data) in &f.tensors {
            let off =
                data.iter().filter(|&&v| half::f16::from_f32(v).to_f32().to_bits() != v.to_bits()).count();
            assert_eq!(off, 0, "{name}: {off} values are not f16 values");
        }
    }
    // The f32 path's outputs are not all on the f16 grid (so the check above can fail).
    let f = outputs(cfg, Precision::F32, &run);
    let off: usize =
        f[1].tensors.values().flatten().filter(|&&v| half::f16::from_f32(v).to_f32() != v).count();
    assert!(off > 1000, "{off}");
    let b = outputs(cfg, Precision::F16, &run);
    assert_eq!(a, b, "two f16 runs differ");
}

/// CRC32 of every stage output of frame 1 of the 2-frame sequence (tiny, seed 0, raw images
/// → decode), per precision, and of the detections. A change of any output byte shows here.
/// The f32 values equal those of the build before the f16 path existed (checked with `crn
/// run --config tiny --frames 2 --images --json` of commit 25e0e81).
#[test]
fn golden_crcs_per_stage_and_precision() {
    let cfg = &TINY;
    let run = SequenceRun { frames: 2, ..SequenceRun::default() };
    for (p, want) in [(Precision::F32, GOLDEN_F32), (Precision::F16, GOLDEN_F16)] {
        let out = outputs(cfg, p, &run);
        let f = &out[1];
        let got: Vec<(&str, u32)> = crn_core::pipeline::TENSORS
            .iter()
            .filter_map(|t| f.crc(t.name()).map(|c| (t.name(), c)))
            .collect();
        let mut got_all = got.clone();
        got_all.push(("detections", f.detections_crc()));
        for (n, c) in &got_all {
            println!("{p:?} {n:<16} {c:08x}");
        }
        assert_eq!(got_all, want, "{p:?}");
    }
}

const GOLDEN_F32: &[(&str, u32)] = &[
    ("camera.image", 0x243bb431),
    ("camera.neck", 0xb292a421),
    ("camera.context", 0x4c092360),
    ("camera.depth", 0x6baebf3d),
    ("radar.context", 0x35816e3a),
    ("radar.occupancy", 0x27dc87f2),
    ("rvt.frustum", 0x793647b1),
    ("pool.bev", 0x4f9aeeab),
    ("mfa.out", 0x9ddd204b),
    ("temporal.bev", 0x549b4488),
    ("head.heatmap", 0x1d72a428),
    ("head.reg", 0x47563066),
    ("head.height", 0x8221d92b),
    ("head.dim", 0x240c87e7),
    ("head.rot", 0x968c5d50),
    ("head.vel", 0x0cff86c6),
    ("detections", 0x780ce8eb),
];
const GOLDEN_F16: &[(&str, u32)] = &[
    ("camera.image", 0xde0e7a93),
    ("camera.neck", 0x3389b814),
    ("camera.context", 0xa99febbb),
    ("camera.depth", 0x42abc83c),
    ("radar.context", 0xfef99944),
    ("radar.occupancy", 0x780be521),
    ("rvt.frustum", 0x236811ea),
    ("pool.bev", 0x36a9c8e1),
    ("mfa.out", 0xd9c0e5b2),
    ("temporal.bev", 0x823917f2),
    ("head.heatmap", 0x26fae677),
    ("head.reg", 0x5c61d884),
    ("head.height", 0xc20b7e78),
    ("head.dim", 0x3be40576),
    ("head.rot", 0xc0d97464),
    ("head.vel", 0x8f54b2a7),
    ("detections", 0x2a2bba9b),
];

/// Streaming temporal fusion in f16 (TINY with `TemporalMode::Streaming`, 3 frames of the
/// 2-frame test's sequence, raw images → decode): the warp writes the f16 plan's 2-byte stack.
/// The CRC32s of frame 2's `temporal.bev`, head heatmap and detections equal those of the build
/// whose f16 stack sat in f32 slots (commit 03a49a2, measured with this test's printout), every
/// value is an f16 value, and the f16 run stays within 1e-2 relative L2 of the f32 run.
#[test]
fn f16_streaming_stack_in_two_bytes_keeps_the_bytes() {
    use crn_core::stages::temporal::{TemporalConfig, TemporalMode};
    let cfg =
        ModelConfig { temporal: TemporalConfig { mode: TemporalMode::Streaming, ..TINY.temporal }, ..TINY };
    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let h = outputs(&cfg, Precision::F16, &run);
    let f = outputs(&cfg, Precision::F32, &run);
    let last = &h[2];
    let got = [last.crc("temporal.bev").unwrap(), last.crc("head.heatmap").unwrap(), last.detections_crc()];
    println!(
        "f16 streaming frame 2: temporal.bev {:08x} head.heatmap {:08x} detections {:08x}",
        got[0], got[1], got[2]
    );
    for name in ["temporal.bev", "head.heatmap"] {
        let (a, b) = (&last.tensors[name], &f[2].tensors[name]);
        assert!(a.iter().all(|&v| half::f16::from_f32(v).to_f32().to_bits() == v.to_bits()), "{name}");
        let num: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
        let den: f64 = b.iter().map(|&y| (y as f64).powi(2)).sum();
        assert!(den > 0.0 && (num / den).sqrt() < 1e-2, "{name}: {}", (num / den).sqrt());
    }
    assert_eq!(got, STREAMING_F16_GOLDEN);
}

const STREAMING_F16_GOLDEN: [u32; 3] = [0x7155eaa2, 0x4f99b288, 0xe7f6b02b];
