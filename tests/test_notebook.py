"""notebooks/interactive.ipynb runs headless (nbclient), so it cannot rot: it loads the shipped
model and the oracle, presses forward / left / forward, and draws the prediction, the true frame
and a token's epipolar mask."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "interactive.ipynb"


def test_interactive_notebook_runs_headless(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    pytest.importorskip("drnwm.synthetic")
    monkeypatch.setenv("DRNWM_NOTEBOOK_STEPS", "2")  # the kernel inherits it: 2 sampler steps per frame
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "3 moves; model vs oracle PSNR" in text, text
    assert os.environ.get("DRNWM_NOTEBOOK_STEPS") == "2"
