"""sb3_pref.evaluate: success at any step, returns of the env's reward and of the ground truth, seeding, and the
batched evaluator (episodes side by side, in worker processes, the training callback) giving exactly the results of
the one-at-a-time loop."""

from __future__ import annotations

import copy
import functools
import os
import threading
import warnings

import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_pref
from sb3_pref import DPPO, IQL, LearnedRewardWrapper, RewardEnsemble, evaluate
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset, make_point_env
from sb3_pref.evaluation import BatchedEvalCallback, Evaluator, env_recipe

KEYS = ("episode_returns", "episode_lengths", "episode_successes", "episode_seeds")


class Expert:
    """Heads straight for the goal (an SB3-like model: predict returns (action, state))."""

    def predict(self, obs, deterministic=True):
        return np.clip((obs[2:] - obs[:2]) / 0.1, -1, 1).astype(np.float32), None


class Still:
    def predict(self, obs, deterministic=True):
        return np.zeros(2, dtype=np.float32), None


class TouchAndLeave:
    """Reaches the goal, then walks away: successful at some step, never at the last one."""

    def __init__(self):
        self.touched = False

    def predict(self, obs, deterministic=True):
        if np.linalg.norm(obs[2:] - obs[:2]) <= 0.05:
            self.touched = True
        if self.touched:
            return -np.sign(obs[2:] - obs[:2]).astype(np.float32), None
        return Expert().predict(obs)[0], None


class Reward:
    def predict(self, obs, actions):
        return obs[:, 0] + 0.5 * actions[:, 1]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data():
    return make_point_dataset(100, seed=0)


@pytest.fixture(scope="module")
def model(data, one_thread_module):
    """A small IQL policy that reaches the goal in some episodes and not in others."""
    env = LearnedRewardWrapper(make_point_env(), None, dataset=data)
    return IQL("MlpPolicy", env, seed=0, device="cpu", policy_kwargs={"net_arch": [64, 64]}).learn(600)


@pytest.fixture(scope="module")
def reward(data, one_thread_module):
    labels = ScriptedTeacher(segment_length=10).sample(data, n_pairs=60, segment_length=10, seed=0)
    return RewardEnsemble(kind="linear", n_members=2, hidden_sizes=(16, 16), n_epochs=2, random_state=0).fit(labels)


def point(**kwargs):
    return sb3_pref.make_env("point-reach", seed=0, **kwargs)


# ---------------------------------------------------------------------------------------------- the protocol
def test_expert_succeeds_and_standing_still_does_not():
    good = evaluate(Expert(), make_point_env(), n_episodes=8, seed=0)
    bad = evaluate(Still(), make_point_env(), n_episodes=8, seed=0)
    assert good["success_rate"] == 1.0 and bad["success_rate"] == 0.0
    assert good["mean_return"] > bad["mean_return"]
    assert bad["episode_lengths"] == [50] * 8  # time limit
    assert all(n < 50 for n in good["episode_lengths"])  # terminated on success
    assert len(good["episode_returns"]) == 8
    assert good["std_return"] == pytest.approx(np.std(good["episode_returns"]))
    assert "mean_gt_return" not in good  # no learned reward: no separate ground truth


def test_success_counts_at_any_step():
    env = make_point_env(terminate_on_success=False, success_bonus=0.0, goal=(0.0, 0.0))
    out = evaluate(TouchAndLeave(), env, n_episodes=1, seed=4)
    assert out["success_rate"] == 1.0
    # the episode's last step was not a success
    obs, _ = env.reset(seed=4)
    policy, info = TouchAndLeave(), {}
    for _ in range(50):
        obs, _, _, truncated, info = env.step(policy.predict(obs)[0])
    assert truncated and not info["is_success"]


def test_learned_reward_env_reports_gt_return_too():
    wrapped = evaluate(Expert(), LearnedRewardWrapper(make_point_env(), Reward()), n_episodes=5, seed=1)
    plain = evaluate(Expert(), make_point_env(), n_episodes=5, seed=1)
    np.testing.assert_allclose(wrapped["episode_gt_returns"], plain["episode_returns"], rtol=1e-6)
    assert wrapped["mean_gt_return"] == pytest.approx(plain["mean_return"])
    assert not np.allclose(wrapped["episode_returns"], plain["episode_returns"])


def test_progress_prints_episodes_finished_when_stderr_is_not_a_terminal(model, monkeypatch):
    """``progress=True``: episodes finished out of the total on stderr, a line per interval (patched small) when it is
    not a terminal; off by default; the results do not change (episodes side by side, slots reused)."""
    import io

    from sb3_pref.evaluation import workers

    env = point()
    quiet = evaluate(model, env, n_episodes=8, seed=1, max_parallel=3)
    stream = io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)
    assert evaluate(model, env, n_episodes=8, seed=1, max_parallel=3) == quiet
    assert stream.getvalue() == ""  # no bar unless asked
    monkeypatch.setattr(workers, "PROGRESS_INTERVAL_S", 0.0)
    shown = evaluate(model, env, n_episodes=8, seed=1, max_parallel=3, progress=True)
    with Evaluator(env, max_parallel=1) as evaluator:
        again = evaluator.evaluate(model, 8, seed=1, progress=True)
    assert shown == quiet and again == quiet
    lines = [line.strip() for line in stream.getvalue().replace("\n", "\r").split("\r") if line.strip()]
    for k in range(9):  # 0/8 .. 8/8, by both
        assert sum(f" {k}/8 " in line for line in lines) >= 2, k
    assert lines[0].startswith("evaluate:")
    assert "8/8" in lines[-1] and f"success={quiet['success_rate']:.2f}" in lines[-1]


def test_seed_fixes_the_run_and_bad_input_fails_cleanly():
    a = evaluate(Expert(), make_point_env(goal=None), n_episodes=4, seed=7)
    b = evaluate(Expert(), make_point_env(goal=None), n_episodes=4, seed=7)
    c = evaluate(Expert(), make_point_env(goal=None), n_episodes=4, seed=8)
    assert a["episode_returns"] == b["episode_returns"] != c["episode_returns"]
    with pytest.raises(TypeError, match="takes a single gymnasium env, not a VecEnv"):
        evaluate(Expert(), DummyVecEnv([make_point_env]))
    with pytest.raises(ValueError, match="n_episodes must be >= 1, got 0"):
        evaluate(Expert(), make_point_env(), n_episodes=0)


def test_each_episode_has_its_own_seed(model):
    env = point()
    out = evaluate(model, env, 4, seed=10)
    assert out["episode_seeds"] == [10, 11, 12, 13]
    for i in range(4):  # episode i is the first episode of a run seeded 10 + i
        alone = evaluate(model, env, 1, seed=10 + i)
        assert alone["episode_returns"][0] == out["episode_returns"][i]
        assert alone["episode_lengths"][0] == out["episode_lengths"][i]
    # seed=None: fresh seeds, one per episode, reported; replaying them gives the same episodes
    a, b = evaluate(model, env, 6), evaluate(model, env, 6)
    assert len(set(a["episode_seeds"])) == 6 and a["episode_seeds"] != b["episode_seeds"]
    first = evaluate(model, env, 1, seed=a["episode_seeds"][2])
    assert first["episode_returns"][0] == a["episode_returns"][2]


