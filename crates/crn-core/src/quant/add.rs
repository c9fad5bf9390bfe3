//! Element-wise int8 addition with an optional fused ReLU (residual connections:
//! `docs/int8-contract.md` §12).
//!
//! Inputs `a` (scale `s_a`, zero point `z_a`) and `b` (`s_b`, `z_b`), output (`s_y`, `z_y`).
//! The two real multipliers `S_a = s_a/s_y`, `S_b = s_b/s_y` share one shift `t ∈ [0, 62]`:
//! `A = ⌊S_a·2^t + ½⌋`, `B = ⌊S_b·2^t + ½⌋` (i32, ≥ 0). Per element, in i64:
//!
//! ```text
//! r = ((a − z_a)·A + (b − z_b)·B + 2^(t−1)) >> t      (t = 0: no rounding term)
//! y = saturate_i8(r, z_y)                              (ReLU: saturate_i8_relu)
//! ```
//!
//! One rounding of the exact sum, ties toward +∞. The model's [`RoundingRule`](super::RoundingRule)
//! does not apply: this is not an `(M, shift)` requantization of one accumulator (there are two
//! multipliers on one shift, and `A`, `B` are not normalised to [2^30, 2^31)), like the
//! LayerNorm affine (§7). `|(a − z_a)·A| ≤ 255·(2^31 − 1) < 2^39`, so the i64 sum is exact.

use super::{check_len, check_zero_point, saturate_i8, saturate_i8_relu, QParams, QuantError, Result};

/// Largest shift of an [`AddI8`] (the multiplier range is then `[0, 2^−31)`).
pub const ADD_SHIFT_MAX: u32 = 62;

/// Parameters of one int8 addition `y = a ⊕ b` (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct AddI8 {
    /// Zero point of `a`, in [−128, 127].
    pub a_zero_point: i32,
    /// Zero point of `b`, in [−128, 127].
    pub b_zero_point: i32,
    /// `A ≈ S_a·2^shift`, ≥ 0.
    pub a_multiplier: i32,
    /// `B ≈ S_b·2^shift`, ≥ 0.
    pub b_multiplier: i32,
    /// The common shift `t`, in [0, 62].
    pub shift: u32,
    /// Zero point of the output, in [−128, 127].
    pub output_zero_point: i32,
    /// Fused ReLU: clamp from below at the output zero point.
    pub relu: bool,
}

impl AddI8 {
    /// Checks and builds the parameters (as read from a weight blob): zero points in
    /// [−128, 127] ([`QuantError::ZeroPointInvalid`]), multipliers ≥ 0 and shift ≤ 62
    /// ([`QuantError::RequantInvalid`]).
    pub const fn new(
        a_zero_point: i32,
        b_zero_point: i32,
        a_multiplier: i32,
        b_multiplier: i32,
        shift: u32,
        output_zero_point: i32,
        relu: bool,
    ) -> Result<Self> {
        let p =
            AddI8 { a_zero_point, b_zero_point, a_multiplier, b_multiplier, shift, output_zero_point, relu };
        match p.check() {
            Ok(()) => Ok(p),
            Err(e) => Err(e),
        }
    }

    /// The checks of [`AddI8::new`] (the fields are public, so the kernels repeat them).
    const fn check(&self) -> Result<()> {
        if let Err(e) = check_zero_point(self.a_zero_point) {
            return Err(e);
        }
        if let Err(e) = check_zero_point(self.b_zero_point) {
            return Err(e);
        }
        if let Err(e) = check_zero_point(self.output_zero_point) {
            return Err(e);
        }
        if self.a_multiplier < 0 || self.b_multiplier < 0 || self.shift > ADD_SHIFT_MAX {
            return Err(QuantError::RequantInvalid);
        }
        Ok(())
    }

