"""Do two policies fail on the same UAV-flights? And does averaging students' actions help? (issue 11,
diagnostics)

Flies every policy given (a checkpoint path, or the name of a controller of `flightgnn.controllers`) on the
same hard scenes and records, per UAV-flight, whether it failed (did not arrive, or collided). It reports each
policy's outcome counts, for every pair the UAV-flights both fail and either fails, and how many UAV-flights
fail under exactly k of the policies. With `--mean` it also flies the ensemble whose action is the mean of
the checkpoints' actions (each keeping its own recurrent state).

Failures that are mostly disjoint between policies of one training line are outcomes of chaotic flights
rather than of states a policy cannot handle: the gap between such policies is then noise of the scenes drawn.

    python tools/failure_overlap.py models/policies/ec_informappo_distilled.pt reactive \
        runs/push8/distilled.pt --mean --episodes 1000 --json results/experiments/failure_overlap.json

Scenes of the validation range by default (seeds 5000 + k), so that the evaluation seeds stay untouched.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import torch

from flightgnn.checkpoint import CheckpointError
from flightgnn.cli import check_paths
from flightgnn.config import ConfigError, load_scenario
from flightgnn.controllers import CONTROLLERS, PRIVILEGED, get_controller
from flightgnn.evaluate import run_episodes
from flightgnn.metrics import EpisodeStats, outcome_counts, write_json
from flightgnn.policy import load_policy


class MeanAction:
    """The mean of several policies' actions (B, N, 3); each member keeps its own state."""

    def __init__(self, members: list):
        self.members = members

    def reset(self, num_envs: int | None = None) -> None:
        for m in self.members:
            if hasattr(m, "reset"):
                m.reset(num_envs)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.mean([m(obs) for m in self.members], axis=0)


def make_policy(name: str):
    """A controller by name, else a checkpoint path."""
    if name in CONTROLLERS:
        if name in PRIVILEGED:
            raise SystemExit(f"{name}: a privileged controller reads the scene; give observation-only policies")
        return get_controller(name)
    if not Path(name).is_file():
        raise SystemExit(f"{name}: neither a controller ({', '.join(CONTROLLERS)}) nor a checkpoint file")
    try:
        policy = load_policy(name)
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    if (policy.meta.get("train_config") or {}).get("action_repeat", 1) > 1:
        raise SystemExit(f"{name} was trained with action_repeat > 1; this probe flies every step")
    return policy


def failed(stats: EpisodeStats) -> np.ndarray:
    """(E, N) True where the UAV-flight did not succeed (not arrived, or any collision)."""
    return ~(stats.arrived & (stats.collisions == 0))


def overlap(failures: dict[str, np.ndarray]) -> dict:
    """Pairwise both/either counts and the histogram of how many policies fail each UAV-flight."""
    pairs = [{"a": a, "b": b, "both_fail": int((failures[a] & failures[b]).sum()),
              "either_fails": int((failures[a] | failures[b]).sum())}
             for a, b in itertools.combinations(failures, 2)]
    k = np.stack(list(failures.values())).sum(axis=0).ravel()
    return {"pairs": pairs, "uav_flights_failed_by_k": np.bincount(k, minlength=len(failures) + 1).tolist()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="checkpoint paths or controller names")
    ap.add_argument("--mean", action="store_true", help="also fly the mean action of the checkpoints given")
    ap.add_argument("--scenario", default="hard")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=5000, help="first scene seed (default: the validation range)")
    ap.add_argument("--num-envs", type=int, default=100)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if len(set(args.policies)) != len(args.policies):
        raise SystemExit("a policy is given twice")
    if args.episodes < 1 or args.num_envs < 1:
        raise SystemExit(f"--episodes and --num-envs must be >= 1, got {args.episodes} and {args.num_envs}")
    try:
        load_scenario(args.scenario)
        check_paths(args, write_parents=["json"])
    except (ConfigError, ValueError) as e:
        raise SystemExit(str(e)) from None
    checkpoints = [n for n in args.policies if n not in CONTROLLERS]
    if args.mean and len(checkpoints) < 2:
        raise SystemExit("--mean needs at least two checkpoints")
    policies = {name: make_policy(name) for name in args.policies}  # every bad name fails before any flight
    torch.set_num_threads(2)

    def fly(policy) -> EpisodeStats:
        return run_episodes(policy, args.scenario, args.episodes, seed=args.seed, num_envs=args.num_envs)[0]

    results, failures = {}, {}
    for name, policy in policies.items():
        stats = fly(policy)
        results[name], failures[name] = outcome_counts(stats), failed(stats)
        print(f"{name}: {results[name]}", flush=True)
    report = {"scenario": args.scenario, "episodes": args.episodes, "first_seed": args.seed,
              "policies": results, **overlap(failures)}
    if args.mean:
        report["mean_of"] = checkpoints
        report["mean"] = outcome_counts(fly(MeanAction([policies[c] for c in checkpoints])))
        print(f"mean of {len(checkpoints)}: {report['mean']}", flush=True)
    for p in report["pairs"]:
        print(f"{p['a']} / {p['b']}: both fail {p['both_fail']}, either fails {p['either_fails']}")
    print("UAV-flights failed by exactly k policies:", report["uav_flights_failed_by_k"])
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
