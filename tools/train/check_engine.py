#!/usr/bin/env python3
"""Checks the PyTorch CRN against the crn engine, stage by stage and end to end.

    python tools/train/check_engine.py [--config tiny] [--dtype float32|float64] [--work DIR]
                                       [--weights W --dump OUT-0.safetensors ...]

Without --dump it makes its own cases with the engine binary (`$CRN_BIN` or the cargo release
build): `crn synth` weights (seed 0), and
  * `synth`: the synthetic scene of `crn synth --inputs-out` (neck features, one frame),
  * `seq`:   3 frames of the built-in sequence from images (`--images --frames 3`), re-run from
             their own inputs (calibration, radar points, camera.image, ego.pose) so that the
             engine reads exactly the f32 values the model reads,
  * `dataset`: 4 frames of a `crn dataset` scene (val split), run from the images,
and `crn run --dump` writes every stage output. The weights are loaded with
`load_state_dict(strict=True)`.

Per stage, the model runs **alone on the engine's own dumped inputs of that stage** (image from
camera.image; camera from camera.neck; radar from radar.points + calibration; rvt from
camera.context/depth + radar.occupancy + geometry; pool from rvt.frustum + radar.context; mfa
from pool.bev; temporal from the engine's mfa.out (frame 0 of a sequence: all entries are the key
frame; later frames: past entries re-pooled by the model from the engine's dumped past
rvt.frustum / radar.context); head from temporal.bev; decode from head.*), then end to end from
the inputs. Prints relative L2 = ‖model − engine‖ / ‖engine‖ per tensor.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file
from safetensors.torch import load_file as load_torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from crn_torch import CRNLightningLike, load_config  # noqa: E402
from crn_torch.config import REPO, find_crn_binary  # noqa: E402
from crn_torch.decode import decode, detections_from_json, to_submission_order  # noqa: E402
from crn_torch.images import normalise_pixels  # noqa: E402
from crn_torch.geometry import capture_poses, frame_to_capture, geometry, sensor_to_key_ego  # noqa: E402
from crn_torch.pipeline import run_sequence  # noqa: E402
from crn_torch.radar import radar_pillars  # noqa: E402

INPUT_NAMES = ("calib.intrinsics", "calib.cam_to_ego", "calib.ida", "radar.points", "camera.image",
               "camera.pixels", "camera.neck", "ego.pose", "ego.pose_cam")
HEAD = ("head.heatmap", "head.reg", "head.height", "head.dim", "head.rot", "head.vel")


def rel_l2(a, b) -> float:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    den = np.linalg.norm(b)
    return float(np.linalg.norm(a - b) / den) if den > 0 else float(np.linalg.norm(a - b))


def run(cmd):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{r.stdout}\n{r.stderr}")
    return r.stdout


def make_cases(binary, config, work: Path, seed: int):
    """Writes weights and engine dumps; returns (weights path, {case: [dump files]})."""
    work.mkdir(parents=True, exist_ok=True)
    w = work / "weights.safetensors"
    run([binary, "synth", "--config", config, "--seed", seed, "--weights-out", w,
         "--inputs-out", work / "synth-in.safetensors"])
    cases = {}
    # synth scene (neck features, no pose)
    run([binary, "run", "--config", config, "--weights", w, "--inputs", work / "synth-in.safetensors",
         "--dump", work / "synth-out.safetensors", "--detections", work / "synth-det.json"])
    cases["synth"] = [work / "synth-out.safetensors"]
    (work / "synth-summary.json").write_text(run([binary, "run", "--config", config, "--weights", w, "--inputs",
                                                 work / "synth-in.safetensors", "--json"]))
    # built-in sequence from images, re-run from its own inputs
    run([binary, "run", "--config", config, "--weights", w, "--scene", "synthetic", "--images", "--frames", 3,
         "--seed", seed, "--dump", work / "gen.safetensors"])
    ins = []
    for f in range(3):
        d = load_file(str(work / f"gen-{f}.safetensors"))
        p = work / f"seq-in-{f}.safetensors"
        save_file({k: v for k, v in d.items() if k in INPUT_NAMES and k != "camera.neck"}, str(p))
        ins.append(p)
    cmd = [binary, "run", "--config", config, "--weights", w, "--images", "--dump", work / "seq.safetensors",
           "--detections", work / "seq-det.json"]
    for p in ins:
        cmd += ["--inputs", p]
    run(cmd)
    cases["seq"] = [work / f"seq-{f}.safetensors" for f in range(3)]
    # radar stress: the synth scene with radar points that hit the caps (points per camera,
    # points per pillar), leave the back cameras empty (dummy point) and carry bad rows
    d = load_file(str(work / "synth-in.safetensors"))
    rng = np.random.default_rng(seed)
    n = 900
    pts = np.stack([rng.uniform(1.0, 14.0, n), rng.uniform(-8.0, 8.0, n), rng.uniform(-0.5, 1.5, n),
                    rng.uniform(-10, 30, n), rng.normal(0, 3, n), rng.normal(0, 3, n),
                    rng.integers(0, 7, n)], 1)
    cluster = np.tile([[6.0, 0.3, 0.5, 5.0, 1.0, 0.0, 0.0]], (24, 1))
    cluster[:, 0] += rng.uniform(0, 0.05, 24)
    bad = np.array([[5.0, 0.0, 0.5, 1.0, 0.0, 0.0, 2.5], [np.nan, 0, 0, 0, 0, 0, 0],
                    [5.0, 0.0, 0.5, 1.0, 1e30, 0.0, 0.0], [5.0, 0.0, 0.5, 1.0, 0.0, 0.0, -1.0]])
    d["radar.points"] = np.concatenate([cluster, pts, bad]).astype(np.float32)
    save_file(d, str(work / "stress-in.safetensors"))
    run([binary, "run", "--config", config, "--weights", w, "--inputs", work / "stress-in.safetensors",
         "--dump", work / "stress-out.safetensors", "--detections", work / "stress-det.json"])
    cases["stress"] = [work / "stress-out.safetensors"]
    (work / "stress-summary.json").write_text(run([binary, "run", "--config", config, "--weights", w, "--inputs",
                                                  work / "stress-in.safetensors", "--json"]))
    # a dataset scene
    ds = work / "dataset"
    run([binary, "dataset", "--config", config, "--scenes", 1, "--frames", 4, "--split", "val", "--out", ds])
    cmd = [binary, "run", "--config", config, "--weights", w, "--dump", work / "ds.safetensors",
           "--detections", work / "ds-det.json", "--inputs", ds]
    try:
        run(cmd)
    except RuntimeError:
        run(cmd + ["--images"])
    cases["dataset"] = sorted(work.glob("ds-*.safetensors"), key=lambda p: int(p.stem.split("-")[-1]))
    # the same scene with the cameras' own capture poses (`ego.pose_cam`)
    run([binary, "run", "--config", config, "--weights", w, "--dump", work / "dscam.safetensors",
         "--detections", work / "dscam-det.json", "--inputs", ds, "--camera-poses", "on"])
    cases["dataset-cams"] = sorted(work.glob("dscam-*.safetensors"), key=lambda p: int(p.stem.split("-")[-1]))
    return w, cases


def to_np(x):
    return x.detach().cpu().to(torch.float64).numpy()


class Report:
    def __init__(self):
        self.rows = []

    def add(self, case, frame, mode, name, model, engine):
        e = rel_l2(to_np(model) if torch.is_tensor(model) else model, engine)
        self.rows.append((case, frame, mode, name, e))
        return e

    def print(self, tol):
        print(f"{'case':8} {'frame':>5} {'mode':6} {'tensor':18} {'rel L2':>10}")
        worst = 0.0
        for case, frame, mode, name, e in self.rows:
            flag = "" if e <= tol else "  > tol"
            print(f"{case:8} {frame:>5} {mode:6} {name:18} {e:10.2e}{flag}")
            worst = max(worst, e)
        print(f"worst {worst:.2e} (tolerance {tol:.0e})")
        return worst


def radar_count_mismatch(pil, summary) -> float:
    """Number of the engine's radar counters (frame totals of `crn run --json`) that differ."""
    c = pil.counts
    total = lambda k: c[k] if isinstance(c[k], int) else sum(c[k])
    keys = [k for k in summary if k in c]
    bad = [k for k in keys if total(k) != summary[k]]
    if bad:
        print("radar counters differ:", {k: (total(k), summary[k]) for k in bad})
    return float(len(bad))


