"""A building fleet with a hub: agents walk different parts of a two-floor building, a hub
keeps their history durably and merges their maps into one frame.

Each agent is its own process (``indp-slam`` by default: MSCKF + SLAM features, no peer
fusion) in its own gravity-aligned frame; it publishes state summaries, keyframes and
1 s history windows over Zenoh. The hub process stores windows and keyframes in SQLite,
finds the features the agents share (descriptor search + geometric verification), and
every few seconds merges the frames (4-dof alignment per pair + maximum spanning tree),
publishing a MergeResult back. The table judges every agent in its own frame and, after
the hub's last merge, in the merged (root agent's) frame.

    .venv/bin/python examples/building_hub.py [--agents 3] [--duration 120] [--out DIR]

Self-contained: simulates its own recording into a temporary folder (``--out`` keeps it,
with the hub's database and every process's log).
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from zenvio.cli.demo import fleet_table
from zenvio.cli.fleet import FleetOptions, run_fleet
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


@dataclass
class BuildingHubConfig:
    agents: int = 3
    duration_s: float = 120.0
    seed: int = 0
    variant: str = "indp-slam"
    out: str | None = None  # None: a temporary folder, removed at the end


def run(config: BuildingHubConfig, out: Path) -> dict:
    """Simulate the building in own frames, run agents + hub as processes; the fleet report."""

    scenario = load_scenario("building", duration_s=config.duration_s, frames="own", agents__count=config.agents)
    recording = out / "building.mcap"
    print(f"simulating {config.agents} agents x {config.duration_s:g} s in the building (seed {config.seed})",
          file=sys.stderr)
    write_recording(recording, simulate(scenario, config.seed))
    print(f"fleet: {config.agents} agent processes + hub over Zenoh, variant {config.variant}", file=sys.stderr)
    result = run_fleet(recording, FleetOptions(variant=config.variant, fleet="building", hub=True,
                                               workdir=str(out / "fleet")))
    bad = {k: v for k, v in result["exit_codes"].items() if v != 0}
    if bad:
        raise RuntimeError(f"agents exited with errors {bad}; logs in {result['workdir']}")
    if result["report"].get("hub", {}).get("exit_code") not in (0, None):
        raise RuntimeError(f"the hub exited with {result['report']['hub']['exit_code']}; logs in {result['workdir']}")
    return result["report"]


def main(config: BuildingHubConfig) -> int:
    # --out keeps the folder; otherwise a temporary one, removed at the end
    keep = contextlib.nullcontext(config.out) if config.out else None
    with keep or tempfile.TemporaryDirectory(prefix="zenvio-building-") as d:
        Path(d).mkdir(parents=True, exist_ok=True)
        print(fleet_table(run(config, Path(d))))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--duration", type=float, default=120.0, help="seconds of walking per agent (default 120)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", default="indp-slam", help="the agents' estimator (default indp-slam)")
    p.add_argument("--out", default=None, help="keep the recording, the hub's database and the logs here")
    a = p.parse_args()
    sys.exit(main(BuildingHubConfig(a.agents, a.duration, a.seed, a.variant, a.out)))
