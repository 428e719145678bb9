"""What every augmenter shares: input checks, the candidate pool, segment statistics and pair building."""

from __future__ import annotations

import inspect
import time
import warnings
from typing import Any, Protocol

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import DataError


class ScoreModel(Protocol):
    """A score ensemble: ``segment_stats`` (preferred) or ``predict_members``."""

    def predict_members(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray: ...


def resolve_dataset(preferences: PreferenceDataset | None, dataset: OfflineDataset | None) -> OfflineDataset:
    """The dataset the pairs point into: ``dataset=`` or the one ``preferences`` is bound to."""
    if preferences is None:
        if dataset is None:
            raise DataError("no OfflineDataset: pass dataset=", field="dataset")
        ds = dataset
    else:
        ds = preferences.require_dataset(dataset)
    if not isinstance(ds, OfflineDataset):
        raise DataError(f"expected an OfflineDataset, got {type(ds).__name__}", field="dataset")
    return ds


def check_labeled(preferences: PreferenceDataset, dataset: OfflineDataset, segment_length: int) -> None:
    """Labeled pairs must lie inside ``dataset``, have ``segment_length`` steps and hold at least one preference."""
    if not isinstance(preferences, PreferenceDataset):
        raise DataError(f"expected a PreferenceDataset, got {type(preferences).__name__}", field="preferences")
    preferences.validate(dataset)
    if len(preferences) == 0:
        return
    if preferences.segment_length != segment_length:
        raise DataError(
            f"labeled segments have {preferences.segment_length} steps but segment_length={segment_length}",
            field="length_1",
        )
    if np.all(preferences.mu == 0.5):
        raise DataError(
            f"all {len(preferences)} labeled pairs are ties (mu = 0.5): a score model learns no order from them, "
            "so there is nothing to augment",
            field="mu",
        )


def count_cyclic_segments(preferences: PreferenceDataset) -> int:
    """Number of segments on a preference cycle (a strongly connected group of the 'worse -> better' graph)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    hard = preferences.mu != 0.5
    if not np.any(hard):
        return 0
    keys = np.stack(
        [
            np.concatenate([preferences.episode_1, preferences.episode_2]),
            np.concatenate([preferences.start_1, preferences.start_2]),
            np.concatenate([preferences.length_1, preferences.length_2]),
        ],
        axis=1,
    )
    _, node = np.unique(keys, axis=0, return_inverse=True)
    node = node.reshape(-1)
    m = len(preferences)
    n1, n2 = node[:m][hard], node[m:][hard]
    second_better = preferences.mu[hard] > 0.5
    src = np.where(second_better, n1, n2)
    dst = np.where(second_better, n2, n1)
    n_nodes = int(node.max()) + 1
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n_nodes, n_nodes))
    _, comp = connected_components(graph, directed=True, connection="strong")
    sizes = np.bincount(comp)
    return int(sizes[sizes > 1].sum())


def warn_on_cycles(preferences: PreferenceDataset) -> int:
    """Warn (and return the count) when labeled preferences contain cycles; augmentation still runs."""
    n = count_cyclic_segments(preferences)
    if n:
        warnings.warn(
            f"{n} labeled segments lie on preference cycles (e.g. A > B > C > A); the score model cannot fit them "
            "and augmented labels near them are less reliable",
            UserWarning,
            stacklevel=3,
        )
    return n


def sample_candidates(
    dataset: OfflineDataset,
    n: int,
    length: int,
    exclude: PreferenceDataset | None = None,
    rng: np.random.Generator | int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` distinct random windows of ``length`` steps from the training episodes, none equal (same episode and
    start) to a segment of ``exclude``; all remaining windows if fewer than ``n`` exist.

    Windows are drawn uniformly over all training windows without replacement. Windows that merely overlap a
    labeled segment are kept (the authors exclude exact matches only).
    """
    rng = np.random.default_rng(rng)
    eps = dataset.split_episodes("train")
    counts = np.maximum(dataset.episode_lengths[eps] - length + 1, 0).astype(np.int64)
    ends = np.cumsum(counts)
    offsets = ends - counts
    total = int(ends[-1]) if len(ends) else 0
    excluded = np.empty(0, dtype=np.int64)
    if exclude is not None and len(exclude):
        pos = np.full(dataset.n_episodes, -1, dtype=np.int64)
        pos[eps] = np.arange(len(eps))
        ep_x = np.concatenate([exclude.episode_1, exclude.episode_2])
        st_x = np.concatenate([exclude.start_1, exclude.start_2])
        p = pos[ep_x]
        ok = p >= 0
        ok[ok] = st_x[ok] < counts[p[ok]]
        excluded = np.unique(offsets[p[ok]] + st_x[ok])
    available = total - len(excluded)
    if available <= 0:
        raise DataError(
            f"empty candidate pool: the training split ({len(eps)} episodes) has {total} windows of {length} steps"
            + (f", all {len(excluded)} of them labeled" if total else ""),
            field="n_candidates",
        )
    m = min(int(n), available)
    draw = rng.choice(total, size=min(total, m + len(excluded)), replace=False)
    keep = draw[~np.isin(draw, excluded)][:m]
    which = np.searchsorted(ends, keep, side="right")
    return eps[which].astype(np.int64), (keep - offsets[which]).astype(np.int64)


def segment_stats(
    model: Any, dataset: OfflineDataset, episodes: np.ndarray, starts: np.ndarray, length: int
) -> tuple[np.ndarray, np.ndarray]:
    """R-hat (Eq. 4) and u (Eq. 5) of each segment from a score ensemble (``segment_stats`` or ``predict_members``)."""
    if model is None:
        raise DataError("this augmenter needs score_model= (a fitted ensemble, e.g. RewardEnsemble(kind='exp'))")
    if hasattr(model, "segment_stats"):
        R, u = model.segment_stats(dataset, episodes, starts, length)
    elif hasattr(model, "predict_members"):
        idx = dataset.segment_indices(episodes, starts, length)
        r = np.asarray(model.predict_members(dataset.observations[idx.ravel()], dataset.actions[idx.ravel()]), np.float64)
        r = r.reshape(r.shape[0], *idx.shape)
        R, u = r.mean(axis=0).sum(axis=1), np.sqrt(r.var(axis=0).sum(axis=1))
    else:
        raise DataError(f"score model {type(model).__name__} has neither segment_stats nor predict_members")
    R = np.asarray(R, dtype=np.float64).reshape(-1)
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    if R.shape != (len(episodes),) or u.shape != R.shape:
        raise DataError(f"score model returned shapes {R.shape}, {u.shape} for {len(episodes)} segments")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(u))):
        raise DataError("score model returned NaN or inf segment statistics", field="R_hat")
    return R, u


