"""ATE / RPE / NEES / alignment: against evo, brute force and Monte-Carlo bounds."""
from __future__ import annotations

import copy

import numpy as np
import pytest
from evo.core import metrics as em
from evo.core import sync
from evo.core.sync import matching_time_indices
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from zenvio.eval import metrics
from zenvio.eval.align import align_4dof, align_se3, yaw_matrix
from zenvio.eval.tum import read_tum
from zenvio.sensors import PoseEstimates
from zenvio.sim.types import AgentTruth


def _truth(t, p, q, agent_id=0):
    z = np.zeros((len(t), 3))
    return AgentTruth(agent_id, t, q, p, z, z.copy(), z.copy(), np.eye(4))


@pytest.fixture(scope="module")
def mh03(shared_data):
    t, p, q = read_tum(shared_data / "euroc" / "MH_03_medium.txt")
    return _truth(t[:8000], p[:8000], q[:8000])  # 40 s, ~40 m of a real flight


def _perturbed(truth, rng, every=4, jitter=4e-4, sigma_p=0.05, sigma_r=0.02):
    """Every ``every``-th truth pose, shifted/rotated globally and noised, with time jitter."""
    sel = np.arange(0, len(truth.t), every)
    R_off = Rotation.from_euler("zyx", [25.0, 3.0, -2.0], degrees=True)
    p = R_off.apply(truth.p_IinG[sel]) + [1.5, -0.7, 0.3] + rng.normal(0, sigma_p, (len(sel), 3))
    R = R_off * Rotation.from_rotvec(rng.normal(0, sigma_r, (len(sel), 3))) * Rotation.from_quat(truth.q_ItoG[sel])
    t = truth.t[sel] + rng.uniform(-jitter, jitter, len(sel))
    return PoseEstimates(t, R.as_quat(), p, np.full((len(sel), 6, 6), np.nan))


def _evo_ape(est, truth, align, max_diff):
    def traj(x):
        q = np.asarray(x.q_ItoG)
        return PoseTrajectory3D(positions_xyz=np.asarray(x.p_IinG),
                                orientations_quat_wxyz=q[:, [3, 0, 1, 2]], timestamps=np.asarray(x.t))

    ref, e = sync.associate_trajectories(traj(truth), traj(est), max_diff=max_diff)
    if align == "se3":
        e = copy.deepcopy(e)
        e.align(ref, correct_scale=False)
    out = {}
    for rel, key in ((em.PoseRelation.translation_part, "pos"), (em.PoseRelation.rotation_angle_deg, "rot")):
        ape = em.APE(rel)
        ape.process_data((ref, e))
        out[key] = ape.get_statistic(em.StatisticsType.rmse)
    out["n"] = ref.num_poses
    return out


@pytest.mark.parametrize("align", ["none", "se3"])
def test_ate_equals_evo_on_real_trajectory(mh03, align):
    est = _perturbed(mh03, np.random.default_rng(1))
    ours = metrics.ate(est, mh03, align=align, max_dt=1e-3)
    ref = _evo_ape(est, mh03, align, 1e-3)
    assert ours["n"] == ref["n"] == len(est.t)
    assert ours["ate_pos_m"] == pytest.approx(ref["pos"], abs=1e-9)
    assert ours["ate_rot_deg"] == pytest.approx(ref["rot"], abs=1e-9)
    if align == "none":
        assert ours["ate_pos_m"] > 1.0  # the global offset shows without alignment
    else:
        assert ours["ate_pos_m"] < 0.15  # ... and is removed by SE(3) alignment


def test_associate_matches_evo_including_gaps_and_ties():
    rng = np.random.default_rng(3)
    gt = np.sort(rng.uniform(0, 10, 400))
    gt = np.delete(gt, np.s_[100:140])  # a gap in the truth
    est = np.concatenate([rng.uniform(-0.1, 10.1, 300), gt[:20] + 0.0005, (gt[50:60] + gt[51:61]) / 2])
    est.sort()
    i_e, i_g = metrics.associate(est, gt, max_dt=0.01)
    r_e, r_g = matching_time_indices(est, gt, max_diff=0.01)
    assert len(i_e) > 100 and len(i_e) < len(est)
    np.testing.assert_array_equal(i_e, r_e)
    np.testing.assert_array_equal(i_g, r_g)


