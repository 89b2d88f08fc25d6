"""Write a whole simulation (sensors + ground truth + landmarks + scenario) to MCAP.

Sensor channels come from ``protocol.recording``; ground truth lives on its own
channels (``/agent/<id>/truth/pose``, ``/agent/<id>/truth/associations``,
``/world/truth/landmarks``) that estimators never read. See sim/RECORDING.md.

Beside them, channels in Foxglove's well-known schemas (zenvio.protocol.foxglove_messages,
which has the topic table) for a person to look at: the landmarks as a PointCloud in
"world", per agent a FrameTransform world -> agent<id> (``T_ownToWorld``, once), the true
IMU pose as FrameTransform agent<id> -> agent<id>/body (so world -> agent<id>/body resolves)
and a PoseInFrame, both decimated to ``FOXGLOVE_RATE_HZ``, and the whole true path (one
PosesInFrame at the first sample, decimated alike).

Log times: every channel, zenvio's and Foxglove's, on the source clock, ``t0_ns +
round(t * 1e9)`` (t0_ns of the agents, ``zenvio.clock`` metadata; 0 for a simulation of its
own): the scenario and landmarks at t0_ns, truth at its samples. The ``t_ns`` fields inside
zenvio's truth messages stay on the process clock, as before (schema unchanged); readers
use those fields, never the log times (replay only paces by log-time differences).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from mcap_protobuf.writer import Writer

from zenvio import __version__
from zenvio.protocol import foxglove_messages as fx
from zenvio.protocol import sensors_pb2 as pb
from zenvio.protocol.recording import (
    SCHEMA_VERSION,
    _arr,
    _b,
    _check_version,
    _log_time,
    from_ns,
    iter_decoded,
    list_topics,
    recording_t0_ns,
    to_ns,
    topic,
    write_sensors,
)
from zenvio.sim.types import AgentTruth, Landmarks

TRUTH_BATCH = 400  # truth samples per message
FOXGLOVE_RATE_HZ = 20.0  # true poses / transforms on the Foxglove channels, at most
_TRUTH_TOPIC = re.compile(r"^/agent/(\d+)/truth/pose$")
_ASSOC_TOPIC = re.compile(r"^/agent/(\d+)/truth/associations$")


def write_recording(path: str | Path, result) -> int:
    """Write ``result`` (a SimResult) to ``path``; returns the number of messages."""

    path = Path(path)
    if path.parent and not path.parent.exists():
        raise FileNotFoundError(f"output directory does not exist: {path.parent}")
    count = 0
    t0_ns = recording_t0_ns(result.sensors)
    lt0 = _log_time(t0_ns)
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.write_message("/world/scenario", pb.Scenario(
            schema_version=SCHEMA_VERSION, name=result.config.name, seed=int(result.seed),
            config_json=json.dumps(result.config.to_dict()), source=result.config.source,
            generator=f"zenvio {__version__}"), log_time=lt0, publish_time=lt0)
        lm = result.landmarks
        writer.write_message("/world/truth/landmarks", pb.Landmarks(
            schema_version=SCHEMA_VERSION, count=len(lm.ids), ids=_b(lm.ids, np.int64),
            p_FinW=_b(lm.p_FinW, np.float64)), log_time=lt0, publish_time=lt0)
        writer.write_message(fx.LANDMARKS_TOPIC, fx.point_cloud(t0_ns, lm.p_FinW, fx.WORLD_FRAME),
                             log_time=lt0, publish_time=lt0)
        count += 3
        count += write_sensors(writer, result.sensors)
        for tr in result.truth:
            aid = int(tr.agent_id)
            t_ns = to_ns(tr.t)
            for seq, a in enumerate(range(0, len(tr.t), TRUTH_BATCH)):
                b = min(len(tr.t), a + TRUTH_BATCH)
                msg = pb.TruthBatch(
                    schema_version=SCHEMA_VERSION, agent_id=aid, count=b - a, t_ns=_b(t_ns[a:b], np.int64),
                    q_ItoG=_b(tr.q_ItoG[a:b], np.float64), p_IinG=_b(tr.p_IinG[a:b], np.float64),
                    v_IinG=_b(tr.v_IinG[a:b], np.float64), bg=_b(tr.bg[a:b], np.float64),
                    ba=_b(tr.ba[a:b], np.float64), T_ownToWorld=np.asarray(tr.T_ownToWorld, float).ravel().tolist())
                lt = _log_time(t_ns[b - 1] + t0_ns)
                writer.write_message(topic(aid, "truth/pose"), msg, log_time=lt, publish_time=lt, sequence=seq)
                count += 1
            count += _write_foxglove_truth(writer, tr, t0_ns)
        for k, s in enumerate(result.sensors):
            aid = int(s.agent_id)
            if k >= len(result.obs_landmark_ids):
                break
            for seq, (f, ids, out) in enumerate(zip(s.frames, result.obs_landmark_ids[k], result.obs_outlier[k])):
                t = int(to_ns(f.t))
                writer.write_message(topic(aid, "truth/associations"), pb.TruthAssociations(
                    schema_version=SCHEMA_VERSION, agent_id=aid, t_ns=t, count=len(ids),
                    landmark_ids=_b(ids, np.int64), outlier=_b(out, np.uint8)),
                    log_time=_log_time(t + t0_ns), publish_time=_log_time(t + t0_ns), sequence=seq)
                count += 1
        writer.finish()
    return count


def _write_foxglove_truth(writer, tr: AgentTruth, t0_ns: int) -> int:
    """One agent's truth on the Foxglove channels (module docstring); returns messages written."""
    if not len(tr.t):
        return 0
    aid = int(tr.agent_id)
    own, body = fx.agent_frame(aid), fx.body_frame(aid)
    t_ns = to_ns(tr.t, t0_ns)
    keep = fx.decimate(tr.t, FOXGLOVE_RATE_HZ)
    lt = _log_time(t_ns[0])
    writer.write_message(fx.TF_TOPIC, fx.frame_transform_of_matrix(t_ns[0], fx.WORLD_FRAME, own, tr.T_ownToWorld),
                         log_time=lt, publish_time=lt)
    writer.write_message(fx.agent_topic(aid, "truth/path"),
                         fx.poses_in_frame(t_ns[keep[-1]], tr.p_IinG[keep], tr.q_ItoG[keep], own),
                         log_time=lt, publish_time=lt)
    for seq, k in enumerate(keep):
        lt = _log_time(t_ns[k])
        writer.write_message(fx.TF_TOPIC, fx.frame_transform(t_ns[k], own, body, tr.p_IinG[k], tr.q_ItoG[k]),
                             log_time=lt, publish_time=lt)
        writer.write_message(fx.agent_topic(aid, "truth/pose"), fx.pose_in_frame(t_ns[k], tr.p_IinG[k],
                             tr.q_ItoG[k], own), log_time=lt, publish_time=lt, sequence=seq)
    return 2 + 2 * len(keep)


