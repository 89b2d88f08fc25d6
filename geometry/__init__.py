"""Shared geometry: SO(3) (so3), the camera model (camera), linear triangulation
(triangulation) and the 4-dof alignment of the CM paper §V-B (align4dof), used by the
simulator, the agent, the keyframe database and the hub alike. Imports only the ground floor."""
