//! Temporal fusion (CRN-SPEC §6, §12.5; docs/temporal.md), f32.
//!
//! `temporal.bev` (E × Y × X) = reduce_conv(concat[t, t−1, t−2, t−3]) with reduce_conv =
//! Conv3x3(S·E → E, no bias) + BN(1e-5) + ReLU (BN folded into the conv by the converter).
//! Frame k of the stack (k = 0..S) is the MFA output of sequence frame `max(i − stride·k, 0)`
//! ([`past_index`]), i = frames since the sequence started: at a sequence start the frames
//! repeat, as in the reference (its indices are clamped to the first frame of the scene).
//!
//! Two modes ([`TemporalMode`]; not part of the weight fingerprint):
//! - **Exact** (§6): per camera, the frame-local pre-pooling features `[rvt.frustum |
//!   radar.context]` (and, for sparse MFA, the column confidences `p_img`, `O_R` of
//!   `stages::pool`) are cached in a ring of `stride·(S−1) + 1` frames. Each past frame is
//!   re-pooled into the *current* ego frame through a lookup table built from camera →
//!   current ego = global→ego_now · ego_past→global · sensor→ego ([`build_past_lut`]), then MFA
//!   runs on it (`stages::mfa::run`, dense or sparse) and its output is stacked. The cached
//!   features were computed with the validity mask V of their own ego frame, while the
//!   reference computes V in the key ego frame; the two are identical when the ego motion
//!   keeps z, roll and pitch (planar motion), which the synthetic sequence does.
//! - **Streaming** (§12.5): each frame's `mfa.out` is cached in a ring of `stride·(S−1)`
//!   frames with its pose, and a past output is warped into the current ego frame
//!   ([`warp`]): the centre of current cell (iy, ix), `x = bev_min + (ix + ½)·cell` (likewise
//!   y, z = 0, §4's grid), is mapped into the past ego frame, `f = (x_past − bev_min)/cell − ½`
//!   gives continuous cell coordinates (cell centres at integers), and the value is the
//!   bilinear interpolation of the four neighbours `floor(f)`, `floor(f) + 1` with weights
//!   `(1−l)`, `l`; neighbours outside the grid contribute 0 (grid_sample zeros padding with
//!   align_corners = False). The weights are computed in f64 and rounded to f32; the sum runs
//!   corners (y0,x0), (y0,x1), (y1,x0), (y1,x1) in that order, skipping outside corners.
//!   In an int8 model the ring holds the stack's int8 codes and the warp is integer
//!   (`docs/int8-contract.md` §14, [`warp_i8`]): `f` in Q.8 cells, the corners and Q0.16
//!   weights of `quant::sampling::corners_q8` (§8), one rounding onto the same grid.

use crate::arena::{cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::geometry::{self, invert4, mul4, mul4v, v_bit};
use crate::input::{CameraCalib, EgoPose};
use crate::kernels::{check_len, Activation, Elem};
use crate::pipeline::Observer;
use crate::plan::{mask_words, BufferId, DType};
use crate::quant::pool::PoolQ;
use crate::quant::sampling::corners_q8;
use crate::quant::QParams;
use crate::stages::pool;
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// How past frames enter the temporal stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum TemporalMode {
    /// Re-pool cached frustum features into the current ego frame and rerun MFA (§6).
    Exact,
    /// Warp cached MFA outputs into the current ego frame (§12.5, approximate).
    Streaming,
}

/// Temporal fusion settings (one field of [`ModelConfig`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TemporalConfig {
    /// Frames S in the stack, the current one included (4 in the reference).
    pub frames: usize,
    /// Sequence frames between two stacked frames (reference: keyframe indices −2, −4, −6 →
    /// 2 for CRN-R18; 1 for TINY to keep the firmware arena small).
    pub keyframe_stride: usize,
    /// Exact or streaming. Not part of the fingerprint.
    pub mode: TemporalMode,
}

/// Largest S.
pub const MAX_TEMPORAL_FRAMES: usize = 8;
/// Largest `stride·(S−1) + 1` (frames kept in a ring, the current one included).
pub const MAX_TEMPORAL_SLOTS: usize = 8;

impl TemporalConfig {
    /// Past frames a ring must reach back: `stride·(S−1)`.
    pub const fn reach(&self) -> usize {
        self.keyframe_stride * self.frames.saturating_sub(1)
    }
    /// Frames of the exact-mode feature ring (the current frame included): `reach + 1`.
    pub const fn exact_slots(&self) -> usize {
        self.reach() + 1
    }
    /// Frames of the streaming-mode output ring (past frames only): `reach`.
    pub const fn streaming_slots(&self) -> usize {
        self.reach()
    }
    /// True when the settings are usable: 1 ≤ S ≤ [`MAX_TEMPORAL_FRAMES`], stride ≥ 1, ring
    /// within [`MAX_TEMPORAL_SLOTS`].
    pub const fn is_valid(&self) -> bool {
        self.frames >= 1
            && self.frames <= MAX_TEMPORAL_FRAMES
            && self.keyframe_stride >= 1
            && self.keyframe_stride <= MAX_TEMPORAL_SLOTS
            && self.exact_slots() <= MAX_TEMPORAL_SLOTS
    }
}

/// The reference setting: S = 4, stride 2 (keyframes −2, −4, −6), exact mode.
pub const TEMPORAL_R18: TemporalConfig =
    TemporalConfig { frames: 4, keyframe_stride: 2, mode: TemporalMode::Exact };
/// TINY: S = 4, stride 1, exact mode.
pub const TEMPORAL_TINY: TemporalConfig =
    TemporalConfig { frames: 4, keyframe_stride: 1, mode: TemporalMode::Exact };

