"""One frame or a sequence of frames end to end, with the engine's tensor names.

Inputs per frame (a dict, as `crn run --inputs` files hold them): `calib.intrinsics` (N,3,3),
`calib.cam_to_ego` (N,4,4), `calib.ida` (N,4,4), `radar.points` (P,7), `camera.image`
(N,3,h,w) or `camera.neck`, optionally `ego.pose` (4,4; a frame without it starts a new
sequence with the identity pose, as the engine does), optionally `_scene` (a dataset file's
`scene` metadata, see `load_frame`: a new scene starts a new sequence, as `crn run` does). The
calibration of the first frame is used for the whole run (the engine's rule).

Temporal fusion, exact mode (docs/temporal.md): frame i stacks sequence frames
`max(i − stride·k, 0)`, k = 0..S; a past frame's cached `[rvt.frustum | radar.context]` (computed
with its own geometry) is re-pooled with camera → current ego = global→ego_i · ego_j→global ·
sensor→ego; MFA runs per stacked frame; entries equal to the key frame use its own tables.
"""

from __future__ import annotations

import numpy as np
import torch

from .geometry import capture_poses, frame_to_capture, geometry, sensor_to_key_ego
from .model import CRN
from .images import normalise_pixels
from .radar import radar_pillars


def _t(x, dtype, device="cpu"):
    return torch.as_tensor(np.asarray(x)).to(device=device, dtype=dtype)


def load_frame(path) -> dict:
    """A `crn run --inputs` / `crn dataset` file as a dict of numpy arrays, plus `_scene` from
    its metadata when it has one."""
    from safetensors import safe_open
    from safetensors.numpy import load_file

    d = load_file(str(path))
    with safe_open(str(path), "np") as f:
        meta = f.metadata() or {}
    if "scene" in meta:
        d["_scene"] = meta["scene"]
    return d


def frame_outputs(model: CRN, inp: dict, calib: dict | None = None, geom=None, camera_poses: bool = False) -> dict:
    """Per-frame stages up to `pool.bev` and `mfa.out` (no temporal). Returns tensors by name
    plus `_geom` and `_pillars`. `camera_poses`: project the radar through `ego.pose_cam`
    (as `crn run --camera-poses on`)."""
    cfg = model.cfg
    dt = model.dtype
    calib = calib or inp
    K, c2e, ida = calib["calib.intrinsics"], calib["calib.cam_to_ego"], calib["calib.ida"]
    g = geom if geom is not None else geometry(cfg, K, c2e, ida)
    f2c = frame_to_capture(inp, cfg.cameras) if camera_poses else None
    pillars = radar_pillars(cfg, inp["radar.points"], K, c2e, ida, f2c)
    if "camera.image" in inp:
        out = model.front(pillars, g, image=_t(inp["camera.image"], dt))
    elif "camera.pixels" in inp:
        out = model.front(pillars, g, image=_t(normalise_pixels(cfg, inp["camera.pixels"]), dt))
    else:
        out = model.front(pillars, g, neck=_t(inp["camera.neck"], dt))
    out["pool.bev"] = model.pool(out["rvt.frustum"], out["radar.context"], g)
    out["mfa.out"] = model.mfa(out["pool.bev"])
    out["_geom"], out["_pillars"] = g, pillars
    return out


def run_sequence(model: CRN, frames: list[dict], decode_fn=None, camera_poses: bool = False) -> list[dict]:
    """Every frame end to end (image or neck → head), exact temporal fusion. `camera_poses`:
    use the frames' `ego.pose_cam` (radar projection, past frames per camera), as the engine
    with `--camera-poses on`."""
    cfg = model.cfg
    S, stride = cfg.temporal["frames"], cfg.temporal["keyframe_stride"]
    calib = frames[0]
    K, c2e, ida = calib["calib.intrinsics"], calib["calib.cam_to_ego"], calib["calib.ida"]
    g0 = geometry(cfg, K, c2e, ida)
    results, seq = [], []   # seq: this sequence's frames (outputs + pose)
    last_scene = None
    for n, inp in enumerate(frames):
        scene = inp.get("_scene")
        if n > 0 and scene is not None and scene != last_scene:
            seq = []
        last_scene = scene
        if "ego.pose" not in inp:
            seq = []
            pose = np.eye(4)
        else:
            pose = np.asarray(inp["ego.pose"], dtype=np.float64)
        out = frame_outputs(model, inp, calib=calib, geom=g0, camera_poses=camera_poses)
        out["_pose"] = pose
        out["_pose_cam"] = capture_poses(inp, cfg.cameras, camera_poses) if "ego.pose" in inp else \
            np.repeat(np.eye(4)[None], cfg.cameras, axis=0)
        seq.append(out)
        i = len(seq) - 1
        stack, done = [], {}
        for k in range(S):
            j = max(i - stride * k, 0)
            if j not in done:
                if j == i:
                    done[j] = out["mfa.out"]
                else:
                    past = seq[j]
                    s2k = sensor_to_key_ego(c2e, out["_pose_cam"], past["_pose_cam"])
                    gp = geometry(cfg, K, c2e, ida, sensor_to_key=s2k)
                    bev = model.pool(past["rvt.frustum"], past["radar.context"], gp)
                    done[j] = model.mfa(bev)
            stack.append(done[j])
        out["temporal.bev"] = model.temporal(stack)
        for name, v in model.head_forward(out["temporal.bev"]).items():
            out[f"head.{name}"] = v
        if decode_fn is not None:
            out["_detections"] = decode_fn(cfg, {k: v.detach().cpu().numpy() for k, v in out.items()
                                                  if k.startswith("head.")})
        results.append(out)
    return results
