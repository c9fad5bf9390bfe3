//! SECOND, radar SECONDFPN and the context / occupancy heads (CRN-SPEC §2, §10;
//! `docs/front-half-rules.md` "Radar backbone and heads"), from `RadarCanvas` to
//! `RadarContext` and `RadarOccupancy`. Every convolution runs through `LayerW::run_conv`
//! (manifest padding: reflect for SECOND and the 3×3 head convs), so the summation order is the
//! kernels' (bias, then increasing input channel, ky, kx; no fused multiply-add).

use crate::arena::Arena;
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::activation::sigmoid_inplace;
use crate::kernels::Activation;
use crate::pipeline::{NoObserver, Observer};
use crate::plan::{BufferId, Step};
use crate::stages::image::observe;
use crate::weights::manifest::LayerId;
use crate::weights::model::ModelWeights;

/// SECOND stage `k` (step `Second{k}`): conv 0 (stride 1 for stage 0, else 2) reads `input`
/// (`in_hw`), then `L = second_layers[k]` stride-1 convs ping-pong between `out` and `tmp`.
/// Conv `j` writes `out` when `L − j` is even, else `tmp`, so the last conv always ends in `out`.
#[allow(clippy::too_many_arguments)]
fn second_stage(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    stage: u8,
    input: BufferId,
    in_hw: (usize, usize),
    out: BufferId,
    tmp: BufferId,
    obs: &mut dyn Observer,
) -> Result<()> {
    let [input, out, tmp] = arena.f32s([input, out, tmp])?;
    let extra = cfg.second_layers[usize::from(stage) % 3];
    let hw = cfg.second_hw(usize::from(stage));
    let first = w.layer(LayerId::Second { stage, conv: 0 })?;
    let first_dst = if extra % 2 == 0 { &mut *out } else { &mut *tmp };
    first.run_conv(input, in_hw.0, in_hw.1, Activation::Relu, first_dst, hw)?;
    observe(cfg, obs, LayerId::Second { stage, conv: 0 }, false, first_dst);
    for j in 1..=extra {
        let conv = u8::try_from(j).map_err(|_| Error::WeightMissing)?;
        let layer = w.layer(LayerId::Second { stage, conv })?;
        // Conv j reads what conv j − 1 wrote (the other buffer).
        let dst = if (extra - j) % 2 == 0 {
            layer.run_conv(tmp, hw.0, hw.1, Activation::Relu, out, hw)?;
            &*out
        } else {
            layer.run_conv(out, hw.0, hw.1, Activation::Relu, tmp, hw)?;
            &*tmp
        };
        observe(cfg, obs, LayerId::Second { stage, conv }, false, dst);
    }
    Ok(())
}

/// Radar FPN branch `branch` (step `Fpn{branch}`): conv k2 s2 / conv k1 / transposed conv k2 s2
/// (cropped to D × W when the stage-2 size doubles past it), + ReLU, into channels
/// `[branch·fpn, (branch+1)·fpn)` of `RadarFpn`.
fn fpn_branch(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    branch: u8,
    input: BufferId,
    obs: &mut dyn Observer,
) -> Result<()> {
    let [input, fpn] = arena.f32s([input, BufferId::RadarFpn])?;
    let (in_h, in_w) = cfg.second_hw(usize::from(branch));
    let grid = (cfg.depth_bins, cfg.feat_w());
    let part = cfg.radar_fpn_channels * grid.0 * grid.1;
    let start = usize::from(branch) * part;
    let dst =
        fpn.get_mut(start..start + part).ok_or(Error::ShapeMismatch { expected: start + part, got: 0 })?;
    let layer = w.layer(LayerId::RadarFpn { branch })?;
    layer.run_conv(input, in_h, in_w, Activation::Relu, dst, grid)?;
    observe(cfg, obs, LayerId::RadarFpn { branch }, false, dst);
    Ok(())
}

