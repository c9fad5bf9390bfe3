//! Runs the engine over the built-in synthetic sequence and collects every stage output and the
//! detections of every frame: what the precision fidelity report and the golden-CRC tests
//! compare (f32 against f16 / int8 on the same scenes and the same weights).

use std::collections::BTreeMap;

use crn_core::config::ModelConfig;
use crn_core::pipeline::{
    Engine, FrameInputs, ImageInput, Observer, Stage, StageRange, TensorData, TensorName, TENSORS,
};
use crn_core::plan::plan;
use crn_core::stages::decode::Detection;

use crate::aligned::AlignedBuf;
use crate::calibration::{CalibrationFile, RangeCollector};
use crate::scene;

/// Every stage output (all cameras, by dotted name) and the detections of one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameOutputs {
    /// Full tensors by name (`camera.depth` holds all cameras).
    pub tensors: BTreeMap<&'static str, Vec<f32>>,
    /// Detections in decode order.
    pub detections: Vec<Detection>,
}

impl FrameOutputs {
    /// CRC32 of a tensor's little-endian f32 bytes (the firmware's and `crn run`'s CRC).
    pub fn crc(&self, name: &str) -> Option<u32> {
        self.tensors.get(name).map(|d| crc32_f32(d))
    }

    /// CRC32 of the detections (the engine's record bytes, [`Detection::crc_bytes`]).
    pub fn detections_crc(&self) -> u32 {
        let bytes: Vec<u8> = self.detections.iter().flat_map(|d| d.crc_bytes()).collect();
        crn_core::weights::blob::crc32(&bytes)
    }
}

/// CRC32 of the little-endian bytes of `data`.
pub fn crc32_f32(data: &[f32]) -> u32 {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    crn_core::weights::blob::crc32(&bytes)
}

/// An [`Observer`] that keeps every stage output and the detections.
pub struct Collector {
    cfg: ModelConfig,
    /// What was collected.
    pub out: FrameOutputs,
}

impl Collector {
    /// An empty collector for `cfg`.
    pub fn new(cfg: &ModelConfig) -> Self {
        Collector { cfg: *cfg, out: FrameOutputs::default() }
    }
}

impl Observer for Collector {
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        let full = self.out.tensors.entry(name.name()).or_insert_with(|| vec![0.0; name.len(&self.cfg)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&self.cfg);
        if let Some(dst) = full.get_mut(off..off + data.len()) {
            let _ = data.copy_to(dst); // same length by construction
        }
    }
    fn detections(&mut self, dets: &[Detection]) {
        self.out.detections.extend_from_slice(dets);
    }
}

/// What to run: the synthetic sequence of `seed`, `frames` keyframes, from raw images
/// (`images`, seed `seed·1000 + frame` as `crn run --images`) or from the scene's neck features,
/// through `to` (temporal fusion whenever the range reaches it).
#[derive(Clone, Copy, Debug)]
pub struct SequenceRun {
    /// Scene seed.
    pub seed: u64,
    /// Number of keyframes.
    pub frames: usize,
    /// Start at the image stage (raw images) instead of the camera stage (neck features).
    pub images: bool,
    /// Last stage.
    pub to: Stage,
}

impl Default for SequenceRun {
    fn default() -> Self {
        SequenceRun { seed: 0, frames: 3, images: true, to: Stage::Decode }
    }
}

/// Runs `blob` (any precision the engine reads) over the sequence; one [`FrameOutputs`] per
/// frame. `progress(frame)` is called after each frame.
pub fn run_sequence(
    cfg: &ModelConfig,
    blob: &[u8],
    run: &SequenceRun,
    progress: impl FnMut(usize),
) -> Result<Vec<FrameOutputs>, String> {
    let from = if run.images { Stage::Image } else { Stage::Camera };
    let range = StageRange::new(from, run.to).map_err(|e| e.to_string())?;
    collect(cfg, blob, run, range, |_| Vec::new(), |_| true, progress)
}

/// Runs `blob` (normally f32) over the sequence with a [`RangeCollector`] that also records the
/// layer outputs inside the stages ([`Observer::layer_output`]): the calibration of an int8
/// conversion ([`crate::int8::convert_int8`]). Stage inputs the engine reads but does not
/// produce (the supplied neck features when the run starts at the camera stage) are not added.
pub fn calibrate_sequence(
    cfg: &ModelConfig,
    blob: &[u8],
    run: &SequenceRun,
    percentile: Option<f64>,
) -> Result<CalibrationFile, String> {
    let from = if run.images { Stage::Image } else { Stage::Camera };
    let range = StageRange::new(from, run.to).map_err(|e| e.to_string())?;
    let mut rc = RangeCollector::new(percentile).map_err(|e| e.to_string())?;
    drive(cfg, blob, run, range, |_| Vec::new(), &mut rc, |_, _| {})?;
    let source = format!("synthetic sequence seed {}", run.seed);
    Ok(rc.to_file(cfg, run.frames, &source))
}

