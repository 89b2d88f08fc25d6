"""Library code logs through ``logging``, never ``print`` (ARCHITECTURE.md "Conventions").

Held on the syntax tree of every installed module: a call to ``print`` (or to
``sys.stdout.write`` / ``sys.stderr.write``) is allowed only in the command-line modules
below, which talk to a person; progress goes through ``zenvio.console``.
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
LIBRARY_FOLDERS = ("core", "geometry", "protocol", "places", "sources", "sim", "agent", "hub", "eval", "cli")


def allowed(rel: str) -> bool:
    """The modules that may print: the commands (cli/*.py, */cli.py, the agent's CLI), the
    one-line errors of zenvio.lifecycle.dispatch, and the build-time protobuf generator."""
    parts = rel.split("/")
    return (parts[0] == "cli" or parts[-1] == "cli.py"
            or rel in ("agent/node_cli.py", "core/lifecycle.py", "protocol/generate.py"))


def prints(source: str) -> list[int]:
    """Lines calling print() or sys.stdout/sys.stderr.write()."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        is_print = isinstance(f, ast.Name) and f.id == "print"
        is_write = (isinstance(f, ast.Attribute) and f.attr == "write" and isinstance(f.value, ast.Attribute)
                    and f.value.attr in ("stdout", "stderr") and isinstance(f.value.value, ast.Name)
                    and f.value.value.id == "sys")
        if is_print or is_write:
            out.append(node.lineno)
    return out


def test_library_modules_do_not_print():
    found = []
    for folder in LIBRARY_FOLDERS:
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO).as_posix()
            if path.name.endswith("_pb2.py") or allowed(rel):
                continue
            found += [f"{rel}:{line}" for line in prints(path.read_text(encoding="utf-8"))]
    assert not found, "print in library code (log through logging; progress: zenvio.console):\n" + "\n".join(found)


def test_the_scan_sees_prints():
    assert prints("def f():\n    print('x')\n") == [2]
    assert prints("import sys\nsys.stderr.write('x')\n") == [2]
    assert prints("log.info('x')\nfh.write('x')\n") == []
    assert allowed("hub/service/cli.py") and allowed("cli/fleet.py") and allowed("agent/node_cli.py")
    assert not allowed("agent/node.py") and not allowed("hub/service/node.py")
