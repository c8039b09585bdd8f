# DR-NWM's AC-DiT as the paper builds it, at a size trained from random weights on 2 CPU cores: the
# past context enters only through past cross-attention (PA) and the future anchor only through
# future cross-attention (FA), nothing by concatenation; chunk attention; zero-initialised gates.
# One context frame, so M_past (built on the last context frame, the paper's reference observation)
# covers every key PA attends. FA has no learnt bias key (every FA query attends anchor tokens, so
# M_fut has something to restrict); PA keeps NWM's.
# The masks experiment's three arms are this file with one override each (docs/experiments/masks.md):
#   A (masks off):           drnwm train --config configs/synthetic-acdit-paper-scratch.yaml
#   B (masks from matches):  ... model.use_mask=true masks.source=poses train.out_dir=runs/acdit-paper-B
#   C (exact masks, PRIVILEGED upper bound): ... model.use_mask=true masks.source=exact train.out_dir=runs/acdit-paper-C
# Data and latents:
#   drnwm world generate --out data/arcs-64-exp --trajectories 120 --frames 100 --size 64 --seed 0 --profile arcs
#   drnwm data encode data/arcs-64-exp --tokenizer autoencoder --vae-path src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform-cont2/tokenizer --out data/arcs-64-exp/latents-ae
data:
  root: data/arcs-64-exp
  latent_cache: data/arcs-64-exp/latents-ae
  split: train
  diag_split: val
  context_size: 1
  num_workers: 0
model:
  arch: CDiT-tiny
  hidden_size: 128
  depth: 4
  num_heads: 4
  patch_size: 2
  concat_context: false
  rel_t_scale: 1.0
  action_scale: 100.0
  use_future: true
  use_mask: false
  use_chunk_attn: true
  concat_future: false
  future_bias_key: false
  gate_fut_init: 0.0
  init_new_from_pretrained: false
tokenizer:
  name: autoencoder
  path: src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform-cont2/tokenizer
  sample: false
diffusion:
  num_timesteps: 1000
  prediction: x0
  loss_weighting: none
optim:
  lr: 5.0e-4
  warmup_steps: 50
  decay_steps: 200
  grad_clip: 1.0
  ema_decay: 0.995   # a short run from random weights: 0.999 would keep 22% of the init after 1,500 steps
  new_params_lr_mult: 1.0
train:
  out_dir: runs/acdit-paper-A
  seed: 0
  steps: 1500
  diag_every: 100
  diag_samples: 64
  batch_size: 32
  ckpt_every: 50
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
  # 64 px: KLT on frames enlarged 4x (SIFT at 1x finds too few matches; docs/masks.md)
  matcher: klt
  match_upscale: 4
recipe:
  name: acdit
  init: scratch
  chunk_size: 3
  chunk_sizes: [3, 2, 1]   # the paper scores intervals 3, 2 and 1: every chunk length trained
  chunk_fraction: 0.75
  max_jump: 64
  anchor_interval: 4
