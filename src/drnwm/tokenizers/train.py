"""Train the small autoencoder tokenizer (`drnwm tokenizer train`) on a GNM dataset's frames.

Loss: L1 + MSE reconstruction of the posterior mean and a small KL (1e-6, as SD's VAE) that keeps
the latents near the origin; no adversarial or perceptual term (no LPIPS backbone ships). After training, the
latent mean / std over the training frames become the folder's `shift_factor` / `scaling_factor`,
so the diffusion model sees latents of about unit variance. The held-out reconstruction PSNR
(test split) bounds every model that uses the tokenizer; it is written to `tokenizer.json`.

lr: a cosine decay from --lr to 10 % of it over the run (`utils.lr_schedule.cosine_to_tenth`).
Resumable: `OUT/train_state.pt` (weights, optimiser, step, RNG: a `utils.resume.ResumeState`) is
written atomically every `ckpt_every` steps; a new call with the same OUT continues from it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError, TrainingError
from drnwm.tokenizers.autoencoder import AutoencoderTokenizer, small_autoencoder_config
from drnwm.utils.images import from_uint8_tensor, to_uint8_tensor
from drnwm.utils.io import atomic_write_json, atomic_write_text, current_umask
from drnwm.utils.lr_schedule import cosine_to_tenth
from drnwm.utils.resume import ResumeState, read_state


def load_split_frames(ds, split: str, max_trajectories: int | None = None, progress: bool = True) -> torch.Tensor:
    """Every frame of a split as uint8 (N, 3, H, W) (19,200 frames at 64 px: 236 MB)."""
    trajs = ds.trajectories(split)[: max_trajectories or None]
    if not trajs:
        raise ConfigError(f"split {split!r} of {ds.root} has no trajectories")
    out = []
    for t in tqdm(trajs, desc=f"reading {split}", unit="traj", disable=not progress, leave=False):
        f = ds.frames(t, range(ds.num_frames(t)))
        out.append(to_uint8_tensor(f))
    return torch.cat(out)


def check_lr(lr: float) -> None:
    """A learning rate in (0, 1] (`not` also catches NaN): torch's optimisers raise a bare
    ValueError on a negative one, and a huge one only shows as a NaN loss steps later."""
    if not (0 < lr <= 1):
        raise ConfigError(f"lr must be > 0 and <= 1, got {lr}")


def check_finite(step: int, what: str, value: torch.Tensor, state_path: Path) -> None:
    """A TrainingError naming the (1-based) step when `value` is NaN or infinite; the weights have
    not been updated with it, and the resume state on disk is the last finite one."""
    if not bool(torch.isfinite(value)):
        raise TrainingError(f"step {step + 1}: non-finite {what} ({value.item()}); the weights were not updated "
                            f"and no state with them was written (the last one, if any, is {state_path}); "
                            "lower --lr or check the data")


def random_batch(frames: torch.Tensor, batch_size: int, gen: torch.Generator) -> torch.Tensor:
    """`batch_size` frames drawn with replacement from uint8 (N, 3, H, W), each flipped left-right
    with probability 1/2, as float in [-1, 1] (the autoencoder runs' one augmentation)."""
    x = from_uint8_tensor(frames[torch.randint(len(frames), (batch_size,), generator=gen)])
    flip = torch.rand(batch_size, generator=gen) < 0.5
    return torch.where(flip[:, None, None, None], x.flip(-1), x)



def stopped_early(step: int, first: int, stop_after: int | None, save_state, bar) -> bool:
    """Whether a call that started at step `first` has run its `stop_after` steps by `step`; if
    so the resume state is saved (`save_state()`) and the progress bar closed, and the run stays
    resumable."""
    if stop_after is None or step - first < stop_after:
        return False
    save_state()
    bar.close()
    return True

@torch.no_grad()
def _latent_stats(tok, frames: torch.Tensor, batch: int = 256) -> tuple[float, float]:
    """Mean and std of the posterior means over `frames` (all channels pooled); `tok` unscaled."""
    s = s2 = n = 0.0
    for i in range(0, len(frames), batch):
        z = tok.encode(from_uint8_tensor(frames[i:i + batch])).double()
        s, s2, n = s + z.sum().item(), s2 + (z * z).sum().item(), n + z.numel()
    mean = s / n
    return mean, math.sqrt(max(s2 / n - mean * mean, 1e-12))


@torch.no_grad()
def reconstruction_psnr(tokenizer, frames: torch.Tensor, batch: int = 256) -> float:
    """Mean per-frame PSNR (dB, [-1, 1] images, peak-to-peak 2) of decode(encode(x)), capped at 50."""
    vals = []
    for i in range(0, len(frames), batch):
        x = from_uint8_tensor(frames[i:i + batch])
        y = tokenizer.decode(tokenizer.encode(x))
        mse = ((y - x) ** 2).flatten(1).mean(1).clamp_min(1e-12)
        vals.append((10 * torch.log10(4.0 / mse)).clamp(max=50.0))
    return torch.cat(vals).mean().item()


def save_autoencoder_folder(vae, out: Path, meta: dict) -> None:
    """save_pretrained into a temp folder next to OUT, then move each file in atomically."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".ae-", dir=out))
    try:
        vae.save_pretrained(str(tmp), safe_serialization=True)
        for f in tmp.iterdir():
            os.chmod(f, 0o666 & ~current_umask())
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    atomic_write_json(out / "tokenizer.json", meta)


def train_autoencoder(data: str | Path, out: str | Path, steps: int = 3000, batch_size: int = 32, lr: float = 1e-3,
                      latent_channels: int = 8, widths: tuple[int, ...] = (32, 64), space_to_depth: int = 2, kl_weight: float = 1e-6,
                      seed: int = 0, threads: int = 0, ckpt_every: int = 250, max_trajectories: int | None = None,
                      stop_after: int | None = None, progress: bool = True, log=print) -> dict | None:
    """Train (or resume) the autoencoder on DATA's train split and write the tokenizer folder OUT.

    `stop_after`: leave after this many steps of this call (the run stays resumable, returns None).
    Returns the metadata written to OUT/tokenizer.json (held-out PSNR, latent stats, steps)."""
    # lazy: importing diffusers takes seconds; nothing else in this module needs it
    from diffusers import AutoencoderKL

    if steps < 1 or batch_size < 1:
        raise ConfigError(f"steps and batch_size must be >= 1, got {steps} and {batch_size}")
    check_lr(lr)
    if latent_channels < 1 or ckpt_every < 1 or not widths or min(widths) < 1:
        raise ConfigError(f"latent_channels, ckpt_every and the widths must be >= 1, got {latent_channels}, "
                          f"{ckpt_every} and {list(widths)}")
    if threads:
        torch.set_num_threads(int(threads))
    out = Path(out)
    ds = GNMDataset(data)
    train = load_split_frames(ds, "train", max_trajectories, progress)
    test = load_split_frames(ds, "val", max_trajectories, progress)  # held-out frames for choices: validation
    H = train.shape[-1]
    s2d = int(space_to_depth)
    if H % (s2d * 2 ** (len(widths) - 1)):
        raise ConfigError(f"image size {H} is not divisible by the autoencoder's factor {s2d * 2 ** (len(widths) - 1)}")
    cfg = small_autoencoder_config(latent_channels, tuple(widths), s2d, H)
    torch.manual_seed(seed)
    vae = AutoencoderKL(**cfg)
    opt = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
    gen = torch.Generator().manual_seed(seed)
    schedule = cosine_to_tenth(steps)
    resumable = ResumeState(modules={"model": vae}, optimizers={"opt": opt}, generators={"gen": gen})
    step, state_path = 0, out / "train_state.pt"
    state = read_state(state_path, "training state")
    if state is not None:
        if state.get("config") != json.loads(json.dumps(cfg)):
            raise ConfigError(f"{state_path} was trained with another autoencoder config; use a new --out")
        step = resumable.load_state_dict(state, state_path)
        log(f"resuming {out} at step {step}")

    def save_state():
        resumable.save(state_path, step, hint="; lower --lr", config=json.loads(json.dumps(cfg)))

    vae.train()
    t0 = time.time()
    bar = tqdm(total=steps, initial=step, desc="autoencoder", unit="step", disable=not progress)
    first = step
    while step < steps:
        if stopped_early(step, first, stop_after, save_state, bar):
            return None
        x = random_batch(train, batch_size, gen)
        schedule.set_lr(opt, lr, step)
        post = vae.encode(F.pixel_unshuffle(x, s2d) if s2d > 1 else x).latent_dist
        # decode the posterior mean: sampling with the initial unit variance drowned the
        # reconstruction signal (10 dB after 300 steps on the test world vs 26 dB with the mean)
        z = post.mean
        y = vae.decode(z).sample
        y = F.pixel_shuffle(y, s2d) if s2d > 1 else y
        rec = F.l1_loss(y, x) + F.mse_loss(y, x)
        kl = post.kl().mean() / x[0].numel()
        loss = rec + kl_weight * kl
        check_finite(step, "autoencoder loss", loss, state_path)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        check_finite(step, "gradient norm", torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0), state_path)
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(rec=f"{rec.item():.4f}")
        if step % ckpt_every == 0 or step == steps:
            save_state()
    bar.close()
    vae.eval()
    mean, std = _latent_stats(AutoencoderTokenizer(vae=vae, space_to_depth=s2d), train[:: max(1, len(train) // 4096)])
    vae.register_to_config(shift_factor=mean, scaling_factor=1.0 / std)
    tok = AutoencoderTokenizer(vae=vae, space_to_depth=s2d)
    psnr = reconstruction_psnr(tok, test)
    meta = {"kind": "drnwm autoencoder tokenizer", "data": str(data), "image_size": H, "steps": step,
            "space_to_depth": s2d, "widths": list(widths), "latent_channels": latent_channels,
            "batch_size": batch_size, "lr": lr, "kl_weight": kl_weight, "seed": seed,
            "latent_shape": list(tok.latent_shape(H)), "shift_factor": mean, "scaling_factor": 1.0 / std,
            "heldout_psnr_db": round(psnr, 3), "heldout_frames": len(test),
            "train_seconds_this_call": round(time.time() - t0, 1)}
    save_autoencoder_folder(vae, out, meta)
    atomic_write_text(out / "README.md", _card(meta))
    log(f"autoencoder: held-out reconstruction PSNR {psnr:.2f} dB on {len(test)} test frames -> {out}")
    return meta


def _card(meta: dict) -> str:
    C, h, w = meta["latent_shape"]
    return (f"# drnwm autoencoder tokenizer\n\nA diffusers AutoencoderKL trained on `{meta['data']}` "
            f"({meta['image_size']} px -> {C} x {h} x {w} latents), {meta['steps']} steps of batch "
            f"{meta['batch_size']}.\n\nHeld-out reconstruction PSNR (test split, {meta['heldout_frames']} frames): "
            f"**{meta['heldout_psnr_db']:.2f} dB**. Use it with `tokenizer.name: autoencoder`, "
            f"`tokenizer.path: <this folder>`.\n")
