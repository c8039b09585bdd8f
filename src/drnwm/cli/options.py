"""Options that several commands share, each declared once.

- `WorldModelOptions`: the world model a command loads (`--checkpoint`, `--sampler`, `--steps`,
  `--device`, `--fast`, `--compile`, `--vae-path`). `@world_model_options` adds them to a command
  and hands the command one `WorldModelOptions`.
- `@config_options(cls, ...)`: the options a config dataclass declares in its fields' metadata
  (`{"flag", "help"}`, e.g. `drnwm.eval.config.EvalConfig`), handed to the command as a dict of
  the parsed values, ready for `cls(**values)`; a field without a default is a required option.
- `removed_option(old, new)`: a hidden option whose use is a one-line error naming `new`.

Both decorators rebuild the command's signature, which typer reads to build its options; a field's
default and help are shown in --help as its dataclass declares them.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import typer

from drnwm.errors import ConfigError
from drnwm.rollout import factory as F
from drnwm.rollout.model import DEFAULT_DEVICE, DEFAULT_SAMPLER, DEFAULT_STEPS

WORLD_MODEL_PANEL = "World model"


def parse_list(text: str, kind=float) -> list:
    """A comma-separated option ("1,2, 4") -> [kind(x), ...]; ConfigError on an unreadable item."""
    try:
        return [kind(x) for x in str(text).replace(" ", "").split(",") if x != ""]
    except ValueError as e:
        raise ConfigError(f"cannot read the list {text!r} ({e})") from e


def _flag(flag: str, help: str) -> dict:
    return {"flag": flag, "help": help}


@dataclass(frozen=True)
class WorldModelOptions:
    """The world model of a command (`drnwm.rollout.factory.load_world_model`); defaults: the
    library's (`drnwm.rollout.model.DEFAULT_*`)."""

    checkpoint: Optional[str] = field(default=None, metadata=_flag("--checkpoint", F.CHECKPOINT_HELP))
    sampler: str = field(default=DEFAULT_SAMPLER, metadata=_flag("--sampler", F.SAMPLER_HELP))
    steps: int = field(default=DEFAULT_STEPS, metadata=_flag("--steps", F.STEPS_HELP))
    device: str = field(default=DEFAULT_DEVICE, metadata=_flag("--device", F.DEVICE_HELP))
    fast: bool = field(default=False, metadata=_flag("--fast", F.FAST_HELP))
    compile: bool = field(default=False, metadata=_flag("--compile", F.COMPILE_HELP))
    vae_path: Optional[Path] = field(default=None, metadata=_flag("--vae-path", F.VAE_HELP))

    def spec(self) -> str:
        """The world model named by --checkpoint (ConfigError when none is)."""
        return F.world_model_spec(self.checkpoint)

    def settings(self) -> dict:
        """The options as plain values (the VAE path as str), named as `EvalConfig` and
        `drnwm.eval.ablate.run_ablation` name them."""
        values = dataclasses.asdict(self)
        values["vae_path"] = None if self.vae_path is None else str(self.vae_path)
        return values

    def load(self, dataset, **kwargs):
        """`load_world_model(self.spec(), dataset, ...)` with these options; kwargs: its others
        (spacing_override, the AC-DiT switches, ...)."""
        return F.load_world_model(self.spec(), dataset, sampler=self.sampler, steps=self.steps, device=self.device,
                                  fast=self.fast, compile=self.compile, vae_path=self.vae_path, **kwargs)


def _typer_param(f: dataclasses.Field, annotation, panel: str | None) -> inspect.Parameter:
    """A dataclass field -> the command's keyword parameter; a field without a default is a
    required option. A list field is a comma-separated option (its default shown comma-joined;
    `config_options` parses it)."""
    if f.default is not dataclasses.MISSING:
        default = f.default
    elif f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    else:
        default = ...
    if typing.get_origin(annotation) is list and default is not ...:
        default = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default)
        annotation = str
    option = typer.Option(default, f.metadata["flag"], help=f.metadata["help"], rich_help_panel=panel)
    return inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)


