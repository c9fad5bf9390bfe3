//! Fixed-point non-linearities of the int8 path (CRN-SPEC §10): tables generated on the host
//! in f64 and integer-only evaluation on the target.
//!
//! - [`LutI8`] / [`LutU8`]: 256-entry tables `int8 → int8/u8` for any elementwise function of
//!   one quantized tensor (the radar occupancy sigmoid, the heatmap sigmoid):
//!   `entry[q + 128] = clamp(⌊f(s_x·(q − z_x)) / s_y + ½⌋ + z_y)`, computed in f64 with libm.
//!   Error ≤ ½ output LSB wherever the entry is not saturated (tested on every entry).
//! - [`ExpTable`] + [`softmax_q15`]: softmax of int8 logits. `j = max − q ∈ [0, 255]` indexes
//!   `e[j] = ⌊exp(−s_x·j)·2^22 + ½⌋` (Q0.22, `e[0] = 2^22`); the row sum (u32, ≤ 1023 values)
//!   is inverted once, `r = ⌊2^53 / sum⌋`, and each probability is
//!   `p = ⌊(e·r + 2^37) / 2^38⌋` in Q0.15 (u16, 1.0 = 32768).
//! - [`rsqrt`], [`layer_norm_stats`], [`layer_norm_normalise`]: integer LayerNorm statistics
//!   and the normalised value `(x − mean)/sqrt(var + eps)` in Q.12, with a fixed-point Newton
//!   reciprocal square root (relative error < 2^−28); [`layer_norm_i8`] adds the per-channel
//!   affine prepared on the host by [`layer_norm_affine`] and writes int8.
//!
//! All formulas are repeated with their fraction widths in `docs/int8-contract.md`.

use super::{check_len, check_zero_point, QParams, QuantError, Result};

/// Index of an int8 value in a 256-entry table: `q + 128`.
#[inline(always)]
const fn index(q: i8) -> usize {
    (q as u8 ^ 0x80) as usize
}

/// Host side: `⌊v + ½⌋` (ties toward +∞) as i64, saturating, NaN → 0.
fn round_half_up(v: f64) -> i64 {
    let r = libm::floor(v + 0.5);
    if r.is_nan() {
        0
    } else {
        r.clamp(-9.0e15, 9.0e15) as i64
    }
}

/// The logistic function in f64, without overflow for large |x|.
pub fn sigmoid_f64(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + libm::exp(-x))
    } else {
        let e = libm::exp(x);
        e / (1.0 + e)
    }
}

/// A 256-entry `int8 → int8` table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LutI8 {
    /// `entries[q + 128]` is the output for input `q`.
    pub entries: [i8; 256],
}

impl LutI8 {
    /// Host side: the table of `f` from `input` to `output` quantization (see the module doc).
    pub fn build(f: impl Fn(f64) -> f64, input: QParams, output: QParams) -> Result<Self> {
        check_params(input, output.scale)?;
        check_zero_point(output.zero_point)?;
        let mut entries = [0i8; 256];
        for (i, e) in entries.iter_mut().enumerate() {
            let x = input.scale as f64 * (i as i64 - 128 - input.zero_point as i64) as f64;
            let q = round_half_up(f(x) / output.scale as f64) + output.zero_point as i64;
            *e = q.clamp(i8::MIN as i64, i8::MAX as i64) as i8;
        }
        Ok(LutI8 { entries })
    }

    /// Host side: the sigmoid table.
    pub fn sigmoid(input: QParams, output: QParams) -> Result<Self> {
        Self::build(sigmoid_f64, input, output)
    }

    /// Target: one lookup.
    #[inline(always)]
    pub fn lookup(&self, q: i8) -> i8 {
        self.entries[index(q)]
    }
}

/// A 256-entry `int8 → u8` table (output `real = scale · (u − zero_point)`, zero point in
/// [0, 255]; a probability in [0, 1] with scale 1/255 and zero point 0, say).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LutU8 {
    /// `entries[q + 128]` is the output for input `q`.
    pub entries: [u8; 256],
}

impl LutU8 {
    /// Host side: the table of `f`; the output zero point is in [0, 255].
    pub fn build(
        f: impl Fn(f64) -> f64,
        input: QParams,
        output_scale: f32,
        output_zero_point: i32,
    ) -> Result<Self> {
        check_params(input, output_scale)?;
        if !(0..=255).contains(&output_zero_point) {
            return Err(QuantError::ZeroPointInvalid);
        }
        let mut entries = [0u8; 256];
        for (i, e) in entries.iter_mut().enumerate() {
            let x = input.scale as f64 * (i as i64 - 128 - input.zero_point as i64) as f64;
            let q = round_half_up(f(x) / output_scale as f64) + output_zero_point as i64;
            *e = q.clamp(0, 255) as u8;
        }
        Ok(LutU8 { entries })
    }

