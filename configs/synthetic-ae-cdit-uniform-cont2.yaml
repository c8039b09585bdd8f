# The base CDiT shipped as synthetic-ae-cdit-uniform-cont2 (src/drnwm/assets/checkpoints/): NWM's
# CDiT at CPU scale on the synthetic world's 8 x 16 x 16 autoencoder latents, x0 prediction with the
# unweighted loss, one goal per sample drawn from the offsets a rollout asks for (goal_offsets
# mixed). This run continues the shipped synthetic-ae-cdit-uniform-cont (raw weights) for 1,000 steps:
# a fresh AdamW, 10 warm-up steps, lr 3e-4 constant, then decayed linearly to 0 over the last 250.
# It is the equal-compute CDiT of configs/synthetic-ae-acdit-uniform-long.yaml (1,000 CDiT steps take
# the wall time of its 240 AC-DiT steps). The other starts and budgets of this recipe are override
# lines on this file: docs/experiments/recipes.md.
#
#   drnwm world generate --out data/arcs-64 --trajectories 240 --frames 100 --size 64 --seed 0 --profile arcs
#   drnwm tokenizer train --data data/arcs-64 --out runs/tokenizer-arcs-64 --steps 1200 --lr 2e-3 --threads 2
#   drnwm data encode data/arcs-64 --tokenizer autoencoder --vae-path runs/tokenizer-arcs-64 --out data/arcs-64/latents-ae
#   drnwm train --config configs/synthetic-ae-cdit-uniform-cont2.yaml
#   drnwm train export runs/ae-cdit-uniform-cont2/checkpoints/step_0001000.pt OUT_DIR --dtype fp16 --weights model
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
