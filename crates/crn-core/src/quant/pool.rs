//! Integer average pooling (`docs/int8-contract.md` §9): BEV cell averages of int8 frustum
//! columns with one rounding, the count's reciprocal folded into the requantization.
//!
//! Two halves, each with its own parameters: 0 = the image features (`rvt.frustum`), 1 = the
//! radar features (`radar.context`); `pool.bev` channels `0..C` and `C..2C`.
//!
//! - A column value `x` (f32, the f16 stage's output) enters as `q = QParams::quantize(x)` with
//!   the half's input parameters (the boundary of §14, f64 on the target).
//! - A cell sums `q − z_in` in i32 over its columns (`|sum| ≤ 255 · n`).
//! - The blob stores per half `(M, shift)` for `s_in / s_out`; a cell with `n ≥ 1` columns
//!   requantizes with [`count_requant`]`(rq, n)` ≈ `s_in / (s_out · n)`, derived on the target
//!   by one integer division per cell and half:
//!   `b = bit_length(n) − 1` (so `2^b ≤ n < 2^(b+1)`), `M_n = ⌊(M · 2^(b+1) + n) / (2n)⌋`
//!   (`M · 2^b / n` rounded, ties up; in `(2^29, 2^31]`), then normalised: `M_n ≥ 2^31` →
//!   `M_n = 2^30`, shift − 1 (`M_n` was exactly `2^31`); `M_n < 2^30` → `M_n·2`, one more bit:
//!   `M_n = ⌊(M · 2^(b+2) + n) / (2n)⌋` (in `[2^30, 2^31]`, the same normalisation), shift
//!   `shift + b + 1`; `shift_n = shift + b` in the first case. A shift beyond 31 gives the
//!   zero multiplier (every result rounds to 0 there, as [`Requant::from_scale`]).
//! - `y = saturate_i8(requantize(sum, rq_n, rule), z_out)`; an empty cell (`n = 0`, sum 0)
//!   gives `z_out`, real 0.
//!
//! The multiplier's relative error is at most `2^−30` beyond the stored pair's, so `y` is the
//! correctly rounded `sum · s_in / (s_out · n)` except within `|sum| · 2^−29` of a tie.

#[cfg(target_arch = "arm")]
use super::QuantThresholds;
use super::{requantize, saturate_i8, QParams, QuantError, Requant, RoundingRule, MULTIPLIER_MIN};

/// The pooling parameters of an int8 model (`pool.img.*`, `pool.rad.*`, `pool.requant`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoolQ {
    /// Column parameters per half (image, radar).
    pub input: [QParams; 2],
    /// `pool.bev` parameters per half.
    pub output: [QParams; 2],
    /// `s_in / s_out` per half.
    pub requant: [Requant; 2],
    /// The blob's rounding rule.
    pub rule: RoundingRule,
    /// `input`'s quantization as threshold tables (32-bit Arm only, where f64 is soft).
    #[cfg(target_arch = "arm")]
    tables: [QuantThresholds; 2],
}

impl PoolQ {
    /// The parameters, with the input quantization's threshold tables built once.
    pub fn new(input: [QParams; 2], output: [QParams; 2], requant: [Requant; 2], rule: RoundingRule) -> Self {
        PoolQ {
            input,
            output,
            requant,
            rule,
            #[cfg(target_arch = "arm")]
            tables: input.map(QuantThresholds::new),
        }
    }

    /// `QParams::quantize(x)` with half `h`'s input parameters (the boundary of §14): on
    /// 32-bit Arm by the threshold table (no soft-float f64 division per value), elsewhere
    /// directly; the same bytes ([`super::QuantThresholds`]).
    #[inline]
    pub fn quantize_input(&self, h: usize, x: f32) -> i8 {
        #[cfg(target_arch = "arm")]
        return self.tables[h & 1].quantize(x);
        #[cfg(not(target_arch = "arm"))]
        self.input[h & 1].quantize(x)
    }