    /// Host side: the sigmoid table.
    pub fn sigmoid(input: QParams, output_scale: f32, output_zero_point: i32) -> Result<Self> {
        Self::build(sigmoid_f64, input, output_scale, output_zero_point)
    }

    /// Target: one lookup.
    #[inline(always)]
    pub fn lookup(&self, q: i8) -> u8 {
        self.entries[index(q)]
    }
}

fn check_params(input: QParams, output_scale: f32) -> Result<()> {
    check_zero_point(input.zero_point)?;
    if !(input.scale.is_finite() && input.scale > 0.0 && output_scale.is_finite() && output_scale > 0.0) {
        return Err(QuantError::ScaleInvalid);
    }
    Ok(())
}

/// Fraction bits of the softmax exp table: `e[0] = 2^22` represents 1.0.
pub const EXP_FRAC: u32 = 22;
/// Fraction bits of the softmax output: probability 1.0 = 2^15.
pub const SOFTMAX_OUT_FRAC: u32 = 15;
/// Longest softmax row: 1023 · 2^22 < 2^32 keeps the row sum in u32.
pub const SOFTMAX_MAX_LEN: usize = 1023;
/// Fraction bits of the row reciprocal `r = ⌊2^53 / sum⌋` (≤ 2^31 because sum ≥ 2^22).
pub const RECIP_BITS: u32 = EXP_FRAC + 31;

/// `e[j] = ⌊exp(−s_x·j)·2^22 + ½⌋` for `j = max − q ∈ [0, 255]` (the zero point cancels).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExpTable {
    /// Q0.22 weights, non-increasing, `entries[0] = 2^22`.
    pub entries: [u32; 256],
}

impl ExpTable {
    /// Host side: the table for logits of scale `input_scale` (the softmax temperature, if
    /// any, is folded in by the caller).
    pub fn build(input_scale: f32) -> Result<Self> {
        if !(input_scale.is_finite() && input_scale > 0.0) {
            return Err(QuantError::ScaleInvalid);
        }
        let mut entries = [0u32; 256];
        for (j, e) in entries.iter_mut().enumerate() {
            let v = libm::exp(-(input_scale as f64) * j as f64) * (1u64 << EXP_FRAC) as f64;
            *e = round_half_up(v).clamp(0, 1 << EXP_FRAC) as u32;
        }
        Ok(ExpTable { entries })
    }

    /// Target side: the table stored in a blob (i32 `[256]`). Checked: `entries[0] = 2^22`,
    /// every entry in `[0, 2^22]` and non-increasing (what [`ExpTable::build`] writes, and
    /// what keeps [`softmax_q15`]'s row sum below 2^32); otherwise [`QuantError::TableParam`].
    pub fn from_entries(stored: &[i32]) -> Result<Self> {
        check_len(256, stored.len())?;
        let mut entries = [0u32; 256];
        let mut prev = 1i64 << EXP_FRAC;
        if stored.first().map(|&e| i64::from(e)) != Some(prev) {
            return Err(QuantError::TableParam);
        }
        for (e, &v) in entries.iter_mut().zip(stored) {
            let v = i64::from(v);
            if !(0..=prev).contains(&v) {
                return Err(QuantError::TableParam);
            }
            prev = v;
            *e = v as u32;
        }
        Ok(ExpTable { entries })
    }
}

/// Target: softmax of one row of int8 logits into Q0.15 probabilities (`out[i]/2^15`).
///
/// 1. `max = max_i q_i`; `e_i = table[max − q_i]` (Q0.22);
/// 2. `sum = Σ_i e_i` (u32; ≥ 2^22 since the maximum contributes 2^22);
/// 3. `r = ⌊2^53 / sum⌋` (one u64 division per row; `r ≤ 2^31`);
/// 4. `out_i = ⌊(e_i·r + 2^37) / 2^38⌋` (u64 product ≤ 2^53).
///
/// Error against the exact softmax of `s_x·q`: table rounding ≤ 2^−23 per weight, the
/// truncated reciprocal < 2^−16 output LSB, the final rounding ½ LSB; the test bounds the total
/// at ½ + (n + 1)/256 LSB and reports the worst case seen. Rows longer than
/// [`SOFTMAX_MAX_LEN`] or empty are [`QuantError::TableParam`].
pub fn softmax_q15(logits: &[i8], table: &ExpTable, out: &mut [u16]) -> Result<()> {
    check_len(logits.len(), out.len())?;
    if logits.is_empty() || logits.len() > SOFTMAX_MAX_LEN {
        return Err(QuantError::TableParam);
    }
    let max = logits.iter().copied().max().unwrap_or(0) as i32;
    let weight = |q: i8| table.entries[(max - q as i32).clamp(0, 255) as usize];
    let sum = logits.iter().fold(0u32, |s, &q| s.saturating_add(weight(q))).max(1);
    let recip = (1u64 << RECIP_BITS) / sum as u64;
    let shift = RECIP_BITS - SOFTMAX_OUT_FRAC;
    for (o, &q) in out.iter_mut().zip(logits) {
        let p = (weight(q) as u64 * recip + (1u64 << (shift - 1))) >> shift;
        *o = p.min(u16::MAX as u64) as u16;
    }
    Ok(())
}

