//! Hand-worked and first-principles tests of requantization. Every expected value is either
//! written out by hand (with the arithmetic in a comment) or computed here in i128 from the
//! definition of the rounding, never by calling the code under test.

use super::*;
use proptest::prelude::*;

const P30: i32 = 1 << 30;
const MMAX: i32 = i32::MAX;

fn rq(m: i32, shift: i32) -> Requant {
    Requant::new(m, shift).unwrap()
}

fn single(acc: i32, m: i32, shift: i32) -> i32 {
    requantize(acc, rq(m, shift), RoundingRule::SingleRoundHalfUp)
}

fn double(acc: i32, m: i32, shift: i32) -> i32 {
    requantize(acc, rq(m, shift), RoundingRule::DoubleRounding)
}

/// The nearest integer to `num / 2^t`, ties toward +∞: quotient and remainder of a floor
/// division, and one comparison of the remainder with half the divisor.
fn nearest_half_up(num: i128, t: u32) -> i128 {
    let d = 1i128 << t;
    let (q, r) = (num.div_euclid(d), num.rem_euclid(d));
    if 2 * r >= d {
        q + 1
    } else {
        q
    }
}

/// The nearest integer to `num / 2^t`, ties away from zero, on the magnitude.
fn nearest_half_away(num: i128, t: u32) -> i128 {
    let d = 1i128 << t;
    let (q, r) = (num.abs() / d, num.abs() % d);
    let m = if 2 * r >= d { q + 1 } else { q };
    if num < 0 {
        -m
    } else {
        m
    }
}

fn clamp_i32(v: i128) -> i32 {
    v.clamp(i32::MIN as i128, i32::MAX as i128) as i32
}

/// Single rounding from first principles: the exact rational acc·M / 2^(31+shift).
fn single_reference(acc: i32, m: i32, shift: i32) -> i32 {
    clamp_i32(nearest_half_up(acc as i128 * m as i128, (31 + shift) as u32))
}

/// Double rounding from first principles: acc·2^L reduced mod 2^32 (two's complement wrap),
/// rounded to the nearest multiple of 2^31 ties toward +∞ (what gemmlowp's nudge computes),
/// then rounded by 2^R ties away from zero.
fn double_reference(acc: i32, m: i32, shift: i32) -> i32 {
    let (l, r) = (if shift < 0 { -shift } else { 0 }, if shift > 0 { shift } else { 0 });
    let wide = (acc as i128) << l;
    let wrapped = (wide.rem_euclid(1i128 << 32) as u32) as i32;
    let high = nearest_half_up(wrapped as i128 * m as i128, 31);
    nearest_half_away(high, r as u32) as i32
}

#[test]
fn ties_at_half_an_lsb() {
    // M = 2^30, shift 0: scale 1/2. acc = ±1 → ±0.5; ±3 → ±1.5.
    assert_eq!(single(1, P30, 0), 1); // 0.5 → 1
    assert_eq!(single(-1, P30, 0), 0); // −0.5 → 0 (toward +∞)
    assert_eq!(single(3, P30, 0), 2); // 1.5 → 2
    assert_eq!(single(-3, P30, 0), -1); // −1.5 → −1

    // Double rounding with shift 0: the tie is decided in the high multiply (nudge form:
    // (−2^30 + 1 − 2^30) / 2^31 truncates to 0), so it also goes toward +∞.
    assert_eq!(double(1, P30, 0), 1);
    assert_eq!(double(-1, P30, 0), 0);
    assert_eq!(double(3, P30, 0), 2);
    assert_eq!(double(-3, P30, 0), -1);
    // M = 2^30, shift 1: scale 1/4. acc = ±2 → ±0.5, ±6 → ±1.5.
    assert_eq!(single(2, P30, 1), 1);
    assert_eq!(single(-2, P30, 1), 0);
    assert_eq!(single(6, P30, 1), 2);
    assert_eq!(single(-6, P30, 1), -1);
    // Double: high mul gives exactly ±1, ±3; RoundingDivideByPOT rounds ties away from zero.
    assert_eq!(double(2, P30, 1), 1);
    assert_eq!(double(-2, P30, 1), -1); // differs from single (0)
    assert_eq!(double(6, P30, 1), 2);
    assert_eq!(double(-6, P30, 1), -2); // differs from single (−1)
}

