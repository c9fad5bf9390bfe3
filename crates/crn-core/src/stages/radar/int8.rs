//! The int8 radar stream (`docs/int8-contract.md` §19), from the pillars to `radar.context` and
//! `radar.occupancy`: chosen by [`super::run`] when the blob stores the PillarFeatureNet in
//! int8 (every int8 blob, `weights::model::int8_layer`).
//!
//! - PillarFeatureNet ([`pfn_i8`]): the 8-d point features (f32, as the f32 path computes them)
//!   quantized per tensor with PFN1's input parameters (the stream's one boundary
//!   quantization); padded slots are real 0, i.e. the zero point, and run through both layers;
//!   PFN1 and PFN2 are [`linear_i8_engine`] with fused ReLU; the max over slots is taken on int8 codes.
//! - Scatter ([`super::scatter_into`]): an i8 canvas whose empty cells hold PFN2's output zero
//!   point (real 0).
//! - SECOND, the three FPN branches and both head trunks: requantized `conv2d_i8` /
//!   `conv_transpose2d_i8` with ReLU (reflect padding where the manifest says so); the branches
//!   keep their own output grids (one zero point) and the converter folds their scale ratios
//!   into the two trunks' weights.
//! - Context output conv: real outputs from the i32 accumulators (§15) → `radar.context` (f32).
//! - Occupancy output conv: int8 logits, then the stored Q0.15 sigmoid table
//!   ([`SigmoidTable`]): `radar.occupancy` = `k · 2^−15` exactly.
//!
//! No floating-point operation runs inside the stage except the input quantization and the
//! two output conversions (`acc · s`, `k · 2^−15`).

use super::pillars::{for_each_slot, PFN_IN};
use super::project::PV_FEATURES;
use crate::arena::{cast, cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::linear_i8::{linear_i8_engine, LinearI8};
use crate::kernels::{check_len, Activation};
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::quant::{QParams, QuantError, Requant};
use crate::stages::image::observe_i8;
use crate::weights::manifest::LayerId;
use crate::weights::model::{LayerQ, ModelWeights, REQUANT_CHUNK};

/// Fraction bits of the stored sigmoid table (Q0.15: 1.0 = 32768).
pub const SIGMOID_FRAC: u32 = 15;

/// The occupancy sigmoid as a 256-entry table of Q0.15 probabilities indexed by the int8 logit
/// `q + 128` (§19). Host: `entry[q + 128] = clamp(⌊σ(s_l·(q − z_l))·2^15 + ½⌋, 0, 2^15)` in f64
/// ([`SigmoidTable::build`]); stored in the blob as i32 `[256]` (`<occupancy out>.sigmoid`)
/// and checked on load ([`SigmoidTable::from_entries`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SigmoidTable {
    /// Q0.15 probabilities, non-decreasing in the logit, in `[0, 2^15]`.
    pub entries: [u16; 256],
}

impl SigmoidTable {
    /// Host side: the table for logits with parameters `logits` (f64, libm;
    /// `σ(x) = 1/(1 + e^−x)` for `x ≥ 0`, `e^x/(1 + e^x)` otherwise; ties toward +∞).
    pub fn build(logits: QParams) -> crate::quant::Result<Self> {
        let logits = QParams::new(logits.scale, logits.zero_point)?;
        let one = f64::from(1u32 << SIGMOID_FRAC);
        let mut entries = [0u16; 256];
        for (j, e) in entries.iter_mut().enumerate() {
            let x = f64::from(logits.scale) * (j as f64 - 128.0 - f64::from(logits.zero_point));
            let s = if x >= 0.0 { 1.0 / (1.0 + libm::exp(-x)) } else { libm::exp(x) / (1.0 + libm::exp(x)) };
            *e = libm::floor(s * one + 0.5).clamp(0.0, one) as u16;
        }
        Ok(SigmoidTable { entries })
    }

