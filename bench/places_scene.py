"""Synthetic places for testing and benchmarking the keyframe database (numpy only).

A world of ``n_places`` separate places, each a cloud of 3D points in front of a
reference camera; every point has a 256-bit base descriptor. Some points come in
look-alike groups (members in different places share a base descriptor up to
``lookalike_bits`` bits: repeated texture). A view of a place is a camera near the
reference pose; its features are the visible points projected to normalized
coordinates with pixel noise, their descriptors the base with random bit flips, and
fresh local track ids. ``point_id`` is the hidden identity that scores the matches.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.places import KeyframeDatabase, PlaceKeyframe

FOCAL_PX = 458.0  # EuRoC-like camera: 752 x 480 px
HALF_WIDTH = 376.0 / FOCAL_PX
HALF_HEIGHT = 240.0 / FOCAL_PX


@dataclass
class World:
    """points_W (L, 3) m; base (L, 32) uint8; place_of (L,) int; place_R_CtoW (P, 3, 3),
    place_p_CinW (P, 3): each place's reference camera."""

    points_W: np.ndarray
    base: np.ndarray
    place_of: np.ndarray
    place_R_CtoW: np.ndarray
    place_p_CinW: np.ndarray

    @property
    def n_places(self) -> int:
        return len(self.place_p_CinW)


@dataclass
class View:
    """One synthetic frame: xy_n (M, 2), descriptors (M, 32), track_ids (M,), point_id (M,)
    (the hidden identity: -1 for an outlier observation), place, R_CtoW, p_CinW."""

    xy_n: np.ndarray
    descriptors: np.ndarray
    track_ids: np.ndarray
    point_id: np.ndarray
    place: int
    R_CtoW: np.ndarray
    p_CinW: np.ndarray


def flip_bits(rng: np.random.Generator, desc: np.ndarray, p: float) -> np.ndarray:
    """desc (M, 32) uint8 with every bit flipped independently with probability p."""
    bits = np.unpackbits(desc, axis=1)
    bits ^= (rng.random(bits.shape) < p).astype(np.uint8)
    return np.packbits(bits, axis=1)


def make_world(
    rng: np.random.Generator,
    n_places: int = 20,
    points_per_place: int = 150,
    lookalike_fraction: float = 0.2,
    lookalike_group_size: int = 4,
    lookalike_bits: int = 12,
    depth_m: tuple[float, float] = (2.0, 8.0),
) -> World:
    """Places 50 m apart along x, each camera looking along a random yaw, points in view."""
    Rs, ps, pts, owner = [], [], [], []
    for p in range(n_places):
        R = Rotation.from_euler("y", rng.uniform(-np.pi, np.pi)).as_matrix()
        c = np.array([50.0 * p, 0.0, 0.0])
        z = rng.uniform(*depth_m, points_per_place)
        x = rng.uniform(-HALF_WIDTH, HALF_WIDTH, points_per_place) * z
        y = rng.uniform(-HALF_HEIGHT, HALF_HEIGHT, points_per_place) * z
        pts.append(np.stack([x, y, z], 1) @ R.T + c)
        owner.append(np.full(points_per_place, p))
        Rs.append(R)
        ps.append(c)
    points = np.concatenate(pts)
    place_of = np.concatenate(owner)
    base = rng.integers(0, 256, (len(points), 32), dtype=np.uint8)
    # Look-alike groups: random points (almost always in different places) share a
    # base descriptor up to lookalike_bits differing bits.
    n_groups = int(lookalike_fraction * len(points) / lookalike_group_size)
    if n_groups > 0:
        members = rng.permutation(len(points))[: n_groups * lookalike_group_size]
        members = members.reshape(n_groups, lookalike_group_size)
        shared = rng.integers(0, 256, (n_groups, 1, 32), dtype=np.uint8)
        shared = np.broadcast_to(shared, (n_groups, lookalike_group_size, 32)).reshape(-1, 32)
        base[members.reshape(-1)] = flip_bits(rng, shared, lookalike_bits / 256)
    return World(points, base, place_of, np.array(Rs), np.array(ps))


