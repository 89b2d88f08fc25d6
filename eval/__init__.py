"""Evaluation: ATE / RPE / NEES, alignment, plots and reports.

Reads trajectories and ground truth only, never estimator internals (ARCHITECTURE.md
"Floors"); ``zenvio run``, which drives the estimators, is zenvio.cli.run.

- ``metrics``: associate, ate, rpe, nees, path_length (ARCHITECTURE.md "Metrics").
- ``align``: align_se3 (Umeyama, no scale), align_4dof (closed-form yaw + t).
- ``report``: evaluate_agent, run_report, write_json (ARCHITECTURE.md "Reports").
- ``plots``: plot_trajectories, plot_errors, plot_nees (PNG, Agg canvas).
- ``rerun_log``: rerun recordings and the live view.
- ``tum``: read_tum, write_tum.  ``cli``: ``zenvio eval EST GT``.
"""
