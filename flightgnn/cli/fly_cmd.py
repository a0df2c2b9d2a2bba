"""`flightgnn fly`: fly a scripted controller (or a checkpoint) over seeded episodes, print the metrics."""

from __future__ import annotations

import argparse
from pathlib import Path

from flightgnn.cli import check_paths
from flightgnn.config import SCENARIOS
from flightgnn.controllers import CONTROLLERS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="easy", help=f"one of {list(SCENARIOS)} or a scenario .toml")
    p.add_argument("--controller", default="greedy", choices=CONTROLLERS,
                   help="scripted controller to fly (default: %(default)s); reactive reads the observation only, "
                        "planner and reactive-guided read the scene (privileged)")
    p.add_argument("--checkpoint", type=Path, help="fly a trained policy instead of the controller")
    p.add_argument("--episodes", type=int, default=20, help="seeded episodes to fly (default: %(default)s)")
    p.add_argument("--seed", type=int, default=None, help="first scene seed (default: the evaluation seeds)")
    p.add_argument("--backend", default="mujoco", choices=("mujoco", "pybullet"), help="physics backend")
    p.add_argument("--num-envs", type=int, default=50, help="scenes stepped together")
    p.add_argument("--vehicle-model", default="ideal", choices=("ideal", "arducopter"),
                   help="ideal: the trained point mass; arducopter: through the fitted ArduCopter GUIDED response")
    p.add_argument("--json", type=Path, help="write the metrics as JSON")


def make_policy(controller: str, checkpoint: Path | None):
    """(policy callable, its name) for a controller name or a checkpoint file."""
    if checkpoint is not None:
        from flightgnn.policy import load_policy

        return load_policy(checkpoint), checkpoint.stem
    from flightgnn.controllers import get_controller

    return get_controller(controller), controller


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["checkpoint"], write=["json"])
    from flightgnn.evaluate import EVAL_SEED_BASE, evaluate
    from flightgnn.metrics import format_table, write_json

    policy, name = make_policy(args.controller, args.checkpoint)
    seed = EVAL_SEED_BASE if args.seed is None else args.seed
    metrics = evaluate(policy, args.scenario, args.episodes, seed=seed, num_envs=args.num_envs,
                       backend=args.backend, progress=True, vehicle_model=args.vehicle_model)
    metrics.update(policy=name, scenario=str(args.scenario), backend=args.backend, first_seed=seed,
                   vehicle_model=args.vehicle_model)
    print(format_table({f"{name} / {args.scenario}": metrics}))
    if args.json:
        write_json(args.json, metrics)
        print(f"wrote {args.json}")
    return 0
