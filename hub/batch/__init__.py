"""The hub's batch merge job (``zenvio merge``): the only part of the hub that runs the
agent's estimator.

recording_problem (a merge problem from a recording: each agent's estimator gives the
keyframe states, tracks become features), merge (single maps, initialization, the CM and
BLS solves per grid, the grid for a budget), fresh_process (one solve measured in its own
process), problem_files (problems as files), cli.
"""
