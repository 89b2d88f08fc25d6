"""Trajectory files: TUM (``timestamp tx ty tz qx qy qz qw`` per line), and EuRoC ASL
ground-truth CSV (``#timestamp [ns], px, py, pz, qw, qx, qy, qz, ...``) for reading.

Lines starting with ``#`` and blank lines are skipped; columns may be separated by
spaces, tabs or commas; extra columns after the eighth (covariances, as in the
OpenVINS trajectory files) are ignored. Quaternions are Hamilton xyzw of ``R_ItoG``
(the pose of the body in the world), as scipy ``Rotation.from_quat``.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

_SPLIT = re.compile(r"[\s,]+")
_QUAT_NORM_TOL = 1e-2  # a quaternion this far from unit length is a wrong file, not rounding


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM file -> (t (N,) s, p (N, 3) m, q_xyzw (N, 4) unit).

    Raises FileNotFoundError if missing, ValueError naming file and line for a row
    with fewer than 8 numbers, a non-finite value, a zero or far-from-unit quaternion,
    a time not strictly after the previous row's, or a file with no poses.
    """
    return _read(path, "tum")


def read_euroc_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read EuRoC ASL ground truth ``#timestamp [ns], px, py, pz, qw, qx, qy, qz, ...``
    -> (t (N,) s, p (N, 3), q_xyzw (N, 4)); same checks and errors as ``read_tum``."""
    return _read(path, "euroc")


def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``.csv`` file is read as EuRoC ASL ground truth, anything else as TUM."""
    return read_euroc_csv(path) if Path(path).suffix.lower() == ".csv" else read_tum(path)


def _read(path, fmt: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    path = Path(path)
    columns = ("'timestamp tx ty tz qx qy qz qw'" if fmt == "tum"
               else "'timestamp[ns],px,py,pz,qw,qx,qy,qz'")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    rows: list[list[float]] = []
    prev_t = -np.inf
    prev_line = 0
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = [f for f in _SPLIT.split(s) if f]
            if len(fields) < 8:
                raise ValueError(f"{path}:{lineno}: expected 8 columns {columns}, got {len(fields)}")
            try:
                vals = [float(f) for f in fields[:8]]
                if fmt == "euroc":  # ns integer stamps, quaternion w first
                    vals = [int(fields[0]) * 1e-9, *vals[1:4], *vals[5:8], vals[4]]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: non-numeric value in {s[:80]!r}") from None
            if not all(np.isfinite(vals)):
                raise ValueError(f"{path}:{lineno}: non-finite value (nan/inf)")
            qn = float(np.linalg.norm(vals[4:8]))
            if abs(qn - 1.0) > _QUAT_NORM_TOL:
                raise ValueError(
                    f"{path}:{lineno}: quaternion (qx qy qz qw) has norm {qn:.4g}, expected 1")
            if vals[0] <= prev_t:
                raise ValueError(
                    f"{path}:{lineno}: timestamp {vals[0]!r} is not after line {prev_line}'s "
                    f"{prev_t!r} (rows must be sorted by strictly increasing time)")
            prev_t, prev_line = vals[0], lineno
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no poses (empty file or only comments)")
    a = np.asarray(rows, dtype=float)
    q = a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1, keepdims=True)
    return a[:, 0].copy(), a[:, 1:4].copy(), q


def write_tum(path: str | Path, t: np.ndarray, p: np.ndarray, q: np.ndarray) -> None:
    """Write t (N,) s, p (N, 3) m, q (N, 4) xyzw as a TUM file (with a header comment).

    Times are written with 9 decimals (ns), positions and quaternions with 9.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    if not (len(t) == len(p) == len(q)):
        raise ValueError(f"write_tum: lengths differ: t {len(t)}, p {len(p)}, q {len(q)}")
    data = np.column_stack([t, p, q])
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, data, fmt="%.9f", delimiter=" ",
               header="timestamp tx ty tz qx qy qz qw", comments="# ")
