//! The dataset writer behind `crn dataset`: scenes of the world rendered and simulated for one
//! configuration, one safetensors file per keyframe in the engine's input layout plus the
//! ground truth, and the ground truth again as nuScenes-format JSON.
//!
//! # Layout of a dataset directory
//! ```text
//! DIR/dataset.json                 what was generated: configuration, split, seeds, frames,
//!                                  sizes, scene statistics
//! DIR/gt.json                      ground truth in nuScenes format (crn eval reads it)
//! DIR/frames/<token>.safetensors   one file per keyframe
//! ```
//! A keyframe's token is `<split>-<scene seed, 10 digits>-<frame, 3 digits>`; the scene name is
//! the token without the frame. Each frame file's `__metadata__` holds `token`, `scene`,
//! `frame` and `timestamp_us`.
//!
//! # Tensors of a keyframe file
//! | name | dtype | shape | meaning |
//! |---|---|---|---|
//! | `calib.intrinsics` | F32 | (N, 3, 3) | raw 1600×900 pinhole K (nuScenes rig) |
//! | `calib.cam_to_ego` | F32 | (N, 4, 4) | camera → ego |
//! | `calib.ida` | F32 | (N, 4, 4) | the configuration's eval ida (raw → network pixel) |
//! | `ego.pose` | F32 | (4, 4) | ego → global of the keyframe: the mean of the cameras' ego poses |
//! | `ego.pose_cam` | F32 | (N, 4, 4) | ego → global at each camera's exposure |
//! | `radar.points` | F32 | (P, 7) | x, y, z, RCS, vx, vy (compensated), sweep; keyframe ego frame |
//! | `camera.pixels` | U8 | (N, Hs, W, 3) | RGB, the raw image at the eval scale (Hs = round(900·s), W = image_w), **before** the crop |
//! | `gt.depth` | F16 | (N, Hs, W) | camera-frame depth of each pixel, metres, 0 = sky |
//! | `gt.boxes` | F32 | (M, 9) | x, y, z (centre), l, w, h, yaw, vx, vy in the keyframe ego frame |
//! | `gt.labels` | I32 | (M) | class index (nuScenes detection order) |
//! | `gt.track_ids` | I32 | (M) | persistent track id |
//! | `gt.attributes` | I32 | (M) | index in [`ATTRIBUTE_NAMES`], −1 for none |
//! | `gt.num_lidar_pts` | I32 | (M) | simulated LiDAR hits |
//! | `gt.num_radar_pts` | I32 | (M) | radar points of the keyframe's own sweeps |
//! | `gt.visibility` | I32 | (M) | nuScenes visibility level 1–4 |
//! | `gt.seg` | U8 | (2, G, G) | vehicle and drivable-area maps ([`crate::gt::SegGrid`]) |
//! | `gt.radar_owner` | I32 | (P) | track id of the object each radar point came from, 0 = clutter |
//!
//! `camera.image` (the normalised network input) is `camera.pixels` cropped to rows
//! `crop_top .. crop_top + image_h` and normalised as the engine does
//! ([`crn_core::stages::image::normalize`]); [`camera_image`] computes it.
//!
//! # Splits
//! A split is a seed range: scene `i` of `--seed S` has world seed `base + S + i` with base 0
//! for `train`, 1 000 000 000 for `val` and 2 000 000 000 for `test`; `S + i` must stay below
//! 1 000 000 000, so the splits never share a scene.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use crn_core::input::CameraCalib;
use crn_core::ModelConfig;
use crn_harness::scene::{try_nuscenes_rig, ObjectClass};
use crn_harness::tensor::{write_typed_safetensors_bytes, TypedData, TypedTensorMap};
use half::f16;
use serde_json::{json, Value};

