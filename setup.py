"""Builds zenvio's one compiled module (everything else is in pyproject.toml).

protocol/_summary_fast.pyx: the StateSummary decoder's fast path (see its docstring).
`bash deploy/setup.sh` builds it in place; without it protocol.codec falls back to the
pure-Python decoder (same results, slower).
"""
import numpy
from Cython.Build import cythonize
from setuptools import Extension, setup

setup(ext_modules=cythonize(
    [Extension("protocol._summary_fast", ["protocol/_summary_fast.pyx"], include_dirs=[numpy.get_include()],
               define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])],
    compiler_directives={"language_level": "3"}))
