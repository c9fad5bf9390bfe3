//! Kernel benchmark for Cortex-M7 under QEMU `mps2-an500`: instructions per multiply-accumulate
//! of the int8 convolution and linear kernels, and their byte equality on the target.
//!
//! For each layer of [`LAYERS`] (shapes like CRN's), the firmware fills input, weights, biases
//! and requantization pairs from a xorshift64 stream (the host test regenerates the same data),
//! then runs, each between two span markers for the instruction-counting plugin:
//!
//! - `spec`: the scalar specification (`conv2d_i8_spec`, `linear_i8_spec`),
//! - `fast`: the portable fast kernel (`conv2d_i8`, `linear_i8`; SMLAD emulated in Rust),
//! - `dsp`: the DSP kernel on the `SMLAD`/`SXTAB16` instructions (`conv2d_i8_dsp`, …),
//! - `dsp-portable`: the same DSP kernel on the portable twin of each instruction,
//!
//! and compares every output with the specification's, byte for byte. Protocol (semihosting
//! stdout, one line each):
//!
//! ```text
//! CRN-KERNELS target=cortex-m7 dsp=asm
//! SPAN-EMPTY span=0                          the marker overhead (an empty span)
//! LAYER <name> kind=conv in_ch= out_ch= in_h= in_w= k= stride= pad= seed= macs=
//! LAYER <name> kind=linear n_in= n_out= seed= macs=
//! RUN <name> <variant> span=<id> crc=<crc32 of the output> equal=<1|0>
//! STACK used=<bytes> total=<bytes>
//! DONE status=0                              (status=1 if any output differs)
//! ```
//!
//! The plugin prints `SPAN <id> insns=<n>` per span; `tests/targets.rs` joins the two.

#![no_std]
#![no_main]
#![deny(unsafe_code)]

// Shared with the pipeline firmware; this program uses only the marker function.
#[allow(dead_code)]
mod mark;
mod semihost;
mod stack;

use cortex_m_rt::entry;
use crn_core::kernels::conv2d::Conv2d;
use crn_core::kernels::conv2d_i8::{
    conv2d_i8, conv2d_i8_dsp, conv2d_i8_dsp_using, conv2d_i8_spec, Conv2dI8, Conv2dI8Weights,
};
use crn_core::kernels::dsp::{Portable, NATIVE_IS_ASM};
use crn_core::kernels::linear_i8::{
    linear_i8, linear_i8_dsp, linear_i8_dsp_scratch_words, linear_i8_dsp_using, linear_i8_spec, LinearI8,
};
use crn_core::kernels::{Activation, Padding};
use crn_core::quant::{QuantError, Requant, RoundingRule};
use crn_core::weights::blob::crc32;
use static_cell::ConstStaticCell;

use semihost::line;

/// One benchmark layer.
#[derive(Clone, Copy)]
enum Kind {
    /// Convolution, zero padding, ReLU.
    Conv { in_ch: usize, out_ch: usize, in_h: usize, in_w: usize, k: usize, stride: usize, pad: usize },
    /// Linear layer, no activation.
    Linear { n_in: usize, n_out: usize },
}

/// The layers: 3×3 convolutions with 16, 32 and 64 input channels, a 1×1 convolution and two
/// linear layers (CRN's 64-channel maps are 16×44 at the feature stride; the MFA projections
/// are 80→128 and 128→128).
const LAYERS: [(&str, Kind); 6] = [
    (
        "conv3x3_16to16_32x32",
        Kind::Conv { in_ch: 16, out_ch: 16, in_h: 32, in_w: 32, k: 3, stride: 1, pad: 1 },
    ),
    (
        "conv3x3_32to32_16x16",
        Kind::Conv { in_ch: 32, out_ch: 32, in_h: 16, in_w: 16, k: 3, stride: 1, pad: 1 },
    ),
    (
        "conv3x3_64to64_16x44",
        Kind::Conv { in_ch: 64, out_ch: 64, in_h: 16, in_w: 44, k: 3, stride: 1, pad: 1 },
    ),
    (
        "conv1x1_64to64_16x44",
        Kind::Conv { in_ch: 64, out_ch: 64, in_h: 16, in_w: 44, k: 1, stride: 1, pad: 0 },
    ),
    ("linear_80to128", Kind::Linear { n_in: 80, n_out: 128 }),
    ("linear_128to128", Kind::Linear { n_in: 128, n_out: 128 }),
];

