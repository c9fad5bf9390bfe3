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

use super::conv2d::{source, Conv2d};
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
///
/// Off 32-bit Arm (x86-64, AArch64: SIMD units with 16 or 32 vector registers) the layers
/// whose rows fit its stack buffers run the wide-tile kernel instead (`wide`: 4 output
/// channels × 8 output columns per register tile over staged rows); a 32-bit Arm build (whose
/// int8 engine convs take [`conv2d_i8_dsp`]) keeps the 2×2 tiles. Both are tested against the
/// specification on every host.
pub fn conv2d_i8(p: &Conv2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) -> Result<()> {
    p.validate(input.len(), w, out.len())?;
    let g = &p.geom;
    if g.k > MAX_K || g.out_ch == 0 || g.in_ch == 0 {
        return conv2d_i8_spec(p, input, w, out);
    }
    #[cfg(not(target_arch = "arm"))]
    if wide_fits(g, WIDE_STAGE) {
        wide_dispatch(p, WIDE_STAGE, input, w, out);
        return Ok(());
    }
    pairs_dispatch(p, input, w, out);
    Ok(())
}

/// The 2×2-tile kernel for a validated `p` (constant kernel sizes for the shapes CRN runs, so
/// the tap loops unroll).
fn pairs_dispatch(p: &Conv2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) {
    match p.geom.k {
        1 => tiles(p, 1, input, w, out),
        3 => tiles(p, 3, input, w, out),
        k => tiles(p, k, input, w, out),
    }
}

#[cfg(any(test, not(target_arch = "arm")))]
use super::dsp::{copy_bytes, wide_block, wide_block_portable, Taps, WIDE_OC, WIDE_OX};
/// Bytes of [`wide`]'s staged input rows (a block of input channels, `k` padded rows each).
#[cfg(any(test, not(target_arch = "arm")))]
pub(crate) const WIDE_STAGE: usize = 32768;
/// Widest output row of [`wide`], rounded up to whole tiles (its parked sums are
/// `WIDE_OC × WIDE_MAX_OW` i32, 16 KiB of stack).
#[cfg(any(test, not(target_arch = "arm")))]
const WIDE_MAX_OW: usize = 1024;

/// Most taps (input channels × k × k) of one output channel in [`wide`] (its packed weights
/// are `WIDE_OC × WIDE_MAX_TAPS` i16, 36 KiB of stack): a 3×3 conv over 512 channels, a 1×1
/// over 4608.
#[cfg(any(test, not(target_arch = "arm")))]
const WIDE_MAX_TAPS: usize = 4608;
/// Bytes of one staged padded input row of [`wide`]: every column the row's tiles read,
/// including the discarded columns of its last tile.
#[cfg(any(test, not(target_arch = "arm")))]
fn wide_row(g: &Conv2d) -> usize {
    let (_, ow) = g.out_hw();
    (ow.div_ceil(WIDE_OX) * WIDE_OX - 1) * g.stride + g.k
}

/// True if [`wide`] can run `g` with `stage` bytes of staged rows (one input channel's `k`
/// rows at least) and [`WIDE_MAX_OW`] parked columns.
#[cfg(any(test, not(target_arch = "arm")))]
pub(crate) fn wide_fits(g: &Conv2d, stage: usize) -> bool {
    let (_, ow) = g.out_hw();
    ow.div_ceil(WIDE_OX) * WIDE_OX <= WIDE_MAX_OW
        && g.k * wide_row(g) <= stage.min(WIDE_STAGE)
        && g.in_ch * g.k * g.k <= WIDE_MAX_TAPS
}

/// [`wide`] with the common (k, stride) pairs as constants, so the tap loops unroll and a
/// stride-1 tile reads its 8 columns as one contiguous run; the sums requantized into `out`.
#[cfg(any(test, not(target_arch = "arm")))]
fn wide_dispatch(p: &Conv2dI8, stage: usize, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) {
    let (oh, ow) = p.geom.out_hw();
    let emit = |oc: usize, oy: usize, sums: &[i32]| {
        let rq = w.requant[oc];
        let at = (oc * oh + oy) * ow;
        for (o, &a) in out[at..at + ow].iter_mut().zip(sums) {
            *o = p.finish(a, rq);
        }
    };
    wide_k(&p.geom, p.input_zero_point, stage, input, w.weight, w.bias, emit);
}

/// [`wide`] with the raw i32 sums written to `out` (the accumulator outputs of
/// [`super::conv2d_i8_acc::conv2d_i8_acc`], §15); `g` validated, `g.act` unused.
#[cfg(any(test, not(target_arch = "arm")))]
pub(crate) fn wide_acc(
    g: &Conv2d,
    zx: i32,
    stage: usize,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    out: &mut [i32],
) {
    let (oh, ow) = g.out_hw();
    let emit = |oc: usize, oy: usize, sums: &[i32]| {
        let at = (oc * oh + oy) * ow;
        out[at..at + ow].copy_from_slice(&sums[..ow]);
    };
    wide_k(g, zx, stage, input, weight, bias, emit);
}

/// [`wide`] for the (k, stride) pairs CRN runs, as constants.
#[cfg(any(test, not(target_arch = "arm")))]
#[inline(always)]
fn wide_k(
    g: &Conv2d,
    zx: i32,
    stage: usize,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    emit: impl FnMut(usize, usize, &[i32]),
) {
    match (g.k, g.stride) {
        (1, 1) => wide(g, zx, 1, 1, stage, input, weight, bias, emit),
        (3, 1) => wide(g, zx, 3, 1, stage, input, weight, bias, emit),
        (3, 2) => wide(g, zx, 3, 2, stage, input, weight, bias, emit),
        (k, s) => wide(g, zx, k, s, stage, input, weight, bias, emit),
    }
}

