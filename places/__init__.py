"""Keyframe database: binary descriptor index with geometric verification."""
