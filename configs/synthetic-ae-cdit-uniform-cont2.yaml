# The equal-compute CDiT of configs/synthetic-ae-acdit-uniform-long.yaml (session 21): the shipped
# synthetic-ae-cdit-uniform-cont (raw weights) continued 1,000 more CDiT steps with the same recipe and
# schedule shape as configs/synthetic-ae-cdit-uniform-cont.yaml (2,000 continuation steps in all).
#   drnwm train --config configs/synthetic-ae-cdit-uniform-cont2.yaml
data:
  root: data/arcs-64
  latent_cache: data/arcs-64/latents-ae
  split: train
  context_size: 4
  num_workers: 0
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
  warmup_steps: 10
  decay_steps: 250
  grad_clip: 1.0
  ema_decay: 0.999
train:
  out_dir: runs/ae-cdit-uniform-cont2
  seed: 0
  steps: 1000
  batch_size: 32
  ckpt_every: 50
  log_every: 25
  diag_every: 250
  diag_samples: 128
  preview_every: 0
  threads: 1
recipe:
  name: cdit
  init: src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform-cont
  init_which: model
  goals_per_sample: 1
  goal_range: 64
  goal_offsets: mixed
  short_goal_max: 4
  short_goal_share: 0.4
  anchor_interval: 4
  anchor_goal_share: 0.4
  end_margin: 16
