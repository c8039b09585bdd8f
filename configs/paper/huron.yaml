# DR-NWM fine-tuning on HuRoN (NWM's split name: sacson) with the paper's settings: AC-DiT on NWM's CDiT-XL/2
# checkpoint, SD-VAE latents (4 x 28 x 28 for 224 px), AdamW lr 8e-6, batch 4, K = 3, the paper's
# mask hyperparameters (LoFTR matches cached by `drnwm masks build`). Needs a GPU and local files:
#   data/huron                         the dataset in the GNM layout (`drnwm data import`, docs/datasets/)
#   data/huron-latents                 `drnwm data encode` (optional: data.latent_cache=DIR; else frames are encoded on the fly)
#   weights/sd-vae-ft-ema              diffusers AutoencoderKL folder of stabilityai/sd-vae-ft-ema
#   weights/nwm/cdit_xl_100000.pth.tar NWM's public checkpoint (gated, CC-BY-NC)
#   weights/loftr_outdoor.ckpt         kornia's LoFTR outdoor weights (for the mask cache only)
# data.splits_dir (NWM's split) is relative to the repository root, where the commands run. The mask
# cache covers the trajectories of data/huron/splits/train, so NWM's train list goes there too; KEY is the
# keyed folder `drnwm masks build` prints.
#   mkdir -p data/huron/splits/train && cp ../shared/nwm_data_splits/sacson/train/traj_names.txt data/huron/splits/train/
#   drnwm masks build --data data/huron --matcher loftr --loftr-weights weights/loftr_outdoor.ckpt --out data/huron-masks
#   torchrun --nproc_per_node 8 -m drnwm.cli train --config configs/paper/huron.yaml masks.cache=data/huron-masks/KEY
# tests/test_paper_configs.py trains two steps of this file at a tiny size on CPU.
base: recon.yaml   # only what differs from it follows
data:
  root: data/huron
  name: sacson
  splits_dir: ../shared/nwm_data_splits/sacson
train:
  out_dir: runs/huron-acdit
masks:
  cache: data/huron-masks
