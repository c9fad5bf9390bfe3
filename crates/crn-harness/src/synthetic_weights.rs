//! Deterministic synthetic state_dicts with the reference's names and shapes
//! ([`crate::checkpoint::expected_state_dict`]), scaled so activations stay well-sized through
//! the deep chains of the front half (DepthNet, SECOND):
//! - conv / linear weights uniform in ±sqrt(3 / fan_in)·gain, so a layer keeps the second moment
//!   of its input (gain √2 where BN + ReLU follow, else 1); fan_in is in·k·k for a conv, in for a
//!   linear and for the k = stride transposed conv (each output pixel sees one tap per input
//!   channel);
//! - the image backbone's last conv of each residual block (BasicBlock conv2, Bottleneck conv3)
//!   has gain 0.5 instead, so the residual stream grows by about 1.25× in variance per block
//!   rather than doubling (16 Bottlenecks would otherwise reach ~2¹⁶);
//! - conv biases U(−0.1, 0.1); BN γ U(0.7, 1.3), β U(−0.1, 0.1), running_mean U(−0.1, 0.1),
//!   running_var U(0.5, 1.5), num_batches_tracked a scalar count;
//! - the occupancy output bias `pred_occupancy.3.bias` is −1.0 + U(−0.05, 0.05). The reference
//!   initialises it to −4.595 (sigmoid ≈ 0.01, CRN-SPEC §10), which makes the synthetic radar
//!   occupancy almost constant near zero and hides mistakes in everything it multiplies;
//!   sigmoid(−1) ≈ 0.27 keeps the radar path visible in tests.
//!
//! - MFA (CRN-SPEC §5): LayerNorm γ U(0.7, 1.3), β U(−0.1, 0.1); positional embeddings
//!   U(−1, 1); linear weights as above (gain √2 before the FFN ReLU), biases U(−0.1, 0.1),
//!   except `sampling_offsets`: its bias is the reference's init hint (head direction
//!   (cos, sin)(2πh/heads) scaled to unit max-norm, times k + 1, in cells) plus U(−0.5, 0.5),
//!   and its weights have gain 2 (offset spread ≈ 2 cells). Samples therefore reach up to
//!   ~8 cells from their query, so a few percent of them fall off the map (≥ 5 % on `tiny`,
//!   tested in crn-core's MFA tests through the engine's off-map counter) and most land at
//!   fractional positions. `model.fuser.ref_2d` holds the reference points of CRN-SPEC §13.
//!
//! - Head (CRN-SPEC §7): weights as above, except the 36 output convs
//!   (`task_heads.{t}.{reg,height,dim,rot,vel,heatmap}.1`), which are rescaled per output
//!   channel so that the outputs have the magnitudes of a trained CenterPoint head
//!   ([`HEAD_OUTPUT_TARGETS`], [`normalise_head_outputs`]): sub-cell offsets near 0.5, log sizes
//!   of 1–4.5 m boxes, yaw components inside ±1, velocities of a few m/s, and heatmap logits
//!   around the reference's init bias −2.19 (sigmoid ≈ 0.1) with a spread of 1.5, so a random
//!   model's scores straddle the 0.01 threshold and the decoder outputs detections. With
//!   plain fan-in scaling the outputs had a spread of ≈ 4 on `tiny` (offsets from −14 to +22
//!   cells, log sizes from −18 to +15): boxes hundreds of metres long, centres tens of cells away
//!   from their peak, scores saturated at 1 on half the map — a regime in which a
//!   detection comparison measures how a random head amplifies its input error, not whether
//!   two runs find the same objects.
//!
//! Each tensor draws from its own stream, `Rng::new(seed).fork(fnv1a(name))`, so adding or
//! removing a tensor never changes the values of another; the head's output convs are then
//! rescaled from statistics of the head run on a fixed random input, so they also depend on
//! the head's other weights.

use crate::checkpoint::{expected_tensors, ref_2d_shape, ref_2d_values, Role};
use crate::reference::head::{head, HeadDims};
use crate::rng::Rng;
use crate::tensor::{Tensor, TensorMap};
use crn_core::config::MFA_MODALITIES;
use crn_core::stages::head::{HeadOutput, HEAD_OUTPUTS};
use crn_core::weights::manifest::{LayerId, LayerKind, MFA_REF_2D};
use crn_core::ModelConfig;

