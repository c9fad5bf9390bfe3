//! Integer-only int8 arithmetic: requantization, saturation and quantization parameters
//! (DESIGN.md "Numbers: three paths, one contract"; CRN-SPEC §10 for the hazards it answers).
//!
//! The full contract, precise enough to re-implement bit for bit, is `docs/int8-contract.md`.
//! In short:
//!
//! - Activations are int8, asymmetric per tensor: `real = scale · (q − zero_point)`, zero point
//!   in [−128, 127]. Weights are int8, symmetric per output channel (zero point 0). Biases are
//!   i32 in units of `input_scale · weight_scale[oc]`. Accumulators are i32.
//! - A real multiplier `s = input_scale · weight_scale / output_scale` is stored as a
//!   [`Requant`] pair `(M, shift)` with `s ≈ M · 2^−(31 + shift)`, `M` a Q0.31 value in
//!   [2^30, 2^31) (or 0). **`shift > 0` is a right shift**, `shift < 0` a left shift (TFLite and
//!   CMSIS-NN store the opposite sign: their `shift` is our `−shift`).
//! - [`requantize`] maps an accumulator to the output grid with a named [`RoundingRule`]; the
//!   output zero point is added with saturation to int8 by [`saturate_i8`].
//!
//! The scale floats ([`QParams::scale`], [`Requant::from_scale`]) are host-side only: they are
//! used when weights are converted, never by a kernel at run time.

pub mod add;
pub mod pool;
pub mod residual;
pub mod sampling;
pub mod tables;

/// Errors of the quantization helpers and int8 kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum QuantError {
    /// A scale is NaN, infinite, negative, or (for [`QParams`]) zero.
    ScaleInvalid,
    /// A real multiplier is ≥ 2^31: no (M, shift) pair with shift ≥ −31 represents it.
    ScaleTooLarge,
    /// A multiplier outside {0} ∪ [2^30, 2^31), or a shift outside [−31, 31]; for
    /// [`add::AddI8`], a negative multiplier or a shift above 62.
    RequantInvalid,
    /// A zero point outside [−128, 127].
    ZeroPointInvalid,
    /// An unknown [`RoundingRule`] code.
    RuleCode(u8),
    /// The worst-case accumulator `terms · 255 · 128 + max |bias|` does not fit in i32.
    AccumulatorOverflow {
        /// Products summed per output element (in_ch · k² for a convolution).
        terms: usize,
    },
    /// A slice has the wrong number of elements, or a geometry is impossible.
    ShapeMismatch {
        /// Elements expected.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// A table or normalisation parameter is out of its documented range.
    TableParam,
}

/// Result alias of the quantization module.
pub type Result<T> = core::result::Result<T, QuantError>;

/// Checks a slice length.
#[inline]
pub(crate) fn check_len(expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(QuantError::ShapeMismatch { expected, got })
    }
}

/// How an accumulator is rounded onto the output grid. A named field of the model; its
/// [`code`](RoundingRule::code) is stored in the weight blob header.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum RoundingRule {
    /// One rounding of the exact product, ties toward +∞, computed exactly in i64:
    /// `r = ⌊(acc·M + 2^(t−1)) / 2^t⌋` with `t = 31 + shift` (`r = acc·M` when `t = 0`), then
    /// saturated to i32. Equal to TFLite's `TFLITE_SINGLE_ROUNDING` and CMSIS-NN's
    /// `CMSIS_NN_USE_SINGLE_ROUNDING` wherever those are defined.
    #[default]
    SingleRoundHalfUp,
    /// gemmlowp / TFLite reference / CMSIS-NN default: left shift, then
    /// SaturatingRoundingDoublingHighMul, then RoundingDivideByPOT:
    /// 1. `a = acc · 2^L` (wrapping i32 multiply, `L = max(−shift, 0)`);
    /// 2. `h = SRDHM(a, M)`: `p = a·M` in i64, `nudge = 2^30` if `p ≥ 0` else `1 − 2^30`,
    ///    `h = (p + nudge) / 2^31` truncated toward zero (saturation only for
    ///    `a = M = i32::MIN`, impossible here). This equals `⌊(p + 2^30) / 2^31⌋`: ties toward +∞;
    /// 3. `r = RDBPOT(h, R)` with `R = max(shift, 0)`: `mask = 2^R − 1`, `rem = h & mask`,
    ///    `thr = (mask >> 1) + (h < 0)`, `r = (h >> R) + (rem > thr)`: ties away from zero.
    DoubleRounding,
}

