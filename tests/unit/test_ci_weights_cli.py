"""--ci-weights reaches the fusion options of `zenvio run`, `zenvio fleet` and `zenvio agent`."""
from __future__ import annotations

from pathlib import Path

import pytest

import zenvio.cli.run as run_job
from zenvio.cli.fleet import Fleet, FleetOptions
from zenvio.cli.main import build_parser, main


def test_zenvio_run_passes_the_weights_to_the_cooperative_fleet(monkeypatch, tmp_path):
    seen = {}

    def fake_fleet(variant, sensors, options=None, progress=None):
        seen["options"] = options
        raise RuntimeError("stop here")

    monkeypatch.setattr(run_job, "run_fleet_inprocess", fake_fleet)  # where zenvio run looks it up
    with pytest.raises(RuntimeError, match="stop here"):
        main(["run", "--scenario", "ar_table", "--frames", "own", "--duration", "1", "--variant", "dc-full-history",
              "--ci-weights", "trace", "--report", str(tmp_path / "r.json"), "-q"])
    # the frame mode comes from the source, as in an agent process
    assert seen["options"].weights == "trace" and seen["options"].frames == "own"


def test_zenvio_run_refuses_weights_for_a_single_agent_variant(tmp_path, capsys):
    rc = main(["run", "--scenario", "ar_table", "--duration", "1", "--variant", "indp-slam",
               "--ci-weights", "trace", "--report", str(tmp_path / "r.json"), "-q"])
    assert rc != 0 and "--ci-weights applies to the distributed cooperative variants" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_fleet_hands_the_weights_to_every_agent_process(tmp_path):
    fleet = Fleet(Path(tmp_path / "rec.mcap"), [0, 1], FleetOptions(variant="dc-full-history", ci_weights="det"),
                  tmp_path)
    cmd = fleet.command(1, 1)
    assert cmd[cmd.index("--ci-weights") + 1] == "det"
    args = build_parser().parse_args(["agent", *cmd[cmd.index("--input"):]])
    assert args.ci_weights == "det"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["fleet", "--report", "x.json", "--ci-weights", "median"])
