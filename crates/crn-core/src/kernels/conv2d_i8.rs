//! 2-D convolution, int8 (DESIGN.md "Numbers", contract in `docs/int8-contract.md`).
//!
//! - Layout as [`super::conv2d`]: input `[in_ch][in_h][in_w]` int8 with zero point `zx`,
//!   weight `[out_ch][in_ch][k][k]` int8 symmetric per output channel, bias `[out_ch]` i32,
//!   requantization pair per output channel, output `[out_ch][out_h][out_w]` int8 with zero
//!   point `zy`.
//! - `acc[oc] = bias[oc] + Σ_{ic,ky,kx} w·(x − zx)` in i32. Padding: [`Padding::Zeros`] reads
//!   `x = zx` outside the input (real 0, so a padded tap adds nothing); [`Padding::Reflect`]
//!   reads the reflected input value (PyTorch `reflect`, needs `pad < in_h, in_w`).
//! - Exactness: `|w·(x − zx)| ≤ 128·255`, so `|acc| ≤ in_ch·k²·32640 + |bias|`. The kernels
//!   return [`QuantError::AccumulatorOverflow`] unless that bound is ≤ 2^31 − 1 (with a zero bias
//!   up to in_ch·k² = [`MAX_TERMS_I32`](crate::quant::MAX_TERMS_I32) = 65793; CRN's largest is
//!   128·7·7 = 6272). Under the bound every partial sum of every order is exact, so summation
//!   order does not matter: the fast kernel may reorder and fold terms and still match the
//!   specification byte for byte.
//! - Output: `y = saturate_i8(requantize(acc, rq[oc], rule), zy)`; with [`Activation::Relu`]
//!   the result is clamped from below at `zy` ([`saturate_i8_relu`]).

use super::conv2d::Conv2d;
use super::dsp::{splat16, Dsp, Native};
use super::{Activation, Padding};
use crate::quant::{
    check_accumulator, check_len, check_zero_point, requantize, saturate_i8, saturate_i8_relu, QuantError,
    Requant, Result, RoundingRule,
};

/// An int8 convolution: the f32 geometry (its `act` is the fused ReLU) and the int8 numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dI8 {
    /// Shape, stride, padding and fused activation.
    pub geom: Conv2d,
    /// Input zero point `zx`, in [−128, 127].
    pub input_zero_point: i32,
    /// Output zero point `zy`, in [−128, 127].
    pub output_zero_point: i32,
    /// Requantization rounding.
    pub rule: RoundingRule,
}

/// Borrowed int8 parameters of one convolution layer.
#[derive(Clone, Copy, Debug)]
pub struct Conv2dI8Weights<'a> {
    /// `[out_ch][in_ch][k][k]`, symmetric (zero point 0).
    pub weight: &'a [i8],
    /// `[out_ch]`, in units of `input_scale · weight_scale[oc]`.
    pub bias: &'a [i32],
    /// `[out_ch]` requantization pairs.
    pub requant: &'a [Requant],
}

/// Largest kernel size of the fast path (larger kernels run the specification).
const MAX_K: usize = 16;

/// Output pixels per block of [`conv2d_i8_dsp`] (one segment of an output row).
const PX: usize = 4;

impl Conv2dI8 {
    /// Scratch words [`conv2d_i8_dsp`] needs: the packed columns of one block of 4 output
    /// pixels, 2 words per pixel and group of 4 terms, `8·⌈in_ch·k²/4⌉` (4.5 KiB for 64 input
    /// channels, 3×3).
    pub const fn dsp_scratch_words(&self) -> usize {
        let terms = self.geom.in_ch.saturating_mul(self.geom.k.saturating_mul(self.geom.k));
        terms.div_ceil(4).saturating_mul(2 * PX)
    }

