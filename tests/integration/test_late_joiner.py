"""A late joiner learns from history it never heard live: dc-full-history with the hub.

bench/late_joiner.py runs it (real hub and agent processes over Zenoh; the late agent
starts only after the others have finished, so all it can use is what it fetches from
the hub) beside the reference (the same agent hearing every peer from the start, in
process) and indp-slam. Issue #7's bound: ATE with the hub at most 1.25x the reference.
"""
from __future__ import annotations

import pytest

from bench.late_joiner import run_late_joiner


@pytest.fixture(scope="module")
def late(tmp_path_factory):
    return run_late_joiner(tmp_path_factory.mktemp("late_joiner"), seed=1, duration_s=30.0, late_s=15.0)


@pytest.mark.timeout(600)
def test_late_joiner_uses_hub_history_and_is_nearly_as_good_as_hearing_everyone(late):
    c = late["counters"]
    # it fetched matched keyframes and windows from the hub and fused against them
    assert c.get("hub_history_keyframes_added", 0) > 0 and c.get("hub_history_window_clones_added", 0) > 0, c
    assert c.get("history_features", 0) > 0, c
    hub, ref, indp = late["hub"]["ate_pos_m"], late["ref"]["ate_pos_m"], late["indp"]["ate_pos_m"]
    print(f"late joiner ATE: with hub {hub:.4f} m, hearing everyone {ref:.4f} m, indp-slam {indp:.4f} m")
    assert hub <= 1.25 * ref, (hub, ref)
    assert hub < indp, (hub, indp)
    assert late["hub"]["nees_pos"] <= 3.0, late["hub"]["nees_pos"]  # consistent (raw 3-dof NEES)
