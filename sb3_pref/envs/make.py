"""``make_env``: MetaWorld, DMControl and gymnasium environments by name, seeded for real.

Three suites:

- ``metaworld``: any MetaWorld v3 task by short name (``box-close``) or full name (``box-close-v3``);
  500-step episodes, float32 (39,) observations with the goal visible, ``info["is_success"]``.
- ``dmc``: any dm_control suite task as ``domain-task`` (``walker-walk``) or ``dm_control/<domain>-<task>-v0``;
  flat float32 observations, 1000-step episodes ending in truncation.
- ``gym``: any registered gymnasium id (``Hopper-v5``, gymnasium-robotics ids), untouched apart from
  ``info["is_success"]`` copied from ``info["success"]`` where the env reports one.

gymnasium conventions: every wrapper here records its constructor arguments (``RecordConstructorArgs``), and the
MetaWorld, DMControl and local tasks are registered with gymnasium as ``sb3_pref/<name>-v0``
(``sb3_pref/box-close-v0``, ``sb3_pref/walker-walk-v0``, ``sb3_pref/point-reach-v0``; see ``register_envs``).
The env ``make_env`` returns for such a task reports that id as its ``spec``, with the ``make_env`` arguments as
kwargs, so ``gym.make(env.spec)`` (and ``env.spec.make(render_mode=...)``) builds the same env again; for a plain
gymnasium id the spec is the id's own plus the wrappers' recorded arguments. ``metadata["render_modes"]`` lists
the offscreen modes (``rgb_array``, ``depth_array``...; ``"human"`` needs a display and is not advertised, though
``render_mode="human"`` is still passed through).
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.util
from collections.abc import Callable, Sequence
from copy import deepcopy
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import RecordConstructorArgs

from sb3_pref.utils import DataError, close_at_exit

# The paper's MetaWorld tasks (Table 1) and DMControl tasks.
PAPER_METAWORLD_TASKS = (
    "box-close",
    "button-press-topdown",
    "button-press-topdown-wall",
    "dial-turn",
    "sweep",
    "sweep-into",
    "drawer-open",
    "lever-pull",
)
PAPER_DMC_TASKS = ("hopper-hop", "walker-walk", "humanoid-walk")

METAWORLD_EPISODE_STEPS = 500
DMC_EPISODE_STEPS = 1000

Suite = Literal["metaworld", "dmc", "gym"]
ObsOrder = Literal["dm_control", "alphabetical"]
Goals = Literal["random", "mt1"]

# Environments of our own: name -> (module, factory, env class); imported lazily and only if the module exists.
# Each factory takes ``max_episode_steps`` (optional) and the env's own keyword arguments and applies the TimeLimit;
# the class takes the env's own keyword arguments (the registered id's entry point uses it: gym.make adds the limit).
_LOCAL_ENVS = {"point-reach": ("sb3_pref.envs.point", "make_point_env", "PointReach")}
# Default episode length of each local env (sb3_pref.envs.point.MAX_EPISODE_STEPS), registered without importing it.
_LOCAL_EPISODE_STEPS = {"point-reach": 50}
# Optional packages that register gymnasium ids on import.
_GYM_PLUGINS = ("shimmy", "gymnasium_robotics", "metaworld")


# ---------------------------------------------------------------------------------------------- names
def _metaworld_names() -> list[str]:
    """Full v3 names of every MetaWorld task (empty if metaworld is not installed)."""
    try:
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError:
        return []
    return sorted(ENV_POLICY_MAP)


def _dmc_tasks() -> list[tuple[str, str]]:
    """(domain, task) of every dm_control suite task (empty if dm_control is not installed)."""
    try:
        from dm_control import suite
    except ImportError:
        return []
    return list(suite.ALL_TASKS)


def _local_env(name: str) -> tuple[str, str, str] | None:
    spec = _LOCAL_ENVS.get(name)
    if spec is None or importlib.util.find_spec(spec[0]) is None:
        return None
    return spec


def _strip_dmc_id(name: str) -> str:
    if name.startswith("dm_control/"):
        name = name[len("dm_control/") :]
        if name.endswith("-v0"):
            name = name[: -len("-v0")]
    return name


def _resolve(name: str) -> tuple[str, str]:
    """(suite, canonical name) of ``name``; raise ``DataError`` listing close names if unknown."""
    if not isinstance(name, str) or not name:
        raise DataError(f"environment name must be a non-empty string, got {name!r}", field="env")
    if name.startswith(f"{ENV_NAMESPACE}/") and name.endswith("-v0"):  # one of our registered ids
        inner = name[len(ENV_NAMESPACE) + 1 : -len("-v0")]
        spec = gym.registry.get(name)
        if spec is None or spec.entry_point == _ENTRY_POINT:
            try:
                suite, canon = _resolve(inner)
            except DataError:
                suite, canon = "gym", ""
            if canon and _registrable(suite, canon):
                return suite, canon
    if _local_env(name) is not None:
        return "gym", name
    mw = _metaworld_names()
    short = name[: -len("-v3")] if name.endswith("-v3") else name
    if short + "-v3" in mw:
        return "metaworld", short
    dmc_name = _strip_dmc_id(name)
    domain, _, task = dmc_name.partition("-")
    if (domain, task) in _dmc_tasks():
        return "dmc", dmc_name
    if _gym_registered(name):
        return "gym", name
    raise DataError(_unknown_message(name), field="env")


def _gym_registered(name: str) -> bool:
    if name in gym.registry:
        return True
    for plugin in _GYM_PLUGINS:
        try:
            gym.register_envs(importlib.import_module(plugin))
        except ImportError:
            continue
        if name in gym.registry:
            return True
    return False


def known_names() -> list[str]:
    """Every name ``make_env`` accepts: MetaWorld short and v3 names, DMC ``domain-task``, gymnasium ids."""
    mw = _metaworld_names()
    names = [n[: -len("-v3")] for n in mw] + mw
    names += [f"{d}-{t}" for d, t in _dmc_tasks()]
    names += [n for n in _LOCAL_ENVS if _local_env(n) is not None]
    names += [
        n
        for n, spec in gym.registry.items()
        if not n.startswith(("dm_control/", "Meta-World/")) and spec.entry_point != _ENTRY_POINT
    ]
    return names


def _unknown_message(name: str) -> str:
    close = difflib.get_close_matches(name, known_names(), n=5, cutoff=0.5)
    hint = (
        f"closest known names: {', '.join(close)}"
        if close
        else ("expected a MetaWorld task (box-close), a DMControl domain-task (walker-walk) or a gymnasium id (Hopper-v5)")
    )
    return f"unknown environment {name!r}; {hint}"


def env_suite(name: str) -> Suite:
    """``"metaworld"``, ``"dmc"`` or ``"gym"``: which suite ``name`` belongs to."""
    return _resolve(name)[0]  # type: ignore[return-value]


def canonical_name(name: str) -> str:
    """The name datasets and caches use: ``box-close`` for ``box-close-v3``, ``walker-walk`` for
    ``dm_control/walker-walk-v0``, the id itself for gymnasium ids."""
    return _resolve(name)[1]


# ---------------------------------------------------------------------------------------------- wrappers
def _offscreen_metadata(env: gym.Env) -> dict[str, Any]:
    """``env.metadata`` with ``render_modes`` limited to the modes that render without a display."""
    meta = dict(env.metadata)
    meta["render_modes"] = [m for m in meta.get("render_modes", []) if m != "human"]
    return meta


class SuccessInfo(gym.Wrapper, RecordConstructorArgs):
    """Report ``info["is_success"]`` (the key SB3's ``EvalCallback`` reads) from the task's ``key`` flag.

    ``is_success`` stays true for the rest of an episode once the task succeeds: the paper counts an episode
    as successful if it succeeds at any step, and ``EvalCallback`` only reads the last step's info. The raw
    per-step flag stays in ``info[key]``.
    """

    def __init__(self, env: gym.Env, key: str = "success"):
        RecordConstructorArgs.__init__(self, key=key)
        gym.Wrapper.__init__(self, env)
        self.key = key
        self._succeeded = False

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._succeeded = False
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.key in info:
            self._succeeded = self._succeeded or bool(info[self.key])
            info["is_success"] = self._succeeded
        return obs, reward, terminated, truncated, info


class SeedOnFirstReset(gym.Wrapper, RecordConstructorArgs):
    """Apply ``seed`` at the first ``reset()`` that gives none, so ``make_env(name, seed=s)`` then ``reset()``
    starts the same episode sequence as ``reset(seed=s)``.

    ``make_env`` puts it outermost and, for a registered task, gives it the ``sb3_pref/<name>-v0`` spec (with the
    ``make_env`` arguments) that ``spec`` then reports instead of the inner env's spec plus its wrappers: building
    that spec calls ``make_env`` again, which makes the whole stack.
    """

    def __init__(self, env: gym.Env, seed: int | None, make_env_spec: EnvSpec | None = None):
        RecordConstructorArgs.__init__(self, _disable_deepcopy=True, seed=seed, make_env_spec=make_env_spec)
        gym.Wrapper.__init__(self, env)
        self._pending_seed = seed
        self._make_env_spec = make_env_spec

    @property
    def spec(self) -> EnvSpec | None:
        if self._make_env_spec is not None:
            return self._make_env_spec
        return super().spec

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        return self.env.reset(seed=seed, options=options)


class MetaWorldAdapter(gym.Wrapper, RecordConstructorArgs):
    """float32 observations and seeding that works: ``reset(seed=s)`` reseeds MetaWorld's own RNGs.

    MetaWorld ignores ``reset(seed=...)``; this wrapper calls ``unwrapped.seed(s)`` instead, which reseeds the
    RNG that draws the goal of each episode (``goals="random"``) or picks one of the 50 MT1 goals (``goals="mt1"``).
    """

    def __init__(self, env: gym.Env, goals: Goals = "random"):
        RecordConstructorArgs.__init__(self, goals=goals)
        gym.Wrapper.__init__(self, env)
        self.metadata = _offscreen_metadata(env)
        if goals not in ("random", "mt1"):
            raise ValueError(f"goals must be 'random' or 'mt1', got {goals!r}")
        self.goals = goals
        base = env.unwrapped
        # MT1's task list fixes partially_observable=False (goal visible) and marks the task as set.
        env.get_wrapper_attr("sample_tasks")()
        if goals == "random":
            # A fresh goal from the env's seeded RNG on every reset, as PEBBLE/LiRE collect their buffers.
            env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
            base._freeze_rand_vec = False
            base.seeded_rand_vec = True
        space = base.sawyer_observation_space  # recomputed by set_task; the env's own attribute still hides the goal
        self.observation_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)

    def render(self) -> Any:
        frame = self.env.render()
        close_at_exit(self)
        return frame

    def close(self) -> None:
        # MujocoRenderer.close frees the GL contexts but keeps the viewers, whose __del__ frees them again at
        # interpreter teardown, when mujoco.osmesa's globals are gone (an AttributeError traceback on stderr).
        # Dropping the viewers now runs those destructors while the modules still exist.
        close_at_exit(self, False)
        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        super().close()
        if renderer is not None:
            getattr(renderer, "_viewers", {}).clear()
            renderer.viewer = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self.env.unwrapped.seed(int(seed))
        obs, info = self.env.reset(options=options)
        return obs.astype(np.float32), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs.astype(np.float32), float(reward), terminated, truncated, info


class DMCAdapter(gym.Wrapper, RecordConstructorArgs):
    """Flatten shimmy's Dict observation to float32, in dm_control's order (as dmc2gym) or alphabetically.

    ``obs_keys`` lists ``(key, size)`` in the flattened order. Actions are float32; ``reset(seed=s)`` reseeds the
    dm_control task's RNG.
    """

    def __init__(self, env: gym.Env, obs_order: ObsOrder = "dm_control"):
        RecordConstructorArgs.__init__(self, obs_order=obs_order)
        gym.Wrapper.__init__(self, env)
        self.metadata = _offscreen_metadata(env)
        if obs_order not in ("dm_control", "alphabetical"):
            raise ValueError(f"obs_order must be 'dm_control' or 'alphabetical', got {obs_order!r}")
        self.obs_order = obs_order
        spec = env.unwrapped._env.observation_spec()
        keys = list(spec) if obs_order == "dm_control" else sorted(spec)
        self.obs_keys = [(k, int(np.prod(spec[k].shape))) for k in keys]
        size = sum(n for _, n in self.obs_keys)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        act = env.action_space
        self.action_space = gym.spaces.Box(act.low.astype(np.float32), act.high.astype(np.float32), dtype=np.float32)

    def render(self) -> Any:
        frame = self.env.render()
        close_at_exit(self)
        return frame

    def close(self) -> None:
        close_at_exit(self, False)
        super().close()

    def _flatten(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k, _ in self.obs_keys])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            inner = self.env.unwrapped._env
            rng = getattr(getattr(inner, "task", None), "random", None) or getattr(inner, "_random_state", None)
            if rng is not None:
                rng.seed(int(seed))
        obs, info = self.env.reset(seed=seed, options=options)
        return self._flatten(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float64))
        return self._flatten(obs), float(reward), terminated, truncated, info


# ---------------------------------------------------------------------------------------------- make_env
def _drop_time_limit(env: gym.Env) -> gym.Env:
    """``env`` without the (first) ``TimeLimit`` in its wrapper chain: the wrapper above it wraps what it wrapped."""
    outer: gym.Env | None = None
    inner = env
    while isinstance(inner, gym.Wrapper):
        if isinstance(inner, gym.wrappers.TimeLimit):
            if outer is None:
                return inner.env
            outer.env = inner.env  # type: ignore[attr-defined]
            return env
        outer, inner = inner, inner.env
    return env


def _make_metaworld(
    name: str, seed: int | None, goals: Goals, max_episode_steps: int | None, time_limit: bool, **kwargs: Any
) -> gym.Env:
    import metaworld

    gym.register_envs(metaworld)
    steps = METAWORLD_EPISODE_STEPS if max_episode_steps is None else int(max_episode_steps)
    if not 0 < steps <= METAWORLD_EPISODE_STEPS:
        raise ValueError(f"max_episode_steps must be in [1, {METAWORLD_EPISODE_STEPS}] for MetaWorld, got {steps}")
    if steps != METAWORLD_EPISODE_STEPS and time_limit:
        kwargs["max_episode_steps"] = steps
    env = gym.make("Meta-World/MT1", env_name=name + "-v3", seed=seed, disable_env_checker=True, **kwargs)
    if not time_limit:
        # MetaWorld's own TimeLimit(500) goes; the task still truncates itself at max_path_length (500).
        env = _drop_time_limit(env)
    return SuccessInfo(MetaWorldAdapter(env, goals=goals))


def _make_dmc(name: str, obs_order: ObsOrder, max_episode_steps: int | None, time_limit: bool, **kwargs: Any) -> gym.Env:
    import shimmy

    gym.register_envs(shimmy)
    env = gym.make(f"dm_control/{name}-v0", disable_env_checker=True, **kwargs)
    env = DMCAdapter(env, obs_order=obs_order)
    if time_limit:
        env = gym.wrappers.TimeLimit(env, DMC_EPISODE_STEPS if max_episode_steps is None else int(max_episode_steps))
    return SuccessInfo(env)


def _make_gym(name: str, max_episode_steps: int | None, time_limit: bool, **kwargs: Any) -> gym.Env:
    local = _local_env(name)
    if local is not None:
        module = importlib.import_module(local[0])
        if time_limit:
            factory: Callable[..., gym.Env] = getattr(module, local[1])
            if max_episode_steps is not None:
                kwargs["max_episode_steps"] = int(max_episode_steps)
            env = factory(**kwargs)
        else:
            env = getattr(module, local[2])(**kwargs)
    else:
        env = gym.make(name, max_episode_steps=max_episode_steps, **kwargs)
    return SuccessInfo(env)


def _episode_limit(suite: str, canon: str, max_episode_steps: int | None) -> int | None:
    """The episode length of a registrable task made with ``max_episode_steps`` (its suite's default for None)."""
    if max_episode_steps is not None:
        return int(max_episode_steps)
    if suite == "metaworld":
        return METAWORLD_EPISODE_STEPS
    if suite == "dmc":
        return DMC_EPISODE_STEPS
    return _LOCAL_EPISODE_STEPS.get(canon)


def make_env(
    name: str,
    seed: int | None = None,
    *,
    obs_order: ObsOrder = "dm_control",
    goals: Goals = "random",
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> gym.Env:
    """Make an environment by name; see the module docstring for the accepted names.

    :param name: MetaWorld task (``box-close``, ``hammer-v3``), DMControl ``domain-task`` or a gymnasium id.
    :param seed: seeds the env's RNGs (and the action space) so the same seed gives the same episodes;
        ``reset(seed=s)`` reseeds as well.
    :param obs_order: DMControl only: ``"dm_control"`` (dmc2gym's order, which LiRE's files use) or ``"alphabetical"``
        (shimmy's ``FlattenObservation`` order).
    :param goals: MetaWorld only: ``"random"`` draws a new goal from the seeded RNG at every reset (as PEBBLE/LiRE);
        ``"mt1"`` samples one of MetaWorld's 50 fixed MT1 goals.
    :param max_episode_steps: episode length (default 500 for MetaWorld, 1000 for DMControl, the id's own otherwise).
    :param kwargs: passed to the underlying constructor (``gym.make`` / shimmy / MetaWorld), e.g. ``render_mode``.
    """
    return _make(name, seed, obs_order, goals, max_episode_steps, True, kwargs)


def _make(
    name: str,
    seed: int | None,
    obs_order: ObsOrder,
    goals: Goals,
    max_episode_steps: int | None,
    time_limit: bool,
    kwargs: dict[str, Any],
) -> gym.Env:
    """``make_env``; ``time_limit=False`` leaves the episode limit out (``gym.make`` of our ids adds it outermost)."""
    suite, canon = _resolve(name)
    if suite == "metaworld":
        env = _make_metaworld(canon, seed, goals, max_episode_steps, time_limit, **kwargs)
    elif suite == "dmc":
        env = _make_dmc(canon, obs_order, max_episode_steps, time_limit, **kwargs)
    else:
        env = _make_gym(canon, max_episode_steps, time_limit, **kwargs)
    if seed is not None:
        env.action_space.seed(int(seed))
    seed = None if seed is None else int(seed)
    options = {"obs_order": obs_order, "goals": goals, "max_episode_steps": max_episode_steps, **kwargs}
    spec = None
    if _registrable(suite, canon):
        # The registered id with these arguments: gym.make(env.spec) calls make_env(canon, seed, **options) again.
        spec = deepcopy(gym.spec(_register(canon, _episode_limit(suite, canon, None))))
        spec.kwargs = {**spec.kwargs, "seed": seed, **options}
        spec.max_episode_steps = _episode_limit(suite, canon, max_episode_steps)
    out = SeedOnFirstReset(env, seed, spec)
    # How this env was made, so that sb3_pref.evaluate can build more copies of it (in this process or in
    # worker processes: a recipe pickles, a MetaWorld env does not).
    out.make_env_recipe = EnvRecipe(name, seed, options)
    return out


# ---------------------------------------------------------------------------------------------- registration
ENV_NAMESPACE = "sb3_pref"
_ENTRY_POINT = "sb3_pref.envs.make:make_registered_env"


def env_id(name: str) -> str:
    """The gymnasium id of one of our tasks: ``sb3_pref/<canonical name>-v0`` (``sb3_pref/box-close-v0``).

    Only MetaWorld, DMControl and local (``point-reach``) tasks have one; a gymnasium id is already one itself.
    """
    suite, canon = _resolve(name)
    if not _registrable(suite, canon):
        raise DataError(f"{name!r} is a gymnasium id already; make it with gym.make({name!r})", field="env")
    return f"{ENV_NAMESPACE}/{canon}-v0"


def _registrable(suite: str, canon: str) -> bool:
    return suite != "gym" or canon in _LOCAL_ENVS


def make_registered_env(
    task: str,
    seed: int | None = None,
    *,
    obs_order: ObsOrder = "dm_control",
    goals: Goals = "random",
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> gym.Env:
    """The entry point of every ``sb3_pref/<task>-v0`` id: ``make_env(task, ...)`` without its ``TimeLimit``.

    The id is registered with the task's ``max_episode_steps``, so ``gym.make`` adds the one ``TimeLimit``
    (outermost, as for gymnasium's own ids) and ``gym.make(id).spec.max_episode_steps`` is the episode length.
    MetaWorld's own ``TimeLimit`` is taken out too (its task truncates itself at 500 steps); the episodes are
    step for step those of ``make_env(task, ...)``.
    """
    return _make(task, seed, obs_order, goals, max_episode_steps, False, kwargs)


def register_envs(names: Sequence[str] | None = None, *, all_tasks: bool = False) -> list[str]:
    """Register ``sb3_pref/<name>-v0`` with gymnasium for ``names``; return their ids. Idempotent and cheap.

    With ``names=None``: ``point-reach`` and the paper's MetaWorld and DMControl tasks; ``all_tasks=True`` adds
    every installed MetaWorld v3 task and dm_control suite task (this imports MetaWorld and dm_control). The
    default names are not checked (``sb3_pref/box-close-v0`` is registered without MetaWorld; making it then fails
    as ``make_env("box-close")`` does); another name is resolved to find its suite's episode length. ``import
    sb3_pref`` registers the default names; ``make_env`` registers the name it makes. Each id's entry point is
    ``make_registered_env`` (``make_env`` without the time limit) with ``kwargs={"task": name}`` and the task's
    ``max_episode_steps`` (500 MetaWorld, 1000 DMControl, 50 ``point-reach``), so ``gym.make`` adds the one
    ``TimeLimit``; ``gym.make(id, seed=..., render_mode=...)`` passes the rest to ``make_env``.
    """
    metaworld, dmc = list(PAPER_METAWORLD_TASKS), list(PAPER_DMC_TASKS)
    if names is None:
        if all_tasks:
            metaworld += [n[: -len("-v3")] for n in _metaworld_names()]
            dmc += [f"{d}-{t}" for d, t in _dmc_tasks()]
        names = [*_LOCAL_ENVS, *metaworld, *dmc]
    # Each id carries its episode length (gym.make adds the TimeLimit); a name outside these lists is resolved.
    steps = {
        **dict.fromkeys(metaworld, METAWORLD_EPISODE_STEPS),
        **dict.fromkeys(dmc, DMC_EPISODE_STEPS),
        **_LOCAL_EPISODE_STEPS,
    }
    ids = []
    for name in dict.fromkeys(names):
        if name not in steps and f"{ENV_NAMESPACE}/{name}-v0" not in gym.registry:
            try:
                steps[name] = _episode_limit(*_resolve(name), None)  # type: ignore[arg-type]
            except DataError:
                steps[name] = None
        ids.append(_register(name, steps.get(name)))
    return ids


def _register(name: str, max_episode_steps: int | None) -> str:
    env_id_ = f"{ENV_NAMESPACE}/{name}-v0"
    if env_id_ not in gym.registry:
        gym.register(id=env_id_, entry_point=_ENTRY_POINT, kwargs={"task": name}, max_episode_steps=max_episode_steps)
    return env_id_


@dataclasses.dataclass(frozen=True)
class EnvRecipe:
    """The arguments of one ``make_env`` call; calling it makes a fresh env the same way.

    ``make_env`` stores one on the env it returns (``env.make_env_recipe``). ``reset(seed=s)`` of a
    ``make_env`` env does not depend on the env's history, so a copy made from the recipe and reset with the same
    seed plays the same episode as the original.
    """

    name: str
    seed: int | None
    kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __call__(self) -> gym.Env:
        return make_env(self.name, self.seed, **self.kwargs)
