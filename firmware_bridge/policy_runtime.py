"""The ONNX policy as the bridge runs it: onnxruntime on one core, no torch (DESIGN §2, §8).

`OnnxPolicy(path, world)` loads a model written by `flightgnn export-onnx`, checks its metadata
(`flightgnn.policy_metadata`: observation layout version, K_u, K_o, sensing radius, a_max, drag, control
period) and its input/output signature against the observation builder, and refuses anything else with a
`PolicyModelError` that says what differs. Calling it maps one observation dict (N UAVs, the output of
`flightgnn.observation.build_observation`) to acceleration ratios (N, 3).

A recurrent policy (metadata flightgnn.state_dim = H > 0: inputs + state_in, outputs + state_out) keeps
its GRU state here, one row per vehicle (per scene and vehicle for batched calls), zeros at first; the
caller starts a vehicle's new flight with `reset_vehicles([i])` and everyone's with `reset_vehicles()`
(`reset(num_envs)`, the evaluator's call before a batch of episodes, clears it all too). A call with a
different (batch, vehicles) shape than the state starts from zeros.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightgnn.config import WorldConfig, load_world
from flightgnn.observation import F_EDGE, F_EGO, F_NODE
from flightgnn.policy_metadata import (INPUT_NAMES, KEY_ALGORITHM, KEY_STATE_DIM, OUTPUT_NAME, STATE_INPUT,
                                       STATE_OUTPUT, metadata_problems)

_INPUT_SPEC = {  # name -> (onnxruntime type, rank, static trailing dims given K)
    "ego": ("tensor(float)", 3, lambda k: (F_EGO,)),
    "nodes": ("tensor(float)", 4, lambda k: (k, F_NODE)),
    "edges": ("tensor(float)", 4, lambda k: (k, F_EDGE)),
    "mask": ("tensor(bool)", 3, lambda k: (k,)),
}


class PolicyModelError(ValueError):
    """The file is not a usable flightgnn policy for this world; the message says why."""


class OnnxPolicy:
    """A flightgnn ONNX actor: obs dict (N, ...) or (B, N, ...) -> accel_ratio (N, 3) / (B, N, 3), float64."""

    def __init__(self, path: str | Path, world: WorldConfig | None = None, *, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        self.world = world or load_world()
        if not self.path.is_file():
            raise PolicyModelError(f"policy file not found: {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for unreadable files
            raise PolicyModelError(f"{self.path}: onnxruntime cannot load it: {str(e).splitlines()[0]}") from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        problems = metadata_problems(self.metadata, self.world)
        try:
            self.state_dim = int(self.metadata.get(KEY_STATE_DIM, "0"))
        except ValueError:
            problems.append(f"metadata {KEY_STATE_DIM} = {self.metadata[KEY_STATE_DIM]!r} is not an integer")
            self.state_dim = 0
        problems += self._signature_problems()
        if problems:
            raise PolicyModelError(f"{self.path}: " + "; ".join(problems))
        self.algorithm = self.metadata[KEY_ALGORITHM]
        self.recurrent = self.state_dim > 0
        self._outputs = [OUTPUT_NAME] + ([STATE_OUTPUT] if self.recurrent else [])
        self.state: np.ndarray | None = None  # (batch, vehicles, H) float32, recurrent policies only

    def _signature_problems(self) -> list[str]:
        k = self.world.sensing.num_slots
        inputs = {i.name: i for i in self.session.get_inputs()}
        problems = []
        spec = dict(_INPUT_SPEC)
        if self.state_dim > 0:
            spec[STATE_INPUT] = ("tensor(float)", 3, lambda k: (self.state_dim,))
        if set(inputs) != set(spec):
            return [f"inputs are {sorted(inputs)}, expected {list(spec)} (metadata {KEY_STATE_DIM} = {self.state_dim})"]
        for name, (dtype, rank, trailing) in spec.items():
            arg = inputs[name]
            want = trailing(k)
            if arg.type != dtype:
                problems.append(f"input {name!r} has type {arg.type}, expected {dtype}")
            if len(arg.shape) != rank or tuple(arg.shape[2:]) != want:
                problems.append(f"input {name!r} has shape {arg.shape}, expected [batch, N, {', '.join(map(str, want))}]")
        outputs = [o.name for o in self.session.get_outputs()]
        for name in [OUTPUT_NAME] + ([STATE_OUTPUT] if self.state_dim > 0 else []):
            if name not in outputs:
                problems.append(f"outputs are {outputs}, expected {name!r} among them")
        return problems

    def reset(self, num_envs: int | None = None) -> None:
        """Clear the recurrent state of every scene and vehicle (flightgnn.evaluate calls this before each
        batch of episodes)."""
        self.state = None

    def reset_vehicles(self, vehicles=None) -> None:
        """Zero the recurrent state of `vehicles` (indices on the vehicle axis; None: every vehicle), as at
        the start of a flight (the bridge calls this). A stateless policy has nothing to reset."""
        if self.state is None or vehicles is None:
            self.state = None
        else:
            self.state[:, np.asarray(vehicles, np.intp)] = 0.0

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        single = obs["ego"].ndim == 2
        feed = {
            "ego": np.ascontiguousarray(obs["ego"], np.float32),
            "nodes": np.ascontiguousarray(obs["nodes"], np.float32),
            "edges": np.ascontiguousarray(obs["edges"], np.float32),
            "mask": np.ascontiguousarray(obs["mask"], np.bool_),
        }
        if single:
            feed = {name: x[None] for name, x in feed.items()}
        if self.recurrent:
            lead = feed["ego"].shape[:2]
            if self.state is None or self.state.shape[:2] != lead:
                self.state = np.zeros(lead + (self.state_dim,), np.float32)
            feed[STATE_INPUT] = self.state
            out, state = self.session.run(self._outputs, feed)
            self.state = np.array(state, np.float32)
        else:
            (out,) = self.session.run(self._outputs, feed)
        out = np.asarray(out, np.float64)
        return out[0] if single else out
