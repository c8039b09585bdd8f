#!/usr/bin/env bash
# One-shot GPU training of a larger base world model, for a session lent a device machine (nothing
# depends on it). Renders the training world there (same world seed, profile and trajectory seeds as
# configs/synthetic-base-cdit.yaml's data), then trains a wider / deeper CDiT for at most ~8 minutes
# of wall time (train.steps is set so; the trainer checkpoints every 250 steps, so a cut run still
# leaves a usable checkpoint) and exports it.
#
# Set-up as in benchmarks/gpu_check.sh's header (diffusers wheel into .whl, carried). Then:
#   run(command="bash scripts/gpu_train_base.sh", carry=[".whl"], timeout_s=560)
# The checkpoint comes back under $OUT/base-gpu/ (export/ = the inference folder; metrics.jsonl =
# the curve and the held-out conditioning diagnostics). Ship it as an extra model with its metrics
# (drnwm eval on the CPU, as for the shipped base model).
source benchmarks/gpu_env.sh
out="${OUT:-runs}/base-gpu"
data=/tmp/arcs-64
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device visible'; print(torch.cuda.get_device_name())"
# 240 trajectories x 100 frames, as the CPU model's data (about 2-4 min of rendering on one core;
# 4 processes render disjoint trajectory ranges would be faster, but one call keeps it bit-identical)
python3 -m drnwm.cli world generate --out "$data" --trajectories 240 --frames 100 --size 64 --seed 0 \
    --profile arcs --no-progress
timeout 480 python3 -m drnwm.cli train --config configs/synthetic-base-cdit.yaml data.root="$data" \
    train.out_dir="$out" train.device=cuda train.threads=0 model.hidden_size=384 model.depth=12 \
    model.num_heads=6 train.batch_size=128 train.steps=4000 data.num_workers=8 || echo "training stopped (time limit?)"
python3 -m drnwm.cli train export "$out/checkpoint.pt" "$out/export" --dtype fp16
