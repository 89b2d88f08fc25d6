"""A merge's outputs as a folder people open with the field's tools (README "Using zenvio's
outputs"):

    DIR/agent_<id>.tum        every agent's keyframe trajectory in its component's root frame
                              (TUM: ``t tx ty tz qx qy qz qw``; t on the source's clock)
    DIR/landmarks_<k>.ply     component k's landmarks in its root frame (binary PLY: x y z
                              float64, agent uint32)
    DIR/merge.json            the components (agent ids, root first), transforms with
                              covariance, the solver's figures
    DIR/merged_map.png        a top view of every component's merged map

Nothing else written here ends in ``.tum`` or ``.txt`` (tools glob for them). Files are
written to a temporary name and renamed, so a crash leaves no half-written file.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.spatial.transform import Rotation

from zenvio.hub.solver.merged_map import MergedMap
from zenvio.trajectory_files import write_tum

MERGE_JSON_SCHEMA = "zenvio.merge/1"


def write_ply(path: str | Path, points: np.ndarray, agent: np.ndarray) -> None:
    """Binary little-endian PLY of points (N, 3) m with an ``agent`` (N,) vertex property."""
    path = Path(path)
    pts = np.asarray(points, float).reshape(-1, 3)
    rec = np.zeros(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("agent", "<u4")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["agent"] = np.asarray(agent, np.uint32).reshape(-1)
    header = ("ply\nformat binary_little_endian 1.0\ncomment zenvio merged-map landmarks (root frame, m)\n"
              f"element vertex {len(pts)}\nproperty double x\nproperty double y\nproperty double z\n"
              "property uint agent\nend_header\n")
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
    os.replace(tmp, path)


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3), agent (N,)) of a PLY written by ``write_ply``."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(next(ln.split()[2] for ln in data[:end].decode("ascii").splitlines() if ln.startswith("element vertex")))
    rec = np.frombuffer(data[end:], dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("agent", "<u4")], count=n)
    return np.column_stack([rec["x"], rec["y"], rec["z"]]), rec["agent"].astype(int)


def _transform_entry(a) -> dict:
    return {"agent": a.agent_id, "yaw_rad": a.yaw_rad,
            "q_AtoRoot_xyzw": Rotation.from_euler("z", a.yaw_rad).as_quat().tolist(),
            "t_AinRoot_m": a.t_AinRoot.tolist(),
            "covariance_yaw_t": None if a.transform_cov is None else a.transform_cov.tolist()}


def plot_merged_maps(path: str | Path, maps: list[MergedMap]) -> None:
    """Top view (x, y in each root frame) of every component: trajectories and landmarks."""
    n = max(1, len(maps))
    fig = Figure(figsize=(6.0 * n, 5.5))
    FigureCanvasAgg(fig)
    cmap = colormaps["tab10"]
    for k, mm in enumerate(maps):
        ax = fig.add_subplot(1, n, k + 1)
        for i, a in enumerate(mm.agents):
            lm = a.unique_points()
            if len(lm):
                ax.scatter(lm[:, 0], lm[:, 1], s=1.0, color=cmap(i % 10), alpha=0.25, linewidths=0)
            ax.plot(a.p_IinRoot[:, 0], a.p_IinRoot[:, 1], "-", color=cmap(i % 10), lw=1.2, label=f"agent {a.agent_id}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"component {k}: root agent {mm.root}, {mm.method} grid {mm.grid}", fontsize=9)
        ax.legend(fontsize=7, loc="best")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.name + ".part.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def write_merge_outputs(out_dir: str | Path, maps: list[MergedMap], summary: dict, t0_s: float = 0.0) -> dict:
    """Write the folder (module doc) for the components' merged maps; summary: JSON-able
    figures (solves, initialization, budget, source) that merge.json carries beside the
    components; t0_s: added to every map time (the source clock at the map's t = 0).
    -> merge.json's content."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    comps = []
    for k, mm in enumerate(maps):
        files = {}
        for a in mm.agents:
            name = f"agent_{a.agent_id}.tum"
            tmp = out / f"agent_{a.agent_id}.tum.part"
            write_tum(tmp, a.t + t0_s, a.p_IinRoot, a.q_ItoRoot)
            os.replace(tmp, out / name)
            files[str(a.agent_id)] = name
        pts = [a.unique_points() for a in mm.agents]
        ids = [np.full(len(p), a.agent_id) for p, a in zip(pts, mm.agents)]
        ply = f"landmarks_{k}.ply"
        write_ply(out / ply, np.concatenate(pts) if pts else np.zeros((0, 3)),
                  np.concatenate(ids) if ids else np.zeros(0))
        comps.append({
            "agents": [a.agent_id for a in mm.agents], "root": mm.root, "method": mm.method, "grid": mm.grid,
            "frame": f"agent {mm.root}'s own frame (gravity-aligned; x_root = R_z(yaw) x_agent + t)",
            "keyframes": {str(a.agent_id): int(len(a.t)) for a in mm.agents},
            "landmarks": int(sum(len(p) for p in pts)),
            "transforms": [_transform_entry(a) for a in mm.agents],
            "trajectories": files, "landmarks_file": ply, "stats": mm.stats,
        })
    doc = {"schema": MERGE_JSON_SCHEMA, "t0_s": t0_s, "components": comps, **summary}
    tmp = out / "merge.json.part"
    with open(tmp, "w") as fh:
        json.dump(doc, fh, indent=1, default=float)
    os.replace(tmp, out / "merge.json")
    plot_merged_maps(out / "merged_map.png", maps)
    return doc
