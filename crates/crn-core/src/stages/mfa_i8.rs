//! MFA in an int8 model, dense (CRN-SPEC §5; `docs/int8-contract.md` §18): integers only from
//! the quantized `pool.bev` to the int8 `mfa.out`.
//!
//! Per frame, layer-major like the f32 path ([`crate::stages::mfa`]):
//! 1. [`Step::MfaNorm`](crate::plan::Step::MfaNorm): per cell, the image half of `pool.bev`
//!    (f32) is quantized with `norm_img`'s input parameters and the radar half with
//!    `norm_pts`'s (`QParams::quantize`, f64 division; the only float operation); both integer LayerNorms (§7) write one int8 tensor Z (`mfa.z`, i8,
//!    cell-major `[Z_img | Z_rad]`, both halves on one grid); `q0 = input_proj(Z)`
//!    (`kernels::linear_i8`) is the int8 query state, kept feature-major in the first bytes of
//!    `mfa.out`.
//! 2. Per layer l, [`Step::MfaValue`](crate::plan::Step::MfaValue): `V_m = value_proj_m(Z_m)`
//!    into `mfa.value_img` / `mfa.value_rad` (i8, cell-major).
//! 3. Per layer l and query cell (i, j), [`Step::MfaAttend`](crate::plan::Step::MfaAttend):
//!    - offsets and logits are i32 accumulators `bias + pos_col[j] + pos_row[i] + W·(x − z_x)`
//!      (the positional embedding folded into per-column / per-row accumulator tables on the
//!      host); offsets are requantized to i32 in Q.8 cells, logits to int8;
//!    - per head, `softmax_q15` over its M·K logits (`ExpTable` from the blob);
//!    - location `w_q = 256·j + off_x`, `h_q = 256·i + off_y` (Q.8 cells, saturating), corners
//!      by `corners_q8` (strict rule of §5), samples `Σ w·(v − z_v)` in i32, times the Q0.15
//!      weight and summed over points per modality in i64;
//!    - attention output and residual in one rounding (i128): the LayerNorm-1 input
//!      `y = ⌊(S_img·A_img + S_rad·A_rad + (x − z_x)·A_x·2^31 + 2^(t+30)) / 2^(t+31)⌋ + z_y`;
//!    - LN1, FFN1 (ReLU), FFN2, the §12 add, LN2 into the query state.
//! 4. The last layer's LN2 output (whose parameters are the temporal stack's input parameters,
//!    [`output_q`]) stays in `mfa.out` (an i8 buffer in the int8 plan) as int8 codes: the stack
//!    copies them and observers receive them with their parameters
//!    ([`crate::pipeline::TensorData::I8`]).

use crate::arena::{cast, cast_mut, Arena};
use crate::config::{ModelConfig, MFA_MODALITIES};
use crate::error::{Error, Result};
#[cfg(not(target_arch = "aarch64"))]
use crate::kernels::linear_i8::linear_i8_engine;
use crate::kernels::linear_i8::LinearI8;
#[cfg(target_arch = "aarch64")]
use crate::kernels::linear_i8::{fold_start, linear_i8_folded};
use crate::kernels::{check_len, Activation};
use crate::plan::BufferId;
use crate::quant::add::AddI8;
use crate::quant::sampling::{accumulate_i8, corners_q8, SAMPLE_FRAC};
use crate::quant::tables::{layer_norm_i16, softmax_q15, ExpTable, LayerNormAffine, EXP_FRAC, LN_I16_MAX};
use crate::quant::{check_accumulator, requantize, saturate_i8, QParams, QuantError, Requant};
use crate::stages::mfa::{MfaDiag, MAX_HEAD_LOGITS};
use crate::weights::manifest::LayerId;
use crate::weights::model::LayerW;
use crate::weights::ModelWeights;

/// Largest LayerNorm width, embedding E and context C of the int8 path (stack arrays).
pub const MAX_WIDTH: usize = 256;
/// Largest FFN width of the int8 path.
pub const MAX_FFN: usize = 1024;
/// Largest number of sampling-offset outputs (heads · M · K · 2) and of logits per query.
pub const MAX_OFFSETS: usize = 256;
/// Entries of `<layer>.table` before γ in a LayerNorm: (frac, E low 32 bits, E high 32 bits).
pub const LN_TABLE_HEAD: usize = 3;
/// Entries of the fused attention residual `<norm1>.add`:
/// (t, A_img, A_rad, A_x, z_img, z_rad, z_x, z_y).
pub const ATTN_ADD_LEN: usize = 8;
/// Entries of the FFN residual add `<norm2>.add`: (t, A, B, z_a, z_b, z_y).
pub const FFN_ADD_LEN: usize = 6;
/// Largest shift `t` of the fused attention residual (the total shift is `t + 31`).
pub const ATTN_SHIFT_MAX: u32 = 62;

/// True when `w` holds MFA in int8 (an int8 blob, dense or sparse configuration: `mfa.out` is
/// then int8 codes on [`output_q`]'s grid).
pub fn is_int8(w: &ModelWeights) -> bool {
    w.layer(LayerId::MfaInputProj).is_ok_and(|l| l.q.is_some())
}

/// Host side: the multipliers of the fused attention residual (§18) for value maps of scales
/// `s_img`, `s_rad`, the query state `s_x` and the output `s_y`: `t` = the largest value in
/// [0, 62] with every `⌊S·2^t + ½⌋ ≤ 2^31 − 1` (`S_img = s_img/s_y`, `S_rad = s_rad/s_y`,
/// `S_x = s_x/s_y`), and the three rounded multipliers.
pub fn attn_residual_multipliers(
    s_img: f32,
    s_rad: f32,
    s_x: f32,
    s_y: f32,
) -> crate::quant::Result<(u32, [i32; 3])> {
    let valid = |s: f32| s.is_finite() && s > 0.0;
    if !(valid(s_img) && valid(s_rad) && valid(s_x) && valid(s_y)) {
        return Err(QuantError::ScaleInvalid);
    }
    let s = [s_img as f64 / s_y as f64, s_rad as f64 / s_y as f64, s_x as f64 / s_y as f64];
    let max = s.iter().fold(0.0f64, |m, &v| m.max(v));
    let round = |v: f64, t: u32| libm::floor(v * libm::exp2(t as f64) + 0.5);
    let t = (0..=ATTN_SHIFT_MAX)
        .rev()
        .find(|&t| round(max, t) <= i32::MAX as f64)
        .ok_or(QuantError::ScaleTooLarge)?;
    Ok((t, s.map(|v| round(v, t) as i32)))
}

