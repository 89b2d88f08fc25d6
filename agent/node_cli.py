"""``zenvio agent``: one agent as a long-running Zenoh process (agent/node.py).

``register`` adds the subcommand (zenvio.cli.main); ``python -m zenvio.agent.node_cli ARGS``
runs it alone, as fleets start their agents.
"""
from __future__ import annotations

import contextlib
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from zenvio.agent.dataset_sensors import add_dataset_args, dataset_options_from_args, dataset_sensors
from zenvio.agent.fusion.options import CLI_WEIGHTS, FusionOptions
from zenvio.agent.node import AgentNode, NodeOptions, run_source, run_synthetic, run_zenoh_source
from zenvio.agent.node_fusion import run_cooperative_source
from zenvio.agent.shares import ShareAssembler
from zenvio.agent.variants import DISTRIBUTED, SINGLE_AGENT, check_variant, is_distributed
from zenvio.console import Progress
from zenvio.lifecycle import EventLog, add_exit_with_parent_arg, run_one, stop_event
from zenvio.protocol.foxglove_live import add_foxglove_arg, view_from_args
from zenvio.protocol.messages import AgentInfo
from zenvio.protocol.recording import read_sensors
from zenvio.protocol.zenoh_config import add_zenoh_args, zenoh_options_from_args
from zenvio.sim.cli import add_source_args, config_from_args
from zenvio.sim.simulate import simulate
from zenvio.trajectory_files import write_agent_estimates

log = logging.getLogger(__name__)


def _speed(args) -> float | None:
    if args.fast:
        return None
    if not args.speed > 0:
        raise ValueError(f"--speed {args.speed}: must be > 0")
    return args.speed


def load_agent_sensors(args):
    """(AgentSensors, front-end report or None) for --agent: from --dataset PATH (its images
    through the front-end), --input FILE.mcap, or the live simulator."""
    if args.dataset:
        if len(args.dataset) > 1 or args.input:
            raise ValueError("zenvio agent: one source — one --dataset, or --input")
        return dataset_sensors(args.dataset[0], int(args.agent), dataset_options_from_args(args))
    if args.input:
        path = Path(args.input)
        if not path.is_file():
            raise FileNotFoundError(f"--input: no such recording: {path}")
        sensors = read_sensors(path)
    else:
        sensors = simulate(config_from_args(args), int(getattr(args, "seed", 0) or 0)).sensors
    for s in sensors:
        if int(s.agent_id) == int(args.agent):
            return s, None
    raise ValueError(f"--agent {args.agent}: the source has agents {[s.agent_id for s in sensors]}")


def write_estimates(path, run, t0_ns: int = 0, agent_id="0", with_cov: bool = False) -> list[Path]:
    """The run's estimates: a path ending in ``.npz`` gets every array (what ``zenvio fleet``
    reads back), any other path is a folder that gets ``agent_<id>.tum`` (and with
    ``with_cov`` ``agent_<id>_cov.txt``, OpenVINS' covariance columns) with every estimate
    on the source's clock (zenvio.trajectory_files.estimate_path). ``t0_ns``: the source
    clock at t = 0 (a dataset's epoch). -> the files written."""
    est = run.estimates
    if str(path).endswith(".npz"):
        np.savez(path, t=est.t, q_ItoG=est.q_ItoG, p_IinG=est.p_IinG, covariance=est.covariance,
                 frame_time_s=run.frame_time_s, wall_s=run.wall_s, sim_duration_s=run.sim_duration_s,
                 t0_ns=np.int64(t0_ns))
        return [Path(path)]
    return write_agent_estimates(path, agent_id, np.asarray(est.t, dtype=float) + int(t0_ns) * 1e-9,
                                 est.p_IinG, est.q_ItoG, est.covariance if with_cov else None)


def _rate(nbytes: float) -> str:
    for unit in ("B", "kB", "MB"):
        if nbytes < 1000 or unit == "MB":
            return f"{nbytes:.0f} {unit}/s" if unit == "B" else f"{nbytes:.1f} {unit}/s"
        nbytes /= 1000
    return ""


