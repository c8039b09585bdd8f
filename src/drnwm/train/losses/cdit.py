"""The cdit recipe's loss (NWM): each one-shot sample's G goals are G (context, goal) diffusion
examples, each with its own timestep and noise; a sample's loss is the mean over its goals."""

from __future__ import annotations

import torch

from drnwm.train.losses.common import LatentStep, noise_and_t, preview_noise


class CDiTStep(LatentStep):
    """forward(batch) -> mean diffusion loss over the batch's samples (each the mean of its G goals).

    batch: context (B, N, ...), targets (B, G, ...), actions (B, G, 3), rel_t (B, G), sample_key (B,)."""

    def flatten(self, batch):
        """-> keys (B,), context latents (B, N, C, h, w), goal latents (B, G, C, h, w), B, G."""
        keys = batch["sample_key"]
        ctx = self.to_latents(batch["context"], keys)
        tgt = self.to_latents(batch["targets"], keys)
        B, G = tgt.shape[:2]
        return keys, ctx, tgt, B, G

    def forward(self, batch: dict) -> torch.Tensor:
        keys, ctx, tgt, B, G = self.flatten(batch)
        noise, t = noise_and_t(keys, tgt, self.seed, self.diffusion.num_timesteps, per_frame=True)
        x_cond = ctx.repeat_interleave(G, 0)
        y, rel_t = batch["actions"].flatten(0, 1), batch["rel_t"].flatten(0, 1)

        def model_fn(x_t, tt):
            return self.model(x_t, tt, y, x_cond, rel_t)

        out = self.diffusion.training_losses(model_fn, tgt.flatten(0, 1), t.flatten(), noise=noise.flatten(0, 1))
        return out["loss"].float().view(B, G).mean(1).mean()

    @torch.no_grad()
    def preview(self, model, batch: dict):
        """(predicted x0, true x0) images of each sample's first goal, at t = T / 4."""
        keys, ctx, tgt, B, G = self.flatten(batch)
        x0 = tgt[:, 0]
        t = torch.full((B,), self.diffusion.num_timesteps // 4, device=x0.device, dtype=torch.long)
        x_t = self.diffusion.q_sample(x0, t, preview_noise(keys, x0, self.seed))
        out = model(x_t, t, batch["actions"][:, 0], ctx, batch["rel_t"][:, 0])
        pred = self.diffusion.predict_x0(out, x_t, t)
        return self.decode(pred.float()), self.decode(x0.float())
