"""Peer-to-peer AR session: three handheld devices, no hub, each its own process.

Every device starts in its own gravity-aligned frame (yaw and position unknown to the
others). Each runs as a zenvio agent process with its own Zenoh session (peers on
loopback, multicast scouting off); with ``dc-full-history`` an agent estimates the 4-dof
transform to each peer from the features they see in common and then fuses them by
covariance intersection. The session is run once per variant on the same recording, so
the table shows what cooperation buys over each device alone (``indp-slam``).

    .venv/bin/python examples/ar_session.py [--duration 30] [--variants indp-slam,dc-full-history]

Self-contained: simulates its own recording into a temporary folder (``--out`` keeps it).
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from zenvio.cli.fleet import FleetOptions, run_fleet
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


@dataclass
class ArSessionConfig:
    duration_s: float = 30.0
    seed: int = 0
    variants: tuple[str, ...] = ("indp-slam", "dc-full-history")
    out: str | None = None  # None: a temporary folder, removed at the end


def run(config: ArSessionConfig, out: Path) -> dict[str, dict]:
    """Simulate, then run the fleet once per variant; {variant: fleet report}."""

    scenario = load_scenario("ar_session", duration_s=config.duration_s, frames="own")
    recording = out / "ar_session.mcap"
    print(f"simulating {scenario.agents.count} devices x {config.duration_s:g} s (seed {config.seed}) -> {recording}",
          file=sys.stderr)
    write_recording(recording, simulate(scenario, config.seed))
    reports = {}
    for variant in config.variants:
        print(f"fleet: {scenario.agents.count} agent processes over Zenoh, variant {variant}", file=sys.stderr)
        result = run_fleet(recording, FleetOptions(variant=variant, fleet=f"ar-{variant}",
                                                   workdir=str(out / variant)))
        bad = {k: v for k, v in result["exit_codes"].items() if v != 0}
        if bad:
            raise RuntimeError(f"agents exited with errors {bad}; logs in {result['workdir']}")
        reports[variant] = result["report"]
    return reports


def table(reports: dict[str, dict]) -> str:
    """Per variant and device: path, ATE in its own frame, NEES, uplink."""
    head = f"{'variant':<16} {'device':>6} {'path m':>7} {'ATE m':>7} {'ATE deg':>7} {'NEES p':>6} {'uplink kB/s':>11}"
    lines = [head, "-" * len(head)]
    for variant, rep in reports.items():
        for a in rep["agents"]:
            lines.append(f"{variant:<16} {a['id']:>6} {a['path_length_m']:>7.1f} {a['ate_pos_m']:>7.3f} "
                         f"{a['ate_rot_deg']:>7.2f} {a['nees_pos']:>6.2f} {a['bandwidth']['sent_Bps'] / 1e3:>11.1f}")
        avg = rep["average"]
        lines.append(f"{variant:<16} {'mean':>6} {'':>7} {avg['ate_pos_m']:>7.3f} {avg['ate_rot_deg']:>7.2f} "
                     f"{avg['nees_pos']:>6.2f} {avg['bandwidth']['sent_Bps'] / 1e3:>11.1f}")
    return "\n".join(lines)


def main(config: ArSessionConfig) -> int:
    # --out keeps the folder; otherwise a temporary one, removed at the end
    keep = contextlib.nullcontext(config.out) if config.out else None
    with keep or tempfile.TemporaryDirectory(prefix="zenvio-ar-") as d:
        Path(d).mkdir(parents=True, exist_ok=True)
        print(table(run(config, Path(d))))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=30.0, help="seconds of motion per device (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default="indp-slam,dc-full-history", help="comma-separated fleet variants")
    p.add_argument("--out", default=None, help="keep the recording and the agents' logs in this folder")
    a = p.parse_args()
    sys.exit(main(ArSessionConfig(a.duration, a.seed, tuple(v.strip() for v in a.variants.split(",") if v.strip()),
                                  a.out)))
