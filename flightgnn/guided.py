"""The reactive controller with its stall escapes guided by the scene's cost-to-go (privileged).

`reactive` picks an escape direction from what it sees: the freest of `reactive.DIRECTIONS`, scored with
the goal's direction and the way it already flies. Where the way round is longer than the sensing radius,
that guess can lead into a pocket, and most of its ~1 % lost UAVs on hard are stalls it did not escape.
This controller keeps every other rule of `reactive` and changes one: an escape goes where the scene's
cost-to-go (`flightgnn.cost_to_go`, the planner's weighted path length to the UAV's own target) is lowest
after flying up to `reach_m` along the direction, as far as the observed points let the safety filter fly
it; a direction with less than 0.3 m of room past the margin is a last resort, as in `reactive`.
`reach_m` is a parameter of `get_controller("reactive-guided", reach_m=...)`.

It reads the scene (the UAVs' positions and the boxes), so it is a teacher, not a deployable controller:
an escape head trained on its choices (`distill`, nets.ModelConfig `escape_head`) learns which direction
the way round usually takes given what a UAV sees. Measured on 600 hard training scenes (seeds 5000 + k,
`flightgnn fly --controller reactive-guided --scenario hard --episodes 600 --seed 5000`): 99.7 % success /
0.0 % collisions against `reactive`'s 99.1 % / 0.03 %; with `reach_m` 0.5 and 1.2, 99.1 % and 99.5 %.
"""

from __future__ import annotations

import numpy as np

from flightgnn.config import WorldConfig
from flightgnn.cost_to_go import CostToGoCache
from flightgnn.reactive import (CRAMPED_M, CRAMPED_PENALTY, DIRECTIONS, ReactiveConfig, ReactiveController,
                                free_distance, obstacle_points)


class GuidedEscapeController(ReactiveController):
    """`ReactiveController` whose escape direction minimises the cost-to-go (see the module docstring)."""

    def __init__(self, cfg: ReactiveConfig | None = None, world: WorldConfig | None = None, reach_m: float = 0.8):
        super().__init__(cfg, world)
        if not reach_m > 0:
            raise ValueError(f"reach_m must be > 0, got {reach_m}")
        self.reach_m = reach_m
        self.costs = CostToGoCache(self.world)
        self.env = None

    def bind(self, env) -> None:
        """Fly the scenes of `env` (a BatchedEnv): its positions and cost-to-go fields are read each step, in
        its world."""
        if env.world != self.world:
            self.world, self.costs = env.world, CostToGoCache(env.world)
        self.env = env

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self._bound_to(obs)
        return super().__call__(obs)

    def escape_scores(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(B, N, D) how good an escape along each of DIRECTIONS would be in this state: minus the cost-to-go
        (m) where it leads, CRAMPED_PENALTY less where it has too little room; escape_choice is the argmax."""
        self._bound_to(obs)
        offset, clearance, _, _ = obstacle_points(obs, self.world.uav.radius_m)
        return self._scores(offset, clearance)

    def escape_choice(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self._bound_to(obs)
        return super().escape_choice(obs)

    def _bound_to(self, obs: dict[str, np.ndarray]) -> None:
        """The scene is read from the bound env: obs must be its observation now."""
        if self.env is None:
            raise RuntimeError("GuidedEscapeController reads the scene: call bind(env) before flying it")
        env = self.env
        goal = obs["ego"][..., :3]
        if goal.shape != env.pos.shape or not np.allclose(goal, env.targets - env.pos, atol=1e-3):
            raise ValueError("GuidedEscapeController: the observation is not the bound env's state now (it reads "
                             "the UAVs' positions from the env)")

    def _freest_index(self, offset, clearance, g_hat, v) -> np.ndarray:
        return np.argmax(self._scores(offset, clearance), axis=-1)

    def _scores(self, offset, clearance) -> np.ndarray:
        env = self.env
        _, usable = free_distance(offset, clearance, self.world.uav.radius_m, self.cfg.margin_m)  # (B, N, D)
        ahead = env.pos[:, :, None, :] + np.clip(usable, 0.0, self.reach_m)[..., None] * DIRECTIONS  # (B, N, D, 3)
        cost = np.stack([field.at_each(p) for field, p in zip(self.costs.fields(env), ahead)])  # (B, N, D)
        return -cost - CRAMPED_PENALTY * (usable < CRAMPED_M)
