//! `crn`: run CRN stages, print the memory plan, convert and synthesise weights.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use crn_core::config::TemporalMode;
use crn_core::config::{self, ModelConfig};
use crn_core::pipeline::{
    Engine, FrameInputs, ImageInput, Observer, Stage, StageRange, TensorData, TensorName,
};
use crn_core::plan::{plan, plan_for, Plan};
use crn_core::stages::decode::Detection;
use crn_core::weights::blob;
use crn_harness::aligned::AlignedBuf;
use crn_harness::tensor::{read_safetensors, write_safetensors, Tensor, TensorMap};
use crn_harness::{bev_png, checkpoint, inputs, nuscenes, scene, synthetic_weights};
use serde_json::json;

mod calibrate;
mod configs;
mod dataset;
mod eval;
mod picture;
mod trained;
mod world_scene;

#[derive(Parser)]
#[command(name = "crn", version, about = "CRN (Camera Radar Net) inference engine: run, plan, convert")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the stages of one frame or a sequence of frames (default: camera images to
    /// detections of the trained `tiny` weights on the world's first validation scene) and
    /// print a summary of every stage output.
    Run(Box<RunArgs>),
    /// Print the arena plan of a configuration (buffers of `--precision`) and its arena in f32,
    /// f16 and int8 side by side.
    Plan {
        /// Configuration name (see `crn configs`).
        #[arg(long, default_value = "crn-r18")]
        config: String,
        /// Precision whose buffers are listed: `f32`, `f16` or `int8`.
        #[arg(long, default_value = "f32")]
        precision: String,
        /// MFA queries: a number N_k (sparse top-k) or `all` (dense). Default: the
        /// configuration's own.
        #[arg(long)]
        top_k: Option<String>,
        /// Temporal fusion mode: `exact` or `streaming` (default: the configuration's own).
        #[arg(long)]
        temporal: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Check a safetensors checkpoint (reference names), fold BN and write the engine blob.
    Convert {
        /// Configuration name.
        #[arg(long, default_value = "crn-r18")]
        config: String,
        /// Input safetensors with the reference state_dict names.
        #[arg(long)]
        weights: PathBuf,
        /// Output blob.
        #[arg(long)]
        out: PathBuf,
        /// Blob precision: `f32`, `f16` (weights rounded once to the nearest f16) or `int8`
        /// (the head quantized with `--calibration`, the other stages f16:
        /// docs/int8-contract.md §14).
        #[arg(long, default_value = "f32")]
        precision: String,
        /// int8: the calibration file (`crn calibrate`) of the activation ranges.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// int8: quantize to the calibrated percentile range instead of min/max (the file must
        /// record percentiles: `crn calibrate --percentile P`).
        #[arg(long)]
        percentile: bool,
        /// int8: requantization rounding, `single` (one rounding, ties toward +∞) or `double`
        /// (TFLite / CMSIS-NN).
        #[arg(long, default_value = "single")]
        rounding: String,
    },
    /// Write the built-in synthetic weights (reference names) and/or scene inputs to files.
    Synth {
        /// Configuration name.
        #[arg(long, default_value = "crn-r18")]
        config: String,
        /// Seed of the weights and the scene.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where to write the weights (safetensors, reference names, BN unfolded).
        #[arg(long)]
        weights_out: Option<PathBuf>,
        /// Where to write the scene inputs (safetensors, README tensor names).
        #[arg(long)]
        inputs_out: Option<PathBuf>,
    },
    /// Run the f32 model over calibration scenes and write per-tensor ranges (min, max,
    /// percentiles) for the int8 converter.
    Calibrate(Box<calibrate::CalibrateArgs>),
    /// Write scenes of the synthetic driving world (rendered cameras, simulated radar, ground
    /// truth) as a dataset for a configuration, or a preview picture of one keyframe.
    Dataset(Box<dataset::DatasetArgs>),
    /// nuScenes detection metrics (mAP, NDS, AP per class, TP errors) of a detection file on a
    /// dataset's ground truth.
    Eval(Box<eval::EvalArgs>),
    /// List the shipped configurations (`--json`: every field, for the training tools).
    Configs {
        /// Print every field of every configuration as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Reports. `targets`: per firmware target and configuration, section sizes, stack
    /// high-water, arena, executed instructions per stage and host equality, read from the
    /// results the host-equality test writes (`cargo test -p crn-tests --test targets`).
    /// `fidelity`: a reduced precision against f32 on the built-in synthetic sequence (same
    /// weights), per stage tensor: relative L2, max-abs, cosine; detections matched.
    Report {
        /// Which report: `targets` or `fidelity`.
        which: String,
        #[command(flatten)]
        fidelity: FidelityArgs,
        /// Directory of the `*.json` results (default: `$CARGO_TARGET_DIR/crn-targets` or
        /// `target/crn-targets`).
        #[arg(long)]
        results: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    /// Configuration name.
    #[arg(long, default_value = "crn-r18")]
    config: String,
    /// Weights: a safetensors checkpoint with reference names, an engine blob, or `random`
    /// (the built-in synthetic weights of `--seed`). Default: the trained `tiny` weights built
    /// into the binary (`weights/tiny.safetensors`) on configurations with `tiny`'s weight
    /// shapes (`tiny`, `tiny-sparse`, any `--top-k` or `--temporal`), else `random`.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Precision of the run: `f32`, `f16` or `int8` (the synthetic or safetensors weights are
    /// converted to it; a blob must already be of it).
    #[arg(long, default_value = "f32")]
    precision: String,
    /// int8 from synthetic or safetensors weights: the calibration file (`crn calibrate`).
    /// Default: calibrate the f32 model on the built-in synthetic sequence of `--seed` + 1
    /// (4 keyframes) first.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Inputs safetensors (calibration, radar points, neck features, `camera.image`, `ego.pose`
    /// or any stage tensor) or a `crn dataset` directory. Repeat for a sequence (one file per
    /// keyframe, in order). Default: `--frames` frames of the built-in `--scene`.
    #[arg(long)]
    inputs: Vec<PathBuf>,
    /// Built-in scene without `--inputs`: `world` (default: validation scene `--world-seed` of
    /// the synthetic world, generated in memory exactly as `crn dataset --split val` writes it:
    /// camera images, radar, ground truth) or `synthetic` (the synthetic sequence of `--seed`:
    /// planar ego motion on the nuScenes rig, neck features, no ground truth).
    #[arg(long)]
    scene: Option<String>,
    /// `--scene world`: which validation scene (world seed 1e9 + N, as `crn dataset --split
    /// val --seed N`). Default 0.
    #[arg(long)]
    world_seed: Option<u64>,
    /// Frames of the built-in scene (keyframes of the world scene at 2 Hz, or frames of the
    /// synthetic sequence).
    #[arg(long, default_value_t = 1)]
    frames: usize,
    /// Start from camera images (Stage `image`: pre-processing, ResNet backbone and neck): the
    /// built-in synthetic raw 1600×900 images with `--scene synthetic`, else `camera.image` or
    /// `camera.pixels` of the frames (which start there anyway when they have no neck features).
    #[arg(long)]
    images: bool,
    /// Temporal fusion mode: `exact` (re-pool the past keyframes) or `streaming` (warp cached
    /// MFA outputs). Default: the configuration's own (exact).
    #[arg(long)]
    temporal: Option<String>,
    /// `off`: run every frame without its radar points (each camera then gets the engine's
    /// dummy point, as the reference does for a camera without radar): the camera-only
    /// ablation, or a radar failure. Default `on`.
    #[arg(long, default_value = "on")]
    radar: String,
    /// Lookup-table geometry: `exact` (f64, the default) or `reference-fp16` (the reference
    /// code's fp16 rounding of the frustum points, CRN-SPEC §13: what a network trained with
    /// the reference code saw; docs/front-half-rules.md).
    #[arg(long, default_value = "exact")]
    geometry: String,
    /// `on`: use the inputs' per-camera capture poses (`ego.pose_cam`, N×4×4, ego → global
    /// when each camera fired) in the radar projection and exact temporal fusion, as the
    /// reference does (a frame without them keeps one pose for all cameras). Default `off`:
    /// one pose per frame (`ego.pose`), as the shipped `tiny` weights were trained.
    #[arg(long, default_value = "off")]
    camera_poses: String,
    /// Write every stage output (and the inputs the run read) to this safetensors file; a
    /// sequence writes one file per frame, `<stem>-<frame>.<ext>`.
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Write the detections of every frame as a nuScenes detection submission (JSON).
    #[arg(long)]
    detections: Option<PathBuf>,
    /// Draw the last frame's BEV (heatmap underneath, radar points, boxes with headings) to
    /// this PNG file. Frames with ground truth (`gt.boxes`, `gt.labels`: the world scene, a
    /// dataset) get the six camera images above two BEV panels, ground truth | detections.
    #[arg(long)]
    bev_png: Option<PathBuf>,
    /// Boxes drawn in the BEV picture: detections with at least this score (at most 200, best
    /// first).
    #[arg(long, default_value_t = 0.3)]
    bev_min_score: f32,
    /// First stage to run (a stage name, or a tensor name: start right after its producer).
    #[arg(long)]
    from: Option<String>,
    /// Last stage to run (a stage name, or a tensor name: stop after its producer).
    #[arg(long)]
    to: Option<String>,
    /// Seed of the random weights and of the synthetic scene.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    json: bool,
    /// MFA queries: a number N_k (sparse top-k; N_k ≥ cells selects every cell) or `all`
    /// (dense, the reference). Default: the configuration's own. The weights do not depend on it.
    #[arg(long)]
    top_k: Option<String>,
    /// Run MFA a second time from this run's `pool.bev` with another `--top-k` choice (e.g.
    /// `--top-k 4096 --also-top-k all`), and print both timings and how the two outputs agree
    /// at the cells the sparse run selected. A sparse second run needs a sparse first run (it
    /// reuses `pool.confidence`).
    #[arg(long)]
    also_top_k: Option<String>,
}

/// `cfg` with the `--top-k` choice applied.
fn apply_top_k(cfg: &ModelConfig, top_k: Option<&str>) -> Res<ModelConfig> {
    match top_k {
        None => Ok(*cfg),
        Some("all" | "dense") => Ok(config::with_top_k(cfg, 0)),
        Some(v) => {
            let k: usize = v.parse().map_err(|_| format!("--top-k {v:?}: expected a number or `all`"))?;
            Ok(config::with_top_k(cfg, k))
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = match cli.cmd {
        Cmd::Run(a) => run(*a),
        Cmd::Calibrate(a) => calibrate::calibrate(*a),
        Cmd::Dataset(a) => dataset::dataset(*a),
        Cmd::Eval(a) => eval::eval(*a),
        Cmd::Plan { config, precision, json, top_k, temporal } => parse_precision(&precision)
            .and_then(|p| cmd_plan(&config, p, json, top_k.as_deref(), temporal.as_deref())),
        Cmd::Convert { config, weights, out, precision, calibration, percentile, rounding } => {
            parse_precision(&precision).and_then(|p| {
                let int8 = Int8Choice { calibration, percentile, rounding };
                convert(&config, &weights, &out, p, &int8)
            })
        }
        Cmd::Synth { config, seed, weights_out, inputs_out } => synth(&config, seed, weights_out, inputs_out),
        Cmd::Report { which, fidelity: f, results } => {
            if which == "fidelity" {
                fidelity(&f)
            } else {
                report(&which, f.json, results)
            }
        }
        Cmd::Configs { json } => configs::configs(json),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("crn: {e}");
            ExitCode::FAILURE
        }
    }
}

type Res<T> = Result<T, String>;

fn config_by_name(name: &str) -> Res<&'static ModelConfig> {
    config::by_name(name).ok_or_else(|| {
        let names: Vec<_> = config::ALL_CONFIGS.iter().map(|c| c.name).collect();
        let tests: Vec<_> = config::TEST_CONFIGS.iter().map(|c| c.name).collect();
        format!(
            "unknown configuration {name:?}; known: {} (test configurations: {})",
            names.join(", "),
            tests.join(", ")
        )
    })
}

fn step_name(s: crn_core::plan::Step) -> String {
    format!("{s:?}")
}

fn plan_json(cfg: &ModelConfig, p: &Plan) -> serde_json::Value {
    let buffers: Vec<_> = p
        .buffers
        .iter()
        .map(|b| {
            json!({
                "name": b.spec.name,
                "shape": &b.spec.shape[..b.spec.rank],
                "dtype": b.spec.dtype.name(),
                "bytes": b.spec.bytes(),
                "reserved_bytes": b.bytes,
                "offset": b.offset,
                "first_step": step_name(b.spec.first),
                "last_step": step_name(b.spec.last),
            })
        })
        .collect();
    json!({
        "config": cfg.name,
        "mfa_top_k": cfg.mfa_top_k,
        "fingerprint": format!("{:016x}", cfg.fingerprint()),
        "arena_bytes": p.arena_bytes,
        "lower_bound_bytes": p.lower_bound,
        "ratio": p.arena_bytes as f64 / p.lower_bound.max(1) as f64,
        "buffers": buffers,
    })
}

/// `cfg` with the `--temporal` choice applied.
fn apply_temporal(cfg: &ModelConfig, mode: Option<&str>) -> Res<ModelConfig> {
    match mode {
        None => Ok(*cfg),
        Some("exact") => Ok(config::with_temporal_mode(cfg, TemporalMode::Exact)),
        Some("streaming") => Ok(config::with_temporal_mode(cfg, TemporalMode::Streaming)),
        Some(m) => Err(format!("--temporal {m:?}: expected `exact` or `streaming`")),
    }
}

/// The three precisions of `crn plan`'s side-by-side arenas.
const PLAN_PRECISIONS: [blob::Precision; 3] =
    [blob::Precision::F32, blob::Precision::F16, blob::Precision::Int8];

fn cmd_plan(
    name: &str,
    precision: blob::Precision,
    as_json: bool,
    top_k: Option<&str>,
    temporal: Option<&str>,
) -> Res<()> {
    let cfg = &apply_temporal(&apply_top_k(config_by_name(name)?, top_k)?, temporal)?;
    let p = plan_for(cfg, precision);
    let arenas: Vec<(blob::Precision, usize)> =
        PLAN_PRECISIONS.iter().map(|&q| (q, plan_for(cfg, q).arena_bytes)).collect();
    if as_json {
        let mut v = plan_json(cfg, &p);
        v["precision"] = json!(precision_name(precision));
        v["arena_bytes_by_precision"] =
            arenas.iter().map(|&(q, b)| (precision_name(q).to_string(), json!(b))).collect();
        println!("{}", serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?);
        return Ok(());
    }
    let mode =
        if cfg.mfa_sparse() { format!("sparse MFA, top-k {}", cfg.mfa_top_k) } else { "dense MFA".into() };
    println!(
        "plan for {} ({mode}; {} buffers; fingerprint {:016x})",
        cfg.name,
        precision_name(precision),
        cfg.fingerprint()
    );
    println!("{:<24} {:<20} {:>5} {:>12} {:>12}  lifetime", "buffer", "shape", "dtype", "bytes", "offset");
    let mut order: Vec<_> = p.buffers.iter().collect();
    order.sort_by_key(|b| (b.offset, b.spec.first));
    for b in order {
        let shape: Vec<String> = b.spec.shape[..b.spec.rank].iter().map(|d| d.to_string()).collect();
        println!(
            "{:<24} {:<20} {:>5} {:>12} {:>12}  {:?}..{:?}",
            b.spec.name,
            shape.join("x"),
            b.spec.dtype.name(),
            b.spec.bytes(),
            b.offset,
            b.spec.first,
            b.spec.last
        );
    }
    println!(
        "arena {} bytes ({:.2} MiB), lower bound {} bytes, arena / lower bound = {:.4}",
        p.arena_bytes,
        p.arena_bytes as f64 / (1 << 20) as f64,
        p.lower_bound,
        p.arena_bytes as f64 / p.lower_bound.max(1) as f64
    );
    let f32_bytes = arenas[0].1.max(1) as f64;
    let side: Vec<String> = arenas
        .iter()
        .map(|&(q, b)| {
            format!(
                "{} {:.2} MiB ({:.1} %)",
                precision_name(q),
                b as f64 / (1 << 20) as f64,
                100.0 * b as f64 / f32_bytes
            )
        })
        .collect();
    println!("arena by precision: {} (f16: the exact-mode feature ring and the temporal stack in 2 bytes per value, every other f16 value in an f32 slot; int8: i8 and i32 buffers of the int8 stages, MFA's (dense and sparse) incl. mfa.out, the temporal rings and stack, docs/int8-contract.md §14)", side.join(", "));
    Ok(())
}

/// Loads weights as an engine blob: a file that starts with the blob magic is used as is,
/// anything else is read as a safetensors checkpoint with reference names and converted.
/// `f32`, `f16` or `int8`.
fn parse_precision(s: &str) -> Res<blob::Precision> {
    match s {
        "f32" => Ok(blob::Precision::F32),
        "f16" => Ok(blob::Precision::F16),
        "int8" => Ok(blob::Precision::Int8),
        other => Err(format!("unknown precision {other:?}; known: f32, f16, int8")),
    }
}

/// How an int8 blob is made: calibration file, percentile or min/max, rounding rule.
#[derive(Default)]
pub(crate) struct Int8Choice {
    calibration: Option<PathBuf>,
    percentile: bool,
    rounding: String,
}

impl Int8Choice {
    fn options(&self) -> Res<crn_harness::int8::Int8Options> {
        let rounding = match self.rounding.as_str() {
            "" | "single" => blob::Rounding::SingleTiesUp,
            "double" => blob::Rounding::Double,
            other => return Err(format!("--rounding {other:?}: expected `single` or `double`")),
        };
        Ok(crn_harness::int8::Int8Options { rounding, use_percentile: self.percentile })
    }
    fn calibration(&self) -> Res<Option<crn_harness::calibration::CalibrationFile>> {
        self.calibration
            .as_ref()
            .map(|p| {
                let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
                crn_harness::calibration::CalibrationFile::from_json(&text)
                    .map_err(|e| format!("{}: {e}", p.display()))
            })
            .transpose()
    }
}

/// A state dict converted to `precision` (int8: calibrated as `int8` says, by default on the
/// synthetic sequence of `seed + 1`).
fn convert_state_dict(
    cfg: &ModelConfig,
    sd: &crn_harness::TensorMap,
    precision: blob::Precision,
    seed: u64,
    int8: &Int8Choice,
) -> Res<Vec<u8>> {
    if precision != blob::Precision::Int8 {
        return checkpoint::convert_to(cfg, sd, precision).map_err(|r| r.to_string());
    }
    let calib = int8.calibration()?;
    if calib.is_none() {
        let run = crn_harness::int8::default_calibration_run(seed);
        eprintln!(
            "note: int8 without --calibration: calibrating the f32 model on the synthetic sequence of seed {} ({} frames)",
            run.seed, run.frames
        );
    }
    crn_harness::int8::convert_with_default_calibration(cfg, sd, calib.as_ref(), seed, int8.options()?)
}

fn load_blob(
    cfg: &ModelConfig,
    weights: &trained::Weights,
    seed: u64,
    precision: blob::Precision,
    int8: &Int8Choice,
) -> Res<AlignedBuf> {
    let file;
    let (raw, name): (&[u8], String) = match weights {
        trained::Weights::Random => {
            let sd = synthetic_weights::synthetic_state_dict(cfg, seed);
            let bytes = convert_state_dict(cfg, &sd, precision, seed, int8)
                .map_err(|r| format!("synthetic weights: {r}"))?;
            return Ok(AlignedBuf::new(&bytes));
        }
        trained::Weights::TrainedTiny => {
            (trained::TINY_SAFETENSORS, format!("{} (embedded)", trained::TINY_SAFETENSORS_PATH))
        }
        trained::Weights::File(p) => {
            file = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
            (&file, p.display().to_string())
        }
    };
    let bytes = if raw.starts_with(&blob::MAGIC) {
        let got = raw.get(blob::header::PRECISION).copied().and_then(blob::Precision::from_u8);
        if got != Some(precision) {
            return Err(format!(
                "{name}: a {got:?} blob, but --precision asks for {precision:?} (convert it with `crn convert --precision`)"
            ));
        }
        raw.to_vec()
    } else {
        let sd = crn_harness::tensor::read_safetensors_bytes(raw).map_err(|e| format!("{name}: {e}"))?;
        let report = checkpoint::check_state_dict(cfg, &sd);
        if !report.unexpected.is_empty() {
            eprintln!(
                "note: {} tensors in {name} are not used by this engine (first: {})",
                report.unexpected.len(),
                report.unexpected[0]
            );
        }
        convert_state_dict(cfg, &sd, precision, seed, int8).map_err(|r| format!("{name}: {r}"))?
    };
    Ok(AlignedBuf::new(&bytes))
}

fn parse_stage(s: &str, is_from: bool) -> Res<Stage> {
    if let Some(st) = Stage::from_name(s) {
        return Ok(st);
    }
    if let Some(t) = TensorName::from_name(s) {
        let p = t.producer();
        if !is_from {
            return Ok(p);
        }
        let next = crn_core::pipeline::STAGES.iter().copied().find(|&x| x > p);
        return next.ok_or_else(|| format!("nothing runs after {s} in this engine yet"));
    }
    Err(format!(
        "unknown stage or tensor {s:?}; stages: {}; tensors: {}",
        crn_core::pipeline::STAGES.iter().map(|t| t.name()).collect::<Vec<_>>().join(", "),
        crn_core::pipeline::TENSORS.iter().map(|t| t.name()).collect::<Vec<_>>().join(", ")
    ))
}

/// Collects per-camera stage outputs into full tensors and the detections, and times stages.
struct Collector {
    cfg: ModelConfig,
    tensors: BTreeMap<&'static str, Vec<f32>>,
    detections: Vec<Detection>,
    last: Instant,
    stage_ms: BTreeMap<&'static str, f64>,
}

impl Collector {
    fn new(cfg: &ModelConfig) -> Self {
        Collector {
            cfg: *cfg,
            tensors: BTreeMap::new(),
            detections: Vec::new(),
            last: Instant::now(),
            stage_ms: BTreeMap::new(),
        }
    }
}

impl Observer for Collector {
    fn stage_begin(&mut self, _: Stage, _: Option<usize>) {
        self.last = Instant::now();
    }
    fn stage_end(&mut self, stage: Stage, _: Option<usize>) {
        *self.stage_ms.entry(stage.name()).or_default() += self.last.elapsed().as_secs_f64() * 1e3;
    }
    fn detections(&mut self, dets: &[Detection]) {
        self.detections.extend_from_slice(dets);
    }
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        let full = self.tensors.entry(name.name()).or_insert_with(|| vec![0.0; name.len(&self.cfg)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&self.cfg);
        if let Some(dst) = full.get_mut(off..off + data.len()) {
            let _ = data.copy_to(dst); // same length by construction
        }
    }
}

fn crc32_f32(data: &[f32]) -> u32 {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    blob::crc32(&bytes)
}

/// Name of the ego pose tensor of an input file, (4, 4) f32, ego → global.
const EGO_POSE: &str = "ego.pose";
/// Per-camera capture poses (ego → global when each camera fired), N×4×4.
const EGO_POSE_CAM: &str = "ego.pose_cam";

/// One frame to run: an input file (read when its turn comes) or a frame of the built-in
/// sequence.
enum FrameSource {
    /// An input safetensors file.
    File(PathBuf),
    /// A built-in frame: token and tensors.
    Built(String, TensorMap),
    /// A keyframe of a world scene, generated when its turn comes.
    World(world_scene::WorldFrame),
}

/// A loaded frame: its token (the dataset's sample token from the file's metadata, else the
/// file stem), its scene (from the metadata, when the file has one) and its tensors.
pub(crate) struct LoadedFrame {
    pub(crate) token: String,
    pub(crate) scene: Option<String>,
    pub(crate) map: TensorMap,
}

impl FrameSource {
    fn load(&self) -> Res<LoadedFrame> {
        match self {
            FrameSource::Built(token, map) => {
                Ok(LoadedFrame { token: token.clone(), scene: None, map: map.clone() })
            }
            FrameSource::File(p) => {
                let bytes = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
                let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                world_scene::frame_from_bytes(&bytes, &p.display().to_string(), stem)
            }
            FrameSource::World(w) => w.load(),
        }
    }
}

/// The frames to run: the `--inputs` files (a directory stands for its `*.safetensors` files,
/// or those of its `frames/` folder for a dataset, in name order), or `frames` frames of the
/// built-in scene (the synthetic sequence's each with its `ego.pose`), with a description of
/// the built-in scene.
fn load_frames(cfg: &ModelConfig, a: &RunArgs) -> Res<(Vec<FrameSource>, Option<String>)> {
    let built_in = world_scene::built_in(a)?;
    if let Some(world_scene::BuiltIn::World(index)) = built_in {
        let (frames, described) = world_scene::world_frames(cfg, index, a.frames.max(1))?;
        return Ok((frames.into_iter().map(FrameSource::World).collect(), Some(described)));
    }
    if built_in.is_none() {
        let mut out = Vec::new();
        for p in &a.inputs {
            if p.is_dir() {
                let dir = if p.join("frames").is_dir() { p.join("frames") } else { p.clone() };
                let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
                    .map_err(|e| format!("{}: {e}", dir.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|f| f.extension().is_some_and(|x| x == "safetensors"))
                    .collect();
                files.sort();
                if files.is_empty() {
                    return Err(format!("{}: no .safetensors files", dir.display()));
                }
                out.extend(files.into_iter().map(FrameSource::File));
            } else {
                out.push(FrameSource::File(p.clone()));
            }
        }
        return Ok((out, None));
    }
    let seq = scene::synthetic_sequence(cfg, a.seed, a.frames.max(1));
    let described = format!("the synthetic sequence of seed {} ({} frames)", a.seed, a.frames.max(1));
    let frames = seq
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let mut m = inputs::scene_to_inputs(&f.scene);
            let pose: Vec<f32> = f.ego_pose.iter().flatten().map(|&v| v as f32).collect();
            m.insert(EGO_POSE.to_string(), Tensor { shape: vec![4, 4], data: pose });
            FrameSource::Built(format!("synthetic-seed{}-frame{i}", a.seed), m)
        })
        .collect();
    Ok((frames, Some(described)))
}

/// The normalised camera images of a frame: `camera.image`, or the dataset's `camera.pixels`
/// cropped and normalised as the engine does.
fn normalised_images(cfg: &ModelConfig, map: &TensorMap) -> Res<Option<Vec<f32>>> {
    if let Some(t) = map.get("camera.image") {
        return Ok(Some(t.data.clone()));
    }
    let Some(t) = map.get("camera.pixels") else { return Ok(None) };
    let rows = crn_world::dataset::stored_rows(cfg);
    let want = [cfg.cameras, rows, cfg.image_w, 3];
    if t.shape != want {
        return Err(format!("input camera.pixels: shape {:?}, expected {want:?}", t.shape));
    }
    let px: Vec<u8> = t.data.iter().map(|&v| v.clamp(0.0, 255.0) as u8).collect();
    crn_world::dataset::camera_image(cfg, &px).map(Some).map_err(|e| e.to_string())
}

/// The per-camera capture poses of an input file (`ego.pose_cam`, N×4×4), if it has them.
fn camera_poses(cfg: &ModelConfig, map: &TensorMap) -> Res<Option<Vec<crn_core::input::EgoPose>>> {
    let Some(t) = map.get(EGO_POSE_CAM) else { return Ok(None) };
    if t.shape != [cfg.cameras, 4, 4] {
        return Err(format!("input {EGO_POSE_CAM}: shape {:?}, expected [{}, 4, 4]", t.shape, cfg.cameras));
    }
    let poses = t
        .data
        .chunks_exact(16)
        .map(|c| {
            let mut m = [[0.0f64; 4]; 4];
            for (i, v) in c.iter().enumerate() {
                m[i / 4][i % 4] = f64::from(*v);
            }
            m
        })
        .collect();
    Ok(Some(poses))
}

/// The ego pose of an input file, if it has one.
fn ego_pose(map: &TensorMap) -> Res<Option<crn_core::input::EgoPose>> {
    let Some(t) = map.get(EGO_POSE) else { return Ok(None) };
    if t.shape != [4, 4] {
        return Err(format!("input {EGO_POSE}: shape {:?}, expected [4, 4]", t.shape));
    }
    let mut m = [[0.0f64; 4]; 4];
    for (i, v) in t.data.iter().enumerate() {
        m[i / 4][i % 4] = f64::from(*v);
    }
    Ok(Some(m))
}

/// Rotation quaternion (w, x, y, z) of the rotation part of a pose (Shepperd's method).
fn pose_to_nusc(m: &crn_core::input::EgoPose) -> nuscenes::EgoPose {
    let r = |i: usize, j: usize| m[i][j];
    let tr = r(0, 0) + r(1, 1) + r(2, 2);
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [0.25 * s, (r(2, 1) - r(1, 2)) / s, (r(0, 2) - r(2, 0)) / s, (r(1, 0) - r(0, 1)) / s]
    } else if r(0, 0) > r(1, 1) && r(0, 0) > r(2, 2) {
        let s = (1.0 + r(0, 0) - r(1, 1) - r(2, 2)).sqrt() * 2.0;
        [(r(2, 1) - r(1, 2)) / s, 0.25 * s, (r(0, 1) + r(1, 0)) / s, (r(0, 2) + r(2, 0)) / s]
    } else if r(1, 1) > r(2, 2) {
        let s = (1.0 + r(1, 1) - r(0, 0) - r(2, 2)).sqrt() * 2.0;
        [(r(0, 2) - r(2, 0)) / s, (r(0, 1) + r(1, 0)) / s, 0.25 * s, (r(1, 2) + r(2, 1)) / s]
    } else {
        let s = (1.0 + r(2, 2) - r(0, 0) - r(1, 1)).sqrt() * 2.0;
        [(r(1, 0) - r(0, 1)) / s, (r(0, 2) + r(2, 0)) / s, (r(1, 2) + r(2, 1)) / s, 0.25 * s]
    };
    nuscenes::EgoPose { rotation_wxyz: q, translation_m: [m[0][3], m[1][3], m[2][3]] }
}

