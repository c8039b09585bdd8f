"""Does a CDiT use its context and its actions? The held-out conditioning probe of
`drnwm.train.diagnostics.ConditioningProbe` on a training checkpoint (its EMA and its raw weights)
or an exported folder, optionally paired with a second one.

On the same held-out samples, t and noise, per set of weights: the x0-MSE (latent space) at t in
`t_range` with the true context ("true"), another sample's context ("ctx_swap"), another sample's
action ("act_swap"), and copying the last context frame ("copy_last", no model); gaps = swapped /
true (a model that ignores its context has ctx_gap 1.00). With `compare`, also each pair's paired
difference of the true-context x0-MSE (this checkpoint's weights minus the other's) over the
samples, with its 95% bootstrap CI and win count; the samples and noise are this checkpoint's.

The samples are the run's recipe's (its goal offsets, up to recipe.goal_range frames ahead or
behind), so long offsets dominate; `offsets=(LO, HI)` draws one forward goal per sample, uniform in
[LO, HI] frames ahead, instead (e.g. (1, 16): the short-horizon geometry of the rollouts).
At seed 0, on the run's data.diag_split with train.diag_samples samples, the samples, t and noise
are those of the training run's own held-out probe.
"""

from __future__ import annotations

from pathlib import Path

from drnwm.data.samples import AnchorSamples
from drnwm.errors import CheckpointError, ConfigError
from drnwm.metrics.stats import paired_difference
from drnwm.models import CDiT, CDiTConfig, from_pretrained
from drnwm.rollout.model import checkpoint_tokenizer
from drnwm.train import checkpoint as ckpt_io
from drnwm.train.build import build_diffusion, build_tokenizer_from, oneshot_samples, open_dataset
from drnwm.train.config import Config, config_from_dict
from drnwm.train.diagnostics import HELD_OUT_SEED, ConditioningProbe
from drnwm.train.losses import CDiTStep

DEFAULT_T_RANGE = (500, 1000)  # the high-noise steps, which decide the layout
# Settings two runs must share for their x0-MSE to pair (a loss weighting changes training only,
# not what an x0 estimate at a given t means; a tokenizer's path may differ between a run and its export).
PAIRED_DIFFUSION_KEYS = ("num_timesteps", "prediction")
# The sections of a run's stored config the probe reads (dataset, samples, model inputs, tokenizer,
# noise schedule, latent sampling seed); the others (masks, optim) take no part and are not loaded.
PROBED_SECTIONS = ("data", "model", "tokenizer", "diffusion", "recipe", "train")


def parse_int_pair(text: str, sep: str, option: str) -> tuple[int, int]:
    """"LO<sep>HI" -> (LO, HI); a ConfigError naming `option` when it is not two integers."""
    try:
        pair = tuple(int(v) for v in str(text).split(sep))
    except ValueError:
        pair = ()
    if len(pair) != 2:
        raise ConfigError(f"{option} must be LO{sep}HI (two integers), got {text!r}")
    return pair


def check_conditioning_request(samples, t_range=DEFAULT_T_RANGE, offsets=None) -> None:
    """ConfigError unless samples >= 2 (a swap needs another sample), 0 <= t_range[0] < t_range[1]
    and offsets is None or 1 <= LO <= HI. Checked before anything is loaded."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise ConfigError(f"--samples must be an integer >= 2 (the swaps are another sample's), got {samples!r}")
    lo, hi = t_range
    if not 0 <= lo < hi:
        raise ConfigError(f"--t-range must be LO,HI with 0 <= LO < HI, got {lo},{hi}")
    if offsets is not None and not 1 <= offsets[0] <= offsets[1]:
        raise ConfigError(f"--offsets must be LO-HI with 1 <= LO <= HI, got {offsets[0]}-{offsets[1]}")


def probed_config(stored: dict) -> Config:
    """The Config of a run's stored config dict, from its PROBED_SECTIONS (the rest at defaults)."""
    return config_from_dict({k: v for k, v in (stored or {}).items() if k in PROBED_SECTIONS})


