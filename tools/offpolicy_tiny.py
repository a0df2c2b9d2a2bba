"""Train RMADDPG / RMATD3 on the tiny task (one UAV, no boxes) with hyper-parameter overrides, print the
training curve per logged round and then fly the final policy deterministically on fixed evaluation seeds
(`closest_approach`): the quick loop for debugging the off-policy baselines, and the learning test's task.

    python tools/offpolicy_tiny.py rmatd3                                  # the learning test's settings
    python tools/offpolicy_tiny.py rmatd3 n_step=5 explore_noise=0.3 total_steps=100_000

Any OffPolicyHyper or run field can be overridden as name=value (Python literals). About 3 minutes on one
core for the default 32k steps. Writes its run folder to --out (default: a new temporary folder).
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from flightgnn import offpolicy as op
from flightgnn.evaluate import run_episodes
from flightgnn.metrics import summarize
from flightgnn.policy import load_policy
from flightgnn.train import Stage

TINY = {"num_uavs": 1, "num_obstacles": 0}
TEST_SETTINGS = dict(total_steps=32_000, num_envs=16, scene_pool=64, pool_refresh=0.1, checkpoint_every_steps=10**9,
                     scenario_overrides=TINY, warmup_steps=2_000, env_steps_per_update=4, threads=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("algo", choices=["rmaddpg", "rmatd3"])
    ap.add_argument("overrides", nargs="*", help="name=value")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    overrides = {}
    for item in args.overrides:
        name, sep, value = item.partition("=")
        if not sep:
            ap.error(f"override {item!r} is not name=value")
        overrides[name] = ast.literal_eval(value)
    cfg = op.load_offpolicy_config(args.algo, (Stage("easy"),), **{**TEST_SETTINGS, **overrides})
    out = args.out or tempfile.mkdtemp(prefix=f"offpolicy_tiny_{args.algo}_")
    t0 = time.perf_counter()
    op.train(cfg, out, progress=False, tensorboard=False, log=lambda s: None)
    with open(f"{out}/progress.csv") as f:
        rows = list(csv.DictReader(f))
    print(json.dumps({"algo": args.algo, "overrides": overrides, "out": out,
                      "wall_s": round(time.perf_counter() - t0, 1), "steps": [int(r["step"]) for r in rows],
                      "ep_reward": [number(r["ep_reward"], 1) for r in rows],
                      "success_rate": [number(r["success_rate"], 3) for r in rows],
                      "collision_rate": [number(r["collision_rate"], 3) for r in rows],
                      "q_mean": [number(r["q_mean"], 1) for r in rows],
                      "final_policy": closest_approach(Path(out) / "final.pt")}))


def closest_approach(checkpoint: str | Path, episodes: int = 16) -> dict:
    """Fly a checkpoint deterministically on the tiny task (the evaluation seeds, one round of `episodes`
    scenes): success and collision rates, and the medians over UAVs of the start distance to the target
    and of the closest approach to it (metres)."""
    policy = load_policy(checkpoint)
    dist = []  # per step (E, N): |p_target - p|, from the observation's ego target offset

    def fly(obs: dict[str, np.ndarray]) -> np.ndarray:
        dist.append(np.linalg.norm(obs["ego"][..., :3], axis=-1))
        return policy(obs)

    fly.reset = policy.reset
    stats, _ = run_episodes(fly, "easy", episodes, num_envs=episodes, **TINY)
    metrics, dist = summarize(stats), np.stack(dist)  # (T, E, N)
    return {"success_rate": metrics["success_rate"], "collision_rate": metrics["collision_rate"],
            "start_m": round(float(np.median(dist[0])), 3), "closest_m": round(float(np.median(dist.min(0))), 3)}


def number(text: str, digits: int) -> float | None:
    """A CSV cell as a rounded float; None for NaN (q_mean before the first update), so the JSON stays valid."""
    x = float(text)
    return None if math.isnan(x) else round(x, digits)


if __name__ == "__main__":
    main()
