#!/usr/bin/env python3
"""Round trip of the reference's checkpoint format (run by hand; needs the training venv and a
release `crn` binary, see README.md):

    CRN_BIN=$PWD/target/release/crn /work/train-venv/bin/python tools/train/test_export.py

1. `crn dataset` writes a 1-scene, 4-keyframe `tiny` train split into a temporary directory;
2. `train.py` trains 3 steps on it and saves `last.pth` — a PyTorch-Lightning checkpoint
   (`state_dict` with the `model.` prefix, `epoch`, `global_step`, optimizer and scheduler
   states), checked here key by key against the reference layout (CRN-SPEC §9);
3. `export.py` converts it to safetensors: the same names and values as the `.pth` state_dict
   (bit for bit), and loadable into `CRNLightningLike` with `strict=True`;
4. `crn convert --config tiny` folds it into an engine blob without renaming, and `crn run
   --weights` on the exported file gives the same detections as `crn run` on that blob;
5. a bare state_dict `.pth` without the `model.` prefix exports to the same file contents, and
   a mixed-prefix `.pth` is refused.
Exit status 0 when every check holds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import torch
from safetensors.torch import load_file

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from crn_torch.config import find_crn_binary  # noqa: E402


def run(*cmd, **kw):
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    if res.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
    return res.stdout


class ExportRoundTrip(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.dir = Path(cls.tmp.name)
        cls.crn = find_crn_binary()
        cls.data = cls.dir / "data"
        run(cls.crn, "dataset", "--config", "tiny", "--split", "train", "--scenes", "1", "--frames", "4",
            "--out", cls.data)
        cls.run_dir = cls.dir / "run"
        env = dict(os.environ, OMP_NUM_THREADS="1")
        run(sys.executable, HERE / "train.py", "--data", cls.data, "--out", cls.run_dir, "--batch", "1",
            "--max-steps", "3", "--log-every", "1", "--ckpt-every", "1000", "--seed", "0", "--ida", "--bda",
            "--rda", env=env)
        cls.pth = cls.run_dir / "last.pth"

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_checkpoint_has_the_lightning_layout(self):
        ck = torch.load(self.pth, map_location="cpu", weights_only=False)
        for key in ("state_dict", "epoch", "global_step", "optimizer_states", "lr_schedulers"):
            self.assertIn(key, ck)
        self.assertEqual(ck["global_step"], 3)
        sd = ck["state_dict"]
        self.assertTrue(all(k.startswith("model.") for k in sd), "every name has the model. prefix")
        for name in ("model.backbone_img.img_backbone.conv1.weight",
                     "model.backbone_img.img_backbone.bn1.running_var",
                     "model.backbone_img.img_backbone.bn1.num_batches_tracked",
                     "model.fuser.ref_2d", "model.fuser.reduce_conv.0.weight",
                     "model.head.task_heads.0.heatmap.1.bias"):
            self.assertIn(name, sd)

    def test_export_keeps_names_and_values_and_the_engine_reads_it(self):
        out = self.dir / "export.safetensors"
        info = json.loads(run(sys.executable, HERE / "export.py", self.pth, out, "--check-config", "tiny"))
        self.assertEqual(info["global_step"], "3")
        sd = torch.load(self.pth, map_location="cpu", weights_only=False)["state_dict"]
        st = load_file(out)
        self.assertEqual(set(st), set(sd))
        for k, v in sd.items():
            w = st[k]
            if k.endswith("num_batches_tracked"):
                self.assertEqual(int(w), int(v), k)
            else:
                self.assertEqual(w.dtype, torch.float32, k)
                self.assertTrue(torch.equal(w, v.float()), k)
        blob = self.dir / "tiny.blob"
        run(self.crn, "convert", "--config", "tiny", "--weights", out, "--out", blob)
        self.assertGreater(blob.stat().st_size, 100_000)
        frames = ["--inputs", self.data, "--frames", "2"]
        det_a, det_b = self.dir / "a.json", self.dir / "b.json"
        run(self.crn, "run", "--config", "tiny", "--weights", out, *frames, "--detections", det_a)
        run(self.crn, "run", "--config", "tiny", "--weights", blob, *frames, "--detections", det_b)
        a, b = json.loads(det_a.read_text())["results"], json.loads(det_b.read_text())["results"]
        self.assertEqual(a, b, "the exported checkpoint and its converted blob give the same detections")
        self.assertTrue(any(len(v) > 0 for v in a.values()))

    def test_bare_state_dicts_with_and_without_prefix(self):
        sd = torch.load(self.pth, map_location="cpu", weights_only=False)["state_dict"]
        bare = {k[len("model."):]: v for k, v in sd.items()}
        p = self.dir / "bare.pth"
        torch.save(bare, p)
        out = self.dir / "bare.safetensors"
        run(sys.executable, HERE / "export.py", p, out)
        ref = self.dir / "ref.safetensors"
        run(sys.executable, HERE / "export.py", self.pth, ref)
        a, b = load_file(out), load_file(ref)
        self.assertEqual(set(a), set(b))
        self.assertTrue(all(torch.equal(a[k], b[k]) for k in a))
        mixed = dict(bare)
        mixed["model.extra.weight"] = torch.zeros(1)
        pm = self.dir / "mixed.pth"
        torch.save(mixed, pm)
        res = subprocess.run([sys.executable, str(HERE / "export.py"), str(pm), str(self.dir / "m.safetensors")],
                             capture_output=True, text=True)
        self.assertNotEqual(res.returncode, 0)
        self.assertIn("mixed names", res.stderr)


if __name__ == "__main__":
    unittest.main(verbosity=2)
