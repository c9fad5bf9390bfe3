//! 2-D convolution, f32.
//!
//! - Layout: input `[in_ch][in_h][in_w]`, weight `[out_ch][in_ch][k][k]` (OIHW), bias
//!   `[out_ch]`, output `[out_ch][out_h][out_w]` with `out = (in + 2·pad − k) / stride + 1`.
//! - Padding: [`Padding::Zeros`] reads 0.0 outside the input; [`Padding::Reflect`] maps index
//!   −i to i and n−1+i to n−1−i (PyTorch `reflect`, needs `pad < n`).
//! - Accumulation: f32, starting from the bias, every one of the in_ch·k·k terms `w·x` added in
//!   increasing (ic, ky, kx) order — padded taps too (`w·0.0`) — with no fused multiply-add.
//!   The activation is applied to the final sum.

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
        let h = (self.in_h + 2 * self.pad).saturating_sub(self.k) / self.stride + 1;
        let w = (self.in_w + 2 * self.pad).saturating_sub(self.k) / self.stride + 1;
        (h, w)
    }

    fn validate(&self, input: usize, weight: usize, bias: usize, out: usize) -> Result<()> {
        if self.k == 0
            || self.stride == 0
            || self.in_h + 2 * self.pad < self.k
            || self.in_w + 2 * self.pad < self.k
            || (self.mode == Padding::Reflect && (self.pad >= self.in_h || self.pad >= self.in_w))
        {
            return Err(Error::ShapeMismatch { expected: self.k, got: self.in_h.min(self.in_w) });
        }
        let (oh, ow) = self.out_hw();
        check_len(self.in_ch * self.in_h * self.in_w, input)?;
        check_len(self.out_ch * self.in_ch * self.k * self.k, weight)?;
        check_len(self.out_ch, bias)?;
        check_len(self.out_ch * oh * ow, out)
    }
}

/// Maps a padded coordinate to an input index, or `None` for a skipped (zero) tap.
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

/// Input value at padded coordinates (`iy`, `ix`) of plane `plane`.
#[inline(always)]
fn value(p: &Conv2d, input: &[f32], plane: usize, iy: isize, ix: isize) -> f32 {
    match (source(iy, p.in_h, p.mode), source(ix, p.in_w, p.mode)) {
        (Some(y), Some(x)) => input[(plane * p.in_h + y) * p.in_w + x],
        _ => 0.0,
    }
}

/// The scalar specification: one output element at a time.
pub fn conv2d_spec(p: &Conv2d, input: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32]) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    let (k, s, pad) = (p.k, p.stride as isize, p.pad as isize);
    for oc in 0..p.out_ch {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = bias[oc];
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
                            acc += weight[((oc * p.in_ch + ic) * k + ky) * k + kx] * x;
                        }
                    }
                }
                out[(oc * oh + oy) * ow + ox] = p.act.apply(acc);
            }
        }
    }
    Ok(())
}

/// Output channels per register tile.
const TILE_OC: usize = 4;
/// Output columns per register tile.
const TILE_OX: usize = 8;

