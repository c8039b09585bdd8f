"""Fine-tune only the autoencoder's decoder (`drnwm tokenizer finetune-decoder`), encoder frozen.

Why: the autoencoder trained with L1 + MSE alone (`train.py`) reconstructs at 23.5 dB but blurs
(Laplacian variance 28 % of the true frames', docs/results.md "Where the smear comes from"), and
every world model trained in its latent space inherits that ceiling. SD's own VAE was improved
the same way (its ft-EMA / ft-MSE releases retrained the decoder only): with the encoder, its
`quant_conv` and the latent `scaling_factor` / `shift_factor` unchanged, the latents are
bit-identical, so every checkpoint trained on them and every latent cache stays valid and a new
decoder can be swapped in with `--vae-path`. The run checks this (the encoder's weights are
compared with the source folder's before the folder is written).

Loss: the same L1 + MSE reconstruction, plus optionally
- a hinge adversarial term from a small PatchGAN discriminator (written here: no maintained library
  ships one for diffusers' AutoencoderKL; the recipe is taming-transformers' VQGAN loss, with its
  adaptive weight = ||grad rec|| / ||grad adv|| at the decoder's last layer, from `disc_start` on);
- Gaussian noise on the latents (`latent_noise`, in the scaled latent units the world models
  predict in), so the decoder also sees latents a little off the encoder's manifold, as predicted
  latents are.
No perceptual term: the only pretrained network here is the FID Inception, and training against
it would make KID, which the evaluation reports on the same features, a score of the loss.

lr: the autoencoder's schedule, a cosine decay to 10 % over the run, for both optimisers.
Resumable: `OUT/finetune_state.pt` (decoder, discriminator, both optimisers, step, RNG: a
`utils.resume.ResumeState`) is written atomically every `ckpt_every` steps; a new call with the
same OUT continues from it.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError, MissingWeightsError
from drnwm.tokenizers.autoencoder import AutoencoderTokenizer
from drnwm.tokenizers.train import (check_finite, check_lr, load_split_frames, random_batch, reconstruction_psnr,
                                    save_autoencoder_folder, stopped_early)
from drnwm.utils.io import atomic_write_text
from drnwm.utils.lr_schedule import cosine_to_tenth
from drnwm.utils.resume import ResumeState, read_state

# parameters of the AutoencoderKL that produce the latents: frozen and checked unchanged
_ENCODER_PREFIXES = ("encoder.", "quant_conv.")
# A hinge loss near 2 means the discriminator says 0 to real and generated frames alike: it has
# collapsed, and the adaptive weight (||grad rec|| / ||grad adv||) then grows without bound. Seen
# at --adv-weight 2 and 8 (docs/training.md): checkerboards and shifted colours within 250 steps.
COLLAPSED_HINGE = 1.95
COLLAPSE_WINDOW = 50  # adversarial steps the loss's moving average must first cover


class PatchDiscriminator(nn.Module):
    """A small PatchGAN (Isola et al. 2017): (B, 3, H, W) in [-1, 1] -> (B, 1, H/4, W/4) logits,
    each judging a receptive field of about 22 x 22 px. Spectral norm keeps it from overpowering
    the decoder without batch statistics (batches are small here)."""

    def __init__(self, width: int = 32):
        super().__init__()
        sn = nn.utils.parametrizations.spectral_norm
        w = int(width)
        self.net = nn.Sequential(
            sn(nn.Conv2d(3, w, 4, 2, 1)), nn.LeakyReLU(0.2),
            sn(nn.Conv2d(w, 2 * w, 4, 2, 1)), nn.LeakyReLU(0.2),
            sn(nn.Conv2d(2 * w, 4 * w, 3, 1, 1)), nn.LeakyReLU(0.2),
            nn.Conv2d(4 * w, 1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def _adaptive_weight(rec: torch.Tensor, adv: torch.Tensor, last: torch.Tensor, cap: float = 1e4) -> torch.Tensor:
    """VQGAN's balance: the adversarial term's gradient at the decoder's last layer scaled to the
    reconstruction's."""
    g_rec = torch.autograd.grad(rec, last, retain_graph=True)[0]
    g_adv = torch.autograd.grad(adv, last, retain_graph=True)[0]
    return (g_rec.norm() / (g_adv.norm() + 1e-4)).clamp(0.0, cap).detach()


def encoder_sha256(vae) -> str:
    """SHA-256 of the weights that make the latents (encoder + quant_conv), in state-dict order:
    two tokenizer folders with the same value give the same latents."""
    h = hashlib.sha256()
    for k, v in vae.state_dict().items():
        if k.startswith(_ENCODER_PREFIXES):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def load_autoencoder_folder(path: str | Path) -> tuple[AutoencoderTokenizer, dict]:
    """(the tokenizer, its tokenizer.json) of a tokenizer folder; MissingWeightsError if absent.
    The weights load through `AutoencoderTokenizer` (its checks and messages); the fine-tune also
    needs the training record, which it extends."""
    folder = Path(path)
    meta_path = folder / "tokenizer.json"
    if not (folder / "config.json").is_file() or not meta_path.is_file():
        raise MissingWeightsError(f"{folder} is not an autoencoder tokenizer folder (config.json and tokenizer.json "
                                  f"needed): train one with `drnwm tokenizer train`")
    return AutoencoderTokenizer(folder), json.loads(meta_path.read_text())


