"""Merge evaluation runs that differ only in their sampling seeds (`drnwm eval merge`).

A 3-seed decision run on this CPU takes hours; run seed 0 once, seeds 1,2 later (or on another
machine), and merge: the merged results.json is what one run with all the seeds would have
written (per-case values side by side, means / spreads over all seeds, the paired statistics
against copy-last recomputed). Refused, with the reason, unless the runs share everything that
makes their numbers comparable: the config apart from seeds / out / name / the data's path, the
protocols, the horizons, the cases in the same order, the weights (their content fingerprint)
and the data (the content fingerprint of the frames and poses each protocol scored,
`data_sha256`: a dataset regenerated in place between two seed runs keeps its path, not its
fingerprint); and their seeds must be disjoint. A results.json without a data fingerprint
(written before it was recorded) is refused: re-run that seed. The reference rows (copy-last,
oracle) do not depend on the seed: they are taken from the lowest-seed run that has them, so the
later seeds may run with `--no-baselines` (saves their rendering and scoring); those a later run
has are checked to equal the kept ones.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from drnwm.errors import ConfigError, DataError
from drnwm.eval.results import SCHEMA, aggregate, check_structure
from drnwm.eval.scoring import paired_vs
from drnwm.metrics.stats import N_RESAMPLES
from drnwm.masks.chunk import GateStats
from drnwm.utils.io import atomic_write_bytes

# config keys that may differ between runs that are merged ("baselines": the reference rows are
# seed-independent, one run with them is enough)
FREE_KEYS = ("seeds", "out", "name", "baselines")
# the dataset is compared by the content fingerprint every section records (`data_sha256`), not by
# its path: two copies of one dataset merge, one regenerated in place does not
DATA_KEYS = ("data",)
# reference rows of two runs that scored the same data through the same tokenizer agree to float
# noise (another device or thread count); a real difference is far larger
REF_RTOL, REF_ATOL = 1e-4, 1e-6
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
    free = FREE_KEYS + CHECKPOINT_KEYS + DATA_KEYS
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
        if len(seeds) != len(r["config"]["seeds"]):
            raise ConfigError(f"{where}: repeats a seed ({r['config']['seeds']}): a repeated seed draws the same "
                              "samples, so its spread over seeds is fake; re-run it with distinct seeds")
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
            fp, fp0 = sec.get("data_sha256"), first["protocols"][p].get("data_sha256")
            if not fp or not fp0:
                who = where if not fp else first.get("_path", first.get("name"))
                raise ConfigError(f"{who}: {p} records no fingerprint of the data it scored (written before "
                                  "drnwm recorded it), so it cannot be checked against the other runs' data; "
                                  "re-run that seed with this version to merge it")
            if fp != fp0:
                raise ConfigError(f"{where}: {p} was scored on other data than {first.get('_path')} (data "
                                  f"fingerprint {fp} vs {fp0}: the frames or poses of its cases differ, e.g. the "
                                  f"dataset was regenerated between the runs); re-run every seed on one copy of it")
            ref = first["protocols"][p]
            if any(_layout(sec[k]) != _layout(ref[k]) for k in ("per_case", "perceptual", "geometric")):
                raise ConfigError(f"{where}: {p} has other horizons or metrics than {first.get('_path')}")


def _numbers_differ(a, b, where: str) -> str | None:
    """Where two reference rows' numbers (or layouts) first differ, beyond float noise; None if nowhere.
    Text (notes, unavailable reasons) is not compared."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return f"{where}: keys {sorted(set(a) ^ set(b))} in one run only"
        return next((d for k in a if k != "note" and (d := _numbers_differ(a[k], b[k], f"{where}[{k!r}]"))), None)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} vs {len(b)} values"
        return next((d for i, (x, y) in enumerate(zip(a, b)) if (d := _numbers_differ(x, y, f"{where}[{i}]"))), None)
    num = (lambda v: v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)))
    if num(a) and num(b):
        x = math.nan if a is None else float(a)
        y = math.nan if b is None else float(b)
        if (math.isnan(x) and math.isnan(y)) or math.isclose(x, y, rel_tol=REF_RTOL, abs_tol=REF_ATOL):
            return None
        return f"{where}: {a} vs {b}"
    if num(a) != num(b) or type(a) is not type(b):
        return f"{where}: {a!r} vs {b!r}"
    return None


def _check_references(runs: list[dict], protocol: str) -> dict | None:
    """The reference rows of the lowest-seed run that has them (runs sorted by seed), after checking
    that every later run's rows, which the merge drops, are the same rows; DataError otherwise."""
    with_refs = [r for r in runs if r["protocols"][protocol].get("references")]
    if not with_refs:
        return None
    kept_run = with_refs[0]
    kept = kept_run["protocols"][protocol]["references"]
    for r in with_refs[1:]:
        refs = r["protocols"][protocol]["references"]
        diff = _numbers_differ(kept, refs, f"{protocol} references")
        if diff:
            raise DataError(f"{r.get('_path', r.get('name'))}: its reference rows differ from those of "
                            f"{kept_run.get('_path', kept_run.get('name'))} ({diff}); they depend on the data "
                            "and the tokenizer only, so the runs did not score the same thing")
    return kept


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
        refs = _check_references(runs, p)
        if refs:
            sec["references"] = refs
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


