"""Keyframe-database false-accept rate and recall: essential vs fundamental matrix, by gate.

    .venv/bin/python -m bench.places_accuracy [--trials 400]

Runs bench.places_scene.rejection_trials (look-alike landmarks, injected keyframes with
shuffled keypoints, look-alike places; the true keyframe absent in half of the trials)
for each verification model and acceptance gate, on the same seeds, side by side.
Writes bench/results/places_accuracy.md.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import faiss
from threadpoolctl import threadpool_limits

from bench.places_scene import rejection_trials
from zenvio.places import PlacesOptions

RESULTS = Path(__file__).resolve().parent / "results" / "places_accuracy.md"
GATES = [(15, 0.5), (10, 0.3), (8, 0.2)]  # (min_inliers, min_inlier_ratio); first = default


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    faiss.omp_set_num_threads(1)
    header = ("| verify | min_inliers | min_inlier_ratio | accepted | false accepts | "
              "false-accept rate | accepts with true keyframe absent | recall | "
              "wrong pairs in true matches | ms per trial |")
    print(header, flush=True)
    lines = []
    with threadpool_limits(1):
        for model in ("essential", "fundamental"):
            for min_inliers, ratio in GATES:
                opts = PlacesOptions(verify=model, min_inliers=min_inliers, min_inlier_ratio=ratio)
                t0 = time.perf_counter()
                c = rejection_trials(args.trials, opts)
                ms = 1e3 * (time.perf_counter() - t0) / args.trials
                line = (
                    f"| {model} | {min_inliers} | {ratio} | {c['accepted']} | {c['wrong']} | "
                    f"{100 * c['wrong'] / max(c['accepted'], 1):.2f} % | "
                    f"{c['absent_accepts']}/{c['absent_trials']} | {c['hits']}/{c['present']} | "
                    f"{c['wrong_pairs']}/{c['pairs']} ({100 * c['wrong_pairs'] / max(c['pairs'], 1):.2f} %) | "
                    f"{ms:.1f} |"
                )
                print(line, flush=True)
                lines.append(line)
    cmd = "python -m bench.places_accuracy " + " ".join(argv if argv is not None else sys.argv[1:])
    o = PlacesOptions()
    text = [
        "# Keyframe database: false accepts vs verification model and gates",
        "",
        f"Command: `{cmd.strip()}` (same seeded trials for every row, single-threaded).",
        "Trials: bench.places_scene.rejection_trials - 8 places, 50 % of points in look-alike",
        "groups, an injected keyframe (right descriptors, shuffled keypoints) and a look-alike",
        "place (right descriptors, another place's keypoints) in every database; the true",
        "keyframe is absent in half the trials. False accept = any accepted match other than",
        f"the true keyframe. Other options at defaults (ransac_threshold={o.ransac_threshold}, "
        f"max_hamming={o.max_hamming}, ratio={o.ratio}).",
        "",
        header,
        "|---|---|---|---|---|---|---|---|---|---|",
        *lines,
        "",
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(text))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
