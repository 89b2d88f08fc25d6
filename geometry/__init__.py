"""Shared geometry: SO(3)/SE(3), camera models, the 4-dof alignment."""
