//! 2-D max pooling, f32 (ResNet stem, CRN-SPEC §1: 3×3, stride 2, padding 1).
//!
//! - Layout: input `[ch][in_h][in_w]`, output `[ch][out_h][out_w]` with
//!   `out = (in + 2·pad − k) / stride + 1`.
//! - Padding never wins: taps outside the input are skipped (PyTorch pads with −∞), so every
//!   output is the maximum of the in-range taps of its window, visited in increasing (ky, kx).
//!   A window must hold at least one in-range tap (`pad < k`), else the geometry is rejected.
//! - Comparison `v > m`, starting from the first in-range tap: a NaN tap never replaces a
//!   number, and a NaN first tap stays unless a later tap compares greater (it cannot).

use super::check_len;
use crate::error::{Error, Result};

/// Geometry of one max pooling.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaxPool2d {
    /// Channels.
    pub ch: usize,
    /// Input rows.
    pub in_h: usize,
    /// Input columns.
    pub in_w: usize,
    /// Square window size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Padding on every side (skipped taps).
    pub pad: usize,
}

impl MaxPool2d {
    /// Output rows and columns.
    pub const fn out_hw(&self) -> (usize, usize) {
        let s = if self.stride == 0 { 1 } else { self.stride };
        let h = self.in_h.saturating_add(self.pad.saturating_mul(2)).saturating_sub(self.k) / s + 1;
        let w = self.in_w.saturating_add(self.pad.saturating_mul(2)).saturating_sub(self.k) / s + 1;
        (h, w)
    }

    fn validate(&self, input: usize, out: usize) -> Result<()> {
        let bad = Error::ShapeMismatch { expected: self.k, got: self.in_h.min(self.in_w) };
        if self.k == 0
            || self.stride == 0
            || self.pad >= self.k
            || self.in_h == 0
            || self.in_w == 0
            || self.in_h.saturating_add(2 * self.pad) < self.k
            || self.in_w.saturating_add(2 * self.pad) < self.k
        {
            return Err(bad);
        }
        let (oh, ow) = self.out_hw();
        let n_in = self.ch.checked_mul(self.in_h).and_then(|v| v.checked_mul(self.in_w)).ok_or(bad)?;
        let n_out = self.ch.checked_mul(oh).and_then(|v| v.checked_mul(ow)).ok_or(bad)?;
        check_len(n_in, input)?;
        check_len(n_out, out)
    }
}

/// The scalar specification: one output at a time, every tap tested against the input bounds.
pub fn maxpool2d_spec(p: &MaxPool2d, input: &[f32], out: &mut [f32]) -> Result<()> {
    p.validate(input.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    for c in 0..p.ch {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut m: Option<f32> = None;
                for ky in 0..p.k {
                    for kx in 0..p.k {
                        let iy = (oy * p.stride + ky) as isize - p.pad as isize;
                        let ix = (ox * p.stride + kx) as isize - p.pad as isize;
                        if iy < 0 || ix < 0 || iy >= p.in_h as isize || ix >= p.in_w as isize {
                            continue;
                        }
                        let v = input[(c * p.in_h + iy as usize) * p.in_w + ix as usize];
                        m = match m {
                            Some(cur) if v > cur => Some(v),
                            Some(cur) => Some(cur),
                            None => Some(v),
                        };
                    }
                }
                out[(c * oh + oy) * ow + ox] = m.unwrap_or(0.0);
            }
        }
    }
    Ok(())
}

