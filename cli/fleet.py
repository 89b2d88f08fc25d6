"""``zenvio fleet``: the fleet of ``zenvio run``, one OS process per agent, over Zenoh.

Agents are spawned (never forked: zenoh sessions do not survive fork) in their own
process groups, as peers on loopback endpoints with multicast scouting off; agent k
listens on its own free port and connects to the ones before it (gossip does the rest).
Each waits, through liveliness, for all the others before its source starts, so no
early message is lost. The parent shows progress from the agents' event files, collects
their reports and trajectories, and evaluates them against the recording's ground truth
through ``eval`` (the fleet itself never reads truth). Children are terminated at the end
and on SIGINT / SIGTERM (SIGTERM to each process group, SIGKILL after a grace period).
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

import zenvio.eval.report as er
from zenvio.agent.dataset_sensors import add_dataset_args
from zenvio.agent.fusion.options import CLI_WEIGHTS
from zenvio.agent.variants import DISTRIBUTED, SINGLE_AGENT, check_variant, is_distributed
from zenvio.cli.live_view import LiveFleetView, attach_live_view
from zenvio.eval.estimate_files import add_estimates_args, write_estimate_files
from zenvio.eval.report import mean_dicts, merged_frame_metrics, merged_map_metrics, write_json
from zenvio.lifecycle import run_one
from zenvio.protocol.foxglove_live import add_foxglove_arg, view_from_args
from zenvio.protocol.keys import fleet_all_key, validate_name
from zenvio.protocol.recording import read_sensors
from zenvio.protocol.traffic import record
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sensors import PoseEstimates
from zenvio.sim.cli import add_source_args, config_from_args
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

GRACE_S = 10.0
HUB_GRACE_S = 30.0  # the hub's last consolidation (a 4-dof merge of everything) takes several s


@dataclass
class FleetOptions:
    variant: str = "indp-slam"
    fleet: str = "fleet"
    speed: float | None = None  # None: as fast as possible
    state_hz: float = 2.0
    keyframe_hz: float = 2.0
    window_s: float = 1.0
    hub: bool = False
    record: str | None = None
    workdir: str | None = None
    quiet: bool = False
    synthetic_s: float | None = None  # wiring runs: synthetic sources, no estimator, no evaluation
    hub_consolidation_s: float = 2.0  # with hub: consolidation period of the hub process
    extra_hub_args: list[str] = field(default_factory=list)
    extra_agent_args: list[str] = field(default_factory=list)
    # Cooperative variants (zenvio.agent.node_fusion.run_cooperative_source): share rate, network
    # impairment of every agent's incoming peer messages, lockstep lead (sensor time).
    share_hz: float = 1.4
    drop_prob: float = 0.0
    delay_ms: float = 0.0
    impair_seed: int = 0
    max_lead_s: float = 0.6
    ci_weights: str = "fixed"  # zenvio.agent.fusion.options.FusionOptions.weights
    # Dataset folders (one agent each, ids 0, 1, ...): each agent process tracks its own images
    datasets: list[str] = field(default_factory=list)
    camera: str = "cam0"
    calibration: str | None = None
    image_topic: str | None = None  # an MCAP dataset's channels (zenvio.sources.mcap_bag; None: the single one)
    imu_topic: str | None = None
    # TUM files of every agent's estimate (zenvio.eval.estimate_files), +covariance files
    estimates: str | None = None
    estimates_cov: bool = False

    def __post_init__(self):
        if self.variant.startswith("ce-"):
            # one joint EKF over every agent cannot be split into agent processes
            raise ValueError(f"--variant {self.variant}: the centralized references run in one process; "
                             f"use `zenvio run --variant {self.variant}`")
        if not 0.0 <= self.drop_prob < 1.0:
            raise ValueError(f"--drop {self.drop_prob!r}: must be in [0, 1)")
        for name, flag in (("share_hz", "--share-hz"), ("delay_ms", "--delay-ms"), ("max_lead_s", "--max-lead")):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{flag} {getattr(self, name)!r}: must be >= 0")


class Fleet:
    """Spawned agent processes and their files; ``shutdown()`` leaves no orphans."""

    def __init__(self, recording: Path, agent_ids: list[int], options: FleetOptions, workdir: Path):
        validate_name(options.fleet, "fleet")
        # Children run with another cwd (the package root): every path handed to them is absolute.
        recording = Path(recording).resolve() if recording is not None else None
        self.recording, self.agent_ids, self.options, self.workdir = recording, agent_ids, options, \
            Path(workdir).resolve()
        self.ports = [free_tcp_port() for _ in agent_ids]
        self.procs: dict[int, subprocess.Popen] = {}
        self.extra_connect: list[int] = []
        self.hub_proc: subprocess.Popen | None = None
        self.hub_port = free_tcp_port() if options.hub else None
        self._lock = threading.Lock()

    def files(self, aid: int) -> dict[str, Path]:
        d = self.workdir
        return {k: d / f"agent_{aid}.{ext}" for k, ext in
                (("events", "jsonl"), ("report", "json"), ("estimates", "npz"), ("log", "log"))}

    def command(self, i: int, aid: int) -> list[str]:
        o, f = self.options, self.files(aid)
        if o.synthetic_s is not None:
            source = ["--synthetic", str(o.synthetic_s)]
        elif o.datasets:
            source = ["--dataset", str(Path(o.datasets[i]).resolve()), "--camera", o.camera]
            source += ["--calibration", str(Path(o.calibration).resolve())] if o.calibration else []
            source += ["--image-topic", o.image_topic] if o.image_topic else []
            source += ["--imu-topic", o.imu_topic] if o.imu_topic else []
        else:
            source = ["--input", str(self.recording)]
        cmd = [sys.executable, "-m", "zenvio.agent.node_cli", *source, "--agent", str(aid),
               "--fleet", o.fleet, "--variant", o.variant, "--listen", loopback_endpoint(self.ports[i]),
               "--wait-peers", str(len(self.agent_ids) - 1), "--state-hz", str(o.state_hz),
               "--keyframe-hz", str(o.keyframe_hz), "--window-s", str(o.window_s),
               "--events", str(f["events"]), "--report", str(f["report"]), "--estimates", str(f["estimates"]),
               "--linger", "1.0", "--exit-with-parent", str(os.getpid())]
        cmd += ["--fast"] if o.speed is None else ["--speed", str(o.speed)]

        if o.synthetic_s is None and is_distributed(o.variant):
            cmd += ["--share-hz", str(o.share_hz), "--drop", str(o.drop_prob), "--delay-ms", str(o.delay_ms),
                    "--impair-seed", str(o.impair_seed), "--max-lead", str(o.max_lead_s),
                    "--ci-weights", o.ci_weights]
        for p in [*self.ports[:i], *self.extra_connect]:
            cmd += ["--connect", loopback_endpoint(p)]
        return cmd + list(o.extra_agent_args)

    def hub_files(self) -> dict[str, Path]:
        d = self.workdir
        return {"data": d / "hub", "events": d / "hub.jsonl", "report": d / "hub.json", "log": d / "hub.log",
                "merge": d / "hub" / "merge_latest.json"}

    def hub_command(self) -> list[str]:
        o, f = self.options, self.hub_files()
        return [sys.executable, "-m", "zenvio.hub.service.cli", "--fleet", o.fleet, "--data-dir", str(f["data"]),
                "--listen", loopback_endpoint(self.hub_port), "--events", str(f["events"]),
                "--report", str(f["report"]), "--consolidation-period", str(o.hub_consolidation_s),
                "--exit-with-parent", str(os.getpid()), *o.extra_hub_args]

    def _start_hub(self, env: dict, root: str, timeout_s: float = 30.0) -> None:
        """The hub first (agents connect to it), waited for until it is ready."""
        f = self.hub_files()
        for k in ("events", "report"):
            f[k].unlink(missing_ok=True)
        with self._lock:
            self.hub_proc = subprocess.Popen(self.hub_command(), cwd=root, env=env, stdin=subprocess.DEVNULL,
                                             stdout=subprocess.DEVNULL, stderr=open(f["log"], "wb"),
                                             start_new_session=True)
        self.extra_connect.append(self.hub_port)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if f["events"].exists() and '"ready"' in f["events"].read_text(encoding="utf-8"):
                return
            if self.hub_proc.poll() is not None:
                raise RuntimeError(f"the hub exited with {self.hub_proc.returncode}; log in {f['log']}")
            time.sleep(0.05)
        raise RuntimeError(f"the hub was not ready after {timeout_s:.0f} s; log in {f['log']}")

    def start(self) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        if self.options.hub:
            self._start_hub(env, root)
        for i, aid in enumerate(self.agent_ids):
            f = self.files(aid)
            for k in ("events", "report", "estimates"):
                f[k].unlink(missing_ok=True)
            with self._lock:
                # Own session = own process group: one killpg reaches the agent and anything it starts.
                self.procs[aid] = subprocess.Popen(
                    self.command(i, aid), cwd=root, env=env, stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL, stderr=open(f["log"], "wb"), start_new_session=True)

    def progress(self) -> dict[int, tuple[int, int]]:
        out = {}
        for aid in self.agent_ids:
            path = self.files(aid)["events"]
            k = n = 0
            if path.exists():
                for line in path.read_text(encoding="utf-8").splitlines():
                    try:
                        e = json.loads(line)
                    except ValueError:
                        continue
                    if e.get("event") == "progress":
                        k, n = e["frame"], e["frames"]
            out[aid] = (k, n)
        return out

    def running(self) -> bool:
        with self._lock:
            return any(p.poll() is None for p in self.procs.values())

    def shutdown(self, grace_s: float = GRACE_S) -> None:
        """SIGTERM every process group still alive, SIGKILL whatever survives the grace."""
        with self._lock:
            procs = list(self.procs.values()) + ([self.hub_proc] if self.hub_proc is not None else [])
        for p in procs:
            if p.poll() is None:
                _killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        hub_deadline = time.monotonic() + max(grace_s, HUB_GRACE_S)
        for p in procs:
            end = hub_deadline if p is self.hub_proc else deadline
            try:
                p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in procs:
            # Also reap the group if the leader exited but left children behind.
            _killpg(p.pid, signal.SIGKILL)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass


def _killpg(pgid: int, sig) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def agent_ids_of(recording: Path) -> list[int]:
    return [int(s.agent_id) for s in read_sensors(recording)]


def evaluate(recording: Path, variant: str, results: dict[int, dict]) -> dict:
    """The fleet report: eval judges each agent's trajectory against the recording's truth.

    results: {agent id: {"estimates": PoseEstimates, "frame_time_s", "sim_duration_s",
    "wall_s", "bandwidth"}}.
    """

    if hasattr(er, "evaluate_recording"):
        return er.evaluate_recording(recording, variant, results)
    # Ground truth may be read only by eval / sim code (ARCHITECTURE.md); until eval offers a
    # recording-level entry point the fleet report carries no accuracy metrics.

    logging.getLogger(__name__).warning(
        "zenvio.eval.report.evaluate_recording is missing: fleet report without accuracy metrics")
    rows = []
    for aid, r in sorted(results.items()):
        ft = np.asarray(r["frame_time_s"]) * 1e3
        rows.append({"id": aid, "bandwidth": r["bandwidth"], "wall_s": r["wall_s"],
                     "realtime_factor": r["sim_duration_s"] / r["wall_s"] if r["wall_s"] > 0 else float("nan"),
                     "frame_time_ms": {"median": float(np.median(ft)) if len(ft) else float("nan"),
                                       "p95": float(np.percentile(ft, 95)) if len(ft) else float("nan")}})
    return er.run_report(variant, {0: rows})


def load_estimates(path: Path):
    """(PoseEstimates, frame_time_s, wall_s, sim_duration_s, t0_ns) of an agent's .npz."""
    with np.load(path) as z:
        est = PoseEstimates(z["t"], z["q_ItoG"], z["p_IinG"], z["covariance"])
        t0_ns = int(z["t0_ns"]) if "t0_ns" in z.files else 0
        return est, z["frame_time_s"], float(z["wall_s"]), float(z["sim_duration_s"]), t0_ns


