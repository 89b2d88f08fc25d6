"""Camera synthesis: projection, visibility, tracks, descriptors, noise and outliers."""
from __future__ import annotations

import numpy as np

from zenvio.geometry.camera import distort, undistort_coarse
from zenvio.sensors import CameraModel
from zenvio.sim.scenario import CameraConfig, DescriptorConfig
from zenvio.sim.world import World


def camera_model(c: CameraConfig) -> CameraModel:
    return CameraModel(c.width, c.height, c.fx, c.fy, c.cx, c.cy, tuple(float(x) for x in c.distortion))


def max_valid_r2(cam: CameraModel) -> float:
    """Largest normalized radius^2 that maps into the image without distortion fold-over.

    Undistorts the image border (coarsely) to get the field of view, then clips where the
    radial map r (1 + k1 r^2 + k2 r^4) stops increasing.
    """

    w, h = cam.width, cam.height
    border = np.concatenate([
        np.column_stack([np.linspace(0, w, 50), np.zeros(50)]),
        np.column_stack([np.linspace(0, w, 50), np.full(50, h)]),
        np.column_stack([np.zeros(50), np.linspace(0, h, 50)]),
        np.column_stack([np.full(50, w), np.linspace(0, h, 50)]),
    ])
    und = undistort_coarse(cam, border)
    r2_fov = float(np.max(np.sum(und**2, axis=1))) * 1.1
    k1, k2 = cam.distortion[0], cam.distortion[1]
    r2 = np.linspace(0, r2_fov, 2000)
    slope = 1 + 3 * k1 * r2 + 5 * k2 * r2**2
    bad = np.flatnonzero(slope <= 0.05)
    return float(r2[bad[0]]) if len(bad) else r2_fov


