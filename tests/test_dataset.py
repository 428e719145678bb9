"""The shared core types: OfflineDataset and PreferenceDataset (construction, checks, splits, segments, files)."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_pref.data import OfflineDataset, PreferenceDataset
from sb3_pref.utils import DataError

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes", "episode_starts")


def make_dataset(lengths=(30, 40, 30, 50, 30, 30, 40, 30, 30, 35), obs_dim=3, act_dim=2, seed=0, **meta) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    eps = []
    for i, n in enumerate(lengths):
        eps.append(
            {
                "observations": rng.normal(size=(n, obs_dim)),
                "actions": rng.uniform(-1, 1, size=(n, act_dim)),
                "rewards": rng.uniform(0, 1, size=n),
                "next_observations": rng.normal(size=(n, obs_dim)),
                "timeouts": np.r_[np.zeros(n - 1), 1.0],
                "successes": (np.arange(n) > n - 3) & (i % 2 == 0),
            }
        )
    return OfflineDataset.from_episodes(eps, metadata=meta or {"name": "toy"})


def assert_same(a: OfflineDataset, b: OfflineDataset) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype, f
        np.testing.assert_array_equal(x, y, err_msg=f)


def test_from_episodes_offsets_returns_and_successes():
    ds = make_dataset()
    assert ds.n_episodes == 10 and len(ds) == 345
    np.testing.assert_array_equal(ds.episode_lengths, [30, 40, 30, 50, 30, 30, 40, 30, 30, 35])
    manual = [
        ds.rewards[a:b].astype(np.float64).sum() for a, b in zip(ds.episode_starts[:-1], ds.episode_starts[1:], strict=True)
    ]
    np.testing.assert_allclose(ds.episode_returns, manual)
    np.testing.assert_array_equal(ds.episode_successes, np.arange(10) % 2 == 0)
    assert ds.observations.dtype == np.float32 and ds.terminals.dtype == bool
    assert ds.summary()["episodes"] == 10


def _episodes_with(returns, successes, n=10):
    """Episodes of ``n`` steps whose GT returns and any-step successes are the given ones."""
    eps = []
    for ret, ok in zip(returns, successes, strict=True):
        eps.append({"observations": np.zeros((n, 2)), "actions": np.zeros((n, 1)), "rewards": np.full(n, ret / n),
                    "next_observations": np.zeros((n, 2)), "timeouts": np.r_[np.zeros(n - 1), 1.0],
                    "successes": np.r_[np.zeros(n - 1), float(ok)]})  # fmt: skip
    return OfflineDataset.from_episodes(eps, metadata={"name": "toy"})


def test_return_success_figures_say_whether_the_return_ranks_successes_first():
    # 20 episodes: the 2 best returns fail and successes sit in the middle (a shaped reward that pays for hovering)
    returns = np.arange(20.0)
    successes = np.isin(np.arange(20), [8, 9, 10, 11])
    fig = _episodes_with(returns, successes).return_success_figures(top=0.1)
    assert fig["success_among_top_returns"] == 0.0  # episodes 18 and 19
    expected = np.corrcoef(returns, successes)[0, 1]
    assert fig["return_success_correlation"] == pytest.approx(expected, abs=1e-6) and abs(expected) < 0.05
    # successes are the best returns: all of the top share succeeds and the correlation is high
    ranked = _episodes_with(returns, np.arange(20) >= 16)
    card = ranked.summary()
    assert card["success_among_top_returns"] == 1.0
    assert card["return_success_correlation"] == pytest.approx(np.corrcoef(returns, np.arange(20) >= 16)[0, 1], abs=1e-6)
    assert card["return_success_correlation"] > 0.6
    assert ranked.return_success_figures(top=0.5)["success_among_top_returns"] == 0.4  # 4 of the top 10
    # no success (or all): no correlation to give
    assert _episodes_with(returns, np.zeros(20, bool)).summary()["return_success_correlation"] is None
    # another per-step reward (a learned one) ranks the episodes instead of the GT return
    ds = _episodes_with(returns, successes)
    learned = np.repeat(np.where(successes, 100.0, returns), 10) / 10  # pays the successes most
    assert ds.return_success_figures(rewards=learned)["success_among_top_returns"] == 1.0
    with pytest.raises(DataError, match=r"rewards: expected shape \(200,\), got \(199,\)"):
        ds.return_success_figures(rewards=learned[:-1])


def test_splits_follow_the_paper():
    ds = make_dataset(lengths=[30] * 20)
    np.testing.assert_array_equal(ds.split_episodes("train"), [0, 1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 15, 16, 17, 18])
    np.testing.assert_array_equal(ds.split_episodes("val"), [4, 14])
    np.testing.assert_array_equal(ds.split_episodes("test"), [9, 19])
    with pytest.raises(DataError, match="unknown split 'dev'"):
        ds.split_episodes("dev")


def test_segments_locate_and_returns_round_trip():
    ds = make_dataset()
    ep = np.array([0, 3, 9])
    st = np.array([0, 25, 10])
    rows = ds.segment_indices(ep, st, 25)
    assert rows.shape == (3, 25)
    np.testing.assert_array_equal(rows[:, 0], ds.episode_starts[ep] + st)
    back_ep, back_st = ds.locate(rows[:, 0])
    np.testing.assert_array_equal(back_ep, ep)
    np.testing.assert_array_equal(back_st, st)
    np.testing.assert_allclose(ds.segment_returns(ep, st, 25), ds.rewards[rows].sum(axis=1))
    with pytest.raises(DataError, match=r"segment \(episode 0, start 10, length 25\) does not fit in an episode of 30 steps"):
        ds.segment_indices([0], [10], 25)
    with pytest.raises(DataError, match=r"row index 345 is out of range \[0, 345\)"):
        ds.locate([345])


def test_valid_starts_and_sample_segments_stay_in_split():
    ds = make_dataset()
    ep, st = ds.valid_starts(25, "train")
    train = ds.split_episodes("train")
    assert len(ep) == int((ds.episode_lengths[train] - 24).sum())
    assert np.all(st + 25 <= ds.episode_lengths[ep])
    a = ds.sample_segments(200, 25, "val", rng=3)
    b = ds.sample_segments(200, 25, "val", rng=3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert set(a[0].tolist()) <= set(ds.split_episodes("val").tolist())
    assert np.all(a[1] + 25 <= ds.episode_lengths[a[0]])
    with pytest.raises(DataError, match="no episode in split 'train' is at least 60 steps long"):
        ds.sample_segments(5, 60)


def test_validate_names_the_field():
    ds = make_dataset()
    bad = ds.rewards.copy()
    bad[7] = np.nan
    with pytest.raises(DataError, match=r"field 'rewards': contains NaN or inf \(first at index \(7,\)\)"):
        OfflineDataset(**{f: getattr(ds, f) for f in FIELDS if f != "rewards"}, rewards=bad)
    with pytest.raises(DataError, match="field 'episode_starts': must rise strictly"):
        OfflineDataset(**{f: getattr(ds, f) for f in FIELDS if f != "episode_starts"}, episode_starts=np.array([0, 5, 5, 345]))
    with pytest.raises(DataError, match="field 'terminals': must hold only 0/1"):
        OfflineDataset(**{f: getattr(ds, f) for f in FIELDS if f != "terminals"}, terminals=np.full(345, 2))


def test_npz_round_trip_and_errors(tmp_path):
    ds = make_dataset(env_name="box-close", suite="metaworld")
    path = ds.save(tmp_path / "toy")
    assert path.name == "toy.npz"
    back = OfflineDataset.load(path)
    assert_same(ds, back)
    assert back.metadata == {"env_name": "box-close", "suite": "metaworld"}
    with pytest.raises(FileExistsError, match="already exists"):
        ds.save(path, force=False)
    with pytest.raises(DataError, match=r"missing\.npz: file not found"):
        OfflineDataset.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "partial.npz", observations=ds.observations)
    with pytest.raises(DataError, match="field 'actions': missing keys"):
        OfflineDataset.load(tmp_path / "partial.npz")


def test_subset_and_transitions():
    ds = make_dataset()
    sub = ds.subset(np.array([3, 1]))
    np.testing.assert_array_equal(sub.episode_lengths, [50, 40])
    np.testing.assert_array_equal(sub.rewards[:50], ds.rewards[ds.episode_starts[3] : ds.episode_starts[4]])
    new_r = np.arange(len(ds), dtype=np.float32)
    tr = ds.transitions(new_r)
    np.testing.assert_array_equal(tr["rewards"], new_r)
    assert tr["terminals"].dtype == np.float32
    d = ds.get_dataset()
    np.testing.assert_array_equal(d["successes"], ds.successes.astype(np.float32))


# ---------------------------------------------------------------------- PreferenceDataset
def make_prefs(ds: OfflineDataset, n: int = 12, seed: int = 0) -> PreferenceDataset:
    ep, st = ds.sample_segments(2 * n, 25, rng=seed)
    mu = np.random.default_rng(seed).choice([0.0, 0.5, 1.0, 0.25], size=n)
    return PreferenceDataset(ep[:n], st[:n], ep[n:], st[n:], mu, source="teacher", dataset=ds)


def test_preferences_indices_concat_subset():
    ds = make_dataset()
    p = make_prefs(ds)
    i1, _ = p.indices()
    assert i1.shape == (12, 25)
    np.testing.assert_array_equal(i1[:, 0], ds.episode_starts[p.episode_1] + p.start_1)
    both = p.concat(p.subset(np.arange(3)))
    assert len(both) == 15 and both.dataset is ds
    np.testing.assert_array_equal(both.mu[12:], p.mu[:3])
    with pytest.raises(DataError, match=r"label 1\.5 is outside"):
        PreferenceDataset([0], [0], [1], [0], [1.5])
    mixed = PreferenceDataset([0, 1], [0, 0], [1, 2], [0, 0], [0.0, 1.0], length_1=np.array([25, 20]))
    with pytest.raises(DataError, match=r"pairs mix segment lengths \[20, 25\]"):
        _ = mixed.segment_length
    with pytest.raises(DataError, match="episode 10 is out of range"):
        PreferenceDataset([10], [0], [1], [0], [0.0]).bind(ds)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_preferences_file_round_trip(tmp_path, suffix):
    ds = make_dataset()
    p = make_prefs(ds)
    path = p.save(tmp_path / f"prefs{suffix}")
    back = PreferenceDataset.load(path, dataset=ds)
    for c in ("episode_1", "start_1", "length_1", "episode_2", "start_2", "length_2", "mu"):
        np.testing.assert_array_equal(getattr(back, c), getattr(p, c), err_msg=c)
        assert getattr(back, c).dtype == getattr(p, c).dtype
    assert back.source.tolist() == p.source.tolist()
    assert back.dataset is ds


def test_preferences_load_errors(tmp_path):
    ds = make_dataset()
    with pytest.raises(DataError, match=r"nope\.csv: file not found"):
        PreferenceDataset.load(tmp_path / "nope.csv")
    frame = make_prefs(ds).to_frame()
    frame["mu"] = frame["mu"].astype(object)
    frame.loc[4, "mu"] = "x"
    frame.to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(DataError, match=r"bad\.csv: field 'mu': row 4: 'x' is not a finite number"):
        PreferenceDataset.load(tmp_path / "bad.csv")
    frame = make_prefs(ds).to_frame().drop(columns=["start_2"])
    frame.to_csv(tmp_path / "short.csv", index=False)
    with pytest.raises(DataError, match="field 'start_2': missing columns"):
        PreferenceDataset.load(tmp_path / "short.csv")
    frame = make_prefs(ds).to_frame()
    frame.loc[2, "start_1"] = 1000
    frame.to_csv(tmp_path / "far.csv", index=False)
    with pytest.raises(DataError, match=r"far\.csv: field 'start_1': pair 2: segment \(start 1000"):
        PreferenceDataset.load(tmp_path / "far.csv", dataset=ds)
