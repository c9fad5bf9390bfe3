//! Independent f64 reference of CRN's front half (CRN-SPEC §1–§4, §9, §10, §13 and
//! `docs/front-half-rules.md`): geometry tables, DepthNet, the radar stream, RVT and voxel
//! pooling; of MFA with sparse top-k aggregation (CRN-SPEC §5, §12.1; module `mfa`); and of
//! the head, decode and NMS (CRN-SPEC §7; module `head`);
//! temporal fusion (CRN-SPEC §6, §12.5; module `temporal`).
//!
//! Written from the specification only, with plain loops in f64; it never calls crn-core's
//! kernels, stages, geometry or layer manifest. Weight names are derived here from CRN-SPEC §9
//! and the module structure, all under the prefix `model.`. Batch norm is applied unfolded as
//! `(x − mean)/sqrt(var + eps)·γ + β` with the eps of CRN-SPEC §10.
//!
//! Layouts: flat row-major `Vec<f64>`, batch dropped, cameras outermost.

pub mod camera;
pub mod geometry;
pub mod head;
pub mod image;
pub mod mfa;
pub mod nn;
pub mod pool;
pub mod radar;
pub mod rvt;
pub mod temporal;

pub use camera::{camera, CameraOut};
pub use geometry::{fp16_reference_rule, geometry, Geometry};
pub use image::image_neck;
pub use mfa::{confidence_map, mfa_dense, mfa_queries, mfa_queries_rewrite, mfa_sparse, top_k, MfaDims};
pub use nn::{batch_norm, conv2d, conv_transpose2d, linear, relu, sigmoid, softmax_channels};
pub use pool::pool;
pub use radar::{radar, radar_from_canvas, radar_with_capture, RadarCounts, RadarOut};
pub use rvt::rvt;

use crate::tensor::TensorMap;

/// BN eps of the PFN BN1d, SECOND and every SECONDFPN neck (CRN-SPEC §10).
pub const BN_EPS_NECK: f64 = 1e-3;
/// BN eps of DepthNet, ViewAggregation and the radar prediction heads (CRN-SPEC §10).
pub const BN_EPS_HEAD: f64 = 1e-5;

/// Read access to a state dict with shape checks; values widened to f64.
pub(crate) struct Weights<'a>(pub(crate) &'a TensorMap);

/// Batch-norm parameters of one layer (unfolded).
pub(crate) struct Bn {
    pub gamma: Vec<f64>,
    pub beta: Vec<f64>,
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub eps: f64,
}

impl Bn {
    /// Applies the BN in place to a (channels, plane) tensor.
    pub fn apply(&self, x: &mut [f64], plane: usize) {
        batch_norm(x, self.gamma.len(), plane, &self.gamma, &self.beta, &self.mean, &self.var, self.eps);
    }
}

impl Weights<'_> {
    /// The tensor `name` widened to f64; an error naming it when missing or mis-shaped.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f64>, String> {
        let t = self.0.get(name).ok_or_else(|| format!("missing weight tensor {name}"))?;
        if t.shape != shape {
            return Err(format!("weight tensor {name}: shape {:?}, expected {:?}", t.shape, shape));
        }
        Ok(t.to_f64())
    }

    /// BN parameters `{prefix}.weight/.bias/.running_mean/.running_var` of `channels`.
    pub fn bn(&self, prefix: &str, channels: usize, eps: f64) -> Result<Bn, String> {
        Ok(Bn {
            gamma: self.get(&format!("{prefix}.weight"), &[channels])?,
            beta: self.get(&format!("{prefix}.bias"), &[channels])?,
            mean: self.get(&format!("{prefix}.running_mean"), &[channels])?,
            var: self.get(&format!("{prefix}.running_var"), &[channels])?,
            eps,
        })
    }
}

/// Checks that a caller-supplied array has `expected` elements.
pub(crate) fn check_len(what: &str, got: usize, expected: usize) -> Result<(), String> {
    if got == expected {
        Ok(())
    } else {
        Err(format!("{what}: {got} elements, expected {expected}"))
    }
}

#[cfg(test)]
pub(crate) mod test_weights {
    //! Random weights with the reference names and shapes, for tests only.

    use crate::rng::Rng;
    use crate::tensor::{Tensor, TensorMap};
    use crn_core::config::ModelConfig;

    fn conv(m: &mut TensorMap, rng: &mut Rng, name: &str, shape: &[usize], bias: bool) {
        let fan_in: usize = shape[1..].iter().product();
        let std = (2.0 / fan_in.max(1) as f64).sqrt();
        let n: usize = shape.iter().product();
        let data = (0..n).map(|_| (rng.normal() * std) as f32).collect();
        m.insert(format!("{name}.weight"), Tensor::new(shape.to_vec(), data).expect("shape"));
        if bias {
            let data = (0..shape[0]).map(|_| (rng.normal() * 0.1) as f32).collect();
            m.insert(format!("{name}.bias"), Tensor::new(vec![shape[0]], data).expect("shape"));
        }
    }

