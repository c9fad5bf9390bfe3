//! Fully connected layer, int8 (DESIGN.md "Numbers", contract in `docs/int8-contract.md`).
//!
//! `acc[o] = bias[o] + Σ_i w[o][i]·(x[i] − zx)` in i32, weight `[out][in]` int8 symmetric per
//! output row, bias i32, one requantization pair per output;
//! `y[o] = saturate_i8(requantize(acc[o], rq[o], rule), zy)`, clamped from below at `zy` with
//! [`Activation::Relu`]. The accumulator bound is the convolution's with `terms = in`:
//! `in·32640 + max |bias| ≤ 2^31 − 1`, else [`QuantError::AccumulatorOverflow`]. Under it every
//! order of summation gives the same exact sum, so [`linear_i8`] matches [`linear_i8_spec`]
//! byte for byte (property-tested).

use super::conv2d_i8::{epi_mode, Epilogue, EPI_DOUBLE, EPI_GENERAL, EPI_SINGLE};
use super::dsp::{splat16, Dsp, Native};
use super::Activation;
use crate::quant::{
    check_accumulator, check_len, check_zero_point, requantize, saturate_i8, saturate_i8_relu, QuantError,
    Requant, Result, RoundingRule,
};

/// Numbers of an int8 linear layer (the shapes come from the slices).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinearI8 {
    /// Input zero point `zx`, in [−128, 127].
    pub input_zero_point: i32,
    /// Output zero point `zy`, in [−128, 127].
    pub output_zero_point: i32,
    /// Fused activation (ReLU = clamp at `zy`).
    pub act: Activation,
    /// Requantization rounding.
    pub rule: RoundingRule,
}

impl LinearI8 {
    fn validate(&self, x: &[i8], weight: &[i8], bias: &[i32], requant: &[Requant], y: &[i8]) -> Result<()> {
        self.validate_shape(x.len(), y.len(), weight, bias, requant)?;
        check_accumulator(x.len(), bias)
    }

    /// The zero points and the lengths of `n_in` inputs and `n_out` outputs (`bias` may be
    /// the folded start values of [`linear_i8_folded`]).
    fn validate_shape(
        &self,
        n_in: usize,
        n_out: usize,
        weight: &[i8],
        bias: &[i32],
        requant: &[Requant],
    ) -> Result<()> {
        check_zero_point(self.input_zero_point)?;
        check_zero_point(self.output_zero_point)?;
        let n = n_in.checked_mul(n_out).ok_or(QuantError::ShapeMismatch { expected: 0, got: n_in })?;
        check_len(n, weight.len())?;
        check_len(n_out, bias.len())?;
        check_len(n_out, requant.len())
    }

    #[inline(always)]
    fn finish(&self, acc: i32, rq: Requant) -> i8 {
        let r = requantize(acc, rq, self.rule);
        match self.act {
            Activation::None => saturate_i8(r, self.output_zero_point),
            Activation::Relu => saturate_i8_relu(r, self.output_zero_point),
        }
    }
}

/// The scalar specification: `y = requant(W·(x − zx) + b)`, one output at a time, in
/// increasing i.
pub fn linear_i8_spec(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    y: &mut [i8],
) -> Result<()> {
    p.validate(x, weight, bias, requant, y)?;
    let n_in = x.len();
    for (o, out) in y.iter_mut().enumerate() {
        let mut acc = bias[o];
        for i in 0..n_in {
            // Exact: the validated bound keeps every partial sum in i32.
            acc = acc.wrapping_add(weight[o * n_in + i] as i32 * (x[i] as i32 - p.input_zero_point));
        }
        *out = p.finish(acc, requant[o]);
    }
    Ok(())
}

/// The engine's int8 linear layer, byte-identical to [`linear_i8_spec`].
///
/// Two output rows per step, inputs in pairs (one `SMLAD` per row and pair), the input zero
/// point folded into the start value `bias[o] − zx·Σ_i w[o][i]`; an odd last row is computed
/// twice and stored once, an odd last input is a plain multiply-accumulate. On x86-64 each row
/// is instead one dot product, `bias[o] + Σ_i w·(x − zx)` in i32 products of 16-bit values
/// (`|w·(x − zx)| ≤ 32 640`), which the compiler turns into 16-bit multiply-adds: 2.2× faster
/// there (`tests::timing`), but more instructions on AArch64 (MFA of `tiny@int8` under QEMU:
/// 210.7 M vs 188.8 M), so AArch64 and Arm keep the pairs. Both forms are tested against the
/// specification on every host.
pub fn linear_i8(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    y: &mut [i8],
) -> Result<()> {
    p.validate(x, weight, bias, requant, y)?;
    if x.is_empty() {
        return linear_i8_spec(p, x, weight, bias, requant, y);
    }
    #[cfg(target_arch = "x86_64")]
    dot_rows(p, x, weight, bias, requant, y);
    #[cfg(target_arch = "aarch64")]
    neon_rows(p, x, weight, bias, requant, y, super::dsp::dot2_i8);
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    row_pairs(p, x, weight, bias, requant, y);
    Ok(())
}

