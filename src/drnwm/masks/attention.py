"""Re-export: the SDPA-mask layout of the epipolar masks is a model concern and lives in
`drnwm.models.attention_masks` (issue 16); this name stays for existing imports."""

from drnwm.models.attention_masks import cross_attention_mask, ensure_nonempty_rows

__all__ = ["cross_attention_mask", "ensure_nonempty_rows"]