#[test]
fn where_the_two_rules_differ_by_double_rounding() {
    // acc = 1, scale 1/4: exact 0.25 → 0. Double: SRDHM(1, 2^30) = round(0.5) = 1, then
    // round(1/2) = 1. Two roundings of 0.25 give 1.
    assert_eq!(single(1, P30, 1), 0);
    assert_eq!(double(1, P30, 1), 1);
    // acc = 2^30, M = 2^31 − 1, shift 31: exact 2^30·(2^31−1)/2^62 = 0.5 − 2^−32 → 0.
    // Double: SRDHM = ⌊(2^61 − 2^30 + 2^30)/2^31⌋ = 2^30; RDBPOT(2^30, 31): remainder 2^30 >
    // threshold 2^30 − 1 → 1.
    assert_eq!(single(P30, MMAX, 31), 0);
    assert_eq!(double(P30, MMAX, 31), 1);
}

#[test]
fn negative_accumulators() {
    // scale 3/4 (M = 3·2^29, shift 0): −5 → −3.75 → −4; −2 → −1.5 → −1 (single), RDBPOT has
    // no right shift here, and SRDHM ties toward +∞: −1.
    let m = 3 << 29;
    assert_eq!(single(-5, m, 0), -4);
    assert_eq!(double(-5, m, 0), -4);
    assert_eq!(single(-2, m, 0), -1);
    assert_eq!(double(-2, m, 0), -1);
    // scale 3/8 (shift 1): −4 → −1.5: single −1; double: SRDHM(−4, 3·2^29) = −3, RDBPOT(−3, 1)
    // = −2 (away from zero).
    assert_eq!(single(-4, m, 1), -1);
    assert_eq!(double(-4, m, 1), -2);
    // −1000 · 3/8 = −375 exactly, both rules.
    assert_eq!(single(-1000, m, 1), -375);
    assert_eq!(double(-1000, m, 1), -375);
}

#[test]
fn extreme_multipliers_and_accumulators() {
    // M = 2^31 − 1, shift 0: scale 1 − 2^−31. i32::MAX → 2^31 − 2 + 2^−31 → 2147483646;
    // i32::MIN → −(2^31 − 1) exactly.
    assert_eq!(single(i32::MAX, MMAX, 0), 2_147_483_646);
    assert_eq!(double(i32::MAX, MMAX, 0), 2_147_483_646);
    assert_eq!(single(i32::MIN, MMAX, 0), -2_147_483_647);
    assert_eq!(double(i32::MIN, MMAX, 0), -2_147_483_647);
    // M = 2^30, shift 0: i32::MIN / 2 = −2^30 exactly; i32::MAX / 2 = 2^30 − 0.5 → 2^30.
    assert_eq!(single(i32::MIN, P30, 0), -(1 << 30));
    assert_eq!(double(i32::MIN, P30, 0), -(1 << 30));
    assert_eq!(single(i32::MAX, P30, 0), 1 << 30);
    assert_eq!(double(i32::MAX, P30, 0), 1 << 30);
    // shift 31 (largest right shift), M = 2^31 − 1: ±(1 − 2^−31)-ish → ±1.
    assert_eq!(single(i32::MIN, MMAX, 31), -1);
    assert_eq!(double(i32::MIN, MMAX, 31), -1);
    assert_eq!(single(i32::MAX, MMAX, 31), 1);
    assert_eq!(double(i32::MAX, MMAX, 31), 1);
    // shift 31, M = 2^30: scale 2^−32; i32::MIN → −0.5: single 0, double −1 (away from zero).
    assert_eq!(single(i32::MIN, P30, 31), 0);
    assert_eq!(double(i32::MIN, P30, 31), -1);
    // Zero multiplier: everything is 0.
    for acc in [i32::MIN, -1, 0, 1, i32::MAX] {
        assert_eq!(requantize(acc, Requant::ZERO, RoundingRule::SingleRoundHalfUp), 0);
        assert_eq!(requantize(acc, Requant::ZERO, RoundingRule::DoubleRounding), 0);
    }
}

