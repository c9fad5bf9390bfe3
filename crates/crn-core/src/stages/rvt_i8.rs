//! The int8 radar-assisted view transformation (CRN-SPEC §3, `docs/int8-contract.md` §20).
//!
//! [`build_input_i8`] forms the ViewAggregation input of one camera in integers:
//! - F (`camera.context`, real values) is quantized once per tensor at the stage boundary with
//!   the blob's `rvt.context.input` parameters `(s_F, z_F)` into the first `C·H·W` bytes of
//!   `RvtTmp`;
//! - P (`camera.depth`) and O_R (`radar.occupancy`) are read as Q0.15 integers ([`q15`]);
//! - depth path `acc = Σ_h V·P_q·(F_q − z_F)`, radar path `Fc = Σ_h A·(F_q − z_F)` and
//!   `acc = O_q·Fc`, both in i32 (units `s_F·2^−15`), each requantized by its (M, shift) pair of
//!   `rvt.requant` onto the ViewAggregation input grid (ViewAggReduce's `.input`), written in the
//!   f32 path's layout (2C, W, D) into `RvtIn` (i8).
//!
//! [`view_aggregation_i8`]: the three 3×3 convs requantized with ReLU (`RvtIn` → `RvtTmp` →
//! `RvtIn` → `RvtTmp`), the out conv to real values from its accumulators (§15) written (C, W,
//! D) into `rvt.frustum`, then transposed there to (C, D, W) one channel at a time through
//! `RvtIn`'s bytes.

use crate::arena::{cast, cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::geometry::v_bit;
use crate::kernels::{check_len, Activation};
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::quant::tables::SOFTMAX_MAX_LEN;
use crate::quant::{requantize, saturate_i8, QParams, QuantError, Requant, RoundingRule};
use crate::stages::head::quantize_into;
use crate::stages::image::observe_i8;
use crate::stages::rvt::RvtInputs;
use crate::stages::rvt::INPUT_HALF_NAMES;
use crate::weights::blob::Blob;
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// Blob entry of F's per-tensor parameters `(s_F, z_F)` (i8 scalar, §20).
pub const CONTEXT_INPUT: &str = "rvt.context.input";
/// Blob entry of the two (M, shift) pairs, i32 `[2, 2]`: depth path, radar path (§20).
pub const REQUANT: &str = "rvt.requant";
/// One of Q0.15's unit: P and O_R are integers `round(x · 2^15)`.
pub const Q15_ONE: i32 = 1 << 15;
/// Largest feature-map height H whose sums fit in i32: `H · 255 · 2^15 ≤ 2^31 − 1` (§20).
pub const MAX_ROWS_I32: usize = (i32::MAX as usize) / (255 * Q15_ONE as usize);
/// Largest context width C (the depth path's per-(w, d) accumulators are a stack array).
pub const MAX_CONTEXT_CHANNELS: usize = 256;

/// The int8 RVT's own parameters (besides the ViewAggregation layers), from the blob.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RvtQ {
    /// F's quantization parameters (`rvt.context.input`).
    pub context: QParams,
    /// (M, shift) of the depth path (0) and the radar path (1): `s_F·2^−15 / s_in` (§20).
    pub requant: [Requant; 2],
    /// The blob's rounding rule.
    pub rule: RoundingRule,
}

/// Reads [`CONTEXT_INPUT`] and [`REQUANT`] (the pairs checked by [`Requant::new`]).
pub fn rvt_q(blob: &Blob<'_>, rule: RoundingRule) -> Result<RvtQ> {
    let rq = blob.i32(REQUANT, &[2, 2])?;
    let pair = |h: usize| -> Result<Requant> {
        let (m, s) = (rq.get(2 * h).copied().unwrap_or(0), rq.get(2 * h + 1).copied().unwrap_or(0));
        Ok(Requant::new(m, s)?)
    };
    Ok(RvtQ { context: blob.qparams(CONTEXT_INPUT)?, requant: [pair(0)?, pair(1)?], rule })
}

/// A probability as a Q0.15 integer: `clamp(⌊x·2^15 + ½⌋, 0, 2^15)` in f64 (exact for every
/// f32), NaN → 0. Exact for the int8 DepthNet's depth (`k·2^−15`).
#[inline]
pub fn q15(x: f32) -> i32 {
    let v = libm::floor(f64::from(x) * f64::from(Q15_ONE) + 0.5);
    if v.is_nan() {
        0
    } else {
        v.clamp(0.0, f64::from(Q15_ONE)) as i32
    }
}