MERGE_OUTPUTS = ("results.json", "strips.npz", "report")  # what `eval merge` writes into --out


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def _inside(path: Path, folder: Path) -> bool:
    """Whether `path` is `folder` or lies under it (symlinks resolved)."""
    p, f = path.resolve(), folder.resolve()
    return p == f or f in p.parents or _same(path, folder)


def _is_dataset(folder: Path, by_trajectories: bool = True) -> bool:
    """A dataset folder (GNM layout): camera.json, splits/, or (by_trajectories) a trajectory
    sub-folder (traj_data.pkl)."""
    from drnwm.data.layout import CAMERA_FILE, POSE_FILE, SPLITS_DIR

    try:
        if (folder / CAMERA_FILE).exists() or (folder / SPLITS_DIR).is_dir():
            return True
        if not by_trajectories:
            return False
        with os.scandir(folder) as it:
            return any(e.is_dir() and os.path.lexists(os.path.join(e.path, POSE_FILE)) for e in it)
    except OSError:
        return False


def is_merge_output(folder: Path) -> bool:
    """Whether `folder` holds an earlier `eval merge` output: a results.json recording the runs it
    was merged from (`merged_from`), and nothing but what a merge writes."""
    path = folder / "results.json"
    if not path.is_file() or path.is_symlink():
        return False
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return False
    cfg = data.get("config") if isinstance(data, dict) else None
    marked = isinstance(data, dict) and (isinstance(data.get("merged_from"), list)
                                         or (isinstance(cfg, dict) and isinstance(cfg.get("merged_from"), list)))
    if not marked:
        return False
    try:
        return all(n in MERGE_OUTPUTS or n.startswith(".") and n.endswith(".tmp") for n in os.listdir(folder))
    except OSError:
        return False


def check_out(runs: list[dict], out: Path) -> None:
    """Refuse an --out the merge must not write into (ConfigError, one line). It must be a missing
    folder, an empty one, or an earlier `eval merge` output (its results.json records
    `merged_from`), and neither an input run's folder, nor inside one or holding one, nor a dataset
    or inside one: the merge writes results.json, strips.npz and report/ there, replacing what an
    earlier merge wrote."""
    out = Path(out)
    for r in runs:
        src = Path(r["_path"])
        folder = src if src.is_dir() else src.parent
        # a run folder (or its results.json): nothing may be written inside it (its report/, its
        # strips); a results file kept elsewhere under another name: not its folder itself
        run_folder = src.is_dir() or src.name == "results.json" or (folder / "results.json").is_file()
        if _same(out, folder) if not run_folder else _inside(out, folder):
            raise ConfigError(f"--out {out}: is the folder of the input run {src}, or inside it; the merge would "
                              "overwrite or mix with that run's files: give a new folder")
        if _inside(folder, out):
            raise ConfigError(f"--out {out}: holds the input run {src}; give a new folder")
    here = out.resolve()
    # the folder and its parent are datasets if they hold a trajectory; a farther ancestor only by its
    # camera.json or splits/ (a scratch folder holding datasets beside other work is not one)
    for folder in (here, *here.parents):
        if folder.is_dir() and _is_dataset(folder, by_trajectories=folder in (here, here.parent)):
            raise ConfigError(f"--out {out}: {'is' if folder == here else 'is inside'} the dataset {folder}; "
                              "write evaluation outputs outside datasets")
    if os.path.lexists(out) and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if out.is_dir():
        try:
            names = sorted(os.listdir(out))
        except OSError as e:
            raise ConfigError(f"--out {out}: cannot list it ({e.strerror or e})") from None
        if names and not is_merge_output(out):
            what = ("holds another evaluation run's results.json" if "results.json" in names
                    else "holds " + ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else ""))
            raise ConfigError(f"--out {out}: {what}; the merge writes only into a new or empty folder, or an earlier "
                              "`drnwm eval merge` output")


def clear_earlier_merge(out: Path) -> None:
    """Remove what an earlier merge wrote into `out` (after `check_out`), so the new merge leaves no
    stale strips or report files of the old one."""
    import shutil

    out = Path(out)
    if not out.is_dir() or not is_merge_output(out):
        return
    for name in os.listdir(out):
        p = out / name
        if name == "results.json":  # replaced atomically by the new one
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def copy_strips(runs: list[dict], out: Path) -> None:
    """The strips of the run with the lowest seed (strips show seed 0's samples)."""
    best = min(runs, key=lambda r: min(r["config"]["seeds"]))
    src = Path(best["_path"]).parent / "strips.npz"
    if src.is_file():
        atomic_write_bytes(out / "strips.npz", src.read_bytes())