def make_view(
    rng: np.random.Generator,
    world: World,
    place: int,
    *,
    baseline_m: float = 0.5,
    rotation_deg: float = 8.0,
    flip_prob: float = 0.08,
    noise_px: float = 1.0,
    outlier_rate: float = 0.02,
    max_features: int = 120,
) -> View:
    """A view of ``place`` from a camera displaced ~baseline_m and rotated ~rotation_deg."""
    R_ref, p_ref = world.place_R_CtoW[place], world.place_p_CinW[place]
    dR = Rotation.from_rotvec(rng.normal(0, np.deg2rad(rotation_deg) / np.sqrt(3), 3)).as_matrix()
    R_CtoW = R_ref @ dR
    p_CinW = p_ref + R_ref @ (rng.normal(0, baseline_m / np.sqrt(3), 3))
    ids = np.flatnonzero(world.place_of == place)
    P_C = (world.points_W[ids] - p_CinW) @ R_CtoW  # rows: R_CtoW^T (p_W - p_C)
    z = P_C[:, 2]
    xy = P_C[:, :2] / np.maximum(z, 1e-9)[:, None]
    vis = (z > 0.3) & (np.abs(xy[:, 0]) < HALF_WIDTH) & (np.abs(xy[:, 1]) < HALF_HEIGHT)
    sel = rng.permutation(np.flatnonzero(vis))[:max_features]
    xy = xy[sel] + rng.normal(0, noise_px / FOCAL_PX, (len(sel), 2))
    point_id = ids[sel].copy()
    desc = flip_bits(rng, world.base[point_id], flip_prob)
    out = rng.random(len(sel)) < outlier_rate  # moved to a random wrong pixel
    xy[out] = rng.uniform([-HALF_WIDTH, -HALF_HEIGHT], [HALF_WIDTH, HALF_HEIGHT], (out.sum(), 2))
    point_id[out] = -1
    track_ids = rng.choice(10**9, len(sel), replace=False).astype(np.int64)
    return View(xy, desc, track_ids, point_id, place, R_CtoW, p_CinW)


def shuffled_geometry(rng: np.random.Generator, view: View) -> View:
    """The same descriptors and track ids with the keypoints permuted (a mismatched keyframe)."""
    perm = rng.permutation(len(view.xy_n))
    return View(view.xy_n[perm], view.descriptors, view.track_ids, np.full(len(perm), -1),
                view.place, view.R_CtoW, view.p_CinW)


def pair_truth(query: View, kf: View, pairs: np.ndarray) -> np.ndarray:
    """(K,) bool: pairs [query_track_id, kf_track_id] that join the same 3D point."""
    q = dict(zip(query.track_ids.tolist(), query.point_id.tolist()))
    k = dict(zip(kf.track_ids.tolist(), kf.point_id.tolist()))
    return np.array([q[a] >= 0 and q[a] == k[b] for a, b in pairs.tolist()], dtype=bool)


def rejection_trials(n_trials: int, options, seed: int = 5000, n_places: int = 8,
                     max_features: int = 120) -> dict:
    """Seeded false-accept trials against look-alikes and injected keyframes.

    Every trial builds a database (places.KeyframeDatabase(options)) holding one view
    per place (50 % of points in look-alike groups) from agent 1, an injected keyframe
    with the query place's descriptors and shuffled keypoints, and a 'look-alike place'
    (the query place's descriptors on another place's keypoints), both from agent 2.
    In odd trials the query place's true keyframe is left out. Any accepted match other
    than agent 1's keyframe of the query place is a false accept. max_features caps the
    features per view. Returns counts:
    accepted, wrong, absent_trials, absent_accepts, present, hits, pairs, wrong_pairs.
    """

    c = dict.fromkeys(("accepted", "wrong", "absent_trials", "absent_accepts", "present",
                       "hits", "pairs", "wrong_pairs"), 0)
    for trial in range(n_trials):
        rng = np.random.default_rng(seed + trial)
        world = make_world(rng, n_places=n_places, lookalike_fraction=0.5)
        place = trial % n_places
        include_true = trial % 2 == 0
        db = KeyframeDatabase(options)
        views = {}
        for p in range(n_places):
            if p != place or include_true:
                views[p] = make_view(rng, world, p, max_features=max_features)
                db.add(PlaceKeyframe(1, p, float(p), views[p].xy_n, views[p].descriptors,
                                views[p].track_ids))
        fake = shuffled_geometry(rng, make_view(rng, world, place, max_features=max_features))
        db.add(PlaceKeyframe(2, 100, 0.0, fake.xy_n, fake.descriptors, fake.track_ids))
        same = make_view(rng, world, place, max_features=max_features)
        other = make_view(rng, world, (place + 3) % n_places, max_features=max_features)
        m = min(len(same.track_ids), len(other.track_ids))
        db.add(PlaceKeyframe(2, 101, 0.0, other.xy_n[:m], same.descriptors[:m], same.track_ids[:m]))
        q = make_view(rng, world, place, max_features=max_features)
        matches = db.query(q.xy_n, q.descriptors, q.track_ids)
        c["absent_trials"] += not include_true
        c["absent_accepts"] += (not include_true) and bool(matches)
        c["present"] += include_true
        for match in matches:
            c["accepted"] += 1
            if (match.agent_id, match.frame_id) != (1, place):
                c["wrong"] += 1
                continue
            c["hits"] += 1
            ok = pair_truth(q, views[place], match.pairs)
            c["pairs"] += len(ok)
            c["wrong_pairs"] += int((~ok).sum())
    return c
