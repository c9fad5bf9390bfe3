//! Radar stream (CRN-SPEC §2, §13; front-half rules "Radar points → perspective view",
//! "Voxelization", "PillarFeatureNet and scatter", "Radar backbone and heads").
//!
//! Projection: offline part in f64, online ida part in f32 step by step (that is the spec).
//! Voxelization and the PFN point features are f32 as the rules state; the PFN layers, SECOND,
//! the FPN and the heads run in f64.

use std::collections::HashMap;

use super::geometry::{apply4, calib_f64, invert4, mul4, Mat4};
use super::nn::{conv2d, conv_transpose2d, relu, sigmoid};
use super::{check_len, Bn, Weights, BN_EPS_HEAD, BN_EPS_NECK};
use crate::tensor::TensorMap;
use crn_core::config::ModelConfig;
use crn_core::input::{radar_field as rf, CameraCalib, RadarPoint};

const PREFIX: &str = "model.backbone_pts";

/// Where radar points went. `nonfinite` and `sweep` are per frame; the rest per camera.
#[derive(Default, Clone, Debug, PartialEq, Eq)]
pub struct RadarCounts {
    /// Points with a non-finite field (dropped before any camera).
    pub nonfinite: u32,
    /// Points whose sweep index is not an integer in `[0, radar_sweeps)`.
    pub sweep: u32,
    /// depth ≤ 0.1 m.
    pub behind: Vec<u32>,
    /// depth ≥ 100 m (offline) or ≥ depth_max (online).
    pub beyond: Vec<u32>,
    /// Outside the raw image (offline) or the network input (online, int16 truncation).
    pub outside_image: Vec<u32>,
    /// Beyond `radar_points_per_camera` after sweep grouping.
    pub truncated: Vec<u32>,
    /// Outside the pillar grid.
    pub voxel_range: Vec<u32>,
    /// Pillar already held `max_points_per_pillar` points.
    pub pillar_full: Vec<u32>,
    /// Would have opened pillar number `max_pillars` or later.
    pub pillar_overflow: Vec<u32>,
    /// 1 when the camera got the dummy point.
    pub dummy: Vec<u32>,
    /// Real points kept after truncation (the dummy point is not counted).
    pub kept: Vec<u32>,
    /// Pillars created (including the dummy point's).
    pub pillars: Vec<u32>,
}

/// Radar stream outputs of all cameras.
#[derive(Clone, Debug, PartialEq)]
pub struct RadarOut {
    /// Per camera, the kept points `(u', depth, f2, rcs_n, spd_n)` in voxelization order
    /// (sweep-grouped, truncated), including the dummy point.
    pub pv: Vec<Vec<[f64; 5]>>,
    /// N·pfn1·rows·cols pillar canvas after scatter.
    pub canvas: Vec<f64>,
    /// N·C·D·W radar context C_R.
    pub context: Vec<f64>,
    /// N·D·W radar occupancy O_R (after sigmoid).
    pub occupancy: Vec<f64>,
    /// Point accounting.
    pub counts: RadarCounts,
}

/// One pillar: grid position and its points `(u', depth, f2, rcs_n, spd_n)` in arrival order.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Pillar {
    pub ix: usize,
    pub iy: usize,
    pub iz: usize,
    pub points: Vec<[f32; 5]>,
}

/// Per-camera voxelization counters.
#[derive(Default)]
struct VoxelCounts {
    voxel_range: u32,
    pillar_full: u32,
    pillar_overflow: u32,
}

/// Hard, first-come voxelization in f32: pillars numbered by their first point.
fn voxelize(cfg: &ModelConfig, points: &[[f32; 5]], counts: &mut VoxelCounts) -> Vec<Pillar> {
    let (pw, pd) = (cfg.pillar_width_px as f32, cfg.pillar_depth_m);
    let (rows, cols) = (cfg.radar_rows() as f32, cfg.radar_cols() as f32);
    let mut pillars: Vec<Pillar> = Vec::new();
    let mut index: HashMap<(usize, usize, usize), usize> = HashMap::new();
    for p in points {
        let ix = (p[0] / pw).floor();
        let iy = ((p[1] - cfg.depth_min_m) / pd).floor();
        let iz = (p[2] / 2.0).floor();
        if !((0.0..cols).contains(&ix) && (0.0..rows).contains(&iy) && (0.0..1.0).contains(&iz)) {
            counts.voxel_range += 1;
            continue;
        }
        let key = (iz as usize, iy as usize, ix as usize);
        match index.get(&key) {
            Some(&i) => {
                if pillars[i].points.len() >= cfg.max_points_per_pillar {
                    counts.pillar_full += 1;
                } else {
                    pillars[i].points.push(*p);
                }
            }
            None => {
                if pillars.len() >= cfg.max_pillars {
                    counts.pillar_overflow += 1;
                } else {
                    index.insert(key, pillars.len());
                    pillars.push(Pillar { ix: key.2, iy: key.1, iz: key.0, points: vec![*p] });
                }
            }
        }
    }
    pillars
}

