//! Per-stage latency of one full CRN-R18 frame on the host (raw images to detections; the
//! temporal stage as at a sequence start, where the four stack entries are the current frame and
//! only the reduce conv runs), with the MAC count of every stage
//! (computed from the configuration, `crn_core::macs`) so the achieved GMAC/s is visible.
//!
//! `cargo bench -p crn-benches --bench frame` — criterion times each stage alone, started from
//! the tensors one full run produced, and the bench then prints a table of medians:
//! stage, GMAC, median ms, GMAC/s (median of the per-iteration times of all criterion calls,
//! warm-up included; each time is the stage's own, between its begin and end hooks). `CRN_BENCH_QUICK=1` takes shorter samples.
//!
//! Every stage is timed in f32, f16 (the same weights converted, `docs/f16-contract.md`) and
//! int8 (the same weights quantized, calibrated on the synthetic sequence of seed 1;
//! `docs/int8-contract.md` §14: only the head is int8 today, the stages before it run f16) back
//! to back, and the table has the f16 / f32 and int8 / f32 ratios. `CRN_BENCH_CONFIG=<name>`
//! benches another configuration (default `crn-r18`).

use criterion::{criterion_group, criterion_main, Criterion};
use crn_benches::{Keep, Setup};
use crn_core::config::{ALL_CONFIGS, CRN_R18};
use crn_core::macs;
use crn_core::pipeline::{Engine, ImageInput, Observer, Stage, StageRange, TensorData, TensorName, STAGES};
use crn_core::plan::plan;
use crn_core::weights::blob::Precision;
use crn_harness::aligned::AlignedBuf;
use std::time::{Duration, Instant};

/// Time spent inside one stage (between its begin and end hooks, summed over cameras).
struct StageClock {
    stage: Stage,
    began: Option<Instant>,
    spent: Duration,
}

impl Observer for StageClock {
    fn stage_output(&mut self, _: TensorName, _: Option<usize>, _: TensorData<'_>) {}
    fn stage_begin(&mut self, stage: Stage, _: Option<usize>) {
        if stage == self.stage {
            self.began = Some(Instant::now());
        }
    }
    fn stage_end(&mut self, stage: Stage, _: Option<usize>) {
        if stage == self.stage {
            if let Some(t) = self.began.take() {
                self.spent += t.elapsed();
            }
        }
    }
}

fn frame(c: &mut Criterion) {
    let cfg = match std::env::var("CRN_BENCH_CONFIG") {
        Ok(name) => {
            **ALL_CONFIGS.iter().find(|c| c.name == name).expect("CRN_BENCH_CONFIG: unknown configuration")
        }
        Err(_) => CRN_R18,
    };
    let quick = std::env::var_os("CRN_BENCH_QUICK").is_some();
    let images = crn_harness::images::raw_images(&cfg, 0);
    let precisions = [Precision::F32, Precision::F16, Precision::Int8];
    let setups = precisions.map(|p| Setup::with_precision(&cfg, p));
    let mut arenas = precisions.map(|_| AlignedBuf::zeroed(plan(&cfg).arena_bytes));
    let mut full_ms = [0.0f64; 3];
    let mut keeps = Vec::new();
    let mut engines = Vec::new();
    for ((setup, arena), ms) in setups.iter().zip(arenas.iter_mut()).zip(full_ms.iter_mut()) {
        let mut engine = Engine::new(&cfg, setup.blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
        engine.set_calibration(&setup.scene.calib).expect("calibration");
        let mut keep = Keep::new(&cfg);
        let t0 = Instant::now();
        engine
            .run_with_images(
                &setup.inputs(),
                Some(ImageInput::Raw(&images)),
                StageRange::FROM_IMAGE,
                &mut keep,
            )
            .expect("full run");
        *ms = t0.elapsed().as_secs_f64() * 1e3;
        keeps.push(keep);
        engines.push(engine);
    }
    let inputs: Vec<_> = keeps.iter().zip(&setups).map(|(k, s)| k.inputs(s.inputs())).collect();

    let mut medians = Vec::new();
    let mut g = c.benchmark_group(format!("{} frame ({} cameras)", cfg.name, cfg.cameras));
    let (samples, secs) = if quick { (10, 5) } else { (10, 30) };
    g.sample_size(samples).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(secs));
    for stage in STAGES {
        // Each stage runs alone from the full run's tensors; the temporal stage needs the pool
        // and MFA in its range (exact mode re-pools cached frames), so that run times only the
        // temporal stage's own work, between its begin and end hooks.
        let from = if stage == Stage::Temporal { Stage::Pool } else { stage };
        let range = StageRange::new(from, stage).expect("range");
        let image = if stage == Stage::Image { Some(ImageInput::Raw(&images)) } else { None };
        let mut pair = [f64::NAN; 3];
        for (k, ((engine, inputs), p)) in engines.iter_mut().zip(&inputs).zip(precisions).enumerate() {
            let mut times = Vec::new();
            g.bench_function(format!("{} {p:?}", stage.name()), |b| {
                b.iter_custom(|iters| {
                    let mut clock = StageClock { stage, began: None, spent: Duration::ZERO };
                    for _ in 0..iters {
                        engine.run_with_images(inputs, image, range, &mut clock).expect("run");
                    }
                    times.push(clock.spent.as_secs_f64() * 1e3 / iters as f64);
                    clock.spent
                })
            });
            times.sort_by(|a, b| a.total_cmp(b));
            pair[k] = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
        }
        medians.push((stage, pair));
    }
    g.finish();

    println!(
        "\n{}, one frame, {} cameras (medians of the criterion samples; first full run f32 {:.0} ms, f16 {:.0} ms, int8 {:.0} ms)",
        cfg.name, cfg.cameras, full_ms[0], full_ms[1], full_ms[2]
    );
    println!("| stage | GMAC | f32 median ms | f32 GMAC/s | f16 median ms | f16 / f32 | int8 median ms | int8 / f32 |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    let (mut total, mut total_macs) = ([0.0f64; 3], 0u64);
    for (s, ms) in medians {
        let m = macs::stage(&cfg, s);
        for (t, v) in total.iter_mut().zip(ms) {
            *t += v;
        }
        total_macs += m;
        let rate = if m == 0 { "—".to_string() } else { format!("{:.2}", m as f64 / 1e9 / (ms[0] / 1e3)) };
        println!(
            "| {} | {:.2} | {:.1} | {rate} | {:.1} | {:.2} | {:.1} | {:.2} |",
            s.name(),
            m as f64 / 1e9,
            ms[0],
            ms[1],
            ms[1] / ms[0],
            ms[2],
            ms[2] / ms[0]
        );
    }
    println!(
        "| sum | {:.2} | {:.1} | {:.2} | {:.1} | {:.2} | {:.1} | {:.2} |",
        total_macs as f64 / 1e9,
        total[0],
        total_macs as f64 / 1e9 / (total[0] / 1e3),
        total[1],
        total[1] / total[0],
        total[2],
        total[2] / total[0]
    );
}

criterion_group!(benches, frame);
criterion_main!(benches);
