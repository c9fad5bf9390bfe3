//! `crn run`'s built-in scenes. The default is a validation scene of the synthetic driving world
//! (`crn-world`) generated in memory: scene `--world-seed N` of the `val` split with `--frames K`
//! keyframes, whose frames are, byte for byte, the files `crn dataset --split val --seed N
//! --scenes 1 --frames K` writes (same world seed, rig, supersampling; a world scene's traffic
//! depends on its length, so K is part of the choice). `--scene synthetic` is the older built-in
//! synthetic sequence (`crn_harness::scene`, planar ego motion, no ground truth).

use std::rc::Rc;

use crn_core::config::ModelConfig;
use crn_core::input::CameraCalib;
use crn_harness::tensor::{read_safetensors_bytes, read_safetensors_metadata};
use crn_world::dataset::{keyframe_file_bytes, make_keyframe, rig, scene_name, DatasetOptions, Split};
use crn_world::world::WorldScene;

use crate::dataset::DEFAULT_SUPERSAMPLE;
use crate::{LoadedFrame, Res, RunArgs};

/// The scene of a run without `--inputs`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BuiltIn {
    /// Validation scene N of the world (`--world-seed N`).
    World(u64),
    /// The built-in synthetic sequence of `--seed`.
    Synthetic,
}

/// The built-in scene `--scene` / `--world-seed` choose (`None` with `--inputs`, which they do
/// not combine with).
pub(crate) fn built_in(a: &RunArgs) -> Res<Option<BuiltIn>> {
    if !a.inputs.is_empty() {
        if let Some(s) = &a.scene {
            return Err(format!("--scene {s} chooses the built-in scene: not with --inputs"));
        }
        if let Some(n) = a.world_seed {
            return Err(format!("--world-seed {n} chooses a world scene: not with --inputs"));
        }
        return Ok(None);
    }
    match a.scene.as_deref().unwrap_or("world") {
        "world" => Ok(Some(BuiltIn::World(a.world_seed.unwrap_or(0)))),
        "synthetic" => match a.world_seed {
            Some(n) => Err(format!("--world-seed {n} chooses a world scene: not with --scene synthetic")),
            None => Ok(Some(BuiltIn::Synthetic)),
        },
        other => Err(format!("--scene {other:?}: expected `world` or `synthetic`")),
    }
}

/// A frame read from safetensors bytes: its token (the metadata's `token`, else `stem`), its
/// scene (the metadata's `scene`) and its tensors.
pub(crate) fn frame_from_bytes(bytes: &[u8], what: &str, stem: String) -> Res<LoadedFrame> {
    let map = read_safetensors_bytes(bytes).map_err(|e| format!("{what}: {e}"))?;
    let meta = read_safetensors_metadata(bytes).unwrap_or_default();
    let token = meta.get("token").cloned().unwrap_or(stem);
    Ok(LoadedFrame { token, scene: meta.get("scene").cloned(), map })
}

/// One keyframe of a world scene, generated when its turn comes.
pub(crate) struct WorldFrame {
    cfg: Rc<ModelConfig>,
    scene: Rc<WorldScene>,
    name: Rc<str>,
    rig: Rc<[CameraCalib]>,
    k: usize,
}

impl WorldFrame {
    /// The bytes of the keyframe's dataset file and its token.
    fn file_bytes(&self) -> Res<(Vec<u8>, String)> {
        let kf = make_keyframe(&self.cfg, &self.scene, &self.name, self.k, &self.rig, DEFAULT_SUPERSAMPLE);
        Ok((keyframe_file_bytes(&kf).map_err(|e| e.to_string())?, kf.token))
    }

    /// The keyframe's tensors, read from the bytes of its dataset file.
    pub(crate) fn load(&self) -> Res<LoadedFrame> {
        let (bytes, token) = self.file_bytes()?;
        frame_from_bytes(&bytes, &token, token.clone())
    }
}

/// The `frames` keyframes of validation scene `index` for `cfg`, and a description of the scene.
pub(crate) fn world_frames(cfg: &ModelConfig, index: u64, frames: usize) -> Res<(Vec<WorldFrame>, String)> {
    let opts = DatasetOptions {
        cfg: *cfg,
        split: Split::Val,
        scenes: 1,
        frames,
        seed: index,
        supersample: DEFAULT_SUPERSAMPLE,
    };
    opts.validate().map_err(|e| format!("world scene (--world-seed {index}, --frames {frames}): {e}"))?;
    let rig: Rc<[CameraCalib]> = rig(cfg).map_err(|e| e.to_string())?.into();
    let seed = opts.scene_seed(0);
    let scene = Rc::new(WorldScene::generate(seed, &opts.world_params()));
    let name: Rc<str> = scene_name(Split::Val, seed).into();
    let cfg = Rc::new(*cfg);
    let described = format!(
        "world validation scene {name} ({frames} keyframes, as `crn dataset --split val --seed {index} --scenes 1 --frames {frames}` writes them)"
    );
    let out = (0..frames)
        .map(|k| WorldFrame {
            cfg: cfg.clone(),
            scene: scene.clone(),
            name: name.clone(),
            rig: rig.clone(),
            k,
        })
        .collect();
    Ok((out, described))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crn_core::config::TINY;

    /// The in-memory frames are the bytes `crn dataset --split val --seed 1 --scenes 1
    /// --frames 2` writes (the CLI test compares the tensors of the default scene too).
    #[test]
    fn world_frames_are_the_dataset_files_byte_for_byte() {
        let dir = std::env::temp_dir().join(format!("crn-world-frames-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let opts = DatasetOptions {
            cfg: TINY,
            split: Split::Val,
            scenes: 1,
            frames: 2,
            seed: 1,
            supersample: DEFAULT_SUPERSAMPLE,
        };
        let summary = crn_world::dataset::write_dataset(&opts, &dir, &mut |_, _| {}).unwrap();
        let (frames, described) = world_frames(&TINY, 1, 2).unwrap();
        assert!(described.contains("val-1000000001"), "{described}");
        assert_eq!(frames.len(), 2);
        for (f, token) in frames.iter().zip(&summary.tokens) {
            let (bytes, t) = f.file_bytes().unwrap();
            assert_eq!(&t, token);
            let file = std::fs::read(dir.join("frames").join(format!("{token}.safetensors"))).unwrap();
            assert!(bytes == file, "{token}: {} vs {} bytes", bytes.len(), file.len());
            let loaded = f.load().unwrap();
            assert_eq!(
                (loaded.token.as_str(), loaded.scene.as_deref()),
                (token.as_str(), Some("val-1000000001"))
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
