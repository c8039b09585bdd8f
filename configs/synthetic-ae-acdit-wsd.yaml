# DR-NWM's AC-DiT fine-tuned from the annealed base model's run (synthetic-ae-cdit-wsd), as a third
# branch of its step-3,000 checkpoint: the shipped synthetic-ae-cdit-wsd is that checkpoint continued
# 1,000 CDiT steps with the lr decayed linearly to 0, 1 thread, 25.6 min. This run gets the same
# start (the step-3,000 raw weights), the same schedule shape (the lr decayed linearly to 0 over the
# whole branch after a 10-step warm-up of the fresh AdamW) and the same wall time on 1 thread beside
# another 1-thread job, so synthetic-ae-cdit-wsd is its equal-compute CDiT baseline. Otherwise the
# recipe of configs/synthetic-ae-acdit.yaml (why: docs/training.md): FA initialised from the past
# cross-attention, the new modules at 10x the lr, 90% chunk samples, the anchor also by concatenation
# (a deviation: docs/models.md), no masks.
#   drnwm train --config configs/synthetic-ae-acdit-wsd.yaml
base: synthetic-ae-acdit-wsd-d60.yaml   # only what differs from it follows
optim:
  decay_steps: 230
train:
  out_dir: runs/ae-acdit-wsd
