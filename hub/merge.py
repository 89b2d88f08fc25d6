"""The hub's batch merge: single-map BLS per agent, 4-dof initialization + MST, then CM
(exact or sparse) and optionally the BLS baseline, each solve measured in a fresh
process (peak RSS above that process's baseline after loading the problem).
"""
from __future__ import annotations

import copy
import multiprocessing as mp
import os
import pickle
import resource
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from geometry.align4dof import Align4DofOptions
from hub.bls import GaussNewtonOptions, solve_merged_bls, solve_single_map
from hub.cm import solve_cm
from hub.common import component_problem, initialize_transforms
from hub.problem import AgentMap, CommonFeatures, Transforms
from hub.sparsify import SparsifyOptions, sparsify


@dataclass(frozen=True)
class MergeOptions:
    """Typed merge configuration (composed: Gauss-Newton, 4-dof RANSAC, sparsification)."""

    gn: GaussNewtonOptions = field(default_factory=GaussNewtonOptions)
    align: Align4DofOptions = field(default_factory=Align4DofOptions)
    sparsify: SparsifyOptions = field(default_factory=SparsifyOptions)
    seed: int = 0
    # False: memory-lean (each G_j spilled to a file, KᵀK packed and summed from files
    # after the factorizations: hub.cm.solve_cm); True: every G_j kept, KᵀK dense (faster)
    cm_keep_factors: bool = False


def grid_label(grid) -> str | float:
    """Report label: "init" | "exact" | metres."""
    return grid if isinstance(grid, str) else float(grid)


def parse_grid(text: str):
    """--grid value: init | exact | auto | METRES (> 0)."""
    if text in ("init", "exact", "auto"):
        return text
    try:
        g = float(text)
    except ValueError:
        raise ValueError(f"--grid: expected init|exact|auto|METRES, got {text!r}") from None
    if not g > 0:
        raise ValueError(f"--grid: grid size must be > 0 m, got {text!r}")
    return g


def positions_in_root(maps: list[AgentMap], tau: Transforms) -> np.ndarray:
    """(sum K_j, 3) keyframe positions of the component, in the root's frame."""
    return np.concatenate([tau.to_root(j, m.p_IinG) for j, m in enumerate(maps)])


