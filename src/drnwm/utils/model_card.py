"""A model card (README.md) for every exported model folder: what the model is, what it was
trained on, what it needs at inference, and how to load it."""

from __future__ import annotations

from pathlib import Path

from drnwm.utils.io import atomic_write_text


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def model_card(config: dict, n_params: int | None = None, title: str | None = None) -> str:
    """Markdown describing a save_pretrained folder from its config.json dict."""
    arch, m = config.get("arch", "?"), config.get("model") or {}
    cd = m.get("cdit", m) if isinstance(m, dict) else {}
    lines = [f"# {title or 'drnwm ' + arch + ' world model'}", "",
             f"- architecture: {arch} (hidden {cd.get('hidden_size')}, depth {cd.get('depth')}, heads "
             f"{cd.get('num_heads')}, patch {cd.get('patch_size')}, latent {cd.get('in_channels')} x "
             f"{cd.get('input_size')} x {cd.get('input_size')}, context {cd.get('context_size')} frames)"]
    if n_params:
        lines.append(f"- parameters: {n_params / 1e6:.2f}M")
    tok = config.get("tokenizer")
    size = _get(config, "dataset", "image_size") or config.get("image_size")
    lines.append(f"- tokenizer: {tok if tok else 'not recorded (give --vae-path for an SD-VAE model)'}")
    lines.append(f"- image size: {f'{size} x {size} px' if size else 'not recorded'}")
    ds = config.get("dataset") if isinstance(config.get("dataset"), dict) else {}
    if ds.get("metric_waypoint_spacing") is not None:
        lines.append(f"- waypoint spacing: {ds['metric_waypoint_spacing']} m (actions = metres / spacing; a dataset "
                     "with another spacing is refused unless --spacing-override)")
    if ds.get("camera"):
        lines.append(f"- camera: {ds['camera']}")
    if ds.get("name") is not None or ds.get("fps") is not None:
        lines.append(f"- training data: {ds.get('name')} at {ds.get('fps')} fps")
    if config.get("world"):
        lines.append(f"- synthetic world settings: {config['world']}")
    if config.get("diffusion"):
        lines.append(f"- diffusion: {config['diffusion']}")
    tr = config.get("training") or {}
    if tr:
        lines.append(f"- training: step {tr.get('step')}, final loss {tr.get('final_loss')}, exported "
                     f"{tr.get('weights')} weights in {tr.get('dtype')}; the full training config is in config.json")
    src = config.get("source") or {}
    if src:
        lines.append(f"- converted from the NWM checkpoint {src.get('nwm_checkpoint')} ({src.get('which')} weights); "
                     "NWM's released weights are CC-BY-NC")
    lines += ["", "## Use", "", "```python", "import drnwm", "",
              "wm = drnwm.load(\"THIS_FOLDER\")  # data=DATASET_DIR checks the image size, camera and spacing",
              "frame = wm.predict(context_frames, action=(1.0, 0.0, 0.0))  # uint8 (H, W, 3)", "```", "",
              "```bash", "drnwm rollout --checkpoint THIS_FOLDER --data DATASET_DIR --out OUT_DIR", "```", ""]
    return "\n".join(lines)


def write_model_card(directory: str | Path, config: dict, n_params: int | None = None, title: str | None = None) -> Path:
    path = Path(directory) / "README.md"
    atomic_write_text(path, model_card(config, n_params, title))
    return path
