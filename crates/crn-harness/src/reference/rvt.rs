//! Radar-assisted view transform (CRN-SPEC §3, front-half rules "RVT").
//!
//! Depth path `I_dep[c][d][w] = Σ_h V·P[d][h][w]·F[c][h][w]`, radar path
//! `I_rad[c][d][w] = O_R[d][w]·Σ_h A[h][w]·F[c][h][w]`, then ViewAggregation on the (2C, W, D)
//! layout (rows = w, columns = d): three 3×3 conv (no bias) + BN(1e-5) + ReLU and a 3×3 conv
//! with bias, zero padding. The (C, W, D) output is transposed to `rvt.frustum` (C, D, W).

use super::geometry::Geometry;
use super::nn::{conv2d, relu};
use super::{check_len, Weights, BN_EPS_HEAD};
use crate::tensor::TensorMap;
use crn_core::config::ModelConfig;

const PREFIX: &str = "model.backbone_img.view_aggregation_net";

/// ViewAggregation input of camera `n`: (2C, W, D) with channels [I_dep | I_rad].
pub(crate) fn lift(
    cfg: &ModelConfig,
    geom: &Geometry,
    n: usize,
    context: &[f64],
    depth: &[f64],
    occupancy: &[f64],
) -> Vec<f64> {
    let (c_n, d_n, h_n, w_n) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let f = &context[n * c_n * h_n * w_n..(n + 1) * c_n * h_n * w_n];
    let p = &depth[n * d_n * h_n * w_n..(n + 1) * d_n * h_n * w_n];
    let v = &geom.v_mask[n * d_n * h_n * w_n..(n + 1) * d_n * h_n * w_n];
    let a = &geom.a_mask[n * h_n * w_n..(n + 1) * h_n * w_n];
    let o = &occupancy[n * d_n * w_n..(n + 1) * d_n * w_n];
    let mut out = vec![0.0; 2 * c_n * w_n * d_n];
    for c in 0..c_n {
        for w in 0..w_n {
            let fc: f64 = (0..h_n).filter(|&h| a[h * w_n + w]).map(|h| f[(c * h_n + h) * w_n + w]).sum();
            for d in 0..d_n {
                let mut dep = 0.0;
                for h in 0..h_n {
                    let i = (d * h_n + h) * w_n + w;
                    if v[i] {
                        dep += p[i] * f[(c * h_n + h) * w_n + w];
                    }
                }
                out[(c * w_n + w) * d_n + d] = dep;
                out[((c_n + c) * w_n + w) * d_n + d] = o[d * w_n + w] * fc;
            }
        }
    }
    out
}

