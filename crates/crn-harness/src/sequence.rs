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
    // Only the stage's own outputs (a temporal run also reports its pool and MFA).
    let own = |name: &str| TENSORS.iter().any(|t| t.name() == name && t.producer() == stage);
    let out = collect(cfg, blob, run, range, produced_before(reference, from), own, |_| {})?;
    if out.len() != reference.len() {
        return Err(format!("{} reference frames for a {}-frame run", reference.len(), out.len()));
    }
    Ok(out)
}

/// The tensors of `frames[i]` that stages before `from` produce: what a run starting at `from`
/// is supplied with.
fn produced_before<'r>(
    frames: &'r [FrameOutputs],
    from: Stage,
) -> impl Fn(usize) -> Vec<(TensorName, &'r [f32])> + 'r {
    move |i| {
        let Some(r) = frames.get(i) else { return Vec::new() };
        TENSORS
            .into_iter()
            .filter(|t| t.producer() < from)
            .filter_map(|t| r.tensors.get(t.name()).map(|d| (t, d.as_slice())))
            .collect()
    }
}

/// The stages at which one path can hand over to another for the rest of the run (through
/// `run.to`): every stage after the first of the run, except those whose state the stage
/// before builds in the same run. Temporal fusion runs with its MFA (exact mode: also with
/// its pooling, which fills the feature ring), so neither `temporal` nor, in exact mode,
/// `mfa` is a handover point.
pub fn handover_stages(cfg: &ModelConfig, run: &SequenceRun) -> Vec<Stage> {
    let first = if run.images { Stage::Image } else { Stage::Camera };
    let exact = cfg.temporal.mode == crn_core::config::TemporalMode::Exact;
    crn_core::pipeline::STAGES
        .into_iter()
        .filter(|&s| s > first && s <= run.to)
        .filter(|&s| s != Stage::Temporal && !(exact && s == Stage::Mfa && run.to >= Stage::Temporal))
        .collect()
}

/// `Ok` when `from` is one of [`handover_stages`], else an error naming them.
pub fn check_handover(cfg: &ModelConfig, run: &SequenceRun, from: Stage) -> Result<(), String> {
    let all = handover_stages(cfg, run);
    if all.contains(&from) {
        return Ok(());
    }
    Err(format!(
        "cannot hand over at {} ({} temporal fusion, from {} through {}): use one of {}",
        from.name(),
        if cfg.temporal.mode == crn_core::config::TemporalMode::Exact { "exact" } else { "streaming" },
        if run.images { "image" } else { "camera" },
        run.to.name(),
        all.iter().map(|s| s.name()).collect::<Vec<_>>().join(", ")
    ))
}

/// Runs `blob` from stage `from` through `run.to` on every frame of the sequence, supplied
/// with the tensors that the stages before `from` produced in `upstream` (the same sequence,
/// frame for frame, usually run in another precision): the second half of a run that hands
/// over from one path to another at `from`. `from` must be one of [`handover_stages`].
pub fn run_from(
    cfg: &ModelConfig,
    blob: &[u8],
    run: &SequenceRun,
    upstream: &[FrameOutputs],
    from: Stage,
) -> Result<Vec<FrameOutputs>, String> {
    check_handover(cfg, run, from)?;
    let range = StageRange::new(from, run.to).map_err(|e| e.to_string())?;
    let out = collect(cfg, blob, run, range, produced_before(upstream, from), |_| true, |_| {})?;
    if out.len() != upstream.len() {
        return Err(format!("{} upstream frames for a {}-frame run", upstream.len(), out.len()));
    }
    Ok(out)
}

/// The detections of every frame of `candidate` matched with those of `reference`
/// ([`crate::fidelity::match_detections`] with the rule), totals summed over frames.
pub fn match_sequence(
    reference: &[FrameOutputs],
    candidate: &[FrameOutputs],
) -> crate::fidelity::DetectionMatch {
    use crate::fidelity::{match_detections, DetectionMatch, MatchRule};
    let rule = MatchRule::default();
    let mut total = DetectionMatch {
        total: 0,
        matched: 0,
        ratio: 1.0,
        pairs: Vec::new(),
        unmatched: Vec::new(),
        misses: Default::default(),
    };
    for (r, c) in reference.iter().zip(candidate) {
        let m = match_detections(&r.detections, &c.detections, &rule);
        total.total += m.total;
        total.matched += m.matched;
        total.misses.add(&m.misses);
    }
    total.ratio = if total.total == 0 { 1.0 } else { total.matched as f64 / total.total as f64 };
    total
}

/// One handover point of the error budget ([`error_budget`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct BudgetRow {
    /// The stage at which the paths hand over.
    pub stage: &'static str,
    /// The candidate path before `stage`, f32 from it: what the stages before `stage` cost.
    pub candidate_then_f32: BudgetMatch,
    /// f32 before `stage`, the candidate path from it: what `stage` and the stages after it
    /// cost on their own.
    pub f32_then_candidate: BudgetMatch,
}

