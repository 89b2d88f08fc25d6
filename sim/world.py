"""Worlds of persistent landmarks: AR table room, Manhattan building, fitted room.

Each landmark has a position, a reference viewing direction (the surface normal for
surface points; the spawn direction for OpenVINS-style points) and reference distance
(used by the descriptor model), and a base 256-bit descriptor (look-alike groups
share a base with few differing bits). Surface landmarks are back-face culled.
Walls and floor slabs of the building are axis-aligned rectangles that occlude.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from zenvio.sim.scenario import DescriptorConfig, WorldConfig

SURFACE_OFFSET_M = 0.01  # surface landmarks sit 1 cm in front of their surface


@dataclass
class Occluders:
    """Axis-aligned rectangles: axis (W,) int (the normal axis), c (W,) coordinate on
    that axis, lo/hi (W, 3) bounds (the normal-axis entries equal c)."""

    axis: np.ndarray
    c: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def __len__(self) -> int:
        return len(self.c)

    def blocked(self, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(M,) bool: the segment origin -> points[m] crosses a rectangle.

        Vectorized over points x rectangles, after a bounding-box prefilter that keeps
        only rectangles overlapping the segments' common bounding box.
        """
        if len(self) == 0 or len(points) == 0:
            return np.zeros(len(points), dtype=bool)
        box_lo = np.minimum(points.min(axis=0), origin)
        box_hi = np.maximum(points.max(axis=0), origin)
        keep = np.all((self.hi >= box_lo) & (self.lo <= box_hi), axis=1)
        if not np.any(keep):
            return np.zeros(len(points), dtype=bool)
        ax, c, lo, hi = self.axis[keep], self.c[keep], self.lo[keep], self.hi[keep]
        d = points - origin  # (M, 3)
        d_ax = d[:, ax]  # (M, W)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (c - origin[ax]) / d_ax
        # Only pairs whose plane lies strictly between camera and point get the
        # in-rectangle test (sparse: most pairs are rejected here).
        m_i, w_i = np.nonzero((s > 1e-9) & (s < 1.0))
        if len(m_i) == 0:
            return np.zeros(len(points), dtype=bool)
        X = origin + s[m_i, w_i][:, None] * d[m_i]
        inside = np.all((X >= lo[w_i] - 1e-9) & (X <= hi[w_i] + 1e-9), axis=1)
        out = np.zeros(len(points), dtype=bool)
        out[m_i[inside]] = True
        return out


@dataclass
class World:
    """Landmarks (L,) with per-landmark viewing model; optional occluders; bounds."""

    p_FinW: np.ndarray
    ref_dir: np.ndarray  # (L, 3) unit
    ref_dist: np.ndarray  # (L,) m
    surface: np.ndarray  # (L,) bool: back-face culled along ref_dir
    descriptors: np.ndarray  # (L, 32) uint8 base descriptors
    saliency: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (L,) in [0, 1)
    occluders: Occluders | None = None
    bounds_lo: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    bounds_hi: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    # Building storeys (optional): storey index per landmark, storey height, and the x
    # where the open stair hall starts. Slabs cover x < hall_x completely, so from a
    # camera at x < hall_x only its own storey and the hall can be visible.
    storey: np.ndarray | None = None
    storey_height_m: float = 0.0
    hall_x_m: float = np.inf
    _pvs: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.p_FinW)

    def potentially_visible(self, p_CinG: np.ndarray) -> np.ndarray | None:
        """Indices of landmarks not certainly hidden by slabs from p_CinG (None: all)."""
        if self.storey is None or p_CinG[0] >= self.hall_x_m:
            return None
        s = int(np.floor(p_CinG[2] / self.storey_height_m))
        if s not in self._pvs:
            hall = self.p_FinW[:, 0] >= self.hall_x_m - 0.05
            self._pvs[s] = np.flatnonzero((self.storey == s) | hall)
        return self._pvs[s]

    @property
    def ids(self) -> np.ndarray:
        return np.arange(len(self), dtype=np.int64)

    def extend_inplace(self, p: np.ndarray, ref_dir: np.ndarray, ref_dist: np.ndarray,
                       surface: np.ndarray, descriptors: np.ndarray,
                       saliency: np.ndarray) -> np.ndarray:
        """Append landmarks; returns their new indices."""
        start = len(self)
        self.saliency = np.concatenate([self.saliency, saliency])
        self.p_FinW = np.vstack([self.p_FinW, p])
        self.ref_dir = np.vstack([self.ref_dir, ref_dir])
        self.ref_dist = np.concatenate([self.ref_dist, ref_dist])
        self.surface = np.concatenate([self.surface, surface])
        self.descriptors = np.vstack([self.descriptors, descriptors])
        return np.arange(start, len(self))


