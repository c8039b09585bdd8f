#!/usr/bin/env bash
# One-shot GPU run of the fast-inference benchmark, for a session lent a device machine.
#
# That machine has PyTorch, safetensors, typer, tqdm, numpy, Pillow but not diffusers (the samplers'
# schedulers). Once, here, in the repo root (.whl is ignored by git):
#   mkdir -p .git/info && echo /.whl/ >> .git/info/exclude
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#       --platform manylinux_2_28_x86_64 -d .whl diffusers==0.42.1 importlib_metadata
# Then through the device tool: run(command="bash benchmarks/gpu_check.sh", carry=[".whl"], timeout_s=480)
# (about 3-5 minutes: S/2 steps fp32 / bf16 eager / bf16 compiled, the AC-DiT chunk ratio, the tiny
# rollout and the fp32-vs-fast PSNR; results come back as $OUT/gpu/inference.json).
source benchmarks/gpu_env.sh
python3 - <<'PY'
import torch
assert torch.cuda.is_available(), "no CUDA device visible"
print("torch", torch.__version__, "|", torch.cuda.get_device_name(), "| bf16", torch.cuda.is_bf16_supported())
import diffusers  # noqa: F401  (fails here with a clear ImportError if .whl was not carried)
PY
nvidia-smi --query-gpu=name,clocks.sm,clocks.mem,memory.used --format=csv || true
out="${OUT:-benchmarks/results}/gpu"
DRNWM_BENCH_DEVICE=cuda python3 benchmarks/run.py inference --out "$out"