def agent_status(node: AgentNode, label: str, sensors=None, synthetic_hz: float = 10.0,
                 quiet: bool = False) -> Progress | None:
    """The status line of ``zenvio agent`` as a ``progress(k, n)`` callback (zenvio.console):
    frames done / total, sensor seconds per wall second ("1.0x real time"), peers heard, the
    hub's last merge (once one was heard), uplink (bytes/s published since the last line).
    A line at most twice a second on a terminal, every 5 s and each quarter off one, a last
    one at the end; None with -q."""
    if quiet:
        return None
    times = [f.t for f in sensors.frames] if sensors is not None else None
    state = {"k": 0, "wall0": None, "t0": None, "sent": 0, "at": None, "merge_seq": None, "merge_at": None}

    def sensor_seconds(k: int) -> float:
        if times is not None:
            return float(times[min(k, len(times)) - 1] - times[0]) if k > 1 else 0.0
        if node.last_pose is not None:  # a stream from Zenoh: the latest frame's time
            state["t0"] = node.last_pose[0] if state["t0"] is None else state["t0"]
            return float(node.last_pose[0] - state["t0"])
        return (k - 1) / synthetic_hz if k > 1 else 0.0  # --synthetic

    def text() -> str:
        now = time.monotonic()
        wall = now - state["wall0"]
        parts = [f"{sensor_seconds(state['k']) / wall:.2f}x real time" if wall > 0.1 else "-x real time",
                 f"{len(node.agents_alive())} peers"]
        m = node.last_merge
        if m is not None:
            if m.seq != state["merge_seq"]:
                state["merge_seq"], state["merge_at"] = m.seq, now
            parts.append(f"merge #{m.seq} {now - state['merge_at']:.0f} s ago")
        sent = node.meter.totals()["sent"][0]
        dt = now - (state["at"] if state["at"] is not None else state["wall0"])
        parts.append(f"uplink {_rate((sent - state['sent']) / dt) if dt > 0 else '-'}")
        state["sent"], state["at"] = sent, now
        return ", ".join(parts)

    bar = Progress(label, status=text)

    def progress(k: int, n: int) -> None:
        if state["wall0"] is None:
            state["wall0"] = time.monotonic()
        state["k"] = k
        bar(k, n)

    progress.close = bar.close
    return progress


