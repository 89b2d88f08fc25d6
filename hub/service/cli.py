"""``zenvio hub``: the hub service as a long-running Zenoh process (hub/service/node.py)."""
from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

from zenvio.hub.service.node import HubNode
from zenvio.hub.service.options import HubOptions, load_hub_options
from zenvio.hub.service.store import write_file_atomic
from zenvio.lifecycle import EventLog, add_exit_with_parent_arg, run_one, stop_event
from zenvio.protocol.foxglove_live import add_foxglove_arg, view_from_args
from zenvio.protocol.traffic import TrafficWriter
from zenvio.protocol.zenoh_config import add_zenoh_args, zenoh_options_from_args

log = logging.getLogger(__name__)


def options_from_args(args):
    over = {"fleet": args.fleet, "hub_id": args.id, "data_dir": args.data_dir,
            "consolidation_period_s": args.consolidation_period,
            "consolidation_windows": args.consolidation_windows,
            "consolidation_stall_s": args.consolidation_stall, "recovery_interval_s": args.recovery_interval,
            "refine_period_s": args.refine_period,
            "memory_budget_mb": args.memory_budget_mb, "max_records_per_agent": args.max_records_per_agent,
            "memory_enforce": False if args.memory_warn_only else None,
            "max_age_s": args.max_age}
    if args.config:
        return load_hub_options(args.config, **over)
    return HubOptions(**{k: v for k, v in over.items() if v is not None})


def main(args) -> int:
    options = options_from_args(args)
    zopts = zenoh_options_from_args(args)
    stop = stop_event(args.exit_with_parent, "hub")
    events = EventLog(args.events)
    if args.consolidate_once:
        return _consolidate_once(options, zopts, events, args.report)
    t0 = time.monotonic()
    live = view_from_args(args, f"zenvio hub {options.hub_id}")  # --foxglove: merges served live
    # --record: every merge published, each flushed at once (merges are seconds apart)
    recorder = TrafficWriter(args.record, flush_s=0.0) if args.record else None
    with HubNode(options, zopts, events, live=live) as hub:
        hub.recorder = recorder
        print(f"zenvio hub {options.hub_id}: fleet {options.fleet!r}, history in {options.db_path}"
              + (f", Foxglove live view on {live.url}" if live is not None else ""), file=sys.stderr, flush=True)
        while not stop.is_set():
            if args.duration is not None and time.monotonic() - t0 > args.duration:
                break
            stop.wait(0.1)
        status = hub.status()
        status["bandwidth"] = hub.meter.report(time.monotonic() - t0)
        # written before the final consolidation too: a launcher that kills a slow stop
        # still finds a report (rewritten below once the stop completes)
        _write_report(args.report, status)
    if live is not None:
        live.close()  # after the hub's last (final) merge
    if recorder is not None:
        rs = recorder.close()  # after the final merge too
        print(f"zenvio hub: {rs.messages} merges recorded ({rs.foxglove} Foxglove views) -> {args.record}",
              file=sys.stderr)
    status.update({k: v for k, v in hub.status_after_close.items()} if hub.status_after_close else {})
    recovered = status["recovered_total"]
    print(f"zenvio hub: {sum(status['stored']['window'].values())} windows stored, "
          f"{sum(status['stored']['keyframe'].values())} keyframes stored, recovered {recovered} windows and "
          f"{status['recovered_keyframes_total']} keyframes, {status['merges']} merges published; peak RSS "
          f"{status['memory']['peak_rss_bytes'] / 1e6:.0f} MB of a {status['memory']['budget_bytes'] / 1e6:.0f} MB "
          f"budget, {status['memory']['actions_total']} memory actions", file=sys.stderr)
    _write_report(args.report, status)
    events.emit("done", id=options.hub_id)
    events.close()
    return 0


