//! One int8 ResNet-50 Bottleneck block (CRN-SPEC §1, `docs/int8-contract.md` §21): conv1 1×1
//! and conv2 3×3 (the block's stride) requantized with ReLU, conv3 1×1 to its i32 accumulators
//! fused with the identity (the block input, or the downsample 1×1's int8 output) in one
//! rounding (§16, [`residual_relu_i8`]).
//!
//! Buffer roles (the four rotating image buffers of [`super::run_i8`], passed as `ids`):
//! `ids[0]` the block input, `ids[1]` conv1's output and then the downsample's output, `ids[2]`
//! conv3's accumulators (i32), `ids[3]` conv2's output. The downsample runs after conv3, when
//! conv1's output is dead, so the block needs no fifth buffer; the sum is written over the
//! identity, so after a downsampled block `ids[0]` and `ids[1]` swap.

use super::{has_downsample, i8s, layer_hw, layer_in, layer_mid, layer_out, observe_i8};
use crate::arena::{cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::Activation;
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::quant::residual::residual_relu_i8;
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// Where a block runs: layer `layer`, block `block` of it, on an input of `in_hw` pixels whose
/// int8 zero point is `input_zero_point`.
#[derive(Clone, Copy, Debug)]
pub(super) struct BlockAt {
    pub layer: usize,
    pub block: usize,
    pub in_hw: (usize, usize),
    pub input_zero_point: i32,
}

/// Runs Bottleneck `at` on `ids[0]`; returns the zero point of its output (in `ids[0]`
/// afterwards). A zero point that does not chain is [`Error::QuantChain`] (each conv checks its
/// input's; the fused sum checks the identity's), a missing `.add` [`Error::WeightMissing`].
pub(super) fn bottleneck_i8(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    obs: &mut dyn Observer,
    ids: &mut [BufferId; 4],
    at: BlockAt,
) -> Result<i32> {
    let (l, b, hw) = (at.layer, at.block, at.in_hw);
    let id = |conv: u8| LayerId::ImgBlock { layer: l as u8, block: b as u8, conv };
    let (c1, c2, c3) = (w.layer(id(0))?, w.layer(id(1))?, w.layer(id(2))?);
    let cin = if b == 0 { layer_in(cfg, l) } else { layer_out(cfg, l) };
    let mid = layer_mid(cfg, l);
    let out_hw = layer_hw(cfg, l);
    let plane = out_hw.0 * out_hw.1;
    let out_len = layer_out(cfg, l) * plane;
    let down = b == 0 && has_downsample(cfg, l);
    let [x, t, acc, u] = arena.views(*ids)?;
    let x = i8s(x, cin * hw.0 * hw.1)?;
    {
        let t1 = i8s(&mut *t, mid * hw.0 * hw.1)?;
        c1.run_conv_i8(x, at.input_zero_point, hw.0, hw.1, Activation::Relu, t1, hw)?;
        observe_i8(cfg, obs, id(0), false, t1, c1.output_q()?);
        let t2 = i8s(u, mid * plane)?;
        c2.run_conv_i8(t1, c1.output_q()?.zero_point, hw.0, hw.1, Activation::Relu, t2, out_hw)?;
        observe_i8(cfg, obs, id(1), false, t2, c2.output_q()?);
        let got = acc.len();
        let acc = cast_mut::<i32>(
            acc.get_mut(..4 * out_len).ok_or(Error::ShapeMismatch { expected: 4 * out_len, got })?,
        )?;
        c3.run_conv_i8_acc(t2, c2.output_q()?.zero_point, out_hw, acc, out_hw)?;
    }
    let identity_zero_point = if down {
        let dl = w.layer(LayerId::ImgDownsample { layer: l as u8 })?;
        let d = i8s(&mut *t, out_len)?;
        dl.run_conv_i8(x, at.input_zero_point, hw.0, hw.1, Activation::None, d, out_hw)?;
        observe_i8(cfg, obs, LayerId::ImgDownsample { layer: l as u8 }, false, d, dl.output_q()?);
        dl.output_q()?.zero_point
    } else {
        at.input_zero_point
    };
    let (res, res_q) = c3.int8()?.residual.ok_or(Error::WeightMissing)?;
    if res.identity_zero_point != identity_zero_point {
        return Err(Error::QuantChain);
    }
    let identity = if down { i8s(t, out_len)? } else { x };
    let acc = cast_mut::<i32>(acc.get_mut(..4 * out_len).ok_or(Error::WeightShape)?)?;
    residual_relu_i8(&res, acc, identity, plane)?;
    observe_i8(cfg, obs, id(2), true, identity, res_q);
    if down {
        ids.swap(0, 1);
    }
    Ok(res.output_zero_point)
}
