"""Feedback from rankings built with the teacher: LiRE (binary-insertion ranked list) and SeqRank (sequential chains).

Both spend the label budget (``n_queries`` teacher comparisons) instead of using a score model, and turn each
ranked list (chain) into every pair within it, as LiRE's ``Reward_learning/learn_reward.py`` (``train``) builds
its pairs: a lower group is worse, the same group is a tie (mu 0.5); segments of different lists are not paired.
CUDA can run on top: ``CUDAAugmenter().fit(lire.refined_, score_model=ensemble_trained_on_lire)`` (the paper's Fig. 4b).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_pref.augment.base import BaseAugmenter, make_pairs, resolve_dataset
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import DataError


def ranking_pairs(key: np.ndarray, group: np.ndarray, chain: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of entries in the same chain (list) as (worse entry, better entry, mu): mu 1, or 0.5 when both
    sit in the same group. ``key`` identifies each entry's segment, ``group`` its rank in its chain (higher =
    better). Pairs of one segment with itself are dropped, and a segment pair found twice is kept once.
    """
    key, group, chain = (np.asarray(a, dtype=np.int64) for a in (key, group, chain))
    order = np.lexsort((group, chain))
    i, j = np.triu_indices(len(key), 1)
    i, j = order[i], order[j]  # sorted by group within a chain, so group[i] <= group[j] where chains match
    keep = (chain[i] == chain[j]) & (key[i] != key[j])
    i, j = i[keep], j[keep]
    mu = np.where(group[i] == group[j], 0.5, 1.0)
    lo, hi = np.minimum(key[i], key[j]), np.maximum(key[i], key[j])
    _, first = np.unique(lo * (int(key.max()) + 1) + hi, return_index=True)
    first = np.sort(first)
    return i[first], j[first], mu[first]


