# DR-NWM fine-tuning on huron with the paper's settings: AC-DiT on NWM's CDiT-XL/2 checkpoint,
# SD-VAE latents (4 x 28 x 28 for 224 px), AdamW lr 8e-6, batch 4, K = 3, the paper's mask
# hyperparameters (LoFTR matches cached by `drnwm masks build`). Needs a GPU and local files:
#   data/huron                 the dataset in the GNM layout (`drnwm data import`)
#   data/huron-latents         `drnwm data encode` (optional: without it frames are encoded on the fly)
#   data/huron-masks/KEY       `drnwm masks build` (the keyed folder it prints)
#   weights/sd-vae-ft-ema      diffusers AutoencoderKL folder of stabilityai/sd-vae-ft-ema
#   weights/nwm/cdit_xl_100000.pth.tar   NWM's public checkpoint (gated, CC-BY-NC)
#   torchrun --nproc_per_node 8 -m drnwm.cli train --config configs/huron.yaml
base: recon.yaml   # only what differs from it follows
data:
  root: data/huron
  name: sacson
  splits_dir: ../shared/nwm_data_splits/sacson
train:
  out_dir: runs/huron-acdit
masks:
  cache: data/huron-masks