    /// Target side: a stored table (i32 `[256]`) for logits with zero point `zero_point`.
    /// Checked: 256 entries, each in `[0, 2^15]`, non-decreasing, and the zero point's entry
    /// `2^14` (σ(0) = ½); otherwise [`QuantError::TableParam`] (a wrong length:
    /// [`QuantError::ShapeMismatch`]).
    pub fn from_entries(stored: &[i32], zero_point: i32) -> crate::quant::Result<Self> {
        check_len(256, stored.len())
            .map_err(|_| QuantError::ShapeMismatch { expected: 256, got: stored.len() })?;
        crate::quant::check_zero_point(zero_point)?;
        let mut entries = [0u16; 256];
        let mut prev = 0i32;
        for (e, &v) in entries.iter_mut().zip(stored) {
            if !(prev..=1 << SIGMOID_FRAC).contains(&v) {
                return Err(QuantError::TableParam);
            }
            prev = v;
            *e = v as u16;
        }
        if entries[(zero_point + 128) as usize] != 1 << (SIGMOID_FRAC - 1) {
            return Err(QuantError::TableParam);
        }
        Ok(SigmoidTable { entries })
    }

    /// The Q0.15 probability of logit `q`.
    #[inline]
    pub fn get(&self, q: i8) -> u16 {
        self.entries[(q as u8 ^ 0x80) as usize]
    }
}

/// The (M, shift) pairs of an int8 layer's `n` output channels, checked ([`Requant::new`]),
/// into a stack array (at most [`REQUANT_CHUNK`] channels, [`Error::WeightShape`] otherwise).
fn requant_pairs(q: &LayerQ<'_>, n: usize) -> Result<[Requant; REQUANT_CHUNK]> {
    let mut rq = [Requant::ZERO; REQUANT_CHUNK];
    let pairs = q.requant.get(..2 * n).ok_or(Error::WeightShape)?;
    if n > REQUANT_CHUNK {
        return Err(Error::WeightShape);
    }
    for (r, p) in rq.iter_mut().zip(pairs.chunks_exact(2)) {
        if let [m, sh] = *p {
            *r = Requant::new(m, sh)?;
        }
    }
    Ok(rq)
}

/// Max over slots of column `c` of a row-major `slots × row` i8 scratch.
fn slot_max(scratch: &[i8], row: usize, c: usize) -> i8 {
    scratch.iter().skip(c).step_by(row.max(1)).fold(i8::MIN, |m, &v| m.max(v))
}

/// The int8 PillarFeatureNet (§19). Per pillar and slot `s < max_points_per_pillar`: the 8-d
/// feature `f` (the f32 path's `decorate`; all zeros for an empty slot) is quantized with
/// PFN1's input parameters (`QParams::quantize`, f64 division; 0 → the zero point), then
/// `x = linear_i8(PFN1, f_q)` with ReLU; `m[c] = max_s x[s][c]`; `y = linear_i8(PFN2, [x | m])`
/// with ReLU (PFN2's input zero point must be PFN1's output zero point, [`Error::QuantChain`]);
/// `features[pillar][c] = max_s y[s][c]`. `scratch` holds per slot `[x | m | y]` (i8,
/// `slots × (2·pfn0 + pfn1)`). The observer gets every slot's f32 input ([`PFN_INPUT_NAME`](super::PFN_INPUT_NAME))
/// and each pillar's int8 output (PFN2's name).
#[allow(clippy::too_many_arguments)]
pub fn pfn_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    pillar_points: &[f32],
    counts: &[u8],
    pillars: usize,
    scratch: &mut [i8],
    features: &mut [i8],
    obs: &mut dyn Observer,
) -> Result<()> {
    let slots = cfg.max_points_per_pillar;
    let (c0, c1) = (cfg.pfn_channels[0], cfg.pfn_channels[1]);
    let (l0, l1) = (w.layer(LayerId::Pfn { i: 0 })?, w.layer(LayerId::Pfn { i: 1 })?);
    if (l0.in_ch, l0.out_ch, l1.in_ch, l1.out_ch) != (PFN_IN, c0, 2 * c0, c1) {
        return Err(Error::WeightShape);
    }
    if slots == 0 || c0 == 0 || c1 == 0 {
        return Err(Error::ShapeMismatch { expected: 1, got: 0 });
    }
    let (q0, q1) = (l0.int8()?, l1.int8()?);
    let (out0, out1) = (l0.output_q()?, l1.output_q()?);
    if q1.input.zero_point != out0.zero_point {
        return Err(Error::QuantChain);
    }
    let (rq0, rq1) = (requant_pairs(q0, c0)?, requant_pairs(q1, c1)?);
    let (rq0, rq1) = (&rq0[..c0], &rq1[..c1]);
    let relu = |input: QParams, output: QParams, q: &LayerQ<'_>| LinearI8 {
        input_zero_point: input.zero_point,
        output_zero_point: output.zero_point,
        act: Activation::Relu,
        rule: q.rule,
    };
    let (p0, p1) = (relu(q0.input, out0, q0), relu(q1.input, out1, q1));
    let row = 2 * c0 + c1;
    let pillar_len = slots * PV_FEATURES;
    let scratch =
        scratch.get_mut(..slots * row).ok_or(Error::ShapeMismatch { expected: slots * row, got: 0 })?;
    let need =
        |n: usize, got: usize| if got < n { Err(Error::ShapeMismatch { expected: n, got }) } else { Ok(()) };
    need(pillars * c1, features.len())?;
    need(pillars * pillar_len, pillar_points.len())?;
    need(pillars, counts.len())?;
    for (p, feature) in features.chunks_exact_mut(c1).take(pillars).enumerate() {
        let points = &pillar_points[p * pillar_len..(p + 1) * pillar_len];
        let count = usize::from(counts[p]).min(slots);
        for_each_slot(cfg, points, count, scratch, row, obs, |slot, f| {
            let fq = f.map(|v| q0.input.quantize(v));
            Ok(linear_i8_engine(&p0, &fq, q0.weight, q0.bias, rq0, &mut slot[..c0])?)
        })?;
        for c in 0..c0 {
            let m = slot_max(scratch, row, c);
            for slot in scratch.chunks_exact_mut(row) {
                slot[c0 + c] = m;
            }
        }
        for slot in scratch.chunks_exact_mut(row) {
            let (xm, y) = slot.split_at_mut(2 * c0);
            linear_i8_engine(&p1, xm, q1.weight, q1.bias, rq1, y)?;
        }
        for (c, v) in feature.iter_mut().enumerate() {
            *v = slot_max(scratch, row, 2 * c0 + c);
        }
        observe_i8(cfg, obs, LayerId::Pfn { i: 1 }, false, feature, out1);
    }
    Ok(())
}