use crate::geom::{mat_mul, widen, yaw_quaternion, Pose2};
use crate::gt::{keyframe_boxes, segmentation, GtBox, SegGrid};
use crate::radar::{simulate_radar, RadarOptions};
use crate::render::{render_camera, CameraView, RenderOptions, Visibility};
use crate::sensors::{camera_time, keyframe_ego_pose, keyframe_time};
use crate::world::{Attribute, WorldParams, WorldScene};

/// Scenes a split can hold (the width of its seed range).
pub const SPLIT_SPAN: u64 = 1_000_000_000;

/// nuScenes attribute names in the order `gt.attributes` indexes them.
pub const ATTRIBUTE_NAMES: [&str; 8] = [
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
];

/// Index of an attribute in [`ATTRIBUTE_NAMES`] (−1 for none).
pub fn attribute_index(a: Attribute) -> i32 {
    ATTRIBUTE_NAMES.iter().position(|&n| n == a.name()).map(|i| i as i32).unwrap_or(-1)
}

/// A dataset split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training scenes: seeds 0 … 999 999 999.
    Train,
    /// Validation scenes: seeds 1 000 000 000 … 1 999 999 999.
    Val,
    /// Held-out test scenes: seeds 2 000 000 000 … 2 999 999 999.
    Test,
}

impl Split {
    /// First world seed of the split.
    pub fn base(self) -> u64 {
        match self {
            Split::Train => 0,
            Split::Val => SPLIT_SPAN,
            Split::Test => 2 * SPLIT_SPAN,
        }
    }
    /// Name (`train`, `val`, `test`).
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
    /// The split of a name.
    pub fn from_name(s: &str) -> Option<Split> {
        [Split::Train, Split::Val, Split::Test].into_iter().find(|x| x.name() == s)
    }
}

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetOptions {
    /// The configuration the frames are made for (cameras, image size, BEV range).
    pub cfg: ModelConfig,
    /// Split.
    pub split: Split,
    /// Number of scenes.
    pub scenes: usize,
    /// Keyframes per scene.
    pub frames: usize,
    /// Offset of the first scene within the split's seed range.
    pub seed: u64,
    /// Camera supersampling per axis.
    pub supersample: usize,
}

/// Why a dataset cannot be written.
#[derive(Debug)]
pub enum DatasetError {
    /// The options are out of range.
    Options(String),
    /// The configuration cannot be served by the nuScenes rig.
    Rig(String),
    /// File system error.
    Io(PathBuf, std::io::Error),
    /// Serialisation error.
    Format(String),
}

impl fmt::Display for DatasetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DatasetError::Options(s) => write!(f, "{s}"),
            DatasetError::Rig(s) => write!(f, "{s}"),
            DatasetError::Io(p, e) => write!(f, "{}: {e}", p.display()),
            DatasetError::Format(s) => write!(f, "{s}"),
        }
    }
}

impl std::error::Error for DatasetError {}

impl DatasetOptions {
    /// Checks the options (scene count, frames, seed range).
    pub fn validate(&self) -> Result<(), DatasetError> {
        if self.scenes == 0 || self.frames == 0 {
            return Err(DatasetError::Options("--scenes and --frames must be at least 1".into()));
        }
        if self.frames > 400 {
            return Err(DatasetError::Options("--frames: at most 400 keyframes (200 s) per scene".into()));
        }
        if !(1..=4).contains(&self.supersample) {
            return Err(DatasetError::Options("supersampling must be 1..=4".into()));
        }
        let last = self.seed.checked_add(self.scenes as u64);
        if last.is_none_or(|l| l > SPLIT_SPAN) {
            return Err(DatasetError::Options(format!(
                "--seed {} with {} scenes leaves the {} split's seed range (seed + scenes ≤ {SPLIT_SPAN})",
                self.seed,
                self.scenes,
                self.split.name()
            )));
        }
        Ok(())
    }

    /// World seed of scene `i`.
    pub fn scene_seed(&self, i: usize) -> u64 {
        self.split.base() + self.seed + i as u64
    }