fn run(a: RunArgs) -> Res<()> {
    let cfg = &apply_temporal(
        &apply_top_k(config_by_name(&a.config)?, a.top_k.as_deref())?,
        a.temporal.as_deref(),
    )?;
    let t0 = Instant::now();
    let precision = parse_precision(&a.precision)?;
    let int8 = Int8Choice { calibration: a.calibration.clone(), ..Int8Choice::default() };
    let weights = trained::Weights::for_run(cfg, a.weights.as_deref());
    let blob = load_blob(cfg, &weights, a.seed, precision, &int8)?;
    let radar_on = match a.radar.as_str() {
        "on" => true,
        "off" => false,
        other => return Err(format!("--radar {other:?}: expected on or off")),
    };
    let geometry = crn_core::geometry::GeometryRule::from_name(&a.geometry)
        .ok_or_else(|| format!("--geometry {:?}: expected exact or reference-fp16", a.geometry))?;
    let use_camera_poses = match a.camera_poses.as_str() {
        "on" => true,
        "off" => false,
        other => return Err(format!("--camera-poses {other:?}: expected on or off")),
    };
    let (frames, scene_described) = load_frames(cfg, &a)?;
    if !a.json {
        println!("weights: {}", weights.describe(a.seed));
        if let Some(s) = &scene_described {
            println!("scene: {s}");
        }
    }
    // The built-in synthetic sequence (neck features; raw images are generated for --images).
    let synthetic = matches!(frames.first(), Some(FrameSource::Built(..)));
    let first = frames.first().ok_or("no frames to run")?.load()?;
    // Input files with camera images (and no neck features) start at the image stage.
    let has_images = first.map.contains_key("camera.image") || first.map.contains_key("camera.pixels");
    let images_in = a.images || (!synthetic && has_images && !first.map.contains_key("camera.neck"));
    let default_from = if images_in { Stage::Image } else { Stage::Camera };
    let from = a.from.as_deref().map(|s| parse_stage(s, true)).transpose()?.unwrap_or(default_from);
    let to = a.to.as_deref().map(|s| parse_stage(s, false)).transpose()?.unwrap_or(Stage::Decode);
    let range = StageRange::new(from, to).map_err(|e| format!("--from/--to: {e}"))?;
    if range.runs(Stage::Temporal) && !range.runs(Stage::Mfa) {
        return Err("the temporal stage needs MFA in the same run (start at mfa or earlier)".into());
    }

    let p = plan(cfg);
    let mut arena = AlignedBuf::zeroed(p.arena_bytes);
    let mut engine =
        Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).map_err(|e| format!("weights: {e}"))?;
    engine.set_geometry_rule(geometry).map_err(|e| format!("--geometry: {e}"))?;
    let setup_ms = t0.elapsed().as_secs_f64() * 1e3;

    let needs_calib = range.runs(Stage::Radar) || range.runs(Stage::Rvt) || range.runs(Stage::Pool);
    let mut lut = None;
    if needs_calib {
        // One rig for the whole sequence: the first frame's calibration.
        let calib = inputs::calib_from_inputs(cfg, &first.map).map_err(|e| e.to_string())?;
        lut = Some(engine.set_calibration(&calib).map_err(|e| format!("calibration: {e}"))?);
    }
    drop(first);
    let mut submission = nuscenes::Submission::new(nuscenes::Meta::default());
    let last = frames.len() - 1;
    let (mut col, mut diag, mut run_ms, mut radar) = (None, None, 0.0, Vec::new());
    let (mut last_map, mut last_token) = (TensorMap::new(), String::new());
    let mut scene_of_last: Option<String> = None;
    for (i, source) in frames.iter().enumerate() {
        let LoadedFrame { token, scene: frame_scene, map: inputs_map } = source.load()?;
        // A new scene of a dataset starts a new sequence (no temporal state carries over).
        if i > 0 && frame_scene.is_some() && frame_scene != scene_of_last {
            engine.reset_sequence();
        }
        scene_of_last = frame_scene;
        let points = if !radar_on && range.runs(Stage::Radar) {
            Some(Vec::new())
        } else if range.runs(Stage::Radar) {
            Some(inputs::radar_from_inputs(&inputs_map).map_err(|e| e.to_string())?)
        } else {
            None
        };
        let frame_inputs = frame_inputs(cfg, &inputs_map, range, points.as_deref(), ego_pose(&inputs_map)?)?;
        let captured = if use_camera_poses { camera_poses(cfg, &inputs_map)? } else { None };
        let frame_inputs = FrameInputs { camera_poses: captured.as_deref(), ..frame_inputs };
        let raw;
        let normalised;
        let images = if range.runs(Stage::Image) {
            normalised = normalised_images(cfg, &inputs_map)?;
            match &normalised {
                Some(x) => Some(ImageInput::Normalised(x)),
                None if synthetic => {
                    raw = crn_harness::images::raw_images(cfg, a.seed.wrapping_mul(1000) + i as u64);
                    Some(ImageInput::Raw(&raw))
                }
                None => {
                    return Err(format!(
                        "{token}: --images needs camera.image or camera.pixels in the inputs"
                    ))
                }
            }
        } else {
            None
        };
        let mut c = Collector::new(cfg);
        let t1 = Instant::now();
        let d =
            engine.run_with_images(&frame_inputs, images, range, &mut c).map_err(|e| format!("run: {e}"))?;
        let ms = t1.elapsed().as_secs_f64() * 1e3;
        if range.runs(Stage::Decode) {
            let boxes = &c.detections;
            let pose = ego_pose(&inputs_map)?.map(|m| pose_to_nusc(&m));
            submission.add_sample(&token, boxes, pose.as_ref());
        }
        if frames.len() > 1 && !a.json {
            let best = c.detections.iter().map(|d| d.score).fold(0.0f32, f32::max);
            let t = &d.temporal;
            println!(
                "frame {i} ({token}): {ms:.0} ms, {} detections (best score {best:.3}), temporal stack {:?}",
                c.detections.len(),
                &t.stacked[..cfg.temporal.frames.min(t.stacked.len())]
            );
        }
        if let (Some(path), true) = (&a.dump, frames.len() > 1 && i < last) {
            // Every frame of a sequence is dumped: `<stem>-<frame>.<ext>` (the last below).
            let mut out = TensorMap::new();
            for t in crn_core::pipeline::TENSORS {
                if let Some(data) = c.tensors.get(t.name()) {
                    let (sh, r) = t.shape(cfg);
                    out.insert(t.name().to_string(), Tensor { shape: sh[..r].to_vec(), data: data.clone() });
                }
            }
            for (name, t) in &inputs_map {
                out.entry(name.clone()).or_insert_with(|| t.clone());
            }
            let p = frame_path(path, i);
            write_safetensors(&p, &out).map_err(|e| format!("{}: {e}", p.display()))?;
        }
        if i == last {
            radar = points.unwrap_or_default();
            run_ms = ms;
            col = Some(c);
            diag = Some(d);
            last_map = inputs_map;
            last_token = token.clone();
        }
    }
    let (Some(mut col), Some(diag)) = (col, diag) else { return Err("no frame ran".into()) };
    let inputs_map = &last_map;

    let mut outputs = TensorMap::new();
    let mut summary = Vec::new();
    for t in crn_core::pipeline::TENSORS {
        let Some(data) = col.tensors.remove(t.name()) else { continue };
        let (s, r) = t.shape(cfg);
        let finite = data.iter().all(|v| v.is_finite());
        let (mut lo, mut hi, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0.0f64);
        for &v in &data {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v as f64;
        }
        let crc = crc32_f32(&data);
        summary.push(json!({
            "name": t.name(), "shape": &s[..r], "min": lo, "max": hi,
            "mean": sum / data.len().max(1) as f64, "finite": finite, "crc32": format!("{crc:08x}"),
        }));
        outputs.insert(t.name().to_string(), Tensor { shape: s[..r].to_vec(), data });
    }
    let dets = &col.detections;
    let mut per_class = [0usize; 10];
    for d in dets {
        if let Some(n) = per_class.get_mut(d.label as usize) {
            *n += 1;
        }
    }
    let dets_json: Vec<_> = dets
        .iter()
        .take(10)
        .map(|d| {
            json!({"class": nuscenes::CLASS_NAMES.get(d.label as usize).copied().unwrap_or("?"),
                "score": d.score, "center_m": d.center_m, "size_m": d.size_m, "yaw_rad": d.yaw_rad,
                "velocity_mps": d.velocity_mps})
        })
        .collect();
    let d = diag.radar;
    let radar_json = json!({
        "nonfinite": d.nonfinite, "sweep": d.sweep, "behind": d.behind, "beyond": d.beyond,
        "outside_image": d.outside_image, "truncated": d.truncated, "voxel_range": d.voxel_range,
        "pillar_full": d.pillar_full, "pillar_overflow": d.pillar_overflow, "dummy": d.dummy,
        "kept": d.kept, "pillars": d.pillars,
    });
    if a.json {
        let out = json!({
            "config": cfg.name, "weights": weights.describe(a.seed), "scene": scene_described,
            "frames": frames.len(), "stages": summary, "radar": radar_json,
            "arena_bytes": p.arena_bytes, "setup_ms": setup_ms, "run_ms": run_ms,
            "stage_ms": col.stage_ms,
            "mfa": json!({"top_k": cfg.mfa_top_k, "queries": diag.mfa.queries, "samples": diag.mfa.samples,
                "off_map": diag.mfa.off_map}),
            "lut": lut.map(|l| json!({"columns_in_grid": l.columns_in_grid, "columns_dropped": l.columns_dropped,
                "valid_points": l.valid_points, "cells_hit": l.cells_hit})),
            "detections": json!({"count": dets.len(), "per_class": per_class, "first": dets_json}),
        });
        println!("{}", serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?);
    } else {
        println!(
            "crn {} on {} — stages {}..{}, arena {:.2} MiB{}",
            env!("CARGO_PKG_VERSION"),
            cfg.name,
            range.from.name(),
            range.to.name(),
            p.arena_bytes as f64 / (1 << 20) as f64,
            if frames.len() > 1 { format!(", last of {} frames", frames.len()) } else { String::new() }
        );
        if let Some(l) = lut {
            println!(
                "lookup tables: {} frustum columns in the grid, {} dropped, {} BEV cells hit",
                l.columns_in_grid, l.columns_dropped, l.cells_hit
            );
        }
        println!("{:<16} {:<18} {:>12} {:>12} {:>12}  crc32", "tensor", "shape", "min", "max", "mean");
        for s in &summary {
            let shape: Vec<String> =
                s["shape"].as_array().into_iter().flatten().map(|v| v.to_string()).collect();
            println!(
                "{:<16} {:<18} {:>12.5} {:>12.5} {:>12.5}  {}{}",
                s["name"].as_str().unwrap_or(""),
                shape.join("x"),
                s["min"].as_f64().unwrap_or(0.0),
                s["max"].as_f64().unwrap_or(0.0),
                s["mean"].as_f64().unwrap_or(0.0),
                s["crc32"].as_str().unwrap_or(""),
                if s["finite"].as_bool() == Some(true) { "" } else { "  NON-FINITE" }
            );
        }
        if range.runs(Stage::Radar) {
            println!(
                "radar: {} kept, {} pillars; dropped: {} non-finite, {} sweep, {} behind, {} beyond, {} outside image, {} truncated, {} voxel range, {} pillar full, {} pillar overflow; {} dummy",
                d.kept, d.pillars, d.nonfinite, d.sweep, d.behind, d.beyond, d.outside_image, d.truncated,
                d.voxel_range, d.pillar_full, d.pillar_overflow, d.dummy
            );
        }
        if range.runs(Stage::Mfa) {
            let m = diag.mfa;
            let mode =
                if cfg.mfa_sparse() { format!("sparse, top-k {}", cfg.mfa_top_k) } else { "dense".into() };
            println!(
                "mfa ({mode}): {} queries, {} samples, {} off the map ({:.1} %)",
                m.queries,
                m.samples,
                m.off_map,
                100.0 * m.off_map as f64 / m.samples.max(1) as f64
            );
        }
        if range.runs(Stage::Temporal) {
            let t = &diag.temporal;
            println!(
                "temporal ({:?}): frame {} of the sequence, stacked frames {:?}, {} past frames recomputed",
                cfg.temporal.mode,
                t.sequence_frame,
                &t.stacked[..cfg.temporal.frames.min(t.stacked.len())],
                t.recomputed
            );
        }
        if range.runs(Stage::Decode) {
            let counts: Vec<String> = per_class
                .iter()
                .zip(nuscenes::CLASS_NAMES)
                .filter(|(n, _)| **n > 0)
                .map(|(n, c)| format!("{c} {n}"))
                .collect();
            println!("detections: {} ({})", dets.len(), counts.join(", "));
            for d in dets.iter().take(5) {
                println!(
                    "  {:<20} score {:.3} at ({:.2}, {:.2}, {:.2}) m, size {:.2}×{:.2}×{:.2} m, yaw {:.2} rad",
                    nuscenes::CLASS_NAMES.get(d.label as usize).copied().unwrap_or("?"),
                    d.score,
                    d.center_m[0],
                    d.center_m[1],
                    d.center_m[2],
                    d.size_m[0],
                    d.size_m[1],
                    d.size_m[2],
                    d.yaw_rad
                );
            }
        }
        let stage_ms: Vec<String> = col.stage_ms.iter().map(|(k, v)| format!("{k} {v:.1} ms")).collect();
        println!("time: setup {setup_ms:.1} ms, run {run_ms:.1} ms ({})", stage_ms.join(", "));
    }
    if let Some(extra) = a.also_top_k.as_deref() {
        compare_top_k(cfg, &blob, &outputs, extra, col.stage_ms.get("mfa").copied(), a.json)?;
    }
    if let Some(path) = &a.detections {
        submission.write(path).map_err(|e| format!("{}: {e}", path.display()))?;
        if !a.json {
            println!(
                "wrote the detections of {} frames (nuScenes submission) to {}",
                frames.len(),
                path.display()
            );
        }
    }
    if let Some(path) = &a.bev_png {
        let heat: Option<Vec<f32>> = outputs.get("head.heatmap").map(|t| {
            let cells = cfg.bev_cells();
            let mut h = vec![0.0f32; cells];
            for class in t.data.chunks_exact(cells) {
                for (m, &logit) in h.iter_mut().zip(class) {
                    *m = m.max(1.0 / (1.0 + (-logit).exp()));
                }
            }
            h
        });
        let view =
            heat.as_ref().map(|v| bev_png::HeatmapView { values: v, rows: cfg.bev_y, cols: cfg.bev_x });
        let xy: Vec<[f32; 2]> = radar.iter().map(|p| [p[0], p[1]]).collect();
        let boxes: Vec<_> = dets.iter().filter(|d| d.score >= a.bev_min_score).take(200).copied().collect();
        if let Some(gt) = picture::ground_truth(inputs_map)? {
            picture::write(path, cfg, inputs_map, &last_token, &gt, view, &xy, &boxes, a.bev_min_score)?;
        } else {
            bev_png::write_png(path, &bev_png::BevPngConfig::for_model(cfg), view, &xy, &boxes)
                .map_err(|e| format!("{}: {e}", path.display()))?;
        }
        if !a.json {
            println!("wrote the BEV picture to {}", path.display());
        }
    }
    if let Some(path) = &a.dump {
        // The dump holds the inputs the run read as well, so it can be fed back with --from.
        for (name, t) in inputs_map {
            outputs.entry(name.clone()).or_insert_with(|| t.clone());
        }
        let p = if frames.len() > 1 { frame_path(path, last) } else { path.clone() };
        write_safetensors(&p, &outputs).map_err(|e| format!("{}: {e}", p.display()))?;
        if !a.json {
            let each = if frames.len() > 1 {
                format!(" (and frames 0..{last} to {})", frame_path(path, 0).display())
            } else {
                String::new()
            };
            println!("wrote {} tensors (inputs and stage outputs) to {}{each}", outputs.len(), p.display());
        }
    }
    Ok(())
}

