"""Pieces the algorithms that learn from preference pairs directly (IPL, DPPO) share: the check of their
``preferences`` argument and a sampler of labeled segment pairs."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import DataError


def check_preferences(preferences: Any, owner: str) -> PreferenceDataset:
    """A non-empty ``PreferenceDataset`` bound to its ``OfflineDataset``, with one segment length."""
    if not isinstance(preferences, PreferenceDataset):
        raise TypeError(f"{owner}: preferences must be a PreferenceDataset, got {type(preferences).__name__}")
    preferences.require_dataset(owner=owner)
    if len(preferences) == 0:
        raise DataError(f"{owner}: preferences hold no pairs", field="mu")
    _ = preferences.segment_length  # raises when pairs mix lengths
    return preferences


class SegmentSampler:
    """Minibatches of preference pairs as flat step tensors, on the algorithm's device.

    Observations are standardised like the transitions and actions scaled to [-1, 1] before they are stored.
    ``sample()`` returns ``(obs, actions, next_obs, not_done)`` of shape ``(B * 2 * L, ...)`` ordered
    pair, side, step, and ``mu (B,)``.
    """

    def __init__(
        self,
        preferences: PreferenceDataset,
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
        scale_action: Any,
        batch_size: int,
        subsample_size: int | None,
        device: th.device | str,
        seed: int,
    ) -> None:
        ds = preferences.dataset
        assert ds is not None
        rows = np.stack(preferences.indices(), axis=1)  # (M, 2, L)
        length = rows.shape[-1]
        if subsample_size is not None and not 1 <= subsample_size <= length:
            raise ValueError(f"subsample_size must be in [1, {length}] (the segment length), got {subsample_size}")
        self.length = length if subsample_size is None else int(subsample_size)
        self.batch_size = int(batch_size)
        self.n_pairs = len(rows)

        def tensor(x: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.ascontiguousarray(x), dtype=th.float32, device=device)

        actions = np.clip(scale_action(ds.actions[rows]), -1.0, 1.0)
        self.obs = tensor((ds.observations[rows] - obs_mean) / obs_std)
        self.next_obs = tensor((ds.next_observations[rows] - obs_mean) / obs_std)
        self.actions = tensor(actions)
        self.not_done = tensor(1.0 - ds.terminals[rows])
        self.mu = tensor(preferences.mu)
        self.generator = th.Generator(device=device)
        self.generator.manual_seed(int(seed))
        self._offsets = th.arange(self.length, device=device)
        self._full = length

    def __len__(self) -> int:
        return self.n_pairs

    def sample(self) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        b = self.batch_size
        idx = th.randint(self.n_pairs, (b,), generator=self.generator, device=self.mu.device)
        obs, act, nxt, nd = self.obs[idx], self.actions[idx], self.next_obs[idx], self.not_done[idx]
        if self.length < self._full:
            # one random window per pair, the same steps on both sides (the reference's subsampling)
            start = th.randint(self._full - self.length + 1, (b,), generator=self.generator, device=idx.device)
            steps = (start[:, None] + self._offsets)[:, None, :].expand(b, 2, self.length)
            obs, act, nxt = (x.gather(2, steps[..., None].expand(*steps.shape, x.shape[-1])) for x in (obs, act, nxt))
            nd = nd.gather(2, steps)
        return obs.flatten(0, 2), act.flatten(0, 2), nxt.flatten(0, 2), nd.flatten(), self.mu[idx]