/// Largest input, weight, output and channel counts of [`LAYERS`].
const MAX_INPUT: usize = 64 * 16 * 44;
const MAX_WEIGHT: usize = 64 * 64 * 9;
const MAX_OUTPUT: usize = 64 * 16 * 44;
const MAX_CH: usize = 128;
const SCRATCH_WORDS: usize = 8 * (64 * 9 / 4);

/// Input and output zero points, rounding rule (the host test uses the same).
const ZX: i32 = -7;
const ZY: i32 = 3;

/// Buffers in `.bss`, taken once.
struct Buffers {
    input: [i8; MAX_INPUT],
    weight: [i8; MAX_WEIGHT],
    spec: [i8; MAX_OUTPUT],
    out: [i8; MAX_OUTPUT],
    scratch: [u32; SCRATCH_WORDS],
}

static BUFFERS: ConstStaticCell<Buffers> = ConstStaticCell::new(Buffers {
    input: [0; MAX_INPUT],
    weight: [0; MAX_WEIGHT],
    spec: [0; MAX_OUTPUT],
    out: [0; MAX_OUTPUT],
    scratch: [0; SCRATCH_WORDS],
});

/// xorshift64, the benchmark's data stream (`tests/targets.rs` has the same generator).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn int8(&mut self) -> i8 {
        (self.next() >> 24) as i8
    }
    fn bias(&mut self) -> i32 {
        (self.next() % 200_001) as i32 - 100_000
    }
    fn requant(&mut self) -> Result<Requant, QuantError> {
        let m = (1 << 30) + (self.next() % (1 << 30)) as i32;
        Requant::new(m, 9 + (self.next() % 3) as i32)
    }
}

/// Span ids in order; 0 is the empty span.
struct Spans(u32);

impl Spans {
    /// Runs `f` between the open and close markers of the next span; returns its id.
    fn measure<R>(&mut self, f: impl FnOnce() -> R) -> (u32, R) {
        let id = self.0;
        self.0 += 1;
        mark::crn_stage_mark(span_code(id, false));
        let r = f();
        mark::crn_stage_mark(span_code(id, true));
        (id, r)
    }
}

/// Marker code opening or closing span `id` (the plugin's `0xCA7D0000 | id << 1 | end`).
const fn span_code(id: u32, end: bool) -> u32 {
    0xCA7D_0000 | (id & 0x7fff) << 1 | end as u32
}

/// The variants in run order after the specification.
const VARIANTS: [&str; 3] = ["fast", "dsp", "dsp-portable"];

