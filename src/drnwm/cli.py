"""The one `drnwm` command. Each subpackage contributes its commands through `register(app)`.

A module listed here that does not exist yet is skipped, so the CLI grows as the package does;
any other import error is raised (a broken module must not silently vanish from --help).
"""

from __future__ import annotations

import errno
import importlib
import sys

import typer
from typer.core import TyperOption

from drnwm import __version__
from drnwm.errors import DrnwmError
from drnwm.utils.text import printable

# (group name or None for top-level commands, module exposing `register(app: typer.Typer)`)
_REGISTRY: list[tuple[str | None, str, str]] = [
    ("world", "drnwm.synthetic.cli", "Synthetic 3-D world: generate datasets with exact geometry."),
    ("data", "drnwm.data.cli", "Datasets in the GNM format: check, encode latents, split, make-index, import raw "
                               "recordings."),
    ("data", "drnwm.tokenizers.encode_cli", ""),
    ("data", "drnwm.data.ingest.cli", ""),
    ("tokenizer", "drnwm.tokenizers.cli", "Tokenizers: train the small autoencoder of a dataset."),
    ("masks", "drnwm.masks.cli", "Bidirectional epipolar masks: build the cache, draw a triplet."),
    ("eval", "drnwm.eval.cli", "Evaluation per horizon and paper-style reports."),
    ("probe", "drnwm.probes.cli", "Probes of what a trained model uses (its future anchor, the masks' effect)."),
    (None, "drnwm.models.cli", ""),
    (None, "drnwm.train.cli", ""),
    (None, "drnwm.rollout.cli", ""),
    (None, "drnwm.planning.cli", ""),
    (None, "drnwm.eval.ablate_cli", ""),
    (None, "drnwm.demo", ""),
]


def _hide_flag_types() -> None:
    """typer prints `<bool>` beside every on/off flag in --help; a flag takes no value, so show
    none (patched once, on typer's option class, for every command)."""
    if getattr(TyperOption.display_type_rich, "_drnwm", False):
        return
    original = TyperOption.display_type_rich

    def display_type_rich(self, ctx):
        return None if self.is_flag else original(self, ctx)

    display_type_rich._drnwm = True
    TyperOption.display_type_rich = display_type_rich


def _print_version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit()


def build_app() -> typer.Typer:
    _hide_flag_types()
    app = typer.Typer(
        name="drnwm",
        help="Drift-Resistant Navigation World Model: data, training, rollouts, planning, evaluation.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )

    @app.callback()
    def _root(
        version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                     help="print the drnwm version and exit"),
    ) -> None:
        """Drift-Resistant Navigation World Model: data, training, rollouts, planning, evaluation."""

    @app.command()
    def version() -> None:
        """Print the drnwm version."""
        typer.echo(__version__)

    groups: dict[str, typer.Typer] = {}
    for group, module_name, help_text in _REGISTRY:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name and module_name.startswith(e.name):
                continue  # not written yet
            raise
        if group is None:
            module.register(app)
            continue
        if group not in groups:
            groups[group] = typer.Typer(no_args_is_help=True, help=help_text or None)
            app.add_typer(groups[group], name=group)
        module.register(groups[group])
    return app


# OSErrors that are the user's environment, not a bug: shown as one line like a DrnwmError.
_USER_OS_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT}


def main() -> None:
    try:
        build_app()()
    except DrnwmError as e:
        typer.secho(f"error: {printable(e)}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except OSError as e:
        if e.errno not in _USER_OS_ERRNOS:
            raise
        where = f"{e.filename}: " if e.filename else ""  # e.g. a read-only output folder
        typer.secho(f"error: {printable(where)}{printable(e.strerror or e)}", fg=typer.colors.RED, err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
