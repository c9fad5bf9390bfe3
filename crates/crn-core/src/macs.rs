//! Multiply-accumulate counts per stage, computed from the configuration.
//!
//! One MAC is one multiply and one add of a convolution, transposed convolution, linear layer,
//! height-collapse product or bilinear tap. Element-wise work (activations, BN is folded,
//! softmax, LayerNorm, pooling additions) is not counted. Counts are for one frame with every
//! camera, so `macs / seconds` is the achieved MAC rate of a stage. The radar stream's
//! PillarFeatureNet is counted at capacity (every pillar slot is processed, CRN-SPEC §2).

use crate::config::{ModelConfig, MFA_MODALITIES};
use crate::pipeline::Stage;

/// MACs of a `k×k` convolution producing `out_ch × out_pixels` from `in_ch` channels.
pub const fn conv(in_ch: usize, out_ch: usize, k: usize, out_pixels: usize) -> u64 {
    (in_ch * out_ch * k * k) as u64 * out_pixels as u64
}

/// MACs of a transposed convolution with kernel `k` over `in_pixels` input pixels.
pub const fn conv_transpose(in_ch: usize, out_ch: usize, k: usize, in_pixels: usize) -> u64 {
    (in_ch * out_ch * k * k) as u64 * in_pixels as u64
}

/// DepthNet (CRN-SPEC §1) for all cameras: reduce_conv, context branch, three BasicBlocks,
/// depth output.
pub const fn camera(cfg: &ModelConfig) -> u64 {
    let px = cfg.feat_pixels();
    let (neck, mid) = (cfg.neck_channels, cfg.depth_mid_channels);
    let per_camera = conv(neck, mid, 3, px)
        + conv(mid, mid, 3, px)
        + conv(mid, cfg.context_channels, 1, px)
        + 6 * conv(mid, mid, 3, px)
        + conv(mid, cfg.depth_bins, 1, px);
    per_camera * cfg.cameras as u64
}

/// Radar stream (CRN-SPEC §2) for all cameras: PFN at capacity, SECOND, SECONDFPN, both heads.
pub const fn radar(cfg: &ModelConfig) -> u64 {
    let (pf0, pf1) = (cfg.pfn_channels[0], cfg.pfn_channels[1]);
    let slots = (cfg.max_pillars * cfg.max_points_per_pillar) as u64;
    let pfn = slots * (8 * pf0 + 2 * pf0 * pf1) as u64;
    let sc = cfg.second_channels;
    let mut second = 0;
    let mut in_ch = cfg.pfn_channels[1];
    let mut k = 0;
    while k < 3 {
        let (h, w) = cfg.second_hw(k);
        second += conv(in_ch, sc[k], 3, h * w) + cfg.second_layers[k] as u64 * conv(sc[k], sc[k], 3, h * w);
        in_ch = sc[k];
        k += 1;
    }
    let f = cfg.radar_fpn_channels;
    let (h1, w1) = cfg.second_hw(1);
    let (h2, w2) = cfg.second_hw(2);
    let fpn = conv(sc[0], f, 2, h1 * w1) + conv(sc[1], f, 1, h1 * w1) + conv_transpose(sc[2], f, 2, h2 * w2);
    let cols = cfg.depth_bins * cfg.feat_w();
    let mid = cfg.radar_head_mid_channels;
    let heads = 2 * conv(cfg.radar_fpn_out(), mid, 3, cols)
        + conv(mid, cfg.context_channels, 1, cols)
        + conv(mid, 1, 1, cols);
    (pfn + second + fpn + heads) * cfg.cameras as u64
}

/// RVT (CRN-SPEC §3) for all cameras: depth-path outer product with the height collapse, radar
/// path, ViewAggregation.
pub const fn rvt(cfg: &ModelConfig) -> u64 {
    let (c, d, h, w) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let c2 = cfg.bev_channels();
    let cols = d * w;
    let depth_path = (c * d * h * w) as u64;
    let radar_path = (c * h * w + c * d * w) as u64;
    let agg = 3 * conv(c2, c2, 3, cols) + conv(c2, c, 3, cols);
    (depth_path + radar_path + agg) * cfg.cameras as u64
}

/// MFA (CRN-SPEC §5, sparse §12.1) for one frame, dense or sparse as `cfg` says.
///
/// Dense per layer: value projections of every cell (2·C·E per cell), and per query the offset
/// and logit projections, 4 bilinear taps per sample on E/heads channels, and the FFN. Sparse
/// per layer and query: 4 taps per sample on C channels (sample-then-project), the per-head
/// projection of each modality's sum (E·C per modality), offsets, logits and the FFN. Both: the
/// input projection of every query (2C·E).
pub const fn mfa(cfg: &ModelConfig) -> u64 {
    let (c, e) = (cfg.context_channels, cfg.mfa_embed);
    let samples = (cfg.mfa_heads * MFA_MODALITIES * cfg.mfa_points) as u64;
    let proj = (e * (cfg.mfa_offsets() + cfg.mfa_logits())) as u64;
    let ffn = (2 * e * cfg.mfa_ffn) as u64;
    let queries = cfg.mfa_queries() as u64;
    let input = queries * (2 * c * e) as u64;
    let layers = cfg.mfa_layers as u64;
    if cfg.mfa_sparse() {
        let taps = samples * 4 * c as u64;
        let project = (MFA_MODALITIES * e * c) as u64;
        input + layers * queries * (proj + taps + project + ffn)
    } else {
        let cells = cfg.bev_cells() as u64;
        let values = cells * (MFA_MODALITIES * c * e) as u64;
        let taps = samples * 4 * cfg.mfa_head_dim() as u64;
        input + layers * (values + queries * (proj + taps + ffn))
    }
}

