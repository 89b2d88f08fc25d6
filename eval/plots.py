"""PNG plots for people: trajectories from above, errors over time, NEES over time.

Matplotlib's object API with the Agg canvas (no pyplot state, safe in any thread and
without a display). One colour per agent throughout; estimates solid, truth dashed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.stats import chi2

from zenvio.eval import metrics

_DPI = 120
_NEES_FLOOR = 1e-3


def _colors(n: int) -> list:
    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def _dark(c, f: float = 0.45):
    """The colour c blended toward black (truth lines: same hue, clearly not the estimate)."""
    r, g, b = c[:3]
    return (r * (1 - f), g * (1 - f), b * (1 - f), 1.0)


def _top_with_bounds(ax, data_max: float, bound_max: float) -> None:
    """y from 0 to a top that shows the errors in full; a 3-sigma bound far above them is
    clipped rather than squashing the errors into the bottom of the panel."""
    top = max(data_max, min(bound_max, 2.5 * data_max)) if data_max > 0 else bound_max
    if top > 0 and np.isfinite(top):
        ax.set_ylim(0, 1.08 * top)
    else:
        ax.set_ylim(bottom=0)


def _save(fig: Figure, path_png) -> Path:
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)
    return path


def _aid(truth, i: int):
    return getattr(truth, "agent_id", i)


def _t0(ests, truths) -> float:
    """Common time origin so agents share one time axis (s)."""
    starts = [float(e.t[0]) for e in ests if len(e.t)] + [float(t.t[0]) for t in truths if len(t.t)]
    return min(starts) if starts else 0.0


def _smooth(v: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of finite values over n samples (NaN kept where empty)."""
    if n <= 1 or len(v) < n:
        return v
    ok = np.isfinite(v)
    k = np.ones(n)
    num = np.convolve(np.where(ok, v, 0.0), k, mode="same")
    den = np.convolve(ok.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def plot_trajectories(path_png, ests, truths, title: str = "Estimate vs ground truth (top view)",
                      align: str = "none", max_dt: float = metrics.DEFAULT_MAX_DT) -> Path:
    """Top view (x-y, equal axes) of every agent's estimate over its truth, plus height
    over time. ests: list[PoseEstimates], truths: list[AgentTruth] in the same order.
    ``align`` as in ``metrics.ate`` (the estimate is drawn aligned)."""
    fig = Figure(figsize=(12, 7.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.7, 1.0), height_ratios=(1, 1))
    ax = fig.add_subplot(gs[:, 0])
    axz = fig.add_subplot(gs[0, 1])
    axl = fig.add_subplot(gs[1, 1])
    t0 = _t0(ests, truths)
    colors = _colors(len(truths))
    for i, (est, truth) in enumerate(zip(ests, truths)):
        c, aid = colors[i], _aid(truth, i)
        pg = np.asarray(truth.p_IinG, dtype=float)
        ct = _dark(c)
        ax.plot(pg[:, 0], pg[:, 1], "--", color=ct, lw=1.0, alpha=0.9, label=f"agent {aid} truth")
        axz.plot(np.asarray(truth.t) - t0, pg[:, 2], "--", color=ct, lw=1.0, alpha=0.9)
        ax.plot(pg[0, 0], pg[0, 1], "s", color=c, ms=7, mec="k", zorder=5)
        if len(est.t) == 0:
            continue
        e = metrics.pose_errors(est, truth, align, max_dt)
        pe = np.asarray(est.p_IinG, dtype=float) @ e["R_align"].T + e["t_align"]
        rmse = float(np.sqrt(np.mean(e["pos_err_m"] ** 2)))
        ax.plot(pe[:, 0], pe[:, 1], "-", color=c, lw=1.6,
                label=f"agent {aid} estimate (ATE {rmse:.3f} m)")
        ax.plot(pe[-1, 0], pe[-1, 1], "D", color=c, ms=7, mec="k", zorder=5)
        axz.plot(np.asarray(est.t) - t0, pe[:, 2], "-", color=c, lw=1.4)
        axl.plot(e["t"] - t0, e["pos_err_m"], "-", color=c, lw=1.2, label=f"agent {aid}")
    # Marker legend entries without data.
    ax.plot([], [], "s", color="w", mec="k", label="start")
    ax.plot([], [], "D", color="w", mec="k", label="end (estimate)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title + ("" if align == "none" else f" — aligned {align}"))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    axz.set_ylabel("z [m]")
    axz.set_title("height (solid: estimate, dashed: truth)", fontsize=10)
    axz.grid(True, alpha=0.3)
    axl.set_xlabel("time [s]")
    axl.set_ylabel("position error [m]")
    axl.set_title("position error |p_true - p_est|", fontsize=10)
    axl.grid(True, alpha=0.3)
    if truths:
        axl.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return _save(fig, path_png)


def plot_errors(path_png, ests, truths, align: str = "none",
                max_dt: float = metrics.DEFAULT_MAX_DT) -> Path:
    """Position error [m] and rotation error [deg] over time per agent, with the
    filter's own 3-sigma bounds (3 sqrt(trace P)) dashed where a covariance is given."""
    fig = Figure(figsize=(11, 7))
    ax_p, ax_r = fig.subplots(2, 1, sharex=True)
    t0 = _t0(ests, truths)
    colors = _colors(len(truths))
    any_sigma = False
    mx = {"p": 0.0, "r": 0.0, "sp": 0.0, "sr": 0.0}
    for i, (est, truth) in enumerate(zip(ests, truths)):
        if len(est.t) == 0:
            continue
        c, aid = colors[i], _aid(truth, i)
        e = metrics.pose_errors(est, truth, align, max_dt)
        t = e["t"] - t0
        rp = float(np.sqrt(np.mean(e["pos_err_m"] ** 2)))
        rr = float(np.sqrt(np.mean(e["rot_err_deg"] ** 2)))
        ax_p.plot(t, e["pos_err_m"], "-", color=c, lw=1.3, label=f"agent {aid} (RMSE {rp:.3f} m)")
        ax_r.plot(t, e["rot_err_deg"], "-", color=c, lw=1.3, label=f"agent {aid} (RMSE {rr:.3f}°)")
        mx["p"] = max(mx["p"], float(np.nanmax(e["pos_err_m"])))
        mx["r"] = max(mx["r"], float(np.nanmax(e["rot_err_deg"])))
        cov = np.asarray(est.covariance, dtype=float)[e["i_est"]]
        if align == "none" and np.isfinite(cov).any():
            sig_p = 3.0 * np.sqrt(np.clip(np.trace(cov[:, 3:6, 3:6], axis1=1, axis2=2), 0, None))
            sig_r = 3.0 * np.degrees(np.sqrt(np.clip(np.trace(cov[:, 0:3, 0:3], axis1=1, axis2=2), 0, None)))
            ax_p.plot(t, sig_p, ":", color=c, lw=1.0, alpha=0.9)
            ax_r.plot(t, sig_r, ":", color=c, lw=1.0, alpha=0.9)
            mx["sp"] = max(mx["sp"], float(np.nanmax(sig_p)))
            mx["sr"] = max(mx["sr"], float(np.nanmax(sig_r)))
            any_sigma = True
    if any_sigma:
        for ax in (ax_p, ax_r):
            ax.plot([], [], ":", color="gray", label="3σ bound (3·√trace P)")
    ax_p.set_ylabel("position error [m]")
    ax_r.set_ylabel("rotation error [deg]")
    ax_r.set_xlabel("time [s]")
    title = "Error over time" + ("" if align == "none" else f" (aligned {align})")
    ax_p.set_title(title)
    _top_with_bounds(ax_p, mx["p"], mx["sp"])
    _top_with_bounds(ax_r, mx["r"], mx["sr"])
    for ax in (ax_p, ax_r):
        ax.grid(True, alpha=0.3)
        if truths:
            ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    return _save(fig, path_png)


def plot_nees(path_png, ests, truths, max_dt: float = metrics.DEFAULT_MAX_DT) -> Path:
    """Position and orientation NEES over time (log scale): raw values faint, a moving
    average bold, the chi-square 95 % band for 3 dof shaded and the consistent value 3."""
    lo, hi = chi2.ppf([0.025, 0.975], 3)
    fig = Figure(figsize=(11, 7))
    ax_p, ax_o = fig.subplots(2, 1, sharex=True)
    t0 = _t0(ests, truths)
    colors = _colors(len(truths))
    drawn = False
    for i, (est, truth) in enumerate(zip(ests, truths)):
        if len(est.t) == 0:
            continue
        n = metrics.nees(est, truth, max_dt)
        if not np.isfinite(n["nees_pos_t"]).any():
            continue
        drawn = True
        c, aid = colors[i], _aid(truth, i)
        t = n["t"] - t0
        win = max(1, len(t) // 40)
        for ax, v, avg in ((ax_p, n["nees_pos_t"], n["nees_pos"]), (ax_o, n["nees_ori_t"], n["nees_ori"])):
            # A log axis cannot show 0: floor the (rare, exact-zero) values for display.
            ax.plot(t, np.maximum(v, _NEES_FLOOR), "-", color=c, lw=0.6, alpha=0.35)
            ax.plot(t, np.maximum(_smooth(v, win), _NEES_FLOOR), "-", color=c, lw=1.8,
                    label=f"agent {aid} (mean {avg:.2f})")
    for ax, name in ((ax_p, "position"), (ax_o, "orientation")):
        ax.axhspan(lo, hi, color="tab:green", alpha=0.12, label=f"χ²(3) 95 % [{lo:.2f}, {hi:.2f}]")
        ax.axhline(3.0, color="tab:green", lw=1.2, ls="--", label="consistent = 3")
        ax.set_yscale("log")
        ax.set_ylabel(f"{name} NEES (3 dof)")
        ax.grid(True, which="major", alpha=0.3)
        # NEES starts near 0 (the filter starts at truth): the lower right is usually free.
        ax.legend(loc="lower right", fontsize=8, framealpha=0.85)
    if not drawn:
        ax_p.text(0.5, 0.5, "no covariance given: NEES not available", transform=ax_p.transAxes,
                  ha="center", va="center", fontsize=12)
    ax_p.set_title("NEES over time (bold: moving average; above the band = overconfident)")
    ax_o.set_xlabel("time [s]")
    fig.tight_layout()
    return _save(fig, path_png)


def plot_monte_carlo(path_png, runs_by_agent: dict, max_dt: float = metrics.DEFAULT_MAX_DT,
                     title: str = "Monte Carlo") -> Path:
    """RMSE and average NEES over runs against time, per agent (CI-VIO paper Fig. 3).

    runs_by_agent: {agent id: [(PoseEstimates, AgentTruth), ...] one per seed}. The NEES
    panels shade the two-sided 95 % band of the mean of N runs' 3-dof NEES,
    chi2(3N)/N, for the largest N; a consistent filter stays inside it.
    """
    fig = Figure(figsize=(13, 7.5))
    axes = fig.subplots(2, 2, sharex=True)
    (ax_rp, ax_np), (ax_rr, ax_no) = axes
    colors = _colors(len(runs_by_agent))
    n_max = 1
    t0 = None
    for i, (aid, runs) in enumerate(runs_by_agent.items()):
        s = metrics.over_runs(runs, max_dt)
        if t0 is None:
            t0 = float(s["t"][0]) if len(s["t"]) else 0.0
        t = s["t"] - t0
        c = colors[i]
        n_max = max(n_max, int(s["n_runs"].max()))
        lab = f"agent {aid} ({len(runs)} runs)"
        ax_rp.plot(t, s["rmse_pos_m"], "-", color=c, lw=1.5, label=lab)
        ax_rr.plot(t, s["rmse_rot_deg"], "-", color=c, lw=1.5, label=lab)
        if np.isfinite(s["nees_pos"]).any():
            ax_np.plot(t, np.maximum(s["nees_pos"], _NEES_FLOOR), "-", color=c, lw=1.5,
                       label=f"agent {aid} (mean {np.nanmean(s['nees_pos']):.2f})")
            ax_no.plot(t, np.maximum(s["nees_ori"], _NEES_FLOOR), "-", color=c, lw=1.5,
                       label=f"agent {aid} (mean {np.nanmean(s['nees_ori']):.2f})")
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n_max) / n_max
    for ax, name in ((ax_np, "position"), (ax_no, "orientation")):
        ax.axhspan(lo, hi, color="tab:green", alpha=0.12,
                   label=f"95 % band of a {n_max}-run mean [{lo:.2f}, {hi:.2f}]")
        ax.axhline(3.0, color="tab:green", lw=1.2, ls="--", label="consistent = 3")
        ax.set_yscale("log")
        ax.set_ylabel(f"{name} NEES (mean over runs)")
    ax_rp.set_ylabel("position RMSE [m]")
    ax_rr.set_ylabel("rotation RMSE [deg]")
    ax_rp.set_title(f"{title}: RMSE over runs")
    ax_np.set_title(f"{title}: NEES averaged over runs")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right" if ax in (ax_np, ax_no) else "upper left", fontsize=8,
                  framealpha=0.85)
    for ax in (ax_rp, ax_rr):
        ax.set_ylim(bottom=0)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    fig.tight_layout()
    return _save(fig, path_png)