def run_fleet(recording: Path, options: FleetOptions, stop: threading.Event | None = None) -> dict:
    """Run every agent of ``recording`` as its own process; returns {"report", "exit_codes", ...}."""
    stop = stop or threading.Event()
    workdir = Path(options.workdir).resolve() if options.workdir else Path(tempfile.mkdtemp(prefix="zenvio-fleet-"))
    workdir.mkdir(parents=True, exist_ok=True)
    if isinstance(recording, int):  # synthetic wiring run with this many agents
        ids, recording = list(range(recording)), None
    elif options.datasets:  # one agent per dataset folder
        ids, recording = list(range(len(options.datasets))), None
    else:
        recording = Path(recording).resolve()
        if not recording.is_file():
            raise FileNotFoundError(f"--input: no such recording: {recording}")
        ids = agent_ids_of(recording)
    fleet = Fleet(recording, ids, options, workdir)
    recorder = None
    if options.record:
        recorder = _Recorder(options.fleet, Path(options.record))
        fleet.extra_connect.append(recorder.port)
        recorder.start()
    t0 = time.monotonic()
    try:
        fleet.start()
        last = 0.0
        # One line rewritten in place on a terminal; a line every 5 s in a log file.
        tty = sys.stderr.isatty()
        period = 1.0 if tty else 5.0
        while fleet.running() and not stop.is_set():
            stop.wait(0.1)
            if not options.quiet and time.monotonic() - last > period:
                last = time.monotonic()
                prog = fleet.progress()
                text = "  ".join(f"agent {a}: {k}/{n}" for a, (k, n) in prog.items())
                print(f"{chr(13) if tty else ''}[fleet {time.monotonic() - t0:6.1f} s] {text}",
                      end="" if tty else "\n", file=sys.stderr, flush=True)
        if not options.quiet and tty:
            print(file=sys.stderr)
    finally:
        fleet.shutdown()
        if recorder is not None:
            recorder.stop()
    codes = {aid: p.returncode for aid, p in fleet.procs.items()}
    hub_summary = _hub_summary(fleet) if options.hub else None
    results, agent_reports = {}, {}
    for aid in ids:
        f = fleet.files(aid)
        if not f["report"].exists():
            continue
        rep = json.loads(f["report"].read_text(encoding="utf-8"))
        agent_reports[aid] = rep
        if not f["estimates"].exists():
            continue
        est, ft, wall_s, dur, t0_ns = load_estimates(f["estimates"])
        results[aid] = {"estimates": est, "frame_time_s": ft, "sim_duration_s": dur, "wall_s": wall_s,
                        "bandwidth": rep["bandwidth"], "t0_ns": t0_ns}
    if not results or stop.is_set():
        report = {"variant": options.variant, "agents": [], "average": {}}
    elif options.datasets:
        report = er.evaluate_datasets(options.datasets, options.variant, results)
    else:
        report = evaluate(recording, options.variant, results)
    report["mode"] = "fleet"
    report["fleet"] = {"name": options.fleet, "workdir": str(workdir),
                       "exit_codes": {str(k): v for k, v in codes.items()},
                       "interrupted": stop.is_set(), "wall_s": time.monotonic() - t0,
                       "record": options.record}
    if not report.get("agents"):
        report["agents"] = [{"id": aid, "bandwidth": rep["bandwidth"]} for aid, rep in sorted(agent_reports.items())]
        report["average"] = mean_dicts([{"bandwidth": r["bandwidth"]} for r in report["agents"]])
    for row in report.get("agents", []):
        rep = agent_reports.get(int(row["id"]), {})
        row["received"] = rep.get("received", {})
        row["rejected_total"] = rep.get("rejected_total", 0)
        row["frames_done"] = rep.get("frames_done")
        for key in ("counters", "shares", "impairment", "frames", "frontend"):
            if key in rep:
                row[key] = rep[key]
    if options.estimates and results:
        truths = er.truths_of_datasets(options.datasets, results) if options.datasets else \
            er.truths_of_recording(recording) if recording is not None else {}
        for aid, r in sorted(results.items()):
            write_estimate_files(options.estimates, aid, r["estimates"], truths.get(int(aid)), r["t0_ns"],
                                 options.estimates_cov)
        report["estimates"] = str(options.estimates)
    if hub_summary is not None:
        report["hub"] = hub_summary
        _merge_into_rows(report.get("agents", []), hub_summary, results)
        if hub_summary.get("merge") and results and recording is not None:
            # Judged against the recording's truth inside eval (ARCHITECTURE.md: merged-frame ATE).

            merged = merged_frame_metrics(recording, results, hub_summary["merge"])
            for row in report.get("agents", []):
                row["merged_frame"] = merged.get(int(row["id"]), {"merged": False})
            placed = [m for m in merged.values() if m.get("merged")]
            if placed:
                report["average"]["merged_frame"] = {
                    "agents_merged": len(placed),
                    "ate_pos_m": float(np.mean([m["ate_pos_m"] for m in placed])),
                    "ate_rot_deg": float(np.mean([m["ate_rot_deg"] for m in placed])),
                }
            # the hub's product: its merged map (CM refinement), judged as it is, no fitting
            mmap = merged_map_metrics(recording, results, Path(hub_summary["data_dir"]) / "merged_map")
            for row in report.get("agents", []):
                if int(row["id"]) in mmap:
                    row["merged_map"] = mmap[int(row["id"])]
            if mmap:
                vals = list(mmap.values())
                report["average"]["merged_map"] = {
                    "agents": len(vals), "keyframes": int(sum(v["keyframes"] for v in vals)),
                    "map_ate_pos_m": float(np.mean([v["map_ate_pos_m"] for v in vals])),
                    "own_ate_pos_m": float(np.mean([v.get("own_ate_pos_m", np.nan) for v in vals])),
                }
    return {"report": report, "exit_codes": codes, "workdir": workdir, "pids": [p.pid for p in fleet.procs.values()]}


