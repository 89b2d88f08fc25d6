"""rerun recordings of runs: a ``.rrd`` file for the report folder, and live viewing.

One ``RunVisualizer`` is one rerun recording. ``mode`` picks where it goes:
``save`` (an ``.rrd`` file; the only mode usable headless), ``spawn`` (start a native
viewer and stream to it), ``connect`` (stream to a running viewer or ``rerun
--serve-grpc`` at ``url``), ``serve`` (host a gRPC server in this process that viewers
connect to, ``rerun rerun+http://127.0.0.1:<port>/proxy``). With a live mode, a ``path``
also tees everything into that ``.rrd`` file.

Entity layout (timeline ``sim_time``, a duration in seconds; frames as ARCHITECTURE.md):

==================================  =======================================================
``world``                           ``ViewCoordinates`` right-handed, z up (static)
``world/landmarks``                 ``Points3D`` map points (static, or at ``sim_time``)
``world/agent/<id>``                ``Transform3D`` agent frame -> viewer world, when known:
                                    the truth's ``T_ownToWorld`` or a merge result; absent
                                    (identity) in ``frames = "shared"``
``world/agent/<id>/truth``          ``LineStrips3D`` true path up to ``sim_time`` (a row
                                    every ``trail_period_s``; dark agent colour)
``world/agent/<id>/truth/body``     ``Transform3D`` + ``TransformAxes3D``: one row per truth
                                    sample
``world/agent/<id>/estimate``       ``LineStrips3D`` estimated path up to ``sim_time``
``world/agent/<id>/estimate/body``  ``Transform3D`` + axes: one row per estimated pose
``world/agent/<id>/estimate/cov``   ``Ellipsoids3D`` k-sigma position ellipsoid, one row
                                    per pose (only when a covariance is given)
``world/agent/<id>/pose``           ``LineStrips3D`` trail of the live poses
``world/agent/<id>/pose/body``      ``Transform3D`` + axes: one row per live pose
``world/agent/<id>/keyframes``      ``Points3D`` every keyframe so far (one row per new
                                    keyframe; labels ``kf <frame_id>``)
``events/merge``                    ``TextLog``: one row per merge event
``metrics/agent/<id>/pos_err_m``    ``Scalars`` position / rotation error against the
``metrics/agent/<id>/rot_err_deg``  truth, one row per matched pose (``write_run_rrd``)
==================================  =======================================================

Everything under ``world/agent/<id>`` is in that agent's estimation frame (poses are
``q_ItoG``, ``p_IinG``); the transform on ``world/agent/<id>`` places it in the viewer's
world, so "own"-frame agents overlap at the origin until a merge (or the truth) says
where they are. The ``frame`` argument of ``log_truth`` / ``log_estimate`` ("world" |
"own") only guards against logging world coordinates under a placed agent frame.
Colours per agent follow ``eval.plots`` (matplotlib tab10 in order of first appearance;
truth darker). Files are read back with rerun's own reader, ``rerun.chunk.RrdReader``
(``count_rows``, ``read_column``, ``read_static``); the sensor MCAP is read by rerun's
``rerun.chunk.McapReader`` (``mcap_to_rrd``, or ``rerun FILE.mcap`` in the viewer).
"""
from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
import uuid
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import McapReader, RrdReader
from scipy.spatial.transform import Rotation

from zenvio.eval import metrics
from zenvio.eval.plots import _colors, _dark

_log = logging.getLogger(__name__)

TIMELINE = "sim_time"
MODES = ("save", "spawn", "connect", "serve")
DEFAULT_PORT = 9876
DEFAULT_URL = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
_AXIS_LENGTH_M = 0.15
_PATH_RADIUS = 0.01
_TRUTH_RADIUS = 0.006


def agent_path(agent_id, *parts: str) -> str:
    """Entity path ``world/agent/<id>[/parts...]``."""
    return "/".join(("world", "agent", str(int(agent_id))) + parts)


def _rgb(c) -> list[int]:
    return [int(round(255 * float(x))) for x in c[:3]]


