//! 2-D transposed convolution with kernel = stride = `k` and no padding, int8 (SECONDFPN
//! upsampling branches; the twin of [`super::conv_transpose2d`], `docs/int8-contract.md` §13).
//!
//! - Layout: input `[in_ch][in_h][in_w]` int8 with zero point `zx`, weight
//!   `[in_ch][out_ch][k][k]` int8 (PyTorch IOHW) symmetric per *output* channel (axis 1), bias
//!   `[out_ch]` i32, requantization pair per output channel, output `[out_ch][out_h][out_w]` int8
//!   with zero point `zy`, `out_h ≤ in_h·k`, `out_w ≤ in_w·k` (the rest is cropped).
//! - Each output element has exactly one source pixel: for output `(y·k + a, x·k + b)`,
//!   `acc = bias[o] + Σ_i w[i][o][a][b]·(x[i][y][x] − zx)` in i32 (`in_ch` terms). The kernels
//!   return [`QuantError::AccumulatorOverflow`] unless `in_ch·255·128 + max |bias| ≤ 2^31 − 1`;
//!   under that bound every order of summation is exact.
//! - Output: `y = saturate_i8(requantize(acc, rq[o], rule), zy)`; with [`Activation::Relu`] the
//!   result is clamped from below at `zy` ([`saturate_i8_relu`]).

use super::conv2d_i8::Conv2dI8Weights;
use super::conv_transpose2d::ConvTranspose2d;
use super::Activation;
use crate::quant::{
    check_accumulator, check_len, check_zero_point, requantize, saturate_i8, saturate_i8_relu, QuantError,
    Requant, Result, RoundingRule,
};

/// An int8 transposed convolution: the f32 geometry (its `act` is the fused ReLU) and the int8
/// numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose2dI8 {
    /// Shape, kernel = stride, crop and fused activation.
    pub geom: ConvTranspose2d,
    /// Input zero point `zx`, in [−128, 127].
    pub input_zero_point: i32,
    /// Output zero point `zy`, in [−128, 127].
    pub output_zero_point: i32,
    /// Requantization rounding.
    pub rule: RoundingRule,
}

/// Largest kernel size of the fast path (larger kernels run the specification).
const MAX_K: usize = 16;

/// Output columns accumulated at once by [`conv_transpose2d_i8`] (a stack row of i32).
const CHUNK: usize = 64;

impl ConvTranspose2dI8 {
    /// Checks geometry, lengths, zero points and the i32 accumulator bound.
    fn validate(&self, input: usize, w: &Conv2dI8Weights<'_>, out: usize) -> Result<()> {
        let g = &self.geom;
        let bad = QuantError::ShapeMismatch { expected: g.in_h.saturating_mul(g.k), got: g.out_h };
        let mul = |a: usize, b: usize| a.checked_mul(b).ok_or(bad);
        if g.k == 0 || g.out_h > mul(g.in_h, g.k)? || g.out_w > mul(g.in_w, g.k)? {
            return Err(bad);
        }
        check_zero_point(self.input_zero_point)?;
        check_zero_point(self.output_zero_point)?;
        check_len(mul(mul(g.in_ch, g.in_h)?, g.in_w)?, input)?;
        check_len(mul(mul(g.in_ch, g.out_ch)?, mul(g.k, g.k)?)?, w.weight.len())?;
        check_len(g.out_ch, w.bias.len())?;
        check_len(g.out_ch, w.requant.len())?;
        check_len(mul(mul(g.out_ch, g.out_h)?, g.out_w)?, out)?;
        check_accumulator(g.in_ch, w.bias)
    }

    /// Requantizes, adds the output zero point, saturates, applies the fused ReLU.
    #[inline(always)]
    fn finish(&self, acc: i32, rq: Requant) -> i8 {
        let r = requantize(acc, rq, self.rule);
        match self.geom.act {
            Activation::None => saturate_i8(r, self.output_zero_point),
            Activation::Relu => saturate_i8_relu(r, self.output_zero_point),
        }
    }
}

