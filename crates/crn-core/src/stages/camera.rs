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

use crate::arena::Arena;
use crate::config::ModelConfig;
use crate::error::Result;
use crate::kernels::activation::{add_relu_inplace, softmax_channels_inplace};
use crate::kernels::{check_len, Activation};
use crate::plan::BufferId;
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// Runs DepthNet for one camera on `CameraNeck`: writes `CameraContext` (C × H × W) and
/// `CameraDepth` (D × H × W softmax probabilities).
pub fn run(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena) -> Result<()> {
    let (h, wd) = (cfg.feat_h(), cfg.feat_w());
    let hw = (h, wd);

    // CamReduce.
    {
        let [neck, a] = arena.f32s([BufferId::CameraNeck, BufferId::CamA])?;
        check_len(cfg.neck_channels * h * wd, neck.len())?;
        w.layer(LayerId::DepthReduce)?.run_conv(neck, h, wd, Activation::Relu, a, hw)?;
    }
    // CamContext.
    {
        let [a, b, ctx] = arena.f32s([BufferId::CamA, BufferId::CamB, BufferId::CameraContext])?;
        w.layer(LayerId::DepthContextConv)?.run_conv(a, h, wd, Activation::Relu, b, hw)?;
        w.layer(LayerId::DepthContextOut)?.run_conv(b, h, wd, Activation::None, ctx, hw)?;
    }
    // CamDepth. Block k reads x, writes conv1 into `t`, conv2 into `y`, then y = relu(y + x);
    // the next block's input is y. Buffers rotate (A→B→C), (C→B→A), (A→B→C): output in C.
    {
        let [a, b, c, depth] =
            arena.f32s([BufferId::CamA, BufferId::CamB, BufferId::CamC, BufferId::CameraDepth])?;
        let block = |k: u8, x: &[f32], t: &mut [f32], y: &mut [f32]| -> Result<()> {
            w.layer(LayerId::DepthBlock { block: k, conv: 0 })?.run_conv(
                x,
                h,
                wd,
                Activation::Relu,
                t,
                hw,
            )?;
            w.layer(LayerId::DepthBlock { block: k, conv: 1 })?.run_conv(
                t,
                h,
                wd,
                Activation::None,
                y,
                hw,
            )?;
            add_relu_inplace(y, x)?;
            w.narrow(y);
            Ok(())
        };
        block(0, a, b, c)?;
        block(1, c, b, a)?;
        block(2, a, b, c)?;
        // f16 model: the logits stay f32 into the softmax (fused); the probabilities are stored.
        w.layer(LayerId::DepthOut)?.run_conv_unrounded(c, h, wd, Activation::None, depth, hw)?;
        softmax_channels_inplace(depth, cfg.depth_bins, h * wd)?;
        w.narrow(depth);
    }
    Ok(())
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
        run(cfg, &w, &mut arena).unwrap();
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
            run(cfg, &w, &mut arena).unwrap();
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
}
