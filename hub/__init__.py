"""The hub, in three wings: ``solver`` (the merge math, a library), ``service`` (the
long-running process: durable history, queries, recovery, periodic consolidation) and
``batch`` (``zenvio merge``, the merge as a job, measured). ARCHITECTURE.md "Floors".
"""
