"""Resource model of the CM solve (CM paper §V-C4) and the memory/time budget choice.

Per Gauss-Newton iteration, with m the constraint dimension:
    time(m)  = t_fixed + a1 m + a2 m² + a3 m³   (G_j and linearization: constant; K_j:
               linear; KᵀK: quadratic; T11: cubic)
    peak(m)  = P_fixed + b1 m + kk m²           (all G_j kept: one agent's linearization and
               G_j: constant; column-block temporaries and A: linear; the dense KᵀK
               factored in place into T11: kk = 8)
    peak(m)  = max(P_fixed + b1 m, P_K + b1 m + kk m²)   (memory-lean CM: KᵀK, packed,
               kk = 4, is summed only after every G_j is spilled, so it never shares
               memory with a factorization; P_K = what the solve holds then, measured)
P_fixed, P_K, t_fixed, a1, a2, b1 come from two probe solves (coarse and mid grid) in
fresh processes; a3 from a dense Cholesky timed on this machine. With the default
factor="auto" (zenvio.hub.solver.bls.FactorChooser) an agent's G_j kind can change with m (Schur,
cheaper per constraint row, once the rows outweigh its dearer factorization), so the
G_j terms are piecewise: the probes calibrate the coarse grids' kind, and a switch at a
finer grid only happens where it is predicted cheaper (time), with the memory of that
kind's factor (bench/results/merge_budget.md shows the prediction errors). The chooser picks the finest
sparsification whose predicted peak (and time, if given) fits.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*([kmgt]?i?b?)?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9,
          "t": 1e12, "tb": 1e12, "ki": 2**10, "kib": 2**10, "mi": 2**20, "mib": 2**20,
          "gi": 2**30, "gib": 2**30, "ti": 2**40, "tib": 2**40}


def parse_size(text: str) -> int:
    """'512MB', '1.5GiB', '800M', '1000000' -> bytes. Raises ValueError naming the value."""
    mt = _SIZE.match(str(text))
    unit = (mt.group(2) or "").lower() if mt else None
    if not mt or unit not in _UNITS:
        raise ValueError(f"--memory-budget: expected a size like 512MB or 1.5GiB, got {text!r}")
    return int(float(mt.group(1)) * _UNITS[unit])


def dense_cholesky_coefficient(n: int = 800, repeats: int = 3) -> float:
    """Seconds per m³ of a dense Cholesky (T11) on this machine, single-threaded BLAS."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(n, n))
    A = X @ X.T + n * np.eye(n)
    best = np.inf
    for _ in range(repeats):
        B = np.asfortranarray(A)
        t0 = time.perf_counter()
        sla.cholesky(B, lower=True, overwrite_a=True, check_finite=False)
        best = min(best, time.perf_counter() - t0)
    return best / n**3


@dataclass
class CostModel:
    """Calibrated model; m = constraint dimension."""

    t_fixed: float
    a1: float
    a2: float
    a3: float
    P_fixed: float
    b1: float
    kk: float = 8.0  # bytes per m² of KᵀK: 8 dense, 4 in packed (RFP) form
    P_K: float | None = None  # memory-lean: bytes held while KᵀK is summed (None: overlap)

    @staticmethod
    def calibrate(probes: list[dict], a3: float, packed: bool = False) -> "CostModel":
        """From probe solves (fresh processes; dicts with "constraint_dim", "blocks_s"
        (CPU s), "cpu_per_iter_s" or "time_per_iter_s", "peak_rss_bytes").

        Time: the K block (K_j and KᵀK = A_j H_j⁻¹ A_jᵀ, accumulated together) is fitted
        as a1 m + a2 m² through the probes (one probe: all linear); t_fixed is the rest
        of the largest probe's iteration less T11. Memory: the dense KᵀK (8 m², factored
        in place into T11) is fixed by the algorithm; b1 (column-block temporaries and
        constraint Jacobians, >= 0) from the probes' peaks, P_fixed the largest residual
        over the probes (conservative). Memory-lean probes (packed, with
        "resident_before_KtK_bytes"): KᵀK is held apart from the factorizations, so the
        peaks fit P_fixed + b1 m directly and P_K is the largest resident figure.
        """
        big = max(probes, key=lambda p: p["constraint_dim"])
        b = big["blocks_s"]
        m0 = max(1, big["constraint_dim"])
        per_iter = big.get("cpu_per_iter_s") or big["time_per_iter_s"]
        t_fixed = per_iter - b.get("K", 0) - b.get("KtK", 0) - b.get("T11", 0)
        ms = np.array([max(1, p["constraint_dim"]) for p in probes], float)
        kt = np.array([p["blocks_s"].get("K", 0.0) + p["blocks_s"].get("KtK", 0.0) for p in probes])
        a1, a2 = float(kt.max() / ms.max()) if len(ms) else 0.0, 0.0
        if len(np.unique(ms)) >= 2:
            (f1, f2), *_ = np.linalg.lstsq(np.column_stack([ms, ms**2]), kt, rcond=None)
            if f1 >= 0 and f2 >= 0:
                a1, a2 = float(f1), float(f2)
        kk = 4.0 if packed else 8.0
        res = [p.get("resident_before_KtK_bytes") for p in probes]
        apart = packed and all(r is not None for r in res)
        P_K = float(max(res)) if apart else None
        pk = np.array([p["peak_rss_bytes"] - (0.0 if apart else kk * p["constraint_dim"] ** 2)
                       for p in probes], float)
        b1 = 0.0
        if len(np.unique(ms)) >= 2:
            b1 = max(0.0, float(np.polyfit(ms, pk, 1)[0]))
        P_fixed = float(max(pk - b1 * ms))
        del m0
        return CostModel(t_fixed, a1, a2, a3, P_fixed, b1, kk, P_K)

    def time_per_iter(self, m: int) -> float:
        return self.t_fixed + self.a1 * m + self.a2 * m**2 + self.a3 * m**3

    def peak_bytes(self, m: int) -> float:
        if self.P_K is None:  # KᵀK held together with a factorization
            return self.P_fixed + self.b1 * m + self.kk * m**2
        return max(self.P_fixed + self.b1 * m, self.P_K + self.b1 * m + self.kk * m**2)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def choose(candidates: list[dict], model: CostModel, memory_budget: float | None,
           time_budget: float | None = None, margin: float = 0.1) -> tuple[dict, list[dict]]:
    """candidates: [{"grid", "constraint_dim"}] finest first, ending with "init" (always
    fits: no solve). A candidate fits when predicted x (1 + margin) is within the budget.
    Returns (chosen, annotated candidates)."""
    out = []
    chosen = None
    for c in candidates:
        m = c["constraint_dim"]
        if c["grid"] == "init":
            pm, pt = 0.0, 0.0
        else:
            pm, pt = model.peak_bytes(m), model.time_per_iter(m)
        fits = ((memory_budget is None or pm * (1 + margin) <= memory_budget)
                and (time_budget is None or pt * (1 + margin) <= time_budget))
        row = dict(c, predicted_peak_bytes=float(pm), predicted_time_per_iter_s=float(pt), fits=bool(fits))
        out.append(row)
        if chosen is None and fits:
            chosen = row
    return chosen, out
