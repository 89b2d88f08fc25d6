"""zenvio's packaging beyond pyproject.toml: the folder → package map and the one compiled module.

The repository keeps its top-level folders (agent/, hub/, protocol/, …) and installs them as
one import package, ``zenvio`` (ARCHITECTURE.md "One namespace"): ``core/`` is the ``zenvio``
package itself (the ground floor) and every other folder below maps to ``zenvio.<folder>``.
No folder at the root is named ``zenvio``, so a root on ``sys.path`` (pytest, ``python -m``)
never shadows the installed package. ``bench/``, ``tests/`` and ``examples/`` are not installed.

protocol/_summary_fast.pyx: the StateSummary decoder's fast path (see its docstring).
`bash deploy/setup.sh` builds it; without it zenvio.protocol.codec falls back to the
pure-Python decoder (same results, slower).
"""
from pathlib import Path

import numpy
from Cython.Build import cythonize
from setuptools import Extension, find_packages, setup

ROOT = Path(__file__).resolve().parent
FOLDERS = {"zenvio": "core", "zenvio.agent": "agent", "zenvio.cli": "cli", "zenvio.eval": "eval",
           "zenvio.geometry": "geometry", "zenvio.hub": "hub", "zenvio.places": "places",
           "zenvio.protocol": "protocol", "zenvio.sim": "sim", "zenvio.sources": "sources"}


def packages() -> list[str]:
    """Every package under each mapped folder, named in the zenvio namespace."""
    out = []
    for name, folder in FOLDERS.items():
        out.append(name)
        if name != "zenvio":
            out += [f"{name}.{sub}" for sub in find_packages(str(ROOT / folder))]
    return out


setup(
    packages=packages(),
    package_dir=FOLDERS,
    package_data={"zenvio.sim": ["scenarios/*.toml"], "zenvio.protocol": ["proto/*.proto"]},
    ext_modules=cythonize(
        [Extension("zenvio.protocol._summary_fast", ["protocol/_summary_fast.pyx"],
                   include_dirs=[numpy.get_include()],
                   define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])],
        compiler_directives={"language_level": "3"}),
)
