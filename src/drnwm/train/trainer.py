"""The training loop (nanoGPT style): one function, single process or torchrun DDP.

    drnwm train --config configs/synthetic-tiny-cdit.yaml train.steps=2000
    torchrun --nproc_per_node 2 -m drnwm.cli train --config ... (gloo on CPU, nccl on GPU)

Determinism: the model is built from `train.seed` on every rank (DDP also broadcasts it); each
rank then seeds its own RNGs from (seed, rank); each sample's diffusion noise and timestep come
from (seed, sample key) (sampler.KeyedSamples), and the data order from (seed, step). So a resumed
run is bit-exact on CPU, and N processes match one process with the same global batch up to the
order of floating-point reductions.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import random
import signal
import threading
import time
import warnings
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from PIL import Image
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader
from tqdm import tqdm

from drnwm.errors import CheckpointError, ConfigError, TrainingError
from drnwm.train import checkpoint as ckpt_io
from drnwm.train.config import Config, validate_paths
from drnwm.train.diagnostics import describe
from drnwm.train.build import TOKENIZER_FINGERPRINT
from drnwm.train.recipes import build_recipe
from drnwm.train.sampler import KeyedSamples, ResumableBatchSampler
from drnwm.utils.hardware import cpu_has_native_bf16, slow_bf16_warning
from drnwm.utils.images import to_uint8
from drnwm.utils.io import atomic_open, atomic_write_text
from drnwm.utils.lr_schedule import LRSchedule
from drnwm.utils.resume import ResumeState, capture_rng, restore_rng
from drnwm.utils.provenance import code_version


# ---------------------------------------------------------------------------------------------
# stopping on request

class StopRequest:
    """SIGTERM / SIGINT -> finish the current step, write a checkpoint, return (`--resume` goes on).

    The first signal only sets `requested`; a second one does what the signal would have done
    (SIGINT: KeyboardInterrupt, SIGTERM: exit), so a stuck run can still be killed. The vote is
    carried in the per-step all-reduce of the loss, so under torchrun every rank stops at the same
    step. Handlers can only be installed from the main thread; elsewhere this does nothing."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.requested = False
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.requested:  # the second signal: the default behaviour
            self.restore()
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            raise SystemExit(128 + signum)
        self.requested = True
        print(f"\n{signal.Signals(signum).name}: stopping after this step (a checkpoint is written; "
              "send it again to stop at once)", flush=True)

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __exit__(self, *exc) -> None:
        self.restore()


# ---------------------------------------------------------------------------------------------
# processes and devices

