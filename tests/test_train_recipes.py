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
    cfg = load_config(REPO / "configs" / "paper" / f"{name}.yaml", tiny_overrides(data, tmp_path / "run", **{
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
    # the reference rows: the world rendered at the true poses scores (near) the metric's floor
    ref = CliRunner().invoke(build_app(), ["probe", "chunks", "--checkpoint", "oracle", "--data", str(root),
                                           "--out", str(tmp_path / "oracle.json"), "--chunks", "2", "--chunk-sizes", "2"])
    assert ref.exit_code == 0, ref.output
    oracle = json.loads((tmp_path / "oracle.json").read_text())["chunks"]
    assert all(c["psnr"] > 30 for c in oracle), [c["psnr"] for c in oracle]
    cmp = CliRunner().invoke(build_app(), ["probe", "chunks-compare", str(tmp_path / "c.json"), str(tmp_path / "c.json"),
                                           "--metric", "psnr", "--strip", str(tmp_path / "strip.png")])
    from PIL import Image

    # 2 stored chunks of 2 frames: per chunk a truth row and one row per run, 4 frames (p, 2, anchor) wide
    assert Image.open(tmp_path / "strip.png").size == (4 * 32, 2 * 3 * 32)
    assert cmp.exit_code == 0 and "0.0% [" in cmp.output and "(n=2/2)" in cmp.output, cmp.output
    # pooled arms (an arm's training seeds): the metric averaged per chunk, here oracle+model vs model
    c, o = str(tmp_path / "c.json"), str(tmp_path / "oracle.json")
    pooled = CliRunner().invoke(build_app(), ["probe", "chunks-compare", c, f"{c}+{o}", "--metric", "psnr"])
    mine = [x["psnr"] for x in json.loads((tmp_path / "c.json").read_text())["chunks"]]
    want = (np.mean([(m + w["psnr"]) / 2 for m, w in zip(mine, oracle)]) / np.mean(mine) - 1) * 100
    assert pooled.exit_code == 0 and f"{want:+.1f}% [" in pooled.output, pooled.output
    refused = CliRunner().invoke(build_app(), ["probe", "chunks-compare", c, f"{c}+{o}", "--strip",
                                               str(tmp_path / "s2.png")])
    assert refused.exit_code != 0 and "pooled" in str(refused.exception) and refused.output == ""


# ----------------------------------------------------------------------------- probes: hostile pass
# S9 (chunks-compare paired runs on different data), S10 (its reads), S11 (--masks), S12
# (recipe.chunk_sizes), M4 (the swapped anchor within a batch), M9/M10 (probe arguments)


def _probe_main(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """`drnwm ARGS` through the real entry point: (exit code, stdout, stderr)."""
    import sys

    from drnwm.cli import main

    monkeypatch.setattr(sys, "argv", ["drnwm", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        main()
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def _one_line_error(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], (n, err)


@pytest.fixture(scope="module")
def probe_models(tmp_path_factory):
    """A tiny world, its twin with the same trajectory names but another world (world_seed 5), and
    two exported paper-scratch AC-DiTs trained 1 step on it: with exact masks and without masks."""
    from drnwm.synthetic import generate_dataset

    tmp = tmp_path_factory.mktemp("probes")
    kw = dict(trajectories=4, frames=16, size=32, seed=1, test_fraction=0.25, val_fraction=0.25, profile="arcs",
              progress=False)
    root, twin = tmp / "world", tmp / "world5"
    generate_dataset(root, **kw)
    generate_dataset(twin, world_seed=5, **kw)
    folders = {}
    for name, masks in (("exact", {"model.use_mask": "true", "masks.source": "exact"}),
                        ("none", {"model.use_mask": "false", "masks.source": "none"})):
        over = tiny_overrides(root, tmp / f"run_{name}", **{
            "data.image_size": "32", "model.arch": "CDiT-micro", "model.patch_size": "4", "recipe.max_jump": "4",
            "recipe.init": "scratch", "train.steps": "1", "train.ckpt_every": "1", "train.batch_size": "4",
            "optim.decay_steps": "0", "train.diag_every": "0", **masks})
        train(load_config(PAPER_SCRATCH_CFG, over))
        folders[name] = export_checkpoint(tmp / f"run_{name}" / "checkpoint.pt", tmp / f"export_{name}", dtype="fp32")
    return {"root": root, "twin": twin, **folders}


def _chunks_run(monkeypatch, capsys, models, out, *extra, data=None, model="exact"):
    return _probe_main(monkeypatch, capsys, "probe", "chunks", "--checkpoint", models[model],
                       "--data", data or models["root"], "--out", out, "--chunks", "2", "--chunk-sizes", "1",
                       "--steps", "1", "--keep-frames", "0", *extra)


def test_probe_chunks_compare_refuses_runs_made_on_different_data(probe_models, tmp_path, monkeypatch, capsys):
    """S9: one checkpoint scored on two worlds with the same trajectory names (the same chunk list)
    used to pair chunk by chunk (+6.7% [+4.5%, +9.0%] in the hostile pass). `probe chunks` records
    the content fingerprint of what its chunks read and its case list; `chunks-compare` refuses runs
    whose fingerprints or case lists differ, and files without a fingerprint."""
    a, a2, b, few = (tmp_path / n for n in ("a.json", "a2.json", "b.json", "few.json"))
    for out, data, extra in ((a, None, ()), (a2, None, ("--seed", "1")), (b, probe_models["twin"], ()),
                             (few, None, ("--chunks", "1"))):
        code, _, err = _chunks_run(monkeypatch, capsys, probe_models, out, *extra, data=data)
        assert code == 0, err
    code, out, err = _probe_main(monkeypatch, capsys, "probe", "chunks-compare", a, b, "--metric", "psnr")
    _one_line_error(code, err, "different data")  # before: "+x% [..]" over chunks of two different worlds
    code, out, err = _probe_main(monkeypatch, capsys, "probe", "chunks-compare", a, a2, "--metric", "psnr")
    assert code == 0 and "(n=2/2)" in out, err  # same data, same chunks, two noise seeds: they pair
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert [[r["traj"], r["c"], r["K"]] for r in ra["chunks"]] == [[r["traj"], r["c"], r["K"]] for r in rb["chunks"]]
    assert ra["cases"] == rb["cases"] == [[r["traj"], r["c"], r["K"]] for r in ra["chunks"]]  # the same names
    assert ra["data_fingerprint"] != rb["data_fingerprint"]
    assert ra["data_fingerprint"] == json.loads(a2.read_text())["data_fingerprint"]
    code, out, err = _probe_main(monkeypatch, capsys, "probe", "chunks-compare", a, few, "--metric", "psnr")
    _one_line_error(code, err, "different chunk lists")
    old = tmp_path / "old.json"  # written before the fingerprint was recorded
    old.write_text(json.dumps({k: v for k, v in ra.items() if k != "data_fingerprint"}))
    code, out, err = _probe_main(monkeypatch, capsys, "probe", "chunks-compare", a, old, "--metric", "psnr")
    _one_line_error(code, err, "no data fingerprint")


def test_probe_chunks_compare_reads_only_regular_json_run_files(probe_models, tmp_path, monkeypatch, capsys):
    """S10: a FIFO among the runs hung `chunks-compare` (read_text blocks for a writer); missing
    files, bad JSON, a file without `chunks`, a huge file and an unknown --metric are one-line errors."""
    import os
    import subprocess
    import sys

    good = tmp_path / "good.json"
    code, _, err = _chunks_run(monkeypatch, capsys, probe_models, good)
    assert code == 0, err
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    try:  # a separate process: before the fix it blocked forever
        res = subprocess.run([sys.executable, "-m", "drnwm.cli", "probe", "chunks-compare", str(good), str(fifo)],
                             capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    except subprocess.TimeoutExpired:
        pytest.fail("chunks-compare blocked on a FIFO")
    _one_line_error(res.returncode, res.stderr, "FIFO")
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "nochunks.json").write_text(json.dumps({"checkpoint": "x"}))
    with open(tmp_path / "huge.json", "wb") as f:  # sparse: no disk used
        f.truncate((512 << 20) + 1)
    for name, needle in (("missing.json", "no such file"), ("bad.json", "not valid JSON"),
                         ("nochunks.json", "no `chunks`"), ("huge.json", "larger than")):
        code, _, err = _probe_main(monkeypatch, capsys, "probe", "chunks-compare", good, tmp_path / name)
        _one_line_error(code, err, needle)
    code, _, err = _probe_main(monkeypatch, capsys, "probe", "chunks-compare", good, good, "--metric", "bogus")
    _one_line_error(code, err, "--metric")


def test_probe_chunks_masks_are_validated_and_the_applied_ones_recorded(probe_models, tmp_path, monkeypatch,
                                                                         capsys):
    """S11: `--masks matcher` on a model trained without masks ran with no masks while the JSON said
    "matcher", and `--masks bogus` was accepted. Now --masks is one of as trained | exact | matcher |
    off, exact / matcher for a model trained without masks is refused, and the JSON records what
    the world model applied."""
    for model, masks in (("none", "matcher"), ("none", "exact")):
        code, _, err = _chunks_run(monkeypatch, capsys, probe_models, tmp_path / "x.json", "--masks", masks,
                                   model=model)
        _one_line_error(code, err, "trained without epipolar masks")
    code, _, err = _chunks_run(monkeypatch, capsys, probe_models, tmp_path / "x.json", "--masks", "bogus")
    _one_line_error(code, err, "--masks")
    assert not (tmp_path / "x.json").exists()
    for model, masks, applied in (("none", "as trained", "off"), ("none", "off", "off"),
                                  ("exact", "as trained", "exact"), ("exact", "matcher", "matcher"),
                                  ("exact", "off", "off")):
        out = tmp_path / f"{model}_{masks.replace(' ', '_')}.json"
        code, _, err = _chunks_run(monkeypatch, capsys, probe_models, out, "--masks", masks, model=model)
        assert code == 0, err
        rec = json.loads(out.read_text())
        assert (rec["masks"], rec["masks_requested"]) == (applied, masks)


def test_recipe_chunk_sizes_are_exactly_the_lengths_trained(data, base_ckpt, tmp_path):
    """S12: recipe.chunk_sizes [1] with chunk_size 3 also trained chunks of 3. Given, chunk_sizes
    is the set of lengths trained, the first part (kind "chunk") the longest, and chunk_size
    (the model's K) must be its maximum."""
    from drnwm.errors import ConfigError
    from drnwm.train.recipes import build_recipe

    def cfg(**kw):
        return load_config(ACDIT_CFG, tiny_overrides(data, tmp_path / "run", **{"recipe.init": base_ckpt,
                                                                                "recipe.chunk_fraction": 1.0, **kw}))

    with pytest.raises(ConfigError, match=r"recipe.chunk_size must be their maximum 1, got 3"):
        cfg(**{"recipe.chunk_sizes": "[1]", "recipe.chunk_size": 3})
    with pytest.raises(ConfigError, match="maximum 2, got 3"):
        cfg(**{"recipe.chunk_sizes": "[1, 2]", "recipe.chunk_size": 3})
    for sizes, K, kinds in (("[1]", 1, ["chunk"]), ("[1, 2]", 2, ["chunk", "chunk1"]),
                            ("[3, 2, 1]", 3, ["chunk", "chunk2", "chunk1"])):
        recipe = build_recipe(cfg(**{"recipe.chunk_sizes": sizes, "recipe.chunk_size": K}))
        mix = recipe.dataset
        assert mix.kinds == kinds
        lengths = [getattr(p, "chunk_size", None) or p.chunks.chunk_size for p in mix.chunk_parts]
        assert lengths == sorted(lengths, reverse=True) and set(lengths) == set(json.loads(sizes)) and lengths[0] == K
        seen = {len(mix[i]["target_idx"]) for i in range(len(mix)) if mix[i]["kind"] != "anchor"}
        assert seen == set(json.loads(sizes))


def _opened_from_pretrained(monkeypatch):
    """drnwm.probes.anchor.from_pretrained with the future path opened (gates 1, weights perturbed),
    so that the anchor changes the prediction of a 1-step model."""
    import drnwm.probes.anchor as anchor_mod

    real = anchor_mod.from_pretrained

    def opened(path):
        model, cfg = real(path)
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
            for blk in model.blocks:
                blk.gate_fut.fill_(1.0)
        return model, cfg

    monkeypatch.setattr(anchor_mod, "from_pretrained", opened)


def test_probe_anchor_swaps_anchors_across_the_whole_probe_set(probe_models, monkeypatch):
    """M4: the swapped anchor was torch.roll within a batch, so a batch of one swapped nothing
    (the row was exactly the model as trained). Each sample's partner is now drawn from the whole
    probe set (a seeded derangement), whatever the batch size."""
    from drnwm.probes.anchor import anchor_probe

    _opened_from_pretrained(monkeypatch)
    res = anchor_probe(probe_models["none"], probe_models["root"], split="val", samples=3, batch=1, mask_sources=())
    own, swapped = res["per_chunk"]["as trained"], res["per_chunk"]["swapped anchor"]
    assert len(own) == 3 and all(a != b for a, b in zip(own, swapped)), (own, swapped)
    assert res["rows"]["swapped anchor"]["change"] != 0.0
    whole = anchor_probe(probe_models["none"], probe_models["root"], split="val", samples=3, batch=3, mask_sources=())
    assert all(a != b for a, b in zip(whole["per_chunk"]["as trained"], whole["per_chunk"]["swapped anchor"]))
    from drnwm.probes.anchor import swap_partners

    for n in (2, 3, 7, 96):  # a derangement (no sample keeps its own anchor), fixed by the seed
        for seed in (0, 1):
            p = swap_partners(n, seed)
            assert sorted(p) == list(range(n)) and all(p[i] != i for i in range(n))
            assert p == swap_partners(n, seed)


def test_probe_arguments_are_checked_in_one_line(probe_models, tmp_path, monkeypatch, capsys):
    """M9/M10: `probe anchor --samples 0/-1`, `--chunk-size 0`, `--out EXISTING_DIR` and `probe chunks
    --chunk-sizes a|0|-1`, `--chunks -1`, `--steps 0` gave tracebacks or ran something else (-1
    samples dropped one; chunk size 0 fell back to the model's; the folder failed after the run)."""
    ck, root = probe_models["exact"], probe_models["root"]
    anchor = ["probe", "anchor", "--checkpoint", ck, "--data", root]
    (tmp_path / "dir").mkdir()
    for extra, needle in ((["--samples", "0"], "--samples"), (["--samples=-1"], "--samples"),
                          (["--samples", "1"], "--samples"), (["--chunk-size", "0"], "--chunk-size"),
                          (["--chunk-size=-2"], "--chunk-size"),
                          (["--samples", "2", "--out", tmp_path / "dir"], "not a regular file")):
        code, _, err = _probe_main(monkeypatch, capsys, *anchor, *extra)
        _one_line_error(code, err, needle)
    chunks = ["probe", "chunks", "--checkpoint", ck, "--data", root, "--out", tmp_path / "c.json"]
    for extra, needle in ((["--chunk-sizes", "a"], "--chunk-sizes"), (["--chunk-sizes", "0"], "--chunk-sizes"),
                          (["--chunk-sizes=-1"], "--chunk-sizes"), (["--chunk-sizes", "2,2"], "--chunk-sizes"),
                          (["--chunk-sizes", ","], "--chunk-sizes"), (["--chunks=-1"], "chunks per length"),
                          (["--chunks", "0"], "chunks per length"), (["--steps", "0"], "--steps"),
                          (["--keep-frames=-1"], "--keep-frames"), (["--out", tmp_path / "dir"], "not a regular file")):
        code, _, err = _probe_main(monkeypatch, capsys, *chunks, *extra)
        _one_line_error(code, err, needle)
    assert not (tmp_path / "c.json").exists()
    from drnwm.errors import ConfigError
    from drnwm.probes.chunks import chunk_cases

    from drnwm.data.gnm import GNMDataset

    for n, sizes in ((-1, (1,)), (0, (1,)), (2, (0,)), (2, (1, 1)), (2, ())):
        with pytest.raises(ConfigError):
            chunk_cases(GNMDataset(root), "test", n, chunk_sizes=sizes)
