"""Frustum geometry and pooling tables (CRN-SPEC §4; docs/front-half-rules.md "Geometry and
lookup tables"), in float64 as the engine builds them by default.

Per camera n: frustum constants `u_w = f32(w·(image_w−1)/(W−1))`, `v_h = f32(h·(image_h−1)/(H−1))`,
`d_k = f32(depth_min + depth_step·k)`; `(u0, v0) = ida⁻¹·(u_w, v_h, d_k, 1)`,
`X = (sensor_to_ego · K₄⁻¹)·(u0·d_k, v0·d_k, d_k, 1)`. `V = z_min < X.z < z_max` (strict),
`A = any_d V`; the BEV cell of column (n, d, w) comes from its h = 0 point,
`ix = trunc((x − bev_min)/cell)` (toward zero), dropped outside the grid;
`recip = f32(1 / max(count, 1))`.

For a past frame of a sequence, `sensor_to_key` = global→ego_key · ego_past→global ·
sensor→ego replaces the calibrated sensor→ego (docs/temporal.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import Config


@dataclass
class Geometry:
    """Tables of one frame. points (N, D, H, W, 3) f64; v_mask (N, D, H, W) bool;
    a_mask (N, H, W) bool; cell (N, D, W) int64 (−1 = dropped); count (Y·X,) int64;
    recip (Y·X,) f32."""

    points: torch.Tensor
    v_mask: torch.Tensor
    a_mask: torch.Tensor
    cell: torch.Tensor
    count: torch.Tensor
    recip: torch.Tensor


def frustum_constants(cfg: Config) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(u_w (W,), v_h (H,), d_k (D,)) f64 holding f32 values."""
    W, H, D = cfg.W, cfg.H, cfg.D
    u = np.array([w * (cfg.image_w - 1.0) / (W - 1.0) if W > 1 else 0.0 for w in range(W)])
    v = np.array([h * (cfg.image_h - 1.0) / (H - 1.0) if H > 1 else 0.0 for h in range(H)])
    d = np.float64(np.float32(cfg.depth_min_m)) + np.float64(np.float32(cfg.depth_step_m)) * np.arange(D)
    f = lambda a: torch.from_numpy(a.astype(np.float32).astype(np.float64))
    return f(u), f(v), f(d)


def _k4(intrinsics: torch.Tensor) -> torch.Tensor:
    n = intrinsics.shape[0]
    k4 = torch.zeros(n, 4, 4, dtype=torch.float64)
    k4[:, :3, :3] = intrinsics.to(torch.float64)
    k4[:, 3, 3] = 1.0
    return k4


