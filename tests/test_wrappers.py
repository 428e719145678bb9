"""LearnedRewardWrapper, VecLearnedRewardWrapper and the PointReach env / dataset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import SAC
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_pref import LearnedRewardWrapper, VecLearnedRewardWrapper, evaluate
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.point import ENV_ID, PointReach, make_point_dataset, make_point_env
from sb3_pref.utils import DataError


class LinearReward:
    """A user-side reward model: r(s, a) = s . w + a . u."""

    def __init__(self, obs_dim: int = 4, act_dim: int = 2, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.w, self.u = rng.standard_normal(obs_dim), rng.standard_normal(act_dim)
        self.calls = 0

    def predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        self.calls += 1
        return (obs @ self.w + actions @ self.u).astype(np.float32)


class ColumnReward(LinearReward):
    def predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return super().predict(obs, actions)[:, None]  # (N, 1): a common mistake


@pytest.fixture(scope="module")
def point_data() -> OfflineDataset:
    return make_point_dataset(60, seed=0)


# ---------------------------------------------------------------------- the point env and its dataset
def test_point_env_passes_checkers_and_is_registered():
    gym_check_env(PointReach(goal=None))
    sb3_check_env(PointReach())
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 50
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,)


def test_point_dataset_is_mixed_quality_and_seeded(point_data):
    summary = point_data.summary()
    assert summary["obs_dim"] == 4 and summary["act_dim"] == 2 and summary["episodes"] == 60
    assert 0.3 < summary["success_fraction"] < 0.95  # some episodes fail: not all expert
    assert point_data.episode_returns.std() > 5.0
    again = make_point_dataset(60, seed=0)
    np.testing.assert_array_equal(again.observations, point_data.observations)
    other = make_point_dataset(60, seed=1)
    assert not np.array_equal(other.actions[:50], point_data.actions[:50])
    # every episode ends by success (terminal) or by the time limit; never both
    ends = point_data.episode_starts[1:] - 1
    assert np.all(point_data.terminals[ends] ^ point_data.timeouts[ends])
    assert point_data.terminals.sum() + point_data.timeouts.sum() == point_data.n_episodes


def test_point_dataset_matches_env_dynamics(point_data):
    """Replaying an episode's actions in the env from its first state reproduces obs, rewards and ends."""
    env = PointReach()
    for i in (0, 7, 33):
        ep = point_data.episode(i)
        env.reset(seed=0)
        env._pos = ep["observations"][0, :2].astype(np.float64)  # put the point where the episode starts
        for t, a in enumerate(ep["actions"]):
            obs, r, term, _, info = env.step(a)
            np.testing.assert_array_equal(obs, ep["next_observations"][t])
            assert r == pytest.approx(ep["rewards"][t], abs=1e-6)
            assert term == ep["terminals"][t] and info["is_success"] == ep["successes"][t]


# ---------------------------------------------------------------------- LearnedRewardWrapper
def test_wrapper_passes_gymnasium_and_sb3_checkers(point_data):
    gym_check_env(LearnedRewardWrapper(PointReach(), LinearReward(), dataset=point_data))
    sb3_check_env(LearnedRewardWrapper(PointReach(), LinearReward()))


def test_step_reward_is_rhat_of_obs_before_step(point_data):
    model = LinearReward()
    env = LearnedRewardWrapper(make_point_env(), model, dataset=point_data)
    gt = make_point_env()
    obs, _ = env.reset(seed=5)
    gt.reset(seed=5)
    for _ in range(20):
        action = env.action_space.sample()
        expected = model.predict(obs[None], action[None].astype(np.float32))[0]
        new_obs, reward, term, trunc, info = env.step(action)
        _, gt_reward, *_ = gt.step(action)
        assert reward == pytest.approx(float(expected), rel=1e-6)
        assert info["gt_reward"] == pytest.approx(gt_reward)
        obs = new_obs
        if term or trunc:
            obs, _ = env.reset()
            gt.reset()


def test_get_dataset_is_relabeled_cached_and_reachable_through_wrappers(point_data):
    model = LinearReward()
    env = Monitor(LearnedRewardWrapper(make_point_env(), model, dataset=point_data))
    data = env.get_wrapper_attr("get_dataset")()
    np.testing.assert_allclose(data["rewards"], model.predict(point_data.observations, point_data.actions), rtol=1e-6)
    np.testing.assert_array_equal(data["observations"], point_data.observations)
    np.testing.assert_array_equal(data["terminals"], point_data.terminals)
    calls = model.calls
    assert env.get_wrapper_attr("get_dataset")() is data and model.calls == calls


def test_ground_truth_mode(point_data):
    env = LearnedRewardWrapper(make_point_env(), None, dataset=point_data)
    np.testing.assert_array_equal(env.get_dataset()["rewards"], point_data.rewards)
    gt = make_point_env()
    env.reset(seed=2)
    gt.reset(seed=2)
    a = np.array([0.3, -0.2], dtype=np.float32)
    _, r, *_, info = env.step(a)
    assert r == gt.step(a)[1] == info["gt_reward"]


def test_minmax_normalisation_applies_one_map_to_dataset_and_steps(point_data):
    model = LinearReward()
    env = LearnedRewardWrapper(make_point_env(), model, dataset=point_data, normalize="minmax")
    r = env.get_dataset()["rewards"]
    assert r.min() == pytest.approx(0.0, abs=1e-6) and r.max() == pytest.approx(1.0, abs=1e-6)
    raw = model.predict(point_data.observations, point_data.actions)
    obs, _ = env.reset(seed=0)
    a = np.array([0.5, 0.5], dtype=np.float32)
    _, reward, *_ = env.step(a)
    expected = (model.predict(obs[None], a[None])[0] - raw.min()) / (raw.max() - raw.min())
    assert reward == pytest.approx(float(expected), rel=1e-5)