def test_align_se3_recovers_a_rigid_transform(mh03):
    R_true = Rotation.from_euler("zyx", [40.0, -10.0, 5.0], degrees=True).as_matrix()
    t_true = np.array([3.0, -1.0, 2.0])
    p = mh03.p_IinG[::20]
    R, t = align_se3(p, p @ R_true.T + t_true)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, t_true, atol=1e-9)


def test_align_4dof_matches_brute_force_yaw_search(mh03):
    rng = np.random.default_rng(7)
    p_gt = mh03.p_IinG[::5]
    yaw_true = np.radians(-117.3)
    p_est = (p_gt - [2.0, 1.0, -0.5]) @ yaw_matrix(-yaw_true).T + rng.normal(0, 0.03, p_gt.shape)

    def cost(yaw):  # translation by means, for each yaw
        R = yaw_matrix(yaw)
        t = p_gt.mean(0) - R @ p_est.mean(0)
        return np.sum((p_gt - (p_est @ R.T + t)) ** 2)

    grid = np.radians(np.arange(-180.0, 180.0, 0.05))
    best = grid[np.argmin([cost(y) for y in grid])]
    fine = best + np.radians(np.arange(-0.05, 0.05, 1e-4))
    best = fine[np.argmin([cost(y) for y in fine])]

    yaw, t = align_4dof(p_est, p_gt)
    assert abs(np.degrees(np.angle(np.exp(1j * (yaw - best))))) < 2e-4
    assert cost(yaw) <= cost(best) + 1e-9
    assert abs(np.degrees(yaw - yaw_true)) < 0.5
    np.testing.assert_allclose(t, p_gt.mean(0) - yaw_matrix(yaw) @ p_est.mean(0), atol=1e-12)
    # ate() with 4dof alignment reports the residual of that transform
    n = len(p_gt)
    q = mh03.q_ItoG[::5]
    est = PoseEstimates(mh03.t[::5], q, p_est, np.full((n, 6, 6), np.nan))
    a = metrics.ate(est, _truth(mh03.t[::5], p_gt, q), align="4dof")
    assert a["ate_pos_m"] == pytest.approx(np.sqrt(cost(yaw) / n), rel=1e-9)


def _random_spd(rng, n, scale):
    A = rng.normal(0, 1, (n, 6, 6)) * scale
    return A @ np.swapaxes(A, 1, 2) + 1e-4 * np.eye(6)


@pytest.mark.parametrize("cov_factor, expected", [(1.0, 3.0), (0.5, 6.0)])
def test_nees_is_3_for_consistent_errors_and_6_for_halved_covariance(mh03, cov_factor, expected):
    rng = np.random.default_rng(11)
    sel = np.arange(0, len(mh03.t), 2)
    n = len(sel)
    P = _random_spd(rng, n, 0.02)
    L = np.linalg.cholesky(P)
    err = np.einsum("kij,kj->ki", L, rng.normal(size=(n, 6)))  # [dtheta, dp] ~ N(0, P)
    # R_true = Exp(dtheta) R_est (LEFT convention)  =>  R_est = Exp(-dtheta) R_true
    R_est = Rotation.from_rotvec(-err[:, :3]) * Rotation.from_quat(mh03.q_ItoG[sel])
    est = PoseEstimates(mh03.t[sel], R_est.as_quat(), mh03.p_IinG[sel] - err[:, 3:], cov_factor * P)
    out = metrics.nees(est, mh03)
    lo, hi = chi2.ppf([0.0005, 0.9995], 3 * n) / n / cov_factor
    assert lo < out["nees_pos"] < hi, (out["nees_pos"], lo, hi)
    assert lo < out["nees_ori"] < hi, (out["nees_ori"], lo, hi)
    assert abs(out["nees_pos"] - expected) < 0.25
    assert out["nees_pos_t"].shape == (n,) and out["n"] == n