# ---------------------------------------------------------------------------------------------- batched == sequential
@pytest.mark.parametrize("make_policy", ["iql", "iql-metaworld-size", "dppo"])
def test_deterministic_predict_is_batch_invariant(make_policy, data):
    """A row's action does not depend on the batch it is predicted in (nn.Linear on B rows differs by ~1e-7)."""
    rng = np.random.default_rng(0)
    if make_policy == "iql":
        policy, obs = IQL("MlpPolicy", None, dataset=data, device="cpu", seed=0), rng.uniform(-1, 1, (300, 4))
    elif make_policy == "iql-metaworld-size":  # box-close: 39 -> 256 -> 256 -> 4
        big = {
            "observations": rng.standard_normal((64, 39)), "actions": rng.uniform(-1, 1, (64, 4)),
            "rewards": np.zeros(64), "next_observations": rng.standard_normal((64, 39)), "terminals": np.zeros(64),
        }  # fmt: skip
        policy, obs = IQL("MlpPolicy", None, dataset=big, device="cpu", seed=0), rng.standard_normal((300, 39))
    else:
        prefs = ScriptedTeacher(segment_length=10).sample(data, 20, seed=0)
        policy = DPPO("MlpPolicy", None, preferences=prefs, device="cpu", seed=0, policy_kwargs={"net_arch": [64, 64]})
        obs = rng.uniform(-1, 1, (300, 4))
    obs = obs.astype(np.float32)
    rows = np.concatenate([policy.predict(o[None], deterministic=True)[0] for o in obs])
    assert np.array_equal(np.concatenate([policy.predict(o, deterministic=True)[0][None] for o in obs[:5]]), rows[:5])
    for batch in (2, 7, 50, 300):
        batched = np.concatenate([policy.predict(obs[i : i + batch])[0] for i in range(0, len(obs), batch)])
        assert np.array_equal(batched, rows), batch
    th.set_num_threads(2)  # a one-row matmul on two threads rounds differently unless computed like the batched ones
    for batch in (1, 2, 7, 60):
        batched = np.concatenate([policy.predict(obs[i : min(i + batch, 60)])[0] for i in range(0, 60, batch)])
        assert np.array_equal(batched, rows[:60]), (2, batch)


def test_batched_evaluation_equals_the_sequential_loop_exactly(model):
    env = point()
    sequential = evaluate(model, env, 30, seed=1, max_parallel=1)
    assert 0.2 < sequential["success_rate"] < 1.0  # episodes of different lengths: slots get reused
    assert len(set(sequential["episode_lengths"])) > 3
    for kwargs in ({}, {"max_parallel": 7}):
        batched = evaluate(model, env, 30, seed=1, **kwargs)
        for key in KEYS:
            assert batched[key] == sequential[key], (kwargs, key)
        assert batched["success_rate"] == sequential["success_rate"]


def test_workers_equal_in_process_with_a_learned_reward(model, reward, data):
    env = LearnedRewardWrapper(point(), reward, dataset=data, normalize="minmax")
    in_process = evaluate(model, env, 12, seed=3)
    with Evaluator(env, n_envs=2) as evaluator:
        workers = evaluator.evaluate(model, 12, seed=3)
        processes = [w.process for w in evaluator._workers]
        again = evaluator.evaluate(model, 5, seed=3)  # the same workers serve the next call
        assert [w.process for w in evaluator._workers] == processes and all(p.is_alive() for p in processes)
    assert len(processes) == 2 and not any(p.is_alive() for p in processes)  # closed
    for key in (*KEYS, "episode_gt_returns"):
        assert workers[key] == in_process[key], key
    assert again["episode_returns"] == in_process["episode_returns"][:5]
    assert in_process["episode_returns"] != in_process["episode_gt_returns"]
    # copies share the reward model and the scale, and carry no dataset (nothing is relabeled again)
    copy = env_recipe(env)()
    assert copy.reward_model is reward and copy._scale == env._scale and copy.dataset is None


class _BatchExpert(Expert):
    def predict(self, obs, deterministic=True):
        return np.clip((obs[..., 2:] - obs[..., :2]) / 0.1, -1, 1).astype(np.float32), None


class _Unpicklable(_BatchExpert):
    """An expert holding a lock: cloudpickle refuses it, so the workers cannot get a copy."""

    def __init__(self):
        import threading

        self.lock = threading.Lock()


def _refuse_to_load():
    raise RuntimeError("this model cannot be rebuilt here")


class _FailsInWorker(_BatchExpert):
    """Pickles, but unpickling it raises (in the worker)."""

    def __reduce__(self):
        return (_refuse_to_load, ())


