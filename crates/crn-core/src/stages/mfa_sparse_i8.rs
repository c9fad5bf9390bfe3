//! Sparse MFA in an int8 model (CRN-SPEC §5, §12.1; `docs/int8-contract.md` §18.1): the top-k
//! queries of [`crate::stages::mfa::select`], integers only from the quantized `pool.bev` to
//! the int8 `mfa.out`.
//!
//! Per frame, layer-major (a query reads only its own state and Z, so the order of queries and
//! layers does not change a bit):
//! 1. [`select`] on `pool.confidence` (f32, the f32 path's rule);
//!    every cell of `mfa.out` is set to the output zero point (real 0, what the f32 sparse
//!    path leaves in a cell that is not selected).
//! 2. Z lazily, in blocks of [`MFA_Z_BLOCK`] cells cached in `mfa.z` (i8, cell-major
//!    `[Z_img | Z_rad]`, `mfa.z_slot` maps a block to its slot): a cell's Z is §18 step 1's
//!    (16-bit input quantization, the integer LayerNorm of §7), so the bits equal the dense
//!    evaluation; a full cache is emptied and refilled. `q0 = input_proj(Z)` at the selected cells, into their columns
//!    of `mfa.out` (feature-major).
//! 3. Per layer and selected query: offsets, logits, `softmax_q15` and the Q.8 corners exactly
//!    as §18 step 3a–c, but the samples are taken on Z (sample-then-project): per head h and
//!    modality m, `S[c] = Σ_k a_k·Σ_corners w·(Z_m[cell][c] − z_Z)` (i64) and
//!    `β = Σ_k a_k·mass_k` (i64), then `P[o] = b_m[o]·β + Σ_c W_m[o][c]·S[c]` (i128) for the
//!    head's outputs o, and LN1's 16-bit input in one rounding with the residual,
//!    [`sparse_attn_residual`]; LN1, FFN, the FFN residual and LN2 as §18 step 3f–h.
//! 4. The last LN2's codes stay in `mfa.out` on the temporal stack's grid
//!    ([`crate::stages::mfa_i8::output_q`]).

use crate::arena::{cast, cast_mut, Arena};
use crate::config::{ModelConfig, MFA_MODALITIES};
use crate::error::{Error, Result};
use crate::kernels::dsp::{dot_i8_i64, dot_i8_split, split_wide};
use crate::kernels::{check_len, Activation};
use crate::plan::{mfa_z_blocks, mfa_z_slots, BufferId, MFA_Z_BLOCK};
use crate::quant::sampling::{accumulate_i8, corners_q8, CornersQ, SAMPLE_FRAC};
use crate::quant::tables::{softmax_q15, LN_I16_MAX};
use crate::quant::{saturate_i8, QuantError};
use crate::stages::mfa::{select, MfaDiag, MAX_HEAD_LOGITS};
use crate::stages::mfa_i8::{
    check_config, exp_table, output_q, quantize_i16, FfnBlock, LinQ, Ln, PosLinear, ATTN_SHIFT_MAX, MAX_FFN,
    MAX_OFFSETS, MAX_WIDTH,
};
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;

/// Entries of the sparse fused attention residual `<norm1>.add` before its two multiplier
/// rows: (t, A_x, z_Z, z_x, z_y); then `A_img[0..E]`, `A_rad[0..E]`.
pub const SPARSE_ADD_HEAD: usize = 5;

/// Length of a sparse `<norm1>.add` for embedding `e`.
pub const fn sparse_add_len(e: usize) -> usize {
    SPARSE_ADD_HEAD + MFA_MODALITIES * e
}

/// Marks a block of `MfaZSlot` as not normalised this frame.
const NO_SLOT: u32 = u32::MAX;