/// What the temporal stage did for one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct TemporalDiag {
    /// Index of the frame in its sequence (0 = sequence start).
    pub sequence_frame: u32,
    /// Sequence frame of each stack entry (entry 0 is the frame itself; unused entries 0).
    pub stacked: [u32; MAX_TEMPORAL_FRAMES],
    /// Past entries computed (re-pooled + MFA, or warped) rather than copied from a repeat.
    pub recomputed: u8,
}

/// Sequence frame of stack entry `k` at sequence frame `frame`: `max(frame − stride·k, 0)`.
pub const fn past_index(cfg: &ModelConfig, frame: usize, k: usize) -> usize {
    frame.saturating_sub(cfg.temporal.keyframe_stride * k)
}

/// Multiply-accumulates of the temporal stage proper (the reduce conv):
/// `9 · S·E · E · Y · X`. Exact mode additionally runs S − 1 pooling + MFA passes per frame
/// once the sequence is S frames old (fewer at a sequence start: repeated frames are copied);
/// count those as `(S − 1) ·` the MFA stage's cost.
pub const fn macs(cfg: &ModelConfig) -> u64 {
    let e = cfg.mfa_embed as u64;
    9 * (cfg.temporal.frames as u64 * e) * e * cfg.bev_cells() as u64
}

/// Validates a pose (finite, last row exactly 0 0 0 1, invertible) and returns its inverse
/// (global → ego).
pub fn check_pose(pose: &EgoPose) -> Result<EgoPose> {
    if !pose.iter().flatten().all(|v| v.is_finite()) || pose[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::EgoPoseInvalid);
    }
    invert4(pose).ok_or(Error::EgoPoseInvalid)
}

/// `global→ego_now · ego_past→global`: maps past-ego points into the current ego frame.
pub fn past_to_now(now_inv: &EgoPose, past: &EgoPose) -> EgoPose {
    mul4(now_inv, past)
}

/// Elements of one ring frame of the exact feature ring: N · 2C · D · W.
const fn feature_frame_len(cfg: &ModelConfig) -> usize {
    cfg.cameras * 2 * cfg.context_channels * cfg.frustum_columns()
}

/// True when the plan stores the feature ring in two bytes per value (the f16 plan,
/// `plan::buffers_for`).
fn ring_is_f16(arena: &Arena) -> bool {
    arena.plan().get(BufferId::TemporalRingFeatures).spec.dtype == DType::U16
}

/// True when the plan stores the temporal stack in two bytes per value (the f16 plan).
fn stack_is_f16(arena: &Arena) -> bool {
    arena.plan().get(BufferId::TemporalStack).spec.dtype == DType::U16
}

/// Sums the columns of one ring frame (any stored element, read as f32 exactly) into the
/// `2C` planes of `bev` through the past table, then scales every cell by its reciprocal:
/// `stages::pool`'s order (camera 0..N, d, w) and rounding.
fn pool_frame<T: Elem>(
    cfg: &ModelConfig,
    cell_all: &[i32],
    recip: &[f32],
    frame: &[T],
    bev: &mut [f32],
) -> Result<()> {
    let (cn, cols, cells, n) = (cfg.context_channels, cfg.frustum_columns(), cfg.bev_cells(), cfg.cameras);
    check_len(2 * cn * cells, bev.len())?;
    check_len(n * cols, cell_all.len())?;
    check_len(cells, recip.len())?;
    check_len(n * 2 * cn * cols, frame.len())?;
    if cell_all.iter().any(|&c| c < -1 || c >= cells as i32) {
        return Err(Error::LutMissing);
    }
    bev.fill(0.0);
    for (lut, features) in cell_all.chunks_exact(cols).zip(frame.chunks_exact(2 * cn * cols)) {
        for (bev_plane, plane) in bev.chunks_exact_mut(cells).zip(features.chunks_exact(cols)) {
            for (&entry, &value) in lut.iter().zip(plane) {
                if let Ok(cell) = usize::try_from(entry) {
                    if let Some(sum) = bev_plane.get_mut(cell) {
                        *sum += value.f32();
                    }
                }
            }
        }
    }
    for plane in bev.chunks_exact_mut(cells) {
        for (v, &r) in plane.iter_mut().zip(recip) {
            *v *= r;
        }
    }
    Ok(())
}

