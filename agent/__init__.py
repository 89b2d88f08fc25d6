"""The agent: per-device estimator (estimator/), cooperative fusion (fusion/), the variant
table (variants), frame stepping (pipeline) and the Zenoh node (node, node_fusion, node_cli)."""
