"""Keyframe database: binary descriptor index with geometric verification.

One implementation for the agents' cooperative fusion (queries against the other
agents' keyframes, CI-VIO §IV-C.2 / Fig. 1) and the hub's history queries.
"""
from places.database import KeyframeDatabase
from places.keyframe import (
    Keyframe,
    PlaceMatch,
    keyframe_from_frame,
    normalize_pixels,
    pixels_to_normalized,
)
from places.matching import match_descriptors
from places.options import PlacesOptions, load_places_options
from places.verify import Verification, verify_two_view

__all__ = [
    "Keyframe",
    "KeyframeDatabase",
    "PlaceMatch",
    "PlacesOptions",
    "Verification",
    "keyframe_from_frame",
    "load_places_options",
    "match_descriptors",
    "normalize_pixels",
    "pixels_to_normalized",
    "verify_two_view",
]
