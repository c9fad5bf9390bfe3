//! int8 convolution to raw i32 accumulators (`docs/int8-contract.md` §15): the last layer of
//! an int8 run of layers whose consumer reads real numbers (the head's output convs, read by
//! the f32 decoder). No requantization, no output zero point, no activation:
//!
//! ```text
//! acc[oc][oy][ox] = bias[oc] + Σ_{ic,ky,kx} w[oc][ic][ky][kx] · (x[ic][iy][ix] − z_x)
//! ```
//!
//! with the padding of [`Conv2d`] (zero padding reads `z_x`, reflect padding mirrors), exactly
//! the accumulator of [`super::conv2d_i8::conv2d_i8_spec`] before its requantization (§2: the
//! i32 bound is checked first, so the order of the terms does not matter). The caller turns an
//! accumulator into a real value with the channel's scale `s_x · s_w[oc]`.

use super::conv2d::{source, Conv2d};
use super::{Activation, Padding};
use crate::quant::{check_accumulator, check_len, check_zero_point, QuantError, Result};

/// The output columns `[lo, hi)` (within `0..ow`) whose input column `ox·s + off` lies in
/// `0..n`.
fn inside(off: isize, s: isize, n: usize, ow: usize) -> (usize, usize) {
    let lo = if off >= 0 { 0 } else { ((-off + s - 1) / s) as usize };
    let last = n as isize - 1 - off;
    let hi = if last < 0 { 0 } else { (last / s + 1) as usize };
    let lo = lo.min(ow);
    (lo, hi.clamp(lo, ow))
}

/// `dst[i] += w·(src[i] − z)` for the contiguous (stride 1) columns of one tap. The product
/// fits i16 (`|w| ≤ 128`, `|src − z| ≤ 255`: at most 32 640), so it is formed in 16-bit lanes
/// and widened once, which the compiler vectorises; the sum is the same integer.
#[inline(always)]
fn axpy_i8(dst: &mut [i32], src: &[i8], w: i32, z: i32) {
    let (w, z) = (w as i16, z as i16);
    for (a, &v) in dst.iter_mut().zip(src) {
        *a = a.wrapping_add(i32::from(w.wrapping_mul((v as i16).wrapping_sub(z))));
    }
}

/// [`conv2d_i8_acc`]'s checks: geometry (the f32 rules, `act` must be `None`), zero point,
/// lengths and the i32 accumulator bound.
pub(crate) fn validate(
    g: &Conv2d,
    zx: i32,
    input: usize,
    weight: usize,
    bias: &[i32],
    out: usize,
) -> Result<()> {
    let bad = QuantError::ShapeMismatch { expected: g.k, got: g.in_h.min(g.in_w) };
    if !g.geometry_ok() || g.act != Activation::None {
        return Err(bad);
    }
    check_zero_point(zx)?;
    let mul = |a: usize, b: usize| a.checked_mul(b).ok_or(bad);
    let (oh, ow) = g.out_hw();
    let terms = mul(g.in_ch, mul(g.k, g.k)?)?;
    check_len(mul(mul(g.in_ch, g.in_h)?, g.in_w)?, input)?;
    check_len(mul(g.out_ch, terms)?, weight)?;
    check_len(g.out_ch, bias.len())?;
    check_len(mul(mul(g.out_ch, oh)?, ow)?, out)?;
    check_accumulator(terms, bias)
}

/// The accumulators of an int8 convolution (module documentation). Loop order: output
/// channel, input channel, kernel row, kernel column, output row, output column, so each tap's
/// weight is loaded once per output plane and the columns whose tap lies inside the input run
/// as one contiguous (or strided) slice; reflect padding adds the border columns separately.
pub fn conv2d_i8_acc(
    g: &Conv2d,
    input_zero_point: i32,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    out: &mut [i32],
) -> Result<()> {
    validate(g, input_zero_point, input.len(), weight.len(), bias, out.len())?;
    // Off 32-bit Arm the wide-tile kernel of `conv2d_i8` computes the same sums (its rows
    // emitted before requantization) when the layer fits its buffers.
    #[cfg(not(target_arch = "arm"))]
    {
        use super::conv2d_i8::{wide_acc, wide_fits, WIDE_STAGE};
        if g.in_ch > 0 && g.out_ch > 0 && wide_fits(g, WIDE_STAGE) {
            wide_acc(g, input_zero_point, WIDE_STAGE, input, weight, bias, out);
            return Ok(());
        }
    }
    conv2d_i8_acc_rows(g, input_zero_point, input, weight, bias, out);
    Ok(())
}

