"""Direct Preference-based Policy Optimization (An et al., 2023) as an SB3 algorithm trained offline.

DPPO learns no reward: a preference predictor scores every window of the offline data, then a deterministic
policy is trained contrastively to stay close (in action space) to higher-scored windows and away from
lower-scored ones. Defaults follow the reference code (``snu-mllab/DPPO``): batch 256 windows, actor 2x256
with dropout 0.25 (the CUDA paper's setting), Adam 3e-4, lambda 1, distance temperature 0.1; the predictor is
trained with the preference cross-entropy plus the smoothness regulariser nu * E[(s(w) - s(w'))^2] over
windows w' a few steps from w (``smooth_weight``, ``smooth_sigma``). Choices the reference leaves open for
this setting are listed in ``docs/methods.md``.
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_pref.algos.common import OfflineAlgorithm, OfflineData, TransitionSampler
from sb3_pref.algos.dppo.policies import DPPOPolicy, MlpPolicy
from sb3_pref.algos.preference_common import SegmentSampler, check_preferences
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.precision import DEFAULT_PRECISION
from sb3_pref.utils import DataError

SelfDPPO = TypeVar("SelfDPPO", bound="DPPO")

ACTION_RANGE = 2.0  # actions live in [-1, 1]; DPPO divides action differences by max - min


def episode_starts_of_rows(table: th.Tensor, obs_dim: int, act_dim: int, source: Any) -> th.Tensor:
    """First row of each row's episode, shape (N,): from ``episode_starts`` for an ``OfflineDataset``, else
    DPPO's rule (an episode ends at a terminal or where s' differs from the next row's s)."""
    n = table.shape[0]
    if isinstance(source, OfflineDataset) and len(source) == n:
        ends = th.as_tensor(source.episode_starts[1:-1], device=table.device)
        new = th.zeros(n, dtype=th.bool, device=table.device)
        new[ends] = True
    else:
        obs, nxt = table[:, :obs_dim], table[:, obs_dim + act_dim : 2 * obs_dim + act_dim]
        ended = (table[:-1, -1] == 0) | (nxt[:-1] != obs[1:]).any(1)
        new = th.cat([th.zeros(1, dtype=th.bool, device=table.device), ended])
    new[0] = True
    rows = th.arange(n, device=table.device)
    return th.cummax(th.where(new, rows, th.zeros_like(rows)), 0).values


