//! The int8 kernel benchmark, defined once: its layers, zero points, rounding rules and the
//! deterministic data they run on. The Cortex-M7 benchmark firmware
//! (`targets/cortex-m7/src/kernels.rs`) runs it on the target; `tests/targets.rs` runs the same
//! layers through the scalar specification on the host and compares the CRC32s, so both sides
//! must fill their buffers from this module (`docs/int8-m7.md`).

use super::conv2d::Conv2d;
use super::conv2d_i8::Conv2dI8;
use super::linear_i8::LinearI8;
use super::{Activation, Padding};
use crate::quant::{QuantError, Requant, RoundingRule};

/// One benchmark layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchKind {
    /// Convolution, zero padding, ReLU.
    Conv {
        /// Input channels.
        in_ch: usize,
        /// Output channels.
        out_ch: usize,
        /// Input rows.
        in_h: usize,
        /// Input columns.
        in_w: usize,
        /// Kernel size.
        k: usize,
        /// Stride.
        stride: usize,
        /// Zero padding.
        pad: usize,
    },
    /// Linear layer, no activation.
    Linear {
        /// Inputs.
        n_in: usize,
        /// Outputs.
        n_out: usize,
    },
}

/// Input zero point of every benchmark layer.
pub const BENCH_ZX: i32 = -7;
/// Output zero point of every benchmark layer.
pub const BENCH_ZY: i32 = 3;

/// The layers (name, kind): 3×3 convolutions with 16, 32 and 64 input channels, a 1×1
/// convolution and two linear layers (CRN's 64-channel maps are 16×44 at the feature stride; the
/// MFA projections are 80→128 and 128→128). Layer `i` runs on the data of seed `i + 1`.
pub const BENCH_LAYERS: [(&str, BenchKind); 6] = [
    (
        "conv3x3_16to16_32x32",
        BenchKind::Conv { in_ch: 16, out_ch: 16, in_h: 32, in_w: 32, k: 3, stride: 1, pad: 1 },
    ),
    (
        "conv3x3_32to32_16x16",
        BenchKind::Conv { in_ch: 32, out_ch: 32, in_h: 16, in_w: 16, k: 3, stride: 1, pad: 1 },
    ),
    (
        "conv3x3_64to64_16x44",
        BenchKind::Conv { in_ch: 64, out_ch: 64, in_h: 16, in_w: 44, k: 3, stride: 1, pad: 1 },
    ),
    (
        "conv1x1_64to64_16x44",
        BenchKind::Conv { in_ch: 64, out_ch: 64, in_h: 16, in_w: 44, k: 1, stride: 1, pad: 0 },
    ),
    ("linear_80to128", BenchKind::Linear { n_in: 80, n_out: 128 }),
    ("linear_128to128", BenchKind::Linear { n_in: 128, n_out: 128 }),
];

/// Sizes of a layer's buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BenchSizes {
    /// Input elements.
    pub input: usize,
    /// Weight elements.
    pub weight: usize,
    /// Output elements.
    pub output: usize,
    /// Output channels (biases and requantization pairs).
    pub channels: usize,
    /// Multiply-accumulates of one call.
    pub macs: usize,
}

impl BenchKind {
    /// The rounding rule: double rounding (CMSIS-NN's default) for the 1×1 convolution, single
    /// rounding elsewhere, so the benchmark covers both.
    pub const fn rule(self) -> RoundingRule {
        match self {
            BenchKind::Conv { k: 1, .. } => RoundingRule::DoubleRounding,
            _ => RoundingRule::SingleRoundHalfUp,
        }
    }

    /// The convolution's parameters (`None` for a linear layer).
    pub const fn conv(self) -> Option<Conv2dI8> {
        match self {
            BenchKind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => {
                let geom = Conv2d {
                    in_ch,
                    in_h,
                    in_w,
                    out_ch,
                    k,
                    stride,
                    pad,
                    mode: Padding::Zeros,
                    act: Activation::Relu,
                };
                Some(Conv2dI8 {
                    geom,
                    input_zero_point: BENCH_ZX,
                    output_zero_point: BENCH_ZY,
                    rule: self.rule(),
                })
            }
            BenchKind::Linear { .. } => None,
        }
    }

    /// The linear layer's parameters (`None` for a convolution).
    pub const fn linear(self) -> Option<LinearI8> {
        match self {
            BenchKind::Linear { .. } => Some(LinearI8 {
                input_zero_point: BENCH_ZX,
                output_zero_point: BENCH_ZY,
                act: Activation::None,
                rule: self.rule(),
            }),
            BenchKind::Conv { .. } => None,
        }
    }

