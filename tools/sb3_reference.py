"""A reference learner from a well-kept library: Stable-Baselines3's PPO on a one-UAV ladder rung (issue 11).

Does a standard single-agent PPO (SB3's, MLP on the flat padded observation the MLP baselines read, the
usual MuJoCo recipe: VecNormalize on observations and rewards) learn to avoid boxes where this project's
MAPPO stalls at flying straight? Same world, reward, rung and evaluation seeds as tools/ladder.py.

    python tools/sb3_reference.py --rung one-uav-easy --steps 1M --json results/ladder/sb3-ppo__one-uav-easy__1000k.json

Needs the `reference` extra (`pip install -e ".[reference]"`: Stable-Baselines3); a diagnostic, not part of the package.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from flightgnn.env import BatchedEnv
from flightgnn.evaluate import evaluate
from flightgnn.metrics import write_json
from flightgnn.observation import flatten_observation
from flightgnn.train import parse_steps

import ladder  # tools/ladder.py: the rungs


class FlatRung(VecEnv):
    """BatchedEnv with one UAV as an SB3 VecEnv: flat observation, truncation marked for bootstrapping."""

    def __init__(self, rung: str, num_envs: int, seed: int):
        from gymnasium import spaces

        scenario, overrides = ladder.RUNGS[rung]
        self.env = BatchedEnv(scenario, num_envs=num_envs, scene_pool=256, pool_refresh=0.25, **overrides)
        if self.env.num_uavs != 1:
            raise ValueError(f"rung {rung!r} has {self.env.num_uavs} UAVs; this reference flies one")
        self.seed_ = seed
        obs = flatten_observation(self.env.reset(seed=seed))[:, 0]
        space = spaces.Box(-np.inf, np.inf, shape=obs.shape[1:], dtype=np.float32)
        super().__init__(num_envs, space, spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32))
        self._first = obs
        self.episodes: list[tuple[float, int, bool]] = []  # (return, collisions, arrived) of finished episodes

    def reset(self):
        return self._first

    def step_async(self, actions):
        self._actions = np.asarray(actions).reshape(self.num_envs, 1, 3)

    def step_wait(self):
        obs, reward, done, info = self.env.step(self._actions)
        flat = flatten_observation(obs)[:, 0]
        infos = [{} for _ in range(self.num_envs)]
        if info.final_observation is not None:
            final = flatten_observation(info.final_observation)[:, 0]
            for i in np.flatnonzero(done):
                infos[i] = {"terminal_observation": final[i], "TimeLimit.truncated": True}
            e = info.episodes
            self.episodes += list(zip(e.returns[:, 0], e.collisions[:, 0], e.arrived[:, 0]))
        return flat, reward[:, 0].astype(np.float32), done, infos

    def close(self):
        self.env.close()

    def get_attr(self, attr_name, indices=None):
        return [None] * self.num_envs

    def set_attr(self, attr_name, value, indices=None):
        pass

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs

    def seed(self, seed=None):
        return [None] * self.num_envs


class Deterministic:
    """The trained SB3 model as a numpy policy for flightgnn.evaluate (observations normalised as in training)."""

    def __init__(self, model: PPO, norm: VecNormalize):
        self.model, self.norm = model, norm

    def __call__(self, obs: dict) -> np.ndarray:
        flat = flatten_observation(obs)  # (B, N, F)
        x = self.norm.normalize_obs(flat.reshape(-1, flat.shape[-1]))
        action, _ = self.model.predict(x, deterministic=True)
        return np.clip(action, -1.0, 1.0).reshape(flat.shape[:-1] + (3,))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rung", default="one-uav-easy")
    ap.add_argument("--steps", default="1M")
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--n-steps", type=int, default=128, help="rollout length per env (batch = num_envs x n_steps)")
    ap.add_argument("--batch-size", type=int, default=512)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--ent-coef", type=float, default=0.0)
    ap.add_argument("--log-std-init", type=float, default=0.0, help="SB3's default 0 (std 1); this project's -0.5")
    ap.add_argument("--no-norm-reward", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    steps = parse_steps(args.steps)

    raw = FlatRung(args.rung, args.num_envs, args.seed)
    env = VecNormalize(raw, norm_obs=True, norm_reward=not args.no_norm_reward, gamma=0.99)
    width = [args.width, args.width]
    model = PPO("MlpPolicy", env, learning_rate=3e-4, n_steps=args.n_steps, batch_size=args.batch_size,
                n_epochs=args.epochs, gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=args.ent_coef,
                policy_kwargs={"net_arch": {"pi": width, "vf": width}, "log_std_init": args.log_std_init},
                seed=args.seed, verbose=0)
    curve, start, done = [], time.time(), 0
    chunk = args.num_envs * args.n_steps * 10
    while done < steps:
        model.learn(min(chunk, steps - done), reset_num_timesteps=False)
        done = model.num_timesteps
        last = raw.episodes[-200:]
        row = {"steps": done, "minutes": round((time.time() - start) / 60, 2),
               "train_success": float(np.mean([c == 0 and a for _, c, a in last])),
               "train_collision": float(np.mean([c > 0 for _, c, a in last])),
               "train_return": float(np.mean([r for r, _, _ in last]))}
        curve.append(row)
        print(json.dumps(row), flush=True)
    minutes = (time.time() - start) / 60
    scenario, overrides = ladder.RUNGS[args.rung]
    metrics = evaluate(Deterministic(model, env), scenario, args.episodes, **overrides)
    result = {"learner": "stable-baselines3 PPO (MlpPolicy, VecNormalize)", "rung": args.rung, "steps": done,
              "args": {k: str(v) for k, v in vars(args).items()}, "train_minutes": round(minutes, 1),
              "evaluation": metrics, "curve": curve}
    print(json.dumps({k: metrics[k] for k in metrics if "rate" in k or "success" in k}))
    if args.json:
        write_json(args.json, result)
    raw.close()


if __name__ == "__main__":
    main()
