//! The reduced-precision paths against the f32 path on the built-in synthetic sequence.

use crn_core::config::{ModelConfig, TINY};
use crn_core::pipeline::Stage;
use crn_core::weights::blob::Precision;
use crn_harness::metrics::compare;
use crn_harness::sequence::{run_sequence, run_stage_alone, FrameOutputs, SequenceRun};
use crn_harness::{checkpoint, synthetic_weights};

fn outputs(cfg: &ModelConfig, precision: Precision, run: &SequenceRun) -> Vec<FrameOutputs> {
    let sd = synthetic_weights::synthetic_state_dict(cfg, 0);
    let blob = checkpoint::convert_to(cfg, &sd, precision).expect("convert");
    run_sequence(cfg, &blob, run, |_| {}).expect("run")
}

#[test]
fn f16_tracks_f32_at_every_stage() {
    let cfg = &TINY;
    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let a = outputs(cfg, Precision::F32, &run);
    let b = outputs(cfg, Precision::F16, &run);
    for (i, (fa, fb)) in a.iter().zip(&b).enumerate() {
        for (name, x) in &fa.tensors {
            let y = &fb.tensors[name];
            let r: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let c = compare(y, &r);
            println!("frame {i} {name:<18} {c}");
        }
    }
}

#[test]
fn f16_stage_alone() {
    let cfg = &TINY;
    let run = SequenceRun { frames: 3, ..SequenceRun::default() };
    let sd = synthetic_weights::synthetic_state_dict(cfg, 0);
    let b16 = checkpoint::convert_to(cfg, &sd, Precision::F16).expect("convert");
    let a = outputs(cfg, Precision::F32, &run);
    for stage in [Stage::Image, Stage::Camera, Stage::Radar, Stage::Rvt, Stage::Pool, Stage::Mfa, Stage::Temporal, Stage::Head] {
        let b = run_stage_alone(cfg, &b16, &run, &a, stage).expect("alone");
        for (i, (fa, fb)) in a.iter().zip(&b).enumerate() {
            for (name, y) in &fb.tensors {
                let x = &fa.tensors[name];
                let r: Vec<f64> = x.iter().map(|&v| v as f64).collect();
                let c = compare(y, &r);
                println!("alone frame {i} {name:<18} {c}");
            }
        }
    }
}