/// Initial guesses of `1/sqrt(x)` in Q2.30 for `x = m/2^32 ∈ [i/16, (i+1)/16)`, i = 4..15:
/// `round(2^30 / sqrt((i + ½)/16))` (checked against f64 in the tests).
const RSQRT_SEED: [u32; 12] = [
    2_024_667_000,
    1_831_380_208,
    1_684_624_773,
    1_568_300_315,
    1_473_161_629,
    1_393_471_397,
    1_325_455_684,
    1_266_516_759,
    1_214_800_200,
    1_168_942_037,
    1_127_913_670,
    1_090_922_784,
];

/// Newton steps of [`rsqrt`].
pub const RSQRT_ITERATIONS: usize = 3;

/// `1/sqrt(w) ≈ mantissa / 2^shift`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rsqrt {
    /// Q2.30 value in (2^30, 2^31].
    pub mantissa: u32,
    /// Total right shift, in [31, 62].
    pub shift: u32,
}

/// Target: integer reciprocal square root of `w ≥ 1` (0 is treated as 1).
///
/// 1. Normalise: `b` = bit length of `w`, `k = ⌊(b − 31)/2⌋`, `m = w·2^−2k` (a right shift
///    truncates when k > 0), so `m ∈ [2^30, 2^32)` and `x = m/2^32 ∈ [¼, 1)`;
/// 2. seed `Y = RSQRT_SEED[(m >> 28) − 4]` (Q2.30);
/// 3. three Newton steps `Y ← Y·(3 − x·Y²)/2`, each as
///    `Y2 = ⌊Y²/2^30⌋`, `t = ⌊m·Y2/2^32⌋`, `Y = ⌊Y·(3·2^30 − t)/2^31⌋` (u64, no overflow);
/// 4. `1/sqrt(w) ≈ Y / 2^(46 + k)`.
///
/// Relative error < 2^−28 for every w (tested on 1..2·10^5, random values up to 2^64 − 1).
pub fn rsqrt(w: u64) -> Rsqrt {
    let w = w.max(1);
    let b = 64 - w.leading_zeros() as i32;
    let k = (b - 31).div_euclid(2);
    let m = if k >= 0 { w >> (2 * k) as u32 } else { w << (-2 * k) as u32 };
    let seed = ((m >> 28) as usize).saturating_sub(4).min(RSQRT_SEED.len() - 1);
    let mut y = RSQRT_SEED[seed] as u64;
    for _ in 0..RSQRT_ITERATIONS {
        let y2 = (y * y) >> 30;
        let t = (m * y2) >> 32;
        y = (y * (3u64 << 30).saturating_sub(t)) >> 31;
    }
    Rsqrt { mantissa: y.min(u32::MAX as u64) as u32, shift: (46 + k) as u32 }
}

/// Largest LayerNorm width of the integer path (keeps `C·Σq²` and `D·mantissa` in i64).
pub const LN_MAX_CHANNELS: usize = 4096;
/// Fraction bits of the normalised LayerNorm value.
pub const LN_NORM_FRAC: u32 = 12;

/// Integer LayerNorm statistics of one position's C values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerNormStats {
    /// `Σ q_i`.
    pub sum: i32,
    /// `C·Σ q_i² − (Σ q_i)² = C²·var_q` exactly (biased variance, as PyTorch).
    pub c2_var: i64,
}

/// Target: exact integer statistics (the zero point cancels and is not needed).
pub fn layer_norm_stats(q: &[i8]) -> Result<LayerNormStats> {
    if q.is_empty() || q.len() > LN_MAX_CHANNELS {
        return Err(QuantError::TableParam);
    }
    let (mut sum, mut sq) = (0i32, 0i64);
    for &v in q {
        sum += v as i32;
        sq += (v as i32 * v as i32) as i64;
    }
    Ok(LayerNormStats { sum, c2_var: q.len() as i64 * sq - sum as i64 * sum as i64 })
}

