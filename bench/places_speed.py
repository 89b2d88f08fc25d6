"""Keyframe-database query time against the number of stored keyframes: flat vs hashed.

    .venv/bin/python -m bench.places_speed [--sizes 100,1000,4000,16000] [--queries 20]
        [--flips 0.08,0.2]

Per database size, the same stored keyframes (synthetic places, bench.places_scene, ~120
descriptors each) go into a database per index kind (faiss IndexBinaryFlat,
IndexBinaryHash, IndexBinaryMultiHash), and the same query views (second views of
stored places, once per query bit-flip probability: 0.08 ~ a small viewpoint change,
0.2 ~ a large one) run against each, side by side, single-threaded. Printed per kind:
median query time (voting search + matching + verification), the voting-search share,
recall (the right keyframe ranked first), and the time ratio flat / kind. Writes
bench/results/places_speed.md.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import faiss
import numpy as np
from threadpoolctl import threadpool_limits

from bench.places_scene import make_view, make_world
from zenvio.places import KeyframeDatabase, PlaceKeyframe, PlacesOptions

KINDS = ("flat", "hash", "multihash")
RESULTS = Path(__file__).resolve().parent / "results" / "places_speed.md"


def _run(sizes: list[int], n_queries: int, flips: list[float], seed: int) -> list[dict]:
    rows = []
    for size in sizes:
        rng = np.random.default_rng(seed + size)
        world = make_world(rng, n_places=size, lookalike_fraction=0.1)
        stored = [make_view(rng, world, p) for p in range(size)]
        places = rng.choice(size, min(n_queries, size), replace=False)
        dbs = {}
        for kind in KINDS:
            db = KeyframeDatabase(PlacesOptions(index=kind, max_keyframes=0))
            t0 = time.perf_counter()
            for p, v in enumerate(stored):
                db.add(PlaceKeyframe(1, p, float(p), v.xy_n, v.descriptors, v.track_ids))
            dbs[kind] = (db, time.perf_counter() - t0)
        for flip in flips:
            queries = [(int(p), make_view(rng, world, int(p), flip_prob=flip)) for p in places]
            row = {"size": size, "flip": flip, "descriptors": sum(len(v.track_ids) for v in stored)}
            times = {k: [] for k in KINDS}
            search_times = {k: [] for k in KINDS}
            hits = dict.fromkeys(KINDS, 0)
            for p, q in queries:  # kinds interleaved per query: same machine load for all
                for kind in KINDS:
                    db, _ = dbs[kind]
                    index = db._index[1]  # the voting search alone, on the same query
                    t0 = time.perf_counter()
                    index.search(q.descriptors, db.options.vote_k)
                    search_times[kind].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    matches = db.query(q.xy_n, q.descriptors, q.track_ids)
                    times[kind].append(time.perf_counter() - t0)
                    hits[kind] += bool(matches) and matches[0].frame_id == p
            for kind in KINDS:
                row[kind] = {
                    "query_ms": 1e3 * float(np.median(times[kind])),
                    "search_ms": 1e3 * float(np.median(search_times[kind])),
                    "add_ms_per_kf": 1e3 * dbs[kind][1] / size,
                    "recall": hits[kind] / len(queries),
                }
            rows.append(row)
            _print_row(row)
    return rows


def _header() -> str:
    cols = " | ".join(f"{k} query ms | {k} search ms | {k} recall" for k in KINDS)
    ratios = " | ".join(f"flat/{k}" for k in KINDS[1:])
    return f"| keyframes | descriptors | query flip p | {cols} | {ratios} |"


def _line(row: dict) -> str:
    cells = " | ".join(
        f"{row[k]['query_ms']:.2f} | {row[k]['search_ms']:.2f} | {row[k]['recall']:.2f}" for k in KINDS
    )
    ratios = " | ".join(f"{row['flat']['query_ms'] / row[k]['query_ms']:.2f}" for k in KINDS[1:])
    return f"| {row['size']} | {row['descriptors']} | {row['flip']:.2f} | {cells} | {ratios} |"


def _print_row(row: dict) -> None:
    print(_line(row), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,1000,4000,16000")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--flips", default="0.08,0.2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    faiss.omp_set_num_threads(1)
    print(_header())
    with threadpool_limits(1):
        rows = _run(sizes, args.queries, [float(f) for f in args.flips.split(",")], args.seed)
    o = PlacesOptions()
    cmd = "python -m bench.places_speed " + " ".join(argv if argv is not None else sys.argv[1:])
    text = [
        "# Keyframe database: query time vs stored keyframes (flat vs hashed faiss indexes)",
        "",
        f"Command: `{cmd.strip()}` (single-threaded faiss and BLAS, same keyframes and",
        "queries for every index kind, medians over the queries).",
        f"Index settings: hash: {o.hash_bits} bits, probing {o.hash_flips} flips; multihash: "
        f"{o.hash_tables} x {o.hash_bits} bits, {o.multihash_flips} flips; vote_k={o.vote_k}, "
        f"candidates={o.candidates}.",
        "Query = voting search + one-to-one matching + essential-matrix USAC of the candidates;",
        "search = the voting k-NN search alone. Recall = right keyframe ranked first.",
        f"max_hamming={o.max_hamming}, min_votes={o.min_votes}. The index kinds run interleaved",
        "per query; the machine was shared with other jobs, so compare within a row.",
        "",
        _header(),
        "|" + "---|" * (3 + 3 * len(KINDS) + len(KINDS) - 1),
        *(_line(r) for r in rows),
        "",
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(text))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
