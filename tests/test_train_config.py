"""Config loading, overrides and validation: clear ConfigErrors before any work starts."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
from test_train_common import REPO, cli, tiny_dataset, tiny_overrides

from drnwm.errors import ConfigError
from drnwm.train.config import Config, apply_overrides, config_from_dict, load_config, validate_paths

CONFIGS = sorted((REPO / "configs").rglob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_configs_parse(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config) and cfg.recipe.name in ("cdit", "acdit")


CHECKPOINTS = REPO / "src" / "drnwm" / "assets" / "checkpoints"
# Keys a run's recorded config may differ in without another model: where it wrote, and the split
# its held-out probe read (the shipped runs probed the test split; runs now probe val).
NOT_TRAINING_SETTINGS = {("train", "out_dir"), ("data", "diag_split")}
OLD_KEY_NAMES = {("masks", "threshold"): "tau_temp"}  # older checkpoints record the old name


def recorded_training_config(model: str) -> dict:
    """The resolved training config a shipped checkpoint records, under today's key names."""
    recorded = json.loads((CHECKPOINTS / model / "config.json").read_text())["training"]["config"]
    return {section: {OLD_KEY_NAMES.get((section, k), k): v for k, v in keys.items()}
            for section, keys in recorded.items()}


def differences_from_record(cfg: Config, model: str) -> dict:
    """{key: (config, recorded)} for every training setting the checkpoint records that `cfg` does not
    reproduce (a recorded key the config no longer has counts as different)."""
    resolved = cfg.to_dict()
    return {f"{s}.{k}": (resolved.get(s, {}).get(k, "<no such key>"), v)
            for s, keys in recorded_training_config(model).items() for k, v in keys.items()
            if (s, k) not in NOT_TRAINING_SETTINGS and resolved.get(s, {}).get(k, "<no such key>") != v}


@pytest.mark.parametrize("model", ["synthetic-base-cdit", "synthetic-ae-cdit-uniform-cont2",
                                   "synthetic-ae-acdit-uniform-long"])
def test_recommended_model_configs_are_what_their_checkpoints_were_trained_with(model):
    """configs/<model>.yaml, resolved, is the training config the shipped checkpoint of that name records."""
    cfg = load_config(REPO / "configs" / f"{model}.yaml")
    assert differences_from_record(cfg, model) == {}
    assert cfg.train.out_dir == recorded_training_config(model)["train"]["out_dir"]


RECIPES_DOC = REPO / "docs" / "experiments" / "recipes.md"
RECIPE = re.compile(r"^### `([^`]+)`\n.*?^```\n(drnwm train --config \S+[^\n]*)\n```", re.M | re.S)


def test_recipes_page_commands_load_and_reproduce_the_shipped_checkpoints():
    """Every recipe of docs/experiments/recipes.md is a kept config plus overrides that load (known
    keys, valid values); a recipe named after a shipped checkpoint reproduces its recorded config."""
    recipes = RECIPE.findall(RECIPES_DOC.read_text())
    assert len(recipes) >= 10, "the recipe headings or commands changed shape: update RECIPE"
    shipped = 0
    for name, command in recipes:
        _, _, _, path, *overrides = command.split()
        assert (REPO / path).is_file(), f"{name}: {path} does not exist"
        assert not (REPO / "configs" / f"{name}.yaml").exists(), f"{name} is a config file and a recipe"
        cfg = load_config(REPO / path, overrides)
        if (CHECKPOINTS / name / "config.json").is_file():
            shipped += 1
            assert differences_from_record(cfg, name) == {}, name
    assert shipped >= 8


def test_paper_configs_carry_the_paper_settings():
    for name in ("recon", "scand", "huron", "tartan_drive"):
        cfg = load_config(REPO / "configs" / "paper" / f"{name}.yaml")
        assert cfg.model.arch == "CDiT-XL/2" and cfg.tokenizer.name == "sd-vae"
        assert cfg.optim.lr == pytest.approx(8e-6) and cfg.train.batch_size == 4 and cfg.recipe.chunk_size == 3
        assert (cfg.masks.n_min, cfg.masks.n_sat, cfg.masks.tau_rel, cfg.masks.alpha, cfg.masks.tau_temp) == \
            (16, 64, pytest.approx(0.1), pytest.approx(0.6), pytest.approx(0.5))


def test_overrides_are_typed_and_dotted():
    cfg = load_config(REPO / "configs" / "synthetic-tiny-cdit.yaml",
                      ["train.steps=7", "optim.lr=1e-3", "model.use_mask=false", "data.latent_cache=null"])
    assert cfg.train.steps == 7 and cfg.optim.lr == 1e-3 and cfg.model.use_mask is False
    assert cfg.data.latent_cache is None
    assert apply_overrides({}, ["a.b=[1, 2]"]) == {"a": {"b": [1, 2]}}


