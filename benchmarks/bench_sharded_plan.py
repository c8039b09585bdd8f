"""Wall time of the 20-case planning table (docs/results.md, Table 4) on two cores: one process with
2 torch threads vs `torchrun --nproc_per_node 2` (2 ranks x 1 thread, each planning 10 cases).

    python benchmarks/bench_sharded_plan.py --checkpoint runs/export/s21-acdit-uniform-long --mode anchor
    python benchmarks/bench_sharded_plan.py --tiny     # a random-weight model on a tiny world: checks the script

Both arms run pinned to the same two cores (`taskset -c`), so a rank's default thread count
(cores // world_size, `drnwm.utils.distributed`) is 1. Each arm runs `--repeats` times, alternating
arms so a change in the machine's load hits both; the script prints every time and each arm's
median. Run it on an idle machine: the times are meaningless beside other jobs.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# the 20-case table of docs/results.md (without --checkpoint / --mode / --out)
TABLE4 = ["--data", "data/arcs-64-rollout", "--cases", "20", "--horizon", "8", "--iterations", "2", "--cost", "pixel",
          "--steps", "10", "--seed", "0"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def arm_command(ranks: int, plan_args: list[str]) -> tuple[list[str], dict]:
    """The command line and environment of one arm: 1 process x 2 threads, or 2 ranks x 1 thread."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    if ranks == 1:
        env["OMP_NUM_THREADS"] = "2"
        return [sys.executable, "-m", "drnwm.cli", "plan", *plan_args], env
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    env["OMP_NUM_THREADS"] = "1"  # torchrun's own default; each rank then sets cores // world_size = 1
    return [torchrun, "--nproc_per_node", str(ranks), "--master_addr", "127.0.0.1", "--master_port",
            str(_free_port()), "-m", "drnwm.cli", "plan", *plan_args], env


def time_arm(ranks: int, plan_args: list[str], out: Path, cores: str) -> float:
    cmd, env = arm_command(ranks, [*plan_args, "--out", str(out)])
    cmd = ["taskset", "-c", cores, *cmd] if shutil.which("taskset") else cmd
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{(r.stdout + r.stderr)[-3000:]}")
    return wall


def tiny_world(folder: Path) -> list[str]:
    """A 4-trajectory synthetic world and a random-weight AC-DiT: the plan arguments for it."""
    from drnwm.models import ACDiT, ACDiTConfig, cdit_config, save_pretrained
    from drnwm.synthetic import generate_dataset

    generate_dataset(folder / "data", trajectories=4, frames=72, size=32, seed=0, test_fraction=0.75, progress=False)
    cfg = cdit_config("CDiT-micro", input_size=32, in_channels=3, patch_size=8)
    save_pretrained(ACDiT(ACDiTConfig(cdit=cfg)), folder / "ckpt",
                    extra_config={"tokenizer": {"name": "pixel"}, "image_size": 32})
    return ["--checkpoint", str(folder / "ckpt"), "--data", str(folder / "data"), "--cases", "2", "--iterations", "1",
            "--mode", "final", "--cost", "pixel", "--steps", "1"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="runs/export/s21-acdit-uniform-long")
    ap.add_argument("--mode", default="anchor", help="the plan's --mode (the table's rows: ar, anchor)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cores", default="0,1", help="the two cores both arms run on (taskset -c)")
    ap.add_argument("--tiny", action="store_true", help="a tiny random-weight world instead of the table's")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plan_args = (tiny_world(tmp) if args.tiny
                     else [*TABLE4, "--checkpoint", args.checkpoint, "--mode", args.mode])
        times: dict[str, list[float]] = {"1 process x 2 threads": [], "2 ranks x 1 thread": []}
        for i in range(args.repeats):
            for name, ranks in (("1 process x 2 threads", 1), ("2 ranks x 1 thread", 2)):
                wall = time_arm(ranks, plan_args, tmp / f"plan-{ranks}-{i}", args.cores)
                times[name].append(wall)
                print(f"{name}: run {i + 1}/{args.repeats}: {wall:.1f} s", flush=True)
    med = {name: statistics.median(ts) for name, ts in times.items()}
    for name, m in med.items():
        print(f"{name}: median {m:.1f} s over {len(times[name])} runs ({', '.join(f'{t:.1f}' for t in times[name])})")
    one, two = med.values()
    print(f"2 ranks / 1 process: {two / one:.2f}x the wall time (speed-up {one / two:.2f}x)")


if __name__ == "__main__":
    main()