def _hub_summary(fleet: Fleet) -> dict:
    """What the hub process left: its status report and the last MergeResult it published."""
    f = fleet.hub_files()
    out = {"exit_code": fleet.hub_proc.returncode if fleet.hub_proc is not None else None,
           "data_dir": str(f["data"])}
    if f["report"].exists():
        st = json.loads(f["report"].read_text(encoding="utf-8"))
        out.update(windows_stored=st["stored"]["window"], keyframes_stored=st["stored"]["keyframe"],
                   recovered_total=st["recovered_total"], merges=st["merges"], rejected_total=st["rejected_total"],
                   query_latency_s=st["query_latency_s"], rss_bytes=st["rss_bytes"])
    if f["merge"].exists():
        out["merge"] = json.loads(f["merge"].read_text(encoding="utf-8"))
    return out


def _merge_into_rows(rows: list, hub: dict, results: dict) -> None:
    """Per agent: its transform into the merge's root frame and, with its trajectory, its
    final position in that common frame (the hub's Initialization-level merge)."""

    merge = hub.get("merge")
    if not merge:
        return
    for row in rows:
        tr = merge["transforms"].get(str(row["id"]))
        if tr is None:
            row["merge"] = {"root": merge["root"], "merged": False}
            continue
        R = Rotation.from_quat(tr["q_AtoRoot"])
        row["merge"] = {"root": merge["root"], "merged": True, "seq": merge["seq"], **tr}
        res = results.get(int(row["id"]))
        if res is not None and len(res["estimates"].t):
            est = res["estimates"]
            row["merge"]["final_p_IinRoot"] = (R.apply(est.p_IinG[-1]) + np.asarray(tr["p_AinRoot"])).tolist()
            row["merge"]["final_q_ItoRoot"] = (R * Rotation.from_quat(est.q_ItoG[-1])).as_quat().tolist()
            an = merge.get("anchors", {}).get(str(row["id"]))
            if an is not None:  # through the session anchor: onto the merged map (MergeResult.anchors)
                Ra = Rotation.from_quat(an["q_AtoSession"])
                p_ses = Ra.apply(est.p_IinG[-1]) + np.asarray(an["p_AinSession"])
                row["merge"]["final_p_IinSession"] = p_ses.tolist()