    /// World parameters of a scene of these options (long enough for every keyframe and the
    /// radar's past sweeps).
    pub fn world_params(&self) -> WorldParams {
        WorldParams { duration_s: keyframe_time(self.frames) + 1.0, ..WorldParams::default() }
    }
}

/// Name of the scene of a world seed.
pub fn scene_name(split: Split, world_seed: u64) -> String {
    format!("{}-{world_seed:010}", split.name())
}

/// Token of keyframe `k` of a scene.
pub fn token(scene: &str, k: usize) -> String {
    format!("{scene}-{k:03}")
}

/// One generated keyframe.
#[derive(Clone, Debug)]
pub struct Keyframe {
    /// Sample token.
    pub token: String,
    /// Scene name.
    pub scene: String,
    /// Frame index in the scene.
    pub frame: usize,
    /// Timestamp, microseconds.
    pub timestamp_us: u64,
    /// Ego → global of the keyframe.
    pub ego: Pose2,
    /// Annotated boxes.
    pub boxes: Vec<GtBox>,
    /// The frame file's tensors.
    pub tensors: TypedTensorMap,
    /// Radar points in the frame.
    pub radar_points: usize,
}

fn f32s<const R: usize, const C: usize>(m: &[[f64; C]; R]) -> Vec<f32> {
    m.iter().flatten().map(|&v| v as f32).collect()
}

/// The camera rig of a configuration (the nuScenes rig with the configuration's eval ida).
pub fn rig(cfg: &ModelConfig) -> Result<Vec<CameraCalib>, DatasetError> {
    try_nuscenes_rig(cfg).map_err(|e| DatasetError::Rig(e.to_string()))
}

/// Rows of the stored camera pixels: the raw height at the eval scale, `round(raw_h · s)`.
pub fn stored_rows(cfg: &ModelConfig) -> usize {
    (cfg.raw_image_h as f64 * f64::from(cfg.ida_scale())).round() as usize
}