/// Legacy PointPillars features of a pillar's real points, f32:
/// `[du, dd, dz, rcs_n, spd_n, du, dd, dz]` with offsets from the pillar centre.
pub(crate) fn point_features(cfg: &ModelConfig, pillar: &Pillar) -> Vec<[f32; 8]> {
    let pw = cfg.pillar_width_px as f32;
    let pd = cfg.pillar_depth_m;
    let u_centre = pillar.ix as f32 * pw + pw / 2.0;
    let d_centre = pillar.iy as f32 * pd + (cfg.depth_min_m + pd / 2.0);
    let z_centre = pillar.iz as f32 * 2.0 + 1.0;
    pillar
        .points
        .iter()
        .map(|p| {
            let (du, dd, dz) = (p[0] - u_centre, p[1] - d_centre, p[2] - z_centre);
            [du, dd, dz, p[3], p[4], du, dd, dz]
        })
        .collect()
}

struct Pfn {
    w1: Vec<f64>,
    bn1: Bn,
    w2: Vec<f64>,
    bn2: Bn,
}

impl Pfn {
    fn load(cfg: &ModelConfig, w: &Weights) -> Result<Self, String> {
        let [p0, p1] = cfg.pfn_channels;
        let p = format!("{PREFIX}.pts_voxel_encoder.pfn_layers");
        Ok(Pfn {
            w1: w.get(&format!("{p}.0.linear.weight"), &[p0, 8])?,
            bn1: w.bn(&format!("{p}.0.norm"), p0, BN_EPS_NECK)?,
            w2: w.get(&format!("{p}.1.linear.weight"), &[p1, 2 * p0])?,
            bn2: w.bn(&format!("{p}.1.norm"), p1, BN_EPS_NECK)?,
        })
    }

    /// Linear (no bias) + BN + ReLU of one slot.
    fn layer(weight: &[f64], bn: &Bn, input: &[f64]) -> Vec<f64> {
        let mut y = super::nn::linear(input, weight, None, bn.gamma.len());
        bn.apply(&mut y, 1);
        relu(&mut y);
        y
    }

    /// Pillar feature: all `max_points_per_pillar` slots (empty ones zero) go through both
    /// layers and both maxes.
    fn run(&self, cfg: &ModelConfig, pillar: &Pillar) -> Vec<f64> {
        let [p0, p1] = cfg.pfn_channels;
        let feats = point_features(cfg, pillar);
        let slots: Vec<Vec<f64>> = (0..cfg.max_points_per_pillar)
            .map(|j| {
                let f: Vec<f64> = match feats.get(j) {
                    Some(f) => f.iter().map(|&v| v as f64).collect(),
                    None => vec![0.0; 8],
                };
                Self::layer(&self.w1, &self.bn1, &f)
            })
            .collect();
        let mut m = vec![f64::NEG_INFINITY; p0];
        for x in &slots {
            for (mv, xv) in m.iter_mut().zip(x) {
                *mv = mv.max(*xv);
            }
        }
        let mut out = vec![f64::NEG_INFINITY; p1];
        for x in &slots {
            let cat: Vec<f64> = x.iter().chain(&m).copied().collect();
            let y = Self::layer(&self.w2, &self.bn2, &cat);
            for (ov, yv) in out.iter_mut().zip(&y) {
                *ov = ov.max(*yv);
            }
        }
        out
    }
}

/// Projects, filters, voxelizes and encodes the radar points of every camera, then runs the
/// radar backbone ([`radar_from_canvas`]).
pub fn radar(
    cfg: &ModelConfig,
    w: &TensorMap,
    points: &[RadarPoint],
    calib: &[CameraCalib],
) -> Result<RadarOut, String> {
    radar_with_capture(cfg, w, points, calib, None)
}