def test_workers_play_whole_episodes_with_their_own_copy_of_the_model(model, monkeypatch):
    """worker_mode="episodes" (default): the workers predict with their copies (this process never calls predict)
    and give the sequential loop's results; "steps": this process predicts every action, same results."""
    sequential = evaluate(model, point(), 11, seed=4, max_parallel=1)
    calls = []
    monkeypatch.setattr(model, "predict", lambda *a, **k: (calls.append(1), type(model).predict(model, *a, **k))[1])
    with Evaluator(point(), n_envs=2) as evaluator:
        episodes = evaluator.evaluate(model, 11, seed=4)
        assert [w.n_envs for w in evaluator._workers] == [6, 5]  # 11 episodes in blocks of 6 and 5, a slot each
    with Evaluator(point(), n_envs=2, max_parallel=3) as evaluator:  # 3 episodes at a time over both workers
        capped = evaluator.evaluate(model, 11, seed=4)
        assert [w.n_envs for w in evaluator._workers] == [2, 1]
    with Evaluator(point(), n_envs=2, max_parallel=1) as evaluator:  # one episode at a time: one worker
        one = evaluator.evaluate(model, 11, seed=4)
        assert len(evaluator._workers) == 1 and evaluator._workers[0].n_envs == 1
    assert calls == []
    steps = evaluate(model, point(), 11, seed=4, n_envs=2, worker_mode="steps")
    assert len(calls) > 0
    for key in KEYS:
        assert episodes[key] == sequential[key] == steps[key] == capped[key] == one[key], key
    assert episodes["success_rate"] == sequential["success_rate"] and episodes["mean_return"] == sequential["mean_return"]
    # a policy (a torch module) given as the model travels by torch.save, a lambda among its attributes included
    policy = copy.deepcopy(model.policy)
    policy.note = lambda: "not picklable by pickle"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback to lockstep
        direct = evaluate(policy, point(), 11, seed=4, n_envs=2)
    assert direct["episode_returns"] == sequential["episode_returns"]


def test_a_model_the_workers_cannot_copy_is_evaluated_in_lockstep(model):
    reference = evaluate(_BatchExpert(), point(), 5, seed=1)
    locked = copy.deepcopy(model.policy)
    locked.lock = threading.Lock()  # a torch module that does not pickle
    for bad, name in ((_Unpicklable(), "_Unpicklable"), (_FailsInWorker(), "_FailsInWorker"), (locked, "IQLPolicy")):
        with pytest.warns(UserWarning, match=rf"{name} cannot be copied to the evaluation workers"):
            out = evaluate(bad, point(), 5, seed=1, n_envs=2)
        expected = reference if name != "IQLPolicy" else evaluate(model, point(), 5, seed=1)
        for key in KEYS:
            assert out[key] == expected[key], (name, key)


def test_worker_errors_name_the_worker():
    broken = functools.partial(sb3_pref.make_env, "no-such-env")  # fails in the worker, at its first env
    message = r"evaluation worker sb3-pref-eval-\d failed:(.|\n)*unknown environment 'no-such-env'"
    with pytest.raises(RuntimeError, match=message):
        evaluate(Expert(), broken, 2, seed=0, n_envs=2)


class _DiesInWorker:
    """An env recipe whose unpickling ends the worker process at once, before it can answer."""

    def __call__(self):
        return make_point_env()

    def __reduce__(self):
        return (os._exit, (3,))


def test_a_worker_that_dies_at_start_is_reported_even_when_the_model_is_large():
    big = _BatchExpert()
    big.table = np.zeros(1 << 20)  # 8 MB: sending it to a dead worker breaks the pipe
    for model in (big, _BatchExpert()):
        with pytest.raises(RuntimeError, match=r"evaluation worker sb3-pref-eval-\d died \(exit code 3\)"):
            evaluate(model, _DiesInWorker(), 4, seed=0, n_envs=2)


