//! Temporal fusion in f64 (CRN-SPEC §6, §12.5; docs/temporal.md), independent of crn-core.
//!
//! Exact mode, as the reference computes it: for key frame i the stacked frames are
//! `j_k = max(i − stride·k, 0)`, k = 0..S. Every frame j's frustum geometry is recomputed from
//! sensor → key ego = global→ego_i · ego_j→global · sensor→ego (the key frame itself uses the
//! calibrated sensor→ego, §4), with the full validity mask V in the key ego frame; its
//! `[rvt.frustum | radar.context]` columns are pooled with that geometry, MFA runs on the
//! pooled map (dense, or sparse with the confidence of §12.1 from the recomputed V), and
//! `reduce_conv(concat[t, t−1, …])` = Conv3x3(S·E → E, no bias) + BN(1e-5) + ReLU gives
//! `temporal.bev`. Nothing is cached: every frame is pooled and aggregated again.
//!
//! Streaming mode: frame j's `mfa.out` is warped into ego frame i by bilinear sampling at the
//! current cells' centres (zeros outside; the rule of docs/temporal.md), concat, reduce_conv.

#![allow(clippy::needless_range_loop)] // plain index loops, as the spec writes them

use super::geometry::{bev_cell, frustum_constants, geometry, invert4, mul4, Geometry, Mat4};
use super::mfa::{confidence_map, mfa_dense, mfa_sparse, top_k, MfaDims};
use super::nn::{conv2d, relu};
use super::{pool, Weights, BN_EPS_HEAD};
use crate::tensor::TensorMap;
use crn_core::config::ModelConfig;
use crn_core::input::CameraCalib;

/// One frame's engine-independent inputs of the temporal stage (all cameras, camera-major).
#[derive(Clone, Debug)]
pub struct FrameFeatures {
    /// `rvt.frustum` (N, C, D, W).
    pub frustum: Vec<f64>,
    /// `radar.context` (N, C, D, W).
    pub radar_context: Vec<f64>,
    /// `camera.depth` (N, D, H, W) (sparse MFA's confidence).
    pub camera_depth: Vec<f64>,
    /// `radar.occupancy` (N, 1, D, W).
    pub radar_occupancy: Vec<f64>,
    /// Ego → global.
    pub ego_pose: Mat4,
    /// Per-camera capture poses (ego → global when each camera fired); `None`: every camera
    /// at `ego_pose`.
    pub camera_poses: Option<Vec<Mat4>>,
}

impl FrameFeatures {
    /// Capture pose of camera `n` (the ego pose when the frame has no per-camera poses).
    pub fn camera_pose(&self, n: usize) -> Mat4 {
        self.camera_poses.as_ref().and_then(|p| p.get(n).copied()).unwrap_or(self.ego_pose)
    }
}

/// The sequence frames stacked at key frame `i`: `[max(i − stride·k, 0)]`, k = 0..S.
pub fn stacked_frames(cfg: &ModelConfig, i: usize) -> Vec<usize> {
    (0..cfg.temporal.frames).map(|k| i.saturating_sub(cfg.temporal.keyframe_stride * k)).collect()
}

/// MFA dimensions of `cfg`.
pub fn mfa_dims(cfg: &ModelConfig) -> MfaDims {
    MfaDims {
        channels: cfg.context_channels,
        embed: cfg.mfa_embed,
        heads: cfg.mfa_heads,
        points: cfg.mfa_points,
        layers: cfg.mfa_layers,
        ffn: cfg.mfa_ffn,
        bev_x: cfg.bev_x,
        bev_y: cfg.bev_y,
    }
}

