"""Run a Tracker over an image source: its CameraFrames and a report of how tracking went.

A source is duck-typed (zenvio.sources' reader interface): ``.calibration.camera``
(zenvio.sensors.CameraModel), ``.images()`` yielding objects with ``.t`` (s) and ``.image``
((H, W) uint8) in time order, and ``.skipped`` (a dict of what the reader left out, e.g.
listed images whose file is missing).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from zenvio.agent.frontend.options import FrontendOptions
from zenvio.agent.frontend.tracker import Tracker
from zenvio.sensors import CameraFrame


def track_source(source: Any, agent_id: int, options: FrontendOptions | None = None,
                 progress: Callable[[int, CameraFrame], None] | None = None
                 ) -> tuple[list[CameraFrame], dict]:
    """Track every image of ``source`` with one Tracker.

    agent_id names the agent in the report (track ids are local to it); progress, if
    given, is called as progress(frames done, frame) after each image. Returns the frames
    and {"agent_id", "frames" (images tracked), "tracks_per_frame_mean",
    "ms_per_frame_mean", "ms_per_frame_p95" (Tracker.track wall time), "survival_mean"
    (mean over consecutive frames of the share of a frame's tracks still tracked in the
    next), "lost" (tracks lost, by reason, summed), "new" (tracks started), "skipped"
    (source.skipped)}.
    """
    tracker = Tracker(source.calibration.camera, options)
    frames: list[CameraFrame] = []
    ms: list[float] = []
    survival: list[float] = []
    lost: dict[str, int] = {}
    new = 0
    for item in source.images():
        frame = tracker.track(item.t, item.image)
        stats = tracker.last
        ms.append(stats.ms)
        new += stats.new
        for reason, n in stats.lost.items():
            lost[reason] = lost.get(reason, 0) + n
        if frames and len(frames[-1].track_ids):
            kept = np.isin(frames[-1].track_ids, frame.track_ids, assume_unique=True)
            survival.append(float(kept.mean()))
        frames.append(frame)
        if progress is not None:
            progress(len(frames), frame)
    report = {
        "agent_id": int(agent_id),
        "frames": len(frames),
        "tracks_per_frame_mean": float(np.mean([len(f.track_ids) for f in frames])) if frames else 0.0,
        "ms_per_frame_mean": float(np.mean(ms)) if ms else 0.0,
        "ms_per_frame_p95": float(np.percentile(ms, 95)) if ms else 0.0,
        "survival_mean": float(np.mean(survival)) if survival else 0.0,
        "lost": lost,
        "new": new,
        "skipped": dict(source.skipped),
    }
    return frames, report