/// The first `n` bytes of a planned buffer as i8.
fn i8s(buf: &mut [u8], n: usize) -> Result<&mut [i8]> {
    let len = buf.len();
    cast_mut::<i8>(buf.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got: len })?)
}

/// SECOND stage `k` in int8: the f32 stage's conv order and buffer ping-pong
/// (`backbone::second_stage`), each conv requantized with ReLU; returns the stage output's
/// zero point.
#[allow(clippy::too_many_arguments)]
fn second_stage_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    stage: u8,
    input: (BufferId, usize, i32),
    in_hw: (usize, usize),
    out: BufferId,
    tmp: BufferId,
    obs: &mut dyn Observer,
) -> Result<i32> {
    let s = usize::from(stage) % 3;
    let (input, in_ch, mut zp) = input;
    let [input, out, tmp] = arena.views([input, out, tmp])?;
    let extra = cfg.second_layers[s];
    let hw = cfg.second_hw(s);
    let len = cfg.second_channels[s] * hw.0 * hw.1;
    let (input, out, tmp) = (i8s(input, in_ch * in_hw.0 * in_hw.1)?, i8s(out, len)?, i8s(tmp, len)?);
    let first = w.layer(LayerId::Second { stage, conv: 0 })?;
    let first_dst = if extra % 2 == 0 { &mut *out } else { &mut *tmp };
    first.run_conv_i8(input, zp, in_hw.0, in_hw.1, Activation::Relu, first_dst, hw)?;
    zp = first.output_q()?.zero_point;
    observe_i8(cfg, obs, LayerId::Second { stage, conv: 0 }, false, first_dst, first.output_q()?);
    for j in 1..=extra {
        let conv = u8::try_from(j).map_err(|_| Error::WeightMissing)?;
        let id = LayerId::Second { stage, conv };
        let layer = w.layer(id)?;
        let (src, dst) = if (extra - j) % 2 == 0 { (&*tmp, &mut *out) } else { (&*out, &mut *tmp) };
        layer.run_conv_i8(src, zp, hw.0, hw.1, Activation::Relu, dst, hw)?;
        zp = layer.output_q()?.zero_point;
        observe_i8(cfg, obs, id, false, dst, layer.output_q()?);
    }
    Ok(zp)
}

