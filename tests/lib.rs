//! Shared helpers of the cross-crate integration tests (`[[test]]` targets of this package).

use std::collections::BTreeMap;

use crn_core::config::ModelConfig;
use crn_core::geometry::GeometryRule;
use crn_core::pipeline::{
    Engine, FrameDiagnostics, FrameInputs, ImageInput, Observer, StageRange, TensorData, TensorName,
};
use crn_core::plan::plan;
use crn_harness::aligned::AlignedBuf;
use crn_harness::metrics::{compare, Comparison};
use crn_harness::scene::Scene;
use crn_harness::{checkpoint, scene, synthetic_weights, TensorMap};

/// Weights (reference names and converted blob) and a scene for one configuration.
pub struct Setup {
    /// Configuration.
    pub cfg: ModelConfig,
    /// State dict with reference names (BN unfolded) — what the reference reads.
    pub state_dict: TensorMap,
    /// The engine blob converted from it.
    pub blob: AlignedBuf,
    /// The synthetic scene.
    pub scene: Scene,
}

impl Setup {
    /// Synthetic weights and scene of `seed`.
    pub fn new(cfg: &ModelConfig, seed: u64) -> Self {
        let state_dict = synthetic_weights::synthetic_state_dict(cfg, seed);
        let bytes = checkpoint::convert(cfg, &state_dict).expect("synthetic weights convert");
        Setup {
            cfg: *cfg,
            state_dict,
            blob: AlignedBuf::new(&bytes),
            scene: scene::synthetic_scene(cfg, seed),
        }
    }

    /// Frame inputs from the scene (points and neck features).
    pub fn inputs(&self) -> FrameInputs<'_> {
        FrameInputs {
            radar_points: Some(&self.scene.radar_points),
            camera_neck: Some(&self.scene.neck.data),
            ..FrameInputs::default()
        }
    }

    /// Like [`Setup::run`], with images for the image stage.
    pub fn run_with_images(
        &self,
        inputs: &FrameInputs<'_>,
        images: Option<ImageInput<'_>>,
        range: StageRange,
    ) -> crn_core::Result<(Outputs, FrameDiagnostics)> {
        let p = plan(&self.cfg);
        let mut arena = AlignedBuf::zeroed(p.arena_bytes);
        let mut engine = Engine::new(&self.cfg, self.blob.as_bytes(), arena.as_bytes_mut())?;
        engine.set_calibration(&self.scene.calib)?;
        let mut out = Outputs { cfg: self.cfg, tensors: BTreeMap::new() };
        let diag = engine.run_with_images(inputs, images, range, &mut out)?;
        Ok((out, diag))
    }

    /// Runs the engine over `inputs` for `range` and collects every stage output.
    pub fn run(
        &self,
        inputs: &FrameInputs<'_>,
        range: StageRange,
    ) -> crn_core::Result<(Outputs, FrameDiagnostics)> {
        self.run_with_rule(inputs, range, GeometryRule::Exact)
    }

    /// [`Setup::run`] with the lookup tables built under `rule`.
    pub fn run_with_rule(
        &self,
        inputs: &FrameInputs<'_>,
        range: StageRange,
        rule: GeometryRule,
    ) -> crn_core::Result<(Outputs, FrameDiagnostics)> {
        let p = plan(&self.cfg);
        let mut arena = AlignedBuf::zeroed(p.arena_bytes);
        let mut engine = Engine::new(&self.cfg, self.blob.as_bytes(), arena.as_bytes_mut())?;
        engine.set_geometry_rule(rule)?;
        engine.set_calibration(&self.scene.calib)?;
        let mut out = Outputs { cfg: self.cfg, tensors: BTreeMap::new() };
        let diag = engine.run(inputs, range, &mut out)?;
        Ok((out, diag))
    }
}

/// Stage outputs collected into full tensors by name.
pub struct Outputs {
    cfg: ModelConfig,
    /// Full tensors (all cameras) by dotted name.
    pub tensors: BTreeMap<&'static str, Vec<f32>>,
}

impl Outputs {
    /// A collected tensor; panics (test failure) if it was not produced.
    pub fn get(&self, t: TensorName) -> &[f32] {
        self.tensors.get(t.name()).unwrap_or_else(|| panic!("{} not produced", t.name()))
    }
}