/// [`linear_i8`] on AArch64, for validated non-empty operands: per pair of output rows one
/// [`dot2`](super::dsp::dot2_i8) `(Σ w·x, Σ w)` each (NEON, the input loaded once), then
/// `bias − zx·Σ w + Σ w·x` (wrapping, equal to the specification's sum under the validated
/// bound). `dot2` is a parameter so the tests run the same code with the portable dot product
/// on every host.
#[cfg(any(test, target_arch = "aarch64"))]
#[inline(always)]
fn neon_rows(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    y: &mut [i8],
    dot2: impl Fn(&[i8], &[i8], &[i8]) -> [(i32, i32); 2],
) {
    let zx = p.input_zero_point;
    let n_out = y.len();
    let mut o = 0;
    while o < n_out {
        // Two rows per step (an odd last row twice, stored once).
        let o1 = (o + 1).min(n_out - 1);
        let (w0, w1) = (&weight[o * x.len()..][..x.len()], &weight[o1 * x.len()..][..x.len()]);
        let sums = dot2(w0, w1, x);
        for (r, (d, sum_w)) in [o, o1].into_iter().zip(sums).take(if o1 == o { 1 } else { 2 }) {
            let acc = bias[r].wrapping_sub(zx.wrapping_mul(sum_w)).wrapping_add(d);
            y[r] = p.finish(acc, requant[r]);
        }
        o += 2;
    }
}

/// Words of the stack scratch the engine's int8 linear layers get on Arm with the `dsp`
/// feature (2 KiB: inputs up to 1024 values; a longer input runs [`linear_i8`]).
#[cfg(all(target_arch = "arm", feature = "dsp"))]
const ENGINE_DSP_SCRATCH_WORDS: usize = 512;

/// The engine's int8 linear layer: on Arm with crn-core's `dsp` feature [`linear_i8_dsp`]
/// (byte-equal to the specification, tested on the host with the portable twin and on the
/// Cortex-M7 by the kernel bench) when its packed input fits a 2 KiB stack array; elsewhere
/// [`linear_i8`].
#[inline]
pub fn linear_i8_engine(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    y: &mut [i8],
) -> Result<()> {
    #[cfg(all(target_arch = "arm", feature = "dsp"))]
    {
        let mut scratch = [0u32; ENGINE_DSP_SCRATCH_WORDS];
        if linear_i8_dsp_scratch_words(x.len()) <= scratch.len() {
            return linear_i8_dsp(p, x, weight, bias, requant, &mut scratch, y);
        }
    }
    linear_i8(p, x, weight, bias, requant, y)
}

/// [`linear_i8`] on x86-64, for validated non-empty operands: one dot product per output row.
#[cfg(any(test, target_arch = "x86_64"))]
fn dot_rows(p: &LinearI8, x: &[i8], weight: &[i8], bias: &[i32], requant: &[Requant], y: &mut [i8]) {
    let zx = p.input_zero_point as i16;
    for (((yo, row), &b), &rq) in y.iter_mut().zip(weight.chunks_exact(x.len())).zip(bias).zip(requant) {
        let dot = row
            .iter()
            .zip(x)
            .map(|(&w, &v)| i32::from(w as i16) * i32::from(v as i16 - zx))
            .fold(0i32, |a, t| a.wrapping_add(t));
        let acc = b.wrapping_add(dot);
        *yo = p.finish(acc, rq);
    }
}

