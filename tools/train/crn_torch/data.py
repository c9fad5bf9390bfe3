"""Training samples from a `crn dataset` directory (CRN-TRAIN §2–§4, scaled to the configuration).

`CRNDataset(cfg, root, augment=...)[i]` gives one sample: the key frame i and its past keyframes
of the same scene, `max(i − stride·k, scene start)` for k = 0..S−1 (the first frame is repeated at
a scene start, as the engine does), each with

* `image`     (N, 3, image_h, image_w) f32, cropped/normalised as `images.normalise_pixels`
              (with ida augmentation: resampled from the stored eval-scale image),
* `pillars`   `radar.Pillars` of the frame (the augmented ida; optional sweep subset / drop),
* `geom`      `geometry.Geometry` (camera → key ego, then bda),

and for the key frame `depth` (N, H, W) f32 = min non-zero depth per feature-stride patch (0 = no
label), `boxes` (M, 9) / `labels` (M,) after the §4 filter (num_lidar + num_radar > 0) and bda.

Augmentation (flags, all off by default = the eval pipeline exactly):
* `ida`: r = ida_scale · U(0.386/0.44, 0.55/0.44) (the reference's 0.386–0.55 around its 0.44),
  new size (int(raw_w·r), int(raw_h·r)), crop bottom-aligned `crop_h = newH − image_h`,
  `crop_w = int(U(0, max(0, newW − image_w)))`, flip p 0.5 (image i → w−1−i, matrix u → w − u),
  one draw per camera, reused for all frames of the sample.
* `bda`: θ ~ U(±22.5°), s ~ U(0.9, 1.1), flip x / y p 0.5; M = F·S·R left-multiplies the
  camera → key-ego transform of every frame (the frustum geometry) and transforms the boxes;
  radar points stay in perspective (not transformed).
* `camera_poses`: use `ego.pose_cam` as the engine's `--camera-poses on` does (radar through
  each camera's capture pose, past frames per camera); off: one pose per keyframe.
* `rda`: per frame keep `radar_sweeps − 1` of the sweeps (random subset) and drop each point with
  p 0.1 (the reference draws per camera; here per frame, on the ego-frame points).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .config import Config
from .geometry import capture_poses, frame_to_capture, geometry, sensor_to_key_ego
from .images import MEAN, STD_INV
from .pipeline import load_frame
from .radar import radar_pillars

REF_EVAL_R = 0.44
REF_RESIZE_LIM = (0.386, 0.55)


def bda_matrix(theta: float, s: float, fx: bool, fy: bool) -> np.ndarray:
    c, si = math.cos(theta), math.sin(theta)
    R = np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]], np.float64)
    M = s * R
    if fx:
        M = np.diag([-1.0, 1, 1]) @ M
    if fy:
        M = np.diag([1.0, -1, 1]) @ M
    out = np.eye(4)
    out[:3, :3] = M
    return out


def bda_boxes(boxes: np.ndarray, theta, s, fx, fy) -> np.ndarray:
    """(M, 9) x y z l w h yaw vx vy → the same after bda (CRN-TRAIN §3.2)."""
    b = boxes.astype(np.float64).copy()
    M = bda_matrix(theta, s, fx, fy)[:3, :3]
    b[:, :3] = b[:, :3] @ M.T
    b[:, 3:6] *= s
    b[:, 6] = b[:, 6] + theta
    if fx:
        b[:, 6] = math.pi - b[:, 6]
    if fy:
        b[:, 6] = -b[:, 6]
    b[:, 7:9] = b[:, 7:9] @ M[:2, :2].T
    return b


class CRNDataset:
    """One dataset directory, or a list of them (keyframes concatenated, scenes kept apart)."""
    def __init__(self, cfg: Config, root, ida: bool = False, bda: bool = False, rda: bool = False,
                 seed: int = 0, cache: bool = True, camera_poses: bool = False):
        self.cfg = cfg
        roots = [Path(r) for r in ([root] if isinstance(root, (str, Path)) else root)]
        self.root = roots[0]
        self.files, self.scene_of, self.first_of = [], [], []
        scales = set()
        for rt in roots:
            meta = json.loads((rt / "dataset.json").read_text())
            scales.add(float(meta["camera_pixels"]["scale"]))
            for sc in meta["scenes"]:
                start = len(self.files)
                for f in range(sc["frames"]):
                    self.files.append(rt / "frames" / f"{sc['name']}-{f:03d}.safetensors")
                    self.scene_of.append((str(rt), sc["name"]))
                    self.first_of.append(start)
        if len(scales) != 1:
            raise ValueError(f"datasets stored at different camera scales: {sorted(scales)}")
        self.stored_scale = scales.pop()
        self.ida, self.bda, self.rda = ida, bda, rda
        self.camera_poses = camera_poses
        self.rng = np.random.default_rng(seed)
        self.cache = {} if cache else None

    def __len__(self):
        return len(self.files)

    def _load(self, i):
        if self.cache is not None and i in self.cache:
            return self.cache[i]
        d = load_frame(self.files[i])
        d = {k: d[k] for k in ("calib.intrinsics", "calib.cam_to_ego", "calib.ida", "radar.points",
                               "camera.pixels", "ego.pose", "ego.pose_cam", "gt.depth", "gt.boxes", "gt.labels",
                               "gt.num_lidar_pts", "gt.num_radar_pts")}
        if self.cache is not None:
            self.cache[i] = d
        return d

    def frame_indices(self, i):
        S, stride = self.cfg.temporal["frames"], self.cfg.temporal["keyframe_stride"]
        return [max(i - stride * k, self.first_of[i]) for k in range(S)]

    # --- augmentation draws -----------------------------------------------------------------
    def draw_ida(self):
        """Per camera: (r, crop_w, crop_h, flip) relative to the raw image."""
        cfg = self.cfg
        r0 = float(np.float32(cfg.ida_scale))
        out = []
        for _ in range(cfg.cameras):
            if self.ida:
                r = r0 * self.rng.uniform(REF_RESIZE_LIM[0] / REF_EVAL_R, REF_RESIZE_LIM[1] / REF_EVAL_R)
                nw, nh = int(cfg.raw_image_w * r), int(cfg.raw_image_h * r)
                crop_h = nh - cfg.image_h
                crop_w = int(self.rng.uniform(0, max(0, nw - cfg.image_w)))
                flip = bool(self.rng.choice([0, 1]))
            else:
                r, crop_w, crop_h, flip = None, 0, None, False
            out.append((r, crop_w, crop_h, flip))
        return out

    def ida_matrices(self, base_ida, draws):
        mats = np.array(base_ida, np.float32).copy()
        for n, (r, cw, ch, flip) in enumerate(draws):
            if r is None:
                continue
            m = np.eye(4)
            R = r * np.eye(2)
            t = -np.array([cw, ch], np.float64)
            if flip:
                A = np.diag([-1.0, 1.0])
                R = A @ R
                t = A @ t + np.array([self.cfg.image_w, 0.0])
            m[:2, :2], m[:2, 3] = R, t
            mats[n] = m.astype(np.float32)
        return mats

    def image(self, pixels, draws):
        """camera.pixels (N, rows, W, 3) u8 → (N, 3, image_h, image_w) f32 normalised (B, G, R)."""
        cfg = self.cfg
        crop = int(cfg.ida_crop_top)
        h, w = cfg.image_h, cfg.image_w
        out = np.empty((cfg.cameras, 3, h, w), np.float32)
        for n, (r, cw, ch, flip) in enumerate(draws):
            px = pixels[n]
            if r is None:
                im = px[crop:crop + h].astype(np.float32)
            else:
                k = r / self.stored_scale          # stored pixel s → new pixel k·s
                nh, nw = int(cfg.raw_image_h * r), int(cfg.raw_image_w * r)
                t = torch.from_numpy(px.astype(np.float32)).permute(2, 0, 1)[None]
                t = F.interpolate(t, size=(nh, nw), mode="bilinear", align_corners=False,
                                  antialias=k < 1)
                t = t[0].permute(1, 2, 0).clamp(0, 255).round().numpy()
                im = np.zeros((h, w, 3), np.float32)   # black fill where the crop runs out
                src = t[ch:ch + h, cw:cw + w]
                im[:src.shape[0], :src.shape[1]] = src
                if flip:
                    im = im[:, ::-1]
            bgr = im[..., ::-1]
            out[n] = ((bgr - MEAN) * STD_INV).transpose(2, 0, 1)
        return out

    def depth_labels(self, gt_depth, draws):
        """gt.depth (N, rows, W) at the stored scale → (N, H, W) min non-zero per stride patch."""
        cfg = self.cfg
        crop = int(cfg.ida_crop_top)
        h, w = cfg.image_h, cfg.image_w
        dense = np.zeros((cfg.cameras, h, w), np.float32)
        dmax = float(np.float32(cfg.depth_max_m))
        for n, (r, cw, ch, flip) in enumerate(draws):
            d = gt_depth[n].astype(np.float32)
            if r is None:
                dense[n] = d[crop:crop + h]
                dense[n][dense[n] >= dmax] = 0
                continue
            vs, us = np.nonzero((d > 0) & (d < dmax))
            z = d[vs, us]
            k = r / self.stored_scale
            u = us * k - cw
            v = vs * k - ch
            if flip:
                u = w - u
            u, v = np.trunc(u).astype(np.int64), np.trunc(v).astype(np.int64)
            ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            dense[n, v[ok], u[ok]] = z[ok]
        s = cfg.feature_stride
        p = dense.reshape(cfg.cameras, h // s, s, w // s, s).transpose(0, 1, 3, 2, 4).reshape(
            cfg.cameras, h // s, w // s, s * s)
        p = np.where(p > 0, p, 1e5).min(-1)
        return np.where(p >= 1e5, 0.0, p).astype(np.float32)

    def radar_points(self, pts):
        if not self.rda:
            return pts
        S = self.cfg.radar_sweeps
        keep = self.rng.choice(S, S - 1, replace=False)
        m = np.isin(pts[:, 6], keep.astype(np.float32))
        m &= self.rng.uniform(size=len(pts)) > 0.1
        return pts[m]

    # --- one sample -------------------------------------------------------------------------
    def __getitem__(self, i):
        cfg = self.cfg
        idx = self.frame_indices(i)
        key = self._load(i)
        draws = self.draw_ida()
        if self.bda:
            theta = self.rng.uniform(-math.pi / 8, math.pi / 8)
            s = self.rng.uniform(0.9, 1.1)
            fx, fy = bool(self.rng.uniform() < 0.5), bool(self.rng.uniform() < 0.5)
        else:
            theta, s, fx, fy = 0.0, 1.0, False, False
        bda = bda_matrix(theta, s, fx, fy)
        K, c2e = key["calib.intrinsics"], key["calib.cam_to_ego"]
        ida = self.ida_matrices(key["calib.ida"], draws)
        key_cams = capture_poses(key, cfg.cameras, self.camera_poses)
        frames, cached = [], {}
        for j in idx:
            if j in cached:
                frames.append(cached[j])
                continue
            fr = self._load(j)
            if j == i:
                s2k = torch.as_tensor(c2e.astype(np.float64))
            else:
                s2k = sensor_to_key_ego(c2e, key_cams, capture_poses(fr, cfg.cameras, self.camera_poses))
            s2k = torch.as_tensor(bda) @ s2k
            g = geometry(cfg, K, c2e, ida, sensor_to_key=s2k)
            f2c = frame_to_capture(fr, cfg.cameras) if self.camera_poses else None
            pil = radar_pillars(cfg, self.radar_points(fr["radar.points"]), K, c2e, ida, f2c)
            img = torch.from_numpy(self.image(fr["camera.pixels"], draws))
            cached[j] = {"image": img, "pillars": pil, "geom": g}
            frames.append(cached[j])
        keep = (key["gt.num_lidar_pts"] + key["gt.num_radar_pts"]) > 0
        boxes = bda_boxes(key["gt.boxes"][keep], theta, s, fx, fy)
        labels = key["gt.labels"][keep].astype(np.int64)
        return {"frames": frames, "same": [idx.index(j) for j in idx],
                "depth": torch.from_numpy(self.depth_labels(key["gt.depth"], draws)),
                "boxes": boxes, "labels": labels, "index": i}