/// The fused attention residual of one element (§18) onto the 16-bit grid of LN1's input:
/// `S_img`, `S_rad` in units of `s_v·2^−31`, `dx = x − z_x`;
/// `clamp(⌊(S_img·A_img + S_rad·A_rad + dx·A_x·2^31 + 2^(t+30)) / 2^(t+31)⌋, ±(2^15 − 1))` (i128).
#[inline]
pub fn attn_residual(s_img: i64, s_rad: i64, dx: i32, t: u32, a: [i32; 3]) -> i16 {
    let r = s_img as i128 * a[0] as i128 + s_rad as i128 * a[1] as i128 + ((dx as i128 * a[2] as i128) << 31);
    let sh = t + 31;
    let r = (r + (1i128 << (sh - 1))) >> sh;
    r.clamp(-(LN_I16_MAX as i128), LN_I16_MAX as i128) as i16
}

/// The FFN residual of one element (§18) onto the 16-bit grid of LN2's input, §12's sum with
/// the 16-bit clamp: `clamp(⌊((a − z_a)·A + (b − z_b)·B + 2^(t−1)) / 2^t⌋, ±(2^15 − 1))` (i64;
/// `t = 0`: no rounding term).
#[inline]
pub fn ffn_residual(p: &AddI8, a: i8, b: i8) -> i16 {
    let r = (a as i32 - p.a_zero_point) as i64 * p.a_multiplier as i64
        + (b as i32 - p.b_zero_point) as i64 * p.b_multiplier as i64;
    let r = if p.shift == 0 { r } else { (r + (1i64 << (p.shift - 1))) >> p.shift };
    r.clamp(-(LN_I16_MAX as i64), LN_I16_MAX as i64) as i16
}

/// One int8 LayerNorm of the blob, ready to run: `E`, the affine with β widened to i64.
pub(crate) struct Ln<'a> {
    eps: u64,
    pub(crate) gamma: &'a [i32],
    beta: [i64; MAX_WIDTH],
    frac: u32,
    pub(crate) input: QParams,
    pub(crate) output: QParams,
}

impl<'a> Ln<'a> {
    pub(crate) fn new(l: &LayerW<'a>) -> Result<Self> {
        let q = l.q.ok_or(Error::BlobPrecision)?;
        let c = l.out_ch;
        if c == 0 || c > MAX_WIDTH {
            return Err(Error::ShapeMismatch { expected: MAX_WIDTH, got: c });
        }
        check_len(LN_TABLE_HEAD + 3 * c, q.table.len())?;
        let (head, rest) = q.table.split_at(LN_TABLE_HEAD);
        let (gamma, pairs) = rest.split_at(c);
        let frac = u32::try_from(head[0]).map_err(|_| Error::Quant(QuantError::TableParam))?;
        let eps = (head[1] as u32 as u64) | ((head[2] as u32 as u64) << 32);
        if eps == 0 || frac > 30 {
            return Err(Error::Quant(QuantError::TableParam));
        }
        // The input is a symmetric 16-bit grid.
        if q.input.zero_point != 0 {
            return Err(Error::QuantChain);
        }
        let mut beta = [0i64; MAX_WIDTH];
        for (b, p) in beta.iter_mut().zip(pairs.chunks_exact(2)) {
            *b = ((p[1] as i64) << 32) | (p[0] as u32 as i64);
        }
        Ok(Ln { eps, gamma, beta, frac, input: q.input, output: l.output_q()? })
    }

    /// The LayerNorm of one position (16-bit input grid).
    pub(crate) fn run(&self, x: &[i16], out: &mut [i8]) -> Result<()> {
        let c = self.gamma.len();
        let affine = LayerNormAffine {
            gamma: self.gamma,
            beta: self.beta.get(..c).ok_or(Error::WeightShape)?,
            frac: self.frac,
            output_zero_point: self.output.zero_point,
        };
        Ok(layer_norm_i16(x, self.eps, &affine, out)?)
    }
}

/// Host quantization of a LayerNorm input onto its symmetric 16-bit grid (§18):
/// `clamp(⌊x/s + ½⌋, −(2^15 − 1), 2^15 − 1)` in f64; NaN gives 0.
pub fn quantize_i16(x: f32, scale: f32) -> i16 {
    if x.is_nan() {
        return 0;
    }
    let v = libm::floor(x as f64 / scale as f64 + 0.5);
    v.clamp(-(LN_I16_MAX as f64), LN_I16_MAX as f64) as i16
}

/// An int8 linear layer ready to run on many vectors: its (M, shift) pairs checked once.
pub(crate) struct LinQ<'a, const N: usize> {
    l: LayerW<'a>,
    p: LinearI8,
    rq: [Requant; N],
    /// The zero-point fold `b − z_x·Σw` per output (`linear_i8::fold_start`), for
    /// `linear_i8_folded` (AArch64 only; the layer runs once per query).
    #[cfg(target_arch = "aarch64")]
    start: [i32; N],
}

impl<'a, const N: usize> LinQ<'a, N> {
    /// `zx` must be the layer's input zero point; at most `N` outputs.
    pub(crate) fn new(l: &LayerW<'a>, zx: i32, act: Activation) -> Result<Self> {
        let q = l.q.ok_or(Error::BlobPrecision)?;
        if q.input.zero_point != zx {
            return Err(Error::QuantChain);
        }
        if l.out_ch > N {
            return Err(Error::ShapeMismatch { expected: N, got: l.out_ch });
        }
        check_len(2 * l.out_ch, q.requant.len())?;
        let mut rq = [Requant::ZERO; N];
        for (r, p) in rq.iter_mut().zip(q.requant.chunks_exact(2)) {
            *r = Requant::new(p[0], p[1])?;
        }
        let p =
            LinearI8 { input_zero_point: zx, output_zero_point: l.output_q()?.zero_point, act, rule: q.rule };
        #[cfg(target_arch = "aarch64")]
        {
            let mut start = [0i32; N];
            let out = start.get_mut(..l.out_ch).ok_or(Error::WeightShape)?;
            fold_start(&p, l.in_ch, q.weight, q.bias, &rq[..l.out_ch], out)?;
            Ok(LinQ { l: *l, p, rq, start })
        }
        #[cfg(not(target_arch = "aarch64"))]
        Ok(LinQ { l: *l, p, rq })
    }

