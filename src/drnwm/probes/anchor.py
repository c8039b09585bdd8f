"""Does an AC-DiT read its future anchor, and would epipolar masks change its prediction?

Held-out chunk samples (the validation split by default), every variant at the same x_t, t and
noise; reported per variant: the x0-MSE (latent space) of the chunk frames and its paired
relative change against the model as trained, with a 95% bootstrap CI over the chunks:

- `swapped anchor`: another sample's anchor (each chunk's partner drawn from the whole probe set:
  a fixed, seeded derangement of the chosen chunks, so no chunk keeps its own anchor, whatever the
  batch size). Its cost is how much the prediction depends on the anchor (what FA and, if the model
  has it, the anchor's concatenation carry).
- `no anchor`: the chunk generated from the past context only.
- `masks <source>`: the masks built from `source` (`exact` = the synthetic world's exact
  correspondences, PRIVILEGED; `poses` = F from the poses with the mask config's matcher) applied at
  inference, to a model trained with or without them. A model whose prediction does not move when
  masks are applied cannot be steered by them: the masked paths carry nothing to remove.

These are the go/no-go figures of a masks experiment (docs/experiments/masks.md).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from drnwm.data.gnm import GNMDataset
from drnwm.data.samples import ChunkSamples, collate_dicts
from drnwm.diffusion import GaussianDiffusion
from drnwm.errors import ConfigError
from drnwm.metrics.stats import relative_reduction_ci
from drnwm.masks.epipolar import MaskConfig
from drnwm.models import from_pretrained
from drnwm.models.acdit import ACDiT

MASK_SOURCES = ("exact", "poses")


SWAP_SALT = 0x5A7  # the swap partners' generator: seed + SWAP_SALT (the draws of t and noise are untouched)


def check_probe_request(samples, chunk_size=None) -> None:
    """ConfigError unless samples >= 2 (the swapped anchor needs another sample) and chunk_size is
    None (the model's) or >= 1."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise ConfigError(f"--samples must be an integer >= 2 (the swapped anchor is another sample's), "
                          f"got {samples!r}")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ConfigError(f"--chunk-size must be an integer >= 1 (or left out: the model's), got {chunk_size!r}")


def swap_partners(n: int, seed: int) -> list[int]:
    """A seeded derangement of range(n) (n >= 2): position i gets partner[i] != i. A random cyclic
    order of the n samples, each paired with the next, so every sample lends its anchor once."""
    if n < 2:
        raise ConfigError(f"the swapped anchor needs at least 2 samples, got {n}")
    order = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed) + SWAP_SALT)).tolist()
    partner = [0] * n
    for k, i in enumerate(order):
        partner[i] = order[(k + 1) % n]
    return partner


def _masked_copy(model: ACDiT, use_mask: bool) -> ACDiT:
    """The same weights with the mask switch set (the switch changes no parameter)."""
    if model.ac_cfg.use_mask == use_mask:
        return model
    twin = ACDiT(dataclasses.replace(model.ac_cfg, use_mask=use_mask))
    twin.load_state_dict(model.state_dict())
    return twin.eval().requires_grad_(False)


