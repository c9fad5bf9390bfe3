//! f64 building blocks: convolution, transposed convolution, batch norm, activations, softmax.
//!
//! Layouts: feature maps CHW, conv weights OIHW, transposed-conv weights IOHW, linear (out, in).

/// Source index of padded position `i` (may be negative) in a length-`n` axis with PyTorch
/// `reflect` semantics (edge not repeated: −1 → 1, n → n − 2). Requires `pad < n`.
fn reflect_index(i: isize, n: usize) -> usize {
    let n = n as isize;
    let r = if i < 0 {
        -i
    } else if i >= n {
        2 * (n - 1) - i
    } else {
        i
    };
    r as usize
}

/// 2-D convolution, square kernel `k`, equal stride and padding on both axes.
///
/// `input` is (c_in, h, w), `weight` (c_out, c_in, k, k), `bias` (c_out). Padding is zero or,
/// with `reflect`, PyTorch `padding_mode='reflect'` (needs `pad < h` and `pad < w`). Output size
/// `floor((n + 2·pad − k)/stride) + 1` per axis. Returns (output, oh, ow).
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    input: &[f64],
    c_in: usize,
    h: usize,
    w: usize,
    weight: &[f64],
    bias: Option<&[f64]>,
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
    reflect: bool,
) -> (Vec<f64>, usize, usize) {
    assert_eq!(input.len(), c_in * h * w, "conv2d: input size");
    assert_eq!(weight.len(), c_out * c_in * k * k, "conv2d: weight size");
    assert!(stride > 0 && k > 0, "conv2d: zero stride or kernel");
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    assert!(hp >= k && wp >= k, "conv2d: kernel larger than padded input");
    if reflect {
        assert!(pad < h && pad < w, "conv2d: reflect padding needs pad < size");
    }
    let mut padded = vec![0.0; c_in * hp * wp];
    for i in 0..c_in {
        for y in 0..hp {
            let sy = y as isize - pad as isize;
            let sy = if reflect {
                reflect_index(sy, h)
            } else if sy < 0 || sy >= h as isize {
                continue;
            } else {
                sy as usize
            };
            for x in 0..wp {
                let sx = x as isize - pad as isize;
                let sx = if reflect {
                    reflect_index(sx, w)
                } else if sx < 0 || sx >= w as isize {
                    continue;
                } else {
                    sx as usize
                };
                padded[(i * hp + y) * wp + x] = input[(i * h + sy) * w + sx];
            }
        }
    }
    let (oh, ow) = ((hp - k) / stride + 1, (wp - k) / stride + 1);
    let mut out = vec![0.0; c_out * oh * ow];
    for o in 0..c_out {
        let plane = &mut out[o * oh * ow..(o + 1) * oh * ow];
        if let Some(b) = bias {
            plane.iter_mut().for_each(|v| *v = b[o]);
        }
        for i in 0..c_in {
            for ky in 0..k {
                for kx in 0..k {
                    let wv = weight[((o * c_in + i) * k + ky) * k + kx];
                    for oy in 0..oh {
                        let row = &padded[(i * hp + oy * stride + ky) * wp..][..wp];
                        let orow = &mut plane[oy * ow..(oy + 1) * ow];
                        if stride == 1 {
                            for (ov, iv) in orow.iter_mut().zip(&row[kx..kx + ow]) {
                                *ov += wv * iv;
                            }
                        } else {
                            for (ox, ov) in orow.iter_mut().enumerate() {
                                *ov += wv * row[ox * stride + kx];
                            }
                        }
                    }
                }
            }
        }
    }
    (out, oh, ow)
}

/// Transposed 2-D convolution without padding, square kernel `k`, stride `stride`:
/// `out[o][y·s + a][x·s + b] += in[i][y][x] · weight[i][o][a][b]`, output
/// `((h − 1)·s + k, (w − 1)·s + k)`. `weight` is (c_in, c_out, k, k). Returns (output, oh, ow).
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d(
    input: &[f64],
    c_in: usize,
    h: usize,
    w: usize,
    weight: &[f64],
    bias: Option<&[f64]>,
    c_out: usize,
    k: usize,
    stride: usize,
) -> (Vec<f64>, usize, usize) {
    assert_eq!(input.len(), c_in * h * w, "conv_transpose2d: input size");
    assert_eq!(weight.len(), c_in * c_out * k * k, "conv_transpose2d: weight size");
    assert!(h > 0 && w > 0 && k > 0 && stride > 0, "conv_transpose2d: empty shape");
    let (oh, ow) = ((h - 1) * stride + k, (w - 1) * stride + k);
    let mut out = vec![0.0; c_out * oh * ow];
    if let Some(b) = bias {
        for o in 0..c_out {
            out[o * oh * ow..(o + 1) * oh * ow].iter_mut().for_each(|v| *v = b[o]);
        }
    }
    for i in 0..c_in {
        for o in 0..c_out {
            for a in 0..k {
                for b in 0..k {
                    let wv = weight[((i * c_out + o) * k + a) * k + b];
                    for y in 0..h {
                        for x in 0..w {
                            out[(o * oh + y * stride + a) * ow + x * stride + b] +=
                                input[(i * h + y) * w + x] * wv;
                        }
                    }
                }
            }
        }
    }
    (out, oh, ow)
}