def _write_report(path, status: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        try:
            write_file_atomic(path, json.dumps(status, indent=1) + "\n")
        except OSError as exc:  # a full disk: no report, but no empty .tmp either
            log.warning("hub: report %s not written: %s", path, exc)


def _consolidate_once(options, zopts, events, report) -> int:
    """Offline: one consolidation over the stored history of --data-dir (no Zenoh)."""

    if not options.db_path.is_file():
        raise FileNotFoundError(f"--data-dir: no history at {options.db_path}")
    node = HubNode(options, zopts, events)
    try:
        node.merges.consolidate_once(node.store)
        summary = node.merges.last
    finally:
        node.store.close()
        events.close()
    for a, tr in sorted(summary["transforms"].items()):
        print(f"agent {a} -> root {summary['root']}: p_AinRoot {[round(x, 3) for x in tr['p_AinRoot']]}, "
              f"q_AtoRoot {[round(x, 4) for x in tr['q_AtoRoot']]}")
    print(f"merge {summary['seq']} ({summary['level']} level): components {summary['components']}, "
          f"{summary['common_features']} common features, {summary['stats']['run_s']:.2f} s"
          + (f" + CM refinement {summary['stats']['refine_s']:.2f} s" if summary['level'] == "cm" else ""),
          file=sys.stderr)
    if report:
        Path(report).parent.mkdir(parents=True, exist_ok=True)
        Path(report).write_text(json.dumps(summary, indent=1, default=float) + "\n", encoding="utf-8")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "hub", help="the hub service: durable history, history queries, consolidation",
        description="Subscribe to every agent's keyframes and windows, store them durably (SQLite, WAL) in "
        "--data-dir, answer history queries on zv/<fleet>/hub/history, recover the windows published while "
        "the hub was down from the agents' history queryables, and publish MergeResult periodically.")
    p.add_argument("--fleet", default=None, help="fleet name (default 'default')")
    p.add_argument("--id", default=None, help="hub id on the wire (default 'hub')")
    p.add_argument("--data-dir", default=None, metavar="DIR", help="history directory (default ./zenvio-hub-data)")
    p.add_argument("--config", metavar="FILE.toml", help="hub options from the [hub] table of a TOML file")
    p.add_argument("--consolidation-period", type=float, metavar="S", help="consolidate every S seconds")
    p.add_argument("--consolidation-windows", type=int, metavar="N", help="... or after N new windows (0: off)")
    p.add_argument("--consolidation-stall", type=float, metavar="S",
                   help="artificial stall inside every consolidation (tests)")
    p.add_argument("--recovery-interval", type=float, metavar="S", help="recovery sweep period over live agents")
    p.add_argument("--refine-period", type=float, metavar="S",
                   help="CM refinement of the merge on the stored windows (the merged map) at most every S s "
                   "(default 10; 0: never)")
    p.add_argument("--memory-budget-mb", "--memory-budget", type=float, metavar="MB",
                   help="memory budget, MB (default 768), of the hub and its solve process together: the hub keeps "
                   "their RSS within it by evicting from the "
                   "in-memory keyframe index and consolidating fewer windows (history stays on disk)")
    p.add_argument("--memory-warn-only", action="store_true",
                   help="only warn when the RSS exceeds the memory budget (no eviction, no coarser merges)")
    p.add_argument("--max-records-per-agent", type=int, metavar="N", help="retention: records per agent and kind")
    p.add_argument("--max-age", type=float, metavar="S", help="retention: drop records older than S")
    p.add_argument("--consolidate-once", action="store_true",
                   help="offline: consolidate the history in --data-dir once, print the transforms, exit")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    p.add_argument("--events", metavar="FILE.jsonl", help="JSON-lines events (ready/recovered/merge)")
    p.add_argument("--report", metavar="FILE.json", help="status report written on exit")
    p.add_argument("--record", metavar="FILE.mcap", help="record every merge published (the raw MergeResult "
                   "and its Foxglove transforms root -> agent) to MCAP")
    add_exit_with_parent_arg(p)
    add_foxglove_arg(p)
    add_zenoh_args(p)
    p.set_defaults(func=main)


def standalone(argv=None) -> int:
    """``python -m zenvio.hub.service.cli ARGS`` = ``zenvio hub ARGS`` (how launchers and tests start it)."""

    return run_one(register, "hub", argv)


if __name__ == "__main__":
    sys.exit(standalone())
