"""`drnwm.probes.conditioning`: the held-out conditioning probe on a checkpoint, on two CDiT-micro
runs trained 2 steps on a tiny dataset (seconds on a CPU)."""

from __future__ import annotations

import pytest
from test_train_common import tiny_dataset, tiny_overrides

from drnwm.errors import CheckpointError, ConfigError
from drnwm.probes.conditioning import (check_conditioning_request, format_conditioning_probe, parse_int_pair,
                                       run_conditioning_probe)
from drnwm.train import export_checkpoint, load_config, train

N = 12


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("conditioning")
    data = tiny_dataset(tmp / "ds")
    for name, seed in (("a", 0), ("b", 1)):
        train(load_config(None, tiny_overrides(data, tmp / name, **{"train.steps": 2, "train.seed": seed})))
    return {"data": data, "a": tmp / "a" / "checkpoint.pt", "b": tmp / "b" / "checkpoint.pt",
            "export": export_checkpoint(tmp / "a" / "checkpoint.pt", tmp / "export_a", dtype="fp32")}


def test_a_run_paired_with_itself_differs_by_exactly_zero(runs):
    """Both weights of the checkpoint are probed on the same samples and noise; against itself every
    pair is 0 and wins no sample; another run's weights differ."""
    res = run_conditioning_probe(runs["a"], runs["data"], samples=N, compare=runs["a"])
    assert res["n"] == N and res["split"] == "val" and set(res["weights"]) == {"ema", "model", "other ema",
                                                                             "other model"}
    assert res["weights"]["ema"] == res["weights"]["other ema"]
    for key in ("x0_mse_true", "x0_mse_ctx_swap", "x0_mse_act_swap", "x0_mse_copy_last", "ctx_gap", "act_gap"):
        assert res["weights"]["ema"][key] >= 0
    same = res["paired"]["ema - other ema"]
    assert same["diff"] == 0.0 and (same["ci_low"], same["ci_high"]) == (0.0, 0.0) and same["wins"] == 0
    text = format_conditioning_probe(res)
    assert f"x0-MSE of {N} val samples at t in [500, 1000), the recipe's goal offsets" in text
    assert "ema - other ema: x0-MSE" in text and f"ema better on 0/{N} samples" in text

    other = run_conditioning_probe(runs["a"], runs["data"], samples=N, compare=runs["b"])
    assert other["paired"]["model - other model"]["diff"] != 0.0
    # the same request gives the same figures; another seed other goals, t and noise
    assert other["per_sample"]["ema"] == res["per_sample"]["ema"]
    reseeded = run_conditioning_probe(runs["a"], runs["data"], samples=N, seed=1)
    assert reseeded["per_sample"]["ema"] != res["per_sample"]["ema"]


def test_an_export_is_its_runs_ema_and_the_data_defaults_to_the_runs(runs):
    """An exported folder is probed as "export", with the tokenizer and run config it carries: in
    fp32 it is the run's EMA sample for sample. Without `data` the run's data.root is read."""
    res = run_conditioning_probe(runs["export"], samples=N, split="test", compare=runs["a"])
    assert set(res["weights"]) == {"export", "other ema", "other model"} and res["data"] == str(runs["data"])
    assert res["paired"]["export - other ema"]["diff"] == pytest.approx(0.0, abs=1e-6)


def test_timesteps_and_offsets_choose_what_is_probed(runs):
    low = run_conditioning_probe(runs["a"], runs["data"], samples=N, t_range=(0, 250))
    assert low["t_range"] == [0, 250] and "t in [0, 250)" in format_conditioning_probe(low)
    recipe = run_conditioning_probe(runs["a"], runs["data"], samples=N)
    short = run_conditioning_probe(runs["a"], runs["data"], samples=N, offsets=(1, 4))
    assert "goals 1-4 frames ahead" in format_conditioning_probe(short)
    assert short["per_sample"]["ema"] != recipe["per_sample"]["ema"]
    with pytest.raises(ConfigError, match="the schedule has 1000 timesteps"):
        run_conditioning_probe(runs["a"], runs["data"], samples=N, t_range=(0, 2000))


@pytest.mark.parametrize("request_, words", [
    (dict(samples=1), "--samples"),
    (dict(samples=True), "--samples"),
    (dict(samples=4, t_range=(250, 0)), "--t-range"),
    (dict(samples=4, offsets=(4, 1)), "--offsets"),
    (dict(samples=4, offsets=(0, 4)), "--offsets"),
])
def test_bad_requests_are_refused_before_anything_loads(tmp_path, request_, words):
    with pytest.raises(ConfigError, match=words):
        check_conditioning_request(**request_)
    with pytest.raises(ConfigError, match=words):  # the missing checkpoint is never opened
        run_conditioning_probe(tmp_path / "missing.pt", **request_)
    assert parse_int_pair("0,250", ",", "--t-range") == (0, 250)
    with pytest.raises(ConfigError, match="--offsets must be LO-HI"):
        parse_int_pair("1-4-9", "-", "--offsets")


def test_an_unknown_checkpoint_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        run_conditioning_probe(tmp_path / "missing.pt", samples=4)