/// Inference batch norm in place on a (channels, plane) tensor:
/// `(x − mean)/sqrt(var + eps)·γ + β`.
#[allow(clippy::too_many_arguments)]
pub fn batch_norm(
    x: &mut [f64],
    channels: usize,
    plane: usize,
    gamma: &[f64],
    beta: &[f64],
    mean: &[f64],
    var: &[f64],
    eps: f64,
) {
    assert_eq!(x.len(), channels * plane, "batch_norm: size");
    for c in 0..channels {
        let sd = (var[c] + eps).sqrt();
        for v in &mut x[c * plane..(c + 1) * plane] {
            *v = (*v - mean[c]) / sd * gamma[c] + beta[c];
        }
    }
}

/// ReLU in place.
pub fn relu(x: &mut [f64]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Logistic sigmoid in place.
pub fn sigmoid(x: &mut [f64]) {
    for v in x {
        *v = 1.0 / (1.0 + (-*v).exp());
    }
}

/// Softmax over the channel axis of a (channels, plane) tensor, in place:
/// `exp(l − max) / Σ exp(l − max)` per plane position.
pub fn softmax_channels(x: &mut [f64], channels: usize, plane: usize) {
    assert_eq!(x.len(), channels * plane, "softmax_channels: size");
    for p in 0..plane {
        let max = (0..channels).map(|c| x[c * plane + p]).fold(f64::NEG_INFINITY, f64::max);
        let mut sum = 0.0;
        for c in 0..channels {
            let e = (x[c * plane + p] - max).exp();
            x[c * plane + p] = e;
            sum += e;
        }
        for c in 0..channels {
            x[c * plane + p] /= sum;
        }
    }
}

/// Linear layer `y = W·x (+ b)`, `weight` (out, in).
pub fn linear(input: &[f64], weight: &[f64], bias: Option<&[f64]>, out: usize) -> Vec<f64> {
    let n = input.len();
    assert_eq!(weight.len(), out * n, "linear: weight size");
    (0..out)
        .map(|o| {
            let b = bias.map_or(0.0, |b| b[o]);
            b + weight[o * n..(o + 1) * n].iter().zip(input).map(|(w, x)| w * x).sum::<f64>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 3×3 input 1..9, a 3×3 kernel that is 1 only at the top-left tap (reads (y−1, x−1)).
    /// Zero padding: out[y][x] = in[y−1][x−1] or 0. Reflect: index −1 reads index 1.
    #[test]
    fn conv3x3_reflect_vs_zero_by_hand() {
        let input: Vec<f64> = (1..=9).map(f64::from).collect();
        // in = [[1,2,3],[4,5,6],[7,8,9]]
        let mut k = vec![0.0; 9];
        k[0] = 1.0;
        let (zero, oh, ow) = conv2d(&input, 1, 3, 3, &k, None, 1, 3, 1, 1, false);
        assert_eq!((oh, ow), (3, 3));
        assert_eq!(zero, vec![0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 0.0, 4.0, 5.0]);
        let (refl, _, _) = conv2d(&input, 1, 3, 3, &k, None, 1, 3, 1, 1, true);
        // Padded row −1 = row 1, column −1 = column 1: out[0][0] = in[1][1] = 5,
        // out[0][1] = in[1][0] = 4, out[0][2] = in[1][1] = 5, out[1][0] = in[0][1] = 2, ...
        assert_eq!(refl, vec![5.0, 4.0, 5.0, 2.0, 1.0, 2.0, 5.0, 4.0, 5.0]);

        // Bottom-right tap reads (y+1, x+1); reflect index 3 → 1.
        let mut k = vec![0.0; 9];
        k[8] = 1.0;
        let (refl, _, _) = conv2d(&input, 1, 3, 3, &k, None, 1, 3, 1, 1, true);
        assert_eq!(refl, vec![5.0, 6.0, 5.0, 8.0, 9.0, 8.0, 5.0, 6.0, 5.0]);
        let (zero, _, _) = conv2d(&input, 1, 3, 3, &k, Some(&[0.5]), 1, 3, 1, 1, false);
        assert_eq!(zero, vec![5.5, 6.5, 0.5, 8.5, 9.5, 0.5, 0.5, 0.5, 0.5]);

        // All-ones kernel with reflect: out[0][0] = sum over rows (1,0,1) × cols (1,0,1)
        // = [5,4,5] + [2,1,2] + [5,4,5] = 33.
        let ones = vec![1.0; 9];
        let (refl, _, _) = conv2d(&input, 1, 3, 3, &ones, None, 1, 3, 1, 1, true);
        assert_eq!(refl[0], 33.0);
        let (zero, _, _) = conv2d(&input, 1, 3, 3, &ones, None, 1, 3, 1, 1, false);
        assert_eq!(zero[0], 1.0 + 2.0 + 4.0 + 5.0);
        assert_eq!(zero[4], 45.0);
    }

    #[test]
    fn stride2_sizes_and_values() {
        // n → floor((n + 2 − 3)/2) + 1 = ceil(n/2).
        for (n, expect) in [(3, 2), (4, 2), (5, 3), (35, 18), (140, 70)] {
            let input = vec![1.0; n * 2];
            let (_, oh, ow) = conv2d(&input, 1, n, 2, &[1.0; 9], None, 1, 3, 2, 1, true);
            assert_eq!((oh, ow), (expect, 1), "n = {n}");
        }
        // 1-D check on a 1×5 row with centre tap 1: stride 2 picks columns 0, 2, 4.
        let input = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
        let mut k = vec![0.0; 9];
        k[4] = 1.0;
        let (out, oh, ow) = conv2d(&input, 1, 2, 5, &k, None, 1, 3, 2, 1, false);
        assert_eq!((oh, ow), (1, 3));
        assert_eq!(out, vec![1.0, 3.0, 5.0]);
        // Two input channels, two output channels, 1×1 kernel.
        let input = [1.0, 2.0, 10.0, 20.0];
        let (out, _, _) =
            conv2d(&input, 2, 1, 2, &[1.0, 2.0, -1.0, 0.5], Some(&[0.0, 1.0]), 2, 1, 1, 0, false);
        assert_eq!(out, vec![21.0, 42.0, 5.0, 9.0]);
    }

    #[test]
    fn transposed_conv_k2_s2_by_hand() {
        // in (1 ch, 1×2) = [1, 2]; weight (1, 2, 2, 2): channel 0 = [[1,2],[3,4]], channel 1 = −ch0.
        let w = [1.0, 2.0, 3.0, 4.0, -1.0, -2.0, -3.0, -4.0];
        let (out, oh, ow) = conv_transpose2d(&[1.0, 2.0], 1, 1, 2, &w, None, 2, 2, 2);
        assert_eq!((oh, ow), (2, 4));
        assert_eq!(&out[..8], &[1.0, 2.0, 2.0, 4.0, 3.0, 4.0, 6.0, 8.0]);
        assert_eq!(&out[8..], &[-1.0, -2.0, -2.0, -4.0, -3.0, -4.0, -6.0, -8.0]);
        // Two input channels sum: in = [[1]], [[10]], weight ones for ch0 and twos for ch1.
        let w = [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0];
        let (out, _, _) = conv_transpose2d(&[1.0, 10.0], 2, 1, 1, &w, Some(&[0.5]), 1, 2, 2);
        assert_eq!(out, vec![21.5; 4]);
    }

    #[test]
    fn bn_softmax_sigmoid_by_hand() {
        let mut x = vec![1.0, 3.0, -2.0, 0.0];
        batch_norm(&mut x, 2, 2, &[2.0, 1.0], &[0.5, -1.0], &[1.0, 0.0], &[3.0, 0.0], 1.0);
        // ch0: (x − 1)/2·2 + 0.5; ch1: x/1·1 − 1.
        assert_eq!(x, vec![0.5, 2.5, -3.0, -1.0]);
        relu(&mut x);
        assert_eq!(x, vec![0.5, 2.5, 0.0, 0.0]);
        let mut s = vec![0.0, 1000.0, 2f64.ln(), 1000.0];
        softmax_channels(&mut s, 2, 2);
        assert!((s[0] - 1.0 / 3.0).abs() < 1e-15 && (s[2] - 2.0 / 3.0).abs() < 1e-15);
        assert_eq!((s[1], s[3]), (0.5, 0.5));
        let mut g = vec![0.0, (0.01f64 / 0.99).ln()];
        sigmoid(&mut g);
        assert_eq!(g[0], 0.5);
        assert!((g[1] - 0.01).abs() < 1e-15);
        assert_eq!(linear(&[1.0, 2.0], &[1.0, 1.0, 3.0, -1.0], Some(&[0.0, 1.0]), 2), vec![3.0, 2.0]);
    }
}