# ----------------------------------------------------------------------------- descriptors


def make_descriptors(rng: np.random.Generator, n: int, cfg: DescriptorConfig) -> np.ndarray:
    """(n, 32) uint8 base descriptors; a fraction in look-alike groups."""
    desc = rng.integers(0, 256, size=(n, 32), dtype=np.uint8)
    n_look = int(round(cfg.lookalike_fraction * n))
    g = cfg.lookalike_group_size
    n_groups = n_look // g
    if n_groups == 0:
        return desc
    members = rng.permutation(n)[: n_groups * g].reshape(n_groups, g)
    for grp in members:
        base = rng.integers(0, 256, size=32, dtype=np.uint8)
        bits = np.unpackbits(np.broadcast_to(base, (g, 32)).copy(), axis=1)
        for row in range(g):
            flip = rng.choice(256, size=cfg.lookalike_bits, replace=False)
            bits[row, flip] ^= 1
        desc[grp] = np.packbits(bits, axis=1)
    return desc


# ----------------------------------------------------------------------------- builders


class _Builder:
    """Accumulates surface/clutter landmarks and occluder rectangles."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.p: list[np.ndarray] = []
        self.n: list[np.ndarray] = []
        self.surf: list[np.ndarray] = []
        self.occ: list[tuple[int, float, np.ndarray, np.ndarray]] = []

    def rect(self, axis: int, c: float, lo, hi, normal_sign: float, density: float,
             occlude: bool = False, both_sides: bool = False) -> None:
        """Landmarks on an axis-aligned rectangle (normal along +-axis), optional occluder."""
        lo = np.asarray(lo, float).copy()
        hi = np.asarray(hi, float).copy()
        lo[axis] = hi[axis] = c
        others = [i for i in range(3) if i != axis]
        area = float(np.prod(hi[others] - lo[others]))
        sides = (normal_sign, -normal_sign) if both_sides else (normal_sign,)
        for sgn in sides:
            k = self.rng.poisson(density * area)
            if k:
                pts = self.rng.uniform(lo, hi, size=(k, 3))
                pts[:, axis] = c + sgn * SURFACE_OFFSET_M
                nrm = np.zeros((k, 3))
                nrm[:, axis] = sgn
                self.p.append(pts)
                self.n.append(nrm)
                self.surf.append(np.ones(k, bool))
        if occlude:
            self.occ.append((axis, c, lo, hi))

    def box_surfaces(self, lo, hi, density: float, inward: bool, skip=()) -> None:
        """Landmarks on the 6 faces of a box; inward normals (a room) or outward (an object)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        for axis in range(3):
            for end, sign_out in ((lo, -1.0), (hi, 1.0)):
                if (axis, sign_out) in skip:
                    continue
                self.rect(axis, end[axis], lo, hi, -sign_out if inward else sign_out, density)

    def clutter(self, pts: np.ndarray) -> None:
        k = len(pts)
        if k == 0:
            return
        # Reference view of an object point: from the upper hemisphere (looked at from
        # above or the side, as handheld/walking cameras do).
        d = self.rng.normal(size=(k, 3))
        d[:, 2] = np.abs(d[:, 2])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        self.p.append(pts)
        self.n.append(d)
        self.surf.append(np.zeros(k, bool))

    def build(self, desc_cfg: DescriptorConfig, bounds_lo, bounds_hi) -> World:
        p = np.vstack(self.p) if self.p else np.zeros((0, 3))
        n = np.vstack(self.n) if self.n else np.zeros((0, 3))
        surf = np.concatenate(self.surf) if self.surf else np.zeros(0, bool)
        ref_dist = self.rng.uniform(1.5, 4.0, size=len(p))
        desc = make_descriptors(self.rng, len(p), desc_cfg)
        occ = None
        if self.occ:
            occ = Occluders(
                axis=np.array([o[0] for o in self.occ], dtype=np.int64),
                c=np.array([o[1] for o in self.occ]),
                lo=np.array([o[2] for o in self.occ]),
                hi=np.array([o[3] for o in self.occ]),
            )
        sal = self.rng.random(len(p))
        return World(p, n, ref_dist, surf, desc, sal, occ, np.asarray(bounds_lo, float),
                     np.asarray(bounds_hi, float))


