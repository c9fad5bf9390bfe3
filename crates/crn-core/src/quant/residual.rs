//! A residual sum fused with the accumulators of the conv before it (`docs/int8-contract.md`
//! §16): `y = relu(conv2(·) + identity)` of a BasicBlock with one rounding instead of two
//! (conv2's output is not rounded to int8 before the sum).
//!
//! Inputs: conv2's i32 accumulators `acc[c][p]` (bias included; real value `acc · s_acc[c]`,
//! `s_acc[c] = s_in · s_w[c]`) and the int8 identity `x[c][p]` (`s_x`, `z_x`); output
//! (`s_y`, `z_y`), written over the identity. The real multipliers `S_c = s_acc[c]/s_y` and
//! `S_x = s_x/s_y` share one shift `t ∈ [0, 62]`: `A[c] = ⌊S_c·2^t + ½⌋`, `B = ⌊S_x·2^t + ½⌋`
//! (i32, ≥ 0), `t` the largest shift with every multiplier ≤ 2^31 − 1. Per element, in i64:
//!
//! ```text
//! r = (acc·A[c] + (x − z_x)·B + 2^(t−1)) >> t          (t = 0: no rounding term)
//! y = saturate_i8_relu(r, z_y)
//! ```
//!
//! `|acc·A| < 2^62`, `|(x − z_x)·B| < 2^39`, so with the rounding term (≤ 2^61) the i64 sum
//! is exact. One rounding of the exact sum, ties toward +∞ (as §12 and the LayerNorm affine:
//! not an `(M, shift)` requantization, so the blob's rounding rule does not apply).

use super::{check_len, check_zero_point, saturate_i8_relu, QParams, QuantError, Result};

/// Largest shift.
pub const RESIDUAL_SHIFT_MAX: u32 = 62;

/// Most channels [`residual_multipliers`] computes multipliers for (ResNet-50's layer4: 2048).
pub const RESIDUAL_CHANNELS_MAX: usize = 2048;

/// Parameters of one fused residual sum (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResidualI8<'a> {
    /// `A[c] ≈ S_c·2^shift` per channel of the accumulators, ≥ 0.
    pub acc_multiplier: &'a [i32],
    /// Zero point of the identity, in [−128, 127].
    pub identity_zero_point: i32,
    /// `B ≈ S_x·2^shift`, ≥ 0.
    pub identity_multiplier: i32,
    /// The common shift `t`, in [0, 62].
    pub shift: u32,
    /// Zero point of the output, in [−128, 127].
    pub output_zero_point: i32,
}

impl ResidualI8<'_> {
    /// Checks the ranges ([`QuantError::ZeroPointInvalid`], [`QuantError::RequantInvalid`]).
    pub fn check(&self) -> Result<()> {
        check_zero_point(self.identity_zero_point)?;
        check_zero_point(self.output_zero_point)?;
        if self.identity_multiplier < 0
            || self.shift > RESIDUAL_SHIFT_MAX
            || self.acc_multiplier.iter().any(|&a| a < 0)
        {
            return Err(QuantError::RequantInvalid);
        }
        Ok(())
    }
}

/// Host side: the shift and multipliers for accumulator scales `acc_scales` (`s_in·s_w[c]`),
/// identity `x` and output `out` (f64): `(A, B, t)`. [`QuantError::ScaleInvalid`] for a
/// non-finite or non-positive scale, [`QuantError::ScaleTooLarge`] when a multiplier is
/// ≥ 2^31 − ½ (no shift fits).
pub fn residual_multipliers(
    acc_scales: &[f64],
    x: QParams,
    out: QParams,
) -> Result<(heapless::Vec<i32, RESIDUAL_CHANNELS_MAX>, i32, u32)> {
    let ok = |s: f64| s.is_finite() && s > 0.0;
    let (sx, sy) = (f64::from(x.scale), f64::from(out.scale));
    if !ok(sx) || !ok(sy) || acc_scales.iter().any(|&s| !ok(s)) {
        return Err(QuantError::ScaleInvalid);
    }
    let m = acc_scales.iter().fold(sx, |m, &s| m.max(s)) / sy;
    let limit = i32::MAX as f64;
    let fits = |t: u32| libm::floor(m * libm::exp2(t as f64) + 0.5) <= limit;
    let t = (0..=RESIDUAL_SHIFT_MAX).rev().find(|&t| fits(t)).ok_or(QuantError::ScaleTooLarge)?;
    let mul = |s: f64| libm::floor(s / sy * libm::exp2(t as f64) + 0.5) as i32;
    let mut a = heapless::Vec::new();
    for &s in acc_scales {
        a.push(mul(s)).map_err(|_| QuantError::ShapeMismatch {
            expected: RESIDUAL_CHANNELS_MAX,
            got: acc_scales.len(),
        })?;
    }
    Ok((a, mul(sx), t))
}

