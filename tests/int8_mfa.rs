use crn_core::config::{ModelConfig, TINY};
use crn_core::pipeline::{Engine, FrameInputs, Observer, Stage, StageRange, TensorName};
use crn_core::quant::QParams;
use crn_harness::aligned::AlignedBuf;
use crn_harness::calibration::CalibrationFile;
use crn_harness::checkpoint;
use crn_harness::fidelity::compare_tensor;
use crn_harness::int8::{activation_params, convert_int8, Int8Options};
use crn_harness::sequence::{calibrate_sequence, run_sequence, SequenceRun};
use crn_harness::synthetic_weights::synthetic_state_dict;
use std::collections::BTreeMap;

#[derive(Default)]
struct Layers {
    f32: BTreeMap<String, Vec<f32>>,
    out: Vec<f32>,
}

impl Observer for Layers {
    fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: &[f32]) {
        if name == TensorName::MfaOut {
            self.out.extend_from_slice(data);
        }
    }
    fn wants_layers(&self) -> bool {
        true
    }
    fn layer_output(&mut self, name: &str, data: &[f32]) {
        self.f32.entry(name.to_string()).or_default().extend_from_slice(data);
    }
}

fn calibration(cfg: &ModelConfig, f32_blob: &[u8]) -> CalibrationFile {
    let run = SequenceRun { seed: 1, frames: 4, images: true, to: Stage::Head };
    calibrate_sequence(cfg, f32_blob, &run, None).expect("calibrate")
}

/// `pool.bev` of each frame of the f32 run of seed 0.
fn bevs(cfg: &ModelConfig, f32_blob: &[u8], frames: usize) -> Vec<Vec<f32>> {
    let run = SequenceRun { seed: 0, frames, images: true, to: Stage::Mfa };
    let out = run_sequence(cfg, f32_blob, &run, |_| {}).expect("run");
    out.iter().map(|f| f.tensors["pool.bev"].clone()).collect()
}

/// MFA alone on each `pool.bev`.
fn mfa_alone(cfg: &ModelConfig, blob: &[u8], bevs: &[Vec<f32>]) -> Layers {
    let mut arena = AlignedBuf::zeroed(crn_core::plan::plan(cfg).arena_bytes);
    let blob = AlignedBuf::new(blob);
    let mut e = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    let range = StageRange::new(Stage::Mfa, Stage::Mfa).unwrap();
    let mut layers = Layers::default();
    for b in bevs {
        let inputs = FrameInputs { pool_bev: Some(b), ..FrameInputs::default() };
        e.run(&inputs, range, &mut layers).expect("mfa");
    }
    layers
}

#[test]
#[ignore]
fn diag_own_rounding() {
    let cfg = &TINY;
    let sd = synthetic_state_dict(cfg, 0);
    let blob = checkpoint::convert(cfg, &sd).unwrap();
    let calib = calibration(cfg, &blob);
    let act: BTreeMap<String, QParams> = activation_params(cfg, &calib, false).unwrap();
    let b = bevs(cfg, &blob, 3);
    let f = mfa_alone(cfg, &blob, &b);
    for (name, data) in &f.f32 {
        let key = if name.ends_with("norm_img") || name.ends_with("norm_pts") {
            "(mfa z union)"
        } else {
            name.as_str()
        };
        if let Some(q) = act.get(key) {
            let own: Vec<f32> = data.iter().map(|&v| q.dequantize(q.quantize(v)) as f32).collect();
            let c = compare_tensor(data, &own, None).unwrap();
            println!("{name:<50} own rounding rel L2 {:.3e}", c.rel_l2);
        }
    }
    let q8 = convert_int8(cfg, &sd, &calib, Int8Options::default()).unwrap();
    let g = mfa_alone(cfg, &q8, &b);
    let c = compare_tensor(&f.out, &g.out, None).unwrap();
    println!("mfa.out rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
}