/// The sparse fused attention residual of one output `o` (§18.1) onto LN1's 16-bit grid:
/// `p[m]` = `P_m[o]` in units of `s_Z·s_wm[o]·2^−31`, `a[m]` = `A_m[o]`, `dx = x − z_x`;
/// `clamp(⌊(P_img·A_img + P_rad·A_rad + dx·A_x·2^31 + 2^(t+30)) / 2^(t+31)⌋, ±(2^15 − 1))` in
/// i128 (`|P| < 2^64`, `A < 2^31`: each product `< 2^95`).
#[inline]
pub fn sparse_attn_residual(
    p: [i128; MFA_MODALITIES],
    a: [i32; MFA_MODALITIES],
    dx: i32,
    a_x: i32,
    t: u32,
) -> i16 {
    // Saturating: out of the engine's bounds (only reachable by a direct call) the result
    // clamps instead of wrapping. Within them (`|P| < 2^64`) a plain product is exact and
    // cheaper than the saturating one (the same value).
    let mul = |p: i128, a: i32| {
        if p.unsigned_abs() < 1u128 << 64 {
            p * a as i128
        } else {
            p.saturating_mul(a as i128)
        }
    };
    let r = mul(p[0], a[0]).saturating_add(mul(p[1], a[1])).saturating_add((dx as i128 * a_x as i128) << 31);
    let sh = t.min(ATTN_SHIFT_MAX) + 31;
    let r = r.saturating_add(1i128 << (sh - 1)) >> sh;
    r.clamp(-(LN_I16_MAX as i128), LN_I16_MAX as i128) as i16
}

/// Host side: the multipliers of the sparse fused attention residual (§18.1): `t` = the largest
/// value in [0, 62] with every `⌊S·2^t + ½⌋ ≤ 2^31 − 1` over `S = s_z·s_w/s16` for every row
/// scale `s_w` of both value projections and `S_x = s_x/s16`, and `f(m, o, A_m[o])` for each
/// row. Returns `(t, A_x)`.
pub fn sparse_attn_multipliers(
    s_z: f32,
    row_scales: [&[f32]; MFA_MODALITIES],
    s_x: f32,
    s16: f32,
    mut f: impl FnMut(usize, usize, i32),
) -> crate::quant::Result<(u32, i32)> {
    let valid = |s: f32| s.is_finite() && s > 0.0;
    if !(valid(s_z) && valid(s_x) && valid(s16)) || row_scales.iter().any(|r| !r.iter().all(|&s| valid(s))) {
        return Err(QuantError::ScaleInvalid);
    }
    let sz = s_z as f64 / s16 as f64;
    let sx = s_x as f64 / s16 as f64;
    let max = row_scales.iter().flat_map(|r| r.iter()).fold(sx, |m, &s| m.max(sz * s as f64));
    let round = |v: f64, t: u32| libm::floor(v * libm::exp2(t as f64) + 0.5);
    let t = (0..=ATTN_SHIFT_MAX)
        .rev()
        .find(|&t| round(max, t) <= i32::MAX as f64)
        .ok_or(QuantError::ScaleTooLarge)?;
    for (m, rows) in row_scales.iter().enumerate() {
        for (o, &s) in rows.iter().enumerate() {
            f(m, o, round(sz * s as f64, t) as i32);
        }
    }
    Ok((t, round(sx, t) as i32))
}

/// The lazily normalised int8 Z of one frame (module docs, step 2).
struct LazyZ<'b> {
    bev: &'b [f32],
    z: &'b mut [i8],
    slot: &'b mut [u32],
    ln: [&'b Ln<'b>; MFA_MODALITIES],
    cells: usize,
    c: usize,
    used: usize,
    cap: usize,
    flushes: u32,
    ln_cells: u64,
}

