//! 2-D convolution, f32.
//!
//! - Layout: input `[in_ch][in_h][in_w]`, weight `[out_ch][in_ch][k][k]` (OIHW), bias
//!   `[out_ch]`, output `[out_ch][out_h][out_w]` with `out = (in + 2·pad − k) / stride + 1`.
//! - Padding: [`Padding::Zeros`] reads 0.0 outside the input; [`Padding::Reflect`] maps index
//!   −i to i and n−1+i to n−1−i (PyTorch `reflect`, needs `pad < n`).
//! - Accumulation: f32, starting from the bias, every one of the in_ch·k·k terms `w·x` added in
//!   increasing (ic, ky, kx) order — padded taps too (`w·0.0`) — with no fused multiply-add.
//!   The activation is applied to the final sum.

use super::Elem;
use super::{check_len, Activation, Padding};
use crate::error::{Error, Result};

/// Geometry of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2d {
    /// Input channels.
    pub in_ch: usize,
    /// Input rows.
    pub in_h: usize,
    /// Input columns.
    pub in_w: usize,
    /// Output channels.
    pub out_ch: usize,
    /// Square kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Padding on every side.
    pub pad: usize,
    /// Padding mode.
    pub mode: Padding,
    /// Fused activation.
    pub act: Activation,
}

impl Conv2d {
    /// Output rows and columns.
    pub const fn out_hw(&self) -> (usize, usize) {
        // Saturating and with stride ≥ 1, so any geometry gives a value (validation rejects
        // the absurd ones before a kernel runs).
        let s = if self.stride == 0 { 1 } else { self.stride };
        let h = self.in_h.saturating_add(self.pad.saturating_mul(2)).saturating_sub(self.k) / s + 1;
        let w = self.in_w.saturating_add(self.pad.saturating_mul(2)).saturating_sub(self.k) / s + 1;
        (h, w)
    }

    /// True when the geometry is usable by any conv2d form (f32 or int8): kernel and stride
    /// non-zero, the padded input at least one kernel wide, reflect padding narrower than the
    /// input, and every padded size representable (checked arithmetic: an absurd geometry is
    /// rejected, never an overflow).
    pub fn geometry_ok(&self) -> bool {
        let padded = |n: usize| self.pad.checked_mul(2).and_then(|p| p.checked_add(n));
        let (Some(padded_h), Some(padded_w)) = (padded(self.in_h), padded(self.in_w)) else {
            return false;
        };
        !(self.k == 0
            || self.stride == 0
            || padded_h < self.k
            || padded_w < self.k
            || (self.mode == Padding::Reflect && (self.pad >= self.in_h || self.pad >= self.in_w))
            || isize::try_from(padded_h).is_err()
            || isize::try_from(padded_w).is_err())
    }

    fn validate(&self, input: usize, weight: usize, bias: usize, out: usize) -> Result<()> {
        let bad = Error::ShapeMismatch { expected: self.k, got: self.in_h.min(self.in_w) };
        // Every size product is checked: an absurd geometry is an error, never an overflow.
        let mul = |a: usize, b: usize| a.checked_mul(b).ok_or(bad);
        if !self.geometry_ok() {
            return Err(bad);
        }
        let (oh, ow) = self.out_hw();
        check_len(mul(mul(self.in_ch, self.in_h)?, self.in_w)?, input)?;
        check_len(mul(mul(self.out_ch, self.in_ch)?, mul(self.k, self.k)?)?, weight)?;
        check_len(self.out_ch, bias)?;
        check_len(mul(mul(self.out_ch, oh)?, ow)?, out)
    }
}

/// Maps a padded coordinate to an input index, or `None` for a skipped (zero) tap (shared
/// with the int8 convolutions).
#[inline(always)]
pub(crate) fn source(i: isize, n: usize, mode: Padding) -> Option<usize> {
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

/// Input value at padded coordinates (`iy`, `ix`) of plane `plane`.
#[inline(always)]
fn value<I: Elem>(p: &Conv2d, input: &[I], plane: usize, iy: isize, ix: isize) -> f32 {
    match (source(iy, p.in_h, p.mode), source(ix, p.in_w, p.mode)) {
        (Some(y), Some(x)) => input[(plane * p.in_h + y) * p.in_w + x].f32(),
        _ => 0.0,
    }
}

/// The scalar specification: one output element at a time. The input elements are read as f32
/// exactly (f32, or the f16 plan's 2-byte values).
pub fn conv2d_spec<W: Elem, I: Elem>(
    p: &Conv2d,
    input: &[I],
    weight: &[W],
    bias: &[W],
    out: &mut [f32],
) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    let (k, s, pad) = (p.k, p.stride as isize, p.pad as isize);
    for oc in 0..p.out_ch {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = bias[oc].f32();
                for ic in 0..p.in_ch {
                    for ky in 0..k {
                        for kx in 0..k {
                            let x = value(
                                p,
                                input,
                                ic,
                                oy as isize * s + ky as isize - pad,
                                ox as isize * s + kx as isize - pad,
                            );
                            acc += weight[((oc * p.in_ch + ic) * k + ky) * k + kx].f32() * x;
                        }
                    }
                }
                out[(oc * oh + oy) * ow + ox] = p.act.apply(acc);
            }
        }
    }
    Ok(())
}

