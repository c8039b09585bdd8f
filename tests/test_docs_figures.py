"""Every table of measured figures in docs/*.md (and the README) names the command that produces it.

A table counts as figures when its body holds a decimal number or a number with a unit (ms, s, px,
dB, %, x). The command (a benchmark, a script under scripts/ or lab/, a test, or a `drnwm` command)
must be named within the 15 lines above the table or the 4 lines below it. A table of definitions
that merely mentions numbers is marked with `<!-- not measurements -->` on the line before it.

Every docs page is checked (results.md and training.md were rewritten for the base world model).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIP: set[str] = set()
COMMAND = re.compile(r"benchmarks/(run|bench_\w+)\.py|\b(scripts|lab)/\w+|pytest|tests/test_\w+\.py|`drnwm |\bdrnwm \w+")
FIGURE = re.compile(r"\d\.\d|\d\s*(ms|s|px|dB|%|x)\b")
OPT_OUT = "<!-- not measurements -->"
SEPARATOR = re.compile(r"^\|[\s:|-]+\|$")


def figure_tables(text: str):
    """(line number, needs a command, has one) for every Markdown table in `text`."""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and SEPARATOR.match(lines[i + 1].strip()):
            j = i + 2
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            body = "\n".join(lines[i + 2:j])
            opted_out = i > 0 and lines[i - 1].strip() == OPT_OUT
            around = "\n".join(lines[max(0, i - 15):i] + lines[j:j + 4])
            yield i + 1, bool(FIGURE.search(body)) and not opted_out, bool(COMMAND.search(around))
            i = j
        else:
            i += 1


def _docs():
    return [p for p in sorted((REPO / "docs").glob("*.md")) if p.name not in SKIP] + [REPO / "README.md"]


@pytest.mark.parametrize("path", _docs(), ids=lambda p: p.name)
def test_every_figure_table_names_its_command(path):
    missing = [line for line, needs, has in figure_tables(path.read_text()) if needs and not has]
    assert not missing, f"{path.name}: tables of figures with no command near lines {missing}"


def test_the_check_finds_a_bare_table():
    bare = "Some text.\n\n| run | ms |\n|---|---|\n| a | 12.5 |\n"
    assert [(n, needs, has) for n, needs, has in figure_tables(bare)] == [(3, True, False)]
    named = "Measured by `.venv/bin/python benchmarks/run.py masks`:\n\n" + bare
    assert all(has for _, _, has in figure_tables(named))
    assert not any(needs for _, needs, _ in figure_tables(OPT_OUT + "\n" + bare.split("\n\n", 1)[1]))