#[test]
fn left_shifts() {
    // M = 2^30, shift −1: scale exactly 1. Identity for single rounding on every value.
    for acc in [i32::MIN, -12345, -1, 0, 1, 12345, i32::MAX] {
        assert_eq!(single(acc, P30, -1), acc);
    }
    // Double rounding shifts acc left by 1 in i32 first: identity only while 2·acc fits.
    assert_eq!(double(12345, P30, -1), 12345);
    assert_eq!(double(-12345, P30, -1), -12345);
    assert_eq!(double(i32::MAX, P30, -1), -1); // 2·MAX wraps to −2, −2 · 1/2 = −1

    // M = 2^30, shift −31: scale 2^30. acc = 1 → 2^30; acc = 2 → 2^31 saturates (single),
    // while double wraps 1·2^31 to i32::MIN first: SRDHM(i32::MIN, 2^30) = −2^30.
    assert_eq!(single(1, P30, -31), 1 << 30);
    assert_eq!(single(2, P30, -31), i32::MAX);
    assert_eq!(single(-2, P30, -31), i32::MIN);
    assert_eq!(single(-3, P30, -31), i32::MIN);
    assert_eq!(double(1, P30, -31), -(1 << 30));
    assert_eq!(double(2, P30, -31), 0);
    // M = 3·2^29, shift −4: scale 0.75·16 = 12. 1000 → 12000, −7 → −84.
    assert_eq!(single(1000, 3 << 29, -4), 12000);
    assert_eq!(double(1000, 3 << 29, -4), 12000);
    assert_eq!(single(-7, 3 << 29, -4), -84);
    assert_eq!(double(-7, 3 << 29, -4), -84);
}

#[test]
fn every_shift_from_minus_31_to_31() {
    // acc = 3, M = 2^30: exact 3 · 2^−(1 + shift).
    for shift in -31..=31 {
        let expected = if shift <= -1 {
            // 3 · 2^k with k = −1 − shift ≥ 0, saturated.
            clamp_i32(3i128 << (-1 - shift))
        } else {
            // 3 / 2^(1 + shift): 1.5 → 2 at shift 0, 0.75 → 1, 0.375 → 0, …
            match shift {
                0 => 2,
                1 => 1,
                _ => 0,
            }
        };
        assert_eq!(single(3, P30, shift), expected, "shift {shift}");
        assert_eq!(single_reference(3, P30, shift), expected, "reference, shift {shift}");
        // Double: a = 3·2^L (wrapping), h = SRDHM(a, 2^30) = round(a/2) ties toward +∞, then
        // RDBPOT by R. No wrap up to L = 29: 3·2^(L−1). L = 30: 3·2^30 wraps to −2^30 → −2^29;
        // L = 31: 3·2^31 wraps to −2^31 → −2^30. R ≥ 0: h = round(1.5) = 2, then 2 / 2^R
        // rounded away from zero: 2, 1, 1 (0.5 → 1, single gives 0), then 0.
        let expected = match shift {
            -31 => -(1 << 30),
            -30 => -(1 << 29),
            s if s <= -1 => 3 << (-s - 1),
            0 => 2,
            1 | 2 => 1,
            _ => 0,
        };
        assert_eq!(double(3, P30, shift), expected, "double, shift {shift}");
        assert_eq!(double_reference(3, P30, shift), expected, "double reference, shift {shift}");
    }
}

