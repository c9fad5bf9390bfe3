//! Sparse vs dense aggregation over the perception range (CRN-SPEC §12.1, §12.2).
//!
//! `cargo bench -p crn-benches --bench sparse_aggregation` — for each range configuration,
//! one frame of MFA dense, MFA sparse with N_k = 4096, and the top-k selection alone, all
//! started from the same `pool.bev` and `pool.confidence` (`crn run --from pool.bev`). The frame
//! is real: the front half runs once per range on the built-in scene and weights (nuScenes rig,
//! objects out to the range), so the BEV has the empty cells and the confidence a frame has.
//! `CRN_BENCH_BEV=synthetic` uses a synthetic disc-shaped BEV with uniformly random confidence
//! instead (a harder case for sparse mode: the selected cells spread over the whole map).
//! After criterion's own report it prints a table of medians measured side by side in this
//! run: range, BEV cells, dense ms, sparse ms, top-k ms, dense / sparse, sparse(R) /
//! sparse(51.2 m), and the cells whose input LayerNorm sparse mode evaluated (lazily, only
//! where a query or a sampling corner needs Z) with the `mfa.z` cache flushes.
//! `CRN_BENCH_QUICK=1` skips the two largest ranges' dense runs (which take tens of seconds);
//! `CRN_BENCH_SPARSE_ONLY=1` skips every dense run (for iterating on sparse mode).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use crn_core::config::{
    with_top_k, ModelConfig, CRN_R18_RANGE_102, CRN_R18_RANGE_154, CRN_R18_RANGE_205, CRN_R18_RANGE_51,
    CRN_R18_RANGE_77,
};
use crn_core::pipeline::{
    Engine, FrameInputs, NoObserver, Observer, Stage, StageRange, TensorData, TensorName,
};
use crn_core::plan::plan;
use crn_core::stages::mfa::select_top_k;
use crn_harness::aligned::AlignedBuf;
use crn_harness::rng::Rng;
use crn_harness::{checkpoint, scene, synthetic_weights};

const TOP_K: usize = 4096;

type Samples = Rc<RefCell<BTreeMap<(usize, &'static str), Vec<f64>>>>;

/// A BEV with the structure of a real one: features where frustum columns land (a disc around
/// the ego thinning out with range), empty cells elsewhere; confidence in [0, 1) on non-empty
/// cells.
fn synthetic_bev(cfg: &ModelConfig, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Rng::new(seed);
    let (x, y, c) = (cfg.bev_x, cfg.bev_y, cfg.bev_channels());
    let n = x * y;
    let mut bev = vec![0.0f32; c * n];
    let mut conf = vec![0.0f32; n];
    for cell in 0..n {
        let (i, j) = (cell / x, cell % x);
        let (dx, dy) = (j as f64 + 0.5 - x as f64 / 2.0, i as f64 + 0.5 - y as f64 / 2.0);
        let r = (dx * dx + dy * dy).sqrt() / (x as f64 / 2.0);
        if r > 1.0 || rng.unit() < r * 0.6 {
            continue;
        }
        for ch in 0..c {
            bev[ch * n + cell] = rng.uniform(-1.5, 2.0) as f32;
        }
        conf[cell] = rng.unit() as f32;
    }
    (bev, conf)
}

/// `pool.bev` and `pool.confidence` of one frame: the front half on the built-in scene.
fn real_bev(base: &ModelConfig, blob: &AlignedBuf) -> (Vec<f32>, Vec<f32>) {
    struct Keep(Vec<f32>, Vec<f32>);
    impl Observer for Keep {
        fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: TensorData<'_>) {
            match name {
                TensorName::PoolBev => self.0 = data.iter().collect(),
                TensorName::PoolConfidence => self.1 = data.iter().collect(),
                _ => {}
            }
        }
    }
    let cfg = with_top_k(base, TOP_K);
    let sc = scene::synthetic_scene(&cfg, 0);
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    engine.set_calibration(&sc.calib).expect("calibration");
    let inputs = FrameInputs {
        radar_points: Some(&sc.radar_points),
        camera_neck: Some(&sc.neck.data),
        ..FrameInputs::default()
    };
    let mut keep = Keep(Vec::new(), Vec::new());
    let to_pool = StageRange::new(Stage::Camera, Stage::Pool).expect("range");
    engine.run(&inputs, to_pool, &mut keep).expect("front half");
    let nonempty = keep.1.iter().filter(|&&c| c > 0.0).count();
    println!("{} m: front half done, {nonempty} of {} cells non-empty", cfg.range_m(), cfg.bev_cells());
    (keep.0, keep.1)
}