/// Radar FPN branch `branch` in int8 into its channels of `RadarFpn`, on its own output grid;
/// returns that grid's zero point.
fn fpn_branch_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    branch: u8,
    input: (BufferId, i32),
    obs: &mut dyn Observer,
) -> Result<i32> {
    let b = usize::from(branch) % 3;
    let [src, fpn] = arena.views([input.0, BufferId::RadarFpn])?;
    let (in_h, in_w) = cfg.second_hw(b);
    let grid = (cfg.depth_bins, cfg.feat_w());
    let part = cfg.radar_fpn_channels * grid.0 * grid.1;
    let src = i8s(src, cfg.second_channels[b] * in_h * in_w)?;
    let fpn = i8s(fpn, 3 * part)?;
    let dst =
        fpn.get_mut(b * part..(b + 1) * part).ok_or(Error::ShapeMismatch { expected: 3 * part, got: 0 })?;
    let id = LayerId::RadarFpn { branch };
    let layer = w.layer(id)?;
    layer.run_conv_i8(src, input.1, in_h, in_w, Activation::Relu, dst, grid)?;
    observe_i8(cfg, obs, id, false, dst, layer.output_q()?);
    Ok(layer.output_q()?.zero_point)
}

/// One head trunk in int8: `RadarFpn` (zero point `zp`) → `RadarHeadMid`, requantized with
/// ReLU; returns the trunk output's parameters.
fn trunk_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    trunk: LayerId,
    zp: i32,
    obs: &mut dyn Observer,
) -> Result<QParams> {
    let grid = (cfg.depth_bins, cfg.feat_w());
    let [fpn, mid] = arena.views([BufferId::RadarFpn, BufferId::RadarHeadMid])?;
    let fpn = i8s(fpn, cfg.radar_fpn_out() * grid.0 * grid.1)?;
    let mid = i8s(mid, cfg.radar_head_mid_channels * grid.0 * grid.1)?;
    let layer = w.layer(trunk)?;
    layer.run_conv_i8(fpn, zp, grid.0, grid.1, Activation::Relu, mid, grid)?;
    observe_i8(cfg, obs, trunk, false, mid, layer.output_q()?);
    layer.output_q()
}

/// Steps `Second0..=RadarOccupancyHead` in int8 (§19), from the i8 `RadarCanvas` (zero point
/// `canvas_zp`, PFN2's output zero point) to `RadarContext` (real values from the context
/// output conv's accumulators, §15) and `RadarOccupancy` (the stored sigmoid table of the int8
/// logits, `k · 2^−15`). The int8 logits live in the first `D·W` bytes of `RadarFpn`, which no
/// step reads after the occupancy trunk.
pub fn backbone_and_heads_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    canvas_zp: i32,
    obs: &mut dyn Observer,
) -> Result<()> {
    use BufferId as B;
    let canvas_hw = (cfg.radar_rows(), cfg.radar_cols());
    let sc = cfg.second_channels;
    let pf1 = cfg.pfn_channels[1];
    let z0 = second_stage_i8(
        cfg,
        w,
        arena,
        0,
        (B::RadarCanvas, pf1, canvas_zp),
        canvas_hw,
        B::Second0Out,
        B::Second0Tmp,
        obs,
    )?;
    let f0 = fpn_branch_i8(cfg, w, arena, 0, (B::Second0Out, z0), obs)?;
    let hw0 = cfg.second_hw(0);
    let z1 = second_stage_i8(
        cfg,
        w,
        arena,
        1,
        (B::Second0Out, sc[0], z0),
        hw0,
        B::Second1Out,
        B::Second1Tmp,
        obs,
    )?;
    let f1 = fpn_branch_i8(cfg, w, arena, 1, (B::Second1Out, z1), obs)?;
    let hw1 = cfg.second_hw(1);
    let z2 = second_stage_i8(
        cfg,
        w,
        arena,
        2,
        (B::Second1Out, sc[1], z1),
        hw1,
        B::Second2Out,
        B::Second2Tmp,
        obs,
    )?;
    let f2 = fpn_branch_i8(cfg, w, arena, 2, (B::Second2Out, z2), obs)?;
    // The three branches are read as one tensor: one zero point (their scales differ; the
    // converter folded the ratios into the trunks' weights).
    if f1 != f0 || f2 != f0 {
        return Err(Error::QuantChain);
    }
    let grid = (cfg.depth_bins, cfg.feat_w());
    let plane = grid.0 * grid.1;
    // Context head.
    let mid_q = trunk_i8(cfg, w, arena, LayerId::RadarContextConv, f0, obs)?;
    {
        let [mid, ctx] = arena.views([B::RadarHeadMid, B::RadarContext])?;
        let mid = i8s(mid, cfg.radar_head_mid_channels * plane)?;
        let n = cfg.context_channels * plane;
        let ctx = cast_mut::<f32>(ctx)?;
        let got = ctx.len();
        let ctx = ctx.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got })?;
        w.layer(LayerId::RadarContextOut)?.run_conv_i8_real(mid, mid_q.zero_point, grid, ctx, grid)?;
    }
    // Occupancy head.
    let mid_q = trunk_i8(cfg, w, arena, LayerId::RadarOccupancyConv, f0, obs)?;
    {
        let [mid, fpn, occ] = arena.views([B::RadarHeadMid, B::RadarFpn, B::RadarOccupancy])?;
        let mid = i8s(mid, cfg.radar_head_mid_channels * plane)?;
        let logits = i8s(fpn, plane)?;
        let out = w.layer(LayerId::RadarOccupancyOut)?;
        out.run_conv_i8(mid, mid_q.zero_point, grid.0, grid.1, Activation::None, logits, grid)?;
        let lq = out.output_q()?;
        observe_i8(cfg, obs, LayerId::RadarOccupancyOut, false, logits, lq);
        let table = SigmoidTable::from_entries(out.int8()?.table, lq.zero_point)?;
        let occ = cast_mut::<f32>(occ)?;
        check_len(plane, occ.len())?;
        let unit = 1.0 / (1u32 << SIGMOID_FRAC) as f32;
        for (o, &q) in occ.iter_mut().zip(logits.iter()) {
            *o = f32::from(table.get(q)) * unit;
        }
    }
    Ok(())
}

