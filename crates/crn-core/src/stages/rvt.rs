//! Radar-assisted view transformation (CRN-SPEC §3, docs/front-half-rules.md "RVT"), f32.
//!
//! [`Step::RvtBuild`](crate::plan::Step::RvtBuild) ([`build_input`]) forms the
//! ViewAggregation input of one camera without materialising the C×D×H×W outer product:
//! - depth path `I_dep[c][d][w] = Σ_h V[d][h][w]·P[d][h][w]·F[c][h][w]`;
//! - radar path `Fc[c][w] = Σ_h A[h][w]·F[c][h][w]`, `I_rad[c][d][w] = O_R[d][w]·Fc[c][w]`.
//!
//! Both sums start from +0.0 and add their terms in increasing h. V and A are 0/1, so a term
//! with the bit set is exactly `P·F` (resp. `F`) and a term with the bit clear is skipped: for
//! finite inputs this is bit-identical to adding the ±0 product (an accumulator that starts at
//! +0.0 never becomes −0.0), and it keeps a non-finite F outside the mask from turning the sum
//! into NaN. The result is laid out (2C, W, D): rows = w, columns = d, channel c < C is I_dep,
//! c ≥ C is I_rad.
//!
//! [`Step::ViewAgg`](crate::plan::Step::ViewAgg) ([`view_aggregation`]): three 3×3 convs with
//! BN + ReLU (2C → 2C) and a 3×3 out_conv (2C → C, bias), zero padding, ping-ponging between
//! `RvtIn` and `RvtTmp`; the (C, W, D) output is transposed to `rvt.frustum` (C, D, W).
//!
//! In an int8 model: [`crate::stages::rvt_i8`] (`docs/int8-contract.md` §20). For calibration
//! the f32 path hands the two halves of the ViewAggregation input ([`INPUT_HALF_NAMES`]) and
//! the outputs of the three requantized convs to [`Observer::layer_output`].

use crate::arena::{cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::geometry::v_bit;
use crate::kernels::{check_len, Activation};
use crate::pipeline::Observer;
use crate::plan::{mask_words, BufferId};
use crate::stages::image::observe;
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// Calibration keys of the two halves of the ViewAggregation input (`RvtIn`): the depth path
/// `I_dep` (channels `0..C`) and the radar path `I_rad` (`C..2C`).
pub const INPUT_HALF_NAMES: [&str; 2] = ["rvt.input.dep", "rvt.input.rad"];

/// Runs [`build_input`] then [`view_aggregation`] for camera `cam`: reads `CameraContext`,
/// `CameraDepth`, `RadarOccupancy`, `LutVMask`, `LutAMask`; writes `RvtFrustum` (C × D × W).
/// In an int8 model (the ViewAggregation layers are int8): [`crate::stages::rvt_i8::run`].
pub fn run(
    cfg: &ModelConfig,
    w: &ModelWeights,
    cam: usize,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    if w.layer(LayerId::ViewAggReduce)?.q.is_some() {
        return crate::stages::rvt_i8::run(cfg, w, cam, arena, obs);
    }
    build_input(cfg, cam, arena)?;
    // The ViewAggregation input is a stored tensor (f16 model: rounded once, after its sums).
    let input = arena.f32(BufferId::RvtIn)?;
    w.narrow(input);
    if obs.wants_layers() {
        let (dep, rad) = input.split_at(input.len() / 2);
        obs.layer_output(INPUT_HALF_NAMES[0], dep);
        obs.layer_output(INPUT_HALF_NAMES[1], rad);
    }
    view_aggregation(cfg, w, arena, obs)
}

/// The inputs of camera `cam`'s RVT, cast from the arena views of `CameraContext`,
/// `CameraDepth`, `RadarOccupancy`, `LutVMask`, `LutAMask` (in that order) and checked: F, P,
/// O_R and the camera's V and A mask words.
pub(crate) struct RvtInputs<'a> {
    pub(crate) context: &'a [f32],
    pub(crate) depth: &'a [f32],
    pub(crate) occupancy: &'a [f32],
    pub(crate) v_mask: &'a [u32],
    pub(crate) a_mask: &'a [u32],
}