    /// Checks geometry, lengths, zero points and the i32 accumulator bound.
    fn validate(&self, input: usize, w: &Conv2dI8Weights<'_>, out: usize) -> Result<()> {
        let p = &self.geom;
        let bad = QuantError::ShapeMismatch { expected: p.k, got: p.in_h.min(p.in_w) };
        let mul = |a: usize, b: usize| a.checked_mul(b).ok_or(bad);
        // The same geometry rules as the f32 convolution.
        if !p.geometry_ok() {
            return Err(bad);
        }
        check_zero_point(self.input_zero_point)?;
        check_zero_point(self.output_zero_point)?;
        let (oh, ow) = p.out_hw();
        let terms = mul(p.in_ch, mul(p.k, p.k)?)?;
        check_len(mul(mul(p.in_ch, p.in_h)?, p.in_w)?, input)?;
        check_len(mul(p.out_ch, terms)?, w.weight.len())?;
        check_len(p.out_ch, w.bias.len())?;
        check_len(p.out_ch, w.requant.len())?;
        check_len(mul(mul(p.out_ch, oh)?, ow)?, out)?;
        check_accumulator(terms, w.bias)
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

/// Maps a padded coordinate to an input index, or `None` for a zero-padded tap.
#[inline(always)]
fn source(i: isize, n: usize, mode: Padding) -> Option<usize> {
    let n = n as isize;
    if (0..n).contains(&i) {
        return Some(i as usize);
    }
    match mode {
        Padding::Zeros => None,
        Padding::Reflect => {
            let r = if i < 0 { -i } else { 2 * (n - 1) - i };
            (0..n).contains(&r).then_some(r as usize)
        }
    }
}

/// The scalar specification: one output element at a time, terms in (ic, ky, kx) order.
pub fn conv2d_i8_spec(p: &Conv2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) -> Result<()> {
    p.validate(input.len(), w, out.len())?;
    let g = &p.geom;
    let (oh, ow) = g.out_hw();
    let (k, s, pad) = (g.k, g.stride as isize, g.pad as isize);
    let zx = p.input_zero_point;
    for oc in 0..g.out_ch {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = w.bias[oc];
                for ic in 0..g.in_ch {
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = oy as isize * s + ky as isize - pad;
                            let ix = ox as isize * s + kx as isize - pad;
                            let x = match (source(iy, g.in_h, g.mode), source(ix, g.in_w, g.mode)) {
                                (Some(y), Some(x)) => input[(ic * g.in_h + y) * g.in_w + x] as i32,
                                _ => zx,
                            };
                            let wv = w.weight[((oc * g.in_ch + ic) * k + ky) * k + kx] as i32;
                            // Exact: the validated bound keeps every partial sum in i32.
                            acc = acc.wrapping_add(wv * (x - zx));
                        }
                    }
                }
                out[(oc * oh + oy) * ow + ox] = p.finish(acc, w.requant[oc]);
            }
        }
    }
    Ok(())
}

/// Dual 16-bit multiply-accumulate, as Cortex-M4/M7 `SMLAD`: `acc + a₀·b₀ + a₁·b₁`.
#[inline(always)]
pub(crate) fn smlad(acc: i32, a: [i16; 2], b: [i16; 2]) -> i32 {
    acc.wrapping_add(a[0] as i32 * b[0] as i32 + a[1] as i32 * b[1] as i32)
}

/// 2 output channels × 2 output pixels accumulate one kernel row (k taps) of one input channel.
/// `w0`, `w1`: the two channels' weights; `xa`, `xb`: the two pixels' raw input values.
#[inline(always)]
fn mac_row(acc: &mut [[i32; 2]; 2], w0: &[i8], w1: &[i8], xa: &[i8], xb: &[i8]) {
    let pairs = w0.chunks_exact(2).zip(w1.chunks_exact(2)).zip(xa.chunks_exact(2).zip(xb.chunks_exact(2)));
    for ((w0, w1), (xa, xb)) in pairs {
        // SXTB16-style widening: two int8 lanes become two int16 lanes.
        let (w0, w1) = ([w0[0] as i16, w0[1] as i16], [w1[0] as i16, w1[1] as i16]);
        let (xa, xb) = ([xa[0] as i16, xa[1] as i16], [xb[0] as i16, xb[1] as i16]);
        acc[0][0] = smlad(acc[0][0], w0, xa);
        acc[0][1] = smlad(acc[0][1], w0, xb);
        acc[1][0] = smlad(acc[1][0], w1, xa);
        acc[1][1] = smlad(acc[1][1], w1, xb);
    }
    if w0.len() % 2 == 1 {
        let last = w0.len() - 1;
        let (w0, w1, xa, xb) = (w0[last] as i32, w1[last] as i32, xa[last] as i32, xb[last] as i32);
        acc[0][0] = acc[0][0].wrapping_add(w0 * xa);
        acc[0][1] = acc[0][1].wrapping_add(w0 * xb);
        acc[1][0] = acc[1][0].wrapping_add(w1 * xa);
        acc[1][1] = acc[1][1].wrapping_add(w1 * xb);
    }
}

/// The engine's int8 convolution, byte-identical to [`conv2d_i8_spec`] (property-tested).
///
/// Structured for a Cortex-M7 DSP path without an im2col buffer: a step computes 2 output
/// channels × 2 output pixels (four accumulators), reading each kernel row as pairs of taps
/// so one `SMLAD` does two multiply-accumulates. The input zero point is folded into the
/// start value, `bias[oc] − zx·Σ w[oc]`, so the inner loop multiplies raw int8 values
/// (`Σ w·(x − zx) = Σ w·x − zx·Σ w`; a zero-padded tap reads `x = zx` and still cancels).
/// Tiles whose receptive field lies inside the input read it directly; border tiles gather
/// each kernel row (padding written out) into a small stack row first; interior 1×1 tiles pair
/// consecutive input channels instead of taps. An odd last channel or
/// column is computed twice and stored once. Under the validated accumulator bound the
/// final sums are exact whatever the order (wrapping i32 arithmetic is exact modulo 2^32 and
/// the true value lies in i32), hence identical to the specification.
pub fn conv2d_i8(p: &Conv2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) -> Result<()> {
    p.validate(input.len(), w, out.len())?;
    let g = &p.geom;
    if g.k > MAX_K || g.out_ch == 0 || g.in_ch == 0 {
        return conv2d_i8_spec(p, input, w, out);
    }
    // Constant kernel sizes for the shapes CRN runs, so the tap loops unroll.
    match g.k {
        1 => tiles(p, 1, input, w, out),
        3 => tiles(p, 3, input, w, out),
        k => tiles(p, k, input, w, out),
    }
    Ok(())
}