def _arr(name: str, a, shape: tuple) -> np.ndarray:
    """``a`` as float array of ``shape`` (-1 = any length); ValueError names ``name``."""
    a = np.asarray(a, dtype=float)
    ok = a.ndim == len(shape) and all(s in (-1, d) for s, d in zip(shape, a.shape))
    if not ok:
        want = "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: holds NaN or inf")
    return a


def _trajectory(t, p, q, what: str):
    t = _arr(f"{what} t", t, (-1,))
    p = _arr(f"{what} p", p, (len(t), 3))
    q = _arr(f"{what} q_xyzw", q, (len(t), 4))
    if len(t) > 1 and np.any(np.diff(t) < 0):
        raise ValueError(f"{what} t: times must be non-decreasing")
    return t, p, q


def _decimate(pts: np.ndarray, max_vertices: int) -> np.ndarray:
    """At most ``max_vertices`` rows of pts (uniform stride, last point kept)."""
    n = len(pts)
    if n <= max_vertices:
        return pts
    idx = np.unique(np.r_[np.linspace(0, n - 1, max_vertices).astype(int), n - 1])
    return pts[idx]


def growing_path(t: np.ndarray, p: np.ndarray, period_s: float, max_vertices: int,
                 vertex_rate_hz: float | None = None):
    """Snapshots of the path so far: (times (K,), strips list of (M_k, 3)).

    One snapshot at the first sample whose time reaches each multiple of ``period_s``
    after t[0], plus the last sample, so the viewer's time cursor shows the path up to
    then at O(N * duration / period) cost instead of O(N^2). vertex_rate_hz thins the
    vertices in time (a 400 Hz truth needs no 400 Hz polyline); each strip still ends
    at its snapshot's sample, and is capped at max_vertices."""
    if len(t) == 0:
        return np.zeros(0), []
    if period_s <= 0:
        idx = np.arange(len(t))
    else:
        bins = np.floor((t - t[0]) / period_s).astype(np.int64)
        idx = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
        idx = np.unique(np.r_[idx[1:] if len(idx) > 1 else idx, len(t) - 1])
    if vertex_rate_hz:
        vb = np.floor((t - t[0]) * vertex_rate_hz).astype(np.int64)
        keep = np.flatnonzero(np.r_[True, vb[1:] != vb[:-1]])
    else:
        keep = np.arange(len(t))
    strips = []
    for i in idx:
        sel = keep[: np.searchsorted(keep, i, side="right")]
        if sel[-1] != i:
            sel = np.r_[sel, i]
        strips.append(_decimate(p[sel], max_vertices))
    return t[idx], strips


def _cov_ellipsoids(cov: np.ndarray, sigma: float):
    """Position ellipsoids in G from (N, 6, 6) covariances over [dtheta, dp] (the dp
    block is global, zenvio.sensors). -> half_sizes (N, 3), quaternions xyzw (N, 4)."""
    P = cov[:, 3:6, 3:6]
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    w, V = np.linalg.eigh(P)
    V = V * np.where(np.linalg.det(V) < 0, -1.0, 1.0)[:, None, None]  # proper rotations
    half = sigma * np.sqrt(np.clip(w, 0.0, None))
    return half, Rotation.from_matrix(V).as_quat()


def _check_listening(url: str, timeout_s: float = 1.0) -> None:
    """ValueError now, rather than a run that ends in ~10 s of failed gRPC flushes, when
    nothing listens at a ``rerun+http://host:port/proxy`` url."""

    parts = urlsplit(url)
    if not parts.scheme.startswith("rerun") or parts.path != "/proxy" or not parts.hostname:
        raise ValueError(f"rerun url: expected rerun+http://HOST:PORT/proxy, got {url!r}")
    port = parts.port or (443 if parts.scheme == "rerun+https" else DEFAULT_PORT)
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ValueError(f"no rerun viewer listening at {url} ({exc.strerror or exc}); start one "
                         f"with `rerun` (or `rerun --serve-grpc`), or use --rerun serve") from None


def default_blueprint():
    """The viewer layout: the 3D world beside error time series over merge events."""

    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="world"),
        rrb.Vertical(rrb.TimeSeriesView(origin="metrics", name="errors"),
                     rrb.TextLogView(origin="events", name="events"), row_shares=[2, 1]),
        column_shares=[3, 2]), collapse_panels=False)


class RunVisualizer:
    """One rerun recording of a run (module docstring: modes, entity layout).

    application_id: rerun application name; mode: "save" | "spawn" | "connect" | "serve";
    path: the .rrd file (required for "save", a tee for the live modes); url: the viewer
    to connect to ("connect", default ``DEFAULT_URL``); port: gRPC port for "spawn" /
    "serve" (default 9876). trail_period_s: how often the growing path strips are
    snapshotted (s of sim time); trail_rate_hz thins their vertices in time (None: all
    samples); max_trail_vertices caps each strip.
    recording_id: fixed for reproducible files, else a fresh UUID.
    """

    def __init__(self, application_id: str = "zenvio", mode: str = "save",
                 path: str | Path | None = None, url: str | None = None, *,
                 port: int | None = None, trail_period_s: float = 0.5,
                 trail_rate_hz: float | None = 20.0, max_trail_vertices: int = 2000,
                 recording_id: str | None = None):
        if mode not in MODES:
            raise ValueError(f"rerun mode: expected one of {', '.join(MODES)}, got {mode!r}")
        if mode == "save" and path is None:
            raise ValueError("rerun mode 'save' needs a path for the .rrd file")
        if trail_period_s < 0 or max_trail_vertices < 2:
            raise ValueError("trail_period_s must be >= 0 and max_trail_vertices >= 2")
        self.mode = mode
        self.path = None if path is None else Path(path)
        if self.path is not None:
            if not self.path.parent.exists():
                raise FileNotFoundError(f"rerun output directory does not exist: {self.path.parent}")
        self.url = url
        self.trail_period_s = float(trail_period_s)
        self.trail_rate_hz = trail_rate_hz
        self.max_trail_vertices = int(max_trail_vertices)
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
        self._closed = False
        self._order: dict[int, int] = {}
        self._live: dict[int, dict] = {}
        self._kf: dict[int, tuple[list, list]] = {}
        self._static_axes: set[str] = set()
        self._placed: set[int] = set()  # agents whose frame is not the world
        self._lock = threading.RLock()
        port = DEFAULT_PORT if port is None else int(port)
        sinks = [rr.FileSink(str(self.path))] if self.path is not None else []
        if mode == "spawn":
            if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                         or os.environ.get("WAYLAND_DISPLAY")):
                raise ValueError("rerun mode 'spawn' needs a display (DISPLAY / WAYLAND_DISPLAY "
                                 "unset): use 'serve' and connect a viewer to it, or 'save'")
            self._rec.spawn(port=port, connect=False)
            self.url = f"rerun+http://127.0.0.1:{port}/proxy"
            sinks.append(rr.GrpcSink(self.url))
        elif mode == "connect":
            self.url = url or DEFAULT_URL
            _check_listening(self.url)
            sinks.append(rr.GrpcSink(self.url))
        elif mode == "serve":
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=port)
            self.url = server.uri
            sinks.append(server)
        self._rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- helpers ---------------------------------------------------------------------
    def agent_color(self, agent_id) -> list[int]:
        """RGB (3,) uint8-valued list: tab10 in order of first appearance (zenvio.eval.plots)."""
        k = self._order.setdefault(int(agent_id), len(self._order))

        return _rgb(_colors(k + 1)[k])

    def _truth_color(self, agent_id) -> list[int]:
        k = self._order.setdefault(int(agent_id), len(self._order))

        return _rgb(_dark(_colors(k + 1)[k]))

    def _axes(self, entity: str) -> None:
        if entity not in self._static_axes:
            self._static_axes.add(entity)
            self._rec.log(entity, rr.TransformAxes3D(axis_length=_AXIS_LENGTH_M), static=True)

    def _send_path(self, entity: str, t, p, color, radius) -> None:
        times, strips = growing_path(t, p, self.trail_period_s, self.max_trail_vertices,
                                     self.trail_rate_hz)
        if not strips:
            return
        self._rec.log(entity, rr.LineStrips3D.from_fields(colors=[color], radii=[radius]), static=True)
        self._rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=times)],
                               columns=rr.LineStrips3D.columns(strips=strips))

    def _send_body(self, entity: str, t, p, q) -> None:
        self._axes(entity)
        self._rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                               columns=rr.Transform3D.columns(translation=p, quaternion=q))

    # -- trajectories ------------------------------------------------------------------
    def log_truth(self, agent_id, truth_t, p, q_xyzw, frame: str = "world") -> None:
        """A whole true trajectory: t (N,) s, p (N, 3) m, q_xyzw (N, 4) (q_ItoG); frame
        as ``check_frame``. Path strip on ``.../truth``, one body row per sample."""
        self.check_frame(agent_id, frame)
        t, p, q = _trajectory(truth_t, p, q_xyzw, "truth")
        if len(t) == 0:
            return
        self._send_path(agent_path(agent_id, "truth"), t, p, self._truth_color(agent_id), _TRUTH_RADIUS)
        self._send_body(agent_path(agent_id, "truth", "body"), t, p, q)

    def log_estimate(self, agent_id, t, p, q, cov=None, frame: str = "world", *,
                     cov_sigma: float = 3.0) -> None:
        """A whole estimated trajectory at once (send_columns): t (N,) s, p (N, 3) m,
        q (N, 4) xyzw q_ItoG, cov (N, 6, 6) over [dtheta, dp] or None; frame as
        ``check_frame``. One body row per pose on ``.../estimate/body``; a cov_sigma
        position ellipsoid per pose."""
        self.check_frame(agent_id, frame)
        t, p, q = _trajectory(t, p, q, "estimate")
        if len(t) == 0:
            return
        color = self.agent_color(agent_id)
        self._send_path(agent_path(agent_id, "estimate"), t, p, color, _PATH_RADIUS)
        self._send_body(agent_path(agent_id, "estimate", "body"), t, p, q)
        if cov is not None:
            cov = np.asarray(cov, dtype=float)
            if cov.shape != (len(t), 6, 6):
                raise ValueError(f"estimate cov: expected shape ({len(t)}, 6, 6), got {cov.shape}")
            finite = np.all(np.isfinite(cov.reshape(len(t), -1)), axis=1)
            if finite.any():
                half, quat = _cov_ellipsoids(cov[finite], cov_sigma)
                ent = agent_path(agent_id, "estimate", "cov")
                self._rec.log(ent, rr.Ellipsoids3D.from_fields(colors=[color]), static=True)
                self._rec.send_columns(ent, indexes=[rr.TimeColumn(TIMELINE, duration=t[finite])],
                                       columns=rr.Ellipsoids3D.columns(centers=p[finite], half_sizes=half,
                                                                       quaternions=quat))

    def log_errors(self, agent_id, t, pos_err_m=None, rot_err_deg=None) -> None:
        """Error time series (t (N,) s; pos_err_m, rot_err_deg (N,)) on
        ``metrics/agent/<id>/pos_err_m`` and ``.../rot_err_deg`` (Scalars)."""
        t = _arr("errors t", t, (-1,))
        color = self.agent_color(agent_id)
        for name, v in (("pos_err_m", pos_err_m), ("rot_err_deg", rot_err_deg)):
            if v is None or len(t) == 0:
                continue
            v = np.asarray(v, dtype=float)
            if v.shape != t.shape:
                raise ValueError(f"errors {name}: expected shape {t.shape}, got {v.shape}")
            ent = f"metrics/agent/{int(agent_id)}/{name}"
            self._rec.log(ent, rr.SeriesLines(colors=[color], names=[f"agent {int(agent_id)} {name}"]),
                          static=True)
            self._rec.send_columns(ent, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                                   columns=rr.Scalars.columns(scalars=v))

    def log_pose(self, agent_id, t: float, p, q) -> None:
        """One live pose (a running node): t s, p (3,) m, q (4,) xyzw. A body row on
        ``.../pose/body``; the trail on ``.../pose`` is re-sent every trail_period_s."""
        p = _arr("pose p", p, (3,))
        q = _arr("pose q", q, (4,))
        with self._lock:  # live nodes log from their own threads (Zenoh callbacks)
            self._log_pose(int(agent_id), float(t), p, q)

    def _log_pose(self, aid: int, t: float, p: np.ndarray, q: np.ndarray) -> None:
        body = agent_path(aid, "pose", "body")
        self._axes(body)
        self._rec.set_time(TIMELINE, duration=t)
        self._rec.log(body, rr.Transform3D(translation=p, quaternion=q))
        st = self._live.get(aid)
        if st is None:
            st = self._live[aid] = {"pts": [], "t_vertex": -np.inf, "t_sent": -np.inf}
            self._rec.log(agent_path(aid, "pose"), rr.LineStrips3D.from_fields(
                colors=[self.agent_color(aid)], radii=[_PATH_RADIUS]), static=True)
        if not self.trail_rate_hz or t - st["t_vertex"] >= 1.0 / self.trail_rate_hz:
            st["pts"].append(p)
            st["t_vertex"] = t
        if t - st["t_sent"] >= self.trail_period_s:
            strip = st["pts"] if st["pts"][-1] is p else st["pts"] + [p]
            if len(strip) >= 2:
                st["t_sent"] = t
                self._rec.log(agent_path(aid, "pose"),
                              rr.LineStrips3D([_decimate(np.asarray(strip), self.max_trail_vertices)]))

    def log_keyframe(self, agent_id, frame_id, t: float, p, q=None) -> None:
        """A new keyframe: frame_id int, t s, p (3,) m (q (4,) accepted, not drawn). The
        ``.../keyframes`` entity gets a row with all the agent's keyframes so far."""
        p = _arr("keyframe p", p, (3,))
        aid = int(agent_id)
        with self._lock:
            pts, labels = self._kf.setdefault(aid, ([], []))
            pts.append(p)
            labels.append(f"kf {int(frame_id)}")
            self._rec.set_time(TIMELINE, duration=float(t))
            self._rec.log(agent_path(aid, "keyframes"), rr.Points3D(
                np.asarray(pts), labels=labels, colors=[self.agent_color(aid)], radii=[0.03],
                show_labels=False))

    def check_frame(self, agent_id, frame: str) -> None:
        """frame: "own" (the agent's estimation frame, always right: the transform on
        ``world/agent/<id>`` places it) or "world" (already world coordinates: only right
        while the agent's frame is the world, as in frames = "shared"; ValueError once a
        transform was set for the agent)."""
        if frame not in ("own", "world"):
            raise ValueError(f"frame: expected 'own' or 'world', got {frame!r}")
        if frame == "world" and int(agent_id) in self._placed:
            raise ValueError(f"agent {int(agent_id)} has its own frame (set_agent_frame / merge): "
                             "log its trajectories with frame='own'")

    def set_agent_frame(self, agent_id, T_ownToWorld, t: float = 0.0) -> None:
        """Place agent ``agent_id``'s frame in the viewer world from sim_time t on:
        T_ownToWorld (4, 4)."""
        T = _arr("T_ownToWorld", T_ownToWorld, (4, 4))
        if not np.allclose(T, np.eye(4)):
            self._placed.add(int(agent_id))
        self._rec.set_time(TIMELINE, duration=float(t))
        self._rec.log(agent_path(agent_id), rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))

    def log_landmarks(self, points, colors=None, entity: str = "world/landmarks",
                      t: float | None = None) -> None:
        """Map points (L, 3) m in the world frame; colors (L, 3) or (3,) uint8 or None;
        static unless t (s) is given (a map that changes over the run)."""
        pts = _arr("landmarks", points, (-1, 3))
        arch = rr.Points3D(pts, colors=[[150, 150, 150]] if colors is None else colors, radii=[0.02])
        if t is None:
            self._rec.log(entity, arch, static=True)
        else:
            self._rec.set_time(TIMELINE, duration=float(t))
            self._rec.log(entity, arch)

    def log_merge_event(self, t: float, text: str, transforms: dict | None = None, root=None) -> None:
        """A hub merge at sim_time t: a TextLog row on ``events/merge``; transforms
        {agent_id: T (4, 4)} re-place each agent's frame in the viewer world from t on
        (``root``, the merge's root agent, is the viewer world here: not needed).
        Live (no truth placement) the merge root's frame is the viewer world, so T =
        T_agentToRoot; where the root was placed with set_agent_frame, pass
        T_rootToWorld @ T_agentToRoot."""
        self._rec.set_time(TIMELINE, duration=float(t))
        self._rec.log("events/merge", rr.TextLog(str(text), level=rr.TextLogLevel.INFO))
        for aid, T in (transforms or {}).items():
            self.set_agent_frame(aid, T, t)

    # -- lifetime ----------------------------------------------------------------------
    def flush(self) -> None:
        self._rec.flush()

    def close(self, timeout_s: float = 10.0) -> None:
        """Flush everything to the sinks and finish the recording (idempotent). A live
        viewer that is gone or never came (connect / spawn) does not fail the run: it is
        logged once, and a tee'd .rrd file is still finished."""
        if self._closed:
            return
        self._closed = True
        try:
            self._rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:  # rerun raises when a gRPC sink cannot deliver
            _log.warning("rerun %s to %s: %s (the live view missed data)", self.mode, self.url, exc)
        self._rec.disconnect()

    def __enter__(self) -> "RunVisualizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_run_rrd(path, ests, truths, landmarks=None, *, keyframes=None, merges=None,
                  application_id: str = "zenvio", cov_sigma: float = 3.0,
                  recording_id: str | None = None,
                  max_dt: float | None = None) -> Path:
    """A finished run as an ``.rrd`` file; returns its path.

    ests: list[PoseEstimates] and truths: list[AgentTruth] in the same order (agent id
    from the truth, as eval.plots); landmarks: sim.types.Landmarks or (L, 3) or None;
    keyframes: {agent_id: iterable of (frame_id, t, p (3,), q (4,))}; merges: iterable
    of (t, text, {agent_id: T (4, 4)} | None), T as in ``log_merge_event``. Own-frame
    agents are placed in the world by their truth's T_ownToWorld. Errors against the truth (no alignment, poses
    matched within max_dt s, as zenvio.eval.metrics) go to ``metrics/agent/<id>/...``.
    """

    if max_dt is None:
        max_dt = metrics.DEFAULT_MAX_DT
    if len(ests) != len(truths):
        raise ValueError(f"write_run_rrd: {len(ests)} estimates but {len(truths)} truths")
    path = Path(path)
    with RunVisualizer(application_id, "save", path, recording_id=recording_id) as viz:
        if landmarks is not None:
            viz.log_landmarks(getattr(landmarks, "p_FinW", landmarks))
        for est, truth in zip(ests, truths):
            aid = int(truth.agent_id)
            T = np.asarray(getattr(truth, "T_ownToWorld", np.eye(4)), dtype=float)
            if not np.allclose(T, np.eye(4)):
                t0 = float(truth.t[0]) if len(truth.t) else 0.0
                viz.set_agent_frame(aid, T, t0)
            viz.log_truth(aid, truth.t, truth.p_IinG, truth.q_ItoG, frame="own")
            cov = getattr(est, "covariance", None)
            if cov is not None and np.asarray(cov).shape != (len(est.t), 6, 6):
                cov = None  # estimates without (or with partial) covariance: no ellipsoids
            viz.log_estimate(aid, est.t, est.p_IinG, est.q_ItoG, cov, "own", cov_sigma=cov_sigma)
            if len(est.t):
                e = metrics.pose_errors(est, truth, "none", max_dt)
                viz.log_errors(aid, e["t"], e["pos_err_m"], e["rot_err_deg"])
        for aid, kfs in (keyframes or {}).items():
            for frame_id, t, p, q in kfs:
                viz.log_keyframe(aid, frame_id, t, p, q)
        for t, text, transforms in (merges or ()):
            viz.log_merge_event(t, text, transforms)
    return path


