"""MAPPO's math as small pure functions (DESIGN §7; Yu et al. 2022, "The Surprising Effectiveness of PPO
in Cooperative Multi-Agent Games"; Schulman et al. 2016 for GAE).

Shapes: T rollout steps, B scenes, N UAVs. All UAVs share one actor and one critic; their transitions
are pooled. Episodes here end by truncation only (DESIGN §3), so a finished episode bootstraps from the
value of its final observation instead of zero — `gae` takes that value explicitly as `next_values`.

- `gae`: generalised advantage estimation with explicit next-state values and episode ends.
- `n_step_returns`: n-step bootstrapped returns on the same inputs (the targets of train.py's Q, ppo.q_gradient).
- `gaussian_log_prob` / `gaussian_entropy`: the diagonal Gaussian policy over 3 acceleration ratios.
- `clipped_surrogate` / `ppo_loss`: the clipped surrogate; with the clipped value loss, entropy bonus and diagnostics.
- `ValueNorm`: MAPPO's running normalisation of value targets (debiased EMA of mean and mean square).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

LOG_2PI = math.log(2 * math.pi)


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, episode_ends: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns, both [T, B, N].

    rewards [T, B, N]: r_t; values [T, B, N]: V(s_t); next_values [T, B, N]: V(s_{t+1}), where s_{t+1} is
    the state the step led to (the final observation when the episode ended at t, never the reset one);
    episode_ends [T, B] (or [T, B, N]) bool/float: the episode ended after step t (no advantage flows
    back across it). With delta_t = r_t + gamma V(s_{t+1}) - V(s_t):

        A_t = delta_t + gamma lam (1 - end_t) A_{t+1},  A_T = 0,   returns_t = A_t + V(s_t).
    """
    ends = episode_ends.to(rewards.dtype)
    if ends.dim() == rewards.dim() - 1:
        ends = ends.unsqueeze(-1)
    deltas = rewards + gamma * next_values - values
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        running = deltas[t] + gamma * lam * (1.0 - ends[t]) * running
        adv[t] = running
    return adv, adv + values


def n_step_returns(rewards: torch.Tensor, next_values: torch.Tensor, episode_ends: torch.Tensor, gamma: float,
                   n: int) -> torch.Tensor:
    """G_t = r_t + gamma r_{t+1} + ... + gamma^(n-1) r_{t+n-1} + gamma^n V(s_{t+n}), [T, B, N]: cut short at an
    episode end or the rollout's end, where the step's own next_values (V of the state it led to) bootstrap.

        G^1_t = r_t + gamma V(s_{t+1}),   G^k_t = r_t + gamma (V(s_{t+1}) if end_t or t = T-1 else G^(k-1)_{t+1}).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    ends = episode_ends.to(rewards.dtype)
    if ends.dim() == rewards.dim() - 1:
        ends = ends.unsqueeze(-1)
    stop = ends.clone()
    stop[-1] = 1.0
    g = rewards + gamma * next_values
    for _ in range(n - 1):
        later = torch.cat([g[1:], g[-1:]])  # G^(k-1)_{t+1}; the last row is never used (stop there)
        g = rewards + gamma * (stop * next_values + (1.0 - stop) * later)
    return g


def future_max(x: torch.Tensor, episode_ends: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """y_t = max(x_t, ..., x_{t+k-1}) within x_t's episode, [T, B, N] from x [T, B, N] and ends [T, B] (episode
    ended after step t), and where y_t is whole: its k steps lie in the rollout or its episode ended among them."""
    t_len = x.shape[0]
    y, going = x.clone(), ~episode_ends.clone()  # going[t]: no end among steps t .. t+j-1
    for j in range(1, k):
        if j >= t_len:
            break
        y[:-j] = torch.where(going[:-j, :, None], torch.maximum(y[:-j], x[j:]), y[:-j])
        going[:-j] = going[:-j] & ~episode_ends[j:]
    whole = (torch.arange(t_len) <= t_len - k)[:, None] | ~going
    return y, whole.unsqueeze(-1).expand_as(y)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log pi(a) of a diagonal Gaussian, summed over the last (action) axis: [..., 3] -> [...]."""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * LOG_2PI).sum(-1)


def gaussian_entropy(log_std: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over actions, broadcast to batch_shape."""
    return (log_std + 0.5 * (1.0 + LOG_2PI)).sum(-1).expand(batch_shape)


@dataclass(frozen=True)
class LossParts:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor  # E[(r - 1) - log r], Schulman's low-variance estimator
    clip_fraction: torch.Tensor


def value_error(e: torch.Tensor, huber_delta: float | None = None) -> torch.Tensor:
    """e^2 / 2 per element, or the Huber loss of e with `huber_delta` (quadratic inside, linear outside)."""
    if huber_delta is None:
        return 0.5 * e.pow(2)
    return nn.functional.huber_loss(e, torch.zeros_like(e), reduction="none", delta=huber_delta)


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's per-sample objective min(r A, clip(r, 1 - clip, 1 + clip) A) (to be maximised)."""
    return torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)


def ppo_loss(new_log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
             new_values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, entropy: torch.Tensor,
             clip: float = 0.2, value_clip: float | None = 0.2, vf_coef: float = 0.5,
             ent_coef: float = 0.0, huber_delta: float | None = None) -> LossParts:
    """The MAPPO loss on one minibatch; every input has the same shape (e.g. [M, N]).

    ratio r = exp(new_log_prob - old_log_prob);
    policy = -mean(min(r A, clip(r, 1 - clip, 1 + clip) A));
    value  = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, +-value_clip) - R)^2))  (plain MSE when
             value_clip is None); values and returns in normalised units; with huber_delta, each squared
             error e^2/2 becomes the Huber loss of e (MAPPO's default, delta 10);
    total  = policy + vf_coef value - ent_coef mean(entropy).
    `advantages` are used as given (normalise them before, per batch).
    """
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    policy = -clipped_surrogate(ratio, advantages, clip).mean()
    err = value_error(new_values - returns, huber_delta)
    if value_clip is not None:
        clipped = old_values + (new_values - old_values).clamp(-value_clip, value_clip)
        err = torch.max(err, value_error(clipped - returns, huber_delta))
    value = err.mean()
    ent = entropy.mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
    return LossParts(policy + vf_coef * value - ent_coef * ent, policy, value, ent, approx_kl, clip_fraction)


class ValueNorm(nn.Module):
    """Running mean/std of value targets (MAPPO's ValueNorm): the critic predicts normalised returns.

    Debiased exponential moving averages of E[x] and E[x^2] with decay `beta` per `update` call. With
    `heads = G` it keeps G independent statistics, one per last-axis entry of x (..., G): a critic with one
    value head per reward group (train.py's ppo.value_split), each on its own scale.
    """

    def __init__(self, beta: float = 0.995, eps: float = 1e-5, heads: int = 0):
        super().__init__()
        self.beta, self.eps = beta, eps
        shape = (heads,) if heads else ()
        self.register_buffer("mean", torch.zeros(shape))
        self.register_buffer("mean_sq", torch.zeros(shape))
        self.register_buffer("debias", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        dims = tuple(range(x.dim() - self.mean.dim()))
        self.mean.mul_(self.beta).add_((1 - self.beta) * x.mean(dim=dims))
        self.mean_sq.mul_(self.beta).add_((1 - self.beta) * x.pow(2).mean(dim=dims))
        self.debias.mul_(self.beta).add_(1 - self.beta)

    def _stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp(min=self.eps)
        mean, mean_sq = self.mean / d, self.mean_sq / d
        return mean, (mean_sq - mean.pow(2)).clamp(min=1e-2).sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._stats()
        return (x - mean) / std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._stats()
        return x * std + mean