def check_case(model, cfg, case, dumps, rep: Report, dt, det_json=None, summary=None, camera_poses=False):
    T = lambda a: torch.as_tensor(np.asarray(a)).to(dt)
    frames = [load_file(str(p)) for p in dumps]
    calib = frames[0]
    K, c2e, ida = calib["calib.intrinsics"], calib["calib.cam_to_ego"], calib["calib.ida"]
    g0 = geometry(cfg, K, c2e, ida)
    S, stride = cfg.temporal["frames"], cfg.temporal["keyframe_stride"]
    poses, cams = [], []
    with torch.no_grad():
        for i, d in enumerate(frames):
            poses.append(np.asarray(d["ego.pose"], np.float64) if "ego.pose" in d else np.eye(4))
            cams.append(capture_poses(d, cfg.cameras, camera_poses))
            if "camera.image" in d:
                rep.add(case, i, "stage", "camera.neck", model.image(T(d["camera.image"])), d["camera.neck"])
            elif "camera.pixels" in d:
                img = normalise_pixels(cfg, d["camera.pixels"])
                rep.add(case, i, "stage", "camera.neck", model.image(T(img)), d["camera.neck"])
            depth, ctx = model.camera(T(d["camera.neck"]))
            rep.add(case, i, "stage", "camera.depth", depth, d["camera.depth"])
            rep.add(case, i, "stage", "camera.context", ctx, d["camera.context"])
            pil = radar_pillars(cfg, d["radar.points"], K, c2e, ida,
                                frame_to_capture(d, cfg.cameras) if camera_poses else None)
            rc, ro = model.radar(pil)
            if summary is not None and i == 0:
                rep.rows.append((case, i, "stage", "radar.counts", radar_count_mismatch(pil, summary["radar"])))
            rep.add(case, i, "stage", "radar.context", rc, d["radar.context"])
            rep.add(case, i, "stage", "radar.occupancy", ro, d["radar.occupancy"])
            fr = model.rvt(T(d["camera.context"]), T(d["camera.depth"]), T(d["radar.occupancy"]), g0)
            rep.add(case, i, "stage", "rvt.frustum", fr, d["rvt.frustum"])
            bev = model.pool(T(d["rvt.frustum"]), T(d["radar.context"]), g0)
            rep.add(case, i, "stage", "pool.bev", bev, d["pool.bev"])
            rep.add(case, i, "stage", "mfa.out", model.mfa(T(d["pool.bev"])), d["mfa.out"])
            # temporal: key frame = the engine's mfa.out; past entries re-pooled from the
            # engine's dumped past features (the engine does not dump its past MFA passes)
            stack, done = [], {}
            for k in range(S):
                j = max(i - stride * k, 0)
                if j not in done:
                    if j == i:
                        done[j] = T(d["mfa.out"])
                    else:
                        s2k = sensor_to_key_ego(c2e, cams[i], cams[j])
                        gp = geometry(cfg, K, c2e, ida, sensor_to_key=s2k)
                        pb = model.pool(T(frames[j]["rvt.frustum"]), T(frames[j]["radar.context"]), gp)
                        done[j] = model.mfa(pb)
                stack.append(done[j])
            rep.add(case, i, "stage", "temporal.bev", model.temporal(stack), d["temporal.bev"])
            head = model.head_forward(T(d["temporal.bev"]))
            for name in HEAD:
                rep.add(case, i, "stage", name, head[name[5:]], d[name])
            if det_json is not None:
                mine = to_submission_order(decode(cfg, {k: d[k] for k in HEAD}))
                theirs = detections_from_json(det_json, i, poses[i] if "ego.pose" in d else None)
                if theirs is not None:
                    rep.rows.append((case, i, "stage", "decode", compare_detections(mine, theirs)))
        # end to end
        has_img = lambda d: "camera.image" in d or "camera.pixels" in d
        inputs = [{k: v for k, v in d.items() if k in INPUT_NAMES and not (k == "camera.neck" and has_img(d))}
                  for d in frames]
        outs = run_sequence(model, inputs, camera_poses=camera_poses)
        for i, (o, d) in enumerate(zip(outs, frames)):
            for name in ["camera.neck", "camera.depth", "camera.context", "radar.context", "radar.occupancy",
                         "rvt.frustum", "pool.bev", "mfa.out", "temporal.bev", *HEAD]:
                if name in o and name in d and not (name == "camera.neck" and not has_img(d)):
                    rep.add(case, i, "e2e", name, o[name], d[name])
            if det_json is not None:
                mine = to_submission_order(decode(cfg, {k: to_np(o[k]) for k in HEAD}))
                theirs = detections_from_json(det_json, i, poses[i] if "ego.pose" in d else None)
                if theirs is not None:
                    rep.rows.append((case, i, "e2e", "decode", compare_detections(mine, theirs)))


