"""Report writer and `drnwm eval compare` on hand-made results files."""

from __future__ import annotations

import json

import pytest

from drnwm.errors import DataError
from drnwm.eval.report import build_report
from drnwm.eval.tables import component_ablation_table, gain, horizon_table
from drnwm.eval.results import SCHEMA, aggregate, load_results, save_results, unavailable


def _run(name, scale):
    per = {}
    geo = {}
    for h in (1, 2, 4):
        per[str(h)] = {"fid": aggregate([10 * h * scale, 12 * h * scale], 4),
                       "psnr": aggregate([30 / (h * scale)] * 2, 4),
                       "lpips": unavailable("no backbone")}
        geo[str(h)] = {"se": aggregate([5 * h * scale, 5 * h * scale], 4), "ed": aggregate([1.0, float("nan")], 4)}
    return {"schema": SCHEMA, "name": name, "horizons": [1, 2, 4], "config": {"mode": "ar"},
            "protocols": {"rollout": {"perceptual": per, "geometric": geo}}, "unavailable": {"lpips": "no backbone"}}


def test_gain_sign_convention():
    assert gain({"mean": 10.0}, {"mean": 8.0}, True) == pytest.approx(20.0)
    assert gain({"mean": 10.0}, {"mean": 12.0}, False) == pytest.approx(20.0)
    assert gain(unavailable("x"), {"mean": 1.0}, True) is None


def test_seed_spread_is_the_sample_std():
    """± over seeds is the sample std (ddof 1): 1.0 for seeds 1, 2, 3 (population std: 0.816)."""
    from drnwm.eval.tables import fmt

    m = aggregate([1.0, 2.0, 3.0], 4)
    assert m["mean"] == pytest.approx(2.0) and m["std"] == pytest.approx(1.0)
    one = aggregate([5.0, float("nan")], 4)  # one finite seed: no spread, and no "±" in a cell
    assert one["mean"] == 5.0 and one["std"] != one["std"]
    assert fmt(one, 2) == "5.00" and fmt(m, 2) == "2.00 ± 1.00"


def test_horizon_table_layout_and_gain():
    t = horizon_table([_run("NWM", 1.0), _run("Ours", 0.5)], "rollout", "perceptual", ["lpips", "fid", "psnr"], "T1")
    assert t.header == ["Horizon", "Metric", "NWM", "Ours", "Gain (%)"]
    fid_1s = next(r for r in t.rows if r[0] == "1s" and r[1].startswith("FID"))
    assert fid_1s[2] == "11.00 ± 1.41" and fid_1s[4] == "50.0"  # seeds 10, 12: sample std sqrt(2)
    lp = next(r for r in t.rows if r[1].startswith("LPIPS"))
    assert lp[2] == "n/a" and any("LPIPS unavailable: no backbone" in n for n in t.notes)
    assert "1s,FID,11.0,5.5,50.0" in t.csv().replace("\r", "")


def test_report_files_and_compare_cli(tmp_path):
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    for name, scale in (("a", 1.0), ("b", 0.8)):
        save_results(tmp_path / name / "results.json", _run(name.upper(), scale))
    loaded = load_results(tmp_path / "a")
    assert loaded["protocols"]["rollout"]["geometric"]["1"]["ed"]["per_seed"][1] is None  # NaN -> null
    rep = build_report([loaded, load_results(tmp_path / "b")], tmp_path / "rep")
    assert {p.name for p in rep["plots"]} == {"rollout_fid.png", "rollout_psnr.png", "rollout_se.png", "rollout_ed.png"}
    html = rep["html"].read_text()
    assert "data:image/png;base64," in html and "Gain (%)" in html
    assert "sample standard deviation (ddof = 1)" in html and "sample standard deviation (ddof = 1)" in \
        rep["markdown"].read_text()
    res = CliRunner().invoke(build_app(), ["eval", "compare", str(tmp_path / "a"), str(tmp_path / "b"),
                                           "--out", str(tmp_path / "cmp"), "--names", "NWM AR, DR-NWM", "--table5"])
    assert res.exit_code == 0, res.output
    md = (tmp_path / "cmp" / "tables" / "table1_rollout.md").read_text()
    assert "| NWM AR | DR-NWM | Gain (%) |" in md  # a name keeps its inner space
    assert "Table 5" in (tmp_path / "cmp" / "report.md").read_text()
    (tmp_path / "bad.json").write_text(json.dumps({"schema": "other"}))
    with pytest.raises(DataError, match="not a drnwm eval results"):
        load_results(tmp_path / "bad.json")


def test_component_ablation_table():
    variants = []
    for f, m, c, s in ((False, False, False, 1.0), (True, True, True, 0.5)):
        variants.append({"future": f, "mask": m, "chunk": c, "default_interval": 3,
                         "by_interval": {"3": _run("x", s), "1": _run("y", s / 2)}})
    t = component_ablation_table(variants)
    assert t.header[:5] == ["Future Anchor", "Epi. Mask", "Chunk", "SE Int.=3 ↓", "SE Int.=1 ↓"]
    assert t.rows[1][:5] == ["✓", "✓", "✓", "2.50 ± 0.00", "1.25 ± 0.00"]
    assert t.rows[0][5] == "3.75"  # average of 5.0 and 2.5


def test_strip_labels_wrap_long_run_names():
    """A long run name is wrapped into short lines (it made tight_layout shrink every frame of the
    strip); the words survive, a short name is left alone."""
    from drnwm.eval.figures import strip_label

    name = "AC-DiT-long+masks I3, EXACT masks (privileged)"
    label = strip_label(name)
    assert all(len(line) <= 18 for line in label.splitlines()) and len(label.splitlines()) >= 3
    assert label.replace("\n", " ").split() == name.split()
    assert strip_label("NWM AR") == "NWM AR" and strip_label("") == ""