class _Recorder:
    """`zenvio record zv/<fleet>/**` in a thread of the fleet process, with its own session."""

    def __init__(self, fleet_name: str, out: Path):
        self.fleet_name, self.out = fleet_name, out
        self.port = free_tcp_port()
        self._stop, self._ready = threading.Event(), threading.Event()
        self._thread = None
        self.stats = None
        self._session = None

    def start(self) -> None:
        self._session = zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(self.port)])))

        def work():
            self.stats = record(self._session, [fleet_all_key(self.fleet_name)], self.out, self._stop,
                                ready=self._ready)

        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()
        self._ready.wait(5)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self._session.close()


def _source_recording(args, workdir: Path):
    if args.synthetic_agents:
        return int(args.synthetic_agents)
    if args.dataset:
        return None  # the agents read their dataset folders themselves
    if args.input:
        return Path(args.input).resolve()

    path = workdir / "recording.mcap"
    write_recording(path, simulate(config_from_args(args), int(getattr(args, "seed", 0) or 0)))
    return path


def main(args) -> int:
    check_variant(args.variant, SINGLE_AGENT + DISTRIBUTED, "--variant")
    # absolute: the agents and the hub run with another cwd
    workdir = Path(args.workdir).resolve() if args.workdir else Path(tempfile.mkdtemp(prefix="zenvio-fleet-"))
    workdir.mkdir(parents=True, exist_ok=True)
    options = FleetOptions(variant=args.variant, fleet=args.fleet, speed=None if args.fast else args.speed,
                           state_hz=args.state_hz, keyframe_hz=args.keyframe_hz, window_s=args.window_s,
                           record=str(Path(args.record).resolve()) if args.record else None,
                           workdir=str(workdir), quiet=args.quiet,
                           synthetic_s=args.synthetic if args.synthetic_agents else None, hub=args.hub,
                           hub_consolidation_s=args.hub_consolidation, share_hz=args.share_hz,
                           drop_prob=args.drop, delay_ms=args.delay_ms, impair_seed=args.impair_seed,
                           max_lead_s=args.max_lead, ci_weights=args.ci_weights, datasets=list(args.dataset),
                           camera=args.camera, calibration=args.calibration,
                           image_topic=args.image_topic, imu_topic=args.imu_topic,
                           estimates=str(Path(args.estimates).resolve()) if args.estimates else None,
                           estimates_cov=args.estimates_cov)
    if args.estimates_cov and not args.estimates:
        raise ValueError("--estimates-cov adds covariance files beside --estimates DIR: give --estimates")
    if args.dataset and args.input:
        raise ValueError("--input and --dataset are two sources: give one")
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    fox = view_from_args(args, "zenvio fleet")  # --foxglove: the fleet's traffic served live
    live = LiveFleetView(fox, options.fleet) if fox is not None else None
    attach_live_view(options, live)  # the agents and the hub connect to the view's session
    if fox is not None:
        print(f"zenvio fleet: Foxglove live view on {fox.url}", file=sys.stderr, flush=True)
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        recording = _source_recording(args, workdir)
        out = run_fleet(recording, options, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if live is not None:
            live.close()
    write_json(args.report, out["report"])
    if stop.is_set():
        print("zenvio fleet: interrupted; agents stopped", file=sys.stderr)
        return 130
    bad = {a: c for a, c in out["exit_codes"].items() if c != 0}
    if bad:  # no accuracy line: it would read "ATE nan m"
        _print_failures(bad, Path(out["workdir"]))
        return 1
    avg = out["report"].get("average", {})
    ate = f"ATE {avg['ate_pos_m']:.3f} m, " if "ate_pos_m" in avg else "no ATE (no estimates judged), "
    print(f"{args.variant} (fleet of {len(out['exit_codes'])}): {ate}"
          f"uplink {avg.get('bandwidth', {}).get('sent_Bps', float('nan')) / 1e3:.1f} kB/s per agent -> {args.report}")
    for row in out["report"].get("agents", []):  # beside the accuracy, what it cost per frame
        ft = row.get("frame_time_ms") or {}
        if ft.get("n"):
            a = f"ATE {row['ate_pos_m']:.3f} m, " if row.get("ate_pos_m") is not None else ""
            p95 = ft.get("p95", float("nan"))
            print(f"  agent {row['id']}: {a}frame time median {ft['median']:.1f} ms, p95 {p95:.1f} ms", file=sys.stderr)
    hub = out["report"].get("hub")
    if hub is not None:
        merge = hub.get("merge") or {}
        mm = avg.get("merged_map")
        if mm:
            print(f"hub's merged map: ATE {mm['map_ate_pos_m']:.3f} m over {mm['keyframes']} keyframes "
                  f"(the agents' own estimates there: {mm['own_ate_pos_m']:.3f} m)", file=sys.stderr)
        print(f"hub: {sum(hub.get('windows_stored', {}).values())} windows stored, recovered "
              f"{hub.get('recovered_total', 0)}, {hub.get('merges', 0)} merges; last merge root "
              f"{merge.get('root')} with {sorted(merge.get('transforms', {}))}", file=sys.stderr)
    if hub is not None and hub.get("exit_code") not in (0, None):
        print(f"zenvio fleet: the hub exited with {hub['exit_code']}; log in {out['workdir']}/hub.log", file=sys.stderr)
        return 1
    return 0


def _print_failures(bad: dict[int, int], workdir: Path) -> None:
    """One line naming the failed agents, their exit codes and logs; then each log's last line."""
    logs = {aid: workdir / f"agent_{aid}.log" for aid in sorted(bad)}
    what = ", ".join(f"agent {aid} (exit {bad[aid]})" for aid in sorted(bad))
    print(f"zenvio fleet: error: {len(bad)} agent(s) failed: {what}; logs: "
          f"{', '.join(str(p) for p in logs.values())}", file=sys.stderr)
    for aid, path in logs.items():
        try:
            lines = [ln for ln in path.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
        except OSError:
            continue
        if lines:
            print(f"  agent {aid}: {lines[-1].strip()[:300]}", file=sys.stderr)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fleet", help="the fleet, one OS process per agent, over Zenoh",
        description="Run every agent of a simulated or recorded source as its own process (peers on loopback, "
        "multicast scouting off), show progress, and write one report.")
    p.add_argument("--input", metavar="FILE.mcap", help="a recording from `zenvio sim` (instead of simulating)")
    add_dataset_args(p)
    add_source_args(p)
    p.add_argument("--variant", default="indp-slam", help="estimator variant (default indp-slam)")
    p.add_argument("--hub", action="store_true", help="also run the hub process (`zenvio hub`)")
    p.add_argument("--hub-consolidation", type=float, default=2.0, metavar="S",
                   help="with --hub: the hub's consolidation period, s")
    p.add_argument("--record", metavar="FILE.mcap", help="record the fleet's Zenoh traffic here")
    add_estimates_args(p)
    p.add_argument("--report", required=True, metavar="FILE.json", help="where to write the report")
    p.add_argument("--fleet", default="fleet", help="fleet name on the wire")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, help="pace sources at X times real time")
    pace.add_argument("--fast", action="store_true", help="as fast as possible (the default)")
    p.add_argument("--state-hz", type=float, default=2.0)
    p.add_argument("--keyframe-hz", type=float, default=2.0)
    p.add_argument("--window-s", type=float, default=1.0)
    coop = p.add_argument_group("cooperative variants (dc-*)")
    coop.add_argument("--share-hz", type=float, default=1.4, help="each agent's share rate, Hz of sensor time")
    coop.add_argument("--ci-weights", choices=CLI_WEIGHTS, default="fixed",
                      help="CI weights: fixed (the paper's, default) or optimized per update (trace / det)")
    coop.add_argument("--drop", type=float, default=0.0, metavar="P",
                      help="every agent drops incoming peer state/keyframe/window messages with probability P")
    coop.add_argument("--delay-ms", type=float, default=0.0, metavar="MS",
                      help="peers' shares reach the filter MS ms (sensor time) after they were made")
    coop.add_argument("--impair-seed", type=int, default=0, help="seed of the --drop draws")
    coop.add_argument("--max-lead", type=float, default=0.6, metavar="S",
                      help="lockstep: an agent runs at most S s of sensor time ahead of the peers it hears "
                      "(0 = off; default 0.6)")
    p.add_argument("--workdir", metavar="DIR", help="keep agents' logs, reports and trajectories here")
    add_foxglove_arg(p)
    # -q/--quiet: the top-level flag (zenvio.lifecycle), accepted after the subcommand too
    p.add_argument("--synthetic-agents", type=int, metavar="N",
                   help="wiring run: N agents with synthetic sources (no estimator, no evaluation)")
    p.add_argument("--synthetic", type=float, default=10.0, metavar="S", help="length of the synthetic sources, s")
    p.set_defaults(func=main)


def standalone(argv=None) -> int:
    """``python -m zenvio.fleet ARGS`` = ``zenvio fleet ARGS`` (how launchers and tests start it)."""

    return run_one(register, "fleet", argv)


if __name__ == "__main__":
    sys.exit(standalone())