#[test]
fn saturation_to_int8() {
    assert_eq!(saturate_i8(200, 0), 127);
    assert_eq!(saturate_i8(-200, 0), -128);
    assert_eq!(saturate_i8(100, 50), 127);
    assert_eq!(saturate_i8(-100, -50), -128);
    assert_eq!(saturate_i8(77, -5), 72);
    assert_eq!(saturate_i8(i32::MAX, 127), 127);
    assert_eq!(saturate_i8(i32::MIN, -128), -128);
    // ReLU clamps at the output zero point.
    assert_eq!(saturate_i8_relu(-10, 3), 3);
    assert_eq!(saturate_i8_relu(10, 3), 13);
    assert_eq!(saturate_i8_relu(-500, -128), -128);
    assert_eq!(saturate_i8_relu(500, 127), 127);
    // Requantize then saturate: 1000 · 1/4 = 250 + zp 0 → 127.
    assert_eq!(saturate_i8(single(1000, P30, 1), 0), 127);
    assert_eq!(saturate_i8(single(-1000, P30, 1), 0), -128);
}

#[test]
fn gemmlowp_building_blocks() {
    // SRDHM(a, b) = round(a·b / 2^31), ties toward +∞ (nudge + truncating division).
    assert_eq!(saturating_rounding_doubling_high_mul(i32::MIN, i32::MIN), i32::MAX);
    assert_eq!(saturating_rounding_doubling_high_mul(1, P30), 1); // 0.5 → 1
    assert_eq!(saturating_rounding_doubling_high_mul(-1, P30), 0); // −0.5 → 0
    assert_eq!(saturating_rounding_doubling_high_mul(-3, P30), -1); // −1.5 → −1
    assert_eq!(saturating_rounding_doubling_high_mul(i32::MIN, MMAX), -MMAX);
    // RDBPOT: ties away from zero.
    assert_eq!(rounding_divide_by_pot(5, 1), 3); // 2.5 → 3
    assert_eq!(rounding_divide_by_pot(-5, 1), -3); // −2.5 → −3
    assert_eq!(rounding_divide_by_pot(-7, 2), -2); // −1.75 → −2
    assert_eq!(rounding_divide_by_pot(-6, 2), -2); // −1.5 → −2
    assert_eq!(rounding_divide_by_pot(-5, 2), -1); // −1.25 → −1
    assert_eq!(rounding_divide_by_pot(i32::MIN, 31), -1);
    assert_eq!(rounding_divide_by_pot(i32::MAX, 31), 1);
    assert_eq!(rounding_divide_by_pot(i32::MAX, 0), i32::MAX);
}

#[test]
fn from_scale_decomposition() {
    let pair = |s: f64| {
        let r = Requant::from_scale(s).unwrap();
        (r.multiplier(), r.shift())
    };
    assert_eq!(pair(0.5), (P30, 0));
    assert_eq!(pair(0.25), (P30, 1));
    assert_eq!(pair(1.0), (P30, -1));
    assert_eq!(pair(0.75), (3 << 29, 0));
    assert_eq!(pair(12.0), (3 << 29, -4));
    // m = 1 − 2^−40 rounds up to 2^31: renormalised to (2^30, e + 1).
    assert_eq!(pair(1.0 - libm::exp2(-40.0)), (P30, -1));
    // Largest right shift and the flush below it.
    assert_eq!(pair(libm::exp2(-32.0)), (P30, 31));
    assert_eq!(pair(libm::exp2(-33.0)), (0, 0));
    assert_eq!(pair(0.0), (0, 0));
    // Largest left shift and the error above it.
    assert_eq!(pair(libm::exp2(30.0)), (P30, -31));
    assert_eq!(pair(libm::exp2(31.0) - 1.0), (MMAX, -31));
    // Just below 2^31: M rounds up to 2^31, renormalises to 2^31 itself: too large.
    assert_eq!(
        Requant::from_scale(libm::exp2(31.0) * (1.0 - libm::exp2(-40.0))),
        Err(QuantError::ScaleTooLarge)
    );
    assert_eq!(Requant::from_scale(libm::exp2(31.0)), Err(QuantError::ScaleTooLarge));
    assert_eq!(Requant::from_scale(f64::NAN), Err(QuantError::ScaleInvalid));
    assert_eq!(Requant::from_scale(f64::INFINITY), Err(QuantError::ScaleInvalid));
    assert_eq!(Requant::from_scale(-0.5), Err(QuantError::ScaleInvalid));
    // f32 scales decompose exactly; f64 ones within 2^−31 relative.
    let mut s = 0x1234_5678u64;
    for _ in 0..10_000 {
        s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        let mant = 1.0 + (s >> 11) as f64 / (1u64 << 53) as f64;
        let exp = ((s >> 3) % 60) as f64 - 31.0;
        let scale = mant * libm::exp2(exp);
        let as_f32 = scale as f32 as f64;
        assert_eq!(Requant::from_scale(as_f32).unwrap().scale(), as_f32);
        let r = Requant::from_scale(scale).unwrap();
        assert!((r.scale() - scale).abs() <= scale * libm::exp2(-31.0), "{scale}");
        assert!((MULTIPLIER_MIN..=i32::MAX).contains(&r.multiplier()));
    }
}