@pytest.mark.parametrize("bad, words", [
    ({"train": {"stepz": 3}}, ["unknown key", "stepz", "steps"]),
    ({"bogus": {}}, ["unknown key", "bogus"]),
    ({"train": {"steps": "many"}}, ["train.steps", "integer"]),
    ({"train": {"steps": 1.5}}, ["train.steps", "integer"]),
    ({"model": {"use_mask": "yes"}}, ["model.use_mask", "true/false"]),
    ({"optim": {"lr": -1.0}}, ["optim.lr", "> 0"]),
    ({"optim": {"ema_decay": 1.0}}, ["optim.ema_decay"]),
    ({"optim": {"decay_steps": 50}, "train": {"steps": 10}}, ["optim.decay_steps", "train.steps"]),
    ({"optim": {"min_lr_ratio": 1.5}}, ["optim.min_lr_ratio"]),
    ({"train": {"batch_size": 6, "grad_accum": 4}}, ["divisible"]),
    ({"recipe": {"name": "gan"}}, ["recipe.name"]),
    ({"masks": {"source": "magic"}}, ["masks.source"]),
    ({"masks": {"tau_temp": 0.0}}, ["masks.tau_temp", "(0, 1)"]),
    ({"masks": {"n_min": 64, "n_sat": 16}}, ["masks.n_min", "n_min < n_sat"]),
    ({"recipe": {"chunk_fraction": 2.0}}, ["chunk_fraction"]),
    ({"model": {"concat_future": True}}, ["model.concat_future", "acdit"]),
    ({"model": {"future_bias_key": False}}, ["model.future_bias_key", "acdit"]),
    ({"model": {"gate_fut_init": 0.1}}, ["model.gate_fut_init", "acdit"]),
])
def test_bad_values_are_rejected(bad, words):
    with pytest.raises(ConfigError) as e:
        config_from_dict(bad)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("item", ["train.steps", "steps=3", "train.steps.x=3", "=3"])
def test_bad_override_syntax(item):
    with pytest.raises(ConfigError):
        load_config(None, [item])


def test_missing_files_are_named(tmp_path):
    data = tiny_dataset(tmp_path / "ds", n_traj=1, length=12)
    base = tiny_overrides(data, tmp_path / "run")
    validate_paths(load_config(None, base))  # all present
    cases = [
        (["data.root=" + str(tmp_path / "nope")], "data.root"),
        (["data.latent_cache=" + str(tmp_path / "no-latents")], "data.latent_cache"),
        (["recipe.name=acdit", "recipe.init=" + str(tmp_path / "no.pth.tar")], "recipe.init"),
        (["recipe.name=acdit"], "recipe.init is not set"),
        (["recipe.name=acdit", f"recipe.init={data}", "masks.source=cache",
          "masks.cache=" + str(tmp_path / "no-masks")], "masks.cache"),
        (["tokenizer.name=sd-vae", "tokenizer.path=" + str(tmp_path / "no-vae")], "tokenizer.path"),
    ]
    for extra, word in cases:
        with pytest.raises(ConfigError, match=word.replace(".", r"\.")):
            validate_paths(load_config(None, base + extra))


def test_cli_reports_errors_before_work(tmp_path):
    data = tiny_dataset(tmp_path / "ds", n_traj=1, length=12)
    run = tmp_path / "run"
    r = cli("train", "--config", str(REPO / "configs" / "synthetic-tiny-acdit.yaml"),
            *tiny_overrides(data, run, **{"recipe.init": tmp_path / "missing.pt"}))
    assert r.returncode == 2 and "recipe.init" in r.stderr and "Traceback" not in r.stderr
    assert not run.exists()  # nothing was started
    r = cli("train", "--config", str(REPO / "configs" / "synthetic-tiny-cdit.yaml"), "train.lr=1")
    assert r.returncode == 2 and "unknown key" in r.stderr
    r = cli("train", "--config", str(REPO / "configs" / "synthetic-tiny-cdit.yaml"), "--resume",
            *tiny_overrides(data, run))
    assert r.returncode == 2 and "no checkpoint" in r.stderr


