# Tiny CDiT trained from scratch on the synthetic world: NWM's recipe (one-shot goals in [-64, 64],
# 4 goals per sample) at CPU scale. 64 x 64 frames, pixel tokenizer with 4 x 4 space-to-depth
# (48 x 16 x 16 latents), CDiT-tiny at width 64 with patch 1 (16 x 16 = 256 tokens per frame).
#
#   drnwm world generate --out data/synthetic-64 --trajectories 48 --frames 100 --size 64 --seed 0
#   drnwm train --config configs/synthetic-tiny-cdit.yaml
#   drnwm train export runs/synthetic-tiny-cdit/checkpoint.pt OUT_DIR --dtype fp16
data:
  root: data/synthetic-64
  split: train
  context_size: 4
model:
  arch: CDiT-tiny
  # 64 tokens of 192 values at width 64 cannot even carry the frame through (the loss stalls);
  # patch 1 gives 16 x 16 = 256 tokens of 48 values (0.6 M parameters).
  hidden_size: 64
  patch_size: 1
tokenizer:
  name: pixel
  space_to_depth: 4
diffusion:
  num_timesteps: 1000
optim:
  lr: 3.0e-4
  warmup_steps: 50
  grad_clip: 1.0
  # A run of ~10^3 steps: NWM's 0.9999 would average over 10^4 steps (the EMA would stay near
  # the random init); 0.995 averages over the last ~200.
  ema_decay: 0.995
train:
  out_dir: runs/synthetic-tiny-cdit
  seed: 0
  steps: 800
  batch_size: 4
  ckpt_every: 100
  log_every: 20
  preview_every: 100
  threads: 2
recipe:
  name: cdit
  goals_per_sample: 4
  goal_range: 64