/// Exact mode, after camera `cam`'s RVT: copies `[rvt.frustum | radar.context]` (and for sparse
/// MFA the column confidences `p_img = max_h V·P`, `O_R`) into ring frame `slot`.
///
/// In an int8 model (`pool` given) the ring is i8: the columns quantized as the pooling
/// quantizes them ([`pool::quantize_columns`]), so a re-pooled frame adds the same terms. In an
/// f16 model it holds the f16 values in two bytes each (exact: they are f16 values already).
pub fn store_features(
    cfg: &ModelConfig,
    pool_q: Option<&PoolQ>,
    slot: usize,
    cam: usize,
    arena: &mut Arena,
) -> Result<()> {
    let cols = cfg.frustum_columns();
    let cn = cfg.context_channels;
    let per_cam = 2 * cn * cols;
    let f16_ring = ring_is_f16(arena);
    {
        let [ring_b, frustum_b, radar_b] =
            arena.views([BufferId::TemporalRingFeatures, BufferId::RvtFrustum, BufferId::RadarContext])?;
        let (frustum, radar): (&[f32], &[f32]) = (cast_mut(frustum_b)?, cast_mut(radar_b)?);
        check_len(cn * cols, frustum.len())?;
        check_len(cn * cols, radar.len())?;
        let total = cfg.temporal.exact_slots() * feature_frame_len(cfg);
        let start = slot * feature_frame_len(cfg) + cam * per_cam;
        let range = start..start + per_cam;
        let missing = Error::ShapeMismatch { expected: 0, got: slot };
        match pool_q {
            Some(q) => {
                let ring: &mut [i8] = cast_mut(ring_b)?;
                check_len(total, ring.len())?;
                pool::quantize_columns(q, frustum, radar, ring.get_mut(range).ok_or(missing)?)?;
            }
            None if f16_ring => {
                // f16 model: the columns are f16 values already (one rounding per stored
                // value), so the 2-byte store is exact.
                let ring: &mut [half::f16] = cast_mut(ring_b)?;
                check_len(total, ring.len())?;
                let (a, b) = ring.get_mut(range).ok_or(missing)?.split_at_mut(cn * cols);
                for (d, &v) in a.iter_mut().zip(frustum).chain(b.iter_mut().zip(radar)) {
                    *d = half::f16::from_f32(v);
                }
            }
            None => {
                let ring: &mut [f32] = cast_mut(ring_b)?;
                check_len(total, ring.len())?;
                let (a, b) = ring.get_mut(range).ok_or(missing)?.split_at_mut(cn * cols);
                a.copy_from_slice(frustum);
                b.copy_from_slice(radar);
            }
        }
    }
    if !cfg.mfa_sparse() {
        return Ok(());
    }
    let (dn, hn, wn) = (cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let [ring_b, v_b, depth_b, occ_b] = arena.views([
        BufferId::TemporalRingConf,
        BufferId::LutVMask,
        BufferId::CameraDepth,
        BufferId::RadarOccupancy,
    ])?;
    let ring: &mut [f32] = cast_mut(ring_b)?;
    let v_all: &[u32] = cast_mut(v_b)?;
    let depth: &[f32] = cast_mut(depth_b)?;
    let occupancy: &[f32] = cast_mut(occ_b)?;
    check_len(cfg.temporal.exact_slots() * cfg.cameras * 2 * cols, ring.len())?;
    check_len(dn * hn * wn, depth.len())?;
    check_len(cols, occupancy.len())?;
    let vw = mask_words(dn * hn * wn);
    let v_mask = v_all.get(cam * vw..(cam + 1) * vw).ok_or(Error::LutMissing)?;
    let start = (slot * cfg.cameras + cam) * 2 * cols;
    let dst = ring.get_mut(start..start + 2 * cols).ok_or(Error::ShapeMismatch { expected: 0, got: slot })?;
    let (p_dst, o_dst) = dst.split_at_mut(cols);
    for d in 0..dn {
        for w in 0..wn {
            // Same rule as `pool::accumulate_confidence`: from +0.0, increasing h.
            let mut p_img = 0.0f32;
            for h in 0..hn {
                let point = (d * hn + h) * wn + w;
                if v_bit(v_mask, point) && depth[point] > p_img {
                    p_img = depth[point];
                }
            }
            p_dst[d * wn + w] = p_img;
        }
    }
    o_dst.copy_from_slice(occupancy);
    Ok(())
}

/// [`Step::TemporalLut`](crate::plan::Step::TemporalLut): the past frame's pooling table into
/// the current ego frame (`TemporalLutCell`, `TemporalLutCount`, `TemporalLutRecip`).
pub fn build_past_lut(
    cfg: &ModelConfig,
    calib: &[CameraCalib],
    past_to_now: &[EgoPose],
    rule: geometry::GeometryRule,
    arena: &mut Arena,
) -> Result<geometry::LutStats> {
    let [cell_b, count_b, recip_b] =
        arena.views([BufferId::TemporalLutCell, BufferId::TemporalLutCount, BufferId::TemporalLutRecip])?;
    let cells: &mut [i32] = cast_mut(cell_b)?;
    let count: &mut [u32] = cast_mut(count_b)?;
    let recip: &mut [f32] = cast_mut(recip_b)?;
    geometry::build_past_cells(cfg, calib, past_to_now, rule, cells, count, recip)
}

/// [`Step::TemporalPool`](crate::plan::Step::TemporalPool): pools ring frame `slot` through the
/// past table into `pool.bev` (and for sparse MFA `pool.confidence`), with the summation order
/// and rounding of `stages::pool` (camera 0..N, then d, then w; sum × f32 reciprocal).
///
/// int8 model (`pool_q` given): the i8 ring frame's terms are summed in i32 and averaged as
/// `stages::pool::finish_i8` does, with the past table's counts.
pub fn pool_past(cfg: &ModelConfig, pool_q: Option<&PoolQ>, slot: usize, arena: &mut Arena) -> Result<()> {
    let (cols, cells, n) = (cfg.frustum_columns(), cfg.bev_cells(), cfg.cameras);
    if let Some(q) = pool_q {
        let [bev_b, cell_b, count_b, ring_b] = arena.views([
            BufferId::Bev,
            BufferId::TemporalLutCell,
            BufferId::TemporalLutCount,
            BufferId::TemporalRingFeatures,
        ])?;
        let sums: &mut [i32] = cast_mut(bev_b)?;
        let ring: &[i8] = cast_mut(ring_b)?;
        let frame_len = feature_frame_len(cfg);
        let frame = ring
            .get(slot * frame_len..(slot + 1) * frame_len)
            .ok_or(Error::ShapeMismatch { expected: cfg.temporal.exact_slots(), got: slot })?;
        sums.fill(0);
        pool::accumulate_frame_i8(cfg, q, cast_mut(cell_b)?, frame, sums)?;
        pool::finish_sums_i8(cfg, q, cast_mut(count_b)?, sums)?;
    } else {
        let f16_ring = ring_is_f16(arena);
        let [bev_b, cell_b, recip_b, ring_b] = arena.views([
            BufferId::Bev,
            BufferId::TemporalLutCell,
            BufferId::TemporalLutRecip,
            BufferId::TemporalRingFeatures,
        ])?;
        let bev: &mut [f32] = cast_mut(bev_b)?;
        let cell_all: &[i32] = cast_mut(cell_b)?;
        let recip: &[f32] = cast_mut(recip_b)?;
        let frame_len = feature_frame_len(cfg);
        let bad_slot = Error::ShapeMismatch { expected: cfg.temporal.exact_slots(), got: slot };
        let frame = slot * frame_len..(slot + 1) * frame_len;
        if f16_ring {
            let ring: &[half::f16] = cast_mut(ring_b)?;
            pool_frame(cfg, cell_all, recip, ring.get(frame).ok_or(bad_slot)?, bev)?;
        } else {
            let ring: &[f32] = cast_mut(ring_b)?;
            pool_frame(cfg, cell_all, recip, ring.get(frame).ok_or(bad_slot)?, bev)?;
        }
    }
    if !cfg.mfa_sparse() {
        return Ok(());
    }
    let [img_b, rad_b, out_b, cell_b, count_b, recip_b, ring_b] = arena.views([
        BufferId::PoolConfImg,
        BufferId::PoolConfRad,
        BufferId::PoolConfidence,
        BufferId::TemporalLutCell,
        BufferId::TemporalLutCount,
        BufferId::TemporalLutRecip,
        BufferId::TemporalRingConf,
    ])?;
    let conf_img: &mut [f32] = cast_mut(img_b)?;
    let conf_rad: &mut [f32] = cast_mut(rad_b)?;
    let out: &mut [f32] = cast_mut(out_b)?;
    let cell_all: &[i32] = cast_mut(cell_b)?;
    let count: &[u32] = cast_mut(count_b)?;
    let recip: &[f32] = cast_mut(recip_b)?;
    let ring: &[f32] = cast_mut(ring_b)?;
    for v in [conf_img.len(), conf_rad.len(), out.len(), count.len(), recip.len()] {
        check_len(cells, v)?;
    }
    let frame_len = n * 2 * cols;
    let frame = ring
        .get(slot * frame_len..(slot + 1) * frame_len)
        .ok_or(Error::ShapeMismatch { expected: cfg.temporal.exact_slots(), got: slot })?;
    conf_img.fill(0.0);
    conf_rad.fill(0.0);
    for (lut, conf) in cell_all.chunks_exact(cols).zip(frame.chunks_exact(2 * cols)) {
        let (p_img, o_rad) = conf.split_at(cols);
        for ((&entry, &p), &o) in lut.iter().zip(p_img).zip(o_rad) {
            let Ok(cell) = usize::try_from(entry) else { continue };
            if let (Some(a), Some(b)) = (conf_img.get_mut(cell), conf_rad.get_mut(cell)) {
                *a += p;
                *b += o;
            }
        }
    }
    crate::stages::pool::confidence_from_sums(conf_img, conf_rad, count, recip, out);
    Ok(())
}

/// The stack's quantization in an int8 model: the reduce_conv's input parameters (`None`
/// when the reduce_conv is a float layer, then the stack is f32).
pub fn stack_q(w: &ModelWeights) -> Result<Option<QParams>> {
    Ok(w.layer(LayerId::TemporalReduce)?.q.as_ref().map(|q| q.input))
}

/// [`Step::TemporalStack`](crate::plan::Step::TemporalStack): `mfa.out` → stack entry `k`
/// (int8 model: the int8 MFA's codes are copied, they are on the stack's grid
/// ([`crate::stages::mfa_i8::output_q`]); an f16 MFA's values are quantized with [`stack_q`],
/// §14).
pub fn stack_mfa(cfg: &ModelConfig, w: &ModelWeights, k: usize, arena: &mut Arena) -> Result<()> {
    let len = cfg.mfa_embed * cfg.bev_cells();
    let f16_stack = stack_is_f16(arena);
    let [stack_b, mfa_b] = arena.views([BufferId::TemporalStack, BufferId::MfaOut])?;
    let range = k * len..(k + 1) * len;
    if crate::stages::mfa_i8::is_int8(w) {
        crate::stages::mfa_i8::output_q(cfg, w)?;
        let stack: &mut [i8] = cast_mut(stack_b)?;
        let mfa: &[i8] = cast_mut(mfa_b)?;
        check_len(len, mfa.len())?;
        let dst = stack.get_mut(range).ok_or(Error::ShapeMismatch { expected: 0, got: k })?;
        dst.copy_from_slice(mfa);
        return Ok(());
    }
    let mfa: &[f32] = cast_mut(mfa_b)?;
    check_len(len, mfa.len())?;
    match stack_q(w)? {
        Some(q) => {
            let stack: &mut [i8] = cast_mut(stack_b)?;
            let dst = stack.get_mut(range).ok_or(Error::ShapeMismatch { expected: 0, got: k })?;
            crate::stages::head::quantize_into(mfa, q, dst)?;
        }
        None if f16_stack => {
            // f16 model: `mfa.out` holds f16 values, so the 2-byte store is exact.
            let stack: &mut [half::f16] = cast_mut(stack_b)?;
            let dst = stack.get_mut(range).ok_or(Error::ShapeMismatch { expected: 0, got: k })?;
            for (d, &v) in dst.iter_mut().zip(mfa) {
                *d = half::f16::from_f32(v);
            }
        }
        None => {
            let stack: &mut [f32] = cast_mut(stack_b)?;
            let dst = stack.get_mut(range).ok_or(Error::ShapeMismatch { expected: 0, got: k })?;
            dst.copy_from_slice(mfa);
        }
    }
    Ok(())
}

/// Stack entry `from` → entry `to` (a repeated frame), in the stack's element type.
pub fn copy_stack(cfg: &ModelConfig, from: usize, to: usize, arena: &mut Arena) -> Result<()> {
    let len = cfg.mfa_embed * cfg.bev_cells();
    let frames = cfg.temporal.frames;
    let [stack] = arena.views([BufferId::TemporalStack])?;
    if from >= frames || to >= frames {
        return Err(Error::ShapeMismatch { expected: frames, got: from.max(to) });
    }
    // Bytes per element: 4 (f32), 2 (f16) or 1 (i8), from the buffer's size.
    let entry = stack.len() / frames.max(1);
    if entry != len && entry != 2 * len && entry != 4 * len {
        return Err(Error::ShapeMismatch { expected: frames * len, got: stack.len() });
    }
    stack.copy_within(from * entry..(from + 1) * entry, to * entry);
    Ok(())
}

/// Streaming mode: `mfa.out` → output ring frame `slot`. An int8 model's ring is i8 on the
/// stack's grid ([`stack_q`], §14): the int8 MFA's codes are copied, an f16 (sparse) MFA's
/// values quantized as [`stack_mfa`] quantizes them.
pub fn store_mfa(cfg: &ModelConfig, w: &ModelWeights, slot: usize, arena: &mut Arena) -> Result<()> {
    let len = cfg.mfa_embed * cfg.bev_cells();
    let [ring_b, mfa_b] = arena.views([BufferId::TemporalRingMfa, BufferId::MfaOut])?;
    let range = slot * len..(slot + 1) * len;
    let bad_slot = Error::ShapeMismatch { expected: 0, got: slot };
    let Some(q) = stack_q(w)? else {
        let ring: &mut [f32] = cast_mut(ring_b)?;
        let mfa: &[f32] = cast_mut(mfa_b)?;
        check_len(len, mfa.len())?;
        ring.get_mut(range).ok_or(bad_slot)?.copy_from_slice(mfa);
        return Ok(());
    };
    let ring: &mut [i8] = cast_mut(ring_b)?;
    let dst = ring.get_mut(range).ok_or(bad_slot)?;
    if crate::stages::mfa_i8::is_int8(w) {
        crate::stages::mfa_i8::output_q(cfg, w)?;
        let mfa: &[i8] = cast_mut(mfa_b)?;
        check_len(len, mfa.len())?;
        dst.copy_from_slice(mfa);
    } else {
        let mfa: &[f32] = cast_mut(mfa_b)?;
        check_len(len, mfa.len())?;
        crate::stages::head::quantize_into(mfa, q, dst)?;
    }
    Ok(())
}

/// One bilinear corner: flat cell index and f32 weight.
type Corner = (usize, f32);

/// The continuous past-grid position `(fx, fy)` (cell centres at integers, f64) of current cell
/// (iy, ix) under `now_to_past` (module docs).
fn warp_position(cfg: &ModelConfig, now_to_past: &EgoPose, iy: usize, ix: usize) -> (f64, f64) {
    let (min, cell) = (cfg.bev_min_m as f64, cfg.bev_cell_m as f64);
    let x = min + (ix as f64 + 0.5) * cell;
    let y = min + (iy as f64 + 0.5) * cell;
    let q = mul4v(now_to_past, [x, y, 0.0, 1.0]);
    ((q[0] - min) / cell - 0.5, (q[1] - min) / cell - 0.5)
}

/// The int8 streaming warp's sampling position of current cell (iy, ix) in Q.8 cells (§14):
/// `(⌊fx·256 + ½⌋, ⌊fy·256 + ½⌋)` of the continuous past-grid position `(fx, fy)` (cell centres
/// at integers, f64, the one the f32 warp samples at; module docs), saturated to i32; NaN gives
/// `i32::MIN` (outside the map).
pub fn warp_position_q8(cfg: &ModelConfig, now_to_past: &EgoPose, iy: usize, ix: usize) -> (i32, i32) {
    let (fx, fy) = warp_position(cfg, now_to_past, iy, ix);
    let q8 = |f: f64| {
        if f.is_nan() {
            i32::MIN
        } else {
            libm::floor(f * 256.0 + 0.5).clamp(i32::MIN as f64, i32::MAX as f64) as i32
        }
    };
    (q8(fx), q8(fy))
}

/// The streaming warp's corners of current cell (iy, ix) (module docs); `now_to_past` maps
/// current-ego points into the past ego frame. `None` entries are outside the grid.
pub fn warp_corners(cfg: &ModelConfig, now_to_past: &EgoPose, iy: usize, ix: usize) -> [Option<Corner>; 4] {
    let (fx, fy) = warp_position(cfg, now_to_past, iy, ix);
    let (nx, ny) = (cfg.bev_x as f64, cfg.bev_y as f64);
    // Written as negated comparisons so NaN lands outside.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(fx > -1.0 && fx < nx && fy > -1.0 && fy < ny) {
        return [None; 4];
    }
    let (x0, y0) = (libm::floor(fx), libm::floor(fy));
    let (lx, ly) = (fx - x0, fy - y0);
    let corner = |cy: f64, cx: f64, w: f64| -> Option<Corner> {
        if cx >= 0.0 && cx < nx && cy >= 0.0 && cy < ny {
            Some((cy as usize * cfg.bev_x + cx as usize, w as f32))
        } else {
            None
        }
    };
    [
        corner(y0, x0, (1.0 - ly) * (1.0 - lx)),
        corner(y0, x0 + 1.0, (1.0 - ly) * lx),
        corner(y0 + 1.0, x0, ly * (1.0 - lx)),
        corner(y0 + 1.0, x0 + 1.0, ly * lx),
    ]
}

