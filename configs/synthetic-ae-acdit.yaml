# DR-NWM's AC-DiT fine-tuned from the autoencoder-latent base model (configs/synthetic-ae-cdit.yaml)
# at a snapshot of its run, so the base run's own continuation is the equal-compute CDiT baseline.
# This file is the variant the gate dynamics favour (docs/training.md, "AC-DiT from the base
# model"): FA initialised from the past cross-attention (model.init_new_from_pretrained), the new
# modules at 10x the learning rate, 90% chunk samples, and the anchor added by concatenation
# (model.concat_future, a deviation; without it the anchor was unused after 100 steps:
# docs/training.md). The paper's recipe is
#   model.init_new_from_pretrained=false model.concat_future=false optim.new_params_lr_mult=1 recipe.chunk_fraction=0.5
# Masks off here (at 64 px SIFT gates every triplet; docs/masks.md).
#
# The base run's raw weights at step 1,750 (the shipped synthetic-ae-cdit; its EMA still held 17% of
# the init). Equal compute: this run and the base run's continuation each get the same wall time
# on the 2 cores, one after the other (two 1-thread jobs side by side stalled each other):
#   cp runs/synthetic-ae-cdit/checkpoints/step_0001750.pt runs/synthetic-ae-cdit/snapshot-1750.pt
#   drnwm train --config configs/synthetic-ae-acdit.yaml
#   drnwm train --config configs/synthetic-ae-cdit.yaml --resume   (the CDiT continuation)
data:
  root: data/arcs-64
  latent_cache: data/arcs-64/latents-ae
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
  warmup_steps: 50
  grad_clip: 1.0
  ema_decay: 0.999
  new_params_lr_mult: 10.0
train:
  out_dir: runs/synthetic-ae-acdit
  seed: 0
  steps: 1500
  diag_every: 100
  diag_samples: 96
  batch_size: 32
  ckpt_every: 50
  log_every: 25
  preview_every: 0
  threads: 2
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
  init: runs/synthetic-ae-cdit/snapshot-1750.pt
  init_which: model
  chunk_size: 3
  chunk_fraction: 0.9
  max_jump: 16
  anchor_interval: 4
