"""Scripted controllers written as flightgnn ONNX policies (no torch), for bring-up and tests.

`write_greedy_policy(path)` writes `flightgnn.controllers.greedy` — u = clip(kp·(p_target - p) - kd·v,
-1, 1), from ego alone — as an ONNX graph with the same inputs, output and metadata as an exported
actor, so the bridge loads and checks it exactly like a trained policy. It flies straight at the target
and ignores obstacles: a first flight on SITL, and a floor every learned policy must beat.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightgnn.config import WorldConfig, load_world
from flightgnn.observation import F_EDGE, F_EGO, F_NODE
from flightgnn.paths import atomic_path
from flightgnn.policy_metadata import OUTPUT_NAME, policy_metadata


def greedy_graph(world: WorldConfig, kp: float = 1.5, kd: float = 0.6, algorithm: str = "greedy"):
    """The greedy law as an onnx.ModelProto over (batch, N) observation tensors."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    k = world.sensing.num_slots
    inputs = [
        helper.make_tensor_value_info("ego", TensorProto.FLOAT, ["batch", "uavs", F_EGO]),
        helper.make_tensor_value_info("nodes", TensorProto.FLOAT, ["batch", "uavs", k, F_NODE]),
        helper.make_tensor_value_info("edges", TensorProto.FLOAT, ["batch", "uavs", k, F_EDGE]),
        helper.make_tensor_value_info("mask", TensorProto.BOOL, ["batch", "uavs", k]),
    ]
    output = helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", "uavs", 3])
    const = lambda name, value: numpy_helper.from_array(np.asarray(value), name)  # noqa: E731
    initializers = [
        const("goal_start", np.array([0], np.int64)), const("goal_end", np.array([3], np.int64)),
        const("vel_end", np.array([6], np.int64)), const("last_axis", np.array([-1], np.int64)),
        const("kp", np.array(kp, np.float32)), const("kd", np.array(kd, np.float32)),
        const("lo", np.array(-1.0, np.float32)), const("hi", np.array(1.0, np.float32)),
    ]
    nodes = [
        helper.make_node("Slice", ["ego", "goal_start", "goal_end", "last_axis"], ["goal"]),
        helper.make_node("Slice", ["ego", "goal_end", "vel_end", "last_axis"], ["vel"]),
        helper.make_node("Mul", ["goal", "kp"], ["p_term"]),
        helper.make_node("Mul", ["vel", "kd"], ["d_term"]),
        helper.make_node("Sub", ["p_term", "d_term"], ["raw"]),
        helper.make_node("Clip", ["raw", "lo", "hi"], [OUTPUT_NAME]),
    ]
    graph = helper.make_graph(nodes, f"flightgnn_{algorithm}", inputs, [output], initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="flightgnn")
    model.ir_version = 8
    meta = policy_metadata(world, algorithm, kp=kp, kd=kd)
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    return model


def write_greedy_policy(path: str | Path, world: WorldConfig | None = None, kp: float = 1.5,
                        kd: float = 0.6) -> Path:
    """Write the greedy ONNX policy to `path` (atomically) and return the path."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        onnx.save(greedy_graph(world or load_world(), kp, kd), str(tmp))
    return path
