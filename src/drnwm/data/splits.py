"""Split files and NWM's test index files: their reader, writer and validation live in
`drnwm.data.layout` (the one owner of the on-disk format); these names stay importable from here."""

from drnwm.data.layout import (check_split_name, check_traj_name, load_index, read_traj_names, split_file,  # noqa: F401
                               validate_index, write_index, write_traj_names)