/// The engine's max pooling, byte-identical to [`maxpool2d_spec`] (tested): the window is
/// clipped to the input once per output, so the tap loops need no bounds test. Generic over the
/// element: f32, and i8 for the int8 path (the maximum of int8 values of one tensor's
/// parameters is the int8 value of the maximum, so the output keeps the input's parameters;
/// `docs/int8-contract.md` §14). `T::default()` is only written for an impossible empty window.
pub fn maxpool2d<T: Copy + PartialOrd + Default>(p: &MaxPool2d, input: &[T], out: &mut [T]) -> Result<()> {
    p.validate(input.len(), out.len())?;
    let (oh, ow) = p.out_hw();
    let clip = |o: usize, n: usize| -> (usize, usize) {
        let start = (o * p.stride).saturating_sub(p.pad);
        let end = (o * p.stride + p.k).saturating_sub(p.pad).min(n);
        (start, end)
    };
    let plane_in = p.in_h * p.in_w;
    for (c, out_plane) in out.chunks_exact_mut(oh * ow).enumerate() {
        let src = input
            .get(c * plane_in..(c + 1) * plane_in)
            .ok_or(Error::ShapeMismatch { expected: plane_in, got: input.len() })?;
        for oy in 0..oh {
            let (y0, y1) = clip(oy, p.in_h);
            for ox in 0..ow {
                let (x0, x1) = clip(ox, p.in_w);
                let mut m = T::default();
                let mut first = true;
                for row in src.get(y0 * p.in_w..y1 * p.in_w).unwrap_or(&[]).chunks_exact(p.in_w) {
                    for &v in row.get(x0..x1).unwrap_or(&[]) {
                        if first || v > m {
                            m = v;
                            first = false;
                        }
                    }
                }
                if let Some(o) = out_plane.get_mut(oy * ow + ox) {
                    *o = if first { T::default() } else { m };
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    /// The i8 instance equals the f32 specification on the same values (exactly: every i8 is
    /// an f32), for the stem's geometry and odd sizes.
    #[test]
    fn i8_pooling_equals_the_f32_specification() {
        for (h, w, k, s, pad) in [(9, 7, 3, 2, 1), (8, 8, 3, 2, 1), (5, 11, 2, 2, 0), (3, 3, 3, 1, 2)] {
            let p = MaxPool2d { ch: 3, in_h: h, in_w: w, k, stride: s, pad };
            let x: Vec<i8> = (0..3 * h * w).map(|i| ((i * 73 + 11) % 256) as u8 as i8).collect();
            let xf: Vec<f32> = x.iter().map(|&v| f32::from(v)).collect();
            let (oh, ow) = p.out_hw();
            let mut a = std::vec![0i8; 3 * oh * ow];
            let mut b = std::vec![0f32; 3 * oh * ow];
            maxpool2d(&p, &x, &mut a).unwrap();
            maxpool2d_spec(&p, &xf, &mut b).unwrap();
            let a: Vec<f32> = a.iter().map(|&v| f32::from(v)).collect();
            assert_eq!(a, b, "{p:?}");
        }
    }

    fn lcg(seed: u64, n: usize) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 8.0 - 6.0
            })
            .collect()
    }

    #[test]
    fn engine_matches_spec_on_random_shapes() {
        for (i, &(ch, h, w, k, s, pad)) in [
            (3, 7, 9, 3, 2, 1),
            (2, 8, 8, 3, 2, 1),
            (1, 5, 4, 2, 2, 0),
            (4, 6, 11, 3, 1, 1),
            (2, 1, 1, 3, 2, 1),
        ]
        .iter()
        .enumerate()
        {
            let p = MaxPool2d { ch, in_h: h, in_w: w, k, stride: s, pad };
            let x = lcg(i as u64, ch * h * w);
            let (oh, ow) = p.out_hw();
            let mut a = std::vec![0.0; ch * oh * ow];
            let mut b = std::vec![1.0; ch * oh * ow];
            maxpool2d_spec(&p, &x, &mut a).unwrap();
            maxpool2d(&p, &x, &mut b).unwrap();
            assert_eq!(
                a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }

    #[test]
    fn padding_never_wins() {
        // All-negative input: a zero pad would win at the borders.
        let p = MaxPool2d { ch: 1, in_h: 4, in_w: 4, k: 3, stride: 2, pad: 1 };
        let x: Vec<f32> = (0..16).map(|i| -1.0 - i as f32).collect();
        let mut out = [0.0; 4];
        maxpool2d(&p, &x, &mut out).unwrap();
        assert_eq!(out, [-1.0, -2.0, -5.0, -6.0]);
    }

    #[test]
    fn bad_geometry_is_an_error() {
        let p = MaxPool2d { ch: 1, in_h: 4, in_w: 4, k: 3, stride: 2, pad: 3 };
        assert!(maxpool2d(&p, &[0.0; 16], &mut [0.0; 16]).is_err());
        let p = MaxPool2d { ch: 1, in_h: 4, in_w: 4, k: 3, stride: 2, pad: 1 };
        assert!(maxpool2d(&p, &[0.0; 15], &mut [0.0; 4]).is_err());
    }
}