def compare_detections(mine, theirs, score_tol=1e-5) -> float:
    """Fraction of detections without a partner: each detection of the model must match one of
    the engine's with the same label and score, centre, size and velocity within 1e-4 and yaw within 1e-3 rad (atan2 of a short (sin, cos) vector amplifies f32 noise)
    (relative to max(1, |value|)). The order is free among boxes whose scores differ by at most
    `score_tol` (f32 near-ties may swap), and a box at the 500-per-sample cut may be replaced
    by a near-tied one."""
    if len(mine) == 0 and len(theirs) == 0:
        return 0.0

    def vec(a):
        return np.array([a["score"], *a["center"], *a["size"], *a["velocity"]], np.float64)

    used = [False] * len(theirs)
    unmatched = []
    for a in mine:
        va = vec(a)
        hit = None
        for j, b in enumerate(theirs):
            if used[j] or b["label"] != a["label"] or abs(b["score"] - a["score"]) > score_tol:
                continue
            vb = vec(b)
            dyaw = abs((a["yaw"] - b["yaw"] + np.pi) % (2 * np.pi) - np.pi)
            if np.all(np.abs(va - vb) <= 1e-4 * np.maximum(1.0, np.abs(vb))) and dyaw <= 1e-3:
                hit = j
                break
        if hit is None:
            unmatched.append(a)
        else:
            used[hit] = True
    cut = min([b["score"] for b in theirs], default=0.0)
    left = [b for j, b in enumerate(theirs) if not used[j]]
    bad = [a for a in unmatched if abs(a["score"] - cut) > score_tol]
    bad += [b for b in left if abs(b["score"] - cut) > score_tol]
    return len(bad) / max(len(mine), len(theirs))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--work", default=str(REPO / "target" / "train-check"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights")
    ap.add_argument("--dump", nargs="*", help="engine dumps of one sequence, in order")
    ap.add_argument("--cases", nargs="*", default=["synth", "stress", "seq", "dataset", "dataset-cams"])
    ap.add_argument("--camera-poses", action="store_true", help="with --dump: the dumps were run with --camera-poses on")
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--json", help="write the rows to this JSON file")
    a = ap.parse_args()
    torch.set_num_threads(1)
    binary = find_crn_binary()
    cfg = load_config(a.config, binary=binary)
    dt = torch.float64 if a.dtype == "float64" else torch.float32
    if a.dump:
        weights, cases = Path(a.weights), {"dump": [Path(p) for p in a.dump]}
    else:
        weights, cases = make_cases(binary, a.config, Path(a.work), a.seed)
        cases = {k: v for k, v in cases.items() if k in a.cases}
    wrapper = CRNLightningLike(cfg)
    wrapper.load_state_dict(load_torch(str(weights)), strict=True)
    wrapper = wrapper.to(dt).eval()
    model = wrapper.model
    rep = Report()
    det = {"synth": "synth-det.json", "stress": "stress-det.json", "seq": "seq-det.json", "dataset": "ds-det.json",
           "dataset-cams": "dscam-det.json"}
    for case, dumps in cases.items():
        dj = Path(a.work) / det[case] if case in det else None
        sj = Path(a.work) / f"{case}-summary.json"
        summary = json.loads(sj.read_text()) if sj.is_file() and not a.dump else None
        check_case(model, cfg, case, dumps, rep, dt, det_json=dj if dj and dj.is_file() else None,
                   summary=summary, camera_poses=case == "dataset-cams" or (case == "dump" and a.camera_poses))
    worst = rep.print(a.tol)
    if a.json:
        Path(a.json).write_text(json.dumps(rep.rows, indent=1))
    sys.exit(0 if worst <= a.tol else 1)


if __name__ == "__main__":
    main()
