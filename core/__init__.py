"""zenvio: cooperative visual-inertial localization and mapping over Zenoh.

This package's own modules are the ground floor (ARCHITECTURE.md): sensor and calibration
types (``zenvio.sensors``), the typed-config checker (``zenvio.config``) and process
lifecycle (``zenvio.lifecycle``). They import nothing else of zenvio's; every subpackage
(``zenvio.agent``, ``zenvio.hub``, …) builds on them.
"""
from importlib import metadata

try:
    __version__ = metadata.version("zenvio")
except metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
