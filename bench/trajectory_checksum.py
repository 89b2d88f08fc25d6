"""SHA-256 of every estimator variant's trajectories on fixed seeded scenarios.

A refactoring that claims "moves, not new behaviour" must leave these unchanged: run it
before and after and compare (bench/results/trajectory_checksums.md). Covers every
variant in one world frame, the cooperative variants in own frames, and the merge batch
job's solve figures; each hash is over the estimates' times, quaternions, positions and
covariances as float64 bytes.

    python -m bench.trajectory_checksum [--duration S]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from zenvio.cli.run import simulated_seed_runs
from zenvio.sim.scenario import load_scenario

VARIANTS = ("imu-only", "indp", "indp-slam", "dc-cmsckf", "dc-cmsckf-cslam", "dc-full-window",
            "dc-full-history", "ce-cmsckf", "ce-cmsckf-cslam")
OWN_VARIANTS = ("dc-full-window", "dc-full-history")


def digest(runs) -> str:
    h = hashlib.sha256()
    for run in runs:
        e = run.estimates
        for a in (e.t, e.q_ItoG, e.p_IinG, e.covariance):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _processes(tmp: Path, args) -> dict:
    """The fleet over Zenoh (indp-slam: each agent alone, so deterministic) and the merge
    batch job's solve figures, through the ``zenvio`` command."""
    zenvio = [str(Path(sys.executable).with_name("zenvio"))]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    rec = tmp / "own.mcap"
    subprocess.run([*zenvio, "sim", "--scenario", args.scenario, "--duration", str(args.duration), "--seed",
                    str(args.seed), "--frames", "own", "--out", str(rec)], check=True, env=env, capture_output=True)
    subprocess.run([*zenvio, "fleet", "--input", str(rec), "--variant", "indp-slam", "--fast", "-q", "--workdir",
                    str(tmp / "fleet"), "--report", str(tmp / "fleet.json")], check=True, env=env, capture_output=True)
    h = hashlib.sha256()
    for npz in sorted((tmp / "fleet").glob("agent_*.npz")):
        with np.load(npz) as z:
            for k in ("t", "q_ItoG", "p_IinG", "covariance"):
                h.update(np.ascontiguousarray(z[k], dtype=np.float64).tobytes())
    rows = {f"{args.scenario}/own/fleet-over-zenoh/indp-slam": h.hexdigest()[:16]}
    subprocess.run([*zenvio, "merge", str(rec), "--grid", "exact", "--bls", "--in-process", "--report", str(tmp / "merge.json")],
                   check=True, env=env, capture_output=True)
    solves = json.loads((tmp / "merge.json").read_text())["solves"]
    keep = ("method", "grid", "constraint_dim", "common_features", "iterations", "rmsd_vs_exact_m")
    figures = [{k: s.get(k) for k in keep} for s in solves]
    rows[f"{args.scenario}/own/merge-exact"] = hashlib.sha256(json.dumps(figures).encode()).hexdigest()[:16]
    for key, value in rows.items():
        print(f"{key:36s} {value}", file=sys.stderr, flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scenario", default="ar_session")
    args = ap.parse_args(argv)
    rows = {}
    for frames, variants in (("shared", VARIANTS), ("own", OWN_VARIANTS)):
        config = load_scenario(args.scenario, duration_s=args.duration, frames=frames)
        for v in variants:
            (sr,) = simulated_seed_runs(v, config, [args.seed], quiet=True)
            key = f"{args.scenario}/{frames}/{v}"
            rows[key] = digest(sr.runs)
            print(f"{key:36s} {rows[key]}", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory(prefix="zenvio-checksum-") as tmp:
        rows.update(_processes(Path(tmp), args))
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