/// Generates keyframe `k` of a scene.
pub fn make_keyframe(
    cfg: &ModelConfig,
    scene: &WorldScene,
    scene_name: &str,
    k: usize,
    rig: &[CameraCalib],
    supersample: usize,
) -> Keyframe {
    let n = rig.len();
    let t_key = keyframe_time(k);
    let ego = keyframe_ego_pose(scene, k, n);
    let scale = f64::from(cfg.ida_scale());
    let (hs, ws) = (stored_rows(cfg), cfg.image_w);
    let opts = RenderOptions { supersample, ..RenderOptions::default() };

    let mut pixels = Vec::with_capacity(n * hs * ws * 3);
    let mut depth = Vec::with_capacity(n * hs * ws);
    let mut visibility: Vec<Vec<Visibility>> = Vec::with_capacity(n);
    let mut pose_cam = Vec::with_capacity(n * 16);
    for (c, calib) in rig.iter().enumerate() {
        let t = camera_time(k, c);
        let cam_ego = scene.ego_pose(t);
        pose_cam.extend(f32s(&cam_ego.matrix()));
        let cam_to_global = mat_mul(&cam_ego.matrix(), &widen(&calib.cam_to_ego));
        let mut view = CameraView::from_calib(calib, cfg.raw_image_w, cfg.raw_image_h, scale, cam_to_global);
        // The stored size is the engine's: W = image_w exactly, Hs rows.
        view.width = ws;
        view.height = hs;
        let states = scene.states_at(t);
        let (img, vis) = render_camera(scene, &states, &view, &opts);
        pixels.extend_from_slice(&img.rgb);
        depth.extend(img.depth_m.iter().map(|&d| f16::from_f32(d)));
        visibility.push(vis);
    }

    let radar = simulate_radar(scene, t_key, ego, &RadarOptions::default(), scene.seed ^ ((k as u64) << 32));
    let states = scene.states_at(t_key);
    let boxes = keyframe_boxes(scene, &states, &ego, &visibility, &radar.sweep0_points_per_actor);
    let grid = SegGrid::for_range(f64::from(cfg.range_m()));
    let seg = segmentation(scene, &states, &ego, &grid);

    let mut t = TypedTensorMap::new();
    let mut k9 = Vec::with_capacity(n * 9);
    let mut e16 = Vec::with_capacity(n * 16);
    let mut a16 = Vec::with_capacity(n * 16);
    for c in rig {
        k9.extend(c.intrinsics.iter().flatten());
        e16.extend(c.cam_to_ego.iter().flatten());
        a16.extend(c.ida.iter().flatten());
    }
    t.insert("calib.intrinsics".into(), (vec![n, 3, 3], TypedData::F32(k9)));
    t.insert("calib.cam_to_ego".into(), (vec![n, 4, 4], TypedData::F32(e16)));
    t.insert("calib.ida".into(), (vec![n, 4, 4], TypedData::F32(a16)));
    t.insert("ego.pose".into(), (vec![4, 4], TypedData::F32(f32s(&ego.matrix()))));
    t.insert("ego.pose_cam".into(), (vec![n, 4, 4], TypedData::F32(pose_cam)));
    let p = radar.points.len();
    t.insert(
        "radar.points".into(),
        (vec![p, 7], TypedData::F32(radar.points.iter().flatten().copied().collect())),
    );
    t.insert(
        "gt.radar_owner".into(),
        (vec![p], TypedData::I32(radar.owner.iter().map(|&o| o as i32).collect())),
    );
    t.insert("camera.pixels".into(), (vec![n, hs, ws, 3], TypedData::U8(pixels)));
    t.insert("gt.depth".into(), (vec![n, hs, ws], TypedData::F16(depth)));
    let m = boxes.len();
    let mut b9 = Vec::with_capacity(m * 9);
    for b in &boxes {
        let v = [
            b.center_ego[0],
            b.center_ego[1],
            b.center_ego[2],
            b.size[0],
            b.size[1],
            b.size[2],
            b.yaw_ego,
            b.velocity_ego[0],
            b.velocity_ego[1],
        ];
        b9.extend(v.iter().map(|&x| x as f32));
    }
    let ints = |f: &dyn Fn(&GtBox) -> i32| TypedData::I32(boxes.iter().map(f).collect());
    t.insert("gt.boxes".into(), (vec![m, 9], TypedData::F32(b9)));
    t.insert("gt.labels".into(), (vec![m], ints(&|b| b.class.index() as i32)));
    t.insert("gt.track_ids".into(), (vec![m], ints(&|b| b.id as i32)));
    t.insert("gt.attributes".into(), (vec![m], ints(&|b| attribute_index(b.attribute))));
    t.insert("gt.num_lidar_pts".into(), (vec![m], ints(&|b| b.num_lidar_pts as i32)));
    t.insert("gt.num_radar_pts".into(), (vec![m], ints(&|b| b.num_radar_pts as i32)));
    t.insert("gt.visibility".into(), (vec![m], ints(&|b| i32::from(b.visibility))));
    t.insert("gt.seg".into(), (vec![2, grid.cells, grid.cells], TypedData::U8(seg)));

    Keyframe {
        token: token(scene_name, k),
        scene: scene_name.to_string(),
        frame: k,
        timestamp_us: (t_key * 1e6).round() as u64,
        ego,
        boxes,
        tensors: t,
        radar_points: p,
    }
}