def geometry(cfg: Config, intrinsics, cam_to_ego, ida, sensor_to_key=None) -> Geometry:
    """Tables of one frame. All inputs (N, 3, 3) / (N, 4, 4) (f32 values; widened to f64).
    `sensor_to_key` (N, 4, 4) f64 replaces cam_to_ego for a past frame."""
    intrinsics = torch.as_tensor(np.asarray(intrinsics)).to(torch.float64)
    ida = torch.as_tensor(np.asarray(ida)).to(torch.float64)
    s2e = (torch.as_tensor(np.asarray(cam_to_ego)).to(torch.float64) if sensor_to_key is None
           else torch.as_tensor(np.asarray(sensor_to_key)).to(torch.float64))
    N, D, H, W = cfg.cameras, cfg.D, cfg.H, cfg.W
    us, vs, ds = frustum_constants(cfg)
    ida_inv = torch.linalg.inv(ida)                       # (N, 4, 4)
    combine = s2e @ torch.linalg.inv(_k4(intrinsics))     # sensor2ego · K⁻¹, then applied
    d = ds.view(D, 1, 1).expand(D, H, W)
    v = vs.view(1, H, 1).expand(D, H, W)
    u = us.view(1, 1, W).expand(D, H, W)
    hom = torch.stack([u, v, d, torch.ones_like(d)], -1)  # (D, H, W, 4)

    def apply(m, p):  # m (N, 4, 4), p (..., 4) -> (N, ..., 4), summed left to right
        m = m.view(N, 1, 1, 1, 4, 4)
        p = p.unsqueeze(-2)
        return (((m[..., 0] * p[..., 0] + m[..., 1] * p[..., 1]) + m[..., 2] * p[..., 2])
                + m[..., 3] * p[..., 3])

    raw = apply(ida_inv, hom.unsqueeze(0))                # (N, D, H, W, 4)
    dk = d.unsqueeze(0).expand(N, D, H, W)
    p = torch.stack([raw[..., 0] * dk, raw[..., 1] * dk, dk, torch.ones_like(dk)], -1)
    x = apply(combine, p)[..., :3]                        # (N, D, H, W, 3)
    z_min, z_max = float(cfg.z_min_m), float(cfg.z_max_m)
    v_mask = (x[..., 2] > z_min) & (x[..., 2] < z_max)
    a_mask = v_mask.any(dim=1)
    bev_min, cell = float(cfg.bev_min_m), float(cfg.bev_cell_m)
    x0 = x[:, :, 0]                                       # (N, D, W, 3) row h = 0
    ix = torch.trunc((x0[..., 0] - bev_min) / cell)
    iy = torch.trunc((x0[..., 1] - bev_min) / cell)
    inside = (ix >= 0) & (ix < cfg.bev_x) & (iy >= 0) & (iy < cfg.bev_y)
    cellidx = torch.where(inside, iy * cfg.bev_x + ix, torch.full_like(ix, -1)).to(torch.int64)
    valid = cellidx[cellidx >= 0]
    count = torch.bincount(valid, minlength=cfg.bev_cells)
    recip = (1.0 / count.clamp(min=1).to(torch.float64)).to(torch.float32)
    return Geometry(points=x, v_mask=v_mask, a_mask=a_mask, cell=cellidx, count=count, recip=recip)


def sensor_to_key_ego(cam_to_ego, key_pose, past_pose) -> torch.Tensor:
    """Camera → key ego of a past frame: global→ego_key · ego_past→global · sensor→ego (f64).
    The poses are (4, 4) (one per frame) or (N, 4, 4) (per-camera capture poses: camera n of
    the past frame into camera n's key capture frame, as the reference and the engine's
    `FrameInputs::camera_poses` do)."""
    c2e = torch.as_tensor(np.asarray(cam_to_ego)).to(torch.float64)
    key = torch.as_tensor(np.asarray(key_pose)).to(torch.float64)
    past = torch.as_tensor(np.asarray(past_pose)).to(torch.float64)
    past_to_key = torch.linalg.inv(key) @ past
    if past_to_key.dim() == 2:
        past_to_key = past_to_key.unsqueeze(0)
    return past_to_key @ c2e


def capture_poses(frame: dict, cameras: int, use: bool) -> np.ndarray:
    """(N, 4, 4) capture poses of a frame: `ego.pose_cam` when `use` and present, else the
    frame's `ego.pose` (identity without one) for every camera."""
    pose = np.asarray(frame["ego.pose"], np.float64) if "ego.pose" in frame else np.eye(4)
    if use and "ego.pose_cam" in frame:
        return np.asarray(frame["ego.pose_cam"], np.float64).reshape(cameras, 4, 4)
    return np.repeat(pose[None], cameras, axis=0)


def frame_to_capture(frame: dict, cameras: int) -> np.ndarray | None:
    """(N, 4, 4) `capture[n]⁻¹ · ego.pose` for the radar projection when the frame has
    `ego.pose_cam` and `ego.pose`, else None (one pose for every camera)."""
    if "ego.pose_cam" not in frame or "ego.pose" not in frame:
        return None
    cams = np.asarray(frame["ego.pose_cam"], np.float64).reshape(cameras, 4, 4)
    pose = np.asarray(frame["ego.pose"], np.float64)
    return np.stack([np.linalg.inv(c) @ pose for c in cams])
