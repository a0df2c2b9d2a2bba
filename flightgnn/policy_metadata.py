"""The metadata an exported ONNX policy carries, and its check against the running world (DESIGN §5, §8).

`flightgnn export-onnx` writes these keys into the model's metadata_props; the bridge's runtime reads them
back and refuses a model whose observation layout, graph sizes or world differ from what its observation
builder produces. Pure Python (no numpy, no torch): both sides import it.
"""

from __future__ import annotations

from flightgnn.config import WorldConfig
from flightgnn.observation import F_EDGE, F_EGO, F_NODE, OBSERVATION_LAYOUT_VERSION

POLICY_FORMAT = "flightgnn-policy"
INPUT_NAMES = ("ego", "nodes", "edges", "mask")
OUTPUT_NAME = "accel_ratio"
# a recurrent policy also takes its GRU state (batch, uavs, state_dim) and returns the next one; the
# caller carries it per vehicle, zeros at the start of a flight. KEY_STATE_DIM absent or 0: stateless.
STATE_INPUT = "state_in"
STATE_OUTPUT = "state_out"
KEY_STATE_DIM = "flightgnn.state_dim"

KEY_FORMAT = "flightgnn.format"
KEY_ALGORITHM = "flightgnn.algorithm"
# key -> (kind, how to read its expected value from the world); ints match exactly, floats to 1e-6
_CHECKED = {
    "flightgnn.observation_layout_version": ("int", lambda w: OBSERVATION_LAYOUT_VERSION),
    "flightgnn.f_ego": ("int", lambda w: F_EGO),
    "flightgnn.f_node": ("int", lambda w: F_NODE),
    "flightgnn.f_edge": ("int", lambda w: F_EDGE),
    "flightgnn.k_u": ("int", lambda w: w.sensing.max_uavs),
    "flightgnn.k_o": ("int", lambda w: w.sensing.max_obstacles),
    "flightgnn.sensing_radius_m": ("float", lambda w: w.sensing.radius_m),
    "flightgnn.a_max_m_s2": ("float", lambda w: w.uav.accel_max_m_s2),
    "flightgnn.drag_1_s": ("float", lambda w: w.uav.drag_1_s),
    "flightgnn.control_period_s": ("float", lambda w: w.time.control_period_s),
}
REQUIRED_KEYS = (KEY_FORMAT, KEY_ALGORITHM, *_CHECKED)


def policy_metadata(world: WorldConfig, algorithm: str, **extra: str) -> dict[str, str]:
    """The metadata of a policy trained in `world` (values as strings, as ONNX stores them)."""
    meta = {KEY_FORMAT: POLICY_FORMAT, KEY_ALGORITHM: str(algorithm)}
    for key, (_, expected) in _CHECKED.items():
        meta[key] = repr(expected(world))
    meta.update({f"flightgnn.{k}": str(v) for k, v in extra.items()})
    return meta


def metadata_problems(meta: dict[str, str], world: WorldConfig) -> list[str]:
    """Human-readable mismatches between a model's metadata and `world`; empty when it fits."""
    if meta.get(KEY_FORMAT) != POLICY_FORMAT:
        return [f"not a flightgnn policy: metadata {KEY_FORMAT!r} is {meta.get(KEY_FORMAT)!r}, "
                f"expected {POLICY_FORMAT!r} (export it with `flightgnn export-onnx`)"]
    problems = [f"metadata key {k!r} is missing" for k in REQUIRED_KEYS if k not in meta]
    for key, (kind, expected_of) in _CHECKED.items():
        if key not in meta:
            continue
        expected = expected_of(world)
        try:
            value = int(meta[key]) if kind == "int" else float(meta[key])
        except ValueError:
            problems.append(f"metadata {key} = {meta[key]!r} is not a number")
            continue
        same = value == expected if kind == "int" else abs(value - expected) <= 1e-6 * max(1.0, abs(expected))
        if not same:
            problems.append(f"metadata {key} = {value!r}, but this observation builder/world has {expected!r}")
    return problems