/// FNV-1a 64 of a tensor name (the stream label).
fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// A full synthetic state_dict for `cfg` (every tensor of `expected_state_dict`, including
/// `num_batches_tracked`, and the `model.fuser.ref_2d` buffer).
pub fn synthetic_state_dict(cfg: &ModelConfig, seed: u64) -> TensorMap {
    let root = Rng::new(seed);
    let mut out = TensorMap::new();
    for t in expected_tensors(cfg) {
        let mut rng = root.fork(fnv1a(&t.name));
        let n: usize = t.shape.iter().product();
        let mut uniform =
            |lo: f64, hi: f64| -> Vec<f32> { (0..n).map(|_| rng.uniform(lo, hi) as f32).collect() };
        let data = match t.role {
            Role::Weight if t.layer.kind == LayerKind::LayerNorm => uniform(0.7, 1.3),
            Role::Weight if t.layer.kind == LayerKind::Embedding => uniform(-1.0, 1.0),
            Role::Weight => {
                let l = &t.layer;
                let fan_in = match l.kind {
                    LayerKind::Conv2d { k, .. } => l.in_ch * k * k,
                    _ => l.in_ch,
                };
                let gain = match l.id {
                    LayerId::MfaOffsets { .. } => 2.0,
                    // The last conv of a residual block: its output is added to the identity,
                    // so a small gain keeps the residual stream from doubling its variance at
                    // every block.
                    LayerId::ImgBlock { conv, .. }
                        if conv as usize + 1 == cfg.image.backbone.convs_per_block() =>
                    {
                        0.5
                    }
                    LayerId::MfaFfn1 { .. } => std::f64::consts::SQRT_2,
                    _ if l.bn.is_some() => std::f64::consts::SQRT_2,
                    _ => 1.0,
                };
                let bound = (3.0 / fan_in.max(1) as f64).sqrt() * gain;
                uniform(-bound, bound)
            }
            Role::Bias if t.layer.id == LayerId::RadarOccupancyOut => uniform(-1.05, -0.95),
            Role::Bias if matches!(t.layer.id, LayerId::HeadTaskOut { .. }) => {
                let (lo, hi) = head_target(t.layer.id).mean;
                uniform(lo, hi)
            }
            Role::Bias if matches!(t.layer.id, LayerId::MfaOffsets { .. }) => {
                let noise = uniform(-0.5, 0.5);
                offset_init(cfg).iter().zip(noise).map(|(&a, b)| a + b).collect()
            }
            Role::Bias | Role::BnBias | Role::BnMean => uniform(-0.1, 0.1),
            Role::BnWeight => uniform(0.7, 1.3),
            Role::BnVar => uniform(0.5, 1.5),
            Role::BnCount => vec![(1 + rng.below(100_000)) as f32],
        };
        out.insert(t.name, Tensor { shape: t.shape, data });
    }
    out.insert(MFA_REF_2D.into(), Tensor { shape: ref_2d_shape(cfg), data: ref_2d_values(cfg) });
    normalise_head_outputs(cfg, &root, &mut out);
    out
}

/// What a head output channel is rescaled to: its mean is the channel's drawn bias, uniform in
/// `mean`, and its standard deviation over the normalisation grid is `std`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OutputTarget {
    /// Range of the per-channel mean (the bias draw).
    pub mean: (f64, f64),
    /// Standard deviation of every channel.
    pub std: f64,
}

/// Per head output (in [`HeadOutput`] order: reg, height, dim, rot, vel, heatmap), the
/// magnitudes of a trained CenterPoint head (CRN-SPEC §7's decode): the sub-cell offset in
/// [0, 1), the box-centre z within about ±1.5 m, log(l, w, h) of 1–4.5 m boxes, (sin, cos)
/// inside ±1, velocities of a few m/s, and class logits around the reference's init bias
/// −2.19 (the spread 1.5 puts about one cell-class pair in six above score 0.3).
pub const HEAD_OUTPUT_TARGETS: [OutputTarget; 6] = [
    OutputTarget { mean: (0.4, 0.6), std: 0.15 },
    OutputTarget { mean: (-1.0, 1.0), std: 0.3 },
    OutputTarget { mean: (0.0, 1.5), std: 0.15 },
    OutputTarget { mean: (-0.5, 0.5), std: 0.3 },
    OutputTarget { mean: (-1.0, 1.0), std: 1.0 },
    OutputTarget { mean: (-2.19 - 0.05, -2.19 + 0.05), std: 1.5 },
];

/// Side of the BEV grid the head runs on to measure its output statistics (the trunk's
/// stride is 8; the head's weights do not depend on the grid).
pub const HEAD_NORMALISATION_GRID: usize = 16;