class _RankingAugmenter(BaseAugmenter):
    uses_score_model = False
    uses_teacher = True  # n_queries teacher comparisons replace the labeled pairs

    n_queries: int

    def _n_segments(self) -> int:
        """How many random segments ``fit`` draws: enough for ``n_queries`` comparisons."""
        return int(self.n_queries) + 1

    def _rank(
        self,
        compare: Callable[[int, int], float],
        n_segments: int,
        queries_left: Callable[[], int],
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rank segments 0..n_segments-1 (in that order); returns (segment, group rank in its chain, chain) of
        every entry. ``rng`` is the augmenter's generator (seeded by ``random_state``)."""
        raise NotImplementedError

    def fit(
        self,
        preferences: PreferenceDataset | None = None,
        score_model: Any = None,
        *,
        dataset: OfflineDataset | None = None,
        candidates: tuple[np.ndarray, np.ndarray] | None = None,
        teacher: Any = None,
    ) -> _RankingAugmenter:
        """Rank random training segments with ``teacher`` within ``n_queries`` comparisons; ``pairs_`` holds every
        pair the ranking implies and ``refined_`` adds them to ``preferences`` (if given)."""
        t0 = time.perf_counter()
        if teacher is None or not hasattr(teacher, "compare"):
            raise DataError(f"{type(self).__name__} needs teacher= (e.g. ScriptedTeacher()) to spend the label budget")
        if int(self.n_queries) < 1:
            raise ValueError(f"n_queries must be a positive integer, got {self.n_queries!r}")
        ds = resolve_dataset(preferences, dataset)
        if preferences is not None:
            preferences.validate(ds)
        rng = np.random.default_rng(self.random_state)
        if candidates is None:
            ep, st = ds.sample_segments(self._n_segments(), self.segment_length, "train", rng)
        else:
            ep = np.asarray(candidates[0], dtype=np.int64).reshape(-1)
            st = np.asarray(candidates[1], dtype=np.int64).reshape(-1)
            ds.segment_indices(ep, st, self.segment_length)
        if len(ep) < 2:
            raise DataError(f"ranking needs at least 2 segments, got {len(ep)}", field="candidates")
        self.segments_ = (ep, st)
        length = self.segment_length
        used = 0

        def compare(a: int, b: int) -> float:
            """mu = P(segment b preferred over segment a), one teacher query."""
            nonlocal used
            used += 1
            return float(teacher.compare(ds, int(ep[a]), int(st[a]), int(ep[b]), int(st[b]), segment_length=length))

        seg, group, chain = self._rank(compare, len(ep), lambda: int(self.n_queries) - used, rng)
        self.n_queries_used_ = used
        self.n_ranked_ = len(np.unique(seg))
        key = ds.episode_starts[ep[seg]] + st[seg]  # equal windows drawn twice are one segment
        worse, better, mu = ranking_pairs(key, group, chain)
        worse, better = seg[worse], seg[better]
        self.pairs_ = make_pairs(ds, ep[worse], st[worse], ep[better], st[better], length, self.name, rng, mu_hi=mu)
        self.refined_ = self.pairs_ if preferences is None or not len(preferences) else preferences.concat(self.pairs_)
        self.refined_.dataset = ds
        self.seconds_ = time.perf_counter() - t0
        return self


class LiREAugmenter(_RankingAugmenter):
    """LiRE: insert segments one at a time into a ranked list by binary search with the teacher (ties join a
    group), until ``n_queries`` comparisons are spent; a new list starts every ``q_budget`` comparisons.

    As LiRE's ``collect_feedback`` (``feedback_type="RLT"``, ``Reward_learning/reward_utils.py``):

    - the binary search compares the new segment with a *random* member of the middle group (drawn with the
      augmenter's generator, so the same ``random_state`` gives the same queries);
    - before each new segment, a list that has used ``q_budget`` or more comparisons is closed and the segment
      starts the next list (so a list can run a few comparisons past ``q_budget``, to finish an insertion, and
      500 queries with ``q_budget=100`` make 5 lists); ``q_budget=1`` is independent pairwise feedback;
    - a segment whose insertion runs out of budget is dropped (LiRE finishes the search, then discards it: the
      same lists, without the queries past the budget).

    Pairs come from each list separately (``ranking_pairs``). The first segment of a list costs no query: the
    second one is compared with it, as LiRE starts a list with one comparison of two new segments.

    :param q_budget: comparisons per ranked list (LiRE's ``q_budget``; 100 in its scripts); ``None``: one list
        for the whole budget (this class's behaviour before lists were split).
    Fitted: ``ranked_lists_`` (per list, the groups worst to best, as indices into ``segments_``),
    ``list_queries_`` (comparisons spent on each list), ``n_queries_used_``, ``n_ranked_``, ``pairs_``,
    ``refined_``.
    """

    name = "lire"

    def __init__(
        self, n_queries: int = 500, segment_length: int = 25, q_budget: int | None = 100, random_state: int | None = 0
    ):
        self.n_queries = n_queries
        self.segment_length = segment_length
        self.q_budget = q_budget
        self.random_state = random_state

    def _max_lists(self) -> int:
        if self.q_budget is None:
            return 1
        if int(self.q_budget) != self.q_budget or int(self.q_budget) < 1:
            raise ValueError(f"q_budget must be a positive integer or None, got {self.q_budget!r}")
        # every list but the last has used >= q_budget comparisons when the next one starts
        return -(-int(self.n_queries) // int(self.q_budget))

    def _n_segments(self) -> int:
        # each list's first segment is free, every other one costs at least one comparison
        return int(self.n_queries) + self._max_lists()

    def _rank(
        self,
        compare: Callable[[int, int], float],
        n_segments: int,
        queries_left: Callable[[], int],
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q_budget = None if self.q_budget is None else int(self.q_budget)
        self._max_lists()  # validates q_budget
        lists: list[list[list[int]]] = [[[0]]]
        list_queries = [0]
        for s in range(1, n_segments):  # inherently sequential: each query depends on the previous answer
            if queries_left() <= 0:
                break
            if q_budget is not None and list_queries[-1] >= q_budget:
                lists.append([[s]])
                list_queries.append(0)
                continue
            groups = lists[-1]
            lo, hi, placed, skipped = 0, len(groups), False, False
            while lo < hi:
                if queries_left() <= 0:
                    skipped = True
                    break
                mid = (lo + hi) // 2
                members = groups[mid]
                mu = compare(members[int(rng.integers(len(members)))], s)  # a random member of the middle group
                list_queries[-1] += 1
                if np.isnan(mu):
                    skipped = True
                    break
                if mu == 0.5:
                    members.append(s)
                    placed = True
                    break
                if mu > 0.5:
                    lo = mid + 1
                else:
                    hi = mid
            if skipped:
                continue
            if not placed:
                groups.insert(lo, [s])
        self.ranked_lists_ = [[np.asarray(g) for g in groups] for groups in lists]
        self.list_queries_ = np.asarray(list_queries)
        seg, group, chain = [], [], []
        for c, groups in enumerate(lists):
            for g, members in enumerate(groups):
                seg += members
                group += [g] * len(members)
                chain += [c] * len(members)
        return np.asarray(seg), np.asarray(group), np.asarray(chain)


class SeqRankAugmenter(_RankingAugmenter):
    """SeqRank: compare each new segment with the previous one (one query each). A chain grows while the direction
    holds, a tie joins the chain's end group, a flip starts a new chain from the previous segment and the new one.

    Fitted: ``chains_`` (per chain, the groups worst to best, as indices into ``segments_``), ``n_queries_used_``,
    ``n_ranked_``, ``pairs_``, ``refined_``.
    """

    name = "seqrank"

    def __init__(self, n_queries: int = 500, segment_length: int = 25, random_state: int | None = 0):
        self.n_queries = n_queries
        self.segment_length = segment_length
        self.random_state = random_state

    def _rank(
        self,
        compare: Callable[[int, int], float],
        n_segments: int,
        queries_left: Callable[[], int],
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        chains: list[tuple[list[list[int]], int]] = []  # (groups in sequence order, direction +1 up / -1 down / 0)
        groups: list[list[int]] = [[0]]
        direction = 0
        for s in range(1, n_segments):
            if queries_left() <= 0:
                break
            mu = compare(s - 1, s)
            if np.isnan(mu):  # skipped query: the chain ends, the new segment starts the next one
                chains.append((groups, direction))
                groups, direction = [[s]], 0
                continue
            if mu == 0.5:
                groups[-1].append(s)
                continue
            sign = 1 if mu > 0.5 else -1
            if direction in (0, sign):
                groups.append([s])
                direction = sign
            else:
                chains.append((groups, direction))
                groups, direction = [[s - 1], [s]], sign
        chains.append((groups, direction))
        # store every chain worst to best
        self.chains_ = [[np.asarray(g) for g in (gs[::-1] if d < 0 else gs)] for gs, d in chains]
        seg, group, chain = [], [], []
        for c, groups_c in enumerate(self.chains_):
            for g, members in enumerate(groups_c):
                seg += members.tolist()
                group += [g] * len(members)
                chain += [c] * len(members)
        return np.asarray(seg), np.asarray(group), np.asarray(chain)
