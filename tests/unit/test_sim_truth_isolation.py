"""Ground truth stays inside sim/ and eval/ (DESIGN.md "Frames, time and ground truth").

Estimation code (agent estimator/frontend/fusion, hub, places, geometry, protocol) must
not import ground-truth types or readers, nor read the simulator's true associations.
Command-line modules (``cli.py``), which hand results to eval/, are exempt.
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
GUARDED = ("agent/estimator", "agent/frontend", "agent/fusion", "hub", "places", "geometry", "protocol")
FORBIDDEN_MODULES = {"sim.types", "sim.recording"}
FORBIDDEN_NAMES = {"AgentTruth", "read_truth", "read_associations", "obs_landmark_ids", "obs_outlier"}


def _offences(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [f"import {a.name}" for a in node.names if a.name in FORBIDDEN_MODULES]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if mod in FORBIDDEN_MODULES or (mod == "sim" and any(a.name in ("types", "recording") for a in node.names)):
                out.append(f"from {mod} import ...")
            out += [f"import {a.name}" for a in node.names if a.name in FORBIDDEN_NAMES]
        elif isinstance(node, ast.Attribute) and node.attr in FORBIDDEN_NAMES:
            out.append(f".{node.attr}")
        elif isinstance(node, ast.Name) and node.id in FORBIDDEN_NAMES:
            out.append(node.id)
    return [f"{path.relative_to(REPO)}: {o}" for o in out]


def test_no_ground_truth_outside_sim_and_eval():
    offenders, n_files = [], 0
    for pkg in GUARDED:
        base = REPO / pkg
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            if path.name == "cli.py" or path.name.endswith("_pb2.py"):
                continue
            n_files += 1
            offenders += _offences(path)
    assert n_files > 0
    assert not offenders, "ground truth used outside sim/ and eval/:\n" + "\n".join(offenders)


def test_the_check_catches_a_violation(tmp_path, monkeypatch):
    import tests.unit.test_sim_truth_isolation as mod

    monkeypatch.setattr(mod, "REPO", tmp_path)
    path = tmp_path / "x.py"
    path.write_text('"""sim.types in a docstring is fine."""\nfrom sim.types import AgentTruth\nres.obs_landmark_ids\n')
    found = mod._offences(path)
    assert len(found) == 3 and all(f.startswith("x.py") for f in found)


def test_sensor_types_carry_no_landmark_identity():
    from dataclasses import fields

    from protocol.sensors import AgentSensors, CameraFrame

    names = {f.name for f in fields(CameraFrame)} | {f.name for f in fields(AgentSensors)}
    assert not any("landmark" in n or "truth" in n for n in names)