def load_probed_weights(path: str | Path) -> tuple[dict[str, CDiT], Config, object, int | None]:
    """({weights name: CDiT in eval mode, fp32}, the run's probed_config, its tokenizer, step).

    A training checkpoint gives its "ema" and "model" weights and the run's tokenizer; an exported
    folder gives "export" and the tokenizer it carries. Either must hold a CDiT and its run's config."""
    path = Path(path)
    if path.is_dir():
        model, folder_cfg = from_pretrained(path)
        training = folder_cfg.get("training") or {}
        if not training.get("config"):
            raise CheckpointError(f"{path}: no training config in config.json (an export of a drnwm run has one); "
                                  "pass the run's checkpoint.pt")
        models, cfg = {"export": model}, probed_config(training["config"])
        tokenizer, step = checkpoint_tokenizer(path, folder_cfg), training.get("step")
    else:
        ck = ckpt_io.load_checkpoint(path)
        spec = (ck.get("dataset_meta") or {}).get("model") or {}
        if spec.get("class") != "CDiT":
            raise CheckpointError(f"{path}: the conditioning probe needs a CDiT, got a {spec.get('class')} checkpoint")
        models = {}
        for which in ("ema", "model"):
            models[which] = CDiT(CDiTConfig.from_dict(spec["config"]))
            models[which].load_state_dict(ckpt_io.strip_prefix(ck[which]))
        cfg = probed_config(ck["config"])
        tokenizer, step = build_tokenizer_from(cfg), int(ck["step"])
    for name, m in models.items():
        if not isinstance(m, CDiT):
            raise CheckpointError(f"{path}: the conditioning probe needs a CDiT, got a {type(m).__name__}")
        models[name] = m.float().eval().requires_grad_(False)
    return models, cfg, tokenizer, step


def _check_pairable(cfg: Config, other: Config, path, other_path) -> None:
    for part, mine, theirs in (
            ("tokenizer", cfg.tokenizer.name, other.tokenizer.name),
            ("diffusion", [getattr(cfg.diffusion, k) for k in PAIRED_DIFFUSION_KEYS],
             [getattr(other.diffusion, k) for k in PAIRED_DIFFUSION_KEYS])):
        if mine != theirs:
            raise ConfigError(f"{other_path}: its {part} settings differ from {path}'s ({theirs} vs {mine}); "
                              "x0-MSE in different latent spaces or noise schedules does not pair")


