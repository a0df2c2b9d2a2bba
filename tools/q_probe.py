"""Does a run's learned Q(s, a_i) point its action gradient away from the boxes? (issue 11, diagnostics)

The Q is a PPO run's (ppo.q_gradient, `nets.ActionCritic`) or an off-policy run's critic 1 (RMADDPG / RMATD3,
`offpolicy.CentralQ`: its GRU stepped along the flight from the episode's start, dQ_i/da_i with the other
UAVs' actions held at those flown, as in the actor's loss).
Flies the run's deterministic policy on the evaluation seeds of the scenes it trained on (a PPO run's first
stage, an off-policy run's current stage, with the run's overrides; or `--rung`) and, at every UAV-step within `--near`
metres of a box or wall, takes dQ/da at the action flown and its cosine with the direction away from the nearest
observed box or wall point: > 0 where Q has learnt that moving off the box pays, as the actor's climb needs.

    python tools/q_probe.py runs/ladder/one-uav-easy__qgrad__300k/final.pt --json results/experiments/q_probe/qgrad.json
    python tools/q_probe.py runs/ladder/rmatd3__one-uav-easy__graph-split__1000k/final.pt --rung one-uav-easy --heads 0 1
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from flightgnn.checkpoint import CheckpointError, actor_from_payload, load_checkpoint, saved_model_config
from flightgnn.env import BatchedEnv
from flightgnn.evaluate import EVAL_SEED_BASE
from flightgnn.metrics import write_json
from flightgnn.nets import ActionCritic
from flightgnn.observation import NODE_TYPES, OBSERVATION_KEYS, flatten_observation
from flightgnn.offpolicy import CentralQ, own_action_substituted
from flightgnn.policy import TorchPolicy

_BOX, _WALL = NODE_TYPES.index("box"), NODE_TYPES.index("wall")  # their one-hot columns
BANDS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6))


def nearest_solid(nodes: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit vector away from the nearest observed box/wall point (B, N, 3), its distance (B, N)); inf distance
    where no box or wall is observed. nodes[..., 4:7] is p_j - p_i, nodes[..., 13] the distance."""
    solid = (nodes[..., _BOX] + nodes[..., _WALL] > 0.5) & mask
    dist = np.where(solid, nodes[..., 13], np.inf)
    j = dist.argmin(-1)[..., None]
    rel = np.take_along_axis(nodes[..., 4:7], j[..., None], axis=-2)[..., 0, :]
    away = -rel / (np.linalg.norm(rel, axis=-1, keepdims=True) + 1e-9)
    return away, np.take_along_axis(dist, j, -1)[..., 0]