/// The wide-tile int8 convolution for a validated geometry `g` (input zero point `zx`) that
/// [`wide_fits`] `stage` bytes; `emit(oc, oy, sums)` receives each output row's `ow` i32 sums.
///
/// Per group of [`WIDE_OC`] output channels and output row: the sums of the row start at
/// `bias[oc] − zx·Σ w[oc]` (the zero-point fold of [`conv2d_i8`]) in a parked i32 row per
/// channel; the input channels run in blocks whose `k` padded rows each fit `stage` bytes,
/// staged with the padding written out (`zx` for zero padding, the mirrored value for reflect),
/// so every tap reads the buffer without a test; each tile of [`WIDE_OX`] columns loads its
/// parked sums, adds `w·x` (raw values: `|w·x| ≤ 2^14` fits i16, the product widened once) for
/// every (ic, ky, kx) of the block, and parks them again; after the last block the row goes
/// to `emit`. A short last channel group repeats its last channel and a row's last tile
/// computes columns past the row end; those are discarded. Under the validated accumulator
/// bound the wrapping sums are exact in any order, so the bytes are the specification's.
#[cfg(any(test, not(target_arch = "arm")))]
#[inline(always)]
#[allow(clippy::too_many_arguments)] // geometry, zero point, constants, data and the sink
fn wide(
    g: &Conv2d,
    zx: i32,
    k: usize,
    s: usize,
    stage_cap: usize,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    mut emit: impl FnMut(usize, usize, &[i32]),
) {
    let (oh, ow) = g.out_hw();
    let pad = g.pad as isize;
    let plane = g.in_h * g.in_w;
    let per_oc = g.in_ch * k * k;
    let sw = wide_row(g);
    let block = (stage_cap.min(WIDE_STAGE) / (k * sw)).clamp(1, g.in_ch);
    let tiles = ow.div_ceil(WIDE_OX);
    let offset = |oc: usize| {
        let sum_w = weight[oc * per_oc..][..per_oc].iter().fold(0i32, |a, &v| a.wrapping_add(v as i32));
        bias[oc].wrapping_sub(zx.wrapping_mul(sum_w))
    };
    // Every staged byte that no row copy or reflected column writes is the input zero point:
    // zero padding, rows outside the input and the columns only the discarded outputs of a
    // row's last tile read.
    let mut stage = [zx as i8; WIDE_STAGE];
    let mut packed = [Taps::default(); WIDE_MAX_TAPS];
    let mut park = [[0i32; WIDE_MAX_OW]; WIDE_OC];
    let mut oc0 = 0;
    while oc0 < g.out_ch {
        let real = WIDE_OC.min(g.out_ch - oc0);
        let ocs: [usize; WIDE_OC] = core::array::from_fn(|t| oc0 + t.min(real - 1));
        let ws: [&[i8]; WIDE_OC] = ocs.map(|oc| &weight[oc * per_oc..][..per_oc]);
        // The group's weights tap-major: one 4-lane load per tap.
        for (t, q) in packed[..per_oc].iter_mut().enumerate() {
            *q = Taps(ws.map(|r| r[t] as i16));
        }
        let start = ocs.map(offset);
        for oy in 0..oh {
            for (row, &v) in park.iter_mut().zip(&start) {
                row[..tiles * WIDE_OX].fill(v);
            }
            let mut ic0 = 0;
            while ic0 < g.in_ch {
                let n = block.min(g.in_ch - ic0);
                for b in 0..n {
                    let src = &input[(ic0 + b) * plane..][..plane];
                    for ky in 0..k {
                        let dst = &mut stage[(b * k + ky) * sw..][..sw];
                        match source((oy * s + ky) as isize - pad, g.in_h, g.mode) {
                            None => dst.fill(zx as i8),
                            Some(iy) => {
                                let row = &src[iy * g.in_w..][..g.in_w];
                                // Columns [lo, hi) read the row itself (one copy). With zero
                                // padding the columns on either side keep the zero point
                                // they were filled with (no staging writes them); reflect
                                // padding writes its `pad` mirrored columns on each side
                                // (the columns beyond are read by discarded outputs only).
                                let lo = g.pad.min(sw);
                                let hi = (g.pad + g.in_w).min(sw).max(lo);
                                if hi > lo {
                                    // Then lo = pad and hi ≤ pad + in_w: both ends lie in the row.
                                    copy_bytes(&mut dst[lo..hi], &row[lo - g.pad..hi - g.pad]);
                                }
                                if g.mode == Padding::Reflect {
                                    for c in (0..lo).chain(hi..(hi + g.pad).min(sw)) {
                                        dst[c] = match source(c as isize - pad, g.in_w, g.mode) {
                                            Some(ix) => row[ix],
                                            None => zx as i8,
                                        };
                                    }
                                }
                            }
                        }
                    }
                }
                for tx in 0..tiles {
                    let c0 = tx * WIDE_OX;
                    let mut acc = [[0i32; WIDE_OX]; WIDE_OC];
                    for (a, row) in acc.iter_mut().zip(&park) {
                        a.copy_from_slice(&row[c0..c0 + WIDE_OX]);
                    }
                    // The block's n·k staged rows against its taps, packed from ic0·k·k on.
                    let taps = &packed[ic0 * k * k..(ic0 + n) * k * k];
                    let done = match s {
                        1 => wide_block::<1>(&mut acc, &stage, (sw, n * k, k, c0), taps),
                        2 => wide_block::<2>(&mut acc, &stage, (sw, n * k, k, c0), taps),
                        _ => wide_block_portable(&mut acc, &stage, sw, n * k, k, s, c0, taps),
                    };
                    debug_assert!(done, "wide block out of the staged rows");
                    for (a, row) in acc.iter().zip(park.iter_mut()) {
                        row[c0..c0 + WIDE_OX].copy_from_slice(a);
                    }
                }
                ic0 += n;
            }
            for (t, &oc) in ocs.iter().enumerate().take(real) {
                emit(oc, oy, &park[t][..ow]);
            }
        }
        oc0 += WIDE_OC;
    }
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
/// instruction per word); 3×3 stride-1 blocks read each kernel row once for the 4 pixels (8
/// bytes, the pixels' taps byte windows of it), 4 input channels at a time where the rows are
/// inside the input, zero-padded left/right edges shifted and masked (`docs/int8-m7.md`).
/// Then every output channel runs over the groups: one 4-byte load of its
/// weights, `SXTB16` and `SXTB16 ROR #8` give `(w₀, w₂)` and `(w₁, w₃)`, and 8 `SMLAD` add the 16
/// products into the 4 pixels' accumulators (started at the bias). The columns are reused by
/// every output channel, the widened weights by 4 pixels. A last partial group is zero-filled
/// (weights 0, inputs `z_x`); a row's last block repeats its last pixel and stores only the
/// real ones. The requantization form is chosen once per call for all channels (`epi_mode`).
/// Under the validated accumulator bound every order of summation is exact, hence the same
/// bytes as the specification.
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
        // The requantization form decided once for all channels (the epilogue then needs no
        // per-block branch on it).
        1 => match epi_mode(p.rule, w.requant) {
            EPI_SINGLE => dsp_requant::<D, 1, EPI_SINGLE>(p, input, w, cols, out),
            EPI_DOUBLE => dsp_requant::<D, 1, EPI_DOUBLE>(p, input, w, cols, out),
            _ => dsp_requant::<D, 1, EPI_GENERAL>(p, input, w, cols, out),
        },
        3 => match epi_mode(p.rule, w.requant) {
            EPI_SINGLE => dsp_requant::<D, 3, EPI_SINGLE>(p, input, w, cols, out),
            EPI_DOUBLE => dsp_requant::<D, 3, EPI_DOUBLE>(p, input, w, cols, out),
            _ => dsp_requant::<D, 3, EPI_GENERAL>(p, input, w, cols, out),
        },
        _ => dsp_requant::<D, 0, EPI_GENERAL>(p, input, w, cols, out),
    }
    Ok(())
}