# -- reading back (tests, and checking a report folder) --------------------------------
def _chunks(path):
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such .rrd file: {path}")
    return RrdReader(path).stream()


def count_rows(path, static: bool = False) -> dict[str, int]:
    """{entity path (no leading '/'): rows} of the first recording in an .rrd file, read
    with rerun's own reader (``rerun.chunk.RrdReader``): the temporal rows, or the
    static ones with ``static=True``."""
    rows: dict[str, int] = {}
    for chunk in _chunks(path):
        if chunk.is_static == static:
            ent = chunk.entity_path.lstrip("/")
            rows[ent] = rows.get(ent, 0) + chunk.num_rows
    return rows


def read_column(path, entity: str, component: str, *, all_instances: bool = False):
    """One component of one entity's temporal rows, sorted by sim_time, read back with
    rerun's reader. -> (t (N,) s, values): (N, ...) float of each row's first instance
    (a list of N arrays when their shapes differ, as line strips), or with all_instances
    a list of N arrays (M_i, ...). component as rerun names it,
    e.g. "Transform3D:translation"."""
    ts, vals = [], []
    for chunk in _chunks(path):
        if chunk.is_static or chunk.entity_path.lstrip("/") != entity.lstrip("/"):
            continue
        rb = chunk.to_record_batch()
        if component not in rb.schema.names or TIMELINE not in rb.schema.names:
            continue
        t_ns = rb.column(TIMELINE).cast("int64").to_numpy(zero_copy_only=False)
        for tn, v in zip(t_ns, rb.column(component).to_pylist()):
            if v:
                ts.append(tn * 1e-9)
                vals.append(np.asarray(v if all_instances else v[0], dtype=float))
    if not ts:
        raise ValueError(f"{path}: no temporal rows of {component} on {entity}")
    order = np.argsort(ts, kind="stable")
    vals = [vals[i] for i in order]
    ragged = all_instances or len({v.shape for v in vals}) > 1  # e.g. growing line strips
    return np.asarray(ts)[order], (vals if ragged else np.stack(vals))


