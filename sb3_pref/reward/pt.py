"""``PTReward``: the Preference Transformer reward model (Kim et al., 2023).

A causal GPT over interleaved (s_t, a_t) tokens, then a preference attention layer: from the hidden state at each
a_t token it forms a query q_t, key k_t and scalar value r_t (the per-step reward); the output z_i = sum_j
softmax_j(q_i . k_j / sqrt(d)) r_j is non-causal over the segment, and the segment score is the mean of z (a weighted
sum of the r_t). P(2 > 1) = sigmoid(score_2 - score_1), trained with BCE against mu.
Relabeling reads r_t at the last position of a left-padded causal window of the ``context_length`` latest steps.

Training follows the authors' code (csmile-1006/PreferenceTransformer): ReLU in the GPT MLP
(``flaxmodels/gpt2/trajectory_gpt2.py``, ``activation=FLAGS.activations='relu'``), AdamW (optax's default weight decay
1e-4 on every parameter) with a warm-up then cosine schedule from ``lr`` to ``10 lr`` and back
(``JaxPref/PrefTransformer.py``, warm-up 10 % of the steps in ``JaxPref/new_preference_reward_main.py``), and the
weights of the epoch with the lowest evaluation loss are kept (``new_preference_reward_main.py``). docs/reward.md has
the details and the differences.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.base import BaseEstimator
from torch import nn

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.precision import DEFAULT_PRECISION, autocast, check_precision, in_fp32, resolve_precision
from sb3_pref.reward import _common
from sb3_pref.utils import DataError, check_array


class _Block(nn.Module):
    """GPT-2 block: pre-LayerNorm causal self-attention and a 4x MLP, both residual. The MLP's activation is ReLU, as
    in the PT code (its ``TransRewardModel`` sets the GPT config's ``activation_function`` to ``FLAGS.activations``,
    ``'relu'``), not GPT-2's tanh GELU."""

    def __init__(self, dim: int, n_heads: int, dropout: float):
        super().__init__()
        if dim % n_heads:
            raise ValueError(f"embed_dim ({dim}) must be divisible by n_heads ({n_heads})")
        self.n_heads, self.dropout = n_heads, dropout
        self.ln_1, self.ln_2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Linear(4 * dim, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = (y.view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2) for y in self.qkv(self.ln_1(x)).split(d, -1))
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        x = x + self.drop(self.proj(a.transpose(1, 2).reshape(b, t, d)))
        return x + self.drop(self.mlp(self.ln_2(x)))


