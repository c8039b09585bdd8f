"""AC-DiT: the Anchor-conditioned Diffusion Transformer (paper, "Anchor-conditioned Diffusion
Transformer"), built on CDiT so every pretrained NWM weight keeps its key and meaning.

Per target frame k of a chunk of K frames:
    xi_k = psi_t + psi_k + psi_a + gamma_cond * (psi_{a^-1} + psi_{k_f})        (gamma_cond = 0 at init)
Per block (x: the K frames' tokens):
    SA  self-attention within each frame                 (CDiT's attn, pretrained)
    PA  cross-attention to the past context, mask M_past  (CDiT's cttn, pretrained, adaLN gate)
    FA  cross-attention to the future anchor, mask M_fut  (new, gate_fut = 0 at init unless gate_fut_init)
    TA  chunk attention across the K frames per token     (new, gate_chunk = 0 at init)
    MLP                                                    (pretrained)
With the new gates and gamma_cond at zero, or with future=None and K=1, AC-DiT is exactly the CDiT
it was built from. New modules are initialised from scratch as the paper says (fresh xavier /
N(0, 0.02) like NWM's own init); `init_new_from_pretrained=True` instead copies the forward
embedders into the inverse ones and cttn into fttn (an option for experiments).

`concat_future=True` (a deviation, like CDiT's `concat_context`; docs/models.md) also adds the
anchor's patch embedding, through a zero-initialised patch embedder, to every noisy chunk token: the
pixel-aligned path from the anchor that FA's zero gate otherwise has to open first (docs/training.md,
"AC-DiT on the autoencoder latents").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
import torch.nn as nn
from torch.utils.checkpoint import checkpoint

from drnwm.models.attention_masks import cross_attention_mask
from drnwm.models.cdit import (ActionEmbedder, CDiT, CDiTBlock, CDiTConfig, CrossAttention, PatchEmbed,
                               SelfAttention, TimestepEmbedder, cdit_config, modulate, plain_layer_norm)
from drnwm.utils.config import strict_from_dict


@dataclass(frozen=True)
class ACDiTConfig:
    cdit: CDiTConfig = CDiTConfig()
    chunk_size: int = 3            # K: frames generated jointly (max for the chunk position embedding)
    use_future: bool = True        # ablation "no future anchor": FA and future conditioning off
    use_mask: bool = True          # ablation "no epipolar mask": masks ignored
    use_chunk_attn: bool = True    # ablation "no chunk attention": TA off
    init_new_from_pretrained: bool = False
    concat_future: bool = False    # deviation: anchor patch embedding added to the chunk tokens
    future_bias_key: bool = True   # FA appends NWM's learnt bias key/value (False: FA attends anchor tokens only)
    gate_fut_init: float = 0.0     # gate_fut's initial value (0: the paper's zero gate; > 0 a deviation)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cdit"] = self.cdit.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ACDiTConfig":
        """The fields of `to_dict`; "cdit" (a mapping, read by CDiTConfig.from_dict, or a CDiTConfig)
        defaults to CDiTConfig()."""
        cfg = strict_from_dict(cls, d)
        return cfg if isinstance(cfg.cdit, CDiTConfig) else replace(cfg, cdit=CDiTConfig.from_dict(cfg.cdit))


_NEW_PREFIXES = ("inv_y_embedder.", "future_time_embedder.", "gamma_cond", "future_pos_embed",
                 "future_concat_embedder.")
_NEW_IN_BLOCK = (".fttn.", ".fut_adaLN_modulation.", ".gate_fut", ".chunk_attn.", ".gate_chunk")


def _is_new_key(name: str) -> bool:
    """True for AC-DiT parameters that CDiT does not have."""
    return name.startswith(_NEW_PREFIXES) or any(s in name for s in _NEW_IN_BLOCK)


class ChunkAttention(nn.Module):
    """Temporal attention across the K frames of a chunk at each token position (TA)."""

    def __init__(self, hidden_size: int, num_heads: int, chunk_size: int):
        super().__init__()
        self.attn = SelfAttention(hidden_size, num_heads)
        self.frame_embed = nn.Parameter(torch.zeros(chunk_size, hidden_size))  # which frame of the chunk

    def forward(self, x: torch.Tensor, K: int) -> torch.Tensor:
        """x (B*K, L, D) -> (B*K, L, D)."""
        BK, L, D = x.shape
        B = BK // K
        seq = x.view(B, K, L, D).transpose(1, 2).reshape(B * L, K, D)
        out = self.attn(plain_layer_norm(seq) + self.frame_embed[:K])
        return out.view(B, L, K, D).transpose(1, 2).reshape(BK, L, D)


class ACDiTBlock(CDiTBlock):
    """CDiTBlock (pretrained keys unchanged) + FA (fttn) + TA (chunk_attn), zero-gated."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float = 4.0, chunk_size: int = 3,
                 future_bias_key: bool = True):
        super().__init__(hidden_size, num_heads, mlp_ratio)
        self.fttn = CrossAttention(hidden_size, num_heads, add_bias_kv=future_bias_key)
        # shift/scale for FA's query and for the anchor tokens, from xi (zero init: plain LN at start)
        self.fut_adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 4 * hidden_size))
        self.gate_fut = nn.Parameter(torch.zeros(hidden_size))
        self.chunk_attn = ChunkAttention(hidden_size, num_heads, chunk_size)
        self.gate_chunk = nn.Parameter(torch.zeros(hidden_size))

    def future_cross_attention(self, x: torch.Tensor, c: torch.Tensor, fut_normed: torch.Tensor,
                               mask: torch.Tensor | None = None) -> torch.Tensor:
        """FA: x (B*K, L, D) attends to the anchor tokens fut_normed (B*K, L, D) (mask (B*K, L, L + 1), or
        (B*K, L, L) without the bias key),
        query and anchor modulated by `fut_adaLN_modulation(c)`, gated by gate_fut."""
        shift_fa_x, scale_fa_x, shift_fa_future, scale_fa_future = self.fut_adaLN_modulation(c).chunk(4, dim=-1)
        q = modulate(plain_layer_norm(x), shift_fa_x, scale_fa_x)
        kv = modulate(fut_normed, shift_fa_future, scale_fa_future)
        return x + self.gate_fut * self.fttn(q, kv, mask)

    def forward(self, x, c, ctx_normed, cross_mask=None, fut_normed=None, fut_mask=None, K: int = 1,
                chunk_attn: bool = True):
        """x (B*K, L, D), c (B*K, D), ctx_normed (B*K, N*L, D), cross_mask (B*K, L, N*L+1) | None,
        fut_normed (B*K, L, D) | None (None: no FA), fut_mask (B*K, L, L+1) | None -> (B*K, L, D)."""
        m = self.modulation(c)
        x = self.self_attention(x, m)
        x = self.past_cross_attention(x, m, ctx_normed, cross_mask)
        if fut_normed is not None:
            x = self.future_cross_attention(x, c, fut_normed, fut_mask)
        if chunk_attn and K > 1:  # over one frame TA would be a plain linear map: skip it
            x = x + self.gate_chunk * self.chunk_attn(x, K)
        return self.mlp_branch(x, m)


