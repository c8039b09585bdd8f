"""User-controlled text (paths, trajectory names, names from files) shown literally on a terminal.

`printable` escapes control characters (ANSI escape sequences, carriage returns, bells...) so a
file name or a pickle's global cannot move the cursor, recolour or hide output; `rich_literal`
additionally escapes rich markup, so `[red]FAKE[blink]` is shown as those characters.
"""

from __future__ import annotations

import unicodedata

from rich.markup import escape


def printable(text: object, keep_newlines: bool = True) -> str:
    """`text` with every control / format character written as an escape (\\x1b, \\r, \\u202e...)."""
    out = []
    for ch in str(text):
        if ch == "\n" and keep_newlines:
            out.append(ch)
        elif ch == "\t":
            out.append(ch)
        elif unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp"):
            out.append(ch.encode("unicode_escape").decode("ascii"))
        else:
            out.append(ch)
    return "".join(out)


def rich_literal(text: object) -> str:
    """`text` to embed in a rich markup string: control characters escaped, markup escaped."""
    return escape(printable(text))
