"""Merge evaluation runs that differ only in their sampling seeds (`drnwm eval merge`).

A 3-seed decision run on this CPU takes hours; run seed 0 once, seeds 1,2 later (or on another
machine), and merge: the merged results.json is what one run with all the seeds would have
written (per-case values side by side, means / spreads over all seeds, the paired statistics
against copy-last recomputed). Refused, with the reason, unless the runs share everything that
makes their numbers comparable: the config apart from seeds / out / name, the protocols, the
horizons, the cases in the same order; and their seeds must be disjoint. The reference rows
(copy-last, oracle) do not depend on the seed: they are taken from the lowest-seed run that has
them, so the later seeds may run with `--no-baselines` (saves their rendering and scoring).
"""

from __future__ import annotations

import json
from pathlib import Path

from drnwm.errors import ConfigError, DataError
from drnwm.eval.results import SCHEMA, aggregate, check_structure
from drnwm.eval.runner import paired_vs
from drnwm.eval.stats import N_RESAMPLES
from drnwm.masks.chunk import GateStats
from drnwm.utils.io import atomic_write_bytes

# config keys that may differ between runs that are merged ("baselines": the reference rows are
# seed-independent, one run with them is enough)
FREE_KEYS = ("seeds", "out", "name", "baselines")
# the checkpoint is compared by the fingerprint of its weights, config and tokenizer (its docs left
# out) when both runs recorded one; else by the fingerprint of every file of it (runs before
# session 12: a README edit changed it); else (older runs) by its path
CHECKPOINT_KEYS = ("checkpoint", "checkpoint_sha256", "checkpoint_weights_sha256")


def _same_checkpoint(a: dict, b: dict, accepted: tuple[str, ...] = ()) -> bool:
    """Whether two runs' configs name the same weights (`accepted`: fingerprints the user vouches
    for as the first run's weights, e.g. an older run's whole-folder hash from before a README edit)."""
    if accepted and (b.get("checkpoint_sha256") in accepted or b.get("checkpoint_weights_sha256") in accepted):
        return True
    for key in ("checkpoint_weights_sha256", "checkpoint_sha256"):
        ha, hb = a.get(key), b.get(key)
        if ha and hb:
            return ha == hb
    return a.get("checkpoint") == b.get("checkpoint")


def _layout(cells: dict) -> dict:
    """{h: {metric: ...}} -> {h: sorted metric names} (a malformed horizon entry -> None)."""
    return {h: sorted(ms) if isinstance(ms, dict) else None for h, ms in cells.items()}


def _check_compatible(runs: list[dict], accepted: tuple[str, ...] = ()) -> None:
    for r in runs:
        check_structure(r, r.get("_path", r.get("name")), strict=True)
    first = runs[0]
    free = FREE_KEYS + CHECKPOINT_KEYS
    base = {k: v for k, v in first["config"].items() if k not in free}
    seen = set()
    for r in runs:
        where = r.get("_path", r.get("name"))
        if not _same_checkpoint(first["config"], r["config"], accepted):
            raise ConfigError(f"{where}: another checkpoint than {first.get('_path')} "
                              f"({r['config'].get('checkpoint')} sha256 {r['config'].get('checkpoint_sha256')} vs "
                              f"{first['config'].get('checkpoint')} sha256 {first['config'].get('checkpoint_sha256')}; "
                              "compared by the weights' fingerprint where both runs recorded one, else by the "
                              "whole folder's, else by path; if you checked that the weights are the same (e.g. "
                              "only the README changed), pass --accept-checkpoint with the run's checkpoint_sha256)")
        cfg = {k: v for k, v in r["config"].items() if k not in free}
        diff = sorted(k for k in set(base) | set(cfg) if base.get(k) != cfg.get(k))
        if diff:
            raise ConfigError(f"{where}: its config differs from {first.get('_path')} in {', '.join(diff)}; "
                              "only runs that differ in their seeds can be merged")
        seeds = set(r["config"]["seeds"])
        if seeds & seen:
            raise ConfigError(f"{where}: seeds {sorted(seeds & seen)} are in two runs; merge disjoint seeds")
        seen |= seeds
        if r["horizons"] != first["horizons"] or sorted(r["protocols"]) != sorted(first["protocols"]):
            raise ConfigError(f"{where}: other horizons or protocols than {first.get('_path')}")
        if "planning" in r["protocols"]:
            raise ConfigError(f"{where}: has a planning section; planning runs keep no per-case values to merge")
        for p, sec in r["protocols"].items():
            if sec["cases"] != first["protocols"][p]["cases"]:
                raise ConfigError(f"{where}: {p} was scored on other cases than {first.get('_path')}")
            ref = first["protocols"][p]
            if any(_layout(sec[k]) != _layout(ref[k]) for k in ("per_case", "perceptual", "geometric")):
                raise ConfigError(f"{where}: {p} has other horizons or metrics than {first.get('_path')}")