    /// `y = requant(W·(x − z_x) + b)`: on AArch64 [`linear_i8_folded`] from the folded start
    /// values (four rows per step on NEON), elsewhere [`linear_i8_engine`]; the same bytes.
    pub(crate) fn run(&self, x: &[i8], y: &mut [i8]) -> Result<()> {
        let q = self.l.q.as_ref().ok_or(Error::BlobPrecision)?;
        let rq = self.rq.get(..self.l.out_ch).ok_or(Error::WeightShape)?;
        #[cfg(target_arch = "aarch64")]
        {
            let start = self.start.get(..self.l.out_ch).ok_or(Error::WeightShape)?;
            Ok(linear_i8_folded(&self.p, x, q.weight, start, rq, y)?)
        }
        #[cfg(not(target_arch = "aarch64"))]
        Ok(linear_i8_engine(&self.p, x, q.weight, q.bias, rq, y)?)
    }
}

/// A linear layer of the query with the positional embedding folded into accumulator tables
/// (sampling offsets, attention logits): `<layer>.table` starts with `pos_col[X][out]`, then
/// `pos_row[Y][out]`.
pub(crate) struct PosLinear<'a> {
    l: LayerW<'a>,
    pos: &'a [i32],
    rq: [Requant; MAX_OFFSETS],
    /// The zero-point fold `b − z_x·Σw` per output (wrapping; off the Cortex-M DSP path).
    #[cfg(not(all(target_arch = "arm", feature = "dsp")))]
    fold: [i32; MAX_OFFSETS],
}

impl<'a> PosLinear<'a> {
    pub(crate) fn new(cfg: &ModelConfig, l: &LayerW<'a>, zx: i32) -> Result<Self> {
        let q = l.q.ok_or(Error::BlobPrecision)?;
        if q.input.zero_point != zx {
            return Err(Error::QuantChain);
        }
        let out = l.out_ch;
        if out > MAX_OFFSETS {
            return Err(Error::ShapeMismatch { expected: MAX_OFFSETS, got: out });
        }
        let n = (cfg.bev_x + cfg.bev_y) * out;
        let pos = q.table.get(..n).ok_or(Error::WeightShape)?;
        check_len(l.in_ch * out, q.weight.len())?;
        check_len(out, q.bias.len())?;
        check_len(2 * out, q.requant.len())?;
        // §2's bound with the two table terms added to the bias.
        let max_abs = |s: &[i32]| s.iter().fold(0i64, |m, &v| m.max((v as i64).abs()));
        let (cols, rows) = pos.split_at(cfg.bev_x * out);
        let extra = max_abs(q.bias) + max_abs(cols) + max_abs(rows);
        let extra = i32::try_from(extra).map_err(|_| QuantError::AccumulatorOverflow { terms: l.in_ch })?;
        check_accumulator(l.in_ch, &[extra])?;
        let mut rq = [Requant::ZERO; MAX_OFFSETS];
        for (r, p) in rq.iter_mut().zip(q.requant.chunks_exact(2)) {
            *r = Requant::new(p[0], p[1])?;
        }
        #[cfg(not(all(target_arch = "arm", feature = "dsp")))]
        {
            let mut fold = [0i32; MAX_OFFSETS];
            for (o, (f, &b)) in fold.iter_mut().zip(q.bias).enumerate() {
                let w = q.weight.get(o * l.in_ch..(o + 1) * l.in_ch).ok_or(Error::WeightShape)?;
                let sum_w = w.iter().fold(0i32, |a, &v| a.wrapping_add(v as i32));
                *f = b.wrapping_sub(zx.wrapping_mul(sum_w));
            }
            Ok(PosLinear { l: *l, pos, rq, fold })
        }
        #[cfg(all(target_arch = "arm", feature = "dsp"))]
        Ok(PosLinear { l: *l, pos, rq })
    }

    /// `b − z_x·Σw` of output `o` (wrapping): stored by `new` off the Cortex-M DSP path.
    #[cfg(not(all(target_arch = "arm", feature = "dsp")))]
    #[inline(always)]
    fn fold(&self, o: usize) -> i32 {
        self.fold.get(o).copied().unwrap_or(0)
    }

    /// `b − z_x·Σw` of output `o` (wrapping), computed: on the Cortex-M DSP path only when its
    /// scratch does not fit the input.
    #[cfg(all(target_arch = "arm", feature = "dsp"))]
    fn fold(&self, o: usize) -> i32 {
        let Ok(q) = self.l.int8() else { return 0 };
        let n = self.l.in_ch;
        let w = q.weight.get(o * n..(o + 1) * n).unwrap_or(&[]);
        let sum_w = w.iter().fold(0i32, |a, &v| a.wrapping_add(v as i32));
        q.bias.get(o).copied().unwrap_or(0).wrapping_sub(q.input.zero_point.wrapping_mul(sum_w))
    }

