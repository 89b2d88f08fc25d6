"""Merge problems as files: the initial single maps and candidate matches of a merge,
written once (``python -m bench.merge_synth --out DIR``) and solved many times.

The file is a pickle: load only problems you wrote yourself. Problems written before the
one-namespace layout (classes under ``hub.problem``) still load.
"""
from __future__ import annotations

import pickle
from pathlib import Path

from zenvio.hub.solver.problem import AgentMap, CommonFeatures


class _Unpickler(pickle.Unpickler):
    """Reads problem files of both layouts: ``hub.X`` classes are ``zenvio.hub.solver.X`` now."""

    def find_class(self, module: str, name: str):
        if module.startswith("hub."):
            module = "zenvio.hub.solver." + module.split(".", 1)[1]
        elif module.startswith("geometry."):
            module = "zenvio." + module
        return super().find_class(module, name)


PROBLEM_FILE = "problem.pkl"


def save_problem(directory, maps: list[AgentMap], common: CommonFeatures) -> None:
    """Write a merge problem (initial single maps + candidate matches) to DIR/problem.pkl."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / PROBLEM_FILE, "wb") as fh:
        pickle.dump({"version": 1, "maps": maps, "common": common}, fh, protocol=pickle.HIGHEST_PROTOCOL)


def load_problem(path) -> tuple[list[AgentMap], CommonFeatures]:
    """Read DIR (or DIR/problem.pkl) written by ``save_problem``; clear errors otherwise.

    The file is a pickle: load only problems you wrote yourself.
    """
    p = Path(path)
    if p.suffix == ".mcap":
        raise ValueError(f"{p}: an MCAP recording is not a problem directory; use "
                         "problem_from_recording (or `zenvio merge FILE.mcap`)")
    if p.is_dir():
        p = p / PROBLEM_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no merge problem here (expected a directory with {PROBLEM_FILE})")
    with open(p, "rb") as fh:
        data = _Unpickler(fh).load()
    if not isinstance(data, dict) or data.get("version") != 1 or "maps" not in data:
        raise ValueError(f"{p}: not a zenvio merge problem (field 'version' must be 1)")
    return data["maps"], data["common"]
