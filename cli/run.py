"""``zenvio run``: the whole fleet in one process, deterministically, judged against truth.

A job on the top floor: it simulates (or reads a recording), runs the estimators of
zenvio.agent over the sensor data only, and hands their trajectories to zenvio.eval, which
alone with zenvio.sim reads ground truth (ARCHITECTURE.md).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.agent.dataset_sensors import DatasetOptions, add_dataset_args, dataset_options_from_args, dataset_sensors
from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.fusion.centralized import run_centralized
from zenvio.agent.fusion.inprocess import run_fleet_inprocess
from zenvio.agent.fusion.options import CLI_WEIGHTS, FusionOptions
from zenvio.agent.pipeline import AgentRun, run_agent
from zenvio.agent.variants import CENTRALIZED, DISTRIBUTED, SINGLE_AGENT, check_variant, is_distributed
from zenvio.console import Progress
from zenvio.eval.datasets import agent_truth_from, read_asl_truth, truth_in_own_frame
from zenvio.eval.estimate_files import add_estimates_args, write_estimate_files
from zenvio.eval.mcap_export import export_run_mcap, write_run_mcap
from zenvio.eval.plots import plot_errors, plot_nees, plot_trajectories
from zenvio.eval.report import evaluate_agent, run_report, shared_segments, write_json
from zenvio.eval.rerun_log import write_run_rrd
from zenvio.protocol.recording import read_sensors
from zenvio.sim.cli import add_source_args, config_from_args
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import has_truth, read_scenario, read_truth, write_recording

log = logging.getLogger(__name__)
NAN = float("nan")


@dataclass
class SeedRun:
    """One seed's (or one recording's, or one set of datasets') runs, with the truth they are
    judged against (None for an agent without ground truth) and, for image sources, each
    agent's front-end report."""

    seed: int
    runs: list[AgentRun]
    truths: list  # list[zenvio.sim.types.AgentTruth | None], same order as runs
    sensors: list  # list[AgentSensors]
    frontends: list | None = None  # list[dict]: zenvio.agent.dataset_sensors' front-end reports
    landmarks: object = None  # zenvio.sim.types.Landmarks of a simulated source (None: a dataset's)


BLAS_THREADS_ENV = "ZENVIO_BLAS_THREADS"


def blas_threads(requested: int | None = None) -> int:
    """How many BLAS threads the estimators of this process get: ``requested`` (a
    ``--blas-threads`` flag) if given, else $ZENVIO_BLAS_THREADS, else 1 — as each agent
    process of ``zenvio fleet`` runs (OMP_NUM_THREADS=1). 0 leaves BLAS as it starts
    (every core): on the small matrices of one agent, multi-threaded BLAS costs about 3x
    (issue #27)."""
    if requested is None:
        text = os.environ.get(BLAS_THREADS_ENV, "").strip()
        try:
            requested = int(text) if text else 1
        except ValueError:
            raise ValueError(f"${BLAS_THREADS_ENV}: expected an integer (0: no limit), got {text!r}") from None
    if requested < 0:
        raise ValueError(f"BLAS threads must be >= 0 (0: no limit), got {requested}")
    return requested


def limit_blas_threads(requested: int | None = None):
    """A context manager holding BLAS (OpenBLAS / MKL) and OpenMP (faiss' index search) to
    ``blas_threads(requested)`` threads, through threadpoolctl, while estimators run in this
    process — what OMP_NUM_THREADS=1 does for each agent process of ``zenvio fleet``; a
    no-op context for 0."""
    n = blas_threads(requested)
    return contextlib.nullcontext() if n == 0 else threadpool_limits(limits=n)


def add_blas_threads_arg(p) -> None:
    p.add_argument("--blas-threads", type=int, default=None, metavar="N",
                   help=f"BLAS threads while estimators run in this process (default ${BLAS_THREADS_ENV} or 1, as "
                        "every agent process of `zenvio fleet`; 0: no limit)")


