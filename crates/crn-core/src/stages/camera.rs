//! Camera stream: DepthNet (CRN-SPEC §1), f32, zero padding.
//!
//! One camera's neck features (`camera.neck`, `neck_channels × H × W`, in the plan buffer
//! [`BufferId::CameraNeck`]: written by the image stage or copied from the caller) go through
//! - [`Step::CamReduce`](crate::plan::Step::CamReduce): reduce_conv 3×3 + BN + ReLU → `CamA`;
//! - [`Step::CamContext`](crate::plan::Step::CamContext): context_conv 3×3 + BN + ReLU
//!   (`CamA → CamB`), then 1×1 → `camera.context` (C × H × W, no activation);
//! - [`Step::CamDepth`](crate::plan::Step::CamDepth): three BasicBlocks
//!   (`relu(bn2(conv2(relu(bn1(conv1(x))))) + x)`), rotating through `CamA`, `CamB`, `CamC`
//!   so the block input survives for the identity add, then 1×1 → logits (D × H × W) and the
//!   softmax over the D bins per pixel in place → `camera.depth`.
//!
//! Every conv is the engine kernel (`kernels::conv2d`): bias first, then increasing
//! (ic, ky, kx), no FMA; the softmax is `kernels::activation::softmax_channels_inplace`.
//! In an int8 model: [`run_i8`] (`docs/int8-contract.md` §17).

