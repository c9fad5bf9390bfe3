//! f32 convolution kernel on the CRN-R18 layer shapes (one camera).
//!
//! `cargo bench -p crn-benches --bench kernels` — criterion prints the median time per layer and,
//! as `thrpt`, the multiply-accumulates per second (1 elem = 1 MAC, so Gelem/s = GMAC/s).
//! `conv2d_spec` runs on one small shape only: it is the slow scalar specification.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use crn_core::kernels::conv2d::{conv2d, conv2d_spec, Conv2d};
use crn_core::kernels::{Activation, Padding};
use std::hint::black_box;
use std::time::Duration;

/// One layer: name, in_ch, out_ch, in_h, in_w, k, stride, padding mode.
type Shape = (&'static str, usize, usize, usize, usize, usize, usize, Padding);

const LAYERS: [Shape; 12] = [
    ("depth 3x3 256-256 16x44 zero", 256, 256, 16, 44, 3, 1, Padding::Zeros),
    ("depth 1x1 256-80 16x44", 256, 80, 16, 44, 1, 1, Padding::Zeros),
    ("viewagg 3x3 160-160 44x70 zero", 160, 160, 44, 70, 3, 1, Padding::Zeros),
    ("second 3x3 64-64 140x88 reflect", 64, 64, 140, 88, 3, 1, Padding::Reflect),
    ("second 3x3 s2 64-128 140x88 reflect", 64, 128, 140, 88, 3, 2, Padding::Reflect),
    ("second 3x3 128-128 70x44 reflect", 128, 128, 70, 44, 3, 1, Padding::Reflect),
    ("second 3x3 s2 128-256 70x44 reflect", 128, 256, 70, 44, 3, 2, Padding::Reflect),
    ("second 3x3 256-256 35x22 reflect", 256, 256, 35, 22, 3, 1, Padding::Reflect),
    ("fpn 2x2 s2 64-64 140x88", 64, 64, 140, 88, 2, 2, Padding::Zeros),
    ("fpn 1x1 128-64 70x44", 128, 64, 70, 44, 1, 1, Padding::Zeros),
    ("head 3x3 192-96 70x44 reflect", 192, 96, 70, 44, 3, 1, Padding::Reflect),
    ("head 1x1 96-80 70x44", 96, 80, 70, 44, 1, 1, Padding::Zeros),
];

/// Deterministic values in [−1, 1).
fn fill(n: usize, seed: &mut u64) -> Vec<f32> {
    (0..n)
        .map(|_| {
            *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

struct Layer {
    p: Conv2d,
    input: Vec<f32>,
    weight: Vec<f32>,
    bias: Vec<f32>,
    out: Vec<f32>,
}

impl Layer {
    fn new(&(_, in_ch, out_ch, in_h, in_w, k, stride, mode): &Shape) -> Self {
        let p = Conv2d { in_ch, in_h, in_w, out_ch, k, stride, pad: k / 2, mode, act: Activation::Relu };
        let (oh, ow) = p.out_hw();
        let mut seed = 7;
        Layer {
            p,
            input: fill(in_ch * in_h * in_w, &mut seed),
            weight: fill(out_ch * in_ch * k * k, &mut seed),
            bias: fill(out_ch, &mut seed),
            out: vec![0.0; out_ch * oh * ow],
        }
    }

    fn macs(&self) -> u64 {
        let (oh, ow) = self.p.out_hw();
        (self.p.out_ch * oh * ow * self.p.in_ch * self.p.k * self.p.k) as u64
    }
}

fn kernels(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv2d f32 (thrpt: Gelem/s = GMAC/s)");
    g.sample_size(15).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for shape in &LAYERS {
        let mut l = Layer::new(shape);
        g.throughput(Throughput::Elements(l.macs()));
        g.bench_function(BenchmarkId::new("conv2d", shape.0), |b| {
            b.iter(|| {
                conv2d(&l.p, black_box(&l.input), &l.weight, &l.bias, &mut l.out).expect("conv2d");
                black_box(&l.out);
            })
        });
    }
    let small: Shape = ("second 3x3 64-64 35x22 reflect", 64, 64, 35, 22, 3, 1, Padding::Reflect);
    let mut l = Layer::new(&small);
    g.throughput(Throughput::Elements(l.macs()));
    for (name, f) in [("conv2d", conv2d as Kernel), ("conv2d_spec", conv2d_spec)] {
        g.bench_function(BenchmarkId::new(name, small.0), |b| {
            b.iter(|| {
                f(&l.p, black_box(&l.input), &l.weight, &l.bias, &mut l.out).expect("conv");
                black_box(&l.out);
            })
        });
    }
    g.finish();
}

type Kernel = fn(&Conv2d, &[f32], &[f32], &[f32], &mut [f32]) -> crn_core::error::Result<()>;

criterion_group!(benches, kernels);
criterion_main!(benches);