/// The engine's convolution. Output channels are processed in blocks of [`TILE_OC`] and each
/// output row in tiles of [`TILE_OX`] columns; a tile keeps its 4×8 sums in registers while it
/// walks (ic, ky, kx) in the specification's order (a short last block of channels repeats its
/// last channel and discards the copies; a row's last tile is shifted left to end at the row's
/// end, recomputing a few identical values). Every output element therefore receives the same
/// terms in the same order as [`conv2d_spec`]: the results are byte-identical (tested).
pub fn conv2d(p: &Conv2d, input: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32]) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    let (k, s, pad) = (p.k, p.stride, p.pad);
    if k > MAX_K {
        return conv2d_spec(p, input, weight, bias, out);
    }
    let plane_in = p.in_h * p.in_w;
    let plane_out = oh * ow;
    let per_oc = p.in_ch * k * k;
    let mut oc0 = 0;
    while oc0 < p.out_ch {
        let block = (p.out_ch - oc0).min(TILE_OC);
        let mut ws: [&[f32]; TILE_OC] = [&[]; TILE_OC];
        let mut bs = [0.0f32; TILE_OC];
        for (o, (w, b)) in ws.iter_mut().zip(bs.iter_mut()).enumerate() {
            let oc = oc0 + o.min(block - 1);
            *w = &weight[oc * per_oc..(oc + 1) * per_oc];
            *b = bias[oc];
        }
        for oy in 0..oh {
            let mut rows = [None; MAX_K];
            for (ky, r) in rows.iter_mut().enumerate().take(k) {
                *r = source((oy * s + ky) as isize - pad as isize, p.in_h, p.mode);
            }
            let mut ox = 0;
            while ox < ow {
                let width = (ow - ox).min(TILE_OX);
                if width < TILE_OX && ow >= TILE_OX {
                    ox = ow - TILE_OX;
                }
                let width = width.max((ow - ox).min(TILE_OX));
                // Every tap of the tile inside the row: contiguous (or strided) loads.
                let interior = ox * s >= pad && (ox + TILE_OX - 1) * s + k <= p.in_w + pad;
                let mut acc = [[0.0f32; TILE_OX]; TILE_OC];
                for (a, &b) in acc.iter_mut().zip(&bs) {
                    *a = [b; TILE_OX];
                }
                for ic in 0..p.in_ch {
                    let in_plane = &input[ic * plane_in..(ic + 1) * plane_in];
                    for (ky, row) in rows.iter().enumerate().take(k) {
                        for kx in 0..k {
                            let mut xs = [0.0f32; TILE_OX];
                            if let Some(iy) = *row {
                                let in_row = &in_plane[iy * p.in_w..(iy + 1) * p.in_w];
                                if interior {
                                    let base = ox * s + kx - pad;
                                    if s == 1 {
                                        xs.copy_from_slice(&in_row[base..base + TILE_OX]);
                                    } else {
                                        for (j, x) in xs.iter_mut().enumerate() {
                                            *x = in_row[base + j * s];
                                        }
                                    }
                                } else {
                                    for (j, x) in xs.iter_mut().enumerate().take(width) {
                                        let ix = ((ox + j) * s + kx) as isize - pad as isize;
                                        if let Some(i) = source(ix, p.in_w, p.mode) {
                                            *x = in_row[i];
                                        }
                                    }
                                }
                            }
                            let t = (ic * k + ky) * k + kx;
                            for (a, w) in acc.iter_mut().zip(&ws) {
                                let wv = w[t];
                                for j in 0..TILE_OX {
                                    a[j] += wv * xs[j];
                                }
                            }
                        }
                    }
                }
                for (o, a) in acc.iter().enumerate().take(block) {
                    let dst = &mut out[(oc0 + o) * plane_out + oy * ow + ox..][..width];
                    for (d, &v) in dst.iter_mut().zip(a) {
                        *d = p.act.apply(v);
                    }
                }
                ox += width;
            }
        }
        oc0 += block;
    }
    Ok(())
}

/// Largest kernel the tiled path handles (larger kernels run the specification).
const MAX_K: usize = 8;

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

    #[test]
    fn fast_equals_spec_bytes() {
        let mut seed = 1u64;
        let cases = [
            (3, 7, 9, 5, 3, 1, 1, Padding::Zeros),
            (3, 7, 9, 5, 3, 1, 1, Padding::Reflect),
            (4, 8, 6, 3, 3, 2, 1, Padding::Reflect),
            (4, 9, 7, 3, 3, 2, 1, Padding::Zeros),
            (2, 6, 8, 4, 2, 2, 0, Padding::Zeros),
            (5, 4, 4, 6, 1, 1, 0, Padding::Zeros),
            (2, 5, 5, 2, 7, 2, 3, Padding::Zeros),
            (3, 5, 21, 9, 3, 1, 1, Padding::Zeros),
            (3, 6, 21, 8, 3, 1, 1, Padding::Reflect),
            (2, 9, 37, 5, 3, 2, 1, Padding::Reflect),
            (4, 4, 19, 6, 1, 1, 0, Padding::Zeros),
            (2, 8, 18, 4, 2, 2, 0, Padding::Zeros),
        ];
        for &(ic, h, w, oc, k, s, pad, mode) in &cases {
            for act in [Activation::None, Activation::Relu] {
                let p = Conv2d { in_ch: ic, in_h: h, in_w: w, out_ch: oc, k, stride: s, pad, mode, act };
                let (oh, ow) = p.out_hw();
                let input: std::vec::Vec<f32> = (0..ic * h * w).map(|_| lcg(&mut seed)).collect();
                let wt: std::vec::Vec<f32> = (0..oc * ic * k * k).map(|_| lcg(&mut seed)).collect();
                let b: std::vec::Vec<f32> = (0..oc).map(|_| lcg(&mut seed)).collect();
                let mut a = std::vec![0.0f32; oc * oh * ow];
                let mut r = a.clone();
                conv2d(&p, &input, &wt, &b, &mut a).unwrap();
                conv2d_spec(&p, &input, &wt, &b, &mut r).unwrap();
                let ab: std::vec::Vec<u32> = a.iter().map(|v| v.to_bits()).collect();
                let rb: std::vec::Vec<u32> = r.iter().map(|v| v.to_bits()).collect();
                assert_eq!(ab, rb, "{p:?}");
            }
        }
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
