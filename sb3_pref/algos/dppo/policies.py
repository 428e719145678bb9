"""DPPO networks: a deterministic tanh actor with dropout, and the Markovian preference predictor it learns from."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_pref.algos.torch_layers import MLP, rowwise_forward


class Dropout(nn.Module):
    """Inverted dropout, equal in distribution to ``nn.Dropout`` (p rounded to a multiple of 2^-16), ~4x faster on CPU.

    ``nn.Dropout`` draws one random number per element; here each 64-bit draw of the (seeded) global generator
    gives four 16-bit uniforms. DPPO's actor sees 6,400 rows per step, where this was half the step time.
    """

    def __init__(self, p: float = 0.5):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p!r}")
        self.p = p
        self._threshold = round(p * 65536) - 32768  # keep where the int16 uniform is >= this
        self._scale = 65536 / (65536 - round(p * 65536))

    def forward(self, x: th.Tensor) -> th.Tensor:
        if not self.training or self._threshold == -32768:
            return x
        n = x.numel()
        bits = th.randint(-(2**63), 2**63 - 1, ((n + 3) // 4,), dtype=th.int64, device=x.device)
        uniform = bits.view(th.int16)[:n].view(x.shape)
        return x * ((uniform >= self._threshold).to(x.dtype) * self._scale)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def mlp(in_dim: int, out_dim: int, net_arch: list[int], activation_fn: type[nn.Module], dropout: float = 0.0) -> nn.Sequential:
    """Linear -> activation (-> dropout) per hidden layer, then a linear output (DPPO's MLP with dropout)."""
    layers: list[nn.Module] = []
    dims = [in_dim, *net_arch]
    for d_in, d_out in itertools.pairwise(dims):
        layers += [nn.Linear(d_in, d_out), activation_fn()]
        if dropout > 0:
            layers.append(Dropout(dropout))
    layers.append(nn.Linear(dims[-1], out_dim))
    return MLP(*layers)


class DPPOPolicy(BasePolicy):
    """Deterministic actor ``tanh(MLP(s))`` (dropout after each hidden layer) and the preference predictor.

    The predictor scores a segment by the mean of a per-step MLP ``(obs + act) -> 1`` over its steps
    (DPPO's ``"mean"`` segment score, Markovian here). ``obs_mean`` / ``obs_std`` are buffers that stay
    0 / 1 unless the algorithm fits them. Actions live in [-1, 1] (``squash_output=True``).

    :param net_arch: actor hidden sizes
    :param predictor_arch: predictor hidden sizes
    :param dropout: actor dropout rate (DPPO: 0.25)
    :param predictor_dropout: predictor dropout rate
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        predictor_arch: list[int] | None = None,
        dropout: float = 0.25,
        predictor_dropout: float = 0.0,
        activation_fn: type[nn.Module] = nn.ReLU,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        predictor_lr: float = 1e-3,
    ):
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise TypeError(f"DPPOPolicy needs a flat Box observation space, got {observation_space}")
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise TypeError(f"DPPOPolicy needs a flat Box action space, got {action_space}")
        for name, rate in (("dropout", dropout), ("predictor_dropout", predictor_dropout)):
            if not 0.0 <= rate < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {rate!r}")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs or {},
            squash_output=True,
        )
        self.net_arch = [256, 256] if net_arch is None else list(net_arch)
        self.predictor_arch = [256, 256] if predictor_arch is None else list(predictor_arch)
        self.dropout = dropout
        self.predictor_dropout = predictor_dropout
        self.activation_fn = activation_fn
        self.predictor_lr = predictor_lr
        obs_dim, act_dim = int(observation_space.shape[0]), int(action_space.shape[0])
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))
        self.actor = nn.Sequential(mlp(obs_dim, act_dim, self.net_arch, activation_fn, dropout), nn.Tanh())
        self.predictor = mlp(obs_dim + act_dim, 1, self.predictor_arch, activation_fn, predictor_dropout)
        self.optimizer = self.optimizer_class(self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        # the MR reward models' optimizer (Adam 1e-3); DPPO's transformer predictor used AdamW 1e-4
        self.predictor_optimizer = th.optim.Adam(self.predictor.parameters(), lr=predictor_lr)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("normalize_images", None)
        data.update(
            net_arch=self.net_arch,
            predictor_arch=self.predictor_arch,
            dropout=self.dropout,
            predictor_dropout=self.predictor_dropout,
            activation_fn=self.activation_fn,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            predictor_lr=self.predictor_lr,
        )
        return data

    @th.no_grad()
    def set_obs_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.obs_mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.obs_std.copy_(th.as_tensor(std, dtype=th.float32))

    def normalize_obs(self, obs: th.Tensor) -> th.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def step_scores(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Per-step predictor outputs for raw observations and actions in [-1, 1]: ``(..., obs), (..., act) -> (...)``."""
        return self.predictor(th.cat([self.normalize_obs(obs), actions], -1)).squeeze(-1)

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        # the actor is deterministic; predict() runs in eval mode, so dropout is off. Row by row (batch-invariant):
        # evaluating episodes side by side gives the actions of one-row calls, bit for bit
        return rowwise_forward(self.actor, self.normalize_obs(observation.float().flatten(1)))

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic)


MlpPolicy = DPPOPolicy