impl Observer for Outputs {
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        let full = self.tensors.entry(name.name()).or_insert_with(|| vec![f32::NAN; name.len(&self.cfg)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&self.cfg);
        data.copy_to(&mut full[off..off + data.len()]).unwrap();
    }
}

/// Widens f32 data for the reference.
pub fn f64s(x: &[f32]) -> Vec<f64> {
    x.iter().map(|&v| v as f64).collect()
}

/// Compares, prints the worst case, and asserts the relative L2 bound.
pub fn assert_close(what: &str, candidate: &[f32], reference: &[f64], rel_l2_max: f64) -> Comparison {
    let c = compare(candidate, reference);
    println!("{what:<28} {c}");
    assert!(candidate.iter().all(|v| v.is_finite()), "{what}: non-finite output");
    assert!(c.rel_l2 <= rel_l2_max, "{what}: relative L2 {:.3e} > {rel_l2_max:.1e} ({c})", c.rel_l2);
    assert!(c.ref_norm > 0.0, "{what}: reference is all zero, the comparison would prove nothing");
    c
}

/// One weight-blob table entry: name, dtype byte, table and data offsets, data length (bytes).
pub struct BlobRegion {
    /// Entry name.
    pub name: String,
    /// Offset of the entry in the table (its name field first).
    pub base: usize,
    /// `blob::DType` byte.
    pub dtype: u8,
    /// Data offset from the blob start.
    pub at: usize,
    /// Data length in bytes.
    pub len: usize,
}

/// Every table entry of blob `bytes` (`docs/blob-format.md`), read from the raw bytes.
pub fn blob_regions(bytes: &[u8]) -> Vec<BlobRegion> {
    let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
    (0..u32_at(28))
        .map(|i| {
            let base = 64 + 160 * i;
            let name = String::from_utf8_lossy(&bytes[base..base + 96]).trim_end_matches('\0').to_string();
            BlobRegion {
                name,
                base,
                dtype: bytes[base + 96],
                at: u32_at(base + 116),
                len: u32_at(base + 120),
            }
        })
        .collect()
}

/// The table entry `name` of blob `bytes` (panics if there is none).
pub fn blob_entry(bytes: &[u8], name: &str) -> BlobRegion {
    blob_regions(bytes).into_iter().find(|r| r.name == name).unwrap_or_else(|| panic!("no entry {name}"))
}

/// A copy of `bytes` with the i32 at `at` rewritten to `v` and the CRC resealed.
pub fn patched_i32(bytes: &[u8], at: usize, v: i32) -> Vec<u8> {
    let mut bad = bytes.to_vec();
    bad[at..at + 4].copy_from_slice(&v.to_le_bytes());
    checkpoint::reseal(&mut bad);
    bad
}

/// A copy of `bytes` whose entry `name` (a per-tensor parameter) has zero point `zp`, resealed.
pub fn patched_zero_point(bytes: &[u8], name: &str, zp: i32) -> Vec<u8> {
    patched_i32(bytes, blob_entry(bytes, name).base + crn_core::weights::blob::entry::ZERO_POINT, zp)
}

/// A copy of `bytes` with the last letter of entry `name`'s name replaced (the entry is then
/// missing under its name), resealed.
pub fn renamed_entry(bytes: &[u8], name: &str) -> Vec<u8> {
    let mut bad = bytes.to_vec();
    bad[blob_entry(bytes, name).base + name.len() - 1] = b'X';
    checkpoint::reseal(&mut bad);
    bad
}

/// Values of `plane` that are `acc · unit` for an integer accumulator `acc` (|acc| < 2^24, the
/// f32 product bit for bit: the real-output boundary of int8-contract §15), and the others:
/// (on the grid, off it).
pub fn accumulator_grid(plane: &[f32], unit: f32) -> (usize, usize) {
    let on = plane
        .iter()
        .filter(|&&v| {
            let acc = (v / unit).round();
            acc.abs() < 16_777_216.0 && (acc * unit).to_bits() == v.to_bits()
        })
        .count();
    (on, plane.len() - on)
}