/// The normalised `camera.image` (N, 3, image_h, image_w) of stored `camera.pixels`
/// (N, Hs, W, 3): rows `crop_top .. crop_top + image_h`, normalised as the engine normalises.
pub fn camera_image(cfg: &ModelConfig, pixels: &[u8]) -> Result<Vec<f32>, DatasetError> {
    let (hs, w, h) = (stored_rows(cfg), cfg.image_w, cfg.image_h);
    let crop = cfg.ida_crop_top() as usize;
    let per_cam = hs * w * 3;
    if pixels.len() != cfg.cameras * per_cam || crop + h > hs {
        return Err(DatasetError::Format(format!(
            "camera.pixels: {} bytes, expected {} ({} × {hs} × {w} × 3)",
            pixels.len(),
            cfg.cameras * per_cam,
            cfg.cameras
        )));
    }
    let mut out = vec![0.0f32; cfg.cameras * 3 * h * w];
    for (cam, dst) in out.chunks_exact_mut(3 * h * w).enumerate() {
        let src = &pixels[cam * per_cam + crop * w * 3..cam * per_cam + (crop + h) * w * 3];
        crn_core::stages::image::normalize(src, h, w, dst)
            .map_err(|e| DatasetError::Format(format!("{e:?}")))?;
    }
    Ok(out)
}

/// The nuScenes-format record of a ground-truth box (global frame; `size` is w, l, h).
fn gt_record(token: &str, ego: &Pose2, b: &GtBox) -> Value {
    let q = yaw_quaternion(b.yaw_global);
    json!({
        "sample_token": token,
        "translation": b.center_global,
        "size": [b.size[1], b.size[0], b.size[2]],
        "rotation": q,
        "velocity": b.velocity_global,
        "ego_translation": [b.center_global[0] - ego.x, b.center_global[1] - ego.y, b.center_global[2]],
        "num_pts": (b.num_lidar_pts + b.num_radar_pts) as i64,
        "num_lidar_pts": b.num_lidar_pts,
        "num_radar_pts": b.num_radar_pts,
        "detection_name": b.class.name(),
        "detection_score": -1.0,
        "attribute_name": b.attribute.name(),
        "instance_token": format!("{}", b.id),
        "visibility": format!("{}", b.visibility),
        "translation_ego": b.center_ego,
        "yaw_ego": b.yaw_ego,
        "velocity_ego": b.velocity_ego,
    })
}

/// The `ego_pose` record of a keyframe.
fn pose_record(ego: &Pose2) -> Value {
    json!({ "translation": [ego.x, ego.y, 0.0], "rotation": yaw_quaternion(ego.yaw) })
}

/// Scene statistics of a dataset (what the README compares with nuScenes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stats {
    /// Keyframes.
    pub keyframes: usize,
    /// Boxes per class within the configuration's BEV range (|x|, |y| < R) and with at least
    /// one LiDAR or radar point.
    pub in_range_per_class: [usize; 10],
    /// Boxes per class within 50 m of the ego (the nuScenes vehicle evaluation range), with
    /// points.
    pub within_50m_per_class: [usize; 10],
    /// Histogram of centre distances of annotated boxes with points, 10 m bins from 0 to 80 m.
    pub distance_hist_10m: [usize; 8],
    /// Radar points, summed over keyframes.
    pub radar_points: usize,
    /// Radar points on objects, summed.
    pub radar_points_on_objects: usize,
    /// Boxes with points but no radar point on them (within the BEV range).
    pub in_range_without_radar: usize,
    /// Boxes in range per visibility level 1–4.
    pub in_range_visibility: [usize; 4],
    /// Bytes written.
    pub bytes: u64,
}

impl Stats {
    fn add(&mut self, cfg: &ModelConfig, kf: &Keyframe) {
        self.keyframes += 1;
        self.radar_points += kf.radar_points;
        let r = f64::from(cfg.range_m());
        for b in &kf.boxes {
            if b.num_lidar_pts + b.num_radar_pts == 0 {
                continue;
            }
            let d = b.center_ego[0].hypot(b.center_ego[1]);
            let c = b.class.index();
            if b.center_ego[0].abs() < r && b.center_ego[1].abs() < r {
                self.in_range_per_class[c] += 1;
                self.in_range_visibility[usize::from(b.visibility.clamp(1, 4)) - 1] += 1;
                if b.num_radar_pts == 0 {
                    self.in_range_without_radar += 1;
                }
            }
            if d < 50.0 {
                self.within_50m_per_class[c] += 1;
            }
            if let Some(h) = self.distance_hist_10m.get_mut((d / 10.0) as usize) {
                *h += 1;
            }
            self.radar_points_on_objects += b.num_radar_pts;
        }
    }

