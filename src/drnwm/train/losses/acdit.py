"""The acdit recipe's loss (DR-NWM): one forward over a mixture batch (`data.mixture`), anchor
samples as a CDiT (one jump, no future anchor) and chunk samples with the future anchor, inverse
actions and epipolar masks as the switches ask; the loss is the mean over all samples."""

from __future__ import annotations

import torch

from drnwm.data.mixture import chunk_batches
from drnwm.train.losses.common import LatentStep, noise_and_t, preview_noise


class ACDiTStep(LatentStep):
    """forward(mixture batch) -> mean diffusion loss over all samples (anchor and chunk).

    `use_future` feeds a chunk's future anchor and inverse actions, `use_mask` its masks."""

    def __init__(self, model, diffusion, tokenizer, seed, sample_latents, is_latent, use_future, use_mask):
        super().__init__(model, diffusion, tokenizer, seed, sample_latents, is_latent)
        self.use_future, self.use_mask = use_future, use_mask

    def _anchor_loss(self, b):
        keys = b["sample_key"]
        ctx = self.to_latents(b["context"], keys)
        x0 = self.to_latents(b["targets"], keys)            # (B, 1, C, h, w)
        noise, t = noise_and_t(keys, x0, self.seed, self.diffusion.num_timesteps, per_frame=False)

        def model_fn(x_t, tt):
            return self.model(x_t, tt, b["actions"], b["rel_t"], ctx)

        return self.diffusion.training_losses(model_fn, x0, t, noise=noise)["loss"].float()

    def chunk_inputs(self, b):
        """-> keys (B,), context latents, goal latents (B, K, C, h, w), the model's chunk keywords."""
        keys = b["sample_key"]
        ctx = self.to_latents(b["context"], keys)
        x0 = self.to_latents(b["targets"], keys)
        kw = {}
        if self.use_future:
            kw.update(future=self.to_latents(b["future"][:, None], keys)[:, 0],
                      actions_inv=b["actions_inv"], rel_t_future=b["rel_t_future"])
            if self.use_mask:
                kw["mask_future"] = b["mask_future"]
        if self.use_mask:
            kw["mask_past"] = b["mask_past"]
        return keys, ctx, x0, kw

    def _chunk_loss(self, b):
        keys, ctx, x0, kw = self.chunk_inputs(b)
        noise, t = noise_and_t(keys, x0, self.seed, self.diffusion.num_timesteps, per_frame=False)

        def model_fn(x_t, tt):
            return self.model(x_t, tt, b["actions"], b["rel_t"], ctx, **kw)

        return self.diffusion.training_losses(model_fn, x0, t, noise=noise)["loss"].float()

    def forward(self, batch: dict) -> torch.Tensor:
        total = 0.0
        if batch["anchor"] is not None:
            total = total + self._anchor_loss(batch["anchor"]).sum()
        for part in chunk_batches(batch):
            total = total + self._chunk_loss(part).sum()
        return total / batch["n"].float()

    @torch.no_grad()
    def preview(self, model, batch: dict):
        """(predicted x0, true x0) images of each sample's first goal (chunk samples when the batch
        has them, else anchor samples), at t = T / 4."""
        b = batch["chunk"] if batch["chunk"] is not None else batch["anchor"]
        keys, ctx, x0, kw = self.chunk_inputs(b) if batch["chunk"] is not None else (
            b["sample_key"], self.to_latents(b["context"], b["sample_key"]),
            self.to_latents(b["targets"], b["sample_key"]), {})
        B = x0.shape[0]
        t = torch.full((B,), self.diffusion.num_timesteps // 4, device=x0.device, dtype=torch.long)
        x_t = self.diffusion.q_sample(x0, t, preview_noise(keys, x0, self.seed))
        out = model(x_t, t, b["actions"], b["rel_t"], ctx, **kw)
        pred = self.diffusion.predict_x0(out, x_t, t)
        return self.decode(pred[:, 0].float()), self.decode(x0[:, 0].float())
