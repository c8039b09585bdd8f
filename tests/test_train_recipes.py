"""Both recipes train (loss falls), the paper configs run one step with a tiny stand-in, latents
from the cache give the same losses as encoding on the fly, masks come from a mask cache, and
export writes EMA weights that from_pretrained loads."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from test_train_common import REPO, nwm_like_init, restrict_mask_cache, tiny_dataset, tiny_overrides

from drnwm.train import export_checkpoint, load_config, train
from drnwm.train.checkpoint import load_checkpoint

CDIT_CFG = REPO / "configs" / "synthetic-tiny-cdit.yaml"
ACDIT_CFG = REPO / "configs" / "synthetic-tiny-acdit.yaml"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("train") / "ds")


@pytest.fixture(scope="module")
def base_ckpt(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("base")
    train(load_config(CDIT_CFG, tiny_overrides(data, out, **{"train.steps": 2, "train.ckpt_every": 2})))
    return out / "checkpoint.pt"


def _falls(history, n=8):
    first, last = sum(history[:n]) / n, sum(history[-n:]) / n
    return first, last


def test_cdit_loss_falls(data, tmp_path):
    cfg = load_config(CDIT_CFG, tiny_overrides(data, tmp_path / "run", **{"train.steps": 40, "train.ckpt_every": 40,
                                                                           "train.preview_every": 40}))
    first, last = _falls(train(cfg)["history"])
    assert last < 0.8 * first, (first, last)
    assert (tmp_path / "run" / "previews" / "step_0000040.png").is_file()


def test_acdit_loss_falls(data, base_ckpt, tmp_path):
    cfg = load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "run", **{
        "train.steps": 40, "train.ckpt_every": 40, "train.preview_every": 40, "recipe.init": base_ckpt}))
    first, last = _falls(train(cfg)["history"])
    assert last < 0.8 * first, (first, last)
    assert (tmp_path / "run" / "previews" / "step_0000040.png").is_file()


@pytest.mark.parametrize("name", ["recon", "scand", "huron", "tartan_drive"])
def test_paper_config_runs_one_step_with_a_tiny_stand_in(name, data, tmp_path):
    """The paper's settings with the model, tokenizer, data and NWM checkpoint swapped for tiny ones."""
    from drnwm.models import CDiT, cdit_config

    cdit = CDiT(cdit_config("CDiT-micro", input_size=8, in_channels=12))
    nwm = tmp_path / "cdit_micro.pth.tar"  # NWM's checkpoint layout
    torch.save({"model": cdit.state_dict(), "ema": cdit.state_dict(), "opt": {}, "epoch": 0, "train_steps": 0,
                "args": argparse.Namespace(model="CDiT-micro")}, nwm)
    cfg = load_config(REPO / "configs" / f"{name}.yaml", tiny_overrides(data, tmp_path / "run", **{
        "recipe.init": nwm, "masks.source": "poses", "train.steps": 1, "train.batch_size": 4}))
    assert cfg.recipe.name == "acdit" and cfg.model.use_mask and cfg.recipe.chunk_size == 3
    out = train(cfg)
    assert out["step"] == 1 and torch.isfinite(torch.tensor(out["history"])).all()
    # measured 1.0287 for all four (the tiny overrides replace what differs); an untrained
    # eps-prediction loss is the noise variance, ~1. Bound: 0.8-1.3.
    assert 0.8 < out["history"][0] < 1.3, out["history"]
    # it took a step: weights inherited from the NWM checkpoint changed (from adaLN-zero init only the
    # final layer gets a gradient on step 1; measured: the gates stay exactly 0)
    model = load_checkpoint(tmp_path / "run" / "checkpoint.pt")["model"]
    moved = [k for k, v in cdit.state_dict().items() if k in model and not torch.equal(model[k], v)]
    assert moved, "no weight changed"
    # NB: at 16 px SIFT finds too few past-future matches and every triplet is gated (the mask
    # cache of this dataset: 297 / 297 gated), so these masks are all open; the masked path is
    # exercised with restrictive masks in test_acdit_with_a_mask_cache.