/// [`linear_i8`] off x86-64 (and in the tests), for validated non-empty operands: two output
/// rows per step, inputs in `SMLAD` pairs.
#[cfg(any(test, not(any(target_arch = "x86_64", target_arch = "aarch64"))))]
fn row_pairs(p: &LinearI8, x: &[i8], weight: &[i8], bias: &[i32], requant: &[Requant], y: &mut [i8]) {
    let (n_in, n_out) = (x.len(), y.len());
    let zx = p.input_zero_point;
    let start = |o: usize, row: &[i8]| {
        let sum_w = row.iter().fold(0i32, |a, &v| a.wrapping_add(v as i32));
        bias[o].wrapping_sub(zx.wrapping_mul(sum_w))
    };
    let mut o0 = 0;
    while o0 < n_out {
        let o1 = (o0 + 1).min(n_out - 1);
        let (w0, w1) = (&weight[o0 * n_in..][..n_in], &weight[o1 * n_in..][..n_in]);
        let (mut a0, mut a1) = (start(o0, w0), start(o1, w1));
        for ((w0, w1), x) in w0.chunks_exact(2).zip(w1.chunks_exact(2)).zip(x.chunks_exact(2)) {
            let xv = [x[0] as i16, x[1] as i16];
            a0 = super::conv2d_i8::smlad(a0, [w0[0] as i16, w0[1] as i16], xv);
            a1 = super::conv2d_i8::smlad(a1, [w1[0] as i16, w1[1] as i16], xv);
        }
        if n_in % 2 == 1 {
            let last = n_in - 1;
            a0 = a0.wrapping_add(w0[last] as i32 * x[last] as i32);
            a1 = a1.wrapping_add(w1[last] as i32 * x[last] as i32);
        }
        y[o0] = p.finish(a0, requant[o0]);
        if o1 != o0 {
            y[o1] = p.finish(a1, requant[o1]);
        }
        o0 += 2;
    }
}

/// Folds the input zero point of an int8 linear layer into start values once, for a layer that
/// runs on many inputs ([`linear_i8_folded`]; MFA's per-query linears):
/// `start[o] = bias[o] − zx·Σ_i w[o][i]` in wrapping i32 (the value [`linear_i8`]'s rows start
/// from). Validates the layer as [`linear_i8`] does for `n_in` inputs and `start.len()`
/// outputs, the accumulator bound included; nothing is written on an error.
pub fn fold_start(
    p: &LinearI8,
    n_in: usize,
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    start: &mut [i32],
) -> Result<()> {
    p.validate_shape(n_in, start.len(), weight, bias, requant)?;
    check_accumulator(n_in, bias)?;
    let zx = p.input_zero_point;
    for (o, s) in start.iter_mut().enumerate() {
        let row = &weight[o * n_in..][..n_in];
        let sum_w = row.iter().fold(0i32, |a, &v| a.wrapping_add(v as i32));
        *s = bias[o].wrapping_sub(zx.wrapping_mul(sum_w));
    }
    Ok(())
}

/// The int8 linear layer from folded start values ([`fold_start`]):
/// `y[o] = requant(start[o] + Σ_i w[o][i]·x[i])`, four rows per step on
/// [`dot4_i8`](super::dsp::dot4_i8) (NEON on AArch64; a last partial group repeats its last
/// row and stores each row once). With `start` from [`fold_start`] of the same layer this is
/// byte-identical to [`linear_i8_spec`] (the validated bound keeps every sum exact; tested).
/// Checks the zero points and every length ([`QuantError::ShapeMismatch`]); any other start
/// values give the wrapping sums' requantization, never a panic.
pub fn linear_i8_folded(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    start: &[i32],
    requant: &[Requant],
    y: &mut [i8],
) -> Result<()> {
    let (n_in, n_out) = (x.len(), y.len());
    p.validate_shape(n_in, n_out, weight, start, requant)?;
    // The requantization form decided once for all rows.
    match epi_mode(p.rule, requant) {
        EPI_SINGLE => folded_rows::<EPI_SINGLE>(p, x, weight, start, requant, y),
        EPI_DOUBLE => folded_rows::<EPI_DOUBLE>(p, x, weight, start, requant, y),
        _ => folded_rows::<EPI_GENERAL>(p, x, weight, start, requant, y),
    }
    Ok(())
}