def away_cosines(grad: np.ndarray, nodes: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cos(dQ/da, away from the nearest box/wall point), that point's distance), each (B, N)."""
    away, dist = nearest_solid(nodes, mask)
    return (grad * away).sum(-1) / (np.linalg.norm(grad, axis=-1) + 1e-12), dist


class ActionCriticGradient:
    """dQ/da_i of a PPO run's ActionCritic (memoryless)."""

    def __init__(self, payload: dict, path: str):
        self.q = ActionCritic(saved_model_config(payload, path))
        try:
            self.q.load_state_dict(payload["q"])
        except RuntimeError as e:
            raise CheckpointError(f"{path}: its Q does not load: {e}") from None
        self.q.eval()

    def reset(self) -> None:
        pass

    def __call__(self, obs: dict, action: np.ndarray) -> np.ndarray:
        a = torch.as_tensor(action).float().requires_grad_(True)
        self.q(*[torch.as_tensor(obs[k]).float() for k in OBSERVATION_KEYS[:3]], torch.as_tensor(obs["mask"]).bool(),
               a).sum().backward()
        return a.grad.numpy()


class CentralQGradient:
    """dQ_i/da_i of an off-policy run's critic 1; its GRU state carried along the flight (reset per episode).
    A critic with a head per reward group (reward_split) gives the gradient of their sum, or of the `heads`
    named by index (the split terms in order, then the rest)."""

    def __init__(self, payload: dict, path: str, heads: list[int] | None = None):
        hp = payload["train_config"]["hp"]
        split = list(hp.get("reward_split", ()))
        if heads is not None and not (split and all(0 <= k <= len(split) for k in heads)):
            raise SystemExit(f"--heads {heads}: {path}'s critic has heads 0..{len(split)} for {split + ['rest']}"
                             if split else f"--heads: {path}'s critic has one head (no reward_split)")
        self.heads = heads
        self.q = CentralQ(saved_model_config(payload, path), payload["num_uavs"], hp["critic_hidden"],
                          len(split) + 1 if split else 1)
        first = {k[2:]: v for k, v in payload["critics"].items() if k.startswith("0.")}
        try:
            self.q.load_state_dict(first)
        except RuntimeError as e:
            raise CheckpointError(f"{path}: its critic does not load: {e}") from None
        self.q.eval()
        self.h: torch.Tensor | None = None

    def reset(self) -> None:
        self.h = None

    def __call__(self, obs: dict, action: np.ndarray) -> np.ndarray:
        flat = torch.from_numpy(flatten_observation(obs)).float()  # (B, N, F)
        b, n = flat.shape[:2]
        with torch.no_grad():
            self.h = self.q.gru(self.q.embed(flat).reshape(b * n, -1), self.h)  # the state after o_t, as in training
        a = torch.as_tensor(action).float().requires_grad_(True)
        q = self.q.value(flat, self.h.reshape(b, n, -1), own_action_substituted(a.detach(), a))
        (q if self.heads is None else q[..., self.heads]).sum().backward()
        return a.grad.numpy()


def critic_gradient(payload: dict, path: str, heads: list[int] | None = None):
    """The probe's dQ/da for a checkpoint's Q, or SystemExit when it holds none."""
    if "q" in payload:
        if heads is not None:
            raise SystemExit(f"--heads is for an off-policy critic with reward_split; {path} holds a PPO run's Q")
        return ActionCriticGradient(payload, path)
    if "critics" in payload:
        return CentralQGradient(payload, path, heads)
    raise SystemExit(f"{path} holds no Q critic: neither a run with ppo.q_gradient nor an off-policy training checkpoint")


def main() -> None:
    from ladder import RUNGS  # tools/ladder.py: the rungs' scenario overrides

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a training checkpoint: a run with ppo.q_gradient, or RMADDPG / RMATD3")
    ap.add_argument("--rung", choices=list(RUNGS), help="fly this ladder rung instead of the run's own scenes")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--near", type=float, default=0.6, help="clearance (m) below which a UAV-step counts")
    ap.add_argument("--heads", type=int, nargs="+", help="an off-policy critic's reward-group heads to take the "
                    "gradient of, by index (its reward_split terms in order, then the rest); default: their sum")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    payload = load_checkpoint(args.checkpoint)
    grad_of = critic_gradient(payload, str(args.checkpoint), args.heads)
    actor, meta = actor_from_payload(payload, str(args.checkpoint))
    policy = TorchPolicy(actor, meta)
    torch.set_num_threads(2)
    if args.rung:
        scenario, overrides = RUNGS[args.rung]
    else:
        trained = payload.get("train_config") or {}
        stage = payload["stage"]["scenario"] if "critics" in payload else trained["stages"][0]["scenario"]
        scenario, overrides = stage, trained.get("scenario_overrides", {})
    cos, dist, norm, closing = [], [], [], []  # closing: the UAV's speed towards that point (m/s)
    with BatchedEnv(scenario, num_envs=args.episodes, **overrides) as env:
        obs, done = env.reset(seed=EVAL_SEED_BASE), np.zeros(args.episodes, bool)
        policy.reset(args.episodes) if hasattr(policy, "reset") else None
        grad_of.reset()
        while not done.all():
            action = policy(obs)
            grad = grad_of(obs, action)
            c, d = away_cosines(grad, obs["nodes"], obs["mask"])
            near = d < args.near
            away, _ = nearest_solid(obs["nodes"], obs["mask"])
            closing += (-(obs["ego"][..., 3:6] * away).sum(-1))[near].tolist()
            cos += c[near].tolist()
            dist += d[near].tolist()
            norm += np.linalg.norm(grad, axis=-1)[near].tolist()
            obs, _, done, _ = env.step(action)
    cos, dist, closing = np.array(cos), np.array(dist), np.array(closing)
    closing_in = closing > 0.5  # flying at the box or wall at over 0.5 m/s: braking or turning is what pays
    report = {"checkpoint": str(args.checkpoint), "heads": args.heads,
              "scenario": scenario, "overrides": overrides, "episodes": args.episodes,
              "uav_steps_near": int(cos.size), "mean_cos_away": float(cos.mean()) if cos.size else None,
              "share_away": float((cos > 0).mean()) if cos.size else None,
              "median_grad_norm": float(np.median(norm)) if norm else None,
              "bands": [{"clearance_m": [lo, hi], "uav_steps": int(((dist >= lo) & (dist < hi)).sum()),
                         "mean_cos_away": float(cos[(dist >= lo) & (dist < hi)].mean())
                         if ((dist >= lo) & (dist < hi)).any() else None,
                         "closing_uav_steps": int(((dist >= lo) & (dist < hi) & closing_in).sum()),
                         "closing_mean_cos_away": float(cos[(dist >= lo) & (dist < hi) & closing_in].mean())
                         if ((dist >= lo) & (dist < hi) & closing_in).any() else None} for lo, hi in BANDS]}
    print(report)
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
