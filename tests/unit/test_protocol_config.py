"""Zenoh config building, the shipped deploy configs, and bandwidth accounting."""
from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from zenvio.protocol.traffic import BandwidthMeter, schema_from_encoding
from zenvio.protocol.zenoh_config import ZenohOptions, build_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def test_options_build_a_config_with_multicast_off():
    conf = build_config(ZenohOptions(mode="client", connect=["tcp/127.0.0.1:7447"], lease_s=2.0))
    assert conf.get_json("mode") == '"client"'
    assert '"enabled":false' in conf.get_json("scouting/multicast").replace(" ", "")
    assert conf.get_json("transport/link/tx/lease") == "2000"


@pytest.mark.parametrize("bad", [dict(mode="mesh"), dict(listen=["127.0.0.1:7447"]), dict(lease_s=0)])
def test_bad_options_raise_naming_the_field(bad):
    with pytest.raises(ValueError, match="zenoh"):
        ZenohOptions(**bad)


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_deploy_configs_parse_and_keep_multicast_off(path):
    conf = build_config(ZenohOptions(mode=zenoh.Config.from_file(str(path)).get_json("mode").strip('"'),
                                     config_file=str(path)))
    assert '"enabled":false' in conf.get_json("scouting/multicast").replace(" ", "")


def test_bandwidth_meter_reports_per_type_rates():
    m = BandwidthMeter()
    for _ in range(10):
        m.sent("StateSummary", 1000)
    m.received("Keyframe", 500)
    r = m.report(2.0)
    assert r["sent_Bps"] == 5000 and r["received_Bps"] == 250
    assert r["by_type"]["StateSummary"]["sent_msgs"] == 10 and r["by_type"]["Keyframe"]["received_Bps"] == 250
    assert schema_from_encoding("application/protobuf;zenvio.v1.Keyframe") == "zenvio.v1.Keyframe"
