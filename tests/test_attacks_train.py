"""Attacks on training runs, tokenizers and exports: each test does what a user (or a second user
of the same folder) can do, and checks that nothing is overwritten, mixed or silently wrong.

- a run folder belongs to one run: a new run refuses a folder holding another run's files, even
  without its `checkpoint.pt`; a second run in a folder being written is refused (a lock);
- a model knows its tokenizer by content: a tokenizer folder retrained in place is refused by
  `--resume` and by `train export`;
- `--keep-last` after a rollback keeps the checkpoint it just wrote;
- nonsense numbers in a train config, and in `tokenizer finetune-decoder`, are one-line errors;
  a NaN there stops with a TrainingError and no NaN state on disk;
- `train export` never writes into a run's or a tokenizer's folder, and never deletes or replaces
  an earlier export (its tokenizer/ may be another run's tokenizer.path) unless `--overwrite`,
  which builds the new export beside it and swaps it in (a failure loses nothing);
- the run lock never follows a symlinked or hard-linked `.lock`, nor writes into a FIFO / folder;
- `--keep-last` ranks checkpoints by step, also past step 9,999,999;
- conditioning scales (model.action_scale / rel_t_scale) of 0, < 0 or absurd size are refused, in a
  config and in an NWM file's recorded config; recipe.init=scratch is refused for the cdit recipe;
- the tokenizer fingerprint counts only the files that define the tokenizer (an extra notes.json
  blocks neither --resume nor export).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from test_train_common import PY, REPO, tiny_overrides

from drnwm.data.testing import make_tiny_dataset
from drnwm.errors import CheckpointError, ConfigError, DrnwmError, TrainingError
from drnwm.train import export_checkpoint, load_config, train
from drnwm.train.checkpoint import latest_checkpoint, load_checkpoint

CFG = str(REPO / "configs" / "synthetic-tiny-cdit.yaml")


def _dataset(root: Path, n_traj: int = 2, length: int = 24) -> Path:
    names = [f"traj_{i}" for i in range(n_traj)]
    make_tiny_dataset(root, n_traj=n_traj, length=length, size=(16, 16), seed=0,
                      splits={"train": names, "val": names[:1], "test": names[:1]})
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("ds"))


def _cfg(data: Path, out: Path, **extra):
    return load_config(CFG, tiny_overrides(data, out, **extra))


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _main(monkeypatch, capsys, *args) -> tuple[int, str]:
    """`drnwm ARGS` in this process: (exit code, stderr). Anything but a SystemExit (a traceback
    to the user) propagates and fails the test."""
    from drnwm.cli import main

    monkeypatch.setattr(sys, "argv", ["drnwm", *args])
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# a run folder belongs to one run

def test_a_new_run_refuses_a_run_folder_whose_checkpoint_pt_was_deleted(data, tmp_path):
    run = tmp_path / "run"
    train(_cfg(data, run, **{"train.steps": 4, "train.ckpt_every": 1}), keep_last=0)
    (run / "checkpoint.pt").unlink()  # a hard link of the newest numbered one: deleting it looks harmless
    before = _snapshot(run)
    with pytest.raises(ConfigError, match="holds a run.*--resume"):
        train(_cfg(data, run, **{"train.steps": 4, "train.ckpt_every": 1, "optim.lr": 5e-4}), keep_last=0)
    assert _snapshot(run) == before  # no checkpoint overwritten, metrics intact, config.json the run's
    # --resume continues it from checkpoints/latest
    res = train(_cfg(data, run, **{"train.steps": 5, "train.ckpt_every": 1}), resume=True, keep_last=0)
    assert res["step"] == 5 and load_checkpoint(run / "checkpoint.pt")["step"] == 5
    # a folder of anything else is not a run folder to fill either
    other = tmp_path / "notes"
    other.mkdir()
    (other / "metrics.jsonl").write_text('{"step": 1, "loss": 0.5}\n')
    with pytest.raises(ConfigError, match="not empty"):
        train(_cfg(data, other))
    assert (other / "metrics.jsonl").read_text() == '{"step": 1, "loss": 0.5}\n'


def test_a_second_run_in_a_folder_being_written_is_refused(data, tmp_path):
    run = tmp_path / "run"
    args = tiny_overrides(data, run, **{"train.steps": 100000, "train.ckpt_every": 1, "train.log_every": 1000})
    proc = subprocess.Popen([PY, "-m", "drnwm.cli", "train", "--config", CFG, *args], cwd=REPO,
                            env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while not (run / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the first run ended before the second one started"
        with pytest.raises(DrnwmError, match="in use by another run"):
            train(_cfg(data, run, **{"train.steps": 1}), resume=True)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # the lock goes with its process: the killed run resumes
    step = load_checkpoint(run / "checkpoint.pt")["step"]
    assert train(_cfg(data, run, **{"train.steps": step + 1, "train.ckpt_every": 1}), resume=True)["step"] == step + 1


# ---------------------------------------------------------------------------------------------
# a model knows its tokenizer by content

def _autoencoder_folder(folder: Path, seed: int) -> Path:
    """A (random) autoencoder tokenizer folder as `drnwm tokenizer train` writes it: 16 px frames,
    2 x 2 space-to-depth, 4 x 8 x 8 latents."""
    from diffusers import AutoencoderKL

    from drnwm.tokenizers.autoencoder import small_autoencoder_config

    torch.manual_seed(seed)
    AutoencoderKL(**small_autoencoder_config(4, (16,), 2, 16)).save_pretrained(str(folder), safe_serialization=True)
    (folder / "tokenizer.json").write_text(json.dumps({"kind": "drnwm autoencoder tokenizer", "image_size": 16,
                                                       "space_to_depth": 2, "latent_shape": [4, 8, 8]}))
    return folder


def _autoencoder_run(data: Path, tmp_path: Path) -> tuple[Path, Path]:
    tok = _autoencoder_folder(tmp_path / "tok", seed=0)
    run = tmp_path / "run"
    train(_cfg(data, run, **{"train.steps": 2, "train.ckpt_every": 2, "tokenizer.name": "autoencoder",
                             "tokenizer.path": str(tok)}))
    return tok, run


def _tok_cfg(data, run, tok, **extra):
    return _cfg(data, run, **{"train.ckpt_every": 2, "tokenizer.name": "autoencoder", "tokenizer.path": str(tok),
                              **extra})


def test_resume_refuses_a_tokenizer_retrained_in_place(data, tmp_path):
    tok, run = _autoencoder_run(data, tmp_path)
    _autoencoder_folder(tok, seed=1)  # the tokenizer run continued in the same folder: same path, new latents
    before = load_checkpoint(run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="tokenizer.*not the one the run was trained with"):
        train(_tok_cfg(data, run, tok, **{"train.steps": 4}), resume=True)
    after = load_checkpoint(run / "checkpoint.pt")
    assert after["step"] == before["step"] == 2 and all(torch.equal(before["ema"][k], after["ema"][k])
                                                        for k in before["ema"])


def test_export_refuses_to_package_a_tokenizer_retrained_in_place(data, tmp_path):
    tok, run = _autoencoder_run(data, tmp_path)
    ok = export_checkpoint(run, tmp_path / "ok", dtype="fp32")  # the tokenizer it was trained with
    assert (ok / "tokenizer" / "diffusion_pytorch_model.safetensors").read_bytes() == \
        (tok / "diffusion_pytorch_model.safetensors").read_bytes()
    _autoencoder_folder(tok, seed=1)
    with pytest.raises(CheckpointError, match="another tokenizer"):
        export_checkpoint(run, tmp_path / "new", dtype="fp32")
    assert not (tmp_path / "new" / "config.json").exists()


# ---------------------------------------------------------------------------------------------
# --keep-last after a rollback

def test_keep_last_after_a_rollback_keeps_the_checkpoint_it_wrote(data, tmp_path):
    run = tmp_path / "run"
    train(_cfg(data, run, **{"train.steps": 8, "train.ckpt_every": 1}), keep_last=0)
    # roll back to step 3 (the user's `cp checkpoints/step_0000003.pt checkpoint.pt`) and go on to 5
    shutil.copyfile(run / "checkpoints" / "step_0000003.pt", run / "rollback.tmp")
    os.replace(run / "rollback.tmp", run / "checkpoint.pt")
    res = train(_cfg(data, run, **{"train.steps": 5, "train.ckpt_every": 1}), resume=True, keep_last=2)
    assert res["step"] == 5
    latest = (run / "checkpoints" / "latest").read_text().strip()
    assert latest == "step_0000005.pt" and (run / "checkpoints" / latest).is_file()  # not dangling
    assert (run / "checkpoints" / "step_0000004.pt").is_file()  # the 2 newest of this run's line
    assert not (run / "checkpoints" / "step_0000003.pt").exists()
    (run / "checkpoint.pt").unlink()
    assert load_checkpoint(latest_checkpoint(run))["step"] == 5


# ---------------------------------------------------------------------------------------------
# nonsense numbers

NONSENSE = {
    "train.steps=-3": "train.steps must be >= 1",  # was reported as an optim.decay_steps problem
    "train.steps=0": "train.steps must be >= 1",
    "train.seed=-1": "train.seed",                  # a numpy traceback once training started
    "train.diag_every=-1": "train.diag_every",      # ran the diagnostics every step
    "train.diag_samples=0": "train.diag_samples",   # an IndexError traceback at the first probe
    "recipe.short_goal_max=0": "recipe.short_goal_max",  # a numpy traceback in the data loader
    "recipe.end_margin=-5": "recipe.end_margin",    # samples past the trajectory's end
}


def test_nonsense_train_numbers_are_one_line_errors(data, tmp_path, monkeypatch, capsys):
    missed = {}
    for override, message in NONSENSE.items():
        try:
            load_config(CFG, tiny_overrides(data, tmp_path / "run", **dict([override.split("=")])))
            missed[override] = "accepted"
        except ConfigError as e:
            if message not in str(e):
                missed[override] = str(e)
    assert not missed, missed
    # and `--check` says so, in one line, before anything runs
    code, err = _main(monkeypatch, capsys, "train", "--config", CFG, "--check",
                      *tiny_overrides(data, tmp_path / "run", **{"train.seed": -1}))
    assert code == 2 and "train.seed" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------------
# tokenizer finetune-decoder

@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("dec")
    make_tiny_dataset(root, n_traj=3, length=6, size=(16, 16),
                      splits={"train": ["traj_0", "traj_1"], "val": ["traj_2"], "test": ["traj_2"]})
    return root, _autoencoder_folder(root / "tok", seed=0)


@pytest.mark.parametrize("bad", [["--lr", "-1"], ["--lr", "nan"], ["--disc-width", "0"], ["--adv-weight", "nan"]])
def test_finetune_decoder_bad_settings_are_one_line_errors(source, tmp_path, monkeypatch, capsys, bad):
    data, tok = source
    out = tmp_path / "ft"
    code, err = _main(monkeypatch, capsys, "tokenizer", "finetune-decoder", "--tokenizer", str(tok),
                      "--data", str(data), "--out", str(out), "--steps", "2", "--batch-size", "2",
                      "--disc-start", "0", "--no-progress", *bad)
    assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, err
    assert bad[0].lstrip("-").split("-")[0] in err.replace("_", "-")  # names the setting
    assert not out.exists() or not any(out.iterdir())


def test_finetune_decoder_nan_loss_is_a_training_error(source, tmp_path, monkeypatch, capsys):
    data, tok = source
    monkeypatch.setattr(torch.nn.functional, "l1_loss", lambda y, x: (y - x).abs().mean() * float("nan"))
    code, err = _main(monkeypatch, capsys, "tokenizer", "finetune-decoder", "--tokenizer", str(tok),
                      "--data", str(data), "--out", str(tmp_path / "ft"), "--steps", "2", "--batch-size", "2",
                      "--no-progress")
    assert code == 2 and "step 1" in err and "non-finite" in err and len(err.strip().splitlines()) == 1, err


def test_finetune_decoder_never_writes_a_nan_state(source, tmp_path, monkeypatch):
    from drnwm.tokenizers.decoder_finetune import finetune_decoder

    data, tok = source
    real = torch.nn.utils.clip_grad_norm_

    def poisoned(params, max_norm, *a, **k):  # a NaN gradient: the loss is still finite at this step
        params = list(params)
        for p in params:
            if p.grad is not None:
                p.grad.fill_(float("nan"))
        return real(params, max_norm, *a, **k)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", poisoned)
    out = tmp_path / "ft"
    with pytest.raises(TrainingError, match="step 1"):
        finetune_decoder(tok, data, out, steps=3, batch_size=2, disc_width=4, ckpt_every=1, progress=False,
                         log=lambda *_: None)
    state = out / "finetune_state.pt"
    if state.exists():
        vae = torch.load(state, weights_only=True)["vae"]
        assert all(bool(torch.isfinite(v).all()) for v in vae.values() if v.is_floating_point())


# ---------------------------------------------------------------------------------------------
# train export never writes into a run's or a tokenizer's folder

def test_export_refuses_another_runs_folder_and_the_tokenizer_folder(data, tmp_path):
    tok, run = _autoencoder_run(data, tmp_path)
    # another run's folder, its checkpoint.pt deleted (it is a hard link)
    other = tmp_path / "other"
    train(_cfg(data, other, **{"train.steps": 1, "train.ckpt_every": 1}))
    (other / "checkpoint.pt").unlink()
    before = _snapshot(other)
    with pytest.raises(ConfigError, match="run folder"):
        export_checkpoint(run, other, dtype="fp32")
    assert _snapshot(other) == before
    # the tokenizer's own folder (its config.json and README.md), or the folder holding it as tokenizer/
    before = _snapshot(tok)
    with pytest.raises(ConfigError, match="tokenizer folder|not a drnwm export"):
        export_checkpoint(run, tok, dtype="fp32")
    named = tmp_path / "holder"
    named.mkdir()
    os.symlink(tok, named / "tokenizer")
    with pytest.raises(ConfigError, match="tokenizer"):
        export_checkpoint(run, named, dtype="fp32")
    assert _snapshot(tok) == before
    # a folder of other files
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text('{"mine": true}\n')
    with pytest.raises(ConfigError, match="not a drnwm export"):
        export_checkpoint(run, mine, dtype="fp32")
    assert (mine / "config.json").read_text() == '{"mine": true}\n'
    # an earlier export is replaced when asked (overwrite), else refused
    first = export_checkpoint(run, tmp_path / "export", dtype="fp32")
    with pytest.raises(ConfigError, match="earlier export.*--overwrite"):
        export_checkpoint(run, first, dtype="fp16")
    assert json.loads((first / "config.json").read_text())["training"]["dtype"] == "fp32"
    assert export_checkpoint(run, first, dtype="fp16", overwrite=True) == first
    assert json.loads((first / "config.json").read_text())["training"]["dtype"] == "fp16"


# ---------------------------------------------------------------------------------------------
# S14: an export into an earlier export deleted that export's tokenizer/, which another run
# trained with (the repo's configs point tokenizer.path at assets/checkpoints/<export>/tokenizer)

def _hidden_beside(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}."))


def test_export_never_deletes_an_earlier_exports_tokenizer_unless_asked(data, tmp_path, monkeypatch, capsys):
    import drnwm.train.export as export_mod

    tok, ae_run = _autoencoder_run(data, tmp_path)
    shipped = export_checkpoint(ae_run, tmp_path / "assets" / "shipped", dtype="fp32")
    # a second run trains with the shipped export's tokenizer, as configs/synthetic-ae-acdit*.yaml do
    user = tmp_path / "user"
    train(_tok_cfg(data, user, shipped / "tokenizer", **{"train.steps": 2}))
    pixel_run = tmp_path / "pixel"
    train(_cfg(data, pixel_run, **{"train.steps": 1, "train.ckpt_every": 1}))
    before = _snapshot(shipped)
    # unasked: a one-line error, nothing deleted (the pixel export has no tokenizer/ and removed it)
    with pytest.raises(ConfigError, match="earlier export.*--overwrite"):
        export_checkpoint(pixel_run, shipped, dtype="fp32")
    capsys.readouterr()  # the training runs' progress bars
    code, err = _main(monkeypatch, capsys, "train", "export", str(pixel_run), str(shipped), "--dtype", "fp32")
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1, err
    assert _snapshot(shipped) == before
    assert train(_tok_cfg(data, user, shipped / "tokenizer", **{"train.steps": 4}), resume=True)["step"] == 4
    # asked, but the export fails half way: the earlier export is whole, no staging folder is left
    real = export_mod.write_model_card

    def broken(*a, **k):
        real(*a, **k)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export_mod, "write_model_card", broken)
    with pytest.raises(OSError, match="No space"):
        export_checkpoint(pixel_run, shipped, dtype="fp16", overwrite=True)
    monkeypatch.setattr(export_mod, "write_model_card", real)
    assert _snapshot(shipped) == before and _hidden_beside(shipped) == []
    # re-exporting the run that trains with the shipped tokenizer/ into the shipped folder: it is
    # copied from there into the new export before the swap, and the run can still resume
    assert export_checkpoint(user, shipped, dtype="fp32", overwrite=True) == shipped
    assert json.loads((shipped / "config.json").read_text())["training"]["step"] == 4
    assert {k: v for k, v in _snapshot(shipped).items() if k.startswith("tokenizer/")} == \
        {k: v for k, v in before.items() if k.startswith("tokenizer/")}
    assert _hidden_beside(shipped) == []
    assert train(_tok_cfg(data, user, shipped / "tokenizer", **{"train.steps": 5}), resume=True)["step"] == 5
    # asked on the command line: the folder is replaced as a whole (the pixel export has no tokenizer/)
    capsys.readouterr()
    code, err = _main(monkeypatch, capsys, "train", "export", str(pixel_run), str(shipped), "--dtype", "fp32",
                      "--overwrite")
    assert code in (0, None), err
    assert not (shipped / "tokenizer").exists() and _hidden_beside(shipped) == []
    assert json.loads((shipped / "config.json").read_text())["tokenizer"]["name"] == "pixel"


# ---------------------------------------------------------------------------------------------
# S5: the run lock followed a symlinked / hard-linked `.lock` and wrote "pid ... on host" into its
# target; a FIFO there was an OSError traceback

@pytest.mark.parametrize("kind", ["symlink", "dangling-symlink", "hardlink", "fifo", "folder"])
def test_run_lock_never_writes_through_a_planted_lock_file(data, tmp_path, monkeypatch, capsys, kind):
    precious = tmp_path / "precious.txt"
    precious.write_text("my notes\n")
    run = tmp_path / "r5"
    run.mkdir()
    lock = run / ".lock"
    if kind == "symlink":
        os.symlink(precious, lock)
    elif kind == "dangling-symlink":
        os.symlink(tmp_path / "created-through-the-link", lock)
    elif kind == "hardlink":
        os.link(precious, lock)
    elif kind == "fifo":
        os.mkfifo(lock)
    else:
        lock.mkdir()
    code, err = _main(monkeypatch, capsys, "train", "--config", CFG,
                      *tiny_overrides(data, run, **{"train.steps": 1, "train.ckpt_every": 1}))
    assert code == 2 and "not a lock file" in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert precious.read_text() == "my notes\n"
    assert not (tmp_path / "created-through-the-link").exists()
    assert sorted(p.name for p in run.iterdir()) == [".lock"]  # nothing of a run was written either
    # the user removes it: the run creates its own lock file and goes on
    lock.rmdir() if kind == "folder" else lock.unlink()
    assert train(_cfg(data, run, **{"train.steps": 1, "train.ckpt_every": 1}))["step"] == 1
    assert lock.is_file() and not lock.is_symlink() and lock.stat().st_nlink == 1
    assert precious.read_text() == "my notes\n"


# ---------------------------------------------------------------------------------------------
# S18: --keep-last sorted the numbered checkpoints by name: past step 9,999,999 ("step_10000000.pt"
# sorts before "step_9999999.pt") it deleted the newest ones

def test_keep_last_ranks_checkpoints_by_step_past_ten_million(tmp_path):
    from drnwm.train.checkpoint import save_numbered

    run = tmp_path / "run"
    for step in (9_999_998, 9_999_999, 10_000_000, 10_000_001):
        save_numbered(run, step, 2, {"step": step})
    kept = sorted(p.name for p in (run / "checkpoints").glob("step_*.pt"))
    assert kept == ["step_10000000.pt", "step_10000001.pt"], kept
    assert (run / "checkpoints" / "latest").read_text().strip() == "step_10000001.pt"
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 10_000_001


# ---------------------------------------------------------------------------------------------
# S20: model.action_scale 0 (the model then ignores its actions), negative or absurd, and such a
# scale recorded in an NWM file's args.cdit_config, were accepted

SCALES = {"model.action_scale": ["0", "-1", "1e300", "1e-300"], "model.rel_t_scale": ["1e-300", "1e300", "-2"]}


def test_conditioning_scales_out_of_range_are_refused(data, tmp_path, monkeypatch, capsys):
    missed = {}
    for key, values in SCALES.items():
        for v in values:
            try:
                load_config(CFG, tiny_overrides(data, tmp_path / "run", **{key: v}))
                missed[f"{key}={v}"] = "accepted"
            except ConfigError as e:
                if key not in str(e):
                    missed[f"{key}={v}"] = str(e)
    assert not missed, missed
    code, err = _main(monkeypatch, capsys, "train", "--config", CFG, "--check",
                      *tiny_overrides(data, tmp_path / "run", **{"model.action_scale": 0}))
    assert code == 2 and "model.action_scale" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    # the configs' values still load
    for key, v in (("model.action_scale", "100.0"), ("model.rel_t_scale", "1.0"), ("model.rel_t_scale", "128")):
        load_config(CFG, tiny_overrides(data, tmp_path / "run", **{key: v}))


@pytest.mark.parametrize("field,value", [("action_scale", 0.0), ("action_scale", -1.0), ("action_scale", 1e300),
                                         ("rel_t_scale", 1e-300), ("rel_t_scale", float("nan"))])
def test_an_nwm_file_recording_an_unusable_scale_is_refused(tmp_path, field, value):
    from test_train_common import nwm_like_init

    from drnwm.models import cdit_config, load_nwm_checkpoint

    path = nwm_like_init(tmp_path / "m.pth.tar")
    ck = torch.load(path, weights_only=False)
    ck["args"].cdit_config = {**cdit_config("CDiT-micro", input_size=8, in_channels=12).to_dict(), field: value}
    torch.save(ck, path)
    with pytest.raises(CheckpointError, match=field):
        load_nwm_checkpoint(path)
    ck["args"].cdit_config[field] = 100.0 if field == "action_scale" else 1.0  # a sane one loads
    torch.save(ck, path)
    assert getattr(load_nwm_checkpoint(path).cfg, field) == ck["args"].cdit_config[field]


# ---------------------------------------------------------------------------------------------
# M7: any extra .json in a tokenizer folder (notes.json) changed its fingerprint, and blocked
# --resume and export ("its latents differ")

def test_an_extra_file_in_the_tokenizer_folder_blocks_neither_resume_nor_export(data, tmp_path):
    tok, run = _autoencoder_run(data, tmp_path)
    (tok / "notes.json").write_text('{"note": "trained on the laptop"}\n')
    (tok / "README.md").write_text("my tokenizer\n")
    assert train(_tok_cfg(data, run, tok, **{"train.steps": 4}), resume=True)["step"] == 4
    out = export_checkpoint(run, tmp_path / "export", dtype="fp32")
    assert (out / "tokenizer" / "diffusion_pytorch_model.safetensors").is_file()
    # the files that define the tokenizer still count: its config (scaling) and tokenizer.json
    cfg = json.loads((tok / "config.json").read_text())
    (tok / "config.json").write_text(json.dumps({**cfg, "scaling_factor": 0.5}))
    with pytest.raises(CheckpointError, match="not the one the run was trained with"):
        train(_tok_cfg(data, run, tok, **{"train.steps": 6}), resume=True)
    (tok / "config.json").write_text(json.dumps(cfg))
    meta = json.loads((tok / "tokenizer.json").read_text())
    (tok / "tokenizer.json").write_text(json.dumps({**meta, "space_to_depth": 1}))
    with pytest.raises(CheckpointError, match="another tokenizer"):
        export_checkpoint(run, tmp_path / "export2", dtype="fp32")


# ---------------------------------------------------------------------------------------------
# M8: recipe.init=scratch with the cdit recipe passed --check, then failed in training with
# "checkpoint file not found: scratch"

def test_init_scratch_with_the_cdit_recipe_is_refused_at_check_time(data, tmp_path, monkeypatch, capsys):
    with pytest.raises(ConfigError, match="scratch is for the acdit recipe"):
        load_config(CFG, tiny_overrides(data, tmp_path / "run", **{"recipe.init": "scratch"}))
    code, err = _main(monkeypatch, capsys, "train", "--config", CFG, "--check",
                      *tiny_overrides(data, tmp_path / "run", **{"recipe.init": "scratch"}))
    assert code == 2 and "scratch is for the acdit recipe" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_config_yaml_alias_bombs_duplicate_keys_and_deep_bases_are_one_line_errors(tmp_path):
    """A 300-byte config of nested aliases expanded into a 52 MB value; a repeated key silently won;
    a chain of 1,100 bases ended in a RecursionError."""
    from drnwm.errors import ConfigError
    from drnwm.train import load_config

    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n" for p, c in zip("abcdef", "bcdefg"))
    (tmp_path / "bomb.yaml").write_text(bomb + "train:\n  steps: *g\n")
    with pytest.raises(ConfigError, match="alias"):
        load_config(tmp_path / "bomb.yaml")
    (tmp_path / "dup.yaml").write_text("train:\n  steps: 5\n  steps: 7\n")
    with pytest.raises(ConfigError, match="twice"):
        load_config(tmp_path / "dup.yaml")
    (tmp_path / "c0.yaml").write_text("train:\n  steps: 3\n")
    for i in range(1, 40):
        (tmp_path / f"c{i}.yaml").write_text(f"base: c{i - 1}.yaml\n")
    with pytest.raises(ConfigError, match="levels of base"):
        load_config(tmp_path / "c39.yaml")
