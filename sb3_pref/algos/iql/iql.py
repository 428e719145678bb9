"""Implicit Q-Learning (Kostrikov et al., 2021) as an SB3 algorithm, trained offline.

Defaults follow the paper's Table 7 and the reference IQL (CORL ``iql.py``): 2x256 ReLU networks, Adam
lr 3e-4 with cosine decay on the actor, batch 256, gamma 0.99, expectile 0.7, temperature beta 3.0,
advantage weights exp(beta * A) clipped at 100, 300k gradient steps. The target rate is tau = 0.005 (the
reference code's value; the paper's table prints 0.05).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import torch as th
import torch.optim.optimizer as _optim
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_pref.algos.common import OfflineAlgorithm, OfflineData
from sb3_pref.precision import DEFAULT_PRECISION
from sb3_pref.algos.iql.policies import (
    _HALF_LOG_2PI,
    ACTOR,
    LOG_STD_MAX,
    LOG_STD_MIN,
    TARGET_Q,
    VALUE,
    FusedLayout,
    IQLPolicy,
    MlpPolicy,
)

SelfIQL = TypeVar("SelfIQL", bound="IQL")

LOSS_NAMES = ("value_loss", "critic_loss", "actor_loss")


def direct_adam_step(optimizer: th.optim.Optimizer) -> Callable[[], None] | None:
    """``optimizer.step`` as a direct ``torch._fused_adam_`` call per group for a fused ``Adam``, ``None`` while its
    state is not created yet (before the first step), ``optimizer.step`` itself for any other optimizer. Same
    arithmetic on the optimizer's own state tensors, without ``Optimizer.step``'s Python bookkeeping."""
    d = optimizer.defaults
    plain = (
        type(optimizer) is th.optim.Adam and d.get("fused") and not d.get("amsgrad") and not d.get("maximize")
        and not d.get("capturable") and not d.get("differentiable") and not d.get("decoupled_weight_decay")
        and not optimizer._optimizer_step_pre_hooks and not optimizer._optimizer_step_post_hooks
        and not _optim._global_optimizer_pre_hooks and not _optim._global_optimizer_post_hooks
    )  # fmt: skip
    if not plain:
        return optimizer.step
    groups = []
    for group in optimizer.param_groups:
        params = [p for p in group["params"] if p.grad is not None]
        states = [optimizer.state.get(p, {}) for p in params]
        if not all("step" in st for st in states):
            return None
        groups.append((group, params, [p.grad for p in params], [st["exp_avg"] for st in states],
                       [st["exp_avg_sq"] for st in states], [st["step"] for st in states]))  # fmt: skip

    def step() -> None:
        for group, params, grads, exp_avgs, exp_avg_sqs, steps in groups:
            th._foreach_add_(steps, 1)
            beta1, beta2 = group["betas"]
            th._fused_adam_(
                params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"], beta1=beta1,
                beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                grad_scale=None, found_inf=None,
            )  # fmt: skip

    return step


class FusedUpdate:
    """IQL's losses and their gradients written out by hand over an ``IQLPolicy.fused_`` layout, without autograd.

    Two batched forwards (target Q1, Q2 and V(s') without gradients; V(s), Q1, Q2 and the actor mean with
    them), the loss gradients in closed form, and one batched backward whose weight gradients are written
    straight into the layout's gradient buffer (overwritten, so no ``zero_grad``). Every buffer and view is
    made once, for ``batch_size``. Computes the losses and gradients of ``IQL.losses`` + ``backward``.
    """

    def __init__(
        self,
        layout: FusedLayout,
        batch_size: int,
        gamma: float,
        expectile: float,
        beta: float,
        max_exp_adv: float,
        precision: str = "fp32",
    ) -> None:
        self.batch_size, self.gamma, self.expectile = batch_size, gamma, expectile
        self.beta, self.max_exp_adv, self.precision = beta, max_exp_adv, precision
        d, n, b = layout.obs_dim, ACTOR - VALUE + 1, batch_size
        data, dims = layout.data, layout.dims
        # bf16: the hidden layers' matmuls read a bf16 copy of the weights (refreshed every step) and bf16
        # activations; the output layer, its input, the losses and every gradient written to the layout stay fp32
        self._w_low = th.empty_like(data, dtype=th.bfloat16) if precision == "bf16" else None
        low = data.dtype if self._w_low is None else th.bfloat16
        n_hidden = len(dims) - 2

        def buf(*shape: int, dtype: th.dtype = data.dtype) -> th.Tensor:
            return th.zeros(shape, device=data.device, dtype=dtype)

        def with_ones(members: int, width: int, dtype: th.dtype) -> th.Tensor:
            x = buf(members, b, width + 1, dtype=dtype)
            x[..., width] = 1.0  # the bias input
            return x

        # activations with their column of ones: [input, hidden 1, ...]; V and the actor read (s, 0)
        act_dtypes = [low if i < n_hidden else data.dtype for i in range(len(dims) - 1)]
        self.acts_no_grad = [with_ones(3, w, dt) for w, dt in zip(dims[:-1], act_dtypes, strict=True)]
        self.acts = [with_ones(n, w, dt) for w, dt in zip(dims[:-1], act_dtypes, strict=True)]
        x_ng, x = self.acts_no_grad[0], self.acts[0]
        self._sa_no_grad, self._next_s, self._sa, self._s = x_ng[:2, :, :-1], x_ng[2, :, :d], x[1:3, :, :-1], x[::3, :, :d]
        self.out_no_grad = buf(3, 1, b)  # transposed outputs (members, outputs, batch)
        self.out = buf(n, layout.act_dim, b)
        self.d_out = buf(n, layout.act_dim, b)  # V's and the critics' unused rows stay zero
        # gradient w.r.t. each hidden layer's output; the last one comes from the fp32 output layer
        self.d_h = [buf(n, b, w, dtype=act_dtypes[i + 1]) for i, w in enumerate(dims[1:-1])]
        no_grad_weights = self._weights(layout, TARGET_Q, 3, out_rows=1)
        self._fwd_no_grad = self._forward_plan(no_grad_weights, self.acts_no_grad, self.out_no_grad)
        self._fwd = self._forward_plan(self._weights(layout, VALUE, n), self.acts, self.out)
        # backward, last layer first: (input, weight, weight grad, d_h or None, ReLU mask of the input, low-precision
        # copy of the incoming gradient or None)
        weights, grads = self._weights(layout, VALUE, n), layout.stacked(VALUE, n, grad=True)
        self._bwd = []
        for i in range(len(weights) - 1, -1, -1):
            last, width = i == len(weights) - 1, dims[i]
            w = weights[i][..., :width] if last else weights[i][:, :width, :].transpose(1, 2)
            # the weight gradient goes through a contiguous buffer (bmm writing a strided view loops over members)
            g_w = (grads[i], buf(*grads[i].shape, dtype=w.dtype))
            d_h = self.d_h[i - 1] if i else None
            incoming = self.d_h[i] if not last else None
            grad_low = buf(*incoming.shape, dtype=low) if incoming is not None and incoming.dtype != low else None
            self._bwd.append((self.acts[i], w, g_w, d_h, self.acts[i][..., :width], grad_low))
        # views of the outputs and output gradients used by the losses
        o, o_ng, g = self.out, self.out_no_grad, self.d_out
        self.v, self.q, self.pre_mean = o[0, 0], o[1:3, 0], o[-1]
        self.target_q1, self.target_q2, self.next_v = o_ng[0, 0], o_ng[1, 0], o_ng[2, 0]
        self.d_v, self.d_q, self.d_pre_mean = g[0, 0], g[1:3, 0], g[-1]
        self.log_std, self.log_std_grad = layout.log_std(), layout.log_std(grad=True)
        self._data = data

    def _weights(self, layout: FusedLayout, first: int, n: int, out_rows: int | None = None) -> list[th.Tensor]:
        """Per-layer weight views: the hidden layers from the bf16 copy (if any), the output layer in fp32."""
        full = layout.stacked(first, n, out_rows=out_rows)
        if self._w_low is None:
            return full
        return [*layout.stacked(first, n, out_rows=out_rows, source=self._w_low)[:-1], full[-1]]

    @staticmethod
    def _forward_plan(layers: list[th.Tensor], acts: list[th.Tensor], out: th.Tensor) -> list[tuple[th.Tensor, ...]]:
        # A hidden layer's matmul writes a contiguous buffer and its ReLU writes the next input (which skips the
        # ones column): bmm into a strided output falls back to one gemm per member, which scales worse with threads.
        plan = []
        for i, w in enumerate(layers[:-1]):
            relu_out = acts[i + 1][..., :-1]
            plan.append((acts[i], w, relu_out.new_empty(relu_out.shape, dtype=w.dtype), relu_out))
        return [*plan, (layers[-1], acts[-1].transpose(1, 2), out, None)]

    @staticmethod
    def _forward(plan: list[tuple[th.Tensor, ...]]) -> None:
        for a, b, out, relu_out in plan:
            th.bmm(a, b, out=out)
            if relu_out is None:
                continue
            if relu_out.dtype == out.dtype:
                th.clamp_min(out, 0.0, out=relu_out)  # the ones column stays 1
            else:  # bf16 matmul, fp32 input of the output layer
                relu_out.copy_(out.clamp_min_(0.0))

    def __call__(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        obs_actions: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        not_done: th.Tensor,
        loss_sums: th.Tensor,
    ) -> None:
        """Write the gradients of one batch into the layout's ``grad``; add the three losses to ``loss_sums``."""
        inv_b, e = 1.0 / self.batch_size, self.expectile
        if self._w_low is not None:
            self._w_low.copy_(self._data)
        self._sa_no_grad.copy_(obs_actions)
        self._next_s.copy_(next_obs)
        self._sa.copy_(obs_actions)
        self._s.copy_(obs)
        self._forward(self._fwd_no_grad)
        self._forward(self._fwd)

        # L_V = mean(|expectile - 1(adv < 0)| adv^2), adv = min_i Q_target_i(s, a) - V(s)
        adv = th.minimum(self.target_q1, self.target_q2).sub_(self.v)
        w_adv = adv.clamp(max=0.0).mul_(1.0 - 2.0 * e).add_(adv, alpha=e)
        th.mul(w_adv, -2.0 * inv_b, out=self.d_v)
        loss_sums[0].add_(th.dot(w_adv, adv), alpha=inv_b)

        # L_Q = mean over both critics of (Q_i(s, a) - r - gamma (1 - terminal) V(s'))^2
        q_err = self.q - th.addcmul(rewards, not_done, self.next_v, value=self.gamma)
        th.mul(q_err, inv_b, out=self.d_q)
        loss_sums[1].add_(th.dot(q_err.view(-1), q_err.view(-1)), alpha=0.5 * inv_b)

        # L_pi = -mean(w log N(a; tanh(f(s)), std)), w = min(exp(beta adv), max_exp_adv); (act, batch) layout
        ew = th.exp(adv.mul_(self.beta)).clamp_(max=self.max_exp_adv)
        mean = th.tanh(self.pre_mean)
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        inv_std = th.exp(-log_std)[:, None]
        z = (actions.T - mean).mul_(inv_std)
        ew_z2 = th.mv(z.square(), ew)  # sum_b w_b z_bj^2
        ew_sum = ew.sum()
        # -log N(a; m, std) = 0.5 z^2 + log std + log(2 pi) / 2, summed over action dimensions
        nll_const = log_std.sum().add_(_HALF_LOG_2PI * len(log_std))
        loss_sums[2].add_(ew_z2.sum().mul_(0.5).add_(nll_const.mul_(ew_sum)), alpha=inv_b)
        # dL/d tanh-input = -(w / B) z / std (1 - mean^2)
        th.mul(z.mul_(inv_std).mul_(ew), mean.square_().sub_(1.0), out=self.d_pre_mean).mul_(inv_b)
        # dL/d log_std_j = -(1 / B) sum_b w_b (z_bj^2 - 1), zero where the clamp is active
        th.mul(ew_z2.sub_(ew_sum), -inv_b, out=self.log_std_grad).mul_(log_std == self.log_std)

        # backward through the gradient members; bias gradients come with the weights (the ones column)
        grad = self.d_out
        for i, (x, w, (g_w, g_tmp), d_h, mask, grad_low) in enumerate(self._bwd):
            if grad_low is not None:  # bf16: the fp32 gradient from the output layer, rounded for the bf16 matmuls
                grad = grad_low.copy_(grad)
            if i == 0:  # the transposed output layer
                th.bmm(grad, x, out=g_tmp)
                if d_h is not None:
                    grad = th.bmm(grad.transpose(1, 2), w, out=d_h)
            else:
                th.bmm(x.transpose(1, 2), grad, out=g_tmp)
                if d_h is not None:
                    grad = th.bmm(grad, w, out=d_h)
            g_w.copy_(g_tmp)
            if d_h is not None:
                grad = th.ops.aten.threshold_backward.grad_input(grad, mask, 0.0, grad_input=grad)


class IQL(OfflineAlgorithm):
    """Implicit Q-Learning from an offline dataset.

    :param policy: ``"MlpPolicy"`` or an ``IQLPolicy`` subclass
    :param env: the env to evaluate in; unless ``dataset`` is given, its ``get_dataset()`` is the training data
    :param learning_rate: Adam lr for all networks (float or SB3 schedule)
    :param dataset: ``OfflineDataset`` (its ground-truth rewards), D4RL-style dict or SB3 ``ReplayBuffer``
    :param n_steps: gradient steps run by ``learn()`` without ``total_timesteps``
    :param batch_size: transitions per gradient step
    :param gamma: discount
    :param tau: soft target update rate of the critics
    :param expectile: expectile of the value regression (tau in the IQL paper)
    :param beta: inverse temperature of the advantage weights
    :param max_exp_adv: clip of the advantage weights exp(beta * A)
    :param actor_cosine_decay: cosine-anneal the actor's lr to 0 over each ``learn()`` call (CORL)
    :param normalize_obs: standardise observations with the dataset's mean and std (CORL, LiRE)
    :param precision: ``"fp32"``, ``"bf16"`` or ``"auto"`` (see ``OfflineAlgorithm``); in bf16 the fused update
        runs the hidden layers' matmuls on a bf16 copy of the weights, and the autograd path runs ``losses``
        under autocast with the output layers in fp32
    :param compile: run ``losses`` through ``torch.compile`` when the autograd update is used (networks that
        cannot be fused, or ``fused_update = False``); the fused update is faster than compiled code and
        ignores it (see docs/iql.md)
    :param policy_kwargs: ``net_arch`` (list, or dict with ``pi``/``qf``/``vf``), ``activation_fn``,
        ``optimizer_class``, ``optimizer_kwargs``
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    loss_names: ClassVar[tuple[str, ...]] = LOSS_NAMES  # the rows _loss_sums accumulates, in order
    policy: IQLPolicy
    #: train with ``FusedUpdate`` when the policy's networks are fused (ReLU, one ``net_arch``); ``False``
    #: runs ``losses`` + autograd instead (same numbers, slower)
    fused_update: bool = True
    #: in the fused update, step a fused Adam through ``direct_adam_step`` (same numbers as ``optimizer.step``)
    direct_adam: bool = True

    def __init__(
        self,
        policy: str | type[IQLPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 3e-4,
        dataset: OfflineData | None = None,
        n_steps: int = 300_000,
        batch_size: int = 256,
        gamma: float = 0.99,
        tau: float = 0.005,
        expectile: float = 0.7,
        beta: float = 3.0,
        max_exp_adv: float = 100.0,
        actor_cosine_decay: bool = True,
        normalize_obs: bool = True,
        compile: bool = False,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        precision: str = DEFAULT_PRECISION,
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            learning_rate,
            dataset=dataset,
            n_steps=n_steps,
            batch_size=batch_size,
            normalize_obs=normalize_obs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            precision=precision,
        )
        if not 0.0 < expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {expectile}")
        self.gamma = gamma
        self.tau = tau
        self.expectile = expectile
        self.beta = beta
        self.max_exp_adv = max_exp_adv
        self.actor_cosine_decay = actor_cosine_decay
        self.compile = compile
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self.policy.flatten_parameters_()
        self._loss_sums = th.zeros(len(self.loss_names), device=self.device)
        self._loss_count = 0
        self._loss_fn = th.compile(self.losses) if self.compile else self.losses
        self._fused_update: FusedUpdate | None = None
        self._adam_step: tuple[tuple[Any, ...], Callable[[], None] | None] | None = None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_loss_sums", "_loss_fn", "_fused_update", "_adam_step"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def _learning_rates(self) -> tuple[float, float]:
        """(critic/value lr, actor lr) at the current progress."""
        lr = self.lr_schedule(self._current_progress_remaining)
        if not self.actor_cosine_decay:
            return lr, lr
        # CosineAnnealingLR(T_max = total steps) evaluated at step t = (1 - progress_remaining) * T
        return lr, lr * 0.5 * (1.0 + math.cos(math.pi * (1.0 - self._current_progress_remaining)))

    def losses(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        obs_actions: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        not_done: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """IQL's three losses on one batch (observations standardised, actions in [-1, 1])."""
        policy = self.policy
        with th.no_grad():
            target_q = policy.critic_target(obs_actions).min(0).values
            next_v = policy.value_net(next_obs).squeeze(-1)

        # L_V: expectile regression of V(s) towards min_i Q_target_i(s, a)  (IQL Eq. 5)
        v = policy.value_net(obs).squeeze(-1)
        adv = target_q - v
        value_loss = (th.where(adv < 0, 1.0 - self.expectile, self.expectile) * adv.square()).mean()

        # L_Q: TD regression of both critics towards r + gamma * (1 - terminal) * V(s')  (IQL Eq. 6)
        q_backup = rewards + self.gamma * not_done * next_v
        critic_loss = (policy.critic(obs_actions) - q_backup).square().mean()

        # L_pi: advantage-weighted regression, weights exp(beta * A) clipped at max_exp_adv  (IQL Eq. 7)
        weights = th.exp(self.beta * adv.detach()).clamp(max=self.max_exp_adv)
        actor_loss = -(weights * policy.actor.log_prob(obs, actions)).mean()
        return value_loss, critic_loss, actor_loss

    def _direct_adam_step(self) -> Callable[[], None] | None:
        """``direct_adam_step`` of the optimizer, built once per optimizer state (``learn()`` calls ``train(1)`` per
        step); rebuilt after ``load_state_dict``, which replaces ``state`` and ``param_groups``."""
        opt = self.policy.optimizer
        key = (opt, opt.state, opt.param_groups)
        cached = self._adam_step
        if cached is None or cached[1] is None or any(a is not b for a, b in zip(cached[0], key, strict=True)):
            self._adam_step = cached = (key, direct_adam_step(opt))
        return cached[1]

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        sampler = self._prepare_data()
        if batch_size != sampler.batch_size:
            self.batch_size = batch_size
            self._sampler = None
            sampler = self._prepare_data()
        policy = self.policy
        critic_lr, actor_lr = self._learning_rates()
        critic_group, actor_group = policy.optimizer.param_groups
        critic_group["lr"], actor_group["lr"] = critic_lr, actor_lr

        if policy.fused_ is not None and self.fused_update:
            update, precision = self._fused_update, self.precision_
            if update is None or update.batch_size != sampler.batch_size or update.precision != precision:
                update = self._fused_update = FusedUpdate(
                    policy.fused_, sampler.batch_size, self.gamma, self.expectile, self.beta, self.max_exp_adv, precision
                )
            adam_step = (self._direct_adam_step() if self.direct_adam else None) or policy.optimizer.step
            for _ in range(gradient_steps):
                update(*sampler.sample(), self._loss_sums)  # overwrites the gradients: no zero_grad
                adam_step()
                if self.direct_adam and self._adam_step[1] is None:  # that first step created Adam's state
                    adam_step = self._direct_adam_step() or adam_step
                policy.update_target(self.tau)
            self._n_updates += gradient_steps
            self._loss_count += gradient_steps
            return

        for _ in range(gradient_steps):
            with self._autocast():
                value_loss, critic_loss, actor_loss = self._loss_fn(*sampler.sample())
            # the losses touch disjoint parameters (their targets are detached), so one backward and one Adam
            # step over all networks equal CORL's three separate updates
            policy.optimizer.zero_grad(set_to_none=False)  # grads are views of flat buffers: keep them
            (value_loss + critic_loss + actor_loss).backward()
            policy.optimizer.step()
            policy.update_target(self.tau)
            with th.no_grad():
                self._loss_sums += th.stack((value_loss, critic_loss, actor_loss))

        self._n_updates += gradient_steps
        self._loss_count += gradient_steps

    def _record_train_stats(self) -> None:
        if self._loss_count:
            for name, value in zip(self.loss_names, (self._loss_sums / self._loss_count).tolist(), strict=True):
                self.logger.record(f"train/{name}", value)
            self._loss_sums.zero_()
            self._loss_count = 0
        critic_lr, actor_lr = self._learning_rates()
        self.logger.record("train/learning_rate", critic_lr)
        self.logger.record("train/actor_learning_rate", actor_lr)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def learn(
        self: SelfIQL,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "IQL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfIQL:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