def rmsd(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


# ------------------------------------------------------------------ fresh-process solves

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
    import scipy.linalg as sla
    import scipy.sparse as sp
    from threadpoolctl import threadpool_limits

    from hub.sparse_chol import SparseCholesky

    with threadpool_limits(1):
        a = np.random.default_rng(0).normal(size=(300, 300))
        spd = a @ a.T + 300 * np.eye(300)
        sla.cholesky(spd, lower=True)
        sla.solve_triangular(np.tril(spd), a, lower=True)
        SparseCholesky(sp.csc_matrix(spd)).solve(a)


def _child(path: str, method: str, gn: GaussNewtonOptions, keep: bool, conn) -> None:
    import psutil
    from threadpoolctl import threadpool_limits

    with open(path, "rb") as fh:
        maps, common, tau, G0 = pickle.load(fh)
    import gc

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


# ------------------------------------------------------------------ the merge

@dataclass
class PreparedMerge:
    """Single maps, their factors, and the initialization (per component)."""

    single: list
    factors: list
    init: object
    single_info: list


def prepare(maps: list[AgentMap], common: CommonFeatures, options: MergeOptions, progress=None) -> PreparedMerge:
    """Single-map BLS per agent (one after another) and the 4-dof initialization + MST."""
    single, factors, infos = [], [], []
    for j, m in enumerate(maps):
        est, fac, info = solve_single_map(m, options.gn)
        single.append(est)
        factors.append(fac)
        infos.append(info)
        if progress:
            progress(f"single-map BLS agent {j}: {info.iterations} iterations")
    init = initialize_transforms(single, common, np.random.default_rng(options.seed), options.align)
    return PreparedMerge(single, factors, init, infos)


def component_constraints(prep: PreparedMerge, ci: int, grid, options: MergeOptions):
    """(maps, kept common, tau, sparsify info) of component ci for one grid choice."""
    comp = prep.init.components[ci]
    cmaps, ccommon = component_problem(prep.single, prep.init.common, comp)
    tau = prep.init.tau[ci]
    if grid == "init":
        return cmaps, CommonFeatures.empty(), tau, {"features": 0}
    g = None if grid == "exact" else float(grid)
    kept, info = sparsify(cmaps, ccommon, tau, g, np.random.default_rng(options.seed), options.sparsify)
    return cmaps, kept, tau, info


def run_solves(
    prep: PreparedMerge, grids: list, methods: tuple = ("cm",), options: MergeOptions | None = None,
    fresh_process: bool = True, truth_positions: list | None = None, progress=None,
) -> list[dict]:
    """Solve every component for each grid and method; report rows (DESIGN.md keys).

    truth_positions: optional per-component (sum K, 3) true keyframe positions in the
    root frame (bench/tests only) for rmsd_vs_truth_m.
    """
    opts = options or MergeOptions()
    rows = []
    for ci, comp in enumerate(prep.init.components):
        if len(comp) < 2:
            continue
        exact_pos = None
        ordered = sorted(grids, key=lambda g: 0 if g == "exact" else 1)
        for grid in ordered:
            cmaps, kept, tau, sinfo = component_constraints(prep, ci, grid, opts)
            for variant in methods:
                # "cm-keep": CM keeping every G_j (faster); "cm": as options.cm_keep_factors
                method = "cm" if variant.startswith("cm") else variant
                keep = True if variant == "cm-keep" else opts.cm_keep_factors
                if grid == "init":
                    if variant != "cm":
                        continue
                    pos = positions_in_root(cmaps, tau)
                    stats = {"iterations": 0, "time_per_iter_s": 0.0, "cpu_per_iter_s": 0.0, "blocks_s": {},
                             "peak_rss_bytes": 0, "positions": pos, "converged": True}
                elif fresh_process:
                    stats = solve_in_fresh_process(cmaps, kept, tau, method, opts.gn, keep,
                                                   G0=[prep.factors[a] for a in comp])
                else:
                    if method == "cm":
                        om, ot, info, _ = solve_cm(cmaps, kept, tau, [prep.factors[a] for a in comp], opts.gn,
                                                   keep_factors=keep)
                    else:
                        om, ot, info, _, _ = solve_merged_bls(cmaps, kept, tau, opts.gn)
                    stats = {"iterations": info.iterations, "time_per_iter_s": info.time_per_iter_s,
                             "cpu_per_iter_s": info.cpu_per_iter_s,
                             "blocks_s": {k: v / info.iterations for k, v in info.blocks_s.items()},
                             "peak_rss_bytes": None, "positions": positions_in_root(om, ot),
                             "converged": info.converged, "factors_reused": info.factors_reused}
                if grid == "exact" and method == "cm" and exact_pos is None:
                    exact_pos = stats["positions"]
                row = {
                    "component": ci, "agents": [int(a) for a in comp], "method": method,
                    "cm_keep_factors": bool(keep) if method == "cm" else None,
                    "grid": grid_label(grid), "constraint_dim": 3 * len(kept),
                    "common_features": int(sinfo.get("features", 0)),
                    "iterations": stats["iterations"], "converged": stats["converged"],
                    "time_per_iter_s": stats["time_per_iter_s"],
                    "cpu_per_iter_s": stats.get("cpu_per_iter_s"),
                    "blocks_s": {k: stats["blocks_s"].get(k, 0.0) for k in ("G", "K", "KtK", "T11")}
                    | {k: v for k, v in stats["blocks_s"].items() if k not in ("G", "K", "KtK", "T11")},
                    "peak_rss_bytes": stats["peak_rss_bytes"],
                    "K_bytes": stats.get("K_bytes", 0),
                    "factors_reused": stats.get("factors_reused", 0),
                    "rmsd_vs_exact_m": rmsd(stats["positions"], exact_pos) if exact_pos is not None else None,
                    "rmsd_vs_truth_m": (rmsd(stats["positions"], truth_positions[ci])
                                        if truth_positions is not None else None),
                }
                rows.append(row)
                if progress:
                    progress(f"{method} grid={row['grid']}: m={row['constraint_dim']}, "
                             f"{row['iterations']} it, {row['time_per_iter_s']:.3g} s/it")
    return rows


# ------------------------------------------------------------------ budget-aware choice

DEFAULT_CANDIDATES = ("exact", 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def choose_grid(
    prep: PreparedMerge, ci: int, memory_budget: float | None, time_budget: float | None = None,
    options: MergeOptions | None = None, candidates=DEFAULT_CANDIDATES, probe: list | None = None,
    progress=None, margin: float = 0.05,
) -> dict:
    """Pick the finest sparsification of component ci whose predicted peak memory (and
    time per iteration) fits (§V-C4 cost model, hub.budget).

    Two probe solves (the coarsest candidate and one near a quarter of the finest m), each
    in a fresh process, calibrate the model (pass ``probe``, a list, to reuse them). Returns the report's "budget" entry; "chosen" is a grid.
    """
    from hub.budget import CostModel, choose, dense_cholesky_coefficient

    opts = options or MergeOptions()
    cands = []
    seen = set()
    for g in candidates:
        _, kept, _, sinfo = component_constraints(prep, ci, g, opts)
        m = 3 * len(kept)
        if m in seen or m == 0:
            continue  # grids that keep the same constraints are the same solve
        seen.add(m)
        cands.append({"grid": grid_label(g), "constraint_dim": m, "common_features": sinfo["features"]})
    cands.append({"grid": "init", "constraint_dim": 0, "common_features": 0})
    if probe is None:
        # two probes: the coarsest candidate and one near a quarter of the finest m
        solvable = cands[:-1]
        if not solvable:
            return {"chosen": "init", "candidates": cands}
        picks = [solvable[-1]]
        target = solvable[0]["constraint_dim"] / 4
        mid = min(solvable[:-1], key=lambda c: abs(c["constraint_dim"] - target), default=None)
        if mid is not None:
            picks.append(mid)
        probe = []
        for c in picks:
            cmaps, kept, tau, _ = component_constraints(prep, ci, c["grid"], opts)
            if progress:
                progress(f"budget probe: grid {c['grid']}, m = {3 * len(kept)}")
            st = solve_in_fresh_process(cmaps, kept, tau, "cm", opts.gn, opts.cm_keep_factors)
            st["constraint_dim"] = 3 * len(kept)
            st["grid"] = c["grid"]
            probe.append(st)
    model = CostModel.calibrate(probe, dense_cholesky_coefficient(), packed=not opts.cm_keep_factors)
    chosen, rows = choose(cands, model, memory_budget, time_budget, margin)
    return {
        "memory_budget_bytes": memory_budget, "time_budget_s": time_budget, "margin": margin,
        "model": model.as_dict(),
        "probes": [{"grid": p["grid"], "constraint_dim": p["constraint_dim"], "peak_rss_bytes": p["peak_rss_bytes"],
                    "time_per_iter_s": p["time_per_iter_s"]} for p in probe],
        "candidates": rows, "chosen": chosen["grid"],
        "predicted_peak_bytes": chosen["predicted_peak_bytes"],
        "predicted_time_per_iter_s": chosen["predicted_time_per_iter_s"],
        "_probe_stats": probe,
    }


# ------------------------------------------------------------------ from a recording

DEFAULT_VARIANT = "indp-slam"


def keyframe_init_from_estimator(sensors, variant: str = DEFAULT_VARIANT, ingest=None,
                                 estimator_options=None, progress=None):
    """Run the agent's own estimator (agent.pipeline.AgentPipeline) over its stream and
    read its IMU state (R, p, v, bg, ba) after each keyframe's frame: the initial values
    of the single-map BLS (CM paper §V-A: each user's own estimate).

    Keyframes before the estimator is initialized (static start) are dropped: the
    returned sensors start at the first keyframe that has a state, and its prior
    covariance is the estimator's there. Returns (sensors, KeyframeInit, info).
    """
    from dataclasses import replace

    from agent.pipeline import AgentPipeline, imu_slices
    from hub.ingest import IngestOptions, KeyframeInit
    from protocol.sensors import ImuData, InitialState

    opts = ingest or IngestOptions()
    frames = sensors.frames
    if len(frames) < 2 * opts.keyframe_every:
        raise ValueError(f"agent {sensors.agent_id}: only {len(frames)} camera frames; too short to merge")
    pipe = AgentPipeline(variant, sensors.calibration, sensors.initial, estimator_options)
    times = np.array([f.t for f in frames])
    states = {}
    t0 = time.perf_counter()
    for k, (imu, frame) in enumerate(zip(imu_slices(sensors.imu, times), frames)):
        pipe.process_frame(imu, frame)
        if k % opts.keyframe_every == 0 and pipe.estimator.initialized:
            states[k] = pipe.estimator.imu_state()
        if progress and (k + 1) % 500 == 0:
            progress(f"agent {sensors.agent_id}: estimator at frame {k + 1}/{len(frames)}")
    est_s = time.perf_counter() - t0
    if len(states) < 3:
        raise ValueError(f"agent {sensors.agent_id}: the {variant} estimator produced "
                         f"{len(states)} keyframe states (needs >= 3)")
    k0 = min(states)
    keep = sorted(states)
    if k0 > 0:  # trim to the first keyframe with an estimate (kept keyframes stay every n-th)
        R, p, v, bg, ba, cov = states[k0]
        from scipy.spatial.transform import Rotation

        t_start = frames[k0].t
        sel = sensors.imu.t >= frames[k0 - 1].t
        sensors = replace(
            sensors, frames=frames[k0:],
            imu=ImuData(sensors.imu.t[sel], sensors.imu.gyro[sel], sensors.imu.accel[sel]),
            initial=InitialState(t_start, Rotation.from_matrix(R).as_quat(), p, v, bg, ba, cov))
    st = [states[k] for k in keep]
    init = KeyframeInit(t=np.array([frames[k].t for k in keep]), R_ItoG=np.stack([x[0] for x in st]),
                        p_IinG=np.stack([x[1] for x in st]), v_IinG=np.stack([x[2] for x in st]),
                        bg=np.stack([x[3] for x in st]), ba=np.stack([x[4] for x in st]))
    return sensors, init, {"variant": variant, "estimator_s": est_s, "keyframes": len(keep),
                           "first_keyframe_frame": int(k0)}


def problem_from_sensors(sensors_list, variant: str = DEFAULT_VARIANT, ingest=None, match=None,
                         gn: GaussNewtonOptions | None = None, progress=None):
    """(maps, candidate common features, info) from every agent's sensor stream:
    estimator-initialized keyframes, tracks -> triangulated features, robust single-map
    BLS (hub.ingest), descriptor matching (hub.matching)."""
    from hub.ingest import build_agent_map, robust_single_map
    from hub.matching import match_agents

    maps, info = [], {"agents": []}
    for s in sensors_list:
        s2, init, einfo = keyframe_init_from_estimator(s, variant, ingest, progress=progress)
        m = build_agent_map(s2, init, ingest)
        m, st = robust_single_map(m, gn, ingest)
        maps.append(m)
        info["agents"].append(dict(einfo, **st, agent_id=int(s.agent_id), observations=int(len(m.obs_feat))))
        if progress:
            progress(f"agent {s.agent_id}: {einfo['keyframes']} keyframes from {variant} "
                     f"({einfo['estimator_s']:.1f} s), {m.n_feat} features")
    common, mstats = match_agents(maps, match)
    info["matching"] = mstats
    return maps, common, info


def problem_from_recording(path, variant: str = DEFAULT_VARIANT, ingest=None, match=None,
                           gn: GaussNewtonOptions | None = None, progress=None):
    """problem_from_sensors on the sensor channels of a recording (`zenvio sim` MCAP)."""
    from protocol.recording import read_sensors

    return problem_from_sensors(read_sensors(path), variant, ingest, match, gn, progress)


# ------------------------------------------------------------------ problem files

PROBLEM_FILE = "problem.pkl"


def save_problem(directory, maps: list[AgentMap], common: CommonFeatures) -> None:
    """Write a merge problem (initial single maps + candidate matches) to DIR/problem.pkl."""
    from pathlib import Path

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / PROBLEM_FILE, "wb") as fh:
        pickle.dump({"version": 1, "maps": maps, "common": common}, fh, protocol=pickle.HIGHEST_PROTOCOL)


def load_problem(path) -> tuple[list[AgentMap], CommonFeatures]:
    """Read DIR (or DIR/problem.pkl) written by ``save_problem``; clear errors otherwise.

    The file is a pickle: load only problems you wrote yourself.
    """
    from pathlib import Path

    p = Path(path)
    if p.suffix == ".mcap":
        raise ValueError(f"{p}: an MCAP recording is not a problem directory; use "
                         "problem_from_recording (or `zenvio merge FILE.mcap`)")
    if p.is_dir():
        p = p / PROBLEM_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no merge problem here (expected a directory with {PROBLEM_FILE})")
    with open(p, "rb") as fh:
        data = pickle.load(fh)
    if not isinstance(data, dict) or data.get("version") != 1 or "maps" not in data:
        raise ValueError(f"{p}: not a zenvio merge problem (field 'version' must be 1)")
    return data["maps"], data["common"]
