"""Which time ranges of an agent's history the hub is missing (pure functions).

The hub's recovery (hub/service/recovery.py) compares what its store holds, as (id, t0_ns, t1_ns)
spans sorted by id, with what the agent produced, and asks the agent's history
queryable for the ranges these functions return.
"""
from __future__ import annotations

import numpy as np

T_MIN_S, T_MAX_S = -1e6, 1e9  # "all time" for history requests (int64 ns on the wire)
EPS_S = 1e-6  # windows are (t_start, t_end]: excluding a stored neighbour's end point
KEYFRAME_GAP_FACTOR = 1.5  # an id step this many times the median step is a gap


def to_ns(t: float) -> int:
    """Seconds -> the int nanoseconds the store and the wire hold."""
    return int(round(float(t) * 1e9))


def missing_ranges(spans: list[tuple[int, int, int]], at_count_limit: bool = False,
                   max_age_s: float | None = None) -> list[tuple[float, float]]:
    """Time ranges (s) that hold the windows missing from ``spans`` [(id, t0_ns, t1_ns)]
    sorted by id: before the first stored id (unless retention dropped those: at the
    count limit, or older than max_age_s), in every gap of ids, and after the last."""
    if not spans:
        return [(T_MIN_S, T_MAX_S)]
    out = []
    first_id, first_t0, _ = spans[0]
    last_t1 = spans[-1][2] * 1e-9
    if first_id > 0 and not at_count_limit:
        start = T_MIN_S if max_age_s is None else last_t1 - max_age_s
        if start < first_t0 * 1e-9 - EPS_S:
            out.append((start, first_t0 * 1e-9 - EPS_S))
    for (a, _, a1), (b, b0, _) in zip(spans[:-1], spans[1:]):
        if b > a + 1:
            out.append((a1 * 1e-9 + EPS_S, b0 * 1e-9 - EPS_S))
    out.append((last_t1 + EPS_S, T_MAX_S))
    return out


def keyframe_missing_ranges(spans: list[tuple[int, int, int]], window_gaps: list[tuple[float, float]] = (),
                            at_count_limit: bool = False) -> list[tuple[float, float]]:
    """Time ranges (s) that may hold keyframes the store misses: ``window_gaps`` (the
    ranges of the windows missing before this recovery: the hub was down or dropped
    them), gaps in the stored keyframe ids (a step above KEYFRAME_GAP_FACTOR x the median
    step: keyframes come at a rate, their ids are frame numbers), before the first stored
    keyframe (unless retention dropped those) and after the newest. Sorted, merged.

    spans: [(frame id, t_ns, t_ns)] sorted by id."""
    out = [tuple(r) for r in window_gaps if r[1] < T_MAX_S]  # the open tail comes from the keyframes
    if not spans:
        return [(T_MIN_S, T_MAX_S)]
    ids = np.array([s[0] for s in spans])
    ts = np.array([s[1] for s in spans]) * 1e-9
    steps = np.diff(ids)
    if len(steps):
        med = float(np.median(steps))
        for k in np.flatnonzero(steps > KEYFRAME_GAP_FACTOR * med):
            out.append((ts[k] + EPS_S, ts[k + 1] - EPS_S))
        if not at_count_limit and ids[0] > KEYFRAME_GAP_FACTOR * med:
            out.append((T_MIN_S, ts[0] - EPS_S))
    out.append((float(ts.max()) + EPS_S, T_MAX_S))
    out = sorted((a, b) for a, b in out if b > a)
    merged: list[tuple[float, float]] = []
    for a, b in out:
        if merged and a <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged
