"""Where one agent's G_j time goes: factorization kinds x CHOLMOD modes x orderings.

Loads a problem cached by bench.merge_building (--cache DIR), builds agent j's Hessian
the way zenvio.hub.solver.cm.solve_cm does (hessian_single) and times, in CPU seconds with
single-threaded BLAS, for each candidate: the factorization (Schur: including the
point elimination and S = Hkk - Lkf Lkfᵀ), nnz of the factor, and the right-hand-side
work of K_jᵀK_j = A H⁻¹ Aᵀ (inv_quadratic_cols on R synthetic constraint rows, each on
one feature's 3 columns and its anchor keyframe's pose, as in zenvio.hub.solver.problem) by dense
solves over all of the factor (restricted=False: what the committed tables measured;
CM now solves on the constraints' reach instead, compared in bench.reach_solve).
--merged GRID: instead the merged BLS Hessian (zenvio.hub.solver.problem.hessian_merged; transforms
from the 4-dof RANSAC on the cached initial maps: the same sparsity as the benchmark's)
and one solve (the BLS uses one right-hand side per factorization).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.factor_profile --cache /tmp/cmmem/cache1500 \
        --out bench/results/factor_profile_synth1500.md
"""
from __future__ import annotations

import argparse
import gc
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from zenvio.hub.solver.bls import single_point_cols
from zenvio.hub.solver.problem import KF_DIM, hessian_merged, hessian_single
from zenvio.hub.solver.spanning_tree import component_problem, initialize_transforms
from zenvio.hub.solver.sparse_chol import SchurCholesky, SparseCholesky
from zenvio.hub.solver.sparsify import sparsify


def constraint_like_rows(m, n_rows: int, rng) -> sp.csr_matrix:
    """(n_rows, dim) random rows on a feature's 3 columns and its anchor's 6 pose columns."""
    f = rng.integers(0, m.n_feat, n_rows)
    k = m.feat_anchor[f]
    cols = np.concatenate([KF_DIM * m.n_kf + 3 * f[:, None] + np.arange(3),
                           KF_DIM * k[:, None] + np.arange(6)], axis=1)
    rows = np.repeat(np.arange(n_rows), cols.shape[1])
    return sp.csr_matrix((rng.normal(size=cols.size), (rows, cols.ravel())), shape=(n_rows, m.dim))


def _factors(H, pc, kinds, modes, orderings):
    """Yield (kind, mode, ordering, factor, CPU s of the factorization) for every choice."""
    for kind in kinds:
        for ordering in orderings:
            for mode in modes:
                gc.collect()
                t0 = time.process_time()
                f = (SchurCholesky(H, pc, mode=mode, ordering=ordering) if kind == "schur"
                     else SparseCholesky(H, mode=mode, ordering=ordering))
                yield kind, mode, ordering, f, time.process_time() - t0


def profile(m, kinds, modes, orderings, n_rows: int, log) -> list[dict]:
    H, _, _ = hessian_single(m)
    A = constraint_like_rows(m, n_rows, np.random.default_rng(0))
    out = []
    for kind, mode, ordering, f, factor_s in _factors(H, single_point_cols(m), kinds, modes, orderings):
        t1 = time.process_time()
        for _ in f.inv_quadratic_cols(A, restricted=False):
            pass
        row = {"kind": kind, "mode": mode, "ordering": ordering, "factor_s": factor_s,
               "rhs_ms": 1e3 * (time.process_time() - t1) / n_rows, "factor_nnz": f.factor_nnz()}
        log(f"{kind:6s} {mode:10s} {ordering:8s} factor {row['factor_s']:6.2f} s, "
            f"{row['rhs_ms']:5.1f} ms per right-hand side, nnz {row['factor_nnz']}")
        out.append(row)
        del f
    return out


def profile_merged(maps, common, grid, kinds, modes, orderings, log) -> list[dict]:
    init = initialize_transforms(maps, common, np.random.default_rng(0))
    cmaps, cc = component_problem(maps, init.common, init.components[0])
    kept, _ = sparsify(cmaps, cc, init.tau[0], None if grid == "exact" else float(grid), np.random.default_rng(0))
    H, g, _, lay = hessian_merged(cmaps, kept, init.tau[0])
    pc = np.concatenate([fc[fc >= 0] for fc in lay.feat_col])
    log(f"merged Hessian: n {H.shape[0]}, nnz {H.nnz}, constraint dimension {3 * len(kept)}")
    out = []
    for kind, mode, ordering, f, factor_s in _factors(H, pc, kinds, modes, orderings):
        t1 = time.process_time()
        f.solve(g)
        row = {"kind": kind, "mode": mode, "ordering": ordering, "factor_s": factor_s,
               "rhs_ms": 1e3 * (time.process_time() - t1), "factor_nnz": f.factor_nnz()}
        log(f"{kind:6s} {mode:10s} {ordering:8s} factor {row['factor_s']:6.2f} s, solve "
            f"{row['rhs_ms']:.0f} ms, nnz {row['factor_nnz']}")
        out.append(row)
        del f
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="bench.merge_building --cache DIR (problem_synth.pkl)")
    p.add_argument("--source", default="synth")
    p.add_argument("--agent", type=int, default=0)
    p.add_argument("--rows", type=int, default=256, help="right-hand sides (constraint rows)")
    p.add_argument("--kinds", nargs="*", default=["schur", "sparse"])
    p.add_argument("--modes", nargs="*", default=["simplicial", "supernodal", "auto"])
    p.add_argument("--orderings", nargs="*", default=["default", "metis"])
    p.add_argument("--merged", default=None, metavar="GRID", help="the merged BLS Hessian (exact | metres)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    with open(Path(args.cache) / f"problem_{args.source}.pkl", "rb") as fh:
        maps, common = pickle.load(fh)[:2]
    m = maps[args.agent]
    with threadpool_limits(1):
        if args.merged:
            rows = profile_merged(maps, common, args.merged, args.kinds, args.modes, args.orderings, log)
        else:
            rows = profile(m, args.kinds, args.modes, args.orderings, args.rows, log)
    rhs = "one solve (CPU ms)" if args.merged else "per right-hand side (CPU ms)"
    lines = [f"| {'BLS factor' if args.merged else 'G_j'} | CHOLMOD mode | ordering | factor (CPU s) | {rhs} "
             "| nnz(factor) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['kind']} | {r['mode']} | {r['ordering']} | {r['factor_s']:.2f} | {r['rhs_ms']:.1f} "
                     f"| {r['factor_nnz']} |")
    md = "\n".join(lines)
    print(md)
    if args.out:
        cmd = ".venv/bin/python -m bench.factor_profile " + " ".join(argv if argv is not None else sys.argv[1:])
        what = (f"the merged BLS Hessian ({len(maps)} agents, grid {args.merged})" if args.merged else
                f"agent {args.agent}: {m.n_kf} keyframes, {m.n_feat} features, {len(m.obs_feat)} observations")
        rhs_note = ("one solve: the BLS step" if args.merged else f"per right-hand side: inv_quadratic_cols on "
                    f"{args.rows} constraint-like rows (solves and products of K_jᵀK_j), CPU ms each")
        head = (f"# Factorization profile ({what})\n\nCommand: `OMP_NUM_THREADS=1 {cmd}`\n\n"
                "Factor: CPU s of one factorization (Schur: with the point elimination and the reduced "
                f"system); {rhs_note}. Same process, single-threaded BLAS; CHOLMOD \"default\" ordering = "
                "its own rule (AMD, METIS only when AMD's fill is extreme).\n\n")
        Path(args.out).write_text(head + md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
