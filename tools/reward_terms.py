"""Where each policy's Table 1 reward comes from: the weighted reward terms per UAV-flight, summed over the
episode, and the discounted return from the start, flown on the same evaluation scenes.

The question it answers: does the reward (DESIGN §4, fixed) rank a policy that avoids every box above one
that arrives sooner and collides now and then? A learner maximises the discounted return, so where a
colliding policy's return is as high as a collision-free one's, reward maximisation alone does not remove
the collisions.

    python tools/reward_terms.py reactive greedy results/experiments/rmatd3_easy_graph_4000k/policy_4000k.pt \
        --scenario easy --episodes 200 --json results/experiments/reward_terms_easy_200.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from flightgnn.checkpoint import CheckpointError
from flightgnn.config import ConfigError, load_scenario, load_world
from flightgnn.controllers import CONTROLLERS, get_controller
from flightgnn.env import BatchedEnv
from flightgnn.evaluate import EVAL_SEED_BASE
from flightgnn.metrics import write_json
from flightgnn.policy import load_policy
from flightgnn.reward import TERMS


def make_policy(name: str):
    """A controller by name (privileged ones included: this probe only reads rewards), else a checkpoint path."""
    if name in CONTROLLERS:
        return get_controller(name)
    if not Path(name).is_file():
        raise SystemExit(f"{name}: neither a controller ({', '.join(CONTROLLERS)}) nor a checkpoint file")
    try:
        return load_policy(name)
    except CheckpointError as e:
        raise SystemExit(str(e)) from None


def reward_breakdown(policy, scenario: str, episodes: int, seed: int = EVAL_SEED_BASE, gamma: float = 0.99,
                     num_envs: int = 50) -> dict:
    """Means per UAV-flight over `episodes` seeded episodes: each weighted term's episode sum, the reward,
    the return discounted by `gamma` from the first step, and the success / collision / arrival rates."""
    weights = load_world().reward.weights
    num_envs = min(num_envs, episodes)
    terms: dict[str, list[np.ndarray]] = {k: [] for k in TERMS}
    returns, discounted, collided, arrived = [], [], [], []
    with BatchedEnv(scenario, num_envs=num_envs) as env:
        if hasattr(policy, "bind"):
            policy.bind(env)
        obs = env.reset(seed=seed)
        flown = 0
        while flown < episodes:
            if hasattr(policy, "reset"):
                policy.reset(num_envs)
            sums = {k: np.zeros((num_envs, env.num_uavs)) for k in TERMS}
            ret, disc, t = np.zeros((num_envs, env.num_uavs)), np.zeros((num_envs, env.num_uavs)), 0
            done = np.zeros(num_envs, bool)
            while not done.all():
                obs, reward, done, info = env.step(policy(obs))
                for k in TERMS:
                    sums[k] += getattr(weights, k) * info.reward_terms[k]  # (B, N)
                ret += reward
                disc += gamma ** t * reward
                t += 1
            for k in TERMS:
                terms[k].append(sums[k])
            returns.append(ret), discounted.append(disc)
            collided.append(info.episodes.collisions > 0), arrived.append(info.episodes.arrived)
            flown += num_envs
    keep = slice(0, episodes)
    cat = lambda xs: np.concatenate(xs)[keep]  # noqa: E731  (E, N)
    hit, got = cat(collided), cat(arrived)
    return {"scenario": scenario, "episodes": episodes, "first_seed": seed, "gamma": gamma,
            "terms": {k: float(cat(v).mean()) for k, v in terms.items()},
            "reward": float(cat(returns).mean()), "discounted_return": float(cat(discounted).mean()),
            "success_rate": float((got & ~hit).mean()), "collision_rate": float(hit.mean()),
            "arrival_rate": float(got.mean())}


def table(rows: dict[str, dict]) -> str:
    head = ["policy", "success", "collisions", *TERMS, "reward", "discounted"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        cells = [Path(name).name, f"{100 * r['success_rate']:.1f} %", f"{100 * r['collision_rate']:.1f} %",
                 *(f"{r['terms'][k]:.1f}" for k in TERMS), f"{r['reward']:.1f}", f"{r['discounted_return']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="controller names or checkpoint paths")
    ap.add_argument("--scenario", default="easy")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_BASE, help="first scene seed (default: the evaluation seeds)")
    ap.add_argument("--gamma", type=float, default=0.99, help="discount of the return (the trainers': 0.99)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if not 0.0 < args.gamma <= 1.0:
        ap.error(f"--gamma must be in (0, 1], got {args.gamma}")
    try:
        load_scenario(args.scenario)
    except (ConfigError, FileNotFoundError) as e:
        ap.error(f"--scenario: {e}")
    policies = {name: make_policy(name) for name in args.policies}  # every name checked before any flight
    rows = {name: reward_breakdown(p, args.scenario, args.episodes, args.seed, args.gamma) for name, p in policies.items()}
    print(table(rows))
    if args.json is not None:
        cmd = " ".join(sys.argv[1:] if argv is None else argv)
        write_json(args.json, {"rows": rows, "command": f"python tools/reward_terms.py {cmd}"})


if __name__ == "__main__":
    main()