class ACDiT(CDiT):
    """forward(x (B,K,C,H,W), t, actions, rel_t, context, future, actions_inv, rel_t_future,
    mask_past, mask_future) -> (B, K, 2C, H, W)."""

    def __init__(self, cfg: ACDiTConfig | CDiTConfig | str = "CDiT-XL/2"):
        if isinstance(cfg, str):
            cfg = ACDiTConfig(cdit=cdit_config(cfg))
        elif isinstance(cfg, CDiTConfig):
            cfg = ACDiTConfig(cdit=cfg)
        self.ac_cfg = cfg
        super().__init__(cfg.cdit)  # CDiT's (pretrained) modules, then _add_modules, then init

    def _make_block(self) -> nn.Module:
        c = self.cfg
        return ACDiTBlock(c.hidden_size, c.num_heads, c.mlp_ratio, self.ac_cfg.chunk_size,
                          future_bias_key=self.ac_cfg.future_bias_key)

    def _add_modules(self) -> None:
        """New: backward-direction conditioning and the anchor's position embedding."""
        h = self.cfg.hidden_size
        self.inv_y_embedder = ActionEmbedder(h, scale=self.cfg.action_scale)
        self.future_time_embedder = TimestepEmbedder(h)
        self.gamma_cond = nn.Parameter(torch.zeros(()))
        self.future_pos_embed = nn.Parameter(torch.zeros(self.cfg.num_patches, h))
        if self.ac_cfg.concat_future:
            self.future_concat_embedder = PatchEmbed(self.cfg.patch_size, self.cfg.in_channels, h)

    def initialize_weights(self) -> None:
        super().initialize_weights()  # CDiT modules + xavier on every new Linear
        for emb in (self.future_time_embedder, self.inv_y_embedder.x_emb, self.inv_y_embedder.y_emb,
                    self.inv_y_embedder.angle_emb):
            nn.init.normal_(emb.mlp[0].weight, std=0.02)
            nn.init.normal_(emb.mlp[2].weight, std=0.02)
        nn.init.normal_(self.future_pos_embed, std=0.02)
        nn.init.zeros_(self.gamma_cond)
        if self.ac_cfg.concat_future:  # zero: the AC-DiT starts as its CDiT, like every new branch
            nn.init.zeros_(self.future_concat_embedder.proj.weight)
            nn.init.zeros_(self.future_concat_embedder.proj.bias)
        for block in self.blocks:
            nn.init.zeros_(block.fut_adaLN_modulation[-1].weight)
            nn.init.zeros_(block.fut_adaLN_modulation[-1].bias)
            nn.init.constant_(block.gate_fut, self.ac_cfg.gate_fut_init)
            nn.init.zeros_(block.gate_chunk)
            nn.init.normal_(block.chunk_attn.frame_embed, std=0.02)

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_cdit(cls, cdit: CDiT, **overrides) -> "ACDiT":
        """An AC-DiT holding a copy of every CDiT weight (new modules at their init values)."""
        model = cls(ACDiTConfig(cdit=cdit.cfg, **overrides))
        missing, unexpected = model.load_state_dict(cdit.state_dict(), strict=False)
        bad = [k for k in missing if not _is_new_key(k)]
        if bad or unexpected:
            raise RuntimeError(f"from_cdit: missing {bad}, unexpected {unexpected}")
        if model.ac_cfg.init_new_from_pretrained:
            model.inv_y_embedder.load_state_dict(cdit.y_embedder.state_dict())
            model.future_time_embedder.load_state_dict(cdit.time_embedder.state_dict())
            with torch.no_grad():
                model.future_pos_embed.copy_(cdit.pos_embed[cdit.cfg.context_size])
            for b_new, b_old in zip(model.blocks, cdit.blocks):
                pa = b_old.cttn.state_dict()
                if b_new.fttn.bias_k is None:  # FA without a bias key takes PA's projections only
                    pa = {k: v for k, v in pa.items() if k not in ("bias_k", "bias_v")}
                b_new.fttn.load_state_dict(pa)
        return model.to(next(cdit.parameters()).device)

    def new_parameters(self) -> list[str]:
        """Names of the parameters CDiT does not have (e.g. for a higher learning rate)."""
        return [n for n, _ in self.named_parameters() if _is_new_key(n)]

    def embed_future(self, future: torch.Tensor) -> torch.Tensor:
        """future (B, C, H, W) -> (B, L, D) LayerNorm'd anchor tokens (step-independent)."""
        return plain_layer_norm(self.x_embedder(future) + self.future_pos_embed)

    def active_branches(self) -> dict:
        """Which zero-initialised branches contribute: {"fa": [per block: gate_fut != 0], "ta": [per
        block: gate_chunk != 0], "inverse": gamma_cond != 0}. A branch whose gate is exactly zero
        adds exactly 0, so inference may skip it (`prepare(branches=)`); training must not (the
        gate gets its gradient through the branch)."""
        return dict(fa=[bool(b.gate_fut.ne(0).any()) for b in self.blocks],
                    ta=[bool(b.gate_chunk.ne(0).any()) for b in self.blocks],
                    inverse=bool(self.gamma_cond.ne(0)))

    # -- one denoising step: prepare (once per conditioning) + step (per diffusion step) --------
    def prepare(self, actions: torch.Tensor | None, rel_t: torch.Tensor, context: torch.Tensor | None,
                future: torch.Tensor | None = None, actions_inv: torch.Tensor | None = None,
                rel_t_future: torch.Tensor | None = None, mask_past: torch.Tensor | None = None,
                mask_future: torch.Tensor | None = None, context_tokens: torch.Tensor | None = None,
                future_tokens: torch.Tensor | None = None, *, K: int | None = None,
                branches: dict | None = None) -> dict:
        """Everything of `forward` that does not depend on (x_t, t), for `step`; forward's arguments
        (K: the chunk length, default rel_t.shape[1]; branches: `active_branches()` to skip the
        zero-gated ones, None = all run).

        Returns a dict with, per frame of the chunk (B*K rows): ctx (B*K, N*L, D) context tokens;
        time, act (B*K, D) embeddings of rel_t and the actions (act None without actions); inverse
        (B*K, D) = gamma_cond * (inv_y_embedder(actions_inv) + future_time_embedder(rel_t_future))
        or None; fut (B*K, L, D) anchor tokens or None; concat (B*K, L, D) or None; cross_mask
        (B*K, L, N*L + 1) and fut_mask (B*K, L, L + 1; L keys without FA's bias key) bool or None; K;
        fa, ta (per block: run FA / TA). forward(x, t, *cond) == step(x, t, prepare(*cond)).
        """
        cfg = self.ac_cfg
        K = rel_t.shape[1] if K is None else K
        use_future = cfg.use_future and (future is not None or future_tokens is not None)
        if K > cfg.chunk_size and cfg.use_chunk_attn:
            raise ValueError(f"chunk of {K} frames exceeds chunk_size {cfg.chunk_size}")
        rep = lambda z: None if z is None else z.repeat_interleave(K, dim=0)  # noqa: E731  (B, ...) -> (B*K, ...)
        branches = branches or dict(fa=[True] * len(self.blocks), ta=[True] * len(self.blocks), inverse=True)

        if context_tokens is None:
            context_tokens = self.embed_context(context)
        out = dict(K=K, ctx=rep(context_tokens), time=self.time_embedder(rel_t.flatten(0, 1)),
                   act=None if actions is None else self.y_embedder(actions.flatten(0, 1)),
                   concat=self.add_terms(rep(self.embed_concat(context)),
                                         self.embed_rays(None if actions is None else actions.flatten(0, 1))),
                   inverse=None, fut=None, cross_mask=None,
                   fut_mask=None, fa=[use_future and f for f in branches["fa"]],
                   ta=[cfg.use_chunk_attn and a for a in branches["ta"]])
        if use_future:
            if actions_inv is None or rel_t_future is None:
                raise ValueError("a future anchor needs actions_inv (B, K, 3) and rel_t_future (B, K)")
            if branches["inverse"]:
                out["inverse"] = self.gamma_cond * (self.inv_y_embedder(actions_inv.flatten(0, 1))
                                                    + self.future_time_embedder(rel_t_future.flatten(0, 1)))
            out["fut"] = rep(future_tokens if future_tokens is not None else self.embed_future(future))
            if cfg.concat_future:
                if future is None:
                    raise ValueError("this AC-DiT adds the anchor by concatenation (concat_future): pass the "
                                     "anchor latent `future`, not only its tokens")
                anchor = rep(self.future_concat_embedder(future))
                out["concat"] = anchor if out["concat"] is None else out["concat"] + anchor
        if cfg.use_mask and mask_past is not None:
            out["cross_mask"] = cross_attention_mask(mask_past.flatten(0, 1), n_context=self.cfg.context_size,
                                                     geometry_frame=-1, n_extra_keys=1)
        if cfg.use_mask and use_future and mask_future is not None:
            out["fut_mask"] = cross_attention_mask(mask_future.flatten(0, 1), n_context=1, geometry_frame=0,
                                                   n_extra_keys=self.blocks[0].fttn.n_extra_keys)
        return out

    def step(self, x: torch.Tensor, t: torch.Tensor, prepared: dict, dtype: torch.dtype | None = None,
             core=None) -> torch.Tensor:
        """One denoising step: x (B, K, C, H, W), t (B,), prepared from `prepare` -> (B, K, 2C, H, W)
        (dtype, core: as CDiT.step)."""
        B, K = x.shape[:2]
        c = self.step_condition(t.repeat_interleave(K, dim=0), prepared)
        h = self.embed_target(x.flatten(0, 1), prepared["concat"])
        out = (core or self.core)(h, c if dtype is None else c.to(dtype), prepared)
        return out.unflatten(0, (B, K))

    def core(self, h: torch.Tensor, c: torch.Tensor, prepared: dict) -> torch.Tensor:
        """Blocks, final layer, unpatchify: h (B*K, L, D), c (B*K, D) -> (B*K, 2C, H, W)."""
        p = prepared
        for i, block in enumerate(self.blocks):
            args = (h, c, p["ctx"], p["cross_mask"], p["fut"] if p["fa"][i] else None, p["fut_mask"], p["K"],
                    p["ta"][i])
            if self.cfg.grad_checkpointing and self.training and torch.is_grad_enabled():
                h = checkpoint(block, *args, use_reentrant=False)
            else:
                h = block(*args)
        return self.unpatchify(self.final_layer(h, c))

    def forward(self, x: torch.Tensor, t: torch.Tensor, actions: torch.Tensor | None, rel_t: torch.Tensor,
                context: torch.Tensor | None, future: torch.Tensor | None = None,
                actions_inv: torch.Tensor | None = None, rel_t_future: torch.Tensor | None = None,
                mask_past: torch.Tensor | None = None, mask_future: torch.Tensor | None = None,
                context_tokens: torch.Tensor | None = None, future_tokens: torch.Tensor | None = None) -> torch.Tensor:
        """
        Args:
            x: (B, K, C, H, W) noisy chunk latents.
            t: (B,) diffusion step (1000-step scale), shared by the chunk.
            actions: (B, K, 3) forward actions (target in the chunk start's frame) or None.
            rel_t: (B, K) target offsets / 128.
            context: (B, N, C, H, W) past frames, oldest first (or pass context_tokens (B, N*L, D)).
            future: (B, C, H, W) future anchor, or None (anchor generation: a CDiT).
            actions_inv: (B, K, 3) target in the anchor's frame (needed with future).
            rel_t_future: (B, K) (target - anchor offset) / 128 (needed with future).
            mask_past: (B, K, L, L) bool, rows = last-context-frame tokens, cols = goal tokens.
            mask_future: (B, K, L, L) bool, rows = anchor tokens, cols = goal tokens.
            future_tokens: (B, L, D) from `embed_future`, to skip recomputing it.
        Returns:
            (B, K, 2C, H, W).
        """
        return self.step(x, t, self.prepare(actions, rel_t, context, future, actions_inv, rel_t_future, mask_past,
                                            mask_future, context_tokens, future_tokens, K=x.shape[1]))