/// [`conv2d_i8`] for kernel size `k` (validated; inlined so the constant propagates).
#[inline(always)]
fn tiles(p: &Conv2dI8, k: usize, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) {
    let g = &p.geom;
    let (oh, ow) = g.out_hw();
    let (s, pad) = (g.stride, g.pad as isize);
    let per_oc = g.in_ch * k * k;
    let zx = p.input_zero_point;
    let offset = |oc: usize| {
        let sum_w = w.weight[oc * per_oc..][..per_oc].iter().fold(0i32, |a, &v| a.wrapping_add(v as i32));
        w.bias[oc].wrapping_sub(zx.wrapping_mul(sum_w))
    };
    let mut row_a = [0i8; MAX_K];
    let mut row_b = [0i8; MAX_K];
    let mut oc0 = 0;
    while oc0 < g.out_ch {
        let oc1 = (oc0 + 1).min(g.out_ch - 1);
        let start = [offset(oc0), offset(oc1)];
        let (w0, w1) = (&w.weight[oc0 * per_oc..][..per_oc], &w.weight[oc1 * per_oc..][..per_oc]);
        for oy in 0..oh {
            let iy0 = (oy * s) as isize - pad;
            let rows_inside = iy0 >= 0 && iy0 as usize + k <= g.in_h;
            let mut ox0 = 0;
            while ox0 < ow {
                let ox1 = (ox0 + 1).min(ow - 1);
                let (ix0, ix1) = ((ox0 * s) as isize - pad, (ox1 * s) as isize - pad);
                let inside = rows_inside && ix0 >= 0 && ix1 as usize + k <= g.in_w;
                let mut acc = [[start[0]; 2], [start[1]; 2]];
                if k == 1 && inside {
                    // 1×1: the reduction runs over input channels only, so tap pairs are
                    // consecutive channels at the same pixel.
                    let plane = g.in_h * g.in_w;
                    let (pa, pb) =
                        (iy0 as usize * g.in_w + ix0 as usize, iy0 as usize * g.in_w + ix1 as usize);
                    let at = |ic: usize, pos: usize| input[ic * plane + pos];
                    let mut ic = 0;
                    while ic + 1 < g.in_ch {
                        let (xa, xb) = ([at(ic, pa), at(ic + 1, pa)], [at(ic, pb), at(ic + 1, pb)]);
                        mac_row(&mut acc, &w0[ic..ic + 2], &w1[ic..ic + 2], &xa, &xb);
                        ic += 2;
                    }
                    if ic < g.in_ch {
                        mac_row(&mut acc, &w0[ic..ic + 1], &w1[ic..ic + 1], &[at(ic, pa)], &[at(ic, pb)]);
                    }
                } else {
                    for ic in 0..g.in_ch {
                        let plane = &input[ic * g.in_h * g.in_w..][..g.in_h * g.in_w];
                        for ky in 0..k {
                            let wr0 = &w0[(ic * k + ky) * k..][..k];
                            let wr1 = &w1[(ic * k + ky) * k..][..k];
                            if inside {
                                let row = &plane[(iy0 as usize + ky) * g.in_w..][..g.in_w];
                                mac_row(
                                    &mut acc,
                                    wr0,
                                    wr1,
                                    &row[ix0 as usize..][..k],
                                    &row[ix1 as usize..][..k],
                                );
                            } else {
                                let y = source(iy0 + ky as isize, g.in_h, g.mode);
                                for kx in 0..k {
                                    let read = |ix: isize| match (y, source(ix + kx as isize, g.in_w, g.mode))
                                    {
                                        (Some(y), Some(x)) => plane[y * g.in_w + x],
                                        _ => zx as i8,
                                    };
                                    row_a[kx] = read(ix0);
                                    row_b[kx] = read(ix1);
                                }
                                mac_row(&mut acc, wr0, wr1, &row_a[..k], &row_b[..k]);
                            }
                        }
                    }
                }
                for (o, oc) in [oc0, oc1].into_iter().enumerate().take(if oc1 == oc0 { 1 } else { 2 }) {
                    let rq = w.requant[oc];
                    let at = (oc * oh + oy) * ow;
                    out[at + ox0] = p.finish(acc[o][0], rq);
                    if ox1 != ox0 {
                        out[at + ox1] = p.finish(acc[o][1], rq);
                    }
                }
                ox0 += 2;
            }
        }
        oc0 += 2;
    }
}