/// Runs one layer; returns whether every variant equals the specification.
fn layer(name: &str, kind: Kind, seed: u64, b: &mut Buffers, spans: &mut Spans) -> Result<bool, QuantError> {
    let mut rng = Rng(seed);
    let mut bias = [0i32; MAX_CH];
    let mut requant = [Requant::ZERO; MAX_CH];
    let (n_in, n_w, n_out, n_ch) = match kind {
        Kind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => {
            let (oh, ow) = ((in_h + 2 * pad - k) / stride + 1, (in_w + 2 * pad - k) / stride + 1);
            (in_ch * in_h * in_w, out_ch * in_ch * k * k, out_ch * oh * ow, out_ch)
        }
        Kind::Linear { n_in, n_out } => (n_in, n_in * n_out, n_out, n_out),
    };
    let short = QuantError::ShapeMismatch { expected: n_w, got: MAX_WEIGHT };
    let input = b.input.get_mut(..n_in).ok_or(short)?;
    let weight = b.weight.get_mut(..n_w).ok_or(short)?;
    let spec = b.spec.get_mut(..n_out).ok_or(short)?;
    let out = b.out.get_mut(..n_out).ok_or(short)?;
    let (bias, requant) = (bias.get_mut(..n_ch).ok_or(short)?, requant.get_mut(..n_ch).ok_or(short)?);
    input.iter_mut().for_each(|v| *v = rng.int8());
    weight.iter_mut().for_each(|v| *v = rng.int8());
    bias.iter_mut().for_each(|v| *v = rng.bias());
    for r in requant.iter_mut() {
        *r = rng.requant()?;
    }
    let scratch = &mut b.scratch[..];
    let (input, weight, bias, requant) = (&*input, &*weight, &*bias, &*requant);
    let mut all_equal = true;
    match kind {
        Kind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => {
            line!(
                "LAYER {name} kind=conv in_ch={in_ch} out_ch={out_ch} in_h={in_h} in_w={in_w} k={k} \
                 stride={stride} pad={pad} seed={seed} macs={}",
                n_out * in_ch * k * k
            );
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
            let p = Conv2dI8 { geom, input_zero_point: ZX, output_zero_point: ZY, rule: rule(kind) };
            let w = Conv2dI8Weights { weight, bias, requant };
            let (id, r) = spans.measure(|| conv2d_i8_spec(&p, input, &w, spec));
            r?;
            line!("RUN {name} spec span={id} crc={:08x} equal=1", crc32(bytemuck::cast_slice(spec)));
            for variant in VARIANTS {
                out.fill(0);
                let (id, r) = spans.measure(|| match variant {
                    "fast" => conv2d_i8(&p, input, &w, out),
                    "dsp" => conv2d_i8_dsp(&p, input, &w, scratch, out),
                    _ => conv2d_i8_dsp_using::<Portable>(&p, input, &w, scratch, out),
                });
                r?;
                let equal = out == spec;
                all_equal &= equal;
                line!(
                    "RUN {name} {variant} span={id} crc={:08x} equal={}",
                    crc32(bytemuck::cast_slice(out)),
                    equal as u8
                );
            }
        }
        Kind::Linear { n_in, n_out } => {
            line!("LAYER {name} kind=linear n_in={n_in} n_out={n_out} seed={seed} macs={}", n_in * n_out);
            let p = LinearI8 {
                input_zero_point: ZX,
                output_zero_point: ZY,
                act: Activation::None,
                rule: rule(kind),
            };
            let scratch = scratch.get_mut(..linear_i8_dsp_scratch_words(n_in)).ok_or(short)?;
            let (id, r) = spans.measure(|| linear_i8_spec(&p, input, weight, bias, requant, spec));
            r?;
            line!("RUN {name} spec span={id} crc={:08x} equal=1", crc32(bytemuck::cast_slice(spec)));
            for variant in VARIANTS {
                out.fill(0);
                let (id, r) = spans.measure(|| match variant {
                    "fast" => linear_i8(&p, input, weight, bias, requant, out),
                    "dsp" => linear_i8_dsp(&p, input, weight, bias, requant, scratch, out),
                    _ => linear_i8_dsp_using::<Portable>(&p, input, weight, bias, requant, scratch, out),
                });
                r?;
                let equal = out == spec;
                all_equal &= equal;
                line!(
                    "RUN {name} {variant} span={id} crc={:08x} equal={}",
                    crc32(bytemuck::cast_slice(out)),
                    equal as u8
                );
            }
        }
    }
    Ok(all_equal)
}

/// The rounding rule of a layer: double rounding (CMSIS-NN's default) for the 1×1
/// convolution, single rounding elsewhere.
const fn rule(kind: Kind) -> RoundingRule {
    match kind {
        Kind::Conv { k: 1, .. } => RoundingRule::DoubleRounding,
        _ => RoundingRule::SingleRoundHalfUp,
    }
}

#[entry]
fn main() -> ! {
    line!("CRN-KERNELS target=cortex-m7 dsp={}", if NATIVE_IS_ASM { "asm" } else { "portable" });
    let b = BUFFERS.take();
    let mut spans = Spans(0);
    let (id, ()) = spans.measure(|| ());
    line!("SPAN-EMPTY span={id}");
    let mut all_equal = true;
    for (i, &(name, kind)) in LAYERS.iter().enumerate() {
        match layer(name, kind, i as u64 + 1, b, &mut spans) {
            Ok(equal) => all_equal &= equal,
            Err(e) => {
                line!("ERROR {name}: {e:?}");
                semihost::exit(1)
            }
        }
    }
    let stack = stack::measure();
    line!("STACK used={} total={}", stack.used, stack.total);
    let status = if all_equal { 0 } else { 1 };
    line!("DONE status={status}");
    semihost::exit(status)
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo<'_>) -> ! {
    line!("ERROR panic: {}", info.message());
    semihost::exit(101)
}