def make_pairs(
    dataset: OfflineDataset,
    ep_lo: np.ndarray,
    st_lo: np.ndarray,
    ep_hi: np.ndarray,
    st_hi: np.ndarray,
    length: int,
    source: str,
    rng: np.random.Generator,
    mu_hi: np.ndarray | float = 1.0,
) -> PreferenceDataset:
    """Pairs where the ``hi`` side is preferred with probability ``mu_hi`` (1 = hard, 0.5 = tie).

    Which side comes first is a coin flip per pair, so no consumer can learn "the second one is better"; the
    Bradley-Terry losses we use are symmetric, so this changes nothing for them.
    """
    m = len(ep_lo)
    mu_hi = np.broadcast_to(np.asarray(mu_hi, dtype=np.float64), (m,))
    swap = rng.random(m) < 0.5
    return PreferenceDataset(
        episode_1=np.where(swap, ep_hi, ep_lo),
        start_1=np.where(swap, st_hi, st_lo),
        episode_2=np.where(swap, ep_lo, ep_hi),
        start_2=np.where(swap, st_lo, st_hi),
        mu=np.where(swap, 1.0 - mu_hi, mu_hi),
        length_1=length,
        source=source,
        dataset=dataset,
    )


def empty_pairs(dataset: OfflineDataset | None, length: int, source: str) -> PreferenceDataset:
    e = np.empty(0, dtype=np.int64)
    return PreferenceDataset(e, e, e, e, np.empty(0), length_1=length, source=source, dataset=dataset)


