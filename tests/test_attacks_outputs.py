"""Attacks on the outputs of `eval merge`, `plan` and `plan-compare`: results that mix data, stale
files counted as cases, inputs overwritten, and case files that are not what they claim."""

from __future__ import annotations

import json
import math
import os
import shutil
import threading

import pytest
import torch
from typer.testing import CliRunner

from drnwm.cli import build_app
from drnwm.errors import ConfigError, DataError, OutputError
from drnwm.eval.results import load_results
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.runner import run_eval
from drnwm.rollout.oracle import OracleWorldModel
from drnwm.synthetic import generate_dataset


def _world(root, world_seed=0, trajectories=4, frames=72, size=16, test_fraction=0.5):
    generate_dataset(root, trajectories=trajectories, frames=frames, size=size, seed=0, world_seed=world_seed,
                     test_fraction=test_fraction, progress=False)
    return root


class NoisyOracle(OracleWorldModel):
    """The oracle plus noise from the rollout's generator: every seed scores differently."""

    def generate(self, requests, generator=None):
        return [(f + 0.1 * torch.randn(f.shape, generator=generator)).clamp(0, 1) for f in super().generate(requests)]


def _eval(root, out, seeds, baselines=True):
    base = OracleWorldModel.from_dir(root)
    wm = NoisyOracle(base.render_fn, base.image_size, base.camera)
    cfg = EvalConfig(checkpoint="noisy-oracle", data=str(root), out=str(out), seeds=seeds, horizons=[1, 2],
                     protocols=["time"], cases=4, fid=False, geometric=False, progress=False, bootstrap=50,
                     baselines=baselines)
    run_eval(cfg, MetricSet(fid=False), world_model=wm)
    return out


def _invoke(*args):
    return CliRunner().invoke(build_app(), [str(a) for a in args])


def _one_line_error(res, kind):
    assert res.exit_code != 0, res.output
    assert isinstance(res.exception, kind), repr(res.exception)
    assert "\n" not in str(res.exception)
    return str(res.exception)


# ---- S4: eval merge of seed runs scored on different data

def test_merge_refuses_seed_runs_on_a_dataset_regenerated_in_place(tmp_path):
    data = _world(tmp_path / "data")
    s0 = _eval(data, tmp_path / "s0", [0])
    shutil.copytree(data, tmp_path / "copy")  # the same data at another path
    _world(data, world_seed=1)  # same names, lengths and index: only the contents change
    s1 = _eval(data, tmp_path / "s1", [1], baselines=False)  # a later seed without the reference rows
    res = _invoke("eval", "merge", s0, s1, "--out", tmp_path / "merged")
    assert "other data" in _one_line_error(res, ConfigError)
    assert not (tmp_path / "merged" / "results.json").exists()
    # the fingerprint is of the contents, not of the path: a copy of the first data merges
    s1c = _eval(tmp_path / "copy", tmp_path / "s1c", [1], baselines=False)
    res = _invoke("eval", "merge", s0, s1c, "--out", tmp_path / "merged")
    assert res.exit_code == 0, res.output + repr(res.exception)
    assert json.loads((tmp_path / "merged" / "results.json").read_text())["config"]["seeds"] == [0, 1]


def _two_seed_runs(tmp_path):
    data = _world(tmp_path / "data")
    return _eval(data, tmp_path / "s0", [0]), _eval(data, tmp_path / "s1", [1])


def test_merge_checks_the_reference_rows_it_drops_from_later_runs(tmp_path):
    s0, s1 = _two_seed_runs(tmp_path)
    path = s1 / "results.json"
    good = path.read_text()
    # a later run's copy-last row that is not the kept one: dropping it unchecked would hide it
    edited = json.loads(good)
    edited["protocols"]["time"]["references"]["copy_last"]["per_case"]["1"]["psnr"][0][0] += 3.0
    path.write_text(json.dumps(edited))
    res = _invoke("eval", "merge", s0, s1, "--out", tmp_path / "m1")
    assert "reference rows differ" in _one_line_error(res, DataError)
    path.write_text(good)
    assert _invoke("eval", "merge", s0, s1, "--out", tmp_path / "m2").exit_code == 0