/// Host side: the integer epsilon `E = max(1, ⌊C²·eps/s_x² + ½⌋)` of a LayerNorm of width C
/// on inputs of scale `s_x` (so that `V + E = C²·(var_q + eps/s_x²)`).
pub fn layer_norm_eps_q(channels: usize, eps: f64, input_scale: f32) -> Result<u64> {
    if channels == 0
        || channels > LN_MAX_CHANNELS
        || eps.is_nan()
        || eps < 0.0
        || !(input_scale.is_finite() && input_scale > 0.0)
    {
        return Err(QuantError::TableParam);
    }
    let c = channels as f64;
    Ok(round_half_up(c * c * eps / (input_scale as f64 * input_scale as f64)).clamp(1, 1 << 52) as u64)
}

/// Target: `n_i = (x_i − mean)/sqrt(var + eps)` in Q.12 (`out[i]/2^12`), from
/// `D_i = C·q_i − Σq` and `rsqrt(V + E)`: `out_i = ⌊(D_i·mantissa + 2^(shift−13)) / 2^(shift−12)⌋`
/// (i64, `|D_i·mantissa| < 2^51`). `|n_i| ≤ sqrt(C − 1)`, so `|out_i| < 2^18`.
pub fn layer_norm_normalise(q: &[i8], eps_q: u64, out: &mut [i32]) -> Result<()> {
    check_len(q.len(), out.len())?;
    let norm = Normaliser::new(q, eps_q)?;
    for (o, &v) in out.iter_mut().zip(q) {
        *o = norm.apply(v);
    }
    Ok(())
}

/// Statistics and reciprocal square root of one position, applied per value.
struct Normaliser {
    c: i64,
    sum: i64,
    mantissa: i64,
    shift: u32,
}

impl Normaliser {
    fn new(q: &[i8], eps_q: u64) -> Result<Self> {
        let stats = layer_norm_stats(q)?;
        let r = rsqrt((stats.c2_var as u64).saturating_add(eps_q));
        Ok(Normaliser {
            c: q.len() as i64,
            sum: stats.sum as i64,
            mantissa: r.mantissa as i64,
            shift: r.shift - LN_NORM_FRAC,
        })
    }

    #[inline(always)]
    fn apply(&self, v: i8) -> i32 {
        let d = self.c * v as i64 - self.sum;
        ((d * self.mantissa + (1i64 << (self.shift - 1))) >> self.shift) as i32
    }
}

/// Largest |G_i| of [`LayerNormAffine`] (i16 range, so `n·G` < 2^33 and a later DSP path can
/// use 16-bit multiplies).
pub const LN_GAMMA_MAX: i32 = (1 << 15) - 1;

/// The per-channel affine of the int8 LayerNorm, host-prepared for an output scale `s_y`:
/// `y_i = z_y + ⌊(n_i·G_i + B_i + 2^(sh−1)) / 2^sh⌋` saturated to int8, with `n_i` the Q.12
/// normalised value, `sh = 12 + frac`, `G_i = ⌊γ_i/s_y·2^frac + ½⌋` (|G_i| ≤ 2^15 − 1) and
/// `B_i = ⌊β_i/s_y·2^sh + ½⌋` (i64, clamped to ±2^50). `frac` is the largest value in
/// [0, 30] that keeps every |G_i| ≤ 2^15 − 1.
#[derive(Clone, Copy, Debug)]
pub struct LayerNormAffine<'a> {
    /// `G_i`.
    pub gamma: &'a [i32],
    /// `B_i`.
    pub beta: &'a [i64],
    /// Fraction bits of `G_i`.
    pub frac: u32,
    /// Output zero point.
    pub output_zero_point: i32,
}

