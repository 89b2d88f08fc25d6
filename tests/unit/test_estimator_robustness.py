"""Robustness on the inline world: outliers gated, a 2 s feature blackout bridged."""
from __future__ import annotations

import numpy as np

from tests.unit.test_estimator_world import errors, make_world, run


def _ate(w, poses, t_from=0.0, t_to=np.inf):
    e = [x for (x, pz) in zip(errors(w, poses), poses) if t_from <= pz[0] <= t_to]
    return float(np.sqrt(np.mean([np.sum(x[1] ** 2) for x in e])))


def test_five_percent_outliers_are_gated_without_divergence():
    clean = make_world(duration=15.0, seed=7)
    dirty = make_world(duration=15.0, seed=7, outlier_frac=0.05)
    _, p_clean, _ = run(clean, "indp-slam")
    out, p_dirty, _ = run(dirty, "indp-slam")
    a_clean, a_dirty = _ate(clean, p_clean), _ate(dirty, p_dirty)
    assert a_dirty < 2.0 * a_clean + 0.02
    # The outliers were caught (observation gate or feature chi2), not silently absorbed.
    caught = sum(o.outlier_observations + o.rejected_chi2 for o in out)
    n_obs = sum(len(f.track_ids) for f in dirty.sensors.frames)
    assert caught > 0.5 * 0.05 * n_obs * 0.5
    # Most features stay usable: single bad observations are dropped, not whole tracks.
    out_clean, _, _ = run(clean, "indp-slam")
    assert sum(o.msckf_used for o in out) > 0.8 * sum(o.msckf_used for o in out_clean)


def test_two_second_blackout_is_bridged_and_tracking_recovers():
    w = make_world(duration=16.0, seed=8, blackout=(6.0, 8.0))
    out, poses, est = run(w, "indp-slam")
    during = [o for o in out if 6.05 < o.t < 8.0]
    after = [o for o in out if o.t > 9.5]
    assert all(o.msckf_used == 0 for o in during)
    assert sum(o.msckf_used for o in after) > 20          # tracking resumed
    assert est.pose()[3][3, 3] < 1.0                          # covariance stayed sane
    # Error after recovery stays bounded (propagation bridged the gap without divergence).
    assert _ate(w, poses, 12.0) < 0.5
    # And the covariance grew during the blackout (honest about dead reckoning).
    sig = {round(p[0], 1): np.sqrt(np.trace(p[3][3:, 3:])) for p in poses}
    assert sig[7.9] > 1.5 * sig[5.9]
