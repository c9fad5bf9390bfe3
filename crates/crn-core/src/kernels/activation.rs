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

/// Softmax of one contiguous vector in place (MFA attention weights, one head's M·K logits):
/// `max` over the entries, `e_i = expf(x_i − max)`, `sum = Σ e_i` from +0.0 in increasing i,
/// `x_i = e_i / sum`. An empty slice is left alone.
pub fn softmax_inplace(x: &mut [f32]) {
    let mut max = f32::NEG_INFINITY;
    for &v in x.iter() {
        if v > max {
            max = v;
        }
    }
    let mut sum = 0.0f32;
    for v in x.iter_mut() {
        let e = libm::expf(*v - max);
        *v = e;
        sum += e;
    }
    for v in x.iter_mut() {
        *v /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_over_eight_hand_worked() {
        // Logits ln(1..=8): weights k / 36; a constant shift changes nothing.
        let mut x: [f32; 8] = core::array::from_fn(|k| ((k + 1) as f32).ln() + 50.0);
        softmax_inplace(&mut x);
        for (k, v) in x.iter().enumerate() {
            assert!((v - (k + 1) as f32 / 36.0).abs() < 1e-6, "{x:?}");
        }
        // Exact order: max subtracted first, sum in increasing index, one division each.
        let l = [0.5f32, -1.0, 2.0, 0.0, 1.0, -3.0, 0.25, 2.0];
        let mut y = l;
        softmax_inplace(&mut y);
        let e: [f32; 8] = core::array::from_fn(|k| libm::expf(l[k] - 2.0));
        let mut sum = 0.0f32;
        for v in e {
            sum += v;
        }
        for k in 0..8 {
            assert_eq!(y[k].to_bits(), (e[k] / sum).to_bits());
        }
        assert_eq!(y[2], y[7]);
        // Same as the per-pixel channel softmax with one pixel.
        let mut z = l;
        softmax_channels_inplace(&mut z, 8, 1).unwrap();
        assert_eq!(y, z);
    }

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
