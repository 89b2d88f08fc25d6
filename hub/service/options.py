"""Typed options of the hub service (``zenvio hub``), loadable from a TOML ``[hub]`` table.

Bad values raise ``ValueError`` naming the field (``hub.consolidation_period_s: ...``).
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from zenvio.config import from_mapping
from zenvio.hub.service.cm_refine import RefineOptions
from zenvio.hub.service.consolidate import ConsolidateOptions
from zenvio.hub.service.store import StoreOptions
from zenvio.places import PlacesOptions
from zenvio.protocol import keys


@dataclass
class HubOptions:
    """fleet / hub_id: key chunks; data_dir: where ``history.sqlite`` lives.

    Retention: max_records_per_agent, max_age_s (per agent and kind; None = unlimited).
    Consolidation runs every ``consolidation_period_s`` s or after
    ``consolidation_windows`` new windows (0 = no count trigger), whichever comes first,
    in a worker thread; ``consolidation_stall_s`` adds an artificial stall inside each
    run (tests: serving must not wait on it). ``consolidation_max_windows`` bounds the
    windows per agent a run reads (the newest), ``consolidation_max_keyframes`` the
    keyframes per agent it queries with; ``consolidation`` the merge's own gates
    (ConsolidateOptions: triangulation, common features, 4-dof RANSAC). ``refine_period_s``:
    a consolidation also runs the CM refinement on the stored windows (``refine``:
    RefineOptions, zenvio.hub.service.cm_refine) when the last one is at least this old
    (default 10 s; 0 = never), within the memory budget (exact CM, else sparsified on the
    finest grid that fits); its merged map is the hub's product (kind=map queries,
    <data_dir>/merged_map/, MergeResult.anchors). The stop's last consolidation refines only
    when the last consolidation + refinement took < 15 s (or none ran yet).
    Recovery: on every agent's join and every ``recovery_interval_s`` s, the hub asks
    the agent's history queryable for the windows it misses (timeout
    ``recovery_timeout_s``). memory_budget_mb bounds the in-memory keyframe index
    (half of it, at ``keyframe_bytes_estimate`` per keyframe) and each consolidation's
    snapshot (a quarter, from the mean stored sizes: fewer of the newest windows and
    keyframes per agent when it would not fit); history itself is on disk; the RSS (the hub's
    and its solve process's together, default budget 768 MB) is reported beside the budget.
    ``places``: the keyframe index's options (PlacesOptions; its max_keyframes defaults to
    half the memory budget, ``max_index_keyframes``).
    """

    fleet: str = "default"
    hub_id: str = "hub"
    data_dir: str = "zenvio-hub-data"
    max_records_per_agent: int | None = 100_000
    max_age_s: float | None = None
    consolidation_period_s: float = 5.0
    consolidation_windows: int = 20
    consolidation_stall_s: float = 0.0
    consolidation_max_windows: int = 300
    consolidation_max_keyframes: int = 400
    consolidation: ConsolidateOptions = field(default_factory=ConsolidateOptions)
    refine_period_s: float = 10.0
    refine: RefineOptions = field(default_factory=RefineOptions)
    recovery_interval_s: float = 5.0
    recovery_timeout_s: float = 5.0
    memory_budget_mb: float = 768.0
    memory_enforce: bool = True
    keyframe_bytes_estimate: int = 16_000
    status_interval_s: float = 1.0
    final_consolidation: bool = True
    seed: int = 0
    places: PlacesOptions | None = None  # None: defaults, max_keyframes from the budget

    def __post_init__(self) -> None:
        keys.validate_name(self.fleet, "hub.fleet")
        keys.validate_name(self.hub_id, "hub.hub_id")
        for name in ("consolidation_period_s", "recovery_interval_s", "recovery_timeout_s", "memory_budget_mb",
                     "status_interval_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"hub.{name}: expected a number > 0, got {v!r}")
        for name in ("consolidation_windows", "consolidation_stall_s", "refine_period_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or v < 0:
                raise ValueError(f"hub.{name}: expected a number >= 0, got {v!r}")
        for name in ("consolidation_max_windows", "consolidation_max_keyframes", "keyframe_bytes_estimate"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"hub.{name}: expected an integer >= 1, got {v!r}")
        if self.max_records_per_agent is not None and (not isinstance(self.max_records_per_agent, int)
                                                       or self.max_records_per_agent < 1):
            raise ValueError(f"hub.max_records_per_agent: expected an integer >= 1, got {self.max_records_per_agent!r}")
        if self.max_age_s is not None and not self.max_age_s > 0:
            raise ValueError(f"hub.max_age_s: expected > 0, got {self.max_age_s!r}")
        if not isinstance(self.memory_enforce, bool):
            raise ValueError(f"hub.memory_enforce: expected true or false, got {self.memory_enforce!r}")
        if self.places is None or isinstance(self.places, dict):  # a [hub.places] table given in Python
            self.places = PlacesOptions.from_dict(self._places_table(self.places or {}), "hub.places")
        elif not isinstance(self.places, PlacesOptions):
            raise ValueError(f"hub.places: expected a table of keyframe-index options, got {self.places!r}")

    @property
    def db_path(self) -> Path:
        return Path(self.data_dir) / "history.sqlite"

    def max_index_keyframes(self) -> int:
        """Keyframes the in-memory index may hold: half the memory budget."""
        return max(100, int(self.memory_budget_mb * 1e6 * 0.5 / self.keyframe_bytes_estimate))

    def _places_table(self, table: dict) -> dict:
        return {"max_keyframes": self.max_index_keyframes(), **table}

    def store_options(self):
        return StoreOptions(self.max_records_per_agent, self.max_age_s)

    @classmethod
    def from_dict(cls, data: dict, src: str = "hub") -> "HubOptions":
        """From a TOML ``[hub]`` table; ``[hub.places]``'s max_keyframes defaults to the budget's."""
        data = dict(data)
        if isinstance(data.get("places"), dict):
            budget = data.get("memory_budget_mb", cls.memory_budget_mb)
            default_cap = cls(memory_budget_mb=budget).max_index_keyframes() if isinstance(budget, (int, float)) \
                and not isinstance(budget, bool) and budget > 0 else PlacesOptions.max_keyframes
            data["places"] = {"max_keyframes": default_cap, **data["places"]}
        return from_mapping(cls, data, src)


def load_hub_options(path: str | Path, **overrides) -> HubOptions:
    """HubOptions from the ``[hub]`` table of a TOML file (or the whole file), then overrides."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"hub config not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: {exc}") from None
    table = data.get("hub", data)
    table = {**table, **{k: v for k, v in overrides.items() if v is not None}}
    return HubOptions.from_dict(table, f"{path}: hub")
