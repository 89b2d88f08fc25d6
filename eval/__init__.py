"""Evaluation: ATE / RPE / NEES, alignment, plots and reports.

- ``eval.metrics``: associate, ate, rpe, nees, path_length (DESIGN.md "Metrics").
- ``eval.align``: align_se3 (Umeyama, no scale), align_4dof (closed-form yaw + t).
- ``eval.report``: evaluate_agent, run_report, write_json (DESIGN.md "Reports").
- ``eval.plots``: plot_trajectories, plot_errors, plot_nees (PNG, Agg canvas).
- ``eval.tum``: read_tum, write_tum.  ``eval.cli``: ``zenvio eval EST GT``.
- ``eval.harness``: ``zenvio run`` (the fleet in one process, judged against truth).
"""
