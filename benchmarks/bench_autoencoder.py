"""Training step of the autoencoder tokenizer: diffusers' AutoencoderKL on full-resolution 64 px
frames vs on 2 x 2 space-to-depth frames (what `drnwm tokenizer train` uses), same batch.

Rows: seconds per step (forward + backward + AdamW, batch 32), frames per second, parameters.
Interleaved rounds so background load hits both arms alike.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F


def _arm(widths, s2d):
    from diffusers import AutoencoderKL

    from drnwm.tokenizers.autoencoder import small_autoencoder_config

    vae = AutoencoderKL(**small_autoencoder_config(8, widths, s2d, 64))
    opt = torch.optim.AdamW(vae.parameters(), 1e-3)

    def step(x):
        z = vae.encode(F.pixel_unshuffle(x, s2d) if s2d > 1 else x).latent_dist.mean
        y = vae.decode(z).sample
        y = F.pixel_shuffle(y, s2d) if s2d > 1 else y
        loss = (y - x).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return vae, step


def run(quick: bool) -> list[dict]:
    torch.manual_seed(0)
    batch, rounds, reps = 32, (2 if quick else 4), (2 if quick else 3)
    arms = {"full-res (32, 64, 64)": ((32, 64, 64), 1), "s2d 2 + (32, 64) [drnwm]": ((32, 64), 2)}
    built = {name: _arm(*spec) for name, spec in arms.items()}
    x = torch.rand(batch, 3, 64, 64) * 2 - 1
    times = {name: [] for name in arms}
    for name, (_, step) in built.items():
        step(x)  # warm-up
    for _ in range(rounds):
        for name, (_, step) in built.items():
            t = time.perf_counter()
            for _ in range(reps):
                step(x)
            times[name].append((time.perf_counter() - t) / reps)
    rows = []
    for name, (vae, _) in built.items():
        s = sorted(times[name])[len(times[name]) // 2]
        rows.append({"metric": "train_step", "config": name, "value": s, "unit": "s/step",
                     "frames_per_s": batch / s, "params_M": sum(p.numel() for p in vae.parameters()) / 1e6,
                     "threads": torch.get_num_threads()})
    return rows
