"""The floors of ARCHITECTURE.md, held on the syntax tree: which package may import which.

Every import counts, at module top or inside a function (and relative imports, resolved).
Each zenvio module belongs to the most specific group below; it may import its own group
and the groups listed for it, nothing else of zenvio's. Outside the installed package
(bench, tests, examples) anything in ``zenvio`` may be used, but never a folder by its bare
name (``import agent`` would load a second copy of the module beside ``zenvio.agent``), and
nowhere is a zenvio module loaded by a name string (``importlib.import_module("zenvio.…")``).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# Folder -> the package it installs as (setup.py FOLDERS).
FOLDERS = {"core": "zenvio", "geometry": "zenvio.geometry", "protocol": "zenvio.protocol",
           "places": "zenvio.places", "sim": "zenvio.sim", "sources": "zenvio.sources", "agent": "zenvio.agent",
           "hub": "zenvio.hub", "eval": "zenvio.eval", "cli": "zenvio.cli"}
OUTSIDE = ("bench", "tests", "examples")

GROUND = ("zenvio.sensors", "zenvio.config", "zenvio.lifecycle", "zenvio.trajectory_files", "zenvio.console")
# group -> what it may import besides itself. The most specific group of a module applies.
FLOORS: dict[str, tuple[str, ...]] = {
    "zenvio": (),                                   # the ground floor (zenvio/__init__ and GROUND)
    "zenvio.geometry": GROUND,
    "zenvio.protocol": GROUND,
    "zenvio.places": (*GROUND, "zenvio.geometry"),
    "zenvio.sim": (*GROUND, "zenvio.geometry", "zenvio.protocol"),
    # sensor sources (dataset folders; later MCAP and live streams): images, IMU, calibration
    "zenvio.sources": (*GROUND, "zenvio.geometry", "zenvio.protocol"),
    "zenvio.agent.estimator": (*GROUND, "zenvio.geometry"),
    # the image front-end: pixels in, the estimator's CameraFrame out
    "zenvio.agent.frontend": (*GROUND, "zenvio.geometry"),
    "zenvio.agent.variants": (*GROUND, "zenvio.agent.estimator"),
    "zenvio.agent.pipeline": (*GROUND, "zenvio.agent.variants"),
    # what an agent publishes: the one builder of each wire message, from the estimator's state
    "zenvio.agent.shares": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.agent.estimator"),
    "zenvio.agent.fusion": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.places",
                            "zenvio.agent.estimator", "zenvio.agent.variants", "zenvio.agent.pipeline",
                            "zenvio.agent.shares"),
    "zenvio.agent": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.places", "zenvio.agent",
                     "zenvio.sources"),
    # the agent process's CLI also runs the simulator as a live sensor source
    "zenvio.agent.node_cli": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.places", "zenvio.agent",
                              "zenvio.sim", "zenvio.sources"),
    "zenvio.hub": (),                               # the hub's own __init__
    "zenvio.hub.solver": (*GROUND, "zenvio.geometry"),
    "zenvio.hub.service": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.places", "zenvio.hub.solver"),
    # the batch merge job: the only part of the hub that runs the agent's estimator
    "zenvio.hub.batch": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.hub.solver",
                         "zenvio.agent.pipeline", "zenvio.agent.variants", "zenvio.agent.estimator"),
    # evaluation reads trajectories and ground truth (sim's truth types, datasets' ground
    # truth files), never estimators
    "zenvio.eval": (*GROUND, "zenvio.geometry", "zenvio.protocol", "zenvio.sim", "zenvio.sources"),
    "zenvio.cli": ("zenvio",),                      # the top floor: anything
}


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO)
    parts = list(rel.with_suffix("").parts)
    if parts[0] in FOLDERS:
        parts = FOLDERS[parts[0]].split(".") + parts[1:]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def group_of(module: str) -> str:
    """The floor a zenvio module (or a name in one) belongs to: the most specific group."""
    best = max((g for g in FLOORS if g != "zenvio" and (module == g or module.startswith(g + "."))),
               key=len, default=None)
    return best or "zenvio"  # the root package, the ground modules and names in them


def _within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def imported_modules(tree: ast.AST, module: str, is_package: bool):
    """(line, imported module) of every import in the tree, relative ones resolved."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield node.lineno, target
            # `from zenvio.hub import service` imports zenvio.hub.service
            for alias in node.names:
                yield node.lineno, f"{target}.{alias.name}"
        elif isinstance(node, ast.Call) and isinstance(node.func, (ast.Attribute, ast.Name)) \
                and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__") \
                and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            yield node.lineno, "importlib:" + node.args[0].value