class Dist:
    """Rank / world size / device of this process (torchrun sets RANK, WORLD_SIZE, LOCAL_RANK)."""

    def __init__(self, device_pref: str = "auto"):
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = torch.cuda.is_available() if device_pref == "auto" else device_pref == "cuda"
        if use_cuda and not torch.cuda.is_available():
            raise ConfigError("train.device=cuda but no CUDA device is available")
        self.device = torch.device(f"cuda:{self.local_rank}") if use_cuda else torch.device("cpu")
        if use_cuda:
            torch.cuda.set_device(self.device)
        self.ddp = self.world_size > 1
        if self.ddp and not dist.is_initialized():
            dist.init_process_group("nccl" if use_cuda else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        if self.ddp:
            x = x.clone()
            dist.all_reduce(x)
            x /= self.world_size
        return x

    def gather(self, obj):
        if not self.ddp:
            return [obj]
        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.ddp:
            dist.barrier()

    def close(self) -> None:
        if self.ddp and dist.is_initialized():
            dist.destroy_process_group()


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def to_device(batch, device: torch.device):
    """Move every tensor of a (nested) batch to `device`."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch


def _batch_trajs(batch) -> list[str]:
    """Trajectory names found under "traj" keys of a (nested) batch."""
    if not isinstance(batch, dict):
        return []
    names = [t for t in batch.get("traj", []) if isinstance(t, str)] if isinstance(batch.get("traj"), list) else []
    return names + [t for k, v in batch.items() if k != "traj" for t in _batch_trajs(v)]


@torch.no_grad()
def update_ema(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model, parameters only (as NWM / DiT)."""
    ema_p = [p for p in ema.parameters()]
    model_p = [p.detach() for p in model.parameters()]
    torch._foreach_lerp_(ema_p, model_p, 1.0 - decay)


# ---------------------------------------------------------------------------------------------
# the loop

# Settings that may change when a run is resumed: they steer the run, not what it learns. Any
# other difference between the checkpoint's config and the resumed one is refused unless the
# caller allows it (`drnwm train --resume --allow-changes`), and then recorded in runs.jsonl.
RESUMABLE_CHANGES = frozenset({
    "train.steps", "train.ckpt_every", "train.log_every", "train.preview_every", "train.diag_every",
    "train.diag_samples", "train.device", "train.threads", "train.tensorboard", "train.compile",
    "data.num_workers", "train.out_dir",
})
KEEP_LAST = 3  # numbered checkpoints kept by default (0 = all)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _same(a, b) -> bool:
    if a == b:
        return True
    if isinstance(a, str) and isinstance(b, str) and ("/" in a or "/" in b):  # the same path spelt twice
        return os.path.realpath(a) == os.path.realpath(b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return float(a) == float(b)
    return False


def config_changes(old: dict, new: dict) -> dict[str, tuple]:
    """{key: (checkpoint's value, new value)} for the hyperparameters that differ (keys only one
    side has are ignored: a field added to the code after the run started)."""
    fo, fn = _flat(old or {}), _flat(new)
    # train.steps only bounds the loop, except that a decay phase ends at it
    decays = bool(fo.get("optim.decay_steps") or fn.get("optim.decay_steps"))
    return {k: (fo[k], fn[k]) for k in sorted(set(fo) & set(fn))
            if (k not in RESUMABLE_CHANGES or (k == "train.steps" and decays)) and not _same(fo[k], fn[k])}


def _check_tokenizer(ck: dict, meta: dict, out_dir: Path) -> None:
    """The tokenizer's files are those the run started with (by content: a tokenizer folder
    continued or retrained in place keeps its path and changes the latent space the model learns
    in). A checkpoint without a recorded fingerprint predates the check and is not compared."""
    was = (ck.get("dataset_meta") or {}).get(TOKENIZER_FINGERPRINT)
    now = meta.get(TOKENIZER_FINGERPRINT)
    if was is not None and was != now:
        path = (meta.get("tokenizer") or {}).get("path")
        raise CheckpointError(f"--resume of {out_dir}: the tokenizer in {path} is not the one the run was trained "
                              f"with (its files' fingerprint was {was}, now {now}); its latents differ, so "
                              "restore that tokenizer, or start a new run")


def train(cfg: Config, resume: bool = False, *, allow_changes: bool = False, keep_last: int = KEEP_LAST) -> dict:
    """Train (or resume) per `cfg`; returns {"step", "history" (per-step mean loss), "out_dir"}.

    Checkpoints: `out_dir/checkpoints/step_NNNNNNN.pt` every train.ckpt_every steps (the last
    `keep_last` kept; 0 = all), `checkpoints/latest` names the newest, and `out_dir/checkpoint.pt`
    is the newest (a hard link; what `--resume` reads, else the one `latest` names). `resume` with a
    hyperparameter that differs from the checkpoint's is a ConfigError unless `allow_changes`, and
    with a tokenizer whose files changed a CheckpointError. `out_dir/config.json` is the config the
    run started with (never rewritten); every start and resume appends its header and any accepted
    changes to `out_dir/runs.jsonl`. A new run needs a new or empty `out_dir`; `out_dir/.lock` is
    held while the run writes it, so a second run there is an OutputError."""
    validate_paths(cfg)
    tc, oc = cfg.train, cfg.optim
    out_dir = Path(tc.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"train.out_dir {out_dir} is a file, not a folder")
    if resume and not out_dir.is_dir():
        raise CheckpointError(f"--resume: no checkpoint at {out_dir / ckpt_io.CHECKPOINT_NAME} (no folder {out_dir})")
    # One run owns a folder: the main process locks it for the run's lifetime, and looks at what it
    # holds only once it holds the lock (the other ranks write nothing before the process group,
    # which waits for every rank, exists). A new run takes an empty folder only.
    lock = ckpt_io.RunLock(out_dir).acquire() if int(os.environ.get("RANK", "0")) == 0 else None
    try:
        if resume:
            try:
                ckpt_path = ckpt_io.latest_checkpoint(out_dir)
            except CheckpointError:
                raise CheckpointError(f"--resume: no checkpoint at {out_dir / ckpt_io.CHECKPOINT_NAME} "
                                      f"(nor {ckpt_io.NUMBERED_DIR}/{ckpt_io.LATEST_NAME})") from None
        else:
            ckpt_io.check_new_run_folder(out_dir)
            ckpt_path = None
        if tc.threads:
            torch.set_num_threads(tc.threads)
        env = Dist(tc.device)
        try:
            micro = tc.batch_size // (env.world_size * tc.grad_accum)
            if micro * env.world_size * tc.grad_accum != tc.batch_size:
                raise ConfigError(f"train.batch_size {tc.batch_size} is not divisible by world_size "
                                  f"({env.world_size}) * grad_accum ({tc.grad_accum})")
            with StopRequest() as stop:
                return _train(cfg, env, out_dir, ckpt_path, allow_changes, keep_last, stop)
        finally:
            env.close()
    finally:
        if lock is not None:
            lock.release()


def _train(cfg: Config, env: Dist, out_dir: Path, ckpt_path: Path | None, allow_changes: bool = False,
           keep_last: int = KEEP_LAST, stop: StopRequest | None = None) -> dict:
    """`ckpt_path`: the checkpoint to resume from (None: a new run)."""
    tc, oc = cfg.train, cfg.optim
    resume = ckpt_path is not None
    seed_all(tc.seed)  # identical model init on every rank
    recipe = build_recipe(cfg, device=env.device)
    model = recipe.model.to(env.device)
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": params}]
    # warm-up, constant, then optim.decay_steps of linear decay (WSD). LambdaLR gets functions, not
    # the schedule objects: it would save a callable object's fields in every checkpoint's "sched"
    wsd = LRSchedule(tc.steps, oc.warmup_steps, oc.decay_steps, oc.min_lr_ratio)
    schedules = [lambda s: wsd.factor(s)]
    if (oc.new_params_lr_mult != 1.0 or not oc.new_params_decay) and hasattr(model, "new_parameters"):
        # AC-DiT's zero-gated new modules may get a larger lr than the pretrained backbone, and may
        # keep it while the backbone decays (a decayed lr grows the zero-initialised paths slowly)
        new = set(model.new_parameters())
        named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        groups = [{"params": [p for n, p in named if n not in new]},
                  {"params": [p for n, p in named if n in new], "lr": oc.lr * oc.new_params_lr_mult}]
        warmup_only = LRSchedule(tc.steps, oc.warmup_steps)
        schedules.append(schedules[0] if oc.new_params_decay else (lambda s: warmup_only.factor(s)))
    opt = torch.optim.AdamW(groups, lr=oc.lr, betas=(oc.beta1, oc.beta2), eps=oc.eps,
                            weight_decay=oc.weight_decay, fused=env.device.type == "cuda")
    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedules)
    state = ResumeState(modules={"model": model, "ema": ema}, optimizers={"optim": opt}, schedulers={"sched": sched})

    config_lrs = list(sched.base_lrs)  # each group's configured lr (the groups' "lr" already holds step 0's)
    step, history = 0, []
    changes: dict = {}
    if resume:
        ck = ckpt_io.load_checkpoint(ckpt_path)
        _check_tokenizer(ck, recipe.export_meta, out_dir)
        changes = config_changes(ck.get("config") or {}, cfg.to_dict())
        if changes and not allow_changes:
            listed = "; ".join(f"{k}: {a!r} in the run, {b!r} now" for k, (a, b) in changes.items())
            raise ConfigError(f"--resume of {out_dir} with changed hyperparameters ({listed}); resume with "
                              "the run's own settings, or pass --allow-changes to continue with the new ones "
                              "(recorded in runs.jsonl)")
        step, history = state.load_state_dict(ck, ckpt_path), list(ck["history"])
        # the lr follows the config being run, not the one saved: with --allow-changes a new optim.lr
        # or a decay phase takes effect from the next step (unchanged settings give the same floats)
        sched.base_lrs = list(config_lrs)
        for g, base, schedule in zip(opt.param_groups, config_lrs, sched.lr_lambdas):
            g["lr"] = base * schedule(sched.last_epoch)
        if ck["world_size"] == env.world_size:
            restore_rng(ck["rng"][env.rank])
        else:  # the data order and per-sample noise do not depend on the world size; only these do
            seed_all(tc.seed + 1000 * env.rank + step)
        del ck
    else:
        seed_all(tc.seed + 1000 * env.rank)
    if step >= tc.steps:
        if env.main:
            print(f"already at step {step} >= train.steps {tc.steps}; nothing to do")
        return {"step": step, "history": history, "out_dir": str(out_dir)}

    step_module = recipe.step.to(env.device)  # forward(batch) -> loss; holds `model`
    net = step_module
    if env.ddp:
        net = DDP(step_module, device_ids=[env.device.index] if env.device.type == "cuda" else None,
                  find_unused_parameters=recipe.find_unused_parameters)
    if tc.compile:
        net = torch.compile(net)
    # bf16 autocast: on GPUs by default; on CPUs with bf16 matrix units when train.cpu_bf16
    # (fp32 master weights either way; benchmarks/bench_train.py measures the speed-up).
    bf16 = (tc.bf16 and env.device.type == "cuda") or (tc.cpu_bf16 and env.device.type == "cpu")
    if bf16 and env.device.type == "cpu" and not cpu_has_native_bf16() and env.main:
        warnings.warn(slow_bf16_warning("bf16 autocast training", "train.cpu_bf16"))
    autocast = (lambda: torch.autocast(env.device.type, dtype=torch.bfloat16)) if bf16 else nullcontext

    samples = KeyedSamples(recipe.dataset)
    sampler = ResumableBatchSampler(len(samples), tc.batch_size, env.world_size, env.rank, tc.seed,
                                    start_step=step, grad_accum=tc.grad_accum, total_steps=tc.steps)
    loader = DataLoader(samples, batch_sampler=sampler, num_workers=cfg.data.num_workers, collate_fn=recipe.collate,
                        pin_memory=env.device.type == "cuda", persistent_workers=False)
    batches = iter(loader)

    writer = None
    if env.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        if not (out_dir / "config.json").is_file():  # the record of what ran: written once, never rewritten
            atomic_write_text(out_dir / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
        header = {**run_header(cfg, env, model, len(samples), step, resume),
                  TOKENIZER_FINGERPRINT: recipe.export_meta.get(TOKENIZER_FINGERPRINT)}
        print(format_header(header), flush=True)
        _append_jsonl(out_dir / "runs.jsonl", {**header, "changes": {k: list(v) for k, v in changes.items()}})
        if tc.tensorboard:
            # lazy: tensorboard is imported only when train.tensorboard is on
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out_dir / "tb"), purge_step=step or None)
        _rewrite_metrics(out_dir, history)

    def save() -> None:
        state.refuse_nonfinite(step, out_dir)  # the replicas are identical, so every rank raises here
        rng = env.gather(capture_rng())
        if env.main:
            ckpt_io.save_numbered(out_dir, step, keep_last, state.state_dict(
                step, world_size=env.world_size, config=cfg.to_dict(), rng=rng, history=history,
                dataset_meta=recipe.export_meta))
        env.barrier()

    bar = tqdm(total=tc.steps, initial=step, disable=not env.main, dynamic_ncols=True, desc=cfg.recipe.name)
    last_diag, stopped = None, False
    t_last, n_last = time.perf_counter(), 0
    stat_sums: dict[str, tuple[float, float]] = {}  # recipe.batch_stats over the log interval (main rank's batches)
    model.train()
    while step < tc.steps:
        loss_sum = torch.zeros((), device=env.device)
        step_trajs: list[str] = []
        for micro_step in range(tc.grad_accum):
            batch = to_device(next(batches), env.device)
            step_trajs += _batch_trajs(batch)
            if recipe.batch_stats is not None and env.main:  # only the main rank logs
                for k, (num, den) in recipe.batch_stats(batch).items():
                    prev = stat_sums.get(k, (0.0, 0.0))
                    stat_sums[k] = (prev[0] + num, prev[1] + den)
            sync = micro_step == tc.grad_accum - 1 or not env.ddp
            with (nullcontext() if sync else net.no_sync()), autocast():
                loss = net(batch) / tc.grad_accum
            loss.backward()
            loss_sum += loss.detach().float()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, oc.grad_clip if oc.grad_clip > 0 else math.inf)
        # one all-reduce for all three: a NaN on any rank makes the mean NaN on every rank, and a
        # stop request on any rank makes the mean positive, so all ranks stop together
        asked = torch.tensor(float(stop is not None and stop.requested), device=env.device)
        mean_loss, mean_gn, stop_vote = env.mean(torch.stack([loss_sum, grad_norm.detach().float(), asked])).tolist()
        if not (math.isfinite(mean_loss) and math.isfinite(mean_gn)):
            names = sorted(set(step_trajs))
            raise TrainingError(
                f"step {step + 1}: non-finite {'loss' if not math.isfinite(mean_loss) else 'gradient norm'} "
                f"(loss {mean_loss}, grad norm {mean_gn}); batch trajectories on rank {env.rank}: "
                f"{', '.join(names[:10]) or 'unknown'}{' ...' if len(names) > 10 else ''}. The weights were not "
                f"updated and no checkpoint was written (run `drnwm data check`, lower optim.lr)")
        opt.step()
        step_lr = opt.param_groups[0]["lr"]  # the lr this step used (logged), before the schedule moves on
        opt.zero_grad(set_to_none=True)
        sched.step()
        update_ema(ema, model, oc.ema_decay)
        step += 1
        n_last += tc.batch_size
        history.append(mean_loss)

        if env.main:
            bar.update(1)
            if step % tc.log_every == 0 or step == tc.steps:
                dt = time.perf_counter() - t_last
                sps = n_last / max(dt, 1e-9)
                lr = step_lr
                bar.set_postfix(loss=f"{mean_loss:.4f}", samples_s=f"{sps:.1f}")
                stats = {k: num / den for k, (num, den) in stat_sums.items() if den > 0}
                _append_metrics(out_dir, {"step": step, "loss": mean_loss, "lr": lr,
                                          "grad_norm": float(grad_norm), "samples_per_s": sps, **stats})
                if writer is not None:
                    writer.add_scalar("train/loss", mean_loss, step)
                    writer.add_scalar("train/lr", lr, step)
                    writer.add_scalar("train/grad_norm", float(grad_norm), step)
                    writer.add_scalar("train/samples_per_s", sps, step)
                    for k, v in stats.items():
                        writer.add_scalar(f"train/{k}", v, step)
                t_last, n_last, stat_sums = time.perf_counter(), 0, {}
            if tc.diag_every and recipe.diagnostics is not None and (step % tc.diag_every == 0 or step == tc.steps):
                # the EMA (what is exported) and the raw weights (the EMA lags by ~1 / (1 - decay)
                # steps, so early on only the raw weights show what is being learnt)
                diag, raw = recipe.diagnostics(ema), recipe.diagnostics(model)
                _append_metrics(out_dir, {"step": step, **{f"diag/{k}": v for k, v in diag.items()},
                                          **{f"diag_raw/{k}": v for k, v in raw.items()}})
                if writer is not None:
                    for k, v in diag.items():
                        writer.add_scalar(f"diag/{k}", v, step)
                        writer.add_scalar(f"diag_raw/{k}", raw[k], step)
                bar.write(f"step {step}: {describe(diag, raw, probe=recipe.diagnostics)}")
                last_diag = diag
            if tc.preview_every and step % tc.preview_every == 0 and recipe.preview is not None:
                _write_preview(out_dir / "previews" / f"step_{step:07d}.png", recipe, ema, batch, autocast)
        if step % tc.ckpt_every == 0 or step == tc.steps or stop_vote > 0:
            save()
        if stop_vote > 0:
            stopped = True
            break
    bar.close()
    if env.ddp:
        _write_replica_check(out_dir, env, model)
    if writer is not None:
        writer.close()
    result = {"step": step, "history": history, "out_dir": str(out_dir), "stopped": stopped}
    if stopped and env.main:
        print(f"stopped on request at step {step} of {tc.steps}; checkpoint written; continue with --resume",
              flush=True)
    if last_diag is not None:
        result["diagnostics"] = last_diag
        result["diagnostics_line"] = describe(last_diag, probe=recipe.diagnostics)
    return result


