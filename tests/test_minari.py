"""OfflineDataset.to_minari / from_minari: real Minari datasets in a temporary MINARI_DATASETS_PATH, round trips
(same arrays, episode boundaries, successes, metadata), lookup by id, and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.utils import DataError

minari = pytest.importorskip("minari")

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes", "episode_starts")


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="module")
def point() -> OfflineDataset:
    ds = make_point_dataset(24, seed=0)
    # Both kinds of episode end and a mix of successes: the round trip has something to keep.
    ends = ds.episode_starts[1:] - 1
    assert ds.terminals[ends].any() and ds.timeouts[ends].any() and 0 < ds.episode_successes.mean() < 1
    return ds


def assert_same_arrays(a: OfflineDataset, b: OfflineDataset) -> None:
    for key in FIELDS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        np.testing.assert_array_equal(x, y, err_msg=key)


def test_round_trip_by_id(point, minari_root):
    folder = point.to_minari("point/mixed-v0")
    assert folder == minari_root / "point" / "mixed-v0" and (folder / "data" / "main_data.hdf5").exists()
    back = OfflineDataset.from_minari("point/mixed-v0")
    assert_same_arrays(point, back)
    np.testing.assert_array_equal(back.episode_successes, point.episode_successes)
    # Our metadata comes back, with where it was read from.
    for key in ("name", "env", "seed", "noise"):
        assert back.metadata[key] == point.metadata[key], key
    assert back.metadata["source"] == "minari" and back.metadata["dataset_id"] == "point/mixed-v0"
    assert back.metadata["source_path"] == str(folder) and back.metadata["env_name"] == "sb3_pref/point-reach-v0"
    # The same dataset by path, with the minari: prefix, and without the version (the highest local one).
    for source in (folder, str(folder / "data"), folder / "data" / "main_data.hdf5", "minari:point/mixed-v0", "point/mixed"):
        assert_same_arrays(point, OfflineDataset.from_minari(source))
    assert OfflineDataset.from_minari("point/mixed").metadata["dataset_id"] == "point/mixed-v0"


def test_minari_reads_what_we_write(point):
    point.to_minari("point/mixed-v0", author="sb3-pref tests", description="PointReach, mixed quality")
    mds = minari.load_dataset("point/mixed-v0")
    assert mds.total_episodes == point.n_episodes and mds.total_steps == len(point)
    assert mds.spec.env_spec.id == "sb3_pref/point-reach-v0"
    meta = mds.storage.metadata
    assert meta["author"] == {"sb3-pref tests"} and meta["description"] == "PointReach, mixed quality"
    assert meta["algorithm_name"] == point.metadata["source"]
    ep = next(iter(mds.iterate_episodes([3])))
    e = point.episode(3)
    t = len(e["actions"])
    assert ep.observations.shape == (t + 1, 4)
    np.testing.assert_array_equal(ep.observations[:-1], e["observations"])
    np.testing.assert_array_equal(ep.observations[-1], e["next_observations"][-1])
    np.testing.assert_array_equal(ep.terminations, e["terminals"])
    np.testing.assert_array_equal(ep.truncations, e["timeouts"])
    np.testing.assert_array_equal(ep.infos["success"], np.concatenate([[False], e["successes"]]))
    env = mds.recover_environment()
    assert env.observation_space.shape == (4,) and env.action_space.shape == (2,)
    assert json.loads(json.loads((mds.storage.data_path / "metadata.json").read_text())["sb3_pref_metadata"])["seed"] == 0


def _same_env(env, ref) -> None:
    """Same spec (id, kwargs, max_episode_steps) and the same observations for the same seed and actions."""
    for key in ("id", "kwargs", "max_episode_steps"):
        assert getattr(env.spec, key) == getattr(ref.spec, key), key
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(env.reset(seed=5)[0], ref.reset(seed=5)[0])
    for _ in range(60):
        a = rng.uniform(-1, 1, 2).astype(np.float32)
        got, want = env.step(a), ref.step(a)
        np.testing.assert_array_equal(got[0], want[0])
        assert got[2:4] == want[2:4]
        if any(want[2:4]):
            break


@pytest.mark.parametrize("env_kwargs", [{"terminate_on_success": False}, {"goal": None, "max_episode_steps": 20}, {}])
def test_recover_environment_is_the_env_the_dataset_came_from(env_kwargs):
    import sb3_pref

    ds = make_point_dataset(6, seed=0, **env_kwargs)
    ds.to_minari("point/kwargs-v0")
    mds = minari.load_dataset("point/kwargs-v0")
    assert mds.spec.env_spec.id == "sb3_pref/point-reach-v0"
    ref = sb3_pref.make_env("point-reach", **env_kwargs)
    env = mds.recover_environment()
    _same_env(env, ref)
    if env_kwargs.get("terminate_on_success") is False:
        assert env.spec.kwargs["terminate_on_success"] is False
    assert env.spec.max_episode_steps == env_kwargs.get("max_episode_steps", 50)


def test_recover_environment_of_a_collected_dataset(tmp_path):
    import sb3_pref

    ds = sb3_pref.collect_dataset(
        "point-reach", source="policy", policy="random", n_episodes=3, seed=2, verbose=False, progress=False,
        env_kwargs={"terminate_on_success": False}, out=tmp_path / "d.npz",
    )  # fmt: skip
    ds.to_minari("point/collected-v0")
    env = minari.load_dataset("point/collected-v0").recover_environment()
    _same_env(env, sb3_pref.make_env("point-reach", seed=2, terminate_on_success=False))
    assert env.spec.kwargs["seed"] == 2 and env.spec.kwargs["terminate_on_success"] is False


def test_env_by_make_env_name_records_our_spec(point):
    point.to_minari("point/named-v1", env="point-reach")
    mds = minari.load_dataset("point/named-v1")
    assert mds.spec.env_spec.id == "sb3_pref/point-reach-v0"
    assert mds.spec.env_spec.kwargs["task"] == "point-reach"
    env = mds.recover_environment()  # gym.make of the recorded spec: make_env("point-reach")
    assert env.spec.id == "sb3_pref/point-reach-v0" and env.reset(seed=0)[0].shape == (4,)
    assert mds.action_space == env.action_space


def test_dataset_without_env_and_foreign_next_observations():
    rng = np.random.default_rng(0)
    episodes = []
    for n in (5, 3, 7):
        obs = rng.normal(size=(n + 1, 3)).astype(np.float32)
        episodes.append(
            {
                "observations": obs[:-1], "next_observations": obs[1:], "actions": rng.uniform(-1, 1, (n, 2)),
                "rewards": rng.normal(size=n), "terminals": np.arange(n) == n - 1 if n == 3 else np.zeros(n, bool),
                "timeouts": np.arange(n) == n - 1 if n != 3 else np.zeros(n, bool), "successes": rng.random(n) < 0.5,
            }
        )  # fmt: skip
    ds = OfflineDataset.from_episodes(episodes, metadata={"name": "random"})
    ds.to_minari("random-v0")
    mds = minari.load_dataset("random-v0")
    assert mds.spec.env_spec is None and mds.observation_space.shape == (3,) and mds.action_space.shape == (2,)
    back = OfflineDataset.from_minari("random-v0")
    assert_same_arrays(ds, back)
    np.testing.assert_array_equal(back.episode_lengths, [5, 3, 7])
    # Minari keeps one observation sequence per episode: a next observation that does not follow cannot be stored.
    bad = OfflineDataset.from_episodes(episodes)
    bad.next_observations[1] += 1.0
    with pytest.raises(DataError, match=r"field 'next_observations': row 1: next_observations differ"):
        bad.to_minari("bad-v0")


def test_errors(point, minari_root):
    point.to_minari("point/mixed-v0")
    with pytest.raises(DataError, match=r"'dataset_id': a Minari dataset 'point/mixed-v0' already exists"):
        point.to_minari("point/mixed-v0")
    with pytest.raises(DataError, match=r"'dataset_id': Malformed dataset ID"):
        point.to_minari("no version")
    with pytest.raises(DataError, match=r"'env': the env's observation space .* does not fit the data's width 4"):
        point.to_minari("point/wrong-v0", env="Pendulum-v1")
    assert not (minari_root / "point" / "wrong-v0").exists()
    with pytest.raises(DataError, match=r"no Minari dataset with id 'point/mixd-v0' .*closest local ids: point/mixed-v0"):
        OfflineDataset.from_minari("point/mixd-v0")
    with pytest.raises(DataError, match=r"gone\.hdf5: file not found"):
        OfflineDataset.from_minari("gone.hdf5")
    with pytest.raises(DataError, match=r"gone: file not found"):
        OfflineDataset.from_minari(minari_root / "gone")


def test_the_data_layer_knows_point_reach_episode_length():
    from sb3_pref.data.dataset_readers import minari
    from sb3_pref.envs import point

    assert minari._POINT_EPISODE_STEPS == point.MAX_EPISODE_STEPS
    assert minari.MAKE_ENV is not None  # set by import sb3_pref (sb3_pref.envs)
