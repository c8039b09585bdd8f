"""`drnwm eval merge`: runs on other seeds merge into what one run with all the seeds writes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from drnwm.cli import build_app
from drnwm.errors import ConfigError
from drnwm.eval.merge import merge_seed_runs
from drnwm.eval.results import load_results, save_results
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.runner import run_eval
from drnwm.rollout.oracle import OracleWorldModel


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory):
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("mergeworld") / "data"
    generate_dataset(root, trajectories=12, frames=72, size=32, seed=0, test_fraction=0.9, progress=False)
    return root


class NoisyOracle(OracleWorldModel):
    """The oracle plus noise drawn from the rollout's generator: every seed scores differently."""

    def generate(self, requests, generator=None):
        return [(f + 0.1 * torch.randn(f.shape, generator=generator)).clamp(0, 1) for f in super().generate(requests)]


def _run(root, out, seeds, baselines=True, checkpoint="noisy-oracle"):
    base = OracleWorldModel.from_dir(root)
    wm = NoisyOracle(base.render_fn, base.image_size, base.camera)
    cfg = EvalConfig(checkpoint=str(checkpoint), data=str(root), out=str(out), seeds=seeds, horizons=[1, 2],
                     protocols=["time"], cases=10, fid=False, geometric=False, progress=False, bootstrap=200,
                     baselines=baselines)
    run_eval(cfg, MetricSet(fid=False), world_model=wm)  # PSNR / SSIM only: fast
    return load_results(out)