/// The rows of [`linear_i8_folded`] (validated lengths) with the requantization form `MODE` of
/// [`epi_mode`]: whole groups of 4 rows, then the 1–3 left (the last one repeated to fill the
/// group, each stored once).
#[inline(always)]
fn folded_rows<const MODE: u8>(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    start: &[i32],
    requant: &[Requant],
    y: &mut [i8],
) {
    let (n_in, n_out) = (x.len(), y.len());
    let store = |acc: i32, rq: Requant, out: &mut i8| {
        Epilogue::with_mode::<MODE>(rq, p.rule, p.act, p.output_zero_point)
            .store(&[acc], core::slice::from_mut(out));
    };
    if n_in == 0 {
        for ((out, &s), &rq) in y.iter_mut().zip(start).zip(requant) {
            store(s, rq, out);
        }
        return;
    }
    let groups = weight.chunks_exact(4 * n_in).zip(start.chunks_exact(4)).zip(requant.chunks_exact(4));
    for (((w, s), rq), out) in groups.zip(y.chunks_exact_mut(4)) {
        let (w01, w23) = w.split_at(2 * n_in);
        let (w0, w1) = w01.split_at(n_in);
        let (w2, w3) = w23.split_at(n_in);
        let dots = super::dsp::dot4_i8([w0, w1, w2, w3], x);
        for (((o, &d), &s), &r) in out.iter_mut().zip(&dots).zip(s).zip(rq) {
            store(s.wrapping_add(d), r, o);
        }
    }
    let first = n_out / 4 * 4;
    if first < n_out {
        let row =
            |o: usize| weight.get(o.min(n_out - 1) * n_in..).map_or(&[][..], |r| &r[..n_in.min(r.len())]);
        let dots = super::dsp::dot4_i8([row(first), row(first + 1), row(first + 2), row(first + 3)], x);
        for (k, &d) in dots.iter().enumerate().take(n_out - first) {
            let o = first + k;
            store(start[o].wrapping_add(d), requant[o], &mut y[o]);
        }
    }
}

/// Scratch words [`linear_i8_dsp`] needs for `n_in` inputs: the packed input vector, 2 words
/// per group of 4 inputs, `2·⌈n_in/4⌉`.
pub const fn linear_i8_dsp_scratch_words(n_in: usize) -> usize {
    n_in.div_ceil(4).saturating_mul(2)
}

/// The int8 linear layer on the DSP instructions ([`super::dsp`]), byte-identical to
/// [`linear_i8_spec`] (property-tested on the host with the portable twin, checked on the
/// Cortex-M7 under QEMU with the instructions).
///
/// `scratch` holds at least [`linear_i8_dsp_scratch_words`]`(x.len())` words (else
/// [`QuantError::ShapeMismatch`]); its contents on return are unspecified.
///
/// The input is packed once: each group of 4 inputs becomes the 16-bit lane pairs
/// `(x₀ − z_x, x₂ − z_x)`, `(x₁ − z_x, x₃ − z_x)` (`SXTAB16` with the offset `−z_x`). Then 2
/// output rows at a time run over the groups ([`Dsp::mac_rows_x2`]): per row one 4-byte load of
/// its weights, `SXTB16` / `SXTB16 ROR #8`, and 2 `SMLAD`, the accumulators started at the bias.
/// A last partial group is zero-filled; an odd last row is computed twice and stored once. The
/// requantization form is chosen once per call for all rows.
pub fn linear_i8_dsp(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    scratch: &mut [u32],
    y: &mut [i8],
) -> Result<()> {
    linear_i8_dsp_using::<Native>(p, x, weight, bias, requant, scratch, y)
}

/// Reads 4 int8 weights as one word (zero-filled past the end of `w`).
#[inline(always)]
fn word4(w: &[i8]) -> u32 {
    match w {
        [a, b, c, d, ..] => u32::from_le_bytes([*a as u8, *b as u8, *c as u8, *d as u8]),
        _ => {
            let mut b = [0u8; 4];
            for (d, &v) in b.iter_mut().zip(w) {
                *d = v as u8;
            }
            u32::from_le_bytes(b)
        }
    }
}

/// [`linear_i8_dsp`] on the operations `D` (e.g. [`super::dsp::Portable`] on a Cortex-M).
pub fn linear_i8_dsp_using<D: Dsp>(
    p: &LinearI8,
    x: &[i8],
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    scratch: &mut [u32],
    y: &mut [i8],
) -> Result<()> {
    p.validate(x, weight, bias, requant, y)?;
    let (n_in, n_out) = (x.len(), y.len());
    let need = linear_i8_dsp_scratch_words(n_in);
    let got = scratch.len();
    let cols = scratch.get_mut(..need).ok_or(QuantError::ShapeMismatch { expected: need, got })?;
    if n_in == 0 || n_out == 0 {
        return linear_i8_spec(p, x, weight, bias, requant, y);
    }
    pack_input::<D>(x, p.input_zero_point, cols);
    // The requantization form decided once for all rows.
    match epi_mode(p.rule, requant) {
        EPI_SINGLE => dsp_rows::<D, EPI_SINGLE>(p, weight, bias, requant, cols, y),
        EPI_DOUBLE => dsp_rows::<D, EPI_DOUBLE>(p, weight, bias, requant, cols, y),
        _ => dsp_rows::<D, EPI_GENERAL>(p, weight, bias, requant, cols, y),
    }
    Ok(())
}