/// Detections matched with the f32 run's (the rule), summed over frames.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct BudgetMatch {
    /// f32 detections with score above the rule's threshold.
    pub total: usize,
    /// Of those, matched.
    pub matched: usize,
    /// `matched / total` (1 when there are none).
    pub ratio: f64,
}

impl From<&crate::fidelity::DetectionMatch> for BudgetMatch {
    fn from(m: &crate::fidelity::DetectionMatch) -> Self {
        BudgetMatch { total: m.total, matched: m.matched, ratio: m.ratio }
    }
}

/// The detection error budget of a reduced-precision path ([`error_budget`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ErrorBudget {
    /// The candidate path end to end.
    pub end_to_end: BudgetMatch,
    /// One row per handover stage, in stage order.
    pub rows: Vec<BudgetRow>,
}

/// The detection error budget of the path of `blob` against `f32_blob` (same weights) over
/// `run` (through decode): its end-to-end detection match and, for each stage `s` of `stages`
/// (default: [`handover_stages`]), the detections of two mixed runs matched with the f32
/// detections: the candidate path up to `s` and f32 from it, and f32 up to `s` and the
/// candidate from it. The two columns show which part of the network loses the detections;
/// at `head` the second column is the head (and the decoder) alone.
pub fn error_budget(
    cfg: &ModelConfig,
    f32_blob: &[u8],
    blob: &[u8],
    run: &SequenceRun,
    stages: Option<&[Stage]>,
    mut progress: impl FnMut(&str),
) -> Result<ErrorBudget, String> {
    if run.to != Stage::Decode {
        return Err(format!(
            "the error budget matches detections: run through decode, not {}",
            run.to.name()
        ));
    }
    let all = handover_stages(cfg, run);
    let stages = stages.unwrap_or(&all);
    // Every stage is checked before the first run.
    for &s in stages {
        check_handover(cfg, run, s)?;
    }
    progress("budget: f32 end to end");
    let reference = run_sequence(cfg, f32_blob, run, |_| {})?;
    progress("budget: candidate end to end");
    let candidate = run_sequence(cfg, blob, run, |_| {})?;
    let mut rows = Vec::with_capacity(stages.len());
    for &s in stages {
        progress(&format!("budget: handover at {}", s.name()));
        let tail_f32 = run_from(cfg, f32_blob, run, &candidate, s)?;
        let tail_candidate = run_from(cfg, blob, run, &reference, s)?;
        rows.push(BudgetRow {
            stage: s.name(),
            candidate_then_f32: (&match_sequence(&reference, &tail_f32)).into(),
            f32_then_candidate: (&match_sequence(&reference, &tail_candidate)).into(),
        });
    }
    Ok(ErrorBudget { end_to_end: (&match_sequence(&reference, &candidate)).into(), rows })
}

/// The error budget as an aligned text table (`what`: the candidate path's name, e.g. `int8`).
pub fn error_budget_text(what: &str, budget: &ErrorBudget) -> String {
    let pct = |m: &BudgetMatch| format!("{:.2} % ({}/{})", 100.0 * m.ratio, m.matched, m.total);
    let a = format!("{what} before, f32 from");
    let b = format!("f32 before, {what} from");
    let table: Vec<Vec<String>> = budget
        .rows
        .iter()
        .map(|r| vec![r.stage.to_string(), pct(&r.candidate_then_f32), pct(&r.f32_then_candidate)])
        .collect();
    format!(
        "error budget: f32 detections matched when the {what} and f32 paths hand over at a stage (same rule; {what} end to end: {})\n{}",
        pct(&budget.end_to_end),
        crate::report::text_table(&["handover at", &a, &b], &table)
    )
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
    use crate::fidelity::{compare_tensor_maps, FidelityReport};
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
    let detections = (comparison == Comparison::EndToEnd && run.to == Stage::Decode)
        .then(|| match_sequence(&reference, &candidate));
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