impl RoundingRule {
    /// Stable code for the weight blob header: 0 = single rounding, 1 = double rounding.
    pub const fn code(self) -> u8 {
        match self {
            RoundingRule::SingleRoundHalfUp => 0,
            RoundingRule::DoubleRounding => 1,
        }
    }

    /// The rule of a blob header code.
    pub const fn from_code(code: u8) -> Result<Self> {
        match code {
            0 => Ok(RoundingRule::SingleRoundHalfUp),
            1 => Ok(RoundingRule::DoubleRounding),
            c => Err(QuantError::RuleCode(c)),
        }
    }
}

/// Smallest non-zero multiplier, 2^30 (0.5 in Q0.31).
pub const MULTIPLIER_MIN: i32 = 1 << 30;
/// Shift range: right shifts up to 31 (a total shift of 62 bits), left shifts up to 31.
pub const SHIFT_RANGE: core::ops::RangeInclusive<i32> = -31..=31;

/// A real multiplier `M · 2^−(31 + shift)` (`M` Q0.31 in [2^30, 2^31) or 0, shift in
/// [−31, 31]); the fields are private so every value satisfies these ranges.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Requant {
    multiplier: i32,
    shift: i32,
}

impl Requant {
    /// The zero multiplier: every accumulator maps to 0.
    pub const ZERO: Requant = Requant { multiplier: 0, shift: 0 };

    /// Checks and builds a pair (as read from a weight blob). A zero multiplier gets shift 0.
    pub const fn new(multiplier: i32, shift: i32) -> Result<Self> {
        if shift < -31 || shift > 31 {
            return Err(QuantError::RequantInvalid);
        }
        if multiplier == 0 {
            return Ok(Requant::ZERO);
        }
        if multiplier < MULTIPLIER_MIN {
            return Err(QuantError::RequantInvalid);
        }
        Ok(Requant { multiplier, shift })
    }

    /// Q0.31 multiplier `M`.
    pub const fn multiplier(self) -> i32 {
        self.multiplier
    }

    /// Right shift beyond the 31 fraction bits of `M` (negative: left shift).
    pub const fn shift(self) -> i32 {
        self.shift
    }

    /// Host side: the pair nearest to `scale` (f64, ≥ 0).
    ///
    /// `scale = m · 2^e` with `m ∈ [0.5, 1)` (exact frexp); `M = round(m · 2^31)` (ties away
    /// from zero, as TFLite's `std::round`); if that gives 2^31, `M = 2^30` and `e + 1`;
    /// `shift = −e`. The relative error is at most 2^−31, and **zero for every scale that is
    /// an f32** (24-bit significand), so f32 scales decompose exactly.
    ///
    /// - `scale = 0`, or `shift > 31` (scale < 2^−32 after rounding): [`Requant::ZERO`]. No
    ///   accumulator `|acc| ≤ 2^31` times such a scale reaches 0.5, so every result is 0 under
    ///   both rules anyway (TFLite flushes the same way).
    /// - `scale ≥ 1`: a left shift (`shift < 0`); allowed while `scale < 2^31` (`shift ≥ −31`).
    ///   Results beyond i32 saturate ([`RoundingRule::SingleRoundHalfUp`]) or wrap in the left
    ///   shift ([`RoundingRule::DoubleRounding`], as CMSIS-NN) — the converter must keep
    ///   `|acc| · scale` in range. `scale ≥ 2^31`: [`QuantError::ScaleTooLarge`].
    /// - NaN, ±∞ or negative: [`QuantError::ScaleInvalid`].
    pub fn from_scale(scale: f64) -> Result<Self> {
        if !scale.is_finite() || scale < 0.0 {
            return Err(QuantError::ScaleInvalid);
        }
        if scale == 0.0 {
            return Ok(Requant::ZERO);
        }
        let (m, e) = libm::frexp(scale);
        // m·2^31 is exact (a power-of-two scaling of a value in [0.5, 1)).
        let mut q = libm::round(m * 2_147_483_648.0) as i64;
        let mut e = e;
        if q == 1i64 << 31 {
            q = 1i64 << 30;
            e += 1;
        }
        let shift = -e;
        if shift > 31 {
            return Ok(Requant::ZERO);
        }
        if shift < -31 {
            return Err(QuantError::ScaleTooLarge);
        }
        Requant::new(q as i32, shift)
    }

