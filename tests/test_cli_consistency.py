"""One CLI convention (issue 15), checked against the CLI itself: help on every option, no `<bool>`
beside flags, `--version`, every group's help naming its commands, the same world-model / case /
mode options in every command that rolls a world model out, and the README command table."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from drnwm.cli import build_app

README = Path(__file__).resolve().parents[1] / "README.md"


def _root():
    return typer.main.get_command(build_app())


def _walk(cmd, path=()):
    yield path, cmd
    if hasattr(cmd, "list_commands"):
        for name in cmd.list_commands(None):
            sub = cmd.get_command(None, name)
            if not sub.hidden:
                yield from _walk(sub, (*path, name))


def _options(cmd) -> set[str]:
    return {o for p in cmd.params for o in (*getattr(p, "opts", ()), *getattr(p, "secondary_opts", ()))
            if o.startswith("--")}


def _leaf(cmd):
    """The command that runs for a path: `train` runs `train run`."""
    default = getattr(cmd, "default", None)
    return cmd.get_command(None, default) if default else cmd


COMMANDS = list(_walk(_root()))


def test_every_option_and_argument_has_help():
    missing = [f"{' '.join(path)} {p.name}" for path, cmd in COMMANDS for p in cmd.params
               if not getattr(p, "hidden", False) and not (getattr(p, "help", None) or "").strip()]
    assert missing == []
    no_doc = [" ".join(path) for path, cmd in COMMANDS if path and not (cmd.help or cmd.short_help)]
    assert no_doc == []


@pytest.mark.parametrize("path", [p for p, _ in COMMANDS], ids=lambda p: " ".join(p) or "drnwm")
def test_help_runs_and_shows_no_bool_metavar(path):
    res = CliRunner().invoke(build_app(), [*path, "--help"])
    assert res.exit_code == 0, res.output
    assert "<bool>" not in res.output


def test_version():
    from drnwm import __version__

    for args in (["--version"], ["version"]):
        res = CliRunner().invoke(build_app(), args)
        assert res.exit_code == 0 and res.output.strip() == __version__


def test_data_group_help_names_all_its_commands():
    res = CliRunner().invoke(build_app(), ["data", "--help"])
    summary = res.output[:res.output.index("Options")]
    data = dict(COMMANDS)[("data",)]
    for name in data.list_commands(None):
        assert name in summary, (name, summary)


def test_world_model_commands_share_one_convention():
    from drnwm.rollout.factory import DEFAULT_MODE

    cmds = dict(COMMANDS)
    for name in ("rollout", "plan", "eval"):
        cmd = cmds[(name,)]
        assert {"--checkpoint", "--vae-path", "--mode", "--device", "--steps", "--sampler"} <= _options(cmd), name
        mode = next(p for p in cmd.params if "--mode" in p.opts)
        assert mode.default == DEFAULT_MODE, name
        assert "oracle" in next(p for p in cmd.params if "--checkpoint" in p.opts).help
    for name in ("plan", "eval", "ablate"):  # --cases: how many
        cases = next(p for p in cmds[(name,)].params if "--cases" in p.opts)
        assert "how many" in cases.help, name
    for name in ("rollout", "plan"):  # --case: a case number
        assert "case number" in next(p for p in cmds[(name,)].params if "--case" in p.opts).help


def test_plan_case_selection():
    from drnwm.errors import ConfigError
    from drnwm.cli.plan import select_cases

    assert select_cases([3, 1], None) == [3, 1]
    assert select_cases(None, "2") == 2 and select_cases(None, None) is None
    assert select_cases(None, "0-2") == [0, 1, 2]  # the old list spelling, deprecated
    with pytest.raises(ConfigError, match="use --case 0"):
        select_cases(None, "0")
    with pytest.raises(ConfigError, match="not both"):
        select_cases([1], "2")


def _readme_commands() -> list[str]:
    text = README.read_text()
    table = text[text.index("## Commands"):]
    table = table[:table.index("\n\n", table.index("| command"))]
    segs = []
    for line in table.splitlines():
        if line.startswith("| `drnwm"):
            first = line.split(" | ")[0]
            segs += [s.replace("\\|", "|") for s in re.findall(r"`(drnwm [^`]*)`", first)]
    return segs


def test_readme_table_matches_the_cli():
    root = _root()
    seen = set()
    for seg in _readme_commands():
        cmd, path = root, []
        for tok in seg.split()[1:]:
            sub = cmd.get_command(None, tok) if hasattr(cmd, "list_commands") else None
            if sub is None:
                break
            cmd, path = sub, [*path, tok]
        leaf = _leaf(cmd)
        assert leaf.callback is not None, f"README names `{seg}`, which is not a command"
        unknown = set(re.findall(r"--[a-z][a-z0-9-]*", seg)) - _options(leaf)
        assert not unknown, f"README `{seg}`: {sorted(unknown)} are not options of drnwm {' '.join(path)}"
        seen.add(tuple(path))
        if getattr(cmd, "default", None):
            seen.add((*path, cmd.default))
    commands = {path for path, cmd in COMMANDS if path and cmd.callback is not None and not hasattr(cmd, "list_commands")}
    commands |= {path for path, cmd in COMMANDS if hasattr(cmd, "list_commands") and cmd.invoke_without_command}
    assert commands - seen == set(), "commands missing from the README table"


def test_oracle_and_copy_last_through_rollout(tmp_path):
    world = pytest.importorskip("drnwm.synthetic")
    root = tmp_path / "synth"
    world.generate_dataset(root, trajectories=2, frames=40, size=8, seed=0, test_fraction=0.5, progress=False)
    runner = CliRunner()
    for spec in ("oracle", "copy-last"):
        res = runner.invoke(build_app(), ["rollout", "--checkpoint", spec, "--data", str(root), "--horizon", "8",
                                          "--out", str(tmp_path / spec)])
        assert res.exit_code == 0, res.output
        assert len(list((tmp_path / spec / "frames").glob("*.png"))) == 8
    res = runner.invoke(build_app(), ["rollout", "--data", str(root), "--out", str(tmp_path / "none")])
    assert res.exit_code != 0 and "--checkpoint" in str(res.exception)


@pytest.mark.parametrize("args, old, new", [(["rollout", "--oracle"], "--oracle", "--checkpoint oracle"),
                                            (["plan", "--oracle"], "--oracle", "--checkpoint oracle"),
                                            (["plan", "--rollout", "ar"], "--rollout", "--mode")],
                         ids=["rollout --oracle", "plan --oracle", "plan --rollout"])
def test_removed_flags_are_one_line_errors_naming_the_new_spelling(args, old, new):
    from drnwm.errors import ConfigError

    res = CliRunner().invoke(build_app(), args)
    assert isinstance(res.exception, ConfigError), res.output
    assert str(res.exception) == f"{old} was removed: use {new}"


WORLD_MODEL_COMMANDS = ("rollout", "plan", "eval", "ablate")


def test_world_model_options_are_declared_once_with_the_library_defaults():
    """rollout, plan, eval and ablate take the same WorldModelOptions flags (same defaults, same
    help); the defaults are the library's loading defaults; the flags are written once in src/."""
    import dataclasses
    import inspect

    from drnwm.cli.options import WorldModelOptions
    from drnwm.rollout import factory
    from drnwm.rollout.model import DEFAULT_DEVICE, DEFAULT_SAMPLER, DEFAULT_STEPS, ModelWorldModel

    declared = {f.metadata["flag"]: f.default for f in dataclasses.fields(WorldModelOptions)}
    cmds = dict(COMMANDS)
    seen = {}
    for name in WORLD_MODEL_COMMANDS:
        params = {p.opts[0]: p for p in cmds[(name,)].params if p.opts and p.opts[0] in declared}
        assert set(params) == set(declared), name
        seen[name] = {flag: (p.default, p.help) for flag, p in params.items()}
    assert all(s == seen["rollout"] for s in seen.values()), seen
    assert {flag: d for flag, (d, _) in seen["rollout"].items()} == declared
    library = (DEFAULT_SAMPLER, DEFAULT_STEPS, DEFAULT_DEVICE)
    assert (declared["--sampler"], declared["--steps"], declared["--device"]) == library
    for loader in (factory.load_world_model, factory.load, ModelWorldModel.from_pretrained):
        sig = inspect.signature(loader).parameters
        assert (sig["sampler"].default, sig["steps"].default, sig["device"].default) == library, loader
    for name in WORLD_MODEL_COMMANDS:
        out = CliRunner().invoke(build_app(), [name, "--help"], terminal_width=240).output
        assert f"[default: {DEFAULT_SAMPLER}]" in out and f"[default: {DEFAULT_STEPS}]" in out, name
    src = Path(__file__).resolve().parents[1] / "src" / "drnwm"
    text = "".join(p.read_text() for p in src.rglob("*.py"))
    for flag in ("--sampler", "--compile"):  # the others also name other commands' options (convert-nwm's --vae-path)
        assert text.count(f'"{flag}"') == 1, flag


def test_eval_options_are_evalconfig_s():
    """`drnwm eval` (and `ablate`, for the options it shares) shows EvalConfig's defaults; the
    bootstrap default is the statistics' own."""
    import dataclasses

    from drnwm.eval.config import EvalConfig
    from drnwm.metrics.stats import N_RESAMPLES

    cmds = dict(COMMANDS)
    by_flag = {p.opts[0]: p for p in cmds[("eval",)].params if p.opts}
    fields = {f.name: f for f in dataclasses.fields(EvalConfig)}
    assert by_flag["--bootstrap"].default == fields["bootstrap"].default == N_RESAMPLES
    assert by_flag["--seeds"].default == ",".join(map(str, fields["seeds"].default_factory()))
    assert by_flag["--horizons"].default == ",".join(map(str, fields["horizons"].default_factory()))
    for f in fields.values():
        if "flag" in f.metadata:
            assert f.metadata["flag"].split("/")[0] in by_flag, f.name
    ablate = {p.opts[0]: p for p in cmds[("ablate",)].params if p.opts}
    for flag in ("--cases", "--seeds", "--horizons", "--lpips-backbone"):
        assert (ablate[flag].default, ablate[flag].help) == (by_flag[flag].default, by_flag[flag].help), flag
