//! CRN's DepthNet on the camera neck features (CRN-SPEC §1, front-half rules "Camera").
//!
//! reduce_conv (3×3, bias) + BN + ReLU; context branch 3×3 (bias) + BN + ReLU + 1×1 (bias);
//! depth branch 3 BasicBlocks (3×3 no bias, BN, ReLU, 3×3, BN, + identity, ReLU) + 1×1 (bias),
//! softmax over the D bins. Zero padding, BN eps 1e-5.

use super::nn::{conv2d, relu, softmax_channels};
use super::{check_len, Bn, Weights, BN_EPS_HEAD};
use crate::tensor::TensorMap;
use crn_core::config::ModelConfig;

const PREFIX: &str = "model.backbone_img.depth_net";

/// DepthNet outputs of all cameras.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraOut {
    /// N·C·H·W image context (no activation).
    pub context: Vec<f64>,
    /// N·D·H·W depth distribution (softmax over D).
    pub depth: Vec<f64>,
}

struct Conv {
    weight: Vec<f64>,
    bias: Option<Vec<f64>>,
    c_in: usize,
    c_out: usize,
    k: usize,
}

impl Conv {
    fn load(
        w: &Weights,
        name: &str,
        c_out: usize,
        c_in: usize,
        k: usize,
        bias: bool,
    ) -> Result<Self, String> {
        let weight = w.get(&format!("{name}.weight"), &[c_out, c_in, k, k])?;
        let bias = if bias { Some(w.get(&format!("{name}.bias"), &[c_out])?) } else { None };
        Ok(Conv { weight, bias, c_in, c_out, k })
    }

    /// Stride 1, "same" zero padding.
    fn run(&self, x: &[f64], h: usize, w: usize) -> Vec<f64> {
        let pad = self.k / 2;
        conv2d(x, self.c_in, h, w, &self.weight, self.bias.as_deref(), self.c_out, self.k, 1, pad, false).0
    }
}

struct BasicBlock {
    conv1: Conv,
    bn1: Bn,
    conv2: Conv,
    bn2: Bn,
}