def _write_replica_check(out_dir: Path, env: Dist, model: torch.nn.Module) -> None:
    """DDP keeps the replicas identical; record each rank's weight digest in ddp_replicas.json."""
    h = hashlib.sha256()
    for p in model.state_dict().values():
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    digests = env.gather(h.hexdigest())
    if env.main:
        atomic_write_text(out_dir / "ddp_replicas.json", json.dumps({"world_size": env.world_size,
                                                                    "digests": digests}) + "\n")


# ---------------------------------------------------------------------------------------------
# logs

def _rewrite_metrics(out_dir: Path, history: list[float]) -> None:
    """On resume, drop log lines past the checkpoint (a killed run may have logged further)."""
    path = out_dir / "metrics.jsonl"
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= len(history):
                keep.append(line)
        except (ValueError, KeyError):
            continue
    atomic_write_text(path, "".join(s + "\n" for s in keep))


def _append_metrics(out_dir: Path, row: dict) -> None:
    _append_jsonl(out_dir / "metrics.jsonl", row)


def _append_jsonl(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def run_header(cfg: Config, env: Dist, model: torch.nn.Module, n_samples: int, step: int, resume: bool) -> dict:
    """What this start of the run is: device, threads, parameters, data, batch, steps."""
    n_params = sum(p.numel() for p in model.parameters())
    n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    tc = cfg.train
    return {"event": "resume" if resume else "start", "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "step": step, "steps": tc.steps, "recipe": cfg.recipe.name, "model": type(model).__name__,
            "arch": cfg.model.arch, "parameters": n_params, "trainable": n_train,
            "dataset": str(cfg.data.root), "samples": n_samples, "device": str(env.device),
            "threads": torch.get_num_threads(), "world_size": env.world_size, "batch_size": tc.batch_size,
            "grad_accum": tc.grad_accum, "torch": torch.__version__, "code": code_version()}


def format_header(h: dict) -> str:
    return (f"{h['event']} at step {h['step']} of {h['steps']}: {h['recipe']} {h['arch']} ({h['model']}, "
            f"{h['parameters'] / 1e6:.2f}M parameters, {h['trainable'] / 1e6:.2f}M trainable) on {h['samples']} "
            f"samples of {h['dataset']}; device {h['device']}, {h['threads']} threads, world size {h['world_size']}, "
            f"batch {h['batch_size']} (grad_accum {h['grad_accum']}), torch {h['torch']}")


@torch.no_grad()
def _write_preview(path: Path, recipe, ema, batch: dict, autocast) -> None:
    """One PNG: top row the true target frames, bottom row the EMA model's predicted x0."""
    # lazy: torchvision takes ~1 s to import; only the preview needs it
    from torchvision.utils import make_grid

    with autocast():
        pred, true = recipe.preview(ema, batch)
    n = min(8, len(true))
    grid = make_grid(torch.cat([true[:n], pred[:n]]).float().cpu(), nrow=n, padding=1, pad_value=-1)  # -1: black
    img = to_uint8(grid)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        Image.fromarray(img).save(f, format="PNG")
