"""CDiT: NWM's Conditional Diffusion Transformer, state-dict compatible with NWM's checkpoints.

One readable file (DiT style). Every module name below is an NWM state-dict key, so an NWM `ema`
state dict loads strictly: x_embedder.proj, pos_embed, t_embedder.mlp, time_embedder.mlp,
y_embedder.{x_emb,y_emb,angle_emb}.mlp, blocks.N.{attn.qkv, attn.proj, cttn.in_proj_weight,
cttn.in_proj_bias, cttn.bias_k, cttn.bias_v, cttn.out_proj, adaLN_modulation.1, mlp.fc1, mlp.fc2},
final_layer.{linear, adaLN_modulation.1}.

What differs from NWM's code (not its numbers): attention runs through
`torch.nn.functional.scaled_dot_product_attention` (fused kernels, boolean masks), the cross
attention is hand-written with nn.MultiheadAttention's parameter layout so a boolean mask can be
applied without NaN rows, and the context's patch embedding + pos-embed + LayerNorm (`norm_cond`
has no affine parameters, so it is the same in every block) is computed once by `embed_context`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from drnwm.data.actions import from_nwm_action
from drnwm.errors import ConfigError
from drnwm.geometry.camera import Camera, relative_camera_transform
from drnwm.models.attention_masks import ensure_nonempty_rows
from drnwm.utils.config import strict_from_dict


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------
# The range a conditioning scale (rel_t_scale, action_scale) may take: both multiply (or divide)
# an input before its sinusoidal features, so 0 or a negative value silences or mirrors the input
# (action_scale 0: the model ignores its actions), and values far outside this range make the
# features constant or fp32 noise. A bound on nonsense, not advice (NWM: 128 and 1; our configs 1, 100).
SCALE_RANGE = (1e-6, 1e6)
SCALE_FIELDS = ("rel_t_scale", "action_scale")


def scale_problem(name: str, value) -> str | None:
    """Why `value` is no usable conditioning scale `name` (SCALE_RANGE), None when it is one; the
    one check CDiTConfig and the training config's `model.` keys both apply."""
    lo, hi = SCALE_RANGE
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{name} must be a number, got {value!r}"
    if not (math.isfinite(value) and lo <= value <= hi):
        return f"{name} must be a finite number in [{lo:g}, {hi:g}], got {value!r}"
    return None


@dataclass(frozen=True)
class CDiTConfig:
    input_size: int = 28          # latent height = width
    in_channels: int = 4
    patch_size: int = 2
    hidden_size: int = 1152
    depth: int = 28
    num_heads: int = 16
    mlp_ratio: float = 4.0
    context_size: int = 4
    learn_sigma: bool = True
    grad_checkpointing: bool = False  # recompute each block in backward (training memory)
    # Deviation from CDiT (off for NWM checkpoints): the last context frame's patch embedding is
    # added to every noisy target token (= concatenating it channel-wise before the patch
    # embedding), as DIAMOND / GameNGen condition their world models. docs/models.md.
    concat_context: bool = False
    # rel_t = goal offset in frames / rel_t_scale. NWM: 128 (frames 1 and 3 of a chunk then differ by
    # 0.4% of the embedding); 1 feeds the offset in frames to the sinusoids, like the timestep.
    rel_t_scale: float = 128.0
    # The action (dx, dy normalised to [-1, 1], dyaw rad) is multiplied by this before its
    # sinusoidal features (NWM: 1). At 1, actions of a few hundredths (one frame of motion) move
    # the features by well under 1% (the same problem as rel_t / 128): the model cannot see them.
    action_scale: float = 1.0
    # Deviation from CDiT (off for NWM checkpoints): every noisy target token gets the embedding of
    # its own camera ray, as a Plucker line (direction, moment) in the last context frame's camera,
    # computed from the action, so the commanded viewpoint change reaches each token in the geometry
    # of the image instead of one adaLN vector for all (the ray maps of CAT3D / LVSM). Needs the
    # camera of the stored frames and the spacing the actions were normalised with (filled from the
    # dataset by the training recipe). docs/models.md.
    ray_embedding: bool = False
    ray_camera: dict | None = None    # drnwm.geometry.Camera.to_dict() of the frames the model sees
    ray_spacing: float | None = None  # metric_waypoint_spacing of the actions (m)

    @property
    def out_channels(self) -> int:
        return self.in_channels * 2 if self.learn_sigma else self.in_channels

    @property
    def grid_size(self) -> int:
        return self.input_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid_size ** 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CDiTConfig":
        return strict_from_dict(cls, d)

    def __post_init__(self):
        for name in SCALE_FIELDS:
            problem = scale_problem(name, getattr(self, name))
            if problem:
                raise ConfigError(problem)
        if self.input_size % self.patch_size:
            raise ConfigError(f"input_size {self.input_size} is not a multiple of patch_size {self.patch_size}")
        if self.hidden_size % self.num_heads:
            raise ConfigError(f"hidden_size {self.hidden_size} is not a multiple of num_heads {self.num_heads}")
        if self.ray_embedding and (self.ray_camera is None or not self.ray_spacing or self.ray_spacing <= 0):
            raise ConfigError("ray_embedding needs ray_camera (the frames' camera, camera.json) and a positive "
                              f"ray_spacing; got camera {self.ray_camera!r}, spacing {self.ray_spacing!r}")


