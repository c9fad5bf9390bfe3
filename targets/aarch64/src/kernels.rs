//! Kernel benchmark for AArch64 under QEMU `virt` (Cortex-A53): instructions per
//! multiply-accumulate of the int8 convolution and linear kernels, and their byte equality on
//! the target.
//!
//! For each layer of `crn_core::kernels::bench::BENCH_LAYERS` (shapes like CRN's), the firmware
//! fills input, weights, biases and requantization pairs with `bench_fill` (the host test fills
//! its buffers with the same function), then runs
//!
//! - `spec`: the scalar specification (`conv2d_i8_spec`, `linear_i8_spec`),
//! - `fast`: the kernel the engine runs on this target (`conv2d_i8`: the wide tiles with the
//!   NEON block of `crn_core::kernels::dsp`; `linear_i8`),
//!
//! each between two reads of the PMU's instruction counter (`-icount shift=0`: exact), and
//! compares every output with the specification's, byte for byte. Protocol (PL011 UART, one
//! line each; the same as the Cortex-M7 bench's, with the counts in the lines themselves):
//!
//! ```text
//! CRN-KERNELS target=aarch64 variants=spec,fast
//! SPAN-EMPTY span=0 insns=<n>                the counter overhead (an empty span)
//! LAYER <name> kind=conv in_ch= out_ch= in_h= in_w= k= stride= pad= seed= macs=
//! LAYER <name> kind=linear n_in= n_out= seed= macs=
//! RUN <name> <variant> span=<id> insns=<n> crc=<crc32 of the output> equal=<1|0>
//! CHECK dot_i8_split lengths=<k> insns80=<n> equal=<1|0>
//! CHECK linear_i8_folded shapes=<k> insns128=<n> equal=<1|0>
//! STACK used=<bytes> total=<bytes>
//! DONE status=0                              (status=1 if any output differs)
//! ```
//!
//! The `CHECK` line is the sparse MFA's projection of wide sums (`dsp::split_wide`,
//! `dsp::dot_i8_split`, NEON here) against the plain i64 sum `dsp::dot_i8_i64` over lengths
//! that reach every path of the NEON loop (pairs of 8-lane blocks, an odd block, a scalar tail,
//! several exact i32 blocks), on extreme and pseudo-random operands; `insns80` is one call at
//! the full-size MFA's 80 channels. The second is MFA's per-query linear layer on folded start
//! values (`linear_i8::fold_start`, `linear_i8_folded`: `dsp::dot4_i8`, NEON here) against
//! `linear_i8_spec`, byte for byte, over shapes with partial row groups and input tails;
//! `insns128` is one 128 → 128 layer (compare `linear_128to128` above, the pairs with weight
//! sums).
//!
//! The buffers are carved out of the pipeline firmware's static arena (the same runtime).

#![no_std]
#![no_main]
#![deny(unsafe_code)]

mod rt;

#[allow(dead_code)] // the pipeline firmware's configuration: only the arena size is used here
mod config {
    include!(concat!(env!("OUT_DIR"), "/config.rs"));
}

use core::fmt::Write;

use crn_core::kernels::bench::bench_fill;
use crn_core::kernels::bench::{bench_operands, BenchBuffers, BenchKind, BenchOperands, BENCH_LAYERS};
use crn_core::kernels::conv2d_i8::{conv2d_i8, conv2d_i8_spec, Conv2dI8Weights};
use crn_core::kernels::dsp::{dot_i8_i64, dot_i8_split, split_wide, WIDE_SUM_BOUND};
use crn_core::kernels::linear_i8::{fold_start, linear_i8, linear_i8_folded, linear_i8_spec, LinearI8};
use crn_core::kernels::Activation;
use crn_core::quant::RoundingRule;
use crn_core::quant::{QuantError, Requant};
use crn_core::weights::blob::crc32;

use rt::pmu::InstructionCounter;
use rt::Uart;

/// The variants in run order: the specification first, then the ones compared with it.
const VARIANTS: [&str; 2] = ["spec", "fast"];
/// [`VARIANTS`] as the banner lists them.
const VARIANTS_LINE: &str = "spec,fast";

/// Largest channel count of [`BENCH_LAYERS`] (biases and requantization pairs on the stack).
const MAX_CH: usize = 128;

/// Byte buffers of one layer, carved from the arena.
struct Buffers<'a> {
    input: &'a mut [i8],
    weight: &'a mut [i8],
    spec: &'a mut [i8],
    out: &'a mut [i8],
}

/// The largest sizes over [`BENCH_LAYERS`].
fn largest() -> (usize, usize, usize) {
    BENCH_LAYERS.iter().fold((0, 0, 0), |(i, w, o), (_, k)| {
        let s = k.sizes();
        (i.max(s.input), w.max(s.weight), o.max(s.output))
    })
}

