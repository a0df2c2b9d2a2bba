"""Reward of the paper's Table 1 (DESIGN §4), one small function per term. Numpy, arrays (..., N).

R_i = w_a R_a + w_m R_m + w_o R_o + w_t R_t + w_w R_w + w_c R_c + w_s R_s. Each term is returned
unweighted so that it can be logged under its own name; `weighted_sum` applies the weights.
"""

from __future__ import annotations

import numpy as np

from flightgnn.config import ConfigError, RewardConfig

TERMS = ("arrival", "movement", "orientation", "time", "wait", "collision", "safety")
_SPEED_EPS_M_S = 1e-6


def arrival(dist_m: np.ndarray, arrived_before: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """+bonus the first time d < d_min."""
    return np.where((dist_m < cfg.d_min_m) & ~arrived_before, cfg.arrival_bonus, 0.0)


def movement(prev_dist_m: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
    """Progress towards the target: d_{t-1} - d_t (metres)."""
    return prev_dist_m - dist_m


def orientation(vel_m_s: np.ndarray, to_target_m: np.ndarray, dist_m: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """cos of the angle between velocity and the target direction; 0 when hovering or at the target."""
    speed = np.linalg.norm(vel_m_s, axis=-1)
    valid = (speed > _SPEED_EPS_M_S) & (dist_m >= cfg.d_min_m)
    cos = np.sum(vel_m_s * to_target_m, axis=-1) / np.maximum(speed * dist_m, 1e-12)
    return np.where(valid, cos, 0.0)


def time(dist_m: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """-penalty for every step away from the target."""
    return np.where(dist_m >= cfg.d_min_m, -cfg.time_penalty, 0.0)


def wait(dist_m: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """+bonus for every step at the target."""
    return np.where(dist_m < cfg.d_min_m, cfg.wait_bonus, 0.0)


def collision(events: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """-penalty per collision event (onset of contact) in this step."""
    return -cfg.collision_penalty * events


def safety(min_clearance_m: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """-max(0, (d_safe - c_min) / d_safe): a ramp from 0 at d_safe to -1 at contact, below -1 in penetration."""
    return -np.maximum(0.0, (cfg.d_safe_m - min_clearance_m) / cfg.d_safe_m)


def reward_terms(
    *,
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    target_m: np.ndarray,
    prev_dist_m: np.ndarray,
    arrived_before: np.ndarray,
    collision_events: np.ndarray,
    min_clearance_m: np.ndarray,
    cfg: RewardConfig,
) -> dict[str, np.ndarray]:
    """All seven unweighted terms for the state after a control step, each (..., N)."""
    to_target = target_m - pos_m
    dist = np.linalg.norm(to_target, axis=-1)
    return {
        "arrival": arrival(dist, arrived_before, cfg),
        "movement": movement(prev_dist_m, dist),
        "orientation": orientation(vel_m_s, to_target, dist, cfg),
        "time": time(dist, cfg),
        "wait": wait(dist, cfg),
        "collision": collision(collision_events, cfg),
        "safety": safety(min_clearance_m, cfg),
    }


def weighted_sum(terms: dict[str, np.ndarray], cfg: RewardConfig) -> np.ndarray:
    return sum(getattr(cfg.weights, name) * terms[name] for name in TERMS)


def grouped(reward: np.ndarray, terms: dict[str, np.ndarray], cfg: RewardConfig, split: tuple[str, ...]) -> np.ndarray:
    """The reward (..., N) as groups (..., N, len(split) + 1): each split term weighted, then the rest (the
    total minus those), so that the groups sum to the reward exactly; for critics with a head per group."""
    parts = [getattr(cfg.weights, name) * terms[name] for name in split]
    return np.stack(parts + [reward - sum(parts)], axis=-1)


def check_split(split: tuple[str, ...], option: str) -> None:
    """ConfigError naming `option` unless `split` names distinct reward terms."""
    unknown = [t for t in split if t not in TERMS]
    if unknown or len(set(split)) != len(split):
        raise ConfigError(f"{option} must name distinct reward terms of {list(TERMS)}, got {list(split)}")
