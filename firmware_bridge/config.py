"""bridge.toml: the bridge daemon's configuration as frozen dataclasses (DESIGN §8).

    [bridge]                 scene, policy, autopilot, control rate, setpoint mode, timeouts, safety
    [signing]                optional: MAVLink 2 signing key file (and link id)
    [[vehicle]]              one table per vehicle: connection, sysid, origin offset, target, takeoff

Every value is checked on load; a bad one raises `BridgeConfigError` (a ValueError) that names the file,
the table and the field, e.g. `bridge.toml: vehicle[2].sysid must be an integer in 1..255, got 300`.
Durations are vehicle seconds, positions ENU metres in the simulation frame. Relative paths are relative
to the config file. See firmware_bridge/examples/bridge.toml for every field with its default.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from flightgnn.config import ConfigError
from flightgnn.paths import write_atomic

AUTOPILOTS = ("ardupilot", "px4")
SETPOINT_MODES = ("reference", "accel", "velaccel")  # firmware_bridge.setpoints
ESCALATION_MODES = ("LAND", "LOITER")
HOLD_MODES = ("velocity", "position")
_REQUIRED = object()


class BridgeConfigError(ConfigError):
    """A bridge.toml value is missing, unknown or out of range; the message names the field."""


@dataclass(frozen=True)
class VehicleConfig:
    name: str
    connection: str  # pymavlink URL: udpout:host:port, udpin:host:port, tcp:host:port, /dev/ttyACM0, ...
    sysid: int  # the autopilot's MAVLink system id
    origin_enu_m: tuple[float, float, float]  # the vehicle's local NED origin in the simulation frame
    target_enu_m: tuple[float, float, float]  # where the policy flies it (simulation frame)
    takeoff_alt_m: float | None  # metres above its local origin; None: no takeoff for this vehicle
    source_system: int  # our sysid on this link (a companion computer usually shares the vehicle's)


@dataclass(frozen=True)
class SigningConfig:
    key_file: Path
    link_id: int = 0


@dataclass(frozen=True)
class BridgeConfig:
    scene: Path
    policy: Path
    vehicles: tuple[VehicleConfig, ...]
    autopilot: str = "ardupilot"
    rate_hz: float = 20.0
    setpoint_mode: str = "reference"  # not given: reference (ArduPilot), accel (PX4)
    source_component: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    stale_telemetry_s: float = 0.3
    heartbeat_timeout_s: float = 3.0
    position_wait_s: float = 120.0  # for the first LOCAL_POSITION_NED (ArduCopter SITL: ~42 s after boot)
    setup_timeout_s: float = 240.0  # all vehicles ready (mode, armed, at takeoff altitude) within this
    command_timeout_s: float = 1.0  # per COMMAND_LONG attempt
    command_retries: int = 5
    arm: bool = True
    takeoff: bool = True
    takeoff_tolerance_m: float = 0.15
    takeoff_settle_speed_m_s: float = 0.1  # ... and moving slower than this: the policy starts from rest
    takeoff_settle_timeout_s: float = 5.0  # ... or this long in the altitude band (a warning event)
    hold: str = "velocity"
    geofence_margin_m: float = 0.05
    reference_max_position_error_m: float = 0.5  # reference mode: re-anchor beyond these
    reference_max_velocity_error_m_s: float = 1.0
    fence_stop_delay_s: float = 0.485  # stopping distance v·delay + v²/(2·decel) (SITL zero-velocity holds)
    fence_stop_decel_m_s2: float = 3.03
    fence_brake_margin_m: float = 0.1  # brake where the stopping point comes this close to the fence
    fence_brake_release_m_s: float = 0.1  # a braked axis is let go once it moves outward slower than this
    fence_stop_delay_z_s: float = 0.62  # vertically (no SITL holds): the fitted response model's own holds
    fence_stop_decel_z_m_s2: float = 3.2
    fence_stop_lag_z_s: float = 0.24
    fence_stop_lag_s: float = 0.26  # ... plus a·lag·delay for a vehicle still accelerating outward at a
    fence_recover_margin_m: float = 1.0  # geofence recovery target this far inside the fence
    fence_resume_margin_m: float = 0.1  # the policy resumes once this far inside
    speed_margin_m_s: float = 0.5  # speed clamp: terminal speed a_max/k + this, per axis
    hold_escalate_s: float = 2.0  # a hold without progress this long: BRAKE, then escalate_mode
    hold_slow_m_s: float = 0.3
    escalate_mode: str = "LAND"
    max_steps: int = 0  # control steps before a clean exit (0: run until SIGTERM/SIGINT)
    status_period_s: float = 1.0
    flight_log: Path | None = None
    time_scale: float = 1.0
    world: Path | None = None  # a world TOML (None: flightgnn/presets/world.toml)
    px4_prestream_s: float = 1.0
    signing: SigningConfig | None = None
    source: str = "<config>"

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.rate_hz


# ----------------------------------------------------------------------------------------------- checks


def _get(table: dict, name: str, where: str, kind: str, default: Any = _REQUIRED,
         check: Callable[[Any], bool] | None = None, rule: str = "") -> Any:
    if name not in table:
        if default is _REQUIRED:
            raise BridgeConfigError(f"{where}.{name} is required ({rule or kind})")
        return default
    value = table[name]
    ok = _KINDS[kind](value) and (check is None or check(value))
    if not ok:
        raise BridgeConfigError(f"{where}.{name} must be {rule or kind}, got {value!r}")
    return tuple(float(x) for x in value) if kind == "vec3" else value


_KINDS: dict[str, Callable[[Any], bool]] = {
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "string": lambda v: isinstance(v, str) and v != "",
    "bool": lambda v: isinstance(v, bool),
    "vec3": lambda v: isinstance(v, list) and len(v) == 3 and all(_KINDS["number"](x) for x in v),
}


def _no_unknown(table: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise BridgeConfigError(f"{where}: unknown field(s) {unknown} (allowed: {sorted(allowed)})")


_BRIDGE_FIELDS = {  # name -> (kind, rule, check)
    "autopilot": ("string", f"one of {list(AUTOPILOTS)}", lambda v: v in AUTOPILOTS),
    "rate_hz": ("number", "a number > 0", lambda v: v > 0),
    "setpoint_mode": ("string", f"one of {list(SETPOINT_MODES)}", lambda v: v in SETPOINT_MODES),
    "source_component": ("integer", "an integer in 1..255", lambda v: 1 <= v <= 255),
    "stale_telemetry_s": ("number", "a number > 0", lambda v: v > 0),
    "heartbeat_timeout_s": ("number", "a number > 0", lambda v: v > 0),
    "position_wait_s": ("number", "a number > 0", lambda v: v > 0),
    "setup_timeout_s": ("number", "a number > 0", lambda v: v > 0),
    "command_timeout_s": ("number", "a number > 0", lambda v: v > 0),
    "command_retries": ("integer", "an integer >= 1", lambda v: v >= 1),
    "arm": ("bool", "true or false", None),
    "takeoff": ("bool", "true or false", None),
    "takeoff_tolerance_m": ("number", "a number > 0", lambda v: v > 0),
    "takeoff_settle_speed_m_s": ("number", "a number > 0", lambda v: v > 0),
    "takeoff_settle_timeout_s": ("number", "a number > 0", lambda v: v > 0),
    "hold": ("string", f"one of {list(HOLD_MODES)}", lambda v: v in HOLD_MODES),
    "geofence_margin_m": ("number", "a number >= 0", lambda v: v >= 0),
    "reference_max_position_error_m": ("number", "a number > 0", lambda v: v > 0),
    "reference_max_velocity_error_m_s": ("number", "a number > 0", lambda v: v > 0),
    "fence_stop_delay_s": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_stop_decel_m_s2": ("number", "a number > 0", lambda v: v > 0),
    "fence_stop_lag_s": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_brake_margin_m": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_brake_release_m_s": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_stop_delay_z_s": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_stop_decel_z_m_s2": ("number", "a number > 0", lambda v: v > 0),
    "fence_stop_lag_z_s": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_recover_margin_m": ("number", "a number >= 0", lambda v: v >= 0),
    "fence_resume_margin_m": ("number", "a number >= 0", lambda v: v >= 0),
    "speed_margin_m_s": ("number", "a number >= 0", lambda v: v >= 0),
    "hold_escalate_s": ("number", "a number > 0", lambda v: v > 0),
    "hold_slow_m_s": ("number", "a number > 0", lambda v: v > 0),
    "escalate_mode": ("string", f"one of {list(ESCALATION_MODES)}", lambda v: v in ESCALATION_MODES),
    "max_steps": ("integer", "an integer >= 0", lambda v: v >= 0),
    "status_period_s": ("number", "a number > 0", lambda v: v > 0),
    "time_scale": ("number", "a number > 0", lambda v: v > 0),
    "px4_prestream_s": ("number", "a number >= 0", lambda v: v >= 0),
}
_PATH_FIELDS = ("scene", "policy", "flight_log", "world")
_VEHICLE_FIELDS = {"name", "connection", "sysid", "origin_enu_m", "target_enu_m", "takeoff_alt_m", "source_system"}


def load_bridge_config(path: str | Path) -> BridgeConfig:
    """Read and validate a bridge.toml (targets default to the scene's, vehicle i -> target i)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise BridgeConfigError(f"bridge config not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise BridgeConfigError(f"{path}: malformed TOML: {e}") from None
    return bridge_config_from_dict(data, base_dir=path.parent, source=str(path))


def bridge_config_from_dict(data: dict, base_dir: Path = Path("."), source: str = "<config>") -> BridgeConfig:
    _no_unknown(data, {"bridge", "signing", "vehicle"}, source)
    table = data.get("bridge")
    if not isinstance(table, dict):
        raise BridgeConfigError(f"{source}: a [bridge] table is required")
    where = f"{source}: bridge"
    _no_unknown(table, set(_BRIDGE_FIELDS) | set(_PATH_FIELDS), where)
    values: dict[str, Any] = {}
    for name, (kind, rule, check) in _BRIDGE_FIELDS.items():
        if name in table:
            values[name] = _get(table, name, where, kind, check=check, rule=rule)
    for name in _PATH_FIELDS:
        required = name in ("scene", "policy")
        raw = _get(table, name, where, "string", _REQUIRED if required else None, rule="a path (string)")
        if raw is not None:
            values[name] = (base_dir / raw).resolve() if not Path(raw).is_absolute() else Path(raw)
    if "setpoint_mode" not in values and values.get("autopilot") == "px4":
        values["setpoint_mode"] = "accel"
    values["signing"] = _signing(data.get("signing"), base_dir, source)
    vehicles = data.get("vehicle")
    if not isinstance(vehicles, list) or not vehicles:
        raise BridgeConfigError(f"{source}: at least one [[vehicle]] table is required")
    scene = _scene_for_defaults(values["scene"], source)
    values["vehicles"] = tuple(_vehicle(v, i, scene, source) for i, v in enumerate(vehicles))
    _check_unique(values["vehicles"], source)
    return BridgeConfig(source=source, **values)


def _signing(table: Any, base_dir: Path, source: str) -> SigningConfig | None:
    if table is None:
        return None
    where = f"{source}: signing"
    if not isinstance(table, dict):
        raise BridgeConfigError(f"{where} must be a table")
    _no_unknown(table, {"key_file", "link_id"}, where)
    key = _get(table, "key_file", where, "string", rule="a path to a 32-byte key file")
    link_id = _get(table, "link_id", where, "integer", 0, lambda v: 0 <= v <= 255, "an integer in 0..255")
    key_path = (base_dir / key).resolve() if not Path(key).is_absolute() else Path(key)
    return SigningConfig(key_file=key_path, link_id=link_id)


def _scene_for_defaults(scene_path: Path, source: str):
    from flightgnn.scene import SceneError, load_scene

    try:
        return load_scene(scene_path)
    except SceneError as e:
        raise BridgeConfigError(f"{source}: bridge.scene: {e}") from None


def _vehicle(table: Any, i: int, scene, source: str) -> VehicleConfig:
    where = f"{source}: vehicle[{i}]"
    if not isinstance(table, dict):
        raise BridgeConfigError(f"{where} must be a table")
    _no_unknown(table, _VEHICLE_FIELDS, where)
    sysid = _get(table, "sysid", where, "integer", check=lambda v: 1 <= v <= 255, rule="an integer in 1..255")
    default_target = tuple(float(x) for x in scene.targets_m[i]) if i < scene.num_uavs else _REQUIRED
    target = _get(table, "target_enu_m", where, "vec3", default_target, rule="3 numbers (ENU metres)")
    lo, hi = scene.arena_low_m, scene.arena_high_m
    if not all(lo[a] < target[a] < hi[a] for a in range(3)):
        raise BridgeConfigError(f"{where}.target_enu_m {list(target)} is outside the scene's arena "
                                f"{lo.tolist()}..{hi.tolist()}")
    takeoff = _get(table, "takeoff_alt_m", where, "number", None, lambda v: v > 0, "a number > 0 (metres)")
    return VehicleConfig(
        name=_get(table, "name", where, "string", f"uav{i}", rule="a non-empty string"),
        connection=_get(table, "connection", where, "string", rule="a pymavlink connection string"),
        sysid=sysid,
        origin_enu_m=_get(table, "origin_enu_m", where, "vec3", (0.0, 0.0, 0.0), rule="3 numbers (ENU metres)"),
        target_enu_m=target,
        takeoff_alt_m=None if takeoff is None else float(takeoff),
        source_system=_get(table, "source_system", where, "integer", sysid, lambda v: 1 <= v <= 255,
                           "an integer in 1..255"),
    )


def _check_unique(vehicles: tuple[VehicleConfig, ...], source: str) -> None:
    for attr in ("name", "connection", "sysid"):
        seen: dict[Any, int] = {}
        for i, v in enumerate(vehicles):
            value = getattr(v, attr)
            if value in seen:
                raise BridgeConfigError(f"{source}: vehicle[{i}].{attr} = {value!r} repeats vehicle[{seen[value]}].{attr}")
            seen[value] = i


# ----------------------------------------------------------------------------------------------- writing


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def bridge_toml(scene: str | Path, policy: str | Path, vehicles: list[dict], signing_key_file: str | Path | None = None,
                **bridge: Any) -> str:
    """A bridge.toml text for `vehicles` (dicts with VehicleConfig's fields, e.g. endpoint.vehicle_specs())."""
    lines = ["[bridge]", f"scene = {_toml_value(str(scene))}", f"policy = {_toml_value(str(policy))}"]
    lines += [f"{k} = {_toml_value(str(v) if isinstance(v, Path) else v)}" for k, v in bridge.items() if v is not None]
    if signing_key_file is not None:
        lines += ["", "[signing]", f"key_file = {_toml_value(str(signing_key_file))}"]
    for v in vehicles:
        lines += ["", "[[vehicle]]"] + [f"{k} = {_toml_value(x)}" for k, x in v.items() if x is not None]
    return "\n".join(lines) + "\n"


def write_bridge_config(path: str | Path, *args: Any, **kwargs: Any) -> Path:
    """Write `bridge_toml(*args, **kwargs)` to `path` atomically (creating missing folders) and return it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(path, bridge_toml(*args, **kwargs))


__all__ = ["BridgeConfig", "BridgeConfigError", "SigningConfig", "VehicleConfig", "load_bridge_config",
           "bridge_config_from_dict", "bridge_toml", "write_bridge_config"]
