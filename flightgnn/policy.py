"""A trained checkpoint as a numpy policy callable, for `flightgnn.evaluate`, `fly` and `demo`.

`load_policy(path)(obs) -> actions (B, N, 3)`, obs being the observation dict of `BatchedEnv` (numpy).
Recurrent policies (RMAPPO, the off-policy baselines, the EC actor with memory) keep their GRU state between calls; `reset(num_envs)` clears it (the
evaluator calls it at the start of every batch of episodes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from flightgnn.checkpoint import load_actor


class TorchPolicy:
    """Numpy in, numpy out, no gradients. deterministic=False samples from the Gaussian."""

    def __init__(self, actor: torch.nn.Module, meta: dict, deterministic: bool = True, seed: int = 0):
        self.actor, self.meta = actor, meta
        self.deterministic = deterministic
        self.recurrent = bool(getattr(actor, "recurrent", False))
        self._hidden: torch.Tensor | None = None
        self._gen = torch.Generator().manual_seed(seed)

    def reset(self, num_envs: int | None = None) -> None:
        self._hidden = None

    @torch.no_grad()
    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t = [torch.as_tensor(obs[k]) for k in ("ego", "nodes", "edges")]
        t = [x.float() for x in t] + [torch.as_tensor(obs["mask"]).bool()]
        if self.recurrent:
            if self._hidden is None or self._hidden.shape[:-1] != t[0].shape[:-1]:
                self._hidden = self.actor.initial_state(*t[0].shape[:-1])
            mean, self._hidden = self.actor.step(*t, self._hidden)
            log_std = self.actor.log_std
        elif hasattr(self.actor, "dist"):
            mean, log_std = self.actor.dist(*t)
        else:
            mean, log_std = self.actor.mean(*t), self.actor.log_std
        if not self.deterministic:
            mean = mean + log_std.exp() * torch.randn(mean.shape, generator=self._gen)
        if not self.recurrent and getattr(self.actor, "velocity_gain", 0.0):  # a velocity command -> its action
            mean = self.actor.action_of(mean, t[0])
        return mean.clamp(-1.0, 1.0).numpy()


def load_policy(path: str | Path, deterministic: bool = True, seed: int = 0) -> TorchPolicy:
    """The checkpoint at `path` as a policy callable (raises CheckpointError on a bad file)."""
    actor, meta = load_actor(path)
    return TorchPolicy(actor, meta, deterministic=deterministic, seed=seed)
