"""`drnwm serve`'s callbacks without a browser (`drnwm.serve.app`): start, forward x3, reset, the
mask overlay, downloads, bad uploads and a checkpoint that does not fit -> messages on the page.
The shipped demo pair at DDIM 2 steps; the frames are checked against the Python API's rollout."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

import drnwm
from drnwm.rollout.interactive import rollout_actions
from drnwm.serve import app
from drnwm.serve.session import FRAMES_PER_MOVE, ServeModels, move_actions, trained_jump

STEPS = 2


@pytest.fixture(scope="module")
def models():
    return ServeModels.load(steps=STEPS, cases=2)


def _drive(models, session, kinds):
    views = []
    for kind in kinds:
        views.append(list(app.move(models, session, kind)))
    return views


def test_the_anchor_schedule_comes_from_the_checkpoint(models):
    # the shipped AC-DiT: chunks of K = 3 with the anchor 4 ahead, anchor jumps of 1..16 in training
    assert (models.interval, models.segment) == (4, 16)
    assert "max_jump" in models.schedule_note and "chunk_size" in models.schedule_note
    assert trained_jump({"training": {"config": {"recipe": {"name": "acdit", "max_jump": 12}}}}) == (
        12, "config.json training.config.recipe.max_jump")
    assert trained_jump({"training": {"config": {"recipe": {"name": "cdit", "goal_range": 64}}}})[0] == 64
    assert trained_jump({}) is None


def test_start_forward_three_times_reset(models):
    start = app.start_case(models, 0, "4 fps")
    session = start.session
    assert "ready" in start.status and not start.message
    assert all(np.array_equal(f, session.context[-1]) for f in (start.oracle, start.nwm, start.drnwm))

    presses = _drive(models, session, ["forward"] * 3)
    for n, views in enumerate(presses, start=1):
        running = [v.status for v in views[:-1]]  # the progress line while each pane works
        assert len(running) == 3 and all("running" in s for s in running)
        final = views[-1]
        assert final.status.startswith(f"move {n} done") and " s " in final.status and not final.message
        for name in ("oracle", "nwm", "drnwm"):
            assert np.array_equal(getattr(final, name), session.frames[name][n * FRAMES_PER_MOVE])
    # each press generated its new frames only (the memo answered the earlier requests)
    assert session.memo["nwm"].generated == 12 and session.memo["drnwm"].generated == 6
    assert final.timeline.shape[1] > 12 * 16

    context, poses = drnwm.frames(models.data, models.cases[0], range(models.num_context))
    actions = np.concatenate([move_actions("forward", models.spacing)] * 3)
    ref = dict(units="metric", poses=poses, seed=models.seed)
    nwm = rollout_actions(models.panes["nwm"].world_model, context, actions, mode="ar", **ref)
    dr = rollout_actions(models.panes["drnwm"].world_model, context, actions, mode="anchor", interval=4, **ref)
    for i in range(12):
        assert np.array_equal(session.frames["nwm"][i + 1], nwm[i]), i
        assert np.array_equal(session.frames["drnwm"][i + 1], dr[i]), i

    again = app.reset(models, session, "1 fps")
    assert again.session is not session and again.session.horizon == 0 and again.session.nwm_step == 4
    assert np.array_equal(again.drnwm, session.context[-1]) and "ready" in again.status


def test_nwm_at_1_fps_and_a_new_dr_nwm_segment(models, monkeypatch):
    """1 fps: one NWM frame per press. With segments of 8 frames, frames 9..12 are the API's anchor
    rollout from DR-NWM's own frames 5..8 (seed + 1): no anchor is further than 8 frames ahead."""
    monkeypatch.setattr(models, "segment", 8)
    session = app.start_case(models, 1, "1 fps").session
    _drive(models, session, ["forward", "left", "right"])
    assert sorted(i for i in session.frames["nwm"] if i >= 1) == [4, 8, 12]
    own, poses = session.frames["drnwm"], session.poses()
    n = models.num_context
    ctx = np.stack([own[i] for i in range(8 - n + 1, 9)])
    second = rollout_actions(models.panes["drnwm"].world_model, ctx, session.actions[8:12], mode="anchor",
                             interval=4, units="metric", poses=poses[8:8 + n], seed=models.seed + 1)
    assert all(np.array_equal(own[9 + i], second[i]) for i in range(4))
    plan = session.schedule_dict()["panes"]["drnwm"]["calls"]
    assert [c["start_frame"] for c in plan] == [0, 8]
    jumps = [r["targets"][0] - r["context"][-1] for c in plan for call in c["schedule"]["calls"]
             if call["kind"] == "anchor" for r in call["requests"]]
    assert max(jumps) <= 8


