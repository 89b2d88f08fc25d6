"""The shared information (agent/fusion/exchange.py) survives the wire codec unchanged."""
from __future__ import annotations

import numpy as np

from zenvio.agent.estimator import state as sh
from zenvio.agent.fusion.exchange import make_share
from zenvio.protocol import codec


def _state():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(15, 15))
    st = sh.make_state(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                       A @ A.T * 1e-4 + 1e-6 * np.eye(15), np.eye(3), np.zeros(3), 0.0)
    for t in (0.1, 0.2, 0.3):
        st.imu.p_IinG = st.imu.p_IinG + np.array([0.1, 0.0, 0.0])
        sh.augment_clone_inplace(st, t)
    return st


def test_share_carries_window_clones_covariance_and_observations():
    st = _state()
    obs = {0.1: (np.array([4, 7]), np.array([[0.1, 0.2], [0.3, 0.4]])),
           0.3: (np.array([7]), np.array([[0.31, 0.41]])),
           0.05: (np.array([9]), np.array([[0.0, 0.0]]))}  # clone already gone: not shared
    share = make_share(2, 5, st, obs, None)
    assert share.summary.dim == share.summary.covariance.shape[0] == 15 + 18
    idx, xy = share.window_track(7)
    np.testing.assert_array_equal(idx, [0, 2])
    np.testing.assert_allclose(xy, [[0.3, 0.4], [0.31, 0.41]])
    assert len(share.window_track(9)[0]) == 0
    cols = st.cols([c.var for c in st.clone_list()])
    np.testing.assert_allclose(share.window.clone_covariance, st.P[np.ix_(cols, cols)])
    np.testing.assert_allclose(share.window.clone_p_IinG[:, 0], [0.1, 0.2, 0.3])

    for msg in (share.summary, share.window):
        back = codec.decode(codec.kind_of(msg), codec.encode(msg, cov_bits=64))
        if msg is share.window:
            np.testing.assert_array_equal(back.obs_track_ids, msg.obs_track_ids)
            np.testing.assert_array_equal(back.obs_clone, msg.obs_clone)
            np.testing.assert_allclose(back.clone_covariance, msg.clone_covariance, rtol=1e-6, atol=1e-12)
        else:
            np.testing.assert_allclose(back.covariance, msg.covariance, rtol=1e-6, atol=1e-12)
