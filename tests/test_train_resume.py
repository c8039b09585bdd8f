"""Exact resume: a run killed with SIGKILL after a checkpoint and resumed ends with the same
per-step losses and bit-identical weights, EMA and optimiser state as an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
import torch
from test_train_common import PY, REPO, tiny_dataset, tiny_overrides

from drnwm.train import load_config, train
from drnwm.train.checkpoint import load_checkpoint

STEPS, EVERY = 16, 4
CFG = str(REPO / "configs" / "synthetic-tiny-cdit.yaml")


def _assert_same_state(a: dict, b: dict) -> None:
    for key in ("model", "ema"):
        assert a[key].keys() == b[key].keys()
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), f"{key}.{k} differs"
    sa, sb = a["optim"]["state"], b["optim"]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for k in sa[i]:
            assert torch.equal(sa[i][k], sb[i][k]), f"optim state {i}.{k} differs"


def test_sigkill_then_resume_is_bit_exact(tmp_path):
    data = tiny_dataset(tmp_path / "ds")
    # a warm-up and a decay phase, so that the resumed lr schedule is part of what must match
    common = dict(**{"train.steps": STEPS, "train.ckpt_every": EVERY, "recipe.name": "cdit",
                     "optim.warmup_steps": 6, "optim.decay_steps": 6})
    ref = tmp_path / "ref"
    train(load_config(CFG, tiny_overrides(data, ref, **common)))  # uninterrupted reference

    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([PY, "-m", "drnwm.cli", "train", "--config", CFG, *tiny_overrides(data, run, **common)], cwd=REPO,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run / "checkpoint.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)  # right after the first checkpoint landed, mid-training
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = load_checkpoint(ckpt)["step"]
    assert 0 < killed_at < STEPS

    train(load_config(CFG, tiny_overrides(data, run, **common)), resume=True)
    a, b = load_checkpoint(ref / "checkpoint.pt"), load_checkpoint(ckpt)
    assert a["step"] == b["step"] == STEPS
    assert a["history"] == b["history"]  # every step's loss, bit for bit
    _assert_same_state(a, b)
    # the log was cut back to the checkpoint and continued: one line per step, no duplicates
    steps = [int(line.split('"step": ')[1].split(",")[0]) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, STEPS + 1))


def test_resume_of_a_finished_run_is_a_no_op(tmp_path):
    data = tiny_dataset(tmp_path / "ds", n_traj=2)
    cfg = load_config(None, tiny_overrides(data, tmp_path / "run", **{"train.steps": 2, "train.ckpt_every": 2}))
    first = train(cfg)
    again = train(cfg, resume=True)
    assert again["step"] == 2 and again["history"] == first["history"]


def test_sigterm_stops_after_the_step_with_a_checkpoint_and_resume_is_bit_exact(tmp_path):
    """SIGTERM (what a scheduler or `kill` sends) finishes the current step, writes a checkpoint at
    that step even off the ckpt_every grid, exits 0 saying so; --resume then ends bit-identical to an
    uninterrupted run."""
    steps = 64
    data = tiny_dataset(tmp_path / "ds")
    common = dict(**{"train.steps": steps, "train.ckpt_every": 1000, "recipe.name": "cdit"})
    ref = tmp_path / "ref"
    train(load_config(CFG, tiny_overrides(data, ref, **common)))

    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([PY, "-m", "drnwm.cli", "train", "--config", CFG, *tiny_overrides(data, run, **common)],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = run / "metrics.jsonl"
    deadline = time.time() + 240
    while (not log.exists() or len(log.read_text().splitlines()) < 2) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGTERM)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    ck = load_checkpoint(run / "checkpoint.pt")
    assert 2 <= ck["step"] < steps, "the run finished before the signal arrived"
    assert f"stopped: step {ck['step']}" in out and "--resume" in out
    logged = [int(line.split('"step": ')[1].split(",")[0]) for line in log.read_text().splitlines()]
    assert logged[-1] == ck["step"]  # the checkpoint is the last step that ran

    train(load_config(CFG, tiny_overrides(data, run, **common)), resume=True)
    a, b = load_checkpoint(ref / "checkpoint.pt"), load_checkpoint(run / "checkpoint.pt")
    assert a["step"] == b["step"] == steps and a["history"] == b["history"]
    _assert_same_state(a, b)


def test_lr_schedule_warms_up_holds_then_decays_to_the_floor():
    from drnwm.utils.lr_schedule import LRSchedule
    f = [LRSchedule(10, warmup_steps=2, decay_steps=4, min_ratio=0.1).factor(s) for s in range(10)]
    assert f[:2] == [0.5, 1.0] and f[2:6] == [1.0] * 4           # warm-up, then stable
    assert all(a > b for a, b in zip(f[5:], f[6:]))              # strictly decreasing in the decay
    assert abs(f[-1] - 0.1) < 1e-12                              # the last step is at the floor
    assert [LRSchedule(10, warmup_steps=2).factor(s) for s in range(10)] == [0.5] + [1.0] * 9   # no decay: constant


def test_the_tokenizer_loops_cosine_starts_at_the_lr_and_ends_near_a_tenth():
    import math

    from drnwm.utils.lr_schedule import LRSchedule, cosine_to_tenth
    f = [cosine_to_tenth(8).factor(s) for s in range(8)]
    assert f[0] == 1.0 and all(a > b for a, b in zip(f, f[1:])) and 0.1 < f[-1] < 0.15
    # the formula the autoencoder and decoder runs were trained with, float for float
    assert [3e-3 * x for x in f] == [3e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * s / 8))) for s in range(8)]
    with pytest.raises(ValueError, match="decay"):
        LRSchedule(8, decay="step")


def test_a_constant_run_resumed_into_a_decay_phase_keeps_its_past_and_decays(tmp_path):
    """The WSD branch: resume a constant-lr run with train.steps and optim.decay_steps set
    (--allow-changes); the steps before the branch are the constant run's, the lr then decays."""
    import json
    data = tiny_dataset(tmp_path / "ds", n_traj=2)
    run = tmp_path / "run"
    base = {"train.steps": 4, "train.ckpt_every": 4, "recipe.name": "cdit", "optim.warmup_steps": 2}
    first = train(load_config(CFG, tiny_overrides(data, run, **base)))
    branch = {**base, "train.steps": 8, "optim.decay_steps": 4}
    out = train(load_config(CFG, tiny_overrides(data, run, **branch)), resume=True, allow_changes=True)
    assert out["history"][:4] == first["history"]
    lrs = [json.loads(line)["lr"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    # the logged lr is the one each step used: 1, 1, 1, 1, then 0.75, 0.5, 0.25, 0 of optim.lr
    assert [round(x / lrs[1], 9) for x in lrs] == [0.5, 1, 1, 1, 0.75, 0.5, 0.25, 0.0]


def test_train_steps_is_a_change_once_a_decay_phase_depends_on_it():
    from drnwm.train.trainer import config_changes
    const = {"train": {"steps": 100}, "optim": {"decay_steps": 0}}
    assert config_changes(const, {"train": {"steps": 200}, "optim": {"decay_steps": 0}}) == {}
    wsd = {"train": {"steps": 100}, "optim": {"decay_steps": 50}}
    assert "train.steps" in config_changes(wsd, {"train": {"steps": 200}, "optim": {"decay_steps": 50}})


def test_a_changed_lr_on_resume_takes_effect(tmp_path):
    import json
    data = tiny_dataset(tmp_path / "ds", n_traj=2)
    run = tmp_path / "run"
    base = {"train.steps": 2, "train.ckpt_every": 2, "recipe.name": "cdit", "optim.lr": "1e-3",
            "optim.warmup_steps": "2"}
    train(load_config(CFG, tiny_overrides(data, run, **base)))
    train(load_config(CFG, tiny_overrides(data, run, **{**base, "train.steps": 4, "optim.lr": "1e-4"})),
          resume=True, allow_changes=True)
    lrs = [json.loads(line)["lr"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert lrs == pytest.approx([5e-4, 1e-3, 1e-4, 1e-4], rel=1e-12)   # warm-up, then the new lr


def test_a_resume_state_names_the_part_that_is_missing_or_does_not_fit(tmp_path):
    from drnwm.errors import CheckpointError, TrainingError
    from drnwm.utils.resume import ResumeState, read_state

    def parts(width):
        net = torch.nn.Linear(2, width)
        return net, torch.optim.AdamW(net.parameters()), torch.Generator().manual_seed(0)

    net, opt, gen = parts(3)
    state = ResumeState(modules={"model": net}, optimizers={"opt": opt}, generators={"gen": gen})
    state.save(tmp_path / "s.pt", 5, note="kept")
    saved = read_state(tmp_path / "s.pt")
    assert saved["step"] == 5 and saved["note"] == "kept" and set(saved) == {"model", "opt", "gen", "step", "note"}
    assert read_state(tmp_path / "none.pt") is None
    other, opt2, gen2 = parts(4)
    with pytest.raises(CheckpointError, match="'model' does not match"):
        ResumeState(modules={"model": other}, optimizers={"opt": opt2}).load_state_dict(saved, "s.pt")
    with pytest.raises(CheckpointError, match="'gen' missing"):
        ResumeState(modules={"model": net}, generators={"gen": gen2}).load_state_dict({"model": {}, "step": 1}, "s.pt")
    with torch.no_grad():
        net.weight[0, 0] = float("nan")
    with pytest.raises(TrainingError, match=r"step 6: non-finite weights \(weight\)"):
        state.save(tmp_path / "s.pt", 6)
    assert read_state(tmp_path / "s.pt")["step"] == 5  # the last finite state is kept
