"""SB3's SAC with its gradient step fused (fused.py): same losses and updates in less time (docs/datasets.md).

``SAC`` is ``stable_baselines3.SAC`` (same constructor, ``learn``, ``save``/``load``, logger keys) whose
``train()`` runs ``FusedSACUpdate`` when the model can be fused (``fused_unsupported_reason`` is None: an
``MlpPolicy`` of ReLU MLPs on a flat Box observation, no gSDE) and ``fused_update`` is true; otherwise it is
SB3's ``train()``. tests/test_sac_fused.py holds the fused step to SB3's: losses and weights after several steps
from identical weights, batches and noise, within fp32 tolerance. ``model.gemm`` picks the library for its matrix
products (sb3_pref/gemm.py; default ``"mkl"``, which the LiRE-style collections use).
"""

from __future__ import annotations

from typing import ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC as _SB3SAC
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor, SACPolicy

from sb3_pref.algos.sac.fused import AdamStep, FusedSACLayout, FusedSACUpdate, _mlp_linears, adam_unsupported_reason


def fused_unsupported_reason(model: _SB3SAC) -> str | None:
    """Why ``model``'s update cannot be fused, or None when it can."""
    policy = model.policy
    actor, critic = policy.actor, policy.critic
    if model.use_sde:
        return "gSDE (use_sde=True)"
    if model.device.type != "cpu":
        return f"device {model.device} (the fused update is written and tested for the CPU)"
    if not isinstance(model.observation_space, spaces.Box) or is_image_space(model.observation_space):
        return f"observation space {model.observation_space} (a flat, non-image Box is fused)"
    if type(actor) is not Actor or not hasattr(actor, "log_std") or not isinstance(actor.log_std, th.nn.Linear):
        return f"actor {type(actor).__name__} (SB3's Actor with a linear log-std head is fused)"
    if type(actor.mu) is not th.nn.Linear:
        return "actor mean head is not one nn.Linear (clip_mean?)"
    if not isinstance(actor.features_extractor, FlattenExtractor) or not isinstance(
        critic.features_extractor, FlattenExtractor
    ):
        return "features extractor (FlattenExtractor is fused)"
    if _mlp_linears(actor.latent_pi, final_relu=True) is None:
        return "actor net_arch (non-empty Linear/ReLU layers are fused)"
    shapes = set()
    for q in [*critic.q_networks, *policy.critic_target.q_networks]:
        lins = _mlp_linears(q, final_relu=False)
        if lins is None or len(lins) < 2:
            return "critic net_arch (non-empty Linear/ReLU layers are fused)"
        shapes.add(tuple(lin.weight.shape for lin in lins))
    if len(shapes) != 1:
        return "critics of different shapes"
    if any(p.dtype != th.float32 for p in policy.parameters()):
        return "parameters not float32"
    for name, net in (("actor", actor), ("critic", critic)):
        reason = adam_unsupported_reason(net.optimizer, [*net.parameters()])
        if reason is not None:
            return f"{name} {reason}"
    if model.ent_coef_optimizer is not None:
        reason = adam_unsupported_reason(model.ent_coef_optimizer, [model.log_ent_coef])
        if reason is not None:
            return f"entropy coefficient {reason}"
    return None


class MlpPolicy(SACPolicy):
    """SB3's ``SACPolicy`` whose ``set_training_mode`` sets the flag of its actor's and critics' modules from a list
    made once, instead of recursing over them: SB3 calls it twice per environment step (``collect_rollouts`` and
    ``predict``), and the recursion costs about 0.25 ms a step, 1-2 % of a one-thread collection step. No module of
    the policy reads the flag."""

    def set_training_mode(self, mode: bool) -> None:
        modules = self.__dict__.get("_mode_modules")
        if modules is None:  # not registered as submodules: a plain attribute, outside the state dict
            modules = self.__dict__["_mode_modules"] = [*self.actor.modules(), *self.critic.modules()]
        for module in modules:
            module.__dict__["training"] = mode
        self.training = mode