def test_nees_swapped_convention_is_detected(mh03):
    """A right-perturbed orientation error (R_est = R_true Exp(-dtheta)) must not pass as
    consistent when the covariance is global: the test above is sensitive to the side."""
    rng = np.random.default_rng(5)
    sel = np.arange(0, len(mh03.t), 4)
    n = len(sel)
    P = np.zeros((n, 6, 6))
    P[:, 0:3, 0:3] = np.diag([1e-6, 1e-6, 4e-2])  # yaw-only uncertainty in G
    P[:, 3:6, 3:6] = 1e-2 * np.eye(3)
    dth = np.zeros((n, 3))
    dth[:, 2] = rng.normal(0, 0.2, n)
    R_true = Rotation.from_quat(mh03.q_ItoG[sel])
    good = PoseEstimates(mh03.t[sel], (Rotation.from_rotvec(-dth) * R_true).as_quat(), mh03.p_IinG[sel], P)
    bad = PoseEstimates(mh03.t[sel], (R_true * Rotation.from_rotvec(-dth)).as_quat(), mh03.p_IinG[sel], P)
    assert metrics.nees(good, mh03)["nees_ori"] < 3.5
    assert metrics.nees(bad, mh03)["nees_ori"] > 30.0


def test_relative_pose_errors_equal_evo_rpe_on_the_same_pairs(mh03):
    """The per-pair error (angle and translation of (Q_k^-1 Q_j)^-1 (P_k^-1 P_j)) is evo's."""

    est = _perturbed(mh03, np.random.default_rng(2), every=8, jitter=0.0)
    i_e, i_g = metrics.associate(est.t, mh03.t)
    def traj(q, p, t):
        return PoseTrajectory3D(positions_xyz=p, orientations_quat_wxyz=q[:, [3, 0, 1, 2]], timestamps=t)
    ref = traj(mh03.q_ItoG[i_g], mh03.p_IinG[i_g], mh03.t[i_g])
    e = traj(est.q_ItoG[i_e], est.p_IinG[i_e], est.t[i_e])
    delta = 25
    k = np.arange(len(i_e) - delta)
    rot, pos = metrics.relative_pose_errors(Rotation.from_quat(est.q_ItoG[i_e]), est.p_IinG[i_e],
                                            Rotation.from_quat(mh03.q_ItoG[i_g]), mh03.p_IinG[i_g], k, k + delta)
    for rel, ours in ((em.PoseRelation.rotation_angle_deg, rot), (em.PoseRelation.translation_part, pos)):
        r = em.RPE(rel, delta=delta, delta_unit=em.Unit.frames, all_pairs=True)
        r.process_data((ref, e))
        np.testing.assert_allclose(ours, r.error, atol=1e-9, rtol=0)


def test_rpe_ignores_global_transform_and_measures_scale_drift(mh03):
    sel = np.arange(0, len(mh03.t), 10)
    R_off = Rotation.from_euler("z", 70, degrees=True)
    q = (R_off * Rotation.from_quat(mh03.q_ItoG[sel])).as_quat()
    p_rigid = R_off.apply(mh03.p_IinG[sel]) + [5.0, 5.0, 1.0]
    rigid = PoseEstimates(mh03.t[sel], q, p_rigid, np.full((len(sel), 6, 6), np.nan))
    segs = [2.0, 8.0]
    r = metrics.rpe(rigid, mh03, segs)
    assert set(r) == {"2", "8"}
    for v in r.values():
        assert v["n"] > 50 and v["pos_m"] < 1e-9 and v["rot_deg"] < 1e-6
    assert metrics.ate(rigid, mh03)["ate_pos_m"] > 1.0  # not a trivial estimate

    # 2 % scale error: each pair's relative position error is 2 % of its chord.
    s = 0.02
    scaled = PoseEstimates(mh03.t[sel], mh03.q_ItoG[sel], (1 + s) * mh03.p_IinG[sel],
                           np.full((len(sel), 6, 6), np.nan))
    r = metrics.rpe(scaled, mh03, [8.0])["8"]
    dist = metrics.cumulative_distance(mh03)[sel]
    p = mh03.p_IinG[sel]
    chords = []
    for k in range(len(sel)):  # brute-force pair search
        later = np.nonzero(dist - dist[k] >= 8.0)[0]
        if len(later):
            chords.append(np.linalg.norm(p[later[0]] - p[k]))
    assert r["n"] == len(chords)
    assert r["pos_m"] == pytest.approx(s * np.mean(chords), rel=1e-9)
    assert r["rot_deg"] < 1e-9