/// Geometry tables of a frame whose cameras sit at `sensor_to_key[n]` (camera → key ego).
pub fn geometry_with_extrinsics(
    cfg: &ModelConfig,
    calib: &[CameraCalib],
    sensor_to_key: &[Mat4],
) -> Result<Geometry, String> {
    let (us, vs, ds) = frustum_constants(cfg);
    let (n_cam, d_n, h_n, w_n) = (cfg.cameras, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let (z_min, z_max) = (cfg.z_min_m as f64, cfg.z_max_m as f64);
    let mut g = Geometry {
        cell: vec![-1; n_cam * d_n * w_n],
        v_mask: vec![false; n_cam * d_n * h_n * w_n],
        a_mask: vec![false; n_cam * h_n * w_n],
        count: vec![0; cfg.bev_cells()],
        points: vec![[0.0; 3]; n_cam * d_n * h_n * w_n],
    };
    for n in 0..n_cam {
        let c = &calib[n];
        let mut k4 = [[0.0; 4]; 4];
        for r in 0..3 {
            for q in 0..3 {
                k4[r][q] = c.intrinsics[r][q] as f64;
            }
        }
        k4[3][3] = 1.0;
        let mut ida = [[0.0; 4]; 4];
        for r in 0..4 {
            for q in 0..4 {
                ida[r][q] = c.ida[r][q] as f64;
            }
        }
        let k_inv = invert4(&k4).ok_or("intrinsics singular")?;
        let ida_inv = invert4(&ida).ok_or("ida singular")?;
        let combine = mul4(&sensor_to_key[n], &k_inv);
        for (d, &dk) in ds.iter().enumerate() {
            for (h, &vh) in vs.iter().enumerate() {
                for (w, &uw) in us.iter().enumerate() {
                    let mut raw = [0.0; 4];
                    for (r, o) in raw.iter_mut().enumerate() {
                        *o = ida_inv[r][0] * uw + ida_inv[r][1] * vh + ida_inv[r][2] * dk + ida_inv[r][3];
                    }
                    let p = [raw[0] * dk, raw[1] * dk, dk, 1.0];
                    let mut x = [0.0; 3];
                    for (r, o) in x.iter_mut().enumerate() {
                        *o = combine[r][0] * p[0]
                            + combine[r][1] * p[1]
                            + combine[r][2] * p[2]
                            + combine[r][3];
                    }
                    let i = ((n * d_n + d) * h_n + h) * w_n + w;
                    g.points[i] = x;
                    let valid = z_min < x[2] && x[2] < z_max;
                    g.v_mask[i] = valid;
                    if valid {
                        g.a_mask[(n * h_n + h) * w_n + w] = true;
                    }
                    if h == 0 {
                        if let Some(cell) = bev_cell(cfg, x[0], x[1]) {
                            g.cell[(n * d_n + d) * w_n + w] = cell as i64;
                            g.count[cell] += 1;
                        }
                    }
                }
            }
        }
    }
    Ok(g)
}

/// Frame `past`'s geometry in key frame `key`'s ego frame (the key frame itself: its own
/// calibrated geometry). Camera n of the past frame is placed by
/// `key_capture[n]⁻¹ · past_capture[n] · cam_to_ego` (the reference's sensor2keyego with each
/// camera's own ego poses; with one pose per frame, `key_pose⁻¹ · past_pose · cam_to_ego`).
pub fn geometry_in_key_ego(
    cfg: &ModelConfig,
    calib: &[CameraCalib],
    key: &FrameFeatures,
    past: &FrameFeatures,
    same_frame: bool,
) -> Result<Geometry, String> {
    if same_frame {
        return geometry(cfg, calib);
    }
    let mut mats = Vec::with_capacity(calib.len());
    for (n, c) in calib.iter().enumerate() {
        let global_to_key = invert4(&key.camera_pose(n)).ok_or("key pose singular")?;
        let past_to_key = mul4(&global_to_key, &past.camera_pose(n));
        let mut m = [[0.0; 4]; 4];
        for r in 0..4 {
            for q in 0..4 {
                m[r][q] = c.cam_to_ego[r][q] as f64;
            }
        }
        mats.push(mul4(&past_to_key, &m));
    }
    geometry_with_extrinsics(cfg, calib, &mats)
}

/// Pooling + MFA of one frame on `geom` (dense, or sparse on the top-k cells of §12.1).
pub fn frame_mfa(
    cfg: &ModelConfig,
    w: &TensorMap,
    geom: &Geometry,
    f: &FrameFeatures,
) -> Result<Vec<f64>, String> {
    let bev = pool(cfg, geom, &f.frustum, &f.radar_context);
    let d = mfa_dims(cfg);
    if cfg.mfa_sparse() {
        let conf = confidence_map(cfg, geom, &f.camera_depth, &f.radar_occupancy)?;
        let cells = top_k(&conf, cfg.mfa_queries());
        mfa_sparse(&d, w, &bev, &cells)
    } else {
        mfa_dense(&d, w, &bev)
    }
}

/// `reduce_conv`: Conv3x3(S·E → E, pad 1, no bias) + BN(eps 1e-5, unfolded) + ReLU on the
/// stack (S·E, Y, X).
pub fn reduce_conv(cfg: &ModelConfig, w: &TensorMap, stack: &[f64]) -> Result<Vec<f64>, String> {
    let e = cfg.mfa_embed;
    let s = cfg.temporal.frames;
    let ws = Weights(w);
    let weight = ws.get("model.fuser.reduce_conv.0.weight", &[e, s * e, 3, 3])?;
    let bn = ws.bn("model.fuser.reduce_conv.1", e, BN_EPS_HEAD)?;
    let (mut out, _, _) = conv2d(stack, s * e, cfg.bev_y, cfg.bev_x, &weight, None, e, 3, 1, 1, false);
    bn.apply(&mut out, cfg.bev_cells());
    relu(&mut out);
    Ok(out)
}

/// Exact mode at key frame `i` of `frames` (frame index = sequence index).
pub fn temporal_exact(
    cfg: &ModelConfig,
    w: &TensorMap,
    calib: &[CameraCalib],
    frames: &[FrameFeatures],
    i: usize,
) -> Result<Vec<f64>, String> {
    temporal_exact_with(cfg, w, calib, frames, i, false)
}

/// [`temporal_exact`], with every frame's geometry under the reference's fp16 rounding
/// ([`super::geometry::fp16_reference_rule`]) when `fp16` is set.
pub fn temporal_exact_with(
    cfg: &ModelConfig,
    w: &TensorMap,
    calib: &[CameraCalib],
    frames: &[FrameFeatures],
    i: usize,
    fp16: bool,
) -> Result<Vec<f64>, String> {
    let key = frames.get(i).ok_or("key frame out of range")?;
    let mut stack = Vec::new();
    for j in stacked_frames(cfg, i) {
        let past = &frames[j];
        let mut geom = geometry_in_key_ego(cfg, calib, key, past, j == i)?;
        if fp16 {
            geom = super::geometry::fp16_reference_rule(cfg, &geom);
        }
        stack.extend(frame_mfa(cfg, w, &geom, past)?);
    }
    reduce_conv(cfg, w, &stack)
}

/// Streaming warp of one (E, Y, X) map from ego frame `past` into ego frame `now`: the value
/// at current cell (iy, ix) is the bilinear sample of the past map at the cell centre
/// expressed in the past ego frame, in continuous cell coordinates with cell centres at
/// integers, zero-padded.
pub fn warp(cfg: &ModelConfig, map: &[f64], now_pose: &Mat4, past_pose: &Mat4) -> Result<Vec<f64>, String> {
    let now_to_past = mul4(&invert4(past_pose).ok_or("past pose singular")?, now_pose);
    let (nx, ny, cells) = (cfg.bev_x, cfg.bev_y, cfg.bev_cells());
    let (min, cell) = (cfg.bev_min_m as f64, cfg.bev_cell_m as f64);
    let channels = map.len() / cells;
    let mut out = vec![0.0; map.len()];
    for iy in 0..ny {
        for ix in 0..nx {
            let x = min + (ix as f64 + 0.5) * cell;
            let y = min + (iy as f64 + 0.5) * cell;
            let m = &now_to_past;
            let qx = m[0][0] * x + m[0][1] * y + m[0][3];
            let qy = m[1][0] * x + m[1][1] * y + m[1][3];
            let fx = (qx - min) / cell - 0.5;
            let fy = (qy - min) / cell - 0.5;
            let (x0, y0) = (fx.floor(), fy.floor());
            let (lx, ly) = (fx - x0, fy - y0);
            for (cy, cx, wt) in [
                (y0, x0, (1.0 - ly) * (1.0 - lx)),
                (y0, x0 + 1.0, (1.0 - ly) * lx),
                (y0 + 1.0, x0, ly * (1.0 - lx)),
                (y0 + 1.0, x0 + 1.0, ly * lx),
            ] {
                if cx < 0.0 || cy < 0.0 || cx >= nx as f64 || cy >= ny as f64 {
                    continue;
                }
                let src = cy as usize * nx + cx as usize;
                for c in 0..channels {
                    out[c * cells + iy * nx + ix] += wt * map[c * cells + src];
                }
            }
        }
    }
    Ok(out)
}

/// Streaming mode at key frame `i`: `mfa_outs[j]` is frame j's own `mfa.out` (E, Y, X).
pub fn temporal_streaming(
    cfg: &ModelConfig,
    w: &TensorMap,
    mfa_outs: &[Vec<f64>],
    poses: &[Mat4],
    i: usize,
) -> Result<Vec<f64>, String> {
    let mut stack = Vec::new();
    for j in stacked_frames(cfg, i) {
        if j == i {
            stack.extend_from_slice(&mfa_outs[i]);
        } else {
            stack.extend(warp(cfg, &mfa_outs[j], &poses[i], &poses[j])?);
        }
    }
    reduce_conv(cfg, w, &stack)
}
