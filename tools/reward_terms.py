"""Where each policy's Table 1 reward comes from: the weighted reward terms per UAV-flight, summed over the
episode, and the discounted return from the start, flown on the same evaluation scenes.

The question it answers: how far apart does the reward (DESIGN §4, fixed) put a policy that avoids every
box and one that arrives sooner and collides now and then, and which terms make up the difference? Each
mean comes with its standard error over UAV-flights.

    python tools/reward_terms.py reactive greedy results/experiments/rmatd3_easy_graph_4000k/policy_4000k.pt \
        --scenario easy --episodes 200 --json results/experiments/reward_terms/easy_200.json
    python tools/reward_terms.py results/experiments/rmatd3_one_uav_easy/graph_split_3000k_policy.pt \
        --scenario easy --num-uavs 1 --action-cap 1 0.8 --json results/experiments/reward_terms/speed_cap.json

`--action-cap C` flies each policy a second time with every UAV's action scaled into the ball |a| <= C: a
speed limit of 2 C m/s in any direction (the action box's diagonal allows 2 sqrt(3)). It asks whether a
learner's collisions come from its speed: if they do, the capped flights collide less. With `--near M` the cap
holds only for a UAV whose nearest observed box, wall or UAV is closer than M metres (surface to surface):
fast where free, slow near things, which asks how much of the reward a policy could keep while colliding less.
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
from flightgnn.reactive import obstacle_points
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


class Capped:
    """`policy` with each UAV's action scaled into the ball |a| <= cap — everywhere, or with `near_m` only for
    UAVs whose nearest observed box, wall or UAV is closer than that (surface to surface); reset/bind passed
    through."""

    def __init__(self, policy, cap: float, near_m: float | None = None):
        self.policy, self.cap, self.near_m = policy, cap, near_m
        self.radius_m = load_world().uav.radius_m

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action = np.asarray(self.policy(obs))  # (B, N, 3)
        norm = np.linalg.norm(action, axis=-1, keepdims=True)
        capped = action * np.minimum(1.0, self.cap / np.maximum(norm, 1e-12))
        if self.near_m is None:
            return capped
        clearance = obstacle_points(obs, self.radius_m)[1].min(-1)  # (B, N), inf with nothing solid in view
        return np.where((clearance < self.near_m)[..., None], capped, action)

    def __getattr__(self, name: str):  # only for what the instance lacks: the wrapped policy's reset, bind
        if name == "policy" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.policy, name)


def reward_breakdown(policy, scenario: str, episodes: int, seed: int = EVAL_SEED_BASE, gamma: float = 0.99,
                     num_envs: int = 50, **env_kwargs) -> dict:
    """Means per UAV-flight over `episodes` seeded episodes: each weighted term's episode sum, the reward,
    the return discounted by `gamma` from the first step (each with its standard error), and the success /
    collision / arrival rates."""
    num_envs = min(num_envs, episodes)
    terms: dict[str, list[np.ndarray]] = {k: [] for k in TERMS}
    returns, discounted, collided, arrived = [], [], [], []
    with BatchedEnv(scenario, num_envs=num_envs, **env_kwargs) as env:
        weights = env.world.reward.weights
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
    sem = lambda x: float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan")  # noqa: E731
    hit, got, ret, disc = cat(collided), cat(arrived), cat(returns), cat(discounted)
    return {"scenario": scenario, "episodes": episodes, "first_seed": seed, "gamma": gamma,
            "terms": {k: float(cat(v).mean()) for k, v in terms.items()},
            "terms_sem": {k: sem(cat(v)) for k, v in terms.items()},
            "reward": float(ret.mean()), "reward_sem": sem(ret),
            "discounted_return": float(disc.mean()), "discounted_return_sem": sem(disc),
            "success_rate": float((got & ~hit).mean()), "collision_rate": float(hit.mean()),
            "arrival_rate": float(got.mean()), "uav_flights": int(hit.size), "env_overrides": env_kwargs}


def table(rows: dict[str, dict]) -> str:
    head = ["policy", "success", "collisions", *TERMS, "reward ± s.e.", "discounted ± s.e."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        cells = [name, f"{100 * r['success_rate']:.1f} %", f"{100 * r['collision_rate']:.1f} %",
                 *(f"{r['terms'][k]:.1f}" for k in TERMS), f"{r['reward']:.1f} ± {r['reward_sem']:.1f}",
                 f"{r['discounted_return']:.1f} ± {r['discounted_return_sem']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="controller names or checkpoint paths")
    ap.add_argument("--scenario", default="easy")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_BASE, help="first scene seed (default: the evaluation seeds)")
    ap.add_argument("--gamma", type=float, default=0.99, help="discount of the return (the trainers': 0.99)")
    ap.add_argument("--num-uavs", type=int, default=None, help="UAVs per scene (default: the scenario's)")
    ap.add_argument("--action-cap", type=float, nargs="+", default=[], metavar="C",
                    help="also fly each policy with its actions scaled into the ball |a| <= C")
    ap.add_argument("--near", type=float, default=None, metavar="M",
                    help="the cap only within M metres of the nearest observed box, wall or UAV")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.num_uavs is not None and args.num_uavs < 1:
        ap.error(f"--num-uavs must be >= 1, got {args.num_uavs}")
    if any(not 0.0 < c <= 3 ** 0.5 for c in args.action_cap):
        ap.error(f"--action-cap must be in (0, sqrt(3)] (the action box's diagonal), got {args.action_cap}")
    if args.near is not None and (args.near <= 0 or not args.action_cap):
        ap.error(f"--near needs an --action-cap and a distance > 0, got {args.near}")
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if not 0.0 < args.gamma <= 1.0:
        ap.error(f"--gamma must be in (0, 1], got {args.gamma}")
    try:
        load_scenario(args.scenario)
    except (ConfigError, FileNotFoundError) as e:
        ap.error(f"--scenario: {e}")
    policies = {name: make_policy(name) for name in args.policies}  # every name checked before any flight
    where = "" if args.near is None else f" within {args.near:g} m"
    policies.update({f"{name}, a capped at {c:g}{where}": Capped(p, c, args.near) for name, p in list(policies.items())
                     for c in sorted(set(args.action_cap), reverse=True)})
    env_kwargs = {} if args.num_uavs is None else {"num_uavs": args.num_uavs}
    rows = {name: reward_breakdown(p, args.scenario, args.episodes, args.seed, args.gamma, **env_kwargs)
            for name, p in policies.items()}
    print(table(rows))
    if args.json is not None:
        cmd = " ".join(sys.argv[1:] if argv is None else argv)
        write_json(args.json, {"rows": rows, "command": f"python tools/reward_terms.py {cmd}"})


if __name__ == "__main__":
    main()