/// The int8 convolution on the DSP instructions ([`super::dsp`]): byte-identical to
/// [`conv2d_i8_spec`] (property-tested on the host with the portable twin, checked on the
/// Cortex-M7 under QEMU with the instructions).
///
/// `scratch` holds at least [`Conv2dI8::dsp_scratch_words`] words (else
/// [`QuantError::ShapeMismatch`]); its contents on return are unspecified.
///
/// Structure (CMSIS-NN's `arm_convolve_s8` class, adapted to CHW): a block is 4 consecutive
/// output pixels of one row. Its 4 columns (the `in_ch·k²` input values each pixel sees, in the
/// specification's (ic, ky, kx) order, padding written out) are gathered once and packed: each
/// group of 4 terms `x₀…x₃` of a pixel becomes 2 words of 16-bit lanes, `(x₀ − z_x, x₂ − z_x)`
/// and `(x₁ − z_x, x₃ − z_x)`, by `SXTAB16` with the offset `−z_x` in both lanes (one
/// instruction per word). Then every output channel runs over the groups: one 4-byte load of its
/// weights, `SXTB16` and `SXTB16 ROR #8` give `(w₀, w₂)` and `(w₁, w₃)`, and 8 `SMLAD` add the 16
/// products into the 4 pixels' accumulators (started at the bias). The columns are reused by
/// every output channel, the widened weights by 4 pixels. A last partial group is zero-filled
/// (weights 0, inputs `z_x`); a row's last block repeats its last pixel and stores only the
/// real ones. Under the validated accumulator bound every order of summation is exact, hence
/// the same bytes as the specification.
pub fn conv2d_i8_dsp(
    p: &Conv2dI8,
    input: &[i8],
    w: &Conv2dI8Weights<'_>,
    scratch: &mut [u32],
    out: &mut [i8],
) -> Result<()> {
    conv2d_i8_dsp_using::<Native>(p, input, w, scratch, out)
}

/// [`conv2d_i8_dsp`] on the operations `D` (e.g. [`super::dsp::Portable`] on a Cortex-M, to
/// compare the instructions against their twin).
pub fn conv2d_i8_dsp_using<D: Dsp>(
    p: &Conv2dI8,
    input: &[i8],
    w: &Conv2dI8Weights<'_>,
    scratch: &mut [u32],
    out: &mut [i8],
) -> Result<()> {
    p.validate(input.len(), w, out.len())?;
    let need = p.dsp_scratch_words();
    let got = scratch.len();
    let cols = scratch.get_mut(..need).ok_or(QuantError::ShapeMismatch { expected: need, got })?;
    let g = &p.geom;
    if g.k > MAX_K || g.out_ch == 0 || g.in_ch == 0 {
        return conv2d_i8_spec(p, input, w, out);
    }
    match g.k {
        1 => dsp_blocks::<D, 1>(p, input, w, cols, out),
        3 => dsp_blocks::<D, 3>(p, input, w, cols, out),
        _ => dsp_blocks::<D, 0>(p, input, w, cols, out),
    }
    Ok(())
}

/// Gathered raw input bytes of one block: per pixel, 4 kernel rows of `k` taps.
type Raw = [[u8; 4 * MAX_K]; PX];

/// Packs the first `groups` groups of 4 bytes of every pixel of `raw` into `cols` (8 words per
/// group: per pixel `(x₀, x₂) − z_x`, `(x₁, x₃) − z_x`).
#[inline(always)]
fn pack_groups<D: Dsp>(raw: &Raw, groups: usize, offset: u32, cols: &mut [u32]) {
    for (j, c) in cols.chunks_exact_mut(2 * PX).take(groups).enumerate() {
        for (px, pair) in c.chunks_exact_mut(2).enumerate() {
            let b = &raw[px][4 * j..4 * j + 4];
            let v = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            pair[0] = D::sxtab16(offset, v);
            pair[1] = D::sxtab16_ror8(offset, v);
        }
    }
}

/// One group of 4 terms for 4 pixels: `w` holds 4 int8 weights, `c` the 8 packed column words.
#[inline(always)]
fn mac_group<D: Dsp>(acc: &mut [i32; PX], w: u32, c: &[u32]) {
    let (w02, w13) = (D::sxtb16(w), D::sxtb16_ror8(w));
    for (a, pair) in acc.iter_mut().zip(c.chunks_exact(2)) {
        *a = D::smlad(D::smlad(*a, w02, pair[0]), w13, pair[1]);
    }
}