class PreferenceTransformer(nn.Module):
    """The network: (obs, act, timesteps, valid) of shape (B, T, .) -> segment scores (B,) and per-step rewards (B, T)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        embed_dim: int = 256,
        n_layers: int = 3,
        n_heads: int = 1,
        pref_attn_dim: int = 256,
        dropout: float = 0.1,
        max_positions: int = 25,
    ):
        super().__init__()
        self.pref_attn_dim = pref_attn_dim
        self.embed_obs = nn.Linear(obs_dim, embed_dim)
        self.embed_act = nn.Linear(act_dim, embed_dim)
        self.embed_time = nn.Embedding(max_positions + 1, embed_dim)  # 0 = padding, 1..max_positions
        self.ln_in = nn.LayerNorm(embed_dim)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(_Block(embed_dim, n_heads, dropout) for _ in range(n_layers))
        self.ln_f = nn.LayerNorm(embed_dim)
        self.pref = nn.Linear(embed_dim, 2 * pref_attn_dim + 1)

    def forward(
        self, obs: torch.Tensor, act: torch.Tensor, timesteps: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, t, _ = obs.shape
        time = self.embed_time(timesteps)
        x = torch.stack([self.embed_obs(obs) + time, self.embed_act(act) + time], dim=2).reshape(b, 2 * t, -1)
        x = self.drop(self.ln_in(x))
        # every token may attend to itself, so padded rows stay finite and never leak into real ones
        eye = torch.eye(2 * t, dtype=torch.bool, device=x.device)
        tok_valid = valid.repeat_interleave(2, dim=1)
        mask = (torch.tril(torch.ones_like(eye)) & tok_valid[:, None, :]) | eye
        for block in self.blocks:
            x = block(x, mask[:, None])
        h = self.ln_f(x)[:, 1::2]  # outputs at the a_t tokens (they see s_<=t and a_<=t)
        # bf16: the reward head and the preference attention in fp32
        return in_fp32(lambda z: self._head(z, valid), h)

    def _head(self, h: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d, t = self.pref_attn_dim, h.shape[1]
        q, k, r = self.pref(h).split([d, d, 1], dim=-1)
        pmask = valid[:, None, :] | torch.eye(t, dtype=torch.bool, device=h.device)
        z = F.scaled_dot_product_attention(q[:, None], k[:, None], r[:, None], attn_mask=pmask[:, None])[:, 0, :, 0]
        score = (z * valid).sum(1) / valid.sum(1).clamp_min(1)
        return score, r[..., 0]


#: the learning-rate schedules of ``PTReward``: the PT code's ``scheduler_type`` ``'CosineDecay'``, ``'OnlyWarmup'``
#: and ``'none'`` (``JaxPref/PrefTransformer.py``)
LR_SCHEDULES = ("cosine", "warmup", "constant")
#: the cosine schedule's peak, in units of the base learning rate (``peak_value=trans_lr * 10`` in the PT code)
PEAK_LR_FACTOR = 10.0


def learning_rate_at(step: int, base_lr: float, total_steps: int, warmup_steps: int, schedule: str = "cosine") -> float:
    """The learning rate of optimizer update ``step`` (0-based), as optax's schedules give it in the PT code.

    ``"cosine"`` (``optax.warmup_cosine_decay_schedule(init_value=lr, peak_value=10 lr, warmup_steps, decay_steps=
    total_steps, end_value=lr)``): linear from ``lr`` to ``10 lr`` over the ``warmup_steps`` first updates, then
    ``lr + (10 lr - lr) (1 + cos(pi t / (total_steps - warmup_steps))) / 2`` with ``t = step - warmup_steps``, held
    at ``lr`` past the end. ``"warmup"`` (``'OnlyWarmup'``): linear from 0 to ``lr``, then constant. ``"constant"``:
    ``lr``.
    """
    if schedule == "constant":
        return float(base_lr)
    if schedule == "warmup":
        return float(base_lr) * step / warmup_steps if step < warmup_steps else float(base_lr)
    if schedule != "cosine":
        raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {schedule!r}")
    peak = PEAK_LR_FACTOR * base_lr
    if step < warmup_steps:
        return float(base_lr + (peak - base_lr) * step / warmup_steps)
    decay = total_steps - warmup_steps
    t = min(step - warmup_steps, decay)
    return float(base_lr + (peak - base_lr) * 0.5 * (1.0 + math.cos(math.pi * t / decay)))


class PTReward(BaseEstimator):
    """Preference Transformer reward model with the ``RewardEnsemble`` interface (one model, no ensemble).

    Architecture defaults follow the setting the CUDA/LiRE code used (also the PT code's config defaults): 3 layers,
    1 head, embedding 256, dropout 0.1, relabeling window 25. Training follows the PT code: AdamW with base learning
    rate 1e-4 and weight decay 1e-4 on every parameter, the learning rate warmed up over the first
    ``warmup_fraction`` of the updates to 10x and decayed back on a cosine (``lr_schedule``), and the weights of the
    epoch with the lowest evaluation loss are kept. The evaluation pairs are ``val_preferences`` when ``fit`` gets
    them, else a random ``val_fraction`` of the training pairs (seeded from ``random_state``), which stay in the
    training set as in the PT code unless ``val_holdout=True``; ``val_fraction=0`` selects on the training loss.
    Positions are window-local (1..T, 0 for padding), as in the PT code.

    ``precision="bf16"`` trains the embeddings and transformer blocks under bf16 autocast, the reward head and the
    preference attention in fp32; ``"auto"`` picks bf16 where the device has fast bf16 matmuls (``precision_``
    holds the choice). Prediction and the evaluation loss run in fp32. ``verbose=1`` shows a progress bar over
    epochs (loss, accuracy, evaluation loss).
    """

    def __init__(
        self,
        n_layers: int = 3,
        n_heads: int = 1,
        embed_dim: int = 256,
        pref_attn_dim: int = 256,
        dropout: float = 0.1,
        learning_rate: float = 1e-4,
        weight_decay: float = 1e-4,
        lr_schedule: str = "cosine",
        warmup_fraction: float = 0.1,
        val_fraction: float = 0.1,
        val_holdout: bool = False,
        batch_size: int = 32,
        n_epochs: int = 200,
        max_steps: int | None = None,
        context_length: int = 25,
        device: str = "cpu",
        random_state: int | None = None,
        predict_batch_size: int = 1024,
        precision: str = DEFAULT_PRECISION,
        verbose: int = 0,
    ):
        self.n_layers = n_layers
        self.n_heads = n_heads
        self.embed_dim = embed_dim
        self.pref_attn_dim = pref_attn_dim
        self.dropout = dropout
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.lr_schedule = lr_schedule
        self.warmup_fraction = warmup_fraction
        self.val_fraction = val_fraction
        self.val_holdout = val_holdout
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.max_steps = max_steps
        self.context_length = context_length
        self.device = device
        self.random_state = random_state
        self.predict_batch_size = predict_batch_size
        self.precision = precision
        self.verbose = verbose

    def _build(self, obs_dim: int, act_dim: int, max_positions: int) -> PreferenceTransformer:
        return PreferenceTransformer(
            obs_dim, act_dim, self.embed_dim, self.n_layers, self.n_heads, self.pref_attn_dim, self.dropout, max_positions
        )

    def _check_params(self) -> None:
        for name in ("n_layers", "n_heads", "embed_dim", "pref_attn_dim", "batch_size", "n_epochs", "context_length"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate!r}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if not 0 <= self.warmup_fraction < 1:
            raise ValueError(f"warmup_fraction must be in [0, 1), got {self.warmup_fraction!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        _common.check_max_steps(self.max_steps)
        check_precision(self.precision, "precision")

    def _rng_devices(self, device: torch.device) -> list[int]:
        return [device.index or 0] if device.type == "cuda" else []

    def _optimizer(self, net: nn.Module) -> torch.optim.AdamW:
        """AdamW over every parameter of ``net`` in one group (weights, biases, LayerNorm and embeddings alike), as
        the PT code's ``optax.adamw`` with no mask; torch's decoupled decay ``p -= lr_t * wd * p`` is optax's
        ``add_decayed_weights`` followed by the scheduled learning rate."""
        return torch.optim.AdamW(net.parameters(), lr=self.learning_rate, weight_decay=self.weight_decay)

    def _schedule_steps(self, n_train: int) -> tuple[int, int, int]:
        """(epochs, total updates, warm-up updates): the epochs ``max_steps`` allows, ``n_epochs *
        ceil(n_train / batch_size)`` and, as the PT code computes it, ``int(n_epochs * warmup_fraction *
        steps_per_epoch)``."""
        per_epoch = -(-n_train // self.batch_size)
        n_epochs = _common.capped_epochs(self.n_epochs, self.max_steps, n_train, self.batch_size)
        return n_epochs, n_epochs * per_epoch, int(n_epochs * self.warmup_fraction * per_epoch)

    def _epoch_end(self, epoch: int, net: nn.Module) -> None:
        """Called after each epoch's evaluation with the current network (a no-op; tests snapshot weights here)."""

    # ------------------------------------------------------------------ fitting
    def fit(self, preferences: PreferenceDataset, val_preferences: PreferenceDataset | None = None) -> PTReward:
        """Train on ``preferences`` (bound to an ``OfflineDataset``); returns ``self``. The weights kept are those of
        the epoch with the lowest evaluation loss: on ``val_preferences`` if given, else on a ``val_fraction`` of
        ``preferences`` (see the class docstring)."""
        self._check_params()
        dataset = _common.bound_dataset(preferences, "PTReward.fit")
        if val_preferences is not None:
            val_ds = _common.bound_dataset(val_preferences, "PTReward.fit", "val_preferences")
            _common.check_dataset_dims(val_ds, dataset.obs_dim, dataset.act_dim, "PTReward.fit (val_preferences)")
        _common.check_labels(preferences.mu, "PTReward.fit")
        device = _common.resolve_device(self.device)
        precision = resolve_precision(self.precision, device)
        length = preferences.segment_length
        max_positions = max(length, self.context_length)
        obs, act, rows = _segment_table(preferences, device)
        mu = torch.as_tensor(preferences.mu, device=device)
        n_pairs = rows.shape[0]
        steps = torch.arange(1, length + 1, device=device)
        seed = _common.torch_seed(self.random_state)

        # the evaluation pairs: (obs, act, rows, mu) of the pairs whose loss picks the epoch, or None
        train_idx, val_idx, selection = np.arange(n_pairs), None, "train_loss"
        evaluation = None
        if val_preferences is not None:
            if val_preferences.segment_length > max_positions:
                raise ValueError(
                    f"PTReward.fit: val_preferences segments of {val_preferences.segment_length} steps exceed the "
                    f"model's {max_positions} positions"
                )
            v_obs, v_act, v_rows = _segment_table(val_preferences, device)
            evaluation = (v_obs, v_act, v_rows, torch.as_tensor(val_preferences.mu, device=device))
            selection = "val_preferences"
        elif self.val_fraction > 0:
            n_val = max(1, int(n_pairs * self.val_fraction))  # the PT code: int(num_query * 0.1) pairs
            if self.val_holdout and n_val >= n_pairs:
                raise ValueError(f"PTReward.fit: val_holdout with {n_pairs} pairs leaves no pair to train on")
            val_idx = np.sort(np.random.default_rng([seed, 1]).choice(n_pairs, n_val, replace=False))
            if self.val_holdout:
                train_idx = np.setdiff1d(train_idx, val_idx)
            sel = torch.as_tensor(val_idx, device=device)
            evaluation = (obs, act, rows[sel], mu[sel])
            selection = "holdout" if self.val_holdout else "train_subset"
        n_train = len(train_idx)
        train_idx_t = torch.as_tensor(train_idx, device=device)
        mu_train = mu[train_idx_t]
        n_epochs, total_steps, warmup_steps = self._schedule_steps(n_train)

        with torch.random.fork_rng(devices=self._rng_devices(device)):
            torch.manual_seed(seed)
            net = self._build(dataset.obs_dim, dataset.act_dim, max_positions).to(device)
            optimizer = self._optimizer(net)
            best_loss, best_epoch = float("inf"), 0
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            train_loss = np.zeros(n_epochs)
            val_loss = np.full(n_epochs, np.nan) if evaluation is not None else None
            lrs = np.zeros(total_steps)
            step = 0
            bar = _common.epoch_bar(n_epochs, "PT", self.verbose)
            for epoch in bar:
                net.train()
                perm = train_idx_t[torch.randperm(n_train).to(device)]
                total, correct = 0.0, 0
                for lo in range(0, n_train, self.batch_size):
                    batch = perm[lo : lo + self.batch_size]
                    seg = rows[batch].reshape(-1, length)  # (2B, L): first, second, first, ...
                    valid = torch.ones(seg.shape, dtype=torch.bool, device=device)
                    with autocast(precision, device):
                        score, _ = net(obs[seg], act[seg], steps.expand_as(seg), valid)
                    score = score.view(-1, 2)
                    loss = F.binary_cross_entropy_with_logits(score[:, 1] - score[:, 0], mu[batch])
                    lrs[step] = learning_rate_at(step, self.learning_rate, total_steps, warmup_steps, self.lr_schedule)
                    for group in optimizer.param_groups:
                        group["lr"] = float(lrs[step])
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    step += 1
                    total += float(loss.detach()) * len(batch)
                    if not bar.disable:
                        correct += int(_common.n_ordered(score[:, 0], score[:, 1], mu[batch]))
                train_loss[epoch] = total / n_train
                criterion = float(train_loss[epoch])
                if evaluation is not None:
                    val_loss[epoch] = criterion = _pair_loss(net, *evaluation, self.predict_batch_size)
                if criterion < best_loss:  # strictly lower: a tie keeps the earlier epoch
                    best_loss, best_epoch = criterion, epoch
                    best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
                self._epoch_end(epoch, net)
                current_val = None if val_loss is None else float(val_loss[epoch])
                if not bar.disable:
                    bar.set_postfix(_common.epoch_postfix(float(train_loss[epoch]), correct, mu_train, current_val),
                                    refresh=False)  # fmt: skip
                if self.verbose >= 2 and (epoch % 10 == 0 or epoch == n_epochs - 1):
                    extra = "" if current_val is None else f", eval loss {current_val:.4f}"
                    bar.write(f"epoch {epoch}: train loss {train_loss[epoch]:.4f}{extra}")
            bar.close()

        net.load_state_dict(best_state)
        net.eval()
        self.net_, self.device_, self.precision_ = net, device, precision
        self.obs_dim_, self.act_dim_ = dataset.obs_dim, dataset.act_dim
        self.n_features_in_ = dataset.obs_dim + dataset.act_dim
        self.segment_length_ = length
        self.max_positions_ = max_positions
        self.best_epoch_, self.best_loss_ = best_epoch, best_loss
        self.n_epochs_ = n_epochs
        self.selection_, self.val_indices_ = selection, val_idx
        self.history_ = {"train_loss": train_loss, "lr": lrs}
        if val_loss is not None:
            self.history_["val_loss"] = val_loss
        self.val_loss_ = val_loss
        trained = preferences if n_train == n_pairs else preferences.subset(train_idx)
        self.train_accuracy_ = self.score(trained)
        self.val_accuracy_ = self.score(val_preferences) if val_preferences is not None else None
        return self

    # ------------------------------------------------------------------ prediction
    def _check_fitted(self) -> None:
        if not hasattr(self, "net_"):
            raise RuntimeError("this PTReward is not fitted yet; call fit(preferences) or PTReward.load(path)")

    @torch.no_grad()
    def prob_second(self, preferences: PreferenceDataset) -> np.ndarray:
        """P(second preferred) for every pair, shape (M,)."""
        self._check_fitted()
        ds = _common.bound_dataset(preferences, "PTReward.prob_second")
        _common.check_dataset_dims(ds, self.obs_dim_, self.act_dim_, "PTReward.prob_second")
        length = preferences.segment_length
        if length > self.max_positions_:
            raise ValueError(f"PTReward: segments of {length} steps exceed the model's {self.max_positions_} positions")
        obs, act, rows = _segment_table(preferences, self.device_)
        seg = rows.reshape(-1, length)
        steps = torch.arange(1, length + 1, device=self.device_).expand_as(seg)
        valid = torch.ones(seg.shape, dtype=torch.bool, device=self.device_)
        scores = []
        for lo in range(0, len(seg), self.predict_batch_size):
            sl = slice(lo, lo + self.predict_batch_size)
            scores.append(self.net_(obs[seg[sl]], act[seg[sl]], steps[sl], valid[sl])[0])
        score = torch.cat(scores).view(-1, 2)
        return torch.sigmoid(score[:, 1] - score[:, 0]).cpu().numpy()

    def score(self, preferences: PreferenceDataset) -> float:
        """Accuracy over the non-tie pairs (NaN if all are ties)."""
        return float(_common.accuracy(preferences.mu, self.prob_second(preferences)))

    @torch.no_grad()
    def _predict_windows(self, obs: np.ndarray, act: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        """Reward at the last position of the left-padded window of the ``context_length`` latest steps of each row."""
        n, w = obs.shape[0], self.context_length
        out = np.empty(n, dtype=np.float32)
        offsets = np.arange(-w + 1, 1)
        for lo in range(0, n, self.predict_batch_size):
            rows = np.arange(lo, min(lo + self.predict_batch_size, n))
            idx = rows[:, None] + offsets[None, :]
            valid = idx >= episode_start[rows][:, None]
            idx = np.where(valid, idx, rows[:, None])
            n_valid = valid.sum(1)
            steps = np.where(valid, np.arange(w)[None, :] - (w - n_valid)[:, None] + 1, 0)
            o = torch.as_tensor(obs[idx] * valid[..., None], device=self.device_)
            a = torch.as_tensor(act[idx] * valid[..., None], device=self.device_)
            t = torch.as_tensor(steps, dtype=torch.long, device=self.device_)
            v = torch.as_tensor(valid, device=self.device_)
            out[rows] = self.net_(o, a, t, v)[1][:, -1].cpu().numpy()
        return out

    def predict_dataset(self, dataset: OfflineDataset) -> np.ndarray:
        """Per-step reward (N,) for every transition: for step t, the window of the last ``context_length`` steps of
        its own episode (left-padded at the episode start), read at the last position."""
        self._check_fitted()
        _common.check_dataset_dims(dataset, self.obs_dim_, self.act_dim_, "PTReward.predict_dataset")
        obs, act = _common.check_inputs(dataset.observations, dataset.actions, self.obs_dim_, self.act_dim_, "PTReward")
        starts = np.repeat(dataset.episode_starts[:-1], dataset.episode_lengths)
        return self._predict_windows(obs, act, starts)

    def predict(self, observations: np.ndarray, actions: np.ndarray, episode_starts: np.ndarray | None = None) -> np.ndarray:
        """Per-step reward (N,) of consecutive steps; ``episode_starts`` (row offsets where episodes begin, default
        one episode from row 0) bounds the causal windows. A single step has no context: its window is only itself."""
        self._check_fitted()
        obs, act = _common.check_inputs(observations, actions, self.obs_dim_, self.act_dim_, "PTReward.predict")
        n = obs.shape[0]
        if episode_starts is None:
            first = np.zeros(n, dtype=np.int64)
        else:
            es = check_array(episode_starts, "episode_starts", ndim=1).astype(np.int64)
            if es.size == 0 or es[0] != 0 or np.any(np.diff(es) <= 0) or es[-1] > n:
                raise DataError(f"must rise strictly from 0 and stay within the {n} rows", field="episode_starts")
            first = es[np.searchsorted(es, np.arange(n), side="right") - 1]
        return self._predict_windows(obs, act, first)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, force: bool = True) -> Path:
        """Write hyper-parameters, weights, dims and fit results to a torch file (atomic)."""
        self._check_fitted()
        obj: dict[str, Any] = {
            "format": "PTReward",
            "version": _common.FILE_FORMAT_VERSION,
            "params": self.get_params(),
            "obs_dim": self.obs_dim_,
            "act_dim": self.act_dim_,
            "segment_length": self.segment_length_,
            "max_positions": self.max_positions_,
            "precision_": self.precision_,
            "state_dict": {k: v.detach().cpu() for k, v in self.net_.state_dict().items()},
            "fit": {
                "best_epoch": self.best_epoch_,
                "best_loss": self.best_loss_,
                "selection": self.selection_,
                "val_indices": None if self.val_indices_ is None else torch.as_tensor(self.val_indices_),
                "train_accuracy": self.train_accuracy_,
                "val_accuracy": self.val_accuracy_,
                "history_train_loss": torch.as_tensor(self.history_["train_loss"]),
                "history_val_loss": None if self.val_loss_ is None else torch.as_tensor(self.val_loss_),
                "history_lr": torch.as_tensor(self.history_["lr"]),
            },
        }
        return _common.save_checkpoint(obj, path, force)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | None = None) -> PTReward:
        """Load a file written by ``save``; ``device`` overrides the saved device setting."""
        obj = _common.load_checkpoint(path, "PTReward")
        params = dict(obj["params"])
        params["device"] = _common.loaded_device(params["device"], device)
        model = cls(**params)
        model.device_ = _common.resolve_device(model.device)
        model.precision_ = obj.get("precision_", "fp32")
        model.net_ = model._build(obj["obs_dim"], obj["act_dim"], obj["max_positions"])
        model.net_.load_state_dict(obj["state_dict"])
        model.net_.to(model.device_).eval()
        model.obs_dim_, model.act_dim_ = obj["obs_dim"], obj["act_dim"]
        model.n_features_in_ = model.obs_dim_ + model.act_dim_
        model.segment_length_, model.max_positions_ = obj["segment_length"], obj["max_positions"]
        fit = obj["fit"]
        model.best_epoch_, model.best_loss_ = fit["best_epoch"], fit["best_loss"]
        model.train_accuracy_, model.val_accuracy_ = fit["train_accuracy"], fit["val_accuracy"]
        model.history_ = {"train_loss": fit["history_train_loss"].numpy()}
        model.n_epochs_ = len(model.history_["train_loss"])
        # files written before the PT schedule and evaluation-loss selection lack these entries
        model.selection_ = fit.get("selection", "train_loss")
        val_indices = fit.get("val_indices")
        model.val_indices_ = None if val_indices is None else val_indices.numpy()
        val_loss = fit.get("history_val_loss")
        model.val_loss_ = None if val_loss is None else val_loss.numpy()
        if model.val_loss_ is not None:
            model.history_["val_loss"] = model.val_loss_
        if fit.get("history_lr") is not None:
            model.history_["lr"] = fit["history_lr"].numpy()
        return model


