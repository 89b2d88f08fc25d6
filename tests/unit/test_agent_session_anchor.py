"""An agent places its own-frame pose on the hub's merged map through its session anchor
(MergeResult.anchors, schema 5): of its own epoch only, and the report says so."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.agent.node import AgentNode, NodeOptions
from zenvio.protocol import messages
from zenvio.protocol.zenoh_config import ZenohOptions


def _merge(agent_id: str, epoch: int, yaw: float, t: np.ndarray) -> messages.MergeResult:
    q = Rotation.from_euler("z", yaw).as_quat()
    tr = messages.AgentTransform(agent_id, q, t, np.eye(6) * 1e-4)
    an = messages.SessionAnchor(agent_id, 9.5, q, t + np.array([0.01, 0.0, 0.0]), np.eye(6) * 4e-6, epoch)
    return messages.MergeResult("hub", 7, 10.0, "0", [tr], iterations=3, anchors=[an])


def test_session_pose_applies_this_runs_anchor_and_ignores_another_epochs():
    node = AgentNode(NodeOptions(agent_id="2"), ZenohOptions())
    assert node.session_anchor() is None and node.session_pose(np.array([0, 0, 0, 1.0]), np.zeros(3)) is None
    q0, p0 = Rotation.from_euler("z", 0.3).as_quat(), np.array([1.0, 2.0, 0.5])
    node.last_pose = (10.0, q0, p0)
    node.last_merge = _merge("2", node.epoch + 1, 0.5, np.array([3.0, -1.0, 0.0]))  # another run's anchor
    assert node.session_anchor() is None and "session" not in node.merge_report()
    node.last_merge = _merge("2", node.epoch, 0.5, np.array([3.0, -1.0, 0.0]))
    q, p = node.session_pose(q0, p0)
    R = Rotation.from_euler("z", 0.5)
    np.testing.assert_allclose(p, R.apply(p0) + [3.01, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q).as_euler("zyx")[0], 0.8, atol=1e-12)
    rep = node.merge_report()
    assert rep["merged"] and rep["session"]["t_anchor"] == 9.5
    np.testing.assert_allclose(rep["session"]["p_IinSession"], p)
    np.testing.assert_allclose(rep["session"]["std"], [2e-3] * 6)