    /// As JSON (class names as keys).
    pub fn to_json(&self) -> Value {
        let per = |a: &[usize; 10]| -> Value {
            ObjectClass::ALL.iter().zip(a).map(|(c, n)| (c.name().to_string(), json!(n))).collect()
        };
        let kf = self.keyframes.max(1) as f64;
        json!({
            "keyframes": self.keyframes,
            "boxes_in_bev_range_per_class": per(&self.in_range_per_class),
            "boxes_in_bev_range_per_keyframe": self.in_range_per_class.iter().sum::<usize>() as f64 / kf,
            "boxes_within_50m_per_class": per(&self.within_50m_per_class),
            "boxes_within_50m_per_keyframe": self.within_50m_per_class.iter().sum::<usize>() as f64 / kf,
            "distance_histogram_10m": self.distance_hist_10m,
            "radar_points_per_keyframe": self.radar_points as f64 / kf,
            "radar_points_on_objects_per_keyframe": self.radar_points_on_objects as f64 / kf,
            "boxes_in_bev_range_without_radar": self.in_range_without_radar,
            "boxes_in_bev_range_per_visibility": self.in_range_visibility,
            "bytes": self.bytes,
            "bytes_per_keyframe": self.bytes as f64 / kf,
        })
    }
}

/// What [`write_dataset`] wrote.
#[derive(Clone, Debug)]
pub struct Summary {
    /// Statistics.
    pub stats: Stats,
    /// Tokens of the keyframes, in order.
    pub tokens: Vec<String>,
}

fn io(p: &Path) -> impl Fn(std::io::Error) -> DatasetError + '_ {
    move |e| DatasetError::Io(p.to_path_buf(), e)
}

/// The bytes of a keyframe's file `frames/<token>.safetensors`: its tensors with the metadata
/// `token`, `scene`, `frame` and `timestamp_us`. `crn run` runs a world scene from these bytes
/// in memory, so its frames are the files [`write_dataset`] writes.
pub fn keyframe_file_bytes(kf: &Keyframe) -> Result<Vec<u8>, DatasetError> {
    let mut meta = BTreeMap::new();
    meta.insert("token".to_string(), kf.token.clone());
    meta.insert("scene".to_string(), kf.scene.clone());
    meta.insert("frame".to_string(), kf.frame.to_string());
    meta.insert("timestamp_us".to_string(), kf.timestamp_us.to_string());
    write_typed_safetensors_bytes(&kf.tensors, Some(&meta)).map_err(|e| DatasetError::Format(e.to_string()))
}

