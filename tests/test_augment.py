"""CUDA (Algorithm 1), the baseline augmenters, LiRE / SeqRank, bad input and ``sb3-pref augment``."""

import json

import numpy as np
import pytest
from scipy.special import expit

from sb3_pref.augment import AUGMENTERS, CUDAAugmenter, make_augmenter
from sb3_pref.augment.base import sample_candidates
from sb3_pref.augment.cuda import allocate, sample_separated_pairs
from sb3_pref.augment.diagnostics import agreement
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.utils import DataError

from conftest import mixed_quality_dataset

L = 10  # segment length in these tests


class NoisyScoreModel:
    """Test double for a score ensemble: member n predicts w_n * f0 + b_n * f1 (f1 is unrelated to the reward),
    so members disagree more on some segments than on others."""

    def __init__(self, n_members=7, spread=0.3, seed=0):
        rng = np.random.default_rng(seed)
        self.w = rng.normal(1.0, spread, size=n_members)
        self.b = rng.normal(0.0, spread, size=n_members)

    def predict_members(self, obs, act):
        return self.w[:, None] * obs[None, :, 0] + self.b[:, None] * obs[None, :, 1]


class ConstantModel:
    def predict_members(self, obs, act):
        return np.zeros((3, len(obs)))


@pytest.fixture(scope="module")
def ds():
    return mixed_quality_dataset()


@pytest.fixture(scope="module")
def labeled(ds):
    return ScriptedTeacher(segment_length=L).sample(ds, 60, L, seed=0)


def cuda(**kw):
    params = dict(n_pairs=1500, n_candidates=1500, k_max=10, segment_length=L, random_state=0)
    params.update(kw)
    return CUDAAugmenter(**params)


def test_cuda_pairs_follow_algorithm_1(ds, labeled):
    aug = cuda().fit(labeled, NoisyScoreModel())
    lo, hi = aug.pair_index_
    R, u, b = aug.R_, aug.u_, aug.buckets_
    assert 5 <= aug.k_ <= 10 and set(aug.silhouette_) == set(range(5, 11))
    assert aug.k_ == max(aug.silhouette_, key=aug.silhouette_.get)
    # buckets sorted by mean R
    assert np.all(np.diff([R[b == i].mean() for i in range(aug.k_)]) > 0)
    # inter-bucket only, Eq. 8 holds for every pair, the higher bucket is the preferred side
    assert np.all(b[lo] < b[hi])
    assert np.all(R[lo] + aug.z * u[lo] < R[hi] - aug.z * u[hi])
    ep, st = aug.candidates_
    p = aug.pairs_
    second_hi = (p.episode_2 == ep[hi]) & (p.start_2 == st[hi])
    np.testing.assert_array_equal(p.mu, np.where(second_hi, 1.0, 0.0))
    assert 0.3 < second_hi.mean() < 0.7  # side order is randomised
    assert set(p.source) == {"aug:cuda"}
    # no pair twice
    assert len(np.unique(np.stack([lo, hi], 1), axis=0)) == len(lo)
    # allocation (Eqs. 6-7) and shortfall bookkeeping
    sizes = np.bincount(b, minlength=aug.k_)
    np.testing.assert_array_equal(aug.allocation_, allocate(sizes, 1500))
    obtained = aug.allocation_ - aug.shortfall_
    np.testing.assert_array_equal(obtained, np.minimum(aug.allocation_, aug.valid_))
    assert len(p) == obtained.sum() and np.all(aug.shortfall_ >= 0)
    assert abs(aug.allocation_.sum() - 1500) <= aug.k_ * (aug.k_ - 1) / 2
    # refined = labeled + augmented
    assert len(aug.refined_) == len(labeled) + len(p)
    np.testing.assert_array_equal(aug.refined_.mu[: len(labeled)], labeled.mu)


