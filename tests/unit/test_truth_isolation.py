"""No code outside sim/ and eval/ reads ground truth or landmark identities (ARCHITECTURE.md).

Estimators, fusion, the hub and the protocol see sensor data only; association between
agents must come from descriptors and geometry. This scans the source (AST, not text) for
the ways ground truth can be reached: the truth types, the truth reader, a ``.truth`` /
``.landmarks`` attribute, and the recording's truth channels.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
GUARDED = ("agent", "hub", "protocol", "places", "geometry", "core", "sources")
FORBIDDEN_NAMES = {"AgentTruth", "Landmarks", "read_truth", "read_associations"}
FORBIDDEN_ATTRS = {
    "truth", "landmarks", "landmark_ids", "landmark_id", "read_truth", "read_associations",
    "obs_landmark_ids", "obs_outlier",
}
FORBIDDEN_MODULES = {"zenvio.sim.types"}
# Writing a simulated recording (truth included) is allowed: the writer never hands the
# truth back. Reading it is not.


def _violations(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        where = f"{path.relative_to(REPO)}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.ImportFrom) and node.module in FORBIDDEN_MODULES:
            found.append(f"{where} imports {node.module}")
        elif isinstance(node, ast.ImportFrom):
            found += [f"{where} imports {a.name}" for a in node.names if a.name in FORBIDDEN_NAMES]
        elif isinstance(node, ast.Import):
            found += [f"{where} imports {a.name}" for a in node.names if a.name in FORBIDDEN_MODULES]
        elif isinstance(node, ast.Name) and node.id in FORBIDDEN_NAMES:
            found.append(f"{where} uses {node.id}")
        elif isinstance(node, ast.Attribute) and node.attr in FORBIDDEN_ATTRS:
            found.append(f"{where} reads .{node.attr}")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and "/truth" in node.value:
            found.append(f"{where} names a truth channel {node.value!r}")
    return found


def _sources():
    for pkg in GUARDED:
        for path in sorted((REPO / pkg).rglob("*.py")):
            if path.name.endswith("_pb2.py") or path.name == "sensors.proto":
                continue
            yield path


def test_guarded_packages_never_touch_ground_truth():
    violations = [v for path in _sources() for v in _violations(path)]
    assert not violations, "ground truth reached outside sim/ and eval/:\n" + "\n".join(violations)


def test_the_scanner_catches_a_truth_read(tmp_path):
    bad = REPO / "agent" / "_truth_probe_for_test.py"
    bad.write_text("def f(result):\n    return result.truth[0]\n")
    try:
        assert any(".truth" in v for v in _violations(bad))
    finally:
        bad.unlink()


@pytest.mark.parametrize("pkg", GUARDED)
def test_guarded_package_exists(pkg):
    assert (REPO / pkg / "__init__.py").is_file()
