"""The base world model's contracts (issue 13): one input contract between training and inference,
the spacing a model was trained with, x0 / v prediction with its sampler, conditioning by
concatenation, the "arcs" motion profile, and the held-out conditioning probe."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from drnwm.data.gnm import GNMDataset
from drnwm.data.samples import ChunkSamples, OneShotSamples
from drnwm.data.testing import make_tiny_dataset
from drnwm.diffusion import GaussianDiffusion, make_sampler
from drnwm.errors import ConfigError
from drnwm.models import CDiT, cdit_config
from drnwm.rollout.cases import load_case
from drnwm.rollout.model import ModelWorldModel
from drnwm.rollout.rollout import make_request
from drnwm.rollout.schedule import RequestSpec


class _Recorder(torch.nn.Module):
    """Stands in for a CDiT / AC-DiT: records the conditioning tensors it is called with."""

    def __init__(self, cfg, acdit: bool = False):
        super().__init__()
        self.cfg, self.calls = cfg, []
        self.w = torch.nn.Parameter(torch.zeros(()))
        if acdit:
            from drnwm.models.acdit import ACDiT, ACDiTConfig

            self.__class__ = type("ACDiTRecorder", (_Recorder, ACDiT), {})  # isinstance(self, ACDiT)
            self.ac_cfg = ACDiTConfig(cdit=cfg, use_mask=False)

    def forward(self, x, t, *args, **kw):
        self.calls.append((args, kw))
        return torch.zeros(*x.shape[:-3], self.cfg.out_channels, *x.shape[-2:])


@pytest.fixture()
def tiny(tmp_path):
    names = make_tiny_dataset(tmp_path / "ds", n_traj=2, length=30, size=(16, 16), seed=1, spacing=0.25)
    return GNMDataset(tmp_path / "ds"), names


def _wm(model, spacing=0.25):
    from drnwm.tokenizers import build_tokenizer

    return ModelWorldModel(model, build_tokenizer({"name": "pixel"}), make_sampler("ddim", 1), spacing=spacing,
                           image_size=(16, 16))


@pytest.mark.parametrize("rel_t_scale", [128.0, 1.0])
def test_training_sample_and_rollout_request_feed_the_same_tensors(tiny, rel_t_scale):
    ds, names = tiny
    traj, t, k = names[0], 10, 3
    samples = OneShotSamples(ds, trajectories=[names[0]], num_goals=1, max_offset=8, end_margin=8,
                             rel_t_scale=rel_t_scale)
    index = samples.samples.index((traj, t))
    item = samples._item(traj, t, [k])
    cfg = cdit_config("CDiT-micro", input_size=16, in_channels=3, rel_t_scale=rel_t_scale)
    rec = _Recorder(cfg)
    wm = _wm(rec)
    case = load_case(ds, traj, t, horizon=k)
    frames = {j: case.context[j + 3] for j in range(-3, 1)}  # case time 0 = t
    req = make_request(case, frames, RequestSpec(targets=(k,), context=(-3, -2, -1, 0)))
    wm.generate([req])
    (y, x_cond, rel_t), _ = rec.calls[0]
    assert index >= 0
    torch.testing.assert_close(y, item["actions"], rtol=0, atol=1e-6)
    torch.testing.assert_close(rel_t, item["rel_t"], rtol=0, atol=0)
    # context order and content: the model sees the same frames, oldest first
    torch.testing.assert_close(x_cond[0], wm._encode(item["context"]), rtol=0, atol=1e-6)


def test_chunk_sample_and_anchor_request_feed_the_same_tensors(tiny):
    ds, names = tiny
    traj, c, K = names[1], 8, 3
    chunks = ChunkSamples(ds, trajectories=[traj], chunk_size=K, rel_t_scale=1.0)
    item = chunks[chunks.samples.index((traj, c))]
    cfg = cdit_config("CDiT-micro", input_size=16, in_channels=3, rel_t_scale=1.0)
    rec = _Recorder(cfg, acdit=True)
    wm = _wm(rec)
    case = load_case(ds, traj, c, horizon=K + 1)
    frames = {j: case.context[j + 3] for j in range(-3, 1)}
    frames[K + 1] = case.gt_frames[K]
    req = make_request(case, frames, RequestSpec(targets=tuple(range(1, K + 1)), context=(-3, -2, -1, 0),
                                                 future=K + 1))
    wm.generate([req])
    (acts, rel_t, ctx), kw = rec.calls[0]
    for got, want in ((acts[0], item["actions"]), (rel_t[0], item["rel_t"]), (kw["actions_inv"][0], item["actions_inv"]),
                      (kw["rel_t_future"][0], item["rel_t_future"])):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    torch.testing.assert_close(kw["future"][0], wm._encode(item["future"][None])[0], rtol=0, atol=1e-6)


def test_spacing_mismatch_is_an_error_unless_overridden(tmp_path):
    from drnwm.models import save_pretrained

    model = CDiT(cdit_config("CDiT-micro", input_size=8, in_channels=3))
    save_pretrained(model, tmp_path / "m", extra_config={"dataset": {"metric_waypoint_spacing": 0.25, "image_size": 8}})
    wm = ModelWorldModel.from_pretrained(tmp_path / "m", spacing=0.25, steps=1)
    assert wm.spacing == 0.25
    with pytest.raises(ConfigError, match="2.08x"):
        ModelWorldModel.from_pretrained(tmp_path / "m", spacing=0.12, steps=1)
    wm = ModelWorldModel.from_pretrained(tmp_path / "m", spacing=0.12, steps=1, spacing_override=0.12)
    assert wm.spacing == 0.12 and any("overridden" in n for n in wm.notes)
    # without a dataset spacing, the trained one is used
    assert ModelWorldModel.from_pretrained(tmp_path / "m", steps=1).spacing == 0.25


@pytest.mark.parametrize("prediction", ["x0", "v"])
@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
def test_sampler_with_a_perfect_x0_or_v_model_recovers_the_target(prediction, kind):
    d = GaussianDiffusion(prediction=prediction)
    x0 = torch.rand(2, 3, 4, 4) * 2 - 1

    def model_fn(x_t, t):
        if prediction == "x0":
            return x0
        a = d._extract(d.sqrt_alphas_cumprod, t, x_t)
        s = d._extract(d.sqrt_one_minus_alphas_cumprod, t, x_t)
        eps = (x_t - a * x0) / s
        return a * eps - s * x0

    smp = make_sampler(kind, 20, prediction=prediction)
    out = smp.sample(model_fn, torch.randn(2, 3, 4, 4, generator=torch.Generator().manual_seed(0)),
                     generator=torch.Generator().manual_seed(1))
    tol = 1e-4 if kind == "ddim" else 0.05  # ddpm adds (small) noise at every step but the last
    assert (out - x0).abs().max() < tol


def test_x0_loss_is_the_mse_of_the_x0_estimate_and_min_snr_reweights_it():
    x0, noise = torch.rand(4, 3, 4, 4), torch.randn(4, 3, 4, 4)
    t = torch.tensor([10, 300, 600, 990])
    pred = torch.zeros_like(x0)
    plain = GaussianDiffusion(prediction="x0").training_losses(lambda x, tt: pred, x0, t, noise=noise)
    torch.testing.assert_close(plain["loss"], (x0 ** 2).flatten(1).mean(1))
    d = GaussianDiffusion(prediction="x0", loss_weighting="min_snr")
    w = d.training_losses(lambda x, tt: pred, x0, t, noise=noise)["loss"] / plain["loss"]
    snr = (d.alphas_cumprod / (1 - d.alphas_cumprod))[t].float()
    torch.testing.assert_close(w, snr.clamp(max=5.0))
    assert w[0] == 5.0 and w[-1] < 1e-3  # low noise capped, high noise down-weighted


def test_concat_context_conditions_every_target_token_on_the_last_frame():
    torch.manual_seed(0)
    cfg = cdit_config("CDiT-micro", input_size=8, in_channels=3, concat_context=True, learn_sigma=False)
    model = CDiT(cfg)
    torch.nn.init.normal_(model.final_layer.linear.weight, std=0.1)  # zero-init output would hide everything
    for b in model.blocks:
        torch.nn.init.normal_(b.adaLN_modulation[-1].weight, std=0.02)
    x, t, y, rel = torch.randn(2, 3, 8, 8), torch.tensor([500, 500]), torch.zeros(2, 3), torch.ones(2)
    ctx = torch.randn(2, 4, 3, 8, 8)
    base = model(x, t, y, ctx, rel)
    ctx2 = ctx.clone()
    ctx2[:, -1] += 1.0
    assert (model(x, t, y, ctx2, rel) - base).abs().mean() > 1e-3
    assert tuple(base.shape) == (2, 3, 8, 8)  # learn_sigma off: C channels (the x0 estimate)
    from drnwm.models.cdit import cdit_param_count, count_parameters

    assert cdit_param_count(cfg) == count_parameters(model)
    with pytest.raises(ValueError, match="concatenation"):
        model(x, t, y, None, rel, context_tokens=model.embed_context(ctx))


def test_fast_path_matches_eager_with_concat_and_x0():
    from drnwm.fastpath import FastModel

    torch.manual_seed(0)
    cfg = cdit_config("CDiT-micro", input_size=8, in_channels=3, concat_context=True, learn_sigma=False,
                      rel_t_scale=1.0)
    model = CDiT(cfg).eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.05)
    x, t, y = torch.randn(2, 3, 8, 8), torch.tensor([900, 100]), torch.randn(2, 3)
    ctx, rel = torch.randn(2, 4, 3, 8, 8), torch.tensor([1.0, 4.0])
    with torch.no_grad():
        want = model(x, t, y, ctx, rel)
        got = FastModel(model)(x, t, y, ctx, rel)
    assert (got - want).abs().max() < 0.05 * want.abs().max() + 1e-3


def test_arcs_profile_drives_smoothly_and_classic_is_unchanged():
    from drnwm.synthetic import World

    world = World.from_seed(0)
    moving, dyaw = [], []
    for i in range(8):
        p = world.sample_trajectory(100, np.random.default_rng([0, 0x7A1, i]), profile="arcs")
        step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
        moving.append(step > 0.01)
        dyaw.append(np.abs((np.diff(p[:, 2]) + math.pi) % (2 * math.pi) - math.pi))
    # measured over these 8: ~3% of frames stand still (classic: ~38%), |dyaw| ~0.08 rad per frame
    assert np.concatenate(moving).mean() > 0.9
    assert np.concatenate(dyaw).mean() < 0.11
    classic = world.sample_trajectory(100, np.random.default_rng([0, 0x7A1, 0]))
    again = world.sample_trajectory(100, np.random.default_rng([0, 0x7A1, 0]), profile="classic")
    np.testing.assert_array_equal(classic, again)
    with pytest.raises(ValueError, match="profile"):
        world.sample_trajectory(10, profile="zigzag")


def test_generate_writes_the_profile_and_its_spacing(tmp_path):
    from drnwm.synthetic.dataset import PROFILE_SPACING, generate_dataset

    generate_dataset(tmp_path / "w", trajectories=1, frames=6, size=16, profile="arcs", progress=False)
    meta = json.loads((tmp_path / "w" / "camera.json").read_text())
    assert meta["motion_profile"] == "arcs"
    assert meta["metric_waypoint_spacing"] == PROFILE_SPACING["arcs"] != PROFILE_SPACING["classic"]


def test_mixed_goal_offsets_favour_short_and_anchor_offsets(tiny):
    ds, names = tiny
    s = OneShotSamples(ds, trajectories=names, num_goals=4, max_offset=16, end_margin=16, goal_offsets="mixed",
                       short_goal_max=4, short_goal_share=0.5, anchor_interval=4, anchor_goal_share=0.3)
    offs = np.concatenate([(s[i]["target_idx"] - s[i]["context_idx"][-1]).numpy() for i in range(len(s))])
    assert (offs >= 1).mean() > 0.8 and (np.abs(offs) <= 4).mean() > 0.45
    uniform = OneShotSamples(ds, trajectories=names, num_goals=4, max_offset=16, end_margin=16)
    u = np.concatenate([(uniform[i]["target_idx"] - uniform[i]["context_idx"][-1]).numpy() for i in range(len(uniform))])
    # NWM's uniform [max(-16, -t), 16]: early current times t limit the negative offsets (measured 0.23)
    assert (u < 0).mean() > 0.15 and (u < 0).mean() > 2 * (offs < 0).mean()


def test_conditioning_probe_separates_a_model_that_uses_its_context(tiny):
    """The probe reports ~1.0x for a model blind to its context, and > 1 for one that copies it."""
    from drnwm.train.diagnostics import ConditioningProbe

    ds, names = tiny
    samples = OneShotSamples(ds, trajectories=names, num_goals=1, max_offset=2, end_margin=2)
    d = GaussianDiffusion(prediction="x0")
    probe = ConditioningProbe(samples, 16, d, lambda b: (b["context"], b["targets"]))

    class Blind(torch.nn.Module):
        def forward(self, x, t, y, ctx, rel_t):
            return torch.zeros_like(x)

    class CopyLast(torch.nn.Module):
        def forward(self, x, t, y, ctx, rel_t):
            return ctx[:, -1]

    blind, copy = probe(Blind()), probe(CopyLast())
    assert blind["ctx_gap"] == pytest.approx(1.0) and blind["act_gap"] == pytest.approx(1.0)
    assert copy["ctx_gap"] > 1.2 and copy["x0_mse_true"] == pytest.approx(copy["x0_mse_copy_last"], rel=1e-5)


def test_conditioning_probe_low_noise_range_scores_the_texture_steps(tiny):
    """With low_t_range the probe also scores the true context at low-noise timesteps: a "model"
    that returns its noisy input as the x0 estimate is good there and bad at high noise; the
    high-noise values are the same with and without the extra range (same samples and noise)."""
    from drnwm.train.diagnostics import ConditioningProbe

    ds, names = tiny
    samples = OneShotSamples(ds, trajectories=names, num_goals=1, max_offset=2, end_margin=2)
    d = GaussianDiffusion(prediction="x0")
    fn = lambda b: (b["context"], b["targets"])  # noqa: E731

    class Identity(torch.nn.Module):
        def forward(self, x, t, y, ctx, rel_t):
            return x

    plain = ConditioningProbe(samples, 16, d, fn)(Identity())
    both = ConditioningProbe(samples, 16, d, fn, low_t_range=(0, 250))(Identity())
    assert "x0_mse_true_low_t" not in plain
    assert both["x0_mse_true"] == plain["x0_mse_true"]
    assert both["x0_mse_true_low_t"] < 0.25 * both["x0_mse_true"]


def test_the_diagnostics_line_names_the_probe_s_own_timestep_ranges(tiny):
    """describe() labels each x0-MSE with the range the probe scored, not a constant."""
    from drnwm.train.diagnostics import ConditioningProbe, describe

    ds, names = tiny
    samples = OneShotSamples(ds, trajectories=names, num_goals=1, max_offset=2, end_margin=2)
    fn = lambda b: (b["context"], b["targets"])  # noqa: E731

    class Identity(torch.nn.Module):
        def forward(self, x, t, y, ctx, rel_t):
            return x

    probe = ConditioningProbe(samples, 8, GaussianDiffusion(prediction="x0"), fn, t_range=(600, 900),
                              low_t_range=(0, 100))
    line = describe(probe(Identity()), probe=probe)
    assert "t in [600, 900)" in line and "t in [0, 100)" in line and "[500, 1000)" not in line


def test_a_trained_concat_model_uses_its_context_on_held_out_windows():
    """Would have caught the shipped models' blindness: a micro x0 CDiT conditioned by concatenation,
    trained 150 steps on windows of one trajectory, has a held-out context-swap gap above 1.2x
    (measured 1.46x; the same model without concatenation, cross-attention only: 1.03x, so this
    test fails for it), where a blind model has 1.00x."""
    from drnwm.train.diagnostics import ConditioningProbe
    from drnwm.synthetic import World, default_camera

    torch.manual_seed(0)
    world = World.from_seed(0)
    poses = world.sample_trajectory(120, np.random.default_rng(0), profile="arcs")
    rgb, _ = world.render_many(poses, default_camera(8))
    frames = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 127.5 - 1
    poses = torch.from_numpy(poses)

    def window(t, k=1):
        from drnwm.data.actions import model_inputs
        from drnwm.geometry.se2 import relative_pose

        y, rel = model_inputs(relative_pose(poses[t], poses[t + k])[None], [k], 0.137, 1.0)
        return {"context": frames[t - 3:t + 1], "targets": frames[t + k][None], "actions": y, "rel_t": rel}

    train_t, test_t = list(range(3, 80)), list(range(84, 118))
    cfg = cdit_config("CDiT-micro", input_size=8, in_channels=3, concat_context=True, learn_sigma=False,
                      rel_t_scale=1.0)
    model, d = CDiT(cfg), GaussianDiffusion(prediction="x0")
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(150):
        ts = [train_t[int(i)] for i in torch.randint(0, len(train_t), (32,), generator=g)]
        b = [window(t) for t in ts]
        ctx, x0 = torch.stack([w["context"] for w in b]), torch.stack([w["targets"][0] for w in b])
        y, rel = torch.cat([w["actions"] for w in b]), torch.cat([w["rel_t"] for w in b])
        t = torch.randint(0, 1000, (32,), generator=g)
        loss = d.training_losses(lambda x, tt: model(x, tt, y, ctx, rel), x0, t)["loss"].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    probe = ConditioningProbe([window(t) for t in test_t], 32, d, lambda b: (b["context"], b["targets"]))
    out = probe(model)
    print(f"\nheld-out context-swap gap {out['ctx_gap']:.2f}x, action-swap gap {out['act_gap']:.2f}x")
    assert out["ctx_gap"] > 1.2


def test_base_config_trains_logs_the_probe_and_exports_a_model_that_rolls_out(tmp_path):
    """configs/synthetic-base-cdit.yaml's recipe (x0, concat, mixed goals, scales) end to end at micro
    size: the held-out probe is logged for the EMA and the raw weights, export keeps the prediction
    and the scales, and ModelWorldModel samples it with the x0 sampler."""
    from test_train_common import REPO, tiny_dataset, tiny_overrides

    from drnwm.train import export_checkpoint, load_config, train

    data = tiny_dataset(tmp_path / "ds")
    cfg = load_config(REPO / "configs" / "synthetic-base-cdit.yaml", tiny_overrides(data, tmp_path / "run", **{
        "train.steps": 4, "train.ckpt_every": 4, "train.diag_every": 2, "train.diag_samples": 4,
        "recipe.goal_range": 8, "recipe.end_margin": 8}))
    assert cfg.model.concat_context and cfg.diffusion.prediction == "x0"
    result = train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    diag = [r for r in rows if "diag/ctx_gap" in r]
    assert [r["step"] for r in diag] == [2, 4] and all("diag_raw/ctx_gap" in r for r in diag)
    assert set(result["diagnostics"]) >= {"x0_mse_true", "x0_mse_ctx_swap", "x0_mse_act_swap", "ctx_gap", "act_gap"}
    out = export_checkpoint(tmp_path / "run" / "checkpoint.pt", tmp_path / "export", dtype="fp32")
    wm = ModelWorldModel.from_pretrained(out, steps=2, spacing=0.25)
    assert wm.sampler.prediction == "x0" and wm.rel_t_scale == 1.0
    assert wm.model.cfg.concat_context and wm.model.cfg.action_scale == 100.0
    case = load_case(GNMDataset(data), "traj_0", 5, horizon=2)
    frames = {j: case.context[j + 3] for j in range(-3, 1)}
    (pred,) = wm.generate([make_request(case, frames, RequestSpec(targets=(1, 2), context=(-3, -2, -1, 0)))])
    assert pred.shape == (2, 3, 16, 16) and torch.isfinite(pred).all()
