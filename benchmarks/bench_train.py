"""Training throughput: samples/s of the two tiny recipes (the shipped configs, on a 64 px tiny
dataset), and the wall time of one step of the paper recipe (configs/paper/recon.yaml) with a tiny
stand-in model / tokenizer / dataset / NWM checkpoint.

    python benchmarks/run.py train [--quick]

samples/s is measured by the trainer itself (metrics.jsonl) over the steps after the first log
interval, so model building and the first (slow) step are not counted. On a shared CPU the numbers
move with the load of the other processes: compare rows of the same run only.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))


def _overrides(data: Path, out: Path, steps: int, log_every: int, **extra) -> list[str]:
    ov = {"data.root": data, "train.out_dir": out, "train.steps": steps, "train.ckpt_every": 10**9,
          "train.log_every": log_every, "train.preview_every": 0, "train.tensorboard": "false",
          "train.threads": 2, "data.latent_cache": "null", **extra}
    return [f"{k}={v}" for k, v in ov.items()]


def _steady_samples_per_s(out: Path) -> float:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return rows[-1]["samples_per_s"]


def run(quick: bool) -> list[dict]:
    from drnwm.data.testing import make_tiny_dataset
    from drnwm.models import CDiT, cdit_config
    from drnwm.train import load_config, train

    rows = []
    steps, log_every = (6, 3) if quick else (20, 10)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        names = make_tiny_dataset(tmp / "ds64", n_traj=3, length=100, size=(64, 64), seed=0)
        make_tiny_dataset(tmp / "ds64", n_traj=3, length=100, size=(64, 64), seed=0, splits={"train": names})
        for name in ("synthetic-tiny-cdit", "synthetic-tiny-acdit"):
            extra = {}
            if name.endswith("acdit"):
                extra = {"recipe.init": tmp / "synthetic-tiny-cdit" / "checkpoint.pt"}
            cfg = load_config(REPO / "configs" / f"{name}.yaml",
                              _overrides(tmp / "ds64", tmp / name, steps, log_every, **extra))
            if name.endswith("cdit"):
                cfg.train.ckpt_every = steps  # the acdit row fine-tunes this checkpoint
            t0 = time.perf_counter()
            train(cfg)
            wall = time.perf_counter() - t0
            rows.append({"metric": "samples_per_s", "value": _steady_samples_per_s(tmp / name), "unit": "samples/s",
                         "config": name, "notes": f"batch {cfg.train.batch_size}, 64 px, {steps} steps, "
                                                  f"{torch.get_num_threads()} threads, wall {wall:.1f} s"})

        # one step of the paper recipe with a tiny stand-in
        names = make_tiny_dataset(tmp / "ds16", n_traj=3, length=40, size=(16, 16), seed=0)
        make_tiny_dataset(tmp / "ds16", n_traj=3, length=40, size=(16, 16), seed=0, splits={"train": names})
        cdit = CDiT(cdit_config("CDiT-micro", input_size=8, in_channels=12))
        nwm = tmp / "nwm.pth.tar"
        torch.save({"model": cdit.state_dict(), "ema": cdit.state_dict()}, nwm)
        stand_in = {"model.arch": "CDiT-micro", "tokenizer.name": "pixel", "tokenizer.space_to_depth": 2,
                    "tokenizer.path": "null", "data.name": "null", "data.splits_dir": "null", "data.image_size": 16,
                    "data.num_workers": 0, "recipe.init": nwm, "masks.source": "poses", "recipe.max_jump": 8,
                    "train.bf16": "false", "train.device": "cpu"}
        cfg = load_config(REPO / "configs" / "paper" / "recon.yaml", _overrides(tmp / "ds16", tmp / "recon", 1, 1, **stand_in))
        t0 = time.perf_counter()
        train(cfg)
        rows.append({"metric": "paper_recipe_one_step_wall", "value": time.perf_counter() - t0, "unit": "s",
                     "config": "recon (tiny stand-in)",
                     "notes": "build + 1 step, batch 4, CDiT-micro, 16 px pixel tokenizer"})
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    for row in run(ap.parse_args().quick):
        print(row)