@torch.no_grad()
def _pair_loss(
    net: PreferenceTransformer, obs: torch.Tensor, act: torch.Tensor, rows: torch.Tensor, mu: torch.Tensor, batch: int
) -> float:
    """Mean BCE over the pairs ``rows`` (M, 2, L) with labels ``mu``: eval mode (no dropout), fp32, as the PT code's
    ``_eval_pref_step`` (``training=False``); restores the training mode it found."""
    was_training = net.training
    net.eval()
    length = rows.shape[-1]
    seg = rows.reshape(-1, length)
    steps = torch.arange(1, length + 1, device=seg.device).expand_as(seg)
    valid = torch.ones(seg.shape, dtype=torch.bool, device=seg.device)
    scores = [net(obs[seg[lo : lo + batch]], act[seg[lo : lo + batch]], steps[lo : lo + batch], valid[lo : lo + batch])[0]
              for lo in range(0, len(seg), batch)]  # fmt: skip
    score = torch.cat(scores).view(-1, 2)
    loss = F.binary_cross_entropy_with_logits(score[:, 1] - score[:, 0], mu, reduction="sum") / len(mu)
    net.train(was_training)
    return float(loss)


def _segment_table(preferences: PreferenceDataset, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Observations (U, obs_dim) and actions (U, act_dim) of the U distinct rows used, and each pair's rows (M, 2, L)."""
    dataset = preferences.dataset
    rows = _common.pair_rows(preferences)
    unique, inverse = np.unique(rows, return_inverse=True)
    obs = check_array(dataset.observations[unique], "observations").astype(np.float32)
    act = check_array(dataset.actions[unique], "actions").astype(np.float32)
    return (
        torch.as_tensor(obs, device=device),
        torch.as_tensor(act, device=device),
        torch.as_tensor(inverse.reshape(rows.shape), dtype=torch.long, device=device),
    )
