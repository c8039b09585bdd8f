"""Kept for old imports: the synthetic scene renderer lives in `drnwm.synthetic` (renamed so it does
not read as "world model"). `drnwm.world.<submodule>` names the same module objects."""

import sys

from drnwm.synthetic import *  # noqa: F401,F403
from drnwm.synthetic import __all__, cli, dataset, geometry, scene, textures, trajectory  # noqa: F401

# `import drnwm.world.scene` / `from drnwm.world.dataset import ...` find these, not second copies.
for _module in (cli, dataset, geometry, scene, textures, trajectory):
    sys.modules[f"{__name__}.{_module.__name__.rsplit('.', 1)[1]}"] = _module