/// The scalar specification: one output element at a time, terms in increasing input channel.
pub fn conv_transpose2d_i8_spec(
    p: &ConvTranspose2dI8,
    input: &[i8],
    w: &Conv2dI8Weights<'_>,
    out: &mut [i8],
) -> Result<()> {
    p.validate(input.len(), w, out.len())?;
    let g = &p.geom;
    let k = g.k;
    let zx = p.input_zero_point;
    for o in 0..g.out_ch {
        for oy in 0..g.out_h {
            for ox in 0..g.out_w {
                let (y, a, x, b) = (oy / k, oy % k, ox / k, ox % k);
                let mut acc = w.bias[o];
                for i in 0..g.in_ch {
                    let xv = input[(i * g.in_h + y) * g.in_w + x] as i32;
                    let wv = w.weight[((i * g.out_ch + o) * k + a) * k + b] as i32;
                    // Exact: the validated bound keeps every partial sum in i32.
                    acc = acc.wrapping_add(wv * (xv - zx));
                }
                out[(o * g.out_h + oy) * g.out_w + ox] = p.finish(acc, w.requant[o]);
            }
        }
    }
    Ok(())
}

/// The engine's int8 transposed convolution, byte-identical to [`conv_transpose2d_i8_spec`]
/// (property-tested).
///
/// Per output channel and output row, chunks of whole kernel tiles (up to 64 output columns)
/// accumulate in a stack row of i32, with the input channel loop outside: each input channel
/// adds its (contiguous) input row segment, every pixel times the `k` taps of its kernel row.
/// The input zero point is folded into the start value `bias[o] − zx·Σ_i w[i][o][a][b]`
/// (computed once per output channel for the k² taps), so the inner loop multiplies raw int8
/// values. The kernel size is a constant for k = 1, 2, 4 so the tap loop unrolls. Wrapping i32
/// arithmetic is exact modulo 2^32 and the true sum lies in i32 by the validated bound, hence
/// the same bytes as the specification.
pub fn conv_transpose2d_i8(
    p: &ConvTranspose2dI8,
    input: &[i8],
    w: &Conv2dI8Weights<'_>,
    out: &mut [i8],
) -> Result<()> {
    p.validate(input.len(), w, out.len())?;
    match p.geom.k {
        1 => rows(p, 1, input, w, out),
        2 => rows(p, 2, input, w, out),
        4 => rows(p, 4, input, w, out),
        k if k <= MAX_K => rows(p, k, input, w, out),
        _ => return conv_transpose2d_i8_spec(p, input, w, out),
    }
    Ok(())
}

