"""Export a checkpoint's deterministic actor to ONNX, verified against torch (DESIGN §2, §5, §8).

`export_onnx(checkpoint, out)` writes the policy the bridge runs (`firmware_bridge.policy_runtime`):

    inputs   ego   (batch, uavs, 6)        float32   the padded graph tensors of
             nodes (batch, uavs, K, 14)    float32   `flightgnn.observation.build_observation`,
             edges (batch, uavs, K, 7)     float32   raw SI units (the network scales them itself)
             mask  (batch, uavs, K)        bool      True where a slot holds a node (as the builder gives it)
    output   accel_ratio (batch, uavs, 3)  float32   the Gaussian mean clipped to [-1, 1], as the policy acts

with `batch` and `uavs` dynamic and K = K_u + K_o + 1 static. A recurrent actor (the EC actor with
memory, RMAPPO; RMADDPG/RMATD3 share RMAPPO's actor) has one more input and output, its GRU state, which the caller carries from step to step
per vehicle (zeros at the start of a flight):

    input    state_in  (batch, uavs, H)    float32   the state the previous step returned
    output   state_out (batch, uavs, H)    float32

and the metadata key flightgnn.state_dim = H. The model's metadata_props carry the keys of
`flightgnn.policy_metadata` (observation layout version, K_u, K_o, sensing radius, a_max, drag, control
period, algorithm) plus the checkpoint's step and network config, so a runtime can refuse a model built
for another world. Export uses the torch.export-based exporter (onnxscript), opset 18.

Before the file appears, onnxruntime runs the written model on random observations (and random states)
and on real flights (scenes of every scenario flown by the actor itself through `BatchedEnv`, 40
consecutive steps, onnxruntime carrying its own state), and must match torch to `tolerance` (2e-5)
everywhere, actions and states (for an actor whose head commands a velocity, nets.ModelConfig
`velocity_gain`, the tolerance is multiplied by the tracking law's amplification of the head's rounding,
1 + velocity_gain * vel_scale); otherwise `ExportError` and no file. The model is written to a temp file
beside `out` and renamed, so `out` is either the old file or a complete, verified new one.
"""

from __future__ import annotations

import contextlib
import json
import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flightgnn.checkpoint import load_actor
from flightgnn.config import SCENARIOS, WorldConfig, load_world
from flightgnn.observation import F_EDGE, F_EGO, F_NODE, NODE_TYPES
from flightgnn.paths import atomic_path
from flightgnn.policy_metadata import (INPUT_NAMES, OUTPUT_NAME, STATE_INPUT, STATE_OUTPUT, metadata_problems,
                                       policy_metadata)

OPSET = 18
TOLERANCE = 2e-5  # on actions in [-1, 1]: float32 rounding through the attention and LayerNorm layers reaches
# ~1e-5 (1.03e-5 for the pure-RL policy shipped 2026-12-25); an export that computes something else is off by >> 1e-3
_EXAMPLE_SHAPE = (2, 5)  # (batch, uavs) of the tracing example; both axes stay dynamic


class ExportError(ValueError):
    """The actor cannot be exported, or the exported model does not reproduce it; the message says why."""


@dataclass(frozen=True)
class ExportReport:
    """What `export_onnx` wrote and how closely onnxruntime reproduced torch."""

    path: Path
    algorithm: str
    step: int
    max_abs_diff_random: float
    max_abs_diff_real: float
    random_samples: int  # UAV rows compared
    real_samples: int
    metadata: dict[str, str] = field(repr=False)
    tolerance: float = TOLERANCE  # the one verified against (see the module docstring)


class DeterministicActor(nn.Module):
    """accel_ratio = clip(mean(ego, nodes, edges, mask), -1, 1), or the velocity law of the mean (the actor's
    forward / step; [model] velocity_gain): what `flightgnn.policy` flies.

    For a recurrent actor (state_dim > 0) forward takes state_in and returns (accel_ratio, state_out).
    """

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor
        self.state_dim = int(actor.hidden) if getattr(actor, "recurrent", False) else 0

    def forward(self, ego, nodes, edges, mask, state_in=None):
        if self.state_dim:
            mean, state_out = self.actor.step(ego, nodes, edges, mask, state_in)
            return mean.clamp(-1.0, 1.0), state_out
        return self.actor(ego, nodes, edges, mask).clamp(-1.0, 1.0)


def export_onnx(checkpoint: str | Path, out: str | Path, world: WorldConfig | None = None, *, seed: int = 0,
                tolerance: float = TOLERANCE) -> ExportReport:
    """Export the deterministic actor of `checkpoint` to `out` (verified, atomic); see the module docstring.

    Raises CheckpointError (bad checkpoint) or ExportError (world mismatch, verification failure); both
    are ValueErrors, and `out` is left untouched.
    """
    world = world or load_world()
    actor, meta = load_actor(checkpoint)
    _check_exportable(meta, world)
    module = DeterministicActor(actor).eval()
    gain = getattr(actor, "velocity_gain", 0.0)
    if gain:  # the law a = v_c / v_term + gain (v_c - v) scales the head's float error by this
        tolerance *= 1.0 + gain * actor.vel_scale
    with _one_torch_thread():
        return _export(module, meta, Path(checkpoint), Path(out), world, seed, tolerance)