def test_latent_cache_matches_on_the_fly_encoding(data, tmp_path):
    from drnwm.data.latent_cache import encode_dataset
    from drnwm.tokenizers import build_tokenizer

    cache = encode_dataset(data, build_tokenizer({"name": "pixel", "space_to_depth": 2}), out=tmp_path / "lat",
                           progress=False)
    # with the held-out probe too: it must read the same source as training (it once fed images
    # from the dataset to a model that reads latents from the cache, and crashed the run)
    over = {"train.steps": 2, "train.ckpt_every": 2, "train.diag_every": 2, "train.diag_samples": 4,
            "data.diag_split": "train"}
    a = train(load_config(CDIT_CFG, tiny_overrides(data, tmp_path / "a", **over)))
    b = train(load_config(CDIT_CFG, tiny_overrides(data, tmp_path / "b", **over, **{"data.latent_cache": cache})))
    assert a["history"] == pytest.approx(b["history"], rel=1e-5)
    assert a["diagnostics"] == pytest.approx(b["diagnostics"], rel=1e-4)


def test_acdit_with_a_mask_cache(data, tmp_path):
    from drnwm.masks.cache import build_cache
    from drnwm.masks.epipolar import MaskConfig

    cache = build_cache(data, tmp_path / "masks", source="poses", cfg=MaskConfig(image_size=(16, 16), grid=(4, 4)),
                        workers=1, progress=False)
    restricted = restrict_mask_cache(cache, tmp_path / "restricted")
    init = nwm_like_init(tmp_path / "init.pth.tar")  # non-zero adaLN: attention masks can change the output

    def run(name, **masks):
        cfg = load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / name, **{
            "recipe.init": init, "train.steps": 2, "train.ckpt_every": 2, "recipe.chunk_fraction": 1.0, **masks}))
        out = train(cfg)
        assert out["step"] == 2 and torch.isfinite(torch.tensor(out["history"])).all()
        return out["history"], load_checkpoint(tmp_path / name / "checkpoint.pt")["model"]

    opened, m_open = run("open", **{"masks.source": "cache", "masks.cache": cache})  # 16 px: every triplet gated
    none, m_none = run("none", **{"masks.source": "none"})
    narrow, m_narrow = run("narrow", **{"masks.source": "cache", "masks.cache": restricted})
    gate = "blocks.0.gate_fut"
    rel = float((m_narrow[gate] - m_open[gate]).norm() / m_open[gate].norm())
    print(f"losses: open-mask cache {opened}, no masks {none}, identity masks {narrow}; "
          f"{gate} relative change identity vs open {rel:.3g}")
    # all-True masks are exactly no masks: same losses, same weights
    assert opened == none and all(torch.equal(m_open[k], m_none[k]) for k in m_open)
    # identity masks reach the attention. Measured: the second loss moves by 5.6e-6 (1.0137113 vs
    # 1.0137169; the first is unchanged: CDiT's zero-initialised layers hide the masks until one
    # update), and the future-anchor gate of block 0 by a relative 21 %. Bounds: 1e-6 and 5 %.
    assert abs(narrow[1] - opened[1]) > 1e-6 and rel > 0.05 and 0.8 < narrow[1] < 1.3


def test_export_writes_loadable_ema_weights(data, base_ckpt, tmp_path):
    from drnwm.models import from_pretrained

    out = export_checkpoint(base_ckpt, tmp_path / "export", dtype="fp16")
    from safetensors.torch import load_file

    stored = load_file(str(out / "model.safetensors"))
    assert {v.dtype for v in stored.values()} == {torch.float16}
    model, config = from_pretrained(out)
    ck = load_checkpoint(base_ckpt)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v.float(), ck["ema"][k].half().float())
    assert config["dataset"]["image_size"] == 16 and config["dataset"]["camera"] is not None
    assert config["tokenizer"] == {"name": "pixel", "space_to_depth": 2}
    assert config["diffusion"]["num_timesteps"] == 1000 and config["training"]["step"] == 2
    json.dumps(config)  # plain data