/// Output channels per register tile (the tile loop below names the four weight rows).
const TILE_OC: usize = 4;
/// Output columns per register tile: 4×8 sums are eight 4-lane vectors (SSE2, NEON); the scalar
/// FPU of a Cortex-M has 32 single registers, so there a 4×4 tile avoids spilling.
const TILE_OX: usize = if cfg!(target_arch = "arm") { 4 } else { 8 };
/// Capacity of the stack buffer of staged (padded) input rows, in f32.
const STAGE_LEN: usize = if cfg!(target_pointer_width = "64") { 4096 } else { 1024 };

/// The engine's convolution, byte-identical to [`conv2d_spec`] (tested).
///
/// For each output row, the `k` padded input rows a block of input channels needs are first
/// copied into a stack buffer, with the padding written out (zeros or reflected values), so
/// every tap then reads the buffer without a bounds or padding test. A tile of `TILE_OC`
/// channels × `TILE_OX` columns keeps its sums in registers while it walks (ic, ky, kx) in the
/// specification's order; between input-channel blocks the running sums are parked in `out`
/// (an exact f32 store and reload), and the activation is applied after the last block. Padded
/// taps are multiplied like any other (`w·0.0` is added, as the contract says). A short last
/// block of channels repeats its last channel and a row's last tile computes a few columns past
/// the row end (reading the buffer's zero tail); those copies are discarded. Every output element
/// therefore receives the same terms in the same order as the specification.
pub fn conv2d<W: Elem, I: Elem>(
    p: &Conv2d,
    input: &[I],
    weight: &[W],
    bias: &[W],
    out: &mut [f32],
) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    // Constant kernel size and stride for the shapes CRN runs, so the tap loops unroll.
    match (p.k, p.stride) {
        (1, 1) => staged(p, 1, 1, input, weight, bias, out),
        (2, 2) => staged(p, 2, 2, input, weight, bias, out),
        (3, 1) => staged(p, 3, 1, input, weight, bias, out),
        (3, 2) => staged(p, 3, 2, input, weight, bias, out),
        (k, s) => staged(p, k, s, input, weight, bias, out),
    }
}

