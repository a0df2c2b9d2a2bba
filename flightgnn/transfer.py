"""Start a MAPPO run from earlier training: a graph encoder, or a finished run's networks.

Parameter transfer, as the paper's curriculum carries a policy from one stage to the next, but across runs
(`flightgnn train --encoder-from CKPT` / `--start-from CKPT`, TrainConfig.encoder_from / networks_from):

- `load_encoder`: the graph encoder (entity MLPs, EC layers) of any checkpoint's graph actor, e.g. the one an
  RMATD3 run trained, under this run's freshly initialised head, log-std and critic. Why: PPO from scratch
  never builds encoder features that read the boxes, while the Q-learner's actor does, and PPO given such
  features learns avoidance at once (README, "Does the learner see the boxes at all?").
- `load_networks`: a finished MAPPO run's actor, critic and value normaliser (same algorithm and network),
  e.g. an easier scenario's; the optimiser, scenes and random streams are this run's own. One curriculum
  stage as a run of its own.

Either way the source's environment steps count: the trainer starts its step counter at the source's, so
`total_steps` is the budget of the whole chain (the RMATD3 run's steps included).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from flightgnn.checkpoint import CheckpointError, actor_from_payload, load_checkpoint, saved_model_config
from flightgnn.nets import ModelConfig


def load_encoder(actor: nn.Module, path: str | Path) -> int:
    """Copy the graph encoder of checkpoint `path`'s actor into `actor`'s; returns the source's steps."""
    if not hasattr(actor, "encoder"):
        raise CheckpointError(f"encoder_from {path}: this run's actor has no graph encoder (rmappo's is a flat MLP)")
    source, meta = actor_from_payload(load_checkpoint(path), str(path))
    if not hasattr(source, "encoder"):
        raise CheckpointError(f"encoder_from {path}: its actor ({meta['algo']}, {type(source).__name__}) has no graph "
                              f"encoder")
    try:
        actor.encoder.load_state_dict(source.encoder.state_dict())
    except RuntimeError as exc:
        raise CheckpointError(f"encoder_from {path}: its encoder is not this run's (hidden, heads, entity_mlp "
                              f"must match): {str(exc).splitlines()[0]}") from None
    return int(meta["step"])


def load_networks(nets: dict[str, nn.Module], algo: str, model_cfg: ModelConfig, ppo_flags: dict[str, bool],
                  path: str | Path) -> int:
    """Load the training checkpoint `path`'s state into `nets` (keys as saved: "actor", "critic",
    "value_norm", "aux"); its algorithm, network and the PPO options that shape the networks (`ppo_flags`,
    e.g. shared_encoder) must be this run's. Returns the source's environment steps."""
    ck = load_checkpoint(path)
    missing = [k for k in nets if k not in ck]
    if missing:
        raise CheckpointError(f"start from {path}: no {missing} in it (a policy-only checkpoint? --start-from needs a "
                              f"run's last.pt or final.pt)")
    if ck["algo"] != algo or saved_model_config(ck, str(path)) != model_cfg:
        raise CheckpointError(f"start from {path}: its algo/model {ck['algo']}/{ck['model']} differ from this run's "
                              f"{algo}/{model_cfg.to_dict()}")
    saved = (ck.get("train_config") or {}).get("ppo") or {}
    for name, value in ppo_flags.items():
        if bool(saved.get(name)) != bool(value):
            raise CheckpointError(f"start from {path}: it was trained with ppo.{name} = {saved.get(name, False)}, "
                                  f"this run has {value}")
    with torch.no_grad():
        for key, net in nets.items():
            net.load_state_dict(ck[key])
    return int(ck["step"])