/// The row blocks of [`linear_i8_dsp_using`] (validated, `n_in ≥ 1`, `cols` packed), with the
/// requantization form `MODE` of [`epi_mode`].
#[inline(always)]
fn dsp_rows<D: Dsp, const MODE: u8>(
    p: &LinearI8,
    weight: &[i8],
    bias: &[i32],
    requant: &[Requant],
    cols: &[u32],
    y: &mut [i8],
) {
    let (n_in, n_out) = (weight.len() / y.len(), y.len());
    let full = n_in / 4 * 4;
    // Whole pairs of rows, then a last single row (computed twice, stored once).
    let pairs = weight.chunks_exact(2 * n_in).zip(bias.chunks_exact(2)).zip(requant.chunks_exact(2));
    for (((w, b), rq), out) in pairs.zip(y.chunks_exact_mut(2)) {
        let (w0, w1) = w.split_at(n_in);
        let acc = rows_x2::<D>([b[0], b[1]], w0, w1, full, cols);
        for ((o, &a), &r) in out.iter_mut().zip(&acc).zip(rq) {
            Epilogue::with_mode::<MODE>(r, p.rule, p.act, p.output_zero_point)
                .store(&[a], core::slice::from_mut(o));
        }
    }
    if n_out % 2 == 1 {
        let o = n_out - 1;
        let w0 = &weight[o * n_in..][..n_in];
        let acc = rows_x2::<D>([bias[o], bias[o]], w0, w0, full, cols);
        Epilogue::with_mode::<MODE>(requant[o], p.rule, p.act, p.output_zero_point)
            .store(&[acc[0]], &mut y[o..o + 1]);
    }
}

/// The raw accumulators of an int8 linear layer on the DSP rows of [`linear_i8_dsp`]:
/// `acc[o] = start[o] + Σ_i w[o][i]·(x[i] − zx)` (wrapping i32; exact when the caller has
/// checked the accumulator bound of `start` and `n_in`, as [`LinearI8`]'s validation does for a
/// bias). For layers whose outputs are not int8 codes (MFA's sampling offsets, §18, and the
/// logits it adds positional tables to). `scratch`: [`linear_i8_dsp_scratch_words`]`(n_in)`.
pub fn linear_i8_acc_dsp_using<D: Dsp>(
    x: &[i8],
    zx: i32,
    weight: &[i8],
    start: &[i32],
    scratch: &mut [u32],
    acc: &mut [i32],
) -> Result<()> {
    check_zero_point(zx)?;
    let (n_in, n_out) = (x.len(), acc.len());
    check_len(n_out, start.len())?;
    check_len(
        n_in.checked_mul(n_out).ok_or(QuantError::ShapeMismatch { expected: n_out, got: n_in })?,
        weight.len(),
    )?;
    let need = linear_i8_dsp_scratch_words(n_in);
    let got = scratch.len();
    let cols = scratch.get_mut(..need).ok_or(QuantError::ShapeMismatch { expected: need, got })?;
    if n_in == 0 {
        acc.copy_from_slice(start);
        return Ok(());
    }
    pack_input::<D>(x, zx, cols);
    let full = n_in / 4 * 4;
    for ((w, s), a) in weight.chunks_exact(2 * n_in).zip(start.chunks_exact(2)).zip(acc.chunks_exact_mut(2)) {
        let (w0, w1) = w.split_at(n_in);
        a.copy_from_slice(&rows_x2::<D>([s[0], s[1]], w0, w1, full, cols));
    }
    if n_out % 2 == 1 {
        let o = n_out - 1;
        let w0 = &weight[o * n_in..][..n_in];
        acc[o] = rows_x2::<D>([start[o], start[o]], w0, w0, full, cols)[0];
    }
    Ok(())
}

/// Packs `x` into the DSP column words: per group of 4 inputs `(x₀ − zx, x₂ − zx)` and
/// `(x₁ − zx, x₃ − zx)` (a short last group padded with `zx`, which contributes 0).
#[inline(always)]
fn pack_input<D: Dsp>(x: &[i8], zx: i32, cols: &mut [u32]) {
    let offset = splat16(-zx);
    let zx_byte = zx as i8 as u8;
    for (pair, xs) in cols.chunks_exact_mut(2).zip(x.chunks(4)) {
        let mut b = [zx_byte; 4];
        for (d, &v) in b.iter_mut().zip(xs) {
            *d = v as u8;
        }
        let v = u32::from_le_bytes(b);
        pair[0] = D::sxtab16(offset, v);
        pair[1] = D::sxtab16_ror8(offset, v);
    }
}