impl<'a> RvtInputs<'a> {
    pub(crate) fn new(cfg: &ModelConfig, cam: usize, views: [&'a mut [u8]; 5]) -> Result<Self> {
        if cam >= cfg.cameras {
            return Err(Error::ShapeMismatch { expected: cfg.cameras, got: cam });
        }
        let (cn, dn, hn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
        let [ctx_b, depth_b, occ_b, v_b, a_b] = views;
        let context: &[f32] = cast_mut(ctx_b)?;
        let depth: &[f32] = cast_mut(depth_b)?;
        let occupancy: &[f32] = cast_mut(occ_b)?;
        let v_all: &[u32] = cast_mut(v_b)?;
        let a_all: &[u32] = cast_mut(a_b)?;
        check_len(cn * hn * wn, context.len())?;
        check_len(dn * hn * wn, depth.len())?;
        check_len(dn * wn, occupancy.len())?;
        let (vw, aw) = (mask_words(dn * hn * wn), mask_words(hn * wn));
        let v_mask = v_all.get(cam * vw..(cam + 1) * vw).ok_or(Error::LutMissing)?;
        let a_mask = a_all.get(cam * aw..(cam + 1) * aw).ok_or(Error::LutMissing)?;
        Ok(RvtInputs { context, depth, occupancy, v_mask, a_mask })
    }
}

/// [`Step::RvtBuild`](crate::plan::Step::RvtBuild): writes the ViewAggregation input `RvtIn`
/// (2C × W × D) of camera `cam` from F = `CameraContext`, P = `CameraDepth`,
/// O_R = `RadarOccupancy` and the camera's V and A masks.
pub fn build_input(cfg: &ModelConfig, cam: usize, arena: &mut Arena) -> Result<()> {
    let (cn, dn, hn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let [ctx_b, depth_b, occ_b, v_b, a_b, out_b] = arena.views([
        BufferId::CameraContext,
        BufferId::CameraDepth,
        BufferId::RadarOccupancy,
        BufferId::LutVMask,
        BufferId::LutAMask,
        BufferId::RvtIn,
    ])?;
    let RvtInputs { context, depth, occupancy, v_mask, a_mask } =
        RvtInputs::new(cfg, cam, [ctx_b, depth_b, occ_b, v_b, a_b])?;
    let out: &mut [f32] = cast_mut(out_b)?;
    check_len(2 * cn * wn * dn, out.len())?;
    let (dep, rad) = out.split_at_mut(cn * wn * dn);

    // Depth path. Loops (w, d, h, c): each output element (c, w, d) receives its terms in
    // increasing h, and each V bit and P value is read once.
    dep.fill(0.0);
    for w in 0..wn {
        for d in 0..dn {
            for h in 0..hn {
                let point = (d * hn + h) * wn + w;
                if !v_bit(v_mask, point) {
                    continue;
                }
                let p = depth[point];
                for c in 0..cn {
                    dep[(c * wn + w) * dn + d] += p * context[(c * hn + h) * wn + w];
                }
            }
        }
    }
    // Radar path: height-collapsed context of the masked rows, times the occupancy.
    for c in 0..cn {
        for w in 0..wn {
            let mut collapsed = 0.0f32;
            for h in 0..hn {
                if v_bit(a_mask, h * wn + w) {
                    collapsed += context[(c * hn + h) * wn + w];
                }
            }
            let row = &mut rad[(c * wn + w) * dn..(c * wn + w + 1) * dn];
            for (d, r) in row.iter_mut().enumerate() {
                *r = occupancy[d * wn + w] * collapsed;
            }
        }
    }
    Ok(())
}

/// [`Step::ViewAgg`](crate::plan::Step::ViewAgg): ViewAggregation on `RvtIn` (2C × W × D,
/// overwritten), then the transpose of its (C, W, D) output into `RvtFrustum` (C × D × W).
/// The three requantized convs' outputs go to [`Observer::layer_output`] (calibration).
pub fn view_aggregation(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    let (cn, dn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_w());
    let hw = (wn, dn);
    let [input, tmp, frustum] = arena.f32s([BufferId::RvtIn, BufferId::RvtTmp, BufferId::RvtFrustum])?;
    check_len(2 * cn * wn * dn, input.len())?;
    check_len(cn * dn * wn, frustum.len())?;
    w.layer(LayerId::ViewAggReduce)?.run_conv(input, wn, dn, Activation::Relu, tmp, hw)?;
    observe(cfg, obs, LayerId::ViewAggReduce, false, tmp);
    w.layer(LayerId::ViewAggConv { i: 0 })?.run_conv(tmp, wn, dn, Activation::Relu, input, hw)?;
    observe(cfg, obs, LayerId::ViewAggConv { i: 0 }, false, input);
    w.layer(LayerId::ViewAggConv { i: 1 })?.run_conv(input, wn, dn, Activation::Relu, tmp, hw)?;
    observe(cfg, obs, LayerId::ViewAggConv { i: 1 }, false, tmp);
    // out_conv writes its C channels into the front of RvtIn (free again after conv 0).
    let out = &mut input[..cn * wn * dn];
    w.layer(LayerId::ViewAggOut)?.run_conv(tmp, wn, dn, Activation::None, out, hw)?;
    for c in 0..cn {
        for d in 0..dn {
            for x in 0..wn {
                frustum[(c * dn + d) * wn + x] = out[(c * wn + x) * dn + d];
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TINY;
    use crate::geometry::build_luts;
    use crate::geometry::test_support::*;
    use crate::kernels::conv2d::{conv2d_spec, Conv2d};
    use crate::kernels::Padding;
    use std::vec::Vec;

    struct Inputs {
        context: Vec<f32>,
        depth: Vec<f32>,
        occupancy: Vec<f32>,
    }

    /// Writes pseudo-random F, P, O_R (P and O_R in [0, 1)) into the arena.
    fn fill_inputs(cfg: &ModelConfig, arena: &mut Arena, seed: u64) -> Inputs {
        let mut rng = Lcg(seed);
        let (c, d, px) = (cfg.context_channels, cfg.depth_bins, cfg.feat_pixels());
        let inputs = Inputs {
            context: rng.vec(c * px, 2.0),
            depth: rng.vec(d * px, 1.0).iter().map(|v| v.abs()).collect(),
            occupancy: rng.vec(d * cfg.feat_w(), 1.0).iter().map(|v| v.abs()).collect(),
        };
        let [f, p, o] =
            arena.f32s([BufferId::CameraContext, BufferId::CameraDepth, BufferId::RadarOccupancy]).unwrap();
        f.copy_from_slice(&inputs.context);
        p.copy_from_slice(&inputs.depth);
        o.copy_from_slice(&inputs.occupancy);
        inputs
    }

    /// The definition, term by term with the 0/1 masks as factors:
    /// returns `[c][w][d]` nested vectors for I_dep and I_rad.
    #[allow(clippy::type_complexity)]
    fn naive(
        cfg: &ModelConfig,
        x: &Inputs,
        v: impl Fn(usize, usize, usize) -> bool,
        a: impl Fn(usize, usize) -> bool,
    ) -> (Vec<Vec<Vec<f32>>>, Vec<Vec<Vec<f32>>>) {
        let (cn, dn, hn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
        let f = |c: usize, h: usize, w: usize| x.context[(c * hn + h) * wn + w];
        let p = |d: usize, h: usize, w: usize| x.depth[(d * hn + h) * wn + w];
        let one = |b: bool| if b { 1.0f32 } else { 0.0 };
        let mut dep = std::vec![std::vec![std::vec![0.0f32; dn]; wn]; cn];
        let mut rad = dep.clone();
        for c in 0..cn {
            for w in 0..wn {
                let mut fc = 0.0f32;
                for h in 0..hn {
                    fc += one(a(h, w)) * f(c, h, w);
                }
                for d in 0..dn {
                    let mut s = 0.0f32;
                    for h in 0..hn {
                        s += one(v(d, h, w)) * p(d, h, w) * f(c, h, w);
                    }
                    dep[c][w][d] = s;
                    rad[c][w][d] = x.occupancy[d * wn + w] * fc;
                }
            }
        }
        (dep, rad)
    }

    fn check_layout(cfg: &ModelConfig, got: &[f32], dep: &[Vec<Vec<f32>>], rad: &[Vec<Vec<f32>>]) {
        let (cn, dn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_w());
        assert_eq!(got.len(), 2 * cn * wn * dn);
        for c in 0..cn {
            for w in 0..wn {
                for d in 0..dn {
                    // (2C, W, D): rows = w, columns = d; radar channels after the C depth ones.
                    let i_dep = got[(c * wn + w) * dn + d];
                    let i_rad = got[((cn + c) * wn + w) * dn + d];
                    assert_eq!(i_dep.to_bits(), dep[c][w][d].to_bits(), "dep {c} {w} {d}");
                    assert_eq!(i_rad.to_bits(), rad[c][w][d].to_bits(), "rad {c} {w} {d}");
                }
            }
        }
    }

    #[test]
    fn input_matches_the_definition_with_hand_masks() {
        // MICRO masks (derived in geometry::tests::micro_tables_by_hand):
        // camera 0: V = 1 except (d = 1, h = 0); A = 1 everywhere;
        // camera 1: V = 1 only for h = 1; A(h = 0) = 0, A(h = 1) = 1.
        let cfg = &MICRO;
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        let hand_v =
            [|d: usize, h: usize, _w: usize| !(d == 1 && h == 0), |_d: usize, h: usize, _w: usize| h == 1];
        let hand_a = [|_h: usize, _w: usize| true, |h: usize, _w: usize| h == 1];
        for cam in 0..2 {
            let x = fill_inputs(cfg, &mut arena, 100 + cam as u64);
            build_input(cfg, cam, &mut arena).unwrap();
            let (dep, rad) = naive(cfg, &x, hand_v[cam], hand_a[cam]);
            let got = arena.f32(BufferId::RvtIn).unwrap().to_vec();
            check_layout(cfg, &got, &dep, &rad);
            // Hand check of one element: camera 1, c = 0, w = 2, d = 0 sums only h = 1.
            if cam == 1 {
                let wn = cfg.feat_w();
                let want = x.depth[wn + 2] * x.context[wn + 2];
                assert_eq!(got[2 * cfg.depth_bins], want);
                // I_rad: O_R[0][2]·F[0][1][2] (row 0 masked out by A).
                let rad0 = got[(cfg.context_channels * wn + 2) * cfg.depth_bins];
                assert_eq!(rad0, x.occupancy[2] * x.context[wn + 2]);
            }
        }
        assert!(build_input(cfg, 2, &mut arena).is_err());
    }

    #[test]
    fn input_matches_the_definition_on_tiny() {
        // Level camera of geometry::tests::tiny_masks_by_hand: rows masked from d = 4.4 m
        // (h = 0) and 12.4 m (h = 1, 3).
        let cfg = &TINY;
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        let calib = [level_camera(175.0, 83.0, [1.5, 0.0, 1.0]); 6];
        build_luts(cfg, &calib, &mut arena).unwrap();
        let bins = [3, 13, 14, 13];
        let x = fill_inputs(cfg, &mut arena, 9);
        build_input(cfg, 3, &mut arena).unwrap();
        let (dep, rad) = naive(cfg, &x, |d, h, _| d < bins[h], |_, _| true);
        let got = arena.f32(BufferId::RvtIn).unwrap().to_vec();
        check_layout(cfg, &got, &dep, &rad);
    }

    #[test]
    fn view_aggregation_is_the_four_convs_then_a_transpose() {
        let cfg = &TINY;
        let store = weight_storage(cfg, 21);
        let w = weights(cfg, &store);
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        let calib = [level_camera(175.0, 83.0, [1.5, 0.0, 1.0]); 6];
        build_luts(cfg, &calib, &mut arena).unwrap();
        fill_inputs(cfg, &mut arena, 4);
        build_input(cfg, 0, &mut arena).unwrap();
        let agg_in = arena.f32(BufferId::RvtIn).unwrap().to_vec();
        view_aggregation(cfg, &w, &mut arena, &mut crate::pipeline::NoObserver).unwrap();
        let frustum = arena.f32(BufferId::RvtFrustum).unwrap().to_vec();

        let (cn, dn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_w());
        let conv = |id: LayerId, x: &[f32], act: Activation| -> Vec<f32> {
            let l = w.layer(id).unwrap();
            let p = Conv2d {
                in_ch: l.in_ch,
                in_h: wn,
                in_w: dn,
                out_ch: l.out_ch,
                k: 3,
                stride: 1,
                pad: 1,
                mode: Padding::Zeros,
                act,
            };
            let mut out = std::vec![0.0; l.out_ch * wn * dn];
            conv2d_spec(&p, x, l.weight.as_f32().unwrap(), l.bias.as_f32().unwrap(), &mut out).unwrap();
            out
        };
        let y = conv(LayerId::ViewAggReduce, &agg_in, Activation::Relu);
        let y = conv(LayerId::ViewAggConv { i: 0 }, &y, Activation::Relu);
        let y = conv(LayerId::ViewAggConv { i: 1 }, &y, Activation::Relu);
        let y = conv(LayerId::ViewAggOut, &y, Activation::None);
        for c in 0..cn {
            for d in 0..dn {
                for x in 0..wn {
                    assert_eq!(frustum[(c * dn + d) * wn + x].to_bits(), y[(c * wn + x) * dn + d].to_bits());
                }
            }
        }
        assert!(frustum.iter().all(|v| v.is_finite()));
        assert!(frustum.iter().any(|v| v.abs() > 0.1));
        // run = build_input + view_aggregation. RvtTmp may share bytes with the RvtBuild
        // inputs (not alive at ViewAgg), so they are written again first.
        fill_inputs(cfg, &mut arena, 4);
        run(cfg, &w, 0, &mut arena, &mut crate::pipeline::NoObserver).unwrap();
        let again = arena.f32(BufferId::RvtFrustum).unwrap().to_vec();
        assert!(again == frustum, "run differs from build_input + view_aggregation");
    }
}