/// `dir/stem-<frame>.ext` for frame `i` of a sequence dump `dir/stem.ext`.
fn frame_path(path: &Path, i: usize) -> PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!("{stem}-{i}.{}", ext.to_string_lossy()),
        None => format!("{stem}-{i}"),
    };
    path.with_file_name(name)
}

/// The engine inputs of one frame from its tensors (shapes checked against the configuration).
fn frame_inputs<'i>(
    cfg: &ModelConfig,
    map: &'i TensorMap,
    range: StageRange,
    radar: Option<&'i [crn_core::input::RadarPoint]>,
    ego_pose: Option<crn_core::input::EgoPose>,
) -> Res<FrameInputs<'i>> {
    let neck_shape = vec![cfg.cameras, cfg.neck_channels, cfg.feat_h(), cfg.feat_w()];
    if range.runs(Stage::Camera) && !range.runs(Stage::Image) {
        match map.get("camera.neck") {
            Some(t) if t.shape != neck_shape => {
                return Err(format!("input camera.neck: shape {:?}, expected {:?}", t.shape, neck_shape))
            }
            None => return Err("input camera.neck is missing".into()),
            _ => {}
        }
    }
    let mut f = FrameInputs { radar_points: radar, ego_pose, ..FrameInputs::default() };
    for t in crn_core::pipeline::TENSORS {
        let Some(x) = map.get(t.name()) else { continue };
        let (s, r) = t.shape(cfg);
        if x.shape != s[..r] {
            return Err(format!("input {}: shape {:?}, expected {:?}", t.name(), x.shape, &s[..r]));
        }
        f = f.with_tensor(t, &x.data);
    }
    Ok(f)
}