class SAC(_SB3SAC):
    """``stable_baselines3.SAC`` whose ``train()`` runs the fused update (fused.py) when it can.

    Everything else (constructor arguments, ``learn``, ``save``/``load``, ``predict``, the logger's ``train/``
    keys) is SB3's. ``fused_update = False`` (or a model ``fused_unsupported_reason`` names) trains with SB3's own
    ``train()``. The fused step computes SB3's losses and updates in a different summation order, so its weights
    agree with SB3's to fp32 rounding, not bit for bit; at a fixed thread count it is deterministic.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {**_SB3SAC.policy_aliases, "MlpPolicy": MlpPolicy}
    #: train with ``FusedSACUpdate`` when the model can be fused; False: SB3's ``train()``
    fused_update: bool = True
    #: the library for the fused update's fp32 products (sb3_pref/gemm.py), read when the update is built (the
    #: first ``train()``); None: ``SB3_PREF_GEMM``, default ``"mkl"`` (the plain torch calls)
    gemm: str | None = None

    def _setup_model(self) -> None:
        super()._setup_model()
        self._fused: tuple | None = None
        self._fused_reason: str | None = fused_unsupported_reason(self)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_fused", "_fused_reason"]

    def _fused_state(self, batch_size: int) -> tuple:
        """The layout, the update for ``batch_size`` and the three Adam steps, made on first use."""
        if self._fused is None or self._fused[1].batch_size != batch_size:
            layout = self._fused[0] if self._fused is not None else None
            if layout is None:
                layout = FusedSACLayout(self.actor, self.critic, self.critic_target)
            update = FusedSACUpdate(layout, batch_size, (LOG_STD_MIN, LOG_STD_MAX), self.actor.action_dist.epsilon,
                                    self.gemm)  # fmt: skip
            actor_step = AdamStep(self.actor.optimizer, layout.actor_params, layout.actor_data, layout.actor_grad)
            critic_step = AdamStep(self.critic.optimizer, layout.critic_params,
                                   layout.critic_data[: layout.qf_region], layout.critic_grad)  # fmt: skip
            ent = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                grad = th.zeros_like(self.log_ent_coef.detach())
                ent = (grad, AdamStep(self.ent_coef_optimizer, [self.log_ent_coef], self.log_ent_coef.detach(), grad))
            modules = [self.policy, *self.actor.modules(), *self.critic.modules()]
            self._fused = (layout, update, actor_step, critic_step, ent, modules)
        return self._fused

    def bind_fused_layout(self) -> None:
        """Bind the parameters into the fused layout now, as the first fused ``train()`` does. A run restored from
        a checkpoint past ``learning_starts`` calls it before it acts: the layout's views are transposed weights,
        which give the action's forward pass another matmul kernel, so acting before the resumed process's first
        ``train()`` would differ from the uninterrupted run in the last bit (and the run would part from it)."""
        if self.fused_update and self._fused_reason is None:
            self._fused_state(self.batch_size)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        if not self.fused_update or self._fused_reason is not None:
            return super().train(gradient_steps, batch_size)
        layout, update, actor_step, critic_step, ent, modules = self._fused_state(batch_size)
        for module in modules:  # SACPolicy.set_training_mode(True) without its recursion (no module reads it)
            module.__dict__["training"] = True
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        steps = [actor_step, critic_step] + ([ent[1]] if ent is not None else [])
        for step in steps:
            step.refresh()
        ent_grad, ent_step = ent if ent is not None else (None, None)
        log_ent_coef = self.log_ent_coef if ent is not None else None
        fixed = None if ent is not None else self.ent_coef_tensor
        target_entropy = float(self.target_entropy) if ent is not None else 0.0
        losses = th.zeros(gradient_steps, 4, device=self.device)
        with th.no_grad():
            for gradient_step in range(gradient_steps):
                data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
                discounts = data.discounts if data.discounts is not None else self.gamma
                not_done_discount = ((1 - data.dones) * discounts).view(-1)
                update(
                    data.observations.flatten(1).float(), data.actions, data.next_observations.flatten(1).float(),
                    data.rewards.view(-1), not_done_discount, log_ent_coef, fixed, target_entropy, ent_grad,
                    ent_step, critic_step, actor_step, losses[gradient_step],
                )  # fmt: skip
                if gradient_step % self.target_update_interval == 0:
                    layout.polyak_(self.tau)

        self._n_updates += gradient_steps
        means = losses.mean(0).tolist()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", means[0])
        self.logger.record("train/actor_loss", means[3])
        self.logger.record("train/critic_loss", means[2])
        if ent is not None:
            self.logger.record("train/ent_coef_loss", means[1])


__all__ = ["SAC", "fused_unsupported_reason"]