def _export(module: nn.Module, meta: dict, checkpoint: Path, out: Path, world: WorldConfig, seed: int,
            tolerance: float) -> ExportReport:
    model = _to_onnx(module, world.sensing.num_slots)
    metadata = policy_metadata(world, meta["algo"], step=meta["step"], checkpoint=checkpoint.name,
                               model=json.dumps(meta["model"], sort_keys=True), exporter=f"torch {torch.__version__}",
                               opset=OPSET, state_dim=module.state_dim)
    problems = metadata_problems(metadata, world)
    if problems:  # the writer and the checker disagree: a bug here, not in the checkpoint
        raise ExportError("; ".join(problems))
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value

    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:  # verified before it replaces `out`
        import onnx

        onnx.save(model, tmp)
        shuffled = [[obs] for obs in random_observations(world, seed)]  # flights of one step each
        diff_random, n_random = verify_onnx(tmp, module, shuffled, tolerance, "random", random_state=True)
        diff_real, n_real = verify_onnx(tmp, module, real_flights(module, world, seed), tolerance, "real")
    return ExportReport(out, meta["algo"], meta["step"], diff_random, diff_real, n_random, n_real, metadata,
                        tolerance)


@contextlib.contextmanager
def _one_torch_thread():
    """Run the (tiny) actor on one intra-op thread: with a busy second core, torch's thread pool makes
    each call ~100x slower. The previous setting is restored."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's own chatter (missing torchvision ops, axis renaming, pytree deprecations)
    for the duration of one export; real failures still raise."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            yield
    finally:
        logger.setLevel(level)


def _check_exportable(meta: dict, world: WorldConfig) -> None:
    """Refuse checkpoints whose network was built for another world."""
    model = meta["model"]
    expected = {"num_slots": world.sensing.num_slots, "pos_scale_m": world.sensing.radius_m,
                "vel_scale_m_s": world.uav.accel_max_m_s2 / world.uav.drag_1_s}
    wrong = [f"model.{k} = {model.get(k)!r}, the world has {v!r}" for k, v in expected.items()
             if model.get(k) is None or abs(float(model[k]) - v) > 1e-6 * max(1.0, abs(v))]
    if wrong:
        raise ExportError("the checkpoint's network was built for another world (" + "; ".join(wrong) +
                          "): export it with the world it was trained in (--world)")


def _to_onnx(module: DeterministicActor, num_slots: int):
    """torch.export -> onnx.ModelProto with dynamic (batch, uavs) axes."""
    from torch.export import Dim

    b, n = _EXAMPLE_SHAPE
    example = (torch.zeros(b, n, F_EGO), torch.zeros(b, n, num_slots, F_NODE), torch.zeros(b, n, num_slots, F_EDGE),
               torch.ones(b, n, num_slots, dtype=torch.bool))
    inputs, outputs = list(INPUT_NAMES), [OUTPUT_NAME]
    if module.state_dim:
        example += (torch.zeros(b, n, module.state_dim),)
        inputs, outputs = inputs + [STATE_INPUT], outputs + [STATE_OUTPUT]
    axes = {0: Dim("batch"), 1: Dim("uavs")}
    try:
        with _quiet_exporter():
            program = torch.onnx.export(module, example, input_names=inputs, output_names=outputs,
                                        dynamic_shapes=tuple(axes for _ in inputs), dynamo=True,
                                        opset_version=OPSET, verbose=False)
    except Exception as e:  # torch.export / onnxscript raise many types; name the stage and the cause
        raise ExportError(f"torch.onnx.export failed: {type(e).__name__}: {str(e).splitlines()[0]}") from None
    return program.model_proto


def random_observations(world: WorldConfig, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Observation dicts of assorted (batch, uavs) shapes with the builder's structure: typed one-hot
    nodes, plausible positions/velocities, random masks with masked slots zeroed, the target slot kept."""
    rng = np.random.default_rng(seed)
    k, ku = world.sensing.num_slots, world.sensing.max_uavs
    radius, v_max = world.sensing.radius_m, world.uav.accel_max_m_s2 / world.uav.drag_1_s
    batches = []
    for b, n in ((1, 1), (1, 5), (4, 5), (3, 9), (64, 5)):
        goal = rng.uniform(-8.0, 8.0, (b, n, 3))
        vel = rng.uniform(-v_max, v_max, (b, n, 3))
        nodes = np.zeros((b, n, k, F_NODE))
        kind = np.r_[np.zeros(ku, int), rng.integers(1, 3, (k - ku - 1,)), len(NODE_TYPES) - 1]
        nodes[..., np.arange(k), kind] = 1.0
        rel = rng.uniform(-radius, radius, (b, n, k, 3))
        rel[..., -1, :] = goal
        nodes[..., 4:7] = rel
        nodes[..., 7:10] = rng.uniform(-2 * v_max, 2 * v_max, (b, n, k, 3))
        nodes[..., 10:13] = rng.uniform(-4.0, 4.0, (b, n, k, 3))
        nodes[..., 13] = np.linalg.norm(rel, axis=-1)
        mask = rng.random((b, n, k)) < 0.6
        mask[..., -1] = True
        nodes *= mask[..., None]
        edges = np.concatenate([nodes[..., 4:10], nodes[..., 13:14]], axis=-1)
        batches.append({"ego": np.concatenate([goal, vel], -1).astype(np.float32),
                        "nodes": nodes.astype(np.float32), "edges": edges.astype(np.float32), "mask": mask})
    return batches


