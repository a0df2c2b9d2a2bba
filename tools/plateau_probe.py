"""Probes of PPO's greedy plateau on a ladder rung (issue 11): does exploration noise change whether a flight
collides, and is there a way up from the plateau policy towards an avoiding one?

    python tools/plateau_probe.py contrast --rung one-box --json OUT.json
    python tools/plateau_probe.py blend --rung one-uav-easy --checkpoint runs/ladder/X/final.pt --json OUT.json

`contrast` flies the greedy controller on the rung's 200 evaluation scenes, six times per scene with one kind
of noise on its actions (white; held for k steps; AR(1)), and reports the share of scenes whose flights
disagree about colliding: the contrast a policy gradient at greedy could learn from.
`blend` flies (1 - a) * policy + a * reactive controller, as it is and with the exploration noise of PPO
(std 0.6), for a in 0 ... 1: how the return changes on the line from the plateau policy to the teacher.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from flightgnn.controllers import get_controller, greedy
from flightgnn.evaluate import EVAL_SEED_BASE, evaluate, run_episodes
from flightgnn.policy import load_policy

import ladder  # tools/ladder.py: the rungs

NOISES = (("white", 0.6, 0), ("hold", 0.3, 10), ("hold", 0.5, 10), ("hold", 0.3, 20), ("ar", 0.3, 0.95),
          ("ar", 0.5, 0.95))
ALPHAS = (0.0, 0.05, 0.1, 0.2, 0.4, 1.0)


class NoisyGreedy:
    """Greedy plus noise of std `std`: white, held for `param` steps ("hold"), or AR(1) with rho `param`."""

    def __init__(self, kind: str, std: float, param: float, seed: int):
        self.kind, self.std, self.param = kind, std, param
        self.rng = np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        self.z, self.t = None, 0

    def __call__(self, obs: dict) -> np.ndarray:
        u = greedy(obs)
        xi = self.rng.standard_normal(u.shape)
        if self.kind == "white" or self.z is None:
            self.z = xi
        elif self.kind == "hold" and self.t % self.param == 0:
            self.z = xi
        elif self.kind == "ar":
            self.z = self.param * self.z + np.sqrt(1.0 - self.param ** 2) * xi
        self.t += 1
        return np.clip(u + self.std * self.z, -1.0, 1.0)


class Blend:
    """(1 - a) * policy + a * reactive, plus white noise of std `std`, clipped."""

    def __init__(self, policy, a: float, std: float, seed: int = 0):
        self.policy, self.a, self.std = policy, a, std
        self.reactive = get_controller("reactive")
        self.rng = np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        self.reactive.reset(num_envs)
        if hasattr(self.policy, "reset"):
            self.policy.reset(num_envs)

    def __call__(self, obs: dict) -> np.ndarray:
        u = (1.0 - self.a) * self.policy(obs) + self.a * self.reactive(obs)
        return np.clip(u + self.std * self.rng.standard_normal(u.shape), -1.0, 1.0)


def contrast(rung: str, episodes: int = 200, draws: int = 6) -> list[dict]:
    scenario, overrides = ladder.RUNGS[rung]
    rows = []
    for kind, std, param in NOISES:
        collided, arrived = [], []
        for k in range(draws):
            stats, _ = run_episodes(NoisyGreedy(kind, std, param, k), scenario, episodes, seed=EVAL_SEED_BASE,
                                    num_envs=min(100, episodes), **overrides)
            collided.append(stats.collisions.reshape(episodes, -1) > 0)
            arrived.append(stats.arrived.reshape(episodes, -1))
        c, a = np.stack(collided), np.stack(arrived)  # (draws, episodes, UAVs)
        p = c.mean(axis=0)
        rows.append({"noise": kind, "std": std, "param": param, "collision_rate": float(c.mean()),
                     "arrival_rate": float(a.mean()), "success_rate": float((a & ~c).mean()),
                     "mixed_scene_share": float(((p > 0) & (p < 1)).mean())})
        print(rows[-1], flush=True)
    return rows


def blend(rung: str, checkpoint: str, episodes: int = 200) -> list[dict]:
    scenario, overrides = ladder.RUNGS[rung]
    policy = load_policy(checkpoint)
    rows = []
    for std in (0.0, 0.6):
        for a in ALPHAS:
            m = evaluate(Blend(policy, a, std), scenario, episodes, seed=EVAL_SEED_BASE,
                         num_envs=min(100, episodes), **overrides)
            rows.append({"alpha": a, "noise_std": std, **{k: m[k] for k in (
                "success_rate", "collision_rate", "arrival_rate", "avg_reward")}})
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("probe", choices=["contrast", "blend"])
    ap.add_argument("--rung", default="one-box", choices=list(ladder.RUNGS))
    ap.add_argument("--checkpoint", help="the plateau policy (blend)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args()
    if args.probe == "blend" and not args.checkpoint:
        ap.error("blend needs --checkpoint")
    rows = contrast(args.rung, args.episodes) if args.probe == "contrast" else blend(args.rung, args.checkpoint,
                                                                                      args.episodes)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
