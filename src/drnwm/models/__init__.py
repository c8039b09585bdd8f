"""NWM-compatible CDiT, the anchor-conditioned AC-DiT, and model files (docs/models.md)."""

from drnwm.models.acdit import ACDiT, ACDiTConfig
from drnwm.models.cdit import CDIT_CONFIGS, CDiT, CDiTConfig, cdit_config, cdit_param_count, count_parameters
from drnwm.models.checkpoint import from_pretrained, load_nwm_checkpoint, save_pretrained

__all__ = ["ACDiT", "ACDiTConfig", "CDIT_CONFIGS", "CDiT", "CDiTConfig", "cdit_config", "cdit_param_count",
           "count_parameters", "from_pretrained", "load_nwm_checkpoint", "save_pretrained"]
