"""The merged map of one connected component: every agent's keyframe poses and landmarks
in the component's root frame, the 4-dof transforms with their covariance.

This is what a merge produces for people and for agents (ARCHITECTURE.md "The merged
map"): a CM solve's maps placed by its transforms, or -- for the ``init`` grid -- the
single-map BLS estimates placed by the 4-dof initialization (CM paper §V-B). Pure numpy;
written to files by zenvio.hub.solver.map_files.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.geometry.align4dof import yaw_matrix
from zenvio.hub.solver.problem import TAU_DIM, AgentMap, CommonFeatures, Transforms, tau_columns


@dataclass
class AgentInMap:
    """One agent in a merged map: agent_id (the problem's integer id, or the wire id the hub
    names it by), t (K,) s on the map's
    clock, q_ItoRoot (K, 4) xyzw, p_IinRoot (K, 3) m; yaw_rad, t_AinRoot (3,) m: the 4-dof
    transform x_root = R_z(yaw) x_A + t; transform_cov (4, 4) over [yaw, t] or None (the
    root, or a transform whose covariance the solve does not give); points (F, 3) m: the
    map's landmarks this agent holds, in the root frame (``duplicate`` marks those a
    constraint made one with another agent's: ``unique_points`` leaves them out)."""

    agent_id: int | str
    t: np.ndarray
    q_ItoRoot: np.ndarray
    p_IinRoot: np.ndarray
    yaw_rad: float
    t_AinRoot: np.ndarray
    transform_cov: np.ndarray | None
    points: np.ndarray
    duplicate: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def unique_points(self) -> np.ndarray:
        """(F', 3) the points without the constrained duplicates."""
        return self.points[~self.duplicate] if len(self.duplicate) == len(self.points) else self.points


@dataclass
class MergedMap:
    """A component's merged map: agents (root first), how it was solved (method "cm" |
    "bls" | "init", grid "init" | "exact" | metres) and the solver's figures."""

    agents: list[AgentInMap]
    method: str
    grid: object
    stats: dict = field(default_factory=dict)

    @property
    def root(self) -> int | str:
        return self.agents[0].agent_id

    def agent(self, agent_id) -> AgentInMap:
        for a in self.agents:
            if str(a.agent_id) == str(agent_id):
                return a
        raise KeyError(f"agent {agent_id} is not in this merged map (agents {[a.agent_id for a in self.agents]})")

    def keyframe_positions(self) -> np.ndarray:
        """(sum K, 3) every agent's keyframe positions in the root frame, agents in order."""
        return np.concatenate([a.p_IinRoot for a in self.agents]) if self.agents else np.zeros((0, 3))


def merged_map(maps: list[AgentMap], tau: Transforms, common: CommonFeatures | None = None,
               tau_cov: np.ndarray | None = None, method: str = "cm", grid="exact",
               stats: dict | None = None) -> MergedMap:
    """The merged map of solved (or initial) component maps and their transforms.

    maps: the component's maps, root first (their agent_id fields are the ids written);
    tau: their 4-dof transforms into the root; common: the constraints of the solve (their
    duplicate features are marked, so a landmark the solve made one is written once);
    tau_cov: (4 (N-1), 4 (N-1)) covariance of x_tau in tau_columns order (App. C:
    Cov(tau) = (T22 T22ᵀ)⁻¹), or None.
    """
    col = tau_columns(tau)
    dup = [np.zeros(m.n_feat, bool) for m in maps]
    if common is not None and len(common):
        for j in range(len(maps)):
            dup[j][common.feat_b[common.agent_b == j]] = True
    out = []
    for j, m in enumerate(maps):
        Rz = yaw_matrix(float(tau.yaw[j]))
        R = Rz @ np.asarray(m.R_ItoG)
        cov = None
        if tau_cov is not None and col[j] >= 0:
            s = slice(int(col[j]), int(col[j]) + TAU_DIM)
            cov = np.array(tau_cov[s, s], float)
        out.append(AgentInMap(
            agent_id=int(m.agent_id), t=np.asarray(m.t_kf, float).copy(),
            q_ItoRoot=Rotation.from_matrix(R).as_quat(), p_IinRoot=tau.to_root(j, m.p_IinG),
            yaw_rad=float(tau.yaw[j]), t_AinRoot=np.asarray(tau.t[j], float).copy(), transform_cov=cov,
            points=tau.to_root(j, m.features_in_G()) if m.n_feat else np.zeros((0, 3)), duplicate=dup[j]))
    return MergedMap(out, method, grid, dict(stats or {}))


def single_agent_map(m: AgentMap, method: str = "single") -> MergedMap:
    """An agent in a component of its own: its single-map estimate in its own frame."""
    tau = Transforms(np.zeros(1), np.zeros((1, 3)), np.zeros(1, bool))
    return merged_map([m], tau, method=method, grid="init")