use crate::arena::{cast, cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::activation::{add_relu_inplace, softmax_channels_inplace};
use crate::kernels::{check_len, Activation};
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::quant::residual::residual_relu_i8;
use crate::quant::tables::{softmax_q15, ExpTable, SOFTMAX_MAX_LEN, SOFTMAX_OUT_FRAC};
use crate::quant::QParams;
use crate::stages::head::quantize_into;
use crate::stages::image::{observe, observe_i8};
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// Runs DepthNet for one camera on `CameraNeck`: writes `CameraContext` (C × H × W) and
/// `CameraDepth` (D × H × W softmax probabilities). In an int8 model: [`run_i8`]. For
/// calibration, every layer output, residual sum and the depth logits go to
/// [`Observer::layer_output`] (names: `stages::head::layer_name`, `add_name`).
pub fn run(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    if w.layer(LayerId::DepthReduce)?.q.is_some() {
        return run_i8(cfg, w, arena, obs);
    }
    let (h, wd) = (cfg.feat_h(), cfg.feat_w());
    let hw = (h, wd);

    // CamReduce.
    {
        let [neck, a] = arena.f32s([BufferId::CameraNeck, BufferId::CamA])?;
        check_len(cfg.neck_channels * h * wd, neck.len())?;
        w.layer(LayerId::DepthReduce)?.run_conv(neck, h, wd, Activation::Relu, a, hw)?;
        observe(cfg, obs, LayerId::DepthReduce, false, a);
    }
    // CamContext.
    {
        let [a, b, ctx] = arena.f32s([BufferId::CamA, BufferId::CamB, BufferId::CameraContext])?;
        w.layer(LayerId::DepthContextConv)?.run_conv(a, h, wd, Activation::Relu, b, hw)?;
        observe(cfg, obs, LayerId::DepthContextConv, false, b);
        w.layer(LayerId::DepthContextOut)?.run_conv(b, h, wd, Activation::None, ctx, hw)?;
    }
    // CamDepth. Block k reads x, writes conv1 into `t`, conv2 into `y`, then y = relu(y + x);
    // the next block's input is y. Buffers rotate (A→B→C), (C→B→A), (A→B→C): output in C.
    {
        let [a, b, c, depth] =
            arena.f32s([BufferId::CamA, BufferId::CamB, BufferId::CamC, BufferId::CameraDepth])?;
        let mut block = |k: u8, x: &[f32], t: &mut [f32], y: &mut [f32]| -> Result<()> {
            let c0 = LayerId::DepthBlock { block: k, conv: 0 };
            let c1 = LayerId::DepthBlock { block: k, conv: 1 };
            w.layer(c0)?.run_conv(x, h, wd, Activation::Relu, t, hw)?;
            observe(cfg, obs, c0, false, t);
            w.layer(c1)?.run_conv(t, h, wd, Activation::None, y, hw)?;
            observe(cfg, obs, c1, false, y);
            add_relu_inplace(y, x)?;
            w.narrow(y);
            observe(cfg, obs, c1, true, y);
            Ok(())
        };
        block(0, a, b, c)?;
        block(1, c, b, a)?;
        block(2, a, b, c)?;
        // f16 model: the logits stay f32 into the softmax (fused); the probabilities are stored.
        w.layer(LayerId::DepthOut)?.run_conv_unrounded(c, h, wd, Activation::None, depth, hw)?;
        observe(cfg, obs, LayerId::DepthOut, false, depth);
        softmax_channels_inplace(depth, cfg.depth_bins, h * wd)?;
        w.narrow(depth);
    }
    Ok(())
}

/// The int8 DepthNet (`docs/int8-contract.md` §17). `camera.neck` (f32 values) is quantized
/// once (f64 division, `QParams::quantize`: per branch with the branch's parameters when the
/// image neck is int8, else with the reduce_conv's input parameters, `quantize_neck`) into
/// the first bytes of `CamC`; then, with fixed buffer roles (`CamA` the block input and output,
/// `CamB` conv1's output, `CamC` conv2's i32 accumulators):
/// - reduce_conv and context_conv requantized with ReLU (`CamA`, `CamB`);
/// - context output conv to real values from its accumulators (§15) → `camera.context`;
/// - each BasicBlock: conv1 requantized with ReLU, conv2's accumulators fused with the
///   residual sum (§16), the sum written over the block input in `CamA`;
/// - the depth logits requantized to int8 (into `CamC`), and the integer softmax over the
///   D bins of each pixel ([`depth_softmax_q15`]): `camera.depth` = the Q0.15 probability
///   `p / 2^15` (exact in f32).
pub fn run_i8(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let (h, wd) = (cfg.feat_h(), cfg.feat_w());
    let hw = (h, wd);
    let px = h * wd;
    let mid = cfg.depth_mid_channels;
    let act_len = mid * px;
    let reduce = w.layer(LayerId::DepthReduce)?;
    let reduce_in = reduce.int8()?.input;
    {
        let [neck, a, c] = arena.views([BufferId::CameraNeck, BufferId::CamA, BufferId::CamC])?;
        let n = cfg.neck_channels * px;
        let neck = cast::<f32>(neck)?;
        check_len(n, neck.len())?;
        let xq = i8s(c, n)?;
        quantize_neck(cfg, w, neck, reduce_in, xq)?;
        let a = i8s(a, act_len)?;
        reduce.run_conv_i8(xq, reduce_in.zero_point, h, wd, Activation::Relu, a, hw)?;
        observe_i8(cfg, obs, LayerId::DepthReduce, false, a, reduce.output_q()?);
    }
    let mut x_zp = reduce.output_q()?.zero_point;
    {
        let [a, b, ctx] = arena.views([BufferId::CamA, BufferId::CamB, BufferId::CameraContext])?;
        let (a, b) = (i8s(a, act_len)?, i8s(b, act_len)?);
        let conv = w.layer(LayerId::DepthContextConv)?;
        conv.run_conv_i8(a, x_zp, h, wd, Activation::Relu, b, hw)?;
        observe_i8(cfg, obs, LayerId::DepthContextConv, false, b, conv.output_q()?);
        let n = cfg.context_channels * px;
        let ctx = cast_mut::<f32>(ctx)?;
        let got = ctx.len();
        let ctx = ctx.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got })?;
        w.layer(LayerId::DepthContextOut)?.run_conv_i8_real(b, conv.output_q()?.zero_point, hw, ctx, hw)?;
    }
    for k in 0..3u8 {
        let (id0, id1) =
            (LayerId::DepthBlock { block: k, conv: 0 }, LayerId::DepthBlock { block: k, conv: 1 });
        let (c0, c1) = (w.layer(id0)?, w.layer(id1)?);
        let [a, b, c] = arena.views([BufferId::CamA, BufferId::CamB, BufferId::CamC])?;
        let (x, t) = (i8s(a, act_len)?, i8s(b, act_len)?);
        c0.run_conv_i8(x, x_zp, h, wd, Activation::Relu, t, hw)?;
        observe_i8(cfg, obs, id0, false, t, c0.output_q()?);
        let got = c.len();
        let acc = cast_mut::<i32>(
            c.get_mut(..4 * act_len).ok_or(Error::ShapeMismatch { expected: 4 * act_len, got })?,
        )?;
        c1.run_conv_i8_acc(t, c0.output_q()?.zero_point, hw, acc, hw)?;
        let (res, res_q) = c1.int8()?.residual.ok_or(Error::WeightMissing)?;
        if res.identity_zero_point != x_zp {
            return Err(Error::QuantChain);
        }
        residual_relu_i8(&res, acc, x, px)?;
        observe_i8(cfg, obs, id1, true, x, res_q);
        x_zp = res.output_zero_point;
    }
    {
        let out = w.layer(LayerId::DepthOut)?;
        // The logits go to act_c (4·mid·P bytes: room for D ≤ 4·mid bins, more than act_b's
        // mid·P when D > mid, e.g. the 204.8 m range configuration's 280 bins).
        let [a, c, depth] = arena.views([BufferId::CamA, BufferId::CamC, BufferId::CameraDepth])?;
        let d = cfg.depth_bins;
        let logits = i8s(c, d * px)?;
        out.run_conv_i8(i8s(a, act_len)?, x_zp, h, wd, Activation::None, logits, hw)?;
        observe_i8(cfg, obs, LayerId::DepthOut, false, logits, out.output_q()?);
        let table = ExpTable::from_entries(out.int8()?.exp)?;
        let depth = cast_mut::<f32>(depth)?;
        let got = depth.len();
        let depth = depth.get_mut(..d * px).ok_or(Error::ShapeMismatch { expected: d * px, got })?;
        depth_softmax_q15(logits, d, px, &table, depth)?;
    }
    Ok(())
}

