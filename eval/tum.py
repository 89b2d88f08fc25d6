"""Trajectory files, as ``zenvio.eval.tum`` always named them: the readers and writers now
live on the ground floor (``zenvio.trajectory_files``, core/trajectory_files.py), where the
agent process may use them too; this module keeps the old import path working."""
from zenvio.trajectory_files import (  # noqa: F401
    read_euroc_csv,
    read_openvins,
    read_trajectory,
    read_tum,
    write_openvins,
    write_tum,
)
