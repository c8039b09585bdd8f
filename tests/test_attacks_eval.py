"""Hostile inputs to `drnwm eval` / `eval merge` / `rollout` / `plan` and the notebook API: each is a
one-line error of the package or a correct result, never a traceback, a silently wrong number
(noise scored as predictions, a case counted twice, a fake spread over seeds) or a folder that
mixes two runs.

- S13: `eval merge --out` onto another run, a dataset, or inside an input's folder;
- S15: sampler steps < 1 (pure noise scored, or ZeroDivisionError) or beyond the diffusion's timesteps;
- S16: index files naming one case twice (duplicate rows, `traj/` aliases, 20.0 for 20);
- S17: `--seeds 0,0` (a fake spread over two identical seeds);
- S19: a shorter rollout into an earlier rollout's folder (stale frames beside its summary);
- S21: a checkpoint trained with one context frame (every command fed the dataset's four);
- M9: `--horizons nan`, `--cases 0`, `--bootstrap 0`.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import drnwm
from drnwm.cli import build_app
from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError, DataError, DrnwmError, OutputError
from drnwm.eval.merge import merge_seed_runs
from drnwm.eval.results import load_results
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.runner import run_eval
from drnwm.rollout.oracle import OracleWorldModel
from drnwm.synthetic import generate_dataset

from test_train_common import REPO, tiny_overrides  # noqa: E402

PAPER_SCRATCH_CFG = REPO / "configs" / "synthetic-acdit-paper-scratch.yaml"


def _invoke(*args):
    return CliRunner().invoke(build_app(), [str(a) for a in args])


def _ok(res):
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res


def _one_line_error(res, kind=DrnwmError) -> str:
    assert res.exit_code != 0, res.output
    assert isinstance(res.exception, kind), repr(res.exception)
    assert "\n" not in str(res.exception)
    return str(res.exception)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny synthetic world (16 px, 72-frame trajectories: long enough for the time protocol)."""
    root = tmp_path_factory.mktemp("attackeval") / "world"
    generate_dataset(root, trajectories=4, frames=72, size=16, seed=1, test_fraction=0.5, val_fraction=0.0,
                     profile="arcs", progress=False)
    return root


@pytest.fixture(scope="module")
def ctx1_checkpoint(world, tmp_path_factory):
    """An AC-DiT trained (1 step) with `data.context_size=1` (the paper-scratch recipe) and exported."""
    from drnwm.train import export_checkpoint, load_config, train

    tmp = tmp_path_factory.mktemp("ctx1")
    over = tiny_overrides(world, tmp / "run", **{
        "model.arch": "CDiT-micro", "recipe.max_jump": "4", "recipe.init": "scratch", "train.steps": "1",
        "train.ckpt_every": "1", "train.batch_size": "4", "optim.decay_steps": "0", "train.diag_every": "0"})
    cfg = load_config(PAPER_SCRATCH_CFG, over)
    assert cfg.data.context_size == 1
    train(cfg)
    return export_checkpoint(tmp / "run" / "checkpoint.pt", tmp / "export", dtype="fp32")


class NoisyOracle(OracleWorldModel):
    """The oracle plus noise from the rollout's generator: every seed scores differently."""

    def generate(self, requests, generator=None):
        return [(f + 0.1 * torch.randn(f.shape, generator=generator)).clamp(0, 1) for f in super().generate(requests)]


def _eval(root, out, seeds, baselines=True):
    base = OracleWorldModel.from_dir(root)
    wm = NoisyOracle(base.render_fn, base.image_size, base.camera)
    cfg = EvalConfig(checkpoint="noisy-oracle", data=str(root), out=str(out), seeds=seeds, horizons=[1],
                     protocols=["time"], cases=3, fid=False, geometric=False, progress=False, bootstrap=100,
                     baselines=baselines)
    run_eval(cfg, MetricSet(fid=False), world_model=wm)
    return Path(out)


def _eval_cli(world, out, *extra):
    return _invoke("eval", "--checkpoint", "oracle", "--data", world, "--out", out, "--protocol", "time",
                   "--horizons", "1", "--seeds", "0", "--cases", "2", "--no-fid", "--no-geometric", "--no-flow",
                   "--bootstrap", "100", *extra)


# ---- S13: eval merge --out