/// [`conv2d`] for kernel size `k` and stride `s` (`p` validated; inlined so constants propagate).
#[inline(always)]
fn staged<W: Elem, I: Elem>(
    p: &Conv2d,
    k: usize,
    s: usize,
    input: &[I],
    weight: &[W],
    bias: &[W],
    out: &mut [f32],
) -> Result<()> {
    // Tiles per column segment: k staged rows of (tiles·TILE_OX − 1)·s + k values must fit.
    let max_tiles = (STAGE_LEN / k)
        .saturating_add(s)
        .checked_sub(k)
        .zip(TILE_OX.checked_mul(s))
        .map_or(0, |(room, step)| room / step);
    if max_tiles == 0 || p.in_ch == 0 || p.in_h == 0 || p.in_w == 0 {
        // Degenerate or oversized geometry: the specification handles it.
        return conv2d_spec(p, input, weight, bias, out);
    }
    let (oh, ow) = p.out_hw();
    let kk = k * k;
    let per_oc = p.in_ch * kk;
    let plane_in = p.in_h * p.in_w;
    let plane_out = oh * ow;
    let mut stage = [0.0f32; STAGE_LEN];
    let mut ox0 = 0;
    while ox0 < ow {
        let seg = (ow - ox0).min(max_tiles * TILE_OX);
        let tiles = seg.div_ceil(TILE_OX);
        let row_len = (tiles * TILE_OX - 1) * s + k;
        let ic_block = STAGE_LEN / (k * row_len);
        // Input column of staged position 0.
        let col0 = (ox0 * s) as isize - p.pad as isize;
        let mut ic0 = 0;
        while ic0 < p.in_ch {
            let n_ic = (p.in_ch - ic0).min(ic_block);
            let (first, last) = (ic0 == 0, ic0 + n_ic == p.in_ch);
            let planes = &input[ic0 * plane_in..(ic0 + n_ic) * plane_in];
            for oy in 0..oh {
                let rows = &mut stage[..n_ic * k * row_len];
                for (plane, rows) in planes.chunks_exact(plane_in).zip(rows.chunks_exact_mut(k * row_len)) {
                    for (ky, dst) in rows.chunks_exact_mut(row_len).enumerate() {
                        match source((oy * s + ky) as isize - p.pad as isize, p.in_h, p.mode) {
                            Some(y) => stage_row(&plane[y * p.in_w..(y + 1) * p.in_w], dst, col0, p.mode),
                            None => dst.fill(0.0),
                        }
                    }
                }
                let rows = &stage[..n_ic * k * row_len];
                let mut oc0 = 0;
                while oc0 < p.out_ch {
                    let block = (p.out_ch - oc0).min(TILE_OC);
                    let ws: [&[W]; TILE_OC] = core::array::from_fn(|o| {
                        let oc = oc0 + o.min(block - 1);
                        &weight[oc * per_oc + ic0 * kk..][..n_ic * kk]
                    });
                    for t in 0..tiles {
                        let ox = ox0 + t * TILE_OX;
                        let width = (ox0 + seg - ox).min(TILE_OX);
                        let at = |o: usize| (oc0 + o) * plane_out + oy * ow + ox;
                        let mut acc = [[0.0f32; TILE_OX]; TILE_OC];
                        for (o, a) in acc.iter_mut().enumerate().take(block) {
                            if first {
                                *a = [bias[oc0 + o].f32(); TILE_OX];
                            } else {
                                a[..width].copy_from_slice(&out[at(o)..][..width]);
                            }
                        }
                        let acc = tile(acc, &ws, rows, t * TILE_OX * s, k, s, row_len);
                        for (o, a) in acc.iter().enumerate().take(block) {
                            let dst = &mut out[at(o)..][..width];
                            if last {
                                for (d, &v) in dst.iter_mut().zip(a) {
                                    *d = p.act.apply(v);
                                }
                            } else {
                                dst.copy_from_slice(&a[..width]);
                            }
                        }
                    }
                    oc0 += block;
                }
            }
            ic0 += n_ic;
        }
        ox0 += seg;
    }
    Ok(())
}

/// Writes `dst[q]` = the input value at padded column `col0 + q` of row `src` (zero or reflected
/// outside the row; zero past the padded width, which only discarded columns read).
fn stage_row<I: Elem>(src: &[I], dst: &mut [f32], col0: isize, mode: Padding) {
    let (n, len) = (src.len() as isize, dst.len() as isize);
    let lo = (-col0).max(0).min(len);
    let hi = (n - col0).max(lo).min(len);
    if lo < hi {
        let from = &src[(col0 + lo) as usize..(col0 + hi) as usize];
        for (d, v) in dst[lo as usize..hi as usize].iter_mut().zip(from) {
            *d = v.f32();
        }
    }
    for q in (0..lo).chain(hi..len) {
        dst[q as usize] = source(col0 + q, src.len(), mode).map_or(0.0, |i| src[i].f32());
    }
}

