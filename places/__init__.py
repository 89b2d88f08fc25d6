"""Keyframe database: binary descriptor index with geometric verification.

One implementation for the agents' cooperative fusion (queries against the other
agents' keyframes, CI-VIO §IV-C.2 / Fig. 1) and the hub's history queries.
"""
from zenvio.places.database import KeyframeDatabase
from zenvio.places.keyframe import (
    PlaceKeyframe,
    PlaceMatch,
    keyframe_from_frame,
    pixels_to_normalized,
)
from zenvio.places.matching import match_descriptors
from zenvio.places.options import PlacesOptions, load_places_options
from zenvio.places.verify import Verification, verify_two_view

__all__ = [
    "PlaceKeyframe",
    "KeyframeDatabase",
    "PlaceMatch",
    "PlacesOptions",
    "Verification",
    "keyframe_from_frame",
    "load_places_options",
    "match_descriptors",
    "pixels_to_normalized",
    "verify_two_view",
]
