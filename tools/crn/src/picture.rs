//! `crn run --bev-png` on frames with ground truth (`gt.boxes`, `gt.labels`, `camera.pixels`:
//! the world scene, a `crn dataset` directory): the picture of `crn_world::preview::frame_picture`
//! — the camera images over two BEV panels, ground truth | detections.

use std::path::Path;

use crn_core::config::ModelConfig;
use crn_harness::bev_png::HeatmapView;
use crn_harness::nuscenes::DetectionBox;
use crn_harness::tensor::TensorMap;
use crn_world::preview::{frame_picture, FrameView};

use crate::Res;

/// The ground-truth boxes of a frame (ego frame, `gt.boxes` rows x, y, z (centre), l, w, h,
/// yaw, vx, vy with `gt.labels`), or `None` when the frame has none of the three tensors the
/// picture needs (`gt.boxes`, `gt.labels`, `camera.pixels`).
pub(crate) fn ground_truth(map: &TensorMap) -> Res<Option<Vec<DetectionBox>>> {
    let (Some(b), Some(l), Some(_)) = (map.get("gt.boxes"), map.get("gt.labels"), map.get("camera.pixels"))
    else {
        return Ok(None);
    };
    let m = l.data.len();
    if b.shape != [m, 9] {
        return Err(format!("gt.boxes: shape {:?}, expected [{m}, 9] (one row per gt.labels)", b.shape));
    }
    let boxes = b
        .data
        .chunks_exact(9)
        .zip(&l.data)
        .map(|(r, &label)| DetectionBox {
            label: label.clamp(0.0, 255.0) as u8,
            score: 1.0,
            center_m: [r[0], r[1], r[2] - 0.5 * r[5]],
            size_m: [r[3], r[4], r[5]],
            yaw_rad: r[6],
            velocity_mps: [r[7], r[8]],
        })
        .collect();
    Ok(Some(boxes))
}

/// Writes the picture of a frame with ground truth `gt` (`map` holds its `camera.pixels`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn write(
    path: &Path,
    cfg: &ModelConfig,
    map: &TensorMap,
    token: &str,
    gt: &[DetectionBox],
    heatmap: Option<HeatmapView<'_>>,
    radar_xy_m: &[[f32; 2]],
    detections: &[DetectionBox],
    min_score: f32,
) -> Res<()> {
    let px = map.get("camera.pixels").ok_or("camera.pixels is missing")?;
    let [_, rows, cols, 3] = px.shape[..] else {
        return Err(format!("camera.pixels: shape {:?}, expected [N, rows, cols, 3]", px.shape));
    };
    let pixels: Vec<u8> = px.data.iter().map(|&v| v.clamp(0.0, 255.0) as u8).collect();
    let title = format!("{token}  ({}, last frame)", cfg.name);
    let view = FrameView {
        pixels: &pixels,
        rows,
        cols,
        radar_xy_m,
        ground_truth: gt,
        detections,
        heatmap,
        min_score,
        title: &title,
    };
    let img = frame_picture(cfg, &view).map_err(|e| e.to_string())?;
    let bytes = img.to_png().map_err(|e| e.to_string())?;
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}