class CameraSim:
    """Per-frame visibility over all landmarks of a world (vectorized)."""

    def __init__(self, cfg: CameraConfig, world: World):
        self.cfg = cfg
        self.cam = camera_model(cfg)
        self.world = world
        self.r2_max = max_valid_r2(self.cam)

    def unblocked(self, p_CinG: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """(M,) bool: landmarks idx are not hidden behind an occluder from p_CinG."""
        occ = self.world.occluders
        if occ is None or len(idx) == 0:
            return np.ones(len(idx), dtype=bool)
        return ~occ.blocked(p_CinG, self.world.p_FinW[idx])

    def visible(self, R_CtoG: np.ndarray, p_CinG: np.ndarray, occlusion: bool = True):
        """Indices (M,) sorted, clean pixels (M, 2) and camera-frame points (M, 3) of the
        landmarks visible from this pose: in front (min_depth), in range, inside the
        image (border_px), front-facing surfaces, and (if occlusion) not behind an
        occluder. occlusion=False leaves that test to the caller (``unblocked``)."""
        c = self.cfg
        # Potentially visible set (building storeys): exact, only skips hidden landmarks.
        subset = self.world.potentially_visible(p_CinG)
        wp = self.world.p_FinW if subset is None else self.world.p_FinW[subset]
        d_G = wp - p_CinG
        p_C = d_G @ R_CtoG  # (R_CtoG^T d)^T
        z = p_C[:, 2]
        dist2 = np.einsum("ij,ij->i", d_G, d_G)
        ok = (z > c.min_depth_m) & (dist2 < c.max_range_m**2)
        sub_idx = np.flatnonzero(ok)
        idx = sub_idx if subset is None else subset[sub_idx]
        if len(idx) == 0:
            return idx, np.zeros((0, 2)), np.zeros((0, 3))
        pc = p_C[sub_idx]
        xy = pc[:, :2] / pc[:, 2:3]
        ok = np.sum(xy * xy, axis=1) < self.r2_max
        # Back-face culling of surface landmarks (viewing angle < ~84 deg).
        surf = self.world.surface[idx]
        facing = -np.einsum("ij,ij->i", d_G[sub_idx], self.world.ref_dir[idx])
        ok &= ~surf | (facing > 0.1 * np.sqrt(dist2[sub_idx]))
        idx, pc, xy = idx[ok], pc[ok], xy[ok]
        uv = distort(self.cam, xy)
        b = c.border_px
        ok = (uv[:, 0] >= b) & (uv[:, 0] <= c.width - 1 - b) & (uv[:, 1] >= b) & (uv[:, 1] <= c.height - 1 - b)
        idx, pc, uv = idx[ok], pc[ok], uv[ok]
        if occlusion and self.world.occluders is not None and len(idx):
            ok = self.unblocked(p_CinG, idx)
            idx, pc, uv = idx[ok], pc[ok], uv[ok]
        return idx, uv, pc

    def visible_batch(self, R_CtoG: np.ndarray, p_CinG: np.ndarray, chunk: int = 32):
        """``visible(..., occlusion=False)`` for many poses (F, 3, 3), (F, 3) at once
        (vectorized over frames x landmarks); returns a list of (idx, uv) per frame."""
        c = self.cfg
        wp = self.world.p_FinW
        out = []
        for a in range(0, len(p_CinG), chunk):
            R, p = R_CtoG[a:a + chunk], p_CinG[a:a + chunk]
            F = len(p)
            # One GEMM for all frames: p_C = R^T (w - p) = w R - p R, (F, L, 3).
            wR = (wp @ np.concatenate(list(R), axis=1)).reshape(len(wp), F, 3).transpose(1, 0, 2)
            p_C = wR - np.einsum("fj,fjk->fk", p, R)[:, None, :]
            z = p_C[..., 2]
            ok = z > c.min_depth_m
            fi, li = np.nonzero(ok)
            d = wp[li] - p[fi]
            dist2 = np.einsum("ij,ij->i", d, d)
            pc = p_C[fi, li]
            xy = pc[:, :2] / pc[:, 2:3]
            keep = (dist2 < c.max_range_m**2) & (np.sum(xy * xy, axis=1) < self.r2_max)
            surf = self.world.surface[li]
            facing = -np.einsum("ij,ij->i", d, self.world.ref_dir[li])
            keep &= ~surf | (facing > 0.1 * np.sqrt(dist2))
            fi, li, xy = fi[keep], li[keep], xy[keep]
            uv = distort(self.cam, xy)
            b = c.border_px
            keep = ((uv[:, 0] >= b) & (uv[:, 0] <= c.width - 1 - b) & (uv[:, 1] >= b)
                    & (uv[:, 1] <= c.height - 1 - b))
            fi, li, uv = fi[keep], li[keep], uv[keep]
            bounds = np.searchsorted(fi, np.arange(len(p) + 1))  # fi is sorted (row-major)
            out += [(li[bounds[f]:bounds[f + 1]], uv[bounds[f]:bounds[f + 1]]) for f in range(len(p))]
        return out


class TrackModel:
    """Local track ids with geometric lifetimes and a per-frame cap.

    A landmark visible in consecutive frames keeps its track id; each track dies with
    probability 1 / (track_life_s * fps) per frame; a re-detection gets a new id. The
    cap keeps existing tracks first (oldest first), then adds new detections, preferring
    salient landmarks (World.saliency, plus per-frame noise).
    """

    def __init__(self, cfg: CameraConfig, rng: np.random.Generator, world: World):
        self.world = world  # read each step: OpenVINS mode grows the world
        self.cap = cfg.max_features
        self.p_die = min(1.0, 1.0 / (cfg.track_life_s * cfg.fps))
        self.rng = rng
        self.lm = np.zeros(0, dtype=np.int64)  # landmark index per active track
        self.tid = np.zeros(0, dtype=np.int64)
        self.next_id = 0

    def step(self, visible: np.ndarray, unblocked=None) -> tuple[np.ndarray, np.ndarray]:
        """visible landmark indices -> (landmark indices, track ids) observed this frame.

        unblocked: optional callable idx -> bool mask applying the (expensive) occlusion
        test lazily, only to the landmarks that would be observed.
        """
        still = np.isin(self.lm, visible)
        died = self.rng.random(len(self.lm)) < self.p_die
        keep = still & ~died
        lm, tid = self.lm[keep], self.tid[keep]
        cand = visible[~np.isin(visible, self.lm)]  # not tracked, not just died
        if len(cand) > 1:
            # Like a corner detector: the most salient landmarks win (saliency is a
            # fixed world property, so agents pick the same ones), with per-frame noise.
            score = self.world.saliency[cand] + self.rng.normal(0.0, 0.15, len(cand))
            cand = cand[np.argsort(-score)]
        if unblocked is not None:
            # One occlusion call for the kept tracks and the best candidates, then
            # best-first chunks (growing fast: many may be behind walls) until full.
            first = cand[: 2 * self.cap]
            ok = unblocked(np.concatenate([lm, first]))
            lm, tid = lm[ok[: len(lm)]], tid[ok[: len(lm)]]
            n_kept_before = len(ok) - len(first)
            chosen = [first[ok[n_kept_before:]]]
            got, start, size = len(chosen[0]), len(first), 8 * self.cap
            room = self.cap - min(len(lm), self.cap)
            while start < len(cand) and got < room:
                chunk = cand[start:start + size]
                okc = chunk[unblocked(chunk)]
                chosen.append(okc)
                got += len(okc)
                start += len(chunk)
                size *= 4
            cand = np.concatenate(chosen)
        if len(lm) > self.cap:
            order = np.argsort(tid)[: self.cap]
            lm, tid = lm[order], tid[order]
        room = self.cap - len(lm)
        if room > 0:
            cand = cand[:room]
            new_tid = self.next_id + np.arange(len(cand), dtype=np.int64)
            self.next_id += len(cand)
            lm = np.concatenate([lm, cand.astype(np.int64)])
            tid = np.concatenate([tid, new_tid])
        self.lm, self.tid = lm, tid
        return lm, tid


def observe_descriptors(rng: np.random.Generator, world: World, lm: np.ndarray,
                        p_CinG: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    """(M, 32) uint8: base descriptors with bits flipped with probability growing with
    the viewing-angle change and the log distance ratio (ORB-like)."""
    if len(lm) == 0:
        return np.zeros((0, 32), dtype=np.uint8)
    to_cam = p_CinG - world.p_FinW[lm]
    dist = np.linalg.norm(to_cam, axis=1)
    cosang = np.einsum("ij,ij->i", to_cam, world.ref_dir[lm]) / np.maximum(dist, 1e-9)
    angle = np.arccos(np.clip(cosang, -1.0, 1.0))
    p = cfg.flip_base + cfg.flip_per_rad * angle + cfg.flip_per_log_scale * np.abs(
        np.log(dist / world.ref_dist[lm]))
    p = np.minimum(p, cfg.flip_max)
    flips = rng.random((len(lm), 256)) < p[:, None]
    return world.descriptors[lm] ^ np.packbits(flips, axis=1)