def test_wrapper_errors_are_clear(point_data):
    def zeros(obs_dim: int, act_dim: int) -> OfflineDataset:
        obs = np.zeros((3, obs_dim))
        return OfflineDataset.from_episodes(
            [{"observations": obs, "next_observations": obs, "actions": np.zeros((3, act_dim)), "rewards": np.zeros(3)}]
        )

    with pytest.raises(DataError, match=r"dataset obs_dim 5 does not match the env's observation space shape \(4,\)"):
        LearnedRewardWrapper(make_point_env(), LinearReward(), dataset=zeros(5, 2))
    narrow = zeros(4, 3)
    with pytest.raises(DataError, match=r"dataset act_dim 3 does not match the env's action space shape \(2,\)"):
        LearnedRewardWrapper(make_point_env(), LinearReward(), dataset=narrow)
    env = LearnedRewardWrapper(make_point_env(), ColumnReward(), dataset=point_data)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"reward_model.predict returned shape \(1, 1\) for 1 rows; expected \(1,\)"):
        env.step(env.action_space.sample())
    with pytest.raises(TypeError, match="needs a flat Box action space"):
        LearnedRewardWrapper(gym.make("CartPole-v1"), LinearReward())
    with pytest.raises(TypeError, match="reward_model must have predict"):
        LearnedRewardWrapper(make_point_env(), object())
    with pytest.raises(AttributeError, match="carries no offline dataset"):
        LearnedRewardWrapper(make_point_env(), LinearReward()).get_dataset()
    with pytest.raises(ValueError, match="normalize must be one of"):
        LearnedRewardWrapper(make_point_env(), LinearReward(), dataset=point_data, normalize="zscore")


# ---------------------------------------------------------------------- VecLearnedRewardWrapper
def test_vec_wrapper_rewards_use_obs_before_step_across_auto_resets():
    model = LinearReward()
    venv = VecLearnedRewardWrapper(DummyVecEnv([make_point_env, make_point_env]), model)
    venv.seed(0)
    obs = venv.reset()
    n_done = 0
    for _ in range(120):
        actions = np.stack([venv.action_space.sample() for _ in range(2)])
        expected = model.predict(obs, actions)
        new_obs, rewards, dones, infos = venv.step(actions)
        np.testing.assert_allclose(rewards, expected, rtol=1e-6)
        assert all("gt_reward" in info for info in infos)
        n_done += int(dones.sum())
        obs = new_obs
    assert n_done >= 2  # the loop crossed auto-resets (50-step time limit)
    with pytest.raises(TypeError, match="needs a reward_model"):
        VecLearnedRewardWrapper(DummyVecEnv([make_point_env]), None)


class AwayReward(LinearReward):
    """A learned reward that disagrees with the task: r(s, a) = s . w - (a_x + a_y) pays for moving towards the
    corner (-1, -1), away from the env's goal (0.5, 0.5); the s . w term makes it depend on the observation."""

    def predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        self.calls += 1
        return (obs @ self.w - actions.sum(1)).astype(np.float32)


def test_sac_trains_online_on_the_learned_reward(one_thread):
    """SAC's buffer holds r-hat(s, a) of the stored (obs before the step, action), and SAC maximises it: the learned
    return rises and the env's own return falls. Over SAC seeds 0-5 at 500 steps: learned return 9.4..20.8 ->
    56.8..75.3 (gain >= +41.4), ground-truth return -32..-38 -> -76..-85 (drop >= 40.7); seed 0: 9.4 -> 56.8,
    -34.9 -> -75.6. At 300 steps (with 0.1 s . w) one seed in six had not moved yet."""
    model = AwayReward()
    env = LearnedRewardWrapper(make_point_env(), model)
    sac = SAC("MlpPolicy", env, learning_starts=50, batch_size=32, policy_kwargs={"net_arch": [32, 32]}, seed=0)

    def returns() -> tuple[float, float]:
        scores = evaluate(sac, LearnedRewardWrapper(make_point_env(), model), n_episodes=10, seed=100)
        return scores["mean_return"], scores["mean_gt_return"]

    before = returns()
    sac.learn(500)
    after = returns()
    buf = sac.replay_buffer
    obs, actions = buf.observations[: buf.pos, 0], buf.actions[: buf.pos, 0]
    assert buf.pos == 500
    np.testing.assert_allclose(buf.rewards[: buf.pos, 0], model.predict(obs, actions), rtol=1e-5, atol=1e-5)
    # obs is the observation before the step: r-hat of the next observations is another sequence
    assert not np.allclose(buf.rewards[: buf.pos, 0], model.predict(buf.next_observations[: buf.pos, 0], actions), atol=1e-2)
    gt = -np.linalg.norm(buf.next_observations[: buf.pos, 0, :2] - buf.next_observations[: buf.pos, 0, 2:], axis=1)
    assert not np.allclose(buf.rewards[: buf.pos, 0], gt, atol=1e-2)  # not the env's own reward
    assert after[0] > before[0] + 20.0, (before, after)  # the learned return, which SAC maximises
    assert after[1] < before[1] - 20.0, (before, after)  # the task's return, which it does not