def _snapshot(folder: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_merge_out_is_never_another_run_a_dataset_or_inside_an_input(world, tmp_path):
    s0, s1, s2 = (_eval(world, tmp_path / f"s{i}", [i]) for i in range(3))
    runs = (s0, s1, s2)
    before = {r: _snapshot(r) for r in runs}
    data_before = _snapshot(world)
    for out, why in ((s2, "another evaluation run"), (world, "dataset"), (world / "evals" / "m", "dataset"),
                     (world / "traj_0000", "dataset"), (s0 / "report", "input run"), (s0 / "new", "input run")):
        res = _invoke("eval", "merge", s0, s1, "--out", out)
        assert why in _one_line_error(res, ConfigError), (out, res.exception)
    assert {r: _snapshot(r) for r in runs} == before  # es2's results.json and the inputs' reports unchanged
    assert _snapshot(world) == data_before and not (world / "results.json").exists()
    assert not (world / "evals").exists() and not (s0 / "new").exists()
    # a folder of the user's files is refused too; a new folder, and then the merge's own output again, are fine
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    _one_line_error(_invoke("eval", "merge", s0, s1, "--out", tmp_path / "mine"), ConfigError)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    out = tmp_path / "merged"
    _ok(_invoke("eval", "merge", s0, s1, "--out", out))
    assert json.loads((out / "results.json").read_text())["merged_from"]
    (out / "report" / "stale.png").write_bytes(b"x")  # from an earlier merge: replaced, not kept beside the new
    _ok(_invoke("eval", "merge", s0, s1, s2, "--out", out))
    assert load_results(out)["config"]["seeds"] == [0, 1, 2]
    assert not (out / "report" / "stale.png").exists() and (out / "report" / "report.md").is_file()
    (tmp_path / "empty").mkdir()
    _ok(_invoke("eval", "merge", s0, s1, "--out", tmp_path / "empty"))


# ---- S15: sampler steps


@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
@pytest.mark.parametrize("steps", [-1, 0, 1001, 2.5, True])
def test_sampler_refuses_steps_outside_1_to_the_timesteps(kind, steps):
    from drnwm.diffusion import make_sampler

    with pytest.raises(ConfigError, match="sampler steps"):
        make_sampler(kind, steps)
    assert len(make_sampler(kind, 1).timesteps) == 1 and len(make_sampler(kind, 1000).timesteps) == 1000
    with pytest.raises(ConfigError, match="1 to 10 "):
        make_sampler(kind, 11, num_train_timesteps=10)


@pytest.mark.parametrize("steps", ["-3", "0"])
def test_every_command_refuses_bad_steps_in_one_line(world, ctx1_checkpoint, tmp_path, steps):
    res = _invoke("rollout", "--checkpoint", ctx1_checkpoint, "--data", world, "--horizon", "4", "--steps", steps,
                  "--out", tmp_path / "ro")
    assert "sampler steps" in _one_line_error(res, ConfigError)  # was: noise frames written (or ZeroDivisionError)
    assert not (tmp_path / "ro" / "frames").exists()
    res = _invoke("eval", "--checkpoint", ctx1_checkpoint, "--data", world, "--out", tmp_path / "ev", "--protocol",
                  "time", "--horizons", "1", "--seeds", "0", "--cases", "1", "--steps", steps, "--no-fid",
                  "--no-geometric", "--no-flow")
    assert "sampler steps" in _one_line_error(res, ConfigError)  # was: results.json of the model never called
    assert not (tmp_path / "ev" / "results.json").exists()
    res = _invoke("plan", "--checkpoint", ctx1_checkpoint, "--data", world, "--case", "0", "--cost", "pixel",
                  "--iterations", "1", "--horizon", "2s", "--steps", steps, "--out", tmp_path / "pl")
    assert "sampler steps" in _one_line_error(res, ConfigError)
    with pytest.raises(ConfigError, match="sampler steps"):
        drnwm.load(str(ctx1_checkpoint), data=str(world), steps=int(steps))
    with pytest.raises(ConfigError, match="sampler steps"):  # never ignored, also where no sampler runs
        drnwm.load("oracle", data=str(world), steps=int(steps))


# ---- S16: index files that name one case twice


def _write_index(root: Path, name: str, rows) -> Path:
    path = root / "splits" / "test" / f"{name}.pkl"
    path.write_bytes(pickle.dumps(list(rows), protocol=4))
    return path


@pytest.fixture
def index_world(tmp_path):
    root = tmp_path / "w"
    generate_dataset(root, trajectories=2, frames=72, size=16, seed=0, test_fraction=0.5, val_fraction=0.0,
                     progress=False)
    return root


def test_index_aliases_and_duplicate_rows_are_refused(index_world, tmp_path):
    from drnwm.data.layout import check_traj_name, index_problems, load_index, validate_index
    from drnwm.rollout.cases import load_cases

    ds = GNMDataset(index_world)
    traj = ds.trajectories("test")[0]
    for alias in (f"{traj}/", f"{traj}/.", f"./{traj}", f"{traj}//", f"sub/{traj}"):
        with pytest.raises(DataError, match="plain folder name"):
            check_traj_name(alias)
    assert check_traj_name(traj) == traj
    # the hostile pass's rows: one case four times (an alias, a float time, a repeat)
    path = _write_index(index_world, "time", [(traj, 10, 0, 0), (f"{traj}/", 10, 0, 0), (traj, 20.0, 0, 0),
                                              (traj, 10, 0, 0)])
    with pytest.raises(DataError, match="entry 1.*plain folder name"):
        load_index(path)
    res = _eval_cli(index_world, tmp_path / "ev")
    assert "plain folder name" in _one_line_error(res, DataError)  # was: 4 cases evaluated, 3 of them one case
    # without the alias: the repeat is refused whatever the offsets or the number type
    path = _write_index(index_world, "time", [(traj, 10, 0, 0), (traj, 20.0, 0, 0), (traj, 10, 0, 0)])
    with pytest.raises(DataError, match="entry 2.*duplicate"):
        validate_index(load_index(path), ds, source=str(path))
    res = _eval_cli(index_world, tmp_path / "ev")
    assert "duplicate" in _one_line_error(res, DataError)
    assert not (tmp_path / "ev" / "results.json").exists()
    _write_index(index_world, "rollout", [(traj, 10, -3, 16), (traj, 10.0, -2, 20)])
    with pytest.raises(DataError, match="duplicate"):
        load_cases(ds, 8)
    # the protocol check (`data make-index`, `data check`) keys on (traj, time) too, not on the whole row
    problems = index_problems([(traj, 10, 4, 4), (traj, 10, 8, 8)], ds.num_frames, horizon=4)
    assert any("duplicate" in p for p in problems)
    assert index_problems([(traj, 10, 4, 4), (traj, 11, 4, 4)], ds.num_frames, horizon=4) == []
    _write_index(index_world, "time", [(traj, 10, 0, 0), (traj, 20, 0, 0)])  # distinct cases: fine
    _ok(_eval_cli(index_world, tmp_path / "ev"))
    assert load_results(tmp_path / "ev")["protocols"]["time"]["n_cases"] == 2


# ---- S17: duplicate seeds


def test_duplicate_seeds_are_refused(world, tmp_path):
    for seeds in ("0,0", "1,2,1", " 3 , 3"):
        res = _eval_cli(world, tmp_path / "ev", "--seeds", seeds)
        assert "more than once" in _one_line_error(res, ConfigError)  # was: n 2 and a spread of two equal values
    assert not (tmp_path / "ev" / "results.json").exists()
    # a results.json that repeats a seed (written through the Python API) is not merged either
    r00 = load_results(_eval(world, tmp_path / "s00", [0, 0]))
    r1 = load_results(_eval(world, tmp_path / "s1", [1]))
    with pytest.raises(ConfigError, match="repeats a seed"):
        merge_seed_runs([r00, r1])


# ---- S19: rollout output folders hold one rollout


def _rollout(world, out, horizon, *extra):
    return _invoke("rollout", "--checkpoint", "oracle", "--data", world, "--horizon", horizon, "--out", out, *extra)


def test_rollout_folder_holds_only_this_runs_files(world, tmp_path):
    out = tmp_path / "ro"
    _ok(_rollout(world, out, "8", "--schedule-out", out / "my_schedule.json"))
    assert len(list((out / "frames").glob("*.png"))) == 8
    _ok(_rollout(world, out, "4"))
    summary = json.loads((out / "summary.json").read_text())
    frames = sorted(p.name for p in (out / "frames").iterdir())
    assert summary["frames"] == 4 and frames == ["001.png", "002.png", "003.png", "004.png"]  # was: 8 PNGs
    assert not (out / "my_schedule.json").exists()  # the earlier run wrote it (its summary lists it)
    assert summary["complete"] is True and summary["command"] == "rollout"
    # a folder that is not an earlier rollout's is refused before any work, and left as it was
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    assert "not an earlier" in _one_line_error(_rollout(world, mine, "4"), OutputError)
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]
    # an earlier rollout's folder with the user's file added: refused, nothing removed
    (out / "frames" / "notes.txt").write_text("mine")
    assert "did not write" in _one_line_error(_rollout(world, out, "2"), OutputError)
    assert len(list((out / "frames").glob("*.png"))) == 4 and (out / "frames" / "notes.txt").exists()
    # a `plan` output (its own summary.json + manifest) is not a rollout's
    plan = tmp_path / "plan"
    _ok(_invoke("plan", "--checkpoint", "oracle", "--data", world, "--case", "0", "--cost", "pixel", "--iterations",
                "1", "--horizon", "2s", "--out", plan))
    _one_line_error(_rollout(world, plan, "4"), OutputError)
    assert (plan / "manifest.json").is_file() and not (plan / "frames").exists()
    # a file in the way, and a summary.json of something else
    (tmp_path / "afile").write_text("x")
    _one_line_error(_rollout(world, tmp_path / "afile", "4"), OutputError)
    other = tmp_path / "other"
    other.mkdir()
    (other / "summary.json").write_text(json.dumps({"accuracy": 0.9}))
    _one_line_error(_rollout(world, other, "4"), OutputError)
    assert json.loads((other / "summary.json").read_text()) == {"accuracy": 0.9}


