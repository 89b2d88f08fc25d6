"""``zenvio eval EST GT``: ATE / RPE / NEES of a trajectory file against ground truth.

EST is a TUM file; when it carries OpenVINS' 12 covariance columns (``zenvio run
--estimates-cov`` writes them, as does OpenVINS' ov_eval recorder) NEES is computed from
them, otherwise it is omitted (null in the JSON). Association is nearest time within
``--max-dt`` (default 0.01 s, evo's default, since estimate and truth files are usually
sampled at different rates), after ``--t-offset`` is added to EST's times (evo's
``--t_offset``). ``--align sim3`` is evo's ``--align --correct_scale``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from zenvio.eval import metrics
from zenvio.eval.plots import plot_trajectories
from zenvio.eval.report import evaluate_agent, run_report, write_json
from zenvio.sensors import PoseEstimates
from zenvio.sim.types import AgentTruth
from zenvio.trajectory_files import read_openvins, read_trajectory

CLI_MAX_DT = 0.01  # s


def trajectories_from_tum(est_path, gt_path, t_offset_s: float = 0.0):
    """(PoseEstimates, AgentTruth with id 0) from two trajectory files (EST: TUM, with or
    without OpenVINS covariance columns — NaN covariance without; GT: TUM, or a ``.csv``
    read as EuRoC ASL ground truth). ``t_offset_s`` is added to EST's times."""

    te, pe, qe, cov = read_openvins(est_path)
    tg, pg, qg = read_trajectory(gt_path)
    if cov is None:
        cov = np.full((len(te), 6, 6), np.nan)
    est = PoseEstimates(t=te + float(t_offset_s), q_ItoG=qe, p_IinG=pe, covariance=cov)
    z = np.zeros((len(tg), 3))
    truth = AgentTruth(agent_id=0, t=tg, q_ItoG=qg, p_IinG=pg, v_IinG=z, bg=z.copy(), ba=z.copy(),
                       T_ownToWorld=np.eye(4))
    return est, truth


def _parse_segments(text: str | None) -> list[float] | None:
    if not text:
        return None
    try:
        segs = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--segments: expected comma-separated metres like 10,20,40, got {text!r}") from None
    if not segs or any(not s > 0 for s in segs):
        raise ValueError(f"--segments: lengths must be > 0 m, got {text!r}")
    return segs


def format_summary(row: dict, est_name: str, gt_name: str, max_dt: float) -> str:
    """Human-readable lines: matching, path length, ATE, RPE table."""
    lines = [
        f"{est_name} vs {gt_name}: {row['n_poses']} poses matched "
        f"({row['n_unmatched']} unmatched, max dt {max_dt:g} s), "
        f"path {row['path_length_m']:.2f} m over {row['duration_s']:.1f} s, align {row['align']}"
        + (f" (scale {row['align_scale']:.4f})" if "align_scale" in row else ""),
        f"ATE  {row['ate_pos_m']:.4f} m   {row['ate_rot_deg']:.4f} deg   (RMSE)",
    ]
    if row.get("rpe"):
        lines.append(f"RPE  {'segment':>10} {'rot deg':>9} {'pos m':>9} {'pairs':>7}")
        for seg, v in row["rpe"].items():
            if v["n"]:
                lines.append(f"     {seg + ' m':>10} {v['rot_deg']:>9.4f} {v['pos_m']:>9.4f} {v['n']:>7d}")
            else:
                lines.append(f"     {seg + ' m':>10} {'-':>9} {'-':>9} {0:>7d}  (longer than the path)")
    if np.isfinite(row.get("nees_pos", np.nan)):
        lines.append(f"NEES position {row['nees_pos']:.3f}  orientation {row['nees_ori']:.3f}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.max_dt <= 0:
        raise ValueError(f"--max-dt must be > 0 s, got {args.max_dt}")
    if not np.isfinite(args.t_offset):
        raise ValueError(f"--t-offset must be a finite number of seconds, got {args.t_offset}")
    est, truth = trajectories_from_tum(args.est, args.gt, args.t_offset)
    row = evaluate_agent(est, truth, align=args.align, segments_m=_parse_segments(args.segments),
                         max_dt=args.max_dt)
    print(format_summary(row, Path(args.est).name, Path(args.gt).name, args.max_dt))
    if args.report:
        report = run_report(args.variant or Path(args.est).stem, {0: [row]})
        report.update(est=str(args.est), gt=str(args.gt), max_dt_s=args.max_dt, t_offset_s=args.t_offset)
        write_json(args.report, report)
        print(f"report -> {args.report}")
    if args.plot:
        plot_trajectories(args.plot, [est], [truth],
                          title=f"{Path(args.est).name} vs {Path(args.gt).name} (top view)",
                          align=args.align, max_dt=args.max_dt)
        print(f"plot -> {args.plot}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="ATE / RPE of a trajectory against ground truth (TUM files)",
        description="Absolute and relative trajectory error of EST against GT, both TUM files "
        "('timestamp tx ty tz qx qy qz qw'; EST may add OpenVINS' 12 covariance columns, then NEES is "
        "computed; a .csv GT is read as EuRoC ASL ground truth). No alignment by default.",
    )
    p.add_argument("est", metavar="EST", help="estimated trajectory (TUM, optionally with OpenVINS covariance columns)")
    p.add_argument("gt", metavar="GT", help="ground-truth trajectory (TUM, or EuRoC ASL .csv)")
    p.add_argument("--align", choices=metrics.ALIGN_MODES, default="none",
                   help="align the estimate before ATE: none (default), se3 (Umeyama), sim3 (Umeyama with "
                        "scale, monocular systems) or 4dof (yaw + t)")
    p.add_argument("--t-offset", type=float, default=0.0, metavar="S",
                   help="add S seconds to EST's timestamps before associating (default 0)")
    p.add_argument("--max-dt", type=float, default=CLI_MAX_DT, metavar="S",
                   help=f"max time difference for associating poses (default {CLI_MAX_DT} s)")
    p.add_argument("--segments", metavar="M,M,...",
                   help="RPE segment lengths in metres (default 10..50 %% of the path length)")
    p.add_argument("--report", metavar="FILE.json", help="write the report JSON here")
    p.add_argument("--plot", metavar="FILE.png", help="write a top-view trajectory plot here")
    p.add_argument("--variant", help="name recorded as the report's variant (default EST's stem)")
    p.set_defaults(func=main)