def test_cli_export_of_an_acdit_run(data, base_ckpt, tmp_path):
    from typer.testing import CliRunner

    from drnwm.cli import build_app
    from drnwm.models import ACDiT, from_pretrained

    run = tmp_path / "run"
    train(load_config(ACDIT_CFG, tiny_overrides(data, run, **{"recipe.init": base_ckpt, "train.steps": 1})))
    res = CliRunner().invoke(build_app(), ["train", "export", str(run / "checkpoint.pt"), str(tmp_path / "out"),
                                           "--dtype", "bf16"])
    assert res.exit_code == 0, res.output
    model, config = from_pretrained(tmp_path / "out")
    assert isinstance(model, ACDiT) and config["recipe"] == "acdit" and config["training"]["dtype"] == "bf16"
    assert config["masks"]["source"] == "poses" and config["model"]["chunk_size"] == 3


def test_grad_checkpointing_and_accumulation_keep_the_losses(data, tmp_path):
    over = {"train.steps": 2, "train.ckpt_every": 2}
    a = train(load_config(CDIT_CFG, tiny_overrides(data, tmp_path / "a", **over)))
    b = train(load_config(CDIT_CFG, tiny_overrides(data, tmp_path / "b", **over, **{
        "train.grad_checkpointing": "true", "train.grad_accum": 2})))
    assert a["history"] == pytest.approx(b["history"], rel=1e-5)
    wa, wb = load_checkpoint(tmp_path / "a" / "checkpoint.pt")["model"], load_checkpoint(tmp_path / "b" / "checkpoint.pt")["model"]
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-4, atol=1e-6)


def test_new_params_lr_mult_gives_the_new_modules_their_own_lr(data, base_ckpt, tmp_path):
    from drnwm.models import ACDiT, ACDiTConfig, CDiTConfig

    cfg = load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "run", **{
        "recipe.init": base_ckpt, "train.steps": 1, "optim.new_params_lr_mult": 10}))
    train(cfg)
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    old, new = ck["optim"]["param_groups"]
    assert new["lr"] == pytest.approx(10 * old["lr"])
    model = ACDiT(ACDiTConfig(cdit=CDiTConfig.from_dict(ck["dataset_meta"]["model"]["config"]["cdit"])))
    assert len(new["params"]) == len(model.new_parameters()) > 0


def test_new_params_decay_false_keeps_the_new_modules_lr_while_the_backbone_decays(data, base_ckpt, tmp_path):
    lr = 1e-4
    for decay in (True, False):
        run = tmp_path / f"run_{decay}"
        cfg = load_config(ACDIT_CFG, tiny_overrides(data, run, **{
            "recipe.init": base_ckpt, "train.steps": 2, "optim.lr": lr, "optim.warmup_steps": 0,
            "optim.decay_steps": 2, "optim.new_params_lr_mult": 10, "optim.new_params_decay": decay}))
        train(cfg)
        old, new = load_checkpoint(run / "checkpoint.pt")["optim"]["param_groups"]
        assert old["lr"] == pytest.approx(0.0, abs=1e-12)  # the backbone decayed to 0 either way
        assert new["lr"] == (pytest.approx(0.0, abs=1e-12) if decay else pytest.approx(10 * lr))