class BaseAugmenter:
    """scikit-learn-style augmenter: hyper-parameters in ``__init__``, ``fit`` fills ``pairs_`` and ``refined_``.

    Subclasses that use the score ensemble implement ``_augment(n, R, u, rng)``: given the ``n`` candidate
    segments' predicted returns ``R`` and uncertainties ``u`` (shape ``(n,)`` each) and a numpy ``Generator``,
    return the candidate indices ``(lower, higher)`` of the new pairs (the higher side is labeled preferred).
    ``fit`` does the rest (candidate pool, pair table, ``refined_``). Register one with
    ``sb3_pref.augment.register_augmenter``; docs/adding-an-augmenter.md shows a whole example.
    """

    name = "base"
    # What the pipeline runs before this augmenter: a score ensemble on the labeled pairs (uses_score_model), and
    # the labeled pairs themselves unless the augmenter spends the label budget on teacher queries (uses_teacher).
    uses_score_model = True
    uses_teacher = False

    n_pairs: int
    n_candidates: int
    segment_length: int
    random_state: int | None

    def get_params(self) -> dict[str, Any]:
        sig = inspect.signature(type(self).__init__)
        return {p: getattr(self, p) for p in sig.parameters if p != "self"}

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({params})"

    @property
    def source(self) -> str:
        return f"aug:{self.name}"

    def fit(
        self,
        preferences: PreferenceDataset,
        score_model: Any = None,
        *,
        dataset: OfflineDataset | None = None,
        candidates: tuple[np.ndarray, np.ndarray] | None = None,
        teacher: Any = None,
    ) -> BaseAugmenter:
        """Augment the labeled ``preferences`` using ``score_model``; fills ``pairs_`` (F_aug) and ``refined_``.

        ``candidates=(episodes, starts)`` replaces the random candidate pool (``n_candidates`` training windows).
        """
        t0 = time.perf_counter()
        ds = resolve_dataset(preferences, dataset)
        check_labeled(preferences, ds, self.segment_length)
        self.n_cyclic_ = warn_on_cycles(preferences)
        rng = np.random.default_rng(self.random_state)
        if candidates is None:
            ep, st = sample_candidates(ds, self.n_candidates, self.segment_length, exclude=preferences, rng=rng)
        else:
            ep = np.asarray(candidates[0], dtype=np.int64).reshape(-1)
            st = np.asarray(candidates[1], dtype=np.int64).reshape(-1)
            if len(ep) == 0:
                raise DataError("empty candidate pool: candidates= holds no segments", field="candidates")
            ds.segment_indices(ep, st, self.segment_length)  # checks every window fits
        if len(ep) < 2:
            raise DataError(f"the candidate pool holds {len(ep)} segment; pairs need at least 2", field="n_candidates")
        self.candidates_ = (ep, st)
        t1 = time.perf_counter()
        self.R_, self.u_ = segment_stats(score_model, ds, ep, st, self.segment_length)
        t2 = time.perf_counter()
        lo, hi = self._augment(len(ep), self.R_, self.u_, rng)
        t3 = time.perf_counter()
        self.pairs_ = make_pairs(ds, ep[lo], st[lo], ep[hi], st[hi], self.segment_length, self.source, rng)
        self.pair_index_ = (lo, hi)
        self.refined_ = preferences.concat(self.pairs_)
        self.refined_.dataset = ds
        self.seconds_ = time.perf_counter() - t0
        self.timings_ = {"candidates": t1 - t0, "score_model": t2 - t1, "selection": t3 - t2, "total": self.seconds_}
        return self

    def _augment(self, n: int, R: np.ndarray, u: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Candidate indices (lower, higher) of the augmented pairs; the higher side is labeled preferred."""
        raise NotImplementedError
