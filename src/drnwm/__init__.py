"""drnwm: the Drift-Resistant Navigation World Model.

Sparse future anchors predicted directly from observations, chunks between anchors filled by
AC-DiT (a diffusion transformer conditioned on the past context and the future anchor) whose
cross-attention is guided by bidirectional epipolar masks.
"""

__version__ = "0.1.0"