    /// Host side: the real value `M · 2^−(31 + shift)` (exact in f64).
    pub fn scale(self) -> f64 {
        self.multiplier as f64 * libm::exp2(-(31 + self.shift) as f64)
    }
}

/// Maps an i32 accumulator onto the output grid: `≈ acc · M · 2^−(31 + shift)` rounded by
/// `rule` (see [`RoundingRule`] for the exact integer steps). Total on every input: never
/// panics, never overflows.
#[inline]
pub fn requantize(acc: i32, rq: Requant, rule: RoundingRule) -> i32 {
    match rule {
        RoundingRule::SingleRoundHalfUp => single_round(acc, rq),
        RoundingRule::DoubleRounding => double_round(acc, rq),
    }
}

/// [`RoundingRule::SingleRoundHalfUp`].
#[inline(always)]
fn single_round(acc: i32, rq: Requant) -> i32 {
    // |acc·M| ≤ 2^31·(2^31 − 1) < 2^62 and the rounding term is ≤ 2^61: no i64 overflow.
    let product = acc as i64 * rq.multiplier as i64;
    let total = (31 + rq.shift) as u32; // 0..=62 by the Requant invariant
    let rounded = if total == 0 { product } else { (product + (1i64 << (total - 1))) >> total };
    rounded.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// [`RoundingRule::DoubleRounding`].
#[inline(always)]
fn double_round(acc: i32, rq: Requant) -> i32 {
    let left = if rq.shift < 0 { (-rq.shift) as u32 } else { 0 };
    let right = if rq.shift > 0 { rq.shift as u32 } else { 0 };
    rounding_divide_by_pot(
        saturating_rounding_doubling_high_mul(acc.wrapping_shl(left), rq.multiplier),
        right,
    )
}

/// gemmlowp `SaturatingRoundingDoublingHighMul`: `round(a·b / 2^31)`, ties toward +∞
/// (written with gemmlowp's sign-dependent nudge and truncating division).
#[inline(always)]
pub fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let product = a as i64 * b as i64;
    let nudge = if product >= 0 { 1i64 << 30 } else { 1 - (1i64 << 30) };
    // Rust's `/` truncates toward zero, as C's. |product + nudge| < 2^62: no overflow, and
    // the quotient fits i32 (|a·b| ≤ 2^62 only for a = b = i32::MIN, handled above).
    ((product + nudge) / (1i64 << 31)) as i32
}

/// gemmlowp `RoundingDivideByPOT`: `x / 2^exponent` rounded, ties away from zero.
/// `exponent` in 0..=31 (larger values are treated as 31).
#[inline(always)]
pub fn rounding_divide_by_pot(x: i32, exponent: u32) -> i32 {
    let exponent = exponent.min(31);
    let mask = ((1i64 << exponent) - 1) as i32;
    let remainder = x & mask;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> exponent) + i32::from(remainder > threshold)
}

/// Adds the output zero point and saturates to int8: `clamp(x + zero_point, −128, 127)`
/// (the addition saturates in i32 first, so no input overflows).
#[inline(always)]
pub fn saturate_i8(x: i32, zero_point: i32) -> i8 {
    x.saturating_add(zero_point).clamp(i8::MIN as i32, i8::MAX as i32) as i8
}

/// [`saturate_i8`] followed by the fused ReLU of the int8 path: a clamp from below at the
/// output zero point (the grid point of real 0), `max(saturate_i8(x, zp), clamp(zp))`.
#[inline(always)]
pub fn saturate_i8_relu(x: i32, zero_point: i32) -> i8 {
    saturate_i8(x, zero_point).max(saturate_i8(0, zero_point))
}

/// Per-tensor asymmetric activation parameters: `real = scale · (q − zero_point)`.
/// The scale is host-side only (conversion and tests); kernels see only the zero point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QParams {
    /// Real value of one step (host only), > 0.
    pub scale: f32,
    /// Grid point of real 0, in [−128, 127].
    pub zero_point: i32,
}

