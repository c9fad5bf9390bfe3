//! Radar points → perspective-view points of one camera (CRN-SPEC §2, §13;
//! `docs/front-half-rules.md` "Radar points → perspective view").

use super::{bump, RadarDiag};
use crate::config::ModelConfig;
use crate::geometry::{mul4v, CameraProjection};
use crate::input::{radar_field as f, RadarPoint};

/// Features of one perspective-view point: `(u', depth, 1.0, rcs_n, spd_n)`.
pub const PV_FEATURES: usize = 5;

/// Why a point is dropped before any camera sees it.
enum FrameDrop {
    NonFinite,
    Sweep,
}

/// Why a point is dropped for one camera.
enum CameraDrop {
    Behind,
    Beyond,
    OutsideImage,
}

/// The sweep index of a point, or the frame-level reason to drop it (rules 1, 2, in order).
fn frame_sweep(cfg: &ModelConfig, p: &RadarPoint) -> Result<usize, FrameDrop> {
    // A finite velocity whose square overflows f32 gives an infinite speed feature: it is as
    // unusable as a non-finite field and is dropped with them.
    let (rcs_n, spd_n) = features(cfg, p);
    if !p.iter().all(|v| v.is_finite()) || !rcs_n.is_finite() || !spd_n.is_finite() {
        return Err(FrameDrop::NonFinite);
    }
    let s = p[f::SWEEP];
    if s >= 0.0 && libm::truncf(s) == s && s < cfg.radar_sweeps as f32 {
        // Integral and in [0, radar_sweeps): the cast is exact.
        Ok(s as usize)
    } else {
        Err(FrameDrop::Sweep)
    }
}

/// The normalised RCS and speed features of a point, f32:
/// `rcs_n = (rcs − mean) / std`, `spd_n = (sqrt(vx² + vy²) − mean) / std`.
fn features(cfg: &ModelConfig, p: &RadarPoint) -> (f32, f32) {
    let rcs_n = (p[f::RCS] - cfg.rcs_mean) / cfg.rcs_std;
    let (vx, vy) = (p[f::VX], p[f::VY]);
    let speed = libm::sqrtf(vx * vx + vy * vy);
    (rcs_n, (speed - cfg.speed_mean) / cfg.speed_std)
}

/// `trunc(x)` (toward zero) lies in `[0, n)`. Values in (−1, 0) truncate to 0 and pass, as the
/// reference's int16 cast does; values beyond the int16 range count as outside (no wrap-around).
fn truncates_into(x: f32, n: usize) -> bool {
    let t = libm::truncf(x);
    t >= 0.0 && t < n as f32
}

/// Rules 3 and 4 for one camera, in order: returns `(u', depth)` in f32 or the first failing
/// test.
fn camera_point(
    cfg: &ModelConfig,
    proj: &CameraProjection,
    p: &RadarPoint,
) -> Result<(f32, f32), CameraDrop> {
    // Offline projection, f64 from the f32 inputs widened.
    let ego = [p[f::X] as f64, p[f::Y] as f64, p[f::Z] as f64, 1.0];
    let cam = mul4v(&proj.ego_to_cam, ego);
    let depth = cam[2];
    // A NaN (impossible for finite inputs) counts as behind.
    if depth.is_nan() || depth <= 0.1 {
        return Err(CameraDrop::Behind);
    }
    if depth >= 100.0 {
        return Err(CameraDrop::Beyond);
    }
    let k = &proj.intrinsics;
    let u = (k[0][0] * cam[0] + k[0][1] * cam[1] + k[0][2] * cam[2]) / depth;
    let v = (k[1][0] * cam[0] + k[1][1] * cam[1] + k[1][2] * cam[2]) / depth;
    let (raw_w, raw_h) = (cfg.raw_image_w as f64, cfg.raw_image_h as f64);
    if !(1.0 < u && u < raw_w - 1.0 && 1.0 < v && v < raw_h - 1.0) {
        return Err(CameraDrop::OutsideImage);
    }
    // The offline file stores f32.
    let (u, v, depth) = (u as f32, v as f32, depth as f32);
    // Online transform, f32, each product and sum rounded, left to right (Rust never fuses).
    if depth >= cfg.depth_max_m() {
        return Err(CameraDrop::Beyond);
    }
    let ida = &proj.ida;
    let u_in = (u * ida[0][0] + v * ida[0][1]) + ida[0][3];
    let v_in = (u * ida[1][0] + v * ida[1][1]) + ida[1][3];
    if !(truncates_into(u_in, cfg.image_w) && truncates_into(v_in, cfg.image_h)) {
        return Err(CameraDrop::OutsideImage);
    }
    Ok((u_in, depth))
}

/// Projects the frame's radar points into one camera and writes its perspective-view points
/// `(u', depth, 1.0, rcs_n, spd_n)` to `pv` (row-major, [`PV_FEATURES`] per point), grouped by
/// sweep index (sweep 0 in input order, then 1, …) without sorting: one pass over the points
/// per sweep value. Keeps at most `min(radar_points_per_camera, pv.len() / 5)` points (the rest
/// count as `truncated`); a camera without any kept point gets the dummy point
/// `(0.1, depth_max − 1, 0.1, 0, 0)`. Returns the number of points written (dummy included);
/// `kept` counts the real ones.
pub fn project(
    cfg: &ModelConfig,
    proj: &CameraProjection,
    points: &[RadarPoint],
    first_camera: bool,
    pv: &mut [f32],
    diag: &mut RadarDiag,
) -> usize {
    let capacity = cfg.radar_points_per_camera.min(pv.len() / PV_FEATURES);
    let mut rows = pv.chunks_exact_mut(PV_FEATURES).take(capacity);
    let mut n = 0usize;
    for sweep in 0..cfg.radar_sweeps {
        for p in points {
            match frame_sweep(cfg, p) {
                Ok(s) if s == sweep => {}
                Ok(_) => continue,
                Err(drop) => {
                    // Each point meets this test once per pass; count it in the first pass only.
                    if sweep == 0 && first_camera {
                        match drop {
                            FrameDrop::NonFinite => bump(&mut diag.nonfinite),
                            FrameDrop::Sweep => bump(&mut diag.sweep),
                        }
                    }
                    continue;
                }
            }
            let (u_in, depth) = match camera_point(cfg, proj, p) {
                Ok(kept) => kept,
                Err(CameraDrop::Behind) => {
                    bump(&mut diag.behind);
                    continue;
                }
                Err(CameraDrop::Beyond) => {
                    bump(&mut diag.beyond);
                    continue;
                }
                Err(CameraDrop::OutsideImage) => {
                    bump(&mut diag.outside_image);
                    continue;
                }
            };
            let Some(row) = rows.next() else {
                bump(&mut diag.truncated);
                continue;
            };
            let (rcs_n, spd_n) = features(cfg, p);
            row.copy_from_slice(&[u_in, depth, 1.0, rcs_n, spd_n]);
            bump(&mut diag.kept);
            n += 1;
        }
    }
    if n == 0 {
        if let Some(row) = pv.get_mut(..PV_FEATURES) {
            row.copy_from_slice(&[0.1, cfg.radar_dummy_depth_m(), 0.1, 0.0, 0.0]);
            bump(&mut diag.dummy);
            n = 1;
        }
    }
    n
}
