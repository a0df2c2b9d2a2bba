"""Fly the reactive controller with other parameters: one line of success / collisions / reward per setting.

Used to tune `flightgnn.reactive.ARDUCOPTER` for ArduCopter's response, on training seeds (5000 + k) so
that the evaluation seeds (1,000,000 + k) stay unseen:

    python tools/tune_reactive.py --grid velocity_gain_1_s=0.3,0.6 reaction_s=0.75,1.0 \
        v_max_m_s=1.25,1.5 margin_m=0.12,0.2 --set a_brake_m_s2=1.0 --episodes 100

and to ask whether flying clear of the boxes can also be flying fast (does a collision-free controller earn
more of Table 1's reward than the learners that trade collisions for speed?), on a ladder rung too:

    python tools/tune_reactive.py --vehicle-model ideal --scenario easy --num-uavs 1 --seed 1000000 \
        --episodes 200 --grid v_max_m_s=1.75,2.25,3.25 a_brake_m_s2=1.5,2.5 --json results/controllers/fast_reactive.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

from flightgnn.evaluate import run_episodes
from flightgnn.metrics import summarize, write_json
from flightgnn.reactive import ReactiveConfig, ReactiveController


def _assignments(items: list[str]) -> dict[str, list[float]]:
    out = {}
    for item in items:
        name, _, values = item.partition("=")
        if name not in ReactiveConfig.__dataclass_fields__ or not values:
            raise SystemExit(f"{item!r}: expected NAME=V1,V2,... with NAME a ReactiveConfig field")
        out[name] = [float(v) for v in values.split(",")]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", nargs="*", default=[], help="NAME=V1,V2,...: every combination is flown")
    p.add_argument("--set", nargs="*", default=[], help="NAME=V: fixed for every setting")
    p.add_argument("--scenario", default="hard")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=5000, help="first scene seed (default: training seeds)")
    p.add_argument("--vehicle-model", default="arducopter", choices=("ideal", "arducopter"))
    p.add_argument("--num-uavs", type=int, help="UAVs per scene (default: the scenario's)")
    p.add_argument("--json", type=Path, help="write every setting's metrics, keyed by the setting")
    args = p.parse_args(argv)
    world = {} if args.num_uavs is None else {"num_uavs": args.num_uavs}
    results = {}
    grid, fixed = _assignments(args.grid), {k: v[0] for k, v in _assignments(args.set).items()}
    for values in itertools.product(*grid.values()):
        setting = {**fixed, **dict(zip(grid, values))}
        start = time.perf_counter()
        stats, _ = run_episodes(ReactiveController(ReactiveConfig(**setting)), args.scenario, args.episodes,
                                seed=args.seed, num_envs=min(args.episodes, 50), vehicle_model=args.vehicle_model,
                                **world)
        m = summarize(stats)
        results[json.dumps(setting)] = {"setting": setting, **m}
        print(f"success {m['success_rate']:.4f} collisions {m['collision_rate']:.4f} reward {m['avg_reward']:.1f} "
              f"({time.perf_counter() - start:.0f} s) {json.dumps(setting)}", flush=True)
    if args.json:
        write_json(args.json, {"scenario": args.scenario, "num_uavs": args.num_uavs, "seed": args.seed,
                               "episodes": args.episodes, "vehicle_model": args.vehicle_model, "settings": results})


if __name__ == "__main__":
    main()
