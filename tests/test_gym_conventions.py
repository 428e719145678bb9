"""gymnasium conventions of sb3_pref.envs: recorded constructor arguments, specs that rebuild the env, check_env
without skip flags (render check included), rgb_array rendering, and the sb3_pref/<name>-v0 registrations.

MuJoCo renders offscreen with MUJOCO_GL=osmesa (libosmesa6); where it cannot, the MetaWorld and DMControl tests
that render skip with the reason (the point env renders with numpy and never skips).
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before anything imports mujoco

import pickle
import subprocess
import sys
import warnings
from functools import cache

import gymnasium as gym
import numpy as np
import pytest
from conftest import linear_reward_dataset, return_prefs
from gymnasium.utils.env_checker import check_env

from conftest import mujoco_render_problem

from sb3_pref import LearnedRewardWrapper
from sb3_pref.envs import ENV_NAMESPACE, canonical_name, env_id, env_suite, known_names, make_env, register_envs
from sb3_pref.envs.make import DMCAdapter, MetaWorldAdapter, SeedOnFirstReset, SuccessInfo
from sb3_pref.envs.point import PointReach
from sb3_pref.reward.ensemble import RewardEnsemble

pytestmark = pytest.mark.usefixtures("one_thread")

# Small frames: offscreen rendering on CPU is slow, and check_env renders once per render mode.
SMALL = {"box-close": {"width": 48, "height": 48}, "walker-walk": {"render_kwargs": {"width": 48, "height": 48}}}
DIMS = {"point-reach": (4, 2), "box-close": (39, 4), "walker-walk": (24, 6)}




def needs_render(name: str) -> None:
    if name != "point-reach" and (problem := mujoco_render_problem()) is not None:
        pytest.skip(problem)


@cache
def reward_model(name: str) -> RewardEnsemble:
    """A tiny fitted RewardEnsemble with the env's observation and action widths."""
    obs_dim, act_dim = DIMS[name]
    ds = linear_reward_dataset(n_episodes=10, length=20, obs_dim=obs_dim, act_dim=act_dim, seed=0)
    prefs = return_prefs(ds, 20, segment_length=5, seed=0)
    return RewardEnsemble(kind="linear", n_members=2, hidden_sizes=(8, 8), n_epochs=1, random_state=0).fit(prefs)


