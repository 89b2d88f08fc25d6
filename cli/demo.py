"""``zenvio demo``: the main job — a fleet with a hub on loopback, judged, in one report folder.

1. simulate the scenario with every device in its own frame (gravity-aligned, yaw and
   position unknown to the others) and record it to MCAP;
2. run it as a fleet: one OS process per agent plus the hub, peers over Zenoh on loopback
   (multicast off), live progress; the hub stores the agents' history durably and merges
   their frames; each agent is judged in the merged (root agent's) frame;
3. run the estimator variants in one process on the same world in shared frames, from the
   IMU-only dead-reckoning floor to cooperative CI fusion;
4. print a summary and leave JSON, PNG plots, the MCAP recordings and rerun recordings.

Live view (``--rerun spawn|connect|serve|save``, eval/rerun_log.py): while the fleet runs,
a Zenoh session in this process (``LiveFleetView``; the agents and the hub connect to it)
logs every agent's state summaries (live pose and trail, SLAM points), keyframes and the
hub's merge events (which re-place each agent's frame in the root's) into one rerun
recording, tee'd to ``fleet.rrd`` in the report folder; after the run it adds each
agent's whole estimated trajectory. Without ``--rerun`` the same recording is saved
(mode ``save``) and nothing is streamed. ``--foxglove [PORT]`` serves the same live view to
Foxglove too (zenvio.protocol.foxglove_live, through zenvio.cli.live_view.TeeVisualizer).
"""
from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from zenvio.agent.variants import check_variant
from zenvio.cli.fleet import FleetOptions, load_estimates, run_fleet

# the live view moved to zenvio.cli.live_view (zenvio fleet uses it too); kept importable from here
from zenvio.cli.live_view import LiveFleetView, attach_live_view, with_foxglove  # noqa: F401
from zenvio.cli.run import add_blas_threads_arg, limit_blas_threads, simulate_record_and_evaluate
from zenvio.eval.report import merged_frame_metrics, write_json
from zenvio.eval.rerun_log import add_rerun_args, visualizer_from_args
from zenvio.protocol.foxglove_live import add_foxglove_arg, view_from_args
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

log = logging.getLogger(__name__)

DEFAULT_VARIANTS = ("imu-only", "indp-slam", "dc-full-history")
NAN = float("nan")


def available_variants(wanted: list[str]) -> list[str]:
    for v in wanted:
        check_variant(v, what="--variants:")
    return wanted


def summary_table(reports: dict[str, dict]) -> str:
    """Per agent and variant: path, ATE position / rotation, NEES, frame time median / p95,
    real-time factor."""
    head = (f"{'variant':<15} {'agent':>5} {'path m':>8} {'ATE m':>8} {'ATE deg':>8} {'NEES p':>7} "
            f"{'NEES o':>7} {'ms med':>7} {'ms p95':>7} {'x realtime':>10}")
    lines = [head, "-" * len(head)]
    for variant, rep in reports.items():
        for a in list(rep.get("agents", [])) + [dict(rep.get("average", {}), id="avg")]:
            lines.append(
                f"{variant:<15} {str(a.get('id')):>5} {a.get('path_length_m', NAN):>8.1f} "
                f"{a.get('ate_pos_m', NAN):>8.3f} {a.get('ate_rot_deg', NAN):>8.3f} "
                f"{a.get('nees_pos', NAN):>7.2f} {a.get('nees_ori', NAN):>7.2f} "
                f"{_ms(a, 'median'):>7.1f} {_ms(a, 'p95'):>7.1f} "
                f"{a.get('realtime_factor', NAN):>10.1f}"
            )
    return "\n".join(lines)


def _ms(row: dict, key: str) -> float:
    """A report row's frame time statistic (ms): "median" or "p95"."""
    v = (row.get("frame_time_ms") or {}).get(key)
    return NAN if v is None else float(v)


