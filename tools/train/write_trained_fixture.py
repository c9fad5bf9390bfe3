#!/usr/bin/env python3
"""Writes the trained-weights PyTorch-CRN fixture: PyTorch stage outputs (eval mode) with the
trained `tiny` weights on validation keyframes, from the camera images through exact temporal
fusion to the head and the decoded detections, with the inputs it used, small enough to commit.

    OMP_NUM_THREADS=1 python tools/train/write_trained_fixture.py [--config tiny]
        [--weights weights/tiny.safetensors] [--data /work/data/tiny-val-600]
        [--scene NAME (default: the dataset's first)] [--frames 3] [--min-score 0.1]
        [--out tests/fixtures/torch/tiny-trained-val.safetensors]

Weights: the trained state_dict (reference names, BN unfolded) — not stored in the fixture (over
the 2 MB budget); the metadata records its repository path and SHA-256, and the Rust test reads
the same file (`crn run --weights` reads it too).

Scene: the first `--frames` keyframes of the scene (`crn dataset` layout, `frames/<token>.safetensors`).
The PyTorch model (float32, weights loaded strict, eval mode) runs them end to end: camera.pixels →
camera.image as `crn_torch/images.py` does, image → … → head (`crn_torch/pipeline.run_sequence`,
exact temporal fusion), then the engine's decode (`crn_torch/decode.decode`).

Tensors (f32 unless noted), frame i = 0 .. F−1, last frame L = F−1:
- `calib.intrinsics` (N,3,3), `calib.cam_to_ego` (N,4,4), `calib.ida` (N,4,4): frame 0's
  calibration, used for the whole sequence (the engine's rule);
- inputs per frame: `f{i}.camera.pixels_crop` (u8, N × image_h × image_w × 3, RGB): rows
  crop_top .. crop_top + image_h of the dataset's `camera.pixels` (N × rows × image_w × 3), the
  only rows the engine reads (the rows outside the crop are not stored: pad them with anything,
  e.g. zeros, to rebuild a dataset-layout `camera.pixels`; or normalise these rows directly);
  `f{i}.radar.points` (P,7), `f{i}.ego.pose` (4,4, ego → global);
- PyTorch outputs per frame: `f{i}.camera.neck`, `f{i}.camera.depth`, `f{i}.camera.context`,
  `f{i}.radar.context`, `f{i}.radar.occupancy`, `f{i}.rvt.frustum`;
- last frame only: `f{L}.pool.bev`, `f{L}.mfa.out`, `f{L}.temporal.bev`,
  `f{L}.head.{heatmap,reg,height,dim,rot,vel}`, and `f{L}.detections` (K, 11): x, y, z (box
  bottom), l, w, h, yaw, vx, vy, score, label — the decoded boxes in the engine's decode order
  (task by task, each by score, after circle NMS), score > `--min-score` only.
Metadata (`__metadata__`): config, weights path and SHA-256, dataset, scene, tokens, frames,
min score, torch version, and the measured agreement of the engine (`crn run --weights W
--inputs <files rebuilt from this fixture> --dump`) with the fixture: relative L2 per stored
tensor, and the detection comparison.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
from safetensors.torch import load_file as load_torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from crn_torch import CRNLightningLike, load_config  # noqa: E402
from crn_torch.config import REPO, find_crn_binary  # noqa: E402
from crn_torch.decode import decode, detections_from_json  # noqa: E402
from crn_torch.images import normalise_pixels  # noqa: E402
from crn_torch.pipeline import load_frame, run_sequence  # noqa: E402
from write_fixture import FRONT, LAST, rel_l2, run  # noqa: E402

CALIB = ("calib.intrinsics", "calib.cam_to_ego", "calib.ida")
DET_COLUMNS = "x, y, z_bottom, l, w, h, yaw, vx, vy, score, label"


def det_rows(dets) -> np.ndarray:
    rows = [[*d["center"], *d["size"], d["yaw"], *d["velocity"], d["score"], d["label"]] for d in dets]
    return np.asarray(rows, np.float32).reshape(-1, 11)


def compare_detections(mine: np.ndarray, theirs: list[dict], score_tol=1e-5):
    """Matches every fixture box to one engine box of the same label (greedy, nearest score then
    centre). Returns a summary: counts, unmatched, max differences."""
    used = [False] * len(theirs)
    dpos = dsize = dscore = dyaw = dvel = 0.0
    unmatched = 0
    for r in mine:
        best, key = None, None
        for j, b in enumerate(theirs):
            if used[j] or b["label"] != int(r[10]):
                continue
            k = (abs(b["score"] - r[9]) > score_tol, float(np.linalg.norm(np.array(b["center"]) - r[:3])))
            if key is None or k < key:
                best, key = j, k
        if best is None or key[0] or key[1] > 1e-3:
            unmatched += 1
            continue
        used[best] = True
        b = theirs[best]
        dpos = max(dpos, float(np.abs(np.array(b["center"]) - r[:3]).max()))
        dsize = max(dsize, float(np.abs(np.array(b["size"]) - r[3:6]).max()))
        dyaw = max(dyaw, abs((b["yaw"] - float(r[6]) + math.pi) % (2 * math.pi) - math.pi))
        dvel = max(dvel, float(np.abs(np.array(b["velocity"]) - r[7:9]).max()))
        dscore = max(dscore, abs(b["score"] - float(r[9])))
    return {"fixture": int(len(mine)), "engine": int(len(theirs)), "unmatched_fixture": unmatched,
            "unmatched_engine": int(used.count(False)), "max_abs_center_m": dpos, "max_abs_size_m": dsize,
            "max_abs_yaw_rad": dyaw, "max_abs_velocity_mps": dvel, "max_abs_score": dscore}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--weights", default="weights/tiny.safetensors",
                    help="trained state_dict (relative to the repository root unless absolute)")
    ap.add_argument("--data", default="/work/data/tiny-val-600")
    ap.add_argument("--scene", help="scene name (default: the dataset's first)")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--min-score", type=float, default=0.1)
    ap.add_argument("--out", default=str(REPO / "tests/fixtures/torch/tiny-trained-val.safetensors"))
    ap.add_argument("--max-bytes", type=int, default=2_000_000)
    ap.add_argument("--tol", type=float, default=1e-4)
    a = ap.parse_args()
    torch.set_num_threads(1)
    binary = find_crn_binary()
    cfg = load_config(a.config, binary=binary)
    wpath = Path(a.weights)
    wpath = wpath if wpath.is_absolute() else REPO / wpath
    sha = hashlib.sha256(wpath.read_bytes()).hexdigest()
    data = Path(a.data)
    info = json.loads((data / "dataset.json").read_text())
    scene = a.scene or info["scenes"][0]["name"]
    files = [data / "frames" / f"{scene}-{k:03d}.safetensors" for k in range(a.frames)]
    frames = [load_frame(f) for f in files]
    tokens = []
    for f in files:
        with safe_open(str(f), "np") as h:
            tokens.append((h.metadata() or {}).get("token", f.stem))
    crop, ih = int(cfg.ida_crop_top), cfg.image_h
    inputs = [{**{k: frames[0][k] for k in CALIB}, "radar.points": d["radar.points"],
               "camera.pixels": d["camera.pixels"], "ego.pose": d["ego.pose"], "_scene": d.get("_scene")}
              for d in frames]

    wrapper = CRNLightningLike(cfg)
    wrapper.load_state_dict(load_torch(str(wpath)), strict=True)
    model = wrapper.model.eval()
    with torch.no_grad():
        outs = run_sequence(model, inputs)
    L = a.frames - 1
    head_np = {k: outs[L][k].numpy() for k in outs[L] if k.startswith("head.")}
    dets = [d for d in decode(cfg, head_np) if d["score"] > a.min_score]

    t = {k: frames[0][k] for k in CALIB}
    for i, (d, o) in enumerate(zip(inputs, outs)):
        t[f"f{i}.camera.pixels_crop"] = d["camera.pixels"][:, crop:crop + ih]
        t[f"f{i}.radar.points"] = d["radar.points"]
        t[f"f{i}.ego.pose"] = d["ego.pose"]
        for n in ("camera.neck",) + FRONT + (LAST if i == L else ()):
            t[f"f{i}.{n}"] = o[n].numpy()
    t[f"f{L}.detections"] = det_rows(dets)
    t = {k: np.ascontiguousarray(v) for k, v in t.items()}

    # The engine on inputs rebuilt from the fixture alone (pixels outside the crop = 0), and on
    # the dataset files themselves (must give the same dumps).
    errors = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rebuilt = []
        for i in range(a.frames):
            px = np.zeros_like(inputs[i]["camera.pixels"])
            px[:, crop:crop + ih] = t[f"f{i}.camera.pixels_crop"]
            assert np.array_equal(normalise_pixels(cfg, px), normalise_pixels(cfg, inputs[i]["camera.pixels"]))
            p = tmp / f"in-{i}.safetensors"
            save_file({**{k: t[k] for k in CALIB}, "camera.pixels": px, "radar.points": t[f"f{i}.radar.points"],
                       "ego.pose": t[f"f{i}.ego.pose"]}, str(p))
            rebuilt.append(p)
        dumps = {}
        for name, fl in (("fixture", rebuilt), ("dataset", files)):
            cmd = [binary, "run", "--config", a.config, "--weights", wpath, "--dump", tmp / f"{name}.safetensors",
                   "--detections", tmp / f"{name}-det.json"]
            for f in fl:
                cmd += ["--inputs", f]
            run(cmd)
            dumps[name] = [load_file(str(tmp / f"{name}-{i}.safetensors")) for i in range(a.frames)]
        same = all(np.array_equal(dumps["fixture"][i][n], dumps["dataset"][i][n])
                   for i in range(a.frames) for n in ("camera.neck",) + FRONT + LAST)
        eng = dumps["fixture"]
        for i in range(a.frames):
            for n in ("camera.neck",) + FRONT + (LAST if i == L else ()):
                errors[f"f{i}.{n}"] = rel_l2(t[f"f{i}.{n}"], eng[i][n])
        theirs = detections_from_json(tmp / "fixture-det.json", L, np.asarray(t[f"f{L}.ego.pose"], np.float64))
        theirs = [b for b in theirs if b["score"] > a.min_score]
        det_cmp = compare_detections(t[f"f{L}.detections"], theirs)
        # the engine's own decode of its own head.* (same rules in numpy) vs the fixture's boxes
        eng_dets = det_rows([d for d in decode(cfg, {k: eng[L][k] for k in head_np}) if d["score"] > a.min_score])
        det_cmp["engine_head_decoded_in_numpy"] = int(len(eng_dets))
        if len(eng_dets) == len(t[f"f{L}.detections"]):
            diff = np.abs(eng_dets - t[f"f{L}.detections"])
            det_cmp["same_order_max_abs_diff_per_column"] = [float(v) for v in diff.max(0)] if len(diff) else []

    worst = max(errors.values())
    meta = {
        "config": a.config, "frames": str(a.frames), "torch": torch.__version__,
        "weights": str(wpath.relative_to(REPO)) if wpath.is_relative_to(REPO) else str(wpath),
        "weights_sha256": sha,
        "dataset": str(data), "dataset_split": str(info.get("split")), "dataset_seed": str(info.get("seed")),
        "scene": scene, "tokens": json.dumps(tokens),
        "camera_pixels_crop": json.dumps({"rows": int(inputs[0]["camera.pixels"].shape[1]), "crop_top": crop,
                                          "image_h": ih, "image_w": cfg.image_w}),
        "detections_columns": DET_COLUMNS, "detections_min_score": str(a.min_score),
        "detections_order": "the engine's decode order: task by task, each by score (after circle NMS)",
        "model": "PyTorch twin tools/train/crn_torch, float32, eval mode, exact temporal fusion",
        "rel_l2_vs_engine": json.dumps(errors),
        "detections_vs_engine": json.dumps(det_cmp),
        "engine_dataset_files_equal_rebuilt_inputs": str(same).lower(),
        "tensors": "see tools/train/write_trained_fixture.py",
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(t, str(out), metadata=meta)
    out.chmod(0o644)
    size = out.stat().st_size
    print(f"wrote {out} ({size} bytes, {len(t)} tensors); engine vs fixture worst rel L2 {worst:.2e}")
    for k, e in errors.items():
        print(f"  {k:24} {e:.2e}")
    print("detections:", json.dumps(det_cmp))
    print("engine on dataset files == engine on rebuilt inputs:", same)
    if size > a.max_bytes:
        sys.exit(f"fixture is {size} bytes, over --max-bytes {a.max_bytes}")
    if worst > a.tol or det_cmp["unmatched_fixture"] or det_cmp["unmatched_engine"] or not same:
        sys.exit("the engine does not agree with the fixture")


if __name__ == "__main__":
    main()
