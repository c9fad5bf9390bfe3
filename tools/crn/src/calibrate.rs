//! `crn calibrate`: runs the f32 model over calibration scenes and writes the per-tensor ranges
//! (`calibration.json`, docs/calibration.md) that `crn convert --precision int8` quantizes with.

use std::path::{Path, PathBuf};

use crn_core::pipeline::{Engine, ImageInput, Stage, StageRange, TENSORS};
use crn_core::plan::plan;
use crn_harness::aligned::AlignedBuf;
use crn_harness::calibration::{check_percentile, RangeCollector};
use crn_harness::tensor::{read_safetensors, Tensor, TensorMap};
use crn_harness::{inputs, report, scene};

use crate::{apply_temporal, apply_top_k, config_by_name, ego_pose, frame_inputs, load_blob, Res, EGO_POSE};

#[derive(clap::Args)]
pub(crate) struct CalibrateArgs {
    /// Configuration name.
    #[arg(long, default_value = "crn-r18")]
    config: String,
    /// Weights: a safetensors checkpoint with reference names, or an f32 engine blob (the
    /// trained `tiny` weights: `weights/tiny.safetensors`). Default (or `random`): the built-in
    /// synthetic weights of `--seed`.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Frames of the built-in synthetic sequence (planar ego motion on the nuScenes rig).
    #[arg(long, default_value_t = 8, conflicts_with = "inputs")]
    frames: usize,
    /// A directory of input safetensors files (as `crn run --inputs` reads them), run as one
    /// sequence in file-name order. The first file's calibration is the rig of the whole run.
    #[arg(long)]
    inputs: Option<PathBuf>,
    /// Start from camera images (Stage `image`): the built-in synthetic raw images, or
    /// `camera.image` from the input files.
    #[arg(long)]
    images: bool,
    /// Also estimate the two-sided percentiles `p_lo`, `p_hi` of every tensor, e.g. `99.99`
    /// (a value in (50, 100]; a streaming histogram of 65536 bins per tensor).
    #[arg(long)]
    percentile: Option<f64>,
    /// Where to write the ranges.
    #[arg(long, default_value = "calibration.json")]
    out: PathBuf,
    /// MFA queries: a number N_k (sparse top-k) or `all` (dense). Default: the configuration's own.
    #[arg(long)]
    top_k: Option<String>,
    /// Temporal fusion mode: `exact` or `streaming`. Default: the configuration's own.
    #[arg(long)]
    temporal: Option<String>,
    /// Seed of the built-in weights and scenes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Where the frames come from.
enum Source {
    /// The built-in synthetic sequence: one input map per frame.
    Synthetic(Vec<TensorMap>),
    /// Input files, in order.
    Files(Vec<PathBuf>),
}

impl Source {
    fn len(&self) -> usize {
        match self {
            Source::Synthetic(v) => v.len(),
            Source::Files(v) => v.len(),
        }
    }

    /// Frame `i`'s tensors (files are read one at a time, so a long run holds one frame).
    fn frame(&self, i: usize) -> Res<(String, std::borrow::Cow<'_, TensorMap>)> {
        match self {
            Source::Synthetic(v) => Ok((format!("synthetic frame {i}"), std::borrow::Cow::Borrowed(&v[i]))),
            Source::Files(v) => {
                let p = &v[i];
                let m = read_safetensors(p).map_err(|e| format!("{}: {e}", p.display()))?;
                Ok((p.display().to_string(), std::borrow::Cow::Owned(m)))
            }
        }
    }
}

/// The `*.safetensors` files of `dir`, sorted by name.
fn input_files(dir: &Path) -> Res<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(format!("{}: no *.safetensors input files", dir.display()));
    }
    Ok(files)
}

