"""Inverse Preference Learning (Hejna & Sadigh, 2024), IQL variant, as an SB3 algorithm trained offline.

IPL learns no reward model: the implicit reward r(s, a) = Q(s, a) - gamma V(s') of the Q and V networks is fit
to the preferences (Bradley-Terry on segment sums of r) and kept small by a chi-square penalty E[r^2] on
preference and replay data alike; V follows IQL's expectile regression and the actor IQL's advantage-weighted
regression. Each gradient step updates V first and then computes the Q and actor losses with the updated V, in
the order of the reference ``IPL_IQL.train_step`` (research/algs/ipl_iql.py). Defaults follow the reference
``IPL_IQL`` (gym-locomotion config): preference batch 8, replay batch 256, chi2 coefficient 0.5, expectile 0.7,
beta 3 (their 1 / 0.333), replay weight 0.5, target clipping, 2x256 networks with twin critics, Adam 3e-4,
tau 0.005.
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_pref.algos.common import OfflineData
from sb3_pref.algos.iql.iql import IQL
from sb3_pref.algos.ipl.policies import IPLPolicy, MlpPolicy
from sb3_pref.algos.preference_common import SegmentSampler, check_preferences
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.precision import DEFAULT_PRECISION
from sb3_pref.utils import DataError

SelfIPL = TypeVar("SelfIPL", bound="IPL")

LOSS_NAMES = ("value_loss", "preference_loss", "chi2_loss", "actor_loss")


def _step_groups(optimizer: th.optim.Optimizer, groups: list[dict[str, Any]]) -> None:
    """One ``optimizer.step()`` over ``groups`` only: the other groups keep their weights, moments and step count."""
    every = optimizer.param_groups
    optimizer.param_groups = groups
    try:
        optimizer.step()
    finally:
        optimizer.param_groups = every


class IPL(IQL):
    """Inverse Preference Learning from an offline dataset and a ``PreferenceDataset``, without a reward model.

    :param policy: ``"MlpPolicy"`` or an ``IPLPolicy`` subclass
    :param env: the env to evaluate in (optional when data is given)
    :param learning_rate: Adam lr for all networks (float or SB3 schedule)
    :param preferences: labeled pairs bound to their ``OfflineDataset`` (original, or original + augmented)
    :param dataset: the transitions; ``None`` uses the dataset the preferences are bound to (rewards unused)
    :param n_steps: gradient steps run by ``learn()`` without ``total_timesteps``
    :param batch_size: replay transitions per gradient step
    :param preference_batch_size: preference pairs per gradient step
    :param gamma: discount in r = Q(s, a) - gamma V(s')
    :param tau: soft target update rate of the critics
    :param expectile: expectile of the value regression
    :param beta: inverse temperature of the advantage weights
    :param max_exp_adv: clip of the advantage weights
    :param chi2_coeff: weight c of the chi-square penalty c E[r^2]
    :param replay_weight: share of the replay batch in the value, chi2 and actor losses (the preference steps
        get the rest); ``None`` averages over all steps
    :param target_clipping: clamp V(s') to +-1 / (c (1 - gamma)), the range of the regularised optimum
    :param subsample_size: train on a random window of this many steps of each pair (``None``: whole segments)
    :param actor_cosine_decay: cosine-anneal the actor's lr over each ``learn()`` call
    :param normalize_obs: standardise observations with the dataset's mean and std
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    learns_from_preferences: ClassVar[bool] = True  # takes preferences=, dataset=; no reward model
    loss_names: ClassVar[tuple[str, ...]] = LOSS_NAMES
    policy: IPLPolicy

    def __init__(
        self,
        policy: str | type[IPLPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 3e-4,
        preferences: PreferenceDataset | None = None,
        dataset: OfflineData | None = None,
        n_steps: int = 300_000,
        batch_size: int = 256,
        preference_batch_size: int = 8,
        gamma: float = 0.99,
        tau: float = 0.005,
        expectile: float = 0.7,
        beta: float = 3.0,
        max_exp_adv: float = 100.0,
        chi2_coeff: float = 0.5,
        replay_weight: float | None = 0.5,
        target_clipping: bool = True,
        subsample_size: int | None = None,
        actor_cosine_decay: bool = True,
        normalize_obs: bool = True,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        precision: str = DEFAULT_PRECISION,
        _init_setup_model: bool = True,
    ) -> None:
        if preferences is not None:
            check_preferences(preferences, "IPL")
        if dataset is None and preferences is not None:
            dataset = preferences.dataset
        super().__init__(
            policy,
            env,
            learning_rate,
            dataset=dataset,
            n_steps=n_steps,
            batch_size=batch_size,
            gamma=gamma,
            tau=tau,
            expectile=expectile,
            beta=beta,
            max_exp_adv=max_exp_adv,
            actor_cosine_decay=actor_cosine_decay,
            normalize_obs=normalize_obs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            precision=precision,
            _init_setup_model=False,
        )
        if int(preference_batch_size) != preference_batch_size or preference_batch_size < 1:
            raise ValueError(f"preference_batch_size must be a positive integer, got {preference_batch_size!r}")
        if not chi2_coeff > 0:
            raise ValueError(f"chi2_coeff must be positive, got {chi2_coeff!r}")
        if replay_weight is not None and not 0.0 <= replay_weight <= 1.0:
            raise ValueError(f"replay_weight must be in [0, 1] or None, got {replay_weight!r}")
        self.preferences = preferences
        self.preference_batch_size = int(preference_batch_size)
        self.chi2_coeff = chi2_coeff
        self.replay_weight = replay_weight
        self.target_clipping = target_clipping
        self.subsample_size = subsample_size
        self._segments: SegmentSampler | None = None
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self._loss_sums = th.zeros(len(self.loss_names), device=self.device)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "preferences", "_segments"]

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's, and it also loads the optimizer state of IPL models saved when V shared the critics' group."""
        if not isinstance(load_path_or_dict, dict):
            _, load_path_or_dict, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        params = dict(load_path_or_dict)
        if "policy.optimizer" in params:
            params["policy.optimizer"] = self.policy.upgrade_optimizer_state(params["policy.optimizer"])
        super().set_parameters(params, exact_match=exact_match, device=device)

    def _samplers(self) -> dict[str, Any]:
        return {**super()._samplers(), "segments": self._segments}

    # ------------------------------------------------------------------ data
    def set_preferences(self, preferences: PreferenceDataset) -> None:
        """Train on ``preferences`` from the next ``learn()``."""
        self.preferences = check_preferences(preferences, "IPL")
        self._segments = None

    def _prepare_preferences(self) -> SegmentSampler:
        if self._segments is not None:
            return self._segments
        if self.preferences is None:
            raise ValueError("IPL has no preferences: pass preferences=... or call set_preferences(preferences)")
        prefs = check_preferences(self.preferences, "IPL")
        assert prefs.dataset is not None
        if prefs.dataset.obs_dim != self.observation_space.shape[0] or prefs.dataset.act_dim != self.action_space.shape[0]:
            raise DataError(
                f"IPL: the preferences' dataset has obs_dim={prefs.dataset.obs_dim}, act_dim={prefs.dataset.act_dim}, "
                f"but the spaces have shapes {self.observation_space.shape}, {self.action_space.shape}",
                field="dataset",
            )
        saved = self._take_sampler_state("segments")  # resuming after load(): continue the saved stream
        seed = 0 if saved is not None else int(th.randint(0, 2**62, (1,)).item())
        self._segments = SegmentSampler(
            prefs,
            self.policy.obs_mean.cpu().numpy(),
            self.policy.obs_std.cpu().numpy(),
            self.policy.scale_action,
            self.preference_batch_size,
            self.subsample_size,
            self.device,
            seed,
        )
        if saved is not None:
            self._segments.generator.set_state(saved)
        return self._segments

    def _mix(self, per_step: th.Tensor, n_pref: int) -> th.Tensor:
        """Mean of a per-step loss, the replay and preference steps weighted ``replay_weight`` : rest."""
        if self.replay_weight is None:
            return per_step.mean()
        w = self.replay_weight
        return (1.0 - w) * per_step[..., :n_pref].mean() + w * per_step[..., n_pref:].mean()

    # ------------------------------------------------------------------ training
    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        sampler = self._prepare_data()
        if batch_size != sampler.batch_size:
            self.batch_size = batch_size
            self._sampler = None
            sampler = self._prepare_data()
        segments = self._prepare_preferences()
        policy = self.policy
        critic_lr, actor_lr = self._learning_rates()
        optimizer = policy.optimizer
        value_group, critic_group, actor_group = optimizer.param_groups
        value_group["lr"], critic_group["lr"], actor_group["lr"] = critic_lr, critic_lr, actor_lr
        n_pref, length = 2 * segments.batch_size * segments.length, segments.length

        for _ in range(gradient_steps):
            obs_r, act_r, _, next_r, _, not_done_r = sampler.sample()
            obs_p, act_p, next_p, not_done_p, mu = segments.sample()
            obs, actions = th.cat([obs_p, obs_r]), th.cat([act_p, act_r])
            next_obs, not_done = th.cat([next_p, next_r]), th.cat([not_done_p, not_done_r])
            obs_actions = th.cat([obs, actions], 1)
            n = len(obs)

            # 1. V first, as the reference IPL_IQL.train_step: IQL's expectile regression of V(s) towards
            # min_i Q_target_i(s, a), one Adam step of V alone
            with self._autocast():  # bf16: hidden layers in bf16, outputs and losses in fp32
                with th.no_grad():
                    target_q = policy.critic_target(obs_actions).min(0).values
                adv = target_q - policy.value_net(obs).squeeze(-1)
                value_loss = self._mix(th.where(adv < 0, 1.0 - self.expectile, self.expectile) * adv.square(), n_pref)
            optimizer.zero_grad(set_to_none=False)  # grads are views of IQLPolicy's flat buffers: keep them
            value_loss.backward()
            _step_groups(optimizer, [value_group])

            # 2. the Q and actor losses with the UPDATED V (V(s') in the implicit reward, V(s) in the advantage)
            with self._autocast():
                with th.no_grad():
                    v_new = policy.value_net(th.cat([obs, next_obs])).squeeze(-1)
                    adv, next_v = target_q - v_new[:n], v_new[n:]
                    discount = self.gamma * not_done
                    if self.target_clipping:
                        q_lim = 1.0 / (self.chi2_coeff * (1.0 - discount))
                        next_v = th.maximum(th.minimum(next_v, q_lim), -q_lim)

                # implicit reward r = Q(s, a) - gamma V(s') of each critic, (2, steps)  (IPL Eq. 5)
                reward = policy.critic(obs_actions) - discount * next_v
                r_pref = reward[:, :n_pref].view(2, -1, 2, length).sum(-1)  # (critics, pairs, side)
                # Bradley-Terry on segment sums of r, mu = P(second preferred)  (IPL Eq. 6)
                preference_loss = F.binary_cross_entropy_with_logits(r_pref[..., 1] - r_pref[..., 0], mu.expand(2, -1))
                # chi-square regularisation c E[r^2] over preference and replay steps  (IPL Eq. 8)
                chi2_loss = self.chi2_coeff * self._mix(reward.square().mean(0), n_pref)

                # L_pi: IQL's advantage-weighted regression
                weights = th.exp(self.beta * adv).clamp(max=self.max_exp_adv)
                actor_loss = self._mix(-weights * policy.actor.log_prob(obs, actions), n_pref)

            # Q and pi have disjoint parameters and detached targets: one backward, one Adam step of both groups
            # (V's gradient from step 1 is left in its buffer, but V's group is not stepped again)
            (preference_loss + chi2_loss + actor_loss).backward()
            _step_groups(optimizer, [critic_group, actor_group])

            with th.no_grad():
                policy.update_target(self.tau)
                self._loss_sums += th.stack((value_loss, preference_loss, chi2_loss, actor_loss))

        self._n_updates += gradient_steps
        self._loss_count += gradient_steps

    @th.no_grad()
    def implicit_reward(
        self, observations: np.ndarray, actions: np.ndarray, next_observations: np.ndarray, terminals: np.ndarray | None = None
    ) -> np.ndarray:
        """r(s, a) = mean_i Q_i(s, a) - gamma (1 - terminal) V(s') for raw observations and env actions, (N,)."""
        policy = self.policy
        policy.set_training_mode(False)
        dev = self.device

        def t(x: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.asarray(x, dtype=np.float32), device=dev)

        obs = policy.normalize_obs(t(observations))
        nxt = policy.normalize_obs(t(next_observations))
        act = t(np.clip(policy.scale_action(np.asarray(actions, dtype=np.float32)), -1.0, 1.0))
        not_done = 1.0 - t(np.zeros(len(obs)) if terminals is None else terminals)
        q = policy.critic(th.cat([obs, act], 1)).mean(0)
        return (q - self.gamma * not_done * policy.value_net(nxt).squeeze(-1)).cpu().numpy()

    def learn(
        self: SelfIPL,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "IPL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfIPL:
        self._prepare_data()
        self._prepare_preferences()  # fail before any training if preferences are missing
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