def build_ar_table(rng: np.random.Generator, w: WorldConfig, d: DescriptorConfig) -> World:
    """Room (room_size_m, centred at the origin in x/y, floor z = 0) with a central table.

    Landmarks on walls, floor, ceiling (wall_density), dense on the table top and sides
    (table_density) and table_clutter points in the 0.4 m above the table top (objects).
    """
    b = _Builder(rng)
    sx, sy, sz = w.room_size_m
    lo, hi = np.array([-sx / 2, -sy / 2, 0.0]), np.array([sx / 2, sy / 2, sz])
    b.box_surfaces(lo, hi, w.wall_density, inward=True)
    tx, ty, tz = w.table_size_m
    tlo, thi = np.array([-tx / 2, -ty / 2, 0.0]), np.array([tx / 2, ty / 2, tz])
    b.box_surfaces(tlo, thi, w.table_density, inward=False, skip=((2, -1.0),))
    pts = rng.uniform([-tx / 2 * 0.9, -ty / 2 * 0.9, tz + 0.02], [tx / 2 * 0.9, ty / 2 * 0.9, tz + 0.4],
                      size=(w.table_clutter, 3))
    b.clutter(pts)
    return b.build(d, lo, hi)


def build_room(rng: np.random.Generator, w: WorldConfig, d: DescriptorConfig,
               paths: list[np.ndarray]) -> World:
    """Box around the given paths (ARCHITECTURE.md "Scenarios").

    Bounding box + margin_m horizontally, floor floor_below_m below the lowest pose,
    ceiling ceiling_above_m above the highest; landmarks on walls, floor and ceiling
    (wall_density) and clutter (clutter_density per m^3) at least clutter_clearance_m
    from every path sample.
    """

    allp = np.vstack(paths)
    lo = allp.min(axis=0) - np.array([w.margin_m, w.margin_m, w.floor_below_m])
    hi = allp.max(axis=0) + np.array([w.margin_m, w.margin_m, w.ceiling_above_m])
    b = _Builder(rng)
    b.box_surfaces(lo, hi, w.wall_density, inward=True)
    volume = float(np.prod(hi - lo))
    k = rng.poisson(w.clutter_density * volume)
    if k:
        pts = rng.uniform(lo + 0.05, hi - 0.05, size=(k, 3))
        dist, _ = cKDTree(allp).query(pts)
        b.clutter(pts[dist >= w.clutter_clearance_m])
    return b.build(d, lo, hi)


@dataclass
class BuildingLayout:
    """Geometry of the Manhattan building, for route planning (all in metres)."""

    floors: int
    H: float
    L: float  # corridor length (x from 0 to L)
    wc: float  # corridor width (y in [-wc/2, wc/2])
    D: float  # room depth
    n: int  # rooms per side
    door: float
    hall: float = 6.0  # stair hall length beyond x = L

    def room_center(self, side: int, i: int, floor: int) -> np.ndarray:
        w = self.L / self.n
        y = side * (self.wc / 2 + self.D / 2)
        return np.array([(i + 0.5) * w, y, floor * self.H])

    def door_x(self, i: int) -> float:
        return (i + 0.5) * self.L / self.n


