# DR-NWM's AC-DiT shipped as synthetic-ae-acdit-uniform-long (src/drnwm/assets/checkpoints/), on the
# synthetic world's 8 x 16 x 16 autoencoder latents. recipe.init names the shipped
# synthetic-ae-acdit-uniform, an AC-DiT folder, so this run continues it (raw weights) for 240 steps:
# a fresh AdamW, 10 warm-up steps, lr 3e-4 constant, then decayed linearly to 0 over the last 60.
# The recipe: FA initialised from the past cross-attention (model.init_new_from_pretrained), the new
# modules at 10x the lr, 90% chunk samples of K = 3 with the future anchor 4 frames after the chunk
# start, the anchor also added by concatenation (model.concat_future, a deviation: docs/models.md),
# no masks, the unweighted x0 loss of its base CDiT. The paper's recipe on this file is
#   model.init_new_from_pretrained=false model.concat_future=false optim.new_params_lr_mult=1 recipe.chunk_fraction=0.5
# Its equal-compute CDiT is configs/synthetic-ae-cdit-uniform-cont2.yaml. The other starts and
# variants of this recipe are override lines on this file: docs/experiments/recipes.md.
#
#   data and tokenizer: the commands at the top of configs/synthetic-ae-cdit-uniform-cont2.yaml
#   drnwm train --config configs/synthetic-ae-acdit-uniform-long.yaml
#   drnwm train export runs/ae-acdit-uniform-long/checkpoints/step_0000240.pt OUT_DIR --dtype fp16 --weights model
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