# ---- S21: the world model's context size, not the dataset's


def test_context_size_is_the_models_in_every_command(world, ctx1_checkpoint, tmp_path):
    from drnwm.rollout import factory as F

    ds = GNMDataset(world)
    assert ds.config.context_size == 4
    # every command (was: ValueError: expected 1 context frames, got 4)
    out = tmp_path / "ro"
    _ok(_invoke("rollout", "--checkpoint", ctx1_checkpoint, "--data", world, "--horizon", "4", "--steps", "1",
                "--out", out))
    assert json.loads((out / "schedule.json").read_text())["num_context"] == 1
    assert len(list((out / "frames").glob("*.png"))) == 4
    res = _ok(_invoke("eval", "--checkpoint", ctx1_checkpoint, "--data", world, "--out", tmp_path / "ev",
                      "--protocol", "time,rollout", "--horizons", "1", "--seeds", "0", "--cases", "1", "--steps", "1",
                      "--no-fid", "--no-geometric", "--no-flow", "--no-baselines"))
    assert "results:" in res.output
    assert load_results(tmp_path / "ev")["protocols"]["rollout"]["n_cases"] == 1
    _ok(_invoke("plan", "--checkpoint", ctx1_checkpoint, "--data", world, "--case", "0", "--cost", "pixel",
                "--iterations", "1", "--horizon", "2s", "--steps", "1", "--out", tmp_path / "pl"))
    assert json.loads((tmp_path / "pl" / "summary.json").read_text())["cases"] == 1
    # the Python API: a wrong number of context frames is a clear ConfigError (was: a bare ValueError)
    wm = drnwm.load(str(ctx1_checkpoint), data=str(world), steps=1)
    oracle = drnwm.load("oracle", data=str(world))
    frames, _ = drnwm.frames(str(world), ds.trajectories("test")[0], [0, 1, 2, 3])
    with pytest.raises(ConfigError, match="takes 1 context frame.*4 were given"):
        wm.predict(frames, [1, 0, 0])
    with pytest.raises(ConfigError, match="takes 1 context frame"):
        wm.rollout(frames, np.zeros((2, 3)))
    assert wm.predict(frames[-1:], [1, 0, 0]).shape == (16, 16, 3)
    assert wm.rollout(frames[-1], np.zeros((2, 3))).shape == (2, 16, 16, 3)
    assert oracle.predict(frames, [1, 0, 0]).shape == (16, 16, 3)  # any number: the oracle ignores them
    # one owner of the number: the world model's (from its checkpoint); oracle / copy-last: the dataset's
    assert wm.num_context == 1 and F.context_frames(wm, ds) == 1
    assert oracle.num_context is None and F.context_frames(oracle, ds) == 4
    # the eval runner's planning protocol goes through the same owner
    res = run_eval(EvalConfig(checkpoint=str(ctx1_checkpoint), data=str(world), out=str(tmp_path / "evp"),
                              protocols=["planning"], seeds=[0], cases=1, steps=1, fid=False, geometric=False,
                              progress=False), MetricSet(fid=False))
    assert "planning" in res["protocols"]


# ---- M9: the counts `drnwm eval` takes


@pytest.mark.parametrize("extra, match", [
    (("--horizons", "nan"), "finite"), (("--horizons", "inf"), "finite"), (("--horizons", "1,-2"), "> 0"),
    (("--horizons", "1,1"), "more than once"), (("--horizons", ","), "at least one"),
    (("--cases", "0"), "--cases"), (("--cases", "-1"), "--cases"),
    (("--bootstrap", "0"), "--bootstrap"), (("--bootstrap", "-5"), "--bootstrap"),
    (("--seeds", ","), "at least one"),
])
def test_eval_refuses_bad_counts_in_one_line(world, tmp_path, extra, match):
    res = _eval_cli(world, tmp_path / "ev", *extra)
    assert match in _one_line_error(res, ConfigError)
    assert not (tmp_path / "ev" / "results.json").exists()