/// [`Step::TemporalStack`](crate::plan::Step::TemporalStack), streaming: warps output ring
/// frame `slot` into the current ego frame (module docs) → stack entry `k`, rounded to f16 in
/// an f16 model; in an int8 model the integer warp [`warp_i8`] on the i8 ring.
pub fn warp(
    cfg: &ModelConfig,
    w: &ModelWeights,
    slot: usize,
    now_to_past: &EgoPose,
    k: usize,
    arena: &mut Arena,
) -> Result<()> {
    let cells = cfg.bev_cells();
    let len = cfg.mfa_embed * cells;
    let f16_stack = stack_is_f16(arena);
    let [stack_b, ring_b] = arena.views([BufferId::TemporalStack, BufferId::TemporalRingMfa])?;
    let src_range = slot * len..(slot + 1) * len;
    let bad_slot = Error::ShapeMismatch { expected: 0, got: slot };
    let range = k * len..(k + 1) * len;
    let bad_k = Error::ShapeMismatch { expected: 0, got: k };
    match stack_q(w)? {
        Some(q) => {
            let ring: &[i8] = cast_mut(ring_b)?;
            let stack: &mut [i8] = cast_mut(stack_b)?;
            let src = ring.get(src_range).ok_or(bad_slot)?;
            warp_i8(cfg, now_to_past, src, stack.get_mut(range).ok_or(bad_k)?, q.zero_point)?;
        }
        None if f16_stack => {
            // f16 model: each warped value is rounded once to f16 (as `narrow` rounds it) and
            // stored in two bytes.
            let ring: &[f32] = cast_mut(ring_b)?;
            let stack: &mut [half::f16] = cast_mut(stack_b)?;
            let src = ring.get(src_range).ok_or(bad_slot)?;
            warp_f32(cfg, now_to_past, src, stack.get_mut(range).ok_or(bad_k)?, half::f16::from_f32);
        }
        None => {
            let ring: &[f32] = cast_mut(ring_b)?;
            let stack: &mut [f32] = cast_mut(stack_b)?;
            let src = ring.get(src_range).ok_or(bad_slot)?;
            let dst = stack.get_mut(range).ok_or(bad_k)?;
            warp_f32(cfg, now_to_past, src, dst, |v| v);
            w.narrow(dst);
        }
    }
    Ok(())
}