/// Runs `stage` of `blob` alone on every frame of the sequence, its inputs taken from
/// `reference` (the same sequence run end to end, usually in f32; frame for frame), so the
/// comparison with the reference shows the stage's own error, without what earlier stages
/// added. The temporal stage needs its MFA (and, in exact mode, its pooling) in the same run:
/// it runs from pool (exact) or MFA (streaming). The image stage reads the raw images.
pub fn run_stage_alone(
    cfg: &ModelConfig,
    blob: &[u8],
    run: &SequenceRun,
    reference: &[FrameOutputs],
    stage: Stage,
) -> Result<Vec<FrameOutputs>, String> {
    let from = match stage {
        Stage::Temporal if cfg.temporal.mode == crn_core::config::TemporalMode::Exact => Stage::Pool,
        Stage::Temporal => Stage::Mfa,
        s => s,
    };
    let range = StageRange::new(from, stage).map_err(|e| e.to_string())?;
    let supplied = |i: usize| -> Vec<(TensorName, &[f32])> {
        let Some(r) = reference.get(i) else { return Vec::new() };
        TENSORS
            .into_iter()
            .filter(|t| t.producer() < from)
            .filter_map(|t| r.tensors.get(t.name()).map(|d| (t, d.as_slice())))
            .collect()
    };
    // Only the stage's own outputs (a temporal run also reports its pool and MFA).
    let own = |name: &str| TENSORS.iter().any(|t| t.name() == name && t.producer() == stage);
    let out = collect(cfg, blob, run, range, supplied, own, |_| {})?;
    if out.len() != reference.len() {
        return Err(format!("{} reference frames for a {}-frame run", reference.len(), out.len()));
    }
    Ok(out)
}

/// [`drive`] with a [`Collector`]: one [`FrameOutputs`] per frame, keeping the outputs whose
/// name passes `keep`.
fn collect<'r>(
    cfg: &ModelConfig,
    blob: &[u8],
    run: &SequenceRun,
    range: StageRange,
    supplied: impl Fn(usize) -> Vec<(TensorName, &'r [f32])>,
    keep: impl Fn(&str) -> bool,
    mut progress: impl FnMut(usize),
) -> Result<Vec<FrameOutputs>, String> {
    let mut out = Vec::with_capacity(run.frames);
    let mut c = Collector::new(cfg);
    drive(cfg, blob, run, range, supplied, &mut c, |i, c| {
        let mut f = std::mem::take(&mut c.out);
        f.tensors.retain(|name, _| keep(name));
        out.push(f);
        progress(i);
    })?;
    Ok(out)
}

/// One engine over the sequence of `run` for `range`: raw images when the image stage runs,
/// the scene's neck features when the camera stage starts the range, ego poses when temporal
/// fusion runs, plus the tensors `supplied(frame)` (which override the scene's); `obs` sees
/// every frame, `frame_done(frame, obs)` is called after each.
fn drive<'r, O: Observer>(
    cfg: &ModelConfig,
    blob: &[u8],
    run: &SequenceRun,
    range: StageRange,
    supplied: impl Fn(usize) -> Vec<(TensorName, &'r [f32])>,
    obs: &mut O,
    mut frame_done: impl FnMut(usize, &mut O),
) -> Result<(), String> {
    let p = plan(cfg);
    let mut arena = AlignedBuf::zeroed(p.arena_bytes);
    let blob = AlignedBuf::new(blob);
    let mut engine =
        Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).map_err(|e| format!("weights: {e}"))?;
    let seq = scene::synthetic_sequence(cfg, run.seed, run.frames.max(1));
    engine.set_calibration(&seq[0].scene.calib).map_err(|e| format!("calibration: {e}"))?;
    for (i, f) in seq.iter().enumerate() {
        let raw;
        let images = if range.runs(Stage::Image) {
            raw = crate::images::raw_images(cfg, run.seed.wrapping_mul(1000) + i as u64);
            Some(ImageInput::Raw(&raw))
        } else {
            None
        };
        let extra = supplied(i);
        let mut inputs = FrameInputs {
            radar_points: Some(&f.scene.radar_points),
            camera_neck: (range.from == Stage::Camera).then_some(f.scene.neck.data.as_slice()),
            ego_pose: range.runs(Stage::Temporal).then_some(f.ego_pose),
            ..FrameInputs::default()
        };
        for &(t, d) in &extra {
            inputs = inputs.with_tensor(t, d);
        }
        engine.run_with_images(&inputs, images, range, obs).map_err(|e| format!("frame {i}: {e}"))?;
        frame_done(i, obs);
    }
    Ok(())
}

