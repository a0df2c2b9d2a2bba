"""RMADDPG and RMATD3: the recurrent off-policy baselines of the paper's Table 3 (DESIGN §6-§7).

Both learn one deterministic recurrent actor a_i = mu(o_i | h_i), shared by all UAVs (`flightgnn.nets.
RecurrentActor`: MLP + GRU on the flat padded observation, tanh output), and centralised recurrent critics
Q_i(h_i, o_i, a_1..a_N) (`CentralQ`: a GRU over the joint observations (o_i || o_1 || ... || o_N), the joint
action joining after it, as in DDPG's and RDPG's critics), one value per UAV
because rewards are per UAV. With s = reward_scale and primes for target networks:

RMADDPG (Lowe et al. 2017, MADDPG; recurrent as in Wang et al. 2020, R-MADDPG):
    y_t   = s r_t + gamma Q'(o_{t+1}, mu'(o_{t+1}))            (n_step > 1: R2D2's n-step form, n_step_targets)
    L_Q   = mean (Q(o_t, a_t) - y_t)^2                       a_t: the executed actions from the replay
    L_mu  = -mean_i Q_i(o_t, a_1 .. mu(o_t,i) .. a_N)        only UAV i's own action carries the gradient
            + action_reg mean(u^2)                           u: the actor's pre-tanh output (Lowe et al.'s code)
RMATD3 (Fujimoto et al. 2018, TD3; Ackermann et al. 2019, MATD3) adds
    twin critics        y_t = s r_t + gamma min_k Q'_k(o_{t+1}, a'), both critics regress on y_t
    target smoothing    a' = clip(mu'(o_{t+1}) + clip(eps, -c, c), -1, 1),  eps ~ N(0, sigma'^2)
    delayed updates     the actor and the targets move once every `policy_delay` critic updates.
Reward groups (`reward_split`, off by default; van Seijen et al. 2017's Hybrid Reward Architecture): the
critics get one head per named reward term (weighted as in the reward) and one for the rest, each regressed
on its own n-step target y^g with the same target action, and the actor climbs their sum, so the objective
is the reward's; `twin_min` takes every group from the critic with the smaller total. Why: the collision
term is -100 on rare steps and the safety term lives within 0.4 m of a box; in one head their TD errors
sit under those of the dense movement, orientation and wait terms.
Event replay (`event_share`, off by default): that share of each batch is drawn from the windows whose
trained steps hold a collision event (`flightgnn.replay`), the rest uniformly. Why: those windows are
rare once a learner avoids most boxes (an event is one step of a colliding flight), so both the critic's
fit and the actor's climb are averaged almost entirely over states far from any box; drawing them more
often is prioritised replay (Schaul et al. 2016) by event instead of by TD error. With `event_weights`
the critics' squared errors carry each window's importance weight, so that in expectation (up to the
constant factor 1 - f) they fit the uniform replay, PER's correction; the actor climbs Q on the drawn
states unweighted. Without them (`event_weights = false`) the critics fit the drawn mixture (README,
"Collisions drawn more often").
Targets follow by Polyak averaging, theta' <- (1 - tau) theta' + tau theta, after each actor update.
Episodes end by truncation only (DESIGN §3), so every target bootstraps; there is no terminal state.
The critics' recurrence runs over observations only, so Q'(o_{t+1}, a') reads the target critic's state
after o_{t+1} and the actor loss reads critic 1's states of the same update's pass (detached); the trained
action replaces only the current step's own action.

Status: the README ("The off-policy baselines learn") gives what they learn on the tiny task and on easy.

Sequences: burn-in (R2D2, Kapturowski et al. 2019), not stored hidden states. A stored state was produced
by an older actor, and there are up to six recurrent networks here (actor, critics and their targets)
whose states would all go stale; burn-in recomputes every one of them with the current weights from the
`burn_in` steps before each trained window (no gradient through them), and a window near an episode's
start begins from the zero state exactly where the episode began (`flightgnn.replay`). The cost is
burn_in extra forward steps per window.

Exploration: Gaussian noise N(0, explore_noise^2) on the actor's output, clipped to [-1, 1]; uniform
random actions for the first `warmup_steps` environment steps. The checkpoint's actor `log_std` is
log(explore_noise) (never trained), so `flightgnn evaluate --stochastic` flies with the training noise.

Curriculum: the stages and their end criterion are MAPPO's (`flightgnn.train.stage_done`). A new stage
replaces the scenes and keeps the networks, optimisers and replay; the earlier stage's episodes age out of
the replay as the new ones fill it. Every stage must fly the same number of UAVs (one centralised critic).
A criterion's `window` counts logged rounds, which are num_envs x 250 steps: 32 scenes' episodes here
against MAPPO's 80, so the same window averages fewer episodes.

Shared with MAPPO (`flightgnn.train`): BatchedEnv and its scene-source checkpoint state, Stage /
parse_steps, the stage criterion, the progress.csv + TensorBoard logger (the episode columns of CSV_FIELDS,
then off-policy diagnostics), the progress bar, and `flightgnn.checkpoint` — so `flightgnn evaluate --checkpoint`,
`load_actor` and `load_policy` read these checkpoints unchanged. Checkpoints fall on episode ends (all
slots reset together) and the replay buffer is saved beside `last.pt` as `last.replay.pt`, tagged with
the step; `--resume` restores both, or logs that the buffer was not restored and why, and then refills it
(no updates until it holds warmup_steps again).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from flightgnn import reward as reward_fn
from flightgnn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, saved_model_config
from flightgnn.config import PRESET_DIR, ConfigError, load_scenario, load_world, read_toml
from flightgnn.env import BatchedEnv
from flightgnn.metrics import EpisodeStats, concat_stats
from flightgnn.nets import ACTION_DIM, OFFPOLICY_ALGOS, FlatEncoder, ModelConfig, build_actor, edges_from_nodes
from flightgnn.observation import F_EGO, F_NODE, flat_observation_size, flatten_observation
from flightgnn.replay import SequenceReplay, load_replay, save_replay
from flightgnn.train import (CSV_FIELDS, Stage, _bar, _Logs, _restore_scene_source, _scene_source_state, episode_row,
                             check_stage, parse_steps, stage_checkpoint_name, stage_done)

OFFPOLICY_CSV_FIELDS = CSV_FIELDS[: CSV_FIELDS.index("avg_collision_count") + 1] + (
    "critic_loss", "actor_loss", "q_mean", "updates_per_s", "replay_steps")
REPLAY_FILE = "last.replay.pt"


# ---------------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class OffPolicyHyper:
    lr_actor: float
    lr_critic: float
    gamma: float
    tau: float  # Polyak rate
    reward_scale: float  # the critics learn s * r (the greedy action is unchanged)
    batch_size: int  # sequences per update
    seq_len: int  # trained steps per sequence
    burn_in: int  # steps before them that only warm up the recurrent states
    buffer_episodes: int  # replay capacity, in episodes of one scene (all its UAVs)
    warmup_steps: int  # environment steps of uniform random actions; updates wait for this many in the buffer
    env_steps_per_update: int  # environment steps collected per gradient update
    explore_noise: float  # std of the Gaussian exploration noise on [-1, 1] actions
    twin_critics: bool
    target_noise: float  # target policy smoothing std (0: none)
    target_noise_clip: float
    policy_delay: int  # critic updates per actor (and target) update
    max_grad_norm: float
    action_reg: float  # weight of mean(pre-tanh action^2) in the actor loss (MADDPG's; keeps tanh unsaturated)
    critic_hidden: int = 128  # width of the critics' two ReLU layers over (GRU state, own observation, joint action)
    n_step: int = 1  # TD targets over n rewards (fewer at a window's end), as R2D2; 1 = the papers' one-step
    reward_split: tuple[str, ...] = ()  # reward terms (flightgnn.reward.TERMS) with a Q head each; the rest one more
    event_share: float = 0.0  # share of each batch drawn over the windows with a collision event (0: uniform)
    event_weights: bool = True  # weight the critics' loss by the draw's importance weights (PER's correction)

    def __post_init__(self) -> None:
        object.__setattr__(self, "reward_split", tuple(self.reward_split))  # a list from TOML or config.json
        reward_fn.check_split(self.reward_split, "reward_split")
        if len(self.reward_split) == len(reward_fn.TERMS):
            raise ConfigError("reward_split names every reward term: leave one out for the rest's head")


@dataclass(frozen=True)
class OffPolicyConfig:
    algo: str
    total_steps: int
    num_envs: int
    seed: int
    scene_pool: int
    pool_refresh: float
    backend: str
    threads: int
    checkpoint_every_steps: int
    save_replay: bool  # write last.replay.pt beside each last.pt (so --resume keeps the buffer)
    hp: OffPolicyHyper
    model: dict
    stages: tuple[Stage, ...]
    scenario_overrides: dict = field(default_factory=dict)  # e.g. {"num_uavs": 1} (tests only)

    def __post_init__(self) -> None:
        if self.algo not in OFFPOLICY_ALGOS:
            raise ConfigError(f"off-policy algo must be one of {list(OFFPOLICY_ALGOS)}, got {self.algo!r}")
        if not self.stages:
            raise ConfigError("at least one stage is needed")
        uavs = {load_scenario(st.scenario, **self.scenario_overrides).num_uavs for st in self.stages}
        if len(uavs) != 1:  # one replay and one centralised critic across the stages
            raise ConfigError(f"every curriculum stage must fly the same number of UAVs, got {sorted(uavs)}")
        if self.total_steps < 1 or self.num_envs < 1:
            raise ConfigError("total_steps and num_envs must be >= 1")
        hp = self.hp
        if hp.seq_len < 1 or hp.burn_in < 0 or hp.batch_size < 1 or hp.policy_delay < 1:
            raise ConfigError("seq_len, batch_size, policy_delay must be >= 1 and burn_in >= 0")
        if hp.n_step < 1:
            raise ConfigError(f"n_step must be >= 1, got {hp.n_step}")
        if hp.env_steps_per_update < 1:
            raise ConfigError(f"env_steps_per_update must be >= 1, got {hp.env_steps_per_update}")
        if not 0.0 <= hp.event_share < 1.0:
            raise ConfigError(f"event_share must be in [0, 1), got {hp.event_share}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "OffPolicyConfig":
        d = dict(d)
        d["hp"] = OffPolicyHyper(**d["hp"])
        d["stages"] = tuple(Stage(**s) for s in d["stages"])
        return cls(**d)


def load_offpolicy_config(algo: str, stages: tuple[Stage, ...], preset: str | Path | None = None,
                          **overrides: Any) -> OffPolicyConfig:
    """An OffPolicyConfig from `presets/offpolicy.toml` (or `preset`): [run], [offpolicy], [algo.<algo>],
    [model]; keyword overrides go to the run or to the hyper-parameters by name (None: keep)."""
    data = read_toml(Path(preset) if preset else PRESET_DIR / "offpolicy.toml")
    run = dict(data["run"])
    for k in ("total_steps", "checkpoint_every_steps"):
        run[k] = parse_steps(run[k])
    hp = {**data["offpolicy"], **data["algo"].get(algo, {})}
    hp["warmup_steps"] = parse_steps(hp["warmup_steps"])
    hp_names = {f.name for f in dataclasses.fields(OffPolicyHyper)}
    hp.update({k: v for k, v in overrides.items() if k in hp_names and v is not None})
    run.update({k: v for k, v in overrides.items() if k not in hp_names and v is not None})
    run.setdefault("model", dict(data.get("model", {})))
    try:
        return OffPolicyConfig(algo=algo, hp=OffPolicyHyper(**hp), stages=tuple(stages), **run)
    except TypeError as e:
        raise ConfigError(f"off-policy preset: {e}") from None


# ---------------------------------------------------------------------------------------------- math
@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- (1 - tau) theta' + tau theta, for every parameter of `target` (same architecture)."""
    for tp, sp in zip(target.parameters(), source.parameters(), strict=True):
        tp.lerp_(sp, tau)


def smoothed_target_action(mu: torch.Tensor, noise_std: float, noise_clip: float,
                           generator: torch.Generator) -> torch.Tensor:
    """TD3's target policy smoothing: clip(mu + clip(eps, -c, c), -1, 1), eps ~ N(0, noise_std^2)."""
    eps = (torch.randn(mu.shape, generator=generator) * noise_std).clamp(-noise_clip, noise_clip)
    return (mu + eps).clamp(-1.0, 1.0)


def td_target(rewards: torch.Tensor, next_q: torch.Tensor, gamma: float, reward_scale: float) -> torch.Tensor:
    """y = s r + gamma Q'(next): every step bootstraps (episodes end by truncation only). [..] -> [..]."""
    return reward_scale * rewards + gamma * next_q


def n_step_targets(rewards: torch.Tensor, next_q: torch.Tensor, gamma: float, reward_scale: float,
                   n: int) -> torch.Tensor:
    """n-step targets over a window of L trained steps: rewards (L, ...) r_t, next_q (L, ...) Q'(o_{t+1}).

    y_t = sum_{k<m} gamma^k s r_{t+k} + gamma^m Q'(o_{t+m}),  m = min(n, L - t): a step near the window's end
    bootstraps sooner (windows never cross an episode boundary, so every r_{t+k} is of the same episode).
    n = 1 is `td_target`.
    """
    length = rewards.shape[0]
    y = torch.empty_like(next_q)
    for t in range(length):
        m = min(n, length - t)
        discounts = gamma ** torch.arange(m, dtype=rewards.dtype).reshape((m,) + (1,) * (rewards.dim() - 1))
        y[t] = reward_scale * (discounts * rewards[t:t + m]).sum(0) + gamma**m * next_q[t + m - 1]
    return y


def twin_min(next_q: torch.Tensor, grouped: bool) -> torch.Tensor:
    """TD3's clipped double Q over the K target critics' values (K, ...) -> (...). With reward groups
    (K, ..., G) each sample takes every group from the critic whose total is the smaller (the target of the
    summed Q is then TD3's), not a per-group minimum, which would sum to less than either critic's value."""
    if not grouped:
        return next_q.min(0).values
    pick = next_q.sum(-1).argmin(0)  # (...)
    return next_q.gather(0, pick[None, ..., None].expand((1,) + next_q.shape[1:])).squeeze(0)


def total_q(q: torch.Tensor, grouped: bool) -> torch.Tensor:
    """Q over all reward groups: (..., G) summed, or the single head's (...) as it is."""
    return q.sum(-1) if grouped else q


def own_action_substituted(actions: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
    """The joint action each UAV's critic sees in MADDPG's actor loss: (..., N, 3) buffer actions and
    (..., N, 3) policy actions -> (..., N_i, N_j, 3), entry [i, j] = own[i] if i == j else actions[j]."""
    n = actions.shape[-2]
    eye = torch.eye(n, dtype=torch.bool)[:, :, None]  # (N, N, 1)
    return torch.where(eye, own.unsqueeze(-2), actions.unsqueeze(-3))


def joint_of(actions: torch.Tensor) -> torch.Tensor:
    """The same joint action for every UAV's critic: (..., N, 3) -> (..., N, N, 3)."""
    n = actions.shape[-2]
    return actions.unsqueeze(-3).expand(actions.shape[:-2] + (n, n, actions.shape[-1]))


# ---------------------------------------------------------------------------------------------- networks
def split_flat(flat: torch.Tensor, num_slots: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse of `flatten_observation`: (..., F) -> ego (..., 6), nodes (..., K, 14), mask (..., K) float."""
    ego = flat[..., :F_EGO]
    nodes = flat[..., F_EGO: F_EGO + num_slots * F_NODE].unflatten(-1, (num_slots, F_NODE))
    return ego, nodes, flat[..., F_EGO + num_slots * F_NODE:]


def graph_of(flat: torch.Tensor, num_slots: int) -> tuple[torch.Tensor, ...]:
    """(ego, nodes, edges, mask bool) of flat observations, for the graph actor."""
    ego, nodes, mask = split_flat(flat, num_slots)
    return ego, nodes, edges_from_nodes(nodes), mask > 0.5


def _unroll(cell: nn.GRUCell, x: torch.Tensor, starts: torch.Tensor, h0: torch.Tensor | None = None) -> torch.Tensor:
    """GRU states after each step: x (T, B, N, d_in), starts (T, B) (the state is reset to 0 before such a
    step), h0 (B, N, d) the state before step 0 (default 0) -> (T, B, N, d)."""
    t_len, b, n = x.shape[:3]
    h = x.new_zeros(b * n, cell.hidden_size) if h0 is None else h0.reshape(b * n, cell.hidden_size)
    keep = (~starts).to(x.dtype).repeat_interleave(n, dim=1)[..., None]  # (T, B*N, 1)
    out = []
    for t in range(t_len):
        h = cell(x[t].reshape(b * n, -1), h * keep[t])
        out.append(h)
    return torch.stack(out).reshape(t_len, b, n, cell.hidden_size)


def _burn_in_then_train(embed: Callable[[slice], torch.Tensor], cell: nn.GRUCell, starts: torch.Tensor,
                        burn_in: int) -> torch.Tensor:
    """States after each step (T, B, N, d) of a window whose first `burn_in` steps run without gradient
    (R2D2's burn-in: the loss never reaches back into it). embed(time slice) -> (t, B, N, d_in) inputs."""
    if not burn_in:
        return _unroll(cell, embed(slice(None)), starts)
    with torch.no_grad():
        warm = _unroll(cell, embed(slice(0, burn_in)), starts[:burn_in])
    return torch.cat([warm, _unroll(cell, embed(slice(burn_in, None)), starts[burn_in:], h0=warm[-1])])


def unroll_actor(actor: nn.Module, flat_obs: torch.Tensor, starts: torch.Tensor, burn_in: int = 0) -> torch.Tensor:
    """Deterministic actions of the actor over a window: flat_obs (T, B, N, F), starts (T, B) -> (T, B, N, 3);
    the same math as stepping `actor.step` (or `actor.mean`, feed-forward) from a zero state (tested), batched
    over T."""
    return actor_output(actor, flat_obs, starts, burn_in)[0]


def actor_output(actor: nn.Module, flat_obs: torch.Tensor, starts: torch.Tensor,
                 burn_in: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(actions, the head's pre-activations u, the action-regularised quantity), (T, B, N, 3) each: the
    actions are tanh(u), turned back into the world frame for a graph actor in the target frame
    ([model] target_frame). A feed-forward graph actor ([model] graph_actor) reads each step on its own: no
    state, so no burn-in either."""
    num_slots = (flat_obs.shape[-1] - F_EGO) // (F_NODE + 1)
    if not actor.recurrent:
        graph = graph_of(flat_obs, num_slots)
        pre = actor.head(actor.encoder(*graph))
        return actor.to_world(torch.tanh(pre), graph[0]), pre

    def embed(ts: slice) -> torch.Tensor:
        return torch.tanh(actor.core.mlp(actor.flat(*split_flat(flat_obs[ts], num_slots))))

    pre = actor.core.head(_burn_in_then_train(embed, actor.core.gru, starts, burn_in))
    return torch.tanh(pre), pre


class CentralQ(nn.Module):
    """Centralised recurrent critic Q_i(h_t, a_1..a_N), one value per UAV (one per reward group with
    heads > 1), shared parameters.

    Recurrent part, over observations only: z_i = (o_i || o_1 || ... || o_N), scaled as the actor's
    (`FlatEncoder`), e_i = tanh(W z_i + b) -> GRU cell -> h_i. W z_i is computed blockwise,
    W = [A_own | A_1 | ... | A_N]: W z_i = A_own o_i + sum_j A_j o_j, where the sum is the same for every i
    (computed once per scene and step): the same numbers as nn.Linear on the explicit concatenation (tested).
    Value part: Q_i = MLP(h_i || x_i || a_i^(i) || a_1^(i) .. a_N^(i)), x_i the own scaled observation, two
    ReLU layers of `head_hidden`, where
    a_j^(i) is the action of UAV j shown to UAV i's critic (`joint_of`, `own_action_substituted`).

    The actions enter after the recurrence, as in DDPG's critic (Lillicrap et al. 2016: actions join at the
    second layer) and RDPG's Q(h_t, a_t) (Heess et al. 2015): dQ/da is then an MLP's gradient that can turn
    with the state, not one tanh layer's seen through a GRU's gates.
    """

    def __init__(self, cfg: ModelConfig, num_uavs: int, head_hidden: int, heads: int = 1):
        super().__init__()
        self.heads = heads
        self.flat = FlatEncoder(cfg)
        self.num_slots, self.num_uavs = cfg.num_slots, num_uavs
        self.weight = nn.Parameter(torch.empty(cfg.hidden, (num_uavs + 1) * self.flat.size))
        self.bias = nn.Parameter(torch.zeros(cfg.hidden))
        nn.init.orthogonal_(self.weight, math.sqrt(2))
        self.gru = nn.GRUCell(cfg.hidden, cfg.hidden)
        self.q = nn.Sequential(nn.Linear(cfg.hidden + self.flat.size + (num_uavs + 1) * ACTION_DIM, head_hidden), nn.ReLU(),
                               nn.Linear(head_hidden, head_hidden), nn.ReLU(), nn.Linear(head_hidden, heads))

    def embed(self, flat_obs: torch.Tensor) -> torch.Tensor:
        """e_i: flat_obs (..., N, F) -> (..., N, hidden)."""
        n, f, d = self.num_uavs, self.flat.size, self.weight.shape[0]
        x = self.flat(*split_flat(flat_obs, self.num_slots))  # (..., N, f) scaled
        blocks = self.weight.reshape(d, n + 1, f)  # [:, 0] own, [:, 1 + j] UAV j
        out = x @ blocks[:, 0].T + torch.einsum("...jf,djf->...d", x, blocks[:, 1:]).unsqueeze(-2)
        return torch.tanh(out + self.bias)

    def embed_reference(self, flat_obs: torch.Tensor) -> torch.Tensor:
        """`embed` as nn.Linear on the explicit concatenation z_i (for tests)."""
        x = self.flat(*split_flat(flat_obs, self.num_slots))
        z = torch.cat([x, x.flatten(-2).unsqueeze(-2).expand(x.shape[:-1] + (-1,))], dim=-1)
        return torch.tanh(z @ self.weight.T + self.bias)

    def unroll(self, flat_obs: torch.Tensor, starts: torch.Tensor, burn_in: int = 0) -> torch.Tensor:
        """States after each step from a zero state: (T, B, N, F), starts (T, B) -> (T, B, N, hidden); the
        first `burn_in` steps without gradient."""
        return _burn_in_then_train(lambda ts: self.embed(flat_obs[ts]), self.gru, starts, burn_in)

    def value(self, flat_obs: torch.Tensor, h: torch.Tensor, joint: torch.Tensor) -> torch.Tensor:
        """Q from the current observations (..., N, F), states h (..., N, hidden) and the joint actions shown
        to each UAV (..., N, N, 3) -> (..., N), or (..., N, G) with G > 1 heads (one per reward group)."""
        x = self.flat(*split_flat(flat_obs, self.num_slots))  # (..., N, f): own observation, scaled
        own = joint.diagonal(dim1=-3, dim2=-2).movedim(-1, -2)  # (..., N, 3): a_i^(i)
        q = self.q(torch.cat([h, x, own, joint.flatten(-2)], dim=-1))
        return q.squeeze(-1) if self.heads == 1 else q


# ---------------------------------------------------------------------------------------------- trainer
class OffPolicyTrainer:
    """Training state of an RMADDPG / RMATD3 run (networks, targets, optimisers, replay, env, counters)."""

    def __init__(self, cfg: OffPolicyConfig, out_dir: str | Path, *, progress: bool = True,
                 log: Callable[[str], None] = print, tensorboard: bool = True):
        self.cfg, self.out, self.log, self.progress, self.use_tb = cfg, Path(out_dir), log, progress, tensorboard
        self.world = load_world()
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        hp, sensing = cfg.hp, self.world.sensing
        self.num_uavs = load_scenario(cfg.stages[0].scenario, **cfg.scenario_overrides).num_uavs
        self.model_cfg = ModelConfig(algo=cfg.algo, num_slots=sensing.num_slots, pos_scale_m=sensing.radius_m,
                                     vel_scale_m_s=self.world.uav.accel_max_m_s2 / self.world.uav.drag_1_s,
                                     log_std_init=math.log(hp.explore_noise), **cfg.model)
        self.actor = build_actor(self.model_cfg)
        self.actor.log_std.requires_grad_(False)  # the exploration noise, stored for --stochastic
        self.groups = len(hp.reward_split) + 1 if hp.reward_split else 0  # reward groups, one Q head each
        self.critics = nn.ModuleList(CentralQ(self.model_cfg, self.num_uavs, hp.critic_hidden, max(self.groups, 1))
                                     for _ in range(1 + hp.twin_critics))
        self.actor_target, self.critics_target = copy.deepcopy(self.actor), copy.deepcopy(self.critics)
        for p in [*self.actor_target.parameters(), *self.critics_target.parameters()]:
            p.requires_grad_(False)
        self.actor_params = [p for p in self.actor.parameters() if p.requires_grad]
        self.actor_opt = torch.optim.Adam(self.actor_params, lr=hp.lr_actor)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=hp.lr_critic)
        self.replay = SequenceReplay(hp.buffer_episodes, self.world.time.episode_steps, cfg.num_envs, self.num_uavs,
                                     flat_observation_size(sensing), ACTION_DIM, seed=cfg.seed,
                                     reward_groups=self.groups)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.step = self.updates = 0
        self.update_credit = 0
        self.stage_idx = self.stage_start = 0
        self.success_history: list[float] = []  # the current stage's logged rounds' training success
        self.wall_s = 0.0
        self.env: BatchedEnv | None = None
        self.obs: np.ndarray | None = None  # (B, N, F) flat observation
        self.actor_h: torch.Tensor | None = None
        self.last_actor_loss = float("nan")

    # ------------------------------------------------------------------ environment
    def _open_env(self, env_state: dict | None = None) -> None:
        """The current stage's scenes: fresh (seeded per stage, as MAPPO's) or restored from a checkpoint."""
        cfg = self.cfg
        if self.env is not None:
            self.env.close()
        self.env = BatchedEnv(cfg.stages[self.stage_idx].scenario, num_envs=cfg.num_envs, backend=cfg.backend,
                              world=self.world, nthread=cfg.threads, scene_pool=cfg.scene_pool or None,
                              pool_refresh=cfg.pool_refresh, **cfg.scenario_overrides)
        obs = (_restore_scene_source(self.env, env_state) if env_state
               else self.env.reset(seed=cfg.seed * 1000 + self.stage_idx * 200_000))
        self.obs = flatten_observation(obs)
        self.actor_h = self.actor.initial_state(cfg.num_envs, self.num_uavs)

    @torch.no_grad()
    def _act(self) -> np.ndarray:
        """Exploration actions (B, N, 3) for the current observation; advances the actor's GRU state."""
        flat = torch.from_numpy(self.obs)
        if self.actor.recurrent:
            ego, nodes, mask = split_flat(flat, self.model_cfg.num_slots)
            mean, self.actor_h = self.actor.step(ego, nodes, None, mask, self.actor_h)
        else:  # the feed-forward graph actor
            mean = self.actor.mean(*graph_of(flat, self.model_cfg.num_slots))
        if self.step < self.cfg.hp.warmup_steps:
            return (torch.rand(mean.shape, generator=self.gen) * 2.0 - 1.0).numpy()
        noise = torch.randn(mean.shape, generator=self.gen) * self.cfg.hp.explore_noise
        return (mean + noise).clamp(-1.0, 1.0).numpy()

    def env_step(self) -> tuple[np.ndarray, EpisodeStats | None]:
        """One control step of every scene, recorded in the replay. Returns (dones (B,), finished episodes)."""
        actions = self._act()
        obs, rewards, dones, info = self.env.step(actions)
        if self.groups:  # (B, N) -> (B, N, G)
            rewards = reward_fn.grouped(rewards, info.reward_terms, self.world.reward, self.cfg.hp.reward_split)
        reset_obs = flatten_observation(obs)
        next_obs = flatten_observation(info.final_observation) if dones.any() else reset_obs
        self.replay.add(actions, rewards.astype(np.float32), next_obs, dones, reset_obs if dones.any() else None,
                        events=info.collision_events.any(axis=1))
        self.obs = reset_obs
        keep = torch.from_numpy(~dones).float()[:, None, None]
        self.actor_h = self.actor_h * keep
        self.step += self.cfg.num_envs
        return dones, info.episodes

    # ------------------------------------------------------------------ learning
    def ready(self) -> bool:
        hp = self.cfg.hp
        return self.replay.steps >= hp.warmup_steps and self.replay.num_windows(hp.seq_len) > 0

    def update(self) -> dict[str, float]:
        """One critic update on `batch_size` sampled windows, plus an actor and target update every
        `policy_delay` critic updates. Returns diagnostics."""
        hp = self.cfg.hp
        batch = self.replay.sample(hp.batch_size, hp.seq_len, hp.burn_in, hp.event_share).to_torch()
        obs, act, rew, starts = batch["obs"], batch["actions"], batch["rewards"], batch["starts"]
        weight = batch["weights"][:, None] if hp.event_weights else torch.ones(1)  # (B, 1): per window
        b0, w = hp.burn_in, hp.burn_in + hp.seq_len  # obs (W+1, B, N, F), act (W, B, N, 3), rew (W, B, N[, G])
        with torch.no_grad():
            mu_next = unroll_actor(self.actor_target, obs, starts)[b0 + 1:]  # a' at o_{t+1}: (L, B, N, 3)
            if hp.target_noise > 0:
                mu_next = smoothed_target_action(mu_next, hp.target_noise, hp.target_noise_clip, self.gen)
            next_q = twin_min(torch.stack([critic.value(obs[b0 + 1:], critic.unroll(obs, starts)[b0 + 1:],
                                                        joint_of(mu_next)) for critic in self.critics_target]),
                              grouped=bool(self.groups))  # Q'(o_{t+1}, a'): (L, B, N[, G])
            y = n_step_targets(rew[b0:], next_q, hp.gamma, hp.reward_scale, hp.n_step)  # (L, B, N[, G])
        hs = [critic.unroll(obs[:w], starts[:w], burn_in=b0)[b0:] for critic in self.critics]  # (L, B, N, d)
        qs = [critic.value(obs[b0:w], h, joint_of(act[b0:])) for critic, h in zip(self.critics, hs)]  # as y, each
        # the groups' squared errors add up (on the scale of an unsplit critic's loss)
        critic_loss = sum(((q - y).pow(2).sum(-1) if self.groups else (q - y).pow(2)).mul(weight).mean() for q in qs)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critics.parameters(), hp.max_grad_norm)
        self.critic_opt.step()
        self.updates += 1
        if self.updates % hp.policy_delay == 0:
            self.last_actor_loss = self._actor_update(obs[:w], act[b0:], starts[:w], hs[0].detach())
            polyak_update(self.actor_target, self.actor, hp.tau)
            polyak_update(self.critics_target, self.critics, hp.tau)
        return {"critic_loss": critic_loss.item() / len(qs), "actor_loss": self.last_actor_loss,
                "q_mean": total_q(qs[0], bool(self.groups)).mean().item() / hp.reward_scale}

    def _actor_update(self, obs: torch.Tensor, act: torch.Tensor, starts: torch.Tensor, h: torch.Tensor) -> float:
        """-mean_i Q_1(h_i, a_1 .. mu(o_i) .. a_N) over the trained steps (summed over its heads). act (L, B, N, 3)
        the executed actions, h (L, B, N, d) critic 1's states at each trained step (its pass in this update,
        detached)."""
        b0, critic = self.cfg.hp.burn_in, self.critics[0]
        mu, pre = (x[b0:] for x in actor_output(self.actor, obs, starts, burn_in=b0))  # (L, B, N, 3) each
        q = total_q(critic.value(obs[b0:], h, own_action_substituted(act, mu)), bool(self.groups))
        loss = -q.mean() + self.cfg.hp.action_reg * pre.pow(2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward(inputs=self.actor_params)
        nn.utils.clip_grad_norm_(self.actor_params, self.cfg.hp.max_grad_norm)
        self.actor_opt.step()
        return -q.mean().item() / self.cfg.hp.reward_scale

    # ------------------------------------------------------------------ checkpoints
    def payload(self) -> dict:
        return {
            "algo": self.cfg.algo, "model": self.model_cfg.to_dict(), "actor": self.actor.state_dict(),
            "critics": self.critics.state_dict(), "actor_target": self.actor_target.state_dict(),
            "critics_target": self.critics_target.state_dict(), "actor_optimizer": self.actor_opt.state_dict(),
            "critic_optimizer": self.critic_opt.state_dict(), "num_uavs": self.num_uavs, "step": self.step,
            "update": self.updates, "update_credit": self.update_credit, "last_actor_loss": self.last_actor_loss,
            "stage": {"index": self.stage_idx, "scenario": self.cfg.stages[self.stage_idx].scenario,
                      "start_step": self.stage_start, "success_history": list(self.success_history)},
            "train_config": self.cfg.to_dict(), "wall_s": self.wall_s, "rng": {"torch": self.gen.get_state()},
            "env": _scene_source_state(self.env), "replay_file": REPLAY_FILE if self.cfg.save_replay else None,
        }

    def save(self, name: str = "last.pt") -> Path:
        """The checkpoint (and, for last.pt with save_replay, the replay beside it, written first)."""
        if name == "last.pt" and self.cfg.save_replay:
            save_replay(self.out / REPLAY_FILE, self.replay, self.step)
        return save_checkpoint(self.out / name, self.payload())

    def restore(self, path: str | Path) -> None:
        """Continue from a training checkpoint of this run; the replay from last.replay.pt when it matches."""
        ck = load_checkpoint(path)
        for key in ("critics", "actor_target", "critic_optimizer", "update", "rng", "env"):
            if key not in ck:
                raise CheckpointError(f"{path} is not an off-policy training checkpoint (no {key!r}): cannot resume")
        check_stage(ck["stage"], self.cfg.stages, path, self.cfg.total_steps)
        saved_split = tuple(ck["train_config"]["hp"].get("reward_split", ()))
        if saved_split != self.cfg.hp.reward_split:  # the heads and the replay's groups mean what they were
            raise CheckpointError(f"{path}: its critics' reward_split {list(saved_split)} differs from this run's "
                                  f"{list(self.cfg.hp.reward_split)}: cannot resume")
        if ck["algo"] != self.cfg.algo or saved_model_config(ck, str(path)) != self.model_cfg or ck["num_uavs"] != self.num_uavs:
            raise CheckpointError(f"{path}: algo/model {ck['algo']}/{ck['model']} ({ck['num_uavs']} UAVs) differ "
                                  f"from this run's {self.cfg.algo}/{self.model_cfg.to_dict()} ({self.num_uavs})")
        try:
            self.actor.load_state_dict(ck["actor"])
            self.critics.load_state_dict(ck["critics"])
            self.actor_target.load_state_dict(ck["actor_target"])
            self.critics_target.load_state_dict(ck["critics_target"])
        except RuntimeError as e:  # e.g. a critic saved by an older CentralQ
            raise CheckpointError(f"{path}: its networks do not fit this run's ({str(e).splitlines()[0]}): "
                                  f"cannot resume") from None
        self.actor_opt.load_state_dict(ck["actor_optimizer"])
        self.critic_opt.load_state_dict(ck["critic_optimizer"])
        hp = self.cfg.hp  # the run's config sets the rates, not the saved optimisers (as train.Trainer)
        for opt, lr in ((self.actor_opt, hp.lr_actor), (self.critic_opt, hp.lr_critic)):
            for group in opt.param_groups:
                group["lr"] = lr
        self.gen.set_state(ck["rng"]["torch"])
        self.step, self.updates, self.update_credit = int(ck["step"]), int(ck["update"]), int(ck["update_credit"])
        self.wall_s, self.last_actor_loss = float(ck["wall_s"]), float(ck["last_actor_loss"])
        st = ck["stage"]
        self.stage_idx, self.stage_start = int(st["index"]), int(st["start_step"])
        self.success_history = [float(x) for x in st["success_history"]]
        self._open_env(env_state=ck["env"])
        self.log(f"resumed from {path}: step {self.step:,}, update {self.updates}, stage {self.stage_idx} "
                 f"({self.cfg.stages[self.stage_idx].scenario}), {self.wall_s:.0f} s trained before")
        reason = (load_replay(self.out / REPLAY_FILE, self.replay, self.step) if self.cfg.save_replay
                  else "save_replay is off for this run")
        if reason is None:
            self.log(f"replay buffer restored from {self.out / REPLAY_FILE}: {self.replay.steps:,} steps")
        else:
            self.replay.begin(self.obs)
            self.log(f"replay buffer NOT restored ({reason}): starting from an empty buffer; no updates until it "
                     f"holds {self.cfg.hp.warmup_steps:,} steps again")

    # ------------------------------------------------------------------ curriculum
    def _stage_done(self) -> bool:
        return stage_done(self.cfg.stages, self.stage_idx, self.step - self.stage_start, self.success_history)

    def _advance_stage(self) -> None:
        """The next stage's scenes, on the same networks, optimisers and replay (its older episodes age out)."""
        done = self.cfg.stages[self.stage_idx]
        self.save(stage_checkpoint_name(self.stage_idx, done.scenario))
        self.stage_idx += 1
        self.stage_start = self.step
        self.success_history = []
        self._open_env()
        self.replay.begin(self.obs)  # the new scenes' first observations replace the old scenes' reset ones
        self.log(f"step {self.step:,}: stage {self.stage_idx - 1} ({done.scenario}) done -> stage "
                 f"{self.stage_idx} ({self.cfg.stages[self.stage_idx].scenario})")

    # ------------------------------------------------------------------ loop
    def run(self, resume: bool = False) -> dict:
        """Train to total_steps, rounded up to the end of the episode round then running (checkpoints fall
        on episode ends, so the run always ends with final.pt); returns the last logged row."""
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        last = self.out / "last.pt"
        if resume and last.exists():
            self.restore(last)
            # a checkpoint from a stage's last logged round (a run that ended there, or a config whose budget
            # was cut) changes stage before training on; never one from distillation or a stage just entered
            if self.step < self.cfg.total_steps and self.success_history and self._stage_done():
                self._advance_stage()
        else:
            if resume:
                self.log(f"--resume: no checkpoint at {last}, starting from step 0")
            self._open_env()
            self.replay.begin(self.obs)
        (self.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        logger = _Logs(self.out, self.use_tb, fields=OFFPOLICY_CSV_FIELDS, from_step=self.step)
        bar = _bar(cfg.total_steps, self.step, self.progress)
        episodes, diags, row, since_ckpt = [], [], {}, 0
        at_episode_end = True  # a fresh start and a restored checkpoint both sit right after a reset
        t_mark, steps_mark, updates_mark = time.perf_counter(), self.step, self.updates
        try:
            while self.step < cfg.total_steps or not at_episode_end:  # end on a round's end, so final.pt
                t0 = time.perf_counter()
                dones, finished = self.env_step()
                if self.ready():
                    self.update_credit += cfg.num_envs
                    while self.update_credit >= cfg.hp.env_steps_per_update:
                        self.update_credit -= cfg.hp.env_steps_per_update
                        diags.append(self.update())
                since_ckpt += cfg.num_envs
                self.wall_s += time.perf_counter() - t0
                if bar is not None:
                    bar.update(cfg.num_envs)
                if finished is not None:
                    episodes.append(finished)
                at_episode_end = bool(dones.all())
                if not at_episode_end:
                    continue  # log and checkpoint on episode ends only (all slots reset together)
                now = time.perf_counter()
                row = self._row(concat_stats(episodes), diags, (self.step - steps_mark) / (now - t_mark),
                                (self.updates - updates_mark) / (now - t_mark))
                t_mark, steps_mark, updates_mark, episodes, diags = now, self.step, self.updates, [], []
                self.success_history.append(row["success_rate"])
                logger.write(row)
                if bar is not None:
                    bar.set_postfix(sps=f"{row['steps_per_s']:.0f}", ups=f"{row['updates_per_s']:.0f}",
                                    rew=f"{row['ep_reward']:.1f}", succ=f"{row['success_rate']:.2f}",
                                    stage=row["scenario"])
                if self.step < cfg.total_steps and self._stage_done():  # before the checkpoint, so that a
                    self._advance_stage()  # resume from it goes on in the new stage
                if since_ckpt >= cfg.checkpoint_every_steps or self.step >= cfg.total_steps:
                    self.save()
                    since_ckpt = 0
            self.save("final.pt")  # the loop ends only at total_steps on an episode end
        finally:
            logger.close()
            if bar is not None:
                bar.close()
        return row

    def _row(self, stats: EpisodeStats, diags: list[dict], sps: float, ups: float) -> dict:
        row = episode_row(stats, self.step, self.updates, self.stage_idx, self.cfg.stages[self.stage_idx].scenario,
                          self.wall_s, sps)
        for k in ("critic_loss", "actor_loss", "q_mean"):
            row[k] = float(np.mean([d[k] for d in diags])) if diags else float("nan")
        row["updates_per_s"] = round(ups, 2)
        row["replay_steps"] = self.replay.steps
        return row

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def train(cfg: OffPolicyConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
          tensorboard: bool = True, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) an off-policy run in out_dir; returns the last logged row."""
    trainer = OffPolicyTrainer(cfg, out_dir, progress=progress, log=log, tensorboard=tensorboard)
    try:
        return trainer.run(resume=resume)
    finally:
        trainer.close()