/// DepthNet's int8 input (§17). When the image neck is int8 (its four branch layers are int8
/// layers of the blob), each branch's slice of `camera.neck` is quantized with that branch's
/// output parameters, which gives back its int8 values exactly (the slice holds their grid
/// values); the branches must share the reduce_conv's input zero point ([`Error::QuantChain`]),
/// and the converter folded their scale ratios into the reduce_conv's weights. Otherwise (a
/// blob with a float neck) the whole tensor is quantized with the reduce_conv's input parameters.
fn quantize_neck(
    cfg: &ModelConfig,
    w: &ModelWeights,
    neck: &[f32],
    input: QParams,
    out: &mut [i8],
) -> Result<()> {
    if w.layer(LayerId::ImgNeck { branch: 0 })?.q.is_none() {
        return quantize_into(neck, input, out);
    }
    let slice = cfg.image.neck_branch_channels * cfg.feat_pixels();
    check_len(4 * slice, neck.len())?;
    for (branch, (x, q)) in
        neck.chunks_exact(slice.max(1)).zip(out.chunks_exact_mut(slice.max(1))).enumerate()
    {
        let p = w.layer(LayerId::ImgNeck { branch: branch as u8 })?.output_q()?;
        if p.zero_point != input.zero_point {
            return Err(Error::QuantChain);
        }
        quantize_into(x, p, q)?;
    }
    Ok(())
}

/// The integer depth softmax (`docs/int8-contract.md` §17): for each of the `pixels` columns of
/// the channel-major int8 logits (`bins × pixels`), [`softmax_q15`] over its `bins` values
/// (max-subtract, table, u32 sum, one u64 reciprocal, Q0.15), written to `out` as the f32
/// value `p / 2^15` (exact: `p ≤ 2^15`). `bins` in `1..=SOFTMAX_MAX_LEN`
/// ([`crate::quant::QuantError::TableParam`] otherwise).
pub fn depth_softmax_q15(
    logits: &[i8],
    bins: usize,
    pixels: usize,
    table: &ExpTable,
    out: &mut [f32],
) -> Result<()> {
    let n = bins.checked_mul(pixels).ok_or(Error::ShapeMismatch { expected: usize::MAX, got: 0 })?;
    check_len(n, logits.len())?;
    check_len(n, out.len())?;
    let mut row = [0i8; SOFTMAX_MAX_LEN];
    let mut p = [0u16; SOFTMAX_MAX_LEN];
    let (row, p) = match (row.get_mut(..bins), p.get_mut(..bins)) {
        (Some(r), Some(p)) if bins > 0 => (r, p),
        _ => return Err(crate::quant::QuantError::TableParam.into()),
    };
    let unit = 1.0 / (1u32 << SOFTMAX_OUT_FRAC) as f32;
    for i in 0..pixels {
        for (k, v) in row.iter_mut().enumerate() {
            *v = logits.get(k * pixels + i).copied().unwrap_or(0);
        }
        softmax_q15(row, table, p)?;
        for (k, &v) in p.iter().enumerate() {
            if let Some(o) = out.get_mut(k * pixels + i) {
                *o = f32::from(v) * unit;
            }
        }
    }
    Ok(())
}

