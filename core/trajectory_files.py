"""Trajectory files: TUM (``timestamp tx ty tz qx qy qz qw`` per line), the same with
OpenVINS' 12 covariance columns, and EuRoC ASL ground-truth CSV (``#timestamp [ns], px,
py, pz, qw, qx, qy, qz, ...``) for reading.

On the ground floor (ARCHITECTURE.md "Floors") because the agent process writes them as
well as the evaluation. Lines starting with ``#`` and blank lines are skipped; columns may
be separated by spaces, tabs or commas; ``read_tum`` ignores columns after the eighth.
Quaternions are Hamilton xyzw of ``R_ItoG`` (the pose of the body in the world), as scipy
``Rotation.from_quat``.

The OpenVINS format (ov_eval's ``Loader::load_data``): ``timestamp tx ty tz qx qy qz qw
Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 Pt11 Pt12 Pt13 Pt22 Pt23 Pt33``, the upper triangles of the
orientation and position covariances. Its orientation error is the body-frame one
(ov_eval ``calculate_nees``: ``e = -Log(R_GtoI_true R_GtoI_est^T) = Log(R_est^T R_true)``
with R = R_ItoG), while zenvio's is the global one ``e = Log(R_true R_est^T)``
(zenvio.sensors): to first order ``e_global = R_est e_body``, so the files hold
``P_body = R_est^T P_global R_est`` and reading turns it back.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_SPLIT = re.compile(r"[\s,]+")
_QUAT_NORM_TOL = 1e-2  # a quaternion this far from unit length is a wrong file, not rounding
TUM_HEADER = "timestamp tx ty tz qx qy qz qw"
OPENVINS_HEADER = TUM_HEADER + " Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 Pt11 Pt12 Pt13 Pt22 Pt23 Pt33"
_UPPER = np.triu_indices(3)  # row-major upper triangle: 11 12 13 22 23 33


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


def read_openvins(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a TUM file with OpenVINS' covariance columns -> (t (N,), p (N, 3), q_xyzw (N, 4),
    covariance (N, 6, 6) ordered [dtheta, dp] in zenvio's global convention, zero between
    orientation and position, or None when the file has only the 8 TUM columns).

    Same checks as ``read_tum``; a file mixing 8- and 20-column rows, or a row with a
    covariance that is not positive semi-definite, raises ValueError naming the line.
    """
    t, p, q, rows = _read(path, "openvins")
    if rows is None:
        return t, p, q, None
    cov = np.zeros((len(t), 6, 6))
    for block, first in ((0, 8), (3, 14)):
        P = np.zeros((len(t), 3, 3))
        P[:, _UPPER[0], _UPPER[1]] = rows[:, first:first + 6]
        P[:, _UPPER[1], _UPPER[0]] = rows[:, first:first + 6]
        cov[:, block:block + 3, block:block + 3] = P
    R = Rotation.from_quat(q).as_matrix()
    cov[:, :3, :3] = R @ cov[:, :3, :3] @ np.swapaxes(R, 1, 2)
    return t, p, q, cov


def _read(path, fmt: str):
    path = Path(path)
    columns = ("'timestamp tx ty tz qx qy qz qw'" if fmt == "tum"
               else "'timestamp[ns],px,py,pz,qw,qx,qy,qz'")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    rows: list[list[float]] = []
    width = 0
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
            n_cols = 8
            if fmt == "openvins":
                n_cols = 20 if len(fields) >= 20 else 8
                width = width or n_cols
                if n_cols != width:
                    raise ValueError(f"{path}:{lineno}: {len(fields)} columns after rows of {width} "
                                     f"(expected '{OPENVINS_HEADER}' or its first 8 on every row)")
            try:
                vals = [float(f) for f in fields[:n_cols]]
                if fmt == "euroc":  # ns integer stamps, quaternion w first
                    vals = [int(fields[0]) * 1e-9, *vals[1:4], *vals[5:8], vals[4]]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: non-numeric value in {s[:80]!r}") from None
            if not all(np.isfinite(vals)):
                raise ValueError(f"{path}:{lineno}: non-finite value (nan/inf)")
            if n_cols == 20:
                for first, what in ((8, "orientation"), (14, "position")):
                    P = np.zeros((3, 3))
                    P[_UPPER] = vals[first:first + 6]
                    P = P + np.triu(P, 1).T
                    if np.linalg.eigvalsh(P)[0] < -1e-12 * max(1.0, float(np.abs(P).max())):
                        raise ValueError(f"{path}:{lineno}: the {what} covariance is not positive semi-definite")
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
    if fmt == "openvins":
        return a[:, 0].copy(), a[:, 1:4].copy(), q, (a if width == 20 else None)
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
    np.savetxt(path, data, fmt="%.9f", delimiter=" ", header=TUM_HEADER, comments="# ")


def write_openvins(path: str | Path, t: np.ndarray, p: np.ndarray, q: np.ndarray, covariance: np.ndarray) -> None:
    """Write poses with their covariance (N, 6, 6) [dtheta, dp], zenvio's global convention,
    as OpenVINS' 20-column file (orientation block turned into the body frame, see the
    module docstring). Covariances are written with 12 significant digits."""
    t = np.asarray(t, dtype=float).reshape(-1)
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    cov = np.asarray(covariance, dtype=float)
    if not (len(t) == len(p) == len(q) == len(cov)) or cov.shape[1:] != (6, 6):
        raise ValueError(f"write_openvins: t {len(t)}, p {len(p)}, q {len(q)}, covariance {cov.shape}: "
                         "expected N of each and (N, 6, 6)")
    R = Rotation.from_quat(q).as_matrix()
    P_ori = np.swapaxes(R, 1, 2) @ cov[:, :3, :3] @ R
    P_pos = cov[:, 3:, 3:]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with Path(path).open("w", encoding="utf-8") as fh:
        fh.write(f"# {OPENVINS_HEADER}\n")
        for k in range(len(t)):
            pose = " ".join(f"{v:.9f}" for v in (t[k], *p[k], *q[k]))
            covs = " ".join(f"{v:.12g}" for v in (*P_ori[k][_UPPER], *P_pos[k][_UPPER]))
            fh.write(f"{pose} {covs}\n")


def estimate_path(directory: str | Path, agent_id, kind: str = "tum") -> Path:
    """Where agent ``agent_id``'s file of ``kind`` lies in an estimates folder (the layout of
    zenvio.eval.estimate_files, which `zenvio run/fleet/agent --estimates DIR` write): "tum"
    (the estimate), "cov" (with OpenVINS' covariance columns) or "truth"."""
    directory = Path(directory)
    return {"tum": directory / f"agent_{agent_id}.tum", "cov": directory / f"agent_{agent_id}_cov.txt",
            "truth": directory / "truth" / f"agent_{agent_id}.tum"}[kind]


def write_agent_estimates(directory: str | Path, agent_id, t: np.ndarray, p: np.ndarray, q: np.ndarray,
                          covariance: np.ndarray | None = None) -> list[Path]:
    """One agent's poses into an estimates folder (``estimate_path``): ``agent_<id>.tum`` and,
    given the covariance (N, 6, 6), ``agent_<id>_cov.txt``; t (N,) s on the source's clock.
    -> the paths written."""
    paths = [estimate_path(directory, agent_id)]
    write_tum(paths[0], t, p, q)
    if covariance is not None:
        paths.append(estimate_path(directory, agent_id, "cov"))
        write_openvins(paths[1], t, p, q, covariance)
    return paths