/// The accumulators of an int8 convolution (§15, [`super::conv2d_i8_acc::conv2d_i8_acc`]'s
/// definition) on the DSP blocks of [`conv2d_i8_dsp`]: the same packed columns and dot
/// products, each block's sums written out instead of requantized. `scratch` as for
/// [`conv2d_i8_dsp`] ([`Conv2dI8::dsp_scratch_words`] of the same geometry).
pub fn conv2d_i8_acc_dsp(
    g: &Conv2d,
    input_zero_point: i32,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    scratch: &mut [u32],
    out: &mut [i32],
) -> Result<()> {
    conv2d_i8_acc_dsp_using::<Native>(g, input_zero_point, input, weight, bias, scratch, out)
}

/// [`conv2d_i8_acc_dsp`] on the operations `D` (the portable twin on the host tests).
pub fn conv2d_i8_acc_dsp_using<D: Dsp>(
    g: &Conv2d,
    input_zero_point: i32,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    scratch: &mut [u32],
    out: &mut [i32],
) -> Result<()> {
    super::conv2d_i8_acc::validate(g, input_zero_point, input.len(), weight.len(), bias, out.len())?;
    let p =
        Conv2dI8 { geom: *g, input_zero_point, output_zero_point: 0, rule: RoundingRule::SingleRoundHalfUp };
    let need = p.dsp_scratch_words();
    let got = scratch.len();
    let cols = scratch.get_mut(..need).ok_or(QuantError::ShapeMismatch { expected: need, got })?;
    if g.k > MAX_K || g.out_ch == 0 || g.in_ch == 0 {
        return super::conv2d_i8_acc::conv2d_i8_acc(g, input_zero_point, input, weight, bias, out);
    }
    let (oh, ow) = g.out_hw();
    let mut sink = Sums { out, plane: oh * ow };
    match g.k {
        1 => dsp_blocks::<D, 1>(g, input_zero_point, input, weight, bias, cols, &mut sink),
        3 => dsp_blocks::<D, 3>(g, input_zero_point, input, weight, bias, cols, &mut sink),
        _ => dsp_blocks::<D, 0>(g, input_zero_point, input, weight, bias, cols, &mut sink),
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

/// Packs one quad of 3×3 kernel rows for 4 pixels: `sg[i]` holds the row's input bytes 0–7
/// (2 words), pixel `px` sees bytes `dx[px]..dx[px] + 3` of each; the 12 terms become the 3
/// groups' column words (`c[8j + 2px]`, `c[8j + 2px + 1]`, as [`pack_groups`]). Out of line:
/// only a row's last, partial block takes it (full blocks take [`pack3_rows_full`]).
#[inline(never)]
fn pack3_rows<D: Dsp>(sg: &[(u32, u32); 4], dx: [usize; PX], offset: u32, c: &mut [u32; 6 * PX]) {
    for (px, &d) in dx.iter().enumerate() {
        pack3_pixel::<D>(sg, px, 8 * d as u32, offset, c);
    }
}

/// Packs up to `units` units of 4 input channels (12 kernel rows, 3 quads, 9 groups) of a 3×3
/// stride-1 block whose rows are inside the input: unit `u`'s row `j` starts at
/// `base + u·4·plane + offs[j]` (`offs[9] = 3·plane`), 8 bytes read as one `u64` and passed
/// through `fix` (padding). Returns the units packed (fewer if the input or `cols` ends).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn pack3_units<D: Dsp>(
    input: &[i8],
    base: usize,
    offs: &[usize; 10],
    units: usize,
    valid: usize,
    dx: [usize; PX],
    offset: u32,
    zx4: u32,
    fix: impl Fn(u64) -> u64,
    cols: &mut [u32],
) -> usize {
    let (iw, span) = (offs[1], offs[9] + 2 * offs[1] + 8);
    let mut done = 0;
    for (u, c) in cols.chunks_exact_mut(18 * PX).take(units).enumerate() {
        let at0 = base + u * (offs[9] + offs[9] / 3);
        let Some(unit) = input.get(at0..at0 + span) else { break };
        let Ok(c) = <&mut [u32; 18 * PX]>::try_from(c) else { break };
        let row = |at: usize| match unit.get(at..at + 8) {
            Some(&[b0, b1, b2, b3, b4, b5, b6, b7]) => {
                let v = fix(u64::from_le_bytes([
                    b0 as u8, b1 as u8, b2 as u8, b3 as u8, b4 as u8, b5 as u8, b6 as u8, b7 as u8,
                ]));
                (v as u32, (v >> 32) as u32)
            }
            _ => (zx4, zx4),
        };
        let quads = [
            [row(0), row(offs[1]), row(offs[2]), row(offs[3])],
            [row(offs[4]), row(offs[5]), row(offs[6]), row(offs[7])],
            [row(offs[8]), row(offs[9]), row(offs[9] + iw), row(offs[9] + 2 * iw)],
        ];
        let (c0, rest) = c.split_at_mut(6 * PX);
        let (c1, c2) = rest.split_at_mut(6 * PX);
        for (sg, cq) in quads.iter().zip([c0, c1, c2]) {
            let Ok(cq) = <&mut [u32; 6 * PX]>::try_from(cq) else { break };
            if valid == PX {
                pack3_rows_full::<D>(sg, offset, cq);
            } else {
                pack3_rows::<D>(sg, dx, offset, cq);
            }
        }
        done += 1;
    }
    done
}

/// [`pack3_rows`] for a full block (`dx = [0, 1, 2, 3]`, constant shifts).
#[inline(always)]
fn pack3_rows_full<D: Dsp>(sg: &[(u32, u32); 4], offset: u32, c: &mut [u32; 6 * PX]) {
    pack3_pixel::<D>(sg, 0, 0, offset, c);
    pack3_pixel::<D>(sg, 1, 8, offset, c);
    pack3_pixel::<D>(sg, 2, 16, offset, c);
    pack3_pixel::<D>(sg, 3, 24, offset, c);
}

/// One pixel of [`pack3_rows`]: its taps start `sh` bits (0, 8, 16 or 24) into each row.
#[inline(always)]
fn pack3_pixel<D: Dsp>(sg: &[(u32, u32); 4], px: usize, sh: u32, offset: u32, c: &mut [u32; 6 * PX]) {
    {
        let win = |(lo, hi): (u32, u32)| if sh == 0 { lo } else { (lo >> sh) | (hi << (32 - sh)) };
        let [r0, r1, r2, r3] = [win(sg[0]), win(sg[1]), win(sg[2]), win(sg[3])];
        let g0 = (r0 & 0x00ff_ffff) | (r1 << 24);
        let g1 = ((r1 >> 8) & 0xffff) | (r2 << 16);
        let g2 = ((r2 >> 16) & 0xff) | (r3 << 8);
        for (j, v) in [g0, g1, g2].into_iter().enumerate() {
            c[j * 2 * PX + 2 * px] = D::sxtab16(offset, v);
            c[j * 2 * PX + 2 * px + 1] = D::sxtab16_ror8(offset, v);
        }
    }
}

/// One output channel's requantization, zero point, saturation and fused ReLU with its
/// constants computed once (the same function as [`Conv2dI8::finish`]: `requantize`, then
/// `saturate_i8` / `saturate_i8_relu`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Epilogue {
    kind: EpiKind,
    zy: i32,
    /// Lower clamp: −128, or `zy` with the fused ReLU (`max(clamp(r + zy), clamp(zy))` is
    /// `clamp(r + zy, zy, 127)` for `zy ∈ [−128, 127]`).
    lo: i32,
}