def build_building(rng: np.random.Generator, w: WorldConfig, d: DescriptorConfig
                   ) -> tuple[World, BuildingLayout]:
    """Multi-floor Manhattan building: per floor a corridor along x with rooms on both
    sides (doors in the corridor walls), a stair hall at x in [L, L + 6] with a straight
    flight per floor in the band y < -wc/2. Walls and floor slabs occlude; landmarks on
    walls (both sides of interior walls), floors, ceilings and the stair flights; none
    inside slabs."""
    lay = BuildingLayout(w.floors, w.floor_height_m, w.corridor_length_m, w.corridor_width_m,
                         w.room_depth_m, w.rooms_per_side, w.door_width_m)
    b = _Builder(rng)
    H, L, wc, D, n, dw, hall = lay.H, lay.L, lay.wc, lay.D, lay.n, lay.door, lay.hall
    ymax = wc / 2 + D
    rw = L / n
    dens = w.wall_density
    for f in range(w.floors):
        z0, z1 = f * H, (f + 1) * H
        # Outer walls of the whole floor (inward faces), they also occlude.
        b.rect(0, 0.0, [0, -ymax, z0], [0, ymax, z1], +1, dens, occlude=True)
        b.rect(0, L + hall, [0, -ymax, z0], [0, ymax, z1], -1, dens, occlude=True)
        b.rect(1, -ymax, [0, 0, z0], [L + hall, 0, z1], +1, dens, occlude=True)
        b.rect(1, ymax, [0, 0, z0], [L + hall, 0, z1], -1, dens, occlude=True)
        # Corridor walls with one door per room, both faces carry landmarks.
        for side in (-1, 1):
            y = side * wc / 2
            for i in range(n):
                x_door = (i + 0.5) * rw
                for xa, xb in ((i * rw, x_door - dw / 2), (x_door + dw / 2, (i + 1) * rw)):
                    b.rect(1, y, [xa, 0, z0], [xb, 0, z1], -side, dens, occlude=True, both_sides=True)
                # Lintel above the door (2.1 m door height).
                b.rect(1, y, [x_door - dw / 2, 0, z0 + 2.1], [x_door + dw / 2, 0, z1], -side, dens,
                       occlude=True, both_sides=True)
            # Walls between rooms and the wall closing the rooms towards the stair hall.
            ya, yb = sorted((y, side * ymax))
            for i in range(1, n + 1):
                b.rect(0, i * rw, [0, ya, z0], [0, yb, z1], -1, dens, occlude=True, both_sides=True)
        # Floor and ceiling of this storey (rooms + corridor), and slabs as occluders.
        b.rect(2, z0, [0, -ymax, 0], [L, ymax, 0], +1, dens)
        b.rect(2, z1, [0, -ymax, 0], [L, ymax, 0], -1, dens)
        b.occ.append((2, z0, np.array([0, -ymax, z0]), np.array([L, ymax, z0])))
        b.occ.append((2, z1, np.array([0, -ymax, z1]), np.array([L, ymax, z1])))
        # Stair hall: landing floor (y >= -wc/2) at this level; the flight band below it
        # is open to the next level (no slab over the flight).
        b.rect(2, z0, [L, -wc / 2, 0], [L + hall, ymax, 0], +1, dens)
        b.occ.append((2, z0, np.array([L, -wc / 2, z0]), np.array([L + hall, ymax, z0])))
        if f == w.floors - 1:
            b.rect(2, z1, [L, -ymax, 0], [L + hall, ymax, 0], -1, dens)
        if f == 0:
            b.rect(2, z0, [L, -ymax, 0], [L + hall, -wc / 2, 0], +1, dens)
        if f < w.floors - 1:
            # The flight: a ramp from (L + 0.5, z0) to (L + hall - 0.5, z1).
            run = hall - 1.0
            k = rng.poisson(dens * run * (ymax - wc / 2) * 1.2)
            xs = rng.uniform(L + 0.5, L + hall - 0.5, k)
            ys = rng.uniform(-ymax, -wc / 2, k)
            zs = z0 + (xs - L - 0.5) / run * H + SURFACE_OFFSET_M
            b.p.append(np.column_stack([xs, ys, zs]))
            nrm = np.tile(np.array([-H, 0.0, run]) / np.hypot(H, run), (k, 1))
            b.n.append(nrm)
            b.surf.append(np.ones(k, bool))
    lo = np.array([0.0, -ymax, 0.0])
    hi = np.array([L + hall, ymax, w.floors * H])
    world = b.build(d, lo, hi)
    world.storey = np.floor(world.p_FinW[:, 2] / H).astype(np.int64)
    world.storey_height_m = H
    world.hall_x_m = L
    return world, lay


