"""Does a PPO run's fitted Q(s, a_i) (ppo.q_gradient) point its action gradient away from the boxes? (issue 11,
diagnostics)

Flies the run's deterministic policy on the evaluation seeds of the scenes it trained on (its first stage's
scenario and overrides, or `--rung`) and, at every UAV-step within `--near`
metres of a box or wall, takes dQ/da at the action flown and its cosine with the direction away from the nearest
observed box or wall point: > 0 where Q has learnt that moving off the box pays, as the actor's climb needs.

    python tools/q_probe.py runs/ladder/one-uav-easy__qgrad__300k/final.pt --json results/experiments/q_probe/qgrad.json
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
from flightgnn.observation import NODE_TYPES, OBSERVATION_KEYS
from flightgnn.policy import TorchPolicy

_BOX, _WALL = NODE_TYPES.index("box"), NODE_TYPES.index("wall")  # their one-hot columns
BANDS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6))


def away_cosines(grad: np.ndarray, nodes: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cos(dQ/da, away from the nearest box/wall point), that point's distance), each (B, N); inf distance
    where no box or wall is observed. nodes[..., 4:7] is p_j - p_i, nodes[..., 13] the distance."""
    solid = (nodes[..., _BOX] + nodes[..., _WALL] > 0.5) & mask
    dist = np.where(solid, nodes[..., 13], np.inf)
    j = dist.argmin(-1)[..., None]
    rel = np.take_along_axis(nodes[..., 4:7], j[..., None], axis=-2)[..., 0, :]
    away = -rel / (np.linalg.norm(rel, axis=-1, keepdims=True) + 1e-9)
    cos = (grad * away).sum(-1) / (np.linalg.norm(grad, axis=-1) + 1e-12)
    return cos, np.take_along_axis(dist, j, -1)[..., 0]


def main() -> None:
    from ladder import RUNGS  # tools/ladder.py: the rungs' scenario overrides

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a training checkpoint of a run with ppo.q_gradient")
    ap.add_argument("--rung", choices=list(RUNGS), help="fly this ladder rung instead of the run's own scenes")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--near", type=float, default=0.6, help="clearance (m) below which a UAV-step counts")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    payload = load_checkpoint(args.checkpoint)
    if "q" not in payload:
        raise SystemExit(f"{args.checkpoint} holds no Q critic: not a run with ppo.q_gradient")
    actor, meta = actor_from_payload(payload, str(args.checkpoint))
    q = ActionCritic(saved_model_config(payload, str(args.checkpoint)))
    try:
        q.load_state_dict(payload["q"])
    except RuntimeError as e:
        raise CheckpointError(f"{args.checkpoint}: its Q does not load: {e}") from None
    q.eval()
    policy = TorchPolicy(actor, meta)
    torch.set_num_threads(2)
    if args.rung:
        scenario, overrides = RUNGS[args.rung]
    else:
        trained = payload.get("train_config") or {}
        scenario, overrides = trained["stages"][0]["scenario"], trained.get("scenario_overrides", {})
    cos, dist, norm = [], [], []
    with BatchedEnv(scenario, num_envs=args.episodes, **overrides) as env:
        obs, done = env.reset(seed=EVAL_SEED_BASE), np.zeros(args.episodes, bool)
        while not done.all():
            action = policy(obs)
            a = torch.as_tensor(action).float().requires_grad_(True)
            q(*[torch.as_tensor(obs[k]).float() for k in OBSERVATION_KEYS[:3]], torch.as_tensor(obs["mask"]).bool(),
              a).sum().backward()
            c, d = away_cosines(a.grad.numpy(), obs["nodes"], obs["mask"])
            near = d < args.near
            cos += c[near].tolist()
            dist += d[near].tolist()
            norm += np.linalg.norm(a.grad.numpy(), axis=-1)[near].tolist()
            obs, _, done, _ = env.step(action)
    cos, dist = np.array(cos), np.array(dist)
    report = {"checkpoint": str(args.checkpoint), "scenario": scenario, "overrides": overrides, "episodes": args.episodes,
              "uav_steps_near": int(cos.size), "mean_cos_away": float(cos.mean()) if cos.size else None,
              "share_away": float((cos > 0).mean()) if cos.size else None,
              "median_grad_norm": float(np.median(norm)) if norm else None,
              "bands": [{"clearance_m": [lo, hi], "uav_steps": int(((dist >= lo) & (dist < hi)).sum()),
                         "mean_cos_away": float(cos[(dist >= lo) & (dist < hi)].mean())
                         if ((dist >= lo) & (dist < hi)).any() else None} for lo, hi in BANDS]}
    print(report)
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