def has_truth(path: str | Path) -> bool:
    """Whether a recording carries the simulator's ground truth (a device's or `zenvio track`'s
    recording does not)."""
    return "/world/truth/landmarks" in list_topics(path)


def read_truth(path: str | Path) -> tuple[list[AgentTruth], Landmarks]:
    """Ground truth per agent (sorted by id) and the world landmarks of a recording."""
    path = Path(path)
    batches: dict[int, list] = {}
    landmarks = None
    wanted = [t for t in list_topics(path) if t == "/world/truth/landmarks" or _TRUTH_TOPIC.match(t)]
    for tp, _lt, msg in iter_decoded(path, wanted):
        if tp == "/world/truth/landmarks":
            _check_version(msg, f"{path}: {tp}")
            landmarks = Landmarks(_arr(msg.ids, np.int64), _arr(msg.p_FinW, np.float64, 3))
            continue
        m = _TRUTH_TOPIC.match(tp)
        if m:
            _check_version(msg, f"{path}: {tp}")
            batches.setdefault(int(m.group(1)), []).append(msg)
    if landmarks is None:
        raise ValueError(f"{path}: no /world/truth/landmarks channel (not a simulator recording?)")
    truths = []
    for aid in sorted(batches):
        ms = sorted(batches[aid], key=lambda x: int(np.frombuffer(x.t_ns[:8], "<i8")[0]))
        cat = lambda f, c: np.concatenate([_arr(getattr(x, f), np.float64, c) for x in ms])  # noqa: E731
        t = np.concatenate([_arr(x.t_ns, np.int64) for x in ms])
        truths.append(AgentTruth(aid, from_ns(t), cat("q_ItoG", 4), cat("p_IinG", 3), cat("v_IinG", 3),
                                 cat("bg", 3), cat("ba", 3), np.array(ms[0].T_ownToWorld, float).reshape(4, 4)))
    return truths, landmarks


def read_associations(path: str | Path) -> dict[int, list[tuple[float, np.ndarray, np.ndarray]]]:
    """Per agent: [(t, landmark_ids (M,), outlier (M,) bool)] per frame (ground truth)."""
    out: dict[int, list] = {}
    for tp, _lt, msg in iter_decoded(path, [t for t in list_topics(path) if _ASSOC_TOPIC.match(t)]):
        m = _ASSOC_TOPIC.match(tp)
        if m:
            out.setdefault(int(m.group(1)), []).append(
                (float(from_ns(msg.t_ns)), _arr(msg.landmark_ids, np.int64), _arr(msg.outlier, np.uint8).astype(bool)))
    for v in out.values():
        v.sort(key=lambda x: x[0])
    return out


def read_scenario(path: str | Path) -> dict:
    """{"name", "seed", "config" (dict), "source", "generator"} of a simulator recording."""
    for tp, _lt, msg in iter_decoded(path, ["/world/scenario"]):
        return {"name": msg.name, "seed": int(msg.seed), "config": json.loads(msg.config_json),
                "source": msg.source, "generator": msg.generator}
    raise ValueError(f"{path}: no /world/scenario channel")
