"""The agent: per-device estimator, cooperative fusion and Zenoh node."""
