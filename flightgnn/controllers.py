"""Scripted controllers: baselines that every learned policy is compared with, and teachers to learn from.

- `greedy`: a proportional-derivative "fly straight at the target" law on the observation alone,
  u = clip(kp * (p_target - p) - kd * v, -1, 1). It ignores obstacles and other UAVs: the floor.
- `hover`: zero command (drag brings the UAV to rest).
- `reactive` (`flightgnn.reactive`): observation only, with a little per-UAV memory; flies around
  what it sees with a braking-distance safety filter. `reactive-arducopter`: the same, tuned to fly
  through ArduCopter's response (`flightgnn.reactive.ARDUCOPTER`).
- `reactive-guided` (`flightgnn.guided`): privileged — `reactive` with its stall escapes sent where the
  scene's cost-to-go is lowest; a teacher for a student's escape choice.
- `planner` (`flightgnn.planner`): privileged — it reads the scene, plans paths on a clearance grid and
  tracks them with the same kind of local safety layer.

`get_controller(name)` returns a policy callable `obs -> actions (B, N, 3)`; the stateful ones are fresh
objects with `reset(num_envs)` (and the planner `bind(env)`), which `flightgnn.evaluate` calls.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

CONTROLLERS = ("greedy", "hover", "reactive", "reactive-arducopter", "reactive-guided", "planner")
PRIVILEGED = ("reactive-guided", "planner")  # they read the scene: they need `bind(env)` before flying
REACTIVE = ("reactive", "reactive-arducopter", "reactive-guided")  # ReactiveController and its kin: they take parameters


def greedy(obs: dict[str, np.ndarray], kp: float = 1.5, kd: float = 0.6) -> np.ndarray:
    """(…, N, 3) acceleration ratios towards the own target (ego[..., :3] is p_target - p, ego[..., 3:] is v)."""
    ego = obs["ego"].astype(np.float64)
    return np.clip(kp * ego[..., :3] - kd * ego[..., 3:], -1.0, 1.0)


def hover(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Zero acceleration command (drag brings the UAV to rest)."""
    return np.zeros(obs["ego"].shape[:-1] + (3,))


def get_controller(name: str, **params: float) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """The controller called `name` (a new object for the stateful ones). `params` change fields of the
    reactive controllers' `ReactiveConfig` (e.g. velocity_gain_1_s=4.0), and `reactive-guided` also takes
    `reach_m`; other controllers take none."""
    if params and name not in REACTIVE:
        raise ValueError(f"controller {name!r} takes no parameters, got {sorted(params)}")
    if name in REACTIVE:
        import dataclasses

        from flightgnn.reactive import ARDUCOPTER, ReactiveConfig, ReactiveController

        own = {"reach_m"} if name == "reactive-guided" else set()  # GuidedEscapeController's own parameter
        unknown = sorted(set(params) - own - {f.name for f in dataclasses.fields(ReactiveConfig)})
        if unknown:
            raise ValueError(f"{unknown[0]!r} is not a ReactiveConfig field (flightgnn/reactive.py)"
                             + (" nor reach_m" if own else ""))
        base = ARDUCOPTER if name == "reactive-arducopter" else ReactiveConfig()
        cfg = dataclasses.replace(base, **{k: v for k, v in params.items() if k not in own})
        if name == "reactive-guided":
            from flightgnn.guided import GuidedEscapeController

            return GuidedEscapeController(cfg, reach_m=params.get("reach_m", 0.8))
        return ReactiveController(cfg)
    if name == "greedy":
        return greedy
    if name == "hover":
        return hover
    if name == "planner":
        from flightgnn.planner import PlannerController

        return PlannerController()
    raise ValueError(f"unknown controller {name!r}: expected one of {list(CONTROLLERS)}")