/// Host side: fills `gamma_q`, `beta_q` from f32 γ, β for an output `(s_y, z_y)` and returns
/// the affine that borrows them.
pub fn layer_norm_affine<'a>(
    gamma: &[f32],
    beta: &[f32],
    output: QParams,
    gamma_q: &'a mut [i32],
    beta_q: &'a mut [i64],
) -> Result<LayerNormAffine<'a>> {
    check_len(gamma.len(), beta.len())?;
    check_len(gamma.len(), gamma_q.len())?;
    check_len(gamma.len(), beta_q.len())?;
    check_zero_point(output.zero_point)?;
    if !(output.scale.is_finite() && output.scale > 0.0) || gamma.iter().chain(beta).any(|v| !v.is_finite()) {
        return Err(QuantError::ScaleInvalid);
    }
    let sy = output.scale as f64;
    let max_g = gamma.iter().fold(0.0f64, |m, &g| m.max((g as f64 / sy).abs()));
    let mut frac = 30u32;
    while frac > 0 && max_g * libm::exp2(frac as f64) > LN_GAMMA_MAX as f64 - 0.5 {
        frac -= 1;
    }
    if max_g * libm::exp2(frac as f64) > LN_GAMMA_MAX as f64 - 0.5 {
        return Err(QuantError::TableParam);
    }
    let sh = (LN_NORM_FRAC + frac) as f64;
    for (((g, b), gq), bq) in gamma.iter().zip(beta).zip(gamma_q.iter_mut()).zip(beta_q.iter_mut()) {
        *gq = round_half_up(*g as f64 / sy * libm::exp2(frac as f64)) as i32;
        *bq = round_half_up(*b as f64 / sy * libm::exp2(sh)).clamp(-(1i64 << 50), 1i64 << 50);
    }
    Ok(LayerNormAffine { gamma: gamma_q, beta: beta_q, frac, output_zero_point: output.zero_point })
}

/// Target: the int8 LayerNorm of one position, `q` (C values) into `out` (C values):
/// [`layer_norm_normalise`]'s `n_i`, then the affine of [`LayerNormAffine`]. Integers only.
pub fn layer_norm_i8(q: &[i8], eps_q: u64, affine: &LayerNormAffine<'_>, out: &mut [i8]) -> Result<()> {
    check_len(q.len(), out.len())?;
    check_len(q.len(), affine.gamma.len())?;
    check_len(q.len(), affine.beta.len())?;
    check_zero_point(affine.output_zero_point)?;
    if affine.frac > 30 || affine.gamma.iter().any(|g| g.unsigned_abs() > LN_GAMMA_MAX as u32) {
        return Err(QuantError::TableParam);
    }
    let norm = Normaliser::new(q, eps_q)?;
    let sh = LN_NORM_FRAC + affine.frac;
    for (((o, &v), &g), &b) in out.iter_mut().zip(q).zip(affine.gamma).zip(affine.beta) {
        // |n·G| < 2^18·2^15, |B| ≤ 2^50: no i64 overflow.
        let acc = norm.apply(v) as i64 * g as i64 + b.clamp(-(1i64 << 50), 1i64 << 50);
        let r = (acc + (1i64 << (sh - 1))) >> sh;
        *o = super::saturate_i8(r.clamp(i32::MIN as i64, i32::MAX as i64) as i32, affine.output_zero_point);
    }
    Ok(())
}

/// Largest magnitude of a [`layer_norm_i16`] input (symmetric 16-bit grid).
pub const LN_I16_MAX: i32 = (1 << 15) - 1;