    /// Host side (f64): `S_a = s_a/s_y`, `S_b = s_b/s_y`; `t` = the largest value in [0, 62]
    /// with `⌊max(S_a, S_b)·2^t + ½⌋ ≤ 2^31 − 1`; `A = ⌊S_a·2^t + ½⌋`, `B = ⌊S_b·2^t + ½⌋`.
    ///
    /// Each multiplier is then within ½ of `S·2^t`, so the result is within ½ LSB + `255·2^−t`
    /// of the exact `S_a·(a − z_a) + S_b·(b − z_b)`; for every `t < 62`,
    /// `max(S)·2^t ≥ 2^30 − ¼`, so that extra term is at most about `255·max(S)·2^−30`.
    ///
    /// Errors: a scale NaN, infinite or ≤ 0 ([`QuantError::ScaleInvalid`]); a zero point out of
    /// range; `max(S_a, S_b) ≥ 2^31 − ½` (no `t ≥ 0` fits: [`QuantError::ScaleTooLarge`]).
    pub fn from_qparams(a: QParams, b: QParams, out: QParams, relu: bool) -> Result<Self> {
        let valid = |s: f32| s.is_finite() && s > 0.0;
        if !(valid(a.scale) && valid(b.scale) && valid(out.scale)) {
            return Err(QuantError::ScaleInvalid);
        }
        let (sa, sb) = (a.scale as f64 / out.scale as f64, b.scale as f64 / out.scale as f64);
        let max = sa.max(sb);
        if !max.is_finite() {
            return Err(QuantError::ScaleTooLarge);
        }
        // ⌊v + ½⌋ of v = S·2^t is exact in f64 whenever v ≤ 2^31 (v + ½ needs ulp(v) ≤ ½).
        let round = |s: f64, t: u32| libm::floor(s * libm::exp2(t as f64) + 0.5);
        let limit = i32::MAX as f64;
        let shift =
            (0..=ADD_SHIFT_MAX).rev().find(|&t| round(max, t) <= limit).ok_or(QuantError::ScaleTooLarge)?;
        AddI8::new(
            a.zero_point,
            b.zero_point,
            round(sa, shift) as i32,
            round(sb, shift) as i32,
            shift,
            out.zero_point,
            relu,
        )
    }

    /// One output element (parameters checked).
    #[inline(always)]
    fn apply(&self, a: i8, b: i8) -> i8 {
        let da = (a as i32 - self.a_zero_point) as i64;
        let db = (b as i32 - self.b_zero_point) as i64;
        // |da·A + db·B| < 2^40, the rounding term ≤ 2^61: exact in i64.
        let sum = da * self.a_multiplier as i64 + db * self.b_multiplier as i64;
        let r = if self.shift == 0 { sum } else { (sum + (1i64 << (self.shift - 1))) >> self.shift };
        let r = r.clamp(i32::MIN as i64, i32::MAX as i64) as i32;
        if self.relu {
            saturate_i8_relu(r, self.output_zero_point)
        } else {
            saturate_i8(r, self.output_zero_point)
        }
    }
}

/// `out[i] = a[i] ⊕ b[i]` (module documentation). All three slices have the same length, else
/// [`QuantError::ShapeMismatch`]; invalid parameters are the errors of [`AddI8::new`].
pub fn add_i8(p: &AddI8, a: &[i8], b: &[i8], out: &mut [i8]) -> Result<()> {
    p.check()?;
    check_len(a.len(), b.len())?;
    check_len(a.len(), out.len())?;
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = p.apply(x, y);
    }
    Ok(())
}

