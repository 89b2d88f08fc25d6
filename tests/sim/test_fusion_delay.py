"""The in-process fleet models the network delay: shares arrive delay_frames later."""
from __future__ import annotations

import dataclasses

import pytest

from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


@pytest.fixture(scope="module")
def sensors():
    res = simulate(load_scenario("ar_table", duration_s=2.0), 0)
    return [dataclasses.replace(s, frames=s.frames[:12]) for s in res.sensors[:2]]


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_agents_see_the_others_state_delay_frames_late(sensors, delay):
    fleet = CooperativeFleet("dc-cmsckf", sensors, FusionOptions(delay_frames=delay), measure_bandwidth=True)
    runs = fleet.run()
    last = len(sensors[0].frames) - 1
    a0, a1 = fleet.agents
    # Agent 1 comes after agent 0 at equal times, so with no delay it sees agent 0's
    # share of the same frame; agent 0 always sees agent 1's of the previous frame or older.
    assert a1.latest[0].seq == last - delay
    assert a0.latest[1].seq == last - max(delay, 1)
    assert runs[0].counters["sent_bytes"] > 0 and runs[1].counters["received_bytes"] > 0


def test_own_frames_are_refused(sensors):
    own = [dataclasses.replace(s, frame_mode="own") for s in sensors]
    with pytest.raises(ValueError, match="shared"):
        CooperativeFleet("dc-cmsckf", own)
    with pytest.raises(ValueError, match="variant"):
        CooperativeFleet("dc-nothing", sensors)
