"""Training runs as researchers expect them (issue 15): numbered checkpoints with keep-last-k and a
`latest` pointer beside checkpoint.pt, --resume refusing changed hyperparameters unless told,
config.json never rewritten, a run header, `drnwm train export` a real subcommand."""

from __future__ import annotations

import json

import pytest
import torch
from test_train_common import REPO, cli, tiny_dataset, tiny_overrides

from drnwm.errors import ConfigError
from drnwm.train import load_config, train
from drnwm.train.checkpoint import latest_checkpoint, load_checkpoint

CFG = str(REPO / "configs" / "synthetic-tiny-cdit.yaml")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("ds"), n_traj=2, length=24)


def test_numbered_checkpoints_keep_last_and_latest(data, tmp_path, capsys):
    run = tmp_path / "run"
    train(load_config(CFG, tiny_overrides(data, run, **{"train.steps": 4, "train.ckpt_every": 1})), keep_last=2)
    names = sorted(p.name for p in (run / "checkpoints").glob("step_*.pt"))
    assert names == ["step_0000003.pt", "step_0000004.pt"]  # the last 2 of 4
    assert (run / "checkpoints" / "latest").read_text().strip() == "step_0000004.pt"
    main, newest = load_checkpoint(run / "checkpoint.pt"), load_checkpoint(run / "checkpoints" / "step_0000004.pt")
    assert main["step"] == newest["step"] == 4
    assert all(torch.equal(main["model"][k], newest["model"][k]) for k in main["model"])
    assert latest_checkpoint(run) == run / "checkpoint.pt"
    out = capsys.readouterr().out
    assert "start at step 0 of 4" in out and "parameters" in out and "threads" in out and "samples of" in out
    header = json.loads((run / "runs.jsonl").read_text().splitlines()[0])
    assert header["event"] == "start" and header["parameters"] > 0 and header["samples"] > 0


def test_resume_refuses_changed_hyperparameters_and_keeps_the_record(data, tmp_path):
    run = tmp_path / "run"
    base = tiny_overrides(data, run, **{"train.steps": 2, "train.ckpt_every": 2})
    train(load_config(CFG, base))
    started = (run / "config.json").read_text()
    changed = load_config(CFG, base + ["optim.lr=1e-2", "train.steps=3"])
    with pytest.raises(ConfigError, match=r"optim\.lr: 0\.001 in the run, 0\.01 now.*--allow-changes"):
        train(changed, resume=True)
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 2  # nothing ran
    # train.steps is a run-control setting: extending a run needs no override
    train(load_config(CFG, base + ["train.steps=3"]), resume=True)
    res = train(load_config(CFG, base + ["optim.lr=1e-2", "train.steps=4"]), resume=True, allow_changes=True)
    assert res["step"] == 4
    assert (run / "config.json").read_text() == started  # the record of how the run started
    events = [json.loads(line) for line in (run / "runs.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events] == ["start", "resume", "resume"]
    assert events[2]["changes"] == {"optim.lr": [0.001, 0.01]} and events[1]["changes"] == {}


def test_cli_resume_with_a_change_is_a_one_line_error(data, tmp_path):
    run = tmp_path / "run"
    base = tiny_overrides(data, run, **{"train.steps": 1, "train.ckpt_every": 1})
    train(load_config(CFG, base))
    r = cli("train", "--config", CFG, "--resume", *base, "optim.lr=1e-2")
    assert r.returncode == 2 and "changed hyperparameters" in r.stderr and "Traceback" not in r.stderr


def test_train_export_is_a_subcommand(data, tmp_path):
    from typer.testing import CliRunner

    from drnwm.cli import build_app
    from drnwm.models import from_pretrained

    runner = CliRunner()
    res = runner.invoke(build_app(), ["train", "export", "--help"])
    assert res.exit_code == 0 and "Export a training checkpoint" in res.output and "--dtype" in res.output
    res = runner.invoke(build_app(), ["train", "--help"])
    assert res.exit_code == 0 and "export" in res.output and "run" in res.output
    run = tmp_path / "run"
    train(load_config(CFG, tiny_overrides(data, run, **{"train.steps": 1, "train.ckpt_every": 1})))
    res = runner.invoke(build_app(), ["train", "export", str(run), str(tmp_path / "out"), "--dtype", "fp32"])
    assert res.exit_code == 0, res.output  # a run folder: its newest checkpoint
    model, config = from_pretrained(tmp_path / "out")
    assert config["training"]["step"] == 1 and config["training"]["dtype"] == "fp32"
    card = (tmp_path / "out" / "README.md").read_text()  # a model card in every exported folder
    assert "step 1" in card and "parameters" in card and "drnwm.load" in card
    before = (run / "config.json").read_text()
    res = runner.invoke(build_app(), ["train", "export", str(run / "checkpoint.pt"), str(run)])
    assert res.exit_code != 0 and "run folder" in str(res.exception)  # exports never write into a run's files
    assert (run / "config.json").read_text() == before
