"""Ground-truth types. Only ``sim/`` and ``eval/`` may use them (ARCHITECTURE.md)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class AgentTruth:
    """True IMU-frame trajectory of one agent, in the agent's estimation frame.

    t (N,) s, q_ItoG (N, 4) xyzw, p_IinG (N, 3), v_IinG (N, 3), bg (N, 3), ba (N, 3).
    In frames = "own" mode these are already mapped into the agent's own frame.
    ``T_ownToWorld`` (4, 4) maps the agent's frame into the world frame (identity in
    "shared" mode).
    """

    agent_id: int
    t: np.ndarray
    q_ItoG: np.ndarray
    p_IinG: np.ndarray
    v_IinG: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    T_ownToWorld: np.ndarray


@dataclass
class Landmarks:
    """World landmarks: ids (L,) int64, p_FinW (L, 3) m, in the world frame."""

    ids: np.ndarray
    p_FinW: np.ndarray
