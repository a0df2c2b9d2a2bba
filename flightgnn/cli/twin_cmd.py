"""`flightgnn twin-check`: hold the PyBullet twin against MuJoCo (open loop, closed loop, contacts)."""

from __future__ import annotations

import argparse
from pathlib import Path

from flightgnn.cli import check_paths
from flightgnn.config import SCENARIOS
from flightgnn.controllers import CONTROLLERS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="hard", help=f"one of {list(SCENARIOS)} or a scenario .toml")
    p.add_argument("--episodes", type=int, default=200, help="closed-loop (and open-loop) episodes")
    p.add_argument("--open-loop-episodes", type=int, default=None, help="open-loop episodes (default: --episodes)")
    p.add_argument("--checkpoint", type=Path, help="fly a trained policy instead of the controller")
    p.add_argument("--controller", default="greedy", choices=CONTROLLERS, help="scripted controller to fly")
    p.add_argument("--seed", type=int, default=None, help="first scene seed (default: the evaluation seeds)")
    p.add_argument("--num-envs", type=int, default=50, help="scenes stepped together")
    p.add_argument("--contact-trials", type=int, default=100, help="head-on contacts per kind; 0 skips")
    p.add_argument("--json", type=Path, help="write the report as JSON (its folder must exist)")
    p.add_argument("--plot", type=Path,
                   help="write a PNG overlaying one episode from both simulators (its folder must exist)")


def make_policy(controller: str, checkpoint: Path | None):
    """(policy callable, its name): a checkpoint (imported lazily: torch) or a scripted controller."""
    if checkpoint is not None:
        from flightgnn.policy import load_policy

        return load_policy(checkpoint), checkpoint.stem
    from flightgnn.controllers import get_controller

    return get_controller(controller), controller


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["checkpoint"], write=["json", "plot"])
    from flightgnn.evaluate import EVAL_SEED_BASE
    from flightgnn.metrics import write_json
    from flightgnn.twin import format_report, twin_check

    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    policy, name = make_policy(args.controller, args.checkpoint)
    seed = EVAL_SEED_BASE if args.seed is None else args.seed
    report = twin_check(policy, name, str(args.scenario), args.episodes, seed=seed, num_envs=args.num_envs,
                        open_loop_episodes=args.open_loop_episodes, contact_trials=args.contact_trials,
                        plot=args.plot, progress=True)
    print(format_report(report))
    if args.plot:
        print(f"wrote {args.plot}")
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0