def fleet_table(report: dict) -> str:
    """Per agent of the fleet: own-frame ATE, ATE in the merged frame, uplink, frame time
    median / p95."""
    refined = any(a.get("merged_frame_initialization") for a in report.get("agents", []))
    mapped = any(a.get("merged_map") for a in report.get("agents", []))
    head = (f"{'agent':>5} {'path m':>8} {'ATE own m':>10} {'merged m':>9} {'merged deg':>10} "
            + (f"{'4-dof init m':>12} " if refined else "") + (f"{'map m':>7} " if mapped else "")
            + f"{'uplink kB/s':>11} {'ms med':>7} {'ms p95':>7} {'frames':>7}")
    lines = [head, "-" * len(head)]
    for a in report.get("agents", []):
        m = a.get("merged_frame", {})
        i = a.get("merged_frame_initialization", {})
        bw = a.get("bandwidth", {})
        lines.append(
            f"{str(a.get('id')):>5} {a.get('path_length_m', NAN):>8.1f} {a.get('ate_pos_m', NAN):>10.3f} "
            f"{m.get('ate_pos_m', NAN) if m.get('merged') else NAN:>9.3f} "
            f"{m.get('ate_rot_deg', NAN) if m.get('merged') else NAN:>10.3f} "
            + (f"{i.get('ate_pos_m', NAN) if i.get('merged') else NAN:>12.3f} " if refined else "")
            + (f"{(a.get('merged_map') or {}).get('map_ate_pos_m', NAN):>7.3f} " if mapped else "")
            + f"{bw.get('sent_Bps', NAN) / 1e3:>11.1f} {_ms(a, 'median'):>7.1f} {_ms(a, 'p95'):>7.1f} "
            f"{str(a.get('frames_done')):>7}"
        )
    hub = report.get("hub", {})
    merge = hub.get("merge") or {}
    lines.append(
        f"hub: {sum(hub.get('windows_stored', {}).values())} windows stored, {hub.get('merges', 0)} merges; "
        f"last merge ({merge.get('level', 'initialization')} level): root agent {merge.get('root')}, "
        f"components {merge.get('components')}, {merge.get('common_features', 0)} common features"
    )
    mm = (report.get("average") or {}).get("merged_map")
    if mm:  # the hub's product, judged as it is (no fitting): its keyframes beside the agents' own estimates
        lines.append(f"hub's merged map: {mm['keyframes']} keyframes of {mm['agents']} agents at ATE "
                     f"{mm['map_ate_pos_m']:.3f} m (the agents' own estimates at those times, moved by its "
                     f"transforms: {mm['own_ate_pos_m']:.3f} m) -- {Path(hub.get('data_dir', '.')) / 'merged_map'}")
    return "\n".join(lines)


def compare_initialization(recording: Path, report: dict, workdir: Path) -> None:
    """When the hub's last merge was CM-refined, also judge the agents in the merged frame
    of its 4-dof initialization: ``merged_frame_initialization`` per agent row and
    ``average.merged_frame_initialization`` (ATE in the root's frame, no alignment)."""

    merge = (report.get("hub") or {}).get("merge") or {}
    if not merge.get("initialization"):
        return
    results = {}
    for path in sorted(Path(workdir).glob("agent_*.npz")):
        results[int(path.stem.split("_")[1])] = {"estimates": load_estimates(path)[0]}
    init = merged_frame_metrics(recording, results, {"root": merge["root"], "transforms": merge["initialization"]})
    for row in report.get("agents", []):
        row["merged_frame_initialization"] = init.get(int(row["id"]), {"merged": False})
    placed = [m for m in init.values() if m.get("merged")]
    if placed:
        report.setdefault("average", {})["merged_frame_initialization"] = {
            "agents_merged": len(placed), "ate_pos_m": float(np.mean([m["ate_pos_m"] for m in placed])),
            "ate_rot_deg": float(np.mean([m["ate_rot_deg"] for m in placed]))}