def test_a_resumed_decay_branch_keeps_each_groups_own_schedule(data, base_ckpt, tmp_path):
    """A constant AC-DiT run resumed into a decay phase with new_params_decay false: the backbone
    decays to 0 and the new modules keep lr x new_params_lr_mult, each group by its own schedule."""
    lr, run = 1e-4, tmp_path / "run"
    base = {"recipe.init": base_ckpt, "train.steps": 2, "train.ckpt_every": 2, "optim.lr": lr,
            "optim.warmup_steps": 0, "optim.new_params_lr_mult": 10, "optim.new_params_decay": False}
    train(load_config(ACDIT_CFG, tiny_overrides(data, run, **base)))
    branch = {**base, "train.steps": 4, "optim.decay_steps": 2}
    train(load_config(ACDIT_CFG, tiny_overrides(data, run, **branch)), resume=True, allow_changes=True)
    old, new = load_checkpoint(run / "checkpoint.pt")["optim"]["param_groups"]
    assert old["lr"] == pytest.approx(0.0, abs=1e-12) and new["lr"] == pytest.approx(10 * lr)


def test_init_new_from_pretrained_reaches_the_model(data, base_ckpt, tmp_path):
    """model.init_new_from_pretrained: FA starts as a copy of the past cross-attention (after one
    step at a negligible lr the two are still equal); the default starts it from scratch."""
    for flag in (True, False):
        run = tmp_path / f"run_{flag}"
        cfg = load_config(ACDIT_CFG, tiny_overrides(data, run, **{
            "recipe.init": base_ckpt, "train.steps": 1, "optim.lr": 1e-12,
            "model.init_new_from_pretrained": flag}))
        train(cfg)
        state = load_checkpoint(run / "checkpoint.pt")["model"]
        same = torch.allclose(state["blocks.0.fttn.in_proj_weight"], state["blocks.0.cttn.in_proj_weight"], atol=1e-8)
        assert same == flag


def test_acdit_run_logs_the_anchor_probe(data, base_ckpt, tmp_path):
    """diag_every on an AC-DiT run: the anchor probe (true / swapped / no anchor, blend, gates, FA
    entropy) is logged and in the summary; an open FA gate makes the swapped anchor matter."""
    cfg = load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "run", **{
        "train.steps": 2, "train.ckpt_every": 2, "train.diag_every": 2, "train.diag_samples": 4,
        "data.diag_split": "train", "recipe.init": base_ckpt}))
    diag = train(cfg)["diagnostics"]
    for k in ("x0_mse_anchor", "x0_mse_anchor_swap", "x0_mse_no_anchor", "x0_mse_blend", "gate_fut", "fa_entropy"):
        assert k in diag and diag[k] == diag[k], k  # present and not NaN
    assert 0.0 < diag["fa_entropy"] <= 1.0 + 1e-6
    # with the gates at ~0 the anchor barely matters yet; opening them must make it matter far more
    from drnwm.train.recipes import build_recipe

    recipe = build_recipe(cfg)
    with torch.no_grad():
        for blk in recipe.model.blocks:
            blk.gate_fut.fill_(1.0)
            blk.fttn.out_proj.weight.normal_(0, 0.5)  # a fresh out projection may start at zero
    opened = recipe.diagnostics(recipe.model)
    assert opened["gate_fut"] == pytest.approx(1.0)
    assert abs(opened["anchor_gap"] - 1.0) > max(10 * abs(diag["anchor_gap"] - 1.0), 1e-5)


def test_cli_summary_of_a_finished_acdit_run_prints_its_anchor_probe(data, base_ckpt, tmp_path):
    """`drnwm train` on an AC-DiT with diagnostics runs to its last step and prints the anchor probe
    (it used to crash in the summary, looking for the CDiT probe's keys, after a finished run)."""
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    over = tiny_overrides(data, tmp_path / "run", **{
        "train.steps": 2, "train.ckpt_every": 2, "train.diag_every": 2, "train.diag_samples": 4,
        "data.diag_split": "train", "recipe.init": base_ckpt})
    res = CliRunner().invoke(build_app(), ["train", "--config", str(ACDIT_CFG), *over])
    assert res.exit_code == 0, res.output
    assert "done: step 2" in res.output and "true anchor" in res.output and "swapped anchor" in res.output


