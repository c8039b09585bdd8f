"""The page of `drnwm serve` (Gradio): pick a start case or upload context frames, drive with the
buttons or the keyboard, watch the oracle, NWM and DR-NWM side by side (docs/serve.md).

The callbacks are plain functions of (ServeModels, Session, inputs) that return `View` tuples
(and `MaskView` for the mask overlay), so tests call them without a browser; `build_app` only wires
them to components. Bad input never raises into the page: a `DrnwmError` becomes the message line.
The page is offline: analytics off, Gradio's own fonts, no asset from outside the machine.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from drnwm.errors import ConfigError, DrnwmError
from drnwm.serve.session import (
    FRAMES_PER_MOVE,
    MOVES,
    NWM_STEPS,
    PANE_TITLES,
    PANES,
    ServeModels,
    Session,
    mask_overlay,
    read_uploads,
    token_at,
)

DEFAULT_PORT = 7860
MASK_SOURCES = ("DR-NWM's frames", "true frames (oracle)")

# Keys -> the button they press (ignored while typing in a field).
KEYS = {"ArrowUp": "forward", "w": "forward", "ArrowLeft": "left", "a": "left", "ArrowRight": "right", "d": "right",
        "ArrowDown": "stop", "s": "stop", " ": "stop", "r": "reset"}
KEYS_SCRIPT = """<script>
document.addEventListener("keydown", (e) => {
  const t = e.target && e.target.tagName;
  if (t === "INPUT" || t === "TEXTAREA" || t === "SELECT" || e.ctrlKey || e.metaKey || e.altKey) return;
  const button = (%s)[e.key];
  if (!button) return;
  const el = document.getElementById("btn-" + button);
  if (el) { e.preventDefault(); el.click(); }
});
</script>""" % json.dumps(KEYS)
# 64 px frames shown large and sharp (nearest-neighbour), the timeline at a readable height
CSS = """
#pane-oracle img, #pane-nwm img, #pane-drnwm img { width: 100%; height: 100%; object-fit: contain; }
#timeline img { height: 150px; width: auto; max-width: none; }
#timeline { overflow-x: auto; }
img { image-rendering: pixelated; }
"""


class View(NamedTuple):
    """What a callback shows: the session, each pane's latest frame (uint8 (H, W, 3) or None) and
    caption, the status line (seconds per step), the timeline strip and the message line."""

    session: Session | None
    oracle: np.ndarray | None
    nwm: np.ndarray | None
    drnwm: np.ndarray | None
    oracle_caption: str
    nwm_caption: str
    drnwm_caption: str
    status: str
    timeline: np.ndarray | None
    message: str


class MaskView(NamedTuple):
    """The mask overlay: past, goal and future images (uint8, None when there is nothing to show)."""

    past: np.ndarray | None
    goal: np.ndarray | None
    future: np.ndarray | None
    caption: str


def error_message(e: Exception) -> str:
    return f"**Error:** {e}"


def pane_caption(models: ServeModels, session: Session | None, name: str) -> str:
    pane = models.panes[name]
    error = session.errors[name] if session is not None else pane.error
    if error:
        return f"**{PANE_TITLES[name]}** - {error}"
    what = {"oracle": "renders the true frame at each commanded pose",
            "nwm": (f"{pane.label}, AR at {_fps_name(session.nwm_step)}" if session is not None
                    else f"{pane.label}, AR"),
            "drnwm": f"{pane.label}, {models.schedule_note}"}[name]
    frame = f" - frame {session.horizon}" if session is not None else ""
    return f"**{PANE_TITLES[name]}**{frame}: {what}"


def nwm_step(fps: str) -> int:
    """NWM's AR step in frames for the page's "1 fps" / "4 fps" choice."""
    if fps not in NWM_STEPS:
        raise ConfigError(f"NWM rollout must be one of {', '.join(NWM_STEPS)}, got {fps!r}")
    return NWM_STEPS[fps]


def _fps_name(step: int) -> str:
    return next(k for k, v in NWM_STEPS.items() if v == step)


def render(models: ServeModels, session: Session | None, message: str = "", status: str | None = None) -> View:
    if session is None:
        return View(None, None, None, None, *(pane_caption(models, None, n) for n in PANES),
                    status or "press Start", None, message)
    if status is None:
        status = session.timing_text() if session.horizon else (
            f"{session.source}: ready - press forward / left / right / stop (keys: arrows or w a d s, r = reset)")
    frames = [session.latest(n) for n in PANES]
    return View(session, *frames, *(pane_caption(models, session, n) for n in PANES), status,
                session.timeline(), message)


# --- callbacks ---------------------------------------------------------------------------------
def start_case(models: ServeModels, case: int, fps: str = "4 fps") -> View:
    """A new drive from start case `case` of the synthetic world; NWM at `fps` (1 fps or 4 fps)."""
    try:
        frames, poses = models.start_case(int(case))
        session = Session(models, frames, poses, nwm_step=nwm_step(fps),
                          source=f"start case {int(case)} ({models.cases[int(case)]})")
    except (DrnwmError, ValueError, TypeError) as e:
        return render(models, None, error_message(e))
    return render(models, session)


def start_uploads(models: ServeModels, files, fps: str = "4 fps") -> View:
    """A new drive from uploaded context frames (oldest first); a bad upload is a message."""
    try:
        frames = read_uploads(files, models)
        session = Session(models, frames, None, nwm_step=nwm_step(fps), source=f"{len(frames)} uploaded frames")
    except DrnwmError as e:
        return render(models, None, error_message(e))
    return render(models, session)


def move(models: ServeModels, session: Session | None, kind: str) -> Iterator[View]:
    """One press: command FRAMES_PER_MOVE frames of `kind` motion, then extend each pane in turn,
    yielding the page after each (the panes update as they finish)."""
    if session is None:
        yield render(models, None, "**Press Start first** (or start from uploaded frames).")
        return
    try:
        session.push(kind)
    except DrnwmError as e:
        yield render(models, session, error_message(e))
        return
    for i, name in enumerate(PANES):
        if session.active(name):
            yield render(models, session, status=f"move {session.moves}: running {PANE_TITLES[name]} "
                                                  f"({i + 1}/{len(PANES)}) ...")
            session.advance(name)
    errors = [f"{PANE_TITLES[n]}: {session.errors[n]}" for n in PANES if session.errors[n] and n != "oracle"]
    yield render(models, session, "" if not errors else error_message("; ".join(errors)))


def reset(models: ServeModels, session: Session | None, fps: str | None = None) -> View:
    """Back to the drive's start frames (same start; NWM at `fps`, default: the drive's rate)."""
    if session is None:
        return render(models, None)
    try:
        step = session.nwm_step if fps is None else nwm_step(fps)
    except DrnwmError as e:
        return render(models, session, error_message(e))
    fresh = Session(models, session.context, session.context_poses, nwm_step=step, source=session.source)
    return render(models, fresh)


def mask_view(session: Session | None, show: bool, source: str = MASK_SOURCES[0],
              token: int | None = None) -> MaskView:
    """The epipolar mask overlay of `token` (default: the session's clicked token) on DR-NWM's
    latest chunk, drawn on DR-NWM's frames or on the true frames at the same poses."""
    if not show:
        return MaskView(None, None, None, "mask overlay off")
    if session is None or session.horizon == 0:
        return MaskView(None, None, None, "press a move first: the overlay shows DR-NWM's latest chunk")
    if token is not None:
        session.token = int(token)
    try:
        out = mask_overlay(session, session.token, frames="oracle" if source == MASK_SOURCES[1] else "drnwm")
    except DrnwmError as e:
        return MaskView(None, None, None, error_message(e))
    if out is None:
        return MaskView(None, None, None, "no DR-NWM chunk to show (the DR-NWM pane is off)")
    return MaskView(*out)


def click_token(session: Session | None, x: float, y: float, width: int, height: int, show: bool,
                source: str = MASK_SOURCES[0]) -> MaskView:
    """A click at (x, y) on the goal image (width x height px) selects the token under it."""
    if session is None:
        return mask_view(None, show, source)
    return mask_view(session, True, source, token_at(session, x, y, width, height))


def export(session: Session | None, out_dir=None) -> tuple[list[str] | None, str]:
    """(paths of rollout.gif and schedule.json, message) for the download box."""
    if session is None or session.horizon == 0:
        return None, "**Nothing to download yet:** start and drive first."
    out = Path(out_dir or tempfile.mkdtemp(prefix="drnwm-serve-export-"))
    out.mkdir(parents=True, exist_ok=True)
    gif, sched = out / "rollout.gif", out / "schedule.json"
    gif.write_bytes(session.gif_bytes())
    sched.write_text(json.dumps(session.schedule_dict(), indent=1))
    return [str(gif), str(sched)], ""


# --- the page ----------------------------------------------------------------------------------
def _gradio():
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")  # before the import: no calls home
    try:
        import gradio as gr
    except ImportError:
        raise ConfigError("the page needs gradio: pip install -r requirements.txt (it pins the version)") from None
    return gr


def build_app(models: ServeModels):
    """The Gradio Blocks of the page (not launched)."""
    gr = _gradio()
    with gr.Blocks(title="drnwm serve", analytics_enabled=False) as page:
        state = gr.State(None)
        gr.Markdown("## DR-NWM: drive the world models\nPick a start case (or upload context frames), press "
                    "**Start**, then drive: each press is one second of motion "
                    f"({FRAMES_PER_MOVE} frames). Keys: arrows or w / a / d, s or space = stop, r = reset.")
        with gr.Row():
            case = gr.Dropdown(choices=[(f"case {i}: {t}", i) for i, t in enumerate(models.cases)], value=0,
                               label="start case (synthetic world)", elem_id="case")
            fps = gr.Radio(list(NWM_STEPS), value="4 fps", label="NWM rollout (AR step 4 or 1 frames)", elem_id="fps")
            start_btn = gr.Button("Start", variant="primary", elem_id="btn-start")
        with gr.Accordion(f"or start from {models.num_context} uploaded context frames "
                          f"({models.image_size[1]} x {models.image_size[0]} px, oldest first)", open=False):
            uploads = gr.File(file_count="multiple", label="context frames", elem_id="uploads")
            upload_btn = gr.Button("Start from uploaded frames", elem_id="btn-upload")
        message = gr.Markdown(elem_id="message")
        images, captions = [], []
        with gr.Row():
            for name in PANES:
                with gr.Column():
                    images.append(gr.Image(label=PANE_TITLES[name], format="png", interactive=False, height=256,
                                           elem_id=f"pane-{name}", buttons=[]))
                    captions.append(gr.Markdown(pane_caption(models, None, name), elem_id=f"caption-{name}"))
        with gr.Row():
            buttons = {kind: gr.Button(kind, elem_id=f"btn-{kind}") for kind in MOVES}
            reset_btn = gr.Button("reset", elem_id="btn-reset", variant="stop")
        status = gr.Markdown("press Start", elem_id="status")
        timeline = gr.Image(label="timeline: oracle / NWM / DR-NWM, frames 0..T", format="png", interactive=False,
                            elem_id="timeline", buttons=[])
        with gr.Row():
            show_mask = gr.Checkbox(label="epipolar mask overlay (click a token on the goal frame)",
                                    elem_id="mask-toggle")
            mask_source = gr.Radio(list(MASK_SOURCES), value=MASK_SOURCES[0], label="drawn on", elem_id="mask-source")
        with gr.Row():
            mask_imgs = [gr.Image(label=f"{n} frame", format="png", interactive=False, elem_id=f"mask-{n}", buttons=[])
                         for n in ("past", "goal", "future")]
        mask_caption = gr.Markdown(elem_id="mask-caption")
        with gr.Row():
            export_btn = gr.Button("Download: rollout GIF + schedule JSON", elem_id="btn-export")
            downloads = gr.File(label="downloads", file_count="multiple", interactive=False, elem_id="downloads")

        view = [state, *images, *captions, status, timeline, message]
        mask_out = [*mask_imgs, mask_caption]
        world = dict(concurrency_id="world", concurrency_limit=1)  # one model call at a time, in order

        start_btn.click(lambda c, f: start_case(models, c, f), [case, fps], view, **world)
        upload_btn.click(lambda files, f: start_uploads(models, files, f), [uploads, fps], view, **world)
        for kind, btn in buttons.items():
            btn.click(_mover(models, kind), [state], view, trigger_mode="multiple", **world).then(
                mask_view, [state, show_mask, mask_source], mask_out)
        reset_btn.click(lambda s, f: reset(models, s, f), [state, fps], view, **world).then(
            mask_view, [state, show_mask, mask_source], mask_out)
        show_mask.change(mask_view, [state, show_mask, mask_source], mask_out)
        mask_source.change(mask_view, [state, show_mask, mask_source], mask_out)

        def on_select(session, show, source, evt):
            size = models.image_size  # the overlay images are 4x the frames (mask_overlay's scale)
            x, y = evt.index
            return click_token(session, x, y, 4 * size[1], 4 * size[0], show, source)

        on_select.__annotations__["evt"] = gr.SelectData  # how Gradio knows to pass the click

        mask_imgs[1].select(on_select, [state, show_mask, mask_source], mask_out)
        export_btn.click(lambda s: export(s), [state], [downloads, message])
    return page


def _mover(models: ServeModels, kind: str):
    def run(session):
        yield from move(models, session, kind)

    return run


def launch(models: ServeModels, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, block: bool = True):
    """Serve the page on http://host:port (block=False returns the running Blocks; `.close()` stops it)."""
    page = build_app(models)
    page.queue(default_concurrency_limit=1)
    try:
        page.launch(server_name=host, server_port=port, prevent_thread_lock=not block, show_error=False, quiet=True,
                    ssr_mode=False, pwa=False, mcp_server=False, css=CSS, head=KEYS_SCRIPT, footer_links=[])
    except OSError as e:  # Gradio's "Cannot find empty port": the port is taken
        raise ConfigError(f"cannot serve on {host}:{port} ({e}): choose another --port") from None
    return page
