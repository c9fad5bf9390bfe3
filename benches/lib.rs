//! Benchmarks live in the `[[bench]]` targets of this package; this library holds what they
//! share: the built-in weights and scene of a configuration, and an observer that keeps every
//! stage output as a full tensor (so a stage can be timed alone from a full run's tensors).

use std::collections::BTreeMap;

use crn_core::config::ModelConfig;
use crn_core::pipeline::{FrameInputs, Observer, TensorData, TensorName};
use crn_harness::aligned::AlignedBuf;
use crn_harness::scene::Scene;
use crn_harness::{checkpoint, scene, synthetic_weights};

/// The built-in weights (as an engine blob) and scene of `cfg`, seed 0.
pub struct Setup {
    /// Engine weight blob.
    pub blob: AlignedBuf,
    /// Synthetic scene on the nuScenes rig.
    pub scene: Scene,
}

impl Setup {
    /// Weights and scene of `cfg` (panics on a harness bug: benches have no error path).
    pub fn new(cfg: &ModelConfig) -> Self {
        Self::with_precision(cfg, crn_core::weights::blob::Precision::F32)
    }

    /// The same weights converted to a float `precision` (f32 or f16).
    pub fn with_precision(cfg: &ModelConfig, precision: crn_core::weights::blob::Precision) -> Self {
        let sd = synthetic_weights::synthetic_state_dict(cfg, 0);
        let bytes = match precision {
            // int8: calibrated on the synthetic sequence of seed 1 (docs/int8-contract.md §14).
            crn_core::weights::blob::Precision::Int8 => {
                crn_harness::int8::convert_with_default_calibration(cfg, &sd, None, 0, Default::default())
                    .expect("int8 convert")
            }
            p => checkpoint::convert_to(cfg, &sd, p).expect("convert"),
        };
        let blob = AlignedBuf::new(&bytes);
        Setup { blob, scene: scene::synthetic_scene(cfg, 0) }
    }

    /// The scene's radar points and neck features as engine inputs.
    pub fn inputs(&self) -> FrameInputs<'_> {
        FrameInputs {
            radar_points: Some(&self.scene.radar_points),
            camera_neck: Some(&self.scene.neck.data),
            ..FrameInputs::default()
        }
    }
}

/// Keeps every stage output as a full tensor (all cameras), by name.
pub struct Keep {
    cfg: ModelConfig,
    /// Full tensors by dotted name.
    pub tensors: BTreeMap<&'static str, Vec<f32>>,
}

impl Keep {
    /// An empty collector for `cfg`.
    pub fn new(cfg: &ModelConfig) -> Self {
        Keep { cfg: *cfg, tensors: BTreeMap::new() }
    }

    /// `base` with every kept tensor supplied, so any stage can start from them.
    pub fn inputs<'a>(&'a self, base: FrameInputs<'a>) -> FrameInputs<'a> {
        let mut inputs = base;
        for (name, data) in &self.tensors {
            if let Some(t) = TensorName::from_name(name) {
                inputs = inputs.with_tensor(t, data);
            }
        }
        inputs
    }
}

impl Observer for Keep {
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        let full = self.tensors.entry(name.name()).or_insert_with(|| vec![0.0; name.len(&self.cfg)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&self.cfg);
        data.copy_to(&mut full[off..off + data.len()]).expect("same length");
    }
}
