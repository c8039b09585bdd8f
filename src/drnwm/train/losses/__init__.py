"""One loss module per recipe: forward(batch) -> the scalar diffusion loss the trainer backpropagates.

- `cdit.CDiTStep`: one-shot samples, every goal one (context, goal) diffusion example.
- `acdit.ACDiTStep`: a mixture batch, anchor and chunk sub-batches in one forward (so DDP sees one
  forward per backward).
"""

from drnwm.train.losses.acdit import ACDiTStep
from drnwm.train.losses.cdit import CDiTStep

__all__ = ["ACDiTStep", "CDiTStep"]
