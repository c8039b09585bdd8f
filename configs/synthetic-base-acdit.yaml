# DR-NWM's AC-DiT fine-tuned from the base world model (configs/synthetic-base-cdit.yaml): the paper's
# recipe (new modules from scratch, zero-initialised gates) with the base model's settings (x0
# prediction, concatenation, scales), chunks of K = 3 with the future anchor 4 frames ahead.
# A first measurement only (docs/training.md, "AC-DiT from the base model"); issue 14 has the rest.
#
#   drnwm train --config configs/synthetic-base-acdit.yaml
data:
  root: data/arcs-64
  split: train
  context_size: 4
  num_workers: 1
model:
  arch: CDiT-tiny
  hidden_size: 192
  depth: 6
  num_heads: 6
  patch_size: 2
  concat_context: true
  rel_t_scale: 1.0
  action_scale: 100.0
  use_future: true
  use_mask: true
  use_chunk_attn: true
tokenizer:
  name: pixel
  space_to_depth: 4
diffusion:
  num_timesteps: 1000
  prediction: x0
  loss_weighting: none
optim:
  lr: 3.0e-4
  warmup_steps: 50
  grad_clip: 1.0
  ema_decay: 0.999
  new_params_lr_mult: 1.0
train:
  out_dir: runs/synthetic-base-acdit
  seed: 0
  steps: 1500
  batch_size: 32
  ckpt_every: 250
  log_every: 25
  preview_every: 0
  threads: 2
masks:
  source: poses
  variant: point
  alpha: 0.6
  tau_temp: 0.5
  n_min: 16
  n_sat: 64
  tau_rel: 0.1
  # 64 px: KLT on frames enlarged 4x leaves ~70% of triplets ungated, SIFT at 1x 0% (docs/masks.md)
  matcher: klt
  match_upscale: 4
recipe:
  name: acdit
  init: src/drnwm/assets/checkpoints/synthetic-base-cdit
  init_which: ema
  chunk_size: 3
  chunk_fraction: 0.5
  max_jump: 16
  anchor_interval: 4
