//! 2-D transposed convolution with kernel = stride = `k` and no padding, f32 (SECONDFPN
//! upsampling branches).
//!
//! - Layout: input `[in_ch][in_h][in_w]`, weight `[in_ch][out_ch][k][k]` (PyTorch IOHW), bias
//!   `[out_ch]`, output `[out_ch][out_h][out_w]` with `out_h ≤ in_h·k`, `out_w ≤ in_w·k`
//!   (rows / columns past `out_h` / `out_w` are cropped: odd D in the range family).
//! - Because kernel = stride, each output element has exactly one source pixel:
//!   `out[o][y·k+a][x·k+b] = bias[o] + Σ_i in[i][y][x]·w[i][o][a][b]`, summed in increasing i,
//!   f32, no fused multiply-add.

use super::{check_len, Activation, Elem};
use crate::error::{Error, Result};

/// Geometry of one transposed convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose2d {
    /// Input channels.
    pub in_ch: usize,
    /// Input rows.
    pub in_h: usize,
    /// Input columns.
    pub in_w: usize,
    /// Output channels.
    pub out_ch: usize,
    /// Kernel size = stride.
    pub k: usize,
    /// Output rows (≤ in_h·k).
    pub out_h: usize,
    /// Output columns (≤ in_w·k).
    pub out_w: usize,
    /// Fused activation.
    pub act: Activation,
}

impl ConvTranspose2d {
    fn validate(&self, input: usize, weight: usize, bias: usize, out: usize) -> Result<()> {
        if self.k == 0 || self.out_h > self.in_h * self.k || self.out_w > self.in_w * self.k {
            return Err(Error::ShapeMismatch { expected: self.in_h * self.k, got: self.out_h });
        }
        check_len(self.in_ch * self.in_h * self.in_w, input)?;
        check_len(self.in_ch * self.out_ch * self.k * self.k, weight)?;
        check_len(self.out_ch, bias)?;
        check_len(self.out_ch * self.out_h * self.out_w, out)
    }
}

/// The scalar specification. The input elements are read as f32 exactly (f32, or 2-byte f16).
pub fn conv_transpose2d_spec<W: Elem, I: Elem>(
    p: &ConvTranspose2d,
    input: &[I],
    weight: &[W],
    bias: &[W],
    out: &mut [f32],
) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let k = p.k;
    for o in 0..p.out_ch {
        for oy in 0..p.out_h {
            for ox in 0..p.out_w {
                let (y, a, x, b) = (oy / k, oy % k, ox / k, ox % k);
                let mut acc = bias[o].f32();
                for i in 0..p.in_ch {
                    acc += input[(i * p.in_h + y) * p.in_w + x].f32()
                        * weight[((i * p.out_ch + o) * k + a) * k + b].f32();
                }
                out[(o * p.out_h + oy) * p.out_w + ox] = p.act.apply(acc);
            }
        }
    }
    Ok(())
}

/// The engine's transposed convolution (same order per element as the specification, with the
/// input channel loop outside so rows are contiguous).
pub fn conv_transpose2d<W: Elem, I: Elem>(
    p: &ConvTranspose2d,
    input: &[I],
    weight: &[W],
    bias: &[W],
    out: &mut [f32],
) -> Result<()> {
    p.validate(input.len(), weight.len(), bias.len(), out.len())?;
    let k = p.k;
    let plane_out = p.out_h * p.out_w;
    for (o, plane) in out.chunks_exact_mut(plane_out).enumerate() {
        plane.fill(bias[o].f32());
        for i in 0..p.in_ch {
            let in_plane = &input[i * p.in_h * p.in_w..(i + 1) * p.in_h * p.in_w];
            let wk = &weight[(i * p.out_ch + o) * k * k..(i * p.out_ch + o + 1) * k * k];
            for oy in 0..p.out_h {
                let (y, a) = (oy / k, oy % k);
                let in_row = &in_plane[y * p.in_w..(y + 1) * p.in_w];
                let out_row = &mut plane[oy * p.out_w..(oy + 1) * p.out_w];
                for (ox, v) in out_row.iter_mut().enumerate() {
                    *v += in_row[ox / k].f32() * wk[a * k + ox % k].f32();
                }
            }
        }
        if p.act == Activation::Relu {
            for v in plane.iter_mut() {
                *v = Activation::Relu.apply(*v);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_worked_k2() {
        // 1 → 1 channel, 1×2 input [1, 2], kernel [[1, 2], [3, 4]], bias 0.5.
        let p = ConvTranspose2d {
            in_ch: 1,
            in_h: 1,
            in_w: 2,
            out_ch: 1,
            k: 2,
            out_h: 2,
            out_w: 4,
            act: Activation::None,
        };
        let mut out = [0.0; 8];
        conv_transpose2d(&p, &[1.0, 2.0], &[1.0, 2.0, 3.0, 4.0], &[0.5], &mut out).unwrap();
        assert_eq!(out, [1.5, 2.5, 2.5, 4.5, 3.5, 4.5, 6.5, 8.5]);
        // Cropped to one row.
        let p = ConvTranspose2d { out_h: 1, ..p };
        let mut out = [0.0; 4];
        conv_transpose2d(&p, &[1.0, 2.0], &[1.0, 2.0, 3.0, 4.0], &[0.5], &mut out).unwrap();
        assert_eq!(out, [1.5, 2.5, 2.5, 4.5]);
    }

    #[test]
    fn fast_equals_spec_bytes() {
        let mut seed = 3u64;
        let mut r = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let p = ConvTranspose2d {
            in_ch: 5,
            in_h: 3,
            in_w: 4,
            out_ch: 3,
            k: 2,
            out_h: 5,
            out_w: 8,
            act: Activation::Relu,
        };
        let input: std::vec::Vec<f32> = (0..60).map(|_| r()).collect();
        let w: std::vec::Vec<f32> = (0..60).map(|_| r()).collect();
        let b: std::vec::Vec<f32> = (0..3).map(|_| r()).collect();
        let mut a = std::vec![0.0; 120];
        let mut s = a.clone();
        conv_transpose2d(&p, &input, &w, &b, &mut a).unwrap();
        conv_transpose2d_spec(&p, &input, &w, &b, &mut s).unwrap();
        assert!(a.iter().zip(&s).all(|(x, y)| x.to_bits() == y.to_bits()));
        // 2-byte f16 input: the same bits as the specification on the widened values.
        let h: std::vec::Vec<half::f16> = input.iter().map(|&v| half::f16::from_f32(v)).collect();
        let wide: std::vec::Vec<f32> = h.iter().map(|v| v.to_f32()).collect();
        conv_transpose2d(&p, &h, &w, &b, &mut a).unwrap();
        conv_transpose2d_spec(&p, &wide, &w, &b, &mut s).unwrap();
        assert!(a.iter().zip(&s).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(conv_transpose2d(&ConvTranspose2d { out_h: 7, ..p }, &input, &w, &b, &mut a).is_err());
    }
}
