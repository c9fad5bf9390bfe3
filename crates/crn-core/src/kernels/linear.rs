//! Fully connected layer, f32: `y[o] = act(bias[o] + Σ_i w[o][i]·x[i])`, weight `[out][in]`,
//! summed in increasing i, no fused multiply-add.
//!
//! [`linear`] is the scalar specification for one vector. [`linear_cols`] applies the same layer
//! to every column of a feature-major block (`x[i·cols + t]`, one position per column) and
//! writes `y[o·cols + t]`; each output element receives the same terms in the same order as
//! [`linear`] on that column (bias, then increasing i), so the bits are identical (tested),
//! while the loop over columns is contiguous and vectorises.

use super::{check_len, Activation, Elem};
use crate::error::Result;

/// `y = act(W·x + b)` for one input vector.
pub fn linear<W: Elem>(x: &[f32], weight: &[W], bias: &[W], act: Activation, y: &mut [f32]) -> Result<()> {
    let (n_in, n_out) = (x.len(), y.len());
    check_len(n_in * n_out, weight.len())?;
    check_len(n_out, bias.len())?;
    for (o, out) in y.iter_mut().enumerate() {
        let row = &weight[o * n_in..(o + 1) * n_in];
        let mut acc = bias[o].f32();
        for (&w, &v) in row.iter().zip(x) {
            acc += w.f32() * v;
        }
        *out = act.apply(acc);
    }
    Ok(())
}

/// `y[·][t] = act(W·x[·][t] + b)` for each of the `cols` columns of the feature-major block `x`
/// (`in · cols` values; `in = weight.len() / bias.len()`), into `y` (`out · cols`).
pub fn linear_cols<W: Elem>(
    x: &[f32],
    cols: usize,
    weight: &[W],
    bias: &[W],
    act: Activation,
    y: &mut [f32],
) -> Result<()> {
    let n_out = bias.len();
    if n_out == 0 || cols == 0 || weight.len() % n_out != 0 {
        return Err(crate::error::Error::ShapeMismatch { expected: n_out.max(1), got: weight.len() });
    }
    let n_in = weight.len() / n_out;
    check_len(n_in * cols, x.len())?;
    check_len(n_out * cols, y.len())?;
    for ((out_row, w_row), &b) in y.chunks_exact_mut(cols).zip(weight.chunks_exact(n_in)).zip(bias) {
        out_row.fill(b.f32());
        for (&w, x_row) in w_row.iter().zip(x.chunks_exact(cols)) {
            let w = w.f32();
            for (acc, &v) in out_row.iter_mut().zip(x_row) {
                *acc += w * v;
            }
        }
        if act == Activation::Relu {
            for v in out_row.iter_mut() {
                *v = act.apply(*v);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    #[test]
    fn columns_match_the_vector_form_bit_for_bit() {
        let (n_in, n_out, cols) = (37, 11, 9);
        let mut s = 7u32;
        let mut next = || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        };
        let x: Vec<f32> = (0..n_in * cols).map(|_| next()).collect();
        let w: Vec<f32> = (0..n_in * n_out).map(|_| next()).collect();
        let b: Vec<f32> = (0..n_out).map(|_| next()).collect();
        for act in [Activation::None, Activation::Relu] {
            let mut y = std::vec![0.0f32; n_out * cols];
            linear_cols(&x, cols, &w, &b, act, &mut y).unwrap();
            for t in 0..cols {
                let col: Vec<f32> = (0..n_in).map(|i| x[i * cols + t]).collect();
                let mut v = std::vec![0.0f32; n_out];
                linear(&col, &w, &b, act, &mut v).unwrap();
                for o in 0..n_out {
                    assert_eq!(v[o].to_bits(), y[o * cols + t].to_bits());
                }
            }
        }
        let mut y = std::vec![0.0f32; n_out * cols];
        assert!(linear_cols(&x[1..], cols, &w, &b, Activation::None, &mut y).is_err());
        assert!(linear_cols(&x, cols, &w[1..], &b, Activation::None, &mut y).is_err());
    }

    #[test]
    fn hand_worked() {
        let mut y = [0.0; 2];
        linear(&[1.0, 2.0, 3.0], &[1.0, 0.0, -1.0, 0.5, 0.5, 0.5], &[0.25, -4.0], Activation::Relu, &mut y)
            .unwrap();
        assert_eq!(y, [0.0, 0.0]);
        linear(&[1.0, 2.0, 3.0], &[1.0, 0.0, -1.0, 0.5, 0.5, 0.5], &[0.25, -4.0], Activation::None, &mut y)
            .unwrap();
        assert_eq!(y, [-1.75, -1.0]);
        assert!(linear(&[1.0], &[1.0, 2.0], &[0.0], Activation::None, &mut y).is_err());
    }
}