impl LazyZ<'_> {
    /// The row of `cell` in `z`, normalising its block first if needed.
    fn row(&mut self, cell: usize) -> Result<usize> {
        let b = cell / MFA_Z_BLOCK;
        let s = *self.slot.get(b).ok_or(Error::ShapeMismatch { expected: self.cells, got: cell })?;
        let s = if s == NO_SLOT {
            if self.used >= self.cap {
                self.slot.fill(NO_SLOT);
                self.used = 0;
                self.flushes += 1;
            }
            let s = self.used;
            self.fill(b, s)?;
            self.used += 1;
            if let Some(m) = self.slot.get_mut(b) {
                *m = s as u32;
            }
            s
        } else {
            s as usize
        };
        Ok(s * MFA_Z_BLOCK + cell % MFA_Z_BLOCK)
    }

    /// Quantizes and normalises block `b` into slot `s` (§18 step 1 per cell).
    fn fill(&mut self, b: usize, s: usize) -> Result<()> {
        let (c, c2, cells) = (self.c, 2 * self.c, self.cells);
        let start = b * MFA_Z_BLOCK;
        let n = cells.saturating_sub(start).min(MFA_Z_BLOCK);
        let mut tin = [0i16; MAX_WIDTH];
        for t in 0..n {
            let first = (s * MFA_Z_BLOCK + t) * c2;
            let row = self
                .z
                .get_mut(first..first + c2)
                .ok_or(Error::ShapeMismatch { expected: first + c2, got: 0 })?;
            for (m, (ln, dst)) in self.ln.iter().zip(row.chunks_exact_mut(c)).enumerate() {
                for (ch, v) in tin.iter_mut().enumerate().take(c) {
                    let x = self.bev.get((m * c + ch) * cells + start + t).ok_or(Error::WeightShape)?;
                    *v = quantize_i16(*x, ln.input.scale);
                }
                ln.run(&tin[..c], dst)?;
            }
        }
        self.ln_cells += n as u64;
        Ok(())
    }

    /// `k` with every corner's cell replaced by its row in `z` (all four resident at once).
    fn taps(&mut self, k: &CornersQ) -> Result<CornersQ> {
        // A flush while resolving may evict an earlier corner; the second pass starts from an
        // emptied cache, which holds the ≤ 4 blocks when it has ≥ 4 slots.
        for _ in 0..2 {
            let flushes = self.flushes;
            let mut out = *k;
            for tap in out.taps.iter_mut().take(k.count) {
                tap.0 = self.row(tap.0)?;
            }
            if self.flushes == flushes {
                return Ok(out);
            }
        }
        Err(Error::ShapeMismatch { expected: 4, got: self.cap })
    }
}