    /// Buffer sizes and MACs.
    pub const fn sizes(self) -> BenchSizes {
        match self {
            BenchKind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => {
                let oh = (in_h + 2 * pad - k) / stride + 1;
                let ow = (in_w + 2 * pad - k) / stride + 1;
                BenchSizes {
                    input: in_ch * in_h * in_w,
                    weight: out_ch * in_ch * k * k,
                    output: out_ch * oh * ow,
                    channels: out_ch,
                    macs: out_ch * oh * ow * in_ch * k * k,
                }
            }
            BenchKind::Linear { n_in, n_out } => BenchSizes {
                input: n_in,
                weight: n_in * n_out,
                output: n_out,
                channels: n_out,
                macs: n_in * n_out,
            },
        }
    }
}

/// xorshift64: the benchmark's data stream.
#[derive(Clone, Debug)]
pub struct BenchRng(pub u64);

impl BenchRng {
    /// The next 64 bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    /// An int8 value (bits 24..32).
    pub fn int8(&mut self) -> i8 {
        (self.next_u64() >> 24) as i8
    }

    /// A bias in [−100 000, 100 000].
    pub fn bias(&mut self) -> i32 {
        (self.next_u64() % 200_001) as i32 - 100_000
    }

    /// A requantization pair: multiplier in [2^30, 2^31), shift 9..=11.
    pub fn requant(&mut self) -> Result<Requant, QuantError> {
        let m = (1 << 30) + (self.next_u64() % (1 << 30)) as i32;
        Requant::new(m, 9 + (self.next_u64() % 3) as i32)
    }
}

/// Fills a layer's input, weights, biases and requantization pairs, in that order, from the
/// stream of `seed` (the slices have the lengths of [`BenchKind::sizes`]).
pub fn bench_fill(
    seed: u64,
    input: &mut [i8],
    weight: &mut [i8],
    bias: &mut [i32],
    requant: &mut [Requant],
) -> Result<(), QuantError> {
    let mut rng = BenchRng(seed);
    input.iter_mut().for_each(|v| *v = rng.int8());
    weight.iter_mut().for_each(|v| *v = rng.int8());
    bias.iter_mut().for_each(|v| *v = rng.bias());
    for r in requant.iter_mut() {
        *r = rng.requant()?;
    }
    Ok(())
}

/// A benchmark layer's buffers as the caller owns them (each at least the layer's size).
pub struct BenchBuffers<'a> {
    /// Input activations.
    pub input: &'a mut [i8],
    /// Weights.
    pub weight: &'a mut [i8],
    /// Biases.
    pub bias: &'a mut [i32],
    /// Requantization pairs.
    pub requant: &'a mut [Requant],
    /// The specification's output.
    pub spec: &'a mut [i8],
    /// The compared kernel's output.
    pub out: &'a mut [i8],
}

/// One layer's operands: [`BenchBuffers`] cut to `kind`'s sizes, the inputs filled by
/// [`bench_fill`] for `seed` (the firmware kernel benches and the host test share it).
pub struct BenchOperands<'a> {
    /// Input activations.
    pub input: &'a [i8],
    /// Weights.
    pub weight: &'a [i8],
    /// Biases.
    pub bias: &'a [i32],
    /// Requantization pairs.
    pub requant: &'a [Requant],
    /// The specification's output.
    pub spec: &'a mut [i8],
    /// The compared kernel's output.
    pub out: &'a mut [i8],
}

/// [`BenchOperands`] of `kind` for `seed` from `b`; [`QuantError::ShapeMismatch`] when a buffer
/// is too short.
pub fn bench_operands(
    kind: BenchKind,
    seed: u64,
    b: BenchBuffers<'_>,
) -> Result<BenchOperands<'_>, QuantError> {
    let s = kind.sizes();
    let short = QuantError::ShapeMismatch { expected: s.weight, got: b.weight.len() };
    let input = b.input.get_mut(..s.input).ok_or(short)?;
    let weight = b.weight.get_mut(..s.weight).ok_or(short)?;
    let bias = b.bias.get_mut(..s.channels).ok_or(short)?;
    let requant = b.requant.get_mut(..s.channels).ok_or(short)?;
    bench_fill(seed, input, weight, bias, requant)?;
    let spec = b.spec.get_mut(..s.output).ok_or(short)?;
    let out = b.out.get_mut(..s.output).ok_or(short)?;
    Ok(BenchOperands { input, weight, bias, requant, spec, out })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_and_sizes_by_hand() {
        // xorshift64 from 1: 1 ^ 1<<13 = 0x2001; ^ >>7 = 0x2041; ^ <<17 = 0x4082_2041.
        let mut r = BenchRng(1);
        assert_eq!(r.next_u64(), 0x4082_2041);
        let s = BENCH_LAYERS[2].1.sizes();
        assert_eq!(
            s,
            BenchSizes {
                input: 64 * 704,
                weight: 64 * 576,
                output: 64 * 704,
                channels: 64,
                macs: 64 * 704 * 576
            }
        );
        assert_eq!(BENCH_LAYERS[3].1.rule(), RoundingRule::DoubleRounding);
        assert!(BENCH_LAYERS[4].1.conv().is_none() && BENCH_LAYERS[4].1.linear().is_some());
    }
}