/// Target: the int8 LayerNorm of one position whose `C ≤ 4096` inputs are on a symmetric
/// 16-bit grid (`|q_i| ≤ 2^15 − 1`, zero point 0): the steps of [`layer_norm_i8`] with
/// `sum = Σ q_i` (i64), `V = C·Σ q_i² − sum²` (i64, `< 2^54`), `D_i = C·q_i − sum`
/// (`|D_i·Y| < 2^59`), then the same affine. `eps_q` is `E` for the 16-bit input scale.
/// A value beyond `±(2^15 − 1)` is [`QuantError::TableParam`].
pub fn layer_norm_i16(q: &[i16], eps_q: u64, affine: &LayerNormAffine<'_>, out: &mut [i8]) -> Result<()> {
    check_len(q.len(), out.len())?;
    check_len(q.len(), affine.gamma.len())?;
    check_len(q.len(), affine.beta.len())?;
    check_zero_point(affine.output_zero_point)?;
    if q.is_empty()
        || q.len() > LN_MAX_CHANNELS
        || affine.frac > 30
        || affine.gamma.iter().any(|g| g.unsigned_abs() > LN_GAMMA_MAX as u32)
        || q.contains(&i16::MIN)
    {
        return Err(QuantError::TableParam);
    }
    let c = q.len() as i64;
    let (mut sum, mut sq) = (0i64, 0i64);
    for &v in q {
        sum += v as i64;
        sq += v as i64 * v as i64;
    }
    let r = rsqrt(((c * sq - sum * sum) as u64).saturating_add(eps_q));
    let nsh = r.shift - LN_NORM_FRAC;
    let sh = LN_NORM_FRAC + affine.frac;
    for (((o, &v), &g), &b) in out.iter_mut().zip(q).zip(affine.gamma).zip(affine.beta) {
        let d = c * v as i64 - sum;
        let n = (d * r.mantissa as i64 + (1i64 << (nsh - 1))) >> nsh;
        let acc = n * g as i64 + b.clamp(-(1i64 << 50), 1i64 << 50);
        let y = (acc + (1i64 << (sh - 1))) >> sh;
        *o = super::saturate_i8(y.clamp(i32::MIN as i64, i32::MAX as i64) as i32, affine.output_zero_point);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    /// Independent sigmoid (std's exp, the other branch form).
    fn logistic(x: f64) -> f64 {
        0.5 * (1.0 + (x / 2.0).tanh())
    }

    #[test]
    fn sigmoid_tables_within_half_an_lsb_on_every_entry() {
        let mut worst = 0.0f64;
        for (sx, zx, sy, zy) in
            [(0.0625f32, 0, 1.0f32 / 256.0, -128), (0.1, 12, 1.0 / 255.0, -128), (0.03, -40, 1.0 / 128.0, 0)]
        {
            let input = QParams::new(sx, zx).unwrap();
            let lut = LutI8::sigmoid(input, QParams::new(sy, zy).unwrap()).unwrap();
            for q in i8::MIN..=i8::MAX {
                let exact = logistic(sx as f64 * (q as i32 - zx) as f64) / sy as f64 + zy as f64;
                let got = lut.lookup(q);
                if exact > 127.5 {
                    assert_eq!(got, 127);
                } else if exact < -128.5 {
                    assert_eq!(got, -128);
                } else {
                    let err = (got as f64 - exact).abs();
                    worst = worst.max(err);
                    assert!(err <= 0.5 + 1e-9, "q {q}: {got} vs {exact}");
                }
            }
            let lut = LutU8::sigmoid(input, 1.0 / 255.0, 0).unwrap();
            for q in i8::MIN..=i8::MAX {
                let exact = logistic(sx as f64 * (q as i32 - zx) as f64) * 255.0;
                let err = (lut.lookup(q) as f64 - exact).abs();
                worst = worst.max(err);
                assert!(err <= 0.5 + 1e-9);
            }
        }
        std::println!("sigmoid tables: worst error {worst:.4} LSB");
        // Monotone and the radar bias init: logit −4.6 at scale 1/16 → 0.01·255 ≈ 2.5 → 3.
        let lut = LutU8::sigmoid(QParams::new(1.0 / 16.0, 0).unwrap(), 1.0 / 255.0, 0).unwrap();
        assert!(lut.entries.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(lut.lookup(-74), 2); // sigmoid(−4.625)·255 = 2.476 → 2
        let bad = QParams { scale: 0.0, zero_point: 0 };
        assert!(LutI8::sigmoid(bad, QParams::new(1.0, 0).unwrap()).is_err());
    }

    #[test]
    fn exp_table_within_half_a_unit_of_q22() {
        for s in [0.01f32, 0.0625, 0.125, 0.5, 2.0] {
            let t = ExpTable::build(s).unwrap();
            assert_eq!(t.entries[0], 1 << 22);
            for (j, &e) in t.entries.iter().enumerate() {
                let exact = (-(s as f64) * j as f64).exp() * 4_194_304.0;
                assert!((e as f64 - exact).abs() <= 0.5 + 1e-6, "s {s} j {j}");
            }
        }
    }

    #[test]
    fn softmax_against_f64() {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let mut worst = 0.0f64;
        let mut worst_n = [0.0f64; 5];
        for scale in [0.02f32, 0.0625, 0.25] {
            let table = ExpTable::build(scale).unwrap();
            for (slot, n) in [1usize, 2, 8, 70, 300].into_iter().enumerate() {
                for trial in 0..40 {
                    let q: Vec<i8> = (0..n)
                        .map(|i| match trial {
                            0 => 7, // flat
                            1 => {
                                if i == 0 {
                                    127
                                } else {
                                    -128
                                }
                            } // one hot
                            _ => (next() >> 17) as i8,
                        })
                        .collect();
                    let mut out = std::vec![0u16; n];
                    softmax_q15(&q, &table, &mut out).unwrap();
                    let max = *q.iter().max().unwrap() as f64;
                    let z: f64 = q.iter().map(|&v| ((v as f64 - max) * scale as f64).exp()).sum();
                    for (&v, &p) in q.iter().zip(&out) {
                        let exact = ((v as f64 - max) * scale as f64).exp() / z * 32768.0;
                        let err = (p as f64 - exact).abs();
                        worst = worst.max(err);
                        worst_n[slot] = worst_n[slot].max(err);
                        assert!(err <= 0.5 + (n as f64 + 1.0) / 256.0 + 1e-4, "n {n}: {p} vs {exact}");
                    }
                }
            }
        }
        std::println!("softmax Q0.15: worst error {worst:.4} LSB; for n = 1, 2, 8, 70, 300: {worst_n:.4?}");
        let table = ExpTable::build(0.1).unwrap();
        assert!(softmax_q15(&[], &table, &mut []).is_err());
        assert!(softmax_q15(&[0; 1024], &table, &mut [0; 1024]).is_err());
        let mut one = [0u16; 1];
        softmax_q15(&[-128], &table, &mut one).unwrap();
        assert_eq!(one, [32768]);
    }

    #[test]
    fn rsqrt_relative_error_below_2_pow_minus_28() {
        for (i, &seed) in RSQRT_SEED.iter().enumerate() {
            let x = (i as f64 + 4.5) / 16.0;
            assert_eq!(seed as f64, (1073741824.0 / x.sqrt()).round());
        }
        let mut s = 0x2545_f491_4f6c_dd1du64;
        let mut worst = 0.0f64;
        let random = (0..100_000).map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s >> (s % 64)
        });
        for w in (1u64..200_000).chain(random).chain([u64::MAX, 1 << 62, (1 << 32) - 1]) {
            let r = rsqrt(w);
            let approx = r.mantissa as f64 / 2f64.powi(r.shift as i32);
            let rel = (approx * (w.max(1) as f64).sqrt() - 1.0).abs();
            worst = worst.max(rel);
            assert!(rel < 2f64.powi(-28), "w {w}: rel {rel}");
            assert!((31..=62).contains(&r.shift));
        }
        std::println!("rsqrt: worst relative error {worst:.3e} (2^{:.2})", worst.log2());
    }

    /// LayerNorm in f64 on the real inputs `x` (step `sx`) with the integer eps `e` as the
    /// kernel uses it (`e·sx²/C²`), on the output grid `(sy, zy)` (unrounded, unclamped).
    fn ln_reference(
        x: &[f64],
        gamma: &[f32],
        beta: &[f32],
        e: u64,
        sx: f32,
        (sy, zy): (f32, i32),
    ) -> Vec<f64> {
        let c = x.len() as f64;
        let mean = x.iter().sum::<f64>() / c;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / c;
        let eps_used = e as f64 * (sx as f64 * sx as f64) / (c * c);
        x.iter()
            .zip(gamma.iter().zip(beta))
            .map(|(&xi, (&g, &b))| {
                let y = g as f64 * (xi - mean) / (var + eps_used).sqrt() + b as f64;
                y / sy as f64 + zy as f64
            })
            .collect()
    }

    #[test]
    fn layer_norm_against_f64() {
        assert_eq!(
            layer_norm_stats(&[1, 2, 3, 4]).unwrap(),
            LayerNormStats { sum: 10, c2_var: 4 * 30 - 100 }
        );
        let mut s = 0x1234_5678_9abc_def1u64;
        let mut worst = 0.0f64;
        for c in [1usize, 2, 80, 128, 4096] {
            for trial in 0..20 {
                let q: Vec<i8> = (0..c)
                    .map(|i| {
                        s ^= s << 13;
                        s ^= s >> 7;
                        s ^= s << 17;
                        match trial {
                            0 => -3, // empty BEV cell: constant
                            1 => {
                                if i % 2 == 0 {
                                    127
                                } else {
                                    -128
                                }
                            } // extreme
                            _ => (s >> 11) as i8 / (1 + (trial % 5) as i8),
                        }
                    })
                    .collect();
                let (sx, eps) = (0.05f32, 1e-5f64);
                let e = layer_norm_eps_q(c, eps, sx).unwrap();
                let mut out = std::vec![0i32; c];
                layer_norm_normalise(&q, e, &mut out).unwrap();
                let x: Vec<f64> = q.iter().map(|&v| sx as f64 * (v as f64 + 3.0)).collect();
                let mean = x.iter().sum::<f64>() / c as f64;
                let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / c as f64;
                // The integer path uses E = round(C²·eps/s²): compare against the eps it encodes.
                let eps_used = e as f64 * (sx as f64 * sx as f64) / (c * c) as f64;
                for (&xi, &o) in x.iter().zip(&out) {
                    let exact = (xi - mean) / (var + eps_used).sqrt() * 4096.0;
                    let err = (o as f64 - exact).abs();
                    worst = worst.max(err);
                    assert!(err <= 0.5 + exact.abs() * 2f64.powi(-27), "C {c}: {o} vs {exact}");
                }
                if trial == 0 {
                    assert!(out.iter().all(|&o| o == 0));
                }
            }
        }
        std::println!("layer norm Q.12: worst error {worst:.4} LSB");
        let (sx, eps, sy, zy) = (0.05f32, 1e-5f64, 0.04f32, 5);
        let mut worst_y = 0.0f64;
        for c in [3usize, 80, 128] {
            let gamma: Vec<f32> =
                (0..c).map(|i| 0.2 + (i % 7) as f32 * 0.3 - if i % 3 == 0 { 1.5 } else { 0.0 }).collect();
            let beta: Vec<f32> = (0..c).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect();
            let (mut gq, mut bq) = (std::vec![0i32; c], std::vec![0i64; c]);
            let affine =
                layer_norm_affine(&gamma, &beta, QParams::new(sy, zy).unwrap(), &mut gq, &mut bq).unwrap();
            for trial in 0..20u32 {
                let q: Vec<i8> = (0..c)
                    .map(|i| ((i as u32 * 37 + trial * 101) % 256) as u8 as i8 / (1 + (trial % 4) as i8))
                    .collect();
                let e = layer_norm_eps_q(c, eps, sx).unwrap();
                let mut out = std::vec![0i8; c];
                layer_norm_i8(&q, e, &affine, &mut out).unwrap();
                let x: Vec<f64> = q.iter().map(|&v| sx as f64 * v as f64).collect();
                let want = ln_reference(&x, &gamma, &beta, e, sx, (sy, zy));
                for (i, &exact) in want.iter().enumerate() {
                    if exact.abs() < 127.0 {
                        let err = (out[i] as f64 - exact).abs();
                        worst_y = worst_y.max(err);
                        assert!(err <= 0.5 + 0.01, "C {c}: {} vs {exact}", out[i]);
                    }
                }
            }
        }
        std::println!("layer norm int8 output: worst error {worst_y:.4} LSB");
        assert!(layer_norm_stats(&[]).is_err());
        // 16-bit inputs (MFA, §18), incl. ±extremes and a constant row.
        let sx = 1e-4f32;
        let mut worst16 = 0.0f64;
        for c in [1usize, 3, 80, 128, 4096] {
            let gamma: Vec<f32> =
                (0..c).map(|i| 0.3 + (i % 7) as f32 * 0.25 - if i % 3 == 0 { 1.2 } else { 0.0 }).collect();
            let beta: Vec<f32> = (0..c).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect();
            let (mut gq, mut bq) = (std::vec![0i32; c], std::vec![0i64; c]);
            let affine =
                layer_norm_affine(&gamma, &beta, QParams::new(sy, zy).unwrap(), &mut gq, &mut bq).unwrap();
            for trial in 0..12u32 {
                let q: Vec<i16> = (0..c)
                    .map(|i| match trial {
                        0 => 1234,
                        1 => {
                            if i % 2 == 0 {
                                32767
                            } else {
                                -32767
                            }
                        }
                        _ => {
                            (((i as u32 * 7919 + trial * 104_729) % 65535) as i32 - 32767) as i16
                                / (1 + (trial % 5) as i16)
                        }
                    })
                    .collect();
                let e = layer_norm_eps_q(c, eps, sx).unwrap();
                let mut out = std::vec![0i8; c];
                layer_norm_i16(&q, e, &affine, &mut out).unwrap();
                let x: Vec<f64> = q.iter().map(|&v| sx as f64 * v as f64).collect();
                let want = ln_reference(&x, &gamma, &beta, e, sx, (sy, zy));
                for (i, &w) in want.iter().enumerate() {
                    let exact = w.clamp(-128.0, 127.0);
                    let err = (out[i] as f64 - exact).abs();
                    worst16 = worst16.max(err);
                    assert!(err <= 0.5 + 0.01, "C {c} trial {trial}: {} vs {exact}", out[i]);
                }
            }
        }
        std::println!("layer norm, 16-bit input: worst error {worst16:.4} LSB");
        let affine = LayerNormAffine { gamma: &[1], beta: &[0], frac: 0, output_zero_point: 0 };
        assert_eq!(layer_norm_i16(&[i16::MIN], 1, &affine, &mut [0]), Err(QuantError::TableParam));
        assert!(
            layer_norm_i16(&[], 1, &LayerNormAffine { gamma: &[], beta: &[], ..affine }, &mut []).is_err()
        );
        assert!(layer_norm_normalise(&[0; 4097], 1, &mut [0; 4097]).is_err());
    }
}
