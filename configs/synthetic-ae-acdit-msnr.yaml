# DR-NWM's AC-DiT on the Min-SNR base (session 16): the recipe of configs/synthetic-ae-acdit-wsd-d60.yaml
# (FA initialised from the past cross-attention, new modules at 10x lr, 90% chunk samples, the anchor
# also by concatenation, no masks; lr constant after a 10-step warm-up, decayed linearly to 0 over the
# last 60 of 240 steps) branched from the shipped synthetic-ae-cdit-msnr (its raw weights), with the
# d60 recipe's unweighted x0 loss: with the base's Min-SNR-5 weighting the high-noise steps, where the
# anchor decides the layout, get ~1/270 of the weight, and the anchor went unused (session 16, stopped at
# step 123: swapped anchor 1.001x; docs/training.md). Its equal-compute CDiT is configs/synthetic-ae-cdit-msnr-cont.yaml
# (the same start, 1,000 CDiT steps = the same wall time on 1 thread, the same schedule shape).
#   drnwm train --config configs/synthetic-ae-acdit-msnr.yaml
base: synthetic-ae-acdit-wsd-d60.yaml   # only what differs from it follows
train:
  out_dir: runs/ae-acdit-msnr
recipe:
  init: src/drnwm/assets/checkpoints/synthetic-ae-cdit-msnr
