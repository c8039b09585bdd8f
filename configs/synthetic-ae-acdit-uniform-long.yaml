# The second stage of configs/synthetic-ae-acdit-uniform.yaml (session 21): the shipped
# synthetic-ae-acdit-uniform (raw weights) continued 240 more AC-DiT steps with the same recipe (a fresh
# AdamW, 10-step warm-up, lr constant, decayed linearly over the last 60 steps), 480 AC-DiT steps in all.
# The lever tested: that AC-DiT's anchor gap was still rising at step 240 (1.018x at step 50, 1.035x at 240).
# Its equal-compute CDiT is configs/synthetic-ae-cdit-uniform-cont2.yaml.
#   drnwm train --config configs/synthetic-ae-acdit-uniform-long.yaml
data:
  root: data/arcs-64
  latent_cache: data/arcs-64/latents-ae
  split: train
  context_size: 4
  num_workers: 0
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
  use_mask: false
  init_new_from_pretrained: true
  concat_future: true
  use_chunk_attn: true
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
  decay_steps: 60
  grad_clip: 1.0
  ema_decay: 0.999
  new_params_lr_mult: 10.0
train:
  out_dir: runs/ae-acdit-uniform-long
  seed: 0
  steps: 240
  diag_every: 50
  diag_samples: 96
  batch_size: 32
  ckpt_every: 10
  log_every: 25
  preview_every: 0
  threads: 1
masks:
  source: none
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
  init: src/drnwm/assets/checkpoints/synthetic-ae-acdit-uniform
  init_which: model
  chunk_size: 3
  chunk_fraction: 0.9
  max_jump: 16
  anchor_interval: 4