/// One radar head: 3×3 reflect conv + ReLU into `RadarHeadMid`, then 1×1 into `out`
/// (`logits`: the 1×1 output feeds a fused sigmoid, so an f16 model leaves it unrounded).
#[allow(clippy::too_many_arguments)]
fn head(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    trunk: LayerId,
    last: LayerId,
    out: BufferId,
    logits: bool,
    obs: &mut dyn Observer,
) -> Result<()> {
    let [fpn, mid, out] = arena.f32s([BufferId::RadarFpn, BufferId::RadarHeadMid, out])?;
    let grid = (cfg.depth_bins, cfg.feat_w());
    w.layer(trunk)?.run_conv(fpn, grid.0, grid.1, Activation::Relu, mid, grid)?;
    observe(cfg, obs, trunk, false, mid);
    let layer = w.layer(last)?;
    if logits {
        layer.run_conv_unrounded(mid, grid.0, grid.1, Activation::None, out, grid)?;
        // The occupancy logits before the sigmoid (the int8 logit grid's range, §19).
        observe(cfg, obs, last, false, out);
        Ok(())
    } else {
        layer.run_conv(mid, grid.0, grid.1, Activation::None, out, grid)
    }
}

/// Steps `Second0..=RadarOccupancyHead`: from `RadarCanvas` (already in the arena) to
/// `RadarContext` (C × D × W) and `RadarOccupancy` (D × W, sigmoid).
pub fn backbone_and_heads(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena) -> Result<()> {
    backbone_and_heads_observed(cfg, w, arena, &mut NoObserver)
}

/// [`backbone_and_heads`], handing every conv output (SECOND, the FPN branches, the two head
/// trunks) and the occupancy logits before the sigmoid to [`Observer::layer_output`] (when it
/// wants layers; names: `stages::head::layer_name`): the ranges of int8 calibration (§19).
pub fn backbone_and_heads_observed(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    use BufferId as B;
    // Each call below is one plan step, in step order.
    const _: () = assert!(
        (Step::Second0 as u8) < (Step::Fpn0 as u8)
            && (Step::Fpn0 as u8) < (Step::Second1 as u8)
            && (Step::Second1 as u8) < (Step::Fpn1 as u8)
            && (Step::Fpn1 as u8) < (Step::Second2 as u8)
            && (Step::Second2 as u8) < (Step::Fpn2 as u8)
            && (Step::Fpn2 as u8) < (Step::RadarContextHead as u8)
            && (Step::RadarContextHead as u8) < (Step::RadarOccupancyHead as u8)
    );
    let canvas_hw = (cfg.radar_rows(), cfg.radar_cols());
    second_stage(cfg, w, arena, 0, B::RadarCanvas, canvas_hw, B::Second0Out, B::Second0Tmp, obs)?;
    fpn_branch(cfg, w, arena, 0, B::Second0Out, obs)?;
    let hw0 = cfg.second_hw(0);
    second_stage(cfg, w, arena, 1, B::Second0Out, hw0, B::Second1Out, B::Second1Tmp, obs)?;
    fpn_branch(cfg, w, arena, 1, B::Second1Out, obs)?;
    let hw1 = cfg.second_hw(1);
    second_stage(cfg, w, arena, 2, B::Second1Out, hw1, B::Second2Out, B::Second2Tmp, obs)?;
    fpn_branch(cfg, w, arena, 2, B::Second2Out, obs)?;
    let (ctx, occ) = (B::RadarContext, B::RadarOccupancy);
    head(cfg, w, arena, LayerId::RadarContextConv, LayerId::RadarContextOut, ctx, false, obs)?;
    head(cfg, w, arena, LayerId::RadarOccupancyConv, LayerId::RadarOccupancyOut, occ, true, obs)?;
    let occupancy = arena.f32(B::RadarOccupancy)?;
    sigmoid_inplace(occupancy);
    w.narrow(occupancy);
    Ok(())
}
