//! LayerNorm over the features of one position, f32 (CRN-SPEC §5, §10).
//!
//! For a vector x of n features (n ≥ 1), γ, β of n values and eps:
//! 1. `sum = Σ_i x[i]` from +0.0 in increasing i; `mean = sum / n` (n as f32);
//! 2. `d_i = x[i] − mean`; `sq = Σ_i d_i·d_i` from +0.0 in increasing i; `var = sq / n`
//!    (biased, as PyTorch; two passes, so no cancellation of E\[x²\] − mean²);
//! 3. `rstd = 1 / sqrtf(var + eps)` (libm);
//! 4. `y[i] = (d_i·rstd)·γ[i] + β[i]`.
//!
//! Every step is one f32 operation, no fused multiply-add. An all-zero vector gives mean 0,
//! var 0, rstd = 1/sqrt(eps) and `y = 0·rstd·γ + β = β`: an empty BEV cell becomes β.
//!
//! [`layer_norm`] normalises one contiguous vector; [`layer_norm_cols`] normalises every
//! column of a feature-major block `x[i][t]` (n features × `cols` positions) with the same
//! per-element operation order, so both give identical bits (tested).

use super::{check_len, Elem};
use crate::error::{Error, Result};

/// LayerNorm of the contiguous vector `x` into `y` (same length as `gamma`, `beta`).
pub fn layer_norm<W: Elem>(x: &[f32], gamma: &[W], beta: &[W], eps: f32, y: &mut [f32]) -> Result<()> {
    let n = x.len();
    if n == 0 {
        return Err(Error::ShapeMismatch { expected: 1, got: 0 });
    }
    check_len(n, gamma.len())?;
    check_len(n, beta.len())?;
    check_len(n, y.len())?;
    let nf = n as f32;
    let mut sum = 0.0f32;
    for &v in x {
        sum += v;
    }
    let mean = sum / nf;
    let mut sq = 0.0f32;
    for &v in x {
        let d = v - mean;
        sq += d * d;
    }
    let rstd = 1.0 / libm::sqrtf(sq / nf + eps);
    for (((o, &v), &g), &b) in y.iter_mut().zip(x).zip(gamma).zip(beta) {
        *o = (v - mean) * rstd * g.f32() + b.f32();
    }
    Ok(())
}

/// In-place LayerNorm of each of the `cols` columns of the feature-major block `x`
/// (`x[i·cols + t]`, i < n = `gamma.len()`). `stats` is scratch of at least 2·`cols` values.
pub fn layer_norm_cols<W: Elem>(
    x: &mut [f32],
    cols: usize,
    gamma: &[W],
    beta: &[W],
    eps: f32,
    stats: &mut [f32],
) -> Result<()> {
    let n = gamma.len();
    if n == 0 || cols == 0 {
        return Err(Error::ShapeMismatch { expected: 1, got: 0 });
    }
    check_len(n, beta.len())?;
    check_len(n * cols, x.len())?;
    let (mean, sq) = stats
        .get_mut(..2 * cols)
        .ok_or(Error::ShapeMismatch { expected: 2 * cols, got: 0 })?
        .split_at_mut(cols);
    let nf = n as f32;
    mean.fill(0.0);
    for row in x.chunks_exact(cols) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v;
        }
    }
    for m in mean.iter_mut() {
        *m /= nf;
    }
    sq.fill(0.0);
    for row in x.chunks_exact(cols) {
        for ((s, &m), &v) in sq.iter_mut().zip(mean.iter()).zip(row) {
            let d = v - m;
            *s += d * d;
        }
    }
    // sq becomes rstd.
    for s in sq.iter_mut() {
        *s = 1.0 / libm::sqrtf(*s / nf + eps);
    }
    for ((row, &g), &b) in x.chunks_exact_mut(cols).zip(gamma).zip(beta) {
        let (g, b) = (g.f32(), b.f32());
        for ((v, &m), &r) in row.iter_mut().zip(mean.iter()).zip(sq.iter()) {
            *v = (*v - m) * r * g + b;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    #[test]
    fn hand_worked() {
        // x = (1, 2, 3, 6): mean 3, deviations (−2, −1, 0, 3), var (4 + 1 + 0 + 9)/4 = 3.5.
        let x = [1.0f32, 2.0, 3.0, 6.0];
        let g = [1.0f32, 2.0, 1.0, 0.5];
        let b = [0.0f32, 0.0, 0.25, -1.0];
        let mut y = [0.0f32; 4];
        layer_norm(&x, &g, &b, 1e-5, &mut y).unwrap();
        let r = 1.0 / (3.5f64 + 1e-5).sqrt();
        let want = [-2.0 * r, -r * 2.0, 0.25, 3.0 * r * 0.5 - 1.0];
        for (a, w) in y.iter().zip(want) {
            assert!((*a as f64 - w).abs() < 1e-6, "{y:?} vs {want:?}");
        }
        // Exact f32 operation order.
        let rstd = 1.0f32 / libm::sqrtf(14.0f32 / 4.0 + 1e-5);
        assert_eq!(y[0].to_bits(), ((1.0f32 - 3.0) * rstd * 1.0 + 0.0).to_bits());
        assert_eq!(y[3].to_bits(), ((6.0f32 - 3.0) * rstd * 0.5 + -1.0).to_bits());
    }

    #[test]
    fn all_zero_cell_gives_beta() {
        let x = [0.0f32; 5];
        let g = [3.0f32, -2.0, 1.0, 7.0, 0.5];
        let b = [0.1f32, -0.2, 0.3, 0.0, 9.0];
        let mut y = [1.0f32; 5];
        layer_norm(&x, &g, &b, 1e-5, &mut y).unwrap();
        assert_eq!(y, b);
        let mut cols = [0.0f32; 10];
        let mut stats = [0.0f32; 4];
        layer_norm_cols(&mut cols, 2, &g, &b, 1e-5, &mut stats).unwrap();
        assert_eq!(cols, [0.1, 0.1, -0.2, -0.2, 0.3, 0.3, 0.0, 0.0, 9.0, 9.0]);
    }

    #[test]
    fn columns_match_the_vector_form_bit_for_bit() {
        let (n, cols) = (80, 7);
        let mut s = 0x1234_5678u32;
        let mut next = || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 * 8.0 - 3.0
        };
        let x: Vec<f32> = (0..n * cols).map(|_| next()).collect();
        let g: Vec<f32> = (0..n).map(|_| next()).collect();
        let b: Vec<f32> = (0..n).map(|_| next()).collect();
        let mut block = x.clone();
        let mut stats = std::vec![0.0f32; 2 * cols];
        layer_norm_cols(&mut block, cols, &g, &b, 1e-5, &mut stats).unwrap();
        for t in 0..cols {
            let v: Vec<f32> = (0..n).map(|i| x[i * cols + t]).collect();
            let mut y = std::vec![0.0f32; n];
            layer_norm(&v, &g, &b, 1e-5, &mut y).unwrap();
            for i in 0..n {
                assert_eq!(y[i].to_bits(), block[i * cols + t].to_bits());
            }
        }
        assert!(layer_norm::<f32>(&[], &[], &[], 1e-5, &mut []).is_err());
        assert!(layer_norm_cols(&mut block, cols, &g, &b, 1e-5, &mut stats[..3]).is_err());
    }
}
