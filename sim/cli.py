"""``zenvio sim``: simulate a scenario and write the recording (README "Commands").

``add_source_args(parser)`` / ``config_from_args(args)`` are reused by ``zenvio run``
and ``zenvio fleet`` so every command takes the same simulated-source flags.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from zenvio.console import step_printer
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


def add_source_args(parser: argparse.ArgumentParser, require_scenario: bool = False) -> None:
    """The simulated-source flags: --scenario, --trajectory…, --imu…, --agents,
    --duration, --seed, --frames."""
    g = parser.add_argument_group("simulated source")
    g.add_argument("--scenario", default=None, required=require_scenario,
                   help="ar_table | building | room | FILE.toml (default: room with "
                        "--trajectory, else ar_table)")
    g.add_argument("--trajectory", action="append", default=[], metavar="FILE",
                   help="drive one agent along a real trajectory (TUM or EuRoC ground-truth "
                        "CSV); repeat per agent")
    g.add_argument("--imu", action="append", default=[], metavar="FILE",
                   help="replay a real IMU recording (EuRoC ASL imu0 CSV) for the agent of the "
                        "same position; repeat per agent")
    g.add_argument("--agents", type=int, default=None, metavar="N", help="number of agents")
    g.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds")
    g.add_argument("--seed", type=int, default=0, metavar="K", help="random seed (default 0)")
    g.add_argument("--frames", choices=("shared", "own"), default=None,
                   help="frame mode (built-in scenarios default to shared)")


def config_from_args(args: argparse.Namespace):
    """ScenarioConfig from the source flags (raises ValueError naming the flag/key)."""

    trajs = list(getattr(args, "trajectory", None) or [])
    imus = list(getattr(args, "imu", None) or [])
    scenario = args.scenario or ("room" if trajs else "ar_table")
    over: dict = {}
    if args.duration is not None:
        over["duration_s"] = args.duration
    if args.frames is not None:
        over["frames"] = args.frames
    if imus and len(imus) != len(trajs):
        raise ValueError(f"--imu: given {len(imus)} IMU files for {len(trajs)} --trajectory files; "
                         "real-IMU mode needs one --trajectory (its ground truth) per --imu")
    agents = {}
    if trajs:
        if args.agents is not None and args.agents != len(trajs):
            raise ValueError(f"--agents {args.agents} does not match the {len(trajs)} --trajectory files")
        agents["count"] = len(trajs)
        over["trajectory"] = {"kind": "file", "files": trajs}
        agents["start_times_s"] = []
    elif args.agents is not None:
        agents["count"] = args.agents
        agents["start_times_s"] = []
    if agents:
        over["agents"] = agents
    if imus:
        over["imu"] = {"files": imus}
    return load_scenario(scenario, **over)


def _run(args: argparse.Namespace) -> int:
    out_dir = Path(args.out).resolve().parent
    if not out_dir.is_dir():  # fail before a long simulation, not after
        raise FileNotFoundError(f"--out: directory does not exist: {out_dir}")
    cfg = config_from_args(args)
    t0 = time.perf_counter()
    progress = step_printer("sim", quiet=getattr(args, "quiet", False))  # the steps (zenvio.console)

    progress(f"scenario {cfg.name} ({cfg.source}), seed {args.seed}, {cfg.agents.count} agents, "
             f"{cfg.duration_s:g} s, frames {cfg.frames}")
    res = simulate(cfg, args.seed, progress=progress)
    t_sim = time.perf_counter() - t0
    n = write_recording(args.out, res)
    sim_s = sum(float(s.imu.t[-1] - s.imu.t[0]) for s in res.sensors)
    obs = sum(len(f.track_ids) for s in res.sensors for f in s.frames)
    frames = sum(len(s.frames) for s in res.sensors)
    print(f"zenvio sim: wrote {args.out}: {n} messages, {frames} frames, {obs / max(frames, 1):.1f} features/frame, "
          f"{len(res.landmarks.ids)} landmarks; simulated {sim_s:.1f} agent-s in {t_sim:.2f} s "
          f"({sim_s / max(t_sim, 1e-9):.0f}x real time)", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="simulate a multi-agent scenario into an MCAP recording",
                              description="Simulate every agent's IMU and camera (tracks, pixels, "
                                          "descriptors) and ground truth into one MCAP file "
                                          "(channels: sim/RECORDING.md).")
    add_source_args(p)
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="recording to write")
    p.set_defaults(func=_run)
