//! Head, decode and circle NMS (CRN-SPEC §7): the f32 engine against the independent f64
//! reference (relative L2 ≤ 1e-5 per head tensor, identical detection lists on the same
//! logits), and hand-made heatmaps with hand-computed results (ties, range edges, the NMS
//! radius, the score threshold, the per-task cap and the top-K cap).

use std::collections::BTreeMap;

use crn_core::config::{ModelConfig, CRN_R18_ONE_CAMERA, TINY};
use crn_core::pipeline::{
    CrcObserver, Engine, FrameInputs, Observer, StageRange, TensorData, TensorName as T,
};
use crn_core::plan::plan;
use crn_core::stages::decode::{self, circle_nms, DecodeDiag, Detection, RECORD_LEN};
use crn_core::stages::head::{self, CLASS_NAMES, HEAD_R18};
use crn_harness::aligned::AlignedBuf;
use crn_harness::reference::head::{self as rh, DecodeParams, HeadDims, HeadOut, RefDetection};
use crn_harness::rng::Rng;
use crn_harness::{checkpoint, synthetic_weights};
use crn_tests::{assert_close, f64s};

const TOL: f64 = 1e-5;
const HEAD_TENSORS: [T; 6] = [T::HeadHeatmap, T::HeadReg, T::HeadHeight, T::HeadDim, T::HeadRot, T::HeadVel];

/// Collects the BEV tensors and every detection chunk.
#[derive(Default)]
struct Collect {
    tensors: BTreeMap<&'static str, Vec<f32>>,
    dets: Vec<Detection>,
    calls: usize,
}

impl Observer for Collect {
    fn stage_output(&mut self, name: T, _camera: Option<usize>, data: TensorData<'_>) {
        self.tensors.insert(name.name(), data.iter().collect());
    }
    fn detections(&mut self, dets: &[Detection]) {
        self.dets.extend_from_slice(dets);
        self.calls += 1;
    }
}

fn blob(cfg: &ModelConfig, seed: u64) -> (crn_harness::TensorMap, AlignedBuf) {
    let sd = synthetic_weights::synthetic_state_dict(cfg, seed);
    let bytes = checkpoint::convert(cfg, &sd).expect("convert");
    (sd, AlignedBuf::new(&bytes))
}

/// Runs `range` on `inputs`; returns the collector, the diagnostics and the engine's own list.
fn run(
    cfg: &ModelConfig,
    blob: &AlignedBuf,
    inputs: &FrameInputs<'_>,
    range: StageRange,
) -> (Collect, DecodeDiag, Vec<Detection>) {
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut engine = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    let mut col = Collect::default();
    let diag = engine.run(inputs, range, &mut col).expect("run");
    let list: Vec<Detection> = engine.detections().expect("detections").iter().collect();
    (col, diag.decode, list)
}

fn dims(cfg: &ModelConfig) -> HeadDims {
    let h = &cfg.head;
    HeadDims {
        embed: cfg.mfa_embed,
        bev_x: cfg.bev_x,
        bev_y: cfg.bev_y,
        trunk: h.trunk_channels,
        neck: h.neck_channels,
        shared: h.shared_channels,
        mid: h.task_mid_channels,
        task_classes: h.task_classes,
    }
}

/// Decode parameters from the spec's numbers (CRN-SPEC §7) and the range rule of docs/head.md.
fn params(cfg: &ModelConfig) -> DecodeParams {
    let h = &cfg.head;
    let (lo, hi) = decode::center_range(cfg);
    DecodeParams {
        top_k: h.top_k,
        score_threshold: h.score_threshold as f64,
        post_max: h.post_max,
        radius_sq: h.nms_radius_sq_m2.map(|v| v as f64),
        range_lo: lo.map(|v| v as f64),
        range_hi: hi.map(|v| v as f64),
        out_size_factor: h.out_size_factor as f64,
        voxel: h.voxel_m as f64,
        bev_min: cfg.bev_min_m as f64,
    }
}

