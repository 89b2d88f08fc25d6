"""Evaluation: ATE / RPE / NEES, alignment, plots and reports."""
