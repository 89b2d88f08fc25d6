"""A run's estimates (and its truth and landmarks) as an MCAP file Foxglove and rerun draw.

``write_run_mcap(path, estimates, truths, landmarks, ...)`` writes, in Foxglove's
well-known schemas (zenvio.protocol.foxglove_messages has the topic table), per agent a
PoseInFrame per estimate (``/foxglove/agent/<id>/pose``), the whole estimated path (one
PosesInFrame, ``.../path``), the true path when judged (``.../truth/path``) and, where the
truth gives it, the FrameTransform world -> agent<id> (``/foxglove/tf``); the simulator's
landmarks as a PointCloud in "world" (``/foxglove/world/landmarks``). Poses are in the
agent's estimation frame: "agent<id>" in frames = "own" mode, "world" when the fleet
shares one. Log times: the estimates' times on the source clock (``t0_ns + round(t * 1e9)``,
t0_ns of the sensors, epoch ns for a dataset); paths and landmarks at the first estimate.
``export_run_mcap(path, seed_run)`` is what ``zenvio run --mcap`` calls.
"""
from __future__ import annotations

from pathlib import Path

from mcap_protobuf.writer import Writer

from zenvio.protocol import foxglove_messages as fx
from zenvio.protocol.recording import CLOCK_METADATA, to_ns

# default colors (RGBA 0-1): landmarks grey
_LANDMARK_RGBA = (0.6, 0.6, 0.6, 1.0)


def write_run_mcap(path, estimates: list, truths: list | None = None, landmarks=None, agent_ids=None,
                   own_frames: bool = False, t0_ns: int = 0) -> Path:
    """Write the estimates (list of PoseEstimates, one per agent) with their truths (list of
    AgentTruth or None, same order), the landmarks (Landmarks or None) to ``path``.
    agent_ids defaults to 0, 1, ...; own_frames: poses are in "agent<id>" (else "world")."""
    path = Path(path)
    if not path.parent.exists():
        raise FileNotFoundError(f"output directory does not exist: {path.parent}")
    ids = list(range(len(estimates))) if agent_ids is None else [int(a) for a in agent_ids]
    truths = list(truths) if truths is not None else [None] * len(estimates)
    t_first = min((float(e.t[0]) for e in estimates if len(e.t)), default=0.0)
    lt0 = max(int(to_ns(t_first, t0_ns)), 0)
    with path.open("wb") as fh:
        w = Writer(fh)
        w.add_metadata(CLOCK_METADATA, {"t0_ns": str(int(t0_ns))})
        if landmarks is not None and len(landmarks.p_FinW):
            w.write_message(fx.LANDMARKS_TOPIC, fx.point_cloud(lt0, landmarks.p_FinW, fx.WORLD_FRAME,
                                                               rgba=_LANDMARK_RGBA), log_time=lt0, publish_time=lt0)
        for aid, est, truth in zip(ids, estimates, truths):
            frame = fx.agent_frame(aid) if own_frames else fx.WORLD_FRAME
            if own_frames and truth is not None:
                w.write_message(fx.TF_TOPIC, fx.frame_transform_of_matrix(lt0, fx.WORLD_FRAME, frame,
                                                                          truth.T_ownToWorld),
                                log_time=lt0, publish_time=lt0)
            if truth is not None and len(truth.t):
                keep = fx.decimate(truth.t, 20.0)
                w.write_message(fx.agent_topic(aid, "truth/path"),
                                fx.poses_in_frame(int(to_ns(truth.t[keep[-1]], t0_ns)), truth.p_IinG[keep],
                                                  truth.q_ItoG[keep], frame), log_time=lt0, publish_time=lt0)
            if not len(est.t):
                continue
            t_ns = to_ns(est.t, t0_ns)
            w.write_message(fx.agent_topic(aid, "path"), fx.poses_in_frame(t_ns[-1], est.p_IinG, est.q_ItoG, frame),
                            log_time=lt0, publish_time=lt0)
            for seq, (tn, p, q) in enumerate(zip(t_ns, est.p_IinG, est.q_ItoG)):
                lt = max(int(tn), 0)
                w.write_message(fx.agent_topic(aid, "pose"), fx.pose_in_frame(tn, p, q, frame),
                                log_time=lt, publish_time=lt, sequence=seq)
        w.finish()
    return path


def export_run_mcap(path, seed_run) -> Path:
    """``zenvio run --mcap``: a seed run (zenvio.cli.run.SeedRun: runs, truths, sensors and,
    for a simulated source, the landmarks)."""
    sensors = seed_run.sensors
    own = bool(sensors) and all(s.frame_mode == "own" for s in sensors)
    t0 = int(sensors[0].t0_ns) if sensors else 0
    return write_run_mcap(path, [r.estimates for r in seed_run.runs], seed_run.truths,
                          getattr(seed_run, "landmarks", None), agent_ids=[r.agent_id for r in seed_run.runs],
                          own_frames=own, t0_ns=t0)
