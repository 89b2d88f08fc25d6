"""What an agent publishes (agent/shares.py): one builder per message, windows that neither
overlap nor leave a frame out, and shares that survive the wire codec unchanged."""
from __future__ import annotations

import numpy as np

from zenvio.agent.estimator import state as sh
from zenvio.agent.shares import WindowPublisher, WindowRecorder, make_share, new_clones_window, state_summary
from zenvio.protocol import codec
from zenvio.sensors import ImuData


def _imu(t0: float, t1: float) -> ImuData:
    t = np.linspace(t0, t1, 5)[1:]  # after the previous frame, up to and at this one
    return ImuData(t, np.tile([0.0, 0.0, 0.1], (4, 1)), np.tile([0.0, 0.0, 9.81], (4, 1)))


def _state():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(15, 15))
    return sh.make_state(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                         A @ A.T * 1e-4 + 1e-6 * np.eye(15), np.eye(3), np.zeros(3), 0.0)


def _frame(st, rec, t, ids, xy, num_clones=None, dt=0.1):
    st.t = t
    st.imu.p_IinG = st.imu.p_IinG + np.array([0.1, 0.0, 0.0])
    sh.augment_clone_inplace(st, t)
    if num_clones is not None and len(st.clones) > num_clones:  # as the estimator does
        sh.marginalize_inplace(st, next(iter(st.clones.values())).var)
    rec.record(st, ids, xy, _imu(t - dt, t))


def test_share_carries_window_clones_covariance_and_observations():
    st, rec = _state(), WindowRecorder()
    _frame(st, rec, 0.1, np.array([4, 7]), np.array([[0.1, 0.2], [0.3, 0.4]]))
    _frame(st, rec, 0.2, np.zeros(0, np.int64), np.zeros((0, 2)))
    _frame(st, rec, 0.3, np.array([7]), np.array([[0.31, 0.41]]))
    share = make_share(2, 5, st, rec, None)
    assert share.summary.dim == share.summary.covariance.shape[0] == 15 + 18
    idx, xy = share.window_track(7)
    np.testing.assert_array_equal(idx, [0, 2])
    np.testing.assert_allclose(xy, [[0.3, 0.4], [0.31, 0.41]])
    cols = st.cols([c.var for c in st.clone_list()])
    np.testing.assert_allclose(share.window.clone_covariance, sh.covariance(st)[np.ix_(cols, cols)])
    np.testing.assert_allclose(share.window.clone_p_IinG[:, 0], [0.1, 0.2, 0.3])
    assert len(share.window.imu_t) == 12  # every clone's IMU samples
    # the summary's clone block is the window's covariance (one builder, one meaning)
    np.testing.assert_array_equal(share.summary.covariance[15:, 15:], share.window.clone_covariance)
    for msg in (share.summary, share.window):
        back = codec.decode(codec.kind_of(msg), codec.encode(msg, cov_bits=64))
        if msg is share.window:
            np.testing.assert_array_equal(back.obs_track_ids, msg.obs_track_ids)
            np.testing.assert_array_equal(back.obs_clone, msg.obs_clone)
            np.testing.assert_allclose(back.clone_covariance, msg.clone_covariance, rtol=1e-6, atol=1e-12)
        else:
            np.testing.assert_allclose(back.covariance, msg.covariance, rtol=1e-6, atol=1e-12)


def test_windows_neither_overlap_nor_leave_a_frame_out():
    """A 20 Hz camera with 6 clones and windows every 1 s: the publisher sends a window before
    an unsent clone leaves, so the windows, in id order, hold every frame exactly once."""
    num_clones = 6
    st, rec, pub = _state(), WindowRecorder(), WindowPublisher("3", period_s=1.0)
    sent = []
    times = np.round(0.05 * np.arange(1, 61), 6)
    for k, t in enumerate(times):
        _frame(st, rec, float(t), np.array([k]), np.array([[0.01 * k, 0.0]]), num_clones, dt=0.05)
        if pub.due(st, num_clones, last=k == len(times) - 1):
            sent.append(pub.take(rec.window("3", pub.next_id, st)))
    assert [w.window_id for w in sent] == list(range(len(sent)))
    clone_t = np.concatenate([w.clone_t for w in sent])
    np.testing.assert_allclose(clone_t, times)  # every frame once, in order
    ids = np.concatenate([w.obs_track_ids for w in sent])
    np.testing.assert_array_equal(ids, np.arange(len(times)))
    imu_t = np.concatenate([w.imu_t for w in sent])
    assert np.all(np.diff(imu_t) > 0) and len(imu_t) == 4 * len(times)  # contiguous IMU, no sample twice
    for a, b in zip(sent, sent[1:]):
        assert b.t_start == a.t_end  # each window starts where the last one ended
    assert all(len(w.clone_t) <= num_clones for w in sent)


def test_a_cut_window_is_the_exact_marginal_of_its_clones():
    st, rec = _state(), WindowRecorder()
    for k, t in enumerate((0.1, 0.2, 0.3, 0.4)):
        _frame(st, rec, t, np.array([k, 10 + k]), np.array([[0.1 * k, 0.0], [0.0, 0.1 * k]]))
    full = rec.window("0", 0, st)
    part = new_clones_window(full, 0.2, 7)
    assert part.window_id == 7 and part.t_start == 0.2
    np.testing.assert_allclose(part.clone_t, [0.3, 0.4])
    c = st.cols([v.var for v in st.clone_list()[2:]])
    np.testing.assert_array_equal(part.clone_covariance, sh.covariance(st)[np.ix_(c, c)])
    np.testing.assert_array_equal(part.obs_clone, [0, 0, 1, 1])
    np.testing.assert_array_equal(part.obs_track_ids, [2, 12, 3, 13])
    assert np.all(part.imu_t > 0.2) and len(part.imu_t) == 8
    assert state_summary("0", 1, st).clone_t.tolist() == [0.1, 0.2, 0.3, 0.4]