def building_route(rng: np.random.Generator, lay: BuildingLayout, agent: int, n_agents: int,
                   length_m: float, head_m: float) -> np.ndarray:
    """Waypoints (M, 3) of head positions for one agent: visits rooms on its own part of
    the building (agents split the rooms and floors, small overlap in the corridors),
    and takes the stairs when its share spans floors."""
    slots = [(f, side, i) for f in range(lay.floors) for i in range(lay.n) for side in (-1, 1)]
    per = max(1, len(slots) // n_agents)
    mine = slots[agent * per:(agent + 1) * per] if agent < n_agents - 1 else slots[agent * per:]
    if not mine:
        mine = [slots[agent % len(slots)]]
    # A share spanning floors alternates between them (rooms nearest the stairs first),
    # so the stairs are used early rather than after every room of a floor.
    by_floor = {}
    for slot in sorted(mine, key=lambda x: (x[0], -x[2])):
        by_floor.setdefault(slot[0], []).append(slot)
    if len(by_floor) > 1:
        queues = list(by_floor.values())
        mine = [q[i] for i in range(max(map(len, queues))) for q in queues if i < len(q)]
    pts: list[np.ndarray] = []
    cur_floor = mine[0][0]

    def at(x, y, f):
        return np.array([x, y, f * lay.H + head_m])

    def climb(f_from, f_to):
        # Along the corridor to the hall, down the flight band, up the ramp, back on the landing.
        for f in range(f_from, f_to):
            pts.extend([at(lay.L + 0.2, 0.0, f), at(lay.L + 0.2, -(lay.wc / 2 + lay.D / 2), f),
                        np.array([lay.L + 0.5, -(lay.wc / 2 + lay.D / 2), f * lay.H + head_m]),
                        np.array([lay.L + lay.hall - 0.5, -(lay.wc / 2 + lay.D / 2), (f + 1) * lay.H + head_m]),
                        at(lay.L + lay.hall - 0.5, lay.wc / 4 + lay.D / 4, f + 1),
                        at(lay.L + 0.3, 0.0, f + 1)])

    total = 0.0
    k = 0
    pts.append(at(lay.door_x(mine[0][2]) + rng.uniform(-1, 1), 0.0, cur_floor))
    while total < length_m or k < len(mine):
        f, side, i = mine[k % len(mine)]
        if f != cur_floor:
            if f > cur_floor:
                climb(cur_floor, f)
            else:
                # Going down: reverse of a climb.
                seg_start = len(pts)
                climb(f, cur_floor)
                pts[seg_start:] = pts[seg_start:][::-1]
            cur_floor = f
        xd = lay.door_x(i)
        c = lay.room_center(side, i, f)
        rw = lay.L / lay.n
        pts.append(at(xd, 0.0, f))
        pts.append(at(xd, side * (lay.wc / 2 + 0.6), f))
        # A loop inside the room.
        for ang in np.linspace(0, 2 * np.pi, 5)[:-1] + rng.uniform(0, np.pi):
            pts.append(at(c[0] + 0.3 * rw * np.cos(ang), c[1] + 0.3 * lay.D * np.sin(ang), f))
        pts.append(at(xd, side * (lay.wc / 2 + 0.6), f))
        pts.append(at(xd, 0.0, f))
        k += 1
        total = float(np.sum(np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1)))
        if k > 10 * len(mine) + 50:
            break
    return np.array(pts)