/// Σ over all groups for one output channel and 4 pixels, started at `start`.
#[inline(always)]
fn dot_block<D: Dsp>(start: i32, weight: &[i8], cols: &[u32]) -> [i32; PX] {
    let mut acc = [start; PX];
    let full = weight.len() / 4;
    let (Some((wf, wt)), Some((cf, ct))) =
        (weight.split_at_checked(full * 4), cols.split_at_checked(full * 2 * PX))
    else {
        return acc;
    };
    D::mac_groups_x4(&mut acc, wf, cf);
    if !wt.is_empty() {
        let mut b = [0u8; 4];
        for (d, &v) in b.iter_mut().zip(wt) {
            *d = v as u8;
        }
        if let Some(c) = ct.get(..2 * PX) {
            mac_group::<D>(&mut acc, u32::from_le_bytes(b), c);
        }
    }
    acc
}

/// [`conv2d_i8_dsp`] for kernel size `KC` (0: the runtime `k`); geometry validated.
#[inline(always)]
fn dsp_blocks<D: Dsp, const KC: usize>(
    p: &Conv2dI8,
    input: &[i8],
    w: &Conv2dI8Weights<'_>,
    cols: &mut [u32],
    out: &mut [i8],
) {
    let g = &p.geom;
    let k = if KC == 0 { g.k } else { KC };
    let (oh, ow) = g.out_hw();
    let (s, pad) = (g.stride, g.pad as isize);
    let (terms, rows, plane) = (g.in_ch * k * k, g.in_ch * k, g.in_h * g.in_w);
    let zx = p.input_zero_point;
    let offset = splat16(-zx);
    let zx_byte = zx as i8 as u8;
    // Input columns one block's pixels span in a row.
    let span = (PX - 1) * s + k;
    let mut raw: Raw = [[zx_byte; 4 * MAX_K]; PX];
    for oy in 0..oh {
        let iy0 = (oy * s) as isize - pad;
        let rows_inside = iy0 >= 0 && iy0 as usize + k <= g.in_h;
        let mut ox0 = 0;
        while ox0 < ow {
            let valid = (ow - ox0).min(PX);
            // Column offset of each pixel from the block's first (the last pixel repeats).
            let dx: [usize; PX] = core::array::from_fn(|i| i.min(valid - 1) * s);
            let ix0 = (ox0 * s) as isize - pad;
            let inside = rows_inside && ix0 >= 0 && ix0 as usize + span <= g.in_w;
            // Gather and pack the columns, 4 kernel rows (ic, ky) at a time.
            let (mut ic, mut ky) = (0, 0);
            let mut r = 0;
            let mut groups = 0;
            // Interior blocks of the two shapes CRN runs most, stride 1: each kernel row read as
            // one word (4 bytes; the 4th is not used by 3×3, so a byte beyond the receptive field
            // must exist in the row), the 4 rows of a quad combined into the group words
            // directly.
            let words_fit = s == 1 && inside && ix0 as usize + span < g.in_w;
            let read = |at: usize| match input.get(at..at + 4) {
                Some(&[a, b, c, d]) => u32::from_le_bytes([a as u8, b as u8, c as u8, d as u8]),
                _ => 0,
            };
            while KC == 3 && words_fit && rows - r >= 4 {
                let mut at = [0usize; 4];
                for a in at.iter_mut() {
                    *a = ic * plane + (iy0 as usize + ky) * g.in_w + ix0 as usize;
                    ky += 1;
                    if ky == k {
                        (ic, ky) = (ic + 1, 0);
                    }
                }
                let Some(c) = cols.get_mut(groups * 2 * PX..(groups + 3) * 2 * PX) else { break };
                for (px, &d) in dx.iter().enumerate() {
                    let [r0, r1, r2, r3] =
                        [read(at[0] + d), read(at[1] + d), read(at[2] + d), read(at[3] + d)];
                    let g0 = (r0 & 0x00ff_ffff) | (r1 << 24);
                    let g1 = ((r1 >> 8) & 0xffff) | (r2 << 16);
                    let g2 = ((r2 >> 16) & 0xff) | (r3 << 8);
                    for (j, v) in [g0, g1, g2].into_iter().enumerate() {
                        c[j * 2 * PX + 2 * px] = D::sxtab16(offset, v);
                        c[j * 2 * PX + 2 * px + 1] = D::sxtab16_ror8(offset, v);
                    }
                }
                groups += 3;
                r += 4;
            }
            // 1×1: 4 channels at the 4 (consecutive) pixels, one word per channel, transposed.
            let pos0 = (iy0.max(0) as usize) * g.in_w + ix0.max(0) as usize;
            while KC == 1 && s == 1 && inside && valid == PX && rows - r >= 4 {
                let rw = [
                    read(ic * plane + pos0),
                    read((ic + 1) * plane + pos0),
                    read((ic + 2) * plane + pos0),
                    read((ic + 3) * plane + pos0),
                ];
                let Some(c) = cols.get_mut(groups * 2 * PX..(groups + 1) * 2 * PX) else { break };
                for (px, pair) in c.chunks_exact_mut(2).enumerate() {
                    let b = |w: u32| (w >> (8 * px)) & 0xff;
                    let v = b(rw[0]) | b(rw[1]) << 8 | b(rw[2]) << 16 | b(rw[3]) << 24;
                    pair[0] = D::sxtab16(offset, v);
                    pair[1] = D::sxtab16_ror8(offset, v);
                }
                ic += 4;
                groups += 1;
                r += 4;
            }
            while r < rows {
                let quad = (rows - r).min(4);
                for q in 0..quad {
                    let taps = q * k..q * k + k;
                    if inside {
                        let at = ic * plane + (iy0 as usize + ky) * g.in_w + ix0 as usize;
                        let seg = &input[at..at + span];
                        for (px, row) in raw.iter_mut().enumerate() {
                            for (d, &v) in row[taps.clone()].iter_mut().zip(&seg[dx[px]..dx[px] + k]) {
                                *d = v as u8;
                            }
                        }
                    } else {
                        let y = source(iy0 + ky as isize, g.in_h, g.mode);
                        for (px, row) in raw.iter_mut().enumerate() {
                            for (kx, d) in row[taps.clone()].iter_mut().enumerate() {
                                let x = source(ix0 + (dx[px] + kx) as isize, g.in_w, g.mode);
                                *d = match (y, x) {
                                    (Some(y), Some(x)) => input[ic * plane + y * g.in_w + x] as u8,
                                    _ => zx_byte,
                                };
                            }
                        }
                    }
                    ky += 1;
                    if ky == k {
                        (ic, ky) = (ic + 1, 0);
                    }
                }
                let n = quad * k;
                if quad < 4 {
                    for row in raw.iter_mut() {
                        row[n..4 * k].fill(zx_byte);
                    }
                }
                let words = n.div_ceil(4);
                pack_groups::<D>(&raw, words, offset, &mut cols[groups * 2 * PX..]);
                groups += words;
                r += 4;
            }
            for oc in 0..g.out_ch {
                let acc = dot_block::<D>(w.bias[oc], &w.weight[oc * terms..][..terms], cols);
                let rq = w.requant[oc];
                let at = (oc * oh + oy) * ow + ox0;
                for (o, &a) in out[at..at + valid].iter_mut().zip(&acc) {
                    *o = p.finish(a, rq);
                }
            }
            ox0 += PX;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::quant::MAX_TERMS_I32;
    use proptest::prelude::*;
    use std::vec::Vec;

    const P30: i32 = 1 << 30;

    fn geom(
        in_ch: usize,
        in_h: usize,
        in_w: usize,
        out_ch: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Conv2d {
        Conv2d { in_ch, in_h, in_w, out_ch, k, stride, pad, mode: Padding::Zeros, act: Activation::None }
    }

    #[test]
    fn hand_worked_3x3_zero_and_reflect_padding() {
        // x − zx = [[1,2,3],[4,5,6],[7,8,9]], all weights 1, bias 0, scale 1 (M = 2^30, shift −1).
        let zx = 10;
        let input: Vec<i8> = (1..=9).map(|v| (v + zx) as i8).collect();
        let weight = [1i8; 9];
        let rq = [Requant::new(P30, -1).unwrap()];
        let w = Conv2dI8Weights { weight: &weight, bias: &[0], requant: &rq };
        for (mode, corner, centre) in [(Padding::Zeros, 12, 45), (Padding::Reflect, 33, 45)] {
            // Zeros: corner window 1+2+4+5 = 12. Reflect: rows/cols (1,0,1):
            // (5+4+5) + (2+1+2) + (5+4+5) = 33. Centre: 1+…+9 = 45.
            let p = Conv2dI8 {
                geom: Conv2d { mode, ..geom(1, 3, 3, 1, 3, 1, 1) },
                input_zero_point: zx,
                output_zero_point: -5,
                rule: RoundingRule::SingleRoundHalfUp,
            };
            let mut out = [0i8; 9];
            conv2d_i8_spec(&p, &input, &w, &mut out).unwrap();
            assert_eq!(out[0], (corner - 5) as i8);
            assert_eq!(out[4], (centre - 5) as i8);
            let mut fast = [0i8; 9];
            conv2d_i8(&p, &input, &w, &mut fast).unwrap();
            assert_eq!(fast, out);
        }
    }

    #[test]
    fn relu_clamps_at_the_output_zero_point_and_saturates() {
        // One tap: acc = bias + w·(x − zx) = 0 + (−2)·(100 − 0) = −200 → scale 1 → −200 + zy.
        let p = Conv2dI8 {
            geom: Conv2d { act: Activation::Relu, ..geom(1, 1, 1, 2, 1, 1, 0) },
            input_zero_point: 0,
            output_zero_point: 7,
            rule: RoundingRule::DoubleRounding,
        };
        let rq = [Requant::new(P30, -1).unwrap(); 2];
        let w = Conv2dI8Weights { weight: &[-2, 2], bias: &[0, 0], requant: &rq };
        let mut out = [0i8; 2];
        conv2d_i8_spec(&p, &[100], &w, &mut out).unwrap();
        assert_eq!(out, [7, 127]); // max(−193, 7) = 7; 200 + 7 saturates at 127
        conv2d_i8(&p, &[100], &w, &mut out).unwrap();
        assert_eq!(out, [7, 127]);
    }

    #[test]
    fn overflowing_geometry_is_a_typed_error() {
        let terms = MAX_TERMS_I32 + 1;
        let p = Conv2dI8 {
            geom: geom(terms, 1, 1, 1, 1, 1, 0),
            input_zero_point: 0,
            output_zero_point: 0,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let input = std::vec![0i8; terms];
        let weight = std::vec![0i8; terms];
        let rq = [Requant::ZERO];
        let w = Conv2dI8Weights { weight: &weight, bias: &[0], requant: &rq };
        let mut out = [0i8; 1];
        assert_eq!(conv2d_i8_spec(&p, &input, &w, &mut out), Err(QuantError::AccumulatorOverflow { terms }));
        assert_eq!(conv2d_i8(&p, &input, &w, &mut out), Err(QuantError::AccumulatorOverflow { terms }));
        // At the bound with extreme values everywhere the result is exact: acc = 65793·(−128)·
        // (127 − (−128)) = −2147450880, then · 2^−31 ≈ −0.99998 → −1.
        let terms = MAX_TERMS_I32;
        let p = Conv2dI8 { geom: geom(terms, 1, 1, 1, 1, 1, 0), input_zero_point: -128, ..p };
        let input = std::vec![127i8; terms];
        let weight = std::vec![-128i8; terms];
        let rq = [Requant::new(P30, 30).unwrap()]; // 2^30 · 2^−61 = 2^−31
        let w = Conv2dI8Weights { weight: &weight, bias: &[0], requant: &rq };
        conv2d_i8(&p, &input, &w, &mut out).unwrap();
        assert_eq!(out, [-1]);
    }

    #[test]
    fn bad_shapes_and_zero_points_are_errors() {
        let p = Conv2dI8 {
            geom: Conv2d { mode: Padding::Reflect, ..geom(1, 2, 2, 1, 3, 1, 2) },
            input_zero_point: 0,
            output_zero_point: 0,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let rq = [Requant::ZERO];
        let w = Conv2dI8Weights { weight: &[0; 9], bias: &[0], requant: &rq };
        let mut out = [0i8; 16];
        assert!(conv2d_i8(&p, &[0; 4], &w, &mut out).is_err()); // reflect needs pad < size
        let p = Conv2dI8 { geom: geom(1, 2, 2, 1, 3, 1, 1), input_zero_point: 200, ..p };
        assert_eq!(conv2d_i8(&p, &[0; 4], &w, &mut out[..4]), Err(QuantError::ZeroPointInvalid));
        let p = Conv2dI8 { input_zero_point: 0, ..p };
        assert!(conv2d_i8(&p, &[0; 3], &w, &mut out[..4]).is_err());
        assert!(conv2d_i8(&p, &[0; 4], &w, &mut out[..4]).is_ok());
    }

    /// xorshift64 test data; a quarter of the int8 values at the extremes.
    pub(crate) struct Rng(pub(crate) u64);

    impl Rng {
        pub(crate) fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }

        pub(crate) fn int8(&mut self) -> i8 {
            match self.next() % 8 {
                0 => i8::MIN,
                1 => i8::MAX,
                _ => (self.next() >> 13) as i8,
            }
        }
    }

    #[test]
    fn dsp_matches_spec_on_wide_layers() {
        // Interior word-read paths (3×3 and 1×1, stride 1) need rows wider than the proptest's.
        for (k, pad, stride, in_ch) in
            [(3, 1, 1, 16), (3, 0, 1, 5), (1, 0, 1, 12), (3, 1, 2, 8), (1, 0, 1, 7)]
        {
            let g = Conv2d { act: Activation::Relu, ..geom(in_ch, 9, 23, 6, k, stride, pad) };
            let p = Conv2dI8 {
                geom: g,
                input_zero_point: 127,
                output_zero_point: -4,
                rule: RoundingRule::SingleRoundHalfUp,
            };
            let mut rng = Rng(7 + k as u64);
            let input: Vec<i8> = (0..in_ch * 9 * 23).map(|_| rng.int8()).collect();
            let weight: Vec<i8> = (0..6 * in_ch * k * k).map(|_| rng.int8()).collect();
            let bias = std::vec![-777i32, 0, 5, 100_000, -100_000, 1];
            let requant = std::vec![Requant::new(P30 + 99, 8).unwrap(); 6];
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let (oh, ow) = g.out_hw();
            let mut spec = std::vec![0i8; 6 * oh * ow];
            conv2d_i8_spec(&p, &input, &w, &mut spec).unwrap();
            let mut dsp = std::vec![0i8; 6 * oh * ow];
            let mut scratch = std::vec![0u32; p.dsp_scratch_words()];
            conv2d_i8_dsp(&p, &input, &w, &mut scratch, &mut dsp).unwrap();
            assert_eq!(spec, dsp, "k={k} pad={pad} stride={stride} in_ch={in_ch}");
            assert!(spec.iter().any(|&v| v != spec[0]), "degenerate output");
            // Too little scratch is a typed error.
            let short = p.dsp_scratch_words() - 1;
            assert!(matches!(
                conv2d_i8_dsp(&p, &input, &w, &mut scratch[..short], &mut dsp),
                Err(QuantError::ShapeMismatch { .. })
            ));
        }
    }

    /// Timing of the two versions on ResNet-like 3×3 and 1×1 layers (`--release --ignored`).
    #[test]
    #[ignore]
    fn timing() {
        for k in [3usize, 1] {
            let g = Conv2d { act: Activation::Relu, ..geom(64, 32, 44, 64, k, 1, k / 2) };
            let p = Conv2dI8 {
                geom: g,
                input_zero_point: -3,
                output_zero_point: 2,
                rule: RoundingRule::SingleRoundHalfUp,
            };
            let mut rng = Rng(99);
            let input: Vec<i8> = (0..64 * 32 * 44).map(|_| rng.int8()).collect();
            let weight: Vec<i8> = (0..64 * 64 * k * k).map(|_| rng.int8()).collect();
            let bias = std::vec![1000i32; 64];
            let requant = std::vec![Requant::new(P30 + 12345, 12).unwrap(); 64];
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let macs = (64 * 64 * k * k * 32 * 44) as f64;
            let time = |name: &str, f: &dyn Fn(&mut [i8])| {
                let mut out = std::vec![0i8; 64 * 32 * 44];
                let t = std::time::Instant::now();
                for _ in 0..5 {
                    f(&mut out);
                }
                let s = t.elapsed().as_secs_f64() / 5.0;
                std::println!("k={k} {name}: {:.2} ms, {:.2} GMAC/s", s * 1e3, macs / s / 1e9);
                out
            };
            let out = time("spec", &|o| conv2d_i8_spec(&p, &input, &w, o).unwrap());
            let out2 = time("fast", &|o| conv2d_i8(&p, &input, &w, o).unwrap());
            assert_eq!(out, out2);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        #[test]
        fn fast_and_dsp_match_spec_byte_for_byte(
            (in_ch, out_ch, in_h, in_w) in (1usize..7, 1usize..6, 1usize..12, 1usize..12),
            (k, stride, pad) in (1usize..6, 1usize..4, 0usize..3),
            (reflect, relu) in (any::<bool>(), any::<bool>()),
            (zx, zy) in (prop_oneof![Just(-128i32), Just(127), -128i32..=127], -128i32..=127),
            double in any::<bool>(),
            seed in any::<u64>(),
        ) {
            let mode = if reflect { Padding::Reflect } else { Padding::Zeros };
            prop_assume!(in_h + 2 * pad >= k && in_w + 2 * pad >= k);
            prop_assume!(!reflect || (pad < in_h && pad < in_w));
            let act = if relu { Activation::Relu } else { Activation::None };
            let g = Conv2d { in_ch, in_h, in_w, out_ch, k, stride, pad, mode, act };
            let rule = if double { RoundingRule::DoubleRounding } else { RoundingRule::SingleRoundHalfUp };
            let p = Conv2dI8 { geom: g, input_zero_point: zx, output_zero_point: zy, rule };
            let mut rng = Rng(seed | 1);
            let input: Vec<i8> = (0..in_ch * in_h * in_w).map(|_| rng.int8()).collect();
            let weight: Vec<i8> = (0..out_ch * in_ch * k * k).map(|_| rng.int8()).collect();
            let bias: Vec<i32> = (0..out_ch).map(|_| (rng.next() % 2_000_001) as i32 - 1_000_000).collect();
            let requant: Vec<Requant> = (0..out_ch)
                .map(|_| {
                    let m = P30 + (rng.next() % (1u64 << 30)) as i32;
                    let shift = (rng.next() % 30) as i32 - 6; // scales from ~2^−37 up to ~2^5
                    Requant::new(m, shift).unwrap()
                })
                .collect();
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let (oh, ow) = g.out_hw();
            let mut spec = std::vec![0i8; out_ch * oh * ow];
            let mut fast = std::vec![1i8; out_ch * oh * ow];
            conv2d_i8_spec(&p, &input, &w, &mut spec).unwrap();
            conv2d_i8(&p, &input, &w, &mut fast).unwrap();
            prop_assert_eq!(&spec, &fast);
            let mut dsp = std::vec![2i8; out_ch * oh * ow];
            let mut scratch = std::vec![0xdead_beef_u32; p.dsp_scratch_words()];
            conv2d_i8_dsp(&p, &input, &w, &mut scratch, &mut dsp).unwrap();
            prop_assert_eq!(&spec, &dsp);
            conv2d_i8_dsp_using::<super::super::dsp::Portable>(&p, &input, &w, &mut scratch, &mut dsp).unwrap();
            prop_assert_eq!(&spec, &dsp);
        }
    }
}
