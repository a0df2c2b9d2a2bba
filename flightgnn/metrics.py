"""The paper's four metrics with 95 % confidence intervals, and their table/JSON output (DESIGN §9).

Definitions (per UAV, pooled over episodes; E episodes of N UAVs):
- success_rate: fraction of UAVs that reached their target (d < d_min at least once) without any collision
  event in the episode;
- collision_rate: fraction of UAVs with at least one collision event;
- avg_collision_count: mean number of collision events per episode (summed over the episode's UAVs);
- avg_reward: mean per-UAV episode return.
`episode_success_rate` (every UAV of the episode succeeded) is reported as well.
Rates get Wilson intervals; means get normal-approximation intervals (1.96 standard errors).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from flightgnn.paths import write_atomic


METRIC_KEYS = ("success_rate", "collision_rate", "avg_reward", "avg_collision_count", "episodes")
_Z = 1.96


@dataclass
class EpisodeStats:
    """Per-UAV totals of finished episodes, (E, N) each: the inputs of the paper's four metrics."""

    returns: np.ndarray
    collisions: np.ndarray  # collision events
    arrived: np.ndarray  # reached d < d_min at least once
    scene_seeds: np.ndarray  # (E,)


def concat_stats(stats: Iterable[EpisodeStats]) -> EpisodeStats:
    stats = list(stats)
    return EpisodeStats(*(np.concatenate([getattr(s, f) for s in stats]) for f in
                          ("returns", "collisions", "arrived", "scene_seeds")))


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + _Z**2 / trials
    centre = (p + _Z**2 / (2 * trials)) / denom
    half = _Z * np.sqrt(p * (1 - p) / trials + _Z**2 / (4 * trials**2)) / denom
    return (float(max(0.0, centre - half)), float(min(1.0, centre + half)))


def mean_interval(values: np.ndarray) -> tuple[float, float]:
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        m = float(values.mean()) if len(values) else 0.0
        return (m, m)
    half = _Z * values.std(ddof=1) / np.sqrt(len(values))
    return (float(values.mean() - half), float(values.mean() + half))


def summarize(stats: EpisodeStats) -> dict:
    """The metrics dict of DESIGN §9 (plus intervals) from finished episodes."""
    collided = stats.collisions > 0
    success = stats.arrived & ~collided
    uavs = success.size
    per_episode_collisions = stats.collisions.sum(axis=1)
    return {
        "success_rate": float(success.mean()) if uavs else 0.0,
        "success_rate_ci95": wilson_interval(int(success.sum()), uavs),
        "collision_rate": float(collided.mean()) if uavs else 0.0,
        "collision_rate_ci95": wilson_interval(int(collided.sum()), uavs),
        "avg_reward": float(stats.returns.mean()) if uavs else 0.0,
        "avg_reward_ci95": mean_interval(stats.returns.mean(axis=1)),
        "avg_collision_count": float(per_episode_collisions.mean()) if uavs else 0.0,
        "avg_collision_count_ci95": mean_interval(per_episode_collisions),
        "episode_success_rate": float(success.all(axis=1).mean()) if uavs else 0.0,
        "arrival_rate": float(stats.arrived.mean()) if uavs else 0.0,
        "episodes": int(len(stats.returns)),
        "uavs_per_episode": int(stats.returns.shape[1]) if stats.returns.ndim == 2 else 0,
    }



def outcome_counts(stats: EpisodeStats) -> dict:
    """What a probe compares between two ways of flying the same scenes: success and collision rates, the mean
    reward, and the UAV-flights flown, not arrived (without a collision) and collided."""
    m = summarize(stats)
    arrived, collided = stats.arrived, stats.collisions > 0
    return {"success_rate": m["success_rate"], "collision_rate": m["collision_rate"], "avg_reward": m["avg_reward"],
            "uav_flights": int(arrived.size), "not_arrived": int((~arrived & ~collided).sum()),
            "collided": int(collided.sum())}

SMALL_SAMPLE_EPISODES = 10  # below this many episodes a rate is also shown as k/n


def _rate_cell(m: Mapping, key: str) -> str:
    """"72.0% [58.3, 82.5]" (the Wilson interval as the JSON holds it); "5/5 = 100.0% [56.6, 100.0]" for
    fewer than SMALL_SAMPLE_EPISODES episodes, where the counts say more than the percentage."""
    lo, hi = m[f"{key}_ci95"]
    cell = f"{100 * m[key]:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"
    n = m["episodes"] * m["uavs_per_episode"]
    if 0 < m["episodes"] < SMALL_SAMPLE_EPISODES and n:
        cell = f"{round(m[key] * n)}/{n} = {cell}"
    return cell


def _mean_cell(m: Mapping, key: str, digits: int) -> str:
    """"189.2 [180.3, 198.1]"; one episode has no interval (the JSON's zero-width one is not shown)."""
    lo, hi = m[f"{key}_ci95"]
    interval = f"[{lo:.{digits}f}, {hi:.{digits}f}]" if m["episodes"] > 1 else "[n/a]"
    return f"{m[key]:.{digits}f} {interval}"


_WIDTHS = (28, 28, 24, 21, 8)  # success, collision rate, avg reward, avg coll. count, episodes
NAME_WIDTH = 24


def table_header(name_width: int = NAME_WIDTH) -> str:
    """The two header lines of `format_table` (for printing rows as they come)."""
    titles = ("success", "collision rate", "avg reward", "avg coll. count", "episodes")
    header = " ".join([f"{'[95% CI]':{name_width}s}", *(f"{t:>{w}s}" for t, w in zip(titles, _WIDTHS))])
    return header + "\n" + "-" * len(header)


def table_row(name: str, m: Mapping, name_width: int = NAME_WIDTH) -> str:
    """One row of `format_table`: the paper's four metrics of one metrics dict, with their intervals."""
    cells = (_rate_cell(m, "success_rate"), _rate_cell(m, "collision_rate"), _mean_cell(m, "avg_reward", 1),
             _mean_cell(m, "avg_collision_count", 3), str(m["episodes"]))
    return " ".join([f"{name:{name_width}s}", *(f"{c:>{w}s}" for c, w in zip(cells, _WIDTHS))])


def format_table(rows: Mapping[str, Mapping]) -> str:
    """A plain-text table, one row per named metrics dict; intervals are the 95 % ones the JSON holds."""
    width = max([NAME_WIDTH, *map(len, rows)])
    return "\n".join([table_header(width), *(table_row(name, m, width) for name, m in rows.items())])


def title_metrics(m: Mapping) -> str:
    """"success 4/5, collision rate 1/5, avg coll. count 3.0": a flight's metrics in the table's words, for the
    title of its picture (counts over all UAVs of all its episodes)."""
    n = m["episodes"] * m["uavs_per_episode"]
    return (f"success {round(m['success_rate'] * n)}/{n}, collision rate {round(m['collision_rate'] * n)}/{n}, "
            f"avg coll. count {m['avg_collision_count']:.1f}")


def write_json(path: str | Path, obj: Mapping) -> Path:
    """Write JSON atomically (`flightgnn.paths.write_atomic`), creating missing folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")