#[test]
fn requant_new_checks_ranges() {
    assert_eq!(Requant::new(P30 - 1, 0), Err(QuantError::RequantInvalid));
    assert_eq!(Requant::new(-5, 0), Err(QuantError::RequantInvalid));
    assert_eq!(Requant::new(P30, 32), Err(QuantError::RequantInvalid));
    assert_eq!(Requant::new(P30, -32), Err(QuantError::RequantInvalid));
    assert_eq!(Requant::new(0, 7), Ok(Requant::ZERO));
    assert!(Requant::new(MMAX, -31).is_ok());
}

#[test]
fn rule_codes_are_stable() {
    assert_eq!(RoundingRule::default(), RoundingRule::SingleRoundHalfUp);
    assert_eq!(RoundingRule::SingleRoundHalfUp.code(), 0);
    assert_eq!(RoundingRule::DoubleRounding.code(), 1);
    for rule in [RoundingRule::SingleRoundHalfUp, RoundingRule::DoubleRounding] {
        assert_eq!(RoundingRule::from_code(rule.code()), Ok(rule));
    }
    assert_eq!(RoundingRule::from_code(2), Err(QuantError::RuleCode(2)));
}

#[test]
fn accumulator_bound() {
    assert_eq!(MAX_TERMS_I32, 65_793);
    assert!(65_793i64 * 255 * 128 <= i32::MAX as i64);
    assert!(65_794i64 * 255 * 128 > i32::MAX as i64);
    assert!(check_accumulator(MAX_TERMS_I32, &[0, 0]).is_ok());
    assert_eq!(
        check_accumulator(MAX_TERMS_I32 + 1, &[]),
        Err(QuantError::AccumulatorOverflow { terms: 65_794 })
    );
    // 6272 terms (the head trunk stem, 128·7·7) leave room for |bias| up to 2^31 − 1 − 6272·32640.
    let room = i32::MAX - 6272 * 32640;
    assert!(check_accumulator(6272, &[room, -room]).is_ok());
    assert!(check_accumulator(6272, &[room + 1]).is_err());
    assert!(check_accumulator(1, &[i32::MIN]).is_err());
    assert!(check_accumulator(usize::MAX, &[]).is_err());
}