impl QParams {
    /// Checks the ranges.
    pub fn new(scale: f32, zero_point: i32) -> Result<Self> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(QuantError::ScaleInvalid);
        }
        check_zero_point(zero_point)?;
        Ok(QParams { scale, zero_point })
    }

    /// Host side: `saturate_i8(round_half_up(x / scale), zero_point)` in f64.
    pub fn quantize(&self, x: f32) -> i8 {
        let v = libm::floor(x as f64 / self.scale as f64 + 0.5);
        let v = if v.is_nan() { 0.0 } else { v.clamp(-1e10, 1e10) };
        saturate_i8(v as i32, self.zero_point)
    }

    /// Host side: `scale · (q − zero_point)`.
    pub fn dequantize(&self, q: i8) -> f64 {
        self.scale as f64 * (q as i32 - self.zero_point) as f64
    }
}

/// [`QParams::quantize`] as a table of 255 thresholds, for targets without hardware f64 (the
/// Cortex-M7 build divides in soft-float f64 per value): `t[c + 127]` is the least non-NaN
/// f32 `x` with `quantize(x) ≥ c` for each code `c ∈ [−127, 127]`. `quantize` is monotone in
/// `x` (an exact widening, a correctly rounded division by a positive scale, a rounded `+ ½`,
/// `floor` and clamps), so `quantize(x) = −128 + #{c : x ≥ t[c + 127]}` for every non-NaN `x`,
/// and NaN gives the zero point as there: the same bytes, with at most 8 f32 comparisons per
/// value. Built once per model (a bisection over the ordered f32 values from the rounded
/// guess `(c − z − ½)·s`, about six f64 evaluations per threshold).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuantThresholds {
    t: [f32; 255],
    zero_point: i32,
}

/// The f32 values in their numeric order as i32 keys (−∞ < … < −0 < +0 < … < +∞; NaNs
/// beyond both ends).
fn order_key(x: f32) -> i32 {
    let b = x.to_bits() as i32;
    if b < 0 {
        b ^ i32::MAX
    } else {
        b
    }
}

/// The inverse of [`order_key`].
fn from_order_key(k: i32) -> f32 {
    f32::from_bits((if k < 0 { k ^ i32::MAX } else { k }) as u32)
}

impl QuantThresholds {
    /// The thresholds of `p`.
    pub fn new(p: QParams) -> Self {
        let mut t = [0f32; 255];
        let (lo_all, hi_all) = (order_key(f32::NEG_INFINITY), order_key(f32::INFINITY));
        for (i, th) in t.iter_mut().enumerate() {
            let c = i as i32 - 127;
            let reaches = |k: i32| p.quantize(from_order_key(k)) as i32 >= c;
            // Invariant: `reaches(hi)`, not `reaches(lo)` (−∞ gives −128 < c).
            let guess = order_key((((c - p.zero_point) as f64 - 0.5) * p.scale as f64) as f32);
            let (near_lo, near_hi) =
                (guess.saturating_sub(8).max(lo_all), guess.saturating_add(8).min(hi_all));
            let (mut lo, mut hi) =
                if !reaches(near_lo) && reaches(near_hi) { (near_lo, near_hi) } else { (lo_all, hi_all) };
            if !reaches(hi) {
                // Unreachable code (not for any positive scale: +∞ gives 127); never ≤ x.
                *th = f32::NAN;
                continue;
            }
            while hi - lo > 1 {
                let mid = ((lo as i64 + hi as i64) / 2) as i32;
                if reaches(mid) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            *th = from_order_key(hi);
        }
        QuantThresholds { t, zero_point: p.zero_point }
    }

    /// `QParams::quantize(x)` of the parameters the table was built from, byte for byte.
    #[inline]
    pub fn quantize(&self, x: f32) -> i8 {
        if x.is_nan() {
            return saturate_i8(0, self.zero_point);
        }
        (self.t.partition_point(|&t| t <= x) as i32 - 128) as i8
    }
}

/// The real-value boundary of an int8 stage: the first `n` bytes of `buf` hold i8 values with
/// parameters `q`; rewrites `buf` as `n` little-endian f32 values `(v − z) as f32 · s` (one f32
/// multiply of two exact values), in place, last element first, so each i8 is read before its
/// bytes are overwritten. `buf` needs `4·n` bytes ([`QuantError::ShapeMismatch`]).
pub fn dequantize_in_place(buf: &mut [u8], n: usize, q: QParams) -> Result<()> {
    let need = n.checked_mul(4).ok_or(QuantError::ShapeMismatch { expected: n, got: buf.len() })?;
    if buf.len() < need {
        return Err(QuantError::ShapeMismatch { expected: need, got: buf.len() });
    }
    for i in (0..n).rev() {
        let v = buf.get(i).map_or(0, |&b| b as i8 as i32);
        let f = (v - q.zero_point) as f32 * q.scale;
        if let Some(dst) = buf.get_mut(4 * i..4 * i + 4) {
            dst.copy_from_slice(&f.to_le_bytes());
        }
    }
    Ok(())
}

/// Checks a zero point is in [−128, 127].
pub const fn check_zero_point(zero_point: i32) -> Result<()> {
    if zero_point < i8::MIN as i32 || zero_point > i8::MAX as i32 {
        Err(QuantError::ZeroPointInvalid)
    } else {
        Ok(())
    }
}

/// Per-output-channel symmetric weight scales (zero point 0): `w_real[oc][…] =
/// scales[oc] · w_q[oc][…]`, `w_q ∈ [−127, 127]` as produced by [`WeightScales::quantize`].
#[derive(Clone, Copy, Debug)]
pub struct WeightScales<'a> {
    /// One scale per output channel (host only).
    pub scales: &'a [f32],
}