/// Adds to the sums `acc` of one tile the terms of every staged row in `rows` (`k` rows of
/// `row_len` per input channel, in (ic, ky) order), the tile starting at staged column `col`;
/// `ws` are the tile's weight rows over the same channels, `k` weights per (ic, ky).
#[inline(always)]
fn tile<W: Elem>(
    mut acc: [[f32; TILE_OX]; TILE_OC],
    ws: &[&[W]; TILE_OC],
    rows: &[f32],
    col: usize,
    k: usize,
    s: usize,
    row_len: usize,
) -> [[f32; TILE_OX]; TILE_OC] {
    let span = (TILE_OX - 1) * s + k;
    let [w0, w1, w2, w3] = *ws;
    let taps = w0
        .chunks_exact(k)
        .zip(w1.chunks_exact(k))
        .zip(w2.chunks_exact(k))
        .zip(w3.chunks_exact(k))
        .zip(rows.chunks_exact(row_len));
    for ((((w0, w1), w2), w3), row) in taps {
        let win = &row[col..][..span];
        let w = [w0, w1, w2, w3];
        for kx in 0..k {
            // Stride 1 as one contiguous copy: LLVM then emits plain vector loads.
            let x: [f32; TILE_OX] = if s == 1 {
                let mut x = [0.0; TILE_OX];
                x.copy_from_slice(&win[kx..kx + TILE_OX]);
                x
            } else {
                core::array::from_fn(|j| win[kx + j * s])
            };
            for (a, w) in acc.iter_mut().zip(&w) {
                let wv = w[kx].f32();
                for (a, &x) in a.iter_mut().zip(&x) {
                    *a += wv * x;
                }
            }
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn hand_worked_3x3_zero_and_reflect() {
        // 1 channel 3×3 input 1..9, kernel all ones, no bias.
        let input: [f32; 9] = [1., 2., 3., 4., 5., 6., 7., 8., 9.];
        let w = [1.0f32; 9];
        let mut p = Conv2d {
            in_ch: 1,
            in_h: 3,
            in_w: 3,
            out_ch: 1,
            k: 3,
            stride: 1,
            pad: 1,
            mode: Padding::Zeros,
            act: Activation::None,
        };
        let mut out = [0.0f32; 9];
        conv2d(&p, &input, &w, &[0.0], &mut out).unwrap();
        // Zero padding: corner (0,0) = 1+2+4+5 = 12, centre = 45.
        assert_eq!(out, [12., 21., 16., 27., 45., 33., 24., 39., 28.]);
        p.mode = Padding::Reflect;
        conv2d(&p, &input, &w, &[0.0], &mut out).unwrap();
        // Reflect: padded row −1 = row 1, col −1 = col 1. Corner (0,0) sums rows (1,0,1) ×
        // cols (1,0,1): 5+4+5 + 2+1+2 + 5+4+5 = 33.
        assert_eq!(out[0], 33.0);
        assert_eq!(out[4], 45.0);
        // (2,2): rows (1,2,1), cols (1,2,1): 5+6+5 + 8+9+8 + 5+6+5 = 57.
        assert_eq!(out[8], 57.0);
    }

    /// Random values in [−1, 1) with some exact zeros of both signs (the sign of a zero sum
    /// depends on the padded `w·0.0` terms being added).
    fn values(n: usize, seed: &mut u64) -> std::vec::Vec<f32> {
        (0..n)
            .map(|i| match i % 11 {
                3 => 0.0,
                7 => -0.0,
                _ => lcg(seed),
            })
            .collect()
    }

    /// Runs `conv2d` and `conv2d_spec` on random data and compares the output bits.
    fn check_bytes(p: &Conv2d, seed: &mut u64) {
        let (oh, ow) = p.out_hw();
        let input = values(p.in_ch * p.in_h * p.in_w, seed);
        let wt = values(p.out_ch * p.in_ch * p.k * p.k, seed);
        let mut b = values(p.out_ch, seed);
        if let Some(b0) = b.first_mut() {
            *b0 = -0.0;
        }
        let mut a = std::vec![f32::NAN; p.out_ch * oh * ow];
        let mut r = std::vec![0.0f32; p.out_ch * oh * ow];
        conv2d(p, &input, &wt, &b, &mut a).unwrap();
        conv2d_spec(p, &input, &wt, &b, &mut r).unwrap();
        let ab: std::vec::Vec<u32> = a.iter().map(|v| v.to_bits()).collect();
        let rb: std::vec::Vec<u32> = r.iter().map(|v| v.to_bits()).collect();
        assert_eq!(ab, rb, "{p:?}");
        // 2-byte f16 input (the f16 plan's stack): the same bits as the f32 specification on
        // the widened values.
        let h: std::vec::Vec<half::f16> = input.iter().map(|&v| half::f16::from_f32(v)).collect();
        let wide: std::vec::Vec<f32> = h.iter().map(|v| v.to_f32()).collect();
        a.fill(f32::NAN);
        conv2d(p, &h, &wt, &b, &mut a).unwrap();
        conv2d_spec(p, &wide, &wt, &b, &mut r).unwrap();
        let ab: std::vec::Vec<u32> = a.iter().map(|v| v.to_bits()).collect();
        let rb: std::vec::Vec<u32> = r.iter().map(|v| v.to_bits()).collect();
        assert_eq!(ab, rb, "f16 input {p:?}");
    }

    #[test]
    fn fast_equals_spec_bytes() {
        let mut seed = 1u64;
        let mut swept = 0;
        // Every kernel size CRN uses plus 7, both strides, pads 0..3, both modes, widths below,
        // at and above the tile width, channel counts around the tile height.
        for k in [1, 2, 3, 7] {
            for stride in [1, 2] {
                for pad in 0..=3 {
                    for mode in [Padding::Zeros, Padding::Reflect] {
                        for (i, in_w) in [1, 3, 8, 9, 17, 21, 40].into_iter().enumerate() {
                            let in_h = [5, 9, 4, 8][(k + pad + i) % 4];
                            let (in_ch, out_ch) = [(1, 1), (3, 5), (4, 4), (5, 9), (2, 7)][(i + pad) % 5];
                            let act =
                                if (k + pad + i) % 2 == 0 { Activation::Relu } else { Activation::None };
                            let p = Conv2d { in_ch, in_h, in_w, out_ch, k, stride, pad, mode, act };
                            if p.validate(p.in_ch * in_h * in_w, 0, 0, 0)
                                == Err(Error::ShapeMismatch { expected: k, got: in_h.min(in_w) })
                            {
                                continue;
                            }
                            check_bytes(&p, &mut seed);
                            swept += 1;
                        }
                    }
                }
            }
        }
        assert!(swept > 300, "{swept} shapes swept");
        let shapes = [
            // Several input-channel blocks (sums parked in `out` between blocks), both activations.
            (37, 9, 40, 6, 3, 1, 1, Padding::Zeros, Activation::Relu),
            (37, 9, 40, 6, 3, 1, 1, Padding::Reflect, Activation::None),
            (29, 10, 44, 5, 3, 2, 1, Padding::Reflect, Activation::Relu),
            (70, 3, 30, 3, 1, 1, 0, Padding::Zeros, Activation::Relu),
            (19, 8, 60, 3, 2, 2, 0, Padding::Zeros, Activation::None),
            // Rows wider than one staged segment.
            (2, 8, 700, 3, 7, 1, 3, Padding::Reflect, Activation::None),
            (1, 3, 1300, 2, 3, 1, 1, Padding::Zeros, Activation::Relu),
            (3, 9, 1200, 2, 3, 2, 1, Padding::Reflect, Activation::None),
            // Other kernel sizes and strides (runtime k and stride), k above the old limit.
            (3, 11, 13, 5, 5, 3, 2, Padding::Reflect, Activation::Relu),
            (2, 12, 12, 3, 9, 1, 4, Padding::Zeros, Activation::None),
            // A stride too large to stage (the specification runs).
            (2, 4, 1300, 3, 3, 700, 1, Padding::Zeros, Activation::None),
            // Degenerate inputs: no rows (all padding), no input channels.
            (2, 0, 5, 3, 3, 1, 2, Padding::Zeros, Activation::None),
            (0, 4, 4, 3, 3, 1, 1, Padding::Zeros, Activation::Relu),
            (3, 4, 4, 0, 3, 1, 1, Padding::Zeros, Activation::Relu),
        ];
        for (in_ch, in_h, in_w, out_ch, k, stride, pad, mode, act) in shapes {
            check_bytes(&Conv2d { in_ch, in_h, in_w, out_ch, k, stride, pad, mode, act }, &mut seed);
        }
    }

    #[test]
    fn absurd_geometry_is_an_error_not_an_overflow() {
        let p = Conv2d {
            in_ch: usize::MAX / 2,
            in_h: 3,
            in_w: 3,
            out_ch: 1,
            k: 3,
            stride: 1,
            pad: 1,
            mode: Padding::Zeros,
            act: Activation::None,
        };
        assert!(conv2d(&p, &[0.0; 9], &[0.0; 9], &[0.0], &mut [0.0; 9]).is_err());
        let p = Conv2d { in_ch: 1, pad: usize::MAX / 2, ..p };
        assert!(conv2d(&p, &[0.0; 9], &[0.0; 9], &[0.0], &mut [0.0; 9]).is_err());
    }

    #[test]
    fn bad_shapes_are_errors() {
        let p = Conv2d {
            in_ch: 1,
            in_h: 1,
            in_w: 4,
            out_ch: 1,
            k: 3,
            stride: 1,
            pad: 1,
            mode: Padding::Reflect,
            act: Activation::None,
        };
        let mut out = [0.0; 4];
        assert!(conv2d(&p, &[0.0; 4], &[0.0; 9], &[0.0], &mut out).is_err());
        let p = Conv2d { in_h: 2, mode: Padding::Zeros, ..p };
        assert!(conv2d(&p, &[0.0; 7], &[0.0; 9], &[0.0], &mut [0.0; 8]).is_err());
    }
}