def _check(env: gym.Env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # check_env's advisory warnings (unbounded Boxes, wrapped env) are not failures
        check_env(env)
    env.close()


# ---------------------------------------------------------------------- check_env, no skip flags
@pytest.mark.parametrize("name", ["point-reach", "walker-walk", "box-close"])
def test_check_env_passes_with_render_check(name):
    needs_render(name)
    env = make_env(name, **SMALL.get(name, {}))
    assert env.spec is not None and env.spec.id == f"sb3_pref/{name}-v0"
    assert "rgb_array" in env.metadata["render_modes"] and "human" not in env.metadata["render_modes"]
    _check(env)


@pytest.mark.parametrize("name", ["point-reach", "walker-walk", "box-close"])
def test_check_env_passes_around_learned_reward_wrapper(name):
    needs_render(name)
    model = reward_model(name)
    env = LearnedRewardWrapper(make_env(name, **SMALL.get(name, {})), model)
    _check(env)
    # The spec rebuilds the wrapper with the same (not a copied) reward model.
    assert env.spec.additional_wrappers[-1].name == "LearnedRewardWrapper"
    assert env.spec.additional_wrappers[-1].kwargs["reward_model"] is model


# ---------------------------------------------------------------------- rendering
@pytest.mark.parametrize("name", ["point-reach", "walker-walk", "box-close"])
def test_rgb_array_rendering(name):
    needs_render(name)
    env = make_env(name, seed=0, render_mode="rgb_array", **SMALL.get(name, {}))
    assert env.render_mode == "rgb_array" and "rgb_array" in env.metadata["render_modes"]
    assert env.metadata["render_fps"] > 0
    env.reset()
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    if name != "point-reach":
        assert frame.shape[:2] == (48, 48)
    env.close()


RENDER_AND_EXIT = """
import json, os, sys
import sb3_pref
from sb3_pref.label.render import make_renderer
env = sb3_pref.make_env(sys.argv[1], seed=0, render_mode="rgb_array", **json.loads(sys.argv[2]))
env.reset()
assert env.render().ndim == 3
if sys.argv[1] == "box-close":  # the labeling renderer too, left open like the env
    ds = sb3_pref.collect_dataset("box-close", n_episodes=1, env_kwargs={"max_episode_steps": 5}, progress=False,
                                  verbose=False, out=os.path.join(sys.argv[3], "d.npz"))
    assert make_renderer(ds, "mujoco", width=32, height=32).render(0, 0, 2).shape == (2, 32, 32, 3)
print("rendered")
"""


@pytest.mark.parametrize("name", ["box-close", "walker-walk"])
def test_rendering_then_exiting_prints_nothing_under_osmesa(name, tmp_path):
    """An env (and a labeling renderer) that rendered a frame and was never closed: the process still exits with
    an empty stderr (the GL contexts are freed before teardown)."""
    if os.environ.get("MUJOCO_GL") != "osmesa":
        pytest.skip("checks MUJOCO_GL=osmesa")
    needs_render(name)
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONWARNINGS": "ignore"}
    out = subprocess.run(
        [sys.executable, "-c", RENDER_AND_EXIT, name, json.dumps(SMALL[name]), str(tmp_path)],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert out.returncode == 0 and out.stdout.strip() == "rendered", out.stderr[-3000:]
    assert out.stderr == ""


def test_point_env_draws_the_point_and_the_goal():
    env = make_env("point-reach", seed=0, render_mode="rgb_array", render_size=64)
    env.reset()
    first = env.render()
    assert first.shape == (64, 64, 3) and len(np.unique(first.reshape(-1, 3), axis=0)) >= 4
    env.step(np.ones(2, dtype=np.float32))
    assert not np.array_equal(first, env.render()), "the point moved"
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        PointReach(render_mode="human")


# ---------------------------------------------------------------------- registration and specs
def test_registered_ids_make_the_same_env_as_make_env():
    ids = register_envs()
    assert {"sb3_pref/point-reach-v0", "sb3_pref/box-close-v0", "sb3_pref/walker-walk-v0"} <= set(ids)
    n = len(gym.registry)
    assert register_envs() == ids and len(gym.registry) == n, "idempotent"
    env = gym.make("sb3_pref/point-reach-v0", seed=3)
    ref = make_env("point-reach", seed=3)
    np.testing.assert_array_equal(env.reset()[0], ref.reset()[0])
    a = np.array([0.3, -0.2], dtype=np.float32)
    np.testing.assert_array_equal(env.step(a)[0], ref.step(a)[0])
    assert env.spec.id == "sb3_pref/point-reach-v0" and env.spec.kwargs["seed"] == 3
    # The other gymnasium id syntax: import the module, then make.
    assert gym.make("sb3_pref.envs:sb3_pref/point-reach-v0").spec.id == "sb3_pref/point-reach-v0"
    # Our ids are names make_env accepts too, and not listed twice among the known names.
    assert canonical_name("sb3_pref/box-close-v0") == "box-close" and env_suite("sb3_pref/walker-walk-v0") == "dmc"
    assert env_id("box-close-v3") == "sb3_pref/box-close-v0" and ENV_NAMESPACE == "sb3_pref"
    assert not any(n.startswith("sb3_pref/box-close") for n in known_names())


def test_registered_metaworld_id():
    env = gym.make("sb3_pref/box-close-v0", seed=5)
    ref = make_env("box-close", seed=5)
    np.testing.assert_array_equal(env.reset()[0], ref.reset()[0])
    a = np.full(4, 0.5, dtype=np.float32)
    np.testing.assert_array_equal(env.step(a)[0], ref.step(a)[0])


def test_spec_rebuilds_make_env_with_its_arguments():
    env = make_env("point-reach", seed=7, max_episode_steps=12, goal=None)
    spec = env.spec
    assert spec.kwargs == {
        "task": "point-reach", "seed": 7, "obs_order": "dm_control", "goals": "random", "max_episode_steps": 12, "goal": None,
    }  # fmt: skip
    assert spec.additional_wrappers == ()
    copy = gym.make(spec)
    obs, obs_copy = env.reset()[0], copy.reset()[0]
    np.testing.assert_array_equal(obs, obs_copy)
    steps = 0
    while True:
        steps += 1
        if copy.step(np.zeros(2, dtype=np.float32))[3]:
            break
    assert steps == 12
    # A plain gymnasium id keeps its own spec, plus the wrappers' recorded arguments.
    pend = make_env("Pendulum-v1", seed=5)
    names = [w.name for w in pend.spec.additional_wrappers]
    assert pend.spec.id == "Pendulum-v1" and names[-2:] == ["SuccessInfo", "SeedOnFirstReset"]
    assert pend.spec.additional_wrappers[-1].kwargs == {"seed": 5, "make_env_spec": None}
    np.testing.assert_array_equal(gym.make(pend.spec).reset()[0], make_env("Pendulum-v1", seed=5).reset()[0])


def test_learned_reward_wrapper_spec_rebuilds_it():
    model = reward_model("point-reach")
    ds = linear_reward_dataset(n_episodes=4, length=10, obs_dim=4, act_dim=2, seed=1)
    env = LearnedRewardWrapper(make_env("point-reach", seed=0), model, dataset=ds, normalize="minmax")
    assert env._saved_kwargs["dataset"] is ds and env._saved_kwargs["normalize"] == "minmax"
    copy = gym.make(env.spec)
    assert isinstance(copy, LearnedRewardWrapper) and copy.reward_model is model and copy.dataset is ds
    env.reset(seed=1)
    copy.reset(seed=1)
    a = np.array([0.5, 0.5], dtype=np.float32)
    assert env.step(a)[1] == copy.step(a)[1]


def test_every_wrapper_records_its_constructor_arguments():
    base = make_env("point-reach").unwrapped
    assert SuccessInfo(gym.wrappers.TimeLimit(base, 5), key="goal_reached")._saved_kwargs == {"key": "goal_reached"}
    assert SeedOnFirstReset(base, 3)._saved_kwargs == {"seed": 3, "make_env_spec": None}
    for cls in (MetaWorldAdapter, DMCAdapter, LearnedRewardWrapper):
        assert issubclass(cls, gym.utils.RecordConstructorArgs), cls
    # PointReach follows EzPickle: it pickles as its constructor arguments.
    env = pickle.loads(pickle.dumps(PointReach(goal=None, step_size=0.2, render_mode="rgb_array", render_size=32)))
    assert (env.goal, env.step_size, env.render_mode, env.render_size) == (None, 0.2, "rgb_array", 32)


def test_import_stays_cheap():
    """``import sb3_pref`` registers our ids (gymnasium is imported) without importing a simulator or torch."""
    code = (
        "import sys, sb3_pref, gymnasium as gym\n"
        "assert 'sb3_pref/box-close-v0' in gym.registry and 'sb3_pref/walker-walk-v0' in gym.registry\n"
        "assert 'sb3_pref/point-reach-v0' in gym.registry\n"
        "heavy = ('metaworld', 'dm_control', 'mujoco', 'shimmy', 'torch', 'sb3_pref.envs.point')\n"
        "heavy = [m for m in heavy if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def _episode(env: gym.Env, seed: int) -> tuple[list[np.ndarray], bool, bool]:
    """Observations of one episode with a fixed action sequence, and its last terminated/truncated flags."""
    rng = np.random.default_rng(seed)
    obs = [env.reset(seed=seed)[0]]
    while True:
        o, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        obs.append(o)
        if terminated or truncated:
            return obs, terminated, truncated


def test_gym_make_right_after_import_sb3_pref():
    """In a fresh interpreter: ``import sb3_pref`` then ``gym.make`` (and ``gym.register_envs(sb3_pref)``); the spec
    carries the episode length and there is one TimeLimit, outermost."""
    code = (
        "import gymnasium as gym, sb3_pref\n"
        "gym.register_envs(sb3_pref)\n"
        "env = gym.make('sb3_pref/box-close-v0')\n"
        "env.reset(seed=0)\n"
        "n = 0\n"
        "while True:\n"
        "    n += 1\n"
        "    if any(env.step(env.action_space.sample())[2:4]): break\n"
        "chain, e = [], env\n"
        "while isinstance(e, gym.Wrapper): chain.append(type(e).__name__); e = e.env\n"
        "print(env.spec.max_episode_steps, n, chain.count('TimeLimit'), chain[0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, timeout=120, capture_output=True, text=True)
    assert out.stdout.split() == ["500", "500", "1", "TimeLimit"]


@pytest.mark.parametrize(("name", "length"), [("point-reach", 50), ("box-close", 500)])
def test_registered_spec_carries_the_episode_length(name, length):
    assert gym.spec(f"sb3_pref/{name}-v0").max_episode_steps == length
    ref = make_env(name, seed=4, **({"terminate_on_success": False} if name == "point-reach" else {}))
    assert ref.spec.max_episode_steps == length
    env = gym.make(ref.spec)
    assert env.spec.max_episode_steps == length and env.spec.kwargs == ref.spec.kwargs
    got, want = _episode(env, 4), _episode(ref, 4)
    assert len(got[0]) == len(want[0]) == length + 1 and got[1:] == want[1:] == (False, True)
    np.testing.assert_array_equal(np.stack(got[0]), np.stack(want[0]))
    # A shorter limit: one TimeLimit of that length, spec and episodes alike.
    short = make_env(name, seed=4, max_episode_steps=7)
    assert short.spec.max_episode_steps == 7
    again = gym.make(short.spec)
    assert again.spec.max_episode_steps == 7
    assert len(_episode(again, 1)[0]) == 8 and len(_episode(short, 1)[0]) == 8
    wrappers, e = [], again
    while isinstance(e, gym.Wrapper):
        wrappers.append(type(e).__name__)
        e = e.env
    assert wrappers.count("TimeLimit") == 1 and wrappers[0] == "TimeLimit"
    from sb3_pref.envs.point import MAX_EPISODE_STEPS

    assert gym.spec("sb3_pref/point-reach-v0").max_episode_steps == MAX_EPISODE_STEPS