def read_static(path, entity: str, component: str) -> np.ndarray:
    """All instances of a static component (e.g. "Points3D:positions"), (M, ...) float."""
    for chunk in _chunks(path):
        if chunk.is_static and chunk.entity_path.lstrip("/") == entity.lstrip("/"):
            rb = chunk.to_record_batch()
            if component in rb.schema.names:
                return np.asarray(rb.column(component).to_pylist()[-1], dtype=float)
    raise ValueError(f"{path}: no static {component} on {entity}")


def mcap_to_rrd(mcap_path, rrd_path, application_id: str = "zenvio") -> Path:
    """A sensor / traffic MCAP recording converted by rerun's own MCAP reader (protobuf
    messages decoded into columns, timeline = MCAP log_time as a duration) into .rrd.
    The viewer also opens .mcap directly (``rerun FILE.mcap``)."""

    mcap_path, rrd_path = Path(mcap_path), Path(rrd_path)
    if not mcap_path.exists():
        raise FileNotFoundError(f"no such MCAP file: {mcap_path}")
    McapReader(mcap_path, timeline_type="duration_ns").stream().write_rrd(
        rrd_path, application_id=application_id, recording_id=str(uuid.uuid4()))
    return rrd_path


# -- command line glue for the subcommands that offer live viewing ----------------------
def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    """Adds ``--rerun spawn|connect|serve|save`` and ``--rerun-url`` / ``--rerun-port``."""
    parser.add_argument("--rerun", choices=MODES, default=None,
                        help="rerun recording / live view: save (.rrd in the report folder), "
                             "spawn a viewer, connect to one (--rerun-url), or serve gRPC")
    parser.add_argument("--rerun-url", default=None,
                        help=f"viewer to connect to (default {DEFAULT_URL})")
    parser.add_argument("--rerun-port", type=int, default=None,
                        help=f"gRPC port for spawn/serve (default {DEFAULT_PORT})")


def visualizer_from_args(args: argparse.Namespace, rrd_path: str | Path | None,
                         application_id: str = "zenvio") -> RunVisualizer | None:
    """The RunVisualizer asked for by ``add_rerun_args`` flags (None without --rerun);
    rrd_path (the report folder's .rrd) is written in every mode when given."""
    mode = getattr(args, "rerun", None)
    if mode is None:
        return None
    return RunVisualizer(application_id, mode, rrd_path, getattr(args, "rerun_url", None),
                         port=getattr(args, "rerun_port", None))