/// Runs DepthNet on every camera. `neck` is N·neck_channels·H·W.
pub fn camera(cfg: &ModelConfig, w: &TensorMap, neck: &[f64]) -> Result<CameraOut, String> {
    let (n_cam, c_neck, mid) = (cfg.cameras, cfg.neck_channels, cfg.depth_mid_channels);
    let (c_ctx, d_n, h, wd) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let plane = h * wd;
    check_len("camera neck", neck.len(), n_cam * c_neck * plane)?;
    let wt = Weights(w);
    let reduce = Conv::load(&wt, &format!("{PREFIX}.reduce_conv.0"), mid, c_neck, 3, true)?;
    let reduce_bn = wt.bn(&format!("{PREFIX}.reduce_conv.1"), mid, BN_EPS_HEAD)?;
    let ctx0 = Conv::load(&wt, &format!("{PREFIX}.context_conv.0"), mid, mid, 3, true)?;
    let ctx_bn = wt.bn(&format!("{PREFIX}.context_conv.1"), mid, BN_EPS_HEAD)?;
    let ctx3 = Conv::load(&wt, &format!("{PREFIX}.context_conv.3"), c_ctx, mid, 1, true)?;
    let blocks = (0..3)
        .map(|b| {
            let p = format!("{PREFIX}.depth_conv.{b}");
            Ok(BasicBlock {
                conv1: Conv::load(&wt, &format!("{p}.conv1"), mid, mid, 3, false)?,
                bn1: wt.bn(&format!("{p}.bn1"), mid, BN_EPS_HEAD)?,
                conv2: Conv::load(&wt, &format!("{p}.conv2"), mid, mid, 3, false)?,
                bn2: wt.bn(&format!("{p}.bn2"), mid, BN_EPS_HEAD)?,
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    let depth_out = Conv::load(&wt, &format!("{PREFIX}.depth_conv.3"), d_n, mid, 1, true)?;

    let mut out = CameraOut { context: Vec::with_capacity(n_cam * c_ctx * plane), depth: Vec::new() };
    out.depth.reserve(n_cam * d_n * plane);
    for n in 0..n_cam {
        let x_in = &neck[n * c_neck * plane..(n + 1) * c_neck * plane];
        let mut x = reduce.run(x_in, h, wd);
        reduce_bn.apply(&mut x, plane);
        relu(&mut x);

        let mut c = ctx0.run(&x, h, wd);
        ctx_bn.apply(&mut c, plane);
        relu(&mut c);
        out.context.extend(ctx3.run(&c, h, wd));

        let mut y = x;
        for b in &blocks {
            let mut t = b.conv1.run(&y, h, wd);
            b.bn1.apply(&mut t, plane);
            relu(&mut t);
            let mut t = b.conv2.run(&t, h, wd);
            b.bn2.apply(&mut t, plane);
            for (tv, yv) in t.iter_mut().zip(&y) {
                *tv += yv;
            }
            relu(&mut t);
            y = t;
        }
        let mut logits = depth_out.run(&y, h, wd);
        softmax_channels(&mut logits, d_n, plane);
        out.depth.extend(logits);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::test_weights::{front_half, set};
    use crate::rng::Rng;
    use crn_core::config::TINY;

    fn cfg() -> ModelConfig {
        ModelConfig {
            cameras: 2,
            neck_channels: 3,
            depth_mid_channels: 2,
            context_channels: 2,
            depth_bins: 3,
            ..TINY
        }
    }

    fn zero_convs(m: &mut TensorMap) {
        for (name, t) in m.iter_mut() {
            if name.starts_with(PREFIX) && name.ends_with(".weight") && t.shape.len() == 4 {
                t.data.iter_mut().for_each(|v| *v = 0.0);
            }
        }
    }

    /// With every 3×3 weight zero the network is constant per channel and can be followed by
    /// hand through BN, ReLU, the residual connections and the 1×1 heads.
    #[test]
    fn constant_network_by_hand() {
        let c = cfg();
        let mut m = front_half(&c, 3);
        zero_convs(&mut m);
        let p = PREFIX;
        let bn = |m: &mut TensorMap, name: &str, g: [f32; 2], b: [f32; 2], mu: [f32; 2], var: [f32; 2]| {
            set(m, &format!("{p}.{name}.weight"), &[2], g.to_vec());
            set(m, &format!("{p}.{name}.bias"), &[2], b.to_vec());
            set(m, &format!("{p}.{name}.running_mean"), &[2], mu.to_vec());
            set(m, &format!("{p}.{name}.running_var"), &[2], var.to_vec());
        };
        set(&mut m, &format!("{p}.reduce_conv.0.bias"), &[2], vec![3.0, -1.0]);
        // x = ReLU((b − 1)/sqrt(4 + 1e-5)·2 + 0.5): ch0 r = 4/sqrt(4.00001) + 0.5 ≈ 2.5,
        // ch1 = ReLU(−4/sqrt(4.00001) + 0.5) = 0.
        bn(&mut m, "reduce_conv.1", [2.0, 2.0], [0.5, 0.5], [1.0, 1.0], [4.0, 4.0]);
        set(&mut m, &format!("{p}.context_conv.0.bias"), &[2], vec![1.0, 2.0]);
        bn(&mut m, "context_conv.1", [1.0, 1.0], [0.0, -5.0], [0.0, 0.0], [1.0, 1.0]);
        // Context trunk: (ReLU(1/s), ReLU(2/s − 5)) = (1/s, 0) with s = sqrt(1 + 1e-5);
        // 1×1 rows (2, 7), (−1, 7), bias (0.25, 0): c0 = 2/s + 0.25, c1 = −1/s.
        set(&mut m, &format!("{p}.context_conv.3.weight"), &[2, 2, 1, 1], vec![2.0, 7.0, -1.0, 7.0]);
        set(&mut m, &format!("{p}.context_conv.3.bias"), &[2], vec![0.25, 0.0]);
        // Blocks: conv1 = 0 → bn1(0) → ReLU → conv2 = 0 → bn2(0) = −mean/sqrt(var+eps)·γ + β,
        // added to the identity. Block 0: bn2(0) = (+1, −1); blocks 1, 2: bn2(0) = (0.5, 0).
        for b in 0..3 {
            bn(&mut m, &format!("depth_conv.{b}.bn1"), [1.0, 1.0], [3.0, 3.0], [0.0, 0.0], [1.0, 1.0]);
            let beta = if b == 0 { [1.0, -1.0] } else { [0.5, 0.0] };
            bn(&mut m, &format!("depth_conv.{b}.bn2"), [1.0, 1.0], beta, [0.0, 0.0], [1.0, 1.0]);
        }
        // y: (r, 0) → block 0: ReLU(r + 1, −1) = (r + 1, 0) → (r + 1.5, 0) → (r + 2, 0).
        // logits = W·y + b with W rows (1, 9), (0, 9), (−1, 9) and b = 0: (r + 2, 0, −r − 2).
        set(&mut m, &format!("{p}.depth_conv.3.weight"), &[3, 2, 1, 1], vec![1.0, 9.0, 0.0, 9.0, -1.0, 9.0]);
        set(&mut m, &format!("{p}.depth_conv.3.bias"), &[3], vec![0.0; 3]);

        let mut rng = Rng::new(5);
        let neck: Vec<f64> = (0..2 * 3 * c.feat_pixels()).map(|_| rng.normal()).collect();
        let out = camera(&c, &m, &neck).unwrap();
        let plane = c.feat_pixels();
        let s = (1.0f64 + 1e-5).sqrt();
        let c0 = 2.0 * (1.0 / s) + 0.25;
        let c1 = -(1.0 / s);
        let r = 4.0 / 4.00001f64.sqrt() + 0.5;
        let e = [(r + 2.0).exp(), 1.0, (-r - 2.0).exp()];
        let z: f64 = e.iter().sum();
        for n in 0..2 {
            for i in 0..plane {
                let ctx = &out.context[n * 2 * plane..];
                assert!((ctx[i] - c0).abs() < 1e-12 && (ctx[plane + i] - c1).abs() < 1e-12);
                for (k, ek) in e.iter().enumerate() {
                    assert!((out.depth[(n * 3 + k) * plane + i] - ek / z).abs() < 1e-12, "bin {k}");
                }
            }
        }
    }

    #[test]
    fn random_weights_shapes_softmax_and_errors() {
        let c = TINY;
        let m = front_half(&c, 11);
        let mut rng = Rng::new(9);
        let neck: Vec<f64> =
            (0..c.cameras * c.neck_channels * c.feat_pixels()).map(|_| rng.normal()).collect();
        let out = camera(&c, &m, &neck).unwrap();
        let plane = c.feat_pixels();
        assert_eq!(out.context.len(), c.cameras * c.context_channels * plane);
        assert_eq!(out.depth.len(), c.cameras * c.depth_bins * plane);
        for n in 0..c.cameras {
            for i in 0..plane {
                let s: f64 = (0..c.depth_bins).map(|k| out.depth[(n * c.depth_bins + k) * plane + i]).sum();
                assert!((s - 1.0).abs() < 1e-12);
            }
        }
        // Cameras are independent: changing camera 1's input leaves camera 0's output alone.
        let mut neck2 = neck.clone();
        neck2[c.neck_channels * plane + 3] += 1.0;
        let out2 = camera(&c, &m, &neck2).unwrap();
        let cp = c.context_channels * plane;
        assert_eq!(out.context[..cp], out2.context[..cp]);
        assert_ne!(out.context[cp..2 * cp], out2.context[cp..2 * cp]);

        let mut bad = m.clone();
        bad.remove("model.backbone_img.depth_net.depth_conv.1.bn2.running_var");
        let err = camera(&c, &bad, &neck).unwrap_err();
        assert!(err.contains("depth_conv.1.bn2.running_var"), "{err}");
        let mut bad = m.clone();
        set(&mut bad, "model.backbone_img.depth_net.context_conv.3.weight", &[1, 1], vec![0.0]);
        assert!(camera(&c, &bad, &neck).unwrap_err().contains("context_conv.3.weight"));
        assert!(camera(&c, &m, &neck[1..]).is_err());
    }
}
