"""Linear triangulation, once: the point nearest (in squared distance) to a set of rays.

A ray is a camera centre c and a unit direction d; for a group of rays the point x solves
sum(I - d dᵀ) x = sum(I - d dᵀ) c (the midpoint method, exact for noise-free rays). The
hub's consolidation (tracks in stored windows) and its batch merge (tracks in a recording)
triangulate with it before their own gates (depth, reprojection).
"""
from __future__ import annotations

import numpy as np


def intersect_rays(d: np.ndarray, c: np.ndarray, starts: np.ndarray, min_det: float = 1e-9):
    """Least-squares intersection of each group of rays.

    d (n, 3) unit directions and c (n, 3) centres, sorted by group; starts (G,) the first
    ray of each group. Returns x (G, 3) (zeros where unsolved), solved (G,) bool (the
    normal matrix's determinant above ``min_det``), and min_cos (G,): the cosine of the
    widest angle between each group's first ray and its others (the parallax gate's input).
    """
    counts = np.diff(np.r_[starts, len(d)])
    group = np.repeat(np.arange(len(starts)), counts)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.add.reduceat(P, starts, axis=0)
    b = np.add.reduceat(np.einsum("nij,nj->ni", P, c), starts, axis=0)
    min_cos = np.minimum.reduceat(np.einsum("ni,ni->n", d, d[starts][group]), starts)
    solved = np.linalg.det(A) > min_det
    x = np.zeros((len(starts), 3))
    if solved.any():
        x[solved] = np.linalg.solve(A[solved], b[solved][:, :, None])[:, :, 0]
    return x, solved, min_cos


def rays_in_G(R_CtoG: np.ndarray, p_CinG: np.ndarray, xy_n: np.ndarray):
    """Unit directions (n, 3) in G and centres (n, 3) of normalized observations xy_n (n, 2)
    seen by cameras (R_CtoG (n, 3, 3), p_CinG (n, 3))."""
    d = np.einsum("nij,nj->ni", R_CtoG, np.column_stack([xy_n, np.ones(len(xy_n))]))
    return d / np.linalg.norm(d, axis=1, keepdims=True), p_CinG
