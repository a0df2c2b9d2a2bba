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

import dataclasses
from pathlib import Path

import torch
from torch import nn

from flightgnn.checkpoint import CheckpointError, actor_from_payload, load_checkpoint, saved_model_config
from flightgnn.nets import ModelConfig

# what the encoder's weights mean: its widths, the inputs' layout and scales, the frame it reads them in
ENCODER_FIELDS = ("hidden", "heads", "num_slots", "pos_scale_m", "vel_scale_m_s", "node_embed", "entity_mlp",
                  "entity_norm", "layers", "target_frame")


def _edges(cfg: ModelConfig) -> str:
    """How the EC layer reads the edges: an off-policy graph actor is built as the ec-informappo network."""
    return "edge-coupled" if cfg.algo == "ec-informappo" or cfg.graph_actor else "distance-only (informappo)"


def load_encoder(actor: nn.Module, model_cfg: ModelConfig, path: str | Path) -> int:
    """Copy the graph encoder of checkpoint `path`'s actor into `actor` (built from `model_cfg`); the two
    encoders must be the same network on the same inputs. Returns the source's environment steps."""
    if not hasattr(actor, "encoder"):
        raise CheckpointError(f"encoder_from {path}: this run's actor has no graph encoder (rmappo's is a flat MLP)")
    payload = load_checkpoint(path)
    source_cfg = saved_model_config(payload, str(path))
    differ = [f"{name} {getattr(source_cfg, name)!r} (this run: {getattr(model_cfg, name)!r})"
              for name in ENCODER_FIELDS if getattr(source_cfg, name) != getattr(model_cfg, name)]
    if _edges(source_cfg) != _edges(model_cfg):
        differ.append(f"edges {_edges(source_cfg)} (this run: {_edges(model_cfg)})")
    if differ:
        raise CheckpointError(f"encoder_from {path}: its encoder is not this run's: {'; '.join(differ)}")
    source, meta = actor_from_payload(payload, str(path))
    if not hasattr(source, "encoder"):
        raise CheckpointError(f"encoder_from {path}: its actor ({meta['algo']}, {type(source).__name__}) has no graph "
                              f"encoder")
    actor.encoder.load_state_dict(source.encoder.state_dict())
    return int(meta["step"])


def load_networks(nets: dict[str, nn.Module], algo: str, model_cfg: ModelConfig, ppo_flags: dict[str, bool],
                  path: str | Path) -> int:
    """Load the training checkpoint `path`'s state into `nets` (keys as saved: "actor", "critic",
    "value_norm", "aux"); its algorithm, network (the log-std's start aside: the saved log-std is loaded) and the
    PPO options that shape the networks (`ppo_flags`, e.g. shared_encoder) must be this run's. Returns the
    source's environment steps."""
    ck = load_checkpoint(path)
    saved = (ck.get("train_config") or {}).get("ppo") or {}
    for name, value in ppo_flags.items():
        if bool(saved.get(name)) != bool(value):
            raise CheckpointError(f"start from {path}: it was trained with ppo.{name} = {saved.get(name, False)}, "
                                  f"this run has {value}")
    missing = [k for k in nets if k not in ck]
    if missing:
        raise CheckpointError(f"start from {path}: no {missing} in it (a policy-only checkpoint? --start-from needs a "
                              f"run's last.pt or final.pt)")
    source_cfg = saved_model_config(ck, str(path))
    if ck["algo"] != algo or source_cfg != dataclasses.replace(model_cfg, log_std_init=source_cfg.log_std_init):
        raise CheckpointError(f"start from {path}: its algo/model {ck['algo']}/{ck['model']} differ from this run's "
                              f"{algo}/{model_cfg.to_dict()}")
    with torch.no_grad():
        for key, net in nets.items():
            net.load_state_dict(ck[key])
    return int(ck["step"])