#[test]
fn qparams_host_helpers() {
    let q = QParams::new(0.5, -3).unwrap();
    assert_eq!(q.quantize(0.0), -3);
    assert_eq!(q.quantize(0.25), -2); // 0.5 → 1 (half up), 1 − 3
    assert_eq!(q.quantize(-0.25), -3); // −0.5 → 0 (half up)
    assert_eq!(q.quantize(100.0), 127);
    assert_eq!(q.quantize(-100.0), -128);
    assert_eq!(q.dequantize(-1), 1.0);
    assert!(QParams::new(0.0, 0).is_err());
    assert!(QParams::new(1.0, 128).is_err());
    let w = WeightScales { scales: &[0.5, 0.25] };
    assert_eq!(w.quantize(0, 1.25), 3); // 2.5 → 3
    assert_eq!(w.quantize(1, -100.0), -127);
    assert_eq!(w.quantize(5, 1.0), 0);
    let out = QParams::new(0.125, 0).unwrap();
    // 0.5 · 0.25 / 0.125 = 1 exactly: (2^30, −1).
    assert_eq!(w.requant(1, q, out), Ok(Requant::new(P30, -1).unwrap()));
    assert_eq!(w.bias(0, 1.0, q), 4); // 1 / (0.5·0.5)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4000))]

    #[test]
    fn single_rounding_matches_the_exact_rational(
        acc in any::<i32>(),
        m in prop_oneof![Just(0), Just(P30), Just(MMAX), P30..=MMAX],
        shift in -31i32..=31,
    ) {
        prop_assert_eq!(single(acc, m, shift), single_reference(acc, m, shift));
    }

    #[test]
    fn double_rounding_matches_its_definition(
        acc in prop_oneof![any::<i32>(), -70_000i32..70_000, Just(i32::MIN), Just(i32::MAX)],
        m in prop_oneof![Just(0), Just(P30), Just(MMAX), P30..=MMAX],
        shift in -31i32..=31,
    ) {
        prop_assert_eq!(double(acc, m, shift), double_reference(acc, m, shift));
    }

    #[test]
    fn the_rules_agree_within_one_when_no_left_shift_wraps(
        acc in -(1i32 << 24)..(1i32 << 24),
        m in P30..=MMAX,
        shift in 0i32..=31,
    ) {
        let d = (single(acc, m, shift) as i64 - double(acc, m, shift) as i64).abs();
        prop_assert!(d <= 1);
    }
}

/// The threshold table quantizes exactly as `QParams::quantize` (f64): random bit patterns
/// (every class of f32), each threshold and its neighbours, the specials; scales from
/// subnormal to 1e30, zero points at both ends.
#[test]
fn thresholds_quantize_as_the_f64_rule() {
    let mut st = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        st ^= st << 13;
        st ^= st >> 7;
        st ^= st << 17;
        st
    };
    let specials = [
        0.0f32,
        -0.0,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        f32::MAX,
        f32::MIN,
        f32::MIN_POSITIVE,
        1e-45,
        -1e-45,
        0.5,
        -0.5,
    ];
    let mut params =
        std::vec![(1e-45f32, 0), (1e-30, -128), (1e30, 127), (0.05, -10), (0.02, 3), (1.0, 0), (3.0, -128)];
    for _ in 0..24 {
        let s = f32::from_bits(0x0080_0000 + (next() % 0x7E00_0000) as u32);
        params.push((s, (next() % 256) as i32 - 128));
    }
    let mut checked = 0usize;
    for (s, z) in params {
        let p = QParams::new(s, z).unwrap();
        let table = QuantThresholds::new(p);
        let mut check = |x: f32| {
            assert_eq!(table.quantize(x), p.quantize(x), "s {s:e} z {z} x {x:e} ({:08x})", x.to_bits());
            checked += 1;
        };
        for &x in &specials {
            check(x);
        }
        for &t in table.t.iter().filter(|t| !t.is_nan()) {
            let k = order_key(t);
            for d in [-2, -1, 0, 1, 2] {
                check(from_order_key(k.saturating_add(d)));
            }
        }
        for _ in 0..4000 {
            check(f32::from_bits(next() as u32));
            // Near the scaled codes, where the rounding decides.
            let c = (next() % 300) as f64 - 150.0 + 0.5;
            check((c * s as f64) as f32);
        }
    }
    assert!(checked > 200_000, "{checked}");
}
