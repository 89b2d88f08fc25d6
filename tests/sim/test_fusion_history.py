"""dc-full-history (CI-VIO §IV-F) against dc-full-window where agents revisit what the
others saw earlier: the AR-table users circle the table at different radii and speeds,
so each passes viewpoints another one had seconds before, outside that one's live
window; loop closures to the others' stored windows must make them more accurate, and
stay consistent. (Staggered starts are no better a check here: in frames = "shared" a
late starter begins at the true pose, more accurate than the others' drifted past.)

One seed, 24 s, 150 tracked features (as tests/sim/test_fusion_ar_table.py). The
history run also receives injected mismatched historical keyframes (real keyframes of
the others with permuted track ids, through the public add_history_keyframe): the
geometry verifies, so the joint chi-square gate must reject the wrong loop closures.
Truth (landmark ids) is read only here, to score the links.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.eval.metrics import ate, nees
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

SEED = 0
DURATION_S = 24.0


def _injector(fleet, rng):
    """Every 20th keyframe a sender shares also reaches each recipient's history database
    as a wrong copy (permuted track ids, a fresh frame id)."""

    def tamper(share, recipient):
        kf = share.keyframe
        if kf is not None and share.seq % 20 == 10:
            bad = dataclasses.replace(kf, frame_id=10**6 + kf.frame_id, track_ids=rng.permutation(kf.track_ids))
            agent = next(a for a in fleet.agents if a.agent_id == recipient)
            agent.add_history_keyframe(bad)
        return share

    return tamper


@pytest.fixture(scope="module")
def runs():
    res = simulate(load_scenario("ar_table", duration_s=DURATION_S, camera__max_features=150), SEED)
    window = CooperativeFleet("dc-full-window", res.sensors, FusionOptions())
    win_runs = window.run()
    hist = CooperativeFleet("dc-full-history", res.sensors, FusionOptions())
    hist.tamper = _injector(hist, np.random.default_rng(SEED))
    hist_runs = hist.run()
    return res, window, win_runs, hist, hist_runs


def _ate(run_list, res):
    return np.array([ate(r.estimates, res.truth[k])["ate_pos_m"] for k, r in enumerate(run_list)])


def test_history_beats_window_and_stays_consistent(runs):
    res, _, win_runs, hist, hist_runs = runs
    a_win, a_hist = _ate(win_runs, res), _ate(hist_runs, res)
    n = np.array([[nees(r.estimates, res.truth[k])[key] for key in ("nees_pos", "nees_ori")]
                  for k, r in enumerate(hist_runs)])
    loops = [ag.counters["history_features"] for ag in hist.agents]
    print(f"ATE pos per agent: window {np.round(a_win, 4)}, history {np.round(a_hist, 4)}; "
          f"NEES {np.round(n, 2).tolist()}; history features {loops}")
    assert all(c > 0 for c in loops)           # every agent closes loops to the others' past
    assert a_hist.mean() < 0.9 * a_win.mean()
    assert np.all(np.isfinite(n)) and n[:, 0].mean() <= 3.0 and n[:, 1].mean() <= 3.0


def test_wrong_loop_closures_are_rejected(runs):
    res, _, _, hist, _ = runs
    lm = res.track_landmarks()
    fused = wrong = cand_wrong = cand_wrong_rejected = 0
    for k, agent in enumerate(hist.agents):
        for mine, a, theirs in agent.used_history_pairs:
            fused += 1
            wrong += lm[k][mine] != lm[a][theirs]
        for mine, _, hlinks, c2, dof in agent.gate_log_history:
            if any(lm[k][mine] != lm[a][t] for a, t in hlinks.items()):
                cand_wrong += 1
                cand_wrong_rejected += not c2 <= agent._gate_threshold(dof)
    print(f"history links fused {fused}, wrong {wrong}; wrong candidates {cand_wrong}, rejected {cand_wrong_rejected}")
    assert fused >= 200
    assert wrong / fused <= 0.01
    assert cand_wrong >= 10                          # the injected keyframes did create wrong links ...
    assert cand_wrong_rejected / cand_wrong >= 0.95  # ... which the gate threw out