def test_merge_refuses_results_without_a_data_fingerprint(tmp_path):
    s0, s1 = _two_seed_runs(tmp_path)
    # a results.json from before data fingerprints: refused with what to do, never merged blind
    edited = json.loads((s1 / "results.json").read_text())
    edited["protocols"]["time"].pop("data_sha256", None)
    (s1 / "results.json").write_text(json.dumps(edited))
    res = _invoke("eval", "merge", s0, s1, "--out", tmp_path / "m")
    assert "re-run" in _one_line_error(res, ConfigError)


# ---- M: eval merge --out INPUT

def test_merge_refuses_an_out_that_is_one_of_its_inputs(tmp_path):
    data = _world(tmp_path / "data")
    s0, s1 = _eval(data, tmp_path / "s0", [0]), _eval(data, tmp_path / "s1", [1])
    before = {p: p.read_bytes() for p in (s0 / "results.json", s1 / "results.json", s0 / "strips.npz")}
    for args in ((s0, s1, "--out", s0), (s0 / "results.json", s1, "--out", s0), (s0, s1, "--out", s1 / ".")):
        res = _invoke("eval", "merge", *args)
        assert "overwrite" in _one_line_error(res, ConfigError)
    assert {p: p.read_bytes() for p in before} == before
    assert not (s0 / "report").exists() and not (s1 / "report").exists()


# ---- S5: plan / plan-compare and stale case files

@pytest.fixture(scope="module")
def plan_data(tmp_path_factory):
    return _world(tmp_path_factory.mktemp("plan") / "data", trajectories=3, frames=72, size=8, test_fraction=0.34)


def _plan(data, out, *extra):
    args = ["plan", "--checkpoint", "oracle", "--data", data, "--cost", "pixel", "--iterations", "1",
            "--horizon", "2s", "--out", out, *extra]
    res = _invoke(*args)
    assert res.exit_code == 0, res.output + repr(res.exception)
    return out