    fn bn(m: &mut TensorMap, rng: &mut Rng, name: &str, c: usize) {
        let mut put = |suffix: &str, f: &mut dyn FnMut() -> f64| {
            let data = (0..c).map(|_| f() as f32).collect();
            m.insert(format!("{name}.{suffix}"), Tensor::new(vec![c], data).expect("shape"));
        };
        let mut r = rng.fork(1);
        put("weight", &mut || r.uniform(0.5, 1.5));
        let mut r = rng.fork(2);
        put("bias", &mut || r.normal() * 0.1);
        let mut r = rng.fork(3);
        put("running_mean", &mut || r.normal() * 0.1);
        let mut r = rng.fork(4);
        put("running_var", &mut || r.uniform(0.5, 1.5));
        rng.next_u64();
    }

    /// Every front-half tensor (DepthNet, ViewAggregation, radar stream) of `cfg`.
    pub fn front_half(cfg: &ModelConfig, seed: u64) -> TensorMap {
        let mut m = TensorMap::new();
        let mut rng = Rng::new(seed);
        let r = &mut rng;
        let (mid, c, d, neck) =
            (cfg.depth_mid_channels, cfg.context_channels, cfg.depth_bins, cfg.neck_channels);
        let p = "model.backbone_img.depth_net";
        conv(&mut m, r, &format!("{p}.reduce_conv.0"), &[mid, neck, 3, 3], true);
        bn(&mut m, r, &format!("{p}.reduce_conv.1"), mid);
        conv(&mut m, r, &format!("{p}.context_conv.0"), &[mid, mid, 3, 3], true);
        bn(&mut m, r, &format!("{p}.context_conv.1"), mid);
        conv(&mut m, r, &format!("{p}.context_conv.3"), &[c, mid, 1, 1], true);
        for b in 0..3 {
            conv(&mut m, r, &format!("{p}.depth_conv.{b}.conv1"), &[mid, mid, 3, 3], false);
            bn(&mut m, r, &format!("{p}.depth_conv.{b}.bn1"), mid);
            conv(&mut m, r, &format!("{p}.depth_conv.{b}.conv2"), &[mid, mid, 3, 3], false);
            bn(&mut m, r, &format!("{p}.depth_conv.{b}.bn2"), mid);
        }
        conv(&mut m, r, &format!("{p}.depth_conv.3"), &[d, mid, 1, 1], true);

        let p = "model.backbone_img.view_aggregation_net";
        let c2 = 2 * c;
        conv(&mut m, r, &format!("{p}.reduce_conv.0"), &[c2, c2, 3, 3], false);
        bn(&mut m, r, &format!("{p}.reduce_conv.1"), c2);
        conv(&mut m, r, &format!("{p}.conv.0"), &[c2, c2, 3, 3], false);
        bn(&mut m, r, &format!("{p}.conv.1"), c2);
        conv(&mut m, r, &format!("{p}.conv.3"), &[c2, c2, 3, 3], false);
        bn(&mut m, r, &format!("{p}.conv.4"), c2);
        conv(&mut m, r, &format!("{p}.out_conv.0"), &[c, c2, 3, 3], true);

        let p = "model.backbone_pts";
        let [p0, p1] = cfg.pfn_channels;
        let lin = |m: &mut TensorMap, r: &mut Rng, name: &str, o: usize, i: usize| {
            conv(m, r, name, &[o, i], false);
        };
        lin(&mut m, r, &format!("{p}.pts_voxel_encoder.pfn_layers.0.linear"), p0, 8);
        bn(&mut m, r, &format!("{p}.pts_voxel_encoder.pfn_layers.0.norm"), p0);
        lin(&mut m, r, &format!("{p}.pts_voxel_encoder.pfn_layers.1.linear"), p1, 2 * p0);
        bn(&mut m, r, &format!("{p}.pts_voxel_encoder.pfn_layers.1.norm"), p1);
        let mut cin = p1;
        for s in 0..3 {
            let cs = cfg.second_channels[s];
            for k in 0..=cfg.second_layers[s] {
                conv(&mut m, r, &format!("{p}.pts_backbone.blocks.{s}.{}", 3 * k), &[cs, cin, 3, 3], true);
                bn(&mut m, r, &format!("{p}.pts_backbone.blocks.{s}.{}", 3 * k + 1), cs);
                cin = cs;
            }
        }
        let f = cfg.radar_fpn_channels;
        let sc = cfg.second_channels;
        conv(&mut m, r, &format!("{p}.pts_neck.deblocks.0.0"), &[f, sc[0], 2, 2], false);
        conv(&mut m, r, &format!("{p}.pts_neck.deblocks.1.0"), &[f, sc[1], 1, 1], false);
        conv(&mut m, r, &format!("{p}.pts_neck.deblocks.2.0"), &[sc[2], f, 2, 2], false);
        for b in 0..3 {
            bn(&mut m, r, &format!("{p}.pts_neck.deblocks.{b}.1"), f);
        }
        let hm = cfg.radar_head_mid_channels;
        for (head, out) in [("pred_context", c), ("pred_occupancy", 1)] {
            conv(&mut m, r, &format!("{p}.{head}.0"), &[hm, 3 * f, 3, 3], true);
            bn(&mut m, r, &format!("{p}.{head}.1"), hm);
            conv(&mut m, r, &format!("{p}.{head}.3"), &[out, hm, 1, 1], true);
        }
        m
    }