/// Writes a dataset into `out` (created if missing; existing frame files of the same tokens are
/// overwritten). `progress(done, total)` is called after every keyframe.
pub fn write_dataset(
    opts: &DatasetOptions,
    out: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Summary, DatasetError> {
    opts.validate()?;
    let cfg = &opts.cfg;
    let rig = rig(cfg)?;
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir).map_err(io(&frames_dir))?;
    let total = opts.scenes * opts.frames;
    let mut stats = Stats::default();
    let mut samples = serde_json::Map::new();
    let mut results = serde_json::Map::new();
    let mut tokens = Vec::with_capacity(total);
    let mut scenes = Vec::with_capacity(opts.scenes);
    let params = opts.world_params();
    for i in 0..opts.scenes {
        let seed = opts.scene_seed(i);
        let name = scene_name(opts.split, seed);
        let scene = WorldScene::generate(seed, &params);
        scenes.push(json!({ "name": name, "world_seed": seed, "frames": opts.frames }));
        for k in 0..opts.frames {
            let kf = make_keyframe(cfg, &scene, &name, k, &rig, opts.supersample);
            let bytes = keyframe_file_bytes(&kf)?;
            let path = frames_dir.join(format!("{}.safetensors", kf.token));
            std::fs::write(&path, &bytes).map_err(io(&path))?;
            stats.bytes += bytes.len() as u64;
            stats.add(cfg, &kf);
            samples.insert(
                kf.token.clone(),
                json!({
                    "scene": kf.scene,
                    "frame": kf.frame,
                    "timestamp_us": kf.timestamp_us,
                    "ego_pose": pose_record(&kf.ego),
                    "file": format!("frames/{}.safetensors", kf.token),
                }),
            );
            let recs: Vec<Value> = kf.boxes.iter().map(|b| gt_record(&kf.token, &kf.ego, b)).collect();
            results.insert(kf.token.clone(), Value::Array(recs));
            tokens.push(kf.token);
            progress(tokens.len(), total);
        }
    }
    // The configuration's f32 range, to the micrometre (12.8, not 12.800000190734863).
    let range = (f64::from(cfg.range_m()) * 1e6).round() / 1e6;
    let gt = json!({
        "meta": {
            "version": 1,
            "config": cfg.name,
            "split": opts.split.name(),
            "bev_range_m": range,
            "generator": "crn-world",
        },
        "samples": samples,
        "results": results,
    });
    let gt_path = out.join("gt.json");
    let text = serde_json::to_string(&gt).map_err(|e| DatasetError::Format(e.to_string()))?;
    std::fs::write(&gt_path, text).map_err(io(&gt_path))?;
    stats.bytes += std::fs::metadata(&gt_path).map(|m| m.len()).unwrap_or(0);
    let grid = SegGrid::for_range(range);
    let info = json!({
        "config": cfg.name,
        "split": opts.split.name(),
        "seed": opts.seed,
        "scenes": scenes,
        "frames_per_scene": opts.frames,
        "keyframe_dt_s": crate::sensors::KEYFRAME_DT_S,
        "camera_pixels": { "rows": stored_rows(cfg), "cols": cfg.image_w, "scale": cfg.ida_scale(), "crop_top": cfg.ida_crop_top() },
        "supersample": opts.supersample,
        "seg_grid": { "cells": grid.cells, "cell_m": grid.cell_m, "extent_m": grid.extent_m },
        "stats": stats.to_json(),
    });
    let info_path = out.join("dataset.json");
    let text = serde_json::to_string_pretty(&info).map_err(|e| DatasetError::Format(e.to_string()))?;
    std::fs::write(&info_path, text).map_err(io(&info_path))?;
    Ok(Summary { stats, tokens })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crn_core::config::TINY;
    use crn_harness::tensor::{read_safetensors_bytes, read_safetensors_metadata};

    fn opts(split: Split, seed: u64, scenes: usize, frames: usize) -> DatasetOptions {
        DatasetOptions { cfg: TINY, split, scenes, frames, seed, supersample: 1 }
    }

    #[test]
    fn splits_use_disjoint_seed_ranges() {
        let a = opts(Split::Train, SPLIT_SPAN - 3, 3, 1);
        assert!(a.validate().is_ok());
        assert_eq!(a.scene_seed(2), SPLIT_SPAN - 1);
        assert!(opts(Split::Train, SPLIT_SPAN - 3, 4, 1).validate().is_err());
        assert_eq!(opts(Split::Val, 0, 1, 1).scene_seed(0), SPLIT_SPAN);
        assert_eq!(opts(Split::Test, 5, 1, 1).scene_seed(0), 2 * SPLIT_SPAN + 5);
        assert!(opts(Split::Val, u64::MAX, 2, 1).validate().is_err());
        assert!(opts(Split::Val, 0, 0, 1).validate().is_err());
        assert!(opts(Split::Val, 0, 1, 0).validate().is_err());
        assert_eq!(Split::from_name("val"), Some(Split::Val));
        assert_eq!(Split::from_name("nope"), None);
    }

    #[test]
    fn a_keyframe_file_holds_the_documented_tensors() {
        let o = opts(Split::Val, 17, 1, 2);
        let rig = rig(&TINY).unwrap();
        let scene = WorldScene::generate(o.scene_seed(0), &o.world_params());
        let kf = make_keyframe(&TINY, &scene, "val-x", 1, &rig, 1);
        let bytes = write_typed_safetensors_bytes(&kf.tensors, None).unwrap();
        let m = read_safetensors_bytes(&bytes).unwrap();
        let n = TINY.cameras;
        let hs = stored_rows(&TINY);
        assert_eq!(hs, 99);
        assert_eq!(m["camera.pixels"].shape, vec![n, hs, 176, 3]);
        assert_eq!(m["gt.depth"].shape, vec![n, hs, 176]);
        assert_eq!(m["gt.seg"].shape, vec![2, 50, 50]);
        assert_eq!(m["radar.points"].shape[1], 7);
        assert_eq!(m["gt.radar_owner"].shape[0], m["radar.points"].shape[0]);
        let nb = m["gt.labels"].shape[0];
        assert_eq!(m["gt.boxes"].shape, vec![nb, 9]);
        assert!(nb > 0);
        // The keyframe ego pose is the mean of the camera poses: its inverse applied to a
        // box's global centre gives the ego-frame centre stored in the file.
        let b = &kf.boxes[0];
        let back = kf.ego.inverse_apply([b.center_global[0], b.center_global[1]]);
        assert!((back[0] - f64::from(m["gt.boxes"].data[0])).abs() < 1e-3);
        // The engine reads the calibration and radar of the file unchanged.
        let calib = crn_harness::inputs::calib_from_inputs(&TINY, &m).unwrap();
        assert_eq!(calib, rig);
        let pts = crn_harness::inputs::radar_from_inputs(&m).unwrap();
        assert_eq!(pts.len(), kf.radar_points);
        // camera.image is the crop of the stored pixels, normalised.
        let px: Vec<u8> = m["camera.pixels"].data.iter().map(|&v| v as u8).collect();
        let img = camera_image(&TINY, &px).unwrap();
        assert_eq!(img.len(), n * 3 * 64 * 176);
        let crop = TINY.ida_crop_top() as usize;
        // Channel 0 is blue (B, G, R order): pixel (row 0, col 0) of camera 0.
        let blue = px[crop * 176 * 3 + 2];
        let expect = (f32::from(blue) - 123.675) * (1.0f64 / 58.395) as f32;
        assert_eq!(img[0], expect);
        assert!(camera_image(&TINY, &px[1..]).is_err());
    }

    #[test]
    fn writes_a_small_dataset() {
        let dir = std::env::temp_dir().join(format!("crn-world-ds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let o = opts(Split::Val, 3, 2, 2);
        let mut calls = 0;
        let s = write_dataset(&o, &dir, &mut |done, total| {
            calls += 1;
            assert!(done <= total && total == 4);
        })
        .unwrap();
        assert_eq!(calls, 4);
        assert_eq!(s.tokens.len(), 4);
        assert_eq!(s.tokens[0], "val-1000000003-000");
        let gt: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("gt.json")).unwrap()).unwrap();
        assert_eq!(gt["results"].as_object().unwrap().len(), 4);
        assert_eq!(gt["samples"].as_object().unwrap().len(), 4);
        let bytes = std::fs::read(dir.join("frames").join("val-1000000004-001.safetensors")).unwrap();
        let meta = read_safetensors_metadata(&bytes).unwrap();
        assert_eq!(meta["scene"], "val-1000000004");
        assert_eq!(meta["frame"], "1");
        let info: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("dataset.json")).unwrap()).unwrap();
        assert_eq!(info["stats"]["keyframes"], 4);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
