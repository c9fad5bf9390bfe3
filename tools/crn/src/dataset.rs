//! `crn dataset`: writes scenes of the synthetic world (crn-world) for a configuration — one
//! safetensors file per keyframe in the engine's input layout plus ground truth, and the ground
//! truth as nuScenes JSON — or, with `--preview`, one picture of a keyframe.

use std::path::PathBuf;
use std::time::Instant;

use crn_world::dataset::{write_dataset, DatasetOptions, Split};
use crn_world::world::WorldScene;

use crate::{config_by_name, Res};

/// `crn dataset`'s camera supersampling, which `crn run`'s world scene uses too.
pub(crate) const DEFAULT_SUPERSAMPLE: usize = 2;

#[derive(clap::Args)]
pub(crate) struct DatasetArgs {
    /// Configuration the frames are made for (camera count, image size, BEV range).
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Number of scenes.
    #[arg(long, default_value_t = 1)]
    scenes: usize,
    /// Keyframes per scene (2 Hz).
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Offset of the first scene in the split's seed range: scene i has world seed
    /// base(split) + seed + i (train 0, val 1e9, test 2e9).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Split: `train`, `val` or `test` (disjoint seed ranges).
    #[arg(long, default_value = "train")]
    split: String,
    /// Output directory (frames/, gt.json, dataset.json).
    #[arg(long, required_unless_present = "preview")]
    out: Option<PathBuf>,
    /// Write a picture of one keyframe instead (the six cameras and the BEV with ground-truth
    /// boxes and radar points) to this PNG file: scene `--seed` of `--split`, keyframe
    /// `--preview-frame`.
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Keyframe shown by `--preview`.
    #[arg(long, default_value_t = 0)]
    preview_frame: usize,
    /// Camera resolution of the preview, as a fraction of 1600×900.
    #[arg(long, default_value_t = 0.25)]
    preview_scale: f64,
    /// Camera supersampling per axis (anti-aliasing), 1–4.
    #[arg(long, default_value_t = DEFAULT_SUPERSAMPLE)]
    supersample: usize,
}

pub(crate) fn dataset(a: DatasetArgs) -> Res<()> {
    let cfg = *config_by_name(&a.config)?;
    let split = Split::from_name(&a.split)
        .ok_or_else(|| format!("--split {:?}: expected train, val or test", a.split))?;
    let opts = DatasetOptions {
        cfg,
        split,
        scenes: a.scenes,
        frames: a.frames,
        seed: a.seed,
        supersample: a.supersample,
    };
    opts.validate().map_err(|e| e.to_string())?;
    if let Some(path) = &a.preview {
        if !(a.preview_scale > 0.0 && a.preview_scale <= 1.0) {
            return Err("--preview-scale must be in (0, 1]".into());
        }
        let frames = a.preview_frame + 1;
        let o = DatasetOptions { frames, ..opts };
        let scene = WorldScene::generate(o.scene_seed(0), &o.world_params());
        let pic = crn_world::preview::preview(&cfg, &scene, a.preview_frame, a.preview_scale)
            .map_err(|e| e.to_string())?;
        pic.write_png(path).map_err(|e| e.to_string())?;
        println!(
            "wrote {} ({}×{}): scene {} keyframe {}",
            path.display(),
            pic.width,
            pic.height,
            crn_world::dataset::scene_name(split, o.scene_seed(0)),
            a.preview_frame
        );
        return Ok(());
    }
    let Some(out) = a.out else { return Err("--out is required".into()) };
    let total = opts.scenes * opts.frames;
    let bar = indicatif::ProgressBar::new(total as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "writing {bar:40} {pos}/{len} keyframes, {elapsed} (eta {eta})",
    ) {
        bar.set_style(style);
    }
    let t0 = Instant::now();
    let summary = write_dataset(&opts, &out, &mut |done, _| bar.set_position(done as u64))
        .map_err(|e| e.to_string())?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    let s = &summary.stats;
    let kf = s.keyframes.max(1) as f64;
    println!(
        "wrote {} keyframes of {} ({} scenes × {} frames, split {}) to {} in {:.1} s ({:.1} ms per keyframe)",
        s.keyframes,
        cfg.name,
        opts.scenes,
        opts.frames,
        split.name(),
        out.display(),
        secs,
        1e3 * secs / kf
    );
    println!(
        "size: {:.1} MB ({:.0} kB per keyframe); objects in the BEV range per keyframe: {:.1}; radar points per keyframe: {:.0}",
        s.bytes as f64 / 1e6,
        s.bytes as f64 / kf / 1e3,
        s.in_range_per_class.iter().sum::<usize>() as f64 / kf,
        s.radar_points as f64 / kf
    );
    Ok(())
}