    /// The requantized outputs `f(o, requantize(acc[o]))` for the query at row `i`, column `j`.
    pub(crate) fn run(
        &self,
        cfg: &ModelConfig,
        x: &[i8],
        i: usize,
        j: usize,
        mut f: impl FnMut(usize, i32),
    ) -> Result<()> {
        let q = self.l.int8()?;
        let (n_in, out) = (self.l.in_ch, self.l.out_ch);
        check_len(n_in, x.len())?;
        let col = self.pos.get(j * out..(j + 1) * out).ok_or(Error::WeightShape)?;
        let r0 = (cfg.bev_x + i) * out;
        let row = self.pos.get(r0..r0 + out).ok_or(Error::WeightShape)?;
        #[cfg(all(target_arch = "arm", feature = "dsp"))]
        {
            let zx = q.input.zero_point;
            // The DSP rows of the linear layers (the same exact sums, tested against them).
            use crate::kernels::linear_i8::{linear_i8_acc_dsp_using, linear_i8_dsp_scratch_words};
            let mut start = [0i32; MAX_OFFSETS];
            let mut acc = [0i32; MAX_OFFSETS];
            let mut scratch = [0u32; MAX_WIDTH / 2];
            if out <= MAX_OFFSETS && linear_i8_dsp_scratch_words(n_in) <= scratch.len() {
                for (s, ((&b, &c), &r)) in start.iter_mut().zip(q.bias.iter().zip(col).zip(row)) {
                    *s = b.wrapping_add(c).wrapping_add(r);
                }
                let w = q.weight.get(..n_in * out).ok_or(Error::WeightShape)?;
                linear_i8_acc_dsp_using::<crate::kernels::dsp::Native>(
                    x,
                    zx,
                    w,
                    &start[..out],
                    &mut scratch,
                    &mut acc[..out],
                )?;
                for (o, &a) in acc[..out].iter().enumerate() {
                    f(o, requantize(a, self.rq[o], q.rule));
                }
                return Ok(());
            }
        }
        // Exact: the bound checked in `new` keeps every partial sum in i32, so the zero-point
        // fold `Σ w·(x − zx) = Σ w·x − zx·Σ w`, done once in `new`, gives the same sum; four
        // rows per step (`dot4_i8`, NEON on AArch64), a last partial group repeats its last row.
        let w = q.weight.get(..n_in * out).ok_or(Error::WeightShape)?;
        let rowof = |o: usize| {
            w.get(o.min(out.saturating_sub(1)) * n_in..).map_or(&[][..], |r| &r[..n_in.min(r.len())])
        };
        let mut o0 = 0;
        while o0 < out {
            let dots =
                crate::kernels::dsp::dot4_i8([rowof(o0), rowof(o0 + 1), rowof(o0 + 2), rowof(o0 + 3)], x);
            for (k, &d) in dots.iter().enumerate().take(out - o0) {
                let o = o0 + k;
                let acc = self.fold(o).wrapping_add(col[o]).wrapping_add(row[o]).wrapping_add(d);
                f(o, requantize(acc, self.rq[o], q.rule));
            }
            o0 += 4;
        }
        Ok(())
    }
}

/// The exp table of an attention-logit layer: the 256 entries after its positional tables.
pub(crate) fn exp_table(cfg: &ModelConfig, l: &LayerW) -> Result<ExpTable> {
    let q = l.int8()?;
    let start = (cfg.bev_x + cfg.bev_y) * l.out_ch;
    check_len(start + 256, q.table.len())?;
    let mut entries = [0u32; 256];
    for (e, &v) in entries.iter_mut().zip(&q.table[start..]) {
        if !(0..=1 << EXP_FRAC).contains(&v) {
            return Err(Error::Quant(QuantError::TableParam));
        }
        *e = v as u32;
    }
    if entries[0] != 1 << EXP_FRAC {
        return Err(Error::Quant(QuantError::TableParam));
    }
    Ok(ExpTable { entries })
}

pub(crate) fn check_config(cfg: &ModelConfig) -> Result<()> {
    let c = cfg.context_channels;
    let e = cfg.mfa_embed;
    let bad = |expected: usize, got: usize| Err(Error::ShapeMismatch { expected, got });
    if 2 * c > MAX_WIDTH {
        return bad(MAX_WIDTH, 2 * c);
    }
    if e > MAX_WIDTH {
        return bad(MAX_WIDTH, e);
    }
    if cfg.mfa_ffn > MAX_FFN {
        return bad(MAX_FFN, cfg.mfa_ffn);
    }
    if cfg.mfa_offsets() > MAX_OFFSETS || cfg.mfa_logits() > MAX_OFFSETS {
        return bad(MAX_OFFSETS, cfg.mfa_offsets());
    }
    if cfg.mfa_logits() / cfg.mfa_heads > MAX_HEAD_LOGITS {
        return bad(MAX_HEAD_LOGITS, cfg.mfa_logits() / cfg.mfa_heads);
    }
    Ok(())
}

/// The int8 dense MFA of the frame (module docs): reads `Bev` (or `bev`), writes `MfaOut`.
pub fn run(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    bev: Option<&[f32]>,
    diag: &mut MfaDiag,
) -> Result<()> {
    cfg.check()?;
    check_config(cfg)?;
    if cfg.mfa_sparse() {
        return crate::stages::mfa_sparse_i8::run(cfg, w, arena, bev, diag);
    }
    *diag = MfaDiag::default();
    let zx = normalize(cfg, w, arena, bev)?;
    diag.queries = cfg.bev_cells() as u32;
    diag.ln_cells = cfg.bev_cells() as u64;
    let mut x_zp = zx;
    for l in 0..cfg.mfa_layers {
        values(cfg, w, l, arena)?;
        x_zp = attend(cfg, w, l, arena, x_zp, diag)?;
    }
    if output_q(cfg, w)?.zero_point != x_zp {
        return Err(Error::QuantChain);
    }
    Ok(())
}

/// The parameters of the int8 `mfa.out` (the last FFN LayerNorm's output), which are the
/// temporal stack's: [`Error::QuantChain`] when the reduce_conv's input parameters differ (the
/// stack copies the codes).
pub fn output_q(cfg: &ModelConfig, w: &ModelWeights) -> Result<QParams> {
    let l = u8::try_from(cfg.mfa_layers.checked_sub(1).ok_or(Error::WeightMissing)?)
        .map_err(|_| Error::WeightMissing)?;
    let last = w.layer(LayerId::MfaNorm2 { l })?.output_q()?;
    // A configuration without temporal fusion has no reduce_conv (and no stack).
    if let Ok(Some(q)) = crate::stages::temporal::stack_q(w) {
        if q.zero_point != last.zero_point || q.scale.to_bits() != last.scale.to_bits() {
            return Err(Error::QuantChain);
        }
    }
    Ok(last)
}