# NWM's sizes (224 px -> 4x28x28 SD-VAE latents) and tiny CPU sizes (pixel tokenizer).
CDIT_CONFIGS: dict[str, CDiTConfig] = {
    "CDiT-S/2": CDiTConfig(hidden_size=384, depth=12, num_heads=6),
    "CDiT-B/2": CDiTConfig(hidden_size=768, depth=12, num_heads=12),
    "CDiT-L/2": CDiTConfig(hidden_size=1024, depth=24, num_heads=16),
    "CDiT-XL/2": CDiTConfig(hidden_size=1152, depth=28, num_heads=16),
    # tiny presets: 3-channel pixels (or space-to-depth), 16x16 -> 64 tokens
    "CDiT-tiny": CDiTConfig(input_size=16, in_channels=3, hidden_size=128, depth=4, num_heads=4),
    "CDiT-micro": CDiTConfig(input_size=8, in_channels=3, hidden_size=64, depth=2, num_heads=2),
}


def cdit_config(name: str, **overrides) -> CDiTConfig:
    """A preset from CDIT_CONFIGS with fields overridden, e.g. cdit_config("CDiT-tiny", input_size=32)."""
    if name not in CDIT_CONFIGS:
        raise ConfigError(f"unknown model size {name!r}; known: {sorted(CDIT_CONFIGS)}")
    return replace(CDIT_CONFIGS[name], **overrides)


# ----------------------------------------------------------------------------------------------
# Layers
# ----------------------------------------------------------------------------------------------
def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """x (B, L, D), shift/scale (B, D) -> x * (1 + scale) + shift."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def sinusoidal_features(t: torch.Tensor, dim: int = 256, max_period: float = 10000.0) -> torch.Tensor:
    """(...,) scalars -> (..., dim) features, cos half first then sin half (NWM/DiT order).

    Computed in fp32 whatever the autocast dtype (bf16 would alias large timesteps); the caller's
    Linear casts as autocast says.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float().unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[..., :1])], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """Scalar -> 256 sinusoidal features -> Linear, SiLU, Linear. Keys: mlp.0, mlp.2."""

    def __init__(self, hidden_size: int, frequency_embedding_size: int = 256):
        super().__init__()
        self.frequency_embedding_size = frequency_embedding_size
        self.mlp = nn.Sequential(nn.Linear(frequency_embedding_size, hidden_size), nn.SiLU(),
                                 nn.Linear(hidden_size, hidden_size))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """t (B,) -> (B, hidden)."""
        feats = sinusoidal_features(t, self.frequency_embedding_size)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))


class ActionEmbedder(nn.Module):
    """(dx, dy, dyaw) * scale -> concat of three scalar embedders of widths h//3, h//3, h - 2*(h//3)."""

    def __init__(self, hidden_size: int, frequency_embedding_size: int = 256, scale: float = 1.0):
        super().__init__()
        self.scale = float(scale)
        third = hidden_size // 3
        self.x_emb = TimestepEmbedder(third, frequency_embedding_size)
        self.y_emb = TimestepEmbedder(third, frequency_embedding_size)
        self.angle_emb = TimestepEmbedder(hidden_size - 2 * third, frequency_embedding_size)

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        """a (B, 3) -> (B, hidden)."""
        if self.scale != 1.0:
            a = a * self.scale
        return torch.cat([self.x_emb(a[..., 0]), self.y_emb(a[..., 1]), self.angle_emb(a[..., 2])], dim=-1)


class RayEmbedder(nn.Module):
    """Per-token camera rays of the target view, from the action: (B, 3) -> (B, L, D).

    The action is turned back into the target's relative pose (metres, radians) with the training
    spacing; the ray through each token centre of the target camera is expressed in the reference
    (last context) camera as a Plucker line (unit direction d, moment t x d, t = the target camera
    centre), and a zero-initialised MLP maps the 6 numbers to the token width (the model starts as
    its CDiT). Keys: mlp.0, mlp.2.
    """

    def __init__(self, hidden_size: int, grid_size: int, camera: dict, spacing: float):
        super().__init__()
        self.camera = Camera.from_dict(dict(camera))
        self.spacing = float(spacing)
        cam = self.camera
        # token centres in pixels (pixel centres at integers, docs/conventions.md)
        j = (torch.arange(grid_size, dtype=torch.float64) + 0.5) * cam.width / grid_size - 0.5
        i = (torch.arange(grid_size, dtype=torch.float64) + 0.5) * cam.height / grid_size - 0.5
        v, u = torch.meshgrid(i, j, indexing="ij")
        rays = torch.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, torch.ones_like(u)], -1).reshape(-1, 3)
        self.register_buffer("rays", F.normalize(rays, dim=-1).float(), persistent=False)  # (L, 3) target camera
        self.mlp = nn.Sequential(nn.Linear(6, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size))

    def plucker(self, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, 3) -> (B, L, 6): (d, t x d) of every token's ray in the reference camera."""
        rel = from_nwm_action(actions.double(), self.spacing)
        T = relative_camera_transform(rel, torch.zeros_like(rel), self.camera)  # target camera -> reference
        R, t = T[:, :3, :3].float(), T[:, :3, 3].float()
        d = torch.einsum("bij,lj->bli", R, self.rays.to(R.device))
        return torch.cat([d, torch.cross(t.unsqueeze(1).expand_as(d), d, dim=-1)], -1)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        feats = self.plucker(actions)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))


class PatchEmbed(nn.Module):
    """(B, C, H, W) -> (B, (H/p)*(W/p), D) with a conv of kernel = stride = p (key: proj)."""

    def __init__(self, patch_size: int, in_channels: int, hidden_size: int):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, hidden_size, kernel_size=patch_size, stride=patch_size, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


def sdpa_mask(mask: torch.Tensor) -> torch.Tensor:
    """Attention mask for SDPA, per head broadcast.

    mask: (B, Lq, Lk) bool (True = may attend; all-False rows are opened, no NaN), or an additive
    float mask already prepared once per sample (0 / -inf, `drnwm.fastpath.additive_mask`), of
    shape (B, Lq, Lk) or (B, 1, Lq, Lk), used as is -> (B, 1, Lq, Lk).
    """
    if mask.dtype == torch.bool:
        mask = ensure_nonempty_rows(mask)
    return mask.unsqueeze(1) if mask.dim() == 3 else mask


