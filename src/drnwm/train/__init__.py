"""Training: CDiT base training and AC-DiT fine-tuning (single process or torchrun DDP), exact
resume, export for inference. See docs/training.md."""

from drnwm.train.config import Config, config_from_dict, load_config, validate_paths
from drnwm.train.export import export_checkpoint
from drnwm.train.trainer import train

__all__ = ["Config", "config_from_dict", "export_checkpoint", "load_config", "train", "validate_paths"]
