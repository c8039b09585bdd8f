"""`python -m drnwm.cli ...` (and `torchrun ... -m drnwm.cli train ...`): the `drnwm` command."""

from drnwm.cli import main

main()
