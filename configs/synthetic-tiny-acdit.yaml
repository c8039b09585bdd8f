# Tiny AC-DiT fine-tuned from the tiny CDiT on the synthetic world (DR-NWM's recipe at CPU scale):
# a 50/50 mixture of anchor samples (one jump of 1..64 frames, no future anchor) and chunk samples
# (K = 3 goals, past context, future anchor 4 frames after the chunk start, forward and inverse
# actions), epipolar masks computed on the fly from the poses (the world's odometry is exact).
# Same lr as the base run, so the equal-compute CDiT continuation differs only in model and data.
#
#   drnwm train --config configs/synthetic-tiny-acdit.yaml \
#       recipe.init=runs/synthetic-tiny-cdit/checkpoint.pt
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
  use_future: true
  use_mask: true
  use_chunk_attn: true
tokenizer:
  name: pixel
  space_to_depth: 4
diffusion:
  num_timesteps: 1000
optim:
  lr: 3.0e-4
  warmup_steps: 20
  grad_clip: 1.0
  ema_decay: 0.995
  # lr multiplier of the new, zero-gated AC-DiT modules (1 = the paper). At this run length they
  # barely move either way (docs/training.md, "Shipped checkpoints").
  new_params_lr_mult: 1.0
train:
  out_dir: runs/synthetic-tiny-acdit
  seed: 0
  steps: 200
  batch_size: 4
  ckpt_every: 50
  log_every: 20
  preview_every: 50
  threads: 2
masks:
  source: poses
  variant: point
  alpha: 0.6
  tau_temp: 0.5
  n_min: 16
  n_sat: 64
  tau_rel: 0.1
recipe:
  name: acdit
  init: runs/synthetic-tiny-cdit/checkpoint.pt
  init_which: ema
  chunk_size: 3
  chunk_fraction: 0.5
  max_jump: 64