def anchor_probe(checkpoint: str | Path, data: str | Path, *, split: str = "val", samples: int = 96,
                 chunk_size: int | None = None, mask_sources=MASK_SOURCES, t_range=(500, 1000), seed: int = 0,
                 batch: int = 8, progress=None) -> dict:
    """-> {"n": chunks, "rows": {variant: {"mse", "change", "ci_low", "ci_high"}}, "per_chunk": {...}}.
    change = mean(variant) / mean(as trained) - 1 (positive: the variant's error is higher)."""
    from drnwm.rollout.model import checkpoint_mask_config, checkpoint_tokenizer
    from drnwm.masks.samples import MaskedChunks

    check_probe_request(samples, chunk_size)
    model, cfg = from_pretrained(checkpoint)
    if not isinstance(model, ACDiT):
        raise ConfigError(f"{checkpoint}: `probe anchor` needs an AC-DiT checkpoint, got a {type(model).__name__}")
    model = model.float().eval().requires_grad_(False)
    for s in mask_sources:
        if s not in MASK_SOURCES:
            raise ConfigError(f"mask source {s!r}: use {', '.join(MASK_SOURCES)}")
    size = (cfg.get("dataset") or {}).get("image_size", 64)
    ds = GNMDataset(data, image_size=size)
    K = int(chunk_size or model.ac_cfg.chunk_size)
    if K > model.ac_cfg.chunk_size:
        raise ConfigError(f"chunk of {K} frames: the model's chunk_size is {model.ac_cfg.chunk_size}")
    grid = model.cfg.input_size // model.cfg.patch_size
    notes: list = []
    trained_masks = cfg.get("masks") if isinstance(cfg.get("masks"), dict) else {}
    mask_cfg = dataclasses.replace(checkpoint_mask_config(trained_masks, notes) or MaskConfig(),
                                   image_size=(size, size), grid=(grid, grid))
    chunks = ChunkSamples(ds, split=split, chunk_size=K, seed=123, context_size=model.cfg.context_size,
                          rel_t_scale=model.cfg.rel_t_scale)
    if len(chunks) == 0:
        raise ConfigError(f"no chunk samples of {K} frames in split {split!r} of {data}")
    masked = {s: MaskedChunks(chunks, mask_cfg, s) for s in mask_sources}
    trained_source = trained_masks.get("source") if model.ac_cfg.use_mask else None
    if trained_source not in (None, "none") and trained_source not in masked:
        masked[trained_source] = MaskedChunks(chunks, mask_cfg, trained_source)
    with_masks = _masked_copy(model, True)
    tok = checkpoint_tokenizer(Path(checkpoint), cfg)
    diffusion = GaussianDiffusion(prediction=(cfg.get("diffusion") or {}).get("prediction", "eps"))
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(chunks), generator=g)[:samples].tolist()
    if len(idx) < 2:
        raise ConfigError(f"split {split!r} of {data} has {len(idx)} chunk sample of {K} frames: the swapped anchor "
                          "needs at least 2")
    partner = swap_partners(len(idx), seed)  # over the whole probe set, not within a batch
    lo, hi = t_range
    enc = lambda x: tok.encode(x.flatten(0, 1)).unflatten(0, x.shape[:2])  # noqa: E731
    names = ["as trained", "swapped anchor", "no anchor"] + [f"masks {s}" for s in mask_sources]
    err: dict[str, list] = {n: [] for n in names}
    gated = {s: [0, 0] for s in mask_sources}
    with torch.no_grad():
        for start in range(0, len(idx), batch):
            ids = idx[start:start + batch]
            swap_ids = [idx[partner[j]] for j in range(start, start + len(ids))]
            b = collate_dicts([chunks[i] for i in ids])
            mb = {s: collate_dicts([m[i] for i in ids]) for s, m in masked.items()}
            B = len(ids)
            ctx, x0, fut = enc(b["context"]), enc(b["targets"]), tok.encode(b["future"])
            t = torch.randint(lo, hi, (B,), generator=g)
            x_t = diffusion.q_sample(x0, t, torch.randn(x0.shape, generator=g))

            def run(net, future, masks=None):
                kw = dict(actions_inv=b["actions_inv"], rel_t_future=b["rel_t_future"])
                if masks is not None:
                    kw.update(mask_past=masks["mask_past"], mask_future=masks["mask_future"])
                out = net(x_t, t, b["actions"], b["rel_t"], ctx, future=future, **kw)
                return ((diffusion.predict_x0(out.float(), x_t, t) - x0) ** 2).flatten(1).mean(1)  # (B,)

            own = mb.get(trained_source) if trained_source else None
            err["as trained"].append(run(model, fut, own))
            swapped = tok.encode(collate_dicts([{"future": chunks[i]["future"]} for i in swap_ids])["future"])
            err["swapped anchor"].append(run(model, swapped, own))
            err["no anchor"].append(run(model, None))
            for s in mask_sources:
                err[f"masks {s}"].append(run(with_masks, fut, mb[s]))
                gated[s][0] += int(mb[s]["mask_gated"].sum())
                gated[s][1] += int(mb[s]["mask_gated"].numel())
            if progress:
                progress(min(start + batch, len(idx)), len(idx))
    per = {n: torch.cat(v).numpy() for n, v in err.items()}
    ref = per["as trained"]
    rows = {}
    for n, v in per.items():
        row = {"mse": float(v.mean())}
        if n != "as trained":
            rel, lo_ci, hi_ci = relative_reduction_ci(v, ref)  # 1 - mean(ref) / mean(v)
            # as a change of the error relative to the model as trained: mean(v) / mean(ref) - 1
            row.update(change=float(v.mean() / ref.mean() - 1.0),
                       ci_low=float(1.0 / (1.0 - lo_ci) - 1.0) if lo_ci < 1 else float("inf"),
                       ci_high=float(1.0 / (1.0 - hi_ci) - 1.0) if hi_ci < 1 else float("inf"))
        rows[n] = row
    for s in mask_sources:
        rows[f"masks {s}"]["gated_share"] = gated[s][0] / max(gated[s][1], 1)
    return {"checkpoint": str(checkpoint), "data": str(data), "split": split, "n": len(idx), "chunk_size": K,
            "t_range": [lo, hi], "rows": rows, "notes": notes,
            "per_chunk": {n: v.tolist() for n, v in per.items()}}


def format_probe(res: dict) -> str:
    lines = [f"x0-MSE of {res['n']} {res['split']} chunks of {res['chunk_size']} frames at t in "
             f"[{res['t_range'][0]}, {res['t_range'][1]}), change vs the model as trained (95% CI):"]
    for n, r in res["rows"].items():
        line = f"  {n:22s} {r['mse']:.5f}"
        if "change" in r:
            line += f"  {r['change']:+.1%} [{r['ci_low']:+.1%}, {r['ci_high']:+.1%}]"
        if "gated_share" in r:
            line += f"  ({r['gated_share']:.0%} of triplets gated: full attention there)"
        lines.append(line)
    return "\n".join(lines + [f"  note: {n}" for n in res["notes"]])