def _expand(func: Callable, param: str, fields: list[dataclasses.Field], hints: dict, build: Callable,
            panel: str | None) -> Callable:
    """`func` with its parameter `param` replaced by one typer option per field; the wrapper
    calls `func(param=build(values))`."""
    sig = inspect.signature(func)
    if param not in sig.parameters:
        raise TypeError(f"{func.__name__} has no parameter {param!r} to receive its options")
    own = typing.get_type_hints(func)
    clash = {f.name for f in fields} & set(sig.parameters)
    if clash:
        raise TypeError(f"{func.__name__}: parameters {sorted(clash)} are also options of its {param!r}")
    kept = [p.replace(annotation=own.get(p.name, p.annotation)) for p in sig.parameters.values() if p.name != param]
    added = [_typer_param(f, hints[f.name], panel) for f in fields]
    positional = [p for p in kept if p.kind is not inspect.Parameter.KEYWORD_ONLY]
    keyword = [p for p in kept if p.kind is inspect.Parameter.KEYWORD_ONLY]
    names = [f.name for f in fields]

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        values = {name: kwargs.pop(name) for name in names}
        return func(*args, **kwargs, **{param: build(values)})

    wrapper.__signature__ = sig.replace(parameters=[*positional, *keyword, *added])
    wrapper.__annotations__ = {p.name: p.annotation for p in wrapper.__signature__.parameters.values()}
    return wrapper


def world_model_options(func: Callable) -> Callable:
    """Give a command the `WorldModelOptions` options (and the removed `--oracle` flag's error);
    it receives them as its parameter `world_model: WorldModelOptions`."""
    hints = typing.get_type_hints(WorldModelOptions)
    fields = list(dataclasses.fields(WorldModelOptions))
    expanded = _expand(func, "world_model", fields, hints, lambda values: WorldModelOptions(**values),
                       WORLD_MODEL_PANEL)
    return _with_removed(expanded, "oracle", bool, removed_option("--oracle", "--checkpoint oracle", flag=True))


def config_options(cls, param: str, *, only: tuple[str, ...] | None = None,
                   parsers: dict[str, Callable[[str], Any]] | None = None) -> Callable:
    """Give a command the options `cls` declares in its fields' metadata (those in `only`, or all);
    it receives the parsed values as its parameter `param: dict`. A list field is a
    comma-separated option read by `parsers[name]` (its default is shown comma-joined)."""
    parsers = dict(parsers or {})
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if "flag" in f.metadata and (only is None or f.name in only)]
    if only is not None and {f.name for f in fields} != set(only):
        raise TypeError(f"{cls.__name__} declares no option for {sorted(set(only) - {f.name for f in fields})}")
    unparsed = [f.name for f in fields if typing.get_origin(hints[f.name]) is list and f.name not in parsers]
    if unparsed:
        raise TypeError(f"{cls.__name__}: list options {unparsed} need a parser")

    def build(values: dict) -> dict:
        return {k: parsers[k](v) if k in parsers else v for k, v in values.items()}

    return lambda func: _expand(func, param, fields, hints, build, None)


def removed_option(old: str, new: str, *, flag: bool = False):
    """A hidden option `old` that is an error naming its replacement `new` when given (typer's
    "No such option" would not say what to write instead)."""

    def refuse(value):
        if value not in (None, False):
            raise ConfigError(f"{old} was removed: use {new}")
        return value

    return typer.Option(False if flag else None, old, hidden=True, callback=refuse,
                        help=f"removed: use {new}", is_flag=flag or None)


def _with_removed(func: Callable, name: str, annotation, option) -> Callable:
    """`func` with one more (hidden) option parameter `name` that the wrapper drops."""
    sig = inspect.signature(func)

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        kwargs.pop(name)
        return func(*args, **kwargs)

    extra = inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)
    wrapper.__signature__ = sig.replace(parameters=[*sig.parameters.values(), extra])
    wrapper.__annotations__ = {**func.__annotations__, name: annotation}
    return wrapper
