"""Trajectory data: GNM-format datasets, NWM actions, sample builders, checks and latent caches."""

from drnwm.data.actions import REL_T_SCALE, from_nwm_action, nwm_action
from drnwm.data.check import Problem, check_dataset
from drnwm.data.config import DatasetConfig, get_dataset_config
from drnwm.data.gnm import GNMDataset
from drnwm.data.latent_cache import LatentCache, encode_dataset
from drnwm.data.layout import load_index, read_traj_names
from drnwm.data.samples import AnchorSamples, ChunkSamples, OneShotSamples

__all__ = [
    "REL_T_SCALE", "nwm_action", "from_nwm_action", "Problem", "check_dataset", "DatasetConfig",
    "get_dataset_config", "GNMDataset", "LatentCache", "encode_dataset", "AnchorSamples",
    "ChunkSamples", "OneShotSamples", "load_index", "read_traj_names",
]