/// [`radar`] for cameras that fired at their own instants (CRN-SPEC §2: each point goes to
/// global and from there into the camera's ego pose): `capture = Some((frame_pose, poses))`
/// with the ego pose of the frame the points are in and each camera's capture pose (ego →
/// global); camera n then sees a point `X` at `cam_to_ego⁻¹ · poses[n]⁻¹ · frame_pose · X`.
pub fn radar_with_capture(
    cfg: &ModelConfig,
    w: &TensorMap,
    points: &[RadarPoint],
    calib: &[CameraCalib],
    capture: Option<(&Mat4, &[Mat4])>,
) -> Result<RadarOut, String> {
    let mut mats = calib_f64(cfg, calib)?;
    if let Some((frame_pose, poses)) = capture {
        if poses.len() != mats.len() {
            return Err(format!("{} capture poses for {} cameras", poses.len(), mats.len()));
        }
        for (m, p) in mats.iter_mut().zip(poses) {
            let global_to_capture = invert4(p).ok_or("capture pose singular")?;
            m.ego_to_cam = mul4(&m.ego_to_cam, &mul4(&global_to_capture, frame_pose));
        }
    }
    let n_cam = cfg.cameras;
    let pfn = Pfn::load(cfg, &Weights(w))?;
    let p1 = cfg.pfn_channels[1];
    let (rows, cols) = (cfg.radar_rows(), cfg.radar_cols());
    let zeros = vec![0; n_cam];
    let mut counts = RadarCounts {
        behind: zeros.clone(),
        beyond: zeros.clone(),
        outside_image: zeros.clone(),
        truncated: zeros.clone(),
        voxel_range: zeros.clone(),
        pillar_full: zeros.clone(),
        pillar_overflow: zeros.clone(),
        dummy: zeros.clone(),
        kept: zeros.clone(),
        pillars: zeros,
        ..RadarCounts::default()
    };

    let mut frame_points: Vec<&RadarPoint> = Vec::with_capacity(points.len());
    for p in points {
        // Rule 1: a non-finite field, or a derived feature that is not finite in f32
        // (a huge velocity whose square overflows), drops the point.
        let rcs_n = (p[rf::RCS] - cfg.rcs_mean) / cfg.rcs_std;
        let speed = (p[rf::VX] * p[rf::VX] + p[rf::VY] * p[rf::VY]).sqrt();
        let spd_n = (speed - cfg.speed_mean) / cfg.speed_std;
        if !p.iter().all(|v| v.is_finite()) || !rcs_n.is_finite() || !spd_n.is_finite() {
            counts.nonfinite += 1;
            continue;
        }
        let s = p[rf::SWEEP];
        if !(s >= 0.0 && s < cfg.radar_sweeps as f32 && s.fract() == 0.0) {
            counts.sweep += 1;
            continue;
        }
        frame_points.push(p);
    }

    let (raw_w, raw_h) = (cfg.raw_image_w as f64, cfg.raw_image_h as f64);
    let (img_w, img_h) = (cfg.image_w as f32, cfg.image_h as f32);
    let mut pv_all = Vec::with_capacity(n_cam);
    let mut canvas = vec![0.0; n_cam * p1 * rows * cols];
    for (n, m) in mats.iter().enumerate() {
        let ida = &calib[n].ida;
        let mut cam: Vec<(usize, [f32; 5])> = Vec::new();
        for p in &frame_points {
            // Offline script: numpy float64.
            let pc = apply4(&m.ego_to_cam, [p[rf::X] as f64, p[rf::Y] as f64, p[rf::Z] as f64, 1.0]);
            let depth = pc[2];
            if depth <= 0.1 {
                counts.behind[n] += 1;
                continue;
            }
            if depth >= 100.0 {
                counts.beyond[n] += 1;
                continue;
            }
            let k = &m.k4;
            let u = (k[0][0] * pc[0] + k[0][1] * pc[1] + k[0][2] * pc[2]) / depth;
            let v = (k[1][0] * pc[0] + k[1][1] * pc[1] + k[1][2] * pc[2]) / depth;
            if !(1.0 < u && u < raw_w - 1.0 && 1.0 < v && v < raw_h - 1.0) {
                counts.outside_image[n] += 1;
                continue;
            }
            // The offline file stores f32; the online transform is f32 step by step.
            let (u, v, depth) = (u as f32, v as f32, depth as f32);
            if depth >= cfg.depth_max_m() {
                counts.beyond[n] += 1;
                continue;
            }
            let u_img = (u * ida[0][0] + v * ida[0][1]) + ida[0][3];
            let v_img = (u * ida[1][0] + v * ida[1][1]) + ida[1][3];
            // int16 truncation toward zero: (−1, 0) passes.
            let (ut, vt) = (u_img.trunc(), v_img.trunc());
            if !((0.0..img_w).contains(&ut) && (0.0..img_h).contains(&vt)) {
                counts.outside_image[n] += 1;
                continue;
            }
            let rcs_n = (p[rf::RCS] - cfg.rcs_mean) / cfg.rcs_std;
            let speed = (p[rf::VX] * p[rf::VX] + p[rf::VY] * p[rf::VY]).sqrt();
            let spd_n = (speed - cfg.speed_mean) / cfg.speed_std;
            cam.push((p[rf::SWEEP] as usize, [u_img, depth, 1.0, rcs_n, spd_n]));
        }
        // Sweep-grouped, input order within a sweep (stable sort).
        cam.sort_by_key(|&(s, _)| s);
        let cap = cfg.radar_points_per_camera;
        if cam.len() > cap {
            counts.truncated[n] = (cam.len() - cap) as u32;
            cam.truncate(cap);
        }
        counts.kept[n] = cam.len() as u32;
        let mut pv: Vec<[f32; 5]> = cam.into_iter().map(|(_, p)| p).collect();
        if pv.is_empty() {
            counts.dummy[n] = 1;
            pv.push([0.1, cfg.radar_dummy_depth_m(), 0.1, 0.0, 0.0]);
        }
        let mut vc = VoxelCounts::default();
        let pillars = voxelize(cfg, &pv, &mut vc);
        counts.voxel_range[n] = vc.voxel_range;
        counts.pillar_full[n] = vc.pillar_full;
        counts.pillar_overflow[n] = vc.pillar_overflow;
        counts.pillars[n] = pillars.len() as u32;
        for pillar in &pillars {
            let f = pfn.run(cfg, pillar);
            for (c, v) in f.into_iter().enumerate() {
                canvas[((n * p1 + c) * rows + pillar.iy) * cols + pillar.ix] = v;
            }
        }
        pv_all.push(pv.iter().map(|p| p.map(|v| v as f64)).collect());
    }
    let (context, occupancy) = radar_from_canvas(cfg, w, &canvas)?;
    Ok(RadarOut { pv: pv_all, canvas, context, occupancy, counts })
}

