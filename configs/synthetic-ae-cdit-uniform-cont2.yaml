# The equal-compute CDiT of configs/synthetic-ae-acdit-uniform-long.yaml (session 21): the shipped
# synthetic-ae-cdit-uniform-cont (raw weights) continued 1,000 more CDiT steps with the same recipe and
# schedule shape as configs/synthetic-ae-cdit-uniform-cont.yaml (2,000 continuation steps in all).
#   drnwm train --config configs/synthetic-ae-cdit-uniform-cont2.yaml
base: synthetic-ae-cdit-uniform-cont.yaml   # only what differs from it follows
train:
  out_dir: runs/ae-cdit-uniform-cont2
recipe:
  init: src/drnwm/assets/checkpoints/synthetic-ae-cdit-uniform-cont
