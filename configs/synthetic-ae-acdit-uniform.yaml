# DR-NWM's AC-DiT on the best base model, synthetic-ae-cdit-uniform (session 20): the recipe of
# configs/synthetic-ae-acdit-msnr.yaml (that of synthetic-ae-acdit-wsd-d60: FA initialised from the past
# cross-attention, new modules at 10x lr, 90% chunk samples, the anchor also by concatenation, no masks;
# the unweighted x0 loss the base was trained with; lr constant after a 10-step warm-up, decayed
# linearly to 0 over the last 60 of 240 steps), branched from the shipped synthetic-ae-cdit-uniform (its
# raw weights). Its equal-compute CDiT is configs/synthetic-ae-cdit-uniform-cont.yaml (the same start,
# 1,000 CDiT steps = the same wall time on 1 thread, the same schedule shape).
#   drnwm train --config configs/synthetic-ae-acdit-uniform.yaml
base: synthetic-ae-acdit-wsd-d60.yaml   # only what differs from it follows
train:
  out_dir: runs/ae-acdit-uniform
recipe:
  init: src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform
