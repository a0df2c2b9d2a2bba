"""The MAPPO training loop with curriculum, checkpoints and logs (DESIGN §7; paper §2, Table 2).

Read top to bottom: configuration (frozen dataclasses from the TOML presets `train.toml` and
`curriculum_*.toml`), then `Trainer`: rollouts on `BatchedEnv` (all scenes and all UAVs in one batched
forward), `learn` (GAE, value normalisation, clipped PPO epochs over shuffled minibatches, gradient
clipping), stage changes, checkpoints and logs.

Steps. One environment step is one control step of one scene (all its UAVs), as in the paper's 10M.
An update consumes `num_envs * rollout_steps` environment steps.

Curriculum. Stages run in order on the same networks and optimiser (parameter transfer). A stage ends
when its step budget is spent, or — when it sets `success_threshold` — as soon as it has run `min_steps`
and the training success rate averaged over the last `window` logged episode rounds reaches the
threshold (the convergence criterion). The last stage runs until `total_steps`.

Checkpoints and resume. Rollouts tile the 250-step episodes exactly (`rollout_steps` must divide
`episode_steps`), so after every few updates all scenes have just been reset. Checkpoints are written
only at those moments (atomically, `last.pt`, plus one per finished stage and `final.pt`), together with
the scene source's state, the RNG state, optimiser and value normaliser; `--resume` therefore continues
the step counter and produces exactly the update the uninterrupted run would have produced next.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from flightgnn import mappo
from flightgnn import reward as reward_fn
from flightgnn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, saved_model_config
from flightgnn.config import PRESET_DIR, ConfigError, load_world, read_toml
from flightgnn.cost_to_go import CostToGoCache, lookup
from flightgnn.distill import DistillConfig, WeightAverage, distill, init_student, resolve_init
from flightgnn.env import BatchedEnv
from flightgnn.metrics import EpisodeStats, concat_stats, summarize
from flightgnn.nets import ALGOS, ActionCritic, ModelConfig, build_actor, build_critic
from flightgnn.observation import OBSERVATION_KEYS
from flightgnn import transfer, vine
from flightgnn.warm_start import WarmStartConfig, behaviour_clone, fly_controller
from flightgnn.vehicle_model import vehicle_options_problem

CSV_FIELDS = ("step", "update", "stage", "scenario", "wall_s", "steps_per_s", "episodes", "ep_reward",
              "success_rate", "collision_rate", "avg_collision_count", "policy_loss", "value_loss", "entropy",
              "approx_kl", "clip_fraction", "explained_variance", "action_std")
# with ppo.vine_states: branch states per update, mean |A| of their near UAVs' samples (raw reward units), and the
# share of those whose pair's returns differ by more than half a collision's -100 (|G+ - G-| > 50)
VINE_FIELDS = ("vine_states", "vine_adv", "vine_decisive")
AUX_FIELDS = ("aux_danger",)  # with ppo.aux_danger: the danger head's mean binary cross-entropy
LR_FIELDS = ("lr",)  # with ppo.lr_anneal_from: the update's learning rate


# ---------------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class PPOConfig:
    lr: float
    gamma: float
    gae_lambda: float
    clip: float
    value_clip: float | None
    epochs: int
    minibatches: int
    vf_coef: float
    ent_coef: float
    max_grad_norm: float
    target_kl: float | None = None  # stop an update's epochs once an epoch's mean approx KL exceeds it
    lr_anneal_from: int | None = None  # from this environment step (the chain's count) lr falls linearly to 0
    # at total_steps (CleanRL's anneal_lr over a stage's end); None: lr throughout
    huber_delta: float | None = None  # Huber value loss with this delta (None: squared error)
    critic_warmup_updates: int = 0  # the run's first PPO updates train the critic only (fine-tuning a policy)
    noise_correlation: float = 0.0  # rho of the exploration noise's AR(1) process per UAV and axis (0: white)
    noise_correlated_share: float = 1.0  # ... the share of the noise's variance that is AR(1); the rest is white
    collision_terminal: bool = False  # a UAV's collision event ends its return (no bootstrap across it)
    sde_sample_every: int = 0  # [model] sde: redraw the exploration matrices every k steps (0: once an episode)
    cost_to_go_shaping: float = 0.0  # w > 0: the learner's reward gains F = w (c(s) - gamma c(s')), c each UAV's
    # cost-to-go through the scene (flightgnn.cost_to_go; potential-based shaping, Ng et al. 1999, so the
    # optimal policy is the Table 1 reward's); the flights' reward and the evaluation metrics stay the world's
    q_gradient: float = 0.0  # eta > 0: a graph Q(s, a_i) (nets.ActionCritic) is fitted to the q_steps-step returns
    # of the sampled actions, bootstrapped on the critic's V, and the actor's loss gains -eta Q(s, mean(s)): its mean
    # also climbs dQ/da (an interpolated policy gradient, Gu et al. 2017), where the likelihood ratio alone has to
    # find that direction in sampled returns
    q_steps: int = 1  # n of Q's targets r_t + ... + gamma^n V(s_{t+n}) (mappo.n_step_returns); 0: the lambda-returns
    aux_danger: float = 0.0  # c > 0: the actor's encoder also feeds a small head (Trainer.aux) that predicts each
    # UAV's danger over its next aux_horizon steps — the largest Table 1 safety ramp max(0, (d_safe - c_min) / d_safe)
    # among them, 1 at a collision event — and c x its binary cross-entropy joins the loss: features for what is
    # about to come near, learnt from the flights' own reward terms (an auxiliary task, Jaderberg et al. 2017);
    # it trains in the critic-only warm-up updates too (critic_warmup_updates), where it moves the encoder
    aux_horizon: int = 10
    shared_encoder: bool = False  # the critic's graph encoder is the actor's: the value loss, which sees every
    # collision in the returns it fits, trains the features the policy reads (one trunk, as CleanRL's Atari PPO)
    value_split: tuple[str, ...] = ()  # reward terms (flightgnn.reward.TERMS) that each get their own value head and
    # normaliser; the other terms share one more head. V = the heads' sum; advantages are the groups' GAE summed

    vine_states: int = 0  # M > 0: each update also flies antithetic branch pairs from M rollout states where a UAV
    # is within vine_near_m of something, vine_horizon steps each with common random numbers (flightgnn.vine), and
    # adds their advantages (on the rollout's advantage scale) to the surrogate, each sample weighing vine_coef rollout
    # samples; the branches' steps count in the budget
    vine_horizon: int = 20
    vine_near_m: float = 0.5
    vine_coef: float = 1.0
    vine_hold: int = 1  # the pair's deviation +- sigma xi is held (on the policy's mean) for this many steps
    vine_closing_m_s: float | None = None  # ... and, if set, only where the UAV closes on its nearest thing this fast
    vine_credit_hold: bool = False  # every held step of a pair's deviation is a sample, with the pair's advantage
    vine_tangential: bool = False  # the pair's deviation only across the direction to the nearest thing (no braking)

    def __post_init__(self) -> None:  # a TOML or JSON list reads back as the same config
        object.__setattr__(self, "value_split", tuple(self.value_split))


def learning_rate(p: PPOConfig, step: int, total_steps: int) -> float:
    """The rate of the update that starts at `step`: p.lr, falling linearly from p.lr at p.lr_anneal_from to 0
    at total_steps (0 past it, where a run finishes its episodes). A function of the step alone, so a resumed
    run continues the same schedule."""
    if p.lr_anneal_from is None or step <= p.lr_anneal_from:
        return p.lr
    return p.lr * max(0.0, (total_steps - step) / (total_steps - p.lr_anneal_from))


@dataclass(frozen=True)
class Stage:
    """One curriculum stage. steps=None: until total_steps. See the module docstring for the criterion."""

    scenario: str
    steps: int | None = None
    min_steps: int = 0
    success_threshold: float | None = None
    window: int = 5


@dataclass(frozen=True)
class TrainConfig:
    algo: str
    total_steps: int
    num_envs: int
    rollout_steps: int
    seed: int
    scene_pool: int
    pool_refresh: float
    backend: str
    threads: int
    checkpoint_every_steps: int
    ppo: PPOConfig
    model: dict
    stages: tuple[Stage, ...]
    scenario_overrides: dict = field(default_factory=dict)  # e.g. {"num_uavs": 1} (tests only)
    warm_start: WarmStartConfig | None = None  # behaviour-clone a controller first (flightgnn.warm_start)
    distill: DistillConfig | None = None  # DAgger from a scripted teacher first (flightgnn.distill)
    vehicle_model: str = "ideal"  # "arducopter": train through the autopilot's response (flightgnn.vehicle_model)
    vehicle_spread: float = 0.0  # ... each vehicle's response redrawn around the fit per episode (BatchedEnv)
    action_repeat: int = 1  # the policy decides every k control steps and holds its action (frame skip):
    # rollout_steps counts decisions, a decision's reward is sum_i gamma^i r_(t+i), GAE discounts by gamma^k
    encoder_from: str | None = None  # start the actor's graph encoder from this checkpoint's (flightgnn.transfer)
    networks_from: str | None = None  # start actor, critic and value norm from this finished MAPPO run's checkpoint
    pool_priority: float = 0.0  # share of scene draws that replay pooled scenes by their failures (SceneSource)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"algo must be one of {list(ALGOS)}, got {self.algo!r}")
        if not self.stages:
            raise ConfigError("at least one stage is needed")
        if self.pool_priority and not self.scene_pool:
            raise ConfigError("pool_priority replays pooled scenes: set [run] scene_pool > 0")
        if self.total_steps < 1 or self.num_envs < 1 or self.rollout_steps < 1:
            raise ConfigError("total_steps, num_envs and rollout_steps must be >= 1")
        if self.warm_start is not None and self.algo == "rmappo":
            raise ConfigError("warm_start clones into a feed-forward actor; rmappo's is recurrent")
        starts = [name for name, given in (("encoder_from", self.encoder_from), ("networks_from", self.networks_from),
                                            ("[distill]", self.distill), ("[warm_start]", self.warm_start)) if given]
        if len(starts) > 1:
            raise ConfigError(f"{' and '.join(starts)} each initialise the actor: choose one")
        if self.encoder_from and self.algo == "rmappo":
            raise ConfigError("encoder_from loads a graph encoder; rmappo's actor is a flat MLP + GRU")
        if self.ppo.aux_danger and (self.algo == "rmappo" or self.model.get("memory", 0)):
            raise ConfigError("ppo.aux_danger reads the feed-forward graph actor's encoder (no rmappo, no memory)")
        if self.ppo.aux_danger and self.action_repeat > 1:
            raise ConfigError("ppo.aux_danger labels every control step; action_repeat > 1 reports only a decision's last")
        if self.ppo.q_gradient and self.model.get("target_frame"):
            raise ConfigError("ppo.q_gradient's Q reads the world's actions beside the target frame's features: "
                              "not with [model] target_frame")
        if self.ppo.aux_danger and self.ppo.collision_terminal:
            raise ConfigError("ppo.aux_danger looks past a crash, which collision_terminal cuts the return at: choose one")
        if self.ppo.aux_danger < 0 or self.ppo.aux_horizon < 1:
            raise ConfigError(f"ppo.aux_danger must be >= 0 and aux_horizon >= 1, got {self.ppo.aux_danger}, "
                              f"{self.ppo.aux_horizon}")
        if self.ppo.shared_encoder and self.algo == "rmappo":
            raise ConfigError("ppo.shared_encoder shares the graph encoder of actor and critic; rmappo's networks are flat")
        if self.distill is not None and self.algo == "rmappo":
            raise ConfigError("distill fits the graph actors (feed-forward, or with a GRU: [model] memory); "
                              "rmappo's flat recurrent actor is not one of them")
        if self.model.get("memory", 0) and self.warm_start is not None:
            raise ConfigError("warm_start clones into a feed-forward actor; this [model] has memory (a GRU)")
        if self.model.get("velocity_gain", 0) and self.warm_start is not None:
            raise ConfigError("warm_start clones a controller's accelerations; this [model] commands a velocity "
                              "(velocity_gain): use [distill], which teaches the teacher's velocity command")
        if isinstance(self.action_repeat, bool) or not isinstance(self.action_repeat, int) or self.action_repeat < 1:
            raise ConfigError(f"action_repeat must be an integer >= 1, got {self.action_repeat!r}")
        if self.action_repeat > 1 and (self.distill is not None or self.warm_start is not None):
            raise ConfigError("action_repeat > 1 is for PPO from scratch: [distill] and [warm_start] label every step")
        if self.action_repeat > 1 and self.model.get("velocity_gain", 0):
            raise ConfigError("action_repeat > 1 would hold the velocity law's action of the decision's first step "
                              "while the velocity changes; [model] velocity_gain needs action_repeat = 1")
        if not 0.0 <= self.ppo.noise_correlation < 1.0:
            raise ConfigError(f"ppo.noise_correlation must be in [0, 1), got {self.ppo.noise_correlation!r}")
        if not 0.0 <= self.ppo.noise_correlated_share <= 1.0:
            raise ConfigError(f"ppo.noise_correlated_share must be in [0, 1], got {self.ppo.noise_correlated_share!r}")
        anneal = self.ppo.lr_anneal_from
        if anneal is not None and (isinstance(anneal, bool) or not isinstance(anneal, int)
                                   or not 0 <= anneal < self.total_steps):
            raise ConfigError(f"ppo.lr_anneal_from must be an environment step in [0, total_steps = "
                              f"{self.total_steps:,}), got {anneal!r}")
        for name in ("target_kl", "huber_delta"):
            value = getattr(self.ppo, name)
            if value is not None and not value > 0:
                raise ConfigError(f"ppo.{name} must be > 0 (or absent), got {value!r}")
        if self.model.get("critic_cost_to_go") and (self.distill is not None or self.warm_start is not None):
            raise ConfigError("[model] critic_cost_to_go is for PPO from scratch: [distill] and [warm_start] fit "
                              "the critic without it")
        if not self.ppo.cost_to_go_shaping >= 0.0:
            raise ConfigError(f"ppo.cost_to_go_shaping must be >= 0, got {self.ppo.cost_to_go_shaping!r}")
        if self.ppo.cost_to_go_shaping and (self.distill is not None or self.warm_start is not None
                                            or self.action_repeat > 1 or self.ppo.collision_terminal):
            raise ConfigError("ppo.cost_to_go_shaping is for PPO from scratch with action_repeat = 1 (not [distill], "
                              "[warm_start] or collision_terminal, whose cut return would keep the crash's potential)")
        if not (self.ppo.q_gradient >= 0.0 and math.isfinite(self.ppo.q_gradient)):
            raise ConfigError(f"ppo.q_gradient must be a finite number >= 0, got {self.ppo.q_gradient!r}")
        if isinstance(self.ppo.q_steps, bool) or not isinstance(self.ppo.q_steps, int) or self.ppo.q_steps < 0:
            raise ConfigError(f"ppo.q_steps must be an integer >= 0 (0: the lambda-returns), got {self.ppo.q_steps!r}")
        if self.ppo.q_gradient and (self.algo == "rmappo" or self.model.get("memory", 0) or self.model.get("sde")
                                    or self.model.get("velocity_gain", 0) or self.model.get("critic_cost_to_go")
                                    or self.distill is not None or self.warm_start is not None
                                    or self.action_repeat > 1 or self.ppo.value_split or self.ppo.collision_terminal
                                    or self.ppo.cost_to_go_shaping):
            raise ConfigError("ppo.q_gradient is for the feed-forward graph actors trained by PPO from scratch, with "
                              "the Table 1 reward as it is (not rmappo, memory, sde, velocity_gain, critic_cost_to_go, "
                              "[distill], [warm_start], action_repeat > 1, value_split, collision_terminal or shaping)")
        problem = vehicle_options_problem(self.vehicle_model, self.vehicle_spread, self.backend)
        if problem:
            raise ConfigError(f"[run] {problem}")
        self._check_vine()
        split = tuple(self.ppo.value_split)
        reward_fn.check_split(split, "ppo.value_split")
        if split and (self.algo == "rmappo" or self.distill is not None or self.warm_start is not None
                      or self.action_repeat > 1 or self.ppo.collision_terminal):
            raise ConfigError("ppo.value_split is for the graph critics trained by PPO from scratch (not rmappo, "
                              "[distill], [warm_start], action_repeat > 1 or collision_terminal)")

    def _check_vine(self) -> None:
        p = self.ppo
        for name, low in (("vine_states", 0), ("vine_horizon", 1), ("vine_hold", 1)):
            value = getattr(p, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"ppo.{name} must be an integer >= {low}, got {value!r}")
        if p.vine_closing_m_s is not None and not math.isfinite(p.vine_closing_m_s):
            raise ConfigError(f"ppo.vine_closing_m_s must be a finite speed (or absent), got {p.vine_closing_m_s!r}")
        if p.vine_hold > p.vine_horizon:
            raise ConfigError(f"ppo.vine_hold ({p.vine_hold}) must not exceed ppo.vine_horizon ({p.vine_horizon})")
        if not (p.vine_near_m > 0 and p.vine_coef >= 0 and math.isfinite(p.vine_near_m + p.vine_coef)):
            raise ConfigError(f"ppo.vine_near_m must be > 0 and ppo.vine_coef >= 0, got {p.vine_near_m!r}, "
                              f"{p.vine_coef!r}")
        if p.vine_states and (self.algo == "rmappo" or self.model.get("memory", 0) or self.model.get("sde")
                              or self.model.get("velocity_gain", 0) or self.model.get("critic_cost_to_go")
                              or self.distill is not None or self.warm_start is not None
                              or p.value_split or p.collision_terminal or p.cost_to_go_shaping or p.q_gradient
                              or p.noise_correlation or self.backend != "mujoco" or self.vehicle_model != "ideal"):
            raise ConfigError("ppo.vine_states is for the feed-forward graph actors trained by PPO from scratch on the "
                              "mujoco backend and the ideal vehicle, with white exploration noise and the Table 1 "
                              "reward as it is (not rmappo, memory, sde, velocity_gain, critic_cost_to_go, [distill], "
                              "[warm_start], value_split, collision_terminal, shaping, q_gradient or "
                              "noise_correlation)")

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.rollout_steps * self.action_repeat

    def model_config(self, world) -> ModelConfig:
        heads = {"value_heads": len(self.ppo.value_split) + 1} if self.ppo.value_split else {}
        return ModelConfig(algo=self.algo, num_slots=world.sensing.num_slots, pos_scale_m=world.sensing.radius_m,
                           vel_scale_m_s=world.uav.accel_max_m_s2 / world.uav.drag_1_s, **self.model, **heads)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        d["ppo"] = PPOConfig(**d["ppo"])
        d["stages"] = tuple(Stage(**s) for s in d["stages"])
        if d.get("warm_start") is not None:
            d["warm_start"] = WarmStartConfig(**d["warm_start"])
        if d.get("distill") is not None:
            d["distill"] = DistillConfig(**{**d["distill"], "beta": tuple(d["distill"].get("beta", ()))})
        return cls(**d)


def parse_steps(text: str | int) -> int:
    """'3M' -> 3_000_000, '500k' -> 500_000, '4.1M', '12000'."""
    if isinstance(text, int):
        return text
    s = str(text).strip().lower().replace("_", "")
    mult = {"k": 1_000, "m": 1_000_000, "g": 1_000_000_000}.get(s[-1:], 1)
    try:  # decimal, so that '4.1M' is 4,100,000 and not 4,099,999.999...
        value = Decimal(s[:-1] if mult > 1 else s) * mult
    except InvalidOperation:
        raise ConfigError(f"cannot read a step count from {text!r} (e.g. 3M, 500k, 12000)") from None
    if not value.is_finite() or value < 0 or value != int(value):
        raise ConfigError(f"step count must be a non-negative integer, got {text!r}")
    return int(value)


def load_curriculum(name_or_path: str) -> tuple[Stage, ...]:
    """Stages from `presets/curriculum_<name>.toml` or a TOML path: [[stage]] tables."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"curriculum_{name_or_path}.toml"
    data = read_toml(path)
    try:
        stages = tuple(Stage(**{k: (parse_steps(v) if k in ("steps", "min_steps") else v) for k, v in s.items()})
                       for s in data["stage"])
    except (KeyError, TypeError) as e:
        raise ConfigError(f"{path}: expected [[stage]] tables with scenario/steps/...: {e}") from None
    return stages


def stages_from_budgets(budgets: list[int], scenarios=("easy", "medium", "hard")) -> tuple[Stage, ...]:
    """--stage-steps 3M,2M -> easy 3M, medium 2M, hard for the rest (the paper's EC-InforMAPPO-CL-3M-2M)."""
    if len(budgets) >= len(scenarios):
        raise ConfigError(f"--stage-steps takes at most {len(scenarios) - 1} budgets (the last stage runs to the end)")
    stages = [Stage(sc, steps=b) for sc, b in zip(scenarios, budgets)]
    stages += [Stage(sc) for sc in scenarios[len(budgets):]]
    return tuple(stages)


def load_train_config(algo: str, stages: tuple[Stage, ...], preset: str | Path | None = None,
                      **overrides: Any) -> TrainConfig:
    """A TrainConfig from `presets/train.toml` (or `preset`), the model table of `algo`, and overrides."""
    data = read_toml(Path(preset) if preset else PRESET_DIR / "train.toml")
    run = dict(data["run"])
    for k in ("total_steps", "checkpoint_every_steps"):
        run[k] = parse_steps(run[k])
    ppo = dict(data["ppo"])
    if ppo.get("lr_anneal_from") is not None:
        ppo["lr_anneal_from"] = parse_steps(ppo["lr_anneal_from"])
    if ppo.get("value_clip", None) in (0, False):
        ppo["value_clip"] = None
    model = dict(data["model"].get(algo, data["model"].get("default", {})))
    tables = data.get("warm_start", {})
    unknown = sorted(set(tables) - set(ALGOS))
    if unknown:
        raise ConfigError(f"[warm_start.{unknown[0]}]: not an algorithm; expected one of {list(ALGOS)}")
    warm = tables.get(algo)
    try:
        warm = WarmStartConfig(**warm) if warm is not None else None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[warm_start.{algo}]: {exc}") from exc
    dist = data.get("distill")
    try:
        dist = DistillConfig(**{**dist, "beta": tuple(dist.get("beta", DistillConfig.beta))}) if dist is not None else None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[distill]: {exc}") from exc
    cfg = TrainConfig(algo=algo, ppo=PPOConfig(**ppo), model=model, stages=stages, warm_start=warm, distill=dist,
                      **run)
    ppo_over = {k[4:]: v for k, v in overrides.items() if k.startswith("ppo_")}
    plain = {k: v for k, v in overrides.items() if not k.startswith("ppo_") and v is not None}
    if ppo_over:
        plain["ppo"] = dataclasses.replace(cfg.ppo, **ppo_over)
    return dataclasses.replace(cfg, **plain)


# ---------------------------------------------------------------------------------------------- helpers
def _unique(*nets: torch.nn.Module) -> list[torch.nn.Parameter]:
    """The networks' parameters, each once (a shared module belongs to both)."""
    return list({id(q): q for net in nets for q in net.parameters()}.values())


def to_torch(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in obs.items()}


def _scene_source_state(env: BatchedEnv) -> dict:
    """What re-creates env's scenes exactly: slot scene seeds, pool seeds, RNG state, next fresh seed."""
    src = env.scenes
    return {
        "scenario": env.scenario.name,
        "slot_seeds": [int(s) for s in env.scene_seeds],
        "pool_seeds": None if src._pool is None else [int(s.seed) for s in src._pool],
        "rng": src._rng.bit_generator.state,
        "next_seed": int(src._next_seed),
        "failure": [[int(k), float(v)] for k, v in src.failure.items()],
    }


def _restore_scene_source(env: BatchedEnv, state: dict) -> dict[str, np.ndarray]:
    """Put env back into the state `_scene_source_state` saved (right after an all-slot reset)."""
    from flightgnn.scene import generate_scene

    def scene(seed: int):
        return generate_scene(env.scenario, seed=seed, world=env.world)

    obs = env.reset(scenes=[scene(s) for s in state["slot_seeds"]])
    real = env.scenes
    if state["pool_seeds"] is not None:
        real._pool = [scene(s) for s in state["pool_seeds"]]
    real._rng.bit_generator.state = state["rng"]
    real._next_seed = int(state["next_seed"])
    real.failure = {int(k): float(v) for k, v in state.get("failure", [])}
    return obs


@dataclass
class Rollout:
    """One rollout, [T, B, N, ...] tensors (obs keys as in flightgnn.observation)."""

    obs: dict[str, torch.Tensor]
    actions: torch.Tensor  # [T, B, N, 3] unclipped Gaussian samples
    log_probs: torch.Tensor  # [T, B, N]
    values: torch.Tensor  # [T, B, N] V(s_t), raw units ([T, B, N, G] per reward group with ppo.value_split)
    next_values: torch.Tensor  # [T, B, N] V(s_{t+1}) (final observation at episode ends), raw units (likewise)
    rewards: torch.Tensor  # [T, B, N] (likewise)
    ends: torch.Tensor  # [T, B] episode ended after step t, or [T, B, N] where collision_terminal cut returns
    starts: torch.Tensor  # [T, B] episode started at step t (recurrent state reset before it)
    actor_h0: torch.Tensor | None  # [B, N, d] recurrent state at t = 0
    critic_h0: torch.Tensor | None
    episodes: list[EpisodeStats]
    danger: torch.Tensor | None = None  # [T, B, N] each step's safety ramp (1 at a collision event): ppo.aux_danger