/// Splits `arena` into the four buffers; `None` when it is too small.
fn carve(arena: &mut [u8]) -> Option<Buffers<'_>> {
    let (i, w, o) = largest();
    let arena: &mut [i8] = bytemuck::try_cast_slice_mut(arena).ok()?;
    let (input, rest) = arena.split_at_mut_checked(i)?;
    let (weight, rest) = rest.split_at_mut_checked(w)?;
    let (spec, rest) = rest.split_at_mut_checked(o)?;
    let (out, _) = rest.split_at_mut_checked(o)?;
    Some(Buffers { input, weight, spec, out })
}

/// Span ids in order and the instruction counter; 0 is the empty span.
struct Spans {
    next: u32,
    counter: InstructionCounter,
}

impl Spans {
    /// Runs `f` between two counter reads; returns the span id, the instructions and `f`'s result.
    fn measure<R>(&mut self, f: impl FnOnce() -> R) -> (u32, u64, R) {
        let id = self.next;
        self.next += 1;
        let begin = self.counter.now();
        let r = f();
        let end = self.counter.now();
        (id, end - begin, r)
    }
}

/// Runs one layer; returns whether every variant equals the specification.
fn layer(
    name: &str,
    kind: BenchKind,
    seed: u64,
    b: &mut Buffers<'_>,
    spans: &mut Spans,
) -> Result<bool, QuantError> {
    let s = kind.sizes();
    let short = QuantError::ShapeMismatch { expected: s.weight, got: b.weight.len() };
    let (mut bias, mut requant) = ([0i32; MAX_CH], [Requant::ZERO; MAX_CH]);
    let buffers = BenchBuffers {
        input: &mut *b.input,
        weight: &mut *b.weight,
        bias: &mut bias,
        requant: &mut requant,
        spec: &mut *b.spec,
        out: &mut *b.out,
    };
    let BenchOperands { input, weight, bias, requant, spec, out } = bench_operands(kind, seed, buffers)?;
    let mut uart = Uart;
    match kind {
        BenchKind::Conv { in_ch, out_ch, in_h, in_w, k, stride, pad } => {
            let _ = writeln!(
                uart,
                "LAYER {name} kind=conv in_ch={in_ch} out_ch={out_ch} in_h={in_h} in_w={in_w} k={k} \
                 stride={stride} pad={pad} seed={seed} macs={}",
                s.macs
            );
        }
        BenchKind::Linear { n_in, n_out } => {
            let _ = writeln!(
                uart,
                "LAYER {name} kind=linear n_in={n_in} n_out={n_out} seed={seed} macs={}",
                s.macs
            );
        }
    }
    let mut all_equal = true;
    for (v, variant) in VARIANTS.iter().enumerate() {
        let dst = if v == 0 { &mut *spec } else { &mut *out };
        dst.fill(0);
        // Only the kernel call is inside the span.
        let (id, insns, r) = match (kind.conv(), kind.linear()) {
            (Some(p), _) => {
                let w = Conv2dI8Weights { weight, bias, requant };
                match v {
                    0 => spans.measure(|| conv2d_i8_spec(&p, input, &w, dst)),
                    _ => spans.measure(|| conv2d_i8(&p, input, &w, dst)),
                }
            }
            (None, Some(p)) => match v {
                0 => spans.measure(|| linear_i8_spec(&p, input, weight, bias, requant, dst)),
                _ => spans.measure(|| linear_i8(&p, input, weight, bias, requant, dst)),
            },
            (None, None) => return Err(short),
        };
        r?;
        let equal = v == 0 || out == spec;
        all_equal &= equal;
        let crc = crc32(bytemuck::cast_slice(if v == 0 { &*spec } else { &*out }));
        let _ = writeln!(
            uart,
            "RUN {name} {variant} span={id} insns={insns} crc={crc:08x} equal={}",
            equal as u8
        );
    }
    Ok(all_equal)
}

/// The benchmark's main (called by `rt` with the static arena): prints the protocol and
/// returns the exit status.
fn run(arena: &'static mut [u8]) -> u32 {
    let mut uart = Uart;
    let _ = writeln!(uart, "CRN-KERNELS target=aarch64 variants={}", VARIANTS_LINE);
    let Some(mut b) = carve(arena) else {
        let _ = writeln!(uart, "ERROR the arena is smaller than the benchmark's buffers");
        return 1;
    };
    let mut spans = Spans { next: 0, counter: InstructionCounter::start() };
    let (id, insns, ()) = spans.measure(|| ());
    let _ = writeln!(uart, "SPAN-EMPTY span={id} insns={insns}");
    let mut all_equal = true;
    for (i, &(name, kind)) in BENCH_LAYERS.iter().enumerate() {
        match layer(name, kind, i as u64 + 1, &mut b, &mut spans) {
            Ok(equal) => all_equal &= equal,
            Err(e) => {
                let _ = writeln!(uart, "ERROR {name}: {e:?}");
                return 1;
            }
        }
    }
    let (lengths, insns80, equal) = check_split_dot(&mut spans);
    let _ = writeln!(uart, "CHECK dot_i8_split lengths={lengths} insns80={insns80} equal={}", equal as u8);
    all_equal &= equal;
    let (shapes, insns128, equal) = check_folded_linear(&mut b, &mut spans);
    let _ =
        writeln!(uart, "CHECK linear_i8_folded shapes={shapes} insns128={insns128} equal={}", equal as u8);
    all_equal &= equal;
    let (used, total) = rt::stack_used();
    let _ = writeln!(uart, "STACK used={used} total={total}");
    let status = if all_equal { 0 } else { 1 };
    let _ = writeln!(uart, "DONE status={status}");
    status
}

