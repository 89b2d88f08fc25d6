"""The hub service (``zenvio hub``): a long-running Zenoh process.

node (the composition root: Zenoh wiring, ids, status), ingest, history_queries, recovery,
merge_trigger (when and on what to consolidate) and memory (the budget) -- one job each,
on its own thread; store (durable history in SQLite), gaps (which history is missing),
consolidate (the periodic merge of stored windows), options, cli.
"""