def test_an_env_that_cannot_be_copied_runs_one_episode_at_a_time(model):
    reference = evaluate(model, point(), 6, seed=2)
    handmade = make_point_env()  # not made by make_env: no recipe
    assert env_recipe(handmade) is None and not Evaluator(handmade).copyable
    assert evaluate(model, handmade, 6, seed=2)["episode_returns"] == reference["episode_returns"]
    with pytest.warns(UserWarning, match="cannot be copied"):
        out = evaluate(model, handmade, 6, seed=2, n_envs=2)
    assert out["episode_returns"] == reference["episode_returns"]
    # a callable is a recipe: its envs are copied and run side by side
    assert evaluate(model, lambda: make_point_env(), 6, seed=2)["episode_returns"] == reference["episode_returns"]


def test_bad_arguments_fail_clearly(model):
    env = point()
    with pytest.raises(ValueError, match=r"worker_mode must be one of \('episodes', 'steps'\), got 'rows'"):
        evaluate(model, env, 2, n_envs=2, worker_mode="rows")
    for bad in (0, -1):
        with pytest.raises(ValueError, match=rf"n_envs must be >= 1, got {bad}"):
            evaluate(model, env, 2, n_envs=bad)
    for bad in (1.5, "2", True):
        with pytest.raises(ValueError, match="n_envs must be an integer >= 1"):
            evaluate(model, env, 2, n_envs=bad)
    with pytest.raises(ValueError, match=r"n_episodes must be an integer >= 1, got 2\.5"):
        evaluate(model, env, 2.5)
    with pytest.raises(ValueError, match="max_parallel must be >= 1, got 0"):
        evaluate(model, env, 2, max_parallel=0)
    with pytest.raises(ValueError, match="start_method must be one of"):
        evaluate(model, env, 2, start_method="fork")
    with pytest.raises(TypeError, match="env must be a gymnasium env or a zero-argument callable"):
        evaluate(model, 3, 2)
    with pytest.raises(ValueError, match="needs a predict that takes a batch"):
        evaluate(Expert(), env, 3, seed=0)  # Expert.predict handles one observation only
    assert evaluate(Expert(), env, 3, seed=0, max_parallel=1)["success_rate"] == 1.0


# ---------------------------------------------------------------------------------------------- the callback
def test_callback_writes_evaluations_npz_like_eval_callback(tmp_path, data):
    env = point()
    model = IQL("MlpPolicy", LearnedRewardWrapper(env, None, dataset=data), seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = BatchedEvalCallback(point(), n_eval_episodes=3, eval_freq=10, log_path=tmp_path, seed=100, verbose=0)
    model.learn(20, callback=callback, log_interval=10)
    with np.load(tmp_path / "evaluations.npz") as npz:
        assert sorted(npz.files) == ["ep_lengths", "results", "successes", "timesteps"]
        np.testing.assert_array_equal(npz["timesteps"], [10, 20])
        assert npz["results"].shape == npz["ep_lengths"].shape == npz["successes"].shape == (2, 3)
        final = evaluate(model, point(), 3, seed=100)  # the last evaluation saw the final weights
        assert npz["results"][-1].tolist() == final["episode_returns"]
        assert npz["ep_lengths"][-1].tolist() == final["episode_lengths"]
        assert npz["successes"][-1].tolist() == final["episode_successes"]
    progress = pd.read_csv(tmp_path / "progress.csv")
    rows = progress.dropna(subset=["eval/mean_reward"])
    assert len(rows) == 2 and rows["eval/mean_reward"].iloc[-1] == pytest.approx(final["mean_return"])
    assert rows["eval/success_rate"].iloc[-1] == final["success_rate"]
    assert callback.evaluator._closed  # the callback made its evaluator, so it closed it at the end of training
    assert os.path.exists(tmp_path / "evaluations.npz")


def _train_with_evaluations(tmp_path, data, overlap, n_steps=40):
    """IQL on point-reach, evaluated every 10 steps by two worker processes (``overlap``: beside the training)."""
    env = point()
    model = IQL("MlpPolicy", LearnedRewardWrapper(env, None, dataset=data), seed=0, device="cpu",
                policy_kwargs={"net_arch": [32, 32]})  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["csv"]))
    with Evaluator(point(), n_envs=2) as evaluator:
        callback = BatchedEvalCallback(evaluator, n_eval_episodes=4, eval_freq=10, log_path=tmp_path, seed=100,
                                       verbose=0, best_model_save_path=tmp_path, overlap=overlap)  # fmt: skip
        submitted = []
        submit = callback._submit
        callback._submit = lambda: submitted.append(submit()) or submitted[-1]
        model.learn(n_steps, callback=callback, log_interval=10)
    return model, callback, submitted