#[derive(Clone, Copy, Debug)]
enum EpiKind {
    /// Single rounding with shift ≥ 1 (total shift `t = 31 + shift ≥ 32`):
    /// `(acc·M + 2^(t−1)) >> t = ((acc·M + 2^(t−1)) >> 32) >> (shift − 1)`, in i32 without a
    /// clamp (`|acc·M + 2^(t−1)| < 2^63`, the result `< 2^31`).
    SingleHigh { m: i32, rnd: i64, sh: u32 },
    /// Double rounding with `M > 0` (so `M ≠ i32::MIN`): `x = acc << left` (wrapping);
    /// gemmlowp's high multiply `(x·M + nudge) / 2^31` (truncating) equals
    /// `⌊(x·M + 2^30) / 2^31⌋` for both signs of `x·M`; then the rounding divide by `2^right`.
    Double { m: i32, left: u32, right: u32, mask: i32, half: i32 },
    /// Every other pair: the general function.
    General { rq: Requant, rule: RoundingRule },
}

/// [`Epilogue`] form of every channel: the general function.
pub(crate) const EPI_GENERAL: u8 = 0;
/// Every channel [`EpiKind::SingleHigh`].
pub(crate) const EPI_SINGLE: u8 = 1;
/// Every channel [`EpiKind::Double`].
pub(crate) const EPI_DOUBLE: u8 = 2;

/// The [`Epilogue`] form all of `requant` admit under `rule`.
pub(crate) fn epi_mode(rule: RoundingRule, requant: &[Requant]) -> u8 {
    match rule {
        RoundingRule::SingleRoundHalfUp if requant.iter().all(|r| r.multiplier() != 0 && r.shift() >= 1) => {
            EPI_SINGLE
        }
        RoundingRule::DoubleRounding if requant.iter().all(|r| r.multiplier() > 0) => EPI_DOUBLE,
        _ => EPI_GENERAL,
    }
}

impl Epilogue {
    /// [`Epilogue::new`] when [`epi_mode`] returned `MODE` for this channel's pair and `rule`
    /// (the form is then known without a test).
    #[inline(always)]
    pub(crate) fn with_mode<const MODE: u8>(
        rq: Requant,
        rule: RoundingRule,
        act: Activation,
        zy: i32,
    ) -> Self {
        let (m, shift) = (rq.multiplier(), rq.shift());
        let kind = match MODE {
            EPI_SINGLE => EpiKind::SingleHigh {
                m,
                rnd: if shift >= 2 { ((1i32 << ((shift - 2) & 31)) as i64) << 32 } else { 1i64 << 31 },
                sh: (shift - 1).clamp(0, 31) as u32,
            },
            EPI_DOUBLE => {
                let right = shift.clamp(0, 31) as u32;
                let mask = ((1i64 << right) - 1) as i32;
                EpiKind::Double { m, left: (-shift).clamp(0, 31) as u32, right, mask, half: mask >> 1 }
            }
            _ => return Epilogue::new(rq, rule, act, zy),
        };
        Epilogue { kind, zy, lo: Epilogue::lower(act, zy) }
    }

