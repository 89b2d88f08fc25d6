"""The distribution installs one import package, ``zenvio``, and nothing else.

Builds the wheel as ``pip install .`` would (setup.py's folder map, the compiled decoder,
package data) and reads what it would put into site-packages.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    # from a copy of the tracked files: pip builds in the source tree (build/, *.egg-info)
    src = tmp_path_factory.mktemp("src")
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True).stdout
    for name in filter(None, files.decode().split("\0")):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(src)],
                   check=True, capture_output=True, timeout=600)
    (path,) = out.glob("zenvio-*.whl")
    return zipfile.ZipFile(path)


@pytest.mark.timeout(600)
def test_the_wheel_installs_one_top_level_package(wheel):
    names = wheel.namelist()
    info = next(n.split("/")[0] for n in names if n.endswith(".dist-info/RECORD"))
    assert wheel.read(f"{info}/top_level.txt").decode().split() == ["zenvio"]
    assert {n.split("/")[0] for n in names} == {"zenvio", info}
    # the ground floor is the package itself; every folder below maps under it
    for module in ("zenvio/__init__.py", "zenvio/sensors.py", "zenvio/config.py", "zenvio/lifecycle.py",
                   "zenvio/agent/estimator/state.py", "zenvio/hub/solver/cm.py", "zenvio/hub/service/node.py",
                   "zenvio/hub/batch/merge.py", "zenvio/cli/main.py", "zenvio/protocol/proto/messages.proto",
                   "zenvio/sim/scenarios/ar_table.toml"):
        assert module in names, module
    assert any(n.startswith("zenvio/protocol/_summary_fast") and n.endswith(".so") for n in names)
    assert not any(n.startswith(("zenvio/bench", "zenvio/tests", "bench/", "tests/")) for n in names)
    entry = wheel.read(f"{info}/entry_points.txt").decode()
    assert "zenvio = zenvio.cli.main:main" in entry
