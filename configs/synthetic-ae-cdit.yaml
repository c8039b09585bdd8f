# The base world model on the autoencoder tokenizer (issue 13): synthetic-base-cdit's transformer,
# recipe and budget, on 8 x 16 x 16 autoencoder latents instead of 48 x 16 x 16 pixels.
# Why and the comparison: docs/training.md ("Base world model: the autoencoder tokenizer").
#
#   drnwm world generate --out data/arcs-64 --trajectories 240 --frames 100 --size 64 --seed 0 --profile arcs
#   drnwm tokenizer train --data data/arcs-64 --out runs/tokenizer-arcs-64 --steps 2000
#   drnwm data encode data/arcs-64 --tokenizer autoencoder --vae-path runs/tokenizer-arcs-64 --out data/arcs-64/latents-ae
#   drnwm train --config configs/synthetic-ae-cdit.yaml
#   drnwm train export runs/synthetic-ae-cdit/checkpoint.pt OUT_DIR --dtype fp32
data:
  root: data/arcs-64
  latent_cache: data/arcs-64/latents-ae
  split: train
  context_size: 4
model:
  arch: CDiT-tiny
  # 64 px -> 8 x 16 x 16 autoencoder latents, patch 2 -> 8 x 8 = 64 tokens of 32 values
  hidden_size: 192
  depth: 6
  num_heads: 6
  patch_size: 2
  # conditioning by concatenation (a deviation from CDiT, docs/models.md), finer rel_t and action
  # features: the comparisons in docs/training.md ("Base world model") decided these
  concat_context: true
  rel_t_scale: 1.0
  action_scale: 100.0
tokenizer:
  name: autoencoder
  path: runs/tokenizer-arcs-64
  sample: false
diffusion:
  num_timesteps: 1000
  prediction: x0
  loss_weighting: none
optim:
  lr: 3.0e-4
  warmup_steps: 200
  grad_clip: 1.0
  ema_decay: 0.999
train:
  out_dir: runs/synthetic-ae-cdit
  seed: 0
  steps: 7000
  batch_size: 32
  ckpt_every: 250
  log_every: 25
  diag_every: 250
  diag_samples: 128
  preview_every: 500
  threads: 2
recipe:
  name: cdit
  goals_per_sample: 1
  goal_range: 64
  goal_offsets: mixed
  short_goal_max: 4
  short_goal_share: 0.4
  anchor_interval: 4
  anchor_goal_share: 0.4
  end_margin: 16
