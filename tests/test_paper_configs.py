"""The paper's four configs (configs/paper/) train: two steps of each, on CPU, with only the sizes
made tiny, so what a GPU user runs cannot rot.

Every other setting is the config's own: the AC-DiT recipe on an NWM-format CDiT checkpoint, the
dataset preset (`data.name`), the SD-VAE tokenizer (a diffusers AutoencoderKL folder, here of random
weights), the mask cache the config reads (built by `build_cache` with kornia's LoFTR, here of
random weights, as `drnwm masks build --matcher loftr` builds it), the optimiser and the mask
hyperparameters. The data is a small dataset in the layout `drnwm data import` writes for that
benchmark: GNM trajectory folders of 320 x 240 JPEGs named the way NWM's splits name them, the
importer's camera.json, DIR/splits/train (what the mask cache covers) and NWM's split folder (what
data.splits_dir reads). A key a paper config has that the code does not know fails the load.
"""

from __future__ import annotations

import argparse

import pytest
import torch
from test_train_common import REPO

from drnwm.train import load_config, train

PAPER = REPO / "configs" / "paper"
BENCHMARKS = ("recon", "scand", "huron", "tartan_drive")
# A trajectory name of each benchmark as NWM's split files write it (docs/datasets/*.md).
TRAJ_NAME = {"recon": "jackal_2019-08-06-14-12-43_19_r00",
             "scand": "random_mdps_A_Spot_Parlin_Parlin_Wed_Nov_10_51_5",
             "huron": "Feb-06-2023-bww8-intloss_00000010_3",
             "tartan_drive": "20210903_heightmaps_2_20210903_43_0"}
# kornia's LoFTR takes ~0.2 s per pair at 32 px on one loaded CPU core (0.5 s at 64 px), and a mask
# cache of the paper's "matches" source runs it 2K + 1 times per chunk start: so 32 px frames
# (SD-VAE's factor 8 -> 4 x 4 latents, patch 1 -> a 4 x 4 token grid) and one trajectory of 9
# frames: context 4, K = 3 goals and the anchor leave the two chunk starts a batch of 2 needs.
IMAGE_SIZE = 32
PATCH_SIZE = 1
GRID = IMAGE_SIZE // 8 // PATCH_SIZE
FRAMES = 9
MAX_JUMP = 4              # anchor samples: two starts with every jump inside the trajectory


def tiny_overrides(name: str, tmp_path, data, masks, sd_vae, nwm) -> list[str]:
    """The only keys the smoke run changes: where the files are (the config's are on a GPU
    machine), the sizes, and the step budget. Everything else trains as the config says."""
    return [
        f"data.root={data}", f"data.splits_dir={data.parent / 'nwm_data_splits' / name}",
        f"masks.cache={masks}", f"tokenizer.path={sd_vae}", f"recipe.init={nwm}",
        f"train.out_dir={tmp_path / 'run'}",
        f"data.image_size={IMAGE_SIZE}", "model.arch=CDiT-micro", f"model.patch_size={PATCH_SIZE}",
        "data.num_workers=0",
        f"recipe.max_jump={MAX_JUMP}",
        "train.steps=2", "train.batch_size=2", "train.device=cpu", "train.threads=1",
        "train.tensorboard=false",
    ]


