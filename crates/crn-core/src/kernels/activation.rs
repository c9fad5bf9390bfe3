//! Element-wise and per-pixel non-linearities, f32 with libm.

use super::check_len;
use crate::error::Result;

/// Logistic sigmoid `1 / (1 + exp(−x))` in place (`libm::expf`).
pub fn sigmoid_inplace(x: &mut [f32]) {
    for v in x {
        *v = 1.0 / (1.0 + libm::expf(-*v));
    }
}

/// `x = max(x + residual, 0)` in place (BasicBlock identity add then ReLU).
pub fn add_relu_inplace(x: &mut [f32], residual: &[f32]) -> Result<()> {
    check_len(x.len(), residual.len())?;
    for (v, &r) in x.iter_mut().zip(residual) {
        let s = *v + r;
        *v = if s > 0.0 { s } else { 0.0 };
    }
    Ok(())
}

/// Softmax over the channel axis of a CHW tensor, per pixel, in place:
/// `exp(x_c − max_c x) / Σ_c exp(x_c − max_c x)`, the sum taken in increasing c, then one
/// division per element. `x.len()` must be `channels · pixels`.
pub fn softmax_channels_inplace(x: &mut [f32], channels: usize, pixels: usize) -> Result<()> {
    check_len(channels * pixels, x.len())?;
    for p in 0..pixels {
        let mut max = f32::NEG_INFINITY;
        for c in 0..channels {
            let v = x[c * pixels + p];
            if v > max {
                max = v;
            }
        }
        let mut sum = 0.0f32;
        for c in 0..channels {
            let e = libm::expf(x[c * pixels + p] - max);
            x[c * pixels + p] = e;
            sum += e;
        }
        for c in 0..channels {
            x[c * pixels + p] /= sum;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_hand_worked() {
        // Two pixels, three channels; pixel 0 logits (0, ln 2, ln 3) → (1/6, 2/6, 3/6).
        let mut x = [0.0, 5.0, 2f32.ln(), 5.0, 3f32.ln(), 5.0];
        softmax_channels_inplace(&mut x, 3, 2).unwrap();
        assert!(
            (x[0] - 1.0 / 6.0).abs() < 1e-7 && (x[2] - 2.0 / 6.0).abs() < 1e-7 && (x[4] - 0.5).abs() < 1e-7
        );
        assert!((x[1] - 1.0 / 3.0).abs() < 1e-7);
        // Large logits do not overflow thanks to the max subtraction.
        let mut y = [1000.0, 1000.0];
        softmax_channels_inplace(&mut y, 2, 1).unwrap();
        assert_eq!(y, [0.5, 0.5]);
    }

    #[test]
    fn sigmoid_and_add_relu() {
        let mut x = [0.0, -4.595];
        sigmoid_inplace(&mut x);
        assert_eq!(x[0], 0.5);
        assert!((x[1] - 0.01).abs() < 1e-4);
        let mut a = [1.0, -2.0];
        add_relu_inplace(&mut a, &[0.5, 1.0]).unwrap();
        assert_eq!(a, [1.5, 0.0]);
    }
}