/// Two rows' accumulators over the packed input (`full` = inputs in whole groups of 4).
#[inline(always)]
fn rows_x2<D: Dsp>(start: [i32; 2], w0: &[i8], w1: &[i8], full: usize, cols: &[u32]) -> [i32; 2] {
    let mut acc = start;
    D::mac_rows_x2(&mut acc, &w0[..full], &w1[..full], cols);
    if full < w0.len() {
        if let Some(c) = cols.get(full / 2..full / 2 + 2) {
            for (a, t) in acc.iter_mut().zip([&w0[full..], &w1[full..]]) {
                let w = word4(t);
                *a = D::smlad(D::smlad(*a, D::sxtb16(w), c[0]), D::sxtb16_ror8(w), c[1]);
            }
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::vec::Vec;

    const P30: i32 = 1 << 30;

    /// The layer's numbers from the proptests' draws.
    fn layer(zx: i32, zy: i32, relu: bool, double: bool) -> LinearI8 {
        LinearI8 {
            input_zero_point: zx,
            output_zero_point: zy,
            act: if relu { Activation::Relu } else { Activation::None },
            rule: if double { RoundingRule::DoubleRounding } else { RoundingRule::SingleRoundHalfUp },
        }
    }

    proptest! {
        /// `linear_i8_folded` on `fold_start`'s values equals the specification byte for byte
        /// (row counts not a multiple of 4, odd inputs, both rules, ReLU, extreme zero points);
        /// a bound `fold_start` refuses and wrong lengths are typed errors.
        #[test]
        fn folded_rows_equal_the_spec(
            n_in in 0usize..40, n_out in 1usize..11, zx in -128i32..128, zy in -128i32..128,
            relu in any::<bool>(), double in any::<bool>(), seed in any::<u64>(),
        ) {
            let mut r = seed | 1;
            let mut next = move || { r ^= r << 13; r ^= r >> 7; r ^= r << 17; r };
            let x: Vec<i8> = (0..n_in).map(|_| next() as i8).collect();
            let w: Vec<i8> = (0..n_in * n_out).map(|_| if next() % 7 == 0 { -128 } else { next() as i8 }).collect();
            let bias: Vec<i32> = (0..n_out).map(|_| (next() % 200_001) as i32 - 100_000).collect();
            let rq: Vec<Requant> = (0..n_out)
                .map(|_| Requant::new(P30 + (next() % (1 << 29)) as i32, 8 + (next() % 10) as i32).unwrap())
                .collect();
            let p = layer(zx, zy, relu, double);
            let mut want = std::vec![0i8; n_out];
            linear_i8_spec(&p, &x, &w, &bias, &rq, &mut want).unwrap();
            let mut start = std::vec![0i32; n_out];
            fold_start(&p, n_in, &w, &bias, &rq, &mut start).unwrap();
            let mut got = std::vec![0i8; n_out];
            linear_i8_folded(&p, &x, &w, &start, &rq, &mut got).unwrap();
            prop_assert_eq!(&got, &want);
            prop_assert!(linear_i8_folded(&p, &x, &w, &start[1..], &rq, &mut got).is_err());
            if n_in > 0 {
                prop_assert!(linear_i8_folded(&p, &x, &w[1..], &start, &rq, &mut got).is_err());
                prop_assert!(linear_i8_folded(&p, &x[1..], &w, &start, &rq, &mut got).is_err());
            }
            let bad = LinearI8 { input_zero_point: 128, ..p };
            prop_assert!(fold_start(&bad, n_in, &w, &bias, &rq, &mut start).is_err());
            let mut huge = bias.clone();
            huge[0] = i32::MAX;
            let before = start.clone();
            let r = fold_start(&p, n_in.max(1), &std::vec![0i8; n_in.max(1) * n_out], &huge, &rq, &mut start);
            prop_assert!(matches!(r, Err(QuantError::AccumulatorOverflow { .. })), "{:?}", r);
            prop_assert_eq!(start, before);
        }
    }

    proptest! {
        /// The raw DSP accumulators (portable twin and `Native`) equal the sums written out.
        #[test]
        fn dsp_accumulators_equal_the_sums(
            n_in in 0usize..19, n_out in 1usize..6, zx in -128i32..128, seed in any::<u64>(),
        ) {
            let mut r = seed | 1;
            let mut next = move || { r ^= r << 13; r ^= r >> 7; r ^= r << 17; r };
            let x: Vec<i8> = (0..n_in).map(|_| next() as i8).collect();
            let w: Vec<i8> = (0..n_in * n_out).map(|_| next() as i8).collect();
            let start: Vec<i32> = (0..n_out).map(|_| (next() % 2_000_001) as i32 - 1_000_000).collect();
            let want: Vec<i32> = (0..n_out)
                .map(|o| start[o] + (0..n_in).map(|i| w[o * n_in + i] as i32 * (x[i] as i32 - zx)).sum::<i32>())
                .collect();
            let mut scratch = std::vec![0u32; linear_i8_dsp_scratch_words(n_in)];
            let mut acc = std::vec![9i32; n_out];
            linear_i8_acc_dsp_using::<super::super::dsp::Portable>(&x, zx, &w, &start, &mut scratch, &mut acc).unwrap();
            prop_assert_eq!(&acc, &want);
            acc.fill(-9);
            linear_i8_acc_dsp_using::<Native>(&x, zx, &w, &start, &mut scratch, &mut acc).unwrap();
            prop_assert_eq!(&acc, &want);
            // Wrong lengths and a bad zero point are typed errors.
            prop_assert!(linear_i8_acc_dsp_using::<Native>(&x, zx, &w, &start[1..], &mut scratch, &mut acc).is_err());
            prop_assert!(linear_i8_acc_dsp_using::<Native>(&x, 200, &w, &start, &mut scratch, &mut acc).is_err());
            if n_in > 4 {
                prop_assert!(linear_i8_acc_dsp_using::<Native>(&x, zx, &w, &start, &mut scratch[..1], &mut acc).is_err());
            }
        }
    }

    #[test]
    fn hand_worked_vector() {
        // x − zx = [1, −2, 3], rows [2, 1, −1] and [−128, 127, 0], bias [10, −3].
        // acc0 = 10 + 2 − 2 − 3 = 7; acc1 = −3 − 128 − 254 = −385. Scale 1/2 (M = 2^30,
        // shift 0): 3.5 → 4 and −192.5 → −192 (single rounding, ties toward +∞), or
        // 4 and −192 (double: the tie is decided in the high multiply, also toward +∞).
        let zx = -20;
        let x = [-19i8, -22, -17];
        let w = [2i8, 1, -1, -128, 127, 0];
        let rq = [Requant::new(P30, 0).unwrap(); 2];
        for rule in [RoundingRule::SingleRoundHalfUp, RoundingRule::DoubleRounding] {
            let p = LinearI8 { input_zero_point: zx, output_zero_point: 1, act: Activation::None, rule };
            let mut y = [0i8; 2];
            linear_i8_spec(&p, &x, &w, &[10, -3], &rq, &mut y).unwrap();
            assert_eq!(y, [5, -128]); // 4 + 1; −192 + 1 saturates
            let mut fast = [0i8; 2];
            linear_i8(&p, &x, &w, &[10, -3], &rq, &mut fast).unwrap();
            assert_eq!(fast, y);
            let p = LinearI8 { act: Activation::Relu, ..p };
            linear_i8(&p, &x, &w, &[10, -3], &rq, &mut fast).unwrap();
            assert_eq!(fast, [5, 1]);
        }
    }

    #[test]
    fn errors() {
        let p = LinearI8 {
            input_zero_point: 0,
            output_zero_point: 0,
            act: Activation::None,
            rule: RoundingRule::SingleRoundHalfUp,
        };
        let rq = [Requant::ZERO];
        let mut y = [0i8; 1];
        assert!(linear_i8(&p, &[1, 2], &[1], &[0], &rq, &mut y).is_err());
        assert!(linear_i8(&p, &[1], &[1], &[0], &[], &mut y).is_err());
        assert_eq!(
            linear_i8(&p, &[1], &[1], &[i32::MAX], &rq, &mut y),
            Err(QuantError::AccumulatorOverflow { terms: 1 })
        );
        let p = LinearI8 { output_zero_point: -129, ..p };
        assert_eq!(linear_i8(&p, &[1], &[1], &[0], &rq, &mut y), Err(QuantError::ZeroPointInvalid));
    }

    /// Timing of the specification and the two portable forms on MFA-like layers, 4096 rows
    /// of inputs (`--release --ignored`).
    #[test]
    #[ignore]
    fn timing() {
        use super::super::conv2d_i8::tests::{time_kernel, Rng};
        for (n_in, n_out) in [(128usize, 128usize), (128, 512), (10, 32)] {
            let mut rng = Rng(5);
            let rows = 4096;
            let x: Vec<i8> = (0..rows * n_in).map(|_| rng.int8()).collect();
            let w: Vec<i8> = (0..n_in * n_out).map(|_| rng.int8()).collect();
            let bias = std::vec![100i32; n_out];
            let rq = std::vec![Requant::new(P30 + 7, 10).unwrap(); n_out];
            let p = LinearI8 {
                input_zero_point: -5,
                output_zero_point: 1,
                act: Activation::Relu,
                rule: RoundingRule::SingleRoundHalfUp,
            };
            let macs = (rows * n_in * n_out) as f64;
            let per_row = |o: &mut [i8], f: &dyn Fn(&[i8], &mut [i8])| {
                for (xr, yr) in x.chunks_exact(n_in).zip(o.chunks_exact_mut(n_out)) {
                    f(xr, yr);
                }
            };
            let n = rows * n_out;
            let a = time_kernel(&std::format!("{n_in}→{n_out} spec"), macs, n, &|o| {
                per_row(o, &|xr, yr| linear_i8_spec(&p, xr, &w, &bias, &rq, yr).unwrap())
            });
            let b = time_kernel(&std::format!("{n_in}→{n_out} row pairs"), macs, n, &|o| {
                per_row(o, &|xr, yr| row_pairs(&p, xr, &w, &bias, &rq, yr))
            });
            let c = time_kernel(&std::format!("{n_in}→{n_out} dot rows"), macs, n, &|o| {
                per_row(o, &|xr, yr| dot_rows(&p, xr, &w, &bias, &rq, yr))
            });
            assert_eq!(a, b);
            assert_eq!(a, c);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(500))]

        #[test]
        fn fast_and_dsp_match_spec_byte_for_byte(
            n_in in 0usize..70,
            n_out in 1usize..12,
            (zx, zy) in (prop_oneof![Just(-128i32), Just(127), -128i32..=127], -128i32..=127),
            (relu, double) in (any::<bool>(), any::<bool>()),
            seed in any::<u64>(),
        ) {
            let mut rng = super::super::conv2d_i8::tests::Rng(seed | 1);
            let x: Vec<i8> = (0..n_in).map(|_| rng.int8()).collect();
            let w: Vec<i8> = (0..n_in * n_out).map(|_| rng.int8()).collect();
            let bias: Vec<i32> = (0..n_out).map(|_| (rng.next() % 2_000_001) as i32 - 1_000_000).collect();
            let rq: Vec<Requant> = (0..n_out)
                .map(|_| {
                    let m = P30 + (rng.next() % (1u64 << 30)) as i32;
                    Requant::new(m, (rng.next() % 40) as i32 - 8).unwrap()
                })
                .collect();
            let p = layer(zx, zy, relu, double);
            let mut spec = std::vec![0i8; n_out];
            let mut fast = std::vec![1i8; n_out];
            linear_i8_spec(&p, &x, &w, &bias, &rq, &mut spec).unwrap();
            linear_i8(&p, &x, &w, &bias, &rq, &mut fast).unwrap();
            prop_assert_eq!(&spec, &fast);
            // Both portable forms, whatever this host's dispatch.
            if n_in > 0 {
                fast.fill(3);
                dot_rows(&p, &x, &w, &bias, &rq, &mut fast);
                prop_assert_eq!(&spec, &fast);
                fast.fill(4);
                row_pairs(&p, &x, &w, &bias, &rq, &mut fast);
                prop_assert_eq!(&spec, &fast);
                // The AArch64 rows with the portable dot product (the NEON one runs on the
                // target: the kernel bench and the firmware CRCs), and the host's dot_i8.
                fast.fill(5);
                let portable = |a: &[i8], b: &[i8], x: &[i8]| {
                    [super::super::dsp::dot_i8_portable(a, x), super::super::dsp::dot_i8_portable(b, x)]
                };
                neon_rows(&p, &x, &w, &bias, &rq, &mut fast, portable);
                prop_assert_eq!(&spec, &fast);
                fast.fill(6);
                neon_rows(&p, &x, &w, &bias, &rq, &mut fast, super::super::dsp::dot2_i8);
                prop_assert_eq!(&spec, &fast);
            }
            let mut dsp = std::vec![2i8; n_out];
            let mut scratch = std::vec![0xdead_beef_u32; linear_i8_dsp_scratch_words(n_in)];
            linear_i8_dsp(&p, &x, &w, &bias, &rq, &mut scratch, &mut dsp).unwrap();
            prop_assert_eq!(&spec, &dsp);
            linear_i8_dsp_using::<super::super::dsp::Portable>(&p, &x, &w, &bias, &rq, &mut scratch, &mut dsp)
                .unwrap();
            prop_assert_eq!(&spec, &dsp);
        }
    }
}
