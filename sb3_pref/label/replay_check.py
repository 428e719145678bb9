"""How faithfully, and how fast, the MuJoCo renderers rebuild scenes of collected datasets.

    python -m sb3_pref.label.replay_check box-close,drawer-open --seeds 1 --speed
    python -m sb3_pref.label.replay_check walker-walk,cartpole-swingup,Hopper-v5 --speed

For each MetaWorld task and seed it collects 2 scripted-mixture episodes of 500 steps (``sb3_pref.data.collect``),
rebuilds steps 490-494 of each, and prints the largest hand/object position error of the replay against the
recorded observations, the error of the task-vector fit, and the time taken.

Other tasks (DMControl, gymnasium MuJoCo) store their physics states, which the renderer shows as recorded. For
them it collects 2 random-action episodes of ``--steps`` steps and prints how far a fresh replay strays from the
stored states (``physics_replay_drift``: the episode's first state restored, the recorded actions stepped): a
check that the states belong to the actions and that the env here simulates them as it did then.

``--speed`` also times a 25-frame segment at 160x160 with ``fast`` and ``full`` render quality.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from sb3_pref.data.collect import collect_dataset
from sb3_pref.envs.make import env_suite, make_env
from sb3_pref.envs.physics import physics_access
from sb3_pref.label.render import MetaWorldRenderer, PhysicsRenderer, make_renderer, metaworld_env_name
from sb3_pref.utils import DataError

PAPER_TASKS = (
    "box-close,button-press-topdown,button-press-topdown-wall,dial-turn,drawer-open,lever-pull,sweep-into,sweep,"
    "hammer,handle-pull-side,peg-insert-side,peg-unplug-side"
)


def physics_replay_drift(dataset: Any, episode: int, steps: int | None = None) -> float:
    """Largest state error of a fresh replay of ``episode`` against its recorded ``physics_states``.

    A new env of the dataset's task is made, the episode's first recorded state restored, and the recorded actions
    stepped (the first ``steps``, default all); each state reached is compared with the recorded one.
    """
    states = dataset.physics_states
    if states is None:
        raise DataError("the dataset has no recorded physics states", field="physics_states")
    first, end = int(dataset.episode_starts[episode]), int(dataset.episode_starts[episode + 1])
    end = end if steps is None else min(end, first + int(steps) + 1)
    kwargs = dataset.metadata.get("env_kwargs")
    env = make_env(dataset.metadata["env"], **(kwargs if isinstance(kwargs, dict) else {}))
    try:
        env.reset(seed=0)
        access = physics_access(env, dataset.metadata.get("suite"))
        if access is None:
            raise DataError(f"env {dataset.metadata['env']!r} does not run on MuJoCo here", field="env")
        access.set_state(states[first])
        drift = 0.0
        for row in range(first, end - 1):
            env.step(dataset.actions[row])
            drift = max(drift, float(np.abs(access.get_state() - states[row + 1]).max()))
        return drift
    finally:
        env.close()


def _check_physics(name: str, seed: int, steps: int, speed: bool, tmp: Path) -> None:
    ds = collect_dataset(name, source="policy", policy="random", n_episodes=2, seed=seed,
                         env_kwargs={"max_episode_steps": steps}, out=tmp / f"{name}_{seed}.npz", force=True,
                         progress=False, verbose=False)  # fmt: skip
    if ds.physics_states is None:
        print(f"{name:26s} seed {seed}: no physics states recorded (not a MuJoCo env?)", flush=True)
        return
    renderer = make_renderer(ds, "mujoco", 32, 32)
    cells = []
    for ep in range(2):
        t0 = time.perf_counter()
        drift = physics_replay_drift(ds, ep)
        renderer.render(ep, int(ds.episode_lengths[ep]) - 5, 5)
        cells.append(f"ep{ep}: replay drift {drift:.1e} over {int(ds.episode_lengths[ep])} steps, "
                     f"{time.perf_counter() - t0:.1f} s")
    print(f"{name:26s} seed {seed}: " + "  ".join(cells), flush=True)
    renderer.close()
    if speed:
        for quality in ("fast", "full"):
            r = PhysicsRenderer(ds, ds.metadata["env"], 160, 160, quality=quality)
            length = min(25, int(ds.episode_lengths[0]))
            t0 = time.perf_counter()
            frames = r.render(0, 0, length)
            dt = time.perf_counter() - t0
            print(f"{'':26s} {quality}: {length} frames 160x160 in {dt:.2f} s ({dt / length * 1000:.0f} ms/frame, "
                  f"mean pixel {float(np.mean(frames)):.0f})", flush=True)
            r.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_pref.label.replay_check", description=__doc__.split("\n\n")[0])
    parser.add_argument("tasks", nargs="?", default=PAPER_TASKS,
                        help="comma-separated MetaWorld, DMControl or gymnasium MuJoCo tasks "
                             "(default: the paper's MetaWorld tasks)")
    parser.add_argument("--steps", type=int, default=200, help="episode length for non-MetaWorld tasks (default 200)")
    parser.add_argument("--seeds", default="1", help="comma-separated collection seeds (default 1)")
    parser.add_argument("--speed", action="store_true", help="also time 25-frame 160x160 segments, fast vs full quality")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    tmp = Path(tempfile.mkdtemp(prefix="sb3-pref-replay-"))
    for name in args.tasks.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            if env_suite(name) != "metaworld":
                _check_physics(name, seed, args.steps, args.speed, tmp)
                continue
            ds = collect_dataset(name, n_episodes=2, seed=seed, out=tmp / f"{name}_{seed}.npz", force=True,
                                 progress=False, verbose=False)
            renderer = make_renderer(ds, "mujoco", 32, 32)
            cells = []
            for ep in range(2):
                t0 = time.perf_counter()
                renderer.render(ep, 490, 5)
                cells.append(f"ep{ep}: drift {renderer.drift_[(ep, 490)]:.1e} m, fit {renderer.fit_error_:.1e}, "
                             f"{time.perf_counter() - t0:.1f} s")
            print(f"{name:26s} seed {seed}: " + "  ".join(cells), flush=True)
            renderer.close()
            if args.speed:
                env_name = metaworld_env_name(name)
                assert env_name is not None
                for quality in ("fast", "full"):
                    r = MetaWorldRenderer(ds, env_name, 160, 160, quality=quality)
                    r.render(0, 0, 1)  # fits the task vector; not timed
                    t0 = time.perf_counter()
                    frames = r.render(0, 100, 25)
                    dt = time.perf_counter() - t0
                    print(f"{'':26s} {quality}: 25 frames 160x160 in {dt:.2f} s ({dt / 25 * 1000:.0f} ms/frame, "
                          f"mean pixel {float(np.mean(frames)):.0f})", flush=True)
                    r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