/// [`conv2d_i8_acc`]'s row form on validated arguments (module documentation): every target,
/// and off 32-bit Arm the layers the wide kernel cannot hold.
#[inline(always)]
fn conv2d_i8_acc_rows(
    g: &Conv2d,
    input_zero_point: i32,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    out: &mut [i32],
) {
    let (oh, ow) = g.out_hw();
    let (k, s, pad) = (g.k, g.stride as isize, g.pad as isize);
    let plane = oh * ow;
    for ((acc, w), &b) in out.chunks_exact_mut(plane).zip(weight.chunks_exact(g.in_ch * k * k)).zip(bias) {
        acc.fill(b);
        for (ic, w) in w.chunks_exact(k * k).enumerate() {
            let x = &input[ic * g.in_h * g.in_w..(ic + 1) * g.in_h * g.in_w];
            for (t, &wv) in w.iter().enumerate() {
                let (ky, kx) = ((t / k) as isize, (t % k) as isize);
                let wv = wv as i32;
                // Output columns whose tap lies inside the row: [lo, hi).
                let (lo, hi) = inside(kx - pad, s, g.in_w, ow);
                for oy in 0..oh {
                    let Some(iy) = source(oy as isize * s + ky - pad, g.in_h, g.mode) else { continue };
                    let row = &x[iy * g.in_w..(iy + 1) * g.in_w];
                    let dst = &mut acc[oy * ow..(oy + 1) * ow];
                    // Exact: the validated bound keeps every partial sum in i32.
                    let ix0 = (lo as isize * s + kx - pad) as usize;
                    let src = &row[ix0.min(row.len())..];
                    if s == 1 {
                        axpy_i8(&mut dst[lo..hi], src, wv, input_zero_point);
                    } else {
                        for (a, &v) in dst[lo..hi].iter_mut().zip(src.iter().step_by(s as usize)) {
                            *a = a.wrapping_add(wv * (v as i32 - input_zero_point));
                        }
                    }
                    if g.mode == Padding::Reflect {
                        // Border columns read the mirrored input (zero padding adds nothing).
                        for ox in (0..lo).chain(hi..ow) {
                            if let Some(ix) = source(ox as isize * s + kx - pad, g.in_w, g.mode) {
                                dst[ox] = dst[ox].wrapping_add(wv * (row[ix] as i32 - input_zero_point));
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::indexing_slicing, clippy::unwrap_used, clippy::arithmetic_side_effects)]
mod tests {
    use super::*;
    use crate::kernels::conv2d_i8::{conv2d_i8_spec, Conv2dI8, Conv2dI8Weights};
    use crate::kernels::Padding;
    use crate::quant::{requantize, saturate_i8, Requant, RoundingRule};
    use proptest::prelude::*;
    use std::vec::Vec;

    /// A hand-worked 1-channel 3×3 input, 2×2 kernel, stride 1, pad 1 (zero padding reads z).
    #[test]
    fn hand_worked_zero_and_reflect_padding() {
        let x: [i8; 9] = [1, 2, 3, 4, 5, 6, 7, 8, 9];
        let w: [i8; 4] = [1, -1, 2, 0];
        let g = Conv2d {
            in_ch: 1,
            in_h: 3,
            in_w: 3,
            out_ch: 1,
            k: 2,
            stride: 1,
            pad: 1,
            mode: Padding::Zeros,
            act: Activation::None,
        };
        let mut out = [0i32; 16];
        conv2d_i8_acc(&g, 1, &x, &w, &[10], &mut out).unwrap();
        // out(0,0): taps (−1,−1)=pad, (−1,0)=pad, (0,−1)=pad, (0,0)=x 1 → w[3]=0: 10.
        assert_eq!(out[0], 10);
        // out(1,1): rows 0..1, cols 0..1: 1·(1−1) − 1·(2−1) + 2·(4−1) + 0 = 5, + 10.
        assert_eq!(out[5], 15);
        // out(3,3): (2,2)=9 with w[0]: 1·8, the rest padded: 18.
        assert_eq!(out[15], 18);
        let g = Conv2d { mode: Padding::Reflect, ..g };
        conv2d_i8_acc(&g, 0, &x, &w, &[0], &mut out).unwrap();
        // out(0,0) reflects (−1,−1) → (1,1)=5, (−1,0) → (1,0)=4, (0,−1) → (0,1)=2, (0,0)=1:
        // 5 − 4 + 2·2 + 0 = 5.
        assert_eq!(out[0], 5);
    }

    #[test]
    fn rejects_bad_input() {
        let g = Conv2d {
            in_ch: 1,
            in_h: 2,
            in_w: 2,
            out_ch: 1,
            k: 1,
            stride: 1,
            pad: 0,
            mode: Padding::Zeros,
            act: Activation::None,
        };
        let mut out = [0i32; 4];
        assert!(conv2d_i8_acc(&g, 0, &[0; 3], &[1], &[0], &mut out).is_err());
        assert_eq!(conv2d_i8_acc(&g, 200, &[0; 4], &[1], &[0], &mut out), Err(QuantError::ZeroPointInvalid));
        let relu = Conv2d { act: Activation::Relu, ..g };
        assert!(conv2d_i8_acc(&relu, 0, &[0; 4], &[1], &[0], &mut out).is_err());
        assert!(matches!(
            conv2d_i8_acc(&g, 0, &[0; 4], &[1], &[i32::MAX], &mut out),
            Err(QuantError::AccumulatorOverflow { .. })
        ));
    }

    proptest! {
        /// Requantizing the accumulators gives the int8 specification's bytes (independent:
        /// the specification's own loop and rounding), and both kernel forms agree.
        #[test]
        fn requantized_accumulators_equal_the_int8_spec(
            in_ch in 1usize..4, out_ch in 1usize..4, h in 1usize..7, w in 1usize..7, k in 1usize..4,
            stride in 1usize..3, pad in 0usize..2, reflect in any::<bool>(), zx in -128i32..128,
            zy in -128i32..128, shift in -2i32..20, seed in any::<u64>(), double in any::<bool>(),
        ) {
            let mode = if reflect { Padding::Reflect } else { Padding::Zeros };
            let g = Conv2d { in_ch, in_h: h, in_w: w, out_ch, k, stride, pad, mode, act: Activation::None };
            prop_assume!(g.geometry_ok());
            let mut r = seed | 1;
            let mut next = move || { r ^= r << 13; r ^= r >> 7; r ^= r << 17; r };
            let x: Vec<i8> = (0..in_ch * h * w).map(|_| next() as i8).collect();
            let wt: Vec<i8> = (0..out_ch * in_ch * k * k).map(|_| next() as i8).collect();
            let bias: Vec<i32> = (0..out_ch).map(|_| (next() % 200_001) as i32 - 100_000).collect();
            let rq: Vec<Requant> = (0..out_ch).map(|_| Requant::new((1 << 30) | (next() as i32 & 0x3fff_ffff), shift).unwrap()).collect();
            let rule = if double { RoundingRule::DoubleRounding } else { RoundingRule::SingleRoundHalfUp };
            let (oh, ow) = g.out_hw();
            let mut acc = std::vec![0i32; out_ch * oh * ow];
            conv2d_i8_acc(&g, zx, &x, &wt, &bias, &mut acc).unwrap();
            // The row form (32-bit Arm; off it, the layers the wide kernel cannot hold) gives
            // the same integers as the kernel the host dispatches to (the wide tiles).
            let mut rows = std::vec![0i32; acc.len()];
            conv2d_i8_acc_rows(&g, zx, &x, &wt, &bias, &mut rows);
            prop_assert_eq!(&acc, &rows);
            let p = Conv2dI8 { geom: g, input_zero_point: zx, output_zero_point: zy, rule };
            let mut spec = std::vec![0i8; acc.len()];
            conv2d_i8_spec(&p, &x, &Conv2dI8Weights { weight: &wt, bias: &bias, requant: &rq }, &mut spec).unwrap();
            let plane = oh * ow;
            let mine: Vec<i8> = acc.iter().enumerate().map(|(i, &a)| saturate_i8(requantize(a, rq[i / plane], rule), zy)).collect();
            prop_assert_eq!(mine, spec);
        }
    }
}