def test_replanning_with_fewer_cases_leaves_no_stale_case_for_plan_compare(plan_data, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _plan(plan_data, a, "--cases", "3", "--seed", "1")
    _plan(plan_data, b, "--cases", "3", "--seed", "2")
    # the same planner, re-planned into both folders on 2 cases: nothing may differ between them
    _plan(plan_data, a, "--cases", "2", "--seed", "0")
    _plan(plan_data, b, "--cases", "2", "--seed", "0")
    res = _invoke("plan-compare", a, b, "--out", tmp_path / "t4")
    assert res.exit_code == 0, res.output + repr(res.exception)
    table = json.loads((tmp_path / "t4" / "table4_planning.json").read_text())
    assert {m: p["diff"] for m, p in table["rows"][1]["paired"].items()} == {"ate_m": 0.0, "fde_m": 0.0, "rpe_m": 0.0}
    assert table["n_cases"] == 2
    assert sorted(p.name for p in a.glob("case_*.json")) == ["case_0000.json", "case_0001.json"]
    # a file dropped into a plan folder afterwards is not one of its cases
    extra = json.loads((a / "case_0000.json").read_text())
    extra.update(case=7, time=extra["time"] + 1)
    (a / "case_0007.json").write_text(json.dumps(extra))
    assert _invoke("plan-compare", a, b, "--out", tmp_path / "t4").exit_code == 0


def test_plan_and_plan_compare_refuse_folders_they_did_not_write(plan_data, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine\n")
    res = _invoke("plan", "--checkpoint", "oracle", "--data", plan_data, "--cost", "pixel", "--iterations", "1",
                  "--horizon", "2s", "--cases", "1", "--out", mine)
    assert "did not write" in _one_line_error(res, OutputError)
    assert sorted(os.listdir(mine)) == ["notes.txt"]
    a = _plan(plan_data, tmp_path / "a", "--cases", "1")
    kept = sorted(os.listdir(a))
    res = _invoke("plan-compare", a, a, "--out", a)  # Table 4 written into a plan folder
    _one_line_error(res, OutputError)
    assert sorted(os.listdir(a)) == kept


def test_plan_compare_refuses_plans_made_on_other_data(tmp_path):
    data = _world(tmp_path / "data", trajectories=3, frames=72, size=8, test_fraction=0.34)
    a = _plan(data, tmp_path / "a", "--cases", "2")
    _world(data, world_seed=1, trajectories=3, frames=72, size=8, test_fraction=0.34)
    b = _plan(data, tmp_path / "b", "--cases", "2")
    res = _invoke("plan-compare", a, b, "--out", tmp_path / "t4")
    assert "other data" in _one_line_error(res, DataError)


def test_plan_append_adds_cases_only_to_the_same_run_on_unchanged_data(tmp_path):
    data = _world(tmp_path / "data", trajectories=3, frames=72, size=8, test_fraction=0.34)
    a = _plan(data, tmp_path / "a", "--case", "0", "--case", "1")
    whole = _plan(data, tmp_path / "whole", "--case", "0", "--case", "1", "--case", "2")
    _plan(data, a, "--case", "2", "--append")  # two batches of one run = that run in one go
    res = _invoke("plan-compare", whole, a, "--out", tmp_path / "t4")
    assert res.exit_code == 0, res.output + repr(res.exception)
    table = json.loads((tmp_path / "t4" / "table4_planning.json").read_text())
    assert table["n_cases"] == 3 and all(p["diff"] == 0.0 for p in table["rows"][1]["paired"].values())
    res = _invoke("plan", "--checkpoint", "oracle", "--data", data, "--cost", "pixel", "--iterations", "1",
                  "--horizon", "2s", "--case", "3", "--seed", "5", "--append", "--out", a)
    assert "seed" in _one_line_error(res, ConfigError)
    _world(data, world_seed=1, trajectories=3, frames=72, size=8, test_fraction=0.34)
    res = _invoke("plan", "--checkpoint", "oracle", "--data", data, "--cost", "pixel", "--iterations", "1",
                  "--horizon", "2s", "--case", "3", "--append", "--out", a)
    assert "changed" in _one_line_error(res, ConfigError)
    # refused before anything was written: the run is still whole and comparable
    assert _invoke("plan-compare", whole, a, "--out", tmp_path / "t4").exit_code == 0


# ---- M: plan-compare on a missing metric, a NaN case, a FIFO

def _edit_case(folder, name, edit):
    row = json.loads((folder / name).read_text())
    edit(row)
    (folder / name).write_text(json.dumps(row))  # json writes NaN as NaN, as Python's json reads it


@pytest.fixture
def two_plans(plan_data, tmp_path):
    return (_plan(plan_data, tmp_path / "a", "--cases", "2"),
            _plan(plan_data, tmp_path / "b", "--cases", "2", "--seed", "1"))


def test_plan_compare_refuses_a_case_without_a_metric_in_one_line(two_plans, tmp_path):
    a, b = two_plans
    _edit_case(b, "case_0001.json", lambda r: r["planned"].pop("rpe_m"))
    res = _invoke("plan-compare", a, b, "--out", tmp_path / "t")
    assert "rpe_m" in _one_line_error(res, DataError)


def test_plan_compare_refuses_a_nan_case_in_one_line(two_plans, tmp_path):
    a, b = two_plans
    _edit_case(b, "case_0001.json", lambda r: r["planned"].update(fde_m=math.nan))
    res = _invoke("plan-compare", a, b, "--out", tmp_path / "t")
    assert "fde_m is nan" in _one_line_error(res, DataError)
    assert not (tmp_path / "t" / "table4_planning.md").exists()


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_plan_compare_does_not_hang_on_a_fifo(two_plans):
    from drnwm.planning.compare import compare_plans

    a, b = two_plans
    (b / "case_0001.json").unlink()
    os.mkfifo(b / "case_0001.json")
    result = {}

    def run():
        try:
            result["ok"] = compare_plans([a, b])
        except Exception as e:  # noqa: BLE001 - the test inspects it
            result["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(30)
    hung = t.is_alive()
    if hung:  # unblock the reader (a writer that closes at once: it reads EOF) so the test can end
        os.close(os.open(b / "case_0001.json", os.O_WRONLY | os.O_NONBLOCK))
        t.join(30)
    assert not hung, "plan-compare blocked on a FIFO"
    err = result.get("error")
    assert isinstance(err, DataError) and "FIFO" in str(err) and "\n" not in str(err), repr(err)