/// Step 1: quantize and normalise every cell into `MfaZ`, `q0` into the first bytes of
/// `MfaOut` (feature-major). Returns q0's zero point.
fn normalize(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, ext: Option<&[f32]>) -> Result<i32> {
    let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
    let c2 = 2 * c;
    let ln = [Ln::new(w.layer(LayerId::MfaNormImg)?)?, Ln::new(w.layer(LayerId::MfaNormPts)?)?];
    let proj_l = w.layer(LayerId::MfaInputProj)?;
    let zz = ln[0].output.zero_point;
    let proj = LinQ::<MAX_WIDTH>::new(proj_l, zz, Activation::None)?;
    if ln[1].output.zero_point != zz {
        return Err(Error::QuantChain);
    }
    for (n, &id) in ln.iter().zip(&[LayerId::MfaNormImg, LayerId::MfaNormPts]) {
        check_len(c, w.layer(id)?.out_ch)?;
        check_len(c, n.gamma.len())?;
    }
    let [bev_b, z_b, out_b] = arena.views([BufferId::Bev, BufferId::MfaZ, BufferId::MfaOut])?;
    let own: &[f32] = cast(bev_b)?;
    let bev = ext.unwrap_or(own);
    check_len(c2 * cells, bev.len())?;
    let z: &mut [i8] =
        cast_mut(z_b.get_mut(..c2 * cells).ok_or(Error::ShapeMismatch { expected: c2 * cells, got: 0 })?)?;
    let out: &mut [i8] =
        cast_mut(out_b.get_mut(..e * cells).ok_or(Error::ShapeMismatch { expected: e * cells, got: 0 })?)?;
    let mut tin = [0i16; MAX_WIDTH];
    let mut x0 = [0i8; MAX_WIDTH];
    for q in 0..cells {
        let row = &mut z[q * c2..(q + 1) * c2];
        for (m, (n, dst)) in ln.iter().zip(row.chunks_exact_mut(c)).enumerate() {
            for (ch, t) in tin.iter_mut().enumerate().take(c) {
                *t = quantize_i16(bev[(m * c + ch) * cells + q], n.input.scale);
            }
            n.run(&tin[..c], dst)?;
        }
        proj.run(row, &mut x0[..e])?;
        for (ch, &v) in x0[..e].iter().enumerate() {
            out[ch * cells + q] = v;
        }
    }
    proj_l.output_q().map(|p| p.zero_point)
}

/// Step 2: the value maps of layer `l` (cell-major i8).
fn values(cfg: &ModelConfig, w: &ModelWeights, l: usize, arena: &mut Arena) -> Result<()> {
    let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
    let l8 = l as u8;
    let zz = w.layer(LayerId::MfaNormImg)?.output_q()?.zero_point;
    let layers = [w.layer(LayerId::MfaValueImg { l: l8 })?, w.layer(LayerId::MfaValuePts { l: l8 })?];
    let [z_b, vi_b, vr_b] = arena.views([BufferId::MfaZ, BufferId::MfaValueImg, BufferId::MfaValueRad])?;
    let z: &[i8] =
        cast(z_b.get(..2 * c * cells).ok_or(Error::ShapeMismatch { expected: 2 * c * cells, got: 0 })?)?;
    for (m, (layer, vb)) in layers.iter().zip([vi_b, vr_b]).enumerate() {
        let layer = LinQ::<MAX_WIDTH>::new(layer, zz, Activation::None)?;
        let v: &mut [i8] =
            cast_mut(vb.get_mut(..e * cells).ok_or(Error::ShapeMismatch { expected: e * cells, got: 0 })?)?;
        for (q, dst) in v.chunks_exact_mut(e).enumerate() {
            let src = &z[q * 2 * c + m * c..q * 2 * c + (m + 1) * c];
            layer.run(src, dst)?;
        }
    }
    Ok(())
}

/// A cell-major int8 value map (`width × height` cells of `e` channels, zero point `z_v`).
pub struct ValueMap<'v> {
    /// The values, `[cell][e]`.
    pub v: &'v [i8],
    /// Channels per cell.
    pub e: usize,
    /// Map width X.
    pub width: usize,
    /// Map height Y.
    pub height: usize,
    /// Zero point of the values.
    pub zero_point: i32,
}

impl ValueMap<'_> {
    /// One head's samples of one modality for the query at `(i, j)` (row, column), §18:
    /// for each point k, `w_q = 256·j + offsets[2k]`, `h_q = 256·i + offsets[2k + 1]`
    /// (Q.8 cells, saturating), its corners by `corners_q8` (strict out-of-range rule), the
    /// sample `Σ_c w_c·(v_c[h0 + ch] − z_v)` in i32 (`tmp`), and
    /// `acc[ch] = Σ_k a_k·sample_k[ch]` in i64 (`acc` is overwritten). Returns the number of
    /// points with no corner on the map.
    pub fn sample_head(
        &self,
        h0: usize,
        (i, j): (usize, usize),
        offsets: &[i32],
        weights: &[u16],
        tmp: &mut [i32],
        acc: &mut [i64],
    ) -> Result<u32> {
        check_len(2 * weights.len(), offsets.len())?;
        check_len(acc.len(), tmp.len())?;
        acc.fill(0);
        let mut missed = 0;
        let row = i32::try_from(i).map_err(|_| Error::ShapeMismatch { expected: self.height, got: i })?;
        let col = i32::try_from(j).map_err(|_| Error::ShapeMismatch { expected: self.width, got: j })?;
        for (xy, &a) in offsets.chunks_exact(2).zip(weights) {
            let w_q = col.saturating_mul(1 << SAMPLE_FRAC).saturating_add(xy[0]);
            let h_q = row.saturating_mul(1 << SAMPLE_FRAC).saturating_add(xy[1]);
            let taps = corners_q8(w_q, h_q, self.width, self.height);
            if taps.count == 0 {
                missed += 1;
                continue;
            }
            tmp.fill(0);
            accumulate_i8(self.v, self.e, h0, self.zero_point, &taps, tmp)?;
            for (s, &t) in acc.iter_mut().zip(tmp.iter()) {
                // |t| < 2^24, a ≤ 2^16: each term < 2^40, at most 16 points.
                *s += a as i64 * t as i64;
            }
        }
        Ok(missed)
    }
}

