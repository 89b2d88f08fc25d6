"""K_jᵀK_j = A_j H_j⁻¹ A_jᵀ (CM eqs 39-40) by solves on the constraints' etree reach
(zenvio.hub.solver.reach_solve) against dense CHOLMOD solves over the whole factor, same run.

Loads a problem cached by bench.merge_building (--cache DIR), takes the real common-
feature constraints of the first component (4-dof RANSAC initialization on the cached
initial maps: the sparsity the merge sees), optionally sparsified on a grid, and for
each agent: factors H_j (whole-Hessian kind), then times both routes of K_jᵀK_j in CPU
seconds with single-threaded BLAS and checks they agree.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.reach_solve --cache /tmp/s4/cache_synth900_low \
        --grids exact --out bench/results/reach_solve.md
"""
from __future__ import annotations

import argparse
import gc
import pickle
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.hub.solver.cm import _constraint_rows
from zenvio.hub.solver.problem import hessian_single, linearize_constraints, tau_columns
from zenvio.hub.solver.spanning_tree import component_problem, initialize_transforms
from zenvio.hub.solver.sparse_chol import SparseCholesky
from zenvio.hub.solver.sparsify import sparsify


def _quadratic(f: SparseCholesky, A, restricted: bool) -> tuple[np.ndarray, float]:
    """(A H⁻¹ Aᵀ (m, m), CPU s) by f.inv_quadratic_cols, on the reach or over all of L."""
    m = A.shape[0]
    out = np.zeros((m, m))
    t0 = time.process_time()
    for sl, blk in f.inv_quadratic_cols(A, restricted=restricted):
        out[:, sl] = blk
    return out, time.process_time() - t0


def profile(maps, common, grid, log) -> list[dict]:
    init = initialize_transforms(maps, common, np.random.default_rng(0))
    comp = max(init.components, key=len)
    ci = init.components.index(comp)
    cmaps, cc = component_problem(maps, init.common, comp)
    kept, _ = sparsify(cmaps, cc, init.tau[ci], None if grid == "exact" else float(grid), np.random.default_rng(0))
    A, _, _ = linearize_constraints(cmaps, kept, init.tau[ci], tau_columns(init.tau[ci]))
    rows = []
    for j, m in enumerate(cmaps):
        _, Aj = _constraint_rows(A[j])
        if Aj.shape[0] == 0:
            continue
        H, _, _ = hessian_single(m)
        f = SparseCholesky(H)
        del H
        gc.collect()
        full, t_full = _quadratic(f, Aj, False)
        gc.collect()
        got, t_reach = _quadratic(f, Aj, True)
        L, _ = f._lower_factor()
        rs, _ = f.reach_solver(Aj)
        row = {"grid": grid, "agent": int(comp[j]), "n": int(L.shape[0]), "rows": int(Aj.shape[0]),
               "reach": len(rs.R), "nnz_L": int(L.nnz), "nnz_RR": rs.nnz,
               "factor_MB": 12 * L.nnz / 1e6, "blocks_MB": rs.nbytes() / 1e6,
               "full_s": t_full, "reach_s": t_reach,
               "rel_diff": float(np.abs(got - full).max() / np.abs(full).max())}
        log(f"grid {grid} agent {row['agent']}: {row['rows']} rows, reach {row['reach']}/{row['n']}, "
            f"full {t_full:.2f} s, reach {t_reach:.2f} s ({t_full / t_reach:.1f}x), diff {row['rel_diff']:.1e}")
        rows.append(row)
        del f, L, rs
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="bench.merge_building --cache DIR (problem_synth.pkl)")
    p.add_argument("--source", default="synth")
    p.add_argument("--grids", nargs="*", default=["exact"], help="exact and/or grid sizes in metres")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    with open(Path(args.cache) / f"problem_{args.source}.pkl", "rb") as fh:
        maps, common = pickle.load(fh)[:2]
    with threadpool_limits(1):
        rows = [r for g in args.grids for r in profile(maps, common, g, log)]
    lines = ["| grid | agent | constraint rows | reach / n | nnz(L_RR) / nnz(L) | factor MB | blocks MB "
             "| dense solves (CPU s) | reach solves (CPU s) | ratio | max rel. difference |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['grid']} | {r['agent']} | {r['rows']} | {r['reach']} / {r['n']} "
                     f"| {r['nnz_RR'] / r['nnz_L']:.2f} | {r['factor_MB']:.0f} | {r['blocks_MB']:.0f} "
                     f"| {r['full_s']:.2f} | {r['reach_s']:.2f} | {r['full_s'] / r['reach_s']:.1f} "
                     f"| {r['rel_diff']:.1e} |")
    md = "\n".join(lines)
    print(md)
    if args.out:
        cmd = ".venv/bin/python -m bench.reach_solve " + " ".join(argv if argv is not None else sys.argv[1:])
        head = (f"# K_jᵀK_j on the constraints' etree reach against dense solves\n\n"
                f"Command: `OMP_NUM_THREADS=1 {cmd}`\n\n"
                "Per agent of the largest component: CPU seconds of K_jᵀK_j = A_j H_j⁻¹ A_jᵀ by dense "
                "CHOLMOD solves over all of L (forward and back, 4 MB right-hand-side blocks) and by "
                "zenvio.hub.solver.reach_solve (both triangular solves on the reach R only, blocked), same factor "
                "(whole Hessian, METIS), same process. factor MB: 12 bytes per nonzero of L; blocks MB: "
                "what the reach solver holds while K_j is formed (zenvio.hub.solver.reach_solve.ReachSolver.nbytes).\n\n")
        Path(args.out).write_text(head + md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