/// The first `n` bytes of a planned buffer as i8.
fn i8s(buf: &mut [u8], n: usize) -> Result<&mut [i8]> {
    let len = buf.len();
    cast_mut::<i8>(buf.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got: len })?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TINY;
    use crate::geometry::test_support::*;
    use crate::kernels::conv2d::{conv2d_spec, Conv2d};
    use crate::kernels::Padding;
    use std::vec::Vec;

    /// DepthNet written out with the scalar conv specification, on std vectors.
    fn depthnet_spec(cfg: &ModelConfig, w: &ModelWeights, neck: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (h, wd) = (cfg.feat_h(), cfg.feat_w());
        let conv = |id: LayerId, x: &[f32], act: Activation| -> Vec<f32> {
            let l = w.layer(id).unwrap();
            let k = if matches!(id, LayerId::DepthContextOut | LayerId::DepthOut) { 1 } else { 3 };
            let p = Conv2d {
                in_ch: l.in_ch,
                in_h: h,
                in_w: wd,
                out_ch: l.out_ch,
                k,
                stride: 1,
                pad: k / 2,
                mode: Padding::Zeros,
                act,
            };
            let mut out = std::vec![0.0; l.out_ch * h * wd];
            conv2d_spec(&p, x, l.weight.as_f32().unwrap(), l.bias.as_f32().unwrap(), &mut out).unwrap();
            out
        };
        let r = conv(LayerId::DepthReduce, neck, Activation::Relu);
        let ctx = conv(
            LayerId::DepthContextOut,
            &conv(LayerId::DepthContextConv, &r, Activation::Relu),
            Activation::None,
        );
        let mut x = r;
        for block in 0..3 {
            let t = conv(LayerId::DepthBlock { block, conv: 0 }, &x, Activation::Relu);
            let mut y = conv(LayerId::DepthBlock { block, conv: 1 }, &t, Activation::None);
            for (v, &r) in y.iter_mut().zip(&x) {
                let s = *v + r;
                *v = if s > 0.0 { s } else { 0.0 };
            }
            x = y;
        }
        let logits = conv(LayerId::DepthOut, &x, Activation::None);
        // Softmax per pixel, written out: exp(l − max) / Σ exp, sum in increasing d.
        let px = h * wd;
        let d = cfg.depth_bins;
        let mut p = std::vec![0.0f32; d * px];
        for i in 0..px {
            let m = (0..d).map(|k| logits[k * px + i]).fold(f32::NEG_INFINITY, f32::max);
            let mut s = 0.0f32;
            for k in 0..d {
                p[k * px + i] = libm::expf(logits[k * px + i] - m);
                s += p[k * px + i];
            }
            for k in 0..d {
                p[k * px + i] /= s;
            }
        }
        (ctx, p)
    }

    fn outputs(arena: &mut Arena) -> (Vec<f32>, Vec<f32>) {
        let [ctx, depth] = arena.f32s([BufferId::CameraContext, BufferId::CameraDepth]).unwrap();
        (ctx.to_vec(), depth.to_vec())
    }

    #[test]
    fn depthnet_matches_the_written_out_network_bit_for_bit() {
        let cfg = &TINY;
        let store = weight_storage(cfg, 7);
        let w = weights(cfg, &store);
        let neck = Lcg(3).vec(cfg.neck_channels * cfg.feat_pixels(), 1.0);
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        arena.f32(BufferId::CameraNeck).unwrap().copy_from_slice(&neck);
        run(cfg, &w, &mut arena, &mut crate::pipeline::NoObserver).unwrap();
        let (ctx, depth) = outputs(&mut arena);
        let (ctx_ref, depth_ref) = depthnet_spec(cfg, &w, &neck);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&ctx), bits(&ctx_ref));
        assert_eq!(bits(&depth), bits(&depth_ref));
        // The output is not trivial.
        assert!(ctx.iter().any(|&v| v.abs() > 0.1));
    }

    #[test]
    fn softmax_sums_to_one_and_zero_features_stay_finite() {
        let cfg = &TINY;
        let store = weight_storage(cfg, 11);
        let w = weights(cfg, &store);
        let px = cfg.feat_pixels();
        let inputs = [Lcg(5).vec(cfg.neck_channels * px, 4.0), std::vec![0.0; cfg.neck_channels * px]];
        for neck in &inputs {
            let mut mem = AlignedBytes::for_config(cfg);
            let mut arena = mem.arena(cfg);
            arena.f32(BufferId::CameraNeck).unwrap().copy_from_slice(neck);
            run(cfg, &w, &mut arena, &mut crate::pipeline::NoObserver).unwrap();
            let (ctx, depth) = outputs(&mut arena);
            assert!(ctx.iter().chain(&depth).all(|v| v.is_finite()));
            let mut worst = 0.0f32;
            for i in 0..px {
                let mut s = 0.0f32;
                for k in 0..cfg.depth_bins {
                    let p = depth[k * px + i];
                    assert!((0.0..=1.0).contains(&p));
                    s += p;
                }
                worst = worst.max((s - 1.0).abs());
            }
            assert!(worst < 1e-5, "worst |Σp − 1| = {worst}");
        }
    }

    /// The Q0.15 value the contract's rule gives a row of `n` logits whose maximum has weight
    /// `2^22` and whose sum is `sum`: `⌊(e·⌊2^53/sum⌋ + 2^37) / 2^38⌋`, written from §6.
    fn q15(e: u64, sum: u64) -> u16 {
        ((e * ((1u64 << 53) / sum) + (1u64 << 37)) >> 38) as u16
    }

    /// Hand-worked rows: all-equal logits (D = 70: 70·2^22 sums, r = ⌊2^31/70⌋ = 30678337,
    /// p = ⌊30678337/2^16 + ½⌋ = 468), a tie of two maxima with the rest at weight 0 (16384
    /// each), a saturated one-hot row (32768 and zeros), and the channel-major layout (bin k of
    /// pixel i at `k·pixels + i`).
    #[test]
    fn depth_softmax_hand_worked() {
        // Steep table: exp(−0.5·j)·2^22 rounds to 0 from j = 32 on.
        let steep = ExpTable::build(0.5).unwrap();
        assert_eq!(steep.entries[255], 0);
        let (d, px) = (70, 3);
        let mut logits = std::vec![-128i8; d * px];
        for k in 0..d {
            logits[k * px] = 7; // pixel 0: flat
        }
        logits[5 * px + 1] = 127; // pixel 1: tie of bins 5 and 69, others at weight 0
        logits[69 * px + 1] = 127;
        logits[3 * px + 2] = 127; // pixel 2: one hot
        let mut out = std::vec![0.0f32; d * px];
        depth_softmax_q15(&logits, d, px, &steep, &mut out).unwrap();
        assert_eq!(q15(1 << 22, 70 << 22), 468);
        for k in 0..d {
            assert_eq!(out[k * px], 468.0 / 32768.0, "flat bin {k}");
            let tie = if k == 5 || k == 69 { 0.5 } else { 0.0 };
            assert_eq!(out[k * px + 1], tie, "tie bin {k}");
            assert_eq!(out[k * px + 2], if k == 3 { 1.0 } else { 0.0 }, "one-hot bin {k}");
        }
        // Ties at any table: equal logits get equal probabilities, bit for bit.
        let soft = ExpTable::build(0.01).unwrap();
        let row: std::vec::Vec<i8> = (0..d).map(|k| [3i8, 3, -2, 9, 9][k % 5]).collect();
        let mut p = std::vec![0.0f32; d];
        depth_softmax_q15(&row, d, 1, &soft, &mut p).unwrap();
        for k in 0..d {
            assert_eq!(p[k], p[k % 5], "bin {k}");
        }
        let sum: u64 = row.iter().map(|&q| soft.entries[(9 - q as i32) as usize] as u64).sum();
        assert_eq!(p[3], f32::from(q15(1 << 22, sum)) / 32768.0);
    }

    /// D = 70 (the real configurations) and D = 14 (tiny) on random logits, with 1, 8 and 77
    /// pixels: every probability within ½ + (D + 1)/256 + 2^−16 Q0.15 LSB of the f64 softmax of
    /// `s·q` (§6's bound), and each pixel's Q0.15 values summing to 32768 within D/2 + 1.
    #[test]
    fn depth_softmax_against_f64() {
        let mut rng = Lcg(0x5eed);
        let mut worst = 0.0f64;
        for scale in [0.03f32, 0.0625, 0.2] {
            let table = ExpTable::build(scale).unwrap();
            for (d, px) in [(70usize, 1usize), (70, 8), (70, 77), (14, 77)] {
                let logits: std::vec::Vec<i8> =
                    rng.vec(d * px, 1.0).iter().map(|&v| (v * 127.0) as i8).collect();
                let mut out = std::vec![0.0f32; d * px];
                depth_softmax_q15(&logits, d, px, &table, &mut out).unwrap();
                for i in 0..px {
                    let max = (0..d).map(|k| logits[k * px + i]).max().unwrap() as f64;
                    let e = |k: usize| ((logits[k * px + i] as f64 - max) * scale as f64).exp();
                    let z: f64 = (0..d).map(e).sum();
                    let mut sum = 0u64;
                    for k in 0..d {
                        let q = out[k * px + i] * 32768.0;
                        assert_eq!(q, q.round(), "off the Q0.15 grid");
                        sum += q as u64;
                        let err = (q as f64 - e(k) / z * 32768.0).abs();
                        worst = worst.max(err);
                        assert!(err <= 0.5 + (d as f64 + 1.0) / 256.0 + 1.0 / 65536.0, "d {d} err {err}");
                    }
                    assert!(sum.abs_diff(32768) <= d as u64 / 2 + 1, "d {d}: Σ = {sum}");
                }
            }
        }
        std::println!("depth softmax worst error {worst:.3} LSB");
    }

    #[test]
    fn depth_softmax_errors_are_typed() {
        use crate::quant::QuantError;
        let t = ExpTable::build(0.1).unwrap();
        let mut out = [0.0f32; 4];
        assert_eq!(depth_softmax_q15(&[], 0, 4, &t, &mut out[..0]), Err(QuantError::TableParam.into()));
        assert!(depth_softmax_q15(&[0; 3], 2, 2, &t, &mut out).is_err());
        assert!(depth_softmax_q15(&[0; 4], 2, 2, &t, &mut out[..3]).is_err());
        let long = std::vec![0i8; SOFTMAX_MAX_LEN + 1];
        let mut o = std::vec![0.0f32; SOFTMAX_MAX_LEN + 1];
        assert_eq!(
            depth_softmax_q15(&long, SOFTMAX_MAX_LEN + 1, 1, &t, &mut o),
            Err(QuantError::TableParam.into())
        );
        assert!(depth_softmax_q15(&[0; 4], usize::MAX, 2, &t, &mut out).is_err());
    }

    /// A stored table is accepted exactly when it could be [`ExpTable::build`]'s: first entry
    /// 2^22, entries in [0, 2^22], non-increasing, 256 of them.
    #[test]
    fn stored_exp_tables_are_checked() {
        use crate::quant::QuantError;
        let built = ExpTable::build(0.07).unwrap();
        let stored: std::vec::Vec<i32> = built.entries.iter().map(|&e| e as i32).collect();
        assert_eq!(ExpTable::from_entries(&stored).unwrap().entries, built.entries);
        let bad = |f: &dyn Fn(&mut std::vec::Vec<i32>)| {
            let mut t = stored.clone();
            f(&mut t);
            ExpTable::from_entries(&t).map(|_| ())
        };
        let param = Err(QuantError::TableParam);
        assert_eq!(bad(&|t| t[0] = (1 << 22) - 1), param);
        assert_eq!(bad(&|t| t[0] = 1 << 23), param);
        assert_eq!(bad(&|t| t[200] = t[199] + 1), param);
        assert_eq!(bad(&|t| t[255] = -1), param);
        assert_eq!(bad(&|t| t.iter_mut().for_each(|v| *v = 1 << 22)), Ok(()));
        assert!(bad(&|t| {
            t.pop();
        })
        .is_err());
    }
}