/// The f32 warp of one ring frame `src` into one stack entry `dst` (module docs), each sum
/// stored through `store`.
fn warp_f32<T>(
    cfg: &ModelConfig,
    now_to_past: &EgoPose,
    src: &[f32],
    dst: &mut [T],
    store: impl Fn(f32) -> T,
) {
    let cells = cfg.bev_cells();
    for iy in 0..cfg.bev_y {
        for ix in 0..cfg.bev_x {
            let corners = warp_corners(cfg, now_to_past, iy, ix);
            let me = iy * cfg.bev_x + ix;
            for (out_plane, in_plane) in dst.chunks_exact_mut(cells).zip(src.chunks_exact(cells)) {
                let mut v = 0.0f32;
                for &(c, w) in corners.iter().flatten() {
                    v += w * in_plane.get(c).copied().unwrap_or(0.0);
                }
                if let Some(o) = out_plane.get_mut(me) {
                    *o = store(v);
                }
            }
        }
    }
}

/// The int8 warp (`docs/int8-contract.md` §14) of one ring frame `src` into one stack entry
/// `dst`, both int8 on one grid of zero point `z`: per current cell, the corners of
/// [`warp_position_q8`] by `corners_q8` (§8: strict bounds, Q0.16 weights summing to at most
/// 2^16), `acc = Σ w·(q − z)` (i32, `|acc| ≤ 2^16·255 < 2^24`) and
/// `y = clamp(z + ⌊(acc + 2^15) / 2^16⌋, −128, 127)` (ties toward +∞); a cell with no corner
/// gets `z` (real 0, zeros padding).
pub fn warp_i8(cfg: &ModelConfig, now_to_past: &EgoPose, src: &[i8], dst: &mut [i8], z: i32) -> Result<()> {
    crate::quant::check_zero_point(z)?;
    let cells = cfg.bev_cells();
    check_len(dst.len(), src.len())?;
    if cells == 0 || src.len() % cells != 0 {
        return Err(Error::ShapeMismatch { expected: cells, got: src.len() });
    }
    for iy in 0..cfg.bev_y {
        for ix in 0..cfg.bev_x {
            let (wq, hq) = warp_position_q8(cfg, now_to_past, iy, ix);
            let k = corners_q8(wq, hq, cfg.bev_x, cfg.bev_y);
            let me = iy * cfg.bev_x + ix;
            for (out_plane, in_plane) in dst.chunks_exact_mut(cells).zip(src.chunks_exact(cells)) {
                let mut acc = 0i32;
                for &(c, w) in k.present() {
                    acc += w as i32 * in_plane.get(c).map_or(0, |&v| i32::from(v) - z);
                }
                if let Some(o) = out_plane.get_mut(me) {
                    *o = (z + ((acc + (1 << 15)) >> 16)).clamp(-128, 127) as i8;
                }
            }
        }
    }
    Ok(())
}