class DPPO(OfflineAlgorithm):
    """Direct Preference-based Policy Optimization from an offline dataset and a ``PreferenceDataset``.

    Every row ``t`` of the data ends one window: its last ``segment_length`` steps, cut at the episode start
    (left-masked, as DPPO's sequence dataset). ``learn()`` first fits the predictor (once, or again after
    ``set_preferences``), scores all windows, then runs policy gradient steps.

    :param policy: ``"MlpPolicy"`` or a ``DPPOPolicy`` subclass (``policy_kwargs``: ``net_arch``, ``dropout``,
        ``predictor_arch``, ``predictor_lr``, ...)
    :param env: the env to evaluate in (optional when data is given)
    :param learning_rate: actor Adam lr (float or SB3 schedule)
    :param preferences: labeled pairs bound to their ``OfflineDataset`` (original, or original + augmented)
    :param dataset: the transitions; ``None`` uses the dataset the preferences are bound to (rewards unused)
    :param n_steps: policy gradient steps run by ``learn()`` without ``total_timesteps``
    :param batch_size: windows per policy gradient step (all pairs among them enter the loss)
    :param segment_length: window length; ``None`` uses the preferences' segment length
    :param lambd: lambda, the weight of the distance to the less-preferred window
    :param dist_temperature: temperature dividing the window distances
    :param predictor_epochs: passes over the pairs when fitting the predictor
    :param predictor_batch_size: pairs (and smoothness windows) per predictor step
    :param smooth_weight: nu, weight of the smoothness regulariser (0 turns it off)
    :param smooth_sigma: m, std (in steps) of the offset to the neighbouring window
    :param label_smoothing: eps: the predictor's targets are mu (1 - eps) + eps / 2
    :param normalize_obs: standardise observations with the dataset's mean and std
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    learns_from_preferences: ClassVar[bool] = True  # takes preferences=, dataset=; no reward model
    policy: DPPOPolicy

    def __init__(
        self,
        policy: str | type[DPPOPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 3e-4,
        preferences: PreferenceDataset | None = None,
        dataset: OfflineData | None = None,
        n_steps: int = 300_000,
        batch_size: int = 256,
        segment_length: int | None = None,
        lambd: float = 1.0,
        dist_temperature: float = 0.1,
        predictor_epochs: int = 200,
        predictor_batch_size: int = 32,
        smooth_weight: float = 1.0,
        smooth_sigma: float = 5.0,
        label_smoothing: float = 0.0,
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
            check_preferences(preferences, "DPPO")
        if dataset is None and preferences is not None:
            dataset = preferences.dataset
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
        for name, value in (("predictor_epochs", predictor_epochs), ("predictor_batch_size", predictor_batch_size)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 (the loss compares windows pairwise), got {batch_size}")
        if segment_length is not None and (int(segment_length) != segment_length or segment_length < 1):
            raise ValueError(f"segment_length must be a positive integer or None, got {segment_length!r}")
        if not dist_temperature > 0:
            raise ValueError(f"dist_temperature must be positive, got {dist_temperature!r}")
        if not 0.0 <= label_smoothing <= 1.0:
            raise ValueError(f"label_smoothing must be in [0, 1], got {label_smoothing!r}")
        if smooth_weight < 0 or smooth_sigma < 0:
            raise ValueError(f"smooth_weight and smooth_sigma must be >= 0, got {smooth_weight!r}, {smooth_sigma!r}")
        self.preferences = preferences
        self.segment_length = segment_length
        self.lambd = lambd
        self.dist_temperature = dist_temperature
        self.predictor_epochs = int(predictor_epochs)
        self.predictor_batch_size = int(predictor_batch_size)
        self.smooth_weight = smooth_weight
        self.smooth_sigma = smooth_sigma
        self.label_smoothing = label_smoothing
        self.predictor_fitted = False
        self.predictor_history: dict[str, list[float]] = {}
        self.window_length_: int | None = None
        self._windows: dict[str, th.Tensor] | None = None
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self._loss_sum = th.zeros((), device=self.device)
        self._loss_count = 0
        self._triu: th.Tensor | None = None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "preferences", "_windows", "_loss_sum", "_triu"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "policy.predictor_optimizer"], []

    # ------------------------------------------------------------------ data
    def set_preferences(self, preferences: PreferenceDataset) -> None:
        """Refit the predictor on ``preferences`` at the next ``learn()``."""
        self.preferences = check_preferences(preferences, "DPPO")
        self.predictor_fitted = False
        self._windows = None

    def set_dataset(self, dataset: OfflineData | None) -> None:
        super().set_dataset(dataset)
        self._windows = None

    def _prepare_data(self) -> TransitionSampler:
        """The base class's sampler (checks, obs stats, scaled actions) plus the window index of every row."""
        sampler = super()._prepare_data()
        if self._windows is None:
            d, a = sampler.obs_dim, sampler.act_dim
            starts = episode_starts_of_rows(sampler.table, d, a, self.dataset)
            self._windows = {"obs": sampler.table[:, :d], "actions": sampler.table[:, d : d + a], "start": starts}
        return sampler

    def _window_length(self) -> int:
        if self.segment_length is not None:
            return int(self.segment_length)
        if self.preferences is not None:
            return self.preferences.segment_length
        if self.window_length_ is not None:
            return self.window_length_
        raise ValueError("DPPO needs segment_length=... or preferences to know the window length")

    def _window_rows(self, ends: th.Tensor, length: int) -> tuple[th.Tensor, th.Tensor]:
        """Rows (B, L) of the windows ending at ``ends`` (left-padded with the episode's first row) and their mask."""
        assert self._windows is not None
        rows = ends[:, None] - th.arange(length - 1, -1, -1, device=ends.device)
        first = self._windows["start"][ends][:, None]
        mask = rows >= first
        return th.where(mask, rows, first), mask.float()

    def _window_scores(self, ends: th.Tensor, length: int) -> th.Tensor:
        """Predictor score of each window: the mean per-step output over its unmasked steps, (B,)."""
        assert self._windows is not None
        rows, mask = self._window_rows(ends, length)
        step = self.policy.predictor(th.cat([self._windows["obs"][rows], self._windows["actions"][rows]], -1)).squeeze(-1)
        return (step * mask).sum(1) / mask.sum(1)

    # ------------------------------------------------------------------ the preference predictor
    def fit_predictor(self) -> None:
        """Train the predictor on the preferences (cross-entropy + smoothness), then score every window."""
        sampler = self._prepare_data()
        if self.preferences is None:
            raise ValueError("DPPO has no preferences: pass preferences=... or call set_preferences(preferences)")
        prefs = check_preferences(self.preferences, "DPPO")
        assert prefs.dataset is not None and self._windows is not None
        if prefs.dataset.obs_dim != sampler.obs_dim or prefs.dataset.act_dim != sampler.act_dim:
            raise DataError(
                f"DPPO: the preferences' dataset has obs_dim={prefs.dataset.obs_dim}, act_dim={prefs.dataset.act_dim}, "
                f"but the training data has {sampler.obs_dim}, {sampler.act_dim}",
                field="dataset",
            )
        policy = self.policy
        seed = int(th.randint(0, 2**62, (1,)).item())
        gen = th.Generator(device=self.device).manual_seed(seed)
        pairs = SegmentSampler(
            prefs, policy.obs_mean.cpu().numpy(), policy.obs_std.cpu().numpy(), policy.scale_action, 1, None, self.device, seed
        )
        target = pairs.mu * (1.0 - self.label_smoothing) + 0.5 * self.label_smoothing
        feats = th.cat([pairs.obs, pairs.actions], -1)  # (M, 2, L, obs + act)
        n_rows, length = len(sampler), self._window_length()
        bs = self.predictor_batch_size
        history: dict[str, list[float]] = {"loss": [], "smooth_loss": [], "accuracy": []}
        policy.predictor.train()
        for _ in range(self.predictor_epochs):
            perm = th.randperm(len(pairs), generator=gen, device=self.device)
            sums = th.zeros(3, device=self.device)
            for lo in range(0, len(pairs), bs):
                idx = perm[lo : lo + bs]
                with self._autocast():
                    score = policy.predictor(feats[idx]).squeeze(-1).mean(-1)  # (B, 2): mean per-step output
                logits = score[:, 1] - score[:, 0]
                loss = F.binary_cross_entropy_with_logits(logits, target[idx])
                smooth = th.zeros((), device=self.device)
                if self.smooth_weight > 0:
                    # windows a few steps apart (offset ~ round(N(0, m)), kept in the episode) should score alike
                    ends = th.randint(n_rows, (len(idx),), generator=gen, device=self.device)
                    offset = th.round(th.randn(len(idx), generator=gen, device=self.device) * self.smooth_sigma).long()
                    last = self._episode_last_row(ends, n_rows)
                    near = th.minimum(th.maximum(ends + offset, self._windows["start"][ends]), last)
                    with self._autocast():
                        smooth = (self._window_scores(ends, length) - self._window_scores(near, length)).square().mean()
                policy.predictor_optimizer.zero_grad(set_to_none=True)
                (loss + self.smooth_weight * smooth).backward()
                policy.predictor_optimizer.step()
                hard = pairs.mu[idx] != 0.5
                correct = ((logits > 0) == (pairs.mu[idx] > 0.5)) & hard
                sums += th.stack([loss.detach() * len(idx), smooth.detach() * len(idx), correct.sum().float()])
            n_hard = max(int((pairs.mu != 0.5).sum()), 1)
            history["loss"].append(float(sums[0]) / len(pairs))
            history["smooth_loss"].append(float(sums[1]) / len(pairs))
            history["accuracy"].append(float(sums[2]) / n_hard)
        policy.predictor.eval()
        self.predictor_history = history
        self.predictor_fitted = True
        self.window_length_ = length
        self._score_windows()

    def _episode_last_row(self, ends: th.Tensor, n_rows: int) -> th.Tensor:
        assert self._windows is not None
        if "last" not in self._windows:
            starts = self._windows["start"]
            new = th.ones(n_rows, dtype=th.bool, device=starts.device)
            new[1:] = starts[1:] != starts[:-1]
            first_rows = th.nonzero(new).squeeze(1)
            last_of_ep = th.cat([first_rows[1:] - 1, th.tensor([n_rows - 1], device=starts.device)])
            self._windows["last"] = last_of_ep[th.cumsum(new.long(), 0) - 1]
        return self._windows["last"][ends]

    @th.no_grad()
    def _score_windows(self) -> None:
        assert self._windows is not None
        was_training = self.policy.predictor.training
        self.policy.predictor.eval()
        n, length = self._windows["obs"].shape[0], self._window_length()
        scores = th.cat([self._window_scores(c, length) for c in th.split(th.arange(n, device=self.device), 8192)])
        self._windows["score"] = scores
        self.policy.predictor.train(was_training)

    @th.no_grad()
    def predict_scores(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Predictor score of segments given as raw observations ``(M, L, obs)`` and env actions ``(M, L, act)``, (M,)."""
        if not self.predictor_fitted:
            raise RuntimeError("the DPPO predictor is not fitted yet; call learn() or fit_predictor() first")
        obs = th.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        act = np.clip(self.policy.scale_action(np.asarray(actions, dtype=np.float32)), -1.0, 1.0)
        self.policy.predictor.eval()
        return self.policy.step_scores(obs, th.as_tensor(act, device=self.device)).mean(-1).cpu().numpy()

    # ------------------------------------------------------------------ training
    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        sampler = self._prepare_data()
        if not self.predictor_fitted:
            self.fit_predictor()
        assert self._windows is not None
        if "score" not in self._windows:
            self._score_windows()
        policy = self.policy
        self._update_learning_rate(policy.optimizer)
        policy.actor.train()
        length = self._window_length()
        if self._triu is None or self._triu.shape[0] != batch_size:
            self._triu = th.triu(th.ones(batch_size, batch_size, dtype=th.bool, device=self.device), diagonal=1)
        triu = self._triu
        gen = sampler.generator
        for _ in range(gradient_steps):
            ends = th.randint(len(sampler), (batch_size,), generator=gen, device=self.device)
            rows, mask = self._window_rows(ends, length)
            obs, actions = self._windows["obs"][rows], self._windows["actions"][rows]
            # normalised per-step action distance, averaged over each window's steps (DPPO's d(pi, sigma))
            with self._autocast():  # bf16: the actor's hidden layers; its output and the loss stay fp32
                mean_action = policy.actor(obs)
            diff = (mean_action - actions) / ACTION_RANGE
            step_dist = diff.square().sum(-1).clamp_min(1e-12).sqrt()  # the clamp zeroes the norm's gradient at 0
            dist = (step_dist * mask).sum(1) / mask.sum(1)
            # windows in descending score order; pair (i, j), i < j, is "i preferred to j"
            d = dist[th.argsort(self._windows["score"][ends], descending=True)] / self.dist_temperature
            # log [exp(-d_i) / (exp(-d_i) + exp(-lambda d_j))]  (DPPO Eq. 6)
            log_score = -d[:, None] - th.logaddexp(-d[:, None], -self.lambd * d[None, :])
            actor_loss = -log_score[triu].mean()
            policy.optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
            policy.optimizer.step()
            self._loss_sum += actor_loss.detach()
        self._n_updates += gradient_steps
        self._loss_count += gradient_steps

    def _record_train_stats(self) -> None:
        if self._loss_count:
            self.logger.record("train/actor_loss", float(self._loss_sum) / self._loss_count)
            self._loss_sum.zero_()
            self._loss_count = 0
        if self.predictor_history:
            self.logger.record("train/predictor_accuracy", self.predictor_history["accuracy"][-1])
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def learn(
        self: SelfDPPO,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "DPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDPPO:
        if not self.predictor_fitted:
            self.fit_predictor()  # before the step counter starts: predictor steps are not policy steps
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