/// The tensor names a run over `range` produces, in stage order.
pub fn produced(range: StageRange) -> Vec<&'static str> {
    TENSORS.iter().filter(|t| range.runs(t.producer())).map(|t| t.name()).collect()
}

/// The frames' tensors concatenated per name (shape `[frames, len]`), for
/// [`crate::fidelity::compare_tensor_maps`]: one comparison per tensor over the whole sequence.
pub fn pooled(frames: &[FrameOutputs]) -> crate::TensorMap {
    let mut out = crate::TensorMap::new();
    for f in frames {
        for (name, data) in &f.tensors {
            let t = out
                .entry((*name).to_string())
                .or_insert_with(|| crate::Tensor { shape: vec![0, data.len()], data: Vec::new() });
            t.shape[0] += 1;
            t.data.extend_from_slice(data);
        }
    }
    out
}

/// How a precision is compared with f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Comparison {
    /// Both paths run end to end; every stage carries the errors of the stages before it.
    EndToEnd,
    /// Each stage of the path runs alone on the f32 path's inputs ([`run_stage_alone`]).
    StageAlone,
}

/// The f32 run and a reduced-precision run of the same weights over the sequence, compared
/// per tensor (pooled over frames) and, end to end, the detections of every frame matched
/// with the f32 detections (totals summed over frames).
pub fn fidelity_report(
    cfg: &ModelConfig,
    f32_blob: &[u8],
    blob: &[u8],
    precision: crate::fidelity::Precision,
    run: &SequenceRun,
    comparison: Comparison,
    mut progress: impl FnMut(&str),
) -> Result<crate::fidelity::FidelityReport, String> {
    use crate::fidelity::{compare_tensor_maps, match_detections, DetectionMatch, FidelityReport, MatchRule};
    let reference = run_sequence(cfg, f32_blob, run, |i| progress(&format!("f32 frame {i}")))?;
    let candidate = match comparison {
        Comparison::EndToEnd => {
            run_sequence(cfg, blob, run, |i| progress(&format!("{precision:?} frame {i}")))?
        }
        Comparison::StageAlone => {
            let from = if run.images { Stage::Image } else { Stage::Camera };
            let mut frames = vec![FrameOutputs::default(); reference.len()];
            for s in crn_core::pipeline::STAGES.into_iter().filter(|&s| s >= from && s <= run.to) {
                if s == Stage::Decode {
                    continue;
                }
                let alone = run_stage_alone(cfg, blob, run, &reference, s)?;
                for (f, a) in frames.iter_mut().zip(alone) {
                    f.tensors.extend(a.tensors);
                }
                progress(&format!("{precision:?} {} alone", s.name()));
            }
            frames
        }
    };
    // int8: the int8 stage outputs' errors also in their output LSBs.
    let lsb = crate::int8::stage_output_lsb(cfg, blob)?;
    let rows = compare_tensor_maps(&pooled(&reference), &pooled(&candidate), Some(&lsb));
    let detections = (comparison == Comparison::EndToEnd && run.to == Stage::Decode).then(|| {
        let rule = MatchRule::default();
        let mut total = DetectionMatch {
            total: 0,
            matched: 0,
            ratio: 1.0,
            pairs: Vec::new(),
            unmatched: Vec::new(),
            misses: Default::default(),
        };
        for (r, c) in reference.iter().zip(&candidate) {
            let m = match_detections(&r.detections, &c.detections, &rule);
            total.total += m.total;
            total.matched += m.matched;
            total.misses.add(&m.misses);
        }
        total.ratio = if total.total == 0 { 1.0 } else { total.matched as f64 / total.total as f64 };
        total
    });
    let how = match comparison {
        Comparison::EndToEnd => "end to end",
        Comparison::StageAlone => "each stage alone on the f32 inputs",
    };
    let mixed = match (precision, cfg.mfa_sparse()) {
        (crate::fidelity::Precision::Int8, false) => {
            "; int8 stages: image backbone and neck, DepthNet, radar stream, RVT, BEV pooling, MFA, temporal fusion, head (the decoder reads the head's real outputs and runs f32, docs/int8-contract.md §14, §15)"
        }
        (crate::fidelity::Precision::Int8, true) => {
            "; int8 stages: image backbone and neck, DepthNet, radar stream, RVT, BEV pooling, MFA, temporal fusion, head (sparse top-k MFA by §18.1; the decoder reads the head's real outputs and runs f32, docs/int8-contract.md §14, §15)"
        }
        _ => "",
    };
    let scenes = format!(
        "{}, synthetic sequence seed {}, {} frames, {} → {}, {how}{mixed}",
        cfg.name,
        run.seed,
        run.frames,
        if run.images { "image" } else { "camera" },
        run.to.name()
    );
    Ok(FidelityReport { precision, scenes, rows, detections })
}