def test_default_segments_scale_with_path_and_are_nice():
    assert metrics.default_segments(147.0) == [15.0, 30.0, 40.0, 60.0, 80.0]
    assert metrics.default_segments(5.0) == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert metrics.default_segments(0.0) == []
    assert metrics.segment_key(2.5) == "2.5" and metrics.segment_key(40.0) == "40"


def test_path_length_and_unmatched_estimates(mh03):
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 2]], float)
    assert metrics.path_length(p) == pytest.approx(7.0)
    assert metrics.path_length(mh03) == pytest.approx(metrics.cumulative_distance(mh03)[-1])
    t = np.concatenate([mh03.t[:100], mh03.t[-1] + [5.0, 6.0]])  # two poses after the truth ends
    est = PoseEstimates(t, mh03.q_ItoG[:102], mh03.p_IinG[:102], np.full((102, 6, 6), np.nan))
    a = metrics.ate(est, mh03)
    assert a["n"] == 100 and a["n_unmatched"] == 2
    with pytest.raises(ValueError, match="within"):
        metrics.ate(PoseEstimates(t[-2:], mh03.q_ItoG[:2], mh03.p_IinG[:2], np.zeros((2, 6, 6))), mh03)
    with pytest.raises(ValueError, match="align"):
        metrics.ate(est, mh03, align="scaled")


def test_over_runs_averages_per_time_and_flags_overconfidence(mh03):
    n_runs, sel = 20, np.arange(0, 4000, 20)
    truth = _truth(mh03.t[:4000], mh03.p_IinG[:4000], mh03.q_ItoG[:4000])
    rng = np.random.default_rng(21)
    P = np.tile(np.diag([1e-4, 1e-4, 4e-4, 1e-2, 1e-2, 4e-2]), (len(sel), 1, 1))
    runs, runs_over = [], []
    for _ in range(n_runs):
        err = rng.normal(size=(len(sel), 6)) * np.sqrt(np.diagonal(P, axis1=1, axis2=2))
        R = Rotation.from_rotvec(-err[:, :3]) * Rotation.from_quat(truth.q_ItoG[sel])
        p = truth.p_IinG[sel] - err[:, 3:]
        runs.append((PoseEstimates(truth.t[sel], R.as_quat(), p, P), truth))
        runs_over.append((PoseEstimates(truth.t[sel], R.as_quat(), p, 0.5 * P), truth))
    s = metrics.over_runs(runs)
    assert len(s["t"]) == len(sel) and np.all(s["n_runs"] == n_runs)
    k = 17
    manual = np.sqrt(np.mean([np.sum((truth.p_IinG[sel[k]] - r[0].p_IinG[k]) ** 2) for r in runs]))
    assert s["rmse_pos_m"][k] == pytest.approx(manual, rel=1e-12)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n_runs) / n_runs
    inside = np.mean((s["nees_pos"] > lo) & (s["nees_pos"] < hi))
    assert inside > 0.88
    s_over = metrics.over_runs(runs_over)
    assert np.mean((s_over["nees_pos"] > lo) & (s_over["nees_pos"] < hi)) < 0.2


def test_nees_skips_singular_and_missing_covariances(mh03):
    sel = np.arange(0, 200, 10)
    n = len(sel)
    P = np.tile(0.01 * np.eye(6), (n, 1, 1))
    P[0] = 0.0        # the filter starts exactly at truth with a zero prior
    P[1] = np.nan     # no covariance for this pose
    p = mh03.p_IinG[sel] + 0.1
    est = PoseEstimates(mh03.t[sel], mh03.q_ItoG[sel], p, P)
    out = metrics.nees(est, mh03)
    assert out["n"] == n - 2
    assert np.isnan(out["nees_pos_t"][:2]).all()
    assert out["nees_pos"] == pytest.approx(3 * 0.01 / 0.01)  # e = 0.1 on each axis, var 0.01
