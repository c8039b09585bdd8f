# An AC-DiT that reads its future anchor only through FA, the attention M_fut restricts (session 23;
# a labelled deviation, made to test the masks). The recipe of configs/synthetic-ae-acdit-uniform.yaml
# (240 steps from synthetic-ae-cdit-uniform's raw weights: FA initialised from the past cross-attention,
# new modules at 10x lr, 90% chunk samples, lr constant after a 10-step warm-up, decayed over the
# last 60), with three changes: no anchor by concatenation (concat_future false), no learnt bias key
# in FA (future_bias_key false: every FA query must attend anchor tokens, so M_fut has something to
# restrict), and FA's gate opened at 0.1 instead of 0 (gate_fut_init; PA's adaLN gate is 0.13-0.37
# on this base), since a zero gate left FA unused (docs/training.md, "AC-DiT on the autoencoder latents").
# Masks off here; the masked twin (the same seed and batches):
#   drnwm train --config configs/synthetic-ae-acdit-fa.yaml
#   drnwm train --config configs/synthetic-ae-acdit-fa.yaml model.use_mask=true masks.source=poses train.out_dir=runs/ae-acdit-fa-masks
base: synthetic-ae-acdit-uniform.yaml   # only what differs from it follows
model:
  concat_future: false
  future_bias_key: false
  gate_fut_init: 0.1
train:
  out_dir: runs/ae-acdit-fa
