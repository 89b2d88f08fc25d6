"""``zenvio demo``: the main job — simulate a fleet, run it, judge it, write a report folder.

Today (foundation + estimator) it runs in one process: simulate the scenario, record it to
MCAP, run each variant over every agent, and compare against the IMU-only dead-reckoning
floor. The report folder holds the JSON, PNG plots and the MCAP recording.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

DEFAULT_VARIANTS = ("imu-only", "indp-slam", "dc-full-window")


def available_variants(wanted: list[str]) -> list[str]:
    from agent.fusion.inprocess import COOPERATIVE_VARIANTS
    from agent.variants import VARIANTS

    VARIANTS = tuple(VARIANTS) + tuple(COOPERATIVE_VARIANTS)
    unknown = [v for v in wanted if v not in VARIANTS]
    if unknown:
        raise ValueError(f"--variants: unknown {unknown}; known: {', '.join(VARIANTS)}")
    return wanted


def summary_table(reports: dict[str, dict]) -> str:
    """A plain-text table: per agent and variant, ATE position / rotation, NEES, speed."""
    lines = []
    head = f"{'variant':<12} {'agent':>5} {'path m':>8} {'ATE m':>8} {'ATE deg':>8} {'NEES p':>7} {'NEES o':>7} {'x realtime':>10}"
    lines.append(head)
    lines.append("-" * len(head))
    for variant, rep in reports.items():
        rows = list(rep.get("agents", [])) + [dict(rep.get("average", {}), id="avg")]
        for a in rows:
            lines.append(
                f"{variant:<12} {str(a.get('id')):>5} {a.get('path_length_m', float('nan')):>8.1f} "
                f"{a.get('ate_pos_m', float('nan')):>8.3f} {a.get('ate_rot_deg', float('nan')):>8.3f} "
                f"{a.get('nees_pos', float('nan')):>7.2f} {a.get('nees_ori', float('nan')):>7.2f} "
                f"{a.get('realtime_factor', float('nan')):>10.1f}"
            )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from eval.harness import simulate_record_and_evaluate
    from eval.report import write_json
    from sim.scenario import load_scenario

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = available_variants([v.strip() for v in args.variants.split(",") if v.strip()])
    overrides = {}
    if args.duration:
        overrides["duration_s"] = args.duration
    config = load_scenario(args.scenario, **overrides)

    t0 = time.perf_counter()
    reports = simulate_record_and_evaluate(config, args.seed, variants, out)
    main_variant = variants[-1]
    combined = dict(reports[main_variant])
    combined["scenario"] = args.scenario
    combined["variants"] = reports
    combined["wall_s"] = time.perf_counter() - t0
    write_json(out / "report.json", combined)
    print(summary_table(reports))
    print(f"\nreport folder: {out} (report.json, report_<variant>.json, plots/, recording.mcap, run.rrd)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the main job: simulate a fleet, run the estimators, write a report folder",
        description="Simulate a multi-agent scenario, run estimator variants over every agent, "
        "and write a report folder (JSON, PNG plots, MCAP recording).",
    )
    p.add_argument("--out", default="reports/demo", metavar="DIR", help="report folder (default reports/demo)")
    p.add_argument("--scenario", default="ar_session", help="built-in scenario name or TOML path (default ar_session)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="seconds of motion per agent (default 30; the scenario's own length with 0)")
    p.add_argument(
        "--variants",
        default=",".join(DEFAULT_VARIANTS),
        help=f"comma-separated estimator variants (default {','.join(DEFAULT_VARIANTS)})",
    )
    p.set_defaults(func=main)