def test_acdit_continues_an_acdit_folder_with_its_masks_switched_on(data, base_ckpt, tmp_path):
    """recipe.init = an exported AC-DiT folder: the run starts from its weights exactly, with this
    config's switches (masks on here); an architecture that differs is refused by name; a masked
    run logs the share of gated mask triplets (16 px: every triplet is gated)."""
    from drnwm.errors import CheckpointError
    from drnwm.models import from_pretrained
    from drnwm.train.recipes import build_recipe

    first = tmp_path / "first"
    train(load_config(ACDIT_CFG, tiny_overrides(data, first, **{
        "recipe.init": base_ckpt, "train.steps": 1, "model.use_mask": "false", "masks.source": "none"})))
    folder = export_checkpoint(first / "checkpoint.pt", tmp_path / "acdit", dtype="fp32", which="model")
    old, _ = from_pretrained(folder)
    assert not old.ac_cfg.use_mask
    cont = {"recipe.init": str(folder), "model.use_mask": "true", "masks.source": "poses",
            "recipe.chunk_fraction": 1.0, "train.steps": 2}
    recipe = build_recipe(load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "cont", **cont)))
    assert recipe.model.ac_cfg.use_mask and recipe.batch_stats is not None
    new_state = recipe.model.state_dict()
    assert all(torch.equal(new_state[k], v) for k, v in old.state_dict().items())
    with pytest.raises(CheckpointError, match="chunk_size"):
        build_recipe(load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "bad", **{**cont, "recipe.chunk_size": 2})))
    out = train(load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "cont", **cont)))
    assert out["step"] == 2
    rows = [json.loads(line) for line in (tmp_path / "cont" / "metrics.jsonl").read_text().splitlines()]
    shares = [r["mask_gated_share"] for r in rows if "loss" in r]
    assert shares == [1.0, 1.0]
    unmasked = [json.loads(line) for line in (first / "metrics.jsonl").read_text().splitlines()]
    assert all("mask_gated_share" not in r for r in unmasked)


PAPER_SCRATCH_CFG = REPO / "configs" / "synthetic-acdit-paper-scratch.yaml"


def test_paper_scratch_acdit_trains_with_exact_masks_and_is_probed(tmp_path):
    """The masks experiment's recipe (AC-DiT from random weights, nothing by concatenation, one
    context frame) with arm C's exact masks, at a tiny size; then `probe anchor` on its export."""
    from drnwm.models.acdit import ACDiT
    from drnwm.probes.anchor import anchor_probe
    from drnwm.synthetic import generate_dataset

    root = tmp_path / "world"
    generate_dataset(root, trajectories=4, frames=24, size=32, seed=0, test_fraction=0.25, val_fraction=0.25,
                     profile="arcs", progress=False)
    over = tiny_overrides(root, tmp_path / "run", **{
        "data.image_size": "32", "model.arch": "CDiT-micro", "model.patch_size": "4", "recipe.max_jump": "8",
        "recipe.init": "scratch", "model.use_mask": "true", "masks.source": "exact", "train.steps": "2",
        "train.ckpt_every": "2", "train.diag_every": "2", "train.diag_samples": "4", "train.batch_size": "8",
        "optim.decay_steps": "0", "recipe.chunk_sizes": "[3, 2, 1]", "recipe.chunk_fraction": "1.0"})
    cfg = load_config(PAPER_SCRATCH_CFG, over)
    assert cfg.data.context_size == 1 and not cfg.model.concat_context and not cfg.model.concat_future
    from drnwm.train.recipes import build_recipe

    recipe = build_recipe(cfg)  # every chunk length is drawn, and a batch collates one sub-batch per length
    batch = recipe.collate([recipe.dataset[i] for i in range(24)])
    assert {k for k, v in batch.items() if k.startswith("chunk") and v is not None} == {"chunk", "chunk2", "chunk1"}
    assert [batch[k]["targets"].shape[1] for k in ("chunk", "chunk2", "chunk1")] == [3, 2, 1]
    out = train(cfg)
    assert out["step"] == 2 and torch.isfinite(torch.tensor(out["history"])).all()
    metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    shares = [m["mask_gated_share"] for m in metrics if "mask_gated_share" in m]
    assert shares and min(shares) < 1.0  # exact correspondences: some triplets are not gated
    folder = export_checkpoint(tmp_path / "run" / "checkpoint.pt", tmp_path / "export", dtype="fp32")
    res = anchor_probe(folder, root, split="val", samples=4, batch=4)
    assert set(res["rows"]) == {"as trained", "swapped anchor", "no anchor", "masks exact", "masks poses"}
    assert all(torch.isfinite(torch.tensor(r["mse"])) for r in res["rows"].values())
    assert res["rows"]["masks exact"]["gated_share"] < 1.0