/// Calibration key of the reduce_conv's input (the stack), handed to
/// [`Observer::layer_output`] by the f32 path.
pub const STACK_NAME: &str = "temporal.stack";

/// [`Step::TemporalReduce`](crate::plan::Step::TemporalReduce): reduce_conv on the stack →
/// `temporal.bev` (an int8 layer: [`reduce_i8`]).
pub fn reduce(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let layer = w.layer(LayerId::TemporalReduce)?;
    if layer.q.is_some() {
        return reduce_i8(cfg, w, arena);
    }
    let (by, bx) = (cfg.bev_y, cfg.bev_x);
    if stack_is_f16(arena) {
        // The f16 plan's 2-byte stack (no layer observation: calibration runs f32 models).
        let [stack_b, out] = arena.views([BufferId::TemporalStack, BufferId::TemporalBev])?;
        let stack: &[half::f16] = cast_mut(stack_b)?;
        return layer.run_conv(stack, by, bx, Activation::Relu, cast_mut(out)?, (by, bx));
    }
    let [stack, out] = arena.f32s([BufferId::TemporalStack, BufferId::TemporalBev])?;
    if obs.wants_layers() {
        obs.layer_output(STACK_NAME, stack);
    }
    layer.run_conv(stack, by, bx, Activation::Relu, out, (by, bx))
}

