"""The fleet's live view: its Zenoh traffic turned into calls on a visualizer, while it runs.

``LiveFleetView`` (a Zenoh session the fleet's agents and hub connect to) decodes every
agent's StateSummary and Keyframe and the hub's MergeResult and calls the visualizer's
log_pose / log_landmarks / log_keyframe / log_merge_event; the visualizer is rerun's
(zenvio.eval.rerun_log.RunVisualizer), Foxglove's (zenvio.protocol.foxglove_live.FoxgloveView)
or both through :class:`TeeVisualizer`. Used by ``zenvio demo`` (``--rerun``, ``--foxglove``)
and ``zenvio fleet --foxglove``.
"""
from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

import numpy as np
import zenoh

from zenvio.eval.rerun_log import agent_path
from zenvio.protocol import codec, keys
from zenvio.protocol.foxglove_live import merge_transforms
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sensors import PoseEstimates

log = logging.getLogger(__name__)


class TeeVisualizer:
    """Several visualizers as one: every call goes to each (the first one's ``mode``,
    ``url`` and ``agent_color``); one that raises is logged once and dropped from the tee."""

    def __init__(self, *visualizers):
        self.visualizers = [v for v in visualizers if v is not None]
        if not self.visualizers:
            raise ValueError("TeeVisualizer: no visualizer")
        first = self.visualizers[0]
        self.mode, self.url = first.mode, first.url

    def agent_color(self, agent_id):
        return self.visualizers[0].agent_color(agent_id)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)

        def call(*args, **kwargs):
            for v in list(self.visualizers):
                try:
                    getattr(v, name)(*args, **kwargs)
                except Exception as exc:
                    if name == "close":
                        log.warning("live view %s: close: %s", getattr(v, "mode", v), exc)
                        continue
                    log.warning("live view %s: %s failed, dropped: %s", getattr(v, "mode", v), name, exc)
                    self.visualizers.remove(v)
        return call


def with_foxglove(viz, foxglove_view):
    """``viz`` tee'd with a FoxgloveView (either may be None; None when both are)."""
    if viz is None or foxglove_view is None:
        return viz if foxglove_view is None else foxglove_view
    return TeeVisualizer(viz, foxglove_view)


class LiveFleetView:
    """Fleet traffic over Zenoh -> a RunVisualizer, while the fleet runs.

    A peer session listening on ``endpoint`` (the agents and the hub connect to it)
    subscribes to ``zv/<fleet>/agent/*/{state,keyframe}`` and ``zv/<fleet>/hub/merge``;
    the callbacks only enqueue (ARCHITECTURE.md "Zenoh"), one thread decodes and logs: a live pose per
    StateSummary (``world/agent/<id>/pose``), its SLAM points (``.../slam``, at sim time),
    a point per Keyframe (``.../keyframes``) and per MergeResult a row on
    ``events/merge`` that places every merged agent's frame in the root's (the viewer
    world). Sim time of a merge: the newest state time seen. counts: messages logged per
    type; skipped: ones that could not be logged (non-integer agent id, bad payload).
    """

    def __init__(self, viz, fleet: str, port: int | None = None):
        self.viz, self.fleet = viz, fleet
        self.port = port or free_tcp_port()
        self.endpoint = loopback_endpoint(self.port)
        self.counts = {"StateSummary": 0, "Keyframe": 0, "MergeResult": 0}
        self.skipped = 0
        self.merges: list[dict] = []
        self.t_latest = 0.0
        self._q: queue.Queue = queue.Queue(maxsize=20000)
        self._session = zenoh.open(build_config(ZenohOptions(listen=[self.endpoint])))
        self._subs = [self._session.declare_subscriber(keys.all_agents_key(fleet, t), self._on_sample)
                      for t in ("state", "keyframe")]
        self._subs.append(self._session.declare_subscriber(keys.hub_key(fleet, "merge"), self._on_sample))
        self._thread = threading.Thread(target=self._work, name="zenvio-demo-live", daemon=True)
        self._thread.start()

    def connect_args(self) -> list[str]:
        """The flags that make an agent or the hub connect to this view."""
        return ["--connect", self.endpoint]

    def _on_sample(self, sample) -> None:
        try:
            self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            self.skipped += 1  # the view falls behind; the fleet never waits on it

    def _work(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            key, payload = item
            try:
                kind = keys.parse_key(key).message_type
                msg = codec.decode(kind, payload)
                getattr(self, f"_log_{kind}")(msg)
                self.counts[kind] += 1
            except Exception as exc:  # a bad message or id: counted, logged once
                if not self.skipped:
                    log.warning("live view: %s not logged: %s", key, exc)
                self.skipped += 1

    def _log_StateSummary(self, m) -> None:
        aid = int(m.agent_id)
        q, p = m.imu_state[:4], m.imu_state[4:7]
        self.t_latest = max(self.t_latest, float(m.t))
        self.viz.log_pose(aid, float(m.t), p, q)
        if len(m.slam_p_FinG):
            self.viz.log_landmarks(m.slam_p_FinG, colors=self.viz.agent_color(aid),
                                   entity=agent_path(aid, "slam"), t=float(m.t))

    def _log_Keyframe(self, m) -> None:
        self.viz.log_keyframe(int(m.agent_id), int(m.frame_id), float(m.t), m.p_IinG, m.q_ItoG)

    def _log_MergeResult(self, m) -> None:
        transforms = {int(a): T for a, T in merge_transforms(m).items()}
        text = (f"merge {m.seq}: root {m.root_agent}, merged {sorted(transforms)}, "
                f"{m.common_features} common features")
        self.viz.log_merge_event(self.t_latest, text, transforms, root=m.root_agent)
        self.merges.append({"seq": int(m.seq), "t": self.t_latest, "merged": sorted(transforms)})

    def log_estimates(self, workdir: Path) -> int:
        """After the run: each agent's whole estimated trajectory (own frame) from the
        fleet's ``agent_<id>.npz``; returns how many agents were logged."""

        n = 0
        for path in sorted(Path(workdir).glob("agent_*.npz")):
            with np.load(path) as z:  # as zenvio.cli.fleet.load_estimates (not imported: fleet imports this)
                est = PoseEstimates(z["t"], z["q_ItoG"], z["p_IinG"], z["covariance"])
            aid = int(path.stem.split("_")[1])
            cov = est.covariance if np.shape(est.covariance) == (len(est.t), 6, 6) else None
            self.viz.log_estimate(aid, est.t, est.p_IinG, est.q_ItoG, cov, frame="own")
            n += 1
        return n

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop listening, log what is queued, finish the recording."""
        for s in self._subs:
            s.undeclare()
        self._session.close()
        self._q.put(None)
        self._thread.join(timeout_s)
        self.viz.close()


def attach_live_view(options, live: LiveFleetView | None) -> None:
    """Make the fleet's agents and hub (zenvio.fleet.FleetOptions) connect to ``live``."""
    if live is not None:
        options.extra_agent_args = [*options.extra_agent_args, *live.connect_args()]
        options.extra_hub_args = [*options.extra_hub_args, *live.connect_args()]