def test_teacher_forced_chunk_test_pairs_models_chunk_by_chunk(tmp_path):
    """The masks experiment's primary endpoint on a tiny AC-DiT: the same chunks scored for two
    mask settings pair up; the oracle-free numbers are finite where matches exist."""
    from drnwm.data.gnm import GNMDataset
    from drnwm.probes.chunks import chunk_cases, load_chunk_model, paired_relative, teacher_forced_chunks
    from drnwm.synthetic import generate_dataset

    root = tmp_path / "world"
    generate_dataset(root, trajectories=3, frames=16, size=32, seed=1, test_fraction=0.34, val_fraction=0.0,
                     profile="arcs", progress=False)
    over = tiny_overrides(root, tmp_path / "run", **{
        "data.image_size": "32", "model.arch": "CDiT-micro", "model.patch_size": "4", "recipe.max_jump": "4",
        "recipe.init": "scratch", "model.use_mask": "true", "masks.source": "exact", "train.steps": "1",
        "train.ckpt_every": "1", "train.batch_size": "4", "optim.decay_steps": "0", "train.diag_every": "0"})
    train(load_config(PAPER_SCRATCH_CFG, over))
    folder = export_checkpoint(tmp_path / "run" / "checkpoint.pt", tmp_path / "export", dtype="fp32")
    ds = GNMDataset(root)
    cases = chunk_cases(ds, "test", 3, chunk_sizes=(3, 1), seed=0)
    assert [k for _, _, k in cases] == [3, 3, 3, 1, 1, 1]
    wm, trained = load_chunk_model(folder, ds, steps=2)
    assert trained == "exact"
    a = teacher_forced_chunks(wm, ds, cases, progress=False)
    b = teacher_forced_chunks(load_chunk_model(folder, ds, steps=2, masks="off")[0], ds, cases, progress=False)
    assert [len(x["frames"]) for x in a] == [3, 3, 3, 1, 1, 1]
    assert all(np.isfinite(x["psnr"]) for x in a + b)
    same = paired_relative(a, a, "psnr")
    assert same["n"] == 6 and same["change"] == 0.0
    assert paired_relative(a, b, "psnr", K=1)["n_all"] == 3
    # the same through the CLI, and the comparison table
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    run = CliRunner().invoke(build_app(), ["probe", "chunks", "--checkpoint", str(folder), "--data", str(root),
                                           "--out", str(tmp_path / "c.json"), "--chunks", "2", "--chunk-sizes", "2",
                                           "--steps", "2"])
    assert run.exit_code == 0, run.output
    cmp = CliRunner().invoke(build_app(), ["probe", "chunks-compare", str(tmp_path / "c.json"), str(tmp_path / "c.json"),
                                           "--metric", "psnr", "--strip", str(tmp_path / "strip.png")])
    from PIL import Image

    # 2 stored chunks of 2 frames: per chunk a truth row and one row per run, 4 frames (p, 2, anchor) wide
    assert Image.open(tmp_path / "strip.png").size == (4 * 32, 2 * 3 * 32)
    assert cmp.exit_code == 0 and "0.0% [" in cmp.output and "(n=2/2)" in cmp.output, cmp.output
