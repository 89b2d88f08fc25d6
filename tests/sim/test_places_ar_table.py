"""Inter-agent place matches on the simulated AR-table session, scored with ground truth.

Agent 0 queries its frames against keyframes (2 Hz) of agents 1 and 2 - the CI-VIO
§IV-C.2 lookup - plus injected mismatched keyframes (agent 1's descriptors and track
ids with shuffled keypoints). The test reads the simulator's truth to score the
accepted matches; places/ itself never sees it.

The built-in scenario tracks ~25 features per frame (CI-VIO Table I's per-update
count): two agents' frames then share at most ~9 landmarks, too few for any two-view
verification, so this test runs the frontend-like 150 tracked features per frame.
"""
from __future__ import annotations

import numpy as np
import pytest

from zenvio.geometry.camera import undistort
from zenvio.places import KeyframeDatabase, PlaceKeyframe, PlacesOptions, keyframe_from_frame

sim_simulate = pytest.importorskip("zenvio.sim.simulate")
from zenvio.sim.scenario import load_scenario  # noqa: E402

INJECTED_AGENT = 9


@pytest.fixture(scope="module")
def session():
    cfg = load_scenario("ar_table", duration_s=20.0, camera__max_features=150)
    return sim_simulate.simulate(cfg, 1)


def test_inter_agent_matches_are_right_and_injected_keyframes_rejected(session):
    res = session
    rng = np.random.default_rng(0)
    db = KeyframeDatabase(PlacesOptions())
    for k in (1, 2):
        cam = res.sensors[k].calibration.camera
        for j, frame in enumerate(res.sensors[k].frames):
            if j % 5 == 0:
                kf = keyframe_from_frame(k, j, frame, cam)
                db.add(kf)
                if k == 1 and j % 20 == 0:  # right descriptors, shuffled geometry
                    perm = rng.permutation(len(kf))
                    db.add(PlaceKeyframe(INJECTED_AGENT, j, kf.t, kf.xy_n[perm], kf.descriptors,
                                    kf.track_ids))
    q_agent = res.sensors[0]
    cam = q_agent.calibration.camera
    queries = accepted = false_kf = injected = pairs = wrong_pairs = 0
    for j in range(0, len(q_agent.frames), 2):
        frame = q_agent.frames[j]
        matches = db.query(undistort(cam, frame.uv), frame.descriptors, frame.track_ids,
                           exclude_agent=0, max_per_agent=1)
        queries += 1
        q_lm = dict(zip(frame.track_ids.tolist(), res.obs_landmark_ids[0][j].tolist()))
        for m in matches:
            accepted += 1
            if m.agent_id == INJECTED_AGENT:
                injected += 1
                false_kf += 1
                continue
            k_lm = dict(zip(m.keyframe.track_ids.tolist(),
                            res.obs_landmark_ids[m.agent_id][m.frame_id].tolist()))
            same = np.array([q_lm[a] == k_lm[b] for a, b in m.pairs.tolist()])
            pairs += len(same)
            wrong_pairs += int((~same).sum())
            false_kf += same.mean() < 0.5
    print(f"{queries} queries, {accepted} accepted ({false_kf} false, {injected} injected), "
          f"{pairs} pairs, {wrong_pairs} wrong ({100 * wrong_pairs / max(pairs, 1):.2f} %)")
    # The agents circle one table: most of agent 0's frames see what the others saw.
    assert accepted >= queries
    assert injected == 0
    assert false_kf / accepted <= 0.01
    assert wrong_pairs / pairs <= 0.01