def _merge_metric(ms: list[dict], where: str = "") -> dict:
    """One metric's M over runs (module results): per_seed concatenated, mean / std recomputed.
    Unavailable in every run -> the first run's {"unavailable": ...}; scored in only some -> error
    (keeping one run's value would silently drop the others' seeds)."""
    scored = [isinstance(m, dict) and isinstance(m.get("per_seed"), list) and "n" in m for m in ms]
    if not any(scored):
        return ms[0]
    if not all(scored):
        raise DataError(f"{where}: scored in some runs and not in others (or malformed); cannot merge")
    out = dict(ms[0])
    out.update(aggregate([v for m in ms for v in m["per_seed"]], ms[0]["n"]))
    if "subset_std" in ms[0]:
        out["subset_std"] = [v for m in ms for v in (m.get("subset_std") or [])]
    return out


def _merge_cells(groups: list[dict]) -> dict:
    """{h: {metric: M}} of several runs -> merged."""
    return {h: {k: _merge_metric([g[h][k] for g in groups], f"metric {k!r} at {h} s") for k in groups[0][h]}
            for h in groups[0]}


def _merge_gating(runs: list[dict]) -> dict | None:
    gs = [r.get("mask_gating") for r in runs]
    if all(g is None for g in gs):
        return None
    if any(g is None for g in gs):
        raise ConfigError("some runs used epipolar masks and some did not")
    stats = GateStats(triplets=sum(g["triplets"] for g in gs), gated=sum(g["gated"] for g in gs),
                      restricting=sum(g["restricting"] for g in gs))
    for g in gs:  # results.json written before session 22 have no breakdown
        for frame, c in g.get("by_anchor_frame", {}).items():
            stats.count_anchor(int(frame), c["triplets"], c["gated"])
    return stats.to_dict()


def merge_seed_runs(runs: list[dict], n_resamples: int | None = None, accept_checkpoints=()) -> dict:
    """Loaded results (`load_results`) of runs on other seeds -> one results dict (module doc).

    ``accept_checkpoints``: checkpoint fingerprints the user vouches for as the first run's weights;
    recorded in the merged config (``checkpoint_accepted``) and its notes."""
    if len(runs) < 2:
        raise ConfigError("merge needs at least two runs")
    accepted = tuple(str(a) for a in accept_checkpoints)
    _check_compatible(runs, accepted)
    first = runs[0]
    order = sorted(range(len(runs)), key=lambda i: min(runs[i]["config"]["seeds"]))
    runs = [runs[i] for i in order]
    n_resamples = n_resamples or first["config"].get("bootstrap", N_RESAMPLES)
    merged = {"schema": SCHEMA, "name": first["name"], "horizons": first["horizons"], "protocols": {}}
    merged["config"] = dict(first["config"], seeds=[s for r in runs for s in r["config"]["seeds"]],
                            baselines=any(r["config"].get("baselines", True) for r in runs))
    merged["merged_from"] = [r.get("_path") for r in runs]
    if accepted:
        merged["config"]["checkpoint_accepted"] = list(accepted)
    for p in first["protocols"]:
        secs = [r["protocols"][p] for r in runs]
        sec = {k: v for k, v in secs[0].items() if k not in ("paired", "references")}
        with_refs = [s["references"] for s in secs if s.get("references")]
        if with_refs:
            sec["references"] = with_refs[0]
        sec["perceptual"] = _merge_cells([s["perceptual"] for s in secs])
        sec["geometric"] = _merge_cells([s["geometric"] for s in secs])
        sec["per_case"] = {h: {m: [[v for s in secs for v in s["per_case"][h][m][i]]
                                   for i in range(len(secs[0]["per_case"][h][m]))]
                               for m in secs[0]["per_case"][h]} for h in secs[0]["per_case"]}
        sec["model_wall_s"] = float(sum(s.get("model_wall_s", 0.0) for s in secs))
        refs = sec.get("references") or {}
        if "copy_last" in refs:
            sec["paired"] = {"copy_last": paired_vs(sec, refs["copy_last"], n_resamples)}
        merged["protocols"][p] = sec
    gating = _merge_gating(runs)
    notes = [n for r in runs for n in r.get("notes", []) if not n.startswith("masks requested")]
    merged["notes"] = list(dict.fromkeys(notes)) + ([gating["note"]] if gating else [])
    if gating:
        merged["mask_gating"] = gating
    merged["notes"].append(f"merged from {len(runs)} runs with seeds "
                           + " + ".join(",".join(map(str, r["config"]["seeds"])) for r in runs))
    if accepted:
        merged["notes"].append("checkpoint fingerprints accepted by the user as the same weights: " + ", ".join(accepted))
    # each seed run's code (runs made before results.json recorded it: None), in the runs' order;
    # a run that is itself a merge contributes its own list
    merged["code"] = [c for r in runs for c in (r["code"] if isinstance(r.get("code"), list) else [r.get("code")])]
    if len({json.dumps(c, sort_keys=True) for c in merged["code"]}) > 1:
        merged["notes"].append("the seed runs were measured with different code versions (see `code`)")
    for k in ("unavailable", "psnr_cap_db"):
        if k in first:
            merged[k] = first[k]
    merged["wall_s"] = float(sum(r.get("wall_s", 0.0) for r in runs))
    return merged


def copy_strips(runs: list[dict], out: Path) -> None:
    """The strips of the run with the lowest seed (strips show seed 0's samples)."""
    best = min(runs, key=lambda r: min(r["config"]["seeds"]))
    src = Path(best["_path"]).parent / "strips.npz"
    if src.is_file():
        atomic_write_bytes(out / "strips.npz", src.read_bytes())
