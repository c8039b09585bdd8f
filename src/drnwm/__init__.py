"""drnwm: the Drift-Resistant Navigation World Model.

Sparse future anchors predicted directly from observations, chunks between anchors filled by
AC-DiT (a diffusion transformer conditioned on the past context and the future anchor) whose
cross-attention is guided by bidirectional epipolar masks.

For notebooks (README, "Python API"):

    import drnwm
    wm = drnwm.load("synthetic-base-cdit", data=DATASET_DIR)   # or a folder, "oracle", "copy-last"
    frame = wm.predict(context, action, offset)                # uint8 (H, W, 3)
    frames = wm.rollout(context, actions, mode="ar")           # uint8 (T, H, W, 3)
    drnwm.metrics.psnr(frames, true_frames)
"""

from drnwm.version import __version__  # noqa: F401  (the package version, owned by drnwm.version)


def load(spec, data=None, **kwargs):
    """A world model: `drnwm.rollout.factory.load` (imported on first use: `import drnwm` stays light)."""
    from drnwm.rollout.factory import load as _load

    return _load(spec, data, **kwargs)


def frames(data, traj, indices):
    """(uint8 (N, H, W, 3) frames, (N, 3) world poses) of one trajectory of a dataset folder."""
    from drnwm.rollout.factory import dataset_frames

    return dataset_frames(data, traj, indices)


def __getattr__(name):
    if name == "metrics":  # `drnwm.metrics.psnr(...)` without importing torch at `import drnwm`
        import importlib

        return importlib.import_module("drnwm.metrics")
    raise AttributeError(f"module 'drnwm' has no attribute {name!r}")
