"""CM against BLS on one grid, solves interleaved and repeated (a noisy shared machine).

Loads a problem cached by bench.merge_building (--cache DIR), prepares it once (single
maps, 4-dof initialization), then runs CM, BLS, CM, BLS, ... each in a fresh process
exactly as bench.merge_building does (zenvio.hub.batch.merge.run_solves: CM's first iteration on the
single-map factors, one G_j alive) and prints every solve's CPU seconds per iteration,
each adjacent CM/BLS pair's ratio and the ratio of the medians. --bls-ordering also adds
a stock-CHOLMOD BLS ("default": CHOLMOD's own ordering rule) to each round.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.merge_pair --cache /tmp/s4/cache_synth900_low \
        --grid exact --rounds 3 --bls-ordering default --out bench/results/merge_pair_synth900_low.md
"""
from __future__ import annotations

import argparse
import os
import pickle
import statistics
import sys
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

from zenvio.hub.batch.merge import MergeOptions, parse_grid, prepare, run_solves
from zenvio.hub.solver.bls import GaussNewtonOptions
from zenvio.hub.solver.sparse_chol import ORDERINGS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", required=True, help="bench.merge_building --cache DIR (problem_synth.pkl)")
    p.add_argument("--source", default="synth")
    p.add_argument("--grid", default="exact", help="exact | metres")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--factor", choices=["auto", "schur", "sparse"], default="auto")
    p.add_argument("--bls-ordering", default=None, choices=list(ORDERINGS),
                   help="also a BLS with this CHOLMOD ordering in every round")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error("--rounds: expected >= 1")
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    with open(Path(args.cache) / f"problem_{args.source}.pkl", "rb") as fh:
        maps, common = pickle.load(fh)[:2]
    grid = parse_grid(args.grid)
    base = MergeOptions(gn=GaussNewtonOptions(factor=args.factor), cm_keep_factors=False)
    t0 = time.perf_counter()
    with threadpool_limits(1):
        prep = prepare(maps, common, base, progress=log)
        log(f"prepared in {time.perf_counter() - t0:.0f} s")
        variants = [("CM", base, "cm"), ("BLS (METIS)", base, "bls")]
        if args.bls_ordering:
            stock = MergeOptions(gn=GaussNewtonOptions(factor=args.factor, bls_ordering=args.bls_ordering),
                                 cm_keep_factors=False)
            variants.append((f"BLS ({args.bls_ordering})", stock, "bls"))
        runs = {name: [] for name, _, _ in variants}
        info = {}
        for r in range(args.rounds):
            for name, opts, method in variants:
                row = next(x for x in run_solves(prep, [grid], (method,), opts, fresh_process=True)
                           if x["method"] == method)
                runs[name].append(row["cpu_per_iter_s"])
                info[name] = row
                log(f"round {r + 1}: {name} {row['cpu_per_iter_s']:.2f} CPU s/iter, "
                    f"{row['peak_rss_bytes'] / 1e6:.0f} MB, {row['iterations']} it")
    cm = runs["CM"]
    lines = ["| round | " + " | ".join(f"{n} (CPU s/iter)" for n, _, _ in variants)
             + " | CM / BLS (METIS) |" + (f" CM / BLS ({args.bls_ordering}) |" if args.bls_ordering else ""),
             "|---" * (len(variants) + 2 + bool(args.bls_ordering)) + "|"]
    names = [n for n, _, _ in variants]
    for r in range(args.rounds):
        cells = [f"{runs[n][r]:.2f}" for n in names]
        ratios = [f"{cm[r] / runs[n][r]:.2f}" for n in names[1:]]
        lines.append(f"| {r + 1} | " + " | ".join(cells + ratios) + " |")
    med = {n: statistics.median(runs[n]) for n in names}
    lines.append("| median | " + " | ".join([f"{med[n]:.2f}" for n in names]
                                            + [f"{med['CM'] / med[n]:.2f}" for n in names[1:]]) + " |")
    mem = ", ".join(f"{n} {info[n]['peak_rss_bytes'] / 1e6:.0f} MB" for n in names)
    md = "\n".join(lines) + f"\n\nPeak memory (last round): {mem}; constraint dimension {info['CM']['constraint_dim']}.\n"
    print(md)
    if args.out:
        cmd = ".venv/bin/python -m bench.merge_pair " + " ".join(argv if argv is not None else sys.argv[1:])
        head = (f"# CM against BLS, interleaved ({len(maps)} agents, keyframes {[m.n_kf for m in maps]}, "
                f"grid {args.grid})\n\nCommand: `OMP_NUM_THREADS=1 {cmd}`\n\nEach solve in a fresh process "
                "(zenvio.hub.batch.merge.run_solves, as bench.merge_building); CPU seconds per Gauss-Newton iteration of "
                f"the solving process. Load average at the end: {os.getloadavg()[0]:.1f} on 2 cores.\n\n")
        Path(args.out).write_text(head + md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
