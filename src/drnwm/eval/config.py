"""`EvalConfig`: every setting of one evaluation run (`drnwm.eval.runner.run_eval`).

The one declaration of the eval options: each field's default is the constant the code uses, and a
field the command line exposes names its flag and help in its metadata (`{"flag", "help"}`), from
which `drnwm eval` (and `drnwm ablate`, for the options it shares) builds its options. Fields
without a flag are set by code only (tests, the demo, the ablation driver).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drnwm.metrics.stats import N_RESAMPLES
from drnwm.rollout import factory as F
from drnwm.rollout.model import DEFAULT_DEVICE, DEFAULT_SAMPLER, DEFAULT_STEPS

PROTOCOLS = ("time", "rollout", "planning")


def cli(flag: str, help: str) -> dict:
    """Field metadata: the command-line flag of a field and its help text."""
    return {"flag": flag, "help": help}


@dataclass
class EvalConfig:
    # the world model (on the command line: drnwm.cli.options.WorldModelOptions)
    checkpoint: str  # checkpoint folder (save_pretrained layout), "oracle" or "copy-last"
    data: str
    out: str
    protocols: list[str] = field(default_factory=lambda: ["rollout"],
                                 metadata=cli("--protocol", f"{' | '.join(PROTOCOLS)} | all (comma-separated ok)"))
    mode: str = field(default=F.DEFAULT_MODE, metadata=cli("--mode", F.MODE_HELP))
    cases: int | None = field(default=None, metadata=cli("--cases", F.CASES_HELP))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2], metadata=cli("--seeds", "sampling seeds, e.g. 0,1,2"))
    steps: int = DEFAULT_STEPS
    sampler: str = DEFAULT_SAMPLER
    horizons: list[float] = field(default_factory=lambda: [1, 2, 4, 8, 16],
                                  metadata=cli("--horizons", "horizons in seconds"))
    interval: int = field(default=4, metadata=cli("--interval", "anchor interval in frames (anchor mode)"))
    # AR rollout (rollout protocol, --mode ar): frames between consecutive targets. NWM evaluates
    # two AR protocols: step 1 (one call per frame, 4 fps at 4 Hz data) and step 4 (one call per
    # second, 1 fps); the 1 fps rollout makes 4x fewer calls and drifts less at long horizons.
    step: int = field(default=1, metadata=cli("--step", "AR rollout: frames between targets; 1 = NWM's 4 fps "
                                                        "rollout, 4 = its 1 fps rollout (at 4 Hz data)"))
    chunk_context: str = field(default="rolling", metadata=cli("--chunk-context", F.CHUNK_CONTEXT_HELP))
    name: str | None = field(default=None, metadata=cli("--name", "method name in tables"))
    lpips_backbone: str | None = field(default=None, metadata=cli(
        "--lpips-backbone", "AlexNet weights file (else $DRNWM_LPIPS_BACKBONE)"))
    lpips_random: bool = False  # tests only: LPIPS with a random backbone (not LPIPS)
    dreamsim_dir: str | None = field(default=None, metadata=cli(
        "--dreamsim-dir", "DreamSim weights folder (else $DRNWM_DREAMSIM_DIR)"))
    fid: bool = field(default=True, metadata=cli(
        "--fid/--no-fid", "compute the Inception metrics (FID, KID, feature distances)"))
    geometric: bool = field(default=True, metadata=cli("--geometric/--no-geometric", "compute ED / SE / GT-RE"))
    n_strips: int = 3
    save_frames: bool = field(default=False, metadata=cli(
        "--save-frames", "also write every case's predicted, true and last observed frames (uint8) to "
                         "frames_<protocol>.npz"))
    baselines: bool = field(default=True, metadata=cli(
        "--baselines/--no-baselines", "also score copy-last (+ the oracle on the synthetic world) through the "
                                      "model's tokenizer, with paired 95% CIs and win rates vs copy-last"))
    flow: bool = field(default=True, metadata=cli(
        "--flow/--no-flow", "flow EPE vs the exact flow (synthetic world)"))
    bootstrap: int = field(default=N_RESAMPLES, metadata=cli("--bootstrap", "paired bootstrap resamples"))
    device: str = DEFAULT_DEVICE
    max_batch: int | None = None
    fast: bool = False     # bf16 fast inference path (drnwm.fastpath)
    compile: bool = False  # fast path + torch.compile
    vae_path: str | None = None  # local SD-VAE folder for an sd-vae checkpoint (overrides its config's path)
    # AC-DiT component switches at inference (Table 6); None = as trained.
    use_future: bool | None = field(default=None, metadata=cli(
        "--future/--no-future", "AC-DiT: condition the chunk frames on the future anchor (default: as trained); "
                                "Table 6's switch"))
    use_mask: bool | None = field(default=None, metadata=cli(
        "--mask/--no-mask", "AC-DiT: epipolar masks at inference (default: as trained)"))
    use_chunk_attn: bool | None = field(default=None, metadata=cli(
        "--chunk-attn/--no-chunk-attn", "AC-DiT: chunk attention at inference (default: as trained)"))
    # diagnostic: another world model makes the anchors (requests without a future anchor), the
    # checkpoint fills the chunks (drnwm.rollout.composite); None = the checkpoint does both
    anchor_checkpoint: str | None = field(default=None, metadata=cli(
        "--anchor-checkpoint", "diagnostic: this world model makes the anchors (every request without a future "
                               "anchor) and --checkpoint fills the chunks, e.g. one AC-DiT given another model's "
                               "anchors"))
    # where the epipolar masks' p-f correspondences come from: "matcher" (the checkpoint's matcher on
    # the frames, paper-like) | "exact" (the synthetic world's depth: privileged, an upper bound)
    mask_correspondences: str = field(default="matcher", metadata=cli(
        "--mask-correspondences", "AC-DiT with masks: matcher (the checkpoint's matcher on p and the generated "
                                  "anchor; paper-like) | exact (the synthetic world's depth: PRIVILEGED, the masks' "
                                  "upper bound, labelled as such)"))
    progress: bool = True
