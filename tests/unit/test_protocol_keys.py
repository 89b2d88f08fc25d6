"""Key expressions: one table, validated names, parse inverts build."""
from __future__ import annotations

import pytest
import zenoh

from zenvio.protocol import keys


def test_key_table_matches_design():
    assert keys.agent_key("lab", "a1", "state") == "zv/lab/agent/a1/state"
    assert keys.agent_key("lab", "a1", "keyframe") == "zv/lab/agent/a1/keyframe"
    assert keys.agent_key("lab", "a1", "window") == "zv/lab/agent/a1/window"
    assert keys.agent_history_key("lab", "a1") == "zv/lab/agent/a1/history"
    assert keys.hub_key("lab", "merge") == "zv/lab/hub/merge"
    assert keys.hub_key("lab", "history") == "zv/lab/hub/history"
    assert keys.alive_key("lab", "agent", "a1") == "zv/lab/alive/agent/a1"
    assert keys.alive_key("lab", "hub", "h") == "zv/lab/alive/hub/h"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "a*", "@x", "a b", "x#", "q?", "$a", "x" * 65])
def test_bad_names_raise_naming_the_field(bad):
    with pytest.raises(ValueError, match="fleet"):
        keys.agent_key(bad, "a", "state")
    with pytest.raises(ValueError, match="agent id"):
        keys.agent_key("f", bad, "state")


def test_parse_inverts_build_and_keys_are_valid_zenoh():
    for key, kind, member, topic, mtype in [
        (keys.agent_key("f", "a-1", "state"), "agent", "a-1", "state", "StateSummary"),
        (keys.agent_key("f", "a-1", "window"), "agent", "a-1", "window", "HistoryWindow"),
        (keys.agent_history_key("f", "a-1"), "agent", "a-1", "history", None),
        (keys.hub_key("f", "merge"), "hub", None, "merge", "MergeResult"),
        (keys.alive_key("f", "hub", "h0"), "alive", "h0", "hub", None),
        (keys.sensor_key("f", "a-1", "imu"), "sensors", "a-1", "imu", "ImuSamples"),
    ]:
        zenoh.KeyExpr(key)  # raises if zenoh rejects it
        p = keys.parse_key(key)
        assert (p.fleet, p.kind, p.member, p.topic, p.message_type) == ("f", kind, member, topic, mtype)
    for sub in (keys.all_agents_key("f"), keys.alive_all_key("f"), keys.fleet_all_key("f")):
        assert zenoh.KeyExpr(sub).intersects(zenoh.KeyExpr(keys.agent_key("f", "x", "state"))) or "alive" in sub
    assert keys.message_type_for_key("zv/f/agent/x/bogus") is None
    # Peers' subscription never carries raw sensor streams.
    assert not zenoh.KeyExpr(keys.all_agents_key("f")).intersects(zenoh.KeyExpr(keys.sensor_key("f", "x", "imu")))
    with pytest.raises(ValueError):
        keys.parse_key("other/f/agent/x/state")