class MembersOnly:
    """A score model with ``predict_members`` only (no ``segment_stats``): member n's per-step reward is
    f0 * w_n + noise_n(row), the noise fixed per row, so members disagree differently at every step."""

    def __init__(self, dataset, n_members=5, seed=0):
        rng = np.random.default_rng(seed)
        self.w = rng.normal(1.0, 0.3, size=n_members)
        self.noise = rng.normal(0.0, 0.5, size=(n_members, len(dataset)))
        self.rows = {obs.tobytes(): i for i, obs in enumerate(dataset.observations)}

    def predict_members(self, obs, act):
        rows = np.array([self.rows[o.tobytes()] for o in obs])
        return self.w[:, None] * obs[None, :, 0] + self.noise[:, rows]


def eq_4_and_5(model, ds, episodes, starts):
    """R (Eq. 4) and u (Eq. 5) of each segment, written out with loops over steps t and members n."""
    R, u = [], []
    for e, s0 in zip(episodes, starts, strict=True):
        a = ds.episode_starts[e] + s0
        r = model.predict_members(ds.observations[a : a + L], ds.actions[a : a + L])  # (N, L)
        n_members = r.shape[0]
        ret, var_sum = 0.0, 0.0
        for t in range(L):
            mean_t = sum(r[n, t] for n in range(n_members)) / n_members
            ret += mean_t
            var_sum += sum((r[n, t] - mean_t) ** 2 for n in range(n_members)) / n_members
        R.append(ret)
        u.append(var_sum**0.5)
    return np.array(R), np.array(u)