fn convert(name: &str, weights: &Path, out: &Path, precision: blob::Precision, int8: &Int8Choice) -> Res<()> {
    let cfg = config_by_name(name)?;
    if precision == blob::Precision::Int8 && int8.calibration.is_none() {
        return Err("--precision int8 needs --calibration FILE (write one with `crn calibrate`)".into());
    }
    let sd = read_safetensors(weights).map_err(|e| format!("{}: {e}", weights.display()))?;
    let report = checkpoint::check_state_dict(cfg, &sd);
    print!("{report}");
    let bytes = convert_state_dict(cfg, &sd, precision, 0, int8)
        .map_err(|r| format!("{}: not converted:\n{r}", weights.display()))?;
    std::fs::write(out, &bytes).map_err(|e| format!("{}: {e}", out.display()))?;
    println!(
        "wrote {} ({} bytes, config {}, fingerprint {:016x}, precision {})",
        out.display(),
        bytes.len(),
        cfg.name,
        cfg.fingerprint(),
        precision_name(precision)
    );
    Ok(())
}

fn precision_name(p: blob::Precision) -> &'static str {
    match p {
        blob::Precision::F32 => "f32",
        blob::Precision::F16 => "f16",
        blob::Precision::Int8 => "int8",
    }
}

/// Options of `crn report fidelity` (and `--json` of every report).
#[derive(clap::Args)]
struct FidelityArgs {
    /// fidelity: configuration name.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// fidelity: precision compared with f32 (`f16` or `int8`; int8 is calibrated on the
    /// synthetic sequence of `--seed` + 1, 4 keyframes).
    #[arg(long, default_value = "f16")]
    precision: String,
    /// fidelity: keyframes of the synthetic sequence.
    #[arg(long, default_value_t = 3)]
    frames: usize,
    /// fidelity: seed of the weights and the sequence.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// fidelity: start at the camera stage (the scene's neck features) instead of raw images.
    #[arg(long)]
    from_camera: bool,
    /// fidelity: also run every stage alone on the f32 path's inputs (its own error).
    #[arg(long)]
    stage_alone: bool,
    /// fidelity, int8: also compare every int8 layer of the head with the f32 model's
    /// (error accumulated up to the layer, its own rounding, saturation, LSB histogram).
    #[arg(long)]
    layers: bool,
    /// fidelity: also print the detection error budget: the detections matched when the
    /// `--precision` path hands over to f32 (and f32 to it) at each stage where a run can be
    /// split (`crn_harness::sequence::error_budget`).
    #[arg(long)]
    budget: bool,
    /// fidelity: also print what the reduced-precision weights alone cost. int8: the detections
    /// of f32 runs whose int8 layers' weights are rounded onto their int8 grid (f32
    /// activations), all stages and each stage alone (`crn_harness::int8::weight_rounding_budget`);
    /// f16: the per-stage report of the f32 run with the f16 model's weights
    /// (`crn_harness::checkpoint::f32_blob_with_f16_weights`).
    #[arg(long)]
    weight_rounding: bool,
    /// fidelity: exit with status 1 when a target of the issue is violated.
    #[arg(long)]
    check: bool,
    /// Print JSON instead of a Markdown table.
    #[arg(long)]
    json: bool,
}