/// `x ← relu(acc ⊕ x)` per the module documentation; `acc` and `x` are channel-major with
/// `plane` elements per channel and `acc_multiplier.len()` channels.
pub fn residual_relu_i8(p: &ResidualI8<'_>, acc: &[i32], x: &mut [i8], plane: usize) -> Result<()> {
    p.check()?;
    let n = p
        .acc_multiplier
        .len()
        .checked_mul(plane)
        .ok_or(QuantError::ShapeMismatch { expected: 0, got: plane })?;
    check_len(n, acc.len())?;
    check_len(n, x.len())?;
    if plane == 0 {
        return Ok(());
    }
    let (zx, b, zy) = (p.identity_zero_point as i64, p.identity_multiplier as i64, p.output_zero_point);
    let round = if p.shift == 0 { 0 } else { 1i64 << (p.shift - 1) };
    for ((a, xs), &m) in acc.chunks_exact(plane).zip(x.chunks_exact_mut(plane)).zip(p.acc_multiplier) {
        let m = m as i64;
        for (&a, v) in a.iter().zip(xs.iter_mut()) {
            let r = (a as i64 * m + (*v as i64 - zx) * b + round) >> p.shift;
            *v = saturate_i8_relu(r.clamp(i32::MIN as i64, i32::MAX as i64) as i32, zy);
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::indexing_slicing, clippy::unwrap_used, clippy::arithmetic_side_effects)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn p(a: &[i32], zx: i32, b: i32, t: u32, zy: i32) -> ResidualI8<'_> {
        ResidualI8 {
            acc_multiplier: a,
            identity_zero_point: zx,
            identity_multiplier: b,
            shift: t,
            output_zero_point: zy,
        }
    }

    #[test]
    fn hand_worked_ties_saturation_and_relu() {
        // t = 2: r = (acc·A + (x − zx)·B + 2) >> 2.
        let a = [1];
        let mut x = [3i8, 0, 1, 127, -128];
        let acc = [3, -1, -6, 1000, -1000];
        // zx = 1, B = 2: (3 + 4 + 2) >> 2 = 2; (−1 − 2 + 2) >> 2 = −1 → relu at zy = 0 → 0;
        // (−6 + 0 + 2) >> 2 = −1 → 0; (1000 + 252 + 2) >> 2 = 313 → 127; (−1000 − 258 + 2) → 0.
        residual_relu_i8(&p(&a, 1, 2, 2, 0), &acc, &mut x, 5).unwrap();
        assert_eq!(x, [2, 0, 0, 127, 0]);
        // Ties toward +∞: (2 + 0 + 2) >> 2 = 1 (0.5 → 1), (−2 + 2) >> 2 = 0 (−0.5 → 0).
        let mut x = [0i8, 0];
        residual_relu_i8(&p(&a, 0, 1, 2, -128), &[2, -2], &mut x, 2).unwrap();
        assert_eq!(x, [-127, -128]);
        // t = 0: exact sum, output zero point −100: 5 + 3 − 100 = −92; ReLU clamps at −100.
        let mut x = [3i8, -10];
        residual_relu_i8(&p(&[1], 0, 1, 0, -100), &[5, -1], &mut x, 2).unwrap();
        assert_eq!(x, [-92, -100]);
        // Two channels, each with its own multiplier.
        let mut x = [0i8, 0];
        residual_relu_i8(&p(&[1, 3], 0, 0, 0, 0), &[5, 5], &mut x, 1).unwrap();
        assert_eq!(x, [5, 15]);
    }

    #[test]
    fn rejects_bad_parameters_and_lengths() {
        let mut x = [0i8; 2];
        assert_eq!(
            residual_relu_i8(&p(&[1], 0, 1, 63, 0), &[0, 0], &mut x, 2),
            Err(QuantError::RequantInvalid)
        );
        assert_eq!(
            residual_relu_i8(&p(&[-1], 0, 1, 1, 0), &[0, 0], &mut x, 2),
            Err(QuantError::RequantInvalid)
        );
        assert_eq!(
            residual_relu_i8(&p(&[1], 0, 1, 1, 128), &[0, 0], &mut x, 2),
            Err(QuantError::ZeroPointInvalid)
        );
        assert!(residual_relu_i8(&p(&[1], 0, 1, 1, 0), &[0], &mut x, 2).is_err());
        assert!(residual_relu_i8(&p(&[1, 1], 0, 1, 1, 0), &[0, 0], &mut x, 2).is_err());
        let q = QParams::new(1.0, 0).unwrap();
        assert_eq!(residual_multipliers(&[f64::NAN], q, q), Err(QuantError::ScaleInvalid));
        assert_eq!(
            residual_multipliers(&[1.0], q, QParams::new(1e-12, 0).unwrap()),
            Err(QuantError::ScaleTooLarge)
        );
    }

    /// The host multipliers give the exact real sum within ½ LSB plus the multipliers' rounding.
    #[test]
    fn multipliers_reproduce_the_real_sum() {
        let (x, y) = (QParams::new(0.05, -20).unwrap(), QParams::new(0.08, -128).unwrap());
        let scales = [3.1e-5, 7.7e-4, 1.2e-6];
        let (a, b, t) = residual_multipliers(&scales, x, y).unwrap();
        assert!(t <= 62 && a.iter().all(|&m| m > 0) && b > 0);
        let mut worst = 0f64;
        for (c, &s) in scales.iter().enumerate() {
            for acc in (-200_000..200_000).step_by(997) {
                for q in (-128..128).step_by(5) {
                    let mut v = [q as i8];
                    let pr = p(&a[c..c + 1], x.zero_point, b, t, y.zero_point);
                    residual_relu_i8(&pr, &[acc], &mut v, 1).unwrap();
                    let real = acc as f64 * s + x.dequantize(q as i8);
                    let want = (real / y.scale as f64 + y.zero_point as f64).clamp(-128.0, 127.0).max(-128.0);
                    if want > -127.5 && want < 126.5 {
                        worst = worst.max((v[0] as f64 - want).abs());
                    }
                }
            }
        }
        assert!(worst <= 0.5 + 1e-6, "{worst}");
    }

    proptest! {
        /// Against an i128 evaluation of the formula.
        #[test]
        fn equals_the_formula_in_i128(
            acc in proptest::collection::vec(any::<i32>(), 6), x in proptest::collection::vec(any::<i8>(), 6),
            a0 in 0i32..=i32::MAX, a1 in 0i32..=i32::MAX, b in 0i32..=i32::MAX, t in 0u32..=62,
            zx in -128i32..128, zy in -128i32..128,
        ) {
            let a = [a0, a1];
            let mut got = x.clone();
            residual_relu_i8(&p(&a, zx, b, t, zy), &acc, &mut got, 3).unwrap();
            for i in 0..6 {
                let s = acc[i] as i128 * a[i / 3] as i128 + (x[i] as i128 - zx as i128) * b as i128;
                let r = if t == 0 { s } else { (s + (1i128 << (t - 1))) >> t };
                let y = (r.clamp(i32::MIN as i128, i32::MAX as i128) as i64 + zy as i64).clamp(zy.max(-128) as i64, 127);
                prop_assert_eq!(got[i] as i64, y);
            }
        }
    }
}