def test_merged_seeds_equal_one_run_with_all_seeds(world_dir, tmp_path):
    both = _run(world_dir, tmp_path / "both", [0, 1])
    s1, s0 = _run(world_dir, tmp_path / "s1", [1]), _run(world_dir, tmp_path / "s0", [0])
    merged = merge_seed_runs([s1, s0])  # any order: seeds come out sorted by run
    assert merged["config"]["seeds"] == [0, 1]
    a, b = merged["protocols"]["time"], both["protocols"]["time"]
    for h in ("1", "2"):
        np.testing.assert_allclose(a["per_case"][h]["psnr"], b["per_case"][h]["psnr"])
        assert a["perceptual"][h]["psnr"]["mean"] == pytest.approx(b["perceptual"][h]["psnr"]["mean"])
        assert a["perceptual"][h]["psnr"]["std"] == pytest.approx(b["perceptual"][h]["psnr"]["std"])
        assert a["paired"]["copy_last"][h]["psnr"]["diff"] == pytest.approx(b["paired"]["copy_last"][h]["psnr"]["diff"])
        assert math.isfinite(a["paired"]["copy_last"][h]["psnr"]["ci_low"])  # 10 cases: a CI exists
        assert a["paired"]["copy_last"][h]["psnr"]["ci_low"] == pytest.approx(b["paired"]["copy_last"][h]["psnr"]["ci_low"])
    # the seeds really differ, so a merge that dropped one would be caught
    p0 = s0["protocols"]["time"]["perceptual"]["1"]["psnr"]["mean"]
    p1 = s1["protocols"]["time"]["perceptual"]["1"]["psnr"]["mean"]
    assert p0 != p1

    out = tmp_path / "merged"
    res = CliRunner().invoke(build_app(), ["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    saved = json.loads((out / "results.json").read_text())
    assert saved["config"]["seeds"] == [0, 1] and (out / "report" / "report.md").is_file()
    assert any(n.startswith("merged from 2 runs") for n in saved["notes"])

    # the reference rows are seed-independent: a later seed run without them merges to the same result
    bare = _run(world_dir, tmp_path / "s1-bare", [1], baselines=False)
    assert "references" not in bare["protocols"]["time"]
    for order in ([bare, s0], [s0, bare]):
        m = merge_seed_runs(order)
        a = m["protocols"]["time"]
        assert m["config"]["baselines"] is True and set(a["references"]) == set(b["references"])
        for h in ("1", "2"):
            got, want = a["paired"]["copy_last"][h]["psnr"], b["paired"]["copy_last"][h]["psnr"]
            assert (got["diff"], got["ci_low"], got["ci_high"]) == pytest.approx((want["diff"], want["ci_low"], want["ci_high"]))


def test_merge_refuses_runs_that_are_not_the_same_evaluation(world_dir, tmp_path):
    s0 = _run(world_dir, tmp_path / "s0", [0])
    with pytest.raises(ConfigError, match="seeds \\[0\\] are in two runs"):
        merge_seed_runs([s0, _run(world_dir, tmp_path / "again", [0])])
    other = _run(world_dir, tmp_path / "s1", [1])
    other["config"]["steps"] = 7
    with pytest.raises(ConfigError, match="differs .* in steps"):
        merge_seed_runs([s0, other])
    other["config"]["steps"] = s0["config"]["steps"]
    other["protocols"]["time"]["cases"] = other["protocols"]["time"]["cases"][::-1]
    with pytest.raises(ConfigError, match="other cases"):
        merge_seed_runs([s0, other])


def test_merge_refuses_malformed_results_with_a_clear_error(world_dir, tmp_path):
    """A hand-edited or truncated results.json is a DataError naming what is wrong, never a traceback
    or a silently partial merge."""
    import copy

    from drnwm.errors import DataError

    s0, s1 = _run(world_dir, tmp_path / "s0", [0]), _run(world_dir, tmp_path / "s1", [1])
    assert merge_seed_runs([s0, s1])
    short = copy.deepcopy(s1)
    short["protocols"]["time"]["per_case"]["1"]["psnr"] = short["protocols"]["time"]["per_case"]["1"]["psnr"][:3]
    with pytest.raises(DataError, match="per_case.*is not 10 cases x 1 seeds"):
        merge_seed_runs([s0, short])
    gone = copy.deepcopy(s1)
    del gone["protocols"]["time"]["perceptual"]["1"]["ssim"]
    with pytest.raises(ConfigError, match="other horizons or metrics"):
        merge_seed_runs([s0, gone])
    half = copy.deepcopy(s1)
    half["protocols"]["time"]["perceptual"]["1"]["psnr"] = {"unavailable": "edited"}
    with pytest.raises(DataError, match="'psnr' at 1 s: scored in some runs"):
        merge_seed_runs([s0, half])
    for broken in ({"config": {}}, {"protocols": None}):
        with pytest.raises(DataError, match="malformed results.json"):
            merge_seed_runs([s0, {**copy.deepcopy(s1), **broken}])
    # every reader (compare, merge, report) goes through load_results, which checks the same
    edited = json.loads((tmp_path / "s1" / "results.json").read_text())
    edited["protocols"]["time"]["perceptual"]["1"]["psnr"]["mean"] = "abc"
    (tmp_path / "s1" / "results.json").write_text(json.dumps(edited))
    with pytest.raises(DataError, match=r"perceptual\['1'\]\['psnr'\] is not a metric cell of numbers"):
        load_results(tmp_path / "s1")
    res = CliRunner().invoke(build_app(), ["eval", "compare", str(tmp_path / "s0"), str(tmp_path / "s1"),
                                           "--out", str(tmp_path / "cmp")])
    # (the console entry point prints a DrnwmError as one "error: ..." line)
    assert res.exit_code != 0 and isinstance(res.exception, DataError) and "malformed" in str(res.exception)


def test_a_nan_seed_read_back_from_results_json_is_dropped_not_an_error():
    """results.json stores a NaN seed as null (e.g. GT-RE with no valid case at one horizon for one
    seed); merging such a run must drop it from the mean like the run itself did."""
    from drnwm.eval.results import aggregate

    m = aggregate([2.0, None, 4.0], n=5)
    assert m["mean"] == 3.0 and math.isnan(m["per_seed"][1]) and m["n"] == 5
    assert math.isnan(aggregate([None, None], n=5)["mean"])


def test_merge_compares_checkpoints_by_content(world_dir, tmp_path):
    """Seed runs of the same weights from two copies of the checkpoint merge; other weights do not."""
    copies = {}
    for name, data in (("a", b"weights-1"), ("b", b"weights-1"), ("c", b"weights-2")):
        d = tmp_path / f"ckpt-{name}"
        (d / "tokenizer").mkdir(parents=True)
        (d / "model.safetensors").write_bytes(data)
        (d / "tokenizer" / "config.json").write_text("{}")
        copies[name] = d
    s0 = _run(world_dir, tmp_path / "s0", [0], checkpoint=copies["a"])
    s1 = _run(world_dir, tmp_path / "s1", [1], checkpoint=copies["b"])
    assert s0["config"]["checkpoint_sha256"] == s1["config"]["checkpoint_sha256"] is not None
    assert merge_seed_runs([s0, s1])["config"]["seeds"] == [0, 1]
    other = _run(world_dir, tmp_path / "s1c", [1], checkpoint=copies["c"])
    with pytest.raises(ConfigError, match="another checkpoint"):
        merge_seed_runs([s0, other])
    # runs written before the fingerprints existed are compared by path
    old = dict(s1, config={k: v for k, v in s1["config"].items()
                           if k not in ("checkpoint_sha256", "checkpoint_weights_sha256")})
    with pytest.raises(ConfigError, match="another checkpoint"):
        merge_seed_runs([s0, old])


def test_merge_ignores_a_readme_edit_but_not_a_weights_edit(world_dir, tmp_path):
    """Editing a checkpoint folder's README between two seed runs keeps them mergeable (the weights'
    fingerprint leaves docs out); runs from before that fingerprint merge only if the user vouches."""
    d = tmp_path / "ckpt"
    d.mkdir()
    (d / "model.safetensors").write_bytes(b"weights-1")
    (d / "config.json").write_text("{}")
    (d / "README.md").write_text("# a model\n")
    s0 = _run(world_dir, tmp_path / "s0", [0], checkpoint=d)
    (d / "README.md").write_text("# a model\n\n## Evaluation\nadded after seed 0\n")
    s1 = _run(world_dir, tmp_path / "s1", [1], checkpoint=d)
    assert s0["config"]["checkpoint_sha256"] != s1["config"]["checkpoint_sha256"]
    assert s0["config"]["checkpoint_weights_sha256"] == s1["config"]["checkpoint_weights_sha256"]
    assert merge_seed_runs([s0, s1])["config"]["seeds"] == [0, 1]
    (d / "config.json").write_text('{"changed": 1}')
    s2 = _run(world_dir, tmp_path / "s2", [2], checkpoint=d)
    with pytest.raises(ConfigError, match="another checkpoint"):
        merge_seed_runs([s0, s2])
    # an older run (whole-folder hash only) after a README edit: refused unless its hash is accepted
    old = dict(s1, config={k: v for k, v in s1["config"].items() if k != "checkpoint_weights_sha256"})
    with pytest.raises(ConfigError, match="--accept-checkpoint"):
        merge_seed_runs([s0, old])
    merged = merge_seed_runs([s0, old], accept_checkpoints=[s1["config"]["checkpoint_sha256"]])
    assert merged["config"]["checkpoint_accepted"] == [s1["config"]["checkpoint_sha256"]]
    assert any("accepted by the user" in n for n in merged["notes"])
    # the CLI passes it through
    out = tmp_path / "merged"
    save_results(tmp_path / "old.json", {k: v for k, v in old.items() if not k.startswith("_")})
    res = CliRunner().invoke(build_app(), ["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "old.json"),
                                           "--out", str(out), "--accept-checkpoint", s1["config"]["checkpoint_sha256"]])
    assert res.exit_code == 0, res.output
    assert json.load(open(out / "results.json"))["config"]["checkpoint_accepted"] == [s1["config"]["checkpoint_sha256"]]


def test_results_record_the_code_that_measured_them(world_dir, tmp_path):
    """results.json names the package version and a hash of its source; a merge keeps each seed
    run's and notes when they differ (a seed run measured after the code changed)."""
    from drnwm import __version__
    from drnwm.utils.provenance import source_sha256

    s0 = _run(world_dir, tmp_path / "s0", [0])
    s1 = _run(world_dir, tmp_path / "s1", [1])
    assert s0["code"]["drnwm"] == __version__ and s0["code"]["source_sha256"] == source_sha256()
    merged = merge_seed_runs([s0, s1])
    assert merged["code"] == [s0["code"], s1["code"]]
    assert not any("different code versions" in n for n in merged["notes"])
    older = {k: v for k, v in s1.items() if k != "code"}
    merged = merge_seed_runs([s0, older])
    assert merged["code"] == [s0["code"], None]
    assert any("different code versions" in n for n in merged["notes"])
    from drnwm.eval.report import _run_description

    line = _run_description(merged)
    assert f"source {s0['code']['source_sha256'][:8]}" in line and "not recorded" in line
    # a merged run merged again keeps one flat list
    assert merge_seed_runs([merged, _run(world_dir, tmp_path / "s2", [2])])["code"] == [s0["code"], None, s0["code"]]


def test_source_hash_follows_the_source(tmp_path):
    from drnwm.utils.provenance import git_state, source_sha256

    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    (pkg / "notes.md").write_text("docs are not code\n")
    before = source_sha256.__wrapped__(pkg)
    (pkg / "notes.md").write_text("edited\n")
    assert source_sha256.__wrapped__(pkg) == before
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    assert source_sha256.__wrapped__(pkg) != before
    assert git_state.__wrapped__(pkg) is None  # not in a git work tree


def test_git_state_names_the_commit_only_of_tracked_source(tmp_path):
    """A tracked package gets its commit (dirty once edited); a copy in an ignored folder of the same
    repository (a .venv inside a checkout) gets None, not that checkout's commit."""
    import shutil
    import subprocess

    from drnwm.utils.provenance import git_state

    if shutil.which("git") is None:
        pytest.skip("git not installed")
    repo = tmp_path / "repo"
    for d in (repo / "pkg", repo / "venv" / "pkg"):
        d.mkdir(parents=True)
        (d / "__init__.py").write_text("x = 1\n")
    (repo / ".gitignore").write_text("venv/\n")

    def git(*a):
        subprocess.run(["git", "-C", str(repo), *a], check=True, capture_output=True)

    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    state = git_state.__wrapped__(repo / "pkg")
    assert state is not None and len(state["commit"]) == 40 and state["dirty"] is False
    (repo / "pkg" / "__init__.py").write_text("x = 2\n")
    assert git_state.__wrapped__(repo / "pkg")["dirty"] is True
    assert git_state.__wrapped__(repo / "venv" / "pkg") is None
