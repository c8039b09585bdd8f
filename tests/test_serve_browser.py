"""`drnwm serve` end to end in a real headless Chromium: the page is served on 127.0.0.1, Debian's
/usr/bin/chromium (driven through Playwright's Python package; no browser is downloaded) presses
forward three times (the keyboard twice, the button once), and the frame each pane shows after
each press is read back from its <img> (a lossless PNG) and compared pixel-exactly with the
Python API's rollout (`rollout_actions`) of the same start case, actions and seed on world models
loaded as the page loads them (`drnwm.load(..., steps, max_batch=1)`). No request may leave the
machine (fonts, CDNs, analytics). Saves a screenshot in the test's folder, and as the README's
docs/figures/serve.png when DRNWM_WRITE_FIGURES=1 (a test run leaves the checkout as it was).
"""

from __future__ import annotations

import io
import os
import shutil
import socket
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
STEPS = 2  # DDIM steps: the test checks the plumbing, not the picture quality
PRESSES = 3
README_FIGURE = Path(__file__).resolve().parents[1] / "docs" / "figures" / "serve.png"
LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}

pytestmark = [
    pytest.mark.skipif(not os.access(CHROMIUM, os.X_OK),
                       reason=f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium; `make install` does it)"),
    pytest.mark.timeout(240),
]
pw_api = pytest.importorskip("playwright.sync_api", reason="playwright (requirements.txt) is not installed")
pytest.importorskip("gradio", reason="gradio (requirements.txt) is not installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from drnwm.serve.app import launch
    from drnwm.serve.session import ServeModels

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GRADIO_TEMP_DIR", str(tmp_path_factory.mktemp("gradio")))  # the page's image files
        models = ServeModels.load(steps=STEPS, cases=1)
        port = _free_port()
        page = launch(models, host="127.0.0.1", port=port, block=False)
        try:
            yield models, f"http://127.0.0.1:{port}/"
        finally:
            page.close()


def _png(ctx, url: str) -> np.ndarray:
    from PIL import Image

    resp = ctx.request.get(url)
    assert resp.ok, f"{url}: HTTP {resp.status}"
    return np.asarray(Image.open(io.BytesIO(resp.body())).convert("RGB"))


def test_three_presses_match_the_python_api(served, tmp_path):
    import drnwm
    from drnwm.rollout.interactive import rollout_actions
    from drnwm.serve.session import DEFAULT_BASELINE, DEFAULT_CHECKPOINT, FRAMES_PER_MOVE, move_actions

    models, url = served
    requests: list[str] = []
    shown = {name: [] for name in ("oracle", "nwm", "drnwm")}
    with pw_api.sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True,
                                                    args=ARGS, viewport={"width": 1280, "height": 1000})
        try:
            ctx.on("request", lambda r: requests.append(r.url))  # every page and worker of the profile
            page = ctx.new_page()
            page.goto(url)
            page.get_by_label("1 fps").check()  # NWM at 1 fps: one model call per press
            page.click("#btn-start")
            page.wait_for_function("document.querySelector('#status').innerText.includes('ready')", timeout=60_000)
            for press in range(1, PRESSES + 1):
                if press == 2:
                    page.click("#btn-forward")
                else:
                    page.locator("body").click(position={"x": 5, "y": 5})  # focus off any field: keys drive
                    page.keyboard.press("ArrowUp")
                page.wait_for_function(f"document.querySelector('#status').innerText.includes('move {press} done')",
                                       timeout=60_000)
                for name in shown:
                    src = page.eval_on_selector(f"#pane-{name} img", "e => e.src")
                    shown[name].append(_png(ctx, src))
            message = page.inner_text("#message")
            page.click("#mask-toggle input")  # the epipolar mask overlay of DR-NWM's last chunk
            page.wait_for_function("document.querySelector('#mask-caption').innerText.includes('token')",
                                   timeout=30_000)
            shot = tmp_path / "serve.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 10_000
            if os.environ.get("DRNWM_WRITE_FIGURES") == "1":
                shutil.copyfile(shot, README_FIGURE)
        finally:
            ctx.close()

    assert not message.strip(), f"the page reported: {message}"
    outside = sorted({u for u in requests if urlparse(u).scheme in ("http", "https", "ws", "wss")
                      and urlparse(u).hostname not in LOOPBACK})
    assert not outside, f"the page fetched from outside the machine: {outside}"
    assert len(requests) > 10, f"only {len(requests)} requests seen: is the request hook working?"

    context, poses = drnwm.frames(models.data, models.cases[0], range(models.num_context))
    actions = np.concatenate([move_actions("forward", models.spacing)] * PRESSES)
    common = dict(units="metric", poses=poses, seed=models.seed)
    expected = {
        "oracle": rollout_actions(drnwm.load("oracle", data=models.data), context, actions, mode="ar", **common),
        "nwm": rollout_actions(drnwm.load(DEFAULT_BASELINE, data=models.data, steps=STEPS, max_batch=1), context,
                               actions, mode="ar", step=FRAMES_PER_MOVE, return_indices=True, **common),
        "drnwm": rollout_actions(drnwm.load(DEFAULT_CHECKPOINT, data=models.data, steps=STEPS, max_batch=1), context,
                                 actions, mode="anchor", interval=models.interval, **common),
    }
    nwm_frames, nwm_indices = expected["nwm"]  # 1 fps: frames 4, 8, 12
    expected["nwm"] = {i: f for i, f in zip(nwm_indices, nwm_frames)}
    expected["oracle"], expected["drnwm"] = ({i + 1: f for i, f in enumerate(expected[k])} for k in ("oracle", "drnwm"))
    for name, frames in shown.items():
        for press, got in enumerate(frames, start=1):
            want = expected[name][press * FRAMES_PER_MOVE]
            assert got.shape == want.shape, f"{name}, press {press}: shows {got.shape}, the API gives {want.shape}"
            assert np.array_equal(got, want), (f"{name}, press {press}: {int((got != want).any(-1).sum())} pixels "
                                               "differ from the API's rollout")
    # the three presses showed three different frames in every model pane (a frozen page cannot pass)
    for name in ("nwm", "drnwm"):
        assert not np.array_equal(shown[name][0], shown[name][2])