/// Longest row of [`check_split_dot`]: three exact i32 blocks of 512 and a partial one.
const SPLIT_MAX: usize = 1600;

/// `dot_i8_split` after `split_wide` against `dot_i8_i64` over lengths that reach every path of
/// the NEON loop; returns (lengths checked, instructions of one call at 80 inputs, all equal).
fn check_split_dot(spans: &mut Spans) -> (usize, u64, bool) {
    let mut w = [0i8; SPLIT_MAX];
    let mut s = [0i64; SPLIT_MAX];
    let mut d = [[0i16; SPLIT_MAX]; 3];
    let mut st = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        st ^= st << 13;
        st ^= st >> 7;
        st ^= st << 17;
        st
    };
    let b = WIDE_SUM_BOUND - 1;
    let mut equal = true;
    let mut insns80 = 0;
    let lengths = [0usize, 1, 7, 8, 9, 15, 16, 17, 24, 31, 80, 88, 91, 511, 512, 513, 1029, SPLIT_MAX];
    for (case, &n) in lengths.iter().enumerate() {
        for i in 0..n {
            let r = next();
            // Case 0 mod 3: every operand extreme (the i32 block sums at their bound).
            (w[i], s[i]) = match (case % 3, r % 4) {
                (0, _) => (-128, b),
                (_, 0) => (127, -b),
                _ => (r as i8, ((r >> 8) % (2 * b as u64)) as i64 - b),
            };
        }
        let [d0, d1, d2] = &mut d;
        if !split_wide(&s[..n], [&mut d0[..n], &mut d1[..n], &mut d2[..n]]) {
            equal = false;
            continue;
        }
        let (_, insns, got) = spans.measure(|| dot_i8_split(&w[..n], [&d[0][..n], &d[1][..n], &d[2][..n]]));
        if n == 80 {
            insns80 = insns;
        }
        equal &= got == dot_i8_i64(&w[..n], &s[..n]);
    }
    (lengths.len(), insns80, equal)
}

/// `linear_i8_folded` on `fold_start`'s values against `linear_i8_spec` (module docs); returns
/// (shapes checked, instructions of the 128 → 128 layer, all equal). Buffers from the arena.
fn check_folded_linear(b: &mut Buffers<'_>, spans: &mut Spans) -> (usize, u64, bool) {
    // (inputs, outputs, input zero point, ReLU, double rounding): groups of 4 rows with 0–3
    // left over, inputs with and without a tail of 16.
    const SHAPES: [(usize, usize, i32, bool, bool); 8] = [
        (128, 128, -3, false, false),
        (128, 256, 5, true, false),
        (256, 128, -128, false, true),
        (80, 128, 127, false, false),
        (83, 7, 0, true, true),
        (17, 5, -1, false, false),
        (1, 3, 9, false, true),
        (0, 2, 0, false, false),
    ];
    let mut equal = true;
    let mut insns128 = 0;
    for (i, &(n_in, n_out, zx, relu, double)) in SHAPES.iter().enumerate() {
        let (mut bias, mut requant, mut start) = ([0i32; 256], [Requant::ZERO; 256], [0i32; 256]);
        let (Some(x), Some(w), Some(spec), Some(out)) = (
            b.input.get_mut(..n_in),
            b.weight.get_mut(..n_in * n_out),
            b.spec.get_mut(..n_out),
            b.out.get_mut(..n_out),
        ) else {
            return (i, insns128, false);
        };
        let (bias, requant, start) = (&mut bias[..n_out], &mut requant[..n_out], &mut start[..n_out]);
        let p = LinearI8 {
            input_zero_point: zx,
            output_zero_point: 7,
            act: if relu { Activation::Relu } else { Activation::None },
            rule: if double { RoundingRule::DoubleRounding } else { RoundingRule::SingleRoundHalfUp },
        };
        let ok = bench_fill(100 + i as u64, x, w, bias, requant).is_ok()
            && linear_i8_spec(&p, x, w, bias, requant, spec).is_ok()
            && fold_start(&p, n_in, w, bias, requant, start).is_ok();
        out.fill(0);
        let (_, insns, r) = spans.measure(|| linear_i8_folded(&p, x, w, start, requant, out));
        if (n_in, n_out) == (128, 128) {
            insns128 = insns;
        }
        equal &= ok && r.is_ok() && out == spec;
    }
    (SHAPES.len(), insns128, equal)
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo<'_>) -> ! {
    let mut out = Uart;
    let _ = writeln!(out, "ERROR panic: {}", info.message());
    rt::exit(101)
}
