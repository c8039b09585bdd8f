# The equal-compute CDiT of configs/synthetic-ae-acdit-uniform.yaml (session 20): the shipped
# synthetic-ae-cdit-uniform (raw weights) continued 1,000 CDiT steps with its own loss (unweighted x0),
# a 10-step warm-up of the fresh AdamW, lr constant, decayed linearly to 0 over the last 250 steps
# (the AC-DiT's 60 of 240, scaled); 1,000 CDiT steps take the AC-DiT's 240 steps' wall time on 1 thread
# (docs: synthetic-ae-acdit-wsd-d60's README). NWM's row of that comparison. As
# configs/synthetic-ae-cdit-msnr-cont.yaml with another start.
#   drnwm train --config configs/synthetic-ae-cdit-uniform-cont.yaml
base: synthetic-ae-cdit-msnr-cont.yaml   # only what differs from it follows
train:
  out_dir: runs/ae-cdit-uniform-cont
recipe:
  init: src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform
