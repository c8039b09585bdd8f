"""Turn the paper's epipolar masks into boolean SDPA masks for the cross-attentions.

The paper's masks M (B, L_src, L_goal) have rows = source tokens (the geometry frame: the last past
frame for PA, the future anchor for FA) and columns = goal tokens. In attention the goal tokens are
the queries, so the attention mask is the transpose, placed on the geometry frame's key block.
Keys of the other context frames and NWM's extra `bias_k` key stay open. True = may attend.
"""

from __future__ import annotations

import torch


def cross_attention_mask(M: torch.Tensor, n_context: int, geometry_frame: int = -1,
                         n_extra_keys: int = 1) -> torch.Tensor:
    """Boolean attention mask for a cross-attention over `n_context` frames (+ extra keys).

    Args:
        M: (B, L_src, L_goal) bool (or 0/1), rows = source tokens, columns = goal tokens.
        n_context: number of key frames, each with L_src tokens, laid out oldest first.
        geometry_frame: index of the frame M refers to (-1 = the last context frame).
        n_extra_keys: keys appended after the frame tokens (NWM's bias_k: 1).

    Returns:
        (B, L_goal, n_context * L_src + n_extra_keys) bool, True = the query may attend the key.
        A goal token whose geometry block would be all False gets its geometry block unmasked (the
        same rule as "a source row without correspondence stays all ones"), so no query row is
        ever left without keys and SDPA never returns NaN.
    """
    if M.dim() != 3:
        raise ValueError(f"M must be (B, L_src, L_goal), got {tuple(M.shape)}")
    B, L_src, L_goal = M.shape
    frame = geometry_frame % n_context
    block = M.bool().transpose(1, 2)  # (B, L_goal, L_src): query = goal token
    empty = ~block.any(dim=-1, keepdim=True)
    block = block | empty
    out = torch.ones(B, L_goal, n_context * L_src + n_extra_keys, dtype=torch.bool, device=M.device)
    out[:, :, frame * L_src:(frame + 1) * L_src] = block
    return out


def ensure_nonempty_rows(mask: torch.Tensor) -> torch.Tensor:
    """(..., Lq, Lk) bool -> same mask with every all-False query row set all True (no NaN)."""
    return mask | ~mask.any(dim=-1, keepdim=True)
