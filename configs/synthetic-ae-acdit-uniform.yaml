# DR-NWM's AC-DiT on the best base model, synthetic-ae-cdit-uniform (session 20): the recipe of
# configs/synthetic-ae-acdit-msnr.yaml (that of synthetic-ae-acdit-wsd-d60: FA initialised from the past
# cross-attention, new modules at 10x lr, 90% chunk samples, the anchor also by concatenation, no masks;
# the unweighted x0 loss the base was trained with; lr constant after a 10-step warm-up, decayed
# linearly to 0 over the last 60 of 240 steps), branched from the shipped synthetic-ae-cdit-uniform (its
# raw weights). Its equal-compute CDiT is configs/synthetic-ae-cdit-uniform-cont.yaml (the same start,
# 1,000 CDiT steps = the same wall time on 1 thread, the same schedule shape).
#   drnwm train --config configs/synthetic-ae-acdit-uniform.yaml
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
  out_dir: runs/ae-acdit-uniform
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
  init: src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform
  init_which: model
  chunk_size: 3
  chunk_fraction: 0.9
  max_jump: 16
  anchor_interval: 4
