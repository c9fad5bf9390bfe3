//! Kernel benchmark for Cortex-M7 under QEMU `mps2-an500`: instructions per multiply-accumulate
//! of the int8 convolution and linear kernels, and their byte equality on the target.
//!
//! For each layer of `crn_core::kernels::bench::BENCH_LAYERS` (shapes like CRN's), the firmware
//! fills input, weights, biases and requantization pairs with `bench_fill` (the host test fills
//! its buffers with the same function),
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
use crn_core::kernels::bench::{bench_operands, BenchBuffers, BenchKind, BenchOperands, BENCH_LAYERS};
use crn_core::kernels::conv2d_i8::{
    conv2d_i8, conv2d_i8_dsp, conv2d_i8_dsp_using, conv2d_i8_spec, Conv2dI8Weights,
};
use crn_core::kernels::dsp::{Portable, NATIVE_IS_ASM};
use crn_core::kernels::linear_i8::{
    linear_i8, linear_i8_dsp, linear_i8_dsp_scratch_words, linear_i8_dsp_using, linear_i8_spec,
};
use crn_core::quant::{QuantError, Requant};
use crn_core::weights::blob::crc32;
use static_cell::ConstStaticCell;

use semihost::line;

/// Largest input, weight, output and channel counts of [`BENCH_LAYERS`] (checked at build).
const MAX_INPUT: usize = 64 * 16 * 44;
const MAX_WEIGHT: usize = 64 * 64 * 9;
const MAX_OUTPUT: usize = 64 * 16 * 44;
const MAX_CH: usize = 128;
const SCRATCH_WORDS: usize = 8 * (64 * 9 / 4);
const _: () = {
    let mut i = 0;
    while i < BENCH_LAYERS.len() {
        let s = BENCH_LAYERS[i].1.sizes();
        assert!(
            s.input <= MAX_INPUT && s.weight <= MAX_WEIGHT && s.output <= MAX_OUTPUT && s.channels <= MAX_CH
        );
        i += 1;
    }
};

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

/// The variants in run order: the specification first, then the ones compared with it.
const VARIANTS: [&str; 4] = ["spec", "fast", "dsp", "dsp-portable"];

/// Runs one layer; returns whether every variant equals the specification.
fn layer(
    name: &str,
    kind: BenchKind,
    seed: u64,
    b: &mut Buffers,
    spans: &mut Spans,
) -> Result<bool, QuantError> {
    let s = kind.sizes();
    let short = QuantError::ShapeMismatch { expected: s.weight, got: b.weight.len() };
    let (mut bias, mut requant) = ([0i32; MAX_CH], [Requant::ZERO; MAX_CH]);
    let buffers = BenchBuffers {
        input: &mut b.input,
        weight: &mut b.weight,
        bias: &mut bias,
        requant: &mut requant,
        spec: &mut b.spec,
        out: &mut b.out,
    };
    let BenchOperands { input, weight, bias, requant, spec, out } = bench_operands(kind, seed, buffers)?;
    let scratch = match kind {
        BenchKind::Linear { n_in, .. } => {
            b.scratch.get_mut(..linear_i8_dsp_scratch_words(n_in)).ok_or(short)?
        }
        BenchKind::Conv { .. } => &mut b.scratch[..],
    };
    match kind {
        BenchKind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => line!(
            "LAYER {name} kind=conv in_ch={in_ch} out_ch={out_ch} in_h={in_h} in_w={in_w} k={k} \
             stride={stride} pad={pad} seed={seed} macs={}",
            s.macs
        ),
        BenchKind::Linear { n_in, n_out } => {
            line!("LAYER {name} kind=linear n_in={n_in} n_out={n_out} seed={seed} macs={}", s.macs)
        }
    }
    let mut all_equal = true;
    for (v, variant) in VARIANTS.iter().enumerate() {
        let dst = if v == 0 { &mut *spec } else { &mut *out };
        dst.fill(0);
        // Only the kernel call is inside the span.
        let (id, r) = match (kind.conv(), kind.linear()) {
            (Some(p), _) => {
                let w = Conv2dI8Weights { weight, bias, requant };
                match v {
                    0 => spans.measure(|| conv2d_i8_spec(&p, input, &w, dst)),
                    1 => spans.measure(|| conv2d_i8(&p, input, &w, dst)),
                    2 => spans.measure(|| conv2d_i8_dsp(&p, input, &w, scratch, dst)),
                    _ => spans.measure(|| conv2d_i8_dsp_using::<Portable>(&p, input, &w, scratch, dst)),
                }
            }
            (None, Some(p)) => match v {
                0 => spans.measure(|| linear_i8_spec(&p, input, weight, bias, requant, dst)),
                1 => spans.measure(|| linear_i8(&p, input, weight, bias, requant, dst)),
                2 => spans.measure(|| linear_i8_dsp(&p, input, weight, bias, requant, scratch, dst)),
                _ => spans.measure(|| {
                    linear_i8_dsp_using::<Portable>(&p, input, weight, bias, requant, scratch, dst)
                }),
            },
            (None, None) => return Err(short),
        };
        r?;
        let equal = v == 0 || out == spec;
        all_equal &= equal;
        let crc = crc32(bytemuck::cast_slice(if v == 0 { &*spec } else { &*out }));
        line!("RUN {name} {variant} span={id} crc={crc:08x} equal={}", equal as u8);
    }
    Ok(all_equal)
}

#[entry]
fn main() -> ! {
    line!("CRN-KERNELS target=cortex-m7 dsp={}", if NATIVE_IS_ASM { "asm" } else { "portable" });
    let b = BUFFERS.take();
    let mut spans = Spans(0);
    let (id, ()) = spans.measure(|| ());
    line!("SPAN-EMPTY span={id}");
    let mut all_equal = true;
    for (i, &(name, kind)) in BENCH_LAYERS.iter().enumerate() {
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