    #[inline(always)]
    fn lower(act: Activation, zy: i32) -> i32 {
        match act {
            Activation::None => i8::MIN as i32,
            Activation::Relu => zy,
        }
    }

    #[inline(always)]
    pub(crate) fn new(rq: Requant, rule: RoundingRule, act: Activation, zy: i32) -> Self {
        let (m, shift) = (rq.multiplier(), rq.shift());
        let kind = match rule {
            RoundingRule::SingleRoundHalfUp if m != 0 && shift >= 1 => {
                // 2^(30 + shift), built from one 32-bit shift (no 64-bit variable shift).
                let rnd = if shift >= 2 { ((1i32 << (shift - 2)) as i64) << 32 } else { 1i64 << 31 };
                EpiKind::SingleHigh { m, rnd, sh: (shift - 1) as u32 }
            }
            RoundingRule::DoubleRounding if m > 0 => {
                let right = shift.clamp(0, 31) as u32;
                let mask = ((1i64 << right) - 1) as i32;
                EpiKind::Double { m, left: (-shift).clamp(0, 31) as u32, right, mask, half: mask >> 1 }
            }
            _ => EpiKind::General { rq, rule },
        };
        Epilogue { kind, zy, lo: Epilogue::lower(act, zy) }
    }

    #[inline(always)]
    fn out(&self, r: i32) -> i8 {
        // `clamp(−128, 127)` is one `SSAT`; then the ReLU bound (a no-op at −128).
        r.saturating_add(self.zy).clamp(i8::MIN as i32, i8::MAX as i32).max(self.lo) as i8
    }

    /// `out[i] = f(acc[i])` for the first `out.len()` accumulators.
    #[inline(always)]
    pub(crate) fn store<const N: usize>(&self, acc: &[i32; N], out: &mut [i8]) {
        match self.kind {
            EpiKind::SingleHigh { m, rnd, sh } => {
                for (o, &a) in out.iter_mut().zip(acc) {
                    *o = self.out((((a as i64 * m as i64) + rnd) >> 32) as i32 >> sh);
                }
            }
            EpiKind::Double { m, left, right, mask, half } => {
                for (o, &a) in out.iter_mut().zip(acc) {
                    let x = a.wrapping_shl(left);
                    let v = ((x as i64 * m as i64 + (1 << 30)) >> 31) as i32;
                    *o = self.out((v >> right) + i32::from((v & mask) > half + i32::from(v < 0)));
                }
            }
            EpiKind::General { rq, rule } => {
                for (o, &a) in out.iter_mut().zip(acc) {
                    *o = self.out(requantize(a, rq, rule));
                }
            }
        }
    }
}

/// Where [`dsp_blocks`] puts a block's sums: for each output channel (weights `terms` long,
/// channel-major, with its bias) the [`PX`] sums of the block at output offset `at`, `valid` of
/// them inside the row.
trait BlockOut {
    #[allow(clippy::too_many_arguments)] // the block, the channels' weights and the columns
    fn block<D: Dsp>(
        &mut self,
        at: usize,
        valid: usize,
        weight: &[i8],
        bias: &[i32],
        terms: usize,
        cols: &[u32],
    );
}

// The two sinks below run the same per-channel loop shape on purpose: merging them (a
// per-channel closure, or an iterator of planes the block loop zips with the channels) measured
// 1.50–1.55 instructions per MAC for the 16-channel 3×3 bench layer on the M7 instead of 1.47,
// past the 1.5 target (`docs/int8-m7.md`).

/// Requantized with the epilogue of form `MODE` into CHW int8 planes.
struct Requantized<'o, 'w, const MODE: u8> {
    out: &'o mut [i8],
    plane: usize,
    requant: &'w [Requant],
    rule: RoundingRule,
    act: Activation,
    zero_point: i32,
}

impl<const MODE: u8> BlockOut for Requantized<'_, '_, MODE> {
    #[inline(always)]
    fn block<D: Dsp>(
        &mut self,
        at: usize,
        valid: usize,
        weight: &[i8],
        bias: &[i32],
        terms: usize,
        cols: &[u32],
    ) {
        let channels = weight.chunks_exact(terms).zip(bias.iter().zip(self.requant));
        for ((wc, (&b, &rq)), plane_out) in channels.zip(self.out.chunks_exact_mut(self.plane)) {
            let acc = dot_block::<D>(b, wc, cols);
            let epi = Epilogue::with_mode::<MODE>(rq, self.rule, self.act, self.zero_point);
            if valid == PX {
                if let Some(o) = plane_out.get_mut(at..at + PX) {
                    epi.store(&acc, o);
                }
            } else if let Some(o) = plane_out.get_mut(at..at + valid) {
                epi.store(&acc, o);
            }
        }
    }
}

/// The raw i32 sums into CHW planes (§15 accumulators).
struct Sums<'o> {
    out: &'o mut [i32],
    plane: usize,
}

impl BlockOut for Sums<'_> {
    #[inline(always)]
    fn block<D: Dsp>(
        &mut self,
        at: usize,
        valid: usize,
        weight: &[i8],
        bias: &[i32],
        terms: usize,
        cols: &[u32],
    ) {
        for ((wc, &b), plane_out) in
            weight.chunks_exact(terms).zip(bias).zip(self.out.chunks_exact_mut(self.plane))
        {
            let acc = dot_block::<D>(b, wc, cols);
            if let (Some(o), Some(a)) = (plane_out.get_mut(at..at + valid), acc.get(..valid)) {
                o.copy_from_slice(a);
            }
        }
    }
}