/// `crn report fidelity`: the same synthetic weights in f32 and in `--precision`, over the
/// built-in sequence, end to end (and each stage alone with `--stage-alone`).
fn fidelity(a: &FidelityArgs) -> Res<()> {
    use crn_harness::fidelity::{Precision as FP, Thresholds};
    use crn_harness::sequence::{fidelity_report, Comparison, SequenceRun};
    let cfg = config_by_name(&a.config)?;
    let (precision, fp) = match parse_precision(&a.precision)? {
        blob::Precision::F16 => (blob::Precision::F16, FP::F16),
        blob::Precision::Int8 => (blob::Precision::Int8, FP::Int8),
        p => {
            return Err(format!(
                "the fidelity report compares f16 or int8 with f32, not {}",
                precision_name(p)
            ))
        }
    };
    let sd = synthetic_weights::synthetic_state_dict(cfg, a.seed);
    let reference = checkpoint::convert_to(cfg, &sd, blob::Precision::F32).map_err(|r| r.to_string())?;
    // int8: calibrated on the sequence of seed + 1, evaluated on the sequence of seed.
    let candidate = convert_state_dict(cfg, &sd, precision, a.seed, &Int8Choice::default())?;
    let run =
        SequenceRun { seed: a.seed, frames: a.frames.max(1), images: !a.from_camera, to: Stage::Decode };
    let mut modes = vec![Comparison::EndToEnd];
    if a.stage_alone {
        modes.push(Comparison::StageAlone);
    }
    let bar = indicatif::ProgressBar::new_spinner();
    let mut reports = Vec::new();
    for m in modes {
        let r = fidelity_report(cfg, &reference, &candidate, fp, &run, m, |what| {
            bar.set_message(what.to_string())
        })?;
        reports.push(r);
    }
    let layers = if a.layers {
        if precision != blob::Precision::Int8 {
            return Err("--layers compares int8 layers: use it with --precision int8".into());
        }
        bar.set_message("int8 layers");
        Some(crn_harness::int8::layer_report(cfg, &reference, &candidate, &run)?)
    } else {
        None
    };
    let budget = if a.budget {
        let b = crn_harness::sequence::error_budget(cfg, &reference, &candidate, &run, None, |what| {
            bar.set_message(what.to_string())
        })?;
        Some(b)
    } else {
        None
    };
    // int8: the detections of f32 runs with int8-grid weights; f16: the per-stage errors of the
    // f32 run with the f16 model's weights (every activation f32).
    let (weight_rounding, f16_weights) = match (a.weight_rounding, precision) {
        (false, _) => (None, None),
        (true, blob::Precision::Int8) => {
            let rows = crn_harness::int8::weight_rounding_budget(cfg, &sd, &run, |what| {
                bar.set_message(what.to_string())
            })?;
            (Some(rows), None)
        }
        (true, _) => {
            let w16 = checkpoint::f32_blob_with_f16_weights(cfg, &sd).map_err(|r| r.to_string())?;
            let mut r = fidelity_report(cfg, &reference, &w16, fp, &run, Comparison::EndToEnd, |what| {
                bar.set_message(format!("f16 weights: {what}"))
            })?;
            r.scenes = format!("{}; f16 weights alone, every activation f32", r.scenes);
            (None, Some(r))
        }
    };
    bar.finish_and_clear();
    let thresholds = Thresholds::default();
    // Detections are matched end to end only (the first report): a stage-alone report has none.
    let violations: Vec<String> = reports
        .iter()
        .enumerate()
        .flat_map(|(i, r)| {
            thresholds
                .check(r)
                .into_iter()
                .filter(move |v| i == 0 || !(v.tensor.is_none() && v.metric == "missing"))
        })
        .map(|v| v.to_string())
        .collect();
    if a.json {
        let rs: Vec<serde_json::Value> = reports
            .iter()
            .map(|r| serde_json::from_str(&r.to_json()).unwrap_or(serde_json::Value::Null))
            .collect();
        let f16_json = f16_weights.as_ref().map(|r| {
            serde_json::from_str::<serde_json::Value>(&r.to_json()).unwrap_or(serde_json::Value::Null)
        });
        let out = json!({ "reports": rs, "layers": layers, "budget": budget, "weight_rounding": weight_rounding, "f16_weights": f16_json, "thresholds": thresholds, "violations": violations });
        println!("{}", serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?);
    } else {
        for r in &reports {
            println!("{}", r.to_text());
        }
        if let Some(rows) = &layers {
            println!("{}", crn_harness::int8::layer_report_text(rows));
        }
        if let Some(b) = &budget {
            println!("{}", crn_harness::sequence::error_budget_text(precision_name(precision), b));
        }
        if let Some(rows) = &weight_rounding {
            println!("{}", crn_harness::int8::weight_rounding_text(rows));
        }
        if let Some(r) = &f16_weights {
            println!("{}", r.to_text());
        }
        if violations.is_empty() {
            println!("all targets met");
        } else {
            println!("targets not met ({}):", violations.len());
            for v in &violations {
                println!("  {v}");
            }
        }
    }
    if a.check && !violations.is_empty() {
        return Err(format!("{} fidelity targets not met", violations.len()));
    }
    Ok(())
}