def finetune_decoder(tokenizer: str | Path, data: str | Path, out: str | Path, steps: int = 1500, batch_size: int = 32,
                     lr: float = 2e-4, adv_weight: float = 0.5, disc_start: int = 200, disc_width: int = 32,
                     latent_noise: float = 0.0, seed: int = 0, threads: int = 0, ckpt_every: int = 250,
                     max_trajectories: int | None = None, stop_after: int | None = None, progress: bool = True,
                     log=print) -> dict | None:
    """Fine-tune TOKENIZER's decoder on DATA's train split and write the tokenizer folder OUT.

    adv_weight 0 trains the reconstruction loss alone (the control at equal budget).
    `stop_after`: leave after this many steps of this call (resumable, returns None).
    Returns the tokenizer.json written to OUT."""
    if steps < 1 or batch_size < 1:
        raise ConfigError(f"steps and batch_size must be >= 1, got {steps} and {batch_size}")
    check_lr(lr)
    # `not x >= 0` also refuses NaN, which every comparison would let through (a NaN --adv-weight
    # silently turned the adversarial term off)
    if not (adv_weight >= 0 and latent_noise >= 0) or not math.isfinite(adv_weight + latent_noise):
        raise ConfigError(f"adv_weight and latent_noise must be finite and >= 0, got {adv_weight} and {latent_noise}")
    if disc_width < 1 or disc_start < 0 or ckpt_every < 1:
        raise ConfigError(f"disc_width and ckpt_every must be >= 1 and disc_start >= 0, got {disc_width}, "
                          f"{ckpt_every} and {disc_start}")
    src, out = Path(tokenizer), Path(out)
    if src.resolve() == out.resolve():
        raise ConfigError(f"--out {out} is the source tokenizer folder: write the fine-tuned decoder elsewhere")
    if threads:
        torch.set_num_threads(int(threads))
    tok, src_meta = load_autoencoder_folder(src)
    vae, s2d = tok.vae, tok.space_to_depth
    scale, shift = float(vae.config.scaling_factor), float(vae.config.shift_factor or 0.0)
    source_encoder = encoder_sha256(vae)
    ds = GNMDataset(data)
    train = load_split_frames(ds, "train", max_trajectories, progress)
    test = load_split_frames(ds, "val", max_trajectories, progress)  # held-out frames for choices: validation
    if train.shape[-1] != int(src_meta.get("image_size", train.shape[-1])):
        raise ConfigError(f"{data} has {train.shape[-1]} px frames, the tokenizer {src} was trained at "
                          f"{src_meta.get('image_size')} px")

    for name, p in vae.named_parameters():
        p.requires_grad_(not name.startswith(_ENCODER_PREFIXES))
    dec_params = [p for p in vae.parameters() if p.requires_grad]
    torch.manual_seed(seed)
    disc = PatchDiscriminator(disc_width)
    opt_g = torch.optim.AdamW(dec_params, lr=lr, betas=(0.5, 0.9), weight_decay=0.0)
    opt_d = torch.optim.AdamW(disc.parameters(), lr=lr, betas=(0.5, 0.9), weight_decay=0.0)
    gen = torch.Generator().manual_seed(seed)
    settings = {"source": str(src), "steps": steps, "batch_size": batch_size, "lr": lr, "adv_weight": adv_weight,
                "disc_start": disc_start, "disc_width": disc_width, "latent_noise": latent_noise, "seed": seed}
    schedule = cosine_to_tenth(steps)
    resumable = ResumeState(modules={"vae": vae, "disc": disc}, optimizers={"opt_g": opt_g, "opt_d": opt_d},
                            generators={"gen": gen})
    step, state_path = 0, out / "finetune_state.pt"
    hinge_avg, hinge_steps, warned = 0.0, 0, False  # the discriminator's hinge loss, moving average
    state = read_state(state_path, "fine-tuning state")
    if state is not None:
        if state.get("settings") != settings:
            raise ConfigError(f"{state_path} was written with other settings ({state.get('settings')}); use a new --out")
        step = resumable.load_state_dict(state, state_path)
        hinge_avg, hinge_steps, warned = state["hinge"]
        log(f"resuming {out} at step {step}")

    def save_state():
        resumable.save(state_path, step, hint="; lower --lr", settings=settings,
                       hinge=[hinge_avg, hinge_steps, warned])

    # the frozen encoder stays in eval mode (its group norms have no running stats, but be explicit)
    vae.encoder.eval()
    vae.decoder.train()
    last = vae.decoder.conv_out.weight
    t0, first = time.time(), step
    bar = tqdm(total=steps, initial=step, desc="decoder", unit="step", disable=not progress)
    while step < steps:
        if stopped_early(step, first, stop_after, save_state, bar):
            return None
        x = random_batch(train, batch_size, gen)
        with torch.no_grad():
            z = vae.encode(F.pixel_unshuffle(x, s2d) if s2d > 1 else x).latent_dist.mean
            if latent_noise > 0:
                z = z + latent_noise / scale * torch.randn(z.shape, generator=gen)
        for opt in (opt_g, opt_d):
            schedule.set_lr(opt, lr, step)
        y = vae.decode(z).sample
        y = F.pixel_shuffle(y, s2d) if s2d > 1 else y
        rec = F.l1_loss(y, x) + F.mse_loss(y, x)
        adversarial = adv_weight > 0 and step >= disc_start
        if adversarial:
            adv = -disc(y).mean()
            weight = adv_weight * _adaptive_weight(rec, adv, last)
            loss = rec + weight * adv
        else:
            adv, weight, loss = torch.zeros(()), torch.zeros(()), rec
        check_finite(step, "decoder loss", loss, state_path)
        opt_g.zero_grad(set_to_none=True)
        loss.backward()
        check_finite(step, "decoder gradient norm", torch.nn.utils.clip_grad_norm_(dec_params, 1.0), state_path)
        opt_g.step()
        d_loss = torch.zeros(())
        if adv_weight > 0 and step >= disc_start // 2:
            # the discriminator starts earlier than its loss term so it is not random when it does
            d_loss = F.relu(1 - disc(x)).mean() + F.relu(1 + disc(y.detach())).mean()
            check_finite(step, "discriminator loss", d_loss, state_path)
            opt_d.zero_grad(set_to_none=True)
            d_loss.backward()
            opt_d.step()
            hinge_steps += 1
            hinge_avg += (d_loss.item() - hinge_avg) / min(hinge_steps, COLLAPSE_WINDOW)
            if adversarial and hinge_steps >= COLLAPSE_WINDOW and hinge_avg >= COLLAPSED_HINGE and not warned:
                warned = True
                bar.clear()
                log(f"warning: the discriminator has collapsed at step {step} (hinge loss {hinge_avg:.3f} over the "
                    f"last ~{COLLAPSE_WINDOW} steps; 2 = no signal): the adaptive weight now grows without bound and "
                    f"the decoder degrades. Stop, and use a lower --adv-weight or a wider --disc-width")
        step += 1
        bar.update(1)
        bar.set_postfix(rec=f"{rec.item():.4f}", adv=f"{adv.item():+.3f}", w=f"{weight.item():.3f}",
                        d=f"{d_loss.item():.3f}")
        if step % ckpt_every == 0 or step == steps:
            save_state()
    bar.close()
    vae.eval()
    if encoder_sha256(vae) != source_encoder:
        raise RuntimeError("the encoder changed during the decoder fine-tune (its weights' SHA-256 differs from the "
                           "source's); nothing written")
    psnr = reconstruction_psnr(tok, test)
    meta = {**{k: v for k, v in src_meta.items() if k not in ("train_seconds_this_call",)},
            "heldout_psnr_db": round(psnr, 3), "heldout_frames": len(test),
            "decoder_finetune": {**settings, "source_heldout_psnr_db": src_meta.get("heldout_psnr_db"),
                                 "data": str(data), "encoder_sha256": source_encoder,
                                 "discriminator_hinge_last": round(hinge_avg, 4) if hinge_steps else None,
                                 "discriminator_collapsed": warned,
                                 "train_seconds_this_call": round(time.time() - t0, 1)}}
    assert (scale, shift) == (float(vae.config.scaling_factor), float(vae.config.shift_factor or 0.0))
    save_autoencoder_folder(vae, out, meta)
    atomic_write_text(out / "README.md", _card(meta))
    log(f"decoder fine-tune: held-out reconstruction PSNR {psnr:.2f} dB (source {src_meta.get('heldout_psnr_db')}) "
        f"on {len(test)} test frames -> {out}")
    return meta


def _card(meta: dict) -> str:
    d = meta["decoder_finetune"]
    C, h, w = meta["latent_shape"]
    adv = (f"L1 + MSE + {d['adv_weight']:g} x adaptive-weighted hinge PatchGAN from step {d['disc_start']}"
           if d["adv_weight"] > 0 else "L1 + MSE only")
    return (f"# drnwm autoencoder tokenizer, decoder fine-tuned\n\nThe encoder, `quant_conv` and latent "
            f"scaling of `{d['source']}` (so the same {C} x {h} x {w} latents, and every model trained on them, "
            f"still apply), with its decoder fine-tuned on `{d['data']}` for {d['steps']} steps of batch "
            f"{d['batch_size']}: {adv}, latent noise {d['latent_noise']:g}.\n\nHeld-out reconstruction PSNR "
            f"(test split, {meta['heldout_frames']} frames): **{meta['heldout_psnr_db']:.2f} dB** (source: "
            f"{d['source_heldout_psnr_db']} dB). Use it in place of the source with `--vae-path <this folder>`.\n")