def main(args) -> int:
    check_variant(args.variant, SINGLE_AGENT + DISTRIBUTED, "--variant")
    agent_id = args.id if args.id is not None else str(args.agent)
    options = NodeOptions(fleet=args.fleet, agent_id=agent_id, variant=args.variant, speed=_speed(args),
                          state_hz=args.state_hz, keyframe_hz=args.keyframe_hz, window_s=args.window_s,
                          wait_peers=args.wait_peers, wait_timeout_s=args.wait_timeout, linger_s=args.linger,
                          publish_sensors=args.publish_sensors, sensors_from_zenoh=args.sensors_from_zenoh,
                          idle_timeout_s=args.idle_timeout, share_hz=args.share_hz, drop_prob=args.drop,
                          delay_ms=args.delay_ms, impair_seed=args.impair_seed, max_lead_s=args.max_lead,
                          lead_timeout_s=args.lead_timeout, hub_history_s=args.hub_history,
                          serve_keyframe_history=not args.no_keyframe_history)
    if args.estimates_cov and (not args.estimates or str(args.estimates).endswith(".npz")):
        raise ValueError("--estimates-cov adds a covariance file beside --estimates DIR (a folder, not .npz)")
    if args.sensors_from_zenoh and (args.input or args.dataset or args.synthetic is not None):
        raise ValueError("--sensors-from-zenoh takes the sensors from Zenoh: drop --input / --dataset / --synthetic")
    cooperative = is_distributed(options.variant)
    if cooperative and (args.sensors_from_zenoh or args.synthetic is not None or args.publish_sensors):
        raise ValueError(f"--variant {options.variant}: cooperative variants run on --input or the simulator "
                         "(not --sensors-from-zenoh, --synthetic or --publish-sensors)")
    zopts = zenoh_options_from_args(args)
    sensors, frontend = (None, None) if (args.synthetic is not None or args.sensors_from_zenoh) \
        else load_agent_sensors(args)
    stop = stop_event(args.exit_with_parent, f"agent {agent_id}")
    events = EventLog(args.events)
    info = None
    if sensors is not None:
        info = AgentInfo(agent_id, "agent", options.software_version, ["state", "keyframe", "window", "history"],
                         sensors.calibration, options.variant, sensors.frame_mode)
    last_progress = [0.0]
    status = [None]  # the console's status line (agent_status), once the node is up

    def progress(k, n):
        now = time.monotonic()
        if k == n or now - last_progress[0] > 0.5:
            last_progress[0] = now
            events.emit("progress", id=agent_id, frame=k, frames=n)
        if status[0] is not None:
            status[0](k, n)

    result = {}
    wall0 = time.monotonic()
    sink = ShareAssembler(agent_id) if cooperative else None
    live = view_from_args(args, f"zenvio agent {agent_id}", agents=[agent_id])  # --foxglove: a live view
    if live is not None:
        print(f"zenvio agent {agent_id}: Foxglove live view on {live.url}", file=sys.stderr, flush=True)
    with live or contextlib.nullcontext(), AgentNode(options, zopts, sink=sink, events=events, info=info,
                                                     live=live) as node:
        if options.wait_peers:
            ok = node.wait_for_agents(options.wait_peers, options.wait_timeout_s, stop)
            events.emit("peers", id=agent_id, ok=ok, alive=sorted(node.agents_alive()))
            if not ok and not stop.is_set():
                log.warning("agent %s: only %d of %d peers after %.1f s; starting anyway", agent_id,
                            len(node.agents_alive()), options.wait_peers, options.wait_timeout_s)
        if options.publish_sensors:
            ok = node.wait_for_sensor_subscribers(options.wait_timeout_s, stop)
            events.emit("sensor_subscribers", id=agent_id, ok=ok)
        events.emit("start", id=agent_id)
        status[0] = agent_status(node, f"agent {agent_id} [{options.variant}]", sensors,
                                 quiet=getattr(args, "quiet", False))
        if options.sensors_from_zenoh:
            result = run_zenoh_source(node, stop, progress=progress)
        elif sensors is None:
            result = run_synthetic(node, args.synthetic, stop, progress=progress)
        elif cooperative:
            result = run_cooperative_source(node, sensors, stop, progress=progress,
                                            fusion_options=FusionOptions(weights=args.ci_weights))
        else:
            result = run_source(node, sensors, stop, progress=progress)
        events.emit("source_done", id=agent_id, frames=result["frames_done"], frames_total=result["frames_total"])
        if status[0] is not None:
            status[0].close()  # the final line (an interrupted run, or a stream of unknown length)
        # Stay up a little (or until signalled with --stay) so that peers get our last
        # messages and our history queryable keeps answering.
        end = time.monotonic() + options.linger_s
        while not stop.is_set() and (args.stay or time.monotonic() < end):
            stop.wait(0.05)
        seconds = result["seconds"] if result["seconds"] > 0 else time.monotonic() - wall0
        node_report = node.report(seconds)
    report = {"id": agent_id, "variant": options.variant, "fleet": options.fleet,
              "frames_done": result["frames_done"], "frames_total": result["frames_total"],
              "interrupted": stop.is_set() and result["frames_done"] < result["frames_total"], **node_report}
    run = result.get("run")
    if run is not None:
        report.update(wall_s=run.wall_s, sim_duration_s=run.sim_duration_s,
                      frame_time_s_median=float(np.median(run.frame_time_s)) if len(run.frame_time_s) else None)
        if cooperative:
            report["counters"] = run.counters
        if args.estimates:
            write_estimates(args.estimates, run, sensors.t0_ns if sensors is not None else 0, agent_id,
                            args.estimates_cov)
            report["estimates"] = str(args.estimates)
    if result.get("images") is not None:  # raw images over Zenoh: received / tracked / dropped, latency
        report["images"] = result["images"]
    if frontend is not None:
        report["frames"] = frontend["frames"]
        report["frontend"] = frontend
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    events.emit("done", id=agent_id)
    events.close()
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "agent", help="one agent as a long-running Zenoh process",
        description="Read one agent's sensors (a `zenvio sim` MCAP or the live simulator), run the estimator, "
        "publish state summaries, keyframes and history windows over Zenoh, receive the other agents', "
        "and answer history queries.")
    src = p.add_argument_group("source")
    src.add_argument("--input", metavar="FILE.mcap", help="a recording from `zenvio sim`")
    add_dataset_args(p)
    src.add_argument("--agent", type=int, default=0, help="which agent of the source (its agent_id)")
    src.add_argument("--synthetic", type=float, metavar="SECONDS",
                     help="no estimator: publish a synthetic random-walk stream (wiring tests)")
    add_source_args(p)
    src.add_argument("--sensors-from-zenoh", action="store_true",
                     help="take the sensors from zv/<fleet>/agent/<id>/sensors/* (a live device, `zenvio "
                          "publish-sensors` or `zenvio replay`): tracked frames (init, imu, camera) or raw images "
                          "(calibration, imu, image / image_raw: tracked here, dropped and counted when they come "
                          "faster than the agent keeps up)")
    src.add_argument("--idle-timeout", type=float, default=2.0,
                     help="with --sensors-from-zenoh: end this long after the last sensor message, s")
    p.add_argument("--publish-sensors", action="store_true",
                   help="also publish the raw sensor stream (waits for a subscriber, e.g. `zenvio record`)")
    p.add_argument("--fleet", default="default", help="fleet name (a key chunk)")
    p.add_argument("--id", help="agent id on the wire (default: --agent)")
    p.add_argument("--variant", default="indp-slam", help="estimator variant")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="source pacing, x real time (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--state-hz", type=float, default=2.0, help="StateSummary rate, Hz of sensor time")
    p.add_argument("--keyframe-hz", type=float, default=2.0, help="Keyframe rate, Hz of sensor time")
    p.add_argument("--window-s", type=float, default=1.0, help="history window length, s (0 = none)")
    p.add_argument("--no-keyframe-history", action="store_true",
                   help="do not keep published keyframes for ?kind=keyframe history queries (hub recovery)")
    coop = p.add_argument_group("cooperative variants (dc-*)")
    coop.add_argument("--ci-weights", choices=CLI_WEIGHTS, default="fixed",
                      help="CI weights: the paper's fixed ones (default) or, per update, those minimizing "
                           "the trace / log-determinant of the posterior")
    coop.add_argument("--share-hz", type=float, default=1.4,
                      help="share (summary + keyframe + new-clone window) rate, Hz of sensor time (default 1.4)")
    coop.add_argument("--drop", type=float, default=0.0, metavar="P",
                      help="drop incoming peer state/keyframe/window messages with probability P (seeded)")
    coop.add_argument("--delay-ms", type=float, default=0.0, metavar="MS",
                      help="hand peers' shares to the filter MS ms of sensor time after they were made")
    coop.add_argument("--impair-seed", type=int, default=0, help="seed of the --drop draws")
    coop.add_argument("--max-lead", type=float, default=0.0, metavar="S",
                      help="lockstep: before a frame at t wait until every live peer was heard at t - S (0 = off)")
    coop.add_argument("--lead-timeout", type=float, default=3.0, metavar="S",
                      help="give up waiting for a silent peer after S s (wall), until it is heard again")
    coop.add_argument("--hub-history", type=float, default=1.0, metavar="S",
                      help="dc-full-history: ask the hub for matching history every S s of sensor time (0 = never)")
    p.add_argument("--wait-peers", type=int, default=0, help="wait for N other agents before starting")
    p.add_argument("--wait-timeout", type=float, default=20.0, help="how long to wait for them, s")
    p.add_argument("--linger", type=float, default=0.5, help="stay up this long after the source ends, s")
    p.add_argument("--stay", action="store_true", help="stay up after the source ends until SIGINT/SIGTERM")
    add_exit_with_parent_arg(p)
    p.add_argument("--report", metavar="FILE.json", help="per-agent report (bandwidth, counts)")
    p.add_argument("--estimates", metavar="DIR|FILE.npz",
                   help="write the estimated trajectory: DIR/agent_<id>.tum (TUM, the source's clock), or every "
                        "array into FILE.npz")
    p.add_argument("--estimates-cov", action="store_true",
                   help="with --estimates DIR: also DIR/agent_<id>_cov.txt (OpenVINS' covariance columns)")
    p.add_argument("--events", metavar="FILE.jsonl", help="JSON-lines events (join/leave/progress) for a parent")
    add_foxglove_arg(p)
    add_zenoh_args(p)
    p.set_defaults(func=main)


def standalone(argv=None) -> int:
    """``python -m zenvio.agent.node_cli ARGS`` = ``zenvio agent ARGS`` (how launchers and tests start it)."""

    return run_one(register, "agent", argv)


if __name__ == "__main__":
    sys.exit(standalone())
