# The base world model shipped as synthetic-base-cdit (src/drnwm/assets/checkpoints/): a CDiT that
# predicts the synthetic world's next frames from its context and actions at CPU scale, on pixels
# (the pixel tokenizer with 4 x 4 space-to-depth), x0 prediction, mixed goal offsets. The choices
# and the comparisons behind them: docs/training.md ("Base world model"). The shipped weights are
# the EMA at step 5,500 (train.steps only bounds the loop: the lr is constant after the warm-up).
#
#   drnwm world generate --out data/arcs-64 --trajectories 240 --frames 100 --size 64 --seed 0 --profile arcs
#   drnwm train --config configs/synthetic-base-cdit.yaml
#   drnwm train export runs/synthetic-base-cdit/checkpoints/step_0005500.pt OUT_DIR --dtype fp16
data:
  root: data/arcs-64
  split: train
  context_size: 4
  num_workers: 1
model:
  arch: CDiT-tiny
  # 64 px -> 16 x 16 x 48 pixel latents (space-to-depth 4), patch 2 -> 8 x 8 = 64 tokens of 192 values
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
  name: pixel
  space_to_depth: 4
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
  out_dir: runs/synthetic-base-cdit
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
