"""One CM or BLS solve in a spawned process, measured: its peak RSS above that process's
baseline after loading the problem (the merge report's ``peak_rss_bytes``) and its times.
"""
from __future__ import annotations

import copy
import gc
import multiprocessing as mp
import os
import pickle
import resource
import tempfile
import time

import numpy as np
import psutil
import scipy.linalg as sla
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from zenvio.hub.solver.bls import GaussNewtonOptions, solve_merged_bls
from zenvio.hub.solver.cm import solve_cm
from zenvio.hub.solver.merged_map import merged_map
from zenvio.hub.solver.problem import positions_in_root
from zenvio.hub.solver.sparse_chol import SparseCholesky


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return _peak_rss() is not None
    except OSError:
        return False


def _peak_rss() -> int | None:
    """VmHWM of this process in bytes (Linux), else None."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _warm_up_libraries() -> None:
    """First calls into BLAS/LAPACK/CHOLMOD allocate their runtime buffers (OpenBLAS: tens
    of MB); make them before the baseline so that both methods' peaks count only what the
    solve holds (the same for CM and BLS)."""
    with threadpool_limits(1):
        a = np.random.default_rng(0).normal(size=(300, 300))
        spd = a @ a.T + 300 * np.eye(300)
        sla.cholesky(spd, lower=True)
        sla.solve_triangular(np.tril(spd), a, lower=True)
        SparseCholesky(sp.csc_matrix(spd)).solve(a)


def _child(path: str, method: str, gn: GaussNewtonOptions, keep: bool, conn) -> None:
    with open(path, "rb") as fh:
        maps, common, tau, G0 = pickle.load(fh)
    _warm_up_libraries()
    gc.collect()
    # Linux: writing 5 to clear_refs resets the peak RSS (VmHWM) to the current RSS, so
    # transient allocations while loading do not count; elsewhere fall back to ru_maxrss.
    hwm_reset = _reset_peak_rss()
    base = psutil.Process().memory_info().rss
    with threadpool_limits(1):
        t0 = time.perf_counter()
        resident_ktk = None
        if method == "cm":
            out_maps, out_tau, info, F = solve_cm(maps, common, tau, G0, gn, keep_factors=keep)
            k_bytes = info.K_bytes
            if info.rss_before_KtK:  # memory-lean: what is held while KᵀK is summed
                resident_ktk = int(max(0, info.rss_before_KtK - base))
            del F
        else:
            out_maps, out_tau, info, _, _ = solve_merged_bls(maps, common, tau, gn)
            k_bytes = 0
        total = time.perf_counter() - t0
    peak = _peak_rss() if hwm_reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    conn.send({
        "positions": positions_in_root(out_maps, out_tau), "iterations": info.iterations,
        "converged": info.converged, "time_per_iter_s": info.time_per_iter_s,
        "cpu_per_iter_s": info.cpu_per_iter_s,
        "blocks_s": {k: v / max(1, info.iterations) for k, v in info.blocks_s.items()},
        "peak_rss_bytes": int(max(0, peak - base)), "total_s": total, "K_bytes": k_bytes,
        "resident_before_KtK_bytes": resident_ktk, "factors_reused": info.factors_reused,
        "yaw": out_tau.yaw, "t": out_tau.t,
        # the solved maps placed in the root frame: what `zenvio merge --out` writes
        "merged": merged_map(out_maps, out_tau, common, info.tau_cov if method == "cm" else None, method),
    })
    conn.close()


def _spilled_copies(G0: list, directory: str) -> list:
    """Shallow copies of the single-map factors, each moved whole to a file in directory
    (the caller's factors stay in memory): what a solve process restores one at a time."""
    out = []
    for j, G in enumerate(G0):
        if G is None or not hasattr(G, "spill_inplace"):
            out.append(None)
            continue
        G = copy.copy(G)
        G.spill_inplace(os.path.join(directory, f"G0_{j}.npz"))
        out.append(G)
    return out


def solve_in_fresh_process(maps, common, tau, method: str, gn: GaussNewtonOptions,
                           keep_factors: bool = False, G0: list | None = None) -> dict:
    """Run one CM ("cm") or BLS ("bls") solve in a spawned process; returns its stats.

    G0: the single-map factors for CM's first iteration (§V-C4), handed over as files
    (written before the process starts, outside its timing; it reads each back when
    it reaches that agent, so they never share its memory)."""
    ctx = mp.get_context("spawn")
    fd, path = tempfile.mkstemp(suffix=".pkl", prefix="zv_merge_")
    g0_dir = tempfile.TemporaryDirectory(prefix="zv_G0_") if (G0 is not None and method == "cm") else None
    try:
        G0s = _spilled_copies(G0, g0_dir.name) if g0_dir is not None else None
        with os.fdopen(fd, "wb") as fh:
            pickle.dump((maps, common, tau, G0s), fh, protocol=pickle.HIGHEST_PROTOCOL)
        parent, child = ctx.Pipe(duplex=False)
        # the child inherits these at spawn: single-threaded BLAS, and a fixed glibc mmap
        # threshold so that large freed arrays go back to the OS (RSS then measures what
        # a solve holds, not allocator fragmentation; the same setting for CM and BLS)
        child_env = {"OMP_NUM_THREADS": "1", "MALLOC_MMAP_THRESHOLD_": "131072",
                     "MALLOC_TRIM_THRESHOLD_": "131072"}
        saved = {k: os.environ.get(k) for k in child_env}
        os.environ.update(child_env)
        try:
            p = ctx.Process(target=_child, args=(path, method, gn, keep_factors, child))
            p.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        out = parent.recv()
        p.join()
        if p.exitcode != 0:
            raise RuntimeError(f"merge solve process exited with {p.exitcode}")
        return out
    finally:
        os.unlink(path)
        if g0_dir is not None:
            g0_dir.cleanup()
