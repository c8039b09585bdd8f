# DR-NWM fine-tuning on RECON with the paper's settings: AC-DiT on NWM's CDiT-XL/2
# checkpoint, SD-VAE latents (4 x 28 x 28 for 224 px), AdamW lr 8e-6, batch 4, K = 3, the paper's
# mask hyperparameters (LoFTR matches cached by `drnwm masks build`). Needs a GPU and local files:
#   data/recon                         the dataset in the GNM layout (`drnwm data import`, docs/datasets/)
#   data/recon-latents                 `drnwm data encode` (optional: data.latent_cache=DIR; else frames are encoded on the fly)
#   weights/sd-vae-ft-ema              diffusers AutoencoderKL folder of stabilityai/sd-vae-ft-ema
#   weights/nwm/cdit_xl_100000.pth.tar NWM's public checkpoint (gated, CC-BY-NC)
#   weights/loftr_outdoor.ckpt         kornia's LoFTR outdoor weights (for the mask cache only)
# data.splits_dir (NWM's split) is relative to the repository root, where the commands run. The mask
# cache covers the trajectories of data/recon/splits/train, so NWM's train list goes there too; KEY is the
# keyed folder `drnwm masks build` prints.
#   mkdir -p data/recon/splits/train && cp ../shared/nwm_data_splits/recon/train/traj_names.txt data/recon/splits/train/
#   drnwm masks build --data data/recon --matcher loftr --loftr-weights weights/loftr_outdoor.ckpt --out data/recon-masks
#   torchrun --nproc_per_node 8 -m drnwm.cli train --config configs/paper/recon.yaml masks.cache=data/recon-masks/KEY
# tests/test_paper_configs.py trains two steps of this file at a tiny size on CPU.
data:
  root: data/recon
  name: recon
  splits_dir: ../shared/nwm_data_splits/recon
  split: train
  context_size: 4
  image_size: 224
  latent_cache: null
  num_workers: 4
model:
  arch: CDiT-XL/2
  use_future: true
  use_mask: true
  use_chunk_attn: true
tokenizer:
  name: sd-vae
  path: weights/sd-vae-ft-ema
  sample: true
diffusion:
  num_timesteps: 1000
optim:
  lr: 8.0e-6
  weight_decay: 0.0
  warmup_steps: 0
  grad_clip: 0.0
  ema_decay: 0.9999
train:
  out_dir: runs/recon-acdit
  seed: 0
  steps: 100000
  batch_size: 4
  ckpt_every: 2000
  log_every: 50
  preview_every: 2000
  bf16: true
  grad_checkpointing: false
masks:
  source: cache
  cache: data/recon-masks
  variant: point
  alpha: 0.6
  tau_temp: 0.5
  n_min: 16
  n_sat: 64
  tau_rel: 0.1
recipe:
  name: acdit
  init: weights/nwm/cdit_xl_100000.pth.tar
  init_which: ema
  chunk_size: 3
  chunk_fraction: 0.5
  max_jump: 64