def run_conditioning_probe(checkpoint: str | Path, data: str | Path | None = None, split: str = "val",
                           samples: int = 128, seed: int = 0, *, compare: str | Path | None = None,
                           t_range: tuple[int, int] = DEFAULT_T_RANGE, offsets: tuple[int, int] | None = None,
                           device: str = "cpu") -> dict:
    """The held-out conditioning probe (module doc) of `checkpoint`, optionally paired with `compare`.

    checkpoint, compare: a training checkpoint.pt or an exported folder of a CDiT run.
    data: the dataset folder (default: the run's data.root); read with the run's data settings.
    split: the held-out split; samples: how many (evenly spaced over the split's samples, at most
    all of them); seed: of the goal draw, t, noise and the bootstrap; t_range: timesteps [LO, HI);
    offsets: (LO, HI) frames ahead for one forward goal per sample (default: the recipe's goals).

    Returns {"checkpoint", "compare", "data", "split", "n", "t_range", "offsets", "steps": {path:
    step}, "weights": {name: {"x0_mse_true", "x0_mse_ctx_swap", "x0_mse_act_swap", "x0_mse_copy_last",
    "ctx_gap", "act_gap"}}, "per_sample": {name: [n true-context x0-MSEs]}, "paired": {"A - other B":
    paired_difference(A, other B)}}; the compared run's weights are named "other <name>".
    """
    t_range = (int(t_range[0]), int(t_range[1]))
    offsets = None if offsets is None else (int(offsets[0]), int(offsets[1]))
    check_conditioning_request(samples, t_range, offsets)
    models, cfg, tokenizer, step = load_probed_weights(checkpoint)
    steps = {str(checkpoint): step}
    others = {}
    if compare is not None:
        others, other_cfg, _, other_step = load_probed_weights(compare)
        _check_pairable(cfg, other_cfg, checkpoint, compare)
        steps[str(compare)] = other_step
    if data is not None:
        cfg.data.root = str(data)
    dataset = open_dataset(cfg)
    diffusion = build_diffusion(cfg)
    if t_range[1] > diffusion.num_timesteps:
        raise ConfigError(f"--t-range {t_range[0]},{t_range[1]}: the schedule has {diffusion.num_timesteps} timesteps")
    if hasattr(tokenizer, "to"):
        tokenizer = tokenizer.to(device)
    # reads images (no latent cache): the latents are the tokenizer's, as in the run's own probe
    step_fn = CDiTStep(None, diffusion, tokenizer, cfg.train.seed, cfg.tokenizer.sample, False)
    if offsets is None:
        held_out = oneshot_samples(cfg, dataset, split, None, seed=HELD_OUT_SEED + seed)
    else:  # one jump from the context to a goal `offsets` frames ahead: the same model inputs
        held_out = AnchorSamples(dataset, split=split, context_size=cfg.data.context_size, seed=HELD_OUT_SEED + seed,
                                 jumps=range(offsets[0], offsets[1] + 1), rel_t_scale=cfg.model.rel_t_scale)
    if len(held_out) < 2:
        raise ConfigError(f"split {split!r} of {cfg.data.root} has {len(held_out)} probe sample(s): "
                          "the swaps need at least 2")
    probe = ConditioningProbe(held_out, samples, diffusion, lambda b: step_fn.flatten(b)[1:3], device=device,
                              t_range=t_range, seed=seed)
    weights, per_sample = {}, {}
    for tag, group in (("", models), ("other ", others)):
        for name, model in group.items():
            values = probe.per_sample(model.to(device))  # one pass: the summary and the pairing share it
            weights[tag + name] = probe.summary(values)
            per_sample[tag + name] = values["true"].cpu().tolist()
    paired = {f"{name} - other {other}": paired_difference(per_sample[name], per_sample["other " + other],
                                                           lower_is_better=True, seed=seed)
              for name in models for other in others}
    return {"checkpoint": str(checkpoint), "compare": None if compare is None else str(compare),
            "data": str(cfg.data.root), "split": split, "n": probe.n, "t_range": list(t_range),
            "offsets": None if offsets is None else list(offsets), "steps": steps,
            "weights": weights, "per_sample": per_sample, "paired": paired}


def format_conditioning_probe(res: dict) -> str:
    """The probe's figures as text: one line per set of weights, one per paired difference."""
    lo, hi = res["t_range"]
    where = "the recipe's goal offsets" if res["offsets"] is None else \
        f"goals {res['offsets'][0]}-{res['offsets'][1]} frames ahead"
    lines = [f"{path}: step {step}" for path, step in res["steps"].items() if step is not None]
    lines.append(f"x0-MSE of {res['n']} {res['split']} samples at t in [{lo}, {hi}), {where}")
    for name, row in res["weights"].items():
        lines.append(f"{name} " + ", ".join(f"{k} {v:.4f}" for k, v in row.items()))
    for pair, d in res["paired"].items():
        name = pair.split(" - ")[0]
        lines.append(f"{pair}: x0-MSE {d['a_mean']:.4f} - {d['b_mean']:.4f} = {d['diff']:+.4f} "
                     f"[{d['ci_low']:+.4f}, {d['ci_high']:+.4f}] ({100 * (d['ratio'] - 1):+.1f}%), "
                     f"{name} better on {d['wins']}/{d['n_cases']} samples")
    return "\n".join(lines)
