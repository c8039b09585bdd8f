"""`torchrun --nproc_per_node 2 -m drnwm.cli eval | plan` on CPU (gloo): each rank takes a block of
the cases, rank 0 writes the one output folder, and what it writes is byte for byte what one process
writes with the same seeds and the same threads per process (timing and provenance fields aside)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drnwm.utils.distributed import Ranks, available_cores

REPO = Path(__file__).resolve().parents[1]
SIZE = 32
# what differs between two runs of the same evaluation: timing, the code version, the output path
VOLATILE = {"wall_s", "model_wall_s", "code", "out", "_path"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    # the threads of one rank of two (`drnwm.utils.distributed`): bit-identical floats need equal threads
    return {**os.environ, "OMP_NUM_THREADS": str(max(1, available_cores() // 2))}


def _drnwm(args: list[str], ranks: int = 1) -> None:
    if ranks == 1:
        cmd = [sys.executable, "-m", "drnwm.cli", *args]
    else:
        torchrun = Path(sys.executable).with_name("torchrun")
        if not torchrun.exists():
            pytest.skip("torchrun is not installed next to the interpreter")
        cmd = [str(torchrun), "--nproc_per_node", str(ranks), "--master_addr", "127.0.0.1", "--master_port",
               str(_free_port()), "-m", "drnwm.cli", *args]
    r = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]


def _stable(obj):
    """obj without the fields that differ between two runs of the same evaluation."""
    if isinstance(obj, dict):
        return {k: _stable(v) for k, v in obj.items() if k not in VOLATILE and "wall" not in k}
    if isinstance(obj, list):
        return [_stable(v) for v in obj]
    return obj


def _same_json(a: Path, b: Path) -> None:
    ja, jb = (json.dumps(_stable(json.loads(p.read_text())), sort_keys=True) for p in (a, b))
    assert ja == jb, f"{a} and {b} differ"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny synthetic world and a random-weight CDiT checkpoint at its image size."""
    from drnwm.models import ACDiT, ACDiTConfig, cdit_config, save_pretrained
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("distworld")
    generate_dataset(root / "data", trajectories=4, frames=72, size=SIZE, seed=0, test_fraction=0.75, progress=False)
    cfg = cdit_config("CDiT-micro", input_size=SIZE, in_channels=3, patch_size=8)
    save_pretrained(ACDiT(ACDiTConfig(cdit=cfg)), root / "ckpt",
                    extra_config={"tokenizer": {"name": "pixel"}, "image_size": SIZE})
    return root


def test_shard_blocks_cover_the_cases_in_order():
    for n in range(7):
        blocks = [Ranks(rank=r, world_size=3).shard(n) for r in range(3)]
        assert [i for b in blocks for i in range(n)[b]] == list(range(n))
        assert max(b.stop - b.start for b in blocks) - min(b.stop - b.start for b in blocks) <= 1
        assert n == 0 or blocks[0].start == 0 and blocks[0].stop > 0  # rank 0 holds the first case


@pytest.mark.parametrize("sampler, extra", [("ddim", ["--protocol", "time,rollout", "--no-geometric", "--no-flow"]),
                                            ("ddpm", ["--protocol", "rollout", "--no-fid", "--no-geometric"])])
def test_eval_on_two_ranks_writes_what_one_process_writes(world, tmp_path, sampler, extra):
    """3 cases over 2 ranks (blocks of 2 and 1): per-case metrics, FID / KID over the set, the
    copy-last and oracle rows with their paired bootstrap CIs, strips and frames."""
    args = ["eval", "--checkpoint", str(world / "ckpt"), "--data", str(world / "data"), "--sampler", sampler,
            "--steps", "2", "--seeds", "0,1", "--horizons", "0.5,1", "--cases", "3", "--bootstrap", "100",
            "--save-frames", *extra]
    _drnwm([*args, "--out", str(tmp_path / "one")])
    _drnwm([*args, "--out", str(tmp_path / "two")], ranks=2)
    _same_json(tmp_path / "one" / "results.json", tmp_path / "two" / "results.json")
    res = json.loads((tmp_path / "two" / "results.json").read_text())
    assert res["protocols"]["rollout"]["n_cases"] == 3 and "copy_last" in res["protocols"]["rollout"]["paired"]
    if sampler == "ddim":
        assert "mean" in res["protocols"]["time"]["perceptual"]["1"]["fid"]  # computed over all 3 cases
    for name in ("strips.npz", *(f"frames_{p}.npz" for p in res["protocols"])):
        a, b = np.load(tmp_path / "one" / name), np.load(tmp_path / "two" / name)
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}: {k}")
    assert (tmp_path / "two" / "report" / "report.html").is_file()


def test_plan_on_two_ranks_writes_what_one_process_writes(world, tmp_path):
    args = ["plan", "--checkpoint", str(world / "ckpt"), "--data", str(world / "data"), "--steps", "2",
            "--cases", "3", "--iterations", "1", "--mode", "final", "--cost", "pixel"]
    _drnwm([*args, "--out", str(tmp_path / "one")])
    _drnwm([*args, "--out", str(tmp_path / "two")], ranks=2)
    one = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert one == sorted(p.name for p in (tmp_path / "two").iterdir())
    assert sum(n.startswith("case_") for n in one) == 3
    for name in one:
        if name.endswith(".json"):
            _same_json(tmp_path / "one" / name, tmp_path / "two" / name)