    /// The half of channel `ch` of a `2C`-channel map.
    #[inline]
    pub const fn half(ch: usize, c: usize) -> usize {
        if ch < c {
            0
        } else {
            1
        }
    }

    /// `q − z_in` of column value `x` in half `h` (§14 boundary quantization).
    #[inline]
    pub fn term(&self, h: usize, x: f32) -> i32 {
        self.quantize_input(h, x) as i32 - self.input[h & 1].zero_point
    }

    /// The pooled value of a cell of half `h` with sum `sum` over `n` columns, on the output grid.
    #[inline]
    pub fn average(&self, h: usize, sum: i32, rq_n: Requant) -> i8 {
        saturate_i8(requantize(sum, rq_n, self.rule), self.output[h & 1].zero_point)
    }

    /// The exact real value of output `q` of half `h`: `(q − z) · s` (one f32 multiply).
    #[inline]
    pub fn grid_value(&self, h: usize, q: i8) -> f32 {
        let p = self.output[h & 1];
        (q as i32 - p.zero_point) as f32 * p.scale
    }
}

/// `M_n = ⌊(M · 2^k + n) / (2n)⌋` for `k ≥ 1` (module docs), in u64 (`M < 2^31`, `k ≤ 33`).
fn rounded_quotient(m: i32, k: u32, n: u32) -> u64 {
    let num = ((m as u64) << k) + n as u64;
    num / (2 * n as u64)
}

/// The requantization of a cell with `n ≥ 1` columns: `rq / n` (module docs); `n = 0` gives
/// `rq` itself (the sum of an empty cell is 0 anyway).
pub fn count_requant(rq: Requant, n: u32) -> Requant {
    if n <= 1 || rq.multiplier() == 0 {
        return rq;
    }
    let b = 31 - n.leading_zeros(); // 2^b ≤ n < 2^(b+1), b ≥ 1
    let (mut m, mut extra) = (rounded_quotient(rq.multiplier(), b + 1, n), b);
    if m < MULTIPLIER_MIN as u64 {
        m = rounded_quotient(rq.multiplier(), b + 2, n);
        extra = b + 1;
    }
    let mut shift = rq.shift() + extra as i32;
    if m >= 1u64 << 31 {
        m = MULTIPLIER_MIN as u64;
        shift -= 1;
    }
    Requant::new(m as i32, shift).unwrap_or(Requant::ZERO)
}

/// Checks the parameters read from a blob: every multiplier is usable.
pub fn check(q: &PoolQ) -> Result<(), QuantError> {
    for rq in q.requant {
        Requant::new(rq.multiplier(), rq.shift())?;
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing, clippy::arithmetic_side_effects)]
mod tests {
    use super::*;

    fn q(scale: f32, zp: i32) -> QParams {
        QParams::new(scale, zp).unwrap()
    }

    #[test]
    fn count_requant_by_hand() {
        // rq = 0.75 = 3·2^29 · 2^−31: M = 3·2^29, shift 0.
        let rq = Requant::from_scale(0.75).unwrap();
        assert_eq!((rq.multiplier(), rq.shift()), (3 << 29, 0));
        // n = 3: b = 1, ⌊(3·2^31 + 3)/6⌋ = 2^30 → 0.25 = 2^30 · 2^−32.
        let r3 = count_requant(rq, 3);
        assert_eq!((r3.multiplier(), r3.shift()), (1 << 30, 1));
        assert_eq!(r3.scale(), 0.25);
        // n = 2: b = 1, ⌊(3·2^31 + 2)/4⌋ = 3·2^29 (≥ 2^30), shift 1.
        let r2 = count_requant(rq, 2);
        assert_eq!((r2.multiplier(), r2.shift()), (3 << 29, 1));
        assert_eq!(r2.scale(), 0.375);
        // n = 5 with M = 2^30 (0.5): b = 2, ⌊(2^33 + 5)/10⌋ = 858993459 < 2^30 →
        // ⌊(2^34 + 5)/10⌋ = 1717986918 (0.1 rounded), shift 3.
        let half = Requant::from_scale(0.5).unwrap();
        let r5 = count_requant(half, 5);
        assert_eq!((r5.multiplier(), r5.shift()), (1_717_986_918, 3));
        // n = 1 and the zero multiplier are unchanged.
        assert_eq!(count_requant(rq, 1), rq);
        assert_eq!(count_requant(Requant::ZERO, 7), Requant::ZERO);
        // A tiny scale over a large count flushes to zero instead of an invalid shift.
        let tiny = Requant::new(1 << 30, 31).unwrap();
        assert_eq!(count_requant(tiny, 1000), Requant::ZERO);
    }