/// [`conv_transpose2d_i8`] for kernel size `k` ≤ [`MAX_K`] (validated; inlined so the constant
/// propagates).
#[inline(always)]
fn rows(p: &ConvTranspose2dI8, k: usize, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) {
    let g = &p.geom;
    let zx = p.input_zero_point;
    let (plane_in, plane_out, kk) = (g.in_h * g.in_w, g.out_h * g.out_w, k * k);
    // Input pixels per chunk: their k output columns each fill at most CHUNK slots.
    let pixels = CHUNK / k;
    let mut start = [0i32; MAX_K * MAX_K];
    let mut acc = [0i32; CHUNK];
    for o in 0..g.out_ch {
        let start = &mut start[..kk];
        start.fill(0);
        for i in 0..g.in_ch {
            let taps = &w.weight[(i * g.out_ch + o) * kk..][..kk];
            for (s, &v) in start.iter_mut().zip(taps) {
                *s = s.wrapping_add(v as i32);
            }
        }
        for s in start.iter_mut() {
            *s = w.bias[o].wrapping_sub(zx.wrapping_mul(*s));
        }
        let rq = w.requant[o];
        for oy in 0..g.out_h {
            let (y, a) = (oy / k, oy % k);
            let out_row = &mut out[o * plane_out + oy * g.out_w..][..g.out_w];
            let start_row = &start[a * k..][..k];
            let mut x0 = 0;
            // out_w ≤ in_w·k, so the pixels a chunk touches, ⌈n/k⌉ from x0, are in the row.
            while x0 * k < g.out_w {
                let n = (g.out_w - x0 * k).min(pixels * k);
                let nx = n.div_ceil(k);
                let acc = &mut acc[..nx * k];
                for tile in acc.chunks_exact_mut(k) {
                    tile.copy_from_slice(start_row);
                }
                for i in 0..g.in_ch {
                    let segment = &input[i * plane_in + y * g.in_w + x0..][..nx];
                    let w_row = &w.weight[((i * g.out_ch + o) * k + a) * k..][..k];
                    for (tile, &xv) in acc.chunks_exact_mut(k).zip(segment) {
                        let xv = xv as i32;
                        for (v, &wv) in tile.iter_mut().zip(w_row) {
                            *v = v.wrapping_add(xv * wv as i32);
                        }
                    }
                }
                for (d, &v) in out_row[x0 * k..][..n].iter_mut().zip(acc.iter()) {
                    *d = p.finish(v, rq);
                }
                x0 += nx;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::conv2d_i8::tests::{time_kernel, Rng, P30};
    use super::*;
    use crate::quant::{QParams, WeightScales, MAX_TERMS_I32};
    use proptest::prelude::*;
    use std::vec::Vec;

    fn geom(
        in_ch: usize,
        in_h: usize,
        in_w: usize,
        out_ch: usize,
        k: usize,
        out_h: usize,
        out_w: usize,
    ) -> ConvTranspose2d {
        ConvTranspose2d { in_ch, in_h, in_w, out_ch, k, out_h, out_w, act: Activation::None }
    }

    fn both(p: &ConvTranspose2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, n: usize) -> Vec<i8> {
        let mut spec = std::vec![0i8; n];
        let mut fast = std::vec![1i8; n];
        conv_transpose2d_i8_spec(p, input, w, &mut spec).unwrap();
        conv_transpose2d_i8(p, input, w, &mut fast).unwrap();
        assert_eq!(spec, fast);
        spec
    }

    #[test]
    fn hand_worked_k2() {
        // 1 → 1 channel, x − zx = [1, 2] (zx = 3), kernel [[1, 2], [3, 4]], bias 1, scale 1
        // (M = 2^30, shift −1), zy = −2. Row a = 0: 1 + [1·1, 1·2, 2·1, 2·2] = [2, 3, 3, 5];
        // row a = 1: 1 + [1·3, 1·4, 2·3, 2·4] = [4, 5, 7, 9]; then − 2.
        let p = ConvTranspose2dI8 {
            geom: geom(1, 1, 2, 1, 2, 2, 4),
            input_zero_point: 3,
            output_zero_point: -2,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let rq = [Requant::new(P30, -1).unwrap()];
        let w = Conv2dI8Weights { weight: &[1, 2, 3, 4], bias: &[1], requant: &rq };
        assert_eq!(both(&p, &[4, 5], &w, 8), [0, 1, 1, 3, 2, 3, 5, 7]);
        // Cropped to 1×3.
        let p = ConvTranspose2dI8 { geom: geom(1, 1, 2, 1, 2, 1, 3), ..p };
        assert_eq!(both(&p, &[4, 5], &w, 3), [0, 1, 1]);
    }

    #[test]
    fn hand_worked_two_channels_rules_and_relu() {
        // 2 → 2 channels, k = 1, one pixel, zx = −128: x − zx = [130, 126] for x = [2, −2].
        // o = 0: w = [1, −1] → bias −6 + 130 − 126 = −2; S = ¼ (M = 2^30, shift 1):
        //   single round(−0.5) = 0, double −1 (ties away from zero in the second rounding).
        // o = 1: w = [−1, −1] → 0 − 256 = −256 at scale 1 → −256 + 5 saturates at −128;
        //   with ReLU: max(−128, 5) = 5, and o = 0 becomes max(0 + 5, 5), max(−1 + 5, 5) = 5.
        let rq = [Requant::new(P30, 1).unwrap(), Requant::new(P30, -1).unwrap()];
        // IOHW: w[i][o] = [[1, −1], [−1, −1]].
        let w = Conv2dI8Weights { weight: &[1, -1, -1, -1], bias: &[-6, 0], requant: &rq };
        let mut p = ConvTranspose2dI8 {
            geom: geom(2, 1, 1, 2, 1, 1, 1),
            input_zero_point: -128,
            output_zero_point: 5,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        assert_eq!(both(&p, &[2, -2], &w, 2), [5, -128]);
        p.rule = RoundingRule::DoubleRounding;
        assert_eq!(both(&p, &[2, -2], &w, 2), [4, -128]);
        p.geom.act = Activation::Relu;
        assert_eq!(both(&p, &[2, -2], &w, 2), [5, 5]);
    }

    #[test]
    fn errors_are_typed() {
        let rq = [Requant::ZERO];
        let w = Conv2dI8Weights { weight: &[0; 4], bias: &[0], requant: &rq };
        let p = ConvTranspose2dI8 {
            geom: geom(1, 1, 2, 1, 2, 2, 4),
            input_zero_point: 0,
            output_zero_point: 0,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let mut out = [0i8; 8];
        let run = |p: &ConvTranspose2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]| {
            let a = conv_transpose2d_i8_spec(p, input, w, out);
            assert_eq!(a, conv_transpose2d_i8(p, input, w, out));
            a
        };
        assert!(run(&p, &[0; 2], &w, &mut out).is_ok());
        assert!(
            run(&ConvTranspose2dI8 { geom: geom(1, 1, 2, 1, 2, 3, 4), ..p }, &[0; 2], &w, &mut out).is_err()
        );
        assert!(
            run(&ConvTranspose2dI8 { geom: geom(1, 1, 2, 1, 2, 2, 5), ..p }, &[0; 2], &w, &mut out).is_err()
        );
        assert!(run(&ConvTranspose2dI8 { geom: geom(1, 1, 2, 1, 0, 0, 0), ..p }, &[0; 2], &w, &mut out[..0])
            .is_err());
        let huge = geom(1, usize::MAX, 2, 1, 2, 2, 4);
        assert!(run(&ConvTranspose2dI8 { geom: huge, ..p }, &[0; 2], &w, &mut out).is_err());
        assert_eq!(
            run(&ConvTranspose2dI8 { input_zero_point: 128, ..p }, &[0; 2], &w, &mut out),
            Err(QuantError::ZeroPointInvalid)
        );
        assert_eq!(
            run(&ConvTranspose2dI8 { output_zero_point: -129, ..p }, &[0; 2], &w, &mut out),
            Err(QuantError::ZeroPointInvalid)
        );
        assert!(run(&p, &[0; 3], &w, &mut out).is_err());
        assert!(run(&p, &[0; 2], &w, &mut out[..7]).is_err());
        assert!(run(&p, &[0; 2], &Conv2dI8Weights { weight: &[0; 3], ..w }, &mut out).is_err());
        assert!(run(&p, &[0; 2], &Conv2dI8Weights { bias: &[0, 0], ..w }, &mut out).is_err());
        assert!(run(&p, &[0; 2], &Conv2dI8Weights { requant: &[], ..w }, &mut out).is_err());
        assert_eq!(
            run(&p, &[0; 2], &Conv2dI8Weights { bias: &[i32::MAX - 32639], ..w }, &mut out),
            Err(QuantError::AccumulatorOverflow { terms: 1 })
        );
        assert!(run(&p, &[0; 2], &Conv2dI8Weights { bias: &[i32::MAX - 32640], ..w }, &mut out).is_ok());
        // in_ch beyond the zero-bias bound.
        let terms = MAX_TERMS_I32 + 1;
        let p = ConvTranspose2dI8 { geom: geom(terms, 1, 1, 1, 1, 1, 1), ..p };
        let zeros = std::vec![0i8; terms];
        let w = Conv2dI8Weights { weight: &zeros, bias: &[0], requant: &rq };
        assert_eq!(run(&p, &zeros, &w, &mut out[..1]), Err(QuantError::AccumulatorOverflow { terms }));
    }

    #[test]
    fn at_the_accumulator_bound_the_result_is_exact() {
        // 65793 channels of (−128)·(127 − (−128)): acc = −2147450880, · 2^−31 → −0.99998 → −1.
        let terms = MAX_TERMS_I32;
        let p = ConvTranspose2dI8 {
            geom: geom(terms, 1, 1, 1, 1, 1, 1),
            input_zero_point: -128,
            output_zero_point: 0,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let input = std::vec![127i8; terms];
        let weight = std::vec![-128i8; terms];
        let rq = [Requant::new(P30, 30).unwrap()];
        let w = Conv2dI8Weights { weight: &weight, bias: &[0], requant: &rq };
        assert_eq!(both(&p, &input, &w, 1), [-1]);
    }

    fn random_case(rng: &mut Rng, g: ConvTranspose2d) -> (Vec<i8>, Vec<i8>, Vec<i32>, Vec<Requant>) {
        let input: Vec<i8> = (0..g.in_ch * g.in_h * g.in_w).map(|_| rng.int8()).collect();
        let weight: Vec<i8> = (0..g.in_ch * g.out_ch * g.k * g.k).map(|_| rng.int8()).collect();
        // |Σ w·(x − zx)| ≤ 5·32640 < 2^18: biases and scales 2^−1 … 2^−17 keep most outputs
        // unsaturated, with a few shifts outside that range (left shifts, flushing to 0).
        let bias: Vec<i32> = (0..g.out_ch).map(|_| (rng.next() % 40_001) as i32 - 20_000).collect();
        let requant: Vec<Requant> = (0..g.out_ch)
            .map(|_| {
                let m = P30 + (rng.next() % (1u64 << 30)) as i32;
                let shift = if rng.next() % 8 == 0 {
                    (rng.next() % 50) as i32 - 20
                } else {
                    (rng.next() % 17) as i32
                };
                Requant::new(m, shift).unwrap()
            })
            .collect();
        (input, weight, bias, requant)
    }

    #[test]
    fn fast_equals_spec_on_wide_rows_and_large_kernels() {
        // Rows wider than one 64-column chunk (chunk borders inside a kernel tile), and kernels
        // above the proptest's range, incl. one beyond the fast path (k = 17 runs the spec).
        for (k, in_w, crop, in_ch) in
            [(2, 50, 1, 3), (4, 40, 3, 2), (3, 30, 0, 5), (5, 20, 2, 1), (7, 11, 6, 2), (17, 2, 5, 2)]
        {
            let g = ConvTranspose2d {
                act: Activation::Relu,
                ..geom(in_ch, 3, in_w, 3, k, 3 * k - 1, in_w * k - crop)
            };
            let p = ConvTranspose2dI8 {
                geom: g,
                input_zero_point: -77,
                output_zero_point: 9,
                rule: RoundingRule::DoubleRounding,
            };
            let mut rng = Rng(11 + k as u64);
            let (input, weight, bias, requant) = random_case(&mut rng, g);
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let out = both(&p, &input, &w, 3 * g.out_h * g.out_w);
            assert!(out.iter().any(|&v| v != out[0]), "degenerate output, k = {k}");
        }
    }

    #[test]
    fn spec_matches_f64_transposed_convolution_within_one_lsb() {
        // Dequantize, transposed convolution in f64, requantize with the real scale.
        let (in_ch, in_h, in_w, out_ch, k) = (6, 4, 5, 3, 2);
        let g = ConvTranspose2d { act: Activation::None, ..geom(in_ch, in_h, in_w, out_ch, k, 7, 9) };
        let (sx, sy) = (QParams::new(0.05, -9).unwrap(), QParams::new(0.4, 3).unwrap());
        let scales = [0.011f32, 0.0042, 0.027];
        let ws = WeightScales { scales: &scales };
        let mut rng = Rng(5);
        let input: Vec<i8> = (0..in_ch * in_h * in_w).map(|_| rng.int8()).collect();
        let weight: Vec<i8> =
            (0..in_ch * out_ch * k * k).map(|_| (rng.next() % 255) as i8).map(|v| v.max(-127)).collect();
        let bias_real = [0.3f32, -1.2, 0.05];
        let bias: Vec<i32> = (0..out_ch).map(|o| ws.bias(o, bias_real[o], sx)).collect();
        let requant: Vec<Requant> = (0..out_ch).map(|o| ws.requant(o, sx, sy).unwrap()).collect();
        let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
        for rule in [RoundingRule::SingleRoundHalfUp, RoundingRule::DoubleRounding] {
            for act in [Activation::None, Activation::Relu] {
                let p = ConvTranspose2dI8 {
                    geom: ConvTranspose2d { act, ..g },
                    input_zero_point: sx.zero_point,
                    output_zero_point: sy.zero_point,
                    rule,
                };
                let mut out = std::vec![0i8; out_ch * g.out_h * g.out_w];
                conv_transpose2d_i8_spec(&p, &input, &w, &mut out).unwrap();
                let (mut worst, mut inside) = (0i32, 0);
                for o in 0..out_ch {
                    let sw = scales[o] as f64;
                    for oy in 0..g.out_h {
                        for ox in 0..g.out_w {
                            let (y, a, x, b) = (oy / k, oy % k, ox / k, ox % k);
                            let mut v = bias[o] as f64 * sx.scale as f64 * sw;
                            for i in 0..in_ch {
                                let xr = sx.dequantize(input[(i * in_h + y) * in_w + x]);
                                v += xr * sw * weight[((i * out_ch + o) * k + a) * k + b] as f64;
                            }
                            if act == Activation::Relu {
                                v = v.max(0.0);
                            }
                            let want = (libm::floor(v / sy.scale as f64 + 0.5) as i32 + sy.zero_point)
                                .clamp(-128, 127);
                            let got = out[(o * g.out_h + oy) * g.out_w + ox] as i32;
                            worst = worst.max((got - want).abs());
                            inside += i32::from(want > -128 && want < 127);
                        }
                    }
                }
                assert!(worst <= 1, "{rule:?} {act:?}: off by {worst}");
                assert!(inside > 100, "degenerate: {inside} unsaturated");
                std::println!(
                    "conv_transpose2d_i8 vs f64 {rule:?} {act:?}: worst {worst} LSB, {inside} unsaturated"
                );
            }
        }
    }

    /// Timing of the two versions on a SECONDFPN-like upsampling layer (`--release --ignored`).
    #[test]
    #[ignore]
    fn timing() {
        let g = ConvTranspose2d { act: Activation::Relu, ..geom(128, 16, 22, 128, 2, 32, 44) };
        let p = ConvTranspose2dI8 {
            geom: g,
            input_zero_point: -3,
            output_zero_point: 2,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let mut rng = Rng(99);
        let (input, weight, bias, requant) = random_case(&mut rng, g);
        let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
        let (macs, n) = ((128 * 128 * 32 * 44) as f64, 128 * 32 * 44);
        let spec = time_kernel("conv_transpose2d_i8 spec", macs, n, &|o| {
            conv_transpose2d_i8_spec(&p, &input, &w, o).unwrap()
        });
        let fast = time_kernel("conv_transpose2d_i8 fast", macs, n, &|o| {
            conv_transpose2d_i8(&p, &input, &w, o).unwrap()
        });
        assert_eq!(spec, fast);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        #[test]
        fn fast_matches_spec_byte_for_byte(
            (in_ch, out_ch, in_h, in_w, k) in (1usize..6, 1usize..5, 1usize..6, 1usize..6, 1usize..5),
            (crop_h, crop_w) in (0usize..4, 0usize..4),
            relu in any::<bool>(),
            (zx, zy) in (prop_oneof![Just(-128i32), Just(127), -128i32..=127], prop_oneof![Just(-128i32), Just(127), -128i32..=127]),
            double in any::<bool>(),
            seed in any::<u64>(),
        ) {
            let act = if relu { Activation::Relu } else { Activation::None };
            let (out_h, out_w) = (in_h * k - crop_h.min(in_h * k), in_w * k - crop_w.min(in_w * k));
            let g = ConvTranspose2d { act, ..geom(in_ch, in_h, in_w, out_ch, k, out_h, out_w) };
            let rule = if double { RoundingRule::DoubleRounding } else { RoundingRule::SingleRoundHalfUp };
            let p = ConvTranspose2dI8 { geom: g, input_zero_point: zx, output_zero_point: zy, rule };
            let mut rng = Rng(seed | 1);
            let (input, weight, bias, requant) = random_case(&mut rng, g);
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let n = out_ch * out_h * out_w;
            let mut spec = std::vec![0i8; n];
            let mut fast = std::vec![1i8; n];
            conv_transpose2d_i8_spec(&p, &input, &w, &mut spec).unwrap();
            conv_transpose2d_i8(&p, &input, &w, &mut fast).unwrap();
            prop_assert_eq!(&spec, &fast);
        }
    }
}
