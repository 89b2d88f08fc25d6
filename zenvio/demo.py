"""``zenvio demo``: the main job — a fleet with a hub on loopback, judged, in one report folder.

1. simulate the scenario with every device in its own frame (gravity-aligned, yaw and
   position unknown to the others) and record it to MCAP;
2. run it as a fleet: one OS process per agent plus the hub, peers over Zenoh on loopback
   (multicast off), live progress; the hub stores the agents' history durably and merges
   their frames; each agent is judged in the merged (root agent's) frame;
3. run the estimator variants in one process on the same world in shared frames, from the
   IMU-only dead-reckoning floor to cooperative CI fusion;
4. print a summary and leave JSON, PNG plots, the MCAP recordings and a rerun recording.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DEFAULT_VARIANTS = ("imu-only", "indp-slam", "dc-full-window")
NAN = float("nan")


def available_variants(wanted: list[str]) -> list[str]:
    from agent.fusion.inprocess import COOPERATIVE_VARIANTS
    from agent.variants import VARIANTS

    known = tuple(VARIANTS) + tuple(COOPERATIVE_VARIANTS)
    unknown = [v for v in wanted if v not in known]
    if unknown:
        raise ValueError(f"--variants: unknown {unknown}; known: {', '.join(known)}")
    return wanted


def summary_table(reports: dict[str, dict]) -> str:
    """Per agent and variant: path, ATE position / rotation, NEES, real-time factor."""
    head = (f"{'variant':<15} {'agent':>5} {'path m':>8} {'ATE m':>8} {'ATE deg':>8} {'NEES p':>7} "
            f"{'NEES o':>7} {'x realtime':>10}")
    lines = [head, "-" * len(head)]
    for variant, rep in reports.items():
        for a in list(rep.get("agents", [])) + [dict(rep.get("average", {}), id="avg")]:
            lines.append(
                f"{variant:<15} {str(a.get('id')):>5} {a.get('path_length_m', NAN):>8.1f} "
                f"{a.get('ate_pos_m', NAN):>8.3f} {a.get('ate_rot_deg', NAN):>8.3f} "
                f"{a.get('nees_pos', NAN):>7.2f} {a.get('nees_ori', NAN):>7.2f} "
                f"{a.get('realtime_factor', NAN):>10.1f}"
            )
    return "\n".join(lines)


def fleet_table(report: dict) -> str:
    """Per agent of the fleet: own-frame ATE, ATE in the merged frame, uplink."""
    head = (f"{'agent':>5} {'path m':>8} {'ATE own m':>10} {'merged m':>9} {'merged deg':>10} "
            f"{'uplink kB/s':>11} {'frames':>7}")
    lines = [head, "-" * len(head)]
    for a in report.get("agents", []):
        m = a.get("merged_frame", {})
        bw = a.get("bandwidth", {})
        lines.append(
            f"{str(a.get('id')):>5} {a.get('path_length_m', NAN):>8.1f} {a.get('ate_pos_m', NAN):>10.3f} "
            f"{m.get('ate_pos_m', NAN) if m.get('merged') else NAN:>9.3f} "
            f"{m.get('ate_rot_deg', NAN) if m.get('merged') else NAN:>10.3f} "
            f"{bw.get('sent_Bps', NAN) / 1e3:>11.1f} {str(a.get('frames_done')):>7}"
        )
    hub = report.get("hub", {})
    merge = hub.get("merge") or {}
    lines.append(
        f"hub: {sum(hub.get('windows_stored', {}).values())} windows stored, {hub.get('merges', 0)} merges; "
        f"last merge: root agent {merge.get('root')}, components {merge.get('components')}, "
        f"{merge.get('common_features', 0)} common features"
    )
    return "\n".join(lines)


def run_fleet_part(args, out: Path) -> dict:
    """Steps 1–2: simulate in own frames, record, run agents + hub as processes."""
    from sim.recording import write_recording
    from sim.scenario import load_scenario
    from sim.simulate import simulate
    from zenvio.fleet import FleetOptions, run_fleet

    config = load_scenario(args.scenario, duration_s=args.duration, frames="own")
    print(f"[1/4] simulating {args.scenario!r}: {config.agents.count} devices x {args.duration:.0f} s, "
          f"own frames (seed {args.seed})", file=sys.stderr)
    recording = out / "recording_fleet.mcap"
    write_recording(recording, simulate(config, args.seed))
    print(f"[2/4] fleet: {config.agents.count} agent processes + hub over Zenoh (loopback, "
          f"variant {args.fleet_variant}); traffic -> {out / 'traffic.mcap'}", file=sys.stderr)
    options = FleetOptions(variant=args.fleet_variant, fleet="demo", hub=True, workdir=str(out / "fleet"),
                           record=str(out / "traffic.mcap"), speed=args.speed)
    result = run_fleet(recording, options)
    bad = {k: v for k, v in result["exit_codes"].items() if v != 0}
    if bad:
        raise RuntimeError(f"fleet agents exited with errors {bad}; logs in {result['workdir']}")
    return result["report"]


def main(args: argparse.Namespace) -> int:
    from eval.harness import simulate_record_and_evaluate
    from eval.report import write_json
    from sim.scenario import load_scenario

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = available_variants([v.strip() for v in args.variants.split(",") if v.strip()])
    t0 = time.perf_counter()
    fleet_report = run_fleet_part(args, out) if not args.no_fleet else None
    if fleet_report is not None:
        write_json(out / "report_fleet.json", fleet_report)

    config = load_scenario(args.scenario, duration_s=args.inprocess_duration)
    print(f"[3/4] in one process, shared frames, {args.inprocess_duration:.0f} s: {', '.join(variants)}",
          file=sys.stderr)
    reports = simulate_record_and_evaluate(config, args.seed, variants, out)

    print("[4/4] summary", file=sys.stderr)
    combined = dict(reports[variants[-1]])
    combined.update(scenario=args.scenario, variants=reports, fleet=fleet_report, wall_s=time.perf_counter() - t0)
    write_json(out / "report.json", combined)
    if fleet_report is not None:
        print(f"Fleet over Zenoh with hub ({args.fleet_variant}, own frames, ATE in the merged frame):")
        print(fleet_table(fleet_report))
        print()
    print("Estimators in one process (shared frames):")
    print(summary_table(reports))
    print(f"\nreport folder: {out} — report.json, report_fleet.json, report_<variant>.json, plots/, "
          f"recording_fleet.mcap, recording.mcap, traffic.mcap, run.rrd ({time.perf_counter() - t0:.0f} s)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the main job: a fleet with a hub on loopback, judged, with a report folder",
        description="Simulate a multi-device scenario, run it as a fleet of agent processes plus the hub "
        "over Zenoh, run the estimator variants in one process, and write a report folder "
        "(JSON, PNG plots, MCAP recordings, rerun recording).",
    )
    p.add_argument("--out", default="reports/demo", metavar="DIR", help="report folder (default reports/demo)")
    p.add_argument("--scenario", default="ar_session", help="built-in scenario name or TOML path (default ar_session)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="seconds of motion per device in the fleet run (default 60)")
    p.add_argument("--fleet-variant", default="indp-slam", help="estimator of the fleet's agents (default indp-slam)")
    p.add_argument("--speed", type=float, default=None, metavar="X",
                   help="pace the fleet's sources at X times real time (default: as fast as possible)")
    p.add_argument("--inprocess-duration", type=float, default=20.0, metavar="S",
                   help="seconds of motion for the in-process variant comparison (default 20)")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                   help=f"comma-separated variants for the in-process comparison (default {','.join(DEFAULT_VARIANTS)})")
    p.add_argument("--no-fleet", action="store_true", help="skip the fleet part (in-process comparison only)")
    p.set_defaults(func=main)
