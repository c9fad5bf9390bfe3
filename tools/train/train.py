#!/usr/bin/env python3
"""Trains the PyTorch CRN on a `crn dataset` directory with the reference's recipe (CRN-TRAIN).

    OMP_NUM_THREADS=1 python tools/train/train.py --config tiny --data /work/data/tiny-train-1k \
        --out /work/train-runs/run1 --epochs 24 --batch 2 --seed 0 [--ida --bda --rda] \
        [--max-steps N] [--deadline HH:MM (UTC)] [--ckpt-every N] [--log-every N] [--resume CKPT]
        [--init WEIGHTS] [--milestones 0.7] [--threads N [--one-thread-at HH:MM]] [--procs P]
        [--lr-drop-at HH:MM]

`--data` takes one dataset directory or several, comma-separated (their keyframes concatenated;
past frames never cross a scene). `--procs P` trains data-parallel in P processes (gloo, one
torch thread each): every process starts from the same weights, takes its own `--batch` samples
of each step (rank r: positions r·batch … of the step's P·batch), draws its own augmentation
(`--data-seed` + r) and the gradients are averaged over the processes before clipping, so a step
is one optimizer step on P·batch samples; rank 0 logs and saves.

`--init WEIGHTS` starts from trained weights (a continuation): a reference-named `.safetensors`
as export.py writes it, or a `.pth` (Lightning `{"state_dict": {"model.…"}}` or a bare
state_dict, with or without `model.`), loaded with `strict=True` after the default init; the
optimizer, schedule and step count start fresh (unlike `--resume`). `--milestones` gives the LR
drops (×0.1 each) as fractions of the planned iterations (default 19/24, 23/24).

Recipe: AdamW lr 2e-4, wd 1e-4 (one group), grad clip 5 (total L2 norm), MultiStepLR γ 0.1 at
19/24 and 23/24 of the planned iterations (the reference steps per epoch at epochs 19, 23 of 24;
here the same fractions, stepped per iteration so that short runs keep the shape), train-mode BN,
dropout on, past frames under `torch.no_grad()` (image, radar, RVT, MFA; reduce_conv and the head
see them as constants), loss = Σ_tasks (focal + 0.25·L1) + 3·depth BCE.

Initialisation: torch defaults plus the reference's explicit ones that do not need pretrained
weights — MFA (xavier on ≥2-D fuser params, deformable offsets in head directions × (k+1),
attention weights 0, value projections xavier / bias 0), radar occupancy bias logit(0.01), and the
heatmap bias −2.19 (the CenterPoint init the reference config intends; the reference code leaves it
at default — §8). No ImageNet weights: conv1/bn1 are trained (not frozen) since they are random.

Outputs in --out: `train_log.csv` (step, epoch, each loss term, lr, grad norm, wall time),
`loss_curve.png`, checkpoints `ckpt_step{N}.pth` / `last.pth` in the PyTorch-Lightning layout
`{"state_dict": {"model.<name>": tensor}, "epoch", "global_step", "optimizer_states", ...}`.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import math
import os
import random
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from crn_torch import CRNLightningLike, load_config  # noqa: E402
from crn_torch.data import CRNDataset  # noqa: E402
from crn_torch.losses import depth_loss, detection_losses  # noqa: E402
from crn_torch.targets import batch_targets  # noqa: E402

HM_INIT = -2.19


def init_weights(crn, hm_bias=HM_INIT):
    fz = crn.fuser
    for name, p in fz.named_parameters():
        if p.dim() > 1:
            nn.init.xavier_uniform_(p)
    for attn in fz.attn_layers:
        G, M, K = attn.heads, attn.modalities, attn.points
        nn.init.zeros_(attn.sampling_offsets.weight)
        th = torch.arange(G, dtype=torch.float32) * (2.0 * math.pi / G)
        grid = torch.stack([th.cos(), th.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True).values).view(G, 1, 1, 2).repeat(1, M, K, 1)
        for k in range(K):
            grid[:, :, k, :] *= k + 1
        with torch.no_grad():
            attn.sampling_offsets.bias.copy_(grid.view(-1))
        nn.init.zeros_(attn.attention_weights.weight)
        nn.init.zeros_(attn.attention_weights.bias)
        for v in (attn.value_proj_img, attn.value_proj_pts):
            nn.init.xavier_uniform_(v.weight)
            nn.init.zeros_(v.bias)
    with torch.no_grad():
        crn.backbone_pts.pred_occupancy[-1].bias.fill_(math.log(0.01 / 0.99))
        if hm_bias is not None:
            for th_ in crn.head.task_heads:
                th_.heatmap[-1].bias.fill_(hm_bias)


def load_init(wrapper, path):
    """Strict load of reference-named weights (.safetensors, or a .pth in either export.py layout)."""
    from export import extract_state_dict
    path = str(path)
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file
        obj = load_file(path)
    else:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    sd = extract_state_dict(obj, "model.")
    own = wrapper.state_dict()
    sd = {k: v.to(own[k].dtype) if k in own else v for k, v in sd.items()}
    wrapper.load_state_dict(sd, strict=True)
    return len(sd)


def sample_forward(crn, s):
    """One sample → (temporal input (S·E, Y, X), key camera.depth (N, D, H, W))."""
    frames = s["frames"]
    key = frames[0]
    out = crn.front(key["pillars"], key["geom"], image=key["image"])
    key_mfa = crn.mfa(crn.pool(out["rvt.frustum"], out["radar.context"], key["geom"]))
    stack, done = [], {}
    for k, fr in enumerate(frames):
        if k == 0:
            stack.append(key_mfa)
            continue
        if fr is key:
            stack.append(key_mfa.detach())   # scene start: the key frame repeated (a constant)
            continue
        if id(fr) not in done:
            with torch.no_grad():
                o = crn.front(fr["pillars"], fr["geom"], image=fr["image"])
                done[id(fr)] = crn.mfa(crn.pool(o["rvt.frustum"], o["radar.context"], fr["geom"]))
        stack.append(done[id(fr)])
    return torch.cat(stack, 0), out["camera.depth"]


def train_step(crn, cfg, samples):
    xs, depths = zip(*[sample_forward(crn, s) for s in samples])
    bev = crn.fuser.temporal(torch.stack(xs))
    head = crn.head(bev)
    losses = detection_losses(cfg, head, batch_targets(cfg, samples))
    losses["depth"] = depth_loss(cfg, torch.cat(depths), torch.cat([s["depth"] for s in samples]))
    return losses


def save_ckpt(path, wrapper, opt, sched, epoch, step, args):
    torch.save({"state_dict": {k: v.detach().clone() for k, v in wrapper.state_dict().items()},
                "epoch": epoch, "global_step": step,
                "optimizer_states": [opt.state_dict()], "lr_schedulers": [sched.state_dict()],
                "hyper_parameters": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}},
               path)


def plot(log_csv, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = list(csv.DictReader(open(log_csv)))
    if not rows:
        return
    step = np.array([int(r["step"]) for r in rows])
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for key, a in (("total", ax[0]), ("hm", ax[1]), ("box", ax[1]), ("depth", ax[2])):
        y = np.array([float(r[key]) for r in rows])
        a.plot(step, y, label=key, alpha=0.35)
        w = max(1, len(y) // 30)
        if len(y) >= w:
            a.plot(step[w - 1:], np.convolve(y, np.ones(w) / w, "valid"), label=f"{key} (mean {w})")
    for a in ax:
        a.set_xlabel("step")
        a.set_yscale("log")
        a.legend()
        a.grid(alpha=0.3)
    ax[0].set_title("total loss")
    ax[1].set_title("Σ tasks heatmap focal / box L1·0.25")
    ax[2].set_title("depth BCE·3")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--epochs", type=float, default=24)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-seed", type=int, default=None, help="augmentation RNG (default: --seed)")
    ap.add_argument("--shuffle", action="store_true", help="shuffle samples each epoch (DDP-like)")
    ap.add_argument("--ida", action="store_true")
    ap.add_argument("--bda", action="store_true")
    ap.add_argument("--rda", action="store_true")
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--wd", type=float, default=1e-4)
    ap.add_argument("--clip", type=float, default=5.0)
    ap.add_argument("--hm-bias", type=float, default=HM_INIT)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--deadline", default=None, help="UTC HH:MM: save and stop at this time")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--ckpt-every", type=int, default=200)
    ap.add_argument("--resume", default=None)
    ap.add_argument("--init", default=None, metavar="WEIGHTS",
                    help="start from these weights (reference-named .safetensors or .pth), strict load")
    ap.add_argument("--milestones", default=None,
                    help="comma-separated fractions of the planned steps where lr ×0.1 (default 19/24,23/24)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--one-thread-at", default=None, help="UTC HH:MM: drop to 1 thread from this time on")
    ap.add_argument("--lr-drop-at", default=None,
                    help="UTC HH:MM: multiply the lr by 0.1 once at this time (a wall-clock milestone)")
    ap.add_argument("--camera-poses", action="store_true",
                    help="use ego.pose_cam (per-camera capture poses) as crn run --camera-poses on")
    ap.add_argument("--procs", type=int, default=1, help="data-parallel processes (gloo)")
    args = ap.parse_args()
    if args.init and args.resume:
        ap.error("--init and --resume are exclusive")
    if args.procs < 1:
        ap.error("--procs must be at least 1")
    if args.procs == 1:
        run(0, args)
    else:
        import torch.multiprocessing as mp
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        os.environ.setdefault("MASTER_PORT", str(29500 + os.getpid() % 1000))
        mp.spawn(run, args=(args,), nprocs=args.procs, join=True)


def average_gradients(params, world: int):
    """All-reduce (mean) of every gradient in one flat buffer; missing gradients count as 0."""
    import torch.distributed as dist
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    off = 0
    for p, g in zip(params, grads):
        n = g.numel()
        p.grad = flat[off:off + n].view_as(p).clone()
        off += n


def run(rank: int, args):
    world = args.procs
    if world > 1:
        import torch.distributed as dist
        dist.init_process_group("gloo", rank=rank, world_size=world)
        if rank != 0:
            sys.stdout = open(os.devnull, "w")

    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    cfg = load_config(args.config)
    ds = CRNDataset(cfg, args.data.split(","), ida=args.ida, bda=args.bda, rda=args.rda,
                    seed=(args.seed if args.data_seed is None else args.data_seed) + rank,
                    camera_poses=args.camera_poses)
    wrapper = CRNLightningLike(cfg)
    crn = wrapper.model
    init_weights(crn, args.hm_bias)
    if args.init:
        n = load_init(wrapper, args.init)
        print(f"init: {n} tensors from {args.init} (strict)", flush=True)
    crn.train()
    opt = torch.optim.AdamW(crn.parameters(), lr=args.lr, weight_decay=args.wd)
    params = list(crn.parameters())
    steps_per_epoch = len(ds) // (args.batch * world)    # drop_last
    total = int(round(args.epochs * steps_per_epoch))
    fracs = [19 / 24, 23 / 24] if args.milestones is None else [float(f) for f in args.milestones.split(",")]
    milestones = [int(round(total * f)) for f in fracs]
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones, 0.1)
    step = 0
    if args.resume:
        ck = torch.load(args.resume, weights_only=False)
        wrapper.load_state_dict(ck["state_dict"], strict=True)
        opt.load_state_dict(ck["optimizer_states"][0])
        sched.load_state_dict(ck["lr_schedulers"][0])
        step = ck["global_step"]
    if rank == 0:
        args.out.mkdir(parents=True, exist_ok=True)
    def utc_at(hhmm):
        if not hhmm:
            return None
        hh, mm = map(int, hhmm.split(":"))
        now = dt.datetime.now(dt.timezone.utc)
        t = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
        return t + dt.timedelta(days=1) if t < now else t
    deadline = utc_at(args.deadline)
    drop_at = utc_at(args.lr_drop_at)
    one_thread_at = utc_at(args.one_thread_at) if args.threads > 1 else None
    log_path = args.out / "train_log.csv" if rank == 0 else Path(os.devnull)
    fields = ["step", "epoch", "total", "hm", "box", "depth"] + \
             [f"hm_{t}" for t in range(6)] + [f"box_{t}" for t in range(6)] + ["lr", "grad_norm", "step_s", "wall_s"]
    new = not log_path.exists() or not args.resume
    logf = open(log_path, "w" if new else "a", newline="")
    wr = csv.DictWriter(logf, fieldnames=fields)
    if new:
        wr.writeheader()
    print(f"{len(ds)} samples, batch {args.batch} × {world} processes, {steps_per_epoch} steps/epoch, planned {total} steps, "
          f"lr milestones {milestones}, threads {torch.get_num_threads()}", flush=True)
    t0 = time.time()
    acc, n_acc = {}, 0
    stop = False
    rng = np.random.default_rng(args.seed)
    while step < total and not stop:
        epoch = step // steps_per_epoch
        order = rng.permutation(len(ds)) if args.shuffle else np.arange(len(ds))
        gb = args.batch * world                          # samples per optimizer step
        start = (step % steps_per_epoch) * gb
        for b0 in range(start, steps_per_epoch * gb, gb):
            if one_thread_at and dt.datetime.now(dt.timezone.utc) >= one_thread_at:
                torch.set_num_threads(1)
                one_thread_at = None
                print(f"step {step}: now {torch.get_num_threads()} thread", flush=True)
            ts = time.time()
            mine = order[b0 + rank * args.batch:b0 + (rank + 1) * args.batch]
            samples = [ds[int(i)] for i in mine]
            losses = train_step(crn, cfg, samples)
            total_loss = sum(losses.values())
            opt.zero_grad(set_to_none=True)
            total_loss.backward()
            if world > 1:
                average_gradients(params, world)
            gn = torch.nn.utils.clip_grad_norm_(crn.parameters(), args.clip)
            opt.step()
            lr = opt.param_groups[0]["lr"]
            sched.step()
            step += 1
            vals = {k: float(v.detach()) for k, v in losses.items()}
            vals["hm"] = sum(vals[f"hm_{t}"] for t in range(6))
            vals["box"] = sum(vals[f"box_{t}"] for t in range(6))
            vals["total"] = float(total_loss)
            if not math.isfinite(vals["total"]):
                raise RuntimeError(f"non-finite loss at step {step}: {vals}")
            for k, v in vals.items():
                acc[k] = acc.get(k, 0.0) + v
            n_acc += 1
            if step % args.log_every == 0 or step == total:
                row = {k: acc[k] / n_acc for k in acc}
                row.update(step=step, epoch=f"{step / steps_per_epoch:.3f}", lr=lr, grad_norm=float(gn),
                           step_s=time.time() - ts, wall_s=time.time() - t0)
                wr.writerow({k: row[k] for k in fields})
                logf.flush()
                print(f"step {step} ep {row['epoch']} total {row['total']:.4f} hm {row['hm']:.4f} "
                      f"box {row['box']:.4f} depth {row['depth']:.4f} lr {lr:.1e} gn {float(gn):.2f} "
                      f"{(time.time() - t0) / max(1, step - (ck['global_step'] if args.resume else 0)):.2f} s/step",
                      flush=True)
                acc, n_acc = {}, 0
            if step % args.ckpt_every == 0 and rank == 0:
                save_ckpt(args.out / f"ckpt_step{step}.pth", wrapper, opt, sched, epoch, step, args)
                plot(log_path, args.out / "loss_curve.png")
            if (args.max_steps and step >= args.max_steps) or step >= total:
                stop = True
            if deadline or drop_at:
                now = dt.datetime.now(dt.timezone.utc)
                flags = torch.tensor([bool(deadline and now >= deadline),
                                      bool(drop_at and now >= drop_at)], dtype=torch.int32)
                if world > 1:
                    torch.distributed.broadcast(flags, 0)  # every rank acts at the same step
                if bool(flags[1]):
                    for g in opt.param_groups:
                        g["lr"] *= 0.1
                    print(f"step {step}: lr ×0.1 (--lr-drop-at)", flush=True)
                    drop_at = None
                if bool(flags[0]):
                    print("deadline reached", flush=True)
                    stop = True
            if stop:
                break
    if rank != 0:
        return
    save_ckpt(args.out / "last.pth", wrapper, opt, sched, step // steps_per_epoch, step, args)
    plot(log_path, args.out / "loss_curve.png")
    print(f"done: {step} steps in {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
