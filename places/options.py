"""Typed options of the keyframe database, loadable from a TOML ``[places]`` table.

Bad values raise ``ValueError`` naming the field, e.g. ``places.ratio: expected in (0, 1]``.
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path

from zenvio.config import check_known_keys, coerce

INDEX_KINDS = ("flat", "hash", "multihash")
VERIFY_MODELS = ("essential", "fundamental")


@dataclass
class PlacesOptions:
    """Keyframe-database settings. Distances in bits (of 256), thresholds in normalized
    image units (pixels / focal length), times in s.

    index: "flat" (exact, faiss.IndexBinaryFlat), "hash" (faiss.IndexBinaryHash on the
      first ``hash_bits`` bits, probing keys within ``hash_flips`` bit flips) or
      "multihash" (faiss.IndexBinaryMultiHash, ``hash_tables`` disjoint ``hash_bits``-bit
      keys, probing within ``multihash_flips``). bench/results/places_speed.md measures
      them: flat is exact; the hashed kinds trade recall at large viewpoint change for
      speed on big databases.
    vote_k: neighbours per query descriptor in the database-wide voting search;
      candidates with fewer than ``min_votes`` voters are not verified, and at most
      ``candidates`` (best voted first) are.
    max_hamming, ratio: a descriptor match needs distance <= max_hamming, best <
      ratio * second best inside the candidate keyframe (Lowe), and mutual best.
    verify: "essential" (5-point, identity K on normalized coordinates: the calibrated
      model, 5 dof instead of 7, so wrong correspondences fit it less often and planar
      scenes are not degenerate) or "fundamental" (7/8-point, for comparison).
    ransac_threshold: max Sampson distance of an inlier, normalized units (px / f).
    min_matches, min_inliers, min_inlier_ratio: the acceptance gates.
    max_keyframes, max_keyframes_per_agent, max_age_s: retention (0 = unlimited); the
      oldest keyframes (smallest t) go first; age is measured from the newest t held.
    rebuild_fraction: an agent's index is rebuilt once this fraction of its rows
      belong to removed keyframes (faiss hash indexes cannot remove rows).
    seed: seeds OpenCV's RANSAC so a query is deterministic.
    """

    index: str = "flat"
    hash_bits: int = 16
    hash_tables: int = 8
    hash_flips: int = 2
    multihash_flips: int = 0
    vote_k: int = 8
    min_votes: int = 10
    candidates: int = 5
    max_hamming: int = 80
    ratio: float = 0.8
    verify: str = "essential"
    ransac_threshold: float = 0.006
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 1000
    min_matches: int = 15
    min_inliers: int = 15
    min_inlier_ratio: float = 0.5
    top_k: int = 3
    max_keyframes: int = 20000
    max_keyframes_per_agent: int = 0
    max_age_s: float = 0.0
    rebuild_fraction: float = 0.25
    seed: int = 0

    def __post_init__(self) -> None:
        validate(self)

    @classmethod
    def from_dict(cls, data: dict, src: str = "places") -> "PlacesOptions":
        """Options from a plain dict (a TOML table); unknown keys and wrong types raise."""
        hints = check_known_keys(data, cls, src)
        kwargs = {key: coerce(value, hints[key], f"{src}.{key}") for key, value in data.items()}
        fields = [f.name for f in dataclasses.fields(cls)]
        # Built without __init__ so that validate() names the source file in its message.
        obj = cls.__new__(cls)
        for name in fields:
            setattr(obj, name, kwargs.get(name, getattr(cls, name)))
        validate(obj, src)
        return obj

    def replace(self, **changes) -> "PlacesOptions":
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


def validate(o: PlacesOptions, src: str = "places") -> None:
    """Range checks; raises ValueError('<src>.<field>: expected ...')."""

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ValueError(f"{src}.{key}: expected {what}, got {getattr(o, key)!r}")

    need(o.index in INDEX_KINDS, "index", f"one of {INDEX_KINDS}")
    need(o.verify in VERIFY_MODELS, "verify", f"one of {VERIFY_MODELS}")
    need(1 <= o.hash_bits <= 64, "hash_bits", "in [1, 64]")
    need(1 <= o.hash_tables and o.hash_tables * o.hash_bits <= 256, "hash_tables",
         ">= 1 with hash_tables * hash_bits <= 256")
    need(0 <= o.hash_flips <= o.hash_bits, "hash_flips", "in [0, hash_bits]")
    need(0 <= o.multihash_flips <= o.hash_bits, "multihash_flips", "in [0, hash_bits]")
    need(o.vote_k >= 1, "vote_k", ">= 1")
    need(o.min_votes >= 1, "min_votes", ">= 1")
    need(o.candidates >= 1, "candidates", ">= 1")
    need(0 <= o.max_hamming <= 256, "max_hamming", "in [0, 256]")
    need(0 < o.ratio <= 1, "ratio", "in (0, 1]")
    need(o.ransac_threshold > 0, "ransac_threshold", "> 0")
    need(0 < o.ransac_confidence < 1, "ransac_confidence", "in (0, 1)")
    need(o.ransac_max_iters >= 1, "ransac_max_iters", ">= 1")
    need(o.min_matches >= 8, "min_matches", ">= 8 (the 8-point / 5-point model needs them)")
    need(o.min_inliers >= 5, "min_inliers", ">= 5")
    need(0 <= o.min_inlier_ratio <= 1, "min_inlier_ratio", "in [0, 1]")
    need(o.top_k >= 1, "top_k", ">= 1")
    need(o.max_keyframes >= 0, "max_keyframes", ">= 0 (0 = unlimited)")
    need(o.max_keyframes_per_agent >= 0, "max_keyframes_per_agent", ">= 0 (0 = unlimited)")
    need(o.max_age_s >= 0, "max_age_s", ">= 0 (0 = unlimited)")
    need(0 < o.rebuild_fraction <= 1, "rebuild_fraction", "in (0, 1]")


def load_places_options(path: str | Path, table: str = "places") -> PlacesOptions:
    """Options from the ``[table]`` of a TOML file (defaults if the table is absent)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such options file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    return PlacesOptions.from_dict(data.get(table, {}), src=f"{path.name}: {table}")