/// Steps 3e–3g of one layer, checked once: LN1 of the attention residual, the FFN, its residual
/// add (`<norm2>.add` = t, A, B, z_a, z_b, z_y, rounded once onto LN2's 16-bit input grid) and
/// LN2. Dense (§18) and sparse (§18.1) MFA share it.
pub(crate) struct FfnBlock<'a> {
    pub(crate) ln1: Ln<'a>,
    pub(crate) ln2: Ln<'a>,
    ffn1: LinQ<'a, MAX_FFN>,
    ffn2: LinQ<'a, MAX_WIDTH>,
    add2: AddI8,
}

impl<'a> FfnBlock<'a> {
    pub(crate) fn new(cfg: &ModelConfig, w: &'a ModelWeights, l: u8) -> Result<Self> {
        let e = cfg.mfa_embed;
        let ln1 = Ln::new(w.layer(LayerId::MfaNorm1 { l })?)?;
        let ln2 = Ln::new(w.layer(LayerId::MfaNorm2 { l })?)?;
        let ffn1_l = w.layer(LayerId::MfaFfn1 { l })?;
        let ffn2_l = w.layer(LayerId::MfaFfn2 { l })?;
        let ffn1 = LinQ::new(ffn1_l, ln1.output.zero_point, Activation::Relu)?;
        let ffn2 = LinQ::new(ffn2_l, ffn1_l.output_q()?.zero_point, Activation::None)?;
        check_len(e, ln1.gamma.len())?;
        check_len(e, ln2.gamma.len())?;
        let add2 = w.layer(LayerId::MfaNorm2 { l })?.int8()?.add;
        check_len(FFN_ADD_LEN, add2.len())?;
        let t2 = u32::try_from(add2[0]).map_err(|_| Error::Quant(QuantError::RequantInvalid))?;
        let add2 = AddI8::new(add2[3], add2[4], add2[1], add2[2], t2, add2[5], false)?;
        if [add2.a_zero_point, add2.b_zero_point, add2.output_zero_point]
            != [ln1.output.zero_point, ffn2_l.output_q()?.zero_point, ln2.input.zero_point]
        {
            return Err(Error::QuantChain);
        }
        Ok(Self { ln1, ln2, ffn1, ffn2, add2 })
    }

    /// From the attention residual `y` (LN1's input grid, overwritten) to the layer's output `x`
    /// (LN2's int8 grid); `x1`, `hidden` and `f` are scratch of E, FFN and E elements.
    pub(crate) fn run(
        &self,
        y: &mut [i16],
        x1: &mut [i8],
        hidden: &mut [i8],
        f: &mut [i8],
        x: &mut [i8],
    ) -> Result<()> {
        self.ln1.run(y, x1)?;
        self.ffn1.run(x1, hidden)?;
        self.ffn2.run(hidden, f)?;
        for ((yv, &a), &b) in y.iter_mut().zip(x1.iter()).zip(f.iter()) {
            *yv = ffn_residual(&self.add2, a, b);
        }
        self.ln2.run(y, x)
    }
}

