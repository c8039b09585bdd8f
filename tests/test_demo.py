"""A reduced `drnwm demo` end to end (random-weight tiny models, tiny sizes)."""

from __future__ import annotations

from drnwm.demo import run_demo


def test_reduced_demo_writes_a_self_contained_report(tmp_path):
    res = run_demo(tmp_path / "demo", cases=2, seeds=(0, 1), steps=1, horizons=(1, 2), image_size=32,
                   random_weights=True, ablation=True, progress=False)
    html = res["report"].read_text()
    md = res["markdown"].read_text()
    assert not res["trained"] and "RANDOM-WEIGHT" in md
    assert html.count("data:image/png;base64,") == len(res["plots"]) + len(res["strips"])
    assert len(res["strips"]) == 2 and any(p.name == "rollout_fid.png" for p in res["plots"])
    for title in ("Table 1: Perceptual drift", "Table 2: Geometric drift", "Table 3: MEt3R", "Table 5: Inference"):
        assert title in md and title in html
    assert "| NWM (CDiT, AR) | DR-NWM (AC-DiT, anchor) | Gain (%) |" in md
    assert (tmp_path / "demo" / "runs" / "nwm-ar" / "results.json").is_file()
    # where the time went, stage by stage (printed by `drnwm demo`)
    assert list(res["stages_s"]) == ["world", "NWM AR", "DR-NWM anchor", "AC-DiT AR", "report"]
    assert 0 < sum(res["stages_s"].values()) <= res["wall_s"]