/// `x[i] = x[i] ⊕ c[i]` in place, `x` being input `a` of [`add_i8`] (same bytes).
pub fn add_i8_in_place(p: &AddI8, x: &mut [i8], c: &[i8]) -> Result<()> {
    p.check()?;
    check_len(x.len(), c.len())?;
    for (v, &y) in x.iter_mut().zip(c) {
        *v = p.apply(*v, y);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::vec::Vec;

    fn add1(p: &AddI8, a: i8, b: i8) -> i8 {
        let mut out = [0i8; 1];
        add_i8(p, &[a], &[b], &mut out).unwrap();
        out[0]
    }

    fn params(za: i32, zb: i32, ma: i32, mb: i32, t: u32, zy: i32, relu: bool) -> AddI8 {
        AddI8::new(za, zb, ma, mb, t, zy, relu).unwrap()
    }

    #[test]
    fn hand_worked_ties_round_toward_plus_infinity() {
        // A = B = 1, t = 1: y = round_half_up((a + b)/2).
        let p = params(0, 0, 1, 1, 1, 0, false);
        assert_eq!(add1(&p, 1, 0), 1); // 0.5 → 1
        assert_eq!(add1(&p, -1, 0), 0); // −0.5 → 0
        assert_eq!(add1(&p, -3, 0), -1); // −1.5 → −1
        assert_eq!(add1(&p, 2, 1), 2); // 1.5 → 2
        assert_eq!(add1(&p, -2, -1), -1); // −1.5 → −1
        assert_eq!(add1(&p, -2, 0), -1); // −1 exact
                                         // A = 3, B = 1, t = 2, z_a = 1, z_b = −2: (3·(a−1) + (b+2) + 2) >> 2.
        let p = params(1, -2, 3, 1, 2, 4, false);
        assert_eq!(add1(&p, 3, -1), 6); // 3·2 + 1 = 7 → 7/4 = 1.75 → 2, + 4
        assert_eq!(add1(&p, 0, -4), 3); // −3 − 2 = −5 → −1.25 → −1, + 4
        assert_eq!(add1(&p, 0, -3), 3); // −3 − 1 = −4 → −1 exact, + 4
        assert_eq!(add1(&p, 0, 0), 4); // −3 + 2 = −1 → −0.25 → 0, + 4
        assert_eq!(add1(&p, 0, 4), 5); // −3 + 6 = 3 → 0.75 → 1, + 4
        assert_eq!(add1(&p, 0, 1), 4); // −3 + 3 = 0 → 0, + 4
        assert_eq!(add1(&p, 0, 3), 5); // −3 + 5 = 2 → 0.5 (tie) → 1, + 4
        assert_eq!(add1(&p, 0, -1), 4); // −3 + 1 = −2 → −0.5 (tie) → 0, + 4
        assert_eq!(add1(&p, 0, -5), 3); // −3 − 3 = −6 → −1.5 (tie) → −1, + 4
    }

    #[test]
    fn hand_worked_t0_saturation_and_relu() {
        // t = 0: no rounding term, y = 3·(a − 1) + 2·(b + 2) + z_y.
        let p = params(1, -2, 3, 2, 0, -7, false);
        assert_eq!(add1(&p, 10, -7), 10); // 27 − 10 = 17, − 7
        assert_eq!(add1(&p, 1, -2), -7); // both at their zero points
                                         // Saturation at both ends (A = B = 1, t = 0).
        let p = params(0, 0, 1, 1, 0, 0, false);
        assert_eq!(add1(&p, 127, 127), 127); // 254
        assert_eq!(add1(&p, -128, -128), -128); // −256
        assert_eq!(add1(&p, 100, 27), 127);
        assert_eq!(add1(&p, -100, -28), -128);
        assert_eq!(add1(&p, -100, 99), -1);
        // Largest magnitudes: (127 + 128)·(2^31 − 1)·2, t = 0, saturates without overflow.
        let p = params(-128, -128, i32::MAX, i32::MAX, 0, 127, false);
        assert_eq!(add1(&p, 127, 127), 127);
        let p = params(127, 127, i32::MAX, i32::MAX, 0, -128, false);
        assert_eq!(add1(&p, -128, -128), -128);
        let p = params(127, 127, i32::MAX, i32::MAX, 62, -128, false);
        assert_eq!(add1(&p, -128, -128), -128); // −255·(2^32 − 2)/2^62 ≈ −2.4e−7 → 0, − 128
                                                // ReLU clamps at the output zero point.
        let p = params(0, 0, 1, 1, 0, 5, true);
        assert_eq!(add1(&p, -10, 0), 5); // −10 + 5 = −5 → max(−5, 5)
        assert_eq!(add1(&p, -3, -2), 5); // exactly at the zero point
        assert_eq!(add1(&p, -3, -1), 5); // −4 + 5 = 1 → 5
        assert_eq!(add1(&p, 3, 1), 9);
        assert_eq!(add1(&p, 127, 127), 127);
        let p = params(0, 0, 1, 1, 0, -128, true);
        assert_eq!(add1(&p, -128, 0), -128);
        let p = params(0, 0, 1, 1, 0, 127, true);
        assert_eq!(add1(&p, -128, -128), 127);
    }

    #[test]
    fn checks_are_typed_errors() {
        assert_eq!(AddI8::new(128, 0, 1, 1, 0, 0, false), Err(QuantError::ZeroPointInvalid));
        assert_eq!(AddI8::new(0, -129, 1, 1, 0, 0, false), Err(QuantError::ZeroPointInvalid));
        assert_eq!(AddI8::new(0, 0, 1, 1, 0, 200, false), Err(QuantError::ZeroPointInvalid));
        assert_eq!(AddI8::new(0, 0, -1, 1, 0, 0, false), Err(QuantError::RequantInvalid));
        assert_eq!(AddI8::new(0, 0, 1, i32::MIN, 0, 0, false), Err(QuantError::RequantInvalid));
        assert_eq!(AddI8::new(0, 0, 1, 1, 63, 0, false), Err(QuantError::RequantInvalid));
        assert!(AddI8::new(0, 0, 0, i32::MAX, 62, 0, false).is_ok());
        let p = params(0, 0, 1, 1, 0, 0, false);
        let mut out = [0i8; 3];
        assert_eq!(
            add_i8(&p, &[0; 3], &[0; 2], &mut out),
            Err(QuantError::ShapeMismatch { expected: 3, got: 2 })
        );
        assert_eq!(
            add_i8(&p, &[0; 3], &[0; 3], &mut out[..2]),
            Err(QuantError::ShapeMismatch { expected: 3, got: 2 })
        );
        assert_eq!(
            add_i8_in_place(&p, &mut out, &[0; 4]),
            Err(QuantError::ShapeMismatch { expected: 3, got: 4 })
        );
        // Fields are public: the kernels re-check them instead of trusting the constructor.
        let bad = AddI8 { shift: 70, ..p };
        assert_eq!(add_i8(&bad, &[0; 3], &[0; 3], &mut out), Err(QuantError::RequantInvalid));
        assert_eq!(add_i8_in_place(&bad, &mut out, &[0; 3]), Err(QuantError::RequantInvalid));
        let bad = AddI8 { output_zero_point: -1000, ..p };
        assert_eq!(add_i8(&bad, &[0; 3], &[0; 3], &mut out), Err(QuantError::ZeroPointInvalid));
        assert!(add_i8(&p, &[], &[], &mut []).is_ok());
    }

    fn q(scale: f32, zero_point: i32) -> QParams {
        QParams::new(scale, zero_point).unwrap()
    }

    #[test]
    fn from_qparams_hand_worked() {
        // S_a = 1/2, S_b = 1/4: ⌊½·2^32 + ½⌋ = 2^31 is too big, so t = 31, A = 2^30, B = 2^29.
        let p = AddI8::from_qparams(q(0.5, 3), q(0.25, -4), q(1.0, 9), true).unwrap();
        assert_eq!(p, AddI8::new(3, -4, 1 << 30, 1 << 29, 31, 9, true).unwrap());
        // Equal scales: S = 1, t = 30, A = B = 2^30.
        let p = AddI8::from_qparams(q(0.1, 0), q(0.1, 0), q(0.1, 0), false).unwrap();
        assert_eq!((p.a_multiplier, p.b_multiplier, p.shift), (1 << 30, 1 << 30, 30));
        // S_a = 1.5·2^30 < 2^31 − ½: t = 0, A = 1.5·2^30; S_b = 2^−40 rounds to 0 at t = 0.
        let p = AddI8::from_qparams(
            q(1.5 * (1u32 << 30) as f32, 0),
            q(1.0 / (1u64 << 40) as f32, 0),
            q(1.0, 0),
            false,
        )
        .unwrap();
        assert_eq!((p.a_multiplier, p.b_multiplier, p.shift), (3 << 29, 0, 0));
        // Tiny scales: S_b = 2^−40 gives t = 62, B = 2^22; S_a = 2^−60, A = 2^2.
        let p =
            AddI8::from_qparams(q(1.0 / (1u64 << 20) as f32, 0), q(1.0, 0), q((1u64 << 40) as f32, 0), false)
                .unwrap();
        assert_eq!((p.a_multiplier, p.b_multiplier, p.shift), (4, 1 << 22, 62));
        // S = 2^31: no shift fits.
        let big = AddI8::from_qparams(q(2_147_483_648.0, 0), q(1.0, 0), q(1.0, 0), false);
        assert_eq!(big, Err(QuantError::ScaleTooLarge));
        let bad = QParams { scale: 0.0, zero_point: 0 };
        assert_eq!(AddI8::from_qparams(bad, q(1.0, 0), q(1.0, 0), false), Err(QuantError::ScaleInvalid));
        let bad = QParams { scale: f32::NAN, zero_point: 0 };
        assert_eq!(AddI8::from_qparams(q(1.0, 0), q(1.0, 0), bad, false), Err(QuantError::ScaleInvalid));
        let bad = QParams { scale: 1.0, zero_point: 128 };
        assert_eq!(AddI8::from_qparams(q(1.0, 0), bad, q(1.0, 0), false), Err(QuantError::ZeroPointInvalid));
    }

    #[test]
    fn from_qparams_is_within_half_an_lsb_of_the_real_sum() {
        let sets = [
            // Residual of a ResNet block: similar scales, asymmetric zero points.
            (q(0.031, -12), q(0.047, 5), q(0.06, -20)),
            // Very different scales; output finer than one input (S_b > 1).
            (q(0.002, 127), q(0.5, -128), q(0.13, 0)),
            // Output coarse: both multipliers small.
            (q(0.01, -128), q(0.0123, 0), q(1.7, 3)),
        ];
        for (a, b, y) in sets {
            for relu in [false, true] {
                let p = AddI8::from_qparams(a, b, y, relu).unwrap();
                let (sa, sb) = (a.scale as f64 / y.scale as f64, b.scale as f64 / y.scale as f64);
                // The multipliers' rounding: ≤ 255·2^−t (twice 255 times ½·2^−t), plus f64 noise.
                let tiny = 255.0 * libm::exp2(-(p.shift as f64)) + 1e-9;
                assert!(tiny < 1e-6);
                let mut worst = 0.0f64;
                let mut inside = 0;
                for qa in -128..=127i32 {
                    for qb in -128..=127i32 {
                        let exact = sa * (qa - a.zero_point) as f64 + sb * (qb - b.zero_point) as f64;
                        let target = exact + y.zero_point as f64;
                        let lo = if relu { y.zero_point as f64 } else { -128.0 };
                        let got = add1(&p, qa as i8, qb as i8) as f64;
                        if got == 127.0 {
                            assert!(target >= 126.5 - tiny, "{qa} {qb}: 127 for {target}");
                        } else if got == lo {
                            assert!(target <= lo + 0.5 + tiny, "{qa} {qb}: {lo} for {target}");
                        } else {
                            let err = (got - target).abs();
                            assert!(err <= 0.5 + tiny, "{qa} {qb}: {got} for {target}");
                            worst = worst.max(err);
                            inside += 1;
                        }
                    }
                }
                assert!(inside > 1000, "degenerate set: {inside} unsaturated outputs");
                std::println!("add_i8 from_qparams {p:?}: worst {worst:.7} LSB over {inside} unsaturated");
            }
        }
    }

    /// The formula written independently: the nearest integer to `num/2^t` (ties toward +∞) as
    /// a floor division of `2·num + 2^t` by `2^(t+1)` in i128.
    fn reference(p: &AddI8, a: i8, b: i8) -> i8 {
        let num = (a as i128 - p.a_zero_point as i128) * p.a_multiplier as i128
            + (b as i128 - p.b_zero_point as i128) * p.b_multiplier as i128;
        let r = (2 * num + (1i128 << p.shift)).div_euclid(1i128 << (p.shift + 1));
        let mut y = (r + p.output_zero_point as i128).clamp(-128, 127);
        if p.relu {
            y = y.max(p.output_zero_point as i128);
        }
        y as i8
    }

    fn zero_point() -> impl Strategy<Value = i32> {
        prop_oneof![Just(-128i32), Just(127), Just(0), -128i32..=127]
    }

    fn multiplier() -> impl Strategy<Value = i32> {
        prop_oneof![Just(0i32), Just(1), Just(i32::MAX), Just(1 << 30), 0i32..=i32::MAX, 0i32..4096]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(500))]

        #[test]
        fn matches_independent_reference(
            (za, zb, zy) in (zero_point(), zero_point(), zero_point()),
            (ma, mb) in (multiplier(), multiplier()),
            shift in prop_oneof![Just(0u32), Just(1), Just(62), 0u32..=62],
            relu in any::<bool>(),
            a in proptest::collection::vec(any::<i8>(), 0..64),
            seed in any::<u64>(),
        ) {
            let p = params(za, zb, ma, mb, shift, zy, relu);
            let mut s = seed | 1;
            let b: Vec<i8> = a.iter().map(|_| { s ^= s << 13; s ^= s >> 7; s ^= s << 17; s as i8 }).collect();
            let mut out = std::vec![0i8; a.len()];
            add_i8(&p, &a, &b, &mut out).unwrap();
            let want: Vec<i8> = a.iter().zip(&b).map(|(&x, &y)| reference(&p, x, y)).collect();
            prop_assert_eq!(&out, &want);
            let mut x = a.clone();
            add_i8_in_place(&p, &mut x, &b).unwrap();
            prop_assert_eq!(&x, &want);
        }
    }
}