/// The target of a head output conv.
fn head_target(id: LayerId) -> OutputTarget {
    match id {
        LayerId::HeadTaskOut { out, .. } => HEAD_OUTPUT_TARGETS[usize::from(out).min(5)],
        _ => HEAD_OUTPUT_TARGETS[HeadOutput::Heatmap as usize],
    }
}

/// The head's dimensions on the normalisation grid.
fn normalisation_dims(cfg: &ModelConfig) -> HeadDims {
    let h = &cfg.head;
    HeadDims {
        embed: cfg.mfa_embed,
        bev_x: HEAD_NORMALISATION_GRID,
        bev_y: HEAD_NORMALISATION_GRID,
        trunk: h.trunk_channels,
        neck: h.neck_channels,
        shared: h.shared_channels,
        mid: h.task_mid_channels,
        task_classes: h.task_classes,
    }
}

/// Rescales every head output conv per output channel (a data-dependent initialisation in the
/// manner of LSUV): the f64 reference head runs on a fixed input — E channels of
/// `√2·max(0, N(0, 1))` (rms 1, non-negative like `temporal.bev` after reduce_conv's ReLU) on
/// a [`HEAD_NORMALISATION_GRID`]² grid, stream `fork(fnv1a("head-normalisation-input"))` —
/// and channel `k` of `task_heads.{t}.{o}.1`, whose output there has mean `m` and standard
/// deviation `s`, gets weights `·σ/s` and bias `b − (σ/s)(m − b)`: mean `b` (its drawn bias)
/// and standard deviation `σ` ([`HEAD_OUTPUT_TARGETS`]) on that input. On the pipeline's real
/// `temporal.bev` the statistics differ somewhat (docs/head.md lists them).
pub fn normalise_head_outputs(cfg: &ModelConfig, root: &Rng, sd: &mut TensorMap) {
    let d = normalisation_dims(cfg);
    let plane = d.bev_x * d.bev_y;
    let mut rng = root.fork(fnv1a("head-normalisation-input"));
    let bev: Vec<f64> =
        (0..d.embed * plane).map(|_| rng.normal().max(0.0) * std::f64::consts::SQRT_2).collect();
    let out = head(&d, sd, &bev).expect("the synthetic state_dict runs through the reference head");
    let mut first = [0usize; 6];
    for (t, &classes) in d.task_classes.iter().enumerate() {
        for o in HEAD_OUTPUTS {
            let channels = o.channels(classes);
            let data = match o {
                HeadOutput::Reg => &out.reg,
                HeadOutput::Height => &out.height,
                HeadOutput::Dim => &out.dim,
                HeadOutput::Rot => &out.rot,
                HeadOutput::Vel => &out.vel,
                HeadOutput::Heatmap => &out.heatmap,
            };
            let target = HEAD_OUTPUT_TARGETS[o as usize];
            let name = format!("model.head.task_heads.{t}.{}.1", o.name());
            for k in 0..channels {
                let ch = first[o as usize] + k;
                let v = &data[ch * plane..(ch + 1) * plane];
                let m = v.iter().sum::<f64>() / plane as f64;
                let s = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / plane as f64).sqrt();
                let scale = if s > 1e-9 { target.std / s } else { 1.0 };
                let w = &mut sd.get_mut(&format!("{name}.weight")).expect("output conv weight").data;
                let per = w.len() / channels;
                for x in &mut w[k * per..(k + 1) * per] {
                    *x = (*x as f64 * scale) as f32;
                }
                let b = &mut sd.get_mut(&format!("{name}.bias")).expect("output conv bias").data[k];
                *b = (*b as f64 - scale * (m - *b as f64)) as f32;
            }
            first[o as usize] += channels;
        }
    }
}