/// [`build_input_i8`] then [`view_aggregation_i8`] for camera `cam` (the int8 form of
/// [`crate::stages::rvt::run`]). The two int8 halves of `RvtIn` go to
/// [`Observer::layer_output_i8`] as [`INPUT_HALF_NAMES`] (host diagnostics and tests).
pub fn run(
    cfg: &ModelConfig,
    w: &ModelWeights,
    cam: usize,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    build_input_i8(cfg, w, cam, arena)?;
    if obs.wants_layers() {
        let q = w.layer(LayerId::ViewAggReduce)?.int8()?.input;
        let [v] = arena.views([BufferId::RvtIn])?;
        let input: &[i8] = cast(v)?;
        let (dep, rad) = input.split_at(input.len() / 2);
        obs.layer_output_i8(INPUT_HALF_NAMES[0], dep, q);
        obs.layer_output_i8(INPUT_HALF_NAMES[1], rad, q);
    }
    view_aggregation_i8(cfg, w, arena, obs)
}

/// [`Step::RvtBuild`](crate::plan::Step::RvtBuild) in int8 (§20): writes `RvtIn` (i8, 2C × W ×
/// D, the grid of ViewAggReduce's input) from `CameraContext`, `CameraDepth`, `RadarOccupancy`
/// and the camera's V and A masks; F's quantized values in the first `C·H·W` bytes of `RvtTmp`.
pub fn build_input_i8(cfg: &ModelConfig, w: &ModelWeights, cam: usize, arena: &mut Arena) -> Result<()> {
    let q = *w.rvt_q().ok_or(Error::WeightMissing)?;
    let z_in = w.layer(LayerId::ViewAggReduce)?.int8()?.input.zero_point;
    build_input_q(cfg, &q, z_in, cam, arena)
}

