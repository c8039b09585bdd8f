"""torchrun --nproc_per_node 2 on CPU (gloo): trains, the replicas stay identical, and the result
matches one process with the same global batch (same samples, same per-sample noise) to float
tolerance (only the order of the gradient reduction differs)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_train_common import REPO, nwm_like_init, restrict_mask_cache, tiny_dataset, tiny_overrides

from drnwm.train.checkpoint import load_checkpoint

CFG = str(REPO / "configs" / "synthetic-tiny-cdit.yaml")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(args: list[str]) -> subprocess.CompletedProcess:
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip("torchrun is not installed next to the interpreter")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(torchrun), "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           "-m", "drnwm.cli", "train", "--config", CFG, *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def test_ddp_two_ranks_match_one_process(tmp_path):
    """AC-DiT recipe (anchor + chunk mixture, unused-parameter handling, restrictive epipolar masks)."""
    from drnwm.masks.cache import build_cache
    from drnwm.masks.epipolar import MaskConfig
    from drnwm.train import load_config, train

    data = tiny_dataset(tmp_path / "ds")
    extra = {"train.steps": 3, "train.ckpt_every": 3, "train.batch_size": 4}
    # At 16 px every triplet is gated (all-open masks), so the masks come from a cache rewritten to
    # identity masks, and the init has non-zero adaLN weights so that they change the result
    # (test_train_recipes.test_acdit_with_a_mask_cache shows both).
    cache = build_cache(data, tmp_path / "masks", source="poses", cfg=MaskConfig(image_size=(16, 16), grid=(4, 4)),
                        workers=1, progress=False)
    extra.update({"recipe.name": "acdit", "recipe.init": nwm_like_init(tmp_path / "init.pth.tar"),
                  "masks.source": "cache", "masks.cache": restrict_mask_cache(cache, tmp_path / "restricted")})
    r = _torchrun(tiny_overrides(data, tmp_path / "ddp", **extra))
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    replicas = json.loads((tmp_path / "ddp" / "ddp_replicas.json").read_text())
    assert replicas["world_size"] == 2 and len(set(replicas["digests"])) == 1  # identical weights on both ranks
    train(load_config(CFG, tiny_overrides(data, tmp_path / "one", **extra)))
    a, b = load_checkpoint(tmp_path / "ddp" / "checkpoint.pt"), load_checkpoint(tmp_path / "one" / "checkpoint.pt")
    assert a["world_size"] == 2 and b["world_size"] == 1 and a["step"] == b["step"] == 3
    assert len(a["rng"]) == 2  # every rank's RNG state is in the checkpoint
    torch.testing.assert_close(torch.tensor(a["history"]), torch.tensor(b["history"]), rtol=1e-4, atol=1e-5)
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-4, atol=1e-5, msg=k)
    # it trained: the new, zero-initialised gates of AC-DiT moved away from zero
    g_fut, g_chunk = (float(b["model"][f"blocks.0.{k}"].abs().mean()) for k in ("gate_fut", "gate_chunk"))
    print(f"after 3 steps: mean |gate_fut| {g_fut:.3g}, |gate_chunk| {g_chunk:.3g}")
    assert g_fut > 2e-4 and g_chunk > 2e-4  # measured 9.7e-4 / 8.1e-4 after 3 steps at lr 1e-3 (~4x margin)
