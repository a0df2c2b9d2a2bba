"""Checkpoint files: atomic save, validated load, and the deterministic actor (DESIGN §7).

A checkpoint is a `torch.save`d dict (loaded with `weights_only=True`: tensors, numbers, strings, lists
and dicts only — no pickled code). Keys every checkpoint has:

    format   "flightgnn-checkpoint"
    version  CHECKPOINT_VERSION (int)
    algo     "ec-informappo" | "informappo" | "rmappo"
    model    network config dict (`flightgnn.nets.ModelConfig.to_dict()`)
    actor    actor state_dict
    step     environment steps trained so far (one step = one control step of one scene, all UAVs)

Training checkpoints add "critic", "optimizer", "value_norm", "update", "train_config", "stage", "rng"
and "env" (what `flightgnn.train` needs to resume exactly). `load_actor` is what the ONNX exporter and
`flightgnn.policy` use: its module's `forward(ego, nodes, edges, mask) -> accel_ratio (B, N, 3)` is the
deterministic action in [-1, 1] (float32 inputs, bool mask).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from flightgnn.paths import atomic_path

CHECKPOINT_FORMAT = "flightgnn-checkpoint"
CHECKPOINT_VERSION = 1
REQUIRED_KEYS = ("format", "version", "algo", "model", "actor", "step")


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, corrupt, not a flightgnn checkpoint, or too new."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write `payload` to `path` atomically (temp file in the same folder, fsync, os.replace).

    "format" and "version" are filled in; the other REQUIRED_KEYS must be present.
    """
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"save_checkpoint({path}): payload lacks key(s) {missing}")
    return atomic_torch_save(payload, path)


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """torch.save `obj` through `flightgnn.paths.atomic_path`: a crash never leaves a half file or a temp file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The payload saved at `path`, validated; CheckpointError (a ValueError) names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes): an interrupted write?")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError / UnpicklingError / EOFError / zip errors
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt (torch.load failed: "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a flightgnn checkpoint (no format={CHECKPOINT_FORMAT!r} key)")
    version = payload.get("version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {version!r} is not supported "
                              f"(this flightgnn reads versions <= {CHECKPOINT_VERSION})")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks key(s) {missing}")
    return payload


def saved_model_config(payload: dict[str, Any], where: str = "<payload>"):
    """The ModelConfig a checkpoint was built with; CheckpointError when this version cannot build it."""
    from flightgnn.nets import ModelConfig

    try:
        return ModelConfig.from_dict(dict(payload["model"]))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: its model config {payload['model']} is not one this version builds: {exc}") from exc


def actor_from_payload(payload: dict[str, Any], where: str = "<payload>") -> tuple[torch.nn.Module, dict]:
    """Rebuild the actor of a loaded checkpoint; returns (module in eval mode, meta)."""
    from flightgnn.nets import ModelConfig, build_actor

    try:
        cfg = ModelConfig.from_dict(dict(payload["model"]))
        if cfg.algo != payload["algo"]:
            raise ValueError(f"model.algo {cfg.algo!r} != algo {payload['algo']!r}")
        actor = build_actor(cfg)
        actor.load_state_dict(payload["actor"])
    except (TypeError, ValueError, RuntimeError, KeyError) as e:
        raise CheckpointError(f"{where}: cannot rebuild the actor: {e}") from None
    actor.eval()
    meta = {
        "algo": payload["algo"],
        "model": cfg.to_dict(),
        "step": int(payload["step"]),
        "recurrent": bool(getattr(actor, "recurrent", False)),
        "stage": payload.get("stage"),
        "train_config": payload.get("train_config"),
    }
    return actor, meta


def save_policy_only(src: str | Path, dst: str | Path) -> Path:
    """Write the deployable part of checkpoint `src` to `dst`: REQUIRED_KEYS plus "stage" and "train_config"
    (what evaluation, ONNX export and the Table 3 tool read), without critics, optimisers, replay or RNG
    state. A few hundred kB instead of MBs, for shipping; it cannot be resumed."""
    payload = load_checkpoint(src)
    actor_from_payload(payload, str(src))  # refuse a checkpoint whose actor does not rebuild
    return save_checkpoint(dst, _deployable(payload))


def _deployable(payload: dict) -> dict:
    """The keys of a policy-only checkpoint: REQUIRED_KEYS plus "stage" and "train_config"."""
    return {k: payload[k] for k in (*REQUIRED_KEYS, "stage", "train_config") if k in payload}


def save_weight_mean(sources: list[str | Path], dst: str | Path) -> Path:
    """Write a policy-only checkpoint whose actor is the equal-weight mean of the actors of `sources` (the
    same algo and model, e.g. snapshots of one DAgger run; as [distill] average_from does over rounds); its
    other keys are the last source's. Raises CheckpointError where the sources differ."""
    if len(sources) < 2:
        raise CheckpointError(f"a weight mean needs at least two checkpoints, got {len(sources)}")
    payloads = [load_checkpoint(p) for p in sources]
    last = payloads[-1]
    for path, payload in zip(sources, payloads):
        if payload["algo"] != last["algo"] or payload["model"] != last["model"]:
            raise CheckpointError(f"{path}: algo/model {payload['algo']}/{payload['model']} differ from "
                                  f"{sources[-1]}'s {last['algo']}/{last['model']}: their weights cannot be averaged")
    mean = {k: sum(p["actor"][k] for p in payloads) / len(payloads) for k in last["actor"]}
    payload = {**_deployable(last), "actor": mean}
    actor_from_payload(payload, str(dst))
    return save_checkpoint(dst, payload)


def load_actor(path: str | Path) -> tuple[torch.nn.Module, dict]:
    """(actor, meta) from a checkpoint file. A feed-forward actor: actor.forward(ego, nodes, edges, mask)
    -> (B, N, 3) in [-1, 1]. A recurrent one (RMAPPO, the off-policy baselines, a graph actor with memory;
    meta["recurrent"] is True) acts through `actor.step(..., h)`: use `flightgnn.policy.load_policy`, which
    carries the hidden state.
    """
    return actor_from_payload(load_checkpoint(path), str(path))
