"""Configuration as frozen dataclasses, loaded from the TOML presets shipped in `flightgnn/presets/`.

The presets are the one source of defaults (DESIGN §3-§4, §7); nothing here repeats their numbers.
Derived values (control period, K) are properties, computed in one place.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

PRESET_DIR = Path(__file__).parent / "presets"
SCENARIOS = ("easy", "medium", "hard")


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range; the message names it."""


@dataclass(frozen=True)
class ArenaConfig:
    low_m: tuple[float, float, float]
    high_m: tuple[float, float, float]
    wall_half_thickness_m: float


@dataclass(frozen=True)
class UAVConfig:
    radius_m: float
    mass_kg: float
    accel_max_m_s2: float
    drag_1_s: float


@dataclass(frozen=True)
class TimeConfig:
    physics_step_s: float
    substeps: int
    episode_steps: int

    @property
    def control_period_s(self) -> float:
        return self.physics_step_s * self.substeps


@dataclass(frozen=True)
class SensingConfig:
    radius_m: float
    max_uavs: int
    max_obstacles: int

    @property
    def num_slots(self) -> int:
        """K = K_u + K_o + 1 (the own target is always the last slot)."""
        return self.max_uavs + self.max_obstacles + 1


@dataclass(frozen=True)
class RewardWeights:
    arrival: float
    movement: float
    orientation: float
    time: float
    wait: float
    collision: float
    safety: float


@dataclass(frozen=True)
class RewardConfig:
    d_min_m: float
    d_safe_m: float
    arrival_bonus: float
    time_penalty: float
    wait_bonus: float
    collision_penalty: float
    weights: RewardWeights


@dataclass(frozen=True)
class WorldConfig:
    arena: ArenaConfig
    uav: UAVConfig
    time: TimeConfig
    sensing: SensingConfig
    reward: RewardConfig


@dataclass(frozen=True)
class ScenarioConfig:
    name: str
    num_obstacles: int
    num_uavs: int
    box_half_extent_m: tuple[float, float]
    slab_depth_m: float
    z_range_m: tuple[float, float]
    min_separation_m: float
    min_clearance_m: float
    voxel_m: float
    voxel_inflation_m: float
    max_retries: int
    boxes_on_path: int = 0  # the first n boxes sit on the first n UAVs' straight lines (a ladder rung; presets: 0)

    def __post_init__(self) -> None:
        if not 0 <= self.boxes_on_path <= min(self.num_obstacles, self.num_uavs):
            raise ConfigError(f"boxes_on_path must be in [0, min(num_obstacles, num_uavs)], got {self.boxes_on_path}")
        if self.num_obstacles < 0:
            raise ConfigError(f"num_obstacles must be >= 0, got {self.num_obstacles}")
        if self.num_uavs < 1:
            raise ConfigError(f"num_uavs must be >= 1, got {self.num_uavs}")
        lo, hi = self.box_half_extent_m
        if not 0 < lo <= hi:
            raise ConfigError(f"box_half_extent_m must satisfy 0 < low <= high, got {self.box_half_extent_m}")
        if self.max_retries < 1:
            raise ConfigError(f"max_retries must be >= 1, got {self.max_retries}")

    def replace(self, **changes: Any) -> "ScenarioConfig":
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ConfigError(f"unknown scenario field(s) {unknown}: expected some of {sorted(known)}")
        return dataclasses.replace(self, **changes)


def _build(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """Instantiate dataclass `cls` from a TOML table, naming unknown or missing fields."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
    missing = {n for n, f in fields.items() if f.default is dataclasses.MISSING} - set(data)
    if missing:
        raise ConfigError(f"{where}: missing field(s) {sorted(missing)}")
    values = {}
    for name, value in data.items():
        sub = _NESTED.get((cls, name))
        if sub is not None:
            value = _build(sub, value, f"{where}.{name}")
        elif isinstance(value, list):
            value = tuple(value)
        values[name] = value
    return cls(**values)


_NESTED = {
    (WorldConfig, "arena"): ArenaConfig,
    (WorldConfig, "uav"): UAVConfig,
    (WorldConfig, "time"): TimeConfig,
    (WorldConfig, "sensing"): SensingConfig,
    (WorldConfig, "reward"): RewardConfig,
    (RewardConfig, "weights"): RewardWeights,
}


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None


def load_world(path: str | Path | None = None) -> WorldConfig:
    """The world of DESIGN §3-§5 (`presets/world.toml` unless a path is given)."""
    path = Path(path) if path is not None else PRESET_DIR / "world.toml"
    return _build(WorldConfig, read_toml(path), str(path))


def load_scenario(scenario: "str | ScenarioConfig", **overrides: Any) -> ScenarioConfig:
    """A scenario preset by name (easy/medium/hard), a TOML path, or a config passed through."""
    if isinstance(scenario, ScenarioConfig):
        cfg = scenario
    else:
        name = str(scenario)
        path = Path(name)
        if name in SCENARIOS:
            path = PRESET_DIR / f"scenario_{name}.toml"
        elif not (path.suffix == ".toml" and path.exists()):
            raise ConfigError(f"unknown scenario {name!r}: expected one of {list(SCENARIOS)} or a .toml file")
        cfg = _build(ScenarioConfig, read_toml(path), str(path))
    return cfg.replace(**overrides) if overrides else cfg