    /// Overwrites (or inserts) a tensor.
    pub fn set(m: &mut TensorMap, name: &str, shape: &[usize], data: Vec<f32>) {
        m.insert(name.to_string(), Tensor::new(shape.to_vec(), data).expect("shape"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crn_core::config::{ModelConfig, CRN_R18, TINY};
    use crn_core::input::CameraCalib;

    /// A level camera yawed by `yaw` (camera z forward → ego (cos, sin, 0)), nuScenes-like K and
    /// the eval ida (scale `s`, crop `top`).
    fn camera_rig(cfg: &ModelConfig, yaw: f64) -> CameraCalib {
        let (c, s) = (yaw.cos() as f32, yaw.sin() as f32);
        let scale = cfg.ida_scale();
        CameraCalib {
            intrinsics: [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
            // columns: camera x → ego (sin, −cos, 0), camera y → (0, 0, −1), camera z → (cos, sin, 0)
            cam_to_ego: [[s, 0.0, c, 1.5], [-c, 0.0, s, 0.0], [0.0, -1.0, 0.0, 1.6], [0.0, 0.0, 0.0, 1.0]],
            ida: [
                [scale, 0.0, 0.0, 0.0],
                [0.0, scale, 0.0, -cfg.ida_crop_top()],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        }
    }

    fn run_front_half(cfg: &ModelConfig) -> Vec<f64> {
        let w = test_weights::front_half(cfg, 42);
        let calib: Vec<CameraCalib> = (0..cfg.cameras)
            .map(|n| camera_rig(cfg, n as f64 * std::f64::consts::TAU / cfg.cameras as f64))
            .collect();
        let mut rng = Rng::new(7);
        let neck: Vec<f64> =
            (0..cfg.cameras * cfg.neck_channels * cfg.feat_pixels()).map(|_| rng.normal().max(0.0)).collect();
        let points: Vec<crn_core::input::RadarPoint> = (0..600)
            .map(|_| {
                let (r, a) = (rng.uniform(2.0, 70.0), rng.uniform(-3.2, 3.2));
                let sweep = rng.below(7) as f32;
                [
                    (r * a.cos()) as f32,
                    (r * a.sin()) as f32,
                    0.5,
                    rng.uniform(-10.0, 30.0) as f32,
                    1.0,
                    -2.0,
                    sweep,
                ]
            })
            .collect();
        let t = std::time::Instant::now();
        let geom = geometry(cfg, &calib).unwrap();
        let cam = camera(cfg, &w, &neck).unwrap();
        let t_cam = t.elapsed();
        let rad = radar(cfg, &w, &points, &calib).unwrap();
        let t_rad = t.elapsed();
        let frustum = rvt(cfg, &w, &geom, &cam.context, &cam.depth, &rad.occupancy).unwrap();
        let bev = pool(cfg, &geom, &frustum, &rad.context);
        eprintln!(
            "{}: camera {:?}, radar {:?}, total {:?}; kept {:?}, pillars {:?}",
            cfg.name,
            t_cam,
            t_rad - t_cam,
            t.elapsed(),
            rad.counts.kept,
            rad.counts.pillars
        );
        assert_eq!(bev.len(), cfg.bev_channels() * cfg.bev_cells());
        assert!(bev.iter().all(|v| v.is_finite()));
        bev
    }

    #[test]
    fn tiny_front_half_end_to_end() {
        let bev = run_front_half(&TINY);
        assert!(bev.iter().any(|&v| v != 0.0));
        assert_eq!(bev, run_front_half(&TINY), "deterministic");
    }

    /// Full CRN-R18 front half (tens of seconds): `cargo test -p crn-harness -- --ignored`.
    #[test]
    #[ignore]
    fn r18_front_half_end_to_end() {
        run_front_half(&CRN_R18);
    }
}