/// The int8 steps `RadarPfn..=RadarOccupancyHead` after the (float) voxelization: [`pfn_i8`],
/// the i8 scatter (empty cells = PFN2's output zero point), [`backbone_and_heads_i8`]. The
/// observer also gets the pillar coordinates (`radar.pillar_coords`, `(row, col)` per pillar
/// as f32) and the canvas (`radar.canvas`, int8), host diagnostics for re-evaluating the stage.
pub fn run_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    pillars: usize,
    obs: &mut dyn Observer,
) -> Result<()> {
    use BufferId as B;
    let z = w.layer(LayerId::Pfn { i: 1 })?.output_q()?;
    {
        let [points, counts, scratch, features] =
            arena.views([B::PillarPoints, B::PillarCounts, B::PfnScratch, B::PillarFeatures])?;
        pfn_i8(
            cfg,
            w,
            cast::<f32>(points)?,
            cast::<u8>(counts)?,
            pillars,
            cast_mut::<i8>(scratch)?,
            cast_mut::<i8>(features)?,
            obs,
        )?;
    }
    {
        let [features, coords, canvas] = arena.views([B::PillarFeatures, B::PillarCoords, B::RadarCanvas])?;
        let n = cfg.pfn_channels[1] * cfg.radar_rows() * cfg.radar_cols();
        let coords = cast::<u32>(coords)?;
        let canvas = i8s(canvas, n)?;
        super::scatter_into(cfg, cast::<i8>(features)?, coords, pillars, z.zero_point as i8, canvas)?;
        if obs.wants_layers() {
            for rc in coords.chunks_exact(2).take(pillars) {
                obs.layer_output(PILLAR_COORDS_NAME, &[rc[0] as f32, rc[1] as f32]);
            }
            obs.layer_output_i8(CANVAS_NAME, canvas, z);
        }
    }
    backbone_and_heads_i8(cfg, w, arena, z.zero_point, obs)
}