fn synth(name: &str, seed: u64, weights_out: Option<PathBuf>, inputs_out: Option<PathBuf>) -> Res<()> {
    let cfg = config_by_name(name)?;
    if weights_out.is_none() && inputs_out.is_none() {
        return Err("nothing to do: give --weights-out and/or --inputs-out".into());
    }
    if let Some(p) = weights_out {
        let sd = synthetic_weights::synthetic_state_dict(cfg, seed);
        write_safetensors(&p, &sd).map_err(|e| format!("{}: {e}", p.display()))?;
        println!("wrote {} weight tensors (reference names) to {}", sd.len(), p.display());
    }
    if let Some(p) = inputs_out {
        let m = inputs::scene_to_inputs(&scene::synthetic_scene(cfg, seed));
        write_safetensors(&p, &m).map_err(|e| format!("{}: {e}", p.display()))?;
        println!("wrote {} input tensors to {}", m.len(), p.display());
    }
    Ok(())
}

fn report(which: &str, as_json: bool, results: Option<PathBuf>) -> Res<()> {
    if which != "targets" {
        return Err(format!("unknown report {which:?}; known: targets"));
    }
    let dir = results.unwrap_or_else(|| {
        let target =
            std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| "target".into());
        target.join("crn-targets")
    });
    let mut runs = Vec::new();
    let entries = std::fs::read_dir(&dir).map_err(|e| {
        format!(
            "{}: {e} (run `cargo test -p crn-tests --test targets` first; it writes the results)",
            dir.display()
        )
    })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    let mut other = Vec::new();
    for p in &paths {
        let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?;
        // A firmware run names its configuration; other results in the directory (the
        // Cortex-M7 kernel bench, `docs/int8-m7.md`) are listed, not tabulated.
        if v["config"].is_string() {
            runs.push(v);
        } else {
            other.push(p.display().to_string());
        }
    }
    if runs.is_empty() {
        return Err(format!("no firmware results in {}", dir.display()));
    }
    if as_json {
        println!("{}", serde_json::to_string_pretty(&runs).map_err(|e| e.to_string())?);
        return Ok(());
    }
    let num = |v: &serde_json::Value| v.as_u64().map(|n| n.to_string()).unwrap_or_else(|| "–".into());
    println!(
        "| target | config | .text | .rodata | .data | .bss | arena | stack used / total | host = target |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &runs {
        let sec = &r["sections"];
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} / {} | {} |",
            r["target"].as_str().or(r["name"].as_str()).unwrap_or("?"),
            r["config"].as_str().unwrap_or("?"),
            num(&sec[".text"]),
            num(&sec[".rodata"]),
            num(&sec[".data"]),
            num(&sec[".bss"]),
            num(&r["arena_bytes"]),
            num(&r["stack"]["used"]),
            num(&r["stack"]["total"]),
            if r["equal"].as_bool() == Some(true) { "yes (every CRC)" } else { "NO" }
        );
    }
    let mut stages: Vec<String> = vec!["lut".into()];
    stages.extend(crn_core::pipeline::STAGES.iter().map(|s| s.name().to_string()));
    println!();
    println!("Executed instructions per stage (summed over cameras):");
    println!();
    println!("| target | config | {} | total | QEMU wall s |", stages.join(" | "));
    println!("|---|---|{}---|---|", "---|".repeat(stages.len()));
    for r in &runs {
        let per: Vec<String> = stages.iter().map(|s| num(&r["stages"][s.as_str()]["insns"])).collect();
        // Targets that count per stage only (the AArch64 PMU) have no whole-run total: sum.
        let total = match r["insns_total"].as_u64() {
            Some(t) => t.to_string(),
            None => {
                let sum: u64 = stages.iter().filter_map(|s| r["stages"][s.as_str()]["insns"].as_u64()).sum();
                format!("{sum} (sum of stages)")
            }
        };
        println!(
            "| {} | {} | {} | {} | {:.1} |",
            r["target"].as_str().or(r["name"].as_str()).unwrap_or("?"),
            r["config"].as_str().unwrap_or("?"),
            per.join(" | "),
            total,
            r["qemu_wall_s"].as_f64().unwrap_or(f64::NAN)
        );
    }
    // Instructions per MAC of the stages that multiply-accumulate (MACs of one frame from
    // `crn_core::macs::stage`; the firmware runs one frame, a sequence start).
    let with_macs: Vec<crn_core::pipeline::Stage> =
        crn_core::pipeline::STAGES.into_iter().filter(|&s| s != Stage::Pool && s != Stage::Decode).collect();
    println!();
    println!("Executed instructions per MAC (MACs of one frame from `crn_core::macs`; – where a stage did not run):");
    println!();
    println!("| target | config | {} |", with_macs.iter().map(|s| s.name()).collect::<Vec<_>>().join(" | "));
    println!("|---|---|{}", "---|".repeat(with_macs.len()));
    for r in &runs {
        let config = r["config"].as_str().unwrap_or("?");
        let Ok(cfg) = config_by_name(config.split('@').next().unwrap_or(config)) else { continue };
        let per: Vec<String> = with_macs
            .iter()
            .map(|&s| {
                let macs = crn_core::macs::stage(cfg, s);
                match r["stages"][s.name()]["insns"].as_u64() {
                    Some(n) if n > 0 && macs > 0 => format!("{:.2}", n as f64 / macs as f64),
                    _ => "–".to_string(),
                }
            })
            .collect();
        println!(
            "| {} | {} | {} |",
            r["target"].as_str().or(r["name"].as_str()).unwrap_or("?"),
            config,
            per.join(" | ")
        );
    }
    if !other.is_empty() {
        println!();
        println!("Other results (not firmware runs): {}", other.join(", "));
    }
    Ok(())
}

