"""IQL networks: Gaussian actor, twin Q critics fused into one batched MLP, state-value network.

With ReLU networks of one shared ``net_arch`` the policy keeps all parameters in one ``FusedLayout`` (fused.py),
which ``IQL`` trains with its hand-written update.
"""

from __future__ import annotations

import inspect
import itertools
import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_pref.algos.iql.fused import ACTOR, ONLINE_Q, TARGET_Q, VALUE, FusedLayout
from sb3_pref.algos.torch_layers import MLP, rowwise_forward
from sb3_pref.precision import in_fp32

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # CORL's clamp on the actor's log std
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _activation(activation_fn: type[nn.Module]) -> nn.Module:
    # in place where the activation allows it: the matmul before it does not need its output for backward
    return activation_fn(inplace=True) if "inplace" in inspect.signature(activation_fn).parameters else activation_fn()


def _mlp(in_dim: int, out_dim: int, net_arch: list[int], activation_fn: type[nn.Module], squash: bool = False) -> nn.Module:
    layers = create_mlp(in_dim, out_dim, net_arch, activation_fn, squash_output=squash)
    return MLP(*(_activation(activation_fn) if isinstance(m, activation_fn) else m for m in layers))


class BatchedMLP(nn.Module):
    """``n_members`` MLPs of identical shape evaluated in one ``baddbmm`` per layer.

    Weights are stacked ``(n_members, in, out)``; the input ``(B, in)`` is shared by all members.
    Initialised like ``nn.Linear`` (uniform in +-1/sqrt(fan_in)), independently per member.
    """

    def __init__(self, n_members: int, in_dim: int, out_dim: int, net_arch: list[int], activation_fn: type[nn.Module]):
        super().__init__()
        dims = [in_dim, *net_arch, out_dim]
        self.n_members = n_members
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(d_in)
            self.weights.append(nn.Parameter(th.empty(n_members, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.empty(n_members, 1, d_out).uniform_(-bound, bound)))
        self.activation = _activation(activation_fn)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """``(B, in) -> (n_members, B, out)``; under bf16 autocast the output layer runs in fp32."""
        h = x.expand(self.n_members, *x.shape)
        *hidden, (w_out, b_out) = zip(self.weights, self.biases, strict=True)
        for i, (w, b) in enumerate(hidden):
            h = th.baddbmm(b, self.activation(h) if i else h, w)
        h = self.activation(h) if hidden else h
        return in_fp32(lambda z: th.baddbmm(b_out, z, w_out), h)

    @th.no_grad()
    def load_linear(self, member: int, layers: list[nn.Linear]) -> None:
        """Copy the weights of a stack of ``nn.Linear`` layers into one member."""
        for i, lin in enumerate(layers):
            self.weights[i][member].copy_(lin.weight.T)
            self.biases[i][member, 0].copy_(lin.bias)


class TwinQ(nn.Module):
    """Q1(s, a), Q2(s, a) as one ``BatchedMLP`` of two members; input is ``cat(obs, action)``."""

    def __init__(self, obs_dim: int, act_dim: int, net_arch: list[int], activation_fn: type[nn.Module]):
        super().__init__()
        self.net = BatchedMLP(2, obs_dim + act_dim, 1, net_arch, activation_fn)

    def forward(self, obs_act: th.Tensor) -> th.Tensor:
        """``(B, obs_dim + act_dim) -> (2, B)``."""
        return self.net(obs_act).squeeze(-1)


class GaussianActor(nn.Module):
    """CORL's IQL policy: N(tanh(MLP(s)), exp(log_std)) with a state-independent learned log std.

    The mean is tanh-bounded but the distribution is not squashed, so dataset actions in [-1, 1] have an
    exact log-likelihood; the deterministic action is the mean.
    """

    def __init__(self, obs_dim: int, act_dim: int, net_arch: list[int], activation_fn: type[nn.Module]):
        super().__init__()
        self.mu = _mlp(obs_dim, act_dim, net_arch, activation_fn, squash=True)
        self.log_std = nn.Parameter(th.zeros(act_dim))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.mu(obs)

    def log_prob(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """log pi(a | s), summed over action dimensions: ``(B,)``."""
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        z = (actions - self.mu(obs)) * th.exp(-log_std)
        return (-0.5 * z.square() - log_std - _HALF_LOG_2PI).sum(-1)

    def sample(self, obs: th.Tensor) -> th.Tensor:
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        mean = self.mu(obs)
        return mean + th.exp(log_std) * th.randn_like(mean)


def _flatten_(params: list[nn.Parameter], with_grad: bool) -> th.Tensor:
    """Move ``params`` into one contiguous buffer (each becomes a view of it, and so does its ``.grad``).

    One buffer means one fused Adam call and one Polyak ``lerp_`` instead of one per tensor. The buffer
    (a leaf that requires grad) is what the optimizer sees; gradients reach it because autograd
    accumulates in place into the views' existing ``.grad``, so zero grads with ``set_to_none=False``.
    """
    ref = params[0]
    flat = th.zeros(sum(p.numel() for p in params), dtype=ref.dtype, device=ref.device)
    grad = th.zeros_like(flat) if with_grad else None
    offset = 0
    for p in params:
        n = p.numel()
        flat[offset : offset + n].copy_(p.data.reshape(-1))
        p.data = flat[offset : offset + n].view_as(p)
        if grad is not None:
            p.grad = grad[offset : offset + n].view_as(p)
        offset += n
    if grad is not None:
        flat.requires_grad_(True)
        flat.grad = grad
    return flat


def _leaf(view: th.Tensor, grad_view: th.Tensor) -> th.Tensor:
    """A leaf that requires grad, shares ``view``'s memory and has ``grad_view`` as its ``.grad``."""
    flat = view.detach().requires_grad_(True)
    flat.grad = grad_view
    return flat


class IQLPolicy(BasePolicy):
    """Actor, twin critics (+ target) and value network for IQL, with optional observation standardisation.

    ``obs_mean`` / ``obs_std`` are buffers (saved with the model); they stay 0 / 1 unless the algorithm fits
    them. All networks see standardised observations; ``predict`` takes raw env observations.
    Actions live in [-1, 1] (``squash_output=True``: ``predict`` rescales them to the action space).

    :param net_arch: hidden sizes shared by actor, critics and value network, or a dict with keys
        ``pi`` (actor), ``qf`` (critics) and ``vf`` (value)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise TypeError(f"IQLPolicy needs a flat Box observation space, got {observation_space}")
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise TypeError(f"IQLPolicy needs a flat Box action space, got {action_space}")
        if optimizer_kwargs is None:
            optimizer_kwargs = {"fused": True} if optimizer_class is th.optim.Adam else {}
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        if net_arch is None:
            net_arch = [256, 256]
        arch = net_arch if isinstance(net_arch, dict) else {"pi": net_arch, "qf": net_arch, "vf": net_arch}
        self.net_arch = net_arch
        self._arch = {k: list(v) for k, v in arch.items()}
        self.activation_fn = activation_fn
        obs_dim, act_dim = int(observation_space.shape[0]), int(action_space.shape[0])
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))
        self.actor = GaussianActor(obs_dim, act_dim, list(arch["pi"]), activation_fn)
        self.critic = TwinQ(obs_dim, act_dim, list(arch["qf"]), activation_fn)
        self.critic_target = TwinQ(obs_dim, act_dim, list(arch["qf"]), activation_fn)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.value_net = _mlp(obs_dim, 1, list(arch["vf"]), activation_fn)
        self._lr0 = lr_schedule(1)
        self.flat_: dict[str, th.Tensor] = {}
        self.fused_: FusedLayout | None = None
        self._build_optimizer()

    def _build_optimizer(self) -> None:
        # one optimizer, two groups: critics + value (lr schedule) and actor (lr schedule x cosine decay)
        groups = {"critic": [*self.critic.parameters(), *self.value_net.parameters()], "actor": list(self.actor.parameters())}
        if self.flat_:
            groups = {name: [self.flat_[name]] for name in groups}
        self.optimizer = self.optimizer_class(
            [{"params": params, "name": name} for name, params in groups.items()], lr=self._lr0, **self.optimizer_kwargs
        )
        if self.flat_:
            # set_to_none=True would detach the per-tensor .grad views from the flat buffers and silently stop
            # learning; make every caller (subclasses, users) keep them.
            zero_grad = self.optimizer.zero_grad
            self.optimizer.zero_grad = lambda set_to_none=False: zero_grad(set_to_none=False)  # type: ignore[method-assign]

    def flatten_parameters_(self) -> None:
        """Put each optimizer group (and the target critics) in one contiguous buffer; rebuilds the optimizer.

        Call after moving the policy to its device. With ReLU networks of one shared ``net_arch`` all networks
        go into one ``FusedLayout`` (``fused_``), which ``IQL`` trains with its fused update; otherwise
        (``fused_ is None``) ``flat_["critic"][:n_critic_]`` is the online critics, laid out as ``flat_["target"]``.
        """
        hidden = self._arch["pi"]
        if self.activation_fn is nn.ReLU and self._arch["qf"] == hidden and self._arch["vf"] == hidden:
            self._fuse(hidden)
        else:
            critic = list(self.critic.parameters())
            self.n_critic_ = sum(p.numel() for p in critic)
            self.flat_ = {
                "critic": _flatten_([*critic, *self.value_net.parameters()], with_grad=True),
                "actor": _flatten_(list(self.actor.parameters()), with_grad=True),
                "target": _flatten_(list(self.critic_target.parameters()), with_grad=False),
            }
        self._build_optimizer()

    @th.no_grad()
    def _fuse(self, hidden: list[int]) -> None:
        ref = self.actor.log_std
        obs_dim, act_dim = int(self.observation_space.shape[0]), int(self.action_space.shape[0])
        layout = FusedLayout(obs_dim, act_dim, hidden, ref.device, ref.dtype, (LOG_STD_MIN, LOG_STD_MAX))
        linears = [m for m in self.value_net if isinstance(m, nn.Linear)]
        layout.bind_linear_(VALUE, linears)
        layout.bind_linear_(ACTOR, [m for m in self.actor.mu if isinstance(m, nn.Linear)])
        layout.bind_log_std_(self.actor.log_std)
        layout.bind_batched_(ONLINE_Q, self.critic.net)
        layout.bind_batched_(TARGET_Q, self.critic_target.net, with_grad=False)
        self.fused_ = layout
        self.n_critic_ = 0
        self.flat_ = {
            "critic": _leaf(layout.members(VALUE, 3), layout.members(VALUE, 3, grad=True)),
            "actor": _leaf(layout.data[ACTOR * layout.member_size :], layout.grad[ACTOR * layout.member_size :]),
            "target": layout.members(TARGET_Q, 2),
        }

    @th.no_grad()
    def update_target(self, tau: float) -> None:
        """Polyak averaging of the target critics: target <- (1 - tau) target + tau critic."""
        if self.fused_ is not None:
            self.flat_["target"].lerp_(self.fused_.members(ONLINE_Q, 2), tau)
        elif self.flat_:
            self.flat_["target"].lerp_(self.flat_["critic"][: self.n_critic_], tau)
        else:
            th._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), tau)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("normalize_images", None)  # flat Box observations only
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    @th.no_grad()
    def set_obs_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.obs_mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.obs_std.copy_(th.as_tensor(std, dtype=th.float32))

    def normalize_obs(self, obs: th.Tensor) -> th.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        obs = self.normalize_obs(observation.float().flatten(1))
        # the deterministic action row by row (batch-invariant): evaluating 50 episodes side by side gives the
        # actions of 50 one-row calls, bit for bit
        action = rowwise_forward(self.actor.mu, obs) if deterministic else self.actor.sample(obs)
        return action.clamp(-1.0, 1.0)

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic)


MlpPolicy = IQLPolicy