fn head_out(col: &Collect) -> HeadOut {
    let g = |t: T| f64s(&col.tensors[t.name()]);
    HeadOut {
        heatmap: g(T::HeadHeatmap),
        reg: g(T::HeadReg),
        height: g(T::HeadHeight),
        dim: g(T::HeadDim),
        rot: g(T::HeadRot),
        vel: g(T::HeadVel),
    }
}

/// Field-wise relative error of an engine detection against a reference one (labels must match).
fn det_error(g: &Detection, w: &RefDetection) -> Option<f64> {
    if g.label as usize != w.label {
        return None;
    }
    let pairs = [
        (g.score as f64, w.score),
        (g.center_m[0] as f64, w.center[0]),
        (g.center_m[1] as f64, w.center[1]),
        (g.center_m[2] as f64, w.center[2]),
        (g.size_m[0] as f64, w.size[0]),
        (g.size_m[1] as f64, w.size[1]),
        (g.size_m[2] as f64, w.size[2]),
        (g.yaw_rad as f64, w.yaw),
        (g.velocity_mps[0] as f64, w.velocity[0]),
        (g.velocity_mps[1] as f64, w.velocity[1]),
    ];
    Some(pairs.iter().map(|&(a, b)| (a - b).abs() / b.abs().max(1.0)).fold(0.0, f64::max))
}

/// Engine and reference detection lists are the same boxes in the same order, except that
/// boxes whose scores tie up to f32 rounding (≤ 2e−7 apart) may swap places.
fn assert_same_detections(got: &[Detection], want: &[RefDetection]) {
    assert_eq!(got.len(), want.len(), "detection count");
    let mut used = vec![false; want.len()];
    let (mut worst, mut swapped) = (0.0f64, 0);
    for (i, g) in got.iter().enumerate() {
        let lo = i.saturating_sub(8);
        let found = (lo..(i + 9).min(want.len())).find(|&j| {
            !used[j]
                && (want[j].score - g.score as f64).abs() <= 2e-7
                && det_error(g, &want[j]).is_some_and(|e| e <= 1e-5)
        });
        let j = found.unwrap_or_else(|| {
            panic!("detection {i} {g:?} has no reference match near {:?}", &want[lo..(i + 2).min(want.len())])
        });
        used[j] = true;
        if j != i {
            assert!((want[j].score - want[i].score).abs() <= 2e-7, "detection {i} out of order");
            swapped += 1;
        }
        worst = worst.max(det_error(g, &want[j]).unwrap_or(f64::INFINITY));
    }
    println!(
        "{} detections identical to the reference ({swapped} swapped within f32 score ties), worst field error {worst:.2e}",
        got.len()
    );
}

/// A non-negative `temporal.bev` (the reduce_conv output is after a ReLU) with empty cells.
fn temporal_bev(cfg: &ModelConfig, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..cfg.mfa_embed * cfg.bev_cells()).map(|_| rng.uniform(-1.0, 2.0).max(0.0) as f32).collect()
}