/// Runs MFA again with another top-k choice from the first run's `pool.bev` (and
/// `pool.confidence`) and reports timing and agreement at the sparse run's selected cells.
fn compare_top_k(
    first: &ModelConfig,
    blob: &AlignedBuf,
    outputs: &TensorMap,
    extra: &str,
    first_ms: Option<f64>,
    as_json: bool,
) -> Res<()> {
    let cfg = &apply_top_k(first, Some(extra))?;
    let bev = outputs.get("pool.bev").ok_or("--also-top-k needs a run that produces pool.bev")?;
    let first_out = outputs.get("mfa.out").ok_or("--also-top-k needs a run that produces mfa.out")?;
    let conf = outputs.get("pool.confidence");
    if cfg.mfa_sparse() && conf.is_none() {
        return Err("--also-top-k N (sparse) needs a sparse first run: give --top-k N as well".into());
    }
    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut engine =
        Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).map_err(|e| format!("weights: {e}"))?;
    let inputs = FrameInputs {
        pool_bev: Some(&bev.data),
        pool_confidence: conf.map(|t| &t.data[..]),
        ..FrameInputs::default()
    };
    let mut col = Collector::new(cfg);
    let range = StageRange::new(Stage::Mfa, Stage::Mfa).map_err(|e| e.to_string())?;
    engine.run(&inputs, range, &mut col).map_err(|e| format!("run: {e}"))?;
    let second = col.tensors.remove("mfa.out").ok_or("second MFA run produced no mfa.out")?;
    let second_ms = col.stage_ms.get("mfa").copied().unwrap_or(f64::NAN);
    // Compare where the sparse one of the two is non-zero (its selected cells).
    let (sparse, dense) =
        if first.mfa_sparse() { (&first_out.data, &second) } else { (&second, &first_out.data) };
    let (cells, e) = (cfg.bev_cells(), cfg.mfa_embed);
    let (mut num, mut den, mut max_abs, mut selected) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for c in 0..cells {
        if (0..e).all(|k| sparse[k * cells + c] == 0.0) {
            continue;
        }
        selected += 1;
        for k in 0..e {
            let (a, b) = (sparse[k * cells + c] as f64, dense[k * cells + c] as f64);
            num += (a - b) * (a - b);
            den += b * b;
            max_abs = max_abs.max((a - b).abs());
        }
    }
    let rel = if den > 0.0 { (num / den).sqrt() } else { num.sqrt() };
    let mode = |c: &ModelConfig| {
        if c.mfa_sparse() {
            format!("sparse top-k {}", c.mfa_top_k)
        } else {
            "dense".into()
        }
    };
    if as_json {
        let v = json!({"first": mode(first), "second": mode(cfg), "first_mfa_ms": first_ms, "second_mfa_ms": second_ms,
            "selected_cells": selected, "rel_l2_at_selected": rel, "max_abs_at_selected": max_abs,
            "second_crc32": format!("{:08x}", crc32_f32(&second))});
        println!("{}", serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?);
    } else {
        println!(
            "mfa {}: {:.1} ms, {}: {:.1} ms ({:.2}x); at the {selected} selected cells sparse vs dense: rel L2 {rel:.2e}, max abs {max_abs:.2e}; second mfa.out crc32 {:08x}",
            mode(first),
            first_ms.unwrap_or(f64::NAN),
            mode(cfg),
            second_ms,
            second_ms / first_ms.unwrap_or(f64::NAN),
            crc32_f32(&second)
        );
    }
    Ok(())
}