/// `n` corrupted copies of `good`: each overwrites one byte of a random region (0x80, 0x7f,
/// 0xff or a random byte; xorshift64 from `seed`), reseals the CRC and hands the bytes to
/// `run`, which reports whether the engine ran (true) or returned a typed error (false; a panic
/// fails the test). Returns (ran, rejected).
pub fn corrupt_and_run(
    good: &[u8],
    regions: &[BlobRegion],
    n: usize,
    seed: u64,
    mut run: impl FnMut(&[u8]) -> bool,
) -> (usize, usize) {
    assert!(!regions.is_empty());
    let mut rng = seed;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut ok, mut err) = (0, 0);
    for _ in 0..n {
        let r = &regions[next() as usize % regions.len()];
        let mut bad = good.to_vec();
        let i = r.at + next() as usize % r.len.max(1);
        bad[i] = match next() % 4 {
            0 => 0x80,
            1 => 0x7f,
            2 => 0xff,
            _ => next() as u8,
        };
        checkpoint::reseal(&mut bad);
        if run(&bad) {
            ok += 1;
        } else {
            err += 1;
        }
    }
    println!("{ok} corrupted blobs ran, {err} were rejected with an error");
    (ok, err)
}

/// The synthetic weights of `cfg` (seed 0) as an f32 blob.
pub fn f32_blob(cfg: &ModelConfig) -> Vec<u8> {
    checkpoint::convert(cfg, &synthetic_weights::synthetic_state_dict(cfg, 0)).expect("convert")
}

/// The synthetic weights of `cfg` (seed 0) as an int8 blob, calibrated on the default
/// calibration run of seed 0 (`crn_harness::int8::default_calibration_run`).
pub fn int8_blob(cfg: &ModelConfig) -> Vec<u8> {
    let sd = synthetic_weights::synthetic_state_dict(cfg, 0);
    let opts = crn_harness::int8::Int8Options::default();
    crn_harness::int8::convert_with_default_calibration(cfg, &sd, None, 0, opts).expect("int8 convert")
}

/// Stage outputs and layer outputs of runs, per camera (`Observer::stage_begin` sets it): the
/// f32 layers' values, the int8 layers' codes with their parameters.
#[derive(Default)]
pub struct LayerCollector {
    /// Camera of the stage running now (0 for the BEV stages).
    pub camera: usize,
    /// Stage tensors as real values, in call order.
    pub stages: BTreeMap<&'static str, Vec<f32>>,
    /// f32 layer outputs by (name, camera), in call order.
    pub f32: BTreeMap<(String, usize), Vec<f32>>,
    /// int8 layer outputs by (name, camera): codes and parameters.
    pub int8: BTreeMap<(String, usize), (Vec<i8>, crn_core::quant::QParams)>,
}

impl LayerCollector {
    /// A layer's f32 outputs pooled over cameras (camera order, then call order).
    pub fn f32_all(&self, name: &str) -> Vec<f32> {
        self.f32.iter().filter(|((n, _), _)| n == name).flat_map(|(_, v)| v.iter().copied()).collect()
    }
    /// A layer's int8 codes pooled over cameras, with the parameters (of the last camera).
    pub fn codes_all(&self, name: &str) -> Option<(Vec<i8>, crn_core::quant::QParams)> {
        let mut out = Vec::new();
        let mut q = None;
        for ((n, _), (v, p)) in &self.int8 {
            if n == name {
                out.extend_from_slice(v);
                q = Some(*p);
            }
        }
        q.map(|q| (out, q))
    }
    /// A layer's int8 outputs dequantized (`QParams::dequantize`), pooled over cameras.
    pub fn int8_all(&self, name: &str) -> Option<(Vec<f32>, crn_core::quant::QParams)> {
        self.codes_all(name).map(|(v, q)| (v.iter().map(|&c| q.dequantize(c) as f32).collect(), q))
    }
    /// Names of the int8 layers seen.
    pub fn int8_names(&self) -> std::collections::BTreeSet<&str> {
        self.int8.keys().map(|(n, _)| n.as_str()).collect()
    }
}

impl Observer for LayerCollector {
    fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: TensorData<'_>) {
        self.stages.entry(name.name()).or_default().extend(data.iter());
    }
    fn stage_begin(&mut self, _: crn_core::pipeline::Stage, camera: Option<usize>) {
        self.camera = camera.unwrap_or(0);
    }
    fn wants_layers(&self) -> bool {
        true
    }
    fn layer_output(&mut self, name: &str, data: &[f32]) {
        self.f32.entry((name.to_string(), self.camera)).or_default().extend_from_slice(data);
    }
    fn layer_output_i8(&mut self, name: &str, data: &[i8], q: crn_core::quant::QParams) {
        let e = self.int8.entry((name.to_string(), self.camera)).or_insert_with(|| (Vec::new(), q));
        e.0.extend_from_slice(data);
    }
}