/// Observer name of the pillar coordinates in the int8 path (host diagnostics).
pub const PILLAR_COORDS_NAME: &str = "radar.pillar_coords";
/// Observer name of the int8 canvas (host diagnostics).
pub const CANVAS_NAME: &str = "radar.canvas";

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    /// The f64 sigmoid in Q0.15 units.
    fn sigmoid_q15(x: f64) -> f64 {
        32768.0 / (1.0 + libm::exp(-x))
    }

    /// Every entry within ½ Q0.15 LSB of the f64 sigmoid of its logit (no entry saturates
    /// beyond the rounding: σ < 1), σ(0) = 2^14 at the zero point, non-decreasing; for logit
    /// grids from fine (most entries near ½) to coarse (both ends saturated).
    #[test]
    fn sigmoid_table_against_f64() {
        let mut worst = 0.0f64;
        for (scale, zp) in [(0.0103f32, 57), (0.05, -128), (0.2, 0), (0.5, 127), (1.0 / 16.0, -3)] {
            let q = QParams::new(scale, zp).unwrap();
            let t = SigmoidTable::build(q).unwrap();
            for (j, &e) in t.entries.iter().enumerate() {
                let x = f64::from(scale) * (j as f64 - 128.0 - f64::from(zp));
                let err = (f64::from(e) - sigmoid_q15(x)).abs();
                worst = worst.max(err);
                assert!(err <= 0.5, "scale {scale} zp {zp} entry {j}: {e} vs {}", sigmoid_q15(x));
            }
            assert_eq!(t.get(zp as i8), 16384);
            assert!(t.entries.windows(2).all(|w| w[0] <= w[1]));
            let stored: Vec<i32> = t.entries.iter().map(|&e| i32::from(e)).collect();
            assert_eq!(SigmoidTable::from_entries(&stored, zp).unwrap(), t);
        }
        // The coarse grid saturates at both ends.
        let coarse = SigmoidTable::build(QParams::new(0.5, 0).unwrap()).unwrap();
        assert_eq!((coarse.get(-128), coarse.get(127)), (0, 32768));
        std::println!("sigmoid table worst error {worst:.4} LSB");
        assert!(SigmoidTable::build(QParams { scale: 0.0, zero_point: 0 }).is_err());
        assert!(SigmoidTable::build(QParams { scale: 0.1, zero_point: 200 }).is_err());
    }

    /// A stored table is accepted exactly when it could be [`SigmoidTable::build`]'s shape: 256
    /// entries in `[0, 2^15]`, non-decreasing, `2^14` at the logits' zero point.
    #[test]
    fn stored_sigmoid_tables_are_checked() {
        let zp = 20;
        let built = SigmoidTable::build(QParams::new(0.04, zp).unwrap()).unwrap();
        let stored: Vec<i32> = built.entries.iter().map(|&e| i32::from(e)).collect();
        let bad = |f: &dyn Fn(&mut Vec<i32>), zp: i32| {
            let mut t = stored.clone();
            f(&mut t);
            SigmoidTable::from_entries(&t, zp).map(|_| ())
        };
        let param = Err(QuantError::TableParam);
        let z = (zp + 128) as usize;
        assert_eq!(bad(&|_| {}, zp), Ok(()));
        assert_eq!(bad(&|t| t[255] = 32769, zp), param);
        assert_eq!(bad(&|t| t[0] = -1, zp), param);
        assert_eq!(bad(&|t| t[200] = t[199] - 1, zp), param);
        assert_eq!(bad(&|t| t[z] += 1, zp), param);
        // The right table for another zero point.
        assert_eq!(bad(&|_| {}, zp + 1), param);
        assert_eq!(bad(&|_| {}, 128), Err(QuantError::ZeroPointInvalid));
        assert!(bad(
            &|t| {
                t.pop();
            },
            zp
        )
        .is_err());
        // A step table (all 0 below the zero point, 2^15 above) is a valid table.
        let step: Vec<i32> = (0..256)
            .map(|j| {
                if j < z {
                    0
                } else if j == z {
                    16384
                } else {
                    32768
                }
            })
            .collect();
        assert!(SigmoidTable::from_entries(&step, zp).is_ok());
    }

    #[test]
    fn slot_max_takes_the_column_maximum() {
        // 3 slots × row 4: column 1 holds −5, 7, 7; column 3 holds −128 everywhere.
        let s = [0i8, -5, 1, -128, 2, 7, 1, -128, 9, 7, -1, -128];
        assert_eq!(
            [slot_max(&s, 4, 0), slot_max(&s, 4, 1), slot_max(&s, 4, 2), slot_max(&s, 4, 3)],
            [9, 7, 1, -128]
        );
    }
}
