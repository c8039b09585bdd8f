"""Config loading, overrides and validation: clear ConfigErrors before any work starts."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import pytest
from test_train_common import REPO, cli, tiny_dataset, tiny_overrides

from drnwm.errors import ConfigError
from drnwm.train.config import Config, apply_overrides, config_from_dict, load_config, validate_paths

CONFIGS = sorted((REPO / "configs").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_configs_parse(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config) and cfg.recipe.name in ("cdit", "acdit")


def test_paper_configs_carry_the_paper_settings():
    for name in ("recon", "scand", "huron", "tartan_drive"):
        cfg = load_config(REPO / "configs" / f"{name}.yaml")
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


def test_old_key_masks_threshold_loads_as_tau_temp(tmp_path):
    """One name per paper symbol: masks.tau_temp; the old masks.threshold (older configs/*.yaml, configs
    stored in checkpoints) still loads under it, in the file and in overrides; both with different
    values is an error, not a silent pick."""
    from drnwm.train.config import config_from_dict

    shipped = (REPO / "configs" / "synthetic-tiny-acdit.yaml").read_text()
    assert "  tau_temp:" in shipped and "  threshold:" not in shipped  # the configs use the paper's name
    path = tmp_path / "old.yaml"  # a config written before the rename
    path.write_text(shipped.replace("  tau_temp:", "  threshold:"))
    assert "  threshold:" in path.read_text()
    assert load_config(path, ["masks.threshold=0.3"]).masks.tau_temp == pytest.approx(0.3)
    assert load_config(path, ["masks.tau_temp=0.4"]).masks.tau_temp == pytest.approx(0.4)
    assert not hasattr(load_config(path).masks, "threshold")
    assert config_from_dict({"masks": {"threshold": 0.7}}).masks.tau_temp == pytest.approx(0.7)
    with pytest.raises(ConfigError, match="old name of masks.tau_temp"):
        config_from_dict({"masks": {"threshold": 0.7, "tau_temp": 0.5}})
    with pytest.raises(ConfigError, match="masks.tau_temp must be in"):
        load_config(None, ["masks.threshold=1.5"])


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
    from drnwm.train.recipes import cdit_config_for, mask_config_for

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
    """Every shipped config with a `base:` loads, and differs from its base only where it says."""
    import yaml
    root = Path(__file__).resolve().parents[1] / "configs"
    children = [p for p in sorted(root.glob("*.yaml")) if "base" in (yaml.safe_load(p.read_text()) or {})]
    assert children, "no config uses base: (the session-21 branches do)"
    for p in children:
        own = yaml.safe_load(p.read_text())
        child, parent = load_config(p), load_config(p.parent / own["base"])
        for section in (f.name for f in dataclasses.fields(Config)):
            a, b = dataclasses.asdict(getattr(child, section)), dataclasses.asdict(getattr(parent, section))
            changed = {k for k in a if a[k] != b[k]}
            assert changed <= set((own.get(section) or {})), (p.name, section, changed)