/// The reference's `sampling_offsets` bias init (CRN-SPEC §5), order (head, modality, point,
/// xy): head h points along (cos, sin)(2πh/heads) scaled so the larger component is 1, times
/// k + 1 cells.
fn offset_init(cfg: &ModelConfig) -> Vec<f32> {
    let mut v = Vec::with_capacity(cfg.mfa_offsets());
    for h in 0..cfg.mfa_heads {
        let a = 2.0 * std::f64::consts::PI * h as f64 / cfg.mfa_heads as f64;
        let (x, y) = (a.cos(), a.sin());
        let norm = x.abs().max(y.abs());
        for _m in 0..MFA_MODALITIES {
            for k in 0..cfg.mfa_points {
                v.push((x / norm * (k + 1) as f64) as f32);
                v.push((y / norm * (k + 1) as f64) as f32);
            }
        }
    }
    v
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
        assert_eq!(sd.len(), expected.len() + 1, "every expected tensor and ref_2d");
        assert_eq!(sd[MFA_REF_2D].shape, vec![1, 1024, 1, 1, 2]);
        // Query 33 = (i 1, j 1) of the 32×32 grid: (1.5 / 32, 1.5 / 32).
        assert_eq!(&sd[MFA_REF_2D].data[66..68], &[1.5 / 32.0, 1.5 / 32.0]);
        let off = &sd["model.fuser.attn_layers.1.sampling_offsets.bias"].data;
        // Head 1 points along +y: (0, 1)·(k + 1) ± 0.5; head 2 along −x.
        let (k, h) = (3, 1);
        let at = ((h * 2) * 4 + k) * 2;
        assert!(off[at].abs() <= 0.5 && (off[at + 1] - 4.0).abs() <= 0.5, "{:?}", &off[at..at + 2]);
        let at = (2 * 2 * 4) * 2;
        assert!((off[at] + 1.0).abs() <= 0.5, "{}", off[at]);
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
    fn ref_2d_is_optional_but_checked() {
        let mut sd = synthetic_state_dict(&TINY, 3);
        let r = check_state_dict(&TINY, &sd);
        assert!(r.is_ok() && r.unexpected.is_empty(), "{r}");
        sd.get_mut(MFA_REF_2D).unwrap().data[7] += 0.01;
        let r = check_state_dict(&TINY, &sd);
        assert_eq!(r.invalid.len(), 1, "{r}");
        assert!(r.invalid[0].1.starts_with("1 values differ"), "{r}");
        sd.insert(MFA_REF_2D.into(), Tensor::zeros(vec![1, 1024, 2]));
        assert_eq!(check_state_dict(&TINY, &sd).misshaped.len(), 1);
        sd.remove(MFA_REF_2D);
        assert!(check_state_dict(&TINY, &sd).is_ok());
        // Not converted: the blob holds two tensors per layer and nothing else.
        let folded = crate::checkpoint::fold(&TINY, &synthetic_state_dict(&TINY, 3)).unwrap();
        assert!(!folded.contains_key(MFA_REF_2D));
        let emb = "model.fuser.positional_encoding.row_embed";
        assert_eq!(folded[&format!("{emb}.bias")].data, vec![0.0; 16]);
        let ln = "model.fuser.norm_layers2.1.weight";
        assert_eq!(folded[ln], synthetic_state_dict(&TINY, 3)[ln]);
    }

    /// Mean and population standard deviation of each `plane`-sized channel of `v`.
    fn channel_stats(v: &[f64], plane: usize) -> Vec<(f64, f64)> {
        v.chunks_exact(plane)
            .map(|c| {
                let m = c.iter().sum::<f64>() / plane as f64;
                (m, (c.iter().map(|x| (x - m).powi(2)).sum::<f64>() / plane as f64).sqrt())
            })
            .collect()
    }

    #[test]
    fn head_outputs_have_their_target_statistics_on_the_normalisation_input() {
        for cfg in [TINY, CRN_R18] {
            let sd = synthetic_state_dict(&cfg, 5);
            let d = normalisation_dims(&cfg);
            let plane = HEAD_NORMALISATION_GRID * HEAD_NORMALISATION_GRID;
            // The same input as `normalise_head_outputs` (same stream).
            let mut rng = Rng::new(5).fork(fnv1a("head-normalisation-input"));
            let bev: Vec<f64> =
                (0..d.embed * plane).map(|_| rng.normal().max(0.0) * std::f64::consts::SQRT_2).collect();
            let out = head(&d, &sd, &bev).unwrap();
            let tensors = [&out.reg, &out.height, &out.dim, &out.rot, &out.vel, &out.heatmap];
            for (o, data) in HEAD_OUTPUTS.iter().zip(tensors) {
                let target = HEAD_OUTPUT_TARGETS[*o as usize];
                let stats = channel_stats(data, plane);
                let channels = match o {
                    HeadOutput::Heatmap => cfg.head.classes(),
                    _ => o.channels(0) * d.task_classes.len(),
                };
                assert_eq!(stats.len(), channels, "{o:?}");
                for (ch, &(m, sd)) in stats.iter().enumerate() {
                    // f32 weights: the rescaled statistics hold to f32 rounding.
                    assert!(
                        (sd - target.std).abs() <= 1e-5 * target.std.max(1.0),
                        "{} {o:?} ch {ch}: std {sd}",
                        cfg.name
                    );
                    let (lo, hi) = target.mean;
                    assert!(m >= lo - 1e-5 && m <= hi + 1e-5, "{} {o:?} ch {ch}: mean {m}", cfg.name);
                }
            }
        }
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
