"""Schedules are checked without any model: who is conditioned on what, and in which call."""

import json

import pytest

from drnwm.errors import ConfigError
from drnwm.rollout.schedule import Schedule, anchor_schedule, anchor_steps, ar_schedule, parse_horizon


@pytest.mark.parametrize("horizon", [4, 16, 64])
def test_ar_every_target_uses_the_four_frames_before_it(horizon):
    s = ar_schedule(horizon, num_context=4, step=1)
    assert s.targets() == list(range(1, horizon + 1))
    assert len(s.calls) == horizon
    for t, (ctx, fut) in s.conditioning().items():
        assert ctx == [t - 4, t - 3, t - 2, t - 1]
        assert fut is None


def test_ar_step4_slides_over_existing_frames():
    s = ar_schedule(16, num_context=4, step=4)
    assert s.targets() == [4, 8, 12, 16]
    cond = s.conditioning()
    assert cond[4][0] == [-3, -2, -1, 0]
    assert cond[8][0] == [-2, -1, 0, 4]
    assert cond[16][0] == [0, 4, 8, 12]


@pytest.mark.parametrize("mode", ["rolling", "anchors"])
@pytest.mark.parametrize("horizon,interval", [(64, 4), (16, 4), (10, 4), (12, 3)])
def test_anchor_schedule_conditioning(mode, horizon, interval):
    s = anchor_schedule(horizon, 4, interval, mode)
    ks = anchor_steps(horizon, interval)
    assert sorted(s.targets()) == list(range(1, horizon + 1))
    # All anchors in the first call, conditioned only on the observations.
    assert s.calls[0].kind == "anchor" and s.calls[0].targets == ks
    cond = s.conditioning()
    for k in ks:
        ctx, fut = cond[k]
        assert ctx == [-3, -2, -1, 0] and fut is None
    # Every chunk frame: closed by the next anchor, context ends at the previous anchor.
    for t in set(range(1, horizon + 1)) - set(ks):
        ctx, fut = cond[t]
        closing = min(k for k in ks if k > t)
        opening = max([0] + [k for k in ks if k < t])
        assert fut == closing
        assert ctx[-1] == opening and len(ctx) == 4
        if mode == "rolling":
            assert ctx == list(range(opening - 3, opening + 1))
        else:
            assert all(i <= 0 or i in ks for i in ctx)


def test_anchors_mode_chunks_independent_and_one_call():
    s = anchor_schedule(64, 4, 4, "anchors")
    assert len(s.calls) == 2 and s.calls[1].kind == "chunk"
    assert len(s.calls[1].requests) == 16
    chunk_frames = set(s.calls[1].targets)
    for req in s.calls[1].requests:
        assert not (set(req.context) | {req.future}) & chunk_frames
    assert s.conditioning()[9][0] == [-1, 0, 4, 8]


def test_rolling_chunks_are_sequential():
    s = anchor_schedule(16, 4, 4, "rolling")
    assert [c.kind for c in s.calls] == ["anchor", "chunk", "chunk", "chunk", "chunk"]
    assert s.conditioning()[5] == ([1, 2, 3, 4], 8)


def test_schedule_json_roundtrip(tmp_path):
    s = anchor_schedule(16, 4, 4, "rolling")
    s.save(tmp_path / "s.json")
    d = json.loads((tmp_path / "s.json").read_text())
    assert d["calls"][1]["conditioning"]["1"] == {"context": [-3, -2, -1, 0], "future": 4}
    assert Schedule.load(tmp_path / "s.json") == s


def test_validate_catches_use_before_generation():
    s = ar_schedule(4)
    s.calls.reverse()
    with pytest.raises(ConfigError):
        s.validate()


def test_parse_horizon():
    assert parse_horizon("16s") == 64 and parse_horizon("8") == 8 and parse_horizon(3) == 3
    with pytest.raises(ConfigError):
        parse_horizon("abc")


def test_pruned_keeps_what_the_needed_frames_depend_on():
    # anchor mode: the last frame is an anchor made from the observations: one request is left
    full = anchor_schedule(8, 4, 4, "anchors")
    last = full.pruned({8})
    assert [(c.kind, [r.targets for r in c.requests]) for c in last.calls] == [("anchor", [[8]])]
    assert last.calls[0].requests[0].context == [-3, -2, -1, 0]
    # a rolling chunk frame needs its chunk, the anchors it sees and every earlier chunk it rolls on
    rolling = anchor_schedule(12, 4, 4, "rolling")
    mid = rolling.pruned({6})
    assert sorted(mid.targets()) == [1, 2, 3, 4, 5, 6, 7, 8]
    assert mid.conditioning()[6] == rolling.conditioning()[6]
    # AR: every step feeds the next; nothing is dropped
    assert ar_schedule(8, 4).pruned({8}).targets() == list(range(1, 9))
