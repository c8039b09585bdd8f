"""Benchmark harness: `python benchmarks/run.py [NAME ...] [--quick] [--out DIR]`.

Each `benchmarks/bench_<name>.py` defines `run(quick: bool) -> list[dict]`; every dict is one row
with at least `metric`, `value`, `unit` (and any extra columns, e.g. `config`, `notes`).
The harness prints one table per benchmark and writes `<out>/<name>.json` (atomically) with the
rows plus the machine it ran on. Benchmarks are measurements, never tests: they do not assert.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))

from drnwm.utils.io import atomic_write_json  # noqa: E402


def discover() -> dict[str, Path]:
    return {p.stem[len("bench_"):]: p for p in sorted(HERE.glob("bench_*.py"))}


def machine_info() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        import torch

        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads(),
                    cuda=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)
    except ImportError:
        pass
    return info


def print_table(name: str, rows: list[dict]) -> None:
    if not rows:
        print(f"[{name}] no rows")
        return
    cols = list(dict.fromkeys(k for r in rows for k in r))
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    widths = {c: max(len(c), *(len(fmt(r.get(c, ""))) for r in rows)) for c in cols}
    print(f"\n== {name} ==")
    print("  ".join(c.ljust(widths[c]) for c in cols))
    print("  ".join("-" * widths[c] for c in cols))
    for r in rows:
        print("  ".join(fmt(r.get(c, "")).ljust(widths[c]) for c in cols))


def main() -> int:
    available = discover()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help=f"benchmarks to run (default: all): {', '.join(available)}")
    ap.add_argument("--quick", action="store_true", help="smaller sizes / fewer repeats")
    ap.add_argument("--out", default=str(HERE / "results"), help="folder for the JSON results")
    args = ap.parse_args()
    unknown = [n for n in args.names if n not in available]
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; available: {sorted(available)}")
    for name in args.names or list(available):
        spec = importlib.util.spec_from_file_location(f"bench_{name}", available[name])
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        t0 = time.time()
        rows = module.run(quick=args.quick)
        print_table(name, rows)
        out = Path(args.out) / f"{name}.json"
        atomic_write_json(out, {"benchmark": name, "quick": args.quick, "wall_s": time.time() - t0,
                                "machine": machine_info(), "rows": rows})
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
