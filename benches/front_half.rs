//! Per-stage latency of CRN-R18's front half on the host (one frame, six cameras).
//!
//! `cargo bench -p crn-benches --bench front_half` — criterion prints the median per stage.
//! Each stage runs alone from the tensors a full run produced, so stages are timed separately.

use criterion::{criterion_group, criterion_main, Criterion};
use crn_core::config::{ModelConfig, CRN_R18};
use crn_core::pipeline::{Engine, FrameInputs, NoObserver, Observer, Stage, StageRange, TensorName};
use crn_core::plan::plan;
use crn_harness::aligned::AlignedBuf;
use crn_harness::{checkpoint, scene, synthetic_weights};
use std::collections::BTreeMap;
use std::time::Duration;

struct Keep(ModelConfig, BTreeMap<&'static str, Vec<f32>>);

impl Observer for Keep {
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: &[f32]) {
        let full = self.1.entry(name.name()).or_insert_with(|| vec![0.0; name.len(&self.0)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&self.0);
        full[off..off + data.len()].copy_from_slice(data);
    }
}

fn front_half(c: &mut Criterion) {
    let cfg = CRN_R18;
    let sd = synthetic_weights::synthetic_state_dict(&cfg, 0);
    let blob = AlignedBuf::new(&checkpoint::convert(&cfg, &sd).expect("convert"));
    let sc = scene::synthetic_scene(&cfg, 0);
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    engine.set_calibration(&sc.calib).expect("calibration");
    let full_inputs = FrameInputs {
        radar_points: Some(&sc.radar_points),
        camera_neck: Some(&sc.neck.data),
        ..FrameInputs::default()
    };
    let mut keep = Keep(cfg, BTreeMap::new());
    engine.run(&full_inputs, StageRange::ALL, &mut keep).expect("full run");
    let t = |n: TensorName| Some(&keep.1[n.name()][..]);
    let inputs = FrameInputs {
        camera_context: t(TensorName::CameraContext),
        camera_depth: t(TensorName::CameraDepth),
        radar_context: t(TensorName::RadarContext),
        radar_occupancy: t(TensorName::RadarOccupancy),
        rvt_frustum: t(TensorName::RvtFrustum),
        ..full_inputs
    };

    let mut g = c.benchmark_group("crn-r18 front half (6 cameras)");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(20));
    g.bench_function("lut (calibration → lookup tables)", |b| {
        b.iter(|| engine.set_calibration(&sc.calib).expect("lut"))
    });
    for stage in [Stage::Camera, Stage::Radar, Stage::Rvt, Stage::Pool] {
        let range = StageRange::new(stage, stage).expect("range");
        g.bench_function(stage.name(), |b| {
            b.iter(|| engine.run(&inputs, range, &mut NoObserver).expect("run"))
        });
    }
    g.bench_function("whole front half", |b| {
        b.iter(|| engine.run(&full_inputs, StageRange::FRONT_HALF, &mut NoObserver).expect("run"))
    });
    g.finish();
}

criterion_group!(benches, front_half);
criterion_main!(benches);
