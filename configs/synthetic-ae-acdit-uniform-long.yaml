# The second stage of configs/synthetic-ae-acdit-uniform.yaml (session 21): the shipped
# synthetic-ae-acdit-uniform (raw weights) continued 240 more AC-DiT steps with the same recipe (a fresh
# AdamW, 10-step warm-up, lr constant, decayed linearly over the last 60 steps), 480 AC-DiT steps in all.
# The lever tested: that AC-DiT's anchor gap was still rising at step 240 (1.018x at step 50, 1.035x at 240).
# Its equal-compute CDiT is configs/synthetic-ae-cdit-uniform-cont2.yaml.
#   drnwm train --config configs/synthetic-ae-acdit-uniform-long.yaml
base: synthetic-ae-acdit-uniform.yaml   # only what differs from it follows
train:
  out_dir: runs/ae-acdit-uniform-long
recipe:
  init: src/drnwm/assets/checkpoints/synthetic-ae-acdit-uniform