fn check_head(cfg: &ModelConfig, seed: u64, heat_scale: f32) {
    let (sd, blob) = blob(cfg, seed);
    let bev = temporal_bev(cfg, seed + 1);
    let inputs = FrameInputs { temporal_bev: Some(&bev), ..FrameInputs::default() };
    let t = std::time::Instant::now();
    let (col, diag, list) = run(cfg, &blob, &inputs, StageRange::HEAD);
    let t_engine = t.elapsed();
    let reference = rh::head(&dims(cfg), &sd, &f64s(&bev)).expect("reference head");
    println!("{}: engine {t_engine:?}, reference {:?}", cfg.name, t.elapsed() - t_engine);
    let want = [
        &reference.heatmap,
        &reference.reg,
        &reference.height,
        &reference.dim,
        &reference.rot,
        &reference.vel,
    ];
    for (tn, w) in HEAD_TENSORS.iter().zip(want) {
        assert_close(&format!("{} ({})", tn.name(), cfg.name), &col.tensors[tn.name()], w, TOL);
    }
    // Decode + NMS on the engine's own logits against the reference decoder.
    let ref_dets = rh::decode(&dims(cfg), &params(cfg), &head_out(&col));
    assert!(!ref_dets.is_empty(), "a random model with heatmap logits around −2.19 gives detections");
    if heat_scale == 1.0 {
        assert_same_detections(&list, &ref_dets);
    } else {
        // Large logits saturate (|logit| reached ~40 with the synthetic head's plain fan-in
        // output convs; they are rescaled now, `synthetic_weights::HEAD_OUTPUT_TARGETS`):
        // thousands of f32 scores are then exactly 1.0, and a one-ulp difference between two
        // sigmoids reorders whole tie groups. Decode the engine's tensors again with the logits scaled into a trained
        // model's range, in the engine (from the decode stage) and in the reference.
        let mut scaled: BTreeMap<&'static str, Vec<f32>> = col.tensors.clone();
        for v in scaled.get_mut("head.heatmap").unwrap() {
            *v *= heat_scale;
        }
        let g = |n: &str| Some(&scaled[n][..]);
        let inputs = FrameInputs {
            head_heatmap: g("head.heatmap"),
            head_reg: g("head.reg"),
            head_height: g("head.height"),
            head_dim: g("head.dim"),
            head_rot: g("head.rot"),
            head_vel: g("head.vel"),
            ..FrameInputs::default()
        };
        let range =
            StageRange::new(crn_core::pipeline::Stage::Decode, crn_core::pipeline::Stage::Decode).unwrap();
        let (c2, d2, l2) = run(cfg, &blob, &inputs, range);
        let c2 = Collect { tensors: scaled, ..c2 };
        assert!(d2.detections > 100, "{d2:?}");
        assert_same_detections(&l2, &rh::decode(&dims(cfg), &params(cfg), &head_out(&c2)));
    }
    assert_eq!(col.dets, list, "observer chunks and Engine::detections agree");
    assert_eq!(diag.detections as usize, list.len());
    assert!(diag.suppressed > 0, "{diag:?}");
    println!("{}: {diag:?}", cfg.name);
}

#[test]
fn tiny_head_and_decode_match_the_f64_reference() {
    check_head(&TINY, 0, 1.0);
    check_head(&TINY, 5, 1.0);
    check_head(&TINY, 6, 0.25);
}

#[test]
fn crn_r18_size_head_matches_the_f64_reference() {
    // 128×128 BEV, E = 128, B0 = 128, 64-channel neck and heads: one frame.
    check_head(&CRN_R18_ONE_CAMERA, 2, 0.25);
}

#[test]
fn r18_head_parameters_are_the_spec_values() {
    let h = HEAD_R18;
    assert_eq!(
        (h.trunk_channels, h.neck_channels, h.shared_channels, h.task_mid_channels),
        (128, 64, 64, 64)
    );
    assert_eq!(h.task_classes, [1, 2, 2, 1, 2, 2]);
    assert_eq!((h.top_k, h.post_max, h.score_threshold), (500, 200, 0.01));
    assert_eq!(h.nms_radius_sq_m2, [4.0, 12.0, 10.0, 1.0, 0.85, 0.175]);
    let (lo, hi) = decode::center_range(&crn_core::config::CRN_R18);
    assert_eq!((lo, hi), ([-61.2, -61.2, -10.0], [61.2, 61.2, 10.0]));
    let (lo, _) = decode::center_range(&crn_core::config::CRN_R18_RANGE_102);
    assert!((lo[0] + 112.4).abs() < 1e-4, "{lo:?}");
    assert_eq!(CLASS_NAMES[h.class_offset(4)], "motorcycle");
    assert!(head::macs(&crn_core::config::CRN_R18) > 30_000_000_000);
    use crn_core::config::{ConfigError, CRN_R18};
    let bad = |h: head::HeadConfig| ModelConfig { head: h, ..CRN_R18 }.check();
    assert_eq!(bad(head::HeadConfig { voxel_m: 0.25, ..h }), Err(ConfigError::Head));
    assert_eq!(bad(head::HeadConfig { task_classes: [1, 2, 2, 1, 2, 1], ..h }), Err(ConfigError::Head));
    assert_eq!(bad(head::HeadConfig { score_threshold: f32::NAN, ..h }), Err(ConfigError::Head));
    assert_eq!(bad(head::HeadConfig { trunk_channels: 0, ..h }), Err(ConfigError::Head));
    // Decode parameters are not in the weight fingerprint; widths are.
    let fp = |h: head::HeadConfig| ModelConfig { head: h, ..CRN_R18 }.fingerprint();
    assert_eq!(fp(head::HeadConfig { top_k: 100, post_max: 50, ..h }), CRN_R18.fingerprint());
    assert_ne!(fp(head::HeadConfig { trunk_channels: 160, ..h }), CRN_R18.fingerprint());
}

/// Hand-made head tensors for TINY: every logit −20 (score ≈ 2e−9), reg 0, height 0,
/// dim 0 (1 m), rot (sin 0, cos 1), vel 0.
struct Hand {
    cfg: ModelConfig,
    t: BTreeMap<&'static str, Vec<f32>>,
}

impl Hand {
    fn new(cfg: ModelConfig) -> Self {
        let mut t = BTreeMap::new();
        for tn in HEAD_TENSORS {
            t.insert(tn.name(), vec![0.0f32; tn.len(&cfg)]);
        }
        t.get_mut("head.heatmap").unwrap().fill(-20.0);
        let cells = cfg.bev_cells();
        for task in 0..6 {
            t.get_mut("head.rot").unwrap()[(2 * task + 1) * cells..(2 * task + 2) * cells].fill(1.0);
        }
        Hand { cfg, t }
    }
    fn cell(&self, row: usize, col: usize) -> usize {
        row * self.cfg.bev_x + col
    }
    fn set(&mut self, tensor: &'static str, ch: usize, cell: usize, v: f32) {
        let cells = self.cfg.bev_cells();
        self.t.get_mut(tensor).unwrap()[ch * cells + cell] = v;
    }
    fn run(&self, blob: &AlignedBuf) -> (Vec<Detection>, DecodeDiag, Option<u32>) {
        self.run_checked(blob, true)
    }
    /// `with_reference`: also compare with the f64 reference decoder (not at f32 range edges,
    /// where f64 positions fall on the other side of the bound).
    fn run_checked(
        &self,
        blob: &AlignedBuf,
        with_reference: bool,
    ) -> (Vec<Detection>, DecodeDiag, Option<u32>) {
        let g = |n: &str| Some(&self.t[n][..]);
        let inputs = FrameInputs {
            head_heatmap: g("head.heatmap"),
            head_reg: g("head.reg"),
            head_height: g("head.height"),
            head_dim: g("head.dim"),
            head_rot: g("head.rot"),
            head_vel: g("head.vel"),
            ..FrameInputs::default()
        };
        let range =
            StageRange::new(crn_core::pipeline::Stage::Decode, crn_core::pipeline::Stage::Decode).unwrap();
        let (col, diag, list) = run(&self.cfg, blob, &inputs, range);
        assert_eq!(col.dets, list);
        let mut arena = AlignedBuf::zeroed(plan(&self.cfg).arena_bytes);
        let mut e = Engine::new(&self.cfg, blob.as_bytes(), arena.as_bytes_mut()).unwrap();
        let mut crc = CrcObserver::new();
        e.run(&inputs, range, &mut crc).unwrap();
        // The reference decoder on the same tensors gives the same list.
        let out = HeadOut {
            heatmap: f64s(&self.t["head.heatmap"]),
            reg: f64s(&self.t["head.reg"]),
            height: f64s(&self.t["head.height"]),
            dim: f64s(&self.t["head.dim"]),
            rot: f64s(&self.t["head.rot"]),
            vel: f64s(&self.t["head.vel"]),
        };
        if with_reference {
            assert_same_detections(&list, &rh::decode(&dims(&self.cfg), &params(&self.cfg), &out));
        }
        (list, diag, crc.detections_crc())
    }
}

fn tiny_blob() -> AlignedBuf {
    blob(&TINY, 0).1
}

#[test]
fn one_box_decodes_to_hand_computed_values() {
    let b = tiny_blob();
    let mut h = Hand::new(TINY);
    // Bus (label 3 = task 2, class 0) at row 5, col 7.
    let c = h.cell(5, 7);
    h.set("head.heatmap", 3, c, 2.0);
    h.set("head.reg", 2 * 2, c, 0.25);
    h.set("head.reg", 2 * 2 + 1, c, 0.5);
    h.set("head.height", 2, c, 1.0);
    h.set("head.dim", 3 * 2, c, 4f32.ln());
    h.set("head.dim", 3 * 2 + 1, c, 2f32.ln());
    h.set("head.dim", 3 * 2 + 2, c, 1.5f32.ln());
    h.set("head.rot", 2 * 2, c, 1.0);
    h.set("head.rot", 2 * 2 + 1, c, 0.0);
    h.set("head.vel", 2 * 2, c, 3.0);
    h.set("head.vel", 2 * 2 + 1, c, -1.0);
    let (dets, diag, crc) = h.run(&b);
    assert_eq!(dets.len(), 1, "{dets:?}");
    let d = dets[0];
    assert_eq!(d.label, 3);
    // sigmoid(2) = 0.880797…; x = 7.25·0.8 − 12.8 = −7.0; y = 5.5·0.8 − 12.8 = −8.4;
    // bottom z = 1 − 1.5/2 = 0.25; yaw = atan2(1, 0) = π/2.
    assert!((d.score - 0.880_797_1).abs() < 1e-6);
    assert!((d.center_m[0] + 7.0).abs() < 1e-5 && (d.center_m[1] + 8.4).abs() < 1e-5, "{d:?}");
    assert!((d.center_m[2] - 0.25).abs() < 1e-6);
    assert!(
        (d.size_m[0] - 4.0).abs() < 1e-5
            && (d.size_m[1] - 2.0).abs() < 1e-5
            && (d.size_m[2] - 1.5).abs() < 1e-5
    );
    assert!((d.yaw_rad - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
    assert_eq!(d.velocity_mps, [3.0, -1.0]);
    // 6 tasks × min(500, 1024) entries examined, all but one below the threshold.
    assert_eq!(
        diag,
        DecodeDiag { candidates: 3000, below_threshold: 2999, detections: 1, ..DecodeDiag::default() }
    );
    assert_eq!(crc, Some(crn_core::weights::blob::crc32(&d.crc_bytes())));
}

#[test]
fn equal_scores_rank_lower_cell_then_lower_class_first() {
    let b = tiny_blob();
    let mut h = Hand::new(TINY);
    // Task 1 (truck 1, construction_vehicle 2), all logits 1.0, far apart (r² = 12).
    let (a, bb, cc) = (h.cell(20, 20), h.cell(2, 2), h.cell(10, 28));
    h.set("head.heatmap", 1, a, 1.0);
    h.set("head.heatmap", 1, bb, 1.0);
    h.set("head.heatmap", 2, cc, 1.0);
    // Same cell, two classes of task 4 (motorcycle 6, bicycle 7), equal score: class-agnostic
    // NMS keeps the lower class.
    let d = h.cell(16, 4);
    h.set("head.heatmap", 6, d, 0.5);
    h.set("head.heatmap", 7, d, 0.5);
    let (dets, diag, _) = h.run(&b);
    let got: Vec<(u8, f32, f32)> = dets.iter().map(|d| (d.label, d.center_m[0], d.center_m[1])).collect();
    let xy = |row: usize, col: usize| (col as f32 * 0.8 - 12.8, row as f32 * 0.8 - 12.8);
    let want = [(1, xy(2, 2)), (1, xy(20, 20)), (2, xy(10, 28)), (6, xy(16, 4))];
    assert_eq!(got.len(), want.len(), "{got:?}");
    for (g, (l, (x, y))) in got.iter().zip(want) {
        assert_eq!(g.0, l, "{got:?}");
        assert!((g.1 - x).abs() < 1e-5 && (g.2 - y).abs() < 1e-5, "{got:?}");
    }
    assert_eq!(diag.suppressed, 1);
}

#[test]
fn centre_range_is_inclusive_at_both_edges() {
    let b = tiny_blob();
    let mut h = Hand::new(TINY);
    // Car boxes in separate rows; x = (col + reg)·0.8 − 12.8 and the range is [−22.8, 22.8]:
    // col 0 with reg −12.5 is 10 m below the grid edge = exactly the lower bound (kept);
    // reg −12.51 is 8 mm beyond (dropped). z: height exactly ±10 kept, the next f32 beyond dropped.
    let cases = [
        (0, 0, -12.5, 0.0, true),
        (4, 0, -12.51, 0.0, false),
        (8, 31, 11.5, 0.0, true), // (31 + 11.5)·0.8 − 12.8 = 21.2 … inside
        (12, 10, 0.0, 10.0, true),
        (16, 10, 0.0, -10.0, true),
        (20, 10, 0.0, f32::from_bits(10.0f32.to_bits() + 1), false),
        (24, 10, 0.0, -f32::from_bits(10.0f32.to_bits() + 1), false),
    ];
    for (i, &(row, col, reg_x, z, _)) in cases.iter().enumerate() {
        let c = h.cell(row, col);
        h.set("head.heatmap", 0, c, 3.0 - 0.1 * i as f32);
        h.set("head.reg", 0, c, reg_x);
        h.set("head.height", 0, c, z);
    }
    let (dets, diag, _) = h.run_checked(&b, false);
    let kept: Vec<usize> = cases.iter().enumerate().filter(|c| c.1 .4).map(|c| c.0).collect();
    assert_eq!(dets.len(), kept.len(), "{dets:?}");
    let (lo, _) = decode::center_range(&TINY);
    assert_eq!(dets[0].center_m[0], lo[0], "the box exactly at the lower x bound");
    assert_eq!(diag.out_of_range, 3);
    // Bottom z of the box with height exactly 10 and h = 1 m: 9.5.
    assert_eq!(dets[2].center_m[2], 9.5);
}

#[test]
fn score_exactly_at_the_threshold_is_dropped() {
    // Threshold 0.5 = sigmoid(0) exactly (a decode parameter: same weights).
    let cfg = ModelConfig { head: head::HeadConfig { score_threshold: 0.5, ..TINY.head }, ..TINY };
    let b = tiny_blob();
    let mut h = Hand::new(cfg);
    let (a, c) = (h.cell(3, 3), h.cell(20, 20));
    h.set("head.heatmap", 0, a, 0.0);
    h.set("head.heatmap", 0, c, 1e-3);
    let (dets, diag, _) = h.run(&b);
    assert_eq!(dets.len(), 1);
    assert!(dets[0].score > 0.5 && (dets[0].center_m[0] - (20.0 * 0.8 - 12.8)).abs() < 1e-5);
    assert_eq!(diag.below_threshold, 3000 - 1);
}

#[test]
fn circle_nms_suppresses_at_exactly_the_radius() {
    // Hand records (x, y exact in f32): dx² + dy² = 1 with r² = 1 suppresses; the next f32 of
    // x beyond 1.0 does not; a box suppressed by a kept box is skipped, so it cannot suppress.
    let rec = |x: f32, y: f32| {
        let mut r = [0.0f32; RECORD_LEN];
        r[2] = x;
        r[3] = y;
        r
    };
    let beyond = f32::from_bits(1.0f32.to_bits() + 1);
    let recs: Vec<f32> = [rec(0.0, 0.0), rec(1.0, 0.0), rec(0.0, beyond), rec(0.0, 1.75), rec(0.6, 0.8)]
        .iter()
        .flatten()
        .copied()
        .collect();
    let mut flags = [0u8; 5];
    let mut kept = Vec::new();
    let (n, suppressed, over) = circle_nms(&recs, 5, 1.0, 10, &mut flags, |i| {
        kept.push(i);
        Ok(())
    })
    .unwrap();
    // 0 keeps and suppresses 1 (d² = 1) and 4 (0.36 + 0.64 = 1.0000000…); 2 is beyond; 3 is
    // 0.75 from 2 (suppressed by 2), 1.75 from 0.
    let d2_4 = 0.6f32 * 0.6 + 0.8f32 * 0.8;
    assert!(d2_4 <= 1.0 || kept.contains(&4), "f32 d² of (0.6, 0.8) = {d2_4}");
    if d2_4 <= 1.0 {
        assert_eq!(kept, [0, 2]);
        assert_eq!((n, suppressed, over), (2, 3, 0));
    }
    // Cap: with cap 1 only the first is kept and the second survivor is counted over the cap.
    let mut kept = Vec::new();
    let (n, _, over) = circle_nms(&recs, 5, 1.0, 1, &mut flags, |i| {
        kept.push(i);
        Ok(())
    })
    .unwrap();
    assert_eq!((kept, n, over), (vec![0], 1, 1));
}

#[test]
fn nms_through_the_engine_uses_the_task_radius() {
    let b = tiny_blob();
    let mut h = Hand::new(TINY);
    // Pedestrians (label 8, r² = 0.175): neighbours one cell apart (0.8 m, d² = 0.64) survive;
    // a second box 0.4 m away (reg 0.5, d² = 0.16) is suppressed. Cars (r² = 4): neighbours one
    // and two cells apart (d² = 0.64, 2.56) are suppressed, three cells (5.76) survive.
    let (p0, p1, p2) = (h.cell(2, 2), h.cell(2, 3), h.cell(8, 8));
    h.set("head.heatmap", 8, p0, 3.0);
    h.set("head.heatmap", 8, p1, 2.0);
    h.set("head.heatmap", 8, p2, 2.5);
    let p3 = h.cell(9, 8);
    h.set("head.heatmap", 8, p3, 1.0);
    h.set("head.reg", 2 * 5 + 1, p3, -0.5);
    for (col, logit) in [(10, 3.0), (11, 2.0), (12, 1.5), (13, 1.0)] {
        let c = h.cell(20, col);
        h.set("head.heatmap", 0, c, logit);
    }
    let (dets, diag, _) = h.run(&b);
    let cars: Vec<f32> = dets.iter().filter(|d| d.label == 0).map(|d| d.center_m[0]).collect();
    let peds = dets.iter().filter(|d| d.label == 8).count();
    assert_eq!(cars.len(), 2, "{cars:?}");
    assert!((cars[0] - (10.0 * 0.8 - 12.8)).abs() < 1e-5 && (cars[1] - (13.0 * 0.8 - 12.8)).abs() < 1e-5);
    assert_eq!(peds, 3);
    assert_eq!(diag.suppressed, 3);
}

/// Pedestrians at `n` distinct cells with distinct logits 1 + cell/1000 (descending in score
/// = descending in cell), traffic cones at `cones` other cells with higher logits.
fn crowd(cfg: ModelConfig, n: usize, cones: usize) -> Hand {
    let mut h = Hand::new(cfg);
    for c in 0..n {
        h.set("head.heatmap", 8, c, 1.0 + c as f32 / 1000.0);
    }
    for i in 0..cones {
        h.set("head.heatmap", 9, n + i, 5.0);
    }
    h
}

#[test]
fn per_task_cap_keeps_the_200_best() {
    let b = tiny_blob();
    let (dets, diag, _) = crowd(TINY, 300, 0).run(&b);
    assert_eq!(dets.len(), 200);
    assert_eq!(diag.over_cap, 100);
    // The 200 best are cells 299 down to 100.
    let x_of = |cell: usize| (cell % 32) as f32 * 0.8 - 12.8;
    assert!((dets[0].center_m[0] - x_of(299)).abs() < 1e-5);
    assert!((dets[199].center_m[0] - x_of(100)).abs() < 1e-5);
    assert!(dets.windows(2).all(|w| w[0].score >= w[1].score));
}

#[test]
fn top_k_caps_each_class_and_the_task_at_500() {
    // post_max 1000 (a decode parameter) so only the top-K caps apply.
    let cfg = ModelConfig { head: head::HeadConfig { post_max: 1000, ..TINY.head }, ..TINY };
    let b = tiny_blob();
    // 600 pedestrians above the threshold: the class top-K keeps 500 (cells 599..100); 100
    // traffic cones score higher, so the task's top-500 = the 100 cones + the 400 best
    // pedestrians (cells 599..200).
    let (dets, diag, _) = crowd(cfg, 600, 100).run(&b);
    assert_eq!(dets.len(), 500);
    assert_eq!(dets.iter().filter(|d| d.label == 9).count(), 100);
    assert!(dets[..100].iter().all(|d| d.label == 9));
    let x_of = |cell: usize| (cell % 32) as f32 * 0.8 - 12.8;
    assert!((dets[100].center_m[0] - x_of(599)).abs() < 1e-5);
    assert!((dets[499].center_m[0] - x_of(200)).abs() < 1e-5);
    assert_eq!(diag.over_cap, 0);
}

#[test]
fn decode_without_head_tensors_is_an_error_and_head_needs_temporal_bev() {
    let b = tiny_blob();
    let mut arena = AlignedBuf::zeroed(plan(&TINY).arena_bytes);
    let mut e = Engine::new(&TINY, b.as_bytes(), arena.as_bytes_mut()).unwrap();
    let r = e.run(&FrameInputs::default(), StageRange::HEAD, &mut crn_core::pipeline::NoObserver);
    assert_eq!(
        r.err(),
        Some(crn_core::Error::MissingInput(crn_core::error::InputName::Tensor(T::TemporalBev)))
    );
    assert!(e.detections().unwrap().is_empty());
    let short = vec![0.0f32; 10];
    let inputs = FrameInputs { temporal_bev: Some(&short), ..FrameInputs::default() };
    assert!(matches!(
        e.run(&inputs, StageRange::HEAD, &mut crn_core::pipeline::NoObserver).err(),
        Some(crn_core::Error::ShapeMismatch { .. })
    ));
}

#[test]
fn non_finite_head_values_are_dropped_not_fatal() {
    let b = tiny_blob();
    let mut h = Hand::new(TINY);
    let (a, c, d) = (h.cell(1, 1), h.cell(10, 10), h.cell(20, 20));
    h.set("head.heatmap", 0, a, f32::NAN);
    h.set("head.heatmap", 0, c, 2.0);
    h.set("head.reg", 0, c, f32::NAN);
    h.set("head.heatmap", 0, d, 2.0);
    let (dets, diag, _) = h.run(&b);
    assert_eq!(dets.len(), 1);
    assert_eq!(diag.out_of_range, 1);
}

/// The synthetic model's head outputs have a trained CenterPoint head's magnitudes
/// (`synthetic_weights::HEAD_OUTPUT_TARGETS`, set on a random input and checked there by the
/// harness's unit test): here on the built-in sequence, 3 frames of `tiny`, raw images →
/// decode, f32. Every box is 0.2–20 m in each dimension (exp of a log size), every velocity
/// component within ±10 m/s, 98 % of the sub-cell offsets within [−0.5, 1.5] cells, and the
/// scores are not saturated (fewer than 5 % of the cell-class pairs above score 0.99). With
/// plain fan-in output convs the boxes reached hundreds of metres and the offsets tens of cells.
#[test]
fn synthetic_model_outputs_have_trained_magnitudes() {
    use crn_harness::sequence::{run_sequence, SequenceRun};
    let cfg = &TINY;
    let blob = checkpoint::convert(cfg, &synthetic_weights::synthetic_state_dict(cfg, 0)).expect("convert");
    let frames =
        run_sequence(cfg, &blob, &SequenceRun { frames: 3, ..SequenceRun::default() }, |_| {}).expect("run");
    let mut boxes = 0;
    for f in &frames {
        assert!(f.detections.len() > 50, "{}", f.detections.len());
        for d in &f.detections {
            assert!(d.size_m.iter().all(|s| (0.2..=20.0).contains(s)), "{d:?}");
            assert!(d.velocity_mps.iter().all(|v| v.abs() <= 10.0), "{d:?}");
            boxes += 1;
        }
        let reg = &f.tensors["head.reg"];
        let inside = reg.iter().filter(|v| (-0.5..=1.5).contains(*v)).count();
        assert!(inside * 50 >= reg.len() * 49, "{inside} of {} offsets within [−0.5, 1.5]", reg.len());
        let heat = &f.tensors["head.heatmap"];
        // sigmoid(x) > 0.99 ⇔ x > ln 99.
        let saturated = heat.iter().filter(|&&x| x > 99f32.ln()).count();
        assert!(saturated * 20 < heat.len(), "{saturated} of {} scores above 0.99", heat.len());
    }
    println!("{boxes} boxes over {} frames", frames.len());
}
