"""The ``zenvio`` command and the jobs that span subsystems (top floor: nothing imports it).

``main`` (cli/main.py) dispatches to each subsystem's own CLI module; the whole-fleet jobs
live here: ``run`` (the fleet in one process, judged against truth), ``fleet`` (one OS
process per agent over Zenoh) and ``demo`` (the main job).
"""