/// [`dsp_blocks`] with the requantizing epilogue of form `MODE` into `out` (CHW int8).
#[inline(always)]
fn dsp_requant<D: Dsp, const KC: usize, const MODE: u8>(
    p: &Conv2dI8,
    input: &[i8],
    w: &Conv2dI8Weights<'_>,
    cols: &mut [u32],
    out: &mut [i8],
) {
    let (oh, ow) = p.geom.out_hw();
    let mut sink = Requantized::<MODE> {
        out,
        plane: oh * ow,
        requant: w.requant,
        rule: p.rule,
        act: p.geom.act,
        zero_point: p.output_zero_point,
    };
    dsp_blocks::<D, KC>(&p.geom, p.input_zero_point, input, w.weight, w.bias, cols, &mut sink);
}

/// The DSP convolution's blocks for kernel size `KC` (0: the runtime `k`), geometry validated:
/// for each block of [`PX`] output pixels of a row, its packed columns, then `out` takes the
/// output channels' sums ([`BlockOut`]).
#[inline(always)]
fn dsp_blocks<D: Dsp, const KC: usize>(
    g: &Conv2d,
    zx: i32,
    input: &[i8],
    weight: &[i8],
    bias: &[i32],
    cols: &mut [u32],
    out: &mut impl BlockOut,
) {
    let k = if KC == 0 { g.k } else { KC };
    let (oh, ow) = g.out_hw();
    let (s, pad) = (g.stride, g.pad as isize);
    let (terms, rows, plane) = (g.in_ch * k * k, g.in_ch * k, g.in_h * g.in_w);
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
            let read = |at: usize| match input.get(at..at + 4) {
                Some(&[a, b, c, d]) => u32::from_le_bytes([a as u8, b as u8, c as u8, d as u8]),
                _ => 0,
            };
            // 3×3, stride 1: the 6 input bytes the 4 pixels span in one kernel row, as 2 words
            // (`seg`, padding written out; inside the input 2 word reads), each pixel's 3 taps a
            // byte window of it, the 4 rows of a quad combined into its 3 group words.
            if KC == 3 && s == 1 {
                let cols_fast = ix0 >= 0 && ix0 as usize + 8 <= g.in_w;
                let cmap: [Option<usize>; 6] =
                    core::array::from_fn(|j| source(ix0 + j as isize, g.in_w, g.mode));
                let zx4 = u32::from_le_bytes([zx_byte; 4]);
                let seg = |ic: usize, ky: usize| -> (u32, u32) {
                    let y = if rows_inside {
                        Some(iy0 as usize + ky)
                    } else {
                        source(iy0 + ky as isize, g.in_h, g.mode)
                    };
                    let Some(y) = y else { return (zx4, zx4) };
                    let base = ic * plane + y * g.in_w;
                    if cols_fast {
                        let at = base + ix0 as usize;
                        (read(at), read(at + 4))
                    } else {
                        let b = |j: usize| match cmap[j] {
                            Some(x) => input.get(base + x).map_or(zx_byte, |&v| v as u8),
                            None => zx_byte,
                        };
                        (
                            u32::from_le_bytes([b(0), b(1), b(2), b(3)]),
                            u32::from_le_bytes([b(4), b(5), zx_byte, zx_byte]),
                        )
                    }
                };
                // Inside the input, 4 input channels (12 kernel rows, 3 quads) at a time: one
                // bounds test for the unit, rows at fixed offsets from its start.
                // Offsets of the 12 kernel rows of 4 channels from the unit's start.
                let (iw, pl) = (g.in_w, plane);
                let offs =
                    [0, iw, 2 * iw, pl, pl + iw, pl + 2 * iw, 2 * pl, 2 * pl + iw, 2 * pl + 2 * iw, 3 * pl];
                let units = (g.in_ch - ic) / 4;
                let cols_at = groups * 2 * PX;
                let done = if rows_inside && cols_fast {
                    let base = ic * plane + iy0 as usize * iw + ix0 as usize;
                    pack3_units::<D>(
                        input,
                        base,
                        &offs,
                        units,
                        valid,
                        dx,
                        offset,
                        zx4,
                        |v| v,
                        &mut cols[cols_at..],
                    )
                } else if rows_inside && g.mode == Padding::Zeros && ix0 >= -3 {
                    // Zero padding at the left or right edge: read 8 bytes from the first column
                    // inside, shift the left padding in and mask the columns past the row.
                    let d = (-ix0).max(0) as u32;
                    let inside = (g.in_w as isize - ix0).clamp(0, 8) as u32;
                    let ones = |n: u32| if n >= 8 { u64::MAX } else { (1u64 << (8 * n)) - 1 };
                    let keep = ones(inside) & !ones(d);
                    let zx8 = (zx4 as u64) * 0x1_0000_0001;
                    let base = ic * plane + iy0 as usize * iw + ix0.max(0) as usize;
                    let fix = |v: u64| ((v << (8 * d)) & keep) | (zx8 & !keep);
                    pack3_units::<D>(
                        input,
                        base,
                        &offs,
                        units,
                        valid,
                        dx,
                        offset,
                        zx4,
                        fix,
                        &mut cols[cols_at..],
                    )
                } else {
                    0
                };
                ic += 4 * done;
                groups += 9 * done;
                r += 12 * done;
                // Inside the input: one running index, one 8-byte read per kernel row.
                let mut at = ic * plane + (iy0.max(0) as usize + ky) * g.in_w + ix0.max(0) as usize;
                while rows_inside && cols_fast && rows - r >= 4 {
                    let Some(c) = cols.get_mut(groups * 2 * PX..(groups + 3) * 2 * PX) else { break };
                    let Ok(c) = <&mut [u32; 6 * PX]>::try_from(c) else { break };
                    let mut sg = [(zx4, zx4); 4];
                    for v in sg.iter_mut() {
                        if let Some(&[b0, b1, b2, b3, b4, b5, b6, b7]) = input.get(at..at + 8) {
                            let word = |a: i8, b: i8, c: i8, d: i8| {
                                u32::from_le_bytes([a as u8, b as u8, c as u8, d as u8])
                            };
                            *v = (word(b0, b1, b2, b3), word(b4, b5, b6, b7));
                        }
                        ky += 1;
                        at += g.in_w;
                        if ky == 3 {
                            (ic, ky) = (ic + 1, 0);
                            at = at + plane - 3 * g.in_w;
                        }
                    }
                    if valid == PX {
                        pack3_rows_full::<D>(&sg, offset, c);
                    } else {
                        pack3_rows::<D>(&sg, dx, offset, c);
                    }
                    groups += 3;
                    r += 4;
                }
                while rows - r >= 4 {
                    let Some(c) = cols.get_mut(groups * 2 * PX..(groups + 3) * 2 * PX) else { break };
                    let Ok(c) = <&mut [u32; 6 * PX]>::try_from(c) else { break };
                    let mut sg = [(0u32, 0u32); 4];
                    for v in sg.iter_mut() {
                        *v = seg(ic, ky);
                        ky += 1;
                        if ky == 3 {
                            (ic, ky) = (ic + 1, 0);
                        }
                    }
                    if valid == PX {
                        pack3_rows_full::<D>(&sg, offset, c);
                    } else {
                        pack3_rows::<D>(&sg, dx, offset, c);
                    }
                    groups += 3;
                    r += 4;
                }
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
            out.block::<D>(oy * ow + ox0, valid, weight, bias, terms, cols);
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

    pub(crate) const P30: i32 = 1 << 30;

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
    /// Times `f` (5 runs on an output of `n` bytes) and prints `what` with ms and GMAC/s; the
    /// output of the last run (timing tests compare specification and fast kernel with it).
    pub(crate) fn time_kernel(what: &str, macs: f64, n: usize, f: &dyn Fn(&mut [i8])) -> Vec<i8> {
        let mut out = std::vec![0i8; n];
        let t = std::time::Instant::now();
        for _ in 0..5 {
            f(&mut out);
        }
        let s = t.elapsed().as_secs_f64() / 5.0;
        std::println!("{what}: {:.2} ms, {:.2} GMAC/s", s * 1e3, macs / s / 1e9);
        out
    }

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

    /// A layer of geometry `g` with 6 output channels: xorshift input and weights from
    /// `seed` (a quarter at the extremes), fixed biases from −10^5 to 10^5, one requantization
    /// `(2^30 + 99, shift)` for every channel.
    fn six_channel_case(g: &Conv2d, seed: u64, shift: i32) -> (Vec<i8>, Vec<i8>, Vec<i32>, Vec<Requant>) {
        assert_eq!(g.out_ch, 6);
        let mut rng = Rng(seed);
        let input = (0..g.in_ch * g.in_h * g.in_w).map(|_| rng.int8()).collect();
        let weight = (0..6 * g.in_ch * g.k * g.k).map(|_| rng.int8()).collect();
        let bias = std::vec![-777i32, 0, 5, 100_000, -100_000, 1];
        (input, weight, bias, std::vec![Requant::new(P30 + 99, shift).unwrap(); 6])
    }

    #[test]
    fn dsp_matches_spec_on_wide_layers() {
        // Interior word-read paths (3×3 and 1×1, stride 1) need rows wider than the proptest's.
        // Also both paddings at the 3×3 edge blocks (left pad up to 3, right edges), and each
        // hoisted requantization form (uniform shift 8: single and double rounding).
        let cases = [
            (3, 1, 1, 16, Padding::Zeros, RoundingRule::SingleRoundHalfUp),
            (3, 0, 1, 5, Padding::Zeros, RoundingRule::SingleRoundHalfUp),
            (1, 0, 1, 12, Padding::Zeros, RoundingRule::SingleRoundHalfUp),
            (3, 1, 2, 8, Padding::Zeros, RoundingRule::SingleRoundHalfUp),
            (1, 0, 1, 7, Padding::Zeros, RoundingRule::SingleRoundHalfUp),
            (3, 1, 1, 9, Padding::Zeros, RoundingRule::DoubleRounding),
            (3, 2, 1, 8, Padding::Zeros, RoundingRule::SingleRoundHalfUp),
            (3, 3, 1, 4, Padding::Zeros, RoundingRule::DoubleRounding),
            (3, 1, 1, 8, Padding::Reflect, RoundingRule::SingleRoundHalfUp),
            (3, 2, 1, 12, Padding::Reflect, RoundingRule::DoubleRounding),
        ];
        for (k, pad, stride, in_ch, mode, rule) in cases {
            let g = Conv2d { act: Activation::Relu, mode, ..geom(in_ch, 9, 23, 6, k, stride, pad) };
            let p = Conv2dI8 { geom: g, input_zero_point: 127, output_zero_point: -4, rule };
            let (input, weight, bias, requant) = six_channel_case(&g, 7 + k as u64, 8);
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let (oh, ow) = g.out_hw();
            let mut spec = std::vec![0i8; 6 * oh * ow];
            conv2d_i8_spec(&p, &input, &w, &mut spec).unwrap();
            let mut dsp = std::vec![0i8; 6 * oh * ow];
            let mut scratch = std::vec![0u32; p.dsp_scratch_words()];
            conv2d_i8_dsp(&p, &input, &w, &mut scratch, &mut dsp).unwrap();
            assert_eq!(spec, dsp, "k={k} pad={pad} stride={stride} in_ch={in_ch} {mode:?} {rule:?}");
            conv2d_i8_dsp_using::<super::super::dsp::Portable>(&p, &input, &w, &mut scratch, &mut dsp)
                .unwrap();
            assert_eq!(spec, dsp, "portable: k={k} pad={pad} stride={stride} in_ch={in_ch}");
            assert!(spec.iter().any(|&v| v != spec[0]), "degenerate output");
            // Too little scratch is a typed error.
            let short = p.dsp_scratch_words() - 1;
            assert!(matches!(
                conv2d_i8_dsp(&p, &input, &w, &mut scratch[..short], &mut dsp),
                Err(QuantError::ShapeMismatch { .. })
            ));
        }
    }

    /// The wide kernel on rows of several tiles (a partial last one), both paddings, strides
    /// 1 and 2, a channel count that splits into staged blocks, extreme values; also the
    /// capacity test that sends a too-wide row to the 2×2 kernel.
    #[test]
    fn wide_tiles_match_spec_on_wide_rows() {
        for (k, pad, stride, mode) in [
            (3, 1, 1, Padding::Zeros),
            (3, 1, 2, Padding::Zeros),
            (1, 0, 1, Padding::Zeros),
            (3, 1, 1, Padding::Reflect),
            (7, 3, 2, Padding::Zeros),
            (3, 1, 3, Padding::Zeros),
        ] {
            let g = Conv2d { act: Activation::Relu, mode, ..geom(19, 7, 45, 6, k, stride, pad) };
            let p = Conv2dI8 {
                geom: g,
                input_zero_point: -128,
                output_zero_point: 3,
                rule: RoundingRule::SingleRoundHalfUp,
            };
            let (input, weight, bias, requant) = six_channel_case(&g, 31 + k as u64, 9);
            let w = Conv2dI8Weights { weight: &weight, bias: &bias, requant: &requant };
            let (oh, ow) = g.out_hw();
            let mut spec = std::vec![0i8; 6 * oh * ow];
            conv2d_i8_spec(&p, &input, &w, &mut spec).unwrap();
            assert!(spec.iter().any(|&v| v != spec[0]), "degenerate output");
            for cap in [k * wide_row(&g), 5 * k * wide_row(&g), WIDE_STAGE] {
                assert!(wide_fits(&g, cap));
                let mut fast = std::vec![0i8; spec.len()];
                wide_dispatch(&p, cap, &input, &w, &mut fast);
                assert_eq!(spec, fast, "k={k} stride={stride} {mode:?} stage {cap}");
            }
        }
        let g = geom(1, 1, WIDE_MAX_OW + 1, 1, 1, 1, 0);
        assert!(!wide_fits(&g, WIDE_STAGE));
        assert!(!wide_fits(&geom(1, 1, 64, 1, 1, 1, 0), 63));
    }

    /// Timing of the specification, the engine kernel and the accumulator kernel (§15, requantized
    /// after it) on ResNet-like 3×3 and 1×1 layers (`--release --ignored`).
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
            let n = 64 * 32 * 44;
            let out = time_kernel(&std::format!("k={k} spec"), macs, n, &|o| {
                conv2d_i8_spec(&p, &input, &w, o).unwrap()
            });
            let out2 =
                time_kernel(&std::format!("k={k} fast"), macs, n, &|o| conv2d_i8(&p, &input, &w, o).unwrap());
            assert_eq!(out, out2);
            let out2 = time_kernel(&std::format!("k={k} 2x2 tiles"), macs, n, &|o| {
                pairs_dispatch(&p, &input, &w, o)
            });
            assert_eq!(out, out2);
            let g0 = Conv2d { act: Activation::None, ..g };
            let out3 = time_kernel(&std::format!("k={k} acc rows"), macs, n, &|o| {
                let mut acc = std::vec![0i32; n];
                super::super::conv2d_i8_acc::conv2d_i8_acc(&g0, -3, &input, &weight, &bias, &mut acc)
                    .unwrap();
                for (i, (d, &a)) in o.iter_mut().zip(&acc).enumerate() {
                    *d = p.finish(a, requant[i / (32 * 44)]);
                }
            });
            assert_eq!(out, out3);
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
            // Both portable kernels whatever this host's dispatch: the 2×2 tiles, and the wide
            // tiles with one, two or all input channels per staged block.
            fast.fill(3);
            pairs_dispatch(&p, &input, &w, &mut fast);
            prop_assert_eq!(&spec, &fast);
            for cap in [k * wide_row(&g), 2 * k * wide_row(&g) + 1, WIDE_STAGE] {
                if wide_fits(&g, cap) {
                    fast.fill(4);
                    wide_dispatch(&p, cap, &input, &w, &mut fast);
                    prop_assert_eq!(&spec, &fast, "wide, stage {}", cap);
                }
            }
            let mut dsp = std::vec![2i8; out_ch * oh * ow];
            let mut scratch = std::vec![0xdead_beef_u32; p.dsp_scratch_words()];
            conv2d_i8_dsp(&p, &input, &w, &mut scratch, &mut dsp).unwrap();
            prop_assert_eq!(&spec, &dsp);
            conv2d_i8_dsp_using::<super::super::dsp::Portable>(&p, &input, &w, &mut scratch, &mut dsp).unwrap();
            prop_assert_eq!(&spec, &dsp);
            // The accumulator outputs (§15) on the DSP blocks equal the row kernel's sums, and
            // requantized they are the specification's bytes.
            let g0 = Conv2d { act: Activation::None, ..g };
            let mut rows = std::vec![0i32; out_ch * oh * ow];
            super::super::conv2d_i8_acc::conv2d_i8_acc(&g0, zx, &input, &weight, &bias, &mut rows).unwrap();
            let mut acc = std::vec![7i32; rows.len()];
            conv2d_i8_acc_dsp(&g0, zx, &input, &weight, &bias, &mut scratch, &mut acc).unwrap();
            prop_assert_eq!(&rows, &acc);
            acc.fill(-7);
            conv2d_i8_acc_dsp_using::<super::super::dsp::Portable>(&g0, zx, &input, &weight, &bias, &mut scratch, &mut acc).unwrap();
            prop_assert_eq!(&rows, &acc);
            if !relu {
                let plane = oh * ow;
                let requantized: Vec<i8> = acc
                    .iter()
                    .enumerate()
                    .map(|(i, &a)| crate::quant::saturate_i8(crate::quant::requantize(a, requant[i / plane], rule), zy))
                    .collect();
                prop_assert_eq!(&spec, &requantized);
            }
            // Too little scratch, an activation: typed errors.
            prop_assert!(conv2d_i8_acc_dsp(&g0, zx, &input, &weight, &bias, &mut [], &mut acc).is_err());
            prop_assert!(conv2d_i8_acc_dsp(&g, zx, &input, &weight, &bias, &mut scratch, &mut acc).is_err() || !relu);
        }
    }
}
