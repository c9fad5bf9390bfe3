"""Radar points → perspective view → pillars (CRN-SPEC §2, §13; docs/front-half-rules.md).

The engine's radar input is ego-frame points `[x, y, z, rcs, vx, vy, sweep]` (P, 7). Per camera:
offline projection in f64 (`p_cam = inverse(cam_to_ego)·p`, `(u, v) = (K·p_cam)/depth`), the
offline filters (0.1 < depth < 100, 1 < u < raw_w − 1, 1 < v < raw_h − 1), rounding to f32,
the online f32 transform (depth < depth_max; `u' = (u·ida00 + v·ida01) + ida03`, likewise v';
int16 truncation toward zero inside the network image), stable sweep grouping, the
per-camera point cap, features `(u', depth, 1, rcs_n, spd_n)` in f32, the dummy point of an
empty camera, hard first-come voxelization (f32 floors, pillar cap, points-per-pillar cap) and
the legacy PointPillars slot features `[du, dd, dz, rcs_n, spd_n, du, dd, dz]` in f32.

Everything here is data preparation without gradients (numpy); `Pillars` holds what the
differentiable PFN (`model.PillarFeatureNet`) needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import Config

F32 = np.float32


@dataclass
class Pillars:
    """Pillars of all cameras of one frame.

    features: (P, S, 8) f32 slot features, empty slots zero (S = max_points_per_pillar).
    camera, iy, ix: (P,) int64 — canvas position of each pillar (camera n, row iy = depth, col ix = u).
    points: per camera, the kept points (u', depth, f2, rcs_n, spd_n) in voxelization order.
    counts: drop accounting (same names as the engine's).
    """

    features: np.ndarray
    camera: np.ndarray
    iy: np.ndarray
    ix: np.ndarray
    points: list[np.ndarray] = field(default_factory=list)
    counts: dict[str, list[int] | int] = field(default_factory=dict)


def _inv4_f64(m: np.ndarray) -> np.ndarray:
    return np.linalg.inv(m.astype(np.float64))


def project_points(cfg: Config, points: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray,
                   ida: np.ndarray, frame_to_capture: np.ndarray | None = None) -> tuple[list[np.ndarray], dict]:
    """Per camera, the kept points `(u', depth, 1, rcs_n, spd_n)` (f32), sweep grouped, capped,
    with the dummy point for an empty camera. Returns (list of (k, 5) f32 arrays, counts).
    `frame_to_capture` (N, 4, 4): per-camera capture poses, camera n sees the points through
    `cam_to_ego⁻¹ · frame_to_capture[n]` (geometry.frame_to_capture)."""
    pts = np.asarray(points, dtype=F32).reshape(-1, 7)
    n_cam = cfg.cameras
    counts: dict = {k: [0] * n_cam for k in
                    ("behind", "beyond", "outside_image", "truncated", "dummy", "kept")}
    rcs_mean, rcs_std = cfg.f32("rcs_mean"), cfg.f32("rcs_std")
    spd_mean, spd_std = cfg.f32("speed_mean"), cfg.f32("speed_std")
    with np.errstate(over="ignore", invalid="ignore"):
        rcs_n = (pts[:, 3] - rcs_mean) / rcs_std
        speed = np.sqrt(pts[:, 4] * pts[:, 4] + pts[:, 5] * pts[:, 5])
        spd_n = (speed - spd_mean) / spd_std
    finite = np.isfinite(pts).all(axis=1) & np.isfinite(rcs_n) & np.isfinite(spd_n)
    counts["nonfinite"] = int((~finite).sum())
    s = pts[:, 6]
    with np.errstate(invalid="ignore"):
        sweep_ok = (s >= 0) & (s < F32(cfg.radar_sweeps)) & (np.floor(s) == s)
    counts["sweep"] = int((finite & ~sweep_ok).sum())
    keep = finite & sweep_ok
    pts, rcs_n, spd_n = pts[keep], rcs_n[keep], spd_n[keep]
    sweep = pts[:, 6].astype(np.int64)

    raw_w, raw_h = float(cfg.raw_image_w), float(cfg.raw_image_h)
    img_w, img_h = F32(cfg.image_w), F32(cfg.image_h)
    depth_max = cfg.f32("depth_max_m")
    out = []
    for n in range(n_cam):
        e2c = _inv4_f64(cam_to_ego[n])
        if frame_to_capture is not None:
            m = np.asarray(frame_to_capture[n], np.float64)
            e2c = np.array([[((e2c[r, 0] * m[0, q] + e2c[r, 1] * m[1, q]) + e2c[r, 2] * m[2, q]) + e2c[r, 3] * m[3, q]
                             for q in range(4)] for r in range(4)])
        k = intrinsics[n].astype(np.float64)
        x = pts[:, 0].astype(np.float64)
        y = pts[:, 1].astype(np.float64)
        z = pts[:, 2].astype(np.float64)
        # m·(x, y, z, 1), summed left to right as the engine's apply4.
        pc = [((e2c[r, 0] * x + e2c[r, 1] * y) + e2c[r, 2] * z) + e2c[r, 3] for r in range(3)]
        depth = pc[2]
        behind = depth <= 0.1
        beyond = (~behind) & (depth >= 100.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = ((k[0, 0] * pc[0] + k[0, 1] * pc[1]) + k[0, 2] * pc[2]) / depth
            v = ((k[1, 0] * pc[0] + k[1, 1] * pc[1]) + k[1, 2] * pc[2]) / depth
        alive = ~behind & ~beyond
        inside = (1.0 < u) & (u < raw_w - 1.0) & (1.0 < v) & (v < raw_h - 1.0)
        outside = alive & ~inside
        alive &= inside
        uf, vf, df = u.astype(F32), v.astype(F32), depth.astype(F32)
        beyond2 = alive & (df >= depth_max)
        alive &= ~beyond2
        a = ida[n].astype(F32)
        with np.errstate(invalid="ignore", over="ignore"):
            u_img = (uf * a[0, 0] + vf * a[0, 1]) + a[0, 3]
            v_img = (uf * a[1, 0] + vf * a[1, 1]) + a[1, 3]
            ut, vt = np.trunc(u_img), np.trunc(v_img)
        in_img = (ut >= 0) & (ut < img_w) & (vt >= 0) & (vt < img_h)
        outside2 = alive & ~in_img
        alive &= in_img
        counts["behind"][n] = int(behind.sum())
        counts["beyond"][n] = int(beyond.sum() + beyond2.sum())
        counts["outside_image"][n] = int(outside.sum() + outside2.sum())
        idx = np.nonzero(alive)[0]
        idx = idx[np.argsort(sweep[idx], kind="stable")]
        cap = cfg.radar_points_per_camera
        if len(idx) > cap:
            counts["truncated"][n] = int(len(idx) - cap)
            idx = idx[:cap]
        counts["kept"][n] = int(len(idx))
        cam = np.stack([u_img[idx], df[idx], np.ones(len(idx), F32), rcs_n[idx], spd_n[idx]],
                       axis=1).astype(F32) if len(idx) else np.zeros((0, 5), F32)
        if len(cam) == 0:
            counts["dummy"][n] = 1
            cam = np.array([[0.1, cfg.dummy_depth, 0.1, 0.0, 0.0]], dtype=F32)
        out.append(cam)
    return out, counts


def voxelize(cfg: Config, pv: list[np.ndarray], counts: dict | None = None) -> Pillars:
    """Hard first-come voxelization of every camera's points and the PFN slot features."""
    pw = F32(cfg.pillar_width_px)
    pd = cfg.f32("pillar_depth_m")
    dmin = cfg.f32("depth_min_m")
    rows, cols = cfg.radar_rows, cfg.radar_cols
    S = cfg.max_points_per_pillar
    feats, cam_idx, iys, ixs = [], [], [], []
    counts = dict(counts or {})
    for key in ("voxel_range", "pillar_full", "pillar_overflow", "pillars"):
        counts[key] = [0] * len(pv)
    for n, p in enumerate(pv):
        ix = np.floor(p[:, 0] / pw)
        iy = np.floor((p[:, 1] - dmin) / pd)
        iz = np.floor(p[:, 2] / F32(2.0))
        pillars: dict[tuple[int, int, int], int] = {}
        slots: list[list[np.ndarray]] = []
        pos: list[tuple[int, int, int]] = []
        for i in range(len(p)):
            if not (0 <= ix[i] < cols and 0 <= iy[i] < rows and 0 <= iz[i] < 1):
                counts["voxel_range"][n] += 1
                continue
            key = (int(iz[i]), int(iy[i]), int(ix[i]))
            j = pillars.get(key)
            if j is not None:
                if len(slots[j]) >= S:
                    counts["pillar_full"][n] += 1
                else:
                    slots[j].append(p[i])
            elif len(slots) >= cfg.max_pillars:
                counts["pillar_overflow"][n] += 1
            else:
                pillars[key] = len(slots)
                slots.append([p[i]])
                pos.append(key)
        counts["pillars"][n] = len(slots)
        for (kz, ky, kx), pts in zip(pos, slots):
            u_c = F32(kx) * pw + pw / F32(2.0)
            d_c = F32(ky) * pd + (dmin + pd / F32(2.0))
            z_c = F32(kz) * F32(2.0) + F32(1.0)
            f = np.zeros((S, 8), F32)
            for s, q in enumerate(pts):
                du, dd, dz = q[0] - u_c, q[1] - d_c, q[2] - z_c
                f[s] = [du, dd, dz, q[3], q[4], du, dd, dz]
            feats.append(f)
            cam_idx.append(n)
            iys.append(ky)
            ixs.append(kx)
    features = np.stack(feats) if feats else np.zeros((0, S, 8), F32)
    return Pillars(features=features, camera=np.array(cam_idx, np.int64), iy=np.array(iys, np.int64),
                   ix=np.array(ixs, np.int64), points=pv, counts=counts)


def radar_pillars(cfg: Config, points: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray,
                  ida: np.ndarray, frame_to_capture: np.ndarray | None = None) -> Pillars:
    """Projection + voxelization of one frame's radar points (optionally through per-camera
    capture poses, see `project_points`)."""
    pv, counts = project_points(cfg, points, intrinsics, cam_to_ego, ida, frame_to_capture)
    return voxelize(cfg, pv, counts)
