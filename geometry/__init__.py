"""Shared geometry: SO(3) (so3) and the 4-dof alignment of the CM paper §V-B (align4dof),
used by the agent's fusion and the hub's merge alike. Imports only the ground floor."""