# ---------------------------------------------------------------------------------------------- trainer
class Trainer:
    """Holds the training state (networks, optimiser, value norm, env, counters) and runs the loop."""

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, *, progress: bool = True,
                 log: Callable[[str], None] = print, tensorboard: bool = True):
        self.cfg, self.out = cfg, Path(out_dir)
        self.log, self.progress, self.use_tb = log, progress, tensorboard
        self.world = load_world()
        if self.world.time.episode_steps % (cfg.rollout_steps * cfg.action_repeat):
            what = (f"rollout_steps ({cfg.rollout_steps})" if cfg.action_repeat == 1 else
                    f"rollout_steps x action_repeat ({cfg.rollout_steps} x {cfg.action_repeat})")
            raise ConfigError(f"{what} must divide episode_steps ({self.world.time.episode_steps}) so that "
                              f"checkpoints fall on episode ends")
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.model_cfg = cfg.model_config(self.world)
        self.actor, self.critic = build_actor(self.model_cfg), build_critic(self.model_cfg)
        self.value_split = tuple(cfg.ppo.value_split)
        self.value_norm = mappo.ValueNorm(heads=len(self.value_split) + 1 if self.value_split else 0)
        if cfg.ppo.shared_encoder:
            self.critic.encoder = self.actor.encoder
        self.aux = None  # ppo.aux_danger's head on the actor's encoder: danger logit (..., N, 1)
        if cfg.ppo.aux_danger:
            width = self.actor.encoder.out_dim
            self.aux = torch.nn.Sequential(torch.nn.Linear(width, width), torch.nn.Tanh(), torch.nn.Linear(width, 1))
        # gradient-norm clipping per network, or over both at once where they share the encoder
        self.clip_groups = ([list(self.actor.parameters()), list(self.critic.parameters())]
                            if not cfg.ppo.shared_encoder else [_unique(self.actor, self.critic)])
        if self.aux is not None:
            self.clip_groups.append(list(self.aux.parameters()))
        self.optimizer = torch.optim.Adam(_unique(*[net for net in (self.actor, self.critic, self.aux) if net]),
                                          lr=cfg.ppo.lr, eps=1e-5)
        self.q = ActionCritic(self.model_cfg) if cfg.ppo.q_gradient else None  # ppo.q_gradient's Q(s, a_i)
        self.q_optimizer = torch.optim.Adam(self.q.parameters(), lr=cfg.ppo.lr, eps=1e-5) if self.q else None
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.recurrent = bool(self.actor.recurrent)  # RMAPPO's actor, or a graph actor with a GRU (memory)
        self.critic_recurrent = bool(self.critic.recurrent)  # RMAPPO's critic; the graph critic is feed-forward
        # a feed-forward actor commanding a velocity ([model] velocity_gain): PPO's Gaussian is over the command
        self.commands = not self.recurrent and bool(getattr(self.actor, "velocity_gain", 0.0))
        self.step = self.update = self.stage_idx = self.stage_start = 0
        self.wall_s = 0.0
        self.success_history: list[float] = []
        self.env: BatchedEnv | None = None
        self.obs: dict[str, torch.Tensor] | None = None
        self.actor_h = self.critic_h = None
        self.noise: torch.Tensor | None = None  # the AR(1) exploration noise's state (noise_correlation)
        self.sde_draw: torch.Tensor | None = None  # gSDE's unit-normal matrices (B, N, hidden, 3) ([model] sde)
        self.sde_steps = 0
        self.rollout_std = float("nan")  # the mean action std the last rollout sampled with
        self.prev_done: torch.Tensor | None = None
        self.distill_round = 0  # DAgger rounds done (flightgnn.distill)
        self.distill_average = WeightAverage()  # [distill] average_from: the student's mean weights so far
        # obs["cost_to_go"] (B, N) beside the observation: the critic's privileged input (critic_cost_to_go)
        # and the learner's shaping potential (ppo.cost_to_go_shaping)
        uses_cost_to_go = self.model_cfg.critic_cost_to_go or self.cfg.ppo.cost_to_go_shaping > 0
        self.cost_to_go = CostToGoCache(self.world) if uses_cost_to_go else None
        self.branch_envs: dict[int, BatchedEnv] = {}  # ppo.vine_states: branch envs by slot count, this stage's scenario
        self.vine_batch: vine.VineBatch | None = None  # the last rollout's branch samples
        self.csv_fields = (CSV_FIELDS + (VINE_FIELDS if cfg.ppo.vine_states else ())
                           + (AUX_FIELDS if cfg.ppo.aux_danger else ())
                           + (LR_FIELDS if cfg.ppo.lr_anneal_from is not None else ()))

    # ------------------------------------------------------------------ environment
    def _stage_seed(self, stage_idx: int) -> int:
        return self.cfg.seed * 1000 + stage_idx * 200_000  # training scene seeds stay < EVAL_SEED_BASE

    def _open_env(self, stage_idx: int, env_state: dict | None = None) -> None:
        if self.env is not None:
            self.env.close()
        self._close_branch_envs()
        stage = self.cfg.stages[stage_idx]
        self.env = BatchedEnv(stage.scenario, num_envs=self.cfg.num_envs, backend=self.cfg.backend,
                              world=self.world, nthread=self.cfg.threads, scene_pool=self.cfg.scene_pool or None,
                              pool_refresh=self.cfg.pool_refresh, pool_priority=self.cfg.pool_priority,
                              vehicle_model=self.cfg.vehicle_model,
                              vehicle_spread=self.cfg.vehicle_spread, **self.cfg.scenario_overrides)
        obs = _restore_scene_source(self.env, env_state) if env_state else self.env.reset(seed=self._stage_seed(stage_idx))
        self.obs = to_torch(obs)
        if self.cost_to_go is not None:
            self.cost_to_go = CostToGoCache(self.world)  # scene seeds are the stage's
            self.obs["cost_to_go"] = torch.from_numpy(lookup(self.cost_to_go.fields(self.env), self.env.pos))
        b, n = self.cfg.num_envs, self.env.num_uavs
        self.prev_done = torch.ones(b, dtype=torch.bool)
        if self.recurrent:
            self.actor_h = self.actor.initial_state(b, n)
        if self.critic_recurrent:
            self.critic_h = self.critic.initial_state(b, n)

    def _close_branch_envs(self) -> None:
        for branch_env in self.branch_envs.values():
            branch_env.close()
        self.branch_envs = {}

    # ------------------------------------------------------------------ rollout
    @torch.no_grad()
    def _value(self, obs: dict, h: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Raw-unit value of obs (and the critic's next recurrent state)."""
        if self.critic_recurrent:
            v, h = self.critic.step(*[obs[k] for k in OBSERVATION_KEYS], h)
        else:
            v = self._critic(obs)
        return self.value_norm.denormalize(v), h

    def _critic(self, obs: dict, idx=slice(None)) -> torch.Tensor:
        """The feed-forward critic on obs[k][idx], with the cost-to-go where it reads it."""
        extra = {"cost_to_go": obs["cost_to_go"][idx]} if self.model_cfg.critic_cost_to_go else {}
        return self.critic(*[obs[k][idx] for k in OBSERVATION_KEYS], **extra)

    def _exploration_noise(self, shape: torch.Size, keep: torch.Tensor) -> torch.Tensor:
        """Standard normal samples [B, N, 3], white or, with rho = noise_correlation, an AR(1) process per
        UAV and axis: z_t = rho z_{t-1} + sqrt(1 - rho^2) xi_t, fresh at every episode start (keep = 0).

        Its marginal is N(0, 1) at every step, so the Gaussian log-prob of the action stays the policy's
        (correlated action noise in PPO: Hollenstein et al. 2024); what changes is that a deviation from
        the mean persists for ~1 / (1 - rho) steps instead of averaging out within one. With
        noise_correlated_share s < 1 the sample is sqrt(s) z_t + sqrt(1 - s) xi'_t (xi' white), still N(0, 1):
        a slow drift that can carry a flight past a box, beside the white noise that arrival's precision needs.
        """
        xi = torch.randn(shape, generator=self.gen)
        rho, share = self.cfg.ppo.noise_correlation, self.cfg.ppo.noise_correlated_share
        if rho == 0.0:
            return xi
        if self.noise is None or self.noise.shape != shape:
            self.noise = xi
        else:
            self.noise = keep * (rho * self.noise + math.sqrt(1.0 - rho * rho) * xi) + (1.0 - keep) * xi
        if share == 1.0:
            return self.noise
        white = torch.randn(shape, generator=self.gen)
        return math.sqrt(share) * self.noise + math.sqrt(1.0 - share) * white

    def _env_step(self, action: np.ndarray):
        """One decision: action_repeat control steps with the same action. Returns the last step's obs, done
        and info (its collision events summed over the steps) and the discounted sum of the rewards. Episodes
        are whole numbers of decisions (checked in __init__), so a done can only come at the last step."""
        k, gamma = self.cfg.action_repeat, self.cfg.ppo.gamma
        obs, reward, done, info = self.env.step(action)
        if k == 1:
            return obs, reward, done, info
        events = info.collision_events.copy()
        for i in range(1, k):
            if done.any():
                raise RuntimeError("an episode ended inside a decision; episodes must start together (action_repeat)")
            obs, r, done, info = self.env.step(action)
            reward = reward + gamma ** i * r
            events += info.collision_events
        info.collision_events = events
        return obs, reward, done, info

    def _group_rewards(self, reward: np.ndarray, info) -> np.ndarray:
        """The reward (B, N), or with ppo.value_split its groups (B, N, G): each split term weighted, then the
        rest (the total minus those), so that the groups sum to the reward exactly."""
        if not self.value_split:
            return reward
        return reward_fn.grouped(reward, info.reward_terms, self.world.reward, self.value_split)

    def _sde_noise(self, z: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """gSDE noise z @ (sigma * W) (B, N, 3): W unit normal per UAV, redrawn where an episode starts and
        every sde_sample_every steps, so a deviation follows the state for a while instead of one step."""
        shape = z.shape + (3,)
        every = self.cfg.ppo.sde_sample_every
        if self.sde_draw is None or self.sde_draw.shape != shape:
            self.sde_draw = torch.randn(shape, generator=self.gen)
        fresh = 1.0 - keep[..., None]  # (B, 1, 1, 1)
        if every and self.sde_steps % every == 0:
            fresh = torch.ones_like(fresh)
        self.sde_steps += 1
        self.sde_draw = fresh * torch.randn(shape, generator=self.gen) + (1.0 - fresh) * self.sde_draw
        return torch.einsum("bnj,bnjk->bnk", z, self.actor.log_std.exp() * self.sde_draw)

    @torch.no_grad()
    def collect(self) -> Rollout:
        """T steps of all B scenes; all UAVs in one forward per step."""
        cfg, env = self.cfg, self.env
        t_len, b, n = cfg.rollout_steps, cfg.num_envs, env.num_uavs
        store = {k: torch.empty((t_len,) + v.shape, dtype=v.dtype) for k, v in self.obs.items()}
        actions = torch.empty(t_len, b, n, 3)
        heads = (len(self.value_split) + 1,) if self.value_split else ()  # values and rewards per reward group
        log_probs = torch.empty(t_len, b, n)
        values, next_values, rewards = (torch.empty((t_len, b, n) + heads) for _ in range(3))
        ends, starts = torch.empty(t_len, b, dtype=torch.bool), torch.empty(t_len, b, dtype=torch.bool)
        crashed = torch.empty(t_len, b, n, dtype=torch.bool)
        danger = torch.empty(t_len, b, n) if self.aux is not None else None
        actor_h0 = critic_h0 = None
        if self.recurrent:  # the state before step 0; masked by starts[0] like every other step
            actor_h0 = self.actor_h.clone()
        if self.critic_recurrent:
            critic_h0 = self.critic_h.clone()
        episodes, std_sum = [], 0.0
        # ppo.vine_states: not while only the critic trains (critic_warmup_updates), whose updates would not use them
        branching = self.cfg.ppo.vine_states > 0 and self.update >= self.cfg.ppo.critic_warmup_updates
        snaps, scenes, near, t_env, means, log_stds = [], [], [], [], [], []  # per step, for the vine's branches
        for t in range(t_len):
            obs = self.obs
            o = [obs[k] for k in OBSERVATION_KEYS]
            if branching:
                snaps.append(env.snapshot())
                scenes.append(list(env.slot_scenes))
                clear, closing, _ = vine.nearest(env)
                fast = True if self.cfg.ppo.vine_closing_m_s is None else closing >= self.cfg.ppo.vine_closing_m_s
                near.append((clear <= self.cfg.ppo.vine_near_m) & fast)
                t_env.append(env.t.copy())
            starts[t] = self.prev_done
            keep = (~self.prev_done).float()[:, None, None]
            if self.critic_recurrent:
                self.critic_h = self.critic_h * keep
            if self.recurrent:
                mean, self.actor_h = self.actor.step(*o, self.actor_h * keep)
                log_std = self.actor.log_std
            elif self.model_cfg.sde:
                mean, log_std, z = self.actor.sde_dist(*o)
            else:
                mean, log_std = self.actor.dist(*o)
            value, self.critic_h = self._value(obs, self.critic_h)
            if self.model_cfg.sde:
                action = mean + self._sde_noise(z, keep)
            else:
                action = mean + log_std.exp() * self._exploration_noise(mean.shape, keep)
            fields = self.cost_to_go.fields(env) if self.cost_to_go is not None else None  # before any reset
            for k in store:
                store[k][t] = obs[k]
            actions[t], values[t] = action, value
            log_probs[t] = mappo.gaussian_log_prob(action, mean, log_std)
            std_sum += float(log_std.exp().mean())
            if branching:
                means.append(mean)
                log_stds.append(log_std.expand_as(mean))
            # a sampled velocity command goes to the environment as the action its tracking law makes of it
            action_env = self.actor.action_of(action, o[0]) if self.commands else action
            obs_np, reward, done, info = self._env_step(action_env.clamp(-1.0, 1.0).numpy())
            self.obs = to_torch(obs_np)
            if fields is not None:  # slots that reset fly a new scene; the others keep theirs
                c_next = lookup(fields, info.positions_m)  # (B, N) where this step ended, in its own scene
                if done.any():
                    info.final_observation["cost_to_go"] = c_next
                    fields = self.cost_to_go.fields(env)
                    self.obs["cost_to_go"] = torch.from_numpy(lookup(fields, env.pos))
                else:
                    self.obs["cost_to_go"] = torch.from_numpy(c_next)
            if cfg.ppo.cost_to_go_shaping:  # the learner's reward + w (c(s) - gamma c(s')): value_split's rest group
                reward = reward + cfg.ppo.cost_to_go_shaping * (obs["cost_to_go"].numpy() - cfg.ppo.gamma * c_next)
            rewards[t] = torch.from_numpy(self._group_rewards(reward, info).astype(np.float32))
            ends[t] = self.prev_done = torch.from_numpy(done)
            crashed[t] = torch.from_numpy(info.collision_events > 0)
            if danger is not None:
                ramp = np.clip(-info.reward_terms["safety"], 0.0, 1.0)
                danger[t] = torch.from_numpy(np.where(info.collision_events > 0, 1.0, ramp).astype(np.float32))
            if done.any():
                final_value, _ = self._value(to_torch(info.final_observation), self.critic_h)
                next_values[t] = final_value  # used only where ends[t]; see below
                episodes.append(info.episodes)
        self.rollout_std = std_sum / t_len  # the mean action std it sampled with (logged as action_std)
        self.vine_batch = None
        if branching:
            self.vine_batch = self._branch(snaps, scenes, np.stack(near), np.stack(t_env), store,
                                           torch.stack(means), torch.stack(log_stds))
        boot, _ = self._value(self.obs, self.critic_h)
        following = torch.cat([values[1:], boot[None]])
        end_mask = ends.reshape(ends.shape + (1,) * (next_values.dim() - ends.dim()))
        next_values = torch.where(end_mask, next_values, following)
        if cfg.ppo.collision_terminal:  # the learner's return stops at a crash; the flight itself goes on
            next_values = torch.where(crashed, torch.zeros_like(next_values), next_values)
            ends = ends[..., None] | crashed
        return Rollout(store, actions, log_probs, values, next_values, rewards, ends, starts,
                       actor_h0, critic_h0, episodes, danger)

    def _branch(self, snaps: list[dict], scenes: list[list], near: np.ndarray, t_env: np.ndarray,
                store: dict[str, torch.Tensor], means: torch.Tensor, log_stds: torch.Tensor) -> vine.VineBatch | None:
        """ppo.vine_states: the antithetic branch pairs of up to M of the rollout's states where a UAV was near
        something (near [T, B, N], t_env [T, B], means / log_stds [T, B, N, 3]); None when there was none."""
        p = self.cfg.ppo
        k = self.cfg.action_repeat  # the branches' decisions, like the rollout's, hold k control steps
        picks = vine.choose(near, t_env, p.vine_horizon * k, self.world.time.episode_steps, p.vine_states, self.gen)
        if not len(picks):
            return None
        m = len(picks)
        size = min(1 << (m - 1).bit_length(), p.vine_states)  # envs of 2, 4, 8, ... 2M slots, each built once
        picks = picks[np.resize(np.arange(m), size)]  # repeats fill the env's slots
        ti, bi = picks[:, 0], picks[:, 1]
        snap = {key: np.stack([snaps[t][key][b] for t, b in picks]) for key in snaps[0]}
        if size not in self.branch_envs:
            self.branch_envs[size] = BatchedEnv(self.env.scenario, num_envs=2 * size, backend=self.cfg.backend,
                                                world=self.world, nthread=self.cfg.threads)
        policy = lambda o: self.actor.dist(*[o[k] for k in OBSERVATION_KEYS])  # noqa: E731
        value = lambda o: self._value(o, None)[0]  # noqa: E731
        return vine.branch(self.branch_envs[size], snap, [scenes[t][b] for t, b in picks],
                            {k: store[k][ti, bi] for k in OBSERVATION_KEYS}, means[ti, bi], log_stds[ti, bi],
                            torch.from_numpy(near[ti, bi]), policy, value, p.vine_horizon, p.gamma, self.gen,
                            to_torch, hold=p.vine_hold, credit_hold=p.vine_credit_hold, keep=m, repeat=k,
                            tangential=p.vine_tangential)

    # ------------------------------------------------------------------ learning
    def _evaluate_actions(self, ro: Rollout, obs: dict, actions, idx):
        """(new log-prob, entropy, normalised value, mean, the actor's encoding or None) for a minibatch: `idx`
        indexes [T*B] (feed-forward) or B (recurrent: whole sequences, no encoding)."""
        log_std, x = self.actor.log_std, None
        if not self.recurrent:
            o = [obs[k][idx] for k in OBSERVATION_KEYS]
            x = self.actor.encoder(*o)
            (mean, log_std), v = self.actor.dist_of(x, o[0]), self._critic(obs, idx)
            a = actions[idx]
        else:  # whole sequences from the rollout's first state, reset where an episode starts
            ha = ro.actor_h0[idx]
            hc = ro.critic_h0[idx] if self.critic_recurrent else None
            means, vs = [], []
            for t in range(self.cfg.rollout_steps):
                o = [ro.obs[k][t, idx] for k in OBSERVATION_KEYS]
                keep = (~ro.starts[t, idx]).float()[:, None, None]
                m, ha = self.actor.step(*o, ha * keep)
                means.append(m)
                if self.critic_recurrent:
                    vt, hc = self.critic.step(*o, hc * keep)
                    vs.append(vt)
            mean = torch.stack(means)  # [T, b, N, 3]
            if self.critic_recurrent:
                v = torch.stack(vs)
            else:  # a feed-forward critic on all T steps at once
                v = self._critic(ro.obs, (slice(None), idx))
            a = ro.actions[:, idx]
        return mappo.gaussian_log_prob(a, mean, log_std), mappo.gaussian_entropy(log_std, mean.shape[:-1]), v, mean, x

    def _q_terms(self, obs: dict, actions: torch.Tensor, mean: torch.Tensor, returns_n: torch.Tensor,
                 warming: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """ppo.q_gradient on a feed-forward minibatch: (Q's fit loss 1/2 (Q(s, a) - R)^2 on the sampled actions, the
        actor's term -eta Q(s, mean)), R the normalised q_steps-step returns; Q's weights are frozen in the actor's term,
        so the gradient reaches the actor's mean through dQ/da only. The mean is clipped to [-1, 1] as the flown action
        is (with the default tanh squash it never leaves that range)."""
        o = [obs[k] for k in OBSERVATION_KEYS]
        fit = 0.5 * (self.q(*o, actions.clamp(-1.0, 1.0)) - returns_n).pow(2).mean()
        if warming:
            return fit, torch.zeros(())
        self.q.requires_grad_(False)
        climb = -self.cfg.ppo.q_gradient * self.q(*o, mean.clamp(-1.0, 1.0)).mean()
        self.q.requires_grad_(True)
        return fit, climb

    def advantages(self, ro: Rollout) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE advantages [T, B, N] and returns (raw units, [T, B, N] or per reward group [T, B, N, G]): with
        ppo.value_split GAE runs per group and the policy follows their sum."""
        p = self.cfg.ppo
        gamma = p.gamma ** self.cfg.action_repeat
        if not self.value_split:
            return mappo.gae(ro.rewards, ro.values, ro.next_values, ro.ends, gamma, p.gae_lambda)
        groups = [mappo.gae(ro.rewards[..., g], ro.values[..., g], ro.next_values[..., g], ro.ends, gamma,
                            p.gae_lambda) for g in range(ro.rewards.shape[-1])]
        return sum(a for a, _ in groups), torch.stack([r for _, r in groups], dim=-1)

    def learn(self, ro: Rollout) -> dict[str, float]:
        """PPO epochs on one rollout. Returns mean diagnostics."""
        p = self.cfg.ppo
        adv, returns = self.advantages(ro)
        self.value_norm.update(returns)
        ret_n, old_v_n = self.value_norm.normalize(returns), self.value_norm.normalize(ro.values)
        adv_scale = adv.std() + 1e-8
        adv = (adv - adv.mean()) / adv_scale
        total_ret, total_v = (returns.sum(-1), ro.values.sum(-1)) if self.value_split else (returns, ro.values)
        explained = 1.0 - float((total_ret - total_v).var() / (total_ret.var() + 1e-8))
        t_len, b = ro.rewards.shape[:2]
        if self.recurrent:
            flat = lambda x: x  # noqa: E731  sequences are indexed along B, [T, B, ...] kept
            count, pick = b, lambda x, i: x[:, i]  # noqa: E731
        else:
            flat = lambda x: x.reshape((t_len * b,) + x.shape[2:])  # noqa: E731
            count, pick = t_len * b, lambda x, i: x[i]  # noqa: E731
        obs = {k: flat(v) for k, v in ro.obs.items()}
        data = dict(actions=ro.actions, logp=ro.log_probs, adv=adv, ret=ret_n, old_v=old_v_n)
        if self.q is not None:  # Q's targets, on the critic's normalised scale (action_repeat is 1 here)
            data["q_ret"] = ret_n if p.q_steps == 0 else self.value_norm.normalize(mappo.n_step_returns(
                ro.rewards, ro.next_values, ro.ends, p.gamma ** self.cfg.action_repeat, p.q_steps))
        if self.aux is not None:  # the danger to come within each episode
            data["danger"], data["danger_whole"] = mappo.future_max(ro.danger, ro.ends, p.aux_horizon)
        data = {k: flat(v) for k, v in data.items()}
        size = math.ceil(count / p.minibatches)
        warming = self.update < p.critic_warmup_updates  # the actor waits for advantages worth following
        vb = self.vine_batch if p.vine_states and not warming else None
        if vb is not None:  # on the rollout's advantage scale (their mean is 0 by construction: antithetic pairs)
            vine_adv = vb.advantages / adv_scale
        sums: dict[str, float] = {}
        n_mb = 0
        chunks = math.ceil(count / size)
        vine_size = math.ceil(len(vb) / chunks) if vb is not None else 0
        for _ in range(p.epochs):
            perm = torch.randperm(count, generator=self.gen)
            vine_perm = torch.randperm(len(vb), generator=self.gen) if vb is not None else None
            epoch_kl, epoch_mb = 0.0, 0
            for chunk, start in enumerate(range(0, count, size)):
                idx = perm[start:start + size]
                logp, ent, v, mean, encoding = self._evaluate_actions(ro, obs, data["actions"], idx)
                parts = mappo.ppo_loss(logp, pick(data["logp"], idx), pick(data["adv"], idx), v,
                                       pick(data["old_v"], idx), pick(data["ret"], idx), ent, clip=p.clip,
                                       value_clip=p.value_clip, vf_coef=p.vf_coef, ent_coef=p.ent_coef,
                                       huber_delta=p.huber_delta)
                loss = p.vf_coef * parts.value if warming else parts.total
                if vb is not None:  # this minibatch's share of the branch samples, each weighing vine_coef rollout samples
                    vine_idx = vine_perm[chunk * vine_size:(chunk + 1) * vine_size]
                    loss = loss + p.vine_coef * self._vine_loss(vb, vine_adv, vine_idx) / logp.numel()
                if self.aux is not None:
                    aux_loss = self._aux_loss(encoding, data["danger"][idx], data["danger_whole"][idx])
                    loss = loss + p.aux_danger * aux_loss
                    sums["aux_danger"] = sums.get("aux_danger", 0.0) + aux_loss.item()
                if self.q is not None:
                    q_fit, q_climb = self._q_terms({k: x[idx] for k, x in obs.items()}, data["actions"][idx], mean,
                                                   data["q_ret"][idx], warming)
                    loss = loss + q_climb + q_fit  # q_fit's gradient reaches Q alone, q_climb's the actor alone
                    self.q_optimizer.zero_grad(set_to_none=True)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                for group in self.clip_groups:
                    torch.nn.utils.clip_grad_norm_(group, p.max_grad_norm)
                self.optimizer.step()
                if self.q is not None:
                    torch.nn.utils.clip_grad_norm_(self.q.parameters(), p.max_grad_norm)
                    self.q_optimizer.step()
                for name in ("policy", "value", "entropy", "approx_kl", "clip_fraction"):
                    sums[name] = sums.get(name, 0.0) + getattr(parts, name).item()
                n_mb += 1
                epoch_kl, epoch_mb = epoch_kl + parts.approx_kl.item(), epoch_mb + 1
            if p.target_kl is not None and epoch_kl / epoch_mb > p.target_kl:
                break  # the policy moved far enough for this rollout (after CleanRL's target_kl, per epoch mean)
        out = {f"{k}_loss" if k in ("policy", "value") else k: s / n_mb for k, s in sums.items()}
        out["explained_variance"] = explained
        out["action_std"] = self.rollout_std
        out["lr"] = self.optimizer.param_groups[0]["lr"]
        if p.vine_states:
            vb = self.vine_batch
            near_adv = vb.advantages[vb.mask].abs() if vb is not None else torch.zeros(0)
            out["vine_states"] = vb.states if vb is not None else 0
            out["vine_adv"] = float(near_adv.mean()) if len(near_adv) else 0.0
            out["vine_decisive"] = float((near_adv > 25.0).float().mean()) if len(near_adv) else 0.0
        return out

    def _aux_loss(self, encoding: torch.Tensor, danger: torch.Tensor, whole: torch.Tensor) -> torch.Tensor:
        """ppo.aux_danger: the binary cross-entropy of the head's danger logit on the actor's encoding against the
        danger to come (soft targets in [0, 1]), over the UAV-steps whose window is whole."""
        logit = self.aux(encoding).squeeze(-1)
        bce = torch.nn.functional.binary_cross_entropy_with_logits(logit, danger, reduction="none")
        return (bce * whole).sum() / whole.sum().clamp_min(1)

    def _vine_loss(self, vb: vine.VineBatch, adv: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """PPO's clipped surrogate on branch samples idx, summed over the UAVs that were near."""
        mean, log_std = self.actor.dist(*[vb.obs[key][idx] for key in OBSERVATION_KEYS])
        ratio = (mappo.gaussian_log_prob(vb.actions[idx], mean, log_std) - vb.log_probs[idx]).exp()
        return -(mappo.clipped_surrogate(ratio, adv[idx], self.cfg.ppo.clip) * vb.mask[idx].float()).sum()

    def _set_lr(self, lr: float) -> None:
        for opt in (self.optimizer, self.q_optimizer):
            for group in (opt.param_groups if opt is not None else ()):
                group["lr"] = lr

    # ------------------------------------------------------------------ checkpoints
    def payload(self) -> dict:
        return {
            "algo": self.cfg.algo, "model": self.model_cfg.to_dict(), "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(), "optimizer": self.optimizer.state_dict(),
            "value_norm": self.value_norm.state_dict(), "step": self.step, "update": self.update,
            "stage": {"index": self.stage_idx, "scenario": self.cfg.stages[self.stage_idx].scenario,
                      "start_step": self.stage_start, "success_history": list(self.success_history)},
            "train_config": self.cfg.to_dict(), "wall_s": self.wall_s,
            "rng": {"torch": self.gen.get_state()}, "env": _scene_source_state(self.env),
            "distill_round": self.distill_round, "distill_average": self.distill_average.state_dict(),
            **({"q": self.q.state_dict(), "q_optimizer": self.q_optimizer.state_dict()} if self.q else {}),
            **({"aux": self.aux.state_dict()} if self.aux is not None else {}),
        }

    def save(self, name: str = "last.pt") -> Path:
        return save_checkpoint(self.out / name, self.payload())

    def restore(self, path: str | Path) -> None:
        """Continue from a training checkpoint of this run (same algo and model)."""
        ck = load_checkpoint(path)
        for key in ("critic", "optimizer", "value_norm", "update", "stage", "rng", "env"):
            if key not in ck:
                raise CheckpointError(f"{path} is not a training checkpoint (no {key!r}): cannot resume from it")
        check_stage(ck["stage"], self.cfg.stages, path, self.cfg.total_steps)
        if ck["algo"] != self.cfg.algo or saved_model_config(ck, str(path)) != self.model_cfg:
            raise CheckpointError(f"{path}: algo/model {ck['algo']}/{ck['model']} differ from this run's "
                                  f"{self.cfg.algo}/{self.model_cfg.to_dict()}")
        saved_ppo = (ck.get("train_config") or {}).get("ppo") or {}
        for name in ("shared_encoder", "aux_danger"):  # they change the networks the optimiser's state is for
            if bool(saved_ppo.get(name)) != bool(getattr(self.cfg.ppo, name)):
                raise CheckpointError(f"{path} was trained with ppo.{name} = {saved_ppo.get(name, False)}, this run has "
                                      f"{getattr(self.cfg.ppo, name)}: cannot resume across that")
        self.actor.load_state_dict(ck["actor"])
        self.critic.load_state_dict(ck["critic"])
        self.optimizer.load_state_dict(ck["optimizer"])
        saved_lr = self.optimizer.param_groups[0]["lr"]
        lr = learning_rate(self.cfg.ppo, int(ck["step"]), self.cfg.total_steps)
        if self.cfg.ppo.lr_anneal_from is not None:
            self.log(f"resume: [ppo] lr {lr:g} at step {int(ck['step']):,}, on the run's schedule ({self.cfg.ppo.lr:g} "
                     f"-> 0 from lr_anneal_from {self.cfg.ppo.lr_anneal_from:,} to total_steps {self.cfg.total_steps:,})")
        elif saved_lr != lr:
            self.log(f"resume: [ppo] lr {lr:g} from the run's config (the checkpoint's optimiser had {saved_lr:g})")
        self.value_norm.load_state_dict(ck["value_norm"])
        if self.q is not None:
            if "q" not in ck:
                raise CheckpointError(f"{path} has no Q critic (ppo.q_gradient): it was trained without one")
            self.q.load_state_dict(ck["q"])
            self.q_optimizer.load_state_dict(ck["q_optimizer"])
        self._set_lr(lr)  # the run's config sets the rate, not the saved optimisers
        if self.aux is not None:
            self.aux.load_state_dict(ck["aux"])
        self.gen.set_state(ck["rng"]["torch"])
        self.step, self.update, self.wall_s = int(ck["step"]), int(ck["update"]), float(ck.get("wall_s", 0.0))
        st = ck["stage"]
        self.stage_idx, self.stage_start = int(st["index"]), int(st["start_step"])
        self.success_history = list(st["success_history"])
        saved = (ck.get("train_config") or {}).get("distill") or {}
        self.distill_round = int(ck.get("distill_round", saved.get("rounds", 0)))  # older checkpoints: all done
        if ck.get("distill_average"):
            self.distill_average.load_state_dict(ck["distill_average"])
        self._open_env(self.stage_idx, env_state=ck["env"])
        self.log(f"resumed from {path}: step {self.step:,}, update {self.update}, stage {self.stage_idx} "
                 f"({st['scenario']}), {self.wall_s:.0f} s trained before")

    def load_networks(self, path: str | Path) -> int:
        """The actor, critic, value normaliser (and aux head) of a finished run of this network
        (flightgnn.transfer.load_networks); returns its environment steps. The step counter is the caller's."""
        nets = {"actor": self.actor, "critic": self.critic, "value_norm": self.value_norm,
                **({"aux": self.aux} if self.aux is not None else {})}
        flags = {name: getattr(self.cfg.ppo, name) for name in ("shared_encoder", "aux_danger")}
        return transfer.load_networks(nets, self.cfg.algo, self.model_cfg, flags, path)

    def _transfer(self) -> None:
        """encoder_from / networks_from (flightgnn.transfer): the source's steps count in total_steps; a stage's
        own budget counts this run's steps."""
        if self.cfg.encoder_from is not None:
            source, what = self.cfg.encoder_from, "graph encoder"
            self.step = transfer.load_encoder(self.actor, self.model_cfg, resolve_init(source))
        else:
            source, what = self.cfg.networks_from, "actor, critic and value normaliser"
            self.step = self.load_networks(resolve_init(source))
        fixed = sum(s.steps or 0 for s in self.cfg.stages[:-1])
        if self.step + fixed >= self.cfg.total_steps:
            stages = f" and the stages' budgets ({fixed:,})" if fixed else ""
            raise ConfigError(f"{source} has trained {self.step:,} environment steps: they{stages} already reach "
                              f"total_steps {self.cfg.total_steps:,}, which counts the whole chain; give a larger one")
        self.stage_start = self.step
        self.log(f"started from {source}'s {what}: its {self.step:,} environment steps count in this run's budget")

    def _warm_start(self) -> None:
        ws, t0 = self.cfg.warm_start, time.perf_counter()
        self.log(f"warm start: flying {ws.controller} for {ws.rounds} episode(s) on each of the {self.cfg.num_envs} scenes")
        obs = {k: v.numpy() for k, v in self.obs.items()}
        demos, obs = fly_controller(self.env, ws.controller, ws.rounds, self.cfg.ppo.gamma, obs)
        self.obs = to_torch(obs)
        fit = behaviour_clone(self.actor, self.critic, self.value_norm, demos, ws, self.gen)
        self.step += demos.env_steps
        self.wall_s += time.perf_counter() - t0
        self.log(f"warm start: cloned {ws.controller} from {demos.env_steps:,} environment steps "
                 f"(counted in the budget); actor MSE {fit['actor_mse_first']:.4f} -> {fit['actor_mse_last']:.4f}, "
                 f"value MSE {fit['value_mse_first']:.3f} -> {fit['value_mse_last']:.3f} (normalised), "
                 f"{self.wall_s:.0f} s")

    def _distill(self, start_round: int = 0) -> None:
        """DAgger rounds (flightgnn.distill) before PPO; last.pt after every round, so a run interrupted
        during distillation resumes at its next round (with an empty buffer)."""
        dc = self.cfg.distill
        self.log(f"distill: rounds {start_round}..{dc.rounds - 1} of DAgger from the {dc.teacher} controller on "
                 f"the {self.cfg.num_envs} training scenes of {self.cfg.stages[0].scenario}")
        path = self.out / "distill.csv"
        fields = ("round", "beta", "env_steps", "buffer", "loss", "student_success", "student_collision",
                  "student_episodes", "step", "wall_s", "memory_loss", "choice_loss")
        if start_round == 0 or not path.exists():
            path.write_text(",".join(fields) + "\n")
        else:  # a resumed run keeps the columns its file has (older files lack memory_loss, choice_loss)
            fields = tuple(path.read_text().splitlines()[0].split(","))
        t0 = time.perf_counter()

        def on_round(r: int, env_steps: int, obs: dict, row: dict) -> None:
            nonlocal t0
            self.step += env_steps
            self.wall_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            self.obs = to_torch(obs)
            self.distill_round = r + 1
            with path.open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=fields, extrasaction="ignore").writerow(
                    {**row, "step": self.step, "wall_s": round(self.wall_s, 1)})
            self.save()

        if dc.average_from is None or dc.average_from >= start_round:  # the mean starts (again) in these rounds
            self.distill_average = WeightAverage()
        elif self.distill_average.count != start_round - dc.average_from:
            raise ConfigError(f"[distill] average_from = {dc.average_from}, but this run's last.pt holds the mean of "
                              f"{self.distill_average.count} round(s), not of rounds {dc.average_from}..{start_round - 1}: "
                              f"set average_from >= {start_round} (the next round) to start the mean there")
        obs = {k: v.numpy() for k, v in self.obs.items()}
        distill(self.env, obs, self.actor, self.critic, self.value_norm, dc, self.cfg.ppo.gamma, self.cfg.seed,
                log=self.log, start_round=start_round, on_round=on_round, average=self.distill_average)
        self.save("distilled.pt")
        self.log(f"distill: done at step {self.step:,} (the flights count in the budget), {self.wall_s:.0f} s; wrote "
                 f"{path}, {self.out / 'distilled.pt'} (before PPO) and last.pt")

    # ------------------------------------------------------------------ curriculum
    def _stage_done(self) -> bool:
        return stage_done(self.cfg.stages, self.stage_idx, self.step - self.stage_start, self.success_history)

    def _advance_stage(self) -> None:
        done = self.cfg.stages[self.stage_idx]
        self.save(stage_checkpoint_name(self.stage_idx, done.scenario))
        self.stage_idx += 1
        self.stage_start = self.step
        self.success_history = []
        self._open_env(self.stage_idx)
        self.log(f"step {self.step:,}: stage {self.stage_idx - 1} ({done.scenario}) done -> stage "
                 f"{self.stage_idx} ({self.cfg.stages[self.stage_idx].scenario})")

    # ------------------------------------------------------------------ loop
    def run(self, resume: bool = False, max_updates: int | None = None) -> dict:
        """Train to total_steps (or max_updates more updates). Returns the last logged row."""
        self.out.mkdir(parents=True, exist_ok=True)
        last = self.out / "last.pt"
        resumed = resume and last.exists()
        if resumed:
            self.restore(last)
            if self.step >= self.cfg.total_steps:
                self.log(f"step {self.step:,} already reaches total_steps {self.cfg.total_steps:,}: nothing to train "
                         f"(a larger --total-steps goes on)")
            # a checkpoint from a stage's last logged round (a run that ended there, or a config whose budget
            # was cut) changes stage before training on; never one from distillation or a stage just entered
            if self.step < self.cfg.total_steps and self.success_history and self._stage_done():
                self._advance_stage()
        else:
            if resume:
                self.log(f"--resume: no checkpoint at {last}, starting from step 0")
            if self.cfg.encoder_from is not None or self.cfg.networks_from is not None:
                self._transfer()  # before the scenes are built: a source that does not fit fails at once
            self._open_env(0)
            if self.cfg.warm_start is not None:
                self._warm_start()
            if self.cfg.distill is not None and self.cfg.distill.init_from is not None:
                self.step = init_student(self.actor, self.model_cfg, resolve_init(self.cfg.distill.init_from))
                self.log(f"distill: student initialised from {self.cfg.distill.init_from}; its {self.step:,} "
                         f"environment steps count in this run's budget")
        # the log drops what an interrupted run wrote after its checkpoint before anything is trained again
        logger = _Logs(self.out, self.use_tb, fields=self.csv_fields, from_step=self.step if resumed else -1)
        bar = None
        try:
            # written first, so that a run interrupted even during distillation resumes with `--resume` alone
            (self.out / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=2) + "\n")
            if self.cfg.distill is not None and self.distill_round < self.cfg.distill.rounds:
                self._distill(start_round=self.distill_round)
            bar = _bar(self.cfg.total_steps, self.step, self.progress)
            since_ckpt, episodes, diag_rows, row = 0, [], [], {}
            t_mark, steps_mark = time.perf_counter(), self.step
            updates = 0
            # past total_steps the loop runs on to the end of the episodes under way, so that every run ends
            # on a checkpoint (checkpoints fall on episode ends)
            while ((self.step < self.cfg.total_steps or not bool(self.prev_done.all()))
                   and (max_updates is None or updates < max_updates)):
                t0 = time.perf_counter()
                self._set_lr(learning_rate(self.cfg.ppo, self.step, self.cfg.total_steps))
                ro = self.collect()
                diag_rows.append(self.learn(ro))
                flown = self.cfg.steps_per_update + (self.vine_batch.env_steps if self.vine_batch is not None else 0)
                self.step += flown
                self.update += 1
                updates += 1
                since_ckpt += flown
                episodes += ro.episodes
                self.wall_s += time.perf_counter() - t0
                if bar is not None:
                    bar.update(flown)
                if not bool(self.prev_done.all()):
                    continue  # mid-episode: log, checkpoint and change stage only on episode ends
                now = time.perf_counter()
                row = self._row(concat_stats(episodes), diag_rows, (self.step - steps_mark) / (now - t_mark))
                t_mark, steps_mark, episodes, diag_rows = now, self.step, [], []
                self.success_history.append(row["success_rate"])
                logger.write(row)
                if bar is not None:
                    bar.set_postfix(sps=f"{row['steps_per_s']:.0f}", rew=f"{row['ep_reward']:.1f}",
                                    succ=f"{row['success_rate']:.2f}", coll=f"{row['collision_rate']:.2f}",
                                    stage=row["scenario"])
                if self.step < self.cfg.total_steps and self._stage_done():  # before the checkpoint, so
                    self._advance_stage()  # that a resume from it goes on in the new stage
                if since_ckpt >= self.cfg.checkpoint_every_steps or self.step >= self.cfg.total_steps:
                    self.save()
                    since_ckpt = 0
            if bool(self.prev_done.all()):
                self.save()
                if self.step >= self.cfg.total_steps:
                    self.save("final.pt")
                    if self.step > self.cfg.total_steps:
                        self.log(f"ran on past --total-steps {self.cfg.total_steps:,} to step {self.step:,}, the end "
                                 f"of the episodes under way (checkpoints fall on episode ends)")
        finally:
            logger.close()
            if bar is not None:
                bar.close()
        return row

    def _row(self, stats: EpisodeStats, diags: list[dict], sps: float) -> dict:
        row = episode_row(stats, self.step, self.update, self.stage_idx, self.cfg.stages[self.stage_idx].scenario,
                          self.wall_s, sps)
        for k in self.csv_fields[len(row):]:
            row[k] = float(np.mean([d[k] for d in diags]))
        return row

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
        self._close_branch_envs()


def stage_checkpoint_name(index: int, scenario: str) -> str:
    """The checkpoint written when stage `index` ends: stage1_medium.pt (a scenario file: its stem)."""
    return f"stage{index}_{Path(scenario).stem}.pt"


def check_stage(saved: dict, stages: tuple[Stage, ...], path, total_steps: int) -> None:
    """Refuse a checkpoint saved in stage i unless this run's curriculum has the same scenario at index i, and
    unless the fixed budgets of stage i onwards, counted from the step stage i began at (which includes the
    steps of a run it was started from), leave the last stage some of total_steps."""
    i = int(saved["index"])
    if not 0 <= i < len(stages) or saved["scenario"] != stages[i].scenario:
        raise CheckpointError(f"{path} was saved in stage {i} ({saved['scenario']}); this run's stages "
                              f"{[s.scenario for s in stages]} do not have it at index {i}: cannot resume")
    ahead = stages[i:-1]
    if ahead and all(s.steps is not None for s in ahead):
        end = int(saved["start_step"]) + sum(s.steps for s in ahead)
        if end >= total_steps:
            raise ConfigError(f"{path}: stage {i} ({saved['scenario']}) began at step {int(saved['start_step']):,}; "
                              f"with its and the later stages' budgets the last stage would begin at step {end:,}, "
                              f"and total_steps is {total_steps:,}: nothing would be left for "
                              f"{stages[-1].scenario} (give a larger --total-steps)")


def stage_done(stages: tuple[Stage, ...], index: int, ran: int, success_history: list[float]) -> bool:
    """Whether stage `index`, after `ran` environment steps in it, is over (the module docstring's criterion);
    `success_history` holds its logged rounds' training success rates. The last stage never ends here."""
    stage = stages[index]
    if index == len(stages) - 1:
        return False
    if stage.steps is not None and ran >= stage.steps:
        return True
    if stage.success_threshold is not None and ran >= stage.min_steps and len(success_history) >= stage.window:
        return float(np.mean(success_history[-stage.window:])) >= stage.success_threshold
    return False


def episode_row(stats: EpisodeStats, step: int, update: int, stage: int, scenario: str, wall_s: float,
                steps_per_s: float) -> dict:
    """The log columns every trainer shares (CSV_FIELDS up to avg_collision_count) for one logging round."""
    m = summarize(stats)
    return {"step": step, "update": update, "stage": stage, "scenario": scenario, "wall_s": round(wall_s, 2),
            "steps_per_s": round(steps_per_s, 1), "episodes": m["episodes"], "ep_reward": m["avg_reward"],
            "success_rate": m["success_rate"], "collision_rate": m["collision_rate"],
            "avg_collision_count": m["avg_collision_count"]}


class _Logs:
    """progress.csv (appended across resumes) and TensorBoard scalars under tb/; `fields` are the CSV columns.

    Rows of an existing progress.csv past `from_step` (the step a resumed run goes on from; -1 for a new run) are dropped
    first: they were logged after the last checkpoint of an interrupted run, which the resumed run logs
    again, so each step appears once."""

    def __init__(self, out: Path, tensorboard: bool, fields: tuple[str, ...] = CSV_FIELDS, from_step: int = 0):
        path = out / "progress.csv"
        if path.exists() and path.stat().st_size:
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= from_step]
            with path.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
                writer.writeheader()
                writer.writerows(rows)
        new = not path.exists() or path.stat().st_size == 0
        self._file = path.open("a", newline="")
        self._csv = csv.DictWriter(self._file, fieldnames=fields)
        if new:
            self._csv.writeheader()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(out / "tb"))

    def write(self, row: dict) -> None:
        self._csv.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._file.flush()
        if self._tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k not in ("step",):
                    self._tb.add_scalar(f"train/{k}", v, row["step"])

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def _bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, desc="train", smoothing=0.05)


def train(cfg: TrainConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
          tensorboard: bool = True, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) a training run in out_dir; returns the last logged row."""
    trainer = Trainer(cfg, out_dir, progress=progress, log=log, tensorboard=tensorboard)
    try:
        return trainer.run(resume=resume)
    finally:
        trainer.close()
