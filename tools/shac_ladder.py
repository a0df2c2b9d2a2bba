"""Train the EC actor by SHAC in the differentiable model (`flightgnn.shac`) on a ladder rung, then fly it in
MuJoCo on the rung's evaluation seeds (1,000,000 + k): does the reward's own gradient, through the exact
dynamics, learn the avoidance that PPO's sampled returns do not?

    python tools/shac_ladder.py --rung one-uav-easy --steps 1M --out runs/shac/one-uav-easy \\
        --json results/experiments/shac/one-uav-easy__1M.json
    python tools/shac_ladder.py --rung one-uav-easy --steps 1M --set contacts=false --out runs/shac/passable

--set NAME=VALUE changes a `ShacConfig` field (VALUE read as JSON: 50, 0.1, false). The network is the
ladder's `encoder` variant's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ladder import ENCODER, RUNGS  # noqa: E402

from flightgnn import shac  # noqa: E402
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes  # noqa: E402
from flightgnn.metrics import summarize, write_json  # noqa: E402
from flightgnn.policy import load_policy  # noqa: E402
from flightgnn.train import parse_steps  # noqa: E402


def _fields(items: list[str]) -> dict:
    names = {f.name for f in dataclasses.fields(shac.ShacConfig)} - {"scenario", "scenario_overrides", "total_steps"}
    out = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in names or not value:
            raise SystemExit(f"--set {item!r}: expected NAME=VALUE with NAME one of {sorted(names)}")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            raise SystemExit(f"--set {item!r}: {value!r} is not a JSON value (e.g. 50, 0.1, false)") from None
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rung", default="one-uav-easy", choices=sorted(RUNGS))
    p.add_argument("--steps", default="1M", help="environment steps flown in the model (e.g. 1M, 500k)")
    p.add_argument("--set", nargs="*", default=[], help="NAME=VALUE: a ShacConfig field")
    p.add_argument("--out", type=Path, required=True, help="run folder (final.pt, progress.csv)")
    p.add_argument("--episodes", type=int, default=200, help="evaluation episodes in MuJoCo")
    p.add_argument("--json", type=Path, help="write the configuration, the training time and the evaluation")
    args = p.parse_args(argv)
    scenario, overrides = RUNGS[args.rung]
    cfg = shac.ShacConfig(**{"model": ENCODER, **_fields(args.set)}, scenario=scenario,
                          scenario_overrides=overrides, total_steps=parse_steps(args.steps))
    start = time.perf_counter()
    last = shac.train(cfg, args.out)
    train_s = time.perf_counter() - start
    stats, _ = run_episodes(load_policy(args.out / "final.pt"), scenario, args.episodes, seed=EVAL_SEED_BASE,
                            num_envs=min(50, args.episodes), **overrides)
    result = {"rung": args.rung, "config": dataclasses.asdict(cfg), "train_s": round(train_s, 1),
              "last_training_batch": last, "metrics": summarize(stats)}
    m = result["metrics"]
    print(f"{args.rung}: success {m['success_rate']:.3f} collisions {m['collision_rate']:.3f} arrival "
          f"{m['arrival_rate']:.3f} reward {m['avg_reward']:.1f} ({train_s / 60:.1f} min of training)")
    if args.json:
        write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