def test_mask_toggle_and_token_click(models):
    session = app.start_case(models, 0).session
    assert app.mask_view(session, False).caption == "mask overlay off"
    assert "press a move first" in app.mask_view(session, True).caption
    _drive(models, session, ["forward"])
    shown = app.mask_view(session, True)
    assert all(img.shape == (256, 256, 3) for img in (shown.past, shown.goal, shown.future))
    assert "token 27 of goal frame 3" in shown.caption and "anchor 4" in shown.caption
    clicked = app.click_token(session, 250, 5, 256, 256, True)  # top-right corner: token 7
    assert "token 7 " in clicked.caption and session.token == 7
    assert "Oracle frames" in app.mask_view(session, True, app.MASK_SOURCES[1]).caption


def test_downloads(models, tmp_path):
    session = app.start_case(models, 0).session
    assert app.export(session, tmp_path)[0] is None  # nothing driven yet
    _drive(models, session, ["forward", "stop"])
    paths, message = app.export(session, tmp_path)
    assert not message
    gif, sched = paths
    with Image.open(gif) as im:
        assert im.n_frames == 9  # frames 0..8
    plan = json.loads(open(sched).read())
    assert len(plan["actions"]) == 8 and plan["panes"]["drnwm"]["calls"][0]["mode"] == "anchor"
    assert np.allclose(plan["actions"][-1], 0.0)  # stop: standing still


def test_bad_uploads_are_messages(models, tmp_path):
    frames, _ = models.start_case(0)
    good = []
    for i, f in enumerate(frames):
        good.append(tmp_path / f"frame{i}.png")
        Image.fromarray(f).save(good[-1])
    text = tmp_path / "notes.txt"
    text.write_text("not an image")
    small = tmp_path / "small.png"
    Image.fromarray(frames[0][:32, :48]).save(small)
    cases = {
        "is not an image": [*good[:3], text],
        "is 48 x 32 px, but the world models take 64 x 64": [*good[:3], small],
        "upload 4 context frames": good[:2],
    }
    for want, files in cases.items():
        view = app.start_uploads(models, [str(p) for p in files])
        assert view.session is None and want in view.message, view.message
    assert "Press Start first" in next(app.move(models, None, "forward")).message
    assert "NWM rollout must be one of" in app.start_case(models, 0, "2 fps").message
    assert "start case 9 does not exist" in app.start_case(models, 9).message

    view = app.start_uploads(models, [str(p) for p in good])
    assert not view.message and "no true view" in view.oracle_caption
    final = _drive(models, view.session, ["forward"])[0][-1]
    assert final.oracle is None and final.nwm is not None and final.drnwm is not None


def test_a_checkpoint_that_does_not_fit_is_a_message(models, tmp_path):
    from drnwm.demo import make_random_checkpoints

    _, acdit_32px = make_random_checkpoints(tmp_path, image_size=32)
    other = ServeModels.load(str(acdit_32px), "copy-last", data=models.data, steps=1)
    view = app.start_case(other, 0)
    assert "32 x 32" in view.drnwm_caption and "64 x 64" in view.drnwm_caption
    final = list(app.move(other, view.session, "forward"))[-1]
    assert final.drnwm is None and final.nwm is not None
    assert "**Error:**" in final.message and "32 x 32" in final.message


def test_the_page_builds(models):
    pytest.importorskip("gradio")
    page = app.build_app(models)
    assert page is not None