def parse_seeds(text: str) -> list[int]:
    """'3' -> [3]; '0-4' -> [0..4]; '1,5,7' -> [1, 5, 7]."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ValueError(f"--seeds: expected K, A-B or A,B,C with integers, got {text!r}") from None
    return seeds


def _progress_printer(label: str, stream=None):
    """A tqdm bar on a terminal; a line every few seconds and per quarter off one (zenvio.console)."""
    return Progress(label, stream=stream)


def run_fleet(variant: str, sensors: list, options=None, quiet: bool = False, label: str = "") -> list[AgentRun]:
    """Every agent of ``sensors`` through ``variant``, in process (see run_seed)."""
    check_variant(variant)
    if variant in DISTRIBUTED and isinstance(options, FusionOptions) and options.frames == "shared" \
            and sensors and all(s.frame_mode == "own" for s in sensors):
        # as an agent process does (zenvio.agent.node_fusion): the frame mode comes from the source
        options = dataclasses.replace(options, frames="own")
    if variant in DISTRIBUTED or variant in CENTRALIZED:
        progress = None if quiet else _progress_printer(f"{label}fleet of {len(sensors)} [{variant}]")
        run = run_centralized if variant in CENTRALIZED else run_fleet_inprocess
        return run(variant, sensors, options, progress=progress)
    runs = []
    for s in sensors:
        progress = None if quiet else _progress_printer(f"{label}agent {s.agent_id} [{variant}]")
        runs.append(run_agent(variant, s, options, progress=progress))
    return runs


def run_seed(variant: str, sensors: list, truths: list, seed: int, options=None, quiet=False) -> SeedRun:
    """Run every agent of one source through ``variant``.

    Single-agent variants run one agent after another; distributed cooperative ones
    (zenvio.agent.fusion) run the fleet in lockstep with a modelled network delay; the
    centralized references (ce-*) one joint EKF over the whole fleet.
    """

    runs = run_fleet(variant, sensors, options, quiet, f"seed {seed} ")
    by_id = {t.agent_id: t for t in truths}
    missing = [s.agent_id for s in sensors if s.agent_id not in by_id]
    if missing:
        raise ValueError(f"no ground truth for agent(s) {missing}")
    return SeedRun(seed, runs, [by_id[s.agent_id] for s in sensors], sensors)


def simulated_seed_runs(variant: str, config, seeds: list[int], options=None, quiet=False) -> list[SeedRun]:
    """Simulate ``config`` with each seed and run the fleet on it."""

    out = []
    for seed in seeds:
        result = simulate(config, seed)
        sr = run_seed(variant, result.sensors, result.truth, seed, options, quiet)
        sr.landmarks = result.landmarks
        out.append(sr)
    return out


def recorded_seed_run(variant: str, path: str | Path, options=None, quiet=False) -> SeedRun:
    """Run the fleet on an MCAP recording written by ``zenvio sim``."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--input: no such recording: {path}")
    sensors = read_sensors(path)
    # a recording is one noise draw: the simulator's seed is in its scenario record; a
    # device's recording has none (seed 0)
    seed = read_scenario(path)["seed"] if has_truth(path) else 0
    if not has_truth(path):  # a device's (or `zenvio track`'s) recording: run, judge nothing
        return SeedRun(seed, run_fleet(variant, sensors, options, quiet), [None] * len(sensors), sensors)
    truths, landmarks = read_truth(path)
    sr = run_seed(variant, sensors, truths, seed, options, quiet)
    sr.landmarks = landmarks
    return sr


def dataset_seed_run(variant: str, paths: list, dataset_options: DatasetOptions | None = None, options=None,
                     quiet: bool = False) -> SeedRun:
    """Run the datasets (one agent each, ids 0, 1, ... in order) through the front-end and
    ``variant``. Each agent estimates in its own gravity-aligned frame from a static start;
    its ground truth, where the dataset has one, is mapped into that frame at the first
    estimate (ARCHITECTURE.md "Frames, time and ground truth")."""
    sensors, frontends = [], []
    for i, path in enumerate(paths):
        progress = None if quiet else _progress_printer(f"agent {i} front-end [{Path(path).name}]")
        s, fe = dataset_sensors(path, i, dataset_options, progress)
        sensors.append(s)
        frontends.append(fe)
    runs = run_fleet(variant, sensors, options, quiet)
    for s, run in zip(sensors, runs):
        if not len(run.estimates):
            log.warning("agent %d: never initialized: its IMU shows no still interval of the static "
                        "initialization's window (EstimatorOptions.static_window_s, static_gyro_thresh) and no "
                        "window in motion passed the dynamic initialization (dynamic_window_s, dynamic_*)",
                        s.agent_id)
    truths = []
    for path, s, run in zip(paths, sensors, runs):
        gt = read_asl_truth(path)
        ok = gt is not None and len(run.estimates)
        truths.append(truth_in_own_frame(gt, s.t0_ns, float(run.estimates.t[0]), s.agent_id) if ok else None)
    return SeedRun(0, runs, truths, sensors, frontends)