    /// The derived multiplier against the exact f64 quotient, over scales and counts.
    #[test]
    fn count_requant_is_within_2_pow_minus_30() {
        let mut seed = 0x1234_5678_9abc_def0u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for _ in 0..20_000 {
            let scale = (next() % 1_000_000) as f64 / 1e5 + 1e-4; // 1e-4 .. 10
            let n = (next() % 20_000) as u32 + 1;
            let rq = Requant::from_scale(scale).unwrap();
            let got = count_requant(rq, n);
            let want = rq.scale() / n as f64;
            assert!(got.multiplier() >= MULTIPLIER_MIN, "{scale} {n} {got:?}");
            let rel = (got.scale() - want).abs() / want;
            assert!(rel <= libm::exp2(-30.0), "{scale} {n}: {rel:e}");
        }
    }

    /// `average` is the correctly rounded quotient (ties toward +∞) against f64, except
    /// within the multiplier's error of a tie; saturation at both ends.
    #[test]
    fn average_against_f64() {
        let p = PoolQ::new(
            [q(0.05, -10), q(0.02, 3)],
            [q(0.04, -128), q(0.03, 5)],
            [Requant::from_scale(0.05 / 0.04).unwrap(), Requant::from_scale(0.02 / 0.03).unwrap()],
            RoundingRule::SingleRoundHalfUp,
        );
        let (mut checked, mut near_tie) = (0, 0);
        for h in 0..2 {
            // The stored pair is the blob's; the reference divides its exact value by n.
            let rq = p.requant[h];
            let r = rq.scale();
            for n in 1..300u32 {
                for sum in (-(255 * n as i32)..=255 * n as i32).step_by(n as usize * 7 + 1) {
                    let exact = sum as f64 * r / n as f64;
                    let frac = exact - libm::floor(exact);
                    if (frac - 0.5).abs() < 1e-6 {
                        near_tie += 1;
                        continue;
                    }
                    let want = (libm::floor(exact + 0.5) as i32 + p.output[h].zero_point).clamp(-128, 127);
                    assert_eq!(p.average(h, sum, count_requant(rq, n)) as i32, want, "{h} {n} {sum}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 10_000 && near_tie < checked / 100, "{checked} {near_tie}");
        // Exact ties round up: sum 3 over n = 2 at ratio 1 is 1.5 → 2.
        let one = Requant::from_scale(1.0).unwrap();
        let p1 = PoolQ { requant: [one; 2], output: [q(1.0, 0); 2], ..p };
        assert_eq!(p1.average(0, 3, count_requant(one, 2)), 2);
        assert_eq!(p1.average(0, -3, count_requant(one, 2)), -1);
        assert_eq!(p1.average(0, 255 * 4, count_requant(one, 2)), 127);
        assert_eq!(p1.average(0, -255 * 4, count_requant(one, 2)), -128);
        // The grid value of the output zero point is 0.
        assert_eq!(p.grid_value(1, 5), 0.0);
        assert_eq!(p.term(0, 0.0), 0);
        assert_eq!(PoolQ::half(79, 80), 0);
        assert_eq!(PoolQ::half(80, 80), 1);
    }
}