/// MACs of stage `s` for one frame of `cfg` (0 for the stages without multiply-accumulates:
/// pooling and decode). Temporal fusion is its reduce_conv (a frame at a sequence start; a
/// later exact-mode frame also re-pools and runs MFA for its past keyframes).
pub const fn stage(cfg: &ModelConfig, s: Stage) -> u64 {
    match s {
        Stage::Image => crate::stages::image::macs(cfg),
        Stage::Camera => camera(cfg),
        Stage::Radar => radar(cfg),
        Stage::Rvt => rvt(cfg),
        Stage::Pool | Stage::Decode => 0,
        Stage::Mfa => mfa(cfg),
        Stage::Temporal => crate::stages::temporal::macs(cfg),
        Stage::Head => crate::stages::head::macs(cfg),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{with_top_k, CRN_R18, CRN_R18_RANGE_102};

    #[test]
    fn stage_counts_are_the_stage_functions() {
        for cfg in [&CRN_R18, &crate::config::TINY] {
            assert_eq!(stage(cfg, Stage::Image), crate::stages::image::macs(cfg));
            assert_eq!(stage(cfg, Stage::Camera), camera(cfg));
            assert_eq!(stage(cfg, Stage::Radar), radar(cfg));
            assert_eq!(stage(cfg, Stage::Rvt), rvt(cfg));
            assert_eq!(stage(cfg, Stage::Mfa), mfa(cfg));
            assert_eq!(stage(cfg, Stage::Temporal), crate::stages::temporal::macs(cfg));
            assert_eq!(stage(cfg, Stage::Head), crate::stages::head::macs(cfg));
            assert_eq!((stage(cfg, Stage::Pool), stage(cfg, Stage::Decode)), (0, 0));
        }
    }

    // Expected values written out from CRN-SPEC's layer lists with the CRN-R18 numbers.
    #[test]
    fn crn_r18_counts_follow_the_spec_layer_lists() {
        let px: u64 = 16 * 44;
        let camera_one: u64 = 9 * 256 * 256 * px * 8 + 256 * 80 * px + 256 * 70 * px;
        assert_eq!(camera(&CRN_R18), 6 * camera_one);

        let pfn: u64 = 1024 * 8 * (8 * 16 + 32 * 64);
        let s0: u64 = 9 * 64 * 64 * (140 * 88) * 3;
        let s1: u64 = 9 * 64 * 128 * 3080 + 3 * 9 * 128 * 128 * 3080;
        let s2: u64 = 9 * 128 * 256 * 770 + 3 * 9 * 256 * 256 * 770;
        let fpn: u64 = 4 * 64 * 64 * 3080 + 128 * 64 * 3080 + 256 * 64 * 4 * 770;
        let heads: u64 = 2 * 9 * 192 * 96 * 3080 + 96 * 80 * 3080 + 96 * 3080;
        assert_eq!(radar(&CRN_R18), 6 * (pfn + s0 + s1 + s2 + fpn + heads));

        let rvt_one: u64 =
            80 * 70 * 16 * 44 + 80 * 16 * 44 + 80 * 70 * 44 + 9 * 160 * 160 * 3080 * 3 + 9 * 160 * 80 * 3080;
        assert_eq!(rvt(&CRN_R18), 6 * rvt_one);

        let per_query_layer: u64 = 128 * (64 + 32) + 32 * 4 * 32 + 2 * 128 * 256;
        let dense = 16_384u64 * 160 * 128 + 6 * (16_384u64 * 2 * 80 * 128 + 16_384 * per_query_layer);
        assert_eq!(mfa(&CRN_R18), dense);
    }

    #[test]
    fn sparse_mfa_cost_depends_on_the_queries_not_the_map() {
        let near = mfa(&with_top_k(&CRN_R18, 4096));
        let far = mfa(&with_top_k(&CRN_R18_RANGE_102, 4096));
        assert_eq!(near, far);
        let per_query_layer: u64 = 128 * 96 + 32 * 4 * 80 + 2 * 128 * 80 + 2 * 128 * 256;
        assert_eq!(near, 4096 * 160 * 128 + 6 * 4096 * per_query_layer);
        assert!(mfa(&CRN_R18_RANGE_102) > 10 * far);
    }
}
