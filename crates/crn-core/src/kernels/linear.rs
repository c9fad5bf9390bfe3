//! Fully connected layer, f32: `y[o] = act(bias[o] + Σ_i w[o][i]·x[i])`, weight `[out][in]`,
//! summed in increasing i, no fused multiply-add.

use super::{check_len, Activation};
use crate::error::Result;

/// `y = act(W·x + b)` for one input vector.
pub fn linear(x: &[f32], weight: &[f32], bias: &[f32], act: Activation, y: &mut [f32]) -> Result<()> {
    let (n_in, n_out) = (x.len(), y.len());
    check_len(n_in * n_out, weight.len())?;
    check_len(n_out, bias.len())?;
    for (o, out) in y.iter_mut().enumerate() {
        let row = &weight[o * n_in..(o + 1) * n_in];
        let mut acc = bias[o];
        for (&w, &v) in row.iter().zip(x) {
            acc += w * v;
        }
        *out = act.apply(acc);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