def run_fleet_part(args, out: Path, live: LiveFleetView | None = None) -> dict:
    """Steps 1–2: simulate in own frames, record, run agents + hub as processes."""

    config = load_scenario(args.scenario, duration_s=args.duration, frames="own")
    print(f"[1/4] simulating {args.scenario!r}: {config.agents.count} devices x {args.duration:.0f} s, "
          f"own frames (seed {args.seed})", file=sys.stderr)
    recording = out / "recording_fleet.mcap"
    write_recording(recording, simulate(config, args.seed))
    print(f"[2/4] fleet: {config.agents.count} agent processes + hub over Zenoh (loopback, "
          f"variant {args.fleet_variant}); traffic -> {out / 'traffic.mcap'}", file=sys.stderr)
    # each demo starts its hub afresh: a kept history would hold the previous run's agents too
    # (their older epochs: stored and counted, though not merged)
    shutil.rmtree(out / "fleet" / "hub", ignore_errors=True)
    options = FleetOptions(variant=args.fleet_variant, fleet="demo", hub=True, workdir=str(out / "fleet"),
                           record=str(out / "traffic.mcap"), speed=args.speed,
                           estimates=str((out / "estimates" / "fleet").resolve()))
    attach_live_view(options, live)
    result = run_fleet(recording, options)
    if live is not None:
        live.log_estimates(result["workdir"])
    compare_initialization(recording, result["report"], Path(result["workdir"]))
    bad = {k: v for k, v in result["exit_codes"].items() if v != 0}
    if bad:
        raise RuntimeError(f"fleet agents exited with errors {bad}; logs in {result['workdir']}")
    return result["report"]


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = available_variants([v.strip() for v in args.variants.split(",") if v.strip()])
    t0 = time.perf_counter()
    live = fox = None
    if not args.no_fleet:
        args.rerun = args.rerun or "save"
        viz = visualizer_from_args(args, out / "fleet.rrd", application_id="zenvio-demo")
        fox = view_from_args(args, "zenvio demo")  # --foxglove: the same live view, served to Foxglove too
        live = LiveFleetView(with_foxglove(viz, fox), "demo")
        if viz.mode != "save":
            print(f"rerun {viz.mode}: {viz.url} (also saved to {out / 'fleet.rrd'})", file=sys.stderr)
        if fox is not None:
            print(f"Foxglove live view on {fox.url}", file=sys.stderr)
    try:
        fleet_report = run_fleet_part(args, out, live) if not args.no_fleet else None
    finally:
        if live is not None:
            live.close()
    if fleet_report is not None:
        fleet_report["live_view"] = {"mode": live.viz.mode, "url": live.viz.url, "rrd": str(out / "fleet.rrd"),
                                     "logged": dict(live.counts), "skipped": live.skipped, "merges": live.merges}
        if fox is not None:
            fleet_report["live_view"]["foxglove_url"] = fox.url
        write_json(out / "report_fleet.json", fleet_report)

    config = load_scenario(args.scenario, duration_s=args.inprocess_duration)
    print(f"[3/4] in one process, shared frames, {args.inprocess_duration:.0f} s: {', '.join(variants)}",
          file=sys.stderr)
    with limit_blas_threads(args.blas_threads):   # as the fleet's agent processes run (issue #27)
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
          f"recording_fleet.mcap, recording.mcap, traffic.mcap, fleet.rrd, run.rrd, run.mcap "
          f"({time.perf_counter() - t0:.0f} s)")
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
                   help="comma-separated variants for the in-process comparison "
                        f"(default {','.join(DEFAULT_VARIANTS)})")
    p.add_argument("--no-fleet", action="store_true", help="skip the fleet part (in-process comparison only)")
    add_blas_threads_arg(p)  # the in-process comparison's BLAS threads

    add_rerun_args(p)  # the fleet's live view; fleet.rrd is saved in every mode
    add_foxglove_arg(p)  # ... and served to Foxglove
    p.set_defaults(func=main)
