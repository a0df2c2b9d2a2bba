"""Run a policy over seeded episodes on the batched environment and score it (DESIGN §9 metrics).

A policy is any callable `obs dict (B, N, ...) -> actions (B, N, 3)`; if it has a `reset(num_envs)`
method (recurrent policies, controllers with memory), that is called at the start of every batch of
episodes; if it has a `bind(env)` method (privileged controllers that read the scene), that is called once
with the `BatchedEnv` it will fly. Episode k of an evaluation that
starts at `seed` flies the scene generated with seed `seed + k`; evaluation seeds start at
EVAL_SEED_BASE so they never meet the training scene seeds (which count up from 0).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from flightgnn.env import BatchedEnv
from flightgnn.metrics import EpisodeStats, concat_stats, summarize

EVAL_SEED_BASE = 1_000_000
Policy = Callable[[dict[str, np.ndarray]], np.ndarray]


def run_episodes(policy: Policy, scenario: str = "hard", episodes: int = 100, *, seed: int = EVAL_SEED_BASE,
                 num_envs: int = 50, backend: str = "mujoco", record_positions: bool = False,
                 progress: bool = False, **env_kwargs) -> tuple[EpisodeStats, np.ndarray | None]:
    """Fly `episodes` episodes; returns their stats (seed order) and, optionally, positions (E, T+1, N, 3)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    num_envs = min(num_envs, episodes)
    finished: list[EpisodeStats] = []
    tracks: list[np.ndarray] = []
    with BatchedEnv(scenario, num_envs=num_envs, backend=backend, **env_kwargs) as env:
        if hasattr(policy, "bind"):
            policy.bind(env)
        bar = _progress(episodes, progress)
        obs = env.reset(seed=seed)
        while sum(len(s.returns) for s in finished) < episodes:
            if hasattr(policy, "reset"):
                policy.reset(num_envs)
            track = [env.pos.copy()] if record_positions else None
            done = np.zeros(num_envs, bool)
            while not done.all():
                obs, _, done, info = env.step(policy(obs))
                if record_positions:
                    track.append(info.positions_m)
            finished.append(info.episodes)
            if record_positions:
                tracks.append(np.stack(track, axis=1))
            if bar is not None:
                bar.update(len(info.episodes.returns))
        if bar is not None:
            bar.close()
    stats = concat_stats(finished)
    keep = slice(0, episodes)
    stats = EpisodeStats(stats.returns[keep], stats.collisions[keep], stats.arrived[keep], stats.scene_seeds[keep])
    positions = np.concatenate(tracks)[keep] if record_positions else None
    return stats, positions


def evaluate(policy: Policy, scenario: str = "hard", episodes: int = 100, **kwargs) -> dict:
    """The metrics dict (DESIGN §9) of `policy` over `episodes` seeded episodes."""
    stats, _ = run_episodes(policy, scenario, episodes, **kwargs)
    return summarize(stats)


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="ep", desc="episodes")