def split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(B, L, D) -> (B, num_heads, L, D / num_heads): the layout SDPA takes (a view, no copy)."""
    B, L, D = x.shape
    return x.view(B, L, num_heads, D // num_heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, heads, L, d) -> (B, L, heads * d), the inverse of `split_heads`."""
    B, H, L, d = x.shape
    return x.transpose(1, 2).reshape(B, L, H * d)


class SelfAttention(nn.Module):
    """timm `Attention` layout (qkv with bias, proj), computed through SDPA."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, L, D), attn_mask (B, L, L) bool | None -> (B, L, D)."""
        B, L, D = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)
        if attn_mask is not None:
            attn_mask = sdpa_mask(attn_mask)
        return self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)))


class CrossAttention(nn.Module):
    """Multi-head cross-attention with nn.MultiheadAttention's parameters (in_proj_weight,
    in_proj_bias, bias_k, bias_v, out_proj) and math (bias_k / bias_v appended as one extra key
    after the projected keys), computed through SDPA with an optional boolean mask.

    Hand-written because nn.MultiheadAttention returns NaN for a query row whose keys are all
    masked and cannot take a per-example boolean mask on its fused path.
    """

    def __init__(self, dim: int, num_heads: int, add_bias_kv: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        if add_bias_kv:
            self.bias_k = nn.Parameter(torch.empty(1, 1, dim))
            self.bias_v = nn.Parameter(torch.empty(1, 1, dim))
        else:
            self.bias_k = self.bias_v = None
        self.out_proj = nn.Linear(dim, dim)
        # nn.MultiheadAttention's own init
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)
        if add_bias_kv:
            nn.init.xavier_normal_(self.bias_k)
            nn.init.xavier_normal_(self.bias_v)

    @property
    def n_extra_keys(self) -> int:
        return 0 if self.bias_k is None else 1

    def forward(self, query: torch.Tensor, kv: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """query (B, Lq, D), kv (B, Lk, D), attn_mask (B, Lq, Lk + n_extra_keys) bool | None
        (True = may attend) -> (B, Lq, D)."""
        q, k, v = self._project(query, kv)
        if attn_mask is not None:
            if attn_mask.shape[-1] != k.shape[1]:
                raise ValueError(f"cross-attention mask has {attn_mask.shape[-1]} keys, expected {k.shape[1]}")
            attn_mask = sdpa_mask(attn_mask)
        out = F.scaled_dot_product_attention(split_heads(q, self.num_heads), split_heads(k, self.num_heads),
                                             split_heads(v, self.num_heads), attn_mask=attn_mask)
        return self.out_proj(merge_heads(out))

    def _project(self, query: torch.Tensor, kv: torch.Tensor):
        """q (B, Lq, D), k and v (B, Lk + n_extra_keys, D): the in-projections, bias_k / bias_v appended."""
        D = query.shape[-1]
        w_q, w_k, w_v = self.in_proj_weight.split(D)
        b_q, b_k, b_v = self.in_proj_bias.split(D)
        q = F.linear(query, w_q, b_q)
        k = F.linear(kv, w_k, b_k)
        v = F.linear(kv, w_v, b_v)
        if self.bias_k is not None:
            B = kv.shape[0]
            k = torch.cat([k, self.bias_k.to(k.dtype).expand(B, 1, D)], dim=1)
            v = torch.cat([v, self.bias_v.to(v.dtype).expand(B, 1, D)], dim=1)
        return q, k, v

    def attention_probs(self, query: torch.Tensor, kv: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """The attention weights forward() applies, explicitly (diagnostics): (B, heads, Lq, Lk + n_extra_keys)."""
        q, k, _ = self._project(query, kv)
        qh, kh = split_heads(q, self.num_heads), split_heads(k, self.num_heads)
        logits = qh @ kh.transpose(-1, -2) / qh.shape[-1] ** 0.5
        if attn_mask is not None:
            logits = logits.masked_fill(~attn_mask[:, None], float("-inf"))
        return logits.softmax(-1)


class Mlp(nn.Module):
    """fc1, tanh-GELU, fc2 (timm Mlp keys)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def plain_layer_norm(x: torch.Tensor) -> torch.Tensor:
    """LayerNorm over the last dim without affine parameters, eps 1e-6 (NWM's norm1/2/3, norm_cond,
    norm_final: the adaLN modulation does the scaling). x (..., D) -> (..., D)."""
    return F.layer_norm(x, x.shape[-1:], eps=1e-6)


class BlockModulation(NamedTuple):
    """The 11 adaLN vectors (B, D) of a CDiT block, in NWM's chunk order."""

    shift_msa: torch.Tensor         # self-attention: LN(x) * (1 + scale) + shift, gated
    scale_msa: torch.Tensor
    gate_msa: torch.Tensor
    shift_ca_xcond: torch.Tensor    # the context tokens (keys / values of PA)
    scale_ca_xcond: torch.Tensor
    shift_ca_x: torch.Tensor        # PA's query, gated
    scale_ca_x: torch.Tensor
    gate_ca_x: torch.Tensor
    shift_mlp: torch.Tensor         # MLP, gated
    scale_mlp: torch.Tensor
    gate_mlp: torch.Tensor


class CDiTBlock(nn.Module):
    """adaLN-Zero block: self-attention over the target tokens, cross-attention to the context
    (PA), MLP; modulated by the 11 chunks of `adaLN_modulation(c)` (`BlockModulation`)."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.attn = SelfAttention(hidden_size, num_heads)
        self.cttn = CrossAttention(hidden_size, num_heads, add_bias_kv=True)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 11 * hidden_size))
        self.mlp = Mlp(hidden_size, int(hidden_size * mlp_ratio))

    def modulation(self, c: torch.Tensor) -> BlockModulation:
        """c (B, D) -> the 11 named (B, D) modulation vectors."""
        return BlockModulation(*self.adaLN_modulation(c).chunk(11, dim=-1))

    def self_attention(self, x: torch.Tensor, m: BlockModulation) -> torch.Tensor:
        return x + m.gate_msa.unsqueeze(1) * self.attn(modulate(plain_layer_norm(x), m.shift_msa, m.scale_msa))

    def past_cross_attention(self, x: torch.Tensor, m: BlockModulation, ctx_normed: torch.Tensor,
                             mask: torch.Tensor | None = None) -> torch.Tensor:
        """PA: x (B, L, D) attends to the context tokens ctx_normed (B, N*L, D) (mask (B, L, N*L + 1))."""
        kv = modulate(ctx_normed, m.shift_ca_xcond, m.scale_ca_xcond)
        q = modulate(plain_layer_norm(x), m.shift_ca_x, m.scale_ca_x)
        return x + m.gate_ca_x.unsqueeze(1) * self.cttn(q, kv, mask)

    def mlp_branch(self, x: torch.Tensor, m: BlockModulation) -> torch.Tensor:
        return x + m.gate_mlp.unsqueeze(1) * self.mlp(modulate(plain_layer_norm(x), m.shift_mlp, m.scale_mlp))

    def forward(self, x: torch.Tensor, c: torch.Tensor, ctx_normed: torch.Tensor,
                cross_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, L, D) target tokens, c (B, D), ctx_normed (B, N*L, D) LayerNorm'd context tokens,
        cross_mask (B, L, N*L + 1) bool | None (or a prepared additive float mask) -> (B, L, D)."""
        m = self.modulation(c)
        x = self.self_attention(x, m)
        x = self.past_cross_attention(x, m, ctx_normed, cross_mask)
        return self.mlp_branch(x, m)


class FinalLayer(nn.Module):
    """LayerNorm (no affine), adaLN shift/scale, Linear(h, p*p*out)."""

    def __init__(self, hidden_size: int, patch_size: int, out_channels: int):
        super().__init__()
        self.linear = nn.Linear(hidden_size, patch_size * patch_size * out_channels)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 2 * hidden_size))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)
        return self.linear(modulate(plain_layer_norm(x), shift, scale))


# ----------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------
class CDiT(nn.Module):
    """NWM's CDiT. forward(x, t, y, x_cond, rel_t) -> (B, 2C, H, W) (eps, variance interpolation)."""


    def __init__(self, cfg: CDiTConfig | str = "CDiT-XL/2"):
        super().__init__()
        if isinstance(cfg, str):
            cfg = cdit_config(cfg)
        self.cfg = cfg
        h = cfg.hidden_size
        self.x_embedder = PatchEmbed(cfg.patch_size, cfg.in_channels, h)
        self.t_embedder = TimestepEmbedder(h)
        self.y_embedder = ActionEmbedder(h, scale=cfg.action_scale)
        self.pos_embed = nn.Parameter(torch.zeros(cfg.context_size + 1, cfg.num_patches, h))
        self.blocks = nn.ModuleList([self._make_block() for _ in range(cfg.depth)])
        self.final_layer = FinalLayer(h, cfg.patch_size, cfg.out_channels)
        self.time_embedder = TimestepEmbedder(h)
        if cfg.concat_context:
            self.concat_embedder = PatchEmbed(cfg.patch_size, cfg.in_channels, h)
        if cfg.ray_embedding:
            self.ray_embedder = RayEmbedder(h, cfg.grid_size, cfg.ray_camera, cfg.ray_spacing)
        self._add_modules()
        self.initialize_weights()

    # Subclass hooks (AC-DiT): the block type, and modules CDiT does not have, added before init.
    def _make_block(self) -> nn.Module:
        return CDiTBlock(self.cfg.hidden_size, self.cfg.num_heads, self.cfg.mlp_ratio)

    def _add_modules(self) -> None:
        pass

    def initialize_weights(self) -> None:
        """NWM's init: xavier Linear, pos_embed N(0, 0.02), embedder MLPs N(0, 0.02), adaLN and
        output layer zero."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_embed, std=0.02)
        for emb in (self.x_embedder, getattr(self, "concat_embedder", None)):
            if emb is not None:
                w = emb.proj.weight.data
                nn.init.xavier_uniform_(w.view(w.shape[0], -1))
                nn.init.zeros_(emb.proj.bias)
        for emb in (self.t_embedder, self.time_embedder, self.y_embedder.x_emb, self.y_embedder.y_emb,
                    self.y_embedder.angle_emb):
            nn.init.normal_(emb.mlp[0].weight, std=0.02)
            nn.init.normal_(emb.mlp[2].weight, std=0.02)
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        for lin in (self.final_layer.adaLN_modulation[-1], self.final_layer.linear):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        if self.cfg.ray_embedding:  # zero output: a CDiT without rays loads and starts unchanged
            nn.init.zeros_(self.ray_embedder.mlp[2].weight)
            nn.init.zeros_(self.ray_embedder.mlp[2].bias)

    # -- pieces a sampler can reuse ------------------------------------------------------------
    def embed_target(self, x: torch.Tensor, concat: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, C, H, W) -> (B, L, D) target tokens with the target row of pos_embed, plus
        `concat` (B, L, D) from `embed_concat` when the model conditions by concatenation."""
        h = self.x_embedder(x) + self.pos_embed[self.cfg.context_size]
        if self.cfg.concat_context and concat is None:
            raise ValueError("this model conditions by concatenation: pass the last context frame")
        return h if concat is None else h + concat  # (AC-DiT's concat_future adds its anchor here too)

    def embed_concat(self, x_cond: torch.Tensor | None) -> torch.Tensor | None:
        """x_cond (B, N, C, H, W) -> (B, L, D) embedding of the last context frame (None when the
        model does not condition by concatenation). Step-invariant: compute once per sample."""
        if not self.cfg.concat_context:
            return None
        if x_cond is None:
            raise ValueError("this model conditions by concatenation: it needs the context frames, not only "
                             "their tokens")
        return self.concat_embedder(x_cond[:, -1])

    def embed_rays(self, y: torch.Tensor | None) -> torch.Tensor | None:
        """y (B, 3) actions -> (B, L, D) ray embedding of the target tokens (None without
        `ray_embedding`). Step-invariant: added to the target tokens with `embed_concat`'s term."""
        if not self.cfg.ray_embedding:
            return None
        if y is None:
            raise ValueError("this model embeds the target's camera rays from the action: pass the action")
        return self.ray_embedder(y)

    @staticmethod
    def add_terms(*terms: torch.Tensor | None) -> torch.Tensor | None:
        """The sum of the terms that are not None (None when all are)."""
        present = [z for z in terms if z is not None]
        return None if not present else sum(present[1:], present[0])

    def embed_context(self, x_cond: torch.Tensor) -> torch.Tensor:
        """x_cond (B, N, C, H, W) -> (B, N*L, D): patch embedding + pos_embed rows 0..N-1 (oldest
        first) + norm_cond. Independent of the diffusion step: compute once per frame, pass as
        `context_tokens` to every denoising step."""
        B, N = x_cond.shape[:2]
        if N != self.cfg.context_size:
            raise ValueError(f"expected {self.cfg.context_size} context frames, got {N}")
        tokens = self.x_embedder(x_cond.flatten(0, 1)).unflatten(0, (B, N)) + self.pos_embed[:N]
        return plain_layer_norm(tokens.flatten(1, 2))

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, p*p*C) -> (B, C, H, W) ("nhwpqc -> nchpwq")."""
        c, p, g = self.cfg.out_channels, self.cfg.patch_size, self.cfg.grid_size
        x = x.reshape(x.shape[0], g, g, p, p, c)
        return torch.einsum("nhwpqc->nchpwq", x).reshape(x.shape[0], c, g * p, g * p)

    # -- one denoising step: prepare (once per conditioning) + step (per diffusion step) --------
    def prepare(self, y: torch.Tensor | None, x_cond: torch.Tensor | None, rel_t: torch.Tensor,
                context_tokens: torch.Tensor | None = None, cross_mask: torch.Tensor | None = None) -> dict:
        """Everything of `forward` that does not depend on (x_t, t), for `step`; same arguments.

        Returns a dict: ctx (B, N*L, D) LayerNorm'd context tokens; time (B, D) = time_embedder(rel_t);
        act (B, D) = y_embedder(y) or None; concat (B, L, D) the per-token terms added to the target
        tokens (last-frame embedding, ray embedding) or None (neither); cross_mask as given.
        forward(x, t, *cond) == step(x, t, prepare(*cond)).
        """
        if context_tokens is None:
            context_tokens = self.embed_context(x_cond)
        return dict(ctx=context_tokens, time=self.time_embedder(rel_t),
                    act=None if y is None else self.y_embedder(y),
                    concat=self.add_terms(self.embed_concat(x_cond), self.embed_rays(y)), cross_mask=cross_mask)

    def step_condition(self, t: torch.Tensor, prepared: dict) -> torch.Tensor:
        """c = t_embedder(t) + time_embedder(rel_t) [+ y_embedder(y)] [+ AC-DiT's inverse term]
        (B, D), summed in that order (the prepared terms come from `prepare`)."""
        c = self.t_embedder(t) + prepared["time"]
        for term in ("act", "inverse"):
            if prepared.get(term) is not None:
                c = c + prepared[term]
        return c

    def step(self, x: torch.Tensor, t: torch.Tensor, prepared: dict, dtype: torch.dtype | None = None,
             core=None) -> torch.Tensor:
        """One denoising step: x (B, C, H, W), t (B,), prepared from `prepare` -> (B, 2C, H, W).

        dtype: cast c to it before the blocks (a copy cast for inference keeps its embedders fp32);
        core: a callable standing in for `self.core` (the fast path's compiled one)."""
        c = self.step_condition(t, prepared)
        h = self.embed_target(x, prepared["concat"])
        return (core or self.core)(h, c if dtype is None else c.to(dtype), prepared)

    def core(self, h: torch.Tensor, c: torch.Tensor, prepared: dict) -> torch.Tensor:
        """The per-step transformer: blocks, final layer, unpatchify. h (B, L, D) target tokens,
        c (B, D) -> (B, 2C, H, W)."""
        ctx, cross_mask = prepared["ctx"], prepared["cross_mask"]
        for block in self.blocks:
            if self.cfg.grad_checkpointing and self.training and torch.is_grad_enabled():
                h = checkpoint(block, h, c, ctx, cross_mask, use_reentrant=False)
            else:
                h = block(h, c, ctx, cross_mask)
        return self.unpatchify(self.final_layer(h, c))

    def forward(self, x: torch.Tensor, t: torch.Tensor, y: torch.Tensor | None, x_cond: torch.Tensor | None,
                rel_t: torch.Tensor, context_tokens: torch.Tensor | None = None,
                cross_mask: torch.Tensor | None = None) -> torch.Tensor:
        """
        Args:
            x: (B, C, H, W) noisy target latent.
            t: (B,) diffusion step on the 1000-step scale.
            y: (B, 3) action (dx, dy normalised, dyaw radians), or None (action-free).
            x_cond: (B, N, C, H, W) context latents, oldest first (ignored if context_tokens given).
            rel_t: (B,) goal offset in frames / cfg.rel_t_scale (`drnwm.data.actions.model_inputs`).
            context_tokens: (B, N*L, D) from `embed_context`, to skip recomputing it.
            cross_mask: (B, L, N*L + 1) bool SDPA mask for the cross-attention (True = attend),
                e.g. from `drnwm.models.attention_masks.cross_attention_mask`.
        Returns:
            (B, 2C, H, W): eps and the variance interpolation value (learn_sigma).
        """
        return self.step(x, t, self.prepare(y, x_cond, rel_t, context_tokens, cross_mask))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def cdit_param_count(cfg: CDiTConfig) -> int:
    """Analytic parameter count (equals count_parameters(CDiT(cfg)); no allocation)."""
    h, p, C, f = cfg.hidden_size, cfg.patch_size, cfg.in_channels, int(cfg.hidden_size * cfg.mlp_ratio)
    lin = lambda i, o: i * o + o  # noqa: E731
    emb = lambda w: lin(256, w) + lin(w, w)  # noqa: E731
    third = h // 3
    n = C * p * p * h + h                                   # x_embedder
    n += (cfg.context_size + 1) * cfg.num_patches * h       # pos_embed
    if cfg.concat_context:
        n += C * p * p * h + h                              # concat_embedder
    n += 2 * emb(h) + 2 * emb(third) + emb(h - 2 * third)   # t, time, action embedders
    if cfg.ray_embedding:
        n += lin(6, h) + lin(h, h)                          # ray_embedder
    block = lin(h, 3 * h) + lin(h, h)                       # self-attention
    block += 3 * h * h + 3 * h + 2 * h + lin(h, h)          # cross-attention (+ bias_k/v)
    block += lin(h, 11 * h) + lin(h, f) + lin(f, h)         # adaLN, mlp
    n += cfg.depth * block
    n += lin(h, p * p * cfg.out_channels) + lin(h, 2 * h)   # final layer
    return n