def frame_profile(run: AgentRun) -> dict:
    """Where an agent's frame time went (issue #27): per stage of
    zenvio.agent.fusion.cooperative.PROFILE_STAGES (a single-agent variant: propagation and
    own_update) its mean, median and p95 ms per frame; ``attributed``: the sum of the stage
    means over the mean frame time (each stage timed on its own, so below 1 by the untimed
    glue between them); ``outside_frame_ms``: per frame, what the runner does between frames
    (receiving and building shares: not in the frame time)."""
    n = len(run.frame_time_s)
    stages = {}
    for k, v in run.frame_profile_s.items():
        ms = 1e3 * np.asarray(v, float)
        stages[k] = ({"mean": float(ms.mean()), "median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))}
                     if len(ms) else {"mean": NAN, "median": NAN, "p95": NAN})
    frame_mean = 1e3 * float(np.mean(run.frame_time_s)) if n else NAN
    total = float(sum(v["mean"] for v in stages.values()))
    return {"stages_ms": stages, "stages_sum_ms": total, "frame_mean_ms": frame_mean,
            "attributed": total / frame_mean if n and frame_mean > 0 else NAN,
            "outside_frame_ms": {k: 1e3 * float(v) / max(n, 1) for k, v in (run.outside_frame_s or {}).items()}}


def report_for(variant: str, seed_runs: list[SeedRun]) -> dict:
    """The run report (ARCHITECTURE.md "Reports") for a list of seed runs."""

    per_seed = {}
    segments = shared_segments([(run.estimates, truth) for sr in seed_runs for run, truth in zip(sr.runs, sr.truths)])
    for sr in seed_runs:
        rows = []
        for k, (run, truth) in enumerate(zip(sr.runs, sr.truths)):
            row = evaluate_agent(
                run.estimates,
                truth,
                frame_times_s=run.frame_time_s,
                sim_duration_s=run.sim_duration_s,
                wall_s=run.wall_s,
                agent_id=run.agent_id,
                segments_m=segments,
            )
            row["id"] = run.agent_id
            budget = {k[len("budget_"):]: v for k, v in run.counters.items() if k.startswith("budget_")}
            if budget:   # FusionOptions.budget_ms: the keyframe queries deferred and dropped
                row["fusion_budget"] = budget
            if run.frame_profile_s:
                row["frame_profile"] = frame_profile(run)
            if sr.frontends is not None:  # an image source: what the front-end did
                fe = sr.frontends[k]
                row["frames"] = fe["frames"]
                row["frontend"] = {key: fe[key] for key in ("tracks_per_frame_mean", "ms_per_frame_mean",
                                                            "ms_per_frame_p95", "survival_mean", "skipped")}
            if sr.sensors and sr.sensors[0].frame_mode == "own" and run.variant.startswith("dc-"):
                # frames = "own": when this agent first aligned to each peer (own time, s).
                at = [v for k, v in run.counters.items() if k.startswith("aligned_peer") and k.endswith("_at_s")]
                row["peers_aligned"] = len(at)
                row["peers"] = len(sr.runs) - 1
                row["aligned_at_max_s"] = max(at) if len(at) == len(sr.runs) - 1 and at else float("nan")
            rows.append(row)
        per_seed[sr.seed] = rows
    frames = seed_runs[0].sensors[0].frame_mode if seed_runs and seed_runs[0].sensors else None
    return run_report(variant, per_seed, frames=frames, segments_m=segments)


def write_estimates(directory: Path, seed_runs: list[SeedRun], with_cov: bool = False) -> list[Path]:
    """Every agent's estimate as TUM files (zenvio.eval.estimate_files) in ``directory``, or,
    for several seeds, in ``directory/seed_<seed>/``; returns the files written."""
    paths = []
    for sr in seed_runs:
        folder = Path(directory) if len(seed_runs) == 1 else Path(directory) / f"seed_{sr.seed}"
        for run, truth, sensors in zip(sr.runs, sr.truths, sr.sensors):
            paths += write_estimate_files(folder, run.agent_id, run.estimates, truth, sensors.t0_ns, with_cov)
    return paths


def write_plots(out_dir: Path, seed_run: SeedRun, tag: str = "") -> list[Path]:
    """Trajectory, error and NEES plots of one seed run into ``out_dir``."""

    out_dir.mkdir(parents=True, exist_ok=True)
    ests = [r.estimates for r in seed_run.runs]
    paths = [out_dir / f"trajectories{tag}.png", out_dir / f"errors{tag}.png", out_dir / f"nees{tag}.png"]
    plot_trajectories(paths[0], ests, seed_run.truths,
                      title=f"{seed_run.runs[0].variant}: estimate vs truth (top view)")
    plot_errors(paths[1], ests, seed_run.truths)
    plot_nees(paths[2], ests, seed_run.truths)
    return paths


def simulate_record_and_evaluate(config, seed: int, variants: list[str], out: Path) -> dict[str, dict]:
    """Simulate once, record to ``out/recording.mcap``, run and judge every variant.

    Writes ``report_<variant>.json``, ``estimates/<variant>/agent_<id>.tum`` (with the truth,
    zenvio.eval.estimate_files) and ``plots/*_<variant>.png``; returns the reports.
    """

    print(f"  simulating (seed {seed}) ...", file=sys.stderr)
    result = simulate(config, seed)
    recording = out / "recording.mcap"
    write_recording(recording, result)
    print(f"  {len(result.sensors)} agents, recording -> {recording}", file=sys.stderr)
    print(f"  running variants: {', '.join(variants)}", file=sys.stderr)
    reports = {}
    for variant in variants:
        seed_run = run_seed(variant, result.sensors, result.truth, seed)
        reports[variant] = report_for(variant, [seed_run])
        write_json(out / f"report_{variant}.json", reports[variant])
        write_estimates(out / "estimates" / variant, [seed_run])
        write_plots(out / "plots", seed_run, tag=f"_{variant}")
    # The rerun recording shows the last (main) variant against truth, with the world.

    rrd = write_run_rrd(out / "run.rrd", [r.estimates for r in seed_run.runs], seed_run.truths, result.landmarks)
    print(f"  rerun recording -> {rrd} (open with: rerun {rrd})", file=sys.stderr)
    fox = write_run_mcap(out / "run.mcap", [r.estimates for r in seed_run.runs], seed_run.truths, result.landmarks,
                         [r.agent_id for r in seed_run.runs], own_frames=result.config.frames == "own")
    print(f"  Foxglove / rerun MCAP -> {fox}", file=sys.stderr)
    return reports


def main(args: argparse.Namespace) -> int:
    with limit_blas_threads(getattr(args, "blas_threads", None)):
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    check_variant(args.variant, what="--variant")
    options = None
    if getattr(args, "ci_weights", "fixed") != "fixed":
        if not is_distributed(args.variant):
            raise ValueError(f"--ci-weights applies to the distributed cooperative variants "
                             f"({', '.join(DISTRIBUTED)}), not {args.variant}")
        options = FusionOptions(weights=args.ci_weights)
    if getattr(args, "fusion_budget_ms", None):
        if not is_distributed(args.variant):
            raise ValueError(f"--fusion-budget-ms applies to the distributed cooperative variants "
                             f"({', '.join(DISTRIBUTED)}), not {args.variant}")
        options = dataclasses.replace(options or FusionOptions(), budget_ms=float(args.fusion_budget_ms))
    if args.estimates_cov and not args.estimates:
        raise ValueError("--estimates-cov adds covariance files beside --estimates DIR: give --estimates")
    if args.input and args.dataset:
        raise ValueError("--input and --dataset are two sources: give one")
    if (args.input or args.dataset) and args.seeds:
        raise ValueError("--seeds needs a simulated source: a recording or a dataset holds one noise draw")
    if args.self_init:
        if args.dataset:
            raise ValueError("--self-init: a dataset has no initial state and always initializes itself")
        if args.variant not in SINGLE_AGENT or options is not None:
            raise ValueError(f"--self-init applies to the single-agent variants ({', '.join(SINGLE_AGENT)}), "
                             f"not {args.variant}")
        options = EstimatorOptions(init_mode="auto")
    if args.dataset:
        seed_runs = [dataset_seed_run(args.variant, args.dataset, dataset_options_from_args(args), options,
                                      quiet=args.quiet)]
    elif args.input:
        seed_runs = [recorded_seed_run(args.variant, args.input, options, quiet=args.quiet)]
    else:
        config = config_from_args(args)
        seeds = parse_seeds(args.seeds) if args.seeds else [int(getattr(args, "seed", 0) or 0)]
        seed_runs = simulated_seed_runs(args.variant, config, seeds, options, quiet=args.quiet)
    if args.self_init:
        for sr in seed_runs:  # judged in the frame each estimator started itself in
            sr.truths = [agent_truth_from(t, float(r.estimates.t[0])) if t is not None and len(r.estimates) else t
                         for t, r in zip(sr.truths, sr.runs)]
    report = report_for(args.variant, seed_runs)
    if args.estimates:
        files = write_estimates(Path(args.estimates), seed_runs, args.estimates_cov)
        report["estimates"] = str(args.estimates)
        log.info("estimates: %d files -> %s", len(files), args.estimates)
    write_json(args.report, report)
    if args.mcap:  # the first seed, drawable in Foxglove and rerun (zenvio.eval.mcap_export)
        export_run_mcap(args.mcap, seed_runs[0])
    judged = all(t is not None for t in seed_runs[0].truths)
    if args.plots and judged:
        write_plots(Path(args.plots), seed_runs[0])
    elif args.plots:
        print(f"no plots written to {args.plots}: they draw the estimate against ground truth, which the "
              "source lacks", file=sys.stderr)
    avg = report.get("average", {})
    if args.dataset:
        for row in report["agents"]:
            fe = row.get("frontend", {})
            print(f"agent {row['id']}: {row.get('frames', 0):.0f} frames, {fe.get('tracks_per_frame_mean', 0):.0f} "
                  f"tracks per frame, front-end {fe.get('ms_per_frame_mean', float('nan')):.1f} ms per frame, "
                  f"skipped {fe.get('skipped', {})}", file=sys.stderr)
    if not any(t is not None for r in seed_runs for t in r.truths):
        print(f"{args.variant}: not judged (no ground truth in the source) over {len(seed_runs)} seed(s) "
              f"-> {args.report}")
        return 0
    print(
        f"{args.variant}: ATE {avg.get('ate_pos_m', float('nan')):.3f} m / "
        f"{avg.get('ate_rot_deg', float('nan')):.3f} deg, NEES pos {avg.get('nees_pos', float('nan')):.2f} "
        f"ori {avg.get('nees_ori', float('nan')):.2f} over {len(seed_runs)} seed(s) -> {args.report}"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="run the whole fleet in one process and evaluate it",
        description="Run every agent of a simulated or recorded source through one estimator "
        "variant, deterministically, and write the report JSON.",
    )
    p.add_argument("--input", metavar="FILE.mcap", help="a recording from `zenvio sim` (instead of simulating)")
    add_dataset_args(p)
    add_source_args(p)
    p.add_argument("--seeds", metavar="A-B", help="Monte Carlo seeds (simulated sources only), e.g. 0-19")
    p.add_argument("--variant", default="indp-slam", help="estimator variant (default indp-slam)")
    p.add_argument("--report", required=True, metavar="FILE.json", help="where to write the report")
    p.add_argument("--plots", metavar="DIR", help="also write PNG plots of the first seed here")
    p.add_argument("--mcap", metavar="FILE.mcap", help="also write the first seed's estimates (with truth and "
                   "landmarks when the source has them) as Foxglove-schema MCAP, for Foxglove and rerun")
    add_estimates_args(p)
    p.add_argument("--self-init", action="store_true",
                   help="single-agent variants on a simulated or recorded source: ignore its initial state and let "
                        "each estimator initialize itself (at rest, or in motion from a window of tracks and IMU); "
                        "judged in the gravity-aligned frame it started in")
    p.add_argument("--ci-weights", choices=CLI_WEIGHTS, default="fixed",
                   help="cooperative variants: CI weights fixed (the paper's, default) or optimized per "
                        "update (trace / log-determinant of the posterior)")
    p.add_argument("--fusion-budget-ms", type=float, default=None, metavar="MS",
                   help="cooperative variants: per-frame budget of the keyframe queries (matching and "
                        "verification against the others' live and past keyframes); what does not fit "
                        "waits, oldest first, in a bounded queue (default: none, every query in its frame)")
    add_blas_threads_arg(p)
    p.set_defaults(func=main)
