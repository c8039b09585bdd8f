"""The one `drnwm` command: one module of this package per command group, each contributing its
commands through `register(app)`. The command modules only parse options and print; the work is
the subpackages' library code.

    drnwm --help | python -m drnwm.cli --help | torchrun ... -m drnwm.cli train --config ...
"""

from __future__ import annotations

import errno
import sys

import typer
from typer.core import TyperOption

from drnwm import __version__
from drnwm.cli import data, demo, masks, models, plan, probe, rollout, serve, tokenizer, train, world
from drnwm.cli import eval as evaluation
from drnwm.errors import DrnwmError
from drnwm.utils.text import printable

# in --help order (typer lists the groups after the top-level commands)
COMMAND_MODULES = (world, data, tokenizer, masks, probe, models, train, rollout, plan, evaluation, demo, serve)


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

    for module in COMMAND_MODULES:
        module.register(app)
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