/// A 3×3 or k×k convolution layer with its BN.
struct ConvBn {
    weight: Vec<f64>,
    bias: Option<Vec<f64>>,
    bn: Bn,
    c_in: usize,
    c_out: usize,
}

impl ConvBn {
    #[allow(clippy::too_many_arguments)]
    fn load(
        w: &Weights,
        conv: &str,
        bn: &str,
        shape: [usize; 4],
        bias: bool,
        transposed: bool,
        eps: f64,
    ) -> Result<Self, String> {
        let weight = w.get(&format!("{conv}.weight"), &shape)?;
        let (c_in, c_out) = if transposed { (shape[0], shape[1]) } else { (shape[1], shape[0]) };
        let bias = if bias { Some(w.get(&format!("{conv}.bias"), &[c_out])?) } else { None };
        Ok(ConvBn { weight, bias, bn: w.bn(bn, c_out, eps)?, c_in, c_out })
    }

    /// Conv (k, stride, pad, reflect) + BN + ReLU.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &self,
        x: &[f64],
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
        reflect: bool,
    ) -> Result<(Vec<f64>, usize, usize), String> {
        if reflect && (h <= pad || w <= pad) {
            return Err(format!("reflect padding on a {h}×{w} map"));
        }
        if h + 2 * pad < k || w + 2 * pad < k {
            return Err(format!("{k}×{k} convolution on a {h}×{w} map"));
        }
        let (mut y, oh, ow) = conv2d(
            x,
            self.c_in,
            h,
            w,
            &self.weight,
            self.bias.as_deref(),
            self.c_out,
            k,
            stride,
            pad,
            reflect,
        );
        self.bn.apply(&mut y, oh * ow);
        relu(&mut y);
        Ok((y, oh, ow))
    }
}

/// Crops a (c, h, w) map to its first `oh` rows and `ow` columns.
fn crop(x: &[f64], c: usize, h: usize, w: usize, oh: usize, ow: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(c * oh * ow);
    for ch in 0..c {
        for y in 0..oh {
            out.extend_from_slice(&x[(ch * h + y) * w..(ch * h + y) * w + ow]);
        }
    }
    out
}