impl WeightScales<'_> {
    /// Host side: the symmetric int8 value of weight `w` of channel `oc`:
    /// `clamp(round_half_up(w / scale), −127, 127)`; 0 for an unknown channel.
    pub fn quantize(&self, oc: usize, w: f32) -> i8 {
        let Some(&s) = self.scales.get(oc) else { return 0 };
        let v = libm::floor(w as f64 / s as f64 + 0.5);
        if v.is_nan() {
            0
        } else {
            v.clamp(-127.0, 127.0) as i8
        }
    }

    /// Host side: the requantization pair of channel `oc` for a layer `input → output`,
    /// `from_scale(s_in · s_w[oc] / s_out)` in f64.
    pub fn requant(&self, oc: usize, input: QParams, output: QParams) -> Result<Requant> {
        let s = *self
            .scales
            .get(oc)
            .ok_or(QuantError::ShapeMismatch { expected: oc.saturating_add(1), got: self.scales.len() })?;
        Requant::from_scale(input.scale as f64 * s as f64 / output.scale as f64)
    }

    /// Host side: the i32 bias of channel `oc`, `round_half_up(b / (s_in · s_w[oc]))`,
    /// saturated to i32.
    pub fn bias(&self, oc: usize, b: f32, input: QParams) -> i32 {
        let Some(&s) = self.scales.get(oc) else { return 0 };
        let v = libm::floor(b as f64 / (input.scale as f64 * s as f64) + 0.5);
        if v.is_nan() {
            0
        } else {
            v.clamp(i32::MIN as f64, i32::MAX as f64) as i32
        }
    }
}

/// Largest `|x − zero_point|` of an int8 input (127 − (−128)).
pub const MAX_INPUT_SPAN: i64 = 255;
/// Largest `|w|` of an int8 weight (−128 is accepted although the converter emits ≥ −127).
pub const MAX_WEIGHT_ABS: i64 = 128;
/// Products per output element that are always safe in i32 with a zero bias:
/// `⌊(2^31 − 1) / (255 · 128)⌋ = 65793`. CRN's largest is the head trunk stem, 128·7·7 = 6272
/// (then 512·3·3 = 4608: ResNet layer4, temporal reduce_conv).
pub const MAX_TERMS_I32: usize = (i32::MAX as i64 / (MAX_INPUT_SPAN * MAX_WEIGHT_ABS)) as usize;

/// Checks the worst-case accumulator `terms · 255 · 128 + max |bias|` fits in i32.
pub fn check_accumulator(terms: usize, bias: &[i32]) -> Result<()> {
    let max_bias = bias.iter().map(|b| b.unsigned_abs() as i64).max().unwrap_or(0);
    let worst = i64::try_from(terms)
        .ok()
        .and_then(|t| t.checked_mul(MAX_INPUT_SPAN * MAX_WEIGHT_ABS))
        .and_then(|p| p.checked_add(max_bias));
    match worst {
        Some(w) if w <= i32::MAX as i64 && terms <= MAX_TERMS_I32 => Ok(()),
        _ => Err(QuantError::AccumulatorOverflow { terms }),
    }
}

#[cfg(test)]
mod tests;