/// The int8 reduce_conv (`docs/int8-contract.md` §14): the i8 stack (each entry quantized with
/// the layer's input parameters when it was stacked, [`stack_mfa`]), `conv2d_i8` with ReLU into
/// the first bytes of `temporal.bev`, which are then rewritten as the f32 values `(q − z) · s`
/// ([`crate::quant::dequantize_in_place`]): `temporal.bev` holds exactly the int8 grid's
/// values, which the int8 head quantizes back without loss.
pub fn reduce_i8(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena) -> Result<()> {
    let layer = w.layer(LayerId::TemporalReduce)?;
    let q = layer.int8()?;
    let (by, bx) = (cfg.bev_y, cfg.bev_x);
    let [stack, out] = arena.views([BufferId::TemporalStack, BufferId::TemporalBev])?;
    let stack = crate::arena::cast::<i8>(stack)?;
    let n = cfg.mfa_embed * by * bx;
    let got = out.len();
    let dst =
        crate::arena::cast_mut::<i8>(out.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got })?)?;
    layer.run_conv_i8(stack, q.input.zero_point, by, bx, Activation::Relu, dst, (by, bx))?;
    crate::quant::dequantize_in_place(out, n, layer.output_q()?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ConfigError, CRN_R18, TINY};
    use crate::input::IDENTITY_POSE;

    #[test]
    fn settings_and_indices() {
        assert_eq!((CRN_R18.temporal.reach(), CRN_R18.temporal.exact_slots()), (6, 7));
        assert_eq!((TINY.temporal.reach(), TINY.temporal.streaming_slots()), (3, 3));
        // Stride 2 (reference keyframes −2, −4, −6), clamped at the sequence start.
        let got: [usize; 4] = core::array::from_fn(|k| past_index(&CRN_R18, 3, k));
        assert_eq!(got, [3, 1, 0, 0]);
        let got: [usize; 4] = core::array::from_fn(|k| past_index(&CRN_R18, 9, k));
        assert_eq!(got, [9, 7, 5, 3]);
        for (frames, stride) in [(0, 1), (9, 1), (4, 0), (4, 3)] {
            let c = ModelConfig {
                temporal: TemporalConfig { frames, keyframe_stride: stride, ..TINY.temporal },
                ..TINY
            };
            assert_eq!(c.check(), Err(ConfigError::Temporal), "{frames} {stride}");
        }
        // 9 · 512 · 128 · 128² for CRN-R18.
        assert_eq!(macs(&CRN_R18), 9 * 512 * 128 * 16_384);
        let streaming = crate::config::with_temporal_mode(&CRN_R18, TemporalMode::Streaming);
        assert_eq!(streaming.fingerprint(), CRN_R18.fingerprint());
        let s1 =
            ModelConfig { temporal: TemporalConfig { keyframe_stride: 1, ..CRN_R18.temporal }, ..CRN_R18 };
        assert_ne!(s1.fingerprint(), CRN_R18.fingerprint());
    }

    #[test]
    fn poses_are_checked() {
        assert_eq!(check_pose(&IDENTITY_POSE), Ok(IDENTITY_POSE));
        let mut p = IDENTITY_POSE;
        p[1][3] = f64::INFINITY;
        assert_eq!(check_pose(&p), Err(Error::EgoPoseInvalid));
        let mut p = IDENTITY_POSE;
        p[3][3] = 2.0;
        assert_eq!(check_pose(&p), Err(Error::EgoPoseInvalid));
        let mut p = IDENTITY_POSE;
        p[2][2] = 0.0;
        assert_eq!(check_pose(&p), Err(Error::EgoPoseInvalid));
    }

    #[test]
    fn warp_corners_by_hand() {
        // TINY grid: 32 × 32 cells of 0.8 m from −12.8 m (f32 values widened).
        let cfg = &TINY;
        // Identity: the cell itself with weight 1 (the other corners weigh 0).
        let c = warp_corners(cfg, &IDENTITY_POSE, 5, 7);
        for &(cell, w) in c.iter().flatten() {
            let want = if cell == 5 * 32 + 7 { 1.0 } else { 0.0 };
            assert!((w - want).abs() < 1e-6, "{c:?}");
        }
        assert!(c.iter().flatten().any(|&(cell, _)| cell == 5 * 32 + 7));
        // Past ego = current ego shifted by −0.4 m in x (now_to_past adds +0.4 m = half a
        // cell): halfway between ix = 7 and 8.
        let mut t = IDENTITY_POSE;
        t[0][3] = 0.4;
        let c = warp_corners(cfg, &t, 5, 7);
        let (a, b) = (c[0].unwrap(), c[1].unwrap());
        assert_eq!((a.0, b.0), (5 * 32 + 7, 5 * 32 + 8));
        assert!((a.1 - 0.5).abs() < 1e-6 && (b.1 - 0.5).abs() < 1e-6, "{a:?} {b:?}");
        // The last column shifted by half a cell: its right neighbour is outside (None).
        let c = warp_corners(cfg, &t, 5, 31);
        assert!(c[0].is_some() && c[1].is_none());
        // Far outside: nothing.
        let mut far = IDENTITY_POSE;
        far[1][3] = 100.0;
        assert_eq!(warp_corners(cfg, &far, 0, 0), [None; 4]);
    }

    /// A 2-plane map of TINY's 32 × 32 grid with codes from a hash, some at ±extremes.
    fn codes(cells: usize) -> [i8; 2 * 1024] {
        let mut a = [0i8; 2 * 1024];
        for (i, v) in a.iter_mut().enumerate().take(2 * cells) {
            *v = match i % 97 {
                0 => -128,
                1 => 127,
                _ => ((i * 2_654_435_761) % 251) as i8,
            };
        }
        a
    }

    #[test]
    fn int8_warp_by_hand() {
        let cfg = &TINY;
        let cells = cfg.bev_cells();
        let src = codes(cells);
        let (src, mut dst) = (&src[..2 * cells], [0i8; 2 * 1024]);
        let dst = &mut dst[..2 * cells];
        // Identity: Q.8 positions exactly 256·(ix, iy), one corner of weight 2^16: a copy.
        assert_eq!(warp_position_q8(cfg, &IDENTITY_POSE, 5, 7), (7 * 256, 5 * 256));
        warp_i8(cfg, &IDENTITY_POSE, src, dst, -3).unwrap();
        assert_eq!(dst, src);
        // Half a cell along x: (a + b)/2 with ties toward +∞, in (q − z); the last column's
        // right neighbour is outside (real 0): (a − z)/2.
        let mut t = IDENTITY_POSE;
        t[0][3] = 0.4;
        assert_eq!(warp_position_q8(cfg, &t, 5, 7), (7 * 256 + 128, 5 * 256));
        let z = -3i32;
        warp_i8(cfg, &t, src, dst, z).unwrap();
        for p in 0..2 {
            for (iy, ix) in [(5, 7), (0, 0), (31, 30), (5, 31)] {
                let at = |x: usize| i32::from(src[p * cells + iy * 32 + x]) - z;
                let sum = if ix == 31 { at(31) } else { at(ix) + at(ix + 1) };
                let half = (sum as f64 / 2.0 + 0.5).floor() as i32; // ties up
                assert_eq!(
                    i32::from(dst[p * cells + iy * 32 + ix]),
                    (z + half).clamp(-128, 127),
                    "{p} {iy} {ix}"
                );
            }
        }
        // Far outside, or a NaN pose: every value is the zero point.
        let mut far = IDENTITY_POSE;
        far[1][3] = 100.0;
        warp_i8(cfg, &far, src, dst, 7).unwrap();
        assert!(dst.iter().all(|&v| v == 7));
        let mut nan = IDENTITY_POSE;
        nan[0][3] = f64::NAN;
        assert_eq!(warp_position_q8(cfg, &nan, 0, 0).0, i32::MIN);
        warp_i8(cfg, &nan, src, dst, 7).unwrap();
        assert!(dst.iter().all(|&v| v == 7));
        // Typed errors: a bad zero point, mismatched or partial planes.
        assert!(warp_i8(cfg, &t, src, dst, 128).is_err());
        assert!(warp_i8(cfg, &t, &src[..cells], dst, 0).is_err());
        assert!(warp_i8(cfg, &t, &src[1..], &mut dst[1..], 0).is_err());
    }

    /// The int8 warp against the real-valued warp of the same codes (f32 corner weights, f64
    /// sums), over rotations and translations. Bound: the final rounding (½ LSB) plus the Q.8
    /// position (≤ 1/512 cell per axis) times the largest neighbour difference (255 LSB) per
    /// axis, ½ + 2·255/512 < 1.5 LSB; on average far less.
    #[test]
    fn int8_warp_within_bound_of_the_real_warp() {
        let cfg = &TINY;
        let cells = cfg.bev_cells();
        let src = codes(cells);
        let src = &src[..2 * cells];
        let z = 11i32;
        let mut dst = [0i8; 2 * 1024];
        let (mut worst, mut off, mut sum, mut n) = (0f64, 0usize, 0f64, 0usize);
        for step in 0..24 {
            let a = 0.05 * step as f64 - 0.6;
            let (c, s) = (libm::cos(a), libm::sin(a));
            let mut pose = IDENTITY_POSE;
            pose[0] = [c, -s, 0.0, 0.37 * step as f64 - 4.0];
            pose[1] = [s, c, 0.0, 1.3 - 0.21 * step as f64];
            warp_i8(cfg, &pose, src, &mut dst[..2 * cells], z).unwrap();
            for iy in 0..cfg.bev_y {
                for ix in 0..cfg.bev_x {
                    let corners = warp_corners(cfg, &pose, iy, ix);
                    for p in 0..2 {
                        let v: f64 = corners
                            .iter()
                            .flatten()
                            .map(|&(cell, w)| f64::from(w) * f64::from(i32::from(src[p * cells + cell]) - z))
                            .sum();
                        let got = f64::from(i32::from(dst[p * cells + iy * 32 + ix]) - z);
                        let e = (got - v).abs();
                        worst = worst.max(e);
                        off += usize::from(e > 0.5);
                        sum += e;
                        n += 1;
                    }
                }
            }
        }
        std::println!(
            "int8 warp vs real: worst {worst:.3} LSB, mean {:.4} LSB, {off} of {n} above ½",
            sum / n as f64
        );
        assert!(worst < 1.5, "worst {worst} LSB");
        assert!(sum / (n as f64) < 0.3, "mean {} LSB", sum / n as f64);
        assert!(off > 0, "the Q.8 position should show somewhere");
    }
}
