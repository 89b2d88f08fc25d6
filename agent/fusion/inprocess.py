"""The cooperative fleet in one process, in lockstep by camera time (``zenvio run``).

Every agent's frames are processed in (time, agent order) order; after each frame the
agent shares what the Zenoh node would publish (zenvio.agent.shares.AgentShare), and
the others receive it ``delay_frames`` camera periods later (an agent shares after every
``share_every``-th frame of its own) (0: before their own frame
at the same time, if they come later in the order). Same input, same run.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.pipeline import AgentRun, imu_slices
from zenvio.agent.shares import AgentShare, WindowPublisher
from zenvio.agent.variants import DISTRIBUTED, check_variant
from zenvio.protocol import codec
from zenvio.sensors import AgentSensors

COOPERATIVE_VARIANTS = DISTRIBUTED  # the names live in zenvio.agent.variants


def check_fleet_sensors(variant: str, sensors: list[AgentSensors], frames: str = "shared") -> None:
    """A fleet run needs unique agent ids and every agent's sensors in the frame mode the
    fusion is set up for: ``frames`` = "shared" (one world frame; the default, and the only
    mode the centralized references accept) or "own" (FusionOptions.frames = "own": each agent in its
    own frame, the transforms between them estimated by zenvio.agent.fusion.peer_frames)."""
    ids = [s.agent_id for s in sensors]
    if len(set(ids)) != len(ids):
        raise ValueError(f"agent ids must be unique, got {ids}")
    modes = {s.frame_mode for s in sensors}
    if modes != {frames}:
        hint = ""
        if modes == {"own"} and frames == "shared":
            hint = (" (the centralized references need one world frame)" if variant.startswith("ce-") else
                    " (set fusion option frames = 'own' to fuse agents in their own frames)")
        raise ValueError(f"{variant} with fusion frames = {frames!r} needs frames = {frames!r} in every agent's "
                         f"sensors; got {sorted(modes)}{hint}")


class Lockstep:
    """Every agent's frames in (time, agent order) order, with the in-process network: a
    share posted after an agent's frame at t reaches each other agent ``delay_frames`` of
    the poster's camera periods later, before that agent's first frame at or after then,
    in posting order. Shared by the distributed and the centralized fleets."""

    def __init__(self, sensors: list[AgentSensors], agents: list, delay_frames: int):
        self._sensors, self._agents, self._delay = sensors, agents, delay_frames
        self._events = sorted((float(f.t), k, j) for k, s in enumerate(sensors) for j, f in enumerate(s.frames))
        self._slices = [imu_slices(s.imu, np.array([f.t for f in s.frames])) for s in sensors]
        self._periods = [1.0 / s.calibration.camera_rate_hz for s in sensors]
        self._pending: list[list[tuple[float, int, AgentShare]]] = [[] for _ in sensors]
        self._order = 0

    @property
    def n_frames(self) -> int:
        return len(self._events)

    def frames(self):
        """Yield (agent index k, its IMU slice up to the frame, the frame, t), having handed
        agent k (``receive``) every share due by t."""
        for t, k, j in self._events:
            due = [p for p in self._pending[k] if p[0] <= t + 1e-9]
            if due:
                self._pending[k] = [p for p in self._pending[k] if p[0] > t + 1e-9]
                for _, _, share in sorted(due, key=lambda p: (p[0], p[1])):
                    self._agents[k].receive(share)
            yield k, next(self._slices[k]), self._sensors[k].frames[j], t

    def post(self, k: int, t: float, share: AgentShare, tamper=None) -> None:
        """Agent k's share after its frame at t, to every other agent r; tamper(r, share)
        may replace it per receiver or drop it (None)."""
        deliver_t = t + self._delay * self._periods[k] - 1e-6
        for r in range(len(self._sensors)):
            if r == k:
                continue
            s = share if tamper is None else tamper(r, share)
            if s is not None:
                self._order += 1
                self._pending[r].append((deliver_t, self._order, s))


class CooperativeFleet:
    """Agents of one fleet and the in-process exchange between them.

    variant: one of COOPERATIVE_VARIANTS, or "indp-slam" to run the same machinery with
    no common update (the side-by-side baseline). tamper: optional
    callable(share, recipient_id) -> AgentShare | None applied to every delivery (tests
    inject wrong keyframes or drop messages with it). measure_bandwidth: encode every
    share with zenvio.protocol.codec (what Zenoh would carry, one copy per recipient) and count
    the bytes into the runs' counters ``sent_bytes`` / ``received_bytes`` and
    ``bytes_by_type``.
    """

    def __init__(self, variant: str, sensors: list[AgentSensors], options: FusionOptions | None = None,
                 estimator_options=None,
                 tamper: Callable[[AgentShare, int], AgentShare | None] | None = None,
                 measure_bandwidth: bool = False):
        check_variant(variant, DISTRIBUTED + ("indp-slam",), "cooperative variant")
        self.options = options or FusionOptions()
        check_fleet_sensors(variant, sensors, self.options.frames)
        self.variant = variant
        self.sensors = sensors
        self.tamper = tamper
        self.measure_bandwidth = measure_bandwidth
        self.bytes_by_type: list[dict[str, int]] = [{} for _ in sensors]   # sent, per agent
        self._windows = [WindowPublisher(s.agent_id) for s in sensors]      # what the window key carries
        calibrations = {s.agent_id: s.calibration for s in sensors}
        self.agents = [CooperativeAgent(s.agent_id, s.calibration, s.initial, calibrations, self.options,
                                        estimator_options, variant=variant) for s in sensors]

    def run(self, progress: Callable[[int, int], None] | None = None) -> list[AgentRun]:
        """Process every frame of every agent; AgentRuns in the order of ``sensors``."""
        n = len(self.sensors)
        clock = Lockstep(self.sensors, self.agents, self.options.delay_frames)
        tamper = None if self.tamper is None else (lambda r, share: self.tamper(share, self.agents[r].agent_id))
        wall0 = time.perf_counter()
        for done, (k, imu, frame, t) in enumerate(clock.frames(), start=1):
            agent = self.agents[k]
            agent.process_frame(imu, frame)
            # options.share_every: agents share every N-th frame (the network's rate), not per frame.
            if (self.variant != "indp-slam" and agent.est.st is not None
                    and agent.seq % self.options.share_every == 0):
                share = agent.share()
                if self.measure_bandwidth:
                    self._count_bytes(k, share, n - 1)
                clock.post(k, t, share, tamper)
            if progress is not None:
                progress(done, clock.n_frames)
        wall = time.perf_counter() - wall0
        runs = []
        for s, agent in zip(self.sensors, self.agents):
            ft = np.asarray(agent.frame_time_s)
            duration = float(s.frames[-1].t - s.frames[0].t) if len(s.frames) > 1 else 0.0
            counters = {k: float(v) for k, v in agent.counters.items()}
            if self.measure_bandwidth:
                i = self.sensors.index(s)
                sent = float(sum(self.bytes_by_type[i].values()))
                # Every other agent sends one copy to each of its n - 1 peers.
                received = float(sum(sum(b.values()) for j, b in enumerate(self.bytes_by_type) if j != i)
                                 / max(n - 1, 1))
                counters["sent_bytes"], counters["received_bytes"] = sent, received
                if duration > 0:
                    counters["sent_Bps"], counters["received_Bps"] = sent / duration, received / duration
                for kind, b in self.bytes_by_type[i].items():
                    counters[f"sent_bytes_{kind}"] = float(b)
            runs.append(AgentRun(agent_id=s.agent_id, variant=self.variant, estimates=agent.estimates(),
                                 frame_time_s=ft, wall_s=float(ft.sum()) if len(ft) else wall,
                                 sim_duration_s=duration, counters=counters,
                                 frame_profile_s={k: np.asarray(v) for k, v in agent.frame_profile_s.items()},
                                 outside_frame_s=dict(agent.outside_frame_s)))
        return runs

    def _count_bytes(self, k: int, share: AgentShare, copies: int) -> None:
        """The share as the Zenoh node sends it: the window of the clones not sent before,
        the keyframe, the summary."""
        for msg in (self._windows[k].take(share.window), share.keyframe, share.summary):
            if msg is None:
                continue
            kind = codec.kind_of(msg)
            self.bytes_by_type[k][kind] = self.bytes_by_type[k].get(kind, 0) + copies * len(codec.encode(msg))


def run_fleet_inprocess(variant: str, sensors: list[AgentSensors], options=None,
                        progress=None, measure_bandwidth: bool = False) -> list[AgentRun]:
    """Run a cooperative variant over the whole fleet, deterministically (same order as sensors).

    options: FusionOptions, or a dict {"fusion": FusionOptions | dict, "estimator":
    EstimatorOptions} (what a scenario's TOML tables give), or None for the defaults
    (with frames = "own" when the sensors are all in their own frames).
    measure_bandwidth: also encode every share with zenvio.protocol.codec and put the bytes into
    each run's counters (sent_bytes, received_bytes, sent_Bps, received_Bps,
    sent_bytes_<message kind>) — what the Zenoh fleet would carry.
    """
    fusion, estimator = split_options(options)
    fusion = fusion_for_sensors(fusion, sensors)
    return CooperativeFleet(variant, sensors, fusion, estimator, measure_bandwidth=measure_bandwidth).run(progress)


def fusion_for_sensors(fusion: FusionOptions | None, sensors: list[AgentSensors]) -> FusionOptions | None:
    """No fusion options given and every agent in its own frame (a frames = "own" scenario
    or recording): the defaults with frames = "own". Given options are kept as they are
    (a mismatch with the sensors is then refused by check_fleet_sensors)."""
    if fusion is None and sensors and all(s.frame_mode == "own" for s in sensors):
        return FusionOptions(frames="own")
    return fusion


def split_options(options):
    if options is None:
        return None, None
    if isinstance(options, FusionOptions):
        return options, None
    if isinstance(options, EstimatorOptions):
        return None, options
    if isinstance(options, dict):
        fusion = options.get("fusion")
        if isinstance(fusion, dict):
            fusion = FusionOptions.from_dict(fusion)
        return fusion, options.get("estimator")
    raise ValueError(f"run_fleet_inprocess: options must be FusionOptions, EstimatorOptions or a dict, "
                     f"got {type(options).__name__}")