fn sparse_aggregation(c: &mut Criterion) {
    let quick = std::env::var_os("CRN_BENCH_QUICK").is_some();
    let sparse_only = std::env::var_os("CRN_BENCH_SPARSE_ONLY").is_some();
    let synthetic = std::env::var("CRN_BENCH_BEV").is_ok_and(|v| v == "synthetic");
    println!(
        "BEV source: {}",
        if synthetic { "synthetic disc, random confidence" } else { "front half on the built-in scene" }
    );
    let ranges =
        [&CRN_R18_RANGE_51, &CRN_R18_RANGE_77, &CRN_R18_RANGE_102, &CRN_R18_RANGE_154, &CRN_R18_RANGE_205];
    let samples: Samples = Rc::new(RefCell::new(BTreeMap::new()));
    let mut ln = BTreeMap::new();
    let mut g = c.benchmark_group("sparse aggregation");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(5));
    for (ri, base) in ranges.iter().enumerate() {
        let sd = synthetic_weights::synthetic_state_dict(base, 0);
        let blob = AlignedBuf::new(&checkpoint::convert(base, &sd).expect("convert"));
        let (bev, conf) = if synthetic { synthetic_bev(base, ri as u64) } else { real_bev(base, &blob) };
        let inputs =
            FrameInputs { pool_bev: Some(&bev), pool_confidence: Some(&conf), ..FrameInputs::default() };
        let mfa = StageRange::new(Stage::Mfa, Stage::Mfa).expect("range");
        let range_m = base.range_m();
        for (mode, cfg) in [("dense", with_top_k(base, 0)), ("sparse", with_top_k(base, TOP_K))] {
            if mode == "dense" && (sparse_only || quick && ri >= 3) {
                continue;
            }
            let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
            let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
            if mode == "sparse" {
                let d = engine.run(&inputs, mfa, &mut NoObserver).expect("mfa").mfa;
                ln.insert(ri, (d.ln_cells, d.z_flushes));
            }
            let store = samples.clone();
            g.bench_function(format!("{range_m} m / MFA {mode}"), |b| {
                b.iter_custom(|iters| {
                    let t = Instant::now();
                    for _ in 0..iters {
                        engine.run(&inputs, mfa, &mut NoObserver).expect("mfa");
                    }
                    let d = t.elapsed();
                    store.borrow_mut().entry((ri, mode)).or_default().push(d.as_secs_f64() / iters as f64);
                    d
                })
            });
        }
        let mut top = vec![0u32; TOP_K];
        let store = samples.clone();
        g.bench_function(format!("{range_m} m / top-k {TOP_K} selection"), |b| {
            b.iter_custom(|iters| {
                let t = Instant::now();
                for _ in 0..iters {
                    select_top_k(&conf, &mut top).expect("top-k");
                }
                let d = t.elapsed();
                store.borrow_mut().entry((ri, "topk")).or_default().push(d.as_secs_f64() / iters as f64);
                d
            })
        });
    }
    g.finish();

    let median = |v: &Vec<f64>| {
        let mut v = v.clone();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let s = samples.borrow();
    let base_sparse = s.get(&(0, "sparse")).map(median);
    println!();
    println!(
        "| range | BEV cells | dense ms | sparse ms (N_k = {TOP_K}) | top-k ms | dense / sparse | \
         sparse(R) / sparse(51.2 m) | sparse: LN cells, z flushes |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (ri, cfg) in ranges.iter().enumerate() {
        let dense = s.get(&(ri, "dense")).map(median);
        let sparse = s.get(&(ri, "sparse")).map(median);
        let topk = s.get(&(ri, "topk")).map(median);
        let ms = |v: Option<f64>| v.map(|x| format!("{:.1}", x * 1e3)).unwrap_or_else(|| "–".into());
        let ratio = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => format!("{:.2}", a / b),
            _ => "–".into(),
        };
        let lz = ln.get(&ri).map(|(c, f)| format!("{c}, {f}")).unwrap_or_else(|| "–".into());
        println!(
            "| {} m | {}×{} = {} | {} | {} | {} | {} | {} | {} |",
            cfg.range_m(),
            cfg.bev_x,
            cfg.bev_y,
            cfg.bev_cells(),
            ms(dense),
            ms(sparse),
            ms(topk),
            ratio(dense, sparse),
            ratio(sparse, base_sparse),
            lz
        );
    }
}

criterion_group!(benches, sparse_aggregation);
criterion_main!(benches);
