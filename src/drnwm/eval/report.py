"""The evaluation report: report.md and report.html (runs, tables, figures), beside each table's
Markdown and CSV, from saved results. The tables are `drnwm.eval.tables`, the figures
`drnwm.eval.figures`; this module lays them out.
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

from drnwm.eval.figures import load_strips, plot_metric, plot_strip
from drnwm.eval.tables import (GEOMETRIC, PERCEPTUAL, STD_NOTE, Table, baseline_table, horizon_table, met3r_table,
                               planning_table)
from drnwm.utils.io import atomic_write_text


def _code_label(code: dict | None) -> str:
    """'drnwm 0.1.0, source 1a2b3c4d, git 0f1e2d3 (+ local changes)' or 'not recorded' (older runs)."""
    if not code:
        return "not recorded"
    git = code.get("git")
    at = f", git {git['commit'][:7]}" + (" (+ local changes)" if git.get("dirty") else "") if git else ""
    return f"drnwm {code.get('drnwm')}, source {str(code.get('source_sha256'))[:8]}{at}"


def _run_description(r: dict) -> str:
    """One run's line in a report: its key settings and the code that measured it (a merged run: each
    seed run's code, listed once per distinct version)."""
    cfg = r.get("config", {})
    parts = [f"{k}={cfg[k]}" for k in ("checkpoint", "mode", "protocol", "cases", "seeds", "sampler", "steps") if k in cfg]
    code = r.get("code")
    labels = [_code_label(c) for c in code] if isinstance(code, list) else [_code_label(code)]
    parts.append("code: " + "; ".join(dict.fromkeys(labels)))
    return ", ".join(parts)


def build_report(runs: list[dict], out: str | os.PathLike, title: str = "drnwm evaluation report",
                 extra_tables: list[Table] | None = None, intro: str = "", n_strips: int = 2) -> dict:
    """Write report.md, report.html, tables/*.{md,csv}, plots/*.png, strips/*.png under `out`.

    Returns {"markdown": path, "html": path, "tables": [...], "plots": [...], "strips": [...]}.
    """
    out = Path(out)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(exist_ok=True)
    (out / "strips").mkdir(exist_ok=True)
    tables: list[tuple[str, Table]] = []
    for protocol, tag in (("rollout", "rollout"), ("time", "time")):
        if any(protocol in (r.get("protocols") or {}) for r in runs):
            tables.append((f"table1_{tag}", horizon_table(runs, protocol, "perceptual", PERCEPTUAL,
                                                          f"Table 1: Perceptual drift ({protocol} protocol)")))
            tables.append((f"table2_{tag}", horizon_table(runs, protocol, "geometric", GEOMETRIC,
                                                          f"Table 2: Geometric drift ({protocol} protocol)")))
    for protocol in ("time", "rollout"):
        for i, r in enumerate(runs):
            t = baseline_table(r, protocol)
            if t is not None:
                tables.append((f"vs_copy_last_{protocol}" + (f"_{i + 1}" if len(runs) > 1 else ""), t))
    if any("met3r" in ((r.get("protocols") or {}).get("rollout") or {}) for r in runs):
        tables.append(("table3_met3r", met3r_table(runs)))
    if any("planning" in (r.get("protocols") or {}) for r in runs):
        tables.append(("table4_planning", planning_table(runs)))
    for i, t in enumerate(extra_tables or []):
        tables.append((f"extra{i + 1}", t))
    for name, t in tables:
        atomic_write_text(out / "tables" / f"{name}.md", t.markdown())
        atomic_write_text(out / "tables" / f"{name}.csv", t.csv())

    plots = []
    for protocol in ("rollout", "time"):
        for section, metrics in (("perceptual", PERCEPTUAL), ("geometric", GEOMETRIC)):
            for m in metrics:
                p = out / "plots" / f"{protocol}_{m}.png"
                if plot_metric(runs, protocol, section, m, p):
                    plots.append(p)
    strips_data = [load_strips(r) for r in runs]
    strips = []
    for c in range(n_strips):
        p = out / "strips" / f"case{c}.png"
        if plot_strip(runs, strips_data, c, p):
            strips.append(p)

    md = [f"# {title}", ""]
    if intro:
        md += [intro, ""]
    md += ["## Runs", ""]
    for r in runs:
        md.append(f"- **{r.get('name')}**: " + _run_description(r))
        for n in r.get("notes", []) or []:
            md.append(f"  - {n}")
    md.append("")
    md += ["## Tables", "", STD_NOTE, ""] + [t.markdown() for _, t in tables]
    if plots:
        md += ["## Metrics vs horizon", ""] + [f"![{p.stem}](plots/{p.name})" for p in plots] + [""]
    if strips:
        md += ["## Qualitative strips", "", "Rows: ground truth, then each method; columns: horizons.", ""]
        md += [f"![{p.stem}](strips/{p.name})" for p in strips] + [""]
    atomic_write_text(out / "report.md", "\n".join(md))

    def img(p: Path) -> str:
        data = base64.b64encode(p.read_bytes()).decode()
        return f"<img alt='{html.escape(p.stem)}' src='data:image/png;base64,{data}'/>"

    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
             "margin:8px 0}td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}img{margin:4px;"
             "max-width:100%}.notes{font-size:12px;color:#555}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if intro:
        parts.append(f"<p>{html.escape(intro)}</p>")
    parts.append("<h2>Runs</h2><ul>")
    for r in runs:
        desc = _run_description(r)
        notes = "".join(f"<li>{html.escape(n)}</li>" for n in r.get("notes", []) or [])
        parts.append(f"<li><b>{html.escape(str(r.get('name')))}</b>: {html.escape(desc)}<ul>{notes}</ul></li>")
    parts.append(f"</ul><h2>Tables</h2><p class='notes'>{html.escape(STD_NOTE)}</p>" + "".join(t.html() for _, t in tables))
    if plots:
        parts.append("<h2>Metrics vs horizon</h2>" + "".join(img(p) for p in plots))
    if strips:
        parts.append("<h2>Qualitative strips</h2><p>Rows: ground truth, then each method; columns: horizons.</p>"
                     + "".join(img(p) for p in strips))
    parts.append("</body></html>")
    atomic_write_text(out / "report.html", "\n".join(parts))
    return {"markdown": out / "report.md", "html": out / "report.html", "tables": [n for n, _ in tables],
            "plots": plots, "strips": strips}