@pytest.fixture(scope="module")
def sd_vae(tmp_path_factory):
    """A diffusers AutoencoderKL folder of random weights with SD-VAE's downsampling factor 8."""
    from diffusers import AutoencoderKL

    path = tmp_path_factory.mktemp("weights") / "sd-vae-ft-ema"
    AutoencoderKL(block_out_channels=(8, 8, 8, 8), down_block_types=("DownEncoderBlock2D",) * 4,
                  up_block_types=("UpDecoderBlock2D",) * 4, latent_channels=4, layers_per_block=1,
                  norm_num_groups=4, sample_size=IMAGE_SIZE).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def nwm(tmp_path_factory):
    """A CDiT-micro on SD-VAE's 4-channel latents in NWM's .pth.tar layout (the recipe's init)."""
    from drnwm.models import CDiT, cdit_config

    cdit = CDiT(cdit_config("CDiT-micro", input_size=IMAGE_SIZE // 8, in_channels=4, patch_size=PATCH_SIZE))
    path = tmp_path_factory.mktemp("weights") / "cdit_micro.pth.tar"
    torch.save({"model": cdit.state_dict(), "ema": cdit.state_dict(), "opt": {}, "epoch": 0, "train_steps": 0,
                "args": argparse.Namespace(model="CDiT-micro")}, path)
    return path


@pytest.fixture(scope="module")
def loftr(tmp_path_factory):
    """kornia's LoFTR at random weights, saved as the local state dict the matcher loads."""
    from kornia.feature import LoFTR

    path = tmp_path_factory.mktemp("weights") / "loftr_outdoor.ckpt"
    torch.save(LoFTR(pretrained=None).state_dict(), path)
    return path


def benchmark_dataset(root, name: str, dataset_name: str) -> None:
    """A short trajectory in the layout `drnwm data import` writes for the benchmark, plus
    NWM's split folder for it beside the dataset (root.parent / nwm_data_splits / name)."""
    from drnwm.data import layout
    from drnwm.data.config import get_dataset_config
    from drnwm.data.ingest.common import dataset_meta
    from drnwm.data.testing import make_tiny_dataset

    (made,) = make_tiny_dataset(root, n_traj=1, length=FRAMES, size=(320, 240), seed=0, camera_json=False)
    (root / made).rename(root / TRAJ_NAME[name])
    spacing = get_dataset_config(dataset_name).metric_waypoint_spacing
    layout.write_camera_json(root, dataset_meta(dataset_name, spacing))
    layout.write_traj_names(root, "train", [TRAJ_NAME[name]])
    nwm_split = root.parent / "nwm_data_splits" / name / "train"
    nwm_split.mkdir(parents=True)
    (nwm_split / "traj_names.txt").write_text(f"{TRAJ_NAME[name]}\n")


@pytest.mark.parametrize("name", BENCHMARKS)
def test_paper_config_trains_two_steps_at_a_tiny_size(name, tmp_path, sd_vae, nwm, loftr):
    from drnwm.masks.cache import build_cache
    from drnwm.masks.epipolar import MaskConfig

    paper = load_config(PAPER / f"{name}.yaml")  # unknown keys or bad values fail here
    assert paper.recipe.name == "acdit" and paper.model.use_mask and paper.masks.source == "cache"
    assert paper.tokenizer.name == "sd-vae" and paper.data.name is not None

    data = tmp_path / name
    benchmark_dataset(data, name, paper.data.name)
    mask_cfg = MaskConfig(image_size=(IMAGE_SIZE, IMAGE_SIZE), grid=(GRID, GRID), variant=paper.masks.variant)
    masks = build_cache(data, tmp_path / f"{name}-masks", source="matches",
                        matcher_spec={"name": "loftr", "weights_path": str(loftr)}, cfg=mask_cfg,
                        chunk=paper.recipe.chunk_size, workers=1, progress=False)

    out = train(load_config(PAPER / f"{name}.yaml", tiny_overrides(name, tmp_path, data, masks, sd_vae, nwm)))
    assert out["step"] == 2 and torch.isfinite(torch.tensor(out["history"])).all(), out["history"]
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


@pytest.mark.parametrize("name", BENCHMARKS)
def test_paper_config_splits_dir_is_nwms_split_of_its_dataset(name, shared_dir):
    """data.splits_dir, relative to the repository root where the commands run, holds NWM's train
    list of the dataset data.name presets (../shared/nwm_data_splits/<NWM's name>)."""
    cfg = load_config(PAPER / f"{name}.yaml")
    splits = REPO / cfg.data.splits_dir
    assert (splits / cfg.data.split / "traj_names.txt").is_file(), splits
    assert splits.resolve() == (shared_dir / "nwm_data_splits" / cfg.data.name).resolve()