@torch.no_grad()
def real_flights(module: DeterministicActor, world: WorldConfig, seed: int = 0,
                 steps: int = 40) -> list[list[dict[str, np.ndarray]]]:
    """One flight per scenario (2 generated scenes, `steps` consecutive control steps) flown by `module`
    (with exploration noise, its state carried) through BatchedEnv: the observation sequences."""
    from flightgnn.env import BatchedEnv

    rng = np.random.default_rng(seed)
    flights = []
    for scenario in SCENARIOS:
        env = BatchedEnv(scenario, num_envs=2, world=world, nthread=1)
        try:
            obs = env.reset(seed=seed)
            state = torch.zeros(2, env.num_uavs, module.state_dim)
            flight = []
            for _ in range(steps):
                flight.append({key: value.copy() for key, value in obs.items()})
                u, state = _act(module, _as_tensors(obs), state)
                obs = env.step(np.clip(u.numpy() + rng.normal(0.0, 0.5, (2, env.num_uavs, 3)), -1.0, 1.0))[0]
        finally:
            env.close()
        flights.append(flight)
    return flights


def _act(module: DeterministicActor, tensors: tuple[torch.Tensor, ...], state: torch.Tensor):
    """(action, next state) of one step; stateless modules return the state unchanged."""
    if module.state_dim:
        return module(*tensors, state)
    return module(*tensors), state


def _as_tensors(obs: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    return (*(torch.as_tensor(obs[k], dtype=torch.float32) for k in ("ego", "nodes", "edges")),
            torch.as_tensor(obs["mask"], dtype=torch.bool))


@torch.no_grad()
def verify_onnx(path: str | Path, module: DeterministicActor, flights: list[list[dict[str, np.ndarray]]],
                tolerance: float = TOLERANCE, what: str = "", random_state: bool = False) -> tuple[float, int]:
    """(max |onnxruntime - torch| over the steps of `flights`, UAV rows compared); ExportError beyond
    `tolerance`. Each flight is a sequence of observations; a recurrent model's state starts at zeros (or
    random with `random_state`) and each side carries its own state along the flight: actions and states
    are both compared."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.log_severity_level = 3
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [OUTPUT_NAME] + ([STATE_OUTPUT] if module.state_dim else [])
    rng = np.random.default_rng(0)
    worst, rows = 0.0, 0
    for flight in flights:
        lead = flight[0]["ego"].shape[:2]
        state = rng.uniform(-1.0, 1.0, lead + (module.state_dim,)) if random_state else np.zeros(lead + (module.state_dim,))
        onnx_state = torch_state = torch.as_tensor(state, dtype=torch.float32)
        for obs in flight:
            feed = {k: np.ascontiguousarray(obs[k], np.bool_ if k == "mask" else np.float32) for k in INPUT_NAMES}
            if module.state_dim:
                feed[STATE_INPUT] = np.ascontiguousarray(onnx_state.numpy(), np.float32)
            got = session.run(names, feed)
            want, torch_state = _act(module, _as_tensors(feed), torch_state)
            pairs = [(got[0], want.numpy())]
            if module.state_dim:
                onnx_state = torch.as_tensor(got[1])
                pairs.append((got[1], torch_state.numpy()))
            for g, w in pairs:
                if g.shape != w.shape:
                    raise ExportError(f"verification ({what} observations): onnxruntime returned shape {g.shape} for "
                                      f"input {feed['ego'].shape[:2]}, torch {w.shape}")
                diff = float(np.abs(g.astype(np.float64) - w).max()) if g.size else 0.0
                if not np.isfinite(diff) or diff > tolerance:
                    raise ExportError(f"verification ({what} observations) failed: max |onnxruntime - torch| = "
                                      f"{diff:.3g} > {tolerance:g} for (batch, uavs) = {feed['ego'].shape[:2]}; "
                                      f"nothing was written")
                worst = max(worst, diff)
            rows += int(np.prod(got[0].shape[:-1]))
    return worst, rows