/// One layer's parameters, checked once per layer.
struct Layer<'a> {
    off: PosLinear<'a>,
    att: PosLinear<'a>,
    att_zp: i32,
    exp: crate::quant::tables::ExpTable,
    /// Value projections: weights `[E][C]`, biases (units `s_Z·s_w[o]`).
    vw: [&'a [i8]; MFA_MODALITIES],
    vb: [&'a [i32]; MFA_MODALITIES],
    ffn: FfnBlock<'a>,
    /// `<norm1>.add`: (t, A_x) and the rows `A_img`, `A_rad`.
    t1: u32,
    a_x: i32,
    a_rows: [&'a [i32]; MFA_MODALITIES],
}

impl<'a> Layer<'a> {
    fn new(cfg: &ModelConfig, w: &'a ModelWeights, l: usize, x_zp: i32, z_zp: i32) -> Result<Self> {
        let (c, e) = (cfg.context_channels, cfg.mfa_embed);
        let l8 = u8::try_from(l).map_err(|_| Error::WeightMissing)?;
        let off = PosLinear::new(cfg, w.layer(LayerId::MfaOffsets { l: l8 })?, x_zp)?;
        let att_layer = w.layer(LayerId::MfaAttnWeights { l: l8 })?;
        let att = PosLinear::new(cfg, att_layer, x_zp)?;
        let att_zp = att_layer.output_q()?.zero_point;
        let exp = exp_table(cfg, att_layer)?;
        check_len(cfg.mfa_offsets(), w.layer(LayerId::MfaOffsets { l: l8 })?.out_ch)?;
        check_len(cfg.mfa_logits(), att_layer.out_ch)?;
        let mut vw: [&[i8]; MFA_MODALITIES] = [&[]; MFA_MODALITIES];
        let mut vb: [&[i32]; MFA_MODALITIES] = [&[]; MFA_MODALITIES];
        for (m, id) in
            [LayerId::MfaValueImg { l: l8 }, LayerId::MfaValuePts { l: l8 }].into_iter().enumerate()
        {
            let q = w.layer(id)?.int8()?;
            if q.input.zero_point != z_zp {
                return Err(Error::QuantChain);
            }
            if q.weight.len() != e * c || q.bias.len() != e {
                return Err(Error::WeightShape);
            }
            vw[m] = q.weight;
            vb[m] = q.bias;
        }
        let n1 = w.layer(LayerId::MfaNorm1 { l: l8 })?;
        let ffn = FfnBlock::new(cfg, w, l8)?;
        let add1 = n1.int8()?.add;
        check_len(sparse_add_len(e), add1.len())?;
        let (head, rows) = add1.split_at(SPARSE_ADD_HEAD);
        let t1 = u32::try_from(head[0]).map_err(|_| Error::Quant(QuantError::RequantInvalid))?;
        if t1 > ATTN_SHIFT_MAX || head[1] < 0 || rows.iter().any(|&a| a < 0) {
            return Err(Error::Quant(QuantError::RequantInvalid));
        }
        if [head[2], head[3], head[4]] != [z_zp, x_zp, ffn.ln1.input.zero_point] {
            return Err(Error::QuantChain);
        }
        let (a_img, a_rad) = rows.split_at(e);
        Ok(Layer { off, att, att_zp, exp, vw, vb, ffn, t1, a_x: head[1], a_rows: [a_img, a_rad] })
    }
}

/// The int8 sparse MFA of the frame (module docs): reads `PoolConfidence`, `Bev` (or `bev`),
/// writes `MfaTopK`, `MfaZ`, `MfaZSlot` and `MfaOut`.
pub fn run(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    bev: Option<&[f32]>,
    diag: &mut MfaDiag,
) -> Result<()> {
    run_with_z_slots(cfg, w, arena, bev, diag, mfa_z_slots(cfg))
}

/// [`run`] with a `mfa.z` cache of `slots` blocks (at most the plan's [`mfa_z_slots`]): a
/// smaller cache flushes more often and must give the same bytes (tests); a point whose
/// corners need more blocks than the cache holds is [`Error::ShapeMismatch`].
pub fn run_with_z_slots(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    bev: Option<&[f32]>,
    diag: &mut MfaDiag,
    slots: usize,
) -> Result<()> {
    cfg.check()?;
    check_config(cfg)?;
    if !cfg.mfa_sparse() {
        return Err(Error::BlobPrecision);
    }
    *diag = MfaDiag::default();
    let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
    let c2 = 2 * c;
    let n = select(cfg, arena)?;
    diag.queries = n as u32;
    let ln_z = [Ln::new(w.layer(LayerId::MfaNormImg)?)?, Ln::new(w.layer(LayerId::MfaNormPts)?)?];
    let z_zp = ln_z[0].output.zero_point;
    if ln_z[1].output.zero_point != z_zp {
        return Err(Error::QuantChain);
    }
    for (ln, id) in ln_z.iter().zip([LayerId::MfaNormImg, LayerId::MfaNormPts]) {
        check_len(c, w.layer(id)?.out_ch)?;
        check_len(c, ln.gamma.len())?;
    }
    let proj_l = w.layer(LayerId::MfaInputProj)?;
    let proj = LinQ::<MAX_WIDTH>::new(proj_l, z_zp, Activation::None)?;
    let out_zp = output_q(cfg, w)?.zero_point;
    let [bev_b, z_b, slot_b, top_b, out_b] = arena.views([
        BufferId::Bev,
        BufferId::MfaZ,
        BufferId::MfaZSlot,
        BufferId::MfaTopK,
        BufferId::MfaOut,
    ])?;
    let own: &[f32] = cast(bev_b)?;
    let bev = bev.unwrap_or(own);
    check_len(c2 * cells, bev.len())?;
    let z: &mut [i8] = cast_mut(z_b)?;
    let slot: &mut [u32] = cast_mut(slot_b)?;
    check_len(mfa_z_blocks(cfg), slot.len())?;
    slot.fill(NO_SLOT);
    let cap = slots.min(mfa_z_slots(cfg));
    if cap < 1 || cap * MFA_Z_BLOCK * c2 > z.len() {
        return Err(Error::ShapeMismatch { expected: cap * MFA_Z_BLOCK * c2, got: z.len() });
    }
    let top: &[u32] = cast(top_b)?;
    let top = top.get(..n).ok_or(Error::ShapeMismatch { expected: n, got: top.len() })?;
    if top.iter().any(|&q| q as usize >= cells) {
        return Err(Error::ShapeMismatch { expected: cells, got: n });
    }
    let out: &mut [i8] =
        cast_mut(out_b.get_mut(..e * cells).ok_or(Error::ShapeMismatch { expected: e * cells, got: 0 })?)?;
    let out_code = i8::try_from(out_zp).map_err(|_| Error::QuantChain)?;
    out.fill(out_code);
    let mut lz =
        LazyZ { bev, z, slot, ln: [&ln_z[0], &ln_z[1]], cells, c, used: 0, cap, flushes: 0, ln_cells: 0 };
    let mut x0 = [0i8; MAX_WIDTH];
    for &q in top {
        let r = lz.row(q as usize)?;
        let row = lz.z.get(r * c2..(r + 1) * c2).ok_or(Error::WeightShape)?;
        proj.run(row, &mut x0[..e])?;
        for (ch, &v) in x0[..e].iter().enumerate() {
            out[ch * cells + q as usize] = v;
        }
    }
    let mut x_zp = proj_l.output_q()?.zero_point;
    for l in 0..cfg.mfa_layers {
        let layer = Layer::new(cfg, w, l, x_zp, z_zp)?;
        for &q in top {
            attend(cfg, &layer, &mut lz, out, q as usize, x_zp, z_zp, diag)?;
        }
        x_zp = layer.ffn.ln2.output.zero_point;
    }
    diag.ln_cells = lz.ln_cells;
    diag.z_flushes = lz.flushes;
    if out_zp != x_zp {
        return Err(Error::QuantChain);
    }
    Ok(())
}

/// One layer for the query at cell `q` (module docs, step 3): reads and writes its column of
/// `out`.
#[allow(clippy::too_many_arguments)] // the layer, the Z cache, the state and its grids
fn attend(
    cfg: &ModelConfig,
    layer: &Layer,
    lz: &mut LazyZ,
    out: &mut [i8],
    q: usize,
    x_zp: i32,
    z_zp: i32,
    diag: &mut MfaDiag,
) -> Result<()> {
    let (c, cells, e, heads) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed, cfg.mfa_heads);
    let (bx, by) = (cfg.bev_x, cfg.bev_y);
    let (k_pts, hd) = (cfg.mfa_points, cfg.mfa_head_dim());
    let mk = MFA_MODALITIES * k_pts;
    let (i, j) = (q / bx, q % bx);
    let row = i32::try_from(i).map_err(|_| Error::ShapeMismatch { expected: by, got: i })?;
    let col = i32::try_from(j).map_err(|_| Error::ShapeMismatch { expected: bx, got: j })?;
    let mut x = [0i8; MAX_WIDTH];
    let mut y = [0i16; MAX_WIDTH];
    let mut x1 = [0i8; MAX_WIDTH];
    let mut f = [0i8; MAX_WIDTH];
    let mut hidden = [0i8; MAX_FFN];
    let mut off = [0i32; MAX_OFFSETS];
    let mut logits = [0i8; MAX_OFFSETS];
    let mut s = [0i64; MAX_WIDTH];
    let mut tmp = [0i32; MAX_WIDTH];
    let mut p = [[0i128; MAX_WIDTH]; MFA_MODALITIES];
    let mut digits = [[0i16; MAX_WIDTH]; 3];
    let (x, y, x1, f) = (&mut x[..e], &mut y[..e], &mut x1[..e], &mut f[..e]);
    let hidden = hidden.get_mut(..cfg.mfa_ffn).ok_or(Error::WeightShape)?;
    let (s, tmp) = (&mut s[..c], &mut tmp[..c]);
    for (ch, v) in x.iter_mut().enumerate() {
        *v = *out.get(ch * cells + q).ok_or(Error::WeightShape)?;
    }
    layer.off.run(cfg, x, i, j, |o, r| off[o] = r)?;
    let zl = layer.att_zp;
    layer.att.run(cfg, x, i, j, |o, r| logits[o] = saturate_i8(r, zl))?;
    for h in 0..heads {
        let mut a = [0u16; MAX_HEAD_LOGITS];
        softmax_q15(&logits[h * mk..(h + 1) * mk], &layer.exp, &mut a[..mk])?;
        for (m, pm) in p.iter_mut().enumerate() {
            s.fill(0);
            let mut beta = 0i64;
            for k in 0..k_pts {
                let pt = m * k_pts + k;
                let o = 2 * (h * mk + pt);
                let w_q = col.saturating_mul(1 << SAMPLE_FRAC).saturating_add(off[o]);
                let h_q = row.saturating_mul(1 << SAMPLE_FRAC).saturating_add(off[o + 1]);
                let taps = corners_q8(w_q, h_q, bx, by);
                diag.samples += 1;
                if taps.count == 0 {
                    diag.off_map += 1;
                    continue;
                }
                let rows = lz.taps(&taps)?;
                tmp.fill(0);
                accumulate_i8(lz.z, 2 * c, m * c, z_zp, &rows, tmp)?;
                let ak = a[pt] as i64;
                // |tmp| < 2^24, a ≤ 2^15: each term < 2^39, at most 16 points: |S| < 2^43.
                for (sv, &t) in s.iter_mut().zip(tmp.iter()) {
                    *sv += ak * t as i64;
                }
                beta += ak * taps.mass() as i64;
            }
            let (wm, bm) = (layer.vw[m], layer.vb[m]);
            // S as three 15-bit digits (`dsp::split_wide`; |S| < 2^43 holds by the bounds
            // above), so the projection's products are 16-bit (NEON on AArch64); the same
            // integers.
            let [d0, d1, d2] = &mut digits;
            let split = split_wide(s, [&mut d0[..c], &mut d1[..c], &mut d2[..c]]);
            for (o, pv) in pm.iter_mut().enumerate().take((h + 1) * hd).skip(h * hd) {
                let wrow = wm.get(o * c..(o + 1) * c).ok_or(Error::WeightShape)?;
                // |W·S| ≤ C·127·2^43 < 2^58 for C ≤ 128 (2C ≤ 256).
                let dot = if split {
                    dot_i8_split(wrow, [&digits[0][..c], &digits[1][..c], &digits[2][..c]])
                } else {
                    dot_i8_i64(wrow, s)
                };
                let b = *bm.get(o).ok_or(Error::WeightShape)? as i128;
                *pv = b * beta as i128 + dot as i128;
            }
        }
        for o in h * hd..(h + 1) * hd {
            let a = [
                *layer.a_rows[0].get(o).ok_or(Error::WeightShape)?,
                *layer.a_rows[1].get(o).ok_or(Error::WeightShape)?,
            ];
            y[o] = sparse_attn_residual([p[0][o], p[1][o]], a, x[o] as i32 - x_zp, layer.a_x, layer.t1);
        }
    }
    layer.ffn.run(y, x1, hidden, f, x)?;
    for (ch, &v) in x.iter().enumerate() {
        if let Some(d) = out.get_mut(ch * cells + q) {
            *d = v;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sparse_residual_rounds_once_half_up() {
        // t = 0, unit multipliers: P = ±2^30 is ±½ of the output unit 2^31.
        assert_eq!(sparse_attn_residual([1 << 30, 0], [1, 1], 0, 1, 0), 1);
        assert_eq!(sparse_attn_residual([-(1 << 30), 0], [1, 1], 0, 1, 0), 0);
        assert_eq!(sparse_attn_residual([0, -(1 << 30) - 1], [1, 1], 0, 1, 0), -1);
        // dx·A_x/2^t: 6/4 → 2 (tie up), −6/4 → −1.
        assert_eq!(sparse_attn_residual([0, 0], [0, 0], 1, 6, 2), 2);
        assert_eq!(sparse_attn_residual([0, 0], [0, 0], -1, 6, 2), -1);
        // Beyond i64 and saturation at ±(2^15 − 1).
        assert_eq!(sparse_attn_residual([1 << 70, 0], [1, 0], 0, 0, 0), 32767);
        assert_eq!(sparse_attn_residual([i128::MIN / 4, 0], [i32::MAX, 0], -255, i32::MAX, 0), -32767);
        // P·A/2^(t+31) beyond 2^63 before the shift is exact: 2^40 · 3 / 2^33 = 384.
        assert_eq!(sparse_attn_residual([1 << 40, 0], [3, 0], 0, 0, 2), 384);
    }

    #[test]
    fn sparse_multipliers_take_the_largest_shift() {
        let rows = [0.01f32, 0.02, 0.04];
        let mut got = std::vec::Vec::new();
        let (t, ax) =
            sparse_attn_multipliers(0.5, [&rows, &rows[..1]], 0.1, 1e-3, |m, o, a| got.push((m, o, a)))
                .unwrap();
        // Largest S: s_x/s16 = 100 → t = 24 (100·2^24 < 2^31 ≤ 100·2^25).
        assert_eq!(t, 24);
        let exact = |s: f64| (s * (1u64 << 24) as f64 + 0.5).floor() as i32;
        assert_eq!(ax, exact(0.1f32 as f64 / 1e-3f32 as f64));
        assert_eq!(got[0], (0, 0, exact(0.5f64 * 0.01f32 as f64 / 1e-3f32 as f64)));
        assert_eq!(got[2], (0, 2, exact(0.5f64 * 0.04f32 as f64 / 1e-3f32 as f64)));
        assert_eq!(got.len(), 4);
        assert!(sparse_attn_multipliers(0.0, [&rows, &rows], 0.1, 1e-3, |_, _, _| {}).is_err());
        assert!(sparse_attn_multipliers(0.5, [&[f32::NAN], &rows], 0.1, 1e-3, |_, _, _| {}).is_err());
    }
}