def test_u_on_the_predict_members_path_is_eq_5(ds, labeled):
    """Eq. 5: u = (sum_t (1/N) sum_n (r_n(s_t, a_t) - mean_n r_n(s_t, a_t))^2)^(1/2), the per-step population variance
    over members summed over the segment (and Eq. 4's R = sum_t mean_n r_n), for a model that only has
    predict_members: sb3_pref.augment.base.segment_stats and what CUDA stores as R_ / u_."""
    from sb3_pref.augment.base import segment_stats

    model = MembersOnly(ds)
    assert not hasattr(model, "segment_stats")
    ep, st = ds.sample_segments(30, L, "all", np.random.default_rng(1))
    R, u = segment_stats(model, ds, ep, st, L)
    R_naive, u_naive = eq_4_and_5(model, ds, ep, st)
    np.testing.assert_allclose(R, R_naive, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(u, u_naive, rtol=1e-10, atol=1e-10)
    # not the std over members of the segment return (steps' disagreements would cancel or add up)
    idx = ds.segment_indices(ep, st, L)  # (M, L) rows
    u_of_returns = np.array([np.std(model.predict_members(ds.observations[i], ds.actions[i]).sum(1)) for i in idx])
    assert u.min() > 0 and np.abs(u - u_of_returns).max() > 0.1
    # CUDA's candidates go through the same path
    aug = cuda(n_candidates=200, n_pairs=100, k_max=6).fit(labeled, model)
    R_c, u_c = eq_4_and_5(model, ds, *aug.candidates_)
    np.testing.assert_allclose(aug.R_, R_c, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(aug.u_, u_c, rtol=1e-10, atol=1e-10)


def test_allocation_formula():
    alloc = allocate(np.array([1, 2, 3]), 100)
    # |B1||B2| = 2, |B1||B3| = 3, |B2||B3| = 6 out of 11
    np.testing.assert_array_equal(alloc, [[0, 18, 27], [0, 0, 55], [0, 0, 0]])


def test_candidates_exclude_labeled_segments_and_are_distinct(ds, labeled):
    ep, st = sample_candidates(ds, 3000, L, exclude=labeled, rng=0)
    keys = set(zip(ep.tolist(), st.tolist(), strict=False))
    assert len(keys) == len(ep) == 3000
    assert not keys & set(map(tuple, labeled.segment_keys().tolist()))
    assert np.all(ep % 5 < 4)  # training split only
    # the whole pool minus the labeled windows when more are asked than exist
    ep_all, _ = sample_candidates(ds, 10**7, L, exclude=labeled, rng=0)
    n_windows = len(ds.valid_starts(L, "train")[0])
    assert len(ep_all) == n_windows - len(set(map(tuple, labeled.segment_keys().tolist())))


def test_separated_pairs_are_all_valid_pairs_or_a_uniform_sample():
    rng = np.random.default_rng(0)
    upper = rng.normal(size=30)
    lower = upper + rng.normal(1.0, 1.0, size=30)
    buckets = np.repeat([0, 1, 2], 10)
    brute = {(a, b) for a in range(30) for b in range(30) if buckets[a] < buckets[b] and upper[a] < lower[b]}
    big = np.full((3, 3), 10**6)
    a, b, valid = sample_separated_pairs(upper, lower, buckets, np.triu(big, 1), rng)
    assert set(zip(a.tolist(), b.tolist(), strict=False)) == brute and len(a) == len(brute)
    assert valid[0, 1] == sum(1 for x, y in brute if buckets[x] == 0 and buckets[y] == 1)
    # 5 out of the valid (0, 1) pairs, many times: every valid pair equally often, never an invalid one, no repeats
    alloc = np.zeros((3, 3), dtype=int)
    alloc[0, 1] = 5
    valid01 = [p for p in brute if buckets[p[0]] == 0 and buckets[p[1]] == 1]
    counts = dict.fromkeys(valid01, 0)
    for _ in range(2000):
        a, b, _ = sample_separated_pairs(upper, lower, buckets, alloc, rng)
        assert len(set(zip(a.tolist(), b.tolist(), strict=False))) == 5
        for p in zip(a.tolist(), b.tolist(), strict=False):
            counts[p] += 1
    expected = 2000 * 5 / len(valid01)
    freq = np.array(list(counts.values()))
    assert len(counts) == len(valid01)
    chi2 = ((freq - expected) ** 2 / expected).sum()
    assert chi2 < len(valid01) + 5 * np.sqrt(2 * len(valid01))  # far inside a chi-square's range


def test_cuda_is_deterministic_per_seed(ds, labeled):
    a = cuda().fit(labeled, NoisyScoreModel())
    b = cuda().fit(labeled, NoisyScoreModel())
    c = cuda(random_state=1).fit(labeled, NoisyScoreModel())
    pd_a, pd_b = a.pairs_.to_frame(), b.pairs_.to_frame()
    assert pd_a.equals(pd_b)
    assert not pd_a.equals(c.pairs_.to_frame())


def test_cuda_is_more_accurate_than_random_augmentation(ds, labeled):
    model = NoisyScoreModel(spread=1.0)
    acc_cuda = agreement(cuda().fit(labeled, model).pairs_, ds)["agreement"]
    rand = make_augmenter("random", n_pairs=1500, n_candidates=1500, segment_length=L).fit(labeled, model)
    acc_rand = agreement(rand.pairs_, ds)["agreement"]
    assert acc_cuda > acc_rand + 0.05, (acc_cuda, acc_rand)


def test_larger_z_keeps_fewer_and_safer_pairs(ds, labeled):
    model = NoisyScoreModel(spread=1.0)
    loose, strict = cuda(z=0.5).fit(labeled, model), cuda(z=3.0).fit(labeled, model)
    assert len(strict.pairs_) < len(loose.pairs_)
    assert agreement(strict.pairs_, ds)["agreement"] >= agreement(loose.pairs_, ds)["agreement"]


def test_baselines_apply_their_filters(ds, labeled):
    model = NoisyScoreModel()
    kw = dict(n_pairs=800, n_candidates=1500, segment_length=L)
    conf = make_augmenter("confidence", tau=0.99, **kw).fit(labeled, model)
    lo, hi = conf.pair_index_
    assert len(lo) == 800 and np.all(expit(conf.R_[hi] - conf.R_[lo]) > 0.99)
    unc = make_augmenter("uncertainty", z=1.0, **kw).fit(labeled, model)
    lo, hi = unc.pair_index_
    assert np.all(unc.R_[lo] + unc.u_[lo] < unc.R_[hi] - unc.u_[hi])
    rnd = make_augmenter("random", **kw).fit(labeled, model)
    lo, hi = rnd.pair_index_
    assert len(lo) == 800 and np.all(rnd.R_[lo] < rnd.R_[hi]) and rnd.acceptance_rate_ > 0.99
    bc = make_augmenter("bucket_confidence", tau=0.99, k_max=8, **kw).fit(labeled, model)
    lo, hi = bc.pair_index_
    assert np.all(bc.buckets_[lo] < bc.buckets_[hi]) and np.all(expit(bc.R_[hi] - bc.R_[lo]) > 0.99)
    none = make_augmenter("none", segment_length=L).fit(labeled)
    assert len(none.pairs_) == 0 and none.refined_.to_frame().equals(labeled.to_frame())
    assert set(AUGMENTERS) == {"none", "cuda", "random", "confidence", "uncertainty", "bucket_confidence", "lire", "seqrank"}


def test_lire_ranked_list_within_budget(ds):
    teacher = ScriptedTeacher(segment_length=L)
    lire = make_augmenter("lire", n_queries=150, segment_length=L, random_state=0).fit(dataset=ds, teacher=teacher)
    assert lire.n_queries_used_ <= 150 and teacher.n_queries_ == lire.n_queries_used_
    # pairs within each ranked list only (LiRE's learn_reward.py), none across lists
    sizes = [sum(len(g) for g in groups) for groups in lire.ranked_lists_]
    assert len(lire.ranked_lists_) == 2 and sum(sizes) == lire.n_ranked_ and min(sizes) > 20
    assert len(lire.pairs_) == sum(n * (n - 1) // 2 for n in sizes)
    assert set(np.unique(lire.pairs_.mu)) <= {0.0, 0.5, 1.0}
    assert agreement(lire.pairs_, ds)["agreement"] > 0.95
    # ties inside a group are labeled 0.5
    tie_groups = [g for groups in lire.ranked_lists_ for g in groups if len(g) > 1]
    assert (lire.pairs_.mu == 0.5).sum() == sum(len(g) * (len(g) - 1) // 2 for g in tie_groups)


def test_seqrank_chains_follow_the_teacher(ds):
    teacher = ScriptedTeacher(segment_length=L)
    seq = make_augmenter("seqrank", n_queries=100, segment_length=L, random_state=0).fit(dataset=ds, teacher=teacher)
    assert seq.n_queries_used_ == 100
    ep, st = seq.segments_
    ret = ds.segment_returns(ep, st, L)
    for chain in seq.chains_:  # worst to best: consecutive groups rise, each non-tie step is a teacher answer
        firsts = [ret[g[0]] for g in chain]
        assert np.all(np.diff(firsts) > 0) or len(chain) == 1
    assert len(seq.pairs_) > 100  # more pairs than queries
    assert agreement(seq.pairs_, ds)["agreement"] > 0.95


def test_cuda_runs_on_top_of_lire(ds):
    lire = make_augmenter("lire", n_queries=100, segment_length=L).fit(dataset=ds, teacher=ScriptedTeacher(segment_length=L))
    aug = cuda(n_pairs=600).fit(lire.refined_, NoisyScoreModel())
    assert len(aug.refined_) == len(lire.refined_) + len(aug.pairs_)
    cand = set(zip(*(a.tolist() for a in aug.candidates_), strict=False))
    assert not cand & set(map(tuple, lire.refined_.segment_keys().tolist()))


# ---------------------------------------------------------------------------------------------- bad input
def test_labels_outside_the_dataset(ds):
    bad = PreferenceDataset(np.array([0, 9999]), np.array([0, 0]), np.array([1, 2]), np.array([0, 0]), np.array([1.0, 0.0]),
                            length_1=L)
    with pytest.raises(DataError, match=r"field 'episode_1': pair 1: episode 9999 is out of range \[0, 120\)"):
        cuda().fit(bad, NoisyScoreModel(), dataset=ds)


def test_all_tie_labels(ds, labeled):
    ties = labeled.subset(np.arange(20))
    ties.mu[:] = 0.5
    with pytest.raises(DataError, match=r"all 20 labeled pairs are ties \(mu = 0.5\)"):
        cuda().fit(ties, NoisyScoreModel())


def test_constant_predictions_cannot_be_bucketed(labeled):
    msg = r"only 1 distinct predicted returns among 1500 candidates; k-means needs at least k_min=5"
    with pytest.raises(DataError, match=msg):
        cuda().fit(labeled, ConstantModel())


def test_cyclic_preferences_warn_and_still_augment(ds, labeled):
    # A < B, B < C, C < A
    e, s = np.array([0, 1, 2]), np.array([0, 0, 0])
    cyc = PreferenceDataset(e, s, np.roll(e, -1), np.roll(s, -1), np.ones(3), length_1=L, dataset=ds)
    with pytest.warns(UserWarning, match=r"3 labeled segments lie on preference cycles"):
        aug = cuda().fit(labeled.concat(cyc), NoisyScoreModel())
    assert aug.n_cyclic_ == 3 and len(aug.pairs_) > 0


def test_empty_candidate_pool():
    # training episodes (i % 5 < 4) are shorter than a segment; the others are long enough to hold the labels
    rng = np.random.default_rng(0)
    eps = []
    for i in range(10):
        T = 30 if i % 5 == 4 else L - 1
        obs = rng.normal(size=(T, 4)).astype(np.float32)
        eps.append(dict(observations=obs, actions=np.zeros((T, 2)), rewards=obs[:, 0], next_observations=obs,
                        terminals=np.zeros(T), timeouts=np.zeros(T)))
    short = OfflineDataset.from_episodes(eps)
    prefs = PreferenceDataset(np.array([4]), np.array([0]), np.array([9]), np.array([5]), np.array([1.0]), length_1=L,
                              dataset=short)
    with pytest.raises(DataError, match=r"empty candidate pool: the training split \(8 episodes\) has 0 windows of 10 steps"):
        cuda().fit(prefs, NoisyScoreModel())
    with pytest.raises(DataError, match=r"empty candidate pool: candidates= holds no segments"):
        cuda().fit(prefs, NoisyScoreModel(), candidates=(np.array([], int), np.array([], int)))


def test_unknown_method_and_missing_teacher(ds):
    with pytest.raises(KeyError, match=r"unknown augmenter 'cuda2' \(did you mean 'cuda'\?\); choose one of none, cuda, "):
        make_augmenter("cuda2")
    with pytest.raises(DataError, match=r"LiREAugmenter needs teacher="):
        make_augmenter("lire").fit(dataset=ds)


# ---------------------------------------------------------------------------------------------- CLI
def test_cli_augment_writes_outputs_and_refuses_to_overwrite(tmp_path, capsys, monkeypatch):
    from sb3_pref.commands.main import main

    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))  # a fresh stage cache: the first run computes
    path = mixed_quality_dataset(n_episodes=60, T=50).save(tmp_path / "ds.npz")
    out = tmp_path / "aug"
    argv = ["augment", "--env", "synthetic", "--method", "cuda", "--dataset", str(path), "--out", str(out),
            "--n-feedback", "60", "--n-pairs", "400", "--n-candidates", "500", "--segment-length", str(L),
            "--n-members", "3", "--epochs", "3", "--k-max", "6"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "augmented pairs" in printed and "agreement" in printed
    stats = json.loads((out / "diagnostics.json").read_text())
    for key in ("n_pairs", "agreement", "kl", "k", "seconds"):
        assert key in stats
    pairs = PreferenceDataset.load(out / "pairs.csv")
    assert len(pairs) == stats["n_pairs"] > 0
    # The k of the silhouette search, recomputed independently: the same 500 candidates (the augmenter's draw with
    # random_state = --seed 0), R-hat from the saved score ensemble, scikit-learn's KMeans + silhouette_score for
    # every k in [K/2, K] = [3, 6].
    from sklearn.cluster import KMeans
    from sklearn.metrics import silhouette_score

    from sb3_pref.reward.ensemble import RewardEnsemble

    ds = OfflineDataset.load(path)
    labeled = PreferenceDataset.load(out / "labeled.csv", ds)
    ep, st = sample_candidates(ds, 500, L, exclude=labeled, rng=np.random.default_rng(0))
    candidates = set(zip(ep.tolist(), st.tolist(), strict=True))
    pair_segments = set(zip(pairs.episode_1.tolist(), pairs.start_1.tolist(), strict=True))
    pair_segments |= set(zip(pairs.episode_2.tolist(), pairs.start_2.tolist(), strict=True))
    assert pair_segments <= candidates  # the same candidate pool
    R, _ = RewardEnsemble.load(out / "score_model.pt").segment_stats(ds, ep, st, L)
    sk_scores = {}
    for k in range(3, 7):
        labels = KMeans(n_clusters=k, init="k-means++", n_init=1, random_state=0).fit(R[:, None]).labels_
        sk_scores[k] = silhouette_score(R[:, None], labels)
    best = max(sk_scores, key=sk_scores.get)
    assert stats["k"] == best, (stats["k"], sk_scores)
    assert set(stats["silhouette"]) == {"3", "4", "5", "6"}
    for k, score in sk_scores.items():
        assert stats["silhouette"][str(k)] == pytest.approx(score, abs=2e-6), (k, stats["silhouette"], sk_scores)
    assert (out / "heatmap.png").read_bytes()[:4] == b"\x89PNG"
    before = (out / "pairs.csv").read_bytes()
    assert main(argv) == 2
    assert "already holds" in capsys.readouterr().err and (out / "pairs.csv").read_bytes() == before
    assert main([*argv, "--force"]) == 0
    assert (out / "pairs.csv").read_bytes() == before  # same seed, same pairs


def test_save_bucket_accuracy_draws_both_matrices(tmp_path):
    """The inter-bucket accuracy PNG (Fig. 7a), alone and beside the augmented pairs' agreement per bucket pair."""
    import matplotlib.image

    from sb3_pref.augment.diagnostics import inter_bucket_accuracy, save_bucket_accuracy

    rng = np.random.default_rng(0)
    buckets = np.repeat(np.arange(6), 20)
    gt = buckets + rng.normal(0.0, 0.8, len(buckets))
    acc = inter_bucket_accuracy(gt, buckets)
    pair_acc, counts = np.where(np.triu(np.ones((6, 6)), 1) > 0, 0.9, np.nan), np.triu(np.full((6, 6), 7), 1)
    one = save_bucket_accuracy(acc, tmp_path / "one.png", title="six buckets")
    two = save_bucket_accuracy(acc, tmp_path / "two.png", pair_acc=pair_acc, pair_counts=counts)
    h1, w1 = matplotlib.image.imread(one).shape[:2]
    h2, w2 = matplotlib.image.imread(two).shape[:2]
    assert h1 == h2 == 420 and w2 > 1.5 * w1  # 100 dpi, a second panel
    assert two.stat().st_size < 200_000 and not list(tmp_path.glob(".*"))  # written atomically, nothing left over
    with pytest.raises(FileExistsError):
        save_bucket_accuracy(acc, one, force=False)
    with pytest.raises(ValueError, match="K >= 2"):
        save_bucket_accuracy(acc, tmp_path / "bad.png", pair_acc=pair_acc[:3, :3])


# ---------------------------------------------------------------------------------------------- LiRE as the reference
class RecordingTeacher(ScriptedTeacher):
    """A ScriptedTeacher that records every comparison it is asked for, as (window a, window b)."""

    def compare(self, dataset, ep_a, st_a, ep_b, st_b, segment_length=None):
        self.asked_ = [*getattr(self, "asked_", []), (int(ep_a), int(st_a), int(ep_b), int(st_b))]
        return super().compare(dataset, ep_a, st_a, ep_b, st_b, segment_length=segment_length)


def test_lire_lists_are_sorted_by_a_noiseless_teacher(ds):
    """tie_ratio=0: no ties, so binary insertion sorts each list, and every derived pair agrees with the GT returns."""
    teacher = ScriptedTeacher(segment_length=L, tie_ratio=0.0)
    lire = make_augmenter("lire", n_queries=120, q_budget=40, segment_length=L, random_state=1)
    lire.fit(dataset=ds, teacher=teacher)
    ep, st = lire.segments_
    ret = ds.segment_returns(ep, st, L)
    for groups in lire.ranked_lists_:  # worst to best, strictly
        assert np.all(np.diff([ret[g].max() for g in groups]) > 0) and np.all(np.diff([ret[g].min() for g in groups]) > 0)
    p = lire.pairs_
    r1, r2 = ds.segment_returns(p.episode_1, p.start_1, L), ds.segment_returns(p.episode_2, p.start_2, L)
    hard = p.mu != 0.5
    assert hard.all() or np.all(r1[~hard] == r2[~hard])  # a tie only for a window drawn twice
    assert np.all(np.where(p.mu[hard] == 1.0, r2[hard] > r1[hard], r1[hard] > r2[hard]))
    assert agreement(p, ds)["agreement"] == 1.0


@pytest.mark.parametrize(("n_queries", "q_budget"), [(500, 100), (120, 40), (150, 50), (37, 10), (30, 1)])
def test_lire_starts_a_list_every_q_budget_queries(ds, n_queries, q_budget):
    teacher = ScriptedTeacher(segment_length=L)
    lire = make_augmenter("lire", n_queries=n_queries, q_budget=q_budget, segment_length=L).fit(dataset=ds, teacher=teacher)
    # the budget is spent exactly and never exceeded; every list but the last closed once it had used q_budget
    assert lire.n_queries_used_ == teacher.n_queries_ == n_queries == lire.list_queries_.sum()
    assert len(lire.ranked_lists_) == len(lire.list_queries_) == -(-n_queries // q_budget)
    assert np.all(lire.list_queries_[:-1] >= q_budget) and lire.list_queries_[-1] >= 1
    # a list overruns q_budget only to finish its last insertion: at most one binary search, log2(groups) + 1 queries
    for groups, used in zip(lire.ranked_lists_[:-1], lire.list_queries_[:-1], strict=True):
        assert used < q_budget + np.log2(len(groups)) + 1
    if q_budget == 1:  # independent pairwise feedback: each list is one labeled pair
        assert len(lire.pairs_) == n_queries and all(sum(len(g) for g in groups) == 2 for groups in lire.ranked_lists_)
    # q_budget=None: one list for the whole budget
    one = make_augmenter("lire", n_queries=n_queries, q_budget=None, segment_length=L).fit(dataset=ds, teacher=teacher.reset())
    assert len(one.ranked_lists_) == 1 and one.n_queries_used_ == n_queries


def test_lire_compares_with_a_random_member_deterministically(ds):
    """The middle group's member is drawn with the augmenter's generator: the same seed asks the same questions."""
    cand = ds.sample_segments(200, L, "train", np.random.default_rng(7))

    def run(seed):
        teacher = RecordingTeacher(segment_length=L)
        aug = make_augmenter("lire", n_queries=150, segment_length=L, random_state=seed)
        aug.fit(dataset=ds, teacher=teacher, candidates=cand)
        return aug, teacher.asked_

    a, asked_a = run(0)
    b, asked_b = run(0)
    _, asked_c = run(1)
    assert asked_a == asked_b and a.pairs_.to_frame().equals(b.pairs_.to_frame())
    assert asked_a != asked_c  # same segments, another seed: other members of the tie groups are asked
    assert len(asked_a) == len(asked_c) == 150
    # members other than a group's first one are asked (the old rule compared with the first member only)
    ep, st = a.segments_
    window = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(ep, st, strict=True))}
    first = {int(g[0]) for groups in a.ranked_lists_ for g in groups}
    assert any(window[(e, s)] not in first for e, s, _, _ in asked_a)
