# The shipped AC-DiT (synthetic-ae-acdit) continued with its bidirectional epipolar masks switched on
# (masks.source poses: KLT tracks on the 64 px frames enlarged 4x, kept where they agree with the
# epipolar line of the commanded relative pose; docs/masks.md, ~70% of training triplets ungated).
# recipe.init names an AC-DiT folder, so the run continues it (only the switches may differ from
# the checkpoint; use_mask adds no parameter). Table 6's mask rows compare this model with masks on
# and off at inference (docs/results.md).
#   drnwm train --config configs/synthetic-ae-acdit-masks.yaml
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
  use_mask: true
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
  warmup_steps: 20
  grad_clip: 1.0
  ema_decay: 0.999
  new_params_lr_mult: 10.0
train:
  out_dir: runs/synthetic-ae-acdit-masks
  seed: 0
  steps: 200
  diag_every: 100
  diag_samples: 96
  batch_size: 32
  ckpt_every: 50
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
  init: src/drnwm/assets/checkpoints/synthetic-ae-acdit
  init_which: model
  chunk_size: 3
  chunk_fraction: 0.9
  max_jump: 16
  anchor_interval: 4