/// [`build_input_i8`] with the parameters given: `q` (F's grid, the two pairs, the rule) and
/// the ViewAggregation input zero point `z_in`.
pub fn build_input_q(cfg: &ModelConfig, q: &RvtQ, z_in: i32, cam: usize, arena: &mut Arena) -> Result<()> {
    if cam >= cfg.cameras {
        return Err(Error::ShapeMismatch { expected: cfg.cameras, got: cam });
    }
    let (cn, dn, hn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    if hn > MAX_ROWS_I32 {
        return Err(QuantError::AccumulatorOverflow { terms: hn }.into());
    }
    if cn > MAX_CONTEXT_CHANNELS {
        return Err(Error::ShapeMismatch { expected: MAX_CONTEXT_CHANNELS, got: cn });
    }
    if dn > SOFTMAX_MAX_LEN {
        return Err(Error::ShapeMismatch { expected: SOFTMAX_MAX_LEN, got: dn });
    }
    crate::quant::check_zero_point(z_in)?;
    let [ctx_b, depth_b, occ_b, v_b, a_b, out_b, fq_b] = arena.views([
        BufferId::CameraContext,
        BufferId::CameraDepth,
        BufferId::RadarOccupancy,
        BufferId::LutVMask,
        BufferId::LutAMask,
        BufferId::RvtIn,
        BufferId::RvtTmp,
    ])?;
    let RvtInputs { context, depth, occupancy, v_mask, a_mask } =
        RvtInputs::new(cfg, cam, [ctx_b, depth_b, occ_b, v_b, a_b])?;
    let out: &mut [i8] = cast_mut(out_b)?;
    let fq: &mut [i8] = cast_mut(fq_b)?;
    let n_ctx = cn * hn * wn;
    check_len(2 * cn * wn * dn, out.len())?;
    let got = fq.len();
    let fq = fq.get_mut(..n_ctx).ok_or(Error::ShapeMismatch { expected: n_ctx, got })?;

    // The one floating-point step: F onto its int8 grid (f64 division, QParams::quantize).
    quantize_into(context, q.context, fq)?;
    let zf = q.context.zero_point;
    let f = |c: usize, h: usize, x: usize| -> i32 {
        i32::from(fq.get((c * hn + h) * wn + x).copied().unwrap_or(0)) - zf
    };
    let (dep, rad) = out.split_at_mut(cn * wn * dn);

    // Depth path: per (w, d) the C sums over h in i32 (|term| ≤ 2^15·255, H ≤ MAX_ROWS_I32).
    let mut acc = [0i32; MAX_CONTEXT_CHANNELS];
    let acc = acc.get_mut(..cn).ok_or(Error::ShapeMismatch { expected: MAX_CONTEXT_CHANNELS, got: cn })?;
    for x in 0..wn {
        for d in 0..dn {
            acc.fill(0);
            for h in 0..hn {
                let point = (d * hn + h) * wn + x;
                if !v_bit(v_mask, point) {
                    continue;
                }
                let p = q15(depth.get(point).copied().unwrap_or(0.0));
                for (c, a) in acc.iter_mut().enumerate() {
                    *a = a.wrapping_add(p.wrapping_mul(f(c, h, x)));
                }
            }
            for (c, &a) in acc.iter().enumerate() {
                if let Some(o) = dep.get_mut((c * wn + x) * dn + d) {
                    *o = saturate_i8(requantize(a, q.requant[0], q.rule), z_in);
                }
            }
        }
    }
    // Radar path: the masked rows' sum of F (|Fc| ≤ 255·H) times O_q, per (c, w, d).
    let mut occ = [0i32; SOFTMAX_MAX_LEN];
    let occ = occ.get_mut(..dn).ok_or(Error::ShapeMismatch { expected: SOFTMAX_MAX_LEN, got: dn })?;
    for x in 0..wn {
        for (d, o) in occ.iter_mut().enumerate() {
            *o = q15(occupancy.get(d * wn + x).copied().unwrap_or(0.0));
        }
        for c in 0..cn {
            let mut collapsed = 0i32;
            for h in 0..hn {
                if v_bit(a_mask, h * wn + x) {
                    collapsed = collapsed.wrapping_add(f(c, h, x));
                }
            }
            let row = rad.get_mut((c * wn + x) * dn..(c * wn + x + 1) * dn).ok_or(Error::WeightShape)?;
            for (r, &o) in row.iter_mut().zip(occ.iter()) {
                *r = saturate_i8(requantize(o.wrapping_mul(collapsed), q.requant[1], q.rule), z_in);
            }
        }
    }
    Ok(())
}

/// [`Step::ViewAgg`](crate::plan::Step::ViewAgg) in int8 (§20): the three requantized convs
/// with ReLU on `RvtIn` / `RvtTmp` (i8), the out conv's real outputs (§15) into `RvtFrustum`
/// as (C, W, D), then transposed in place to (C, D, W) one channel plane at a time (the plane
/// copied to `RvtIn`'s bytes first). Zero points are checked along the chain
/// ([`Error::QuantChain`]).
pub fn view_aggregation_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    let (cn, dn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_w());
    let hw = (wn, dn);
    let plane = wn * dn;
    let [in_b, tmp_b, fr_b] = arena.views([BufferId::RvtIn, BufferId::RvtTmp, BufferId::RvtFrustum])?;
    let input: &mut [i8] = cast_mut(in_b)?;
    let tmp: &mut [i8] = cast_mut(tmp_b)?;
    let frustum: &mut [f32] = cast_mut(fr_b)?;
    check_len(2 * cn * plane, input.len())?;
    check_len(2 * cn * plane, tmp.len())?;
    check_len(cn * plane, frustum.len())?;
    let (reduce, conv0, conv1, out) = (
        w.layer(LayerId::ViewAggReduce)?,
        w.layer(LayerId::ViewAggConv { i: 0 })?,
        w.layer(LayerId::ViewAggConv { i: 1 })?,
        w.layer(LayerId::ViewAggOut)?,
    );
    let z = reduce.int8()?.input.zero_point;
    reduce.run_conv_i8(input, z, wn, dn, Activation::Relu, tmp, hw)?;
    observe_i8(cfg, obs, LayerId::ViewAggReduce, false, tmp, reduce.output_q()?);
    conv0.run_conv_i8(tmp, reduce.output_q()?.zero_point, wn, dn, Activation::Relu, input, hw)?;
    observe_i8(cfg, obs, LayerId::ViewAggConv { i: 0 }, false, input, conv0.output_q()?);
    conv1.run_conv_i8(input, conv0.output_q()?.zero_point, wn, dn, Activation::Relu, tmp, hw)?;
    observe_i8(cfg, obs, LayerId::ViewAggConv { i: 1 }, false, tmp, conv1.output_q()?);
    out.run_conv_i8_real(tmp, conv1.output_q()?.zero_point, hw, frustum, hw)?;
    // (C, W, D) → (C, D, W): one plane of W·D f32 fits RvtIn's 2C·W·D bytes when C ≥ 2.
    let got = input.len();
    let scratch_bytes = bytemuck::cast_slice_mut::<i8, u8>(input)
        .get_mut(..4 * plane)
        .ok_or(Error::ShapeMismatch { expected: 4 * plane, got })?;
    let scratch: &mut [f32] = cast_mut(scratch_bytes)?;
    for ch in frustum.chunks_exact_mut(plane.max(1)) {
        scratch.copy_from_slice(ch);
        for d in 0..dn {
            for x in 0..wn {
                if let (Some(o), Some(&v)) = (ch.get_mut(d * wn + x), scratch.get(x * dn + d)) {
                    *o = v;
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::build_luts;
    use crate::geometry::test_support::*;
    use crate::plan::plan_for;
    use crate::weights::blob::Precision;

    /// MICRO camera 1 (geometry::tests::micro_tables_by_hand: V = 1 only for h = 1; A(h = 0) =
    /// 0, A(h = 1) = 1), worked by hand with `(s_F, z_F) = (0.5, 3)`, `z_in = −2` and both pairs
    /// `S = 2^−15` (M = 2^30, shift 14), so each output is `round(acc / 2^15) − 2`.
    #[test]
    fn input_hand_worked_on_micro() {
        let cfg = &MICRO;
        let p = plan_for(cfg, Precision::Int8);
        let mut mem = AlignedBytes::new(p.arena_bytes);
        let mut arena = Arena::new(mem.bytes_mut(), p).unwrap();
        build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        let (cn, dn, hn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
        {
            let [f, d, o] = arena
                .f32s([BufferId::CameraContext, BufferId::CameraDepth, BufferId::RadarOccupancy])
                .unwrap();
            f.fill(0.0);
            d.fill(0.0);
            o.fill(0.0);
            // F[c][h][w], P[d][h][w], O[d][w] at w = 2.
            f[2] = 7.0; // c 0, h 0: masked out of both paths
            d[2] = 1.0; // d 0, h 0 (V = 0)
            f[wn + 2] = 2.25; // c 0, h 1: F_q = ⌊4.5 + ½⌋ + 3 = 8
            f[(hn + 1) * wn + 2] = -2.25; // c 1, h 1: F_q = ⌊−4.5 + ½⌋ + 3 = −1
            d[wn + 2] = 0.75; // d 0, h 1: P_q = 24576
            o[2] = 0.625; // d 0: O_q = 20480
        }
        let pair = Requant::new(1 << 30, 14).unwrap();
        for (rule, rad_c1) in [(RoundingRule::SingleRoundHalfUp, -4), (RoundingRule::DoubleRounding, -5)] {
            let q = RvtQ { context: QParams::new(0.5, 3).unwrap(), requant: [pair, pair], rule };
            build_input_q(cfg, &q, -2, 1, &mut arena).unwrap();
            let [v] = arena.views([BufferId::RvtIn]).unwrap();
            let out: &[i8] = cast(v).unwrap();
            let at = |c: usize, x: usize, d: usize| out[(c * wn + x) * dn + d];
            // I_dep: 24576·5 / 2^15 = 3.75 → 4; 24576·(−4) / 2^15 = −3 exactly.
            assert_eq!((at(0, 2, 0), at(1, 2, 0)), (2, -5));
            // I_rad: Fc = 5 and −4; 20480·5 / 2^15 = 3.125 → 3; 20480·(−4) / 2^15 = −2.5, a
            // negative tie: −2 (single, ties toward +∞) or −3 (double, ties away from zero).
            assert_eq!((at(cn, 2, 0), at(cn + 1, 2, 0)), (1, rad_c1));
            // Zero context elsewhere (F_q = z_F), zero depth or occupancy: real 0 = z_in.
            assert_eq!((at(0, 0, 0), at(2, 2, 0), at(0, 2, 1), at(cn, 2, 1)), (-2, -2, -2, -2));
        }
        let q = RvtQ {
            context: QParams::new(0.5, 3).unwrap(),
            requant: [pair, pair],
            rule: RoundingRule::SingleRoundHalfUp,
        };
        assert!(build_input_q(cfg, &q, 128, 1, &mut arena).is_err());
        assert!(build_input_q(cfg, &q, -2, 2, &mut arena).is_err());
    }

    #[test]
    fn q15_rounds_half_up_and_clamps() {
        assert_eq!(q15(0.0), 0);
        assert_eq!(q15(1.0), 32768);
        assert_eq!(q15(2.0), 32768);
        assert_eq!(q15(-0.5), 0);
        assert_eq!(q15(f32::NAN), 0);
        assert_eq!(q15(f32::INFINITY), 32768);
        assert_eq!(q15(f32::NEG_INFINITY), 0);
        // Exact grid values k·2^−15 come back as k.
        for k in [1, 2, 468, 16384, 32767] {
            assert_eq!(q15(k as f32 / 32768.0), k);
        }
        // Ties toward +∞: (k + ½)·2^−15 → k + 1; just below the tie → k.
        assert_eq!(q15(1.5 / 32768.0), 2);
        assert_eq!(q15(0.5 / 32768.0), 1);
        let below = f32::from_bits((0.5f32 / 32768.0).to_bits() - 1);
        assert_eq!(q15(below), 0);
        // The f32 value just below ½·2^−15 + 0 at a larger magnitude (no f32 double rounding).
        let x = f32::from_bits((100.5f32 / 32768.0).to_bits() - 1);
        assert_eq!(q15(x), 100);
    }

    #[test]
    fn the_i32_row_bound() {
        assert_eq!(MAX_ROWS_I32, 257);
        assert!(MAX_ROWS_I32 as i64 * 255 * 32768 <= i32::MAX as i64);
        assert!((MAX_ROWS_I32 as i64 + 1) * 255 * 32768 > i32::MAX as i64);
    }
}
