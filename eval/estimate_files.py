"""Estimates as files the field's tools open: one TUM file per agent (evo, OpenVINS'
ov_eval, plotting scripts), optionally OpenVINS' covariance file beside it, and the ground
truth they were judged against.

Layout of ``write_estimate_files(directory, ...)`` (a contract: scripts outside zenvio read
it; README "Using zenvio's outputs"):

- ``agent_<id>.tum``: exactly the 8 TUM columns ``timestamp tx ty tz qx qy qz qw`` (evo
  refuses more), the pose of the IMU body in the agent's estimation frame. When the run was
  judged, exactly the poses zenvio's own ATE is computed over (those with a ground-truth
  sample within ``max_dt``, zenvio.eval.metrics.associate); otherwise every estimate.
- ``agent_<id>_cov.txt`` (``with_cov``): the same poses with OpenVINS' 12 covariance columns
  (zenvio.trajectory_files.write_openvins; ``zenvio eval`` reads it for NEES).
- ``truth/agent_<id>.tum``: the ground truth in the same frame, when the source has one.

Times are on the source's clock: seconds since the epoch for datasets (their t0_ns), the
simulator's seconds for simulations. The agent id is the last number in every name.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from zenvio.eval.metrics import DEFAULT_MAX_DT, associate
from zenvio.trajectory_files import estimate_path, write_agent_estimates, write_tum


def write_estimate_files(directory: str | Path, agent_id, est, truth=None, t0_ns: int = 0,
                         with_cov: bool = False, max_dt: float = DEFAULT_MAX_DT) -> list[Path]:
    """Write one agent's estimate files (module docstring) into ``directory``.

    est: PoseEstimates (t (N,) s on the process clock, covariance (N, 6, 6)); truth:
    AgentTruth in the estimate's frame or None; t0_ns: the source clock at t = 0.
    -> the paths written. An agent that never estimated writes an empty-bodied TUM file
    (header only), so every agent of a run has its file.
    """
    t = np.asarray(est.t, dtype=float)
    keep = np.arange(len(t))
    if truth is not None and len(t):
        keep, _ = associate(t, truth.t, max_dt)
    offset = int(t0_ns) * 1e-9
    paths = write_agent_estimates(directory, agent_id, t[keep] + offset, np.asarray(est.p_IinG)[keep],
                                  np.asarray(est.q_ItoG)[keep],
                                  np.asarray(est.covariance)[keep] if with_cov else None)
    if truth is not None:
        paths.append(estimate_path(directory, agent_id, "truth"))
        write_tum(paths[-1], np.asarray(truth.t, dtype=float) + offset, truth.p_IinG, truth.q_ItoG)
    return paths


def add_estimates_args(parser, what: str = "every agent's") -> None:
    """``--estimates DIR`` and ``--estimates-cov`` (zenvio.eval.estimate_files' layout)."""
    parser.add_argument("--estimates", metavar="DIR",
                        help=f"write {what} estimate as DIR/agent_<id>.tum (TUM: evo, ov_eval), with the "
                             "ground truth judged against in DIR/truth/ (several seeds: DIR/seed_<s>/)")
    parser.add_argument("--estimates-cov", action="store_true",
                        help="with --estimates: also DIR/agent_<id>_cov.txt, the poses with OpenVINS' "
                             "covariance columns (zenvio eval reads them for NEES)")