def test_overlapped_evaluation_records_what_a_synchronous_one_gives(tmp_path, data):
    """Evaluating a snapshot in the workers while training goes on gives the bytes of evaluations.npz, the eval
    rows of progress.csv, the best model and the final weights of evaluating at the step itself."""
    sync_dir, over_dir = tmp_path / "sync", tmp_path / "overlap"
    a, cb_a, sub_a = _train_with_evaluations(sync_dir, data, overlap=False)
    b, cb_b, sub_b = _train_with_evaluations(over_dir, data, overlap=True)
    assert sub_a == [] and sub_b == [True] * 4  # every evaluation of b ran in the workers beside the training
    assert cb_b.in_flight is None  # the last one was collected at the end of training
    assert (sync_dir / "evaluations.npz").read_bytes() == (over_dir / "evaluations.npz").read_bytes()
    with np.load(over_dir / "evaluations.npz") as npz:
        np.testing.assert_array_equal(npz["timesteps"], [10, 20, 30, 40])
        assert len(set(map(tuple, npz["results"].tolist()))) > 1  # the policy changed between evaluations
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert [k for k in sa if not th.equal(sa[k], sb[k])] == []
    assert cb_a.best_mean_reward == cb_b.best_mean_reward
    best_a, best_b = IQL.load(sync_dir / "best_model.zip"), IQL.load(over_dir / "best_model.zip")
    assert best_a.num_timesteps == best_b.num_timesteps
    ba, bb = best_a.policy.state_dict(), best_b.policy.state_dict()
    assert [k for k in ba if not th.equal(ba[k], bb[k])] == []
    cols = ["time/total_timesteps", "eval/mean_reward", "eval/mean_ep_length", "eval/success_rate"]
    rows = [pd.read_csv(d / "progress.csv").dropna(subset=["eval/mean_reward"])[cols].reset_index(drop=True)
            for d in (sync_dir, over_dir)]  # fmt: skip
    pd.testing.assert_frame_equal(rows[0], rows[1])


def test_an_evaluation_in_flight_must_be_collected_first(model):
    with Evaluator(point(), n_envs=2) as evaluator:
        pending = evaluator.submit(model, 3, seed=5)
        with pytest.raises(RuntimeError, match="an evaluation is in flight in this Evaluator; collect its result"):
            evaluator.evaluate(model, 3, seed=5)
        assert pending.result() == evaluate(model, point(), 3, seed=5)
        assert pending.ready() and evaluator.evaluate(model, 3, seed=5) == pending.result()
    with Evaluator(point(), n_envs=1) as evaluator:
        assert evaluator.submit(model, 3, seed=5) is None  # one process: nothing beside this one


def test_overlap_auto_needs_a_core_for_every_training_thread_and_worker():
    """On 2 cores, 2 evaluation workers beside 2 training threads made the paper's setting slower (docs/zoo.md):
    ``auto`` evaluates synchronously there and beside the training where the cores hold both."""
    from sb3_pref.pipeline.config import ConfigError
    from sb3_pref.zoo.config import EvalConfig

    auto = EvalConfig()
    assert auto.overlap == "auto"
    assert [auto.overlap_for(threads, 2, cores) for threads, cores in ((2, 2), (1, 2), (2, 3), (2, 4), (1, 3))] == [
        False, False, False, True, True]  # fmt: skip
    assert not auto.overlap_for(1, 1, 16)  # one process: nothing to overlap with
    assert EvalConfig(overlap=True).overlap_for(2, 2, 2) and not EvalConfig(overlap=False).overlap_for(1, 2, 16)
    with pytest.raises(ConfigError, match=r"eval.overlap must be true, false or 'auto', got 'yes'"):
        EvalConfig(overlap="yes").validate()
