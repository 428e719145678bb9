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
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_pref.algos.common import OfflineAlgorithm, OfflineData, TransitionSampler
from sb3_pref.algos.iql.fused import FusedUpdate, direct_adam_step
from sb3_pref.algos.iql.policies import IQLPolicy, MlpPolicy
from sb3_pref.gemm import check_gemm
from sb3_pref.precision import DEFAULT_PRECISION

SelfIQL = TypeVar("SelfIQL", bound="IQL")

LOSS_NAMES = ("value_loss", "critic_loss", "actor_loss")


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
    :param gemm: the library for the fused update's fp32 matmuls on a CPU (sb3_pref/gemm.py): ``"mkl"``,
        ``"mkl_mm"``, ``"openblas"``, ``"onednn"``, ``"per_product"``, ``"auto"``, or ``None`` for the environment
        variable ``SB3_PREF_GEMM`` (default ``"mkl"``); the route taken is ``gemm_`` after the first update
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
        gemm: str | None = None,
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
        if gemm is not None:
            check_gemm(gemm, "gemm")
        self.gamma = gamma
        self.tau = tau
        self.expectile = expectile
        self.beta = beta
        self.max_exp_adv = max_exp_adv
        self.actor_cosine_decay = actor_cosine_decay
        self.compile = compile
        self.gemm = gemm
        self.gemm_: str | None = None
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
        """IQL's three losses on one batch (observations standardised, actions in [-1, 1]).

        This is the specification of the update: the autograd path trains on it, and the fused path
        (``FusedUpdate``, fused.py) must give the same losses and gradients, which
        tests/test_iql.py::test_fused_update_matches_autograd_losses checks (in bf16:
        tests/test_precision.py::test_fused_bf16_update_matches_autograd_bf16_and_is_close_to_fp32).

        :param obs: ``(B, obs_dim)`` observations s
        :param actions: ``(B, act_dim)`` dataset actions a
        :param obs_actions: ``(B, obs_dim + act_dim)``, ``cat(s, a)`` (the critics' input)
        :param next_obs: ``(B, obs_dim)`` next observations s'
        :param rewards: ``(B,)`` rewards r
        :param not_done: ``(B,)`` 1 - terminal
        :return: ``(value_loss, critic_loss, actor_loss)``, each a scalar
        """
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

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        # Batches come from the fixed dataset (the sampler is rebuilt if the batch size changes)
        sampler = self._prepare_data()
        if batch_size != sampler.batch_size:
            self.batch_size = batch_size
            self._sampler = None
            sampler = self._prepare_data()
        policy = self.policy
        # Update learning rates: critics and value follow the schedule, the actor's also decays (cosine)
        critic_lr, actor_lr = self._learning_rates()
        critic_group, actor_group = policy.optimizer.param_groups
        critic_group["lr"], actor_group["lr"] = critic_lr, actor_lr

        if policy.fused_ is not None and self.fused_update:
            # The same update written out by hand over one buffer (fused.py), tested against ``losses``
            self._train_fused(sampler, gradient_steps)
        else:
            for _ in range(gradient_steps):
                with self._autocast():
                    value_loss, critic_loss, actor_loss = self._loss_fn(*sampler.sample())
                # The losses touch disjoint parameters (their targets are detached), so one backward and one
                # Adam step over all networks equal CORL's three separate updates
                policy.optimizer.zero_grad(set_to_none=False)  # grads are views of flat buffers: keep them
                (value_loss + critic_loss + actor_loss).backward()
                policy.optimizer.step()
                # Update the target critics
                policy.update_target(self.tau)
                with th.no_grad():
                    self._loss_sums += th.stack((value_loss, critic_loss, actor_loss))

        self._n_updates += gradient_steps
        self._loss_count += gradient_steps

    def _train_fused(self, sampler: TransitionSampler, gradient_steps: int) -> None:
        """``gradient_steps`` updates with ``FusedUpdate`` and (``direct_adam``) ``direct_adam_step``."""
        policy, precision = self.policy, self.precision_
        update = self._fused_update
        if update is None or update.batch_size != sampler.batch_size or update.precision != precision:
            update = self._fused_update = FusedUpdate(
                policy.fused_, sampler.batch_size, self.gamma, self.expectile, self.beta, self.max_exp_adv, precision,
                self.gemm,
            )  # fmt: skip
            self.gemm_ = update.gemm
        adam_step = (self._direct_adam_step() if self.direct_adam else None) or policy.optimizer.step
        for _ in range(gradient_steps):
            update(*sampler.sample(), self._loss_sums)  # overwrites the gradients: no zero_grad
            adam_step()
            if self.direct_adam and self._adam_step[1] is None:  # that first step created Adam's state
                adam_step = self._direct_adam_step() or adam_step
            policy.update_target(self.tau)

    def _direct_adam_step(self) -> Callable[[], None] | None:
        """``direct_adam_step`` of the optimizer, built once per optimizer state (``learn()`` calls ``train(1)`` per
        step); rebuilt after ``load_state_dict``, which replaces ``state`` and ``param_groups``."""
        opt = self.policy.optimizer
        key = (opt, opt.state, opt.param_groups)
        cached = self._adam_step
        if cached is None or cached[1] is None or any(a is not b for a, b in zip(cached[0], key, strict=True)):
            self._adam_step = cached = (key, direct_adam_step(opt))
        return cached[1]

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

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_loss_sums", "_loss_fn", "_fused_update", "_adam_step"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
