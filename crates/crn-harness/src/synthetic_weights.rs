//! Deterministic synthetic state_dicts with the reference's names and shapes
//! ([`crate::checkpoint::expected_state_dict`]), scaled so activations stay well-sized through
//! the deep chains of the front half (DepthNet, SECOND):
//! - conv / linear weights uniform in ±sqrt(3 / fan_in)·gain, so a layer keeps the second moment
//!   of its input (gain √2 where BN + ReLU follow, else 1); fan_in is in·k·k for a conv, in for a
//!   linear and for the k = stride transposed conv (each output pixel sees one tap per input
//!   channel);
//! - conv biases U(−0.1, 0.1); BN γ U(0.7, 1.3), β U(−0.1, 0.1), running_mean U(−0.1, 0.1),
//!   running_var U(0.5, 1.5), num_batches_tracked a scalar count;
//! - the occupancy output bias `pred_occupancy.3.bias` is −1.0 + U(−0.05, 0.05). The reference
//!   initialises it to −4.595 (sigmoid ≈ 0.01, CRN-SPEC §10), which makes the synthetic radar
//!   occupancy almost constant near zero and hides mistakes in everything it multiplies;
//!   sigmoid(−1) ≈ 0.27 keeps the radar path visible in tests.
//!
//! Each tensor draws from its own stream, `Rng::new(seed).fork(fnv1a(name))`, so adding or
//! removing a tensor never changes the values of another.

use crate::checkpoint::{expected_tensors, Role};
use crate::rng::Rng;
use crate::tensor::{Tensor, TensorMap};
use crn_core::weights::manifest::{LayerId, LayerKind};
use crn_core::ModelConfig;

/// FNV-1a 64 of a tensor name (the stream label).
fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// A full synthetic state_dict for `cfg` (every tensor of `expected_state_dict`, including
/// `num_batches_tracked`).
pub fn synthetic_state_dict(cfg: &ModelConfig, seed: u64) -> TensorMap {
    let root = Rng::new(seed);
    let mut out = TensorMap::new();
    for t in expected_tensors(cfg) {
        let mut rng = root.fork(fnv1a(&t.name));
        let n: usize = t.shape.iter().product();
        let mut uniform =
            |lo: f64, hi: f64| -> Vec<f32> { (0..n).map(|_| rng.uniform(lo, hi) as f32).collect() };
        let data = match t.role {
            Role::Weight => {
                let l = &t.layer;
                let fan_in = match l.kind {
                    LayerKind::Conv2d { k, .. } => l.in_ch * k * k,
                    LayerKind::ConvTranspose2d { .. } | LayerKind::Linear => l.in_ch,
                };
                let gain = if l.bn.is_some() { std::f64::consts::SQRT_2 } else { 1.0 };
                let bound = (3.0 / fan_in.max(1) as f64).sqrt() * gain;
                uniform(-bound, bound)
            }
            Role::Bias if t.layer.id == LayerId::RadarOccupancyOut => uniform(-1.05, -0.95),
            Role::Bias | Role::BnBias | Role::BnMean => uniform(-0.1, 0.1),
            Role::BnWeight => uniform(0.7, 1.3),
            Role::BnVar => uniform(0.5, 1.5),
            Role::BnCount => vec![(1 + rng.below(100_000)) as f32],
        };
        out.insert(t.name, Tensor { shape: t.shape, data });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::{check_state_dict, expected_state_dict};
    use crn_core::config::{CRN_R18, TINY};

    #[test]
    fn names_shapes_and_ranges() {
        let sd = synthetic_state_dict(&TINY, 3);
        let expected = expected_state_dict(&TINY);
        assert_eq!(sd.len(), expected.len());
        for (n, s) in &expected {
            assert_eq!(&sd[n].shape, s, "{n}");
        }
        assert!(check_state_dict(&TINY, &sd).is_ok());
        let occ = &sd["model.backbone_pts.pred_occupancy.3.bias"].data;
        assert!(occ.iter().all(|&v| (-1.05..=-0.95).contains(&v)));
        for (n, t) in &sd {
            if n.ends_with("running_var") {
                assert!(t.data.iter().all(|&v| (0.5..=1.5).contains(&v)), "{n}");
            }
            if n.ends_with("norm.weight") || n.ends_with("bn1.weight") {
                assert!(t.data.iter().all(|&v| (0.7..=1.3).contains(&v)), "{n}");
            }
        }
        // 3×3 conv 32 → 32 followed by BN: bound sqrt(3 / 288)·√2 ≈ 0.1443.
        let w = &sd["model.backbone_img.depth_net.depth_conv.0.conv1.weight"].data;
        let max = w.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(max <= 0.1444 && max > 0.13, "{max}");
    }

    #[test]
    fn deterministic_and_independent_per_tensor() {
        let a = synthetic_state_dict(&TINY, 11);
        assert_eq!(a, synthetic_state_dict(&TINY, 11));
        assert_ne!(a, synthetic_state_dict(&TINY, 12));
        // Values depend on seed and name only: the occupancy bias (shape [1] in every
        // configuration) is the same in TINY and CRN_R18, whose other tensors all differ.
        let b = synthetic_state_dict(&CRN_R18, 11);
        let n = "model.backbone_pts.pred_occupancy.3.bias";
        assert_eq!(a[n], b[n]);
    }
}