/// Radar backbone from the pillar canvas (N·pfn1·rows·cols): SECOND (3×3, bias, reflect,
/// BN 1e-3, ReLU; strides 1, 2, 2), SECONDFPN (conv k2 s2 | conv k1 | transposed conv k2 s2,
/// BN 1e-3, ReLU; the transposed branch is cropped to D×W when D or W is odd), and the heads
/// (3×3 reflect + BN 1e-5 + ReLU + 1×1). Returns (context N·C·D·W, occupancy N·D·W after
/// sigmoid).
pub fn radar_from_canvas(
    cfg: &ModelConfig,
    w: &TensorMap,
    canvas: &[f64],
) -> Result<(Vec<f64>, Vec<f64>), String> {
    let wt = Weights(w);
    let n_cam = cfg.cameras;
    let p1 = cfg.pfn_channels[1];
    let (rows, cols) = (cfg.radar_rows(), cfg.radar_cols());
    check_len("radar canvas", canvas.len(), n_cam * p1 * rows * cols)?;
    let (d_n, w_n, c_ctx) = (cfg.depth_bins, cfg.feat_w(), cfg.context_channels);

    let mut stages: Vec<Vec<(ConvBn, usize)>> = Vec::new();
    let mut cin = p1;
    for s in 0..3 {
        let cs = cfg.second_channels[s];
        let mut layers = Vec::new();
        for k in 0..=cfg.second_layers[s] {
            let conv = format!("{PREFIX}.pts_backbone.blocks.{s}.{}", 3 * k);
            let bn = format!("{PREFIX}.pts_backbone.blocks.{s}.{}", 3 * k + 1);
            let stride = if k == 0 && s > 0 { 2 } else { 1 };
            layers.push((ConvBn::load(&wt, &conv, &bn, [cs, cin, 3, 3], true, false, BN_EPS_NECK)?, stride));
            cin = cs;
        }
        stages.push(layers);
    }
    let f = cfg.radar_fpn_channels;
    let sc = cfg.second_channels;
    let deb = |b: usize, shape: [usize; 4], transposed: bool| {
        let p = format!("{PREFIX}.pts_neck.deblocks.{b}");
        ConvBn::load(&wt, &format!("{p}.0"), &format!("{p}.1"), shape, false, transposed, BN_EPS_NECK)
    };
    let deblock0 = deb(0, [f, sc[0], 2, 2], false)?;
    let deblock1 = deb(1, [f, sc[1], 1, 1], false)?;
    let deblock2 = deb(2, [sc[2], f, 2, 2], true)?;
    let hm = cfg.radar_head_mid_channels;
    let head = |name: &str, out: usize| -> Result<(ConvBn, Vec<f64>, Vec<f64>), String> {
        let p = format!("{PREFIX}.{name}");
        let trunk = ConvBn::load(
            &wt,
            &format!("{p}.0"),
            &format!("{p}.1"),
            [hm, 3 * f, 3, 3],
            true,
            false,
            BN_EPS_HEAD,
        )?;
        let w3 = wt.get(&format!("{p}.3.weight"), &[out, hm, 1, 1])?;
        let b3 = wt.get(&format!("{p}.3.bias"), &[out])?;
        Ok((trunk, w3, b3))
    };
    let (ctx_trunk, ctx_w, ctx_b) = head("pred_context", c_ctx)?;
    let (occ_trunk, occ_w, occ_b) = head("pred_occupancy", 1)?;

    let plane = d_n * w_n;
    let mut context = Vec::with_capacity(n_cam * c_ctx * plane);
    let mut occupancy = Vec::with_capacity(n_cam * plane);
    for n in 0..n_cam {
        let mut x = canvas[n * p1 * rows * cols..(n + 1) * p1 * rows * cols].to_vec();
        let (mut h, mut wd) = (rows, cols);
        let mut outs = Vec::new();
        for layers in &stages {
            for (layer, stride) in layers {
                let (y, oh, ow) = layer.conv(&x, h, wd, 3, *stride, 1, true)?;
                x = y;
                (h, wd) = (oh, ow);
            }
            outs.push((x.clone(), h, wd));
        }
        let (b0, h0, w0) = deblock0.conv(&outs[0].0, outs[0].1, outs[0].2, 2, 2, 0, false)?;
        let (b1, h1, w1) = deblock1.conv(&outs[1].0, outs[1].1, outs[1].2, 1, 1, 0, false)?;
        if (h0, w0) != (d_n, w_n) || (h1, w1) != (d_n, w_n) {
            return Err(format!("radar FPN: branch sizes {h0}×{w0}, {h1}×{w1}, expected {d_n}×{w_n}"));
        }
        let (s2, h2, w2) = &outs[2];
        let (mut b2, oh2, ow2) =
            conv_transpose2d(s2, deblock2.c_in, *h2, *w2, &deblock2.weight, None, f, 2, 2);
        if oh2 < d_n || ow2 < w_n || oh2 - d_n > 1 || ow2 - w_n > 1 {
            return Err(format!("radar FPN: transposed branch {oh2}×{ow2}, expected {d_n}×{w_n}"));
        }
        if (oh2, ow2) != (d_n, w_n) {
            b2 = crop(&b2, f, oh2, ow2, d_n, w_n);
        }
        deblock2.bn.apply(&mut b2, plane);
        relu(&mut b2);
        let fpn: Vec<f64> = b0.into_iter().chain(b1).chain(b2).collect();

        let (t, _, _) = ctx_trunk.conv(&fpn, d_n, w_n, 3, 1, 1, true)?;
        context.extend(conv2d(&t, hm, d_n, w_n, &ctx_w, Some(&ctx_b), c_ctx, 1, 1, 0, false).0);
        let (t, _, _) = occ_trunk.conv(&fpn, d_n, w_n, 3, 1, 1, true)?;
        let mut o = conv2d(&t, hm, d_n, w_n, &occ_w, Some(&occ_b), 1, 1, 1, 0, false).0;
        sigmoid(&mut o);
        occupancy.extend(o);
    }
    Ok((context, occupancy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::test_weights::{front_half, set};
    use crn_core::config::TINY;

    /// K = [[800, 0, 800], [0, 800, 450], [0, 0, 1]] (raw 1600×900); ida u' = 0.125u + u0,
    /// v' = 0.125v − 48; cam_to_ego: camera z → ego x, camera x → ego −y, camera y → ego −z,
    /// translation (1.5, 0, 1.6). So the ego point of camera point (px, py, pz) is
    /// (pz + 1.5, −px, −py + 1.6), and u = 800 + 800·px/pz, v = 450 + 800·py/pz.
    fn rig(u0: f32) -> CameraCalib {
        CameraCalib {
            intrinsics: [[800.0, 0.0, 800.0], [0.0, 800.0, 450.0], [0.0, 0.0, 1.0]],
            cam_to_ego: [
                [0.0, 0.0, 1.0, 1.5],
                [-1.0, 0.0, 0.0, 0.0],
                [0.0, -1.0, 0.0, 1.6],
                [0.0, 0.0, 0.0, 1.0],
            ],
            ida: [
                [0.125, 0.0, 0.0, u0],
                [0.0, 0.125, 0.0, -48.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        }
    }

    /// Radar point from camera coordinates of [`rig`].
    fn at(px: f32, py: f32, pz: f32, rcs: f32, sweep: f32) -> RadarPoint {
        [pz + 1.5, -px, 1.6 - py, rcs, 3.0, 4.0, sweep]
    }

    /// Radar point at pixel (u, v) of the raw image and depth d (camera frame of [`rig`]).
    fn at_pixel(u: f32, v: f32, d: f32, rcs: f32, sweep: f32) -> RadarPoint {
        at((u - 800.0) * d / 800.0, (v - 450.0) * d / 800.0, d, rcs, sweep)
    }

    fn cfg1() -> ModelConfig {
        ModelConfig { cameras: 1, ..TINY }
    }

    #[test]
    fn projection_and_filters_by_hand() {
        let c = cfg1();
        let w = front_half(&c, 1);
        let rcs = 4.783f32 + 7.576; // rcs_n = 1
        let pts = [
            // Camera point (1.3125, 0, 10.5): u = 800 + 800·0.125 = 900, v = 450; u' = 112.5,
            // v' = 56.25 − 48 = 8.25, depth 10.5. Speed |(3, 4)| = 5.
            at(1.3125, 0.0, 10.5, rcs, 0.0),
            at(0.0, 0.0, 0.05, 0.0, 0.0),            // depth 0.05 ≤ 0.1 → behind
            at(0.0, 0.0, -6.5, 0.0, 0.0),            // behind the camera
            at(0.0, 0.0, 150.0, 0.0, 0.0),           // ≥ 100 m → beyond (offline)
            at(0.0, 0.0, 20.0, 0.0, 0.0),            // ≥ depth_max 13.2 → beyond (online)
            at(0.0, 0.0, c.depth_max_m(), 0.0, 0.0), // exactly depth_max → beyond
            at(10.0, 0.0, 10.0, 0.0, 0.0),           // u = 1600 ≥ 1599 → outside (offline)
            at(8.0, 0.0, 10.0, 0.0, 0.0),            // u = 1440 → u' = 180 ≥ 176 → outside (online)
            at(0.0, 4.0, 10.0, 0.0, 0.0),            // v = 770 → v' = 48.25 kept
            // v = 380 → v' = 47.5 − 48 = −0.5: int16 truncation gives 0, kept (v' is not used
            // by the voxelizer: the third feature is the constant 1).
            at(0.0, -0.875, 10.0, 0.0, 0.0),
            [f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            at(0.0, 0.0, 10.0, 0.0, 6.0),  // sweep 6 ∉ [0, 6)
            at(0.0, 0.0, 10.0, 0.0, 1.5),  // non-integral sweep
            at(0.0, 0.0, 10.0, 0.0, -1.0), // negative sweep
        ];
        let out = radar(&c, &w, &pts, &[rig(0.0)]).unwrap();
        let k = &out.counts;
        assert_eq!((k.nonfinite, k.sweep), (1, 3));
        assert_eq!((k.behind[0], k.beyond[0], k.outside_image[0]), (2, 3, 2));
        assert_eq!((k.kept[0], k.truncated[0], k.dummy[0]), (3, 0, 0));
        assert_eq!((k.voxel_range[0], k.pillar_full[0], k.pillar_overflow[0]), (0, 0, 0));
        // Pillars: (u' 112.5 → ix 14, d 10.5 → iy floor(8.5/0.4) = 21); the two u' = 100
        // points share ix 12, iy 20.
        assert_eq!(k.pillars[0], 2);
        let p = out.pv[0][0];
        assert_eq!((p[0], p[1], p[2]), (112.5, 10.5, 1.0));
        assert!((p[3] - 1.0).abs() < 1e-6, "rcs_n {}", p[3]);
        // spd_n = (5 − 0.677)/1.976 = 2.187753.
        assert!((p[4] - 2.187753).abs() < 1e-6, "spd_n {}", p[4]);
        assert_eq!(out.pv[0][1][0], 100.0);
        assert_eq!(out.pv[0].len(), 3);
        let (rows, cols, p1) = (c.radar_rows(), c.radar_cols(), c.pfn_channels[1]);
        let nonzero: Vec<usize> =
            (0..rows * cols).filter(|&i| (0..p1).any(|ch| out.canvas[ch * rows * cols + i] != 0.0)).collect();
        assert!(nonzero.iter().all(|&i| i == 21 * cols + 14 || i == 20 * cols + 12), "{nonzero:?}");
        assert_eq!(out.context.len(), c.context_channels * c.frustum_columns());
        assert_eq!(out.occupancy.len(), c.frustum_columns());
        assert!(out.occupancy.iter().all(|&o| o > 0.0 && o < 1.0));
    }

    #[test]
    fn negative_u_passes_the_image_test_then_leaves_the_grid() {
        // ida u' = 0.125u − 1: u = 4 → u' = −0.5, trunc → 0 passes, floor(−0.5/8) = −1 → voxel_range.
        let c = cfg1();
        let w = front_half(&c, 1);
        let out = radar(&c, &w, &[at_pixel(4.0, 500.0, 10.0, 0.0, 0.0)], &[rig(-1.0)]).unwrap();
        let k = &out.counts;
        assert_eq!(
            (k.outside_image[0], k.kept[0], k.voxel_range[0], k.pillars[0], k.dummy[0]),
            (0, 1, 1, 0, 0)
        );
        assert!(out.pv[0][0][0] < 0.0 && out.pv[0][0][0] > -1.0);
        assert!(out.canvas.iter().all(|&v| v == 0.0));
        // u = 12 → u' = 0.5 with the same rig: kept in pillar 0; u = 0.5 fails offline (u > 1).
        let out = radar(
            &c,
            &w,
            &[at_pixel(12.0, 500.0, 10.0, 0.0, 0.0), at_pixel(0.5, 500.0, 10.0, 0.0, 0.0)],
            &[rig(-1.0)],
        )
        .unwrap();
        assert_eq!(
            (out.counts.voxel_range[0], out.counts.pillars[0], out.counts.outside_image[0]),
            (0, 1, 1)
        );
    }

    #[test]
    fn sweep_grouping_and_truncation() {
        let c = ModelConfig { radar_points_per_camera: 3, ..cfg1() };
        let w = front_half(&c, 2);
        // Distinct pillars (u' = 10, 30, 50, 70) with sweeps 2, 0, 1, 0 in input order.
        let pts: Vec<RadarPoint> = [(80.0, 2.0), (240.0, 0.0), (400.0, 1.0), (560.0, 0.0)]
            .iter()
            .map(|&(u, s)| at_pixel(u, 500.0, 10.0, 0.0, s))
            .collect();
        let out = radar(&c, &w, &pts, &[rig(0.0)]).unwrap();
        let us: Vec<f64> = out.pv[0].iter().map(|p| p[0]).collect();
        // Sweep 0 in input order (30, 70), then sweep 1 (50); the sweep-2 point is truncated.
        assert_eq!(us, vec![30.0, 70.0, 50.0]);
        assert_eq!((out.counts.truncated[0], out.counts.kept[0], out.counts.pillars[0]), (1, 3, 3));
    }

    #[test]
    fn empty_camera_gets_the_dummy_point() {
        let c = ModelConfig { cameras: 2, ..TINY };
        let w = front_half(&c, 3);
        // Camera 1 looks backwards (ego x → −camera z), so the point is behind it.
        let mut back = rig(0.0);
        back.cam_to_ego[0] = [0.0, 0.0, -1.0, 1.5];
        back.cam_to_ego[1] = [1.0, 0.0, 0.0, 0.0];
        let out = radar(&c, &w, &[at_pixel(400.0, 500.0, 10.0, 0.0, 0.0)], &[rig(0.0), back]).unwrap();
        let k = &out.counts;
        assert_eq!((k.dummy.clone(), k.kept.clone(), k.behind.clone()), (vec![0, 1], vec![1, 0], vec![0, 1]));
        // Dummy (0.1, depth_max − 1 = 12.2, 0.1, 0, 0): pillar ix 0, iy floor(10.2/0.4) = 25.
        let dummy_depth = (c.depth_max_m() - 1.0) as f64;
        assert_eq!(out.pv[1], vec![[0.1f32 as f64, dummy_depth, 0.1f32 as f64, 0.0, 0.0]]);
        assert_eq!(k.pillars, vec![1, 1]);
        let (rows, cols, p1) = (c.radar_rows(), c.radar_cols(), c.pfn_channels[1]);
        let cam1 = &out.canvas[p1 * rows * cols..];
        for i in 0..rows * cols {
            let any = (0..p1).any(|ch| cam1[ch * rows * cols + i] != 0.0);
            assert!(!any || i == 25 * cols, "cell {i}");
        }
        assert!((0..p1).any(|ch| cam1[ch * rows * cols + 25 * cols] != 0.0));
    }

    #[test]
    fn pillar_caps() {
        let c = ModelConfig { max_pillars: 4, ..cfg1() };
        let w = front_half(&c, 4);
        // Nine points in one pillar: the ninth is dropped.
        let nine: Vec<RadarPoint> =
            (0..9).map(|i| at_pixel(400.0 + i as f32, 500.0, 10.5, 0.0, 0.0)).collect();
        let out = radar(&c, &w, &nine, &[rig(0.0)]).unwrap();
        assert_eq!((out.counts.pillar_full[0], out.counts.pillars[0], out.counts.kept[0]), (1, 1, 9));
        // max_pillars + 1 distinct pillars: the fifth is dropped; a later point of pillar 0 is
        // still accepted.
        let mut five: Vec<RadarPoint> =
            (0..5).map(|i| at_pixel(80.0 + 128.0 * i as f32, 500.0, 10.5, 0.0, 0.0)).collect();
        five.push(at_pixel(81.0, 500.0, 10.5, 0.0, 0.0));
        let out = radar(&c, &w, &five, &[rig(0.0)]).unwrap();
        let k = &out.counts;
        assert_eq!((k.pillar_overflow[0], k.pillar_full[0], k.pillars[0]), (1, 0, 4));
        let (rows, cols) = (c.radar_rows(), c.radar_cols());
        let occupied = (0..rows * cols)
            .filter(|&i| out.canvas[i..].iter().step_by(rows * cols).any(|&v| v != 0.0))
            .count();
        assert!(occupied <= 4);
    }

    #[test]
    fn pfn_features_by_hand() {
        let c = cfg1();
        // u' = 112.5, d = 10.5 in pillar (ix 14, iy 21): centre u = 14·8 + 4 = 116,
        // d = 21·0.4 + 2.2 = 10.6 → du = −3.5, dd = −0.1, dz = 1 − 1 = 0.
        let pillar = Pillar { ix: 14, iy: 21, iz: 0, points: vec![[112.5, 10.5, 1.0, 2.0, -0.25]] };
        let f = point_features(&c, &pillar)[0];
        assert_eq!(f[0], -3.5);
        assert!((f[1] + 0.1).abs() < 1e-5);
        assert_eq!(f[2], 0.0);
        assert_eq!((f[3], f[4]), (2.0, -0.25));
        assert_eq!((f[5], f[6], f[7]), (f[0], f[1], f[2]));
        // Dummy point: dz = 0.1 − 1 = −0.9.
        let pillar = Pillar { ix: 0, iy: 25, iz: 0, points: vec![[0.1, 12.2, 0.1, 0.0, 0.0]] };
        assert!((point_features(&c, &pillar)[0][2] + 0.9).abs() < 1e-6);
    }

    /// One point whose layer-1 response is ReLU(BN(−2)) = 0 while the seven empty slots give
    /// ReLU(BN(0)) = 0.5: the empty slots must win both maxes.
    #[test]
    fn pfn_padded_slots_enter_the_max() {
        let c = cfg1();
        let [p0, p1] = c.pfn_channels;
        let pre = "model.backbone_pts.pts_voxel_encoder.pfn_layers";
        let base = {
            let mut w = front_half(&c, 5);
            // W1: every channel reads −rcs_n (feature 3). BN1: mean 0, var 1, γ 1, β 0.5.
            let mut w1 = vec![0.0; p0 * 8];
            (0..p0).for_each(|o| w1[o * 8 + 3] = -1.0);
            set(&mut w, &format!("{pre}.0.linear.weight"), &[p0, 8], w1);
            for (l, ch, beta) in [(0, p0, 0.5), (1, p1, 0.0)] {
                set(&mut w, &format!("{pre}.{l}.norm.weight"), &[ch], vec![1.0; ch]);
                set(&mut w, &format!("{pre}.{l}.norm.bias"), &[ch], vec![beta; ch]);
                set(&mut w, &format!("{pre}.{l}.norm.running_mean"), &[ch], vec![0.0; ch]);
                set(&mut w, &format!("{pre}.{l}.norm.running_var"), &[ch], vec![1.0; ch]);
            }
            w
        };
        // rcs_n = 2 → layer-1 input −2 for the real point.
        let pt = at_pixel(900.0, 500.0, 10.5, 4.783 + 2.0 * 7.576, 0.0);
        let s = (1.0f64 + 1e-3).sqrt();
        let (rows, cols) = (c.radar_rows(), c.radar_cols());
        let cell = 21 * cols + 14;
        for (which, col) in [("layer-2 max (reads x)", 0), ("layer-1 max (reads m)", p0)] {
            let mut w = base.clone();
            let mut w2 = vec![0.0; p1 * 2 * p0];
            (0..p1).for_each(|o| w2[o * 2 * p0 + col] = 1.0);
            set(&mut w, &format!("{pre}.1.linear.weight"), &[p1, 2 * p0], w2);
            let out = radar(&c, &w, &[pt], &[rig(0.0)]).unwrap();
            assert_eq!(out.counts.pillars[0], 1);
            // Expected: BN2(0.5) = 0.5/s, from the empty slots (the real point alone gives 0).
            for ch in 0..p1 {
                let v = out.canvas[ch * rows * cols + cell];
                assert!((v - 0.5 / s).abs() < 1e-12, "{which}: channel {ch} = {v}");
            }
        }
    }

    #[test]
    fn backbone_shapes_odd_depth_and_errors() {
        for c in [ModelConfig { cameras: 1, ..TINY }, ModelConfig { cameras: 1, depth_bins: 15, ..TINY }] {
            assert!(c.check().is_ok());
            let w = front_half(&c, 6);
            let mut rng = crate::rng::Rng::new(1);
            let canvas: Vec<f64> =
                (0..c.pfn_channels[1] * c.radar_cells()).map(|_| rng.normal().max(0.0)).collect();
            let (ctx, occ) = radar_from_canvas(&c, &w, &canvas).unwrap();
            assert_eq!(ctx.len(), c.context_channels * c.frustum_columns());
            assert_eq!(occ.len(), c.frustum_columns());
            assert!(occ.iter().all(|&o| o > 0.0 && o < 1.0));
        }
        let c = cfg1();
        let mut w = front_half(&c, 6);
        let canvas = vec![0.0; c.pfn_channels[1] * c.radar_cells()];
        assert!(radar_from_canvas(&c, &w, &canvas[1..]).is_err());
        w.remove("model.backbone_pts.pts_neck.deblocks.2.1.running_mean");
        let e = radar_from_canvas(&c, &w, &canvas).unwrap_err();
        assert!(e.contains("pts_neck.deblocks.2.1.running_mean"), "{e}");
        set(&mut w, "model.backbone_pts.pts_backbone.blocks.1.3.weight", &[3], vec![0.0; 3]);
        let e = radar_from_canvas(&c, &w, &canvas).unwrap_err();
        assert!(e.contains("blocks.1.3.weight"), "{e}");
    }

    /// The transposed branch is cropped to the first D rows / W columns, so the radar
    /// outputs at the top-left do not depend on what the crop removed; check the crop helper.
    #[test]
    fn crop_keeps_leading_rows_and_columns() {
        let x: Vec<f64> = (0..2 * 3 * 4).map(f64::from).collect();
        assert_eq!(
            crop(&x, 2, 3, 4, 2, 3),
            vec![0.0, 1.0, 2.0, 4.0, 5.0, 6.0, 12.0, 13.0, 14.0, 16.0, 17.0, 18.0]
        );
    }
}