pub(crate) fn calibrate(a: CalibrateArgs) -> Res<()> {
    if let Some(p) = a.percentile {
        check_percentile(p).map_err(|e| format!("--percentile: {e}"))?;
    }
    let cfg = &apply_temporal(
        &apply_top_k(config_by_name(&a.config)?, a.top_k.as_deref())?,
        a.temporal.as_deref(),
    )?;
    let blob = load_blob(
        cfg,
        &crate::trained::Weights::random_by_default(a.weights.as_deref()),
        a.seed,
        crn_core::weights::blob::Precision::F32,
        &Default::default(),
    )?;
    let (source, described) = match &a.inputs {
        Some(dir) => (Source::Files(input_files(dir)?), format!("input files in {}", dir.display())),
        None => {
            if a.frames == 0 {
                return Err("--frames: at least one frame".into());
            }
            let seq = scene::synthetic_sequence(cfg, a.seed, a.frames);
            let maps = seq
                .iter()
                .map(|f| {
                    let mut m = inputs::scene_to_inputs(&f.scene);
                    let pose: Vec<f32> = f.ego_pose.iter().flatten().map(|&v| v as f32).collect();
                    m.insert(EGO_POSE.to_string(), Tensor { shape: vec![4, 4], data: pose });
                    m
                })
                .collect();
            (Source::Synthetic(maps), format!("synthetic sequence, seed {}", a.seed))
        }
    };
    let described = if a.images { format!("{described}, from camera images") } else { described };
    let from = if a.images { Stage::Image } else { Stage::Camera };
    let range = StageRange::new(from, Stage::Decode).map_err(|e| e.to_string())?;

    let mut arena = AlignedBuf::zeroed(plan(cfg).arena_bytes);
    let mut engine =
        Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).map_err(|e| format!("weights: {e}"))?;
    {
        // One rig for the whole run: the first frame's calibration.
        let (token, first) = source.frame(0)?;
        let calib = inputs::calib_from_inputs(cfg, &first).map_err(|e| format!("{token}: {e}"))?;
        engine.set_calibration(&calib).map_err(|e| format!("calibration: {e}"))?;
    }

    let mut collector = RangeCollector::new(a.percentile).map_err(|e| e.to_string())?;
    let n = source.len();
    let bar = indicatif::ProgressBar::new(n as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "calibrating {bar:40} {pos}/{len} frames, {elapsed} (eta {eta})",
    ) {
        bar.set_style(style);
    }
    for i in 0..n {
        let (token, map) = source.frame(i)?;
        let points = inputs::radar_from_inputs(&map).map_err(|e| format!("{token}: {e}"))?;
        let frame = frame_inputs(cfg, &map, range, Some(&points), ego_pose(&map)?)?;
        let raw;
        let images = if a.images {
            match (map.get("camera.image"), &source) {
                (Some(t), _) => Some(ImageInput::Normalised(&t.data)),
                (None, Source::Synthetic(_)) => {
                    raw = crn_harness::images::raw_images(cfg, a.seed.wrapping_mul(1000) + i as u64);
                    Some(ImageInput::Raw(&raw))
                }
                (None, Source::Files(_)) => return Err(format!("{token}: --images needs camera.image")),
            }
        } else {
            None
        };
        engine
            .run_with_images(&frame, images, range, &mut collector)
            .map_err(|e| format!("{token}: run: {e}"))?;
        // The stage tensors this frame read as inputs (e.g. `camera.neck` when starting at the
        // camera stage) are part of the int8 model too: record them.
        let produced = collector.take_frame_outputs();
        for t in TENSORS {
            if t.producer() < range.from && !produced.contains(&t.name()) {
                if let Some(x) = map.get(t.name()) {
                    collector.add(t.name(), &x.data);
                }
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let file = collector.to_file(cfg, n, &described);
    file.validate().map_err(|e| format!("internal: the ranges do not validate: {e}"))?;
    file.write(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;

    let opt = |v: Option<f32>| v.map(|v| format!("{v:.5}")).unwrap_or_else(|| "–".into());
    let rows: Vec<Vec<String>> = file
        .tensors
        .iter()
        .map(|t| {
            vec![
                t.name.clone(),
                t.count.to_string(),
                t.nonfinite.to_string(),
                opt(t.min),
                opt(t.max),
                t.mean.map(|m| format!("{m:.5}")).unwrap_or_else(|| "–".into()),
                opt(t.p_lo),
                opt(t.p_hi),
            ]
        })
        .collect();
    print!(
        "{}",
        report::text_table(&["tensor", "count", "non-finite", "min", "max", "mean", "p_lo", "p_hi"], &rows)
    );
    let pct = a.percentile.map(|p| format!(", percentile {p}")).unwrap_or_default();
    println!(
        "wrote the ranges of {} tensors over {n} frames ({}, {described}{pct}) to {}",
        file.tensors.len(),
        cfg.name,
        a.out.display()
    );
    Ok(())
}