def test_unknown_key_error_names_the_closest_valid_key(tmp_path):
    """A key that is no field, in the file or in an override, is a ConfigError naming the closest
    field by spelling (an older config's masks.threshold: masks.tau_temp, its new name) and listing every
    valid one."""
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['stepz'\] \(closest valid key: 'stepz' -> 'steps'\)"):
        load_config(None, ["train.stepz=3"])
    path = tmp_path / "typo.yaml"
    path.write_text((REPO / "configs" / "synthetic-tiny-acdit.yaml").read_text().replace("  tau_temp:", "  threshold:"))
    with pytest.raises(ConfigError, match=r"masks: unknown key\(s\) \['threshold'\] \(closest valid key: "
                                          r"'threshold' -> 'tau_temp'\).*valid keys: .*'tau_temp'"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['bogus'\]; valid keys"):  # nothing close: no hint
        config_from_dict({"bogus": {}})


def test_model_and_mask_sections_are_the_models_and_masks_own_fields():
    """One owner per field: every CDiTConfig / ACDiTConfig / MaskConfig field the run does not fix
    itself is a key of the `model` / `masks` section and reaches the object built from it (set to a
    non-default value here, it comes out unchanged); a value MaskConfig refuses is a ConfigError
    naming the section before any work starts."""
    import dataclasses

    from drnwm.masks.epipolar import MaskConfig
    from drnwm.models.acdit import ACDiTConfig
    from drnwm.models.cdit import CDiTConfig
    from drnwm.tokenizers.pixel import PixelTokenizer
    from drnwm.train.config import CDIT_RUN_FIELDS, MASK_RUN_FIELDS
    from drnwm.train.build import cdit_config_for, mask_config_for

    cdit_keys = {f.name for f in dataclasses.fields(CDiTConfig)} - set(CDIT_RUN_FIELDS)
    acdit_keys = {f.name for f in dataclasses.fields(ACDiTConfig)} - {"cdit", "chunk_size"}
    mask_keys = {f.name for f in dataclasses.fields(MaskConfig)} - set(MASK_RUN_FIELDS)
    cfg = Config()
    assert cdit_keys | acdit_keys <= set(vars(cfg.model)) and mask_keys <= set(vars(cfg.masks))
    over = ["model.arch=CDiT-micro", "model.mlp_ratio=2.0", "model.action_scale=7.0", "model.rel_t_scale=3.0",
            "model.concat_context=true", "diffusion.prediction=x0", "masks.min_angle_deg=9.0",
            "masks.ransac_threshold=2.5", "masks.max_homography_ratio=null", "masks.tau_temp=0.3"]
    cfg = load_config(None, over)
    mc = cdit_config_for(cfg, PixelTokenizer(space_to_depth=2), SimpleNamespace(image_size=16, camera=None))
    assert (mc.mlp_ratio, mc.action_scale, mc.rel_t_scale, mc.concat_context, mc.learn_sigma) == (2.0, 7.0, 3.0, True, False)
    mk = mask_config_for(cfg, 16, 4)
    assert (mk.min_angle_deg, mk.ransac_threshold, mk.max_homography_ratio, mk.tau_temp) == (9.0, 2.5, None, 0.3)
    assert (mk.image_size, mk.grid) == ((16, 16), (4, 4))
    with pytest.raises(ConfigError, match=r"masks\.max_homography_ratio must be in \(0, 1\]"):
        load_config(None, ["masks.max_homography_ratio=1.5"])


def test_a_config_inherits_its_base_section_by_section(tmp_path):
    """`base:` reads another config first; the child's keys replace the base's in each section, the
    base's other keys stay; bases chain; a cycle, a missing base and a non-path base are errors."""
    (tmp_path / "a.yaml").write_text("train:\n  steps: 7\n  seed: 3\noptim:\n  lr: 0.01\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text("base: ../a.yaml\ntrain:\n  steps: 9\n")
    (tmp_path / "sub" / "c.yaml").write_text("base: b.yaml\noptim:\n  lr: 0.02\n")
    cfg = load_config(tmp_path / "sub" / "c.yaml", ["train.seed=5"])
    assert (cfg.train.steps, cfg.train.seed, cfg.optim.lr) == (9, 5, 0.02)
    assert load_config(tmp_path / "sub" / "b.yaml").train.seed == 3
    (tmp_path / "x.yaml").write_text("base: y.yaml\n")
    (tmp_path / "y.yaml").write_text("base: x.yaml\n")
    (tmp_path / "m.yaml").write_text("base: nowhere.yaml\n")
    (tmp_path / "n.yaml").write_text("base: [a.yaml]\n")
    for name, words in [("x.yaml", ["cycle"]), ("m.yaml", ["nowhere.yaml", "does not exist", "m.yaml"]),
                        ("n.yaml", ["base must be a path"])]:
        with pytest.raises(ConfigError) as e:
            load_config(tmp_path / name)
        for w in words:
            assert w in str(e.value)


def test_the_configs_that_inherit_resolve_to_complete_runs():
    """Every shipped config with a `base:` loads, differs from its base only where it says, and its
    base is a complete config itself (one level of base at most)."""
    import yaml
    root = Path(__file__).resolve().parents[1] / "configs"
    children = [p for p in sorted(root.rglob("*.yaml")) if "base" in (yaml.safe_load(p.read_text()) or {})]
    assert children, "no config uses base: (configs/paper/scand.yaml and the others on recon.yaml do)"
    for p in children:
        own = yaml.safe_load(p.read_text())
        assert "base" not in (yaml.safe_load((p.parent / own["base"]).read_text()) or {}), p.name
        child, parent = load_config(p), load_config(p.parent / own["base"])
        for section in (f.name for f in dataclasses.fields(Config)):
            a, b = dataclasses.asdict(getattr(child, section)), dataclasses.asdict(getattr(parent, section))
            changed = {k for k in a if a[k] != b[k]}
            assert changed <= set((own.get(section) or {})), (p.name, section, changed)
