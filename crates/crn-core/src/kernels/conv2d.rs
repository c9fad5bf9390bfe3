//! 2-D convolution, f32.
//!
//! - Layout: input `[in_ch][in_h][in_w]`, weight `[out_ch][in_ch][k][k]` (OIHW), bias
//!   `[out_ch]`, output `[out_ch][out_h][out_w]` with `out = (in + 2·pad − k) / stride + 1`.
//! - Padding: [`Padding::Zeros`] skips taps outside the input (the term is not added, so the
//!   sign of a zero result is defined); [`Padding::Reflect`] maps index −i to i and n−1+i to
//!   n−1−i (PyTorch `reflect`, needs `pad < n`).
//! - Accumulation: f32, starting from the bias, terms in increasing (ic, ky, kx); no fused
//!   multiply-add. The activation is applied to the final sum.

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
            return Err(Error::ShapeMismatch {
                expected: self.k,
                got: self.in_h.min(self.in_w),
            });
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

/// The scalar specification: one output element at a time.
pub fn conv2d_spec(
    p: &Conv2d,
    input: &[f32],
    weight: &[f32],
    bias: &[f32],
    out: &mut [f32],
) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    let (k, s, pad) = (p.k, p.stride as isize, p.pad as isize);
    for oc in 0..p.out_ch {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = bias[oc];
                for ic in 0..p.in_ch {
                    for ky in 0..k {
                        let Some(iy) = source(oy as isize * s + ky as isize - pad, p.in_h, p.mode)
                        else {
                            continue;
                        };
                        for kx in 0..k {
                            let Some(ix) =
                                source(ox as isize * s + kx as isize - pad, p.in_w, p.mode)
                            else {
                                continue;
                            };
                            let wv = weight[((oc * p.in_ch + ic) * k + ky) * k + kx];
                            acc += wv * input[(ic * p.in_h + iy) * p.in_w + ix];
                        }
                    }
                }
                out[(oc * oh + oy) * ow + ox] = p.act.apply(acc);
            }
        }
    }
    Ok(())
}

/// The engine's convolution: same terms in the same order per output element as
/// [`conv2d_spec`], arranged so the innermost loop runs along contiguous output rows.
pub fn conv2d(
    p: &Conv2d,
    input: &[f32],
    weight: &[f32],
    bias: &[f32],
    out: &mut [f32],
) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    let (k, s) = (p.k, p.stride);
    let plane_in = p.in_h * p.in_w;
    let plane_out = oh * ow;
    // Columns ox whose tap kx reads inside the input without padding: [lo, hi).
    let interior = |kx: usize| -> (usize, usize) {
        // ix = ox·s + kx − pad ∈ [0, in_w)
        let lo = if kx >= p.pad {
            0
        } else {
            (p.pad - kx).div_ceil(s)
        };
        let hi_num = p.in_w + p.pad;
        let hi = if hi_num > kx {
            ((hi_num - kx - 1) / s + 1).min(ow)
        } else {
            0
        };
        (lo.min(ow), hi.max(lo.min(ow)))
    };
    for (oc, out_plane) in out.chunks_exact_mut(plane_out).enumerate() {
        out_plane.fill(bias[oc]);
        for ic in 0..p.in_ch {
            let in_plane = &input[ic * plane_in..(ic + 1) * plane_in];
            let w_base = (oc * p.in_ch + ic) * k * k;
            for ky in 0..k {
                for kx in 0..k {
                    let wv = weight[w_base + ky * k + kx];
                    let (lo, hi) = interior(kx);
                    for oy in 0..oh {
                        let Some(iy) =
                            source((oy * s + ky) as isize - p.pad as isize, p.in_h, p.mode)
                        else {
                            continue;
                        };
                        let in_row = &in_plane[iy * p.in_w..(iy + 1) * p.in_w];
                        let out_row = &mut out_plane[oy * ow..(oy + 1) * ow];
                        if hi <= lo {
                            // No interior column for this tap.
                        } else if s == 1 {
                            let start = lo + kx - p.pad;
                            let src = &in_row[start..start + (hi - lo)];
                            for (o, &x) in out_row[lo..hi].iter_mut().zip(src) {
                                *o += wv * x;
                            }
                        } else {
                            for (ox, o) in out_row.iter_mut().enumerate().take(hi).skip(lo) {
                                *o += wv * in_row[ox * s + kx - p.pad];
                            }
                        }
                        if p.mode == Padding::Reflect {
                            for ox in (0..lo).chain(hi..ow) {
                                if let Some(ix) =
                                    source((ox * s + kx) as isize - p.pad as isize, p.in_w, p.mode)
                                {
                                    out_row[ox] += wv * in_row[ix];
                                }
                            }
                        }
                    }
                }
            }
        }
        if p.act == Activation::Relu {
            for o in out_plane.iter_mut() {
                *o = Activation::Relu.apply(*o);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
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
        ];
        for &(ic, h, w, oc, k, s, pad, mode) in &cases {
            for act in [Activation::None, Activation::Relu] {
                let p = Conv2d {
                    in_ch: ic,
                    in_h: h,
                    in_w: w,
                    out_ch: oc,
                    k,
                    stride: s,
                    pad,
                    mode,
                    act,
                };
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
        let p = Conv2d {
            in_h: 2,
            mode: Padding::Zeros,
            ..p
        };
        assert!(conv2d(&p, &[0.0; 7], &[0.0; 9], &[0.0], &mut [0.0; 8]).is_err());
    }
}