def allowed(group: str, target: str) -> bool:
    """May a module of ``group`` import zenvio module (or name) ``target``?"""
    target_group = group_of(target)
    if target_group == group or group == "zenvio.cli" or target in ("zenvio", "zenvio.__version__"):
        return True
    return _within(target, FLOORS[group]) or _within(target_group, FLOORS[group])


def violations(module: str, source: str, is_package: bool = False, where: str = "") -> list[str]:
    """What ``module`` (with this source) imports against the floors."""
    where = where or module
    installed = module == "zenvio" or module.startswith("zenvio.")
    group = group_of(module) if installed else None
    out = []
    for line, target in imported_modules(ast.parse(source), module, is_package):
        if target.startswith("importlib:"):
            if target[10:].split(".")[0] in ("zenvio", *FOLDERS, *OUTSIDE):
                out.append(f"{where}:{line} loads {target[10:]!r} by a name string")
            continue
        top = target.split(".")[0]
        if top in FOLDERS or (installed and top in OUTSIDE):
            out.append(f"{where}:{line} imports {target} (use the zenvio namespace; bench/tests are not installed)")
        elif installed and top == "zenvio" and not allowed(group, target):
            what = "the ground floor imports nothing of zenvio's" if group == "zenvio" else f"{group} may not"
            out.append(f"{where}:{line}: {what}: {target}")
    return list(dict.fromkeys(out))


def _sources():
    for folder in (*FOLDERS, *OUTSIDE):
        for path in sorted((REPO / folder).rglob("*.py")):
            if not path.name.endswith("_pb2.py"):
                yield path


def test_every_module_keeps_to_its_floor():
    found = []
    for path in _sources():
        found += violations(module_name(path), path.read_text(), path.name == "__init__.py",
                            str(path.relative_to(REPO)))
    assert not found, "imports against the floors (ARCHITECTURE.md):\n" + "\n".join(found)


@pytest.mark.parametrize("module, source", [
    ("zenvio.agent.estimator.state", "from zenvio.hub.service.node import HubNode\n"),
    ("zenvio.agent.estimator.state", "def f():\n    import zenvio.hub\n"),          # function-local counts
    ("zenvio.agent.fusion.ci", "from zenvio.agent.node import AgentNode\n"),
    ("zenvio.hub.solver.cm", "from zenvio.agent.pipeline import run_agent\n"),
    ("zenvio.hub.service.node", "from zenvio.hub.batch.merge import prepare\n"),
    ("zenvio.eval.report", "from zenvio.agent.pipeline import AgentRun\n"),
    ("zenvio.protocol.codec", "from zenvio.cli.main import main\n"),
    ("zenvio.sensors", "from zenvio.geometry.so3 import skew\n"),                 # the ground imports nothing
    ("zenvio.places.database", "from ...cli import main\n"),                       # relative, resolved
    ("zenvio.hub.service.node", "import hub.store\n"),                             # a bare folder name
    ("tests.unit.test_x", "from agent.estimator import Estimator\n"),
    ("zenvio.cli.main", "import importlib\nimportlib.import_module('zenvio.sim.cli')\n"),
])
def test_a_forbidden_import_is_caught(module, source):
    assert violations(module, source), f"{module}: {source!r} should be refused"


@pytest.mark.parametrize("module, source", [
    ("zenvio.agent.estimator.state", "from zenvio.geometry.so3 import skew\nfrom zenvio.sensors import ImuNoise\n"),
    ("zenvio.hub.batch.recording_problem", "from zenvio.agent.pipeline import AgentPipeline\n"),
    ("zenvio.cli.demo", "from zenvio.hub.service.node import HubNode\n"),
    ("bench.merge_pair", "from zenvio.hub.batch.merge import prepare\n"),
])
def test_an_allowed_import_passes(module, source):
    assert violations(module, source) == []


def test_a_forbidden_import_written_into_the_tree_fails_the_scan():
    probe = REPO / "agent" / "estimator" / "_layering_probe_for_test.py"
    probe.write_text("from zenvio.hub.solver.problem import AgentMap\n")
    try:
        found = violations(module_name(probe), probe.read_text())
        assert found and "zenvio.agent.estimator may not: zenvio.hub.solver.problem" in found[0]
    finally:
        probe.unlink()


def test_every_folder_is_a_package_of_the_namespace():
    for folder in FOLDERS:
        for d in [REPO / folder, *(p.parent for p in (REPO / folder).rglob("*.py"))]:
            # find_packages (setup.py) installs only folders with an __init__.py
            assert (d / "__init__.py").is_file(), f"{d.relative_to(REPO)} has modules but no __init__.py"
    assert not (REPO / "zenvio").exists(), "a zenvio/ folder at the root would shadow the installed package"