/// RVT of every camera: returns `rvt.frustum` N·C·D·W.
pub fn rvt(
    cfg: &ModelConfig,
    w: &TensorMap,
    geom: &Geometry,
    camera_context: &[f64],
    camera_depth: &[f64],
    radar_occupancy: &[f64],
) -> Result<Vec<f64>, String> {
    let (n_cam, c_n, d_n) = (cfg.cameras, cfg.context_channels, cfg.depth_bins);
    let (h_n, w_n) = (cfg.feat_h(), cfg.feat_w());
    check_len("camera context", camera_context.len(), n_cam * c_n * h_n * w_n)?;
    check_len("camera depth", camera_depth.len(), n_cam * d_n * h_n * w_n)?;
    check_len("radar occupancy", radar_occupancy.len(), n_cam * d_n * w_n)?;
    check_len("geometry V mask", geom.v_mask.len(), n_cam * d_n * h_n * w_n)?;
    check_len("geometry A mask", geom.a_mask.len(), n_cam * h_n * w_n)?;
    let wt = Weights(w);
    let c2 = 2 * c_n;
    let mut layers = Vec::new();
    for (conv, bn) in [("reduce_conv.0", "reduce_conv.1"), ("conv.0", "conv.1"), ("conv.3", "conv.4")] {
        let weight = wt.get(&format!("{PREFIX}.{conv}.weight"), &[c2, c2, 3, 3])?;
        layers.push((weight, wt.bn(&format!("{PREFIX}.{bn}"), c2, BN_EPS_HEAD)?));
    }
    let out_w = wt.get(&format!("{PREFIX}.out_conv.0.weight"), &[c_n, c2, 3, 3])?;
    let out_b = wt.get(&format!("{PREFIX}.out_conv.0.bias"), &[c_n])?;

    let plane = w_n * d_n;
    let mut frustum = vec![0.0; n_cam * c_n * plane];
    for n in 0..n_cam {
        let mut x = lift(cfg, geom, n, camera_context, camera_depth, radar_occupancy);
        for (weight, bn) in &layers {
            let (mut y, _, _) = conv2d(&x, c2, w_n, d_n, weight, None, c2, 3, 1, 1, false);
            bn.apply(&mut y, plane);
            relu(&mut y);
            x = y;
        }
        let (y, _, _) = conv2d(&x, c2, w_n, d_n, &out_w, Some(&out_b), c_n, 3, 1, 1, false);
        let dst = &mut frustum[n * c_n * plane..(n + 1) * c_n * plane];
        for c in 0..c_n {
            for w in 0..w_n {
                for d in 0..d_n {
                    dst[(c * d_n + d) * w_n + w] = y[(c * w_n + w) * d_n + d];
                }
            }
        }
    }
    Ok(frustum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::test_weights::{front_half, set};
    use crate::rng::Rng;
    use crn_core::config::TINY;

    /// One camera, C = 1, D = 3, H = 2, W = 2.
    fn cfg() -> ModelConfig {
        ModelConfig { cameras: 1, context_channels: 1, depth_bins: 3, image_h: 32, image_w: 32, ..TINY }
    }

    /// F[h][w] = [[1, 2], [3, 4]]; P[d][h][w] = 0.1·(d + 1) + 0.01·h + 0.001·w;
    /// V false only at (d 0, h 1, w 0) and at (d 1, h 0, w 1) plus all of (h 1, w 1), so
    /// A[h 1][w 1] = false; O[d][w] = 0.5 + 0.1·d + 0.01·w.
    fn scene(c: &ModelConfig) -> (Geometry, Vec<f64>, Vec<f64>, Vec<f64>) {
        let f = vec![1.0, 2.0, 3.0, 4.0];
        let mut p = Vec::new();
        let mut v = Vec::new();
        for d in 0..3 {
            for h in 0..2 {
                for w in 0..2 {
                    p.push(0.1 * (d + 1) as f64 + 0.01 * h as f64 + 0.001 * w as f64);
                    v.push(!((d, h, w) == (0, 1, 0) || (d, h, w) == (1, 0, 1) || (h, w) == (1, 1)));
                }
            }
        }
        let a = vec![true, true, true, false];
        let o: Vec<f64> =
            (0..3).flat_map(|d| (0..2).map(move |w| 0.5 + 0.1 * d as f64 + 0.01 * w as f64)).collect();
        let geom = Geometry {
            cell: vec![0; 6],
            v_mask: v,
            a_mask: a,
            count: vec![0; c.bev_cells()],
            points: vec![],
        };
        (geom, f, p, o)
    }

    #[test]
    fn lift_by_hand() {
        let c = cfg();
        let (geom, f, p, o) = scene(&c);
        let x = lift(&c, &geom, 0, &f, &p, &o);
        // Layout (2C, W, D): index (ch·W + w)·D + d.
        let at = |ch: usize, w: usize, d: usize| x[(ch * 2 + w) * 3 + d];
        // I_dep[d 0][w 0] = P(0,0,0)·F(0,0) (h 1 masked) = 0.1·1.
        assert!((at(0, 0, 0) - 0.1).abs() < 1e-15);
        // I_dep[d 1][w 0] = 0.2·1 + 0.21·3 = 0.83.
        assert!((at(0, 0, 1) - 0.83).abs() < 1e-15);
        // I_dep[d 1][w 1] = 0 (h 0 masked, h 1 masked); I_dep[d 2][w 1] = 0.301·2 = 0.602.
        assert_eq!(at(0, 1, 1), 0.0);
        assert!((at(0, 1, 2) - 0.602).abs() < 1e-15);
        // Fc[w 0] = 1 + 3 = 4, Fc[w 1] = 2 (A false at h 1): I_rad[d 2][w 0] = 0.7·4 = 2.8,
        // I_rad[d 0][w 1] = 0.51·2 = 1.02.
        assert!((at(1, 0, 2) - 2.8).abs() < 1e-15);
        assert!((at(1, 1, 0) - 1.02).abs() < 1e-15);
    }

    /// ViewAggregation with identity layers (centre tap 1, BN identity) and an out_conv that
    /// adds I_dep at (w, d) to I_rad at (w, d − 1): checks the (W, D) layout, the zero padding
    /// at d = 0 and the transpose back to (C, D, W).
    #[test]
    fn view_aggregation_layout() {
        let c = cfg();
        let (geom, f, p, o) = scene(&c);
        let mut wts = front_half(&c, 1);
        let mut eye = vec![0.0; 2 * 2 * 9];
        eye[4] = 1.0; // out 0 ← in 0, centre
        eye[2 * 9 + 9 + 4] = 1.0; // out 1 ← in 1, centre
        for (conv, bn) in [("reduce_conv.0", "reduce_conv.1"), ("conv.0", "conv.1"), ("conv.3", "conv.4")] {
            set(&mut wts, &format!("{PREFIX}.{conv}.weight"), &[2, 2, 3, 3], eye.clone());
            set(&mut wts, &format!("{PREFIX}.{bn}.weight"), &[2], vec![1.0; 2]);
            set(&mut wts, &format!("{PREFIX}.{bn}.bias"), &[2], vec![0.0; 2]);
            set(&mut wts, &format!("{PREFIX}.{bn}.running_mean"), &[2], vec![0.0; 2]);
            set(&mut wts, &format!("{PREFIX}.{bn}.running_var"), &[2], vec![1.0 - 1e-5; 2]);
        }
        // out_conv: in 0 centre (ky 1, kx 1) + in 1 at (ky 1, kx 0) = column d − 1; bias 0.25.
        let mut ow = vec![0.0; 2 * 9];
        ow[4] = 1.0;
        ow[9 + 3] = 1.0;
        set(&mut wts, &format!("{PREFIX}.out_conv.0.weight"), &[1, 2, 3, 3], ow);
        set(&mut wts, &format!("{PREFIX}.out_conv.0.bias"), &[1], vec![0.25]);
        let out = rvt(&c, &wts, &geom, &f, &p, &o).unwrap();
        let x = lift(&c, &geom, 0, &f, &p, &o);
        let s = 1.0 / ((1.0f64 - 1e-5) as f32 as f64 + 1e-5).sqrt();
        let s3 = s * s * s;
        for d in 0..3 {
            for w in 0..2 {
                let dep = x[w * 3 + d];
                let rad = if d == 0 { 0.0 } else { x[(2 + w) * 3 + d - 1] };
                let expect = (dep + rad) * s3 + 0.25;
                let got = out[d * 2 + w];
                assert!((got - expect).abs() < 1e-12, "(d {d}, w {w}): {got} vs {expect}");
            }
        }
    }

    #[test]
    fn random_weights_shapes_and_errors() {
        let c = TINY;
        let w = front_half(&c, 2);
        let mut rng = Rng::new(3);
        let geom =
            crate::reference::geometry(&c, &[crate::reference::geometry::tests::rig([0.0, 0.0, 1.6]); 6])
                .unwrap();
        let ctx: Vec<f64> =
            (0..c.cameras * c.context_channels * c.feat_pixels()).map(|_| rng.normal()).collect();
        let dep: Vec<f64> = (0..c.cameras * c.depth_bins * c.feat_pixels()).map(|_| rng.unit()).collect();
        let occ: Vec<f64> = (0..c.cameras * c.frustum_columns()).map(|_| rng.unit()).collect();
        let out = rvt(&c, &w, &geom, &ctx, &dep, &occ).unwrap();
        assert_eq!(out.len(), c.cameras * c.context_channels * c.frustum_columns());
        assert!(out.iter().all(|v| v.is_finite()));
        assert!(rvt(&c, &w, &geom, &ctx, &dep, &occ[1..]).is_err());
        let mut bad = w.clone();
        bad.remove(&format!("{PREFIX}.out_conv.0.bias"));
        assert!(rvt(&c, &bad, &geom, &ctx, &dep, &occ).unwrap_err().contains("out_conv.0.bias"));
    }
}
