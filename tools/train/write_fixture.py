#!/usr/bin/env python3
"""Writes a PyTorch-CRN fixture for an engine test: PyTorch stage outputs on a short sequence,
with the inputs it used, small enough to commit.

    python tools/train/write_fixture.py [--config tiny] [--seed 0] [--frames 3]
        [--out tests/fixtures/torch/tiny-seq.safetensors] [--weights-out W.safetensors]

Weights: the engine's synthetic state_dict `crn synth --config C --seed S --weights-out …`
(reference names, BN unfolded). It is not stored in the fixture (3.4 MB for tiny, over the
2 MB budget); the metadata records the command and the SHA-256 of the file, and a Rust test
regenerates it bit for bit with `crn_harness::synthetic_weights::synthetic_state_dict(cfg, seed)`.
`--weights-out` also writes the file.

Scene: the engine's built-in synthetic sequence of `--seed` (`crn run --images --frames F`):
calibration, radar points, ego poses and camera images (the engine's own pre-processing of the
raw 1600×900 images). The PyTorch model (float32, weights loaded strict) runs it end to end.

Tensors (f32 unless noted), frame i = 0 .. F−1:
- `calib.intrinsics`, `calib.cam_to_ego`, `calib.ida` (the whole sequence);
- `f{i}.radar.points`, `f{i}.ego.pose`, `f{i}.camera.neck` (the model's image-stage output,
  the input of the camera stage);
- `image.pixels` (u8, N × rows × image_w × 3, rows = round(raw_h · ida_scale)): frame 0's
  images as `crn dataset` stores `camera.pixels` (RGB, resized; rows outside the crop are 0),
  which the engine normalises to exactly frame 0's `camera.image`; `image.neck` = the model's
  `camera.neck` of those pixels (= `f0.camera.neck`);
- per frame: `f{i}.camera.depth`, `f{i}.camera.context`, `f{i}.radar.context`,
  `f{i}.radar.occupancy`, `f{i}.rvt.frustum`;
- last frame L only: `f{L}.pool.bev`, `f{L}.mfa.out`, `f{L}.temporal.bev` (exact temporal
  fusion over the stacked frames), `f{L}.head.{heatmap,reg,height,dim,rot,vel}`.
Metadata (`__metadata__`): config, seed, weights command and SHA-256, frames, torch version,
and the relative L2 of the model against the engine (`crn run --dump` on the same inputs) per
stored tensor, measured when the fixture was written.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file
from safetensors.torch import load_file as load_torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from crn_torch import CRNLightningLike, load_config  # noqa: E402
from crn_torch.config import REPO, find_crn_binary  # noqa: E402
from crn_torch.images import MEAN, STD_INV, normalise_pixels  # noqa: E402
from crn_torch.pipeline import run_sequence  # noqa: E402

HEAD = ("heatmap", "reg", "height", "dim", "rot", "vel")
FRONT = ("camera.depth", "camera.context", "radar.context", "radar.occupancy", "rvt.frustum")
LAST = ("pool.bev", "mfa.out", "temporal.bev") + tuple(f"head.{h}" for h in HEAD)


def run(cmd):
    subprocess.run([str(c) for c in cmd], check=True, capture_output=True, text=True)


def pixels_from_image(cfg, image: np.ndarray) -> np.ndarray:
    """Inverts the normalisation of camera.image to the u8 RGB pixels it came from."""
    bgr = image.transpose(0, 2, 3, 1) / STD_INV + MEAN
    q = np.rint(bgr)
    if np.abs(bgr - q).max() > 1e-2 or q.min() < 0 or q.max() > 255:
        raise ValueError("camera.image is not a normalised u8 image")
    rows = int(round(cfg.raw_image_h * float(np.float32(cfg.ida_scale))))
    crop = int(cfg.ida_crop_top)
    px = np.zeros((cfg.cameras, rows, cfg.image_w, 3), np.uint8)
    px[:, crop:crop + cfg.image_h] = q[..., ::-1].astype(np.uint8)
    if not np.array_equal(normalise_pixels(cfg, px), image):
        raise ValueError("pixels do not normalise back to camera.image bit for bit")
    return px


def rel_l2(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--out", default=str(REPO / "tests/fixtures/torch/tiny-seq.safetensors"))
    ap.add_argument("--weights-out")
    ap.add_argument("--max-bytes", type=int, default=2_000_000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    binary = find_crn_binary()
    cfg = load_config(a.config, binary=binary)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        w = Path(a.weights_out) if a.weights_out else tmp / "w.safetensors"
        run([binary, "synth", "--config", a.config, "--seed", a.seed, "--weights-out", w])
        sha = hashlib.sha256(w.read_bytes()).hexdigest()
        run([binary, "run", "--config", a.config, "--weights", w, "--scene", "synthetic", "--images", "--frames", a.frames,
             "--seed", a.seed, "--dump", tmp / "gen.safetensors"])
        gen = [load_file(str(tmp / f"gen-{i}.safetensors")) for i in range(a.frames)]
        wrapper = CRNLightningLike(cfg)
        wrapper.load_state_dict(load_torch(str(w)), strict=True)
        model = wrapper.model.eval()
        keep = ("calib.intrinsics", "calib.cam_to_ego", "calib.ida", "radar.points", "camera.image", "ego.pose")
        inputs = [{k: v for k, v in d.items() if k in keep} for d in gen]
        with torch.no_grad():
            outs = run_sequence(model, inputs)
        # the engine on exactly these inputs (neck from the model, as the fixture states)
        files = []
        for i, (d, o) in enumerate(zip(inputs, outs)):
            f = tmp / f"in-{i}.safetensors"
            save_file({**{k: v for k, v in d.items() if k != "camera.image"},
                       "camera.neck": o["camera.neck"].numpy()}, str(f))
            files.append(f)
        cmd = [binary, "run", "--config", a.config, "--weights", w, "--dump", tmp / "eng.safetensors"]
        for f in files:
            cmd += ["--inputs", f]
        run(cmd)
        eng = [load_file(str(tmp / f"eng-{i}.safetensors")) for i in range(a.frames)]
        px = pixels_from_image(cfg, inputs[0]["camera.image"])
        with torch.no_grad():
            neck_px = model.image(torch.from_numpy(normalise_pixels(cfg, px))).numpy()
        # the engine's image stage on the stored pixels
        f = tmp / "px.safetensors"
        save_file({**{k: v for k, v in inputs[0].items() if k not in ("camera.image", "ego.pose")},
                   "camera.pixels": px}, str(f))
        run([binary, "run", "--config", a.config, "--weights", w, "--inputs", f, "--images", "--to", "camera.neck",
             "--dump", tmp / "px-out.safetensors"])
        eng_px_neck = load_file(str(tmp / "px-out.safetensors"))["camera.neck"]

    L = a.frames - 1
    t = {k: inputs[0][k] for k in ("calib.intrinsics", "calib.cam_to_ego", "calib.ida")}
    t["image.pixels"] = px
    t["image.neck"] = neck_px
    errors = {"image.neck": rel_l2(neck_px, eng_px_neck)}
    for i, (d, o) in enumerate(zip(inputs, outs)):
        t[f"f{i}.radar.points"] = d["radar.points"]
        t[f"f{i}.ego.pose"] = d["ego.pose"]
        t[f"f{i}.camera.neck"] = o["camera.neck"].numpy()
        names = FRONT + (LAST if i == L else ())
        for n in names:
            t[f"f{i}.{n}"] = o[n].numpy()
            errors[f"f{i}.{n}"] = rel_l2(o[n].numpy(), eng[i][n])
    t = {k: np.ascontiguousarray(v) for k, v in t.items()}
    meta = {
        "config": a.config, "seed": str(a.seed), "frames": str(a.frames),
        "weights": f"crn synth --config {a.config} --seed {a.seed} --weights-out W.safetensors",
        "weights_sha256": sha, "torch": torch.__version__,
        "scene": f"crn run --config {a.config} --scene synthetic --seed {a.seed} --images --frames {a.frames} (built-in sequence)",
        "rel_l2_vs_engine": json.dumps(errors),
        "tensors": "see tools/train/write_fixture.py",
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(t, str(out), metadata=meta)
    out.chmod(0o644)
    size = out.stat().st_size
    worst = max(errors.values())
    print(f"wrote {out} ({size} bytes, {len(t)} tensors); model vs engine worst rel L2 {worst:.2e}")
    for k, e in errors.items():
        print(f"  {k:24} {e:.2e}")
    if size > a.max_bytes:
        sys.exit(f"fixture is {size} bytes, over --max-bytes {a.max_bytes}")


if __name__ == "__main__":
    main()
