# The shipped AC-DiT (synthetic-ae-acdit) continued with its bidirectional epipolar masks switched on
# (masks.source poses: KLT tracks on the 64 px frames enlarged 4x, kept where they agree with the
# epipolar line of the commanded relative pose; docs/masks.md, ~70% of training triplets ungated).
# recipe.init names an AC-DiT folder, so the run continues it (only the switches may differ from
# the checkpoint; use_mask adds no parameter). Table 6's mask rows compare this model with masks on
# and off at inference (docs/results.md).
#   drnwm train --config configs/synthetic-ae-acdit-masks.yaml
base: synthetic-ae-acdit.yaml   # only what differs from it follows
model:
  use_mask: true
optim:
  warmup_steps: 20
train:
  out_dir: runs/synthetic-ae-acdit-masks
  steps: 200
masks:
  source: poses
recipe:
  init: src/drnwm/assets/checkpoints/synthetic-ae-acdit