/// Step 3: layer `l` for every query; returns the zero point of its output (LN2's).
fn attend(
    cfg: &ModelConfig,
    w: &ModelWeights,
    l: usize,
    arena: &mut Arena,
    x_zp: i32,
    diag: &mut MfaDiag,
) -> Result<i32> {
    let (cells, e, heads) = (cfg.bev_cells(), cfg.mfa_embed, cfg.mfa_heads);
    let (bx, by) = (cfg.bev_x, cfg.bev_y);
    let (k_pts, hd) = (cfg.mfa_points, cfg.mfa_head_dim());
    let mk = MFA_MODALITIES * k_pts;
    let l8 = l as u8;
    let off_l = PosLinear::new(cfg, w.layer(LayerId::MfaOffsets { l: l8 })?, x_zp)?;
    let att_layer = w.layer(LayerId::MfaAttnWeights { l: l8 })?;
    let att_l = PosLinear::new(cfg, att_layer, x_zp)?;
    let att_q = att_layer.output_q()?;
    let exp = exp_table(cfg, att_layer)?;
    let vq = [
        w.layer(LayerId::MfaValueImg { l: l8 })?.output_q()?,
        w.layer(LayerId::MfaValuePts { l: l8 })?.output_q()?,
    ];
    let ffn = FfnBlock::new(cfg, w, l8)?;
    let ln1 = &ffn.ln1;
    check_len(cfg.mfa_offsets(), off_l.l.out_ch)?;
    check_len(cfg.mfa_logits(), att_l.l.out_ch)?;
    // Fused attention residual (t, A_img, A_rad, A_x, z_img, z_rad, z_x, z_y).
    let add1 = w.layer(LayerId::MfaNorm1 { l: l8 })?.int8()?.add;
    check_len(ATTN_ADD_LEN, add1.len())?;
    let t1 = u32::try_from(add1[0]).map_err(|_| Error::Quant(QuantError::RequantInvalid))?;
    let a1 = [add1[1], add1[2], add1[3]];
    if t1 > ATTN_SHIFT_MAX || a1.iter().any(|&a| a < 0) {
        return Err(Error::Quant(QuantError::RequantInvalid));
    }
    if [add1[4], add1[5], add1[6], add1[7]]
        != [vq[0].zero_point, vq[1].zero_point, x_zp, ln1.input.zero_point]
    {
        return Err(Error::QuantChain);
    }
    let [vi_b, vr_b, out_b] =
        arena.views([BufferId::MfaValueImg, BufferId::MfaValueRad, BufferId::MfaOut])?;
    let v_img: &[i8] =
        cast(vi_b.get(..e * cells).ok_or(Error::ShapeMismatch { expected: e * cells, got: 0 })?)?;
    let v_rad: &[i8] =
        cast(vr_b.get(..e * cells).ok_or(Error::ShapeMismatch { expected: e * cells, got: 0 })?)?;
    let out: &mut [i8] =
        cast_mut(out_b.get_mut(..e * cells).ok_or(Error::ShapeMismatch { expected: e * cells, got: 0 })?)?;
    let mut x = [0i8; MAX_WIDTH];
    let mut y = [0i16; MAX_WIDTH];
    let mut x1 = [0i8; MAX_WIDTH];
    let mut f = [0i8; MAX_WIDTH];
    let mut hidden = [0i8; MAX_FFN];
    let mut off = [0i32; MAX_OFFSETS];
    let mut logits = [0i8; MAX_OFFSETS];
    let mut s = [[0i64; MAX_WIDTH]; MFA_MODALITIES];
    let mut tmp = [0i32; MAX_WIDTH];
    let (x, y, x1, f) = (&mut x[..e], &mut y[..e], &mut x1[..e], &mut f[..e]);
    let hidden = &mut hidden[..cfg.mfa_ffn];
    for q in 0..cells {
        let (i, j) = (q / bx, q % bx);
        for (ch, v) in x.iter_mut().enumerate() {
            *v = out[ch * cells + q];
        }
        off_l.run(cfg, x, i, j, |o, r| off[o] = r)?;
        att_l.run(cfg, x, i, j, |o, r| logits[o] = saturate_i8(r, att_q.zero_point))?;
        for h in 0..heads {
            let mut a = [0u16; MAX_HEAD_LOGITS];
            softmax_q15(&logits[h * mk..(h + 1) * mk], &exp, &mut a[..mk])?;
            for (m, sm) in s.iter_mut().enumerate() {
                let v = if m == 0 { v_img } else { v_rad };
                let first = (h * mk + m * k_pts) * 2;
                let offsets = off.get(first..first + 2 * k_pts).ok_or(Error::WeightShape)?;
                let weights = a.get(m * k_pts..(m + 1) * k_pts).ok_or(Error::WeightShape)?;
                let map = ValueMap { v, e, width: bx, height: by, zero_point: vq[m].zero_point };
                let missed =
                    map.sample_head(h * hd, (i, j), offsets, weights, &mut tmp[..hd], &mut sm[..hd])?;
                diag.samples += k_pts as u64;
                diag.off_map += missed as u64;
            }
            let head = h * hd..(h + 1) * hd;
            for (((yv, &xv), &si), &sr) in y[head.clone()].iter_mut().zip(&x[head]).zip(&s[0]).zip(&s[1]) {
                *yv = attn_residual(si, sr, xv as i32 - x_zp, t1, a1);
            }
        }
        ffn.run(y, x1, hidden, f, x)?;
        for (ch, &v) in x.iter().enumerate() {
            out[ch * cells + q] = v;
        }
    }
    Ok(ffn.ln2.output.zero_point)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_support::Lcg;
    use std::vec::Vec;

    /// Independent reference of one sample (f64, the f32 path's formulas): position in cells
    /// `w_im = j + off_x/256`, `h_im = i + off_y/256`, strict bounds, floor corners, products
    /// of the fractional weights, scaled by 2^16.
    #[allow(clippy::too_many_arguments)] // the map, the head slice, the query and the offset
    fn reference_sample(
        v: &[i8],
        e: usize,
        h0: usize,
        hd: usize,
        z: i32,
        (bx, by): (usize, usize),
        (i, j): (usize, usize),
        off: (i32, i32),
    ) -> Option<Vec<f64>> {
        let w_im = j as f64 + off.0 as f64 / 256.0;
        let h_im = i as f64 + off.1 as f64 / 256.0;
        if !(h_im > -1.0 && w_im > -1.0 && h_im < by as f64 && w_im < bx as f64) {
            return None;
        }
        let (hl, wl) = (h_im.floor(), w_im.floor());
        let (lh, lw) = (h_im - hl, w_im - wl);
        let mut s = std::vec![0.0f64; hd];
        for (dr, dc, wt) in [
            (0, 0, (1.0 - lh) * (1.0 - lw)),
            (0, 1, (1.0 - lh) * lw),
            (1, 0, lh * (1.0 - lw)),
            (1, 1, lh * lw),
        ] {
            let (r, c) = (hl as i64 + dr, wl as i64 + dc);
            if r >= 0 && c >= 0 && (r as usize) < by && (c as usize) < bx {
                let cell = r as usize * bx + c as usize;
                for (ch, sv) in s.iter_mut().enumerate() {
                    *sv += wt * 65536.0 * (v[cell * e + h0 + ch] as i32 - z) as f64;
                }
            }
        }
        Some(s)
    }

    #[test]
    fn samples_equal_the_reference_with_hand_worked_corners() {
        // 3 × 2 map, 3 channels per cell, head of 2 channels from channel 1, zero point 3.
        let (bx, by, e) = (3usize, 2usize, 3usize);
        let v: Vec<i8> = (0..bx * by * e).map(|k| ((k * 37) % 256) as u8 as i8).collect();
        let map = ValueMap { v: &v, e, width: bx, height: by, zero_point: 3 };
        // Query (row 0, column 1). Points: (+64, −32): h_q = −32 → row −1 absent, weights
        // lh·hw = 224·192, lh·lw = 224·64 on (0, 1), (0, 2); (−300, 0): w_q = −44 → column −1
        // absent, (0, 0) weight 256·212, (1, 0) weight 0; (0, +512): h_q = 512 = 256·H, off the
        // map (strict); (−256, 0): w_q = 0 → exactly cell (0, 0).
        let offs = [64, -32, -300, 0, 0, 512, -256, 0];
        let a = [20000u16, 8000, 4000, 768];
        let mut tmp = [0i32; 2];
        let mut acc = [0i64; 2];
        let missed = map.sample_head(1, (0, 1), &offs, &a, &mut tmp, &mut acc).unwrap();
        assert_eq!(missed, 1);
        let d = |cell: usize, ch: usize| (v[cell * e + 1 + ch] as i32 - 3) as i64;
        let hand: Vec<i64> = (0..2)
            .map(|ch| {
                20000 * (224 * 192 * d(1, ch) + 224 * 64 * d(2, ch))
                    + 8000 * (256 * 212 * d(0, ch))
                    + 768 * 65536 * d(0, ch)
            })
            .collect();
        assert_eq!(acc.to_vec(), hand);
        // Random positions, also far outside and on the borders, against the f64 reference.
        let mut rng = Lcg(5);
        let (bx, by, e, hd) = (7usize, 5usize, 8usize, 4usize);
        let v: Vec<i8> = (0..bx * by * e).map(|_| (rng.next() * 127.0) as i8).collect();
        let map = ValueMap { v: &v, e, width: bx, height: by, zero_point: -7 };
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..2000 {
            let (i, j) =
                ((rng.next().abs() * by as f32) as usize % by, (rng.next().abs() * bx as f32) as usize % bx);
            let off = ((rng.next() * 1300.0) as i32, (rng.next() * 1000.0) as i32);
            let mut tmp = [0i32; 4];
            let mut acc = [0i64; 4];
            let missed = map.sample_head(4, (i, j), &[off.0, off.1], &[32768], &mut tmp, &mut acc).unwrap();
            match reference_sample(&v, e, 4, hd, -7, (bx, by), (i, j), off) {
                None => {
                    assert_eq!((missed, acc), (1, [0; 4]));
                    misses += 1;
                }
                Some(r) => {
                    assert_eq!(missed, 0);
                    for (g, want) in acc.iter().zip(&r) {
                        assert_eq!(*g as f64, want * 32768.0, "({i}, {j}) {off:?}");
                    }
                    hits += 1;
                }
            }
        }
        assert!(hits > 300 && misses > 300, "{hits} {misses}");
        assert!(map.sample_head(0, (0, 0), &[0], &[1], &mut [0; 4], &mut [0; 4]).is_err());
    }

    #[test]
    fn fused_residuals_round_once_half_up() {
        // t = 0, unit multipliers: S = ±2^30 is ±½ of the output unit 2^31.
        assert_eq!(attn_residual(1 << 30, 0, 0, 0, [1, 1, 1]), 1);
        assert_eq!(attn_residual(-(1 << 30), 0, 0, 0, [1, 1, 1]), 0);
        assert_eq!(attn_residual(-(1 << 30) - 1, 0, 0, 0, [1, 1, 1]), -1);
        // dx·A_x/2^t = 5/4 → 1; 6/4 → 2 (tie up); −6/4 → −1.
        assert_eq!(attn_residual(0, 0, 1, 2, [0, 0, 5]), 1);
        assert_eq!(attn_residual(0, 0, 1, 2, [0, 0, 6]), 2);
        assert_eq!(attn_residual(0, 0, -1, 2, [0, 0, 6]), -1);
        // Saturation at ±(2^15 − 1), never −2^15.
        assert_eq!(attn_residual(0, 0, 255, 0, [0, 0, i32::MAX]), 32767);
        assert_eq!(attn_residual(i64::MIN / 4, 0, -255, 0, [i32::MAX, 0, i32::MAX]), -32767);
        // Against the exact rational (f64, small operands) and the host multipliers.
        let mut rng = Lcg(9);
        for _ in 0..5000 {
            let (si, sr) = ((rng.next() * 2e11) as i64, (rng.next() * 2e11) as i64);
            let dx = (rng.next() * 255.0) as i32;
            let scales = [0.02 + rng.next().abs() * 0.01, 0.03 + rng.next().abs() * 0.01, 0.025f32, 1.5e-4];
            let (t, a) = attn_residual_multipliers(scales[0], scales[1], scales[2], scales[3]).unwrap();
            assert!(a.iter().all(|&m| m >= 0) && t <= ATTN_SHIFT_MAX);
            assert!(a.iter().any(|&m| m as i64 * 2 > i32::MAX as i64), "{t} {a:?}: t not the largest");
            let exact_int = (si as f64 * a[0] as f64 + sr as f64 * a[1] as f64) / 2f64.powi(t as i32 + 31)
                + dx as f64 * a[2] as f64 / 2f64.powi(t as i32);
            let got = attn_residual(si, sr, dx, t, a) as f64;
            assert!((got - exact_int.clamp(-32767.0, 32767.0)).abs() <= 0.5 + 1e-9, "{got} vs {exact_int}");
            // The multipliers represent the real sum within ½ LSB plus their rounding.
            let real = (si as f64 * scales[0] as f64 + sr as f64 * scales[1] as f64) * 2f64.powi(-31)
                / scales[3] as f64
                + dx as f64 * scales[2] as f64 / scales[3] as f64;
            if real.abs() < 32000.0 {
                assert!((got - real).abs() <= 0.5 + 1e-3 * (1.0 + real.abs() * 1e-3), "{got} vs {real}");
            }
        }
        assert!(attn_residual_multipliers(0.0, 1.0, 1.0, 1.0).is_err());
        assert!(attn_residual_multipliers(1.0, 1.0, 1e30, 1e-30).is_err());
        // The FFN sum: §12 with the 16-bit clamp.
        let p = AddI8::new(-3, 10, 3, 1, 1, 0, false).unwrap();
        assert_eq!(ffn_residual(&p, -3, 11), 1); // (0 + 1) / 2 = ½ → 1
        assert_eq!(ffn_residual(&p, -4, 10), -1); // −3/2 → −1
        assert_eq!(ffn_residual(&p, -5, 10), -3); // −6/2
        let big = AddI8::new(0, 0, i32::MAX, i32::MAX, 0, 0, false).unwrap();
        assert_eq!(ffn_residual(&big, 127, 127), 32767);
        assert_eq!(ffn_residual(&big, -128, -128), -32767);
    }

    #[test]
    fn input_quantization_to_sixteen_bits() {
        assert_eq!(quantize_i16(0.5, 0.25), 2);
        assert_eq!(quantize_i16(0.125, 0.25), 1); // ½ step: ties toward +∞
        assert_eq!(quantize_i16(-0.125, 0.25), 0);
        assert_eq!(quantize_i16(1e9, 0.25), 32767);
        assert_eq!(quantize_i16(-1e9, 0.25), -32767);
        assert_eq!(quantize_i16(f32::NAN, 0.25), 0);
    }
}
